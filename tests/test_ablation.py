"""The ablation benchmark (``soibag bench ablation``)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from soibag.benchmarks.ablation import VARIANTS, run_ablation
from soibag.benchmarks.obstacles import run_obstacles
from soibag.benchmarks.population import run_population


def test_variants_change_one_part_at_a_time() -> None:
    by = {v.name: v for v in VARIANTS}
    assert (by["ours"].controller, by["ours"].supervisor) == ("mpc", "path")
    assert (by["mpc_static"].controller, by["mpc_static"].supervisor) == ("mpc", "servo")
    for law in ("ibvs", "ssvs"):
        assert (by[law].controller, by[law].supervisor) == (law, "servo")
        assert (by[f"{law}_path"].controller, by[f"{law}_path"].supervisor) == (law, "path")


def test_bad_requests() -> None:
    with pytest.raises(ValueError, match=r"unknown variant.*astar.*known: ours"):
        run_ablation(1, 0, variants=["astar"])
    with pytest.raises(ValueError, match="at least one variant"):
        run_ablation(1, 0, variants=[])
    with pytest.raises(ValueError, match="nothing to run"):
        run_ablation(0, 0)
    with pytest.raises(ValueError, match="starts"):
        run_ablation(-1, 0)
    with pytest.raises(ValueError, match="supervisor"):
        run_obstacles(["narrow_passage"], 1, loop_options={"supervisor": "nobody"})
    with pytest.raises(TypeError, match="controller must be a name"):
        run_obstacles(["narrow_passage"], 1, controller=3)  # type: ignore[arg-type]


def test_one_start_matches_the_population_run() -> None:
    """The ablation's rows are the population's runs under each variant, start for start."""
    seen: list[str] = []
    ab = run_ablation(1, 0, variants=["ours", "ibvs"], on_result=lambda n, t: seen.append(n))
    assert seen == ["ours", "ibvs"]
    ref = run_population(1, controller="ibvs", loop_options={"supervisor": "servo"})
    got = ab.populations[1].trials[0]
    assert (got.success, got.steps, got.outcome) == (
        ref.trials[0].success, ref.trials[0].steps, ref.trials[0].outcome)  # fmt: skip
    text = ab.to_markdown()
    assert re.search(r"\| MPC following the plan \(ours\) +\| mpc +\| path +\| \d/1", text)
    assert re.search(r"\| IBVS as described \(static x†, then x\*\) +\| ibvs +\| servo", text)
    data = json.loads(ab.to_json())
    assert [d["variant"]["name"] for d in data] == ["ours", "ibvs"]
    assert all(len(d["population"]) == 1 and d["scenes"] == [] for d in data)


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "soibag", "bench", "ablation", *args],
                          capture_output=True, text=True, timeout=300, check=False)  # fmt: skip


def test_cli_bad_input(tmp_path: Path) -> None:
    out = _cli("--variants", "ours,astar")
    assert out.returncode == 2 and "unknown variant(s) astar" in out.stderr
    out = _cli("--starts", "0", "--scene-starts", "0")
    assert out.returncode == 2 and "nothing to run" in out.stderr
    out = _cli("--scenes", "moon")
    assert out.returncode == 2 and "unknown scene(s) moon" in out.stderr
    out = _cli("--out", str(tmp_path / "no" / "x.json"))
    assert out.returncode == 2 and "no such directory" in out.stderr
