"""The loop's targets along G are paced to what a command can do (issue 9).

A planned path whose waypoints lie further apart than one bounded command can move the rim
asks the MPC for more than it can give at every step of its horizon; it then spends its
other degrees of freedom on the deficit (the grasps pulled apart to lift a sagging rim,
which narrows it past a pointed outline's vertex).  ``paced_targets`` re-samples the path
at ``PathConfig.step`` from where the rim is.

The phases (:mod:`soibag.loop.phases`) are driven here one ``enter``/``update`` at a time on
hand-made :class:`~soibag.loop.state.LoopState` s, each step after ``state.observe(x)`` as
the supervisor does; the pure functions and the command guard are tested directly.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from soibag.ellipse_fit import BaggingSOI
from soibag.geometry import encircle_placement, signed_clearance
from soibag.loop import (
    BaggingController,
    BaggingTask,
    GateConfig,
    GuardConfig,
    LoopConfig,
    Outcome,
    PathConfig,
    Phase,
    keep_tools_clear,
    paced_targets,
)
from soibag.loop.phases import AtGoal, FollowPath, PhaseStep
from soibag.loop.state import LoopState
from soibag.loop.targets import mean_distance, realigned
from soibag.loop.task import task_soi
from soibag.objects import BaggableObject, catalogue
from soibag.planning import SOIPlan

OMEGA = 0.68
HORIZON = 10
PRISM = catalogue()["triangular_prism"]
BOX = catalogue()["coffee_box"]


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
    with pytest.raises(TypeError, match="horizon"):
        paced_targets(P, ring(), 0.004, 2.5)
    with pytest.raises(ValueError, match="step"):
        paced_targets(P, ring(), float("nan"), 3)
    with pytest.raises(ValueError, match="path"):
        paced_targets(P[0], ring(), 0.004, 3)  # one shape, not a path of them
    with pytest.raises(ValueError, match=r"path\.step"):
        PathConfig(step=-0.001)
    with pytest.raises(ValueError, match=r"path\.step"):
        LoopConfig().with_options({"path.step": float("nan")})
    # array-likes are taken as they are
    np.testing.assert_array_equal(
        paced_targets(P.tolist(), ring().tolist(), 0.004, 3), paced_targets(P, ring(), 0.004, 3)
    )


# ------------------------------------------------------------------ following G


@functools.cache
def _soi(obj: BaggableObject) -> BaggingSOI:
    return task_soi(BaggingTask(obj, OMEGA))


def never_replan(x: np.ndarray) -> SOIPlan:
    raise AssertionError("the rim strayed from the path: no re-plan expected here")


def plan_of(P: np.ndarray, n_pre: int | None = None) -> SOIPlan:
    """A successful plan whose waypoints are ``P`` (x† is ``P[n_pre − 1]``)."""
    n_pre = (P.shape[0] + 1) // 2 if n_pre is None else n_pre
    return SOIPlan(
        pre_bagging=P[:n_pre], bagging=P[n_pre - 1 :], waypoints=P, success=True, time_s=0.0
    )


#: Following G without the gate (its tests are in test_gate_placement.py).
NO_GATE = LoopConfig(gate=GateConfig(enabled=False))


def state_on(plan: SOIPlan, obj: BaggableObject = BOX, config: LoopConfig = NO_GATE) -> LoopState:
    """A loop state on ``plan`` before its first rim (``observe`` it next)."""
    state = LoopState.start(config, obj.bottom_vertices(), 0.05, HORIZON, _soi(obj))
    state.new_plan(plan)
    return state


def test_following_g_paces_from_the_waypoint_before_the_current_one() -> None:
    # the rim 4.4 waypoints up: within waypoint_tol of waypoint 4, so the index moves on
    # to 5; the targets are paced from where the rim is (from waypoint 4 on), 4, 8, …
    # mm further up, not from waypoint 5 it has not reached
    P = rising_path(10, 0.008)
    state = state_on(plan_of(P))
    x = ring(z=4.4 * 0.008)
    state.observe(x, never_replan)
    assert state.index == 5
    follow = FollowPath()
    follow.enter(state)
    step = follow.update(state, x)
    assert step.next is Phase.FOLLOW_PATH and step.targets is not None
    want = np.minimum(4.4 * 0.008 + 0.004 * np.arange(1, HORIZON + 1), 9 * 0.008)
    np.testing.assert_allclose(step.targets[:, :, 2].mean(axis=1), want, atol=1e-15)
    np.testing.assert_allclose(
        step.targets, paced_targets(P[4:], x, NO_GATE.path.step, HORIZON), atol=1e-15
    )
    assert float(paced_targets(P[5:], x, 0.004, 1)[0, 0, 2]) > want[0] + 0.004  # (it bites)
    # at the first waypoint there is none before: paced from the start
    state = state_on(plan_of(P))
    state.observe(P[0], never_replan)
    assert state.index == 1  # (within waypoint_tol of waypoint 0)
    follow.enter(state)
    np.testing.assert_allclose(
        follow.update(state, P[0]).targets, paced_targets(P, P[0], 0.004, HORIZON), atol=1e-15
    )


def test_following_g_hands_over_at_the_last_waypoint() -> None:
    P = rising_path(10, 0.008)
    state = state_on(plan_of(P))
    follow = FollowPath()
    follow.enter(state)
    x = P[-1] + np.array([0.003, 0.0, 0.0])
    for _ in range(3):  # the index looks `lookahead` waypoints ahead per step
        state.observe(x, never_replan)
    assert state.at_last_waypoint and state.index == 9
    assert follow.update(state, x) == PhaseStep(Phase.AT_GOAL, None)


def test_a_waypoint_the_rim_cannot_reach_is_skipped_after_the_stall() -> None:
    # a rim 2 cm off waypoint 3 of a 10-waypoint path that never gets closer: after
    # skip_steps steps without the index advancing or the distance improving by
    # skip_progress, the index moves on by one (then the count starts again)
    P = rising_path(10, 0.008)
    cfg = LoopConfig(path=PathConfig(realign_targets=False), gate=GateConfig(enabled=False))
    steps = cfg.path.skip_steps
    state = state_on(plan_of(P), config=cfg)
    follow = FollowPath()
    follow.enter(state)
    x = P[3] + np.array([0.02, 0.0, 0.0])
    state.index = 3
    for _ in range(steps):
        state.observe(x, never_replan)
        assert state.index == 3 and state.error == pytest.approx(0.02)
        step = follow.update(state, x)
        assert step.next is Phase.FOLLOW_PATH
        assert state.index == 3 and state.n_skips == 0
    state.observe(x, never_replan)
    step = follow.update(state, x)
    assert state.index == 4 and state.n_skips == 1
    assert state.error == pytest.approx(float(mean_distance(x, P[4:5])[0]))
    # the targets are paced from the waypoint before the new one (where the rim is)
    np.testing.assert_allclose(
        step.targets, paced_targets(P[3:], x, cfg.path.step, HORIZON), atol=1e-15
    )
    for _ in range(steps - 1):  # the count started again at the new waypoint
        state.observe(x, never_replan)
        follow.update(state, x)
        assert state.index == 4 and state.n_skips == 1
    state.observe(x, never_replan)
    follow.update(state, x)
    assert state.index == 5 and state.n_skips == 2
    # progress (a better distance) resets the count: no skip
    state = state_on(plan_of(P), config=cfg)
    follow.enter(state)
    state.index = 3
    for k in range(2 * steps):
        xk = P[3] + np.array([0.06 - 1.5 * cfg.path.skip_progress * k, 0.0, 0.0])
        state.observe(xk, never_replan)
        follow.update(state, xk)
        assert state.index == 3 and state.n_skips == 0


def test_the_path_is_realigned_to_the_tracked_rim_unless_turned_off() -> None:
    # tracked nodes slid one place round the rim: the waypoints' keypoints follow them
    P = rising_path(10, 0.008)
    x = np.roll(P[0], -1, axis=0)
    state = state_on(plan_of(P))
    assert state.config.path.realign_targets
    state.observe(x, never_replan)
    np.testing.assert_allclose(state.path, np.roll(P, -1, axis=1))
    follow = FollowPath()
    follow.enter(state)
    np.testing.assert_allclose(
        follow.update(state, x).targets,
        paced_targets(np.roll(P, -1, axis=1), x, 0.004, HORIZON),
        atol=1e-15,
    )
    off = state_on(plan_of(P), config=LoopConfig(path=PathConfig(realign_targets=False),
                                                 gate=GateConfig(enabled=False)))  # fmt: skip
    off.observe(x, never_replan)
    assert off.path is P  # as planned


def test_realigned_by_hand() -> None:
    P = rising_path(4, 0.008)
    np.testing.assert_array_equal(realigned(P, np.roll(P[1], -3, axis=0), 1), np.roll(P, -3, 1))
    assert realigned(P, P[2] + np.array([0.05, 0.0, 0.01]), 2) is P  # a translation: no shift
    assert realigned(P, P[0][::-1], 0) is P  # never a reversal
    # the index is clipped to the last waypoint
    np.testing.assert_array_equal(realigned(P, np.roll(P[3], -1, axis=0), 99), np.roll(P, -1, 1))
    with pytest.raises(ValueError, match="shape"):
        realigned(P, ring(n=7), 0)
    with pytest.raises(ValueError, match="NaN"):
        realigned(P, np.full((8, 3), np.nan), 0)
    with pytest.raises(ValueError, match="NaN"):
        realigned(np.full((4, 8, 3), np.nan), ring(), 0)


def test_mean_distance_by_hand() -> None:
    P = rising_path(3, 0.008)
    np.testing.assert_allclose(mean_distance(P[0], P), [0.0, 0.008, 0.016], atol=1e-15)
    with pytest.raises(ValueError):
        mean_distance(ring(n=7), P)


def test_mean_distance_bad_input() -> None:
    with pytest.raises(ValueError, match="shapes"):
        mean_distance(ring(), np.full((2, 8, 3), np.nan))


# ------------------------------------------------------------------ held points


def test_held_points_config_is_checked_and_carried_with_the_gripper() -> None:
    with pytest.raises(ValueError, match="held_points"):
        GuardConfig(held_points=np.zeros((3, 2, 3)))
    with pytest.raises(ValueError, match="held_points"):
        GuardConfig(held_points=np.zeros((2, 0, 3)))
    with pytest.raises(ValueError, match="held_points"):
        GuardConfig(held_points=np.full((2, 1, 3), np.nan))
    offsets = np.array([[[0.0, 0.01, -0.03]], [[0.0, -0.01, -0.03]]])
    cfg = LoopConfig(guards=GuardConfig(held_points=offsets))
    assert isinstance(cfg.guards.held_points, tuple)
    hash(cfg)  # (a frozen config stays hashable)
    bc = BaggingController(BaggingTask(BOX, OMEGA), config=cfg)
    r = np.zeros(12)
    r[0:3], r[6:9] = [0.1, 0.0, 0.3], [-0.1, 0.0, 0.3]
    r[3:6] = [0.0, 0.0, np.pi / 2]  # the left gripper turned a quarter about +z
    held = bc.guard.held_points(r)
    assert held is not None and held.shape == (2, 1, 3)
    np.testing.assert_allclose(held[0, 0], [0.1 - 0.01, 0.0, 0.27], atol=1e-15)
    np.testing.assert_allclose(held[1, 0], [-0.1, -0.01, 0.27], atol=1e-15)
    np.testing.assert_allclose(bc.guard.guarded(r), np.vstack([r[0:3], r[6:9], held[:, 0]]))
    free = BaggingController(BaggingTask(BOX, OMEGA)).guard
    assert free.held_points(r) is None
    np.testing.assert_array_equal(free.guarded(r), np.stack([r[0:3], r[6:9]]))


def test_the_simulator_states_where_its_grippers_hold_the_rim() -> None:
    # the offsets carried by the pose are the clamped nodes, after turns and moves
    from soibag.scenarios import bagging_start
    from soibag.sim import BagRimSim

    sim = BagRimSim(**bagging_start(BOX, 1000))
    cfg = LoopConfig(guards=GuardConfig(held_points=sim.held_offsets()))
    bc = BaggingController(BaggingTask(BOX, OMEGA), config=cfg)
    np.testing.assert_allclose(bc.guard.held_points(sim.poses()), sim.clamped_positions(),
                               atol=1e-12)  # fmt: skip
    for u in ([0, 0, 0.005, 0.03, 0, 0, 0, 0, 0.005, 0, -0.03, 0.02],
              [0.004, 0, 0, 0, 0.03, 0, -0.004, 0, 0, 0.02, 0, 0]):  # fmt: skip
        sim.step(np.asarray(u, dtype=float))
        np.testing.assert_allclose(bc.guard.held_points(sim.poses()), sim.clamped_positions(),
                                   atol=1e-12)  # fmt: skip


def test_the_controller_keeps_a_held_point_off_the_object() -> None:
    # the left tool point 6 cm beside the box's side face, the rim it holds 3 cm below and
    # 4.5 cm nearer the box (1.5 cm from the face); moving 1 cm toward the face keeps the
    # tool point clear, but the held point only has 0.5 cm of room
    lo, hi = np.asarray(BOX.bounds, dtype=float)
    mid = 0.5 * (lo + hi)
    tool = np.array([hi[0] + 0.06, mid[1], mid[2]])
    offsets = np.array([[[-0.045, 0.0, -0.03]], [[0.0, 0.0, -0.03]]])
    cfg = LoopConfig(guards=GuardConfig(held_points=offsets))
    guard = BaggingController(BaggingTask(BOX, OMEGA), config=cfg).guard
    assert guard.clearance == cfg.guards.tool_clearance == pytest.approx(0.01)
    r = np.zeros(12)
    r[0:3], r[6:9] = tool, [lo[0] - 0.1, mid[1], mid[2]]
    u = np.zeros(12)
    u[0:3] = [-0.01, 0.002, 0.0]
    u[8] = 0.003
    out = keep_tools_clear(u, r, guard.surface, guard.clearance, held=guard.held_points(r))
    np.testing.assert_allclose(out[0:3], [-0.005, 0.002, 0.0], atol=1e-9)
    np.testing.assert_array_equal(out[6:12], u[6:12])  # the other arm untouched
    # the guard's whole chain (within the step limits: saturation leaves it) cuts the same
    u[0] = -0.008
    out = guard.apply(u, r)
    np.testing.assert_allclose(out[0:3], [-0.005, 0.002, 0.0], atol=1e-9)
    np.testing.assert_array_equal(out[6:12], u[6:12])
    d_after = guard.surface(guard.guarded(r + out))[0]
    assert float(d_after.min()) >= guard.clearance - 1e-9
    free = BaggingController(BaggingTask(BOX, OMEGA)).guard
    np.testing.assert_array_equal(free.apply(u, r), u)  # without held points only the tools
    with pytest.raises(ValueError, match="held"):
        keep_tools_clear(u, r, guard.surface, guard.clearance, held=np.full((2, 1, 3), np.nan))
    with pytest.raises(ValueError, match="held"):
        keep_tools_clear(u, r, guard.surface, guard.clearance, held=np.zeros((3, 1, 3)))
    with pytest.raises(ValueError, match="u"):
        keep_tools_clear(u[:11], r, guard.surface, guard.clearance)


# ------------------------------------------------------------------ at the goal


def lens(obj_vertices: np.ndarray, angle: float, z: float) -> np.ndarray:
    """A flat ellipse 6 mm off the outline's centroid, turned by ``angle``."""
    t = np.linspace(0.0, 2.0 * np.pi, 32, endpoint=False)
    pts = np.column_stack([0.125 * np.cos(t), 0.066 * np.sin(t)])
    c, s = np.cos(angle), np.sin(angle)
    pts = pts @ np.array([[c, s], [-s, c]]) + obj_vertices[:, :2].mean(axis=0) + [0.006, 0.0]
    return np.column_stack([pts, np.full(32, z)])


def around(obj: BaggableObject, radius: float, height: float, n: int = 32) -> np.ndarray:
    """A flat circular rim centred over the outline, ``height`` above the bottom."""
    v = obj.bottom_vertices()
    x = ring(n=n, radius=radius, z=float(v[:, 2].min()) + height)
    x[:, :2] += v[:, :2].mean(axis=0)
    return x


def at_goal(
    x: np.ndarray, goal: np.ndarray, obj: BaggableObject = PRISM, config: LoopConfig = NO_GATE
) -> tuple[LoopState, AtGoal]:
    """The rim ``x`` at the end of a one-waypoint path to ``goal``, in AT_GOAL."""
    one = goal[None].copy()
    state = state_on(SOIPlan(pre_bagging=one, bagging=one, waypoints=one, success=True,
                             time_s=0.0), obj, config)  # fmt: skip
    state.observe(x, never_replan)
    assert state.at_last_waypoint
    phase = AtGoal()
    phase.enter(state)
    return state, phase


def goal_step(state: LoopState, phase: AtGoal, x: np.ndarray) -> PhaseStep:
    """One control period at the goal on the rim ``x``."""
    state.observe(x, never_replan)
    return phase.update(state, x)


def test_a_rim_just_around_the_outline_at_the_goal_is_recentred() -> None:
    g = NO_GATE.goal
    v = PRISM.bottom_vertices()
    x = lens(v, 0.5, float(v[:, 2].min()) + 0.05)
    now = signed_clearance(v[:, :2], x[:, :2])
    assert 0.0 <= now < NO_GATE.judge.enclose_margin  # inside, but by less than the margin
    state, phase = at_goal(x, x + np.array([0.0, 0.0, 0.02]))  # stopped 2 cm under its goal
    for _ in range(g.stall_steps):  # not before the stall
        assert goal_step(state, phase, x).next is Phase.AT_GOAL
        assert state.centred is None and state.n_centred == 0
    assert state.verdict is not None and not state.verdict.enclosed
    step = goal_step(state, phase, x)
    assert step.next is Phase.AT_GOAL and state.n_centred == 1 and state.outcome is None
    goal = state.goal()
    _, _, best = encircle_placement(
        x[:, :2], v[:, :2], max_shift=g.recentre_shift, max_angle=g.recentre_angle
    )
    # the goal is the rim's own shape moved rigidly to the best placement
    np.testing.assert_allclose(signed_clearance(v[:, :2], goal[:, :2]), best, atol=1e-12)
    assert best >= now + g.recentre_gain
    np.testing.assert_allclose(goal[:, 2], x[:, 2])
    d = np.linalg.norm(goal[:, None, :2] - goal[None, :, :2], axis=2)
    np.testing.assert_allclose(d, np.linalg.norm(x[:, None, :2] - x[None, :, :2], axis=2),
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(step.targets, np.repeat(goal[None], HORIZON, axis=0))
    assert state.goal_error == pytest.approx(float(mean_distance(x, goal[None])[0]))
    # the stall count starts again; at most max_recentres in all, then DONE, stalled
    for n in range(2, g.max_recentres + 1):
        for _ in range(g.stall_steps):
            assert goal_step(state, phase, x).next is Phase.AT_GOAL
            assert state.n_centred == n - 1
        assert goal_step(state, phase, x).next is Phase.AT_GOAL and state.n_centred == n
    for _ in range(g.stall_steps):
        assert goal_step(state, phase, x).next is Phase.AT_GOAL
    step = goal_step(state, phase, x)
    assert step.next is Phase.DONE and state.outcome is Outcome.STALLED_AT_GOAL
    assert state.n_centred == g.max_recentres and step.targets is not None


def test_no_recentring_while_improving_with_a_vertex_outside_or_entered() -> None:
    g = NO_GATE.goal
    v = PRISM.bottom_vertices()
    x = lens(v, 0.5, float(v[:, 2].min()) + 0.05)
    # still improving (2 mm a step toward a goal 6 cm up), longer than a stall
    state, phase = at_goal(x, x + np.array([0.0, 0.0, 0.06]))
    for k in range(1, 2 * g.stall_steps - 8):
        assert goal_step(state, phase, x + np.array([0.0, 0.0, 0.002 * k])).next is Phase.AT_GOAL
    assert state.centred is None and state.n_centred == 0
    # a vertex outside: sliding across it would drag the rim; or the rim entered the object
    x_out = x + np.array([0.04, 0.0, 0.0])
    assert signed_clearance(v[:, :2], x_out[:, :2]) < 0.0
    for rim, penetration in ((x_out, 0.0), (x, 2 * NO_GATE.judge.penetration_tol)):
        state, phase = at_goal(rim, rim + np.array([0.0, 0.0, 0.02]))
        state.max_penetration = penetration
        for _ in range(g.stall_steps):
            assert goal_step(state, phase, rim).next is Phase.AT_GOAL
        step = goal_step(state, phase, rim)
        assert step.next is Phase.DONE and state.outcome is Outcome.STALLED_AT_GOAL
        assert state.centred is None and state.n_centred == 0 and state.lift == 0.0


def test_a_fruitless_recentring_search_ends_the_run(monkeypatch: pytest.MonkeyPatch) -> None:
    # a circle just around the box's centrally symmetric outline: centred already, no
    # placement gains recentre_gain; the search runs once and the run ends at that goal
    import soibag.loop.phases as phases

    calls: list[int] = []
    search = phases.encircle_placement

    def counted(*args: object, **kwargs: object) -> tuple[np.ndarray, float, float]:
        calls.append(1)
        return search(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(phases, "encircle_placement", counted)
    g = NO_GATE.goal
    v = BOX.bottom_vertices()
    corner = float(np.linalg.norm(v[0, :2] - v[:, :2].mean(axis=0)))
    x = around(BOX, corner / np.cos(np.pi / 64) + 0.0015, 0.06, n=64)
    now = signed_clearance(v[:, :2], x[:, :2])
    assert 0.0 <= now < NO_GATE.judge.enclose_margin
    _, _, best = search(x[:, :2], v[:, :2], max_shift=g.recentre_shift,
                        max_angle=g.recentre_angle)  # fmt: skip
    assert best < now + g.recentre_gain
    calls.clear()
    state, phase = at_goal(x, x + np.array([0.0, 0.0, 0.02]), BOX)
    for _ in range(g.stall_steps):
        assert goal_step(state, phase, x).next is Phase.AT_GOAL
    assert not calls
    step = goal_step(state, phase, x)  # stalled: one search, nothing to gain, DONE
    assert len(calls) == 1 and state.centred is None
    assert step.next is Phase.DONE and state.outcome is Outcome.STALLED_AT_GOAL


def test_within_goal_tol_a_sagging_rim_is_lifted_not_finished() -> None:
    # at the goal within goal.tol, enclosed, but its lowest point below γ/2: the goal is
    # raised (before, the run ended there as a failure)
    g = NO_GATE.goal
    x = around(BOX, 0.16, 0.015)
    state, phase = at_goal(x, x, BOX)
    assert state.goal_error < g.tol
    step = goal_step(state, phase, x)
    assert step.next is Phase.AT_GOAL and state.outcome is None
    v = state.verdict
    assert v is not None and v.enclosed and not v.success
    assert v.clearance < 0.5 * state.gamma < state.clearance_goal
    assert state.lift == pytest.approx(g.lift_step)
    lifted = x + np.array([0.0, 0.0, g.lift_step])
    np.testing.assert_allclose(state.goal(), lifted)
    np.testing.assert_allclose(step.targets, np.repeat(lifted[None], HORIZON, axis=0))
    assert state.goal_error == pytest.approx(g.lift_step)
    # stalled under the raised goal: raised again, up to max_extra_lift in all, then DONE
    n_lifts = round(g.max_extra_lift / g.lift_step)
    for n in range(2, n_lifts + 1):
        for _ in range(g.stall_steps):
            assert goal_step(state, phase, x).next is Phase.AT_GOAL
            assert state.lift == pytest.approx((n - 1) * g.lift_step)
        assert goal_step(state, phase, x).next is Phase.AT_GOAL
        assert state.lift == pytest.approx(n * g.lift_step)
    for _ in range(g.stall_steps):
        assert goal_step(state, phase, x).next is Phase.AT_GOAL
    step = goal_step(state, phase, x)
    assert step.next is Phase.DONE and state.outcome is Outcome.STALLED_AT_GOAL
    assert state.lift == pytest.approx(g.max_extra_lift)
    # only the sag is lifted against: a rim that entered the object is not
    state, phase = at_goal(x, x, BOX)
    state.max_penetration = 2 * NO_GATE.judge.penetration_tol
    step = goal_step(state, phase, x)
    assert step.next is Phase.DONE and state.outcome is Outcome.STALLED_AT_GOAL
    assert state.lift == 0.0


def test_at_the_goal_a_rim_bagged_with_margin_ends_the_run_bagged() -> None:
    g = NO_GATE.goal
    margin = 0.5 * 0.05 + g.clearance_margin
    x = around(BOX, 0.16, margin + 0.002)
    state, phase = at_goal(x, x + np.array([0.0, 0.0, 0.03]), BOX)  # 3 cm under its goal, moving
    assert state.clearance_goal == pytest.approx(margin)
    step = goal_step(state, phase, x)
    assert step.next is Phase.DONE and state.outcome is Outcome.BAGGED
    assert state.verdict is not None and state.verdict.success
    assert step.targets is not None and step.targets.shape == (HORIZON, 32, 3)
    # bagged by the test but short of the margin, far from the goal: not yet
    x = around(BOX, 0.16, margin - 0.5 * g.clearance_margin)
    state, phase = at_goal(x, x + np.array([0.0, 0.0, 0.03]), BOX)
    step = goal_step(state, phase, x)
    assert state.verdict is not None and state.verdict.success
    assert step.next is Phase.AT_GOAL and state.outcome is None and state.lift == 0.0


def test_a_small_recentring_is_pursued_not_finished() -> None:
    # a circle 2.5 mm off the box's centre, inside its corners by less than the margin,
    # stalled 2 cm under its goal: re-centred 2.5 mm over (gaining > recentre_gain), and
    # the rim should be given the steps to get there ("DONE ... and no lift or
    # re-centring left"); it is DONE at once, stalled at the goal
    g = NO_GATE.goal
    v = BOX.bottom_vertices()
    corner = float(np.linalg.norm(v[0, :2] - v[:, :2].mean(axis=0)))
    x = around(BOX, corner / np.cos(np.pi / 64) + 0.004, 0.06, n=64)
    x[:, 0] += 0.0025
    assert 0.0 <= signed_clearance(v[:, :2], x[:, :2]) < NO_GATE.judge.enclose_margin
    state, phase = at_goal(x, x + np.array([0.0, 0.0, 0.02]), BOX)
    for _ in range(g.stall_steps):
        assert goal_step(state, phase, x).next is Phase.AT_GOAL
    step = goal_step(state, phase, x)
    assert state.n_centred == 1 and state.goal_error < g.tol  # (what triggers the defect)
    assert step.next is Phase.AT_GOAL and state.outcome is None


def test_a_lift_is_pursued_not_finished_when_the_rim_is_above_its_goal() -> None:
    # a sagging rim 5 mm above its goal (within goal.tol): the goal is raised by lift_step
    # to 5 mm above the rim, which should then rise; it is DONE at once instead
    g = NO_GATE.goal
    x = around(BOX, 0.16, 0.015)
    state, phase = at_goal(x, x - np.array([0.0, 0.0, 0.005]), BOX)
    step = goal_step(state, phase, x)
    assert state.lift == pytest.approx(g.lift_step) and state.goal_error < g.tol
    assert step.next is Phase.AT_GOAL and state.outcome is None
