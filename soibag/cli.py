"""The ``soibag`` command.

``soibag demo``           the closed bagging loop on the simulator (render, perceive, track,
                         plan, servo) for a catalogue object
``soibag soi``            bagging SOI of catalogue objects (a table)
``soibag replay RUN``     the report of a recorded run (``--record``: JSON lines or MCAP)
``soibag bench kernels``  kernel benchmarks, each against a reference in the same process
``soibag bench table2``   the paper's Table 2 reproduced (planning and closed-loop trials)
``soibag bench population``  the closed loop over many hard starts (ground-truth success)
``soibag bench robustness``  the closed loop on generated objects under injected faults
``soibag bench obstacles``   the closed loop in the obstacle scenes
``soibag bench planners``    planners' success against a time budget (Planner Arena)
``soibag bench ablation``    what the planner, the controller and the supervisor contribute
``soibag --version``      the installed version
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from soibag import __version__
from soibag._validate import BAG_LENGTH_RANGE
from soibag.benchmarks import KERNELS, format_table, run_kernel
from soibag.benchmarks.report import progress_bar
from soibag.ellipse_fit import LAMBDAS_EXPERIMENT, bagging_soi
from soibag.errors import SoibagError
from soibag.objects import catalogue, load_object

if TYPE_CHECKING:
    from soibag.loop import BaggingReport, Phase

logger = logging.getLogger("soibag.cli")

__all__ = ["main"]

#: The exit status after the reader of our output went away (``soibag demo | head``):
#: what a shell reports for a command ended by SIGPIPE (128 + 13).
EXIT_BROKEN_PIPE = 141


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` with each option's default, left out where there is none to show."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            "%(default)" in text
            or default is None
            or default is argparse.SUPPRESS
            or action.nargs == 0  # a flag (store_true): its default is "off"
            or not action.option_strings
        ):
            return action.help
        shown = " ".join(map(str, default)) if isinstance(default, list | tuple) else default
        return f"{text} (default: {str(shown).replace('%', '%%')})"


def _length(what: str, low: float, high: float) -> Callable[[str], float]:
    """An argparse ``type``: a length in metres within ``[low, high]`` (else a usage error
    naming the plausible range, and millimetres when the value looks like them)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number of metres, got {text!r}") from None
        if not low <= value <= high:  # NaN and infinities too
            hint = (
                f"; soibag works in metres: {text} mm is {value / 1000:g} m"
                if low <= value / 1000 <= high
                else ""
            )
            raise argparse.ArgumentTypeError(
                f"{text} m is no {what}: expected metres in [{low:g}, {high:g}]{hint}"
            )
        return value

    return parse


def _catalogue_name(names: Sequence[str]) -> Callable[[str], str]:
    """An argparse ``type``: one of ``names`` (else a usage error that lists them)."""

    def parse(text: str) -> str:
        if text not in names:
            raise argparse.ArgumentTypeError(
                f"unknown object {text!r}; choose from {', '.join(names)}"
            )
        return text

    return parse


def _cannot_write(flag: str, path: str | Path) -> str | None:
    """Why the file ``path`` of option ``flag`` cannot be written (None: it can)."""
    p = Path(path)
    parent = p.parent
    if p.is_dir():
        return f"{flag} {path}: is a directory"
    if parent.exists() and not parent.is_dir():
        return f"{flag} {path}: {parent} is not a directory"
    if not parent.is_dir():
        return f"{flag} {path}: no such directory {parent}"
    if not os.access(parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        return f"{flag} {path}: not writable"
    return None


def _cannot_plot(flag: str, path: str | Path) -> str | None:
    """Why a figure cannot be saved at ``path``: no matplotlib (the ``plot`` extra), a file
    format it does not write, or the file not writable (None: it can)."""
    try:
        from matplotlib.backend_bases import FigureCanvasBase
    except ImportError:
        return (
            f"{flag} needs matplotlib, which is not installed: pip install -e '.[plot]' "
            f"(or leave out {flag})"
        )
    formats = FigureCanvasBase.get_supported_filetypes()
    suffix = Path(path).suffix.lstrip(".").lower()
    if suffix not in formats:
        return (
            f"{flag} {path}: matplotlib cannot write "
            f"{'.' + suffix if suffix else 'a file without a suffix'}; "
            f"use one of {', '.join('.' + f for f in sorted(formats))}"
        )
    return _cannot_write(flag, path)


def _soi(args: argparse.Namespace) -> int:
    objects = catalogue()
    if args.mesh is not None:
        obj = load_object(args.mesh, scale=args.scale)
        selected = {obj.name: obj}
    elif args.object == "all":
        selected = objects
    else:  # a catalogue name (the parser refuses others)
        selected = {args.object: objects[args.object]}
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


_DEMO_OUTPUT = """\
what it prints:
  setup   one-off times: the first frame, the Jacobian probe, the plan (and any
          re-probe), ms
  frame   per control period, median and 95th percentile over the run, ms: capture
          (the simulated camera's render), perception (rim_cloud), tracking (SPR),
          jacobian (Broyden), control (supervisor, MPC, guards) and arm (arm.step: the
          simulator's bag physics).  cycle is perception + tracking + jacobian + control
          summed in each frame: the computation soibag does per frame (its budget: 8 ms,
          a CR5's feedback period); capture and arm are the simulator standing in for
          the camera and the robots, outside the cycle, so cycle can be smaller than
          arm.  Each percentile is taken on its own, so the lines do not add up.
  verdict the success test on the last tracked rim; stretch is the tracked rim
          polygon's length at its longest over the run, relative to the bag's rim
          length: L/omega - 1.  A polygon of n_x chords is shorter than the curve it
          samples (-0.6 % for 32 keypoints on a circle), so a value at or below 0 means
          the rim was never stretched; the run fails beyond +10 %.
  phases  the supervisor's phases, step by step, run-length encoded

--seed k runs bag k of `soibag bench kernels --only closed_loop`: its hard start (and
the bag's physical parameters, drawn from it) from seed 1000 + k, the camera noise and
the planner from k.
"""


def _add_demo_parser(sub: Any, verbose: argparse.ArgumentParser) -> None:
    names = list(catalogue())
    demo = sub.add_parser(
        "demo",
        parents=[verbose],
        help="the closed bagging loop on the simulator",
        description="The closed bagging loop (render, perceive, track, plan, servo) on the\n"
        "simulator, from a hard start, for a catalogue object.",
        epilog=_DEMO_OUTPUT,
        formatter_class=_DemoHelpFormatter,
    )
    demo.add_argument(
        "--object",
        default="coffee_box",
        type=_catalogue_name(names),
        choices=names,
        metavar="NAME",
        help=f"catalogue object: {', '.join(names)}",
    )
    demo.add_argument(
        "--seed",
        type=int,
        default=0,
        help="bag k of the closed_loop benchmark, >= 0 (its start and bag from seed "
        "1000 + k; camera noise and planner from k)",
    )
    demo.add_argument(
        "--controller", default="mpc", help="controller registry name (mpc, ibvs, ssvs)"
    )
    demo.add_argument("--max-steps", type=int, default=300, help="control periods allowed")
    demo.add_argument(
        "--record",
        default=None,
        help="write the run here: RUN.mcap as MCAP with ROS 2 messages (Foxglove, ros2 bag; "
        "extra: mcap), any other name as JSON lines",
    )
    demo.add_argument(
        "--plot", default=None, help="write a figure of the run here (.png, .pdf, ...; extra: plot)"
    )
    demo.set_defaults(func=_demo)


class _DemoHelpFormatter(_HelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown, and the epilog (what the demo prints) kept as it is laid out."""


def _phase_runs(phases: Sequence[Phase]) -> str:
    """The supervisor's phases step by step, run-length encoded: ``follow_path 31 → at_goal 2``."""
    import itertools

    runs = [f"{phase.value} {len(list(group))}" for phase, group in itertools.groupby(phases)]
    return " → ".join(runs) if runs else "none (no command was sent)"


def _demo(args: argparse.Namespace) -> int:
    from soibag.loop import BaggingTask, GuardConfig, LoopConfig, RunRecorder, run_bagging
    from soibag.scenarios import bagging_start
    from soibag.sim import BagRimSim, SimDepthCamera

    # refused before anything runs: a bad count, an output that cannot be written
    for flag, value in (("--seed", args.seed), ("--max-steps", args.max_steps)):
        if value < 0:
            print(f"soibag demo: {flag} must be >= 0, got {value}", file=sys.stderr)
            return 2
    problems = [
        problem
        for problem in (
            None if args.record is None else _cannot_write("--record", args.record),
            None if args.plot is None else _cannot_plot("--plot", args.plot),
        )
        if problem is not None
    ]
    for problem in problems:
        print(f"soibag demo: {problem}", file=sys.stderr)
    if problems:
        return 2
    obj = catalogue()[args.object]
    # the same seeds as bag k of `soibag bench kernels --only closed_loop`
    start_seed = 1000 + args.seed
    start = bagging_start(obj, start_seed)
    sim = BagRimSim(**start)
    camera = SimDepthCamera(sim, rng=args.seed)
    off = start["center"][:2] - obj.centroid[:2]
    print(
        f"bagging {obj.name} from a hard start: rim {float(np.hypot(*off)) * 100:.1f} cm "
        f"off-centre, grasps {start['separation'] * 100:.1f} cm apart, "
        f"{(obj.bottom_height - start['center'][2]) * 100:.1f} cm below the bottom "
        f"(controller {args.controller})"
    )
    print(
        f"  seeds   --seed {args.seed}: the start from seed {start_seed} (1000 + {args.seed}), "
        f"which draws the bag's own seed {start.get('rng')}; camera noise and planner from "
        f"{args.seed}",
        flush=True,  # shown before the run (and a closed pipe stops it before it starts)
    )
    try:
        recorder = RunRecorder(args.record) if args.record else None
    except ImportError as exc:  # before anything runs
        print(f"soibag demo: {exc}", file=sys.stderr)
        return 2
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
    _print_report(report)
    if args.plot:
        from soibag.plot import plot_bagging_run

        plot_bagging_run(report, obj).savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")
    return 0 if report.success else 1


def _print_report(report: BaggingReport) -> None:
    """A run's report as ``soibag demo`` and ``soibag replay`` print it."""
    from soibag.loop import STAGES

    for k, dt in report.setup_s.items():
        print(f"  setup   {k:<12} {dt * 1e3:8.1f} ms")
    for k in (*STAGES, "cycle"):
        if k in report.timings:
            print(
                f"  frame   {k:<12} {report.timings[k] * 1e3:8.2f} ms median, "
                f"{report.timings_p95[k] * 1e3:.2f} ms p95"
            )
    if report.timings:
        print(
            "          (cycle = perception + tracking + jacobian + control in each frame, "
            "soibag's own work;\n"
            "           capture and arm are the simulator's camera and bag physics, outside "
            "it: see --help)"
        )
    v = report.verdict
    if v is not None:
        print(
            f"  verdict enclosed={v.enclosed} clearance={v.clearance * 100:.1f} cm "
            f"penetration={v.penetration * 1e3:.1f} mm stretch={v.stretch * 100:.2f} % "
            "(the tracked rim at its longest vs the bag's; <= 0: never stretched)"
        )
    print(f"  phases  {_phase_runs(report.phases)}")
    status = "SUCCESS" if report.success else f"FAILED ({report.outcome.value})"
    print(
        f"{status}: {report.reason} after "
        f"{report.steps} steps ({report.time_s:.1f} s, {report.n_replans} re-plans)"
    )


def _replay(args: argparse.Namespace) -> int:
    import warnings

    from soibag.loop import RunRecorder

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            report = RunRecorder.replay(args.run)
        except (ImportError, OSError, ValueError) as exc:
            print(f"soibag replay: {exc}", file=sys.stderr)
            return 2
    for w in caught:  # a record cut short: said once, plainly, before the report
        print(f"soibag replay: warning: {w.message}", file=sys.stderr)
    print(f"replayed {args.run}: {report.controller}, {report.steps} steps")
    _print_report(report)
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


class _Refused(Exception):
    """A command line refused before anything runs: ``main`` prints it, exit status 2."""


def _at_least(name: str, *checks: tuple[str, int, int]) -> None:
    """Refuse the first ``(flag, value, least)`` whose value is below its least."""
    for flag, value, low in checks:
        if value < low:
            raise _Refused(f"{name}: {flag} must be >= {low}, got {value}")


def _choose(name: str, flag: str, text: str, known: Sequence[str], what: str) -> list[str]:
    """The comma-separated names of ``text``, each one of ``known`` (else refused)."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [t for t in items if t not in known]
    if not items or unknown:
        raise _Refused(f"{name}: {flag}: unknown {what}(s) {', '.join(unknown) or '(none given)'}; "
                       f"known: {', '.join(known)}")  # fmt: skip
    return items


def _bench_setup(name: str, args: argparse.Namespace, *, plot: bool = False) -> Path | None:
    """Refuse a bad ``--workers``/``--dask``/``--scheduler`` or an ``--out`` (and with
    ``plot`` a ``--plot``) that cannot be written; the ``--out`` path."""
    problem = _executor_problem(args)
    out = None if args.out is None else Path(args.out)
    if problem is None and out is not None:
        problem = _cannot_write("--out", out)
    if problem is None and plot and args.plot is not None:
        problem = _cannot_plot("--plot", args.plot)
    if problem is not None:
        raise _Refused(f"{name}: {problem}")
    return out


def _bench_report(result: Any, out: Path | None) -> int:
    """Print a benchmark's Markdown; write its JSON to ``out``."""
    print(result.to_markdown(), end="")
    if out is not None:
        out.write_text(result.to_json())
        print(f"wrote {out}")
    return 0


def _table2(args: argparse.Namespace) -> int:
    import json

    from soibag.benchmarks.table2 import PAPER_OBJECTS, TrialResult, run_table2, table2_specs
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
    if args.seed < 0:
        print(f"soibag bench table2: --seed must be >= 0, got {args.seed}", file=sys.stderr)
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
    figure = out is not None and _importable("matplotlib")
    if out is not None and not figure:  # said now, not after the run
        print(
            "soibag bench table2: matplotlib is not installed (pip install -e '.[plot]'): "
            f"--out {out} gets the table and the trials without a figure",
            file=sys.stderr,
        )
    objects = tuple(args.objects) if args.objects else PAPER_OBJECTS
    scenes = () if args.no_hard_scenes or args.objects else HARD_SCENES
    kwargs: dict[str, Any] = {
        "scenes": scenes,
        "planning_trials": planning,
        "manipulation_trials": manipulation,
        "seed": args.seed,
    }
    if args.planners:
        kwargs["planners"] = tuple(args.planners)
    if args.controllers:
        kwargs["controllers"] = tuple(args.controllers)
    total = len(table2_specs(objects, **kwargs))
    # a tqdm bar on a terminal with the bench extra; else one plain line per trial
    bar = sys.stderr.isatty() and _importable("tqdm")
    finished: list[TrialResult] = []

    def keep(result: TrialResult) -> None:
        finished.append(result)
        s = result.spec
        if out is not None:
            path = out / "trials" / f"{s.kind}-{s.obj}-{s.method}-{s.index}.json"
            path.write_text(json.dumps(result.to_dict(), indent=1))
        if not bar:
            what = "ok" if result.success else "FAILED"
            print(
                f"[{len(finished)}/{total}] {s.kind} {s.obj} {s.method} {s.index}: {what} "
                f"({result.time_s:.1f} s)",
                file=sys.stderr,
                flush=True,
            )

    workers = 0 if args.scheduler is not None else args.workers  # 0: unknown (a cluster)
    kwargs.update(on_result=keep, progress=bar, workers=workers)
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
        if figure:
            from soibag.plot import plot_table2

            plot_table2(table).savefig(out / "table2.png", dpi=130)
        png = ", table2.png" if figure else ""
        print(f"wrote {out / 'table2.md'}, table2.json{png} and {len(finished)} trials")
    if table.raised:
        print(
            f"soibag bench table2: {len(table.raised)} trial(s) raised (listed under the "
            "table, counted as failures)",
            file=sys.stderr,
        )
        return 1
    return 0


def _importable(module: str) -> bool:
    """The optional dependency ``module`` imports."""
    import importlib

    try:
        importlib.import_module(module)
    except ImportError:
        return False
    return True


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
    from soibag.benchmarks.population import PopulationTrial, check_loop_options, run_population

    name = "soibag bench population"
    _at_least(name, ("--starts", args.starts, 1), ("--workers", args.workers, 1),
              ("--first", args.first, 0))  # fmt: skip
    out = _bench_setup(name, args)
    try:  # an unknown setting is refused before any bag runs
        loop_options = check_loop_options(dict(args.loop))
    except (ValueError, TypeError) as exc:
        raise _Refused(f"{name}: --loop: {exc}") from None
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
    return _bench_report(pop, out)

def _robustness(args: argparse.Namespace) -> int:
    from soibag.benchmarks.robustness import (
        FAULTS,
        KINDS,
        RobustnessTrial,
        make_fault,
        run_robustness,
    )

    name = "soibag bench robustness"
    _at_least(name, ("--objects", args.objects, 1), ("--starts", args.starts, 1),
              ("--workers", args.workers, 1), ("--seed", args.seed, 0))  # fmt: skip
    out = _bench_setup(name, args)
    if not 0.0 < args.max_scale <= 1.0:
        raise _Refused(f"{name}: --max-scale must be in (0, 1], got {args.max_scale}")
    faults = _choose(name, "--faults", args.faults, list(FAULTS), "fault")
    if len(set(faults)) != len(faults):
        raise _Refused(f"{name}: --faults: a fault is given twice: {args.faults}")
    kinds = _choose(name, "--kinds", args.kinds, KINDS, "kind")
    for f in faults:  # a fault the library cannot inject is refused before any run
        try:
            make_fault(f).check()
        except NotImplementedError as exc:
            raise _Refused(f"{name}: --faults: {f}: {exc}") from None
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
    return _bench_report(result, out)

def _reach(args: argparse.Namespace) -> int:
    import json

    from soibag.benchmarks.reach import run_reach, split_by_reach
    from soibag.benchmarks.robustness import KINDS, generate_object_specs

    name = "soibag bench reach"
    _at_least(name, ("--objects", args.objects, 1), ("--starts", args.starts, 1),
              ("--shapes", args.shapes, 1), ("--workers", args.workers, 1),
              ("--seed", args.seed, 0))  # fmt: skip
    out = _bench_setup(name, args)
    if not 0.0 < args.max_scale <= 1.0:
        raise _Refused(f"{name}: --max-scale must be in (0, 1], got {args.max_scale}")
    kinds = _choose(name, "--kinds", args.kinds, KINDS, "kind")
    objects = generate_object_specs(args.objects, rng=args.seed, kinds=kinds,
                                    max_scale=args.max_scale)  # fmt: skip
    robustness = None
    if args.robustness is not None:
        try:
            robustness = json.loads(Path(args.robustness).read_text())
        except (OSError, ValueError) as exc:
            raise _Refused(f"{name}: --robustness: cannot read {args.robustness}: {exc}") from exc
        if not isinstance(robustness, dict) or robustness.get("seed") != args.seed:
            seed = robustness.get("seed") if isinstance(robustness, dict) else None
            raise _Refused(f"{name}: --robustness {args.robustness}: the robustness run's seed "
                           f"{seed} is not --seed {args.seed}")  # fmt: skip
    with _executor(args) as executor:
        result = run_reach(objects, args.starts, n_shapes=args.shapes, seed=args.seed,
                           executor=executor)  # fmt: skip
    code = _bench_report(result, out)
    if robustness is not None:
        try:
            print("\n" + split_by_reach(result, robustness), end="")
        except (KeyError, TypeError, ValueError) as exc:
            raise _Refused(f"{name}: --robustness {args.robustness}: {exc}") from exc
    return code


def _obstacles(args: argparse.Namespace) -> int:
    from soibag.benchmarks.obstacles import OBSTACLE_SCENES, ObstacleTrial, run_obstacles

    name = "soibag bench obstacles"
    _at_least(name, ("--starts", args.starts, 1), ("--workers", args.workers, 1),
              ("--seed", args.seed, 0))  # fmt: skip
    out = _bench_setup(name, args)
    scenes = _choose(name, "--scenes", args.scenes, OBSTACLE_SCENES, "scene")
    total, done = len(scenes) * args.starts, [0]

    def progress(t: ObstacleTrial) -> None:
        done[0] += 1
        what = "bagged" if t.success else f"FAILED ({t.outcome})"
        print(f"[{done[0]}/{total}] {t.scene} start {t.start}: {what}, {t.steps} steps",
              file=sys.stderr, flush=True)  # fmt: skip

    with _executor(args) as executor:
        result = run_obstacles(scenes, args.starts, seed=args.seed, executor=executor,
                               on_result=progress)  # fmt: skip
    return _bench_report(result, out)

def _planners(args: argparse.Namespace) -> int:
    from soibag.benchmarks.planner_curves import PlannerRun, check_budgets, run_planner_curves

    name = "soibag bench planners"
    _at_least(name, ("--seeds", args.seeds, 1))
    out = _bench_setup(name, args, plot=True)
    try:
        budgets = check_budgets([b for b in args.budgets.split(",") if b.strip()])
    except ValueError as exc:
        raise _Refused(f"{name}: --budgets: {exc}") from None
    scenes = None if args.scenes is None else [s.strip() for s in args.scenes.split(",")]
    done = [0]

    def progress(run: PlannerRun) -> None:
        done[0] += 1
        what = f"solved in {run.time_s:.3f} s" if run.success else f"FAILED ({run.message})"
        print(f"[{done[0]}] {run.scene} {run.planner} seed {run.seed}: {what}",
              file=sys.stderr, flush=True)  # fmt: skip

    with _executor(args) as executor:
        result = run_planner_curves(budgets, seeds=args.seeds, scenes=scenes, executor=executor,
                                    on_result=progress)  # fmt: skip
    _bench_report(result, out)
    if args.plot is not None:
        from soibag.plot import plot_planner_curves

        plot_planner_curves(result).savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")
    return 0

def _ablation(args: argparse.Namespace) -> int:
    from soibag.benchmarks.ablation import VARIANTS, run_ablation
    from soibag.benchmarks.obstacles import OBSTACLE_SCENES

    name = "soibag bench ablation"
    _at_least(name, ("--starts", args.starts, 0), ("--scene-starts", args.scene_starts, 0))
    if args.starts == 0 and args.scene_starts == 0:
        raise _Refused(f"{name}: --starts and --scene-starts are both 0: nothing to run")
    variants = _choose(name, "--variants", args.variants, [v.name for v in VARIANTS], "variant")
    scenes = _choose(name, "--scenes", args.scenes, OBSTACLE_SCENES, "scene")
    out = _bench_setup(name, args)
    total, done = (args.starts + args.scene_starts * len(scenes)) * len(variants), [0]

    def progress(variant: str, trial: Any) -> None:
        done[0] += 1
        what = "bagged" if trial.success else f"FAILED ({trial.outcome})"
        print(f"[{done[0]}/{total}] {variant}: {what}, {trial.steps} steps",
              file=sys.stderr, flush=True)  # fmt: skip

    with _executor(args) as executor:
        result = run_ablation(args.starts, args.scene_starts, variants=variants, scenes=scenes,
                              executor=executor, on_result=progress)  # fmt: skip
    return _bench_report(result, out)

def _add_object_args(parser: argparse.ArgumentParser, starts: str) -> None:
    """The generated objects' flags (``generate_object_specs``) and their starts."""
    parser.add_argument("--objects", type=int, default=8, help="generated objects")
    parser.add_argument("--starts", type=int, default=2, help=starts)
    parser.add_argument(
        "--kinds", default="box,cylinder,prism", help="comma-separated object kinds"
    )
    parser.add_argument(
        "--max-scale",
        type=float,
        default=1.0,
        help="largest object size as a fraction of the feasibility limit",
    )


def _add_robustness_parser(bench_sub: Any, verbose: argparse.ArgumentParser) -> None:
    rob = bench_sub.add_parser(
        "robustness",
        formatter_class=_HelpFormatter,
        parents=[verbose],
        help="the closed loop on generated objects under injected faults (ground truth)",
    )
    _add_object_args(rob, "hard starts per object")
    rob.add_argument(
        "--faults",
        default="none,camera,perimeter",
        help="comma-separated faults: none, camera, perimeter, slip, side_camera",
    )
    rob.add_argument(
        "--controller", default="mpc", help="mpc, ibvs, ssvs or a registered name"
    )
    rob.add_argument("--workers", type=int, default=1, help="worker processes")
    _add_executor_args(rob)
    rob.add_argument("--seed", type=int, default=0, help="the run's seed")
    rob.add_argument("--out", default=None, help="write every run and the summary as JSON")
    rob.set_defaults(func=_robustness)
    reach = bench_sub.add_parser(
        "reach",
        parents=[verbose],
        formatter_class=_HelpFormatter,
        help="how wide each robustness trial's bag opens when held at two grasps",
    )
    _add_object_args(reach, "starts (bags) per object")
    reach.add_argument("--shapes", type=int, default=150, help="held rims sampled per bag")
    reach.add_argument("--workers", type=int, default=1, help="worker processes")
    _add_executor_args(reach)
    reach.add_argument("--seed", type=int, default=0, help="the robustness run's seed")
    reach.add_argument("--out", default=None, help="write every bag's reach as JSON")
    reach.add_argument(
        "--robustness",
        default=None,
        metavar="JSON",
        help="a soibag bench robustness --out file of the same objects and seed: its runs "
        "counted apart within and beyond their bag's reach",
    )
    reach.set_defaults(func=_reach)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="soibag",
        formatter_class=_HelpFormatter,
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

    soi = sub.add_parser(
        "soi",
        parents=[verbose],
        help="bagging SOI of catalogue objects",
        formatter_class=_HelpFormatter,
    )
    names = list(catalogue())
    soi.add_argument(
        "--object",
        default="all",
        type=_catalogue_name([*names, "all"]),
        choices=[*names, "all"],
        metavar="NAME",
        help=f"catalogue object: {', '.join(names)}, or all",
    )
    soi.add_argument("--mesh", default=None, help="a mesh file to use instead of the catalogue")
    soi.add_argument("--scale", type=float, default=1.0, help="scale of --mesh (1e-3 for mm)")
    lo, hi = BAG_LENGTH_RANGE
    soi.add_argument(
        "--perimeter",
        type=_length("bag's rim length", lo, hi),
        default=0.68,
        help=f"rim length, m, in [{lo:g}, {hi:g}]",
    )
    soi.add_argument("--n-x", type=int, default=32, help="number of SOI keypoints")
    # the paper's experiment values (Sec. V-C), not bagging_soi's Sec. IV-B defaults
    lam = LAMBDAS_EXPERIMENT
    exp = "default: %(default)s, the paper's experiments, Sec. V-C"
    soi.add_argument("--lambda1", type=float, default=lam.lambda1, help=f"C1 bound ({exp})")
    soi.add_argument(
        "--lambda2",
        type=_length("C2 bound (a centre offset)", 0.0, 0.1),
        default=lam.lambda2,
        help=f"C2 bound, m, in [0, 0.1] ({exp})",
    )
    soi.add_argument("--lambda3", type=float, default=lam.lambda3, help=f"C3 bound ({exp})")
    soi.add_argument(
        "--gamma",
        type=_length("lift of x* above x-dagger", 0.0, 1.0),
        default=0.05,
        help="lift of x* above x-dagger, m, in [0, 1]",
    )
    soi.set_defaults(func=_soi)

    _add_demo_parser(sub, verbose)
    replay = sub.add_parser(
        "replay",
        parents=[verbose],
        help="the report of a recorded run (soibag demo --record, RunRecorder)",
    )
    replay.add_argument("run", help="a run's record: RUN.jsonl (JSON lines) or RUN.mcap")
    replay.set_defaults(func=_replay)

    bench = sub.add_parser(
        "bench", parents=[verbose], help="benchmarks", formatter_class=_HelpFormatter
    )
    bench_sub = bench.add_subparsers(dest="suite", required=True)
    kernels = bench_sub.add_parser(
        "kernels",
        parents=[verbose],
        help="kernel benchmarks against references",
        formatter_class=_HelpFormatter,
    )
    kernels.add_argument("--only", nargs="+", metavar="NAME", help=f"any of: {', '.join(KERNELS)}")
    kernels.add_argument("--quick", action="store_true", help="smoke run, fewer repetitions")
    kernels.set_defaults(func=_bench)
    t2 = bench_sub.add_parser(
        "table2",
        parents=[verbose],
        formatter_class=_HelpFormatter,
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
        help=f"catalogue objects, any of {', '.join(names)} (default: the paper's four); "
        "planning-only scenes beyond the paper are then left out",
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
        formatter_class=_HelpFormatter,
        help="the closed loop over many hard starts, success by the simulator's ground truth",
    )
    pop.add_argument("--starts", type=int, default=160, help="number of bags")
    pop.add_argument("--workers", type=int, default=1, help="worker processes")
    _add_executor_args(pop)
    pop.add_argument("--first", type=int, default=0, help="offset of the seeds")
    pop.add_argument(
        "--controller",
        default="mpc",
        help="mpc, ibvs, ssvs, raise or a registered name",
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
        formatter_class=_HelpFormatter,
        help="the closed loop in the obstacle scenes (ground truth)",
    )
    obs.add_argument("--starts", type=int, default=8, help="starts per scene")
    obs.add_argument(
        "--scenes",
        default="narrow_passage,cluttered_shelf,overhang",
        help="comma-separated scenes",
    )
    obs.add_argument("--workers", type=int, default=1, help="worker processes")
    _add_executor_args(obs)
    obs.add_argument("--seed", type=int, default=0, help="the run's seed")
    obs.add_argument("--out", default=None, help="write every run as JSON")
    obs.set_defaults(func=_obstacles)
    pl = bench_sub.add_parser(
        "planners",
        parents=[verbose],
        formatter_class=_HelpFormatter,
        help="planners' success against a time budget (Planner Arena curves)",
    )
    pl.add_argument("--budgets", default="0.01,0.03,0.1,0.3,1,3",
                    help="comma-separated budgets, seconds")
    pl.add_argument("--seeds", type=int, default=10, help="starts per scene and planner")
    pl.add_argument("--scenes", default=None,
                    help="comma-separated planning scenes (none given: all seven)")
    pl.add_argument("--workers", type=int, default=1,
                    help="worker processes (plans are timed: one per free core)")
    _add_executor_args(pl)
    pl.add_argument("--out", default=None, help="write every run as JSON")
    pl.add_argument("--plot", default=None, help="write the curves' figure (PNG; extra: plot)")
    pl.set_defaults(func=_planners)
    ab = bench_sub.add_parser(
        "ablation",
        parents=[verbose],
        formatter_class=_HelpFormatter,
        help="what the planner, the controller and the supervisor each contribute",
    )
    ab.add_argument("--starts", type=int, default=16,
                    help="hard starts of the population per variant")
    ab.add_argument("--scene-starts", type=int, default=4,
                    help="starts per obstacle scene per variant")
    ab.add_argument("--variants", default="ours,mpc_static,ibvs,ssvs,ibvs_path,ssvs_path",
                    help="comma-separated variants")
    ab.add_argument("--scenes", default="narrow_passage,cluttered_shelf",
                    help="comma-separated obstacle scenes")
    ab.add_argument("--workers", type=int, default=1, help="worker processes")
    _add_executor_args(ab)
    ab.add_argument("--out", default=None, help="write every run as JSON")
    ab.set_defaults(func=_ablation)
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
        The process exit status: 0 success, 1 a failure (an infeasible request, a run
        that did not bag, an error), 2 a usage error, :data:`EXIT_BROKEN_PIPE` when the
        reader of the output went away (``soibag demo | head``; quietly, as a command
        ended by SIGPIPE).
    """
    parser = _parser()
    args = parser.parse_args(argv)
    if args.verbose:
        logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        try:
            status: int = args.func(args)
        except _Refused as exc:
            print(exc, file=sys.stderr)
            status = 2
        except (SoibagError, ValueError, FileNotFoundError) as exc:
            print(f"soibag: error: {exc}", file=sys.stderr)
            status = 1
        sys.stdout.flush()  # a closed pipe shows here, not at the interpreter's exit
    except BrokenPipeError:
        # the standard way (Python's signal docs): no traceback, and the rest of the
        # output to devnull, so the interpreter's final flush does not fail again
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):  # pragma: no cover - a stdout without a descriptor
            pass
        return EXIT_BROKEN_PIPE
    return status


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
