"""soibag.benchmarks.population and ``soibag bench population``."""

from __future__ import annotations

import concurrent.futures
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

import soibag.benchmarks.closed_loop as closed_loop
from soibag.benchmarks.population import (
    Population,
    PopulationStart,
    PopulationTrial,
    population_starts,
    run_population,
    run_start,
)
from soibag.loop import BaggingReport, LoopConfig, Outcome, Phase
from soibag.scenarios import PAPER_OBJECTS


def _wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson's score interval written out (Wilson 1927), the reference of the table."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def _trial(obj: str, k: int, success: bool, verdict: bool) -> PopulationTrial:
    start = PopulationStart(obj, 1000 + k, k)
    outcome = Outcome.BAGGED if verdict else Outcome.OUT_OF_STEPS
    return PopulationTrial(start, "mpc", success, verdict, 50 + k, 1.0, "why", outcome.value)


def test_starts_cycle_over_the_paper_objects_as_the_closed_loop_kernel() -> None:
    starts = population_starts(10)
    assert [s.obj for s in starts[:4]] == list(PAPER_OBJECTS)
    # bag k of each object: start 1000 + k, seed k (closed_loop's _one)
    assert starts[5] == PopulationStart(PAPER_OBJECTS[1], 1001, 1)
    assert population_starts(4, first=40)[0] == PopulationStart(PAPER_OBJECTS[0], 1040, 40)
    assert len(set(population_starts(160))) == 160


@pytest.mark.parametrize("kwargs", [{"n": 0}, {"n": 4, "first": -1}, {"n": 2.5}])
def test_starts_bad_input(kwargs: dict[str, float]) -> None:
    with pytest.raises((ValueError, TypeError)):
        population_starts(**kwargs)  # type: ignore[arg-type]


def test_counts_false_successes_and_wilson_interval() -> None:
    trials = (
        _trial("coffee_box", 0, True, True),
        _trial("coffee_box", 1, False, True),  # the loop claimed a bag it did not make
        _trial("grapefruit", 0, False, False),
        _trial("grapefruit", 1, True, True),
    )
    pop = Population(trials, "mpc", {"horizon": 5}, 12.0, {"gate.enabled": False})
    assert (pop.successes, pop.false_successes) == (2, 1)
    data = json.loads(pop.to_json())
    assert (data["successes"], data["trials"], data["false_successes"]) == (2, 4, 1)
    assert data["wilson_95"] == pytest.approx(_wilson(2, 4), abs=1e-12)
    assert data["runs"][1]["start"] == {"obj": "coffee_box", "start_seed": 1001, "seed": 1}
    assert [r["outcome"] for r in data["runs"]] == ["bagged", "bagged", "out_of_steps", "bagged"]
    assert data["loop_options"] == {"gate.enabled": False}
    md = pop.to_markdown()
    lo, hi = _wilson(1, 2)
    row = next(line for line in md.splitlines() if line.startswith("| coffee_box"))
    assert [c.strip() for c in row.strip("|").split("|")] == [
        "coffee_box",
        "1/2",
        f"[{lo:.2f}, {hi:.2f}]",
        "1",
        "50.5",
    ]
    assert "controller mpc (horizon=5), loop options (gate.enabled=False)" in md
    # every failure with its outcome and reason; a false success says so
    failures = [line for line in md.splitlines() if line.startswith("- ")]
    assert failures == [
        "- coffee_box, start 1001, seed 1: bagged — why (the ground truth: not bagged)",
        "- grapefruit, start 1000, seed 0: out_of_steps — why",
    ]
    assert "loop options (defaults)" in Population(trials, "mpc").to_markdown()


def test_a_straight_raise_fails_by_the_ground_truth_serial_and_pooled() -> None:
    # the naive baseline never bags from a hard start: a cheap run whose answer is known
    serial = run_population(2, controller="raise", options={"speed": 0.01})
    assert serial.successes == 0 and serial.false_successes == 0
    assert [t.start for t in serial.trials] == list(population_starts(2))
    seen: list[PopulationTrial] = []
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        pooled = run_population(
            2, controller="raise", options={"speed": 0.01}, executor=pool, on_result=seen.append
        )
    assert len(seen) == 2
    assert [t.steps for t in pooled.trials] == [t.steps for t in serial.trials]


def test_run_population_bad_controller() -> None:
    with pytest.raises(TypeError, match="controller must be a name"):
        run_population(1, controller=object())  # type: ignore[arg-type]


class _NoRuns(concurrent.futures.Executor):
    """An executor that fails the test if anything is submitted."""

    def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def, override]
        raise AssertionError("a bag was started")


@pytest.mark.parametrize(
    ("loop", "error", "message"),
    [
        ({"gate.nope": 1}, ValueError, "unknown field 'gate.nope'; gate has: enabled"),
        ({"gait.enabled": False}, ValueError, "unknown section 'gait'"),
        ({"bogus": 1}, ValueError, "unknown loop option 'bogus'"),
        ({"supervisor": "fancy"}, ValueError, "supervisor must be one of"),
        ({"goal.tol": -1.0}, ValueError, "goal.tol"),
    ],
)
def test_run_population_refuses_bad_loop_options_before_any_run(
    loop: dict[str, object], error: type[Exception], message: str
) -> None:
    with pytest.raises(error, match=re.escape(message)):
        run_population(4, controller="raise", loop_options=loop, executor=_NoRuns())
    with pytest.raises(error, match=re.escape(message)):  # the library's own message
        LoopConfig().with_options(loop)


def test_loop_options_reach_the_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """``loop_options`` go down to ``run_bagging``'s config, over the grippers' geometry."""
    seen: list[tuple[LoopConfig, BaggingReport]] = []
    real = closed_loop.run_bagging

    def short_run(*args: object, **kwargs: object) -> BaggingReport:
        rep = real(*args, **{**kwargs, "max_steps": 3})  # type: ignore[arg-type]
        config = kwargs["config"]
        assert isinstance(config, LoopConfig)
        seen.append((config, rep))
        return rep

    monkeypatch.setattr(closed_loop, "run_bagging", short_run)
    # our supervisor with the IBVS control law (the ablation): path phases, not servo ones
    pop = run_population(1, controller="ibvs", loop_options={"supervisor": "path"})
    ((config, rep),) = seen
    assert config.supervisor == "path"
    assert config.guards.held_points is not None  # the sim's grippers, still told
    path_phases = {Phase.FOLLOW_PATH, Phase.HOLD_GATE, Phase.PLACE, Phase.AT_GOAL}
    assert rep.phases and set(rep.phases) <= path_phases
    assert pop.loop_options == {"supervisor": "path"}
    (trial,) = pop.trials
    assert trial.outcome == rep.outcome.value == Outcome.OUT_OF_STEPS.value
    # run_start passes them on as they are (the run's own config refuses a bad one)
    with pytest.raises(ValueError, match=r"unknown field 'gate\.nope'"):
        run_start(population_starts(1)[0], "raise", {}, {"gate.nope": 1})
    assert len(seen) == 1


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "soibag.cli", "bench", "population", *args],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def test_cli_population_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "pop.json"
    res = _cli(
        "--starts",
        "1",
        "--controller",
        "raise",
        "--option",
        "speed=0.01",
        "--loop",
        "gate.enabled=false",
        "--loop",
        'supervisor="path"',
        "--out",
        str(out),
    )
    assert res.returncode == 0, res.stderr
    assert "| all" in res.stdout and "0/1" in res.stdout
    assert "loop options (gate.enabled=False, supervisor='path')" in res.stdout
    data = json.loads(out.read_text())
    assert data["options"] == {"speed": 0.01} and data["trials"] == 1
    assert data["loop_options"] == {"gate.enabled": False, "supervisor": "path"}
    (run,) = data["runs"]
    assert run["outcome"] in {o.value for o in Outcome} and run["outcome"] != "bagged"
    assert f"[1/1] coffee_box start 1000: FAILED ({run['outcome']}, " in res.stderr
    assert f"- coffee_box, start 1000, seed 0: {run['outcome']} — {run['reason']}" in res.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--starts", "0"), "--starts must be >= 1"),
        (("--workers", "0"), "--workers must be >= 1"),
        (("--first", "-2"), "--first must be >= 0"),
        (("--option", "nokey"), "expected KEY=VALUE"),
        (("--out", "/no/such/dir/p.json"), "no such directory"),
        (("--loop", "gate.enabled"), "expected KEY=VALUE"),
        (("--loop", "gate..enabled=1"), "expected KEY=VALUE"),
        (("--loop", "gate.nope=1"), "--loop: unknown field 'gate.nope'; gate has: enabled"),
        (("--loop", "gait.enabled=false"), "--loop: unknown section 'gait'; known: path"),
        (("--loop", "bogus=1"), "--loop: unknown loop option 'bogus'"),
        (("--loop", "supervisor=fancy"), "supervisor must be one of auto, path, servo"),
    ],
)
def test_cli_population_bad_input(args: tuple[str, ...], message: str) -> None:
    res = _cli(*args)  # 160 starts by default: a refused one runs none
    assert res.returncode == 2
    assert message in res.stderr
    assert "[1/160]" not in res.stderr and res.stdout == ""
