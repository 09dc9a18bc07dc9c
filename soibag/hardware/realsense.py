"""The RealSense driver: an Intel RealSense camera (the paper's D455) as a :class:`DepthCamera`.

Needs the ``realsense`` extra (``pip install "soibag[realsense]"``, which installs
``pyrealsense2``).  This module imports without it; :class:`RealSenseCamera` raises an
``ImportError`` naming the extra when it is first used.

Each :meth:`RealSenseCamera.capture` waits for a frame set, aligns the depth image to the
colour camera (``rs.align(rs.stream.color)``), multiplies the raw 16-bit depth by the
device's depth scale and returns an :class:`~soibag.hardware.protocols.RGBDFrame`: colour
``(H, W, 3)`` uint8 RGB, depth ``(H, W)`` float32 metres (0 = no reading), the colour
camera's pinhole intrinsics and ``T_world_camera``.

Playing back a recording
------------------------
``RealSenseCamera(from_file="run.db3")`` plays a recording made by the RealSense
Viewer, ``rs.recorder`` or ``rs.config.enable_record_to_file`` (librealsense ≥ 2.59
writes rosbag2 ``.db3`` files, older versions ROS 1 ``.bag`` files) through the same
``rs.pipeline`` and ``rs.align`` as a live camera, so a recording of a real D455 goes
through the whole perception stack as the live camera would.  The playback is not real
time: every frame set is delivered, in order, however long the caller takes per frame.
The recording must hold a depth stream (z16) and a colour stream (rgb8, bgr8, rgba8 or
bgra8); its intrinsics, depth units and device timestamps are used as recorded.  After
the last frame set :meth:`RealSenseCamera.capture` raises
:class:`~soibag.errors.RecordingEnded`; :meth:`RealSenseCamera.frames` iterates over
the whole recording.

Calibration file
----------------
``T_world_camera`` (the 4×4 rigid transform mapping camera coordinates — x right, y
down, z forward, metres — to world coordinates) is read by :func:`load_calibration` from

* a ``.npy`` file holding a ``(4, 4)`` float array, or
* a ``.json`` file holding either that matrix as a nested list or an object
  ``{"T_world_camera": [[...], [...], [...], [...]]}`` (other keys are ignored).

Translations are metres; the rotation must be proper (orthonormal, determinant +1).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType, TracebackType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._validate import check_int, check_positive, check_rigid_transform
from soibag.errors import CameraError, RecordingEnded
from soibag.hardware.protocols import CameraIntrinsics, RGBDFrame

__all__ = ["RealSenseCamera", "load_calibration"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


def _import_rs() -> ModuleType:
    try:
        import pyrealsense2 as rs  # an extra: imported only when a camera is used
    except ImportError as exc:
        raise ImportError(
            "RealSenseCamera needs pyrealsense2: install the extra with "
            "pip install 'soibag[realsense]'"
        ) from exc
    module: ModuleType = rs
    return module


def load_calibration(path: str | Path) -> FloatArray:
    """Read ``T_world_camera`` from a calibration file (format in the module docstring).

    Parameters
    ----------
    path : str or Path
        A ``.npy`` or ``.json`` file.

    Returns
    -------
    ndarray, shape (4, 4)
        The rigid transform, metres.

    Raises
    ------
    ValueError
        Unknown suffix, missing key, or not a rigid 4×4 transform.
    OSError
        The file cannot be read.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    data: object
    if suffix == ".npy":
        data = np.load(p, allow_pickle=False)
    elif suffix == ".json":
        data = json.loads(p.read_text(encoding="utf-8"))
        if isinstance(data, dict):
            if "T_world_camera" not in data:
                raise ValueError(f"{p}: a JSON object needs the key 'T_world_camera'")
            data = data["T_world_camera"]
    else:
        raise ValueError(f"calibration file must be .npy or .json, got {p.name!r}")
    return check_rigid_transform(data, f"T_world_camera in {p.name}")


#: Colour formats a recording may hold, and how each becomes RGB (channels kept, in order).
_COLOR_CHANNELS = {"rgb8": (0, 1, 2), "bgr8": (2, 1, 0), "rgba8": (0, 1, 2), "bgra8": (2, 1, 0)}


class RealSenseCamera:
    """An Intel RealSense RGB-D camera, depth aligned to colour; or a recording of one.

    Parameters
    ----------
    width, height : int, optional
        Stream size of a live camera, pixels (both streams; default 640 × 480).  Not with
        ``from_file``: a recording has its own.
    fps : int, optional
        Frame rate of a live camera, Hz (default 30).  Not with ``from_file``.
    serial : str, optional
        Serial number of the device to open (default: the first one found).  Not with
        ``from_file``.
    from_file : str or Path, optional
        Play back this recording (``.db3`` or ``.bag``) instead of opening a device; see
        the module docstring.
    T_world_camera : array_like, shape (4, 4), optional
        Camera-to-world transform, metres.  Exclusive with ``calibration``; default
        identity (camera coordinates are world coordinates).
    calibration : str or Path, optional
        A calibration file read by :func:`load_calibration`.
    timeout : float, optional
        Seconds :meth:`capture` waits for a frame set.

    Raises
    ------
    ValueError
        A bad size, rate or timeout; ``T_world_camera`` with ``calibration``; ``width``,
        ``height``, ``fps`` or ``serial`` with ``from_file``.
    FileNotFoundError
        ``from_file`` does not exist.

    Notes
    -----
    The colour stream's distortion coefficients are not used (the pinhole
    :class:`~soibag.hardware.protocols.CameraIntrinsics` has none); the D455's colour
    camera is close to distortion-free.  The pipeline starts on the first
    :meth:`capture` (or :meth:`start`) and stops on :meth:`close`.
    """

    def __init__(
        self,
        *,
        width: int | None = None,
        height: int | None = None,
        fps: int | None = None,
        serial: str | None = None,
        from_file: str | Path | None = None,
        T_world_camera: ArrayLike | None = None,
        calibration: str | Path | None = None,
        timeout: float = 1.0,
    ) -> None:
        if from_file is not None:
            given = [
                name
                for name, value in (
                    ("width", width),
                    ("height", height),
                    ("fps", fps),
                    ("serial", serial),
                )
                if value is not None
            ]
            if given:
                raise ValueError(
                    f"{', '.join(given)} cannot be given with from_file: a recording has "
                    "its own streams and device"
                )
            path = Path(from_file)
            if not path.is_file():
                raise FileNotFoundError(f"from_file: no such recording {str(path)!r}")
            self.from_file: Path | None = path
        else:
            self.from_file = None
        self.width = check_int(640 if width is None else width, "width", minimum=1)
        self.height = check_int(480 if height is None else height, "height", minimum=1)
        self.fps = check_int(30 if fps is None else fps, "fps", minimum=1)
        self.serial = serial
        self.timeout = check_positive(timeout, "timeout")
        if T_world_camera is not None and calibration is not None:
            raise ValueError("give T_world_camera or calibration, not both")
        if calibration is not None:
            T = load_calibration(calibration)
        elif T_world_camera is not None:
            T = check_rigid_transform(T_world_camera, "T_world_camera")
        else:
            T = np.eye(4)
        T.setflags(write=False)
        self.T_world_camera: FloatArray = T
        self._pipeline: Any = None
        self._playback: Any = None
        self._align: Any = None
        self._depth_scale = 0.0
        self._intrinsics: CameraIntrinsics | None = None
        self._channels = _COLOR_CHANNELS["rgb8"]
        self._frames_read = 0

    def start(self) -> RealSenseCamera:
        """Start the streams (depth z16 and colour rgb8) and read the depth scale.

        Returns
        -------
        RealSenseCamera
            ``self``.

        Raises
        ------
        ImportError
            pyrealsense2 is not installed.
        CameraError
            No device, or the streams cannot be started; a recording that cannot be read,
            or that has no depth stream or no colour stream (the message names what is
            missing and what the recording holds).
        """
        if self._pipeline is not None:
            return self
        rs = _import_rs()
        pipeline = rs.pipeline()
        config = rs.config()
        if self.from_file is not None:
            self._configure_playback(rs, pipeline, config, self.from_file)
        else:
            if self.serial is not None:
                config.enable_device(self.serial)
            config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
            config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        source = "the RealSense streams" if self.from_file is None else f"{self.from_file}"
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:
            raise CameraError(f"cannot start {source}: {exc}") from exc
        scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        if not (np.isfinite(scale) and scale > 0.0):
            pipeline.stop()
            raise CameraError(f"the device reports an invalid depth scale {scale}")
        if self.from_file is not None:
            self._playback = profile.get_device().as_playback()
        self._depth_scale = scale
        self._align = rs.align(rs.stream.color)
        self._pipeline = pipeline
        self._frames_read = 0
        logger.info(
            "RealSense %s started: %dx%d @ %d Hz, depth scale %g m",
            "live" if self.from_file is None else f"playback of {self.from_file.name}",
            self.width,
            self.height,
            self.fps,
            scale,
        )
        return self

    def _configure_playback(self, rs: Any, pipeline: Any, config: Any, path: Path) -> None:
        """Set ``config`` to play ``path``, not real time, depth and colour only."""
        try:
            probe = rs.config()
            probe.enable_device_from_file(str(path), repeat_playback=False)
            streams = probe.resolve(rs.pipeline_wrapper(rs.pipeline())).get_streams()
        except RuntimeError as exc:
            raise CameraError(f"cannot read the recording {path}: {exc}") from exc
        found: dict[Any, Any] = {}
        for s in streams:
            found.setdefault(s.stream_type(), s)
        held = ", ".join(
            f"{s.stream_name()} {s.format().name}"
            + (f" {v.width()}x{v.height()}" if (v := _video(s)) is not None else "")
            for s in streams
        )
        for kind, formats in (("depth", ("z16",)), ("color", tuple(_COLOR_CHANNELS))):
            stream = found.get(getattr(rs.stream, kind))
            what = "depth" if kind == "depth" else "colour"
            if stream is None:
                raise CameraError(
                    f"the recording {path} has no {what} stream (it holds: {held or 'none'}); "
                    f"RealSenseCamera needs a depth (z16) and a colour stream"
                )
            if stream.format().name not in formats:
                raise CameraError(
                    f"the recording {path} has {what} in {stream.format().name}; "
                    f"RealSenseCamera reads {what} in {' or '.join(formats)}"
                )
        color = found[rs.stream.color]
        self._channels = _COLOR_CHANNELS[color.format().name]
        video = color.as_video_stream_profile()
        self.width, self.height, self.fps = (
            int(video.width()),
            int(video.height()),
            int(color.fps()),
        )
        config.enable_device_from_file(str(path), repeat_playback=False)
        config.enable_stream(rs.stream.depth)
        config.enable_stream(rs.stream.color)
        # Not real time, set before the streams start (the device the pipeline will start
        # is the one resolved here): a playback started in real time drops the frames
        # that arrive before the switch.
        try:
            resolved = config.resolve(rs.pipeline_wrapper(pipeline))
        except RuntimeError as exc:
            raise CameraError(f"cannot play the recording {path}: {exc}") from exc
        resolved.get_device().as_playback().set_real_time(False)

    def close(self) -> None:
        """Stop the streams (idempotent)."""
        pipeline, self._pipeline = self._pipeline, None
        self._playback = None
        if pipeline is not None:
            pipeline.stop()

    def __enter__(self) -> RealSenseCamera:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def depth_scale(self) -> float:
        """Metres per raw depth unit (0 before :meth:`start`)."""
        return self._depth_scale

    @property
    def frames_read(self) -> int:
        """Frame sets delivered by :meth:`capture` since :meth:`start`."""
        return self._frames_read

    def capture(self) -> RGBDFrame:
        """The newest aligned colour + depth frame (of a recording: the next one).

        Returns
        -------
        RGBDFrame
            Colour ``(H, W, 3)`` uint8 RGB; depth ``(H, W)`` float32 metres (raw × depth
            scale, 0 = no reading); the colour camera's intrinsics; ``T_world_camera``;
            ``stamp`` the device timestamp in seconds.

        Raises
        ------
        RecordingEnded
            A recording has no frame set left (a :class:`CameraError`).
        CameraError
            No frame set within ``timeout``, or one without depth or colour.
        """
        self.start()
        timeout_ms = int(self.timeout * 1000)
        if self._playback is not None:
            frames = self._next_played(timeout_ms)
        else:
            try:
                frames = self._pipeline.wait_for_frames(timeout_ms)
            except RuntimeError as exc:
                raise CameraError(f"no RealSense frame within {self.timeout} s: {exc}") from exc
        aligned = self._align.process(frames)
        depth_frame = aligned.get_depth_frame()
        color_frame = aligned.get_color_frame()
        if not depth_frame or not color_frame:
            raise CameraError("the RealSense frame set lacks depth or colour")
        raw = np.asanyarray(depth_frame.get_data())
        pixels = np.asanyarray(color_frame.get_data())
        if self._channels != _COLOR_CHANNELS["rgb8"] or pixels.shape[-1] != 3:
            pixels = pixels[..., list(self._channels)]
        color = np.array(pixels, dtype=np.uint8, copy=True)
        if raw.dtype != np.uint16:
            raise CameraError(f"expected z16 depth, got dtype {raw.dtype}")
        depth = (raw.astype(np.float32) * np.float32(self._depth_scale)).astype(np.float32)
        intr = color_frame.profile.as_video_stream_profile().get_intrinsics()
        intrinsics = CameraIntrinsics(
            int(intr.width),
            int(intr.height),
            float(intr.fx),
            float(intr.fy),
            float(intr.ppx),
            float(intr.ppy),
        )
        if self._intrinsics is None and any(abs(float(c)) > 0.0 for c in intr.coeffs):
            logger.info("RealSense colour distortion %s ignored (pinhole model)", list(intr.coeffs))
        self._intrinsics = intrinsics
        self._frames_read += 1
        return RGBDFrame(
            color=color,
            depth=depth,
            intrinsics=intrinsics,
            T_world_camera=self.T_world_camera,
            stamp=float(frames.get_timestamp()) / 1000.0,
        )

    def _next_played(self, timeout_ms: int) -> Any:
        """The next frame set of the recording; a stopped playback ends it at once."""
        stopped = _import_rs().playback_status.stopped
        step = min(timeout_ms, 100)
        waited, idle_stopped = 0, 0
        while waited < timeout_ms:
            ok, frames = self._pipeline.try_wait_for_frames(step)
            if ok:
                return frames
            waited += step
            # the player stops after it has handed over its last frame: one more empty
            # wait after that and nothing is left on the way
            idle_stopped = idle_stopped + 1 if self._playback.current_status() == stopped else 0
            if idle_stopped >= 2:
                break
        if self._playback.current_status() == stopped:
            raise RecordingEnded(
                f"the recording {self.from_file} ended after {self._frames_read} frame sets"
            )
        raise CameraError(f"no frame set of {self.from_file} within {self.timeout} s")

    def frames(self) -> Iterator[RGBDFrame]:
        """Every frame of a recording in order, until it ends (a live camera: forever).

        Yields
        ------
        RGBDFrame
            As :meth:`capture`.

        Raises
        ------
        CameraError
            As :meth:`capture` (not :class:`~soibag.errors.RecordingEnded`: the end of the
            recording ends the iteration).
        """
        while True:
            try:
                frame = self.capture()
            except RecordingEnded:
                return
            yield frame


def _video(stream: Any) -> Any:
    """The video profile of a stream profile, or None (a motion stream)."""
    return stream.as_video_stream_profile() if stream.is_video_stream_profile() else None
