"""Shared geometry: the 3-D ellipse of the stable manifold, box obstacles, ring helpers.

The one public home of the geometry that several modules use:

* :class:`Ellipse3D` — the planar ellipse of eq34 with its exact perimeter, foot-point
  distance and the one equal-arc sampler (:meth:`Ellipse3D.equal_arc_points`,
  :meth:`Ellipse3D.equal_arc_keypoints`) that both the projection onto the stable manifold
  and the planner's on-manifold interpolation use;
* :func:`ellipse_perimeter` — ``4·a·E(1 − b²/a²)``;
* polygon helpers in the horizontal plane: :func:`points_in_polygon`,
  :func:`polygon_distance`, :func:`signed_clearance`, :func:`encircle_placement`;
* ring and point-set helpers: :func:`ring_length`, :func:`winding_normal`,
  :func:`spacing_cv`, :func:`nearest_both` (the Chamfer pairings), :func:`cross3`,
  :func:`cross_rows`, :func:`dot_rows`, :data:`COLLINEAR_RTOL`;
* :class:`Box` — an oriented box with its corners, edges, triangles, exact segment test and
  exact signed distance and normal (:func:`box_signed_distance_and_normal`), used by the
  scene, the rim simulator and the camera.

Functions on hot paths take a keyword ``check``: ``check=False`` skips the validation of
arguments the caller already knows to be finite arrays of the right shape.
"""

from __future__ import annotations

import math
from dataclasses import KW_ONLY, InitVar, dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree
from scipy.special import ellipe, ellipeinc

from soibag._validate import (
    check_array,
    check_finite_scalar,
    check_int,
    check_points,
    check_positive,
    check_ring,
    check_rotation,
    check_vector,
)

__all__ = [
    "BOX_EDGES",
    "BOX_TRIANGLES",
    "BOX_UNIT_CORNERS",
    "COLLINEAR_RTOL",
    "Box",
    "Ellipse3D",
    "box_signed_distance_and_normal",
    "cross3",
    "cross_rows",
    "dot_rows",
    "ellipse_perimeter",
    "encircle_placement",
    "nearest_both",
    "points_in_polygon",
    "polygon_distance",
    "ring_length",
    "signed_clearance",
    "signed_distances",
    "spacing_cv",
    "winding_normal",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Relative singular-value threshold below which a point set counts as collinear
#: (second singular value of the centred points at most this times the first).
COLLINEAR_RTOL = 1e-9
# Tolerance on |u|, |v| and u·v accepted by Ellipse3D (they are re-orthonormalised).
_ORTHO_TOL = 1e-6
# Angle table used to invert the arc length (read-only constants).
_TABLE_T = np.linspace(0.0, 2.0 * np.pi, 129)
_TABLE_MID_SIN = np.sin(0.5 * (_TABLE_T[1:] + _TABLE_T[:-1]))
for _arr in (_TABLE_T, _TABLE_MID_SIN):
    _arr.setflags(write=False)
del _arr
# Largest number of point pairs for which nearest distances are brute-forced.
_BRUTE_PAIRS = 1 << 16

#: Corners of the unit cube centred at the origin, shape (8, 3): corner ``k`` has the sign
#: bits ``(x, y, z) = ((k >> 2) & 1, (k >> 1) & 1, k & 1)`` (0 → −½, 1 → +½).
BOX_UNIT_CORNERS: FloatArray = np.array(
    [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=np.float64
)
#: The 12 edges of a box as pairs of corner indices, shape (12, 2).
BOX_EDGES: NDArray[np.intp] = np.array(
    [[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6],
     [3, 7]],
    dtype=np.intp,
)  # fmt: skip
#: The 12 outward-wound triangles of a box (two per face) as corner indices, shape (12, 3).
BOX_TRIANGLES: NDArray[np.intp] = np.array(
    [
        [0, 1, 3], [0, 3, 2],  # x = -0.5
        [4, 6, 7], [4, 7, 5],  # x = +0.5
        [0, 4, 5], [0, 5, 1],  # y = -0.5
        [2, 3, 7], [2, 7, 6],  # y = +0.5
        [0, 2, 6], [0, 6, 4],  # z = -0.5
        [1, 5, 7], [1, 7, 3],  # z = +0.5
    ],
    dtype=np.intp,
)  # fmt: skip
for _arr2 in (BOX_UNIT_CORNERS, BOX_EDGES, BOX_TRIANGLES):
    _arr2.setflags(write=False)
del _arr2


# -- small vector helpers ---------------------------------------------------------------------


def cross3(p: FloatArray, q: FloatArray) -> FloatArray:
    """Cross product of two 3-vectors (``np.cross`` costs ~10× more for one pair).

    Parameters
    ----------
    p, q : ndarray, shape (3,)
        Vectors (not validated: a hot-path helper).

    Returns
    -------
    ndarray, shape (3,)
        ``p × q``.
    """
    return np.array(
        [p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0]],
        dtype=np.float64,
    )


def cross_rows(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise cross product of two ``(P, 3)`` arrays (faster than ``np.cross`` for small P).

    Parameters
    ----------
    a, b : ndarray, shape (P, 3)
        Vectors as rows (not validated: a hot-path helper).

    Returns
    -------
    ndarray, shape (P, 3)
        ``a[k] × b[k]`` per row.
    """
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def dot_rows(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise dot product of two ``(..., 3)`` arrays.

    Parameters
    ----------
    a, b : ndarray, shape (..., 3)
        Vectors along the last axis (not validated: a hot-path helper).

    Returns
    -------
    ndarray, shape (...)
        ``Σ_k a[..., k]·b[..., k]``.
    """
    out: FloatArray = a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]
    return out


# -- rings ------------------------------------------------------------------------------------


def ring_length(x: ArrayLike, *, check: bool = True) -> float:
    """Length of the closed polygon ``x_1 x_2 … x_n x_1``.

    Parameters
    ----------
    x : array_like, shape (n, 3)
        Ring points in order, metres.
    check : bool, optional
        Validate ``x`` (``False``: a finite float array of that shape).

    Returns
    -------
    float
        The polygon's length, metres.
    """
    r = check_ring(x, "x") if check else np.asarray(x)
    e = np.roll(r, -1, axis=0) - r
    return float(np.sqrt(dot_rows(e, e)).sum())


def winding_normal(x: ArrayLike, *, check: bool = True) -> FloatArray:
    """Unit normal of a ring, oriented by its winding (right-hand rule).

    The direction of the ring's vector area ``½ Σ (x_i − c) × (x_{i+1} − c)``.

    Parameters
    ----------
    x : array_like, shape (n, 3)
        Ring points in order, metres.
    check : bool, optional
        Validate ``x`` and reject a ring of zero area (``False``: no checks, and a ring of
        zero area gives the zero vector).

    Returns
    -------
    ndarray, shape (3,)
        The unit normal.

    Raises
    ------
    ValueError
        (``check=True``) a malformed ring, or one that encloses no area.
    """
    r = check_ring(x, "x") if check else np.asarray(x)
    p = r - r.mean(axis=0)
    cm = p[:-1].T @ p[1:] + np.outer(p[-1], p[0])  # Σ d_i d_{i+1}ᵀ
    area = np.array([cm[1, 2] - cm[2, 1], cm[2, 0] - cm[0, 2], cm[0, 1] - cm[1, 0]])
    norm = math.sqrt(float(area @ area))
    if norm == 0.0 or not math.isfinite(norm):
        if check:
            raise ValueError("x encloses no area: its winding has no normal")
        return np.zeros(3)
    out: FloatArray = area / norm
    return out


def spacing_cv(x: ArrayLike, *, check: bool = True) -> float:
    """Coefficient of variation of a ring's edge lengths (0 for equal spacing).

    Parameters
    ----------
    x : array_like, shape (n, 3)
        Ring points in order, metres.
    check : bool, optional
        Validate ``x`` (``False``: a finite float array of that shape).

    Returns
    -------
    float
        ``std(e) / mean(e)`` of the ``n`` closed-ring edge lengths ``e`` (population
        standard deviation); 0 when all points coincide.
    """
    r = check_ring(x, "x") if check else np.asarray(x)
    d = np.empty_like(r)
    np.subtract(r[1:], r[:-1], out=d[:-1])
    np.subtract(r[0], r[-1], out=d[-1])
    e: FloatArray = np.sqrt(np.einsum("ij,ij->i", d, d))
    m = float(e.sum()) / e.size
    if not m > 0.0:
        return 0.0
    dev = e - m
    return float(np.sqrt(float(dev @ dev) / e.size)) / m


def points_in_polygon(points: ArrayLike, polygon: ArrayLike, *, check: bool = True) -> BoolArray:
    """Which 2-D points lie inside a closed polygon (even–odd rule).

    Parameters
    ----------
    points : array_like, shape (N, 2)
        Query points.
    polygon : array_like, shape (M, 2)
        Polygon vertices in order (closed implicitly), M ≥ 3.
    check : bool, optional
        Validate both (``False``: finite float arrays of those shapes).

    Returns
    -------
    ndarray of bool, shape (N,)
        Points on an edge count as inside or outside arbitrarily.

    Notes
    -----
    Memory is ``N × M`` (one crossing test per point and edge).
    """
    if check:
        p = np.asarray(points, dtype=np.float64)
        q = np.asarray(polygon, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"points must have shape (N, 2), got {p.shape}")
        if q.ndim != 2 or q.shape[1] != 2 or q.shape[0] < 3:
            raise ValueError(f"polygon must have shape (M, 2) with M >= 3, got {q.shape}")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise ValueError("points and polygon must be finite")
    else:
        p, q = np.asarray(points), np.asarray(polygon)
    a = q
    b = np.roll(q, -1, axis=0)
    ay, by = a[None, :, 1], b[None, :, 1]
    py = p[:, None, 1]
    straddle = (ay > py) != (by > py)
    dy = np.where(straddle, by - ay, 1.0)  # edges that do not straddle never divide
    x_cross = a[None, :, 0] + (py - ay) * (b[None, :, 0] - a[None, :, 0]) / dy
    crossings = straddle & (p[:, None, 0] < x_cross)
    inside: BoolArray = (np.count_nonzero(crossings, axis=1) % 2) == 1
    return inside


def _edge_distances(p: FloatArray, a: FloatArray) -> FloatArray:
    """Distance of each point of ``p`` (N, 2) to the nearest edge of polygon ``a`` (M, 2)."""
    ab = np.roll(a, -1, axis=0) - a
    den = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
    rel = p[:, None] - a[None]  # (N, M, 2): memory N × M, once
    t = np.clip(np.einsum("nmk,mk->nm", rel, ab) / den, 0.0, 1.0)
    rel -= t[..., None] * ab[None]
    out: FloatArray = np.sqrt(np.min(np.einsum("nmk,nmk->nm", rel, rel), axis=1))
    return out


def _polygon_args(points: ArrayLike, polygon: ArrayLike) -> tuple[FloatArray, FloatArray]:
    p = np.asarray(points, dtype=np.float64)
    q = np.asarray(polygon, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 1:
        raise ValueError(f"points must have shape (N, 2) with N >= 1, got {p.shape}")
    if q.ndim != 2 or q.shape[1] != 2 or q.shape[0] < 3:
        raise ValueError(f"polygon must have shape (M, 2) with M >= 3, got {q.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise ValueError("points and polygon must be finite")
    return p, q


def polygon_distance(points: ArrayLike, polygon: ArrayLike, *, check: bool = True) -> float:
    """Smallest distance from 2-D points to the edges of a closed polygon.

    Parameters
    ----------
    points : array_like, shape (N, 2)
        Query points, N ≥ 1.
    polygon : array_like, shape (M, 2)
        Polygon vertices in order (closed implicitly), M ≥ 3.
    check : bool, optional
        Validate both (``False``: finite float arrays of those shapes).

    Returns
    -------
    float
        ``min_i min_e dist(p_i, e)`` over the polygon's edges ``e`` (same units).

    Raises
    ------
    ValueError
        Wrong shapes, too few points or vertices, or non-finite values.
    """
    p, q = _polygon_args(points, polygon) if check else (np.asarray(points), np.asarray(polygon))
    return float(np.min(_edge_distances(p, q)))


def signed_distances(points: ArrayLike, polygon: ArrayLike, *, check: bool = True) -> FloatArray:
    """Signed distance of each 2-D point to a closed polygon, positive inside.

    Parameters
    ----------
    points : array_like, shape (..., 2)
        Query points, m (any leading shape, at least one point).
    polygon : array_like, shape (M, 2)
        Polygon vertices in order (closed implicitly), M ≥ 3, m.
    check : bool, optional
        Validate both (``False``: finite float arrays of those shapes).

    Returns
    -------
    ndarray, shape (...)
        The distance of each point to the polygon's edges, with the sign of
        :func:`points_in_polygon` (even–odd rule), m.

    Raises
    ------
    ValueError
        Wrong shapes, too few points or vertices, or non-finite values.

    Notes
    -----
    Memory is ``N × M`` for ``N`` points.
    """
    p = np.asarray(points, dtype=np.float64)
    shape = p.shape[:-1]
    if check:
        if p.ndim < 1 or p.shape[-1] != 2:
            raise ValueError(f"points must have shape (..., 2), got {p.shape}")
        flat, q = _polygon_args(p.reshape(-1, 2), polygon)
    else:
        flat, q = p.reshape(-1, 2), np.asarray(polygon)
    d = _edge_distances(flat, q)
    out: FloatArray = np.where(points_in_polygon(flat, q, check=False), d, -d).reshape(shape)
    return out


def signed_clearance(points: ArrayLike, polygon: ArrayLike, *, check: bool = True) -> float:
    """Smallest signed distance of 2-D points inside a closed polygon.

    Parameters
    ----------
    points : array_like, shape (N, 2)
        Query points (the object's bottom outline), m, N ≥ 1.
    polygon : array_like, shape (M, 2)
        Polygon vertices in order (the rim's horizontal projection), M ≥ 3, m.
    check : bool, optional
        Validate both (``False``: finite float arrays of those shapes).

    Returns
    -------
    float
        ``min_i s_i`` with ``s_i`` the distance of point ``i`` to the polygon's edges,
        positive inside and negative outside (:func:`points_in_polygon`), m.

    Raises
    ------
    ValueError
        Wrong shapes, too few points or vertices, or non-finite values.
    """
    p, q = _polygon_args(points, polygon) if check else (np.asarray(points), np.asarray(polygon))
    return float(np.min(signed_distances(p, q, check=False)))


def encircle_placement(
    ring: ArrayLike,
    outline: ArrayLike,
    *,
    max_shift: float = 0.05,
    max_angle: float = 0.5,
    initial_step: float = 0.02,
    tol: float = 5e-4,
    max_iter: int = 200,
) -> tuple[FloatArray, float, float]:
    """The planar rigid motion of a rim that best encircles an outline (most clearance).

    Pattern search over a horizontal shift ``t`` and a rotation ``θ`` about the ring's
    centroid ``c`` of ``max_θ,t  signed_clearance(outline, R(θ)(ring − c) + c + t)``: where
    the rim, keeping the shape it actually holds, would leave the outline's vertices
    farthest inside it.  The held rim cannot take every shape (two grasps leave it a
    lens, not ``x†``'s ellipse), and centring that lens on the outline's centroid — what a
    least-squares match to a centred ``x†`` does — can leave a pointed outline's vertex on
    the rim.

    Parameters
    ----------
    ring : array_like, shape (n_x, 2)
        The rim's horizontal projection, m, n_x ≥ 3.
    outline : array_like, shape (m, 2)
        The object's bottom vertices, m.
    max_shift : float, optional
        Largest shift per axis, m (> 0).
    max_angle : float, optional
        Largest rotation, rad (≥ 0; 0 searches shifts only).
    initial_step : float, optional
        The search's first step, m (a rotation step is this over 0.1 m, in rad).
    tol : float, optional
        The search stops when its step is below this (m; rad scaled by 0.1 m).
    max_iter : int, optional
        Iteration budget.

    Returns
    -------
    shift : ndarray, shape (2,)
        ``t``, m.
    angle : float
        ``θ``, rad.
    clearance : float
        The signed clearance there, m (never less than at ``t = 0, θ = 0``).

    Raises
    ------
    ValueError
        Wrong shapes, non-finite values, or a non-positive bound, step or budget.
    """
    x = np.asarray(ring, dtype=np.float64)
    v = np.asarray(outline, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2 or x.shape[0] < 3 or not np.all(np.isfinite(x)):
        raise ValueError(f"ring must be finite with shape (n_x, 2), n_x >= 3, got {x.shape}")
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 1 or not np.all(np.isfinite(v)):
        raise ValueError(f"outline must be finite with shape (m, 2), got {v.shape}")
    max_shift = check_positive(max_shift, "max_shift")
    max_angle = check_positive(max_angle, "max_angle", allow_zero=True)
    step = check_positive(initial_step, "initial_step")
    tol = check_positive(tol, "tol")
    max_iter = check_int(max_iter, "max_iter", minimum=1)
    c = x.mean(axis=0)
    scale = np.array([1.0, 1.0, 0.1])  # a rotation step of 0.1 rad moves the rim ~1 cm
    lim = np.array([max_shift, max_shift, max_angle])

    def value(q: FloatArray) -> float:
        cs, sn = math.cos(q[2]), math.sin(q[2])
        rot = np.array([[cs, -sn], [sn, cs]])
        return signed_clearance(v, (x - c) @ rot.T + c + q[:2], check=False)

    q = np.zeros(3)
    best = value(q)
    for _ in range(max_iter):
        if step < tol:
            break
        moved = False
        for axis in range(3):
            if lim[axis] == 0.0:
                continue
            for sign in (1.0, -1.0):
                trial = q.copy()
                trial[axis] = np.clip(
                    trial[axis] + sign * step / scale[axis], -lim[axis], lim[axis]
                )
                val = value(trial)
                if val > best + 1e-12:
                    q, best, moved = trial, val, True
        if not moved:
            step *= 0.5
    return q[:2].copy(), float(q[2]), best


# -- ellipses ---------------------------------------------------------------------------------


def ellipse_perimeter(a: float, b: float, *, check: bool = True) -> float:
    """Exact perimeter of an ellipse with semi-axes ``a`` and ``b``.

    Parameters
    ----------
    a, b : float
        Semi-axis lengths, metres, positive (either may be the larger; ``b = 0`` gives the
        degenerate ``4a``).
    check : bool, optional
        Validate the axes and the result (``False``: positive finite floats, for hot
        paths).

    Returns
    -------
    float
        ``4·a·E(1 − b²/a²)`` for ``a ≥ b``, with ``E(m)`` the complete elliptic integral of
        the second kind in the parameter convention of :func:`scipy.special.ellipe`.

    Raises
    ------
    ValueError
        (``check=True``) non-positive or non-finite axes, or a perimeter that overflows.

    Notes
    -----
    The paper's eq20 approximates this by ``2π√((a² + b²)/2)``, which is exact only for a
    circle and 2.5 % too long at ``b/a = 0.5``, 7.8 % at ``b/a = 0.2``.
    """
    if check:
        a = check_positive(a, "a")
        b = check_positive(b, "b", allow_zero=True)
    major, minor = (a, b) if a >= b else (b, a)
    out = 4.0 * major * float(ellipe(1.0 - (minor / major) ** 2))
    if check and not math.isfinite(out):
        raise ValueError(f"the perimeter of semi-axes a={a:g}, b={b:g} overflows float64")
    return out


def _arc_from_theta(a: float, m: float, t: FloatArray) -> FloatArray:
    """Arc length from θ = 0 to θ = t along the ellipse (a >= b, m = 1 - b²/a²)."""
    out: FloatArray = a * (float(ellipe(m)) - ellipeinc(0.5 * np.pi - t, m))
    return out


@dataclass(frozen=True, eq=False)
class Ellipse3D:
    """A planar ellipse in 3-D space, the parametric curve of eq34.

    ``f_p(θ) = center + a·cos(θ)·u + b·sin(θ)·v``, ``θ ∈ [0, 2π)``.

    Parameters
    ----------
    center : array_like, shape (3,)
        Centre ``c``, metres.
    a, b : float
        Semi-axis lengths along ``u`` and ``v`` (``β_a``, ``β_b``), metres, positive.
        Ellipses returned by this module have ``a >= b``; any positive pair is accepted.
    u, v : array_like, shape (3,)
        Axis directions.  They must be unit and orthogonal within 1e-6; they are stored
        exactly orthonormalised (Gram–Schmidt).
    check : bool, optional, keyword-only
        Validate the arguments (default).  ``check=False`` is for hot paths whose
        arguments are known to be finite float arrays of shape (3,), positive axes and
        near-orthonormal ``u, v`` (they are still orthonormalised); nothing is checked.

    Raises
    ------
    ValueError
        Wrong shapes, non-finite values, non-positive axes, or ``u, v`` not orthonormal.
    """

    center: FloatArray
    a: float
    b: float
    u: FloatArray
    v: FloatArray
    _: KW_ONLY
    check: InitVar[bool] = True

    def __post_init__(self, check: bool) -> None:
        if not check:
            # Gram–Schmidt on plain floats (a hot path: numpy calls on 3-vectors cost more)
            ux, uy, uz = np.asarray(self.u, dtype=np.float64).tolist()
            vx, vy, vz = np.asarray(self.v, dtype=np.float64).tolist()
            nu = math.sqrt(ux * ux + uy * uy + uz * uz)
            ux, uy, uz = ux / nu, uy / nu, uz / nu
            d = vx * ux + vy * uy + vz * uz
            vx, vy, vz = vx - d * ux, vy - d * uy, vz - d * uz
            nv = math.sqrt(vx * vx + vy * vy + vz * vz)
            uu = np.array((ux, uy, uz))
            vv = np.array((vx / nv, vy / nv, vz / nv))
            cc = np.array(self.center, dtype=np.float64)
            for arr in (cc, uu, vv):
                arr.setflags(write=False)
            object.__setattr__(self, "center", cc)
            object.__setattr__(self, "a", float(self.a))
            object.__setattr__(self, "b", float(self.b))
            object.__setattr__(self, "u", uu)
            object.__setattr__(self, "v", vv)
            return
        c = check_vector(self.center, "center", 3).copy()
        a = check_positive(self.a, "a")
        b = check_positive(self.b, "b")
        u = check_vector(self.u, "u", 3).copy()
        v = check_vector(self.v, "v", 3).copy()
        nu = math.sqrt(float(u @ u))
        nv = math.sqrt(float(v @ v))
        if abs(nu - 1.0) > _ORTHO_TOL:
            raise ValueError(f"u must be a unit vector, got norm {nu}")
        if abs(nv - 1.0) > _ORTHO_TOL:
            raise ValueError(f"v must be a unit vector, got norm {nv}")
        if abs(float(u @ v)) > _ORTHO_TOL:
            raise ValueError(f"u and v must be orthogonal, got u·v = {float(u @ v)}")
        u /= nu
        v -= (v @ u) * u
        v /= math.sqrt(float(v @ v))
        for arr in (c, u, v):
            arr.setflags(write=False)
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "v", v)

    @property
    def perimeter(self) -> float:
        """Exact perimeter ``4·a·E(1 − b²/a²)`` (``a`` the larger semi-axis), metres."""
        return ellipse_perimeter(self.a, self.b, check=False)

    @property
    def normal(self) -> FloatArray:
        """Unit normal ``u × v`` of the ellipse's plane, shape (3,)."""
        n = cross3(self.u, self.v)
        out: FloatArray = n / math.sqrt(float(n @ n))
        return out

    def point_at(self, theta: ArrayLike) -> FloatArray:
        """Points of eq34 at the parametric angles ``theta``.

        Parameters
        ----------
        theta : array_like, shape (K,)
            Parametric angles, radians.

        Returns
        -------
        ndarray, shape (K, 3)
            ``center + a·cos θ·u + b·sin θ·v``, metres.
        """
        t = np.atleast_1d(np.asarray(theta, dtype=np.float64))
        if t.ndim != 1 or not np.all(np.isfinite(t)):
            raise ValueError("theta must be a finite 1-D array of angles")
        pts: FloatArray = (
            self.center
            + np.outer(self.a * np.cos(t), self.u)
            + np.outer(self.b * np.sin(t), self.v)
        )
        return pts

    def points(self, n: int = 2000) -> FloatArray:
        """The sampled ellipse ``Υ_e`` of eq36: ``n`` points at ``θ_i = 2π·i/n``.

        Parameters
        ----------
        n : int, optional
            Number of samples (the paper uses 2000), at least 3.

        Returns
        -------
        ndarray, shape (n, 3)
            Points in increasing ``θ`` starting at ``θ = 0`` (the end of the ``u`` axis),
            metres.
        """
        n = check_int(n, "n", minimum=3)
        return self.point_at(np.arange(n) * (2.0 * np.pi / n))

    def distance(self, points: ArrayLike) -> FloatArray:
        """Exact Euclidean distance from each point to the (continuous) ellipse.

        The foot point is found by a 64-point search over ``θ`` followed by safeguarded
        Newton iterations on the squared distance, to machine precision.

        Parameters
        ----------
        points : array_like, shape (N, 3)
            Query points, metres.

        Returns
        -------
        ndarray, shape (N,)
            Distances, metres.
        """
        p = check_points(points, "points")
        basis = np.column_stack([self.u, self.v, self.normal])
        loc = (p - self.center) @ basis
        grid = np.arange(64) * (2.0 * np.pi / 64)
        gx = self.a * np.cos(grid)
        gy = self.b * np.sin(grid)
        out = np.empty(p.shape[0])
        for s in range(0, p.shape[0], 16384):  # (chunk, 64) search blocks
            blk = loc[s : s + 16384]
            d2 = (blk[:, 0:1] - gx) ** 2 + (blk[:, 1:2] - gy) ** 2
            t = grid[np.argmin(d2, axis=1)]
            t = _foot_newton(blk[:, 0], blk[:, 1], self.a, self.b, t, 30)
            ex = self.a * np.cos(t)
            ey = self.b * np.sin(t)
            dist = np.sqrt((blk[:, 0] - ex) ** 2 + (blk[:, 1] - ey) ** 2 + blk[:, 2] ** 2)
            out[s : s + 16384] = np.minimum(dist, np.sqrt(d2.min(axis=1) + blk[:, 2] ** 2))
        return out

    def arc_length(self, theta: ArrayLike, *, check: bool = True) -> FloatArray:
        """Arc length along the ellipse from ``θ = 0`` to each ``theta`` (increasing θ).

        Parameters
        ----------
        theta : array_like, shape (K,)
            Parametric angles of eq34, radians (any real value; beyond ``2π`` the length
            keeps growing by the perimeter per turn).
        check : bool, optional
            Validate ``theta`` (``False``: a finite float array, for hot paths).

        Returns
        -------
        ndarray, shape (K,)
            ``∫_0^θ |f_p'(t)| dt``, metres (the incomplete elliptic integral, exact).
        """
        if check:
            t = np.atleast_1d(np.asarray(theta, dtype=np.float64))
            if t.ndim != 1 or not np.all(np.isfinite(t)):
                raise ValueError("theta must be a finite 1-D array of angles")
        else:
            t = np.atleast_1d(np.asarray(theta, dtype=np.float64))
        a, b = self.a, self.b
        if a >= b:
            out: FloatArray = _arc_from_theta(a, 1.0 - (b / a) ** 2, t)
            return out
        # the same curve with the axes swapped: u' = v, v' = -u, θ' = θ - π/2
        m = 1.0 - (a / b) ** 2
        quarter = b * float(ellipe(m))
        out = _arc_from_theta(b, m, t - 0.5 * np.pi) + quarter
        return out

    def equal_arc_points(
        self, n: int, *, start: float = 0.0, reverse: bool = False, check: bool = True
    ) -> FloatArray:
        """``n`` points equally spaced in arc length: the one equal-arc sampler.

        Point ``i`` sits at arc length ``start + i·L/n`` from ``θ = 0`` (``start − i·L/n``
        with ``reverse``), ``L`` the perimeter.  Both :func:`soibag.stable_projection.
        project_stable` (its ``spacing="arc"`` output) and the planner's on-manifold
        interpolation place keypoints with it, so a rim the planner builds is one the
        projection returns unchanged.  Arc length is inverted with a midpoint-rule table
        on 128 angles and one Newton step on the exact incomplete elliptic integral
        (spacing error below 1e-7 of the perimeter, 1e-10 for ``b/a ≥ 0.7``).

        Parameters
        ----------
        n : int
            Number of points, at least 1.
        start : float, optional
            Arc position of point 0 from ``θ = 0``, metres (any real value).
        reverse : bool, optional
            Run against increasing ``θ`` (clockwise about :attr:`normal`).
        check : bool, optional
            Validate ``n`` and ``start`` (``False``: trusted, for hot paths).

        Returns
        -------
        ndarray, shape (n, 3)
            The points, metres.
        """
        if check:
            n = check_int(n, "n", minimum=1)
            start = check_finite_scalar(start, "start")
        if self.b > self.a:
            swapped = Ellipse3D(self.center, self.b, self.a, self.v, -self.u, check=False)
            return swapped.equal_arc_points(
                n, start=start - 0.25 * self.perimeter, reverse=reverse, check=False
            )
        m = 1.0 - (self.b / self.a) ** 2
        e_m = float(ellipe(m))
        length = 4.0 * self.a * e_m
        step = -length / n if reverse else length / n
        return self._sample_arc(np.mod(start + np.arange(n) * step, length), m, e_m)

    def equal_arc_keypoints(self, theta: ArrayLike, *, check: bool = True) -> FloatArray:
        """Equal-arc points matched to keypoints at parametric angles ``theta``.

        ``n = len(theta)`` points of :meth:`equal_arc_points`, running in the direction
        the angles run (the sign of their summed wrapped differences) with the common arc
        offset the circular mean of each angle's arc position minus its slot ``i·L/n``:
        how ``project_stable`` places its output keypoints (``spacing="arc"``).

        Parameters
        ----------
        theta : array_like, shape (n,)
            Parametric angles of the keypoints' foot points, radians, in ring order.
        check : bool, optional
            Validate ``theta`` (``False``: a finite 1-D float array, for hot paths).

        Returns
        -------
        ndarray, shape (n, 3)
            The points, metres.
        """
        if check:
            t_foot = np.atleast_1d(np.asarray(theta, dtype=np.float64))
            if t_foot.ndim != 1 or t_foot.size == 0 or not np.all(np.isfinite(t_foot)):
                raise ValueError("theta must be a finite, non-empty 1-D array of angles")
        else:
            t_foot = theta  # type: ignore[assignment]
        if self.b > self.a:
            swapped = Ellipse3D(self.center, self.b, self.a, self.v, -self.u, check=False)
            return swapped.equal_arc_keypoints(t_foot - 0.5 * np.pi, check=False)
        n = t_foot.shape[0]
        a = self.a
        m = 1.0 - (self.b / a) ** 2
        e_m = float(ellipe(m))
        length = 4.0 * a * e_m
        # direction: the sign of the summed wrapped differences (each in [-π, π))
        wrapped = np.empty(n)
        np.subtract(t_foot[1:], t_foot[:-1], out=wrapped[1:])
        wrapped[0] = t_foot[0] - t_foot[-1]
        wrapped += math.pi
        np.remainder(wrapped, 2.0 * math.pi, out=wrapped)
        forward = float(np.add.reduce(wrapped)) >= math.pi * n
        # the circular mean of each foot point's arc position s_i = a·E(m) − a·E(π/2 − θ_i
        # | m) minus its slot i·L/n, as an angle on the perimeter (a turn is L)
        slot_angle = np.arange(n) * ((2.0 if forward else -2.0) * math.pi / n)
        phase = ellipeinc(0.5 * math.pi - t_foot, m)
        phase *= -0.5 * math.pi / e_m
        phase -= slot_angle
        mean = complex(np.add.reduce(np.exp(1j * phase)))
        s0 = (math.atan2(mean.imag, mean.real) / (2.0 * math.pi) + 0.25) * length
        slots = slot_angle * (length / (2.0 * math.pi))
        slots += s0
        np.remainder(slots, length, out=slots)
        return self._sample_arc(slots, m, e_m)

    def _sample_arc(self, s_mod: FloatArray, m: float, e_m: float) -> FloatArray:
        """Points at arc positions ``s_mod`` in ``[0, L)`` (``a >= b``, ``m = 1 − b²/a²``,
        ``e_m = E(m)``, ``L = 4·a·E(m)``).

        The arc length is inverted on the midpoint-rule table of 128 angles, then refined
        by one Newton step on the exact arc length ``s(θ) = a·E(m) − a·E(π/2 − θ | m)``,
        whose derivative is the speed ``√(b² + (a² − b²)·sin²θ)``.
        """
        a, b = self.a, self.b
        d = math.sqrt((a - b) * (a + b))
        cum = np.empty(_TABLE_T.shape[0])
        cum[0] = 0.0
        np.add.accumulate(np.hypot(b, d * _TABLE_MID_SIN), out=cum[1:])
        theta = np.interp(s_mod * (float(cum[-1]) / (4.0 * a * e_m)), cum, _TABLE_T)
        resid = ellipeinc(0.5 * math.pi - theta, m)
        resid *= -a
        resid -= s_mod - a * e_m
        resid /= np.hypot(b, d * np.sin(theta))
        theta -= resid
        cs = np.empty((s_mod.shape[0], 2))
        np.cos(theta, out=cs[:, 0])
        np.sin(theta, out=cs[:, 1])
        (ux, uy, uz), (vx, vy, vz) = self.u.tolist(), self.v.tolist()
        out: FloatArray = cs @ np.array(((a * ux, a * uy, a * uz), (b * vx, b * vy, b * vz)))
        out += self.center
        return out

    def __repr__(self) -> str:
        return (
            f"Ellipse3D(center={self.center.tolist()}, a={self.a}, b={self.b}, "
            f"u={self.u.tolist()}, v={self.v.tolist()})"
        )


def _foot_newton(
    px: FloatArray, py: FloatArray, a: float, b: float, t: FloatArray, iters: int
) -> FloatArray:
    """Newton iterations for the foot parameters of planar points on the ellipse (a, b).

    Minimises ``g(t) = ½|(px, py) − (a cos t, b sin t)|²``; the curvature is floored at a
    tenth of ``|e'(t)|²`` so that every step is taken in the descent direction.
    """
    for _ in range(iters):
        ct = np.cos(t)
        st = np.sin(t)
        dx = px - a * ct
        dy = py - b * st
        sp2 = (a * st) ** 2 + (b * ct) ** 2
        g1 = dx * a * st - dy * b * ct
        g2 = sp2 + dx * a * ct + dy * b * st
        step = g1 / np.maximum(g2, 0.1 * sp2)
        t = t - step
        if iters > 1 and float(np.abs(step).max()) < 1e-13:
            break
    return t


def nearest_both(
    p: ArrayLike, q: ArrayLike, *, check: bool = True
) -> tuple[FloatArray, FloatArray]:
    """Exact nearest-neighbour distances ``p → q`` and ``q → p`` (the Chamfer pairings).

    Parameters
    ----------
    p : array_like, shape (N, D)
        First point set (``D = 3`` for the library's points), metres.
    q : array_like, shape (M, D)
        Second point set, metres.
    check : bool, optional
        Validate both sets (``False``: finite float arrays of the shapes above).

    Returns
    -------
    d_pq : ndarray, shape (N,)
        Distance from each point of ``p`` to its nearest point of ``q``, metres.
    d_qp : ndarray, shape (M,)
        Distance from each point of ``q`` to its nearest point of ``p``, metres.

    Notes
    -----
    Up to 2^16 point pairs: one ``(N, M)`` matrix of squared distances accumulated one
    coordinate at a time (exact differences, no ``(N, M, 3)`` array), whose row and
    column minima give both directions.  Beyond: a k-d tree on each set.
    """
    if check:
        p = check_points(p, "p", dim=None)
        q = check_points(q, "q", dim=None)
        if p.shape[1] != q.shape[1]:
            raise ValueError(f"p and q must have the same dimension, got {p.shape} and {q.shape}")
    p = np.asarray(p)
    q = np.asarray(q)
    n, m = p.shape[0], q.shape[0]
    if n * m > _BRUTE_PAIRS:
        d_pq, _ = cKDTree(q, balanced_tree=False, compact_nodes=False).query(p)
        d_qp, _ = cKDTree(p, balanced_tree=False, compact_nodes=False).query(q)
        return np.asarray(d_pq, dtype=np.float64), np.asarray(d_qp, dtype=np.float64)
    d2 = np.subtract.outer(p[:, 0], q[:, 0])
    d2 *= d2
    for k in range(1, p.shape[1]):
        t = np.subtract.outer(p[:, k], q[:, k])
        t *= t
        d2 += t
    return np.sqrt(d2.min(axis=1)), np.sqrt(d2.min(axis=0))


# -- boxes ------------------------------------------------------------------------------------


def box_signed_distance_and_normal(
    points: FloatArray, center: FloatArray, size: FloatArray, rotation: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Exact signed distance to an oriented box and its outward unit gradient.

    A hot-path function (the simulator's contact model): arguments are not validated;
    :meth:`Box.signed_distance` is the checked form.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Query points, metres.
    center : ndarray, shape (3,)
        Box centre, metres.
    size : ndarray, shape (3,)
        Full edge lengths along the box's own axes, metres.
    rotation : ndarray, shape (3, 3)
        Columns are the box's axes in the world frame.

    Returns
    -------
    d : ndarray, shape (N,)
        Signed distance, metres (> 0 outside, < 0 inside).
    n : ndarray, shape (N, 3)
        Unit outward normal (gradient of ``d``) in the world frame; inside, the normal of
        the nearest face.
    """
    half = 0.5 * size
    q = (points - center) @ rotation  # box coordinates
    a = np.abs(q) - half
    outside = np.maximum(a, 0.0)
    dist_out = np.linalg.norm(outside, axis=1)
    inner = np.max(a, axis=1)
    inside = inner <= 0.0
    d = np.where(inside, inner, dist_out)
    n_local = np.where(
        inside[:, None],
        np.eye(3)[np.argmax(a, axis=1)] * np.sign(q + (q == 0.0)),
        outside * np.sign(q) / np.maximum(dist_out, 1e-300)[:, None],
    )
    return d, n_local @ rotation.T


@dataclass(frozen=True, eq=False)
class Box:
    """An oriented box (an obstacle of the scene, a gripper of the camera).

    Parameters
    ----------
    center : array_like, shape (3,)
        Centre in the world, metres.
    size : array_like, shape (3,)
        Full edge lengths along the box's own axes, metres (all positive).
    rotation : array_like, shape (3, 3), optional
        Columns are the box's axes in world coordinates (a proper rotation); identity by
        default (axis-aligned).
    """

    center: FloatArray
    size: FloatArray
    rotation: FloatArray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        c = check_vector(self.center, "center", 3).copy()
        s = check_vector(self.size, "size", 3).copy()
        if np.any(s <= 0.0):
            raise ValueError(f"size must be positive along every axis, got {s.tolist()}")
        r = check_rotation(self.rotation, "rotation")
        for arr in (c, s, r):
            arr.setflags(write=False)
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "size", s)
        object.__setattr__(self, "rotation", r)

    @property
    def corners(self) -> FloatArray:
        """The eight corners in world coordinates, shape (8, 3), metres (order of
        :data:`BOX_UNIT_CORNERS`)."""
        out: FloatArray = (BOX_UNIT_CORNERS * self.size) @ self.rotation.T + self.center
        return out

    @property
    def edges(self) -> FloatArray:
        """The twelve edges as end-point pairs, shape (12, 2, 3), metres."""
        out: FloatArray = self.corners[BOX_EDGES]
        return out

    @property
    def triangles(self) -> FloatArray:
        """The twelve outward-wound surface triangles, shape (12, 3, 3), metres."""
        out: FloatArray = self.corners[BOX_TRIANGLES]
        return out

    @property
    def aabb(self) -> FloatArray:
        """World axis-aligned bounds ``[[min], [max]]``, shape (2, 3), metres."""
        c = self.corners
        return np.stack([c.min(axis=0), c.max(axis=0)])

    def contains(self, points: ArrayLike) -> BoolArray:
        """Whether each point lies in the closed box, shape (N,).

        Parameters
        ----------
        points : array_like, shape (N, 3)
            Query points, metres.
        """
        p = check_array(points, "points", shape=(None, 3))
        local = (p - self.center) @ self.rotation
        inside: BoolArray = np.all(np.abs(local) <= 0.5 * self.size, axis=1)
        return inside

    def signed_distance(self, points: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Exact signed distance of each point to the box and its outward normal.

        Parameters
        ----------
        points : array_like, shape (N, 3)
            Query points, metres.

        Returns
        -------
        d : ndarray, shape (N,)
            Signed distance, metres (> 0 outside).
        n : ndarray, shape (N, 3)
            Unit outward normal (the gradient of ``d``).
        """
        p = check_points(points, "points")
        return box_signed_distance_and_normal(p, self.center, self.size, self.rotation)

    def segments_intersect(self, p0: ArrayLike, p1: ArrayLike, *, check: bool = True) -> BoolArray:
        """Exact segment–box test by the slab method (closed box, closed segments).

        Parameters
        ----------
        p0, p1 : array_like, shape (S, 3)
            Segment end points, metres.
        check : bool, optional
            Validate the end points (``False``: finite float arrays of that shape).

        Returns
        -------
        ndarray of bool, shape (S,)
            Whether each segment meets the box.
        """
        if check:
            a = check_array(p0, "p0", shape=(None, 3))
            b = check_array(p1, "p1", shape=(a.shape[0], 3))
        else:
            a, b = np.asarray(p0), np.asarray(p1)
        q0 = (a - self.center) @ self.rotation
        d = (b - a) @ self.rotation
        h = 0.5 * self.size
        parallel = np.abs(d) < 1e-300
        inside_slab = np.abs(q0) <= h
        safe = np.where(parallel, 1.0, d)
        t1 = (-h - q0) / safe
        t2 = (h - q0) / safe
        lo = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2))
        hi = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2))
        tmin = np.maximum(lo.max(axis=1), 0.0)
        tmax = np.minimum(hi.min(axis=1), 1.0)
        out: BoolArray = tmin <= tmax
        return out
