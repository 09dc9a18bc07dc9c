"""Grasp-slip detection: does each gripper still hold the rim where it believes it does?

A gripper holds a few rim points (:attr:`~soibag.loop.guards.GuardConfig.held_points`,
in its tool frame at zero rotation).  When the rim slips out of its fingers, the rim near
that gripper moves away from the gripper, while the gripper — and every guard that
carries the held points with the pose — still believes it holds them.  The loop must then
stop: :class:`GraspMonitor` compares, each frame, where the rim is seen near each
gripper with where that gripper holds it, and raises
:class:`~soibag.errors.ControlFault` once the difference has grown past a bound.

The measurement — the rim's offset along each gripper's hold axis, from the cloud near
the held points or from the tracked rim near them, judged by its drift from a learnt
baseline — its limits and the numbers behind the defaults are on the loop's page of the
documentation ("Grasp slip") and in :class:`GraspConfig`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag._validate import check_array, check_points, check_ring, check_vector
from soibag.errors import ControlFault
from soibag.frames import resample_ring, rotvec_matrices
from soibag.loop.fields import config_field, validate_fields

__all__ = ["GRIPPERS", "GraspConfig", "GraspMonitor", "GraspReading"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]

logger = logging.getLogger(__name__)

#: The grippers' names in messages, in pose order (left: ``r[0:6]``, right: ``r[6:12]``).
GRIPPERS: tuple[str, str] = ("left", "right")

_DENSE_SPACING = 0.002  # m: the tracked ring is resampled this finely for its window
_NO_AXIS = 1e-6  # m: held points this close to the tool point give no hold axis


@dataclass(frozen=True, repr=False)
class GraspConfig:
    """Grasp-slip detection (:class:`GraspMonitor`).

    Parameters
    ----------
    enabled : bool, optional
        Turn the monitor on (it needs ``guards.held_points``).  Off by default: in the
        placement around a generated object the rim near a gripper can deform by 5 mm
        and more without slipping, which reads as drift (the loop's page, "Grasp
        slip", has the numbers).
    bound : float, optional
        Outward drift of the rim from its baseline, along the hold axis, that counts as a
        slip, m.
    confirm_frames : int, optional
        Consecutive judged frames over ``bound`` before the fault is raised, frames.
    baseline_frames : int, optional
        Measurements averaged into each channel's first baseline before it judges,
        frames.
    adapt_frames : int, optional
        Time constant with which the cloud channel's baseline follows a changing bias
        (applied while its drift is below ``bound / 2``), frames; 0 keeps the first
        baseline.
    rim_adapt_frames : int, optional
        The same for the rim channel, frames; 0 keeps the first baseline.  Short: the
        tracked rim next to a hidden gripper wanders by up to 2 mm per frame (its nodes
        there have no data), which a slip's sudden jump is told from.
    cloud_radius : float, optional
        Cloud points this close to a gripper's held points (their centroid) measure
        where the rim is near it, m.
    min_points : int, optional
        With fewer cloud points than this within ``cloud_radius`` the cloud does not see
        the gripper's rim in that frame (its rim channel judges instead), points.
    rim_window : float, optional
        The standard deviation of the Gaussian window along the tracked rim (arc length)
        around its point nearest the held points, m.

    Notes
    -----
    The defaults come from simulator runs (no false alarm in 54 runs without a slip, all
    96 slips of 1 cm found, 94 of them in the second frame that shows the slip; with the
    tracker anchored at the grippers, none in the 160 runs of ``soibag bench
    population``); the numbers are on the loop's documentation page ("Grasp slip").
    """

    enabled: bool = config_field(False, "flag", "flag")
    bound: float = config_field(0.006, "m", "positive")
    confirm_frames: int = config_field(2, "frames", "count")
    baseline_frames: int = config_field(5, "frames", "count")
    adapt_frames: int = config_field(20, "frames", "count0")
    rim_adapt_frames: int = config_field(5, "frames", "count0")
    cloud_radius: float = config_field(0.04, "m", "positive")
    min_points: int = config_field(1, "points", "count")
    rim_window: float = config_field(0.04, "m", "positive")

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        validate_fields(self, "grasps")


@dataclass(frozen=True, repr=False)
class GraspReading:
    """One frame of :class:`GraspMonitor`: how each gripper was judged.

    Parameters
    ----------
    sources : tuple of str, length 2
        The channel that judged each gripper (left, right) this frame: ``"cloud"``,
        ``"rim"``, ``"none"`` (its baselines are still being learnt) or ``"off"`` (the
        monitor is disabled).
    offset : ndarray, shape (2,)
        The judging channel's offset of the rim along each hold axis, m (0 if none).
    baseline : ndarray, shape (2,)
        That channel's baseline offset, m (0 if none).
    drift : ndarray, shape (2,)
        ``offset − baseline``, m: positive when the rim moved out of the gripper.
    seen : ndarray of bool, shape (2,)
        The cloud showed the rim near the gripper this frame (always False without a
        cloud).
    over : ndarray of int, shape (2,)
        Consecutive judged frames with the drift over the bound.
    """

    sources: tuple[str, str]
    offset: FloatArray
    baseline: FloatArray
    drift: FloatArray
    seen: BoolArray
    over: IntArray

    __repr__ = summary_repr


class _Channel:
    """One way of measuring a gripper's rim offset: its baseline, learnt then adapted."""

    def __init__(self) -> None:
        self.samples: list[float] = []
        self.baseline = 0.0
        self.ready = False

    def learn(self, value: float, frames: int) -> None:
        """Take ``value`` (m) into the first baseline, until ``frames`` are in."""
        self.samples.append(value)
        if len(self.samples) >= frames:
            self.baseline = float(np.mean(self.samples))
            self.ready = True


class GraspMonitor:
    """Raise a fault when a gripper's rim has slipped from where the gripper holds it.

    Stateful: feed it every control frame, in order, with :meth:`update` (the module
    docstring says what it measures).  The controller calls it right after tracking::

        monitor = GraspMonitor(config.grasps, held_offsets=config.guards.held_points)
        ...
        monitor.update(x, poses, cloud=cloud)   # raises ControlFault on a slip

    Parameters
    ----------
    config : GraspConfig, optional
        The detector's settings.
    held_offsets : array_like of shape (2, k, 3), or None, optional
        The rim points each gripper holds (left, then right) in its tool frame at zero
        rotation, m (``GuardConfig.held_points``; for the simulator
        :meth:`~soibag.sim.rim.BagRimSim.held_offsets`).  ``None``: the tool points, with
        the tool frame's ``-z`` as hold axis (a weaker reference: configure the held
        points when they are known).

    Raises
    ------
    TypeError
        ``config`` is not a :class:`GraspConfig`.
    ValueError
        ``held_offsets`` is not finite of shape (2, k, 3).

    Notes
    -----
    After a fault the monitor stays faulted: every later :meth:`update` raises again
    until :meth:`reset` (after a re-grasp).  Frames with and without a cloud may be
    mixed: each channel keeps its own baseline.
    """

    def __init__(
        self, config: GraspConfig | None = None, *, held_offsets: ArrayLike | None = None
    ) -> None:
        cfg = GraspConfig() if config is None else config
        if not isinstance(cfg, GraspConfig):
            raise TypeError(f"config must be a GraspConfig, got {type(cfg).__name__}")
        self.config = cfg
        if held_offsets is None:
            held = np.zeros((2, 1, 3))
        else:
            held = check_array(held_offsets, "held_offsets", shape=(2, None, 3)).copy()
            if held.shape[1] < 1:
                raise ValueError("held_offsets must hold at least one point per gripper")
        self.held_offsets: FloatArray = held
        centre = held.mean(axis=1)  # (2, 3), tool frame
        norm = np.linalg.norm(centre, axis=1)
        axis = np.tile([0.0, 0.0, -1.0], (2, 1))
        has = norm > _NO_AXIS
        axis[has] = centre[has] / norm[has, None]
        self._centre: FloatArray = centre
        #: Unit hold axes (2, 3) in each tool frame: tool point → held rim.
        self.axes: FloatArray = axis
        self.reset()

    # -- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the baselines and any fault (after a re-grasp); the next frames re-learn."""
        self._channels: dict[str, list[_Channel]] = {
            "cloud": [_Channel(), _Channel()],
            "rim": [_Channel(), _Channel()],
        }
        self._over = np.zeros(2, dtype=np.intp)
        self._fault: ControlFault | None = None
        self.frames = 0
        self.last: GraspReading | None = None

    @property
    def faulted(self) -> bool:
        """A slip has been declared (until :meth:`reset`)."""
        return self._fault is not None

    @property
    def trusted(self) -> BoolArray:
        """Which grippers the last frame did not contradict, shape (2,) bool (left, right).

        False for a gripper whose judged drift exceeded half of
        :attr:`GraspConfig.bound` in the last :meth:`update` (a slip may be starting),
        True otherwise: before any judged frame and with the monitor disabled.  The loop
        anchors the tracked rim only at trusted grippers
        (:attr:`~soibag.loop.PerceptionConfig.grasp_anchors`), so that a slip, once
        the camera shows it, is followed by the tracker instead of being held back by
        where the gripper believes the rim is.
        """
        last = self.last
        if last is None:
            return np.ones(2, dtype=bool)
        judged = np.array([s not in ("none", "off") for s in last.sources])
        out: BoolArray = ~(judged & (last.drift > 0.5 * self.config.bound))
        return out

    def held_points(self, poses: ArrayLike) -> FloatArray:
        """The held points in the world at pose ``r``, shape (2, k, 3), m.

        Parameters
        ----------
        poses : array_like, shape (12,)
            ``[p_L, φ_L, p_R, φ_R]``, m and rad.
        """
        r = check_vector(poses, "poses", 12)
        rot = rotvec_matrices(np.stack([r[3:6], r[9:12]]))
        out: FloatArray = np.stack([r[0:3], r[6:9]])[:, None, :] + np.einsum(
            "gij,gkj->gki", rot, self.held_offsets
        )
        return out

    # -- the per-frame check -------------------------------------------------------------
    def update(
        self, rim: ArrayLike, poses: ArrayLike, *, cloud: ArrayLike | None = None
    ) -> GraspReading:
        """Measure the rim near each gripper, update the baselines, judge the drift.

        Parameters
        ----------
        rim : array_like, shape (n_x, 3)
            This frame's tracked rim, an ordered ring, m.
        poses : array_like, shape (12,)
            The arms' pose when the frame was taken, ``[p_L, φ_L, p_R, φ_R]``, m and rad.
        cloud : array_like, shape (N, 3), optional
            This frame's rim cloud (``rim_cloud``), m; ``N`` may be 0.  When given, each
            gripper whose rim it shows is judged from it (see the module docstring).

        Returns
        -------
        GraspReading
            What was measured (also :attr:`last`).

        Raises
        ------
        ValueError
            ``rim``, ``poses`` or ``cloud`` of the wrong shape or not finite, or a rim
            whose keypoints all coincide.
        ControlFault
            ``kind="fault"``: a gripper's rim has drifted out of it by more than
            :attr:`GraspConfig.bound` for :attr:`GraspConfig.confirm_frames` frames (or
            the monitor already declared a slip).  The message names the gripper and the
            drift.  No command should be sent: stop the arms.
        """
        x = check_ring(rim, "rim")
        if not np.any(np.ptp(x, axis=0) > 0.0):
            raise ValueError("rim has zero length (all its keypoints coincide)")
        r = check_vector(poses, "poses", 12)
        pts = None if cloud is None else check_points(cloud, "cloud", min_points=0)
        if self._fault is not None:
            raise ControlFault(self._fault.reason, kind="fault")
        cfg = self.config
        if not cfg.enabled:
            zeros = np.zeros(2)
            reading = GraspReading(("off", "off"), zeros, zeros.copy(), zeros.copy(),
                                   np.zeros(2, dtype=bool),
                                   np.zeros(2, dtype=np.intp))  # fmt: skip
            self.last = reading
            return reading
        self.frames += 1
        rot = rotvec_matrices(np.stack([r[3:6], r[9:12]]))
        centres = np.stack([r[0:3], r[6:9]]) + np.einsum("gij,gj->gi", rot, self._centre)
        measured = {"rim": (self._offsets(self._rim_near(x, centres), centres, rot),
                            np.ones(2, dtype=bool))}  # fmt: skip
        if pts is not None:
            near, seen = self._cloud_near(pts, centres)
            measured["cloud"] = (self._offsets(near, centres, rot), seen)
        seen = measured["cloud"][1] if "cloud" in measured else np.zeros(2, dtype=bool)
        sources = ["none", "none"]
        offset, baseline, drift = np.zeros(2), np.zeros(2), np.zeros(2)
        half = 0.5 * cfg.bound
        for g in range(2):
            vouched = False
            for name in ("cloud", "rim"):  # the cloud first: it judges when it sees
                if name not in measured or not measured[name][1][g]:
                    continue
                ch = self._channels[name][g]
                y = float(measured[name][0][g])
                if not ch.ready:
                    ch.learn(y, cfg.baseline_frames)
                    continue
                e = y - ch.baseline
                if sources[g] == "none":
                    sources[g] = name
                    offset[g], baseline[g], drift[g] = y, ch.baseline, e
                # follow a changing bias while the drift is small, and the tracked rim
                # whatever its drift while the cloud vouches for the grasp
                tau = cfg.adapt_frames if name == "cloud" else cfg.rim_adapt_frames
                if tau > 0 and (e < half or (name == "rim" and vouched)):
                    ch.baseline += e / tau
                if name == "cloud":
                    vouched = e < half
            if sources[g] == "none":
                continue
            self._over[g] = self._over[g] + 1 if drift[g] > cfg.bound else 0
        reading = GraspReading((sources[0], sources[1]), offset, baseline, drift, seen.copy(),
                               self._over.copy())  # fmt: skip
        self.last = reading
        slipped = [
            g for g in range(2) if sources[g] != "none" and self._over[g] >= cfg.confirm_frames
        ]
        if slipped:
            reason = "grasp slipped: " + "; ".join(
                f"the {GRIPPERS[g]} gripper's rim moved {_mm(drift[g])} mm from where it holds it"
                for g in sorted(slipped, key=lambda g: -drift[g])
            )
            self._fault = ControlFault(reason, kind="fault")
            logger.warning("%s (frame %d, judged from the %s)", reason, self.frames,
                           " and ".join(sorted({sources[g] for g in slipped})))  # fmt: skip
            raise ControlFault(reason, kind="fault")
        return reading

    def _offsets(self, near: FloatArray, centres: FloatArray, rot: FloatArray) -> FloatArray:
        """The offsets (2,) along the hold axes, in the tool frames: ``a · Rᵀ (c − h)``, m."""
        out: FloatArray = np.einsum("gi,gji,gj->g", self.axes, rot, near - centres)
        return out

    # -- where the rim is near each gripper ----------------------------------------------
    def _cloud_near(self, pts: FloatArray, centres: FloatArray) -> tuple[FloatArray, BoolArray]:
        """Mean of the cloud points within ``cloud_radius`` of each centre (2, 3), m."""
        near = centres.copy()
        observed = np.zeros(2, dtype=bool)
        if pts.shape[0] == 0:
            return near, observed
        rad2 = self.config.cloud_radius**2
        for g in range(2):
            d = pts - centres[g]
            inside = np.einsum("ij,ij->i", d, d) < rad2
            count = int(np.count_nonzero(inside))
            if count >= self.config.min_points:
                near[g] = pts[inside].mean(axis=0)
                observed[g] = True
        return near, observed

    def _rim_near(self, x: FloatArray, centres: FloatArray) -> FloatArray:
        """Gaussian-window centroid of the tracked ring around its point nearest each
        centre (2, 3), m: a continuous function of the nodes (sliding does not matter)."""
        length = float(np.sum(np.linalg.norm(np.roll(x, -1, axis=0) - x, axis=1)))
        m = max(3, math.ceil(length / _DENSE_SPACING))
        dense = resample_ring(x, m)
        step = length / m
        sigma = self.config.rim_window
        near = np.empty((2, 3))
        idx = np.arange(m)
        for g in range(2):
            d = dense - centres[g]
            i0 = int(np.argmin(np.einsum("ij,ij->i", d, d)))
            k = np.abs(idx - i0)
            s = np.minimum(k, m - k) * step  # arc length from the nearest point
            w = np.exp(-0.5 * (s / sigma) ** 2)
            near[g] = (w @ dense) / float(np.sum(w))
        return near


def _mm(value: float) -> str:
    """A length in whole millimetres, for messages."""
    return f"{1e3 * value:.0f}"
