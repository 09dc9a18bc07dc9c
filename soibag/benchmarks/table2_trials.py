"""The trials behind :mod:`soibag.benchmarks.table2`: one planning run, one closed-loop run.

Kept apart from the table so that a worker process imports the planner, the simulator
and the pipeline only when it runs a trial.
"""

from __future__ import annotations

import functools
import time
import traceback
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from soibag._format import summary_repr
from soibag.benchmarks.executors import RAISED

if TYPE_CHECKING:
    from soibag.scenarios import PlanningCase

# The planner, the simulator and the pipeline are imported inside the trials, so that
# importing soibag.benchmarks (the CLI does) stays cheap.

__all__ = [
    "PLANNING_BUDGET_S",
    "PLANNING_N_X",
    "TrialResult",
    "TrialSpec",
    "check_names",
    "manipulation_trial",
    "planning_trial",
    "run_trial",
    "scene_names",
]

#: Planning time budget of one trial, s (the paper does not state its own).
PLANNING_BUDGET_S = 10.0
#: Keypoints of the planning trials (as the planning kernel benchmark).
PLANNING_N_X = 16


TrialKind = Literal["planning", "manipulation"]


@dataclass(frozen=True)
class TrialSpec:
    """The identity of one trial; everything the trial needs to run.

    Attributes
    ----------
    kind : {"planning", "manipulation"}
        A planning trial runs :func:`soibag.planning.plan_soi_path` with ``method`` as the
        planner; a manipulation trial runs the closed loop with ``method`` as the
        controller.
    obj : str
        Catalogue object name.
    method : str
        Planner or controller name.
    index : int
        Trial number within its cell, from 0.
    seed : int
        The table's seed; the trial's own random stream is derived from it and the fields
        above (:attr:`entropy`).
    """

    kind: TrialKind
    obj: str
    method: str
    index: int
    seed: int

    @property
    def entropy(self) -> tuple[int, ...]:
        """Seed material of this trial: independent of the order trials run in."""
        name = zlib.crc32(f"{self.kind}/{self.obj}/{self.method}".encode())
        return (self.seed, name, self.index)

    def rng(self) -> np.random.Generator:
        """A fresh generator for this trial."""
        return np.random.default_rng(np.random.SeedSequence(self.entropy))

    @property
    def scene_seed(self) -> int:
        """Seed of the trial's task set-up, shared by every method on the same object.

        Methods of one object and index see the same start (same bag, same rim), so the
        comparison between them is paired.
        """
        ss = np.random.SeedSequence((self.seed, zlib.crc32(self.obj.encode()), self.index))
        return int(ss.generate_state(1)[0])


@dataclass(frozen=True, repr=False)
class TrialResult:
    """Outcome of one trial.

    Attributes
    ----------
    spec : TrialSpec
    success : bool
        Planning: a valid plan within the budget.  Manipulation: the pipeline's success
        test at the end of the run.
    time_s : float
        Planning: the plan time.  Manipulation: the wall time of the whole run, s.
    reason : str
        Why it failed, or ``""``.
    details : dict
        Numbers worth keeping (steps, final error, waypoints …), JSON-serialisable; a
        trial that raised has ``"outcome": "raised"`` and the traceback, and ``time_s``
        NaN.
    """

    spec: TrialSpec
    success: bool
    time_s: float
    reason: str = ""
    details: Mapping[str, Any] = field(default_factory=dict)

    __repr__ = summary_repr

    @property
    def raised(self) -> bool:
        """The trial raised instead of running to a verdict (its reason is the error)."""
        return self.details.get("outcome") == RAISED

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dictionary."""
        return {
            "spec": asdict(self.spec),
            "success": bool(self.success),
            "time_s": float(self.time_s),
            "reason": self.reason,
            "details": dict(self.details),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrialResult:
        """Inverse of :meth:`to_dict`."""
        return cls(
            spec=TrialSpec(**data["spec"]),
            success=bool(data["success"]),
            time_s=float(data["time_s"]),
            reason=str(data.get("reason", "")),
            details=dict(data.get("details", {})),
        )


def run_trial(spec: TrialSpec) -> TrialResult:
    """Run one trial (a top-level function, so process pools can pickle it).

    Parameters
    ----------
    spec : TrialSpec

    Returns
    -------
    TrialResult
        A closed-loop run that raises is reported as a failure with the exception as its
        reason; any other error propagates (:func:`~soibag.benchmarks.run_table2` reports
        it as a trial that raised).
    """
    if spec.kind == "planning":
        return planning_trial(spec)
    if spec.kind == "manipulation":
        return manipulation_trial(spec)
    raise ValueError(f"unknown trial kind {spec.kind!r}; known: planning, manipulation")


@functools.lru_cache(maxsize=1)
def _cases() -> dict[str, PlanningCase]:
    from soibag.scenarios import hard_planning_cases, planning_cases

    # Building a case solves bagging_soi once per object: once per process is enough.
    cases = planning_cases(PLANNING_N_X) + hard_planning_cases(PLANNING_N_X)
    return {c.name: c for c in cases}


def scene_names() -> tuple[str, ...]:
    """Names of the planning scenes a table can use (objects and obstacle scenes)."""
    return tuple(_cases())


def check_names(
    objects: Sequence[str], planners: Sequence[str], controllers: Sequence[str]
) -> None:
    """Raise ``ValueError`` naming any unknown object, planner or controller.

    Parameters
    ----------
    objects : sequence of str
        Object (or planning scene) names.
    planners : sequence of str
        Planner names.
    controllers : sequence of str
        Controller names.
    """
    from soibag.control import available_controllers
    from soibag.objects import catalogue
    from soibag.planning import planner_names

    known_objects = set(catalogue()) | set(scene_names())
    bad = [o for o in objects if o not in known_objects]
    if bad:
        raise ValueError(
            f"unknown object(s) {', '.join(map(repr, bad))}; known: "
            f"{', '.join(sorted(known_objects))}"
        )
    bad = [p for p in planners if p not in planner_names()]
    if bad:
        raise ValueError(
            f"unknown planner(s) {', '.join(map(repr, bad))}; known: {', '.join(planner_names())}"
        )
    known_ctrl = available_controllers()
    bad = [c for c in controllers if c not in known_ctrl]
    if bad:
        raise ValueError(
            f"unknown controller(s) {', '.join(map(repr, bad))}; known: {', '.join(known_ctrl)}"
        )


def planning_trial(spec: TrialSpec) -> TrialResult:
    """Plan ``x0 → x† → x*`` for one scene with one planner.

    Parameters
    ----------
    spec : TrialSpec
        ``kind == "planning"``; ``obj`` a planning scene name, ``method`` a planner.

    Returns
    -------
    TrialResult
        ``success``: a plan within :data:`PLANNING_BUDGET_S` whose every waypoint passes
        :func:`soibag.scenarios.check_plan`; ``time_s``: the planner's time.
    """
    from soibag.planning import PlannerConfig, plan_soi_path
    from soibag.scenarios import PERIMETER, check_plan

    cases = _cases()
    if spec.obj not in cases:
        raise ValueError(f"no planning scene {spec.obj!r}; known: {', '.join(cases)}")
    case = cases[spec.obj]
    config = PlannerConfig(time_limit=PLANNING_BUDGET_S)
    x0 = case.start(spec.scene_seed % (2**31))
    plan = plan_soi_path(
        x0,
        case.x_dagger,
        case.x_star,
        perimeter=PERIMETER,
        scene=case.scene,
        planner=spec.method,
        config=config,
        rng=spec.rng(),
    )
    reason = "" if plan.success else (plan.message or "no plan")
    ok = plan.success
    if ok:
        ok, why = check_plan(plan, case.scene, config)
        reason = why
    return TrialResult(
        spec=spec,
        success=bool(ok),
        time_s=float(plan.time_s),
        reason=reason,
        details={"waypoints": int(plan.waypoints.shape[0]) if plan.success else 0},
    )


def manipulation_trial(spec: TrialSpec) -> TrialResult:
    """Bag one object in the simulator from a randomised hard start, closed loop.

    Parameters
    ----------
    spec : TrialSpec
        ``kind == "manipulation"``; ``obj`` a catalogue object, ``method`` a controller.

    Returns
    -------
    TrialResult
        ``success``: the pipeline's own verdict (from the camera) at the end of the run;
        ``details`` has the steps, the final error and the simulator's ground-truth
        verdict beside it.
    """
    from soibag.benchmarks.closed_loop import closed_loop_trial
    from soibag.objects import catalogue

    t0 = time.perf_counter()
    try:
        out = closed_loop_trial(catalogue()[spec.obj], spec.scene_seed, spec.method)
    except Exception as exc:  # a crashing trial is a failed trial, with its reason
        return TrialResult(
            spec=spec,
            success=False,
            time_s=time.perf_counter() - t0,
            reason=f"{type(exc).__name__}: {exc}",
            details={"traceback": traceback.format_exc(limit=3)},
        )
    return TrialResult(
        spec=spec,
        success=bool(out.success),
        time_s=time.perf_counter() - t0,
        reason=out.reason,
        details={"steps": out.steps, "final_error_m": out.final_error, "truth": bool(out.truth)},
    )
