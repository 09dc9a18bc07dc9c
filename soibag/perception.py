"""RGB-D rim perception: colour segmentation, deprojection and voxel downsampling.

Turns one :class:`~soibag.hardware.protocols.RGBDFrame` into the raw rim point cloud
``P_t`` of Sec. IV-A (the input of eq48/eq10): the rim's pixels are found by an HSV colour
range (the paper's bag has a green rim), deprojected through the pinhole intrinsics and
mapped to the world by ``T_world_camera``.  :func:`voxel_downsample` reduces a dense cloud
to count-weighted voxel centroids, which :func:`soibag.spr_gmm.spr_register` accepts as
point weights.  :func:`node_visibility` tells, from the depth image, which keypoints are
hidden behind something (the visibility prior of the tracker).  :func:`fuse_clouds`
merges the clouds of several cameras into one, each stretch of rim counted once however
many cameras see it.

All of it is plain numpy, sized for one 640×480 frame per control period.  The colour
test works in blocks with reused buffers; with glibc, much of the rest of a frame's cost is
page faults on fresh large arrays, which a process can reduce by raising
``MALLOC_MMAP_THRESHOLD_`` and ``MALLOC_TRIM_THRESHOLD_`` (an application's choice: the
library sets no allocator options).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._validate import (
    check_array,
    check_finite_scalar,
    check_points,
    check_positive,
    check_weights,
    warn_length_scale,
)
from soibag.hardware.protocols import RGBDFrame

__all__ = [
    "DEFAULT_FUSION_VOXEL",
    "DEFAULT_HSV_HIGH",
    "DEFAULT_HSV_LOW",
    "DEFAULT_TUBE_RADIUS",
    "fuse_clouds",
    "hsv_mask",
    "node_visibility",
    "rim_cloud",
    "voxel_downsample",
]

FloatArray = NDArray[np.float64]
logger = logging.getLogger(__name__)
#: Pixels per block of the colour pre-test (a multiple of 8; ~100 kB buffers).
_BLOCK = 32768

#: Default lower HSV bound of the rim colour: hue in degrees, saturation and value in [0, 1].
#: Together with :data:`DEFAULT_HSV_HIGH` it accepts saturated greens (hue 80°–160°) under
#: shading down to about a fifth of full brightness, e.g. RGB (30, 200, 60) and its darker
#: shades, and rejects greys, skin, wood and blue.
DEFAULT_HSV_LOW: tuple[float, float, float] = (80.0, 0.40, 0.15)
#: Default upper HSV bound of the rim colour (see :data:`DEFAULT_HSV_LOW`).
DEFAULT_HSV_HIGH: tuple[float, float, float] = (160.0, 1.0, 1.0)
#: Default radius of the rim's tube, m: 4 mm, as rendered by
#: :class:`~soibag.sim.camera.SimDepthCamera` (``tube_radius``) and as the contact margin
#: of :class:`~soibag.sim.rim.BagRimSim`.  Measure your bag's rim and pass its own.
DEFAULT_TUBE_RADIUS: float = 0.004
#: Default voxel edge of :func:`fuse_clouds`, m: 5 mm, the default
#: :attr:`soibag.spr_gmm.SPRConfig.voxel` of the tracker, so that the tracker's own voxel
#: grid (anchored at the origin, like this one) finds one fused point in each voxel.
DEFAULT_FUSION_VOXEL: float = 0.005


def _check_hsv(bound: ArrayLike, name: str) -> tuple[float, float, float]:
    b = check_array(bound, name, shape=(3,))
    if not (0.0 <= b[1] <= 1.0 and 0.0 <= b[2] <= 1.0):
        raise ValueError(f"{name}: saturation and value must lie in [0, 1], got {b.tolist()}")
    return float(b[0]), float(b[1]), float(b[2])


def _hue_of(
    r: NDArray[np.int32],
    g: NDArray[np.int32],
    b: NDArray[np.int32],
    mx: NDArray[np.int32],
    c: NDArray[np.int32],
) -> FloatArray:
    """Hue in degrees ``[0, 360)`` of int RGB channels, given ``mx = max`` and ``c = max − min``.

    Hexcone sectors: ``((g − b)/c) mod 6`` where red is the maximum, ``(b − r)/c + 2``
    where green is, ``(r − g)/c + 4`` otherwise, times 60°; grey (``c = 0``) gets 0.  The
    sector is picked before dividing, and the (slow) float ``mod`` runs only where it
    changes the value (negative quotients in the red sector).
    """
    is_r = mx == r
    num = np.where(is_r, g - b, np.where(mx == g, b - r, r - g)).astype(np.float64)
    off = np.where(is_r, 0.0, np.where(mx == g, 2.0, 4.0))
    safe = np.where(c > 0, c, 1).astype(np.float64)
    hue = num / safe
    neg = (is_r & (hue < 0.0)).nonzero()[0]
    hue += off  # off = 0 on the red sector, where 0 <= q < 6 makes q % 6 == q
    hue[neg] = np.mod(hue[neg], 6.0)
    out: FloatArray = np.where(c > 0, hue * 60.0, 0.0)
    return out


def hsv_mask(
    color: ArrayLike,
    *,
    hsv_low: ArrayLike = DEFAULT_HSV_LOW,
    hsv_high: ArrayLike = DEFAULT_HSV_HIGH,
) -> NDArray[np.bool_]:
    """Pixels whose HSV colour lies in a range.

    Hue ``H`` in degrees ``[0, 360)``, saturation ``S = (max − min) / max`` and value
    ``V = max / 255`` (the usual hexcone model).  A hue range with ``low > high`` wraps
    through 0° (for reds).  Saturation and value are exact integer tests; a cheap
    necessary condition on ``max − min`` (or ``max``) runs on every pixel in contiguous
    uint8 passes over the interleaved image, the exact tests and the hue only on the pixels
    that pass it, which keeps a 640×480 frame under a millisecond.

    Parameters
    ----------
    color : array_like of uint8, shape (H, W, 3)
        RGB image.
    hsv_low, hsv_high : array_like, shape (3,)
        Inclusive bounds ``(H °, S, V)``.

    Returns
    -------
    ndarray of bool, shape (H, W)
    """
    img = np.asarray(color)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"color must have shape (H, W, 3), got {img.shape}")
    if img.dtype != np.uint8:
        raise TypeError(f"color must be uint8, got {img.dtype}")
    h_lo, s_lo, v_lo = _check_hsv(hsv_low, "hsv_low")
    h_hi, s_hi, v_hi = _check_hsv(hsv_high, "hsv_high")
    flat = img.reshape(-1, 3)
    out = np.zeros(flat.shape[0], dtype=bool)
    out[_hsv_indices(flat, (h_lo, s_lo, v_lo), (h_hi, s_hi, v_hi))] = True
    return out.reshape(img.shape[:2])


def _hsv_bounds(
    low: tuple[float, float, float], high: tuple[float, float, float]
) -> tuple[int, int | None, int, int | None]:
    """Integer thresholds of the V and S tests: ``max >= v_min``, ``max <= v_max``,
    ``256·(max − min) >= k_lo·max`` and ``256·(max − min) <= k_hi·max`` (None: no test)."""
    v_min = max(1, min(255, int(np.ceil(255.0 * low[2] - 1e-9))))
    v_max = int(np.floor(255.0 * high[2] + 1e-9)) if high[2] < 1.0 else None
    k_lo = round(low[1] * 256.0)
    k_hi = round(high[1] * 256.0) if high[1] < 1.0 else None
    return v_min, v_max, k_lo, k_hi


def _candidates(rgb: NDArray[np.uint8], c_min: int, v_min: int) -> NDArray[np.intp]:
    """Rows of (K, 3) uint8 RGB that may pass the S and V tests (a superset, sorted).

    Runs on the interleaved bytes, never splitting the channels: with ``b`` the flat byte
    stream, ``max(b[p], b[p+1], b[p+2])`` at ``p = 3k`` is pixel ``k``'s maximum (likewise
    the minimum), so every pass is a contiguous uint8 operation.  A pixel that passes the
    exact tests has ``max − min >= c_min`` (when ``c_min > 0``) and ``max >= v_min``; the
    first of these (or, without it, the second) is tested here.  The image is processed in
    blocks with reused buffers, so the per-pixel temporaries stay in cache and a call does
    not page in megabytes of fresh memory.
    """
    n = rgb.shape[0]
    buf = np.ascontiguousarray(rgb).reshape(-1)
    cap = min(_BLOCK, n)
    size = -(-3 * cap // 24) * 24  # whole 24-byte periods of the 3-byte pixel pattern
    mx = np.empty(size, dtype=np.uint8)
    mn = np.empty(size, dtype=np.uint8)
    ok = np.empty(size, dtype=bool)
    ok_words = ok.view(np.uint64)
    nonzero = np.empty(size // 8, dtype=bool)
    period = np.zeros(24, dtype=bool)
    period[::3] = True  # the bytes that start a pixel
    aligned = np.broadcast_to(period.view(np.uint64), (size // 24, 3)).reshape(-1)
    thr = np.uint8(c_min if c_min > 0 else v_min)
    words_hit: list[NDArray[np.intp]] = []
    bytes_hit: list[NDArray[np.bool_]] = []
    for start in range(0, n, _BLOCK):
        k = min(_BLOCK, n - start)
        seg = buf[3 * start : 3 * (start + k)]
        nb = 3 * k - 2  # windows of three bytes inside the block
        a, b = mx[:nb], mn[:nb]
        np.maximum(seg[:-2], seg[1:-1], out=a)
        np.maximum(a, seg[2:], out=a)
        if c_min > 0:
            np.minimum(seg[:-2], seg[1:-1], out=b)
            np.minimum(b, seg[2:], out=b)
            np.subtract(a, b, out=b)  # max − min (no wrap: max >= min)
            np.greater_equal(b, thr, out=ok[:nb])
        else:
            np.greater_equal(a, thr, out=ok[:nb])
        nw = -(-3 * k // 8)
        ok[nb : 8 * nw] = False
        words = ok_words[:nw]
        np.bitwise_and(words, aligned[:nw], out=words)  # keep pixel-aligned windows only
        nzw = nonzero[:nw]
        np.not_equal(words, 0, out=nzw)
        w = nzw.nonzero()[0]
        if w.size:
            words_hit.append(w + (3 * start) // 8)  # global word index (3·_BLOCK % 8 == 0)
            bytes_hit.append(ok[: 8 * nw].reshape(nw, 8)[w])
    if not words_hit:
        return np.zeros(0, dtype=np.intp)
    w_all = np.concatenate(words_hit)
    hit = np.concatenate(bytes_hit).reshape(-1).nonzero()[0]  # byte j of hit word w_all[j >> 3]
    out: NDArray[np.intp] = (w_all[hit >> 3] * 8 + (hit & 7)) // 3
    return out


def _hsv_indices(
    rgb: NDArray[np.uint8], low: tuple[float, float, float], high: tuple[float, float, float]
) -> NDArray[np.intp]:
    """Sorted indices of the (K, 3) uint8 RGB rows in the HSV range (core of :func:`hsv_mask`).

    Value and saturation are exact integer tests (``V >= v_lo`` as ``max >= ⌈255 v_lo⌉``,
    ``S >= s_lo`` as ``256·(max − min) >= round(256 s_lo)·max``, likewise the upper
    bounds); a cheap necessary condition (:func:`_candidates`) is tested on every pixel
    first, the exact tests and the hue only on the few pixels that pass it.
    """
    h_lo, _, _ = low
    h_hi, _, _ = high
    v_min, v_max, k_lo, k_hi = _hsv_bounds(low, high)
    # 256·(max − min) >= k_lo·max >= k_lo·v_min  =>  max − min >= ⌈k_lo·v_min / 256⌉
    c_min = -(-k_lo * v_min // 256)
    idx = _candidates(rgb, c_min, v_min)
    if idx.size == 0:
        return idx
    chan = np.ascontiguousarray(np.take(rgb, idx, axis=0).T, dtype=np.int32)  # (3, K)
    r, g, b = chan[0], chan[1], chan[2]
    mx = np.maximum(np.maximum(r, g), b)
    c = mx - np.minimum(np.minimum(r, g), b)
    chroma = c * 256
    keep = mx >= v_min
    keep &= chroma >= mx * k_lo
    if v_max is not None:
        keep &= mx <= v_max
    if k_hi is not None:
        keep &= chroma <= mx * k_hi
    if high[0] - low[0] < 360.0:
        # the hue of every candidate (most pass the S and V tests): one compaction at the end
        hue = _hue_of(r, g, b, mx, c)
        h_lo_m, h_hi_m = h_lo % 360.0, h_hi % 360.0
        if h_lo_m <= h_hi_m:
            keep &= (hue >= h_lo_m) & (hue <= h_hi_m)
        else:
            keep &= (hue >= h_lo_m) | (hue <= h_hi_m)
    out: NDArray[np.intp] = idx[keep]
    return out


def _rim_pixels(
    color: NDArray[np.uint8],
    low: tuple[float, float, float],
    high: tuple[float, float, float],
    coarse: int,
) -> NDArray[np.intp]:
    """Flat indices of the pixels in the HSV range, searched coarse to fine.

    Every ``coarse``-th pixel in each direction is tested first; only the ``coarse ×
    coarse`` blocks at and next to a hit are then tested in full.  A rim region at least
    ``coarse`` pixels wide is always found whole.
    """
    h, w = color.shape[:2]
    flat = color.reshape(-1, 3)
    if coarse <= 1:
        return _hsv_indices(flat, low, high)
    sub = color[::coarse, ::coarse]
    hs, ws = sub.shape[:2]
    hit = np.zeros(hs * ws, dtype=bool)
    hit[_hsv_indices(sub.reshape(-1, 3), low, high)] = True
    hit = hit.reshape(hs, ws)
    if not hit.any():
        return np.zeros(0, dtype=np.intp)
    grow = hit.copy()
    grow[1:] |= hit[:-1]
    grow[:-1] |= hit[1:]
    g2 = grow.copy()
    g2[:, 1:] |= grow[:, :-1]
    g2[:, :-1] |= grow[:, 1:]
    by, bx = np.nonzero(g2)
    oy, ox = np.divmod(np.arange(coarse * coarse), coarse)
    rows = (by[:, None] * coarse + oy[None, :]).ravel()
    cols = (bx[:, None] * coarse + ox[None, :]).ravel()
    inside = (rows < h) & (cols < w)
    cand = (rows * w + cols)[inside]
    found: NDArray[np.intp] = cand[_hsv_indices(flat[cand], low, high)]
    return found


def rim_cloud(
    frame: RGBDFrame,
    *,
    hsv_low: ArrayLike = DEFAULT_HSV_LOW,
    hsv_high: ArrayLike = DEFAULT_HSV_HIGH,
    workspace: tuple[ArrayLike, ArrayLike] | None = None,
    min_depth: float = 0.05,
    max_depth: float = 5.0,
    stride: int = 1,
    coarse: int = 1,
    tube_radius: float = DEFAULT_TUBE_RADIUS,
    depth_offset: float | None = None,
) -> FloatArray:
    """The rim's point cloud in the world from one RGB-D frame (``P_t`` of Sec. IV-A).

    Pixels in the HSV range (see :func:`hsv_mask`) with a depth reading in
    ``[min_depth, max_depth]`` (0 means no reading) are deprojected with the pinhole model
    ``X = (u − cx)·Z / fx``, ``Y = (v − cy)·Z / fy`` (``u`` the column, ``v`` the row, pixel
    centres at integer coordinates), mapped to the world by ``T_world_camera`` and,
    optionally, cropped to an axis-aligned ``workspace`` box.

    Parameters
    ----------
    frame : RGBDFrame
        Aligned colour and depth with intrinsics and pose.
    hsv_low, hsv_high : array_like, shape (3,)
        Inclusive HSV bounds ``(H °, S, V)``; the default accepts the paper's green rim.
    workspace : (array_like (3,), array_like (3,)), optional
        ``(min_corner, max_corner)`` of the world box to keep, metres.
    min_depth, max_depth : float
        Valid depth range, metres.
    stride : int
        Use every ``stride``-th pixel in both directions (1 = all).
    coarse : int
        Coarse-to-fine search step (see below); 1 (the default) tests every pixel.
    tube_radius : float
        Radius ``r`` of the rim's tube, metres (default :data:`DEFAULT_TUBE_RADIUS`,
        4 mm); sets the default ``depth_offset``.
    depth_offset : float or None
        Push each point this far along its viewing ray, metres.  ``None`` (the default)
        is ``π r / 4``, which puts the cloud on the rim's centre line (see Notes); 0
        keeps the raw surface points.

    Notes
    -----
    *Why* ``π r / 4``: a camera sees only the near half of a tube of radius ``r``.  Across
    the tube's image the pixels are evenly spread in the lateral offset ``s ∈ [−r, r]``
    from the axis, and the pixel at ``s`` sees the surface ``√(r² − s²)`` in front of the
    axis; the mean over ``s`` is ``(1/2r) ∫ √(r² − s²) ds = π r / 4``.  Pushing every
    point that far back along its ray puts the cross-section's centroid on the axis, so
    the tracker's nodes land on the centre line, where the simulator's (and a
    physical model's) rim is.  The derivation assumes the tube's axis lies across the
    viewing ray; a tube tilted by ``β`` out of the image plane needs ``π r / (4 cos β)``.
    On :class:`~soibag.sim.camera.SimDepthCamera` frames of the hanging rim the
    default leaves the mean along-ray offset of the points from the true axis at about
    −0.2 mm for ``r`` = 4 mm (−2.9 mm with ``depth_offset = 0``).

    The colour test runs first on every ``coarse``-th pixel, then in full only on the
    ``coarse × coarse`` blocks at and next to a hit, so a rim at least ``coarse`` pixels
    wide in the image is segmented exactly as by :func:`hsv_mask`, at a fraction of the
    cost; isolated specks narrower than that may be missed.

    Returns
    -------
    ndarray, shape (N, 3)
        World points, metres; ``N`` may be 0 when the rim is not visible.

    Raises
    ------
    TypeError
        ``frame`` is not an RGBDFrame.
    ValueError
        Bad bounds, depth range, stride, tube radius or workspace box.
    """
    if not isinstance(frame, RGBDFrame):
        raise TypeError(f"frame must be an RGBDFrame, got {type(frame).__name__}")
    min_depth = check_positive(min_depth, "min_depth", allow_zero=True)
    max_depth = check_positive(max_depth, "max_depth")
    if max_depth <= min_depth:
        raise ValueError(f"max_depth ({max_depth}) must exceed min_depth ({min_depth})")
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride!r}")
    box = None
    if workspace is not None:
        if len(workspace) != 2:
            raise ValueError("workspace must be a pair (min_corner, max_corner)")
        lo = check_array(workspace[0], "workspace min corner", shape=(3,))
        hi = check_array(workspace[1], "workspace max corner", shape=(3,))
        if np.any(hi < lo):
            raise ValueError("workspace max corner must be >= its min corner")
        warn_length_scale(np.concatenate([lo, hi]), "workspace", low=0.0)
        box = (lo, hi)
    low = _check_hsv(hsv_low, "hsv_low")
    high = _check_hsv(hsv_high, "hsv_high")
    if isinstance(coarse, bool) or not isinstance(coarse, int) or coarse < 1:
        raise ValueError(f"coarse must be a positive integer, got {coarse!r}")
    tube_radius = check_positive(tube_radius, "tube_radius", allow_zero=True)
    warn_length_scale(tube_radius, "tube_radius", low=0.0, high=0.1)
    if depth_offset is None:
        depth_offset = 0.25 * math.pi * tube_radius
    depth_offset = check_finite_scalar(depth_offset, "depth_offset")
    color = frame.color
    depth = frame.depth
    if stride > 1:
        color = color[::stride, ::stride]
        depth = depth[::stride, ::stride]
    w = color.shape[1]
    idx = _rim_pixels(color, low, high, coarse)
    z = np.take(depth.reshape(-1), idx).astype(np.float64)
    ok = (z >= min_depth) & (z <= max_depth) & (z > 0.0)
    sel = ok.nonzero()[0]
    if sel.size == 0:
        if z.size and float(z.max()) > max_depth:
            # every rim pixel beyond range: likely a depth image in mm or in depth units
            median = float(np.median(z[z > 0.0]))
            warn_length_scale(median, "the rim's median depth", low=0.0, high=max_depth)
        return np.zeros((0, 3))
    if sel.size < idx.size:
        idx, z = np.take(idx, sel), np.take(z, sel)
    intr = frame.intrinsics
    v_px, u_px = np.divmod(idx, w)
    cam = np.empty((3, idx.size))  # camera-frame X, Y, Z rows (contiguous passes)
    cam[2] = z
    # X = (u − cx)·Z/fx, Y = (v − cy)·Z/fy, pixel (u, v) = stride × its index
    np.multiply(u_px * stride - intr.cx, z * (1.0 / intr.fx), out=cam[0])
    np.multiply(v_px * stride - intr.cy, z * (1.0 / intr.fy), out=cam[1])
    if depth_offset != 0.0:
        cam *= 1.0 + depth_offset / np.sqrt(np.einsum("ij,ij->j", cam, cam))
    T = frame.T_world_camera
    pts: FloatArray = cam.T @ T[:3, :3].T
    pts += T[:3, 3]
    if box is not None:
        keep = np.all((pts >= box[0]) & (pts <= box[1]), axis=1)
        pts = pts[keep]
    return pts


def voxel_downsample(
    points: ArrayLike, voxel: float, *, weights: ArrayLike | None = None, check: bool = True
) -> tuple[FloatArray, FloatArray]:
    """Replace the points in each cubic voxel by their (weighted) centroid and count.

    A count-weighted SPR/GMM registration on the centroids approximates the one on the
    full cloud (each centroid stands for its points in eq10's sum), at a fraction of the
    cost.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Metres, N >= 1, finite.
    voxel : float
        Voxel edge, metres, positive.  The grid is anchored at the origin.
    weights : array_like, shape (N,), optional
        Non-negative point weights (default 1 each); the counts become the summed
        weights and the centroids weighted means.
    check : bool, optional
        Validate the arguments (``False``: a finite float ``(N, 3)`` array with ``N ≥ 1``,
        a positive voxel and non-negative float weights, e.g. a registration's own
        validated cloud).

    Returns
    -------
    centroids : ndarray, shape (K, 3)
        One per occupied voxel, metres.
    counts : ndarray, shape (K,)
        Number (or total weight) of points in each voxel, float64.
    """
    wts: FloatArray | None = None
    if check:
        p = check_points(points, "points", min_points=1)
        voxel = check_positive(voxel, "voxel")
        wts = check_weights(weights, p.shape[0])
    else:
        p = np.asarray(points)
        wts = None if weights is None else np.asarray(weights)
    pt = np.ascontiguousarray(p.T)  # (3, N): contiguous rows make every pass fast
    keys = np.floor(pt * (1.0 / voxel)).astype(np.int64)
    kmin = keys.min(axis=1)
    span = keys.max(axis=1) - kmin + 1
    if float(span[0]) * float(span[1]) * float(span[2]) > 2.0**62:
        raise ValueError("voxel is too small for the extent of the points")
    lin = (keys[0] - kmin[0]) * (span[1] * span[2])
    lin += (keys[1] - kmin[1]) * span[2]
    lin += keys[2] - kmin[2]
    if float(span[0]) * float(span[1]) * float(span[2]) <= 65536.0:
        # a compact grid (a rim cloud): numpy's stable sort of 16-bit keys is a radix
        # sort, several times faster; ties are summed in point order either way
        order = np.argsort(lin.astype(np.uint16), kind="stable")
    else:
        order = np.argsort(lin)
    sl = lin[order]
    first = np.empty(sl.size, dtype=bool)
    first[0] = True
    np.not_equal(sl[1:], sl[:-1], out=first[1:])
    inv = np.empty(sl.size, dtype=np.intp)
    inv[order] = np.cumsum(first) - 1
    k = int(np.count_nonzero(first))
    counts = np.bincount(inv, weights=wts, minlength=k).astype(np.float64)
    pw = pt if wts is None else pt * wts
    cent = np.empty((k, 3))
    for d in range(3):
        cent[:, d] = np.bincount(inv, weights=pw[d], minlength=k)
    if wts is not None:
        keep = counts > 0.0
        if not np.all(keep):
            cent, counts = cent[keep], counts[keep]
    cent /= counts[:, None]
    return cent, counts


def fuse_clouds(clouds: Sequence[ArrayLike], *, voxel: float = DEFAULT_FUSION_VOXEL) -> FloatArray:
    """One rim cloud from several cameras' clouds: concatenate, then one point per voxel.

    The clouds (each already in the world frame, e.g. :func:`rim_cloud` of each camera's
    frame) are concatenated and reduced by :func:`voxel_downsample` to the centroid of
    the points in each occupied cubic voxel of edge ``voxel`` (the grid anchored at the
    origin).  The counts are dropped: every occupied voxel becomes exactly one point.

    Parameters
    ----------
    clouds : sequence of array_like, each of shape (N_i, 3)
        World points, metres, finite; a cloud may be empty (``(0, 3)``: a camera that
        does not see the rim this frame).  At least one cloud.
    voxel : float, optional
        Voxel edge, metres, positive (default :data:`DEFAULT_FUSION_VOXEL`, 5 mm).

    Returns
    -------
    ndarray, shape (K, 3)
        One point per occupied voxel, metres (the centroid of all the cameras' points in
        it), ordered by voxel; ``(0, 3)`` when every cloud is empty.

    Raises
    ------
    TypeError
        ``clouds`` is a single array rather than a sequence of clouds.
    ValueError
        No clouds; a cloud of the wrong shape or with NaN/inf (the message names it:
        ``clouds[i]``); a voxel that is not positive or too small for the points' extent.

    Notes
    -----
    *Why one point per voxel.*  Plain concatenation would weigh each stretch of rim by
    how many cameras see it (and by how many pixels each gives it): where two views
    overlap, the registration (eq10, whose sum runs over points) would be pulled twice as
    hard as where one camera sees the rim alone, and the tracked nodes would bunch on the
    overlap.  Reduced to voxel occupancy, every 5 mm of rim seen by any camera counts
    once, so the cloud weighs the rim by its length, which is what an equal-arc ring of
    keypoints fits.  Where the cameras disagree (calibration error, depth noise), a voxel's
    point is the mean of all their points in it.

    With the default voxel equal to the tracker's (:attr:`soibag.spr_gmm.SPRConfig.voxel`),
    the tracker's own downsampling keeps these points as they are, each with weight 1.
    For a single camera this differs from passing its :func:`rim_cloud` straight to the
    tracker, whose voxel counts then weigh the rim by pixel count (near parts of the rim
    more than far ones); :func:`~soibag.loop.run.run_bagging` does that with one camera
    and fuses only with several.
    """
    given: object = clouds
    if isinstance(given, np.ndarray):
        raise TypeError(
            "clouds must be a sequence of (N, 3) clouds (one per camera), got a single "
            f"array of shape {given.shape}; wrap one cloud in a list"
        )
    if not isinstance(given, Sequence) or isinstance(given, str | bytes):
        raise TypeError(f"clouds must be a sequence of (N, 3) clouds, got {type(given).__name__}")
    if len(clouds) == 0:
        raise ValueError("clouds must hold at least one cloud, got an empty sequence")
    voxel = check_positive(voxel, "voxel")
    warn_length_scale(voxel, "voxel", low=1e-4, high=0.1)
    parts = [check_array(c, f"clouds[{i}]", shape=(None, 3)) for i, c in enumerate(clouds)]
    pts = [c for c in parts if c.shape[0]]
    if not pts:
        return np.zeros((0, 3))
    cent, _ = voxel_downsample(pts[0] if len(pts) == 1 else np.concatenate(pts), voxel, check=False)
    return cent


def node_visibility(
    frame: RGBDFrame, nodes: ArrayLike, *, margin: float = 0.02
) -> NDArray[np.bool_]:
    """Which keypoints the depth image shows, and which something in front hides.

    A node is *hidden* when it projects outside the image or behind the camera, or when
    the depth reading at its pixel is nearer than the node by more than ``margin``
    (an arm or the object is in front).  A pixel without a reading (depth 0) does not
    hide a node.  The result is the ``visibility`` prior of
    :func:`soibag.spr_gmm.spr_register`.

    Parameters
    ----------
    frame : RGBDFrame
        The frame the cloud came from.
    nodes : array_like, shape (M, 3)
        Current keypoints in the world, metres.
    margin : float
        Depth tolerance, metres.

    Returns
    -------
    ndarray of bool, shape (M,)
        True for visible nodes.
    """
    if not isinstance(frame, RGBDFrame):
        raise TypeError(f"frame must be an RGBDFrame, got {type(frame).__name__}")
    y = check_points(nodes, "nodes", min_points=1)
    margin = check_finite_scalar(margin, "margin")
    T = frame.T_world_camera
    pc = (y - T[:3, 3]) @ T[:3, :3]
    intr = frame.intrinsics
    z = pc[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    u = np.floor(intr.fx * pc[:, 0] / zs + intr.cx + 0.5).astype(np.int64)
    v = np.floor(intr.fy * pc[:, 1] / zs + intr.cy + 0.5).astype(np.int64)
    inside = front & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    vis = np.zeros(y.shape[0], dtype=bool)
    d = frame.depth[v[inside], u[inside]].astype(np.float64)
    vis[inside] = (d == 0.0) | (d >= z[inside] - margin)
    return vis
