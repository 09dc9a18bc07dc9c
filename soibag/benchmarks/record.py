"""What recording a run costs per frame: JSON lines and MCAP against no recorder, against 2 ms.

One closed-loop run on the simulator (MPC, the coffee box from the hard start of bag
1000, as ``soibag demo --seed 0``) is captured in memory: every record
:func:`~soibag.loop.run_bagging` writes, with the rim cloud of each frame.  The same
sequence of writes is then replayed, in the same process and record by record in turn,
into a JSON-lines :class:`~soibag.loop.RunRecorder` and an MCAP one (``.mcap``: the ROS 2
messages of :mod:`soibag.loop.mcap_log`, the cloud as a ``PointCloud2`` every frame, one
compressed chunk per record, flushed), each write timed (per step, the fastest of five
passes: a shared machine's load comes and goes within a pass, the cost of a record's
data does not): a step record's write is what the loop adds to that control period.  The
reference, no recorder, adds nothing; the cycle (perception + tracking + Jacobian +
controller) of the same run is printed beside it, and the ratio MCAP / JSON lines.  The
target is at most 2 ms added per cycle.  (Whole runs with and without a recorder differ
by less than the noise of a shared machine's loop period, so the writes are timed on
their own.)
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag.benchmarks.report import format_table
from soibag.loop import (
    BaggingReport,
    BaggingTask,
    GuardConfig,
    LoopConfig,
    RunRecorder,
    run_bagging,
)
from soibag.loop.mcap_log import require_mcap
from soibag.objects import catalogue
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim, SimDepthCamera

__all__ = ["BUDGET_MS", "run"]

#: The most a recorder may add to one control period, ms.
BUDGET_MS = 2.0


class _Capture(RunRecorder):
    """A recorder that keeps each write (record and cloud) in memory and writes no file."""

    def __init__(self) -> None:
        super().__init__("capture.jsonl")
        self.writes: list[tuple[dict[str, Any], Any]] = []

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def write(self, record: Mapping[str, Any], *, cloud: ArrayLike | None = None) -> None:
        self.writes.append((dict(record), None if cloud is None else np.array(cloud)))


def _run(recorder: RunRecorder | None, max_steps: int) -> BaggingReport:
    obj = catalogue()["coffee_box"]
    sim = BagRimSim(**bagging_start(obj, 1000))
    return run_bagging(
        sim, SimDepthCamera(sim, rng=0), BaggingTask(obj, 0.68), controller="mpc", rng=0,
        config=LoopConfig(guards=GuardConfig(held_points=sim.held_offsets())),
        max_steps=max_steps, recorder=recorder,
    )  # fmt: skip


def _write_times(
    paths: Mapping[str, Path], writes: list[tuple[dict[str, Any], Any]], repeat: int
) -> dict[str, NDArray[np.float64]]:
    """Each step record's write time (s) into a recorder of each format, the formats
    interleaved record by record; per step, the fastest of ``repeat`` passes."""
    times: dict[str, list[list[float]]] = {fmt: [] for fmt in paths}
    for _ in range(repeat):
        recs = {fmt: RunRecorder(path) for fmt, path in paths.items()}
        for rec in recs.values():
            rec.open()
        for fmt in paths:
            times[fmt].append([])
        for record, cloud in writes:
            for fmt, rec in recs.items():
                t0 = time.perf_counter()
                rec.write(record, cloud=cloud)
                dt = time.perf_counter() - t0
                if record["type"] == "step":
                    times[fmt][-1].append(dt)
        for rec in recs.values():
            rec.close()
    return {fmt: np.min(np.asarray(t), axis=0) for fmt, t in times.items()}


def run(quick: bool = False) -> str:
    """Time a recorder's writes per frame: none, JSON lines and MCAP.

    Parameters
    ----------
    quick : bool, optional
        30 control steps instead of the whole run (at most 120), and one pass.

    Returns
    -------
    str
        A Markdown table of the added time per frame (median, p95, max, ms) and the
        file size of each format, the ratio MCAP / JSON lines, and the verdict on the
        2 ms budget.
    """
    max_steps = 30 if quick else 120
    cap = _Capture()
    rep = _run(cap, max_steps)
    cycle = rep.timings.get("cycle", float("nan")) * 1e3
    rows: list[list[str]] = [["none", "0.00", "0.00", "0.00", "-", "-"]]
    medians: dict[str, float] = {}
    worst = 0.0
    try:
        require_mcap()
        formats: tuple[str, ...] = ("jsonl", "mcap")
    except ImportError as exc:
        formats = ("jsonl",)
        missing = str(exc)
    with tempfile.TemporaryDirectory() as tmp:
        paths = {fmt: Path(tmp) / f"run.{fmt}" for fmt in formats}
        per_step = _write_times(paths, cap.writes, 1 if quick else 5)
        for fmt in formats:
            ms = per_step[fmt] * 1e3
            size = paths[fmt].stat().st_size
            medians[fmt] = float(np.median(ms))
            worst = max(worst, float(np.percentile(ms, 95)))
            rows.append([fmt, f"{np.median(ms):.3f}", f"{np.percentile(ms, 95):.3f}",
                         f"{ms.max():.3f}", f"{size / 1024:.0f}",
                         f"{np.median(ms) / cycle * 100:.0f} %"])  # fmt: skip
        head = (
            f"recorder cost per frame, ms (each step's fastest of {1 if quick else 5} passes), "
            f"over the {rep.steps} steps of one run (coffee box, "
            f"bag 1000, MPC; its median cycle {cycle:.2f} ms; {len(cap.writes)} records, a "
            f"rim cloud of {np.median([len(c) for _, c in cap.writes if c is not None]):.0f} "
            f"points each frame)"
        )
        table = format_table(
            ["recorder", "median", "p95", "max", "file KiB", "median / cycle"], rows
        )
        if "mcap" not in medians:
            return head + "\n" + table + f"\nMCAP not timed: {missing}"
        ratio = medians["mcap"] / medians["jsonl"]
        summary = (
            f"ratio MCAP / JSON lines (median per frame): {ratio:.1f}; budget "
            f"{BUDGET_MS:.0f} ms added per cycle: {'met' if worst <= BUDGET_MS else 'missed'} "
            f"(worst p95 {worst:.3f} ms)"
        )
    return head + "\n" + table + "\n" + summary
