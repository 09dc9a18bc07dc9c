"""Tests of soibag.stable_projection (Ellipse3D, chamfer_distance, fit, project_stable)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import no_soibag_warning
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from soibag.benchmarks.projection import measure, reference_project_stable, saddled_rim
from soibag.errors import UnitsWarning
from soibag.scenarios import realistic_rim
from soibag.stable_projection import (
    Ellipse3D,
    _shape_scale,
    chamfer_distance,
    fit_ellipse3d,
    project_stable,
    projection_cost,
)

OMEGA = 0.68


def _ellipse(
    a: float, b: float, *, rotvec: tuple[float, float, float] = (0.3, -0.2, 0.5),
    center: tuple[float, float, float] = (0.1, -0.05, 0.4),
) -> Ellipse3D:  # fmt: skip
    rot = Rotation.from_rotvec(rotvec).as_matrix()
    return Ellipse3D(np.array(center), a, b, rot[:, 0], rot[:, 1])


def _with_perimeter(ratio: float, perimeter: float = OMEGA, **kw: object) -> Ellipse3D:
    e = _ellipse(1.0, ratio, **kw)  # type: ignore[arg-type]
    s = perimeter / e.perimeter
    return Ellipse3D(e.center, s * e.a, s * e.b, e.u, e.v)


def _equal_arc(e: Ellipse3D, n: int, offset: float = 0.0) -> np.ndarray:
    """Equal arc-length samples of e by brute force on a dense polygon."""
    dense = e.point_at(np.linspace(0.0, 2.0 * np.pi, 200_001))
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = (offset + np.arange(n) * cum[-1] / n) % cum[-1]
    theta = np.interp(s, cum, np.linspace(0.0, 2.0 * np.pi, 200_001))
    return e.point_at(theta)


# ---------------------------------------------------------------- chamfer_distance


def _chamfer_brute(p: np.ndarray, q: np.ndarray) -> float:
    d = cdist(p, q)
    return float(d.min(axis=1).mean() + d.min(axis=0).mean())


@pytest.mark.parametrize(("n", "m"), [(1, 1), (7, 50), (300, 200), (2000, 1000), (2100, 2100)])
def test_chamfer_matches_brute_force(n: int, m: int) -> None:
    rng = np.random.default_rng(n + m)
    p = rng.normal(size=(n, 3))
    q = rng.normal(size=(m, 3)) + 0.3
    assert chamfer_distance(p, q) == pytest.approx(_chamfer_brute(p, q), rel=1e-12)


def test_chamfer_symmetric_and_zero_on_identical_sets() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(30, 3))
    q = rng.normal(size=(40, 3))
    assert chamfer_distance(p, q) == pytest.approx(chamfer_distance(q, p), rel=1e-14)
    assert chamfer_distance(p, p) == 0.0


@pytest.mark.parametrize(
    ("p", "q"),
    [
        (np.zeros((0, 3)), np.zeros((3, 3))),
        (np.zeros((3, 2)), np.zeros((3, 3))),
        (np.array([[0.0, np.nan, 0.0]]), np.zeros((3, 3))),
        (np.zeros((3, 3)), np.zeros(3)),
    ],
)
def test_chamfer_bad_input(p: np.ndarray, q: np.ndarray) -> None:
    with pytest.raises(ValueError, match=r"\b[pq]\b"):
        chamfer_distance(p, q)


# ---------------------------------------------------------------- Ellipse3D


@pytest.mark.parametrize("ratio", [1.0, 0.8, 0.5, 0.2, 0.03])
def test_perimeter_matches_dense_polygon(ratio: float) -> None:
    e = _ellipse(0.15, 0.15 * ratio)
    pts = e.points(400_000)
    poly = float(np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1).sum())
    assert e.perimeter == pytest.approx(poly, rel=1e-9)
    # a < b is allowed and symmetric
    assert Ellipse3D(e.center, e.b, e.a, e.u, e.v).perimeter == pytest.approx(e.perimeter)


def test_ellipse_points_and_normal() -> None:
    e = _ellipse(0.2, 0.1)
    pts = e.points(8)
    assert pts.shape == (8, 3)
    np.testing.assert_allclose(pts[0], e.center + 0.2 * e.u)
    np.testing.assert_allclose(pts[2], e.center + 0.1 * e.v, atol=1e-15)
    np.testing.assert_allclose(e.normal, np.cross(e.u, e.v))
    np.testing.assert_allclose((pts - e.center) @ e.normal, 0.0, atol=1e-15)


def test_ellipse_distance_matches_dense_sampling() -> None:
    e = _ellipse(0.2, 0.07)
    rng = np.random.default_rng(3)
    q = e.center + rng.normal(scale=0.15, size=(200, 3))
    q = np.vstack([q, e.center, e.points(5) + 1e-3 * e.normal])
    dense = e.points(200_000)
    brute = np.array([np.min(np.linalg.norm(dense - p, axis=1)) for p in q])
    np.testing.assert_allclose(e.distance(q), brute, atol=1e-8)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"center": [0.0, 0.0], "a": 1.0, "b": 1.0, "u": [1, 0, 0], "v": [0, 1, 0]},
        {"center": [0.0, 0.0, np.nan], "a": 1.0, "b": 1.0, "u": [1, 0, 0], "v": [0, 1, 0]},
        {"center": [0.0, 0.0, 0.0], "a": -1.0, "b": 1.0, "u": [1, 0, 0], "v": [0, 1, 0]},
        {"center": [0.0, 0.0, 0.0], "a": 1.0, "b": 0.0, "u": [1, 0, 0], "v": [0, 1, 0]},
        {"center": [0.0, 0.0, 0.0], "a": 1.0, "b": 1.0, "u": [2, 0, 0], "v": [0, 1, 0]},
        {"center": [0.0, 0.0, 0.0], "a": 1.0, "b": 1.0, "u": [1, 0, 0], "v": [0.1, 1, 0]},
    ],
)
def test_ellipse_bad_input(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError, match=r"center|\ba\b|\bb\b|\bu\b|\bv\b"):
        Ellipse3D(**kwargs)  # type: ignore[arg-type]


def test_ellipse_is_frozen_and_readonly() -> None:
    e = _ellipse(0.2, 0.1)
    with pytest.raises(AttributeError):
        e.a = 3.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        e.center[0] = 1.0


def test_projection_cost_is_paper_j2() -> None:
    e = _ellipse(0.12, 0.09)
    x = realistic_rim(24, rng=5)
    assert projection_cost(e, x) == pytest.approx(chamfer_distance(e.points(2000), x) ** 2)
    with pytest.raises(TypeError, match="ellipse"):
        projection_cost("nope", x)  # type: ignore[arg-type]


# ---------------------------------------------------------------- fit_ellipse3d


@pytest.mark.parametrize("ratio", [1.0, 0.6, 0.25])
def test_fit_recovers_exact_ellipse(ratio: float) -> None:
    e = _ellipse(0.14, 0.14 * ratio, rotvec=(1.0, 0.4, -0.3), center=(0.3, 0.2, 0.9))
    pts = e.point_at(np.sort(np.random.default_rng(1).uniform(0.0, 2 * np.pi, 12)))
    f = fit_ellipse3d(pts)
    assert f.a == pytest.approx(e.a, rel=1e-8)
    assert f.b == pytest.approx(e.b, rel=1e-8)
    np.testing.assert_allclose(f.center, e.center, atol=1e-9)
    np.testing.assert_allclose(f.normal, e.normal, atol=1e-8)  # follows the winding
    if ratio < 1.0:
        assert abs(float(f.u @ e.u)) == pytest.approx(1.0, abs=1e-8)
    assert np.max(f.distance(pts)) < 1e-9


def test_fit_normal_follows_order() -> None:
    e = _ellipse(0.14, 0.1)
    pts = e.points(10)
    np.testing.assert_allclose(fit_ellipse3d(pts[::-1]).normal, -e.normal, atol=1e-9)


@pytest.mark.parametrize(
    "pts",
    [
        np.zeros((4, 3)),
        np.column_stack([np.linspace(0, 1, 8), np.linspace(0, 2, 8), np.zeros(8)]),
        np.ones((8, 3)),
        np.full((8, 3), np.nan),
        np.zeros((8, 2)),
    ],
)
def test_fit_bad_input(pts: np.ndarray) -> None:
    with pytest.raises(ValueError, match="points"):
        fit_ellipse3d(pts)


def test_fit_is_ellipse_specific() -> None:
    # the direct fit returns an ellipse even for points on a hyperbola's branches
    t = np.linspace(-1.5, 1.5, 10)
    branch = np.column_stack([np.cosh(t), np.sinh(t), np.zeros_like(t)])
    f = fit_ellipse3d(np.vstack([branch, -branch[::2]]))
    assert f.a >= f.b > 0.0
    assert np.all(np.isfinite(f.center))


# ---------------------------------------------------------------- project_stable


@pytest.mark.parametrize(("ratio", "n_x"), [(1.0, 32), (0.7, 32), (0.45, 20), (0.9, 64)])
def test_project_exact_ellipse_returns_it(ratio: float, n_x: int) -> None:
    e = _with_perimeter(ratio)
    x = _equal_arc(e, n_x, offset=0.013)
    res = project_stable(x, OMEGA)
    assert res.success, res.message
    assert res.ellipse.a == pytest.approx(e.a, rel=1e-6)
    assert res.ellipse.b == pytest.approx(e.b, rel=1e-6)
    np.testing.assert_allclose(res.ellipse.center, e.center, atol=1e-7)
    np.testing.assert_allclose(res.x, x, atol=1e-6)
    assert np.max(e.distance(res.x)) < 1e-7
    assert res.perimeter_ratio == pytest.approx(1.0, abs=1e-12)


def test_project_exact_ellipse_uneven_keypoints() -> None:
    e = _with_perimeter(0.6)
    rng = np.random.default_rng(2)
    theta = (np.arange(30) + rng.uniform(-0.35, 0.35, 30)) * (2 * np.pi / 30)
    res = project_stable(e.point_at(theta), OMEGA, lambda5=0.05)
    assert res.success
    assert np.max(e.distance(res.x)) < 1e-7
    assert res.ellipse.a == pytest.approx(e.a, rel=1e-6)
    # the output is equally spaced in arc length
    seg = np.linalg.norm(np.roll(res.x, -1, axis=0) - res.x, axis=1)
    assert np.ptp(seg) / seg.mean() < 0.05


@pytest.mark.parametrize("seed", [0, 1])
def test_project_noisy_vs_reference(seed: int) -> None:
    x = realistic_rim(32, rng=100 + seed)
    res = project_stable(x, OMEGA)
    ref = reference_project_stable(x, OMEGA)
    assert res.success, res.message
    assert abs(res.perimeter_ratio - 1.0) <= 1e-3
    assert res.center_offset < 0.01
    assert abs(res.ellipse.perimeter / OMEGA - 1.0) <= 1e-3
    # C4 also holds with the paper's χ, the perimeter of the 2000-point polygon
    poly = res.ellipse.points(2000)
    chi = float(np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1).sum())
    assert abs(chi / OMEGA - 1.0) <= 1e-3
    assert projection_cost(res.ellipse, x) <= 1.05 * ref.cost
    # reported cost is J2 up to the sampling of the ellipse->keypoint term
    assert res.cost == pytest.approx(projection_cost(res.ellipse, x), rel=0.02)


def test_project_idempotent() -> None:
    x = realistic_rim(32, rng=7)
    first = project_stable(x, OMEGA)
    second = project_stable(first.x, OMEGA)
    assert second.success
    np.testing.assert_allclose(second.x, first.x, atol=1e-6)
    np.testing.assert_allclose(second.ellipse.center, first.ellipse.center, atol=1e-7)


def test_project_keeps_keypoint_identity() -> None:
    x = realistic_rim(32, rng=8)
    res = project_stable(x, OMEGA)
    # keypoint i of the output matches keypoint i of the input better than any relabelling
    err = [np.sum((res.x - np.roll(x, s, axis=0)) ** 2) for s in range(32)]
    assert int(np.argmin(err)) == 0
    err_rev = [np.sum((res.x - np.roll(x[::-1], s, axis=0)) ** 2) for s in range(32)]
    assert min(err_rev) > err[0]
    spacing = OMEGA / 32
    assert np.max(np.linalg.norm(res.x - x, axis=1)) < spacing
    rev = project_stable(x[::-1], OMEGA)
    np.testing.assert_allclose(rev.x, res.x[::-1], atol=1e-5)
    rolled = project_stable(np.roll(x, 5, axis=0), OMEGA)
    np.testing.assert_allclose(rolled.x, np.roll(res.x, 5, axis=0), atol=1e-5)


def test_project_foot_spacing() -> None:
    x = realistic_rim(32, rng=12)
    arc = project_stable(x, OMEGA)
    foot = project_stable(x, OMEGA, spacing="foot")
    np.testing.assert_allclose(foot.ellipse.center, arc.ellipse.center)
    # each output keypoint is the point of the ellipse nearest to its input keypoint
    np.testing.assert_allclose(
        np.linalg.norm(foot.x - x, axis=1), foot.ellipse.distance(x), atol=1e-9
    )
    assert np.sum((foot.x - x) ** 2) <= np.sum((arc.x - x) ** 2)


def test_project_warm_start() -> None:
    x = realistic_rim(32, rng=9)
    cold = project_stable(x, OMEGA)
    warm = project_stable(x, OMEGA, init=cold.ellipse)
    assert warm.success
    assert warm.iterations <= 2
    # the same optimum: the cost to a relative 1e-5, the rim to the tens of µm that a
    # cost tolerance of 1e-4 leaves along a flat direction of the Chamfer distance
    assert warm.cost <= cold.cost * (1.0 + 1e-5)
    np.testing.assert_allclose(warm.x, cold.x, atol=5e-5)
    # a warm start from a neighbouring shape (a tree node one step away) is as good
    step = np.random.default_rng(10).normal(scale=0.003, size=x.shape)
    other = project_stable(x + step, OMEGA)
    near = project_stable(x, OMEGA, init=other.ellipse)
    assert near.success
    # (near-circular rims have several local minima of the in-plane orientation)
    assert projection_cost(near.ellipse, x) <= 1.05 * projection_cost(cold.ellipse, x)


def test_project_c5_active() -> None:
    # keypoints bunched on one side: the centroid is far from the ellipse centre
    e = _with_perimeter(0.8)
    theta = np.concatenate(
        [np.linspace(0, 1.0, 20), np.linspace(1.2, 2 * np.pi, 8, endpoint=False)]
    )
    x = e.point_at(theta)
    res = project_stable(x, OMEGA, lambda5=0.005)
    assert res.center_offset < 0.005
    assert abs(res.perimeter_ratio - 1.0) <= 1e-3


def test_project_budget_exhausted_reports_failure() -> None:
    x = realistic_rim(32, rng=11)
    res = project_stable(x, OMEGA, max_iter=1, tol=1e-15)
    assert not res.success
    assert res.iterations == 1
    assert res.residual > 0.0
    assert abs(res.perimeter_ratio - 1.0) <= 1e-3 and res.center_offset < 0.01


def test_project_few_points() -> None:
    x = np.array([[0.1, 0.0, 0.0], [-0.05, 0.09, 0.0], [-0.05, -0.09, 0.01]])
    res = project_stable(x, OMEGA)
    assert res.x.shape == (3, 3)
    assert abs(res.perimeter_ratio - 1.0) <= 1e-3 and res.center_offset < 0.01
    # no worse than the paper-faithful reference solver (400 samples to keep it quick; both
    # answers scored with the paper's 2000)
    four = np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [-0.1, 0.0, 0.0], [0.0, -0.1, 0.0]])
    res4 = project_stable(four, OMEGA)
    assert res4.success
    for pts, ours in ((x, res), (four, res4)):
        ref = reference_project_stable(pts, OMEGA, n_samples=400)
        assert projection_cost(ours.ellipse, pts) <= 1.01 * projection_cost(ref.ellipse, pts)


_GOOD = realistic_rim(16, rng=0)


@pytest.mark.parametrize(
    ("x", "perimeter", "kwargs", "match"),
    [
        (np.where(np.arange(48).reshape(16, 3) == 4, np.nan, _GOOD), OMEGA, {}, r"\bx\b"),
        (_GOOD[:, :2], OMEGA, {}, r"\bx\b"),
        (_GOOD[:2], OMEGA, {}, r"\bx\b"),
        (np.zeros((0, 3)), OMEGA, {}, r"\bx\b"),
        (np.tile([[0.1, 0.2, 0.3]], (10, 1)), OMEGA, {}, r"\bx\b"),
        (np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 3.0]), OMEGA, {}, r"\bx\b"),
        (_GOOD, 0.0, {}, "perimeter"),
        (_GOOD, -1.0, {}, "perimeter"),
        (_GOOD, math.nan, {}, "perimeter"),
        (_GOOD, OMEGA, {"lambda4": -1e-3}, "lambda4"),
        (_GOOD, OMEGA, {"lambda5": 0.0}, "lambda5"),
        (_GOOD, OMEGA, {"n_samples": 4}, "n_samples"),
        (_GOOD, OMEGA, {"time_limit": 0.0}, "time_limit"),
        (_GOOD, OMEGA, {"spacing": "even"}, "spacing"),
        (_GOOD, OMEGA, {"max_iter": -1}, "max_iter"),
        (_GOOD, OMEGA, {"tol": 0.0}, r"\btol\b"),
    ],
)
def test_project_bad_input(
    x: np.ndarray, perimeter: float, kwargs: dict[str, object], match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        project_stable(x, perimeter, **kwargs)  # type: ignore[arg-type]


def test_project_bad_init_type() -> None:
    with pytest.raises(TypeError, match="init"):
        project_stable(_GOOD, OMEGA, init="circle")  # type: ignore[arg-type]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_project_vs_scipy_slsqp_saddled(seed: int) -> None:
    # the independent reference: SciPy's SLSQP on the paper's 11 raw parameters (PCA
    # start, 2000 samples, C4 on the 2000-point polygon, C5, orthonormality), default ftol
    x = saddled_rim(30, rng=7000 + seed)
    ref = reference_project_stable(x, OMEGA, rtol=None)
    res = project_stable(x, OMEGA)
    assert res.success, res.message
    assert projection_cost(res.ellipse, x) <= 1.05 * ref.cost
    # C4 exact: on the exact perimeter and on the paper's polygon χ; C5 strict
    assert abs(res.ellipse.perimeter / OMEGA - 1.0) <= 1e-3
    poly = res.ellipse.points(2000)
    chi = float(np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1).sum())
    assert abs(chi / OMEGA - 1.0) <= 1e-3
    assert float(np.linalg.norm(res.ellipse.center - x.mean(axis=0))) < 0.01
    # the output rim lies on the ellipse
    assert np.max(res.ellipse.distance(res.x)) < 1e-7


def test_project_check_false_same_answer() -> None:
    x = saddled_rim(30, rng=11)
    on = project_stable(x, OMEGA)
    off = project_stable(x, OMEGA, check=False)
    np.testing.assert_array_equal(off.x, on.x)
    assert off.cost == on.cost and off.iterations == on.iterations
    warm = project_stable(x + 1e-3, OMEGA, init=on.ellipse, check=False)
    np.testing.assert_array_equal(warm.x, project_stable(x + 1e-3, OMEGA, init=on.ellipse).x)
    # collinear points are still refused without the checks
    with pytest.raises(ValueError, match=r"\bx\b"):
        project_stable(np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 3.0]), OMEGA, check=False)


def _texts(record: pytest.WarningsRecorder) -> str:
    return "\n".join(str(w.message) for w in record)


def test_project_millimetres_warn_and_fail() -> None:
    x = saddled_rim(30, rng=12)
    with pytest.warns(UnitsWarning) as rec:
        res = project_stable(x * 1000.0, OMEGA)
    assert "diameter of x" in _texts(rec) and "millimetres" in _texts(rec)
    assert not res.success
    assert "units" in res.message and "metres" in res.message
    # C4 and C5 still hold: the answer is an ellipse of perimeter ω at the centroid
    assert abs(res.perimeter_ratio - 1.0) <= 1e-3 and res.center_offset < 0.01
    with pytest.warns(UnitsWarning) as rec:
        res = project_stable(x, 680.0, lambda5=10.0)
    assert "perimeter" in _texts(rec) and "millimetres" in _texts(rec)
    assert not res.success and "units" in res.message
    # both in millimetres: consistent sizes, so it converges, but both lengths are flagged
    with pytest.warns(UnitsWarning) as rec:
        res = project_stable(x * 1000.0, 680.0, lambda5=10.0)
    assert res.success, res.message
    assert "perimeter" in _texts(rec) and "diameter of x" in _texts(rec)
    # metres: silent
    with no_soibag_warning():
        assert project_stable(x, OMEGA).success


def test_stable_projection_repr_is_one_line() -> None:
    res = project_stable(saddled_rim(30, rng=13), OMEGA)
    text = repr(res)
    assert "\n" not in text and len(text) < 300
    assert text.startswith("StableProjection(x=array(30, 3), ellipse=Ellipse3D(...)")
    assert "success=True" in text


@pytest.mark.parametrize("eta", [0.0, 1e-7, 3e-4, -0.02, 0.3, -0.9, 2.0, 3.5])
def test_shape_scale_matches_finite_differences(eta: float) -> None:
    # k makes the perimeter of (k e^η, k e^-η) equal ω; κ = d ln k / dη, here by central
    # differences of the exact perimeter
    from soibag.geometry import ellipse_perimeter

    def log_k(e: float) -> float:
        return math.log(OMEGA / ellipse_perimeter(math.exp(e), math.exp(-e)))

    k, kappa = _shape_scale(eta, OMEGA)
    assert ellipse_perimeter(k * math.exp(eta), k * math.exp(-eta)) == pytest.approx(OMEGA)
    h = 1e-5
    assert kappa == pytest.approx((log_k(eta + h) - log_k(eta - h)) / (2 * h), abs=1e-8)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n_x=st.integers(3, 64),
    perimeter=st.floats(0.1, 3.0),
    lambda5=st.floats(1e-4, 0.05),
    lambda4=st.sampled_from([0.0, 1e-3, 0.02]),
    noise=st.floats(0.0, 0.01),
    deform=st.floats(0.0, 3.0),
)
def test_property_constraints_hold(
    seed: int, n_x: int, perimeter: float, lambda5: float, lambda4: float, noise: float,
    deform: float,
) -> None:  # fmt: skip
    x = realistic_rim(n_x, perimeter * (0.9 + 0.2 * (seed % 7) / 6), noise=noise,
                      deform=deform, rng=seed)  # fmt: skip
    res = project_stable(x, perimeter, lambda4=lambda4, lambda5=lambda5)
    assert res.x.shape == (n_x, 3)
    assert np.all(np.isfinite(res.x))
    assert res.cost >= 0.0 and np.isfinite(res.cost)
    # C4 and C5 hold by construction, whether or not the solver converged
    assert abs(res.ellipse.perimeter / perimeter - 1.0) <= lambda4 + 1e-12
    assert np.linalg.norm(res.ellipse.center - x.mean(axis=0)) < lambda5
    assert res.perimeter_ratio == pytest.approx(res.ellipse.perimeter / perimeter)
    assert np.max(res.ellipse.distance(res.x)) < 1e-7


@settings(max_examples=40, deadline=None)
@given(
    pts=st.lists(
        st.tuples(*[st.floats(-0.3, 0.3, allow_nan=False)] * 3), min_size=3, max_size=40
    ),
    perimeter=st.floats(0.05, 3.0),
)
def test_property_arbitrary_points(pts: list[tuple[float, float, float]], perimeter: float) -> None:
    x = np.array(pts)
    centred = x - x.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if s[0] == 0.0 or s[1] <= 1e-9 * s[0]:
        with pytest.raises(ValueError, match=r"\bx\b"):
            project_stable(x, perimeter)
        return
    res = project_stable(x, perimeter)
    assert np.all(np.isfinite(res.x)) and np.isfinite(res.cost)
    assert abs(res.ellipse.perimeter / perimeter - 1.0) <= 1e-3 + 1e-12
    assert res.center_offset < 0.01
    assert res.time_s < 1.0


# ---------------------------------------------------------------- benchmark smoke


def test_benchmark_quick_smoke() -> None:
    # what the benchmark measured, not only its labels: faster than the reference, at most
    # 5 % above its J2, every answer meeting C4 and C5, the warm start as good as cold
    bench = measure(quick=True)
    assert bench.quick and bench.groups() == [("saddled", 30)]
    for case in bench.cases:
        assert case.speedup > 1.0 and case.speedup_converged > 1.0, case
        assert case.cost_ratio <= 1.05, case
        assert case.ours_ok, case
        assert case.ref_c4_violation < 1e-6, case
    assert bench.median_speedup("saddled", 30) > 1.0
    assert bench.median_speedup("saddled", 30, converged=True) > 1.0
    assert bench.warm.all_ok
    assert bench.warm.worst_cost_ratio <= 1.05
    report = bench.to_text()
    assert "saddled n_x = 30" in report and "C4/C5/success failures: 0" in report


@pytest.mark.parametrize("ratio", [0.05, 0.002])
def test_project_flat_ellipse(ratio: float) -> None:
    # a nearly degenerate (flat) ellipse is still recovered: axis ratio and perimeter
    e = _with_perimeter(ratio)
    res = project_stable(_equal_arc(e, 32), OMEGA)
    assert res.success, res.message
    assert res.ellipse.b / res.ellipse.a == pytest.approx(ratio, rel=1e-4)
    assert np.max(e.distance(res.x)) < 1e-6


def test_ellipse_methods_bad_input() -> None:
    e = _ellipse(0.2, 0.1)
    with pytest.raises(ValueError, match=r"\bn\b"):
        e.points(2)
    with pytest.raises(TypeError, match=r"\bn\b"):
        e.points(10.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="theta"):
        e.point_at([0.0, np.nan])
    with pytest.raises(ValueError, match="theta"):
        e.point_at(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="points"):
        e.distance(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="points"):
        e.distance(np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"\bx\b"):
        projection_cost(e, np.full((4, 3), np.inf))
    with pytest.raises(ValueError, match="n_samples"):
        projection_cost(e, np.zeros((4, 3)), n_samples=1)


def test_project_reports_a_non_finite_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    import soibag.stable_projection as sp

    real = sp._canonical

    def broken(*args: object) -> tuple[Ellipse3D, np.ndarray]:
        e, t = real(*args)  # type: ignore[arg-type]
        return Ellipse3D(np.full(3, np.nan), e.a, e.b, e.u, e.v, check=False), t

    monkeypatch.setattr(sp, "_canonical", broken)
    res = project_stable(realistic_rim(16, rng=1), OMEGA)
    assert not res.success
    assert "constraint check failed" in res.message


def test_benchmark_helpers_bad_input() -> None:
    with pytest.raises(ValueError, match="n_x"):
        realistic_rim(2)
    with pytest.raises(ValueError, match="perimeter"):
        realistic_rim(16, -0.5)
    with pytest.raises(ValueError, match="noise"):
        realistic_rim(16, noise=-1e-3)
    with pytest.raises(ValueError, match=r"\bx\b"):
        reference_project_stable(np.full((8, 3), np.nan), OMEGA)
    with pytest.raises(ValueError, match="perimeter"):
        reference_project_stable(realistic_rim(8, rng=0), 0.0)
    with pytest.raises(ValueError, match="rtol"):
        reference_project_stable(realistic_rim(8, rng=0), OMEGA, rtol=0.0)
    with pytest.raises(ValueError, match="maxiter"):
        reference_project_stable(realistic_rim(8, rng=0), OMEGA, maxiter=0)
    for kwargs, name in (
        ({"n_x": 2}, "n_x"),
        ({"perimeter": 0.0}, "perimeter"),
        ({"noise": -1e-3}, "noise"),
        ({"saddle": -1e-3}, "saddle"),
        ({"tilt": math.nan}, "tilt"),
    ):
        with pytest.raises(ValueError, match=name):
            saddled_rim(**kwargs)  # type: ignore[arg-type]


def test_saddled_rim_has_the_rim_length() -> None:
    # without noise, densely sampled: a closed curve of length ω with a saddle's height
    x = saddled_rim(20_000, OMEGA, noise=0.0, saddle=0.01, rng=4)
    length = float(np.linalg.norm(np.roll(x, -1, axis=0) - x, axis=1).sum())
    assert length == pytest.approx(OMEGA, rel=1e-4)
    centred = x - x.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][2]
    height = float(np.ptp(centred @ normal))
    assert 0.005 < height < 0.035  # 2 h with h in [0.005, 0.015], seen from the LS plane
    np.testing.assert_array_equal(saddled_rim(30, rng=1), saddled_rim(30, rng=1))


def test_ellipse_with_a_below_b() -> None:
    # the same curve named with a < b: same distances, perimeter and projection warm start
    e = _with_perimeter(0.6)
    swapped = Ellipse3D(e.center, e.b, e.a, e.v, -e.u)
    rng = np.random.default_rng(6)
    q = e.center + rng.normal(scale=0.1, size=(50, 3))
    np.testing.assert_allclose(swapped.distance(q), e.distance(q), atol=1e-12)
    assert swapped.perimeter == pytest.approx(e.perimeter, rel=1e-14)
    x = realistic_rim(24, rng=13)
    cold = project_stable(x, OMEGA)
    warm = project_stable(x, OMEGA, init=Ellipse3D(cold.ellipse.center, cold.ellipse.b,
                                                   cold.ellipse.a, cold.ellipse.v,
                                                   -cold.ellipse.u))
    assert warm.success and warm.ellipse.a >= warm.ellipse.b
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-5)


# ---------------------------------------------------------------- one implementation


def test_engine_argument_is_gone() -> None:
    # the numba engine is retired (issue 17): passing engine= is an error naming it
    from soibag.planning import ProjectionConfig

    x = saddled_rim(30, rng=1)
    with pytest.raises(TypeError, match="engine"):
        project_stable(x, OMEGA, engine="numpy")  # type: ignore[call-arg]
    with pytest.raises(TypeError, match="engine"):
        ProjectionConfig(engine="numpy")  # type: ignore[call-arg]
    with pytest.raises(TypeError, match="engine"):
        _with_perimeter(0.5).equal_arc_keypoints([0.0, 1.0], engine="numpy")  # type: ignore[call-arg]


def test_importing_soibag_does_not_import_numba() -> None:
    import subprocess
    import sys

    code = (
        "import sys, soibag, soibag.stable_projection, soibag.geometry, soibag.planning;"
        "sys.exit(1 if 'numba' in sys.modules else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
