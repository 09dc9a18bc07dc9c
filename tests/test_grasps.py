"""Tests of soibag.loop.grasps: grasp-slip detection against hand-made rims and the simulator.

The hand-made scene is a horizontal circular rim held at two opposite points, each by a
gripper whose tool point is 3 cm above the held rim; a slip is a smooth bump of the rim
near one gripper, away from it (down), of known size.  References are computed here with
scipy's ``Rotation`` and plain numpy, independently of the module's own frame code.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from soibag.errors import ControlFault
from soibag.loop.grasps import GRIPPERS, GraspConfig, GraspMonitor, GraspReading
from soibag.objects import catalogue
from soibag.perception import rim_cloud
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim, GraspSlip, SimDepthCamera
from soibag.spr_gmm import SPRTracker

RADIUS = 0.1  # m, the hand-made rim
HANDLE = 0.03  # m, tool point above the held rim
CENTRE = np.array([0.0, 0.0, 0.3])
GRASP_ANGLES = (math.pi, 0.0)  # left at -x, right at +x
HELD_SPREAD = 0.1  # rad either side of the grasp: three held points about 1 cm apart
OCCLUDED = 0.025  # m: cloud points this close to a held centre are hidden by the gripper

#: The monitor is off by default (false alarms when the rim deforms near a gripper in a
#: hard placement): these tests turn it on.
ON = GraspConfig(enabled=True)


def circle(theta: np.ndarray) -> np.ndarray:
    return CENTRE + RADIUS * np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=1)


def scene() -> tuple[np.ndarray, np.ndarray]:
    """Held offsets (2, 3, 3) in the tool frames and the pose (12,), unrotated grippers."""
    offsets = np.empty((2, 3, 3))
    pose = np.zeros(12)
    for g, a in enumerate(GRASP_ANGLES):
        held = circle(np.array([a - HELD_SPREAD, a, a + HELD_SPREAD]))
        tool = held[1] + np.array([0.0, 0.0, HANDLE])
        offsets[g] = held - tool
        pose[6 * g : 6 * g + 3] = tool
    return offsets, pose


def arc_from(theta: np.ndarray, grasp: int) -> np.ndarray:
    """Arc length (m) of rim points at angles ``theta`` from grasp ``grasp``."""
    d = np.angle(np.exp(1j * (theta - GRASP_ANGLES[grasp])))
    return RADIUS * np.abs(d)


def rim_points(
    theta: np.ndarray, slip: float = 0.0, grasp: int = 0, direction: np.ndarray | None = None
) -> np.ndarray:
    """Rim points at ``theta``, the rim near ``grasp`` moved by ``slip`` (m) along
    ``direction`` (default: down, out of the gripper), fading over 8 cm of arc."""
    d = np.array([0.0, 0.0, -1.0]) if direction is None else direction
    bump = slip * np.exp(-0.5 * (arc_from(theta, grasp) / 0.08) ** 2)
    out: np.ndarray = circle(theta) + bump[:, None] * d
    return out


def frame(
    rng: np.random.Generator,
    *,
    slip: float = 0.0,
    grasp: int = 0,
    jitter: float = 0.0,
    direction: np.ndarray | None = None,
    rotation: Rotation | None = None,
    node_bias: float = 0.0,
    hide: tuple[int, ...] = (),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One frame: (tracked rim (32, 3), cloud (N, 3), pose (12,)).

    The tracked nodes sit at a random phase along the rim (they slide), the cloud is
    dense, noisy (1 mm) and hidden near each gripper; ``jitter`` (m) moves the whole rim
    up or down at random (uniform), the tracking noise of a frame.  ``node_bias`` (m)
    moves the tracked nodes near the left gripper down (a tracker's bias, not in the
    cloud); the grippers in ``hide`` have no cloud points within 5 cm.
    """
    _, pose = scene()
    phase = rng.uniform(0.0, 2.0 * math.pi / 32)
    theta = phase + np.arange(32) * 2.0 * math.pi / 32
    nodes = rim_points(theta, slip, grasp, direction) + rim_points(theta, node_bias) - circle(theta)
    dense = rim_points(np.linspace(0.0, 2.0 * math.pi, 400, endpoint=False), slip, grasp, direction)
    held_centres = [pose[0:3] - [0.0, 0.0, HANDLE], pose[6:9] - [0.0, 0.0, HANDLE]]
    visible = np.ones(len(dense), dtype=bool)
    for g, c in enumerate(held_centres):
        visible &= np.linalg.norm(dense - c, axis=1) > (0.05 if g in hide else OCCLUDED)
    cloud = dense[visible] + rng.normal(0.0, 0.001, (int(visible.sum()), 3))
    shift = np.array([0.0, 0.0, rng.uniform(-jitter, jitter)])
    nodes, cloud = nodes + shift, cloud + shift
    if rotation is not None:  # the whole scene turned about the origin
        nodes, cloud = rotation.apply(nodes), rotation.apply(cloud)
        for g in range(2):
            pose[6 * g : 6 * g + 3] = rotation.apply(pose[6 * g : 6 * g + 3])
            pose[6 * g + 3 : 6 * g + 6] = rotation.as_rotvec()
    return nodes, cloud, pose


def run(
    monitor: GraspMonitor,
    n: int,
    *,
    slip_at: int | None = None,
    slip: float = 0.01,
    grasp: int = 0,
    jitter: float = 0.0,
    use_cloud: bool = True,
    seed: int = 0,
    direction: np.ndarray | None = None,
) -> tuple[int | None, str, list[GraspReading]]:
    """Feed ``n`` frames; returns (frame of the fault or None, its message, readings)."""
    rng = np.random.default_rng(seed)
    readings = []
    for k in range(n):
        s = slip if slip_at is not None and k >= slip_at else 0.0
        nodes, cloud, pose = frame(rng, slip=s, grasp=grasp, jitter=jitter, direction=direction)
        try:
            readings.append(monitor.update(nodes, pose, cloud=cloud if use_cloud else None))
        except ControlFault as exc:
            assert exc.kind == "fault"
            return k, exc.reason, readings
    return None, "", readings


# ---------------------------------------------------------------- the measurement


def test_offset_along_the_hold_axis_matches_a_hand_computation_for_a_turned_gripper() -> None:
    offsets = np.array([[[0.0, -0.01, -0.03], [0.0, 0.0, -0.03], [0.0, 0.01, -0.03]]] * 2)
    rot_l = Rotation.from_rotvec([0.3, -0.5, 0.2])
    rot_r = Rotation.from_rotvec([-0.1, 0.4, 1.2])
    pose = np.r_[[0.1, 0.2, 0.5], rot_l.as_rotvec(), [0.4, 0.2, 0.5], rot_r.as_rotvec()]
    # four cloud points near each held centre, at known tool-frame offsets from it
    local = np.array([[0.01, 0.0, -0.012], [-0.01, 0.005, -0.004], [0.0, -0.02, -0.008],
                      [0.005, 0.01, 0.0]])  # fmt: skip
    cloud = []
    for g, rot in enumerate((rot_l, rot_r)):
        centre = pose[6 * g : 6 * g + 3] + rot.apply(offsets[g].mean(axis=0))
        cloud.append(centre + rot.apply(local))
        cloud.append(centre + rot.apply([0.2, 0.0, 0.0]))  # far away: not counted
    rim = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # unused with a cloud
    mon = GraspMonitor(GraspConfig(enabled=True, baseline_frames=2), held_offsets=offsets)
    np.testing.assert_allclose(mon.axes, [[0.0, 0.0, -1.0]] * 2, atol=1e-15)
    for _ in range(2):  # the baselines are learnt first
        reading = mon.update(rim, pose, cloud=np.vstack(cloud))
        assert reading.sources == ("none", "none") and reading.seen.all()
    reading = mon.update(rim, pose, cloud=np.vstack(cloud))
    assert reading.sources == ("cloud", "cloud")
    # the axis is -z of the tool frame: the offset is -(mean local z)
    np.testing.assert_allclose(reading.offset, [0.006, 0.006], atol=1e-12)
    np.testing.assert_allclose(reading.baseline, [0.006, 0.006], atol=1e-12)
    np.testing.assert_allclose(reading.drift, 0.0, atol=1e-12)
    # the held points carried to the world, by scipy
    expected = np.stack([pose[0:3] + rot_l.apply(offsets[0]), pose[6:9] + rot_r.apply(offsets[1])])
    np.testing.assert_allclose(mon.held_points(pose), expected, atol=1e-12)


def test_tracked_rim_is_matched_by_nearness_not_by_index() -> None:
    """Without a cloud: the window along the tracked rim, whichever way its nodes slide or
    are numbered, against the same window on the continuous curve (dense, here)."""
    offsets, pose = scene()

    def sagging(theta: np.ndarray) -> np.ndarray:  # level at the grasps, lower between
        out = circle(theta)
        out[:, 2] -= 0.04 * np.sin(theta) ** 2
        return out

    # reference: a Gaussian window (σ = rim_window) in arc length on the curve itself
    sigma = GraspConfig().rim_window
    dense = sagging(np.linspace(0.0, 2.0 * math.pi, 20000, endpoint=False))
    seg = np.linalg.norm(np.roll(dense, -1, axis=0) - dense, axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    length = seg.sum()
    expected = []
    for g in range(2):
        centre = pose[6 * g : 6 * g + 3] + offsets[g].mean(axis=0)
        axis = offsets[g].mean(axis=0) / np.linalg.norm(offsets[g].mean(axis=0))
        i0 = int(np.argmin(np.linalg.norm(dense - centre, axis=1)))
        d = np.abs(arc - arc[i0])
        d = np.minimum(d, length - d)
        w = np.exp(-0.5 * (d / sigma) ** 2) * seg
        expected.append(float(axis @ ((w @ dense) / w.sum() - centre)))
    assert expected[0] == pytest.approx(expected[1], abs=1e-6)
    assert 0.004 < expected[0] < 0.008  # the window sits a few mm below the held rim
    values = []
    for phase, shift in ((0.0, 0), (0.05, 7), (0.13, 19)):
        theta = phase + np.arange(32) * 2.0 * math.pi / 32
        nodes = np.roll(sagging(theta), shift, axis=0)
        mon = GraspMonitor(GraspConfig(enabled=True, baseline_frames=1), held_offsets=offsets)
        mon.update(nodes, pose)  # learns
        reading = mon.update(nodes, pose)
        assert reading.sources == ("rim", "rim")
        values.append(reading.offset)
    np.testing.assert_allclose(values, [expected] * 3, atol=5e-4)  # 32 chords vs the curve
    np.testing.assert_allclose(values[1], values[0], atol=3e-4)
    np.testing.assert_allclose(values[2], values[0], atol=3e-4)


# ---------------------------------------------------------------- detection


@pytest.mark.parametrize("use_cloud", [True, False])
def test_a_one_centimetre_slip_is_detected_within_the_confirmation_frames(use_cloud: bool) -> None:
    offsets, _ = scene()
    cfg = GraspConfig(enabled=True)
    mon = GraspMonitor(cfg, held_offsets=offsets)
    k, reason, readings = run(mon, 200, slip_at=120, use_cloud=use_cloud)
    assert k == 120 + cfg.confirm_frames - 1  # the second frame that shows it
    assert reason.startswith("grasp slipped: the left gripper's rim moved ")
    assert reason.endswith(" mm from where it holds it")
    drift_mm = int(reason.split("moved ")[1].split(" mm")[0])
    assert 9 <= drift_mm <= 10  # the bump is 10 mm at the grasp, a little less around it
    last = mon.last
    assert last is not None and last.over[0] == cfg.confirm_frames and last.over[1] == 0
    assert last.drift[0] == pytest.approx(drift_mm * 1e-3, abs=5e-4)
    assert abs(last.drift[1]) < 1e-3
    assert mon.faulted
    source = "cloud" if use_cloud else "rim"
    assert all(r.sources == (source, source) for r in readings[cfg.baseline_frames :])


def test_the_right_gripper_is_named_and_a_fault_stays_until_reset() -> None:
    offsets, _ = scene()
    mon = GraspMonitor(ON, held_offsets=offsets)
    k, reason, _ = run(mon, 60, slip_at=30, grasp=1, slip=0.015)
    assert k == 31
    assert "the right gripper's rim moved 1" in reason and "left" not in reason
    nodes, cloud, pose = frame(np.random.default_rng(1))
    with pytest.raises(ControlFault, match="right gripper") as info:
        mon.update(nodes, pose, cloud=cloud)  # latched, even on a good frame
    assert info.value.kind == "fault"
    mon.reset()
    assert not mon.faulted and mon.last is None
    reading = mon.update(nodes, pose, cloud=cloud)
    assert reading.sources == ("none", "none")  # re-learning


@pytest.mark.parametrize("use_cloud", [True, False])
def test_tracking_noise_of_a_few_mm_over_hundreds_of_frames_is_no_slip(use_cloud: bool) -> None:
    offsets, _ = scene()
    mon = GraspMonitor(ON, held_offsets=offsets)
    k, reason, readings = run(mon, 400, jitter=0.003, use_cloud=use_cloud, seed=3)
    assert k is None, reason
    drift = np.array([r.drift for r in readings])
    assert 0.002 < np.max(np.abs(drift)) < GraspConfig().bound  # the noise is really there


def test_inward_and_lateral_moves_are_not_slips() -> None:
    """Only the rim sliding out of the fingers counts (see the module docstring)."""
    offsets, _ = scene()
    for direction in (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])):
        mon = GraspMonitor(ON, held_offsets=offsets)
        k, reason, readings = run(mon, 60, slip_at=20, slip=0.01, direction=direction)
        assert k is None, reason
        assert max(r.drift[0] for r in readings) < 0.002


def test_the_drift_is_the_same_in_a_turned_world() -> None:
    """The offsets are taken in each tool frame: turning the whole scene changes nothing."""
    offsets, _ = scene()
    turn = Rotation.from_rotvec([0.4, -0.7, 0.3])
    for use_cloud in (True, False):
        rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)  # the same frames
        plain = GraspMonitor(ON, held_offsets=offsets)
        turned = GraspMonitor(ON, held_offsets=offsets)
        for k in range(12):
            s = 0.004 if k >= 8 else 0.0  # a 4 mm drift: judged, below the bound
            nodes, cloud, pose = frame(rng_a, slip=s)
            a = plain.update(nodes, pose, cloud=cloud if use_cloud else None)
            nodes, cloud, pose = frame(rng_b, slip=s, rotation=turn)
            b = turned.update(nodes, pose, cloud=cloud if use_cloud else None)
            np.testing.assert_allclose(b.offset, a.offset, atol=1e-9)
            np.testing.assert_allclose(b.drift, a.drift, atol=1e-9)
        assert plain.last is not None and 0.003 < plain.last.drift[0] < 0.0045


def test_a_gripper_hidden_from_the_cloud_is_judged_from_the_tracked_rim() -> None:
    offsets, _ = scene()
    cfg = GraspConfig(enabled=True, baseline_frames=3, min_points=5)
    mon = GraspMonitor(cfg, held_offsets=offsets)
    rng = np.random.default_rng(0)
    with pytest.raises(ControlFault, match=r"the left gripper's rim moved 1[0-9] mm") as info:
        for k in range(8):
            nodes, cloud, pose = frame(rng, slip=0.015 if k >= 4 else 0.0, hide=(0,))
            reading = mon.update(nodes, pose, cloud=cloud)
            assert not reading.seen[0] and reading.seen[1]
            expected = "rim" if k >= 3 else "none"
            assert reading.sources == (expected, "cloud" if k >= 3 else "none")
    assert info.value.kind == "fault"
    assert k == 5  # judged from the rim from frame 3, the slip from frame 4: 2 frames
    reading = GraspMonitor(ON, held_offsets=offsets).update(nodes, pose, cloud=np.zeros((0, 3)))
    assert not reading.seen.any()  # an empty cloud shows nothing


def test_a_tracker_jump_vouched_for_by_the_cloud_is_no_slip() -> None:
    """The tracked rim near a gripper jumps 15 mm down (the tracker catching up), the
    cloud shows no change: no fault; when the cloud then loses that rim, the tracked rim
    is judged against its new bias, so only a real slip after that is found."""
    offsets, _ = scene()
    mon = GraspMonitor(ON, held_offsets=offsets)
    rng = np.random.default_rng(4)
    for k in range(40):
        bias = 0.015 if k >= 10 else 0.0
        nodes, cloud, pose = frame(rng, node_bias=bias, hide=(0,) if k >= 25 else ())
        reading = mon.update(nodes, pose, cloud=cloud)
        if 10 <= k < 25:
            assert reading.sources[0] == "cloud" and abs(reading.drift[0]) < 0.002
    assert reading.sources[0] == "rim" and abs(reading.drift[0]) < 0.002
    with pytest.raises(ControlFault, match="the left gripper's rim moved"):
        for _ in range(2):
            nodes, cloud, pose = frame(rng, slip=0.01, node_bias=0.015, hide=(0,))
            mon.update(nodes, pose, cloud=cloud)
    # the same jump without a cloud to vouch for the grasp is (rightly) taken for a slip
    alone = GraspMonitor(ON, held_offsets=offsets)
    with pytest.raises(ControlFault, match="left"):
        for k in range(30):
            nodes, _, pose = frame(rng, node_bias=0.015 if k >= 10 else 0.0)
            alone.update(nodes, pose)


def test_frames_with_and_without_a_cloud_mix_and_disabled_never_raises() -> None:
    offsets, _ = scene()
    mon = GraspMonitor(GraspConfig(enabled=True, baseline_frames=2), held_offsets=offsets)
    rng = np.random.default_rng(2)
    for k in range(3):
        nodes, cloud, pose = frame(rng)
        expected = "cloud" if k >= 2 else "none"
        assert mon.update(nodes, pose, cloud=cloud).sources == (expected, expected)
    nodes, _, pose = frame(rng)
    reading = mon.update(nodes, pose)  # no cloud this frame: the rim judges at once
    assert reading.sources == ("rim", "rim") and not reading.seen.any()
    with pytest.raises(ControlFault, match="right"):
        for _ in range(2):
            nodes, _, pose = frame(rng, slip=0.012, grasp=1)
            mon.update(nodes, pose)
    off = GraspMonitor(GraspConfig(enabled=False), held_offsets=offsets)
    for k in range(30):
        nodes, cloud, pose = frame(rng, slip=0.03 if k > 10 else 0.0)
        assert off.update(nodes, pose, cloud=cloud).sources == ("off", "off")


def test_tool_points_only_use_the_tool_frame_down_axis() -> None:
    mon = GraspMonitor(ON)
    np.testing.assert_array_equal(mon.axes, [[0.0, 0.0, -1.0]] * 2)
    assert mon.held_offsets.shape == (2, 1, 3)
    k, reason, _ = run(mon, 40, slip_at=20, use_cloud=False)  # the rim is 3 cm below the tools
    assert k == 21 and "left" in reason


# ---------------------------------------------------------------- bad input


def test_bad_input_raises_value_errors_naming_the_argument() -> None:
    offsets, pose = scene()
    nodes, cloud, _ = frame(np.random.default_rng(0))
    mon = GraspMonitor(ON, held_offsets=offsets)
    bad_rim = nodes.copy()
    bad_rim[3, 1] = np.nan
    with pytest.raises(ValueError, match="rim contains NaN"):
        mon.update(bad_rim, pose)
    with pytest.raises(ValueError, match=r"rim must have shape \(N, 3\)"):
        mon.update(nodes[:, :2], pose)
    with pytest.raises(ValueError, match="rim needs at least 3 points"):
        mon.update(nodes[:2], pose)
    with pytest.raises(ValueError, match="rim has zero length"):
        mon.update(np.ones((32, 3)), pose)
    with pytest.raises(ValueError, match=r"poses must have shape \(12\)"):
        mon.update(nodes, pose[:6])
    with pytest.raises(ValueError, match="poses contains NaN"):
        mon.update(nodes, np.full(12, np.inf))
    bad_cloud = cloud.copy()
    bad_cloud[0, 0] = np.inf
    with pytest.raises(ValueError, match="cloud contains NaN"):
        mon.update(nodes, pose, cloud=bad_cloud)
    with pytest.raises(ValueError, match=r"cloud must have shape"):
        mon.update(nodes, pose, cloud=cloud.ravel())
    assert mon.frames == 0 and mon.last is None  # nothing was taken in
    with pytest.raises(ValueError, match=r"held_offsets must have shape \(2, N, 3\)"):
        GraspMonitor(ON, held_offsets=np.zeros((3, 1, 3)))
    with pytest.raises(ValueError, match="held_offsets contains NaN"):
        GraspMonitor(ON, held_offsets=np.full((2, 1, 3), np.nan))
    with pytest.raises(ValueError, match="held_offsets must hold at least one point"):
        GraspMonitor(ON, held_offsets=np.zeros((2, 0, 3)))
    with pytest.raises(TypeError, match="config must be a GraspConfig"):
        GraspMonitor({"bound": 0.01})  # type: ignore[arg-type]


def test_config_fields_are_validated_with_their_units() -> None:
    with pytest.raises(ValueError, match=r"grasps\.bound \(m\)"):
        GraspConfig(bound=-0.01)
    with pytest.raises(ValueError, match=r"grasps\.cloud_radius \(m\)"):
        GraspConfig(cloud_radius=float("nan"))
    with pytest.raises(ValueError, match=r"grasps\.confirm_frames \(frames\)"):
        GraspConfig(confirm_frames=0)
    with pytest.raises(TypeError, match=r"grasps\.baseline_frames \(frames\)"):
        GraspConfig(enabled=True, baseline_frames=2.5)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"grasps\.enabled"):
        GraspConfig(enabled=1)  # type: ignore[arg-type]
    assert GraspConfig(adapt_frames=0).adapt_frames == 0  # a fixed baseline
    for f in dataclasses.fields(GraspConfig):
        assert f.metadata.get("unit") and f.metadata.get("kind"), f.name
    assert GRIPPERS == ("left", "right")
    assert "\n" not in repr(GraspConfig())


# ---------------------------------------------------------------- on the simulator


def raise_run(
    seed: int, slip: GraspSlip | None, steps: int = 100
) -> dict[str, tuple[int | None, str]]:
    """Raise both arms 3 mm per step; monitor from the cloud and from the rim alone.

    The start is :func:`bagging_start`'s hard start held 20 cm lower, so that 100 raises
    of 3 mm stay clear of the object (the hard start is only 12–18 cm below it).
    """
    obj = catalogue()["coffee_box"]
    start = bagging_start(obj, seed)
    start["center"] = start["center"] - np.array([0.0, 0.0, 0.2])
    sim = BagRimSim(**start, faults=() if slip is None else (slip,))
    camera = SimDepthCamera(sim, rng=seed)
    tracker = SPRTracker(32, perimeter=0.68)
    monitors = {s: GraspMonitor(ON, held_offsets=sim.held_offsets()) for s in ("cloud", "rim")}
    found: dict[str, tuple[int | None, str]] = {"cloud": (None, ""), "rim": (None, "")}
    u = np.zeros(12)
    u[2] = u[8] = 0.003
    for k in range(steps + 1):  # frame k is taken after k steps
        cloud = rim_cloud(camera.capture())
        nodes = tracker.update(cloud).nodes
        for source, mon in monitors.items():
            if found[source][0] is None:
                try:
                    mon.update(nodes, sim.poses(), cloud=cloud if source == "cloud" else None)
                except ControlFault as exc:
                    found[source] = (k, exc.reason)
        if k < steps:
            sim.step(u)
    return found


@pytest.mark.parametrize("seed", [1000, 1001, 1002])
def test_simulated_slip_at_step_50_is_detected_and_a_normal_run_never_is(seed: int) -> None:
    """Three bags (seeds), each run with and without a 1 cm slip of the left grasp at step 50.

    On these runs the outward drift of a normal run stays below 4 mm (cloud) and 3 mm
    (rim); the slip shows 8–11 mm.  The fault comes in frame 51, the second that shows
    the slip (frame 50 is the first: taken after the 50th step).
    """
    normal = raise_run(seed, None)
    assert normal == {"cloud": (None, ""), "rim": (None, "")}, normal
    slipped = raise_run(seed, GraspSlip(grasp=0, at_step=50, offset=(0.0, 0.0, -0.01)))
    for source, (k, reason) in slipped.items():
        assert k == 51, (source, k, reason)
        assert reason.startswith("grasp slipped: the left gripper's rim moved ")


def test_simulated_slip_of_the_right_grasp_is_named() -> None:
    found = raise_run(1003, GraspSlip(grasp=1, at_step=50, offset=(0.0, 0.0, -0.01)), steps=60)
    for k, reason in found.values():
        assert k is not None and 51 <= k <= 52
        assert "the right gripper's rim moved" in reason


def test_the_loop_stops_on_a_slip_when_the_monitor_is_on() -> None:
    from soibag.loop import BaggingTask, GuardConfig, LoopConfig, Outcome, run_bagging
    from soibag.objects import catalogue
    from soibag.scenarios import bagging_start
    from soibag.sim import BagRimSim, GraspSlip, SimDepthCamera

    box = catalogue()["coffee_box"]
    slip = GraspSlip(grasp=1, at_step=70, offset=(0.0, 0.0, -0.01))  # 22 steps after the probe
    sim = BagRimSim(**bagging_start(box, 1000), faults=(slip,))
    cfg = LoopConfig(guards=GuardConfig(held_points=sim.held_offsets()), grasps=ON)
    rep = run_bagging(sim, SimDepthCamera(sim, rng=0), BaggingTask(box, 0.68), config=cfg,
                      max_steps=60, rng=0)  # fmt: skip
    assert rep.outcome is Outcome.FAULT and "grasp slipped: the right gripper" in rep.reason
    assert 22 <= rep.steps <= 25  # stopped within a few periods of the slip
    assert LoopConfig().grasps.enabled is False  # off by default


def test_the_controller_anchors_its_tracker_at_the_held_points(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With held points configured and the pose given, each tracked frame carries the
    held points at that pose (scipy's rotation, here) as anchors of weight
    ``perception.grasp_anchors``; without the pose, or with the weight 0, none."""
    from soibag.loop import BaggingController, BaggingTask, GuardConfig, LoopConfig
    from soibag.loop.config import PerceptionConfig

    box = catalogue()["coffee_box"]
    sim = BagRimSim(**bagging_start(box, 1000))
    cloud = rim_cloud(SimDepthCamera(sim, rng=0).capture())
    pose = sim.poses()
    offsets = sim.held_offsets()
    turn = [Rotation.from_rotvec(pose[6 * g + 3 : 6 * g + 6]) for g in range(2)]
    want = np.concatenate([pose[6 * g : 6 * g + 3] + turn[g].apply(offsets[g]) for g in range(2)])
    seen: list[tuple[np.ndarray | None, float]] = []
    original = SPRTracker.update

    def spy(self: SPRTracker, cloud: np.ndarray, **kwargs: object) -> object:
        if "anchor_weight" in kwargs:  # the tracked frame (not a first frame's retry)
            anchors = kwargs.get("anchors")
            weight = float(kwargs["anchor_weight"])  # type: ignore[arg-type]
            seen.append((None if anchors is None else np.asarray(anchors), weight))
        return original(self, cloud, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(SPRTracker, "update", spy)
    for weight in (1.0, 0.0):
        cfg = LoopConfig(guards=GuardConfig(held_points=offsets),
                         perception=PerceptionConfig(grasp_anchors=weight))  # fmt: skip
        bc = BaggingController(BaggingTask(box, 0.68), config=cfg)
        bc.observe(cloud, pose)
        bc.observe(cloud)
        (with_pose, w1), (without, _) = seen[-2:]
        assert without is None and w1 == weight
        if weight:
            assert with_pose is not None
            np.testing.assert_allclose(with_pose, want, atol=1e-12)
        else:
            assert with_pose is None
    assert LoopConfig().perception.grasp_anchors == 1.0
    with pytest.raises(ValueError, match=r"perception\.grasp_anchors"):
        PerceptionConfig(grasp_anchors=-0.5)


def test_a_gripper_whose_rim_drifts_past_half_the_bound_is_no_longer_trusted() -> None:
    """``trusted`` (where the loop anchors its tracker) is True before any judged frame
    and with the monitor off; a drift over half the bound withdraws it for that gripper
    only, and a drift back below restores it."""
    offsets, _ = scene()
    cfg = GraspConfig(enabled=True, baseline_frames=3, confirm_frames=5)
    mon = GraspMonitor(cfg, held_offsets=offsets)
    assert mon.trusted.tolist() == [True, True]
    rng = np.random.default_rng(1)
    history = []
    for k in range(10):
        slip = 0.0045 if 4 <= k < 7 else 0.0  # 4.5 mm: over half the 6 mm bound, not over it
        nodes, cloud, pose = frame(rng, slip=slip)
        reading = mon.update(nodes, pose, cloud=cloud)
        history.append((mon.trusted.tolist(), float(reading.drift[0])))
    for k, (trusted, drift) in enumerate(history):
        assert trusted[1]
        assert trusted[0] == (drift <= 0.5 * cfg.bound), (k, drift)
    assert [t[0] for t, _ in history[4:7]] == [False] * 3 and history[8][0][0]
    off = GraspMonitor(GraspConfig(enabled=False), held_offsets=offsets)
    nodes, cloud, pose = frame(rng, slip=0.02)
    off.update(nodes, pose, cloud=cloud)
    assert off.trusted.tolist() == [True, True]
