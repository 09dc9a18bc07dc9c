"""Drive two Dobot CR5 arms through the soibag driver — by default two fake controllers.

Part 1, an open-loop motion.  Starts two :class:`~soibag.hardware.cr5_server.FakeCR5Server`
on 127.0.0.1 (unless ``--left``/``--right`` name real controllers), connects a
:class:`~soibag.hardware.cr5.CR5Client` to each, enables them, wraps them in a
:class:`~soibag.hardware.cr5.DualCR5` and sends a short motion of pose increments (eq4)
through the safety layer: both grasps rise, then move apart, then come back.  It prints
the measured pose vector before and after and what the controllers received.

Part 2, the closed bagging loop against fake controllers (skipped for real robots and with
``--no-bagging``).  A fake CR5 holds no bag, so the bag is simulated: ``run_bagging``
drives a *twin* ``DualArm`` whose ``step(u)`` sends each command to both fake CR5s (over
TCP, through ``DualCR5`` and its ``SafetyLimits``) and to ``BagRimSim``, whose
``SimDepthCamera`` closes the loop; ``poses()`` are the fake controllers' *measured*
poses (their real-time feedback), so the loop's Jacobian updates see what the
controllers report, not the simulator.  It prints the run's report and the ServoP counts,
and writes ``fig14_bagging_cr5.png`` (``plot_bagging_run``) into ``--out``.  On real
robots use ``run_bagging(DualCR5(...), RealSenseCamera(...), task)`` directly; this
script does not run the loop on real arms.

Run: ``python examples/05_fake_cr5.py [--out DIR]`` (fake controllers, about ten seconds,
headless; default ``--out``: a new temporary folder).
Real robots, part 1 only (the arms MOVE; keep the e-stop at hand, the controllers in TCP
mode)::

    python examples/05_fake_cr5.py --left 192.168.5.1 --right 192.168.5.2 \\
        --base-left 0 -0.4 0 --base-right 0 0.4 0 --dialect v4 --yes
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from soibag.frames import Frame
from soibag.hardware.cr5 import CR5Client, DualCR5
from soibag.hardware.cr5_server import FakeCR5Server
from soibag.hardware.safety import SafetyLimits
from soibag.loop import BaggingTask, GuardConfig, LoopConfig, run_bagging
from soibag.objects import catalogue
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim, SimDepthCamera


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--left", metavar="HOST", help="left controller (default: a fake one)")
    p.add_argument("--right", metavar="HOST", help="right controller (default: a fake one)")
    p.add_argument("--dialect", choices=("v4", "v3"), default="v4")
    p.add_argument("--base-left", nargs=3, type=float, default=(0.0, -0.25, 0.0), metavar="M")
    p.add_argument("--base-right", nargs=3, type=float, default=(0.0, 0.25, 0.0), metavar="M")
    p.add_argument("--period", type=float, default=0.03, help="control period, s")
    p.add_argument("--steps", type=int, default=30, help="steps per motion segment")
    p.add_argument("--yes", action="store_true", help="confirm that real arms may move")
    p.add_argument("--no-bagging", action="store_true", help="skip part 2, the bagging loop")
    p.add_argument("--out", type=Path, help="folder for the figure (default: a temp folder)")
    p.add_argument("--seed", type=int, default=0, help="bag k of part 2 (as soibag demo)")
    return p.parse_args(argv)


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    real = args.left is not None or args.right is not None
    if real and not (args.left and args.right):
        print("give both --left and --right for real robots", file=sys.stderr)
        return 2
    if real and not args.yes:
        print("real controllers named: add --yes to let the arms move", file=sys.stderr)
        return 2
    limits = SafetyLimits(
        max_translation_step=0.002,  # 2 mm per 30 ms period: about 7 cm/s
        max_rotation_step=0.01,
        workspace_min=(-0.2, -0.7, 0.1),
        workspace_max=(0.9, 0.7, 0.8),
        max_grasp_distance=0.7,
    )
    with contextlib.ExitStack() as stack:
        if real:
            hosts = [(args.left, {}), (args.right, {})]
        else:
            servers = [stack.enter_context(FakeCR5Server(dialect=args.dialect)) for _ in range(2)]
            hosts = [
                (
                    "127.0.0.1",
                    {
                        "dashboard_port": s.dashboard_port,
                        "feedback_port": s.feedback_port,
                        "motion_port": s.motion_port or 30003,
                    },
                )
                for s in servers
            ]
        clients = [
            stack.enter_context(CR5Client(host, dialect=args.dialect, **ports))  # type: ignore[arg-type]
            for host, ports in hosts
        ]
        for c in clients:
            ids = c.recover()  # clear any alarm and enable
            if ids:
                print(f"cleared alarms {ids} on {c.host}")
        driver = stack.enter_context(
            DualCR5(
                clients[0],
                clients[1],
                T_world_left=Frame(np.eye(3), np.array(args.base_left)),
                T_world_right=Frame(np.eye(3), np.array(args.base_right)),
                limits=limits,
                period=args.period,
            )
        )
        r0 = driver.poses()
        print("start  r =", np.array2string(r0, precision=4, suppress_small=True))
        up = np.r_[0, 0, 0.002, 0, 0, 0, 0, 0, 0.002, 0, 0, 0]
        apart = np.r_[0, -0.001, 0, 0, 0, 0, 0, 0.001, 0, 0, 0, 0]
        t0 = time.monotonic()
        for u in (up, apart, -apart, -up):
            for _ in range(args.steps):
                driver.step(u)
        elapsed = time.monotonic() - t0
        time.sleep(0.1)  # let the last ServoP finish: Stop() halts wherever the arm is
        r1 = driver.poses()
        driver.stop()
        print("end    r =", np.array2string(r1, precision=4, suppress_small=True))
        print(f"{4 * args.steps} steps in {elapsed:.2f} s (period {args.period} s)")
        err = float(np.max(np.abs(r1[[0, 1, 2, 6, 7, 8]] - r0[[0, 1, 2, 6, 7, 8]])))
        print(f"back at the start within {err * 1000:.3f} mm")
        if not real:
            for side, s in zip(("left", "right"), servers, strict=True):
                motion = s.motion_commands()
                print(f"{side} controller: {len(motion)} ServoP, {len(s.commands())} commands")
    if real or args.no_bagging:
        return 0
    return bagging_on_fakes(args)


class TwinArm:
    """A ``DualArm``: commands go to the CR5 driver and to the simulated bag alike.

    ``poses()`` are the driver's (the controllers' measured poses); the bag simulator
    follows the same increments, so its camera sees the rim the arms would hold.  A
    ``ServoP`` takes one period to execute, so ``step`` returns once the controllers'
    feedback reports the pose the simulator is at (or after ``settle`` seconds): the loop
    then measures the motion it commanded, as with a camera frame taken after the move.
    """

    settle = 0.25

    def __init__(self, driver: DualCR5, sim: BagRimSim) -> None:
        self.driver, self.sim = driver, sim

    def poses(self) -> np.ndarray:
        return self.driver.poses()

    def step(self, u: Any) -> None:
        self.driver.step(u)
        self.sim.step(u)
        deadline = time.monotonic() + self.settle
        while time.monotonic() < deadline:
            if float(np.abs(self.driver.poses() - self.sim.poses()).max()) < 1e-4:
                break
            time.sleep(0.002)

    def stop(self) -> None:
        self.driver.stop()
        self.sim.stop()


def bagging_on_fakes(args: argparse.Namespace) -> int:
    """Part 2: run_bagging through two fake CR5s and a simulated bag."""
    out: Path = args.out or Path(tempfile.mkdtemp(prefix="soibag-"))
    out.mkdir(parents=True, exist_ok=True)
    obj = catalogue()["coffee_box"]
    sim = BagRimSim(**bagging_start(obj, 1000 + args.seed))
    r0 = sim.poses()
    bases = [np.array(args.base_left), np.array(args.base_right)]
    # each fake arm starts where the simulator holds its grasp (in its base frame)
    starts = [
        Frame(Rotation.from_rotvec(r0[6 * i + 3 : 6 * i + 6]).as_matrix(),
              r0[6 * i : 6 * i + 3] - b)
        for i, b in enumerate(bases)
    ]
    # the loop saturates to 1 cm / 0.05 rad per step itself; the driver's limits are the
    # hardware's outer guard, so they must not clip what the simulator executes
    limits = SafetyLimits(max_translation_step=0.011, max_rotation_step=0.055,
                          workspace_min=(-0.6, -0.7, 0.05), workspace_max=(0.6, 0.7, 0.9),
                          max_grasp_distance=0.4)
    with contextlib.ExitStack() as stack:
        servers = [stack.enter_context(FakeCR5Server(dialect=args.dialect, initial_pose=f))
                   for f in starts]
        clients = [
            stack.enter_context(CR5Client("127.0.0.1", dialect=args.dialect,
                                          dashboard_port=s.dashboard_port,
                                          feedback_port=s.feedback_port,
                                          motion_port=s.motion_port or 30003))
            for s in servers
        ]
        for c in clients:
            c.recover()
        driver = stack.enter_context(
            DualCR5(clients[0], clients[1],
                    T_world_left=Frame(np.eye(3), bases[0]),
                    T_world_right=Frame(np.eye(3), bases[1]),
                    limits=limits, period=args.period))
        gap = float(np.abs(driver.poses() - r0).max())
        print(f"bagging {obj.name} through two fake CR5s and a simulated bag "
              f"(arms at the simulator's grasps within {gap * 1e3:.3f} mm)")
        report = run_bagging(TwinArm(driver, sim), SimDepthCamera(sim, rng=args.seed),
                             BaggingTask(obj, 0.68), rng=args.seed,
                             config=LoopConfig(guards=GuardConfig(held_points=sim.held_offsets())))
        print(report)
        drift = float(np.abs(driver.poses() - sim.poses()).max())
        print(f"{'SUCCESS' if report.success else 'FAILED'}: {report.reason} after "
              f"{report.steps} steps ({report.time_s:.1f} s); controllers and simulator "
              f"agree within {drift * 1e3:.2f} mm")
        for side, s in zip(("left", "right"), servers, strict=True):
            print(f"{side} controller: {len(s.motion_commands())} ServoP during the run")
    from soibag.plot import plot_bagging_run

    path = out / "fig14_bagging_cr5.png"
    plot_bagging_run(report, obj).savefig(path, dpi=110)
    print(f"wrote {path}")
    return 0 if report.success else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
