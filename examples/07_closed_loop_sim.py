"""Stage 4, the closed loop on the simulator (Sec. IV-D): perceive, track, plan, servo (Fig. 14).

``run_bagging`` drives the built-in bag simulator (``BagRimSim``, a ``DualArm``) through
its camera (``SimDepthCamera``, a ``DepthCamera``) from a hard start
(``soibag.scenarios.bagging_start``: the rim 5–8 cm off the object's axis, the grasps only
13–18 cm apart, 12–18 cm below the object, and a bag drawn from the simulator's
population; bag ``k`` is the one of ``soibag demo --seed k``): first frame → bagging SOI
and plan, a Jacobian probe, then one command per frame until the rim is around the
object.  The MPC runs under our supervisor, along the plan ``G`` through its phases
(``soibag.loop.Phase``); ``--controller ibvs`` or ``ssvs`` runs a baseline under theirs, a
static ``x†`` then a static ``x*`` with no plan.  The loop talks to the simulator only
through ``poses()``, ``step(u)``, ``stop()`` and ``capture()``; success is judged from the
tracked rim, the same test for every controller.

Prints the report (success, outcome, reason, steps, the phases, final error, per-stage
median times) and writes ``fig14_bagging_run.png`` (rim snapshots over the run, the plan
and the per-step error, like the paper's Fig. 14) and ``run.jsonl`` (every step,
``RunRecorder``; replay it with ``RunRecorder.replay``).

Run: ``python examples/07_closed_loop_sim.py [--out DIR] [--object NAME] [--seed N]
[--controller mpc|ibvs|ssvs]`` (default: a new temporary folder, the coffee box, seed 0,
the MPC); headless, about ten seconds.  Exits 1 when the bag was not bagged (not every
random bag is: the report says why).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from soibag.loop import BaggingTask, GuardConfig, LoopConfig, RunRecorder, run_bagging
from soibag.objects import catalogue
from soibag.plot import plot_bagging_run
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim, SimDepthCamera

PERIMETER = 0.68  # the bag's nominal rim length ω, m


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    p.add_argument("--out", type=Path, help="folder for the figure and the record")
    p.add_argument("--object", default="coffee_box", help="catalogue object")
    p.add_argument("--seed", type=int, default=0, help="bag k (start and bag from 1000 + k)")
    p.add_argument("--controller", default="mpc", help="mpc, ibvs, ssvs or a registered name")
    p.add_argument("--max-steps", type=int, default=300, help="control periods allowed")
    return p.parse_args(argv)


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    out: Path = args.out or Path(tempfile.mkdtemp(prefix="soibag-"))
    out.mkdir(parents=True, exist_ok=True)
    obj = catalogue()[args.object]
    start = bagging_start(obj, 1000 + args.seed)  # bag k of `soibag demo --seed k`
    print(
        f"{obj.name}: start {start['center'].round(3).tolist()} m, "
        f"grasps {start['separation']:.3f} m apart; controller {args.controller}"
    )
    sim = BagRimSim(PERIMETER, **start)
    camera = SimDepthCamera(sim, rng=args.seed)
    task = BaggingTask(obj, PERIMETER)
    with RunRecorder(out / "run.jsonl") as recorder:
        # the grippers' geometry: the rim nodes each one clamps, in its tool frame
        config = LoopConfig(guards=GuardConfig(held_points=sim.held_offsets()))
        report = run_bagging(
            sim,
            camera,
            task,
            controller=args.controller,
            config=config,
            max_steps=args.max_steps,
            rng=args.seed,
            recorder=recorder,
        )
    print(report)
    print(
        f"success={report.success}, outcome {report.outcome.value} ({report.reason}); "
        f"{report.steps} steps, final error {report.final_error * 100:.1f} cm, "
        f"{report.n_replans} re-plans"
    )
    phases = [p.value for p in report.phases]
    print("phases:", ", ".join(f"{name} {phases.count(name)}" for name in dict.fromkeys(phases)))
    stages = ", ".join(f"{k} {v * 1e3:.1f}" for k, v in report.timings.items())
    print(f"median per step (ms): {stages}")
    path = out / "fig14_bagging_run.png"
    plot_bagging_run(report, obj).savefig(path, dpi=110)
    print(f"wrote {path} and {out / 'run.jsonl'}")
    return 0 if report.success else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
