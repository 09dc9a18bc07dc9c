"""Planner success against a time budget (``soibag bench planners``)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from soibag.benchmarks.planner_curves import (
    PlannerCurves,
    PlannerRun,
    check_budgets,
    run_planner_curves,
    solved_within,
)
from soibag.planning import PlannerConfig, plan_soi_path
from soibag.scenarios import PERIMETER, planning_cases


def _run(
    success: bool, t1: float, t2: float, setup: float = 0.0, share: float = 0.75
) -> PlannerRun:
    return PlannerRun("s", "cbirrt", 0, success, setup + t1 + t2, (t1, t2), share, "")


def test_solved_within_follows_the_planners_budget_split() -> None:
    """Closed form of plan_soi_path's budget: stage 1 gets ``share`` of what the set-up
    leaves, the whole plan the budget."""
    run = _run(True, 0.3, 0.1, setup=0.1)  # 0.5 s in all
    assert not solved_within(run, 0.49)  # not in time
    # stage 1 needs 0.3 <= 0.75 (b - 0.1): b >= 0.5
    assert solved_within(run, 0.5)
    late_stage1 = _run(True, 0.6, 0.01, setup=0.0)
    assert not solved_within(late_stage1, 0.7)  # 0.6 > 0.75 * 0.7 although 0.61 <= 0.7
    assert solved_within(late_stage1, 0.8)
    assert not solved_within(_run(False, 0.01, 0.01), 100.0)  # a failed plan never counts


def test_a_smaller_budget_replays_the_same_search() -> None:
    """The premise of deriving the curve from one run: a budget that does not stop the
    search leaves the plan unchanged (same waypoints), so the run tells what it would do."""
    case = planning_cases()[0]
    x0 = case.start(0)
    kw = {"perimeter": PERIMETER, "scene": case.scene, "planner": "cbirrt", "rng": 0}
    big = plan_soi_path(x0, case.x_dagger, case.x_star,
                        config=PlannerConfig(time_limit=5.0, max_iters=10**9), **kw)  # fmt: skip
    assert big.success
    small = plan_soi_path(x0, case.x_dagger, case.x_star,
                          config=PlannerConfig(time_limit=max(20 * big.time_s, 0.5),
                                               max_iters=10**9), **kw)  # fmt: skip
    np.testing.assert_array_equal(small.waypoints, big.waypoints)


@pytest.mark.parametrize(
    ("budgets", "match"),
    [([], "at least one budget"), ([0.1, -1.0], "positive"), ([math.nan], "positive"),
     ([math.inf], "positive"), (["fast"], "not a number")],
)
def test_bad_budgets(budgets: list[object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        check_budgets(budgets)  # type: ignore[arg-type]


def test_budgets_sorted_and_deduplicated() -> None:
    assert check_budgets([1, 0.1, 1.0, "0.3"]) == (0.1, 0.3, 1.0)  # type: ignore[list-item]


def test_bad_requests() -> None:
    with pytest.raises(ValueError, match="unknown scene 'nowhere'"):
        run_planner_curves(scenes=["nowhere"], seeds=1)
    with pytest.raises(ValueError, match="unknown planner 'astar'"):
        run_planner_curves(scenes=["coffee_box"], planners=["astar"], seeds=1)
    with pytest.raises(ValueError, match="seeds"):
        run_planner_curves(scenes=["coffee_box"], seeds=0)
    with pytest.raises(ValueError, match="at least one budget"):
        run_planner_curves([], scenes=["coffee_box"], seeds=1)


def test_curves_on_one_scene(tmp_path: Path) -> None:
    got: list[PlannerRun] = []
    curves = run_planner_curves((0.001, 5.0), seeds=2, scenes=["coffee_box"],
                                planners=["cbirrt", "ffg_rrt"], on_result=got.append)  # fmt: skip
    assert len(curves.runs) == len(got) == 4
    for planner in ("cbirrt", "ffg_rrt"):
        low, high = curves.curve(planner, "paper")
        assert low == 0.0  # nothing plans in a millisecond
        assert high == 1.0  # the coffee box is easy at 5 s (Table 2: 10/10)
        assert low <= high
    text = curves.to_markdown()
    assert "| paper  | cbirrt  | 2    | 0%" in text and "per scene:" in text
    back = PlannerCurves.from_json(curves.to_json())
    assert back.runs == curves.runs and back.budgets == curves.budgets
    with pytest.raises(ValueError, match="no runs of planner 'ts_rrt'"):
        curves.curve("ts_rrt")

    import matplotlib

    matplotlib.use("Agg")
    from soibag.plot import plot_planner_curves

    fig = plot_planner_curves(curves)
    (ax,) = fig.axes  # only the paper's group was run
    assert ax.get_xscale() == "log"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["CBiRRT (ours)", "FFG-RRT"]
    fig.savefig(tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 5_000
    with pytest.raises(TypeError, match="PlannerCurves"):
        plot_planner_curves("curves")  # type: ignore[arg-type]


def test_a_plan_that_raises_is_a_failed_run(monkeypatch: pytest.MonkeyPatch) -> None:
    import soibag.benchmarks.planner_curves as pc

    real = pc._plan

    def flaky(name: str, planner: str, seed: int, limit: float) -> PlannerRun:
        if seed == 1:
            raise RuntimeError("disk on fire")
        return real(name, planner, seed, limit)

    monkeypatch.setattr(pc, "_plan", flaky)
    curves = run_planner_curves((0.5, 5.0), seeds=2, scenes=["coffee_box"], planners=["cbirrt"])
    ok, bad = curves.runs
    assert ok.success and ok.seed == 0
    assert not bad.success and bad.seed == 1 and "disk on fire" in bad.message
    assert curves.curve("cbirrt") == [0.5, 0.5]  # the failed run counts in the denominator


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "soibag", "bench", "planners", *args],
                          capture_output=True, text=True, timeout=300, check=False)  # fmt: skip


def test_cli_refuses_a_curve_with_no_budgets() -> None:
    out = _cli("--budgets", ",")
    assert out.returncode == 2
    assert "--budgets" in out.stderr and "at least one budget" in out.stderr
    out = _cli("--budgets", "0.1,-2")
    assert out.returncode == 2 and "positive" in out.stderr
    out = _cli("--seeds", "0")
    assert out.returncode == 2 and "--seeds must be >= 1" in out.stderr


def test_cli_writes_the_table_json_and_figure(tmp_path: Path) -> None:
    js, png = tmp_path / "runs.json", tmp_path / "curves.png"
    out = _cli("--budgets", "0.05,2", "--seeds", "1", "--scenes", "coffee_box",
               "--out", str(js), "--plot", str(png))  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "Planner Arena" in out.stdout and "| paper" in out.stdout
    assert out.stderr.count("coffee_box") == 3  # a progress line per run
    assert len(PlannerCurves.from_json(js.read_text()).runs) == 3
    assert png.stat().st_size > 5_000
    bad = _cli("--plot", str(tmp_path / "missing" / "x.png"))
    assert bad.returncode == 2 and "no such directory" in bad.stderr
