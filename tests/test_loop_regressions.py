"""Regression tests of two defects of the loop before it had explicit phases (issue 18).

Both fail on the single-class loop this package replaced (checked by hand against it):

* after a re-plan, the waypoint-skip timer kept counting from the old path, so a rim stuck
  on the new path had a waypoint skipped after a few steps instead of ``path.skip_steps``;
* a goal re-centred under the old plan overrode the new plan's ``G[-1]``.

Both drive a :class:`~soibag.loop.BaggingController` through its public ``step`` with rims
given directly (``estimated=True``) and a controller that records the targets it is given.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq

from soibag.control import MPCSolution
from soibag.geometry import ellipse_perimeter, signed_clearance
from soibag.loop import BaggingController, BaggingTask, GateConfig, LoopConfig, Outcome, Phase
from soibag.objects import catalogue

OBJ = catalogue()["coffee_box"]  # bottom at z = 0.4 m
POSES = np.r_[[-0.1, 0.0, 0.28], [0.0] * 3, [0.1, 0.0, 0.28], [0.0] * 3]


def rim(cx: float, cy: float, z: float, ratio: float = 0.6, n: int = 32) -> NDArray[np.float64]:
    """A planar elliptic rim of the bag's perimeter 0.68 m."""
    a = brentq(lambda a: ellipse_perimeter(a, ratio * a) - 0.68, 0.01, 1.0)
    t = 2 * np.pi * np.arange(n) / n
    return np.column_stack([cx + a * np.cos(t), cy + ratio * a * np.sin(t), np.full(n, z)])


def saddle(cx: float, cy: float, z: float) -> NDArray[np.float64]:
    """A rim off the stable manifold: its projection, a new plan's start, is 2.5 cm away."""
    x = rim(cx, cy, z)
    x[:, 2] += 0.025 * np.cos(4 * np.pi * np.arange(32) / 32)
    return x


class Recorder:
    """A controller that commands nothing and keeps the targets it is given."""

    horizon = 10
    follows_path = True

    def __init__(self) -> None:
        self.targets: list[NDArray[np.float64]] = []

    def reset(self) -> None:
        pass

    def solve(self, x: object, J: object, targets: object) -> MPCSolution:
        self.targets.append(np.array(targets, dtype=np.float64))
        z = np.zeros((self.horizon, 12))
        pred = np.repeat(np.asarray(x, dtype=np.float64)[None], self.horizon, axis=0)
        return MPCSolution(z[0], z, pred, 0.0, "recorded", 0.0)


def controller(rec: Recorder) -> BaggingController:
    cfg = LoopConfig(gate=GateConfig(enabled=False))
    bc = BaggingController(BaggingTask(OBJ, 0.68), controller=rec, config=cfg, rng=0)
    bc.set_jacobian(np.zeros((96, 12)))
    bc.step(rim(0.06, 0.0, 0.28), POSES, estimated=True)  # plans from this rim
    return bc


def test_a_replan_restarts_the_waypoint_skip_timer() -> None:
    bc = controller(Recorder())
    assert bc.plan_result is not None
    G = bc.plan_result.waypoints
    stuck = G[3] + np.array([0.0, 0.0, -0.011])  # just over waypoint_tol from waypoint 3
    steps = bc.config.path.skip_steps
    for _ in range(steps - 3):  # the skip timer runs to skip_steps − 3
        bc.step(stuck, POSES, estimated=True)
    assert bc.state is not None and bc.state.n_skips == 0 and bc.n_replans == 0
    far = saddle(-0.06, 0.04, 0.27)  # > replan_distance from what is left of G
    skipped_at = None
    for k in range(steps + 1):
        bc.step(far, POSES, estimated=True)
        if bc.state.n_skips and skipped_at is None:
            skipped_at = k
    assert bc.n_replans == 1
    # a fresh timer: the first skip on the new path comes after skip_steps steps of no
    # progress, not after the 3 the old path's timer had left (the defect)
    assert skipped_at == steps


def test_a_replan_drops_the_old_plans_recentred_goal() -> None:
    rec = Recorder()
    bc = controller(rec)
    assert bc.plan_result is not None and bc.state is not None
    G = bc.plan_result.waypoints
    V = OBJ.bottom_vertices()[:, :2]
    low = G[-1] + np.array([0.0, 0.0, -0.015])
    s = brentq(lambda s: signed_clearance(V, low[:, :2] + [s, 0.0]) - 0.0015, 0.0, 0.2)
    fed = low + np.array([s, 0.0, 0.0])  # at the goal, the outline inside by 1.5 mm only
    for _ in range(90):
        bc.step(fed, POSES, estimated=True)
        if bc.state.n_centred:
            break
    assert bc.state.n_centred == 1  # the goal became the rim's own shape, 1.5 cm low
    assert rec.targets[-1][-1][:, 2].mean() < G[-1][:, 2].mean() - 0.01
    bc.step(saddle(-0.06, 0.04, 0.27), POSES, estimated=True)
    assert bc.n_replans == 1 and bc.state.centred is None
    G2 = bc.plan_result.waypoints
    for _ in range(10):
        bc.step(G2[-1], POSES, estimated=True)
        if bc.phase.terminal:  # (the recorder's zero commands make the loop idle too)
            break
    assert bc.phase is Phase.DONE and bc.state.outcome is Outcome.BAGGED
    np.testing.assert_allclose(rec.targets[-1][-1], G2[-1], atol=1e-9)  # the new plan's goal
