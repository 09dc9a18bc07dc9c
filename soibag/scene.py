"""Collision scene of SOI planning: the object to bag, box obstacles and the rim test.

SOI planning (paper Sec. IV-C) discards every tree node "if the bag is in collision".  This
module says what that means for a rim configuration ``x`` (an ordered ring of ``n_x``
keypoints):

* the closed rim polyline ``x_1 x_2 ... x_n x_1`` must not cut the object's mesh or any box;
* the bag's body hanging below the rim, approximated as the rim swept down along ``-up`` by
  :attr:`Scene.bag_depth` (a ruled band of ``2 n_x`` triangles), must not cut them either;
* once any keypoint has risen past the object's bottom plane, the object's bottom outline
  (its footprint, ``BaggableObject.bottom_vertices``) must lie inside the rim's opening
  seen along ``up``: the object may only enter the bag through its mouth;
* with :class:`RimTool` s (the grippers that hold the rim), each tool — the segment from
  its keypoint to the tool point it carries rigidly — must keep its clearance from every
  obstacle box (the rim plan then says something of the tools, too).

The tests are exact for the polyline and the triangulated band: segment–box by the slab
method, segment–triangle by Möller–Trumbore, and every edge of the object's mesh and of each
box against every band triangle (two triangulated surfaces meet exactly when an edge of one
pierces a face of the other).  For the catalogue's objects the analytic signed distance is a
conservative prefilter only (a segment whose sampled distances prove, by the distance's
1-Lipschitz bound, that it stays clear of the mesh is skipped); everything it cannot clear
goes to the exact mesh test.  All tests are vectorised with numpy.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._validate import (
    check_array,
    check_direction,
    check_int,
    check_points,
    check_positive,
    check_ring,
    check_vector,
)
from soibag.geometry import (
    Box,
    box_signed_distance_and_normal,
    cross_rows,
    dot_rows,
    points_in_polygon,
)
from soibag.objects import BaggableObject

__all__ = ["Box", "RimTool", "Scene", "segments_hit_triangles"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# Determinant threshold (relative to the product of the edge lengths) below which a segment
# is treated as parallel to a triangle's plane in the Möller–Trumbore test.
_PARALLEL_RTOL = 1e-12
# A rim within this height of the object's bottom plane counts as having reached it (so
# a rim lying in the plane across the bottom face is caught by the footprint rule), metres.
_PLANE_TOL = 1e-9
# Samples per segment of the signed-distance prefilter.
_PREFILTER_SAMPLES = 5
# Points sampled along a tool's segment (its keypoint end included) for its clearance test.
_TOOL_SAMPLES = 5


@dataclass(frozen=True, repr=False)
class RimTool:
    """A rigid tool (a gripper) that holds the rim at one keypoint.

    The tool is the segment from keypoint ``node`` of the rim to ``x[node] + offset`` (the
    arm's tool point, carried rigidly with the grasp: its orientation is taken as it is
    now).  :meth:`Scene.collision` wants it ``clearance`` clear of every obstacle box,
    tested at :data:`_TOOL_SAMPLES` equally spaced points (so it may come up to
    ``|offset| / 8`` closer between them; give that as margin in ``clearance``).

    Parameters
    ----------
    node : int
        The grasped keypoint's index in the rim, ``>= 0`` (negative indices are refused;
        an index past the rim's ``n_x`` is refused by :meth:`Scene.collision`).
    offset : array_like, shape (3,)
        From the grasped keypoint to the tool point, metres (world frame).
    clearance : float
        Least distance from the obstacles, metres, ``>= 0``.
    name : str, optional
        How a collision names it (``"gripper 0"``, say).

    Raises
    ------
    ValueError
        A negative node or clearance, or an offset that is not 3 finite numbers.
    """

    node: int
    offset: FloatArray
    clearance: float
    name: str = "tool"

    def __post_init__(self) -> None:
        object.__setattr__(self, "node", check_int(self.node, "node", minimum=0))
        off = check_vector(self.offset, "offset", 3).copy()
        off.setflags(write=False)
        object.__setattr__(self, "offset", off)
        object.__setattr__(
            self, "clearance", check_positive(self.clearance, "clearance", allow_zero=True)
        )

    def __repr__(self) -> str:
        return (f"RimTool(node={self.node}, offset={np.round(self.offset, 4).tolist()}, "
                f"clearance={self.clearance:g}, name={self.name!r})")  # fmt: skip


def segments_hit_triangles(
    q0: ArrayLike, q1: ArrayLike, a: ArrayLike, b: ArrayLike, c: ArrayLike
) -> BoolArray:
    """Pairwise segment–triangle intersection (Möller–Trumbore), closed intervals.

    Parameters
    ----------
    q0, q1 : array_like, shape (P, 3)
        Segment end points, metres.
    a, b, c : array_like, shape (P, 3)
        Triangle corners, metres; pair ``k`` tests segment ``k`` against triangle ``k``.

    Returns
    -------
    ndarray of bool, shape (P,)
        Whether segment ``k`` meets triangle ``k`` (touching counts).  A segment lying in the
        triangle's plane is reported as not crossing (a measure-zero case; the rim tests
        that need it check containment separately).

    Raises
    ------
    ValueError
        An argument that is not a finite ``(P, 3)`` array with the same ``P`` as ``q0``.
    """
    p0 = check_array(q0, "q0", shape=(None, 3))
    size = p0.shape[0]
    p1, ta, tb, tc = (
        check_array(arr, name, shape=(size, 3))
        for arr, name in ((q1, "q1"), (a, "a"), (b, "b"), (c, "c"))
    )
    return _segments_hit_triangles(p0, p1, ta, tb, tc)


def _segments_hit_triangles(
    q0: FloatArray, q1: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray
) -> BoolArray:
    """:func:`segments_hit_triangles` on validated arrays (the hot path)."""
    if q0.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    d = q1 - q0
    e1 = b - a
    e2 = c - a
    pvec = cross_rows(d, e2)
    det = dot_rows(e1, pvec)
    scale = np.linalg.norm(d, axis=1) * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    ok = np.abs(det) > _PARALLEL_RTOL * scale
    inv = np.zeros_like(det)
    inv[ok] = 1.0 / det[ok]
    tvec = q0 - a
    u = dot_rows(tvec, pvec) * inv
    qvec = cross_rows(tvec, e1)
    v = dot_rows(d, qvec) * inv
    t = dot_rows(e2, qvec) * inv
    hit: BoolArray = ok & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t >= 0.0) & (t <= 1.0)
    return hit


def _aabb_overlap(
    lo1: FloatArray, hi1: FloatArray, lo2: FloatArray, hi2: FloatArray
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Index pairs (i, j) whose boxes [lo1_i, hi1_i] and [lo2_j, hi2_j] overlap."""
    m = np.ones((lo1.shape[0], lo2.shape[0]), dtype=bool)
    for k in range(3):
        m &= lo1[:, None, k] <= hi2[None, :, k]
        m &= hi1[:, None, k] >= lo2[None, :, k]
    i, j = np.nonzero(m)
    return i, j


def _segments_vs_triangles_any(
    q0: FloatArray, q1: FloatArray, tri: FloatArray, tri_lo: FloatArray, tri_hi: FloatArray
) -> BoolArray:
    """For each segment, whether it meets any triangle of ``tri`` (T,3,3); shape (S,)."""
    out = np.zeros(q0.shape[0], dtype=bool)
    if q0.shape[0] == 0 or tri.shape[0] == 0:
        return out
    i, j = _aabb_overlap(np.minimum(q0, q1), np.maximum(q0, q1), tri_lo, tri_hi)
    if i.size == 0:
        return out
    hit = _segments_hit_triangles(q0[i], q1[i], tri[j, 0], tri[j, 1], tri[j, 2])
    out[i[hit]] = True
    return out


@functools.lru_cache(maxsize=64)
def _band_indices(n: int, with_band: bool) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Index arrays of the band's segments (S,2) and triangles (T,3) into [rim; lower rim]."""
    i = np.arange(n)
    j = (i + 1) % n
    if not with_band:
        seg = np.stack([i, j], axis=1)
        tri = np.zeros((0, 3), dtype=np.intp)
    else:
        seg = np.concatenate(
            [
                np.stack([i, j], 1),
                np.stack([i, n + i], 1),
                np.stack([j, n + i], 1),
                np.stack([n + i, n + j], 1),
            ]
        )
        tri = np.concatenate([np.stack([i, j, n + i], 1), np.stack([j, n + j, n + i], 1)])
    # shared by every caller through the cache: read-only
    seg.setflags(write=False)
    tri.setflags(write=False)
    return seg, tri


def _polygon_edges_cross(p: FloatArray, q: FloatArray) -> bool:
    """Whether any edge of closed 2-D polygon ``p`` (N,2) properly crosses one of ``q`` (M,2)."""
    a, b = p, np.concatenate((p[1:], p[:1]))
    c, d = q, np.concatenate((q[1:], q[:1]))

    def orient(o: FloatArray, s: FloatArray, t: FloatArray) -> FloatArray:
        out: FloatArray = (s[..., 0] - o[..., 0]) * (t[..., 1] - o[..., 1]) - (
            s[..., 1] - o[..., 1]
        ) * (t[..., 0] - o[..., 0])
        return out

    A, B = a[:, None, :], b[:, None, :]
    C, D = c[None, :, :], d[None, :, :]
    d1 = orient(A, B, C)
    d2 = orient(A, B, D)
    d3 = orient(C, D, A)
    d4 = orient(C, D, B)
    return bool(np.any((d1 * d2 < 0.0) & (d3 * d4 < 0.0)))


@dataclass(frozen=True, eq=False)
class Scene:
    """The object being bagged and the user's box obstacles, with the rim collision test.

    Parameters
    ----------
    obj : BaggableObject or None, optional
        The object to bag (its mesh is an obstacle the rim must pass around, and its
        footprint must pass through the rim's opening).
    obstacles : sequence of Box, optional
        Further obstacles (the paper's "user-defined obstacle", Fig. 15j); one
        :class:`~soibag.geometry.Box` alone is accepted too.
    bag_depth : float, optional
        How far below the rim the bag's body hangs, metres (0 tests the rim polyline only).
    up : array_like, shape (3,), optional
        The world's up direction; the band hangs along ``-up``.  Defaults to the object's
        ``up`` (or ``+z`` without an object).
    footprint_rule : bool, optional
        Apply the footprint rule (the object may enter the bag only through its opening).
        Turning it off leaves the pure cutting tests.
    tools : sequence of RimTool, optional
        Grippers holding the rim, each kept its clearance from every obstacle box (not
        from the object: near it the loop's command guard keeps the tools clear).

    Notes
    -----
    With the band hanging along the object's own ``up``, the footprint rule implies that
    the rim and band cannot touch the object: the object lies in the prism over its
    footprint (the hull of its projection); a rim that has reached the bottom plane and
    surrounds the footprint, and the band below it, project onto the rim polygon's
    boundary, outside that prism; a rim wholly below the bottom plane, and its band, lie
    below the object.  The exact mesh tests are then skipped; they run for any other
    ``up`` and when the rule is off.
    """

    obj: BaggableObject | None = None
    obstacles: Sequence[Box] = ()
    bag_depth: float = 0.08
    up: FloatArray | None = None
    footprint_rule: bool = True
    tools: Sequence[RimTool] = ()
    _cache: dict[str, Any] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.obj is not None and not isinstance(self.obj, BaggableObject):
            raise TypeError(f"obj must be a BaggableObject or None, got {type(self.obj).__name__}")
        raw: object = self.obstacles
        if isinstance(raw, Box):
            raw = (raw,)
        elif isinstance(raw, (str, bytes)) or not isinstance(raw, Iterable):
            raise TypeError(f"obstacles must be a sequence of Box, got {type(raw).__name__}")
        obstacles = tuple(raw)
        for k, box in enumerate(obstacles):
            if not isinstance(box, Box):
                raise TypeError(f"obstacles[{k}] must be a Box, got {type(box).__name__}")
        object.__setattr__(self, "obstacles", obstacles)
        rawt: object = self.tools
        if isinstance(rawt, RimTool):
            rawt = (rawt,)
        elif isinstance(rawt, (str, bytes)) or not isinstance(rawt, Iterable):
            raise TypeError(f"tools must be a sequence of RimTool, got {type(rawt).__name__}")
        tools = tuple(rawt)
        for k, tool in enumerate(tools):
            if not isinstance(tool, RimTool):
                raise TypeError(f"tools[{k}] must be a RimTool, got {type(tool).__name__}")
        object.__setattr__(self, "tools", tools)
        depth = check_positive(self.bag_depth, "bag_depth", allow_zero=True)
        object.__setattr__(self, "bag_depth", depth)
        if self.up is None:
            up = np.array([0.0, 0.0, 1.0]) if self.obj is None else np.array(self.obj.up)
        else:
            up = check_direction(self.up, "up")
        up.setflags(write=False)
        object.__setattr__(self, "up", up)
        self._prepare()

    # -- precomputation ------------------------------------------------------------------------

    def _prepare(self) -> None:
        cache = self._cache
        up = np.asarray(self.up)
        ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        ex = ref - (ref @ up) * up
        ex /= np.linalg.norm(ex)
        ey = np.cross(up, ex)
        cache["plane_axes"] = np.column_stack([ex, ey])  # (3,2): world -> footprint plane
        cache["obj_up"] = up
        boxes = self.obstacles
        if boxes:
            cache["box_aabb"] = np.stack([b.aabb for b in boxes])  # (B,2,3)
            edges = np.concatenate([b.edges for b in boxes])  # (12B,2,3)
            cache["box_edges"] = edges
        obj = self.obj
        if obj is None:
            return
        mesh = obj.mesh
        verts = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.intp)
        tri = verts[faces]  # (F,3,3)
        cache["tri"] = tri
        cache["tri_lo"] = tri.min(axis=1)
        cache["tri_hi"] = tri.max(axis=1)
        edges = verts[np.asarray(mesh.edges_unique, dtype=np.intp)]  # (E,2,3)
        cache["obj_edges"] = edges
        cache["obj_edge_lo"] = edges.min(axis=1)
        cache["obj_edge_hi"] = edges.max(axis=1)
        cache["obj_aabb"] = np.asarray(mesh.bounds, dtype=np.float64)
        convex = bool(mesh.is_convex)
        cache["convex"] = convex
        if convex:
            cache["face_normals"] = np.asarray(mesh.face_normals, dtype=np.float64)
            cache["face_offsets"] = np.einsum("ij,ij->i", cache["face_normals"], tri[:, 0])
        # Analytic distance prefilter: usable when the object has an analytic shape; the
        # margin bounds how far outside that shape the mesh reaches (0 for inscribed meshes).
        analytic = obj.has_analytic_distance
        cache["analytic"] = analytic
        if analytic:
            probe = np.concatenate([verts, edges.mean(axis=1), tri.mean(axis=1)])
            margin = float(max(0.0, np.max(obj.signed_distance(probe))))
            cache["margin"] = margin + 1e-6
        obj_up = np.asarray(obj.up)
        ref = np.array([1.0, 0.0, 0.0]) if abs(obj_up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        fx = ref - (ref @ obj_up) * obj_up
        fx /= np.linalg.norm(fx)
        cache["plane_axes"] = np.column_stack([fx, np.cross(obj_up, fx)])
        cache["obj_up"] = obj_up
        cache["up_aligned"] = bool(float(obj_up @ np.asarray(self.up)) > 1.0 - 1e-12)
        cache["bottom_height"] = float(obj.bottom_height)
        cache["footprint"] = obj.bottom_vertices() @ cache["plane_axes"]

    # -- geometry of the bag -------------------------------------------------------------------

    def band(self, x: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The segments and triangles of the rim and the band hanging below it.

        Parameters
        ----------
        x : array_like, shape (n_x, 3)
            Rim keypoints in ring order, metres.

        Returns
        -------
        segments : ndarray, shape (S, 2, 3)
            The rim's ``n_x`` edges, then (when ``bag_depth > 0``) the band's vertical,
            diagonal and lower edges (``S = 4 n_x``), metres.
        triangles : ndarray, shape (T, 3, 3)
            The band's ``2 n_x`` triangles (``T = 0`` when ``bag_depth == 0``), metres.
        """
        r = check_ring(x, "x")
        return self._band(r)

    def _band(self, r: FloatArray) -> tuple[FloatArray, FloatArray]:
        pts, seg_idx, tri_idx = self._band_points(r)
        return pts[seg_idx], pts[tri_idx]

    def _band_points(self, r: FloatArray) -> tuple[FloatArray, NDArray[np.intp], NDArray[np.intp]]:
        """The rim and (with a band) the lower rim stacked (n or 2n, 3), and the indices
        of the band's segments and triangles into them."""
        n = r.shape[0]
        seg_idx, tri_idx = _band_indices(n, self.bag_depth > 0.0)
        if self.bag_depth == 0.0:
            return r, seg_idx, tri_idx
        pts = np.empty((2 * n, 3))
        pts[:n] = r
        np.subtract(r, self.bag_depth * np.asarray(self.up), out=pts[n:])
        return pts, seg_idx, tri_idx

    # -- distances -----------------------------------------------------------------------------

    def signed_distance_and_normal(self, points: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Signed distance of each point to the nearest of the object and the obstacles.

        Parameters
        ----------
        points : array_like, shape (N, 3)
            Query points, metres.

        Returns
        -------
        distance : ndarray, shape (N,)
            Metres to the nearest surface; negative inside the object or a box, ``inf``
            in a scene with neither.
        normal : ndarray, shape (N, 3)
            The outward unit normal of that nearest surface (zero in an empty scene).
        """
        p = check_points(points, "points", min_points=0)
        if p.shape[0] == 0:
            return np.zeros(0), np.zeros((0, 3))
        if self.obj is not None:
            d, n = self.obj.signed_distance_and_normal(p)
        else:
            d, n = np.full(p.shape[0], np.inf), np.zeros_like(p)
        for box in self.obstacles:
            db, nb = box.signed_distance(p)
            closer = db < d
            d = np.where(closer, db, d)
            n = np.where(closer[:, None], nb, n)
        return d, n

    # -- the test ------------------------------------------------------------------------------

    def rim_clear(self, x: ArrayLike, *, check: bool = True) -> bool:
        """Whether the rim ``x`` and the bag below it are collision-free (see the module).

        Parameters
        ----------
        x : array_like, shape (n_x, 3)
            Rim keypoints in ring order, metres.
        check : bool, optional
            Validate ``x`` (``False``: a finite float ``(n_x, 3)`` array, for hot paths).

        Returns
        -------
        bool
            ``True`` when the rim polyline and the band hanging below it cut neither the
            object nor any obstacle, and the object's footprint lies inside the rim's
            opening once the rim has risen past the object's bottom.
        """
        return self.collision(x, check=check) is None

    def collision(self, x: ArrayLike, *, check: bool = True) -> str | None:
        """What the rim ``x`` collides with, or ``None`` when it is clear.

        Parameters
        ----------
        x : array_like, shape (n_x, 3)
            Rim keypoints in ring order, metres.
        check : bool, optional
            Validate ``x`` (``False``: a finite float ``(n_x, 3)`` array with at least
            three rows, e.g. the planner's own rims, whose validation would dominate).

        Returns
        -------
        str or None
            ``"object"``, ``"footprint"`` (the rim rose past the object's bottom without
            encircling its footprint), ``"obstacle k"``, ``"<tool name> near obstacle
            k"`` (a :class:`RimTool` within its clearance of box ``k``), or ``None``.

        Raises
        ------
        ValueError
            A tool's node past the rim's last keypoint (or, with ``check``, a bad rim).
        """
        r: FloatArray = check_ring(x, "x") if check else np.asarray(x)
        c = self._cache
        lo, hi = r.min(axis=0), r.max(axis=0)
        if self.bag_depth > 0.0:  # the lower rim's bounds (rounding is monotone: exact)
            drop = self.bag_depth * np.asarray(self.up)
            lo, hi = np.minimum(lo, lo - drop), np.maximum(hi, hi - drop)
        seg: FloatArray | None = None
        tri: FloatArray = np.zeros((0, 3, 3))
        if self.obj is not None:
            if self.footprint_rule and self._footprint_violated(r):
                return "footprint"
            obj_lo, obj_hi = c["obj_aabb"]
            implied = self.footprint_rule and c["up_aligned"]
            if not implied and bool(np.all(lo <= obj_hi)) and bool(np.all(hi >= obj_lo)):
                seg, tri = self._band(r)
                if self._hits_object(seg, tri):
                    return "object"
        if self.obstacles:
            aabb: FloatArray = c["box_aabb"]
            cand = np.flatnonzero(
                np.all(aabb[:, 0] <= hi, axis=1) & np.all(aabb[:, 1] >= lo, axis=1)
            )
            if cand.size:
                if seg is None:
                    seg, tri = self._band(r)
                for k in self._hit_boxes(seg, tri, cand):
                    return f"obstacle {k}"
            if self.tools:
                return self._tool_collision(r)
        return None

    def _tool_collision(self, r: FloatArray) -> str | None:
        """The first tool within its clearance of an obstacle box, named, or ``None``."""
        aabb: FloatArray = self._cache["box_aabb"]
        s = np.linspace(0.0, 1.0, _TOOL_SAMPLES)[:, None]
        for tool in self.tools:
            if tool.node >= r.shape[0]:
                raise ValueError(f"{tool.name}'s node {tool.node} is past the rim's last "
                                 f"keypoint ({r.shape[0] - 1})")  # fmt: skip
            a = r[tool.node]
            pts = a + s * tool.offset
            lo = pts.min(axis=0) - tool.clearance
            hi = pts.max(axis=0) + tool.clearance
            near = np.all(aabb[:, 0] <= hi, axis=1) & np.all(aabb[:, 1] >= lo, axis=1)
            cand = np.flatnonzero(near)
            for k in cand:
                box = self.obstacles[int(k)]
                d, _ = box_signed_distance_and_normal(pts, box.center, box.size, box.rotation)
                if float(d.min()) < tool.clearance:
                    return f"{tool.name} near obstacle {int(k)}"
        return None

    def _footprint_violated(self, r: FloatArray) -> bool:
        c = self._cache
        h = r @ c["obj_up"]
        if float(h.max()) < float(c["bottom_height"]) - _PLANE_TOL:
            return False
        axes: FloatArray = c["plane_axes"]
        poly = r @ axes
        foot: FloatArray = c["footprint"]
        e = np.concatenate((poly[1:], poly[:1])) - poly  # (n,2) edges
        nxt = np.concatenate((e[1:], e[:1]))
        turn = e[:, 0] * nxt[:, 1] - e[:, 1] * nxt[:, 0]
        if float(turn.min()) > 0.0 or float(turn.max()) < 0.0:
            # Convex rim polygon: the footprint is inside iff each of its vertices lies on
            # the inner side of every rim edge.
            w_x = foot[None, :, 0] - poly[:, None, 0]
            w_y = foot[None, :, 1] - poly[:, None, 1]
            side = e[:, None, 0] * w_y - e[:, None, 1] * w_x
            return not bool(np.all(side > 0.0) if turn[0] > 0.0 else np.all(side < 0.0))
        inside = points_in_polygon(foot, poly, check=False)
        if not bool(np.all(inside)):
            return True
        # Non-convex rim: also no rim edge may cross a footprint edge.
        return _polygon_edges_cross(poly, foot)

    def _hits_object(self, seg: FloatArray, tri: FloatArray) -> bool:
        c = self._cache
        q0, q1 = seg[:, 0], seg[:, 1]
        obj_lo, obj_hi = c["obj_aabb"]
        seg_lo = np.minimum(q0, q1)
        seg_hi = np.maximum(q0, q1)
        near = np.all(seg_lo <= obj_hi, axis=1) & np.all(seg_hi >= obj_lo, axis=1)
        if tri.shape[0]:
            tri_lo = tri.min(axis=1)
            tri_hi = tri.max(axis=1)
            tri_near = np.all(tri_lo <= obj_hi, axis=1) & np.all(tri_hi >= obj_lo, axis=1)
        else:
            tri_lo = tri_hi = np.zeros((0, 3))
            tri_near = np.zeros(0, dtype=bool)
        if not near.any() and not tri_near.any():
            return False
        if c["analytic"]:
            near, tri_near = self._analytic_prefilter(seg, tri, near, tri_near)
        idx = np.flatnonzero(near)
        if idx.size:
            crossing = _segments_vs_triangles_any(
                q0[idx], q1[idx], c["tri"], c["tri_lo"], c["tri_hi"]
            )
            if crossing.any():
                return True
            # A segment that crosses no face is either wholly inside or wholly outside.
            if self._inside_object(q0[idx]).any():
                return True
        tidx = np.flatnonzero(tri_near)
        if tidx.size:
            t = tri[tidx]
            edges: FloatArray = c["obj_edges"]
            i, j = _aabb_overlap(c["obj_edge_lo"], c["obj_edge_hi"], tri_lo[tidx], tri_hi[tidx])
            if (
                i.size
                and _segments_hit_triangles(
                    edges[i, 0], edges[i, 1], t[j, 0], t[j, 1], t[j, 2]
                ).any()
            ):
                return True
        return False

    def _analytic_prefilter(
        self, seg: FloatArray, tri: FloatArray, near: BoolArray, tri_near: BoolArray
    ) -> tuple[BoolArray, BoolArray]:
        """Drop segments/triangles the analytic distance proves clear of the mesh."""
        obj = self.obj
        if obj is None:  # pragma: no cover - guarded by the caller
            return near, tri_near
        margin = float(self._cache["margin"])
        idx = np.flatnonzero(near)
        tidx = np.flatnonzero(tri_near)
        m = _PREFILTER_SAMPLES
        s = np.linspace(0.0, 1.0, m)
        w0 = (1.0 - s)[None, :, None]
        w1 = s[None, :, None]
        pts = [(seg[idx, 0, None, :] * w0 + seg[idx, 1, None, :] * w1).reshape(-1, 3)]
        if tidx.size:
            centres = tri[tidx].mean(axis=1)
            pts.append(centres)
        d = self._sdf(np.concatenate(pts))
        ds = d[: idx.size * m].reshape(idx.size, m)
        seg_len = np.linalg.norm(seg[idx, 1] - seg[idx, 0], axis=1)
        sub = seg_len / (m - 1)
        # On each sub-interval the distance is at least (d_k + d_{k+1} - sub)/2 (1-Lipschitz).
        lower = 0.5 * (ds[:, :-1] + ds[:, 1:] - sub[:, None])
        seg_clear = np.all(lower > margin, axis=1)
        near = near.copy()
        near[idx[seg_clear]] = False
        if tidx.size:
            dc = d[idx.size * m :]
            radius = np.max(np.linalg.norm(tri[tidx] - centres[:, None, :], axis=2), axis=1)
            tri_clear = dc - radius > margin
            tri_near = tri_near.copy()
            tri_near[tidx[tri_clear]] = False
        return near, tri_near

    def _sdf(self, p: FloatArray) -> FloatArray:
        """The object's signed distance (analytic, so cheap: the prefilter only runs then)."""
        obj = self.obj
        if obj is None:  # pragma: no cover - guarded by the caller
            return np.full(p.shape[0], np.inf)
        return obj.signed_distance(p)

    def _inside_object(self, p: FloatArray) -> BoolArray:
        c = self._cache
        if c["convex"]:
            n: FloatArray = c["face_normals"]
            off: FloatArray = c["face_offsets"]
            inside: BoolArray = np.all(p @ n.T - off[None, :] <= 0.0, axis=1)
            return inside
        obj = self.obj
        if obj is None:  # pragma: no cover - guarded by the caller
            return np.zeros(p.shape[0], dtype=bool)
        out: BoolArray = np.asarray(obj.mesh.contains(p), dtype=bool)
        return out

    def _hit_boxes(self, seg: FloatArray, tri: FloatArray, cand: NDArray[np.intp]) -> list[int]:
        boxes = self.obstacles
        c = self._cache
        hits: list[int] = []
        edges: FloatArray = c["box_edges"]
        if tri.shape[0]:
            tri_lo = tri.min(axis=1)
            tri_hi = tri.max(axis=1)
        for k in cand:
            box = boxes[int(k)]
            if box.segments_intersect(seg[:, 0], seg[:, 1], check=False).any():
                hits.append(int(k))
                continue
            if tri.shape[0]:
                e = edges[12 * k : 12 * k + 12]
                i, j = _aabb_overlap(e.min(axis=1), e.max(axis=1), tri_lo, tri_hi)
                if (
                    i.size
                    and _segments_hit_triangles(
                        e[i, 0], e[i, 1], tri[j, 0], tri[j, 1], tri[j, 2]
                    ).any()
                ):
                    hits.append(int(k))
        return hits
