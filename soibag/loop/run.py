"""The closed loop over any arm and camera(s): :func:`run_bagging` (paper Sec. IV-D).

It uses only ``arm.poses()``, ``arm.step(u)``, ``arm.stop()`` and ``camera.capture()``
(of each camera, when there are several: their rim clouds are fused by
:func:`soibag.perception.fuse_clouds` before tracking).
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
from collections.abc import Callable, Generator, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from soibag._validate import check_int
from soibag.broyden import probe_jacobian
from soibag.control import ShapeController
from soibag.errors import ControlFault
from soibag.frames import PoseCorrection
from soibag.geometry import ring_length
from soibag.hardware.protocols import DepthCamera, DualArm
from soibag.loop.calibration import CameraCalibrator, check_correction, determined
from soibag.loop.cameras import (
    CameraRig,
    SamePoseError,
    as_cameras,
)
from soibag.loop.config import LoopConfig
from soibag.loop.controller import BaggingController
from soibag.loop.judge import Outcome, rim_penetration, unseen_evidence
from soibag.loop.record import (
    BaggingReport,
    RunRecorder,
    build_report,
    jsonable,
    plan_from_dict,
    plan_to_dict,
)
from soibag.loop.task import BaggingTask
from soibag.perception import DEFAULT_FUSION_VOXEL
from soibag.planning import SOIPlan

__all__ = ["run_bagging"]

#: Control periods before the first attempt to check a camera the probe could not check;
#: each attempt that leaves its pose undetermined doubles the wait, up to
#: :data:`_RECHECK_MAX` (an attempt fits up to ``calibration.max_frames`` frames: tens of
#: ms that a camera which cannot see the held rim well would spend every few periods).
_RECHECK_PERIOD = 5
_RECHECK_MAX = 80
#: Frames whose held points one control period locates for such a check (the estimate
#: runs a few frames per period, :meth:`CameraCalibrator.estimate_steps`, so no period
#: carries a whole estimate).
_SIGHTINGS_PER_PERIOD = 4

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)


def _round_trip(record: dict[str, Any]) -> dict[str, Any]:
    """The record as a replay will read it."""
    out: dict[str, Any] = json.loads(json.dumps(jsonable(record)))
    return out


def _advance(
    steps: Generator[bool, None, PoseCorrection | None], n: int
) -> tuple[bool, PoseCorrection | None]:
    """Advance a suspended estimate by up to ``n`` frames, or to a step that ends the
    period (a fit): (finished, its result)."""
    for _ in range(n):
        try:
            if next(steps):
                break
        except StopIteration as done:
            result: PoseCorrection | None = done.value
            return True, result
    return False, None


def run_bagging(
    arm: DualArm,
    camera: DepthCamera | Sequence[DepthCamera],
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
    """Bag ``task.obj`` with two arms and depth camera(s): the closed loop of Sec. IV-D.

    First frame: track the rim, compute the bagging SOI, probe the Jacobian (each of the
    12 DoF in turn, the arms returned to their start; each probe motion offered to the
    loop's command guard first, so a direction that would bring a gripper too near the
    object or an obstacle is left out: :func:`~soibag.broyden.probe_jacobian`), plan
    ``G`` (for our supervisor).
    Then each period: capture, ``rim_cloud``, track, Broyden update, supervisor,
    controller, guards, ``arm.step`` — until the supervisor is done or gives up,
    ``max_steps`` is reached, or a fault.  The arms are stopped at the end whatever
    happened; success is :func:`~soibag.loop.judge.judge_bagging` of the last tracked rim.

    Parameters
    ----------
    arm : DualArm
        Anything with ``poses() -> (12,)``, ``step(u)`` and ``stop()``.
    camera : DepthCamera or sequence of DepthCamera
        Anything with ``capture() -> RGBDFrame`` seeing the rim (green, as ``rim_cloud``
        segments it), or several of them, each with its own ``T_world_camera`` (see
        Notes).
    task : BaggingTask
        The object and the bag.
    controller : str or ShapeController, optional
        ``"mpc"`` (the paper's), ``"ibvs"``, ``"ssvs"``, any registered name, or an
        object implementing :class:`~soibag.control.ShapeController`.
    max_steps : int, optional
        Control periods allowed after the set-up.
    rng : numpy.random.Generator or int or None, optional
        Random source of the planner.
    recorder : RunRecorder, optional
        Receives every record as it happens.
    config : LoopConfig, optional
        How the loop runs.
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
        Bad arguments (checked before anything moves): among them an empty sequence of
        cameras, an element without a callable ``capture()``, the same camera object
        twice, or two cameras whose first frames have the same pose (the arms are
        stopped and nothing is recorded).

    Warns
    -----
    WorkspaceWarning
        At set-up, before the probe: a grasp outside the workspace of the loop's safety
        limits (:meth:`BaggingController.check_workspace`; the default workspace starts
        at ``z = 0``, so an object placed at the origin leaves the bag hanging below it).
        The probe then fails with a ``RobotError`` naming the same bound.

    Notes
    -----
    *Several cameras.*  Each period every camera is read in turn, each through its own
    stale-stamp check (:class:`FrameReader`; a camera that stops delivering new frames is
    a fault that names it, ``camera[i]``, as is one that raises), each frame is turned into
    a world-frame cloud by :func:`~soibag.perception.rim_cloud` with its own
    ``T_world_camera``, and the clouds are fused by :func:`~soibag.perception.fuse_clouds`
    (one point per occupied voxel, so the rim parts two cameras both see do not count
    twice) with the tracker's voxel (:attr:`soibag.spr_gmm.SPRConfig.voxel`, or
    :data:`~soibag.perception.DEFAULT_FUSION_VOXEL` when the tracker has none).  One
    camera's cloud goes to the tracker unfused, as before.  The ``capture`` stage timing
    covers all the cameras' reads, ``perception`` all their clouds and the fusion; the
    ``start`` record holds ``n_cameras`` and the first frames' ``camera_poses``.

    Two cameras are refused as the same view twice when their first frames'
    ``T_world_camera`` lie within :data:`SAME_POSE_TRANSLATION` (1 mm) *and*
    :data:`SAME_POSE_ROTATION` (0.01 rad) of each other; the poses are checked on the
    first frames (before the Jacobian probe moves the arms), not on every frame, so a
    camera on a moving mount may later pass another.  Distinct objects are required
    before any frame is read.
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
    cameras = as_cameras(camera)
    bc = BaggingController(
        task, controller=controller, config=config, controller_options=controller_options, rng=rng
    )
    cfg = bc.config
    voxel = cfg.tracker_config.voxel
    rig = CameraRig(cameras, cfg.perception.stale_frames, cfg.perception.depth_offset,
               DEFAULT_FUSION_VOXEL if voxel is None else voxel)  # fmt: skip
    header: dict[str, Any] = {
        "type": "start",
        "object": task.obj.name,
        "perimeter": task.perimeter,  # the one in use after the first frame (below)
        "perimeter_given": task.perimeter,
        "perimeter_source": bc.perimeter_source,
        "n_x": task.n_x,
        "gamma": task.gamma,
        "controller": bc.controller_name,
        "supervisor": type(bc.supervisor).__name__,
        "bottom_vertices": task.obj.bottom_vertices(),
        "penetration_tol": cfg.judge.penetration_tol,
        "max_stretch": cfg.judge.max_stretch,
        "enclose_margin": cfg.judge.enclose_margin,
        "length_tol": cfg.judge.length_tol,
        "max_steps": max_steps,
        "n_cameras": len(cameras),
    }
    steps: list[dict[str, Any]] = []
    final: dict[str, Any] | None = None
    plan: SOIPlan | None = None
    setup: dict[str, float] = {}
    fault: ControlFault | None = None

    def emit(record: dict[str, Any], cloud: FloatArray | None = None) -> None:
        if recorder is not None:
            recorder.write(record, cloud=cloud)

    held = cfg.guards.held_points
    calibrators: list[CameraCalibrator] = []
    if cfg.calibration.enabled and held is not None:
        calibrators = [CameraCalibrator(cfg.calibration, held_offsets=held) for _ in cameras]
    elif cfg.calibration.enabled:
        logger.info("camera check skipped: guards.held_points is not configured")
    collecting = [bool(calibrators)]
    pending: list[int] = []  # cameras the probe could not check: checked while running
    recheck: dict[int, list[int]] = {}  # per pending camera: [next step, wait]
    estimating: dict[int, Generator[bool, None, PoseCorrection | None]] = {}
    calibration: dict[str, Any] = {"checked": False}

    def observe_now() -> FloatArray:
        frames = rig.capture()
        clouds = rig.clouds(frames)
        r_now = np.asarray(arm.poses(), dtype=np.float64)
        if collecting[0]:
            for cal, f, c in zip(calibrators, frames, clouds, strict=True):
                cal.add(c, r_now, f.T_world_camera)
        return bc.observe(rig.fuse(clouds), r_now)

    def record_check(i: int, est: PoseCorrection, **extra: Any) -> None:
        """Camera ``i``'s measured pose error in the end record's ``calibration``
        (``checked``: every camera is)."""
        calibration.setdefault("cameras", []).append({
            "camera": i, "translation": est.translation, "rotation": est.rotation,
            "rms": est.rms, "translation_std": est.translation_std,
            "rotation_std": est.rotation_std, "n_points": est.n_points,
            "correction": est.correction, **extra,
        })  # fmt: skip
        calibration["checked"] = not calibration.get("unchecked")

    def check_cameras(J: FloatArray) -> FloatArray:
        """Estimate each camera's pose error from the probe; correct it or stop."""
        collecting[0] = False
        extra = 0.0
        for i, cal in enumerate(calibrators):
            name = rig.readers[i].name
            est = cal.estimate()
            if est is None:
                logger.warning("%s: pose not checked during the probe (the held rim was "
                               "seen in too few frames); checking while running", name)  # fmt: skip
                calibration.setdefault("unchecked", []).append(i)
                pending.append(i)
                recheck[i] = [_RECHECK_PERIOD, _RECHECK_PERIOD]
                continue
            record_check(i, est)
            margin = check_correction(est, cfg.calibration, name=name)
            logger.info("%s: pose off by %.1f mm and %.2f deg; corrected (margin +%.1f mm)",
                        name, 1e3 * est.translation, np.degrees(est.rotation),
                        1e3 * margin)  # fmt: skip
            rig.correct(i, est.correction)
            extra = max(extra, margin)
            if len(cameras) == 1:  # the tracker and the Jacobian into the corrected frame
                C = est.correction
                bc.correct_frame(C)
                J = np.einsum("ij,njk->nik", C[:3, :3], J.reshape(task.n_x, 3, 12)).reshape(
                    3 * task.n_x, 12)
        # every camera checked (one the probe could not check may be, while running)
        calibration["checked"] = bool(calibration.get("cameras")) and not calibration.get(
            "unchecked"
        )
        calibration["margin"] = extra
        bc.widen_margin(extra)
        return J

    def check_running(frames: Sequence[Any], clouds: Sequence[FloatArray], k: int) -> None:
        """A camera the probe could not check, checked on the frames since: beyond the
        bound the run stops; within it, the offset (not corrected mid-run) and its
        uncertainty widen the success test's margin."""
        r_now = np.asarray(arm.poses(), dtype=np.float64)
        for i in list(pending):
            cal = calibrators[i]
            cal.add(clouds[i], r_now, frames[i].T_world_camera)
            # the most recent frames only: an estimate's work grows with the frames it fits
            cal.keep_latest(max(cfg.calibration.max_frames, cfg.calibration.min_frames))
            due = recheck[i]
            steps = estimating.get(i)
            if steps is None:
                if cal.n_frames < cfg.calibration.min_frames or k < due[0]:
                    continue
                steps = estimating[i] = cal.estimate_steps()
            finished, est = _advance(steps, _SIGHTINGS_PER_PERIOD)
            if not finished:
                continue  # the estimate goes on next period
            del estimating[i]
            if est is None or not determined(est, cfg.calibration):
                due[1] = min(2 * due[1], _RECHECK_MAX)  # more sightings may settle it
                due[0] = k + due[1]
                continue
            pending.remove(i)
            name = rig.readers[i].name
            margin = check_correction(est, cfg.calibration, name=name)  # raises beyond
            extra = margin + est.translation + cfg.calibration.residual_radius * est.rotation
            calibration["unchecked"] = [j for j in calibration["unchecked"] if j != i]
            record_check(i, est, step=k, corrected=False)
            calibration["margin"] = float(calibration.get("margin", 0.0)) + extra
            bc.widen_margin(extra)
            logger.info("%s: pose off by %.1f mm and %.2f deg, measured at step %d; not "
                        "corrected while running (margin +%.1f mm)", name, 1e3 * est.translation,
                        np.degrees(est.rotation), k, 1e3 * extra)  # fmt: skip

    def measures(x: FloatArray) -> dict[str, Any]:
        omega = bc.perimeter
        length = ring_length(x, check=False)
        seen = bc.observed
        return {"penetration": rim_penetration(x, task.obj), "length": length,
                "stretch": math.nan if omega is None else length / omega - 1.0,
                "observed": None if seen is None else seen.tolist()}  # fmt: skip

    def unseen(x: FloatArray) -> dict[str, Any] | None:
        # what the unseen arcs allow, cut by the object: the record's verdict is the live one
        seen = bc.observed
        if seen is None or bc.perimeter is None:
            return None
        ev = unseen_evidence(x, seen, header["bottom_vertices"], gamma=task.gamma,
                             perimeter=bc.perimeter, length_tol=cfg.judge.length_tol,
                             surface=task.obj.signed_distance)  # fmt: skip
        return dataclasses.asdict(ev)

    try:
        t0 = time.perf_counter()
        try:
            x0 = observe_now()
        except ControlFault as exc:  # no rim to start from: the view's fault
            if exc.kind != "lost_track":
                raise
            why = exc.reason.removeprefix("lost track of the rim: ")
            raise ControlFault(f"cannot start: {why}", kind="poor_view") from exc
        setup["first_frame"] = time.perf_counter() - t0
        m0 = measures(x0)
        header.update(x0=x0, x0_penetration=m0["penetration"], x0_stretch=m0["stretch"],
                      x0_length=m0["length"], camera_poses=rig.poses,
                      perimeter=bc.perimeter, perimeter_source=bc.perimeter_source,
                      perimeter_events=[e.to_dict() for e in bc.perimeter_events])  # fmt: skip
        soi = bc.bagging_soi()  # no probing motion for an infeasible task
        header.update(x_dagger=soi.x_dagger, x_star=soi.x_star)
        emit(header)
        bc.check_workspace(arm.poses())  # a grasp outside it: warned before the probe fails
        t0 = time.perf_counter()
        jc = cfg.jacobian
        probe = np.tile(np.r_[[jc.probe_translation] * 3, [jc.probe_rotation] * 3], 2)
        # the probe's motions are offered to the loop's own guard first: none drives a
        # gripper or a held point towards the object or an obstacle
        guard = None if bc.guard is None else bc.guard.apply
        J0 = probe_jacobian(arm, observe_now, step=probe, limits=bc.limits, guard=guard)
        if calibrators:
            J0 = check_cameras(J0)
        bc.set_jacobian(J0)
        setup["probe"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        x = observe_now()
        bc.start(x, np.asarray(arm.poses(), dtype=np.float64))
        setup["plan"] = time.perf_counter() - t0
        t_start = time.perf_counter()
        for k in range(max_steps + 1):
            if bc.plan_result is not plan and bc.plan_result is not None:
                plan = bc.plan_result
                emit({"type": "plan", "plan": plan_to_dict(plan)})
            tc = time.perf_counter()
            frames = rig.capture()
            tp = time.perf_counter()
            if pending:
                clouds = rig.clouds(frames)
                check_running(frames, clouds, k)
                cloud = rig.fuse(clouds)
            else:
                cloud = rig.cloud(frames)
            tt = time.perf_counter()
            r = np.asarray(arm.poses(), dtype=np.float64)
            u = bc.step(cloud, r)
            if bc.plan_result is not plan and bc.plan_result is not None:
                plan = bc.plan_result  # a re-plan in this step
                emit({"type": "plan", "plan": plan_to_dict(plan)})
            if bc.estimate is not None:
                x = bc.estimate
            if bc.wants_probe and not (bc.finished or k == max_steps):
                # this command came from the stale estimate: probe instead of sending it
                t0 = time.perf_counter()
                # an entry the guard leaves no room to probe keeps the current column
                guard = None if bc.guard is None else bc.guard.apply
                now = bc.jacobian.J if bc.jacobian is not None else None
                bc.offer_jacobian(probe_jacobian(arm, observe_now, step=probe, limits=bc.limits,
                                                 guard=guard, fallback=now))  # fmt: skip
                setup["reprobe"] = setup.get("reprobe", 0.0) + time.perf_counter() - t0
                logger.info("re-probed the Jacobian at step %d", k)
                continue
            if bc.finished or k == max_steps:
                # judged on this fresh frame; its command is not sent
                final = _round_trip({"type": "final", "estimate": x, **measures(x),
                                     "unseen": unseen(x)})  # fmt: skip
                emit(final, cloud)
                break
            ta = time.perf_counter()
            arm.step(u)
            te = time.perf_counter()
            rec = _round_trip({
                "type": "step", "k": k, "t": te - t_start,
                "phase": bc.supervisor.acting.value, "poses": r, "command": u, "estimate": x,
                "error": bc.error, "goal_error": bc.goal_error, "index": bc.index,
                "status": bc.last_status, **measures(x),
                "timings": {"capture": tp - tc, "perception": tt - tp, **bc.last_timings,
                            "arm": te - ta},
            })  # fmt: skip
            steps.append(rec)
            emit(rec, cloud)
            if on_step is not None:
                on_step(k, u)
    except ControlFault as exc:
        fault = exc
    except SamePoseError:
        raise  # bad arguments, found on the first frames: refused (the arms are stopped)
    except Exception as exc:  # a robot loop stops the arms on any failure
        fault = ControlFault(f"{type(exc).__name__}: {exc}")
    finally:
        try:
            arm.stop()
        except Exception as exc:
            logger.error("arm.stop() failed: %s", exc)
            fault = fault or ControlFault(f"arm.stop() failed: {type(exc).__name__}: {exc}")
    if fault is not None:
        logger.warning("bagging run stopped: %s", fault.reason)
        outcome = fault.kind
    else:
        done = bc.outcome
        outcome = (done if done is not None else Outcome.OUT_OF_STEPS).value
    if "x0" not in header:
        emit(header)
    end = _round_trip({
        "type": "end", "outcome": outcome, "fault": None if fault is None else fault.reason,
        "setup_s": setup, "n_replans": bc.n_replans, "time_s": time.perf_counter() - t_run,
        "calibration": calibration,
        "perimeter": bc.perimeter, "perimeter_source": bc.perimeter_source,
        "perimeter_events": [e.to_dict() for e in bc.perimeter_events],
    })  # fmt: skip
    emit(end)
    if plan is not None:
        plan = plan_from_dict(_round_trip(plan_to_dict(plan)))
    return build_report(_round_trip(header), plan, steps, final, end, obj=task.obj)
