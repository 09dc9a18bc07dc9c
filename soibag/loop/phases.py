"""The supervisor's phases: an explicit state machine over the planned path.

Each phase is a small class with ``enter(state)``, which sets up its own detectors, and
``update(state, x)``, which returns a :class:`PhaseStep`: the targets for the controller
and the phase to be in next.  A step whose ``targets`` is ``None`` hands over at once:
the next phase is entered and updated on the same rim.  :class:`LoopState` holds what
the phases share; :meth:`LoopState.observe` brings it up to date with each tracked rim
before the phase runs.

Our supervisor (:class:`PathSupervisor`, paper Sec. IV-D) follows ``G``:

=================  ==================================================  ===============
from               condition (evaluated on this step's rim)            to
=================  ==================================================  ===============
any path phase     the rim strayed ``replan_distance`` from ``G``      FOLLOW_PATH
                   (re-planned: fresh state)
FOLLOW_PATH        the gate is shut and the index reached its cap      HOLD_GATE
FOLLOW_PATH        ... and the rim was placed before under this plan   PLACE
FOLLOW_PATH        the index reached the last waypoint                 AT_GOAL
HOLD_GATE          the gate opened                                     FOLLOW_PATH
HOLD_GATE          held ``gate.stall_steps`` without progress          PLACE
PLACE              the gate opened                                     FOLLOW_PATH
PLACE              placed ``gate.give_up_steps`` without progress      FAILED
AT_GOAL            the gate shut (a vertex outside the rim)            HOLD_GATE/PLACE
AT_GOAL            the success test holds, lowest point                DONE
                   ``goal.clearance_margin`` above ``γ/2``
AT_GOAL            within ``goal.tol``, or ``goal.stall_steps``        DONE
                   without progress, and no lift or re-centring left
=================  ==================================================  ===============

The servo baselines' supervisor (:class:`ServoSupervisor`), as their papers and ours
describe them: a static ``x†``, then a static ``x*``:

=================  ==================================================  ===============
SERVO_PRE_BAGGING  within ``servo.switch_tol`` of ``x†``, or           SERVO_GOAL
                   ``servo.stall_steps`` without progress
SERVO_GOAL         the success test holds (as AT_GOAL), within         DONE
                   ``goal.tol`` of ``x*``, or stalled
=================  ==================================================  ===============

Both tables are :data:`TRANSITIONS`, checked row by row in the tests.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from soibag.geometry import encircle_placement, signed_clearance
from soibag.loop.judge import Outcome
from soibag.loop.stall import StallDetector
from soibag.loop.state import LoopState
from soibag.loop.targets import mean_distance, paced_targets, plan_view_goal

__all__ = [
    "TRANSITIONS",
    "AtGoal",
    "Done",
    "Failed",
    "FollowPath",
    "HoldGate",
    "Phase",
    "PhaseStep",
    "Place",
    "ServoGoal",
    "ServoPreBagging",
]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)


class Phase(enum.Enum):
    """The supervisor's phases; the value is the name written to a run's record."""

    FOLLOW_PATH = "follow_path"
    HOLD_GATE = "hold_gate"
    PLACE = "place"
    AT_GOAL = "at_goal"
    SERVO_PRE_BAGGING = "servo_pre_bagging"
    SERVO_GOAL = "servo_goal"
    DONE = "done"
    FAILED = "failed"

    @property
    def terminal(self) -> bool:
        """Whether the run ends in this phase."""
        return self in (Phase.DONE, Phase.FAILED)


#: Every transition: (from, condition, to), as in the module's tables.
TRANSITIONS: tuple[tuple[Phase, str, Phase], ...] = (
    (Phase.FOLLOW_PATH, "gate shut at its cap", Phase.HOLD_GATE),
    (Phase.FOLLOW_PATH, "gate shut at its cap, placed before", Phase.PLACE),
    (Phase.FOLLOW_PATH, "last waypoint reached", Phase.AT_GOAL),
    (Phase.HOLD_GATE, "gate opened", Phase.FOLLOW_PATH),
    (Phase.HOLD_GATE, "held without progress", Phase.PLACE),
    (Phase.PLACE, "gate opened", Phase.FOLLOW_PATH),
    (Phase.PLACE, "placed without progress", Phase.FAILED),
    (Phase.AT_GOAL, "gate shut", Phase.HOLD_GATE),
    (Phase.AT_GOAL, "gate shut, placed before", Phase.PLACE),
    (Phase.AT_GOAL, "bagged with margin", Phase.DONE),
    (Phase.AT_GOAL, "within tolerance or stalled", Phase.DONE),
    (Phase.SERVO_PRE_BAGGING, "within tolerance or stalled", Phase.SERVO_GOAL),
    (Phase.SERVO_GOAL, "bagged with margin", Phase.DONE),
    (Phase.SERVO_GOAL, "within tolerance or stalled", Phase.DONE),
)


@dataclass(frozen=True)
class PhaseStep:
    """What a phase's ``update`` returns.

    Attributes
    ----------
    next : Phase
        The phase to be in next (the same one to stay).
    targets : ndarray of shape (h, n_x, 3), or None
        The controller's targets this step, m; ``None`` hands over to ``next`` at once.
    """

    next: Phase
    targets: FloatArray | None


def _gate_phase(state: LoopState) -> Phase:
    return Phase.PLACE if state.placed else Phase.HOLD_GATE


class FollowPath:
    """Follow ``G``: paced targets from the rim's place on it; skip a waypoint it cannot take."""

    phase = Phase.FOLLOW_PATH

    def enter(self, state: LoopState) -> None:
        """A fresh progress detector (also after a re-plan)."""
        p = state.config.path
        self.stall = StallDetector(p.skip_steps, p.skip_progress)
        self.index = -1

    def update(self, state: LoopState, x: FloatArray) -> PhaseStep:
        """The paced targets along ``G`` up to the gate's cap (or the goal)."""
        if state.held_by_gate:
            return PhaseStep(_gate_phase(state), None)
        if state.at_last_waypoint:
            return PhaseStep(Phase.AT_GOAL, None)
        G = state.path
        assert G is not None  # observe() sets it
        err = state.error
        if state.index > self.index:
            self.index = state.index
            self.stall.reset()
        if self.stall.update(err):
            state.index += 1
            state.n_skips += 1
            logger.info("no progress along the path for %d steps: skipping a waypoint",
                        self.stall.steps)  # fmt: skip
            err = float(mean_distance(x, G[state.index : state.index + 1], check=False)[0])
            self.index = state.index
            self.stall.reset()
            self.stall.update(err)
            state.error = err
        K = G.shape[0]
        cap = state.cap
        # from the waypoint before the current one: a rim lagging the current waypoint is
        # paced from where it is, not from a waypoint it has not reached
        start = min(max(state.index - 1, 0), cap)
        end = state.goal() if cap == K - 1 else G[cap]
        ahead = np.concatenate([G[start:cap], end[None]])
        step = state.config.path.step
        targets = paced_targets(ahead, x, step, state.horizon, check=False)
        if state.config.gate.plan_view and state.config.gate.enabled and state.index < state.n_pre:
            # pre-bagging: the rim's plan view decides whether it will pass around the
            # outline; it keeps its own sag (plan_view_goal) on the way to x†
            targets = plan_view_goal(targets, x, check=False)
        return PhaseStep(self.phase, targets)


class HoldGate:
    """Below the shut gate: ``x†`` lowered to the ceiling, until the rim encircles the outline."""

    phase = Phase.HOLD_GATE

    def enter(self, state: LoopState) -> None:
        """A fresh detector of progress toward the held target."""
        g = state.config.gate
        self.stall = StallDetector(g.stall_steps, g.stall_progress)

    def update(self, state: LoopState, x: FloatArray) -> PhaseStep:
        """The held target, or a hand-over (gate open, or stalled: place)."""
        if not state.held_by_gate:
            return PhaseStep(Phase.FOLLOW_PATH, None)
        if self.stall.stalled:
            logger.info("rim stalled under the gate: placing it for clearance")
            state.placed = True
            return PhaseStep(Phase.PLACE, None)
        state.index = state.cap
        goal = state.low_goal
        assert goal is not None  # held_by_gate
        if state.config.gate.plan_view:
            goal = plan_view_goal(goal, x, check=False)
        state.error = float(mean_distance(x, goal[None], check=False)[0])
        self.stall.update(state.error)
        return PhaseStep(self.phase, state.hold(goal))


class Place:
    """Below the shut gate, re-targeted to where the rim's own shape clears the outline most."""

    phase = Phase.PLACE

    def enter(self, state: LoopState) -> None:
        """A fresh detector; the give-up count starts now."""
        g = state.config.gate
        self.stall = StallDetector(g.give_up_steps, g.stall_progress)
        state.placed = True

    def update(self, state: LoopState, x: FloatArray) -> PhaseStep:
        """The placed target; FAILED once placing has stopped helping."""
        if not state.held_by_gate:
            return PhaseStep(Phase.FOLLOW_PATH, None)
        g = state.config.gate
        state.index = state.cap
        low = state.low_goal
        assert low is not None  # held_by_gate
        xd_c = low[:, :2].mean(axis=0) - state.offset[:2]
        # the centre comes from the shape the rim holds — where it clears the outline
        # most, or, when no shift of it encircles the outline, comes nearest to — and the
        # shape asked for stays x†'s, so the rim widens toward it from there
        shift, _, _ = encircle_placement(
            x[:, :2], state.bottom[:, :2], max_shift=g.placement_shift, max_angle=0.0,
            initial_step=g.placement_step,
        )  # fmt: skip
        goal = low.copy()
        goal[:, :2] += x[:, :2].mean(axis=0) + shift - low[:, :2].mean(axis=0)
        # the rest of G rises from where the rim was placed, not from x†
        state.offset = np.r_[goal[:, :2].mean(axis=0) - xd_c, 0.0]
        if g.plan_view:
            goal = plan_view_goal(goal, x, check=False)
        state.error = float(mean_distance(x, goal[None], check=False)[0])
        if self.stall.update(state.error):
            state.outcome = Outcome.NEVER_ENCIRCLED
            return PhaseStep(Phase.FAILED, state.hold(goal))
        return PhaseStep(self.phase, state.hold(goal))


class AtGoal:
    """At ``G``'s last waypoint: judge, raise the goal against sag, re-centre it, stop."""

    phase = Phase.AT_GOAL

    def enter(self, state: LoopState) -> None:
        """A fresh detector of progress to the goal."""
        g = state.config.goal
        self.stall = StallDetector(g.stall_steps, g.stall_progress)

    def update(self, state: LoopState, x: FloatArray) -> PhaseStep:
        """The paced targets to the goal, or DONE."""
        if state.held_by_gate:
            return PhaseStep(_gate_phase(state), None)
        g = state.config.goal
        state.judge_later(x)  # computed only if a decision below needs it
        stalled = self.stall.update(state.goal_error)
        # a goal just raised or re-centred is pursued: the run does not end on this step
        moved = self._lift(state, stalled) or self._centre(state, x, stalled)
        if moved:
            self.stall.reset()
            state.goal_error = float(mean_distance(x, state.goal()[None], check=False)[0])
        G = state.path
        assert G is not None
        start = min(max(state.index - 1, 0), state.cap)
        ahead = np.concatenate([G[start : G.shape[0] - 1], state.goal()[None]])
        targets = paced_targets(ahead, x, state.config.path.step, state.horizon, check=False)
        if not moved and (state.bagged_with_margin() or state.goal_error < g.tol or stalled):
            bagged = state.bagged_with_margin()
            state.outcome = Outcome.BAGGED if bagged else Outcome.STALLED_AT_GOAL
            return PhaseStep(Phase.DONE, targets)
        return PhaseStep(self.phase, targets)

    def _lift(self, state: LoopState, stalled: bool) -> bool:
        # the rim around the outline (by any clearance: the verdict's margin is for what
        # the estimate may be off by) sags below γ/2, on the best estimate (a lift is safe
        # to try while an unseen arc keeps the verdict from being sure): raise the goal
        g = state.config.goal
        if not (stalled or state.goal_error < g.tol):
            return False  # (tested first: the verdicts are computed only when read)
        if state.lift + g.lift_step > g.max_extra_lift + 1e-12:
            return False
        v, sure = state.estimate_verdict, state.verdict
        low = min(v.clearance, sure.clearance) if v is not None and sure is not None else 0.0
        if (
            v is not None
            and v.enclose_clearance > 0.0
            and v.penetration <= state.config.judge.penetration_tol
            and low < state.clearance_goal
        ):
            state.lift += g.lift_step
            logger.info("rim sags below gamma/2 at the goal: raising it to +%.3f m", state.lift)
            return True
        return False

    def _centre(self, state: LoopState, x: FloatArray, stalled: bool) -> bool:
        # every vertex inside but one by less than the margin: re-centre the goal on the
        # rim's own shape, moved to where it clears the outline most
        g = state.config.goal
        if state.n_centred >= g.max_recentres or not (stalled or state.goal_error < g.tol):
            return False  # (tested first: the verdicts are computed only when read)
        v = state.estimate_verdict
        if v is None or v.enclosed or v.penetration > state.config.judge.penetration_tol:
            return False
        outline = state.bottom[:, :2]
        now = signed_clearance(outline, x[:, :2], check=False)
        if now < 0.0:
            return False  # a vertex outside: moving sideways would drag the rim across it
        shift, angle, best = encircle_placement(
            x[:, :2], outline, max_shift=g.recentre_shift, max_angle=g.recentre_angle
        )
        if best < now + g.recentre_gain:
            return False  # nothing to gain: the run ends at this goal
        c = x[:, :2].mean(axis=0)
        cs, sn = math.cos(angle), math.sin(angle)
        goal = x.copy()
        goal[:, :2] = (x[:, :2] - c) @ np.array([[cs, sn], [-sn, cs]]) + c + shift
        state.centred = (goal, state.lift)
        state.n_centred += 1
        logger.info("the outline is %.1f mm inside the rim at the goal: re-centring it for "
                    "%.1f mm", now * 1e3, best * 1e3)  # fmt: skip
        return True


class Done:
    """The run has ended at the goal: hold the rim where it is."""

    phase = Phase.DONE

    def enter(self, state: LoopState) -> None:
        """Nothing to set up."""

    def update(self, state: LoopState, x: FloatArray) -> PhaseStep:
        """The rim itself as the target (no motion asked)."""
        return PhaseStep(self.phase, state.hold(x))


class Failed(Done):
    """The supervisor has given up: hold the rim where it is."""

    phase = Phase.FAILED


class ServoPreBagging:
    """The servo baselines' first goal: a static ``x†``."""

    phase = Phase.SERVO_PRE_BAGGING

    def enter(self, state: LoopState) -> None:
        """A fresh progress detector."""
        s = state.config.servo
        self.stall = StallDetector(s.stall_steps, s.stall_progress)

    def update(self, state: LoopState, x: FloatArray) -> PhaseStep:
        """``x†``, or a hand-over to ``x*`` once within tolerance or stalled."""
        goals = state.path
        assert goals is not None  # ServoSupervisor sets it
        state.error = float(mean_distance(x, goals[:1], check=False)[0])
        stalled = self.stall.update(state.error)
        if state.error < state.config.servo.switch_tol or stalled:
            return PhaseStep(Phase.SERVO_GOAL, None)
        return PhaseStep(self.phase, state.hold(goals[0]))


class ServoGoal:
    """The servo baselines' second goal: a static ``x*``, until bagged, reached or stalled."""

    phase = Phase.SERVO_GOAL

    def enter(self, state: LoopState) -> None:
        """A fresh progress detector."""
        s = state.config.servo
        self.stall = StallDetector(s.stall_steps, s.stall_progress)

    def update(self, state: LoopState, x: FloatArray) -> PhaseStep:
        """``x*``, or DONE."""
        goal = state.goal()
        state.error = state.goal_error = float(mean_distance(x, goal[None], check=False)[0])
        state.judge(x)
        stalled = self.stall.update(state.error)
        targets = state.hold(goal)
        if state.bagged_with_margin() or state.error < state.config.goal.tol or stalled:
            state.outcome = (
                Outcome.BAGGED if state.bagged_with_margin() else Outcome.STALLED_AT_GOAL
            )
            return PhaseStep(Phase.DONE, targets)
        return PhaseStep(self.phase, targets)
