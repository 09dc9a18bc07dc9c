"""The loop's targets along G are paced to what a command can do (issue 9).

A planned path whose waypoints lie further apart than one bounded command can move the rim
asks the MPC for more than it can give at every step of its horizon; it then spends its
other degrees of freedom on the deficit (the grasps pulled apart to lift a sagging rim,
which narrows it past a pointed outline's vertex).  ``paced_targets`` re-samples the path
at ``LoopConfig.path_step`` from where the rim is.
"""

from __future__ import annotations

import numpy as np
import pytest

from soibag.objects import catalogue
from soibag.pipeline import (
    BaggingController,
    BaggingTask,
    LoopConfig,
    encircle_placement,
    paced_targets,
    signed_clearance,
)


def ring(n: int = 8, radius: float = 0.1, z: float = 0.0) -> np.ndarray:
    t = 2.0 * np.pi * np.arange(n) / n
    return np.column_stack([radius * np.cos(t), radius * np.sin(t), np.full(n, z)])


def rising_path(k: int, dz: float) -> np.ndarray:
    """``k`` copies of a ring, each ``dz`` above the last (mean keypoint spacing dz)."""
    return np.stack([ring(z=i * dz) for i in range(k)])


def test_a_straight_rise_is_resampled_at_the_step_by_hand() -> None:
    # waypoints 8 mm apart, the rim on the first: targets 4, 8, …, 40 mm up (closed form)
    P = rising_path(10, 0.008)
    out = paced_targets(P, P[0], 0.004, 10)
    assert out.shape == (10, 8, 3)
    np.testing.assert_allclose(out[:, :, 2].mean(axis=1), 0.004 * np.arange(1, 11), atol=1e-15)
    np.testing.assert_allclose(out[:, :, :2], np.broadcast_to(P[0, :, :2], (10, 8, 2)))


def test_the_targets_start_from_where_the_rim_is() -> None:
    # a rim 5 mm up the path (between waypoints 0 and 1): the first target is 5 + 4 mm up
    P = rising_path(10, 0.008)
    x = ring(z=0.005)
    out = paced_targets(P, x, 0.004, 3)
    np.testing.assert_allclose(out[:, 0, 2], [0.009, 0.013, 0.017], atol=1e-15)
    # a rim below the path's start: paced from the start (the projection is clipped)
    out = paced_targets(P, ring(z=-0.02), 0.004, 2)
    np.testing.assert_allclose(out[:, 0, 2], [0.004, 0.008], atol=1e-15)


def test_past_the_end_the_targets_are_the_last_shape() -> None:
    P = rising_path(3, 0.008)  # 16 mm long
    out = paced_targets(P, P[0], 0.006, 5)
    np.testing.assert_allclose(out[:, 0, 2], [0.006, 0.012, 0.016, 0.016, 0.016], atol=1e-15)
    single = paced_targets(P[:1], P[0], 0.004, 4)
    np.testing.assert_array_equal(single, np.repeat(P[:1], 4, axis=0))


def test_targets_agree_with_a_brute_force_walk_along_a_bent_path() -> None:
    # a path that turns: 3 cm up, then 3 cm sideways while shrinking; the walk samples
    # each segment densely and reads off the point at each arc length
    rng = np.random.default_rng(0)
    base = ring(n=6) + rng.normal(scale=0.002, size=(6, 3))
    up, side = np.array([0.0, 0.0, 0.03]), np.array([0.03, 0.0, 0.03])
    P = np.stack([base, base + up, 0.8 * base + side])
    x = P[0] + np.array([0.0, 0.0, 0.011])
    out = paced_targets(P, x, 0.005, 12)
    dense = np.concatenate(
        [P[i] + np.linspace(0, 1, 20001)[:, None, None] * (P[i + 1] - P[i]) for i in range(2)]
    )
    arc = np.concatenate(
        [[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=2).mean(axis=1))]
    )
    start = arc[int(np.argmin(np.sum((dense - x) ** 2, axis=(1, 2))))]
    for i in range(12):
        s = min(start + 0.005 * (i + 1), arc[-1])
        ref = dense[int(np.argmin(np.abs(arc - s)))]
        np.testing.assert_allclose(out[i], ref, atol=2e-5)


def test_paced_targets_bad_input() -> None:
    P = rising_path(3, 0.008)
    with pytest.raises(ValueError, match="path"):
        paced_targets(np.zeros((0, 8, 3)), ring(), 0.004, 3)
    with pytest.raises(ValueError, match="path"):
        paced_targets(np.zeros((3, 8, 2)), ring(), 0.004, 3)
    with pytest.raises(ValueError, match="path"):
        paced_targets(np.where(np.arange(3)[:, None, None] == 1, np.nan, P), ring(), 0.004, 3)
    with pytest.raises(ValueError, match="x"):
        paced_targets(P, ring(n=7), 0.004, 3)
    with pytest.raises(ValueError, match="x"):
        paced_targets(P, np.full((8, 3), np.nan), 0.004, 3)
    with pytest.raises(ValueError, match="step"):
        paced_targets(P, ring(), 0.0, 3)
    with pytest.raises(ValueError, match="horizon"):
        paced_targets(P, ring(), 0.004, 0)
    with pytest.raises(ValueError, match="path_step"):
        LoopConfig(path_step=-0.001)


# ------------------------------------------------------------------ held points


def test_held_points_config_is_checked_and_carried_with_the_gripper() -> None:
    with pytest.raises(ValueError, match="held_points"):
        LoopConfig(held_points=np.zeros((3, 2, 3)))
    with pytest.raises(ValueError, match="held_points"):
        LoopConfig(held_points=np.full((2, 1, 3), np.nan))
    offsets = np.array([[[0.0, 0.01, -0.03]], [[0.0, -0.01, -0.03]]])
    cfg = LoopConfig(held_points=offsets)
    assert isinstance(cfg.held_points, tuple)
    hash(cfg)  # (a frozen config stays hashable)
    bc = BaggingController(BaggingTask(catalogue()["coffee_box"], 0.68), config=cfg)
    r = np.zeros(12)
    r[0:3], r[6:9] = [0.1, 0.0, 0.3], [-0.1, 0.0, 0.3]
    r[3:6] = [0.0, 0.0, np.pi / 2]  # the left gripper turned a quarter about +z
    held = bc._held_points(r)
    np.testing.assert_allclose(held[0, 0], [0.1 - 0.01, 0.0, 0.27], atol=1e-15)
    np.testing.assert_allclose(held[1, 0], [-0.1, -0.01, 0.27], atol=1e-15)


def test_the_simulator_states_where_its_grippers_hold_the_rim() -> None:
    # the offsets carried by the pose are the clamped nodes, after turns and moves
    from soibag.scenarios import bagging_start
    from soibag.sim import BagRimSim

    obj = catalogue()["coffee_box"]
    sim = BagRimSim(**bagging_start(obj, 1000))
    cfg = LoopConfig(guards=GuardConfig(held_points=sim.held_offsets()))
    bc = BaggingController(BaggingTask(obj, 0.68), config=cfg)
    for u in ([0, 0, 0.005, 0.03, 0, 0, 0, 0, 0.005, 0, -0.03, 0.02],
              [0.004, 0, 0, 0, 0.03, 0, -0.004, 0, 0, 0.02, 0, 0]):
        sim.step(np.asarray(u, dtype=float))
        np.testing.assert_allclose(bc._held_points(sim.poses()), sim.clamped_positions(),
                                   atol=1e-12)


def test_the_controller_keeps_a_held_point_off_the_object() -> None:
    # the left tool point 6 cm beside the box's side face, the rim it holds 3 cm below and
    # 4.5 cm nearer the box (1.5 cm from the face); moving 1 cm toward the face keeps the
    # tool point clear, but the held point only has 0.5 cm of room
    obj = catalogue()["coffee_box"]
    lo, hi = np.asarray(obj.bounds, dtype=float)
    mid = 0.5 * (lo + hi)
    face = hi[0]
    tool = np.array([face + 0.06, mid[1], mid[2]])
    offsets = np.array([[[-0.045, 0.0, -0.03]], [[0.0, 0.0, -0.03]]])
    bc = BaggingController(BaggingTask(obj, 0.68), config=LoopConfig(held_points=offsets))
    r = np.zeros(12)
    r[0:3], r[6:9] = tool, [lo[0] - 0.1, mid[1], mid[2]]
    u = np.zeros(12)
    u[0:3] = [-0.01, 0.002, 0.0]
    u[8] = 0.003
    out = bc._keep_tools_clear(u, r)
    np.testing.assert_allclose(out[0:3], [-0.005, 0.002, 0.0], atol=1e-9)
    np.testing.assert_array_equal(out[6:12], u[6:12])  # the other arm untouched
    free = BaggingController(BaggingTask(obj, 0.68))._keep_tools_clear(u, r)
    np.testing.assert_array_equal(free, u)  # without held points only the tools count


# ------------------------------------------------------------------ at the goal


def stalled_at_goal(x: np.ndarray, name: str = "triangular_prism") -> BaggingController:
    """A controller whose rim ``x`` sits at the end of a one-waypoint path."""
    from soibag.planning import SOIPlan

    bc = BaggingController(
        BaggingTask(catalogue()[name], 0.68), config=LoopConfig(encircle_fraction=None)
    )
    one = x[None].copy()
    bc.plan_result = SOIPlan(
        pre_bagging=one, bagging=one, waypoints=one, success=True, time_s=0.0
    )
    return bc


def lens(obj_vertices: np.ndarray, angle: float, z: float) -> np.ndarray:
    """A flat ellipse 6 mm off the outline's centroid, turned by ``angle``."""
    t = np.linspace(0.0, 2.0 * np.pi, 32, endpoint=False)
    pts = np.column_stack([0.125 * np.cos(t), 0.066 * np.sin(t)])
    c, s = np.cos(angle), np.sin(angle)
    pts = pts @ np.array([[c, s], [-s, c]]) + obj_vertices[:, :2].mean(axis=0) + [0.006, 0.0]
    return np.column_stack([pts, np.full(32, z)])


def test_a_rim_just_around_the_outline_at_the_goal_is_recentred() -> None:
    obj = catalogue()["triangular_prism"]
    v = obj.bottom_vertices()
    x = lens(v, 0.5, float(v[:, 2].min()) + 0.05)
    now = signed_clearance(v[:, :2], x[:, :2])
    assert 0.0 <= now < LoopConfig().enclose_margin  # inside, but by less than the margin
    bc = stalled_at_goal(x)
    bc._since_best = bc.config.stall_steps  # stalled there
    bc._judge(x)
    assert bc.verdict is not None and not bc.verdict.enclosed
    assert bc._maybe_centre(x)
    goal = bc._goal(bc.plan_result.waypoints)  # type: ignore[union-attr]
    _, _, best = encircle_placement(x[:, :2], v[:, :2])
    # the goal is the rim's own shape moved rigidly to the best placement
    np.testing.assert_allclose(signed_clearance(v[:, :2], goal[:, :2]), best, atol=1e-12)
    assert best >= now + bc.config.stall_improvement
    np.testing.assert_allclose(goal[:, 2], x[:, 2])
    d = np.linalg.norm(goal[:, None, :2] - goal[None, :, :2], axis=2)
    np.testing.assert_allclose(d, np.linalg.norm(x[:, None, :2] - x[None, :, :2], axis=2),
                               atol=1e-12)
    assert bc._since_best == 0 and bc._n_centred == 1


def test_no_recentring_with_a_vertex_outside_or_before_the_stall() -> None:
    obj = catalogue()["triangular_prism"]
    v = obj.bottom_vertices()
    x = lens(v, 0.5, float(v[:, 2].min()) + 0.05)
    bc = stalled_at_goal(x)
    bc._judge(x)
    assert not bc._maybe_centre(x)  # still improving, not within goal_tol
    x_out = lens(v, 0.5, float(v[:, 2].min()) + 0.05)
    x_out[:, :2] += [0.04, 0.0]  # a vertex outside: sliding across it would drag the rim
    bc = stalled_at_goal(x_out)
    bc._since_best = bc.config.stall_steps
    bc._judge(x_out)
    assert signed_clearance(v[:, :2], x_out[:, :2]) < 0.0
    assert not bc._maybe_centre(x_out)


def test_within_goal_tol_a_sagging_rim_is_lifted_not_finished() -> None:
    # at the goal within goal_tol, enclosed, but its lowest point below γ/2: the goal is
    # raised (before, the run ended there as a failure)
    obj = catalogue()["coffee_box"]
    v = obj.bottom_vertices()
    x = ring(n=32, radius=0.16, z=float(v[:, 2].min()) + 0.015)
    x[:, :2] += v[:, :2].mean(axis=0)
    bc = stalled_at_goal(x, "coffee_box")
    bc.goal_error = 0.5 * bc.config.goal_tol
    bc._judge(x)
    assert bc.verdict is not None and bc.verdict.enclosed
    assert bc.verdict.clearance < bc._clearance_goal
    assert bc._maybe_lift()
    assert bc.lift == pytest.approx(bc.config.lift_step)
    np.testing.assert_allclose(bc._goal(x[None]), x + np.array([0.0, 0.0, bc.config.lift_step]))


# ------------------------------------------------------------------ no progress along G


def test_a_waypoint_the_rim_cannot_reach_is_skipped_after_the_stall() -> None:
    # a rim 2 cm off waypoint 3 of a 10-waypoint path that never gets closer: after
    # stall_steps steps without the index advancing or the distance improving by
    # stall_improvement, the index moves on by one (then the count starts again)
    P = rising_path(10, 0.008)
    bc = stalled_at_goal(P[-1])
    cfg = bc.config
    x = P[3] + np.array([0.02, 0.0, 0.0])
    bc.index = 3
    err = float(np.linalg.norm(x - P[3], axis=1).mean())
    for _ in range(cfg.stall_steps):
        assert bc._skip_if_stuck(x, P, err) == err
        assert bc.index == 3
    nxt = bc._skip_if_stuck(x, P, err)
    assert bc.index == 4 and bc.n_skips == 1
    assert nxt == pytest.approx(float(np.linalg.norm(x - P[4], axis=1).mean()))
    # progress (a better distance) resets the count: no skip
    bc2 = stalled_at_goal(P[-1])
    bc2.index = 3
    for k in range(3 * cfg.stall_steps):
        bc2._skip_if_stuck(x, P, err - 2 * cfg.stall_improvement * (k + 1))
    assert bc2.index == 3 and bc2.n_skips == 0


def test_a_fruitless_recentring_search_waits(monkeypatch: pytest.MonkeyPatch) -> None:
    # a rim whose best placement gains nothing: one search, then stall_steps frames of none
    import soibag.pipeline as pl

    obj = catalogue()["triangular_prism"]
    v = obj.bottom_vertices()
    x = lens(v, 0.5, float(v[:, 2].min()) + 0.05)
    bc = stalled_at_goal(x)
    bc._since_best = bc.config.stall_steps
    bc._judge(x)
    calls = []

    def no_gain(ring: np.ndarray, outline: np.ndarray, **kw: object) -> tuple:
        calls.append(1)
        return np.zeros(2), 0.0, signed_clearance(outline, ring)

    monkeypatch.setattr(pl, "encircle_placement", no_gain)
    for _ in range(bc.config.stall_steps + 1):
        assert not bc._maybe_centre(x)
    assert len(calls) == 1
    assert not bc._maybe_centre(x)
    assert len(calls) == 2
