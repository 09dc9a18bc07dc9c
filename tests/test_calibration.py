"""The camera's calibration checked by the task: estimator, locator, loop, helper."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from soibag.benchmarks.robustness import PoseErrorCamera
from soibag.errors import ControlFault
from soibag.frames import estimate_camera_correction
from soibag.loop import BaggingTask, GuardConfig, LoopConfig, Outcome, run_bagging
from soibag.loop.calibration import (
    CalibrationConfig,
    CameraCalibrator,
    calibrate_camera,
    check_correction,
    locate_held_rim,
)
from soibag.objects import catalogue
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim, SimDepthCamera

CAMERA = np.eye(4)
CAMERA[:3, :3] = Rotation.from_rotvec([math.pi, 0.0, 0.0]).as_matrix()
CAMERA[:3, 3] = [0.0, 0.0, 1.4]


def _error(t: np.ndarray, rv: np.ndarray) -> np.ndarray:
    E = np.eye(4)
    E[:3, :3] = Rotation.from_rotvec(rv).as_matrix()
    E[:3, 3] = t
    return E


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The closed-form rigid fit dst ≈ R src + t (4, 4)."""
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, cd - R @ cs
    return out


# -- the estimator ------------------------------------------------------------------------
def test_estimator_recovers_the_injected_pose_and_matches_kabsch() -> None:
    rng = np.random.default_rng(0)
    world = rng.uniform(-0.2, 0.2, (30, 3)) + np.array([0.0, 0.0, 0.3])
    reported = _error([0.012, -0.009, 0.006], [0.01, -0.02, 0.015]) @ CAMERA
    cam = (world - CAMERA[:3, 3]) @ CAMERA[:3, :3]  # the points in the true camera frame
    noisy = cam + rng.normal(0.0, 2e-4, cam.shape)
    est = estimate_camera_correction(world, noisy, reported)
    assert np.abs(est.T_world_camera[:3, 3] - CAMERA[:3, 3]).max() < 2e-3
    angle = Rotation.from_matrix(est.T_world_camera[:3, :3] @ CAMERA[:3, :3].T).magnitude()
    assert angle < 2e-3
    # the closed form on the same data: seen points (through the reported pose) -> world
    seen = noisy @ reported[:3, :3].T + reported[:3, 3]
    assert np.allclose(est.correction, _kabsch(seen, world), atol=1e-9)
    assert est.rms < 1e-3 < est.rms_before
    assert est.n_points == 30


def test_estimator_translation_only_and_anisotropic_weights() -> None:
    world = np.array([[0.0, 0.0, 0.3], [0.1, 0.0, 0.3], [0.0, 0.1, 0.3]])
    reported = _error([0.01, 0.02, -0.005], [0.0, 0.0, 0.0]) @ CAMERA
    cam = (world - CAMERA[:3, 3]) @ CAMERA[:3, :3]
    est = estimate_camera_correction(world[:1], cam[:1], reported, rotation=False)
    assert np.allclose(est.correction[:3, 3], [-0.01, -0.02, 0.005], atol=1e-12)
    assert est.translation == pytest.approx(math.hypot(0.01, 0.02, 0.005))
    # each point seen only across x or y (rank-2 information), together they span 3-D
    w = np.array([np.diag([0.0, 1.0, 1.0]), np.diag([1.0, 0.0, 1.0]), np.eye(3)])
    est2 = estimate_camera_correction(world, cam, reported, weights=w, rotation=False)
    assert np.allclose(est2.correction[:3, 3], [-0.01, -0.02, 0.005], atol=1e-12)


@pytest.mark.parametrize(
    ("world", "kwargs", "match"),
    [
        (np.zeros((2, 3)), {}, "needs at least 3"),
        (np.zeros((0, 3)), {"rotation": False}, "needs at least 1"),
        (np.c_[np.linspace(0, 1, 5), np.zeros(5), np.zeros(5)], {}, "collinear"),
    ],
)
def test_estimator_refuses_too_few_or_collinear(world: np.ndarray, kwargs: dict[str, object],
                                                match: str) -> None:  # fmt: skip
    with pytest.raises(ValueError, match=match):
        estimate_camera_correction(world, world, CAMERA, **kwargs)  # type: ignore[arg-type]


def test_estimator_bad_input() -> None:
    p = np.random.default_rng(1).normal(size=(5, 3))
    with pytest.raises(ValueError, match="same shape"):
        estimate_camera_correction(p, p[:4], CAMERA)
    with pytest.raises(ValueError, match="T_world_camera"):
        estimate_camera_correction(p, p, np.ones((4, 4)))
    with pytest.raises(ValueError, match="finite"):
        estimate_camera_correction(p, np.full((5, 3), np.nan), CAMERA)
    with pytest.raises(ValueError, match="unobserved"):
        estimate_camera_correction(p, p, CAMERA, weights=np.tile(np.diag([1.0, 1.0, 0.0]),
                                                                 (5, 1, 1)), rotation=False)
    with pytest.raises(ValueError, match="non-negative"):
        estimate_camera_correction(p, p, CAMERA, weights=-np.ones(5))
    # collinear but with a rotation prior: accepted
    line = np.c_[np.linspace(0, 1, 5), np.zeros(5), np.zeros(5)]
    est = estimate_camera_correction(line, line, np.eye(4), rotation_stiffness=1e-3)
    assert est.translation < 1e-12 and est.rotation < 1e-12


# -- locating the held rim in the simulator ------------------------------------------------
def _sim(name: str = "coffee_box", seed: int = 2) -> BagRimSim:
    return BagRimSim(**bagging_start(catalogue()[name], seed))


def test_locate_held_rim_on_the_simulator() -> None:
    sim = _sim()
    cam = SimDepthCamera(sim, rng=0)
    frame = cam.capture()
    from soibag.perception import rim_cloud

    cloud = rim_cloud(frame)
    cal = CameraCalibrator(held_offsets=sim.held_offsets())
    centres, tangents = cal.held(sim.poses())
    truth = sim.clamped_positions().mean(axis=1)
    cfg = CalibrationConfig()
    for g in range(2):
        sg = locate_held_rim(cloud, centres[g], tangents[g], window=cfg.window,
                             eye=frame.T_world_camera[:3, 3],
                             occluder_height=cfg.occluder_height, min_gap=cfg.min_gap)  # fmt: skip
        assert sg is not None
        err = sg.point - truth[g]
        n = np.cross([0.0, 0.0, 1.0], sg.tangent)
        assert abs(err @ n) < 0.002 and abs(err[2]) < 0.004 and abs(err @ sg.tangent) < 0.004
        # the calibrator's unchecked path finds the same sighting
        fast = locate_held_rim(cloud, centres[g], tangents[g], window=cfg.window,
                               eye=frame.T_world_camera[:3, 3],
                               occluder_height=cfg.occluder_height, min_gap=cfg.min_gap,
                               check=False)  # fmt: skip
        assert fast is not None
        np.testing.assert_allclose(fast.point, sg.point, atol=1e-12)
        assert (fast.gap, fast.n_points) == (sg.gap, sg.n_points)
    assert locate_held_rim(np.zeros((0, 3)), centres[0], tangents[0]) is None
    with pytest.raises(ValueError, match="cloud"):
        locate_held_rim(np.full((4, 3), np.nan), centres[0], tangents[0])
    with pytest.raises(ValueError, match="vertical"):
        locate_held_rim(cloud, centres[0], [0.0, 0.0, 1.0])



def test_locate_held_rim_fits_the_quadratic_a_reference_fit_does() -> None:
    # a rim curving in both the horizontal normal and the height, with a 2 cm gap (what
    # the gripper hides) about a point 3 mm off the expected one: the located point is
    # the quadratic through both sides at the gap's middle, as numpy.polyfit fits it
    rng = np.random.default_rng(4)
    t = np.array([0.6, 0.8, 0.0])
    n = np.array([-0.8, 0.6, 0.0])
    expected = np.array([0.1, -0.05, 0.3])
    s = np.concatenate([np.linspace(-0.028, -0.01, 9), np.linspace(0.01, 0.026, 8)]) + 0.003
    across = 0.002 + 0.4 * s**2 + rng.normal(0.0, 3e-4, s.size)
    up = -0.001 + 1.5 * s**2 + rng.normal(0.0, 3e-4, s.size)
    cloud = expected + s[:, None] * t + across[:, None] * n + up[:, None] * np.array([0, 0, 1.0])
    sg = locate_held_rim(cloud, expected, t, window=0.06)
    assert sg is not None
    mid = 0.003  # the gap's middle along t (its two sides are symmetric about it)
    assert sg.gap == pytest.approx(0.02, abs=1e-12)
    ref_n = np.polyval(np.polyfit(s - mid, across, 2), 0.0)
    ref_z = np.polyval(np.polyfit(s - mid, up, 2), 0.0)
    d = sg.point - expected
    assert d @ t == pytest.approx(mid, abs=1e-12)
    assert d @ n == pytest.approx(ref_n, abs=1e-12)
    assert d[2] == pytest.approx(ref_z, abs=1e-12)
    # both sides at only two positions along the segment: the quadratic is not
    # determined, and the minimum-norm least squares answers (no exception, no NaN)
    two = np.repeat(cloud[[0, -1]], 3, axis=0)
    flat = locate_held_rim(two, expected, t, window=0.06)
    assert flat is not None and np.all(np.isfinite(flat.point))


# -- calibrate_camera on the simulator -----------------------------------------------------
@pytest.mark.parametrize(
    ("name", "seed", "t_err", "r_err"),
    [
        ("coffee_box", 2, [0.010, -0.008, 0.004], [0.010, 0.015, -0.012]),
        ("grapefruit", 1, [-0.012, 0.006, -0.005], [-0.02, 0.005, 0.018]),
        ("canned_pineapple", 2, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
    ],
)
def test_calibrate_camera_measures_the_injected_offset(name: str, seed: int, t_err: list[float],
                                                      r_err: list[float]) -> None:  # fmt: skip
    sim = _sim(name, seed)
    inner = SimDepthCamera(sim, rng=seed)
    true_T = inner.T_world_camera
    cam = PoseErrorCamera(inner, t_err, r_err)
    r0 = sim.poses().copy()
    T, res = calibrate_camera(sim, cam, held_points=sim.held_offsets(), step=0.005)
    assert np.allclose(sim.poses(), r0, atol=1e-6)  # back at the start
    # the offset at the rim (where it matters): the true point vs where each pose puts it
    c = res.centroid
    q = np.linalg.inv(true_T) @ np.r_[c, 1.0]
    reported = cam.capture().T_world_camera
    before = float(np.linalg.norm((reported @ q)[:3] - c))
    after = float(np.linalg.norm((T @ q)[:3] - c))
    assert after < 0.004, (before, after)
    assert abs(res.translation - before) < 0.004
    if before > 0.01:
        assert after < 0.2 * before


def test_calibrate_camera_bad_input() -> None:
    sim = _sim()
    cam = SimDepthCamera(sim, rng=0)
    held = sim.held_offsets()
    with pytest.raises(TypeError, match="DepthCamera"):
        calibrate_camera(sim, object(), held_points=held)
    with pytest.raises(TypeError, match="DualArm"):
        calibrate_camera(object(), cam, held_points=held)
    with pytest.raises(ValueError, match="at least 4"):
        calibrate_camera(sim, cam, held_points=held, motions=np.zeros((2, 12)))
    line = np.zeros((6, 12))
    line[:, 0] = np.linspace(-0.005, 0.005, 6)
    with pytest.raises(ValueError, match="collinear"):
        calibrate_camera(sim, cam, held_points=held, motions=line)
    with pytest.raises(ValueError, match="held_offsets"):
        calibrate_camera(sim, cam, held_points=np.zeros((3, 3)))


def test_check_correction_bound_and_margin() -> None:
    world = np.random.default_rng(2).uniform(-0.1, 0.1, (10, 3))
    cam = (world - CAMERA[:3, 3]) @ CAMERA[:3, :3]
    far = estimate_camera_correction(world, cam, _error([0.06, 0.0, 0.0], [0, 0, 0]) @ CAMERA)
    with pytest.raises(ControlFault, match=r"off by 6\.0 cm") as info:
        check_correction(far, CalibrationConfig())
    assert info.value.kind == "camera_pose"
    near = estimate_camera_correction(world, cam, _error([0.01, 0.0, 0.0], [0, 0, 0]) @ CAMERA)
    assert 0.0 <= check_correction(near, CalibrationConfig()) < 0.003
    with pytest.raises(ValueError, match=r"calibration\.max_translation"):
        CalibrationConfig(max_translation=-1.0)


# -- the loop ------------------------------------------------------------------------------
def _run(t_err: list[float], r_err: list[float], name: str = "coffee_box",
         seed: int = 2, recorder: object = None,
         options: dict[str, object] | None = None) -> tuple[object, BagRimSim]:  # fmt: skip
    obj = catalogue()[name]
    sim = BagRimSim(**bagging_start(obj, seed))
    cam = PoseErrorCamera(SimDepthCamera(sim, rng=seed), t_err, r_err)
    config = LoopConfig(guards=GuardConfig(held_points=sim.held_offsets()))
    config = config.with_options(options or {})
    rep = run_bagging(sim, cam, BaggingTask(obj, 0.68, gamma=0.05), config=config, rng=seed,
                      recorder=recorder)  # type: ignore[arg-type]  # fmt: skip
    return rep, sim


# 40 sightings needed: more than the probe's 25 frames give, so the check comes while running
_LATE = {"calibration.min_frames": 40}


def test_a_camera_the_probe_cannot_check_is_checked_while_running(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from soibag.loop import RunRecorder

    path = tmp_path / "run.jsonl"
    with RunRecorder(path) as rec:
        rep, _ = _run([0.012, 0.0, 0.0], [0.0, 0.0, 0.0], recorder=rec, options=_LATE)
    records = [json.loads(line) for line in path.read_text().splitlines()]
    calib = next(r for r in records if r["type"] == "end")["calibration"]
    assert calib["checked"] and not calib["unchecked"]
    (cam,) = calib["cameras"]
    assert cam["corrected"] is False and cam["step"] >= 1  # measured while running
    assert abs(cam["translation"] - 0.012) < 0.004
    # not corrected: the whole measured offset widens the verdict's margin
    assert calib["margin"] >= cam["translation"]
    assert rep.verdict is not None  # type: ignore[attr-defined]
    replayed = RunRecorder.replay(path)
    assert replayed.success == rep.success  # type: ignore[attr-defined]
    # a large offset the probe could not see stops the run once it is measured
    big, _ = _run([0.06, 0.0, 0.0], [0.0, 0.0, 0.0], options=_LATE)
    assert big.outcome is Outcome.CAMERA_POSE, big.reason  # type: ignore[attr-defined]
    assert big.steps >= 1  # type: ignore[attr-defined]


def test_loop_corrects_a_small_offset_and_bags() -> None:
    d = 0.015 / math.sqrt(2.0)
    a = math.radians(1.5) / math.sqrt(2.0)
    rep, sim = _run([d, d, 0.0], [a, 0.0, a])
    from soibag.loop import judge_bagging

    truth = judge_bagging(sim.rim(), catalogue()["coffee_box"].bottom_vertices(), gamma=0.05)
    assert rep.success, rep.reason  # type: ignore[attr-defined]
    assert truth.success, truth.reason


def test_loop_refuses_a_large_offset_naming_it() -> None:
    rep, _ = _run([0.06, 0.0, 0.0], [0.0, 0.0, 0.0])
    assert not rep.success  # type: ignore[attr-defined]
    assert rep.outcome is Outcome.CAMERA_POSE  # type: ignore[attr-defined]
    assert "pose is off by" in rep.reason and " cm and " in rep.reason  # type: ignore[attr-defined]
    measured = float(rep.reason.split("off by ")[1].split(" cm")[0])  # type: ignore[attr-defined]
    assert abs(measured - 6.0) < 0.5


def test_correct_frame_moves_the_estimate_and_widens_the_margin() -> None:
    from soibag.loop import BaggingController
    from soibag.perception import rim_cloud

    obj = catalogue()["coffee_box"]
    sim = BagRimSim(**bagging_start(obj, 1000))
    bc = BaggingController(BaggingTask(obj, 0.68))
    x = bc.observe(rim_cloud(SimDepthCamera(sim, rng=0).capture()))
    C = np.eye(4)
    C[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.02]).as_matrix()
    C[:3, 3] = [0.01, -0.005, 0.002]
    before = bc.config.judge.enclose_margin
    bc.correct_frame(C, margin=0.004)
    np.testing.assert_allclose(bc.tracker.nodes, x @ C[:3, :3].T + C[:3, 3], atol=1e-12)
    assert bc.config.judge.enclose_margin == pytest.approx(before + 0.004)
    with pytest.raises(ValueError, match="correction"):
        bc.correct_frame(2.0 * np.eye(4))
    with pytest.raises(ValueError, match="margin"):
        bc.correct_frame(np.eye(4), margin=-1.0)
    bc.start(bc.tracker.nodes)
    with pytest.raises(ValueError, match="the run has started"):
        bc.correct_frame(np.eye(4))
    # while running only the margin can grow, in the controller's and the run's config
    assert bc.state is not None
    bc.widen_margin(0.002)
    assert bc.config.judge.enclose_margin == pytest.approx(before + 0.006)
    assert bc.state.config.judge.enclose_margin == pytest.approx(before + 0.006)
    for bad in (-1e-3, float("nan")):
        with pytest.raises(ValueError, match="margin"):
            bc.widen_margin(bad)


def test_determined_by_the_statistical_margin() -> None:
    import dataclasses

    from soibag.loop.calibration import CalibrationConfig, determined

    rng = np.random.default_rng(4)
    world = rng.normal(scale=0.1, size=(40, 3))
    est = estimate_camera_correction(world, world + 1e-4 * rng.normal(size=(40, 3)), np.eye(4))
    cfg = CalibrationConfig()
    stat = cfg.margin_sigmas * est.translation_std + cfg.residual_radius * est.rotation_std
    assert stat < cfg.max_uncertainty and determined(est, cfg)
    # 3 sigma of 4 mm is 12 mm of margin: more than the 1 cm allowed
    loose = dataclasses.replace(est, translation_std=0.004, rotation_std=0.0)
    assert not determined(loose, cfg)
    assert determined(loose, dataclasses.replace(cfg, max_uncertainty=0.013))
    assert not determined(dataclasses.replace(est, rotation_std=float("nan")), cfg)
    # a fit whose residuals are 4 normal_sigma (held points located on the wrong feature)
    # is 4 times less certain than its standard deviations say: 3 sigma of 1 mm passes
    # alone (3 mm), not with that factor (12 mm)
    tight = dataclasses.replace(est, translation_std=0.001, rotation_std=0.0, rms=0.0015)
    assert determined(tight, cfg)
    assert not determined(dataclasses.replace(tight, rms=4.0 * cfg.normal_sigma), cfg)


def test_keep_latest_bounds_the_frames_a_running_check_fits() -> None:
    """The check while running fits only the most recent frames, so its work per estimate
    stays bounded however long the run (CalibrationConfig.max_frames)."""
    cal = CameraCalibrator(held_offsets=np.zeros((2, 1, 3)))
    for k in range(50):
        cal.add(np.zeros((0, 3)), np.full(12, 0.001 * k), np.eye(4))
    cal.keep_latest(30)
    assert cal.n_frames == 30
    assert cal._frames[0][1][0] == pytest.approx(0.020)  # frames 20 … 49 are kept
    cal.keep_latest(100)  # more than there are: nothing dropped
    assert cal.n_frames == 30
    with pytest.raises(ValueError, match="n must be"):
        cal.keep_latest(0)
    assert CalibrationConfig().max_frames == 30
    with pytest.raises(ValueError, match=r"calibration\.max_frames"):
        CalibrationConfig(max_frames=0)


def test_an_undetermined_camera_is_rechecked_ever_less_often(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A camera whose pose stays undetermined is re-estimated after 5, then 10, 20, 40 …
    (at most 80) periods, not every 5: each estimate costs tens of ms in the cycle."""
    calls: list[int] = []

    def never(self: CameraCalibrator) -> Iterator[bool]:
        calls.append(self.n_frames)
        return
        yield False  # a generator, as estimate_steps is

    monkeypatch.setattr(CameraCalibrator, "estimate_steps", never)
    rep, _ = _run([0.012, 0.0, 0.0], [0.0, 0.0, 0.0], options=_LATE)
    steps = rep.steps  # type: ignore[attr-defined]
    due = [5, 15, 35, 75, 155, 235]
    assert len(calls) == 1 + sum(d < steps for d in due), (steps, calls)


def test_estimate_steps_is_estimate_a_frame_at_a_time() -> None:
    """The suspended estimate the loop runs a few frames per period gives the estimate."""
    obj = catalogue()["coffee_box"]
    sim = BagRimSim(**bagging_start(obj, 2))
    cam = PoseErrorCamera(SimDepthCamera(sim, rng=2), [0.012, 0.0, 0.0], [0.0, 0.0, 0.0])
    from soibag.perception import rim_cloud

    cal = CameraCalibrator(held_offsets=sim.held_offsets())
    added = []
    for k in range(12):
        sim.step(np.r_[0.0, 0.0, 0.002 * (k % 3 - 1), 0, 0, 0, 0.002 * (k % 2), 0, 0, 0, 0, 0])
        frame = cam.capture()
        added.append((rim_cloud(frame), sim.poses(), frame.T_world_camera))
        cal.add(*added[-1])
    steps, ends = cal.estimate_steps(), []
    while True:
        try:
            ends.append(next(steps))
        except StopIteration as done:
            stepped = done.value
            break
    passes = CalibrationConfig().passes
    # suspended after each frame it located (False), and before and after each fit (True:
    # a fit ends the caller's period): one to three fits per pass
    assert ends.count(False) == 12 * passes
    assert 2 * passes <= ends.count(True) <= 4 * passes  # a pre-fit step, 1-3 fits
    first_fit = ends.index(True)
    assert first_fit == 12 and ends[first_fit + 1] is True  # the pass's frames, then its fits
    cal2 = CameraCalibrator(held_offsets=sim.held_offsets())
    for f in added:
        cal2.add(*f)
    whole = cal2.estimate()
    assert whole is not None and stepped is not None
    np.testing.assert_allclose(stepped.correction, whole.correction, atol=1e-12)
    # every frame's sightings were kept from the first: none is located anew, only fitted
    again = list(cal.estimate_steps())
    assert again and all(again)
