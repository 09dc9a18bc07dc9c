"""The supervisor's phases, driven through ``enter``/``update`` on hand-made states.

Every row of :data:`soibag.loop.TRANSITIONS` has a scenario here that makes it happen;
a row without one fails the table test.  The plan is hand-made (straight interpolation
x0 → x† → x*), so nothing random is involved.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.optimize import brentq

from soibag.frames import align_ring
from soibag.geometry import ellipse_perimeter
from soibag.loop import TRANSITIONS, BaggingTask, LoopConfig, Outcome, Phase
from soibag.loop.phases import (
    AtGoal,
    Done,
    Failed,
    FollowPath,
    HoldGate,
    PhaseStep,
    Place,
    ServoGoal,
    ServoPreBagging,
)
from soibag.loop.state import LoopState
from soibag.loop.supervisor import PathSupervisor, ServoSupervisor
from soibag.loop.task import task_soi
from soibag.objects import catalogue
from soibag.planning import SOIPlan

OBJ = catalogue()["coffee_box"]
TASK = BaggingTask(OBJ, 0.68)
SOI = task_soi(TASK)
FloatArray = NDArray[np.float64]


def rim(cx: float, cy: float, z: float, ratio: float = 0.6, n: int = 32) -> FloatArray:
    a = brentq(lambda a: ellipse_perimeter(a, ratio * a) - 0.68, 0.01, 1.0)
    t = 2 * np.pi * np.arange(n) / n
    return np.column_stack([cx + a * np.cos(t), cy + ratio * a * np.sin(t), np.full(n, z)])


X0 = rim(0.1, 0.0, 0.28)  # 10 cm off-centre, 12 cm below the bottom: the gate is shut
XD = align_ring(SOI.x_dagger, X0)
XS = align_ring(SOI.x_star, X0)


def hand_plan() -> SOIPlan:
    pre = np.stack([X0 + (XD - X0) * t for t in np.linspace(0.0, 1.0, 9)])
    bag = np.stack([XD + (XS - XD) * t for t in np.linspace(0.0, 1.0, 4)])
    return SOIPlan(pre, bag, np.concatenate([pre, bag[1:]]), True, 0.0)


def no_replan(x: FloatArray) -> SOIPlan:
    raise AssertionError("no re-plan expected")


def path_state(x: FloatArray, *, index: int | None = None, config: LoopConfig | None = None
               ) -> LoopState:  # fmt: skip
    state = LoopState.start(config or LoopConfig(), OBJ.bottom_vertices(), TASK.gamma, 10, SOI)
    state.new_plan(hand_plan())
    state.observe(x, no_replan)
    if index is not None:
        state.index = index
    return state


def servo_state(x: FloatArray) -> LoopState:
    state = LoopState.start(LoopConfig(), OBJ.bottom_vertices(), TASK.gamma, 1, SOI)
    state.x, state.path = x, np.stack([XD, XS])
    return state


Behaviour = FollowPath | HoldGate | Place | AtGoal | Done | ServoPreBagging | ServoGoal


def run_until_change(phase: Behaviour, state: LoopState, x: FloatArray, limit: int = 200
                     ) -> tuple[PhaseStep, int]:  # fmt: skip
    """Enter ``phase`` and update it on ``x`` until it names another phase: (step, updates)."""
    phase.enter(state)
    for k in range(1, limit + 1):
        step = phase.update(state, x)
        if step.next is not phase.phase:
            return step, k
        assert step.targets is not None and step.targets.shape == (state.horizon, 32, 3)
    raise AssertionError(f"{phase.phase} did not hand over in {limit} updates")


# -- one scenario per row of TRANSITIONS ------------------------------------------------


def follow_to_hold() -> tuple[PhaseStep, int]:
    state = path_state(X0)
    assert state.low_goal is not None  # x0 does not encircle the outline
    state.index = state.cap
    return run_until_change(FollowPath(), state, X0)


def follow_to_place() -> tuple[PhaseStep, int]:
    state = path_state(X0)
    state.index, state.placed = state.cap, True
    return run_until_change(FollowPath(), state, X0)


def follow_to_goal() -> tuple[PhaseStep, int]:
    state = path_state(XS)
    assert state.low_goal is None  # x* encircles the outline: the gate is open
    state.index = state.path.shape[0] - 1  # type: ignore[union-attr]
    return run_until_change(FollowPath(), state, XS)


def hold_opens() -> tuple[PhaseStep, int]:
    return run_until_change(HoldGate(), path_state(XS), XS)


def hold_to_place() -> tuple[PhaseStep, int]:
    state = path_state(X0)
    state.index = state.cap
    step, k = run_until_change(HoldGate(), state, X0)
    # the first update sets the best distance, then stall_steps updates without progress
    assert k == state.config.gate.stall_steps + 2 and state.placed
    return step, k


def place_opens() -> tuple[PhaseStep, int]:
    return run_until_change(Place(), path_state(XS), XS)


def place_gives_up() -> tuple[PhaseStep, int]:
    state = path_state(X0)
    state.index = state.cap
    step, k = run_until_change(Place(), state, X0)
    assert k == state.config.gate.give_up_steps + 1
    assert state.outcome is Outcome.NEVER_ENCIRCLED and step.targets is not None
    return step, k


def goal_gate_shuts() -> tuple[PhaseStep, int]:
    state = path_state(X0)
    state.index = state.cap
    return run_until_change(AtGoal(), state, X0)


def goal_gate_shuts_placed() -> tuple[PhaseStep, int]:
    state = path_state(X0)
    state.index, state.placed = state.cap, True
    return run_until_change(AtGoal(), state, X0)


def goal_bagged() -> tuple[PhaseStep, int]:
    state = path_state(XS)
    state.index = state.path.shape[0] - 1  # type: ignore[union-attr]
    step, k = run_until_change(AtGoal(), state, XS)
    assert k == 1 and state.outcome is Outcome.BAGGED and state.verdict is not None
    assert state.verdict.success and step.targets is not None
    return step, k


def goal_within_tol() -> tuple[PhaseStep, int]:
    state = path_state(XS)
    state.index = state.path.shape[0] - 1  # type: ignore[union-attr]
    state.max_penetration = 0.02  # the rim entered the object: no lift or re-centring helps
    step, k = run_until_change(AtGoal(), state, XS)
    assert k == 1 and state.outcome is Outcome.STALLED_AT_GOAL
    return step, k


def servo_switch() -> tuple[PhaseStep, int]:
    step, k = run_until_change(ServoPreBagging(), servo_state(XD), XD)
    assert k == 1 and step.targets is None  # hands over on the same rim
    return step, k


def servo_bagged() -> tuple[PhaseStep, int]:
    state = servo_state(XS)
    step, k = run_until_change(ServoGoal(), state, XS)
    assert state.outcome is Outcome.BAGGED
    return step, k


def servo_stalled() -> tuple[PhaseStep, int]:
    state = servo_state(XS)
    state.max_penetration = 0.02
    x = XS + np.array([0.0, 0.0, -0.02])  # 2 cm from x*: not within goal.tol
    step, k = run_until_change(ServoGoal(), state, x)
    assert k == state.config.servo.stall_steps + 1 and state.outcome is Outcome.STALLED_AT_GOAL
    return step, k


SCENARIOS: dict[tuple[Phase, str], Callable[[], tuple[PhaseStep, int]]] = {
    (Phase.FOLLOW_PATH, "gate shut at its cap"): follow_to_hold,
    (Phase.FOLLOW_PATH, "gate shut at its cap, placed before"): follow_to_place,
    (Phase.FOLLOW_PATH, "last waypoint reached"): follow_to_goal,
    (Phase.HOLD_GATE, "gate opened"): hold_opens,
    (Phase.HOLD_GATE, "held without progress"): hold_to_place,
    (Phase.PLACE, "gate opened"): place_opens,
    (Phase.PLACE, "placed without progress"): place_gives_up,
    (Phase.AT_GOAL, "gate shut"): goal_gate_shuts,
    (Phase.AT_GOAL, "gate shut, placed before"): goal_gate_shuts_placed,
    (Phase.AT_GOAL, "bagged with margin"): goal_bagged,
    (Phase.AT_GOAL, "within tolerance or stalled"): goal_within_tol,
    (Phase.SERVO_PRE_BAGGING, "within tolerance or stalled"): servo_switch,
    (Phase.SERVO_GOAL, "bagged with margin"): servo_bagged,
    (Phase.SERVO_GOAL, "within tolerance or stalled"): servo_stalled,
}


@pytest.mark.parametrize("row", TRANSITIONS, ids=lambda r: f"{r[0].value}:{r[1]}")
def test_every_transition_of_the_table_happens(row: tuple[Phase, str, Phase]) -> None:
    source, condition, target = row
    step, _ = SCENARIOS[(source, condition)]()
    assert step.next is target


def test_the_table_has_no_row_without_a_scenario_and_no_scenario_without_a_row() -> None:
    assert set(SCENARIOS) == {(a, c) for a, c, _ in TRANSITIONS}


def test_the_table_is_in_the_docs() -> None:
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "api" / "loop.md").read_text()
    for source, _, target in TRANSITIONS:
        assert source.value in page and target.value in page


def test_servo_pre_bagging_switches_when_stalled() -> None:
    state = servo_state(X0)
    step, k = run_until_change(ServoPreBagging(), state, X0)
    assert step.next is Phase.SERVO_GOAL and k == state.config.servo.stall_steps + 1


def test_at_goal_stalls_to_done_after_its_stall_steps() -> None:
    x = XS + np.array([0.0, 0.0, -0.02])  # 2 cm from x*: not within goal.tol
    state = path_state(x)
    state.index = state.path.shape[0] - 1  # type: ignore[union-attr]
    state.max_penetration = 0.02
    step, k = run_until_change(AtGoal(), state, x)
    assert step.next is Phase.DONE and k == state.config.goal.stall_steps + 1


def test_terminal_phases_hold_the_rim() -> None:
    state = path_state(XS)
    for phase in (Done(), Failed()):
        phase.enter(state)
        step = phase.update(state, XS)
        assert step.next is phase.phase and phase.phase.terminal
        assert step.targets is not None
        np.testing.assert_array_equal(step.targets, np.repeat(XS[None], 10, axis=0))
    assert not any(p.terminal for p in Phase if p not in (Phase.DONE, Phase.FAILED))


def test_the_path_supervisor_hands_over_on_the_same_rim() -> None:
    # at the last waypoint with the gate open, one update goes FOLLOW_PATH -> AT_GOAL -> DONE
    state = LoopState.start(LoopConfig(), OBJ.bottom_vertices(), TASK.gamma, 10, SOI)
    state.new_plan(hand_plan())
    sup = PathSupervisor(no_replan)
    sup.start(state, X0)
    assert sup.phase is Phase.FOLLOW_PATH
    for _ in range(10):
        targets = sup.update(state, XS)
        if sup.phase.terminal:
            break
    assert sup.phase is Phase.DONE and sup.acting is Phase.AT_GOAL
    assert state.outcome is Outcome.BAGGED and targets.shape == (10, 32, 3)


def test_a_replan_reenters_the_path_phase_with_fresh_state() -> None:
    plans: list[FloatArray] = []

    def replan(x: FloatArray) -> SOIPlan:
        plans.append(x)
        return hand_plan()

    state = LoopState.start(LoopConfig(), OBJ.bottom_vertices(), TASK.gamma, 10, SOI)
    state.new_plan(hand_plan())
    sup = PathSupervisor(replan)
    sup.start(state, X0)
    state.index, state.placed, state.lift = 11, True, 0.01
    state.offset = np.array([0.01, 0.0, 0.0])
    far = X0 + np.array([0.0, 0.0, -0.3])  # 30 cm from every remaining waypoint
    sup.update(state, far)
    assert len(plans) == 1 and state.n_replans == 1
    assert not state.placed and state.lift == 0.0 and not np.any(state.offset)
    assert sup.phase in (Phase.FOLLOW_PATH, Phase.HOLD_GATE)


def test_straying_after_the_last_replan_is_a_fault() -> None:
    from soibag.errors import ControlFault

    state = LoopState.start(LoopConfig(), OBJ.bottom_vertices(), TASK.gamma, 10, SOI)
    state.new_plan(hand_plan())
    state.n_replans = state.config.path.max_replans
    with pytest.raises(ControlFault, match="strayed"):
        state.observe(X0 + np.array([0.0, 0.0, -0.3]), no_replan)


def test_the_servo_supervisor_needs_no_plan_and_uses_static_goals() -> None:
    state = LoopState.start(LoopConfig(), OBJ.bottom_vertices(), TASK.gamma, 1, SOI)
    sup = ServoSupervisor()
    assert not sup.needs_plan
    sup.start(state, X0)
    t = sup.update(state, X0)
    assert sup.phase is Phase.SERVO_PRE_BAGGING and state.plan is None
    np.testing.assert_allclose(t[0], XD, atol=1e-12)
    t = sup.update(state, XD)  # at x†: the goal is now x*
    assert sup.phase is Phase.SERVO_GOAL
    np.testing.assert_allclose(t[0], XS, atol=1e-12)


def test_a_supervisor_refuses_a_phase_it_does_not_have() -> None:
    state = LoopState.start(LoopConfig(), OBJ.bottom_vertices(), TASK.gamma, 1, SOI)
    with pytest.raises(ValueError, match="no phase 'hold_gate'"):
        ServoSupervisor().enter(state, Phase.HOLD_GATE)


def test_at_goal_lifts_when_only_an_unseen_arc_could_hang_below_gamma_half() -> None:
    # at x*, three keypoints at each end unseen (under the grippers): the success test
    # cannot be sure of their height (their arcs' bound hangs below γ/2 + margin), the
    # tracked rim taken whole is bagged; the goal is raised, the run does not end
    state = LoopState.start(LoopConfig(), OBJ.bottom_vertices(), TASK.gamma, 10, SOI,
                            perimeter=0.68, surface=OBJ.signed_distance)  # fmt: skip
    state.new_plan(hand_plan())
    state.observe(XS, no_replan)
    state.index = state.path.shape[0] - 1  # type: ignore[union-attr]
    seen = np.ones(32, dtype=bool)
    seen[[31, 0, 1, 15, 16, 17]] = False
    state.observed = seen
    goal = AtGoal()
    goal.enter(state)
    step = goal.update(state, XS)
    assert state.verdict is not None and state.estimate_verdict is not None
    assert state.estimate_verdict.success
    assert not state.bagged_with_margin()
    assert state.verdict.clearance < state.clearance_goal
    assert state.lift == pytest.approx(state.config.goal.lift_step)
    assert step.next is Phase.AT_GOAL and state.outcome is None


def _at_goal_sagging(margin_over: float) -> tuple[LoopState, PhaseStep]:
    """One AtGoal step at ``x*`` with γ raised so its lowest point sags below γ/2 + the
    clearance margin, and the judge's enclosure margin ``margin_over`` beyond how far
    ``x*`` encloses the outline (a negative value: x* meets the margin)."""
    from dataclasses import replace

    from soibag.geometry import signed_clearance

    s = signed_clearance(OBJ.bottom_vertices()[:, :2], XS[:, :2])
    assert s > 0.0  # x* encircles the outline
    base = LoopConfig()
    cfg = replace(base, judge=replace(base.judge, enclose_margin=s + margin_over))
    z_bottom = float(OBJ.bottom_vertices()[:, 2].min())
    gamma = 2.0 * (float(XS[:, 2].min()) - z_bottom) + 0.01  # the lowest point 5 mm short
    state = LoopState.start(cfg, OBJ.bottom_vertices(), gamma, 10, SOI, perimeter=0.68,
                            surface=OBJ.signed_distance)  # fmt: skip
    state.new_plan(hand_plan())
    state.observe(XS, no_replan)
    state.index = state.path.shape[0] - 1  # type: ignore[union-attr]
    goal = AtGoal()
    goal.enter(state)
    return state, goal.update(state, XS)


def test_at_goal_lifts_a_rim_around_the_outline_by_less_than_the_margin() -> None:
    # every vertex inside the rim, by 2 mm less than the verdict's margin, and the rim
    # sags below γ/2: the lift is tried (the margin is asked of the verdict, not of the
    # lift) and the run goes on under the raised goal
    state, step = _at_goal_sagging(0.002)
    assert state.verdict is not None and not state.verdict.enclosed
    assert state.verdict.enclose_clearance > 0.0
    assert state.lift == pytest.approx(state.config.goal.lift_step)
    assert step.next is Phase.AT_GOAL and state.outcome is None


def test_at_goal_does_not_lift_a_rim_with_a_vertex_outside() -> None:
    # the same rim seen shifted sideways until a vertex is outside: no lift (raising a rim
    # that does not go around the outline would catch it)
    from soibag.geometry import signed_clearance

    outline = OBJ.bottom_vertices()[:, :2]
    state, _ = _at_goal_sagging(-0.001)
    # the rim's narrowest way round the box is across it (y): shifted that way past it
    moved = XS + np.array([0.0, signed_clearance(outline, XS[:, :2]) + 0.005, 0.0])
    assert signed_clearance(outline, moved[:, :2]) < 0.0
    state.lift = 0.0
    state.observe(moved, no_replan)
    goal = AtGoal()
    goal.enter(state)
    step = goal.update(state, moved)
    assert state.lift == 0.0 and step.next is not Phase.DONE


def _counting_judge(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Count the calls of the success test made through LoopState."""
    import soibag.loop.state as state_module

    calls: list[int] = []
    real = state_module.judge_bagging

    def counted(*args: object, **kwargs: object) -> object:
        calls.append(1)
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(state_module, "judge_bagging", counted)
    return calls


def test_a_judgement_asked_for_later_is_the_one_judge_makes_now(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    state = LoopState.start(LoopConfig(), OBJ.bottom_vertices(), TASK.gamma, 10, SOI,
                            perimeter=0.68, surface=OBJ.signed_distance)  # fmt: skip
    seen = np.ones(32, dtype=bool)
    seen[[31, 0, 1, 15, 16, 17]] = False
    state.observed = seen
    state.max_penetration = 0.0
    now = state.judge(XS)
    eager = (state.verdict, state.estimate_verdict)
    assert not eager[0].success and eager[1] is not None and eager[1].success  # type: ignore[union-attr]
    calls = _counting_judge(monkeypatch)
    state.judge_later(XS)
    # the inputs are taken when asked: what changes after does not enter the judgement
    state.max_penetration = 0.05
    state.observed = None
    assert not calls
    assert state.verdict == now and state.estimate_verdict == eager[1]
    assert len(calls) == 2  # both tests, once
    assert state.verdict == now and len(calls) == 2  # kept
    # a new request replaces it, with the inputs of then
    state.judge_later(XS)
    assert state.verdict is not None and "entered the object" in state.verdict.reason


def test_at_goal_does_not_judge_a_rim_still_rising_to_the_height(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # at x* lowered 4 cm, not stalled, farther than goal.tol from the goal: nothing at
    # this step depends on the success test, which is not computed; once stalled it is
    state = LoopState.start(LoopConfig(), OBJ.bottom_vertices(), TASK.gamma, 10, SOI,
                            perimeter=0.68, surface=OBJ.signed_distance)  # fmt: skip
    state.new_plan(hand_plan())
    low = XS - np.array([0.0, 0.0, 0.04])
    state.observe(low, no_replan)
    state.index = state.path.shape[0] - 1  # type: ignore[union-attr]
    assert state.goal_error > state.config.goal.tol
    calls = _counting_judge(monkeypatch)
    goal = AtGoal()
    goal.enter(state)
    step = goal.update(state, low)
    assert step.next is Phase.AT_GOAL and not calls
    # read, it is the one judge() makes
    v = state.verdict
    assert v is not None and len(calls) == 1 and not v.success
    assert v.clearance < state.clearance_goal
    calls.clear()
    for _ in range(state.config.goal.stall_steps + 1):
        step = goal.update(state, low)
        if calls:
            break
    assert calls  # stalled: the lift's decision needs the test
