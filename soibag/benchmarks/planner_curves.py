"""Planner success against a time budget: ``soibag bench planners``.

Table 2 counts successes at one budget, and on a fast machine all three planners reach
10/10 on the paper's scenes, so the counts no longer separate them.  Planners are compared
instead as OMPL's Planner Arena does: the share of runs solved within each budget, drawn
as a curve over the budget.

Each run (scene, planner, seed) is planned once, with the largest budget and no iteration
cap (:attr:`~soibag.planning.PlannerConfig.max_iters` is set beyond reach, so only time
bounds the search).  A search from a given seed does not depend on its budget until the
budget stops it, so the run tells whether a smaller budget ``b`` would have solved it: the
plan succeeded, took at most ``b`` in all, and its pre-bagging stage ended within the share
of ``b`` the planner gives that stage (:attr:`~soibag.planning.PlannerConfig.stage1_share`
of what is left after the set-up; :func:`solved_within`).  One run per seed thus gives the
whole curve, and the curve is monotone by construction.

Scenes are those of the planning benchmark: the paper's four objects and the obstacle
scene after its Fig. 15j (:func:`soibag.scenarios.planning_cases`), and the two hard
scenes (:func:`soibag.scenarios.hard_planning_cases`).  The report gives the curve per
scene group (``paper``, ``hard``) and planner, and per scene.
"""

from __future__ import annotations

import concurrent.futures
import functools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from soibag._format import summary_repr
from soibag._validate import check_int
from soibag.benchmarks.executors import RAISED, error_text, run_jobs
from soibag.benchmarks.report import format_table
from soibag.benchmarks.table2 import wilson_interval
from soibag.planning import PLANNERS, PlannerConfig, plan_soi_path, planner_names
from soibag.scenarios import (
    HARD_SCENES,
    PERIMETER,
    PlanningCase,
    hard_planning_cases,
    planning_cases,
)

__all__ = [
    "DEFAULT_BUDGETS",
    "PlannerCurves",
    "PlannerRun",
    "check_budgets",
    "run_planner_curves",
    "solved_within",
]

#: Budgets of the curve, seconds (log-spaced, as Planner Arena draws them).
DEFAULT_BUDGETS: tuple[float, ...] = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0)
#: An iteration cap no search reaches in the largest budget: only time bounds the runs.
_NO_ITERATION_CAP = 10**9


@dataclass(frozen=True, repr=False)
class PlannerRun:
    """One plan, with the largest budget.

    Attributes
    ----------
    scene : str
        The scene's name.
    planner : str
        The planner's registry name.
    seed : int
        The start and the planner's seed.
    success : bool
        The plan reached ``x*``.
    time_s : float
        The whole plan's wall-clock time, s.
    stage_time_s : tuple of float
        Time spent in the pre-bagging and bagging stages, s.
    stage1_share : float
        The planner's share of the budget for the pre-bagging stage.
    message : str
        The planner's message (why it failed, or ``"planned"``).
    """

    scene: str
    planner: str
    seed: int
    success: bool
    time_s: float
    stage_time_s: tuple[float, float]
    stage1_share: float
    message: str

    __repr__ = summary_repr


def solved_within(run: PlannerRun, budget: float) -> bool:
    """Whether the run's search would have succeeded with ``budget`` seconds.

    The plan must have succeeded, taken at most ``budget`` in all, and finished its
    pre-bagging stage within ``stage1_share`` of the budget left after the set-up (the time
    outside the two stages, counted before the first).

    Parameters
    ----------
    run : PlannerRun
        A run planned with a budget of at least ``budget``.
    budget : float
        Seconds, positive.

    Returns
    -------
    bool
    """
    if not run.success or run.time_s > budget:
        return False
    setup = max(run.time_s - sum(run.stage_time_s), 0.0)
    return run.stage_time_s[0] <= run.stage1_share * (budget - setup)


def check_budgets(budgets: Sequence[float]) -> tuple[float, ...]:
    """The budgets, sorted, each positive and finite, at least one.

    Parameters
    ----------
    budgets : sequence of float
        Seconds.

    Returns
    -------
    tuple of float
        Sorted ascending, duplicates removed.

    Raises
    ------
    ValueError
        No budgets, or one that is not a positive finite number.
    """
    values = list(budgets)
    if not values:
        raise ValueError("budgets: a curve needs at least one budget (seconds), got none")
    out: list[float] = []
    for b in values:
        try:
            f = float(b)
        except (TypeError, ValueError):
            raise ValueError(f"budgets: {b!r} is not a number of seconds") from None
        if not (math.isfinite(f) and f > 0.0):
            raise ValueError(
                f"budgets: each budget must be a positive number of seconds, got {b!r}"
            )
        out.append(f)
    return tuple(sorted(set(out)))


@functools.lru_cache(maxsize=1)
def _cases() -> dict[str, PlanningCase]:
    return {c.name: c for c in planning_cases() + hard_planning_cases()}


def _plan(name: str, planner: str, seed: int, limit: float) -> PlannerRun:
    case = _cases()[name]
    config = PlannerConfig(time_limit=limit, max_iters=_NO_ITERATION_CAP)
    plan = plan_soi_path(case.start(seed), case.x_dagger, case.x_star, perimeter=PERIMETER,
                         scene=case.scene, planner=planner, config=config, rng=seed)  # fmt: skip
    stages = (float(plan.stage_time_s[0]), float(plan.stage_time_s[1]))
    return PlannerRun(name, planner, seed, bool(plan.success), float(plan.time_s), stages,
                      config.stage1_share, plan.message)  # fmt: skip


@dataclass(frozen=True, repr=False)
class PlannerCurves:
    """The runs of a planner comparison and their success-against-budget curves.

    Attributes
    ----------
    runs : tuple of PlannerRun
        Scene by scene, planner by planner, seed by seed.
    budgets : tuple of float
        The curve's budgets, s, ascending; the runs were planned with the last.
    """

    runs: tuple[PlannerRun, ...]
    budgets: tuple[float, ...]

    __repr__ = summary_repr

    def group(self, scene: str) -> str:
        """``"hard"`` for the hard scenes, ``"paper"`` for the others."""
        return "hard" if scene in HARD_SCENES else "paper"

    def planners(self) -> list[str]:
        """The planners compared, in run order."""
        return list(dict.fromkeys(r.planner for r in self.runs))

    def select(self, planner: str, where: str) -> list[PlannerRun]:
        """The runs of ``planner`` in a scene group (``"paper"``, ``"hard"``, ``"all"``) or
        one scene (its name)."""
        return [r for r in self.runs if r.planner == planner
                and where in ("all", r.scene, self.group(r.scene))]  # fmt: skip

    def curve(self, planner: str, where: str = "all") -> list[float]:
        """Share of the runs solved within each budget (one value per budget)."""
        runs = self.select(planner, where)
        if not runs:
            raise ValueError(f"no runs of planner {planner!r} in {where!r}")
        return [sum(solved_within(r, b) for r in runs) / len(runs) for b in self.budgets]

    def to_markdown(self) -> str:
        """Tables: solved within each budget per scene group and planner (with the Wilson
        95 % interval at the largest budget), then per scene."""
        head = ["scenes", "planner", "runs", *(f"≤ {b:g} s" for b in self.budgets),
                f"95 % interval at {self.budgets[-1]:g} s"]  # fmt: skip
        rows: list[list[object]] = []
        for where in ("paper", "hard", "all"):
            for planner in self.planners():
                runs = self.select(planner, where)
                if not runs:
                    continue
                counts = [sum(solved_within(r, b) for r in runs) for b in self.budgets]
                lo, hi = wilson_interval(counts[-1], len(runs))
                rows.append([where, planner, len(runs), *(f"{c / len(runs):.0%}" for c in counts),
                             f"[{lo:.2f}, {hi:.2f}]"])  # fmt: skip
        scenes = list(dict.fromkeys(r.scene for r in self.runs))
        per_scene: list[list[object]] = []
        for scene in scenes:
            for planner in self.planners():
                runs = self.select(planner, scene)
                counts = [sum(solved_within(r, b) for r in runs) for b in self.budgets]
                per_scene.append([scene, planner, len(runs), *(f"{c}/{len(runs)}" for c in counts)])
        n_seeds = len({r.seed for r in self.runs})
        return (
            "planners against a time budget (Planner Arena): share of runs solved within "
            f"each budget; {n_seeds} seeds per scene and planner, each planned once with "
            f"{self.budgets[-1]:g} s and no iteration cap; paper: the four objects and the "
            "obstacle scene, hard: "
            + ", ".join(HARD_SCENES)
            + "\n"
            + format_table(head, rows)
            + "\nper scene:\n"
            + format_table(head[:-1], per_scene)
        )

    def to_json(self) -> str:
        """The budgets and every run, as JSON."""
        return json.dumps({"budgets": list(self.budgets), "runs": [asdict(r) for r in self.runs]},
                          indent=1)  # fmt: skip

    @classmethod
    def from_json(cls, text: str) -> PlannerCurves:
        """Read :meth:`to_json`'s output back.

        Parameters
        ----------
        text : str
            The JSON text.
        """
        data: dict[str, Any] = json.loads(text)
        runs = []
        for r in data["runs"]:
            r = dict(r)
            r["stage_time_s"] = tuple(r["stage_time_s"])
            runs.append(PlannerRun(**r))
        return cls(tuple(runs), check_budgets(data["budgets"]))


def run_planner_curves(
    budgets: Sequence[float] = DEFAULT_BUDGETS,
    *,
    seeds: int = 10,
    scenes: Sequence[str] | None = None,
    planners: Sequence[str] = PLANNERS,
    executor: concurrent.futures.Executor | None = None,
    on_result: Callable[[PlannerRun], None] | None = None,
) -> PlannerCurves:
    """Plan every scene with every planner from ``seeds`` starts; the curves.

    Parameters
    ----------
    budgets : sequence of float, optional
        The curve's budgets, seconds; every run is planned with the largest.
    seeds : int, optional
        Starts (and planner seeds) per scene and planner, at least 1.
    scenes : sequence of str, optional
        Scene names of :func:`~soibag.scenarios.planning_cases` and
        :func:`~soibag.scenarios.hard_planning_cases` (default all seven).
    planners : sequence of str, optional
        Registered planner names (:func:`~soibag.planning.planner_names`; default the
        three of Table 2).
    executor : concurrent.futures.Executor, optional
        Runs the plans (a process pool, a Dask cluster's executor).  Plans are timed, so a
        pool with more workers than free cores slows each one; default: one after another
        here.  A plan that raises is a failed run whose message is the error; the others
        run on.
    on_result : callable, optional
        Called with each run as it finishes.

    Returns
    -------
    PlannerCurves

    Raises
    ------
    ValueError
        No budgets or a bad one, fewer than one seed, an unknown scene or planner.
    """
    bud = check_budgets(budgets)
    seeds = check_int(seeds, "seeds", minimum=1)
    known = _cases()
    names = list(known) if scenes is None else list(scenes)
    if not names:
        raise ValueError("scenes must name at least one scene")
    for name in names:
        if name not in known:
            raise ValueError(f"unknown scene {name!r}; known: {', '.join(known)}")
    chosen = list(planners)
    if not chosen:
        raise ValueError("planners must name at least one planner")
    registered = planner_names()
    for p in chosen:
        if p not in registered:
            raise ValueError(f"unknown planner {p!r}; known: {', '.join(registered)}")
    jobs = [(n, p, s, bud[-1]) for n in names for p in chosen for s in range(seeds)]

    def raised(i: int, exc: BaseException, tb: str) -> PlannerRun:
        n, p, s, _ = jobs[i]
        return PlannerRun(n, p, s, False, math.nan, (math.nan, math.nan),
                          PlannerConfig().stage1_share, f"{RAISED}: {error_text(exc)}")  # fmt: skip

    results: dict[int, PlannerRun] = {}
    for i, run in run_jobs(_plan, jobs, executor, raised):
        results[i] = run
        if on_result is not None:
            on_result(run)
    runs = [results[i] for i in range(len(jobs))]
    return PlannerCurves(tuple(runs), bud)
