"""soibag.benchmarks.robustness and ``soibag bench robustness``."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import soibag.benchmarks.robustness as rb
from soibag.benchmarks.robustness import (
    FAULTS,
    CameraPoseError,
    FaultSetup,
    GeneratedObject,
    GraspSlipFault,
    NoFault,
    ObjectSpec,
    PerimeterError,
    PoseErrorCamera,
    Robustness,
    RobustnessStart,
    RobustnessTrial,
    SideCamera,
    UnknownPerimeter,
    generate_object_specs,
    generate_objects,
    make_fault,
    robustness_starts,
    run_robustness,
    size_limit,
)
from soibag.cli import main
from soibag.ellipse_fit import LAMBDAS_EXPERIMENT, bagging_soi
from soibag.errors import InfeasibleError
from soibag.hardware.protocols import CameraIntrinsics, RGBDFrame
from soibag.loop import Outcome
from soibag.objects import BaggableObject
from soibag.sim import BagRimSim, SimDepthCamera
from soibag.sim.rim import GraspSlip

LAMBDAS = LAMBDAS_EXPERIMENT._asdict()


def _soi_exists(vertices: np.ndarray, perimeter: float = 0.68) -> bool:
    try:
        bagging_soi(vertices, perimeter, 32, **LAMBDAS)
    except InfeasibleError:
        return False
    return True


def _same_ring(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    """The same closed polygon, up to the starting corner (both counter-clockwise)."""
    if a.shape != b.shape:
        return False
    return any(np.abs(np.roll(a, k, axis=0) - b).max() < tol for k in range(a.shape[0]))


# -------------------------------------------------------------------------- the generator


def test_every_generated_object_is_feasible_and_placed_as_documented() -> None:
    specs = generate_object_specs(12, rng=7)
    objects = [s.build() for s in specs]
    assert [s.kind for s in specs] == ["box", "cylinder", "prism"] * 4
    for spec, obj in zip(specs, objects, strict=True):
        assert isinstance(obj, GeneratedObject) and isinstance(obj, BaggableObject)
        assert obj.name == spec.name and obj.mesh.is_watertight
        V = obj.bottom_vertices()
        assert _soi_exists(V), spec.describe()
        assert obj.bottom_height == pytest.approx(0.40, abs=1e-12)
        assert obj.top_height == pytest.approx(0.40 + spec.height, abs=1e-12)
        assert 0.08 <= spec.height <= 0.16
        assert math.hypot(*spec.offset) <= 0.03
        # the sizes run from the paper's to the feasibility limit
        assert rb.PAPER_SIZES[spec.kind] <= spec.size <= spec.limit
        assert spec.limit == size_limit(spec.kind, aspect=spec.aspect, sides=spec.sides)


def test_bottom_outlines_have_the_closed_form_shape() -> None:
    for spec in generate_object_specs(9, rng=3):
        V = spec.build().bottom_vertices()
        c, s = math.cos(spec.angle), math.sin(spec.angle)
        centre = np.array(spec.offset)
        if spec.kind == "box":
            a, b = spec.size, spec.aspect * spec.size
            local = np.array([[a, b], [-a, b], [-a, -b], [a, -b]]) / 2.0
            xy = centre + local @ np.array([[c, -s], [s, c]]).T
            assert V.shape == (4, 3)
            assert _same_ring(V[:, :2], xy)
            assert sorted(
                np.round(np.linalg.norm(np.diff(V, axis=0, append=V[:1]), axis=1), 12)
            ) == (sorted(np.round([a, b, a, b], 12)))
        else:
            n = 64 if spec.kind == "cylinder" else spec.sides
            assert spec.sides == n and (spec.kind == "cylinder" or 3 <= n <= 8)
            k = np.arange(n)
            xy = centre + spec.size * np.column_stack(
                [np.cos(spec.angle + 2 * np.pi * k / n), np.sin(spec.angle + 2 * np.pi * k / n)]
            )
            assert V.shape == (n, 3)
            assert _same_ring(V[:, :2], xy)
            # a regular n-gon: every corner at the circumradius, every side 2R sin(π/n)
            assert np.allclose(np.linalg.norm(V[:, :2] - centre, axis=1), spec.size)
            side = np.linalg.norm(np.diff(V, axis=0, append=V[:1]), axis=1)
            assert np.allclose(side, 2 * spec.size * math.sin(math.pi / n))
        assert np.allclose(V[:, 2], 0.40)
        assert _same_ring(V, spec.outline())


def test_generation_is_reproducible_from_the_seed() -> None:
    a = generate_object_specs(6, rng=11)
    b = generate_object_specs(6, rng=np.random.default_rng(11))
    assert a == b
    assert a != generate_object_specs(6, rng=12)
    oa, ob = generate_objects(6, rng=11), generate_objects(6, rng=11)
    for x, y in zip(oa, ob, strict=True):
        assert np.array_equal(x.mesh.vertices, y.mesh.vertices)
        assert np.array_equal(x.mesh.faces, y.mesh.faces)


def test_size_limit_is_the_feasibility_boundary() -> None:
    # a regular polygon's (or circle's) limit is sqrt(λ1) times the round rim's radius ω/2π
    round_rim = math.sqrt(LAMBDAS["lambda1"]) * 0.68 / (2 * math.pi)
    for kind, sides in (("cylinder", None), ("prism", 3), ("prism", 7)):
        assert size_limit(kind, sides=sides) == pytest.approx(round_rim, abs=3e-4)
    for aspect in (0.4, 0.6, 1.0):
        lim = size_limit("box", aspect=aspect)
        box = np.array([[1, aspect], [-1, aspect], [-1, -aspect], [1, -aspect]]) / 2.0

        def outline(size: float, box: np.ndarray = box) -> np.ndarray:
            return np.column_stack([size * box, np.full(4, 0.40)])

        assert _soi_exists(outline(lim)) and not _soi_exists(outline(lim + 1e-3))
    # the square: its half diagonal is the round limit
    assert size_limit("box", aspect=1.0) / math.sqrt(2) == pytest.approx(round_rim, abs=3e-4)
    # a shorter bag has a smaller limit
    assert size_limit("cylinder", perimeter=0.6) < size_limit("cylinder")


def test_max_scale_and_kinds() -> None:
    specs = generate_object_specs(8, rng=0, kinds=("cylinder",), max_scale=0.5)
    assert {s.kind for s in specs} == {"cylinder"}
    for s in specs:  # the paper's radius is below half the limit: the range is [0.042, 0.5 lim]
        assert 0.042 <= s.size <= 0.5 * s.limit
    assert all(s.offset == (0.0, 0.0) for s in generate_object_specs(3, rng=0, max_offset=0.0))


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"n": 0}, ValueError),
        ({"kinds": ("box", "sphere")}, ValueError),
        ({"kinds": "box"}, ValueError),
        ({"max_scale": 1.5}, ValueError),
        ({"max_scale": 0.0}, ValueError),
        ({"max_offset": -0.01}, ValueError),
        ({"rng": "seed"}, TypeError),
    ],
)
def test_generator_bad_input(kwargs: dict[str, Any], error: type[Exception]) -> None:
    args: dict[str, Any] = {"n": 2, "rng": 0, **kwargs}
    with pytest.raises(error):
        generate_object_specs(args.pop("n"), **args)


def test_analytic_distance_is_the_meshs() -> None:
    rng = np.random.default_rng(0)
    for spec in generate_object_specs(6, rng=5):
        obj = spec.build()
        assert obj.has_analytic_distance
        by_mesh = BaggableObject("mesh", obj.mesh)
        p = obj.centroid + rng.uniform(-0.15, 0.15, size=(500, 3))
        d, n = obj.signed_distance_and_normal(p)
        d_ref, _ = by_mesh.signed_distance_and_normal(p)
        assert np.abs(d - d_ref).max() < 1e-5
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
        assert np.array_equal(obj.contains(p), d < 0)
        # moved with its distance field
        moved = obj.translated([0.01, -0.02, 0.03])
        assert isinstance(moved, GeneratedObject)
        assert np.allclose(moved.signed_distance(p + np.array([0.01, -0.02, 0.03])), d)
        assert moved.bottom_height == pytest.approx(0.43)


# -------------------------------------------------------------------------- faults


def _frame(T: np.ndarray) -> RGBDFrame:
    return RGBDFrame(
        color=np.zeros((4, 4, 3), dtype=np.uint8),
        depth=np.ones((4, 4), dtype=np.float32),
        intrinsics=CameraIntrinsics(4, 4, 2.0, 2.0, 2.0, 2.0),
        T_world_camera=T,
        stamp=1.5,
    )


class _FixedCamera:
    def __init__(self, T: np.ndarray) -> None:
        self.T = T

    def capture(self) -> RGBDFrame:
        return _frame(self.T)


def test_pose_error_camera_reports_a_shifted_turned_pose() -> None:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    T[:3, 3] = (0.1, 0.2, 1.4)
    t_e, r_e = np.array([0.01, -0.005, 0.0]), np.array([0.0, 0.0, math.radians(2)])
    frame = PoseErrorCamera(_FixedCamera(T), t_e, r_e).capture()
    assert np.allclose(frame.T_world_camera[:3, 3], T[:3, 3] + t_e)
    turn = frame.T_world_camera[:3, :3] @ T[:3, :3].T
    assert np.allclose(Rotation.from_matrix(turn).as_rotvec(), r_e)
    assert frame.stamp == 1.5 and frame.depth.shape == (4, 4)
    with pytest.raises(TypeError):
        PoseErrorCamera(object(), t_e, r_e)  # type: ignore[arg-type]


def _base() -> FaultSetup:
    return FaultSetup({"obj": None, "center": np.zeros(3), "separation": 0.15}, 0.68)


def test_camera_pose_error_stays_within_its_bounds() -> None:
    sim = BagRimSim(obj=generate_objects(1, rng=0)[0])
    fault = CameraPoseError()
    for seed in range(20):
        setup = fault.setup(_base(), np.random.default_rng(seed))
        cam = setup.camera(sim, 0)
        assert isinstance(cam, PoseErrorCamera) and isinstance(cam.camera, SimDepthCamera)
        assert np.linalg.norm(cam.translation) <= 0.02
        assert np.linalg.norm(cam.rotvec) <= math.radians(2)
        assert "pose reported" in setup.detail
    assert setup.perimeter == 0.68
    with pytest.raises(ValueError):
        CameraPoseError(translation=-0.01)


def test_perimeter_error_scales_the_task_only() -> None:
    seen = set()
    for seed in range(20):
        setup = PerimeterError().setup(_base(), np.random.default_rng(seed))
        seen.add(round(setup.perimeter, 6))
        assert setup.start["separation"] == 0.15  # the simulated bag untouched
    assert seen == {round(0.68 * 0.95, 6), round(0.68 * 1.05, 6)}
    with pytest.raises(ValueError):
        PerimeterError(relative=1.0)


def test_unknown_perimeter_tells_the_task_none() -> None:
    setup = UnknownPerimeter().setup(_base(), np.random.default_rng(0))
    assert setup.perimeter is None and "unknown" in setup.detail
    assert setup.start["separation"] == 0.15  # the simulated bag untouched
    assert isinstance(make_fault("unknown_perimeter"), UnknownPerimeter)


def test_grasp_slip_is_scheduled_in_the_simulator() -> None:
    setup = GraspSlipFault().setup(_base(), np.random.default_rng(0))
    (slip,) = setup.start["faults"]
    assert isinstance(slip, GraspSlip)
    assert slip.at_step == 64 and slip.offset == (0.0, 0.0, -0.01) and slip.grasp in (0, 1)
    with pytest.raises(ValueError):
        GraspSlipFault(at_step=0)


def test_side_camera_adds_a_second_camera() -> None:
    obj = generate_objects(1, rng=0)[0]
    sim = BagRimSim(obj=obj)
    setup = SideCamera().setup(_base(), np.random.default_rng(0))
    cams = setup.camera(sim, 3)
    assert isinstance(cams, tuple) and len(cams) == 2
    assert all(isinstance(c, SimDepthCamera) for c in cams)
    top, side = (c.T_world_camera for c in cams)
    assert top[2, 3] > side[2, 3] and side[1, 3] > obj.centroid[1]  # beside, on the +y side


def test_make_fault() -> None:
    assert set(FAULTS) == {
        "none", "camera", "perimeter", "unknown_perimeter", "slip", "side_camera"
    }  # fmt: skip
    assert isinstance(make_fault("none"), NoFault)
    f = CameraPoseError(translation=0.01)
    assert make_fault(f) is f
    with pytest.raises(ValueError, match="unknown fault 'gravity'"):
        make_fault("gravity")
    with pytest.raises(TypeError):
        make_fault(3)  # type: ignore[arg-type]


def test_starts_pair_the_faults_on_the_same_seeds() -> None:
    specs = generate_object_specs(2, rng=0)
    starts = robustness_starts(specs, ["none", "camera"], 2, seed=4)
    assert len(starts) == 8
    assert [(s.obj.name, s.start, s.fault.name) for s in starts[:4]] == [
        (specs[0].name, 0, "none"),
        (specs[0].name, 0, "camera"),
        (specs[0].name, 1, "none"),
        (specs[0].name, 1, "camera"),
    ]
    seeds = [(s.start_seed, s.seed, s.fault_seed) for s in starts]
    assert seeds[0] == seeds[1] and seeds[2] == seeds[3] and seeds[0] != seeds[2]
    assert len(set(seeds)) == 4
    assert starts == robustness_starts(specs, ["none", "camera"], 2, seed=4)
    assert seeds != [
        (s.start_seed, s.seed, s.fault_seed)
        for s in robustness_starts(specs, ["none", "camera"], 2, seed=5)
    ]


# -------------------------------------------------------------------------- counting


def _wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson's score interval written out (Wilson 1927)."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def _trial(
    spec: ObjectSpec, start: int, fault: str, success: bool, verdict: bool
) -> RobustnessTrial:
    outcome = Outcome.BAGGED if verdict else Outcome.NEVER_ENCIRCLED
    return RobustnessTrial(
        spec, start, fault, "", 1, 2, 3, success, verdict, 40 + start, 1.0, outcome.value, "why",
        "bagged" if success else "the rim is low",
    )  # fmt: skip


def test_counts_false_successes_and_wilson_interval() -> None:
    box, cyl = generate_object_specs(2, rng=0)
    trials = (
        # box, none: 3 of 4 bagged; cylinder, none: 1 of 2, one false success
        _trial(box, 0, "none", True, True),
        _trial(box, 1, "none", True, True),
        _trial(box, 2, "none", True, True),
        _trial(box, 3, "none", False, False),
        _trial(cyl, 0, "none", False, True),
        _trial(cyl, 1, "none", True, True),
        # camera: box 0 of 1 (a false success), cylinder 1 of 1
        _trial(box, 0, "camera", False, True),
        _trial(cyl, 0, "camera", True, True),
    )
    rob = Robustness(trials, (NoFault(), CameraPoseError()), "mpc", 0, 12.0)
    classes = {(c.kind, c.fault): c for c in rob.classes()}
    assert list(classes) == [
        ("box", "none"),
        ("cylinder", "none"),
        ("all", "none"),
        ("box", "camera"),
        ("cylinder", "camera"),
        ("all", "camera"),
    ]
    want = {
        ("box", "none"): (3, 4, 0),
        ("cylinder", "none"): (1, 2, 1),
        ("all", "none"): (4, 6, 1),
        ("box", "camera"): (0, 1, 1),
        ("cylinder", "camera"): (1, 1, 0),
        ("all", "camera"): (1, 2, 1),
    }
    for key, (k, n, false) in want.items():
        c = classes[key]
        assert (c.successes, c.trials, c.false_successes) == (k, n, false)
        assert c.wilson_95 == pytest.approx(_wilson(k, n), abs=1e-12)
    # by hand: 3/4 -> p = 0.75, z = 1.96: [0.3006, 0.9544]
    assert classes["box", "none"].wilson_95 == pytest.approx((0.3006, 0.9544), abs=1e-4)
    assert classes["box", "none"].median_steps == 41.5
    assert rob.successes == 5
    assert rob.false_successes == (trials[4], trials[6])

    md = rob.to_markdown()
    assert "| box      | none   | 3/4    | [0.30, 0.95]  | 0     | 41.5         |" in md
    assert "| all      | camera | 1/2    |" in md
    assert "false successes: 2\n" in md and "other failures: 1\n" in md
    assert (
        f"- {cyl.name} ({cyl.describe()}), start 0 (seed 1), none: bagged after 40 steps — " in md
    )
    assert "bagged after 40 steps — why; the ground truth: the rim is low\n" in md
    assert f"- {box.name} ({box.describe()}), start 3 (seed 1), none: never_encircled" in md
    assert md.rstrip().endswith("wall time 12 s")

    data = json.loads(rob.to_json())
    assert (data["successes"], data["trials"], data["false_successes"]) == (5, 8, 2)
    assert data["false_success_runs"] == [
        {"obj": cyl.name, "start": 0, "fault": "none"},
        {"obj": box.name, "start": 0, "fault": "camera"},
    ]
    assert data["faults"][1] == {"name": "camera", "translation": 0.02, "rotation": math.radians(2)}
    first = data["classes"][0]
    assert first["kind"] == "box" and first["wilson_95"] == pytest.approx(list(_wilson(3, 4)))
    run = data["runs"][0]
    assert run["outcome"] == "bagged" and run["reason"] == "why" and run["kind"] == "box"
    assert run["obj"]["name"] == box.name


def test_run_robustness_orders_pooled_results(monkeypatch: pytest.MonkeyPatch) -> None:
    def fake(start: RobustnessStart, controller: str, options: dict[str, Any]) -> RobustnessTrial:
        ok = start.start == 0
        return _trial(start.obj, start.start, start.fault.name, ok, ok)

    monkeypatch.setattr(rb, "run_robustness_trial", fake)
    seen: list[RobustnessTrial] = []
    serial = run_robustness(3, faults=("none", "perimeter"), starts_per_object=2, seed=1)
    with concurrent.futures.ThreadPoolExecutor(max_workers=3) as pool:
        pooled = run_robustness(
            3,
            faults=("none", "perimeter"),
            starts_per_object=2,
            seed=1,
            executor=pool,
            on_result=seen.append,
        )
    assert serial.trials == pooled.trials and len(seen) == 12
    assert [(t.obj.name, t.start, t.fault) for t in pooled.trials][:3] == [
        ("00-box", 0, "none"),
        ("00-box", 0, "perimeter"),
        ("00-box", 1, "none"),
    ]
    assert pooled.successes == 6 and not pooled.false_successes


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"faults": ("none", "none")}, ValueError),
        ({"faults": ("none", "wind")}, ValueError),
        ({"faults": ()}, ValueError),
        ({"faults": "none"}, ValueError),
        ({"starts_per_object": 0}, ValueError),
        ({"seed": -1}, ValueError),
        ({"controller": object()}, TypeError),
        ({"kinds": ("torus",)}, ValueError),
    ],
)
def test_run_robustness_refuses_before_any_trial(
    kwargs: dict[str, Any], error: type[Exception], monkeypatch: pytest.MonkeyPatch
) -> None:
    def boom(*args: Any) -> RobustnessTrial:
        raise AssertionError("a trial ran")

    monkeypatch.setattr(rb, "run_robustness_trial", boom)
    with pytest.raises(error):
        run_robustness(2, **kwargs)


def test_one_trial_on_the_simulator() -> None:
    (spec,) = generate_object_specs(1, rng=0, max_scale=0.8)
    (start,) = robustness_starts([spec], ["perimeter"], 1, seed=0)
    trial = rb.run_robustness_trial(start)
    assert trial.fault == "perimeter" and "task perimeter" in trial.detail
    assert trial.outcome in {o.value for o in Outcome} and trial.reason and trial.truth_reason
    assert trial.steps >= 0 and trial.time_s > 0
    assert trial.false_success == (trial.verdict and not trial.success)
    assert dataclasses.asdict(trial)["obj"]["kind"] == "box"


# -------------------------------------------------------------------------- the command


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "soibag.cli", "bench", "robustness", *args],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )


def test_cli_robustness_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "rob.json"
    res = _cli(
        "--objects", "1", "--starts", "1", "--faults", "none", "--seed", "2", "--out", str(out)
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "| box    | none  |" in res.stdout and "| all    | none  |" in res.stdout
    assert f"wrote {out}" in res.stdout
    data = json.loads(out.read_text())
    assert data["trials"] == 1 and data["seed"] == 2 and data["faults"] == [{"name": "none"}]
    (run,) = data["runs"]
    assert run["outcome"] in {o.value for o in Outcome} and run["reason"]
    assert "[1/1] 00-box start 0 none: " in res.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--objects", "0"), "--objects must be >= 1"),
        (("--starts", "0"), "--starts must be >= 1"),
        (("--workers", "0"), "--workers must be >= 1"),
        (("--seed", "-1"), "--seed must be >= 0"),
        (("--max-scale", "1.2"), "--max-scale must be in (0, 1]"),
        (("--faults", "none,wind"), "--faults: unknown fault(s) wind; known: none, camera"),
        (("--faults", ","), "--faults: unknown fault(s) (none given)"),
        (("--faults", "camera,camera"), "a fault is given twice"),
        (("--kinds", "box,torus"), "--kinds: unknown kind(s) torus"),
        (("--out", "/no/such/dir/r.json"), "no such directory"),
    ],
)
def test_cli_robustness_bad_input(
    args: tuple[str, ...], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["bench", "robustness", *args]) == 2
    err = capsys.readouterr()
    assert message in err.err and err.out == "" and "[1/" not in err.err


def test_cli_robustness_refusal_as_a_subprocess() -> None:
    res = _cli("--objects", "0")
    assert res.returncode == 2 and "--objects must be >= 1" in res.stderr and res.stdout == ""
