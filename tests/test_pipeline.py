"""The closed bagging loop: success test, faults, recorder/replay, and one full run."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import ArrayLike

from soibag.errors import SoibagWarning
from soibag.frames import resample_ring
from soibag.hardware.protocols import CameraIntrinsics, RGBDFrame
from soibag.objects import catalogue
from soibag.pipeline import (
    BaggingController,
    BaggingTask,
    ControlFault,
    GateConfig,
    JacobianConfig,
    LoopConfig,
    ModelCheckConfig,
    Outcome,
    PathConfig,
    Phase,
    RunRecorder,
    judge_bagging,
    keep_grasp_distance,
    points_in_polygon,
    rim_penetration,
    rim_stretch,
    run_bagging,
    signed_clearance,
)
from soibag.scenarios import HARD_START, bagging_start
from soibag.sim import BagRimSim, SimDepthCamera

OBJ = catalogue()["coffee_box"]


def circle(r: float, z: float, n: int = 32, c: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    t = 2 * np.pi * np.arange(n) / n
    return np.column_stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t), np.full(n, z)])


# ---------------------------------------------------------------- success test


def test_points_in_polygon_against_hand_cases() -> None:
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    pts = np.array([[0.5, 0.5], [1.5, 0.5], [-0.1, 0.2], [0.99, 0.01]])
    assert points_in_polygon(pts, square).tolist() == [True, False, False, True]
    # a concave "C": the notch is outside
    c = np.array([[0, 0], [3, 0], [3, 1], [1, 1], [1, 2], [3, 2], [3, 3], [0, 3]], float)
    assert points_in_polygon(np.array([[2, 1.5], [0.5, 1.5]]), c).tolist() == [False, True]
    with pytest.raises(ValueError, match="polygon"):
        points_in_polygon(pts, square[:2])
    with pytest.raises(ValueError, match="finite"):
        points_in_polygon(np.array([[np.nan, 0.0]]), square)


def test_judge_bagging_criteria_by_hand() -> None:
    v = OBJ.bottom_vertices()  # 10 x 6 cm box bottom at z = 0.40
    z0 = OBJ.bottom_height
    # a 32-gon of circumradius R lies between the circles of radius R cos(π/32) and R
    r_in = 0.1 * math.cos(math.pi / 32)
    ok = judge_bagging(circle(0.1, z0 + 0.04), v, gamma=0.05)
    assert ok.success and ok.reason == "bagged" and ok.enclosed
    assert ok.clearance == pytest.approx(0.04, abs=1e-12)
    corner = float(np.linalg.norm(v[:, :2] - OBJ.centroid[:2], axis=1).max())
    assert r_in - corner <= ok.enclose_clearance <= 0.1 - corner
    low = judge_bagging(circle(0.1, z0 + 0.02), v, gamma=0.05)
    assert not low.success and low.enclosed
    assert low.reason == "the rim's lowest point is 2.0 cm above the bottom (needs 2.5 cm)"
    # off-centre: the far corners are outside, by their distance to the polygon
    off = judge_bagging(circle(0.1, z0 + 0.04, c=(0.12, 0.0)), v, gamma=0.05)
    far = float(np.linalg.norm(v[:, :2] - [0.12, 0.0], axis=1).max())
    assert not off.success and not off.enclosed
    assert far - 0.1 <= -off.enclose_clearance <= far - r_in
    ring = circle(0.1, 0.0, c=(0.12, 0.0))[:, :2]
    assert off.enclose_clearance == signed_clearance(v[:, :2], ring)
    assert off.reason == (
        f"a vertex of the object's bottom outline is {-off.enclose_clearance * 1e3:.1f} mm "
        "outside the rim"
    )
    # inside, but by less than the margin asked for
    tight = judge_bagging(circle(0.1, z0 + 0.04), v, gamma=0.05, enclose_margin=0.05)
    assert not tight.success and not tight.enclosed
    assert tight.enclose_clearance == ok.enclose_clearance
    assert tight.reason == (
        f"the rim encloses the object's bottom outline by only "
        f"{ok.enclose_clearance * 1e3:.1f} mm (needs 50.0 mm)"
    )
    assert judge_bagging(circle(0.1, z0 + 0.04), v, gamma=0.05, enclose_margin=0.04).success
    pen = judge_bagging(circle(0.1, z0 + 0.04), v, gamma=0.05, penetration=0.02)
    assert not pen.success and pen.reason == "the rim entered the object (20.0 mm)"
    st = judge_bagging(circle(0.1, z0 + 0.04), v, gamma=0.05, stretch=0.12)
    assert not st.success and st.reason == "the rim stretched by 12.0 %"
    # every failed criterion is named, in order, joined by "; "
    worst = judge_bagging(circle(0.1, z0 + 0.02, c=(0.12, 0.0)), v, gamma=0.05,
                          penetration=0.02, stretch=0.12)  # fmt: skip
    assert worst.reason.split("; ") == [off.reason, low.reason, pen.reason, st.reason]
    with pytest.raises(ValueError, match="rim"):
        judge_bagging(np.zeros((2, 3)), v, gamma=0.05)
    with pytest.raises(ValueError, match="finite"):
        judge_bagging(np.full((32, 3), np.nan), v, gamma=0.05)


def test_penetration_and_stretch_against_closed_forms() -> None:
    inside = np.array([[0.0, 0.0, 0.48], [0.2, 0.0, 0.48], [0.0, 0.2, 0.48]])
    # the box is 6 cm deep in y: its centre is 3 cm from the nearest face
    assert rim_penetration(inside, OBJ) == pytest.approx(0.03, abs=1e-9)
    assert rim_penetration(circle(0.2, 0.48), OBJ) == 0.0
    ring = circle(0.1, 0.0, n=64)
    chords = 64 * 2 * 0.1 * math.sin(math.pi / 64)
    assert rim_stretch(ring, 0.5) == pytest.approx(chords / 0.5 - 1.0, rel=1e-12)


def test_bagging_start_ranges() -> None:
    for seed in range(20):
        s = bagging_start(OBJ, seed)
        off = np.linalg.norm(s["center"][:2] - OBJ.centroid[:2])
        depth = OBJ.bottom_height - s["center"][2]
        assert HARD_START["offset"][0] <= off <= HARD_START["offset"][1]
        assert HARD_START["depth"][0] <= depth <= HARD_START["depth"][1]
        assert HARD_START["separation"][0] <= s["separation"] <= HARD_START["separation"][1]
    assert bagging_start(OBJ, 3)["center"].tolist() == bagging_start(OBJ, 3)["center"].tolist()
    assert "rng" not in bagging_start(OBJ, 3, randomise_bag=False)
    with pytest.raises(TypeError, match="obj"):
        bagging_start("coffee_box", 0)  # type: ignore[arg-type]


def test_task_and_config_validation() -> None:
    with pytest.raises(TypeError, match="obj"):
        BaggingTask("box", 0.68)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="perimeter"):
        BaggingTask(OBJ, -0.68)
    with pytest.raises(ValueError, match="n_x"):
        BaggingTask(OBJ, 0.68, n_x=2)
    with pytest.raises(ValueError, match=r"jacobian\.broyden_gain \(gain\) must be in \(0, 1\]"):
        LoopConfig(jacobian=JacobianConfig(broyden_gain=1.5))
    with pytest.raises(ValueError, match=r"^path\.waypoint_tol \(m\) must be positive, got -1\.0$"):
        PathConfig(waypoint_tol=-1.0)
    with pytest.raises(ValueError, match=r"path\.waypoint_tol"):
        LoopConfig().with_options({"path.waypoint_tol": 0.0})
    with pytest.raises(TypeError, match="gate must be a GateConfig"):
        LoopConfig(gate=0.1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="supervisor"):
        LoopConfig(supervisor="nope")
    # dotted names replace one field and keep the rest
    cfg = LoopConfig().with_options({"gate.enabled": False, "goal.tol": 0.01, "supervisor": "path"})
    assert cfg.gate.enabled is False and cfg.goal.tol == 0.01 and cfg.supervisor == "path"
    assert cfg.gate.fraction == GateConfig().fraction and cfg.path == LoopConfig().path
    with pytest.raises(ValueError, match=r"unknown field 'gate\.nope'.*enabled"):
        LoopConfig().with_options({"gate.nope": 1})
    with pytest.raises(ValueError, match=r"unknown section 'nope'.*path"):
        LoopConfig().with_options({"nope.tol": 1})
    assert "BaggingTask(" in repr(BaggingTask(OBJ, 0.68)) and "\n" not in repr(LoopConfig())


# ---------------------------------------------------------------- fakes


class LinearBag:
    """A rim that moves rigidly with the mean of the two grasps (a DualArm)."""

    def __init__(self, rim: np.ndarray) -> None:
        self.r = np.zeros(12)
        self.r[0:3] = rim[0] + [0, 0, 0.03]
        self.r[6:9] = rim[len(rim) // 2] + [0, 0, 0.03]
        self.base = rim.copy()
        self.r0 = self.r.copy()
        self.stopped = 0
        self.sent: list[np.ndarray] = []

    def rim(self) -> np.ndarray:
        shift = 0.5 * ((self.r[0:3] - self.r0[0:3]) + (self.r[6:9] - self.r0[6:9]))
        return self.base + shift

    def poses(self) -> np.ndarray:
        return self.r.copy()

    def step(self, u: ArrayLike) -> None:
        u = np.asarray(u, float)
        self.sent.append(u)
        self.r = self.r + u

    def stop(self) -> None:
        self.stopped += 1


class CloudCamera:
    """A DepthCamera whose frames deproject to the bag's rim (an exact synthetic view)."""

    def __init__(self, bag: LinearBag, *, nan_after: int | None = None) -> None:
        self.bag = bag
        self.k = 0
        self.nan_after = nan_after
        self.intr = CameraIntrinsics(width=320, height=240, fx=200.0, fy=200.0, cx=160, cy=120)

    def capture(self) -> RGBDFrame:
        self.k += 1
        pts = resample_ring(self.bag.rim(), 600)
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down
        T[:3, 3] = [0.0, 0.0, 1.4]
        cam = (pts - T[:3, 3]) @ T[:3, :3]  # world -> camera (R orthonormal)
        u = np.round(cam[:, 0] / cam[:, 2] * 200 + 160).astype(int)
        v = np.round(cam[:, 1] / cam[:, 2] * 200 + 120).astype(int)
        color = np.zeros((240, 320, 3), np.uint8)
        depth = np.zeros((240, 320), np.float32)
        color[v, u] = (30, 200, 60)
        depth[v, u] = cam[:, 2]
        return RGBDFrame(
            color=color, depth=depth, intrinsics=self.intr, T_world_camera=T, stamp=float(self.k)
        )


class StaleCamera(CloudCamera):
    def capture(self) -> RGBDFrame:
        frame = super().capture()
        if self.k > 4:
            return RGBDFrame(frame.color, frame.depth, frame.intrinsics, frame.T_world_camera, 4.0)
        return frame


class DeadCamera(CloudCamera):
    def capture(self) -> RGBDFrame:
        if self.k >= 3:
            raise TimeoutError("no frame from the camera for 1 s")
        return super().capture()


class BlindCamera(CloudCamera):
    def capture(self) -> RGBDFrame:
        frame = super().capture()
        if self.k > 3:  # the rim leaves the view: lost track
            frame.color[:] = 0
        return frame


class FailingArm(LinearBag):
    def __init__(self, rim: np.ndarray, after: int) -> None:
        super().__init__(rim)
        self.after = after

    def step(self, u: ArrayLike) -> None:
        if len(self.sent) >= self.after:
            raise RuntimeError("arm fault: joint limit")
        super().step(u)


class BadController:
    """A controller (a ShapeController) that sends the same command whatever it sees."""

    horizon = 3
    follows_path = True

    def __init__(self, u: np.ndarray) -> None:
        self.u = u

    def reset(self) -> None:
        pass

    def solve(self, x: Any, J: Any, targets: Any) -> Any:
        from soibag.control import MPCSolution

        return MPCSolution(
            u=self.u,
            u_seq=np.zeros((3, 12)),
            predicted=np.asarray(targets),
            cost=0.0,
            status="ok",
            solve_time_s=0.0,
        )


def start_rim() -> np.ndarray:
    return circle(0.105, OBJ.bottom_height - 0.1, n=64, c=(0.06, 0.0))


TASK = BaggingTask(OBJ, 0.66)


def fault_run(arm: Any, camera: Any, **kw: Any) -> Any:
    rep = run_bagging(arm, camera, TASK, max_steps=kw.pop("max_steps", 30), rng=0, **kw)
    assert not rep.success
    assert arm.stopped >= 1
    return rep


def test_fault_camera_raises() -> None:
    bag = LinearBag(start_rim())
    rep = fault_run(bag, DeadCamera(bag))
    assert "TimeoutError" in rep.reason and rep.steps == 0


def test_fault_camera_stops_delivering_frames() -> None:
    bag = LinearBag(start_rim())
    rep = fault_run(bag, StaleCamera(bag))
    assert "stopped delivering frames" in rep.reason


def test_fault_lost_track_sends_nothing_after() -> None:
    bag = LinearBag(start_rim())
    rep = fault_run(bag, BlindCamera(bag))
    assert "lost track" in rep.reason
    # nothing was sent after the frames went blind (the probe's 48 moves came first)
    assert len(bag.sent) <= 48


def test_fault_arm_raises() -> None:
    arm = FailingArm(start_rim(), after=50)
    rep = fault_run(arm, CloudCamera(arm))
    assert "arm fault" in rep.reason


@pytest.mark.parametrize(
    ("u", "match"), [(np.full(12, np.nan), "bad command"), (np.zeros(11), "bad command")]
)
def test_fault_controller_bad_command(u: np.ndarray, match: str) -> None:
    bag = LinearBag(start_rim())
    n_before = 48  # the probe: 12 DoF, 4 moves each
    rep = fault_run(bag, CloudCamera(bag), controller=BadController(u))
    assert match in rep.reason
    assert len(bag.sent) == n_before  # no command of the controller was sent


def test_fault_plan_fails() -> None:
    bag = LinearBag(start_rim())
    rep = fault_run(bag, CloudCamera(bag), config=LoopConfig(planner="nope"))
    assert "planning failed" in rep.reason


def test_controller_refuses_bad_data() -> None:
    bc = BaggingController(TASK, controller="mpc")
    x = circle(0.1, 0.3)
    with pytest.raises(ControlFault, match=r"Jacobian has shape \(95, 12\)"):
        bc.set_jacobian(np.zeros((95, 12)))
    with pytest.raises(ControlFault, match=r"Jacobian holds NaN or infinite"):
        bc.set_jacobian(np.full((96, 12), np.nan))
    with pytest.raises(ControlFault, match="no Jacobian"):
        bc.step(x, np.zeros(12), estimated=True)
    bc.set_jacobian(np.ones((96, 12)))
    with pytest.raises(ControlFault, match="poses"):
        bc.step(x, np.zeros(11), estimated=True)
    with pytest.raises(ControlFault, match=r"rim estimate holds NaN or infinite"):
        bc.step(np.full((32, 3), np.nan), np.zeros(12), estimated=True)
    with pytest.raises(ControlFault, match=r"shape \(31, 3\)"):
        bc.step(np.zeros((31, 3)), np.zeros(12), estimated=True)
    with pytest.raises(ControlFault, match="lost track") as lost:
        bc.step(np.zeros((0, 3)), np.zeros(12))
    assert lost.value.kind == "lost_track"
    assert bc.state is None and bc.outcome is None  # nothing started on bad data
    with pytest.raises(TypeError, match="task"):
        BaggingController("task")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown controller"):
        BaggingController(TASK, controller="nope")


def _partial_controller(missing: str) -> object:
    """A BadController's class without the protocol member ``missing``."""
    members: dict[str, Any] = {
        "horizon": 3,
        "follows_path": True,
        "reset": BadController.reset,
        "solve": BadController.solve,
        "__init__": BadController.__init__,
    }
    del members[missing]
    return type("Partial", (), members)(np.zeros(12))


@pytest.mark.parametrize("missing", ["reset", "follows_path", "solve", "horizon"])
def test_a_controller_missing_a_protocol_member_is_refused(missing: str) -> None:
    ctrl = _partial_controller(missing)
    with pytest.raises(TypeError, match=rf"Partial does not implement .*missing {missing}$"):
        BaggingController(TASK, controller=ctrl)  # type: ignore[arg-type]
    bag = LinearBag(start_rim())
    with pytest.raises(TypeError, match=f"missing {missing}"):  # before anything moves
        run_bagging(bag, CloudCamera(bag), TASK, controller=ctrl)  # type: ignore[arg-type]
    assert bag.sent == []


def test_a_controller_with_a_bad_protocol_member_is_refused() -> None:
    for name, value, match in (("horizon", 0, "horizon must be an int >= 1"),
                               ("horizon", True, "horizon must be an int >= 1"),
                               ("follows_path", "yes", "follows_path must be a bool"),
                               ("reset", None, "reset must be callable")):  # fmt: skip
        ctrl = BadController(np.zeros(12))
        setattr(ctrl, name, value)
        with pytest.raises(TypeError, match=match):
            BaggingController(TASK, controller=ctrl)


def test_the_supervisor_follows_the_controller() -> None:
    # "auto": G for a controller that follows a path, static x† then x* for a servo law
    assert BaggingController(TASK, controller="mpc").phase is Phase.FOLLOW_PATH
    assert BaggingController(TASK, controller="ibvs").phase is Phase.SERVO_PRE_BAGGING
    assert BaggingController(TASK, controller="ssvs").phase is Phase.SERVO_PRE_BAGGING
    path = LoopConfig(supervisor="path")
    assert BaggingController(TASK, controller="ibvs", config=path).phase is Phase.FOLLOW_PATH
    servo = LoopConfig(supervisor="servo")
    assert BaggingController(TASK, controller="mpc", config=servo).phase is Phase.SERVO_PRE_BAGGING
    # a servo run plans nothing and runs only the servo phases
    bag = LinearBag(start_rim())
    rep = run_bagging(bag, CloudCamera(bag), TASK, controller="ibvs", max_steps=20, rng=0)
    assert rep.plan is None and rep.steps > 0 and len(rep.phases) == rep.steps
    assert rep.phases[0] is Phase.SERVO_PRE_BAGGING
    assert set(rep.phases) <= {Phase.SERVO_PRE_BAGGING, Phase.SERVO_GOAL}
    # the same law along G under our supervisor
    bag = LinearBag(start_rim())
    rep = run_bagging(bag, CloudCamera(bag), TASK, controller="ibvs", max_steps=20, rng=0,
                      config=path)  # fmt: skip
    assert rep.plan is not None and rep.plan.success
    assert rep.phases[0] is Phase.FOLLOW_PATH
    assert not set(rep.phases) & {Phase.SERVO_PRE_BAGGING, Phase.SERVO_GOAL}


def test_run_bagging_bad_arguments() -> None:
    bag = LinearBag(start_rim())
    with pytest.raises(TypeError, match="task"):
        run_bagging(bag, CloudCamera(bag), "task")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="DualArm"):
        run_bagging(object(), CloudCamera(bag), TASK)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_steps"):
        run_bagging(bag, CloudCamera(bag), TASK, max_steps=-1)


# ---------------------------------------------------------------- recorder


def test_recorded_run_replays_to_the_same_report(tmp_path: Path) -> None:
    bag = LinearBag(start_rim())
    path = tmp_path / "run.jsonl"
    with RunRecorder(path) as rec:
        rep = run_bagging(bag, CloudCamera(bag), TASK, max_steps=25, rng=0, recorder=rec)
    assert rep.steps > 0
    again = RunRecorder.replay(path)
    for f in (
        "success",
        "outcome",
        "phases",
        "reason",
        "steps",
        "final_error",
        "controller",
        "n_replans",
        "time_s",
        "timings",
        "timings_p95",
        "setup_s",
        "verdict",
    ):
        assert getattr(again, f) == getattr(rep, f), f
    for f in ("estimates", "errors", "commands"):
        np.testing.assert_array_equal(getattr(again, f), getattr(rep, f))
    assert rep.plan is not None and again.plan is not None
    np.testing.assert_array_equal(again.plan.waypoints, rep.plan.waypoints)
    assert again.plan.message == rep.plan.message
    # what the file holds: a phase per step, the outcome at the end, each record's line
    records = RunRecorder.load(path)
    assert [r["line"] for r in records] == list(range(1, len(records) + 1))
    steps = [r for r in records if r["type"] == "step"]
    assert tuple(Phase(r["phase"]) for r in steps) == rep.phases and len(steps) == rep.steps
    assert records[-1]["type"] == "end" and records[-1]["outcome"] == rep.outcome.value
    assert rep.success == (rep.outcome is Outcome.BAGGED)
    # a crash: the file cut in the middle of a line still replays what it holds
    text = path.read_text().splitlines()
    cut = tmp_path / "cut.jsonl"
    cut.write_text("\n".join(text[:5]) + "\n" + text[5][:40])
    with pytest.warns(SoibagWarning, match="skipping unreadable line 6"):
        part = RunRecorder.replay(cut)
    assert not part.success and "interrupted" in part.reason and part.steps == 3
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"type": "step"}\n')
    with pytest.raises(ValueError, match="start"):
        RunRecorder.replay(bad)


# ---------------------------------------------------------------- the full loop


@pytest.mark.parametrize("seed", [1000, 1007])
def test_full_loop_bags_the_coffee_box_from_a_hard_start(seed: int) -> None:
    """MPC from a hard start on the simulator; the camera-side verdict vs the truth.

    Not one seed's luck: the coffee box bags from every hard start tried (bags 1000–1011,
    12 of 12, 40–130 steps); two of them run here.
    """
    sim = BagRimSim(**bagging_start(OBJ, seed))
    camera = SimDepthCamera(sim, rng=0)
    rep = run_bagging(sim, camera, BaggingTask(OBJ, 0.68), controller="mpc", rng=0)
    assert rep.success, rep.reason
    assert rep.outcome is Outcome.BAGGED and rep.reason == "bagged"
    assert rep.verdict is not None and rep.verdict.success
    # our supervisor, from the path toward the goal (the rim may reach the last waypoint
    # and the goal on the same frame, so the last command sent may still be the path's)
    assert len(rep.phases) == rep.steps
    assert rep.phases[0] is Phase.FOLLOW_PATH
    assert rep.phases[-1] in (Phase.FOLLOW_PATH, Phase.AT_GOAL)
    assert set(rep.phases) <= {Phase.FOLLOW_PATH, Phase.HOLD_GATE, Phase.PLACE, Phase.AT_GOAL}
    truth = sim.rim()
    v = OBJ.bottom_vertices()
    # the same criteria on the simulator's ground truth (1 cm tube + tracking allowance)
    assert points_in_polygon(v[:, :2], truth[:, :2]).all()
    assert truth[:, 2].min() - OBJ.bottom_height >= 0.5 * 0.05 - 0.005
    assert np.all(OBJ.signed_distance(truth) > -0.002)
    assert abs(sim.strain) < 0.01
    # the tracked rim is close to the truth at the end
    dense = resample_ring(truth, 2000)
    err = np.linalg.norm(rep.estimates[-1][:, None] - dense[None], axis=2).min(axis=1)
    assert np.median(err) < 0.005
    assert rep.steps > 10 and rep.plan is not None and rep.plan.success
    assert set(rep.timings) >= {"capture", "perception", "tracking", "control", "cycle"}


def test_an_object_at_the_origin_warns_and_names_the_workspace_bound() -> None:
    """The first-hour trap: an object placed at the origin leaves the bag hanging below
    z = 0, outside the default workspace.  Set-up warns (WorkspaceWarning, naming the
    grasps, the axis and the bound) before the probe; the probe's failure names the same
    bound; with a workspace that holds the grasps the same start bags."""
    import dataclasses

    from soibag.errors import WorkspaceWarning
    from soibag.loop import GuardConfig
    from soibag.loop.guards import default_limits

    obj = OBJ.translated([0.0, 0.0, -OBJ.bottom_height])  # bottom centre at the origin
    sim = BagRimSim(0.68, obj=obj, rng=0)
    z = sim.poses()[[2, 8]]
    assert np.all(z < 0.0)  # the grasps hang below the object
    with pytest.warns(WorkspaceWarning) as rec:
        rep = run_bagging(sim, SimDepthCamera(sim, rng=0), BaggingTask(obj, 0.68), rng=0,
                          max_steps=5)  # fmt: skip
    assert len(rec) == 1 and rec[0].filename == __file__  # the user's call
    text = str(rec[0].message)
    assert f"the left tool point's z = {z[0]:.4g} m is below workspace_min z = 0 m" in text
    assert f"the right tool point's z = {z[1]:.4g} m is below workspace_min z = 0 m" in text
    assert rep.outcome is Outcome.FAULT and rep.steps == 0
    assert rep.reason.startswith("RobotError: probe of pose entry 2 (left z) moved 0 ")
    assert "is below workspace_min z = 0 m" in rep.reason
    # the remedy the messages name: a workspace that holds the grasps
    sim = BagRimSim(0.68, obj=obj, rng=0)
    limits = dataclasses.replace(default_limits(0.68), workspace_min=np.array([-1, -1, -0.5]))
    bc = BaggingController(BaggingTask(obj, 0.68), config=LoopConfig(
        guards=GuardConfig(limits=limits)))  # fmt: skip
    assert bc.check_workspace(sim.poses()) == []
    rep = run_bagging(sim, SimDepthCamera(sim, rng=0), BaggingTask(obj, 0.68), rng=0,
                      config=LoopConfig(guards=GuardConfig(limits=limits)))  # fmt: skip
    assert rep.success, rep.reason


def test_check_workspace_bad_input() -> None:
    from soibag.errors import WorkspaceWarning

    bc = BaggingController(TASK)
    with pytest.raises(ControlFault, match="poses"):
        bc.check_workspace(np.zeros(11))
    with pytest.raises(ControlFault, match="poses"):
        bc.check_workspace(np.full(12, np.nan))
    inside = np.array([-0.1, 0.0, 0.3, 0.0, 0.0, 0.0, 0.1, 0.0, 0.3, 0.0, 0.0, 0.0])
    assert bc.check_workspace(inside) == []
    outside = inside.copy()
    outside[6] = 1.2
    with pytest.warns(WorkspaceWarning, match="the right tool point's x = 1.2 m is above "
                      "workspace_max x = 1 m"):  # fmt: skip
        assert len(bc.check_workspace(outside)) == 1
    unknown = BaggingController(BaggingTask(OBJ, None))
    with pytest.raises(ControlFault, match="perimeter is not measured"):
        unknown.check_workspace(inside)


def test_straight_raise_from_a_hard_start_fails() -> None:
    """The hard start is hard: raising both arms straight up does not bag the box."""
    from soibag.benchmarks.closed_loop import StraightRaise

    sim = BagRimSim(**bagging_start(OBJ, 1000))
    rep = run_bagging(
        sim,
        SimDepthCamera(sim, rng=0),
        BaggingTask(OBJ, 0.68),
        controller=StraightRaise(32),
        rng=0,
        max_steps=60,
    )
    assert not rep.success
    truth = sim.rim()
    enclosed = points_in_polygon(OBJ.bottom_vertices()[:, :2], truth[:, :2]).all()
    high = truth[:, 2].min() - OBJ.bottom_height >= 0.025
    assert not (enclosed and high)


def test_plot_bagging_run_draws_the_recorded_rims(tmp_path: Path) -> None:
    from soibag.plot import plot_bagging_run

    bag = LinearBag(start_rim())
    path = tmp_path / "run.jsonl"
    with RunRecorder(path) as rec:
        rep = run_bagging(bag, CloudCamera(bag), TASK, max_steps=12, rng=0, recorder=rec)
    fig = plot_bagging_run(path, OBJ, snapshots=3)
    ax3d, ax_err = fig.axes[0], fig.axes[1]
    rims = [ln for ln in ax3d.get_lines() if str(ln.get_label()).startswith("rim, step")]
    assert len(rims) == 3
    first = rims[0].get_data_3d()
    np.testing.assert_allclose(first[0][:-1], rep.estimates[0][:, 0] * 100)
    np.testing.assert_allclose(ax_err.get_lines()[0].get_ydata(), rep.errors * 100)
    fig.savefig(tmp_path / "f.png")
    with pytest.raises(ValueError, match="snapshots"):
        plot_bagging_run(rep, snapshots=1)


def test_polygon_distance_against_dense_sampling() -> None:
    from soibag.pipeline import polygon_distance

    rng = np.random.default_rng(0)
    poly = circle(0.1, 0.0, n=7)[:, :2]
    pts = rng.uniform(-0.05, 0.05, (20, 2))
    t = np.linspace(0.0, 1.0, 20001)[:, None]
    dense = np.vstack(
        [a + t * (b - a) for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True)]
    )
    brute = np.linalg.norm(pts[:, None] - dense[None], axis=2).min()
    assert polygon_distance(pts, poly) == pytest.approx(brute, abs=1e-6)


def test_grasp_distance_guard_keeps_the_raise() -> None:
    from soibag.hardware.safety import SafetyLimits, saturate
    from soibag.pipeline import GuardConfig

    limits = SafetyLimits(0.01, 0.05, max_grasp_distance=0.30)
    margin = GuardConfig().grasp_margin
    r = np.zeros(12)
    r[0:3] = [-0.1499, 0.0, 0.4]
    r[6:9] = [0.1499, 0.0, 0.4]  # 0.2998 apart: at the limit
    u = np.zeros(12)
    u[[0, 6]] = [-0.004, 0.004]  # pull apart
    u[[2, 8]] = 0.005  # and raise
    assert np.all(saturate(u, limits, r)[[2, 8]] < 0.001)  # saturate alone all but stops it
    kept = saturate(keep_grasp_distance(u, r, 0.30, margin), limits, r)
    assert kept[2] == pytest.approx(0.005) and kept[8] == pytest.approx(0.005)
    new = r + kept
    # by hand: the pull is cut to end the margin short of the limit, split between the arms
    assert np.linalg.norm(new[6:9] - new[0:3]) == pytest.approx(0.30 - margin, abs=1e-12)
    assert kept[0] == pytest.approx(-kept[6]) and kept[0] > -0.004
    far = u.copy()
    far[[0, 6]] = [0.001, -0.001]  # moving together is untouched
    np.testing.assert_array_equal(keep_grasp_distance(far, r, 0.30, margin), far)
    # the loop's guard does the same (the arms 10 cm clear of the box: nothing else cuts)
    bc = BaggingController(TASK, config=LoopConfig(guards=GuardConfig(limits=limits)))
    guarded = bc.guard.apply(u, r)
    assert guarded[2] == pytest.approx(0.005) and guarded[8] == pytest.approx(0.005)
    np.testing.assert_allclose(guarded, kept, atol=1e-15)


RISE = np.r_[0.0, 0.0, 0.005, [0.0] * 9]  # the left arm 5 mm up


def model_check_run(
    plant: str, n: int, *, until_probe: bool = False, **model: Any
) -> tuple[BaggingController, list[int]]:
    """``n`` steps of a controller sending one fixed rise; returns the steps asking a probe.

    ``Ĵ`` says the left arm's rise lifts every keypoint as much (5 mm a step toward the
    path's next waypoint, 5 cm up).  ``plant="linear"`` moves the rim exactly so;
    ``plant="frozen"`` does not move it at all (the estimate promises progress that never
    comes).  No Broyden update (``broyden_min_step`` huge), no gate.  A request is
    answered by re-probing (``set_jacobian`` with the same ``Ĵ``), or with
    ``until_probe`` ends the run, the request pending.
    """
    from soibag.planning import SOIPlan

    config = LoopConfig(gate=GateConfig(enabled=False), model=ModelCheckConfig(**model),
                        jacobian=JacobianConfig(broyden_min_step=1.0))  # fmt: skip
    bc = BaggingController(TASK, controller=BadController(RISE), config=config)
    up = np.array([0.0, 0.0, 0.05])
    x0 = circle(0.105, OBJ.bottom_height - 0.2)
    G = np.stack([x0 + k * up for k in range(6)])
    # a plan given before the first step is the one followed (no planner call)
    bc.plan_result = SOIPlan(
        pre_bagging=G[:3], bagging=G[2:], waypoints=G, success=True, time_s=0.0
    )
    J = np.zeros((96, 12))
    J[2::3, 2] = 1.0
    bc.set_jacobian(J)
    x, r, asked = x0.copy(), np.zeros(12), []
    for k in range(n):
        u = bc.step(x, r, estimated=True)
        if bc.wants_probe:
            asked.append(k)
            if until_probe:
                break
            bc.set_jacobian(J)  # what run_bagging does after probing
            assert not bc.wants_probe
        r = r + u
        if plant == "linear":
            x = x + (J @ u).reshape(-1, 3)
    return bc, asked


def test_model_check_reprobes_an_estimate_whose_promise_does_not_come() -> None:
    # the regression (triangular prism, bagging_start seed 2454223819): Ĵ kept promising
    # progress toward the held x† while the rim went away from it; the loop gave up.
    # By hand: each command promises 5 mm (the rim is 5 cm below its target) and the
    # frozen rim makes 0 mm; after window = 15 judged commands the window promises
    # 75 mm > min_predicted with a ratio 0 < 1/4: the 16th step (k = 15) asks for a probe.
    window = ModelCheckConfig().window
    bc, asked = model_check_run("frozen", 2 * window + 2)
    # the window restarts after each probe: the command of that frame is not judged, so
    # the next 15 judged commands are those of k = 16 … 30, asked at k = 31
    assert asked == [window, 2 * window + 1]
    assert bc.n_reprobes == 2
    # a budget of one probe is kept
    bc, asked = model_check_run("frozen", 3 * window, max_reprobes=1)
    assert asked == [window] and bc.n_reprobes == 1
    bc, asked = model_check_run("frozen", 3 * window, max_reprobes=0)
    assert asked == [] and bc.n_reprobes == 0
    # a shorter window asks sooner
    bc, asked = model_check_run("frozen", 3 * window, max_reprobes=1, window=5)
    assert asked == [5]


def test_model_check_leaves_an_estimate_that_predicts_the_plant() -> None:
    # the rim moves exactly as Ĵ u says: realised / predicted = 1 ≥ 1/4, never a probe
    bc, asked = model_check_run("linear", 3 * ModelCheckConfig().window)
    assert asked == [] and bc.n_reprobes == 0
    # the rim did follow the path (the check did not hide a still rim)
    assert bc.index >= 3


def test_model_check_config_validation() -> None:
    with pytest.raises(ValueError, match=r"model\.max_reprobes \(probes\)"):
        ModelCheckConfig(max_reprobes=-1)
    with pytest.raises(ValueError, match=r"model\.min_agreement"):
        ModelCheckConfig(min_agreement=-0.5)
    with pytest.raises(ValueError, match=r"model\.min_agreement"):
        ModelCheckConfig(min_agreement=1.0)
    with pytest.raises(TypeError, match=r"model\.max_reprobes"):
        ModelCheckConfig(max_reprobes=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"model\.window"):
        LoopConfig().with_options({"model.window": 0})


def test_offer_jacobian_takes_a_probe_only_if_it_explains_the_recent_motions() -> None:
    # the regression (grapefruit, bagging_start seed 1734663679): the model check fired
    # during the rise, the re-probed slope explained the last 15 measured motions worse
    # (415 vs 375 mm) than the Broyden estimate, and following it narrowed the grasps
    # from 0.29 to 0.19 m: the rim never encircled the outline.  Reference by hand: on
    # the linear plant Δx = J Δr, J has residual exactly 0 over the recorded motions and
    # the zero matrix has Σ‖Δx‖ > 0; on the frozen plant Δx = 0, the other way round.
    n = 6
    bc, _ = model_check_run("linear", n)
    assert bc.jacobian is not None
    J = np.asarray(bc.jacobian.J).copy()
    bad = np.zeros_like(J)
    assert bc.model.n_motions == n - 1  # a motion between each pair of steps
    assert bc.offer_jacobian(bad) is False  # worse than the estimate: kept
    np.testing.assert_array_equal(bc.jacobian.J, J)
    assert not bc.wants_probe
    # no motion spans the probe: the next step records none, the one after it one
    x, r = bc.estimate, np.full(12, 0.01)  # the probe left the arms elsewhere
    assert x is not None
    bc.step(x + 0.01, r, estimated=True)
    assert bc.model.n_motions == n - 1
    bc.step(x + 0.01, r, estimated=True)
    assert bc.model.n_motions == n
    bc.set_jacobian(bad)  # now the estimate is the wrong one
    assert bc.offer_jacobian(J) is True
    np.testing.assert_allclose(bc.jacobian.J, J, atol=0.0)
    # a request the frozen plant raised: the zero matrix explains it, Ĵ does not
    bc, asked = model_check_run("frozen", 40, until_probe=True)
    assert asked == [ModelCheckConfig().window] and bc.wants_probe
    assert bc.offer_jacobian(bad) is True and not bc.wants_probe
    np.testing.assert_array_equal(bc.jacobian.J, bad)
    assert bc.offer_jacobian(J) is False
    np.testing.assert_array_equal(bc.jacobian.J, bad)
    with pytest.raises(ControlFault, match="shape"):
        bc.offer_jacobian(np.zeros((95, 12)))
    with pytest.raises(ControlFault, match="NaN or infinite"):
        bc.offer_jacobian(np.full((96, 12), np.nan))
    fresh = BaggingController(TASK)
    with pytest.raises(ControlFault, match="no current"):
        fresh.offer_jacobian(J)


def test_loop_config_tracker_config_is_checked_and_used() -> None:
    from soibag.pipeline import BaggingController, BaggingTask, LoopConfig
    from soibag.spr_gmm import SPRConfig

    with pytest.raises(TypeError, match="tracker_config must be an SPRConfig"):
        LoopConfig(tracker_config={"iterations": 5})  # type: ignore[arg-type]
    cfg = LoopConfig(tracker_config=SPRConfig(iterations=7))
    ctrl = BaggingController(BaggingTask(catalogue()["coffee_box"], 0.68), config=cfg)
    assert ctrl.tracker.config.iterations == 7
