"""The ``soibag`` command, run as a subprocess."""

from __future__ import annotations

import itertools
import re
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh

import soibag


def run(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "soibag", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def test_version() -> None:
    out = run("--version")
    assert out.returncode == 0
    assert out.stdout.strip() == f"soibag {soibag.__version__}"


def test_soi_all_objects() -> None:
    out = run("soi")
    assert out.returncode == 0, out.stderr
    for name in ("coffee_box", "canned_pineapple", "grapefruit", "triangular_prism"):
        assert name in out.stdout
    assert "| c1" in out.stdout
    assert "infeasible" not in out.stdout
    assert out.stderr == ""


def test_soi_mesh_file(tmp_path: Path) -> None:
    path = tmp_path / "tin.stl"
    trimesh.creation.cylinder(radius=40.0, height=100.0).export(path)
    out = run("soi", "--mesh", str(path), "--scale", "0.001")
    assert out.returncode == 0, out.stderr
    assert "tin" in out.stdout


def test_soi_infeasible_exit_status() -> None:
    out = run("soi", "--object", "coffee_box", "--perimeter", "0.2")
    assert out.returncode == 1
    assert "infeasible" in out.stdout


def test_soi_errors() -> None:
    out = run("soi", "--object", "anvil")
    assert out.returncode == 2 and "unknown object" in out.stderr
    out = run("soi", "--mesh", "/nonexistent/scan.stl")
    assert out.returncode == 1 and "no such mesh file" in out.stderr
    out = run("soi", "--n-x", "2")
    assert out.returncode == 1 and "n_x" in out.stderr


def test_bench_kernel_quick() -> None:
    out = run("bench", "kernels", "--only", "bagging_soi", "--quick")
    assert out.returncode == 0, out.stderr
    assert "## bagging_soi" in out.stdout and "ratio" in out.stdout


def test_bench_unknown_kernel() -> None:
    out = run("bench", "kernels", "--only", "nope")
    assert out.returncode == 2 and "unknown kernel" in out.stderr


def test_no_command_prints_help() -> None:
    out = run()
    assert out.returncode == 2 and "usage" in out.stdout


def test_bad_numeric_arguments_in_process(capsys: pytest.CaptureFixture[str]) -> None:
    from soibag.cli import main

    # a length no bag has is a usage error (exit status 2) naming the flag
    for bad in ("-0.68", "nan", "inf", "0"):
        with pytest.raises(SystemExit) as info:
            main(["soi", "--object", "coffee_box", "--perimeter", bad])
        assert info.value.code == 2
        assert "argument --perimeter" in capsys.readouterr().err
    assert main(["soi", "--object", "coffee_box", "--lambda1", "0"]) == 1
    assert "lambda1" in capsys.readouterr().err


def test_bad_mesh_scale_and_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from soibag.cli import main

    path = tmp_path / "tin.stl"
    trimesh.creation.cylinder(radius=40.0, height=100.0).export(path)
    assert main(["soi", "--mesh", str(path), "--scale", "0"]) == 1
    assert "scale" in capsys.readouterr().err
    junk = tmp_path / "junk.stl"
    junk.write_text("not a mesh")
    assert main(["soi", "--mesh", str(junk)]) == 1
    err = capsys.readouterr().err
    assert "could not be read" in err or "no triangle mesh" in err


def test_kernel_registry_is_read_only() -> None:
    import importlib

    import pytest

    from soibag.benchmarks import KERNELS, run_kernel

    with pytest.raises(TypeError):
        KERNELS["x"] = "y"  # type: ignore[index]
    for module in KERNELS.values():
        assert callable(importlib.import_module(module).run)
    with pytest.raises(ValueError, match="unknown kernel"):
        run_kernel("nope")


def test_verbose_after_a_subcommand() -> None:
    from soibag.cli import _parser

    assert _parser().parse_args(["soi", "-v"]).verbose is True
    assert _parser().parse_args(["-v", "soi"]).verbose is True
    assert _parser().parse_args(["soi"]).verbose is False
    assert _parser().parse_args(["bench", "kernels", "-v"]).verbose is True
    assert _parser().parse_args(["bench", "-v", "kernels"]).verbose is True
    out = run("soi", "--object", "coffee_box", "-v")
    assert out.returncode == 0, out.stderr
    out = run("bench", "kernels", "--only", "bagging_soi", "--quick", "-v")
    assert out.returncode == 0, out.stderr


def test_help_has_no_rst_markup() -> None:
    helps = (("--help",), ("demo", "--help"), ("soi", "--help"), ("bench", "kernels", "--help"))
    for args in helps:
        out = run(*args)
        assert out.returncode == 0
        assert "``" not in out.stdout and ":func:" not in out.stdout, args


def test_infeasible_object_keeps_the_table_columns() -> None:
    out = run("soi", "--object", "coffee_box", "--perimeter", "0.2")
    assert out.returncode == 1
    row = next(line for line in out.stdout.splitlines() if line.startswith("| coffee_box"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "infeasible" and cells[-1] == "-"  # no error text in the time column
    assert "C1 cannot be met" in out.stdout.split(row)[1]  # the reason, below the table


def test_demo_says_which_lambda_set() -> None:
    out = run("soi", "--object", "coffee_box")
    assert "Sec. V-C" in out.stdout.splitlines()[0]


def _phase_runs(stdout: str) -> list[tuple[str, int]]:
    """The demo's ``phases`` line, parsed: (phase, steps) in order."""
    line = next(ln for ln in stdout.splitlines() if ln.startswith("  phases "))
    runs = [r.rsplit(" ", 1) for r in line.removeprefix("  phases ").strip().split(" → ")]
    return [(name, int(n)) for name, n in runs]


def test_demo_runs_the_closed_loop(tmp_path: Path) -> None:
    """`soibag demo` bags the coffee box on the simulator, records and plots the run."""
    rec = tmp_path / "run.jsonl"
    png = tmp_path / "run.png"
    out = run("demo", "--seed", "0", "--record", str(rec), "--plot", str(png))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "SUCCESS: bagged" in out.stdout
    for stage in ("perception", "tracking", "control", "cycle", "probe", "plan"):
        assert stage in out.stdout
    assert png.stat().st_size > 10_000
    from soibag.loop import Phase
    from soibag.pipeline import RunRecorder

    report = RunRecorder.replay(rec)
    assert report.success
    # after the verdict: the phases the run went through, run-length encoded, in order
    lines = out.stdout.splitlines()
    at = next(i for i, ln in enumerate(lines) if ln.startswith("  verdict "))
    assert lines[at + 1].startswith("  phases ")
    runs = _phase_runs(out.stdout)
    expanded = [Phase(name) for name, n in runs for _ in range(n)]
    assert tuple(expanded) == report.phases
    assert all(a != b for (a, _), (b, _) in itertools.pairwise(runs))  # maximal runs
    # the MPC: our supervisor's phases only (the goal may be judged bagged on the step
    # that reaches it, which then records no at_goal step)
    assert runs[0][0] == "follow_path"
    assert {name for name, _ in runs} <= {"follow_path", "hold_gate", "place", "at_goal"}
    m = re.search(r"SUCCESS: bagged after (\d+) steps", out.stdout)
    assert m is not None
    assert sum(n for _, n in runs) == int(m.group(1)) == report.steps


def test_demo_failure_exit_status_and_errors() -> None:
    out = run("demo", "--max-steps", "3")
    assert out.returncode == 1
    # the failure line names the outcome and the reason
    final = out.stdout.splitlines()[-1]
    assert final.startswith("FAILED (out_of_steps): out of steps (3 sent); the last tracked rim:")
    assert final.endswith("re-plans)") and "after 3 steps" in final
    assert _phase_runs(out.stdout) == [("follow_path", 3)]
    out = run("demo", "--object", "anvil")
    assert out.returncode == 2 and "unknown object" in out.stderr


def test_replay_reads_either_format_and_names_a_cut(tmp_path: Path) -> None:
    """`soibag replay RUN`: the report of a JSON-lines or MCAP record; a cut or foreign
    file is a plain message, not a traceback."""
    pytest.importorskip("mcap_ros2")
    import numpy as np

    from soibag.loop import RunRecorder
    from soibag.objects import catalogue

    box = catalogue()["coffee_box"]
    t = 2 * np.pi * np.arange(32) / 32
    rim = np.column_stack([0.12 * np.cos(t), 0.08 * np.sin(t), np.full(32, 0.46)])  # around it
    records = [
        {"type": "start", "object": box.name, "perimeter": 0.68, "n_x": 32, "gamma": 0.05,
         "controller": "mpc", "bottom_vertices": box.bottom_vertices(), "penetration_tol": 0.005,
         "max_stretch": 0.1, "enclose_margin": 0.003},
        {"type": "step", "phase": "at_goal", "estimate": rim, "error": 0.01, "command": [0.0] * 12,
         "poses": [0.0] * 12, "penetration": 0.0, "stretch": 0.0,
         "timings": dict.fromkeys(("capture", "perception", "tracking", "jacobian", "control",
                                   "arm"), 0.001)},
        {"type": "final", "estimate": rim, "penetration": 0.0, "stretch": 0.0},
        {"type": "end", "outcome": "bagged", "fault": None, "setup_s": {}, "n_replans": 0,
         "time_s": 1.0},
    ]  # fmt: skip
    outputs = []
    for name in ("run.jsonl", "run.mcap"):
        with RunRecorder(tmp_path / name) as rec:
            for r in records:
                rec.write(r)
        out = run("replay", str(tmp_path / name))
        assert out.returncode == 0 and out.stderr == "", out.stderr
        assert out.stdout.splitlines()[0] == f"replayed {tmp_path / name}: mpc, 1 steps"
        assert "SUCCESS: bagged after 1 steps" in out.stdout
        outputs.append(out.stdout.split("\n", 1)[1])
    assert outputs[0] == outputs[1]  # the same report from either format
    from mcap.reader import make_reader

    with (tmp_path / "run.mcap").open("rb") as fh:
        third = make_reader(fh).get_summary().chunk_indexes[2]  # the final record's chunk
    data = (tmp_path / "run.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: third.chunk_start_offset + 20])
    out = run("replay", str(tmp_path / "cut.mcap"))
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert "warning:" in out.stderr and "read the 2 records before the cut" in out.stderr
    assert "FAILED (interrupted)" in out.stdout
    (tmp_path / "notes.mcap").write_text("not a run")
    out = run("replay", str(tmp_path / "notes.mcap"))
    assert out.returncode == 2 and "not an MCAP file" in out.stderr and out.stdout == ""


def test_demo_refuses_an_mcap_record_without_the_extra(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from soibag.cli import main

    monkeypatch.setitem(sys.modules, "mcap.writer", None)  # as if not installed
    assert main(["demo", "--record", str(tmp_path / "run.mcap")]) == 2
    err = capsys.readouterr().err
    assert 'pip install "soibag[mcap]"' in err and not (tmp_path / "run.mcap").exists()


def test_demo_phase_runs() -> None:
    from soibag.cli import _phase_runs as encode
    from soibag.loop import Phase

    f, h, a = Phase.FOLLOW_PATH, Phase.HOLD_GATE, Phase.AT_GOAL
    assert encode([f] * 31 + [h] * 5 + [f] * 4 + [a] * 2) == (
        "follow_path 31 → hold_gate 5 → follow_path 4 → at_goal 2"
    )
    assert encode([Phase.SERVO_PRE_BAGGING]) == "servo_pre_bagging 1"
    assert encode([]) == "none (no command was sent)"


def test_bench_table2_writes_trials_table_and_figure(tmp_path: Path) -> None:
    out = tmp_path / "t2"
    res = run(
        "bench",
        "table2",
        "--trials",
        "1",
        "--objects",
        "grapefruit",
        "--planners",
        "cbirrt",
        "--controllers",
        "mpc",
        "--out",
        str(out),
    )
    assert res.returncode == 0, res.stderr
    assert "### grapefruit" in res.stdout and "| Ours (CBiRRT + MPC) | 1/1" in res.stdout
    assert "beyond the paper" not in res.stdout  # --objects leaves the extra scenes out
    trials = sorted(p.name for p in (out / "trials").iterdir())
    assert trials == ["manipulation-grapefruit-mpc-0.json", "planning-grapefruit-cbirrt-0.json"]
    assert (out / "table2.md").read_text() in res.stdout
    assert (out / "table2.png").stat().st_size > 10_000
    assert '"trials"' in (out / "table2.json").read_text()


def test_bench_table2_bad_input() -> None:
    res = run("bench", "table2", "--trials", "0")
    assert res.returncode == 2 and "nothing to run" in res.stderr
    res = run("bench", "table2", "--trials", "1", "--objects", "banana")
    assert res.returncode == 1 and "unknown object" in res.stderr and "coffee_box" in res.stderr
    res = run("bench", "table2", "--trials", "1", "--planners", "rrt_star")
    assert res.returncode == 1 and "unknown planner" in res.stderr
    res = run("bench", "table2", "--trials", "1", "--controllers", "pid")
    assert res.returncode == 1 and "unknown controller" in res.stderr
    res = run("bench", "table2", "--trials", "1", "--out", "/proc/soibag-out")
    assert res.returncode == 1 and "cannot write to --out" in res.stderr
    res = run("bench", "table2", "--workers", "0")
    assert res.returncode == 2 and "--workers" in res.stderr


def test_bench_table2_keeps_finished_trials_when_a_worker_dies(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import concurrent.futures

    from soibag.cli import main

    class DyingPool(concurrent.futures.Executor):
        def __init__(self, max_workers: int) -> None:
            self.alive = 1

        def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def, override]
            fut: concurrent.futures.Future[object] = concurrent.futures.Future()
            if self.alive:
                self.alive -= 1
                fut.set_result(fn(*args, **kwargs))
            else:
                fut.set_exception(concurrent.futures.process.BrokenProcessPool("killed"))
            return fut

    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", DyingPool)
    out = tmp_path / "t2"
    status = main(
        [
            "bench",
            "table2",
            "--trials",
            "2",
            "0",
            "--objects",
            "grapefruit",
            "--planners",
            "cbirrt",
            "--workers",
            "2",
            "--out",
            str(out),
        ]
    )
    err = capsys.readouterr().err
    assert status == 1 and "worker process died" in err and "1 finished trials" in err
    assert [p.name for p in (out / "trials").iterdir()] == ["planning-grapefruit-cbirrt-0.json"]


# ---------------------------------------------------------------- the first hour (issue 20)


def test_soi_refuses_lengths_no_bag_has(capsys: pytest.CaptureFixture[str]) -> None:
    """`soibag soi --perimeter 680` (millimetres) is a usage error naming the flag and the
    plausible range, not a 123 m ellipse with exit status 0."""
    out = run("soi", "--perimeter", "680")
    assert out.returncode == 2 and out.stdout == ""
    assert "argument --perimeter: 680 m is no bag's rim length" in out.stderr
    assert "expected metres in [0.01, 5]" in out.stderr and "680 mm is 0.68 m" in out.stderr
    from soibag.cli import main

    for flag, value, shown in (("--gamma", "50", "50 mm is 0.05 m"),
                               ("--lambda2", "5", "5 mm is 0.005 m"),
                               ("--perimeter", "0.001", "[0.01, 5]")):  # fmt: skip
        with pytest.raises(SystemExit) as info:
            main(["soi", "--object", "coffee_box", flag, value])
        err = capsys.readouterr().err
        assert info.value.code == 2 and f"argument {flag}: {value} m is no " in err, err
        assert shown in err
    # the bounds themselves are lengths a bag has
    assert main(["soi", "--object", "grapefruit", "--perimeter", "5", "--gamma", "0"]) == 0
    assert "perimeter 5.0 m" in capsys.readouterr().out


def _help(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    """``soibag ARGS --help`` in this process, its lines joined (unwrapped)."""
    from soibag.cli import main

    with pytest.raises(SystemExit) as info:
        main([*args, "--help"])
    assert info.value.code == 0
    return " ".join(capsys.readouterr().out.split())


def test_help_shows_defaults_and_the_object_names(capsys: pytest.CaptureFixture[str]) -> None:
    from soibag.objects import catalogue

    demo = _help(capsys, "demo")
    assert "(default: coffee_box)" in demo and "(default: 300)" in demo
    assert "(default: 0)" in demo and "(default: mpc)" in demo
    assert all(name in demo for name in catalogue())
    # what the demo prints is explained, with the two lines that puzzled a first user
    assert "cycle can be smaller than arm" in demo
    assert "at or below 0 means the rim was never stretched" in demo
    soi = _help(capsys, "soi")
    assert "(default: 0.68)" in soi and "(default: all)" in soi and "water_bottle" in soi
    t2 = _help(capsys, "bench", "table2")
    assert "(default: 10 8)" in t2 and "(default: 1)" in t2
    rob = _help(capsys, "bench", "robustness")
    assert "(default: 8)" in rob and "(default: none,camera,perimeter)" in rob
    for text in (demo, soi, t2, rob):
        assert "(default: None)" not in text and "(default: False)" not in text
        assert "(default " not in text  # one style: no hand-written "(default 8)" left


def test_demo_refuses_bad_seeds_and_objects_before_running(
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = run("demo", "--seed", "-1")
    assert out.returncode == 2 and out.stdout == ""
    assert "--seed must be >= 0, got -1" in out.stderr
    from soibag.cli import main

    assert main(["demo", "--max-steps", "-5"]) == 2
    err = capsys.readouterr()
    assert "--max-steps must be >= 0, got -5" in err.err and err.out == ""
    with pytest.raises(SystemExit) as info:
        main(["demo", "--object", "anvil"])
    err = capsys.readouterr()
    assert info.value.code == 2 and "argument --object: unknown object 'anvil'" in err.err
    assert "grapefruit" in err.err and err.out == ""


def test_demo_header_says_how_the_seeds_are_derived() -> None:
    from soibag.objects import catalogue
    from soibag.scenarios import bagging_start

    out = run("demo", "--seed", "3", "--max-steps", "0")
    line = out.stdout.splitlines()[1]
    bag_seed = bagging_start(catalogue()["coffee_box"], 1003)["rng"]  # independent of the CLI
    assert line == (
        f"  seeds   --seed 3: the start from seed 1003 (1000 + 3), which draws the bag's own "
        f"seed {bag_seed}; camera noise and planner from 3"
    )
    assert "bag seed" not in out.stdout.splitlines()[0]  # no second, unexplained seed


def test_demo_into_a_closed_pipe_exits_quietly() -> None:
    """`soibag demo | head`: no BrokenPipeError traceback once the reader has gone."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "soibag", "demo", "--max-steps", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader is gone before the first line is written
    err = proc.stderr.read()
    assert proc.wait(timeout=300) == 141, err  # as a command ended by SIGPIPE
    assert err == "", err  # no traceback, no "Exception ignored ... BrokenPipeError"


def _without(module: str, *args: str) -> subprocess.CompletedProcess[str]:
    """The CLI in a fresh interpreter where ``import module`` fails (the extra missing)."""
    code = (
        f"import sys; sys.modules[{module!r}] = None\n"
        "from soibag.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          timeout=300, check=False)  # fmt: skip


def test_demo_checks_plot_and_record_before_running(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A missing extra or an unwritable path is refused at once, not after the loop."""
    png = tmp_path / "run.png"
    png.with_suffix(".txt").write_text("a file, not a directory")
    out = _without("matplotlib", "demo", "--plot", str(png))
    assert out.returncode == 2 and out.stdout == ""  # nothing ran
    assert "--plot needs matplotlib, which is not installed: pip install -e '.[plot]'" in (
        out.stderr
    )
    assert "Traceback" not in out.stderr and not png.exists()
    from soibag.cli import main

    for args, message in (
        (["--plot", str(tmp_path / "run.xyz")], "matplotlib cannot write .xyz; use one of"),
        (["--plot", str(tmp_path / "no" / "run.png")], "no such directory"),
        (["--record", str(tmp_path)], f"--record {tmp_path}: is a directory"),
        (["--record", str(png.with_suffix(".txt") / "run.jsonl")], "is not a directory"),
    ):
        assert main(["demo", *args]) == 2
        err = capsys.readouterr()
        assert message in err.err and err.out == "", (args, err)


def test_bench_outputs_are_checked_before_running(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from soibag.cli import main

    for suite in ("population", "robustness", "obstacles"):
        assert main(["bench", suite, "--out", str(tmp_path)]) == 2
        err = capsys.readouterr()
        assert f"--out {tmp_path}: is a directory" in err.err and "[1/" not in err.err, suite
    assert main(["bench", "table2", "--seed", "-1"]) == 2
    assert "--seed must be >= 0, got -1" in capsys.readouterr().err


def test_bench_table2_without_matplotlib_says_so_first_and_writes_no_figure(
    tmp_path: Path,
) -> None:
    out_dir = tmp_path / "t2"
    res = _without("matplotlib", "bench", "table2", "--trials", "1", "0", "--objects",
                   "grapefruit", "--planners", "cbirrt", "--out", str(out_dir))  # fmt: skip
    assert res.returncode == 0, res.stderr
    first, *_ = res.stderr.splitlines()
    assert "matplotlib is not installed (pip install -e '.[plot]')" in first
    assert "without a figure" in first
    assert "[1/1] planning grapefruit cbirrt 0: ok" in res.stderr  # not a tty: plain lines
    assert res.stdout.splitlines()[-1] == (
        f"wrote {out_dir / 'table2.md'}, table2.json and 1 trials"
    )
    assert (out_dir / "table2.json").exists() and not (out_dir / "table2.png").exists()


def _on_a_terminal(*args: str, without: str | None = None) -> str:
    """The CLI's stderr when it is a terminal (a pseudo-terminal), stdout discarded."""
    pty = pytest.importorskip("pty")
    import os

    block = f"import sys; sys.modules[{without!r}] = None\n" if without else ""
    code = block + "from soibag.cli import main\nimport sys\nsys.exit(main(sys.argv[1:]))\n"
    import fcntl
    import struct
    import termios

    master, slave = pty.openpty()
    # a terminal of 24 x 100 characters (a new one has 0 columns: tqdm would draw nothing)
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    proc = subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.DEVNULL,
                            stderr=slave)  # fmt: skip
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:  # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    assert proc.wait(timeout=300) == 0
    return b"".join(chunks).decode(errors="replace")


def test_bench_table2_progress_without_tqdm_is_plain_lines() -> None:
    """On a terminal: tqdm's bar with the bench extra, one line per trial without it
    (not 30 s of silence)."""
    args = ("bench", "table2", "--trials", "2", "0", "--objects", "grapefruit",
            "--planners", "cbirrt")  # fmt: skip
    plain = _on_a_terminal(*args, without="tqdm")
    assert "[1/2] planning grapefruit cbirrt " in plain
    assert "[2/2] planning grapefruit cbirrt " in plain
    pytest.importorskip("tqdm")
    bar = _on_a_terminal(*args)
    assert "[1/2]" not in bar and "trial" in bar  # tqdm's bar, its unit
