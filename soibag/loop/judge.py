"""The success test and what a run came to: :func:`judge_bagging`, :class:`Outcome`.

The test is the same for every controller and is judged from what the camera sees (the
tracked rim), never from a simulator's ground truth.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from soibag._format import summary_repr
from soibag._validate import check_positive
from soibag.geometry import points_in_polygon, signed_clearance
from soibag.loop.fields import config_field, validate_fields
from soibag.objects import BaggableObject

__all__ = [
    "BaggingVerdict",
    "JudgeConfig",
    "Outcome",
    "judge_bagging",
    "rim_penetration",
    "rim_stretch",
]


@dataclass(frozen=True, repr=False)
class JudgeConfig:
    """The success test's tolerances (:func:`~soibag.loop.judge.judge_bagging`).

    Parameters
    ----------
    penetration_tol : float, optional
        A tracked keypoint deeper than this inside the object counts as the rim having
        entered it (tracking noise is a few mm), m.
    max_stretch : float, optional
        Largest stretch ``L/ω − 1`` of the tracked polygon allowed over the run, ratio.
    enclose_margin : float, optional
        At the end every vertex of the outline must be this far inside the tracked rim
        (a tracked ring has been seen ~5 mm outside the true rim around a box), m.
    """

    penetration_tol: float = config_field(0.005, "m", "positive")
    max_stretch: float = config_field(0.10, "ratio", "positive")
    enclose_margin: float = config_field(0.003, "m", "nonneg")

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        validate_fields(self, "judge")


class Outcome(enum.Enum):
    """What a closed-loop run came to (:attr:`~soibag.loop.record.BaggingReport.outcome`).

    The value is the name written to a run's record.
    """

    #: The rim ended around the object and the success test holds.
    BAGGED = "bagged"
    #: Our supervisor gave up below the gate: placed, the rim never came to encircle the
    #: object's bottom outline.
    NEVER_ENCIRCLED = "never_encircled"
    #: The rim reached the goal (within its tolerance, or stopped improving there) and
    #: the success test fails.
    STALLED_AT_GOAL = "stalled_at_goal"
    #: The commands stayed zero (every guard, or the controller, held the arms still).
    IDLE = "idle"
    #: The tracker lost the rim during the run.
    LOST_TRACK = "lost_track"
    #: The first frame showed too little of the rim to start (the tracker's reason names
    #: the view: how much of the rim it shows, what hides the rest).
    POOR_VIEW = "poor_view"
    #: The camera's reported pose was measured off (at the rim the grippers hold) by more
    #: than the loop corrects: the run stopped after the Jacobian probe, the message
    #: names the measured offset (:mod:`soibag.loop.calibration`).
    CAMERA_POSE = "camera_pose"
    #: No bagging SOI, or the planner found no path (at the start or on a re-plan).
    PLAN_FAILED = "plan_failed"
    #: Any other fault: the arm or camera raised, bad data, the rim strayed after the
    #: last re-plan.
    FAULT = "fault"
    #: The step budget ran out first.
    OUT_OF_STEPS = "out_of_steps"
    #: The record ends without its end (the process was stopped).
    INTERRUPTED = "interrupted"


def rim_penetration(rim: ArrayLike, obj: BaggableObject) -> float:
    """How deep the rim's deepest keypoint lies inside the object, m (0 when outside).

    Parameters
    ----------
    rim : array_like, shape (n_x, 3)
        Rim keypoints, m.
    obj : BaggableObject
        The object (its signed distance, positive outside).

    Returns
    -------
    float
        ``max(0, −min_i d(x_i))``.
    """
    d = obj.signed_distance(rim)
    return float(max(0.0, -float(np.min(d)))) if d.size else 0.0


def rim_stretch(rim: ArrayLike, perimeter: float) -> float:
    """Stretch ``L/ω − 1`` of the rim polygon, where ``L`` is its closed length.

    Parameters
    ----------
    rim : array_like, shape (n_x, 3)
        Rim keypoints in ring order, m.
    perimeter : float
        The rim's rest length ``ω``, m.

    Returns
    -------
    float
        Positive when the polygon is longer than the rim's rest length.  A polygon of
        ``n_x`` chords of a circle is ``n_x·sin(π/n_x)/π`` of its length (−0.6 % for 32)
        and a partly hidden rim reads short, so only a positive value says anything.
    """
    x = np.asarray(rim, dtype=np.float64)
    length = float(np.sum(np.linalg.norm(np.roll(x, -1, axis=0) - x, axis=1)))
    return length / check_positive(perimeter, "perimeter") - 1.0


@dataclass(frozen=True, repr=False)
class BaggingVerdict:
    """The success test of one run, from the tracked rim.

    Attributes
    ----------
    success : bool
        All four criteria hold.
    enclosed : bool
        Every vertex of the object's bottom outline lies inside the rim polygon seen in
        the horizontal plane, by at least the margin.
    clearance : float
        Height of the rim's lowest keypoint above the object's bottom, m; must be at
        least ``γ/2``.
    penetration : float
        Deepest any tracked keypoint was inside the object over the run, m; must be at
        most the tolerance.
    stretch : float
        Largest rim stretch over the run (:func:`rim_stretch`); must be at most the limit.
    reason : str
        ``"bagged"``, or every criterion that failed, with its value, joined by ``"; "``.
    enclose_clearance : float
        How far the outline's vertices lie inside the rim's horizontal projection at the
        least (:func:`~soibag.geometry.signed_clearance`; negative: a vertex is outside),
        m.
    """

    success: bool
    enclosed: bool
    clearance: float
    penetration: float
    stretch: float
    reason: str
    enclose_clearance: float = 0.0

    __repr__ = summary_repr


def judge_bagging(
    rim: ArrayLike,
    bottom_vertices: ArrayLike,
    *,
    gamma: float,
    penetration: float = 0.0,
    stretch: float = 0.0,
    penetration_tol: float = 0.005,
    max_stretch: float = 0.10,
    enclose_margin: float = 0.0,
) -> BaggingVerdict:
    """Whether the bag ends around the object (the success test).

    Parameters
    ----------
    rim : array_like, shape (n_x, 3)
        The final tracked rim, m (world frame, ``z`` up).
    bottom_vertices : array_like, shape (n_v, 3)
        The object's bottom outline ``V``, m (``BaggableObject.bottom_vertices``).
    gamma : float
        The task's lift ``γ``, m: the rim's lowest point must be ``γ/2`` above the
        bottom.
    penetration : float, optional
        The deepest a tracked keypoint was inside the object during the run, m
        (:func:`rim_penetration` at each step).
    stretch : float, optional
        The largest rim stretch during the run (:func:`rim_stretch` at each step).
    penetration_tol : float, optional
        Allowed penetration, m (tracking noise).
    max_stretch : float, optional
        Allowed stretch of the tracked polygon (10 %).  A gross check of tearing only: the
        tracked polygon's length is known to several per cent.
    enclose_margin : float, optional
        Every vertex must lie at least this far inside the rim polygon, m (0: inside at
        all).  A rim judged from a tracker should ask for the tracker's error: a tracked
        ring a few mm outside the true rim encloses a vertex the true rim does not.

    Returns
    -------
    BaggingVerdict

    Raises
    ------
    ValueError
        Wrong shapes, fewer than 3 keypoints, non-finite values, a non-positive ``gamma``
        or a negative margin.
    """
    x = np.asarray(rim, dtype=np.float64)
    v = np.asarray(bottom_vertices, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 3:
        raise ValueError(f"rim must have shape (n_x, 3) with n_x >= 3, got {x.shape}")
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 1:
        raise ValueError(f"bottom_vertices must have shape (n_v, 3), got {v.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(v))):
        raise ValueError("rim and bottom_vertices must be finite")
    g = check_positive(gamma, "gamma")
    margin = check_positive(enclose_margin, "enclose_margin", allow_zero=True)
    inside = bool(np.all(points_in_polygon(v[:, :2], x[:, :2], check=False)))
    s = signed_clearance(v[:, :2], x[:, :2], check=False)
    enclosed = inside and s >= margin
    if not inside:
        enclose_msg = (
            f"a vertex of the object's bottom outline is {-s * 1e3:.1f} mm outside the rim"
        )
    else:
        # enough digits that "by only" never reads as the margin itself
        digits = 1 if round(s * 1e3, 1) < round(margin * 1e3, 1) else 2
        enclose_msg = (
            f"the rim encloses the object's bottom outline by only {s * 1e3:.{digits}f} mm "
            f"(needs {margin * 1e3:.1f} mm)"
        )
    clearance = float(np.min(x[:, 2]) - np.min(v[:, 2]))
    checks = (
        (enclosed, enclose_msg),
        (
            clearance >= 0.5 * g,
            f"the rim's lowest point is {clearance * 100:.1f} cm above the "
            f"bottom (needs {50 * g:.1f} cm)",
        ),
        (
            penetration <= penetration_tol,
            f"the rim entered the object ({penetration * 1e3:.1f} mm)",
        ),
        (stretch <= max_stretch, f"the rim stretched by {stretch * 100:.1f} %"),
    )
    failed = [msg for ok, msg in checks if not ok]
    return BaggingVerdict(
        success=not failed,
        enclosed=enclosed,
        clearance=clearance,
        penetration=float(penetration),
        stretch=float(stretch),
        reason="; ".join(failed) if failed else "bagged",
        enclose_clearance=s,
    )
