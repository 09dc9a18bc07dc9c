"""Benchmark of the bag simulator: one equilibrium step against SLSQP, and its nonlinearity.

* **step** — one :meth:`~soibag.sim.rim.BagRimSim.step` of a 64-node rim (a typical control
  increment: 2 mm and 0.01 rad on every axis of both arms, warm: after a few steps; and,
  in the full run, a step of a rim pressed against the coffee box's bottom) against
  a naive reference in the same process: the same equilibrium (the same energy, clamps and
  starting point) found by ``scipy.optimize.minimize(method="SLSQP")`` on all free node
  coordinates with the analytic gradient.  Printed: both times, their ratio, the largest
  distance between the two equilibria and both residual forces.  The step's time is the
  median over fresh copies (its best is printed beside it: on a shared machine the
  median moves with the load); the ratio uses the median.  Targets: ≥ 20× faster,
  within 1 mm, about 1 ms.
* **jacobian** — the finite-difference Jacobian ``∂x/∂r`` (3·n × 12) of the rim in a slack
  and in a nearly taut configuration, and their relative Frobenius difference
  ``‖J_taut − J_slack‖_F / ‖J_slack‖_F`` (target > 30 %: the plant is genuinely
  nonlinear, so the controller must estimate ``J`` online, eq41).
* **capture** — appended from :mod:`soibag.benchmarks.sim_camera`.
"""

from __future__ import annotations

import copy
import statistics
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from soibag.benchmarks.report import format_table
from soibag.sim.rim import BagRimSim

__all__ = [
    "ReferenceStep",
    "finite_difference_jacobian",
    "reference_step",
    "run",
    "typical_increment",
]

FloatArray = NDArray[np.float64]


def typical_increment(seed: int = 0) -> FloatArray:
    """A typical control increment: ±2 mm and ±0.01 rad on every axis, random signs.

    Parameters
    ----------
    seed : int, optional
        Seed of the signs.

    Returns
    -------
    ndarray, shape (12,)
        ``[Δp_L, Δφ_L, Δp_R, Δφ_R]``, m and rad (eq4).
    """
    signs = np.random.default_rng(seed).choice([-1.0, 1.0], size=12)
    mag = np.array([2e-3] * 3 + [1e-2] * 3 + [2e-3] * 3 + [1e-2] * 3)
    out: FloatArray = signs * mag
    return out


@dataclass(frozen=True)
class ReferenceStep:
    """The SLSQP reference equilibrium of one step.

    Attributes
    ----------
    rim : ndarray, shape (n_nodes, 3)
        The equilibrium, m.
    energy : float
        Its total energy, J.
    time_s : float
        Wall-clock time of the SLSQP solve, s.
    iterations : int
        SLSQP iterations.
    residual : float
        Largest residual force on a free node, N.
    success : bool
        SLSQP's own success flag.
    """

    rim: FloatArray
    energy: float
    time_s: float
    iterations: int
    residual: float
    success: bool


def reference_step(
    sim: BagRimSim, u: FloatArray, *, start: FloatArray | None = None
) -> ReferenceStep:
    """Solve the equilibrium after ``u`` with SLSQP on all free node coordinates.

    The energy is the simulator's own (:class:`soibag.sim.rim._StepProblem`: the same
    clamps, friction anchors and contact forces), so both methods minimise the same
    function.

    Parameters
    ----------
    sim : BagRimSim
        The state before the step; left unchanged (a copy is moved).
    u : ndarray, shape (12,)
        Pose increment, m and rad.
    start : ndarray, shape (n_nodes, 3), optional
        Where SLSQP starts; default: the state before the step with the clamped nodes
        moved (no predictor).

    Returns
    -------
    ReferenceStep
    """
    ref = copy.deepcopy(sim)
    pose = ref._pose + u
    ref._pose = pose
    ref._x[ref.clamped.ravel()] = ref._clamp_positions(pose).reshape(-1, 3)
    prob = ref._problem()
    src = ref._x if start is None else np.asarray(start, dtype=np.float64)
    y0 = src[ref._free_nodes].ravel().copy()
    t0 = time.perf_counter()
    res = minimize(
        prob.energy,
        y0,
        jac=prob.gradient,
        method="SLSQP",
        options={"maxiter": 20000, "ftol": 1e-16},
    )
    dt = time.perf_counter() - t0
    y = np.asarray(res.x, dtype=np.float64)
    x = ref._x.copy()
    x[ref._free_nodes] = y.reshape(-1, 3)
    resid = float(np.max(np.abs(prob.gradient(y))))
    return ReferenceStep(x, float(prob.energy(y)), dt, int(res.nit), resid, bool(res.success))


def finite_difference_jacobian(
    sim: BagRimSim, *, h_translation: float = 5e-4, h_rotation: float = 5e-3
) -> FloatArray:
    """Central-difference Jacobian of the rim w.r.t. the 12 grasp DoF (eq4's ``J``).

    Parameters
    ----------
    sim : BagRimSim
        Left unchanged (each probe moves a copy).
    h_translation, h_rotation : float, optional
        Probe sizes, m and rad.

    Returns
    -------
    ndarray, shape (3·n_nodes, 12)
        ``∂x/∂r``, with ``x`` the rim flattened row-major (eq1); columns in m/m and m/rad.
    """
    n = sim.n_nodes
    jac = np.empty((3 * n, 12))
    for j in range(12):
        h = h_rotation if j % 6 >= 3 else h_translation
        cols = []
        for sign in (1.0, -1.0):
            probe = copy.deepcopy(sim)
            u = np.zeros(12)
            u[j] = sign * h
            probe.step(u)
            cols.append(probe.rim().ravel())
        jac[:, j] = (cols[0] - cols[1]) / (2.0 * h)
    return jac


def _time_step(start: BagRimSim, u: FloatArray, reps: int) -> tuple[float, float, BagRimSim]:
    """Median and best time of ``step(u)`` on fresh copies of ``start``, the last result."""
    times = []
    result = start
    for _ in range(reps):
        trial = copy.deepcopy(start)
        t0 = time.perf_counter()
        trial.step(u)
        times.append(time.perf_counter() - t0)
        result = trial
    return statistics.median(times), min(times), result


def _pull_taut(sim: BagRimSim, slack: float) -> None:
    """Move the grasps apart along their joining line until the rim's slack is ``slack``."""
    for _ in range(400):
        if sim.slack <= slack:
            return
        p = sim.grasp_positions()
        axis = (p[1] - p[0]) / np.linalg.norm(p[1] - p[0])
        step = min(2e-3, 0.5 * (sim.slack - slack) * sim.perimeter / 2.0 + 1e-4)
        u = np.zeros(12)
        u[0:3] = -step * axis
        u[6:9] = step * axis
        sim.step(u)


def run(quick: bool = False) -> str:
    """Time one warm step against SLSQP and compare slack/taut Jacobians.

    Parameters
    ----------
    quick : bool, optional
        A 24-node rim and fewer repetitions (a smoke run, not for quoting figures).

    Returns
    -------
    str
        The report (Markdown tables), followed by the camera benchmark's report.
    """
    n_nodes = 24 if quick else 64
    reps = 5 if quick else 50
    base = BagRimSim(n_nodes=n_nodes)
    for k in range(3):  # warm: a few steps from the initial state
        base.step(0.5 * typical_increment(100 + k))
    cases = [("free", base, typical_increment(0))]
    if not quick:
        # the rim raised off-centre under the coffee box until it presses on its bottom
        from soibag.objects import catalogue

        touching = BagRimSim(
            n_nodes=n_nodes, obj=catalogue()["coffee_box"], center=(0.0, 0.07, 0.31)
        )
        lift = np.zeros(12)
        lift[2] = lift[8] = 5e-3
        for _ in range(34):
            touching.step(lift)
        cases.append(("in contact", touching, 0.5 * lift + 0.25 * typical_increment(1)))
    rows = []
    notes = []
    for name, start, u in cases:
        t_step, t_best, result = _time_step(start, u, reps)
        info = result.last_step
        if info is None:  # pragma: no cover - set by every step
            raise RuntimeError("step produced no report")
        ref = reference_step(start, u)
        diff = float(np.max(np.linalg.norm(result.rim() - ref.rim, axis=1)))
        # SLSQP started from the simulator's answer: does it stay (a true minimum)?
        polish = reference_step(start, u, start=result.rim())
        moved = float(np.max(np.linalg.norm(polish.rim - result.rim(), axis=1)))
        rows.append(
            [
                f"step (mixed Newton), {name}",
                f"{n_nodes}",
                f"{t_step * 1e3:.2f}",
                f"{t_best * 1e3:.2f}",
                f"{info.iterations} it, {info.n_contacts} contacts",
                f"{info.residual:.1e}",
                "",
            ]
        )
        rows.append(
            [
                f"SLSQP reference, {name}",
                f"{n_nodes}",
                f"{ref.time_s * 1e3:.1f}",
                "",
                f"{ref.iterations} it",
                f"{ref.residual:.1e}",
                f"{ref.time_s / t_step:.0f}×",
            ]
        )
        note = (
            f"{name}: largest node distance between the two equilibria {diff * 1e6:.3f} µm "
            f"(target < 1 mm); speed-up {ref.time_s / t_step:.0f}× (target ≥ 20×); "
            f"rim strain {result.strain * 100:.3f} %; SLSQP restarted from the step's "
            f"answer moves it {moved * 1e6:.3f} µm"
        )
        if diff > 1e-4:
            note += (
                f"; energies: step {polish.energy:.7f} J, SLSQP {ref.energy:.7f} J "
                "(distinct local minima of the same energy: contact and friction make "
                "the energy multi-well)"
            )
        notes.append(note)
    lines = [
        "### sim: one warm step (typical increment: 2 mm, 0.01 rad per axis)",
        "",
        format_table(
            ["kernel", "nodes", "time (ms)", "best (ms)", "work", "residual (N)", "ratio"],
            rows,
        ),
        "",
        *notes,
        "",
    ]

    slack_sim = BagRimSim(n_nodes=n_nodes)
    taut_sim = copy.deepcopy(slack_sim)
    _pull_taut(taut_sim, 0.03)
    j_slack = finite_difference_jacobian(slack_sim)
    j_taut = finite_difference_jacobian(taut_sim)
    rel = float(np.linalg.norm(j_taut - j_slack) / np.linalg.norm(j_slack))
    jrows = [
        ["slack", f"{slack_sim.slack * 100:.1f}", f"{np.linalg.norm(j_slack):.3f}", ""],
        [
            "nearly taut",
            f"{taut_sim.slack * 100:.1f}",
            f"{np.linalg.norm(j_taut):.3f}",
            f"{rel * 100:.0f} %",
        ],
    ]
    lines += [
        "### sim: finite-difference Jacobian ∂x/∂r, slack vs nearly taut",
        "",
        format_table(["configuration", "slack (%)", "‖J‖_F", "‖ΔJ‖_F/‖J_slack‖_F"], jrows),
        "",
        f"relative Frobenius difference {rel * 100:.0f} % (target > 30 %)",
    ]
    report = "\n".join(lines)

    from soibag.benchmarks import sim_camera

    return report + "\n\n" + sim_camera.run(quick=quick)
