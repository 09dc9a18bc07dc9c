"""How the closed loop runs: one frozen sub-configuration per concern.

:class:`LoopConfig` groups them.  Every field has one meaning and one unit (metres,
radians, control periods); every constant the loop uses is a field here.  Each field is
validated when its sub-configuration is built, and a bad value raises ``ValueError``
(``TypeError`` for a wrong type) naming the field, its unit and the value.

Build a variant with :func:`dataclasses.replace` on the sub-configuration, or with
dotted names: ``LoopConfig().with_options({"gate.enabled": False, "goal.tol": 0.01})``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from soibag._format import summary_repr
from soibag.loop.calibration import CalibrationConfig
from soibag.loop.fields import config_field, validate_fields
from soibag.loop.grasps import GraspConfig
from soibag.loop.guards import GuardConfig
from soibag.loop.judge import JudgeConfig
from soibag.loop.model_check import JacobianConfig, ModelCheckConfig
from soibag.loop.perimeter import PerimeterConfig
from soibag.perception import DEFAULT_TUBE_RADIUS
from soibag.planning import PlannerConfig
from soibag.spr_gmm import SPRConfig

__all__ = [
    "SUPERVISORS",
    "CalibrationConfig",
    "GateConfig",
    "GoalConfig",
    "GuardConfig",
    "JacobianConfig",
    "JudgeConfig",
    "LoopConfig",
    "ModelCheckConfig",
    "PathConfig",
    "PerceptionConfig",
    "PerimeterConfig",
    "ServoConfig",
]

#: The supervisors :attr:`LoopConfig.supervisor` names (``"auto"`` picks by controller).
SUPERVISORS: tuple[str, ...] = ("auto", "path", "servo")


@dataclass(frozen=True, repr=False)
class PathConfig:
    """Following the planned path ``G`` (our supervisor's path phase).

    Parameters
    ----------
    waypoint_tol : float, optional
        The path index passes a waypoint once the tracked rim's mean keypoint distance to
        it is below this, m.
    lookahead : int, optional
        The index also jumps to the nearest of the next ``lookahead`` waypoints (the rim
        may pass a waypoint without matching it within ``waypoint_tol``), waypoints.
    step : float, optional
        Spacing of the targets along ``G`` (:func:`~soibag.loop.targets.paced_targets`),
        m of mean keypoint distance: what one command should move the rim.  Keep it below
        what one command can (the MPC's default bound is 5 mm per axis).
    skip_steps : int, optional
        A waypoint is skipped after this many steps without progress along ``G``
        (neither the index advanced nor the distance to the waypoint improved by
        ``skip_progress``), control periods.
    skip_progress : float, optional
        The improvement that counts as progress for ``skip_steps``, m.
    replan_distance : float, optional
        Re-plan from the tracked rim when its mean keypoint distance to every remaining
        waypoint exceeds this, m.
    max_replans : int, optional
        More re-plans than this end the run (a fault), re-plans.
    realign_targets : bool, optional
        Shift the waypoints' keypoint indices cyclically to the shift that best matches
        the tracked rim before each solve (tracked nodes slide along the rim).
    """

    waypoint_tol: float = config_field(0.01, "m", "positive")
    lookahead: int = config_field(5, "waypoints", "count")
    step: float = config_field(0.004, "m", "positive")
    skip_steps: int = config_field(15, "control periods", "count")
    skip_progress: float = config_field(0.001, "m", "positive")
    replan_distance: float = config_field(0.08, "m", "positive")
    max_replans: int = config_field(3, "re-plans", "count0")
    realign_targets: bool = config_field(True, "flag", "flag")

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        validate_fields(self, "path")


@dataclass(frozen=True, repr=False)
class GateConfig:
    """The encircle gate: the rim rises past the object's bottom only around its outline.

    Until the rim's horizontal projection encircles the bottom outline with every vertex
    inside by at least ``fraction`` of the clearance ``x†`` itself leaves, the rim is held
    below the object (its highest point ``clearance`` under the bottom) and asked for
    ``x†`` there.  Once open, the gate shuts again only when a vertex is outside the rim
    (hysteresis).  A held rim that stops improving is placed (its target moved to where
    its own shape would clear the outline most, or, when no shift of it encircles the
    outline, come nearest to); a placed rim that stops improving ends the run.

    Parameters
    ----------
    enabled : bool, optional
        ``False`` turns the gate off (the rim follows ``G`` whatever it encircles).
    fraction : float, optional
        The opening clearance as a fraction of ``x†``'s own, in [0, 1).
    clearance : float, optional
        How far below the object's bottom the held rim's highest point stays, m.
    stall_steps : int, optional
        Steps held without improving by ``stall_progress`` before the rim is placed,
        control periods.
    stall_progress : float, optional
        The improvement of the distance to the held target that counts, m.
    give_up_steps : int, optional
        Steps placed without improving by ``stall_progress`` before the run ends (the rim
        never came to encircle the outline), control periods.
    placement_shift : float, optional
        Largest horizontal shift per axis of the placement search
        (:func:`~soibag.geometry.encircle_placement`), m.
    placement_step : float, optional
        The placement search's first step, m.
    plan_view : bool, optional
        The held and placed targets ask for ``x†``'s horizontal shape at its mean
        height and keep the rim's own sag (:func:`~soibag.loop.targets.plan_view_goal`);
        ``False``: the flat ``x†`` itself.
    """

    enabled: bool = config_field(True, "flag", "flag")
    fraction: float = config_field(0.1, "fraction of x†'s clearance", "fraction")
    clearance: float = config_field(0.01, "m", "positive")
    stall_steps: int = config_field(15, "control periods", "count")
    stall_progress: float = config_field(0.001, "m", "positive")
    give_up_steps: int = config_field(30, "control periods", "count")
    placement_shift: float = config_field(0.05, "m", "positive")
    placement_step: float = config_field(0.02, "m", "positive")
    plan_view: bool = config_field(True, "flag", "flag")

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        validate_fields(self, "gate")


@dataclass(frozen=True, repr=False)
class GoalConfig:
    """At the goal ``x*``: when to stop, the extra lift and the re-centring.

    Parameters
    ----------
    tol : float, optional
        The run ends once the mean keypoint distance to the goal is below this, m.
    stall_steps : int, optional
        ... or once it has not improved by ``stall_progress`` for this many steps,
        control periods.
    stall_progress : float, optional
        The improvement of the distance to the goal that counts, m.
    clearance_margin : float, optional
        The run ends bagged once the rim's lowest point is this much above the ``γ/2``
        of the success test (the estimate carries a few mm of noise), m.
    lift_step : float, optional
        A rim at the goal around the outline (every vertex inside, by any clearance)
        that sags below ``γ/2`` gets its goal raised by this, m ...
    max_extra_lift : float, optional
        ... up to this in all (per plan), m.
    max_recentres : int, optional
        Re-centrings of the goal per run: a rim at the goal with every vertex inside but
        one by less than the judge's ``enclose_margin`` gets as its goal its own shape
        moved by the shift and turn of :func:`~soibag.geometry.encircle_placement`.
    recentre_gain : float, optional
        ... when that gains at least this much clearance, m.
    recentre_shift : float, optional
        Largest shift per axis of the re-centring search, m.
    recentre_angle : float, optional
        Largest turn of the re-centring search, rad.
    """

    tol: float = config_field(0.008, "m", "positive")
    stall_steps: int = config_field(15, "control periods", "count")
    stall_progress: float = config_field(0.001, "m", "positive")
    clearance_margin: float = config_field(0.005, "m", "positive")
    lift_step: float = config_field(0.01, "m", "positive")
    max_extra_lift: float = config_field(0.05, "m", "nonneg")
    max_recentres: int = config_field(2, "re-centrings", "count0")
    recentre_gain: float = config_field(0.001, "m", "positive")
    recentre_shift: float = config_field(0.05, "m", "positive")
    recentre_angle: float = config_field(0.5, "rad", "nonneg")

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        validate_fields(self, "goal")


@dataclass(frozen=True, repr=False)
class ServoConfig:
    """The servo baselines' two-phase supervisor: a static ``x†``, then a static ``x*``.

    Parameters
    ----------
    switch_tol : float, optional
        The goal switches from ``x†`` to ``x*`` once the mean keypoint distance to ``x†``
        is below this, m ...
    stall_steps : int, optional
        ... or once it has not improved by ``stall_progress`` for this many steps; at
        ``x*`` the same ends the run, control periods.
    stall_progress : float, optional
        The improvement that counts, m.
    """

    switch_tol: float = config_field(0.01, "m", "positive")
    stall_steps: int = config_field(15, "control periods", "count")
    stall_progress: float = config_field(0.001, "m", "positive")

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        validate_fields(self, "servo")


@dataclass(frozen=True, repr=False)
class PerceptionConfig:
    """Reading the camera.

    Parameters
    ----------
    depth_offset : float, optional
        :func:`~soibag.perception.rim_cloud`'s push along the viewing ray, m (``π r / 4``
        for a rim of tube radius ``r``; default for
        :data:`~soibag.perception.DEFAULT_TUBE_RADIUS`).
    stale_frames : int, optional
        Consecutive reads without a new frame stamp after which the camera counts as
        stopped (a fault), frames.
    grasp_anchors : float, optional
        With ``guards.held_points``: the held rim points, placed by the arms' poses, join
        each tracked frame as anchors (:func:`~soibag.spr_gmm.spr_register`), each of this
        weight in mean node masses, so the rim at a gripper the camera does not see
        follows the gripper (not at a gripper :attr:`~soibag.loop.GraspMonitor.trusted`
        withdraws: a slip the camera shows); 0 tracks from the cloud alone.
    """

    depth_offset: float = config_field(math.pi * DEFAULT_TUBE_RADIUS / 4.0, "m", "nonneg")
    stale_frames: int = config_field(15, "frames", "count")
    grasp_anchors: float = config_field(1.0, "node masses", "nonneg")

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        validate_fields(self, "perception")


_SECTIONS: dict[str, type] = {
    "path": PathConfig,
    "gate": GateConfig,
    "goal": GoalConfig,
    "servo": ServoConfig,
    "model": ModelCheckConfig,
    "jacobian": JacobianConfig,
    "guards": GuardConfig,
    "grasps": GraspConfig,
    "judge": JudgeConfig,
    "perception": PerceptionConfig,
    "calibration": CalibrationConfig,
    "perimeter": PerimeterConfig,
}


@dataclass(frozen=True, repr=False)
class LoopConfig:
    """How the closed loop runs: the sub-configurations, the supervisor, the planner.

    Parameters
    ----------
    path : PathConfig, optional
        Following ``G``.
    gate : GateConfig, optional
        The encircle gate and the placement below it.
    goal : GoalConfig, optional
        Stopping at ``x*``, the extra lift, the re-centring.
    servo : ServoConfig, optional
        The servo baselines' two-phase supervisor.
    model : ModelCheckConfig, optional
        When the Jacobian estimate is re-probed.
    jacobian : JacobianConfig, optional
        The probe and the Broyden update.
    guards : GuardConfig, optional
        Saturation, grasp distance, tool clearance, idling.
    grasps : GraspConfig, optional
        Grasp-slip detection (with ``guards.held_points`` configured).
    judge : JudgeConfig, optional
        The success test's tolerances.
    perception : PerceptionConfig, optional
        The camera's reading.
    calibration : CalibrationConfig, optional
        The camera-pose check during the Jacobian probe (with ``guards.held_points``
        configured).
    perimeter : PerimeterConfig, optional
        Measuring and checking the bag's perimeter (:mod:`soibag.loop.perimeter`).
    supervisor : {"auto", "path", "servo"}, optional
        ``"path"``: ours — follow ``G`` through the gate, placement, lift and
        re-centring; ``"servo"``: the servo baselines' static ``x†`` then ``x*``;
        ``"auto"``: ``"path"`` for a controller whose ``follows_path`` is True, else
        ``"servo"``.  ``"path"`` with a servo controller is the ablation "our supervisor,
        their control law".
    planner : str, optional
        :func:`~soibag.planning.plan_soi_path`'s planner.
    planner_config : PlannerConfig, optional
        The planner's settings.
    tracker_config : SPRConfig, optional
        The rim tracker's settings (:class:`~soibag.spr_gmm.SPRTracker`).
    """

    path: PathConfig = field(default_factory=PathConfig)
    gate: GateConfig = field(default_factory=GateConfig)
    goal: GoalConfig = field(default_factory=GoalConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    model: ModelCheckConfig = field(default_factory=ModelCheckConfig)
    jacobian: JacobianConfig = field(default_factory=JacobianConfig)
    guards: GuardConfig = field(default_factory=GuardConfig)
    grasps: GraspConfig = field(default_factory=GraspConfig)
    judge: JudgeConfig = field(default_factory=JudgeConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    perimeter: PerimeterConfig = field(default_factory=PerimeterConfig)
    supervisor: str = "auto"
    planner: str = "cbirrt"
    planner_config: PlannerConfig = field(default_factory=PlannerConfig)
    tracker_config: SPRConfig = field(default_factory=SPRConfig)

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        for name, kind in _SECTIONS.items():
            value = getattr(self, name)
            if not isinstance(value, kind):
                raise TypeError(f"{name} must be a {kind.__name__}, got {type(value).__name__}")
        if self.supervisor not in SUPERVISORS:
            raise ValueError(
                f"supervisor must be one of {', '.join(SUPERVISORS)}, got {self.supervisor!r}"
            )
        if not isinstance(self.planner, str) or not self.planner:
            raise TypeError(f"planner must be a non-empty str, got {self.planner!r}")
        if not isinstance(self.planner_config, PlannerConfig):
            raise TypeError(
                f"planner_config must be a PlannerConfig, got {type(self.planner_config).__name__}"
            )
        if not isinstance(self.tracker_config, SPRConfig):
            raise TypeError(
                f"tracker_config must be an SPRConfig, got {type(self.tracker_config).__name__}"
            )

    def with_options(self, options: Mapping[str, Any]) -> LoopConfig:
        """A copy with fields replaced by dotted name (``{"gate.enabled": False}``).

        Parameters
        ----------
        options : mapping of str to value
            ``"section.field"`` for a sub-configuration's field, or a top-level name
            (``"supervisor"``, ``"planner"``).

        Returns
        -------
        LoopConfig
            Validated as any other.

        Raises
        ------
        ValueError
            An unknown section or field (the message lists the known ones), or a bad value.
        """
        top: dict[str, Any] = {}
        per: dict[str, dict[str, Any]] = {}
        for key, value in options.items():
            section, dot, name = str(key).partition(".")
            if not dot:
                known = [f.name for f in dataclasses.fields(self) if f.name not in _SECTIONS]
                if section not in known:
                    raise ValueError(
                        f"unknown loop option {key!r}; top-level: {', '.join(known)}; "
                        f"sections: {', '.join(_SECTIONS)}"
                    )
                top[section] = value
                continue
            if section not in _SECTIONS:
                raise ValueError(f"unknown section {section!r}; known: {', '.join(_SECTIONS)}")
            names = [f.name for f in dataclasses.fields(_SECTIONS[section])]
            if name not in names:
                raise ValueError(f"unknown field {key!r}; {section} has: {', '.join(names)}")
            per.setdefault(section, {})[name] = value
        for section, values in per.items():
            top[section] = dataclasses.replace(getattr(self, section), **values)
        return dataclasses.replace(self, **top)
