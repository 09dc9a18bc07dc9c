"""Where the method's advantage comes from: ``soibag bench ablation``.

Table 2 compares whole systems.  This benchmark takes them apart: the same hard starts
(the population's, :mod:`soibag.benchmarks.population`) and the two hard obstacle scenes
closed-loop (:mod:`soibag.benchmarks.obstacles`: ``narrow_passage``, ``cluttered_shelf``)
under six variants that change one part at a time:

=============  ==========  ==========  ================================================
variant        controller  supervisor  what it isolates
=============  ==========  ==========  ================================================
``ours``       MPC         path        the method: the MPC following the planned ``G``
``mpc_static`` MPC         servo       the plan: the MPC to static targets, ``x†`` then
                                       ``x*``
``ibvs``       IBVS        servo       the baseline as the paper describes it
``ssvs``       SSVS        servo       the baseline as the paper describes it
``ibvs_path``  IBVS        path        the control law: their law under our supervisor
``ssvs_path``  SSVS        path        the control law: their law under our supervisor
=============  ==========  ==========  ================================================

"path" is our supervisor (follow ``G``, the encircle gate, the goal's lift and
re-centring); "servo" is the baselines' two-phase supervisor (a static ``x†``, then a
static ``x*``) with the same guards, model check and success test.  Every run is judged by
the simulator's ground truth; a run the loop called bagged that the ground truth does not
is a false success.  The report is what comes out, good or bad for any variant.
"""

from __future__ import annotations

import concurrent.futures
import json
import statistics
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from soibag._format import summary_repr
from soibag._validate import check_int
from soibag.benchmarks.obstacles import ObstacleBenchmark, ObstacleTrial, run_obstacles
from soibag.benchmarks.population import Population, PopulationTrial, run_population
from soibag.benchmarks.report import format_table
from soibag.benchmarks.table2 import wilson_interval

__all__ = ["ABLATION_SCENES", "VARIANTS", "Ablation", "AblationVariant", "run_ablation"]


@dataclass(frozen=True)
class AblationVariant:
    """One variant of the loop.

    Attributes
    ----------
    name : str
        Its short name.
    controller : str
        The registered controller.
    supervisor : str
        ``"path"`` (ours) or ``"servo"`` (the baselines').
    label : str
        What it is, for the report.
    """

    name: str
    controller: str
    supervisor: str
    label: str


#: The variants, ours first.
VARIANTS: tuple[AblationVariant, ...] = (
    AblationVariant("ours", "mpc", "path", "MPC following the plan (ours)"),
    AblationVariant("mpc_static", "mpc", "servo", "MPC to static targets x†, then x*"),
    AblationVariant("ibvs", "ibvs", "servo", "IBVS as described (static x†, then x*)"),
    AblationVariant("ssvs", "ssvs", "servo", "SSVS as described (static x†, then x*)"),
    AblationVariant("ibvs_path", "ibvs", "path", "IBVS under our supervisor"),
    AblationVariant("ssvs_path", "ssvs", "path", "SSVS under our supervisor"),
)
#: The obstacle scenes of the ablation (the hard scenes of the planning benchmark).
ABLATION_SCENES: tuple[str, ...] = ("narrow_passage", "cluttered_shelf")


@dataclass(frozen=True, repr=False)
class Ablation:
    """The runs of every variant.

    Attributes
    ----------
    variants : tuple of AblationVariant
        In report order.
    populations : tuple of Population
        Per variant, its bags of the population's hard starts.
    scenes : tuple of ObstacleBenchmark
        Per variant, its runs in the obstacle scenes (empty benchmarks when none were run).
    """

    variants: tuple[AblationVariant, ...]
    populations: tuple[Population, ...]
    scenes: tuple[ObstacleBenchmark, ...]

    __repr__ = summary_repr

    def to_markdown(self) -> str:
        """One row per variant: bagged from the hard starts and in each scene, with Wilson
        95 % intervals, false successes and median steps."""
        scene_names = list(dict.fromkeys(t.scene for b in self.scenes for t in b.trials))
        head = ["variant", "controller", "supervisor", "hard starts", "95 % interval"]
        for name in scene_names:
            head += [name, "95 % interval"]
        head += ["false", "median steps"]
        rows: list[list[object]] = []
        for var, pop, obs in zip(self.variants, self.populations, self.scenes, strict=True):
            ok = pop.successes
            n = len(pop.trials)
            row: list[object] = [var.label, var.controller, var.supervisor]
            row += _rate(ok, n)
            for name in scene_names:
                ts = [t for t in obs.trials if t.scene == name]
                row += _rate(sum(t.success for t in ts), len(ts))
            false = pop.false_successes
            false += sum(t.false_success for t in obs.trials)
            steps = [t.steps for t in pop.trials] + [t.steps for t in obs.trials]
            row += [false, f"{statistics.median(steps):g}" if steps else "-"]
            rows.append(row)
        n_pop = len(self.populations[0].trials) if self.populations else 0
        n_scene = max((sum(t.scene == s for t in b.trials) for b in self.scenes
                       for s in scene_names), default=0)  # fmt: skip
        return (
            f"ablation: {n_pop} hard starts of the paper's four objects (the population's) and "
            f"{n_scene} starts per obstacle scene, closed loop on the simulator; success by "
            "its ground truth, Wilson 95 % interval; false: the loop said bagged, the ground "
            "truth not; supervisor path: ours (follow G, encircle gate, lift at the goal), "
            "servo: the baselines' (static x†, then x*)\n" + format_table(head, rows) + "\n"
        )

    def to_json(self) -> str:
        """Every run of every variant, as JSON."""
        out: list[dict[str, Any]] = []
        for var, pop, obs in zip(self.variants, self.populations, self.scenes, strict=True):
            out.append({"variant": asdict(var),
                        "population": [asdict(t) for t in pop.trials],
                        "scenes": [asdict(t) for t in obs.trials]})  # fmt: skip
        return json.dumps(out, indent=1, default=str)


def _rate(ok: int, n: int) -> list[object]:
    if n == 0:
        return ["-", "-"]
    lo, hi = wilson_interval(ok, n)
    return [f"{ok}/{n}", f"[{lo:.2f}, {hi:.2f}]"]


def run_ablation(
    starts: int = 16,
    scene_starts: int = 4,
    *,
    variants: Sequence[str] | None = None,
    scenes: Sequence[str] = ABLATION_SCENES,
    executor: concurrent.futures.Executor | None = None,
    on_result: Callable[[str, PopulationTrial | ObstacleTrial], None] | None = None,
) -> Ablation:
    """Run every variant from the same starts.

    Parameters
    ----------
    starts : int, optional
        Hard starts of the population (bags ``0 … starts − 1`` of
        :func:`~soibag.benchmarks.population.population_starts`), at least 0.
    scene_starts : int, optional
        Starts per obstacle scene, at least 0 (0: no obstacle runs).
    variants : sequence of str, optional
        Names of :data:`VARIANTS` (default all, in that order).
    scenes : sequence of str, optional
        Obstacle scenes (default :data:`ABLATION_SCENES`).
    executor : concurrent.futures.Executor, optional
        Runs the bags (a process pool, say); default: one after another here.
    on_result : callable, optional
        Called with the variant's name and each run as it finishes.

    Returns
    -------
    Ablation

    Raises
    ------
    ValueError
        An unknown variant, none, or no runs at all.
    """
    starts = check_int(starts, "starts", minimum=0)
    scene_starts = check_int(scene_starts, "scene_starts", minimum=0)
    if starts == 0 and (scene_starts == 0 or not scenes):
        raise ValueError("nothing to run: starts and scene_starts are both 0 (or no scenes)")
    known = {v.name: v for v in VARIANTS}
    names = list(known) if variants is None else list(variants)
    if not names:
        raise ValueError("variants must name at least one variant")
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown variant(s) {', '.join(unknown)}; known: {', '.join(known)}")
    chosen = tuple(known[n] for n in names)
    pops: list[Population] = []
    obs: list[ObstacleBenchmark] = []
    for var in chosen:

        def report(trial: PopulationTrial | ObstacleTrial, name: str = var.name) -> None:
            if on_result is not None:
                on_result(name, trial)

        loop = {"supervisor": var.supervisor}
        if starts:
            pops.append(run_population(starts, controller=var.controller, loop_options=loop,
                                       executor=executor, on_result=report))  # fmt: skip
        else:
            pops.append(Population((), var.controller, {}, 0.0, loop))
        if scene_starts and scenes:
            obs.append(run_obstacles(scenes, scene_starts, controller=var.controller,
                                     loop_options=loop, executor=executor,
                                     on_result=report))  # fmt: skip
        else:
            obs.append(ObstacleBenchmark((), 0, var.controller, tuple(loop.items())))
    return Ablation(chosen, tuple(pops), tuple(obs))
