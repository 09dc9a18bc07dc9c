"""The Jacobian probe keeps each grasp clear of the object and obstacles (issue 19, item 6).

The plant is linear (``x = x0 + J (r − r0)``, so a one-sided difference is as exact as a
central one); the obstacle is a wall a few millimetres beside the left gripper, its
distance written out here, not taken from the code under test.
"""

from __future__ import annotations

import numpy as np
import pytest

from soibag.broyden import DEFAULT_PROBE_STEP, probe_jacobian
from soibag.errors import SafetyViolation
from soibag.geometry import Box
from soibag.hardware.safety import SafetyLimits
from soibag.loop import BaggingTask, GuardConfig, LoopConfig, Outcome, run_bagging
from soibag.loop.guards import CommandGuard
from soibag.objects import catalogue
from soibag.perception import rim_cloud
from soibag.scene import Scene
from soibag.sim import BagRimSim, SimDepthCamera
from soibag.spr_gmm import SPRTracker

N_X = 8
CLEARANCE = 0.002
LIMITS = SafetyLimits(
    max_translation_step=0.01,
    max_rotation_step=0.05,
    workspace_min=np.full(3, -1.0),
    workspace_max=np.full(3, 1.0),
    max_grasp_distance=0.5,
    min_grasp_distance=0.01,
)


class RecordingArm:
    """A linear plant that records every pose it is commanded to."""

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.J = rng.normal(size=(3 * N_X, 12))
        self.x0 = rng.normal(size=(N_X, 3))
        self.r0 = np.zeros(12)
        self.r0[0:3] = (-0.1, 0.0, 0.3)  # the left tool point
        self.r0[6:9] = (0.1, 0.0, 0.3)  # the right one
        self.r = self.r0.copy()
        self.visited: list[np.ndarray] = []
        self.steps = 0
        self.stopped = 0

    def poses(self) -> np.ndarray:
        return self.r.copy()

    def step(self, u: np.ndarray) -> None:
        self.r = self.r + np.asarray(u, dtype=float)
        self.visited.append(self.r.copy())
        self.steps += 1

    def stop(self) -> None:
        self.stopped += 1

    def observe(self) -> np.ndarray:
        return (self.x0.reshape(-1) + self.J @ (self.r - self.r0)).reshape(-1, 3)


def slab(lo: float, hi: float):  # type: ignore[no-untyped-def]
    """A wall filling ``lo <= x <= hi``: distance and outward normal of points."""

    def surface(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(pts, dtype=float)[:, 0]
        below, above = lo - x, x - hi
        d = np.maximum(below, above)  # negative inside
        n = np.zeros((x.size, 3))
        n[:, 0] = np.where(below >= above, -1.0, 1.0)
        return d, n

    return surface


def slot(x_mid: float, half: float):  # type: ignore[no-untyped-def]
    """Two 1 cm walls at ``x_mid ± half``: the gripper between them."""
    left, right = slab(x_mid - half - 0.01, x_mid - half), slab(x_mid + half, x_mid + half + 0.01)

    def surface(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        (dl, nl), (dr, nr) = left(pts), right(pts)
        near = dl <= dr
        return np.where(near, dl, dr), np.where(near[:, None], nl, nr)

    return surface


def wall(x_wall: float, side: float):  # type: ignore[no-untyped-def]
    """A 1 cm wall whose face at ``x_wall`` looks towards ``side`` (±x)."""
    return slab(x_wall - 0.01, x_wall) if side > 0.0 else slab(x_wall, x_wall + 0.01)


def guard_of(surface) -> CommandGuard:  # type: ignore[no-untyped-def]
    return CommandGuard(LIMITS, surface, CLEARANCE, None, 0.005)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_a_grasp_beside_a_wall_is_not_probed_into_it(side: float) -> None:
    arm = RecordingArm(0)
    gap = 0.004  # the left tool is 4 mm from the wall; a 5 mm probe would cross it
    x_wall = arm.r0[0] - side * gap
    surface = wall(x_wall, side)
    got = probe_jacobian(arm, arm.observe, limits=LIMITS, guard=guard_of(surface).apply)
    dist = [side * (r[0] - x_wall) for r in arm.visited]
    assert min(dist) >= CLEARANCE - 1e-12  # never within the clearance of the wall
    assert max(dist) > gap  # it probed away from the wall instead
    np.testing.assert_allclose(got, arm.J, rtol=0, atol=1e-9)  # one-sided: still exact
    np.testing.assert_allclose(arm.poses(), arm.r0, rtol=0, atol=1e-12)
    # without the guard the same probe drives the gripper through the wall
    free = RecordingArm(0)
    probe_jacobian(free, free.observe, limits=LIMITS)
    assert min(side * (r[0] - x_wall) for r in free.visited) < 0.0


def test_a_grasp_clear_of_everything_is_probed_both_ways() -> None:
    arm = RecordingArm(1)
    surface = wall(arm.r0[0] - 0.5, 1.0)  # far away
    got = probe_jacobian(arm, arm.observe, limits=LIMITS, guard=guard_of(surface).apply)
    np.testing.assert_allclose(got, arm.J, rtol=0, atol=1e-9)
    assert arm.steps == 48  # ± each of the 12 entries, each undone: as without a guard
    xs = {round(r[0] - arm.r0[0], 6) for r in arm.visited}
    assert {DEFAULT_PROBE_STEP[0], -DEFAULT_PROBE_STEP[0]} <= xs


def test_a_grasp_in_a_slot_is_not_probed_across_it() -> None:
    arm = RecordingArm(2)
    surface = slot(arm.r0[0], 0.004)  # walls 4 mm on both sides of the left gripper
    got = probe_jacobian(arm, arm.observe, limits=LIMITS, guard=guard_of(surface).apply)
    assert all(abs(r[0] - arm.r0[0]) < 1e-12 for r in arm.visited)  # never moved along x
    np.testing.assert_array_equal(got[:, 0], 0.0)  # not probed: unknown, left at 0
    np.testing.assert_allclose(got[:, 1:], arm.J[:, 1:], rtol=0, atol=1e-9)
    assert arm.steps == 44 and arm.stopped == 0


def test_a_start_beside_a_rail_is_probed_in_the_closed_loop() -> None:
    # the left handle 3 mm from a rail: probing -x would drive it 2 mm into the rail,
    # which the simulator refuses (SafetyViolation, as in issue 19)
    coffee = catalogue()["coffee_box"]
    p = BagRimSim(obj=coffee).poses()[0:3]
    rail = Box(center=np.array([p[0] - 0.013, p[1], p[2]]), size=np.array([0.02, 0.06, 0.06]))
    scene = Scene(coffee, obstacles=[rail])
    bare = BagRimSim(obj=coffee, scene=scene)
    tracker = SPRTracker(16, perimeter=bare.perimeter)
    cam = SimDepthCamera(bare, rng=0)
    with pytest.raises(SafetyViolation, match="into the object or an obstacle"):
        probe_jacobian(bare, lambda: tracker.update(rim_cloud(cam.capture())).nodes)
    sim = BagRimSim(obj=coffee, scene=scene)
    config = LoopConfig(guards=GuardConfig(held_points=sim.held_offsets()))
    rep = run_bagging(sim, SimDepthCamera(sim, rng=0), BaggingTask(coffee, sim.perimeter,
                      scene=scene), max_steps=0, config=config, rng=0)  # fmt: skip
    # the probe went through (the plan may then find x† blocked by the rail: not the probe's)
    assert "probe" in rep.setup_s and rep.outcome is not Outcome.FAULT, rep.reason
    assert "SafetyViolation" not in rep.reason


def test_a_bad_guard_is_refused() -> None:
    arm = RecordingArm(3)
    with pytest.raises(TypeError, match="guard"):
        probe_jacobian(arm, arm.observe, guard=42)  # type: ignore[arg-type]
