"""Several cameras: fusing their clouds, the simulated side camera, and the loop over them.

References: hand-computed voxel centroids (the fusion rule), the simulator's ground-truth
rim ``sim.rim()`` (what each camera's cloud and the fused cloud must lie on and cover),
and the run's own records (what a replay must reproduce).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from soibag.frames import resample_ring
from soibag.hardware.protocols import RGBDFrame
from soibag.loop import BaggingTask, RunRecorder, run_bagging
from soibag.objects import CATALOGUE_BOTTOM, BaggableObject, catalogue
from soibag.perception import DEFAULT_FUSION_VOXEL, fuse_clouds, rim_cloud, voxel_downsample
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim, SimDepthCamera, StaticRim
from soibag.sim.camera import side_camera_pose
from soibag.spr_gmm import SPRConfig

COFFEE = catalogue()["coffee_box"]


def rows_sorted(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a = np.asarray(a, dtype=np.float64)
    out: NDArray[np.float64] = a[np.lexsort(a.T[::-1])]
    return out


def coverage(cloud: NDArray[np.float64], truth: NDArray[np.float64], tol: float = 0.01) -> float:
    """Fraction of the true rim's nodes within ``tol`` of a cloud point."""
    if len(cloud) == 0:
        return 0.0
    d, _ = cKDTree(cloud).query(truth)
    return float(np.mean(d < tol))


def wide_box() -> BaggableObject:
    """A 15 x 8 x 8 cm box, bottom centre where the catalogue puts the coffee box's."""
    mesh = trimesh.creation.box(extents=(0.15, 0.08, 0.08))
    mesh.apply_translation(CATALOGUE_BOTTOM + np.array([0.0, 0.0, 0.04]))
    return BaggableObject("wide_box", mesh)


def below(obj: BaggableObject, depth: float = 0.15) -> NDArray[np.float64]:
    """Where the rim hangs at a hard start: ``depth`` below the object's bottom centre."""
    return np.array([*obj.centroid[:2], obj.bottom_height - depth], dtype=np.float64)


# ---------------------------------------------------------------- fuse_clouds


def test_fuse_clouds_one_point_per_voxel_by_hand() -> None:
    v = 0.01  # the grid is anchored at the origin: voxel k covers [k v, (k + 1) v)
    a = np.array([[0.001, 0.002, 0.003],   # voxel (0, 0, 0)
                  [0.004, 0.006, 0.008],   # voxel (0, 0, 0)
                  [0.015, 0.001, 0.001]])  # voxel (1, 0, 0)  # fmt: skip
    b = np.array([[0.003, 0.004, 0.005],     # voxel (0, 0, 0), seen by both
                  [-0.001, 0.002, 0.003]])  # voxel (-1, 0, 0): floor, not truncation  # fmt: skip
    expected = np.array(
        [
            [-0.001, 0.002, 0.003],
            [(0.001 + 0.004 + 0.003) / 3, (0.002 + 0.006 + 0.004) / 3, (0.003 + 0.008 + 0.005) / 3],
            [0.015, 0.001, 0.001],
        ]
    )
    out = fuse_clouds([a, b], voxel=v)
    assert out.shape == (3, 3) and out.dtype == np.float64
    np.testing.assert_allclose(rows_sorted(out), expected, atol=1e-15)
    # the order of the cameras does not matter; an empty cloud (a camera that sees
    # nothing this frame) changes nothing; lists are accepted
    np.testing.assert_allclose(rows_sorted(fuse_clouds([b, a], voxel=v)), expected, atol=1e-15)
    empty = np.zeros((0, 3))
    np.testing.assert_allclose(
        rows_sorted(fuse_clouds([empty, a.tolist(), b], voxel=v)), expected, atol=1e-15
    )
    assert fuse_clouds([empty, empty]).shape == (0, 3)
    # one cloud: its own voxel centroids
    np.testing.assert_allclose(
        rows_sorted(fuse_clouds([a], voxel=v)), rows_sorted(voxel_downsample(a, v)[0]), atol=1e-15
    )


def test_overlapping_views_do_not_double_the_weight() -> None:
    """Two cameras see the same stretch of rim: it counts once, as much as one seen alone."""
    rng = np.random.default_rng(0)
    v = DEFAULT_FUSION_VOXEL
    both = np.array([0.0021, 0.0022, 0.0023]) + rng.uniform(-1e-3, 1e-3, (30, 3))  # one voxel
    alone = np.array([[0.0171, 0.0012, 0.0013]])  # three voxels along x, one point
    cam_a = np.vstack([both[:15], alone])
    cam_b = both[15:]
    # plain concatenation: the tracker's voxel counts weigh the shared voxel 30 : 1
    _, counts = voxel_downsample(np.vstack([cam_a, cam_b]), v)
    assert sorted(counts.tolist()) == [1.0, 30.0]
    # fused: one point each, and the tracker's grid (the same voxel) keeps them, weight 1
    fused = fuse_clouds([cam_a, cam_b])
    assert fused.shape == (2, 3)
    again, counts = voxel_downsample(fused, SPRConfig().voxel or 0.0)
    assert counts.tolist() == [1.0, 1.0]
    np.testing.assert_allclose(rows_sorted(again), rows_sorted(fused), atol=1e-15)
    np.testing.assert_allclose(rows_sorted(fused)[0], both.mean(axis=0), atol=1e-15)


def test_fused_cloud_passes_the_tracker_grid_unchanged() -> None:
    """The default voxel is the tracker's, so its downsampling keeps the fused points."""
    assert SPRConfig().voxel == DEFAULT_FUSION_VOXEL
    rng = np.random.default_rng(1)
    clouds = [rng.uniform(-0.2, 0.2, (500, 3)), rng.uniform(-0.1, 0.3, (300, 3))]
    fused = fuse_clouds(clouds)
    cent, counts = voxel_downsample(fused, DEFAULT_FUSION_VOXEL)
    assert np.all(counts == 1.0)
    np.testing.assert_allclose(rows_sorted(cent), rows_sorted(fused), atol=1e-15)


def test_fuse_clouds_refuses_bad_input() -> None:
    a = np.zeros((4, 3))
    with pytest.raises(ValueError, match="at least one cloud"):
        fuse_clouds([])
    with pytest.raises(TypeError, match="single array"):
        fuse_clouds(a)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="sequence"):
        fuse_clouds(3.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"clouds\[1\]"):
        fuse_clouds([a, np.array([[0.0, np.nan, 0.0]])])
    with pytest.raises(ValueError, match=r"clouds\[0\]"):
        fuse_clouds([np.zeros((4, 2)), a])
    for bad in (0.0, -0.01):
        with pytest.raises(ValueError, match="voxel"):
            fuse_clouds([a], voxel=bad)


# ---------------------------------------------------------------- two simulated cameras


def two_cameras(
    sim: BagRimSim, obj: BaggableObject, **opts: Any
) -> tuple[SimDepthCamera, SimDepthCamera]:
    top = SimDepthCamera(sim, rng=1, **opts)  # the default: 1 m above the object, looking down
    side = SimDepthCamera(sim, rng=2, T_world_camera=side_camera_pose(below(obj)), **opts)
    return top, side


def test_both_cameras_deproject_onto_the_true_rim() -> None:
    """A rim point seen by both cameras lands at the same world point from each.

    Reference: the simulator's ground-truth rim, whose node polyline is the centre line of
    the tube the renderer draws (radius ``r`` = 4 mm).  Noise-free frames, so what is left
    is geometry: ``rim_cloud`` pushes each visible surface point ``π r / 4`` back along its
    ray, which leaves it within ``r·sqrt(1 + (π/4)²)`` (1.27 r) of the centre line, and the
    points around a node centred on it across the tube.
    """
    obj = wide_box()
    sim = BagRimSim(**bagging_start(obj, 0))
    top, side = two_cameras(sim, obj, depth_noise=0.0, dropout=0.0, outliers=0.0)
    truth = sim.rim()
    line = cKDTree(resample_ring(truth, 4000))  # the centre line, every 0.2 mm
    frames = [top.capture(), side.capture()]
    clouds = [rim_cloud(f) for f in frames]
    r = 0.004
    for cloud in clouds:
        assert len(cloud) > 100
        d, _ = line.query(cloud)
        assert d.max() < r * math.hypot(1.0, math.pi / 4.0) + 3e-4

    def centres(cloud: NDArray[np.float64]) -> dict[int, NDArray[np.float64]]:
        """The mean of the points within 6 mm of each node that has at least 3 of them."""
        near = cKDTree(cloud).query_ball_point(truth, r=0.006)
        return {i: cloud[ix].mean(axis=0) for i, ix in enumerate(near) if len(ix) >= 3}

    tangent = np.roll(truth, -1, axis=0) - np.roll(truth, 1, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1)[:, None]

    def across(v: NDArray[np.float64], i: int) -> float:
        """The part of ``v`` across the rim at node ``i`` (along it, a ball's centroid slides)."""
        return float(np.linalg.norm(v - np.dot(v, tangent[i]) * tangent[i]))

    c_top, c_side = centres(clouds[0]), centres(clouds[1])
    both = sorted(set(c_top) & set(c_side))
    assert len(both) >= 16
    gaps = [across(c_top[i] - c_side[i], i) for i in both]
    for i in both:
        assert across(c_top[i] - truth[i], i) < 3.5e-3
        assert across(c_side[i] - truth[i], i) < 3.5e-3
    assert np.median(gaps) < 2.5e-3 and max(gaps) < 5e-3
    # the check has teeth: the side frame deprojected with its pose 1 cm off
    T = frames[1].T_world_camera.copy()
    T[:3, 3] += [0.0, 0.0, 0.01]
    f = frames[1]
    wrong = rim_cloud(RGBDFrame(f.color, f.depth, f.intrinsics, T, f.stamp))
    assert np.median(line.query(wrong)[0]) > 7e-3


@pytest.mark.parametrize("seed", [0, 2, 5])
def test_side_camera_sees_what_the_wide_box_hides(seed: int) -> None:
    """Coverage of the true rim: the fused cloud covers far more than the top camera."""
    obj = wide_box()
    sim = BagRimSim(**bagging_start(obj, seed))
    top, side = two_cameras(sim, obj)
    truth = sim.rim()
    c_top, c_side = rim_cloud(top.capture()), rim_cloud(side.capture())
    alone = coverage(c_top, truth)
    fused = coverage(fuse_clouds([c_top, c_side]), truth)
    assert alone < 0.8  # the box hides part of the rim from above
    assert fused >= 0.85 and fused >= alone + 0.15


# ---------------------------------------------------------------- run_bagging


class CountingArm:
    """A DualArm that moves nothing and counts its calls."""

    def __init__(self) -> None:
        self.r = np.zeros(12)
        self.steps = 0
        self.stopped = 0

    def poses(self) -> NDArray[np.float64]:
        return self.r.copy()

    def step(self, u: Any) -> None:
        self.steps += 1
        self.r = self.r + np.asarray(u, dtype=np.float64)

    def stop(self) -> None:
        self.stopped += 1


def static_source() -> StaticRim:
    t = 2 * np.pi * np.arange(64) / 64
    ring = np.column_stack([0.11 * np.cos(t), 0.11 * np.sin(t), np.full(64, 0.28)])
    return StaticRim(ring, obj=COFFEE)


def static_camera(rng: int, T: NDArray[np.float64] | None = None) -> SimDepthCamera:
    opts: dict[str, Any] = {"render_grippers": False}
    if T is not None:
        opts["T_world_camera"] = T
    return SimDepthCamera(static_source(), rng=rng, **opts)


STATIC_TASK = BaggingTask(COFFEE, 0.69)


def test_run_bagging_refuses_bad_camera_sequences(tmp_path: Path) -> None:
    arm = CountingArm()
    cam = static_camera(1)
    with pytest.raises(ValueError, match="empty"):
        run_bagging(arm, [], STATIC_TASK)
    with pytest.raises(TypeError, match=r"camera\[1\].*capture"):
        run_bagging(arm, [cam, object()], STATIC_TASK)  # type: ignore[list-item]
    with pytest.raises(TypeError, match="camera"):
        run_bagging(arm, 42, STATIC_TASK)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"camera\[0\] and camera\[1\] are the same object"):
        run_bagging(arm, [cam, cam], STATIC_TASK)
    assert arm.steps == 0 and arm.stopped == 0  # refused before anything was read


@pytest.mark.parametrize(
    "offset",
    [
        (np.zeros(3), 0.0),  # the same pose: a duplicated calibration
        (np.array([0.0005, 0.0, 0.0]), 0.0),  # 0.5 mm apart
        (np.zeros(3), 0.005),  # 0.005 rad apart
    ],
)
def test_run_bagging_refuses_two_cameras_with_the_same_pose(
    tmp_path: Path, offset: tuple[NDArray[np.float64], float]
) -> None:
    shift, angle = offset
    a = static_camera(1)
    T = a.T_world_camera
    T[:3, :3] = T[:3, :3] @ Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()
    T[:3, 3] += shift
    b = static_camera(2, T)
    arm = CountingArm()
    path = tmp_path / "run.jsonl"
    rec = RunRecorder(path)
    with pytest.raises(ValueError, match=r"camera\[0\] and camera\[1\] have the same pose"):
        run_bagging(arm, [a, b], STATIC_TASK, recorder=rec)
    rec.close()
    assert arm.steps == 0  # nothing moved
    assert not path.exists()  # nothing recorded


def test_two_cameras_just_apart_are_accepted() -> None:
    a = static_camera(1)
    T = a.T_world_camera
    T[0, 3] += 0.002  # 2 mm: beyond the 1 mm tolerance
    arm = CountingArm()
    rep = run_bagging(arm, [a, static_camera(2, T)], STATIC_TASK, max_steps=0, rng=0)
    assert arm.steps > 0  # the probe began: the cameras were accepted
    assert arm.stopped >= 1 and rep.steps == 0  # (the static rim does not follow the probe)


class StaleCamera:
    """Returns its first frame for ever (a camera whose driver stopped)."""

    def __init__(self, camera: SimDepthCamera) -> None:
        self.camera = camera
        self.frame: RGBDFrame | None = None

    def capture(self) -> RGBDFrame:
        if self.frame is None:
            self.frame = self.camera.capture()
        return self.frame


class FailingCamera:
    """Raises after its first frame."""

    def __init__(self, camera: SimDepthCamera) -> None:
        self.camera = camera
        self.calls = 0

    def capture(self) -> RGBDFrame:
        self.calls += 1
        if self.calls > 1:
            raise TimeoutError("no frame within 1 s")
        return self.camera.capture()


def test_each_camera_has_its_own_stale_check_and_faults_name_it() -> None:
    T = side_camera_pose([0.0, 0.0, 0.28], azimuth=0.3)
    arm = CountingArm()
    rep = run_bagging(arm, [static_camera(1), StaleCamera(static_camera(2, T))], STATIC_TASK,
                      max_steps=3, rng=0)  # fmt: skip
    assert not rep.success and rep.steps == 0 and arm.stopped >= 1
    assert rep.reason.startswith("camera[1] stopped delivering frames"), rep.reason
    arm = CountingArm()
    rep = run_bagging(arm, [static_camera(1), FailingCamera(static_camera(2, T))], STATIC_TASK,
                      max_steps=3, rng=0)  # fmt: skip
    assert not rep.success and arm.stopped >= 1
    assert rep.reason.startswith("camera[1]: TimeoutError: no frame within 1 s"), rep.reason


class SlowCamera:
    """A camera whose reads take at least ``delay`` seconds."""

    def __init__(self, camera: SimDepthCamera, delay: float) -> None:
        self.camera = camera
        self.delay = delay

    def capture(self) -> RGBDFrame:
        time.sleep(self.delay)
        return self.camera.capture()


def test_two_camera_run_on_the_simulator_records_and_replays(tmp_path: Path) -> None:
    """A short closed-loop run with a top and a side camera: it runs, fuses, replays.

    No outcome is pinned (5 steps do not bag); what is checked is the plumbing.
    """
    sim = BagRimSim(**bagging_start(COFFEE, 1000))
    top, side = two_cameras(sim, COFFEE)
    delay = 0.005
    path = tmp_path / "two.jsonl"
    with RunRecorder(path) as rec:
        rep = run_bagging(sim, (top, SlowCamera(side, delay)), BaggingTask(COFFEE, 0.68),
                          max_steps=5, rng=0, recorder=rec)  # fmt: skip
    assert rep.steps == 5, rep.reason
    records = RunRecorder.load(path)
    header = records[0]
    assert header["type"] == "start" and header["n_cameras"] == 2
    np.testing.assert_allclose(header["camera_poses"][0], top.T_world_camera, atol=1e-12)
    np.testing.assert_allclose(header["camera_poses"][1], side.T_world_camera, atol=1e-12)
    # the stage timings exist, and the capture stage covers both cameras (the slow one too)
    assert set(rep.timings) >= {"capture", "perception", "tracking", "control", "cycle"}
    assert all(math.isfinite(t) and t >= 0.0 for t in rep.timings.values())
    assert rep.timings["capture"] >= delay
    steps = [r for r in records if r["type"] == "step"]
    assert len(steps) == 5 and all(r["timings"]["capture"] >= delay for r in steps)
    # the tracked rim is the simulator's (both clouds in the same world frame)
    dense = resample_ring(sim.rim(), 2000)
    err = np.linalg.norm(rep.estimates[-1][:, None] - dense[None], axis=2).min(axis=1)
    assert np.median(err) < 0.005
    again = RunRecorder.replay(path)
    for f in ("success", "outcome", "reason", "steps", "phases", "final_error", "timings",
              "timings_p95", "setup_s", "verdict", "time_s"):  # fmt: skip
        assert getattr(again, f) == getattr(rep, f), f
    for f in ("estimates", "errors", "commands"):
        np.testing.assert_array_equal(getattr(again, f), getattr(rep, f))
    # one camera: the header says so, and the cloud goes to the tracker unfused
    one = BagRimSim(**bagging_start(COFFEE, 1000))
    with RunRecorder(tmp_path / "one.jsonl") as rec:
        run_bagging(one, SimDepthCamera(one, rng=1), BaggingTask(COFFEE, 0.68), max_steps=0,
                    rng=0, recorder=rec)  # fmt: skip
    assert RunRecorder.load(tmp_path / "one.jsonl")[0]["n_cameras"] == 1
