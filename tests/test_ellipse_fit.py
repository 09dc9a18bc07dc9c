"""Tests of bagging SOI generation (Sec. IV-B) against closed forms and brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import OMEGA, no_soibag_warning
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from scipy.special import ellipe

from soibag.ellipse_fit import BaggingSOI, Ellipse2D, bagging_soi, ellipse_perimeter
from soibag.errors import InfeasibleError, UnitsWarning
from soibag.objects import catalogue

PAPER = {"lambda1": 0.85, "lambda2": 0.005, "lambda3": 0.001}
TOL = 1e-6


def polygon_perimeter(e: Ellipse2D, n: int = 200_000) -> float:
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    x = e.a * np.cos(t)
    y = e.b * np.sin(t)
    return float(np.sum(np.hypot(np.diff(x, append=x[0]), np.diff(y, append=y[0]))))


def check_soi(
    soi: BaggingSOI, vertices: np.ndarray, omega: float, lam: dict[str, float], gamma: float = 0.05
) -> None:
    """Check C1–C3, the perimeter, x† and x* from first principles."""
    e, f = soi.ellipse, soi.frame
    local = f.from_world(vertices)
    # C1 from the level function written out here (eq19)
    d = local[:, :2] - e.center
    ca, sa = math.cos(e.angle), math.sin(e.angle)
    fs = ((d[:, 0] * ca + d[:, 1] * sa) / e.a) ** 2 + ((-d[:, 0] * sa + d[:, 1] * ca) / e.b) ** 2
    assert fs.max() <= lam["lambda1"] + TOL
    assert soi.c1 == pytest.approx(fs.max(), abs=1e-9)
    # C2: centre against the vertices' centroid in F_m
    vbar = local.mean(axis=0)
    c2 = float(np.linalg.norm([e.center[0] - vbar[0], e.center[1] - vbar[1], -vbar[2]]))
    assert c2 <= lam["lambda2"] + TOL
    # C3: principal axes by PCA of the ellipse points and of the vertices
    if abs(e.a - e.b) > 1e-6 * e.a:
        pts = e.points(1800)
        eta_e = np.linalg.eigh(np.cov(pts.T))[1][:, -1]
        eta_v = np.linalg.eigh(np.cov(local[:, :2].T))[1][:, -1]
        assert abs(abs(eta_e @ eta_v) - 1) <= lam["lambda3"] + TOL
    # exact perimeter within 0.1 % of omega, by a dense polygon
    assert polygon_perimeter(e) == pytest.approx(omega, rel=1e-3)
    # x† on the ellipse, in the plane, mapped back into the world
    xd_local = f.from_world(soi.x_dagger)
    np.testing.assert_allclose(xd_local[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(e.level(xd_local[:, :2]), 1.0, atol=1e-9)
    # counter-clockwise about the frame's z axis
    ang = np.unwrap(np.arctan2(xd_local[:, 1] - e.center[1], xd_local[:, 0] - e.center[0]))
    assert np.all(np.diff(ang) > 0)
    # x* = x† + gamma a
    np.testing.assert_allclose(soi.x_star, soi.x_dagger + gamma * f.rotation[:, 2], atol=1e-12)


class TestPerimeter:
    def test_circle(self) -> None:
        assert ellipse_perimeter(0.1, 0.1) == pytest.approx(2 * np.pi * 0.1, rel=1e-14)

    def test_known_value(self) -> None:
        # a = 1, b = 0.5: 4.844224110273838 (issue #2; e.g. OEIS A105419 digits 4.8442241102...)
        assert ellipse_perimeter(1.0, 0.5) == pytest.approx(4.844224110273838, rel=1e-13)

    def test_symmetric_and_degenerate(self) -> None:
        assert ellipse_perimeter(0.5, 1.0) == ellipse_perimeter(1.0, 0.5)
        assert ellipse_perimeter(2.0, 0.0) == pytest.approx(8.0)

    def test_paper_formula_error_quoted_in_docs(self) -> None:
        for ratio, err in ((0.5, 0.025), (0.2, 0.078)):
            approx = 2 * np.pi * np.sqrt((1 + ratio**2) / 2)
            assert approx / ellipse_perimeter(1.0, ratio) - 1 == pytest.approx(err, abs=5e-4)

    def test_against_polygon(self) -> None:
        e = Ellipse2D(np.zeros(2), 0.13, 0.04, 0.3)
        assert e.perimeter == pytest.approx(polygon_perimeter(e), rel=1e-9)

    @pytest.mark.parametrize(("a", "b"), [(0.0, 0.1), (-1.0, 0.5), (np.nan, 1.0), (1.0, -0.1)])
    def test_bad_input(self, a: float, b: float) -> None:
        with pytest.raises(ValueError):
            ellipse_perimeter(a, b)

    def test_bad_type(self) -> None:
        with pytest.raises(TypeError):
            ellipse_perimeter("1", 0.5)  # type: ignore[arg-type]

    def test_overflow_is_refused(self) -> None:
        with pytest.raises(ValueError, match="overflows"):
            ellipse_perimeter(1e308, 1e308)
        assert ellipse_perimeter(1e300, 1e-300) == pytest.approx(4e300)  # needle: 4a


class TestEllipse2D:
    def test_points_on_level_one(self) -> None:
        e = Ellipse2D(np.array([0.1, -0.2]), 0.2, 0.05, 0.7)
        pts = e.points(500)
        assert pts.shape == (500, 2)
        np.testing.assert_allclose(e.level(pts), 1.0, atol=1e-12)
        assert e.level(e.center[None, :])[0] == 0.0
        np.testing.assert_allclose(e.major_axis, [math.cos(0.7), math.sin(0.7)])
        assert Ellipse2D(np.zeros(2), 0.05, 0.2, 0.0).major_axis @ [0, 1] == pytest.approx(1.0)

    def test_default_is_paper_1800(self) -> None:
        assert Ellipse2D(np.zeros(2), 1.0, 1.0, 0.0).points().shape == (1800, 2)

    def test_bad_input(self) -> None:
        with pytest.raises(ValueError, match="center"):
            Ellipse2D(np.zeros(3), 1.0, 1.0, 0.0)
        with pytest.raises(ValueError, match="b"):
            Ellipse2D(np.zeros(2), 1.0, 0.0, 0.0)
        with pytest.raises(ValueError, match="angle"):
            Ellipse2D(np.zeros(2), 1.0, 1.0, np.inf)
        with pytest.raises(ValueError, match="xy"):
            Ellipse2D(np.zeros(2), 1.0, 1.0, 0.0).level(np.zeros((3, 3)))
        e = Ellipse2D(np.zeros(2), 1.0, 0.5, 0.0)
        with pytest.raises(ValueError, match="xy"):
            e.level(np.array([[np.nan, 0.0]]))
        with pytest.raises(ValueError, match="xy"):
            e.level(np.zeros((0, 2)))
        with pytest.raises(ValueError, match="n must be at least 1"):
            e.points(0)
        with pytest.raises(TypeError, match="n"):
            e.points(2.5)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="a"):
            Ellipse2D(np.zeros(2), np.nan, 1.0, 0.0)


class TestBaggingSOI:
    @pytest.mark.parametrize("name", list(catalogue()))
    def test_catalogue_paper_parameters(self, name: str) -> None:
        v = catalogue()[name].bottom_vertices()
        soi = bagging_soi(v, OMEGA, 32, **PAPER)
        assert soi.x_dagger.shape == soi.x_star.shape == (32, 3)
        assert soi.success
        check_soi(soi, v, OMEGA, PAPER)
        # the bag rises along +z, in the object's bottom plane
        assert soi.frame.rotation[2, 2] == pytest.approx(1.0)
        np.testing.assert_allclose(soi.x_dagger[:, 2], 0.40, atol=1e-12)

    def test_default_parameters(self) -> None:
        v = catalogue()["coffee_box"].bottom_vertices()
        soi = bagging_soi(v, OMEGA, 20)
        check_soi(soi, v, OMEGA, {"lambda1": 0.87, "lambda2": 0.003, "lambda3": 1e-4})

    def test_elongated_outline_major_axis_along_it(self) -> None:
        v = np.array([[-0.12, -0.02, 0], [0.12, -0.02, 0], [0.12, 0.02, 0], [-0.12, 0.02, 0.0]])
        soi = bagging_soi(v, OMEGA, 16, **PAPER)
        check_soi(soi, v, OMEGA, PAPER)
        assert soi.ellipse.a > 1.3 * soi.ellipse.b
        assert abs(soi.ellipse.major_axis[0]) == pytest.approx(1.0, abs=1e-3)

    @pytest.mark.parametrize("seed", range(3))
    def test_tilted_outline_is_invariant(self, seed: int) -> None:
        v = catalogue()["coffee_box"].bottom_vertices()
        flat = bagging_soi(v, OMEGA, 24, **PAPER)
        rot = Rotation.from_rotvec(np.random.default_rng(seed).normal(size=3) * 0.3).as_matrix()
        tv = (v - v.mean(axis=0)) @ rot.T + np.array([0.3, -0.1, 0.5])
        tilted = bagging_soi(tv, OMEGA, 24, **PAPER)
        check_soi(tilted, tv, OMEGA, PAPER)
        assert tilted.c1 == pytest.approx(flat.c1, abs=1e-6)
        normal = rot[:, 2] * np.sign(rot[2, 2])
        np.testing.assert_allclose(tilted.frame.rotation[:, 2], normal, atol=1e-9)

    def test_non_convex_outline(self) -> None:
        k = np.arange(10)
        r = np.where(k % 2 == 0, 0.07, 0.03)  # a five-pointed star
        ang = k * np.pi / 5
        v = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.full(10, 0.2)])
        soi = bagging_soi(v, OMEGA, 32, **PAPER)
        check_soi(soi, v, OMEGA, PAPER)

    def test_large_outline(self) -> None:
        rng = np.random.default_rng(3)
        t = rng.uniform(0, 2 * np.pi, 10_000)
        rad = 0.04 + 0.01 * np.cos(3 * t) + rng.uniform(-0.002, 0.002, t.size)
        v = np.column_stack([1.5 * rad * np.cos(t), rad * np.sin(t), rng.normal(0, 1e-5, t.size)])
        soi = bagging_soi(v, OMEGA, 40, **PAPER)
        check_soi(soi, v, OMEGA, PAPER)

    @pytest.mark.parametrize("name", ["coffee_box", "triangular_prism"])
    def test_max_margin_against_brute_force(self, name: str) -> None:
        # a vectorised brute-force grid over (k, centre, angle): ours is no worse
        v = catalogue()[name].bottom_vertices()
        soi = bagging_soi(v, OMEGA, 12, **PAPER)
        local = soi.frame.from_world(v)[:, :2]
        vbar = local.mean(axis=0)
        eta = np.linalg.eigh(np.cov(local.T))[1][:, -1]
        k = np.linspace(0.3, 1.0, 141)[:, None, None, None]
        a = OMEGA / (4 * ellipe(1 - k * k))
        g = np.linspace(-0.005, 0.005, 11)
        cx, cy = np.meshgrid(g, g, indexing="ij")
        keep = cx**2 + cy**2 <= 0.005**2
        centres = vbar + np.column_stack([cx[keep], cy[keep]])  # (C, 2)
        base = math.atan2(eta[1], eta[0])
        ang = base + np.linspace(-math.acos(1 - 0.001), math.acos(1 - 0.001), 5)
        d = local[None, :, :] - centres[:, None, :]  # (C, V, 2)
        ca, sa = np.cos(ang)[:, None, None], np.sin(ang)[:, None, None]
        along = d[None, ..., 0] * ca + d[None, ..., 1] * sa  # (A, C, V)
        across = -d[None, ..., 0] * sa + d[None, ..., 1] * ca
        levels = along[None] ** 2 / a**2 + across[None] ** 2 / (k * a) ** 2  # (K, A, C, V)
        best = float(levels.max(axis=-1).min())
        assert soi.c1 <= best + 1e-6

    def test_infeasible_object_too_big(self) -> None:
        v = np.array([[-0.2, -0.2, 0], [0.2, -0.2, 0], [0.2, 0.2, 0], [-0.2, 0.2, 0.0]])
        with pytest.raises(InfeasibleError, match="C1") as info:
            bagging_soi(v, OMEGA, 16)
        assert info.value.constraint == "C1"
        assert info.value.violation is not None and info.value.violation > 0
        assert isinstance(info.value, ValueError)

    def test_tight_lambda1_is_infeasible(self) -> None:
        v = catalogue()["coffee_box"].bottom_vertices()
        with pytest.raises(InfeasibleError, match="C1"):
            bagging_soi(v, OMEGA, 16, lambda1=0.2)

    @pytest.mark.parametrize(
        ("vertices", "perimeter", "n_x", "exc", "match"),
        [
            (np.zeros((2, 3)), 0.68, 16, ValueError, "vertices"),
            (
                np.array([[0, 0, 0], [1, 1, 0], [2, 2, 0.0]]) * 0.01,
                0.68,
                16,
                ValueError,
                "collinear",
            ),
            (np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0.0]]), 0.68, 16, ValueError, "vertices"),
            (np.array([[0, 0, 0], [1, 0, 0], [0, np.inf, 0.0]]), 0.68, 16, ValueError, "vertices"),
            (np.zeros((4, 2)), 0.68, 16, ValueError, "vertices"),
            (np.eye(3) * 0.01, 0.0, 16, ValueError, "perimeter"),
            (np.eye(3) * 0.01, -0.68, 16, ValueError, "perimeter"),
            (np.eye(3) * 0.01, np.nan, 16, ValueError, "perimeter"),
            (np.eye(3) * 0.01, 0.68, 2, ValueError, "n_x"),
            (np.eye(3) * 0.01, 0.68, 16.0, TypeError, "n_x"),
        ],
    )
    def test_bad_input(
        self, vertices: np.ndarray, perimeter: float, n_x: int, exc: type, match: str
    ) -> None:
        with pytest.raises(exc, match=match):
            bagging_soi(vertices, perimeter, n_x)

    def test_bad_bounds(self) -> None:
        v = catalogue()["coffee_box"].bottom_vertices()
        with pytest.raises(ValueError, match="lambda1"):
            bagging_soi(v, OMEGA, 16, lambda1=0.0)
        with pytest.raises(ValueError, match="lambda2"):
            bagging_soi(v, OMEGA, 16, lambda2=-1e-3)
        with pytest.raises(ValueError, match="gamma"):
            bagging_soi(v, OMEGA, 16, gamma=np.nan)
        with pytest.raises(ValueError, match="lambda3"):
            bagging_soi(v, OMEGA, 16, lambda3=-1e-4)
        with pytest.raises(ValueError, match="up"):
            bagging_soi(v, OMEGA, 16, up=(0, 0, 0))
        with pytest.raises(ValueError, match="up"):
            bagging_soi(v, OMEGA, 16, up=(0, np.nan, 1))
        with pytest.raises(TypeError, match="vertices"):
            bagging_soi(None, OMEGA, 16)  # type: ignore[arg-type]

    def test_ellipse_points_in_world(self) -> None:
        v = catalogue()["coffee_box"].bottom_vertices()
        soi = bagging_soi(v, OMEGA, 16, **PAPER)
        pts = soi.ellipse_points(360)
        assert pts.shape == (360, 3)
        local = soi.frame.from_world(pts)
        np.testing.assert_allclose(local[:, 2], 0.0, atol=1e-12)
        np.testing.assert_allclose(soi.ellipse.level(local[:, :2]), 1.0, atol=1e-9)


outline = st.lists(
    st.tuples(st.floats(-0.15, 0.15), st.floats(-0.15, 0.15)), min_size=3, max_size=25
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(xy=outline, perimeter=st.floats(0.1, 1.5), tilt=st.floats(-0.6, 0.6))
def test_property_valid_or_infeasible(
    xy: list[tuple[float, float]], perimeter: float, tilt: float
) -> None:
    pts = np.array(xy)
    centred = pts - pts.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    assume(s[0] > 1e-3 and s[1] > 1e-3 * s[0])  # not (nearly) collinear
    rot = Rotation.from_rotvec([tilt, 0.0, 0.0]).as_matrix()
    v = np.column_stack([pts, np.zeros(len(pts))]) @ rot.T
    # independent reference: ellipses centred on the centroid along the vertices' PCA axis
    # (they meet C2 and C3 exactly), over a fine grid of axis ratios
    eta = np.linalg.eigh(np.cov(centred.T))[1][:, -1]
    along = (centred @ eta) ** 2
    across = (centred @ np.array([-eta[1], eta[0]])) ** 2
    k = np.geomspace(1e-3, 1.0, 400)[:, None]
    a = perimeter / (4 * ellipe(1 - k * k))
    grid_best = float((along / a**2 + across / (k * a) ** 2).max(axis=1).min())
    try:
        soi = bagging_soi(v, perimeter, 12, **PAPER)
    except InfeasibleError as exc:
        assert exc.constraint == "C1" and exc.violation is not None and exc.violation > 0
        # a grid ellipse meeting C1 would prove the refusal wrong
        assert grid_best > PAPER["lambda1"]
        return
    check_soi(soi, v, perimeter, PAPER)
    assert soi.c1 <= grid_best + 1e-9  # the max-margin ellipse is no worse than the grid


def test_regression_polish_kept_at_an_active_bound() -> None:
    # SLSQP stops a hair outside the C3 bound here; the coarse-scan fallback gave
    # c1 = 0.4964, worse than a plain ratio grid at 0.4960 (the polished answer: ~0.447)
    xy = np.array(
        [(0.0, 0.0)] * 5
        + [(0.0, 0.125), (0.0, 0.08984375), (0.125, 0.0), (0.125, 0.0)]
        + [(0.0703125, 0.0), (0.06640625, 0.0), (0.03125, 0.0)]
    )
    v = np.column_stack([xy, np.zeros(len(xy))])
    soi = bagging_soi(v, 1.0, 12, **PAPER)
    check_soi(soi, v, 1.0, PAPER)
    assert soi.c1 < 0.49


@pytest.mark.parametrize("seed", range(2))
def test_cutting_plane_matches_a_full_slsqp_solve(seed: int) -> None:
    # a finely tessellated convex outline (3000 hull vertices: more than SLSQP is given at
    # once) against SLSQP run once on every hull vertex from the same start
    from soibag.ellipse_fit import _polish, _scan_start

    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 2 * np.pi, 3000, endpoint=False)
    ax, ay = rng.uniform(0.04, 0.08), rng.uniform(0.02, 0.05)
    p = 2.0 + rng.uniform(0.0, 2.0)  # superellipse exponent: box-like to ellipse-like
    xy = (
        np.column_stack(
            [
                ax * np.sign(np.cos(t)) * np.abs(np.cos(t)) ** (2 / p),
                ay * np.sign(np.sin(t)) * np.abs(np.sin(t)) ** (2 / p),
            ]
        )
        @ Rotation.from_rotvec([0, 0, rng.uniform(0, np.pi)]).as_matrix()[:2, :2].T
    )
    v = np.column_stack([xy, np.zeros(len(xy))])
    soi = bagging_soi(v, OMEGA, 24, **PAPER)
    check_soi(soi, v, OMEGA, PAPER)
    local = soi.frame.from_world(v)[:, :2]
    vbar = local.mean(axis=0)
    eta = np.linalg.eigh(np.cov(local.T))[1][:, -1]
    alpha = math.atan2(eta[1], eta[0])
    dmax = math.acos(1 - PAPER["lambda3"])
    z0 = _scan_start(local, vbar, alpha, OMEGA)
    z, _ = _polish(local, z0, vbar, alpha, OMEGA, PAPER["lambda2"], dmax)
    full = Ellipse2D(
        z[:2],
        OMEGA / (4 * ellipe(1 - z[2] ** 2)),
        z[2] * OMEGA / (4 * ellipe(1 - z[2] ** 2)),
        alpha + z[3],
    )
    assert soi.c1 <= float(full.level(local).max()) + 1e-9


def test_extreme_scales_raise_clearly_or_solve() -> None:
    v = catalogue()["coffee_box"].bottom_vertices()
    # a rim astronomically smaller than the object: refused by the exact diameter bound
    with pytest.raises(InfeasibleError, match="C1") as info, pytest.warns(UnitsWarning):
        bagging_soi(v, 1e-300, 16)
    assert info.value.violation is not None and info.value.violation > 0
    with pytest.raises(InfeasibleError, match="C1"), pytest.warns(UnitsWarning):
        bagging_soi((v - v.mean(axis=0)) * 1e160, OMEGA, 16)
    # a huge rim around a small object: a valid, finite SOI (no overflow)
    with pytest.warns(UnitsWarning, match="perimeter = 1e\\+300 m"):
        soi = bagging_soi(v, 1e300, 16)
    assert np.all(np.isfinite(soi.x_dagger)) and soi.c1 < 1e-3
    assert soi.perimeter == pytest.approx(1e300, rel=1e-9)
    # the diameter bound is exact: a segment of length omega/2 * sqrt(lambda1) (1 % less)
    # fits, 1 % more does not
    for factor, ok in ((0.99, True), (1.01, False)):
        half = 0.25 * OMEGA * math.sqrt(0.85) * factor
        thin = np.array([[-half, -1e-4, 0], [half, -1e-4, 0], [half, 1e-4, 0], [-half, 1e-4, 0]])
        if ok:
            check_soi(
                bagging_soi(thin, OMEGA, 16, lambda1=0.85, lambda2=0.005, lambda3=0.5),
                thin,
                OMEGA,
                {"lambda1": 0.85, "lambda2": 0.005, "lambda3": 0.5},
            )
        else:
            with pytest.raises(InfeasibleError, match="C1"):
                bagging_soi(thin, OMEGA, 16, lambda1=0.85)


def test_n_x_above_the_dense_sampling_is_refused() -> None:
    v = catalogue()["coffee_box"].bottom_vertices()
    with pytest.raises(ValueError, match="n_x must be at most 1800"):
        bagging_soi(v, OMEGA, 1801)
    assert bagging_soi(v, OMEGA, 1800).x_dagger.shape == (1800, 3)


# ------------------------------------------------------------------ first-hour messages
def test_perimeter_in_millimetres_warns() -> None:
    v = catalogue()["coffee_box"].bottom_vertices()
    with no_soibag_warning():
        bagging_soi(v, 0.68, 32)  # metres: silent
    with pytest.warns(UnitsWarning, match="perimeter = 680 m.*millimetres"):
        bagging_soi(v, 680, 32)  # it still "succeeds": the geometry is scale-free
    with pytest.warns(UnitsWarning) as rec:
        bagging_soi(v * 1000.0, 680, 32)
    assert any("extent of vertices" in str(w.message) and "millimetres" in str(w.message)
               for w in rec)  # fmt: skip


def test_the_two_lambda_sets_are_the_papers() -> None:
    import inspect

    from soibag.ellipse_fit import LAMBDAS_EXPERIMENT, LAMBDAS_METHOD

    # Sec. IV-B: "The default value is lambda1 = 0.87 ... lambda2 = 0.003 ... lambda3 = 0.0001"
    assert tuple(LAMBDAS_METHOD) == (0.87, 0.003, 0.0001)
    # Sec. V-C: "omega = 0.68, lambda1 = 0.85, lambda2 = 0.005, lambda3 = 0.001"
    assert tuple(LAMBDAS_EXPERIMENT) == (0.85, 0.005, 0.001)
    params = inspect.signature(bagging_soi).parameters
    assert tuple(params[k].default for k in LAMBDAS_METHOD._fields) == tuple(LAMBDAS_METHOD)
    v = catalogue()["coffee_box"].bottom_vertices()
    soi = bagging_soi(v, 0.68, 32, **LAMBDAS_EXPERIMENT._asdict())
    assert soi.c1 <= 0.85 + 1e-6 and soi.c2 <= 0.005 + 1e-6 and soi.c3 <= 0.001 + 1e-6


def test_result_repr_is_one_line() -> None:
    soi = bagging_soi(catalogue()["coffee_box"].bottom_vertices(), 0.68, 32)
    text = repr(soi)
    assert text.startswith("BaggingSOI(x_dagger=array(32, 3), x_star=array(32, 3)")
    assert "\n" not in text and len(text) < 300
    assert repr(soi.ellipse).startswith("Ellipse2D(center=array(2), a=")
