"""The loop keeps the arms' tool points out of the object and the obstacles."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from soibag.geometry import Box
from soibag.objects import catalogue
from soibag.pipeline import (
    BaggingController,
    BaggingTask,
    GuardConfig,
    LoopConfig,
    keep_tools_clear,
)
from soibag.scene import Scene

RADIUS = 0.1


def sphere(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact distance and outward normal to a sphere of RADIUS at the origin."""
    rho = np.linalg.norm(pts, axis=1)
    return rho - RADIUS, pts / rho[:, None]


def two_spheres(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The union of the sphere and a second one at (0.3, 0, 0): not convex."""
    d1, n1 = sphere(pts)
    d2, n2 = sphere(pts - np.array([0.3, 0.0, 0.0]))
    near = d2 < d1
    return np.where(near, d2, d1), np.where(near[:, None], n2, n1)


def pose(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    r = np.zeros(12)
    r[0:3], r[6:9] = left, right
    return r


FAR = np.array([0.0, 0.0, 1.0])


def test_a_radial_push_stops_at_the_clearance_by_hand() -> None:
    # left tool 3 cm from the surface, pushed 2.5 cm straight in with a 1 cm tangential
    # part; clearance 1 cm: the inward part is cut to the 2 cm of room, the slide kept
    r = pose(np.array([RADIUS + 0.03, 0.0, 0.0]), FAR)
    u = np.zeros(12)
    u[0:3] = [-0.025, 0.01, 0.0]
    u[3:6] = [0.01, 0.02, 0.03]  # rotations pass through
    out = keep_tools_clear(u, r, sphere, 0.01)
    np.testing.assert_allclose(out[0:3], [-0.02, 0.01, 0.0], atol=1e-15)
    np.testing.assert_array_equal(out[3:12], u[3:12])
    d = sphere((r[0:3] + out[0:3])[None])[0][0]
    assert d >= 0.01 - 1e-12  # the tangential slide on a convex body only adds distance


def test_commands_that_keep_the_clearance_pass_unchanged() -> None:
    r = pose(np.array([RADIUS + 0.03, 0.0, 0.0]), np.array([0.0, RADIUS + 0.005, 0.0]))
    u = np.zeros(12)
    u[0:3] = [-0.015, 0.0, 0.0]  # ends 1.5 cm away
    u[6:9] = [0.0, 0.004, 0.0]  # inside the clearance, moving away: allowed
    np.testing.assert_array_equal(keep_tools_clear(u, r, sphere, 0.01), u)


def test_a_tool_inside_the_clearance_may_only_move_away() -> None:
    r = pose(np.array([RADIUS + 0.004, 0.0, 0.0]), FAR)
    u = np.zeros(12)
    u[0:3] = [-0.003, 0.006, 0.0]
    out = keep_tools_clear(u, r, sphere, 0.01)
    np.testing.assert_allclose(out[0:3], [0.0, 0.006, 0.0], atol=1e-15)


@pytest.mark.parametrize("seed", range(4))
def test_no_random_command_brings_a_tool_closer_than_allowed(seed: int) -> None:
    # brute force over random poses and commands, against a sphere and a rotated box
    rng = np.random.default_rng(seed)
    rot = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    box = Box(center=(0.05, -0.02, 0.0), size=(0.12, 0.08, 0.2), rotation=rot)

    def box_surface(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return box.signed_distance(pts)

    for surface in (sphere, box_surface):
        for _ in range(200):
            dirs = rng.normal(size=(2, 3))
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            p0 = dirs * rng.uniform(RADIUS - 0.02, RADIUS + 0.04, size=(2, 1))
            r = pose(p0[0], p0[1])
            u = rng.normal(scale=0.01, size=12)
            out = keep_tools_clear(u, r, surface, 0.01)
            d0 = surface(p0)[0]
            d1 = surface(np.stack([p0[0] + out[0:3], p0[1] + out[6:9]]))[0]
            assert np.all(d1 >= np.minimum(0.01, d0) - 1e-12)
            assert np.all(
                np.linalg.norm(out[[0, 1, 2, 6, 7, 8]].reshape(2, 3), axis=1)
                <= np.linalg.norm(u[[0, 1, 2, 6, 7, 8]].reshape(2, 3), axis=1) + 1e-15
            )


def test_a_non_convex_surface_falls_back_to_standing_still() -> None:
    # a tool in the gap between two spheres, 4.9 cm from the first (its nearest, normal
    # +x) and 5.1 cm from the second, sent 4.5 cm along +x: outward for the first sphere,
    # so nothing is cut, yet it would end 6 mm from the second; by hand: it stands still
    r = pose(np.array([0.149, 0.0, 0.0]), FAR)
    u = np.zeros(12)
    u[0:3] = [0.045, 0.0, 0.0]
    u[3:6] = [0.01, 0.0, 0.0]
    out = keep_tools_clear(u, r, two_spheres, 0.01)
    np.testing.assert_array_equal(out[0:3], 0.0)
    np.testing.assert_array_equal(out[3:12], u[3:12])
    # the same command with the second sphere's clearance met passes unchanged
    u[0:3] = [0.03, 0.0, 0.0]
    np.testing.assert_array_equal(keep_tools_clear(u, r, two_spheres, 0.01), u)


def test_bad_input() -> None:
    r = pose(np.array([0.3, 0.0, 0.0]), FAR)
    u = np.zeros(12)
    with pytest.raises(ValueError, match="u"):
        keep_tools_clear(np.full(12, np.nan), r, sphere, 0.01)
    with pytest.raises(ValueError, match="u"):
        keep_tools_clear(np.zeros(11), r, sphere, 0.01)
    with pytest.raises(ValueError, match="poses"):
        keep_tools_clear(u, np.zeros((2, 6)), sphere, 0.01)
    with pytest.raises(ValueError, match="clearance"):
        keep_tools_clear(u, r, sphere, -0.01)

    def bad_shape(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(3), np.zeros((3, 3))

    def nan_surface(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.full(2, np.nan), np.zeros((2, 3))

    with pytest.raises(ValueError, match="shapes"):
        keep_tools_clear(u, r, bad_shape, 0.01)
    with pytest.raises(ValueError, match="non-finite"):
        keep_tools_clear(u, r, nan_surface, 0.01)
    with pytest.raises(ValueError, match=r"guards\.tool_clearance \(m\)"):
        GuardConfig(tool_clearance=float("nan"))
    with pytest.raises(ValueError, match=r"guards\.tool_clearance \(m\)"):
        LoopConfig().with_options({"guards.tool_clearance": -0.01})
    with pytest.raises(ValueError, match=r"guards\.held_points \(m\) must have shape \(2, k, 3\)"):
        GuardConfig(held_points=np.zeros((3, 1, 3)))
    with pytest.raises(ValueError, match=r"guards\.held_points \(m\) must be finite"):
        GuardConfig(held_points=np.full((2, 1, 3), np.nan))


def test_the_controller_keeps_tools_off_the_object_and_the_obstacles() -> None:
    # the regression (grapefruit, start seed 2002): the MPC widened the rim by driving
    # the right tool point into the sphere, 2.4 mm deep, and the plant refused the command
    obj = catalogue()["grapefruit"]
    box = Box(center=(0.3, 0.0, 0.45), size=(0.1, 0.1, 0.1))
    task = BaggingTask(obj, 0.68, scene=Scene(obj, obstacles=(box,)))
    bc = BaggingController(task)
    # a point 1.2 cm off the sphere's surface, along its outward normal
    probe = obj.bottom_vertices().mean(axis=0) + np.array([0.2, 0.0, 0.05])
    d, n = obj.signed_distance_and_normal(probe[None])
    left = probe - (float(d[0]) - 0.012) * n[0]
    right = np.array([0.3 - 0.05 - 0.012, 0.0, 0.45])  # 1.2 cm left of the box's face
    r = pose(left, right)
    u = np.zeros(12)
    u[0:3] = -0.008 * n[0]  # into the sphere
    u[6:9] = [0.008, 0.0, 0.0]  # into the box
    assert bc.guard.held_points(r) is None  # no held points configured: the tool points only
    np.testing.assert_array_equal(bc.guard.guarded(r), np.stack([left, right]))
    out = bc.guard.apply(u, r)  # (within every saturation limit: only the clearance cuts)
    np.testing.assert_allclose(out[0:3], -0.002 * n[0], atol=1e-9)
    np.testing.assert_allclose(out[6:9], [0.002, 0.0, 0.0], atol=1e-12)
    ends = np.stack([left + out[0:3], right + out[6:9]])
    # the guard's surface is the object's and the obstacle's distance
    d_ends = bc.guard.surface(ends)[0]
    np.testing.assert_allclose(d_ends, [float(obj.signed_distance(ends[:1])[0]),
                                        float(box.signed_distance(ends[1:])[0][0])],
                               atol=1e-12)  # fmt: skip
    assert np.all(d_ends >= 0.01 - 1e-9)
    # with a 2 cm clearance, tools 1.2 cm off may only move away: both pushes are cut out
    wide = BaggingController(task, config=LoopConfig(guards=GuardConfig(tool_clearance=0.02)))
    np.testing.assert_allclose(wide.guard.apply(u, r), 0.0, atol=1e-9)


def test_the_controller_keeps_held_points_clear() -> None:
    # each gripper holds the rim 3 cm below its tool point (at zero rotation); the left
    # gripper, 4.5 cm from the box's face (x = 0.25, normal −x), is turned a quarter turn
    # about −y, which carries its held point 3 cm toward the box: 1.5 cm off the face
    obj = catalogue()["grapefruit"]
    box = Box(center=(0.3, 0.0, 0.45), size=(0.1, 0.1, 0.1))
    task = BaggingTask(obj, 0.68, scene=Scene(obj, obstacles=(box,)))
    held = np.array([[[0.0, 0.0, -0.03]], [[0.0, 0.0, -0.03]]])
    bc = BaggingController(task, config=LoopConfig(guards=GuardConfig(held_points=held)))
    left, right = np.array([0.205, 0.0, 0.45]), np.array([0.205, -0.2, 0.45])
    r = pose(left, right)
    r[3:6] = [0.0, -np.pi / 2, 0.0]
    ahead, below = np.array([0.03, 0.0, 0.0]), np.array([0.0, 0.0, -0.03])
    np.testing.assert_allclose(bc.guard.held_points(r), [[left + ahead], [right + below]],
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(bc.guard.guarded(r)[[0, 2]], [left, left + ahead],
                               atol=1e-12)  # fmt: skip
    edge = float(np.hypot(0.045, 0.15))  # the right gripper's to the box's edge
    np.testing.assert_allclose(bc.guard.surface(bc.guard.guarded(r))[0],
                               [0.045, edge, 0.015, edge], atol=1e-12)  # fmt: skip
    # 8 mm toward the box: the tool point would keep 3.7 cm, the held point would end
    # 7 mm off; the push is cut to the held point's 5 mm of room, the slide kept
    u = np.zeros(12)
    u[0:3] = [0.008, 0.003, 0.0]
    out = bc.guard.apply(u, r)
    np.testing.assert_allclose(out[0:3], [0.005, 0.003, 0.0], atol=1e-12)
    np.testing.assert_array_equal(out[3:12], u[3:12])
    assert np.all(bc.guard.surface(bc.guard.guarded(r + out))[0] >= 0.01 - 1e-12)
    # without held points the same command passes
    np.testing.assert_array_equal(BaggingController(task).guard.apply(u, r), u)


def test_a_held_point_is_kept_clear_by_hand() -> None:
    # the left gripper's tool point 5 cm from the sphere, the rim it holds 3 cm nearer
    # (2 cm from the surface); the arm moves 2 cm straight in: the tool point would keep
    # 3 cm, the held point would touch the sphere, so the translation is cut to the held
    # point's 1 cm of room
    r = pose(np.array([RADIUS + 0.05, 0.0, 0.0]), FAR)
    held = np.array([[RADIUS + 0.02, 0.0, 0.0], [0.0, 0.1, 1.0]])
    u = np.zeros(12)
    u[0:3] = [-0.02, 0.005, 0.0]
    out = keep_tools_clear(u, r, sphere, 0.01, held=held)
    np.testing.assert_allclose(out[0:3], [-0.01, 0.005, 0.0], atol=1e-15)
    np.testing.assert_array_equal(keep_tools_clear(u, r, sphere, 0.01), u)  # tools only
    # a turn of the gripper carries the held point: 0.02 rad about +y with the lever
    # (−0.03, 0, 0) moves it by 0.03·(1 − cos 0.02, 0, sin 0.02), outward: allowed
    u = np.zeros(12)
    u[3:6] = [0.0, 0.02, 0.0]
    np.testing.assert_array_equal(keep_tools_clear(u, r, sphere, 0.01, held=held), u)


@pytest.mark.parametrize("seed", range(2))
def test_no_random_command_brings_a_held_point_closer_than_allowed(seed: int) -> None:
    # brute force: tools 1–6 cm off the sphere, each holding a rim point 3 cm away in a
    # random direction, random translations and turns; the held points move as the plant
    # moves them, p + Δp + R(φ + Δφ) R(φ)ᵀ (q − p), here from φ = 0
    rng = np.random.default_rng(100 + seed)
    for _ in range(300):
        dirs = rng.normal(size=(2, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        tools = dirs * rng.uniform(RADIUS + 0.01, RADIUS + 0.06, size=(2, 1))
        lever = rng.normal(size=(2, 3))
        lever *= 0.03 / np.linalg.norm(lever, axis=1, keepdims=True)
        held = tools + lever
        if np.any(sphere(held)[0] < 0.0):
            continue
        r = pose(tools[0], tools[1])
        u = np.concatenate(
            [
                rng.normal(scale=0.01, size=3),
                rng.normal(scale=0.05, size=3),
                rng.normal(scale=0.01, size=3),
                rng.normal(scale=0.05, size=3),
            ]
        )
        out = keep_tools_clear(u, r, sphere, 0.01, held=held)
        pts0 = np.concatenate([tools, held])
        turn = Rotation.from_rotvec(np.stack([out[3:6], out[9:12]])).as_matrix()
        moved_held = tools + np.stack([out[0:3], out[6:9]]) + np.einsum("gij,gj->gi", turn, lever)
        pts = np.concatenate([tools + np.stack([out[0:3], out[6:9]]), moved_held])
        assert np.all(sphere(pts)[0] >= np.minimum(0.01, sphere(pts0)[0]) - 1e-12)


def test_held_bad_input() -> None:
    r = pose(np.array([0.3, 0.0, 0.0]), FAR)
    with pytest.raises(ValueError, match="held"):
        keep_tools_clear(np.zeros(12), r, sphere, 0.01, held=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="held"):
        keep_tools_clear(np.zeros(12), r, sphere, 0.01, held=np.full((2, 3), np.nan))


# -- the grippers in the plan ------------------------------------------------------------------


def _held_rim() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 32-keypoint circle of 0.68 m at z 0.25 m, held at keypoints 0 and 16 from 3 cm
    above (unrotated grippers): the rim, the pose and the held offsets."""
    from soibag.scenarios import initial_rim

    x = initial_rim([0.0, 0.0, 0.25], 0.68, 32)
    x = np.roll(x, -int(np.argmin(x[:, 0])), axis=0)  # keypoint 0 at the -x extreme
    j = int(np.argmax(x[:, 0]))
    poses = np.zeros(12)
    poses[0:3] = x[0] + [0.0, 0.0, 0.03]
    poses[6:9] = x[j] + [0.0, 0.0, 0.03]
    held = np.array([[[0.0, 0.0, -0.03]], [[0.0, 0.0, -0.03]]])
    return x, poses, held


def test_gripper_tools_sit_at_the_held_keypoints() -> None:
    from soibag.loop.task import gripper_tools

    x, poses, held = _held_rim()
    j = int(np.argmax(x[:, 0]))
    left, right = gripper_tools(x, poses, held, 0.02)
    assert (left.node, right.node) == (0, j)
    np.testing.assert_allclose(left.offset, [0.0, 0.0, 0.03], atol=1e-12)
    np.testing.assert_allclose(right.offset, [0.0, 0.0, 0.03], atol=1e-12)
    assert left.clearance == right.clearance == 0.02
    assert (left.name, right.name) == ("gripper 0", "gripper 1")
    # a gripper turned a quarter about y holds its point 3 cm to its side: the offset turns
    turned = poses.copy()
    turned[3:6] = [0.0, np.pi / 2, 0.0]  # R_y(90°)·(0, 0, −0.03) = (−0.03, 0, 0)
    turned[0:3] = x[0] + [0.03, 0.0, 0.0]
    left, _ = gripper_tools(x, turned, held, 0.02)
    assert left.node == 0
    np.testing.assert_allclose(left.offset, [0.03, 0.0, 0.0], atol=1e-9)


def test_gripper_tools_bad_input() -> None:
    from soibag.loop.task import gripper_tools

    x, poses, held = _held_rim()
    with pytest.raises(ValueError, match="held_offsets"):
        gripper_tools(x, poses, held[0], 0.02)
    with pytest.raises(ValueError, match="held_offsets"):
        gripper_tools(x, poses, np.full((2, 1, 3), np.nan), 0.02)
    with pytest.raises(ValueError, match="poses"):
        gripper_tools(x, poses[:6], held, 0.02)
    with pytest.raises(ValueError, match="x"):
        gripper_tools(x[:, :2], poses, held, 0.02)
    with pytest.raises(ValueError, match="clearance"):
        gripper_tools(x, poses, held, -0.01)
    same = poses.copy()
    same[6:9] = same[0:3] + np.array([0.001, 0.0, 0.0])
    with pytest.raises(ValueError, match="both grippers hold the rim nearest keypoint 0"):
        gripper_tools(x, same, held, 0.02)


def test_the_plan_keeps_the_grippers_clear_or_falls_back_to_the_rim(caplog) -> None:  # type: ignore[no-untyped-def]
    """A plate 5 cm above the rim, over one gripper: the rim alone is clear, the gripper
    (3 cm tall, kept 2 cm clear) is not: the plan moves the start clear of it; with a
    clearance no escape can meet, the rim is planned alone (and a warning says so)."""
    import logging

    from soibag.loop.task import gripper_tools, plan_task, task_soi
    from soibag.planning import PlannerConfig

    obj = catalogue()["grapefruit"]
    x, poses, held = _held_rim()
    x = x + np.array([0.0, 0.0, obj.bottom_height - 0.15 - 0.25])
    poses[[2, 8]] += obj.bottom_height - 0.15 - 0.25
    plate = Box(center=x[0] + np.array([-0.05, 0.0, 0.045]), size=np.array([0.1, 0.1, 0.01]))
    task = BaggingTask(obj, 0.68, scene=Scene(obj, [plate]))
    soi = task_soi(task)
    cfg = PlannerConfig(time_limit=5.0)
    tools = gripper_tools(x, poses, held, 0.02)
    with_tools = Scene(obj, [plate], tools=tools)
    assert task.planning_scene.collision(x) is None
    assert with_tools.collision(x) is not None and "gripper 0" in with_tools.collision(x)
    plan = plan_task(task, soi, x, planner="cbirrt", config=cfg, rng=np.random.default_rng(0),
                     tools=tools)  # fmt: skip
    assert plan.success and plan.start_escape > 0.0
    assert with_tools.collision(plan.waypoints[0]) is None
    wide = gripper_tools(x, poses, held, 0.5)  # no start 2 cm from x is 0.5 m clear
    with caplog.at_level(logging.WARNING, logger="soibag.loop.task"):
        plan = plan_task(task, soi, x, planner="cbirrt", config=cfg,
                         rng=np.random.default_rng(0), tools=wide)  # fmt: skip
    assert plan.success and plan.start_escape == 0.0
    assert "planning with the grippers failed" in caplog.text and "rim alone" in caplog.text


def test_guard_config_plan_fields() -> None:
    g = GuardConfig()
    assert g.plan_tools is True and g.plan_margin == 0.01
    with pytest.raises(ValueError, match="plan_margin"):
        GuardConfig(plan_margin=-0.01)
    with pytest.raises(TypeError, match="plan_tools"):
        GuardConfig(plan_tools="yes")  # type: ignore[arg-type]


def test_the_controller_plans_the_grippers_it_holds_with() -> None:
    """BaggingController.plan with the arms' pose and the held points: the start is moved
    clear of a plate over a gripper; without the pose (or with plan_tools off) the rim
    alone is planned."""
    obj = catalogue()["grapefruit"]
    x, poses, held = _held_rim()
    lift = np.array([0.0, 0.0, obj.bottom_height - 0.15 - 0.25])
    x = x + lift
    poses[0:3] += lift
    poses[6:9] += lift
    plate = Box(center=x[0] + np.array([-0.05, 0.0, 0.045]), size=np.array([0.1, 0.1, 0.01]))
    task = BaggingTask(obj, 0.68, scene=Scene(obj, [plate]))
    bc = BaggingController(task, config=LoopConfig(guards=GuardConfig(held_points=held)),
                           rng=0)  # fmt: skip
    assert bc.plan(x, poses).start_escape > 0.0
    assert bc.plan(x).start_escape > 0.0  # the pose given last is remembered
    fresh = BaggingController(task, config=LoopConfig(guards=GuardConfig(held_points=held)),
                              rng=0)  # fmt: skip
    assert fresh.plan(x).start_escape == 0.0  # no pose known yet: the rim alone
    off = LoopConfig(guards=GuardConfig(held_points=held, plan_tools=False))
    assert BaggingController(task, config=off, rng=0).plan(x, poses).start_escape == 0.0
