"""The ``soibag`` command.

``soibag demo``           the closed bagging loop on the simulator (render, perceive, track,
                         plan, servo) for a catalogue object
``soibag soi``            bagging SOI of catalogue objects (a table)
``soibag bench kernels``  kernel benchmarks, each against a reference in the same process
``soibag bench table2``   the paper's Table 2 reproduced (planning and closed-loop trials)
``soibag bench population``  the closed loop over many hard starts (ground-truth success)
``soibag bench robustness``  the closed loop on generated objects under injected faults
``soibag bench obstacles``   the closed loop in the obstacle scenes
``soibag --version``      the installed version
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import logging
import sys
import time
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from soibag import __version__
from soibag.benchmarks import KERNELS, format_table, run_kernel
from soibag.benchmarks.report import progress_bar
from soibag.ellipse_fit import LAMBDAS_EXPERIMENT, bagging_soi
from soibag.errors import SoibagError
from soibag.objects import catalogue, load_object

if TYPE_CHECKING:
    from soibag.loop import Phase

logger = logging.getLogger("soibag.cli")

__all__ = ["main"]


def _soi(args: argparse.Namespace) -> int:
    objects = catalogue()
    if args.mesh is not None:
        obj = load_object(args.mesh, scale=args.scale)
        selected = {obj.name: obj}
    elif args.object == "all":
        selected = objects
    elif args.object in objects:
        selected = {args.object: objects[args.object]}
    else:
        print(
            f"soibag soi: unknown object {args.object!r}; choose from {', '.join(objects)} or all",
            file=sys.stderr,
        )
        return 2
    rows = []
    notes = []
    for name, obj in selected.items():
        try:
            soi = bagging_soi(
                obj.bottom_vertices(),
                args.perimeter,
                args.n_x,
                lambda1=args.lambda1,
                lambda2=args.lambda2,
                lambda3=args.lambda3,
                gamma=args.gamma,
            )
        except SoibagError as exc:
            rows.append([name, "infeasible", "-", "-", "-", "-", "-", "-"])
            notes.append(f"{name}: {exc}")
            continue
        rows.append(
            [
                name,
                f"{soi.c1:.4f}",
                f"{soi.c2:.2e}",
                f"{soi.c3:.2e}",
                f"{soi.ellipse.a:.4f}",
                f"{soi.ellipse.b:.4f}",
                f"{soi.perimeter:.6f}",
                f"{soi.time_s * 1e3:.2f}",
            ]
        )
    lambdas = (args.lambda1, args.lambda2, args.lambda3)
    which = " (the paper's experiments, Sec. V-C)" if lambdas == tuple(LAMBDAS_EXPERIMENT) else ""
    print(
        f"bagging SOI: perimeter {args.perimeter} m, n_x {args.n_x}, lambda1 {args.lambda1}, "
        f"lambda2 {args.lambda2} m, lambda3 {args.lambda3}{which}, gamma {args.gamma} m"
    )
    print(
        format_table(
            ["object", "c1", "c2 (m)", "c3", "a (m)", "b (m)", "perimeter (m)", "time (ms)"],
            rows,
        )
    )
    for note in notes:
        print(f"\n{note}")
    return 1 if any(r[1] == "infeasible" for r in rows) else 0


# ---------------------------------------------------------------- soibag demo (the loop)


def _add_demo_parser(sub: Any, verbose: argparse.ArgumentParser) -> None:
    demo = sub.add_parser(
        "demo", parents=[verbose], help="the closed bagging loop on the simulator"
    )
    demo.add_argument("--object", default="coffee_box", help="catalogue object name")
    demo.add_argument(
        "--seed",
        type=int,
        default=0,
        help="bag k of the closed_loop benchmark (its start, bag, camera noise and planner)",
    )
    demo.add_argument(
        "--controller", default="mpc", help="controller registry name (mpc, ibvs, ssvs)"
    )
    demo.add_argument("--max-steps", type=int, default=300, help="control periods allowed")
    demo.add_argument("--record", default=None, help="write the run as JSON lines here")
    demo.add_argument("--plot", default=None, help="write a figure of the run (extra: plot)")
    demo.set_defaults(func=_demo)


def _phase_runs(phases: Sequence[Phase]) -> str:
    """The supervisor's phases step by step, run-length encoded: ``follow_path 31 → at_goal 2``."""
    import itertools

    runs = [f"{phase.value} {len(list(group))}" for phase, group in itertools.groupby(phases)]
    return " → ".join(runs) if runs else "none (no command was sent)"


def _demo(args: argparse.Namespace) -> int:
    from soibag.loop import STAGES, BaggingTask, GuardConfig, LoopConfig, RunRecorder, run_bagging
    from soibag.scenarios import bagging_start
    from soibag.sim import BagRimSim, SimDepthCamera

    objects = catalogue()
    if args.object not in objects:
        print(
            f"soibag demo: unknown object {args.object!r}; choose from {', '.join(objects)}",
            file=sys.stderr,
        )
        return 2
    obj = objects[args.object]
    # the same seeds as bag k of `soibag bench kernels --only closed_loop`
    start = bagging_start(obj, 1000 + args.seed)
    sim = BagRimSim(**start)
    camera = SimDepthCamera(sim, rng=args.seed)
    off = start["center"][:2] - obj.centroid[:2]
    print(
        f"bagging {obj.name} from a hard start: rim {float(np.hypot(*off)) * 100:.1f} cm "
        f"off-centre, grasps {start['separation'] * 100:.1f} cm apart, "
        f"{(obj.bottom_height - start['center'][2]) * 100:.1f} cm below the bottom "
        f"(bag seed {start.get('rng')}, controller {args.controller})"
    )
    recorder = RunRecorder(args.record) if args.record else None
    try:
        report = run_bagging(
            sim,
            camera,
            BaggingTask(obj, 0.68),
            controller=args.controller,
            config=LoopConfig(
                guards=GuardConfig(held_points=sim.held_offsets())
            ),  # as the benchmark's
            max_steps=args.max_steps,
            rng=args.seed,
            recorder=recorder,
        )
    finally:
        if recorder is not None:
            recorder.close()
    for k, dt in report.setup_s.items():
        print(f"  setup  {k:<12} {dt * 1e3:8.1f} ms")
    for k in (*STAGES, "cycle"):
        if k in report.timings:
            print(
                f"  frame  {k:<12} {report.timings[k] * 1e3:8.2f} ms median, "
                f"{report.timings_p95[k] * 1e3:.2f} ms p95"
            )
    v = report.verdict
    if v is not None:
        print(
            f"  verdict enclosed={v.enclosed} clearance={v.clearance * 100:.1f} cm "
            f"penetration={v.penetration * 1e3:.1f} mm stretch={v.stretch * 100:.2f} %"
        )
    print(f"  phases  {_phase_runs(report.phases)}")
    status = "SUCCESS" if report.success else f"FAILED ({report.outcome.value})"
    print(
        f"{status}: {report.reason} after "
        f"{report.steps} steps ({report.time_s:.1f} s, {report.n_replans} re-plans)"
    )
    if args.plot:
        from soibag.plot import plot_bagging_run

        plot_bagging_run(report, obj).savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")
    return 0 if report.success else 1


def _bench(args: argparse.Namespace) -> int:
    names = args.only or list(KERNELS)
    unknown = [n for n in names if n not in KERNELS]
    if unknown:
        print(
            f"soibag bench: unknown kernel(s) {', '.join(unknown)}; known: {', '.join(KERNELS)}",
            file=sys.stderr,
        )
        return 2
    bar = progress_bar(len(names), "kernel")
    for name in names:
        logger.info("kernel %s: running", name)
        if bar is not None:
            bar.set_description(name)
        t0 = time.perf_counter()
        report = run_kernel(name, quick=args.quick)
        logger.info("kernel %s: done in %.1f s", name, time.perf_counter() - t0)
        if bar is not None:
            bar.update(1)
        print(f"## {name}")
        print(report)
        print(flush=True)
    if bar is not None:
        bar.close()
    return 0


def _add_executor_args(parser: argparse.ArgumentParser) -> None:
    """``--dask`` and ``--scheduler``: where a benchmark's trials run, beside ``--workers``."""
    parser.add_argument(
        "--dask",
        action="store_true",
        help="run the trials on a local Dask cluster of --workers processes on 127.0.0.1 "
        "(extra: scale)",
    )
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="run the trials on a running Dask cluster, e.g. tcp://host:8786; its workers "
        "need soibag installed (extra: scale)",
    )


def _executor_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with ``--workers`` / ``--dask`` / ``--scheduler``, or None."""
    if args.workers < 1:
        return f"--workers must be >= 1, got {args.workers}"
    if args.dask and args.scheduler is not None:
        return "--dask starts a local cluster, --scheduler uses a running one: give one"
    if args.scheduler is not None and args.workers != 1:
        return "--workers sizes a local pool or cluster; a running one (--scheduler) has its own"
    if args.dask or args.scheduler is not None:
        try:
            import distributed  # noqa: F401
        except ImportError:
            flag = "--dask" if args.dask else "--scheduler"
            return f"{flag} needs dask.distributed: pip install 'soibag[scale]'"
    return None


@contextlib.contextmanager
def _executor(args: argparse.Namespace) -> Iterator[concurrent.futures.Executor | None]:
    """The executor of ``--workers`` / ``--dask`` / ``--scheduler`` (None: serial here)."""
    if args.dask or args.scheduler is not None:
        from soibag.benchmarks.executors import dask_executor

        workers = None if args.scheduler is not None else args.workers
        with dask_executor(args.scheduler, workers=workers) as executor:
            yield executor
    elif args.workers == 1:
        yield None
    else:
        with concurrent.futures.ProcessPoolExecutor(max_workers=args.workers) as pool:
            yield pool


def _table2(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from soibag.benchmarks.table2 import PAPER_OBJECTS, TrialResult, run_table2
    from soibag.scenarios import HARD_SCENES

    if len(args.trials) > 2:
        print("soibag bench table2: --trials takes one or two counts", file=sys.stderr)
        return 2
    trials = (args.trials * 2)[:2] if len(args.trials) == 1 else args.trials
    planning = trials[0] if args.planning_trials is None else args.planning_trials
    manipulation = trials[1] if args.manipulation_trials is None else args.manipulation_trials
    for name, value in (("planning trials", planning), ("manipulation trials", manipulation)):
        if value < 0:
            print(f"soibag bench table2: {name} must be >= 0, got {value}", file=sys.stderr)
            return 2
    if planning == 0 and manipulation == 0:
        print("soibag bench table2: --trials 0 leaves nothing to run", file=sys.stderr)
        return 2
    problem = _executor_problem(args)
    if problem is not None:
        print(f"soibag bench table2: {problem}", file=sys.stderr)
        return 2
    out: Path | None = None
    if args.out is not None:
        out = Path(args.out)
        try:
            (out / "trials").mkdir(parents=True, exist_ok=True)
            probe = out / ".soibag-write-test"
            probe.write_text("")
            probe.unlink()
        except OSError as exc:
            print(f"soibag bench table2: cannot write to --out {out}: {exc}", file=sys.stderr)
            return 1
    finished: list[TrialResult] = []

    def keep(result: TrialResult) -> None:
        finished.append(result)
        if out is not None:
            s = result.spec
            path = out / "trials" / f"{s.kind}-{s.obj}-{s.method}-{s.index}.json"
            path.write_text(json.dumps(result.to_dict(), indent=1))

    objects = tuple(args.objects) if args.objects else PAPER_OBJECTS
    scenes = () if args.no_hard_scenes or args.objects else HARD_SCENES
    kwargs: dict[str, Any] = {
        "scenes": scenes,
        "planning_trials": planning,
        "manipulation_trials": manipulation,
        "seed": args.seed,
        "on_result": keep,
        "progress": None,
        "workers": 0 if args.scheduler is not None else args.workers,  # 0: unknown
    }
    if args.planners:
        kwargs["planners"] = tuple(args.planners)
    if args.controllers:
        kwargs["controllers"] = tuple(args.controllers)
    try:
        with _executor(args) as executor:
            table = run_table2(objects, executor=executor, **kwargs)
    except concurrent.futures.BrokenExecutor as exc:
        kept = f"; the {len(finished)} finished trials are in {out / 'trials'}" if out else ""
        print(f"soibag bench table2: a worker process died ({exc}){kept}", file=sys.stderr)
        return 1
    except OSError as exc:  # a Dask scheduler that does not answer
        print(f"soibag bench table2: no Dask cluster at {args.scheduler}: {exc}", file=sys.stderr)
        return 1
    text = table.to_markdown()
    print(text, end="")
    if out is not None:
        (out / "table2.md").write_text(text)
        (out / "table2.json").write_text(table.to_json())
        try:
            from soibag.plot import plot_table2
        except ImportError:  # pragma: no cover - matplotlib is the plot extra
            logger.warning("matplotlib is not installed: no figure (pip install -e '.[plot]')")
        else:
            try:
                fig = plot_table2(table)
            except ImportError:
                logger.warning("matplotlib is not installed: no figure (pip install -e '.[plot]')")
            else:
                fig.savefig(out / "table2.png", dpi=130)
        print(f"wrote {out / 'table2.md'}, table2.json, table2.png and {len(finished)} trials")
    if table.raised:
        print(
            f"soibag bench table2: {len(table.raised)} trial(s) raised (listed under the "
            "table, counted as failures)",
            file=sys.stderr,
        )
        return 1
    return 0


def _option(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` of ``--option``: the value as JSON (numbers, true, lists), else a string."""
    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, _json_value(value)


def _loop_option(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` of ``--loop``: ``KEY`` a dotted name (``gate.enabled``), JSON values."""
    key, sep, value = text.partition("=")
    if not sep or not all(part.isidentifier() for part in key.split(".")):
        raise argparse.ArgumentTypeError(
            f"expected KEY=VALUE with KEY a loop setting (supervisor, gate.enabled), got {text!r}"
        )
    return key, _json_value(value)


def _json_value(value: str) -> Any:
    """``value`` read as JSON (numbers, true, lists, quoted strings), else as it is."""
    import json

    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value


def _population(args: argparse.Namespace) -> int:
    from pathlib import Path

    from soibag.benchmarks.population import PopulationTrial, check_loop_options, run_population

    for flag, value, low in (
        ("--starts", args.starts, 1),
        ("--workers", args.workers, 1),
        ("--first", args.first, 0),
    ):
        if value < low:
            print(f"soibag bench population: {flag} must be >= {low}, got {value}", file=sys.stderr)
            return 2
    problem = _executor_problem(args)
    if problem is not None:
        print(f"soibag bench population: {problem}", file=sys.stderr)
        return 2
    out = None if args.out is None else Path(args.out)
    if out is not None and not out.parent.is_dir():
        print(f"soibag bench population: --out {out}: no such directory", file=sys.stderr)
        return 2
    try:  # an unknown setting is refused before any bag runs
        loop_options = check_loop_options(dict(args.loop))
    except (ValueError, TypeError) as exc:
        print(f"soibag bench population: --loop: {exc}", file=sys.stderr)
        return 2
    done = [0]

    def progress(trial: PopulationTrial) -> None:
        done[0] += 1
        s = trial.start
        what = "bagged (" if trial.success else f"FAILED ({trial.outcome}, "
        print(
            f"[{done[0]}/{args.starts}] {s.obj} start {s.start_seed}: {what}{trial.steps} steps)",
            file=sys.stderr,
            flush=True,
        )

    kwargs: dict[str, Any] = {
        "controller": args.controller,
        "options": dict(args.option),
        "loop_options": loop_options,
        "first": args.first,
        "on_result": progress,
    }
    with _executor(args) as executor:
        pop = run_population(args.starts, executor=executor, **kwargs)
    print(pop.to_markdown(), end="")
    if out is not None:
        out.write_text(pop.to_json())
        print(f"wrote {out}")
    return 0


def _robustness(args: argparse.Namespace) -> int:
    from pathlib import Path

    from soibag.benchmarks.robustness import (
        FAULTS,
        KINDS,
        RobustnessTrial,
        make_fault,
        run_robustness,
    )

    name = "soibag bench robustness"
    for flag, value, low in (
        ("--objects", args.objects, 1),
        ("--starts", args.starts, 1),
        ("--workers", args.workers, 1),
        ("--seed", args.seed, 0),
    ):
        if value < low:
            print(f"{name}: {flag} must be >= {low}, got {value}", file=sys.stderr)
            return 2
    problem = _executor_problem(args)
    if problem is not None:
        print(f"{name}: {problem}", file=sys.stderr)
        return 2
    if not 0.0 < args.max_scale <= 1.0:
        print(f"{name}: --max-scale must be in (0, 1], got {args.max_scale}", file=sys.stderr)
        return 2
    faults = [f.strip() for f in args.faults.split(",") if f.strip()]
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    unknown = [f for f in faults if f not in FAULTS]
    if not faults or unknown:
        print(
            f"{name}: --faults: unknown fault(s) {', '.join(unknown) or '(none given)'}; "
            f"known: {', '.join(FAULTS)}",
            file=sys.stderr,
        )
        return 2
    if len(set(faults)) != len(faults):
        print(f"{name}: --faults: a fault is given twice: {args.faults}", file=sys.stderr)
        return 2
    bad_kinds = [k for k in kinds if k not in KINDS]
    if not kinds or bad_kinds:
        print(
            f"{name}: --kinds: unknown kind(s) {', '.join(bad_kinds) or '(none given)'}; "
            f"known: {', '.join(KINDS)}",
            file=sys.stderr,
        )
        return 2
    for f in faults:  # a fault the library cannot inject is refused before any run
        try:
            make_fault(f).check()
        except NotImplementedError as exc:
            print(f"{name}: --faults: {f}: {exc}", file=sys.stderr)
            return 2
    out = None if args.out is None else Path(args.out)
    if out is not None and not out.parent.is_dir():
        print(f"{name}: --out {out}: no such directory", file=sys.stderr)
        return 2
    total = args.objects * args.starts * len(faults)
    done = [0]

    def progress(trial: RobustnessTrial) -> None:
        done[0] += 1
        what = "bagged" if trial.success else f"FAILED ({trial.outcome})"
        if trial.false_success:
            what += ", FALSE SUCCESS"
        print(
            f"[{done[0]}/{total}] {trial.obj.name} start {trial.start} {trial.fault}: "
            f"{what}, {trial.steps} steps",
            file=sys.stderr,
            flush=True,
        )

    kwargs: dict[str, Any] = {
        "faults": faults,
        "starts_per_object": args.starts,
        "controller": args.controller,
        "kinds": kinds,
        "max_scale": args.max_scale,
        "seed": args.seed,
        "on_result": progress,
    }
    with _executor(args) as executor:
        result = run_robustness(args.objects, executor=executor, **kwargs)
    print(result.to_markdown(), end="")
    if out is not None:
        out.write_text(result.to_json())
        print(f"wrote {out}")
    return 0


def _obstacles(args: argparse.Namespace) -> int:
    from pathlib import Path

    from soibag.benchmarks.obstacles import OBSTACLE_SCENES, ObstacleTrial, run_obstacles

    name = "soibag bench obstacles"
    for flag, value, low in (("--starts", args.starts, 1), ("--workers", args.workers, 1),
                             ("--seed", args.seed, 0)):  # fmt: skip
        if value < low:
            print(f"{name}: {flag} must be >= {low}, got {value}", file=sys.stderr)
            return 2
    problem = _executor_problem(args)
    if problem is not None:
        print(f"{name}: {problem}", file=sys.stderr)
        return 2
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    unknown = [s for s in scenes if s not in OBSTACLE_SCENES]
    if not scenes or unknown:
        print(f"{name}: --scenes: unknown scene(s) {', '.join(unknown) or '(none given)'}; "
              f"known: {', '.join(OBSTACLE_SCENES)}", file=sys.stderr)  # fmt: skip
        return 2
    out = None if args.out is None else Path(args.out)
    if out is not None and not out.parent.is_dir():
        print(f"{name}: --out {out}: no such directory", file=sys.stderr)
        return 2
    total, done = len(scenes) * args.starts, [0]

    def progress(t: ObstacleTrial) -> None:
        done[0] += 1
        what = "bagged" if t.success else f"FAILED ({t.outcome})"
        print(f"[{done[0]}/{total}] {t.scene} start {t.start}: {what}, {t.steps} steps",
              file=sys.stderr, flush=True)  # fmt: skip

    kwargs: dict[str, Any] = {"seed": args.seed, "on_result": progress}
    with _executor(args) as executor:
        result = run_obstacles(scenes, args.starts, executor=executor, **kwargs)
    print(result.to_markdown(), end="")
    if out is not None:
        out.write_text(result.to_json())
        print(f"wrote {out}")
    return 0


def _add_robustness_parser(bench_sub: Any, verbose: argparse.ArgumentParser) -> None:
    rob = bench_sub.add_parser(
        "robustness",
        parents=[verbose],
        help="the closed loop on generated objects under injected faults (ground truth)",
    )
    rob.add_argument("--objects", type=int, default=8, help="generated objects (default 8)")
    rob.add_argument("--starts", type=int, default=2, help="hard starts per object (default 2)")
    rob.add_argument(
        "--faults",
        default="none,camera,perimeter",
        help="comma-separated faults: none, camera, perimeter, slip, side_camera "
        "(default none,camera,perimeter)",
    )
    rob.add_argument(
        "--kinds", default="box,cylinder,prism", help="comma-separated object kinds (default all)"
    )
    rob.add_argument(
        "--max-scale",
        type=float,
        default=1.0,
        help="largest object size as a fraction of the feasibility limit (default 1)",
    )
    rob.add_argument(
        "--controller", default="mpc", help="mpc, ibvs, ssvs or a registered name (default mpc)"
    )
    rob.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    _add_executor_args(rob)
    rob.add_argument("--seed", type=int, default=0, help="the run's seed (default 0)")
    rob.add_argument("--out", default=None, help="write every run and the summary as JSON")
    rob.set_defaults(func=_robustness)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="soibag",
        description="Dual-arm robotic bagging with constraint-aware SOI planning.",
    )
    parser.add_argument("--version", action="version", version=f"soibag {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    # -v is accepted after a subcommand too; SUPPRESS keeps the top-level value otherwise
    verbose = argparse.ArgumentParser(add_help=False)
    verbose.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        default=argparse.SUPPRESS,
        help="log progress to stderr",
    )
    sub = parser.add_subparsers(dest="command")

    soi = sub.add_parser("soi", parents=[verbose], help="bagging SOI of catalogue objects")
    soi.add_argument("--object", default="all", help="catalogue object name, or 'all'")
    soi.add_argument("--mesh", default=None, help="a mesh file to use instead of the catalogue")
    soi.add_argument("--scale", type=float, default=1.0, help="scale of --mesh (1e-3 for mm)")
    soi.add_argument("--perimeter", type=float, default=0.68, help="rim length, m")
    soi.add_argument("--n-x", type=int, default=32, help="number of SOI keypoints")
    # the paper's experiment values (Sec. V-C), not bagging_soi's Sec. IV-B defaults
    lam = LAMBDAS_EXPERIMENT
    exp = "the paper's experiments, Sec. V-C"
    soi.add_argument(
        "--lambda1", type=float, default=lam.lambda1, help=f"C1 bound ({exp}: {lam.lambda1})"
    )
    soi.add_argument(
        "--lambda2", type=float, default=lam.lambda2, help=f"C2 bound, m ({exp}: {lam.lambda2})"
    )
    soi.add_argument(
        "--lambda3", type=float, default=lam.lambda3, help=f"C3 bound ({exp}: {lam.lambda3})"
    )
    soi.add_argument("--gamma", type=float, default=0.05, help="lift of x* above x-dagger, m")
    soi.set_defaults(func=_soi)

    _add_demo_parser(sub, verbose)

    bench = sub.add_parser("bench", parents=[verbose], help="benchmarks")
    bench_sub = bench.add_subparsers(dest="suite", required=True)
    kernels = bench_sub.add_parser(
        "kernels", parents=[verbose], help="kernel benchmarks against references"
    )
    kernels.add_argument("--only", nargs="+", metavar="NAME", help=f"any of: {', '.join(KERNELS)}")
    kernels.add_argument("--quick", action="store_true", help="smoke run, fewer repetitions")
    kernels.set_defaults(func=_bench)
    t2 = bench_sub.add_parser(
        "table2",
        parents=[verbose],
        help="the paper's Table 2: planning and closed-loop trials, ours beside the paper's",
    )
    t2.add_argument(
        "--trials",
        type=int,
        nargs="+",
        default=[10, 8],
        metavar="N",
        help="trials per cell: planning and manipulation (one N sets both; the paper: 10 8)",
    )
    t2.add_argument("--planning-trials", type=int, default=None, help="overrides --trials")
    t2.add_argument("--manipulation-trials", type=int, default=None, help="overrides --trials")
    t2.add_argument("--seed", type=int, default=0, help="the table's seed")
    t2.add_argument("--workers", type=int, default=1, help="worker processes (a process pool)")
    _add_executor_args(t2)
    t2.add_argument("--out", default=None, help="write every trial as JSON, the table, a figure")
    t2.add_argument(
        "--objects",
        nargs="+",
        default=None,
        help="catalogue objects (default: the "
        "paper's four); planning-only scenes beyond the paper are then left out",
    )
    t2.add_argument("--planners", nargs="+", default=None, help="default: ffg_rrt ts_rrt cbirrt")
    t2.add_argument("--controllers", nargs="+", default=None, help="default: ibvs ssvs mpc")
    t2.add_argument(
        "--no-hard-scenes",
        action="store_true",
        help="leave out the narrow-passage and cluttered-shelf planning scenes",
    )
    t2.set_defaults(func=_table2)
    pop = bench_sub.add_parser(
        "population",
        parents=[verbose],
        help="the closed loop over many hard starts, success by the simulator's ground truth",
    )
    pop.add_argument("--starts", type=int, default=160, help="number of bags (default 160)")
    pop.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    _add_executor_args(pop)
    pop.add_argument("--first", type=int, default=0, help="offset of the seeds (default 0)")
    pop.add_argument(
        "--controller",
        default="mpc",
        help="mpc, ibvs, ssvs, raise or a registered name (default mpc)",
    )
    pop.add_argument(
        "--option",
        type=_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a controller option, e.g. horizon=5 (repeatable; JSON values)",
    )
    pop.add_argument(
        "--loop",
        type=_loop_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a loop setting by dotted name, e.g. supervisor=path (with --controller ibvs: "
        "our supervisor, their control law) or gate.enabled=false (repeatable; JSON values)",
    )
    pop.add_argument("--out", default=None, help="write every run and the summary as JSON")
    pop.set_defaults(func=_population)
    _add_robustness_parser(bench_sub, verbose)
    obs = bench_sub.add_parser(
        "obstacles",
        parents=[verbose],
        help="the closed loop in the obstacle scenes (ground truth)",
    )
    obs.add_argument("--starts", type=int, default=8, help="starts per scene (default 8)")
    obs.add_argument(
        "--scenes",
        default="narrow_passage,cluttered_shelf,overhang",
        help="comma-separated scenes (default narrow_passage,cluttered_shelf,overhang)",
    )
    obs.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    _add_executor_args(obs)
    obs.add_argument("--seed", type=int, default=0, help="the run's seed (default 0)")
    obs.add_argument("--out", default=None, help="write every run as JSON")
    obs.set_defaults(func=_obstacles)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``soibag`` command line.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name; ``sys.argv[1:]`` by default.

    Returns
    -------
    int
        The process exit status.
    """
    parser = _parser()
    args = parser.parse_args(argv)
    if args.verbose:
        logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        status: int = args.func(args)
    except (SoibagError, ValueError, FileNotFoundError) as exc:
        print(f"soibag: error: {exc}", file=sys.stderr)
        return 1
    return status


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
