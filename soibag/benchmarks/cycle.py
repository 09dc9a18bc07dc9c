"""The full control cycle per frame: ``rim_cloud`` + tracker + Broyden + MPC, against 8 ms.

Closed-loop runs on the simulator (MPC, each of the paper's four objects from hard starts,
:func:`soibag.scenarios.bagging_start` ``(obj, 1000 + k)``, the bags of the closed_loop
kernel) are timed stage by stage by :func:`soibag.loop.run_bagging` itself, all in one
process.  The cycle is what a robot's computer must do per frame once the camera has
delivered it: perception, tracking, the Jacobian update and the controller (the simulated
camera's render and the simulator's step are reported beside it but are the plant, not the
controller).  The reference beside each run is the same loop from the same start with the
MPC solved by its cvxpy/Clarabel reference backend, which a user would otherwise write.
The summary gives the median of the runs' median cycles, the worst run's median and the
worst run's 95th percentile; a second summary times the same bags seen by two cameras (the
top-down one and :func:`~soibag.sim.camera.side_camera_pose`'s, clouds fused by
:func:`~soibag.loop.run_bagging`), fast backend only.
"""

from __future__ import annotations

import numpy as np

from soibag.benchmarks.report import format_table
from soibag.loop import BaggingReport, BaggingTask, GuardConfig, LoopConfig, run_bagging
from soibag.objects import catalogue
from soibag.scenarios import PAPER_OBJECTS, bagging_start
from soibag.sim import BagRimSim, SimDepthCamera
from soibag.sim.camera import side_camera_pose

__all__ = ["run"]

BUDGET_MS = 8.0
_STAGES = ("perception", "tracking", "jacobian", "control")


def _run(name: str, seed: int, backend: str, *, side: bool = False) -> BaggingReport:
    obj = catalogue()[name]
    sim = BagRimSim(**bagging_start(obj, 1000 + seed))
    cameras = [SimDepthCamera(sim, rng=seed)]
    if side:  # a second camera beside the scene, its cloud fused with the top-down one's
        target = np.r_[obj.centroid[:2], obj.bottom_height - 0.15]
        pose = side_camera_pose(target)
        cameras.append(SimDepthCamera(sim, rng=seed + 1, T_world_camera=pose))
    return run_bagging(
        sim,
        cameras,
        BaggingTask(obj, 0.68),
        controller="mpc",
        controller_options={"backend": backend},
        config=LoopConfig(
            guards=GuardConfig(held_points=sim.held_offsets())
        ),  # as closed_loop_trial
        rng=seed,
    )


def run(quick: bool = False) -> str:
    """Time the cycle per frame with the fast MPC and with the cvxpy reference backend.

    Parameters
    ----------
    quick : bool, optional
        One bag of the coffee box instead of two bags of each paper object.

    Returns
    -------
    str
        A Markdown table of each run's median time of every stage and its cycle
        (perception + tracking + Jacobian + control) and the cycle's 95th percentile, in
        ms, the ratio of the two backends, and the summary over the fast runs.
    """
    names = ("coffee_box",) if quick else PAPER_OBJECTS
    seeds = (0,) if quick else (0, 1)
    rows: list[list[str]] = []
    medians: list[float] = []
    p95s: list[float] = []
    for name in names:
        for seed in seeds:
            fast, ref = _run(name, seed, "fast"), _run(name, seed, "cvxpy")
            for label, rep in (("fast", fast), ("cvxpy", ref)):
                t, p = rep.timings, rep.timings_p95
                rows.append(
                    [
                        name,
                        str(1000 + seed),
                        label,
                        str(rep.steps),
                        *(f"{t[s] * 1e3:.2f}" for s in _STAGES),
                        f"{t['cycle'] * 1e3:.2f}",
                        f"{p['cycle'] * 1e3:.2f}",
                        f"{t['capture'] * 1e3:.1f} / {t['arm'] * 1e3:.1f}",
                        "bagged" if rep.success else rep.reason[:30],
                    ]
                )
            medians.append(fast.timings["cycle"] * 1e3)
            p95s.append(fast.timings_p95["cycle"] * 1e3)
            ratio = ref.timings["cycle"] / fast.timings["cycle"]
            rows.append(
                [name, "", "ratio cvxpy/fast", "", "", "", "", "", f"{ratio:.1f}", "", "", ""]
            )
    head = (
        "full cycle per frame (median ms of each run; p95 of its cycle; budget 8 ms = one "
        "CR5 feedback period); render/sim: the simulated camera and plant, not part of the "
        "cycle"
    )
    table = format_table(
        [
            "object",
            "start",
            "MPC backend",
            "steps",
            "perception",
            "tracking",
            "jacobian",
            "control",
            "cycle",
            "cycle p95",
            "render / sim ms",
            "outcome",
        ],
        rows,
    )
    summary = (
        f"fast backend over {len(medians)} runs: median cycle {np.median(medians):.2f} ms "
        f"(median of the runs' medians), worst run median {max(medians):.2f} ms, worst run "
        f"p95 {max(p95s):.2f} ms; budget {BUDGET_MS:.0f} ms: "
        f"{'met' if max(p95s) <= BUDGET_MS else 'missed'}"
    )
    if not quick:
        # the same bags seen by two cameras: the cycle fuses their clouds
        two = [_run(name, seed, "fast", side=True) for name in names for seed in seeds]
        med2 = [r.timings["cycle"] * 1e3 for r in two]
        p2 = [r.timings_p95["cycle"] * 1e3 for r in two]
        perc = [r.timings["perception"] * 1e3 for r in two]
        summary += (
            f"\nwith a top-down and a side camera (clouds fused), fast backend over "
            f"{len(two)} runs: median cycle {np.median(med2):.2f} ms (perception "
            f"{np.median(perc):.2f} ms), worst run median {max(med2):.2f} ms, worst run p95 "
            f"{max(p2):.2f} ms ({sum(r.success for r in two)}/{len(two)} bagged); budget "
            f"{BUDGET_MS:.0f} ms: {'met' if max(p2) <= BUDGET_MS else 'missed'}"
        )
    return head + "\n" + table + "\n" + summary
