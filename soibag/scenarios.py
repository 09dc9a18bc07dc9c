"""Reproducible task set-ups shared by the tests, the benchmarks and the examples.

* :func:`initial_rim` — a realistic initial rim ``x0`` held open below an object;
* :func:`realistic_rim` — a noisy, deformed, unevenly spaced rim (the projection's input);
* :func:`planning_cases`, :class:`PlanningCase` — the planning scenes of the paper's
  Table 2 objects and a Fig. 15j-like obstacle scene;
* :func:`hard_planning_cases` — two cluttered scenes where the planners differ (a narrow
  passage between two walls, an object under a cluttered shelf);
* :func:`check_plan` — the independent validity check of a planned path;
* :func:`straight_path_clear` — whether a trial's straight deformation is already clear.
* :func:`bagging_start`, :data:`HARD_START` — a hard start of the closed loop: the keyword
  arguments of a :class:`~soibag.sim.rim.BagRimSim` (a randomised bag held off-centre,
  narrow and low).

Synthetic point clouds and rim curves with ground truth for perception are in
:mod:`soibag.synthetic`; rendered RGB-D frames come from :class:`soibag.sim.SimDepthCamera`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from soibag._validate import (
    as_rng,
    check_finite_scalar,
    check_int,
    check_positive,
    check_vector,
)
from soibag.ellipse_fit import bagging_soi
from soibag.frames import align_ring, ring_alignment
from soibag.geometry import Box, ellipse_perimeter
from soibag.objects import BaggableObject, catalogue
from soibag.planning import PlannerConfig, RimNode, RimSpace, SOIPlan
from soibag.scene import Scene
from soibag.stable_projection import project_stable

__all__ = [
    "HARD_SCENES",
    "HARD_START",
    "N_X",
    "OBSTACLE",
    "PAPER_OBJECTS",
    "PERIMETER",
    "PlanningCase",
    "bagging_start",
    "check_plan",
    "cluttered_shelf_obstacles",
    "hard_planning_cases",
    "initial_rim",
    "narrow_passage_obstacles",
    "planning_cases",
    "realistic_rim",
    "straight_path_clear",
]

FloatArray = NDArray[np.float64]

#: The paper's bag: rim perimeter ``ω``, metres.
PERIMETER = 0.68
#: Keypoints per rim of the planning cases.
N_X = 16
#: The paper's four objects (Table 2).
PAPER_OBJECTS = ("coffee_box", "canned_pineapple", "grapefruit", "triangular_prism")
#: The obstacle of the Fig. 15j-like scene: beside the coffee box, across the straight path.
OBSTACLE = Box(center=np.array([0.16, 0.0, 0.37]), size=np.array([0.04, 0.12, 0.04]))
#: Names of the scenes of :func:`hard_planning_cases`, in order.
HARD_SCENES = ("narrow_passage", "cluttered_shelf")
# Half-width of the slot of the narrow-passage scene, metres.
_GAP = 0.10
# Tolerance of the "on the manifold" check: project_stable moves a waypoint by at most this.
_MANIFOLD_TOL = 1e-4


def initial_rim(
    obj_bottom_center: ArrayLike,
    perimeter: float,
    n_x: int,
    *,
    drop: float = 0.12,
    offset: ArrayLike = (0.08, 0.0, 0.0),
    sag: float = 0.01,
    ratio: float = 0.9,
    phase: float = 0.0,
) -> FloatArray:
    """A realistic initial rim ``x0``: held open below the object, sagging slightly.

    Parameters
    ----------
    obj_bottom_center : array_like, shape (3,)
        The object's bottom centre, metres (the rim is placed relative to it; up is +z).
    perimeter : float
        The rim's perimeter ``ω``, metres.
    n_x : int
        Number of keypoints, at least 3.
    drop : float, optional
        How far below the bottom the rim's centre is held, metres.
    offset : array_like, shape (3,), optional
        Sideways offset of the rim's centre, metres.
    sag : float, optional
        Depth of the sag between the two grasp points (keypoints ``0`` and ``n_x/2``
        stay, the sides hang by up to ``sag``), metres.
    ratio : float, optional
        Axis ratio of the open rim, in (0, 1].
    phase : float, optional
        Parametric angle of keypoint 0, radians.

    Returns
    -------
    ndarray, shape (n_x, 3)
        Keypoints counter-clockwise about +z, with polygon length close to ``perimeter``
        (the sagging ellipse is rescaled so its dense outline has that length).

    Raises
    ------
    ValueError
        Non-finite or wrongly shaped arguments, a non-positive perimeter, fewer than 3
        keypoints, or a ratio outside (0, 1].
    """
    bottom = check_vector(obj_bottom_center, "obj_bottom_center", 3)
    shift = check_vector(offset, "offset", 3)
    drop = check_finite_scalar(drop, "drop")
    sag = check_finite_scalar(sag, "sag")
    phase = check_finite_scalar(phase, "phase")
    c = bottom + shift - np.array([0.0, 0.0, drop])
    omega = check_positive(perimeter, "perimeter")
    n = check_int(n_x, "n_x", minimum=3)
    r = check_positive(ratio, "ratio")
    if r > 1.0:
        raise ValueError(f"ratio must lie in (0, 1], got {r}")

    def ring(theta: FloatArray, scale: float) -> FloatArray:
        a = scale
        b = r * scale
        z = -sag * np.sin(theta) ** 2
        return np.column_stack([a * np.cos(theta), b * np.sin(theta), z])

    dense = np.linspace(0.0, 2.0 * np.pi, 721)
    unit = ring(dense, 1.0)
    length = float(np.linalg.norm(np.diff(unit, axis=0), axis=1).sum())
    # the sag term does not scale; two fixed-point passes give the scale to 1e-6
    scale = omega / length
    for _ in range(3):
        pts = ring(dense, scale)
        length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        scale *= omega / length
    theta = phase + 2.0 * np.pi * np.arange(n) / n
    out: FloatArray = ring(theta, scale) + c
    return out


def realistic_rim(
    n_x: int = 32,
    perimeter: float = PERIMETER,
    *,
    noise: float = 0.002,
    deform: float = 1.0,
    rng: np.random.Generator | int | None = None,
) -> FloatArray:
    """A noisy, deformed bag rim of roughly the given perimeter.

    Parameters
    ----------
    n_x : int, optional
        Keypoints.
    perimeter : float, optional
        Perimeter of the underlying ellipse, metres.
    noise : float, optional
        Standard deviation of the isotropic Gaussian noise, metres.
    deform : float, optional
        Scale of the low-order deformations (1: up to ~8 mm in plane, ~12 mm sag).
    rng : numpy Generator, int or None, optional
        Randomness.

    Returns
    -------
    ndarray, shape (n_x, 3)
        Keypoints in ring order, metres.

    Raises
    ------
    ValueError
        Fewer than 3 keypoints, a non-positive perimeter, negative noise or deformation.
    """
    n_x = check_int(n_x, "n_x", minimum=3)
    perimeter = check_positive(perimeter, "perimeter")
    noise = check_positive(noise, "noise", allow_zero=True)
    deform = check_positive(deform, "deform", allow_zero=True)
    gen = as_rng(rng)
    ratio = gen.uniform(0.55, 1.0)
    a = perimeter / (np.pi * (1.0 + ratio) * 1.0)
    b = ratio * a
    # rescale to the exact perimeter
    scale = perimeter / ellipse_perimeter(a, b)
    a, b = a * scale, b * scale
    # uneven spacing: jittered parametric angles
    base = np.arange(n_x) * (2.0 * np.pi / n_x) + gen.uniform(0.0, 2.0 * np.pi)
    theta = base + gen.uniform(-0.3, 0.3, n_x) * (2.0 * np.pi / n_x)
    radial = np.zeros(n_x)
    sag = np.zeros(n_x)
    for order in (2, 3, 4):
        amp = deform * gen.normal(0.0, 0.004 / order)
        radial += amp * np.cos(order * theta + gen.uniform(0.0, 2.0 * np.pi))
    for order in (1, 2):
        amp = deform * gen.normal(0.0, 0.008 / order)
        sag += amp * np.cos(order * theta + gen.uniform(0.0, 2.0 * np.pi))
    ex = (a + radial) * np.cos(theta)
    ey = (b + radial) * np.sin(theta)
    local = np.column_stack([ex, ey, sag])
    rot = Rotation.from_rotvec(gen.normal(0.0, 0.35, 3)).as_matrix()
    center = np.array([0.0, 0.0, 0.5]) + gen.normal(0.0, 0.05, 3)
    pts: FloatArray = local @ rot.T + center + gen.normal(0.0, noise, (n_x, 3))
    return pts


@dataclass(frozen=True, eq=False)
class PlanningCase:
    """One benchmark scene.

    Attributes
    ----------
    name : str
        Scene name.
    scene : Scene
        Object and obstacles.
    x_dagger, x_star : ndarray, shape (n_x, 3)
        Bagging and goal SOIs, metres.
    start : callable
        ``start(seed) -> x0 (n_x, 3)``: the initial rim of trial ``seed``.
    """

    name: str
    scene: Scene
    x_dagger: FloatArray
    x_star: FloatArray
    start: Callable[[int], FloatArray]


def planning_cases(n_x: int = N_X) -> list[PlanningCase]:
    """The five planning scenes of the benchmark (four objects, one obstacle scene).

    The paper's four objects (coffee box, canned pineapple, grapefruit, triangular prism),
    each bagged from an initial rim held open 10–15 cm below it and offset sideways in a
    direction drawn from the seed, and one obstacle scene after the paper's Fig. 15j: the
    coffee box with :data:`OBSTACLE` beside it, which blocks the straight deformation from
    a fixed initial rim.  ``x†`` and ``x*`` come from
    :func:`soibag.ellipse_fit.bagging_soi` (``ω = 0.68`` m, ``γ = 0.05`` m); every start
    is aligned to ``x†`` and collision-free.

    Parameters
    ----------
    n_x : int, optional
        Keypoints per rim, at least 3.

    Returns
    -------
    list of PlanningCase

    Raises
    ------
    ValueError
        Fewer than 3 keypoints.
    """
    n_x = check_int(n_x, "n_x", minimum=3)
    cat = catalogue()
    cases: list[PlanningCase] = []

    def make_start(
        bottom: FloatArray, x_dagger: FloatArray, scene: Scene, fixed: bool
    ) -> Callable[[int], FloatArray]:
        def start(seed: int) -> FloatArray:
            rng = np.random.default_rng(1000 + seed)
            for _ in range(100):
                if fixed:
                    offset, drop = np.array([0.08, 0.0, 0.0]), 0.12
                else:
                    ang = float(rng.uniform(0.0, 2.0 * math.pi))
                    dist = float(rng.uniform(0.04, 0.10))
                    offset = dist * np.array([math.cos(ang), math.sin(ang), 0.0])
                    drop = float(rng.uniform(0.10, 0.15))
                x0 = initial_rim(
                    bottom,
                    PERIMETER,
                    n_x,
                    drop=drop,
                    offset=offset,
                    ratio=float(rng.uniform(0.8, 1.0)),
                )
                x0 = align_ring(x0, x_dagger)
                if scene.rim_clear(x0):
                    return x0
            raise RuntimeError("no collision-free start found")  # pragma: no cover

        return start

    for name in PAPER_OBJECTS:
        obj = cat[name]
        soi = bagging_soi(obj.bottom_vertices(), PERIMETER, n_x)
        scene = Scene(obj)
        bottom = np.array([*obj.centroid[:2], obj.bottom_height])
        cases.append(
            PlanningCase(
                name,
                scene,
                soi.x_dagger,
                soi.x_star,
                make_start(bottom, soi.x_dagger, scene, False),
            )
        )
    obj = cat["coffee_box"]
    soi = bagging_soi(obj.bottom_vertices(), PERIMETER, n_x)
    scene = Scene(obj, [OBSTACLE])
    bottom = np.array([*obj.centroid[:2], obj.bottom_height])
    cases.append(
        PlanningCase(
            "coffee_box+obstacle",
            scene,
            soi.x_dagger,
            soi.x_star,
            make_start(bottom, soi.x_dagger, scene, True),
        )
    )
    return cases


def _seeded_start(
    bottom: FloatArray,
    x_dagger: FloatArray,
    scene: Scene,
    n_x: int,
    draw: Callable[[np.random.Generator], tuple[FloatArray, float, float]],
    salt: int,
) -> Callable[[int], FloatArray]:
    """``start(seed)``: the first collision-free initial rim of ``draw``'s proposals.

    ``draw(rng) -> (offset (3,), drop, ratio)`` proposes an initial rim (see
    :func:`initial_rim`); proposals are drawn from ``default_rng(salt + seed)`` until one
    is clear of ``scene`` (at most 100: the scenes are built so nearly every one is).
    """

    def start(seed: int) -> FloatArray:
        seed = check_int(seed, "seed", minimum=0)
        rng = np.random.default_rng(salt + seed)
        for _ in range(100):
            offset, drop, ratio = draw(rng)
            x0 = initial_rim(bottom, PERIMETER, n_x, drop=drop, offset=offset, ratio=ratio)
            x0 = align_ring(x0, x_dagger)
            if scene.rim_clear(x0):
                return x0
        raise RuntimeError("no collision-free start found")  # pragma: no cover

    return start


def _wall(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> Box:
    """An axis-aligned box from its lowest and highest corners, metres."""
    a, b = np.array(lo), np.array(hi)
    return Box(center=0.5 * (a + b), size=b - a)


def narrow_passage_obstacles() -> tuple[Box, ...]:
    """The two walls of the ``"narrow_passage"`` scene (around the coffee box at the origin).

    Two 8 cm tall walls below the coffee box leave a slot 20 cm wide (``|y| < 0.10`` m,
    ``0.30 < z < 0.38`` m) through which the rim and the bag hanging from it must rise:
    the coffee box's bagging SOI (``|y| ≤ 0.092`` m) fits with 8 mm to spare on each
    side, a round rim of ``ω = 0.68`` m (21.6 cm across) does not — the rim must squeeze
    into an ellipse to pass.

    Returns
    -------
    tuple of Box
        The two walls (``+y``, then ``−y``).
    """
    return (
        _wall((-0.25, _GAP, 0.30), (0.25, _GAP + 0.10, 0.38)),
        _wall((-0.25, -_GAP - 0.10, 0.30), (0.25, -_GAP, 0.38)),
    )


def cluttered_shelf_obstacles() -> tuple[Box, ...]:
    """The shelf of the ``"cluttered_shelf"`` scene (around the canned pineapple at the origin).

    A shelf compartment open below and, above a front rail, at the front (``−y``): a board
    above the object (``z`` 0.53–0.55 m), side walls at ``|x| ≥ 0.16`` m, a back wall at
    ``y ≥ 0.16`` m, the front rail across the compartment (``−0.17 ≤ y ≤ −0.13`` m,
    ``z`` 0.28–0.31 m, under which the rim must pass) and two clutter boxes in the back
    corners beside the object (clear of its bagging SOI, in the way of detours).

    Returns
    -------
    tuple of Box
        Board, left, right and back walls, the front rail, then the two clutter boxes.
    """
    return (
        _wall((-0.25, -0.30, 0.53), (0.25, 0.20, 0.55)),  # board above
        _wall((-0.25, -0.30, 0.22), (-0.16, 0.20, 0.53)),  # left wall
        _wall((0.16, -0.30, 0.22), (0.25, 0.20, 0.53)),  # right wall
        _wall((-0.16, 0.16, 0.22), (0.16, 0.20, 0.53)),  # back wall
        _wall((-0.16, -0.17, 0.28), (0.16, -0.13, 0.31)),  # front rail
        _wall((-0.16, 0.0, 0.12), (0.16, 0.16, 0.165)),  # low clutter below the object
        _wall((0.12, 0.10, 0.30), (0.16, 0.16, 0.42)),  # clutter, back right
        _wall((-0.16, 0.10, 0.30), (-0.12, 0.16, 0.42)),  # clutter, back left
    )


def hard_planning_cases(n_x: int = N_X) -> list[PlanningCase]:
    """Two harder planning scenes where greedy and tangent-space planners are tested.

    * ``"narrow_passage"``: the coffee box above the slot of
      :func:`narrow_passage_obstacles`; the initial rim is held 12–14 cm below the
      object and 10–14 cm to one side (side drawn from the seed), under a wall, so the
      straight deformation toward ``x†`` runs into the wall's underside: the rim must
      first move under the slot, squeeze, and rise through it.
    * ``"cluttered_shelf"``: the canned pineapple in the shelf compartment of
      :func:`cluttered_shelf_obstacles`; the initial rim is held 13–15 cm below and
      12–15 cm in front of the object, under the front rail, so the straight deformation
      toward ``x†`` runs into the rail: the rim must first move back under the object,
      below the rail, then rise between the clutter boxes.

    ``x†`` and ``x*`` come from :func:`soibag.ellipse_fit.bagging_soi` (``ω = 0.68`` m,
    ``γ = 0.05`` m) and are collision-free; every start is seeded, aligned to ``x†`` and
    collision-free.  The scenes are separate from :func:`planning_cases` so the figures of
    the paper's Table 2 scenes stay as they are.

    Parameters
    ----------
    n_x : int, optional
        Keypoints per rim, at least 3.

    Returns
    -------
    list of PlanningCase
        In the order of :data:`HARD_SCENES`.

    Raises
    ------
    ValueError
        Fewer than 3 keypoints.
    """
    n_x = check_int(n_x, "n_x", minimum=3)
    cat = catalogue()
    cases: list[PlanningCase] = []

    def passage(rng: np.random.Generator) -> tuple[FloatArray, float, float]:
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        offset = np.array([rng.uniform(-0.03, 0.03), side * rng.uniform(0.10, 0.14), 0.0])
        return offset, float(rng.uniform(0.12, 0.14)), float(rng.uniform(0.85, 1.0))

    def shelf(rng: np.random.Generator) -> tuple[FloatArray, float, float]:
        offset = np.array([rng.uniform(-0.02, 0.02), -rng.uniform(0.12, 0.15), 0.0])
        return offset, float(rng.uniform(0.13, 0.15)), float(rng.uniform(0.85, 1.0))

    layouts = (
        ("narrow_passage", "coffee_box", narrow_passage_obstacles(), passage, 2000),
        ("cluttered_shelf", "canned_pineapple", cluttered_shelf_obstacles(), shelf, 3000),
    )
    for name, obj_name, boxes, draw, salt in layouts:
        obj = cat[obj_name]
        soi = bagging_soi(obj.bottom_vertices(), PERIMETER, n_x)
        scene = Scene(obj, boxes)
        bottom = np.array([*obj.centroid[:2], obj.bottom_height])
        cases.append(
            PlanningCase(
                name,
                scene,
                soi.x_dagger,
                soi.x_star,
                _seeded_start(bottom, soi.x_dagger, scene, n_x, draw, salt),
            )
        )
    return cases


def straight_path_clear(case: PlanningCase, seed: int, config: PlannerConfig | None = None) -> bool:
    """Whether the straight deformation ``x0 → x† → x*`` of trial ``seed`` is collision-free.

    Where it is, the first goal-directed extension of any of the planners reaches the goal
    and no planner can fail: the measure of how much a scene asks of a planner.

    Parameters
    ----------
    case : PlanningCase
        The scene (``case.start(seed)`` is ``x0``).
    seed : int
        The trial, non-negative.
    config : PlannerConfig, optional
        Projection settings and the edge-check spacing (default ``PlannerConfig()``).

    Returns
    -------
    bool
        Both straight keypoint interpolations between the projected ``x0``, ``x†`` and
        ``x*`` (``x†`` and ``x*`` in ``x0``'s keypoint order) are collision-free, checked
        as a tree edge is (:meth:`soibag.planning.RimSpace.edge_valid`, every half
        ``max_keypoint_step``); ``False`` when an end cannot be projected or collides.

    Raises
    ------
    TypeError
        ``case`` not a PlanningCase, ``config`` not a PlannerConfig.
    ValueError
        A negative or non-integer seed.
    """
    if not isinstance(case, PlanningCase):
        raise TypeError(f"case must be a PlanningCase, got {type(case).__name__}")
    seed = check_int(seed, "seed", minimum=0)
    if config is None:
        config = PlannerConfig()
    if not isinstance(config, PlannerConfig):
        raise TypeError(f"config must be a PlannerConfig, got {type(config).__name__}")
    x0 = case.start(seed)
    space = RimSpace(PERIMETER, case.scene, config)
    shift, rev = ring_alignment(case.x_dagger, x0)
    ends = [x0] + [
        np.roll(x[::-1] if rev else x, -shift, axis=0) for x in (case.x_dagger, case.x_star)
    ]
    nodes = [space.project(RimNode(x)) for x in ends]
    if any(q is None or not space.valid(q) for q in nodes):
        return False
    a, b, c = (q for q in nodes if q is not None)
    return space.edge_valid(a, b) and space.edge_valid(b, c)


def check_plan(
    plan: SOIPlan, scene: Scene, config: PlannerConfig, *, perimeter: float = PERIMETER
) -> tuple[bool, str]:
    """Check a successful plan's waypoints: collision-free, on the manifold, small steps.

    Parameters
    ----------
    plan : SOIPlan
        A plan with ``success``.
    scene : Scene
        The scene it was planned in.
    config : PlannerConfig
        Its configuration (step limit, C4 tolerance).
    perimeter : float, optional
        The rim's perimeter ``ω``, metres.

    Returns
    -------
    ok : bool
    why : str
        The first failed check, or ``""``.

    Notes
    -----
    Each waypoint must be collision-free, on the stable manifold (``project_stable``
    returns it within 0.1 mm, C4 met) and within ``max_keypoint_step`` of its neighbour.
    """
    w = plan.waypoints
    if w.shape[0] < 2:
        return False, "fewer than two waypoints"
    steps = np.linalg.norm(np.diff(w, axis=0), axis=2).max(axis=1)
    if float(steps.max()) > config.max_keypoint_step + 1e-12:
        return False, f"step {steps.max():.4f} m"
    for k, x in enumerate(w):
        if not scene.rim_clear(x):
            return False, f"waypoint {k} in collision ({scene.collision(x)})"
        proj = config.projection
        res = project_stable(x, perimeter, lambda4=proj.lambda4, lambda5=proj.lambda5)
        if abs(res.perimeter_ratio - 1.0) > proj.lambda4:
            return False, f"waypoint {k} breaks C4"
        if float(np.linalg.norm(res.x - x, axis=1).max()) > _MANIFOLD_TOL:
            return False, f"waypoint {k} is off the stable manifold"
    return True, ""


#: Ranges of the hard bagging start (issue 9): the rim's centre off the object's axis by
#: ``offset`` (m) in a uniformly random horizontal direction, the two grasps
#: ``separation`` (m) apart, the rim's centre ``depth`` (m) below the object's bottom.
HARD_START: dict[str, tuple[float, float]] = {
    "offset": (0.05, 0.08),
    "separation": (0.13, 0.18),
    "depth": (0.12, 0.18),
}


def bagging_start(
    obj: BaggableObject,
    rng: np.random.Generator | int | None = None,
    *,
    randomise_bag: bool = True,
) -> dict[str, Any]:
    """A hard start for bagging ``obj``: keyword arguments of ``BagRimSim``.

    The held rim starts off-centre by 5–8 cm in a random horizontal direction, with the
    grasps only 13–18 cm apart (so the rim hangs as a narrow loop instead of being held
    open) and 12–18 cm below the object's bottom (:data:`HARD_START`).  From such a start
    a straight raise does not bag the object: the rim must first be re-centred and
    widened (pre-bagging), then raised (bagging).

    Parameters
    ----------
    obj : BaggableObject
        The object to bag; its centroid and bottom height place the start.
    rng : numpy.random.Generator or int or None, optional
        Source of the start and (with ``randomise_bag``) of the bag's physical
        parameters.
    randomise_bag : bool, optional
        Also draw the bag from ``BagRimSim``'s population (its ``rng`` argument:
        perimeter ±2 %, stiffness ×/÷ 2, weight ±30 %, friction 0.1–0.6).

    Returns
    -------
    dict
        ``obj``, ``center`` (ndarray (3,), m), ``separation`` (float, m) and, with
        ``randomise_bag``, ``rng`` (a seed drawn from ``rng``): pass as
        ``BagRimSim(**start)``.
    """
    if not isinstance(obj, BaggableObject):
        raise TypeError(f"obj must be a BaggableObject, got {type(obj).__name__}")
    gen = as_rng(rng)
    angle = gen.uniform(0.0, 2.0 * math.pi)
    offset = gen.uniform(*HARD_START["offset"])
    separation = gen.uniform(*HARD_START["separation"])
    depth = gen.uniform(*HARD_START["depth"])
    centre = np.asarray(obj.centroid, dtype=np.float64).copy()
    centre[:2] += offset * np.array([math.cos(angle), math.sin(angle)])
    centre[2] = obj.bottom_height - check_positive(depth, "depth")
    out: dict[str, Any] = {"obj": obj, "center": centre, "separation": float(separation)}
    if randomise_bag:
        out["rng"] = int(gen.integers(0, 2**31 - 1))
    return out
