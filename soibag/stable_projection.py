"""Projection of a rim shape onto the stable manifold of planar ellipses (paper Sec. IV-C).

The paper's ``ProjectStableConfig`` (eq40) replaces a sampled or observed rim ``x_t`` by the
3-D ellipse of eq34 that is closest to it in the Chamfer distance (the cost ``J2`` of eq35),
under constraint C4 (eq39: the ellipse's perimeter within a factor ``1 ± λ4`` of the bag
rim's perimeter ``ω``) and constraint C5 (the ellipse centre within ``λ5`` of the centroid
of ``x_t``).  This module provides

* :class:`~soibag.geometry.Ellipse3D` — the ellipse of eq34 (defined in
  :mod:`soibag.geometry`, re-exported here);
* :func:`chamfer_distance` — the (unsquared) Chamfer distance used in eq35;
* :func:`projection_cost` — ``J2`` of eq35 exactly as the paper evaluates it (eq36);
* :func:`fit_ellipse3d` — a closed-form ellipse fit used as the start of the projection;
* :func:`project_stable` — the projection itself, a fast solver of eq40 / eq35 under C4, C5;
* :func:`fit_ellipse_arcs` — the same parameterisation (perimeter held at ``ω``) fitted to
  points seen on part of a rim by the one-sided Chamfer distance points→curve, optionally
  with a saddle (a rim hanging from two grasps): the completion of a partly hidden first
  frame (:func:`soibag.spr_gmm.complete_ring`).

How :func:`project_stable` differs from the paper's formulation
--------------------------------------------------------------
The paper optimises the eleven raw parameters ``(c, β_a, β_b, u, v)`` with the perimeter
``χ`` of a 2000-point polygon and the orthonormality of ``u, v`` as constraints.  Here the
constraints hold by construction at every iterate:

* orientation is a rotation ``R = [u, v, n]`` updated multiplicatively, so ``u, v`` stay
  orthonormal;
* the shape is the log axis ratio ``η`` (``a = k·e^η``, ``b = k·e^-η``) and the size the
  log perimeter ratio ``ζ = ln(χ/ω)``: the scale ``k`` follows from the exact perimeter
  ``4·a·E(1 − b²/a²) = ω·e^ζ``, and ``ζ`` is clipped into the C4 band (shrunk by a
  relative 1e-6, so that the paper's 2000-point polygon perimeter is inside it too) with
  an active-set rule at its bounds;
* the centre is moved radially into the open ball of radius ``λ5`` about the centroid
  after each step (C5).

The Chamfer distance is minimised over these eight parameters by a damped Gauss–Newton
method for sums of distances: the exact gradient (envelope theorem for the nearest-point
and foot-point pairings), and as curvature ``Σ w·Jᵀ(I − (1 − β)·u uᵀ)J`` with
``w = 1/‖r‖`` minus the foot points' sliding along their tangents (``β = 0.3`` keeps part
of the IRLS majoriser along each residual).  The Jacobians are analytic and linear in each
point's frame coordinates, so the whole system comes from one weighted product of the
points' rows with themselves.  Marquardt damping with step rejection handles the kinks
of the Chamfer distance (pairings that switch).  Convergence is linear (the optimum
usually passes through a keypoint, a kink of ``‖r_i‖``), so each iteration first solves
with the last step's factored matrix (a chord step) and builds a new matrix only when
that step fails; the solver stops when the model's predicted decrease, the last step's
decrease, or the decrease still to come at the observed rate (``d_k·r/(1 − r)``,
``r = d_k/d_{k−1}``) is below ``tol`` (the last two for steps on a new matrix).  The start
is the closed-form fit on the least-squares plane.  The cost it minimises is ``CD²`` with
the keypoint→ellipse term exact (each keypoint's foot point on the continuous ellipse,
refined by a Newton step per iteration) and the ellipse→keypoint term on ``n_samples``
points equally spaced in ``θ`` (eq36 with fewer points; the benchmark scores every answer
with the paper's 2000, :func:`projection_cost`).  Timings against the paper's SLSQP are
in ``soibag bench kernels --only project_stable``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dgesv as _dgesv
from scipy.linalg.lapack import dgetrs as _dgetrs
from scipy.linalg.lapack import dsyevd as _dsyevd
from scipy.special import ellipe, ellipk

from soibag._format import summary_repr
from soibag._validate import (
    BAG_LENGTH_RANGE,
    check_int,
    check_points,
    check_positive,
    check_ring,
    check_weights,
    warn_length_scale,
)
from soibag.frames import resample_ring, rotvec_rows
from soibag.geometry import (
    COLLINEAR_RTOL,
    Ellipse3D,
    ellipse_perimeter,
    nearest_both,
)

__all__ = [
    "ARC_FIT_SCALE",
    "SADDLE_GAIN",
    "ArcFit",
    "Ellipse3D",
    "StableProjection",
    "chamfer_distance",
    "fit_ellipse3d",
    "fit_ellipse_arcs",
    "project_stable",
    "projection_cost",
]

_LOG = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

# Largest |log axis ratio| the projection explores: b/a >= exp(-2*_ETA_MAX) ~ 1e-3.
_ETA_MAX = 3.5
# Share of the IRLS majoriser kept along each residual's direction (see _Problem.system).
_BETA = 0.3
# Consecutive rejected (damped) steps after which the solver stops.
_MAX_REJECT = 4
# Largest factor between 2π·(RMS radius of x) and the perimeter (~1 for any ellipse)
# before the rim and the perimeter count as given in different units.
_SIZE_RATIO_MAX = 10.0
_LENGTH_LO, _LENGTH_HI = BAG_LENGTH_RANGE


def _perimeter_exact(a: float, b: float) -> float:
    """Exact perimeter ``4·a·E(1 − b²/a²)`` (unchecked: the solver's hot path)."""
    return ellipse_perimeter(a, b, check=False)


def chamfer_distance(p: ArrayLike, q: ArrayLike) -> float:
    """Chamfer distance between two point sets, as used in eq35 (unsquared).

    ``CD(P, Q) = mean_{p∈P} min_{q∈Q} ‖p − q‖ + mean_{q∈Q} min_{p∈P} ‖q − p‖``.

    Parameters
    ----------
    p : array_like, shape (N, 3)
        First point set, metres.
    q : array_like, shape (M, 3)
        Second point set, metres.

    Returns
    -------
    float
        The Chamfer distance, metres.  Exact: up to 2^16 point pairs by brute force on
        one ``(N, M)`` matrix (no ``(N, M, 3)`` array), beyond with k-d trees
        (``scipy.spatial.cKDTree``).

    Raises
    ------
    ValueError
        Empty sets, wrong shapes or non-finite values.
    """
    pa = check_points(p, "p")
    qa = check_points(q, "q")
    d_pq, d_qp = nearest_both(pa, qa, check=False)
    return float(d_pq.mean() + d_qp.mean())


def projection_cost(ellipse: Ellipse3D, x: ArrayLike, *, n_samples: int = 2000) -> float:
    """The paper's cost ``J2 = CD(Υ_e, x)²`` of eq35 with ``Υ_e`` sampled as in eq36.

    Parameters
    ----------
    ellipse : Ellipse3D
        The candidate ellipse.
    x : array_like, shape (n_x, 3)
        Rim keypoints, metres.
    n_samples : int, optional
        Number of points of ``Υ_e`` at equal steps of ``θ`` (2000 in the paper).

    Returns
    -------
    float
        ``J2``, square metres.
    """
    if not isinstance(ellipse, Ellipse3D):
        raise TypeError(f"ellipse must be an Ellipse3D, got {type(ellipse).__name__}")
    xa = check_points(x, "x")
    n = check_int(n_samples, "n_samples", minimum=3)
    return chamfer_distance(ellipse.points(n), xa) ** 2


@dataclass(slots=True)
class _Plane:
    """The least-squares plane of a point set, oriented by the points' winding."""

    centroid: FloatArray  # (3,)
    centroid_list: list[float]  # the same, as floats
    centred: FloatArray  # (N, 3) the points minus their centroid
    e1: list[float]  # major principal direction
    e2: list[float]  # in-plane, with e1 × e2 = n following the winding
    n: list[float]  # unit normal
    xy: FloatArray  # (N, 2) centred points in (e1, e2) coordinates
    rms: float  # RMS distance of the points from their centroid, metres


def _plane(pts: FloatArray, name: str) -> _Plane:
    """Least-squares plane of ``pts``; ValueError when they are collinear or coincident.

    The principal axes come from the 3×3 scatter matrix (a fraction of the cost of an SVD
    of the points); when its second eigenvalue is within 1e-10 of the first, rounding in
    the squared singular values could decide, and the SVD of the centred points does.
    """
    npts = pts.shape[0]
    centroid = np.add.reduce(pts, axis=0)
    centroid *= 1.0 / npts
    centred = pts - centroid
    scatter = centred.T @ centred
    # LAPACK syevd straight (ascending eigenvalues), without np.linalg's ~6 µs wrapper
    lam, vec, info = _dsyevd(scatter)
    if info != 0:
        lam, vec = np.linalg.eigh(scatter)
    l0, l1, l2 = lam.tolist()
    if l2 > 0.0 and l1 > 1e-10 * l2:
        basis = vec[:, 2:0:-1]  # (3, 2): e1, e2
    else:
        _, s, vt = np.linalg.svd(centred, full_matrices=False)
        if s[0] == 0.0 or s[1] <= COLLINEAR_RTOL * s[0]:
            raise ValueError(f"{name} is degenerate: the points are collinear or coincident")
        basis = vt[0:2].T
        l0, l1, l2 = 0.0, float(s[1]) ** 2, float(s[0]) ** 2
    rms = math.sqrt(max(l0 + l1 + l2, 0.0) / npts)
    (e1x, e2x), (e1y, e2y), (e1z, e2z) = basis.tolist()
    xy = centred @ basis
    x_, y_ = xy[:, 0], xy[:, 1]
    # twice the signed area of the ring in (e1, e2): its winding about e1 × e2
    area = float(x_[:-1] @ y_[1:] - y_[:-1] @ x_[1:]) + float(x_[-1] * y_[0] - y_[-1] * x_[0])
    if area < 0.0:
        e2x, e2y, e2z = -e2x, -e2y, -e2z
        xy[:, 1] *= -1.0
    n = [e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x]
    return _Plane(
        centroid, centroid.tolist(), centred, [e1x, e1y, e1z], [e2x, e2y, e2z], n, xy, rms
    )


_Conic = tuple[float, float, float, float, float, float]


def _conic_from_scatter(sc: list[list[float]], scale: float) -> _Conic | None:
    """The 3×3 algebra of the Halir–Flusser fit, from the design's 6×6 scatter matrix.

    ``sc`` is the scatter matrix as nested lists; ``scale`` the RMS radius the design was
    scaled by.  Returns ``(x0, y0, a, b, dx, dy)`` — the centre, the semi-axes with
    ``a >= b`` and the major axis direction — or None when the fit degenerates.  Plain
    floats: at 3×3, Python arithmetic is cheaper than numpy calls.

    ``S3⁻¹`` is the adjugate inverse; the 3×3 eigenproblem of the constraint-reduced
    matrix, whose eigenvalues are real, is solved in closed form (the roots of the
    characteristic cubic by the trigonometric method, each eigenvector the largest cross
    product of two rows of ``M − λI``; ~10× cheaper than LAPACK here).
    """
    # S3⁻¹ (symmetric positive definite 3×3, adjugate)
    sa, sb, sc_, sd, se, sf = sc[3][3], sc[3][4], sc[3][5], sc[4][4], sc[4][5], sc[5][5]
    c00, c01, c02 = sd * sf - se * se, sc_ * se - sb * sf, sb * se - sc_ * sd
    det3 = sa * c00 + sb * c01 + sc_ * c02
    if not det3 > 0.0 or not math.isfinite(det3):
        return None
    rd = 1.0 / det3
    c11, c12, c22 = sa * sf - sc_ * sc_, sb * sc_ - sa * se, sa * sd - sb * sb
    p0, p1, p2 = c00 * rd, c01 * rd, c02 * rd
    q0, q1, q2 = c01 * rd, c11 * rd, c12 * rd
    r0, r1, r2 = c02 * rd, c12 * rd, c22 * rd
    # T = −S3⁻¹ S2ᵀ (row j of S2 is the quadratic monomial j against x, y, 1)
    u00, u01, u02 = sc[0][3], sc[0][4], sc[0][5]
    u10, u11, u12 = sc[1][3], sc[1][4], sc[1][5]
    u20, u21, u22 = sc[2][3], sc[2][4], sc[2][5]
    t00 = -(p0 * u00 + p1 * u01 + p2 * u02)
    t01 = -(p0 * u10 + p1 * u11 + p2 * u12)
    t02 = -(p0 * u20 + p1 * u21 + p2 * u22)
    t10 = -(q0 * u00 + q1 * u01 + q2 * u02)
    t11 = -(q0 * u10 + q1 * u11 + q2 * u12)
    t12 = -(q0 * u20 + q1 * u21 + q2 * u22)
    t20 = -(r0 * u00 + r1 * u01 + r2 * u02)
    t21 = -(r0 * u10 + r1 * u11 + r2 * u12)
    t22 = -(r0 * u20 + r1 * u21 + r2 * u22)
    # M = S1 + S2 T (row i against monomial i), then the reduced matrix [M₂/2; −M₁; M₀/2]
    m0 = (
        sc[0][0] + u00 * t00 + u01 * t10 + u02 * t20,
        sc[0][1] + u00 * t01 + u01 * t11 + u02 * t21,
        sc[0][2] + u00 * t02 + u01 * t12 + u02 * t22,
    )
    m1 = (
        sc[1][0] + u10 * t00 + u11 * t10 + u12 * t20,
        sc[1][1] + u10 * t01 + u11 * t11 + u12 * t21,
        sc[1][2] + u10 * t02 + u11 * t12 + u12 * t22,
    )
    m2 = (
        sc[2][0] + u20 * t00 + u21 * t10 + u22 * t20,
        sc[2][1] + u20 * t01 + u21 * t11 + u22 * t21,
        sc[2][2] + u20 * t02 + u21 * t12 + u22 * t22,
    )
    e00, e01, e02 = 0.5 * m2[0], 0.5 * m2[1], 0.5 * m2[2]
    e10, e11, e12 = -m1[0], -m1[1], -m1[2]
    e20, e21, e22 = 0.5 * m0[0], 0.5 * m0[1], 0.5 * m0[2]
    for v in (e00, e01, e02, e10, e11, e12, e20, e21, e22):
        if not math.isfinite(v):
            return None
    # the eigenvalues: λ³ + bλ² + cλ + d = 0 with b = -tr, c = minors, d = -det
    tr = e00 + e11 + e22
    minors = (e00 * e11 - e01 * e10) + (e00 * e22 - e02 * e20) + (e11 * e22 - e12 * e21)
    det = (
        e00 * (e11 * e22 - e12 * e21)
        - e01 * (e10 * e22 - e12 * e20)
        + e02 * (e10 * e21 - e11 * e20)
    )
    b, c, d = -tr, minors, -det
    p = c - b * b / 3.0
    q = 2.0 * b**3 / 27.0 - b * c / 3.0 + d
    if p >= 0.0:  # a triple root (or rounding): p ≈ 0
        root = -b / 3.0 + math.copysign(abs(q) ** (1.0 / 3.0), -q)
        roots = (root, root, root)
    else:
        r = 2.0 * math.sqrt(-p / 3.0)
        arg = 3.0 * q / (p * r)
        phi = math.acos(max(-1.0, min(1.0, arg))) / 3.0
        roots = (
            r * math.cos(phi) - b / 3.0,
            r * math.cos(phi - 2.0 * math.pi / 3.0) - b / 3.0,
            r * math.cos(phi - 2.0 * math.pi * 2.0 / 3.0) - b / 3.0,
        )
    # the elliptic eigenvector (4AC − B² > 0) of the smallest |λ|
    found = False
    ca = cb = cc = 0.0
    pick_lam = math.inf
    for lam in roots:
        a0, a1, a2 = e00 - lam, e01, e02
        b0, b1, b2 = e10, e11 - lam, e12
        g0, g1, g2 = e20, e21, e22 - lam
        best0 = best1 = best2 = 0.0
        best_n = -1.0
        for k in range(3):
            if k == 0:
                x0, x1, x2, y0, y1, y2 = a0, a1, a2, b0, b1, b2
            elif k == 1:
                x0, x1, x2, y0, y1, y2 = a0, a1, a2, g0, g1, g2
            else:
                x0, x1, x2, y0, y1, y2 = b0, b1, b2, g0, g1, g2
            w0, w1, w2 = x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0
            nw = w0 * w0 + w1 * w1 + w2 * w2
            if nw > best_n:
                best0, best1, best2, best_n = w0, w1, w2, nw
        if best_n > 0.0:
            sn = 1.0 / math.sqrt(best_n)
            v0, v1, v2 = best0 * sn, best1 * sn, best2 * sn
            if 4.0 * v0 * v2 - v1**2 > 0.0 and abs(lam) < pick_lam:
                ca, cb, cc, pick_lam, found = v0, v1, v2, abs(lam), True
    if not found:
        return None
    cd = t00 * ca + t01 * cb + t02 * cc
    ce = t10 * ca + t11 * cb + t12 * cc
    cf = t20 * ca + t21 * cb + t22 * cc
    if ca + cc < 0.0:  # make the quadratic form positive definite
        ca, cb, cc, cd, ce, cf = -ca, -cb, -cc, -cd, -ce, -cf
    det2 = 4.0 * ca * cc - cb * cb
    if det2 <= 0.0:
        return None
    x0 = (cb * ce - 2.0 * cc * cd) / det2
    y0 = (cb * cd - 2.0 * ca * ce) / det2
    f_c = ca * x0 * x0 + cb * x0 * y0 + cc * y0 * y0 + cd * x0 + ce * y0 + cf
    # eigenvalues of [[A, B/2], [B/2, C]]
    half = 0.5 * (ca + cc)
    rad = math.hypot(0.5 * (ca - cc), 0.5 * cb)
    lam_small, lam_big = half - rad, half + rad
    if lam_small <= 0.0 or f_c >= 0.0:
        return None
    a = math.sqrt(-f_c / lam_small)
    b = math.sqrt(-f_c / lam_big)
    # eigenvector of the smaller eigenvalue: the major axis direction (the longer of the
    # two null vectors of Q - λI; any direction for a circle)
    v1x, v1y = 0.5 * cb, lam_small - ca
    v2x, v2y = lam_small - cc, 0.5 * cb
    vx, vy = (v1x, v1y) if math.hypot(v1x, v1y) >= math.hypot(v2x, v2y) else (v2x, v2y)
    if vx == 0.0 and vy == 0.0:
        vx, vy = 1.0, 0.0
    nv = math.hypot(vx, vy)
    return scale * x0, scale * y0, scale * a, scale * b, vx / nv, vy / nv


def _fit_conic_2d(xy: FloatArray) -> _Conic | None:
    """Halir–Flusser direct least-squares ellipse fit of planar points.

    Returns ``(x0, y0, a, b, dx, dy)`` — the centre, the semi-axes with ``a >= b`` and
    the major axis direction — or ``None`` when the fit degenerates (no real ellipse).
    After one scatter matrix of the design, everything is 3×3 algebra on floats
    (:func:`_conic_from_scatter`).  ``xy`` must be centred (as :func:`_plane` gives
    them): the fit works on ``xy`` scaled to unit RMS radius about the origin.
    """
    npts = xy.shape[0]
    ms = float(np.vdot(xy, xy)) / npts  # mean square radius (about the centroid)
    if not ms > 0.0:
        return None
    scale = math.sqrt(ms)
    design = np.empty((npts, 6))
    z = design[:, 3:5]
    np.multiply(xy, 1.0 / scale, out=z)
    design[:, 5] = 1.0
    np.multiply(z, z[:, 0:1], out=design[:, 0:2])  # x², x·y
    np.multiply(z[:, 1], z[:, 1], out=design[:, 2])  # y²
    return _conic_from_scatter((design.T @ design).tolist(), scale)


def fit_ellipse3d(points: ArrayLike) -> Ellipse3D:
    """Closed-form ellipse fit of 3-D points: least-squares plane, then a direct fit.

    The plane is the total-least-squares plane of the points (smallest singular vector of
    the centred points); the points are projected into it and fitted by the direct
    least-squares ellipse fit of Fitzgibbon et al. in the numerically stable form of Halir
    and Flusser (on coordinates centred and scaled to unit RMS radius).  It is exact for
    points on an ellipse and is the start of :func:`project_stable` (eq34 parameters).

    Parameters
    ----------
    points : array_like, shape (N, 3)
        At least five points, metres.  Their order only sets the sign of the normal: if
        they run around the ellipse, ``u × v`` follows them by the right-hand rule.

    Returns
    -------
    Ellipse3D
        With ``a >= b``.

    Raises
    ------
    ValueError
        Fewer than five points, non-finite values, collinear/coincident points, or points
        whose best conic is not an ellipse.
    """
    p = check_points(points, "points", min_points=5)
    fit = _fit_raw(_plane(p, "points"))
    if fit is None:
        raise ValueError("points are not fitted by an ellipse (the best conic is not one)")
    c, rot, a, b = fit
    (ux, vx, _), (uy, vy, _), (uz, vz, _) = rot
    return Ellipse3D(np.array(c), a, b, np.array([ux, uy, uz]), np.array([vx, vy, vz]))


#: An evaluated start: centre, rotation rows, η, ζ and the evaluation.
_Start = tuple[list[float], list[list[float]], float, float, "_Eval"]
#: A start of the solver: centre (3 floats), rotation ``R = [u, v, n]`` as rows of floats,
#: semi-axes ``a, b``.
_Raw = tuple[list[float], list[list[float]], float, float]


def _start_from_axes(
    plane: _Plane, cx: float, cy: float, dx: float, dy: float
) -> tuple[list[float], list[list[float]]]:
    """Centre and rotation rows ``R = [u, v, n]`` of an ellipse in the plane's coordinates.

    ``(cx, cy)`` is its centre and ``(dx, dy)`` the unit direction of its ``u`` axis, both
    in ``(e1, e2)`` coordinates; ``v = n × u``.  Plain floats (the solver's loop uses them).
    """
    (e1x, e1y, e1z), (e2x, e2y, e2z), (nx, ny, nz) = plane.e1, plane.e2, plane.n
    ux, uy, uz = dx * e1x + dy * e2x, dx * e1y + dy * e2y, dx * e1z + dy * e2z
    vx, vy, vz = ny * uz - nz * uy, nz * ux - nx * uz, nx * uy - ny * ux
    ox, oy, oz = plane.centroid_list
    center = [ox + cx * e1x + cy * e2x, oy + cx * e1y + cy * e2y, oz + cx * e1z + cy * e2z]
    return center, [[ux, vx, nx], [uy, vy, ny], [uz, vz, nz]]


def _fit_raw(plane: _Plane) -> _Raw | None:
    """Closed-form fit as ``(center, R = [u, v, n], a, b)``, or None if no ellipse fits."""
    fit = _fit_conic_2d(plane.xy)
    if fit is None:
        return None
    cx, cy, a, b, dx, dy = fit
    center, rot = _start_from_axes(plane, cx, cy, dx, dy)
    return center, rot, a, b


def _pca_raw(plane: _Plane) -> _Raw:
    """Principal-axes start ``(centroid, R, a, b)`` with ``a, b = √2·std`` along u, v."""
    ms = (plane.xy * plane.xy).mean(axis=0).tolist()
    a = math.sqrt(2.0 * ms[0])
    b = max(math.sqrt(2.0 * ms[1]), 1e-6 * a)
    center, rot = _start_from_axes(plane, 0.0, 0.0, 1.0, 0.0)
    return center, rot, a, b


@dataclass(frozen=True, eq=False, repr=False)
class StableProjection:
    """Result of :func:`project_stable` (``ProjectStableConfig`` of eq40).

    Attributes
    ----------
    x : ndarray, shape (n_x, 3)
        The stable rim: the ellipse sampled at ``n_x`` points equally spaced in arc
        length, keypoint ``i`` matched to input keypoint ``i`` (see :func:`project_stable`),
        metres.
    ellipse : Ellipse3D
        The optimal ellipse of eq34 (``a >= b``).
    cost : float
        ``J2 = CD²`` of eq35 at the solution (square metres), with the keypoint→ellipse
        term exact and the ellipse→keypoint term on ``n_samples`` points (module notes).
    success : bool
        The solver converged within its budgets (C4 and C5 hold whatever the value).
    iterations : int
        Number of Gauss–Newton iterations.
    time_s : float
        Wall-clock time of the call, seconds.
    residual : float
        Largest displacement of the ellipse caused by the last accepted step, metres
        (how far from converged it stopped when ``success`` is False).
    perimeter_ratio : float
        ``χ / ω`` of eq39 with ``χ`` the ellipse's exact perimeter (C4: within ``1 ± λ4``).
    center_offset : float
        ``‖c − x̄‖`` of C5, metres (always below ``λ5``).
    message : str
        Why the solver stopped.
    """

    x: FloatArray
    ellipse: Ellipse3D
    cost: float
    success: bool
    iterations: int
    time_s: float
    residual: float
    perimeter_ratio: float
    center_offset: float
    message: str = ""

    __repr__ = summary_repr


def _clip_center_rows(c: list[float], centroid: list[float], radius: float) -> list[float]:
    """``c`` moved radially into the closed ball of ``radius`` about ``centroid`` (C5)."""
    dx, dy, dz = c[0] - centroid[0], c[1] - centroid[1], c[2] - centroid[2]
    r = math.sqrt(dx * dx + dy * dy + dz * dz)
    if r > radius:
        f = radius / r
        return [centroid[0] + dx * f, centroid[1] + dy * f, centroid[2] + dz * f]
    return c


def _shape_scale(eta: float, perimeter: float) -> tuple[float, float]:
    """``k`` with ``P(k e^η, k e^-η) = ω`` and ``κ = d ln k / dη`` (closed form).

    With ``A = e^|η|`` the major semi-axis of the unit-scale ellipse and
    ``m = 1 − e^(−4|η|)``: ``P = 4A·E(m)`` and, from ``dE/dm = (E − K)/(2m)``,
    ``d ln P / d|η| = 1 + 2(1 − m)(E − K)/(m·E)`` (0 for a circle).
    """
    h = abs(eta)
    big = math.exp(h)
    m = -math.expm1(-4.0 * h)
    e_m = float(ellipe(m))
    if m > 1e-6:
        e_minus_k_over_m = (e_m - float(ellipk(m))) / m
    else:  # series of (E − K)/m about m = 0
        e_minus_k_over_m = -0.25 * math.pi - (3.0 * math.pi / 32.0) * m
    dlogp = 1.0 + 2.0 * (1.0 - m) * e_minus_k_over_m / e_m
    return perimeter / (4.0 * big * e_m), -math.copysign(dlogp, eta)


@dataclass(slots=True)
class _Eval:
    """One iterate: the cost and the ellipse-frame arrays the Gauss–Newton step needs.

    ``buf`` is coordinate-major (one row per quantity, one column per point), shape
    ``(9, P)`` with ``P = M + n``: columns ``0..M-1`` belong to the ellipse samples
    (ellipse→keypoint term, each paired with its nearest keypoint), ``M..P-1`` to the
    keypoints (keypoint→ellipse term, each paired with its foot point).  Rows ``0..5``
    are ``v = (l_x, l_y, 1, p_x, p_y, p_z)`` (ellipse point ``ℓ`` and keypoint ``p`` in
    the ellipse frame), rows ``6..8`` the residual ``r = ℓ − p``.  ``foot`` (11, n)
    holds the keypoints' foot-point rows: ``a·p_x·cos t, b·p_y·cos t, a·p_x·sin t,
    b·p_y·sin t`` (0..3, scratch of the next step), ``cos t, cos 2t, sin t, sin 2t``
    (4..7), 1 (8), and ``t, 2t`` (9, 10).
    """

    cd: float  # Chamfer distance (keypoint→ellipse exact + ellipse→keypoint sampled)
    a: float
    b: float
    kappa: float  # d ln k / dη
    foot: FloatArray  # (11, n), see above; row 9 the foot parameters t
    buf: FloatArray  # (9, P), see above
    dist: FloatArray  # (P,) residual norms


def _make_sample_tables(m: int) -> tuple[FloatArray, FloatArray]:
    """Rows ``(cos θ_j, sin θ_j, 1)`` (M, 3) and ``(cos θ_j, sin θ_j)`` (2, M), read-only.

    The score of keypoint ``i`` for sample ``j`` is ``ℓ_j·p_i − ½|p_i|²`` (largest =
    nearest): the first table times the rows ``(a·p_x, b·p_y, −½|p|²)``.
    """
    th = np.arange(m) * (2.0 * np.pi / m)
    cs3 = np.ones((m, 3))
    np.cos(th, out=cs3[:, 0])
    np.sin(th, out=cs3[:, 1])
    cs2 = np.ascontiguousarray(cs3[:, 0:2].T)
    cs3.setflags(write=False)
    cs2.setflags(write=False)
    return cs3, cs2


# the default sampling (n_samples = 128, n_x <= 32), built once (read-only constants)
_DEFAULT_M = 128
_DEFAULT_TABLES = _make_sample_tables(_DEFAULT_M)


def _sample_tables(m: int) -> tuple[FloatArray, FloatArray]:
    """:func:`_make_sample_tables` of ``m``, the default size from the module constant."""
    return _DEFAULT_TABLES if m == _DEFAULT_M else _make_sample_tables(m)


def _jacobian_tables() -> tuple[FloatArray, FloatArray]:
    """Constant tables of :meth:`_Problem.hessian`: ``B`` (8, 18) at ``κ = 0`` and ``I₃``.

    A residual's Jacobian ``J = [I, −[p]×, μ, ℓ]`` (3, 8) is linear in
    ``v = (l_x, l_y, 1, p_x, p_y, p_z)``: ``J = Σ_k v_k A_k``, so ``Jᵀs = B·(v ⊗ s)`` for
    any 3-vector ``s`` with ``B[c, 3k + j] = A_k[j, c]``.  ``μ = ((κ+1)·l_x, (κ−1)·l_y,
    0)`` puts ``κ ± 1`` at ``B[6, 0]`` and ``B[6, 4]``, set per call.
    """
    a = np.zeros((6, 3, 8))
    a[2, :, 0:3] = np.eye(3)  # the centre step
    for j in range(3):  # −[p]× = Σ_j p_j·(−[e_j]×)
        e = np.zeros(3)
        e[j] = 1.0
        a[3 + j, :, 3:6] = np.cross(np.eye(3), e).T
    a[0, 0, 7] = a[1, 1, 7] = 1.0  # ℓ (the ζ column); μ (the η column) is set per call
    b0 = np.ascontiguousarray(a.transpose(2, 0, 1).reshape(8, 18))
    b0.setflags(write=False)
    return b0, np.eye(3)


_B0, _I3 = _jacobian_tables()
_ONES3 = np.ones(3)


class _Problem:
    """Cost, gradient and Gauss–Newton matrix of the Chamfer cost in the ellipse frame.

    Every array operation works on a whole block of rows at once, into buffers and views
    made once here: at ``n_x = 30`` the arrays have ~160 columns and a numpy call costs
    about a microsecond whatever it does, so the number of calls sets the time.
    """

    def __init__(
        self,
        centred: FloatArray,
        centroid: list[float],
        perimeter: float,
        n_samples: int,
        beta: float,
    ) -> None:
        m = n_samples
        n = centred.shape[0]
        p = m + n
        self.n = n
        self.m = m
        self.perimeter = perimeter
        self.centroid_list = centroid
        # keypoints about their centroid in homogeneous form, with half their square norm:
        # rows (x, y, z, 1, ½|x|²), so that one (6, 5) product gives the keypoints in the
        # ellipse frame and the score rows (see _make_sample_tables)
        xh = np.ones((5, n))
        xh[0:3] = centred.T
        np.add.reduce(centred * centred, axis=1, out=xh[4])
        xh[4] *= 0.5
        self.xh = xh
        self.cs3, self.cs2 = _sample_tables(m)
        self.wgrad = np.full(p, 1.0 / n)
        self.wgrad[:m] = 1.0 / m
        # one block: two iterates' (buf, foot) (see _Eval; row 2 of buf and row 8 of foot
        # are 1), then the work rows of hessian(): 0..5 √w·v (zero in the tangent
        # columns), 6..8 the directions s, 9..26 v ⊗ s, over the P distance and n tangent
        # columns
        block = np.empty(18 * p + 22 * n + 27 * (p + n) + 2)
        bufs = block[: 18 * p].reshape(2, 9, p)
        bufs[:, 2] = 1.0
        foots = block[18 * p : 18 * p + 22 * n].reshape(2, 11, n)
        foots[:, 8] = 1.0
        self._pairs = ((bufs[0], foots[0]), (bufs[1], foots[1]))
        z = block[18 * p + 22 * n : -2].reshape(27, p + n)
        z[0:6, p:] = 0.0
        z[8, p:] = 0.0  # τ_z = 0
        self._z = z
        self._kron = z[9:].reshape(6, 3, p + n)
        self._ab = block[-2:].reshape(2, 1)
        self._idx = np.arange(-m, n, dtype=np.intp)
        self._sq = np.empty((3, p))
        # the foot-point step's rows to (g', g'', 0.1·‖e'‖²), set per call (see evaluate)
        self._lmat = np.zeros((3, 9))
        self._lmat[0, 1:3] = 1.0, -1.0
        self._lmat[1, 0] = self._lmat[1, 3] = 1.0
        self._b = _B0.copy()
        self.sqrt_keep = math.sqrt(1.0 - beta)
        self._eta = math.nan
        self._k = (math.nan, math.nan)
        self._w = self._sd = self.wgrad

    def scale(self, eta: float) -> tuple[float, float]:
        """``(k, κ)`` of :func:`_shape_scale` for ``χ = ω``, cached for the last ``η``."""
        if eta != self._eta:
            self._eta = eta
            self._k = _shape_scale(eta, self.perimeter)
        return self._k

    def evaluate(
        self,
        c: list[float],
        rot: list[list[float]],
        eta: float,
        zeta: float,
        base: _Eval | None,
        avoid: _Eval | None = None,
    ) -> _Eval:
        """Cost and the pieces the Gauss–Newton step needs at one iterate.

        The ellipse has centre ``c`` and axes ``R[:, 0], R[:, 1]`` (plain floats: ``c`` a
        3-list, ``R`` a list of rows), log axis ratio ``η`` and perimeter ``ω·e^ζ``.  The
        foot parameters start from ``base``'s (``None``: the radial guess
        ``atan2(a·y, b·x)``); one Newton step on ``½‖q − e(t)‖²`` refines them.  The
        result is written to the work buffers that ``avoid`` (an iterate still in use)
        does not hold.
        """
        m = self.m
        k, kappa = self.scale(eta)
        k *= math.exp(zeta)
        a = k * math.exp(eta)
        b = k * math.exp(-eta)
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rot
        ox, oy, oz = self.centroid_list
        cx, cy, cz = c[0] - ox, c[1] - oy, c[2] - oz
        # p = Rᵀ(x − c) and ½|p|² = ½|x|² − c·x + ½|c|² (x, c about the centroid)
        t0 = -(r00 * cx + r10 * cy + r20 * cz)
        t1 = -(r01 * cx + r11 * cy + r21 * cz)
        t2 = -(r02 * cx + r12 * cy + r22 * cz)
        hc = -0.5 * (cx * cx + cy * cy + cz * cz)
        mat = np.array(
            [
                r00, r10, r20, t0, 0.0,
                r01, r11, r21, t1, 0.0,
                r02, r12, r22, t2, 0.0,
                a * r00, a * r10, a * r20, a * t0, 0.0,
                b * r01, b * r11, b * r21, b * t1, 0.0,
                cx, cy, cz, hc, -1.0,
            ]
        ).reshape(6, 5)  # fmt: skip
        first, second = self._pairs
        buf, foot = second if avoid is not None and avoid.buf is first[0] else first
        # keypoints in the ellipse frame (rows 0..2) and the score rows (a·p_x, b·p_y,
        # −½|p|²) (rows 3..5); contiguous, so that both products below are BLAS calls
        kp = mat @ self.xh
        # nearest keypoint of each sample: one (M, n) product and an argmax (the keypoint
        # columns take the keypoints themselves)
        idx = self._idx
        (self.cs3 @ kp[3:6]).argmax(axis=1, out=idx[:m])
        kp[0:3].take(idx, axis=1, out=buf[3:6])
        if base is None:
            np.arctan2(kp[1] * (a / b), kp[0], out=foot[9])
            np.add(foot[9], foot[9], out=foot[10])
            np.cos(foot[9:11], out=foot[4:6])
            np.sin(foot[9:11], out=foot[6:8])
            prev = foot
        else:
            prev = base.foot
        # the foot points (exact term): one Newton step on g(t) = ½‖q − e(t)‖², g' = −d·e',
        # g'' = ‖e'‖² + d·e (d = q − e, e'' = −e): linear in the rows of ``foot``;
        # curvature floored at 0.1·‖e'‖²
        np.multiply(kp[3:5], prev[4], out=prev[0:2])
        np.multiply(kp[3:5], prev[6], out=prev[2:4])
        h = a * a - b * b
        lmat = self._lmat
        lmat[0, 7] = 0.5 * h
        lmat[1, 5] = -h
        lmat[2, 5] = -0.05 * h
        lmat[2, 8] = 0.05 * (a * a + b * b)
        newton = lmat @ prev[0:9]
        np.maximum(newton[1], newton[2], out=newton[1])
        np.divide(newton[0], newton[1], out=newton[0])
        np.add(prev[9], newton[0], out=foot[9])
        np.add(foot[9], foot[9], out=foot[10])
        np.cos(foot[9:11], out=foot[4:6])
        np.sin(foot[9:11], out=foot[6:8])
        ab = self._ab
        ab[0, 0], ab[1, 0] = a, b
        np.multiply(self.cs2, ab, out=buf[0:2, :m])
        np.multiply(foot[4:7:2], ab, out=buf[0:2, m:])
        np.subtract(buf[0:2], buf[3:5], out=buf[6:8])
        np.negative(buf[5], out=buf[8])
        np.square(buf[6:9], out=self._sq)
        dist = np.sqrt(_ONES3 @ self._sq)
        return _Eval(float(dist @ self.wgrad), a, b, kappa, foot, buf, dist)

    def gradient(self, ev: _Eval, floor: float) -> FloatArray:
        """Exact gradient ``g (8,)`` of the CD at ``ev`` (and the weights for :meth:`hessian`).

        Parameters, in the ellipse frame: ``(δc_u, δc_v, δc_n, δψ_u, δψ_v, δψ_n, η, ζ)``
        with ``c ← c + R·δc``, ``R ← R·exp([δψ]×)``, ``η ← η + δη`` (log axis ratio) and
        ``ζ ← ζ + δζ`` (log perimeter ratio ``χ/ω``).  A residual ``r = ℓ − p`` (ellipse
        point ``ℓ = (l_x, l_y, 0)`` minus keypoint ``p``, both in the frame) has the
        Jacobian ``J = [I, −[p]×, μ, ℓ]`` with ``μ = ((κ+1)·l_x, (κ−1)·l_y, 0)`` and
        ``κ = d ln k / dη``; the gradient of a distance is ``Jᵀr/‖r‖`` (envelope theorem
        for the nearest-point and foot-point pairings).  ``J`` is linear in ``v``
        (:func:`_jacobian_tables`), so ``g = Σ w·Jᵀr = B·vec(Σ w·v rᵀ)``,
        ``w = weight / ‖r‖``.
        """
        buf = ev.buf
        self._sd = sd = np.maximum(ev.dist, floor)
        self._w = w = np.divide(self.wgrad, sd)
        bmat = self._b
        bmat[6, 0] = ev.kappa + 1.0
        bmat[6, 4] = ev.kappa - 1.0
        grad: FloatArray = bmat @ (buf[0:6] @ (buf[6:9] * w).T).reshape(18)
        return grad

    def hessian(self, ev: _Eval) -> FloatArray:
        """Gauss–Newton matrix ``H (8, 8)`` of the CD at ``ev``, after :meth:`gradient`.

        ``H = Σ w·Jᵀ(I − (1 − β)·u uᵀ)J − Σ_foot w·Jᵀτ̂ τ̂ᵀJ`` (see :meth:`gradient`):
        the curvature of a distance lies across ``u = r/‖r‖`` (``β = 0``; a small ``β``
        keeps part of the IRLS majoriser along ``u`` for robustness) and a keypoint's foot
        point slides freely along the unit tangent ``τ̂``.  With ``M = Σ w·v vᵀ`` and
        ``X = Σ w·(v ⊗ s)(v ⊗ s)ᵀ`` over the directions ``s = √(1 − β)·u`` and ``τ̂``:
        ``H = B·(M ⊗ I₃)·Bᵀ − (B·K)(B·K)ᵀ`` with ``K`` the rows ``√w·v ⊗ s``
        (``B·K`` are the rows ``√w·Jᵀs``, smaller than ``X``).
        """
        m, big = self.m, self.m + self.n
        buf, z = ev.buf, self._z
        sw = np.sqrt(self._w)  # √w
        np.multiply(buf[0:6], sw, out=z[0:6, :big])
        # distance columns: √w·√(1 − β)·r/‖r‖; tangent columns: √w·τ/‖τ‖ of the foot
        sd = np.divide(sw, self._sd)
        sd *= self.sqrt_keep
        np.multiply(buf[6:9], sd, out=z[6:9, :big])
        tan = z[6:8, big:]
        ab = self._ab
        ab[0, 0], ab[1, 0] = -ev.a, ev.b
        np.multiply(ev.foot[6:3:-2], ab, out=tan)
        norm = np.hypot(tan[0], tan[1])
        np.divide(sw[m:], norm, out=norm)
        tan *= norm
        kron = self._kron
        np.multiply(buf[0:6, None, :], z[None, 6:9, :big], out=kron[:, :, :big])
        np.multiply(buf[0:6, None, m:], z[None, 6:9, big:], out=kron[:, :, big:])
        bmat = self._b
        jts = bmat @ z[9:]  # the rows Jᵀs
        mom = z[0:6] @ z[0:6].T
        inner = np.multiply(mom[:, None, :, None], _I3[None, :, None, :]).reshape(18, 18)
        hess: FloatArray = bmat @ inner @ bmat.T
        hess -= jts @ jts.T
        return hess


def _canonical(
    c: list[float], rot: list[list[float]], a: float, b: float, t: FloatArray
) -> tuple[Ellipse3D, FloatArray]:
    """Ellipse with ``a >= b`` and the foot parameters expressed for it.

    ``c`` and the rows of ``R = [u, v, n]`` are plain floats, as the solver keeps them.
    """
    (ux, vx, _), (uy, vy, _), (uz, vz, _) = rot
    center = np.array(c)
    if b > a:
        # swap axes, keep the normal: u' = v, v' = -u, θ' = θ - π/2
        u_new, v_new = np.array([vx, vy, vz]), np.array([-ux, -uy, -uz])
        return Ellipse3D(center, b, a, u_new, v_new, check=False), t - 0.5 * np.pi
    return Ellipse3D(center, a, b, np.array([ux, uy, uz]), np.array([vx, vy, vz]), check=False), t


def _solve(
    plane: _Plane,
    starts: list[_Raw],
    omega: float,
    n_samples: int,
    bounds: tuple[float, float, float, float],
    tol: float,
    max_iter: int,
    deadline: float,
) -> _Solved:
    """The solver of :func:`project_stable`: the start, then damped
    Gauss–Newton iterations until a stopping rule or a budget.

    ``bounds`` is ``(ζ_lo, ζ_hi, C5 radius, distance floor)``; ``deadline`` a
    ``time.perf_counter()`` value.
    """
    zeta_lo, zeta_hi, radius, floor = bounds
    prob = _Problem(plane.centred, plane.centroid_list, omega, n_samples, _BETA)

    centroid_l = plane.centroid_list
    # the iterate's centre and rotation rows are plain floats (3×3 algebra in Python)

    def _start(
        c0: list[float], rot0l: list[list[float]], a0: float, b0: float, avoid: _Eval | None
    ) -> _Start:
        eta0 = min(max(0.5 * math.log(a0 / b0), -_ETA_MAX), _ETA_MAX)
        zeta0 = min(max(math.log(_perimeter_exact(a0, b0) / omega), zeta_lo), zeta_hi)
        c0l = _clip_center_rows(c0, centroid_l, radius)
        # foot parameters: the radial guess, then one Newton step (each evaluation adds one)
        ev0 = prob.evaluate(c0l, rot0l, eta0, zeta0, None, avoid)
        return c0l, rot0l, eta0, zeta0, ev0

    c, rot, eta, zeta, ev = _start(*starts[0], None)
    for cand in starts[1:]:
        other = _start(*cand, ev)
        if other[4].cd < ev.cd:
            c, rot, eta, zeta, ev = other
    mu = 1e-4  # Marquardt damping, relative to diag(H)
    last_decrease = math.inf
    iterations = 0
    residual = 0.0
    success = False
    message = "iteration budget exhausted"
    lu_piv: tuple[FloatArray, FloatArray] | None = None  # LU of the last step's matrix
    for iterations in range(1, max_iter + 1):  # noqa: B007
        grad = prob.gradient(ev, floor)
        # C4 active: hold the perimeter at its bound (active set)
        active = (zeta >= zeta_hi and grad[7] <= 0.0) or (zeta <= zeta_lo and grad[7] >= 0.0)
        if active:
            grad[7] = 0.0
        chord = lu_piv is not None
        if lu_piv is not None:
            # the step on the last step's matrix and its predicted decrease: below the
            # tolerance, stop; else try that step before building a new matrix
            step, _ = _dgetrs(*lu_piv, -grad)
            if -0.5 * float(grad @ step) <= tol * ev.cd:
                success = True
                message = "converged (predicted decrease below tol)"
                break
        hess: FloatArray | None = None
        scale_len = max(ev.a, ev.b)
        accepted = False
        stop = "converged (no decrease along the damped step)"
        for _ in range(_MAX_REJECT + chord):
            if not chord:
                fresh = hess is None
                if hess is None:
                    hess = prob.hessian(ev)
                    if active:
                        hess[7, :] = 0.0
                        hess[:, 7] = 0.0
                        hess[7, 7] = 1.0
                # Marquardt: diag(H) scaled by 1 + μ (plus a floor of μ·1e-12); LAPACK gesv
                # straight (least squares if singular)
                damped = hess.copy()
                diag = damped.reshape(64)[::9]
                diag *= 1.0 + mu
                diag += mu * 1e-12
                lu, piv, step, info = _dgesv(damped, -grad, overwrite_a=1)
                lu_piv = (lu, piv)
                if info != 0:
                    step, lu_piv = np.linalg.lstsq(damped, -grad, rcond=None)[0], None
                # the quadratic model's predicted decrease; below the tolerance, stop
                # without spending an evaluation on the step (below 0, the model is not
                # convex along the step: damp more)
                pred = -float(grad @ step) - 0.5 * float(step @ (hess @ step)) if fresh else 1.0
                if pred < 0.0:
                    mu = max(4.0 * mu, 0.25)
                    continue
                if pred <= tol * ev.cd:
                    stop = "converged (predicted decrease below tol)"
                    break
            s0, s1, s2, s3, s4, s5, deta, dzeta = step.tolist()
            # how far the step moves the curve (an in-plane turn moves a circle nowhere)
            move = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
            move += (abs(deta) * (1.0 + abs(ev.kappa)) + abs(dzeta)) * scale_len
            move += math.hypot(s3, s4) * scale_len + abs(s5) * abs(ev.a - ev.b)
            # c ← c + R·δc (C5 by the radial clip), R ← R·exp([δψ]×)
            c_new = _clip_center_rows(
                [c[i] + rot[i][0] * s0 + rot[i][1] * s1 + rot[i][2] * s2 for i in range(3)],
                centroid_l,
                radius,
            )
            (e00, e01, e02), (e10, e11, e12), (e20, e21, e22) = rotvec_rows(s3, s4, s5)
            rot_new = [
                [
                    ri0 * e00 + ri1 * e10 + ri2 * e20,
                    ri0 * e01 + ri1 * e11 + ri2 * e21,
                    ri0 * e02 + ri1 * e12 + ri2 * e22,
                ]
                for ri0, ri1, ri2 in rot
            ]
            eta_new = min(max(eta + deta, -_ETA_MAX), _ETA_MAX)
            zeta_new = min(max(zeta + dzeta, zeta_lo), zeta_hi)
            ev_new = prob.evaluate(c_new, rot_new, eta_new, zeta_new, ev, ev)
            if ev_new.cd <= ev.cd:
                accepted = True
                break
            if chord:
                chord = False
                continue
            mu = max(4.0 * mu, 0.25)
            if move < 0.1 * tol * omega:
                stop = "converged (step below tol)"
                break
        if not accepted:
            success = True
            message = stop
            break
        decrease = ev.cd - ev_new.cd
        c, rot, eta, zeta, ev = c_new, rot_new, eta_new, zeta_new, ev_new
        residual = move
        mu = max(mu / 4.0, 1e-6)
        done = ""
        if decrease <= tol * ev.cd or move <= 0.1 * tol * omega:
            done = "converged"
        elif 0.0 < decrease < last_decrease < math.inf:
            # linear convergence at the rate r = d_k / d_{k-1}: what is left to gain is
            # about d_k·r / (1 − r); below the tolerance, another iteration is not worth it
            rate = decrease / last_decrease
            if decrease * rate <= 0.25 * (1.0 - rate) * tol * ev.cd:
                done = "converged (remaining decrease below tol)"
        if done and chord:
            lu_piv = None  # a step on an old matrix decides nothing: take one on a new one
        elif done:
            success, message = True, done
            break
        last_decrease = decrease
        if time.perf_counter() > deadline:
            message = "time budget exhausted"
            break
    return _Solved(c, rot, ev.a, ev.b, ev.foot[9], ev.cd, iterations, residual, success, message)


@dataclass(frozen=True, slots=True)
class _Solved:
    """What :func:`_solve` hands back to :func:`project_stable`."""

    c: list[float]  # centre
    rot: list[list[float]]  # rows of R = [u, v, n]
    a: float
    b: float
    t: FloatArray  # (n,) foot parameters of the keypoints
    cd: float  # Chamfer distance at the answer
    iterations: int
    residual: float
    success: bool
    message: str


def project_stable(
    x: ArrayLike,
    perimeter: float,
    *,
    lambda4: float = 1e-3,
    lambda5: float = 0.01,
    init: Ellipse3D | None = None,
    spacing: str = "arc",
    n_samples: int | None = None,
    max_iter: int = 40,
    tol: float = 1e-4,
    time_limit: float = 0.05,
    check: bool = True,
) -> StableProjection:
    """Project a rim onto the stable manifold: ``ProjectStableConfig`` of eq40.

    Finds the ellipse of eq34 minimising ``J2 = CD(ellipse, x)²`` (eq35) subject to C4
    (eq39, perimeter ``χ`` within ``ω·(1 ± λ4)``) and C5 (``‖c − x̄‖ < λ5``), and samples
    it at the keypoints.  See the module notes for the parameterisation (C4 and C5 hold by
    construction at every iterate) and the solver.

    Output keypoints (``spacing="arc"``, the default): the ellipse sampled at ``n_x``
    points equally spaced in arc length (the uniform keypoint spacing of eq48), running in
    the same direction as ``x``, with the common arc offset chosen so that keypoint ``i``
    sits where input keypoint ``i``'s foot point is on average (circular mean of the
    offsets).  This is smooth in ``x``, keeps every keypoint's identity, and returns a rim
    already on the manifold and evenly spaced unchanged (idempotence), so point-to-point
    errors between projected rims are meaningful to the controller.  With
    ``spacing="foot"`` keypoint ``i`` is instead the point of the ellipse nearest to
    ``x[i]`` (its foot point): the least displacement of each keypoint, uneven spacing.

    Parameters
    ----------
    x : array_like, shape (n_x, 3)
        Rim keypoints in ring order, metres; at least 3, not collinear.
    perimeter : float
        The rim's perimeter ``ω``, metres, positive.
    lambda4 : float, optional
        C4 tolerance ``λ4`` (eq39), non-negative: the ellipse's perimeter stays within
        ``ω·(1 ± λ4)`` by construction (``0`` holds it at ``ω`` exactly); checked on
        exit.
    lambda5 : float, optional
        C5 radius ``λ5``, metres, positive.
    init : Ellipse3D, optional
        Warm start (e.g. the projection of the nearest tree node).  The solver starts
        from whichever of ``init`` and the closed-form :func:`fit_ellipse3d` of ``x`` (a
        principal-axes ellipse when fewer than five keypoints or no ellipse fits) has
        the lower cost: a neighbour's ellipse is often a worse start than the fit of
        the new keypoints, never a better answer than their optimum.  Each start has
        its perimeter clipped into the C4 band and its centre moved into the C5 ball.
    spacing : {"arc", "foot"}, optional
        How the output keypoints are placed on the ellipse (see above).
    n_samples : int, optional
        Points of the ellipse, equally spaced in ``θ``, on which the ellipse→keypoint term
        is evaluated (eq36 uses 2000); at least 16.  Default ``max(128, 4·n_x)``.
    max_iter : int, optional
        Iteration budget (Gauss–Newton iterations).
    tol : float, optional
        Convergence tolerance: stop when the relative decrease of the Chamfer distance
        predicted by the Gauss–Newton model, or achieved by the last step, is below
        ``tol`` (the default, 1e-4, is ~1 µm for a rim whose Chamfer distance to its
        ellipse is ~1 cm), or when a step moves the ellipse by less than ``0.1·tol·ω``.
    time_limit : float, optional
        Wall-clock budget, seconds.
    check : bool, optional
        Validate the arguments (default) and warn (``logging``, WARNING) when the
        perimeter or the rim's size does not look like metres.  ``check=False`` is for hot
        paths whose arguments are already known to be good — a finite ``(n_x, 3)`` float
        array, positive ``perimeter`` and ``lambda5``, ``lambda4 >= 0``, ``spacing`` one
        of the two names, an :class:`Ellipse3D` or None as ``init``, valid budgets —
        and skips those checks (a few µs); collinear points still raise.

    Returns
    -------
    StableProjection
        ``success`` is False when a budget ran out first; the result then still
        satisfies C4 and C5 and ``residual`` says how far from converged it is.
        ``success`` is also False, with a ``message`` naming units, when the rim's size
        is more than a factor 10 away from what a rim of that perimeter spans (``2π`` ×
        its RMS radius against ``perimeter``; within ~10 % of each other for any
        ellipse): an ellipse of perimeter ``ω`` then cannot stand for the rim, as when
        millimetres are mixed with metres.

    Raises
    ------
    ValueError
        ``x`` with NaN/inf, wrong shape, fewer than 3 points, or collinear/coincident
        points; non-positive ``perimeter`` or ``lambda5``; negative ``lambda4``; bad
        budgets.
    TypeError
        ``init`` is not an :class:`Ellipse3D`.
    """
    t_start = time.perf_counter()
    if check:
        xa = check_ring(x, "x", min_points=3)
        omega = check_positive(perimeter, "perimeter")
        lam4 = check_positive(lambda4, "lambda4", allow_zero=True)
        lam5 = check_positive(lambda5, "lambda5")
        if spacing not in ("arc", "foot"):
            raise ValueError(f"spacing must be 'arc' or 'foot', got {spacing!r}")
        n_samples = (
            max(128, 4 * xa.shape[0])
            if n_samples is None
            else check_int(n_samples, "n_samples", minimum=16)
        )
        max_iter = check_int(max_iter, "max_iter", minimum=0)
        tol = check_positive(tol, "tol")
        time_limit = check_positive(time_limit, "time_limit")
        if init is not None and not isinstance(init, Ellipse3D):
            raise TypeError(f"init must be an Ellipse3D or None, got {type(init).__name__}")
        if not _LENGTH_LO <= omega <= _LENGTH_HI:  # (the call costs ~10 µs; skip it in range)
            warn_length_scale(omega, "perimeter")
    else:
        xa = np.asarray(x, dtype=np.float64)
        omega, lam4, lam5 = float(perimeter), float(lambda4), float(lambda5)
        n_samples = max(128, 4 * xa.shape[0]) if n_samples is None else int(n_samples)
    n = xa.shape[0]
    plane = _plane(xa, "x")
    centroid = plane.centroid
    # 2π × the RMS radius is within ~±10 % of the perimeter of any ellipse
    size_ratio = 2.0 * math.pi * plane.rms / omega
    if check and not _LENGTH_LO <= 2.0 * plane.rms <= _LENGTH_HI:
        warn_length_scale(2.0 * plane.rms, "the diameter of x")
    # keep C5's strict inequality with a margin well above rounding
    radius = lam5 * (1.0 - 1e-9)

    # candidate starts: the closed-form fit (principal axes when it fails) and the warm
    # start; the solver starts from the one with the lower cost
    starts: list[_Raw] = []
    fit = _fit_raw(plane) if n >= 5 else None
    starts.append(fit if fit is not None else _pca_raw(plane))
    if init is not None:
        u0, v0, n0 = init.u.tolist(), init.v.tolist(), init.normal.tolist()
        starts.append(
            (init.center.tolist(), [list(r) for r in zip(u0, v0, n0, strict=True)], init.a, init.b)
        )
    # C4 band for ζ = ln(χ/ω), a hair inside λ4 so that the paper's 2000-point polygon
    # perimeter (shorter by a relative 4e-7) also satisfies it
    lam4_in = max(0.0, lam4 * (1.0 - 1e-6) - 1e-6)
    zeta_lo, zeta_hi = math.log1p(-min(lam4_in, 0.5)), math.log1p(lam4_in)
    floor = 1e-9 * omega
    bounds = (zeta_lo, zeta_hi, radius, floor)
    sol = _solve(plane, starts, omega, n_samples, bounds, tol, max_iter, t_start + time_limit)
    success, message = sol.success, sol.message
    # (Ellipse3D re-orthonormalises u, v: the accumulated rotation drifts by rounding only)
    ellipse, t_fin = _canonical(sol.c, sol.rot, sol.a, sol.b, sol.t)
    x_out = (
        ellipse.equal_arc_keypoints(t_fin, check=False)
        if spacing == "arc"
        else ellipse.point_at(t_fin)
    )
    ratio = ellipse.perimeter / omega
    dx, dy, dz = (ellipse.center - centroid).tolist()
    offset = math.sqrt(dx * dx + dy * dy + dz * dz)
    if not (abs(ratio - 1.0) <= lam4 + 1e-12 and offset < lam5 and math.isfinite(sol.cd)):
        # cannot happen by construction; reported rather than hidden (NaN fails too)
        success = False
        message = f"constraint check failed (ratio {ratio}, offset {offset})"
    elif not 1.0 / _SIZE_RATIO_MAX <= size_ratio <= _SIZE_RATIO_MAX:
        # C4 and C5 hold, but an ellipse of perimeter ω cannot stand for this rim
        success = False
        message = (
            f"x spans {2.0 * plane.rms:.4g} m (RMS diameter), {size_ratio:.3g} times what a "
            f"rim of perimeter {omega:.4g} m spans: the two are not in the same units "
            "(soibag works in metres)"
        )
    return StableProjection(
        x=x_out,
        ellipse=ellipse,
        cost=sol.cd * sol.cd,
        success=success,
        iterations=sol.iterations,
        time_s=time.perf_counter() - t_start,
        residual=sol.residual,
        perimeter_ratio=ratio,
        center_offset=offset,
        message=message,
    )


# ------------------------------------------------------------------------ partial arcs
#: Cauchy scale of :func:`fit_ellipse_arcs`, m: a point this far from the curve weighs
#: half as much as one on it, one at three times a tenth, so clutter and a rim that is
#: not quite the model do not drag the fit.
ARC_FIT_SCALE = 0.01

# Bounds of the saddle model (b/a >= e^-3 ~ 0.05; |h| <= the scale k) and its perimeter
# quadrature (the trapezoid rule on a smooth periodic integrand: spectral accuracy).
_SADDLE_ETA_MAX = 1.5
_SADDLE_G_MAX = 1.0
_QUAD_T = np.arange(512) * (2.0 * np.pi / 512)
_QUAD_S2 = np.sin(_QUAD_T) ** 2
_QUAD_C2 = np.cos(_QUAD_T) ** 2
_QUAD_SS2 = 4.0 * np.sin(2.0 * _QUAD_T) ** 2
_DENSE_ARC = 4096
#: ``model="auto"`` of :func:`fit_ellipse_arcs` keeps the saddle when its residual is
#: below this share of the planar ellipse's (a rim hanging at a hard start: 0.3-0.5; a
#: planar rim: ~1).
SADDLE_GAIN = 0.7


def _saddle_scale(eta: float, g: float, perimeter: float) -> tuple[float, float, float]:
    """``k`` with the saddle curve's length ``ω`` and ``(∂ ln k/∂η, ∂ ln k/∂g)``.

    The curve ``(k e^η cos t, k e^-η sin t, k g cos 2t)`` has length ``k·L₁(η, g)`` with
    ``L₁ = ∫ √(e^{2η} sin²t + e^{-2η} cos²t + 4g² sin²2t) dt`` (512-point trapezoid rule).
    """
    e2, em2 = math.exp(2.0 * eta), math.exp(-2.0 * eta)
    s = np.sqrt(e2 * _QUAD_S2 + em2 * _QUAD_C2 + (g * g) * _QUAD_SS2)
    dt = 2.0 * math.pi / _QUAD_T.size
    length = float(s.sum()) * dt
    d_eta = float(((e2 * _QUAD_S2 - em2 * _QUAD_C2) / s).sum()) * dt
    d_g = float((g * _QUAD_SS2 / s).sum()) * dt
    return perimeter / length, -d_eta / length, -d_g / length


@dataclass(frozen=True, eq=False, repr=False)
class ArcFit:
    """Result of :func:`fit_ellipse_arcs`: a closed curve of known length through arcs.

    The curve is ``f(θ) = center + a·cos θ·u + b·sin θ·v + h·cos 2θ·n``: the ellipse of
    eq34 (``h = 0``, :attr:`ellipse`) or, with the saddle model, that ellipse bent out of
    its plane by a saddle of amplitude ``h`` (the shape of a rim hanging from two
    grasps: the held sides up, the free sides down).

    Attributes
    ----------
    ellipse : Ellipse3D
        The curve's ellipse (``a >= b``); without a saddle its exact perimeter is ``ω``.
    saddle : float
        ``h``, metres (0 for the planar model).
    model : str
        ``"ellipse"`` or ``"saddle"``: the model fitted (the one kept by ``"auto"``).
    residual : float
        RMS distance from the inlier points (within ``3·scale`` of the curve) to it,
        metres (exact foot points).  ``inf`` with no inlier.
    inlier_fraction : float
        Share of the points' weight within ``3·scale`` of the curve.
    uncertainty : float
        Largest 1-σ displacement of the fitted curve across itself over its whole
        length, metres: the Gauss–Newton covariance of the parameters from the inliers
        and their residual variance, propagated to the curve.  Large (``inf`` with too
        few inliers) when many curves of length ``ω`` pass near the points.  A
        statistical bound only — it shrinks with the number of points, and a rim that is
        not exactly the model is not in it: through a fifth of a rim it reads ~2 mm where
        the hidden arc is 5–20 mm off.
    cost : float
        The mean Cauchy cost ``mean w·(s²/2)·ln(1 + d²/s²)`` at the answer, m².
    success : bool
        The iteration converged within its budget (it may still be a poor fit: judge
        ``residual``, ``inlier_fraction`` and ``uncertainty``).
    iterations : int
        Levenberg–Marquardt iterations of the best start.
    time_s : float
        Wall-clock time of the call, seconds.
    message : str
        Why the solver stopped.
    """

    ellipse: Ellipse3D
    saddle: float
    model: str
    residual: float
    inlier_fraction: float
    uncertainty: float
    cost: float
    success: bool
    iterations: int
    time_s: float
    message: str = ""

    __repr__ = summary_repr

    @property
    def perimeter(self) -> float:
        """The curve's length, metres (exact for the ellipse; a 4096-gon with a saddle)."""
        if self.saddle == 0.0:
            return self.ellipse.perimeter
        dense = self.point_at(np.arange(_DENSE_ARC) * (2.0 * np.pi / _DENSE_ARC))
        return float(np.linalg.norm(np.diff(dense, axis=0, append=dense[:1]), axis=1).sum())

    def point_at(self, theta: ArrayLike) -> FloatArray:
        """Points of the curve at parameters ``theta`` (K,), radians; shape (K, 3), m."""
        pts = self.ellipse.point_at(theta)
        if self.saddle != 0.0:
            t = np.atleast_1d(np.asarray(theta, dtype=np.float64))
            pts += np.outer(self.saddle * np.cos(2.0 * t), self.ellipse.normal)
        return pts

    def equal_arc_points(self, n: int, *, theta0: float = 0.0, reverse: bool = False) -> FloatArray:
        """``n`` points equally spaced in arc length, the first at parameter ``theta0``.

        Parameters
        ----------
        n : int
            Number of points, at least 3.
        theta0 : float, optional
            Parameter of point 0, radians.
        reverse : bool, optional
            Run against increasing ``θ`` (clockwise about the ellipse's normal).

        Returns
        -------
        ndarray, shape (n, 3)
            Metres: :meth:`Ellipse3D.equal_arc_points` without a saddle, else a
            4096-point polygon of the curve resampled by
            :func:`soibag.frames.resample_ring`.
        """
        n = check_int(n, "n", minimum=3)
        t0 = float(theta0)
        if not math.isfinite(t0):
            raise ValueError(f"theta0 must be finite, got {theta0}")
        if self.saddle == 0.0:
            start = float(self.ellipse.arc_length(np.array([t0]), check=False)[0])
            return self.ellipse.equal_arc_points(n, start=start, reverse=reverse, check=False)
        step = (-2.0 if reverse else 2.0) * np.pi / _DENSE_ARC
        return resample_ring(self.point_at(t0 + np.arange(_DENSE_ARC) * step), n)


@dataclass(slots=True)
class _ArcEval:
    """One iterate of :func:`fit_ellipse_arcs`."""

    cost: float
    shape: tuple[float, float, float, float, float, float]  # a, b, h, k, ∂ln k/∂η, ∂ln k/∂g
    t: FloatArray  # (N,) foot parameters
    q: FloatArray  # (N, 3) points in the curve's frame
    r: FloatArray  # (N, 3) residuals foot point − point
    tan: FloatArray  # (N, 3) unit tangents at the feet
    d: FloatArray  # (N,) distances


def _curve_local(t: FloatArray, a: float, b: float, h: float) -> tuple[FloatArray, ...]:
    """The curve in its frame at ``t``: points, first and second derivatives, (N, 3)."""
    ct, st, c2, s2 = np.cos(t), np.sin(t), np.cos(2.0 * t), np.sin(2.0 * t)
    p = np.column_stack([a * ct, b * st, h * c2])
    d1 = np.column_stack([-a * st, b * ct, -2.0 * h * s2])
    d2 = np.column_stack([-a * ct, -b * st, -4.0 * h * c2])
    return p, d1, d2


def _arc_jacobian(
    q: FloatArray, t: FloatArray, tan: FloatArray, shape: tuple[float, ...], n_par: int
) -> FloatArray:
    """Jacobian (N, 3, n_par) of the residuals ``ℓ − q`` across the curve, at fixed feet.

    Parameters ``(δc (3), δψ (3), δη[, δg])`` in the curve's frame: ``c ← c + R δc``,
    ``R ← R exp([δψ]×)``, ``η ← η + δη`` and ``g ← g + δg`` at fixed length.  At a fixed
    foot parameter ``∂(ℓ − q) = [I, −[q]×, ∂ℓ/∂η, ∂ℓ/∂g]``; the part along the tangent
    is removed (the foot slides freely along the curve).
    """
    a, b, h, k, k_eta, k_g = shape
    n = q.shape[0]
    jac = np.zeros((n, 3, n_par))
    jac[:, 0, 0] = jac[:, 1, 1] = jac[:, 2, 2] = 1.0
    jac[:, 0, 4], jac[:, 0, 5] = q[:, 2], -q[:, 1]  # −[q]×
    jac[:, 1, 3], jac[:, 1, 5] = -q[:, 2], q[:, 0]
    jac[:, 2, 3], jac[:, 2, 4] = q[:, 1], -q[:, 0]
    ct, st, c2 = np.cos(t), np.sin(t), np.cos(2.0 * t)
    jac[:, 0, 6] = a * (1.0 + k_eta) * ct
    jac[:, 1, 6] = b * (k_eta - 1.0) * st
    jac[:, 2, 6] = h * k_eta * c2
    if n_par == 8:
        jac[:, 0, 7] = a * k_g * ct
        jac[:, 1, 7] = b * k_g * st
        jac[:, 2, 7] = (k + h * k_g) * c2
    jac -= tan[:, :, None] * np.einsum("nk,nkp->np", tan, jac)[:, None, :]
    return jac


class _ArcProblem:
    """Cost and Gauss–Newton pieces of :func:`fit_ellipse_arcs`."""

    def __init__(
        self, pts: FloatArray, wts: FloatArray, perimeter: float, scale: float, saddle: bool
    ) -> None:
        self.pts = pts
        self.wts = wts
        self.wsum = float(wts.sum())
        self.perimeter = perimeter
        self.s2 = scale * scale
        self.n_par = 8 if saddle else 7
        self.eta_max = _SADDLE_ETA_MAX if saddle else _ETA_MAX

    def shape(self, eta: float, g: float) -> tuple[float, float, float, float, float, float]:
        """``(a, b, h, k, ∂ln k/∂η, ∂ln k/∂g)`` of the curve of length ``ω``."""
        if self.n_par == 8:
            k, k_eta, k_g = _saddle_scale(eta, g, self.perimeter)
        else:
            (k, k_eta), k_g, g = _shape_scale(eta, self.perimeter), 0.0, 0.0
        return k * math.exp(eta), k * math.exp(-eta), k * g, k, k_eta, k_g

    def evaluate(
        self, c: FloatArray, rot: FloatArray, eta: float, g: float, t0: FloatArray | None
    ) -> _ArcEval:
        shape = self.shape(eta, g)
        a, b, h = shape[0], shape[1], shape[2]
        q = (self.pts - c) @ rot
        if t0 is None:  # the nearest of 64 parameters, then Newton
            grid = np.arange(64, dtype=np.float64) * (2.0 * np.pi / 64)
            gp = _curve_local(grid, a, b, h)[0]
            t = grid[np.argmin(_sq_dists(q, gp), axis=1)]
            iters = 8
        else:
            t, iters = t0, 3
        for _ in range(iters):  # safeguarded Newton on ½|q − ℓ(t)|²
            p, d1, d2 = _curve_local(t, a, b, h)
            diff = q - p
            sp2 = np.einsum("ij,ij->i", d1, d1)
            g1 = -np.einsum("ij,ij->i", diff, d1)
            g2 = sp2 - np.einsum("ij,ij->i", diff, d2)
            t = t - g1 / np.maximum(g2, 0.1 * sp2)
        p, d1, _ = _curve_local(t, a, b, h)
        r = p - q
        tan = d1 / np.maximum(np.linalg.norm(d1, axis=1), 1e-300)[:, None]
        d = np.sqrt(np.einsum("ij,ij->i", r, r))
        cost = 0.5 * self.s2 * float(self.wts @ np.log1p(d * d / self.s2)) / self.wsum
        return _ArcEval(cost, shape, t, q, r, tan, d)

    def system(self, ev: _ArcEval) -> tuple[FloatArray, FloatArray]:
        """IRLS Gauss–Newton matrix and gradient of the mean Cauchy cost at ``ev``."""
        jac = _arc_jacobian(ev.q, ev.t, ev.tan, ev.shape, self.n_par)
        rho = ev.r - ev.tan * np.einsum("ij,ij->i", ev.tan, ev.r)[:, None]
        omega = self.wts / (1.0 + ev.d * ev.d / self.s2) / self.wsum
        wj = jac * omega[:, None, None]
        hess: FloatArray = np.einsum("nkp,nkq->pq", wj, jac)
        grad: FloatArray = np.einsum("nkp,nk->p", wj, rho)
        return hess, grad

    def uncertainty(self, ev: _ArcEval, inl: NDArray[np.bool_]) -> float:
        """Largest 1-σ displacement of the curve across itself (see :class:`ArcFit`)."""
        n_in = int(np.count_nonzero(inl))
        if n_in <= self.n_par:
            return math.inf
        jac = _arc_jacobian(ev.q[inl], ev.t[inl], ev.tan[inl], ev.shape, self.n_par)
        hess = np.einsum("nkp,nkq->pq", jac, jac)
        sigma2 = float(np.einsum("ij,ij->", ev.r[inl], ev.r[inl])) / (2 * n_in - self.n_par)
        cov = np.linalg.pinv(hess, rcond=1e-12, hermitian=True) * sigma2
        th = np.arange(256, dtype=np.float64) * (2.0 * np.pi / 256)
        pts, d1, _ = _curve_local(th, *ev.shape[:3])
        tan = d1 / np.linalg.norm(d1, axis=1)[:, None]
        crow = _arc_jacobian(pts, th, tan, ev.shape, self.n_par)  # how the curve moves
        var = np.einsum("nkp,pq,nkq->n", crow, cov, crow)
        return math.sqrt(max(float(var.max()), 0.0))


def _sq_dists(p: FloatArray, q: FloatArray) -> FloatArray:
    """Squared distances (N, M) between the rows of ``p`` (N, 3) and ``q`` (M, 3)."""
    out: FloatArray = np.maximum(
        np.einsum("ij,ij->i", p, p)[:, None] + np.einsum("ij,ij->i", q, q)[None, :] - 2.0 * p @ q.T,
        0.0,
    )
    return out


def _arc_starts(plane: _Plane, omega: float) -> list[_Raw]:
    """Starts of :func:`fit_ellipse_arcs`: the closed-form fit of the points, their
    principal axes and their circle (Kåsa), each later given the length ``ω``."""
    starts: list[_Raw] = []
    fit = _fit_raw(plane)
    if fit is not None:
        starts.append(fit)
    starts.append(_pca_raw(plane))
    xy = plane.xy
    design = np.column_stack([xy, np.ones(xy.shape[0])])
    sol = np.linalg.lstsq(design, np.einsum("ij,ij->i", xy, xy), rcond=None)[0]
    cx, cy = 0.5 * float(sol[0]), 0.5 * float(sol[1])
    if math.isfinite(cx) and math.isfinite(cy) and math.hypot(cx, cy) < omega:
        center, rot = _start_from_axes(plane, cx, cy, 1.0, 0.0)
        starts.append((center, rot, 1.0, 1.0))
    return starts


_ArcState = tuple[FloatArray, FloatArray, float, float, _ArcEval, int, bool, str]


def _arc_descend(
    prob: _ArcProblem,
    start: tuple[FloatArray, FloatArray, float, float],
    max_iter: int,
    tol: float,
) -> _ArcState:
    """Levenberg–Marquardt (IRLS) from one start: the state, iterations, success, why."""
    c, rot, eta, g = start
    ev = prob.evaluate(c, rot, eta, g, None)
    mu = 1e-3
    n_par = prob.n_par
    it, success, message = 0, False, "iteration budget exhausted"
    for it in range(1, max_iter + 1):  # noqa: B007
        hess, grad = prob.system(ev)
        accepted = False
        for _ in range(8):
            damped = hess.copy()
            damped.flat[:: n_par + 1] *= 1.0 + mu
            damped.flat[:: n_par + 1] += 1e-12 * float(np.trace(hess)) + 1e-300
            try:
                step = np.linalg.solve(damped, -grad)
            except np.linalg.LinAlgError:
                step = np.linalg.lstsq(damped, -grad, rcond=None)[0]
            c_new = c + rot @ step[0:3]
            rot_new = rot @ np.array(rotvec_rows(*step[3:6].tolist()))
            eta_new = min(max(eta + float(step[6]), -prob.eta_max), prob.eta_max)
            g_new = g
            if n_par == 8:
                g_new = min(max(g + float(step[7]), -_SADDLE_G_MAX), _SADDLE_G_MAX)
            ev_new = prob.evaluate(c_new, rot_new, eta_new, g_new, ev.t)
            if ev_new.cost <= ev.cost:
                accepted = True
                break
            mu = max(10.0 * mu, 1e-3)
        if not accepted:
            success, message = True, "converged (no decrease along the damped step)"
            break
        decrease = ev.cost - ev_new.cost
        move = float(np.abs(step[0:3]).max()) + prob.perimeter * float(np.abs(step[3:]).max())
        c, rot, eta, g, ev = c_new, rot_new, eta_new, g_new, ev_new
        mu = max(mu / 10.0, 1e-9)
        if decrease <= tol * ev.cost or move <= 1e-9 * prob.perimeter:
            success, message = True, "converged"
            break
    return c, rot, eta, g, ev, it, success, message


def fit_ellipse_arcs(
    points: ArrayLike,
    perimeter: float,
    *,
    weights: ArrayLike | None = None,
    model: str = "ellipse",
    init: Ellipse3D | None = None,
    scale: float = ARC_FIT_SCALE,
    max_iter: int = 60,
    tol: float = 1e-9,
) -> ArcFit:
    """Fit a closed curve of known length to points seen on part of it (one-sided Chamfer).

    Minimises the mean robust distance from the points to the continuous curve,
    ``mean_i w_i·(s²/2)·ln(1 + d_i²/s²)`` with ``d_i`` the exact point→curve distance and
    ``s = scale`` (a Cauchy loss on the one-sided Chamfer distance points→curve, robust
    to clutter), over the centre, the orientation and the eccentricity (and, with
    ``saddle``, the saddle amplitude), with the length held at ``ω`` by construction —
    for the ellipse of eq34 the parameterisation of :func:`project_stable` (``a = k·e^η``,
    ``b = k·e^-η``, ``k`` from the exact perimeter: C4 with ``λ4 = 0``).  Only
    points→curve counts: the curve must pass through the seen arcs and may run anywhere
    where nothing is seen — the completion of a partly hidden rim from its visible arcs
    and its known length.

    With ``model="saddle"`` the curve is the ellipse bent out of its plane by
    ``h·cos 2θ`` along its normal (:class:`ArcFit`), its 3-D length ``ω``: a rim hanging
    from two grasps is such a saddle (its held sides up, its free sides down), which no
    planar ellipse of its length fits.  ``"auto"`` fits both and keeps the saddle only
    when its residual is below :data:`SADDLE_GAIN` times the ellipse's: on a planar rim
    the saddle's extra freedom only adds error where nothing is seen.

    Levenberg–Marquardt on the residuals across the curve (foot points by safeguarded
    Newton steps, warm-started; the tangential part of each residual and Jacobian row
    removed), with iteratively reweighted least squares for the loss, from several starts
    (``init``; the closed-form fit of the points, their principal axes and their circle,
    each given the length ``ω``); the lowest cost is kept.  The saddle model starts from
    the planar answer.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Points on the seen arcs, metres; at least 5, finite, not collinear.
    perimeter : float
        The curve's length ``ω``, metres, positive.
    weights : array_like, shape (N,), optional
        Non-negative point weights (e.g. voxel counts), not all zero.
    model : {"ellipse", "saddle", "auto"}, optional
        The curve: the planar ellipse (default), the saddle, or the better of the two.
    init : Ellipse3D, optional
        An extra start (given the length ``ω``).
    scale : float, optional
        The loss's scale ``s``, metres (default :data:`ARC_FIT_SCALE`, 1 cm); points
        within ``3·s`` count as inliers in :class:`ArcFit`.
    max_iter : int, optional
        Iteration budget per start.
    tol : float, optional
        Stop when a step lowers the cost by less than ``tol`` times itself.

    Returns
    -------
    ArcFit

    Raises
    ------
    ValueError
        ``points`` with NaN/inf, of the wrong shape, fewer than 5, or collinear or
        coincident; non-positive ``perimeter``, ``scale`` or ``tol``; bad ``weights``;
        an unknown ``model``.
    TypeError
        ``init`` is not an :class:`Ellipse3D`.
    """
    t_start = time.perf_counter()
    pts = check_points(points, "points", min_points=5)
    omega = check_positive(perimeter, "perimeter")
    s = check_positive(scale, "scale")
    max_iter = check_int(max_iter, "max_iter", minimum=1)
    tol = check_positive(tol, "tol")
    if model not in ("ellipse", "saddle", "auto"):
        raise ValueError(f"model must be 'ellipse', 'saddle' or 'auto', got {model!r}")
    checked = check_weights(weights, pts.shape[0], nonzero=True)
    wts = np.ones(pts.shape[0]) if checked is None else checked
    if init is not None and not isinstance(init, Ellipse3D):
        raise TypeError(f"init must be an Ellipse3D or None, got {type(init).__name__}")
    if not _LENGTH_LO <= omega <= _LENGTH_HI:
        warn_length_scale(omega, "perimeter")
    plane = _plane(pts, "points")
    starts = _arc_starts(plane, omega)
    if init is not None:
        u0, v0, n0 = init.u.tolist(), init.v.tolist(), init.normal.tolist()
        rows = [list(r) for r in zip(u0, v0, n0, strict=True)]
        starts.insert(0, (init.center.tolist(), rows, init.a, init.b))
    planar = _ArcProblem(pts, wts, omega, s, saddle=False)
    best: _ArcState | None = None
    for c0, rot0, a0, b0 in starts:
        eta0 = min(max(0.5 * math.log(a0 / b0), -_ETA_MAX), _ETA_MAX)
        state = _arc_descend(planar, (np.array(c0), np.array(rot0), eta0, 0.0), max_iter, tol)
        if best is None or state[4].cost < best[4].cost:
            best = state
    if best is None:  # pragma: no cover - there is always a start
        raise ValueError("points admit no start for the fit")
    fits = [_arc_result(planar, best, pts, wts, s, saddle=False)]
    if model != "ellipse":
        bent = _ArcProblem(pts, wts, omega, s, saddle=True)
        c, rot, eta = best[0], best[1], min(max(best[2], -_SADDLE_ETA_MAX), _SADDLE_ETA_MAX)
        solved = _arc_descend(bent, (c, rot, eta, 0.0), max_iter, tol)
        fits.append(_arc_result(bent, solved, pts, wts, s, saddle=True))
    if model == "auto":
        use = fits[1] if fits[1][1] < SADDLE_GAIN * fits[0][1] else fits[0]
    else:
        use = fits[-1]
    ellipse, residual, w_in, uncertainty, h, state = use
    return ArcFit(
        ellipse=ellipse,
        saddle=h,
        model="saddle" if use is not fits[0] else "ellipse",
        residual=residual,
        inlier_fraction=w_in / planar.wsum,
        uncertainty=uncertainty,
        cost=state[4].cost,
        success=state[6],
        iterations=state[5],
        time_s=time.perf_counter() - t_start,
        message=state[7],
    )


def _arc_result(
    prob: _ArcProblem,
    state: _ArcState,
    pts: FloatArray,
    wts: FloatArray,
    scale: float,
    *,
    saddle: bool,
) -> tuple[Ellipse3D, float, float, float, float, _ArcState]:
    """The ellipse, residual, inlier weight, uncertainty and saddle of a solved state."""
    c, rot, _, _, ev, _, _, _ = state
    a, b, h = ev.shape[0], ev.shape[1], ev.shape[2]
    ellipse, _ = _canonical(c.tolist(), rot.tolist(), a, b, ev.t)
    if b > a:
        h = -h  # θ' = θ − π/2 turns cos 2θ into −cos 2θ'
    dist = ev.d if saddle else ellipse.distance(pts)
    inl = dist <= 3.0 * scale
    w_in = float(wts[inl].sum())
    residual = math.sqrt(float(wts[inl] @ dist[inl] ** 2) / w_in) if w_in > 0.0 else math.inf
    return ellipse, residual, w_in, prob.uncertainty(ev, inl), float(h) if saddle else 0.0, state
