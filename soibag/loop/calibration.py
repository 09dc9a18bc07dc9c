"""The camera's calibration checked by the task itself: where the grippers hold the rim.

The grippers hold the rim at points known in the world frame: the arms' poses plus the
grasp offsets (:attr:`~soibag.loop.guards.GuardConfig.held_points`).  The camera sees the
rim there too — through its reported ``T_world_camera``.  If that pose is off, the rim
near each gripper is seen off by the same rigid error, so the pairs (held point in the
world ↔ the held point located in the cloud) give the residual correction of the pose
(:func:`soibag.frames.estimate_camera_correction`).

Locating a held point in the cloud (:func:`locate_held_rim`).  The gripper hides the rim
it holds (a top-down camera sees the gripper, not the rim between its fingers), and the
tracked nodes there are biased by the tracker's smoothing (1–2 cm), so neither the
nearest cloud point nor the nearest node is the held point.  Instead, in a window about
the held point, the cloud is split along the held segment's direction ``t`` (the grasp
offsets' principal direction, turned by the gripper's pose) at the largest gap — the
stretch the gripper hides — and

* across ``t`` (the horizontal normal and the vertical): a quadratic in the arc
  coordinate is fitted through the visible rim on both sides of the gap and evaluated at
  the gap's middle (the rim passes through the held points; a quadratic removes the bias
  of a centroid on a curved rim);
* along ``t``: the middle of the gap (the gripper hides a stretch about symmetric about
  what it holds) — a weaker witness, weighted less.

:class:`CameraCalibrator` collects these over several frames with the arms at different
poses (the Jacobian probe: 25 frames, each gripper moved by ±5 mm and ±0.03 rad) and
fits the correction; the window centres are re-placed where the current estimate says
the held points are seen, and the fit repeated (a 5 cm error moves the rim out of a
window centred where it should be).  :func:`calibrate_camera` runs the same on its own.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Generator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag._validate import check_array, check_int, check_points, check_vector
from soibag.frames import PoseCorrection, estimate_camera_correction, rotvec_matrices
from soibag.loop.fields import config_field, validate_fields

__all__ = [
    "CalibrationConfig",
    "CameraCalibrator",
    "HeldRimSighting",
    "calibrate_camera",
    "check_correction",
    "determined",
    "held_tangents",
    "locate_held_rim",
]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)


#: One located held point: its world centre, where it is seen, its weight (3, 3).
_Sighting = tuple[FloatArray, FloatArray, FloatArray]
#: Window placements (the inverse corrections) closer than this, in translation (m) and
#: in each rotation-matrix entry, locate a frame's held points alike: its sightings are
#: reused (a shift of a fraction of a millimetre moves a 6 cm window's edge past few
#: points).
_SAME_PLACEMENT = (2e-4, 2e-4)


def _same_placement(a: FloatArray, b: FloatArray) -> bool:
    return bool(np.max(np.abs(a[:3, 3] - b[:3, 3])) < _SAME_PLACEMENT[0]
                and np.max(np.abs(a[:3, :3] - b[:3, :3])) < _SAME_PLACEMENT[1])  # fmt: skip


@dataclass(frozen=True, repr=False)
class CalibrationConfig:
    """The camera-pose check of the loop (:class:`CameraCalibrator`).

    Parameters
    ----------
    enabled : bool, optional
        Check (and correct) the camera's pose during the Jacobian probe.  Needs
        ``guards.held_points``; without them the check is skipped (logged).
    max_translation : float, optional
        A measured offset of the held rim (translation at the held points) beyond this
        stops the run with a :class:`~soibag.errors.ControlFault`, m.
    max_rotation : float, optional
        ... as does a measured rotation beyond this, rad.
    window : float, optional
        Cloud points this close to where a held point is expected are used to locate it,
        m.
    coarse_window : float, optional
        The first pass's window (before any estimate), m.
    min_side : int, optional
        Points needed on each side of the gripper's gap to locate a held point, points.
    normal_sigma : float, optional
        Standard deviation of a located held point across the held segment (horizontal
        normal and vertical), m: the weights of the fit.
    tangent_sigma : float, optional
        The same along it, m.
    rotation_stiffness : float, optional
        :func:`~soibag.frames.estimate_camera_correction`'s prior on the rotation, in
        units of ``normal_sigma``-weighted m² (the two grippers' held points are nearly
        a line: the rotation about it is unobserved), m².
    passes : int, optional
        Fits, each with the windows re-placed by the previous one, passes.
    min_frames : int, optional
        Frames with both held points located needed for an estimate, frames.
    max_frames : int, optional
        While running, the check of a camera the probe could not check fits only the
        most recent this many frames (at least ``min_frames``): each estimate locates
        the held points in every frame it fits, so an unbounded history would make the
        check slower the longer the run, frames.
    margin_sigmas : float, optional
        The success test's enclose margin grows by this many standard deviations of the
        corrected translation, plus the residual rotation's effect at the rim
        (``residual_radius``), sigmas.
    residual_radius : float, optional
        The rim's reach from the held points' centroid over which a residual rotation
        counts in the margin, m.
    min_margin : float, optional
        The margin added at least once a correction is applied, m.
    max_uncertainty : float, optional
        While running, an estimate whose statistical margin (``margin_sigmas ·
        translation_std + residual_radius · rotation_std``) exceeds this does not count
        as a check of a camera the probe could not check (the held rim seen from a poor
        angle): more sightings are awaited (:func:`determined`), m.
    occluder_height : float, optional
        Height above the held points of the middle of what hides them from the camera
        (the gripper's body), for the parallax of the gap's middle
        (:func:`locate_held_rim`), m.  The default fits the simulator's gripper (a 10 cm
        box from the held rim up); 0 takes the gap's middle as it is.
    max_gap : float, optional
        A gap longer than this is not the gripper's alone (the object hides the rim
        there too): its middle is not used along the held segment, m.
    min_gap : float, optional
        A gap shorter than this is not what the gripper hides (its rim is not seen on
        both sides of it: no sighting), m.
    """

    enabled: bool = config_field(True, "flag", "flag")
    max_translation: float = config_field(0.05, "m", "positive")
    max_rotation: float = config_field(math.radians(4.0), "rad", "positive")
    window: float = config_field(0.06, "m", "positive")
    coarse_window: float = config_field(0.12, "m", "positive")
    min_side: int = config_field(3, "points", "count")
    normal_sigma: float = config_field(0.002, "m", "positive")
    tangent_sigma: float = config_field(0.006, "m", "positive")
    rotation_stiffness: float = config_field(0.01, "m²", "nonneg")
    passes: int = config_field(3, "passes", "count")
    min_frames: int = config_field(5, "frames", "count")
    max_frames: int = config_field(30, "frames", "count")
    margin_sigmas: float = config_field(3.0, "sigmas", "nonneg")
    residual_radius: float = config_field(0.12, "m", "nonneg")
    min_margin: float = config_field(0.0, "m", "nonneg")
    max_uncertainty: float = config_field(0.01, "m", "positive")
    occluder_height: float = config_field(0.07, "m", "nonneg")
    max_gap: float = config_field(0.075, "m", "positive")
    min_gap: float = config_field(0.03, "m", "nonneg")

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        validate_fields(self, "calibration")


@dataclass(frozen=True, repr=False)
class HeldRimSighting:
    """Where one held point was located in one cloud (:func:`locate_held_rim`).

    Attributes
    ----------
    point : ndarray, shape (3,)
        The held point as seen (world frame through the reported pose), m.
    tangent : ndarray, shape (3,)
        The held segment's unit direction, world frame.
    gap : float
        Length of the hidden stretch along ``tangent``, m.
    n_points : int
        Cloud points used.
    """

    point: FloatArray
    tangent: FloatArray
    gap: float
    n_points: int

    __repr__ = summary_repr


def locate_held_rim(
    cloud: ArrayLike,
    expected: ArrayLike,
    tangent: ArrayLike,
    *,
    window: float = 0.06,
    min_side: int = 3,
    eye: ArrayLike | None = None,
    occluder_height: float = 0.0,
    min_gap: float = 0.0,
    check: bool = True,
) -> HeldRimSighting | None:
    """Locate a held rim point in a cloud: the gripper's gap and the rim through it.

    Parameters
    ----------
    cloud : array_like, shape (N, 3)
        The rim cloud, world frame through the camera's reported pose, m.
    expected : array_like, shape (3,)
        Where the held point is expected in that cloud, m (the window's centre).
    tangent : array_like, shape (3,)
        The held segment's direction, world frame (not vertical; normalised here).
    window : float, optional
        Radius of the window about ``expected``, m.
    min_side : int, optional
        Points needed on each side of the gap.
    eye : array_like, shape (3,), optional
        The camera's optical centre, world frame, m: with ``occluder_height``, the gap's
        middle is corrected for the parallax of what hides the held points.
    occluder_height : float, optional
        Height above the held point of the middle of what hides it (the gripper's body),
        m: seen from ``eye``, the gap is centred where the ray through that point meets
        the held point's height, not on the held point.
    min_gap : float, optional
        Gaps shorter than this are not what the gripper hides (``None`` if no other), m.
    check : bool, optional
        Validate the arrays (``False``: a finite float ``(N, 3)`` cloud and float
        ``(3,)`` vectors, as :class:`CameraCalibrator` passes its own).

    Returns
    -------
    HeldRimSighting or None
        ``None`` when the window does not show the rim on both sides of a gap.

    Notes
    -----
    The gap is the largest between consecutive points along ``tangent`` among those
    whose middle lies within ``window / 2`` of ``expected``; a quadratic in the arc
    coordinate ``s`` through the points of each side (least squares, both sides
    together) gives the held point's horizontal normal and vertical coordinates at the
    gap's middle (see the module docstring).
    """
    if check:
        pts = check_points(cloud, "cloud", min_points=0)
        c = check_vector(expected, "expected", 3)
        t = check_vector(tangent, "tangent", 3).copy()
    else:
        pts, c = np.asarray(cloud), np.asarray(expected)
        t = np.array(tangent, dtype=np.float64)
    t[2] = 0.0
    nt = math.hypot(float(t[0]), float(t[1]))
    if nt < 1e-9:
        raise ValueError("tangent must not be vertical")
    t /= nt
    z = np.array([0.0, 0.0, 1.0])
    nrm = np.array([-t[1], t[0], 0.0])  # z × t
    d = pts - c
    inside = np.einsum("ij,ij->i", d, d) < window * window
    if int(np.count_nonzero(inside)) < 2 * min_side:
        return None
    d = d[inside]
    s = d @ t
    order = np.argsort(s)
    s_sorted = s[order]
    gaps = np.diff(s_sorted)
    mids = 0.5 * (s_sorted[1:] + s_sorted[:-1])
    idx = np.arange(gaps.size)
    ok = (np.abs(mids) < 0.5 * window) & (idx + 1 >= min_side) & (gaps.size - idx >= min_side)
    ok &= gaps >= min_gap
    if not np.any(ok):
        return None
    i = int(np.argmax(np.where(ok, gaps, -1.0)))
    s_mid = float(mids[i])
    u = s - s_mid
    shift = 0.0
    if eye is not None and occluder_height > 0.0:
        e = check_vector(eye, "eye", 3) if check else np.asarray(eye)
        rise = float(e[2] - c[2])
        if rise > occluder_height:
            lam = rise / (rise - occluder_height)
            o = c + np.array([0.0, 0.0, occluder_height])
            shift = float((e + lam * (o - e) - c) @ t)
    V = np.stack([np.ones_like(u), u, u * u], axis=1)
    ab = np.stack([d @ nrm, d[:, 2]], axis=1)
    coef, *_ = np.linalg.lstsq(V, ab, rcond=None)
    point = c + (s_mid - shift) * t + float(coef[0, 0]) * nrm + float(coef[0, 1]) * z
    return HeldRimSighting(point=point, tangent=t, gap=float(gaps[i]), n_points=int(s.size))


def held_tangents(held_offsets: ArrayLike) -> FloatArray:
    """Each gripper's held-segment direction in its tool frame, shape (2, 3), unit.

    The principal direction of its held points (``GuardConfig.held_points``); a gripper
    holding a single point gets its tool ``y`` axis.

    Parameters
    ----------
    held_offsets : array_like, shape (2, k, 3)
        The held points in each tool frame at zero rotation, m.
    """
    held = check_array(held_offsets, "held_offsets", shape=(2, None, 3))
    out = np.tile([0.0, 1.0, 0.0], (2, 1))
    for g in range(2):
        d = held[g] - held[g].mean(axis=0)
        if held.shape[1] >= 2 and float(np.abs(d).max()) > 1e-6:
            out[g] = np.linalg.svd(d)[2][0]
    return out


class CameraCalibrator:
    """Collect held-point sightings over frames and fit the camera's pose correction.

    Feed it frames with the arms at different poses (:meth:`add`), then
    :meth:`estimate`.  Stateless between runs; one per camera.

    Parameters
    ----------
    config : CalibrationConfig, optional
        The windows, weights and prior.
    held_offsets : array_like, shape (2, k, 3)
        The rim points each gripper holds, in its tool frame at zero rotation, m
        (``GuardConfig.held_points``).

    Raises
    ------
    TypeError
        ``config`` is not a :class:`CalibrationConfig`.
    ValueError
        ``held_offsets`` not finite of shape (2, k, 3) with k >= 1.
    """

    def __init__(self, config: CalibrationConfig | None = None, *,
                 held_offsets: ArrayLike) -> None:  # fmt: skip
        cfg = CalibrationConfig() if config is None else config
        if not isinstance(cfg, CalibrationConfig):
            raise TypeError(f"config must be a CalibrationConfig, got {type(cfg).__name__}")
        self.config = cfg
        held = check_array(held_offsets, "held_offsets", shape=(2, None, 3))
        if held.shape[1] < 1:
            raise ValueError("held_offsets must hold at least one point per gripper")
        self._centre: FloatArray = held.mean(axis=1)
        self._tangent: FloatArray = held_tangents(held)
        self._frames: list[tuple[FloatArray, FloatArray, FloatArray]] = []
        # per frame and pass: the window placement, the window and the sightings made
        self._cache: list[dict[int, tuple[FloatArray, float, list[_Sighting]]]] = []
        self.last: PoseCorrection | None = None
        self.n_sightings = 0

    @property
    def n_frames(self) -> int:
        """Frames added so far."""
        return len(self._frames)

    def held(self, poses: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The held centres (2, 3), m, and segment directions (2, 3) in the world at ``r``."""
        return self._held(check_vector(poses, "poses", 12))

    def _held(self, r: FloatArray) -> tuple[FloatArray, FloatArray]:
        rot = rotvec_matrices(np.stack([r[3:6], r[9:12]]))
        centres = np.stack([r[0:3], r[6:9]]) + np.einsum("gij,gj->gi", rot, self._centre)
        return centres, np.einsum("gij,gj->gi", rot, self._tangent)

    def add(self, cloud: ArrayLike, poses: ArrayLike, T_world_camera: ArrayLike) -> None:
        """Keep one frame: its cloud (N, 3) through the reported pose, m, the arms' poses
        (12,) when it was taken, and the reported ``T_world_camera`` (4, 4)."""
        pts = check_points(cloud, "cloud", min_points=0)
        r = check_vector(poses, "poses", 12)
        T = check_array(T_world_camera, "T_world_camera", shape=(4, 4))
        self._frames.append((pts, r.copy(), T.copy()))
        self._cache.append({})

    def keep_latest(self, n: int) -> None:
        """Forget all but the ``n`` most recent frames (``n >= 1``)."""
        n = check_int(n, "n", minimum=1)
        drop = max(len(self._frames) - n, 0)
        del self._frames[:drop]
        del self._cache[:drop]

    def _sightings(self, cache: dict[int, tuple[FloatArray, float, list[_Sighting]]],
                   pas: int, pts: FloatArray, r: FloatArray, T: FloatArray, E: FloatArray,
                   window: float) -> tuple[list[_Sighting], bool]:  # fmt: skip
        """The held points located in one frame for pass ``pas``: (world centre, seen
        point, weight (3, 3)) each, and whether they were located now.  A frame located
        before (its ``cache``) with the same window and a window placement (``E``) within
        :data:`_SAME_PLACEMENT` keeps its sightings, so a repeated estimate locates only
        new frames once the estimate has settled."""
        cached = cache.get(pas)
        if cached is not None and cached[1] == window and _same_placement(cached[0], E):
            return cached[2], False
        cfg = self.config
        wn, wt = 1.0 / cfg.normal_sigma**2, 1.0 / cfg.tangent_sigma**2
        centres, tangents = self._held(r)
        eye = T[:3, 3]
        out: list[_Sighting] = []
        for g in range(2):
            expected = E[:3, :3] @ centres[g] + E[:3, 3]
            tg = E[:3, :3] @ tangents[g]
            if abs(float(tg[2])) > 0.9 * float(np.linalg.norm(tg)):
                continue
            sg = locate_held_rim(pts, expected, tg, window=window, min_side=cfg.min_side,
                                 eye=eye, occluder_height=cfg.occluder_height,
                                 min_gap=cfg.min_gap, check=False)  # fmt: skip
            if sg is None:
                continue
            t = sg.tangent
            W = wn * (np.eye(3) - np.outer(t, t))
            if sg.gap <= cfg.max_gap:
                W = W + wt * np.outer(t, t)
            out.append((centres[g], sg.point, W))
        cache[pas] = (E.copy(), window, out)
        return out, True

    def estimate(self) -> PoseCorrection | None:
        """The correction from the frames so far (``None``: too few sightings).

        Each pass locates every held point in every frame (:func:`locate_held_rim`) in a
        window centred where the previous pass's estimate says it is seen, and fits
        :func:`~soibag.frames.estimate_camera_correction` (weights: ``normal_sigma``
        across the held segment, ``tangent_sigma`` along it).  :meth:`estimate_steps`
        is the same computation a frame at a time.

        Returns
        -------
        PoseCorrection or None
            Also :attr:`last`.  ``None`` when fewer than ``min_frames`` frames gave a
            sighting of some held point.
        """
        steps = self.estimate_steps()
        while True:
            try:
                next(steps)
            except StopIteration as done:
                result: PoseCorrection | None = done.value
                return result

    def estimate_steps(self) -> Generator[bool, None, PoseCorrection | None]:
        """:meth:`estimate`, suspended after each frame whose held points it located and
        before and after each fit of a pass.

        A caller with a time budget per period (the loop's check while running) advances
        it a few frames at a time.  Each step yields whether it should end the caller's
        period: ``False`` after a frame, ``True`` before a pass's first fit and after each
        fit (the costlier steps, one per period).  The return value
        (``StopIteration.value``) is :meth:`estimate`'s.  It works on the frames as they
        were when it started.
        """
        cfg = self.config
        frames = list(zip(self._frames, self._cache, strict=True))
        if not frames:
            return None
        T_ref = frames[0][0][2]
        inv_ref = np.linalg.inv(T_ref)
        E = np.eye(4)  # where a world point is seen: E @ p (the inverse of the correction)
        result: PoseCorrection | None = None
        for pas in range(cfg.passes):
            window = cfg.coarse_window if pas == 0 else cfg.window
            world: list[FloatArray] = []
            seen: list[FloatArray] = []
            info: list[FloatArray] = []
            frames_seen = 0
            for (pts, r, T), cache in frames:
                got, fresh = self._sightings(cache, pas, pts, r, T, E, window)
                for centre, point, W in got:
                    world.append(centre)
                    seen.append(point)
                    info.append(W)
                frames_seen += int(bool(got))
                if fresh:
                    yield False
            self.n_sightings = len(world)
            if frames_seen < cfg.min_frames:
                logger.info("camera check: held points seen in %d frames (needs %d)",
                            frames_seen, cfg.min_frames)  # fmt: skip
                self.last = None
                return None
            yield True  # the pass's fits start in a period of their own
            p_seen = np.asarray(seen)
            # the seen points in the (first) reported camera frame
            q = p_seen @ inv_ref[:3, :3].T + inv_ref[:3, 3]
            w_pts = np.asarray(world)
            weights = np.asarray(info) * cfg.normal_sigma**2
            keep = np.ones(len(world), dtype=bool)
            rotate = pas > 0
            try:
                for _ in range(3):  # fit, drop the outliers (a gap that is not the gripper's)
                    result = estimate_camera_correction(
                        w_pts[keep], q[keep], T_ref, weights=weights[keep], rotation=rotate,
                        rotation_stiffness=cfg.rotation_stiffness,
                    )
                    C = result.correction
                    e = p_seen @ C[:3, :3].T + C[:3, 3] - w_pts
                    chi = np.sqrt(np.einsum("ni,nij,nj->n", e, weights, e))
                    scale = max(float(np.median(chi[keep])), 0.5 * cfg.normal_sigma)
                    new_keep = chi <= 4.0 * scale + cfg.normal_sigma
                    few = np.count_nonzero(new_keep) < cfg.min_frames
                    yield True  # one fit per period
                    if np.array_equal(new_keep, keep) or few:
                        break
                    keep = new_keep
            except ValueError as exc:
                logger.info("camera check: no estimate (%s)", exc)
                self.last = None
                return None
            self.n_sightings = int(np.count_nonzero(keep))
            if result is None:  # pragma: no cover - the loop above always fits once
                return None
            E = np.asarray(np.linalg.inv(result.correction), dtype=np.float64)
        self.last = result
        return result


def calibrate_camera(
    arm: object,
    camera: object,
    *,
    held_points: ArrayLike,
    motions: ArrayLike | None = None,
    step: float = 0.01,
    config: CalibrationConfig | None = None,
    depth_offset: float | None = None,
    min_motions: int = 4,
    limits: object | None = None,
    settle: int = 0,
    cloud: Callable[[object], FloatArray] | None = None,
) -> tuple[FloatArray, PoseCorrection]:
    """Check a camera's ``T_world_camera`` with the arms holding the bag.

    The arms move through known small motions (each from the start, then back), the
    camera sees the rim at each, and the held points (the poses plus ``held_points``)
    are located in the clouds (:class:`CameraCalibrator`): the pairs give the residual
    correction of the camera's reported pose.

    Parameters
    ----------
    arm : DualArm
        The two arms holding the bag (``poses()``, ``step(u)``, ``stop()``).
    camera : DepthCamera
        The camera to check (``capture() -> RGBDFrame``, the rim green).
    held_points : array_like, shape (2, k, 3)
        The rim points each gripper holds in its tool frame at zero rotation, m
        (``GuardConfig.held_points``; for the simulator ``BagRimSim.held_offsets()``).
    motions : array_like, shape (M, 12), optional
        The pose increments to visit, each from the start pose (m and rad).  Default:
        each arm by ``±step`` along x, y and z in turn (12 motions).
    step : float, optional
        The default motions' length, m.
    config : CalibrationConfig, optional
        The locating and fitting settings.
    depth_offset : float, optional
        :func:`~soibag.perception.rim_cloud`'s push along the viewing ray, m (default: the
        loop's, ``π r / 4`` for :data:`~soibag.perception.DEFAULT_TUBE_RADIUS`).
    min_motions : int, optional
        Fewest motions accepted, motions.
    limits : SafetyLimits, optional
        Every motion passes through :func:`~soibag.hardware.safety.saturate` first.
    settle : int, optional
        Frames discarded after each motion, frames.
    cloud : callable, optional
        ``cloud(frame) -> (N, 3)``: the rim cloud of a frame (default ``rim_cloud``).

    Returns
    -------
    T_world_camera : ndarray, shape (4, 4)
        The corrected camera pose.
    residual : PoseCorrection
        The correction found: its translation (m) and rotation (rad), the RMS residual.

    Raises
    ------
    TypeError
        ``arm`` is not a DualArm or ``camera`` has no callable ``capture()``, or a frame
        is not an ``RGBDFrame``.
    ValueError
        ``motions`` not of shape (M, 12), fewer than ``min_motions`` of them, or motions
        whose translations are collinear (they do not span space, so the pose's error is
        not observed in every direction): the message gives the count needed.  Bad
        ``held_points``.
    RuntimeError
        The held points were seen in too few frames (the message says how many).

    Notes
    -----
    The arms end at their start pose (each motion is undone), and are stopped if anything
    fails.
    """
    from soibag.hardware.protocols import DualArm, RGBDFrame
    from soibag.hardware.safety import SafetyLimits, saturate
    from soibag.perception import DEFAULT_TUBE_RADIUS, rim_cloud

    if not isinstance(arm, DualArm):
        raise TypeError(f"arm must be a DualArm (poses, step, stop), got {type(arm).__name__}")
    if not callable(getattr(camera, "capture", None)):
        raise TypeError(f"camera must have a callable capture() (a DepthCamera), "
                        f"got {type(camera).__name__}")  # fmt: skip
    if limits is not None and not isinstance(limits, SafetyLimits):
        raise TypeError(f"limits must be a SafetyLimits or None, got {type(limits).__name__}")
    cfg = CalibrationConfig() if config is None else config
    calib = CameraCalibrator(cfg, held_offsets=held_points)
    if motions is None:
        s = float(step)
        if not (math.isfinite(s) and s > 0.0):
            raise ValueError(f"step must be positive, got {step}")
        rows = []
        for base in (0, 6):
            for k in range(3):
                for sign in (1.0, -1.0):
                    u = np.zeros(12)
                    u[base + k] = sign * s
                    rows.append(u)
        mov = np.asarray(rows)
    else:
        mov = check_array(motions, "motions", shape=(None, 12))
    if mov.shape[0] < min_motions:
        raise ValueError(f"motions: {mov.shape[0]} given, calibrate_camera needs at least "
                         f"{min_motions} (non-collinear) motions")  # fmt: skip
    trans = np.concatenate([mov[:, 0:3], mov[:, 6:9]])
    sv = np.linalg.svd(trans - trans.mean(axis=0) if trans.shape[0] > 1 else trans,
                       compute_uv=False)  # fmt: skip
    if sv.size < 2 or sv[1] <= 1e-6 * max(float(sv[0]), 1e-12):
        raise ValueError(
            f"motions: the {mov.shape[0]} motions' translations are collinear; "
            f"calibrate_camera needs at least {min_motions} motions spanning at least "
            "two directions (the default moves each arm along x, y and z)"
        )
    offset = math.pi * DEFAULT_TUBE_RADIUS / 4.0 if depth_offset is None else float(depth_offset)
    seen_cloud = cloud if cloud is not None else (
        lambda f: rim_cloud(f, depth_offset=offset))  # fmt: skip

    def send(u: FloatArray) -> None:
        if limits is not None:
            u = saturate(u, limits, np.asarray(arm.poses(), dtype=np.float64))
        arm.step(u)

    def look() -> None:
        frame = None
        for _ in range(settle + 1):
            frame = camera.capture()  # type: ignore[attr-defined]
        if not isinstance(frame, RGBDFrame):
            raise TypeError(f"camera returned {type(frame).__name__}, not an RGBDFrame")
        calib.add(seen_cloud(frame), np.asarray(arm.poses(), dtype=np.float64),
                  frame.T_world_camera)  # fmt: skip

    try:
        r0 = np.asarray(arm.poses(), dtype=np.float64).copy()
        look()
        for u in mov:
            send(u)
            look()
            back = r0 - np.asarray(arm.poses(), dtype=np.float64)
            send(back)
        est = calib.estimate()
    except BaseException:
        arm.stop()
        raise
    if est is None:
        raise RuntimeError(
            f"calibrate_camera: the held points were located in too few of the "
            f"{calib.n_frames} frames (needs {cfg.min_frames}): does the camera see the "
            "rim on both sides of each gripper?"
        )
    logger.info("calibrate_camera: the pose is off by %.1f mm and %.2f deg (rms %.1f mm)",
                1e3 * est.translation, math.degrees(est.rotation), 1e3 * est.rms)  # fmt: skip
    return est.T_world_camera, est


def determined(est: PoseCorrection, config: CalibrationConfig) -> bool:
    """Whether an estimate is precise enough to count as a check of the camera's pose.

    Parameters
    ----------
    est : PoseCorrection
        :meth:`CameraCalibrator.estimate`.
    config : CalibrationConfig
        Its ``max_uncertainty``, ``margin_sigmas`` and ``residual_radius``.

    Returns
    -------
    bool
        ``margin_sigmas · translation_std + residual_radius · rotation_std``, scaled by
        the fit's a-posteriori noise factor ``max(1, rms / normal_sigma)``, is at most
        ``max_uncertainty`` (and finite).  The standard deviations assume located held
        points scattered by ``normal_sigma``; a fit whose residuals are several times
        that (held points located on the wrong feature, from a poor view) is that much
        less certain than they say.
    """
    stat = config.margin_sigmas * est.translation_std + config.residual_radius * est.rotation_std
    stat *= max(1.0, est.rms / config.normal_sigma)
    return bool(math.isfinite(stat) and stat <= config.max_uncertainty)


def check_correction(est: PoseCorrection, config: CalibrationConfig, *, name: str = "the camera"
                     ) -> float:  # fmt: skip
    """Judge a measured correction: the success test's extra margin, or a fault.

    Parameters
    ----------
    est : PoseCorrection
        :meth:`CameraCalibrator.estimate`.
    config : CalibrationConfig
        The bounds and the margin's terms.
    name : str, optional
        The camera in the message.

    Returns
    -------
    float
        The enclose margin to add once the correction is applied, m:
        ``margin_sigmas · translation_std + residual_radius · rotation_std`` (at least
        ``min_margin``).

    Raises
    ------
    ControlFault
        ``kind="camera_pose"``: the offset is beyond ``max_translation`` or
        ``max_rotation``; the message names the measured offset.
    """
    from soibag.errors import ControlFault

    if est.translation > config.max_translation or est.rotation > config.max_rotation:
        raise ControlFault(
            f"{name}'s pose is off by {100 * est.translation:.1f} cm and "
            f"{math.degrees(est.rotation):.1f}° (measured at the rim the grippers hold, "
            f"{est.n_points} sightings, rms {1e3 * est.rms:.1f} mm; the loop corrects up to "
            f"{100 * config.max_translation:.1f} cm and {math.degrees(config.max_rotation):.1f}°):"
            " recalibrate the camera",
            kind="camera_pose",
        )
    return max(config.min_margin, config.margin_sigmas * est.translation_std
               + config.residual_radius * est.rotation_std)  # fmt: skip
