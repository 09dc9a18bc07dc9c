"""Kernel benchmarks run by ``soibag bench kernels``.

Each kernel module exposes ``run(quick: bool = False) -> str``: it times one of the
library's hot kernels and a reference implementation side by side in the same process
and returns a formatted text block (times, the ratio, and the quality of both answers).
The registry below maps kernel names to those modules; it is a constant, not state.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from types import MappingProxyType

from soibag.benchmarks.report import format_table, median_time
from soibag.benchmarks.robustness import run_robustness
from soibag.benchmarks.table2 import run_table2

__all__ = ["KERNELS", "format_table", "median_time", "run_kernel", "run_robustness", "run_table2"]

#: Kernel name -> module path; each module defines ``run(quick: bool = False) -> str``.
KERNELS: Mapping[str, str] = MappingProxyType(
    {
        "bagging_soi": "soibag.benchmarks.bagging",
        "project_stable": "soibag.benchmarks.projection",
        "planning": "soibag.benchmarks.planning",
        "spr": "soibag.benchmarks.spr",
        "sim": "soibag.benchmarks.sim",
        "mpc": "soibag.benchmarks.mpc",
        "cr5": "soibag.benchmarks.cr5",
        "cycle": "soibag.benchmarks.cycle",
        "closed_loop": "soibag.benchmarks.closed_loop",
        "record": "soibag.benchmarks.record",
    }
)


def run_kernel(name: str, *, quick: bool = False) -> str:
    """Run one registered kernel benchmark and return its report.

    Parameters
    ----------
    name : str
        A key of :data:`KERNELS`.
    quick : bool, optional
        Fewer repetitions and smaller cases (a smoke run, not for quoting figures).

    Returns
    -------
    str
        The kernel's formatted report.
    """
    if name not in KERNELS:
        raise ValueError(f"unknown kernel {name!r}; known: {', '.join(KERNELS)}")
    module = importlib.import_module(KERNELS[name])
    report: str = module.run(quick=quick)
    return report
