"""soibag.benchmarks.population and ``soibag bench population``."""

from __future__ import annotations

import concurrent.futures
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from soibag.benchmarks.population import (
    Population,
    PopulationStart,
    PopulationTrial,
    population_starts,
    run_population,
)
from soibag.scenarios import PAPER_OBJECTS


def _wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson's score interval written out (Wilson 1927), the reference of the table."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def _trial(obj: str, k: int, success: bool, verdict: bool) -> PopulationTrial:
    start = PopulationStart(obj, 1000 + k, k)
    return PopulationTrial(start, "mpc", success, verdict, 50 + k, 1.0, "why")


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
    pop = Population(trials, "mpc", {"horizon": 5}, 12.0)
    assert (pop.successes, pop.false_successes) == (2, 1)
    data = json.loads(pop.to_json())
    assert (data["successes"], data["trials"], data["false_successes"]) == (2, 4, 1)
    assert data["wilson_95"] == pytest.approx(_wilson(2, 4), abs=1e-12)
    assert data["runs"][1]["start"] == {"obj": "coffee_box", "start_seed": 1001, "seed": 1}
    md = pop.to_markdown()
    lo, hi = _wilson(1, 2)
    row = next(line for line in md.splitlines() if line.startswith("| coffee_box"))
    assert [c.strip() for c in row.strip("|").split("|")] == [
        "coffee_box", "1/2", f"[{lo:.2f}, {hi:.2f}]", "1", "50.5"
    ]
    assert "horizon=5" in md
    assert "- coffee_box, start 1001, seed 1: why" in md
    assert "- grapefruit, start 1000, seed 0: why" in md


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
    res = _cli("--starts", "1", "--controller", "raise", "--option", "speed=0.01",
               "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "| all" in res.stdout and "0/1" in res.stdout
    assert "[1/1] coffee_box start 1000: FAILED" in res.stderr
    data = json.loads(out.read_text())
    assert data["options"] == {"speed": 0.01} and data["trials"] == 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--starts", "0"), "--starts must be >= 1"),
        (("--workers", "0"), "--workers must be >= 1"),
        (("--first", "-2"), "--first must be >= 0"),
        (("--option", "nokey"), "expected KEY=VALUE"),
        (("--out", "/no/such/dir/p.json"), "no such directory"),
    ],
)
def test_cli_population_bad_input(args: tuple[str, ...], message: str) -> None:
    res = _cli(*args)
    assert res.returncode == 2
    assert message in res.stderr
