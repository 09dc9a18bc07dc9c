"""The closed loop among obstacles: ``soibag bench obstacles``.

The planning benchmark's hard scenes (:func:`soibag.scenarios.hard_planning_cases`) show
that CBiRRT finds rim paths through a narrow passage and a cluttered shelf; this benchmark
runs them *closed-loop*: the simulator (:class:`~soibag.sim.rim.BagRimSim` with the
scene's boxes, which the rim and the grasps collide with), cameras that see the obstacles
as solid geometry (:class:`~soibag.sim.camera.SimDepthCamera` draws ``sim.scene``), the MPC
following the plan, the loop's command guard keeping both grippers and the rim points they
hold clear of the object and every obstacle (and the Jacobian probe passing through the
same guard), judged by the simulator's ground truth
(:func:`~soibag.benchmarks.closed_loop.ground_truth_verdict`).

Scenes (:data:`OBSTACLE_SCENES`):

* ``"narrow_passage"``: the coffee box above the slot of
  :func:`~soibag.scenarios.narrow_passage_obstacles`; the rim starts below one of the
  walls' sides, so it must move under the slot, squeeze into an ellipse and rise through.
* ``"cluttered_shelf"``: the canned pineapple in the compartment of
  :func:`~soibag.scenarios.cluttered_shelf_obstacles`; the rim starts in front of the
  object, below the front rail.
* ``"overhang"``: the coffee box beside a plate that overhangs the start
  (:func:`overhang_obstacles`), between the rim and the object's bottom on that side.

Starts (:func:`obstacle_start`) are drawn like the planning benchmark's (the same
offsets), lowered until both grasps (the handles and the rim points they clamp) are
:data:`START_CLEARANCE` clear of every obstacle, the settled rim 1 cm clear and the rim
with the bag below it clear for the planner: a lab would not start a run with a gripper
touching a wall.  The cameras
(:func:`obstacle_cameras`) are where a lab would put them: the top-down one of the paper
and one beside the scene, below the obstacles' undersides, that sees the rim under them;
in the shelf, whose board hides everything from above, two at its open front, above and
below the front rail.
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import statistics
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from soibag._format import summary_repr
from soibag._validate import check_int
from soibag.benchmarks.closed_loop import ground_truth_verdict
from soibag.benchmarks.executors import RAISED, error_text, run_jobs
from soibag.benchmarks.table2 import wilson_interval
from soibag.geometry import Box
from soibag.hardware.protocols import DepthCamera
from soibag.loop import BaggingTask, GuardConfig, LoopConfig, run_bagging
from soibag.objects import catalogue
from soibag.scenarios import cluttered_shelf_obstacles, narrow_passage_obstacles
from soibag.scene import Scene
from soibag.sim import BagRimSim, SimDepthCamera
from soibag.sim.camera import side_camera_pose

FloatArray = NDArray[np.float64]

__all__ = [
    "OBSTACLE_SCENES",
    "START_CLEARANCE",
    "ObstacleBenchmark",
    "ObstacleTrial",
    "obstacle_cameras",
    "obstacle_scene",
    "obstacle_start",
    "overhang_obstacles",
    "run_obstacle_trial",
    "run_obstacles",
]

#: The closed-loop obstacle scenes, in the benchmark's order.
OBSTACLE_SCENES = ("narrow_passage", "cluttered_shelf", "overhang")
#: Least distance of each grasp (handle and clamped rim points) from every obstacle at
#: the start, m.
START_CLEARANCE = 0.03
#: Least distance of the settled start rim from every obstacle, m.
_RIM_CLEARANCE = 0.01
#: How far the start rim (and the bag below it) may move along any axis and stay clear
#: for the planner, m: a margin for the first frame's estimate.
_SHIFT = 0.005
_PERIMETER = 0.68
_GAMMA = 0.05


def overhang_obstacles() -> tuple[Box, ...]:
    """The plate of the ``"overhang"`` scene (beside the coffee box at the origin).

    A 1 cm plate, 40 × 20 cm, 6 cm below the box's bottom (``z`` 0.33–0.34 m) on its
    ``+y`` side (``0.12 ≤ y ≤ 0.32`` m): clear of the box's bagging SOI (``|y| ≤ 0.092``
    m), it overhangs a rim held 5–8 cm to the ``+y`` side and below, which must come out
    from under it.

    Returns
    -------
    tuple of Box
        The plate.
    """
    return (Box(center=np.array([0.0, 0.22, 0.335]), size=np.array([0.40, 0.20, 0.01])),)


def obstacle_scene(name: str) -> Scene:
    """The object and obstacles of a scene of :data:`OBSTACLE_SCENES`.

    Parameters
    ----------
    name : str
        ``"narrow_passage"``, ``"cluttered_shelf"`` or ``"overhang"``.

    Returns
    -------
    Scene

    Raises
    ------
    ValueError
        An unknown name (the known ones listed).
    """
    cat = catalogue()
    if name == "narrow_passage":
        return Scene(cat["coffee_box"], narrow_passage_obstacles())
    if name == "cluttered_shelf":
        return Scene(cat["canned_pineapple"], cluttered_shelf_obstacles())
    if name == "overhang":
        return Scene(cat["coffee_box"], overhang_obstacles())
    raise ValueError(f"unknown obstacle scene {name!r}; known: {', '.join(OBSTACLE_SCENES)}")


def _draw(name: str, gen: np.random.Generator) -> tuple[FloatArray, float, float]:
    """A start's horizontal offset from the object, depth below it and grasp separation."""
    if name == "narrow_passage":  # to one side, under a wall (the planning scene's)
        side = 1.0 if gen.uniform() < 0.5 else -1.0
        off = np.array([gen.uniform(-0.03, 0.03), side * gen.uniform(0.10, 0.14)])
        depth = gen.uniform(0.12, 0.14)
    elif name == "cluttered_shelf":  # in front, under the rail
        off = np.array([gen.uniform(-0.02, 0.02), -gen.uniform(0.12, 0.15)])
        depth = gen.uniform(0.13, 0.15)
    else:  # under the plate
        off = np.array([gen.uniform(-0.03, 0.03), gen.uniform(0.05, 0.08)])
        depth = gen.uniform(0.12, 0.18)
    return off, float(depth), float(gen.uniform(0.13, 0.18))


def obstacle_start(name: str, seed: int, *, max_tries: int = 40) -> dict[str, Any]:
    """A closed-loop start in an obstacle scene: keyword arguments of ``BagRimSim``.

    The rim's centre, depth below the object and grasp separation are drawn as in the
    planning scene, then moved up or down in 5 mm steps (at most 1.5 cm up, 6 cm down)
    until both grasps are :data:`START_CLEARANCE` clear of every obstacle, the settled
    rim 1 cm clear, and the rim with the bag hanging below it
    (:meth:`~soibag.scene.Scene.rim_clear`, the planner's test of a start) cuts nothing
    even moved 5 mm along any axis (an estimate that far off is still a valid start); a
    start no height makes clear is drawn again.

    Parameters
    ----------
    name : str
        A scene of :data:`OBSTACLE_SCENES`.
    seed : int
        The start's seed (its draws and the bag's, as :func:`~soibag.scenarios.bagging_start`).
    max_tries : int, optional
        Draws before giving up.

    Returns
    -------
    dict
        ``obj``, ``scene``, ``center`` (ndarray (3,), m), ``separation`` (m) and ``rng``
        (the bag's seed).

    Raises
    ------
    ValueError
        An unknown scene, or no clear start in ``max_tries`` draws.
    """
    scene = obstacle_scene(name)
    obj = scene.obj
    if obj is None:  # pragma: no cover - every scene has its object
        raise ValueError(f"scene {name!r} has no object")
    gen = np.random.default_rng(np.random.SeedSequence((seed, 7013)))
    for _ in range(check_int(max_tries, "max_tries", minimum=1)):
        off, depth, sep = _draw(name, gen)
        bag_seed = int(gen.integers(0, 2**31 - 1))
        centre = np.asarray(obj.centroid, dtype=np.float64).copy()
        centre[:2] += off
        centre[2] = obj.bottom_height - depth
        for dz in (0.0, -0.005, 0.005, -0.01, 0.01, -0.015, 0.015, *(-0.005 * np.arange(4, 13))):
            at = centre + np.array([0.0, 0.0, dz])
            try:
                sim = BagRimSim(obj=obj, scene=scene, center=at, separation=sep,
                                rng=bag_seed)  # fmt: skip
            except Exception:  # a grasp in an obstacle: another height
                continue
            if _clear(scene, sim):
                return {"obj": obj, "scene": scene, "center": at,
                        "separation": sep, "rng": bag_seed}  # fmt: skip
    raise ValueError(f"no start clear of the obstacles of {name!r} in {max_tries} draws")


def _clear(scene: Scene, sim: BagRimSim) -> bool:
    """Both grasps :data:`START_CLEARANCE` clear, the rim :data:`_RIM_CLEARANCE` clear,
    and the rim with the bag below it clear for the planner even moved 5 mm along any
    axis (so an estimate that far off is still a valid start)."""
    grasps = np.concatenate([sim.grasp_positions(), sim.clamped_positions().reshape(-1, 3)])
    if float(scene.signed_distance_and_normal(grasps)[0].min()) < START_CLEARANCE:
        return False
    x = np.asarray(sim.rim())
    if float(scene.signed_distance_and_normal(x)[0].min()) < _RIM_CLEARANCE:
        return False
    shifts = np.vstack([np.zeros(3), _SHIFT * np.eye(3), -_SHIFT * np.eye(3)])
    return all(scene.rim_clear(x + d) for d in shifts)


def obstacle_cameras(sim: BagRimSim, name: str, seed: int) -> list[DepthCamera]:
    """The cameras of a scene, where a lab would put them.

    * Narrow passage and overhang: the paper's top-down camera, and one beside the
      scene looking at the rim's working volume (15 cm below the object's bottom)
      diagonally from below the obstacles' undersides (``elevation`` −0.15 rad).
    * Cluttered shelf: the board hides everything from above (a top-down camera sees
      the board only), so both cameras stand at the shelf's open front (``−y``), one
      above the front rail looking down into the compartment at the object's bottom
      (``azimuth`` −0.45π, ``elevation`` 0.3 rad, under the board's front edge) and one
      below the rail looking up at a point 10 cm below the object's bottom (−0.55π,
      −0.3 rad).  Together they see the rim from its start under the rail to the goal
      around the object: along the closed-loop path of the shelf's starts at least about
      88 % of the rim's nodes are in view, where the former pair (top-down and a level
      front camera) saw 39–47 % as the rim rose behind the rail, and lost it.

    Parameters
    ----------
    sim : BagRimSim
        The simulator (its scene's obstacles are drawn).
    name : str
        A scene of :data:`OBSTACLE_SCENES`.
    seed : int
        The cameras' noise seeds are ``seed`` and ``seed + 1``.

    Returns
    -------
    list of DepthCamera
        Two cameras: top-down then the side one; in the shelf, the upper then the lower
        front one.

    Raises
    ------
    ValueError
        ``sim`` has no object.
    """
    obj = sim.obj
    if obj is None:
        raise ValueError("sim has no object")
    xy = np.asarray(obj.centroid[:2], dtype=np.float64)
    if name == "cluttered_shelf":
        upper = side_camera_pose(np.r_[xy, obj.bottom_height], azimuth=-0.45 * math.pi,
                                 elevation=0.3)  # fmt: skip
        lower = side_camera_pose(np.r_[xy, obj.bottom_height - 0.10], azimuth=-0.55 * math.pi,
                                 elevation=-0.3)  # fmt: skip
        return [SimDepthCamera(sim, rng=seed, T_world_camera=upper),
                SimDepthCamera(sim, rng=seed + 1, T_world_camera=lower)]  # fmt: skip
    pose = side_camera_pose(np.r_[xy, obj.bottom_height - 0.15], azimuth=0.25 * math.pi,
                            elevation=-0.15)  # fmt: skip
    return [SimDepthCamera(sim, rng=seed),
            SimDepthCamera(sim, rng=seed + 1, T_world_camera=pose)]  # fmt: skip


@dataclass(frozen=True, repr=False)
class ObstacleTrial:
    """One closed-loop run in an obstacle scene.

    Attributes
    ----------
    scene : str
        The scene's name.
    start : int
        The start's index in its scene.
    success : bool
        The simulator's ground truth: the true rim encloses the object and is raised.
    said_bagged : bool
        The loop's own verdict (from the cameras).
    outcome : str
        :attr:`~soibag.loop.BaggingReport.outcome`'s value, or ``"raised"``: the run
        raised (``reason`` is the error).
    steps : int
        Control periods run.
    reason : str
        The loop's reason.
    """

    scene: str
    start: int
    success: bool
    said_bagged: bool
    outcome: str
    steps: int
    reason: str

    __repr__ = summary_repr

    @property
    def false_success(self) -> bool:
        """The loop said bagged and the ground truth does not."""
        return self.said_bagged and not self.success


def run_obstacle_trial(
    name: str,
    start: int,
    seed: int = 0,
    *,
    controller: str = "mpc",
    loop_options: Mapping[str, Any] | None = None,
) -> ObstacleTrial:
    """Run the closed loop once in a scene from :func:`obstacle_start`.

    Parameters
    ----------
    name : str
        A scene of :data:`OBSTACLE_SCENES`.
    start : int
        The start's index (its seed is drawn from ``(seed, start)``).
    seed : int, optional
        The run's seed.
    controller : str, optional
        A registered controller name (``"mpc"``, ``"ibvs"``, ``"ssvs"``).
    loop_options : mapping, optional
        Loop settings by dotted name (:meth:`~soibag.loop.LoopConfig.with_options`),
        applied over the grippers' geometry the loop is told: ``{"supervisor": "servo"}``.

    Returns
    -------
    ObstacleTrial
    """
    s = int(np.random.SeedSequence((seed, start)).generate_state(1)[0])
    kw = obstacle_start(name, s)
    sim = BagRimSim(**kw)
    task = BaggingTask(kw["obj"], _PERIMETER, gamma=_GAMMA, scene=kw["scene"])
    config = LoopConfig(guards=GuardConfig(held_points=sim.held_offsets()))
    if loop_options:
        config = config.with_options(dict(loop_options))
    rep = run_bagging(sim, obstacle_cameras(sim, name, s), task, controller=controller,
                      config=config, rng=s)  # fmt: skip
    return ObstacleTrial(name, start, ground_truth_verdict(sim, kw["obj"], _GAMMA),
                         rep.success, str(rep.outcome.value), rep.steps, rep.reason)  # fmt: skip


def _trial(
    name: str, start: int, seed: int, controller: str, loop_options: Mapping[str, Any] | None
) -> ObstacleTrial:
    return run_obstacle_trial(name, start, seed, controller=controller, loop_options=loop_options)


@dataclass(frozen=True, repr=False)
class ObstacleBenchmark:
    """The trials of an obstacle run, and their summary per scene.

    Attributes
    ----------
    trials : tuple of ObstacleTrial
        Scene by scene, start by start.
    seed : int
        The run's seed.
    controller : str
        The controller's registry name.
    loop_options : tuple of (str, object)
        The loop options by dotted name, as given (none: the defaults).
    """

    trials: tuple[ObstacleTrial, ...]
    seed: int
    controller: str = "mpc"
    loop_options: tuple[tuple[str, Any], ...] = ()

    __repr__ = summary_repr

    def to_markdown(self) -> str:
        """A table per scene: bagged, Wilson 95 % interval, false successes, outcomes."""
        lines = [
            f"closed loop among obstacles ({self._setup()}; two cameras: top-down "
            "and side, in the shelf above and below its front rail; "
            f"seed {self.seed}); success by the simulator's ground truth, Wilson "
            "95 % interval; false: the loop said bagged, the ground truth not",
            "| scene | bagged | 95 % interval | false | median steps | other outcomes |",
            "|---|---|---|---|---|---|",
        ]
        names = list(dict.fromkeys(t.scene for t in self.trials))
        for name in [*names, "all"]:
            ts = [t for t in self.trials if name in ("all", t.scene)]
            ok = sum(t.success for t in ts)
            lo, hi = wilson_interval(ok, len(ts))
            others: dict[str, int] = {}
            for t in ts:
                if not t.success:
                    others[t.outcome] = others.get(t.outcome, 0) + 1
            other = ", ".join(f"{k} {v}" for k, v in sorted(others.items())) or "-"
            med = statistics.median(t.steps for t in ts)
            lines.append(f"| {name} | {ok}/{len(ts)} | [{lo:.2f}, {hi:.2f}] | "
                         f"{sum(t.false_success for t in ts)} | {med:g} | {other} |")  # fmt: skip
        for t in self.trials:
            if not t.success:
                lines.append(f"{t.scene} start {t.start}: {t.outcome}: {t.reason}")
        return "\n".join(lines) + "\n"

    def _setup(self) -> str:
        if self.controller == "mpc" and not self.loop_options:
            return "MPC following the plan"
        opts = ", ".join(f"{k}={v!r}" for k, v in self.loop_options)
        return f"controller {self.controller}" + (f", loop options {opts}" if opts else "")

    def to_json(self) -> str:
        """Every trial, the seed, the controller and the loop options, as JSON."""
        return json.dumps({"seed": self.seed, "controller": self.controller,
                           "loop_options": dict(self.loop_options),
                           "trials": [asdict(t) for t in self.trials]}, indent=1)  # fmt: skip


def run_obstacles(
    scenes: Sequence[str] = OBSTACLE_SCENES,
    starts: int = 8,
    *,
    seed: int = 0,
    controller: str = "mpc",
    loop_options: Mapping[str, Any] | None = None,
    executor: concurrent.futures.Executor | None = None,
    on_result: Callable[[ObstacleTrial], None] | None = None,
) -> ObstacleBenchmark:
    """Run ``starts`` closed-loop trials in each scene.

    Parameters
    ----------
    scenes : sequence of str, optional
        Scenes of :data:`OBSTACLE_SCENES` (default all).
    starts : int, optional
        Starts per scene, at least 1.
    seed : int, optional
        The run's seed.
    controller : str, optional
        A registered controller name (default the MPC).
    loop_options : mapping, optional
        Loop settings by dotted name, as :func:`run_obstacle_trial`'s (checked before any
        trial runs).
    executor : concurrent.futures.Executor, optional
        Runs the trials (a process pool, a Dask cluster's
        :func:`~soibag.benchmarks.executors.dask_executor`); default: one after another
        here.  A trial that raises is a failed trial with outcome ``"raised"``.
    on_result : callable, optional
        Called with each trial as it finishes.

    Returns
    -------
    ObstacleBenchmark

    Raises
    ------
    ValueError
        An unknown scene or fewer than one start.
    """
    names = list(scenes)
    if not names:
        raise ValueError("scenes must name at least one scene")
    for name in names:
        obstacle_scene(name)  # refuses an unknown name before any run
    starts = check_int(starts, "starts", minimum=1)
    seed = check_int(seed, "seed", minimum=0)
    if not isinstance(controller, str):
        raise TypeError(f"controller must be a name, got {type(controller).__name__}")
    opts = dict(loop_options or {})
    LoopConfig().with_options(opts)  # an unknown or bad option is refused before any run
    jobs = [(name, k, seed, controller, opts or None) for name in names for k in range(starts)]

    def raised(i: int, exc: BaseException, tb: str) -> ObstacleTrial:
        name, k = jobs[i][0], jobs[i][1]
        return ObstacleTrial(name, k, False, False, RAISED, 0, error_text(exc))

    results: dict[int, ObstacleTrial] = {}
    for i, trial in run_jobs(_trial, jobs, executor, raised):
        results[i] = trial
        if on_result is not None:
            on_result(trial)
    return ObstacleBenchmark(tuple(results[i] for i in range(len(jobs))), seed, controller,
                             tuple(sorted(opts.items())))  # fmt: skip
