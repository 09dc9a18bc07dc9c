"""A real Dask cluster (two worker processes on 127.0.0.1) gives the same Table 2 as a
serial run, from Python and from ``soibag bench table2``; a trial that raises in a worker
fails alone."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import socket
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest
from helpers import Corrupting

from soibag.benchmarks.executors import dask_executor
from soibag.benchmarks.table2 import Table2, TrialSpec, run_table2
from soibag.cli import main

distributed = pytest.importorskip("distributed")

T = TypeVar("T")


def _bad_planner(spec: TrialSpec) -> TrialSpec | None:
    if spec.kind == "planning" and spec.method == "cbirrt" and spec.index == 1:
        return dataclasses.replace(spec, method="no_such_planner")
    return None

# -- a real Dask cluster: two worker processes on 127.0.0.1 -------------------------------

#: one object, a planner pair and the MPC, two trials per cell: 8 trials, ~10 s serial
SMALL: dict[str, Any] = {
    "objects": ["grapefruit"],
    "planning_trials": 2,
    "manipulation_trials": 2,
    "planners": ("cbirrt", "ffg_rrt"),
    "controllers": ("mpc",),
    "seed": 3,
    "progress": False,
}
TIMEOUT = 180.0  # s, for anything that waits on the cluster


def _within(seconds: float, fn: Callable[[], T]) -> T:
    """``fn()``, or a failed test if it takes longer (a hung cluster does not hang CI)."""
    with concurrent.futures.ThreadPoolExecutor(1) as guard:
        return guard.submit(fn).result(timeout=seconds)


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    """The address of a two-process LocalCluster listening on 127.0.0.1 only."""
    cluster = _within(TIMEOUT, lambda: distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
        dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}))  # fmt: skip
    try:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        yield cluster.scheduler_address
    finally:
        cluster.close(timeout=30)


@pytest.fixture(scope="module")
def serial() -> Table2:
    return run_table2(**SMALL)


def test_a_dask_cluster_gives_the_serial_table(scheduler: str, serial: Table2) -> None:
    with dask_executor(scheduler, timeout=30) as executor:
        assert isinstance(executor, concurrent.futures.Executor)
        on_dask = _within(TIMEOUT, lambda: run_table2(**SMALL, executor=executor, workers=2))
    # identical outcomes, trial by trial (each trial's seed comes from its identity)
    assert on_dask.outcomes() == serial.outcomes()
    assert [t.details for t in on_dask.trials if t.spec.kind == "planning"] == [
        t.details for t in serial.trials if t.spec.kind == "planning"
    ]
    for kind, method in (("planning", "cbirrt"), ("planning", "ffg_rrt"), ("manipulation", "mpc")):
        assert on_dask.successes(kind, "grapefruit", method) == serial.successes(
            kind, "grapefruit", method
        )
    assert serial.successes("manipulation", "grapefruit", "mpc") == (2, 2)  # not all failing
    assert not on_dask.raised and "wall time" in on_dask.to_markdown()


def test_a_trial_that_raises_in_a_worker_fails_alone(scheduler: str, serial: Table2) -> None:
    small = {**SMALL, "manipulation_trials": 0}
    with dask_executor(scheduler, timeout=30) as executor:
        table = _within(TIMEOUT, lambda: run_table2(
            **small, executor=Corrupting(executor, _bad_planner)))  # fmt: skip
    (bad,) = table.raised
    assert (bad.spec.method, bad.spec.index) == ("cbirrt", 1)  # reported as the trial it was
    assert not bad.success and "no_such_planner" in bad.reason and bad.reason.startswith("Value")
    assert "Traceback" in bad.details["traceback"] and math.isnan(bad.time_s)
    # the others completed, as they do serially
    good = [t.spec for t in table.trials if not t.raised]
    assert len(good) == 3
    expected = {t.spec: t.success for t in serial.trials if t.spec.kind == "planning"}
    assert all(t.success == expected[t.spec] for t in table.trials if not t.raised)
    md = table.to_markdown()
    assert "1 trial(s) raised" in md and f"- planning grapefruit cbirrt #1: {bad.reason}" in md
    assert "| Ours (CBiRRT + MPC) | 1/2" in md  # counted as a failure


def test_cli_bench_table2_on_the_cluster(
    scheduler: str, serial: Table2, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["bench", "table2", "--trials", "2", "--objects", "grapefruit", "--planners",
            "cbirrt", "ffg_rrt", "--controllers", "mpc", "--seed", "3",
            "--scheduler", scheduler, "--out", str(tmp_path)]  # fmt: skip
    assert _within(TIMEOUT, lambda: main(argv)) == 0
    out = capsys.readouterr().out
    assert "| Ours (CBiRRT + MPC) | 2/2 [0.34, 1.00]" in out
    data = json.loads((tmp_path / "table2.json").read_text())
    outcomes = [(t["spec"]["kind"], t["spec"]["obj"], t["spec"]["method"], t["spec"]["index"],
                 t["success"]) for t in data["trials"]]  # fmt: skip
    assert outcomes == serial.outcomes()
    assert data["workers"] == 0  # a running cluster's size is its own


def test_cli_executor_flags(monkeypatch: pytest.MonkeyPatch,
                            capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    base = ["bench", "table2", "--trials", "1", "0", "--objects", "grapefruit", "--planners",
            "cbirrt"]  # fmt: skip
    assert main([*base, "--dask", "--scheduler", "tcp://127.0.0.1:8786"]) == 2
    assert "give one" in capsys.readouterr().err
    assert main([*base, "--scheduler", "tcp://127.0.0.1:8786", "--workers", "3"]) == 2
    assert "has its own" in capsys.readouterr().err
    for command in (["population"], ["robustness"], ["obstacles"]):
        assert main(["bench", *command, "--dask", "--scheduler", "tcp://x:1"]) == 2
        assert "give one" in capsys.readouterr().err
    # --dask starts a local cluster of --workers (threads here, to keep the test short)
    import soibag.benchmarks.executors as executors

    calls: list[tuple[object, object]] = []
    real = executors.dask_executor

    def threads(scheduler: str | None = None, *, workers: int | None = None) -> Any:
        calls.append((scheduler, workers))
        return real(scheduler, workers=workers, processes=False)

    monkeypatch.setattr(executors, "dask_executor", threads)
    assert _within(TIMEOUT, lambda: main([*base, "--dask", "--workers", "2"])) == 0
    assert calls == [(None, 2)]
    assert "| Ours (CBiRRT + MPC) | 1/1" in capsys.readouterr().out


def test_dask_executor_bad_input() -> None:
    with pytest.raises(ValueError, match="workers cannot be given with scheduler"), \
            dask_executor("tcp://127.0.0.1:8786", workers=2):  # fmt: skip
        pass
    with pytest.raises(ValueError, match="workers"), dask_executor(workers=0):
        pass
    with pytest.raises(ValueError, match="timeout"), dask_executor(timeout=-1.0):
        pass
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(OSError, match="Timed out"), \
            dask_executor(f"tcp://127.0.0.1:{port}", timeout=1.0):  # fmt: skip
        pass


def test_the_docs_dask_block_runs_and_prints_what_it_says(
    scheduler: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """docs/api/benchmarks.md's Python block, on the test's cluster (not a second one)."""
    import re

    import soibag.benchmarks.executors as executors

    page = Path(__file__).resolve().parents[1] / "docs" / "api" / "benchmarks.md"
    text = page.read_text(encoding="utf-8")
    section = text[text.index("### On a Dask cluster"):]
    (block,) = re.findall(r"```python\n(.*?)```", section[: section.index("\n## ")], re.S)
    real = executors.dask_executor
    asked: list[object] = []

    def on_the_fixture(*args: Any, **kwargs: Any) -> Any:
        asked.append((args, kwargs))
        return real(scheduler, timeout=30)

    monkeypatch.setattr(executors, "dask_executor", on_the_fixture)
    _within(TIMEOUT, lambda: exec(compile(block, "benchmarks.md", "exec"), {}))
    assert asked == [((), {"workers": 2})]
    printed = capsys.readouterr().out.strip()
    stated = re.search(r"print\(.*\)\s+# (.*)", block).group(1)  # type: ignore[union-attr]
    assert printed == stated == "(2, 2)"
