"""Closed-loop bagging success: MPC, IBVS, SSVS and a straight raise from hard starts.

Each of the paper's four objects is bagged from ``n`` randomised bags and hard starts
(:func:`soibag.scenarios.bagging_start`: rim 5–8 cm off-centre, grasps 13–18 cm apart,
12–18 cm below the object) by :func:`soibag.pipeline.run_bagging` with each controller;
the same seeds (bag, start, camera noise, planner) for every controller.  Success is the
pipeline's verdict from the tracked rim; the simulator's ground truth is judged by the
same criteria beside it (``truth`` column) as a check of the camera-side verdict.

The reference beside the MPC: the paper's baselines IBVS and SSVS (same Jacobian
estimate, saturation and loop, static goals ``x†`` then ``x*``), and a straight raise of
both arms (no perception in the loop beyond knowing when the rim is high enough).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag.benchmarks.report import format_table
from soibag.control import MPCSolution
from soibag.loop import (
    BaggingTask,
    GuardConfig,
    LoopConfig,
    Outcome,
    judge_bagging,
    run_bagging,
)
from soibag.objects import BaggableObject, catalogue
from soibag.scenarios import PAPER_OBJECTS, bagging_start
from soibag.sim import BagRimSim, SimDepthCamera

__all__ = [
    "ClosedLoopOutcome",
    "StraightRaise",
    "closed_loop_trial",
    "ground_truth_verdict",
    "run",
]

FloatArray = NDArray[np.float64]

CONTROLLERS: tuple[str, ...] = ("mpc", "ibvs", "ssvs", "raise")


class StraightRaise:
    """The naive baseline: raise both arms straight up until the rim is at the goal height.

    Parameters
    ----------
    n_x : int
        Number of keypoints.
    speed : float, optional
        Rise per control period, m.

    Notes
    -----
    A :class:`~soibag.control.ShapeController` that ignores the Jacobian and the shape of
    the targets: ``u`` lifts both tool points by ``min(speed, Δz)``, where ``Δz`` is the
    mean height of the last target minus that of the rim.  Its ``horizon`` is long, so the
    last target is the goal ``x*``.
    """

    horizon = 10_000
    follows_path = True

    def __init__(self, n_x: int, *, speed: float = 0.005) -> None:
        self.n_x = n_x
        self.speed = speed

    def reset(self) -> None:
        """Nothing to forget."""

    def solve(self, x: ArrayLike, J: ArrayLike, targets: ArrayLike) -> MPCSolution:
        """Lift both arms toward the goal's mean height.

        Parameters
        ----------
        x : array_like, shape (n_x, 3)
            Tracked rim, m.
        J : array_like, shape (3 n_x, 12)
            Ignored.
        targets : array_like, shape (h, n_x, 3)
            Only the last one's mean height is used, m.

        Returns
        -------
        MPCSolution
        """
        t0 = time.perf_counter()
        xr = np.asarray(x, dtype=np.float64)
        tg = np.asarray(targets, dtype=np.float64)
        dz = float(np.clip(tg[-1, :, 2].mean() - xr[:, 2].mean(), 0.0, self.speed))
        u = np.zeros(12)
        u[2] = u[8] = dz
        return MPCSolution(
            u=u,
            u_seq=u[None].copy(),
            predicted=(xr + np.array([0.0, 0.0, dz]))[None],
            cost=0.0,
            status="raise",
            solve_time_s=time.perf_counter() - t0,
        )


def ground_truth_verdict(sim: BagRimSim, obj: BaggableObject, gamma: float) -> bool:
    """The success criteria on the simulator's true rim (enclosure and height).

    Parameters
    ----------
    sim : BagRimSim
        After the run.
    obj : BaggableObject
        The object.
    gamma : float
        The task's lift, m.

    Returns
    -------
    bool
    """
    v = judge_bagging(sim.rim(), obj.bottom_vertices(), gamma=gamma)
    return v.enclosed and v.clearance >= 0.5 * gamma


@dataclass(frozen=True, repr=False)
class ClosedLoopOutcome:
    """One closed-loop trial.

    Attributes
    ----------
    success : bool
        The pipeline's verdict, from the tracked rim.
    truth : bool
        The same criteria on the simulator's true rim (:func:`ground_truth_verdict`).
    steps : int
        Control periods run.
    time_s : float
        Wall time of the run, s.
    reason : str
        The report's reason.
    final_error : float
        Mean keypoint distance to the goal at the end, m.
    outcome : Outcome
        What the run came to (the report's :attr:`~soibag.loop.BaggingReport.outcome`).
    """

    success: bool
    truth: bool
    steps: int
    time_s: float
    reason: str
    final_error: float
    outcome: Outcome

    __repr__ = summary_repr


def closed_loop_trial(
    obj: BaggableObject,
    seed: int,
    controller: str,
    *,
    start_seed: int | None = None,
    controller_options: Mapping[str, Any] | None = None,
    loop_options: Mapping[str, Any] | None = None,
) -> ClosedLoopOutcome:
    """Bag ``obj`` once from a randomised hard start in the simulator.

    Parameters
    ----------
    obj : BaggableObject
        The object.
    seed : int
        Seed of the camera noise and the planner.
    controller : str
        A registered controller name, or ``"raise"`` for :class:`StraightRaise`.
    start_seed : int, optional
        Seed of the start and the bag (:func:`soibag.scenarios.bagging_start`); default
        ``seed``.
    controller_options : mapping, optional
        The controller's keyword arguments (``run_bagging``'s ``controller_options``).
    loop_options : mapping, optional
        Loop settings by dotted name (:meth:`~soibag.loop.LoopConfig.with_options`:
        ``{"supervisor": "path", "gate.enabled": False}``), applied over the grippers'
        geometry the loop is told.

    Returns
    -------
    ClosedLoopOutcome

    Raises
    ------
    ValueError, TypeError
        An unknown section or field in ``loop_options``, or a bad value (before anything
        runs).
    """
    sim = BagRimSim(**bagging_start(obj, seed if start_seed is None else start_seed))
    camera = SimDepthCamera(sim, rng=seed)
    opts = dict(controller_options or {})
    ctrl: Any = StraightRaise(32, **opts) if controller == "raise" else controller
    # the loop is told the grippers' geometry, as a user states theirs
    config = LoopConfig(guards=GuardConfig(held_points=sim.held_offsets())).with_options(
        dict(loop_options or {})
    )
    rep = run_bagging(
        sim,
        camera,
        BaggingTask(obj, 0.68),
        controller=ctrl,
        config=config,
        rng=seed,
        controller_options=None if controller == "raise" else opts,
    )
    return ClosedLoopOutcome(
        success=bool(rep.success),
        truth=ground_truth_verdict(sim, obj, 0.05),
        steps=int(rep.steps),
        time_s=float(rep.time_s),
        reason=str(rep.reason),
        final_error=float(rep.final_error),
        outcome=rep.outcome,
    )


def _one(obj: BaggableObject, seed: int, controller: str) -> tuple[bool, bool, int, float]:
    # bag k: the start and bag from 1000 + k, camera noise and planner from k (as
    # `soibag demo --seed k`)
    out = closed_loop_trial(obj, seed, controller, start_seed=1000 + seed)
    return out.success, out.truth, out.steps, out.time_s


def run(quick: bool = False) -> str:
    """Bag the four paper objects from hard starts with each controller.

    Parameters
    ----------
    quick : bool, optional
        One bag per object instead of eight (a smoke run).

    Returns
    -------
    str
        A Markdown table: per object and controller, the successes (camera-side verdict),
        the successes by the ground truth, and the median number of steps; then the wall
        time.
    """
    n = 1 if quick else 8
    t0 = time.perf_counter()
    rows = []
    totals = {c: [0, 0] for c in CONTROLLERS}
    for name in PAPER_OBJECTS:
        obj = catalogue()[name]
        row: list[object] = [name]
        for c in CONTROLLERS:
            res = [_one(obj, seed, c) for seed in range(n)]
            ok = sum(r[0] for r in res)
            truth = sum(r[1] for r in res)
            totals[c][0] += ok
            totals[c][1] += truth
            row.append(f"{ok}/{n} ({truth}) {int(np.median([r[2] for r in res]))}")
        rows.append(row)
    rows.append(["all", *(f"{totals[c][0]}/{4 * n} ({totals[c][1]})" for c in CONTROLLERS)])
    wall = time.perf_counter() - t0
    head = (
        f"closed-loop bagging from hard starts ({n} randomised bags per object; cell: "
        "successes (by the simulator's ground truth) median steps)"
    )
    table = format_table(["object", *CONTROLLERS], rows)
    return f"{head}\n{table}\nwall time {wall:.0f} s on one process"
