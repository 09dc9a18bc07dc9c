"""Exception hierarchy of soibag.

Every exception the library raises on purpose derives from :class:`SoibagError`, so a
robot stack can catch the library's failures in one place.  Where an error is also a
malformed or impossible *input*, it derives from :class:`ValueError` as well, so code
that already catches ``ValueError`` keeps working.
"""

from __future__ import annotations

__all__ = [
    "CameraError",
    "ControlFault",
    "InfeasibleError",
    "PerimeterWarning",
    "PlanningFailed",
    "RecordingEnded",
    "RobotAlarm",
    "RobotBadCommand",
    "RobotBadParameter",
    "RobotCommandError",
    "RobotConnectionError",
    "RobotEmergencyStop",
    "RobotError",
    "RobotFault",
    "RobotFeedbackStale",
    "RobotNotTCPMode",
    "RobotPoweredOff",
    "RobotProtocolError",
    "RobotTimeout",
    "SafetyViolation",
    "SoibagError",
    "SoibagWarning",
    "UnitsWarning",
    "WorkspaceWarning",
]


class SoibagError(Exception):
    """Base class of every exception raised by soibag on purpose."""


class ControlFault(SoibagError, RuntimeError):
    """The closed loop cannot compute a safe command; the arms must be stopped.

    Raised by :meth:`soibag.loop.BaggingController.step` on bad data (a lost track, NaN,
    a wrong shape) or a failed plan, instead of returning a command.

    Parameters
    ----------
    reason : str
        What went wrong, for the report.
    kind : {"fault", "lost_track", "poor_view", "plan_failed", "camera_pose"}, optional
        The run's outcome this fault makes (:class:`soibag.loop.Outcome`'s value);
        ``"camera_pose"``: the camera's reported pose was measured off by more than the
        loop corrects (:mod:`soibag.loop.calibration`).
    """

    KINDS = ("fault", "lost_track", "poor_view", "plan_failed", "camera_pose")

    def __init__(self, reason: str, *, kind: str = "fault") -> None:
        super().__init__(reason)
        if kind not in self.KINDS:
            raise ValueError(f"kind must be one of {', '.join(self.KINDS)}, got {kind!r}")
        self.reason = reason
        self.kind = kind


class InfeasibleError(SoibagError, ValueError):
    """No solution satisfies the constraints of the request.

    Parameters
    ----------
    message : str
        Human-readable explanation.
    constraint : str, optional
        Name of the violated constraint (for example ``"C1"``).
    violation : float, optional
        By how much the best candidate found violates it (in the constraint's own units).
    """

    def __init__(
        self, message: str, *, constraint: str | None = None, violation: float | None = None
    ) -> None:
        super().__init__(message)
        self.constraint = constraint
        self.violation = violation


class PlanningFailed(SoibagError, RuntimeError):
    """A planning request cannot be solved (for example, its start is in collision)."""


class SafetyViolation(SoibagError, ValueError):
    """A command or configuration breaks a safety limit and was refused."""


class RobotError(SoibagError, RuntimeError):
    """Base class of the failures of a real or simulated robot."""


class RobotConnectionError(RobotError):
    """The connection to the robot could not be made or was lost."""


class RobotTimeout(RobotError):
    """The robot did not answer within the timeout."""


class RobotCommandError(RobotError):
    """The robot answered a command with an error code.

    Parameters
    ----------
    message : str
        Human-readable explanation.
    error_id : int, optional
        The controller's error identifier (``ErrorID`` of the reply).
    command : str, optional
        The command that was refused.
    """

    def __init__(
        self, message: str, *, error_id: int | None = None, command: str | None = None
    ) -> None:
        super().__init__(message)
        self.error_id = error_id
        self.command = command


class RobotProtocolError(RobotError):
    """The robot's reply could not be parsed, or echoed another command."""


class RobotAlarm(RobotCommandError):
    """The controller refused the command because it is in alarm (Dobot ErrorID −2)."""


class RobotEmergencyStop(RobotCommandError):
    """The controller refused the command because of an emergency stop (ErrorID −3)."""


class RobotPoweredOff(RobotCommandError):
    """The controller refused the command because the arm is powered off (ErrorID −4)."""


class RobotBadCommand(RobotCommandError):
    """The controller does not know the command (ErrorID −10000)."""


class RobotBadParameter(RobotCommandError):
    """Wrong parameter count, type or range (ErrorID −20000, −3000X, −4000X)."""


class RobotNotTCPMode(RobotCommandError):
    """The controller is not in TCP/IP control mode (it answers ``Control Mode Is Not Tcp``)."""


class RobotFeedbackStale(RobotError):
    """The real-time feedback stream has been silent for longer than allowed."""


class RobotFault(RobotError):
    """An arm reported a fault (error, collision, e-stop) or stopped answering.

    A dual-arm driver raises it once both arms have been stopped; the original error is
    its ``__cause__``.

    Parameters
    ----------
    message : str
        Human-readable explanation.
    arm : str, optional
        Which arm faulted first (``"left"`` or ``"right"``).
    """

    def __init__(self, message: str, *, arm: str | None = None) -> None:
        super().__init__(message)
        self.arm = arm


class CameraError(SoibagError, RuntimeError):
    """A camera failed: no frame within the timeout, or a frame set without depth or colour."""


class RecordingEnded(CameraError):
    """A camera playing back a recording has delivered its last frame."""


class SoibagWarning(UserWarning):
    """Base class of the warnings soibag issues for a user to see (``warnings.warn``)."""


class PerimeterWarning(SoibagWarning):
    """The bag's perimeter the task gives disagrees with the one the loop measured.

    The loop carries on with the measurement (:mod:`soibag.loop.perimeter`); the run's
    report says so too.
    """


class UnitsWarning(SoibagWarning):
    """A length far outside what a bag, its rim or its workspace spans: likely wrong units.

    soibag works in metres; a perimeter of ``680`` or a cloud spanning hundreds of units
    is almost always millimetres passed where metres were meant.  The computation goes on
    with the value as given (it may even "succeed"), so the warning names the argument,
    its value and the likely cause.  Issued with ``warnings.warn``, pointing at the call
    in the user's code; ``warnings.simplefilter("error", UnitsWarning)`` makes it an
    error.
    """


class WorkspaceWarning(SoibagWarning):
    """A grasp starts outside the workspace box of the safety limits.

    :func:`~soibag.hardware.safety.saturate` lets an arm outside the box move only back
    towards it, so the Jacobian probe and most commands are cut: the run is likely to
    fail.  Issued at set-up (:func:`soibag.loop.run_bagging`,
    :meth:`soibag.loop.BaggingController.check_workspace`) naming the grasp, the axis
    and the bound (:meth:`soibag.hardware.SafetyLimits.outside_workspace`).
    """
