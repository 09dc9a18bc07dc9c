"""SOI state estimation: Structure Preserved Registration of a keypoint ring (Sec. IV-A).

The rim keypoints ``Q_t = {x_t^i}`` are the centroids of a Gaussian mixture with an added
uniform outlier component (eq48); the raw cloud ``P_t`` is taken as samples from it, and
the keypoints maximise the expected complete-data log-likelihood eq10 by EM, after Tang and
Tomizuka's Structure Preserved Registration (SPR):

* **E-step** — posterior ``P[m, n]`` of node ``m`` for point ``n``, with the uniform
  term ``(2πσ²)^{D/2} · w/(1 − w) · M/N`` in the denominator; dense ``M × N``, exponents
  clamped (never an ``N × M × D`` array);
* **M-step** — nodes ``Y = Y0 + G W`` with ``G`` a Gaussian kernel (width ``β``); ``W``
  solves the ``M × M`` system
  ``(d(P1) G + μσ²(λ I + τ Φ G)) W = P X − d(P1) Y0 − μσ² τ Φ Y0``,
  where ``λ`` weighs the global motion coherence ``tr(Wᵀ G W)`` and ``τ`` the local
  structure ``‖(I − L) Y‖²`` with ``Φ = (I − L)ᵀ(I − L)`` and ``L`` the LLE weights of each
  node over its **cyclic index neighbours** on the ring (not spatial neighbours: a pinched
  opening brings opposite sides together); ``μ`` is the mean node mass, so the
  regularisers mean the same for any cloud size;
* **σ² update**, annealing of ``λ`` and ``τ``, a scale-free stopping test (largest node
  motion *across* the ring relative to the ring's RMS radius; the slide along the ring is
  not observable) and iteration and time budgets.

Coordinates are normalised internally by the template ring's centroid and RMS radius, so
``β`` is a fraction of the ring's size and the answer is invariant to the units.  The
``M × N`` E-step runs in float32 (posteriors to ~1e-5), everything else in float64.
Point weights make a count-weighted voxel-downsampled cloud equivalent to the full one
(``SPRConfig.voxel`` does this internally).

**Occlusion.**  A visibility prior (nodes with too little point mass near them, or
reported hidden by the depth image, :func:`soibag.perception.node_visibility`) removes a
node's data term; hidden nodes keep competing for points in the E-step, are placed by the
local structure in each M-step (Laplacian editing of the template with the visible nodes
fixed) and finally by the template moved rigidly onto the visible arc, plus the border
nodes' deformation across the ring blended along the hidden run — so they keep their shape
instead of collapsing onto the visible points.

**Anchors.**  Points the rim is known to pass through whatever the camera sees — the rim
points the grippers hold, placed by the arms' poses — may be given as *anchors*: each
belongs to the node nearest it (posterior 1, no outlier term) and adds a known mass to
that node's data term, so a node at a gripper the camera does not see follows the
gripper instead of the template's rigid motion (which, frame after frame, lets a hidden
arc wander by centimetres).  Since the anchors assume the grasp holds, the result also
carries :attr:`SPRResult.cloud_nodes`, the ring with those nodes placed from the cloud
alone: the camera's own evidence, which a grasp-slip check compares with the grippers.

**Spacing and identity.**  Nodes are finally redistributed evenly in arc length along
their smooth (Catmull–Rom) interpolant — the equidistant keypoints the paper relies on —
with the phase (where node 0 goes) taken from a point-to-line rigid fit of the template
ring onto the result, so node identity follows the ring's rigid motion, including its
rotation about its own axis when the ring is not circular.

:class:`SPRTracker` runs this every frame, warm-started from the previous estimate, keeps
node identity and orientation, and reinitialises (flagged) when tracking is lost.

**The first frame.**  The first ring comes from the cloud alone: :func:`init_ring` orders
the visible points by polar angle, so a hidden arc becomes a chord.  With the rim's
perimeter known, :func:`complete_ring` instead fits a closed curve of that length to the
visible arcs (a planar ellipse, or the saddle of a rim hanging from two grasps;
:func:`soibag.stable_projection.fit_ellipse_arcs`) and samples it, and the tracker starts
SPR from that; a view showing too little of the rim (:func:`visible_fraction` below
:data:`START_MIN_VISIBLE`), or one the curve does not fit, is refused with a reason that
names the view.  Every :class:`SPRResult` reports the share of the rim the frame shows.

One implementation, on numpy/scipy: a registration builds the template's fixed operators
once (coherence kernel, LLE weights, Catmull–Rom curve maps; the hidden-node completion's
are cached per hidden set) and its EM iterations reuse the buffers it allocates.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import lapack

from soibag._format import summary_repr
from soibag._validate import (
    check_array,
    check_int,
    check_positive,
    check_ring,
    check_unit_interval,
    check_weights,
    warn_length_scale,
)
from soibag.frames import align_ring, plane_frame, resample_ring, rotvec_rows
from soibag.geometry import spacing_cv
from soibag.perception import voxel_downsample
from soibag.stable_projection import ARC_FIT_SCALE, ArcFit, fit_ellipse_arcs

__all__ = [
    "START_MAX_RESIDUAL",
    "START_MAX_UNCERTAINTY",
    "START_MIN_INLIERS",
    "START_MIN_VISIBLE",
    "VISIBLE_MIN_SHARE",
    "VISIBLE_RADIUS",
    "VISIBLE_RESOLUTION",
    "RingCompletion",
    "SPRConfig",
    "SPRResult",
    "SPRTracker",
    "complete_ring",
    "init_ring",
    "spr_register",
    "visible_fraction",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
logger = logging.getLogger(__name__)

# Exponents below this are clamped: exp(-50) ≈ 2e-22 is far from the subnormal range
# (which makes exp ten times slower) and negligible against any posterior that matters.
_EXP_CLAMP = 50.0
_D = 3


@dataclass(frozen=True)
class SPRConfig:
    """Parameters of the SPR EM (eq48, eq10).

    Parameters
    ----------
    w : float
        Weight of the uniform outlier component, ``0 <= w < 1``.
    beta : float
        Width of the Gaussian motion-coherence kernel, as a multiple of the template ring's
        RMS radius (dimensionless).
    lambda_ : float
        Weight ``λ`` of the global motion coherence, per unit node mass.
    tau : float
        Weight ``τ`` of the local structure (LLE) term, per unit node mass.
    iterations : int
        EM iteration budget.
    tol : float
        Stop when no node moves across the ring (normal to its local tangent) more than
        ``tol`` times the ring's RMS radius in one iteration (scale-free; the slide along
        the ring is not observable and is reset by ``even_spacing``).
    anneal : float
        ``λ`` and ``τ`` are multiplied by ``anneal**k`` at iteration ``k`` (``(0, 1]``).
    neighbors : int
        Cyclic index neighbours on each side used by the LLE weights (1 or more).
    lle_reg : float
        Tikhonov regularisation of the LLE Gram matrices, relative to their trace.
    kernel : {"ring", "euclidean"}
        Distance used by the coherence kernel: arc length along the ring ("ring", the
        default: opposite sides of a pinched opening stay independent) or the straight
        3-D distance between template nodes (the original SPR/CPD kernel).
    sigma2_init : float or None
        Initial ``σ²`` in m².  ``None``: CPD's estimate from the data (a cold start);
        a tracker passes the square of the expected inter-frame motion.
    sigma2_min : float
        Floor of ``σ²`` in m² (keeps a noiseless cloud from collapsing the mixture).
    voxel : float or None
        If set, the cloud is first reduced to count-weighted voxel centroids of this edge
        (metres) — the same answer at a fraction of the cost.  ``None`` uses every point.
    visibility_radius : float or None
        Automatic visibility prior: in each iteration, a node with less than
        ``visibility_fraction`` of the mean node mass within ``max(visibility_radius ×
        mean node spacing, 2.5σ)`` loses its data term.  ``None`` disables it.
    visibility_fraction : float
        See ``visibility_radius``.
    even_spacing : bool
        Redistribute the nodes evenly in arc length along their smooth (Catmull–Rom)
        interpolant at the end, keeping their mean arc position.
    max_time : float
        Wall-clock budget of one registration, seconds.
    """

    w: float = 0.1
    beta: float = 1.0
    lambda_: float = 100.0
    tau: float = 5.0
    iterations: int = 50
    tol: float = 4e-3
    anneal: float = 0.97
    neighbors: int = 2
    lle_reg: float = 1e-8
    kernel: str = "ring"
    sigma2_init: float | None = None
    sigma2_min: float = 1e-7
    voxel: float | None = 0.005
    visibility_radius: float | None = 0.6
    visibility_fraction: float = 0.4
    even_spacing: bool = True
    max_time: float = 1.0

    def __post_init__(self) -> None:
        w = check_unit_interval(self.w, "w")
        if w >= 1.0:
            raise ValueError(f"w must be below 1, got {w}")
        object.__setattr__(self, "w", w)
        object.__setattr__(self, "beta", check_positive(self.beta, "beta"))
        object.__setattr__(self, "lambda_", check_positive(self.lambda_, "lambda_"))
        object.__setattr__(self, "tau", check_positive(self.tau, "tau", allow_zero=True))
        object.__setattr__(self, "iterations", check_int(self.iterations, "iterations", minimum=1))
        object.__setattr__(self, "tol", check_positive(self.tol, "tol"))
        object.__setattr__(
            self, "anneal", check_unit_interval(self.anneal, "anneal", open_low=True)
        )
        object.__setattr__(self, "neighbors", check_int(self.neighbors, "neighbors", minimum=1))
        object.__setattr__(self, "lle_reg", check_positive(self.lle_reg, "lle_reg"))
        if self.kernel not in ("ring", "euclidean"):
            raise ValueError(f"kernel must be 'ring' or 'euclidean', got {self.kernel!r}")
        if self.sigma2_init is not None:
            object.__setattr__(self, "sigma2_init", check_positive(self.sigma2_init, "sigma2_init"))
        object.__setattr__(self, "sigma2_min", check_positive(self.sigma2_min, "sigma2_min"))
        if self.voxel is not None:
            object.__setattr__(self, "voxel", check_positive(self.voxel, "voxel"))
        if self.visibility_radius is not None:
            object.__setattr__(
                self,
                "visibility_radius",
                check_positive(self.visibility_radius, "visibility_radius"),
            )
        object.__setattr__(
            self,
            "visibility_fraction",
            check_positive(self.visibility_fraction, "visibility_fraction", allow_zero=True),
        )
        if not isinstance(self.even_spacing, bool):
            raise TypeError("even_spacing must be a bool")
        object.__setattr__(self, "max_time", check_positive(self.max_time, "max_time"))


@dataclass(frozen=True, eq=False, repr=False)
class SPRResult:
    """Outcome of one SPR registration (or of one tracker update).

    Attributes
    ----------
    nodes : ndarray, shape (M, 3)
        Estimated keypoints ``x_t`` in ring order, metres.  Never NaN.
    sigma2 : float
        Final mixture variance ``σ²``, m².
    iterations : int
        EM iterations run.
    converged : bool
        The stopping test was met within the budgets.
    time_s : float
        Wall-clock time, seconds.
    hidden : ndarray of bool, shape (M,)
        Nodes the cloud gave no data term in the last iteration (occluded or
        prior-hidden); the data of anchors (:func:`spr_register`) does not count.
    inlier_fraction : float
        Share of the cloud's mass explained by the Gaussians (1 − outlier share).
    n_points : int
        Points used by the EM (after voxel downsampling).
    spacing_cv : float
        Coefficient of variation of the ring's edge lengths.
    visible_fraction : float
        Share of the estimated rim's length that this frame's cloud shows
        (:func:`visible_fraction`: pieces of the ring, about 1 cm long, with a cloud point
        within :data:`VISIBLE_RADIUS` = 2 cm nearest to them), in ``[0, 1]``.  A lost frame
        reports it for the last estimate (0 before any estimate; for a view refused at the
        start, the share of the completed rim, :func:`complete_ring`).
    cloud_nodes : ndarray, shape (M, 3)
        The ring as the cloud alone places it, metres: when an anchored node is one the
        cloud does not see, every node it does not see is placed as without anchors
        (the template moved rigidly onto the seen nodes, not re-spaced); otherwise
        ``nodes`` itself.  The anchors assume the rim is where the grippers hold it;
        this is the camera's own evidence, which a grasp-slip check compares with the
        grippers.
    lost : bool
        (Tracker) this frame could not be tracked; ``nodes`` is the last estimate.
    reinitialised : bool
        (Tracker) the ring was rebuilt from this frame's cloud by :func:`init_ring`.
    reason : str
        (Tracker) why a frame is ``lost`` — too few points, a σ blow-up, too few nodes
        with data, a failed reinitialisation, or a view too poor to start from (then the
        reason begins "the first frame shows 31 % of the rim" or "this frame shows ...",
        or names the fit that failed, see :func:`complete_ring`) — and empty otherwise.
    """

    nodes: FloatArray
    sigma2: float
    iterations: int
    converged: bool
    time_s: float
    hidden: BoolArray
    inlier_fraction: float
    n_points: int
    spacing_cv: float
    visible_fraction: float
    cloud_nodes: FloatArray
    lost: bool = False
    reinitialised: bool = False
    reason: str = ""

    __repr__ = summary_repr

    @property
    def success(self) -> bool:
        """Converged and not lost."""
        return self.converged and not self.lost


# ----------------------------------------------------------------------------- helpers
def _solve(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a⁻¹ b`` for a small dense square ``a`` by LAPACK ``gesv`` (LU with pivoting).

    The same routine as :func:`numpy.linalg.solve` without its per-call overhead, which
    dominates at these sizes.  Raises :class:`numpy.linalg.LinAlgError` when singular.
    """
    _, _, x, info = lapack.dgesv(a, b)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular matrix (gesv info {info})")
    out: FloatArray = x
    return out


def _edges(nodes: FloatArray) -> FloatArray:
    """Edge vectors ``nodes[i+1] − nodes[i]`` of the closed ring, shape (M, 3)."""
    e = np.empty_like(nodes)
    np.subtract(nodes[1:], nodes[:-1], out=e[:-1])
    np.subtract(nodes[0], nodes[-1], out=e[-1])
    return e


def _unit_rows(v: FloatArray) -> FloatArray:
    """``v`` with each row scaled to unit length (zero rows stay ~zero), shape of ``v``."""
    n = np.sqrt(np.einsum("ij,ij->i", v, v))
    out: FloatArray = v / np.maximum(n, 1e-12)[:, None]
    return out


def _edge_lengths(nodes: FloatArray) -> FloatArray:
    """Lengths of the closed ring's edges, shape (M,)."""
    e = _edges(nodes)
    out: FloatArray = np.sqrt(np.einsum("ij,ij->i", e, e))
    return out


def _sqdist(a: FloatArray, b: FloatArray) -> FloatArray:
    """Squared distances between the rows of ``a`` (P, 3) and ``b`` (Q, 3), shape (P, Q)."""
    d2 = np.dot(a, -2.0 * b.T)
    d2 += np.einsum("ij,ij->i", a, a)[:, None]
    d2 += np.einsum("ij,ij->i", b, b)[None, :]
    out: FloatArray = np.maximum(d2, 0.0, out=d2)
    return out


def _nearest(a: FloatArray, b: FloatArray) -> NDArray[np.intp]:
    """Index of the nearest row of ``b`` (Q, 3) to each row of ``a`` (P, 3), shape (P,).

    ``argmin_q ‖a − b_q‖² = argmin_q (‖b_q‖² − 2 a·b_q)``: the ``‖a‖²`` term and the
    clamp at zero of :func:`_sqdist` do not change the minimiser.
    """
    d = np.dot(a, -2.0 * b.T)
    d += np.einsum("ij,ij->i", b, b)[None, :]
    out: NDArray[np.intp] = np.argmin(d, axis=1)
    return out


@functools.lru_cache(maxsize=8)
def _ring_operators(m: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Fixed linear maps of a closed ring of ``m`` nodes (read-only).

    Returns
    -------
    curve : ndarray, shape (12M, M)
        Three stacked maps ``nodes ↦`` the steps ``c[j+1] − c[j]`` (rows ``[:4M]``) of the
        closed uniform Catmull–Rom curve ``c`` through the nodes sampled at
        ``t = 0, ¼, ½, ¾`` of each segment (``[4M:8M]``; segment ``i`` runs from node ``i``
        to ``i+1``) and its central differences ``c[j+1] − c[j−1]`` (``[8M:]``).
    central : ndarray, shape (M, M)
        The nodes' central differences ``y[i+1] − y[i−1]``: ``S − Sᵀ``, ``S`` the cyclic
        shift.
    lap2 : ndarray, shape (M, M)
        ``AᵀA`` for ``A = I − (S + Sᵀ)/2`` the ring's cyclic second differences (exact,
        its entries being dyadic).
    """
    t = np.arange(4) / 4.0
    coef = np.stack(
        [
            -0.5 * t**3 + t**2 - 0.5 * t,
            1.5 * t**3 - 2.5 * t**2 + 1.0,
            -1.5 * t**3 + 2.0 * t**2 + 0.5 * t,
            0.5 * t**3 - 0.5 * t**2,
        ],
        axis=1,
    )  # (4 samples, 4 control nodes i−1 … i+2)
    pts = np.zeros((4 * m, m))
    rows = np.arange(4 * m)
    for c in range(4):
        np.add.at(pts, (rows, (rows // 4 + c - 1) % m), coef[rows % 4, c])
    nxt = np.roll(pts, -1, axis=0)
    curve = np.concatenate([nxt - pts, pts, nxt - np.roll(pts, 1, axis=0)])
    shift = np.roll(np.eye(m), 1, axis=1)  # (S y)[i] = y[i+1]
    lap = np.eye(m) - 0.5 * (shift + shift.T)
    ops = (curve, shift - shift.T, lap.T @ lap)
    for op in ops:
        op.setflags(write=False)
    return ops


def _curve(nodes: FloatArray, first: int) -> FloatArray:
    """Two consecutive parts of the nodes' closed Catmull–Rom curve (:func:`_ring_operators`):
    ``first = 0`` its steps and samples, ``first = 1`` its samples and central differences,
    shape (2, 4M, 3)."""
    m = nodes.shape[0]
    ops = _ring_operators(m)[0][4 * m * first : 4 * m * (first + 2)]
    out: FloatArray = np.dot(ops, nodes).reshape(2, 4 * m, 3)
    return out


@functools.lru_cache(maxsize=8)
def _neighbours(m: int, k: int) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
    """The LLE neighbourhoods of a ring of ``m`` nodes (read-only).

    Returns the ``k' = min(k, (m − 1) // 2)`` cyclic index neighbours on each side of each
    node, shape (m, 2k'), and where the entries of the ``m`` Gram matrices (m, 2k', 2k')
    go in LAPACK's band storage of their block diagonal (``gbsv`` with ``kl = ku = 2k'−1``):
    row and column indices, each shape (m·4k'²,).
    """
    k = min(k, (m - 1) // 2)
    nb: NDArray[np.intp] = (np.arange(m)[:, None] + np.r_[-k:0, 1 : k + 1][None, :]) % m
    p, q = np.indices((2 * k, 2 * k))
    rows = np.broadcast_to(2 * (2 * k - 1) + p - q, (m, 2 * k, 2 * k)).ravel()
    cols = (2 * k * np.arange(m)[:, None, None] + q).ravel()
    for arr in (nb, rows, cols):
        arr.setflags(write=False)
    return nb, rows, cols


def _fixed_parts(
    y0: FloatArray, edges: FloatArray, cfg: SPRConfig
) -> tuple[FloatArray, FloatArray]:
    """The M-step's parts that depend on the template ``y0`` (M, 3) only (``edges`` (M,):
    its edge lengths).

    Returns ``[G | −Y0]`` and ``[λ I + τ Φ G | −τ Φ Y0]``, both (M, M + 3): ``G`` the
    coherence kernel, ``Φ = (I − L)ᵀ(I − L)`` and ``L`` the LLE weights (rows summing to
    1) of each node over its cyclic index neighbours.  The M-step's system
    ``[A | B]`` is ``d(P1)`` times the first plus ``μσ²`` times the second, plus ``PX``
    on ``B``.
    """
    m = y0.shape[0]
    if cfg.kernel == "euclidean":
        d2 = _sqdist(y0, y0) * (-0.5 / cfg.beta**2)
    else:
        # chordal distance on the circle of the ring's length P: a positive-definite
        # kernel of the arc length between the nodes, |c_i − c_j|² for the points
        # c = (P/2π)(cos, sin)(2π s/P) at arc positions s
        total = float(edges.sum())
        ang = np.cumsum(edges) - edges
        ang *= 2.0 * np.pi / total
        c = np.empty((m, 2))
        np.cos(ang, out=c[:, 0])
        np.sin(ang, out=c[:, 1])
        d2 = c @ c.T
        d2 -= 1.0
        d2 *= (total / (2.0 * np.pi * cfg.beta)) ** 2  # −|c_i − c_j|² / (2β²)
    g: FloatArray = np.exp(d2)
    nb, rows, cols = _neighbours(m, cfg.neighbors)
    n_nb = nb.shape[1]
    diff = y0[nb] - y0[:, None, :]  # (M, 2k, 3)
    gram = np.matmul(diff, diff.transpose(0, 2, 1))
    tr = np.einsum("mii->m", gram)
    gram.reshape(m, -1)[:, :: n_nb + 1] += (np.where(tr > 0.0, tr, 1.0) * cfg.lle_reg)[:, None]
    # the M small systems gram w = 1 as one banded solve of their block diagonal (LU with
    # partial pivoting, which stays inside each block)
    band = np.zeros((3 * n_nb - 2, m * n_nb))
    band[rows, cols] = gram.ravel()
    _, _, wts, info = lapack.dgbsv(n_nb - 1, n_nb - 1, band, np.ones(m * n_nb))
    if info != 0:  # pragma: no cover - the regularised Gram matrices are positive definite
        raise np.linalg.LinAlgError(f"singular LLE Gram matrix (gbsv info {info})")
    wts = wts.reshape(m, n_nb)
    iml = np.eye(m)
    iml[np.arange(m)[:, None], nb] = wts / -wts.sum(axis=1, keepdims=True)
    data_op: FloatArray = np.concatenate([g, -y0], axis=1)
    reg_op: FloatArray = (cfg.tau * (iml.T @ iml)) @ data_op
    reg_op.flat[:: m + 4] += cfg.lambda_  # the diagonal of the first M columns
    return data_op, reg_op


#: Weight ``ε`` of the hidden nodes' pull towards the rigidly moved template.
_COMPLETION_EPS = 1e-6


@functools.lru_cache(maxsize=256)
def _completion_operators(
    key: bytes,
) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray, FloatArray]:
    """The hidden-set-only parts of :class:`_Completion`, for ``hidden = frombuffer(key)``.

    Returns the hidden and visible indices, ``[F Bop; Wᵀ]`` ((n_H + n_V), M) and ``F C``
    (n_H, n_V), read-only (notation of :class:`_Completion`).
    """
    hidden = np.frombuffer(key, dtype=np.bool_)
    m, eps = hidden.size, _COMPLETION_EPS
    h_idx, v_idx = hidden.nonzero()[0], (~hidden).nonzero()[0]
    lap2 = _ring_operators(m)[2]
    q_h = lap2[h_idx] + eps * np.eye(m)[h_idx]  # (Q + εI)_H,: (n_H, M)
    chol = lapack.dpotrf(q_h[:, h_idx], lower=1)[0]  # Q_HH + εI: positive definite
    cent = np.eye(m)[v_idx] - 1.0 / v_idx.size  # rows of W = S_Vᵀ(I − 11ᵀ/n_V), transposed
    cent[:, h_idx] = 0.0
    bop_c = np.concatenate([q_h, -lap2[h_idx[:, None], v_idx]], axis=1)
    bop_c[:, v_idx] -= eps / v_idx.size  # Bop's −ε ȳ0_V term
    bop_c[:, m:] += eps / v_idx.size  # C = ε/n_V − Q_HV
    f_bc = lapack.dpotrs(chol, bop_c, lower=1)[0]
    ops = np.concatenate([f_bc[:, :m], cent])
    f_c = np.ascontiguousarray(f_bc[:, m:])
    for arr in (h_idx, v_idx, ops, f_c):
        arr.setflags(write=False)
    return h_idx, v_idx, ops, f_c


_Prepared = tuple[NDArray[np.intp], NDArray[np.intp], FloatArray, FloatArray, FloatArray]


class _Completion:
    """Place hidden nodes so that the ring keeps the template's local shape.

    Laplacian editing: with ``A`` the ring's cyclic second-difference operator and
    ``δ0 = A Y0`` the template's differential coordinates, rotated by the rigid motion
    ``(R, t)`` of the visible nodes (Kabsch), solve
    ``min ‖A Y − δ0 Rᵀ‖² + ε‖Y_H − (Y0_H Rᵀ + t)‖²`` over the hidden rows ``Y_H`` with
    the visible rows fixed.  A rigid motion of the template is reproduced exactly, and a
    mismatch at the boundary is spread smoothly (biharmonically) over the hidden arc
    instead of rescaling it.

    With ``Q = AᵀA``, ``F = (Q_HH + εI)⁻¹`` and ``t = ȳ_V − R ȳ0_V``, the normal equations
    give ``Y_H = F Bop Y0 Rᵀ + F C Y_V`` with ``Bop = (Q + εI)_H,: − (ε/n_V) 1 1_Vᵀ`` and
    ``C = ε/n_V − Q_HV``, and the Kabsch cross-covariance is ``(Wᵀ Y0)ᵀ Y_V`` with ``Wᵀ``
    the centring of the visible rows: the operators depend on the hidden set only
    (:func:`_completion_operators`, cached), ``F Bop Y0`` and ``Wᵀ Y0`` on the template
    too (kept per hidden set met in the registration).
    """

    def __init__(self, y0: FloatArray) -> None:
        self.y0 = y0
        # per hidden set: its indices, Wᵀ Y0 transposed, [F Bop Y0 | F C], [Rᵀ; Y_V]
        self.prepared: dict[bytes, _Prepared] = {}

    def __call__(self, y: FloatArray, hidden: BoolArray) -> None:
        """Overwrite the hidden rows of ``y`` (M, 3) in place."""
        key = hidden.tobytes()
        prep = self.prepared.get(key)
        if prep is None:
            h_idx, v_idx, ops, f_c = _completion_operators(key)
            kb_src = ops @ self.y0
            stack = np.empty((3 + v_idx.size, 3))
            stack[:3] = _EYE3
            rhs_op = np.concatenate([kb_src[: h_idx.size], f_c], axis=1)
            prep = self.prepared[key] = (h_idx, v_idx, kb_src[h_idx.size :].T, rhs_op, stack)
        h_idx, v_idx, src_t, rhs_op, stack = prep
        yv = y.take(v_idx, axis=0, out=stack[3:], mode="clip")  # unbuffered
        if v_idx.size >= 3:
            stack[:3] = _rotation(np.dot(src_t, yv)).T
        y[h_idx] = np.dot(rhs_op, stack)


def _rotation(h: FloatArray) -> FloatArray:
    """The rotation ``R`` maximising ``tr(R h)`` for ``h = Σ src_i dst_iᵀ`` (3, 3) (Kabsch)."""
    u, _, vt, info = lapack.dgesdd(h)  # numpy.linalg.svd's routine, without its overhead
    if info != 0:
        raise np.linalg.LinAlgError(f"SVD did not converge (gesdd info {info})")
    rot: FloatArray = np.dot(vt.T, u.T)
    (a, b, c), (d, e, f), (g, hh, i) = rot.tolist()
    if a * (e * i - f * hh) - b * (d * i - f * g) + c * (d * hh - e * g) < 0.0:
        rot = np.dot(vt.T * np.array([1.0, 1.0, -1.0]), u.T)  # a reflection: flip the last axis
    return rot


def _rigid_fit(
    y: FloatArray, use: NDArray[np.intp], y0: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Rigid motion ``(R, t)`` of the template ring onto the nodes ``y[use]``, point-to-curve.

    A Kabsch start and one Gauss–Newton (point-to-line ICP) step of the template's
    Catmull–Rom curve onto the nodes: only the distance *across* the curve counts, so the
    fit is of the ring's shape and does not inherit the nodes' slide along it (a GMM
    leaves that unobserved), while the shape (an ellipse's axes, say) fixes the rotation
    about the ring's axis.  A small damping keeps the least motion where the shape leaves
    a direction free (a circle's rotation about its axis).
    """
    pts = y[use]
    src = y0[use]
    cs = src.sum(axis=0) / use.size
    rot = _rotation(np.dot((src - cs).T, pts))
    trans = pts.sum(axis=0) / use.size - np.dot(rot, cs)
    curve = _curve(y0, 1)
    moved = np.dot(curve[0], rot.T) + trans
    j = _nearest(pts, moved)
    q = moved[j]  # (K, 3) closest curve samples
    tq = np.dot(_unit_rows(curve[1, j]), rot.T)
    # Gauss–Newton on Σ‖P_k (q_k − p_k)‖², P_k = I − t_k t_kᵀ the normal-plane projector:
    # rows B_k = P_k J_k with J_k = d(q_k)/d(ω, δ) = [−[q_k]×, I], so h = Σ BᵀB and,
    # P_k being a projector, g = Σ Bᵀ(q_k − p_k).
    kq = q.shape[0]
    bmat = np.empty((kq, 3, 6))
    proj = bmat[:, :, 3:]
    np.multiply(tq[:, :, None], tq[:, None, :], out=proj)
    np.subtract(_EYE3, proj, out=proj)
    np.matmul(proj, q[:, _SKEW_IDX] * _SKEW_SIGN, out=bmat[:, :, :3])  # P_k (−[q_k]×)
    rows = bmat.reshape(3 * kq, 6)
    h = np.dot(rows.T, rows)
    g = np.dot(rows.T, (q - pts).reshape(-1))
    diag = h.reshape(-1)[::7]  # a view: h is contiguous
    diag += 1e-6 * float(diag.sum()) + 1e-12
    _, step, info = lapack.dposv(h, -g)  # h is positive definite (damped)
    if info != 0:  # pragma: no cover
        raise np.linalg.LinAlgError(f"rigid fit: singular normal matrix (posv info {info})")
    d_rot = np.array(rotvec_rows(*step[:3].tolist()))
    return np.dot(d_rot, rot), np.dot(d_rot, trans) + step[3:]


_EYE3 = np.eye(3)
#: ``q[:, _SKEW_IDX] * _SKEW_SIGN`` is ``−[q]×`` (the negated cross-product matrix) per row.
_SKEW_IDX = np.array([[0, 2, 1], [2, 0, 0], [1, 0, 0]])
_SKEW_SIGN = np.array([[0.0, 1.0, -1.0], [-1.0, 0.0, 1.0], [1.0, -1.0, 0.0]])


def _rigid_completion(y: FloatArray, hidden: BoolArray, rigid: FloatArray) -> FloatArray:
    """Replace hidden nodes by the template's moved rigidly (``rigid``, (M, 3)).

    The rigid motion comes from :func:`_rigid_fit` on the visible nodes, so it does not
    inherit their tangential drift (a GMM compresses a chain of nodes into a partial
    cloud).  The visible border nodes' deformation (its part normal to the ring; the
    tangential part is GMM drift) is carried into each hidden run, blended linearly in
    index between the run's two visible neighbours.
    """
    m = y.shape[0]
    h_idx, v_idx = hidden.nonzero()[0], (~hidden).nonzero()[0]
    tang = _unit_rows(np.dot(_ring_operators(m)[1], rigid))
    off = y - rigid
    off -= np.einsum("ij,ij->i", off, tang)[:, None] * tang
    pos = np.searchsorted(v_idx, h_idx) - 1  # the last visible node before each hidden one
    left = v_idx[pos]  # pos −1 wraps to the last visible node, as the ring does
    right = v_idx[(pos + 1) % v_idx.size]
    dl = (h_idx - left) % m
    f = (dl / (dl + (right - h_idx) % m))[:, None]
    out = y.copy()
    out[h_idx] = rigid[h_idx] + (1.0 - f) * off[left] + f * off[right]
    return out


def _even_spacing(nodes: FloatArray, anchors: FloatArray | None = None) -> FloatArray:
    """Slide nodes along their Catmull–Rom interpolant to equal arc spacing.

    The phase (where node 0 goes) keeps the circular-mean arc position of ``anchors``
    projected onto the curve (default: of the nodes themselves), so the ring does not
    rotate along itself and node identity is preserved.
    """
    m = nodes.shape[0]
    step, dense = _curve(nodes, 0)
    seg = np.sqrt(np.einsum("ij,ij->i", step, step))
    cum = np.empty(seg.size + 1)
    cum[0] = 0.0
    np.cumsum(seg, out=cum[1:])
    total = float(cum[-1])
    if total <= 0.0:
        return nodes
    if anchors is None:
        s_old = cum[:-1:4]
    else:
        # the nearest curve sample, refined by projection on its segment j → j+1
        j = _nearest(anchors, dense)
        sj = seg[j]
        t_proj = np.einsum("ij,ij->i", anchors - dense[j], step[j]) / np.maximum(sj * sj, 1e-300)
        s_old = cum[j] + np.minimum(np.maximum(t_proj, -1.0), 1.0) * sj
    base = np.arange(m) * (total / m)
    # circular mean of the offsets s_old - base
    ang = (s_old - base) * (2.0 * np.pi / total)
    mean_dir = complex(np.exp(1j * ang).sum())
    off = math.atan2(mean_dir.imag, mean_dir.real) * total / (2.0 * np.pi)
    s_new = (base + off) % total
    idx = np.searchsorted(cum, s_new, side="right") - 1  # s_new in [0, total): idx >= 0
    np.minimum(idx, dense.shape[0] - 1, out=idx)
    ln = seg[idx]
    t = np.divide(s_new - cum[idx], ln, out=np.zeros(m), where=ln > 0.0)
    out: FloatArray = dense[idx] + t[:, None] * step[idx]
    return out


def _check_cloud(cloud: ArrayLike, n_nodes: int) -> FloatArray:
    x = check_array(cloud, "cloud", shape=(None, 3))
    if x.shape[0] == 0:
        raise ValueError("cloud is empty")
    if x.shape[0] < n_nodes:
        raise ValueError(
            f"cloud needs at least as many points as nodes ({n_nodes}), got {x.shape[0]}"
        )
    return x


# ------------------------------------------------------------------------ registration
def spr_register(
    cloud: ArrayLike,
    nodes: ArrayLike,
    config: SPRConfig | None = None,
    *,
    weights: ArrayLike | None = None,
    visibility: ArrayLike | None = None,
    anchors: ArrayLike | None = None,
    anchor_weight: float = 1.0,
) -> SPRResult:
    """Register an ordered keypoint ring to a point cloud by SPR EM (eq48, eq10).

    Parameters
    ----------
    cloud : array_like, shape (N, 3)
        Raw rim points ``P_t``, metres; finite, ``N >= M``.
    nodes : array_like, shape (M, 3)
        Initial keypoints (the template ``Y0``) in ring order, metres; ``M >= 3``.
    config : SPRConfig, optional
        EM parameters (defaults: ``SPRConfig()``).
    weights : array_like, shape (N,), optional
        Non-negative point weights (e.g. voxel counts); the EM treats point ``n`` as
        ``weights[n]`` coincident points.
    visibility : array_like of bool, shape (M,), optional
        Prior visibility of each node (e.g. :func:`soibag.perception.node_visibility`):
        False removes the node's data term, so it follows the ring's structure.
    anchors : array_like, shape (K, 3), optional
        Points the rim is known to pass through whether or not the camera sees them —
        the rim points the grippers hold, from the arms' poses — m, in the cloud's frame.
        Each is a point known to belong to the node of ``nodes`` nearest it (posterior 1,
        no outlier term) with a mass of ``anchor_weight`` times the mean node mass (the
        cloud's mass over ``M``), added to the M-step's data term; that node always has
        a data term.  So the rim at a gripper the camera does not see follows the
        gripper instead of the template's rigid motion.  ``σ²`` and the result's
        ``hidden``, ``n_points`` and ``visible_fraction`` describe the cloud alone.
        ``K`` may be 0.
    anchor_weight : float, optional
        Each anchor's weight in mean node masses, >= 0 (0: the anchors are ignored).

    Returns
    -------
    SPRResult
        ``nodes`` in the input's order and orientation.

    Raises
    ------
    ValueError
        Empty cloud, NaN/inf, fewer points than nodes, wrong shapes, negative or all-zero
        weights, non-finite anchors or a negative anchor weight, or a degenerate
        (zero-size) node ring.
    """
    t0 = time.perf_counter()
    cfg = SPRConfig() if config is None else config
    if not isinstance(cfg, SPRConfig):
        raise TypeError(f"config must be an SPRConfig, got {type(cfg).__name__}")
    y0 = check_ring(nodes, "nodes").copy()
    m = y0.shape[0]
    x = _check_cloud(cloud, m)
    wts = check_weights(weights, x.shape[0], nonzero=True)
    prior_vis = _check_visibility(visibility, m)
    anc, aw = _check_anchors(anchors, anchor_weight)
    warn_length_scale(np.ptp(x, axis=0), "the extent of cloud")
    warn_length_scale(np.ptp(y0, axis=0), "the extent of nodes")
    return _register(x, y0, cfg, wts, prior_vis, t0, anc, aw)


def _check_anchors(anchors: ArrayLike | None, weight: float) -> tuple[FloatArray | None, float]:
    """The anchors as a finite (K, 3) array (None when None) and their weight (>= 0)."""
    w = check_positive(weight, "anchor_weight", allow_zero=True)
    if anchors is None:
        return None, w
    return check_array(anchors, "anchors", shape=(None, 3)), w


def _anchor_terms(
    anchors: FloatArray | None, weight: float, y0s: FloatArray, centre: FloatArray, scale: float
) -> tuple[FloatArray, FloatArray, BoolArray] | None:
    """The anchors' M-step terms in normalised coordinates, or None without anchors.

    Each anchor belongs to the template node nearest it, with posterior 1 and mass
    ``weight``: returns that mass per node ``(M,)``, the mass-weighted anchor sum per
    node ``(M, 3)``, and which nodes have an anchor ``(M,)``.
    """
    if anchors is None or anchors.shape[0] == 0 or not weight > 0.0:
        return None
    a = (anchors - centre) / scale
    m = y0s.shape[0]
    idx = _nearest(a, y0s)
    p1: FloatArray = np.bincount(idx, minlength=m).astype(np.float64) * weight
    px = np.zeros((m, _D))
    np.add.at(px, idx, weight * a)
    return p1, px, p1 > 0.0


def _check_visibility(visibility: ArrayLike | None, m: int) -> BoolArray:
    """The visibility prior as a fresh (M,) bool array (all True when None)."""
    if visibility is None:
        return np.ones(m, dtype=bool)
    vis_arr = np.asarray(visibility)
    if vis_arr.shape != (m,):
        raise ValueError(f"visibility must have shape ({m},), got {vis_arr.shape}")
    if vis_arr.dtype != np.bool_:
        raise TypeError(f"visibility must be boolean, got {vis_arr.dtype}")
    out: BoolArray = vis_arr.copy()
    return out


def _register(
    x: FloatArray,
    y0: FloatArray,
    cfg: SPRConfig,
    wts: FloatArray | None,
    prior_vis: BoolArray,
    t0: float,
    anchors: FloatArray | None = None,
    anchor_weight: float = 1.0,
) -> SPRResult:
    """:func:`spr_register` on validated input (no argument is modified)."""
    m = y0.shape[0]
    # Normalise by the template ring: centroid and RMS radius.
    centre = y0.sum(axis=0) / m
    y0s = y0 - centre
    scale = float(np.sqrt(float(np.einsum("md,md->", y0s, y0s)) / m))
    if not scale > 0.0:
        raise ValueError("nodes are degenerate: all keypoints coincide")
    y0s /= scale
    if cfg.voxel is not None:
        x, cw = voxel_downsample(x, cfg.voxel, weights=wts, check=False)
    else:
        cw = np.ones(x.shape[0]) if wts is None else wts
    n_pts = x.shape[0]
    mass = float(cw.sum())
    edges = _edge_lengths(y0s)
    data_op, reg_op = _fixed_parts(y0s, edges, cfg)
    g = data_op[:, :m]
    ab = np.empty_like(data_op)  # the M-step's [A | B]
    complete: _Completion | None = None  # built when a node is first hidden

    # Augmented coordinates: one matmul gives the whole exponent -|x - y|²/(2σ²), and one
    # more gives P·X and P·1 together.  The M×N E-step runs in float32 (half the memory
    # traffic, twice the exp throughput); exponents are O(50) at most, so the posteriors
    # keep ~1e-5 accuracy.
    x_one = np.empty((n_pts, _D + 1))
    np.subtract(x, centre, out=x_one[:, :_D])
    x_one[:, :_D] /= scale
    x_one[:, _D] = 1.0
    xs = x_one[:, :_D]
    xx = np.einsum("nd,nd->n", xs, xs)
    x_aug = np.empty((_D + 2, n_pts), dtype=np.float32)
    x_aug[:_D] = xs.T
    x_aug[_D] = xx
    x_aug[_D + 1] = 1.0
    x_one32 = x_one.astype(np.float32)
    x_scaled = np.empty_like(x_one32)
    y_aug = np.empty((m, _D + 2), dtype=np.float32)
    near = np.empty((m, n_pts), dtype=np.float32)
    vis_w = np.ones((2, m), dtype=np.float32)  # [1; not hidden]
    cw32 = cw.astype(np.float32)
    motion = np.empty((2, m, _D))  # a step's node motion and the nodes' tangents
    prods = np.empty((3, m, _D))  # their products: motion², motion·tangent, tangent²
    central = _ring_operators(m)[1]

    if cfg.sigma2_init is not None:
        sigma2 = cfg.sigma2_init / scale**2
    else:
        tot = mass * float(np.einsum("md,md->", y0s, y0s)) + m * float(cw @ xx)
        tot -= 2.0 * float((cw @ xs) @ y0s.sum(axis=0))
        sigma2 = max(tot / (_D * m * mass), 1e-12)
    s2min = cfg.sigma2_min / scale**2
    sigma2 = max(sigma2, s2min)
    c_out = cfg.w / (1.0 - cfg.w) * m / mass
    edge = float(edges.sum()) / m
    vis_r2 = None if cfg.visibility_radius is None else (cfg.visibility_radius * edge) ** 2
    vis_min = np.float32(cfg.visibility_fraction * mass / m)
    prior_hidden = ~prior_vis
    held = _anchor_terms(anchors, anchor_weight * mass / m, y0s, centre, scale)

    y = y0s.copy()
    yy = np.einsum("md,md->m", y, y)  # |y_m|², kept from the σ² update
    hidden = prior_hidden
    seen_hidden = prior_hidden  # without the anchors' nodes made visible: reported
    converged = False
    it = 0
    n_p = 0.0
    for it in range(1, cfg.iterations + 1):
        # ---- E-step (dense M×N, clamped exponents) ----
        inv2s = 0.5 / sigma2
        np.multiply(y, 2.0 * inv2s, out=y_aug[:, :_D])
        y_aug[:, _D] = -inv2s
        np.multiply(yy, -inv2s, out=y_aug[:, _D + 1])
        e = np.dot(y_aug, x_aug)  # (M, N) exponents
        hidden = prior_hidden
        if vis_r2 is not None:
            # point mass within max(r, 2.5σ) of each node (exponent > −radius²/2σ²)
            np.greater(e, np.float32(-inv2s * max(vis_r2, 6.25 * sigma2)), out=near)
            hidden = hidden | (np.dot(near, cw32) < vis_min)
        seen_hidden = hidden
        if held is not None:
            hidden = hidden & ~held[2]  # an anchored node has data: its anchor
        n_hidden = int(np.count_nonzero(hidden))
        if n_hidden == m:
            logger.debug("spr_register: no node has data near it (iteration %d)", it)
            break
        np.maximum(e, np.float32(-_EXP_CLAMP), out=e)
        np.exp(e, out=e)  # unnormalised Gaussian responses
        # Hidden nodes keep competing for the points near them (so a node at the edge of
        # an occlusion is not pulled onto the visible side) but get no data term.
        # rows of `sums`: every node's response (the denominator) and the visible ones'
        np.logical_not(hidden, out=vis_w[1])
        sums = np.dot(vis_w, e)
        den = sums[0] + np.float64((2.0 * np.pi * sigma2) ** (_D / 2) * c_out)  # float64
        scale_n = cw / den
        pt1 = sums[1] * scale_n
        np.multiply(x_one32, scale_n[:, None], out=x_scaled)  # P = e·diag(scale_n)
        # P·[X 1] with the hidden nodes' rows zeroed (float32 products are exact in float64)
        pxo = np.multiply(np.dot(e, x_scaled), vis_w[1][:, None], dtype=np.float64)
        px = pxo[:, :_D]
        p1 = pxo[:, _D]
        n_p = float(p1.sum())
        if n_p <= 1e-12 * mass:
            logger.debug("spr_register: posterior mass vanished (iteration %d)", it)
            break
        # ---- M-step: (d(P1) G + μσ²(λI + τΦG)) W = PX − d(P1)Y0 − μσ²τ Φ Y0 ----
        # both regularisers carry μσ² and the same annealing factor: one scalar
        reg_scale = cfg.anneal ** (it - 1) * (n_p / m) * sigma2
        # an anchor is a point known to belong to its node (posterior 1): its mass joins
        # P1 and its position PX in the data term (not in σ², which is the cloud's)
        mass_m = p1 if held is None else p1 + held[0]
        np.multiply(data_op, mass_m[:, None], out=ab)
        ab += reg_scale * reg_op
        ab[:, m:] += px
        if held is not None:
            ab[:, m:] += held[1]
        y_new = np.dot(g, _solve(ab[:, :m], ab[:, m:]))
        y_new += y0s
        if n_hidden:
            # hidden nodes follow the local structure: least ||(I − L) Y||² over them with
            # the visible nodes fixed (a rigid motion of the template is reproduced)
            if complete is None:
                complete = _Completion(y0s)
            complete(y_new, hidden)
        # ---- σ² update ----
        s2 = float(np.dot(pt1, xx)) - 2.0 * float(np.vdot(px, y_new))
        yy = np.einsum("md,md->m", y_new, y_new)
        s2 += float(np.dot(p1, yy))
        sigma2 = max(s2 / (_D * n_p), s2min)
        # scale-free test on the motion across the ring: the slide along it is not
        # observable (and is reset by the even-spacing projection);
        # |dy|² − (dy·t)²/|t|² is the squared motion normal to the tangent t
        np.subtract(y_new, y, out=motion[0])
        np.matmul(central, y_new, out=motion[1])
        np.multiply(motion[0], motion, out=prods[:2])
        np.multiply(motion[1], motion[1], out=prods[2])
        dd, dt, tt = prods.sum(axis=2)
        np.maximum(tt, 1e-24, out=tt)
        dt *= dt
        dt /= tt
        dd -= dt
        step = math.sqrt(max(dd.max().item(), 0.0))
        y = y_new
        if step < cfg.tol:
            converged = True
            break
        if time.perf_counter() - t0 > cfg.max_time:
            logger.debug("spr_register: time budget reached after %d iterations", it)
            break

    if not math.isfinite(float(y.sum())):  # defensive: never hand back NaN (or inf)
        logger.warning("spr_register: non-finite nodes, returning the template")
        y = y0s
        converged = False
    cloud_y = None
    anchored_unseen = held is not None and bool(np.any(seen_hidden & held[2]))
    if anchored_unseen and np.count_nonzero(seen_hidden) <= m - 3:
        # where the cloud alone puts the nodes it does not see: the template moved
        # rigidly onto the nodes it does (the anchors assume the grasp holds; this is
        # the camera's own word on it)
        r2, t2 = _rigid_fit(y, (~seen_hidden).nonzero()[0], y0s)
        cloud_y = _rigid_completion(y, seen_hidden, np.dot(y0s, r2.T) + t2)
    if cfg.even_spacing:
        if np.count_nonzero(hidden) <= m - 3:
            rot, trans = _rigid_fit(y, (~hidden).nonzero()[0], y0s)
            # the template's nodes, moved rigidly, fix where node 0 goes (identity)
            rigid = np.dot(y0s, rot.T) + trans
            if hidden.any():
                y = _rigid_completion(y, hidden, rigid)
            y = _even_spacing(y, anchors=rigid)
        else:
            y = _even_spacing(y)
    out = y * scale + centre
    return SPRResult(
        nodes=out,
        cloud_nodes=out.copy() if cloud_y is None else cloud_y * scale + centre,
        sigma2=float(sigma2 * scale**2),
        iterations=it,
        converged=converged,
        time_s=time.perf_counter() - t0,
        hidden=seen_hidden.copy(),
        inlier_fraction=min(1.0, n_p / mass) if mass > 0.0 else 0.0,
        n_points=n_pts,
        spacing_cv=spacing_cv(out, check=False),
        visible_fraction=_visible_fraction(out, x, cw, VISIBLE_RADIUS, VISIBLE_RESOLUTION),
    )


# ---------------------------------------------------------------------------- init_ring
def init_ring(cloud: ArrayLike, n_nodes: int) -> FloatArray:
    """An ordered, evenly spaced keypoint ring from a first rim cloud.

    The rim plane is fitted (total least squares, normal acute with +z), the points are
    binned by polar angle about a robust centre in that plane, each bin contributes the
    coordinate-wise median of its points, and the resulting polygon is resampled to
    ``n_nodes`` points equally spaced in arc length (:func:`soibag.frames.resample_ring`).
    Two passes discard points far from the first polygon (outliers).  Node 0 lies near the
    plane's x axis (the world x axis projected onto it) and the nodes run
    counter-clockwise about +z.

    Parameters
    ----------
    cloud : array_like, shape (N, 3)
        Rim points, metres; finite, ``N >= n_nodes``.
    n_nodes : int
        Number of keypoints, at least 3.

    Returns
    -------
    ndarray, shape (n_nodes, 3)
        Metres.

    Raises
    ------
    ValueError
        Bad shape, NaN/inf, too few points, or points spanning no plane / no ring.
    """
    n_nodes = check_int(n_nodes, "n_nodes", minimum=3)
    x = _check_cloud(cloud, n_nodes)
    warn_length_scale(np.ptp(x, axis=0), "the extent of cloud")
    keep = np.ones(x.shape[0], dtype=bool)
    n_bins = int(min(max(2 * n_nodes, 24), 360))
    ring = None
    for _ in range(3):
        pts = x[keep]
        if pts.shape[0] < max(n_nodes, 3):
            raise ValueError("cloud has too few consistent points to form a ring")
        try:
            frame = plane_frame(pts, up=(0.0, 0.0, 1.0))
        except ValueError as exc:
            raise ValueError(f"cloud spans no plane: {exc}") from None
        local = frame.from_world(pts)
        if ring is None:
            centre_xy = np.median(local[:, :2], axis=0)
        else:
            centre_xy = frame.from_world(ring)[:, :2].mean(axis=0)
        ang = np.arctan2(local[:, 1] - centre_xy[1], local[:, 0] - centre_xy[0]) % (2 * np.pi)
        b = np.minimum((ang * (n_bins / (2 * np.pi))).astype(np.int64), n_bins - 1)
        order = np.argsort(b, kind="stable")
        bs = b[order]
        starts = np.flatnonzero(np.concatenate([[True], bs[1:] != bs[:-1]]))
        ends = np.append(starts[1:], bs.size)
        verts = []
        min_count = max(2, int(0.1 * pts.shape[0] / n_bins))
        for s, e in zip(starts, ends, strict=True):
            if e - s >= min_count:
                verts.append(np.median(local[order[s:e]], axis=0))
        if len(verts) < 3:
            raise ValueError("cloud does not surround a centre: cannot order it as a ring")
        poly = frame.to_world(np.asarray(verts))
        ring = resample_ring(poly, max(n_bins, n_nodes))
        # drop points far from the polygon for the next pass
        dmin = np.min(_sqdist(x, ring), axis=1)
        d = np.sqrt(dmin)
        thr = max(3.0 * float(np.median(d)), 1e-6)
        keep = d <= thr
    if ring is None:  # pragma: no cover - the loop always sets it
        raise ValueError("cloud could not be ordered as a ring")
    out = resample_ring(ring, n_nodes)
    if spacing_cv(out, check=False) > 1.0 or not np.all(np.isfinite(out)):
        raise ValueError("cloud could not be ordered as a ring")
    return out


# --------------------------------------------------------------- visibility, completion
#: A cloud point within this distance of a ring counts as seeing it, m
#: (:func:`visible_fraction`): about four times the rendered rim's radius plus depth noise,
#: and well inside the spacing of the rim's two sides.
VISIBLE_RADIUS = 0.02
#: Length of the pieces :func:`visible_fraction` cuts a ring into, m.
VISIBLE_RESOLUTION = 0.01
#: A piece is seen when it holds at least this share of the point weight of the piece the
#: median point falls in (:func:`visible_fraction`).
VISIBLE_MIN_SHARE = 0.25
#: Least visible fraction of the rim a frame must show to start tracking from it
#: (:func:`complete_ring`, :class:`SPRTracker` with a known perimeter).
START_MIN_VISIBLE = 0.35
#: Largest RMS distance of the rim points from the completed rim to start from them, m.
START_MAX_RESIDUAL = 0.01
#: Least share of the rim points within ``3·ARC_FIT_SCALE`` of the completed rim.
START_MIN_INLIERS = 0.5
#: Largest statistical uncertainty of the completed rim (:class:`ArcFit`) to start, m.
START_MAX_UNCERTAINTY = 0.01


def _visible_fraction(
    ring: FloatArray,
    pts: FloatArray,
    wts: FloatArray | None,
    radius: float,
    resolution: float,
) -> float:
    """:func:`visible_fraction` on trusted arrays (any number of points, 0 included)."""
    if pts.shape[0] == 0 or ring.shape[0] < 2:
        return 0.0
    length = float(_edge_lengths(ring).sum())
    if not length > 0.0:
        return 0.0
    k = max(3, math.ceil(length / resolution))
    samples = resample_ring(ring, k, check=False)
    mass = np.zeros(k)
    r2 = radius * radius
    for s0 in range(0, pts.shape[0], 8192):  # (chunk, k) blocks
        blk = pts[s0 : s0 + 8192]
        j = _nearest(blk, samples)
        diff = blk - samples[j]
        near = np.einsum("ij,ij->i", diff, diff) <= r2
        w = None if wts is None else wts[s0 : s0 + 8192][near]
        mass += np.bincount(j[near], weights=w, minlength=k)
    filled = np.sort(mass[mass > 0.0])
    if filled.size == 0:
        return 0.0
    # the typical piece: the one the median point falls in (a weighted median, which
    # clutter, scattered thinly over many pieces, hardly moves); a piece is seen with a
    # share of that, so a stray point near a hidden arc does not make it seen
    cum = np.cumsum(filled)
    typical = float(filled[min(int(np.searchsorted(cum, 0.5 * cum[-1])), filled.size - 1)])
    return float(np.count_nonzero(mass >= VISIBLE_MIN_SHARE * typical)) / k


def visible_fraction(
    ring: ArrayLike,
    cloud: ArrayLike,
    *,
    weights: ArrayLike | None = None,
    radius: float = VISIBLE_RADIUS,
    resolution: float = VISIBLE_RESOLUTION,
) -> float:
    """Share of a closed ring's length that a cloud shows.

    The ring (a closed polyline) is cut into ``K = max(3, ⌈L / resolution⌉)`` pieces of
    equal length, each represented by its point of :func:`soibag.frames.resample_ring`.
    Each cloud point within ``radius`` of its nearest such point adds its weight to that
    piece, and a piece is *seen* when it holds at least :data:`VISIBLE_MIN_SHARE` (1/4)
    of what the typical piece holds (the piece the median point falls in: a weighted
    median, which clutter scattered thinly over many pieces hardly moves) — so a stray
    point of clutter near a hidden arc does not make it seen.  The answer is the seen
    pieces over ``K``.  Each end of a hidden arc is off by about one piece
    (``resolution``); points farther than ``radius`` see nothing; an empty cloud sees 0.

    Parameters
    ----------
    ring : array_like, shape (n, 3)
        The ring, in order, metres; at least 3 points.
    cloud : array_like, shape (N, 3)
        Points, metres (``N`` may be 0).
    weights : array_like, shape (N,), optional
        Non-negative point weights (e.g. voxel counts; default 1 each).
    radius : float, optional
        Distance within which a point sees the ring, metres (:data:`VISIBLE_RADIUS`).
    resolution : float, optional
        Length of the pieces, metres (:data:`VISIBLE_RESOLUTION`).

    Returns
    -------
    float
        In ``[0, 1]``.

    Raises
    ------
    ValueError
        NaN/inf or wrong shapes, fewer than 3 ring points, non-positive ``radius`` or
        ``resolution``.
    """
    r = check_ring(ring, "ring")
    x = check_array(cloud, "cloud", shape=(None, 3))
    wts = check_weights(weights, x.shape[0])
    radius = check_positive(radius, "radius")
    return _visible_fraction(r, x, wts, radius, check_positive(resolution, "resolution"))


@dataclass(frozen=True, eq=False, repr=False)
class RingCompletion:
    """A first rim from a partly hidden view and the known perimeter (:func:`complete_ring`).

    Attributes
    ----------
    ring : ndarray, shape (n_nodes, 3)
        The completed ring: the fitted curve sampled at ``n_nodes`` points equally spaced
        in arc length, node 0 near the plane's x axis, counter-clockwise about +z (the
        conventions of :func:`init_ring`), metres.  Computed even when ``ok`` is False.
    fit : ArcFit
        The fitted closed curve of length ``ω`` (:func:`soibag.stable_projection.
        fit_ellipse_arcs`).
    model : str
        ``"ellipse"`` (planar) or ``"saddle"``.
    visible_fraction : float
        Share of the completed rim's length that the cloud shows (:func:`visible_fraction`
        with the given ``radius``).
    residual : float
        RMS distance of the inlier points from the completed rim, metres (``fit.residual``).
    ok : bool
        The view is good enough to start from: ``visible_fraction``, the residual, the
        inlier share and the fit's uncertainty within their limits.
    reason : str
        Why not (empty when ``ok``), naming the view: "the frame shows 31 % of the rim
        ...".
    time_s : float
        Wall-clock time, seconds.
    """

    ring: FloatArray
    fit: ArcFit
    model: str
    visible_fraction: float
    residual: float
    ok: bool
    reason: str
    time_s: float

    __repr__ = summary_repr


def _view_verdict(
    fit: ArcFit,
    vis: float,
    perimeter: float,
    limits: tuple[float, float, float, float],
    where: str,
) -> str:
    """Why a view is too poor to start from ('' when it is not); ``where`` names it."""
    min_visible, max_residual, min_inliers, max_uncertainty = limits
    # the fit first: on a curve that does not fit, the share in view means nothing
    if fit.residual > max_residual or fit.inlier_fraction < min_inliers:
        return (
            f"{where} does not show a rim of perimeter {perimeter:.4g} m: its rim points lie "
            f"{fit.residual * 1e3:.1f} mm (RMS) from the best closed curve of that length "
            f"(at most {max_residual * 1e3:.0f} mm), {fit.inlier_fraction:.0%} of them "
            f"within {3.0 * ARC_FIT_SCALE * 1e3:.0f} mm of it (at least {min_inliers:.0%}): "
            "check the perimeter, and for clutter of the rim's colour in view"
        )
    if vis < min_visible:
        return (
            f"{where} shows {vis:.0%} of the rim (at least {min_visible:.0%} is needed to "
            "start); the rest is hidden from this camera, by the object above the rim, the "
            "grippers or the edge of the image: view it from elsewhere, or open the bag wider"
        )
    if not fit.uncertainty <= max_uncertainty:
        return (
            f"{where} does not determine the rim: the {vis:.0%} of it in view admits "
            f"closed curves of perimeter {perimeter:.4g} m {fit.uncertainty * 1e3:.0f} mm "
            f"apart (1 sigma; more than {max_uncertainty * 1e3:.0f} mm); the rest is "
            "hidden from this camera"
        )
    return ""


def _complete(
    x: FloatArray,
    wts: FloatArray | None,
    n_nodes: int,
    perimeter: float,
    model: str,
    limits: tuple[float, float, float, float],
    radius: float,
    where: str,
) -> RingCompletion:
    """:func:`complete_ring` on validated input; ``where`` names the view in ``reason``."""
    t0 = time.perf_counter()
    try:
        plane_frame(x, up=(0.0, 0.0, 1.0))
    except ValueError as exc:
        raise ValueError(f"cloud spans no plane: {exc}") from None
    xv, cw = voxel_downsample(x, _COMPLETION_VOXEL, weights=wts, check=False)
    keep = cw > 0.0
    xv, cw = xv[keep], cw[keep]
    if xv.shape[0] < 5:
        raise ValueError(
            f"cloud has {xv.shape[0]} distinct points (5 mm apart), the completion needs 5"
        )
    fit = fit_ellipse_arcs(xv, perimeter, weights=cw, model=model)
    ell = fit.ellipse
    # the conventions of init_ring: node 0 on the ray from the centre along the plane's x
    # axis (plane_frame's rule), counter-clockwise about the normal acute with +z
    frame = plane_frame(ell.points(16), up=(0.0, 0.0, 1.0))
    axis = frame.rotation[:, 0]
    theta0 = math.atan2(float(axis @ ell.v) / ell.b, float(axis @ ell.u) / ell.a)
    reverse = float(ell.normal @ frame.rotation[:, 2]) < 0.0
    ring = fit.equal_arc_points(n_nodes, theta0=theta0, reverse=reverse)
    dense = fit.equal_arc_points(
        max(3, math.ceil(perimeter / VISIBLE_RESOLUTION)), theta0=theta0, reverse=reverse
    )
    vis = _visible_fraction(dense, xv, cw, radius, VISIBLE_RESOLUTION)
    why = _view_verdict(fit, vis, perimeter, limits, where)
    if why:
        logger.info("complete_ring: %s", why)
    return RingCompletion(
        ring=ring,
        fit=fit,
        model=fit.model,
        visible_fraction=vis,
        residual=fit.residual,
        ok=not why,
        reason=why,
        time_s=time.perf_counter() - t0,
    )


#: Voxel edge, m, of the cloud that :func:`complete_ring` fits.
_COMPLETION_VOXEL = 0.005


def complete_ring(
    cloud: ArrayLike,
    n_nodes: int,
    perimeter: float,
    *,
    weights: ArrayLike | None = None,
    model: str = "auto",
    min_visible: float = START_MIN_VISIBLE,
    max_residual: float = START_MAX_RESIDUAL,
    min_inliers: float = START_MIN_INLIERS,
    max_uncertainty: float = START_MAX_UNCERTAINTY,
    radius: float = VISIBLE_RADIUS,
) -> RingCompletion:
    """An ordered keypoint ring from a partly hidden rim cloud and the rim's known length.

    When the object above the rim hides part of it from a top-down camera, the visible
    arcs alone (:func:`init_ring`) make a ring that cuts across the hidden arc — too
    short, and too short for the planner's perimeter check.  Here the rim's perimeter
    ``ω`` and its topology (one closed loop) complete it: a closed curve of length ``ω``
    is fitted to the visible points by the one-sided Chamfer distance points→curve
    (:func:`soibag.stable_projection.fit_ellipse_arcs`: the seen arcs must lie on it, it
    may run anywhere nothing is seen), from the visible points' own ellipse fit, and is
    sampled at ``n_nodes`` points equally spaced in arc length in the node order of
    :func:`init_ring` (node 0 on the ray from the centre along the plane's x axis — the
    world x axis projected onto it, :func:`soibag.frames.plane_frame` — and the nodes
    counter-clockwise about +z).  SPR then refines it (:class:`SPRTracker` does both).

    The curve is the planar ellipse of eq34 or that ellipse bent by a saddle
    (``model``): a rim hanging from two grasps at a hard start is a saddle whose
    top-down outline is 10-25 % shorter than ``ω``, which no planar ellipse of length
    ``ω`` fits (its residual is 1-1.5 cm against 4-6 mm for the saddle).  ``"auto"``
    fits both and takes the saddle when it lowers the residual below
    :data:`soibag.stable_projection.SADDLE_GAIN` times the ellipse's; the saddle alone
    would add freedom a planar rim does not need.

    Parameters
    ----------
    cloud : array_like, shape (N, 3)
        Rim points, metres; finite, ``N >= n_nodes``, not collinear.  They are reduced to
        5 mm voxel centroids (count-weighted) for the fit.
    n_nodes : int
        Number of keypoints, at least 3.
    perimeter : float
        The rim's length ``ω``, metres, positive.
    weights : array_like, shape (N,), optional
        Non-negative point weights, not all zero.
    model : {"auto", "ellipse", "saddle"}, optional
        The completing curve (see above).
    min_visible : float, optional
        Least :attr:`RingCompletion.visible_fraction` for ``ok`` (default
        :data:`START_MIN_VISIBLE`, 35 %).
    max_residual : float, optional
        Largest fit residual for ``ok``, metres (:data:`START_MAX_RESIDUAL`, 1 cm).
    min_inliers : float, optional
        Least share of the points within 3 cm of the curve (:data:`START_MIN_INLIERS`).
    max_uncertainty : float, optional
        Largest statistical uncertainty of the curve (:class:`ArcFit`), metres
        (:data:`START_MAX_UNCERTAINTY`, 1 cm).
    radius : float, optional
        Distance within which a point sees the rim (:func:`visible_fraction`), metres.

    Returns
    -------
    RingCompletion
        Its ``ok`` and ``reason`` say whether the view is good enough to start from; a
        poor view is a result, not an error.

    Raises
    ------
    ValueError
        Bad shapes, NaN/inf, fewer points than nodes or fewer than 5 distinct ones,
        collinear points (the argument is named), a non-positive ``perimeter`` or
        ``radius``, a limit out of range, or an unknown ``model``.
    """
    n_nodes = check_int(n_nodes, "n_nodes", minimum=3)
    x = _check_cloud(cloud, n_nodes)
    omega = check_positive(perimeter, "perimeter")
    warn_length_scale(omega, "perimeter")
    warn_length_scale(np.ptp(x, axis=0), "the extent of cloud")
    wts = check_weights(weights, x.shape[0], nonzero=True)
    if model not in ("auto", "ellipse", "saddle"):
        raise ValueError(f"model must be 'auto', 'ellipse' or 'saddle', got {model!r}")
    limits = (
        check_unit_interval(min_visible, "min_visible"),
        check_positive(max_residual, "max_residual"),
        check_unit_interval(min_inliers, "min_inliers"),
        check_positive(max_uncertainty, "max_uncertainty"),
    )
    radius = check_positive(radius, "radius")
    return _complete(x, wts, n_nodes, omega, model, limits, radius, "the frame")


# ------------------------------------------------------------------------------ tracker
class SPRTracker:
    """Frame-to-frame SOI tracker: warm-started SPR with loss detection and recovery.

    Parameters
    ----------
    n_nodes : int
        Number of keypoints ``n_x`` (at least 3).
    config : SPRConfig, optional
        Registration parameters; its ``sigma2_init`` is replaced by ``motion**2`` on warm
        starts (σ² restarted from the expected inter-frame motion).
    motion : float
        Expected inter-frame motion of the rim, metres.
    min_visible : float
        Fraction of nodes that must have data near them; below it the frame is lost.
    max_sigma : float
        A registration whose final ``sqrt(σ²)`` exceeds this (metres) is lost.
    initial : array_like, shape (n_nodes, 3), optional
        A known first estimate (otherwise the first cloud is passed to
        :func:`complete_ring` with a known perimeter, to :func:`init_ring` without).
    perimeter : float, optional
        The rim's known length, metres.  The first ring (and a reinitialised one) is then
        completed from the visible arcs (:func:`complete_ring`) before SPR refines it,
        and a frame whose view is too poor to start from is lost with a reason that names
        the view ("the first frame shows 31 % of the rim; ...").  A (re)initialised ring
        must be within 0.7–1.4 times it (without it: times the previous estimate's
        length), so a partial arc or clutter does not replace the estimate.
    min_view : float
        With a perimeter: the least share of the rim a frame must show to (re)start from
        it (``min_visible`` of :func:`complete_ring`; default :data:`START_MIN_VISIBLE`).

    Attributes
    ----------
    completion : RingCompletion or None
        The last :func:`complete_ring` the tracker ran (first frame or reinitialisation
        with a known perimeter), accepted or refused; None before any.

    Notes
    -----
    Node identity and orientation are kept across frames: each update starts from the
    previous nodes; after a reinitialisation the new ring is cyclically shifted (and, if
    need be, reversed) to best match the previous estimate (:func:`soibag.frames.align_ring`).
    A frame with no usable rim points is reported ``lost`` with the last estimate; before
    any estimate exists such a result carries an empty ``(0, 3)`` node array.
    """

    def __init__(
        self,
        n_nodes: int,
        config: SPRConfig | None = None,
        *,
        motion: float = 0.01,
        min_visible: float = 0.3,
        max_sigma: float = 0.02,
        initial: ArrayLike | None = None,
        perimeter: float | None = None,
        min_view: float = START_MIN_VISIBLE,
    ) -> None:
        self.n_nodes = check_int(n_nodes, "n_nodes", minimum=3)
        self.perimeter = None if perimeter is None else check_positive(perimeter, "perimeter")
        if self.perimeter is not None:
            warn_length_scale(self.perimeter, "perimeter")
        cfg = SPRConfig() if config is None else config
        if not isinstance(cfg, SPRConfig):
            raise TypeError(f"config must be an SPRConfig, got {type(cfg).__name__}")
        self.config = cfg
        self.motion = check_positive(motion, "motion")
        self.min_visible = check_unit_interval(min_visible, "min_visible")
        self.max_sigma = check_positive(max_sigma, "max_sigma")
        self.min_view = check_unit_interval(min_view, "min_view")
        self.completion: RingCompletion | None = None
        self._warm = dataclasses.replace(cfg, sigma2_init=self.motion**2)
        self._nodes: FloatArray | None = None
        self._sigma2 = float(self.motion**2)
        self.n_lost = 0
        self.n_reinitialised = 0
        if initial is not None:
            self._nodes = check_ring(initial, "initial", n=self.n_nodes).copy()

    @property
    def nodes(self) -> FloatArray | None:
        """The current estimate, shape (n_nodes, 3), metres; ``None`` before the first."""
        return None if self._nodes is None else self._nodes.copy()

    def reset(self) -> None:
        """Forget the estimate (the next update reinitialises)."""
        self._nodes = None

    def set_estimate(self, nodes: ArrayLike) -> None:
        """Replace the current estimate: the next update warm-starts from ``nodes``.

        For an estimate the caller knows better than the tracker's own — the nodes moved
        into a corrected world frame, or the cloud's own ring
        (:attr:`SPRResult.cloud_nodes`) once an anchor is withdrawn.

        Parameters
        ----------
        nodes : array_like, shape (n_nodes, 3)
            The ring, in the tracker's node order, metres.

        Raises
        ------
        ValueError
            Not a finite ring of ``n_nodes`` keypoints.
        """
        self._nodes = check_ring(nodes, "nodes", n=self.n_nodes).copy()

    def _lost(
        self,
        t0: float,
        reason: str,
        x: FloatArray,
        *,
        iterations: int = 0,
        visible: float | None = None,
    ) -> SPRResult:
        self.n_lost += 1
        logger.info("SPRTracker: frame lost: %s", reason)
        nodes = np.zeros((0, 3)) if self._nodes is None else self._nodes.copy()
        if visible is None:  # the last estimate's share in this cloud (0 without one)
            visible = _visible_fraction(nodes, x, None, VISIBLE_RADIUS, VISIBLE_RESOLUTION)
        return SPRResult(
            nodes=nodes,
            sigma2=self._sigma2,
            iterations=iterations,
            converged=False,
            time_s=time.perf_counter() - t0,
            hidden=np.ones(nodes.shape[0], dtype=bool),
            inlier_fraction=0.0,
            n_points=0,
            spacing_cv=spacing_cv(nodes, check=False) if nodes.shape[0] else 0.0,
            visible_fraction=visible,
            cloud_nodes=nodes.copy(),
            lost=True,
            reason=reason,
        )

    def _failure(self, res: SPRResult) -> str:
        """Why ``res`` is not a usable estimate ('' when it is)."""
        if not bool(np.all(np.isfinite(res.nodes))):
            return "the registration produced non-finite nodes"
        sigma = float(np.sqrt(res.sigma2))
        if sigma > self.max_sigma:
            return (
                f"sigma blow-up: the fit's sqrt(sigma2) = {sigma * 1e3:.3g} mm exceeds "
                f"max_sigma = {self.max_sigma * 1e3:.3g} mm (the cloud does not look like "
                "the rim: clutter, a jump larger than the tracker's motion, or wrong units)"
            )
        vis = 1.0 - float(np.count_nonzero(res.hidden)) / self.n_nodes
        if vis < self.min_visible:
            return (
                f"too few nodes have data near them: {vis:.0%} < min_visible = "
                f"{self.min_visible:.0%} (the rim is occluded, out of view, or moved farther "
                "than the tracker follows in one frame)"
            )
        return ""

    def _reinitialise(
        self,
        x: FloatArray,
        weights: FloatArray | None,
        anchors: FloatArray | None = None,
        anchor_weight: float = 1.0,
    ) -> tuple[SPRResult | None, str, float | None]:
        """A new estimate from ``x`` alone, or None, why and (for a view refused by
        :func:`complete_ring`) the share of the rim it shows."""
        try:
            if self.perimeter is None:
                ring = init_ring(x, self.n_nodes)
            else:
                where = "the first frame" if self._nodes is None else "this frame"
                limits = (self.min_view, START_MAX_RESIDUAL, START_MIN_INLIERS,
                          START_MAX_UNCERTAINTY)  # fmt: skip
                comp = _complete(x, weights, self.n_nodes, self.perimeter, "auto", limits,
                                 VISIBLE_RADIUS, where)  # fmt: skip
                self.completion = comp
                if not comp.ok:
                    return None, comp.reason, comp.visible_fraction
                ring = comp.ring
        except ValueError as exc:
            logger.debug("SPRTracker: reinitialisation failed: %s", exc)
            return None, f"no ring could be built from the cloud ({exc})", None
        if self._nodes is not None:
            ring = align_ring(ring, self._nodes)
        res = spr_register(x, ring, self.config, weights=weights, anchors=anchors,
                           anchor_weight=anchor_weight)  # fmt: skip
        why = self._failure(res)
        if why:
            return None, why, None
        ref = self.perimeter
        if ref is None and self._nodes is not None:
            ref = float(_edge_lengths(self._nodes).sum())
        if ref is not None:
            # a rim does not change its length: a ring built from a partial arc or from
            # clutter is rejected rather than replacing a good estimate
            ratio = float(_edge_lengths(res.nodes).sum()) / ref
            if not 0.7 <= ratio <= 1.4:
                logger.debug("SPRTracker: reinitialised ring has %.2f x the length", ratio)
                return (
                    None,
                    (
                        f"the ring built from the cloud is {ratio:.2f} x the rim's length "
                        "(outside 0.7-1.4: a partial arc or clutter)"
                    ),
                    None,
                )
        return dataclasses.replace(res, reinitialised=True), "", None

    def update(
        self,
        cloud: ArrayLike,
        *,
        weights: ArrayLike | None = None,
        visibility: ArrayLike | None = None,
        anchors: ArrayLike | None = None,
        anchor_weight: float = 1.0,
    ) -> SPRResult:
        """Track the rim in one new cloud.

        Parameters
        ----------
        cloud : array_like, shape (N, 3)
            This frame's rim points, metres (``N`` may be 0: the rim is not visible).
        weights : array_like, shape (N,), optional
            Point weights, as in :func:`spr_register`.
        visibility : array_like of bool, shape (n_nodes,), optional
            Visibility prior of the current nodes.
        anchors : array_like, shape (K, 3), optional
            Points the rim is known to pass through (the held rim points, from the arms'
            poses), m: :func:`spr_register`'s ``anchors``, in the registration of a
            tracked frame and of a reinitialised ring (not in building that ring).
        anchor_weight : float, optional
            Each anchor's weight in mean node masses, >= 0.

        Returns
        -------
        SPRResult
            With ``lost`` / ``reinitialised`` flags; ``time_s`` covers the whole update.
            A lost frame keeps the last estimate (never NaN) and says why in ``reason``.

        Raises
        ------
        ValueError
            A cloud with NaN/inf or of the wrong shape, anchors not finite of shape
            (K, 3), or a negative anchor weight (bad input, not a lost frame).
        """
        t0 = time.perf_counter()
        x = check_array(cloud, "cloud", shape=(None, 3))
        wts = check_weights(weights, x.shape[0])
        anc, aw = _check_anchors(anchors, anchor_weight)
        if x.shape[0] < self.n_nodes:
            return self._lost(
                t0,
                f"too few points: the cloud has {x.shape[0]}, the tracker needs at least "
                f"n_nodes = {self.n_nodes} (the rim is out of view, or the segmentation "
                "or the depth range rejects it)",
                x,
            )
        if wts is not None and float(wts.sum()) <= 0.0:
            return self._lost(t0, "the point weights sum to zero", x)
        res: SPRResult | None = None
        why = ""
        view: float | None = None
        if self._nodes is not None:
            # the cloud and weights are validated above, the nodes are our own estimate
            prior_vis = _check_visibility(visibility, self.n_nodes)
            res = _register(x, self._nodes, self._warm, wts, prior_vis, time.perf_counter(),
                            anc, aw)  # fmt: skip
            track_why = self._failure(res)
            if track_why:
                logger.info("SPRTracker: tracking lost (%s), reinitialising", track_why)
                res, why, view = self._reinitialise(x, wts, anc, aw)
                why = f"{track_why}; reinitialisation failed too: {why}"
        else:
            res, why, view = self._reinitialise(x, wts, anc, aw)
            if view is None:  # a refused view says so itself ("the first frame shows ...")
                why = f"the first estimate could not be built: {why}"
        if res is None:
            # lost frames only: a cloud in millimetres blows sigma up, and says so here
            warn_length_scale(np.ptp(x, axis=0), "the extent of cloud")
            return self._lost(t0, why, x, visible=view)
        if res.reinitialised:
            self.n_reinitialised += 1
        self._nodes = res.nodes.copy()
        self._sigma2 = res.sigma2
        return dataclasses.replace(res, time_s=time.perf_counter() - t0)
