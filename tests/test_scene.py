"""Tests of soibag.scene: the exact segment–triangle test, Scene.rim_clear and its band."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from soibag.objects import catalogue
from soibag.scene import Box, Scene, segments_hit_triangles

N = 16


def ring(center: tuple[float, float, float], radius: float, n: int = N,
         tilt: float = 0.0) -> np.ndarray:
    """A regular polygon of ``n`` keypoints, tilted about the x axis by ``tilt`` rad."""
    t = 2.0 * np.pi * np.arange(n) / n
    local = np.column_stack([radius * np.cos(t), radius * np.sin(t), np.zeros(n)])
    rot = Rotation.from_rotvec([tilt, 0.0, 0.0]).as_matrix()
    return local @ rot.T + np.asarray(center)


# ------------------------------------------------------------------------------------------
# The exact segment–triangle primitive against an independent reference
# ------------------------------------------------------------------------------------------


def test_segment_triangle_against_linear_solve() -> None:
    rng = np.random.default_rng(1)
    m = 2000
    q0, q1 = rng.normal(size=(m, 3)), rng.normal(size=(m, 3))
    a, b, c = rng.normal(size=(m, 3)), rng.normal(size=(m, 3)), rng.normal(size=(m, 3))
    got = segments_hit_triangles(q0, q1, a, b, c)
    agree = 0
    for k in range(m):
        # q0 + t (q1 - q0) = a + u (b - a) + v (c - a)
        mat = np.column_stack([q1[k] - q0[k], a[k] - b[k], a[k] - c[k]])
        t, u, v = np.linalg.solve(mat, a[k] - q0[k])
        margins = np.array([t, 1 - t, u, v, 1 - u - v])
        if np.min(np.abs(margins)) < 1e-6:
            continue
        assert got[k] == bool(np.all(margins > 0)), k
        agree += 1
    assert agree > 1900
    assert 0.02 < got.mean() < 0.5
    assert segments_hit_triangles(*(np.zeros((0, 3)),) * 5).shape == (0,)


# ------------------------------------------------------------------------------------------
# rim_clear: hand-built cases
# ------------------------------------------------------------------------------------------

BOX = Box(center=np.array([0.0, 0.0, 0.0]), size=np.array([0.1, 0.1, 0.1]))


def test_rim_around_a_box_obstacle_is_clear() -> None:
    scene = Scene(obstacles=[BOX], bag_depth=0.0)
    assert scene.rim_clear(ring((0, 0, 0), 0.08))  # circumradius of the section is 0.0707
    # the band hanging below surrounds the box without touching it
    assert Scene(obstacles=[BOX], bag_depth=0.2).rim_clear(ring((0, 0, 0.08), 0.08))


def test_rim_cutting_a_box_obstacle() -> None:
    scene = Scene(obstacles=[BOX], bag_depth=0.0)
    assert not scene.rim_clear(ring((0, 0, 0), 0.06))
    assert scene.collision(ring((0, 0, 0), 0.06)) == "obstacle 0"
    # wholly inside the box: the polyline is inside, so it meets the box
    assert not scene.rim_clear(ring((0, 0, 0), 0.02))
    # the second obstacle is named
    far = Box(center=np.array([5.0, 0.0, 0.0]), size=np.ones(3) * 0.1)
    assert Scene(obstacles=[far, BOX], bag_depth=0.0).collision(ring((0, 0, 0), 0.06)) == (
        "obstacle 1"
    )


def test_rim_touching_a_box_obstacle() -> None:
    scene = Scene(obstacles=[BOX], bag_depth=0.0)
    # a square rim whose side lies along the box's top face edge region: touching counts
    touch = ring((0.0, 0.0, 0.05), 0.05 * math.sqrt(2.0), n=4) @ Rotation.from_rotvec(
        [0, 0, math.pi / 4]).as_matrix().T
    assert not scene.rim_clear(touch)
    lifted = touch + np.array([0.0, 0.0, 1e-6])
    assert scene.rim_clear(lifted)


def test_band_below_the_rim_cuts_a_box() -> None:
    above = ring((0, 0, 0.07), 0.03)  # a small rim 2 cm above the box's top
    assert Scene(obstacles=[BOX], bag_depth=0.0).rim_clear(above)
    assert Scene(obstacles=[BOX], bag_depth=0.01).rim_clear(above)
    # a deeper bag reaches the box: its walls pierce the top face, box edges cross nothing,
    # but the band's vertical edges do
    assert not Scene(obstacles=[BOX], bag_depth=0.05).rim_clear(above)
    # a box edge piercing a band triangle while no band edge meets the box
    thin = Box(center=np.array([0.0, 0.0, 0.03]), size=np.array([0.3, 0.004, 0.004]))
    square = ring((0.0, 0.0, 0.05), 0.02 * math.sqrt(2.0), n=4) @ Rotation.from_rotvec(
        [0, 0, math.pi / 4]).as_matrix().T
    scene = Scene(obstacles=[thin], bag_depth=0.1)
    seg, _ = scene.band(square)
    assert not thin.segments_intersect(seg[:, 0], seg[:, 1]).any()
    assert not scene.rim_clear(square)


def test_object_cutting_tests_without_the_footprint_rule() -> None:
    box = catalogue()["coffee_box"]  # 10 x 6 x 16 cm, bottom at z = 0.40
    scene = Scene(box, footprint_rule=False)
    assert scene.rim_clear(ring((0, 0, 0.48), 0.08))  # around the box's middle
    assert scene.collision(ring((0, 0, 0.48), 0.04)) == "object"  # cuts its sides
    assert scene.collision(ring((0, 0, 0.48), 0.01)) == "object"  # inside it
    shallow = Scene(box, bag_depth=0.0, footprint_rule=False)
    assert shallow.rim_clear(ring((0, 0, 0.58), 0.02))  # 2 cm above the top, no bag...
    assert Scene(box, bag_depth=0.01, footprint_rule=False).rim_clear(ring((0, 0, 0.58), 0.02))
    assert scene.collision(ring((0, 0, 0.58), 0.02)) == "object"  # ...an 8 cm bag hits it
    # the non-convex bottle goes through the mesh-containment branch
    bottle = catalogue()["water_bottle"]
    sb = Scene(bottle, footprint_rule=False)
    assert sb.collision(ring((0, 0, 0.50), 0.01)) == "object"
    assert sb.rim_clear(ring((0, 0, 0.50), 0.05))
    # tilted rim through the sphere
    fruit = Scene(catalogue()["grapefruit"], footprint_rule=False)
    assert fruit.collision(ring((0, 0, 0.455), 0.08, tilt=1.2)) == "object"
    assert fruit.rim_clear(ring((0, 0, 0.455), 0.08))


def test_footprint_rule() -> None:
    box = catalogue()["coffee_box"]
    scene = Scene(box)
    assert scene.rim_clear(ring((0, 0, 0.30), 0.1))  # held open below the object
    assert scene.rim_clear(ring((0.2, 0, 0.39), 0.1))  # below and beside
    assert scene.rim_clear(ring((0, 0, 0.40), 0.1))  # in the bottom plane, around it
    assert scene.rim_clear(ring((0, 0, 0.45), 0.1))  # risen around it
    # risen past the bottom beside the object, or off-centre so the outline pokes out
    assert scene.collision(ring((0.25, 0, 0.45), 0.1)) == "footprint"
    assert scene.collision(ring((0.07, 0, 0.41), 0.1)) == "footprint"
    # one keypoint above the bottom is enough to trigger the rule
    tilted = ring((0.2, 0, 0.39), 0.1, tilt=0.2)
    assert tilted[:, 2].max() > 0.40
    assert scene.collision(tilted) == "footprint"
    # a non-convex rim polygon (a notch reaching into the footprint's outline)
    notch = ring((0, 0, 0.45), 0.1)
    notch[4] = [0.0, 0.0, 0.45]
    assert scene.collision(notch) == "footprint"


def test_scene_without_anything_is_always_clear() -> None:
    assert Scene().rim_clear(ring((0, 0, 0), 0.1))


def test_rim_clear_bad_input() -> None:
    scene = Scene(catalogue()["coffee_box"])
    bad = ring((0, 0, 0.3), 0.1)
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="x"):
        scene.rim_clear(bad)
    with pytest.raises(ValueError, match="x"):
        scene.rim_clear(np.zeros((16, 2)))
    with pytest.raises(ValueError, match="x"):
        scene.rim_clear(np.zeros((2, 3)))
    with pytest.raises(TypeError, match="obstacles"):
        Scene(obstacles=[object()])  # type: ignore[list-item]
    with pytest.raises(TypeError, match="obj"):
        Scene(obj="box")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="bag_depth"):
        Scene(bag_depth=-0.1)
    with pytest.raises(ValueError, match="up"):
        Scene(up=np.zeros(3))


@pytest.mark.parametrize("name", ["coffee_box", "grapefruit", "triangular_prism", "water_bottle"])
def test_footprint_rule_implies_the_cutting_tests(name: str) -> None:
    """A rim the rule accepts never cuts the object (why the mesh test can be skipped)."""
    obj = catalogue()[name]
    with_rule = Scene(obj)
    cutting_only = Scene(obj, footprint_rule=False)
    rng = np.random.default_rng(3)
    accepted = rejected_by_cut = 0
    for _ in range(300):
        center = (rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06), rng.uniform(0.33, 0.5))
        rim = ring(center, rng.uniform(0.03, 0.12), tilt=rng.uniform(-0.6, 0.6))
        if with_rule.rim_clear(rim):
            accepted += 1
            assert cutting_only.rim_clear(rim)
        elif cutting_only.collision(rim) == "object":
            rejected_by_cut += 1
    assert accepted > 20 and rejected_by_cut > 20


def test_rim_touching_a_rotated_box() -> None:
    # the box turned 45° about z has its side faces on x ± y = ±0.05·√2; a square rim with
    # corners on the axes at radius R has its sides on those planes when R = 0.05·√2
    turned = Box(center=np.zeros(3), size=np.full(3, 0.1),
                 rotation=Rotation.from_rotvec([0.0, 0.0, math.pi / 4]).as_matrix())
    scene = Scene(obstacles=[turned], bag_depth=0.0)
    r_touch = 0.05 * math.sqrt(2.0)
    assert scene.rim_clear(ring((0, 0, 0), r_touch + 1e-7, n=4))
    assert not scene.rim_clear(ring((0, 0, 0), r_touch - 1e-7, n=4))
    # the same rim is clear of the unrotated box only when it contains its corners
    straight = Scene(obstacles=[BOX], bag_depth=0.0)
    assert not straight.rim_clear(ring((0, 0, 0), r_touch + 1e-7, n=4))
    assert straight.rim_clear(ring((0, 0, 0), 0.1 + 1e-7, n=4))


def test_three_point_rim() -> None:
    scene = Scene(obstacles=[BOX], bag_depth=0.0)
    # an equilateral triangle's inradius is half its circumradius: 0.08 > 0.0707 clears
    # the box's section, 0.045 < 0.05 cuts its face
    assert scene.rim_clear(ring((0, 0, 0), 0.16, n=3))
    assert scene.collision(ring((0, 0, 0), 0.09, n=3)) == "obstacle 0"
    seg, tri = Scene(bag_depth=0.05).band(ring((0, 0, 0), 0.1, n=3))
    assert seg.shape == (12, 2, 3) and tri.shape == (6, 3, 3)
    seg0, tri0 = Scene(bag_depth=0.0).band(ring((0, 0, 0), 0.1, n=3))
    assert seg0.shape == (3, 2, 3) and tri0.shape == (0, 3, 3)


# ------------------------------------------------------------------------------------------
# The band's index cache and bad input
# ------------------------------------------------------------------------------------------


def test_band_index_cache_is_read_only() -> None:
    from soibag.scene import _band_indices

    for with_band in (False, True):
        seg, tri = _band_indices(5, with_band)
        with pytest.raises(ValueError):
            seg[0, 0] = 3
        with pytest.raises(ValueError):
            tri[...] = 0


def test_primitives_bad_input() -> None:
    good = np.zeros((2, 3))
    with pytest.raises(ValueError, match=r"\bc\b"):
        segments_hit_triangles(good, good, good, good, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="q0"):
        segments_hit_triangles(np.zeros((2, 2)), good, good, good, good)
    with pytest.raises(ValueError, match=r"\ba\b"):
        segments_hit_triangles(good, good, np.full((2, 3), np.inf), good, good)
    with pytest.raises(ValueError, match="x"):
        Scene().band(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="x"):
        Scene().collision(np.zeros((4, 4)))


def test_signed_distance_and_normal_is_the_nearest_of_object_and_boxes() -> None:
    # against the pieces' own distances, by brute force over random points
    obj = catalogue()["grapefruit"]
    boxes = (Box(center=(0.25, 0.0, 0.45), size=(0.1, 0.1, 0.1)),
             Box(center=(-0.2, 0.1, 0.5), size=(0.05, 0.2, 0.1)))
    scene = Scene(obj, obstacles=boxes)
    pts = np.random.default_rng(4).uniform((-0.35, -0.25, 0.3), (0.35, 0.25, 0.6), (300, 3))
    d, n = scene.signed_distance_and_normal(pts)
    parts = [obj.signed_distance_and_normal(pts), *(b.signed_distance(pts) for b in boxes)]
    ds = np.stack([p[0] for p in parts])
    near = np.argmin(ds, axis=0)
    np.testing.assert_array_equal(d, ds.min(axis=0))
    np.testing.assert_array_equal(n, np.stack([p[1] for p in parts])[near, np.arange(300)])
    assert len(set(near.tolist())) == 3  # every piece is the nearest somewhere
    # an empty scene is infinitely far; no points, no distances
    d0, n0 = Scene().signed_distance_and_normal(pts[:2])
    assert np.all(np.isinf(d0)) and np.all(n0 == 0.0)
    assert scene.signed_distance_and_normal(np.zeros((0, 3)))[0].shape == (0,)
    with pytest.raises(ValueError, match="points"):
        scene.signed_distance_and_normal(np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="points"):
        scene.signed_distance_and_normal(np.zeros((2, 2)))


# -- tools: grippers held at rim keypoints --------------------------------------------------


def test_a_tool_near_an_obstacle_is_a_collision() -> None:
    from soibag.scene import RimTool

    x = ring((0.0, 0.0, 0.0), 0.08)  # the box (0.1 cube at the origin) inside, clear of it
    # a plate 4 cm above the rim's keypoint 0, beside the box
    plate = Box(center=x[0] + np.array([0.05, 0.0, 0.045]), size=np.array([0.2, 0.2, 0.01]))
    up = RimTool(0, np.array([0.0, 0.0, 0.029]), 0.01, "gripper 0")
    assert Scene(obstacles=[BOX, plate], bag_depth=0.0).collision(x) is None
    # the tool reaches 2.9 cm up, 1.1 cm below the plate: clear
    assert Scene(obstacles=[BOX, plate], bag_depth=0.0, tools=[up]).collision(x) is None
    near = RimTool(0, np.array([0.0, 0.0, 0.032]), 0.01, "gripper 0")
    scene = Scene(obstacles=[BOX, plate], bag_depth=0.0, tools=near)  # one tool alone
    assert scene.collision(x) == "gripper 0 near obstacle 1"
    assert not scene.rim_clear(x)
    # a tool whose node is past the rim is refused when tested
    far = RimTool(40, np.zeros(3), 0.01)
    with pytest.raises(ValueError, match="tool's node 40 is past the rim's last keypoint"):
        Scene(obstacles=[plate], bag_depth=0.0, tools=[far]).collision(x)
    # without obstacles, tools never collide
    assert Scene(bag_depth=0.0, tools=[near]).collision(x) is None


def test_rim_tool_bad_input() -> None:
    from soibag.scene import RimTool

    with pytest.raises(ValueError, match="node"):
        RimTool(-1, np.zeros(3), 0.01)
    with pytest.raises(ValueError, match="offset"):
        RimTool(0, np.zeros(2), 0.01)
    with pytest.raises(ValueError, match="offset"):
        RimTool(0, np.array([0.0, np.nan, 0.0]), 0.01)
    with pytest.raises(ValueError, match="clearance"):
        RimTool(0, np.zeros(3), -0.01)
    with pytest.raises(TypeError, match="tools must be a sequence of RimTool"):
        Scene(tools="gripper")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"tools\[1\] must be a RimTool, got Box"):
        Scene(tools=[RimTool(0, np.zeros(3), 0.0), BOX])  # type: ignore[list-item]
    assert "gripper 0" in repr(RimTool(3, np.array([0.0, 0.0, 0.03]), 0.02, "gripper 0"))
