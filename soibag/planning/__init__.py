"""SOI planning (paper Sec. IV-C, eq47): the rim configuration space and its planners.

* :func:`plan_soi_path`, :class:`SOIPlan` — the two-stage plan ``x0 → x† → x*``
  (:mod:`soibag.planning.plan`);
* :class:`PlannerConfig` with :class:`ProjectionConfig` and :class:`SamplingConfig`
  nested — its settings by concern (:mod:`soibag.planning.config`);
* :class:`RimSpace`, :class:`RimNode` (and :class:`Escape`, a start freed from a
  shallow collision) — the rim configuration space, a
  :class:`soibag.cbirrt.ConstrainedSpace` (:mod:`soibag.planning.space`);
* :func:`manifold_interpolate`, :func:`resample_path` — the on-manifold geodesic and the
  eq47 resampling (:mod:`soibag.planning.geodesic`);
* :func:`tangent_basis`, :func:`tangent_step` — the manifold's tangent spaces, for the
  baselines (:mod:`soibag.planning.tangent`);
* stage planners: :func:`cbirrt_stage` (the paper's), the Table 2 baselines
  :func:`~soibag.planning.ffg_rrt.ffg_rrt` and :func:`~soibag.planning.ts_rrt.ts_rrt`,
  and :func:`register_planner` for a user's own :class:`StagePlanner`
  (:mod:`soibag.planning.registry`).

The modules import one way: ``config`` ← ``space`` ← ``geodesic``, ``tangent`` ←
``stage``, ``ffg_rrt``, ``ts_rrt`` ← ``registry`` ← ``plan``; the generic algorithm
(:mod:`soibag.cbirrt`) sits below them all.
"""

from __future__ import annotations

from soibag.planning.config import PlannerConfig, ProjectionConfig, SamplingConfig
from soibag.planning.geodesic import manifold_interpolate, resample_path
from soibag.planning.plan import SOIPlan, plan_soi_path
from soibag.planning.registry import PLANNERS, get_planner, planner_names, register_planner
from soibag.planning.space import Escape, RimNode, RimSpace
from soibag.planning.stage import StagePlanner, cbirrt_stage
from soibag.planning.tangent import tangent_basis, tangent_step

__all__ = [
    "PLANNERS",
    "Escape",
    "PlannerConfig",
    "ProjectionConfig",
    "RimNode",
    "RimSpace",
    "SOIPlan",
    "SamplingConfig",
    "StagePlanner",
    "cbirrt_stage",
    "get_planner",
    "manifold_interpolate",
    "plan_soi_path",
    "planner_names",
    "register_planner",
    "resample_path",
    "tangent_basis",
    "tangent_step",
]
