"""The on-manifold geodesic between stable rims and the eq47 resampling of a planned path.

:func:`manifold_interpolate` moves between two projected rims *on* the stable manifold (an
ellipse of the exact perimeter with equally spaced keypoints, which ``project_stable``
returns unchanged); :func:`resample_path` uses it to resample a tree's path at a uniform
deformation step no larger than ``PlannerConfig.max_keypoint_step`` (the paper's eq47),
re-checking every waypoint for collisions and bisecting an interval that comes out longer
than the limit, so each waypoint is on the manifold, collision-free and within the
displacement limit of its neighbour.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from soibag._validate import check_finite_scalar, check_positive
from soibag.geometry import Ellipse3D, ellipse_perimeter
from soibag.planning.space import RimNode, RimSpace, max_displacement, rim_normal, rotate_vec

__all__ = [
    "RimParams",
    "interpolate_params",
    "manifold_interpolate",
    "resample_path",
    "rim_params",
]

FloatArray = NDArray[np.float64]

# Deepest bisection of one resampling interval.
_MAX_BISECT_DEPTH = 6


class RimParams(NamedTuple):
    """The coordinates of a stable rim that the on-manifold geodesic blends.

    Attributes
    ----------
    center : ndarray, shape (3,)
        Ellipse centre, metres.
    normal : ndarray, shape (3,)
        Unit normal oriented by the keypoints' winding.
    k0 : ndarray, shape (3,)
        Unit direction from the centre to keypoint 0, in the plane.
    alpha : float
        Angle from ``k0`` to the major axis ``u`` about ``normal``, radians.
    ratio : float
        Axis ratio ``b/a``.
    perimeter : float
        The ellipse's exact perimeter, metres.
    """

    center: FloatArray
    normal: FloatArray
    k0: FloatArray
    alpha: float
    ratio: float
    perimeter: float


Vec = tuple[float, float, float]


def _dot(p: Vec, q: Vec) -> float:
    """``p · q`` of plain-float 3-vectors (numpy calls on 3-vectors cost more)."""
    return p[0] * q[0] + p[1] * q[1] + p[2] * q[2]


def _cross(p: Vec, q: Vec) -> Vec:
    """``p × q`` of plain-float 3-vectors."""
    return (p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0])


def _signed_angle(p: Vec, q: Vec, axis: Vec) -> float:
    """Angle from ``p`` to ``q`` about ``axis`` (both perpendicular to it), radians."""
    return math.atan2(_dot(_cross(p, q), axis), _dot(p, q))


def rim_params(q: RimNode) -> RimParams | None:
    """The coordinates of a projected rim that :func:`manifold_interpolate` blends.

    Parameters
    ----------
    q : RimNode
        A projected rim (with its ellipse).

    Returns
    -------
    RimParams or None
        ``None`` for a rim without its ellipse or with keypoint 0 at the centre.
    """
    e = q.ellipse
    if e is None:
        return None
    n = e.normal
    if float(rim_normal(q.x) @ n) < 0.0:
        n = -n
    k = q.x[0] - e.center
    k = k - float(k @ n) * n
    norm = float(np.linalg.norm(k))
    if norm < 1e-12:
        return None
    k = k / norm
    alpha = _signed_angle(tuple(k.tolist()), tuple(e.u.tolist()), tuple(n.tolist()))
    return RimParams(e.center, n, k, alpha, e.b / e.a, e.perimeter)


def manifold_interpolate(a: RimNode, b: RimNode, t: float, perimeter: float) -> RimNode | None:
    """A stable rim a fraction ``t`` of the way from ``a`` to ``b``, on the manifold.

    Interpolates the centre linearly, the plane's normal and the direction from the
    centre to keypoint 0 by the rotation between them, the major axis' angle from that
    direction (modulo π, the short way), the axis ratio and the perimeter linearly (the
    ends' perimeters meet C4, so does the blend), and places the keypoints at equal arc
    length from keypoint 0 in the rims' common winding.  At ``t = 0`` and ``t = 1`` this
    reproduces ``a`` and ``b`` (both stable rims, equally spaced, in the same winding).

    Parameters
    ----------
    a, b : RimNode
        Projected rims (with their ellipses), a small step apart.
    t : float
        Fraction in [0, 1].
    perimeter : float
        The perimeter ``ω``, metres.

    Returns
    -------
    RimNode or None
        The interpolated rim and its ellipse, or ``None`` when undefined (a rim without its
        ellipse, or planes facing opposite ways).

    Raises
    ------
    TypeError
        ``a`` or ``b`` is not a :class:`RimNode`.
    ValueError
        Rims of different sizes, ``t`` outside [0, 1] or not finite, a non-positive
        perimeter.
    """
    for name, q in (("a", a), ("b", b)):
        if not isinstance(q, RimNode):
            raise TypeError(f"{name} must be a RimNode, got {type(q).__name__}")
    if a.x.shape != b.x.shape:
        raise ValueError(f"rings of different sizes: a is {a.x.shape}, b is {b.x.shape}")
    t = check_finite_scalar(t, "t")
    if not 0.0 <= t <= 1.0:
        raise ValueError(f"t must lie in [0, 1], got {t}")
    check_positive(perimeter, "perimeter")
    return interpolate_params(rim_params(a), rim_params(b), t, perimeter, a.x.shape[0])


def interpolate_params(
    pa: RimParams | None, pb: RimParams | None, t: float, perimeter: float, n: int
) -> RimNode | None:
    """:func:`manifold_interpolate` from the end points' :func:`rim_params` (unchecked).

    Parameters
    ----------
    pa, pb : RimParams or None
        The end points' parameters (``None`` gives ``None``).
    t : float
        Fraction in [0, 1].
    perimeter : float
        The perimeter ``ω``, metres.
    n : int
        Keypoints.

    Returns
    -------
    RimNode or None
        The interpolated rim, or ``None`` when undefined (planes facing opposite ways).
    """
    if pa is None or pb is None:
        return None
    ca, na_, ka_, alpha_a, ra, perim_a = pa
    cb, nb_, kb_, alpha_b, rb, perim_b = pb
    na, ka, nb, kb = (tuple(w.tolist()) for w in (na_, ka_, nb_, kb_))
    cos_n = min(max(_dot(na, nb), -1.0), 1.0)
    if cos_n <= 0.0:
        return None
    axis = _cross(na, nb)
    s_ax = math.sqrt(_dot(axis, axis))
    ang = math.atan2(s_ax, cos_n)
    axis = (axis[0] / s_ax, axis[1] / s_ax, axis[2] / s_ax) if s_ax > 1e-15 else na
    n_t = rotate_vec(na, axis, t * ang)
    psi = _signed_angle(rotate_vec(ka, axis, ang), kb, nb)
    k_t = rotate_vec(rotate_vec(ka, axis, t * ang), n_t, t * psi)
    d_alpha = (alpha_b - alpha_a + 0.5 * math.pi) % math.pi - 0.5 * math.pi
    alpha = alpha_a + t * d_alpha
    ratio = (1.0 - t) * ra + t * rb
    # the end points' perimeters lie in C4's band about ``perimeter``; so does their blend
    chi = (1.0 - t) * perim_a + t * perim_b
    major = chi / ellipse_perimeter(1.0, ratio)
    minor = ratio * major
    w = rotate_vec(k_t, n_t, alpha)
    d = _dot(w, n_t)
    w = (w[0] - d * n_t[0], w[1] - d * n_t[1], w[2] - d * n_t[2])
    norm = math.sqrt(_dot(w, w))
    u = np.array(w) / norm
    v = np.array(_cross(n_t, tuple(u.tolist())))
    center = (1.0 - t) * ca + t * cb
    phi = -alpha  # direction of keypoint 0 in the (u, v) frame
    theta0 = math.atan2(major * math.sin(phi), minor * math.cos(phi))
    ellipse = Ellipse3D(center, major, minor, u, v, check=False)
    x = ellipse.equal_arc_points(
        n, start=float(ellipse.arc_length(theta0, check=False)[0]), check=False
    )
    return RimNode(x, ellipse)


def resample_path(space: RimSpace, path: Sequence[RimNode]) -> list[RimNode] | None:
    """Resample a path at a uniform deformation step of at most ``max_keypoint_step`` (eq47).

    Waypoints are placed at equal steps of the path's cumulative keypoint displacement.
    Each interior one is interpolated *on the manifold* between its two enclosing nodes
    (:func:`manifold_interpolate`: centre, plane, axis ratio at the fixed perimeter and
    keypoint phase interpolated, keypoints equally spaced in arc length, so it is an
    ellipse of perimeter ``ω`` that ``project_stable`` returns unchanged); where that
    interpolation is undefined the straight interpolation is projected instead.  Every
    waypoint is checked for collisions, and an interval whose ends are farther apart than
    the limit is bisected, up to a fixed depth.

    Parameters
    ----------
    space : RimSpace
        The space the path was planned in (projector, scene, ``max_keypoint_step``).
    path : sequence of RimNode
        Projected, valid rims from a planner.

    Returns
    -------
    list of RimNode or None
        The waypoints, or ``None`` when a waypoint could not be projected or is in
        collision, or the limit could not be met.
    """
    return _Resampler(space, path).run()


class _Resampler:
    """One resampling: the path's arc table and memoised node parameters."""

    def __init__(self, space: RimSpace, path: Sequence[RimNode]) -> None:
        self.space = space
        self.path = path
        self.limit = space.config.max_keypoint_step
        self.cache: dict[int, tuple[RimNode, RimParams | None]] = {}
        self.seg = [max_displacement(path[k].x, path[k + 1].x) for k in range(len(path) - 1)]
        self.cum = [0.0, *np.cumsum(self.seg).tolist()]

    def run(self) -> list[RimNode] | None:
        path = self.path
        if len(path) == 1:
            return [path[0]]
        total = float(self.cum[-1])
        if total == 0.0:
            return [path[0]]
        k_steps = max(1, math.ceil(total / (0.9 * self.limit)))
        out: list[RimNode] = [path[0]]
        s_prev = 0.0
        for j in range(1, k_steps + 1):
            s_j = total if j == k_steps else total * j / k_steps
            q = path[-1] if j == k_steps else self.at(s_j)
            if q is None:
                return None
            filled = self.fill(s_prev, out[-1], s_j, q, 0)
            if filled is None:
                return None
            out.extend(filled)
            s_prev = s_j
        return out

    def at(self, s: float) -> RimNode | None:
        """The valid manifold rim at arc parameter ``s`` of the path, or ``None``."""
        path, cum, seg = self.path, self.cum, self.seg
        k = bisect.bisect_right(cum, s) - 1
        k = min(max(k, 0), len(path) - 2)
        t = (s - cum[k]) / seg[k] if seg[k] > 0.0 else 0.0
        t = min(max(t, 0.0), 1.0)
        a, b = path[k], path[k + 1]
        q = interpolate_params(
            self.params(a), self.params(b), t, self.space.perimeter, a.x.shape[0]
        )
        if q is None:
            q = self.space.project(RimNode((1.0 - t) * a.x + t * b.x, a.ellipse))
        if q is None or not self.space.valid(q):
            return None
        return q

    def params(self, q: RimNode) -> RimParams | None:
        """Memoised :func:`rim_params` of a path node."""
        key = id(q)
        if key not in self.cache:
            self.cache[key] = (q, rim_params(q))
        return self.cache[key][1]

    def fill(
        self, s_a: float, a: RimNode, s_b: float, b: RimNode, depth: int
    ) -> list[RimNode] | None:
        """Waypoints after ``a`` up to and including ``b``, each within the limit of the last."""
        if max_displacement(a.x, b.x) <= self.limit:
            return [b]
        if depth >= _MAX_BISECT_DEPTH:
            return None
        s_m = 0.5 * (s_a + s_b)
        mid = self.at(s_m)
        if mid is None:
            return None
        left = self.fill(s_a, a, s_m, mid, depth + 1)
        right = self.fill(s_m, mid, s_b, b, depth + 1)
        if left is None or right is None:
            return None
        return left + right
