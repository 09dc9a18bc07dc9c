"""The loop's cameras: stale-frame detection, several cameras, their fused rim cloud."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from soibag._validate import check_int
from soibag.errors import ControlFault
from soibag.hardware.protocols import DepthCamera, RGBDFrame
from soibag.perception import fuse_clouds, rim_cloud

__all__ = [
    "SAME_POSE_ROTATION",
    "SAME_POSE_TRANSLATION",
    "CameraRig",
    "FrameReader",
    "SamePoseError",
    "as_cameras",
    "check_distinct_poses",
]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)


#: Two cameras whose first frames' ``T_world_camera`` are less than this far apart, m ...
SAME_POSE_TRANSLATION: float = 1e-3
#: ... and less than this rotation angle apart, rad (both), are refused by
#: :func:`run_bagging` as the same view twice (a duplicated calibration, say).
SAME_POSE_ROTATION: float = 1e-2


class FrameReader:
    """Camera reads: a frame whose stamp does not advance is not a new frame.

    Parameters
    ----------
    camera : DepthCamera
        The camera.
    patience : int
        Reads without a new stamp before the camera counts as stopped.
    name : str, optional
        What the fault messages call the camera (``"camera[1]"`` among several).
    """

    def __init__(self, camera: DepthCamera, patience: int, *, name: str = "the camera") -> None:
        self.camera = camera
        self.patience = check_int(patience, "patience", minimum=0)
        self.name = str(name)
        self.last_stamp = -math.inf

    def capture(self) -> RGBDFrame:
        """The next new frame.

        Raises
        ------
        ControlFault
            The camera returned something else than an ``RGBDFrame``, or no new frame in
            ``patience + 1`` reads.
        """
        for _ in range(self.patience + 1):
            frame = self.camera.capture()
            if not isinstance(frame, RGBDFrame):
                raise ControlFault(f"{self.name} returned {type(frame).__name__}, not an RGBDFrame")
            stamp = float(frame.stamp)
            if stamp > self.last_stamp:
                self.last_stamp = stamp
                return frame
        raise ControlFault(
            f"{self.name} stopped delivering frames ({self.patience + 1} reads without a new one)"
        )


class SamePoseError(ValueError):
    """Two cameras see from the same pose (refused: raised out of ``run_bagging``)."""


def as_cameras(camera: object) -> tuple[DepthCamera, ...]:
    """``run_bagging``'s ``camera`` argument as a non-empty tuple of distinct cameras.

    Parameters
    ----------
    camera : DepthCamera or sequence of DepthCamera
        One camera, or several.

    Raises
    ------
    TypeError, ValueError
        Not a camera nor a sequence of them, an empty sequence, an element without a
        callable ``capture()``, the same camera object twice (naming which).
    """
    if callable(getattr(camera, "capture", None)):
        return (camera,)  # type: ignore[return-value]
    if not isinstance(camera, Sequence) or isinstance(camera, str | bytes):
        raise TypeError(
            "camera must have a callable capture() (a DepthCamera) or be a sequence of "
            f"DepthCameras, got {type(camera).__name__}"
        )
    if len(camera) == 0:
        raise ValueError("camera is an empty sequence: pass at least one DepthCamera")
    cams = tuple(camera)
    for i, c in enumerate(cams):
        if not callable(getattr(c, "capture", None)):
            raise TypeError(
                f"camera[{i}] must have a callable capture() (a DepthCamera), "
                f"got {type(c).__name__}"
            )
        for j in range(i):
            if cams[j] is c:
                raise ValueError(
                    f"camera[{j}] and camera[{i}] are the same object: each camera of the "
                    "sequence must be a distinct DepthCamera"
                )
    return cams


def check_distinct_poses(frames: Sequence[RGBDFrame]) -> None:
    """Refuse two first frames whose ``T_world_camera`` agree within the tolerances.

    Parameters
    ----------
    frames : sequence of RGBDFrame
        One frame per camera.

    Raises
    ------
    SamePoseError
        Two poses within :data:`SAME_POSE_TRANSLATION` and :data:`SAME_POSE_ROTATION`.
    """
    for i in range(len(frames)):
        Ti = frames[i].T_world_camera
        for j in range(i):
            Tj = frames[j].T_world_camera
            dp = float(np.linalg.norm(Ti[:3, 3] - Tj[:3, 3]))
            angle = float(Rotation.from_matrix(Tj[:3, :3].T @ Ti[:3, :3]).magnitude())
            if dp < SAME_POSE_TRANSLATION and angle < SAME_POSE_ROTATION:
                raise SamePoseError(
                    f"camera[{j}] and camera[{i}] have the same pose (their first frames' "
                    f"T_world_camera are {dp * 1e3:.3g} mm and {math.degrees(angle):.3g} deg "
                    f"apart, within {SAME_POSE_TRANSLATION * 1e3:g} mm and "
                    f"{math.degrees(SAME_POSE_ROTATION):.3g} deg): the same view twice"
                )


class CameraRig:
    """The run's cameras: each read through its own :class:`FrameReader`, clouds fused.

    Parameters
    ----------
    cameras : sequence of DepthCamera
        :func:`as_cameras`.
    patience : int
        Each reader's reads without a new stamp before its camera counts as stopped.
    depth_offset : float
        :func:`~soibag.perception.rim_cloud`'s push along the viewing ray, m.
    voxel : float
        :func:`~soibag.perception.fuse_clouds`'s voxel, m.
    """

    def __init__(self, cameras: Sequence[DepthCamera], patience: int, depth_offset: float,
                 voxel: float) -> None:  # fmt: skip
        many = len(cameras) > 1
        self.readers = [
            FrameReader(c, patience, name=f"camera[{i}]" if many else "the camera")
            for i, c in enumerate(cameras)
        ]
        self.depth_offset = depth_offset
        self.voxel = voxel
        self.poses: list[FloatArray] | None = None  # the first frames' T_world_camera
        #: Per camera, the world-frame correction ``C`` (4, 4) of its reported pose found
        #: by the camera check (:mod:`soibag.loop.calibration`), or None: its clouds are
        #: mapped by ``C`` (as if its frames reported ``C @ T_world_camera``).
        self.corrections: list[FloatArray | None] = [None] * len(self.readers)

    def correct(self, index: int, correction: FloatArray) -> None:
        """From now on map camera ``index``'s clouds by ``correction`` (4, 4), world frame."""
        self.corrections[index] = np.array(correction, dtype=np.float64)

    def clouds(self, frames: Sequence[RGBDFrame]) -> list[FloatArray]:
        """Each camera's world-frame rim cloud (N_i, 3), m, with its correction applied."""
        out = []
        for f, c in zip(frames, self.corrections, strict=True):
            pts = rim_cloud(f, depth_offset=self.depth_offset)
            if c is not None:
                pts = pts @ c[:3, :3].T + c[:3, 3]
            out.append(pts)
        return out

    def capture(self) -> list[RGBDFrame]:
        """One new frame of every camera (the first time: their poses checked)."""
        if len(self.readers) == 1:
            frames = [self.readers[0].capture()]
        else:
            frames = []
            for rd in self.readers:
                try:
                    frames.append(rd.capture())
                except ControlFault:
                    raise
                except Exception as exc:  # name the camera that failed
                    raise ControlFault(f"{rd.name}: {type(exc).__name__}: {exc}") from exc
        if self.poses is None:
            check_distinct_poses(frames)
            self.poses = [f.T_world_camera.copy() for f in frames]
        return frames

    def cloud(self, frames: Sequence[RGBDFrame]) -> FloatArray:
        """The world-frame rim cloud (N, 3), m: one camera's as it is, several fused."""
        return self.fuse(self.clouds(frames))

    def fuse(self, clouds: Sequence[FloatArray]) -> FloatArray:
        """One camera's cloud as it is, several fused (:func:`~soibag.perception.fuse_clouds`)."""
        return clouds[0] if len(clouds) == 1 else fuse_clouds(list(clouds), voxel=self.voxel)
