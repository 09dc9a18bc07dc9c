"""Bagging SOI generation (paper Sec. IV-B, eq16–eq46).

From the coplanar bottom outline ``V`` of the object, find an ellipse whose perimeter is the
bag rim's length ``ω`` and which encloses ``V`` (constraints C1–C3), sample it to the bagging
SOI ``x†`` (eq31) and lift it by ``γ`` along the outline's normal to the goal SOI ``x*``
(eq46).

Two deliberate departures from the paper, both documented on the conventions page:

* **Exact perimeter.**  eq20 uses ``2π√((a²+b²)/2)``, which overestimates the perimeter by
  2.5 % at ``b/a = 0.5`` and 7.8 % at ``b/a = 0.2``: the rim would then be too short for the
  ellipse it is asked to make.  Here the perimeter is the exact ``4·a·E(1 − b²/a²)``
  (complete elliptic integral of the second kind), held exactly by construction.
* **A unique solution.**  Every ellipse of perimeter ``ω`` minimises eq20 (``J1 = 0``), so
  the paper's problem leaves a family of answers and returns whichever its optimiser stops
  at.  Among them this module returns the one with the largest covering margin: it
  minimises ``c1 = max_i f_s(v_i)`` subject to C2 and C3.  That choice is deterministic,
  the most tolerant to placement error, and tells at once whether C1 can be met at all.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize
from scipy.spatial import ConvexHull, QhullError
from scipy.special import ellipe, ellipk

from soibag._format import summary_repr
from soibag._validate import (
    check_finite_scalar,
    check_int,
    check_points,
    check_positive,
    check_vector,
    warn_length_scale,
)
from soibag.errors import InfeasibleError
from soibag.frames import Frame, farthest_point_sampling, plane_frame
from soibag.geometry import ellipse_perimeter

__all__ = [
    "LAMBDAS_EXPERIMENT",
    "LAMBDAS_METHOD",
    "BaggingSOI",
    "Ellipse2D",
    "Lambdas",
    "bagging_soi",
    "ellipse_perimeter",
]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


class Lambdas(NamedTuple):
    """The three bounds of C1–C3 as one named set (eq23, eq22, eq26).

    Parameters
    ----------
    lambda1 : float
        Enclosing bound of C1, dimensionless.
    lambda2 : float
        Centre-offset bound of C2, metres.
    lambda3 : float
        Parallelism bound of C3, dimensionless.

    Notes
    -----
    ``bagging_soi(V, ω, n_x, **LAMBDAS_EXPERIMENT._asdict())`` passes a set by name.
    """

    lambda1: float
    lambda2: float
    lambda3: float


#: The defaults the paper states with the method, Sec. IV-B ("The default value is
#: λ1 = 0.87", "λ2 = 0.003", "λ3 = 0.0001"): :func:`bagging_soi`'s keyword defaults.
LAMBDAS_METHOD = Lambdas(lambda1=0.87, lambda2=0.003, lambda3=1e-4)
#: The values the paper's experiments use, Sec. V-C "Evaluation of bagging SOI
#: Generation" ("ω = 0.68, λ1 = 0.85, λ2 = 0.005, λ3 = 0.001", the bagging SOIs of
#: Fig. 15 a–f): what ``soibag demo``, the README and the guide use, to reproduce those
#: results.  A slightly tighter C1 (more margin around the outline), looser C2 and C3.
LAMBDAS_EXPERIMENT = Lambdas(lambda1=0.85, lambda2=0.005, lambda3=0.001)

#: Tolerance within which the returned ellipse must meet C1–C3 (issue #2).
CONSTRAINT_TOL = 1e-6
#: Smallest axis ratio b/a searched (a needle-thin ellipse is no bag opening).
_MIN_RATIO = 1e-3
#: Number of samples of the ellipse before farthest-point sampling (the paper's 1800).
_N_DENSE = 1800


def _major_for_ratio(perimeter: float, k: float) -> float:
    """Semi-major axis of the ellipse of axis ratio ``k = b/a`` and the given perimeter."""
    return perimeter / (4.0 * float(ellipe(1.0 - k * k)))


def _major_for_ratio_derivative(perimeter: float, k: float) -> float:
    """d a / d k of :func:`_major_for_ratio` (dE/dm = (E − K) / (2m), −π/8 at m = 0)."""
    m = 1.0 - k * k
    e = float(ellipe(m))
    de_dm = -math.pi / 8.0 if m < 1e-8 else (e - float(ellipk(m))) / (2.0 * m)
    return perimeter * k * de_dm / (2.0 * e * e)


@dataclass(frozen=True, repr=False)
class Ellipse2D:
    """A planar ellipse, eq18.

    Parameters
    ----------
    center : array_like, shape (2,)
        Centre ``(τx, τy)``, metres.
    a : float
        Semi-axis along the direction ``angle`` (``ρ_a``), metres, positive.
    b : float
        The other semi-axis (``ρ_b``), metres, positive.
    angle : float
        Rotation ``α`` of the ``a`` axis from the x axis, radians.
    """

    center: FloatArray
    a: float
    b: float
    angle: float

    def __post_init__(self) -> None:
        c = check_vector(self.center, "center", 2).copy()
        c.setflags(write=False)
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "a", check_positive(self.a, "a"))
        object.__setattr__(self, "b", check_positive(self.b, "b"))
        object.__setattr__(self, "angle", check_finite_scalar(self.angle, "angle"))

    __repr__ = summary_repr

    @property
    def perimeter(self) -> float:
        """Exact perimeter, metres (see :func:`ellipse_perimeter`)."""
        return ellipse_perimeter(self.a, self.b)

    @property
    def major_axis(self) -> FloatArray:
        """Unit vector of the major axis (the principal axis ``η_e`` of C3), shape (2,)."""
        phi = self.angle if self.a >= self.b else self.angle + 0.5 * math.pi
        return np.array([math.cos(phi), math.sin(phi)])

    def points(self, n: int = _N_DENSE) -> FloatArray:
        """Points of eq18 at ``θ_i = 2π i / n``, ``i = 0 … n−1`` (counter-clockwise).

        Parameters
        ----------
        n : int, optional
            Number of points (the paper's 1800 by default).

        Returns
        -------
        ndarray, shape (n, 2)
            Metres.
        """
        n = check_int(n, "n", minimum=1)
        theta = 2.0 * math.pi * np.arange(n) / n
        ca, sa = math.cos(self.angle), math.sin(self.angle)
        px = self.a * np.cos(theta)
        py = self.b * np.sin(theta)
        return np.column_stack(
            [self.center[0] + px * ca - py * sa, self.center[1] + px * sa + py * ca]
        )

    def level(self, xy: ArrayLike) -> FloatArray:
        """The level function ``f_s`` of eq19: < 1 inside, 1 on, > 1 outside the ellipse.

        Parameters
        ----------
        xy : array_like, shape (N, 2)
            Points, metres.

        Returns
        -------
        ndarray, shape (N,)
        """
        p = check_points(xy, "xy", dim=2)
        d = p - self.center
        ca, sa = math.cos(self.angle), math.sin(self.angle)
        along = d[:, 0] * ca + d[:, 1] * sa
        across = -d[:, 0] * sa + d[:, 1] * ca
        out: FloatArray = (along / self.a) ** 2 + (across / self.b) ** 2
        return out


@dataclass(frozen=True, eq=False, repr=False)
class BaggingSOI:
    """Result of :func:`bagging_soi`.

    Attributes
    ----------
    x_dagger : ndarray, shape (n_x, 3)
        Bagging SOI ``x†`` (eq31), world coordinates in metres, in the plane of ``V``,
        ordered counter-clockwise about ``frame``'s z axis.
    x_star : ndarray, shape (n_x, 3)
        Goal SOI ``x* = x† + γ·a`` (eq46).
    ellipse : Ellipse2D
        The bagging ellipse in the mapping frame's xy plane.
    frame : Frame
        The mapping frame ``F_m`` of eq16 (origin at the centroid of ``V``, z axis ``a``).
    c1 : float
        ``max_i f_s(v_i)`` (eq23; must be ≤ λ1).
    c2 : float
        ``‖[τx, τy, 0] − v̄‖`` in ``F_m``, metres (eq22; must be ≤ λ2).
    c3 : float
        ``| |η_e · η_v| − 1 |`` (eq26; must be ≤ λ3).
    perimeter : float
        Exact perimeter of ``ellipse``, metres.
    gamma : float
        Lift from ``x†`` to ``x*``, metres.
    iterations : int
        Iterations of the constrained solve.
    time_s : float
        Wall-clock time of the whole call, seconds.
    success : bool
        Always true for a returned result (an infeasible request raises).
    """

    x_dagger: FloatArray
    x_star: FloatArray
    ellipse: Ellipse2D
    frame: Frame
    c1: float
    c2: float
    c3: float
    perimeter: float
    gamma: float
    iterations: int
    time_s: float
    success: bool = True

    __repr__ = summary_repr

    def ellipse_points(self, n: int = _N_DENSE) -> FloatArray:
        """The bagging ellipse sampled at ``n`` points in world coordinates.

        Parameters
        ----------
        n : int, optional
            Number of points, at ``θ_i = 2π i / n`` of eq18 (the paper's 1800 by default).

        Returns
        -------
        ndarray, shape (n, 3)
            Metres, counter-clockwise about the frame's z axis.
        """
        pts = self.ellipse.points(n)
        return self.frame.to_world(np.column_stack([pts, np.zeros(len(pts))]))


def _principal_axis(xy: FloatArray) -> FloatArray:
    """Unit principal axis (largest-variance direction) of 2-D points, by PCA."""
    centred = xy - xy.mean(axis=0)
    m = float(np.max(np.abs(centred))) if centred.size else 0.0
    if m > 0.0:
        centred = centred / m  # the axis is scale-free; this keeps the products finite
    cov = centred.T @ centred / max(len(xy), 1)
    _, vecs = np.linalg.eigh(cov)
    axis: FloatArray = vecs[:, -1]
    return axis


def _constraint_values(
    ellipse: Ellipse2D, v_xy: FloatArray, v_bar: FloatArray, eta_v: FloatArray
) -> tuple[float, float, float]:
    """c1, c2, c3 of the contract, computed from the ellipse itself (independent check)."""
    c1 = float(np.max(ellipse.level(v_xy)))
    c2 = float(np.linalg.norm(np.array([ellipse.center[0], ellipse.center[1], 0.0]) - v_bar))
    if math.isclose(ellipse.a, ellipse.b, rel_tol=1e-12):
        c3 = 0.0  # a circle's principal axis is parallel to every direction
    else:
        c3 = abs(abs(float(ellipse.major_axis @ eta_v)) - 1.0)
    return c1, c2, c3


def bagging_soi(
    vertices: ArrayLike,
    perimeter: float,
    n_x: int,
    *,
    lambda1: float = LAMBDAS_METHOD.lambda1,
    lambda2: float = LAMBDAS_METHOD.lambda2,
    lambda3: float = LAMBDAS_METHOD.lambda3,
    gamma: float = 0.05,
    up: ArrayLike = (0.0, 0.0, 1.0),
) -> BaggingSOI:
    """Generate the bagging SOI ``x†`` and the goal SOI ``x*`` of an object (Sec. IV-B).

    Step 1 builds the mapping frame ``F_m`` on the plane of ``V`` (eq16, least squares).
    Step 2 finds the ellipse ``(τx, τy, ρa, ρb, α)`` of exact perimeter ``ω`` (eq20) under

    * C1 (eq23): ``0 ≤ f_s(v_i) ≤ λ1`` for every vertex (``f_s`` of eq19),
    * C2 (eq22): ``‖[τx, τy, 0] − v̄‖ ≤ λ2``,
    * C3 (eq26): ``| |η_e · η_v| − 1 | ≤ λ3`` with ``η`` the PCA principal axes,

    choosing, of all ellipses meeting them, the one that minimises ``max_i f_s(v_i)``.
    Step 3 samples it at 1800 points, maps them to the world and keeps ``n_x`` by farthest
    point sampling, ordered counter-clockwise (eq31).  Step 4 lifts them by ``γ`` along the
    plane normal ``a`` (eq46).

    Parameters
    ----------
    vertices : array_like, shape (n_v, 3)
        Bottom outline ``V`` of the object, world coordinates in metres, (nearly) coplanar,
        at least three and not collinear; need not be convex or ordered.
    perimeter : float
        Rim length ``ω``, metres, positive.
    n_x : int
        Number of SOI keypoints, from 3 to 1800 (the dense samples of eq31).
    lambda1 : float, optional
        Enclosing bound of C1 (eq23), in ``(0, 1)`` for a rim clear of every vertex.
        Default 0.87, :data:`LAMBDAS_METHOD` (Sec. IV-B); the paper's experiments use
        :data:`LAMBDAS_EXPERIMENT` (0.85, 0.005 m, 0.001).
    lambda2 : float, optional
        Centre-offset bound of C2 (eq22), metres, non-negative (default 0.003).
    lambda3 : float, optional
        Parallelism bound of C3 (eq26), non-negative (default 1e-4).
    gamma : float, optional
        Lift of ``x*`` above ``x†`` along ``a`` (eq46), metres.
    up : array_like, shape (3,), optional
        The plane normal ``a`` is chosen acute to it (the paper's remark).

    Returns
    -------
    BaggingSOI

    Notes
    -----
    A perimeter or an outline far outside a bag's size (beyond 5 m, below 1 cm) gives a
    :class:`~soibag.errors.UnitsWarning` naming millimetres as the likely cause; it is not
    refused, since the geometry is scale-free.

    Raises
    ------
    ValueError
        Malformed input: non-finite or wrongly shaped vertices, fewer than three or
        collinear vertices, a non-positive perimeter, ``n_x < 3`` or ``n_x > 1800``,
        bad bounds.
    InfeasibleError
        No ellipse of that perimeter meets C1 (the object's outline is too large for the
        rim); the message says by how much the best ellipse misses.
    """
    t_start = time.perf_counter()
    v = check_points(vertices, "vertices", min_points=3)
    omega = check_positive(perimeter, "perimeter")
    n_x = check_int(n_x, "n_x", minimum=3)
    if n_x > _N_DENSE:
        raise ValueError(
            f"n_x must be at most {_N_DENSE} (the dense samples of eq31 it is drawn from), "
            f"got {n_x}"
        )
    lam1 = check_positive(lambda1, "lambda1")
    lam2 = check_positive(lambda2, "lambda2", allow_zero=True)
    lam3 = check_positive(lambda3, "lambda3", allow_zero=True)
    gam = check_finite_scalar(gamma, "gamma")
    warn_length_scale(omega, "perimeter")
    warn_length_scale(np.ptp(v, axis=0), "the extent of vertices")

    frame = plane_frame(v, up=up)
    local = frame.from_world(v)
    extent = float(np.ptp(local[:, :2], axis=0).max())
    planarity = float(np.abs(local[:, 2]).max())
    if planarity > 0.01 * extent:
        logger.warning(
            "vertices deviate from their plane by %.4g m (%.1f%% of their extent): "
            "they are projected onto it",
            planarity,
            100.0 * planarity / extent,
        )
    v_xy = local[:, :2]
    v_bar = local.mean(axis=0)  # ~0: the frame's origin is the centroid
    eta_v = _principal_axis(v_xy)
    alpha_v = math.atan2(float(eta_v[1]), float(eta_v[0]))

    # f_s is convex in the point, so its maximum over V is attained on V's convex hull:
    # the hull's vertices are all the constraints (exact, and few even for 10k vertices).
    try:
        hull_xy = v_xy[ConvexHull(v_xy).vertices]
    except QhullError:
        hull_xy = v_xy

    # A necessary condition, exact and free: an ellipse of perimeter ω has a ≤ ω/4, and two
    # points D apart inside {f_s ≤ t} need D ≤ 2a√t, so max f_s ≥ (2D/ω)² with D the
    # outline's extent along a frame axis (a lower bound of its diameter).
    ratio = 2.0 * extent / omega
    if ratio > math.sqrt(lam1):
        bound = ratio * ratio if ratio < 1e150 else math.inf
        raise InfeasibleError(
            f"C1 cannot be met: the outline spans {extent:.4g} m, so every ellipse of "
            f"perimeter {omega:.4g} m has max f_s(v_i) >= {bound:.4g} > lambda1 = {lam1:.4g} "
            f"(short by at least {bound - lam1:.3g}); the object's bottom outline is too "
            "large for the rim",
            constraint="C1",
            violation=bound - lam1,
        )

    delta_max = math.acos(max(-1.0, 1.0 - lam3)) if lam3 < 1.0 else 0.5 * math.pi
    # solved in units of the perimeter, so that no size overflows; the outline then spans
    # at most √λ1/2 and a centre offset beyond 1e3 perimeters could never be optimal
    z_best, iterations = _solve_max_margin(
        hull_xy / omega, v_bar[:2] / omega, alpha_v, 1.0, min(lam2 / omega, 1e3), delta_max
    )

    tau = z_best[:2] * omega
    k = float(z_best[2])
    a = _major_for_ratio(omega, k)
    ellipse = Ellipse2D(tau, a, k * a, alpha_v + float(z_best[3]))
    c1, c2, c3 = _constraint_values(ellipse, v_xy, v_bar, eta_v)
    if c1 > lam1 + CONSTRAINT_TOL:
        raise InfeasibleError(
            f"C1 cannot be met: the best ellipse of perimeter {omega:.4g} m has "
            f"max f_s(v_i) = {c1:.4g} > lambda1 = {lam1:.4g} (short by {c1 - lam1:.3g}); "
            "the object's bottom outline is too large for the rim",
            constraint="C1",
            violation=c1 - lam1,
        )
    for name, value, bound in (("C2", c2, lam2), ("C3", c3, lam3)):
        if value > bound + CONSTRAINT_TOL:  # pragma: no cover - guarded by construction
            raise InfeasibleError(
                f"{name} is violated by {value - bound:.3g} after the solve",
                constraint=name,
                violation=value - bound,
            )

    dense = ellipse.points(_N_DENSE)
    dense_world = frame.to_world(np.column_stack([dense, np.zeros(_N_DENSE)]))
    # FPS as in eq31, then the samples in θ order: counter-clockwise about the frame's z.
    idx = np.sort(farthest_point_sampling(dense_world, n_x, start=0))
    x_dagger = dense_world[idx]
    x_star = x_dagger + gam * frame.rotation[:, 2]
    return BaggingSOI(
        x_dagger=x_dagger,
        x_star=x_star,
        ellipse=ellipse,
        frame=frame,
        c1=c1,
        c2=c2,
        c3=c3,
        perimeter=ellipse.perimeter,
        gamma=gam,
        iterations=iterations,
        time_s=time.perf_counter() - t_start,
    )


def _solve_max_margin(
    hull_xy: FloatArray,
    v_bar: FloatArray,
    alpha_v: float,
    omega: float,
    lam2: float,
    delta_max: float,
) -> tuple[FloatArray, int]:
    """Minimise ``max_i f_s(v_i)`` over ``z = (τx, τy, k, δα, t)`` under C2 and C3.

    A scan over ``k`` with ``τ = v̄``, ``δα = 0`` on all of ``hull_xy`` gives the start.
    SLSQP then polishes it (:func:`_polish`) on a bounded set of at most a few hundred
    vertices: the cost of SLSQP grows with the square of its number of constraints, and a
    finely tessellated outline can have thousands of hull vertices.  This is a cutting-plane
    loop: after each polish, the vertices whose level exceeds the set's maximum join the set
    and the polish restarts from the best point so far, for at most ``_MAX_ROUNDS`` rounds.
    Whatever the loop returns is re-checked against every vertex by the caller.
    """
    z0 = _scan_start(hull_xy, v_bar, alpha_v, omega)
    best, best_val = z0, float(_levels(hull_xy, z0, alpha_v, omega).max())
    n = len(hull_xy)
    if n <= _MAX_ACTIVE:
        active = np.arange(n)
    else:  # hull vertices are in boundary order: an even spread, plus the start's worst
        spread = np.linspace(0, n, _MAX_ACTIVE // 2, endpoint=False).astype(np.intp)
        worst = np.argsort(_levels(hull_xy, z0, alpha_v, omega))[-(_MAX_ACTIVE // 4) :]
        active = np.union1d(spread, worst)
    iterations = 0
    for _ in range(_MAX_ROUNDS):
        z, nit = _polish(hull_xy[active], best, v_bar, alpha_v, omega, lam2, delta_max)
        iterations += nit
        lv = _levels(hull_xy, z, alpha_v, omega)
        val = float(lv.max())
        if val < best_val:
            best, best_val = z, val
        outside = np.flatnonzero(lv > float(lv[active].max()) * (1.0 + 1e-9))
        if outside.size == 0:
            break
        worst_out = outside[np.argsort(lv[outside])[-(_MAX_ACTIVE // 4) :]]
        active = np.union1d(active, worst_out)
    return best, iterations


#: Largest number of vertices handed to SLSQP at once (before cutting-plane additions).
_MAX_ACTIVE = 256
#: Rounds of the cutting-plane loop of :func:`_solve_max_margin`.
_MAX_ROUNDS = 8


def _levels(points: FloatArray, z: FloatArray, alpha_v: float, omega: float) -> FloatArray:
    """``f_s`` (eq19) of ``points`` (N, 2) for the ellipse ``z = (τx, τy, k, δα, ·)``, (N,)."""
    a = _major_for_ratio(omega, float(z[2]))
    b = float(z[2]) * a
    ang = alpha_v + float(z[3])
    ca, sa = math.cos(ang), math.sin(ang)
    d = points - z[:2]
    p = d[:, 0] * ca + d[:, 1] * sa
    q = -d[:, 0] * sa + d[:, 1] * ca
    out: FloatArray = (p / a) ** 2 + (q / b) ** 2
    return out


def _scan_start(hull_xy: FloatArray, v_bar: FloatArray, alpha_v: float, omega: float) -> FloatArray:
    """Start ``z0``: the best of 96 axis ratios with the centre on ``v̄`` and α on the PCA axis."""
    ratios = np.geomspace(_MIN_RATIO, 1.0, 96)
    majors = omega / (4.0 * ellipe(1.0 - ratios**2))
    ca, sa = math.cos(alpha_v), math.sin(alpha_v)
    d = hull_xy - v_bar
    along = (d[:, 0] * ca + d[:, 1] * sa) ** 2
    across = (-d[:, 0] * sa + d[:, 1] * ca) ** 2
    # (ratios, hull) levels at once: small, ratios × hull vertices
    scan = along[None, :] / majors[:, None] ** 2 + across[None, :] / (ratios * majors)[:, None] ** 2
    j = int(np.argmin(scan.max(axis=1)))
    return np.array([v_bar[0], v_bar[1], ratios[j], 0.0, float(scan[j].max())])


def _polish(
    pts: FloatArray,
    z_start: FloatArray,
    v_bar: FloatArray,
    alpha_v: float,
    omega: float,
    lam2: float,
    delta_max: float,
) -> tuple[FloatArray, int]:
    """SLSQP on ``min t`` s.t. ``f_s(p_i) ≤ t`` for ``pts`` (M, 2), C2 and C3, from ``z_start``.

    The perimeter is held exactly by writing ``a = a(k)``; C2 is the disc constraint on
    ``τ`` and C3 the bound ``|δα| ≤ arccos(1 − λ3)``.  Analytic gradients; at most 200
    iterations.  Returns the answer projected onto C2, C3 and the ratio range (SLSQP may
    stop a hair outside an active bound), or ``z_start`` if SLSQP returned non-finite
    values, and SLSQP's iteration count.
    """

    def levels_jac(z: FloatArray) -> FloatArray:
        k = float(z[2])
        a = _major_for_ratio(omega, k)
        da = _major_for_ratio_derivative(omega, k)
        b = k * a
        db = a + k * da
        ang = alpha_v + float(z[3])
        ca, sa = math.cos(ang), math.sin(ang)
        d = pts - z[:2]
        p = d[:, 0] * ca + d[:, 1] * sa
        q = -d[:, 0] * sa + d[:, 1] * ca
        jac = np.empty((len(pts), 5))
        jac[:, 0] = -2.0 * p * ca / a**2 + 2.0 * q * sa / b**2
        jac[:, 1] = -2.0 * p * sa / a**2 - 2.0 * q * ca / b**2
        jac[:, 2] = -2.0 * p**2 * da / a**3 - 2.0 * q**2 * db / b**3
        jac[:, 3] = 2.0 * p * q / a**2 - 2.0 * p * q / b**2
        jac[:, 4] = 0.0
        return jac

    z0 = z_start.copy()
    z0[4] = float(_levels(pts, z0, alpha_v, omega).max())
    constraints = [
        {
            "type": "ineq",
            "fun": lambda z: z[4] - _levels(pts, z, alpha_v, omega),
            "jac": lambda z: np.column_stack([-levels_jac(z)[:, :4], np.ones(len(pts))]),
        },
        {
            "type": "ineq",
            "fun": lambda z: np.array([lam2**2 - float(np.sum((z[:2] - v_bar) ** 2))]),
            "jac": lambda z: np.concatenate([-2.0 * (z[:2] - v_bar), [0.0, 0.0, 0.0]])[None, :],
        },
    ]
    bounds = [
        (v_bar[0] - lam2, v_bar[0] + lam2),
        (v_bar[1] - lam2, v_bar[1] + lam2),
        (_MIN_RATIO, 1.0),
        (-delta_max, delta_max),
        (0.0, None),
    ]
    res = minimize(
        lambda z: float(z[4]),
        z0,
        jac=lambda z: np.array([0.0, 0.0, 0.0, 0.0, 1.0]),
        method="SLSQP",
        bounds=bounds,
        constraints=constraints,
        options={"maxiter": 200, "ftol": 1e-12},
    )
    z_opt = np.array(res.x, dtype=np.float64)
    if not np.all(np.isfinite(z_opt)):
        return z_start.copy(), int(res.nit)
    # SLSQP may stop (for example on "positive directional derivative") a hair outside an
    # active bound: project onto C2 and C3 and the ratio range rather than throw the
    # polished point away
    z_opt[2] = min(max(float(z_opt[2]), _MIN_RATIO), 1.0)
    z_opt[3] = min(max(float(z_opt[3]), -delta_max), delta_max)
    offset = z_opt[:2] - v_bar
    dist = float(np.linalg.norm(offset))
    if dist > lam2:
        z_opt[:2] = v_bar + offset * (lam2 / dist)
    return z_opt, int(res.nit)
