"""Benchmark of :meth:`soibag.mpc.ShapeMPC.solve`: the fast backend against the cvxpy reference.

Two problem sets.  The problems the closed loop itself solves, recorded from simulator
runs (:func:`recorded_loop_problems`): the loop's targets run well ahead of the command
bound, so about a third of the command entries sit at a bound.  And a sequence from a
linear plant (:func:`closed_loop_problems`): a rim of ``n_x = 30`` keypoints (an ellipse
of perimeter 0.68 m, the paper's ω, with a little sag) held at two opposite keypoints, a
*realistic* Jacobian — each keypoint follows the nearer gripper with a weight that decays
along the rim, translating with it and rotating about it (``δx_i = w_i (δp − (x_i − p) ×
δφ)``) plus 10 % noise — and targets ``G_{t+1} … G_{t+h}`` (h = 10) taken from a path that
moves, reshapes and raises the rim by 1 cm per waypoint, faster than the 5 mm / 0.05 rad
command bound lets it follow, so the bounds are active.  A closed loop on the linear
plant ``x_{t+1} = x_t + J u_t`` (with a Jacobian estimate that drifts a little every
step) generates the sequence, so each solve warm-starts from the previous one as it
would on the robot.

Both backends solve the same sequence in the same order: the fast one warm-started, the
reference built once (cvxpy Parameters, DPP) and re-solved by Clarabel with its default
settings.  Reported: both median times, the ratio, the largest ``|Δu|`` over the
horizon, the largest relative cost difference (eq44 evaluated the same way for both),
the fraction of the command entries at a bound, and the fast solver's iterations.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._validate import as_rng, check_int
from soibag.benchmarks.report import format_table
from soibag.control import MPCSolution, target_window
from soibag.mpc import MPCConfig, ShapeMPC, mpc_cost

__all__ = [
    "MPCProblem",
    "closed_loop_problems",
    "realistic_jacobian",
    "recorded_loop_problems",
    "run",
]

FloatArray = NDArray[np.float64]

#: The paper's rim perimeter ω (Sec. V), metres.
PERIMETER = 0.68


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def realistic_jacobian(
    x: FloatArray, grasp: tuple[int, int], rng: np.random.Generator | int | None = None
) -> FloatArray:
    """A deformation Jacobian of the kind a bag rim held at two keypoints has.

    Parameters
    ----------
    x : ndarray, shape (n_x, 3)
        The rim, metres.
    grasp : tuple of int
        Indices of the keypoints held by the left and right gripper.
    rng : numpy.random.Generator, int or None, optional
        Noise source.

    Returns
    -------
    ndarray, shape (3 n_x, 12)
        Keypoint ``i`` moves by ``w_i (δp − (x_i − p) × δφ)`` with the gripper it is
        nearer to along the ring (``w = 1`` at the grasp, ``cos²`` decay to 0.1 half-way),
        plus 10 % Gaussian noise of each block's scale.
    """
    gen = as_rng(rng)
    n = x.shape[0]
    J = np.zeros((3 * n, 12))
    for side, g in enumerate(grasp):
        p = x[g]
        for i in range(n):
            d = min((i - g) % n, (g - i) % n) / (n / 2.0)  # 0 at the grasp, 1 opposite
            w = 0.1 + 0.9 * math.cos(0.5 * math.pi * min(d * 1.6, 1.0)) ** 2
            block = np.hstack([np.eye(3), -_skew(x[i] - p)]) * w
            J[3 * i : 3 * i + 3, 6 * side : 6 * side + 6] = block
    scale = np.abs(J).max(axis=0, keepdims=True)
    J += 0.1 * scale * gen.standard_normal(J.shape) * (np.abs(J) > 0)
    return J


def _rim(n_x: int, center: FloatArray, a: float, b: float, sag: float) -> FloatArray:
    t = np.linspace(0.0, 2.0 * np.pi, n_x, endpoint=False)
    return np.column_stack(
        [center[0] + a * np.cos(t), center[1] + b * np.sin(t), center[2] - sag * np.sin(t) ** 2]
    )


@dataclass(frozen=True, eq=False)
class MPCProblem:
    """One MPC solve of the closed-loop sequence.

    Attributes
    ----------
    x : ndarray, shape (n_x, 3)
        The rim, metres.
    J : ndarray, shape (3 n_x, 12)
        The Jacobian estimate.
    targets : ndarray, shape (h, n_x, 3)
        The next waypoints, metres.
    """

    x: FloatArray
    J: FloatArray
    targets: FloatArray


def closed_loop_problems(
    n_x: int = 30,
    horizon: int = 10,
    n_problems: int = 40,
    rng: np.random.Generator | int | None = 0,
    config: MPCConfig | None = None,
) -> list[MPCProblem]:
    """The sequence of MPC problems a closed loop on a linear plant solves.

    Parameters
    ----------
    n_x : int, optional
        Keypoints.
    horizon : int, optional
        ``h``.
    n_problems : int, optional
        Length of the sequence.
    rng : numpy.random.Generator, int or None, optional
        Seed of the rim, path, Jacobian and drift.
    config : MPCConfig, optional
        The controller generating the sequence (``horizon`` overrides its horizon).

    Returns
    -------
    list of MPCProblem
    """
    n_x = check_int(n_x, "n_x", minimum=4)
    horizon = check_int(horizon, "horizon", minimum=1)
    n_problems = check_int(n_problems, "n_problems", minimum=1)
    gen = as_rng(rng)
    r = PERIMETER / (2.0 * np.pi)
    x0 = _rim(n_x, np.zeros(3), 1.15 * r, 0.85 * r, 0.01)
    direction = gen.normal(size=3) * np.array([1.0, 1.0, 0.2])
    direction /= np.linalg.norm(direction)
    goal_center = 0.06 * direction + np.array([0.0, 0.0, 0.12])
    goal = _rim(n_x, goal_center, 0.95 * r, 1.05 * r, 0.0)
    n_way = 1 + int(np.ceil(np.max(np.linalg.norm(goal - x0, axis=1)) / 0.01))
    s = np.linspace(0.0, 1.0, n_way)[:, None, None]
    path = (1.0 - s) * x0[None] + s * goal[None]
    grasp = (0, n_x // 2)
    J_true = realistic_jacobian(x0, grasp, gen)
    cfg = MPCConfig(horizon=horizon) if config is None else config
    ctrl = ShapeMPC(n_x, cfg, horizon=horizon)
    problems: list[MPCProblem] = []
    x = x0.copy()
    J_hat = J_true + 0.05 * np.abs(J_true).max() * gen.standard_normal(J_true.shape)
    for t in range(n_problems):
        index = min(t // 2, n_way - 1)  # the path runs ahead of what the bound allows
        targets = target_window(path, index, horizon)
        problems.append(MPCProblem(x.copy(), J_hat.copy(), targets))
        u = ctrl.solve(x, J_hat, targets).u
        x = x + (J_true @ u).reshape(n_x, 3)
        J_hat = J_hat + 0.002 * np.abs(J_true).max() * gen.standard_normal(J_hat.shape)
    return problems


class _RecordingMPC:
    """A :class:`ShapeMPC` that keeps every problem it is asked to solve."""

    follows_path = True

    def __init__(self, n_x: int, config: MPCConfig) -> None:
        self.mpc = ShapeMPC(n_x, config)
        self.horizon = config.horizon
        self.problems: list[MPCProblem] = []

    def reset(self) -> None:
        self.mpc.reset()

    def solve(self, x: ArrayLike, J: ArrayLike, targets: ArrayLike) -> MPCSolution:
        self.problems.append(
            MPCProblem(np.array(x, dtype=np.float64), np.array(J), np.array(targets))
        )
        return self.mpc.solve(x, J, targets)


def recorded_loop_problems(
    objects: tuple[str, ...] = ("coffee_box", "grapefruit"), config: MPCConfig | None = None
) -> list[MPCProblem]:
    """The MPC problems the closed loop itself solves, recorded from simulator runs.

    Parameters
    ----------
    objects : tuple of str, optional
        Catalogue objects; each is bagged once from the ``closed_loop`` kernel's first
        hard start (``bagging_start(obj, 1000)``, camera and loop seed 0).
    config : MPCConfig, optional
        The loop's MPC (default ``MPCConfig()``).

    Returns
    -------
    list of MPCProblem
        Every solve of every run, in order (``n_x = 32``, the task's default).
    """
    from soibag.loop import BaggingTask, GuardConfig, LoopConfig, run_bagging
    from soibag.objects import catalogue
    from soibag.scenarios import bagging_start
    from soibag.sim import BagRimSim, SimDepthCamera

    cfg = MPCConfig() if config is None else config
    out: list[MPCProblem] = []
    for name in objects:
        obj = catalogue()[name]
        task = BaggingTask(obj, PERIMETER)
        rec = _RecordingMPC(task.n_x, cfg)
        sim = BagRimSim(**bagging_start(obj, 1000))
        loop = LoopConfig(guards=GuardConfig(held_points=sim.held_offsets()))
        run_bagging(sim, SimDepthCamera(sim, rng=0), task, controller=rec, config=loop, rng=0)
        out.extend(rec.problems)
    return out


def run(quick: bool = False) -> str:
    """Time the fast backend and the cvxpy reference on the same closed-loop problems.

    Parameters
    ----------
    quick : bool, optional
        Short sequences, one round (smoke run).

    Returns
    -------
    str
        For each problem set (the linear plant's sequence, and the problems recorded from
        the closed loop on the simulator), a heading line and a Markdown table.

    Notes
    -----
    Each sequence runs ``rounds`` times through each backend, in alternating passes
    (fast, reference, fast, …) so that both see the same drift of the machine's load;
    each is reset at the start of its pass, so the fast backend's warm starts are the
    closed loop's.  Each problem's time is its median over the rounds.  Both the wall
    clock and the CPU time of the calling thread are reported: on a loaded machine the
    wall clock of the reference includes other processes' time slices, which flatters
    the fast backend; the CPU-time ratio is the fair one.
    """
    n_x, h = 30, 10
    cfg = MPCConfig(horizon=h)
    rounds = 1 if quick else 3
    synthetic = closed_loop_problems(n_x, h, 8 if quick else 60, rng=0, config=cfg)
    loop = recorded_loop_problems(("coffee_box",) if quick else ("coffee_box", "grapefruit"))
    if quick:
        loop = loop[:8]
    parts = [
        _compare(
            synthetic, cfg, rounds, f"{len(synthetic)} closed-loop problems on a linear plant"
        ),
        _compare(
            loop,
            MPCConfig(),
            rounds,
            f"{len(loop)} problems recorded from the closed loop on the simulator",
        ),
    ]
    return "\n\n".join(parts)


def _compare(problems: list[MPCProblem], cfg: MPCConfig, rounds: int, what: str) -> str:
    """The fast backend and the reference on ``problems`` in order: the table."""
    n_x = problems[0].x.shape[0]
    h = cfg.horizon
    ctrls = {
        name: ShapeMPC(n_x, dataclasses.replace(cfg, backend=name)) for name in ("fast", "cvxpy")
    }
    for ctrl in ctrls.values():  # build the cvxpy problem once, outside the timing
        ctrl.solve(problems[0].x, problems[0].J, problems[0].targets)
    # wall-clock and CPU time (this thread's; both backends run single-threaded) per
    # solve: on a shared machine the wall clock of the reference also counts the time
    # the scheduler gives other processes, the CPU time does not
    wall = {name: np.zeros((rounds, len(problems))) for name in ctrls}
    cpu = {name: np.zeros((rounds, len(problems))) for name in ctrls}
    u_seq: dict[str, list[FloatArray]] = {name: [] for name in ctrls}
    iters: list[int] = []
    for k in range(rounds):
        # whole passes, alternating, so each backend runs warm (its own data in the
        # caches) and both see the same drift of the machine's load
        for name, ctrl in ctrls.items():
            ctrl.reset()
            for i, p in enumerate(problems):
                t0, c0 = time.perf_counter(), time.thread_time()
                sol = ctrl.solve(p.x, p.J, p.targets)
                cpu[name][k, i] = time.thread_time() - c0
                wall[name][k, i] = time.perf_counter() - t0
                if k == 0:
                    u_seq[name].append(sol.u_seq)
                    if name == "fast":
                        iters.append(sol.iterations)
    bound = cfg.u_bound
    active = [
        float(np.mean(np.isclose(np.abs(a), bound[None], rtol=0, atol=1e-12)))
        for a in u_seq["fast"]
    ]
    # each problem's median over the rounds, then the median over the problems
    med = {
        (clock, name): float(np.median(np.median(table[name], axis=0)))
        for clock, table in (("wall", wall), ("cpu", cpu))
        for name in ctrls
    }
    du = max(
        float(np.max(np.abs(a - b))) for a, b in zip(u_seq["fast"], u_seq["cvxpy"], strict=True)
    )
    cost = {
        name: [mpc_cost(p.x, p.J, p.targets, u, cfg) for p, u in zip(problems, seq, strict=True)]
        for name, seq in u_seq.items()
    }
    rel = [(a - c) / abs(c) for a, c in zip(cost["fast"], cost["cvxpy"], strict=True)]
    worst = max(rel, key=abs)
    rows = [
        [
            "fast (active set + projected Newton, warm)",
            f"{1e3 * med['wall', 'fast']:.3f}",
            f"{1e3 * med['cpu', 'fast']:.3f}",
            f"{med['wall', 'cvxpy'] / med['wall', 'fast']:.0f}x",
            f"{med['cpu', 'cvxpy'] / med['cpu', 'fast']:.0f}x",
            f"{du:.1e}",
            f"{worst:.1e} (lower on {sum(r < 0 for r in rel)})",
            f"{statistics.median(iters):.0f} / {max(iters)}",
        ],
        [
            "cvxpy + Clarabel (DPP, built once)",
            f"{1e3 * med['wall', 'cvxpy']:.3f}",
            f"{1e3 * med['cpu', 'cvxpy']:.3f}",
            "1",
            "1",
            "-",
            "-",
            "-",
        ],
    ]
    head = (
        f"ShapeMPC.solve, n_x = {n_x}, h = {h}, {what} "
        f"(12h = {12 * h} variables, {100 * statistics.mean(active):.0f} % of the command "
        "entries at a bound)"
    )
    table = format_table(
        [
            "backend",
            "median wall ms",
            "median CPU ms",
            "ratio wall",
            "ratio CPU",
            "max |du| vs ref",
            "max rel. cost diff vs ref",
            "iterations median / max",
        ],
        rows,
    )
    return head + "\n" + table
