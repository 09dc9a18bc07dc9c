"""Benchmark of :func:`soibag.stable_projection.project_stable` against the paper's solver.

The reference is ``ProjectStableConfig`` as the paper states it (Sec. IV-C) and as a
competent user would write it with ``scipy.optimize``: the eleven raw parameters
``(c (3), β_a, β_b, u (3), v (3))`` of eq34 started from the principal-axes (PCA) fit of
``x_t`` (centre at the centroid, axes along the principal directions, semi-axes ``√2·std``,
exact for an evenly sampled ellipse), the ellipse sampled at 2000 points (eq36), the cost
``J2 = CD²`` of eq35, minimised by SLSQP with finite-difference gradients under C4 (eq39,
with the perimeter ``χ`` of the 2000-point polygon), C5 and the orthonormality of ``u, v``
as equality constraints, ``maxiter = 200``.  SLSQP's ``ftol`` is an *absolute* change of
the cost, and ``J2`` is ~1e-4 m², so the reference runs twice:

* **SLSQP (default)** — SciPy's default ``ftol = 1e-6`` m², what a user writes without
  tuning: it stops after a few iterations, typically 0.2–1 % above the optimum.  The
  speed-up is measured against this one, the faster of the two;
* **SLSQP (converged)** — ``ftol = 1e-4·J2(start)``, the same relative tolerance as
  ``project_stable``'s ``tol``: the cost is compared with this one (or with the default
  run's when that is lower).

(Before, this benchmark's only reference used ``ftol = 1e-14``, a relative 1e-10 of
``J2``: 30–55 iterations, 0.7–6 s per rim, to gain the last relative 1e-6 of the cost.)

Both answers are scored with the same yardstick, the paper's 2000-sample ``J2``
(:func:`soibag.stable_projection.projection_cost`), and both are checked for C4 (on the
exact perimeter and on the paper's 2000-point polygon) and C5.  Rims:

* ``saddled`` — the main case, rims the solver was not tuned on: ``n_x = 30`` keypoints
  of a closed curve of length ``ω = 0.68`` m (the paper's rim), an ellipse of random axis
  ratio bent into a saddle of 5–15 mm, tilted by up to ~30°, unevenly spaced, with 3 mm
  noise (:func:`saddled_rim`);
* ``realistic`` — the earlier rims, 32 and 64 keypoints (:func:`soibag.scenarios.realistic_rim`).

``project_stable`` is timed in the same process as the reference runs.

A last line times the planner's use: a rim one 1 cm step from a projected node,
warm-started from that node's ellipse, next to the cold projection of the same rim.
:func:`measure` returns the figures as a :class:`ProjectionBenchmark`; :func:`run` formats
them.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass
from functools import partial

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from soibag._format import summary_repr
from soibag._validate import as_rng, check_int, check_positive, check_ring
from soibag.benchmarks.report import format_table, median_time
from soibag.scenarios import realistic_rim
from soibag.stable_projection import (
    Ellipse3D,
    StableProjection,
    chamfer_distance,
    project_stable,
    projection_cost,
)

__all__ = [
    "ProjectionBenchmark",
    "ProjectionCase",
    "ReferenceResult",
    "WarmStartResult",
    "measure",
    "reference_project_stable",
    "run",
    "saddled_rim",
]

FloatArray = NDArray[np.float64]

#: The paper's rim perimeter ω (Sec. V), metres.
PERIMETER = 0.68
#: The paper's C4 and C5 tolerances λ4 and λ5 (m).
LAMBDA4 = 1e-3
LAMBDA5 = 0.01
#: The converged reference's tolerance, relative to J2 at its start (SLSQP ftol / J2).
REFERENCE_RTOL = 1e-4


@dataclass(frozen=True, repr=False)
class ReferenceResult:
    """Answer of the paper-faithful reference solver.

    Attributes
    ----------
    ellipse : Ellipse3D
        The optimum (``u, v`` re-orthonormalised; the solver holds them within its
        constraint tolerance).
    cost : float
        ``J2`` of eq35 at the optimum (2000 samples), square metres.
    success : bool
        SLSQP's own success flag.
    iterations : int
        SLSQP iterations.
    evaluations : int
        Cost evaluations (finite differences included).
    perimeter_ratio : float
        ``χ / ω`` with ``χ`` the 2000-point polygon perimeter.
    center_offset : float
        ``‖c − x̄‖``, metres.
    message : str
        SLSQP's exit message.
    """

    ellipse: Ellipse3D
    cost: float
    success: bool
    iterations: int
    evaluations: int
    perimeter_ratio: float
    center_offset: float
    message: str

    __repr__ = summary_repr


def _pca_start(x: FloatArray) -> FloatArray:
    """The 11 raw parameters of the principal-axes fit: centroid, √2·std, u, v."""
    centroid = x.mean(axis=0)
    d = x - centroid
    _, _, vt = np.linalg.svd(d, full_matrices=False)
    u, v = vt[0], vt[1]
    a = math.sqrt(2.0 * float(np.mean((d @ u) ** 2)))
    b = math.sqrt(2.0 * float(np.mean((d @ v) ** 2)))
    return np.concatenate([centroid, [a, b], u, v])


def reference_project_stable(
    x: FloatArray,
    perimeter: float,
    *,
    lambda4: float = LAMBDA4,
    lambda5: float = LAMBDA5,
    n_samples: int = 2000,
    maxiter: int = 200,
    rtol: float | None = REFERENCE_RTOL,
) -> ReferenceResult:
    """The paper's ``ProjectStableConfig``: SLSQP on the 11 raw parameters of eq34.

    Parameters
    ----------
    x : ndarray, shape (n_x, 3)
        Rim keypoints, metres.
    perimeter : float
        ``ω``, metres.
    lambda4, lambda5 : float, optional
        C4 and C5 tolerances (``λ5`` in metres).
    n_samples : int, optional
        Samples of ``Υ_e`` (eq36: 2000).
    maxiter : int, optional
        SLSQP iteration limit.
    rtol : float or None, optional
        Convergence tolerance relative to ``J2`` at the start: SLSQP's ``ftol`` (an
        absolute change of the cost, m²) is ``rtol·J2(start)``.  ``None``: SciPy's
        default ``ftol`` (1e-6).

    Returns
    -------
    ReferenceResult

    Raises
    ------
    ValueError
        ``x`` not a finite ``(n_x, 3)`` ring of at least 3 points, a non-positive
        perimeter, or bad solver settings.
    """
    x = check_ring(x, "x")
    perimeter = check_positive(perimeter, "perimeter")
    n_samples = check_int(n_samples, "n_samples", minimum=3)
    maxiter = check_int(maxiter, "maxiter", minimum=1)
    if rtol is not None:
        rtol = check_positive(rtol, "rtol")
    centroid = x.mean(axis=0)
    theta = np.arange(1, n_samples + 1) * (2.0 * np.pi / n_samples)
    cos_t = np.cos(theta)[:, None]
    sin_t = np.sin(theta)[:, None]

    def samples(z: FloatArray) -> FloatArray:
        pts: FloatArray = z[0:3] + z[3] * cos_t * z[5:8] + z[4] * sin_t * z[8:11]
        return pts

    def cost(z: FloatArray) -> float:
        return chamfer_distance(samples(z), x) ** 2

    def chi(z: FloatArray) -> float:
        pts = samples(z)
        return float(np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1).sum())

    cons = [
        {"type": "ineq", "fun": lambda z: chi(z) / perimeter - (1.0 - lambda4)},
        {"type": "ineq", "fun": lambda z: (1.0 + lambda4) - chi(z) / perimeter},
        {"type": "ineq", "fun": lambda z: lambda5 - float(np.linalg.norm(z[0:3] - centroid))},
        {"type": "eq", "fun": lambda z: float(z[5:8] @ z[5:8]) - 1.0},
        {"type": "eq", "fun": lambda z: float(z[8:11] @ z[8:11]) - 1.0},
        {"type": "eq", "fun": lambda z: float(z[5:8] @ z[8:11])},
    ]
    z0 = _pca_start(x)
    options: dict[str, float] = {"maxiter": maxiter}
    if rtol is not None:
        options["ftol"] = rtol * cost(z0)
    res = minimize(cost, z0, method="SLSQP", constraints=cons, options=options)
    z = np.asarray(res.x, dtype=np.float64)
    u = z[5:8] / np.linalg.norm(z[5:8])
    v = z[8:11] - (z[8:11] @ u) * u
    v /= np.linalg.norm(v)
    ell = Ellipse3D(z[0:3], abs(float(z[3])), abs(float(z[4])), u, v)
    return ReferenceResult(
        ellipse=ell,
        cost=projection_cost(ell, x),
        success=bool(res.success),
        iterations=int(res.nit),
        evaluations=int(res.nfev),
        perimeter_ratio=chi(z) / perimeter,
        center_offset=float(np.linalg.norm(z[0:3] - centroid)),
        message=str(res.message),
    )


def saddled_rim(
    n_x: int = 30,
    perimeter: float = PERIMETER,
    *,
    noise: float = 0.003,
    saddle: float = 0.01,
    tilt: float = 0.5,
    rng: np.random.Generator | int | None = None,
) -> FloatArray:
    """A tilted, saddled, noisy rim of the given length: the benchmark's main rims.

    A closed curve ``(a·cos θ, b·sin θ, h·cos(2θ + φ))`` — an ellipse of random axis ratio
    ``b/a ∈ [0.5, 0.95]`` bent into a saddle of height ``h`` — scaled to the length
    ``perimeter`` (a bag rim does not stretch), sampled at ``n_x`` jittered angles, turned
    by a random rotation whose tilt from the horizontal is up to ``tilt``, moved to a
    random centre, plus isotropic Gaussian noise.

    Parameters
    ----------
    n_x : int, optional
        Keypoints, at least 3.
    perimeter : float, optional
        Length of the closed curve, metres.
    noise : float, optional
        Standard deviation of the noise, metres.
    saddle : float, optional
        Typical saddle height, metres: ``h`` is drawn from ``[0.5, 1.5]·saddle``.
    tilt : float, optional
        Largest tilt of the rim's plane, radians.
    rng : numpy Generator, int or None, optional
        Randomness.

    Returns
    -------
    ndarray, shape (n_x, 3)
        Keypoints in ring order, metres.

    Raises
    ------
    ValueError
        Fewer than 3 keypoints, a non-positive perimeter, negative noise, saddle or tilt.
    """
    n_x = check_int(n_x, "n_x", minimum=3)
    perimeter = check_positive(perimeter, "perimeter")
    noise = check_positive(noise, "noise", allow_zero=True)
    saddle = check_positive(saddle, "saddle", allow_zero=True)
    tilt = check_positive(tilt, "tilt", allow_zero=True)
    gen = as_rng(rng)
    ratio = gen.uniform(0.5, 0.95)
    height = saddle * gen.uniform(0.5, 1.5)
    phase = gen.uniform(0.0, 2.0 * np.pi)

    def curve(t: FloatArray) -> FloatArray:
        return np.column_stack([np.cos(t), ratio * np.sin(t), np.zeros_like(t)])

    # the in-plane scale at which the saddled curve has the requested length (the
    # saddle's height does not scale: a fixed-point iteration on the length ratio)
    dense = np.linspace(0.0, 2.0 * np.pi, 4001)
    scale = perimeter / (np.pi * (1.0 + ratio))
    for _ in range(8):
        pts = scale * curve(dense)
        pts[:, 2] = height * np.cos(2.0 * dense + phase)
        scale *= perimeter / float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    base = np.arange(n_x) * (2.0 * np.pi / n_x) + gen.uniform(0.0, 2.0 * np.pi)
    theta = base + gen.uniform(-0.25, 0.25, n_x) * (2.0 * np.pi / n_x)
    local = scale * curve(theta)
    local[:, 2] = height * np.cos(2.0 * theta + phase)
    axis_angle = gen.uniform(0.0, 2.0 * np.pi)
    turn = (
        Rotation.from_rotvec(
            gen.uniform(0.0, tilt) * np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
        )
        * Rotation.from_rotvec([0.0, 0.0, gen.uniform(0.0, 2.0 * np.pi)])
    ).as_matrix()
    center = np.array([0.4, 0.0, 0.3]) + gen.normal(0.0, 0.05, 3)
    out: FloatArray = local @ turn.T + center + gen.normal(0.0, noise, (n_x, 3))
    return out


@dataclass(frozen=True, repr=False)
class ProjectionCase:
    """One rim projected by ``project_stable`` and by both reference runs.

    Attributes
    ----------
    rims : str
        The rim family (``"saddled"`` or ``"realistic"``).
    n_x : int
        Keypoints.
    index : int
        Rim number within its family and size.
    fast_time_s, ref_time_s, ours_time_s : float
        Median wall-clock time of one call of SLSQP with SciPy's default ``ftol``, of the
        converged SLSQP and of ``project_stable``, seconds.
    fast_cost, ref_cost, ours_cost : float
        The paper's 2000-sample ``J2`` of each answer, m².
    fast_iterations, ref_iterations, ours_iterations : int
        Iterations of each solver.
    ours_ok : bool
        ``project_stable`` reported success and its answer meets C4 (exact perimeter and
        2000-point polygon, within ``λ4``) and C5 (``‖c − x̄‖ < λ5``).
    ref_c4_violation : float
        How far either reference's polygon perimeter ratio is outside ``1 ± λ4`` (0 if
        inside; SLSQP meets constraints to its own tolerance).
    """

    rims: str
    n_x: int
    index: int
    fast_time_s: float
    ref_time_s: float
    ours_time_s: float
    fast_cost: float
    ref_cost: float
    ours_cost: float
    fast_iterations: int
    ref_iterations: int
    ours_iterations: int
    ours_ok: bool
    ref_c4_violation: float

    __repr__ = summary_repr

    @property
    def speedup(self) -> float:
        """Speed-up over the faster reference: ``fast_time_s / ours_time_s``."""
        return self.fast_time_s / self.ours_time_s

    @property
    def speedup_converged(self) -> float:
        """Speed-up over the converged reference: ``ref_time_s / ours_time_s``."""
        return self.ref_time_s / self.ours_time_s

    @property
    def cost_ratio(self) -> float:
        """``ours_cost`` over the lower of the two references' costs."""
        return self.ours_cost / min(self.ref_cost, self.fast_cost)


@dataclass(frozen=True, repr=False)
class WarmStartResult:
    """The planner's use: rims one 1 cm step from a projected node.

    Attributes
    ----------
    n_x : int
        Keypoints.
    warm_time_s, cold_time_s : float
        Median time of one projection warm-started from the node's ellipse, and without
        a warm start, seconds (medians over the rims).
    warm_iterations, cold_iterations : float
        Median iterations.
    worst_cost_ratio : float
        Largest ratio of the warm answer's ``J2`` to the cold one's.
    all_ok : bool
        Every warm answer reported success and meets C4 and C5.
    """

    n_x: int
    warm_time_s: float
    cold_time_s: float
    warm_iterations: float
    cold_iterations: float
    worst_cost_ratio: float
    all_ok: bool

    __repr__ = summary_repr


@dataclass(frozen=True, repr=False)
class ProjectionBenchmark:
    """Everything :func:`measure` measured.

    Attributes
    ----------
    cases : tuple of ProjectionCase
        One per rim, in the order run.
    warm : WarmStartResult
        The warm-start line.
    quick : bool
        Whether this was the smoke run.
    """

    cases: tuple[ProjectionCase, ...]
    warm: WarmStartResult
    quick: bool

    __repr__ = summary_repr

    def groups(self) -> list[tuple[str, int]]:
        """The ``(rims, n_x)`` groups present, in the order run."""
        out: list[tuple[str, int]] = []
        for c in self.cases:
            if (c.rims, c.n_x) not in out:
                out.append((c.rims, c.n_x))
        return out

    def group(self, rims: str, n_x: int) -> list[ProjectionCase]:
        """The cases of one group.

        Parameters
        ----------
        rims : str
            Rim family.
        n_x : int
            Keypoints.

        Returns
        -------
        list of ProjectionCase
        """
        return [c for c in self.cases if c.rims == rims and c.n_x == n_x]

    def median_speedup(self, rims: str, n_x: int, *, converged: bool = False) -> float:
        """Median reference time over median ``project_stable`` time in one group.

        Parameters
        ----------
        rims : str
            Rim family.
        n_x : int
            Keypoints.
        converged : bool, optional
            Against the converged reference instead of SciPy's default ``ftol``.

        Returns
        -------
        float
        """
        cases = self.group(rims, n_x)
        ref = statistics.median(c.ref_time_s if converged else c.fast_time_s for c in cases)
        return ref / statistics.median(c.ours_time_s for c in cases)

    def to_text(self) -> str:
        """The report: a table of every rim and a summary line per group.

        Returns
        -------
        str
        """
        lines = [
            "project_stable vs the paper's SLSQP on the 11 raw parameters (PCA start, 2000 "
            "samples, finite differences, maxiter 200), with SciPy's default ftol (dflt) and "
            f"converged (conv, ftol = {REFERENCE_RTOL:g}·J2(start)); ω = {PERIMETER} m, "
            f"λ4 = {LAMBDA4:g}, λ5 = {LAMBDA5} m",
            "",
        ]
        headers = [
            "rims", "n_x", "#", "dflt (ms)", "it", "conv (ms)", "it", "ours (ms)", "it",
            "× dflt", "× conv", "dflt J2 (mm²)", "conv J2 (mm²)", "ours J2 (mm²)",
            "ours/best", "ok",
        ]  # fmt: skip
        rows = [
            [
                c.rims, c.n_x, c.index, f"{1e3 * c.fast_time_s:.1f}", c.fast_iterations,
                f"{1e3 * c.ref_time_s:.1f}", c.ref_iterations, f"{1e3 * c.ours_time_s:.3f}",
                c.ours_iterations, f"{c.speedup:.0f}", f"{c.speedup_converged:.0f}",
                f"{1e6 * c.fast_cost:.3f}", f"{1e6 * c.ref_cost:.3f}",
                f"{1e6 * c.ours_cost:.3f}", f"{c.cost_ratio:.4f}", "yes" if c.ours_ok else "NO",
            ]
            for c in self.cases
        ]  # fmt: skip
        lines.append(format_table(headers, rows))
        lines.append("")
        for rims, n_x in self.groups():
            cases = self.group(rims, n_x)
            lines.append(
                f"{rims} n_x = {n_x}: median time SLSQP dflt "
                f"{1e3 * statistics.median(c.fast_time_s for c in cases):.1f} ms, conv "
                f"{1e3 * statistics.median(c.ref_time_s for c in cases):.1f} ms; reference C4 "
                f"violation max {max(c.ref_c4_violation for c in cases):.1e}"
            )
            ratios = [c.cost_ratio for c in cases]
            lines.append(
                f"  project_stable: median "
                f"{1e3 * statistics.median(c.ours_time_s for c in cases):.3f} ms; ratio "
                f"{self.median_speedup(rims, n_x):.0f}× (dflt), "
                f"{self.median_speedup(rims, n_x, converged=True):.0f}× (conv); J2 "
                f"ours/best max {max(ratios):.4f}, median {statistics.median(ratios):.4f}; "
                f"C4/C5/success failures: {sum(not c.ours_ok for c in cases)}"
            )
        w = self.warm
        lines.append(
            f"warm start (n_x = {w.n_x}, a 1 cm step from a projected node, init = its "
            f"ellipse): median {1e3 * w.warm_time_s:.3f} ms, {w.warm_iterations:.0f} "
            f"iterations (cold: {1e3 * w.cold_time_s:.3f} ms, {w.cold_iterations:.0f} "
            f"iterations); J2 warm/cold max {w.worst_cost_ratio:.4f}; all ok: "
            f"{'yes' if w.all_ok else 'NO'}"
        )
        return "\n".join(lines)


def _polygon_ratio(ellipse: Ellipse3D, perimeter: float) -> float:
    """``χ / ω`` with ``χ`` the perimeter of the paper's 2000-point polygon (eq36)."""
    pts = ellipse.points(2000)
    return float(np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1).sum()) / perimeter


def _meets_c4_c5(res: StableProjection, x: FloatArray) -> bool:
    """``res`` succeeded and meets C4 (both perimeters) and C5."""
    ell = res.ellipse
    return (
        res.success
        and abs(ell.perimeter / PERIMETER - 1.0) <= LAMBDA4
        and abs(_polygon_ratio(ell, PERIMETER) - 1.0) <= LAMBDA4
        and float(np.linalg.norm(ell.center - x.mean(axis=0))) < LAMBDA5
    )


def _time_reference(
    x: FloatArray, rtol: float | None, quick: bool
) -> tuple[float, ReferenceResult]:
    """One reference run, timed; outside the smoke run, the median of three under 1 s."""
    t0 = time.perf_counter()
    ref = reference_project_stable(x, PERIMETER, rtol=rtol)
    t_ref = time.perf_counter() - t0
    if not quick and t_ref < 1.0:
        again = partial(reference_project_stable, x, PERIMETER, rtol=rtol)
        t_ref = statistics.median([t_ref, *(median_time(again, repeat=1) for _ in range(2))])
    return t_ref, ref


def _case(rims: str, n_x: int, index: int, x: FloatArray, quick: bool) -> ProjectionCase:
    t_fast, fast = _time_reference(x, None, quick)
    t_ref, ref = _time_reference(x, REFERENCE_RTOL, quick)
    ours = project_stable(x, PERIMETER)
    t_ours = median_time(
        partial(project_stable, x, PERIMETER),
        repeat=5 if quick else 50,
        min_time=0.02 if quick else 0.5,
    )
    return ProjectionCase(
        rims=rims,
        n_x=n_x,
        index=index,
        fast_time_s=t_fast,
        ref_time_s=t_ref,
        ours_time_s=t_ours,
        fast_cost=fast.cost,
        ref_cost=ref.cost,
        ours_cost=projection_cost(ours.ellipse, x),
        fast_iterations=fast.iterations,
        ref_iterations=ref.iterations,
        ours_iterations=ours.iterations,
        ours_ok=_meets_c4_c5(ours, x),
        ref_c4_violation=max(
            0.0, abs(ref.perimeter_ratio - 1.0) - LAMBDA4, abs(fast.perimeter_ratio - 1.0) - LAMBDA4
        ),
    )


def _warm_start(n_rims: int, quick: bool) -> WarmStartResult:
    warm_t: list[float] = []
    cold_t: list[float] = []
    warm_it: list[int] = []
    cold_it: list[int] = []
    ratios: list[float] = []
    all_ok = True
    for k in range(n_rims):
        node = project_stable(saddled_rim(30, rng=5000 + k), PERIMETER)
        target = saddled_rim(30, rng=6000 + k)
        d = target - node.x
        step = node.x + 0.01 * d / float(np.max(np.linalg.norm(d, axis=1)))
        warm = project_stable(step, PERIMETER, init=node.ellipse)
        cold = project_stable(step, PERIMETER)
        all_ok = all_ok and _meets_c4_c5(warm, step)
        warm_it.append(warm.iterations)
        cold_it.append(cold.iterations)
        ratios.append(projection_cost(warm.ellipse, step) / projection_cost(cold.ellipse, step))
        timed = [
            (partial(project_stable, step, PERIMETER, init=node.ellipse), warm_t),
            (partial(project_stable, step, PERIMETER), cold_t),
        ]
        for fn, out in timed:
            out.append(median_time(fn, repeat=5 if quick else 20, min_time=0.01 if quick else 0.1))
    return WarmStartResult(
        n_x=30,
        warm_time_s=statistics.median(warm_t),
        cold_time_s=statistics.median(cold_t),
        warm_iterations=statistics.median(warm_it),
        cold_iterations=statistics.median(cold_it),
        worst_cost_ratio=max(ratios),
        all_ok=all_ok,
    )


def measure(quick: bool = False) -> ProjectionBenchmark:
    """Time ``project_stable`` and the reference side by side; return the figures.

    Parameters
    ----------
    quick : bool, optional
        Two saddled rims of 30 keypoints, few repetitions and two warm-start rims (a
        smoke run).

    Returns
    -------
    ProjectionBenchmark
    """
    plan: list[tuple[str, int, int]] = (
        [("saddled", 30, 2)]
        if quick
        else [("saddled", 30, 10), ("realistic", 32, 6), ("realistic", 64, 4)]
    )
    cases: list[ProjectionCase] = []
    for rims, n_x, n_rims in plan:
        for k in range(n_rims):
            x = (
                saddled_rim(n_x, rng=3000 + k)
                if rims == "saddled"
                else realistic_rim(n_x, rng=1000 * n_x + k)
            )
            cases.append(_case(rims, n_x, k, x, quick))
    return ProjectionBenchmark(
        cases=tuple(cases), warm=_warm_start(2 if quick else 10, quick), quick=quick
    )


def run(quick: bool = False) -> str:
    """Time ``project_stable`` and the reference on the benchmark's rims; return the report.

    Parameters
    ----------
    quick : bool, optional
        The smoke run of :func:`measure`.

    Returns
    -------
    str
        :meth:`ProjectionBenchmark.to_text` of :func:`measure`.
    """
    return measure(quick).to_text()
