"""Baggable objects: a rigid mesh suspended in the world, its bottom outline and its distance field.

The paper bags four objects (coffee box, canned pineapple, grapefruit, 3D-printed triangular
prism; its Fig. 6) whose bottom vertices ``V`` it scanned.  Here an object is any
:class:`trimesh.Trimesh` placed in the world; its *bottom outline* ``V`` (Sec. IV-B) is the
convex outline of the mesh projected along the up axis, laid in the plane of the mesh's lowest
point.  The catalogue's objects also carry an analytic shape, so their signed distances (used
by the simulator's contact model and the planner's collision checks) are exact and fast;
any other mesh uses trimesh's exact mesh queries.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import ConvexHull, QhullError

from soibag._validate import (
    check_array,
    check_direction,
    check_points,
    check_positive,
    check_vector,
    warn_length_scale,
    warn_user,
)
from soibag.errors import UnitsWarning
from soibag.frames import Frame

__all__ = ["BaggableObject", "Catalogue", "catalogue", "load_object"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Height of the catalogue objects' bottom centre above the world origin, metres.
CATALOGUE_BOTTOM = np.array([0.0, 0.0, 0.40])
CATALOGUE_BOTTOM.setflags(write=False)  # a module constant: no caller may move the catalogue


# --------------------------------------------------------------------------------------------
# Analytic shapes (local frame: the shape is centred at the origin, its axis along local z).
# A profile function returns, for local xy points (N,2), the exact signed distance to the
# 2-D outline and its unit outward gradient (N,2).
# --------------------------------------------------------------------------------------------

Profile2D = Callable[[FloatArray], tuple[FloatArray, FloatArray]]


def _rect_profile(hx: float, hy: float) -> Profile2D:
    h = np.array([hx, hy])

    def profile(xy: FloatArray) -> tuple[FloatArray, FloatArray]:
        q = np.abs(xy) - h
        qpos = np.maximum(q, 0.0)
        out = np.hypot(qpos[:, 0], qpos[:, 1])
        d = out + np.minimum(np.maximum(q[:, 0], q[:, 1]), 0.0)
        sign = np.where(xy >= 0.0, 1.0, -1.0)
        is_out = out > 0.0
        safe = np.where(is_out, out, 1.0)
        # inside, the gradient is the outward axis of the nearest side (x on a tie)
        along_x = q[:, 0] >= q[:, 1]
        g = np.empty_like(xy)
        g[:, 0] = np.where(is_out, qpos[:, 0] / safe, along_x) * sign[:, 0]
        g[:, 1] = np.where(is_out, qpos[:, 1] / safe, ~along_x) * sign[:, 1]
        return d, g

    return profile


def _circle_profile(r: float) -> Profile2D:
    def profile(xy: FloatArray) -> tuple[FloatArray, FloatArray]:
        rho = np.hypot(xy[:, 0], xy[:, 1])
        nz = rho > 0.0
        safe = np.where(nz, rho, 1.0)
        g = np.empty_like(xy)
        g[:, 0] = np.where(nz, xy[:, 0] / safe, 1.0)  # the axis itself: any direction will do
        g[:, 1] = np.where(nz, xy[:, 1] / safe, 0.0)
        return rho - r, g

    return profile


def _polygon_profile(poly: FloatArray) -> Profile2D:
    """Exact signed distance to a convex counter-clockwise polygon (k, 2)."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    e = b - a
    e_len2 = np.sum(e * e, axis=1)
    outward = np.column_stack([e[:, 1], -e[:, 0]]) / np.sqrt(e_len2)[:, None]

    def profile(xy: FloatArray) -> tuple[FloatArray, FloatArray]:
        # (N, k) work arrays: k is the number of edges, small.
        rel_x = xy[:, 0:1] - a[None, :, 0]
        rel_y = xy[:, 1:2] - a[None, :, 1]
        t = np.clip((rel_x * e[:, 0] + rel_y * e[:, 1]) / e_len2, 0.0, 1.0)
        dx = rel_x - t * e[:, 0]
        dy = rel_y - t * e[:, 1]
        dist = np.hypot(dx, dy)
        j = np.argmin(dist, axis=1)
        rows = np.arange(xy.shape[0])
        dmin = dist[rows, j]
        plane = rel_x * outward[:, 0] + rel_y * outward[:, 1]
        inside = np.all(plane <= 0.0, axis=1)
        d = np.where(inside, -dmin, dmin)
        g = np.empty_like(xy)
        safe = np.where(dmin > 0.0, dmin, 1.0)
        g[:, 0] = dx[rows, j] / safe
        g[:, 1] = dy[rows, j] / safe
        # inside (or on the boundary) the gradient is the outward normal of the nearest edge
        k_in = np.argmax(plane, axis=1)
        use_n = inside | (dmin == 0.0)
        g[use_n] = outward[k_in[use_n]]
        return d, g

    return profile


@dataclass(frozen=True, eq=False)
class _Extrusion:
    """A 2-D profile extruded along local z over ``[-half_height, half_height]``."""

    profile: Profile2D
    half_height: float

    def sdf(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        d2, g2 = self.profile(p[:, :2])
        dz = np.abs(p[:, 2]) - self.half_height
        q1 = np.maximum(d2, 0.0)
        q2 = np.maximum(dz, 0.0)
        out = np.hypot(q1, q2)
        d = out + np.minimum(np.maximum(d2, dz), 0.0)
        is_out = out > 0.0
        safe = np.where(is_out, out, 1.0)
        # inside, the gradient is that of the nearer of the side and the cap
        side = d2 >= dz
        w1 = np.where(is_out, q1 / safe, side)
        w2 = np.where(is_out, q2 / safe, ~side)
        n = np.empty_like(p)
        n[:, :2] = w1[:, None] * g2
        n[:, 2] = np.where(p[:, 2] >= 0.0, w2, -w2)
        return d, n


@dataclass(frozen=True, eq=False)
class _Sphere:
    radius: float

    def sdf(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        rho = np.linalg.norm(p, axis=1)
        n = np.zeros_like(p)
        nz = rho > 0.0
        n[nz] = p[nz] / rho[nz, None]
        n[~nz] = (0.0, 0.0, 1.0)
        return rho - self.radius, n


_Shape = _Extrusion | _Sphere


@dataclass(frozen=True, eq=False)
class _Analytic:
    shape: _Shape
    pose: Frame  # local -> world

    def sdf(self, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        # ``points`` are validated by the caller; this is the contact model's hot path
        rot = self.pose.rotation
        d, n_local = self.shape.sdf((points - self.pose.origin) @ rot)
        return d, n_local @ rot.T

    def translated(self, offset: FloatArray) -> _Analytic:
        return _Analytic(self.shape, Frame(self.pose.rotation, self.pose.origin + offset))


# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False, repr=False)
class BaggableObject:
    """A rigid object suspended in the world, to be bagged.

    Parameters
    ----------
    name : str
        Identifier (the catalogue's key, or the file stem of a loaded mesh).
    mesh : trimesh.Trimesh
        The object's surface in world coordinates, metres.  A watertight mesh gives exact
        signed distances; a mesh that is not watertight is replaced by its convex hull for
        distance queries (a warning is logged).
    up : array_like, shape (3,), optional
        The world's up direction; the bag rises along it to envelop the object.

    Notes
    -----
    The bottom outline ``V`` the bag's rim must pass (Sec. IV-B) is
    :meth:`bottom_vertices`.  Distances are signed: positive outside, negative inside.

    The mesh is held, not copied: treat it as read-only.  Moving it in place (for example
    ``obj.mesh.apply_translation``) would leave a catalogue object's analytic distance
    field behind; use :meth:`translated`, which moves both.
    """

    name: str
    mesh: trimesh.Trimesh
    up: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]), kw_only=True)
    _analytic: _Analytic | None = field(default=None, repr=False, kw_only=True)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise TypeError("name must be a non-empty string")
        if not isinstance(self.mesh, trimesh.Trimesh):
            raise TypeError(f"mesh must be a trimesh.Trimesh, got {type(self.mesh).__name__}")
        if len(self.mesh.faces) == 0 or len(self.mesh.vertices) < 4:
            raise ValueError("mesh must have at least 4 vertices and one face")
        verts = np.asarray(self.mesh.vertices, dtype=np.float64)
        if not np.all(np.isfinite(verts)):
            raise ValueError("mesh vertices contain NaN or infinite values")
        unit_up = check_direction(self.up, "up")
        unit_up.setflags(write=False)
        object.__setattr__(self, "up", unit_up)

    def __repr__(self) -> str:
        size = np.ptp(np.asarray(self.mesh.vertices, dtype=np.float64), axis=0)
        dims = " x ".join(f"{100.0 * x:.3g}" for x in size)
        return (
            f"BaggableObject(name={self.name!r}, size_cm=({dims}), "
            f"vertices={len(self.mesh.vertices)}, faces={len(self.mesh.faces)})"
        )

    # -- geometry -----------------------------------------------------------------------------

    @property
    def bounds(self) -> FloatArray:
        """Axis-aligned bounding box ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``, (2, 3)."""
        return np.asarray(self.mesh.bounds, dtype=np.float64).copy()

    @property
    def centroid(self) -> FloatArray:
        """Centre of the bounding box, (3,) metres."""
        b = self.bounds
        out: FloatArray = 0.5 * (b[0] + b[1])
        return out

    @property
    def bottom_height(self) -> float:
        """Height of the lowest vertex along :attr:`up`, metres."""
        return float(np.min(np.asarray(self.mesh.vertices) @ self.up))

    @property
    def top_height(self) -> float:
        """Height of the highest vertex along :attr:`up`, metres."""
        return float(np.max(np.asarray(self.mesh.vertices) @ self.up))

    def _up_frame(self) -> Frame:
        z = self.up
        ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = ref - (ref @ z) * z
        x /= np.linalg.norm(x)
        return Frame(np.column_stack([x, np.cross(z, x), z]), np.zeros(3))

    def bottom_vertices(self) -> FloatArray:
        """The coplanar bottom outline ``V`` the bag must pass (Sec. IV-B).

        Returns
        -------
        ndarray, shape (n_v, 3)
            The vertices of the convex hull of the mesh projected along :attr:`up`, in
            counter-clockwise order about ``up``, laid in the plane (normal ``up``) through
            the mesh's lowest point, world coordinates in metres.  For a box this is its
            bottom face, for a sphere the outline of its equator at the height of its pole.
        """
        frame = self._up_frame()
        local = frame.from_world(np.asarray(self.mesh.vertices, dtype=np.float64))
        xy = local[:, :2]
        try:
            hull = ConvexHull(xy)
        except QhullError as exc:
            raise ValueError(f"object {self.name!r} has no 2-D footprint: {exc}") from None
        ring = xy[hull.vertices]  # counter-clockwise for 2-D hulls
        out = np.column_stack([ring, np.full(len(ring), local[:, 2].min())])
        return frame.to_world(out)

    # -- distance queries ---------------------------------------------------------------------

    @property
    def has_analytic_distance(self) -> bool:
        """Whether distances come from an exact analytic shape (the catalogue's primitives).

        Otherwise they come from trimesh's mesh queries, which are exact for the mesh but
        much slower.
        """
        return self._analytic is not None

    def signed_distance_and_normal(self, points: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Signed distance to the surface and its unit outward gradient.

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
        if p.shape[0] == 0:
            return np.zeros(0), np.zeros((0, 3))
        if self._analytic is not None:
            return self._analytic.sdf(p)
        return _mesh_sdf(self._distance_mesh, p)

    def signed_distance(self, points: ArrayLike) -> FloatArray:
        """Signed distance to the surface, shape (N,), metres (positive outside).

        Parameters
        ----------
        points : array_like, shape (N, 3)
            Query points, world coordinates, metres.
        """
        return self.signed_distance_and_normal(points)[0]

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Whether each point lies strictly inside the object, shape (N,).

        Parameters
        ----------
        points : array_like, shape (N, 3)
            Query points, world coordinates, metres.
        """
        return self.signed_distance(points) < 0.0

    @property
    def _distance_mesh(self) -> trimesh.Trimesh:
        cached: trimesh.Trimesh | None = self.__dict__.get("_dmesh")
        if cached is None:
            if self.mesh.is_watertight:
                cached = self.mesh
            else:
                logger.warning(
                    "mesh of %r is not watertight: its convex hull is used for distances",
                    self.name,
                )
                cached = self.mesh.convex_hull
            self.__dict__["_dmesh"] = cached
        return cached

    # -- placement ----------------------------------------------------------------------------

    def translated(self, offset: ArrayLike) -> BaggableObject:
        """A copy moved by ``offset``.

        Parameters
        ----------
        offset : array_like, shape (3,)
            Translation, metres.
        """
        off = check_vector(offset, "offset", 3)
        mesh = self.mesh.copy()
        mesh.apply_translation(off)
        analytic = None if self._analytic is None else self._analytic.translated(off)
        return BaggableObject(self.name, mesh, up=self.up, _analytic=analytic)


def _mesh_sdf(mesh: trimesh.Trimesh, p: FloatArray) -> tuple[FloatArray, FloatArray]:
    closest, dist, tri = trimesh.proximity.closest_point(mesh, p)  # type: ignore[no-untyped-call]
    inside = mesh.contains(p)
    sign = np.where(inside, -1.0, 1.0)
    diff = p - np.asarray(closest)
    dist = np.asarray(dist, dtype=np.float64)
    normal = np.asarray(mesh.face_normals, dtype=np.float64)[np.asarray(tri)].copy()
    far = dist > 1e-9
    normal[far] = sign[far, None] * diff[far] / dist[far, None]
    return sign * dist, normal


# --------------------------------------------------------------------------------------------
# Catalogue
# --------------------------------------------------------------------------------------------


def _extruded(
    name: str, mesh: trimesh.Trimesh, profile: Profile2D, height: float
) -> BaggableObject:
    """Place a z-extruded shape of the given height with its bottom centre at the default spot."""
    pose = Frame(np.eye(3), CATALOGUE_BOTTOM + np.array([0.0, 0.0, 0.5 * height]))
    mesh = mesh.copy()
    mesh.apply_translation(pose.origin)
    return BaggableObject(name, mesh, _analytic=_Analytic(_Extrusion(profile, 0.5 * height), pose))


def _box(name: str, sx: float, sy: float, sz: float) -> BaggableObject:
    mesh = trimesh.creation.box(extents=(sx, sy, sz))
    return _extruded(name, mesh, _rect_profile(0.5 * sx, 0.5 * sy), sz)


def _cylinder(name: str, radius: float, height: float) -> BaggableObject:
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=64)
    return _extruded(name, mesh, _circle_profile(radius), height)


def _prism(name: str, side: float, height: float) -> BaggableObject:
    # equilateral triangle centred on its centroid, counter-clockwise
    ang = np.deg2rad([90.0, 210.0, 330.0])
    tri = (side / np.sqrt(3.0)) * np.column_stack([np.cos(ang), np.sin(ang)])
    pts = np.vstack(
        [
            np.column_stack([tri, np.full(3, -0.5 * height)]),
            np.column_stack([tri, np.full(3, 0.5 * height)]),
        ]
    )
    mesh = trimesh.convex.convex_hull(pts)
    return _extruded(name, mesh, _polygon_profile(tri), height)


def _sphere(name: str, radius: float) -> BaggableObject:
    centre = CATALOGUE_BOTTOM + np.array([0.0, 0.0, radius])
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    mesh.apply_translation(centre)
    return BaggableObject(
        name, mesh, _analytic=_Analytic(_Sphere(radius), Frame(np.eye(3), centre))
    )


def _milk_carton(name: str) -> BaggableObject:
    # a 1 l gable-top carton: 7 cm square, 19.5 cm to the shoulder, 3.5 cm gable
    w, h, g = 0.07, 0.195, 0.035
    base = np.array([[x, y, z] for z in (0.0, h) for x in (-w / 2, w / 2) for y in (-w / 2, w / 2)])
    ridge = np.array([[0.0, -w / 2, h + g], [0.0, w / 2, h + g]])
    mesh = trimesh.convex.convex_hull(np.vstack([base, ridge]))
    mesh.apply_translation(CATALOGUE_BOTTOM)
    return BaggableObject(name, mesh)


def _water_bottle(name: str) -> BaggableObject:
    # a 0.5 l bottle: 6.6 cm body, shoulder tapering to a 2.4 cm neck, 23 cm tall
    profile = np.array(
        [
            [0.0, 0.0],
            [0.030, 0.0],
            [0.033, 0.008],
            [0.033, 0.150],
            [0.020, 0.190],
            [0.012, 0.200],
            [0.012, 0.230],
            [0.0, 0.230],
        ]
    )
    mesh = trimesh.creation.revolve(profile, sections=48)
    mesh.apply_translation(CATALOGUE_BOTTOM)
    return BaggableObject(name, mesh)


class Catalogue(dict[str, BaggableObject]):
    """The dict :func:`catalogue` returns: an unknown name's ``KeyError`` lists the known ones.

    Parameters
    ----------
    *args, **kwargs
        As for :class:`dict`.
    """

    def __missing__(self, key: str) -> BaggableObject:
        known = ", ".join(sorted(self))
        raise KeyError(
            f"no object {key!r} in the catalogue; known objects: {known} "
            "(load any mesh with soibag.objects.load_object)"
        )


def catalogue() -> Catalogue:
    """Six everyday objects with realistic dimensions, suspended ready for bagging.

    The first four are the paper's (Fig. 6 f–i); dimensions are those of typical
    retail items.  Each object's bottom centre is at ``(0, 0, 0.40)`` m with up ``+z``.

    Returns
    -------
    dict of str to BaggableObject
        ``coffee_box`` (10 × 6 × 16 cm box), ``canned_pineapple`` (⌀ 8.4 cm × 11 cm
        cylinder), ``grapefruit`` (⌀ 11 cm sphere), ``triangular_prism`` (12 cm equilateral
        triangle × 10 cm), ``milk_carton`` (7 × 7 cm gable-top carton, 23 cm), and
        ``water_bottle`` (⌀ 6.6 cm bottle, 23 cm).  A new :class:`Catalogue` (a ``dict``)
        on every call; an unknown name raises a ``KeyError`` that lists the known ones.
    """
    objs = [
        _box("coffee_box", 0.10, 0.06, 0.16),
        _cylinder("canned_pineapple", 0.042, 0.11),
        _sphere("grapefruit", 0.055),
        _prism("triangular_prism", 0.12, 0.10),
        _milk_carton("milk_carton"),
        _water_bottle("water_bottle"),
    ]
    return Catalogue((o.name, o) for o in objs)


def load_object(
    path: str | os.PathLike[str], *, name: str | None = None, scale: float = 1.0
) -> BaggableObject:
    """Load any mesh file trimesh reads (STL, PLY, OBJ, OFF, GLB, ...) as an object.

    Parameters
    ----------
    path : str or path-like
        The mesh file; its coordinates are taken as world coordinates.
    name : str, optional
        The object's name; the file's stem by default.
    scale : float, optional
        Factor applied to the coordinates, e.g. ``1e-3`` for a scan in millimetres.  A
        mesh that spans more than 5 m (or less than 1 cm) after scaling gives a
        :class:`~soibag.errors.UnitsWarning` naming the likely unit mistake.

    Returns
    -------
    BaggableObject

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        The file holds no triangle mesh (or an empty one).
    """
    p = Path(os.fspath(path))
    if not p.is_file():
        raise FileNotFoundError(f"path: no such mesh file: {p}")
    factor = check_positive(scale, "scale")
    try:
        loaded = trimesh.load(str(p), force="mesh")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ValueError(f"path: {p} could not be read as a mesh: {exc}") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"path: {p} holds no triangle mesh")
    verts = check_array(loaded.vertices, "mesh vertices", shape=(None, 3))
    mesh = trimesh.Trimesh(vertices=verts * factor, faces=np.asarray(loaded.faces), process=True)
    if len(mesh.vertices):
        # a scan in millimetres loaded with scale=1 is a 100 m object
        size = float(np.ptp(np.asarray(mesh.vertices), axis=0).max())
        if size > 5.0:
            warn_user(
                f"the mesh in {p.name} spans {size:.4g} m after scale={factor:g}: soibag "
                "works in metres; was it given in millimetres? (load_object(path, scale=1e-3))",
                UnitsWarning,
            )
        else:
            warn_length_scale(size, f"the size of the mesh in {p.name}")
    return BaggableObject(name if name is not None else p.stem, mesh)
