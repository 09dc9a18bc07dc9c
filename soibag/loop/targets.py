"""The targets a controller is given: pacing along ``G``, the vertical rise, re-alignment.

Plain functions on arrays; :mod:`soibag.loop.phases` composes them into each phase's
targets.  Functions named here with a ``check`` keyword skip the validation of arrays the
loop itself built when it is ``False``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._validate import check_finite_scalar, check_int, check_points, check_positive
from soibag.frames import ring_alignment

__all__ = ["gate_ceiling", "mean_distance", "paced_targets", "realigned", "vertical_rise"]

FloatArray = NDArray[np.float64]


def _rims(x: ArrayLike, shapes: ArrayLike) -> tuple[FloatArray, FloatArray]:
    xr = check_points(x, "x")
    S = np.asarray(shapes, dtype=np.float64)
    if S.ndim != 3 or S.shape[1:] != xr.shape or S.shape[0] < 1:
        raise ValueError(f"shapes must have shape (K, {xr.shape[0]}, 3), K >= 1, got {S.shape}")
    if not np.all(np.isfinite(S)):
        raise ValueError("shapes hold NaN or infinite values")
    return xr, S


def mean_distance(x: ArrayLike, shapes: ArrayLike, *, check: bool = True) -> FloatArray:
    """Mean keypoint distance of the rim ``x`` to each of ``shapes``.

    Parameters
    ----------
    x : ndarray, shape (n_x, 3)
        A rim, m.
    shapes : ndarray, shape (K, n_x, 3)
        Rims in the same keypoint order, m.
    check : bool, optional
        Validate both (``False``: finite float arrays of those shapes).

    Returns
    -------
    ndarray, shape (K,)
        ``mean_i ‖shapes[k, i] − x_i‖``, m.

    Raises
    ------
    ValueError
        Wrong shapes or non-finite values.
    """
    xr, S = _rims(x, shapes) if check else (np.asarray(x), np.asarray(shapes))
    out: FloatArray = np.linalg.norm(S - xr[None], axis=2).mean(axis=1)
    return out


def paced_targets(
    path: ArrayLike, x: ArrayLike, step: float, horizon: int, *, check: bool = True
) -> FloatArray:
    """The next ``horizon`` targets along a path of rim shapes, ``step`` apart.

    The path is the polyline through its shapes, each segment interpolated keypoint by
    keypoint, its length measured as the mean keypoint distance.  The targets start from
    the rim's place on the path (the point of the polyline nearest ``x`` in the sum of
    squared keypoint distances) and lie ``step, 2 step, …`` further along; past the end
    they are the last shape.  A path whose shapes lie further apart than a command can
    move the rim asks for more than the bounded commands can give at every step of the
    horizon, and the controller then spends its other degrees of freedom on the deficit.

    Parameters
    ----------
    path : array_like, shape (K, n_x, 3)
        Rim shapes in order, m (``K >= 1``).
    x : array_like, shape (n_x, 3)
        The tracked rim, m.
    step : float
        Spacing of the targets along the path, m (mean keypoint distance, > 0).
    horizon : int
        Number of targets (>= 1).
    check : bool, optional
        Validate the arguments (``False``: float arrays of those shapes).

    Returns
    -------
    ndarray, shape (horizon, n_x, 3)
        The targets, m.

    Raises
    ------
    ValueError
        Bad shapes, non-finite values, a non-positive ``step`` or ``horizon``.
    """
    if check:
        P = np.asarray(path, dtype=np.float64)
        if P.ndim != 3 or P.shape[0] < 1 or P.shape[2] != 3:
            raise ValueError(f"path must have shape (K, n_x, 3) with K >= 1, got {P.shape}")
        xr = check_points(x, "x")
        if xr.shape != P.shape[1:]:
            raise ValueError(f"x must have shape {P.shape[1:]}, got {xr.shape}")
        if not np.all(np.isfinite(P)):
            raise ValueError("path holds NaN or infinite values")
        step = check_positive(step, "step")
        horizon = check_int(horizon, "horizon", minimum=1)
    else:
        P, xr = np.asarray(path), np.asarray(x)
    if P.shape[0] == 1:
        return np.repeat(P, horizon, axis=0)
    seg = np.diff(P, axis=0)  # (K-1, n, 3)
    length = np.linalg.norm(seg, axis=2).mean(axis=1)  # (K-1,)
    s_end = np.concatenate([[0.0], np.cumsum(length)])
    # the nearest point of each segment to x, then the nearest of those
    D = seg.reshape(seg.shape[0], -1)
    R = (xr[None] - P[:-1]).reshape(seg.shape[0], -1)
    nn = np.einsum("ij,ij->i", D, D)
    t = np.clip(np.einsum("ij,ij->i", R, D) / np.where(nn > 0.0, nn, 1.0), 0.0, 1.0)
    gap = np.einsum("ij,ij->i", R, R) - 2.0 * t * np.einsum("ij,ij->i", R, D) + t * t * nn
    i0 = int(np.argmin(gap))
    s = np.minimum(s_end[i0] + t[i0] * length[i0] + step * np.arange(1, horizon + 1), s_end[-1])
    j = np.clip(np.searchsorted(s_end, s, side="right") - 1, 0, P.shape[0] - 2)
    frac = np.where(length[j] > 0.0, (s - s_end[j]) / np.where(length[j] > 0, length[j], 1.0), 1.0)
    out: FloatArray = P[j] + np.clip(frac, 0.0, 1.0)[:, None, None] * seg[j]
    return out


def realigned(path: FloatArray, x: FloatArray, index: int) -> FloatArray:
    """``path`` with its keypoint indices cyclically shifted to match the tracked rim.

    Tracked nodes slide along the rim over a run: each target is kept on the node nearest
    it now, by the one whole-ring cyclic shift (never a reversal) that best matches
    ``path[index]`` to ``x`` (:func:`~soibag.frames.ring_alignment`).

    Parameters
    ----------
    path : ndarray, shape (K, n_x, 3)
        Rim shapes, m.
    x : ndarray, shape (n_x, 3)
        The tracked rim, m.
    index : int
        The waypoint matched (clipped to ``K − 1``).

    Returns
    -------
    ndarray, shape (K, n_x, 3)
        ``path`` itself when no shift is needed, else a shifted copy.  When the best match
        of all is a reversal (a ring running the other way), ``path`` is returned unshifted.
    """
    shift, rev = ring_alignment(path[min(index, path.shape[0] - 1)], x)
    if rev or shift == 0:
        return path
    out: FloatArray = np.roll(path, -shift, axis=1)
    return out


def gate_ceiling(bottom_z: float, x: ArrayLike, clearance: float, *, check: bool = True) -> float:
    """The mean height at which the rim's highest point is ``clearance`` under the bottom.

    Parameters
    ----------
    bottom_z : float
        Height of the object's bottom, m.
    x : ndarray, shape (n_x, 3)
        The tracked rim, m (its spread above its mean height counts).
    clearance : float
        The gate's clearance, m (>= 0).
    check : bool, optional
        Validate the arguments.

    Returns
    -------
    float
        ``bottom_z − (max z − mean z) − clearance``, m.

    Raises
    ------
    ValueError
        A non-finite height, a bad rim, a negative clearance.
    """
    if check:
        bottom_z = check_finite_scalar(bottom_z, "bottom_z")
        x = check_points(x, "x")
        clearance = check_positive(clearance, "clearance", allow_zero=True)
    xr = np.asarray(x)
    return bottom_z - float(xr[:, 2].max() - xr[:, 2].mean()) - clearance


def vertical_rise(path: ArrayLike, n_pre: int, ceiling: float, *, check: bool = True) -> FloatArray:
    """``path`` with its pre-bagging waypoints above ``ceiling`` replaced by ``x†``.

    The planned pre-bagging stage interpolates shape, position and height together, so
    from an off-centre start its last waypoints under the object still carry part of the
    start's horizontal offset.  A rim held at the gate and released to those waypoints is
    pulled sideways as it rises and loses the clearance it was released with, so above the
    ceiling it rises vertically into ``x† = path[n_pre − 1]``: each such waypoint is ``x†``
    lowered to the waypoint's mean height.

    Parameters
    ----------
    path : ndarray, shape (K, n_x, 3)
        The waypoints, m.
    n_pre : int
        Waypoints of the pre-bagging stage (``x†`` is ``path[n_pre − 1]``).
    ceiling : float
        :func:`gate_ceiling`, m.
    check : bool, optional
        Validate the arguments.

    Returns
    -------
    ndarray, shape (K, n_x, 3)
        ``path`` itself when no waypoint rises above the ceiling, else a copy.

    Raises
    ------
    ValueError
        A bad path, ``n_pre`` outside ``[1, K]``, a non-finite ceiling.
    """
    if check:
        path = np.asarray(path, dtype=np.float64)
        if path.ndim != 3 or path.shape[0] < 1 or path.shape[2] != 3:
            raise ValueError(f"path must have shape (K, n_x, 3), got {path.shape}")
        if not np.all(np.isfinite(path)):
            raise ValueError("path holds NaN or infinite values")
        n_pre = check_int(n_pre, "n_pre", minimum=1)
        if n_pre > path.shape[0]:
            raise ValueError(f"n_pre must be at most the {path.shape[0]} waypoints, got {n_pre}")
        ceiling = check_finite_scalar(ceiling, "ceiling")
    path = np.asarray(path)
    heights = path[: n_pre - 1, :, 2].mean(axis=1)
    rise = np.nonzero(heights > ceiling)[0]
    if rise.size == 0:
        return path
    xd = path[n_pre - 1]
    out = path.copy()
    out[rise] = (
        xd[None]
        + np.array([0.0, 0.0, 1.0]) * (heights[rise] - float(xd[:, 2].mean()))[:, None, None]
    )
    return out


def plan_view_goal(goal: ArrayLike, x: ArrayLike, *, check: bool = True) -> FloatArray:
    """``goal``'s horizontal shape at its mean height, with the rim's own sag: a held target.

    Below the object only the rim's horizontal projection decides whether it will pass
    around the outline; its height there matters only on average (under the gate's
    ceiling).  A rim held at two grasps cannot be flat — it sags between them, the more so
    the further apart they are — and a flat target ``x†`` asks for flatness as much as for
    width: a controller that trades the two holds the grasps at ``x†``'s diameter, where
    the sagging arcs are narrowest in plan view, short of a wide outline.  This target
    keeps each keypoint's height offset from the rim's mean (its sag) and asks only for
    ``goal``'s horizontal shape and mean height.

    Parameters
    ----------
    goal : array_like, shape (n_x, 3) or (h, n_x, 3)
        The held target (``x†`` lowered to the ceiling, or placed), or ``h`` of them (a
        horizon of targets, each treated alone), m.
    x : array_like, shape (n_x, 3)
        The tracked rim, in the same keypoint order, m.
    check : bool, optional
        Validate the arguments.

    Returns
    -------
    ndarray, shape of ``goal``
        ``goal``'s ``x``, ``y``; ``z = x_z − mean(x_z) + mean(goal_z)``, m.

    Raises
    ------
    ValueError
        Bad shapes, or the two of different sizes.
    """
    if check:
        xr = check_points(x, "x")
        g = np.asarray(goal, dtype=np.float64)
        if g.ndim == 3:
            check_points(g.reshape(-1, 3), "goal")
        else:
            g = check_points(goal, "goal")
        if g.shape[-2:] != xr.shape:
            raise ValueError(
                f"goal and x must have the same shape (goal may add a leading horizon), got "
                f"{g.shape} and {xr.shape}"
            )
    else:
        g, xr = np.asarray(goal), np.asarray(x)
    out: FloatArray = g.copy()
    sag = xr[:, 2] - float(xr[:, 2].mean())
    out[..., 2] = sag + g[..., 2].mean(axis=-1, keepdims=True)
    return out
