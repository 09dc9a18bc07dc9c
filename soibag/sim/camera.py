"""A simulated RGB-D camera that renders the bag rim, the object, obstacles and the grippers.

:class:`SimDepthCamera` stands in for the paper's Intel RealSense D455, mounted eye-to-hand
above the workspace and looking straight down at 640×480 (Sec. V-A, "Experimental
set-up").  It renders, with a numpy z-buffer and no OpenGL:

* the bag's rim (``sim.rim()``, an ordered ring of nodes) as a green tube — the paper's bag
  has a green rim "for ease of perception" — by casting each pixel's ray against the exact
  capsule (cylinder + spherical caps) of every rim segment inside that segment's
  screen-space footprint;
* the object (``sim.obj.mesh``), the scene's obstacles (``sim.scene.obstacles``, boxes,
  when the source has a scene) and simple box-shaped grippers at the two grasp poses
  (``sim.poses()``) by triangle rasterisation, with barycentric, perspective-correct depth
  vectorised over the pixels of each triangle's bounding box;
* an optional table plane, or no reading behind the scene;

then it adds D455-like depth noise (standard deviation growing with the square of the
depth), dropout and outlier pixels, so that :func:`soibag.perception.rim_cloud` runs on its
frames exactly as on the real camera's (Sec. IV-A, the raw point cloud
:math:`\\mathcal{P}_t`).

The camera follows the pinhole model of :class:`~soibag.hardware.protocols.CameraIntrinsics`:
the pixel in column ``u`` and row ``v`` samples the ray through image coordinates ``(u, v)``,
i.e. the camera-frame direction ``((u - cx)/fx, (v - cy)/fy, 1)``.  Depth is the distance
along the optical axis (camera ``z``), as a RealSense reports it.  The paper states no
equation for its camera; this module reproduces its set-up, not a formula.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Literal, Protocol, cast, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from soibag._format import summary_repr
from soibag._validate import (
    as_rng,
    check_array,
    check_direction,
    check_finite_scalar,
    check_int,
    check_points,
    check_positive,
    check_rigid_transform,
    check_ring,
    check_unit_interval,
    check_vector,
    warn_length_scale,
)
from soibag.geometry import BOX_TRIANGLES, BOX_UNIT_CORNERS, Box
from soibag.hardware.protocols import CameraIntrinsics, RGBDFrame

__all__ = [
    "LABEL_BACKGROUND",
    "LABEL_GRIPPER",
    "LABEL_OBJECT",
    "LABEL_RIM",
    "LABEL_TABLE",
    "MeshArrays",
    "RimSource",
    "SimCameraOptions",
    "SimDepthCamera",
    "SimRender",
    "SolidObject",
    "StaticRim",
    "look_at",
    "side_camera_pose",
    "top_down_camera_pose",
]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Pixel labels of :attr:`SimRender.labels`.
LABEL_BACKGROUND = 0
LABEL_TABLE = 1
LABEL_OBJECT = 2
LABEL_RIM = 3
LABEL_GRIPPER = 4

# Geometry closer than this to the camera plane is not rendered, metres.
_NEAR = 0.01
# Largest number of candidate pixels processed at once (bounds the rasteriser's memory).
_CHUNK = 1 << 20


def look_at(eye: ArrayLike, target: ArrayLike, *, up: ArrayLike = (0.0, 0.0, 1.0)) -> FloatArray:
    """``T_world_camera`` of a camera at ``eye`` looking at ``target``: the one pose helper.

    The camera frame is the usual optical one: ``z`` forward, ``x`` right and ``y`` down
    in the image.

    Parameters
    ----------
    eye, target : array_like, shape (3,)
        Camera position and the point it looks at, metres.
    up : array_like, shape (3,), optional
        World direction that appears upwards in the image (must not be parallel to the
        viewing direction).

    Returns
    -------
    ndarray, shape (4, 4)
        ``T_world_camera``, mapping camera coordinates to world coordinates.

    Raises
    ------
    ValueError
        ``eye`` and ``target`` coincide, or ``up`` is parallel to the viewing direction.
    """
    e = check_vector(eye, "eye", 3)
    t = check_vector(target, "target", 3)
    u = check_vector(up, "up", 3)
    z = t - e
    nz = float(np.linalg.norm(z))
    if nz == 0.0:
        raise ValueError("eye and target coincide")
    z /= nz
    x = np.cross(z, u)
    nx = float(np.linalg.norm(x))
    if nx < 1e-9 * max(1.0, float(np.linalg.norm(u))):
        raise ValueError("up is parallel to the viewing direction")
    x /= nx
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, :3] = np.column_stack([x, y, z])
    out[:3, 3] = e
    return out


def top_down_camera_pose(position: ArrayLike) -> FloatArray:
    """The pose of a camera at ``position`` looking straight down (world up is ``+z``).

    :func:`look_at` toward ``position − (0, 0, 1)`` with world ``+y`` up in the image: the
    camera's ``x`` axis is the world's ``+x``, its ``y`` axis (image rows, downwards) the
    world's ``-y`` and its optical axis ``z`` the world's ``-z``, so the image shows the
    scene as seen from above with world ``+x`` to the right and ``+y`` up.

    Parameters
    ----------
    position : array_like, shape (3,)
        The optical centre in world coordinates, metres.

    Returns
    -------
    ndarray, shape (4, 4)
        ``T_world_camera``, mapping camera coordinates to world coordinates.
    """
    p = check_vector(position, "position", 3)
    return look_at(p, p - np.array([0.0, 0.0, 1.0]), up=(0.0, 1.0, 0.0))


def side_camera_pose(
    target: ArrayLike,
    *,
    azimuth: float = 0.25 * math.pi,
    elevation: float = math.pi / 12.0,
    distance: float = 0.7,
) -> FloatArray:
    """The pose of a camera beside the scene, looking at ``target`` from slightly above.

    A :func:`look_at` preset: the optical centre is ``distance`` from ``target`` in the
    direction ``(cos e · cos a, cos e · sin a, sin e)`` (azimuth ``a`` about the world's
    ``+z`` from ``+x``, elevation ``e`` above the horizontal), the camera looks at
    ``target`` and world ``+z`` appears upwards in the image.  Aimed at the rim below an
    object, it sees the parts of the rim that the object hides from a top-down camera
    (:func:`top_down_camera_pose`).  To render the same simulator from both, make two
    :class:`SimDepthCamera` objects on it, each with its own ``T_world_camera`` and
    ``rng``::

        target = np.r_[obj.centroid[:2], obj.bottom_height - 0.15]  # below the object
        top = SimDepthCamera(sim, rng=1)                               # the default pose
        side = SimDepthCamera(sim, rng=2, T_world_camera=side_camera_pose(target))
        run_bagging(sim, [top, side], task)

    Parameters
    ----------
    target : array_like, shape (3,)
        The point the camera looks at (the image centre), world frame, metres.
    azimuth : float, optional
        Direction of the camera from ``target`` about the world's ``+z``, radians from
        ``+x``.  Default π/4: diagonal to :class:`~soibag.sim.rim.BagRimSim`'s grasps,
        which lie along ``x``, so that neither gripper stands between the camera and the
        rim (along or across the grasp line a gripper hides a strand of a narrow loop).
    elevation : float, optional
        Angle of the line of sight above the horizontal, radians, strictly between −π/2
        and π/2.  Default π/12 (15°): low enough to look under the object; the higher the
        camera, the more the grippers and the object hide (on the hard starts of
        :func:`soibag.scenarios.bagging_start` the side view alone sees about 96 % of the
        rim at 10°, 92 % at 15°, 88 % at 20° and 79 % at 25°).
    distance : float, optional
        From the optical centre to ``target``, metres, positive.  Default 0.7 m: a rim of
        25 cm fits the default 640 × 480, 390 px image with a wide margin and stays beyond
        the D455's 0.3 m minimum depth.

    Returns
    -------
    ndarray, shape (4, 4)
        ``T_world_camera``, mapping camera coordinates to world coordinates.

    Raises
    ------
    TypeError
        A scalar argument that is not a real number.
    ValueError
        A malformed or non-finite argument, a distance that is not positive, or an
        elevation not strictly between −π/2 and π/2 (straight up or down: use
        :func:`top_down_camera_pose`).
    """
    t = check_vector(target, "target", 3)
    az = check_finite_scalar(azimuth, "azimuth")
    el = check_finite_scalar(elevation, "elevation")
    d = check_positive(distance, "distance")
    warn_length_scale(d, "distance", low=0.05)
    if not abs(el) < 0.5 * math.pi - 1e-6:
        raise ValueError(
            f"elevation must lie strictly between -pi/2 and pi/2 radians, got {el} (a camera "
            "straight above or below: use top_down_camera_pose)"
        )
    ce = math.cos(el)
    eye = t + d * np.array([ce * math.cos(az), ce * math.sin(az), math.sin(el)])
    return look_at(eye, t, up=(0.0, 0.0, 1.0))


@runtime_checkable
class RimSource(Protocol):
    """What :class:`SimDepthCamera` renders: a rim and the two grasp poses.

    ``rim()`` gives the rim's nodes in ring order ``(n, 3)`` (world frame, metres) and
    ``poses()`` the arm poses ``(12,)`` ``[p_L, φ_L, p_R, φ_R]`` (metres, rotation vectors)
    where the grippers are drawn.  A source may also have an ``obj`` attribute: a
    :class:`~soibag.objects.BaggableObject`, anything with a ``mesh`` holding ``vertices``
    (V, 3) and outward-wound ``faces`` (F, 3), or ``None``; and a ``scene`` attribute
    whose ``obstacles`` (boxes with ``corners`` (8, 3)) are drawn as solid geometry.
    :class:`~soibag.sim.rim.BagRimSim` is one; :class:`StaticRim` wraps a fixed ring (a
    :class:`~soibag.synthetic.RimCurve`'s nodes, say).
    """

    def rim(self) -> ArrayLike:
        """The rim's nodes in ring order, shape (n, 3), metres."""
        ...

    def poses(self) -> ArrayLike:
        """The arm poses, shape (12,)."""
        ...


@dataclass(frozen=True, eq=False)
class MeshArrays:
    """A triangle mesh as plain arrays (what the camera reads from ``obj.mesh``).

    Attributes
    ----------
    vertices : ndarray, shape (V, 3)
        Metres.
    faces : ndarray, shape (F, 3)
        Outward-wound vertex indices.
    """

    vertices: FloatArray
    faces: NDArray[np.intp]


@dataclass(frozen=True, eq=False)
class SolidObject:
    """An object for the camera: anything with a :class:`MeshArrays` ``mesh``.

    Attributes
    ----------
    mesh : MeshArrays
        The object's surface.
    """

    mesh: MeshArrays


class StaticRim:
    """A fixed rim as a :class:`RimSource`, with an optional object and box occluders.

    Parameters
    ----------
    x : array_like, shape (n, 3)
        The rim's nodes in ring order, metres (e.g. ``RimCurve.nodes(256)``).
    poses : array_like, shape (12,), optional
        Arm poses for the grippers (default zeros; render with ``render_grippers=False``
        when there are none).
    obj : object, optional
        An object with a ``mesh`` (``vertices``, ``faces``), e.g. a
        :class:`~soibag.objects.BaggableObject`.
    occluders : sequence of Box, optional
        Boxes drawn as solid geometry (an arm passing over the rim, say), merged with
        ``obj``'s mesh into :attr:`obj`.

    Attributes
    ----------
    obj : SolidObject or object or None
        What the camera draws besides the rim.

    Raises
    ------
    ValueError
        A malformed rim or poses.
    TypeError
        An occluder that is not a :class:`~soibag.geometry.Box`, or an ``obj`` without a
        mesh.
    """

    def __init__(
        self,
        x: ArrayLike,
        *,
        poses: ArrayLike | None = None,
        obj: Any = None,
        occluders: Sequence[Box] = (),
    ) -> None:
        self._x = check_ring(x, "x")
        self._poses = np.zeros(12) if poses is None else check_vector(poses, "poses", 12)
        boxes = (occluders,) if isinstance(occluders, Box) else tuple(occluders)
        for k, box in enumerate(boxes):
            if not isinstance(box, Box):
                raise TypeError(f"occluders[{k}] must be a Box, got {type(box).__name__}")
        if not boxes:
            self.obj = obj
            return
        verts: list[FloatArray] = []
        faces: list[NDArray[np.intp]] = []
        if obj is not None:
            mesh = getattr(obj, "mesh", None)
            if mesh is None:
                raise TypeError("obj must have a mesh with vertices and faces")
            verts.append(np.asarray(mesh.vertices, dtype=np.float64))
            faces.append(np.asarray(mesh.faces, dtype=np.intp))
        for box in boxes:
            faces.append(BOX_TRIANGLES + sum(v.shape[0] for v in verts))
            verts.append(box.corners)
        self.obj = SolidObject(MeshArrays(np.concatenate(verts), np.concatenate(faces)))

    def rim(self) -> FloatArray:
        """The rim's nodes, shape (n, 3), metres (a copy)."""
        return self._x.copy()

    def poses(self) -> FloatArray:
        """The arm poses, shape (12,) (a copy)."""
        return self._poses.copy()


def _scene_boxes(sim: Any) -> FloatArray:
    """The corners of the source's scene obstacles (``sim.scene.obstacles``, boxes with
    ``corners`` (8, 3)), shape (B, 8, 3), m; (0, 8, 3) without a scene."""
    scene = getattr(sim, "scene", None)
    obstacles = getattr(scene, "obstacles", ()) if scene is not None else ()
    if not obstacles:
        return np.zeros((0, 8, 3))
    return np.stack([np.asarray(box.corners, dtype=np.float64) for box in obstacles])


def _check_color(value: object, name: str) -> tuple[int, int, int]:
    arr = check_array(value, name, shape=(3,))  # type: ignore[arg-type]
    if np.any(arr < 0.0) or np.any(arr > 255.0):
        raise ValueError(f"{name} must hold RGB values in [0, 255], got {arr.tolist()}")
    r, g, b = (round(float(c)) for c in arr)
    return (r, g, b)


def _check_rigid(value: object, name: str) -> FloatArray:
    T = check_rigid_transform(value, name)  # type: ignore[arg-type]
    T.setflags(write=False)
    return T


@dataclass(frozen=True, eq=False, repr=False)
class SimCameraOptions:
    """Validated settings of a :class:`SimDepthCamera`; every field has a default.

    Parameters
    ----------
    T_world_camera : array_like, shape (4, 4), optional
        Camera pose (camera → world).  Default: :func:`top_down_camera_pose` 1.0 m above
        the object's bottom (above its centre), or, without an object, directly above the
        rim's centroid at construction at the world height ``z = 1.40`` m — the paper's
        eye-to-hand, top-down D455.
    intrinsics : CameraIntrinsics, optional
        Overrides ``width``, ``height``, ``fx``, ``fy``, ``cx``, ``cy``.
    width, height : int
        Image size, pixels (640 × 480).
    fx, fy : float
        Focal lengths, pixels (390, like a D455's depth stream at 640×480).
    cx, cy : float, optional
        Principal point, pixels; default the image centre ``((W-1)/2, (H-1)/2)``.
    tube_radius : float
        Radius of the rendered rim tube, metres (4 mm).
    rim_color, object_color, gripper_color, table_color, background_color : (3,) RGB
        Base colours in [0, 255]; the rim green (30, 200, 60), the object orange, the
        grippers grey, the table brown-grey and the background dark.
    render_grippers : bool
        Draw the two grippers (boxes) at the grasp poses, occluding what lies below.
    gripper_size : (3,) float
        Gripper box extents in the tool frame, metres.
    gripper_offset : (3,) float
        Box centre in the tool frame, metres.  The tool frame's origin is the arm's tool
        point (``p_L`` / ``p_R``; :class:`~soibag.sim.rim.BagRimSim` hangs the clamped rim
        nodes 3 cm below it); the default box reaches from 3 cm below the tool point to
        7 cm above it along the tool's ``+z`` (up when its rotation vector is zero).
    background : {"none", "table"}
        ``"none"``: pixels that see no geometry read 0 (no depth) and show
        ``background_color``; ``"table"``: a horizontal table plane at ``table_height``.
    table_height : float
        Height of the table plane, metres.
    depth_noise : float
        Depth noise standard deviation at 1 m, metres; at depth ``z`` it is
        ``depth_noise · z²`` (stereo error grows with the square of the depth).  1.5 mm.
    dropout : float
        Fraction in [0, 1] of the valid pixels that read 0 (holes), drawn independently.
    outliers : float
        Fraction in [0, 1] of all pixels given a uniform random depth in
        ``[min_depth, max_depth]`` (flying pixels).
    min_depth, max_depth : float
        Readable depth range, metres; anything outside reads 0.
    light_direction : (3,) float
        Direction towards the (directional) light in the world frame.
    ambient : float
        Ambient share of the Lambert shading in [0, 1]; the diffuse share is the rest.
    fps : float
        Frame rate of the simulated clock, Hz; frame ``k`` is stamped
        ``start_time + k / fps``.
    start_time : float
        Stamp of the first frame, seconds.
    clock : callable, optional
        If given, each frame is stamped ``float(clock())`` instead.
    """

    T_world_camera: FloatArray | None = None
    intrinsics: CameraIntrinsics | None = None
    width: int = 640
    height: int = 480
    fx: float = 390.0
    fy: float = 390.0
    cx: float | None = None
    cy: float | None = None
    tube_radius: float = 0.004
    rim_color: tuple[int, int, int] = (30, 200, 60)
    object_color: tuple[int, int, int] = (215, 130, 50)
    gripper_color: tuple[int, int, int] = (125, 125, 130)
    table_color: tuple[int, int, int] = (150, 135, 120)
    background_color: tuple[int, int, int] = (25, 25, 28)
    render_grippers: bool = True
    gripper_size: tuple[float, float, float] = (0.04, 0.05, 0.10)
    gripper_offset: tuple[float, float, float] = (0.0, 0.0, 0.02)
    background: Literal["none", "table"] = "none"
    table_height: float = 0.0
    depth_noise: float = 0.0015
    dropout: float = 0.005
    outliers: float = 0.0005
    min_depth: float = 0.3
    max_depth: float = 6.0
    light_direction: tuple[float, float, float] = (0.3, -0.2, 1.0)
    ambient: float = 0.35
    fps: float = 30.0
    start_time: float = 0.0
    clock: Callable[[], float] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        s = object.__setattr__
        if self.T_world_camera is not None:
            s(self, "T_world_camera", _check_rigid(self.T_world_camera, "T_world_camera"))
        if self.intrinsics is not None:
            if not isinstance(self.intrinsics, CameraIntrinsics):
                raise TypeError(
                    f"intrinsics must be a CameraIntrinsics, got {type(self.intrinsics).__name__}"
                )
        else:
            width = check_int(self.width, "width", minimum=1)
            height = check_int(self.height, "height", minimum=1)
            fx = check_positive(self.fx, "fx")
            fy = check_positive(self.fy, "fy")
            cx = (width - 1) / 2.0 if self.cx is None else check_finite_scalar(self.cx, "cx")
            cy = (height - 1) / 2.0 if self.cy is None else check_finite_scalar(self.cy, "cy")
            s(self, "intrinsics", CameraIntrinsics(width, height, fx, fy, cx, cy))
        intr = cast(CameraIntrinsics, self.intrinsics)
        s(self, "width", intr.width)
        s(self, "height", intr.height)
        s(self, "fx", intr.fx)
        s(self, "fy", intr.fy)
        s(self, "cx", intr.cx)
        s(self, "cy", intr.cy)
        s(self, "tube_radius", check_positive(self.tube_radius, "tube_radius"))
        for name in ("rim_color", "object_color", "gripper_color", "table_color",
                     "background_color"):  # fmt: skip
            s(self, name, _check_color(getattr(self, name), name))
        if not isinstance(self.render_grippers, bool):
            raise TypeError("render_grippers must be a bool")
        size = check_vector(self.gripper_size, "gripper_size", 3)
        if np.any(size <= 0.0):
            raise ValueError(f"gripper_size must be positive, got {size.tolist()}")
        s(self, "gripper_size", tuple(float(x) for x in size))
        off = check_vector(self.gripper_offset, "gripper_offset", 3)
        s(self, "gripper_offset", tuple(float(x) for x in off))
        if self.background not in ("none", "table"):
            raise ValueError(f"background must be 'none' or 'table', got {self.background!r}")
        s(self, "table_height", check_finite_scalar(self.table_height, "table_height"))
        s(self, "depth_noise", check_positive(self.depth_noise, "depth_noise", allow_zero=True))
        s(self, "dropout", check_unit_interval(self.dropout, "dropout"))
        s(self, "outliers", check_unit_interval(self.outliers, "outliers"))
        s(self, "min_depth", check_positive(self.min_depth, "min_depth", allow_zero=True))
        s(self, "max_depth", check_positive(self.max_depth, "max_depth"))
        if self.max_depth <= self.min_depth:
            raise ValueError(
                f"max_depth ({self.max_depth}) must exceed min_depth ({self.min_depth})"
            )
        light = check_vector(self.light_direction, "light_direction", 3)
        check_direction(light, "light_direction")  # stored as given: the shader normalises
        s(self, "light_direction", tuple(float(x) for x in light))
        s(self, "ambient", check_unit_interval(self.ambient, "ambient"))
        s(self, "fps", check_positive(self.fps, "fps"))
        s(self, "start_time", check_finite_scalar(self.start_time, "start_time"))
        if self.clock is not None and not callable(self.clock):
            raise TypeError("clock must be callable or None")
        # lengths in millimetres would render nothing (or a 4 m tube) without a word
        warn_length_scale(self.tube_radius, "tube_radius", low=1e-4, high=0.1)
        warn_length_scale(self.gripper_size, "gripper_size", low=1e-3, high=1.0)
        if self.T_world_camera is not None:
            warn_length_scale(self.T_world_camera[:3, 3], "T_world_camera's translation", low=0.0)

    __repr__ = summary_repr


@dataclass(frozen=True, eq=False, repr=False)
class SimRender:
    """One rendered frame with its ground truth and diagnostics.

    Parameters
    ----------
    frame : RGBDFrame
        What the camera returns (noise, dropout and outliers included).
    labels : ndarray of uint8, shape (H, W)
        What each pixel sees: :data:`LABEL_BACKGROUND` (0), :data:`LABEL_TABLE` (1),
        :data:`LABEL_OBJECT` (2), :data:`LABEL_RIM` (3) or :data:`LABEL_GRIPPER` (4).
    clean_depth : ndarray of float32, shape (H, W)
        The exact rendered depth before noise, metres (0 = nothing within range).
    n_candidates : int
        Number of fragments (pixel hits of the rim and the grippers) z-buffered this frame
        (the cached table and object are not counted).
    time_s : float
        Wall-clock time of the render, seconds.
    success : bool
        Always ``True`` (a render has no failure mode once its inputs are valid).
    """

    frame: RGBDFrame
    labels: NDArray[np.uint8]
    clean_depth: NDArray[np.float32]
    n_candidates: int
    time_s: float
    success: bool = True

    __repr__ = summary_repr


@dataclass
class _Layer:
    """Candidate fragments of one kind of geometry (flat pixel index, depth, colour)."""

    index: IntArray
    depth: NDArray[np.float32]
    color: NDArray[np.uint8]
    label: int


@dataclass
class _StaticCache:
    """The rendered table and object (flat buffers) and what they were rendered from."""

    key: tuple[int, int]
    vertices: FloatArray
    faces: IntArray
    zbuf: NDArray[np.float32]  # z-buffer, inf where nothing
    color: NDArray[np.uint8]
    labels: NDArray[np.uint8]
    clean: NDArray[np.float32]  # depth in range, 0 elsewhere
    valid: IntArray  # flat indices where clean > 0
    zwork: NDArray[np.float32]  # scratch z-buffer, equal to zbuf between frames


def _enumerate_boxes(
    u0: IntArray, v0: IntArray, w: IntArray, h: IntArray
) -> Iterator[tuple[IntArray, IntArray, IntArray]]:
    """Yield (primitive index, u, v) for every pixel of every primitive's box, in chunks."""
    n = w * h
    cum = np.cumsum(n)
    total = int(cum[-1]) if n.size else 0
    if total == 0:
        return
    # Group consecutive primitives so that no chunk exceeds _CHUNK pixels (but a chunk
    # always holds at least one primitive).
    bounds = [0]
    start_count = 0
    while bounds[-1] < n.size:
        nxt = int(np.searchsorted(cum, start_count + _CHUNK, side="right"))
        nxt = max(nxt, bounds[-1] + 1)
        bounds.append(min(nxt, n.size))
        start_count = int(cum[bounds[-1] - 1])
    for a, b in itertools.pairwise(bounds):
        nn = n[a:b]
        m = int(nn.sum())
        if m == 0:
            continue
        prim = np.repeat(np.arange(a, b), nn)
        first = np.cumsum(nn) - nn
        local = np.arange(m) - np.repeat(first, nn)
        wp = w[prim]
        yield prim, u0[prim] + local % wp, v0[prim] + local // wp


class SimDepthCamera:
    """A D455-like RGB-D camera rendering a simulated bag rim, object and grippers.

    Parameters
    ----------
    sim : RimSource
        Any :class:`RimSource`: ``rim() -> (n, 3)`` (the rim's nodes in ring order, world
        frame, metres), ``poses() -> (12,)`` (``[p_L, φ_L, p_R, φ_R]``, positions in metres
        and rotation vectors in radians), and optionally ``obj`` (a
        :class:`~soibag.objects.BaggableObject` or anything with a ``mesh`` holding
        ``vertices`` (V, 3) and outward-wound ``faces`` (F, 3), or ``None``).  Typically a
        :class:`~soibag.sim.rim.BagRimSim`, or a :class:`StaticRim` for a fixed ring.
        Read at every :meth:`capture`.
    rng : numpy.random.Generator or int or None, optional
        Source of the depth noise, dropout and outliers; a seed makes the frame sequence
        reproducible bit for bit.
    **options
        Any field of :class:`SimCameraOptions` (``T_world_camera``, ``intrinsics``,
        ``tube_radius``, ``depth_noise``, ``dropout``, ``outliers``, ``background``,
        ``render_grippers``, ``fps``, ``clock`` ...).

    Raises
    ------
    TypeError
        If ``sim`` lacks ``rim``/``poses`` or an option is unknown or of the wrong type.
    ValueError
        If an option's value is invalid (negative noise, a 4×4 that is not a rigid
        transform, a non-positive focal length ...).

    Notes
    -----
    It is a :class:`~soibag.hardware.protocols.DepthCamera`.  The table and the object are
    static for a fixed camera, so they are rendered once and cached (re-rendered when
    ``sim.obj`` or its mesh's vertices change); the rim, the grippers and the noise are
    drawn afresh every frame.  Geometry is not clipped: a triangle or rim segment reaching
    closer than 1 cm to the camera plane is left out.  Dropout removes about the configured
    fraction of the valid pixels, outliers replace about the configured fraction of all
    pixels (binomially many, at random).
    """

    def __init__(
        self, sim: RimSource, *, rng: np.random.Generator | int | None = None, **options: Any
    ) -> None:
        for attr in ("rim", "poses"):
            if not callable(getattr(sim, attr, None)):
                raise TypeError(f"sim must have a callable {attr}() method")
        known = {f.name for f in fields(SimCameraOptions)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise TypeError(
                f"unknown SimDepthCamera option(s) {', '.join(unknown)}; known: "
                f"{', '.join(sorted(known))}"
            )
        self._rng = as_rng(rng)
        self._sim = sim
        opts = SimCameraOptions(**options)
        if opts.T_world_camera is None:
            opts = SimCameraOptions(
                **{**_options_dict(opts), "T_world_camera": self._default_pose(sim)}
            )
        self._options = opts
        self._intrinsics: CameraIntrinsics = cast(CameraIntrinsics, opts.intrinsics)
        self._T: FloatArray = np.array(opts.T_world_camera, dtype=np.float64)
        self._R_cw = self._T[:3, :3].T.copy()  # world -> camera rotation
        self._t_cw = -self._R_cw @ self._T[:3, 3]
        light = np.asarray(opts.light_direction, dtype=np.float64)
        self._light_world = light / np.linalg.norm(light)
        self._light_cam = self._R_cw @ self._light_world
        W, H = self._intrinsics.width, self._intrinsics.height
        self._ray_x = (np.arange(W, dtype=np.float64) - self._intrinsics.cx) / self._intrinsics.fx
        self._ray_y = (np.arange(H, dtype=np.float64) - self._intrinsics.cy) / self._intrinsics.fy
        self._static: _StaticCache | None = None
        self._frame_count = 0

    # -- public API ---------------------------------------------------------------------------

    @property
    def options(self) -> SimCameraOptions:
        """The validated options (frozen)."""
        return self._options

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The pinhole intrinsics of every frame."""
        return self._intrinsics

    @property
    def T_world_camera(self) -> FloatArray:
        """The camera pose, (4, 4), camera → world (a copy)."""
        return self._T.copy()

    def project(self, points: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Project world points with the pinhole model.

        Parameters
        ----------
        points : array_like, shape (N, 3)
            World coordinates, metres.

        Returns
        -------
        uv : ndarray, shape (N, 2)
            Image coordinates ``(u, v)`` = ``(fx·X/Z + cx, fy·Y/Z + cy)``, pixels (the pixel
            ``round(u)``, ``round(v)`` sees the point).
        z : ndarray, shape (N,)
            Depth ``Z`` along the optical axis, metres (``<= 0``: behind the camera, and
            ``uv`` is then meaningless).
        """
        p = check_points(points, "points") @ self._R_cw.T + self._t_cw
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            zs = np.where(np.abs(z) > 0.0, z, np.nan)
            uv = np.column_stack(
                [
                    self._intrinsics.fx * p[:, 0] / zs + self._intrinsics.cx,
                    self._intrinsics.fy * p[:, 1] / zs + self._intrinsics.cy,
                ]
            )
        uv[~np.isfinite(uv)] = 0.0
        return uv, z.copy()

    def clear_cache(self) -> None:
        """Forget the cached rendering of the table and the object (the next frame redraws it).

        The cache is refreshed by itself when ``sim.obj`` or its mesh's vertices change;
        this is for a mesh whose drawing depends on anything else, and for benchmarks.
        """
        self._static = None

    def capture(self) -> RGBDFrame:
        """Render the current scene and return it as a sensor frame.

        Returns
        -------
        RGBDFrame
            ``color`` (H, W, 3) uint8 RGB, ``depth`` (H, W) float32 metres (0 = no
            reading), this camera's intrinsics and ``T_world_camera``, and the simulated
            clock's stamp.

        Raises
        ------
        ValueError
            If the simulator's rim or poses are malformed (wrong shape, NaN).
        """
        frame, _, _, _ = self._render(ground_truth=False)
        return frame

    def render(self) -> SimRender:
        """Render the current scene, returning the frame with its ground truth.

        Returns
        -------
        SimRender
            The frame (as :meth:`capture`, and drawing the same random numbers), the
            per-pixel labels, the noise-free depth and diagnostics.

        Raises
        ------
        ValueError
            If the simulator's rim or poses are malformed (wrong shape, NaN).
        """
        t0 = time.perf_counter()
        frame, labels, clean, n_cand = self._render(ground_truth=True)
        W, H = self._intrinsics.width, self._intrinsics.height
        if labels is None or clean is None:  # pragma: no cover - ground_truth=True sets both
            raise RuntimeError("internal error: ground truth missing")
        return SimRender(
            frame=frame,
            labels=labels.reshape(H, W),
            clean_depth=clean.reshape(H, W),
            n_candidates=n_cand,
            time_s=time.perf_counter() - t0,
        )

    def _render(
        self, *, ground_truth: bool
    ) -> tuple[RGBDFrame, NDArray[np.uint8] | None, NDArray[np.float32] | None, int]:
        sim = self._sim
        opts = self._options
        rim = check_ring(sim.rim(), "sim.rim()")
        W, H = self._intrinsics.width, self._intrinsics.height
        static = self._static_layer(getattr(sim, "obj", None), _scene_boxes(sim))
        layers = [self._tube_layer(rim)]
        if opts.render_grippers:
            poses = check_vector(sim.poses(), "sim.poses()", 12)
            layers.append(self._gripper_layer(poses))
        color = static.color.copy()
        labels = static.labels.copy() if ground_truth else None
        # The z-buffer is a work copy of the static one, restored where it changed.
        zbuf = static.zwork
        try:
            n_cand, won = _composite(layers, zbuf, color, labels)
        except BaseException:  # (a MemoryError, say) never leave the cached buffer dirty
            zbuf[:] = static.zbuf
            raise
        depth = static.clean.copy()
        zc = zbuf[won]
        zbuf[won] = static.zbuf[won]
        zc[(zc < opts.min_depth) | (zc > opts.max_depth)] = 0.0
        depth[won] = zc
        clean = depth.copy() if ground_truth else None
        # Pixels with a reading: the static ones and the won ones (a pixel listed twice,
        # or whose reading the dynamic geometry removed, gets harmless extra noise on 0).
        self._add_noise(depth, np.concatenate([static.valid, won[zc > 0.0]]))
        if opts.clock is not None:
            stamp = float(opts.clock())
        else:
            stamp = opts.start_time + self._frame_count / opts.fps
        self._frame_count += 1
        frame = RGBDFrame(
            color=color.reshape(H, W, 3),
            depth=depth.reshape(H, W),
            intrinsics=self._intrinsics,
            T_world_camera=self._T.copy(),
            stamp=stamp,
        )
        return frame, labels, clean, n_cand

    # -- internals ----------------------------------------------------------------------------

    @staticmethod
    def _default_pose(sim: Any) -> FloatArray:
        obj = getattr(sim, "obj", None)
        if obj is not None:
            mesh = getattr(obj, "mesh", None)
            if mesh is None or not hasattr(mesh, "vertices"):
                raise TypeError("sim.obj must have a mesh with vertices and faces")
            verts = check_points(mesh.vertices, "sim.obj.mesh.vertices")
            lo, hi = verts.min(axis=0), verts.max(axis=0)
            centre = 0.5 * (lo + hi)
            return top_down_camera_pose([centre[0], centre[1], lo[2] + 1.0])
        rim = check_ring(sim.rim(), "sim.rim()")
        c = rim.mean(axis=0)
        return top_down_camera_pose([c[0], c[1], 1.40])

    def _to_cam(self, p: FloatArray) -> FloatArray:
        out: FloatArray = p @ self._R_cw.T + self._t_cw
        return out

    def _shade(self, cos_light: FloatArray, base: tuple[int, int, int]) -> NDArray[np.uint8]:
        """Lambert colours (N, 3) uint8 from the cosines (N,) between normal and light."""
        amb = self._options.ambient
        s = amb + (1.0 - amb) * np.clip(cos_light, 0.0, 1.0)
        rgb = s[:, None] * np.asarray(base, dtype=np.float64)
        return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)

    def _static_layer(self, obj: Any, boxes: FloatArray) -> _StaticCache:
        """Background (+ table), the object and the obstacles' boxes (``boxes``: their
        corners, (B, 8, 3)), cached while they are unchanged."""
        if obj is not None:
            mesh = getattr(obj, "mesh", None)
            if mesh is None or not hasattr(mesh, "vertices") or not hasattr(mesh, "faces"):
                raise TypeError("sim.obj must have a mesh with vertices and faces")
            verts = np.asarray(mesh.vertices, dtype=np.float64)
            faces = np.asarray(mesh.faces, dtype=np.int64)
            key = (id(obj), id(mesh))
        else:
            verts = np.zeros((0, 3))
            faces = np.zeros((0, 3), dtype=np.int64)
            key = (0, 0)
        if obj is not None:
            if verts.ndim != 2 or verts.shape[1] != 3 or not np.all(np.isfinite(verts)):
                raise ValueError("sim.obj.mesh.vertices must be a finite (V, 3) array")
            if (
                faces.ndim != 2
                or faces.shape[1] != 3
                or (faces.size and (faces.min() < 0 or faces.max() >= len(verts)))
            ):
                raise ValueError("sim.obj.mesh.faces must be a (F, 3) array of vertex indices")
        if boxes.shape[0]:  # the obstacles: solid boxes the camera cannot see through
            box_faces = BOX_TRIANGLES[None] + 8 * np.arange(boxes.shape[0])[:, None, None]
            faces = np.concatenate([faces, box_faces.reshape(-1, 3) + verts.shape[0]])
            verts = np.concatenate([verts, boxes.reshape(-1, 3)])
        c = self._static
        if (
            c is not None
            and c.key == key
            and c.vertices.shape == verts.shape
            and c.faces.shape == faces.shape
            and np.array_equal(c.vertices, verts)
            and np.array_equal(c.faces, faces)
        ):
            return c
        opts = self._options
        W, H = self._intrinsics.width, self._intrinsics.height
        zbuf = np.full(W * H, np.inf, dtype=np.float32)
        color = np.empty((W * H, 3), dtype=np.uint8)
        for k in range(3):  # (faster than broadcasting a triple over the rows)
            color[:, k] = opts.background_color[k]
        labels = np.full(W * H, LABEL_BACKGROUND, dtype=np.uint8)
        if opts.background == "table":
            # Camera ray d = (x, y, 1) has world direction R d and meets z = h at depth t.
            R = self._T[:3, :3]
            oz = self._T[2, 3]
            dz = R[2, 0] * self._ray_x[None, :] + R[2, 1] * self._ray_y[:, None] + R[2, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (opts.table_height - oz) / dz
            hit = (np.isfinite(t) & (t > _NEAR)).ravel()
            zbuf[hit] = t.ravel()[hit].astype(np.float32)
            up = 1.0 if oz > opts.table_height else -1.0
            cos = np.array([up * self._light_world[2]])
            color[hit] = self._shade(cos, opts.table_color)[0]
            labels[hit] = LABEL_TABLE
        if len(faces):
            layer = self._triangle_layer(verts[faces], opts.object_color, LABEL_OBJECT, cull=False)
            _composite([layer], zbuf, color, labels)
        clean = np.where(np.isfinite(zbuf), zbuf, np.float32(0.0)).astype(np.float32)
        clean[(clean < opts.min_depth) | (clean > opts.max_depth)] = 0.0
        self._static = _StaticCache(
            key,
            verts.copy(),
            faces.copy(),
            zbuf,
            color,
            labels,
            clean,
            np.flatnonzero(clean > 0.0),
            zbuf.copy(),
        )
        return self._static

    def _gripper_layer(self, poses: FloatArray) -> _Layer:
        opts = self._options
        local = BOX_UNIT_CORNERS * np.asarray(opts.gripper_size) + np.asarray(opts.gripper_offset)
        R = Rotation.from_rotvec(np.stack([poses[3:6], poses[9:12]])).as_matrix()
        tris = [(local @ R[k].T + poses[6 * k : 6 * k + 3])[BOX_TRIANGLES] for k in (0, 1)]
        return self._triangle_layer(
            np.concatenate(tris), opts.gripper_color, LABEL_GRIPPER, cull=True
        )

    def _triangle_layer(
        self, tri_world: FloatArray, base: tuple[int, int, int], label: int, *, cull: bool
    ) -> _Layer:
        """Rasterise triangles (T, 3, 3) (world) into candidate fragments.

        With ``cull`` the triangles must be wound outwards (counter-clockwise seen from
        outside) and those facing away from the camera are skipped; without it every
        triangle is drawn and shaded on the side the camera sees.
        """
        intr = self._intrinsics
        W, H = intr.width, intr.height
        empty = _empty_layer(label)
        # Face normals and their lighting in the world frame (flat shading).
        n_w = np.cross(tri_world[:, 1] - tri_world[:, 0], tri_world[:, 2] - tri_world[:, 0])
        n_len = np.linalg.norm(n_w, axis=1)
        tri = self._to_cam(tri_world.reshape(-1, 3)).reshape(-1, 3, 3)
        # Keep non-degenerate triangles in front of the near plane (that face the camera).
        towards = np.einsum("ij,ij->i", n_w, tri_world[:, 0] - self._T[:3, 3])
        keep_mask = (tri[:, :, 2].min(axis=1) > _NEAR) & (n_len > 0.0)
        if cull:
            keep_mask &= towards < 0.0
        keep = np.flatnonzero(keep_mask)
        if keep.size == 0:
            return empty
        tri, n_len = tri[keep], n_len[keep]
        n_w = n_w[keep] * np.where(towards[keep] > 0.0, -1.0, 1.0)[:, None]
        z = tri[:, :, 2]
        pu = intr.fx * tri[:, :, 0] / z + intr.cx
        pv = intr.fy * tri[:, :, 1] / z + intr.cy
        area = (pu[:, 1] - pu[:, 0]) * (pv[:, 2] - pv[:, 0]) - (pu[:, 2] - pu[:, 0]) * (
            pv[:, 1] - pv[:, 0]
        )
        u0 = np.clip(np.ceil(pu.min(axis=1)), 0, W).astype(np.int64)
        u1 = np.clip(np.floor(pu.max(axis=1)), -1, W - 1).astype(np.int64)
        v0 = np.clip(np.ceil(pv.min(axis=1)), 0, H).astype(np.int64)
        v1 = np.clip(np.floor(pv.max(axis=1)), -1, H - 1).astype(np.int64)
        ok = np.flatnonzero((np.abs(area) > 1e-12) & (u1 >= u0) & (v1 >= v0))
        if ok.size == 0:
            return empty
        pu, pv, area, z = pu[ok], pv[ok], area[ok], z[ok]
        u0, v0 = u0[ok], v0[ok]
        w, h = u1[ok] - u0 + 1, v1[ok] - v0 + 1
        face_rgb = self._shade((n_w[ok] @ self._light_world) / n_len[ok], base)
        # Barycentric coordinates are affine in screen space: l_i = a_i·u + b_i·v + c_i
        # (edge functions over twice the area), and so is 1/z = Σ l_i / z_i.
        inv = 1.0 / area
        a0 = -(pv[:, 2] - pv[:, 1]) * inv
        b0 = (pu[:, 2] - pu[:, 1]) * inv
        c0 = -(a0 * pu[:, 1] + b0 * pv[:, 1])
        a1 = -(pv[:, 0] - pv[:, 2]) * inv
        b1 = (pu[:, 0] - pu[:, 2]) * inv
        c1 = -(a1 * pu[:, 2] + b1 * pv[:, 2])
        iz = 1.0 / z
        d01, d02 = iz[:, 0] - iz[:, 2], iz[:, 1] - iz[:, 2]
        az, bz, cz = a0 * d01 + a1 * d02, b0 * d01 + b1 * d02, c0 * d01 + c1 * d02 + iz[:, 2]
        coef = np.stack([a0, b0, c0, a1, b1, c1, az, bz, cz], axis=1)
        out_i, out_z, out_c = [], [], []
        tol = -1e-9
        for prim, u, v in _enumerate_boxes(u0, v0, w, h):
            k = coef[prim]
            uf, vf = u.astype(np.float64), v.astype(np.float64)
            l0 = k[:, 0] * uf + k[:, 1] * vf + k[:, 2]
            l1 = k[:, 3] * uf + k[:, 4] * vf + k[:, 5]
            inside = (l0 >= tol) & (l1 >= tol) & (l0 + l1 <= 1.0 - tol)
            if not np.any(inside):
                continue
            kin = k[inside]
            # Perspective-correct depth from the interpolated 1/z.
            zz = 1.0 / (kin[:, 6] * uf[inside] + kin[:, 7] * vf[inside] + kin[:, 8])
            out_i.append(v[inside] * W + u[inside])
            out_z.append(zz.astype(np.float32))
            out_c.append(face_rgb[prim[inside]])
        if not out_i:
            return empty
        return _Layer(np.concatenate(out_i), np.concatenate(out_z), np.concatenate(out_c), label)

    def _tube_layer(self, rim: FloatArray) -> _Layer:
        """Ray-cast the capsules of the closed rim polyline inside their screen footprints."""
        opts = self._options
        intr = self._intrinsics
        W, H = intr.width, intr.height
        r = opts.tube_radius
        empty = _empty_layer(LABEL_RIM)
        P = self._to_cam(rim)
        A = P
        B = np.roll(P, -1, axis=0)
        zmin = np.minimum(A[:, 2], B[:, 2]) - r
        keep = np.flatnonzero(zmin > _NEAR)
        if keep.size == 0:
            return empty
        A, B, zmin = A[keep], B[keep], zmin[keep]
        # Conservative footprint: the projected segment grown by the projected radius,
        # stretched by 1/cos(off-axis angle) as off-axis spheres are, plus a pixel.
        sec = np.maximum(np.linalg.norm(A, axis=1) / A[:, 2], np.linalg.norm(B, axis=1) / B[:, 2])
        margin = 1.1 * max(intr.fx, intr.fy) * r * sec / zmin + 1.0
        ua = intr.fx * A[:, 0] / A[:, 2] + intr.cx
        va = intr.fy * A[:, 1] / A[:, 2] + intr.cy
        ub = intr.fx * B[:, 0] / B[:, 2] + intr.cx
        vb = intr.fy * B[:, 1] / B[:, 2] + intr.cy
        u0 = np.clip(np.ceil(np.minimum(ua, ub) - margin), 0, W).astype(np.int64)
        u1 = np.clip(np.floor(np.maximum(ua, ub) + margin), -1, W - 1).astype(np.int64)
        v0 = np.clip(np.ceil(np.minimum(va, vb) - margin), 0, H).astype(np.int64)
        v1 = np.clip(np.floor(np.maximum(va, vb) + margin), -1, H - 1).astype(np.int64)
        ok = np.flatnonzero((u1 >= u0) & (v1 >= v0))
        if ok.size == 0:
            return empty
        A, B = A[ok], B[ok]
        u0, v0 = u0[ok], v0[ok]
        w, h = u1[ok] - u0 + 1, v1[ok] - v0 + 1
        seg = _segment_terms(A, B, r, self._light_cam)
        out_i, out_z, out_c = [], [], []
        for prim, u, v in _enumerate_boxes(u0, v0, w, h):
            t, cos, hit = _ray_capsule(
                seg[:, prim], self._ray_x[u], self._ray_y[v], r, self._light_cam
            )
            if not np.any(hit):
                continue
            out_i.append(v[hit] * W + u[hit])
            out_z.append(t[hit].astype(np.float32))
            out_c.append(self._shade(cos[hit], opts.rim_color))
        if not out_i:
            return empty
        return _Layer(
            np.concatenate(out_i), np.concatenate(out_z), np.concatenate(out_c), LABEL_RIM
        )

    def _add_noise(self, depth: NDArray[np.float32], valid: IntArray) -> None:
        """In place: noise σ = depth_noise·z² on the ``valid`` pixels, dropout, outliers."""
        opts = self._options
        rng = self._rng
        if opts.depth_noise > 0.0 and valid.size:
            zv = depth[valid]
            noise = rng.standard_normal(valid.size, dtype=np.float32)
            zv += np.float32(opts.depth_noise) * zv * zv * noise
            # Noise can push a reading out of range; the sensor then reports nothing.
            zv[(zv < opts.min_depth) | (zv > opts.max_depth)] = 0.0
            depth[valid] = zv
        if opts.dropout > 0.0 and valid.size:
            k = int(rng.binomial(valid.size, opts.dropout))
            if k:
                depth[valid[rng.choice(valid.size, size=k, replace=False)]] = 0.0
        if opts.outliers > 0.0:
            k = int(rng.binomial(depth.size, opts.outliers))
            if k:
                where = rng.integers(0, depth.size, size=k)
                depth[where] = rng.uniform(opts.min_depth, opts.max_depth, size=k).astype(
                    np.float32
                )


def _empty_layer(label: int) -> _Layer:
    return _Layer(np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros((0, 3), np.uint8), label)


# Rows of the per-segment table built by _segment_terms.
_AX, _AY, _AZ, _BAX, _BAY, _BAZ, _BABA, _BAOA, _CC, _AA, _BB, _AL, _BAL = range(13)


def _segment_terms(A: FloatArray, B: FloatArray, r: float, light: FloatArray) -> FloatArray:
    """Per-segment constants of the ray–capsule test, (13, S) (camera frame)."""
    ba = B - A
    baba = np.einsum("ij,ij->i", ba, ba)
    baoa = -np.einsum("ij,ij->i", ba, A)
    aa = np.einsum("ij,ij->i", A, A)
    bb = np.einsum("ij,ij->i", B, B)
    cc = baba * aa - baoa * baoa - r * r * baba
    return np.vstack([A.T, ba.T, baba, baoa, cc, aa - r * r, bb - r * r, A @ light, ba @ light])


def _ray_capsule(
    seg: FloatArray, dx: FloatArray, dy: FloatArray, r: float, light: FloatArray
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """First hit of camera rays ``t·(dx, dy, 1)`` with capsules (segment A→B, radius ``r``).

    Vectorised over N (ray, capsule) pairs; ``seg`` (13, N) holds each pair's segment terms
    (:func:`_segment_terms`), ``light`` (3,) the unit direction to the light.  Returns the
    depth ``t`` along the optical axis (N,), the cosine between the outward normal at the
    hit and the light (N,), and a hit mask (N,).
    """
    baba = seg[_BABA]
    dd = dx * dx + dy * dy + 1.0
    bard = seg[_BAX] * dx + seg[_BAY] * dy + seg[_BAZ]  # ba·d
    rdoa = -(seg[_AX] * dx + seg[_AY] * dy + seg[_AZ])  # d·(O − A), O = 0
    baoa = seg[_BAOA]
    # Infinite cylinder: |q|²|ba|² − (q·ba)² = r²|ba|² with q = t·d − A:  a t² + 2 b t + c = 0.
    a = baba * dd - bard * bard
    b = baba * rdoa - baoa * bard
    h = b * b - a * seg[_CC]
    hit = h >= 0.0
    parallel = a <= 1e-12 * baba * dd
    sq = np.sqrt(np.maximum(h, 0.0))
    t_body = (-b - sq) / np.where(parallel, 1.0, a)
    y = baoa + t_body * bard  # (hit − A)·ba
    # A ray (nearly) along the axis meets the nearer end's cap first.
    y = np.where(parallel, np.where(bard >= 0.0, -1.0, baba + 1.0), y)
    body = hit & ~parallel & (y > 0.0) & (y < baba)
    # Otherwise the sphere at A (y <= 0) or at B (y >= |ba|²): dd t² + 2 bq t + cq = 0.
    use_b = y >= baba
    bq = np.where(use_b, rdoa - bard, rdoa)  # −E·d
    cq = np.where(use_b, seg[_BB], seg[_AA])  # |E|² − r²
    hq = bq * bq - dd * cq
    t_cap = (-bq - np.sqrt(np.maximum(hq, 0.0))) / dd
    t = np.where(body, t_body, t_cap)
    ok = (body | (hit & (hq >= 0.0))) & (t > _NEAR)
    # Normal·light = ((t·d − centre)·l) / r with centre = A + s·ba on the axis, s ∈ [0, 1].
    s = np.clip(y / np.maximum(baba, 1e-300), 0.0, 1.0)
    cos = (t * (dx * light[0] + dy * light[1] + light[2]) - seg[_AL] - s * seg[_BAL]) / r
    return t, cos, ok


def _composite(
    layers: list[_Layer],
    zbuf: NDArray[np.float32],
    color: NDArray[np.uint8],
    labels: NDArray[np.uint8] | None,
) -> tuple[int, IntArray]:
    """Z-buffer ``layers`` into the flat buffers in place.

    Returns the number of fragments and the flat indices of the pixels they won.
    """
    layers = [ly for ly in layers if ly.index.size]
    if not layers:
        return 0, np.zeros(0, np.int64)
    idx = np.concatenate([ly.index for ly in layers])
    z = np.concatenate([ly.depth for ly in layers])
    rgb = np.concatenate([ly.color for ly in layers])
    np.minimum.at(zbuf, idx, z)
    win = np.flatnonzero(z <= zbuf[idx])
    won = idx[win]
    color[won] = rgb[win]
    if labels is not None:
        lab = np.concatenate([np.full(ly.index.size, ly.label, np.uint8) for ly in layers])
        labels[won] = lab[win]
    return int(idx.size), won


def _options_dict(opts: SimCameraOptions) -> Mapping[str, Any]:
    return {f.name: getattr(opts, f.name) for f in fields(opts)}
