"""Tests of soibag.objects: catalogue geometry, bottom outlines, signed distances, loading."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import trimesh
from helpers import no_soibag_warning

from soibag.errors import UnitsWarning
from soibag.objects import BaggableObject, catalogue, load_object

PAPER_OBJECTS = ("coffee_box", "canned_pineapple", "grapefruit", "triangular_prism")


def signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def test_catalogue_contents() -> None:
    cat = catalogue()
    assert set(PAPER_OBJECTS) <= set(cat)
    assert len(cat) >= 6
    for name, obj in cat.items():
        assert obj.name == name
        assert obj.mesh.is_watertight
        assert obj.bottom_height == pytest.approx(0.40)
        # realistic size: fits a 0.68 m rim, bigger than 3 cm
        extent = obj.bounds[1] - obj.bounds[0]
        assert np.all(extent > 0.03) and np.all(extent < 0.30)
    assert catalogue() is not cat  # a fresh dict each call


@pytest.mark.parametrize("name", list(catalogue()))
def test_bottom_vertices_coplanar_ccw(name: str) -> None:
    obj = catalogue()[name]
    v = obj.bottom_vertices()
    assert v.ndim == 2 and v.shape[1] == 3 and len(v) >= 3
    np.testing.assert_allclose(v[:, 2], 0.40, atol=1e-12)
    assert signed_area(v[:, :2]) > 0
    # every mesh vertex projects inside (or on) the outline
    from matplotlib.path import Path as MplPath

    inside = MplPath(v[:, :2]).contains_points(
        np.asarray(obj.mesh.vertices)[:, :2], radius=1e-9
    ) | np.isclose(
        np.min(
            np.linalg.norm(np.asarray(obj.mesh.vertices)[:, None, :2] - v[None, :, :2], axis=2),
            axis=1,
        ),
        0.0,
        atol=1e-9,
    )
    assert inside.all()


def test_box_bottom_face() -> None:
    v = catalogue()["coffee_box"].bottom_vertices()
    expected = {(sx * 0.05, sy * 0.03) for sx in (-1, 1) for sy in (-1, 1)}
    got = {(round(x, 9), round(y, 9)) for x, y in v[:, :2]}
    assert got == {(round(x, 9), round(y, 9)) for x, y in expected}


def test_sphere_outline_is_equator_at_pole_height() -> None:
    g = catalogue()["grapefruit"]
    v = g.bottom_vertices()
    r = np.linalg.norm(v[:, :2], axis=1)
    assert r.max() == pytest.approx(0.055, rel=1e-9)
    assert r.min() > 0.055 * 0.97  # icosphere tessellation
    np.testing.assert_allclose(v[:, 2], 0.40, atol=1e-12)


@pytest.mark.parametrize("name", list(catalogue()))
def test_signed_distance_against_trimesh(name: str) -> None:
    obj = catalogue()[name]
    rng = np.random.default_rng(0)
    p = obj.centroid + rng.normal(scale=0.07, size=(400, 3))
    d, n = obj.signed_distance_and_normal(p)
    ref = -trimesh.proximity.signed_distance(obj.mesh, p)  # trimesh: positive inside
    # analytic shapes vs their tessellation: the tessellation error of a 64-gon / icosphere
    np.testing.assert_allclose(d, ref, atol=3e-4)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    np.testing.assert_array_equal(obj.contains(p), d < 0)


@pytest.mark.parametrize(
    "name", ["coffee_box", "canned_pineapple", "grapefruit", "triangular_prism"]
)
def test_normal_is_gradient(name: str) -> None:
    obj = catalogue()[name]
    rng = np.random.default_rng(1)
    p = obj.centroid + rng.normal(scale=0.06, size=(300, 3))
    _, n = obj.signed_distance_and_normal(p)
    eps = 1e-7
    g = np.column_stack(
        [
            (obj.signed_distance(p + eps * e) - obj.signed_distance(p - eps * e)) / (2 * eps)
            for e in np.eye(3)
        ]
    )
    np.testing.assert_allclose(g, n, atol=1e-5)


def _segment_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from 2-D points q (N, 2) to the segment a-b."""
    e = b - a
    t = np.clip(((q - a) @ e) / (e @ e), 0.0, 1.0)
    return np.linalg.norm(q - a - t[:, None] * e, axis=1)


def test_water_bottle_distance_against_its_profile() -> None:
    # independent reference: the bottle is its (r, z) profile revolved about the z axis, so
    # the distance to it is the 2-D distance to the profile in the point's (r, z) half-plane
    # (48 sections: tessellation error r·(1 − cos(π/48)) < 0.1 mm)
    profile = np.array(
        [
            [0.030, 0.0],
            [0.033, 0.008],
            [0.033, 0.150],
            [0.020, 0.190],
            [0.012, 0.200],
            [0.012, 0.230],
            [0.0, 0.230],
        ]
    )
    surface = np.vstack([[0.0, 0.0], profile])  # the axis itself is not surface
    obj = catalogue()["water_bottle"]
    rng = np.random.default_rng(4)
    p = np.column_stack(
        [rng.normal(0.0, 0.03, 500), rng.normal(0.0, 0.03, 500), rng.uniform(0.37, 0.66, 500)]
    )
    rz = np.column_stack([np.hypot(p[:, 0], p[:, 1]), p[:, 2] - 0.40])
    dist = np.min(
        [_segment_distance(rz, surface[i], surface[i + 1]) for i in range(len(surface) - 1)],
        axis=0,
    )
    from matplotlib.path import Path as MplPath

    inside = MplPath(np.vstack([surface, [0.0, 0.0]])).contains_points(rz)
    ref = np.where(inside, -dist, dist)
    np.testing.assert_allclose(obj.signed_distance(p), ref, atol=2e-4)


def test_milk_carton_distance_against_half_spaces() -> None:
    # independent reference for a convex polytope: inside, the signed distance is the
    # largest of the face-plane distances; outside, that is a lower bound
    obj = catalogue()["milk_carton"]
    hull = obj.mesh.convex_hull
    normals = np.asarray(hull.face_normals)
    offsets = np.einsum("ij,ij->i", normals, np.asarray(hull.triangles_center))
    rng = np.random.default_rng(5)
    p = obj.centroid + rng.normal(scale=0.05, size=(400, 3))
    plane = (p @ normals.T - offsets).max(axis=1)
    d = obj.signed_distance(p)
    np.testing.assert_array_equal(d < 0, plane < 0)
    # trimesh's closest_point itself is off by up to ~0.2 um here: 1 um tolerance
    np.testing.assert_allclose(d[plane < 0], plane[plane < 0], atol=1e-6)
    assert np.all(d[plane >= 0] >= plane[plane >= 0] - 1e-6)


def test_box_distance_closed_form() -> None:
    box = catalogue()["coffee_box"]  # 0.10 x 0.06 x 0.16, bottom centre (0, 0, 0.4)
    p = np.array([[0.0, 0.0, 0.48], [0.08, 0.0, 0.48], [0.08, 0.06, 0.48], [0.0, 0.0, 0.30]])
    np.testing.assert_allclose(
        box.signed_distance(p), [-0.03, 0.03, np.hypot(0.03, 0.03), 0.10], atol=1e-12
    )


def test_translated() -> None:
    obj = catalogue()["canned_pineapple"]
    moved = obj.translated([0.1, 0.0, -0.05])
    p = np.array([[0.1, 0.0, 0.40]])
    assert moved.signed_distance(p)[0] == pytest.approx(obj.signed_distance([[0, 0, 0.45]])[0])
    np.testing.assert_allclose(moved.bounds, obj.bounds + np.array([0.1, 0.0, -0.05]))
    assert moved.bottom_height == pytest.approx(0.35)


def test_load_object_round_trip(tmp_path: Path) -> None:
    mesh = trimesh.creation.box(extents=(80.0, 50.0, 120.0))  # millimetres
    path = tmp_path / "scan_box.stl"
    mesh.export(path)
    obj = load_object(path, scale=1e-3)
    assert obj.name == "scan_box"
    np.testing.assert_allclose(obj.bounds[1] - obj.bounds[0], [0.08, 0.05, 0.12], atol=1e-9)
    assert obj.signed_distance([[0.0, 0.0, 0.0]])[0] == pytest.approx(-0.025)
    with pytest.warns(UnitsWarning, match="millimetres"):  # no scale: a 120 m box
        assert load_object(path, name="box").name == "box"


def test_load_large_mesh(tmp_path: Path) -> None:
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.05)  # 10242 vertices
    path = tmp_path / "ball.ply"
    mesh.export(path)
    obj = load_object(path)
    assert len(obj.mesh.vertices) > 10_000
    v = obj.bottom_vertices()
    assert np.linalg.norm(v[:, :2], axis=1).max() == pytest.approx(0.05, rel=1e-6)


def test_non_watertight_uses_hull(caplog: pytest.LogCaptureFixture) -> None:
    mesh = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    mesh.update_faces(np.arange(len(mesh.faces) - 1))  # a hole
    obj = BaggableObject("open_box", mesh)
    with caplog.at_level(logging.WARNING, logger="soibag.objects"):
        d = obj.signed_distance([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    assert "not watertight" in caplog.text
    np.testing.assert_allclose(d, [-0.05, 0.05], atol=1e-9)


def test_load_object_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="path"):
        load_object(tmp_path / "missing.stl")
    junk = tmp_path / "junk.stl"
    junk.write_text("this is not a mesh")
    with pytest.raises(ValueError, match="path"):
        load_object(junk)
    with pytest.raises(ValueError, match="scale"):
        load_object(junk, scale=0.0)


def test_bad_object_input() -> None:
    with pytest.raises(TypeError, match="mesh"):
        BaggableObject("x", "not a mesh")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="up"):
        BaggableObject("x", trimesh.creation.box(), up=np.zeros(3))
    with pytest.raises(TypeError, match="name"):
        BaggableObject("", trimesh.creation.box())
    bad = trimesh.creation.box()
    bad.vertices[0] = [np.nan, 0.0, 0.0]
    with pytest.raises(ValueError, match="NaN"):
        BaggableObject("nan_box", bad)
    with pytest.raises(ValueError, match="at least 4 vertices"):
        BaggableObject("tri", trimesh.Trimesh(vertices=np.eye(3), faces=[[0, 1, 2]], process=False))
    with pytest.raises(ValueError, match="up"):
        BaggableObject("x", trimesh.creation.box(), up=(0.0, np.inf, 1.0))
    with pytest.raises(ValueError, match="offset"):
        catalogue()["coffee_box"].translated([0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="offset"):
        catalogue()["coffee_box"].translated([0.0, 0.0])
    obj = catalogue()["grapefruit"]
    with pytest.raises(ValueError, match="points"):
        obj.signed_distance(np.array([[np.nan, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="points"):
        obj.signed_distance(np.zeros((3, 2)))
    assert obj.signed_distance(np.zeros((0, 3))).shape == (0,)
    with pytest.raises(ValueError, match="points"):
        obj.contains(np.array([[0.0, np.inf, 0.4]]))
    with pytest.raises(ValueError, match="points"):
        obj.signed_distance_and_normal(np.zeros(3))
    flat = trimesh.Trimesh(
        vertices=[[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], faces=[[0, 1, 2]], process=False
    )
    with pytest.raises(ValueError, match="footprint"):
        BaggableObject("line", flat).bottom_vertices()


def test_catalogue_placement_is_a_constant() -> None:
    from soibag.objects import CATALOGUE_BOTTOM

    with pytest.raises(ValueError):
        CATALOGUE_BOTTOM[2] = 1.0  # module state cannot be changed behind the catalogue
    assert catalogue()["coffee_box"].bottom_height == pytest.approx(0.40)


def test_has_analytic_distance() -> None:
    cat = catalogue()
    assert cat["coffee_box"].has_analytic_distance
    assert cat["grapefruit"].translated([0.1, 0, 0]).has_analytic_distance
    assert not cat["milk_carton"].has_analytic_distance


# ------------------------------------------------------------------ first-hour messages
def test_unknown_catalogue_name_lists_the_known_ones() -> None:
    from soibag.objects import Catalogue

    cat = catalogue()
    assert isinstance(cat, dict) and isinstance(cat, Catalogue)
    with pytest.raises(KeyError, match="banana") as info:
        cat["banana"]
    for name in cat:
        assert name in str(info.value)
    assert cat.get("banana") is None  # .get and `in` behave as for any dict
    assert "banana" not in cat


def test_mesh_in_millimetres_warns(tmp_path: Path) -> None:
    path = tmp_path / "tin.stl"
    trimesh.creation.cylinder(radius=42.0, height=110.0).export(path)
    with pytest.warns(UnitsWarning, match=r"millimetres.*scale=1e-3") as rec:
        load_object(path)
    assert rec[0].filename == __file__  # the user's call, not the library's line
    with no_soibag_warning():
        obj = load_object(path, scale=1e-3)
    assert obj.bounds[1, 2] - obj.bounds[0, 2] == pytest.approx(0.11)


def test_object_repr_is_one_line() -> None:
    text = repr(catalogue()["coffee_box"])
    assert text.startswith("BaggableObject(name='coffee_box', size_cm=(10 x 6 x 16)")
    assert "\n" not in text
