"""Configuration of SOI planning, split by concern: projection, sampling, the planner."""

from __future__ import annotations

from dataclasses import dataclass, field

from soibag._format import summary_repr
from soibag._validate import check_int, check_positive

__all__ = ["PlannerConfig", "ProjectionConfig", "SamplingConfig"]


def _check_unit(value: float, name: str, *, open_low: bool, open_high: bool = False) -> float:
    v = check_positive(value, name, allow_zero=not open_low)
    if v > 1.0 or (open_high and v >= 1.0):
        interval = f"{'(' if open_low else '['}0, 1{')' if open_high else ']'}"
        raise ValueError(f"{name} must lie in {interval}, got {v}")
    return v


@dataclass(frozen=True, repr=False)
class ProjectionConfig:
    """How the planner projects a rim onto the stable manifold (``project_stable``, eq40).

    Attributes
    ----------
    lambda4 : float
        C4 (eq39) tolerance on the perimeter, relative (paper: 0.001), non-negative.
    lambda5 : float
        C5 radius about the centroid, metres (paper: 0.01), positive.
    time_limit : float
        Wall-clock budget of one projection, seconds.
    tol : float
        Convergence tolerance of one projection (``project_stable``'s ``tol``; C4 and C5
        hold at every iterate whatever it is).
    warm_start : bool
        Start each projection from the ellipse of the node it steps from (otherwise from
        ``project_stable``'s closed-form fit of the rim, which is faster and as good for
        the small steps of the planner).
    """

    lambda4: float = 1e-3
    lambda5: float = 0.01
    time_limit: float = 0.05
    tol: float = 1e-4
    warm_start: bool = False

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        check_positive(self.lambda4, "lambda4", allow_zero=True)
        for name in ("lambda5", "time_limit", "tol"):
            check_positive(getattr(self, name), name)
        if not isinstance(self.warm_start, bool):
            raise TypeError(f"warm_start must be a bool, got {type(self.warm_start).__name__}")


@dataclass(frozen=True, repr=False)
class SamplingConfig:
    """Where random rims are drawn: ellipses of the rim's perimeter near the task.

    Attributes
    ----------
    spread : float
        Standard deviation of a sampled rim's centre about the start–goal segment, metres
        (scaled down for short stages, see :meth:`soibag.planning.RimSpace.sample`).
    max_tilt : float
        Largest tilt of a sampled rim's plane from the start–goal normals, radians.
    min_axis_ratio : float
        Smallest axis ratio ``b/a`` of a sampled rim, in (0, 1].
    goal_bias : float
        Probability that a single-tree planner extends toward the goal, in [0, 1].
    """

    spread: float = 0.06
    max_tilt: float = 0.5
    min_axis_ratio: float = 0.5
    goal_bias: float = 0.2

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        check_positive(self.spread, "spread")
        check_positive(self.max_tilt, "max_tilt", allow_zero=True)
        _check_unit(self.min_axis_ratio, "min_axis_ratio", open_low=True)
        _check_unit(self.goal_bias, "goal_bias", open_low=False)


@dataclass(frozen=True, repr=False)
class PlannerConfig:
    """Parameters of :func:`soibag.planning.plan_soi_path` (lengths in metres, times in s).

    Attributes
    ----------
    step : float
        Steering step of the trees: the largest displacement of any keypoint in one step.
    max_keypoint_step : float
        Largest displacement of any keypoint between consecutive output waypoints (eq47's
        uniform resampling step is the largest that keeps below it).
    time_limit : float
        Wall-clock budget of the whole plan (both stages).
    max_iters : int
        Iteration budget of each stage.
    shortcut_iters : int
        Random shortcut attempts per stage.
    stage1_share : float
        Fraction of the remaining time budget the pre-bagging stage may use, in (0, 1).
    perimeter_rtol : float
        How far a given rim's polygon length may differ from ``perimeter`` (relative)
        before the request is rejected as malformed; below, the allowance grows by the
        shortfall of ``n_x`` chords, ``n_x·sin(π/n_x)/π`` (17 % for three keypoints).
    projection : ProjectionConfig
        The projection onto the stable manifold (C4, C5, its budgets).
    sampling : SamplingConfig
        The task-biased sampler.
    start_tolerance : float
        How deep a start may be in collision, metres: when the projection of ``x0`` onto
        the stable manifold collides, the plan starts from its smallest rigid translation
        (:meth:`~soibag.planning.RimSpace.escape`, 2.5 mm steps) that frees it, if one of
        at most this length does; 0 refuses every start in collision.  Default 2 cm: the
        planner's start is not the rim the grippers hold but its projection, an ellipse
        of the full perimeter that, for a slack held rim, lies 3–7 cm from it (its
        ``start_offset``; the controller's first move covers that gap anyway); a
        projection that a shift of less than half that gap frees is an artefact of the
        idealisation (and of the tracker's 1–4 mm error), not a rim among obstacles.
    """

    step: float = 0.03
    max_keypoint_step: float = 0.01
    time_limit: float = 5.0
    max_iters: int = 2000
    shortcut_iters: int = 10
    stage1_share: float = 0.75
    perimeter_rtol: float = 0.2
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    start_tolerance: float = 0.02

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        for name in ("step", "max_keypoint_step", "time_limit", "perimeter_rtol"):
            check_positive(getattr(self, name), name)
        check_positive(self.start_tolerance, "start_tolerance", allow_zero=True)
        check_int(self.max_iters, "max_iters", minimum=0)
        check_int(self.shortcut_iters, "shortcut_iters", minimum=0)
        _check_unit(self.stage1_share, "stage1_share", open_low=True, open_high=True)
        if not isinstance(self.projection, ProjectionConfig):
            raise TypeError(
                f"projection must be a ProjectionConfig, got {type(self.projection).__name__}"
            )
        if not isinstance(self.sampling, SamplingConfig):
            raise TypeError(
                f"sampling must be a SamplingConfig, got {type(self.sampling).__name__}"
            )
