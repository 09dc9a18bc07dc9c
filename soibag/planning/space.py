"""The rim configuration space of SOI planning (paper Sec. IV-C) as a ConstrainedSpace.

A configuration is a rim ``(n_x, 3)`` (:class:`RimNode`, with the ellipse it was projected
onto).  :class:`RimSpace` gives :func:`soibag.cbirrt.cbirrt` and the baselines everything
they need about it:

* the constraint manifold: ellipses of the rim's perimeter ``ω`` with equally spaced
  keypoints, reached by :func:`soibag.stable_projection.project_stable` (C4 of eq39, C5);
* the nearest-node metric: the Chamfer distance (the paper's choice, "different from
  [yu2023coarse]"), vectorised over a tree;
* the steering metric: the largest keypoint displacement, so no part of the rim is
  stretched more than ``PlannerConfig.step`` per step (the paper's "displacement
  limitation for the relative deformation of the bag's rim");
* validity: the :class:`soibag.scene.Scene`'s rim test on nodes and, every half
  ``max_keypoint_step``, along the straight interpolants of tree edges (collision checking
  is discrete: an obstacle thinner than about half the waypoint step could slip between
  two checks);
* the sampler: ellipses of perimeter ``ω`` whose centre, tilt, axis ratio and orientation
  scatter about the straight start–goal motion of the current stage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from soibag._format import summary_repr
from soibag._validate import check_positive
from soibag.geometry import Ellipse3D, cross3, ellipse_perimeter, nearest_both, winding_normal
from soibag.planning.config import PlannerConfig
from soibag.scene import Scene
from soibag.stable_projection import project_stable

__all__ = [
    "Escape",
    "RimNode",
    "RimSpace",
    "max_displacement",
    "rim_normal",
    "rotate_about",
    "rotate_vec",
]

FloatArray = NDArray[np.float64]

# Rounding allowance of the C4 check of a projection (relative perimeter error).
_C4_ROUNDING = 1e-12


def _escape_directions() -> FloatArray:
    """The 26 unit directions of the 3 × 3 × 3 grid's neighbours (faces, edges, corners)."""
    g = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], float)
    g = g[np.any(g != 0.0, axis=1)]
    # faces first, then edges, then corners: a tie in clearance goes to the simplest motion
    g = g[np.argsort(np.count_nonzero(g, axis=1), kind="stable")]
    out: FloatArray = g / np.linalg.norm(g, axis=1, keepdims=True)
    out.setflags(write=False)
    return out


_ESCAPE_DIRECTIONS = _escape_directions()


@dataclass(frozen=True, repr=False)
class Escape:
    """The smallest translation that frees a rim in collision (:meth:`RimSpace.escape`).

    Attributes
    ----------
    node : RimNode
        The translated rim (on the manifold if the rim was: a translated ellipse keeps its
        perimeter and its equal spacing).
    translation : ndarray, shape (3,)
        The translation applied, metres.
    distance : float
        Its length, metres.
    hit : str
        What the rim collided with before (:meth:`soibag.scene.Scene.collision`).
    """

    node: RimNode
    translation: FloatArray
    distance: float
    hit: str

    __repr__ = summary_repr


@dataclass(frozen=True, eq=False, repr=False)
class RimNode:
    """A rim configuration, with the ellipse it lies on (``None`` while unprojected).

    Attributes
    ----------
    x : ndarray, shape (n_x, 3)
        Keypoints, metres.
    ellipse : Ellipse3D or None
        The ellipse ``x`` was sampled from (``None`` for a raw, unprojected rim); it also
        warm-starts the projection of a step taken from this node.
    """

    x: FloatArray
    ellipse: Ellipse3D | None = None

    __repr__ = summary_repr


def max_displacement(a: FloatArray, b: FloatArray) -> float:
    """Largest keypoint displacement between two rims, metres.

    Parameters
    ----------
    a, b : ndarray, shape (n_x, 3)
        Rims in keypoint correspondence (not validated: a hot-path helper), metres.

    Returns
    -------
    float
        ``max_i ‖a_i − b_i‖``.
    """
    d = a - b
    return float(np.sqrt(np.max(np.einsum("ij,ij->i", d, d))))


def rim_normal(x: FloatArray) -> FloatArray:
    """Unit normal of a rim by its winding (right-hand rule); ``+z`` for zero area.

    Parameters
    ----------
    x : ndarray, shape (n_x, 3)
        Keypoints in ring order (not validated), metres.

    Returns
    -------
    ndarray, shape (3,)
    """
    n = winding_normal(x, check=False)
    return n if float(n @ n) > 0.0 else np.array([0.0, 0.0, 1.0])


def rotate_about(v: FloatArray, axis: FloatArray, angle: float) -> FloatArray:
    """Rodrigues rotation of ``v`` about the unit ``axis`` by ``angle``.

    Parameters
    ----------
    v, axis : ndarray, shape (3,)
        The vector and the unit rotation axis (not validated).
    angle : float
        Radians, right-handed about ``axis``.

    Returns
    -------
    ndarray, shape (3,)
    """
    return np.array(rotate_vec(tuple(v.tolist()), tuple(axis.tolist()), angle))


def rotate_vec(
    v: tuple[float, float, float], axis: tuple[float, float, float], angle: float
) -> tuple[float, float, float]:
    """:func:`rotate_about` on plain-float 3-vectors (the planner's hot paths: numpy calls
    on 3-vectors cost more than the arithmetic).

    Parameters
    ----------
    v, axis : tuple of three floats
        The vector and the unit rotation axis (not validated).
    angle : float
        Radians, right-handed about ``axis``.

    Returns
    -------
    tuple of three floats
    """
    ca, sa = math.cos(angle), math.sin(angle)
    (a0, a1, a2), (v0, v1, v2) = axis, v
    d, w = a0 * v0 + a1 * v1 + a2 * v2, 1.0 - ca
    return (
        v0 * ca + (a1 * v2 - a2 * v1) * sa + a0 * d * w,
        v1 * ca + (a2 * v0 - a0 * v2) * sa + a1 * d * w,
        v2 * ca + (a0 * v1 - a1 * v0) * sa + a2 * d * w,
    )


def _chamfer_batch(stack: FloatArray, q: FloatArray) -> FloatArray:
    """Chamfer distance of ``q`` (n,3) to every ring of ``stack`` (N,n,3); shape (N,)."""
    sq_s = np.einsum("kij,kij->ki", stack, stack)  # (N,n)
    sq_q = np.einsum("ij,ij->i", q, q)  # (n,)
    d2 = sq_s[:, :, None] + sq_q[None, None, :] - 2.0 * np.einsum("kij,lj->kil", stack, q)
    np.maximum(d2, 0.0, out=d2)
    d = np.sqrt(d2)  # (N, n_stack, n_q)
    out: FloatArray = d.min(axis=2).mean(axis=1) + d.min(axis=1).mean(axis=1)
    return out


def _ellipse_ring(
    center: FloatArray,
    normal: FloatArray,
    major: FloatArray,
    ratio: float,
    perimeter: float,
    base: FloatArray,
) -> FloatArray:
    """An ellipse of the given perimeter sampled at ``n`` points following ``base``'s order.

    The keypoints sit at equal parametric steps, running in ``base``'s direction about
    ``normal``, with the common phase that best matches ``base``'s keypoints.
    """
    n = base.shape[0]
    u = major - (major @ normal) * normal
    u /= np.linalg.norm(u)
    v = cross3(normal, u)
    a = perimeter / ellipse_perimeter(1.0, ratio)
    b = ratio * a
    rel = base - center
    ang = np.arctan2((rel @ v) / b, (rel @ u) / a)
    direction = 1.0 if float(rim_normal(base) @ normal) >= 0.0 else -1.0
    slots = direction * (2.0 * np.pi / n) * np.arange(n)
    diff = ang - slots
    phase = math.atan2(float(np.sin(diff).sum()), float(np.cos(diff).sum()))
    theta = phase + slots
    out: FloatArray = center + np.outer(a * np.cos(theta), u) + np.outer(b * np.sin(theta), v)
    return out


class RimSpace:
    """The rim configuration space of one planning task: a :class:`ConstrainedSpace`.

    Implements :class:`soibag.cbirrt.ConstrainedSpace` and :class:`soibag.cbirrt.
    BatchMetric` for :class:`RimNode` configurations; every planner of
    :mod:`soibag.planning` plans on it, so their figures compare like with like.

    Parameters
    ----------
    perimeter : float
        The rim's perimeter ``ω``, metres.
    scene : Scene or None
        Obstacles (``None``: every rim is valid).
    config : PlannerConfig
        Step sizes, projection settings and sampler spreads.

    Attributes
    ----------
    perimeter : float
        ``ω``, metres.
    scene : Scene or None
        The scene.
    config : PlannerConfig
        The configuration.
    n_projections : int
        ``project_stable`` calls so far (all planners and the resampling).

    Raises
    ------
    ValueError
        A non-positive or non-finite perimeter.
    TypeError
        ``scene`` or ``config`` of the wrong type.
    """

    def __init__(self, perimeter: float, scene: Scene | None, config: PlannerConfig) -> None:
        if scene is not None and not isinstance(scene, Scene):
            raise TypeError(f"scene must be a Scene or None, got {type(scene).__name__}")
        if not isinstance(config, PlannerConfig):
            raise TypeError(f"config must be a PlannerConfig, got {type(config).__name__}")
        self.perimeter = check_positive(perimeter, "perimeter")
        self.scene = scene
        self.config = config
        self.n_projections = 0
        self._start: RimNode | None = None
        self._goal: RimNode | None = None

    # -- manifold ------------------------------------------------------------------------------

    def project(self, q: RimNode) -> RimNode | None:
        """Project a raw rim onto the stable manifold (``None`` when C4/C5 are not met).

        Parameters
        ----------
        q : RimNode
            The rim to project; its ``ellipse`` (if any) warm-starts the projection when
            ``ProjectionConfig.warm_start`` is set.

        Returns
        -------
        RimNode or None
            The projected rim (keypoints equally spaced in arc length) and its ellipse.
        """
        cfg = self.config.projection
        self.n_projections += 1
        x = q.x
        # the settings were validated by ProjectionConfig and the perimeter on entry: a
        # finite (n_x, 3) float ring is all project_stable needs to skip its checks
        trusted = (
            isinstance(x, np.ndarray)
            and x.dtype == np.float64
            and x.ndim == 2
            and x.shape[0] >= 3
            and x.shape[1] == 3
            and bool(np.isfinite(x).all())
        )
        try:
            res = project_stable(
                x,
                self.perimeter,
                lambda4=cfg.lambda4,
                lambda5=cfg.lambda5,
                init=q.ellipse if cfg.warm_start else None,
                time_limit=cfg.time_limit,
                tol=cfg.tol,
                spacing="arc",  # equal arc length: what the on-manifold geodesic reproduces
                check=not trusted,
            )
        except ValueError:
            return None
        if not np.all(np.isfinite(res.x)):
            return None
        if abs(res.ellipse.perimeter / self.perimeter - 1.0) > cfg.lambda4 + _C4_ROUNDING:
            return None
        return RimNode(np.asarray(res.x, dtype=np.float64), res.ellipse)

    def valid(self, q: RimNode) -> bool:
        """Whether the rim is collision-free in the scene.

        Parameters
        ----------
        q : RimNode
            The rim.

        Returns
        -------
        bool
        """
        return self.scene is None or self.scene.collision(q.x, check=False) is None

    def edge_valid(self, a: RimNode, b: RimNode) -> bool:
        """Whether the straight keypoint interpolation from ``a`` to ``b`` is collision-free.

        The interpolants are checked (unprojected, they lie within rounding of the chord
        between two nearby manifold points) at a spacing of half ``max_keypoint_step``;
        the end points are assumed checked.

        Parameters
        ----------
        a, b : RimNode
            Valid rims a step or two apart.

        Returns
        -------
        bool
        """
        if self.scene is None:
            return True
        d = max_displacement(a.x, b.x)
        m = math.ceil(d / (0.5 * self.config.max_keypoint_step))
        for k in range(1, m):
            t = k / m
            if self.scene.collision((1.0 - t) * a.x + t * b.x, check=False) is not None:
                return False
        return True

    def collision(self, q: RimNode) -> str | None:
        """What the rim collides with (see :meth:`soibag.scene.Scene.collision`), or ``None``.

        Parameters
        ----------
        q : RimNode
            The rim.

        Returns
        -------
        str or None
        """
        return None if self.scene is None else self.scene.collision(q.x, check=False)

    def escape(self, q: RimNode, limit: float, *, resolution: float = 0.0025) -> Escape | None:
        """The smallest rigid translation, at most ``limit``, that frees a rim in collision.

        Translations of ``resolution``, ``2·resolution``, ... up to ``limit`` are tried
        along the 26 directions of the cube's faces, edges and corners; at the first length
        that frees the rim along some direction, the direction whose translated rim keeps
        the keypoints and the bag's lower edge farthest from the object and the obstacles
        (:meth:`~soibag.scene.Scene.signed_distance_and_normal`) is taken.  A translated
        ellipse is an ellipse of the same perimeter with the same equal spacing, so a
        projected rim stays on the stable manifold.

        Parameters
        ----------
        q : RimNode
            The rim, metres.
        limit : float
            Longest translation tried, metres (0: none).
        resolution : float, optional
            Step of the translation's length, metres, positive.

        Returns
        -------
        Escape or None
            ``None`` when the rim is clear already (nothing to escape) or no translation
            of at most ``limit`` frees it.

        Raises
        ------
        ValueError
            A negative ``limit`` or a non-positive ``resolution``.
        """
        limit = check_positive(limit, "limit", allow_zero=True)
        resolution = check_positive(resolution, "resolution")
        scene = self.scene
        if scene is None:
            return None
        hit = scene.collision(q.x, check=False)
        if hit is None:
            return None
        drop = scene.bag_depth * np.asarray(scene.up)
        for k in range(1, math.floor(limit / resolution + 1e-9) + 1):
            m = k * resolution
            free = [d for d in _ESCAPE_DIRECTIONS
                    if scene.collision(q.x + m * d, check=False) is None]  # fmt: skip
            if not free:
                continue
            best, clearance = free[0], -math.inf
            for d in free:
                x = q.x + m * d
                c = float(scene.signed_distance_and_normal(np.vstack([x, x - drop]))[0].min())
                if c > clearance:
                    best, clearance = d, c
            t = m * best
            ellipse = q.ellipse
            if ellipse is not None:
                ellipse = replace(ellipse, center=ellipse.center + t)
            return Escape(RimNode(q.x + t, ellipse), t, m, hit)
        return None

    # -- metrics and steering ------------------------------------------------------------------

    def distance(self, a: RimNode, b: RimNode) -> float:
        """Chamfer distance between two rims (the nearest-node metric), metres.

        Parameters
        ----------
        a, b : RimNode
            Rims.

        Returns
        -------
        float
            ``mean_i min_j ‖a_i − b_j‖ + mean_j min_i ‖b_j − a_i‖``.
        """
        d_ab, d_ba = nearest_both(a.x, b.x, check=False)  # exact, one (n, n) matrix
        return float(d_ab.mean() + d_ba.mean())

    def displacement(self, a: RimNode, b: RimNode) -> float:
        """Largest keypoint displacement between two rims (the step metric), metres.

        Parameters
        ----------
        a, b : RimNode
            Rims in keypoint correspondence.

        Returns
        -------
        float
        """
        return max_displacement(a.x, b.x)

    def embed(self, q: RimNode) -> FloatArray:
        """The rim's keypoints ``(n_x, 3)``, for the vectorised nearest-node search.

        Parameters
        ----------
        q : RimNode
            The rim.

        Returns
        -------
        ndarray, shape (n_x, 3)
        """
        return q.x

    def batch_distance(self, stack: FloatArray, q: RimNode) -> FloatArray:
        """Chamfer distance from ``q`` to each rim of ``stack``.

        Parameters
        ----------
        stack : ndarray, shape (N, n_x, 3)
            Rims, metres.
        q : RimNode
            The query rim.

        Returns
        -------
        ndarray, shape (N,)
            Metres.
        """
        return _chamfer_batch(stack, q.x)

    def steer(self, a: RimNode, b: RimNode, step: float) -> RimNode:
        """Move every keypoint from ``a`` toward ``b`` so none moves more than ``step``.

        Parameters
        ----------
        a, b : RimNode
            From and toward.
        step : float
            Largest keypoint displacement, metres.

        Returns
        -------
        RimNode
            Raw (off the manifold); it carries ``a``'s ellipse as warm start (``b`` itself,
            copied, when within ``step``).
        """
        d = max_displacement(a.x, b.x)
        if d <= step:
            return RimNode(b.x.copy(), a.ellipse if b.ellipse is None else b.ellipse)
        return RimNode(a.x + (step / d) * (b.x - a.x), a.ellipse)

    # -- sampling ------------------------------------------------------------------------------

    def set_task(self, start: RimNode, goal: RimNode) -> None:
        """Set the current stage's start and goal (both projected) for the sampler.

        Parameters
        ----------
        start, goal : RimNode
            Projected rims.
        """
        self._start, self._goal = start, goal

    def sample(self, rng: np.random.Generator) -> RimNode:
        """A random rim near the task: an ellipse of perimeter ``ω`` (keypoints raw).

        Parameters
        ----------
        rng : numpy.random.Generator
            Random source.

        Returns
        -------
        RimNode
            Raw keypoints (no ellipse).

        Raises
        ------
        RuntimeError
            :meth:`set_task` was not called first.

        Notes
        -----
        Its centre scatters about a random point of the start–goal segment (standard
        deviation ``spread``, at most half the segment's length plus 1 cm), its
        plane is tilted up to ``max_tilt`` (scaled the same way) from the interpolated
        normal, its axis ratio is uniform in ``[min_axis_ratio, 1]`` and its major axis
        uniform in the plane; its keypoints follow the interpolated rim's order (the
        spreads are :class:`~soibag.planning.SamplingConfig`'s).
        """
        if self._start is None or self._goal is None:
            raise RuntimeError("set_task must be called before sampling")
        cfg = self.config.sampling
        s, g = self._start.x, self._goal.x
        cs, cg = s.mean(axis=0), g.mean(axis=0)
        reach = float(np.linalg.norm(cg - cs))
        scale = min(1.0, (0.5 * reach + 0.01) / cfg.spread)
        t = float(rng.uniform(0.0, 1.0))
        base = (1.0 - t) * s + t * g
        center = (1.0 - t) * cs + t * cg + rng.normal(0.0, cfg.spread * scale, 3)
        ns, ng = rim_normal(s), rim_normal(g)
        normal = (1.0 - t) * ns + t * ng
        nn = float(np.linalg.norm(normal))
        normal = ns if nn < 1e-9 else normal / nn
        tilt = float(rng.uniform(0.0, cfg.max_tilt * scale))
        ref = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = cross3(normal, ref)
        e1 /= np.linalg.norm(e1)
        axis = rotate_about(e1, normal, float(rng.uniform(0.0, 2.0 * np.pi)))
        normal = rotate_about(normal, axis, tilt)
        major = rotate_about(axis, normal, float(rng.uniform(0.0, np.pi)))
        ratio = float(rng.uniform(cfg.min_axis_ratio, 1.0))
        ring = _ellipse_ring(center, normal, major, ratio, self.perimeter, base)
        return RimNode(ring, None)
