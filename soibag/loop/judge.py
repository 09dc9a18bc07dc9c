"""The success test and what a run came to: :func:`judge_bagging`, :class:`Outcome`.

The test is the same for every controller and is judged from what the camera sees (the
tracked rim), never from a simulator's ground truth.

What the camera did not see is not evidence.  A tracker places the keypoints it has no
data for (those the object, a gripper or the image's edge hides) by its prior, and a prior
can be wrong: a rim caught under a wide object is hidden from a top-down camera, and the
tracker completes the hidden arc around the object, where a bag's rim would be.  Given
which keypoints were seen (``observed``) and the rim's length ``ω``, the test therefore
judges the hidden arcs by where they *could* be (:func:`hidden_arcs`): an inextensible arc
of length at most ``L`` between two seen keypoints ``A`` and ``B`` lies inside the
ellipsoid ``{p : |p − A| + |p − B| ≤ L}``, and ``L`` is bounded by what is left of ``ω``
once the seen arcs are measured.  The rim encloses the outline only if every such
ellipsoid's horizontal projection stays clear of it, and its lowest point is bounded by
the ellipsoids' lowest points.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag._validate import check_array, check_positive
from soibag.geometry import points_in_polygon, signed_clearance
from soibag.loop.fields import config_field, validate_fields
from soibag.objects import BaggableObject

FloatArray = NDArray[np.float64]

__all__ = [
    "BaggingVerdict",
    "HiddenArc",
    "JudgeConfig",
    "Outcome",
    "UnseenEvidence",
    "clearance_bound",
    "hidden_arcs",
    "judge_bagging",
    "rim_penetration",
    "rim_stretch",
    "unseen_evidence",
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
    length_tol : float, optional
        How much longer than ``ω`` the true rim may be, ratio: the bound on the length of
        the arcs the camera did not see (:func:`hidden_arcs`) is ``ω·(1 + length_tol)``
        minus the seen arcs' measured length.
    """

    penetration_tol: float = config_field(0.005, "m", "positive")
    max_stretch: float = config_field(0.10, "ratio", "positive")
    enclose_margin: float = config_field(0.003, "m", "nonneg")
    length_tol: float = config_field(0.03, "ratio", "nonneg")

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
class HiddenArc:
    """An arc of the rim the camera did not see, and the most it can be (:func:`hidden_arcs`).

    Attributes
    ----------
    first : int
        Index of the seen keypoint before the arc (``A``).
    last : int
        Index of the seen keypoint after it (``B``); the arc's hidden keypoints are
        ``first + 1, ..., last − 1`` (mod ``n_x``).
    a : ndarray, shape (3,)
        ``A``, m.
    b : ndarray, shape (3,)
        ``B``, m.
    length : float
        Upper bound of the true arc's length from ``A`` to ``B``, m (at least ``|AB|``).
    consistent : bool
        The seen arcs and the other hidden arcs' chords left at least ``|AB|`` of the
        rim's length for this one (else ``length`` is ``|AB|`` and the evidence
        contradicts the rim's length: the tracked keypoints are wrong somewhere).
    """

    first: int
    last: int
    a: FloatArray
    b: FloatArray
    length: float
    consistent: bool

    __repr__ = summary_repr

    def lowest(self) -> float:
        """The lowest height the arc can reach, m: the bottom of its ellipsoid.

        The ellipsoid ``|p − A| + |p − B| ≤ L`` has semi-axis ``L/2`` along ``AB`` and
        ``√((L/2)² − (|AB|/2)²)`` across it; its extent along ``z`` is
        ``√(a² u_z² + b² (1 − u_z²))`` for the unit axis ``u``.
        """
        d = self.b - self.a
        c = 0.5 * float(np.linalg.norm(d))
        ha = 0.5 * self.length
        hb = math.sqrt(max(ha * ha - c * c, 0.0))
        uz = float(d[2]) / (2.0 * c) if c > 0.0 else 0.0
        half = math.sqrt(ha * ha * uz * uz + hb * hb * (1.0 - uz * uz))
        return 0.5 * float(self.a[2] + self.b[2]) - half

    def sample(self, spacing: float) -> FloatArray:
        """Points of a grid that fills the arc's ellipsoid, including its extreme points.

        Parameters
        ----------
        spacing : float
            Grid step, m.

        Returns
        -------
        ndarray, shape (N, 3)
            Points ``p`` with ``|p − A| + |p − B| ≤ L`` (up to rounding), m.
        """
        d = self.b - self.a
        dist = float(np.linalg.norm(d))
        ha = 0.5 * max(self.length, dist)
        hb = math.sqrt(max(ha * ha - 0.25 * dist * dist, 0.0))
        u = d / dist if dist > 0.0 else np.array([1.0, 0.0, 0.0])
        e1 = np.cross(u, [0.0, 0.0, 1.0])
        if float(np.linalg.norm(e1)) < 1e-9:
            e1 = np.cross(u, [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(u, e1)
        na = max(math.ceil(2.0 * ha / spacing), 1) + 1
        nb = max(math.ceil(2.0 * hb / spacing), 1) + 1
        sa = np.linspace(-ha, ha, na)
        sb = np.linspace(-hb, hb, nb)
        S, T1, T2 = np.meshgrid(sa, sb, sb, indexing="ij")
        r2 = (S / ha) ** 2 if ha > 0.0 else np.zeros_like(S)
        if hb > 0.0:
            r2 = r2 + (T1 * T1 + T2 * T2) / (hb * hb)
        keep = r2 <= 1.0 + 1e-9
        mid = 0.5 * (self.a + self.b)
        pts: FloatArray = (
            mid + S[keep][:, None] * u + T1[keep][:, None] * e1 + T2[keep][:, None] * e2
        )
        return pts

    def grid_step(self, spacing: float, max_points: int) -> float:
        """``spacing``, or coarser so that :meth:`sample` gives about ``max_points``, m."""
        ha = 0.5 * self.length
        hb2 = max(ha * ha - 0.25 * float(np.sum((self.b - self.a) ** 2)), 0.0)
        volume = 4.0 / 3.0 * math.pi * ha * hb2
        return max(spacing, (volume / max_points) ** (1.0 / 3.0))

    def clearance(self, points: ArrayLike) -> float:
        """A lower bound of the horizontal distance from ``points`` to the arc, m.

        ``(|v − A| + |v − B| − L)/2`` in the horizontal plane (negative: the arc may
        pass over or under ``v``): a point ``p`` of the arc has
        ``|p − A| + |p − B| ≤ L``, so ``|v − p| ≥ (|v − A| + |v − B| − L)/2``.

        Parameters
        ----------
        points : array_like, shape (N, 2) or (N, 3)
            Points (only ``x``, ``y`` are used), m.

        Returns
        -------
        float
            The least bound over the points (inf for none).
        """
        v = np.asarray(points, dtype=np.float64)[:, :2]
        if v.shape[0] == 0:
            return math.inf
        s = np.linalg.norm(v - self.a[:2], axis=1) + np.linalg.norm(v - self.b[:2], axis=1)
        return 0.5 * float(np.min(s) - self.length)


def hidden_arcs(
    rim: ArrayLike, observed: ArrayLike, perimeter: float, *, length_tol: float = 0.03
) -> tuple[HiddenArc, ...]:
    """The arcs of a tracked rim the camera did not see, each with its length bound.

    Parameters
    ----------
    rim : array_like, shape (n_x, 3)
        Tracked keypoints in ring order, m.
    observed : array_like of bool, shape (n_x,)
        Which keypoints had data this frame (the tracker's ``~hidden``); at least two.
    perimeter : float
        The rim's rest length ``ω``, m.
    length_tol : float, optional
        The true rim is at most ``ω·(1 + length_tol)`` long, ratio.

    Returns
    -------
    tuple of HiddenArc
        One per maximal run of unseen keypoints, in ring order (empty when all are seen).
        The length bound of arc ``i`` is ``ω(1 + tol) − S − Σ_{j≠i} |A_j B_j|``, where
        ``S`` is the length of the polyline through consecutive seen keypoints (the arcs
        the camera measured; their chords are shorter than the arcs, so the bound holds
        for a rim no longer than ``ω(1 + tol)``).

    Raises
    ------
    ValueError
        Wrong shapes, fewer than two seen keypoints, a non-positive perimeter or a
        negative tolerance.
    """
    x = np.asarray(rim, dtype=np.float64)
    seen = np.asarray(observed, dtype=bool)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 3:
        raise ValueError(f"rim must have shape (n_x, 3) with n_x >= 3, got {x.shape}")
    if seen.shape != (x.shape[0],):
        raise ValueError(f"observed must have shape ({x.shape[0]},), got {seen.shape}")
    if int(np.count_nonzero(seen)) < 2:
        raise ValueError("observed must mark at least two keypoints as seen")
    omega = check_positive(perimeter, "perimeter")
    tol = check_positive(length_tol, "length_tol", allow_zero=True)
    n = x.shape[0]
    if bool(np.all(seen)):
        return ()
    edges = np.linalg.norm(np.roll(x, -1, axis=0) - x, axis=1)
    both = seen & np.roll(seen, -1)
    measured = float(np.sum(edges[both]))
    idx = np.nonzero(seen)[0]
    nxt = np.roll(idx, -1)
    gaps = (nxt - idx) % n
    gaps[gaps == 0] = n  # one seen keypoint only: handled by the check above
    runs = [(int(i), int(j)) for i, j, g in zip(idx, nxt, gaps, strict=True) if g > 1]
    chords = [float(np.linalg.norm(x[j] - x[i])) for i, j in runs]
    budget = omega * (1.0 + tol) - measured
    total = sum(chords)
    out = []
    for (i, j), c in zip(runs, chords, strict=True):
        length = budget - (total - c)
        out.append(HiddenArc(i, j, x[i].copy(), x[j].copy(), max(length, c), length >= c))
    return tuple(out)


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
        m.  With unseen keypoints: inside the polygon of the seen ones, and no nearer to
        any hidden arc than its bound (:meth:`HiddenArc.clearance`).
    n_hidden : int
        Keypoints the camera did not see (judged by :func:`hidden_arcs`).
    """

    success: bool
    enclosed: bool
    clearance: float
    penetration: float
    stretch: float
    reason: str
    enclose_clearance: float = 0.0
    n_hidden: int = 0

    __repr__ = summary_repr


def clearance_bound(
    rim: ArrayLike,
    bottom_vertices: ArrayLike,
    observed: ArrayLike | None = None,
    *,
    check: bool = True,
) -> float:
    """An upper bound of :func:`judge_bagging`'s ``clearance`` from the seen keypoints.

    The verdict's lowest point is the lowest seen keypoint, or lower where an unseen arc
    could hang (:func:`unseen_evidence`; with fewer than three seen keypoints, the lowest
    of all), so its height above the object's bottom is at most the lowest seen
    keypoint's.  A caller that needs the verdict only when the rim is high enough (the
    loop at the goal) can skip computing it below this.

    Parameters
    ----------
    rim : array_like, shape (n_x, 3)
        Tracked keypoints, m.
    bottom_vertices : array_like, shape (n_v, 3)
        The object's bottom outline, m.
    observed : array_like of bool, shape (n_x,), optional
        Which keypoints had data, as :func:`judge_bagging` takes it (None: all).
    check : bool, optional
        Validate the arrays (``False``: float arrays of the right shapes).

    Returns
    -------
    float
        ``min z`` of the seen keypoints (of all, when none or every one is seen) minus
        the bottom's lowest ``z``, m: ``judge_bagging(...).clearance`` is never above it.

    Raises
    ------
    ValueError
        (``check=True``) wrong shapes or non-finite values.
    """
    if check:
        x = check_array(rim, "rim", shape=(None, 3))
        v = check_array(bottom_vertices, "bottom_vertices", shape=(None, 3))
        if x.shape[0] < 3 or v.shape[0] < 1:
            raise ValueError(
                f"rim needs at least 3 keypoints and the outline a vertex, got {x.shape[0]} "
                f"and {v.shape[0]}"
            )
        seen = None if observed is None else np.asarray(observed, dtype=bool)
        if seen is not None and seen.shape != (x.shape[0],):
            raise ValueError(f"observed must have shape ({x.shape[0]},), got {seen.shape}")
    else:
        x, v = np.asarray(rim), np.asarray(bottom_vertices)
        seen = None if observed is None else np.asarray(observed)
    z = x[:, 2] if seen is None or not seen.any() else x[seen, 2]
    return float(z.min()) - float(v[:, 2].min())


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
    observed: ArrayLike | None = None,
    perimeter: float | None = None,
    length_tol: float = 0.03,
    surface: Callable[[FloatArray], FloatArray] | None = None,
    unseen: UnseenEvidence | None = None,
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
    observed : array_like of bool, shape (n_x,), optional
        Which keypoints the camera saw (the tracker's ``~hidden``); default all.  The
        unseen ones are not taken as evidence: each run of them is judged by where its
        arc could be (:func:`hidden_arcs`) — the outline must lie inside the polygon of
        the seen keypoints and at least ``enclose_margin`` clear of every hidden arc's
        bound, and the rim's lowest point is the least of the seen keypoints' heights
        and the hidden arcs' lowest (:meth:`HiddenArc.lowest`).  Fewer than three seen
        keypoints, or seen arcs longer than the rim, prove nothing: not enclosed.
    perimeter : float, optional
        The rim's length ``ω``, m; needed when a keypoint is unseen.
    length_tol : float, optional
        The true rim is at most ``ω·(1 + length_tol)`` long (:func:`hidden_arcs`).
    surface : callable, optional
        The object's signed distance, ``surface(points (N, 3)) -> (N,)`` m, positive
        outside (``BaggableObject.signed_distance``).  With it, an unseen arc's ellipsoid
        is cut by the object (a rim cannot pass through it): the arc threatens the
        enclosure only where the ellipsoid holds free space above the outline — under
        the object, or under a bulge — and its lowest point is the ellipsoid's lowest
        outside the object.  Without it, every point of the ellipsoid counts (stricter).
    unseen : UnseenEvidence, optional
        :func:`unseen_evidence` of this rim, computed before (a record holds it); used
        instead of ``perimeter``, ``length_tol`` and ``surface`` when its count of unseen
        keypoints matches ``observed``.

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
    seen = np.ones(x.shape[0], dtype=bool)
    if observed is not None:
        seen = np.asarray(observed, dtype=bool)
        if seen.shape != (x.shape[0],):
            raise ValueError(f"observed must have shape ({x.shape[0]},), got {seen.shape}")
    n_hidden = int(x.shape[0] - np.count_nonzero(seen))
    z_bottom = float(np.min(v[:, 2]))
    ev = unseen
    if ev is None or ev.n_hidden != n_hidden:
        ev = unseen_evidence(x, seen, v, gamma=g, perimeter=perimeter, length_tol=length_tol,
                             surface=surface)  # fmt: skip
    ring = x if ev.admissible else x[seen]
    inside = bool(np.all(points_in_polygon(v[:, :2], ring[:, :2], check=False)))
    if n_hidden == 0 or not inside:
        s = signed_clearance(v[:, :2], ring[:, :2], check=False)
    else:  # the margin is asked of what the camera saw
        s = _seen_clearance(v[:, :2], x[:, :2], seen)
    enclosed = inside and s >= margin and not ev.message
    if ev.message and inside:
        enclose_msg = ev.message
    elif not inside:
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
    lowest = ev.lowest
    clearance = float(lowest - z_bottom)
    unseen_low = ""
    if n_hidden and seen.any() and lowest < float(np.min(x[seen][:, 2])):
        unseen_low = " at the least (an arc the camera did not see could hang that low)"
    checks = (
        (enclosed, enclose_msg),
        (
            clearance >= 0.5 * g,
            f"the rim's lowest point is {clearance * 100:.1f} cm above the "
            f"bottom (needs {50 * g:.1f} cm)" + unseen_low,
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
        enclose_clearance=float(s),
        n_hidden=n_hidden,
    )


#: Finest grid step of an unseen arc's ellipsoid when it is cut by the object, m.
ARC_GRID = 0.004
#: Points of that grid at the most (a larger ellipsoid gets a coarser grid): the test
#: runs at each step at the goal, inside the control period.
ARC_SAMPLES = 800


@dataclass(frozen=True, repr=False)
class UnseenEvidence:
    """What a rim's unseen arcs allow (:func:`unseen_evidence`), for :func:`judge_bagging`.

    Attributes
    ----------
    lowest : float
        The lowest point the rim can have: its seen keypoints' and its unseen arcs'
        (:meth:`HiddenArc.lowest`, cut by the object when its surface is known), m.
    message : str
        Why the unseen arcs forbid a verdict of enclosed: an arc that could pass inside
        the outline, too few keypoints seen, seen arcs longer than the rim ("" if none).
    admissible : bool
        The tracked unseen keypoints are a path their arcs could take (each inside its
        arc's ellipsoid and outside the object), so the tracked ring's winding about the
        outline is the rim's; otherwise the polygon of the seen keypoints decides it.
    n_hidden : int
        Unseen keypoints.
    """

    lowest: float
    message: str
    admissible: bool
    n_hidden: int

    __repr__ = summary_repr


def unseen_evidence(
    rim: ArrayLike,
    observed: ArrayLike,
    bottom_vertices: ArrayLike,
    *,
    gamma: float,
    perimeter: float | None,
    length_tol: float = 0.03,
    surface: Callable[[FloatArray], FloatArray] | None = None,
) -> UnseenEvidence:
    """What the seen keypoints prove about enclosure and height (see :func:`judge_bagging`).

    Each unseen arc (:func:`hidden_arcs`) lies in its ellipsoid ``|p − A| + |p − B| ≤ L``
    and, with ``surface``, outside the object.  It threatens the enclosure if that set
    holds a point above the outline's interior in plan view (under the object, or under
    a bulge); its lowest point bounds the rim's.  The ellipsoid is cut by the object on a
    grid of :data:`ARC_GRID`; an arc clear of the outline in plan and high enough by its
    closed-form bounds is not sampled at all.

    Parameters
    ----------
    rim : array_like, shape (n_x, 3)
        Tracked keypoints in ring order, m.
    observed : array_like of bool, shape (n_x,)
        Which keypoints had data.
    bottom_vertices : array_like, shape (n_v, 3)
        The object's bottom outline, m.
    gamma : float
        The task's lift ``γ``, m (an arc whose bound stays ``γ/2`` above the bottom
        needs no finer lowest point).
    perimeter : float or None
        The rim's length ``ω``, m; needed when a keypoint is unseen.
    length_tol : float, optional
        The true rim is at most ``ω·(1 + length_tol)`` long.
    surface : callable, optional
        The object's signed distance ``(N, 3) -> (N,)``, m, positive outside.

    Returns
    -------
    UnseenEvidence

    Raises
    ------
    ValueError
        Wrong shapes, or unseen keypoints and no perimeter.
    """
    x = np.asarray(rim, dtype=np.float64)
    seen = np.asarray(observed, dtype=bool)
    v = np.asarray(bottom_vertices, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 3:
        raise ValueError(f"rim must have shape (n_x, 3) with n_x >= 3, got {x.shape}")
    if seen.shape != (x.shape[0],):
        raise ValueError(f"observed must have shape ({x.shape[0]},), got {seen.shape}")
    n, k = x.shape[0], int(np.count_nonzero(seen))
    low_needed = float(np.min(v[:, 2])) + 0.5 * check_positive(gamma, "gamma")
    if k == n:
        return UnseenEvidence(float(np.min(x[:, 2])), "", True, 0)
    if k < 3:
        msg = f"the camera saw only {k} of {n} keypoints of the rim"
        return UnseenEvidence(float(np.min(x[:, 2])), msg, True, n - k)
    if perimeter is None:
        raise ValueError("perimeter is needed to judge a rim with unseen keypoints")
    arcs = hidden_arcs(x, seen, perimeter, length_tol=length_tol)
    lowest = float(np.min(x[seen][:, 2]))
    if not all(a.consistent for a in arcs):
        msg = (
            "the seen arcs of the tracked rim are longer than the rim: the "
            f"{n - k} unseen keypoints cannot be placed"
        )
        return UnseenEvidence(lowest, msg, False, n - k)
    outline = v[:, :2]
    dense = _densified(outline, ARC_GRID)
    message = ""
    admissible = True
    for a in arcs:
        reach = a.clearance(dense)
        low = a.lowest()
        hidden_idx = np.arange(a.first + 1, a.first + (a.last - a.first) % n) % n
        h = x[hidden_idx]
        # the tracked unseen keypoints are one path the arc could take, if they lie in
        # its ellipsoid and outside the object
        fits = np.linalg.norm(h - a.a, axis=1) + np.linalg.norm(h - a.b, axis=1)
        ok_nodes = bool(np.all(fits <= a.length + 1e-9))
        if surface is not None and ok_nodes:
            ok_nodes = bool(np.all(surface(h) >= -1e-3))
        admissible = admissible and ok_nodes
        if reach > 0.0 and low >= low_needed:
            lowest = min(lowest, low)
            continue  # clear of the outline in plan, high enough: nothing to cut
        step = a.grid_step(ARC_GRID, ARC_SAMPLES)
        pts = a.sample(step)
        pts = pts[np.argsort(pts[:, 2], kind="stable")]  # lowest first
        # the object's surface is asked only where it can change the answer (below the
        # lowest point so far; over the outline), lowest first, until a free point is met
        hit = _first_free(pts, np.nonzero(pts[:, 2] < lowest)[0], surface)
        if hit >= 0:
            lowest = min(lowest, max(float(pts[hit, 2]) - step, low))
        if reach <= 0.0 and not message:
            lo, hi = outline.min(axis=0), outline.max(axis=0)
            box = np.nonzero(np.all((pts[:, :2] >= lo) & (pts[:, :2] <= hi), axis=1))[0]
            over = box[points_in_polygon(pts[box, :2], outline, check=False)]
            if _first_free(pts, over, surface) >= 0:
                message = (
                    f"an arc of the rim the camera did not see ({hidden_idx.size} keypoints) "
                    "could pass inside the object's bottom outline (under the object)"
                )
    return UnseenEvidence(lowest, message, admissible, n - k)


def _first_free(
    pts: FloatArray,
    candidates: NDArray[np.intp],
    surface: Callable[[FloatArray], FloatArray] | None,
    chunk: int = 64,
) -> int:
    """The first of ``candidates`` (indices into ``pts``) outside the object, or −1."""
    if candidates.size == 0:
        return -1
    if surface is None:
        return int(candidates[0])
    for i in range(0, candidates.size, chunk):
        part = candidates[i : i + chunk]
        free = np.nonzero(surface(pts[part]) > 0.0)[0]
        if free.size:
            return int(part[free[0]])
    return -1


def _seen_clearance(v: FloatArray, x: FloatArray, seen: NDArray[np.bool_]) -> float:
    """Least distance from the outline ``v`` (n_v, 2) to the segments between consecutive
    seen keypoints of ``x`` (n_x, 2), m (inf when no two consecutive ones are seen)."""
    nxt = np.roll(x, -1, axis=0)
    both = seen & np.roll(seen, -1)
    p, q = x[both], nxt[both]
    if p.shape[0] == 0:
        return math.inf
    e = q - p
    rel = v[:, None, :] - p[None, :, :]
    t = np.clip(np.einsum("vkd,kd->vk", rel, e) / np.maximum(np.einsum("kd,kd->k", e, e),
                1e-18), 0.0, 1.0)  # fmt: skip
    diff = rel - t[:, :, None] * e[None, :, :]
    return float(np.sqrt(np.min(np.einsum("vkd,vkd->vk", diff, diff))))


def _densified(polygon: FloatArray, spacing: float) -> FloatArray:
    """The closed polygon's vertices and points along its edges at most ``spacing`` apart."""
    e = np.roll(polygon, -1, axis=0) - polygon
    k = np.maximum(np.ceil(np.sqrt(np.einsum("ij,ij->i", e, e)) / spacing), 1).astype(np.intp)
    edge = np.repeat(np.arange(polygon.shape[0]), k)
    start = np.cumsum(k) - k
    t = (np.arange(edge.size) - start[edge]) / k[edge]
    out: FloatArray = polygon[edge] + t[:, None] * e[edge]
    return out
