"""The closed-loop obstacle benchmark: its starts, its cameras, a run, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from soibag.benchmarks.obstacles import (
    OBSTACLE_SCENES,
    START_CLEARANCE,
    obstacle_cameras,
    obstacle_scene,
    obstacle_start,
    run_obstacle_trial,
    run_obstacles,
)
from soibag.sim import BagRimSim


@pytest.mark.parametrize("name", OBSTACLE_SCENES)
def test_starts_keep_the_grasps_and_the_rim_clear(name: str) -> None:
    for seed in range(2):
        kw = obstacle_start(name, seed)
        sim = BagRimSim(**kw)
        scene = kw["scene"]
        grasps = np.concatenate([sim.grasp_positions(), sim.clamped_positions().reshape(-1, 3)])
        # brute force: every grasp point's distance to every box, by the boxes' own test
        d = scene.signed_distance_and_normal(grasps)[0]
        assert d.min() >= START_CLEARANCE - 1e-9
        assert scene.collision(np.asarray(sim.rim())) is None
        assert obstacle_start(name, seed)["rng"] == kw["rng"]  # reproducible


def test_the_cameras_see_the_rim_under_the_obstacles() -> None:
    from soibag.perception import rim_cloud

    kw = obstacle_start("narrow_passage", 0)
    sim = BagRimSim(**kw)
    top, side = obstacle_cameras(sim, "narrow_passage", 0)
    seen = [rim_cloud(c.capture()).shape[0] for c in (top, side)]
    assert seen[1] > 2 * seen[0]  # the walls hide the rim from above, not from the side


def test_the_shelf_cameras_stand_at_its_open_front() -> None:
    """The board hides the rim from a top-down camera; the two front cameras, above and
    below the rail, both see it (the lower one the more at the start, under the rail)."""
    from soibag.perception import rim_cloud
    from soibag.sim import SimDepthCamera

    kw = obstacle_start("cluttered_shelf", 0)
    sim = BagRimSim(**kw)
    upper, lower = obstacle_cameras(sim, "cluttered_shelf", 0)
    assert rim_cloud(SimDepthCamera(sim, rng=0).capture()).shape[0] == 0  # the board
    seen = [rim_cloud(c.capture()).shape[0] for c in (upper, lower)]
    assert min(seen) > 500, seen
    poses = [c.T_world_camera for c in (upper, lower)]  # in front of the shelf (y < -0.3)
    assert all(p[1, 3] < -0.3 for p in poses)
    assert poses[0][2, 3] > 0.31 > poses[1][2, 3]  # above and below the front rail
    with pytest.raises(ValueError, match="no object"):
        obstacle_cameras(BagRimSim(), "cluttered_shelf", 0)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="unknown obstacle scene 'shelf'; known: narrow"):
        obstacle_scene("shelf")
    with pytest.raises(ValueError, match="unknown obstacle scene"):
        run_obstacles(["narrow_passage", "nope"], 1)
    with pytest.raises(ValueError, match="starts must be at least 1"):
        run_obstacles(["overhang"], 0)
    with pytest.raises(ValueError, match="at least one scene"):
        run_obstacles([], 1)
    with pytest.raises(ValueError, match="max_tries"):
        obstacle_start("overhang", 0, max_tries=0)


def test_a_run_under_the_overhanging_plate_bags() -> None:
    trial = run_obstacle_trial("overhang", 0)
    assert trial.success and trial.said_bagged and not trial.false_success, trial.reason


def test_cli(tmp_path) -> None:  # type: ignore[no-untyped-def]
    bad = subprocess.run(
        [sys.executable, "-m", "soibag.cli", "bench", "obstacles", "--scenes", "moon"],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert bad.returncode == 2 and "unknown scene(s) moon; known: narrow_passage" in bad.stderr
    out = tmp_path / "o.json"
    run = subprocess.run(
        [sys.executable, "-m", "soibag.cli", "bench", "obstacles", "--scenes", "overhang",
         "--starts", "1", "--out", str(out)],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "| overhang | 1/1 |" in run.stdout and "[1/1] overhang start 0: bagged" in run.stderr
    data = json.loads(out.read_text())
    assert data["trials"][0]["scene"] == "overhang" and data["trials"][0]["success"]
