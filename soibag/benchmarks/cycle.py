"""The full control cycle per frame: ``rim_cloud`` + tracker + Broyden + MPC, against 8 ms.

A closed-loop run on the simulator (MPC, coffee box and grapefruit from a hard start) is
timed stage by stage by :func:`soibag.pipeline.run_bagging` itself.  The cycle is what a
robot's computer must do per frame once the camera has delivered it: perception, tracking,
the Jacobian update and the controller (the simulated camera's render and the simulator's
step are reported beside it but are the plant, not the controller).  The reference beside
it is the same loop with the MPC solved by its cvxpy/Clarabel reference backend, which a
user would otherwise write; the fast backend runs on both its engines (numba, numpy).
"""

from __future__ import annotations

from soibag.accel import numba_available
from soibag.benchmarks.report import format_table
from soibag.objects import catalogue
from soibag.pipeline import BaggingReport, BaggingTask, run_bagging
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim, SimDepthCamera

__all__ = ["run"]

BUDGET_MS = 8.0
_STAGES = ("perception", "tracking", "jacobian", "control")


def _run(name: str, seed: int, backend: str, engine: str = "auto") -> BaggingReport:
    obj = catalogue()[name]
    sim = BagRimSim(**bagging_start(obj, 1000 + seed))
    return run_bagging(
        sim,
        SimDepthCamera(sim, rng=seed),
        BaggingTask(obj, 0.68),
        controller="mpc",
        controller_options={"backend": backend, "engine": engine},
        rng=seed,
    )


def run(quick: bool = False) -> str:
    """Time the cycle per frame with the fast MPC and with the cvxpy reference backend.

    Parameters
    ----------
    quick : bool, optional
        One object instead of two.

    Returns
    -------
    str
        A Markdown table of the median and 95th-percentile time of each stage and of the
        cycle (perception + tracking + Jacobian + control), in ms, and the ratio, for
        the fast MPC backend on each engine (numba first when installed, then numpy) and
        the reference.  The runs are separate closed loops: the engines agree to
        rounding, but the loop is chaotic, so their step counts may differ.
    """
    names = ("coffee_box",) if quick else ("coffee_box", "grapefruit")
    rows = []
    engines = ["numba", "numpy"] if numba_available() else ["numpy"]
    for name in names:
        runs = [(f"fast, {e}", _run(name, 0, "fast", e)) for e in engines]
        fast = runs[0][1]
        ref = _run(name, 0, "cvxpy", "numpy")
        for label, rep in (*runs, ("cvxpy", ref)):
            t, p = rep.timings, rep.timings_p95
            cyc, cyc95 = t["cycle"], p["cycle"]
            rows.append(
                [
                    name,
                    label,
                    str(rep.steps),
                    *(f"{t[s] * 1e3:.2f}" for s in _STAGES),
                    f"{cyc * 1e3:.2f}",
                    f"{cyc95 * 1e3:.2f}",
                    "yes" if cyc95 * 1e3 <= BUDGET_MS else "no",
                    f"{t['capture'] * 1e3:.1f} / {t['arm'] * 1e3:.1f}",
                    "bagged" if rep.success else rep.reason[:30],
                ]
            )
        ratio = ref.timings["cycle"] / fast.timings["cycle"]
        label = f"ratio cvxpy / fast, {engines[0]}"
        rows.append([name, label, "", "", "", "", "", f"{ratio:.1f}", "", "", "", ""])
    head = (
        "full cycle per frame (median ms; p95 of the cycle; budget 8 ms = one CR5 feedback "
        "period); render/sim: the simulated camera and plant, not part of the cycle"
    )
    table = format_table(
        [
            "object",
            "MPC backend",
            "steps",
            "perception",
            "tracking",
            "jacobian",
            "control",
            "cycle",
            "cycle p95",
            "p95 <= 8 ms",
            "render / sim ms",
            "outcome",
        ],
        rows,
    )
    return head + "\n" + table
