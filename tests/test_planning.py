"""Tests of soibag.planning: the rim space, the geodesic, plan_soi_path and its registry."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from helpers import N_X, OMEGA, grapefruit_soi
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from soibag.cbirrt import PlanResult
from soibag.ellipse_fit import bagging_soi
from soibag.errors import PlanningFailed, UnitsWarning
from soibag.frames import align_ring
from soibag.objects import catalogue
from soibag.planning import (
    PlannerConfig,
    ProjectionConfig,
    RimNode,
    RimSpace,
    SamplingConfig,
    SOIPlan,
    manifold_interpolate,
    plan_soi_path,
    planner_names,
    register_planner,
)
from soibag.scenarios import PlanningCase, initial_rim, planning_cases
from soibag.scene import Box, Scene
from soibag.stable_projection import project_stable

# ------------------------------------------------------------------------------------------
# plan_soi_path on the benchmark's scenes
# ------------------------------------------------------------------------------------------

FAST = PlannerConfig(time_limit=3.0)


def _fitted_perimeter(x: np.ndarray) -> float:
    """Perimeter of the closed-form ellipse through a rim, by the exact formula."""
    from scipy.special import ellipe

    from soibag.stable_projection import fit_ellipse3d

    e = fit_ellipse3d(x)
    a, b = max(e.a, e.b), min(e.a, e.b)
    return float(4.0 * a * ellipe(1.0 - (b / a) ** 2))


def _check_waypoints(plan: SOIPlan, scene: Scene, config: PlannerConfig) -> None:
    w = plan.waypoints
    assert w.ndim == 3 and w.shape[1:] == (N_X, 3) and w.shape[0] >= 2
    assert plan.pre_bagging.shape[0] + plan.bagging.shape[0] - 1 == w.shape[0]
    np.testing.assert_allclose(plan.pre_bagging[-1], plan.bagging[0])
    steps = np.linalg.norm(np.diff(w, axis=0), axis=2).max(axis=1)
    assert steps.max() <= config.max_keypoint_step + 1e-12
    assert plan.max_step == pytest.approx(steps.max())
    for x in w:
        assert scene.rim_clear(x)
        assert abs(_fitted_perimeter(x) / OMEGA - 1.0) <= config.projection.lambda4 + 1e-6  # C4


def _cases() -> list[PlanningCase]:
    return planning_cases(N_X)


@pytest.mark.parametrize("index", range(5))
def test_plan_soi_path_on_each_scene(index: int) -> None:
    case = _cases()[index]
    x0 = case.start(0)
    plan = plan_soi_path(x0, case.x_dagger, case.x_star, perimeter=OMEGA, scene=case.scene,
                         config=FAST, rng=0)
    assert plan.success, plan.message
    assert plan.planner == "cbirrt"
    _check_waypoints(plan, case.scene, FAST)
    # runs from (the projection of) x0 to (the projection of) x_star
    assert np.linalg.norm(plan.waypoints[0] - x0, axis=1).max() < 0.02
    assert plan.start_offset == pytest.approx(
        float(np.linalg.norm(plan.waypoints[0] - x0, axis=1).max()), rel=1e-12)
    np.testing.assert_allclose(plan.waypoints[0], project_stable(x0, OMEGA).x, atol=1e-6)
    assert plan.goal_offset < 0.01
    assert np.linalg.norm(plan.waypoints[-1] - case.x_star, axis=1).max() == pytest.approx(
        plan.goal_offset)
    assert plan.iterations[0] >= 1 and plan.iterations[1] >= 1
    assert plan.n_nodes[0] >= 2 and plan.n_projections > 0
    assert 0.0 < plan.time_s <= FAST.time_limit + 1.0


def test_obstacle_scene_really_needs_a_detour() -> None:
    case = _cases()[4]
    x0 = case.start(0)
    ts = np.linspace(0.0, 1.0, 41)
    assert any(not case.scene.rim_clear((1 - t) * x0 + t * case.x_dagger) for t in ts)


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    angle=st.floats(0.0, 2.0 * math.pi),
    dist=st.floats(0.0, 0.1),
    drop=st.floats(0.08, 0.16),
    seed=st.integers(0, 1000),
)
def test_every_waypoint_meets_c4(angle: float, dist: float, drop: float, seed: int) -> None:
    scene, xd, xs = grapefruit_soi()
    x0 = initial_rim([0.0, 0.0, 0.40], OMEGA, N_X, drop=drop,
                     offset=(dist * math.cos(angle), dist * math.sin(angle), 0.0))
    x0 = align_ring(x0, xd)
    plan = plan_soi_path(x0, xd, xs, perimeter=OMEGA, scene=scene, config=FAST, rng=seed)
    assert plan.success, plan.message
    _check_waypoints(plan, scene, FAST)


def test_plan_in_free_space_and_with_baselines_selected() -> None:
    _, xd, xs = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    free = plan_soi_path(x0, xd, xs, perimeter=OMEGA, config=FAST, rng=1)
    assert free.success and free.planner == "cbirrt"
    for name in ("ffg_rrt", "ts_rrt"):
        plan = plan_soi_path(x0, xd, xs, perimeter=OMEGA, planner=name, config=FAST, rng=1)
        assert plan.planner == name
        assert plan.success, plan.message
        _check_waypoints(plan, Scene(), FAST)


def test_unreachable_goal_returns_false_within_the_budget() -> None:
    # a plate between the start (below) and the goal (above), no way round it
    plate = Box(center=np.array([0.0, 0.0, 0.34]), size=np.array([3.0, 3.0, 0.01]))
    scene = Scene(obstacles=[plate], bag_depth=0.0)
    _, xd, xs = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    for name in ("cbirrt", "ffg_rrt", "ts_rrt"):
        t0 = time.perf_counter()
        plan = plan_soi_path(x0, xd, xs, perimeter=OMEGA, scene=scene, planner=name,
                             config=PlannerConfig(time_limit=0.4), rng=0)
        assert time.perf_counter() - t0 < 2.0
        assert not plan.success
        assert "stage 1" in plan.message
        assert plan.iterations[0] > 0 and plan.waypoints.shape == (0, N_X, 3)


def test_plan_soi_path_bad_input() -> None:
    _, xd, xs = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    bad = x0.copy()
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="x0"):
        plan_soi_path(bad, xd, xs, perimeter=OMEGA)
    with pytest.raises(ValueError, match="different sizes"):
        plan_soi_path(x0, xd[:-1], xs, perimeter=OMEGA)
    with pytest.raises(ValueError, match="different sizes"):
        plan_soi_path(x0, xd, xs[:-2], perimeter=OMEGA)
    with pytest.raises(ValueError, match="perimeter"):
        plan_soi_path(x0, xd, xs, perimeter=2.0)
    with pytest.raises(ValueError, match="perimeter"):
        plan_soi_path(x0, xd, xs, perimeter=-0.68)
    with pytest.raises(ValueError, match="planner"):
        plan_soi_path(x0, xd, xs, perimeter=OMEGA, planner="rrt*")
    with pytest.raises(TypeError, match="config"):
        plan_soi_path(x0, xd, xs, perimeter=OMEGA, config={"step": 0.01})  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="scene"):
        plan_soi_path(x0, xd, xs, perimeter=OMEGA, scene="box")  # type: ignore[arg-type]


def test_infeasible_start_or_goal_raises_planning_failed() -> None:
    scene, xd, xs = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    blocker = Box(center=x0[3], size=np.full(3, 0.03))
    strict = PlannerConfig(start_tolerance=0.0)
    with pytest.raises(PlanningFailed, match=r"start x0 is in collision \(obstacle 0\)$"):
        plan_soi_path(x0, xd, xs, perimeter=OMEGA, scene=Scene(scene.obj, [blocker]),
                      config=strict)  # fmt: skip
    # deeper than start_tolerance: refused, saying how far a translation was tried
    wall = Box(center=x0[3], size=np.full(3, 0.12))
    with pytest.raises(PlanningFailed, match="no translation of up to 20 mm frees it"):
        plan_soi_path(x0, xd, xs, perimeter=OMEGA, scene=Scene(scene.obj, [wall]))
    at_goal = Box(center=xd[5], size=np.full(3, 0.03))
    with pytest.raises(PlanningFailed, match="x_dagger is in collision"):
        plan_soi_path(x0, xd, xs, perimeter=OMEGA, scene=Scene(scene.obj, [at_goal]))
    # a rim the object would have entered from the side: x_star beside the object
    beside = xs + np.array([0.3, 0.0, 0.0])
    with pytest.raises(PlanningFailed, match="x_star is in collision"):
        plan_soi_path(x0, xd, beside, perimeter=OMEGA, scene=scene)
    # a degenerate (collinear) start of the right length cannot be projected
    line = np.zeros((N_X, 3))
    half = N_X // 2
    line[:half + 1, 0] = np.linspace(0.0, OMEGA / 2, half + 1)
    line[half + 1:, 0] = np.linspace(OMEGA / 2, 0.0, half + 1)[1:-1]
    with pytest.raises(PlanningFailed, match="start x0 cannot be projected"):
        plan_soi_path(line, xd, xs, perimeter=OMEGA)


def test_a_start_in_shallow_collision_is_moved_clear() -> None:
    """A start whose projection cuts an obstacle by a few mm starts from its smallest
    clear translation: the plan succeeds, says how far, and every waypoint is clear."""
    scene, xd, xs = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    space = RimSpace(OMEGA, scene, FAST)
    q = space.project(RimNode(x0, None))
    assert q is not None
    # a post 4 mm into the projected start's outermost keypoint (and its bag), from +x
    out = q.x[np.argmax(q.x[:, 0])]
    plate = Box(center=out + np.array([0.016, 0.0, -0.05]), size=np.array([0.04, 0.04, 0.2]))
    blocked = Scene(scene.obj, [plate])
    assert blocked.collision(q.x) == "obstacle 0"
    esc = RimSpace(OMEGA, blocked, FAST).escape(q, 0.02)
    assert esc is not None and esc.hit == "obstacle 0"
    assert 0.0 < esc.distance <= 0.02 and esc.distance == pytest.approx(
        float(np.linalg.norm(esc.translation)))
    assert blocked.collision(esc.node.x) is None
    assert esc.node.ellipse is not None and q.ellipse is not None
    np.testing.assert_allclose(esc.node.ellipse.center, q.ellipse.center + esc.translation)
    plan = plan_soi_path(x0, xd, xs, perimeter=OMEGA, scene=blocked, config=FAST, rng=0)
    assert plan.success, plan.message
    assert 0.0 < plan.start_escape <= FAST.start_tolerance
    assert all(blocked.collision(w) is None for w in plan.waypoints)
    # a clear start is not moved
    assert RimSpace(OMEGA, scene, FAST).escape(q, 0.02) is None
    assert RimSpace(OMEGA, None, FAST).escape(q, 0.02) is None
    # no translation is tried at all with limit 0
    assert RimSpace(OMEGA, blocked, FAST).escape(q, 0.0) is None
    for bad in ({"limit": -0.01}, {"limit": 0.02, "resolution": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad)) if "resolution" not in bad
                           else "resolution"):  # fmt: skip
            RimSpace(OMEGA, blocked, FAST).escape(q, **bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="start_tolerance"):
        PlannerConfig(start_tolerance=-0.001)


def test_planner_config_is_frozen_and_validated() -> None:
    cfg = PlannerConfig()
    with pytest.raises(AttributeError):
        cfg.step = 0.5  # type: ignore[misc]
    for bad in ({"step": 0.0}, {"max_keypoint_step": -1.0}, {"time_limit": 0.0},
                {"stage1_share": 1.0}, {"max_iters": -1}):
        name = next(iter(bad))
        with pytest.raises(ValueError, match=name):
            PlannerConfig(**bad)  # type: ignore[arg-type]
    for bad in ({"goal_bias": 1.5}, {"min_axis_ratio": 0.0}, {"spread": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            SamplingConfig(**bad)  # type: ignore[arg-type]
    for bad in ({"lambda4": -1e-3}, {"lambda5": 0.0}, {"time_limit": math.nan}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ProjectionConfig(**bad)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="projection"):
        PlannerConfig(projection={"lambda4": 1e-3})  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="sampling"):
        PlannerConfig(sampling=0.2)  # type: ignore[arg-type]
    assert PlannerConfig().projection == ProjectionConfig()
    assert repr(cfg).startswith("PlannerConfig(step=0.03,")


def test_planning_benchmark_smoke() -> None:
    from soibag.benchmarks.planning import run

    report = run(quick=True)
    for name in ("coffee_box", "canned_pineapple", "grapefruit", "triangular_prism",
                 "coffee_box+obstacle", "narrow_passage", "cluttered_shelf", "cbirrt",
                 "ffg_rrt", "ts_rrt", "median"):
        assert name in report
    # what it measured: every planner planned every scene, and every plan was valid
    scenes = ("| coffee", "| canned", "| grape", "| triang")
    rows = [line.split("|") for line in report.splitlines() if line.startswith(scenes)]
    assert len(rows) == 15
    for row in rows:
        straight, success, valid = row[2].strip(), row[4].strip(), row[8].strip()
        assert straight == ("0/1" if "obstacle" in row[1] else "1/1"), row
        assert success == "1/1", row
        assert valid == "1/1", row
    # the hard scenes: the straight path is blocked; whatever planned is valid
    hard = [line.split("|") for line in report.splitlines()
            if line.startswith(("| narrow", "| clutter"))]
    assert len(hard) == 6
    for row in hard:
        assert row[2].strip() == "0/1", row
        n_ok = row[4].strip().split("/")[0]
        assert row[8].strip().startswith(f"{n_ok}/{n_ok}"), row


def test_manifold_interpolate_ends_and_bad_input() -> None:
    _, xd, _ = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    space = RimSpace(OMEGA, None, PlannerConfig())
    qa = space.project(RimNode(x0))
    qb = space.project(RimNode(x0 + np.array([0.01, 0.0, 0.005])))
    assert qa is not None and qb is not None
    for t, q in ((0.0, qa), (1.0, qb)):
        got = manifold_interpolate(qa, qb, t, OMEGA)
        assert got is not None
        np.testing.assert_allclose(got.x, q.x, atol=1e-5)
    mid = manifold_interpolate(qa, qb, 0.5, OMEGA)
    assert mid is not None and mid.ellipse is not None
    assert abs(_fitted_perimeter(mid.x) / OMEGA - 1.0) <= 1e-3 + 1e-6
    np.testing.assert_allclose(mid.ellipse.center, 0.5 * (qa.ellipse.center + qb.ellipse.center),  # type: ignore[union-attr]
                               atol=1e-12)
    with pytest.raises(ValueError, match=r"\bt\b"):
        manifold_interpolate(qa, qb, 1.5, OMEGA)
    with pytest.raises(ValueError, match=r"\bt\b"):
        manifold_interpolate(qa, qb, math.nan, OMEGA)
    with pytest.raises(ValueError, match="perimeter"):
        manifold_interpolate(qa, qb, 0.5, -1.0)
    with pytest.raises(ValueError, match="different sizes"):
        manifold_interpolate(qa, RimNode(qb.x[:-1], qb.ellipse), 0.5, OMEGA)
    with pytest.raises(TypeError, match=r"\bb\b"):
        manifold_interpolate(qa, qb.x, 0.5, OMEGA)  # type: ignore[arg-type]
    assert manifold_interpolate(qa, RimNode(qb.x), 0.5, OMEGA) is None  # no ellipse


def test_rim_space_metrics_against_brute_force() -> None:
    from scipy.spatial.distance import cdist

    rng = np.random.default_rng(4)
    p, q = rng.normal(size=(N_X, 3)), rng.normal(size=(N_X, 3))
    d = cdist(p, q)
    want = float(d.min(axis=1).mean() + d.min(axis=0).mean())
    space = RimSpace(OMEGA, None, PlannerConfig())
    assert space.distance(RimNode(p), RimNode(q)) == pytest.approx(want, rel=1e-12)
    stack = np.stack([p, q, p + 1.0])
    batch = space.batch_distance(stack, RimNode(q))
    np.testing.assert_allclose(batch, [want, 0.0, space.distance(RimNode(p + 1.0),
                                                                  RimNode(q))], atol=1e-7)
    assert space.displacement(RimNode(p), RimNode(q)) == pytest.approx(
        float(np.linalg.norm(p - q, axis=1).max()))


def test_replanning_loop_has_an_iteration_budget(monkeypatch: pytest.MonkeyPatch) -> None:
    from soibag.planning import plan as mod

    _, xd, xs = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    # every planned path "collides once resampled": the stage must give up after a fixed
    # number of attempts, long before its (generous) time budget
    monkeypatch.setattr(mod, "resample_path", lambda space, path: None)
    t0 = time.perf_counter()
    plan = plan_soi_path(x0, xd, xs, perimeter=OMEGA, config=PlannerConfig(time_limit=60.0),
                         rng=0)
    assert time.perf_counter() - t0 < 10.0
    assert not plan.success
    assert plan.n_replans == mod._MAX_STAGE_ATTEMPTS
    assert "stage 1" in plan.message and "resampled" in plan.message


def test_rim_space_bad_input() -> None:
    with pytest.raises(ValueError, match="perimeter"):
        RimSpace(math.nan, None, PlannerConfig())
    with pytest.raises(ValueError, match="perimeter"):
        RimSpace(0.0, None, PlannerConfig())
    with pytest.raises(TypeError, match="scene"):
        RimSpace(OMEGA, "scene", PlannerConfig())  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="config"):
        RimSpace(OMEGA, None, {"step": 0.01})  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match="set_task"):
        RimSpace(OMEGA, None, PlannerConfig()).sample(np.random.default_rng(0))


def test_three_keypoint_rims_are_not_rejected_for_their_chords() -> None:
    # three keypoints on an ellipse of perimeter ω span a triangle ~20 % shorter than ω:
    # not malformed input
    obj = catalogue()["grapefruit"]
    soi = bagging_soi(obj.bottom_vertices(), OMEGA, 3)
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, 3), soi.x_dagger)
    length = float(np.linalg.norm(np.roll(soi.x_dagger, -1, axis=0) - soi.x_dagger,
                                  axis=1).sum())
    assert length < 0.8 * OMEGA
    plan = plan_soi_path(x0, soi.x_dagger, soi.x_star, perimeter=OMEGA, config=FAST, rng=0)
    assert plan.success, plan.message
    assert plan.waypoints.shape[1:] == (3, 3)
    steps = np.linalg.norm(np.diff(plan.waypoints, axis=0), axis=2).max()
    assert steps <= FAST.max_keypoint_step + 1e-12
    # still malformed: a perimeter the three keypoints cannot have
    with pytest.raises(ValueError, match="perimeter"):
        plan_soi_path(x0, soi.x_dagger, soi.x_star, perimeter=1.2 * OMEGA, config=FAST)


# ------------------------------------------------------------------------------------------
# Keypoint correspondence, the planner registry, units, reprs
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("relabel", ["roll", "reverse", "roll_reverse"])
def test_a_relabelled_x0_plans_the_same_path(relabel: str) -> None:
    scene, xd, xs = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    ref = plan_soi_path(x0, xd, xs, perimeter=OMEGA, scene=scene, config=FAST, rng=0)
    assert ref.success and ref.shift == 0 and not ref.reversed
    if relabel == "roll":
        x1, order = np.roll(x0, 8, axis=0), np.roll(np.arange(N_X), 8)
    elif relabel == "reverse":
        x1, order = x0[::-1], np.arange(N_X)[::-1]
    else:
        x1, order = np.roll(x0[::-1], 3, axis=0), np.roll(np.arange(N_X)[::-1], 3)
    plan = plan_soi_path(x1, xd, xs, perimeter=OMEGA, scene=scene, config=FAST, rng=0)
    assert plan.success, plan.message
    assert abs(plan.waypoints.shape[0] - ref.waypoints.shape[0]) <= 2
    assert plan.reversed == (relabel != "roll")
    # the waypoints are in x1's keypoint order: x1[i] is x0[order[i]]
    np.testing.assert_allclose(plan.waypoints[0], project_stable(x1, OMEGA).x, atol=1e-6)
    np.testing.assert_allclose(plan.waypoints[-1], ref.waypoints[-1][order], atol=2e-3)
    # the goals were re-indexed exactly as reported
    goal = np.roll(xs[::-1] if plan.reversed else xs, -plan.shift, axis=0)
    assert plan.goal_offset == pytest.approx(
        float(np.linalg.norm(plan.waypoints[-1] - goal, axis=1).max()))
    assert plan.goal_offset < 0.01


def test_registered_planner_is_used_and_unknown_names_are_listed() -> None:
    calls: list[str] = []
    from soibag.planning import cbirrt_stage

    def counting(space: RimSpace, start: RimNode, goal: RimNode, *, rng: np.random.Generator,
                 max_iters: int, time_limit: float) -> PlanResult[RimNode]:
        calls.append("stage")
        return cbirrt_stage(space, start, goal, rng=rng, max_iters=max_iters,
                            time_limit=time_limit)

    register_planner("test_counting", counting, replace=True)
    assert "test_counting" in planner_names()
    _, xd, xs = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    plan = plan_soi_path(x0, xd, xs, perimeter=OMEGA, planner="test_counting", config=FAST,
                         rng=0)
    assert plan.success and plan.planner == "test_counting" and calls == ["stage", "stage"]
    with pytest.raises(ValueError, match=r"cbirrt, ffg_rrt, ts_rrt.*test_counting"):
        plan_soi_path(x0, xd, xs, perimeter=OMEGA, planner="rrt_star")
    with pytest.raises(ValueError, match="built-in"):
        register_planner("cbirrt", counting)
    with pytest.raises(ValueError, match="replace=True"):
        register_planner("test_counting", counting)
    with pytest.raises(TypeError, match="callable"):
        register_planner("test_bad", "cbirrt")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="empty"):
        register_planner("", counting)


def test_millimetres_warn_and_fail_fast() -> None:
    _, xd, xs = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    t0 = time.perf_counter()
    with pytest.warns(UnitsWarning) as rec, pytest.raises(ValueError, match="millimetres"):
        plan_soi_path(1000 * x0, 1000 * xd, 1000 * xs, perimeter=1000 * OMEGA,
                      config=PlannerConfig(time_limit=30.0))
    assert time.perf_counter() - t0 < 1.0  # not the 30 s budget
    texts = [str(w.message) for w in rec]
    assert any("perimeter" in t and "millimetres" in t for t in texts)


def test_scene_accepts_one_box_and_results_print_in_one_line() -> None:
    box = Box(center=np.array([0.16, 0.0, 0.37]), size=np.array([0.04, 0.12, 0.04]))
    assert Scene(obstacles=box).obstacles == (box,)
    with pytest.raises(TypeError, match="sequence of Box"):
        Scene(obstacles=3)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"obstacles\[0\]"):
        Scene(obstacles=[np.zeros(3)])  # type: ignore[list-item]
    _, xd, xs = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    plan = plan_soi_path(x0, xd, xs, perimeter=OMEGA, config=FAST, rng=0)
    text = repr(plan)
    assert "\n" not in text and len(text) < 600
    assert text.startswith("SOIPlan(pre_bagging=array(") and "success=True" in text
    assert isinstance(plan, SOIPlan)


def test_project_stable_returns_an_interpolated_waypoint_unchanged() -> None:
    # the geodesic and the projection place keypoints with the one equal-arc sampler
    # (Ellipse3D.equal_arc_points / equal_arc_keypoints), so a resampled waypoint is a
    # fixed point of the projection to rounding, not merely to the sampler's accuracy
    _, xd, _ = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    space = RimSpace(OMEGA, None, PlannerConfig())
    qa = space.project(RimNode(x0))
    qb = space.project(RimNode(x0 + np.array([0.02, 0.01, 0.01])))
    assert qa is not None and qb is not None
    for t in (0.25, 0.5, 0.8):
        mid = manifold_interpolate(qa, qb, t, OMEGA)
        assert mid is not None
        np.testing.assert_allclose(project_stable(mid.x, OMEGA).x, mid.x, rtol=0, atol=1e-9)


def test_rim_space_projection_skips_checks_only_for_trusted_rims() -> None:
    # a finite float64 (n_x, 3) ring is projected with check=False: the same answer as the
    # checked call; anything else takes the checked path (a list is converted, NaN or a
    # wrong shape gives None, not an exception or a NaN rim)
    _, xd, _ = grapefruit_soi()
    x0 = align_ring(initial_rim([0.0, 0.0, 0.40], OMEGA, N_X), xd)
    cfg = PlannerConfig()
    space = RimSpace(OMEGA, None, cfg)
    q = space.project(RimNode(x0))
    assert q is not None
    ref = project_stable(x0, OMEGA, lambda4=cfg.projection.lambda4,
                         lambda5=cfg.projection.lambda5, tol=cfg.projection.tol)
    np.testing.assert_allclose(q.x, ref.x, rtol=0, atol=1e-15)
    as_list = space.project(RimNode(x0.tolist()))  # type: ignore[arg-type]
    assert as_list is not None
    np.testing.assert_allclose(as_list.x, q.x, rtol=0, atol=1e-15)
    bad = x0.copy()
    bad[3, 1] = math.nan
    assert space.project(RimNode(bad)) is None
    assert space.project(RimNode(x0[:, :2].copy())) is None
    assert space.n_projections == 4


def test_rotate_vec_and_rotate_about_match_scipy() -> None:
    from scipy.spatial.transform import Rotation

    from soibag.planning.space import rotate_about, rotate_vec

    rng = np.random.default_rng(5)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        v, angle = rng.normal(size=3), float(rng.uniform(-4.0, 4.0))
        want = Rotation.from_rotvec(angle * axis).apply(v)
        got = rotate_vec(tuple(v.tolist()), tuple(axis.tolist()), angle)  # type: ignore[arg-type]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
        np.testing.assert_array_equal(rotate_about(v, axis, angle), np.array(got))
