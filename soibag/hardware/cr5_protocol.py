"""The Dobot CR5 TCP/IP protocol: wire formats shared by the client and the fake server.

This module is the one home of everything both :mod:`soibag.hardware.cr5` (the client)
and :mod:`soibag.hardware.cr5_server` (the fake controller) must agree on, written from
Dobot's *TCP/IP Remote Control Interface Guide* (V3 and V4):

* **Commands** are ASCII ``Name(arg1,arg2,key=value)`` with no terminator
  (:func:`format_command`, :func:`split_commands`, :func:`parse_command`).
* **Replies** are ``ErrorID,{values},Name(args);``: the error identifier, the values in
  braces (which may nest brackets, as ``GetErrorID`` does) and the echo of the command,
  ending in ``;`` (:func:`format_reply`, :func:`parse_reply`, :class:`Reply`).  A
  controller that is not in TCP mode answers :data:`NOT_TCP_REPLY` instead.
* **Error identifiers** map to exception classes of :mod:`soibag.errors`
  (:data:`ERROR_MESSAGES`, :func:`error_for`).
* **Real-time feedback** (port 30004): one 1440-byte little-endian frame every 8 ms,
  described by the numpy structured dtype :data:`FEEDBACK_DTYPE`; frame alignment is
  marked by :data:`TEST_VALUE` at byte 48.  :class:`FrameAssembler` cuts frames out of an
  arbitrarily chunked byte stream and resynchronises after garbage.
* **Poses on the wire** are millimetres and fixed-axis XYZ Euler angles in degrees;
  :func:`pose_to_wire` / :func:`pose_from_wire` convert them to and from a metric
  :class:`~soibag.frames.Frame` (with scipy's ``Rotation``; ``"xyz"`` in lower case is
  scipy's name for extrinsic, i.e. fixed, axes).  These two are the only place where the
  wire's units exist.
"""

from __future__ import annotations

import enum
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from soibag._validate import check_vector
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

__all__ = [
    "ERROR_MESSAGES",
    "FEEDBACK_DTYPE",
    "FRAME_SIZE",
    "NOT_TCP_REPLY",
    "TEST_VALUE",
    "TEST_VALUE_OFFSET",
    "FrameAssembler",
    "Reply",
    "RobotMode",
    "error_for",
    "format_command",
    "format_number",
    "format_reply",
    "pack_frame",
    "parse_command",
    "parse_frames",
    "parse_reply",
    "pose_from_wire",
    "pose_to_wire",
    "split_commands",
    "split_top_level",
]

FloatArray = NDArray[np.float64]

#: Size of one real-time feedback frame, bytes (also the u16 at byte 0 of each frame).
FRAME_SIZE = 1440
#: The u64 at :data:`TEST_VALUE_OFFSET` of every frame; marks the frame alignment.
TEST_VALUE = 0x0123456789ABCDEF
#: Byte offset of :data:`TEST_VALUE` in a frame.
TEST_VALUE_OFFSET = 48
#: The whole answer of a controller that is not in TCP/IP control mode.
NOT_TCP_REPLY = "Control Mode Is Not Tcp"

_TEST_BYTES = TEST_VALUE.to_bytes(8, "little")
_LENGTH_BYTES = FRAME_SIZE.to_bytes(2, "little")


class RobotMode(enum.IntEnum):
    """``RobotMode`` of the controller (the ``RobotMode()`` reply and feedback byte 24)."""

    INIT = 1
    BRAKE_OPEN = 2
    POWER_OFF = 3
    DISABLED = 4
    ENABLED = 5
    DRAG = 6
    RUNNING = 7
    SINGLE_MOVE = 8
    ERROR = 9
    PAUSE = 10
    COLLISION = 11


# (name, numpy type, count, byte offset): the guide's layout of the 1440-byte frame; the
# gaps are reserved bytes.  Joint angles are degrees, tool vectors mm + fixed XYZ degrees.
_FIELDS: tuple[tuple[str, str, int, int], ...] = (
    ("length", "<u2", 1, 0),
    ("digital_inputs", "<u8", 1, 8),
    ("digital_outputs", "<u8", 1, 16),
    ("robot_mode", "<u8", 1, 24),
    ("time_stamp", "<u8", 1, 32),
    ("test_value", "<u8", 1, 48),
    ("speed_scaling", "<f8", 1, 64),
    ("linear_momentum_norm", "<f8", 1, 72),
    ("v_main", "<f8", 1, 80),
    ("v_robot", "<f8", 1, 88),
    ("i_robot", "<f8", 1, 96),
    ("tool_accelerometer", "<f8", 3, 120),
    ("elbow_position", "<f8", 3, 144),
    ("elbow_velocity", "<f8", 3, 168),
    ("q_target", "<f8", 6, 192),
    ("qd_target", "<f8", 6, 240),
    ("qdd_target", "<f8", 6, 288),
    ("i_target", "<f8", 6, 336),
    ("m_target", "<f8", 6, 384),
    ("q_actual", "<f8", 6, 432),
    ("qd_actual", "<f8", 6, 480),
    ("i_actual", "<f8", 6, 528),
    ("actual_tcp_force", "<f8", 6, 576),
    ("tool_vector_actual", "<f8", 6, 624),
    ("tcp_speed_actual", "<f8", 6, 672),
    ("tcp_force", "<f8", 6, 720),
    ("tool_vector_target", "<f8", 6, 768),
    ("tcp_speed_target", "<f8", 6, 816),
    ("motor_temperatures", "<f8", 6, 864),
    ("joint_modes", "<f8", 6, 912),
    ("v_actual", "<f8", 6, 960),
    ("hand_type", "i1", 4, 1008),
    ("user", "i1", 1, 1012),
    ("tool", "i1", 1, 1013),
    ("run_queued_cmd", "i1", 1, 1014),
    ("pause_cmd_flag", "i1", 1, 1015),
    ("velocity_ratio", "i1", 1, 1016),
    ("acceleration_ratio", "i1", 1, 1017),
    ("jerk_ratio", "i1", 1, 1018),
    ("xyz_velocity_ratio", "i1", 1, 1019),
    ("r_velocity_ratio", "i1", 1, 1020),
    ("xyz_acceleration_ratio", "i1", 1, 1021),
    ("r_acceleration_ratio", "i1", 1, 1022),
    ("xyz_jerk_ratio", "i1", 1, 1023),
    ("r_jerk_ratio", "i1", 1, 1024),
    ("brake_status", "i1", 1, 1025),
    ("enable_status", "i1", 1, 1026),
    ("drag_status", "i1", 1, 1027),
    ("running_status", "i1", 1, 1028),
    ("error_status", "i1", 1, 1029),
    ("jog_status", "i1", 1, 1030),
    ("robot_type", "i1", 1, 1031),
    ("drag_button_signal", "i1", 1, 1032),
    ("enable_button_signal", "i1", 1, 1033),
    ("record_button_signal", "i1", 1, 1034),
    ("reappear_button_signal", "i1", 1, 1035),
    ("jaw_button_signal", "i1", 1, 1036),
    ("six_force_online", "i1", 1, 1037),
    ("collision_state", "i1", 1, 1038),
    ("vibration_dis_z", "<f8", 1, 1104),
    ("current_command_id", "<u8", 1, 1112),
    ("m_actual", "<f8", 6, 1120),
    ("load", "<f8", 1, 1168),
    ("center_x", "<f8", 1, 1176),
    ("center_y", "<f8", 1, 1184),
    ("center_z", "<f8", 1, 1192),
    ("user_frame", "<f8", 6, 1200),
    ("tool_frame", "<f8", 6, 1248),
    ("trace_index", "<f8", 1, 1296),
    ("six_force_value", "<f8", 6, 1304),
    ("target_quaternion", "<f8", 4, 1352),
    ("actual_quaternion", "<f8", 4, 1384),
    ("auto_manual_mode", "i1", 2, 1416),
)

#: numpy structured dtype of one real-time feedback frame (1440 bytes, little-endian).
#: Field names are the guide's, in snake case; reserved bytes have no field.
FEEDBACK_DTYPE: np.dtype[np.void] = np.dtype(
    {
        "names": [f[0] for f in _FIELDS],
        "formats": [(f[1], (f[2],)) if f[2] > 1 else f[1] for f in _FIELDS],
        "offsets": [f[3] for f in _FIELDS],
        "itemsize": FRAME_SIZE,
    }
)

#: ErrorID → meaning, from the guide.  ``−3000X``/``−4000X``: parameter ``X`` (1-based)
#: has the wrong type / is out of range; they are looked up by :func:`error_for`.
ERROR_MESSAGES: Mapping[int, str] = MappingProxyType(
    {
        0: "no error",
        -1: "command failed",
        -2: "the robot is in alarm",
        -3: "the robot is in emergency stop",
        -4: "the robot is powered off",
        -10000: "unknown command",
        -20000: "wrong number of parameters",
        -30000: "wrong parameter type",
        -40000: "parameter out of range",
    }
)


def error_for(error_id: int, command: str) -> RobotCommandError:
    """The exception for a non-zero ``ErrorID``.

    Parameters
    ----------
    error_id : int
        The reply's ``ErrorID`` (non-zero).
    command : str
        The command that was refused (for the message).

    Returns
    -------
    RobotCommandError
        :class:`~soibag.errors.RobotAlarm` (−2), :class:`~soibag.errors.RobotEmergencyStop`
        (−3), :class:`~soibag.errors.RobotPoweredOff` (−4),
        :class:`~soibag.errors.RobotBadCommand` (−10000),
        :class:`~soibag.errors.RobotBadParameter` (−20000, −3000X, −4000X), otherwise
        :class:`~soibag.errors.RobotCommandError`; ``error_id`` and ``command`` attached.
    """
    cls: type[RobotCommandError] = RobotCommandError
    meaning = ERROR_MESSAGES.get(error_id, "controller error")
    if error_id == -2:
        cls = RobotAlarm
    elif error_id == -3:
        cls = RobotEmergencyStop
    elif error_id == -4:
        cls = RobotPoweredOff
    elif error_id == -10000:
        cls = RobotBadCommand
    elif error_id == -20000:
        cls = RobotBadParameter
    elif -30100 < error_id <= -30000 or -40100 < error_id <= -40000:
        cls = RobotBadParameter
        problem = "has the wrong type" if error_id > -40000 else "is out of range"
        meaning = f"parameter {(-error_id) % 10000} {problem}"
    return cls(
        f"{command} refused with ErrorID {error_id} ({meaning})", error_id=error_id, command=command
    )


# --------------------------------------------------------------------------- commands
def format_number(value: float) -> str:
    """A number as the wire writes it: integers plainly, floats with six decimals.

    Parameters
    ----------
    value : float or int
        A finite number.

    Returns
    -------
    str
    """
    if isinstance(value, bool):
        raise TypeError("a boolean is not a wire number")
    if isinstance(value, int | np.integer):
        return str(int(value))
    v = float(value)
    if not np.isfinite(v):
        raise ValueError(f"a wire number must be finite, got {v}")
    text = f"{v:.6f}"
    return "0.000000" if text == "-0.000000" else text


def format_command(name: str, *args: float | str, **kwargs: float | str) -> str:
    """``Name(arg1,arg2,key=value)`` (strings are written as given, numbers formatted).

    Parameters
    ----------
    name : str
        Command name, e.g. ``"ServoP"``.
    *args : float or str
        Positional parameters.
    **kwargs : float or str
        Keyword parameters (V4 optional parameters such as ``t=0.03``).

    Returns
    -------
    str
    """
    parts = [a if isinstance(a, str) else format_number(a) for a in args]
    parts += [f"{k}={v if isinstance(v, str) else format_number(v)}" for k, v in kwargs.items()]
    return f"{name}({','.join(parts)})"


def split_top_level(text: str) -> list[str]:
    """Split on commas that are not inside ``{}``, ``[]`` or ``()``.

    Parameters
    ----------
    text : str

    Returns
    -------
    list of str
        The stripped parts (an empty or blank text gives an empty list).

    Raises
    ------
    RobotProtocolError
        Unbalanced brackets.
    """
    if not text.strip():
        return []
    parts: list[str] = []
    depth = 0
    start = 0
    for i, ch in enumerate(text):
        if ch in "{[(":
            depth += 1
        elif ch in "}])":
            depth -= 1
            if depth < 0:
                raise RobotProtocolError(f"unbalanced brackets in {text!r}")
        elif ch == "," and depth == 0:
            parts.append(text[start:i].strip())
            start = i + 1
    if depth != 0:
        raise RobotProtocolError(f"unbalanced brackets in {text!r}")
    parts.append(text[start:].strip())
    return parts


def split_commands(buffer: str) -> tuple[list[str], str]:
    """Cut complete commands out of a received text (commands have no terminator).

    A command ends at the ``)`` that closes its first ``(``.

    Parameters
    ----------
    buffer : str
        Text received so far.

    Returns
    -------
    commands : list of str
        The complete commands, stripped, in order.
    rest : str
        The incomplete tail, to be kept for the next read.
    """
    commands: list[str] = []
    i = 0
    n = len(buffer)
    while i < n:
        open_at = buffer.find("(", i)
        if open_at < 0:
            break
        depth = 0
        end = -1
        for j in range(open_at, n):
            if buffer[j] == "(":
                depth += 1
            elif buffer[j] == ")":
                depth -= 1
                if depth == 0:
                    end = j
                    break
        if end < 0:
            break
        commands.append(buffer[i : end + 1].strip())
        i = end + 1
    return commands, buffer[i:]


def parse_command(command: str) -> tuple[str, list[str], dict[str, str]]:
    """Split ``Name(a,b,k=v)`` into its name, positional and keyword parameters.

    Parameters
    ----------
    command : str
        One complete command.

    Returns
    -------
    name : str
    args : list of str
        Positional parameters as text.
    kwargs : dict of str to str
        Keyword parameters as text.

    Raises
    ------
    RobotProtocolError
        Not of the form ``Name(...)``.
    """
    text = command.strip()
    open_at = text.find("(")
    if open_at <= 0 or not text.endswith(")"):
        raise RobotProtocolError(f"not a command: {command!r}")
    name = text[:open_at].strip()
    args: list[str] = []
    kwargs: dict[str, str] = {}
    for part in split_top_level(text[open_at + 1 : -1]):
        key, eq, value = part.partition("=")
        if eq and key.strip().isidentifier():
            kwargs[key.strip()] = value.strip()
        else:
            args.append(part)
    return name, args, kwargs


# --------------------------------------------------------------------------- replies
@dataclass(frozen=True)
class Reply:
    """One parsed reply ``ErrorID,{values},Name(args);``.

    Parameters
    ----------
    error_id : int
        0 on success.
    values : tuple of str
        The top-level comma-separated entries inside the braces (nested brackets kept as
        text; see :meth:`numbers` and :meth:`json`).
    echo : str
        The command the controller says it answers.
    raw : str
        The whole reply text including the ``;``.
    """

    error_id: int
    values: tuple[str, ...]
    echo: str
    raw: str

    def numbers(self) -> FloatArray:
        """The values as floats, shape (n,).

        Raises
        ------
        RobotProtocolError
            A value is not a number.
        """
        try:
            return np.array([float(v) for v in self.values], dtype=np.float64)
        except ValueError:
            raise RobotProtocolError(f"reply values are not numbers: {self.raw!r}") from None

    def json(self) -> object:
        """The braces' content read as JSON (``GetErrorID``'s nested lists).

        Raises
        ------
        RobotProtocolError
            The content is not valid JSON.
        """
        try:
            return json.loads("[" + ",".join(self.values) + "]")
        except json.JSONDecodeError:
            raise RobotProtocolError(f"reply values are not a list: {self.raw!r}") from None


def format_reply(error_id: int, values: Sequence[float | str], echo: str) -> str:
    """The reply text ``ErrorID,{v1,v2},echo;``.

    Parameters
    ----------
    error_id : int
        The error identifier.
    values : sequence of float or str
        The values inside the braces (strings written as given).
    echo : str
        The command being answered.

    Returns
    -------
    str
    """
    body = ",".join(v if isinstance(v, str) else format_number(v) for v in values)
    return f"{int(error_id)},{{{body}}},{echo};"


def parse_reply(text: str) -> Reply:
    """Parse one reply ``ErrorID,{values},echo;``.

    Parameters
    ----------
    text : str
        One reply, ending in ``;`` (surrounding whitespace ignored).

    Returns
    -------
    Reply

    Raises
    ------
    RobotNotTCPMode
        The text is :data:`NOT_TCP_REPLY`.
    RobotProtocolError
        Anything else that is not of that form (no braces, unbalanced brackets, no
        integer ErrorID, no ``;``).
    """
    raw = text.strip()
    if raw.rstrip(";").strip().lower() == NOT_TCP_REPLY.lower():
        raise RobotNotTCPMode("the controller is not in TCP/IP control mode")
    if not raw.endswith(";"):
        raise RobotProtocolError(f"reply does not end in ';': {text!r}")
    head, comma, rest = raw.partition(",")
    try:
        error_id = int(head.strip())
    except ValueError:
        raise RobotProtocolError(f"reply has no integer ErrorID: {text!r}") from None
    rest = rest.lstrip()
    if not comma or not rest.startswith("{"):
        raise RobotProtocolError(f"reply has no {{values}}: {text!r}")
    depth = 0
    close = -1
    for i, ch in enumerate(rest):
        if ch in "{[":
            depth += 1
        elif ch in "}]":
            depth -= 1
            if depth == 0:
                close = i
                break
    if close < 0:
        raise RobotProtocolError(f"unbalanced braces in reply: {text!r}")
    after = rest[close + 1 :].lstrip()
    if not after.startswith(","):
        raise RobotProtocolError(f"reply has no echo: {text!r}")
    echo = after[1:-1].strip()  # drop the comma and the ';'
    return Reply(error_id, tuple(split_top_level(rest[1:close])), echo, raw)


# --------------------------------------------------------------------------- poses
def pose_to_wire(pose: Frame) -> tuple[float, float, float, float, float, float]:
    """A metric pose as the wire's ``x, y, z, rx, ry, rz``.

    Parameters
    ----------
    pose : Frame
        Tool pose in the robot's base frame, metres.

    Returns
    -------
    tuple of 6 float
        Position in mm and fixed-axis XYZ Euler angles in degrees (``R = Rz·Ry·Rx``).
    """
    if not isinstance(pose, Frame):
        raise TypeError(f"pose must be a Frame, got {type(pose).__name__}")
    try:
        # a Frame's rotation is already checked orthonormal: skip scipy's re-projection
        rot = Rotation.from_matrix(pose.rotation, assume_valid=True)
    except TypeError:  # scipy < 1.15 has no assume_valid
        rot = Rotation.from_matrix(pose.rotation)
    angles = rot.as_euler("xyz", degrees=True)
    x, y, z = (pose.origin * 1000.0).tolist()
    rx, ry, rz = angles.tolist()
    return (x, y, z, rx, ry, rz)


def pose_from_wire(values: ArrayLike) -> Frame:
    """The wire's ``x, y, z, rx, ry, rz`` (mm, fixed-axis XYZ degrees) as a metric pose.

    Parameters
    ----------
    values : array_like, shape (6,)
        Position in mm and fixed-axis XYZ Euler angles in degrees.

    Returns
    -------
    Frame
        Metres and a rotation matrix.
    """
    v = check_vector(values, "values", 6)
    rot = Rotation.from_euler("xyz", v[3:], degrees=True).as_matrix()
    return Frame(rot, v[:3] / 1000.0)


# --------------------------------------------------------------------------- feedback
def pack_frame(**fields: ArrayLike) -> bytes:
    """One 1440-byte feedback frame with the length and test value set.

    Parameters
    ----------
    **fields : array_like
        Values of :data:`FEEDBACK_DTYPE` fields by name (unnamed fields are zero).

    Returns
    -------
    bytes
        ``FRAME_SIZE`` bytes.
    """
    rec = np.zeros(1, dtype=FEEDBACK_DTYPE)
    rec["length"] = FRAME_SIZE
    rec["test_value"] = TEST_VALUE
    for name, value in fields.items():
        if name not in FEEDBACK_DTYPE.names:  # type: ignore[operator]
            raise ValueError(f"no feedback field named {name!r}")
        rec[name] = value
    return rec.tobytes()


class FrameAssembler:
    """Cuts 1440-byte feedback frames out of an arbitrarily chunked byte stream.

    A frame is accepted where the u16 at its byte 0 is :data:`FRAME_SIZE` and the u64 at
    byte 48 is :data:`TEST_VALUE`.  Anything else is skipped: the assembler searches for
    the next test value and realigns on it, so garbage between frames and frames of a
    wrong length cost only themselves.  A frame cut short is recognised when the header
    of the next frame appears inside its 1440 bytes.  When its last 55 bytes could begin
    such a header whose test value has not arrived yet, the frame is held until the
    next 56 bytes have (the start of the next frame, a fraction of a period later), so a
    frame cut short is never handed over whatever the chunking.  The protocol has no
    checksum: bytes corrupted *inside* an aligned frame cannot be detected.

    Attributes
    ----------
    frames : int
        Frames accepted so far.
    skipped_bytes : int
        Bytes discarded while resynchronising.
    bad_frames : int
        Places where the test value was found but the length field was wrong.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.frames = 0
        self.skipped_bytes = 0
        self.bad_frames = 0

    def feed(self, data: bytes) -> list[bytes]:
        """Add received bytes and return the complete frames now available.

        Parameters
        ----------
        data : bytes
            The next chunk of the stream (any length, possibly empty).

        Returns
        -------
        list of bytes
            Each ``FRAME_SIZE`` bytes, in stream order; parse with :func:`parse_frames`.
        """
        buf = self._buf
        buf += data
        out: list[bytes] = []
        pos = 0
        n = len(buf)
        tv = TEST_VALUE_OFFSET
        while n - pos >= FRAME_SIZE:
            if buf[pos + tv : pos + tv + 8] == _TEST_BYTES:
                if buf[pos : pos + 2] == _LENGTH_BYTES:
                    inner = self._next_start(buf, pos, min(n, pos + FRAME_SIZE + tv + 8))
                    if inner < 0:
                        if self._may_start_inside(buf, pos, n):
                            break  # a header may begin in its tail: wait for its test value
                        out.append(bytes(buf[pos : pos + FRAME_SIZE]))
                        pos += FRAME_SIZE
                        continue
                    # another frame starts inside this one: this one was cut short
                    self.bad_frames += 1
                    self.skipped_bytes += inner - pos
                    pos = inner
                    continue
                self.bad_frames += 1
            # realign on the next test value strictly after this position
            j = buf.find(_TEST_BYTES, pos + tv + 1)
            if j < 0:
                # a frame whose test value has not fully arrived starts at n - 55 or later
                keep_from = max(pos + 1, n - (tv + 7))
                self.skipped_bytes += keep_from - pos
                pos = keep_from
                break
            self.skipped_bytes += j - tv - pos
            pos = j - tv
        del buf[:pos]
        self.frames += len(out)
        return out

    @staticmethod
    def _may_start_inside(buf: bytearray, pos: int, n: int) -> bool:
        """Whether a frame header may start in ``(pos, pos + FRAME_SIZE)`` whose test value
        has not fully arrived (``buf[:n]``): what has arrived of it matches."""
        tv = TEST_VALUE_OFFSET
        end = pos + FRAME_SIZE
        s = buf.find(_LENGTH_BYTES[:1], max(pos + 1, n - tv - 7), end)
        while s >= 0:
            have = n - s  # bytes of this candidate that have arrived (>= 1)
            if buf[s : s + min(have, 2)] == _LENGTH_BYTES[: min(have, 2)] and (
                have <= tv or buf[s + tv : n] == _TEST_BYTES[: have - tv]
            ):
                return True
            s = buf.find(_LENGTH_BYTES[:1], s + 1, end)
        return False

    @staticmethod
    def _next_start(buf: bytearray, pos: int, end: int) -> int:
        """Start of a frame header in ``(pos, pos + FRAME_SIZE)`` found before ``end``, or -1."""
        tv = TEST_VALUE_OFFSET
        j = buf.find(_TEST_BYTES, pos + tv + 1, end)
        while j >= 0:
            start = j - tv
            if start >= pos + FRAME_SIZE:
                return -1
            if buf[start : start + 2] == _LENGTH_BYTES:
                return start
            j = buf.find(_TEST_BYTES, j + 1, end)
        return -1


def parse_frames(frames: Sequence[bytes]) -> NDArray[np.void]:
    """Parse frames from :meth:`FrameAssembler.feed` into a structured array.

    Parameters
    ----------
    frames : sequence of bytes
        Each exactly ``FRAME_SIZE`` bytes.

    Returns
    -------
    ndarray of FEEDBACK_DTYPE, shape (n,)
        A writable copy.
    """
    if any(len(f) != FRAME_SIZE for f in frames):
        raise ValueError(f"every frame must be {FRAME_SIZE} bytes")
    return np.frombuffer(b"".join(frames), dtype=FEEDBACK_DTYPE).copy()
