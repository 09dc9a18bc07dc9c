"""The bag rim's perimeter ``ω`` measured from what the camera sees (issue 19, item 5).

Everything downstream of the first frame relies on ``ω``: the first frame's completion
(:func:`soibag.spr_gmm.complete_ring`), the bagging SOI (eq16–eq46: an ellipse of
perimeter ``ω``), the planner's rims (eq47, C4 of eq39) and the success test's stretch.
Two measurements stand in for a perimeter the user does not know, or check one given:

* :func:`measure_perimeter` — from one frame, partly hidden: the closed curve of
  :func:`soibag.stable_projection.fit_ellipse_arcs` (the saddle of a rim hanging from two
  grasps, or the planar ellipse) fitted to the visible arcs with its **length free**: the
  fit's robust cost is profiled over ``ω`` and minimised (a log-spaced scan, then a
  bounded scalar search).  Its uncertainty is read off the profile: the half-width of
  the band of lengths whose best fit costs at most :data:`PROFILE_RISE` (10 %) more than
  the best one (from the profile's curvature at the minimum).  Through half a rim this
  reads 2–4 % of ``ω``; the hidden arc's length is what the view leaves open.
* :func:`tracked_rim_length` — the length of a tracked ring (a periodic cubic spline
  through its keypoints): once a frame shows most of the rim (at least
  :data:`TRACKED_MIN_VISIBLE`), the tracked rim follows the data over nearly all its
  length and its length is the perimeter within about 1 %
  (:class:`soibag.loop.perimeter.PerimeterMonitor` takes the median over such frames).

The closed loop's policy (what it does with the measurements) is in
:mod:`soibag.loop.perimeter`.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline
from scipy.optimize import minimize_scalar

from soibag._format import summary_repr
from soibag._validate import (
    check_points,
    check_positive,
    check_ring,
    check_unit_interval,
    check_weights,
)
from soibag.frames import plane_frame
from soibag.perception import voxel_downsample
from soibag.spr_gmm import (
    START_MAX_RESIDUAL,
    START_MIN_INLIERS,
    START_MIN_VISIBLE,
    VISIBLE_RESOLUTION,
    SPRTracker,
    visible_fraction,
)
from soibag.stable_projection import ARC_FIT_SCALE, ArcFit, fit_ellipse_arcs

__all__ = [
    "ARC_FIT_FLOOR",
    "MEASURE_MAX_UNCERTAINTY",
    "PROFILE_RISE",
    "RING_FLOOR",
    "RING_MIN_ROUNDNESS",
    "RING_NODES",
    "TRACKED_MIN_VISIBLE",
    "PerimeterMeasurement",
    "measure_perimeter",
    "tracked_rim_length",
]

FloatArray = NDArray[np.float64]

#: The uncertainty of :func:`measure_perimeter` is the half-width of the band of lengths
#: whose best curve costs at most this share more than the best one's.
PROFILE_RISE = 0.1
#: Least relative uncertainty of :func:`measure_perimeter`: the curve model's own error
#: (its median error on the simulator's hard starts, where the rim is no exact saddle:
#: 2 %).
ARC_FIT_FLOOR = 0.025
#: Largest relative uncertainty of :func:`measure_perimeter` for ``ok`` (5 % of ``ω``).
MEASURE_MAX_UNCERTAINTY = 0.05
#: Least visible fraction of a frame whose tracked rim's length counts as a measurement
#: of the perimeter (:func:`measure_perimeter`'s ring, and
#: :class:`soibag.loop.perimeter.PerimeterMonitor`).
TRACKED_MIN_VISIBLE = 0.8
#: Least relative uncertainty of the length of a ring registered to a well-seen frame
#: (:func:`measure_perimeter`; within 0.3 % on the simulator's open rims).
RING_FLOOR = 0.01
#: Keypoints of that ring.
RING_NODES = 64
#: Least isoperimetric ratio ``4πA/L²`` of that ring (``A`` its area in its plane) for
#: its length to count: a ring folded onto a visible arc encloses nothing (an ellipse of
#: axis ratio 0.1 has 0.24, a circle 1).
RING_MIN_ROUNDNESS = 0.15

# The measurement's voxel (the completion's: 5 mm), its scan and its search.
_VOXEL = 0.005
_N_SCAN = 7
_MAX_ITER = 30
_XTOL = 1e-3  # relative tolerance of the length search
_CURVATURE_STEP = 0.02  # relative step of the profile's curvature
_END = 0.02  # a minimum this close to an end of the range (relative) is not one


@dataclass(frozen=True, eq=False, repr=False)
class PerimeterMeasurement:
    """A measured rim perimeter and how far to trust it.

    Attributes
    ----------
    perimeter : float
        The measured length ``ω̂``, m.
    uncertainty : float
        Its uncertainty, m: for ``method="arc_fit"`` the half-width of the profile band
        (:data:`PROFILE_RISE`), for ``"tracked_rim"`` the spread of the tracked lengths
        (1.4826 × their median absolute deviation, at least 0.5 % of ``ω̂``).  ``inf``
        when the view does not determine the length.
    visible_fraction : float
        Share of the measured rim the frame(s) show (``"tracked_rim"``: the median over
        the frames used).
    method : str
        ``"ring"`` (one well-seen frame: a registered ring's length), ``"arc_fit"`` (one
        partly hidden frame: the free-length curve fit; both :func:`measure_perimeter`)
        or ``"tracked_rim"`` (the tracked ring's length over well-seen frames).
    n_frames : int
        Frames the measurement used.
    ok : bool
        Good enough to use: the view shows enough of the rim, the curve fits, and the
        relative uncertainty is within the limit.
    reason : str
        Why not (empty when ``ok``), naming the view: "the first frame shows 31 % of the
        rim ...".
    fit : ArcFit or None
        The best curve (``"arc_fit"``), else None.
    time_s : float
        Wall-clock time, s.
    """

    perimeter: float
    uncertainty: float
    visible_fraction: float
    method: str
    n_frames: int
    ok: bool
    reason: str
    fit: ArcFit | None
    time_s: float

    __repr__ = summary_repr

    @property
    def relative_uncertainty(self) -> float:
        """``uncertainty / perimeter`` (inf without a length)."""
        return self.uncertainty / self.perimeter if self.perimeter > 0.0 else math.inf

    def describe(self) -> str:
        """``"0.683 ± 0.017 m (arc fit of one frame, 54% of the rim in view)"``."""
        how = {"arc_fit": "arc fit of one frame", "ring": "ring registered to one frame"}.get(
            self.method, f"tracked rim over {self.n_frames} frames"
        )
        return (
            f"{self.perimeter:.3f} ± {self.uncertainty:.3f} m ({how}, "
            f"{self.visible_fraction:.0%} of the rim in view)"
        )


def tracked_rim_length(nodes: ArrayLike) -> float:
    """Length of a tracked rim: the periodic cubic spline through its keypoints, m.

    The polygon through ``n_x`` keypoints cuts the rim's curves short (by ~0.2 % for a
    circle of 32 keypoints, more at a narrow loop's ends); the spline does not.

    Parameters
    ----------
    nodes : array_like, shape (n, 3)
        The ring, in order, m; at least 3 points, no two consecutive ones equal.

    Returns
    -------
    float
        m.

    Raises
    ------
    ValueError
        NaN/inf, wrong shape, fewer than 3 points, or coincident consecutive points.
    """
    x = check_ring(nodes, "nodes")
    closed = np.vstack([x, x[:1]])
    step = np.diff(closed, axis=0)
    seg = np.sqrt(np.einsum("ij,ij->i", step, step))
    if not bool(np.all(seg > 0.0)):
        raise ValueError("nodes has coincident consecutive points")
    if float(seg.std()) <= _EVEN * float(seg.mean()):
        # evenly spaced (a tracked rim): chord-length knots are uniform ones, whose
        # spline samples are one fixed linear map of the nodes (cached per size)
        dense = _uniform_spline_samples(x.shape[0]) @ x
    else:
        s = np.concatenate([[0.0], np.cumsum(seg)])
        spline = CubicSpline(s, closed, bc_type="periodic")
        dense = spline(np.linspace(0.0, float(s[-1]), _SAMPLES * x.shape[0] + 1))
    d = np.diff(dense, axis=0)
    return float(np.sqrt(np.einsum("ij,ij->i", d, d)).sum())


#: Samples per segment of :func:`tracked_rim_length`'s spline.
_SAMPLES = 16
#: Chord lengths whose standard deviation is below this share of their mean count as even.
_EVEN = 0.02


@functools.lru_cache(maxsize=16)
def _uniform_spline_samples(n: int) -> FloatArray:
    """The map from ``n`` ring nodes to ``16 n + 1`` samples (closing) of their periodic
    cubic spline with uniform knots, shape (16 n + 1, n), read-only."""
    eye = np.eye(n)
    spline = CubicSpline(np.arange(n + 1.0), np.vstack([eye, eye[:1]]), bc_type="periodic")
    op: FloatArray = spline(np.linspace(0.0, float(n), _SAMPLES * n + 1))
    op.setflags(write=False)
    return op


def _plane_area(nodes: FloatArray) -> float:
    """Area enclosed by a ring in its best-fit plane (shoelace), m²."""
    frame = plane_frame(nodes)
    xy = frame.from_world(nodes)[:, :2]
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * abs(float(x @ np.roll(y, -1) - y @ np.roll(x, -1)))


def _fit(xv: FloatArray, cw: FloatArray, omega: float, init: ArcFit | None, model: str) -> ArcFit:
    return fit_ellipse_arcs(
        xv, omega, weights=cw, model=model, init=None if init is None else init.ellipse,
        max_iter=_MAX_ITER,
    )  # fmt: skip


def _profile(
    xv: FloatArray, cw: FloatArray, lo: float, hi: float, model: str
) -> tuple[float, ArcFit, float]:
    """The length of least cost in ``[lo, hi]``, its fit and the profile band's half-width."""
    grid = np.geomspace(lo, hi, _N_SCAN)
    fits: list[ArcFit] = []
    prev: ArcFit | None = None
    for om in grid:
        prev = _fit(xv, cw, float(om), prev, model)
        fits.append(prev)
    costs = np.array([f.cost for f in fits])
    i = int(np.argmin(costs))
    a, b = float(grid[max(i - 1, 0)]), float(grid[min(i + 1, _N_SCAN - 1)])
    seed = fits[i]
    cache: dict[float, ArcFit] = {}

    def cost(om: float) -> float:
        f = _fit(xv, cw, om, seed, model)
        cache[om] = f
        return f.cost

    res = minimize_scalar(cost, bounds=(a, b), method="bounded",
                          options={"xatol": _XTOL * a})  # fmt: skip
    best = float(res.x)
    fit = cache.get(best) or _fit(xv, cw, best, seed, model)
    if fits[i].cost < fit.cost:  # the scan's point (an end of the range) is better
        best, fit = float(grid[i]), fits[i]
    h = _CURVATURE_STEP * best
    c_lo = _fit(xv, cw, best - h, fit, model).cost
    c_hi = _fit(xv, cw, best + h, fit, model).cost
    curvature = (c_lo + c_hi - 2.0 * fit.cost) / (h * h)
    at_end = best <= lo * (1.0 + _END) or best >= hi * (1.0 - _END)
    if curvature <= 0.0 or at_end:
        half = math.inf
    else:
        half = math.sqrt(2.0 * PROFILE_RISE * fit.cost / curvature)
    return best, fit, half


def measure_perimeter(
    cloud: ArrayLike,
    *,
    weights: ArrayLike | None = None,
    bounds: tuple[float, float] | None = None,
    model: str = "saddle",
    min_visible: float = START_MIN_VISIBLE,
    max_uncertainty: float = MEASURE_MAX_UNCERTAINTY,
    where: str = "the frame",
) -> PerimeterMeasurement:
    """Measure the rim's perimeter from one frame that shows all or part of it.

    A frame that shows most of the rim: a ring of :data:`RING_NODES` keypoints registered
    to it (:class:`~soibag.spr_gmm.SPRTracker`, no perimeter) that the frame shows over
    at least :data:`TRACKED_MIN_VISIBLE` of its length, and that encloses an area (its
    isoperimetric ratio at least :data:`RING_MIN_ROUNDNESS`: not folded onto a visible
    arc), gives the answer, its length (:func:`tracked_rim_length`, ``method="ring"``,
    uncertainty :data:`RING_FLOOR`).
    Otherwise (``method="arc_fit"``) the closed curve of
    :func:`~soibag.stable_projection.fit_ellipse_arcs` (``model``: the saddle of a rim
    hanging from two grasps — which includes the planar ellipse — or the planar
    ellipse) is fitted to the visible arcs at fixed lengths ``ω``; its
    robust cost ``J(ω)`` is scanned at 9 log-spaced lengths over ``bounds`` and minimised
    by a bounded scalar search around the best.  The answer is that length; its
    uncertainty is the half-width of the band ``J(ω) ≤ (1 + PROFILE_RISE)·J(ω̂)``
    (from the curvature of ``J`` at ``ω̂``): how much longer or shorter a curve through
    the same arcs may be for about as good a fit — at least :data:`ARC_FIT_FLOOR`
    (2.5 %) of ``ω̂``, the model's own error.  A minimum at an end of ``bounds`` or a
    flat profile has an infinite uncertainty.

    On the robustness benchmark's first frames (generated objects at hard starts, 46–73 %
    of the rim in view; ``tests/test_perimeter.py``) the error is 2 % (median), the
    uncertainty 3–4 %, and every accepted measurement lies within 2 of its
    uncertainties of the truth.

    Parameters
    ----------
    cloud : array_like, shape (N, 3)
        The frame's rim points, m; finite, at least 5 distinct ones (5 mm apart).
    weights : array_like, shape (N,), optional
        Non-negative point weights, not all zero.
    bounds : (float, float), optional
        The lengths searched, m.  Default: from 1.8 times the cloud's largest extent
        (between its 1st and 99th percentiles along its principal axes; no closed curve
        through two points is shorter than twice their distance) to 4 times it (a
        circle seen over a third of its length).
    model : {"saddle", "ellipse"}, optional
        The curve.
    min_visible : float, optional
        Least share of the measured rim in view for ``ok`` (default
        :data:`~soibag.spr_gmm.START_MIN_VISIBLE`).
    max_uncertainty : float, optional
        Largest relative uncertainty for ``ok`` (default :data:`MEASURE_MAX_UNCERTAINTY`).
    where : str, optional
        How ``reason`` names the view ("the first frame").

    Returns
    -------
    PerimeterMeasurement
        ``method="ring"`` or ``"arc_fit"``; a poor view is a result (``ok`` False,
        ``reason``), not an error.

    Raises
    ------
    ValueError
        Bad shapes, NaN/inf, fewer than 5 distinct points, collinear points, bad
        ``weights``, ``bounds`` not ``0 < lo < hi``, a limit out of range, or an unknown
        ``model``.
    """
    t0 = time.perf_counter()
    x = check_points(cloud, "cloud", min_points=5)
    wts = check_weights(weights, x.shape[0], nonzero=True)
    if model not in ("saddle", "ellipse"):
        raise ValueError(f"model must be 'saddle' or 'ellipse', got {model!r}")
    min_visible = check_unit_interval(min_visible, "min_visible")
    max_uncertainty = check_positive(max_uncertainty, "max_uncertainty")
    xv, cw = voxel_downsample(x, _VOXEL, weights=wts, check=False)
    keep = cw > 0.0
    xv, cw = xv[keep], cw[keep]
    if xv.shape[0] < 5:
        raise ValueError(
            f"cloud has {xv.shape[0]} distinct points (5 mm apart), the measurement needs 5"
        )
    if bounds is None:
        centred = xv - xv.mean(axis=0)
        axes = np.linalg.svd(centred, full_matrices=False)[2]
        q = np.percentile(centred @ axes.T, [1.0, 99.0], axis=0)  # a stray point aside
        extent = float((q[1] - q[0]).max())
        lo, hi = 1.8 * extent, 4.0 * extent
    else:
        lo = check_positive(bounds[0], "bounds[0] (m)")
        hi = check_positive(bounds[1], "bounds[1] (m)")
        if not lo < hi:
            raise ValueError(f"bounds must be (lo, hi) with lo < hi, got {bounds}")
    if xv.shape[0] >= RING_NODES:  # a well-seen rim: the registered ring's own length
        res = SPRTracker(RING_NODES).update(xv, weights=cw)
        if not res.lost and res.visible_fraction >= TRACKED_MIN_VISIBLE:
            try:
                length = tracked_rim_length(res.nodes)
                roundness = 4.0 * math.pi * _plane_area(res.nodes) / length**2
            except ValueError:
                length, roundness = math.nan, 0.0
            if math.isfinite(length) and roundness >= RING_MIN_ROUNDNESS:
                return PerimeterMeasurement(
                    perimeter=length, uncertainty=RING_FLOOR * length,
                    visible_fraction=res.visible_fraction, method="ring", n_frames=1,
                    ok=True, reason="", fit=None, time_s=time.perf_counter() - t0,
                )  # fmt: skip
    omega, fit, half = _profile(xv, cw, lo, hi, model)
    half = max(half, ARC_FIT_FLOOR * omega)
    dense = fit.equal_arc_points(max(3, math.ceil(omega / VISIBLE_RESOLUTION)))
    vis = visible_fraction(dense, xv, weights=cw)
    reason = ""
    if fit.residual > START_MAX_RESIDUAL or fit.inlier_fraction < START_MIN_INLIERS:
        reason = (
            f"{where} does not show a rim: its rim points lie {fit.residual * 1e3:.1f} mm "
            f"(RMS) from the best closed curve (at most {START_MAX_RESIDUAL * 1e3:.0f} mm), "
            f"{fit.inlier_fraction:.0%} of them within {3.0 * ARC_FIT_SCALE * 1e3:.0f} mm "
            f"of it (at least {START_MIN_INLIERS:.0%}): check for clutter of the rim's colour"
        )
    elif vis < min_visible:
        reason = (
            f"{where} shows {vis:.0%} of the rim (at least {min_visible:.0%} is needed to "
            "measure its perimeter); the rest is hidden from this camera, by the object "
            "above the rim, the grippers or the edge of the image: view it from elsewhere, "
            "or open the bag wider"
        )
    elif not half <= max_uncertainty * omega:
        span = (
            "any length" if not math.isfinite(half)
            else f"lengths from {omega - half:.3f} to {omega + half:.3f} m"
        )  # fmt: skip
        reason = (
            f"{where} does not determine the perimeter: the {vis * omega:.2f} m of the rim "
            f"in view admits closed curves of {span} (more than ±{max_uncertainty:.0%}); the "
            "rest is hidden from this camera"
        )
    return PerimeterMeasurement(
        perimeter=omega,
        uncertainty=half,
        visible_fraction=vis,
        method="arc_fit",
        n_frames=1,
        ok=not reason,
        reason=reason,
        fit=fit,
        time_s=time.perf_counter() - t0,
    )
