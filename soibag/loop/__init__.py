"""The closed bagging loop (paper Sec. IV-D): perceive, track, plan, servo.

This is the only package that knows the whole chain of DESIGN.md::

    DepthCamera.capture() -> rim_cloud -> SPRTracker.update -> x_t (n_x, 3)
    first frame: x_0 -> bagging_soi -> x†, x*;  plan_soi_path(x_0, x†, x*) -> G
    every frame: BroydenJacobian.update(Δx, Δr) -> Ĵ_t
                 supervisor phase -> targets;  controller.solve(x_t, Ĵ_t, targets) -> u_t
                 guards (grasp distance, saturate, tool clearance) -> DualArm.step(u_t)

One module per concern:

* :mod:`~soibag.loop.config` — :class:`LoopConfig` and its frozen sub-configurations;
* :mod:`~soibag.loop.task` — :class:`BaggingTask`, what to bag;
* :mod:`~soibag.loop.judge` — the success test :func:`judge_bagging`, :class:`Outcome`;
* :mod:`~soibag.loop.guards` — grasp distance, tool and held points;
* :mod:`~soibag.loop.grasps` — grasp-slip detection;
* :mod:`~soibag.loop.cameras` — stale frames, several cameras;
* :mod:`~soibag.loop.calibration` — the camera's pose checked from the held rim,
  :func:`calibrate_camera`;
* :mod:`~soibag.loop.targets` — pacing along ``G``, the vertical rise, re-alignment;
* :mod:`~soibag.loop.stall` — :class:`StallDetector`;
* :mod:`~soibag.loop.model_check` — is the Jacobian estimate still predicting?
* :mod:`~soibag.loop.state`, :mod:`~soibag.loop.phases`, :mod:`~soibag.loop.supervisor`
  — the explicit phases (:class:`Phase`) and their transitions;
* :mod:`~soibag.loop.controller` — :class:`BaggingController`, the coordinator;
* :mod:`~soibag.loop.record` — :class:`RunRecorder`, :class:`BaggingReport`;
* :mod:`~soibag.loop.run` — :func:`run_bagging` over any arm and camera.
"""

from soibag.errors import ControlFault
from soibag.loop.calibration import CalibrationConfig, calibrate_camera
from soibag.loop.config import (
    GateConfig,
    GoalConfig,
    LoopConfig,
    PathConfig,
    PerceptionConfig,
    ServoConfig,
)
from soibag.loop.controller import BaggingController
from soibag.loop.grasps import GraspConfig, GraspMonitor
from soibag.loop.guards import GuardConfig, keep_grasp_distance, keep_tools_clear
from soibag.loop.judge import (
    BaggingVerdict,
    JudgeConfig,
    Outcome,
    judge_bagging,
    rim_penetration,
    rim_stretch,
)
from soibag.loop.model_check import JacobianConfig, ModelCheckConfig
from soibag.loop.phases import TRANSITIONS, Phase
from soibag.loop.record import STAGES, BaggingReport, RunRecorder
from soibag.loop.run import run_bagging
from soibag.loop.stall import StallDetector
from soibag.loop.targets import paced_targets
from soibag.loop.task import BaggingTask

__all__ = [
    "STAGES",
    "TRANSITIONS",
    "BaggingController",
    "BaggingReport",
    "BaggingTask",
    "BaggingVerdict",
    "CalibrationConfig",
    "ControlFault",
    "GateConfig",
    "GoalConfig",
    "GraspConfig",
    "GraspMonitor",
    "GuardConfig",
    "JacobianConfig",
    "JudgeConfig",
    "LoopConfig",
    "ModelCheckConfig",
    "Outcome",
    "PathConfig",
    "PerceptionConfig",
    "Phase",
    "RunRecorder",
    "ServoConfig",
    "StallDetector",
    "calibrate_camera",
    "judge_bagging",
    "keep_grasp_distance",
    "keep_tools_clear",
    "paced_targets",
    "rim_penetration",
    "rim_stretch",
    "run_bagging",
]
