"""The supervisors: which phase runs, and the hand-overs between phases.

:class:`PathSupervisor` is ours (paper Sec. IV-D); :class:`ServoSupervisor` is the servo
baselines' (a static ``x†``, then a static ``x*``).  The transitions are listed in
:mod:`soibag.loop.phases`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from soibag.frames import align_ring
from soibag.loop.phases import (
    AtGoal,
    Done,
    Failed,
    FollowPath,
    HoldGate,
    Phase,
    Place,
    ServoGoal,
    ServoPreBagging,
)
from soibag.loop.state import LoopState
from soibag.loop.targets import mean_distance, realigned
from soibag.planning import SOIPlan

__all__ = ["PathSupervisor", "ServoSupervisor", "Supervisor"]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)

Behaviour = FollowPath | HoldGate | Place | AtGoal | Done | ServoPreBagging | ServoGoal


class Supervisor:
    """Runs the phases: the current one's update, hand-overs on the same rim.

    Parameters
    ----------
    behaviours : dict of Phase to phase object
        One object per phase this supervisor has (``enter``, ``update``).

    Attributes
    ----------
    phase : Phase
        The phase now.
    acting : Phase
        The phase whose targets the last step used.
    """

    needs_plan = True
    first = Phase.FOLLOW_PATH

    def __init__(self, behaviours: dict[Phase, Behaviour]) -> None:
        self.behaviours = behaviours
        self.phase = self.first
        self.acting = self.first  # the phase whose targets the last step used

    def enter(self, state: LoopState, phase: Phase) -> None:
        """Enter ``phase`` (its ``enter`` sets up its detectors)."""
        if phase not in self.behaviours:
            raise ValueError(f"this supervisor has no phase {phase.value!r}")
        self.phase = phase
        self.behaviours[phase].enter(state)

    def run(self, state: LoopState, x: FloatArray) -> FloatArray:
        """The current phase's targets on ``x``, after any hand-overs."""
        for _ in range(2 * len(self.behaviours)):
            acting = self.phase
            step = self.behaviours[acting].update(state, x)
            if step.next is not acting:
                logger.debug("phase %s -> %s", acting.value, step.next.value)
                self.enter(state, step.next)
            if step.targets is not None:
                self.acting = acting
                return step.targets
        raise RuntimeError(f"the phases handed over in a cycle (last: {self.phase.value})")


class PathSupervisor(Supervisor):
    """Our supervisor: follow ``G`` through the gate, the placement and the goal.

    Parameters
    ----------
    replan : callable
        ``replan(x) -> SOIPlan``: a new plan from the tracked rim (raising
        :class:`~soibag.errors.ControlFault` when it fails).
    """

    def __init__(self, replan: Callable[[FloatArray], SOIPlan]) -> None:
        super().__init__({p.phase: p for p in (FollowPath(), HoldGate(), Place(), AtGoal(),
                                               Done(), Failed())})  # fmt: skip
        self.replan = replan

    def start(self, state: LoopState, x0: FloatArray) -> None:
        """Begin on ``state.plan`` (already set)."""
        self.enter(state, Phase.FOLLOW_PATH)

    def update(self, state: LoopState, x: FloatArray) -> FloatArray:
        """This step's targets, shape (h, n_x, 3), m; re-plans when the rim strayed."""
        if not self.phase.terminal and state.observe(x, self.replan):
            self.enter(state, Phase.FOLLOW_PATH)  # a new plan: fresh state
        return self.run(state, x)


class ServoSupervisor(Supervisor):
    """The servo baselines' supervisor: a static ``x†``, then a static ``x*`` (no plan)."""

    needs_plan = False
    first = Phase.SERVO_PRE_BAGGING

    def __init__(self) -> None:
        super().__init__({p.phase: p for p in (ServoPreBagging(), ServoGoal(), Done())})

    def start(self, state: LoopState, x0: FloatArray) -> None:
        """Align ``x†`` and ``x*`` with the first tracked rim and begin on ``x†``."""
        self._goals = np.stack(
            [align_ring(state.soi.x_dagger, x0), align_ring(state.soi.x_star, x0)]
        )
        self.enter(state, Phase.SERVO_PRE_BAGGING)

    def update(self, state: LoopState, x: FloatArray) -> FloatArray:
        """This step's targets, shape (h, n_x, 3), m."""
        goals = self._goals
        if state.config.path.realign_targets:
            goals = realigned(goals, x, 0 if self.phase is Phase.SERVO_PRE_BAGGING else 1)
        state.x, state.path = x, goals
        state.goal_error = float(mean_distance(x, goals[1:], check=False)[0])
        return self.run(state, x)
