"""The closed bagging loop: perceive, track, plan, servo (paper Sec. IV-D, eq4, eq41–eq45).

This is the only module that knows the whole chain of DESIGN.md::

    DepthCamera.capture() -> rim_cloud -> SPRTracker.update -> x_t (n_x, 3)
    first frame: x_0 -> bagging_soi -> x†, x*;  plan_soi_path(x_0, x†, x*) -> G
    every frame: BroydenJacobian.update(Δx, Δr) -> Ĵ_t
                 controller.solve(x_t, Ĵ_t, targets) -> u_t
                 saturate(u_t) -> DualArm.step(u_t)

* :class:`BaggingTask` says what to bag (the object, the bag's rim length, the SOI
  parameters); :class:`LoopConfig` says how the loop runs (tolerances, safety limits,
  perception options).
* :class:`BaggingController` is the embeddable core: a robot stack calls
  :meth:`~BaggingController.step` from its own loop with each frame's cloud and the arms'
  poses and sends back the command it returns.
* :func:`run_bagging` is that loop over any :class:`~soibag.hardware.protocols.DualArm`
  and :class:`~soibag.hardware.protocols.DepthCamera`: it uses only ``arm.poses()``,
  ``arm.step(u)``, ``arm.stop()`` and ``camera.capture()``.
* :func:`judge_bagging` is the success test, the same for every controller and judged
  from what the camera sees (the tracked rim), never from a simulator's ground truth.
* :class:`RunRecorder` appends every step to a JSON-lines file as it happens;
  :meth:`RunRecorder.replay` rebuilds the run's :class:`BaggingReport` from that file.

Faults (a lost track, NaN in an estimate, a Jacobian, target or command of the wrong
shape, an arm or camera that raises, a camera that stops delivering frames, a plan that
fails) stop the arms and end the run with ``success=False`` and the reason: no command
computed from bad data is ever sent.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag._validate import (
    as_rng,
    check_int,
    check_points,
    check_positive,
    check_vector,
)
from soibag.broyden import BroydenJacobian, probe_jacobian
from soibag.control import ShapeController, make_controller
from soibag.ellipse_fit import BaggingSOI, bagging_soi
from soibag.errors import PlanningFailed, SoibagError
from soibag.frames import align_ring, ring_alignment, rotvec_matrices
from soibag.geometry import points_in_polygon
from soibag.hardware.protocols import DepthCamera, DualArm, RGBDFrame
from soibag.hardware.safety import SafetyLimits, saturate
from soibag.objects import BaggableObject
from soibag.perception import DEFAULT_TUBE_RADIUS, rim_cloud
from soibag.planning import PlannerConfig, SOIPlan, plan_soi_path
from soibag.scene import Scene
from soibag.spr_gmm import SPRConfig, SPRTracker

__all__ = [
    "STAGES",
    "BaggingController",
    "BaggingReport",
    "BaggingTask",
    "BaggingVerdict",
    "ControlFault",
    "LoopConfig",
    "RunRecorder",
    "encircle_placement",
    "judge_bagging",
    "keep_tools_clear",
    "points_in_polygon",
    "polygon_distance",
    "rim_penetration",
    "rim_stretch",
    "run_bagging",
    "signed_clearance",
]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Per-frame stages timed by :func:`run_bagging` (seconds each, in this order).  The
#: ``cycle`` of a frame is what the controller computes once a frame is in: perception,
#: tracking, jacobian and control; ``capture`` is the camera read and ``arm`` the time
#: ``arm.step`` took (on the simulator: the render and the plant).
STAGES: tuple[str, ...] = ("capture", "perception", "tracking", "jacobian", "control", "arm")
_CYCLE_STAGES = ("perception", "tracking", "jacobian", "control")


class ControlFault(SoibagError, RuntimeError):
    """The loop cannot compute a safe command; the arms must be stopped.

    Raised by :meth:`BaggingController.step` on bad data (a lost track, NaN, a wrong
    shape) instead of returning a command.

    Parameters
    ----------
    reason : str
        What went wrong, for the report.
    """

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True, repr=False)
class BaggingTask:
    """What to bag: the object, the bag, and the bagging SOI's parameters.

    Parameters
    ----------
    obj : BaggableObject
        The object; its bottom outline ``V`` gives the bagging SOI (eq20).
    perimeter : float
        The bag's nominal rim length ``ω``, m.
    n_x : int, optional
        Number of SOI keypoints.
    gamma : float, optional
        Lift ``γ`` of ``x*`` above ``x†`` (eq46), m.
    scene : Scene, optional
        Object and obstacles for planning; default ``Scene(obj)``.
    lambda1, lambda2, lambda3 : float, optional
        Bounds of C1–C3 of the bagging SOI (the paper's experiments: 0.85, 0.005 m,
        0.001).

    Raises
    ------
    TypeError
        ``obj`` is not a BaggableObject or ``scene`` not a Scene.
    ValueError
        A non-positive perimeter, gamma or bound, or fewer than 3 keypoints.
    """

    obj: BaggableObject
    perimeter: float
    n_x: int = 32
    gamma: float = 0.05
    scene: Scene | None = None
    lambda1: float = 0.85
    lambda2: float = 0.005
    lambda3: float = 0.001

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        if not isinstance(self.obj, BaggableObject):
            raise TypeError(f"obj must be a BaggableObject, got {type(self.obj).__name__}")
        if self.scene is not None and not isinstance(self.scene, Scene):
            raise TypeError(f"scene must be a Scene or None, got {type(self.scene).__name__}")
        object.__setattr__(self, "perimeter", check_positive(self.perimeter, "perimeter"))
        object.__setattr__(self, "n_x", check_int(self.n_x, "n_x", minimum=3))
        for name in ("gamma", "lambda1", "lambda2", "lambda3"):
            object.__setattr__(self, name, check_positive(getattr(self, name), name))

    @property
    def planning_scene(self) -> Scene:
        """The scene the planner avoids: ``scene``, or ``Scene(obj)``."""
        return self.scene if self.scene is not None else Scene(self.obj)


@dataclass(frozen=True, repr=False)
class LoopConfig:
    """How the closed loop runs (lengths in metres, one control period per step).

    Parameters
    ----------
    limits : SafetyLimits, optional
        Saturation of every command (``hardware.safety.saturate``); default 1 cm and
        0.05 rad per step for each arm, and the grasps at most ``0.45 ω`` apart (a rim
        torn apart at ``ω/2``, less the spread of real bags' lengths).
    waypoint_tol : float, optional
        The path index advances past a waypoint once the tracked rim's mean keypoint
        distance to it is below this.
    lookahead : int, optional
        The index also jumps to the nearest of the next ``lookahead`` waypoints (the rim
        may pass a waypoint without matching it within ``waypoint_tol``).
    replan_distance : float, optional
        Re-plan from the tracked rim when its mean keypoint distance to every remaining
        waypoint exceeds this.
    max_replans : int, optional
        More re-plans than this end the run (a fault).
    goal_tol : float, optional
        At the last waypoint, the run ends once the mean keypoint distance to ``x*`` is
        below this.
    stall_steps : int, optional
        ... or once it has not improved by ``stall_improvement`` for this many steps
        (the rim cannot match ``x*`` better); also the number of consecutive frames
        without a new camera stamp after which the camera counts as stopped, and the
        steps without progress along ``G`` (neither the index advanced nor the distance
        to the current waypoint improved by ``stall_improvement``) after which that
        waypoint is skipped.
    stall_improvement : float, optional
        See ``stall_steps``.
    penetration_tol : float, optional
        A tracked keypoint deeper than this inside the object counts as the rim having
        entered it (tracking noise is a few mm).
    tool_clearance : float, optional
        Least distance, m, each arm's tool point keeps from the object and the scene's
        obstacles (the gripper's own size about its tool point).  The part of a command
        that would bring a tool point closer is taken out, its slide along the surface
        kept; a tool point already closer may only move away (see
        :meth:`BaggingController.step`).
    held_points : array_like of shape (2, k, 3), or None, optional
        The points of the rim each gripper holds (left, then right), in its tool frame at
        zero rotation, m: the part of the bag the gripper carries rigidly (a real
        gripper holds the rim some way from its tool point).  They are kept
        ``tool_clearance`` from the object and the obstacles like the tool points
        (:func:`keep_tools_clear`).  ``None``: the tool points only.  The tracked rim is
        no substitute: next to a gripper it is partly hidden, and its keypoints were seen
        1–2 cm from the rim actually held.
    max_stretch : float, optional
        Largest rim stretch ``L/ω − 1`` of the tracked polygon allowed at any step
        (see :func:`rim_stretch` and :func:`judge_bagging`).
    path_step : float, optional
        Spacing, m (mean keypoint distance), of the targets a path-following controller
        gets along ``G`` (:func:`paced_targets`): what one command should move the rim.
        Keep it below what one command can (the MPC's default ``u_max`` is 5 mm per
        axis): a path that runs ahead of the commands' bound is chased with the other
        degrees of freedom.
    encircle_fraction : float or None, optional
        The rim may rise past the pre-bagging stage's end ``x†`` (the object's bottom
        plane) only once its horizontal projection encircles the bottom outline with
        every vertex inside it by at least this fraction of the clearance ``x†`` itself
        leaves (judged from the tracked rim); once open, the gate closes again only when
        a vertex is outside the rim (hysteresis: no limit cycle on its boundary).  Until
        then it is held below the object:
        waypoints are not followed past the height where the rim's highest point (its
        tracked spread above its mean height) would come within ``encircle_clearance``
        of the bottom, and there its target is ``x†`` lowered to that height; above that
        height the rim rises vertically into ``x†`` (every pre-bagging waypoint of ``G``
        whose mean height lies above it is ``x†`` lowered to that waypoint's height: the
        planned approach from an off-centre start is oblique and would pull the rim
        sideways out of the clearance it was released with).  A rim that
        stops improving there for ``stall_steps`` steps gets that target shifted
        horizontally so its centroid is where the rim's own tracked shape would clear the
        outline most (:func:`encircle_placement`; the rest of ``G`` is shifted by the
        same offset), and one that stops improving on that for ``2 · stall_steps`` steps
        ends the run.
        ``None`` turns the gate off.
    encircle_clearance : float, optional
        See ``encircle_fraction``.
    max_reprobes : int, optional
        Times in a run the Jacobian estimate may be re-learned by probing
        (:func:`~soibag.broyden.probe_jacobian` again, from the current pose) when it has
        stopped predicting the plant; see ``min_agreement``.  ``0`` never re-probes.
    min_agreement : float, optional
        The model check, a trust-region ratio: over the last ``stall_steps`` commands,
        the improvement of the mean keypoint distance to each command's own target that
        the rim actually made, over the improvement ``Ĵ u`` predicted.  When the
        prediction adds up to more than ``waypoint_tol`` (less is tracking noise) and the
        ratio is below this, the estimate is re-probed.  A rim deforms very differently
        slack and near taut, and the Broyden update (eq41), correcting one direction a
        step, can keep promising progress in a direction that makes none or goes back
        (a run has been seen pulling the grasps to their distance limit while the rim
        narrowed away from ``x†``).
    enclose_margin : float, optional
        The success test's margin (:func:`judge_bagging`): at the end every vertex of the
        outline must be this far inside the tracked rim, m.  The tracked ring has been
        seen lying ~5 mm outside the true rim around a box (mean node error 7 mm), so a
        camera-side "enclosed" needs the tracker's error to spare.  A rim at the goal
        (stalled, or within ``goal_tol``) with every vertex inside but one by less than
        this is re-centred: its goal becomes its own tracked shape moved by the shift and
        turn of :func:`encircle_placement`, when that gains ``stall_improvement``; at
        most twice a run (a search that finds no such gain is not repeated for
        ``stall_steps`` frames: it costs milliseconds).
    max_extra_lift, lift_step : float, optional
        A held rim sags between the grasps, so matching ``x*`` on average can leave its
        lowest point below ``γ/2``: when the rim has stalled at the goal (or is within
        ``goal_tol`` of it) and :func:`judge_bagging` fails only for that, the goal is
        raised by ``lift_step``, up to ``max_extra_lift`` in all.
    clearance_margin : float, optional
        The loop stops at the goal once the rim's lowest point is this much above the
        ``γ/2`` of the success test (the estimate carries a few mm of noise).
    probe_translation, probe_rotation : float, optional
        Sizes of the probing motions of :func:`~soibag.broyden.probe_jacobian`, m and rad.
    broyden_gain : float, optional
        Gain ``ε`` of eq41.
    broyden_min_step : float, optional
        Skip the update when the measured pose change ``‖Δr‖`` is below this (m and rad
        alike): a motion smaller than the tracking noise teaches the estimate only noise.
    depth_offset : float, optional
        ``rim_cloud``'s push along the viewing ray, m (``π r / 4`` for a rim of tube
        radius ``r``; default for :data:`soibag.perception.DEFAULT_TUBE_RADIUS`).
    realign_targets : bool, optional
        Before each solve, shift the targets' keypoint indices cyclically to the shift
        that best matches the tracked rim (the tracker's nodes slide along the rim over
        a run, one node spacing is ``ω/n_x``).
    planner : str, optional
        ``plan_soi_path``'s planner.
    planner_config : PlannerConfig, optional
        ``plan_soi_path``'s settings.
    tracker_config : SPRConfig, optional
        The rim tracker's settings (:class:`~soibag.spr_gmm.SPRTracker`).
    """

    limits: SafetyLimits | None = None
    waypoint_tol: float = 0.01
    lookahead: int = 5
    replan_distance: float = 0.08
    max_replans: int = 3
    goal_tol: float = 0.008
    stall_steps: int = 15
    stall_improvement: float = 0.001
    penetration_tol: float = 0.005
    tool_clearance: float = 0.01
    held_points: ArrayLike | None = None
    max_stretch: float = 0.10
    path_step: float = 0.004
    encircle_fraction: float | None = 0.1
    encircle_clearance: float = 0.01
    max_reprobes: int = 3
    min_agreement: float = 0.25
    enclose_margin: float = 0.003
    max_extra_lift: float = 0.05
    clearance_margin: float = 0.005
    lift_step: float = 0.01
    probe_translation: float = 0.005
    probe_rotation: float = 0.03
    broyden_gain: float = 0.5
    broyden_min_step: float = 0.002
    depth_offset: float = math.pi * DEFAULT_TUBE_RADIUS / 4.0
    realign_targets: bool = True
    planner: str = "cbirrt"
    planner_config: PlannerConfig = field(default_factory=PlannerConfig)
    tracker_config: SPRConfig = field(default_factory=SPRConfig)

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        if self.limits is not None and not isinstance(self.limits, SafetyLimits):
            raise TypeError(f"limits must be a SafetyLimits, got {type(self.limits).__name__}")
        if not isinstance(self.planner_config, PlannerConfig):
            raise TypeError(
                f"planner_config must be a PlannerConfig, got {type(self.planner_config).__name__}"
            )
        if self.held_points is not None:
            h = np.asarray(self.held_points, dtype=np.float64)
            if h.ndim != 3 or h.shape[0] != 2 or h.shape[1] < 1 or h.shape[2] != 3:
                raise ValueError(f"held_points must have shape (2, k, 3), got {h.shape}")
            if not np.all(np.isfinite(h)):
                raise ValueError("held_points must be finite")
            object.__setattr__(
                self, "held_points", tuple(tuple(tuple(map(float, q)) for q in g) for g in h)
            )
        if not isinstance(self.tracker_config, SPRConfig):
            raise TypeError(
                f"tracker_config must be an SPRConfig, got {type(self.tracker_config).__name__}"
            )
        for name in (
            "waypoint_tol",
            "path_step",
            "replan_distance",
            "goal_tol",
            "stall_improvement",
            "penetration_tol",
            "tool_clearance",
            "max_stretch",
            "min_agreement",
            "lift_step",
            "clearance_margin",
            "encircle_clearance",
            "probe_translation",
            "probe_rotation",
            "broyden_min_step",
        ):
            object.__setattr__(self, name, check_positive(getattr(self, name), name))
        if self.encircle_fraction is not None:
            frac = check_positive(self.encircle_fraction, "encircle_fraction", allow_zero=True)
            if frac >= 1.0:
                raise ValueError(f"encircle_fraction must be in [0, 1), got {frac}")
            object.__setattr__(self, "encircle_fraction", frac)
        object.__setattr__(
            self,
            "max_extra_lift",
            check_positive(self.max_extra_lift, "max_extra_lift", allow_zero=True),
        )
        object.__setattr__(
            self, "depth_offset", check_positive(self.depth_offset, "depth_offset", allow_zero=True)
        )
        object.__setattr__(
            self,
            "enclose_margin",
            check_positive(self.enclose_margin, "enclose_margin", allow_zero=True),
        )
        gain = check_positive(self.broyden_gain, "broyden_gain")
        if gain > 1.0:
            raise ValueError(f"broyden_gain must be in (0, 1], got {gain}")
        for name in ("lookahead", "stall_steps"):
            object.__setattr__(self, name, check_int(getattr(self, name), name, minimum=1))
        for name in ("max_replans", "max_reprobes"):
            object.__setattr__(self, name, check_int(getattr(self, name), name, minimum=0))


# ---------------------------------------------------------------------------- success


def polygon_distance(points: ArrayLike, polygon: ArrayLike) -> float:
    """Smallest distance from 2-D points to the edges of a closed polygon.

    Parameters
    ----------
    points : array_like, shape (N, 2)
        Query points.
    polygon : array_like, shape (M, 2)
        Polygon vertices in order (closed implicitly).

    Returns
    -------
    float
        ``min_i min_e dist(p_i, e)`` over the polygon's edges ``e`` (same units).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    a = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    b = np.roll(a, -1, axis=0)
    ab = b - a
    den = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
    t = np.clip(np.einsum("nmk,mk->nm", p[:, None] - a[None], ab) / den, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return float(np.sqrt(np.min(np.sum((p[:, None] - closest) ** 2, axis=2))))


def signed_clearance(points: ArrayLike, polygon: ArrayLike) -> float:
    """Smallest signed distance of 2-D points inside a closed polygon.

    Parameters
    ----------
    points : array_like, shape (N, 2)
        Query points (the object's bottom outline), m.
    polygon : array_like, shape (M, 2)
        Polygon vertices in order (the rim's horizontal projection), M ≥ 3, m.

    Returns
    -------
    float
        ``min_i s_i`` with ``s_i`` the distance of point ``i`` to the polygon's edges,
        positive inside and negative outside, m.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    inside = points_in_polygon(p, polygon)
    a = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    ab = np.roll(a, -1, axis=0) - a
    den = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
    t = np.clip(np.einsum("nmk,mk->nm", p[:, None] - a[None], ab) / den, 0.0, 1.0)
    d2 = np.sum((p[:, None] - (a[None] + t[..., None] * ab[None])) ** 2, axis=2)
    d = np.sqrt(np.min(d2, axis=1))  # each point's distance to the edges
    return float(np.min(np.where(inside, d, -d)))


def encircle_placement(
    ring: ArrayLike,
    outline: ArrayLike,
    *,
    max_shift: float = 0.05,
    max_angle: float = 0.5,
    tol: float = 5e-4,
    max_iter: int = 200,
) -> tuple[FloatArray, float, float]:
    """The planar rigid motion of a rim that best encircles an outline (most clearance).

    Pattern search over a horizontal shift ``t`` and a rotation ``θ`` about the ring's
    centroid ``c`` of ``max_θ,t  signed_clearance(outline, R(θ)(ring − c) + c + t)``: where
    the rim, keeping the shape it actually holds, would leave the outline's vertices
    farthest inside it.  The held rim cannot take every shape (two grasps leave it a
    lens, not ``x†``'s ellipse), and centring that lens on the outline's centroid — what a
    least-squares match to a centred ``x†`` does — can leave a pointed outline's vertex on
    the rim.

    Parameters
    ----------
    ring : array_like, shape (n_x, 2)
        The rim's horizontal projection, m.
    outline : array_like, shape (m, 2)
        The object's bottom vertices, m.
    max_shift : float, optional
        Largest shift per axis, m.
    max_angle : float, optional
        Largest rotation, rad.
    tol : float, optional
        The search stops when its step is below this (m; rad scaled by 0.1 m).
    max_iter : int, optional
        Iteration budget.

    Returns
    -------
    shift : ndarray, shape (2,)
        ``t``, m.
    angle : float
        ``θ``, rad.
    clearance : float
        The signed clearance there, m (never less than at ``t = 0, θ = 0``).
    """
    x = np.asarray(ring, dtype=np.float64)
    v = np.asarray(outline, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2 or x.shape[0] < 3 or not np.all(np.isfinite(x)):
        raise ValueError(f"ring must be finite with shape (n_x, 2), n_x >= 3, got {x.shape}")
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 1 or not np.all(np.isfinite(v)):
        raise ValueError(f"outline must be finite with shape (m, 2), got {v.shape}")
    max_shift = check_positive(max_shift, "max_shift")
    max_angle = check_positive(max_angle, "max_angle", allow_zero=True)
    tol = check_positive(tol, "tol")
    max_iter = check_int(max_iter, "max_iter", minimum=1)
    c = x.mean(axis=0)
    scale = np.array([1.0, 1.0, 0.1])  # a rotation step of 0.1 rad moves the rim ~1 cm
    lim = np.array([max_shift, max_shift, max_angle])

    def value(q: FloatArray) -> float:
        cs, sn = math.cos(q[2]), math.sin(q[2])
        rot = np.array([[cs, -sn], [sn, cs]])
        return signed_clearance(v, (x - c) @ rot.T + c + q[:2])

    q = np.zeros(3)
    best = value(q)
    step = 0.02
    for _ in range(max_iter):
        if step < tol:
            break
        moved = False
        for axis in range(3):
            if lim[axis] == 0.0:
                continue
            for sign in (1.0, -1.0):
                trial = q.copy()
                trial[axis] = np.clip(
                    trial[axis] + sign * step / scale[axis], -lim[axis], lim[axis]
                )
                val = value(trial)
                if val > best + 1e-12:
                    q, best, moved = trial, val, True
        if not moved:
            step *= 0.5
    return q[:2].copy(), float(q[2]), best


def rim_penetration(rim: ArrayLike, obj: BaggableObject) -> float:
    """How deep the rim's deepest keypoint lies inside the object, m (0 when outside).

    Parameters
    ----------
    rim : array_like, shape (n_x, 3)
        Rim keypoints, m.
    obj : BaggableObject
        The object (its signed distance, positive outside).

    Returns
    -------
    float
        ``max(0, −min_i d(x_i))``.
    """
    d = obj.signed_distance(rim)
    return float(max(0.0, -float(np.min(d)))) if d.size else 0.0


def rim_stretch(rim: ArrayLike, perimeter: float) -> float:
    """Stretch ``L/ω − 1`` of the rim polygon, where ``L`` is its closed length.

    Parameters
    ----------
    rim : array_like, shape (n_x, 3)
        Rim keypoints in ring order, m.
    perimeter : float
        The rim's rest length ``ω``, m.

    Returns
    -------
    float
        Positive when the polygon is longer than the rim's rest length.  A polygon of
        ``n_x`` chords of a circle is ``n_x·sin(π/n_x)/π`` of its length (−0.6 % for 32)
        and a partly hidden rim reads short, so only a positive value says anything.
    """
    x = np.asarray(rim, dtype=np.float64)
    length = float(np.sum(np.linalg.norm(np.roll(x, -1, axis=0) - x, axis=1)))
    return length / check_positive(perimeter, "perimeter") - 1.0


@dataclass(frozen=True, repr=False)
class BaggingVerdict:
    """The success test of one run (item 6 of issue 9), from the tracked rim.

    Attributes
    ----------
    success : bool
        All four criteria hold.
    enclosed : bool
        Every vertex of the object's bottom outline lies inside the rim polygon seen in
        the horizontal plane.
    clearance : float
        Height of the rim's lowest keypoint above the object's bottom, m; must be at
        least ``γ/2``.
    penetration : float
        Deepest any tracked keypoint was inside the object over the run, m; must be at
        most the tolerance.
    stretch : float
        Largest rim stretch over the run (:func:`rim_stretch`); must be at most the limit.
    reason : str
        ``"bagged"``, or the first criterion that failed.
    """

    success: bool
    enclosed: bool
    clearance: float
    penetration: float
    stretch: float
    reason: str

    __repr__ = summary_repr


def judge_bagging(
    rim: ArrayLike,
    bottom_vertices: ArrayLike,
    *,
    gamma: float,
    penetration: float = 0.0,
    stretch: float = 0.0,
    penetration_tol: float = 0.005,
    max_stretch: float = 0.10,
    enclose_margin: float = 0.0,
) -> BaggingVerdict:
    """Whether the bag ends around the object (the success test, issue 9 item 6).

    Parameters
    ----------
    rim : array_like, shape (n_x, 3)
        The final tracked rim, m (world frame, ``z`` up).
    bottom_vertices : array_like, shape (n_v, 3)
        The object's bottom outline ``V``, m (``BaggableObject.bottom_vertices``).
    gamma : float
        The task's lift ``γ``, m: the rim's lowest point must be ``γ/2`` above the
        bottom.
    penetration : float, optional
        The deepest a tracked keypoint was inside the object during the run, m
        (:func:`rim_penetration` at each step).
    stretch : float, optional
        The largest rim stretch during the run (:func:`rim_stretch` at each step).
    penetration_tol : float, optional
        Allowed penetration, m (tracking noise).
    max_stretch : float, optional
        Allowed stretch of the tracked polygon (10 %).  A gross check of tearing only: the
        tracked polygon's length is known to several per cent (its chords, a bag's ±2 %
        spread, and an SPR ring that spreads its nodes along the tube has been seen
        reading 8 % long on a rim whose true strain was 1e-4).
    enclose_margin : float, optional
        Every vertex must lie at least this far inside the rim polygon, m (0: inside at
        all).  A rim judged from a tracker should ask for the tracker's error: a tracked
        ring a few mm outside the true rim encloses a vertex the true rim does not.

    Returns
    -------
    BaggingVerdict
    """
    x = np.asarray(rim, dtype=np.float64)
    v = np.asarray(bottom_vertices, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 3:
        raise ValueError(f"rim must have shape (n_x, 3) with n_x >= 3, got {x.shape}")
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 1:
        raise ValueError(f"bottom_vertices must have shape (n_v, 3), got {v.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(v))):
        raise ValueError("rim and bottom_vertices must be finite")
    g = check_positive(gamma, "gamma")
    margin = check_positive(enclose_margin, "enclose_margin", allow_zero=True)
    enclosed = bool(np.all(points_in_polygon(v[:, :2], x[:, :2])))
    if enclosed and margin > 0.0:
        enclosed = signed_clearance(v[:, :2], x[:, :2]) >= margin
    clearance = float(np.min(x[:, 2]) - np.min(v[:, 2]))
    checks = (
        (
            enclosed,
            "the rim does not enclose the object's bottom outline"
            + (f" by {margin * 1e3:.0f} mm" if margin > 0.0 else ""),
        ),
        (
            clearance >= 0.5 * g,
            f"the rim's lowest point is {clearance * 100:.1f} cm above the "
            f"bottom (needs {50 * g:.1f} cm)",
        ),
        (
            penetration <= penetration_tol,
            f"the rim entered the object ({penetration * 1e3:.1f} mm)",
        ),
        (stretch <= max_stretch, f"the rim stretched by {stretch * 100:.1f} %"),
    )
    failed = [msg for ok, msg in checks if not ok]
    return BaggingVerdict(
        success=not failed,
        enclosed=enclosed,
        clearance=clearance,
        penetration=float(penetration),
        stretch=float(stretch),
        reason=failed[0] if failed else "bagged",
    )


# ---------------------------------------------------------------------------- controller


def _mean_distance(x: FloatArray, g: FloatArray) -> FloatArray:
    """Mean keypoint distance of ``x`` (n, 3) to each of ``g`` (K, n, 3): (K,)."""
    out: FloatArray = np.linalg.norm(g - x[None], axis=2).mean(axis=1)
    return out


def _keep_grasp_distance(u: FloatArray, r: FloatArray, d_max: float) -> FloatArray:
    """Take out of ``u`` the part that would pull the grasps past ``d_max`` apart.

    ``saturate`` scales *both* translations down until the distance limit holds, which at
    the limit stops the arms altogether (a raise included).  Here only the relative motion
    along the grasp axis is reduced (split equally between the arms), just enough that the
    new distance is ``d_max`` less 0.1 mm; the rest of the motion is kept.
    """
    d = r[6:9] - r[0:3]
    nd = float(np.linalg.norm(d))
    rel = u[6:9] - u[0:3]
    if nd <= 0.0 or float(np.linalg.norm(d + rel)) <= d_max:
        return u
    n = d / nd
    along = float(rel @ n)
    perp = rel - along * n
    room = d_max - 1e-4
    allowed = math.sqrt(max(room * room - float(perp @ perp), 0.0)) - nd
    if along <= allowed:
        return u
    out = u.copy()
    shift = (along - allowed) * n
    out[6:9] -= 0.5 * shift
    out[0:3] += 0.5 * shift
    return out


def keep_tools_clear(
    u: ArrayLike,
    poses: ArrayLike,
    surface: Callable[[FloatArray], tuple[FloatArray, FloatArray]],
    clearance: float,
    *,
    held: ArrayLike | None = None,
) -> FloatArray:
    """Take out of ``u`` the motion that would bring a gripper within ``clearance``.

    Each arm's guarded points are its tool point and, with ``held``, the points of the
    rim it holds, carried rigidly with the gripper: a command moves a point ``q`` of arm
    ``g`` to ``p_g + Δp_g + R(φ_g + Δφ_g) R(φ_g)ᵀ (q − p_g)`` (the pose update of eq4,
    rotation vectors added).  For each point that would end closer than
    ``f = min(clearance, d0)`` to the nearest obstacle (``d0`` its distance now), the
    inward part of its displacement along the outward normal ``n0`` at its current point
    is cut to ``d0 − f`` by changing the arm's translation along ``n0`` (its slide along
    the surface and its rotation are kept).  For a convex obstacle (the catalogue's
    objects, boxes) the supporting plane at the nearest point bounds the distance from
    below, so the point ends at least ``f`` away; should a point still come closer (a
    non-convex obstacle, two points of one arm pulling different ways), that arm stands
    still — its translation, and with ``held`` its rotation too — which keeps every
    ``d0``.

    Parameters
    ----------
    u : array_like, shape (12,)
        Command ``[Δp_L, Δφ_L, Δp_R, Δφ_R]`` (eq4), m and rad.
    poses : array_like, shape (12,)
        Current pose ``r``; the tool points are ``r[0:3]`` and ``r[6:9]``, m.
    surface : callable
        ``surface(points (m, 3)) -> (distance (m,), outward unit normal (m, 3))`` to the
        nearest obstacle, m (for example :meth:`soibag.scene.Scene.signed_distance_and_normal`).
    clearance : float
        Least distance to keep, m (>= 0).
    held : array_like, shape (2, k, 3) or (2, 3), optional
        The rim points each gripper holds (left, then right), in the world now, m
        (:attr:`LoopConfig.held_points` carried to the pose).  ``None`` guards the tool
        points only.

    Returns
    -------
    ndarray, shape (12,)
        The command with the offending inward motion removed (a new array).

    Raises
    ------
    ValueError
        ``u`` or ``poses`` not 12 finite numbers, ``held`` not finite of shape (2, k, 3)
        or (2, 3), a negative ``clearance``, or a ``surface`` that returns the wrong
        shapes or NaN.
    """
    du = check_vector(u, "u", 12).copy()
    r = check_vector(poses, "poses", 12)
    clearance = check_positive(clearance, "clearance", allow_zero=True)
    tools = np.stack([r[0:3], r[6:9]])
    if held is None:
        pts0, arm = tools, np.array([0, 1])
    else:
        h = np.asarray(held, dtype=np.float64)
        if h.ndim == 2:
            h = h[:, None, :]
        if h.ndim != 3 or h.shape[0] != 2 or h.shape[2] != 3 or not np.all(np.isfinite(h)):
            raise ValueError(f"held must be finite with shape (2, 3) or (2, k, 3), got {h.shape}")
        k = h.shape[1]
        pts0 = np.concatenate([tools, h.reshape(-1, 3)])
        arm = np.concatenate([[0, 1], np.repeat([0, 1], k)])
    lever = pts0 - tools[arm]  # (zero for the tool points)
    m = pts0.shape[0]

    def query(pts: FloatArray) -> tuple[FloatArray, FloatArray]:
        d, n = surface(pts)
        d_arr, n_arr = np.asarray(d, dtype=np.float64), np.asarray(n, dtype=np.float64)
        if d_arr.shape != (m,) or n_arr.shape != (m, 3):
            raise ValueError(
                f"surface must return shapes ({m},), ({m}, 3), got {d_arr.shape}, {n_arr.shape}"
            )
        if not (np.all(np.isfinite(d_arr)) and np.all(np.isfinite(n_arr))):
            raise ValueError("surface returned a non-finite distance or normal")
        return d_arr, n_arr

    # a held point turns with its gripper exactly as the pose does (r_t = r_{t-1} + u_t,
    # rotation vectors added); the turn is never cut, so its share of the motion is fixed
    turned = np.zeros_like(pts0)
    if held is not None:
        phi = np.stack([r[3:6], r[9:12]])
        r_old = rotvec_matrices(phi)
        r_new = rotvec_matrices(phi + np.stack([du[3:6], du[9:12]]))
        body = np.einsum("kji,kj->ki", r_old[arm], lever)  # R_oldᵀ (q − p)
        turned = np.einsum("kij,kj->ki", r_new[arm], body) - lever

    def moved(cmd: FloatArray) -> FloatArray:
        step = np.stack([cmd[0:3], cmd[6:9]])
        out: FloatArray = pts0 + step[arm] + turned
        return out

    d_new, _ = query(moved(du))
    if bool(np.all(d_new >= clearance)):
        return du
    d0, n0 = query(pts0)
    floor = np.minimum(clearance, d0)
    disp = moved(du) - pts0
    for k in np.nonzero(d_new < floor)[0]:
        # the inward normal component may use only the room d0 − floor
        inward = float(disp[k] @ n0[k])
        cut = min(0.0, inward + float(d0[k] - floor[k]))
        g = int(arm[k])
        du[6 * g : 6 * g + 3] -= cut * n0[k]
        disp = moved(du) - pts0
    d_cut, _ = query(moved(du))
    # stand still instead (the rotation too when it carries a held point)
    span = 3 if held is None else 6
    for g in np.unique(arm[d_cut < floor - 1e-12]):
        du[6 * int(g) : 6 * int(g) + span] = 0.0
    return du


def paced_targets(path: ArrayLike, x: ArrayLike, step: float, horizon: int) -> FloatArray:
    """The next ``horizon`` targets along a path of rim shapes, ``step`` apart.

    The path is the polyline through its shapes, each segment interpolated keypoint by
    keypoint, its length measured as the mean keypoint distance.  The targets start from
    the rim's place on the path (the point of the polyline nearest ``x`` in the sum of
    squared keypoint distances) and lie ``step, 2 step, …`` further along; past the end
    they are the last shape.  A path whose shapes lie further apart than a command can
    move the rim asks for more than the bounded commands can give at every step of the
    horizon, and the controller then spends its other degrees of freedom on the deficit
    (a rim raised no faster than its bound is also stretched to lift its sagging parts).

    Parameters
    ----------
    path : array_like, shape (K, n_x, 3)
        Rim shapes in order, m (``K >= 1``); the controller passes ``G`` from the
        waypoint before the current one (a rim that lags the current waypoint is paced
        from where it is) to the end, or to the gate's cap.
    x : array_like, shape (n_x, 3)
        The tracked rim, m.
    step : float
        Spacing of the targets along the path, m (mean keypoint distance, > 0).
    horizon : int
        Number of targets (>= 1).

    Returns
    -------
    ndarray, shape (horizon, n_x, 3)
        The targets, m.

    Raises
    ------
    ValueError
        Bad shapes, non-finite values, a non-positive ``step`` or ``horizon``.
    """
    P = np.asarray(path, dtype=np.float64)
    if P.ndim != 3 or P.shape[0] < 1 or P.shape[2] != 3:
        raise ValueError(f"path must have shape (K, n_x, 3) with K >= 1, got {P.shape}")
    xr = check_points(x, "x")
    if xr.shape != P.shape[1:]:
        raise ValueError(f"x must have shape {P.shape[1:]}, got {xr.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("path holds NaN or infinite values")
    step = check_positive(step, "step")
    horizon = check_int(horizon, "horizon", minimum=1)
    return _paced_targets(P, xr, step, horizon)


def _paced_targets(P: FloatArray, xr: FloatArray, step: float, horizon: int) -> FloatArray:
    """:func:`paced_targets` on checked arrays (the controller's own, every frame)."""
    if P.shape[0] == 1:
        return np.repeat(P, horizon, axis=0)
    seg = np.diff(P, axis=0)  # (K-1, n, 3)
    length = np.linalg.norm(seg, axis=2).mean(axis=1)  # (K-1,)
    s_end = np.concatenate([[0.0], np.cumsum(length)])
    # the nearest point of each segment to x, then the nearest of those
    D = seg.reshape(seg.shape[0], -1)
    R = (xr[None] - P[:-1]).reshape(seg.shape[0], -1)
    nn = np.einsum("ij,ij->i", D, D)
    t = np.clip(np.einsum("ij,ij->i", R, D) / np.where(nn > 0.0, nn, 1.0), 0.0, 1.0)
    gap = np.einsum("ij,ij->i", R, R) - 2.0 * t * np.einsum("ij,ij->i", R, D) + t * t * nn
    i0 = int(np.argmin(gap))
    s = np.minimum(s_end[i0] + t[i0] * length[i0] + step * np.arange(1, horizon + 1), s_end[-1])
    j = np.clip(np.searchsorted(s_end, s, side="right") - 1, 0, P.shape[0] - 2)
    frac = np.where(length[j] > 0.0, (s - s_end[j]) / np.where(length[j] > 0, length[j], 1.0), 1.0)
    out: FloatArray = P[j] + np.clip(frac, 0.0, 1.0)[:, None, None] * seg[j]
    return out


def _horizon(ctrl: object) -> int:
    for holder in (ctrl, getattr(ctrl, "config", None)):
        h = getattr(holder, "horizon", None)
        if isinstance(h, int) and h >= 1:
            return h
    return 1


class BaggingController:
    """The embeddable core of the bagging loop: one command per frame.

    A robot stack drives it from its own loop::

        bc = BaggingController(task)
        bc.set_jacobian(probe_jacobian(arm, observe, limits=bc.limits))  # or any estimate
        while not bc.finished:
            u = bc.step(cloud, arm.poses())              # raises ControlFault on bad data
            if bc.wants_probe:                           # the estimate stopped predicting
                bc.offer_jacobian(probe_jacobian(arm, observe, limits=bc.limits))
                continue                                 # u came from the old estimate
            arm.step(u)

    Parameters
    ----------
    task : BaggingTask
        What to bag.
    controller : str or ShapeController, optional
        A name of the controller registry (``"mpc"``, ``"ibvs"``, ``"ssvs"`` or one
        registered with :func:`soibag.control.register_controller`), or an object with
        ``solve(x, J, targets) -> MPCSolution``.
    config : LoopConfig, optional
        Tolerances, limits, perception options.
    controller_options : mapping, optional
        Keyword arguments of ``make_controller`` (for a registry name).
    rng : numpy.random.Generator or int or None, optional
        Random source of the planner.

    Notes
    -----
    Targets.  A controller with a ``horizon`` ``h`` (its own or its ``config``'s) gets
    the next ``h`` waypoints of ``G`` after the current one (the last repeated past the
    end): it follows the path.  A controller whose ``follows_path`` attribute is False
    (the one-step servo baselines) gets the static targets of its stage instead: ``x†``
    until the rim is within ``waypoint_tol`` of it or stops improving, then ``x*``.

    Model check.  Each step compares the progress the last command's ``Ĵ u`` predicted
    with the progress the rim made (``LoopConfig.min_agreement``); when the estimate
    has kept promising progress that did not come, :attr:`wants_probe` is set (at most
    ``LoopConfig.max_reprobes`` times, counted in ``n_reprobes``) and the caller should
    re-probe and pass the result to :meth:`offer_jacobian` (which takes it only if it
    explains the recent measured motions better) or :meth:`set_jacobian`; both clear it.
    """

    def __init__(
        self,
        task: BaggingTask,
        *,
        controller: str | ShapeController = "mpc",
        config: LoopConfig | None = None,
        controller_options: Mapping[str, Any] | None = None,
        rng: np.random.Generator | int | None = None,
    ) -> None:
        if not isinstance(task, BaggingTask):
            raise TypeError(f"task must be a BaggingTask, got {type(task).__name__}")
        cfg = LoopConfig() if config is None else config
        if not isinstance(cfg, LoopConfig):
            raise TypeError(f"config must be a LoopConfig, got {type(cfg).__name__}")
        self.task = task
        self.config = cfg
        self.limits = (
            cfg.limits
            if cfg.limits is not None
            else SafetyLimits(
                max_translation_step=0.01,
                max_rotation_step=0.05,
                max_grasp_distance=0.45 * task.perimeter,
            )
        )
        if isinstance(controller, str):
            self.controller_name = controller
            self.controller: ShapeController = make_controller(
                controller, task.n_x, **dict(controller_options or {})
            )
        else:
            if not callable(getattr(controller, "solve", None)):
                raise TypeError("controller must be a registry name or have a solve() method")
            self.controller_name = type(controller).__name__
            self.controller = controller
        self.horizon = _horizon(self.controller)
        self.follows_path = bool(getattr(self.controller, "follows_path", True))
        self._rng = as_rng(rng)
        self.tracker = SPRTracker(
            task.n_x, self.config.tracker_config, perimeter=task.perimeter
        )
        self.jacobian: BroydenJacobian | None = None
        self.soi: BaggingSOI | None = None
        self.plan_result: SOIPlan | None = None
        self.index = 0
        self.stage = 0  # static-target controllers: 0 → x†, 1 → x*
        self.n_replans = 0
        self.error = math.inf
        self.goal_error = math.inf
        self.last_timings: dict[str, float] = {}
        self.estimate: FloatArray | None = None
        self.last_status = ""
        self.lift = 0.0
        self.verdict: BaggingVerdict | None = None
        self.max_penetration = 0.0
        self.max_stretch = -math.inf
        self._bottom = task.obj.bottom_vertices()
        # what the tool points keep clear of: the task's object and the scene's boxes
        self._held_offsets = (
            None if cfg.held_points is None else np.asarray(cfg.held_points, dtype=np.float64)
        )
        k_held = 0 if self._held_offsets is None else self._held_offsets.shape[1]
        self._guarded_arm = np.concatenate([[0, 1], np.repeat([0, 1], k_held)]).astype(np.intp)
        self._tool_surface = Scene(
            task.obj, obstacles=() if task.scene is None else task.scene.obstacles
        ).signed_distance_and_normal
        self._x_prev: FloatArray | None = None
        self._r_prev: FloatArray | None = None
        self._best = math.inf
        self._since_best = 0
        self._quiet = 0
        self._gate_best = math.inf
        self._gate_since = 0
        self._placing = False
        self._offset = np.zeros(3)  # horizontal shift of G once the rim was placed, m
        self.encircles = False
        self._centred: tuple[FloatArray, float] | None = None  # (goal, lift then)
        # progress along G: the index and best distance to its waypoint, steps without
        self._path_index, self._path_best, self._path_since = -1, math.inf, 0
        self.n_skips = 0
        self._n_centred = 0
        self._centre_wait = 0  # frames before the next re-centring search
        self.wants_probe = False
        self.n_reprobes = 0
        # per step: (error the model predicted after the command, the error it started
        # from, the target it was measured against); then the window of (predicted,
        # realised) improvements
        self._pending: tuple[float, float, FloatArray] | None = None
        self._agreement: list[tuple[float, float]] = []
        # the last stall_steps measured motions (Δx flat, Δr) between commands: the
        # evidence a re-probed estimate must explain better than the current one
        self._motions: list[tuple[FloatArray, FloatArray]] = []

    # -- set-up --------------------------------------------------------------------------
    def observe(self, cloud: ArrayLike) -> FloatArray:
        """Track the rim in one cloud and return the estimate, shape (n_x, 3), m.

        Parameters
        ----------
        cloud : array_like, shape (N, 3)
            One frame's rim points (``rim_cloud``), m.

        Raises
        ------
        ControlFault
            The track is lost or the estimate is not finite.
        """
        try:
            res = self.tracker.update(cloud)
        except ValueError as exc:
            raise ControlFault(f"bad cloud: {exc}") from exc
        if res.lost or res.nodes.shape != (self.task.n_x, 3):
            raise ControlFault(f"lost track of the rim ({res.n_points} points in the frame)")
        return self._checked_rim(res.nodes, "the tracked rim")

    def _checked_rim(self, rim: ArrayLike, what: str) -> FloatArray:
        x = np.asarray(rim, dtype=np.float64)
        if x.shape != (self.task.n_x, 3):
            raise ControlFault(f"{what} has shape {x.shape}, expected ({self.task.n_x}, 3)")
        if not np.all(np.isfinite(x)):
            raise ControlFault(f"{what} holds NaN or infinite values")
        return x

    def set_jacobian(self, J0: ArrayLike) -> None:
        """Start the Broyden estimate from ``J0``, shape (3 n_x, 12) (m per m / rad).

        Parameters
        ----------
        J0 : array_like, shape (3 n_x, 12)
            Initial deformation Jacobian (``probe_jacobian``).

        Raises
        ------
        ControlFault
            Wrong shape or not finite.
        """
        J = np.asarray(J0, dtype=np.float64)
        shape = (3 * self.task.n_x, 12)
        if J.shape != shape:
            raise ControlFault(f"Jacobian has shape {J.shape}, expected {shape}")
        if not np.all(np.isfinite(J)):
            raise ControlFault("Jacobian holds NaN or infinite values")
        self.jacobian = BroydenJacobian(
            J, gain=self.config.broyden_gain, min_step=self.config.broyden_min_step
        )
        # a fresh estimate: no Broyden update across the probing motions
        self._x_prev = self._r_prev = None
        self.wants_probe = False
        self._pending = None
        self._agreement = []

    def offer_jacobian(self, J: ArrayLike) -> bool:
        """Take a re-probed estimate ``J`` only if it explains the recent motions better.

        The model check (:attr:`wants_probe`) condemns the current estimate on the last
        ``stall_steps`` commands; a probe is a noisy local slope (repeated probes from one
        pose differ by tens of per cent on a noisy camera) and, the rim deforming very
        differently slack and near taut, it can be worse over the motions the loop is
        making than the estimate Broyden has learned.  So ``J`` replaces the estimate
        (as :meth:`set_jacobian`) only if its residual over the recorded measured
        motions, ``Σ_t ‖Δx_t − J Δr_t‖`` (eq41's secant condition), is no larger than
        the current estimate's; otherwise the current estimate is kept.  Either way the
        request is cleared, the model-check window restarts and no Broyden update spans
        the probing motions.

        Parameters
        ----------
        J : array_like, shape (3 n_x, 12)
            The re-probed Jacobian (``probe_jacobian`` from the current pose), m per m
            or rad.

        Returns
        -------
        bool
            True if ``J`` was taken.

        Raises
        ------
        ControlFault
            Wrong shape or not finite, or no current estimate.
        """
        Jn = np.asarray(J, dtype=np.float64)
        shape = (3 * self.task.n_x, 12)
        if Jn.shape != shape or not np.all(np.isfinite(Jn)):
            raise ControlFault(
                f"Jacobian has shape {Jn.shape} or non-finite values, expected {shape}"
            )
        if self.jacobian is None:
            raise ControlFault("no current Jacobian estimate: call set_jacobian() first")
        Jo = np.asarray(self.jacobian.J, dtype=np.float64)
        if self._motions:
            dx = np.stack([m[0] for m in self._motions])
            dr = np.stack([m[1] for m in self._motions])
            new = float(np.linalg.norm(dx - dr @ Jn.T, axis=1).sum())
            cur = float(np.linalg.norm(dx - dr @ Jo.T, axis=1).sum())
        else:
            new = cur = 0.0
        take = new <= cur
        logger.info(
            "re-probed Jacobian: residual over the last %d motions %.1f mm vs %.1f mm: %s",
            len(self._motions),
            new * 1e3,
            cur * 1e3,
            "taken" if take else "kept the current estimate",
        )
        if take:
            self.set_jacobian(Jn)
        else:
            self._x_prev = self._r_prev = None
            self.wants_probe = False
            self._pending = None
            self._agreement = []
        return take

    def plan(self, x0: ArrayLike) -> SOIPlan:
        """Plan ``G`` from the tracked rim ``x0`` (bagging SOI, then ``plan_soi_path``).

        Parameters
        ----------
        x0 : array_like, shape (n_x, 3)
            The tracked rim, m; the waypoints come in its keypoint order.

        Returns
        -------
        SOIPlan

        Raises
        ------
        ControlFault
            No bagging SOI (infeasible), or the planner failed.
        """
        x = self._checked_rim(x0, "x0")
        task = self.task
        if self.soi is None:
            try:
                self.soi = bagging_soi(
                    task.obj.bottom_vertices(),
                    task.perimeter,
                    task.n_x,
                    lambda1=task.lambda1,
                    lambda2=task.lambda2,
                    lambda3=task.lambda3,
                    gamma=task.gamma,
                )
            except (SoibagError, ValueError) as exc:
                raise ControlFault(f"no bagging SOI: {exc}") from exc
        xd = align_ring(self.soi.x_dagger, x)
        xs = align_ring(self.soi.x_star, x)
        try:
            plan = plan_soi_path(
                x,
                xd,
                xs,
                perimeter=task.perimeter,
                scene=task.planning_scene,
                planner=self.config.planner,
                config=self.config.planner_config,
                rng=self._rng,
            )
        except (PlanningFailed, ValueError) as exc:
            raise ControlFault(f"planning failed: {exc}") from exc
        if not plan.success:
            raise ControlFault(f"planning failed: {plan.message}")
        self.plan_result = plan
        reset = getattr(self.controller, "reset", None)
        if callable(reset):
            reset()  # a warm start from the old path would be wrong for the new one
        self.index = 0
        self.stage = 0
        self.encircles = False
        self._placing = False
        self._offset = np.zeros(3)
        self._best, self._since_best = math.inf, 0
        return plan

    # -- the loop ------------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        """Bagged at the goal, near it within ``goal_tol``, stalled there, or idle.

        True once the rim is at the last stage (the last waypoint of ``G``, or ``x*`` for
        a static-target controller) and either :attr:`verdict` succeeds, or it is within
        ``goal_tol`` of the goal, or it has stopped improving — a lift or a re-centring
        of the goal there (``LoopConfig.max_extra_lift``, ``enclose_margin``) starts it
        afresh; or once the commands have been zero for ``stall_steps`` steps.
        """
        cfg = self.config
        if self._quiet >= cfg.stall_steps:
            return True
        if self._gate_since >= 2 * cfg.stall_steps:
            return True  # held below, the rim never came to encircle the outline: give up
        if not self._at_last_stage():
            return False
        v = self.verdict
        if v is not None and v.success and v.clearance >= self._clearance_goal:
            return True
        return self.goal_error < cfg.goal_tol or self._since_best >= cfg.stall_steps

    def _at_last_stage(self) -> bool:
        plan = self.plan_result
        if plan is None:
            return False
        if self.follows_path:
            return bool(self.index >= plan.waypoints.shape[0] - 1)
        return self.stage == 1

    def step(
        self, cloud_or_rim: ArrayLike, poses: ArrayLike, *, estimated: bool = False
    ) -> FloatArray:
        """One control period: track, update Ĵ, advance along ``G``, solve, saturate.

        The command is saturated to :attr:`limits` and then kept from driving a tool
        point within ``tool_clearance`` of the object or an obstacle
        (:func:`keep_tools_clear`).

        Parameters
        ----------
        cloud_or_rim : array_like, shape (N, 3) or (n_x, 3)
            This frame's rim cloud (``rim_cloud``), m; or, with ``estimated=True``, a rim
            estimate the caller tracked itself (keypoint order kept between calls).
        poses : array_like, shape (12,)
            The arms' current pose ``r = [p_L, φ_L, p_R, φ_R]``, m and rad.
        estimated : bool, optional
            ``cloud_or_rim`` is already the tracked rim.

        Returns
        -------
        ndarray, shape (12,)
            The saturated command ``u`` for this period (eq4), m and rad.

        Raises
        ------
        ControlFault
            Bad data anywhere (lost track, NaN, a wrong shape from the controller or the
            Jacobian), no Jacobian estimate yet, or a failed (re-)plan.  No command is
            returned: stop the arms.
        """
        t0 = time.perf_counter()
        r = np.asarray(poses, dtype=np.float64)
        if r.shape != (12,) or not np.all(np.isfinite(r)):
            raise ControlFault(f"poses must be 12 finite numbers, got shape {r.shape}")
        x = (
            self._checked_rim(cloud_or_rim, "the rim estimate")
            if estimated
            else self.observe(cloud_or_rim)
        )
        t1 = time.perf_counter()
        if self.jacobian is None:
            raise ControlFault("no Jacobian estimate: call set_jacobian() first")
        if self._x_prev is not None and self._r_prev is not None:
            dx, dr = (x - self._x_prev).ravel(), r - self._r_prev
            self._motions = [*self._motions, (dx, dr)][-self.config.stall_steps :]
            self.jacobian.update(dx, dr)
        J = np.asarray(self.jacobian.J, dtype=np.float64)
        if J.shape != (3 * self.task.n_x, 12) or not np.all(np.isfinite(J)):
            raise ControlFault(f"the Jacobian estimate is bad (shape {J.shape} or non-finite)")
        self._check_agreement(x)
        t2 = time.perf_counter()
        if self.plan_result is None:
            self.plan(x)
        self.max_penetration = max(self.max_penetration, rim_penetration(x, self.task.obj))
        self.max_stretch = max(self.max_stretch, rim_stretch(x, self.task.perimeter))
        targets = np.asarray(self._targets(x), dtype=np.float64)
        sol = self.controller.solve(x, J, targets)
        self.last_status = str(getattr(sol, "status", ""))
        u = np.asarray(sol.u, dtype=np.float64)
        if u.shape != (12,) or not np.all(np.isfinite(u)):
            raise ControlFault(f"the controller returned a bad command (shape {u.shape})")
        u = saturate(_keep_grasp_distance(u, r, self.limits.max_grasp_distance), self.limits, r)
        u = self._keep_tools_clear(u, r)
        self._quiet = self._quiet + 1 if float(np.abs(u).max()) < 1e-6 else 0
        t0_err = float(_mean_distance(x, targets[:1])[0])
        pred = x + (J @ u).reshape(-1, 3)
        self._pending = (float(_mean_distance(pred, targets[:1])[0]), t0_err, targets[0].copy())
        self._x_prev, self._r_prev = x, r
        self.estimate = x
        t3 = time.perf_counter()
        self.last_timings = {"tracking": t1 - t0, "jacobian": t2 - t1, "control": t3 - t2}
        return u

    def _keep_tools_clear(self, u: FloatArray, r: FloatArray) -> FloatArray:
        """``u`` (already saturated) with no gripper driven within tool_clearance.

        Guarded: the tool points and, carried with each gripper, its
        ``LoopConfig.held_points``.
        """
        clearance = self.config.tool_clearance
        pts0 = self._guarded(r)  # the tool points, then the held points (2 k)
        held = None if self._held_offsets is None else pts0[2:].reshape(2, -1, 3)
        v = keep_tools_clear(u, r, self._tool_surface, clearance, held=held)
        if np.array_equal(v, u):
            return u
        v = saturate(v, self.limits, r)  # (the cut may leave the workspace or grasp range)
        # saturate's clip may have bent the cut back in: that arm stands still instead
        floor = np.minimum(clearance, self._tool_surface(pts0)[0])
        bad = self._tool_surface(self._guarded(r + v))[0] < floor - 1e-12
        for g in np.unique(self._guarded_arm[bad]):
            v[6 * int(g) : 6 * int(g) + 6] = 0.0
        logger.debug("command cut to keep the grippers %.0f mm clear", clearance * 1e3)
        return v

    def _held_points(self, r: FloatArray) -> FloatArray:
        """``LoopConfig.held_points`` in the world at pose ``r``: shape (2, k, 3), m."""
        offsets = self._held_offsets
        if offsets is None:  # pragma: no cover - callers check
            raise ControlFault("no held points configured")
        rot = rotvec_matrices(np.stack([r[3:6], r[9:12]]))
        out: FloatArray = np.stack([r[0:3], r[6:9]])[:, None, :] + np.einsum(
            "gij,gkj->gki", rot, offsets
        )
        return out

    def _guarded(self, r: FloatArray) -> FloatArray:
        """The points kept clear at pose ``r``: the tool points, then the held ones."""
        tools = np.stack([r[0:3], r[6:9]])
        if self._held_offsets is None:
            return tools
        return np.concatenate([tools, self._held_points(r).reshape(-1, 3)])

    def _targets(self, x: FloatArray) -> FloatArray:
        plan = self.plan_result
        if plan is None:  # pragma: no cover - step() plans first
            raise ControlFault("no plan")
        cfg = self.config
        ceiling = self._ceiling(x)
        G = self._path(plan, x, ceiling)
        K = G.shape[0]
        remaining = _mean_distance(x, G[self.index :])
        if float(remaining.min()) > cfg.replan_distance:
            if self.n_replans >= cfg.max_replans:
                raise ControlFault(
                    f"the rim strayed {float(remaining.min()) * 100:.1f} cm from the path "
                    f"after {self.n_replans} re-plans"
                )
            self.n_replans += 1
            logger.info("rim strayed from the path: re-planning (%d)", self.n_replans)
            plan = self.plan(x)
            G = self._path(plan, x, ceiling)
            K = G.shape[0]
            remaining = _mean_distance(x, G)
        near = int(np.argmin(remaining[: cfg.lookahead + 1]))
        self.index += near
        err = float(remaining[near])
        if err < cfg.waypoint_tol and self.index < K - 1:
            self.index += 1
            err = float(_mean_distance(x, G[self.index : self.index + 1])[0])
        # the rim may come up to the object's bottom only once it encircles the outline:
        # until then it is held below, its highest point (its tracked spread above its
        # mean height) encircle_clearance under the bottom, and asked for x† there
        self.encircles = self._encircles(x)
        low_goal: FloatArray | None = None
        cap = K - 1
        if cfg.encircle_fraction is not None and not self.encircles:
            xd = G[plan.pre_bagging.shape[0] - 1]
            low_goal = xd + np.array([0.0, 0.0, min(0.0, ceiling - float(xd[:, 2].mean()))])
            above = np.nonzero(G[:, :, 2].mean(axis=1) > ceiling)[0]
            cap = max(int(above[0]) - 1, 0) if above.size else K - 1
        if low_goal is not None and self.index >= cap:
            self.index = cap
            if not self._placing and self._gate_since >= cfg.stall_steps:
                # x† cannot be matched better and the rim still does not encircle the
                # outline: re-target from the shape the rim actually holds
                self._placing = True
                self._gate_best, self._gate_since = math.inf, 0
                logger.info("rim stalled under the gate: placing it for clearance")
            if self._placing:
                xd_c = low_goal[:, :2].mean(axis=0) - self._offset[:2]
                low_goal = self._placement_goal(x, low_goal)
                # the rest of G rises from where the rim was placed, not from x†
                self._offset = np.r_[low_goal[:, :2].mean(axis=0) - xd_c, 0.0]
            err = float(_mean_distance(x, low_goal[None])[0])
            if err < self._gate_best - cfg.stall_improvement:
                self._gate_best, self._gate_since = err, 0
            else:
                self._gate_since += 1
        else:
            self._gate_best, self._gate_since = math.inf, 0
        if self.follows_path and self.index < cap:  # (cap is K − 1 with the gate open)
            err = self._skip_if_stuck(x, G, err)
        lifted = self._goal(G)
        self.goal_error = float(_mean_distance(x, lifted[None])[0])
        if self.follows_path:
            self.error = err
            if self._at_last_stage():
                self._judge(x)
                self._track_progress(self.goal_error)
                if self._maybe_lift() or self._maybe_centre(x):
                    lifted = self._goal(G)
                    self.goal_error = float(_mean_distance(x, lifted[None])[0])
            if low_goal is not None and self.index >= cap:
                return np.repeat(low_goal[None], self.horizon, axis=0)
            # from the waypoint before the current one: a rim lagging the current waypoint
            # is paced from where it is, not from a waypoint it has not reached
            start = min(max(self.index - 1, 0), cap)
            ahead = np.concatenate([G[start:cap], (lifted if cap == K - 1 else G[cap])[None]])
            return _paced_targets(ahead, x, cfg.path_step, self.horizon)
        goal = G[plan.pre_bagging.shape[0] - 1] if self.stage == 0 else lifted
        if self.stage == 0 and low_goal is not None:
            goal = low_goal
        self.error = float(_mean_distance(x, goal[None])[0])
        self._track_progress(self.error)
        if (
            self.stage == 0
            and (self.error < cfg.waypoint_tol or self._since_best >= cfg.stall_steps)
            and (cfg.encircle_fraction is None or self.encircles)
        ):
            self.stage = 1
            self._best, self._since_best = math.inf, 0
            goal = lifted
        elif self.stage == 1:
            self._judge(x)
            moved = self._maybe_lift() or self._maybe_centre(x)
            goal = self._goal(G)
            if moved:
                self.goal_error = float(_mean_distance(x, goal[None])[0])
        return np.repeat(goal[None], self.horizon, axis=0)

    def _skip_if_stuck(self, x: FloatArray, G: FloatArray, err: float) -> float:
        """Skip the current waypoint when the rim has made no progress along ``G``.

        On the path (not held at the gate, not at the goal): when for ``stall_steps``
        steps neither the path index advanced nor the distance to the current waypoint
        improved by ``stall_improvement``, the index moves on by one.  A waypoint the
        held rim cannot take holds paced targets that barely move (the rim's nearest point
        on the polyline stays put), and the MPC then trades the little they ask against the
        shape it cannot make: a recorded run stood still under the box for 230 steps
        with the gate open (coffee box, start 2007).  Returns the distance
        to the current waypoint (after a skip, to the next one).
        """
        cfg = self.config
        if self.index > self._path_index or err < self._path_best - cfg.stall_improvement:
            self._path_index, self._path_best, self._path_since = self.index, err, 0
            return err
        self._path_since += 1
        if self._path_since < cfg.stall_steps:
            return err
        self.index += 1
        self.n_skips += 1
        logger.info("no progress along the path for %d steps: skipping a waypoint", cfg.stall_steps)
        err = float(_mean_distance(x, G[self.index : self.index + 1])[0])
        self._path_index, self._path_best, self._path_since = self.index, err, 0
        return err

    def _goal(self, G: FloatArray) -> FloatArray:
        """The goal now: ``x*`` (or the rim re-centred there) raised by the extra lift."""
        if self._centred is None:
            out: FloatArray = G[-1] + np.array([0.0, 0.0, self.lift])
            return out
        shape, lift0 = self._centred
        moved: FloatArray = shape + np.array([0.0, 0.0, self.lift - lift0])
        return moved

    def _maybe_centre(self, x: FloatArray) -> bool:
        """At the goal with the outline inside the rim by less than the margin: re-centre.

        The rim holds the shape two grasps leave it, not ``x*``'s; matching ``x*`` in the
        least-squares sense can leave a pointed outline's vertex just inside it.  A rim
        that has stopped improving there (or is within ``goal_tol``) with every vertex
        inside but by less than ``enclose_margin`` gets as its goal its own tracked shape
        moved by the horizontal shift and rotation of :func:`encircle_placement`, when
        that gains at least ``stall_improvement`` of clearance; at most twice a run, and
        after a search that found no such gain, not again for ``stall_steps`` frames.
        """
        cfg = self.config
        v = self.verdict
        if self._centre_wait > 0:
            self._centre_wait -= 1
            return False
        if (
            v is None
            or v.enclosed
            or v.penetration > cfg.penetration_tol
            or self._n_centred >= 2
            or not (self._since_best >= cfg.stall_steps or self.goal_error < cfg.goal_tol)
        ):
            return False
        outline = self._bottom[:, :2]
        now = signed_clearance(outline, x[:, :2])
        if now < 0.0:
            return False  # a vertex outside: moving sideways would drag the rim across it
        # the search costs milliseconds (~11 ms on a 48-vertex outline): after one that
        # found nothing, the next waits stall_steps frames
        shift, angle, best = encircle_placement(x[:, :2], outline)
        if best < now + cfg.stall_improvement:
            self._centre_wait = cfg.stall_steps
            return False
        c = x[:, :2].mean(axis=0)
        cs, sn = math.cos(angle), math.sin(angle)
        goal = x.copy()
        goal[:, :2] = (x[:, :2] - c) @ np.array([[cs, sn], [-sn, cs]]) + c + shift
        self._centred = (goal, self.lift)
        self._n_centred += 1
        self._best, self._since_best = math.inf, 0
        logger.info(
            "the outline is %.1f mm inside the rim at the goal: re-centring it for %.1f mm",
            now * 1e3,
            best * 1e3,
        )
        return True

    def _path(self, plan: SOIPlan, x: FloatArray, ceiling: float) -> FloatArray:
        """The waypoints the rim follows now: ``G`` aligned, placed and risen."""
        return self._vertical_rise(self._aligned(plan.waypoints, x) + self._offset, ceiling)

    def _ceiling(self, x: FloatArray) -> float:
        """Mean height at which the rim's highest point is encircle_clearance under the bottom."""
        zb = float(self._bottom[:, 2].min())
        return zb - float(x[:, 2].max() - x[:, 2].mean()) - self.config.encircle_clearance

    def _vertical_rise(self, G: FloatArray, ceiling: float) -> FloatArray:
        """``G`` with its pre-bagging waypoints above the gate's ceiling replaced by ``x†``.

        The planned pre-bagging stage interpolates shape, position and height together,
        so from an off-centre start its last waypoints under the object still carry part
        of the start's horizontal offset (a centimetre or more).  The gate holds the rim
        at ``x†`` lowered to the ceiling; a rim released from there to those waypoints is
        pulled sideways as it rises and loses the clearance it was released with.  Above
        the ceiling the rim therefore rises vertically into ``x†``: each such waypoint is
        ``x†`` lowered to the waypoint's mean height.  Only for a controller that follows
        the path; the static-goal baselines get ``x†`` and ``x*`` themselves.
        """
        plan = self.plan_result
        if self.config.encircle_fraction is None or plan is None or not self.follows_path:
            return G  # a static-goal controller is never sent these waypoints
        n_pre = plan.pre_bagging.shape[0]
        heights = G[: n_pre - 1, :, 2].mean(axis=1)
        rise = np.nonzero(heights > ceiling)[0]
        if rise.size == 0:
            return G
        xd = G[n_pre - 1]
        out = G.copy()
        out[rise] = xd[None] + np.array([0.0, 0.0, 1.0]) * (
            heights[rise] - float(xd[:, 2].mean())
        )[:, None, None]
        return out

    def _check_agreement(self, x: FloatArray) -> None:
        # trust-region style ratio: realised over predicted improvement of the last
        # ``stall_steps`` commands, each on its own target; a model that keeps promising
        # progress the plant does not make is re-learned by probing
        cfg = self.config
        if self._pending is None:
            return
        predicted, start, target = self._pending
        self._pending = None
        realised = start - float(_mean_distance(x, target[None])[0])
        self._agreement.append((start - predicted, realised))
        if len(self._agreement) < cfg.stall_steps:
            return
        self._agreement = self._agreement[-cfg.stall_steps :]
        p = sum(a for a, _ in self._agreement)
        q = sum(b for _, b in self._agreement)
        if (
            p > cfg.waypoint_tol  # less over the window is within the tracking noise
            and q < cfg.min_agreement * p
            and self.n_reprobes < cfg.max_reprobes
        ):
            self.wants_probe = True
            self.n_reprobes += 1
            self._agreement = []
            logger.info(
                "the Jacobian estimate promised %.1f mm, the rim moved %.1f mm: re-probing",
                p * 1e3,
                q * 1e3,
            )

    def _aligned(self, G: FloatArray, x: FloatArray) -> FloatArray:
        """``G`` with its keypoint indices cyclically shifted to match the tracked rim."""
        if not self.config.realign_targets:
            return G
        # tracked nodes slide along the rim over a run: keep each target on the node
        # nearest it now (one whole-ring cyclic shift, never a reversal)
        shift, rev = ring_alignment(G[min(self.index, G.shape[0] - 1)], x)
        if rev or shift == 0:
            return G
        out: FloatArray = np.roll(G, -shift, axis=1)
        return out

    def _placement_goal(self, x: FloatArray, low_goal: FloatArray) -> FloatArray:
        """``low_goal`` moved so its centroid is where the rim's best placement puts it."""
        # the centre comes from the shape the rim holds (encircle_placement); the shape
        # asked for stays x†'s, so the rim keeps widening toward it on the way
        shift, _, clearance = encircle_placement(x[:, :2], self._bottom[:, :2], max_angle=0.0)
        if clearance <= 0.0:
            return low_goal  # no shift of this shape encircles the outline: it must widen
        out = low_goal.copy()
        out[:, :2] += x[:, :2].mean(axis=0) + shift - low_goal[:, :2].mean(axis=0)
        return out

    def _encircles(self, x: FloatArray) -> bool:
        frac = self.config.encircle_fraction
        plan = self.plan_result
        if frac is None or plan is None:
            return True
        v = self._bottom[:, :2]
        ring = x[:, :2]
        if not bool(np.all(points_in_polygon(v, ring, check=False))):
            return False
        if self.encircles:
            return True  # hysteresis: once open, the gate closes only when a vertex is out
        planned = polygon_distance(v, plan.pre_bagging[-1][:, :2])
        return polygon_distance(v, ring) >= frac * planned

    def _judge(self, x: FloatArray) -> None:
        cfg = self.config
        self.verdict = judge_bagging(
            x,
            self._bottom,
            gamma=self.task.gamma,
            penetration=self.max_penetration,
            stretch=self.max_stretch,
            penetration_tol=cfg.penetration_tol,
            max_stretch=cfg.max_stretch,
            enclose_margin=cfg.enclose_margin,
        )

    @property
    def _clearance_goal(self) -> float:
        return 0.5 * self.task.gamma + self.config.clearance_margin

    def _maybe_lift(self) -> bool:
        # at the goal (stalled there, or within goal_tol of it) with the rim's sag below
        # γ/2 only: raise the goal a step (True when it did)
        cfg = self.config
        v = self.verdict
        if (
            v is not None
            and v.enclosed
            and v.penetration <= cfg.penetration_tol
            and v.clearance < self._clearance_goal
            and (self._since_best >= cfg.stall_steps or self.goal_error < cfg.goal_tol)
            and self.lift + cfg.lift_step <= cfg.max_extra_lift + 1e-12
        ):
            self.lift += cfg.lift_step
            self._best, self._since_best = math.inf, 0
            logger.info("rim sags below gamma/2 at the goal: raising it to +%.3f m", self.lift)
            return True
        return False

    def _track_progress(self, e: float) -> None:
        if e < self._best - self.config.stall_improvement:
            self._best, self._since_best = e, 0
        else:
            self._since_best += 1


# ---------------------------------------------------------------------------- report


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    return value


def _plan_to_dict(plan: SOIPlan) -> dict[str, Any]:
    return {f.name: _jsonable(getattr(plan, f.name)) for f in dataclasses.fields(plan)}


def _plan_from_dict(data: Mapping[str, Any]) -> SOIPlan:
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(SOIPlan):
        v = data[f.name]
        if f.name in ("pre_bagging", "bagging", "waypoints"):
            v = np.asarray(v, dtype=np.float64)
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[f.name] = v
    return SOIPlan(**kwargs)


@dataclass(frozen=True, repr=False)
class BaggingReport:
    """Outcome of one closed-loop run (:func:`run_bagging`, :meth:`RunRecorder.replay`).

    Attributes
    ----------
    success : bool
        The bag ended around the object (:attr:`verdict`) and no fault stopped the run.
    reason : str
        ``"bagged"``, the failed criterion, or the fault that stopped the run.
    steps : int
        Control steps sent to the arms.
    final_error : float
        Mean keypoint distance of the last tracked rim to ``x*``, m (inf without a plan).
    plan : SOIPlan or None
        The (last) planned path ``G``.
    timings : dict of str to float
        Median time per frame of each stage of :data:`STAGES` and of the ``cycle``, s.
    timings_p95 : dict of str to float
        The same, 95th percentile.
    setup_s : dict of str to float
        One-off times: ``first_frame``, ``probe`` (the Jacobian probe) and ``plan``, s.
    verdict : BaggingVerdict or None
        The success test on the last tracked rim (None when no rim was ever tracked).
    controller : str
        The controller's registry name (or class name).
    n_replans : int
        Re-plans during the run.
    estimates : ndarray, shape (T + 1, n_x, 3)
        The tracked rim before each step and at the end, m (``T`` fewer after a fault).
    errors : ndarray, shape (T,)
        Mean keypoint distance to the current target at each step, m.
    commands : ndarray, shape (T, 12)
        The commands sent, m and rad.
    time_s : float
        Wall-clock time of the whole run, s.
    """

    success: bool
    reason: str
    steps: int
    final_error: float
    plan: SOIPlan | None
    timings: dict[str, float]
    timings_p95: dict[str, float]
    setup_s: dict[str, float]
    verdict: BaggingVerdict | None
    controller: str
    n_replans: int
    estimates: FloatArray
    errors: FloatArray
    commands: FloatArray
    time_s: float

    __repr__ = summary_repr


def _build_report(
    header: Mapping[str, Any],
    plan: SOIPlan | None,
    steps: Sequence[Mapping[str, Any]],
    final: Mapping[str, Any] | None,
    end: Mapping[str, Any] | None,
) -> BaggingReport:
    """The report of a run from its records (the same code for a live run and a replay)."""
    n_x = int(header["n_x"])
    observed = [*steps, final] if final is not None else list(steps)
    rims = [s["estimate"] for s in observed]
    estimates = np.asarray(rims, dtype=np.float64).reshape(-1, n_x, 3)
    errors = np.asarray([s["error"] for s in steps], dtype=np.float64)
    commands = np.asarray([s["command"] for s in steps], dtype=np.float64).reshape(-1, 12)
    timings: dict[str, float] = {}
    timings_p95: dict[str, float] = {}
    if steps:
        for name in (*STAGES, "cycle"):
            vals = np.asarray(
                [
                    sum(s["timings"][k] for k in _CYCLE_STAGES)
                    if name == "cycle"
                    else s["timings"][name]
                    for s in steps
                ]
            )
            timings[name] = float(np.median(vals))
            timings_p95[name] = float(np.percentile(vals, 95))
    fault = None if end is None else end.get("fault")
    if end is None:
        fault = "the record ends without an end record (the run was interrupted)"
    verdict = None
    final_error = math.inf
    if estimates.shape[0]:
        last = estimates[-1]
        pen = max([float(header.get("x0_penetration", 0.0))] + [s["penetration"] for s in observed])
        st = max([float(header.get("x0_stretch", -1.0))] + [s["stretch"] for s in observed])
        verdict = judge_bagging(
            last,
            np.asarray(header["bottom_vertices"], dtype=np.float64),
            gamma=float(header["gamma"]),
            penetration=pen,
            stretch=st,
            penetration_tol=float(header["penetration_tol"]),
            max_stretch=float(header["max_stretch"]),
            enclose_margin=float(header.get("enclose_margin", 0.0)),
        )
        if plan is not None:
            goal = align_ring(plan.waypoints[-1], last)  # tracked nodes slide along the rim
            final_error = float(np.linalg.norm(last - goal, axis=1).mean())
    if fault is not None:
        success, reason = False, str(fault)
    elif verdict is None:
        success, reason = False, "no rim was tracked"
    else:
        success, reason = verdict.success, verdict.reason
    return BaggingReport(
        success=success,
        reason=reason,
        steps=len(steps),
        final_error=final_error,
        plan=plan,
        timings=timings,
        timings_p95=timings_p95,
        setup_s={k: float(v) for k, v in (end or {}).get("setup_s", {}).items()},
        verdict=verdict,
        controller=str(header["controller"]),
        n_replans=int((end or {}).get("n_replans", 0)),
        estimates=estimates,
        errors=errors,
        commands=commands,
        time_s=float((end or {}).get("time_s", math.nan)) if end is not None else math.nan,
    )


class RunRecorder:
    """Appends every step of a run to a JSON-lines file as it happens.

    Each line is one JSON object with a ``"type"``: ``"start"`` (the task, the controller,
    the loop's tolerances), ``"plan"`` (every field of the :class:`SOIPlan`, after each
    (re-)plan), ``"step"`` (time, poses, command, estimate, errors, stage timings) and
    ``"end"`` (the fault, if any, and the set-up times).  The file is flushed after every
    line, so a crash loses nothing already recorded; :meth:`replay` rebuilds the
    :class:`BaggingReport`.

    Parameters
    ----------
    path : str or Path
        The file to write (truncated when opened).

    Notes
    -----
    Use as a context manager, or call :meth:`close`; :func:`run_bagging` opens it if it
    is not open yet.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh: IO[str] | None = None

    def open(self) -> None:
        """Open (truncate) the file; a no-op when already open."""
        if self._fh is None:
            self._fh = self.path.open("w", encoding="utf-8")

    def close(self) -> None:
        """Close the file."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> RunRecorder:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def write(self, record: Mapping[str, Any]) -> None:
        """Append one record (a mapping with a ``"type"``) and flush.

        Parameters
        ----------
        record : mapping
            JSON-serialisable after numpy arrays are turned into lists.
        """
        self.open()
        assert self._fh is not None  # for mypy: open() sets it
        self._fh.write(json.dumps(_jsonable(record)) + "\n")
        self._fh.flush()

    @staticmethod
    def load(path: str | Path) -> list[dict[str, Any]]:
        """Read a recorded run's records (a truncated last line is ignored).

        Parameters
        ----------
        path : str or Path
            A file written by a :class:`RunRecorder`.

        Returns
        -------
        list of dict
        """
        out: list[dict[str, Any]] = []
        with Path(path).open(encoding="utf-8") as fh:
            for line in fh:
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    logger.warning("RunRecorder.load: skipping an unreadable line")
        return out

    @staticmethod
    def replay(path: str | Path) -> BaggingReport:
        """Rebuild the :class:`BaggingReport` of a recorded run.

        Parameters
        ----------
        path : str or Path
            A file written by a :class:`RunRecorder`.

        Returns
        -------
        BaggingReport
            Equal, field by field, to the one :func:`run_bagging` returned; a record
            without its end (a crash) gives ``success=False`` with that reason.

        Raises
        ------
        ValueError
            The file has no ``"start"`` record.
        """
        records = RunRecorder.load(path)
        header = next((r for r in records if r.get("type") == "start"), None)
        if header is None:
            raise ValueError(f"{path}: no 'start' record: not a RunRecorder file")
        plans = [r for r in records if r.get("type") == "plan"]
        steps = [r for r in records if r.get("type") == "step"]
        end = next((r for r in records if r.get("type") == "end"), None)
        final = next((r for r in records if r.get("type") == "final"), None)
        plan = _plan_from_dict(plans[-1]["plan"]) if plans else None
        return _build_report(header, plan, steps, final, end)


# ---------------------------------------------------------------------------- run


class _Frames:
    """Camera reads: a frame whose stamp does not advance is not a new frame."""

    def __init__(self, camera: DepthCamera, patience: int) -> None:
        self.camera = camera
        self.patience = patience
        self.last_stamp = -math.inf

    def capture(self) -> RGBDFrame:
        for _ in range(self.patience + 1):
            frame = self.camera.capture()
            if not isinstance(frame, RGBDFrame):
                raise ControlFault(f"the camera returned {type(frame).__name__}, not an RGBDFrame")
            stamp = float(frame.stamp)
            if stamp > self.last_stamp:
                self.last_stamp = stamp
                return frame
        raise ControlFault(
            f"the camera stopped delivering frames ({self.patience + 1} reads without a new one)"
        )


def run_bagging(
    arm: DualArm,
    camera: DepthCamera,
    task: BaggingTask,
    *,
    controller: str | ShapeController = "mpc",
    max_steps: int = 300,
    rng: np.random.Generator | int | None = None,
    recorder: RunRecorder | None = None,
    config: LoopConfig | None = None,
    controller_options: Mapping[str, Any] | None = None,
    on_step: Callable[[int, FloatArray], None] | None = None,
) -> BaggingReport:
    """Bag ``task.obj`` with two arms and a depth camera: the closed loop of Sec. IV-D.

    First frame: track the rim, probe the Jacobian (each of the 12 DoF in turn, the arms
    returned to their start), plan ``G``.  Then each period: capture, ``rim_cloud``,
    track, Broyden update, controller, saturate, ``arm.step`` — until the rim has reached
    ``x*`` (or stalled there), ``max_steps`` is reached, or a fault.  The arms are
    stopped at the end whatever happened; success is :func:`judge_bagging` of the last
    tracked rim.

    Parameters
    ----------
    arm : DualArm
        Anything with ``poses() -> (12,)``, ``step(u)`` and ``stop()``.
    camera : DepthCamera
        Anything with ``capture() -> RGBDFrame`` seeing the rim (green, as ``rim_cloud``
        segments it).
    task : BaggingTask
        The object and the bag.
    controller : str or ShapeController, optional
        ``"mpc"`` (the paper's), ``"ibvs"``, ``"ssvs"``, any registered name, or an
        object with ``solve``.
    max_steps : int, optional
        Control periods allowed after the set-up.
    rng : numpy.random.Generator or int or None, optional
        Random source of the planner.
    recorder : RunRecorder, optional
        Receives every record as it happens.
    config : LoopConfig, optional
        Tolerances, limits and perception options.
    controller_options : mapping, optional
        Keyword arguments of ``make_controller``.
    on_step : callable, optional
        Called as ``on_step(k, u)`` after each command is sent (progress display).

    Returns
    -------
    BaggingReport
        Never raises for a fault of the arm, the camera, the tracker or the planner: the
        report says what happened.

    Raises
    ------
    TypeError, ValueError
        Bad arguments (checked before anything moves).
    """
    t_run = time.perf_counter()
    if not isinstance(task, BaggingTask):
        raise TypeError(f"task must be a BaggingTask, got {type(task).__name__}")
    max_steps = check_int(max_steps, "max_steps", minimum=0)
    if recorder is not None and not isinstance(recorder, RunRecorder):
        raise TypeError(f"recorder must be a RunRecorder, got {type(recorder).__name__}")
    for name in ("poses", "step", "stop"):
        if not callable(getattr(arm, name, None)):
            raise TypeError(f"arm must have a callable {name}() (a DualArm)")
    if not callable(getattr(camera, "capture", None)):
        raise TypeError("camera must have a callable capture() (a DepthCamera)")
    bc = BaggingController(
        task,
        controller=controller,
        config=config,
        controller_options=controller_options,
        rng=rng,
    )
    cfg = bc.config
    frames = _Frames(camera, cfg.stall_steps)
    header: dict[str, Any] = {
        "type": "start",
        "object": task.obj.name,
        "perimeter": task.perimeter,
        "n_x": task.n_x,
        "gamma": task.gamma,
        "controller": bc.controller_name,
        "bottom_vertices": task.obj.bottom_vertices(),
        "penetration_tol": cfg.penetration_tol,
        "max_stretch": cfg.max_stretch,
        "enclose_margin": cfg.enclose_margin,
        "max_steps": max_steps,
    }
    steps: list[dict[str, Any]] = []
    final: dict[str, Any] | None = None
    plan: SOIPlan | None = None
    setup: dict[str, float] = {}
    fault: str | None = None

    def emit(record: dict[str, Any]) -> None:
        if recorder is not None:
            recorder.write(record)

    def observe_now() -> FloatArray:
        cloud = rim_cloud(frames.capture(), depth_offset=cfg.depth_offset)
        return bc.observe(cloud)

    try:
        t0 = time.perf_counter()
        x0 = observe_now()
        setup["first_frame"] = time.perf_counter() - t0
        header["x0"] = x0
        header["x0_penetration"] = rim_penetration(x0, task.obj)
        header["x0_stretch"] = rim_stretch(x0, task.perimeter)
        emit(header)
        t0 = time.perf_counter()
        probe = np.tile(np.r_[[cfg.probe_translation] * 3, [cfg.probe_rotation] * 3], 2)
        J0 = probe_jacobian(arm, observe_now, step=probe, limits=bc.limits)
        bc.set_jacobian(J0)
        setup["probe"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        x = observe_now()
        plan = bc.plan(x)
        setup["plan"] = time.perf_counter() - t0
        emit({"type": "plan", "plan": _plan_to_dict(plan)})
        n_plans = 1
        t_start = time.perf_counter()
        for k in range(max_steps + 1):
            tc = time.perf_counter()
            frame = frames.capture()
            tp = time.perf_counter()
            cloud = rim_cloud(frame, depth_offset=cfg.depth_offset)
            tt = time.perf_counter()
            r = np.asarray(arm.poses(), dtype=np.float64)
            u = bc.step(cloud, r)
            if bc.n_replans >= n_plans and bc.plan_result is not None:
                n_plans = bc.n_replans + 1
                plan = bc.plan_result
                emit({"type": "plan", "plan": _plan_to_dict(plan)})
            if bc.estimate is not None:
                x = bc.estimate
            if bc.wants_probe and not (bc.finished or k == max_steps):
                # this command came from the stale estimate: probe instead of sending it
                t0 = time.perf_counter()
                bc.offer_jacobian(probe_jacobian(arm, observe_now, step=probe, limits=bc.limits))
                setup["reprobe"] = setup.get("reprobe", 0.0) + time.perf_counter() - t0
                logger.info("re-probed the Jacobian at step %d", k)
                continue
            if bc.finished or k == max_steps:
                # judged on this fresh frame; its command is not sent
                final = {
                    "type": "final",
                    "estimate": x,
                    "penetration": rim_penetration(x, task.obj),
                    "stretch": rim_stretch(x, task.perimeter),
                }
                final = json.loads(json.dumps(_jsonable(final)))
                emit(final)
                break
            ta = time.perf_counter()
            arm.step(u)
            te = time.perf_counter()
            timings = {
                "capture": tp - tc,
                "perception": tt - tp,
                **bc.last_timings,
                "arm": te - ta,
            }
            rec = {
                "type": "step",
                "k": k,
                "t": te - t_start,
                "poses": r,
                "command": u,
                "estimate": x,
                "error": bc.error,
                "goal_error": bc.goal_error,
                "index": bc.index,
                "status": bc.last_status,
                "penetration": rim_penetration(x, task.obj),
                "stretch": rim_stretch(x, task.perimeter),
                "timings": timings,
            }
            rec = json.loads(json.dumps(_jsonable(rec)))  # what a replay will read
            steps.append(rec)
            emit(rec)
            if on_step is not None:
                on_step(k, u)
    except ControlFault as exc:
        fault = exc.reason
    except Exception as exc:  # a robot loop stops the arms on any failure
        fault = f"{type(exc).__name__}: {exc}"
    finally:
        try:
            arm.stop()
        except Exception as exc:
            logger.error("arm.stop() failed: %s", exc)
            fault = fault or f"arm.stop() failed: {type(exc).__name__}: {exc}"
    if fault is not None:
        logger.warning("bagging run stopped: %s", fault)
    if "x0" not in header:
        emit(header)
    end = {
        "type": "end",
        "fault": fault,
        "setup_s": setup,
        "n_replans": bc.n_replans,
        "time_s": time.perf_counter() - t_run,
    }
    emit(end)
    header = json.loads(json.dumps(_jsonable(header)))
    end = json.loads(json.dumps(_jsonable(end)))
    if plan is not None:
        plan = _plan_from_dict(json.loads(json.dumps(_plan_to_dict(plan))))
    return _build_report(header, plan, steps, final, end)
