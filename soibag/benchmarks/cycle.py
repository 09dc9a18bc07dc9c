"""The full control cycle per frame: ``rim_cloud`` + tracker + Broyden + MPC, against 8 ms.

A closed-loop run on the simulator (MPC, coffee box and grapefruit from a hard start) is
timed stage by stage by :func:`soibag.pipeline.run_bagging` itself.  The cycle is what a
robot's computer must do per frame once the camera has delivered it: perception, tracking,
the Jacobian update and the controller (the simulated camera's render and the simulator's
step are reported beside it but are the plant, not the controller).  The reference beside
it is the same loop with the MPC solved by its cvxpy/Clarabel reference backend, which a
user would otherwise write.

The tracking stage is then replayed on the fast run's own frames: every rim cloud the
loop's tracker saw, in order, fed to two fresh :class:`~soibag.spr_gmm.SPRTracker` s —
``engine="numpy"`` and ``engine="numba"`` (the loop's own ``"auto"`` when numba is
installed) — in the same process, with their times per frame, their ratio, their largest
node difference and how many frames ran the same EM iterations.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import NDArray

from soibag.accel import numba_available
from soibag.benchmarks.report import format_table
from soibag.hardware.protocols import DepthCamera, RGBDFrame
from soibag.objects import catalogue
from soibag.perception import rim_cloud
from soibag.pipeline import BaggingReport, BaggingTask, LoopConfig, run_bagging
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim, SimDepthCamera
from soibag.spr_gmm import SPRConfig, SPRTracker

__all__ = ["run"]

BUDGET_MS = 8.0
_STAGES = ("perception", "tracking", "jacobian", "control")


class _RecordingCamera:
    """A camera passed through, keeping the rim cloud of each new frame (the tracker's input).

    The loop tracks every frame whose stamp advances, once, in order; the cloud is computed
    as the loop computes it (``rim_cloud`` with the loop's ``depth_offset``).  The copy is
    made inside ``capture``, which the cycle does not count.
    """

    def __init__(self, camera: DepthCamera) -> None:
        self.camera = camera
        self.clouds: list[NDArray[np.float64]] = []
        self._last = -math.inf
        self._offset = LoopConfig().depth_offset

    def capture(self) -> RGBDFrame:
        frame = self.camera.capture()
        if float(frame.stamp) > self._last:
            self._last = float(frame.stamp)
            self.clouds.append(rim_cloud(frame, depth_offset=self._offset))
        return frame


def _run(
    name: str, seed: int, backend: str
) -> tuple[BaggingReport, list[NDArray[np.float64]], BaggingTask]:
    obj = catalogue()[name]
    sim = BagRimSim(**bagging_start(obj, 1000 + seed))
    camera = _RecordingCamera(SimDepthCamera(sim, rng=seed))
    task = BaggingTask(obj, 0.68)
    report = run_bagging(
        sim,
        camera,
        task,
        controller="mpc",
        controller_options={"backend": backend},
        config=LoopConfig(held_points=sim.held_offsets()),  # as closed_loop_trial
        rng=seed,
    )
    return report, camera.clouds, task


def _replay(
    name: str, clouds: list[NDArray[np.float64]], task: BaggingTask
) -> list[str]:
    """Both tracker engines on the loop's clouds: one table row."""
    engines = ("numpy", "numba") if numba_available() else ("numpy",)
    trackers = {
        e: SPRTracker(task.n_x, SPRConfig(engine=e), perimeter=task.perimeter) for e in engines
    }
    times: dict[str, list[float]] = {e: [] for e in engines}
    max_diff = 0.0
    same = 0
    for k, cloud in enumerate(clouds):
        res = {}
        for e, tracker in trackers.items():
            t0 = time.perf_counter()
            res[e] = tracker.update(cloud)
            if k > 0:  # frame 0 builds the ring (init_ring), not a tracking step
                times[e].append(time.perf_counter() - t0)
        a, b = res["numpy"], res[engines[-1]]
        same += int(a.iterations == b.iterations)
        if a.nodes.shape == b.nodes.shape:
            max_diff = max(max_diff, float(np.abs(a.nodes - b.nodes).max(initial=0.0)))
    row = [name, str(len(clouds))]
    for e in ("numpy", "numba"):
        if e in times:
            ms = np.array(times[e]) * 1e3
            row.append(f"{np.median(ms):.2f} / {np.percentile(ms, 95):.2f}")
        else:
            row.append("numba not installed")
    if len(engines) == 2:
        ratio = float(np.median(times["numpy"]) / np.median(times["numba"]))
        row += [f"{ratio:.2f}x", f"{max_diff:.1e}", f"{same} / {len(clouds)}"]
    else:
        row += ["", "", ""]
    return row


def run(quick: bool = False) -> str:
    """Time the cycle per frame with the fast MPC and with the cvxpy reference backend.

    Parameters
    ----------
    quick : bool, optional
        One object instead of two.

    Returns
    -------
    str
        A Markdown table of the median and 95th-percentile time of each stage and of the
        cycle (perception + tracking + Jacobian + control), in ms, and the ratio.
    """
    names = ("coffee_box",) if quick else ("coffee_box", "grapefruit")
    rows = []
    replay_rows = []
    for name in names:
        fast, clouds, task = _run(name, 0, "fast")
        ref = _run(name, 0, "cvxpy")[0]
        replay_rows.append(_replay(name, clouds, task))
        for label, rep in (("fast", fast), ("cvxpy", ref)):
            t, p = rep.timings, rep.timings_p95
            cyc, cyc95 = t["cycle"], p["cycle"]
            rows.append(
                [
                    name,
                    label,
                    str(rep.steps),
                    *(f"{t[s] * 1e3:.2f}" for s in _STAGES),
                    f"{cyc * 1e3:.2f}",
                    f"{cyc95 * 1e3:.2f}",
                    "yes" if cyc95 * 1e3 <= BUDGET_MS else "no",
                    f"{t['capture'] * 1e3:.1f} / {t['arm'] * 1e3:.1f}",
                    "bagged" if rep.success else rep.reason[:30],
                ]
            )
        ratio = ref.timings["cycle"] / fast.timings["cycle"]
        rows.append([name, "ratio cvxpy/fast", "", "", "", "", "", f"{ratio:.1f}", "", "", "", ""])
    head = (
        "full cycle per frame (median ms; p95 of the cycle; budget 8 ms = one CR5 feedback "
        "period); render/sim: the simulated camera and plant, not part of the cycle"
    )
    table = format_table(
        [
            "object",
            "MPC backend",
            "steps",
            "perception",
            "tracking",
            "jacobian",
            "control",
            "cycle",
            "cycle p95",
            "p95 <= 8 ms",
            "render / sim ms",
            "outcome",
        ],
        rows,
    )
    replay = format_table(
        [
            "object",
            "frames",
            "numpy engine median / p95 ms",
            "numba engine median / p95 ms",
            "numba speed-up (medians)",
            "max node difference m",
            "equal EM iterations",
        ],
        replay_rows,
    )
    replay_head = (
        "tracking stage replayed on the fast run's frames (every cloud its tracker saw, in "
        "order; frame 0 builds the ring and is not timed): SPRTracker with each engine"
    )
    return head + "\n" + table + "\n\n" + replay_head + "\n" + replay
