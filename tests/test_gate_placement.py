"""The encircle gate's fallback: a rim stalled under it is placed for clearance (issue 9).

Root cause of the MPC's miss on the triangular prism (bag 1) and of ``bagging_start(coffee
box, 0)``: a rim held by two grasps stays a lens that cannot take ``x†``'s shape; the
least-squares match to ``x†`` centres that lens on the outline's centroid, which for a
pointed outline leaves one vertex on the rim, so the gate never opened.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from soibag.objects import catalogue
from soibag.pipeline import (
    BaggingController,
    BaggingTask,
    LoopConfig,
    encircle_placement,
    judge_bagging,
    paced_targets,
    points_in_polygon,
    polygon_distance,
    signed_clearance,
)
from soibag.planning import SOIPlan

PRISM = catalogue()["triangular_prism"]
V = PRISM.bottom_vertices()


def ellipse(a: float, b: float, n: int = 32, z: float = 0.0) -> np.ndarray:
    t = 2 * np.pi * np.arange(n) / n
    return np.column_stack([a * np.cos(t), b * np.sin(t), np.full(n, z)])


def moved(x: np.ndarray, shift: np.ndarray, angle: float) -> np.ndarray:
    c = x.mean(axis=0)
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    return (x - c) @ rot.T + c + shift


def test_signed_clearance_by_hand() -> None:
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert signed_clearance([[0.5, 0.5]], square) == pytest.approx(0.5)
    assert signed_clearance([[0.5, 0.2], [0.5, 0.5]], square) == pytest.approx(0.2)
    assert signed_clearance([[0.5, 0.5], [1.3, 0.5]], square) == pytest.approx(-0.3)


def test_placement_of_one_point_in_a_regular_polygon_is_its_apothem() -> None:
    # closed form: one point's best clearance in a regular n-gon of circumradius R is the
    # apothem R cos(pi/n), reached by centring it
    R, n = 0.1, 64
    ring = ellipse(R, R, n)[:, :2]
    shift, angle, clear = encircle_placement(ring, [[0.03, -0.02]], max_angle=0.0, tol=1e-6)
    assert clear == pytest.approx(R * math.cos(math.pi / n), abs=2e-4)
    np.testing.assert_allclose(shift, [0.03, -0.02], atol=2e-3)
    assert angle == 0.0


def test_placement_against_brute_force_grid() -> None:
    ring = ellipse(0.11, 0.072)[:, :2]
    v = V[:, :2]
    shift, angle, clear = encircle_placement(ring, v)
    # the returned motion is what it says
    assert signed_clearance(v, moved(ring, shift, angle)) == pytest.approx(clear, abs=1e-12)
    assert clear >= signed_clearance(v, ring)
    grid = max(
        signed_clearance(v, moved(ring, np.array([dx, dy]), th))
        for dx, dy, th in itertools.product(
            np.linspace(-0.05, 0.05, 26), np.linspace(-0.05, 0.05, 26), np.linspace(-0.5, 0.5, 11)
        )
    )
    assert clear >= grid - 1e-3  # the grid's step: 4 mm and 0.1 rad


def test_placement_bad_input() -> None:
    with pytest.raises(ValueError, match="ring"):
        encircle_placement(np.zeros((2, 2)), V[:, :2])
    with pytest.raises(ValueError, match="ring"):
        encircle_placement(np.full((8, 2), np.nan), V[:, :2])
    with pytest.raises(ValueError, match="outline"):
        encircle_placement(ellipse(0.1, 0.1)[:, :2], np.zeros((3, 3)))
    with pytest.raises(ValueError, match="max_shift"):
        encircle_placement(ellipse(0.1, 0.1)[:, :2], V[:, :2], max_shift=-1.0)


def _gate_plan(zb: float) -> SOIPlan:
    # x†: a wide circle under the bottom (what the SOI asks); x*: above it
    xd = ellipse(0.13, 0.13, z=zb - 0.05)
    up = np.array([0.0, 0.0, 0.05])
    return _plan(np.stack([xd - up, xd]), np.stack([xd, xd + up, xd + 2 * up]))


def _plan(pre: np.ndarray, bag: np.ndarray) -> SOIPlan:
    """A successful plan of the two stages (``bag[0]`` is ``pre[-1]``, x†)."""
    return SOIPlan(
        pre_bagging=pre,
        bagging=bag,
        waypoints=np.concatenate([pre, bag[1:]]),
        success=True,
        time_s=0.0,
    )


def test_a_lens_stalled_under_the_gate_is_placed_for_clearance() -> None:
    # the regression: a two-grasp lens centred on the prism's centroid (what matching x†
    # in least squares does) clears the apex by less than the gate asks; held there, the
    # old loop asked for x† forever and gave up
    cfg = LoopConfig()
    assert cfg.encircle_fraction is not None
    bc = BaggingController(BaggingTask(PRISM, 0.68), config=cfg)
    zb = float(V[:, 2].min())
    bc.plan_result = _gate_plan(zb)
    x = ellipse(0.11, 0.072, z=zb - 0.06)
    need = cfg.encircle_fraction * polygon_distance(V[:, :2], bc.plan_result.pre_bagging[-1][:, :2])
    assert bool(np.all(points_in_polygon(V[:, :2], x[:, :2])))
    assert signed_clearance(V[:, :2], x[:, :2]) < need  # the gate stays shut
    first = bc._targets(x)
    assert not bc.encircles
    for _ in range(cfg.stall_steps):  # the rim does not move: x† cannot be matched
        np.testing.assert_allclose(bc._targets(x), first)
    placed = bc._targets(x)[0]
    # now the target is the lowered x† moved horizontally (the shape asked for is kept) ...
    step = placed - first[0]
    np.testing.assert_allclose(step, np.broadcast_to(step[0], step.shape), atol=1e-12)
    assert step[0, 2] == pytest.approx(0.0, abs=1e-12) and np.linalg.norm(step[0]) > 0.005
    # ... so that its centre is where the rim's own shape clears the outline enough for
    # the gate to open
    there = x + (placed.mean(axis=0) - x.mean(axis=0)) * [1.0, 1.0, 0.0]
    assert signed_clearance(V[:, :2], there[:, :2]) >= need
    bc._targets(there)
    assert bc.encircles  # arriving there opens the gate


def test_no_placement_when_no_shift_of_the_shape_encircles() -> None:
    # a lens too narrow for the outline must widen: the target stays the lowered x†
    bc = BaggingController(BaggingTask(PRISM, 0.68))
    zb = float(V[:, 2].min())
    bc.plan_result = _gate_plan(zb)
    x = ellipse(0.11, 0.04, z=zb - 0.06)
    first = bc._targets(x)
    for _ in range(bc.config.stall_steps + 3):
        np.testing.assert_allclose(bc._targets(x), first)


def test_judge_bagging_enclose_margin_by_hand() -> None:
    # a 0.2 m square rim 4 cm above a bottom vertex 5 mm from its nearest edge
    rim = np.array([[-0.1, -0.1, 0.44], [0.1, -0.1, 0.44], [0.1, 0.1, 0.44], [-0.1, 0.1, 0.44]])
    v = np.array([[0.095, 0.0, 0.4], [0.0, 0.0, 0.4]])
    assert judge_bagging(rim, v, gamma=0.05).success
    assert judge_bagging(rim, v, gamma=0.05, enclose_margin=0.004).success
    tight = judge_bagging(rim, v, gamma=0.05, enclose_margin=0.006)
    assert not tight.enclosed and not tight.success and "by 6 mm" in tight.reason
    with pytest.raises(ValueError, match="enclose_margin"):
        judge_bagging(rim, v, gamma=0.05, enclose_margin=-0.001)
    with pytest.raises(ValueError, match="enclose_margin"):
        LoopConfig(enclose_margin=float("nan"))


# ------------------------------------------------- the rise through the gate is vertical

BOX = catalogue()["coffee_box"]


def _diagonal_plan(zb: float, centre: np.ndarray, n_pre: int = 16) -> SOIPlan:
    # what the planner gives from an off-centre start: pre-bagging interpolates the
    # position and the height together, so it reaches x† (at the bottom plane) obliquely
    xd = ellipse(0.11, 0.09, z=zb) + np.array([centre[0], centre[1], 0.0])
    x0 = xd + np.array([0.06, 0.04, -0.15])
    s = np.linspace(0.0, 1.0, n_pre)[:, None, None]
    pre = (1.0 - s) * x0[None] + s * xd[None]
    up = np.array([0.0, 0.0, 0.025])
    return _plan(pre, np.stack([xd + k * up for k in range(3)]))


def test_the_rim_released_by_the_gate_rises_vertically_into_x_dagger() -> None:
    # the regression (coffee box, bagging_start seed 1003 of the closed_loop kernel; the
    # gate chatter of grapefruit seed 1734663679): the planned approach to x† is oblique,
    # so the waypoints just under the object still carry part of the start's offset; a
    # rim the gate released there was pulled 1-1.5 cm sideways as it rose, lost the few
    # mm of clearance the gate opened with, and the gate shut again, over and over.
    # Reference by hand: every pre-bagging waypoint whose mean height lies above the
    # ceiling zb − (max z − mean z of the rim) − encircle_clearance is x† lowered to that
    # height; the others, and the bagging stage, are the planned waypoints.
    cfg = LoopConfig(realign_targets=False)
    bc = BaggingController(BaggingTask(BOX, 0.68), config=cfg)
    zb = float(BOX.bottom_vertices()[:, 2].min())
    centre = BOX.bottom_vertices()[:, :2].mean(axis=0)
    plan = _diagonal_plan(zb, centre)
    bc.plan_result = plan
    # a tilted rim (spread 4 cm above its mean) held centred 6 cm under the bottom,
    # clearing the box's outline by ~4 cm: the gate opens
    t = 2 * np.pi * np.arange(32) / 32
    x = np.column_stack(
        [centre[0] + 0.11 * np.cos(t), centre[1] + 0.09 * np.sin(t), zb - 0.06 + 0.04 * np.cos(t)]
    )
    bc.index = 9
    targets = bc._targets(x)
    assert bc.encircles
    ceiling = zb - 0.04 - cfg.encircle_clearance
    W = plan.waypoints
    xd = plan.pre_bagging[-1]
    n_pre = plan.pre_bagging.shape[0]
    expected = []
    for i in range(W.shape[0]):
        h = float(W[i, :, 2].mean())
        if i < n_pre - 1 and h > ceiling:
            expected.append(xd + np.array([0.0, 0.0, h - zb]))
        else:
            expected.append(W[i])
    G = np.stack(expected)
    np.testing.assert_allclose(bc._path(plan, x, bc._ceiling(x)), G, atol=1e-12)
    # the targets are that path paced from where the rim is (the waypoint before on)
    start = max(bc.index - 1, 0)
    np.testing.assert_allclose(
        targets, paced_targets(G[start:], x, cfg.path_step, targets.shape[0]), atol=1e-12
    )
    # the test bites: some target is in the rise, and its planned waypoint is off-centre
    # by more than the clearance a gate opens with
    rise = [
        i for i in range(bc.index + 1, n_pre - 1) if float(W[i, :, 2].mean()) > ceiling
    ]
    assert rise and rise[0] <= bc.index + targets.shape[0]
    off = np.linalg.norm(W[rise[0], :, :2].mean(axis=0) - centre)
    assert off > 0.008
    # with the gate off the loop follows the plan as planned
    bc2 = BaggingController(
        BaggingTask(BOX, 0.68), config=LoopConfig(realign_targets=False, encircle_fraction=None)
    )
    bc2.plan_result = plan
    bc2.index = 9
    got = bc2._targets(x)
    start = max(bc2.index - 1, 0)
    np.testing.assert_allclose(
        got, paced_targets(W[start:], x, cfg.path_step, got.shape[0]), atol=1e-12
    )
    # a static-goal baseline is never sent those waypoints: its path is left as planned
    ibvs = BaggingController(BaggingTask(BOX, 0.68), controller="ibvs", config=cfg)
    ibvs.plan_result = plan
    np.testing.assert_array_equal(ibvs._vertical_rise(W, ibvs._ceiling(x)), W)
    np.testing.assert_allclose(bc._vertical_rise(W, bc._ceiling(x))[rise], np.stack(
        [xd + np.array([0.0, 0.0, float(W[i, :, 2].mean()) - zb]) for i in rise]
    ), atol=1e-12)


def test_closed_loop_kernel_coffee_bag_3_bags() -> None:
    # the kernel's bag 3 of the coffee box (start and bag from seed 1003, camera noise
    # and planner from 3): before the vertical rise the gate chattered, the Broyden
    # estimate came out of it with the wrong sign of the rim's width against the grasps'
    # separation (the plant narrows 4-7 mm per cm, Ĵ said +0.2-0.5 mm), the grasps went
    # to their distance limit and the rim, 2 mm clear at the goal, was lowered again
    from soibag.benchmarks.closed_loop import closed_loop_trial

    out = closed_loop_trial(BOX, 3, "mpc", start_seed=1003)
    assert out.success, out.reason
    assert out.truth  # the simulator's ground truth agrees
