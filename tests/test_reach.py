"""How wide a held rim opens (``soibag.benchmarks.reach``) and the signed distances it uses."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from soibag.benchmarks.reach import (
    HeldRims,
    enclosure_margin,
    held_rims,
    run_reach,
    split_by_reach,
)
from soibag.benchmarks.robustness import generate_object_specs, robustness_starts
from soibag.geometry import signed_clearance, signed_distances
from soibag.scenarios import bagging_start

SQUARE = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def test_signed_distances_by_hand() -> None:
    pts = np.array([[[0.0, 0.0], [0.5, 0.0], [2.0, 0.0]], [[2.0, 2.0], [0.0, -0.9], [1.0, 0.5]]])
    d = signed_distances(pts, SQUARE)
    assert d.shape == (2, 3)
    want = [[1.0, 0.5, -1.0], [-math.sqrt(2.0), 0.1, 0.0]]
    np.testing.assert_allclose(d, want, atol=1e-12)
    # the clearance is its minimum
    flat = pts.reshape(-1, 2)[:2]
    least = float(signed_distances(flat, SQUARE).min())
    assert signed_clearance(flat, SQUARE) == pytest.approx(least)


@pytest.mark.parametrize(
    ("points", "polygon", "match"),
    [
        (np.zeros(3), SQUARE, "points"),
        (np.zeros((2, 3)), SQUARE, "points"),
        (np.zeros((0, 2)), SQUARE, "points"),
        (np.array([[np.nan, 0.0]]), SQUARE, "finite"),
        (np.zeros((1, 2)), SQUARE[:2], "polygon"),
    ],
)
def test_signed_distances_bad_input(points: np.ndarray, polygon: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        signed_distances(points, polygon)


def _rims(*outlines: np.ndarray) -> HeldRims:
    return HeldRims(
        outlines=np.asarray(outlines), poses=np.zeros((len(outlines), 12)), perimeter=0.68,
        bag=None, failed=0, time_s=0.0,
    )  # fmt: skip


def _ellipse(a: float, b: float, n: int) -> np.ndarray:
    t = 2.0 * np.pi * np.arange(n) / n
    return np.column_stack([a * np.cos(t), b * np.sin(t)])


def test_enclosure_margin_of_a_triangle_in_a_circle_is_the_radii_difference() -> None:
    # closed form: a circle of radius R encloses a regular triangle of circumradius r,
    # centred, with clearance R − r at its corners (the 720-gon's apothem is R cos(π/720))
    R, r = 0.10, 0.06
    ang = 2.0 * np.pi * np.arange(3) / 3 + 0.3
    tri = r * np.column_stack([np.cos(ang), np.sin(ang)]) + [0.4, -0.2]  # anywhere
    far = 0.5 * _ellipse(0.05, 0.02, 720)  # a rim too small: never the best
    m = enclosure_margin(tri, _rims(far, _ellipse(R, R, 720)))
    assert m.index == 1
    assert m.margin == pytest.approx(R * math.cos(math.pi / 720) - r, abs=2e-4)


def test_enclosure_margin_against_a_brute_force_search() -> None:
    # a box in an ellipse: the search's best against a dense grid over rotation and shift
    rim = _ellipse(0.12, 0.08, 400)
    box = np.array([[0.08, 0.035], [-0.08, 0.035], [-0.08, -0.035], [0.08, -0.035]])
    m = enclosure_margin(box, _rims(rim), angles=72)
    best = -math.inf
    for theta in np.radians(np.arange(0.0, 180.0, 1.0)):
        c, s = math.cos(theta), math.sin(theta)
        turned = box @ np.array([[c, s], [-s, c]])
        for dx in np.arange(-0.01, 0.0101, 0.001):
            for dy in np.arange(-0.01, 0.0101, 0.001):
                best = max(best, signed_clearance(turned + np.array([dx, dy]), rim))
    assert best > 0.0
    assert abs(m.margin - best) < 1e-3
    # the placement it reports gives the margin it reports
    c, s = math.cos(m.angle), math.sin(m.angle)
    placed = box @ np.array([[c, s], [-s, c]]) + m.shift
    assert signed_clearance(placed, rim) == pytest.approx(m.margin, abs=1e-12)


def test_enclosure_margin_bad_input() -> None:
    rims = _rims(_ellipse(0.1, 0.1, 64))
    with pytest.raises(ValueError, match="outline"):
        enclosure_margin(np.zeros(3), rims)
    with pytest.raises(ValueError, match="outline"):
        enclosure_margin([[0.0, np.nan]], rims)
    with pytest.raises(ValueError, match="outline"):
        enclosure_margin(np.zeros((0, 2)), rims)
    with pytest.raises(TypeError, match="HeldRims"):
        enclosure_margin(SQUARE, rims.outlines)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="angles"):
        enclosure_margin(SQUARE, rims, angles=0)
    with pytest.raises(ValueError, match="candidates"):
        enclosure_margin(SQUARE, rims, candidates=0)


@pytest.fixture(scope="module")
def few() -> HeldRims:
    return held_rims(0.68, 4, rng=1, n_nodes=32)


def test_held_rims_are_plan_views_of_the_simulated_bag(few: HeldRims) -> None:
    k = few.outlines.shape[0]
    assert k + few.failed == 4 and k >= 1
    assert few.outlines.shape == (k, 32, 2) and few.poses.shape == (k, 12)
    for o in few.outlines:
        x, y = o[:, 0], o[:, 1]
        cross = x * np.roll(y, -1) - np.roll(x, -1) * y
        assert cross.sum() > 0.0  # counter-clockwise
        cen = np.array([((x + np.roll(x, -1)) * cross).sum(), ((y + np.roll(y, -1)) * cross).sum()])
        np.testing.assert_allclose(cen / (3.0 * cross.sum()), 0.0, atol=1e-12)  # centred
    # the isoperimetric inequality bounds a plan view of a 0.68 m curve: area ≤ ω²/4π
    fr = few.area_fractions
    assert np.all(fr > 0.1) and np.all(fr <= 1.0)
    # the grasps are where the sampling put them: separations in the sampled range
    sep = np.linalg.norm(few.poses[:, 6:9] - few.poses[:, 0:3], axis=1)
    assert np.all(sep > 0.5 * 0.68 / math.pi - 0.06) and np.all(sep < 1.2 * 0.68 / math.pi + 0.06)
    # another bag's physics gives other rims
    other = held_rims(0.68, 1, rng=1, n_nodes=32, bag=7)
    assert other.bag == 7 and not np.allclose(other.outlines[0], few.outlines[0], atol=1e-4)


def test_held_rims_bad_input() -> None:
    with pytest.raises(ValueError, match="n_shapes"):
        held_rims(0.68, 0)
    with pytest.raises(ValueError, match="perimeter"):
        held_rims(-0.68, 2)
    with pytest.raises(ValueError, match="bag"):
        held_rims(0.68, 1, bag=-1)
    with pytest.raises(ValueError, match="n_nodes"):
        held_rims(0.68, 1, n_nodes=3)


def test_run_reach_takes_the_robustness_trials_bags() -> None:
    specs = generate_object_specs(1, rng=3)
    rep = run_reach(specs, 1, n_shapes=2, seed=3)
    (trial,) = rep.trials
    (start,) = robustness_starts(specs, ["none"], 1, seed=3)
    assert trial.bag == bagging_start(specs[0].build(), start.start_seed)["rng"]
    assert trial.obj is specs[0] and trial.start == 0
    assert -0.2 < trial.margin.margin < 0.2 and 0.0 < trial.area <= trial.max_area <= 1.0
    md = rep.to_markdown()
    assert specs[0].name in md and "reach margin mm" in md
    data = json.loads(rep.to_json())
    assert data["trials"][0]["margin"] == pytest.approx(trial.margin.margin)
    with pytest.raises(ValueError, match="objects"):
        run_reach([])
    with pytest.raises(TypeError, match="ObjectSpec"):
        run_reach(["box"])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="starts_per_object"):
        run_reach(specs, 0)


def test_cli_bench_reach(tmp_path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "reach.json"
    cmd = [sys.executable, "-m", "soibag", "bench", "reach", "--objects", "1", "--starts", "1",
           "--shapes", "2", "--out", str(out)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "reach margin mm" in done.stdout and len(json.loads(out.read_text())["trials"]) == 1
    bad = subprocess.run([*cmd[:-2], "--shapes", "0"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--shapes" in bad.stderr
    # a robustness run of the same objects and seed, counted by reach
    name = generate_object_specs(1, rng=0)[0].name
    rob = tmp_path / "robustness.json"
    rob.write_text(json.dumps({"seed": 0, "runs": [
        {"obj": {"name": name}, "start": 0, "fault": "none", "success": True, "verdict": True}
    ]}))  # fmt: skip
    done = subprocess.run([*cmd, "--robustness", str(rob)], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "by their bag's reach" in done.stdout and "| none " in done.stdout
    rob.write_text(json.dumps({"seed": 5, "runs": []}))
    other = subprocess.run([*cmd, "--robustness", str(rob)], capture_output=True, text=True,
                           timeout=300)  # fmt: skip
    assert other.returncode == 2 and "seed 5" in other.stderr
    missing = subprocess.run([*cmd, "--robustness", str(tmp_path / "none.json")],
                             capture_output=True, text=True, timeout=60)  # fmt: skip
    assert missing.returncode == 2 and "cannot read" in missing.stderr


def _robustness(specs: object, reach: object, faults: dict[str, list[tuple[bool, bool]]],
                seed: int = 3) -> dict[str, object]:  # fmt: skip
    """A robustness --out record: per fault, (success, verdict) of each trial in order."""
    runs = []
    for fault, outcomes in faults.items():
        for trial, (ok, said) in zip(reach.trials, outcomes, strict=True):  # type: ignore[attr-defined]
            runs.append({"obj": {"name": trial.obj.name}, "start": trial.start,
                         "fault": fault, "success": ok, "verdict": said})  # fmt: skip
    return {"seed": seed, "runs": runs}


def test_split_by_reach_counts_runs_within_and_beyond_their_bags_reach() -> None:
    specs = generate_object_specs(1, rng=3)
    rep = run_reach(specs, 2, n_shapes=2, seed=3)
    margins = [t.margin.margin for t in rep.trials]
    # a threshold between the two bags' margins puts one trial on each side
    lo, hi = sorted(margins)
    assert lo < hi
    cut = 0.5 * (lo + hi)
    within = [m >= cut for m in margins]
    rob = _robustness(specs, rep, {"none": [(True, True), (False, False)],
                                   "camera": [(False, True), (True, True)]})  # fmt: skip
    md = split_by_reach(rep, rob, margin=cut)
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]]
            for ln in md.splitlines() if ln.startswith("| ") and "fault" not in ln}  # fmt: skip
    # none: trial 0 bagged, trial 1 not; camera: trial 0 a false success, trial 1 bagged
    first_in = within[0]
    assert rows["none"][0] == ("1/1" if first_in else "0/1")
    assert rows["none"][2] == ("0/1" if first_in else "1/1")
    assert rows["camera"][0] == ("0/1" if first_in else "1/1")
    assert rows["camera"][4] == "1" and rows["none"][4] == "0"
    beyond = rep.trials[0 if not first_in else 1]
    assert f"{beyond.obj.name} start {beyond.start}" in md.splitlines()[-1]
    # every run counted once, in one of the two
    assert "[" in rows["none"][1] and "[" in rows["none"][3]


def test_split_by_reach_bad_input() -> None:
    specs = generate_object_specs(1, rng=3)
    rep = run_reach(specs, 1, n_shapes=2, seed=3)
    rob = _robustness(specs, rep, {"none": [(True, True)]})
    with pytest.raises(ValueError, match="seed 4 is not the reach run's 3"):
        split_by_reach(rep, {**rob, "seed": 4})
    stray = {"seed": 3, "runs": [{"obj": {"name": "99-box"}, "start": 0, "fault": "none",
                                  "success": True, "verdict": True}]}  # fmt: skip
    with pytest.raises(ValueError, match="no reach trial for 99-box start 0"):
        split_by_reach(rep, stray)
    with pytest.raises(KeyError):
        split_by_reach(rep, {"seed": 3, "runs": [{"start": 0}]})
    with pytest.raises(ValueError, match="margin"):
        split_by_reach(rep, rob, margin=float("nan"))
