"""The RealSense driver: an Intel RealSense camera (the paper's D455) as a :class:`DepthCamera`.

Needs the ``realsense`` extra (``pip install "soibag[realsense]"``, which installs
``pyrealsense2``).  This module imports without it; :class:`RealSenseCamera` raises an
``ImportError`` naming the extra when it is first used.

Each :meth:`RealSenseCamera.capture` waits for a frame set, aligns the depth image to the
colour camera (``rs.align(rs.stream.color)``), multiplies the raw 16-bit depth by the
device's depth scale and returns an :class:`~soibag.hardware.protocols.RGBDFrame`: colour
``(H, W, 3)`` uint8 RGB, depth ``(H, W)`` float32 metres (0 = no reading), the colour
camera's pinhole intrinsics and ``T_world_camera``.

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
from pathlib import Path
from types import ModuleType, TracebackType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._validate import check_int, check_positive, check_rigid_transform
from soibag.errors import CameraError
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


class RealSenseCamera:
    """An Intel RealSense RGB-D camera, depth aligned to colour.

    Parameters
    ----------
    width, height : int, optional
        Stream size, pixels (both streams).
    fps : int, optional
        Frame rate, Hz.
    serial : str, optional
        Serial number of the device to open (default: the first one found).
    T_world_camera : array_like, shape (4, 4), optional
        Camera-to-world transform, metres.  Exclusive with ``calibration``; default
        identity (camera coordinates are world coordinates).
    calibration : str or Path, optional
        A calibration file read by :func:`load_calibration`.
    timeout : float, optional
        Seconds :meth:`capture` waits for a frame set.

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
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        serial: str | None = None,
        T_world_camera: ArrayLike | None = None,
        calibration: str | Path | None = None,
        timeout: float = 1.0,
    ) -> None:
        self.width = check_int(width, "width", minimum=1)
        self.height = check_int(height, "height", minimum=1)
        self.fps = check_int(fps, "fps", minimum=1)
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
        self._align: Any = None
        self._depth_scale = 0.0
        self._intrinsics: CameraIntrinsics | None = None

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
            No device, or the streams cannot be started.
        """
        if self._pipeline is not None:
            return self
        rs = _import_rs()
        pipeline = rs.pipeline()
        config = rs.config()
        if self.serial is not None:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:
            raise CameraError(f"cannot start the RealSense streams: {exc}") from exc
        scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        if not (np.isfinite(scale) and scale > 0.0):
            pipeline.stop()
            raise CameraError(f"the device reports an invalid depth scale {scale}")
        self._depth_scale = scale
        self._align = rs.align(rs.stream.color)
        self._pipeline = pipeline
        logger.info(
            "RealSense started: %dx%d @ %d Hz, depth scale %g m",
            self.width,
            self.height,
            self.fps,
            scale,
        )
        return self

    def close(self) -> None:
        """Stop the streams (idempotent)."""
        pipeline, self._pipeline = self._pipeline, None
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

    def capture(self) -> RGBDFrame:
        """The newest aligned colour + depth frame.

        Returns
        -------
        RGBDFrame
            Colour ``(H, W, 3)`` uint8 RGB; depth ``(H, W)`` float32 metres (raw × depth
            scale, 0 = no reading); the colour camera's intrinsics; ``T_world_camera``;
            ``stamp`` the device timestamp in seconds.

        Raises
        ------
        CameraError
            No frame set within ``timeout``, or one without depth or colour.
        """
        self.start()
        try:
            frames = self._pipeline.wait_for_frames(int(self.timeout * 1000))
        except RuntimeError as exc:
            raise CameraError(f"no RealSense frame within {self.timeout} s: {exc}") from exc
        aligned = self._align.process(frames)
        depth_frame = aligned.get_depth_frame()
        color_frame = aligned.get_color_frame()
        if not depth_frame or not color_frame:
            raise CameraError("the RealSense frame set lacks depth or colour")
        raw = np.asanyarray(depth_frame.get_data())
        color = np.array(np.asanyarray(color_frame.get_data()), dtype=np.uint8, copy=True)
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
        return RGBDFrame(
            color=color,
            depth=depth,
            intrinsics=intrinsics,
            T_world_camera=self.T_world_camera,
            stamp=float(frames.get_timestamp()) / 1000.0,
        )
