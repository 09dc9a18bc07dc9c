"""Two-stage SOI planning (paper Sec. IV-C, eq47): :func:`plan_soi_path` and :class:`SOIPlan`.

The bag rim's deformation path runs in two stages, ``x0 → x†`` (pre-bagging) and
``x† → x*`` (bagging), on the stable manifold of
:func:`soibag.stable_projection.project_stable` around the object and the obstacles of a
:class:`soibag.scene.Scene`.  Each stage is planned by a registered stage planner (the
paper's CBiRRT by default) on a :class:`~soibag.planning.RimSpace`, and its path is
resampled at a uniform deformation step (eq47, :func:`~soibag.planning.geodesic.
resample_path`); a stage whose resampled path collides is planned again within its time
budget.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag._validate import as_rng, check_positive, check_ring, warn_length_scale
from soibag.errors import PlanningFailed
from soibag.frames import ring_alignment
from soibag.geometry import ring_length
from soibag.planning.config import PlannerConfig
from soibag.planning.geodesic import resample_path
from soibag.planning.registry import get_planner
from soibag.planning.space import RimNode, RimSpace
from soibag.scene import Scene

__all__ = ["SOIPlan", "plan_soi_path"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

# Attempts of one stage whose resampled path collides before the stage gives up (the
# iteration budget of the re-planning loop; its time budget is the stage's).
_MAX_STAGE_ATTEMPTS = 20
# Most waypoints a plan may need (straight-line estimate): beyond, the lengths are wrong.
_MAX_WAYPOINTS = 10_000


@dataclass(frozen=True, eq=False, repr=False)
class SOIPlan:
    """Result of :func:`plan_soi_path`: the deformation path ``G`` of eq47.

    Attributes
    ----------
    pre_bagging : ndarray, shape (K1, n_x, 3)
        ``G_pre-bagging``: waypoints ``g_0 … g†`` (projected ``x0`` to projected ``x†``).
    bagging : ndarray, shape (K2, n_x, 3)
        ``G_bagging``: waypoints ``g† … g*``.
    waypoints : ndarray, shape (K, n_x, 3)
        ``G = [G_pre-bagging, G_bagging]`` with ``g†`` once (``K = K1 + K2 − 1``).  No
        keypoint moves more than ``PlannerConfig.max_keypoint_step`` between consecutive
        waypoints; each is on the stable manifold (a tree node is an output of
        ``project_stable``, a resampled waypoint a rim it returns unchanged: C4, C5 met)
        and collision-free.
    success : bool
        Both stages planned and resampled within the budgets.  When False, the arrays hold
        what was planned (the pre-bagging path if only the bagging stage failed).
    time_s : float
        Wall-clock time of the whole call, seconds.
    planner : str
        ``"cbirrt"``, ``"ffg_rrt"``, ``"ts_rrt"`` or a registered planner's name.
    iterations : tuple of int
        Planner iterations of the (pre-bagging, bagging) stages (all attempts).
    n_nodes : tuple of int
        Tree nodes of each stage (all attempts).
    stage_time_s : tuple of float
        Planning time of each stage (tree search and shortcutting), seconds.
    n_projections : int
        ``project_stable`` calls, all stages and the resampling included.
    n_replans : int
        Stages planned again because their resampled path had a waypoint in collision
        (an interval of the tree's path that is clear only along its chord).
    max_step : float
        Largest keypoint displacement between consecutive waypoints, metres.
    goal_offset : float
        Largest keypoint distance between the given ``x_star`` and the last waypoint (its
        projection onto the stable manifold, equally spaced keypoints), metres.
    message : str
        What happened.
    start_offset : float
        Largest keypoint distance between the given ``x0`` and its projection onto the
        stable manifold (the first waypoint), metres: the controller's first move, which
        ``max_keypoint_step`` does not bound when ``x0`` is far from the manifold.
    shift : int
        The cyclic shift that brought the given ``x_dagger`` and ``x_star`` into ``x0``'s
        keypoint order (:func:`soibag.frames.ring_alignment`): the plan's goals are
        ``np.roll(x[::-1] if reversed else x, -shift, axis=0)``.
    reversed : bool
        Whether ``x_dagger`` and ``x_star`` ran the other way round from ``x0``.
    start_escape : float
        How far the projected start was translated to free it from a collision
        (:attr:`PlannerConfig.start_tolerance`), metres; 0 when it was clear.  The first
        waypoint is the translated projection (``start_offset`` includes the shift).
    """

    pre_bagging: FloatArray
    bagging: FloatArray
    waypoints: FloatArray
    success: bool
    time_s: float
    planner: str = "cbirrt"
    iterations: tuple[int, int] = (0, 0)
    n_nodes: tuple[int, int] = (0, 0)
    stage_time_s: tuple[float, float] = (0.0, 0.0)
    n_projections: int = 0
    n_replans: int = 0
    max_step: float = 0.0
    goal_offset: float = 0.0
    message: str = ""
    start_offset: float = 0.0
    shift: int = 0
    reversed: bool = False
    start_escape: float = 0.0

    __repr__ = summary_repr


def _check_perimeter(x: FloatArray, omega: float, rtol: float, name: str) -> None:
    length = ring_length(x, check=False)
    # n chords are shorter than the closed curve through their ends: by n·sin(π/n)/π for
    # a regular polygon on a circle (0.83 for n = 3, 0.994 for n = 16)
    n = x.shape[0]
    chord = n * math.sin(math.pi / n) / math.pi
    ratio = length / omega
    if ratio > 1.0 + rtol or ratio < (1.0 - rtol) * chord:
        raise ValueError(
            f"perimeter {omega:.4g} m cannot be the rim {name}'s: its polygon is "
            f"{length:.4g} m long (more than {rtol:.0%} off, allowing for the "
            f"{n} chords' shortfall)"
        )


def _stack(path: Sequence[RimNode], n: int) -> FloatArray:
    if not path:
        return np.zeros((0, n, 3))
    return np.stack([q.x for q in path])


def _check_waypoint_count(x0: FloatArray, xd: FloatArray, xs: FloatArray, max_step: float) -> None:
    """Fail fast when even the straight path would need absurdly many waypoints."""
    reach = float(np.linalg.norm(xd - x0, axis=1).max() + np.linalg.norm(xs - xd, axis=1).max())
    need = reach / max_step
    if need > _MAX_WAYPOINTS:
        raise ValueError(
            f"the rims are {reach:.4g} m apart, more than {_MAX_WAYPOINTS} waypoints of "
            f"max_keypoint_step={max_step:g} m: are the rims in millimetres? soibag works "
            "in metres"
        )


def plan_soi_path(
    x0: ArrayLike,
    x_dagger: ArrayLike,
    x_star: ArrayLike,
    *,
    perimeter: float,
    scene: Scene | None = None,
    planner: str = "cbirrt",
    config: PlannerConfig | None = None,
    rng: np.random.Generator | int | None = None,
) -> SOIPlan:
    """Plan the rim's deformation path ``x0 → x† → x*`` (paper Sec. IV-C, eq47).

    Parameters
    ----------
    x0 : array_like, shape (n_x, 3)
        Observed initial rim, metres (projected onto the manifold to start).
    x_dagger : array_like, shape (n_x, 3)
        Bagging SOI ``x†`` in the object's bottom plane (``bagging_soi``), metres, in any
        cyclic order and direction: the planner brings it into ``x0``'s keypoint order
        (the shift it applied is reported in :attr:`SOIPlan.shift`).
    x_star : array_like, shape (n_x, 3)
        Goal SOI ``x*``, metres, in keypoint correspondence with ``x_dagger`` (it is
        re-indexed with it).
    perimeter : float
        The rim's perimeter ``ω``, metres.
    scene : Scene, optional
        Object and obstacles; ``None`` plans in free space.
    planner : str, optional
        The stage planner: ``"cbirrt"`` (the paper's), ``"ffg_rrt"`` or ``"ts_rrt"`` (the
        baselines of its Table 2), or a name added with :func:`register_planner`.
    config : PlannerConfig, optional
        Steps, projection and sampler settings, budgets (default ``PlannerConfig()``).
    rng : numpy Generator, int or None, optional
        Random source.

    Returns
    -------
    SOIPlan
        The waypoints and diagnostics; ``success=False`` (with the partial statistics)
        when a budget ran out — never an exception for an unreachable goal.

    Raises
    ------
    ValueError
        NaN or infinite keypoints, wrong shapes, rings of different sizes, a
        non-positive perimeter or one the given rims cannot have, an unknown planner
        (the message lists the registered ones), or rims so far apart for the waypoint
        step that the plan would need more than 10 000 waypoints (lengths in
        millimetres, most likely: soibag works in metres; a warning says so first).
    TypeError
        ``scene`` or ``config`` of the wrong type.
    PlanningFailed
        The start or a goal cannot be projected onto the stable manifold, or is itself in
        collision (the message names which and, for the start, how far a translation
        was tried).

    Notes
    -----
    *A start in shallow collision.*  The planner starts from the projection of ``x0``
    onto the stable manifold; when that collides, it starts instead from the smallest
    translation of it that is clear (:meth:`RimSpace.escape`), if one of at most
    ``config.start_tolerance`` exists (the shift is :attr:`SOIPlan.start_escape`, logged
    at INFO).  The goals get no such allowance: a goal in collision is refused.
    """
    t0 = time.perf_counter()
    xa = check_ring(x0, "x0")
    n = xa.shape[0]
    xd = check_ring(x_dagger, "x_dagger")
    xs = check_ring(x_star, "x_star")
    for name, arr in (("x_dagger", xd), ("x_star", xs)):
        if arr.shape[0] != n:
            raise ValueError(
                f"rings of different sizes: x0 has {n} keypoints, {name} has {arr.shape[0]}"
            )
    omega = check_positive(perimeter, "perimeter")
    warn_length_scale(omega, "perimeter")
    plan_stage = get_planner(planner)
    if scene is not None and not isinstance(scene, Scene):
        raise TypeError(f"scene must be a Scene or None, got {type(scene).__name__}")
    if config is None:
        config = PlannerConfig()
    if not isinstance(config, PlannerConfig):
        raise TypeError(f"config must be a PlannerConfig, got {type(config).__name__}")
    gen = as_rng(rng)
    for name, arr in (("x0", xa), ("x_dagger", xd), ("x_star", xs)):
        _check_perimeter(arr, omega, config.perimeter_rtol, name)
    # the goals in x0's keypoint order (the tracker's node 0 can sit anywhere)
    shift, rev = ring_alignment(xd, xa)
    xd = np.roll(xd[::-1] if rev else xd, -shift, axis=0)
    xs = np.roll(xs[::-1] if rev else xs, -shift, axis=0)
    _check_waypoint_count(xa, xd, xs, config.max_keypoint_step)

    space = RimSpace(omega, scene, config)
    ends: list[RimNode] = []
    escape = 0.0
    for name, arr in (("start x0", xa), ("goal x_dagger", xd), ("goal x_star", xs)):
        q = space.project(RimNode(arr, None))
        if q is None:
            raise PlanningFailed(f"the {name} cannot be projected onto the stable manifold")
        hit = space.collision(q)
        if hit is not None and name == "start x0" and config.start_tolerance > 0.0:
            esc = space.escape(q, config.start_tolerance)
            if esc is None:
                raise PlanningFailed(
                    f"the start x0 is in collision ({hit}) and no translation of up to "
                    f"{1e3 * config.start_tolerance:.0f} mm frees it (start_tolerance)"
                )
            logger.info("the start x0 is in collision (%s): moved %.1f mm clear, by %s m",
                        hit, 1e3 * esc.distance, np.round(esc.translation, 4))  # fmt: skip
            q, hit, escape = esc.node, None, esc.distance
        if hit is not None:
            raise PlanningFailed(f"the {name} is in collision ({hit})")
        ends.append(q)
    start, dagger, star = ends

    iters = [0, 0]
    nodes = [0, 0]
    retries = 0
    stage_t = [0.0, 0.0]
    stages: list[list[RimNode]] = [[], []]
    message = "planned"
    success = True
    for k, (a, b) in enumerate(((start, dagger), (dagger, star))):
        remaining = config.time_limit - (time.perf_counter() - t0)
        if remaining <= 0.0:
            success, message = False, f"time budget exhausted before stage {k + 1}"
            break
        budget = remaining * config.stage1_share if k == 0 else remaining
        stage_end = time.perf_counter() + budget
        space.set_task(a, b)
        label = f"stage {k + 1} ({'pre-bagging' if k == 0 else 'bagging'})"
        resampled: list[RimNode] | None = None
        for attempt in range(_MAX_STAGE_ATTEMPTS):
            left = stage_end - time.perf_counter()
            if left <= 0.0:
                message = f"{label}: time budget exhausted"
                break
            res = plan_stage(space, a, b, rng=gen, max_iters=config.max_iters, time_limit=left)
            iters[k] += res.iterations
            nodes[k] += res.n_nodes
            stage_t[k] += res.time_s
            if not res.success:
                message = f"{label}: {res.message}"
                break
            resampled = resample_path(space, res.path)
            if resampled is not None:
                break
            # the tree's path has an interval whose on-manifold interpolation collides:
            # plan the stage again with the budget that is left
            retries += 1
            logger.debug("%s: resampled path invalid, re-planning", label)
            if attempt == _MAX_STAGE_ATTEMPTS - 1:
                message = (
                    f"{label}: none of {_MAX_STAGE_ATTEMPTS} planned paths could be "
                    "resampled into valid waypoints"
                )
        if resampled is None:
            success = False
            break
        stages[k] = resampled
    pre = _stack(stages[0], n)
    bag = _stack(stages[1], n)
    way = np.concatenate([pre, bag[1:]]) if success else pre
    max_step = 0.0
    if way.shape[0] > 1:
        diff = np.linalg.norm(np.diff(way, axis=0), axis=2)
        max_step = float(diff.max())
    goal_offset = float(np.linalg.norm(way[-1] - xs, axis=1).max()) if success else math.inf
    start_offset = float(np.linalg.norm(start.x - xa, axis=1).max())
    plan = SOIPlan(
        pre_bagging=pre,
        bagging=bag,
        waypoints=way,
        success=success,
        time_s=time.perf_counter() - t0,
        planner=planner,
        iterations=(iters[0], iters[1]),
        n_nodes=(nodes[0], nodes[1]),
        stage_time_s=(stage_t[0], stage_t[1]),
        n_projections=space.n_projections,
        n_replans=retries,
        max_step=max_step,
        goal_offset=goal_offset,
        message=message,
        start_offset=start_offset,
        shift=shift,
        reversed=rev,
        start_escape=escape,
    )
    logger.debug("plan_soi_path(%s): %s in %.3f s", planner, message, plan.time_s)
    return plan
