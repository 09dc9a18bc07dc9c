"""The Table 2 reproduction: seeds, executors, the Wilson interval, the paper's layout."""

from __future__ import annotations

import concurrent.futures
import json
import math

import pytest

from soibag.benchmarks.table2 import (
    PAPER_OBJECTS,
    PAPER_TABLE2,
    Table2,
    TrialResult,
    TrialSpec,
    run_table2,
    table2_specs,
    wilson_interval,
)

Z95 = 1.959963984540054  # the normal 97.5 % quantile


def _wilson_by_hand(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    # Wilson (1927), the score interval written out
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize(("k", "n"), [(0, 8), (8, 8), (5, 8), (9, 10), (1, 1), (37, 100)])
def test_wilson_interval_matches_the_closed_form(k: int, n: int) -> None:
    lo, hi = wilson_interval(k, n)
    ref_lo, ref_hi = _wilson_by_hand(k, n)
    assert lo == pytest.approx(max(ref_lo, 0.0), abs=1e-12)
    assert hi == pytest.approx(min(ref_hi, 1.0), abs=1e-12)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_interval_known_value() -> None:
    # 8/8: the lower bound is n / (n + z^2) = 0.6756 (e.g. Brown, Cai & DasGupta 2001)
    assert wilson_interval(8, 8)[0] == pytest.approx(8 / (8 + Z95**2), abs=1e-12)


@pytest.mark.parametrize(
    ("k", "n", "err"),
    [(1, 0, ValueError), (-1, 8, ValueError), (9, 8, ValueError), (1.0, 8, TypeError),
     (True, 8, TypeError)],
)
def test_wilson_interval_bad_input(k: object, n: object, err: type[Exception]) -> None:
    with pytest.raises(err):
        wilson_interval(k, n)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="confidence"):
        wilson_interval(1, 2, confidence=1.0)


def test_trial_seeds_do_not_depend_on_order() -> None:
    a = TrialSpec("planning", "coffee_box", "cbirrt", 3, 0)
    b = TrialSpec("planning", "coffee_box", "ts_rrt", 3, 0)
    assert a.rng().random() == TrialSpec("planning", "coffee_box", "cbirrt", 3, 0).rng().random()
    assert a.rng().random() != b.rng().random()
    assert a.scene_seed == b.scene_seed  # paired: every method sees the same start
    assert a.scene_seed != TrialSpec("planning", "coffee_box", "cbirrt", 4, 0).scene_seed
    assert a.scene_seed != TrialSpec("planning", "coffee_box", "cbirrt", 3, 1).scene_seed


def test_specs_and_bad_counts() -> None:
    specs = table2_specs(planning_trials=2, manipulation_trials=1)
    assert len(specs) == 4 * (3 * 2 + 3 * 1)
    assert len(set(specs)) == len(specs)
    with pytest.raises(ValueError, match="both 0"):
        table2_specs(planning_trials=0, manipulation_trials=0)
    with pytest.raises(ValueError, match="planning_trials"):
        table2_specs(planning_trials=-1)
    with pytest.raises(ValueError, match="objects"):
        table2_specs(objects=())


def test_unknown_names_are_refused_before_running() -> None:
    with pytest.raises(ValueError, match=r"banana.*known"):
        run_table2(["banana"], planning_trials=1, manipulation_trials=0)
    with pytest.raises(ValueError, match=r"planner.*rrt_star"):
        run_table2(planners=["rrt_star"], planning_trials=1, manipulation_trials=0)
    with pytest.raises(ValueError, match=r"controller.*pid"):
        run_table2(controllers=["pid"], planning_trials=0, manipulation_trials=1)


def _small(executor: concurrent.futures.Executor | None) -> Table2:
    return run_table2(["coffee_box", "grapefruit"], scenes=["coffee_box+obstacle"],
                      planning_trials=2, manipulation_trials=0,
                      planners=("cbirrt", "ffg_rrt"), seed=7, executor=executor,
                      progress=False)


def test_process_pool_equals_serial_and_layout() -> None:
    serial = _small(None)
    with concurrent.futures.ProcessPoolExecutor(max_workers=2) as pool:
        pooled = _small(pool)
    assert serial.outcomes() == pooled.outcomes()
    assert [t.details for t in serial.trials] == [t.details for t in pooled.trials]
    assert [t.spec for t in serial.trials] == table2_specs(
        ["coffee_box", "grapefruit"], scenes=["coffee_box+obstacle"], planning_trials=2,
        manipulation_trials=0,
        planners=("cbirrt", "ffg_rrt"), seed=7)
    k, n = serial.successes("planning", "coffee_box", "cbirrt")
    assert n == 2 and k == 2
    md = serial.to_markdown()
    for label in ("FFG-RRT", "TS-RRT", "IBVS", "SSVS", "Ours (CBiRRT + MPC)"):
        assert label in md
    # the paper's own figures stand beside ours, and a Wilson interval beside each count
    assert PAPER_TABLE2["coffee_box"]["ours"][1] in md
    assert "2/2 [0.34, 1.00]" in md
    assert "### grapefruit" in md and "### coffee_box" in md
    assert "beyond the paper" in md and "| coffee_box+obstacle | FFG-RRT" in md
    data = json.loads(serial.to_json())
    assert len(data["trials"]) == len(serial.trials)
    back = [TrialResult.from_dict(t) for t in data["trials"]]
    assert [b.spec for b in back] == [t.spec for t in serial.trials]
    assert "\n" not in repr(serial)


def test_paper_table_has_every_object_and_method() -> None:
    for obj in PAPER_OBJECTS:
        assert set(PAPER_TABLE2[obj]) == {"ffg_rrt", "ts_rrt", "ibvs", "ssvs", "ours"}


def _by_hand(objects: tuple[str, ...], scenes: tuple[str, ...]) -> Table2:
    """A table of one successful trial per planning cell and one MPC run per object."""
    trials = [TrialResult(TrialSpec("planning", name, planner, 0, 0), True, 0.5)
              for name in (*objects, *scenes) for planner in ("ffg_rrt", "ts_rrt", "cbirrt")]
    trials += [TrialResult(TrialSpec("manipulation", name, "mpc", 0, 0), True, 9.0)
               for name in objects]  # fmt: skip
    return Table2(tuple(trials), objects, scenes, 1, 1, 0)


def test_the_planner_rows_say_why_they_have_no_manipulation_trial() -> None:
    md = _by_hand(("coffee_box",), ("narrow_passage",)).to_markdown()
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in md.splitlines() if line.startswith("| ")}  # fmt: skip
    # our manipulation cell of FFG-RRT and TS-RRT carries a mark, beside the paper's 8/8
    for label in ("FFG-RRT", "TS-RRT"):
        assert rows[label][4:] == ["- (a)", "8/8"], rows[label]
    assert rows["IBVS"][4] == "-" and rows["Ours (CBiRRT + MPC)"][4].startswith("1/1")
    # ... and the mark's footnote says why, and what the paper reports
    (note,) = [line for line in md.splitlines() if line.startswith("(a) ")]
    assert "no manipulation trial" in note and "8/8" in note
    assert md.index(note) < md.index("beyond the paper")
    # the planning-only table names our row by its planner: no controller ran there
    beyond = md[md.index("beyond the paper"):]
    assert "| narrow_passage | CBiRRT (ours)" in beyond
    assert "MPC" not in beyond.split("wall time")[0]
    # without the paper's objects, no footnote
    assert "(a)" not in _by_hand((), ("narrow_passage",)).to_markdown()


def _tiny() -> Table2:
    return run_table2(["grapefruit"], scenes=["coffee_box+obstacle"], planning_trials=1,
                      manipulation_trials=1, planners=("cbirrt",), controllers=("mpc",),
                      progress=False)


def test_a_manipulation_trial_runs_the_closed_loop() -> None:
    table = _tiny()
    (trial,) = table.cell("manipulation", "grapefruit", "mpc")
    assert trial.success, trial.reason
    assert trial.details["truth"] is True  # the simulator's ground truth agrees
    assert trial.details["steps"] > 0
    md = table.to_markdown()
    assert "| Ours (CBiRRT + MPC) | 1/1 [0.21, 1.00]" in md


def test_plot_table2_draws_one_bar_per_cell() -> None:
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    from soibag.plot import plot_table2

    table = _small(None)
    fig = plot_table2(table)
    assert isinstance(fig, Figure)
    left, right = fig.axes
    # 2 planners x 3 scenes: a bar per cell, heights the success rates
    heights = sorted(p.get_height() for p in left.patches)
    assert len(heights) == 6 and all(h == pytest.approx(1.0) for h in heights)
    assert right.patches == [] or len(right.patches) == 0  # no manipulation trials run
    assert "success rate" in left.get_ylabel()
    with pytest.raises(TypeError, match="Table2"):
        plot_table2("table")  # type: ignore[arg-type]


class _DyingPool(concurrent.futures.Executor):
    """Runs the first trials, then fails as a process pool whose worker died."""

    def __init__(self, alive: int) -> None:
        self.alive = alive

    def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def, override]
        fut: concurrent.futures.Future[object] = concurrent.futures.Future()
        if self.alive > 0:
            self.alive -= 1
            fut.set_result(fn(*args, **kwargs))
        else:
            fut.set_exception(concurrent.futures.process.BrokenProcessPool("worker died"))
        return fut


def test_a_dead_worker_raises_and_finished_trials_were_handed_over() -> None:
    seen: list[TrialResult] = []
    with pytest.raises(concurrent.futures.process.BrokenProcessPool):
        run_table2(["grapefruit"], planning_trials=3, manipulation_trials=0,
                   planners=("cbirrt",), executor=_DyingPool(2), on_result=seen.append,
                   progress=False)
    assert len(seen) == 2 and all(t.success for t in seen)


def test_progress_bar_only_when_asked_and_tqdm_is_there() -> None:
    from soibag.benchmarks.report import progress_bar

    assert progress_bar(3, "trial", enabled=False) is None
    tqdm = pytest.importorskip("tqdm")
    bar = progress_bar(3, "trial", enabled=True)
    assert isinstance(bar, tqdm.tqdm) and bar.total == 3
    bar.close()
