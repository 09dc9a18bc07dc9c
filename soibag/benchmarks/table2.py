"""The paper's Table 2, reproduced: ``soibag bench table2`` and :func:`run_table2`.

For each of the paper's four objects the table has, per method,

* **planning** trials (CBiRRT — ours — and the FFG-RRT and TS-RRT baselines): success out
  of ``N`` and the plan time, mean ± standard deviation over all trials;
* **manipulation** trials, closed-loop on the simulator over randomised bags from hard
  starts (:func:`soibag.scenarios.bagging_start`): ours (CBiRRT + the shape MPC) against
  the IBVS and SSVS servo baselines, success out of ``M`` judged by the pipeline's own
  success test (:func:`soibag.loop.run_bagging`).

Every success rate carries a Wilson 95 % score interval, and the paper's own figures stand
beside ours.  They are not the same experiment: the paper's trials are real bags on its
robots; ours are simulated bags on this machine.  Counts can be compared as "does the
method succeed on this task", times only as orders of magnitude.

Trials are independent and each is a pure function of its :class:`TrialSpec` (its seed
is derived from the table's seed and the trial's identity, never from the order in which
trials run), so any :class:`concurrent.futures.Executor` — a process pool, a Dask
cluster's (:func:`~soibag.benchmarks.executors.dask_executor`) — gives the same counts as
a serial run.
"""

from __future__ import annotations

import concurrent.futures
import json
import logging
import math
import statistics
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from soibag._format import summary_repr
from soibag.benchmarks.executors import RAISED, error_text, run_jobs
from soibag.benchmarks.report import format_table, progress_bar
from soibag.benchmarks.table2_trials import (
    TrialKind,
    TrialResult,
    TrialSpec,
    check_names,
    run_trial,
)

__all__ = [
    "PAPER_OBJECTS",
    "PAPER_TABLE2",
    "Table2",
    "TrialResult",
    "TrialSpec",
    "load_trials",
    "run_table2",
    "run_trial",
    "table2_specs",
    "wilson_interval",
]

logger = logging.getLogger(__name__)

#: The paper's four objects (Table 2, Exp 1–4).
PAPER_OBJECTS: tuple[str, ...] = (
    "coffee_box",
    "canned_pineapple",
    "grapefruit",
    "triangular_prism",
)

#: The paper's Table 2, per object and method: (planning success, planning time "mean ± std"
#: s, manipulation success); ``"-"`` where the paper has no entry.
PAPER_TABLE2: Mapping[str, Mapping[str, tuple[str, str, str]]] = {
    "coffee_box": {
        "ffg_rrt": ("6/10", "3.87 ± 1.97", "8/8"),
        "ts_rrt": ("7/10", "6.32 ± 1.08", "8/8"),
        "ibvs": ("-", "-", "4/8"),
        "ssvs": ("-", "-", "5/8"),
        "ours": ("9/10", "5.13 ± 1.26", "8/8"),
    },
    "canned_pineapple": {
        "ffg_rrt": ("8/10", "2.37 ± 0.87", "8/8"),
        "ts_rrt": ("8/10", "5.58 ± 1.13", "8/8"),
        "ibvs": ("-", "-", "7/8"),
        "ssvs": ("-", "-", "7/8"),
        "ours": ("10/10", "4.21 ± 0.98", "8/8"),
    },
    "grapefruit": {
        "ffg_rrt": ("7/10", "3.89 ± 1.18", "8/8"),
        "ts_rrt": ("9/10", "6.85 ± 0.56", "8/8"),
        "ibvs": ("-", "-", "5/8"),
        "ssvs": ("-", "-", "6/8"),
        "ours": ("10/10", "4.98 ± 1.93", "8/8"),
    },
    "triangular_prism": {
        "ffg_rrt": ("6/10", "3.58 ± 1.11", "8/8"),
        "ts_rrt": ("7/10", "7.32 ± 1.34", "8/8"),
        "ibvs": ("-", "-", "6/8"),
        "ssvs": ("-", "-", "7/8"),
        "ours": ("9/10", "5.32 ± 1.56", "8/8"),
    },
}

#: Table rows in the paper's order: (row key, label, planner or None, controller or None).
_ROWS: tuple[tuple[str, str, str | None, str | None], ...] = (
    ("ffg_rrt", "FFG-RRT", "ffg_rrt", None),
    ("ts_rrt", "TS-RRT", "ts_rrt", None),
    ("ibvs", "IBVS", None, "ibvs"),
    ("ssvs", "SSVS", None, "ssvs"),
    ("ours", "Ours (CBiRRT + MPC)", "cbirrt", "mpc"),
)
#: A row's label where only its planner ran (the planning-only scenes).
_PLANNER_LABELS: Mapping[str, str] = {"cbirrt": "CBiRRT (ours)"}
#: The mark on our empty manipulation cell of the FFG-RRT and TS-RRT rows, and its note.
_NO_MANIPULATION_MARK = "(a)"
_NO_MANIPULATION_NOTE = (
    "(a) FFG-RRT and TS-RRT are planners: our reproduction runs no manipulation trial for "
    "them (the closed loop runs for the controllers IBVS, SSVS and ours, the MPC following "
    "CBiRRT's plan). The paper reports 8/8 manipulation success in these rows, without "
    "naming the controller that executed their plans (presumably its MPC)."
)


def wilson_interval(
    successes: int, trials: int, *, confidence: float = 0.95
) -> tuple[float, float]:
    """Wilson score interval of a success rate (Wilson 1927).

    Parameters
    ----------
    successes : int
        Number of successes, ``0 ≤ successes ≤ trials``.
    trials : int
        Number of trials, at least 1.
    confidence : float, optional
        Confidence level in (0, 1).

    Returns
    -------
    low, high : float
        The interval's bounds on the success probability.

    Notes
    -----
    ``(p̂ + z²/2n ± z·sqrt(p̂(1−p̂)/n + z²/4n²)) / (1 + z²/n)`` with ``z`` the normal
    quantile; computed by :meth:`scipy.stats.binomtest` ``.proportion_ci(method="wilson")``.
    Unlike the normal-approximation interval it stays inside [0, 1] and is not empty at
    0/n or n/n — the cases a table of 8/8 is full of.
    """
    if isinstance(successes, bool) or not isinstance(successes, int | np.integer):
        raise TypeError(f"successes must be an int, got {type(successes).__name__}")
    if isinstance(trials, bool) or not isinstance(trials, int | np.integer):
        raise TypeError(f"trials must be an int, got {type(trials).__name__}")
    if trials < 1:
        raise ValueError(f"trials must be at least 1, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, trials={trials}], got {successes}")
    if not (isinstance(confidence, float | int) and 0.0 < float(confidence) < 1.0):
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    from scipy.stats import binomtest  # scipy.stats is slow to import: only when used

    ci = binomtest(int(successes), int(trials)).proportion_ci(
        confidence_level=float(confidence), method="wilson"
    )
    return float(ci.low), float(ci.high)


def table2_specs(
    objects: Sequence[str] = PAPER_OBJECTS,
    *,
    scenes: Sequence[str] = (),
    planning_trials: int = 10,
    manipulation_trials: int = 8,
    planners: Sequence[str] = ("ffg_rrt", "ts_rrt", "cbirrt"),
    controllers: Sequence[str] = ("ibvs", "ssvs", "mpc"),
    seed: int = 0,
) -> list[TrialSpec]:
    """Every trial of a table, in a fixed order.

    Parameters
    ----------
    objects : sequence of str, optional
        Catalogue object names.
    scenes : sequence of str, optional
        Further planning scenes (planning trials only), e.g.
        :data:`soibag.scenarios.HARD_SCENES`.
    planning_trials, manipulation_trials : int, optional
        Trials per (object, planner) and per (object, controller); 0 leaves that half out.
    planners, controllers : sequence of str, optional
        Registered planner and controller names.
    seed : int, optional
        The table's seed.

    Returns
    -------
    list of TrialSpec
    """
    for name, value in (
        ("planning_trials", planning_trials),
        ("manipulation_trials", manipulation_trials),
        ("seed", seed),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be a non-negative int, got {value!r}")
    if planning_trials == 0 and manipulation_trials == 0:
        raise ValueError("planning_trials and manipulation_trials are both 0: nothing to run")
    if not objects:
        raise ValueError("objects is empty")
    specs: list[TrialSpec] = []
    for obj in objects:
        for planner in planners:
            specs += [TrialSpec("planning", obj, planner, i, seed) for i in range(planning_trials)]
        for ctrl in controllers:
            specs += [
                TrialSpec("manipulation", obj, ctrl, i, seed) for i in range(manipulation_trials)
            ]
    for scene in scenes:
        for planner in planners:
            specs += [
                TrialSpec("planning", scene, planner, i, seed) for i in range(planning_trials)
            ]
    return specs


@dataclass(frozen=True, repr=False)
class Table2:
    """The reproduced Table 2: every trial, and the table laid out like the paper's.

    Attributes
    ----------
    trials : tuple of TrialResult
        In the order of :func:`table2_specs`.
    objects : tuple of str
        The objects of the paper's table (planning and manipulation).
    scenes : tuple of str
        Further planning-only scenes, beyond the paper.
    planning_trials, manipulation_trials : int
        Trials per cell.
    seed : int
    wall_time_s : float
        Wall time of the whole run, s.
    workers : int
        Workers of the executor that ran it (1 for a serial run).
    """

    trials: tuple[TrialResult, ...]
    objects: tuple[str, ...]
    scenes: tuple[str, ...]
    planning_trials: int
    manipulation_trials: int
    seed: int
    wall_time_s: float = 0.0
    workers: int = 1

    __repr__ = summary_repr

    def cell(self, kind: TrialKind, obj: str, method: str) -> list[TrialResult]:
        """The trials of one cell."""
        return [
            t
            for t in self.trials
            if t.spec.kind == kind and t.spec.obj == obj and t.spec.method == method
        ]

    def successes(self, kind: TrialKind, obj: str, method: str) -> tuple[int, int]:
        """``(successes, trials)`` of one cell."""
        cell = self.cell(kind, obj, method)
        return sum(t.success for t in cell), len(cell)

    def outcomes(self) -> list[tuple[str, str, str, int, bool]]:
        """``(kind, obj, method, index, success)`` of every trial: what must not depend on
        the executor."""
        return [
            (t.spec.kind, t.spec.obj, t.spec.method, t.spec.index, t.success) for t in self.trials
        ]

    @property
    def raised(self) -> tuple[TrialResult, ...]:
        """The trials that raised (here or in a worker) instead of running to a verdict;
        each counts as a failure, its error as its reason."""
        return tuple(t for t in self.trials if t.raised)

    def _rate(self, kind: TrialKind, obj: str, method: str | None) -> str:
        if method is None:
            return "-"
        k, n = self.successes(kind, obj, method)
        if n == 0:
            return "-"
        lo, hi = wilson_interval(k, n)
        return f"{k}/{n} [{lo:.2f}, {hi:.2f}]"

    def _time(self, obj: str, planner: str | None) -> str:
        if planner is None:
            return "-"
        # a trial that raised has no plan time
        times = [t.time_s for t in self.cell("planning", obj, planner) if not t.raised]
        if not times:
            return "-"
        std = statistics.pstdev(times) if len(times) > 1 else 0.0
        return f"{statistics.fmean(times):.3f} ± {std:.3f}"

    def to_markdown(self) -> str:
        """The table in the paper's layout, ours and the paper's figures side by side.

        Returns
        -------
        str
            One Markdown table per object (the paper's 13 columns do not fit a page as
            one), rows FFG-RRT, TS-RRT, IBVS, SSVS, Ours as in the paper, a footnote on
            the manipulation cells the planner rows leave empty, then the planning-only
            scenes (rows named by planner) and notes.
        """

        out = [
            "Table 2 reproduced (ours: simulated bags on this machine; paper: real bags on "
            "its dual-CR5 set-up — compare success counts, not times).",
            f"seed {self.seed}; {self.planning_trials} planning and "
            f"{self.manipulation_trials} manipulation trials per cell; success with its "
            "Wilson 95 % interval; planning time mean ± std over all trials, s.",
            "",
        ]
        for obj in self.objects:
            rows = []
            for key, label, planner, ctrl in _ROWS:
                paper = PAPER_TABLE2.get(obj, {}).get(key, ("-", "-", "-"))
                # FFG-RRT / TS-RRT rows: planners only, no manipulation trial of ours beside
                # the paper's 8/8 — the footnote below the tables says why.
                manipulation = self._rate("manipulation", obj, ctrl)
                if ctrl is None and paper[2] != "-":
                    manipulation = f"{manipulation} {_NO_MANIPULATION_MARK}"
                rows.append(
                    [
                        label,
                        self._rate("planning", obj, planner),
                        paper[0],
                        self._time(obj, planner),
                        paper[1],
                        manipulation,
                        paper[2],
                    ]
                )
            out.append(f"### {obj}")
            out.append(
                format_table(
                    [
                        "method",
                        "planning success",
                        "paper",
                        "planning time (s)",
                        "paper (s)",
                        "manipulation success",
                        "paper",
                    ],
                    rows,
                )
            )
            out.append("")
        if self.objects:
            out.append(_NO_MANIPULATION_NOTE)
            out.append("")
        if self.scenes and self.planning_trials:
            out.append("### beyond the paper: scenes where the straight deformation is blocked")
            rows = []
            for scene in self.scenes:
                for _key, label, planner, _ in _ROWS:
                    if planner is None:
                        continue
                    rows.append(
                        [
                            scene,
                            _PLANNER_LABELS.get(planner, label),  # the planner, no controller
                            self._rate("planning", scene, planner),
                            self._time(scene, planner),
                        ]
                    )
            out.append(
                format_table(["scene", "planner", "planning success", "planning time (s)"], rows)
            )
            out.append("")
        if self.raised:
            out.append(
                f"{len(self.raised)} trial(s) raised instead of running to a verdict "
                "(each counted as a failure):"
            )
            out += [
                f"- {t.spec.kind} {t.spec.obj} {t.spec.method} #{t.spec.index}: {t.reason}"
                for t in self.raised
            ]
            out.append("")
        out.append(f"wall time {self.wall_time_s:.1f} s with {self.workers} worker(s)")
        return "\n".join(out) + "\n"

    def to_json(self) -> str:
        """Every trial and the table's settings as JSON."""
        return json.dumps(
            {
                "objects": list(self.objects),
                "scenes": list(self.scenes),
                "planning_trials": self.planning_trials,
                "manipulation_trials": self.manipulation_trials,
                "seed": self.seed,
                "wall_time_s": self.wall_time_s,
                "workers": self.workers,
                "trials": [t.to_dict() for t in self.trials],
            },
            indent=1,
        )


def _raised(spec: TrialSpec, exc: BaseException, tb: str) -> TrialResult:
    """The result of a trial that raised (here or in a worker): failed, with its error."""
    return TrialResult(
        spec=spec,
        success=False,
        time_s=math.nan,
        reason=error_text(exc),
        details={"outcome": RAISED, "traceback": tb},
    )


def _collect(
    specs: Sequence[TrialSpec],
    executor: concurrent.futures.Executor | None,
    on_result: Callable[[TrialResult], None] | None,
    progress: bool | None,
) -> Iterator[TrialResult]:
    bar = progress_bar(len(specs), "trial", enabled=progress)
    try:
        jobs = [(spec,) for spec in specs]
        for _, result in run_jobs(
            run_trial, jobs, executor, lambda i, exc, tb: _raised(specs[i], exc, tb)
        ):
            if on_result is not None:
                on_result(result)
            if bar is not None:
                bar.update(1)
            yield result
    finally:
        if bar is not None:
            bar.close()


def run_table2(
    objects: Sequence[str] = PAPER_OBJECTS,
    *,
    scenes: Sequence[str] = (),
    planning_trials: int = 10,
    manipulation_trials: int = 8,
    planners: Sequence[str] = ("ffg_rrt", "ts_rrt", "cbirrt"),
    controllers: Sequence[str] = ("ibvs", "ssvs", "mpc"),
    seed: int = 0,
    executor: concurrent.futures.Executor | None = None,
    workers: int | None = None,
    on_result: Callable[[TrialResult], None] | None = None,
    progress: bool | None = None,
) -> Table2:
    """Reproduce the paper's Table 2 (planning and manipulation trials).

    Parameters
    ----------
    objects : sequence of str, optional
        Catalogue object names (default: the paper's four).
    scenes : sequence of str, optional
        Further planning-only scenes beyond the paper (``soibag bench table2`` runs
        :data:`soibag.scenarios.HARD_SCENES`: a narrow passage and a cluttered shelf).
    planning_trials : int, optional
        Planning trials per object and planner (the paper: 10).
    manipulation_trials : int, optional
        Closed-loop trials per object and controller (the paper: 8).
    planners : sequence of str, optional
        Planner names of :func:`soibag.planning.plan_soi_path`.
    controllers : sequence of str, optional
        Controller names of :func:`soibag.loop.run_bagging`.
    seed : int, optional
        The table's seed; each trial's stream is derived from it and the trial's identity.
    executor : concurrent.futures.Executor, optional
        Runs the trials (any executor: a ``ProcessPoolExecutor``, a Dask cluster's,
        :func:`~soibag.benchmarks.executors.dask_executor`); ``None`` runs them serially
        in this process.
    workers : int, optional
        Recorded in the table (the executor's size); default 1 serially, else unknown (0).
    on_result : callable, optional
        Called with each :class:`TrialResult` as it finishes (in completion order), e.g. to
        save it at once.
    progress : bool, optional
        Show a tqdm progress bar; default: when stderr is a terminal.

    Returns
    -------
    Table2
        Trials in the order of :func:`table2_specs`, whatever order they finished in.  A
        trial that raised — here or in a worker — is a failed trial whose reason is the
        error (:attr:`TrialResult.raised`, :attr:`Table2.raised`); the others run on.

    Raises
    ------
    ValueError
        An unknown object, planner or controller name, or no trials to run.
    concurrent.futures.BrokenExecutor
        The executor broke (``BrokenProcessPool``: a worker process died): raised after
        every trial that did finish was handed to ``on_result``.
    """
    check_names([*objects, *scenes], planners, controllers)
    specs = table2_specs(
        objects,
        scenes=scenes,
        planning_trials=planning_trials,
        manipulation_trials=manipulation_trials,
        planners=planners,
        controllers=controllers,
        seed=seed,
    )
    t0 = time.perf_counter()
    by_spec = {r.spec: r for r in _collect(specs, executor, on_result, progress)}
    wall = time.perf_counter() - t0
    return Table2(
        trials=tuple(by_spec[s] for s in specs),
        objects=tuple(objects),
        scenes=tuple(scenes),
        planning_trials=planning_trials,
        manipulation_trials=manipulation_trials,
        seed=seed,
        wall_time_s=wall,
        workers=(1 if executor is None else 0) if workers is None else workers,
    )


def load_trials(paths: Iterable[Path]) -> list[TrialResult]:
    """Read trials saved as JSON files (``soibag bench table2 --out DIR`` writes them).

    Parameters
    ----------
    paths : iterable of path
        Files of one :meth:`TrialResult.to_dict` each.

    Returns
    -------
    list of TrialResult
    """
    return [TrialResult.from_dict(json.loads(Path(p).read_text())) for p in paths]
