"""Benchmark of :func:`soibag.planning.plan_soi_path`: CBiRRT against the FFG-RRT and TS-RRT
baselines (the paper's Table 2, planning columns) on the same scenes, seeds and budgets.

Scenes: the paper's four objects (coffee box, canned pineapple, grapefruit, triangular
prism), each bagged from an initial rim held open 10–15 cm below it and offset sideways in
a direction drawn from the seed, and one obstacle scene after the paper's Fig. 15j: the
coffee box with a box obstacle beside it that blocks the straight deformation from a fixed
initial rim.  Then the two harder scenes of :func:`soibag.scenarios.hard_planning_cases`:
``narrow_passage`` (the rim must move under a 20 cm slot between two walls, squeeze and
rise through it) and ``cluttered_shelf`` (the rim must pass under a shelf's front rail and
above low clutter before rising into the compartment).  ``x†`` and ``x*`` come from
:func:`soibag.ellipse_fit.bagging_soi` (``ω = 0.68`` m, ``γ = 0.05`` m).

The ``straight`` column counts the seeds whose straight keypoint interpolation
``x0 → x† → x*`` (between the projected ends, checked as tree edges are) is already
collision-free: where it is, the first goal-directed extension of every planner reaches
the goal, and the planners cannot differ in success.

For every plan the report checks, outside the timing, that each waypoint is collision-free,
is on the stable manifold (``project_stable`` returns it unchanged, C4 met) and lies within
``max_keypoint_step`` of its neighbour.
"""

from __future__ import annotations

import statistics

from soibag.benchmarks.report import format_table
from soibag.planning import PLANNERS, PlannerConfig, plan_soi_path
from soibag.scenarios import (
    HARD_SCENES,
    N_X,
    PERIMETER,
    check_plan,
    hard_planning_cases,
    planning_cases,
    straight_path_clear,
)

__all__ = ["PAPER_TABLE2", "run"]

#: The paper's Table 2, planning columns: (success, "mean ± std s") per object and planner.
PAPER_TABLE2: dict[str, dict[str, tuple[str, str]]] = {
    "coffee_box": {
        "ffg_rrt": ("6/10", "3.87 ± 1.97"),
        "ts_rrt": ("7/10", "6.32 ± 1.08"),
        "cbirrt": ("9/10", "5.13 ± 1.26"),
    },
    "canned_pineapple": {
        "ffg_rrt": ("8/10", "2.37 ± 0.87"),
        "ts_rrt": ("8/10", "5.58 ± 1.13"),
        "cbirrt": ("10/10", "4.21 ± 0.98"),
    },
    "grapefruit": {
        "ffg_rrt": ("7/10", "3.89 ± 1.18"),
        "ts_rrt": ("9/10", "6.85 ± 0.56"),
        "cbirrt": ("10/10", "4.98 ± 1.93"),
    },
    "triangular_prism": {
        "ffg_rrt": ("6/10", "3.58 ± 1.11"),
        "ts_rrt": ("7/10", "7.32 ± 1.34"),
        "cbirrt": ("9/10", "5.32 ± 1.56"),
    },
}


def run(quick: bool = False) -> str:
    """Plan every scene with every planner over 10 seeds (1 when ``quick``); the report.

    Parameters
    ----------
    quick : bool, optional
        One seed and a shorter time budget (a smoke run, not for quoting figures).

    Returns
    -------
    str
        A Markdown table: per scene, the seeds whose straight path is clear
        (:func:`soibag.scenarios.straight_path_clear`); per scene and planner, successes,
        median and mean ± std plan
        time (successful and failed plans alike), waypoints, the validity check, and the
        paper's Table 2 figures for reference (its own hardware and implementation).
    """
    seeds = range(1) if quick else range(10)
    config = PlannerConfig(time_limit=2.0 if quick else 10.0)
    rows: list[list[object]] = []
    cbirrt_times: list[float] = []
    hard_times: list[float] = []
    for case in planning_cases() + hard_planning_cases():
        straight = sum(straight_path_clear(case, seed, config) for seed in seeds)
        for planner in PLANNERS:
            times: list[float] = []
            ok = 0
            valid = 0
            n_way: list[int] = []
            why = ""
            for seed in seeds:
                x0 = case.start(seed)
                plan = plan_soi_path(
                    x0,
                    case.x_dagger,
                    case.x_star,
                    perimeter=PERIMETER,
                    scene=case.scene,
                    planner=planner,
                    config=config,
                    rng=seed,
                )
                times.append(plan.time_s)
                if plan.success:
                    ok += 1
                    n_way.append(plan.waypoints.shape[0])
                    good, reason = check_plan(plan, case.scene, config)
                    valid += int(good)
                    why = why or reason
            if planner == "cbirrt":
                (hard_times if case.name in HARD_SCENES else cbirrt_times).extend(times)
            std = statistics.pstdev(times) if len(times) > 1 else 0.0
            paper = PAPER_TABLE2.get(case.name, {}).get(planner, ("-", "-"))
            rows.append(
                [
                    case.name,
                    f"{straight}/{len(seeds)}",
                    planner,
                    f"{ok}/{len(times)}",
                    f"{statistics.median(times):.3f}",
                    f"{statistics.fmean(times):.3f} ± {std:.3f}",
                    f"{statistics.median(n_way):.0f}" if n_way else "-",
                    f"{valid}/{ok}" + (f" ({why})" if why else ""),
                    f"{paper[0]}, {paper[1]}",
                ]
            )
    table = format_table(
        [
            "scene",
            "straight",
            "planner",
            "success",
            "median s",
            "mean ± std s",
            "waypoints",
            "valid",
            "paper Table 2",
        ],
        rows,
    )
    overall = statistics.median(cbirrt_times)
    return (
        "plan_soi_path: CBiRRT vs FFG-RRT / TS-RRT baselines "
        f"(omega={PERIMETER} m, n_x={N_X}, {len(seeds)} seeds, budget {config.time_limit} s)\n"
        + table
        + f"\nCBiRRT median plan time over the paper's scenes: {overall:.3f} s "
        "(target <= 0.25 s)\n"
        + f"CBiRRT median plan time over the hard scenes: {statistics.median(hard_times):.3f} s "
        "(target < 2 s)\n"
    )
