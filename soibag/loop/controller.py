"""The embeddable core of the bagging loop: :class:`BaggingController`, one command per frame.

A coordinator: each step it tracks the rim, updates the Jacobian estimate and the model
check, asks the supervisor (:mod:`soibag.loop.supervisor`) for the targets, solves the
controller and guards the command.  What the phases decide is in :mod:`soibag.loop.phases`.

The supervisor (:attr:`LoopConfig.supervisor`): ``"path"`` — ours, following ``G``
(:class:`~soibag.loop.supervisor.PathSupervisor`) — or ``"servo"`` — a static ``x†`` then
``x*`` (:class:`~soibag.loop.supervisor.ServoSupervisor`); ``"auto"`` picks by the
controller's ``follows_path``.  :attr:`BaggingController.phase` is its phase now.

Model check: when the Jacobian estimate has kept promising progress that did not come
(:class:`~soibag.loop.model_check.ModelCheck`), :attr:`BaggingController.wants_probe` is
set and the caller should re-probe and pass the result to
:meth:`~BaggingController.offer_jacobian` (which takes it only if it explains the recent
measured motions better) or :meth:`~BaggingController.set_jacobian`; both clear it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._validate import as_rng
from soibag.broyden import BroydenJacobian
from soibag.control import ShapeController, check_controller, make_controller
from soibag.ellipse_fit import BaggingSOI
from soibag.errors import ControlFault
from soibag.loop.config import LoopConfig
from soibag.loop.grasps import GraspMonitor
from soibag.loop.guards import CommandGuard, default_limits
from soibag.loop.judge import BaggingVerdict, Outcome, rim_penetration, rim_stretch
from soibag.loop.model_check import ModelCheck
from soibag.loop.phases import Phase
from soibag.loop.state import LoopState
from soibag.loop.supervisor import PathSupervisor, ServoSupervisor
from soibag.loop.task import BaggingTask, plan_task, task_soi
from soibag.planning import SOIPlan
from soibag.scene import Scene
from soibag.spr_gmm import SPRTracker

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
        guards = cfg.guards
        self.limits = guards.limits if guards.limits is not None else default_limits(task.perimeter)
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
        obstacles = () if task.scene is None else task.scene.obstacles
        surface = Scene(task.obj, obstacles=obstacles).signed_distance_and_normal
        self.guard = CommandGuard(
            self.limits, surface, guards.tool_clearance, guards.held_points, guards.grasp_margin
        )
        self.model = ModelCheck(cfg.model, cfg.jacobian, task.n_x)
        # slip is judged against where the grippers hold the rim: only with held points
        held = guards.held_points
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
            raise ControlFault(f"bad cloud: {exc}", kind="lost_track") from exc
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
            self.soi = task_soi(self.task)
        return self.soi

    def plan(self, x0: ArrayLike) -> SOIPlan:
        """Plan ``G`` from the tracked rim ``x0`` (n_x, 3), m (:func:`~soibag.loop.task.plan_task`).

        Raises
        ------
        ControlFault
            No bagging SOI, or the planner failed.
        """
        cfg = self.config
        self.plan_result = plan_task(self.task, self.bagging_soi(), self._checked(x0, "x0"),
                                     planner=cfg.planner, config=cfg.planner_config,
                                     rng=self._rng)  # fmt: skip
        self.controller.reset()  # a warm start from the old path would be wrong for the new one
        return self.plan_result

    def start(self, x0: ArrayLike) -> LoopState:
        """Set the loop up on the first tracked rim: the bagging SOI, ``G`` if the supervisor
        follows one, the supervisor's first phase (:meth:`step` calls it if needed).

        Returns the loop's :class:`~soibag.loop.state.LoopState`.

        Raises
        ------
        ControlFault
            No bagging SOI, or the planner failed.
        """
        x = self._checked(x0, "x0")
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
            Jacobian), no Jacobian estimate yet, or a failed (re-)plan.  No command is
            returned: stop the arms.
        """
        t0 = time.perf_counter()
        r = self._checked(poses, "poses", (12,))
        est = estimated
        if est:
            x = self._checked(cloud_or_rim, "the rim estimate")
            self.observed = None  # the caller's estimate: every keypoint taken as seen
        else:
            x = self.observe(cloud_or_rim)
        if self.grasps is not None:  # raises ControlFault on a slip
            self.grasps.update(x, r, cloud=None if estimated else cloud_or_rim)
        t1 = time.perf_counter()
        J = self.model.update(x, r)
        t2 = time.perf_counter()
        state = self.state if self.state is not None else self.start(x)
        state.observed = self.observed
        state.max_penetration = max(state.max_penetration, rim_penetration(x, self.task.obj))
        state.max_stretch = max(state.max_stretch, rim_stretch(x, self.task.perimeter))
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
