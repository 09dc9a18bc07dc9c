"""The MCAP run log: a simulated run's file read back by the mcap ROS 2 decoder and by ROS 2's
own message definitions (rosbags' typestores), replayed to the JSON-lines report, and cut.

References: ``mcap``'s reader and ``mcap-ros2-support``'s decoder (not our code) decode the
file; ``rosbags`` carries the ROS 2 distributions' message definitions (Humble, Jazzy,
Kilted), against which the schemas are compared and every message is decoded again.
"""

from __future__ import annotations

import json
import shutil
import sys
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from soibag.ellipse_fit import bagging_soi
from soibag.errors import SoibagWarning
from soibag.loop import (
    BaggingReport,
    BaggingTask,
    GuardConfig,
    LoopConfig,
    RunRecorder,
    run_bagging,
)
from soibag.loop.mcap_log import FRAME_ID, RECORD_TOPIC, TOPICS, msg_definition
from soibag.objects import catalogue
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim, SimDepthCamera

mcap_reader = pytest.importorskip("mcap.reader")
mcap_ros2_decoder = pytest.importorskip("mcap_ros2.decoder")
typesys = pytest.importorskip("rosbags.typesys")

BOX = catalogue()["coffee_box"]
# the ROS 2 distributions' definitions (Kilted where this rosbags has it)
STORES = tuple(getattr(typesys.Stores, f"ROS2_{d}") for d in ("HUMBLE", "JAZZY", "KILTED")
               if hasattr(typesys.Stores, f"ROS2_{d}"))  # fmt: skip
REPORT_FIELDS = ("success", "outcome", "reason", "steps", "phases", "final_error", "plan",
                 "controller", "n_replans", "time_s", "timings", "timings_p95", "setup_s",
                 "verdict", "perimeter", "perimeter_source", "perimeter_events")  # fmt: skip


class Tee(RunRecorder):
    """An MCAP recorder that also writes every record to other recorders and keeps each
    write (the record as JSON would give it back, and the cloud)."""

    def __init__(self, path: Path, *others: RunRecorder) -> None:
        super().__init__(path)
        self.others = others
        self.writes: list[tuple[dict[str, Any], np.ndarray | None]] = []

    def write(self, record: Mapping[str, Any], *, cloud: Any = None) -> None:
        for other in self.others:
            other.write(record, cloud=cloud)
        from soibag.loop.record import jsonable

        kept = None if cloud is None else np.array(cloud, dtype=np.float64)
        self.writes.append((json.loads(json.dumps(jsonable(record))), kept))
        super().write(record, cloud=cloud)


@dataclass
class Run:
    report: BaggingReport
    mcap: Path
    jsonl: Path
    unclosed: Path  # the bytes of a recorder never closed, copied when the run ended
    writes: list[tuple[dict[str, Any], np.ndarray | None]]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """A simulated run of 60 steps at most (it bags the box in 59), recorded three ways."""
    tmp = tmp_path_factory.mktemp("mcap")
    sim = BagRimSim(**bagging_start(BOX, 1000))
    open_one = RunRecorder(tmp / "open.mcap")
    with RunRecorder(tmp / "run.jsonl") as jl, Tee(tmp / "run.mcap", jl, open_one) as rec:
        report = run_bagging(sim, SimDepthCamera(sim, rng=0), BaggingTask(BOX, 0.68), rng=0,
                             config=LoopConfig(guards=GuardConfig(held_points=sim.held_offsets())),
                             max_steps=60, recorder=rec)  # fmt: skip
    shutil.copyfile(tmp / "open.mcap", tmp / "unclosed.mcap")  # what a kill would leave
    open_one.close()
    return Run(report, tmp / "run.mcap", tmp / "run.jsonl", tmp / "unclosed.mcap", rec.writes)


def decoded(path: Path) -> list[tuple[Any, Any, Any, Any]]:
    """Every message of the file, decoded by mcap-ros2-support from the file's schemas."""
    with path.open("rb") as fh:
        reader = mcap_reader.make_reader(fh, decoder_factories=[mcap_ros2_decoder.DecoderFactory()])
        return list(reader.iter_decoded_messages(log_time_order=False))


def test_every_message_of_every_channel_decodes(run: Run) -> None:
    assert run.report.steps > 50, run.report.reason  # a run of ~60 steps
    messages = decoded(run.mcap)
    with run.mcap.open("rb") as fh:
        reader = mcap_reader.make_reader(fh)
        header, summary = reader.get_header(), reader.get_summary()
    assert header.profile == "ros2"
    assert {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()} == TOPICS
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    counts = Counter(ch.topic for _, ch, _, _ in messages)
    assert sum(counts.values()) == summary.statistics.message_count  # every one decoded
    kinds = Counter(r["type"] for r, _ in run.writes)
    n = kinds["step"]
    assert n == run.report.steps and kinds["final"] == 1 and kinds["start"] == 1
    assert counts == {
        RECORD_TOPIC: len(run.writes), "/soibag/rim_cloud": n + 1, "/soibag/keypoints": n + 2,
        "/soibag/x_dagger": 1, "/soibag/x_star": 1, "/soibag/bottom_outline": 1,
        "/soibag/plan": kinds["plan"], "/soibag/left/pose": n, "/soibag/right/pose": n,
        "/soibag/left/command": n, "/soibag/right/command": n, "/soibag/phase": n,
        "/soibag/verdict": 1,
    }  # fmt: skip
    # and each decodes again with ROS 2's own definitions (what ros2 bag plays them with),
    # to the same values
    for store in STORES:
        ts = typesys.get_typestore(store)
        for schema, _, msg, ours in messages[:: 7 if store != typesys.Stores.ROS2_JAZZY else 1]:
            theirs = ts.deserialize_cdr(msg.data, schema.name)
            if hasattr(ours, "header"):
                assert theirs.header.frame_id == ours.header.frame_id == FRAME_ID
                stamp = theirs.header.stamp.sec * 10**9 + theirs.header.stamp.nanosec
                assert stamp == msg.log_time  # the record's time on its messages
            if schema.name == "std_msgs/msg/String":
                assert theirs.data == ours.data
            elif schema.name == "geometry_msgs/msg/PoseArray":
                assert [p.position.z for p in theirs.poses] == [p.position.z for p in ours.poses]
            elif schema.name == "sensor_msgs/msg/PointCloud2":
                assert bytes(theirs.data) == bytes(ours.data)
    times = [msg.log_time for _, _, msg, _ in messages]
    assert times == sorted(times)


def test_the_point_clouds_decode_to_the_rim_clouds_written(run: Run) -> None:
    clouds = [c for _, c in run.writes if c is not None]
    got = [m for _, ch, _, m in decoded(run.mcap) if ch.topic == "/soibag/rim_cloud"]
    assert len(got) == len(clouds) > 50
    for msg, cloud in zip(got, clouds, strict=True):
        assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
            ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]  # fmt: skip
        assert (msg.height, msg.width, msg.point_step, msg.is_bigendian) == (1, len(cloud), 12,
                                                                             False)  # fmt: skip
        assert msg.row_step == 12 * len(cloud) and len(cloud) > 100
        xyz = np.frombuffer(bytes(msg.data), dtype="<f4").reshape(-1, 3)
        np.testing.assert_array_equal(xyz, cloud.astype(np.float32))


def test_the_rings_arms_phase_and_verdict_are_the_records(run: Run) -> None:
    records = [r for r, _ in run.writes]
    by: dict[str, list[Any]] = {}
    for _, ch, _, m in decoded(run.mcap):
        by.setdefault(ch.topic, []).append(m)

    def xyz(msg: Any) -> np.ndarray:
        return np.array([[p.position.x, p.position.y, p.position.z] for p in msg.poses])

    start = records[0]
    steps = [r for r in records if r["type"] == "step"]
    final = next(r for r in records if r["type"] == "final")
    rings = [start["x0"], *(r["estimate"] for r in steps), final["estimate"]]
    assert len(by["/soibag/keypoints"]) == len(rings)
    for msg, ring in zip(by["/soibag/keypoints"], rings, strict=True):
        np.testing.assert_array_equal(xyz(msg), ring)
        assert all((p.orientation.x, p.orientation.w) == (0.0, 1.0) for p in msg.poses)
    # x† and x*: the task's bagging SOI, computed here
    soi = bagging_soi(BOX.bottom_vertices(), 0.68, 32)
    np.testing.assert_allclose(xyz(by["/soibag/x_dagger"][0]), soi.x_dagger, atol=1e-9)
    np.testing.assert_allclose(xyz(by["/soibag/x_star"][0]), soi.x_star, atol=1e-9)
    np.testing.assert_array_equal(xyz(by["/soibag/bottom_outline"][0]), BOX.bottom_vertices())
    assert run.report.plan is not None
    np.testing.assert_array_equal(xyz(by["/soibag/plan"][-1]),
                                  run.report.plan.waypoints.reshape(-1, 3))  # fmt: skip
    for i, arm in enumerate(("left", "right")):
        for msg, r in zip(by[f"/soibag/{arm}/pose"], steps, strict=True):
            p = np.asarray(r["poses"][6 * i : 6 * i + 6])
            pos, q = msg.pose.position, msg.pose.orientation
            np.testing.assert_array_equal([pos.x, pos.y, pos.z], p[:3])
            back = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_rotvec()
            np.testing.assert_allclose(back, p[3:], atol=1e-12)
        for msg, r in zip(by[f"/soibag/{arm}/command"], steps, strict=True):
            lin, ang = msg.twist.linear, msg.twist.angular
            np.testing.assert_array_equal([lin.x, lin.y, lin.z, ang.x, ang.y, ang.z],
                                          r["command"][6 * i : 6 * i + 6])  # fmt: skip
    assert [m.data for m in by["/soibag/phase"]] == [p.value for p in run.report.phases]
    verdict = json.loads(by["/soibag/verdict"][0].data)
    rep = run.report
    assert (verdict["success"], verdict["outcome"], verdict["reason"], verdict["steps"]) == (
        rep.success, rep.outcome.value, rep.reason, rep.steps)  # fmt: skip
    assert rep.verdict is not None and verdict["verdict"]["clearance"] == rep.verdict.clearance


def same_report(a: BaggingReport, b: BaggingReport) -> None:
    for f in REPORT_FIELDS:
        if f == "plan":
            assert (a.plan is None) == (b.plan is None)
            if a.plan is not None and b.plan is not None:
                np.testing.assert_array_equal(a.plan.waypoints, b.plan.waypoints)
            continue
        assert getattr(a, f) == getattr(b, f), f
    for f in ("estimates", "errors", "commands"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


def test_the_mcap_replays_to_the_jsonl_report(run: Run) -> None:
    assert RunRecorder.load(run.mcap) == RunRecorder.load(run.jsonl)
    same_report(RunRecorder.replay(run.mcap), RunRecorder.replay(run.jsonl))
    same_report(RunRecorder.replay(run.mcap), run.report)


def test_an_unclosed_recorder_reads_back_every_record(run: Run) -> None:
    """A recorder never closed (the process killed): no summary, no footer; every record
    written before the kill reads back, with a warning and no traceback."""
    with pytest.warns(SoibagWarning, match=r"cut short \(it ends inside a record\)"):
        records = RunRecorder.load(run.unclosed)
    assert records == RunRecorder.load(run.jsonl)
    with pytest.warns(SoibagWarning):
        same_report(RunRecorder.replay(run.unclosed), run.report)


def test_a_truncated_file_reads_back_everything_before_the_cut(run: Run, tmp_path: Path) -> None:
    data = run.mcap.read_bytes()
    full = RunRecorder.load(run.jsonl)
    with run.mcap.open("rb") as fh:
        chunks = mcap_reader.make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) == len(full)  # one chunk per record, the record last in it
    last_end = chunks[-1].chunk_start_offset + chunks[-1].chunk_length
    cuts = [9, chunks[0].chunk_start_offset + 5, *(int(f * len(data)) for f in (0.3, 0.6, 0.9)),
            last_end + 3, len(data) - 20]  # fmt: skip
    got_before = -1
    for cut in cuts:
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(data[:cut])
        # the reference: the records whose chunk ends before the cut (the file's own index)
        n = sum(c.chunk_start_offset + c.chunk_length <= cut for c in chunks)
        with pytest.warns(SoibagWarning, match=f"cut short .* read the {n} records before"):
            records = RunRecorder.load(path)
        assert records == full[:n], cut
        assert n >= got_before
        got_before = n
        if n == 0:
            with pytest.warns(SoibagWarning), pytest.raises(ValueError, match="no 'start' record"):
                RunRecorder.replay(path)
            continue
        with pytest.warns(SoibagWarning):
            rep = RunRecorder.replay(path)
        if n == len(full):  # only the index and footer were cut
            same_report(rep, run.report)
        else:
            assert rep.outcome.value == "interrupted" and not rep.success
            assert rep.steps == sum(r["type"] == "step" for r in full[:n])
    assert got_before == len(full)  # the last cuts leave every record


def test_the_schemas_are_ros2s_definitions() -> None:
    """Each schema parses, with rosbags, to the fields (names, types, constants) that
    ROS 2 Humble, Jazzy and Kilted define for the type and every type it uses."""
    assert len(STORES) >= 2
    checked = set()
    for datatype in sorted(set(TOPICS.values())):
        text = msg_definition(datatype)
        ours = typesys.get_types_from_msg(text, datatype)
        assert datatype in ours
        checked |= set(ours)
        for store in STORES:
            ts = typesys.get_typestore(store)
            for name, fields in ours.items():
                assert fields == ts.fielddefs[name], (store, name)
        lines = text.splitlines()
        assert "=" * 80 not in lines[0] and not any(ln.startswith("#") for ln in lines)
        deps = [ln.removeprefix("MSG: ") for ln in lines if ln.startswith("MSG: ")]
        assert len(deps) == len(set(deps)) == len(ours) - 1  # each type once
        assert all("/msg/" not in d for d in deps)  # as ros2 bag names them
    assert len(checked) == 13  # the 5 message types and the 8 they use
    assert "float64 w 1" in msg_definition("geometry_msgs/Quaternion")  # defaults kept
    with pytest.raises(ValueError, match="not one of the log's message types"):
        msg_definition("sensor_msgs/msg/Image")


def write_records(path: Path, records: list[dict[str, Any]]) -> None:
    with RunRecorder(path) as rec:
        for r in records:
            rec.write(r)


def test_write_refuses_bad_records_and_clouds(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "r.mcap")
    assert rec.format == "mcap" and RunRecorder(tmp_path / "r.jsonl").format == "jsonl"
    with rec:
        with pytest.raises(TypeError, match="'type'"):
            rec.write({"kind": "step"})
        with pytest.raises(TypeError, match="'type'"):
            rec.write(["start"])  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="cloud"):
            rec.write({"type": "note"}, cloud=np.full((4, 3), np.nan))
        with pytest.raises(ValueError, match="cloud"):
            rec.write({"type": "note"}, cloud=np.zeros((4, 2)))
        rec.write({"type": "note", "text": "an empty cloud is a cloud"}, cloud=np.zeros((0, 3)))
        rec.write({"type": "start"})  # records that make no report: no verdict, no error
        rec.write({"type": "end"})
    assert [r["type"] for r in RunRecorder.load(tmp_path / "r.mcap")] == ["note", "start", "end"]
    assert not any(ch.topic == "/soibag/verdict" for _, ch, _, _ in decoded(tmp_path / "r.mcap"))
    clouds = [m for _, ch, _, m in decoded(tmp_path / "r.mcap") if ch.topic == "/soibag/rim_cloud"]
    assert len(clouds) == 1 and clouds[0].width == 0 and bytes(clouds[0].data) == b""


def test_load_refuses_what_is_not_a_run_log(tmp_path: Path) -> None:
    text = tmp_path / "text.mcap"
    text.write_text('{"type": "start"}\n')
    with pytest.raises(ValueError, match="not an MCAP file"):
        RunRecorder.load(text)
    binary = tmp_path / "run.jsonl"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="not a RunRecorder file"):
        RunRecorder.replay(binary)
    empty = tmp_path / "empty.mcap"  # killed before its first byte
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="no 'start' record"):
        RunRecorder.replay(empty)
    # someone else's MCAP (no soibag records), and one whose record topic is not a String
    from mcap.writer import Writer

    for name, topic, schema in (("other", "/camera/points", "std_msgs/msg/String"),
                                ("json", RECORD_TOPIC, "soibag/Record")):  # fmt: skip
        with (tmp_path / f"{name}.mcap").open("wb") as fh:
            w = Writer(fh)
            w.start(profile="ros2")
            sid = w.register_schema(schema, "jsonschema", b"{}")
            cid = w.register_channel(topic, "json", sid)
            w.add_message(cid, log_time=1, data=b'{"type": "start"}', publish_time=1)
            w.finish()
    with pytest.raises(ValueError, match="no /soibag/record channel"):
        RunRecorder.load(tmp_path / "other.mcap")
    with pytest.raises(ValueError, match="not a CDR std_msgs/msg/String channel"):
        RunRecorder.load(tmp_path / "json.mcap")


def test_without_the_extra_the_error_names_it(tmp_path: Path, run: Run,
                                              monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    monkeypatch.setitem(sys.modules, "mcap_ros2.decoder", None)  # import raises ImportError
    with pytest.raises(ImportError, match=r'pip install "soibag\[mcap\]"'):
        RunRecorder(tmp_path / "run.mcap")  # before anything runs
    with pytest.raises(ImportError, match=r"soibag\[mcap\]"):
        RunRecorder.load(run.mcap)
    RunRecorder(tmp_path / "run.jsonl")  # JSON lines need nothing


def test_the_recorder_benchmark_prints_each_format_and_the_ratio() -> None:
    """A smoke run of `soibag bench kernels --only record` (its figures are not checked)."""
    from soibag.benchmarks.record import run as bench

    text = bench(quick=True)
    rows = {ln.split("|")[1].strip() for ln in text.splitlines() if ln.startswith("| ")}
    assert {"none", "jsonl", "mcap"} <= rows
    assert "ratio MCAP / JSON lines (median per frame)" in text and "budget 2 ms" in text
