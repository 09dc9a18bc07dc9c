"""The closed loop over a population of hard starts: ``soibag bench population``.

The loop is chaotic — runs whose numbers differ by rounding part after a few frames — so a
change to it is judged by a count over many starts, never by whether one seed flips.  Bag
``k`` of a population is the paper's object ``PAPER_OBJECTS[k % 4]`` from the hard start
:func:`soibag.scenarios.bagging_start` ``(obj, 1000 + first + k // 4)`` (rim off-centre,
narrow and low, a randomised bag), with camera noise and planner seed ``first + k // 4``:
the first 32 bags are those of ``soibag bench kernels --only closed_loop``.  Success is the
simulator's ground truth (:func:`~soibag.benchmarks.closed_loop.ground_truth_verdict`);
the loop's own verdict from the camera stands beside it, and a run the loop called bagged
that the ground truth does not is counted as a false success.

The loop itself can be varied with loop options by dotted name
(:meth:`~soibag.loop.LoopConfig.with_options`, ``--loop`` on the command line):
``{"supervisor": "path"}`` with ``controller="ibvs"`` is the ablation "our supervisor, their
control law", ``{"gate.enabled": False}`` turns the encircle gate off.

Bags are independent and each is a pure function of its :class:`PopulationStart`, so a
process pool (``workers``) or any :class:`concurrent.futures.Executor` (a Dask cluster's:
:func:`~soibag.benchmarks.executors.dask_executor`) gives the same counts as a serial run.
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from soibag._format import summary_repr
from soibag._validate import check_int
from soibag.benchmarks.closed_loop import closed_loop_trial
from soibag.benchmarks.executors import RAISED, error_text, run_jobs
from soibag.benchmarks.report import format_table
from soibag.benchmarks.table2 import wilson_interval
from soibag.loop import LoopConfig
from soibag.objects import catalogue
from soibag.scenarios import PAPER_OBJECTS

__all__ = [
    "Population",
    "PopulationStart",
    "PopulationTrial",
    "check_loop_options",
    "population_starts",
    "run_population",
    "run_start",
]

#: Start seeds of bag ``k`` are ``START_BASE + first + k // 4`` (as the closed_loop kernel).
START_BASE = 1000


@dataclass(frozen=True)
class PopulationStart:
    """One bag of a population.

    Attributes
    ----------
    obj : str
        Catalogue name of the object.
    start_seed : int
        Seed of the start and the bag (:func:`soibag.scenarios.bagging_start`).
    seed : int
        Seed of the camera noise and the planner.
    """

    obj: str
    start_seed: int
    seed: int


@dataclass(frozen=True, repr=False)
class PopulationTrial:
    """The outcome of one bag.

    Attributes
    ----------
    start : PopulationStart
        Which bag.
    controller : str
        The controller's name.
    success : bool
        The simulator's ground truth: the true rim encloses the outline, high enough.
    verdict : bool
        The loop's own verdict, from the tracked rim.
    steps : int
        Control periods run.
    time_s : float
        Wall time of the run, s.
    reason : str
        The loop's reason.
    outcome : str
        What the run came to: the value of its :class:`~soibag.loop.Outcome`
        (``"bagged"``, ``"never_encircled"``, ``"out_of_steps"``, ...), or ``"raised"``:
        the run raised (``reason`` is the error, ``time_s`` NaN).
    """

    start: PopulationStart
    controller: str
    success: bool
    verdict: bool
    steps: int
    time_s: float
    reason: str
    outcome: str

    __repr__ = summary_repr


def population_starts(n: int, *, first: int = 0) -> tuple[PopulationStart, ...]:
    """The ``n`` bags of a population, in order.

    Parameters
    ----------
    n : int
        Number of bags, at least 1 (a multiple of 4 covers the four objects equally).
    first : int, optional
        Offset of the seeds, at least 0: ``first=40`` continues a 160-bag population.

    Returns
    -------
    tuple of PopulationStart
    """
    n = check_int(n, "n", minimum=1)
    first = check_int(first, "first", minimum=0)
    m = len(PAPER_OBJECTS)
    return tuple(
        PopulationStart(PAPER_OBJECTS[k % m], START_BASE + first + k // m, first + k // m)
        for k in range(n)
    )


def check_loop_options(loop_options: Mapping[str, Any] | None) -> dict[str, Any]:
    """The loop options as a dict, checked by building the :class:`~soibag.loop.LoopConfig`.

    Parameters
    ----------
    loop_options : mapping or None
        Loop settings by dotted name (:meth:`~soibag.loop.LoopConfig.with_options`).

    Returns
    -------
    dict

    Raises
    ------
    ValueError, TypeError
        An unknown section or field, or a bad value (:meth:`LoopConfig.with_options`'s
        message).
    """
    opts = dict(loop_options or {})
    LoopConfig().with_options(opts)
    return opts


def run_start(
    start: PopulationStart,
    controller: str,
    options: Mapping[str, Any],
    loop_options: Mapping[str, Any] | None = None,
) -> PopulationTrial:
    """Bag one start (a pure function of its arguments: safe in a worker process).

    Parameters
    ----------
    start : PopulationStart
        The bag.
    controller : str
        A registered controller name, or ``"raise"``.
    options : mapping
        The controller's keyword arguments (``run_bagging``'s ``controller_options``).
    loop_options : mapping, optional
        Loop settings by dotted name (:meth:`~soibag.loop.LoopConfig.with_options`).

    Returns
    -------
    PopulationTrial
    """
    out = closed_loop_trial(
        catalogue()[start.obj],
        start.seed,
        controller,
        start_seed=start.start_seed,
        controller_options=options,
        loop_options=loop_options,
    )
    return PopulationTrial(
        start,
        controller,
        out.truth,
        out.success,
        out.steps,
        out.time_s,
        out.reason,
        out.outcome.value,
    )


@dataclass(frozen=True, repr=False)
class Population:
    """A population's trials and their summary.

    Attributes
    ----------
    trials : tuple of PopulationTrial
        In the order of :func:`population_starts`.
    controller : str
        The controller's name.
    options : dict
        Its keyword arguments.
    wall_s : float
        Wall time of the whole population, s.
    loop_options : dict
        The loop settings by dotted name (empty: the defaults).
    """

    trials: tuple[PopulationTrial, ...]
    controller: str
    options: dict[str, Any] = field(default_factory=dict)
    wall_s: float = 0.0
    loop_options: dict[str, Any] = field(default_factory=dict)

    __repr__ = summary_repr

    @property
    def successes(self) -> int:
        """Bags the ground truth calls bagged."""
        return sum(t.success for t in self.trials)

    @property
    def false_successes(self) -> int:
        """Bags the loop called bagged that the ground truth does not."""
        return sum(t.verdict and not t.success for t in self.trials)

    def _row(self, name: str, trials: Sequence[PopulationTrial]) -> list[str]:
        k, n = sum(t.success for t in trials), len(trials)
        lo, hi = wilson_interval(k, n)
        false = sum(t.verdict and not t.success for t in trials)
        steps = statistics.median(t.steps for t in trials)
        return [name, f"{k}/{n}", f"[{lo:.2f}, {hi:.2f}]", str(false), f"{steps:g}"]

    def to_markdown(self) -> str:
        """The table per object and over all bags, then every failure, its outcome and reason.

        Returns
        -------
        str
        """
        by_obj = [
            self._row(o, [t for t in self.trials if t.start.obj == o])
            for o in dict.fromkeys(t.start.obj for t in self.trials)
        ]
        opts = ", ".join(f"{k}={v!r}" for k, v in self.options.items()) or "defaults"
        loop = ", ".join(f"{k}={v!r}" for k, v in self.loop_options.items()) or "defaults"
        head = (
            f"closed loop over {len(self.trials)} hard starts, controller {self.controller} "
            f"({opts}), loop options ({loop}); success by the simulator's ground truth, "
            f"Wilson 95 % interval; false: the loop said bagged, the ground truth not"
        )
        table = format_table(
            ["object", "bagged", "95 % interval", "false", "median steps"],
            [*by_obj, self._row("all", self.trials)],
        )
        lines = [head, table]
        failed = [t for t in self.trials if not t.success]
        lines += [
            f"- {t.start.obj}, start {t.start.start_seed}, seed {t.start.seed}: "
            f"{t.outcome} — {t.reason}" + (" (the ground truth: not bagged)" if t.verdict else "")
            for t in failed
        ]
        lines.append(f"wall time {self.wall_s:.0f} s")
        return "\n".join(lines) + "\n"

    def to_json(self) -> str:
        """Every trial and the summary as JSON.

        Returns
        -------
        str
        """
        k, n = self.successes, len(self.trials)
        lo, hi = wilson_interval(k, n)
        return json.dumps(
            {
                "controller": self.controller,
                "options": self.options,
                "loop_options": self.loop_options,
                "successes": k,
                "trials": n,
                "wilson_95": [lo, hi],
                "false_successes": self.false_successes,
                "wall_s": self.wall_s,
                "runs": [asdict(t) for t in self.trials],
            },
            indent=1,
        )


def run_population(
    n: int,
    *,
    controller: str = "mpc",
    options: Mapping[str, Any] | None = None,
    loop_options: Mapping[str, Any] | None = None,
    first: int = 0,
    executor: concurrent.futures.Executor | None = None,
    on_result: Callable[[PopulationTrial], None] | None = None,
) -> Population:
    """Bag the ``n`` starts of :func:`population_starts` with one controller.

    Parameters
    ----------
    n : int
        Number of bags.
    controller : str, optional
        A registered controller name (``"mpc"``, ``"ibvs"``, ``"ssvs"``) or ``"raise"``.
    options : mapping, optional
        The controller's keyword arguments (for ``"mpc"``: ``MPCConfig`` fields).
    loop_options : mapping, optional
        Loop settings by dotted name (:meth:`~soibag.loop.LoopConfig.with_options`):
        ``{"supervisor": "path"}``, ``{"gate.enabled": False}``.
    first : int, optional
        Offset of the seeds (see :func:`population_starts`).
    executor : concurrent.futures.Executor, optional
        Runs the bags (a process pool, a Dask cluster's
        :func:`~soibag.benchmarks.executors.dask_executor`); serial when None.
    on_result : callable, optional
        Called with each trial as it finishes (progress, incremental output).

    Returns
    -------
    Population
        A bag whose run raised (here or in a worker) is a failed bag with outcome
        ``"raised"`` and the error as its reason; the others run on.

    Raises
    ------
    ValueError, TypeError
        Bad ``n`` or ``first``, a controller that is not a name, or an unknown or bad loop
        option (all before any bag runs).
    concurrent.futures.BrokenExecutor
        The executor broke (a worker process died), after the finished bags were handed
        to ``on_result``.
    """
    starts = population_starts(n, first=first)
    if not isinstance(controller, str):
        raise TypeError(f"controller must be a name, got {type(controller).__name__}")
    opts = dict(options or {})
    loop = check_loop_options(loop_options)
    t0 = time.perf_counter()
    results: dict[PopulationStart, PopulationTrial] = {}

    def raised(i: int, exc: BaseException, tb: str) -> PopulationTrial:
        return PopulationTrial(
            starts[i], controller, False, False, 0, math.nan, error_text(exc), RAISED
        )

    jobs = [(s, controller, opts, loop) for s in starts]
    for _, trial in run_jobs(run_start, jobs, executor, raised):
        results[trial.start] = trial
        if on_result is not None:
            on_result(trial)
    return Population(
        tuple(results[s] for s in starts), controller, opts, time.perf_counter() - t0, loop
    )
