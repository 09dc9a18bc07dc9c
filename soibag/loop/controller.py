"""The embeddable core of the bagging loop: :class:`BaggingController`, one command per frame.

A coordinator: each step it tracks the rim, updates the Jacobian estimate and the model
check, asks the supervisor (:mod:`soibag.loop.supervisor`) for the targets, solves the
controller and guards the command.  What the phases decide is in :mod:`soibag.loop.phases`.

The supervisor (:attr:`LoopConfig.supervisor`): ``"path"`` — ours, following ``G``
(:class:`~soibag.loop.supervisor.PathSupervisor`) — or ``"servo"`` — a static ``x†`` then
``x*`` (:class:`~soibag.loop.supervisor.ServoSupervisor`); ``"auto"`` picks by the
controller's ``follows_path``.  :attr:`BaggingController.phase` is its phase now.

Perimeter: with ``task.perimeter=None`` the first frame measures it (or the run is
refused naming the view); a given one is checked there and on well-seen rims while
running, and replaced by the measurement when it is inconsistent with it
(:mod:`soibag.loop.perimeter`: the policy; :attr:`BaggingController.perimeter`,
:attr:`~BaggingController.perimeter_source`, :attr:`~BaggingController.perimeter_events`).

Model check: when the Jacobian estimate has kept promising progress that did not come
(:class:`~soibag.loop.model_check.ModelCheck`), :attr:`BaggingController.wants_probe` is
set and the caller should re-probe and pass the result to
:meth:`~BaggingController.offer_jacobian` (which takes it only if it explains the recent
measured motions better) or :meth:`~BaggingController.set_jacobian`; both clear it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._validate import as_rng, check_positive, check_rigid_transform, warn_user
from soibag.broyden import BroydenJacobian
from soibag.control import ShapeController, check_controller, make_controller
from soibag.ellipse_fit import BaggingSOI
from soibag.errors import ControlFault, PerimeterWarning, WorkspaceWarning
from soibag.geometry import ring_length
from soibag.hardware.safety import SafetyLimits
from soibag.loop.config import LoopConfig
from soibag.loop.grasps import GraspMonitor
from soibag.loop.guards import CommandGuard, default_limits
from soibag.loop.judge import BaggingVerdict, Outcome, rim_penetration
from soibag.loop.model_check import ModelCheck
from soibag.loop.perimeter import (
    PerimeterEvent,
    PerimeterMonitor,
    describe_switch,
    inconsistent,
    nan_if_none,
)
from soibag.loop.phases import Phase
from soibag.loop.state import LoopState
from soibag.loop.supervisor import PathSupervisor, ServoSupervisor
from soibag.loop.task import BaggingTask, gripper_tools, plan_task, task_soi
from soibag.perimeter import PerimeterMeasurement, measure_perimeter
from soibag.planning import SOIPlan
from soibag.scene import RimTool, Scene
from soibag.spr_gmm import SPRResult, SPRTracker

__all__ = ["BaggingController"]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)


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
        registered with :func:`soibag.control.register_controller`), or an object that
        implements :class:`~soibag.control.ShapeController` (``solve``, ``reset``,
        ``horizon``, ``follows_path``).
    config : LoopConfig, optional
        How the loop runs.
    controller_options : mapping, optional
        Keyword arguments of ``make_controller`` (for a registry name).
    rng : numpy.random.Generator or int or None, optional
        Random source of the planner.

    Raises
    ------
    TypeError
        A bad task, config, or a controller that does not implement the protocol (the
        message names the missing member).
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
        self.task, self.config = task, cfg
        #: The perimeter the task gave (None: unknown), m.
        self.given_perimeter: float | None = task.perimeter
        #: Where :attr:`perimeter` came from: ``"given"``, ``"measured"`` (the task gave
        #: None), ``"corrected"`` (the given one was inconsistent with a measurement) or
        #: ``"unknown"`` (not measured yet).
        self.perimeter_source = "unknown" if task.perimeter is None else "given"
        #: Every perimeter measurement and what was done with it.
        self.perimeter_events: list[PerimeterEvent] = []
        self.perimeter_monitor = PerimeterMonitor(cfg.perimeter)
        self.last_track: SPRResult | None = None
        self._switches = 0
        self._steps = 0
        self._max_length = -math.inf
        self._first_measured = False
        self._first_ok: PerimeterMeasurement | None = None
        self._limits: SafetyLimits | None = cfg.guards.limits
        if isinstance(controller, str):
            self.controller_name = controller
            ctrl = make_controller(controller, task.n_x, **dict(controller_options or {}))
        else:
            self.controller_name = type(controller).__name__
            ctrl = controller
        check_controller(ctrl)
        self.controller: ShapeController = ctrl
        self.horizon: int = ctrl.horizon
        kind = cfg.supervisor
        if kind == "auto":
            kind = "path" if ctrl.follows_path else "servo"
        self.supervisor = PathSupervisor(self.plan) if kind == "path" else ServoSupervisor()
        self._rng = as_rng(rng)
        self.tracker = SPRTracker(task.n_x, cfg.tracker_config, perimeter=task.perimeter)
        self.guard: CommandGuard | None = None
        if task.perimeter is not None:
            self._build_guard(task.perimeter)
        self.model = ModelCheck(cfg.model, cfg.jacobian, task.n_x)
        # slip is judged against where the grippers hold the rim: only with held points
        held = cfg.guards.held_points
        self.grasps = None if held is None else GraspMonitor(cfg.grasps, held_offsets=held)
        self.soi: BaggingSOI | None = None
        self.plan_result: SOIPlan | None = None
        self.state: LoopState | None = None
        self.estimate: FloatArray | None = None
        #: Which keypoints of the last tracked rim had data (the tracker's ``~hidden``),
        #: shape (n_x,); None for a rim the caller tracked (``step(..., estimated=True)``).
        self.observed: NDArray[np.bool_] | None = None
        self.last_status = ""
        self.last_timings: dict[str, float] = {}
        self._idle = 0
        self._poses: FloatArray | None = None
        self._workspace_checked = False
        self._anchored = np.zeros(2, dtype=bool)  # grippers the last frame was anchored at

    def _build_guard(self, perimeter: float) -> None:
        guards = self.config.guards
        if guards.limits is None:
            self._limits = default_limits(perimeter)
        task = self.task
        obstacles = () if task.scene is None else task.scene.obstacles
        surface = Scene(task.obj, obstacles=obstacles).signed_distance_and_normal
        limits = self.limits
        self.guard = CommandGuard(
            limits, surface, guards.tool_clearance, guards.held_points, guards.grasp_margin
        )

    @property
    def limits(self) -> SafetyLimits:
        """The saturation of the commands (``guards.limits`` or :func:`default_limits`).

        Raises
        ------
        ControlFault
            The task's perimeter is unknown and no frame has measured it yet (the
            default limits depend on it).
        """
        if self._limits is None:
            raise ControlFault("the perimeter is not measured yet: observe a first frame")
        return self._limits

    def check_workspace(self, poses: ArrayLike) -> list[str]:
        """Warn when a grasp at ``poses`` lies outside the workspace of :attr:`limits`.

        An arm outside the box may only move back towards it
        (:func:`~soibag.hardware.safety.saturate`): the Jacobian probe's return motion and
        most commands on that axis are cut, and the run fails.  The common cause is an
        object placed low (the default workspace starts at ``z = 0``) with the bag hanging
        below it.  :func:`~soibag.loop.run_bagging` calls this at set-up, before the
        probe; :meth:`step` on its first call, unless it was called already.

        Parameters
        ----------
        poses : array_like, shape (12,)
            The arms' pose ``r``, m and rad.

        Returns
        -------
        list of str
            Each tool point coordinate outside the box, with the bound
            (:meth:`~soibag.hardware.safety.SafetyLimits.outside_workspace`); empty when
            both grasps are inside.

        Warns
        -----
        WorkspaceWarning
            A grasp outside the workspace.

        Raises
        ------
        ControlFault
            ``poses`` is not a finite (12,) vector, or the limits are not known yet (a
            task with ``perimeter=None`` before a first frame).
        """
        outside = self.limits.outside_workspace(self._checked(poses, "poses", (12,)))
        self._workspace_checked = True
        if outside:
            warn_user(
                f"a grasp starts outside the arms' workspace: {'; '.join(outside)}.  The "
                "safety limits let an arm outside it move only back in, so the Jacobian "
                "probe and the commands along that axis are cut.  Place the object so "
                "that the bag hanging below it is inside the workspace (the catalogue's "
                "bottoms are at z = 0.40 m), or pass LoopConfig(guards=GuardConfig("
                "limits=SafetyLimits(...))) with a workspace that holds the grasps",
                WorkspaceWarning,
            )
            logger.warning("grasps outside the workspace: %s", "; ".join(outside))
        return outside

    # -- the perimeter -------------------------------------------------------------------
    @property
    def perimeter(self) -> float | None:
        """The perimeter in use, m (None before a frame measured an unknown one)."""
        return self.task.perimeter

    def _use_perimeter(self, omega: float, source: str) -> None:
        """Switch the task, the tracker, the guard and the SOI to ``omega`` (m)."""
        self.task = self.task.with_perimeter(omega)
        self.perimeter_source = source
        self.tracker.perimeter = self.task.perimeter
        self._build_guard(omega)
        self.soi = None

    def _event(self, m: PerimeterMeasurement, action: str, before: float | None,
               message: str) -> None:  # fmt: skip
        step = self._steps - 1 if self.state is not None else -1
        ev = PerimeterEvent(step, m, action, nan_if_none(before),
                            nan_if_none(self.perimeter), message)  # fmt: skip
        self.perimeter_events.append(ev)

    def _first_frame_perimeter(self, cloud: ArrayLike) -> None:
        """Measure the perimeter at the first frame; use, check or refuse (the policy)."""
        self._first_measured = True
        given = self.given_perimeter
        if given is not None and not self.config.perimeter.check_first_frame:
            return
        try:
            m = measure_perimeter(cloud, where="the first frame")
        except ValueError as exc:
            if given is None:
                raise ControlFault(f"cannot measure the perimeter: {exc}",
                                   kind="poor_view") from exc  # fmt: skip
            logger.info("perimeter not checked at the first frame: %s", exc)
            return
        tol = self.config.perimeter.tolerance
        if m.ok:
            self._first_ok = m
        if given is None:
            if not m.ok:
                msg = f"cannot measure the perimeter: {m.reason}"
                self._event(m, "refused", None, msg)
                raise ControlFault(msg, kind="poor_view")
            self._use_perimeter(m.perimeter, "measured")
            msg = f"perimeter measured at the first frame: {m.describe()}"
            logger.info(msg)
            self._event(m, "used", None, msg)
        elif not m.ok:
            msg = f"perimeter {given:.3f} m not checked at the first frame: {m.reason}"
            logger.info(msg)
            self._event(m, "unchecked", given, msg)
        elif inconsistent(given, m, tol) and m.method != "arc_fit":
            msg = describe_switch(given, m, True, "at the first frame")
            warn_user(msg, PerimeterWarning)
            logger.warning(msg)
            self._use_perimeter(m.perimeter, "corrected")
            self._switches += 1
            self._event(m, "corrected", given, msg)
        elif inconsistent(given, m, tol):
            rel = given / m.perimeter - 1.0
            msg = (
                f"the perimeter given ({given:.3f} m) is {abs(rel):.1%} "
                f"{'longer' if rel > 0.0 else 'shorter'} than the rim's, measured at the "
                f"first frame as {m.describe()}: keeping the given value until the rim is "
                "seen whole"
            )
            warn_user(msg, PerimeterWarning)
            logger.warning(msg)
            self._event(m, "disputed", given, msg)
        else:
            msg = f"perimeter {given:.3f} m consistent with the first frame's {m.describe()}"
            logger.info(msg)
            self._event(m, "consistent", given, msg)

    def _first_frame_retry(self, cloud: ArrayLike, res: SPRResult) -> SPRResult:
        """Track the first frame again with the measured perimeter when the given one
        cannot be the rim's there: no rim of that length in view, or a ring built with it
        more than the planner's ``perimeter_rtol`` longer or shorter (the policy)."""
        m, given = self._first_ok, self.perimeter
        if m is None or given is None or self.perimeter_source != "given" or self._switches:
            return res
        rtol = self.config.planner_config.perimeter_rtol
        if res.lost:
            why = res.reason
        else:
            ratio = ring_length(res.nodes, check=False) / given
            if abs(ratio - 1.0) <= rtol:
                return res
            why = f"the ring built with it is {ratio:.2f} times as long"
        self._use_perimeter(m.perimeter, "corrected")
        self._switches += 1
        self.tracker.reset()
        retry = self.tracker.update(cloud)
        msg = (
            f"the first frame cannot be completed with the perimeter given ({given:.3f} m: "
            f"{why}); using the measured {m.describe()}"
        )
        warn_user(msg, PerimeterWarning)
        logger.warning(msg)
        self._event(m, "corrected", given, msg)
        return retry

    def _monitor_perimeter(self, x: FloatArray) -> None:
        """Add a well-seen tracked rim to the monitor; switch when inconsistent."""
        cfg = self.config.perimeter
        res = self.last_track
        if not cfg.monitor or res is None or res.lost or self.perimeter is None:
            return
        if not self.perimeter_monitor.add(x, res.visible_fraction):
            return
        m = self.perimeter_monitor.estimate()
        if m is None or self._switches >= cfg.max_switches:
            return
        before = self.perimeter
        if not inconsistent(before, m, cfg.tolerance):
            return
        given = self.perimeter_source in ("given", "corrected")
        msg = describe_switch(before, m, given, "on the tracked rim")
        if given:
            warn_user(msg, PerimeterWarning)
            logger.warning(msg)
        else:
            logger.info(msg)
        self._use_perimeter(m.perimeter, "corrected" if given else "measured")
        self._switches += 1
        self.perimeter_monitor.reset()
        self._event(m, "corrected" if given else "refined", before, msg)
        state = self.state
        if state is None:
            return
        state.soi = self.bagging_soi()
        state.perimeter = m.perimeter  # the unseen arcs' length bound (judge)
        state.max_stretch = self._max_length / m.perimeter - 1.0
        if (cfg.replan and isinstance(self.supervisor, PathSupervisor)
                and not state.encircles and not self.phase.terminal):  # fmt: skip
            state.new_plan(self.plan(x))
            self.supervisor.enter(state, Phase.FOLLOW_PATH)
            logger.info("re-planned with the measured perimeter %.3f m", m.perimeter)

    # -- what the loop is doing ----------------------------------------------------------
    @property
    def phase(self) -> Phase:
        """The supervisor's phase now."""
        return self.supervisor.phase

    @property
    def finished(self) -> bool:
        """The supervisor reached DONE or FAILED, or the commands stayed idle."""
        return self.phase.terminal or self._idle >= self.config.guards.idle_steps

    @property
    def outcome(self) -> Outcome | None:
        """Why the loop finished (None while it runs)."""
        if self.phase.terminal and self.state is not None:
            return self.state.outcome
        return Outcome.IDLE if self.finished else None

    @property
    def verdict(self) -> BaggingVerdict | None:
        """The success test at the goal's last judgement (None before the goal)."""
        return None if self.state is None else self.state.verdict

    @property
    def wants_probe(self) -> bool:
        """The Jacobian estimate has stopped predicting the plant: re-probe it."""
        return self.model.wants_probe

    @property
    def n_reprobes(self) -> int:
        """Re-probes asked for so far."""
        return self.model.n_reprobes

    @property
    def n_replans(self) -> int:
        """Re-plans so far."""
        return 0 if self.state is None else self.state.n_replans

    @property
    def index(self) -> int:
        """The current waypoint of ``G``."""
        return 0 if self.state is None else self.state.index

    @property
    def error(self) -> float:
        """Mean keypoint distance to the current target, m."""
        return float("inf") if self.state is None else self.state.error

    @property
    def goal_error(self) -> float:
        """Mean keypoint distance to the goal, m."""
        return float("inf") if self.state is None else self.state.goal_error

    # -- set-up --------------------------------------------------------------------------
    def observe(self, cloud: ArrayLike, poses: ArrayLike | None = None) -> FloatArray:
        """Track the rim in one cloud and return the estimate, shape (n_x, 3), m.

        Parameters
        ----------
        cloud : array_like, shape (N, 3)
            One frame's rim points (``rim_cloud``), m.
        poses : array_like, shape (12,), optional
            The arms' pose when the frame was taken.  With ``guards.held_points``, the
            held rim points there anchor the tracked rim
            (``perception.grasp_anchors``).

        Raises
        ------
        ControlFault
            The track is lost or the estimate is not finite; or, at the first frame of a
            task whose perimeter is None, the view does not allow measuring it
            (``kind="poor_view"``).
        """
        first = not self._first_measured and self.tracker.nodes is None
        if first:
            self._first_frame_perimeter(cloud)
        weight = self.config.perception.grasp_anchors
        anchors = None
        anchored = np.zeros(2, dtype=bool)
        if poses is not None and self.grasps is not None and weight > 0.0:
            r = self._checked(poses, "poses", (12,))
            # not at a gripper the camera saw drifting (a slip may be starting) ...
            anchored = self.grasps.trusted
            anchors = self.grasps.held_points(r)[anchored].reshape(-1, 3)
            last = self.last_track
            if last is not None and np.any(self._anchored & ~anchored):
                # ... and the rim there followed from where the camera puts it, not from
                # where the withdrawn anchor held it
                self.tracker.set_estimate(last.cloud_nodes)
        self._anchored = anchored
        try:
            res = self.tracker.update(cloud, anchors=anchors, anchor_weight=weight)
            if first:
                res = self._first_frame_retry(cloud, res)
        except ValueError as exc:
            raise ControlFault(f"bad cloud: {exc}", kind="lost_track") from exc
        self.last_track = res
        if res.lost or res.nodes.shape != (self.task.n_x, 3):
            why = res.reason or f"{res.n_points} points in the frame"
            raise ControlFault(f"lost track of the rim: {why}", kind="lost_track")
        x = self._checked(res.nodes, "the tracked rim")
        self.observed = ~np.asarray(res.hidden, dtype=bool)
        return x

    def _checked(
        self, value: ArrayLike, what: str, shape: tuple[int, ...] | None = None
    ) -> FloatArray:
        a = np.asarray(value, dtype=np.float64)
        shape = (self.task.n_x, 3) if shape is None else shape
        if a.shape != shape:
            raise ControlFault(f"{what} has shape {a.shape}, expected {shape}")
        if not np.all(np.isfinite(a)):
            raise ControlFault(f"{what} holds NaN or infinite values")
        return a

    def correct_frame(self, correction: ArrayLike, *, margin: float = 0.0) -> None:
        """Move the loop's estimates into a corrected world frame, before :meth:`start`.

        After a camera's pose has been found off (:mod:`soibag.loop.calibration`) and its
        later clouds are mapped by ``correction``, the tracker's nodes are mapped too (so
        the next frame is tracked from where the rim is in the corrected frame), and the
        success verdict's enclosure margin grows by ``margin``: the calibration's residual
        left after the correction.

        Parameters
        ----------
        correction : array_like, shape (4, 4)
            The rigid correction ``C``: corrected world point = ``C`` applied to the
            reported one.
        margin : float, optional
            Added to ``judge.enclose_margin``, m (>= 0).

        Raises
        ------
        ValueError
            Not a rigid transform, a negative margin, or a run already started.
        """
        C = check_rigid_transform(correction, "correction")
        margin = check_positive(margin, "margin", allow_zero=True)
        if self.state is not None:
            raise ValueError("correct_frame is for the set-up: the run has started")
        nodes = self.tracker.nodes
        if nodes is not None:
            self.tracker.set_estimate(nodes @ C[:3, :3].T + C[:3, 3])
        if margin > 0.0:
            self.widen_margin(margin)

    def widen_margin(self, margin: float) -> None:
        """Add ``margin`` to the success test's enclosure margin, now and for the rest of
        the run: a camera offset measured while running and not corrected
        (:mod:`soibag.loop.calibration`) may shift the tracked rim that far.

        Parameters
        ----------
        margin : float
            Added to ``judge.enclose_margin``, m (>= 0).

        Raises
        ------
        ValueError
            A negative or non-finite margin.
        """
        margin = check_positive(margin, "margin", allow_zero=True)
        def wider(cfg: LoopConfig) -> LoopConfig:
            j = cfg.judge
            return replace(cfg, judge=replace(j, enclose_margin=j.enclose_margin + margin))

        self.config = wider(self.config)
        if self.state is not None:
            self.state.config = wider(self.state.config)

    def set_jacobian(self, J0: ArrayLike) -> None:
        """Start the Broyden estimate (:meth:`~soibag.loop.model_check.ModelCheck.set`).

        Parameters
        ----------
        J0 : array_like, shape (3 n_x, 12)
            The initial estimate (``probe_jacobian``), m per m or rad.
        """
        self.model.set(J0)

    def offer_jacobian(self, J: ArrayLike) -> bool:
        """Take ``J`` if it explains the recent motions better (:meth:`ModelCheck.offer`).

        Parameters
        ----------
        J : array_like, shape (3 n_x, 12)
            A re-probed estimate, m per m or rad.

        Returns
        -------
        bool
            True if it was taken.
        """
        return self.model.offer(J)

    @property
    def jacobian(self) -> BroydenJacobian | None:
        """The Broyden estimate (None before :meth:`set_jacobian`)."""
        return self.model.jacobian

    def bagging_soi(self) -> BaggingSOI:
        """The task's bagging SOI (:func:`~soibag.loop.task.task_soi`), computed once."""
        if self.soi is None:
            try:
                self.soi = task_soi(self.task)
            except ControlFault as exc:
                ev = self.perimeter_events[-1] if self.perimeter_events else None
                if self.perimeter_source == "given" or ev is None:
                    raise
                raise ControlFault(
                    f"{exc.reason} (with the perimeter measured as "
                    f"{ev.measurement.describe()}; give the bag's perimeter if it is known)",
                    kind=exc.kind,
                ) from exc
        return self.soi

    def plan(self, x0: ArrayLike, poses: ArrayLike | None = None) -> SOIPlan:
        """Plan ``G`` from the tracked rim ``x0`` (n_x, 3), m (:func:`~soibag.loop.task.plan_task`).

        With the guards' ``held_points`` and ``plan_tools`` set and the arms' pose known
        (``poses``, or the last one :meth:`plan`, :meth:`start` or :meth:`step` was
        given), the grippers are planned with the rim
        (:func:`~soibag.loop.task.gripper_tools`).

        Parameters
        ----------
        x0 : array_like, shape (n_x, 3)
            The tracked rim, m.
        poses : array_like, shape (12,), optional
            The arms' pose now, m and rad.

        Raises
        ------
        ControlFault
            No bagging SOI, or the planner failed.
        """
        cfg = self.config
        x = self._checked(x0, "x0")
        if poses is not None:
            self._poses = self._checked(poses, "poses", (12,))
        r = self._poses
        g = cfg.guards
        tools: tuple[RimTool, ...] = ()
        if g.plan_tools and g.held_points is not None and r is not None:
            try:
                tools = gripper_tools(x, r, g.held_points, g.tool_clearance + g.plan_margin)
            except ValueError as exc:
                logger.warning("planning the rim alone: %s", exc)
        self.plan_result = plan_task(self.task, self.bagging_soi(), x, planner=cfg.planner,
                                     config=cfg.planner_config, rng=self._rng,
                                     tools=tools)  # fmt: skip
        self.controller.reset()  # a warm start from the old path would be wrong for the new one
        return self.plan_result

    def start(self, x0: ArrayLike, poses: ArrayLike | None = None) -> LoopState:
        """Set the loop up on the first tracked rim: the bagging SOI, ``G`` if the supervisor
        follows one, the supervisor's first phase (:meth:`step` calls it if needed).

        Returns the loop's :class:`~soibag.loop.state.LoopState`.  ``poses`` (12,), m and
        rad, is the arms' pose now (see :meth:`plan`).

        Raises
        ------
        ControlFault
            No bagging SOI, or the planner failed.
        """
        x = self._checked(x0, "x0")
        if poses is not None:
            self._poses = self._checked(poses, "poses", (12,))
        state = LoopState.start(self.config, self.task.obj.bottom_vertices(), self.task.gamma,
                                self.horizon, self.bagging_soi(),
                                perimeter=self.task.perimeter,
                                surface=self.task.obj.signed_distance)  # fmt: skip
        if isinstance(self.supervisor, PathSupervisor):
            state.new_plan(self.plan_result if self.plan_result is not None else self.plan(x))
        self.state = state
        self.supervisor.start(state, x)
        return state

    # -- the loop ------------------------------------------------------------------------
    def step(
        self, cloud_or_rim: ArrayLike, poses: ArrayLike, *, estimated: bool = False
    ) -> FloatArray:
        """One control period: track, update Ĵ, supervise, solve, guard.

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
            The guarded command ``u`` for this period (eq4), m and rad.

        Raises
        ------
        ControlFault
            Bad data anywhere (lost track, NaN, a wrong shape from the controller or the
            Jacobian), no Jacobian estimate yet, a failed (re-)plan, or a task whose
            perimeter is None and no frame measured yet (a caller's own ``estimated``
            rims measure nothing: :meth:`observe` a first cloud).  No command is
            returned: stop the arms.
        """
        t0 = time.perf_counter()
        r = self._checked(poses, "poses", (12,))
        self._poses = r
        est = estimated
        self._steps += 1
        if est:
            self.last_track = None  # the caller's estimate: no visible fraction to judge by
            x = self._checked(cloud_or_rim, "the rim estimate")
            self.observed = None  # the caller's estimate: every keypoint taken as seen
        else:
            x = self.observe(cloud_or_rim, r)
        if self.guard is None or self.perimeter is None:
            raise ControlFault("the perimeter is unknown: observe a first frame before step()")
        if not self._workspace_checked:
            self.check_workspace(r)
        if self.grasps is not None:  # raises ControlFault on a slip
            # the camera's own ring: the anchors assume the grasps hold
            seen = x if self.last_track is None else self.last_track.cloud_nodes
            self.grasps.update(seen, r, cloud=None if estimated else cloud_or_rim)
        t1 = time.perf_counter()
        J = self.model.update(x, r)
        t2 = time.perf_counter()
        state = self.state if self.state is not None else self.start(x)
        self._monitor_perimeter(x)
        state.observed = self.observed
        state.max_penetration = max(state.max_penetration, rim_penetration(x, self.task.obj))
        self._max_length = max(self._max_length, ring_length(x, check=False))
        state.max_stretch = self._max_length / self.perimeter - 1.0
        targets = self.supervisor.update(state, x)
        if state.plan is not None:
            self.plan_result = state.plan
        sol = self.controller.solve(x, J, targets)
        self.last_status = str(sol.status)
        u = np.asarray(sol.u, dtype=np.float64)
        if u.shape != (12,) or not np.all(np.isfinite(u)):
            raise ControlFault(f"the controller returned a bad command (shape {u.shape})")
        u = self.guard.apply(u, r)
        quiet = float(np.abs(u).max()) < self.config.guards.idle_command
        self._idle = self._idle + 1 if quiet else 0
        self.model.sent(x, r, J, u, targets[0])
        self.estimate = x
        t3 = time.perf_counter()
        self.last_timings = {"tracking": t1 - t0, "jacobian": t2 - t1, "control": t3 - t2}
        return u
