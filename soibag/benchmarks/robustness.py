"""The closed loop on generated objects under injected faults: ``soibag bench robustness``.

A population of :func:`soibag.benchmarks.population.run_population` bags the paper's four
objects under perfect knowledge.  This benchmark asks how far that carries: it bags
*generated* objects (:func:`generate_objects`: boxes, cylinders and regular n-gon prisms,
from the paper's sizes up to the largest the 0.68 m bag can enclose, turned about ``z``
and placed off the origin) from the hard starts of :func:`soibag.scenarios.bagging_start`,
each under a set of *faults* the trial injects:

* :class:`NoFault` (``"none"``): the reference;
* :class:`CameraPoseError` (``"camera"``): the camera renders from its true pose but
  reports a ``T_world_camera`` off by up to 2 cm and 2° (:class:`PoseErrorCamera`);
* :class:`PerimeterError` (``"perimeter"``): the task is told a perimeter 5 % too long
  or too short, the simulated bag unchanged;
* :class:`UnknownPerimeter` (``"unknown_perimeter"``): the task is told no perimeter
  (``perimeter=None``): the loop measures it at the first frame
  (:mod:`soibag.loop.perimeter`);
* :class:`GraspSlipFault` (``"slip"``): one grasp slips 1 cm down at a given simulator
  step (:class:`soibag.sim.rim.GraspSlip`);
* :class:`SideCamera` (``"side_camera"``): a second camera beside the scene
  (:func:`soibag.sim.camera.side_camera_pose`), its rim cloud fused with the top-down
  one's by :func:`~soibag.loop.run_bagging` — not a fault but the remedy for an object
  that hides the rim from above.

Success is the simulator's ground truth
(:func:`~soibag.benchmarks.closed_loop.ground_truth_verdict`); the loop's own verdict from
the camera stands beside it, and a run the loop called bagged that the ground truth does
not is a *false success*, counted and listed per class (object kind × fault).

Seeds.  Object ``i`` of :func:`generate_objects` with ``rng=seed``; its start ``j`` has
three seeds drawn from ``numpy.random.SeedSequence((seed, i, j))``: the start and the
bag (:func:`~soibag.scenarios.bagging_start`), the camera noise and the planner, and the
fault's own draws.  Every fault of one start uses the same three, so the faults of a
class are compared on the same objects, starts and bags (paired).  Each trial is a
function of its :class:`RobustnessStart` alone, so a process pool runs the same trials as
a serial run (the same counts, up to the loop's wall-clock budgets on a starved CPU: see
:func:`run_robustness_trial`).

Sizes.  The largest object of a shape is found by :func:`size_limit`: its outline is
scaled up until :func:`~soibag.ellipse_fit.bagging_soi` (ω = 0.68 m, the paper's
experiment bounds) raises :class:`~soibag.errors.InfeasibleError`, then bisected; sizes
are drawn uniformly between the paper's object and that limit (times ``max_scale``).
"""

from __future__ import annotations

import concurrent.futures
import functools
import json
import math
import statistics
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from soibag._format import summary_repr
from soibag._validate import as_rng, check_int, check_points, check_positive, check_vector
from soibag.benchmarks.closed_loop import ground_truth_verdict
from soibag.benchmarks.executors import RAISED, error_text, run_jobs
from soibag.benchmarks.report import format_table
from soibag.benchmarks.table2 import wilson_interval
from soibag.ellipse_fit import LAMBDAS_EXPERIMENT, bagging_soi
from soibag.errors import InfeasibleError, PerimeterWarning
from soibag.hardware.protocols import DepthCamera, RGBDFrame
from soibag.loop import BaggingTask, GuardConfig, LoopConfig, judge_bagging, run_bagging
from soibag.objects import CATALOGUE_BOTTOM, BaggableObject
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim, SimDepthCamera
from soibag.sim.camera import side_camera_pose
from soibag.sim.rim import GraspSlip

__all__ = [
    "FAULTS",
    "KINDS",
    "PAPER_SIZES",
    "CameraPoseError",
    "ClassCount",
    "Fault",
    "FaultSetup",
    "GeneratedObject",
    "GraspSlipFault",
    "NoFault",
    "ObjectSpec",
    "PerimeterError",
    "PoseErrorCamera",
    "Robustness",
    "RobustnessStart",
    "RobustnessTrial",
    "SideCamera",
    "UnknownPerimeter",
    "generate_object_specs",
    "generate_objects",
    "make_fault",
    "robustness_starts",
    "run_robustness",
    "run_robustness_trial",
    "size_limit",
]

FloatArray = NDArray[np.float64]

#: The bag's perimeter the generated objects must fit, m (the paper's bag).
PERIMETER = 0.68
#: Keypoints of the task's SOI (:class:`~soibag.loop.BaggingTask`'s default).
N_X = 32
#: The lift ``γ`` of the task, m (the ground truth's height test is ``γ/2``).
GAMMA = 0.05
#: Object kinds :func:`generate_objects` knows.
KINDS: tuple[str, ...] = ("box", "cylinder", "prism")
#: Sides of a cylinder's polygonal outline (its mesh is a 64-gon prism).
CYLINDER_SIDES = 64
#: The smallest size drawn per kind, m: the paper's objects (the catalogue's coffee box
#: 10 × 6 cm — its long side; the canned pineapple's radius 4.2 cm; the triangular prism's
#: 12 cm side as a circumradius 12/√3 cm).  The grapefruit (radius 5.5 cm) lies inside
#: the cylinders' range.
PAPER_SIZES: Mapping[str, float] = MappingProxyType(
    {"box": 0.10, "cylinder": 0.042, "prism": 0.12 / math.sqrt(3.0)}
)
#: Range of a box's aspect ratio (short side / long side; the coffee box: 0.6).
ASPECT_RANGE = (0.4, 1.0)
#: Range of an object's height, m (the paper's objects: 10–16 cm).
HEIGHT_RANGE = (0.08, 0.16)
#: Range of an n-gon prism's number of sides.
SIDES_RANGE = (3, 8)


# --------------------------------------------------------------------------------------------
# Generated objects
# --------------------------------------------------------------------------------------------


def _outline(kind: str, size: float, aspect: float, sides: int) -> FloatArray:
    """The bottom outline's corners about its centre, counter-clockwise, unrotated, (k, 2) m."""
    if kind == "box":
        hx, hy = 0.5 * size, 0.5 * aspect * size
        return np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    ang = 2.0 * np.pi * np.arange(sides) / sides
    out: FloatArray = size * np.column_stack([np.cos(ang), np.sin(ang)])
    return out


def _feasible(xy: FloatArray, perimeter: float, n_x: int) -> bool:
    vertices = np.column_stack([xy, np.full(xy.shape[0], CATALOGUE_BOTTOM[2])])
    try:
        lam = LAMBDAS_EXPERIMENT
        bagging_soi(
            vertices,
            perimeter,
            n_x,
            lambda1=lam.lambda1,
            lambda2=lam.lambda2,
            lambda3=lam.lambda3,
        )
    except InfeasibleError:
        return False
    return True


@functools.lru_cache(maxsize=256)
def _size_limit(
    kind: str, aspect: float, sides: int, perimeter: float, n_x: int, tol: float
) -> float:
    lo = 0.5 * PAPER_SIZES[kind]
    if not _feasible(_outline(kind, lo, aspect, sides), perimeter, n_x):
        raise InfeasibleError(
            f"a {kind} of size {lo:.4f} m has no bagging SOI of perimeter {perimeter} m"
        )
    hi = 2.0 * lo
    while _feasible(_outline(kind, hi, aspect, sides), perimeter, n_x):
        lo, hi = hi, 2.0 * hi
        if hi > 10.0 * perimeter:  # pragma: no cover - an outline always outgrows the bag
            raise RuntimeError("no feasibility limit found")
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if _feasible(_outline(kind, mid, aspect, sides), perimeter, n_x):
            lo = mid
        else:
            hi = mid
    return lo


def size_limit(
    kind: str,
    *,
    aspect: float = 1.0,
    sides: int | None = None,
    perimeter: float = PERIMETER,
    n_x: int = N_X,
    tol: float = 2e-4,
) -> float:
    """The largest size of a shape the bag can enclose: the feasibility limit of its SOI.

    The shape's bottom outline (a box's rectangle, a cylinder's 64-gon, a regular
    n-gon) is scaled up from half the paper's size (:data:`PAPER_SIZES`), doubling until
    :func:`soibag.ellipse_fit.bagging_soi` (the paper's experiment bounds
    :data:`~soibag.ellipse_fit.LAMBDAS_EXPERIMENT`) raises
    :class:`~soibag.errors.InfeasibleError`, then bisected to ``tol``.  The returned size
    is the feasible end of the last bracket.  The limit does not depend on the outline's
    rotation or position (C1–C3 do not), so it holds for every placement.

    Parameters
    ----------
    kind : str
        ``"box"``, ``"cylinder"`` or ``"prism"``.
    aspect : float, optional
        A box's short side over its long side, in (0, 1]; ignored otherwise.
    sides : int, optional
        A prism's number of sides (at least 3); a cylinder's outline has
        :data:`CYLINDER_SIDES`; ignored for a box.  Default 3 for a prism.
    perimeter : float, optional
        The bag's perimeter ``ω``, m.
    n_x : int, optional
        Keypoints of the SOI.
    tol : float, optional
        Width of the final bracket, m.

    Returns
    -------
    float
        The box's long side, the cylinder's radius or the prism's circumradius, m.

    Raises
    ------
    ValueError
        An unknown kind or a bad number.
    InfeasibleError
        Not even half the paper's size fits the bag (a perimeter far too small).

    Notes
    -----
    With ``ω = 0.68`` m: a regular n-gon's circumradius (any ``n``, the cylinder's radius
    too) up to 9.98 cm, ``√λ1`` times the radius ``ω/2π`` of the round rim; a box's long
    side from 14.1 cm (square) to 19.0 cm (aspect 0.5).
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    a = check_positive(aspect, "aspect")
    if a > 1.0:
        raise ValueError(f"aspect must be in (0, 1], got {a}")
    if kind == "cylinder":
        n = CYLINDER_SIDES
    elif kind == "prism":
        n = 3 if sides is None else check_int(sides, "sides", minimum=3)
    else:
        n = 4
    return _size_limit(
        kind,
        a if kind == "box" else 1.0,
        n,
        check_positive(perimeter, "perimeter"),
        check_int(n_x, "n_x", minimum=3),
        check_positive(tol, "tol"),
    )


@dataclass(frozen=True, repr=False)
class ObjectSpec:
    """A generated object, as numbers: :meth:`build` makes the :class:`BaggableObject`.

    Attributes
    ----------
    name : str
        ``"03-box"``, ``"04-cylinder"``, ``"05-prism6"``: index and shape.
    kind : str
        ``"box"``, ``"cylinder"`` or ``"prism"``.
    size : float
        The box's long side, the cylinder's radius, the prism's circumradius, m.
    aspect : float
        A box's short side over its long side (1 for the others).
    sides : int
        Corners of the outline: 4 for a box, :data:`CYLINDER_SIDES` for a cylinder,
        ``n`` for an n-gon prism.
    height : float
        Extent along ``z``, m.
    angle : float
        Rotation about ``z``, radians (the box's long side, the polygon's first corner
        from ``+x``).
    offset : tuple of float
        Horizontal position ``(x, y)`` of the bottom centre, m (the catalogue's objects
        stand at the origin).
    bottom : float
        Height of the bottom face, m (the catalogue's, :data:`soibag.objects.CATALOGUE_BOTTOM`).
    limit : float
        :func:`size_limit` of this shape, m (``size / limit`` is how close it comes to
        the largest the bag encloses).
    """

    name: str
    kind: str
    size: float
    aspect: float
    sides: int
    height: float
    angle: float
    offset: tuple[float, float]
    bottom: float
    limit: float

    __repr__ = summary_repr

    @property
    def rotation(self) -> FloatArray:
        """The rotation about ``z`` by :attr:`angle`, (3, 3)."""
        out: FloatArray = Rotation.from_rotvec([0.0, 0.0, self.angle]).as_matrix()
        return out

    @property
    def centre(self) -> FloatArray:
        """The centre of the object (of its bounding prism), (3,) m."""
        return np.array([*self.offset, self.bottom + 0.5 * self.height])

    def local_outline(self) -> FloatArray:
        """The outline's corners about the centre before the rotation, (sides, 2) m."""
        return _outline(self.kind, self.size, self.aspect, self.sides)

    def outline(self) -> FloatArray:
        """The closed-form bottom outline, counter-clockwise, in world coordinates.

        Returns
        -------
        ndarray, shape (sides, 3)
            The corners of the bottom face, m, at the catalogue's bottom height
            (:data:`soibag.objects.CATALOGUE_BOTTOM`): a box's ``R(angle)·(±a/2, ±b/2)``,
            an n-gon's ``R·(cos(angle + 2πk/n), sin(angle + 2πk/n))``, plus the offset.
        """
        c, s = math.cos(self.angle), math.sin(self.angle)
        xy = self.local_outline() @ np.array([[c, s], [-s, c]]) + np.asarray(self.offset)
        return np.column_stack([xy, np.full(self.sides, self.bottom)])

    def describe(self) -> str:
        """The object in words: ``"box 14.2 × 8.5 × 12.0 cm, 37°, 0.83 of the limit"``."""
        cm = 100.0
        if self.kind == "box":
            shape = f"box {cm * self.size:.1f} × {cm * self.aspect * self.size:.1f}"
        elif self.kind == "cylinder":
            shape = f"cylinder ⌀ {2 * cm * self.size:.1f}"
        else:
            shape = f"{self.sides}-gon prism R {cm * self.size:.1f}"
        return (
            f"{shape} × {cm * self.height:.1f} cm, {math.degrees(self.angle):.0f}°, "
            f"{self.size / self.limit:.2f} of the limit"
        )

    def build(self) -> GeneratedObject:
        """The object: the outline extruded up by :attr:`height`.

        Returns
        -------
        GeneratedObject
            Named :attr:`name`, a convex watertight mesh with the exact analytic distance
            of the same prism; its :meth:`~BaggableObject.bottom_vertices` are
            :meth:`outline` (up to the starting corner).
        """
        bottom = self.outline()
        top = bottom + np.array([0.0, 0.0, self.height])
        mesh = trimesh.convex.convex_hull(np.vstack([bottom, top]))
        return GeneratedObject(self.name, mesh, spec=self)


def _polygon_sdf(poly: FloatArray, xy: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Signed distance (N,) to a convex counter-clockwise polygon (k, 2) and its gradient (N, 2)."""
    e = np.roll(poly, -1, axis=0) - poly
    e_len2 = np.sum(e * e, axis=1)
    outward = np.column_stack([e[:, 1], -e[:, 0]]) / np.sqrt(e_len2)[:, None]
    rel = xy[:, None, :] - poly[None, :, :]  # (N, k, 2): small, k is the number of edges
    t = np.clip(np.einsum("nkd,kd->nk", rel, e) / e_len2, 0.0, 1.0)
    diff = rel - t[:, :, None] * e[None, :, :]
    dist = np.sqrt(np.sum(diff * diff, axis=2))
    plane = np.einsum("nkd,kd->nk", rel, outward)
    rows = np.arange(xy.shape[0])
    j = np.argmin(dist, axis=1)
    dmin = dist[rows, j]
    inside = np.all(plane <= 0.0, axis=1)
    # inside a convex polygon the nearest boundary point is the foot on the nearest edge line
    d = np.where(inside, np.max(plane, axis=1), dmin)
    safe = np.where(dmin > 0.0, dmin, 1.0)
    g = diff[rows, j] / safe[:, None]
    use_n = inside | (dmin == 0.0)
    g[use_n] = outward[np.argmax(plane[use_n], axis=1)]
    return d, g


@dataclass(frozen=True, eq=False, repr=False)
class GeneratedObject(BaggableObject):
    """A generated object (:meth:`ObjectSpec.build`): a mesh with its exact analytic distance.

    Parameters
    ----------
    name : str
        As :class:`~soibag.objects.BaggableObject`.
    mesh : trimesh.Trimesh
        The prism's mesh, world coordinates, m.
    up : array_like, shape (3,), optional
        Must be ``+z`` (the default): the prism stands upright.
    spec : ObjectSpec
        The numbers it was built from (keyword only).

    Notes
    -----
    A :class:`~soibag.objects.BaggableObject` whose :meth:`signed_distance_and_normal` is
    the exact distance of the extruded convex polygon of ``spec`` (the mesh's own
    shape), evaluated in closed form instead of by trimesh's mesh queries — the
    simulator's contact model and the planner's collision checks call it every step.
    """

    spec: ObjectSpec | None = field(default=None, kw_only=True)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.spec, ObjectSpec):
            raise TypeError(f"spec must be an ObjectSpec, got {type(self.spec).__name__}")
        if not np.allclose(self.up, (0.0, 0.0, 1.0)):
            raise ValueError("a generated object stands upright (up = +z)")

    @property
    def has_analytic_distance(self) -> bool:
        """Always: the prism's distance is evaluated in closed form."""
        return True

    def signed_distance_and_normal(self, points: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Signed distance to the prism's surface and its unit outward gradient.

        Parameters
        ----------
        points : array_like, shape (N, 3)
            Query points, world coordinates, metres.

        Returns
        -------
        distance : ndarray, shape (N,)
            Metres; positive outside, negative inside, zero on the surface.
        normal : ndarray, shape (N, 3)
            Unit vector along which the distance grows fastest (outward).
        """
        p = check_points(points, "points", min_points=0)
        spec = self.spec
        if p.shape[0] == 0 or spec is None:
            return np.zeros(p.shape[0]), np.zeros((p.shape[0], 3))
        rot = spec.rotation
        local = (p - spec.centre) @ rot
        d2, g2 = _polygon_sdf(spec.local_outline(), local[:, :2])
        dz = np.abs(local[:, 2]) - 0.5 * spec.height
        q1 = np.maximum(d2, 0.0)
        q2 = np.maximum(dz, 0.0)
        out = np.hypot(q1, q2)
        d = out + np.minimum(np.maximum(d2, dz), 0.0)
        is_out = out > 0.0
        safe = np.where(is_out, out, 1.0)
        side = d2 >= dz  # inside: the nearer of the side and the cap
        w1 = np.where(is_out, q1 / safe, side)
        w2 = np.where(is_out, q2 / safe, ~side)
        n = np.empty_like(p)
        n[:, :2] = w1[:, None] * g2
        n[:, 2] = np.where(local[:, 2] >= 0.0, w2, -w2)
        return d, n @ rot.T

    def translated(self, offset: ArrayLike) -> GeneratedObject:
        """A copy moved by ``offset``.

        Parameters
        ----------
        offset : array_like, shape (3,)
            Translation, metres.

        Returns
        -------
        GeneratedObject
        """
        off = check_vector(offset, "offset", 3)
        spec = self.spec
        if spec is None:  # pragma: no cover - __post_init__ refuses it
            raise TypeError("a GeneratedObject needs its spec")
        moved = replace(
            spec,
            offset=(spec.offset[0] + float(off[0]), spec.offset[1] + float(off[1])),
            bottom=spec.bottom + float(off[2]),
        )
        return moved.build()


def generate_object_specs(
    n: int,
    *,
    rng: np.random.Generator | int | None,
    kinds: Sequence[str] = KINDS,
    max_scale: float = 1.0,
    max_offset: float = 0.03,
) -> tuple[ObjectSpec, ...]:
    """``n`` random baggable shapes, as :class:`ObjectSpec` (see :func:`generate_objects`).

    Parameters
    ----------
    n : int
        Number of objects, at least 1.
    rng : numpy.random.Generator or int or None
        Source of every draw (a seed makes the objects reproducible).
    kinds : sequence of str, optional
        Kinds to cycle through (object ``i`` is ``kinds[i % len(kinds)]``).
    max_scale : float, optional
        The largest size drawn as a fraction of the shape's :func:`size_limit`, in (0, 1].
    max_offset : float, optional
        The largest horizontal distance of the bottom centre from the origin, m.

    Returns
    -------
    tuple of ObjectSpec
    """
    n = check_int(n, "n", minimum=1)
    if isinstance(kinds, str) or not kinds:
        raise ValueError("kinds must be a non-empty sequence of kind names")
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        raise ValueError(f"unknown kind(s) {', '.join(map(repr, unknown))}; known: {KINDS}")
    scale = check_positive(max_scale, "max_scale")
    if scale > 1.0:
        raise ValueError(f"max_scale must be in (0, 1] (1: the feasibility limit), got {scale}")
    if not (math.isfinite(max_offset) and max_offset >= 0.0):
        raise ValueError(f"max_offset must be a finite distance >= 0 (m), got {max_offset}")
    gen = as_rng(rng)
    bottom = float(CATALOGUE_BOTTOM[2])
    out = []
    for i in range(n):
        kind = kinds[i % len(kinds)]
        aspect = float(gen.uniform(*ASPECT_RANGE)) if kind == "box" else 1.0
        if kind == "prism":
            sides = int(gen.integers(SIDES_RANGE[0], SIDES_RANGE[1] + 1))
        else:
            sides = 4 if kind == "box" else CYLINDER_SIDES
        limit = size_limit(kind, aspect=aspect, sides=sides)
        hi = scale * limit
        size = float(gen.uniform(min(PAPER_SIZES[kind], hi), hi))
        height = float(gen.uniform(*HEIGHT_RANGE))
        angle = float(gen.uniform(0.0, 2.0 * math.pi))
        # uniform over the disc of radius max_offset
        r = max_offset * math.sqrt(float(gen.uniform()))
        phi = float(gen.uniform(0.0, 2.0 * math.pi))
        offset = (r * math.cos(phi), r * math.sin(phi))
        name = f"{i:02d}-{kind}" + (str(sides) if kind == "prism" else "")
        out.append(
            ObjectSpec(name, kind, size, aspect, sides, height, angle, offset, bottom, limit)
        )
    return tuple(out)


def generate_objects(
    n: int,
    *,
    rng: np.random.Generator | int | None,
    kinds: Sequence[str] = KINDS,
    max_scale: float = 1.0,
    max_offset: float = 0.03,
) -> tuple[BaggableObject, ...]:
    """``n`` random baggable objects: boxes, cylinders and regular n-gon prisms.

    Object ``i`` is of kind ``kinds[i % len(kinds)]``:

    * a box: aspect ratio (short/long side) uniform in :data:`ASPECT_RANGE`;
    * a cylinder (a 64-gon prism);
    * a regular n-gon prism, ``n`` uniform in 3..8.

    Its size (long side, radius, circumradius) is uniform from the paper's
    (:data:`PAPER_SIZES`) to ``max_scale`` times the largest the 0.68 m bag can enclose
    (:func:`size_limit`: the outline scaled up until
    :func:`~soibag.ellipse_fit.bagging_soi` finds no SOI, then bisected), its height
    uniform in :data:`HEIGHT_RANGE`; it is turned about ``z`` by a uniform angle and its
    bottom centre placed uniformly in the disc of radius ``max_offset`` about the origin,
    at the catalogue's bottom height (:data:`soibag.objects.CATALOGUE_BOTTOM`, 0.40 m).
    Every object has a bagging SOI of perimeter 0.68 m (``n_x = 32``, the paper's
    experiment bounds).

    Parameters
    ----------
    n : int
        Number of objects, at least 1.
    rng : numpy.random.Generator or int or None
        Source of every draw (a seed makes the objects reproducible).
    kinds : sequence of str, optional
        Kinds to cycle through, of :data:`KINDS`.
    max_scale : float, optional
        The largest size drawn as a fraction of the feasibility limit, in (0, 1].
    max_offset : float, optional
        The largest horizontal distance of the bottom centre from the origin, m.

    Returns
    -------
    tuple of BaggableObject
        Named ``"00-box"``, ``"01-cylinder"``, ``"02-prism5"``, ...; their meshes are
        convex and watertight (distances by trimesh's mesh queries).

    Raises
    ------
    ValueError
        ``n < 1``, an unknown kind, ``max_scale`` outside (0, 1] or a negative offset.
    """
    specs = generate_object_specs(
        n, rng=rng, kinds=kinds, max_scale=max_scale, max_offset=max_offset
    )
    return tuple(s.build() for s in specs)


# --------------------------------------------------------------------------------------------
# Faults
# --------------------------------------------------------------------------------------------


class PoseErrorCamera:
    """A camera whose frames report a wrong ``T_world_camera`` (a calibration error).

    Parameters
    ----------
    camera : DepthCamera
        The camera that renders (from its true pose).
    translation : array_like, shape (3,)
        Error of the reported optical centre, world frame, m.
    rotvec : array_like, shape (3,)
        Error of the reported orientation, a rotation vector in the world frame, rad.

    Notes
    -----
    Each frame of ``camera`` is returned with ``T_world_camera`` replaced
    (:func:`dataclasses.replace`) by ``[[R_e R, o + t_e], [0, 1]]`` for the true rotation
    ``R`` and origin ``o``: the reported optical centre is off by ``t_e`` and the reported
    orientation turned by ``R_e`` about it.  A point the camera sees at distance ``d`` is
    therefore deprojected about ``|t_e| + d·θ`` from its true place.
    """

    def __init__(self, camera: DepthCamera, translation: ArrayLike, rotvec: ArrayLike) -> None:
        if not callable(getattr(camera, "capture", None)):
            raise TypeError("camera must have a callable capture() (a DepthCamera)")
        self.camera = camera
        self.translation = check_vector(translation, "translation", 3)
        self.rotvec = check_vector(rotvec, "rotvec", 3)
        self._R = Rotation.from_rotvec(self.rotvec).as_matrix()

    def capture(self) -> RGBDFrame:
        """The camera's frame with the erroneous pose.

        Returns
        -------
        RGBDFrame
        """
        frame = self.camera.capture()
        T = np.array(frame.T_world_camera, dtype=np.float64)
        reported = np.eye(4)
        reported[:3, :3] = self._R @ T[:3, :3]
        reported[:3, 3] = T[:3, 3] + self.translation
        return replace(frame, T_world_camera=reported)


def _default_camera(sim: BagRimSim, seed: int) -> DepthCamera:
    return SimDepthCamera(sim, rng=seed)


@dataclass(frozen=True)
class FaultSetup:
    """What a fault changes in a trial: the simulator, the camera and the task.

    Attributes
    ----------
    start : dict
        Keyword arguments of :class:`~soibag.sim.BagRimSim`
        (:func:`~soibag.scenarios.bagging_start`'s, perhaps with ``faults``).
    perimeter : float or None
        The perimeter the task is told, m (None: not told).
    camera : callable
        ``camera(sim, seed)``: the camera the loop reads (seed: its noise), or a tuple of
        cameras (:func:`~soibag.loop.run_bagging` fuses their clouds).
    detail : str
        The fault as drawn, in words (empty for none).
    loop_options : dict
        :meth:`~soibag.loop.LoopConfig.with_options` for the trial's loop (a fault whose
        detector is off by default turns it on).
    """

    start: dict[str, Any]
    perimeter: float | None
    camera: Callable[[BagRimSim, int], DepthCamera | tuple[DepthCamera, ...]] = _default_camera
    detail: str = ""
    loop_options: dict[str, Any] = field(default_factory=dict)


def _unit(gen: np.random.Generator) -> FloatArray:
    v = gen.normal(size=3)
    out: FloatArray = v / np.linalg.norm(v)
    return out


@dataclass(frozen=True)
class Fault:
    """A fault a robustness trial injects: the base class, and the reference (no fault).

    A fault's :meth:`setup` turns the faultless set-up into the faulty one, drawing what
    it needs from the trial's fault generator; :meth:`check` refuses, before any trial
    runs, a fault the library cannot inject.
    """

    #: The fault's name in tables and on the command line.
    name: ClassVar[str] = "none"

    def check(self) -> None:
        """Refuse a fault that cannot be injected (nothing to refuse here).

        Raises
        ------
        NotImplementedError
            The simulator or the loop lacks what the fault needs.
        """

    def setup(self, base: FaultSetup, rng: np.random.Generator) -> FaultSetup:
        """The faulty set-up.

        Parameters
        ----------
        base : FaultSetup
            The faultless set-up.
        rng : numpy.random.Generator
            The trial's fault generator.

        Returns
        -------
        FaultSetup
        """
        return base


@dataclass(frozen=True)
class NoFault(Fault):
    """No fault: the reference each faulty class is compared with."""

    name: ClassVar[str] = "none"


@dataclass(frozen=True)
class CameraPoseError(Fault):
    """The camera reports a pose off by up to ``translation`` and ``rotation``.

    Parameters
    ----------
    translation : float, optional
        Largest error of the reported optical centre, m (default 2 cm).
    rotation : float, optional
        Largest error of the reported orientation, rad (default 2°).

    Notes
    -----
    Per trial, the translation error's length is uniform in ``[0, translation]`` in a
    uniformly random direction, the rotation error's angle uniform in ``[0, rotation]``
    about a uniformly random axis; both stay fixed for the run (a calibration error, not
    jitter).  The camera renders from its true pose (:class:`PoseErrorCamera`).
    """

    name: ClassVar[str] = "camera"
    translation: float = 0.02
    rotation: float = math.radians(2.0)

    def __post_init__(self) -> None:
        for attr in ("translation", "rotation"):
            value = getattr(self, attr)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"CameraPoseError.{attr} must be finite and >= 0, got {value}")

    def setup(self, base: FaultSetup, rng: np.random.Generator) -> FaultSetup:
        """The set-up with a :class:`PoseErrorCamera` around the camera (see the class).

        Parameters
        ----------
        base : FaultSetup
            The faultless set-up.
        rng : numpy.random.Generator
            The trial's fault generator.

        Returns
        -------
        FaultSetup
        """
        dt = float(rng.uniform(0.0, self.translation))
        dr = float(rng.uniform(0.0, self.rotation))
        t_e = dt * _unit(rng)
        r_e = dr * _unit(rng)
        inner = base.camera

        def camera(sim: BagRimSim, seed: int) -> DepthCamera | tuple[DepthCamera, ...]:
            cams = inner(sim, seed)
            if isinstance(cams, tuple):
                return tuple(PoseErrorCamera(c, t_e, r_e) for c in cams)
            return PoseErrorCamera(cams, t_e, r_e)

        detail = f"pose reported {100 * dt:.2f} cm, {math.degrees(dr):.2f}° off"
        return replace(base, camera=camera, detail=detail)


@dataclass(frozen=True)
class PerimeterError(Fault):
    """The task is told the bag's perimeter wrong by ``relative`` (either way).

    Parameters
    ----------
    relative : float, optional
        The relative error, in [0, 1) (default 5 %).

    Notes
    -----
    Per trial the sign is drawn (±, equally likely): the task's perimeter is
    ``(1 ± relative)·0.68`` m while the simulated bag keeps its own (0.68 m ± 2 %, as
    :func:`~soibag.scenarios.bagging_start` draws it).  A perimeter too short can leave
    the largest objects without a bagging SOI: the loop then refuses at set-up
    (``plan_failed``), correctly.
    """

    name: ClassVar[str] = "perimeter"
    relative: float = 0.05

    def __post_init__(self) -> None:
        if not (math.isfinite(self.relative) and 0.0 <= self.relative < 1.0):
            raise ValueError(f"PerimeterError.relative must be in [0, 1), got {self.relative}")

    def setup(self, base: FaultSetup, rng: np.random.Generator) -> FaultSetup:
        """The set-up with the task's perimeter scaled by ``1 ± relative``.

        Parameters
        ----------
        base : FaultSetup
            The faultless set-up.
        rng : numpy.random.Generator
            The trial's fault generator.

        Returns
        -------
        FaultSetup
        """
        sign = 1.0 if rng.uniform() < 0.5 else -1.0
        factor = 1.0 + sign * self.relative
        omega = PERIMETER if base.perimeter is None else base.perimeter
        detail = f"task perimeter {omega * factor:.3f} m ({100 * (factor - 1):+.0f} %)"
        return replace(base, perimeter=omega * factor, detail=detail)


@dataclass(frozen=True)
class UnknownPerimeter(Fault):
    """The task is told no perimeter (``BaggingTask(perimeter=None)``).

    Notes
    -----
    The loop measures the perimeter at the first frame from the visible arcs and refines
    it on well-seen tracked rims while running (:mod:`soibag.loop.perimeter`); a first
    frame too poor to measure it is refused (``poor_view``), naming the view.
    """

    name: ClassVar[str] = "unknown_perimeter"

    def setup(self, base: FaultSetup, rng: np.random.Generator) -> FaultSetup:
        """The set-up with the task's perimeter None.

        Parameters
        ----------
        base : FaultSetup
            The faultless set-up.
        rng : numpy.random.Generator
            The trial's fault generator (unused).

        Returns
        -------
        FaultSetup
        """
        return replace(base, perimeter=None, detail="task perimeter unknown (None)")


@dataclass(frozen=True)
class GraspSlipFault(Fault):
    """One grasp slips ``distance`` down at the simulator's step ``at_step``.

    Parameters
    ----------
    distance : float, optional
        The slip, m (default 1 cm): the clamped rim nodes jump by ``(0, 0, −distance)``
        in the gripper's frame at zero rotation (:class:`soibag.sim.rim.GraspSlip`).
    at_step : int, optional
        The simulator step (:attr:`~soibag.sim.BagRimSim.step_count`, at least 1) after
        which the slip is in the state.  The loop's Jacobian probe takes the first 48
        steps of a run, so the default 64 slips 16 control periods in (a hard start is
        bagged in about 40).

    Notes
    -----
    Per trial the grasp (left or right) is drawn.  The loop is not told: its grasp model
    (``held_points``) keeps the nominal offsets.
    """

    name: ClassVar[str] = "slip"
    distance: float = 0.01
    at_step: int = 64

    def __post_init__(self) -> None:
        if not (math.isfinite(self.distance) and self.distance >= 0.0):
            raise ValueError(
                f"GraspSlipFault.distance must be finite and >= 0, got {self.distance}"
            )
        check_int(self.at_step, "GraspSlipFault.at_step", minimum=1)

    def setup(self, base: FaultSetup, rng: np.random.Generator) -> FaultSetup:
        """The set-up with a :class:`~soibag.sim.rim.GraspSlip` scheduled in the simulator.

        Parameters
        ----------
        base : FaultSetup
            The faultless set-up.
        rng : numpy.random.Generator
            The trial's fault generator.

        Returns
        -------
        FaultSetup
        """
        grasp = int(rng.integers(0, 2))
        slip = GraspSlip(grasp=grasp, at_step=self.at_step, offset=(0.0, 0.0, -self.distance))
        start = {**base.start, "faults": (*base.start.get("faults", ()), slip)}
        side = "left" if grasp == 0 else "right"
        detail = f"{side} grasp slips {100 * self.distance:.1f} cm down at sim step {self.at_step}"
        # the loop's slip detector is off by default: this class measures it
        options = {**base.loop_options, "grasps.enabled": True}
        return replace(base, start=start, detail=detail, loop_options=options)


@dataclass(frozen=True)
class SideCamera(Fault):
    """A second camera beside the scene, besides the top-down one (not a fault: a remedy).

    Parameters
    ----------
    azimuth : float, optional
        Direction of the side camera from its target about ``+z``, rad from ``+x``
        (default π/2: across the grasps, which lie along ``x``).
    elevation : float, optional
        Its line of sight above the horizontal, rad (default 30°).
    distance : float, optional
        From its optical centre to the target, m (default 0.7 m).
    below : float, optional
        The target: this far below the object's bottom centre, m (default 15 cm, where a
        hard start holds the rim).

    Notes
    -----
    :func:`~soibag.loop.run_bagging` reads both cameras (the top-down
    :class:`~soibag.sim.SimDepthCamera` and one at
    :func:`soibag.sim.camera.side_camera_pose`, its noise drawn from the trial's seed
    too) and fuses their rim clouds (:func:`soibag.perception.fuse_clouds`): the side
    camera sees the parts of the rim that a large object hides from above.
    """

    name: ClassVar[str] = "side_camera"
    azimuth: float = 0.5 * math.pi
    elevation: float = math.pi / 6.0
    distance: float = 0.7
    below: float = 0.15

    def __post_init__(self) -> None:
        for attr in ("azimuth", "elevation", "distance", "below"):
            value = getattr(self, attr)
            if not math.isfinite(value):
                raise ValueError(f"SideCamera.{attr} must be finite, got {value}")
        check_positive(self.distance, "SideCamera.distance")

    def setup(self, base: FaultSetup, rng: np.random.Generator) -> FaultSetup:
        """The set-up with the side camera added to the camera(s).

        Parameters
        ----------
        base : FaultSetup
            The faultless set-up.
        rng : numpy.random.Generator
            The trial's fault generator (unused).

        Returns
        -------
        FaultSetup
        """
        inner = base.camera
        fault = self

        def camera(sim: BagRimSim, seed: int) -> DepthCamera | tuple[DepthCamera, ...]:
            obj = sim.obj
            if obj is None:  # pragma: no cover - every trial has an object
                raise ValueError("the side camera needs the simulator's object to aim at")
            target = np.array([*obj.centroid[:2], obj.bottom_height - fault.below])
            pose = side_camera_pose(
                target, azimuth=fault.azimuth, elevation=fault.elevation, distance=fault.distance
            )
            first = inner(sim, seed)
            firsts = first if isinstance(first, tuple) else (first,)
            side = SimDepthCamera(sim, rng=np.random.default_rng((seed, 1)), T_world_camera=pose)
            return (*firsts, side)

        detail = (
            f"side camera at azimuth {math.degrees(self.azimuth):.0f}°, elevation "
            f"{math.degrees(self.elevation):.0f}°, {self.distance:.2f} m"
        )
        return replace(base, camera=camera, detail=detail)


#: Fault name -> its class, for :func:`make_fault` and the command line.
FAULTS: Mapping[str, type[Fault]] = MappingProxyType(
    {
        cls.name: cls
        for cls in (
            NoFault,
            CameraPoseError,
            PerimeterError,
            UnknownPerimeter,
            GraspSlipFault,
            SideCamera,
        )
    }
)


def make_fault(fault: str | Fault) -> Fault:
    """A fault from its name (its defaults), or the fault itself.

    Parameters
    ----------
    fault : str or Fault
        A key of :data:`FAULTS` (``"none"``, ``"camera"``, ``"perimeter"``,
        ``"unknown_perimeter"``, ``"slip"``, ``"side_camera"``) or a :class:`Fault`.

    Returns
    -------
    Fault

    Raises
    ------
    ValueError
        An unknown name.
    TypeError
        Neither a name nor a Fault.
    """
    if isinstance(fault, Fault):
        return fault
    if not isinstance(fault, str):
        raise TypeError(f"a fault must be a name or a Fault, got {type(fault).__name__}")
    if fault not in FAULTS:
        raise ValueError(f"unknown fault {fault!r}; known: {', '.join(FAULTS)}")
    return FAULTS[fault]()


# --------------------------------------------------------------------------------------------
# Trials
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, repr=False)
class RobustnessStart:
    """One trial: an object, a start and a fault.

    Attributes
    ----------
    obj : ObjectSpec
        The object.
    start : int
        Index of the start for this object (0, 1, ...).
    fault : Fault
        The fault injected.
    start_seed : int
        Seed of the start and the bag (:func:`~soibag.scenarios.bagging_start`).
    seed : int
        Seed of the camera noise and the planner.
    fault_seed : int
        Seed of the fault's draws.
    """

    obj: ObjectSpec
    start: int
    fault: Fault
    start_seed: int
    seed: int
    fault_seed: int

    __repr__ = summary_repr


@dataclass(frozen=True, repr=False)
class RobustnessTrial:
    """The outcome of one trial.

    Attributes
    ----------
    obj : ObjectSpec
        The object.
    start : int
        Index of the start for this object.
    fault : str
        The fault's name.
    detail : str
        The fault as drawn (the camera's error, the task's perimeter, the slipping grasp).
    start_seed, seed, fault_seed : int
        The trial's seeds (see :class:`RobustnessStart`).
    success : bool
        The simulator's ground truth: the true rim encloses the outline, high enough.
    verdict : bool
        The loop's own verdict, from the tracked rim.
    steps : int
        Control periods run.
    time_s : float
        Wall time of the run, s.
    outcome : str
        The value of the run's :class:`~soibag.loop.Outcome` (``"bagged"``,
        ``"never_encircled"``, ``"plan_failed"``, ...), or ``"raised"``: the trial raised
        (``reason`` is the error, ``time_s`` NaN).
    reason : str
        The loop's reason.
    truth_reason : str
        The reason of :func:`~soibag.loop.judge_bagging` on the simulator's true rim (why
        the ground truth disagrees, for a false success).
    perimeter : float
        The perimeter the run ended with, m (``nan``: never known;
        :attr:`~soibag.loop.BaggingReport.perimeter`).
    perimeter_source : str
        Where it came from (:attr:`~soibag.loop.BaggingReport.perimeter_source`).
    true_perimeter : float
        The simulated bag's perimeter, m.
    """

    obj: ObjectSpec
    start: int
    fault: str
    detail: str
    start_seed: int
    seed: int
    fault_seed: int
    success: bool
    verdict: bool
    steps: int
    time_s: float
    outcome: str
    reason: str
    truth_reason: str = ""
    perimeter: float = math.nan
    perimeter_source: str = ""
    true_perimeter: float = math.nan

    __repr__ = summary_repr

    @property
    def kind(self) -> str:
        """The object's kind."""
        return self.obj.kind

    @property
    def false_success(self) -> bool:
        """The loop said bagged, the ground truth not."""
        return self.verdict and not self.success


def run_robustness_trial(
    start: RobustnessStart,
    controller: str = "mpc",
    options: Mapping[str, Any] | None = None,
) -> RobustnessTrial:
    """Bag one generated object from one hard start under one fault.

    A pure function of its arguments (safe in a worker process).  As
    :func:`~soibag.benchmarks.closed_loop.closed_loop_trial`: the start
    :func:`~soibag.scenarios.bagging_start` ``(obj, start_seed)``, a
    :class:`~soibag.sim.SimDepthCamera` with noise seed ``seed``, the loop told the
    grippers' geometry, :func:`~soibag.loop.run_bagging` with ``rng=seed`` on a task of
    perimeter 0.68 m — each as the fault's :meth:`Fault.setup` leaves it — and the
    ground truth of :func:`~soibag.benchmarks.closed_loop.ground_truth_verdict` (with the
    reason of :func:`~soibag.loop.judge_bagging` on the true rim).

    Not bit-reproducible on a loaded machine: the loop's projections and planner have
    wall-clock budgets (:class:`~soibag.planning.PlannerConfig`), so a run that is
    starved of CPU can take another path; counts over many trials are the measure.

    Parameters
    ----------
    start : RobustnessStart
        The trial.
    controller : str, optional
        A registered controller name.
    options : mapping, optional
        The controller's keyword arguments (``run_bagging``'s ``controller_options``).

    Returns
    -------
    RobustnessTrial

    Raises
    ------
    NotImplementedError
        A fault that cannot be injected (:meth:`Fault.check`).
    """
    fault = start.fault
    fault.check()
    obj = start.obj.build()
    base = FaultSetup(bagging_start(obj, start.start_seed), PERIMETER)
    setup = fault.setup(base, np.random.default_rng(start.fault_seed))
    sim = BagRimSim(**setup.start)
    camera = setup.camera(sim, start.seed)
    config = LoopConfig(guards=GuardConfig(held_points=sim.held_offsets()))
    config = config.with_options(setup.loop_options)
    with warnings.catch_warnings():
        # a wrong perimeter is the fault under test: the trial records what the loop did
        warnings.simplefilter("ignore", PerimeterWarning)
        rep = run_bagging(
            sim,
            camera,
            BaggingTask(obj, setup.perimeter, gamma=GAMMA),
            controller=controller,
            config=config,
            rng=start.seed,
            controller_options=dict(options or {}),
        )
    truth = judge_bagging(sim.rim(), obj.bottom_vertices(), gamma=GAMMA)
    return RobustnessTrial(
        obj=start.obj,
        start=start.start,
        fault=fault.name,
        detail=setup.detail,
        start_seed=start.start_seed,
        seed=start.seed,
        fault_seed=start.fault_seed,
        success=ground_truth_verdict(sim, obj, GAMMA),
        verdict=bool(rep.success),
        steps=int(rep.steps),
        time_s=float(rep.time_s),
        outcome=rep.outcome.value,
        reason=str(rep.reason),
        truth_reason=str(truth.reason),
        perimeter=float(rep.perimeter),
        perimeter_source=str(rep.perimeter_source),
        true_perimeter=float(sim.perimeter),
    )


def _faults(faults: Sequence[str | Fault]) -> tuple[Fault, ...]:
    if isinstance(faults, str | Fault) or not isinstance(faults, Sequence) or not faults:
        raise ValueError("faults must be a non-empty sequence of fault names or Faults")
    out = tuple(make_fault(f) for f in faults)
    names = [f.name for f in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"fault(s) given twice: {', '.join(dup)} (one of each class per run)")
    for f in out:
        f.check()
    return out


def robustness_starts(
    objects: Sequence[ObjectSpec],
    faults: Sequence[str | Fault],
    starts_per_object: int,
    *,
    seed: int = 0,
) -> tuple[RobustnessStart, ...]:
    """Every trial of a robustness run, object by object, start by start, fault by fault.

    Parameters
    ----------
    objects : sequence of ObjectSpec
        The objects (object ``i`` at index ``i``).
    faults : sequence of str or Fault
        The faults (names of :data:`FAULTS` or instances), one of each class.
    starts_per_object : int
        Hard starts per object, at least 1.
    seed : int, optional
        The run's seed, at least 0: start ``j`` of object ``i`` draws its three seeds
        from ``SeedSequence((seed, i, j))``.

    Returns
    -------
    tuple of RobustnessStart

    Raises
    ------
    ValueError, TypeError
        Bad counts, an unknown or repeated fault.
    NotImplementedError
        A fault that cannot be injected (:meth:`Fault.check`).
    """
    fs = _faults(faults)
    k = check_int(starts_per_object, "starts_per_object", minimum=1)
    s = check_int(seed, "seed", minimum=0)
    out: list[RobustnessStart] = []
    for i, obj in enumerate(objects):
        if not isinstance(obj, ObjectSpec):
            raise TypeError(f"objects[{i}] must be an ObjectSpec, got {type(obj).__name__}")
        for j in range(k):
            start_seed, noise_seed, fault_seed = (
                int(v) for v in np.random.SeedSequence((s, i, j)).generate_state(3) % (2**31 - 1)
            )
            out.extend(RobustnessStart(obj, j, f, start_seed, noise_seed, fault_seed) for f in fs)
    return tuple(out)


# --------------------------------------------------------------------------------------------
# The summary
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ClassCount:
    """The counts of one class of trials (an object kind under a fault).

    Attributes
    ----------
    kind : str
        The object kind (``"all"``: every kind).
    fault : str
        The fault's name.
    successes : int
        Trials the ground truth calls bagged.
    trials : int
        Trials run.
    false_successes : int
        Trials the loop called bagged that the ground truth does not.
    median_steps : float
        Median control periods run.
    """

    kind: str
    fault: str
    successes: int
    trials: int
    false_successes: int
    median_steps: float

    @property
    def wilson_95(self) -> tuple[float, float]:
        """The Wilson 95 % interval of the success rate
        (:func:`~soibag.benchmarks.table2.wilson_interval`)."""
        return wilson_interval(self.successes, self.trials)


def _count(kind: str, fault: str, trials: Sequence[RobustnessTrial]) -> ClassCount:
    return ClassCount(
        kind,
        fault,
        sum(t.success for t in trials),
        len(trials),
        sum(t.false_success for t in trials),
        float(statistics.median(t.steps for t in trials)),
    )


@dataclass(frozen=True, repr=False)
class Robustness:
    """A robustness run's trials and their summary.

    Attributes
    ----------
    trials : tuple of RobustnessTrial
        In the order of :func:`robustness_starts`.
    faults : tuple of Fault
        The faults, in the order given.
    controller : str
        The controller's name.
    seed : int
        The run's seed.
    wall_s : float
        Wall time of the whole run, s.
    options : dict
        The controller's keyword arguments.
    """

    trials: tuple[RobustnessTrial, ...]
    faults: tuple[Fault, ...]
    controller: str
    seed: int = 0
    wall_s: float = 0.0
    options: dict[str, Any] = field(default_factory=dict)

    __repr__ = summary_repr

    @property
    def successes(self) -> int:
        """Trials the ground truth calls bagged."""
        return sum(t.success for t in self.trials)

    @property
    def false_successes(self) -> tuple[RobustnessTrial, ...]:
        """The trials the loop called bagged that the ground truth does not."""
        return tuple(t for t in self.trials if t.false_success)

    def classes(self) -> tuple[ClassCount, ...]:
        """The counts per object kind and fault, then over all kinds per fault.

        Returns
        -------
        tuple of ClassCount
            For each fault (in order): each kind present (in :data:`KINDS` order), then
            ``kind="all"``.
        """
        kinds = [k for k in KINDS if any(t.kind == k for t in self.trials)]
        out = []
        for f in (f.name for f in self.faults):
            of_fault = [t for t in self.trials if t.fault == f]
            if not of_fault:
                continue
            for k in kinds:
                sel = [t for t in of_fault if t.kind == k]
                if sel:
                    out.append(_count(k, f, sel))
            out.append(_count("all", f, of_fault))
        return tuple(out)

    def to_markdown(self) -> str:
        """The table per kind and fault, the false successes, every failure and the wall time.

        Returns
        -------
        str
        """
        n_obj = len({t.obj.name for t in self.trials})
        n_start = len({(t.obj.name, t.start) for t in self.trials})
        names = ", ".join(f.name for f in self.faults)
        head = (
            f"closed loop on {n_obj} generated objects ({n_start} hard starts in all) under "
            f"each of the faults {names}; controller {self.controller}, seed {self.seed}; "
            "success by the simulator's ground truth, Wilson 95 % interval; "
            "false: the loop said bagged, the ground truth not"
        )
        rows = [
            [
                c.kind,
                c.fault,
                f"{c.successes}/{c.trials}",
                "[{:.2f}, {:.2f}]".format(*c.wilson_95),
                str(c.false_successes),
                f"{c.median_steps:g}",
            ]
            for c in self.classes()
        ]
        table = format_table(
            ["object", "fault", "bagged", "95 % interval", "false", "median steps"], rows
        )
        lines = [head, table, *self._perimeter_lines()]
        false = self.false_successes
        lines.append(f"false successes: {len(false)}")
        lines += [f"- {self._line(t)}; the ground truth: {t.truth_reason}" for t in false]
        failed = [t for t in self.trials if not t.success and not t.false_success]
        lines.append(f"other failures: {len(failed)}")
        lines += [f"- {self._line(t)}" for t in failed]
        lines.append(f"wall time {self.wall_s:.0f} s")
        return "\n".join(lines) + "\n"

    def _perimeter_lines(self) -> list[str]:
        """Per perimeter class: where the perimeter in use at the end came from, and how
        far the measured ones lie from the bag's true perimeter."""
        out = []
        for f in self.faults:
            if f.name not in ("perimeter", "unknown_perimeter"):
                continue
            ts = [t for t in self.trials if t.fault == f.name]
            counts: dict[str, int] = {}
            for t in ts:
                counts[t.perimeter_source or "?"] = counts.get(t.perimeter_source or "?", 0) + 1
            errs = [
                abs(t.perimeter / t.true_perimeter - 1.0)
                for t in ts
                if t.perimeter_source in ("measured", "corrected") and math.isfinite(t.perimeter)
            ]
            text = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
            line = f"{f.name}: the perimeter at the end of the {len(ts)} runs: {text}"
            if errs:
                line += (
                    f"; the measured ones {statistics.median(errs):.1%} (median; largest "
                    f"{max(errs):.1%}) from the bag's true perimeter"
                )
            out.append(line)
        return out

    @staticmethod
    def _line(t: RobustnessTrial) -> str:
        fault = t.fault + (f" ({t.detail})" if t.detail else "")
        return (
            f"{t.obj.name} ({t.obj.describe()}), start {t.start} (seed {t.start_seed}), "
            f"{fault}: {t.outcome} after {t.steps} steps — {t.reason}"
        )

    def to_json(self) -> str:
        """Every trial, the faults and the counts per class as JSON.

        Returns
        -------
        str
        """
        return json.dumps(
            {
                "controller": self.controller,
                "options": self.options,
                "seed": self.seed,
                "faults": [{"name": f.name, **asdict(f)} for f in self.faults],
                "successes": self.successes,
                "trials": len(self.trials),
                "false_successes": len(self.false_successes),
                "wall_s": self.wall_s,
                "classes": [{**asdict(c), "wilson_95": list(c.wilson_95)} for c in self.classes()],
                "false_success_runs": [
                    {"obj": t.obj.name, "start": t.start, "fault": t.fault}
                    for t in self.false_successes
                ],
                "runs": [{**asdict(t), "kind": t.kind} for t in self.trials],
            },
            indent=1,
        )


def run_robustness(
    n_objects: int,
    *,
    faults: Sequence[str | Fault] = ("none", "camera", "perimeter"),
    starts_per_object: int = 2,
    controller: str = "mpc",
    options: Mapping[str, Any] | None = None,
    kinds: Sequence[str] = KINDS,
    max_scale: float = 1.0,
    executor: concurrent.futures.Executor | None = None,
    seed: int = 0,
    on_result: Callable[[RobustnessTrial], None] | None = None,
) -> Robustness:
    """Bag generated objects from hard starts under each fault.

    Parameters
    ----------
    n_objects : int
        Objects to generate (:func:`generate_object_specs` with ``rng=seed``).
    faults : sequence of str or Fault, optional
        The faults, names of :data:`FAULTS` or instances (one of each class).
    starts_per_object : int, optional
        Hard starts per object; each is run under every fault.
    controller : str, optional
        A registered controller name (``"mpc"``, ``"ibvs"``, ``"ssvs"``).
    options : mapping, optional
        The controller's keyword arguments.
    kinds : sequence of str, optional
        Object kinds to cycle through.
    max_scale : float, optional
        The largest object size as a fraction of the feasibility limit, in (0, 1].
    executor : concurrent.futures.Executor, optional
        Runs the trials (a process pool, a Dask cluster's
        :func:`~soibag.benchmarks.executors.dask_executor`); serial when None.
    seed : int, optional
        The run's seed, at least 0 (objects, starts, noise, faults).
    on_result : callable, optional
        Called with each trial as it finishes.

    Returns
    -------
    Robustness
        A trial that raised (here or in a worker) is a failed trial with outcome
        ``"raised"`` and the error as its reason; the others run on.

    Raises
    ------
    ValueError, TypeError
        Bad counts, kinds or scale, an unknown or repeated fault, a controller that is
        not a name (all before any trial runs).
    NotImplementedError
        A fault that cannot be injected (:meth:`Fault.check`), before any trial runs.
    concurrent.futures.BrokenExecutor
        The executor broke (a worker process died), after the finished trials were
        handed to ``on_result``.
    """
    if not isinstance(controller, str):
        raise TypeError(f"controller must be a name, got {type(controller).__name__}")
    seed = check_int(seed, "seed", minimum=0)
    fs = _faults(faults)
    check_int(starts_per_object, "starts_per_object", minimum=1)
    objects = generate_object_specs(n_objects, rng=seed, kinds=kinds, max_scale=max_scale)
    starts = robustness_starts(objects, fs, starts_per_object, seed=seed)
    opts = dict(options or {})
    t0 = time.perf_counter()
    results: dict[int, RobustnessTrial] = {}

    def raised(k: int, exc: BaseException, tb: str) -> RobustnessTrial:
        s = starts[k]
        return RobustnessTrial(
            obj=s.obj,
            start=s.start,
            fault=s.fault.name,
            detail="",
            start_seed=s.start_seed,
            seed=s.seed,
            fault_seed=s.fault_seed,
            success=False,
            verdict=False,
            steps=0,
            time_s=math.nan,
            outcome=RAISED,
            reason=error_text(exc),
        )

    jobs = [(s, controller, opts) for s in starts]
    for k, trial in run_jobs(run_robustness_trial, jobs, executor, raised):
        results[k] = trial
        if on_result is not None:
            on_result(trial)
    return Robustness(
        tuple(results[k] for k in range(len(starts))),
        fs,
        controller,
        seed,
        time.perf_counter() - t0,
        opts,
    )
