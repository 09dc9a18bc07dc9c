"""run_jobs: a trial that raises, here or in a worker, is a failed trial; the others run."""

from __future__ import annotations

import concurrent.futures
import concurrent.futures.process
import dataclasses
import math
from typing import Any

import pytest
from helpers import Corrupting

from soibag.benchmarks.executors import RAISED, error_text, run_jobs
from soibag.benchmarks.population import run_population
from soibag.benchmarks.robustness import run_robustness


def _square(x: int) -> int:
    if x < 0:
        raise ValueError(f"negative {x}")
    return x * x


def _failed(i: int, exc: BaseException, tb: str) -> str:
    return f"failed {i}: {error_text(exc)}"


@pytest.mark.parametrize("pooled", [False, True])
def test_a_job_that_raises_is_reported_and_the_others_run(pooled: bool) -> None:
    jobs = [(2,), (-1,), (3,)]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        out = dict(run_jobs(_square, jobs, pool if pooled else None, _failed))
    assert out == {0: 4, 1: "failed 1: ValueError: negative -1", 2: 9}
    seen: list[str] = []
    run_jobs_tb = run_jobs(_square, [(-5,)], None, lambda i, e, tb: seen.append(tb) or "x")
    assert dict(run_jobs_tb) == {0: "x"}
    assert "ValueError: negative -5" in seen[0] and "_square" in seen[0]  # the traceback


class _Scripted(concurrent.futures.Executor):
    """Futures made by hand: a result, a broken pool, a cancellation or an interrupt."""

    def __init__(self, script: list[str]) -> None:
        self.script = script

    def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def, override]
        fut: concurrent.futures.Future[object] = concurrent.futures.Future()
        what = self.script.pop(0)
        if what == "ok":
            fut.set_result(fn(*args, **kwargs))
        elif what == "broken":
            fut.set_exception(concurrent.futures.process.BrokenProcessPool("worker died"))
        elif what == "cancel":  # as a pool cancels a pending future at shutdown
            fut.cancel()
            fut.set_running_or_notify_cancel()
        else:
            fut.set_exception(KeyboardInterrupt())
        return fut


def test_a_broken_pool_raises_after_the_finished_jobs_and_a_cancellation_is_a_failure() -> None:
    seen: list[tuple[int, object]] = []
    with pytest.raises(concurrent.futures.BrokenExecutor, match="worker died"):
        for item in run_jobs(_square, [(1,), (2,), (3,)], _Scripted(["ok", "broken", "ok"]),
                             _failed):  # fmt: skip
            seen.append(item)
    assert sorted(seen) == [(0, 1), (2, 9)]
    out = dict(run_jobs(_square, [(1,), (2,)], _Scripted(["cancel", "ok"]), _failed))
    assert out == {0: "failed 0: CancelledError: job 0 was cancelled by the executor", 1: 4}
    with pytest.raises(KeyboardInterrupt):  # not a trial's failure: it ends the run
        dict(run_jobs(_square, [(1,)], _Scripted(["interrupt"]), _failed))


def test_population_and_robustness_report_a_trial_that_raised() -> None:
    def bad_start(start: Any) -> Any:
        return dataclasses.replace(start, obj="no_such_object")

    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        pop = run_population(1, controller="raise", executor=Corrupting(pool, bad_start))
    (trial,) = pop.trials
    assert trial.outcome == RAISED and not trial.success and not trial.verdict
    assert trial.reason.startswith("KeyError: \"no object 'no_such_object' in the catalogue")
    assert math.isnan(trial.time_s)
    assert f"{RAISED} — {trial.reason}" in pop.to_markdown()

    def bad_fault(start: Any) -> Any:
        return dataclasses.replace(start, start_seed=-1)  # the worker's rng refuses it

    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        rob = run_robustness(1, faults=("none",), starts_per_object=1,
                             executor=Corrupting(pool, bad_fault))  # fmt: skip
    (trial,) = rob.trials
    assert trial.outcome == RAISED and trial.reason.startswith("ValueError: ")
    assert "other failures: 1" in rob.to_markdown()
