"""The CR5 wire formats: frame layout, replies, commands, poses, frame reassembly."""

from __future__ import annotations

import itertools
import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from soibag.errors import (
    RobotAlarm,
    RobotBadCommand,
    RobotBadParameter,
    RobotCommandError,
    RobotEmergencyStop,
    RobotNotTCPMode,
    RobotPoweredOff,
    RobotProtocolError,
)
from soibag.frames import Frame
from soibag.hardware.cr5_protocol import (
    FEEDBACK_DTYPE,
    FRAME_SIZE,
    TEST_VALUE,
    FrameAssembler,
    RobotMode,
    error_for,
    format_command,
    format_number,
    format_reply,
    pack_frame,
    parse_command,
    parse_frames,
    parse_reply,
    pose_from_wire,
    pose_to_wire,
    split_commands,
    split_top_level,
)

TEST_BYTES = TEST_VALUE.to_bytes(8, "little")


def test_frame_layout_matches_the_guide_offsets() -> None:
    # the guide's offsets, read back with struct (an independent decoder)
    raw = pack_frame(
        robot_mode=7,
        q_actual=[1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        tool_vector_actual=[10.0, 20.0, 30.0, 40.0, 50.0, 60.0],
        enable_status=1,
        error_status=1,
        collision_state=1,
    )
    assert len(raw) == FRAME_SIZE == FEEDBACK_DTYPE.itemsize == 1440
    assert struct.unpack_from("<H", raw, 0)[0] == 1440
    assert struct.unpack_from("<Q", raw, 24)[0] == 7
    assert struct.unpack_from("<Q", raw, 48)[0] == 0x0123456789ABCDEF
    assert struct.unpack_from("<6d", raw, 432) == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert struct.unpack_from("<6d", raw, 624) == (10.0, 20.0, 30.0, 40.0, 50.0, 60.0)
    assert struct.unpack_from("<bbbbbbbbbbbbb", raw, 1026) == (1, 0, 0, 1) + (0,) * 8 + (1,)
    rec = parse_frames([raw])[0]
    assert int(rec["robot_mode"]) == RobotMode.RUNNING
    np.testing.assert_array_equal(rec["tool_vector_actual"], [10, 20, 30, 40, 50, 60])


def test_pack_frame_rejects_unknown_field() -> None:
    with pytest.raises(ValueError, match="no feedback field"):
        pack_frame(nonsense=1)
    with pytest.raises(ValueError, match="1440"):
        parse_frames([b"\x00" * 10])


def test_parse_reply_plain_nested_and_echo() -> None:
    r = parse_reply("0,{412.5,-3,0.25,180,0,90},GetPose();")
    assert r.error_id == 0 and r.echo == "GetPose()"
    np.testing.assert_allclose(r.numbers(), [412.5, -3, 0.25, 180, 0, 90])
    r = parse_reply(" -2,{[[22,23],[],[1]]},GetErrorID();\n")
    assert r.error_id == -2
    assert r.json() == [[[22, 23], [], [1]]]
    r = parse_reply("0,{},MovL(pose={1,2,3,4,5,6});")
    assert r.values == () and r.echo == "MovL(pose={1,2,3,4,5,6})"


@pytest.mark.parametrize(
    "text",
    ["0,{1,2},GetPose()", "x,{},A();", "0,1,2,A();", "0,{[1,2},A();", "0,{1}A();", "0"],
)
def test_parse_reply_malformed(text: str) -> None:
    with pytest.raises(RobotProtocolError):
        parse_reply(text)


def test_parse_reply_not_tcp() -> None:
    with pytest.raises(RobotNotTCPMode):
        parse_reply("Control Mode Is Not Tcp")
    with pytest.raises(RobotProtocolError, match="not numbers"):
        parse_reply("0,{a},X();").numbers()
    with pytest.raises(RobotProtocolError, match="not a list"):
        parse_reply("0,{a},X();").json()


def test_format_and_parse_round_trip() -> None:
    cmd = format_command("ServoP", 1.5, -2, 3.0, 4, 5, 6, t=0.03, gain=500)
    assert cmd == "ServoP(1.500000,-2,3.000000,4,5,6,t=0.030000,gain=500)"
    name, args, kwargs = parse_command(cmd)
    assert name == "ServoP" and args == ["1.500000", "-2", "3.000000", "4", "5", "6"]
    assert kwargs == {"t": "0.030000", "gain": "500"}
    reply = format_reply(0, [1.0, "{2,3}"], cmd)
    assert reply == "0,{1.000000,{2,3}}," + cmd + ";"
    parsed = parse_reply(reply)
    assert parsed.values == ("1.000000", "{2,3}") and parsed.echo == cmd
    assert format_number(-0.0000001) == "0.000000"
    with pytest.raises(ValueError, match="finite"):
        format_number(math.nan)
    with pytest.raises(TypeError):
        format_number(True)
    with pytest.raises(RobotProtocolError):
        parse_command("NoParens")
    with pytest.raises(RobotProtocolError):
        split_top_level("a,{b")
    with pytest.raises(RobotProtocolError):
        split_top_level("a}")


def test_split_commands_without_terminator() -> None:
    cmds, rest = split_commands("EnableRobot()MovL(pose={1,2,3,4,5,6}) RobotMode()ServoP(1,")
    assert cmds == ["EnableRobot()", "MovL(pose={1,2,3,4,5,6})", "RobotMode()"]
    assert rest == "ServoP(1,"
    assert split_commands("") == ([], "")


@pytest.mark.parametrize(
    ("error_id", "cls"),
    [
        (-1, RobotCommandError),
        (-2, RobotAlarm),
        (-3, RobotEmergencyStop),
        (-4, RobotPoweredOff),
        (-10000, RobotBadCommand),
        (-20000, RobotBadParameter),
        (-30001, RobotBadParameter),
        (-40003, RobotBadParameter),
        (-7, RobotCommandError),
    ],
)
def test_error_table(error_id: int, cls: type[RobotCommandError]) -> None:
    err = error_for(error_id, "X()")
    assert type(err) is cls and err.error_id == error_id and err.command == "X()"
    if error_id == -40003:
        assert "parameter 3 is out of range" in str(err)


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-179.0, 179.0), min_size=3, max_size=3),
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
)
def test_pose_wire_is_fixed_axis_xyz_degrees_and_mm(angles: list[float], xyz: list[float]) -> None:
    rx, ry, rz = (math.radians(a) for a in angles)
    ry = max(min(ry, 1.5), -1.5)  # away from the gimbal lock, where angles are not unique
    # fixed axes X, then Y, then Z: R = Rz · Ry · Rx (the guide's convention)
    rot = _rz(rz) @ _ry(ry) @ _rx(rx)
    frame = pose_from_wire([xyz[0] * 1000, xyz[1] * 1000, xyz[2] * 1000, *np.degrees([rx, ry, rz])])
    np.testing.assert_allclose(frame.rotation, rot, atol=1e-12)
    np.testing.assert_allclose(frame.origin, xyz, atol=1e-12)
    back = pose_to_wire(Frame(rot, np.array(xyz)))
    np.testing.assert_allclose(back[:3], np.array(xyz) * 1000, atol=1e-9)
    np.testing.assert_allclose(back[3:], np.degrees([rx, ry, rz]), atol=1e-7)


def test_pose_wire_bad_input() -> None:
    with pytest.raises(TypeError, match="Frame"):
        pose_to_wire(np.eye(4))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="values"):
        pose_from_wire([1, 2, 3])
    with pytest.raises(ValueError, match="NaN"):
        pose_from_wire([1, 2, 3, 4, 5, math.nan])


def _frames(n: int) -> list[bytes]:
    return [pack_frame(time_stamp=1000 + k, robot_mode=5, q_actual=[k] * 6) for k in range(n)]


def test_assembler_skips_bad_length_and_truncated_frames() -> None:
    good = _frames(4)
    bad = bytearray(good[0])
    bad[0:2] = (1439).to_bytes(2, "little")
    stream = good[0] + bytes(bad) + good[1] + good[2][:1000] + good[2] + good[3]
    a = FrameAssembler()
    out = a.feed(stream)
    assert out == [good[0], good[1], good[2], good[3]]
    assert a.bad_frames == 2 and a.skipped_bytes == FRAME_SIZE + 1000


garbage = st.binary(min_size=0, max_size=300).filter(lambda b: TEST_BYTES[:4] not in b)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(1, 8),
    gaps=st.lists(garbage, min_size=9, max_size=9),
    truncated=st.lists(st.integers(-400, FRAME_SIZE - 1), min_size=9, max_size=9),
    cuts=st.lists(st.integers(0, 30000), max_size=30),
)
# a frame 51 bytes short, the chunk ending 1 byte into where the next frame's test value
# lies: the frame must wait for it, not be handed over with the next frame's first bytes
@example(n=4, gaps=[b"", b"\x00" * 4, b"\x00" * 5, b"\x00" * 14] + [b""] * 5,
         truncated=[0, 0, 715, 1389, 0, 0, 0, 0, 0], cuts=[6498])  # fmt: skip
def test_assembler_fuzz_loses_no_whole_frame(
    n: int, gaps: list[bytes], truncated: list[int], cuts: list[int]
) -> None:
    # between whole frames: garbage, and (where truncated[k] >= 0) a frame cut short
    frames = _frames(n)
    cut_short = pack_frame(time_stamp=1, robot_mode=9)
    filler = [g + (cut_short[:t] if t >= 0 else b"") for g, t in zip(gaps, truncated, strict=True)]
    stream = b"".join(filler[k] + frames[k] for k in range(n)) + gaps[n]
    bounds = sorted({c % (len(stream) + 1) for c in cuts} | {0, len(stream)})
    a = FrameAssembler()
    out: list[bytes] = []
    for lo, hi in itertools.pairwise(bounds):
        out += a.feed(stream[lo:hi])
    assert out == frames
    assert a.frames == n
    recs = parse_frames(out)
    np.testing.assert_array_equal(recs["time_stamp"], 1000 + np.arange(n))
