"""The encircle gate and its fallback: a rim stalled under it is placed for clearance (issue 9).

Root cause of the MPC's miss on the triangular prism (bag 1) and of ``bagging_start(coffee
box, 0)``: a rim held by two grasps stays a lens that cannot take ``x†``'s shape; the
least-squares match to ``x†`` centres that lens on the outline's centroid, which for a
pointed outline leaves one vertex on the rim, so the gate never opened.

The phases (:mod:`soibag.loop.phases`) are driven here one ``enter``/``update`` at a time on
hand-made :class:`~soibag.loop.state.LoopState` s, each step after ``state.observe(x)`` as
the supervisor does; the pure functions are tested directly.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
import pytest

from soibag.ellipse_fit import BaggingSOI
from soibag.geometry import (
    encircle_placement,
    points_in_polygon,
    polygon_distance,
    signed_clearance,
)
from soibag.loop import (
    BaggingController,
    BaggingTask,
    GateConfig,
    JudgeConfig,
    LoopConfig,
    Outcome,
    PathConfig,
    Phase,
    judge_bagging,
    paced_targets,
)
from soibag.loop.phases import AtGoal, Failed, FollowPath, HoldGate, PhaseStep, Place
from soibag.loop.state import LoopState
from soibag.loop.targets import gate_ceiling, plan_view_goal, vertical_rise
from soibag.loop.task import task_soi
from soibag.objects import BaggableObject, catalogue
from soibag.planning import SOIPlan

OMEGA = 0.68
HORIZON = 10
PRISM = catalogue()["triangular_prism"]
V = PRISM.bottom_vertices()
ZB = float(V[:, 2].min())
BOX = catalogue()["coffee_box"]


def ellipse(a: float, b: float, n: int = 32, z: float = 0.0) -> np.ndarray:
    t = 2 * np.pi * np.arange(n) / n
    return np.column_stack([a * np.cos(t), b * np.sin(t), np.full(n, z)])


def moved(x: np.ndarray, shift: np.ndarray, angle: float) -> np.ndarray:
    c = x.mean(axis=0)
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    return (x - c) @ rot.T + c + shift


def never_replan(x: np.ndarray) -> SOIPlan:
    raise AssertionError("the rim strayed from the path: no re-plan expected here")


@functools.cache
def _soi(obj: BaggableObject) -> BaggingSOI:
    return task_soi(BaggingTask(obj, OMEGA))


def state_on(
    plan: SOIPlan, obj: BaggableObject = PRISM, config: LoopConfig | None = None
) -> LoopState:
    """A loop state on ``plan`` before its first rim (``observe`` it next)."""
    cfg = LoopConfig() if config is None else config
    state = LoopState.start(cfg, obj.bottom_vertices(), 0.05, HORIZON, _soi(obj))
    state.new_plan(plan)
    return state


def _plan(pre: np.ndarray, bag: np.ndarray) -> SOIPlan:
    """A successful plan of the two stages (``bag[0]`` is ``pre[-1]``, x†)."""
    return SOIPlan(
        pre_bagging=pre,
        bagging=bag,
        waypoints=np.concatenate([pre, bag[1:]]),
        success=True,
        time_s=0.0,
    )


def _gate_plan(zb: float) -> SOIPlan:
    # x†: a wide circle under the bottom (what the SOI asks); x*: above it
    xd = ellipse(0.13, 0.13, z=zb - 0.05)
    up = np.array([0.0, 0.0, 0.05])
    return _plan(np.stack([xd - up, xd]), np.stack([xd, xd + up, xd + 2 * up]))


def held(state: LoopState, x: np.ndarray, phase: HoldGate | Place) -> PhaseStep:
    """One control period of a gate phase on the rim ``x``."""
    state.observe(x, never_replan)
    return phase.update(state, x)


# ------------------------------------------------------------------ placement geometry


def test_signed_clearance_by_hand() -> None:
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert signed_clearance([[0.5, 0.5]], square) == pytest.approx(0.5)
    assert signed_clearance([[0.5, 0.2], [0.5, 0.5]], square) == pytest.approx(0.2)
    assert signed_clearance([[0.5, 0.5], [1.3, 0.5]], square) == pytest.approx(-0.3)
    assert polygon_distance([[0.5, 0.5], [1.3, 0.5]], square) == pytest.approx(0.3)


def test_polygon_helpers_bad_input() -> None:
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    for f in (signed_clearance, polygon_distance):
        with pytest.raises(ValueError, match="points"):
            f(np.zeros((0, 2)), square)
        with pytest.raises(ValueError, match="points"):
            f(np.zeros((2, 3)), square)
        with pytest.raises(ValueError, match="polygon"):
            f([[0.5, 0.5]], square[:2])
        with pytest.raises(ValueError, match="finite"):
            f([[np.nan, 0.5]], square)
        with pytest.raises(ValueError, match="finite"):
            f([[0.5, 0.5]], np.where(square > 0.5, np.inf, square))


def test_placement_of_one_point_in_a_regular_polygon_is_its_apothem() -> None:
    # closed form: one point's best clearance in a regular n-gon of circumradius R is the
    # apothem R cos(pi/n), reached by centring it
    R, n = 0.1, 64
    ring = ellipse(R, R, n)[:, :2]
    shift, angle, clear = encircle_placement(ring, [[0.03, -0.02]], max_angle=0.0, tol=1e-6)
    assert clear == pytest.approx(R * math.cos(math.pi / n), abs=2e-4)
    np.testing.assert_allclose(shift, [0.03, -0.02], atol=2e-3)
    assert angle == 0.0


def _clearances(v: np.ndarray, ring: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """``signed_clearance(v, ring + t)`` for each shift ``t`` of ``shifts`` (S, 2), vectorised.

    Moving the ring by ``t`` is moving the outline by ``−t``: per vertex, its distance to
    the nearest edge, positive inside.
    """
    pts = (v[None] - shifts[:, None]).reshape(-1, 2)
    ab = np.roll(ring, -1, axis=0) - ring
    rel = pts[:, None] - ring[None]
    t = np.clip(np.einsum("nmk,mk->nm", rel, ab) / np.sum(ab * ab, axis=1), 0.0, 1.0)
    d = np.linalg.norm(rel - t[..., None] * ab, axis=2).min(axis=1)
    signed = np.where(points_in_polygon(pts, ring), d, -d)
    out: np.ndarray = signed.reshape(len(shifts), -1).min(axis=1)
    return out


def test_placement_against_brute_force_grid() -> None:
    ring = ellipse(0.11, 0.072)[:, :2]
    v = V[:, :2]
    shift, angle, clear = encircle_placement(ring, v)
    # the returned motion is what it says
    assert signed_clearance(v, moved(ring, shift, angle)) == pytest.approx(clear, abs=1e-12)
    assert clear >= signed_clearance(v, ring)
    shifts = np.array(list(itertools.product(np.linspace(-0.05, 0.05, 26), repeat=2)))
    for k in (0, 300, 675):  # the vectorised reference is the signed clearance
        assert _clearances(v, moved(ring, np.zeros(2), 0.3), shifts[k : k + 1])[0] == (
            pytest.approx(signed_clearance(v, moved(ring, shifts[k], 0.3)), abs=1e-12)
        )
    grid = max(
        float(_clearances(v, moved(ring, np.zeros(2), th), shifts).max())
        for th in np.linspace(-0.5, 0.5, 11)
    )
    assert clear >= grid - 1e-3  # the grid's step: 4 mm and 0.1 rad


def test_placement_bad_input() -> None:
    ring = ellipse(0.1, 0.1)[:, :2]
    with pytest.raises(ValueError, match="ring"):
        encircle_placement(np.zeros((2, 2)), V[:, :2])
    with pytest.raises(ValueError, match="ring"):
        encircle_placement(np.full((8, 2), np.nan), V[:, :2])
    with pytest.raises(ValueError, match="ring"):
        encircle_placement(ellipse(0.1, 0.1), V[:, :2])  # (n, 3): not a projection
    with pytest.raises(ValueError, match="outline"):
        encircle_placement(ring, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="outline"):
        encircle_placement(ring, [[0.0, np.inf]])
    with pytest.raises(ValueError, match="max_shift"):
        encircle_placement(ring, V[:, :2], max_shift=-1.0)
    with pytest.raises(ValueError, match="max_shift"):
        encircle_placement(ring, V[:, :2], max_shift=float("nan"))
    with pytest.raises(ValueError, match="max_angle"):
        encircle_placement(ring, V[:, :2], max_angle=-0.1)
    with pytest.raises(ValueError, match="initial_step"):
        encircle_placement(ring, V[:, :2], initial_step=0.0)


def test_judge_bagging_enclose_margin_by_hand() -> None:
    # a 0.2 m square rim 4 cm above a bottom vertex 5 mm from its nearest edge
    rim = np.array([[-0.1, -0.1, 0.44], [0.1, -0.1, 0.44], [0.1, 0.1, 0.44], [-0.1, 0.1, 0.44]])
    v = np.array([[0.095, 0.0, 0.4], [0.0, 0.0, 0.4]])
    assert judge_bagging(rim, v, gamma=0.05).success
    assert judge_bagging(rim, v, gamma=0.05, enclose_margin=0.004).success
    tight = judge_bagging(rim, v, gamma=0.05, enclose_margin=0.006)
    assert not tight.enclosed and not tight.success
    assert "by only 5.0 mm (needs 6.0 mm)" in tight.reason
    assert tight.enclose_clearance == pytest.approx(0.005)
    with pytest.raises(ValueError, match="enclose_margin"):
        judge_bagging(rim, v, gamma=0.05, enclose_margin=-0.001)
    with pytest.raises(ValueError, match="enclose_margin"):
        JudgeConfig(enclose_margin=float("nan"))
    with pytest.raises(ValueError, match="rim"):
        judge_bagging(rim[:, :2], v, gamma=0.05)
    with pytest.raises(ValueError, match="finite"):
        judge_bagging(np.where(rim > 0.4, np.nan, rim), v, gamma=0.05)
    # the loop's judgement takes the margin from its configuration
    bottom = np.array([[0.095, 0.0, 0.4], [0.0, 0.0, 0.4], [0.0, 0.05, 0.4]])
    rim4 = np.array([[-0.1, -0.1, 0.44], [0.1, -0.1, 0.44], [0.1, 0.1, 0.44], [-0.1, 0.1, 0.44]])
    for margin, ok in ((0.004, True), (0.006, False)):
        cfg = LoopConfig(judge=JudgeConfig(enclose_margin=margin))
        state = LoopState.start(cfg, bottom, 0.05, HORIZON, _soi(PRISM))
        assert state.judge(rim4).success is ok
        assert state.verdict is not None and state.verdict.enclosed is ok


# ------------------------------------------------------------------ held under the gate


def test_a_lens_stalled_under_the_gate_is_placed_for_clearance() -> None:
    # the regression: a two-grasp lens centred on the prism's centroid (what matching x†
    # in least squares does) clears the apex by less than the gate asks; held there, the
    # old loop asked for x† forever and gave up
    cfg = LoopConfig()
    assert cfg.gate.enabled
    plan = _gate_plan(ZB)
    state = state_on(plan, config=cfg)
    xd = plan.pre_bagging[-1]
    x = ellipse(0.11, 0.072, z=ZB - 0.06)
    need = cfg.gate.fraction * polygon_distance(V[:, :2], xd[:, :2])
    assert bool(np.all(points_in_polygon(V[:, :2], x[:, :2])))
    assert signed_clearance(V[:, :2], x[:, :2]) < need  # the gate stays shut
    state.observe(x, never_replan)
    assert not state.encircles and state.held_by_gate
    assert state.ceiling == gate_ceiling(ZB, x, cfg.gate.clearance)
    follow = FollowPath()
    follow.enter(state)
    assert follow.update(state, x) == PhaseStep(Phase.HOLD_GATE, None)
    hold = HoldGate()
    hold.enter(state)
    first = hold.update(state, x)
    assert first.next is Phase.HOLD_GATE and first.targets is not None
    # the held target is x† (here already under the ceiling) over the whole horizon
    np.testing.assert_allclose(first.targets, np.repeat(xd[None], HORIZON, axis=0))
    for _ in range(cfg.gate.stall_steps):  # the rim does not move: x† cannot be matched
        step = held(state, x, hold)
        assert step.next is Phase.HOLD_GATE and step.targets is not None
        np.testing.assert_allclose(step.targets, first.targets)
    assert not state.placed
    handover = held(state, x, hold)
    assert handover == PhaseStep(Phase.PLACE, None) and state.placed
    place = Place()
    place.enter(state)
    step = place.update(state, x)  # (on the same rim, as the supervisor hands over)
    assert step.next is Phase.PLACE and step.targets is not None
    np.testing.assert_allclose(step.targets, np.repeat(step.targets[:1], HORIZON, axis=0))
    placed = step.targets[0]
    # now the target is the lowered x† moved horizontally (the shape asked for is kept) ...
    shift = placed - first.targets[0]
    np.testing.assert_allclose(shift, np.broadcast_to(shift[0], shift.shape), atol=1e-12)
    assert shift[0, 2] == pytest.approx(0.0, abs=1e-12) and np.linalg.norm(shift[0]) > 0.005
    # ... so that its centre is where the rim's own shape clears the outline enough for
    # the gate to open
    there = x + (placed.mean(axis=0) - x.mean(axis=0)) * [1.0, 1.0, 0.0]
    assert signed_clearance(V[:, :2], there[:, :2]) >= need
    # the rest of G rises from where the rim was placed, not from x†
    np.testing.assert_allclose(state.offset, np.r_[shift[0, :2], 0.0], atol=1e-12)
    state.observe(there, never_replan)
    assert state.encircles and not state.held_by_gate  # arriving there opens the gate
    np.testing.assert_allclose(state.path, plan.waypoints + state.offset, atol=1e-12)
    assert place.update(state, there) == PhaseStep(Phase.FOLLOW_PATH, None)


def test_a_lens_no_shift_encircles_widens_from_where_it_comes_nearest() -> None:
    # a lens too narrow for the outline, held 2 cm to the side: it must widen, and the
    # target is the lowered x† centred where the lens's own shape comes nearest to
    # encircling the outline (a brute-force grid of shifts), not at x†'s own place
    cfg = LoopConfig()
    plan = _gate_plan(ZB)
    state = state_on(plan, config=cfg)
    x = ellipse(0.11, 0.04, z=ZB - 0.06) + np.array([0.0, 0.02, 0.0])
    v = V[:, :2]
    step_m = 0.0005
    shifts = np.array(list(itertools.product(np.arange(-0.05, 0.05 + 1e-12, step_m),
                                             repeat=2)))  # fmt: skip
    clear = _clearances(v, x[:, :2], shifts)
    assert float(clear.max()) < 0.0  # no shift of this shape has the outline inside
    nearest = x[:, :2].mean(axis=0) + shifts[int(np.argmax(clear))]
    phase: HoldGate | Place = HoldGate()
    phase.enter(state)
    first = held(state, x, phase)
    assert first.targets is not None
    for _ in range(cfg.gate.stall_steps + 3):
        step = held(state, x, phase)
        if step.targets is None:  # the hold hands over to the placement
            assert step.next is Phase.PLACE
            phase = Place()
            phase.enter(state)
            step = phase.update(state, x)
        assert step.targets is not None
    assert isinstance(phase, Place)
    placed = step.targets[0]
    # x†'s shape, moved horizontally ...
    move = placed - first.targets[0]
    np.testing.assert_allclose(move, np.broadcast_to(move[0], move.shape), atol=1e-12)
    assert move[0, 2] == pytest.approx(0.0, abs=1e-12)
    # ... its centre where the lens comes nearest (to the grid's step and the search's
    # tolerance), 2 cm from x†'s own
    assert np.linalg.norm(placed[:, :2].mean(axis=0) - nearest) <= 2e-3
    assert np.linalg.norm(move[0, :2]) > 0.01
    # the rest of G rises from there
    np.testing.assert_allclose(state.offset, np.r_[move[0, :2], 0.0], atol=1e-12)


def test_the_held_target_is_x_dagger_lowered_under_the_ceiling() -> None:
    # x† in the bottom plane (as the bagging SOI puts it): held under the gate, the rim is
    # asked for x†'s shape lowered to the ceiling; before it, following G stops at the cap
    xd = ellipse(0.13, 0.13, z=ZB)
    s = np.linspace(0.0, 1.0, 6)[:, None, None]
    pre = xd[None] + (s - 1.0) * np.array([0.0, 0.0, 0.12])  # 2.4 cm apart up to x†
    up = np.array([0.0, 0.0, 0.025])
    plan = _plan(pre, np.stack([xd, xd + up, xd + 2 * up]))
    # the flat targets (gate.plan_view off); with it on, see the end of the test
    cfg = LoopConfig(path=PathConfig(realign_targets=False), gate=GateConfig(plan_view=False))
    state = state_on(plan, config=cfg)
    t = 2 * np.pi * np.arange(32) / 32
    x = ellipse(0.11, 0.072, z=ZB - 0.048)
    x[:, 2] += 0.01 * np.cos(t)  # tilted: 1 cm above its mean height at the most
    state.observe(x, never_replan)
    ceiling = ZB - 0.01 - cfg.gate.clearance
    assert state.ceiling == pytest.approx(ceiling, abs=1e-12)
    assert state.cap == 4 and state.index == 3 and not state.held_by_gate
    follow = FollowPath()
    follow.enter(state)
    step = follow.update(state, x)
    assert step.next is Phase.FOLLOW_PATH and step.targets is not None
    # the targets run up to the waypoint under the ceiling, no further
    np.testing.assert_allclose(
        step.targets, paced_targets(pre[2:5], x, cfg.path.step, HORIZON), atol=1e-12
    )
    np.testing.assert_allclose(step.targets[-1], pre[4], atol=1e-12)
    assert float(step.targets[:, :, 2].mean(axis=1).max()) < ceiling
    x_cap = x + np.array([0.0, 0.0, 0.024])  # come up to the cap
    state.observe(x_cap, never_replan)
    assert state.index == 4 and state.held_by_gate
    assert follow.update(state, x_cap) == PhaseStep(Phase.HOLD_GATE, None)
    hold = HoldGate()
    hold.enter(state)
    step = hold.update(state, x_cap)
    assert step.next is Phase.HOLD_GATE and step.targets is not None
    lowered = xd + np.array([0.0, 0.0, state.ceiling - ZB])
    np.testing.assert_allclose(step.targets, np.repeat(lowered[None], HORIZON, axis=0))
    np.testing.assert_allclose(state.low_goal, lowered)
    assert state.index == state.cap
    # gate.plan_view (the default): the same horizontal shapes and mean heights, each
    # keypoint keeping the rim's own height offset (its tilt or sag), pre-bagging and held
    pv = state_on(plan, config=LoopConfig(path=PathConfig(realign_targets=False)))
    pv.observe(x, never_replan)
    follow = FollowPath()
    follow.enter(pv)
    flat = paced_targets(pre[2:5], x, cfg.path.step, HORIZON)
    got = follow.update(pv, x).targets
    assert got is not None
    np.testing.assert_allclose(got[:, :, :2], flat[:, :, :2], atol=1e-12)
    np.testing.assert_allclose(got[:, :, 2].mean(axis=1), flat[:, :, 2].mean(axis=1))
    offsets = x[:, 2] - x[:, 2].mean()
    np.testing.assert_allclose(got[:, :, 2] - got[:, :, 2].mean(axis=1)[:, None],
                               np.broadcast_to(offsets, (HORIZON, 32)), atol=1e-12)  # fmt: skip
    pv.observe(x_cap, never_replan)
    hold = HoldGate()
    hold.enter(pv)
    held = hold.update(pv, x_cap).targets
    assert held is not None
    np.testing.assert_allclose(held[0, :, :2], lowered[:, :2])
    np.testing.assert_allclose(held[0, :, 2], lowered[0, 2] + offsets, atol=1e-12)


def test_arriving_at_an_encircling_shape_opens_the_gate() -> None:
    # held (and also when placed): once the rim encircles the outline by the gate's
    # fraction the phase hands over to following G, which then leads past the cap
    plan = _gate_plan(ZB)
    shut = ellipse(0.11, 0.072, z=ZB - 0.06)
    wide = ellipse(0.125, 0.125, z=ZB - 0.06)
    for phase in (HoldGate(), Place()):
        state = state_on(plan)
        state.observe(shut, never_replan)
        phase.enter(state)
        assert phase.update(state, shut).next is phase.phase
        state.observe(wide, never_replan)
        assert state.encircles and not state.held_by_gate and state.cap == 3
        assert phase.update(state, wide) == PhaseStep(Phase.FOLLOW_PATH, None)
        follow = FollowPath()
        follow.enter(state)
        step = follow.update(state, wide)
        assert step.next is Phase.FOLLOW_PATH and step.targets is not None
        # (up past the waypoint that capped it)
        assert float(step.targets[-1, :, 2].mean()) > float(state.path[1, :, 2].mean()) + 0.01
    # the hysteresis: open, the gate shuts again only when a vertex is outside the rim
    state = state_on(plan)
    state.observe(wide, never_replan)
    assert state.encircles
    state.observe(shut, never_replan)
    assert state.encircles  # inside, if by less than the fraction
    outside = shut + np.array([0.04, 0.0, 0.0])
    assert signed_clearance(V[:, :2], outside[:, :2]) < 0.0
    state.observe(outside, never_replan)
    assert not state.encircles and state.held_by_gate


def test_a_placed_rim_that_stops_improving_gives_up() -> None:
    # placed and still approaching the target: no give-up, however long; once it stops
    # improving by stall_progress, FAILED after give_up_steps (never encircled)
    gate = GateConfig(give_up_steps=5, stall_progress=2e-5)
    plan = _gate_plan(ZB)
    state = state_on(plan, config=LoopConfig(gate=gate))
    x = ellipse(0.11, 0.072, z=ZB - 0.074)
    state.observe(x, never_replan)
    assert state.held_by_gate
    place = Place()
    place.enter(state)
    assert state.placed
    for k in range(3 * gate.give_up_steps):
        x = x + np.array([0.0, 0.0, 0.001])  # up toward the held height (5 cm under the bottom)
        step = held(state, x, place)
        assert step.next is Phase.PLACE, k
    assert state.outcome is None
    for _ in range(gate.give_up_steps - 1):  # the rim stops: each step counts
        assert held(state, x, place).next is Phase.PLACE
    step = held(state, x, place)
    assert step.next is Phase.FAILED and state.outcome is Outcome.NEVER_ENCIRCLED
    assert step.targets is not None and step.targets.shape == (HORIZON, 32, 3)
    failed = Failed()
    failed.enter(state)
    end = failed.update(state, x)
    assert end.next is Phase.FAILED
    np.testing.assert_array_equal(end.targets, np.repeat(x[None], HORIZON, axis=0))


def test_a_shut_gate_at_the_goal_sends_the_rim_back_under_it() -> None:
    # at G's last waypoint with a vertex outside the rim: back to the hold, or to the
    # placement when the rim was placed before under this plan (FollowPath likewise)
    plan = _gate_plan(ZB)
    x = ellipse(0.11, 0.072, z=ZB + 0.05) + np.array([0.04, 0.0, 0.0])
    assert signed_clearance(V[:, :2], x[:, :2]) < 0.0
    for placed, to in ((False, Phase.HOLD_GATE), (True, Phase.PLACE)):
        state = state_on(plan)
        state.observe(x, never_replan)
        assert state.at_last_waypoint and not state.encircles and state.held_by_gate
        state.placed = placed
        at_goal = AtGoal()
        at_goal.enter(state)
        assert at_goal.update(state, x) == PhaseStep(to, None)
        follow = FollowPath()
        follow.enter(state)
        assert follow.update(state, x) == PhaseStep(to, None)
        assert state.outcome is None and state.verdict is None  # not judged
    # gate off: the same rim is at the goal
    state = state_on(plan, config=LoopConfig(gate=GateConfig(enabled=False)))
    state.observe(x, never_replan)
    assert state.encircles and not state.held_by_gate
    follow = FollowPath()
    follow.enter(state)
    assert follow.update(state, x) == PhaseStep(Phase.AT_GOAL, None)


# ------------------------------------------------- the rise through the gate is vertical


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
    # ceiling zb − (max z − mean z of the rim) − gate.clearance is x† lowered to that
    # height; the others, and the bagging stage, are the planned waypoints.  (The targets
    # as planned: gate.plan_view, which keeps the rim's own sag, is tested above.)
    cfg = LoopConfig(path=PathConfig(realign_targets=False), gate=GateConfig(plan_view=False))
    bv = BOX.bottom_vertices()
    zb = float(bv[:, 2].min())
    centre = bv[:, :2].mean(axis=0)
    plan = _diagonal_plan(zb, centre)
    state = state_on(plan, BOX, cfg)
    # a tilted rim (spread 4 cm above its mean) held centred 6 cm under the bottom,
    # clearing the box's outline by ~4 cm: the gate opens
    t = 2 * np.pi * np.arange(32) / 32
    x = np.column_stack(
        [centre[0] + 0.11 * np.cos(t), centre[1] + 0.09 * np.sin(t), zb - 0.06 + 0.04 * np.cos(t)]
    )
    state.index = 9
    state.observe(x, never_replan)
    assert state.encircles and 9 <= state.index < plan.pre_bagging.shape[0] - 1
    ceiling = zb - 0.04 - cfg.gate.clearance
    assert state.ceiling == pytest.approx(ceiling, abs=1e-12)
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
    np.testing.assert_allclose(state.path, G, atol=1e-12)
    np.testing.assert_allclose(vertical_rise(W, n_pre, state.ceiling), G, atol=1e-12)
    follow = FollowPath()
    follow.enter(state)
    step = follow.update(state, x)
    assert step.next is Phase.FOLLOW_PATH and step.targets is not None
    # the targets are that path paced from where the rim is (the waypoint before on)
    np.testing.assert_allclose(
        step.targets, paced_targets(G[state.index - 1 :], x, cfg.path.step, HORIZON), atol=1e-12
    )
    # the test bites: some target is in the rise, and its planned waypoint is off-centre
    # by more than the clearance a gate opens with
    rise = [i for i in range(state.index + 1, n_pre - 1) if float(W[i, :, 2].mean()) > ceiling]
    assert rise and rise[0] <= state.index + HORIZON
    assert np.linalg.norm(W[rise[0], :, :2].mean(axis=0) - centre) > 0.008
    # with the gate off the loop follows the plan as planned
    off = state_on(plan, BOX, LoopConfig(path=PathConfig(realign_targets=False),
                                         gate=GateConfig(enabled=False)))  # fmt: skip
    off.index = 9
    off.observe(x, never_replan)
    assert off.path is W and off.index >= 9
    follow = FollowPath()
    follow.enter(off)
    got = follow.update(off, x).targets
    np.testing.assert_allclose(
        got, paced_targets(W[off.index - 1 :], x, cfg.path.step, HORIZON), atol=1e-12
    )
    # a static-goal baseline is never sent those waypoints: it has no path to rise along
    ibvs = BaggingController(BaggingTask(BOX, OMEGA), controller="ibvs", config=cfg)
    ibvs.start(x)
    assert ibvs.phase is Phase.SERVO_PRE_BAGGING
    assert ibvs.state is not None and ibvs.state.plan is None


def test_vertical_rise_and_gate_ceiling_by_hand() -> None:
    # three waypoints 1 cm apart below x† (which is off to the side and 3 cm up)
    xd = ellipse(0.1, 0.08, n=8, z=0.03) + np.array([0.02, 0.0, 0.0])
    path = np.stack([ellipse(0.1, 0.08, n=8, z=0.01 * k) for k in range(3)] + [xd, xd + 0.01])
    out = vertical_rise(path, 4, 0.015)
    np.testing.assert_array_equal(out[[0, 1, 3, 4]], path[[0, 1, 3, 4]])
    np.testing.assert_allclose(out[2], xd + np.array([0.0, 0.0, -0.01]), atol=1e-15)
    assert vertical_rise(path, 4, 0.025) is path  # nothing above the ceiling: no copy
    assert vertical_rise(path, 1, -1.0) is path  # no pre-bagging waypoint before x†
    tilted = ellipse(0.1, 0.1, n=4, z=0.2)
    tilted[:, 2] += [0.02, 0.0, -0.02, 0.0]
    assert gate_ceiling(0.4, tilted, 0.01) == pytest.approx(0.4 - 0.02 - 0.01)


@pytest.mark.parametrize(
    "call",
    [
        lambda: gate_ceiling(0.4, np.full((8, 3), np.nan), 0.01),
        lambda: gate_ceiling(float("nan"), ellipse(0.1, 0.1, n=8), 0.01),
        lambda: gate_ceiling(0.4, ellipse(0.1, 0.1, n=8)[:, :2], 0.01),
        lambda: vertical_rise(np.zeros((4, 8, 3)), 2, float("nan")),
        lambda: vertical_rise(np.full((4, 8, 3), np.nan), 2, 0.0),
        lambda: vertical_rise(np.zeros((4, 8, 2)), 2, 0.0),
        lambda: vertical_rise(np.zeros((4, 8, 3)), 0, -1.0),
        lambda: vertical_rise(np.zeros((4, 8, 3)), 9, -1.0),
    ],
    ids=[
        "ceiling-nan-rim",
        "ceiling-nan-bottom",
        "ceiling-2d-rim",
        "rise-nan-ceiling",
        "rise-nan-path",
        "rise-2d-path",
        "rise-n_pre-0",
        "rise-n_pre-past-K",
    ],
)
def test_gate_functions_bad_input(call) -> None:
    with pytest.raises(ValueError):
        call()


def test_plan_view_goal_keeps_the_shape_and_mean_and_takes_the_sag() -> None:
    # by hand: a flat goal, a rim sagging 4 cm between grasps along x
    t = 2 * np.pi * np.arange(32) / 32
    goal = ellipse(0.12, 0.12, z=ZB - 0.02)
    x = ellipse(0.1, 0.07, z=ZB - 0.08)
    x[:, 2] -= 0.04 * np.sin(t) ** 2
    out = plan_view_goal(goal, x)
    np.testing.assert_allclose(out[:, :2], goal[:, :2])
    assert float(out[:, 2].mean()) == pytest.approx(ZB - 0.02, abs=1e-12)
    np.testing.assert_allclose(out[:, 2] - (ZB - 0.02), x[:, 2] - x[:, 2].mean(), atol=1e-12)
    with pytest.raises(ValueError, match="same shape"):
        plan_view_goal(goal, x[:16])
    with pytest.raises(ValueError, match="goal"):
        plan_view_goal(np.full((32, 3), np.nan), x)
    # a horizon of targets is each target's own plan-view goal
    horizon = np.stack([goal, goal + np.array([0.01, 0.0, 0.03]), goal * np.array([1.1, 0.9, 1.0])])
    np.testing.assert_allclose(
        plan_view_goal(horizon, x), [plan_view_goal(g, x) for g in horizon], atol=1e-15
    )
    with pytest.raises(ValueError, match="goal"):
        plan_view_goal(np.full((2, 32, 3), np.nan), x)
    with pytest.raises(ValueError, match="same shape"):
        plan_view_goal(horizon[:, :16], x)
