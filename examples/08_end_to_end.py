"""End to end: an object mesh → bagging SOI → RGB-D estimate → plan → closed loop → figures.

Every stage of the paper's pipeline on one object, with the simulator standing in for the
robot and the camera:

1. the object (a catalogue mesh, or ``--mesh FILE [--scale 1e-3]`` for your own) and its
   bagging SOI ``x†, x*`` (Sec. IV-B, the experiments' bounds);
2. a hard start of the simulated bag (``bagging_start``) and its first RGB-D frame: the
   rim cloud, the SPR estimate and the stable projection (Sec. IV-A, Fig. 7);
3. ``run_bagging``: the plan from the tracked rim (Sec. IV-C), the Jacobian probe and the
   MPC loop (Sec. IV-D) until the rim is around the object, recorded step by step;
4. the record replayed (``RunRecorder.replay`` gives the same report) and the figures.

Prints one line per stage and writes ``1_bagging_soi.png``, ``2_estimate.png``,
``3_plan.png``, ``4_run.png`` and ``run.jsonl`` into ``--out``.

Run: ``python examples/08_end_to_end.py [--out DIR] [--object NAME | --mesh FILE]
[--seed N]`` (default: a new temporary folder, the canned pineapple, bag 0); headless,
about fifteen seconds.  Exits 1 when the bag was not bagged.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from soibag.ellipse_fit import LAMBDAS_EXPERIMENT, bagging_soi
from soibag.loop import BaggingTask, GuardConfig, LoopConfig, RunRecorder, run_bagging
from soibag.objects import catalogue, load_object
from soibag.perception import rim_cloud
from soibag.plot import plot_bagging_run, plot_bagging_sois, plot_estimate, plot_plan
from soibag.scenarios import bagging_start
from soibag.scene import Scene
from soibag.sim import BagRimSim, SimDepthCamera
from soibag.spr_gmm import SPRTracker

PERIMETER = 0.68  # the bag's nominal rim length ω, m
N_X = 32


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    p.add_argument("--out", type=Path, help="folder for the figures and the record")
    p.add_argument("--object", default="canned_pineapple", help="catalogue object")
    p.add_argument("--mesh", type=Path, help="a mesh file to bag instead (any trimesh format)")
    p.add_argument("--scale", type=float, default=1.0, help="scale of --mesh (1e-3 for mm)")
    p.add_argument("--seed", type=int, default=0, help="bag k (start and bag from 1000 + k)")
    return p.parse_args(argv)


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    out: Path = args.out or Path(tempfile.mkdtemp(prefix="soibag-"))
    out.mkdir(parents=True, exist_ok=True)

    # 1. the object and its bagging SOI
    obj = (load_object(args.mesh, scale=args.scale) if args.mesh
           else catalogue()[args.object])
    soi = bagging_soi(obj.bottom_vertices(), PERIMETER, N_X, **LAMBDAS_EXPERIMENT._asdict())
    print(f"1. {obj.name}: bagging SOI a={soi.ellipse.a:.3f} m b={soi.ellipse.b:.3f} m, "
          f"c1={soi.c1:.3f}, {soi.time_s * 1e3:.1f} ms")
    plot_bagging_sois([(obj, soi)], ncols=1).savefig(out / "1_bagging_soi.png", dpi=110)

    # 2. the simulated bag at a hard start, and its first frame
    start = bagging_start(obj, 1000 + args.seed)
    sim = BagRimSim(PERIMETER, **start)
    camera = SimDepthCamera(sim, rng=args.seed)
    cloud = rim_cloud(camera.capture())
    est = SPRTracker(N_X, perimeter=PERIMETER).update(cloud)
    offset = float(np.hypot(*(start["center"][:2] - obj.centroid[:2])))
    print(f"2. first frame: {len(cloud)} rim points, {N_X} nodes "
          f"(sigma2 {est.sigma2:.1e} m²); the rim {offset * 100:.1f} cm off-centre")
    plot_estimate(cloud, est.nodes, PERIMETER).savefig(out / "2_estimate.png", dpi=110)

    # 3. the closed loop, recorded
    task = BaggingTask(obj, PERIMETER, n_x=N_X)
    with RunRecorder(out / "run.jsonl") as recorder:
        config = LoopConfig(guards=GuardConfig(held_points=sim.held_offsets()))
        report = run_bagging(sim, camera, task, config=config, rng=args.seed, recorder=recorder)
    plan = report.plan
    if plan is not None:
        print(f"3. plan: {len(plan.waypoints)} waypoints in {plan.time_s:.2f} s; loop: "
              f"{report.steps} steps, {report.reason}, final error "
              f"{report.final_error * 100:.1f} cm")
        plot_plan(plan, Scene(obj), title=f"{obj.name}: the plan from the tracked rim"
                  ).savefig(out / "3_plan.png", dpi=110)
    else:
        print(f"3. no plan: {report.reason}")

    # 4. the record replays to the same report
    replayed = RunRecorder.replay(out / "run.jsonl")
    same = replayed.success == report.success and replayed.steps == report.steps
    print(f"4. replayed {out / 'run.jsonl'}: same verdict and steps: {same}")
    plot_bagging_run(report, obj).savefig(out / "4_run.png", dpi=110)
    print(f"{'SUCCESS' if report.success else 'FAILED'}: figures in {out}")
    return 0 if report.success else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
