"""RealSenseCamera on the real librealsense: simulated frames recorded, then played back.

A ``pyrealsense2.software_device`` with a depth sensor (z16, with the ``depth_units``
option) and a colour sensor (rgb8) stands in for a D455: its streams are opened and
started into an ``rs.syncer`` and fed frames rendered by :class:`SimDepthCamera`, while
``rs.recorder`` writes them to a file (rosbag2 ``.db3`` since librealsense 2.59).  The
file then plays back through :class:`RealSenseCamera` (``from_file=``): a real
``rs.pipeline`` with ``config.enable_device_from_file`` and a real ``rs.align``.

The simulated D455 has its depth imager 59 mm beside the colour camera, with intrinsics
of its own, so the alignment of depth to colour does real work; the tracked rim from the
played-back recording is compared with the rim the same perception + tracker stack finds
on the simulator's own frames, and with the simulator's true rim.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from soibag.errors import CameraError, RecordingEnded
from soibag.frames import resample_ring
from soibag.hardware.protocols import CameraIntrinsics, DepthCamera, RGBDFrame
from soibag.hardware.realsense import RealSenseCamera
from soibag.loop import LoopConfig
from soibag.loop.cameras import CameraRig
from soibag.objects import catalogue
from soibag.sim import BagRimSim, SimDepthCamera
from soibag.spr_gmm import SPRTracker

rs = pytest.importorskip("pyrealsense2")

#: librealsense 2.59 records rosbag2 (and insists on the .db3 extension); older ones ROS 1.
SUFFIX = ".db3" if tuple(int(p) for p in rs.__version__.split(".")[:2]) >= (2, 59) else ".bag"
FPS = 30
#: Not a D4xx's default 1 mm, so a depth scale that is not read from the file cannot pass.
DEPTH_UNITS = 1e-4
#: A D455's colour and depth cameras at 640 × 480 (typical factory calibrations).
COLOR_INTRINSICS = CameraIntrinsics(640, 480, 383.2, 382.8, 321.4, 241.6)
DEPTH_INTRINSICS = CameraIntrinsics(640, 480, 390.5, 390.5, 318.9, 239.2)
#: Depth-to-colour extrinsics of the simulated D455: p_color = R p_depth + t (metres).
R_COLOR_DEPTH = Rotation.from_rotvec([0.002, -0.003, 0.001]).as_matrix()
T_COLOR_DEPTH = np.array([0.059, 0.0002, -0.0004])
N_FRAMES = 15
N_X = 32

FloatArray = NDArray[np.float64]


def _rs_intrinsics(c: CameraIntrinsics) -> object:
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = c.width, c.height, c.fx, c.fy, c.cx, c.cy
    i.model = rs.distortion.brown_conrady
    i.coeffs = [0.0] * 5
    return i


def write_recording(
    path: Path,
    *,
    depth: Sequence[NDArray[np.uint16]] | None,
    color: Sequence[NDArray[np.uint8]] | None,
    depth_intrinsics: CameraIntrinsics = DEPTH_INTRINSICS,
    color_intrinsics: CameraIntrinsics = COLOR_INTRINSICS,
    extrinsics: tuple[FloatArray, FloatArray] = (R_COLOR_DEPTH, T_COLOR_DEPTH),
    depth_units: float = DEPTH_UNITS,
    color_format: str = "rgb8",
    depth_format: str = "z16",
) -> Path:
    """Record frames through a software device (either stream may be left out).

    Frame ``k`` of each stream is stamped ``k / FPS`` s on the hardware clock.
    """
    dev = rs.software_device()
    sensors: list[tuple[object, object, Sequence[np.ndarray]]] = []
    profiles = {}
    for kind, frames, intr, fmt, uid in (
        ("depth", depth, depth_intrinsics, depth_format, 0),
        ("color", color, color_intrinsics, color_format, 1),
    ):
        if frames is None:
            continue
        sensor = dev.add_sensor("Stereo Module" if kind == "depth" else "RGB Camera")
        vs = rs.video_stream()
        vs.type = getattr(rs.stream, kind)
        vs.index, vs.uid, vs.fps = 0, uid, FPS
        vs.width, vs.height = intr.width, intr.height
        vs.fmt = getattr(rs.format, fmt)
        vs.bpp = frames[0].itemsize * (frames[0].shape[2] if frames[0].ndim == 3 else 1)
        vs.intrinsics = _rs_intrinsics(intr)
        profile = sensor.add_video_stream(vs)
        if kind == "depth":
            sensor.add_read_only_option(rs.option.depth_units, depth_units)
        profiles[kind] = profile
        sensors.append((sensor, profile, frames))
    if len(profiles) == 2:
        e = rs.extrinsics()
        R, t = extrinsics
        e.rotation = np.asarray(R).T.ravel().tolist()  # column-major
        e.translation = np.asarray(t).tolist()
        profiles["depth"].register_extrinsics_to(profiles["color"], e)
    dev.create_matcher(rs.matchers.default)
    recorder = rs.recorder(str(path), dev)
    syncer = rs.syncer()
    for sensor, profile, _ in sensors:
        sensor.open(profile)
        sensor.start(syncer)
    for k in range(len(sensors[0][2])):
        for sensor, profile, frames in sensors:
            img = np.ascontiguousarray(frames[k])
            f = rs.software_video_frame()
            f.pixels = img
            f.bpp = img.itemsize * (img.shape[2] if img.ndim == 3 else 1)
            f.stride = img.shape[1] * f.bpp
            f.timestamp = k * 1000.0 / FPS
            f.domain = rs.timestamp_domain.hardware_clock
            f.frame_number = k
            f.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(f)
        syncer.wait_for_frames(1000)
    for sensor, _, _ in sensors:
        sensor.stop()
        sensor.close()
    del recorder  # closes the file
    return path


def _rms_to_curve(points: FloatArray, ring: FloatArray) -> float:
    """RMS distance of ``points`` to the closed polyline through ``ring``, m."""
    d, _ = cKDTree(resample_ring(ring, 4000)).query(points)
    return float(np.sqrt(np.mean(d**2)))


def _curve_distance(a: FloatArray, b: FloatArray) -> float:
    """Symmetric RMS distance between two rims as curves (not node by node), m."""
    return max(_rms_to_curve(a, b), _rms_to_curve(b, a))


class _Stack:
    """The loop's perception + tracker on one camera (as ``run_bagging`` builds them)."""

    def __init__(self, camera: DepthCamera, perimeter: float) -> None:
        cfg = LoopConfig()
        self.rig = CameraRig([camera], cfg.perception.stale_frames,
                             cfg.perception.depth_offset, 0.004)  # fmt: skip
        self.tracker = SPRTracker(N_X, cfg.tracker_config, perimeter=perimeter)

    def track(self) -> tuple[float, FloatArray]:
        frames = self.rig.capture()
        res = self.tracker.update(self.rig.cloud(frames))
        return frames[0].stamp, res.nodes


class _Keeping:
    """A camera that keeps every frame it hands over."""

    def __init__(self, camera: DepthCamera) -> None:
        self.camera = camera
        self.frames: list[RGBDFrame] = []

    def capture(self) -> RGBDFrame:
        frame = self.camera.capture()
        self.frames.append(frame)
        return frame


@dataclass(frozen=True)
class SimRecording:
    path: Path
    T_world_camera: FloatArray
    perimeter: float
    stamps: list[float]
    direct: list[FloatArray]  # the stack's rim on the simulator's frames
    truth: list[FloatArray]  # the simulator's rim


@pytest.fixture(scope="module")
def sim_recording(tmp_path_factory: pytest.TempPathFactory) -> SimRecording:
    """15 frames of a bag rising under the coffee box, as a D455 would record them."""
    sim = BagRimSim(obj=catalogue()["coffee_box"], rng=0)
    color_cam = SimDepthCamera(sim, rng=1, intrinsics=COLOR_INTRINSICS)
    T_wc = np.array(color_cam.options.T_world_camera)
    T_cd = np.eye(4)
    T_cd[:3, :3], T_cd[:3, 3] = R_COLOR_DEPTH, T_COLOR_DEPTH
    depth_cam = SimDepthCamera(sim, rng=2, intrinsics=DEPTH_INTRINSICS, T_world_camera=T_wc @ T_cd)

    seen = _Keeping(color_cam)
    stack = _Stack(seen, sim.perimeter)
    u = np.zeros(12)
    u[[2, 8]] = 0.004  # both arms up 4 mm a frame
    depth, stamps, direct, truth = [], [], [], []
    for _ in range(N_FRAMES):
        stamp, nodes = stack.track()
        d = depth_cam.capture().depth
        depth.append(np.round(d / DEPTH_UNITS).astype(np.uint16))
        stamps.append(stamp)
        direct.append(nodes)
        truth.append(sim.rim())
        sim.step(u)
    path = tmp_path_factory.mktemp("rs") / f"sim_d455{SUFFIX}"
    write_recording(path, depth=depth, color=[f.color for f in seen.frames])
    return SimRecording(path, T_wc, sim.perimeter, stamps, direct, truth)


def test_the_played_back_rim_is_the_simulators(sim_recording: SimRecording) -> None:
    rec = sim_recording
    camera = RealSenseCamera(from_file=rec.path, T_world_camera=rec.T_world_camera)
    with camera:
        assert isinstance(camera, DepthCamera)
        stack = _Stack(camera, rec.perimeter)
        played = [stack.track() for _ in range(N_FRAMES)]
        with pytest.raises(RecordingEnded, match=rf"ended after {N_FRAMES} frame sets"):
            camera.capture()
        # the depth units and the colour stream's size and rate come from the recording
        assert camera.depth_scale == pytest.approx(DEPTH_UNITS, rel=1e-6)
        assert (camera.width, camera.height, camera.fps) == (640, 480, FPS)
    # every frame set, in order (a real-time playback drops the first ones)
    assert [s for s, _ in played] == pytest.approx([k / FPS for k in range(N_FRAMES)])
    assert [s for s, _ in played] == pytest.approx(rec.stamps)
    to_direct = [_curve_distance(n, d) for (_, n), d in zip(played, rec.direct, strict=True)]
    to_truth = [_rms_to_curve(n, t) for (_, n), t in zip(played, rec.truth, strict=True)]
    direct_to_truth = [_rms_to_curve(d, t) for d, t in zip(rec.direct, rec.truth, strict=True)]
    # within 3 mm of the rim tracked on the simulator's own frames (measured: 1.1-1.3 mm)
    assert max(to_direct) < 3e-3, np.round(np.array(to_direct) * 1e3, 2)
    # and as close to the true rim as that one, within a millimetre (both about 2.5 mm)
    assert np.mean(to_truth) < np.mean(direct_to_truth) + 1e-3, (to_truth, direct_to_truth)
    # a wrong depth scale, or depth left unaligned, moves the rim by centimetres
    assert np.mean(to_truth) < 5e-3


def test_playback_reproduces_the_recorded_frames(tmp_path: Path) -> None:
    """Depth rendered where the colour camera is: the aligned frames are the recorded ones."""
    sim = BagRimSim(obj=catalogue()["grapefruit"], rng=3)
    # no flying pixels: rs.align's float32 round trip can move a far one by a row
    cam = SimDepthCamera(sim, rng=4, intrinsics=COLOR_INTRINSICS, outliers=0.0)
    frames = [cam.capture() for _ in range(4)]
    raw = [np.round(f.depth / DEPTH_UNITS).astype(np.uint16) for f in frames]
    path = write_recording(tmp_path / f"same_view{SUFFIX}", depth=raw,
                           color=[f.color for f in frames], depth_intrinsics=COLOR_INTRINSICS,
                           extrinsics=(np.eye(3), np.zeros(3)))  # fmt: skip
    T = np.array(cam.options.T_world_camera)
    with RealSenseCamera(from_file=path, T_world_camera=T, timeout=2.0) as camera:
        played = list(camera.frames())
        assert camera.frames_read == 4
    assert len(played) == 4
    for k, (f, r) in enumerate(zip(played, raw, strict=True)):
        np.testing.assert_array_equal(f.color, frames[k].color)
        assert f.depth.dtype == np.float32
        # the depth in metres: raw units × the recorded depth units, pixel for pixel
        np.testing.assert_allclose(f.depth, r * DEPTH_UNITS, rtol=1e-6, atol=0)
        i = f.intrinsics
        assert (i.width, i.height) == (640, 480)
        np.testing.assert_allclose([i.fx, i.fy, i.cx, i.cy], [383.2, 382.8, 321.4, 241.6],
                                   rtol=1e-6)  # fmt: skip
        np.testing.assert_array_equal(f.T_world_camera, T)
        assert f.stamp == pytest.approx(k / FPS)


def _tiny(k: int, channels: int = 3) -> NDArray[np.uint8]:
    return np.full((48, 64, channels), 40 * k + 10, np.uint8) + np.arange(channels, dtype=np.uint8)


SMALL = CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
DEPTH = [np.full((48, 64), 5000 + k, np.uint16) for k in range(3)]


def test_colour_formats_become_rgb(tmp_path: Path) -> None:
    for fmt, channels, order in (("bgr8", 3, [2, 1, 0]), ("rgba8", 4, [0, 1, 2])):
        color = [_tiny(k, channels) for k in range(3)]
        path = write_recording(tmp_path / f"{fmt}{SUFFIX}", depth=DEPTH, color=color,
                               depth_intrinsics=SMALL, color_intrinsics=SMALL,
                               extrinsics=(np.eye(3), np.zeros(3)), color_format=fmt)  # fmt: skip
        with RealSenseCamera(from_file=path) as camera:
            played = list(camera.frames())
        assert len(played) == 3
        for k, f in enumerate(played):
            assert f.color.shape == (48, 64, 3)
            np.testing.assert_array_equal(f.color, color[k][..., order])
            # (rs.align's rounding leaves a few columns of this tiny image without depth)
            seen = f.depth > 0
            assert seen.mean() > 0.8
            np.testing.assert_allclose(f.depth[seen], (5000 + k) * DEPTH_UNITS, rtol=1e-6)


def test_a_recording_without_depth_or_colour_is_refused(tmp_path: Path) -> None:
    color = [_tiny(k) for k in range(3)]
    path = write_recording(tmp_path / f"colour_only{SUFFIX}", depth=None, color=color,
                           color_intrinsics=SMALL)  # fmt: skip
    camera = RealSenseCamera(from_file=path)
    with pytest.raises(CameraError, match=r"no depth stream \(it holds: Color rgb8 64x48\)"):
        camera.capture()
    path = write_recording(tmp_path / f"depth_only{SUFFIX}", depth=DEPTH, color=None,
                           depth_intrinsics=SMALL)  # fmt: skip
    with pytest.raises(CameraError, match=r"no colour stream \(it holds: Depth z16 64x48\)"):
        RealSenseCamera(from_file=path).start()
    path = write_recording(tmp_path / f"y16{SUFFIX}", depth=DEPTH, color=color, depth_format="y16",
                           depth_intrinsics=SMALL, color_intrinsics=SMALL)  # fmt: skip
    with pytest.raises(CameraError, match=r"depth in y16; RealSenseCamera reads depth in z16"):
        RealSenseCamera(from_file=path).start()
    garbage = tmp_path / f"garbage{SUFFIX}"
    garbage.write_bytes(b"not a recording" * 100)
    with pytest.raises(CameraError, match="cannot read the recording"):
        RealSenseCamera(from_file=garbage).start()
    with pytest.raises(FileNotFoundError, match="no such recording"):
        RealSenseCamera(from_file=tmp_path / f"missing{SUFFIX}")
    with pytest.raises(ValueError, match="width, serial cannot be given with from_file"):
        RealSenseCamera(from_file=path, width=640, serial="123")
