"""The safety layer between a controller and the arms: per-period limits and saturation.

Every command ``u`` (12,) — the pose increment of eq4, ``[Δp_L, Δφ_L, Δp_R, Δφ_R]`` —
passes through :func:`saturate` before it reaches a :class:`~soibag.hardware.protocols.DualArm`.
:class:`SafetyLimits` holds the limits of one control period:

* the translation of each arm (the Euclidean norm of its ``Δp``, m),
* the rotation of each arm (the norm of its rotation-vector increment ``Δφ``, rad),
* a workspace box that each tool point must stay in, m,
* the distance between the two grasps: at most ``max_grasp_distance`` (they hold one bag,
  and pulling them further apart than its rim allows tears it) and at least
  ``min_grasp_distance`` (the grippers must not collide), m.

:func:`saturate` never returns a command that breaks a limit, whatever it is given; a
command holding NaN or infinity is refused with :class:`~soibag.errors.SafetyViolation`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._validate import check_array, check_positive, check_vector
from soibag.errors import SafetyViolation

__all__ = ["SafetyLimits", "saturate"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

# Relative safety factor applied to every scaling, so round-off can never land a result
# on the wrong side of a limit.
_SHRINK = 1.0 - 1e-9


def _default_workspace_min() -> FloatArray:
    return np.array([-1.0, -1.0, 0.0])


def _default_workspace_max() -> FloatArray:
    return np.array([1.0, 1.0, 1.5])


@dataclass(frozen=True, eq=False)
class SafetyLimits:
    """Limits one control period's command must respect.

    Parameters
    ----------
    max_translation_step : float
        Largest translation of each arm's tool point per period, m (bounds ``‖Δp‖``).
    max_rotation_step : float
        Largest rotation of each arm per period, rad (bounds ``‖Δφ‖``).
    workspace_min, workspace_max : array_like, shape (3,)
        Corners of the axis-aligned box each tool point must stay in, m (world frame).
    max_grasp_distance : float, optional
        Largest distance between the two tool points, m.  Default 0.34 m: half the
        rim of the paper's bag (``ω = 0.68`` m), beyond which the rim would tear.
    min_grasp_distance : float, optional
        Smallest distance between the two tool points, m (the grippers must not
        collide).  Default 0.05 m.

    Raises
    ------
    ValueError
        A step limit or ``max_grasp_distance`` that is not positive and finite, a negative
        ``min_grasp_distance``, a workspace box that is empty on some axis, or limits that
        no pair of tool points can meet (``min_grasp_distance`` not below
        ``max_grasp_distance`` or not below the workspace diagonal).

    Notes
    -----
    Frozen: the arrays are stored as read-only copies.  Step limits are per control
    period, so they scale with the period chosen by the robot driver.
    """

    max_translation_step: float
    max_rotation_step: float
    workspace_min: FloatArray = field(default_factory=_default_workspace_min)
    workspace_max: FloatArray = field(default_factory=_default_workspace_max)
    max_grasp_distance: float = 0.34
    min_grasp_distance: float = 0.05

    def __post_init__(self) -> None:
        for name in ("max_translation_step", "max_rotation_step", "max_grasp_distance"):
            object.__setattr__(self, name, check_positive(getattr(self, name), name))
        object.__setattr__(
            self,
            "min_grasp_distance",
            check_positive(self.min_grasp_distance, "min_grasp_distance", allow_zero=True),
        )
        lo = check_vector(self.workspace_min, "workspace_min", 3).copy()
        hi = check_vector(self.workspace_max, "workspace_max", 3).copy()
        if np.any(lo >= hi):
            raise ValueError(
                f"workspace_min {lo.tolist()} must be below workspace_max {hi.tolist()} "
                "on every axis"
            )
        if self.min_grasp_distance >= self.max_grasp_distance:
            raise ValueError(
                f"min_grasp_distance ({self.min_grasp_distance}) must be below "
                f"max_grasp_distance ({self.max_grasp_distance})"
            )
        diagonal = float(np.linalg.norm(hi - lo))
        if self.min_grasp_distance >= diagonal:
            raise ValueError(
                f"min_grasp_distance ({self.min_grasp_distance}) must be below the workspace "
                f"diagonal ({diagonal:.6g} m): no two tool points in the box are that far apart"
            )
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "workspace_min", lo)
        object.__setattr__(self, "workspace_max", hi)

    def violations(self, u: ArrayLike, poses: ArrayLike, *, tol: float = 1e-12) -> list[str]:
        """Names of the limits that the command ``u`` from ``poses`` would break.

        Parameters
        ----------
        u : array_like, shape (12,)
            Pose increment, m and rad.
        poses : array_like, shape (12,)
            Current pose vector ``r``, m and rad.
        tol : float, optional
            Absolute tolerance, m or rad.

        Returns
        -------
        list of str
            Empty when ``u`` respects every limit (a limit already broken by ``poses``
            counts only if ``u`` makes it worse).
        """
        du = check_vector(u, "u", 12)
        r = check_vector(poses, "poses", 12)
        return self._violations(du.tolist(), r.tolist(), tol)

    def outside_workspace(self, poses: ArrayLike, *, tol: float = 1e-9) -> list[str]:
        """Where the tool points at ``poses`` lie outside the workspace box, in words.

        An arm outside the box may only move back towards it (:func:`saturate`), so a
        motion away from the box on that axis — a probe's return, say — is cut to zero.

        Parameters
        ----------
        poses : array_like, shape (12,)
            Pose vector ``r`` (positions m, rotation vectors rad).
        tol : float, optional
            Distance outside the box tolerated, m.

        Returns
        -------
        list of str
            One entry per tool point and axis outside the box, naming the coordinate and
            the bound, e.g. ``"the left tool point's z = -0.07 m is below workspace_min
            z = 0 m"``; empty when both tool points are inside.

        Raises
        ------
        ValueError
            ``poses`` is not a finite vector of 12.
        """
        r = check_vector(poses, "poses", 12)
        out: list[str] = []
        for arm, side in ((0, "left"), (6, "right")):
            for i, axis in enumerate("xyz"):
                p = float(r[arm + i])
                lo, hi = float(self.workspace_min[i]), float(self.workspace_max[i])
                if p < lo - tol:
                    out.append(f"the {side} tool point's {axis} = {p:.4g} m is below "
                               f"workspace_min {axis} = {lo:.4g} m")  # fmt: skip
                elif p > hi + tol:
                    out.append(f"the {side} tool point's {axis} = {p:.4g} m is above "
                               f"workspace_max {axis} = {hi:.4g} m")  # fmt: skip
        return out

    def _violations(self, du: list[float], r: list[float], tol: float) -> list[str]:
        """:meth:`violations` on validated plain lists (12 floats each; no numpy overhead)."""
        out: list[str] = []
        lo_ws, hi_ws = self.workspace_min.tolist(), self.workspace_max.tolist()
        for arm, side in ((0, "left"), (6, "right")):
            if math.hypot(*du[arm : arm + 3]) > self.max_translation_step + tol:
                out.append(f"max_translation_step ({side})")
            if math.hypot(*du[arm + 3 : arm + 6]) > self.max_rotation_step + tol:
                out.append(f"max_rotation_step ({side})")
            for i in range(3):
                p = r[arm + i]
                q = p + du[arm + i]
                if q < min(lo_ws[i], p) - tol or q > max(hi_ws[i], p) + tol:
                    out.append(f"workspace ({side})")
                    break
        d0 = math.hypot(*(r[6 + i] - r[i] for i in range(3)))
        d1 = math.hypot(*((r[6 + i] + du[6 + i]) - (r[i] + du[i]) for i in range(3)))
        if d1 > max(self.max_grasp_distance, d0) + tol:
            out.append("max_grasp_distance")
        if d1 < min(self.min_grasp_distance, d0) - tol:
            out.append("min_grasp_distance")
        return out


def _norm(v: FloatArray) -> float:
    """Euclidean norm that neither overflows nor underflows for huge/tiny entries."""
    return math.hypot(*v.tolist())


def _clip_norm(v: FloatArray, limit: float) -> FloatArray:
    """``v`` scaled down (direction kept) so that its norm is at most ``limit``."""
    n = _norm(v)
    if n <= limit * _SHRINK:
        return v.copy()
    m = float(np.max(np.abs(v)))
    unit = (v / m) / (n / m)
    out: FloatArray = unit * (limit * _SHRINK)
    return out


def _land_in_box(p: FloatArray, step: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """``step`` shrunk by a few ulps where ``p + step`` rounds to just outside ``[lo, hi]``.

    ``p`` lies in the box, so a component that still overshoots after four ulps towards
    zero is set to zero (it cannot leave the box, and the step's norm only shrinks).
    """
    out = step.copy()
    for _ in range(4):
        q = p + out
        over = (q > hi) | (q < lo)
        if not np.any(over):
            return out
        out = np.where(over, np.nextafter(out, 0.0), out)
    q = p + out
    out[(q > hi) | (q < lo)] = 0.0
    return out


def _distance_scale(delta0: FloatArray, delta_d: FloatArray, d_min: float, d_max: float) -> float:
    """Largest ``s`` in [0, 1] keeping ``‖delta0 + t·delta_d‖`` within limits for t ≤ s.

    ``delta0`` is the current right-minus-left offset, ``delta_d`` its change under the
    command.  A limit already broken at ``t = 0`` is treated as "do not make it worse".
    """
    a = float(delta_d @ delta_d)
    if a == 0.0:
        return 1.0
    b = 2.0 * float(delta0 @ delta_d)
    c0 = float(delta0 @ delta0)

    def f(t: float) -> float:  # squared distance along the command
        return c0 + b * t + a * t * t

    s = 1.0
    # upper limit: f is convex, so {t : f(t) <= bound} is an interval containing 0
    upper = max(d_max * d_max, c0)
    if f(1.0) > upper:
        disc = b * b - 4.0 * a * (c0 - upper)
        root = (-b + math.sqrt(max(disc, 0.0))) / (2.0 * a)
        s = min(s, max(0.0, root))
    # lower limit: stop at the first t where f drops below the bound
    lower = min(d_min * d_min, c0)
    t_star = -b / (2.0 * a)  # minimiser of f
    if t_star > 0.0 and f(min(t_star, s)) < lower:
        disc = b * b - 4.0 * a * (c0 - lower)
        root = (-b - math.sqrt(max(disc, 0.0))) / (2.0 * a)
        s = min(s, max(0.0, root))
    return s * _SHRINK if s < 1.0 else 1.0


def saturate(u: ArrayLike, limits: SafetyLimits, poses: ArrayLike) -> FloatArray:
    """Scale and clip a command so that it respects every limit.

    Parameters
    ----------
    u : array_like, shape (12,)
        Requested pose increment ``[Δp_L, Δφ_L, Δp_R, Δφ_R]`` (eq4), m and rad.
    limits : SafetyLimits
        The limits of one control period.
    poses : array_like, shape (12,)
        Current pose vector ``r`` (positions m, rotation vectors rad).

    Returns
    -------
    ndarray, shape (12,)
        The command actually allowed: each arm's translation and rotation scaled down
        (direction kept) to the step limits, the translated tool points clipped to the
        workspace, and both translations scaled back together until the grasp distance
        stays within ``[min_grasp_distance, max_grasp_distance]``.  An arm already
        outside the workspace, or a grasp distance already beyond a limit, may only
        move back towards it, never further out.  The result is checked in float64 as
        the robot will apply it (``poses + u``); should round-off still break a limit
        (coordinates far from the origin, a command landing within ulps of a limit), the
        translations are set to zero, which never makes a limit worse.

    Raises
    ------
    SafetyViolation
        ``u`` holds NaN or infinity (a command of that kind is refused, not repaired).
    ValueError
        ``u`` or ``poses`` has the wrong shape, or ``poses`` is not finite.
    TypeError
        ``limits`` is not a :class:`SafetyLimits`.
    """
    if not isinstance(limits, SafetyLimits):
        raise TypeError(f"limits must be a SafetyLimits, got {type(limits).__name__}")
    du = check_array(u, "u", shape=(12,), finite=False)
    if not np.all(np.isfinite(du)):
        raise SafetyViolation("command u contains NaN or infinite values; refused")
    r = check_vector(poses, "poses", 12)
    out = np.empty(12)
    for arm in (0, 6):
        dp = _clip_norm(du[arm : arm + 3], limits.max_translation_step)
        p = r[arm : arm + 3]
        lo = np.minimum(limits.workspace_min, p)
        hi = np.maximum(limits.workspace_max, p)
        # clipping the target towards p keeps every component's sign and shrinks it,
        # so the norm bound still holds
        q = p + dp
        outside = (q < lo) | (q > hi)
        out[arm : arm + 3] = _land_in_box(p, np.where(outside, np.clip(q, lo, hi) - p, dp), lo, hi)
        out[arm + 3 : arm + 6] = _clip_norm(du[arm + 3 : arm + 6], limits.max_rotation_step)
    delta0 = r[6:9] - r[0:3]
    delta_d = out[6:9] - out[0:3]
    s = _distance_scale(delta0, delta_d, limits.min_grasp_distance, limits.max_grasp_distance)
    if s < 1.0:
        # scaling both translations towards their current points keeps the step norms
        # and the workspace (a box is convex)
        out[0:3] *= s
        out[6:9] *= s
    if limits._violations(out.tolist(), r.tolist(), 0.0):
        # round-off (far from the origin, or a command landing within ulps of a limit):
        # standing still never makes a limit worse
        logger.debug("saturate: translations zeroed after round-off broke a limit")
        out[0:3] = 0.0
        out[6:9] = 0.0
    return out
