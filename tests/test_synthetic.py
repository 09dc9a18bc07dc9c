"""Tests of soibag.synthetic: rim curves, rim clouds and rendered RGB-D frames."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import no_soibag_warning
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from soibag.errors import UnitsWarning
from soibag.synthetic import RimCloud, RimCurve, sample_rim_cloud


def _dist(points: np.ndarray, dense: np.ndarray) -> np.ndarray:
    return np.asarray(cKDTree(dense).query(points)[0])


def _length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1).sum())


@pytest.mark.parametrize(
    ("perimeter", "aspect", "saddle", "sag"),
    [(0.68, 0.6, 0.01, 0.008), (0.5, 1.0, 0.0, 0.0), (0.9, 0.3, 0.03, 0.02)],
)
def test_perimeter_is_exact(perimeter: float, aspect: float, saddle: float, sag: float) -> None:
    c = RimCurve(perimeter=perimeter, aspect=aspect, saddle=saddle, sag=sag)
    assert _length(c.points(20000)) == pytest.approx(perimeter, rel=1e-5)
    assert c.b == pytest.approx(aspect * c.a)


def test_flat_circle_closed_form() -> None:
    c = RimCurve(perimeter=0.6, aspect=1.0, saddle=0.0, sag=0.0, center=np.array([0.1, 0.2, 0.3]))
    r = 0.6 / (2 * np.pi)
    assert c.a == pytest.approx(r, rel=1e-6)
    p = c.points(360)
    np.testing.assert_allclose(np.linalg.norm(p - c.center, axis=1), r, rtol=1e-6)
    np.testing.assert_allclose(p[:, 2], 0.3)


def test_saddle_and_sag_heights() -> None:
    c = RimCurve(saddle=0.01, sag=0.008, center=np.zeros(3))
    z = c.at([0.0, np.pi / 2, np.pi, 3 * np.pi / 2])[:, 2]
    # z = saddle cos 2θ − sag sin²θ (1 + sin θ)/2
    np.testing.assert_allclose(z, [0.01, -0.01 - 0.008, 0.01, -0.01], atol=1e-12)


def test_nodes_even_ccw_from_theta_zero() -> None:
    rot = Rotation.from_rotvec([0.0, 0.0, 0.7]).as_matrix()
    c = RimCurve(rotation=rot)
    n = c.nodes(40)
    e = np.linalg.norm(np.roll(n, -1, axis=0) - n, axis=1)
    assert e.std() / e.mean() < 3e-3  # equal arcs; chords shrink a little where curved
    np.testing.assert_allclose(n[0], c.at([0.0])[0])
    x, y = n[:, 0], n[:, 1]
    assert np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0.0
    t = c.tangents([0.0])[0]
    assert np.linalg.norm(t) == pytest.approx(1.0)
    assert float(t @ (n[1] - n[0])) > 0.0


def test_moved_composes() -> None:
    c = RimCurve()
    rot = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    m = c.moved(translation=(0.01, 0.0, 0.0), rotation=rot, aspect=0.5)
    assert m.aspect == 0.5 and m.perimeter == c.perimeter
    np.testing.assert_allclose(m.center, c.center + np.array([0.01, 0.0, 0.0]))
    np.testing.assert_allclose(m.rotation, rot @ c.rotation)
    with pytest.raises(TypeError):
        c.moved(colour=1.0)


def test_sample_rim_cloud_ground_truth() -> None:
    c = RimCurve()
    rc = sample_rim_cloud(c, 3000, n_outliers=300, n_nodes=32, tube_radius=0.003, noise=0.0, rng=1)
    assert isinstance(rc, RimCloud)
    assert rc.points.shape == (3300, 3) and rc.is_outlier.sum() == 300
    assert rc.nodes.shape == (32, 3) and rc.node_visible.all()
    rim = rc.points[~rc.is_outlier]
    d = _dist(rim, c.points(50000))
    # on the tube surface (dense polyline chords make it a little less)
    assert np.all(d < 0.003 + 1e-4) and np.median(d) > 0.0029
    lo = rc.dense.min(axis=0) - 0.05
    hi = rc.dense.max(axis=0) + 0.05
    out = rc.points[rc.is_outlier]
    assert np.all(out >= lo) and np.all(out <= hi)
    same = sample_rim_cloud(
        c, 3000, n_outliers=300, n_nodes=32, tube_radius=0.003, noise=0.0, rng=1
    )
    np.testing.assert_array_equal(same.points, rc.points)


def test_noise_level() -> None:
    c = RimCurve()
    rc = sample_rim_cloud(c, 8000, n_outliers=0, tube_radius=0.0, noise=0.002, rng=2)
    d = _dist(rc.points, c.points(50000))
    # distance to the curve of 3-D Gaussian noise: 2-D (normal-plane) Rayleigh, mean σ√(π/2)
    assert d.mean() == pytest.approx(0.002 * np.sqrt(np.pi / 2), rel=0.05)


def test_occluded_arc() -> None:
    c = RimCurve()
    rc = sample_rim_cloud(
        c, 4000, n_outliers=0, n_nodes=40, tube_radius=0.0, noise=0.0, occlusion=(0.9, 0.25), rng=3
    )
    hidden = ~rc.node_visible
    assert hidden.sum() == 10
    assert hidden[36:].all() and hidden[:6].all() and not hidden[6:36].any()
    # no point near the middle of the hidden arc, points everywhere else
    d_mid = np.linalg.norm(rc.points - rc.nodes[1], axis=1)
    assert d_mid.min() > 0.03
    d_vis = np.linalg.norm(rc.points - rc.nodes[20], axis=1)
    assert d_vis.min() < 0.003


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="perimeter"):
        RimCurve(perimeter=0.0)
    with pytest.raises(ValueError, match="aspect"):
        RimCurve(aspect=0.0)
    with pytest.raises(ValueError, match="aspect"):
        RimCurve(aspect=1.5)
    with pytest.raises(ValueError, match="center"):
        RimCurve(center=np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="rotation"):
        RimCurve(rotation=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="saddle"):
        RimCurve(saddle=0.5)
    c = RimCurve()
    with pytest.raises(TypeError, match="curve"):
        sample_rim_cloud("ring", 10)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_points"):
        sample_rim_cloud(c, 0)
    with pytest.raises(ValueError, match="noise"):
        sample_rim_cloud(c, 10, noise=-1.0)
    with pytest.raises(ValueError, match="occlusion"):
        sample_rim_cloud(c, 10, occlusion=(0.0, 1.0))
    with pytest.raises(TypeError, match="rng"):
        sample_rim_cloud(c, 10, rng="seed")  # type: ignore[arg-type]


def test_lengths_in_millimetres_warn() -> None:
    with no_soibag_warning():
        RimCurve()
    with pytest.warns(UnitsWarning, match="perimeter = 680 m.*millimetres"):
        curve = RimCurve(perimeter=680.0, saddle=10.0, sag=8.0)
    with pytest.warns(UnitsWarning, match="tube_radius = 3 m"):
        sample_rim_cloud(curve, 100, n_outliers=0, tube_radius=3.0, rng=0)


def test_reprs_are_one_line() -> None:
    rc = sample_rim_cloud(RimCurve(), 100, n_outliers=10, rng=0)
    assert repr(rc).startswith("RimCloud(points=array(110, 3)") and "\n" not in repr(rc)
    assert repr(RimCurve()).startswith("RimCurve(perimeter=0.68, aspect=0.6")
