"""Rigid frames, the plane frame of eq16, and operations on ordered rings of keypoints.

Conventions: points are rows ``(N, 3)`` in metres; a :class:`Frame` maps coordinates
expressed in the frame to world coordinates, ``p_world = R @ p_frame + origin``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag._validate import (
    check_array,
    check_direction,
    check_int,
    check_points,
    check_positive,
    check_rigid_transform,
    check_rotation,
    check_vector,
)
from soibag.geometry import COLLINEAR_RTOL

__all__ = [
    "Frame",
    "PoseCorrection",
    "align_ring",
    "estimate_camera_correction",
    "farthest_point_sampling",
    "plane_frame",
    "resample_ring",
    "ring_alignment",
    "rotvec_matrices",
    "rotvec_matrix",
    "rotvec_rows",
]

FloatArray = NDArray[np.float64]


def rotvec_rows(
    x: float, y: float, z: float
) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]:
    """Rows of the rotation matrix ``exp([w]×)`` of the rotation vector ``w = (x, y, z)``.

    Rodrigues' formula ``I + (sin θ/θ) [w]× + ((1 − cos θ)/θ²) [w]×²``, ``θ = |w|`` (the
    series near ``θ = 0``), in plain floats: the hot loops (the loop's guards, the
    tracker's rigid fit, the projection's solver) turn one or two rotation vectors per
    call, where this is several times cheaper than ``scipy.spatial.transform.Rotation``
    (which it equals to rounding; every other use of rotations goes through scipy).

    Parameters
    ----------
    x, y, z : float
        The rotation vector, radians (finite; not checked).

    Returns
    -------
    tuple of three tuples of three floats
        The matrix's rows.
    """
    th2 = x * x + y * y + z * z
    if th2 < 1e-12:
        s, c1 = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        s, c1 = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    # I + s·[w]× + c1·[w]×², with [w]×² = w wᵀ − |w|² I
    return (
        (1.0 + c1 * (x * x - th2), c1 * x * y - s * z, c1 * x * z + s * y),
        (c1 * x * y + s * z, 1.0 + c1 * (y * y - th2), c1 * y * z - s * x),
        (c1 * x * z - s * y, c1 * y * z + s * x, 1.0 + c1 * (z * z - th2)),
    )


def rotvec_matrix(rotvec: ArrayLike) -> FloatArray:
    """The rotation matrix of one rotation vector (:func:`rotvec_rows`).

    Parameters
    ----------
    rotvec : array_like, shape (3,)
        Axis times angle, radians.

    Returns
    -------
    ndarray, shape (3, 3)

    Raises
    ------
    ValueError
        Not 3 finite numbers.
    """
    x, y, z = check_array(rotvec, "rotvec", shape=(3,)).tolist()
    return np.array(rotvec_rows(x, y, z))


def rotvec_matrices(rotvecs: FloatArray) -> FloatArray:
    """The rotation matrices of a few rotation vectors, for trusted arrays (unchecked).

    Parameters
    ----------
    rotvecs : ndarray, shape (k, 3)
        Finite rotation vectors, radians (the caller's own; not validated).

    Returns
    -------
    ndarray, shape (k, 3, 3)
        ``exp([w_i]×)`` each (:func:`rotvec_rows`).
    """
    return np.array([rotvec_rows(*w) for w in rotvecs.tolist()]).reshape(-1, 3, 3)


def _points_or_point(points: ArrayLike) -> tuple[FloatArray, bool]:
    """``points`` as validated rows (N, 3), and whether a single (3,) point was given."""
    p = np.asarray(points, dtype=np.float64)
    single = p.shape == (3,)
    return check_points(p[None, :] if single else p, "points", min_points=0), single


@dataclass(frozen=True, eq=False)
class Frame:
    """A right-handed rigid frame: rotation and origin expressed in the world.

    Parameters
    ----------
    rotation : array_like, shape (3, 3)
        Columns are the frame's x, y, z axes in world coordinates (a proper rotation).
    origin : array_like, shape (3,)
        The frame's origin in world coordinates, metres.

    Notes
    -----
    ``Frame`` holds the same transform as the 4×4 matrix ``T_world_frame`` of eq16:
    ``p_world = rotation @ p_frame + origin``.
    """

    rotation: FloatArray
    origin: FloatArray

    def __post_init__(self) -> None:
        rot = check_rotation(self.rotation, "rotation")
        org = check_vector(self.origin, "origin", 3).copy()
        rot.setflags(write=False)
        org.setflags(write=False)
        object.__setattr__(self, "rotation", rot)
        object.__setattr__(self, "origin", org)

    @classmethod
    def from_matrix(cls, matrix: ArrayLike) -> Frame:
        """Build a frame from a homogeneous transform.

        Parameters
        ----------
        matrix : array_like, shape (4, 4)
            ``T_world_frame``; the last row must be ``[0, 0, 0, 1]``.
        """
        m = check_rigid_transform(matrix, "matrix")
        return cls(m[:3, :3], m[:3, 3])

    @classmethod
    def identity(cls) -> Frame:
        """The world frame itself."""
        return cls(np.eye(3), np.zeros(3))

    @property
    def matrix(self) -> FloatArray:
        """The homogeneous transform ``T_world_frame``, shape (4, 4)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.origin
        return m

    def to_world(self, points: ArrayLike) -> FloatArray:
        """Map points from frame to world coordinates.

        Parameters
        ----------
        points : array_like, shape (N, 3) or (3,)
            Metres.

        Returns
        -------
        ndarray, same shape as ``points``
            Metres.
        """
        p, single = _points_or_point(points)
        out: FloatArray = p @ self.rotation.T + self.origin
        return out[0] if single else out

    def from_world(self, points: ArrayLike) -> FloatArray:
        """Map points from world to frame coordinates.

        Parameters
        ----------
        points : array_like, shape (N, 3) or (3,)
            Metres.

        Returns
        -------
        ndarray, same shape as ``points``
            Metres.
        """
        p, single = _points_or_point(points)
        out: FloatArray = (p - self.origin) @ self.rotation
        return out[0] if single else out

    def inverse(self) -> Frame:
        """The inverse transform ``T_frame_world``."""
        return Frame(self.rotation.T, -self.rotation.T @ self.origin)

    def __matmul__(self, other: Frame) -> Frame:
        """Compose transforms: ``(A @ B).to_world(p) == A.to_world(B.to_world(p))``."""
        if not isinstance(other, Frame):
            raise TypeError(f"a Frame composes only with a Frame, got {type(other).__name__}")
        return Frame(self.rotation @ other.rotation, self.rotation @ other.origin + self.origin)

    def __repr__(self) -> str:
        return f"Frame(rotation={self.rotation.tolist()}, origin={self.origin.tolist()})"


def plane_frame(vertices: ArrayLike, *, up: ArrayLike = (0.0, 0.0, 1.0)) -> Frame:
    """Frame of the least-squares plane through a set of (nearly) coplanar vertices.

    This is the mapping frame ``F_m`` of eq16, made robust: the paper builds the normal
    from two vertices and the centroid, which is ill-conditioned when those happen to be
    nearly collinear; here the normal is the singular vector of the smallest singular
    value of the centred vertices (the total-least-squares plane of all of them).

    Parameters
    ----------
    vertices : array_like, shape (n_v, 3)
        At least three points that are not collinear, metres.
    up : array_like, shape (3,), optional
        The frame's z axis (the plane normal ``a``) is chosen with a non-negative dot
        product with ``up`` (the paper's remark after eq46).

    Returns
    -------
    Frame
        Origin at the vertices' centroid ``p = v̄``; z axis ``a`` the plane normal;
        x axis ``n`` the projection onto the plane of the world x axis (of the world
        y axis when x is within 25° of the normal), so the in-plane axes are deterministic
        and vary continuously with the plane except where that choice switches; y axis
        ``o = a × n``.

    Raises
    ------
    ValueError
        Fewer than three vertices, non-finite values, collinear vertices or zero ``up``.
    """
    v = check_points(vertices, "vertices", min_points=3)
    up_v = check_direction(up, "up")
    centroid = v.mean(axis=0)
    centred = v - centroid
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    if s[0] == 0.0 or s[1] <= COLLINEAR_RTOL * s[0]:
        raise ValueError("vertices are collinear (or coincident): they span no plane")
    normal = vt[2]
    if float(normal @ up_v) < 0.0:
        normal = -normal
    ref = np.array([1.0, 0.0, 0.0])
    if abs(float(normal @ ref)) > np.cos(np.deg2rad(25.0)):
        ref = np.array([0.0, 1.0, 0.0])
    x_axis = ref - (ref @ normal) * normal
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(normal, x_axis)
    return Frame(np.column_stack([x_axis, y_axis, normal]), centroid)


def farthest_point_sampling(points: ArrayLike, n: int, *, start: int = 0) -> NDArray[np.intp]:
    """Indices of ``n`` points chosen by greedy farthest-point sampling (used in eq31).

    Parameters
    ----------
    points : array_like, shape (N, D)
        Points as rows, any dimension ``D``.
    n : int
        Number of samples, ``1 <= n <= N``.
    start : int, optional
        Index of the first sample.

    Returns
    -------
    ndarray of int, shape (n,)
        Distinct indices in the order they were picked (also when points repeat, so
        ``n`` may exceed the number of distinct points).  Memory is O(N); time O(N·n).
    """
    p = check_points(points, "points", dim=None, min_points=1)
    n = check_int(n, "n", minimum=1)
    start = check_int(start, "start", minimum=0)
    if n > p.shape[0]:
        raise ValueError(f"n must be at most the number of points ({p.shape[0]}), got {n}")
    if start >= p.shape[0]:
        raise ValueError(f"start must be below the number of points ({p.shape[0]}), got {start}")
    scale = float(np.max(np.abs(p - p[start])))
    if scale > 0.0 and not 1e-100 < scale < 1e100:
        p = (p - p[start]) / scale  # same picks; squared distances stay representable
    out = np.empty(n, dtype=np.intp)
    out[0] = start
    dist = np.sum((p - p[start]) ** 2, axis=1)
    # a picked point gets -inf, so duplicates of it (distance 0) are picked before it again
    dist[start] = -np.inf
    for k in range(1, n):
        idx = int(np.argmax(dist))
        out[k] = idx
        np.minimum(dist, np.sum((p - p[idx]) ** 2, axis=1), out=dist)
        dist[idx] = -np.inf
    return out


def resample_ring(ring: ArrayLike, n: int, *, check: bool = True) -> FloatArray:
    """Resample a closed polyline at ``n`` points equally spaced in arc length.

    Parameters
    ----------
    ring : array_like, shape (N, 3)
        Ordered vertices of a closed polyline (the last connects back to the first).
    n : int
        Number of output points, at least 3.
    check : bool, optional
        Validate ``ring`` and ``n`` (default).  ``False`` is for trusted internal arrays
        (float64, finite, shape (N, 3) with N >= 2, ``n >= 3``) on a hot path; the zero
        length check is kept.

    Returns
    -------
    ndarray, shape (n, 3)
        Points along the polyline, the first one at ``ring[0]``, in the same direction,
        consecutive points ``L/n`` apart in arc length (``L`` the polyline's length).

    Raises
    ------
    ValueError
        A bad shape, NaN/inf, fewer than 2 points, ``n < 3`` (with ``check``), or a ring
        of zero length.
    """
    if check:
        r = check_points(ring, "ring", min_points=2)
        n = check_int(n, "n", minimum=3)
    else:
        r = np.asarray(ring)
    m = r.shape[0]
    closed = np.empty((m + 1, 3))
    closed[:m] = r
    closed[m] = r[0]
    step = closed[1:] - closed[:-1]
    scale = float(np.abs(closed - r[0]).max())
    if scale == 0.0:
        raise ValueError("ring has zero length (all points coincide)")
    # arc lengths of a rescaled copy when squared lengths would overflow or underflow
    # (the parameters are scale-free; the points are interpolated on the ring itself)
    unit = step / scale if not 1e-100 < scale < 1e100 else step
    lengths = np.sqrt(np.einsum("ij,ij->i", unit, unit))
    cum = np.empty(m + 1)
    cum[0] = 0.0
    np.cumsum(lengths, out=cum[1:])
    total = float(cum[-1])
    if not total > 0.0:
        raise ValueError("ring has zero length (all points coincide)")
    s = np.arange(n) * (total / n)
    idx = np.searchsorted(cum, s, side="right") - 1
    np.clip(idx, 0, m - 1, out=idx)
    seg_len = lengths[idx]
    t = np.divide(s - cum[idx], seg_len, out=np.zeros(n), where=seg_len > 0.0)
    out: FloatArray = closed[idx] + t[:, None] * step[idx]
    return out


def ring_alignment(ring: ArrayLike, reference: ArrayLike) -> tuple[int, bool]:
    """The cyclic shift and direction that best match a ring's keypoints to a reference's.

    Considers every cyclic shift of ``ring`` in both directions and picks the one with the
    least sum of squared keypoint distances to ``reference`` (invariant to a common
    translation of either ring).

    Parameters
    ----------
    ring : array_like, shape (n, 3)
        Ordered keypoints.
    reference : array_like, shape (n, 3)
        Keypoints whose identities should be kept.

    Returns
    -------
    shift : int
        In ``[0, n)``.
    reversed : bool
        Whether the ring runs the other way.  The aligned ring is
        ``np.roll(ring[::-1] if reversed else ring, -shift, axis=0)``
        (:func:`align_ring`).
    """
    r = check_points(ring, "ring", min_points=3)
    ref = check_points(reference, "reference", min_points=3)
    if r.shape != ref.shape:
        raise ValueError(f"ring {r.shape} and reference {ref.shape} must have the same shape")
    n = r.shape[0]
    # the best shift is invariant to a common translation and scale: rescale when the
    # products below would overflow or underflow
    if not 1e-100 < max(float(np.abs(r).max()), float(np.abs(ref).max())) < 1e100:
        centre = ref.mean(axis=0)
        scale = max(float(np.max(np.abs(r - centre))), float(np.max(np.abs(ref - centre))))
        if scale > 0.0 and not 1e-100 < scale < 1e100:
            r, ref = (r - centre) / scale, (ref - centre) / scale
    # cost[s] = sum_i |r[(i+s) % n] - ref[i]|^2 = const - 2 * corr[s], corr[s] =
    # sum_i M[(i+s) % n, i] with M = r refᵀ: every shift's correlation is a cyclic
    # diagonal of one n×n product (the reversed ring's of M's rows reversed)
    fwd, rev = _cyclic_diagonals(n)
    m = (r @ ref.T).reshape(-1)
    corr_fwd = m[fwd].sum(axis=1)
    corr_rev = m[rev].sum(axis=1)
    s_fwd = int(np.argmax(corr_fwd))
    s_rev = int(np.argmax(corr_rev))
    if corr_fwd[s_fwd] >= corr_rev[s_rev]:
        return s_fwd, False
    return s_rev, True


@functools.lru_cache(maxsize=16)
def _cyclic_diagonals(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Flat indices into an n×n matrix ``M``: row ``s`` of the first picks
    ``M[(i+s) % n, i]``, of the second ``M[n-1-(i+s) % n, i]``, for ``i`` in ``[0, n)``."""
    i = np.arange(n)
    rows = (i[None, :] + i[:, None]) % n
    fwd, rev = rows * n + i, (n - 1 - rows) * n + i
    fwd.flags.writeable = rev.flags.writeable = False
    return fwd, rev


def align_ring(ring: ArrayLike, reference: ArrayLike) -> FloatArray:
    """Re-index a ring so its keypoints best match a reference ring.

    Considers every cyclic shift of ``ring`` in both directions and returns the one with
    the least sum of squared keypoint distances to ``reference`` (:func:`ring_alignment`).

    Parameters
    ----------
    ring : array_like, shape (n, 3)
        Ordered keypoints.
    reference : array_like, shape (n, 3)
        Keypoints whose identities should be kept.

    Returns
    -------
    ndarray, shape (n, 3)
        ``ring`` cyclically shifted and possibly reversed.
    """
    shift, rev = ring_alignment(ring, reference)
    r = check_points(ring, "ring", min_points=3)
    src = r[::-1] if rev else r
    return np.roll(src, -shift, axis=0)


# -- the residual correction of a camera's pose (its calibration checked) ---------------


@dataclass(frozen=True, repr=False)
class PoseCorrection:
    """The residual rigid correction of a camera's reported pose.

    Attributes
    ----------
    T_world_camera : ndarray, shape (4, 4)
        The corrected camera pose: ``correction @ reported``.
    correction : ndarray, shape (4, 4)
        The world-frame rigid transform ``C`` that moves the points as the reported pose
        places them onto where they are: ``C p_seen ≈ p_world``.
    translation : float
        How far ``C`` moves the (weighted) centroid of the points as seen, m: the
        camera's error where it was measured.
    rotation : float
        The rotation angle of ``C``, rad.
    rms : float
        Root mean square of the residuals ``|C p_seen − p_world|`` left after the
        correction, m (unweighted).
    rms_before : float
        The same before it (``|p_seen − p_world|``), m.
    translation_std : float
        Standard deviation of ``translation`` from the residual scatter (the square root
        of the trace of its covariance), m: ``inf`` when there are no spare equations.
    rotation_std : float
        The same for the rotation vector, rad.
    n_points : int
        Correspondences used.
    centroid : ndarray, shape (3,)
        Where ``translation`` is measured: the weighted centroid of the points as seen,
        world frame, m.
    """

    T_world_camera: FloatArray
    correction: FloatArray
    translation: float
    rotation: float
    rms: float
    rms_before: float
    translation_std: float
    rotation_std: float
    n_points: int
    centroid: FloatArray

    __repr__ = summary_repr


def _skew(v: FloatArray) -> FloatArray:
    """Cross-product matrices ``[v]×`` of rows ``v`` (N, 3) -> (N, 3, 3)."""
    out = np.zeros((v.shape[0], 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


def _information(weights: ArrayLike | None, n: int) -> FloatArray:
    """Per-correspondence information matrices (n, 3, 3) from ``weights``."""
    if weights is None:
        return np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    w = np.asarray(weights, dtype=np.float64)
    if w.shape == (n,):
        if not np.all(np.isfinite(w)) or np.any(w < 0.0):
            raise ValueError("weights must be finite and non-negative")
        return w[:, None, None] * np.eye(3)
    w = check_array(w, "weights", shape=(n, 3, 3))
    if not np.allclose(w, np.swapaxes(w, 1, 2), atol=1e-12 * max(1.0, float(np.abs(w).max()))):
        raise ValueError("weights of shape (N, 3, 3) must be symmetric")
    if np.any(np.linalg.eigvalsh(w) < -1e-12 * max(1.0, float(np.abs(w).max()))):
        raise ValueError("weights of shape (N, 3, 3) must be positive semi-definite")
    return w


def estimate_camera_correction(
    world_points: ArrayLike,
    camera_points: ArrayLike,
    T_world_camera: ArrayLike,
    *,
    weights: ArrayLike | None = None,
    rotation: bool = True,
    rotation_stiffness: float = 0.0,
    iterations: int = 20,
) -> PoseCorrection:
    """The residual rigid correction of ``T_world_camera`` from point correspondences.

    Points known in the world frame (``world_points``, for example the rim points the
    grippers hold) and the same points as the camera sees them (``camera_points``, in
    the camera's frame) give the correction ``C`` that minimises the weighted squared
    residuals ``Σ_i (C p_i − w_i)ᵀ W_i (C p_i − w_i) + k |φ|²`` with
    ``p_i = T_world_camera · q_i`` (where the reported pose places the seen points),
    ``φ`` the rotation vector of ``C`` and ``k`` the ``rotation_stiffness``.  With
    isotropic equal weights and no stiffness this is the closed-form rigid fit of Kabsch
    (SVD), to which the Gauss–Newton iterations used here converge.

    Parameters
    ----------
    world_points : array_like, shape (N, 3)
        The points where they are, world frame, m.
    camera_points : array_like, shape (N, 3)
        The same points as the camera sees them, camera frame, m.
    T_world_camera : array_like, shape (4, 4)
        The camera's reported pose (camera → world).
    weights : array_like, shape (N,) or (N, 3, 3), optional
        Each correspondence's weight, or its information matrix in the world frame
        (symmetric positive semi-definite, 1/m²: a point known only across a line gets a
        rank-2 matrix).  Default: all 1.
    rotation : bool, optional
        Estimate the rotation as well (at least 3 non-collinear points); ``False``: a
        translation only (at least 1 point).
    rotation_stiffness : float, optional
        ``k``, m² (in the weights' units times m²): a prior that keeps a poorly observed
        rotation small (0: none; then the points must not be collinear).
    iterations : int, optional
        Gauss–Newton iterations at most (they stop once the update is below 1e-12).

    Returns
    -------
    PoseCorrection
        ``T_world_camera`` corrected, ``C``, the translation (m) at the points' centroid
        and the rotation (rad) of ``C``, the RMS residual before and after (m).

    Raises
    ------
    ValueError
        Shapes that differ or are wrong, non-finite values, a pose that is not rigid, bad
        weights; too few correspondences (the message gives the count needed: 3 for a
        rotation, 1 for a translation); collinear points (or weights that leave a
        direction unobserved) with ``rotation=True`` and no stiffness.
    """
    w_pts = check_points(world_points, "world_points", min_points=0)
    q_pts = check_points(camera_points, "camera_points", min_points=0)
    if w_pts.shape != q_pts.shape:
        raise ValueError(
            f"world_points and camera_points must have the same shape, got {w_pts.shape} "
            f"and {q_pts.shape}"
        )
    T = check_rigid_transform(T_world_camera, "T_world_camera")
    k = check_positive(rotation_stiffness, "rotation_stiffness", allow_zero=True)
    iters = check_int(iterations, "iterations", minimum=1)
    n = w_pts.shape[0]
    need = 3 if rotation else 1
    if n < need:
        what = "a rotation and a translation" if rotation else "a translation"
        raise ValueError(
            f"{n} correspondence(s) given: estimating {what} needs at least {need} "
            f"{'non-collinear ' if rotation else ''}points"
        )
    info = _information(weights, n)
    p = q_pts @ T[:3, :3].T + T[:3, 3]
    mass = np.trace(info, axis1=1, axis2=2)
    if float(mass.sum()) <= 0.0:
        raise ValueError("weights are all zero: no correspondence is observed")
    c = (mass @ p) / float(mass.sum())
    info_sum = info.sum(axis=0)
    ev = np.linalg.eigvalsh(info_sum)
    if ev[0] <= 1e-9 * ev[-1]:
        raise ValueError(
            "the weights leave a direction of the translation unobserved: the "
            "correspondences' information matrices must together span all of 3-D"
        )
    dp = p - c
    if rotation and k == 0.0:
        sv = np.linalg.svd(dp * np.sqrt(mass)[:, None], compute_uv=False)
        if sv[1] <= COLLINEAR_RTOL**0.5 * max(sv[0], 1e-300):
            raise ValueError(
                f"the {n} correspondences are collinear (or coincide): a rotation needs at "
                "least 3 non-collinear points (or a rotation_stiffness)"
            )
    R = np.eye(3)
    t = np.zeros(3)
    dim = 6 if rotation else 3
    reg = np.zeros((dim, dim))
    if rotation:
        reg[3:, 3:] = k * np.eye(3)
    A = np.eye(dim)
    for _ in range(iters):
        q = dp @ R.T
        resid = q + c + t - w_pts
        J = np.zeros((n, 3, dim))
        J[:, :, :3] = np.eye(3)
        if rotation:
            J[:, :, 3:] = -_skew(q)
        JW = np.einsum("nij,njk->nik", np.swapaxes(J, 1, 2), info)
        A = np.einsum("nij,njk->ik", JW, J) + reg
        g = np.einsum("nij,nj->i", JW, resid)
        if rotation:
            g[3:] += k * _log_rotation(R)
        try:
            delta = -np.linalg.solve(A, g)
        except np.linalg.LinAlgError as exc:  # pragma: no cover - guarded by the checks
            raise ValueError(f"the correspondences do not determine the correction: {exc}") from exc
        t = t + delta[:3]
        if rotation:
            x, y, z = delta[3:].tolist()
            R = np.array(rotvec_rows(x, y, z)) @ R
        if float(np.max(np.abs(delta))) < 1e-12:
            break
    C = np.eye(4)
    C[:3, :3] = R
    C[:3, 3] = c + t - R @ c
    after = dp @ R.T + c + t - w_pts
    rms = float(np.sqrt(np.mean(np.sum(after**2, axis=1))))
    rms_before = float(np.sqrt(np.mean(np.sum((p - w_pts) ** 2, axis=1))))
    dof = 3 * n - dim
    chi2 = float(np.einsum("ni,nij,nj->", after, info, after))
    if dof > 0:
        cov = (chi2 / dof) * np.linalg.inv(A)
        t_std = float(np.sqrt(max(0.0, float(np.trace(cov[:3, :3])))))
        r_std = float(np.sqrt(max(0.0, float(np.trace(cov[3:, 3:]))))) if rotation else 0.0
    else:
        t_std, r_std = math.inf, (math.inf if rotation else 0.0)
    return PoseCorrection(
        T_world_camera=C @ T,
        correction=C,
        translation=float(np.linalg.norm(t)),
        rotation=float(np.linalg.norm(_log_rotation(R))),
        rms=rms,
        rms_before=rms_before,
        translation_std=t_std,
        rotation_std=r_std,
        n_points=n,
        centroid=c,
    )


def _log_rotation(R: FloatArray) -> FloatArray:
    """The rotation vector of ``R`` (3,), rad (away from π; the corrections are small)."""
    angle = math.acos(max(-1.0, min(1.0, 0.5 * (float(np.trace(R)) - 1.0))))
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = math.sin(angle)
    if s < 1e-12:
        small: FloatArray = 0.5 * axis
        return small
    out: FloatArray = axis * (0.5 * angle / s)
    return out
