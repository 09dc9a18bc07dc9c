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

**Spacing and identity.**  Nodes are finally redistributed evenly in arc length along
their smooth (Catmull–Rom) interpolant — the equidistant keypoints the paper relies on —
with the phase (where node 0 goes) taken from a point-to-line rigid fit of the template
ring onto the result, so node identity follows the ring's rigid motion, including its
rotation about its own axis when the ring is not circular.

:class:`SPRTracker` runs this every frame, warm-started from the previous estimate, keeps
node identity and orientation, and reinitialises (flagged) when tracking is lost.

**Engines** (``SPRConfig.engine``, :mod:`soibag.accel`).  At the sizes of a tracked rim
(32–40 nodes, a few hundred voxel centroids) the time goes to the ~1 µs of each of the
hundreds of small numpy calls per registration, not to arithmetic.  ``"numba"`` runs the
same algorithm with its small dense pieces as compiled loops: the fixed parts (kernel
``G``, LLE weights, ``λI + τΦG``), each iteration's M-step (the ``M × M`` solve, the
hidden-node Laplacian completion and its Kabsch fit, σ², the stopping step) and the final
rigid fit, rigid completion and even spacing.  The E-step — float32 BLAS products and
exponentials — is the *same numpy code* in both engines: any other implementation would
round it differently.  So the engines differ only in float64 rounding (~1e-16 m on the
nodes, same iterations, same decisions), except that such a difference can, rarely, flip
one float32 rounding of the E-step, which moves the nodes by ~1e-8 m — the numpy engine's
own float32 resolution.  On the cycle benchmark's frames the tracking stage is ~2.2×
faster (``soibag bench kernels --only cycle``).  The kernels are compiled on first use
(~30 s once; numba caches them on disk, later processes load them in under a second),
outside the registration's time budget; :class:`SPRTracker` compiles them when built, and
:func:`prepare_engine` does it on request (before connecting a robot: numba holds the GIL
while it loads).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import lapack
from scipy.spatial.transform import Rotation

from soibag._format import summary_repr
from soibag._validate import (
    check_array,
    check_int,
    check_positive,
    check_ring,
    check_unit_interval,
    warn_length_scale,
)
from soibag.accel import Kernel, resolve_engine
from soibag.frames import align_ring, plane_frame, resample_ring
from soibag.geometry import spacing_cv
from soibag.perception import voxel_downsample

__all__ = ["SPRConfig", "SPRResult", "SPRTracker", "init_ring", "prepare_engine", "spr_register"]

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
    engine : {"auto", "numpy", "numba"}
        Implementation of the EM's M-step (solve, hidden-node completion, σ² and the
        stopping test) and of the final rigid fit and even spacing: ``"numpy"``
        (vectorised), ``"numba"`` (compiled loops, the ``fast`` extra) or ``"auto"``
        (numba when installed, see :mod:`soibag.accel`).  Both run the same algorithm
        and the same float32 E-step; their nodes agree to float64 rounding.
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
    engine: str = "auto"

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
        resolve_engine(self.engine, "engine")  # ValueError / ModuleNotFoundError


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
        Nodes without a data term in the last iteration (occluded or prior-hidden).
    inlier_fraction : float
        Share of the cloud's mass explained by the Gaussians (1 − outlier share).
    n_points : int
        Points used by the EM (after voxel downsampling).
    spacing_cv : float
        Coefficient of variation of the ring's edge lengths.
    lost : bool
        (Tracker) this frame could not be tracked; ``nodes`` is the last estimate.
    reinitialised : bool
        (Tracker) the ring was rebuilt from this frame's cloud by :func:`init_ring`.
    reason : str
        (Tracker) why a frame is ``lost`` — too few points, a σ blow-up, too few nodes
        with data, a failed reinitialisation — and empty otherwise.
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


def _central(nodes: FloatArray) -> FloatArray:
    """Central differences ``nodes[i+1] − nodes[i−1]`` of the closed ring, shape (M, 3)."""
    out = np.empty_like(nodes)
    np.subtract(nodes[2:], nodes[:-2], out=out[1:-1])
    np.subtract(nodes[1], nodes[-1], out=out[0])
    np.subtract(nodes[0], nodes[-2], out=out[-1])
    return out


def _edge_lengths(nodes: FloatArray) -> FloatArray:
    """Lengths of the closed ring's edges, shape (M,)."""
    e = _edges(nodes)
    out: FloatArray = np.sqrt(np.einsum("ij,ij->i", e, e))
    return out


def _sqdist(a: FloatArray, b: FloatArray) -> FloatArray:
    """Squared distances between the rows of ``a`` (P, 3) and ``b`` (Q, 3), shape (P, Q)."""
    d2 = a @ (-2.0 * b.T)
    d2 += np.einsum("ij,ij->i", a, a)[:, None]
    d2 += np.einsum("ij,ij->i", b, b)[None, :]
    out: FloatArray = np.maximum(d2, 0.0, out=d2)
    return out


def _nearest(a: FloatArray, b: FloatArray) -> NDArray[np.intp]:
    """Index of the nearest row of ``b`` (Q, 3) to each row of ``a`` (P, 3), shape (P,).

    ``argmin_q ‖a − b_q‖² = argmin_q (‖b_q‖² − 2 a·b_q)``: the ``‖a‖²`` term and the
    clamp at zero of :func:`_sqdist` do not change the minimiser.
    """
    d = a @ (-2.0 * b.T)
    d += np.einsum("ij,ij->i", b, b)[None, :]
    out: NDArray[np.intp] = np.argmin(d, axis=1)
    return out


def _lle_weights(nodes: FloatArray, k: int, reg: float) -> FloatArray:
    """LLE reconstruction weights over cyclic index neighbours, as a dense (M, M) matrix."""
    m = nodes.shape[0]
    k = min(k, (m - 1) // 2)
    offs = np.concatenate([np.arange(-k, 0), np.arange(1, k + 1)])
    nb = (np.arange(m)[:, None] + offs[None, :]) % m  # (M, 2k)
    diff = nodes[nb] - nodes[:, None, :]  # (M, 2k, 3), small
    gram = np.matmul(diff, diff.transpose(0, 2, 1))
    tr = np.einsum("mii->m", gram)
    gram.reshape(m, -1)[:, :: 2 * k + 1] += (np.where(tr > 0.0, tr, 1.0) * reg)[:, None]
    wts = np.linalg.solve(gram, np.ones((m, 2 * k, 1)))[:, :, 0]
    wts /= wts.sum(axis=1, keepdims=True)
    lmat = np.zeros((m, m))
    lmat[np.arange(m)[:, None], nb] = wts
    return lmat


def _kernel(nodes: FloatArray, beta: float, kind: str) -> FloatArray:
    if kind == "euclidean":
        d2 = _sqdist(nodes, nodes)
    else:
        ed = _edges(nodes)
        e = np.sqrt(np.einsum("ij,ij->i", ed, ed))
        s = np.cumsum(e)
        total = float(s[-1])
        s -= e
        # chordal distance on the circle of the ring's length: a positive-definite kernel
        # that depends only on the arc length between the nodes
        radius = total / (2.0 * np.pi)
        d = 2.0 * radius * np.sin(np.abs(s[:, None] - s[None, :]) * (np.pi / total))
        d2 = d * d
    out: FloatArray = np.exp(-d2 / (2.0 * beta * beta))
    return out


def _catmull_rom_coef(per_segment: int) -> FloatArray:
    """Uniform Catmull–Rom blending weights at ``t = j / per_segment``, shape (per_segment, 4)."""
    t = np.arange(per_segment) / per_segment
    t2, t3 = t * t, t * t * t
    coef: FloatArray = np.stack(
        [
            -0.5 * t3 + t2 - 0.5 * t,
            1.5 * t3 - 2.5 * t2 + 1.0,
            -1.5 * t3 + 2.0 * t2 + 0.5 * t,
            0.5 * t3 - 0.5 * t2,
        ],
        axis=1,
    )
    coef.setflags(write=False)
    return coef


#: Blending weights of the 4-samples-per-segment curve used throughout (read-only).
_CR_COEF_4 = _catmull_rom_coef(4)


def _catmull_rom_dense(nodes: FloatArray, per_segment: int) -> FloatArray:
    """Closed uniform Catmull–Rom spline through the nodes, (M·per_segment, 3)."""
    m = nodes.shape[0]
    coef = _CR_COEF_4 if per_segment == 4 else _catmull_rom_coef(per_segment)
    # segment i runs from node i to node i+1, controlled by nodes i−1 … i+2
    idx = (np.arange(m)[:, None] + np.arange(-1, 3)[None, :]) % m  # (M, 4)
    ctrl = nodes[idx]  # (M, 4, 3)
    pts: FloatArray = np.matmul(coef[None, :, :], ctrl)  # (M, per_segment, 3)
    return pts.reshape(m * per_segment, 3)


def _even_spacing(
    nodes: FloatArray, per_segment: int = 4, anchors: FloatArray | None = None
) -> FloatArray:
    """Slide nodes along their Catmull–Rom interpolant to equal arc spacing.

    The phase (where node 0 goes) keeps the circular-mean arc position of ``anchors``
    projected onto the curve (default: of the nodes themselves), so the ring does not
    rotate along itself and node identity is preserved.
    """
    m = nodes.shape[0]
    dense = _catmull_rom_dense(nodes, per_segment)
    closed = np.concatenate([dense, dense[:1]])
    step = closed[1:] - closed[:-1]
    seg = np.sqrt(np.einsum("ij,ij->i", step, step))
    cum = np.empty(seg.size + 1)
    cum[0] = 0.0
    np.cumsum(seg, out=cum[1:])
    total = float(cum[-1])
    if total <= 0.0:
        return nodes
    if anchors is None:
        s_old = cum[:-1:per_segment]
    else:
        j = _nearest(anchors, dense)
        # refine on the segment j → j+1 (or j−1 → j) by projection
        a = closed[j]
        t_proj = np.einsum("ij,ij->i", anchors - a, step[j]) / np.maximum(seg[j] ** 2, 1e-300)
        s_old = cum[j] + np.minimum(np.maximum(t_proj, -1.0), 1.0) * seg[j]
    base = np.arange(m) * (total / m)
    # circular mean of the offsets s_old - base
    ang = (s_old - base) * (2.0 * np.pi / total)
    off = float(np.arctan2(np.sin(ang).sum(), np.cos(ang).sum())) * total / (2.0 * np.pi)
    s_new = (base + off) % total
    idx = np.searchsorted(cum, s_new, side="right") - 1  # s_new in [0, total): idx >= 0
    np.minimum(idx, dense.shape[0] - 1, out=idx)
    ln = seg[idx]
    t = np.divide(s_new - cum[idx], ln, out=np.zeros_like(s_new), where=ln > 0.0)
    out: FloatArray = closed[idx] + t[:, None] * step[idx]
    return out


def _kabsch(src: FloatArray, dst: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rotation ``R`` and translation ``t`` minimising ``Σ‖R src_i + t − dst_i‖²``."""
    cs = src.sum(axis=0) / src.shape[0]
    cd = dst.sum(axis=0) / dst.shape[0]
    h = (src - cs).T @ (dst - cd)
    u, _, vt, info = lapack.dgesdd(h)  # numpy.linalg.svd's routine, without its overhead
    if info != 0:
        raise np.linalg.LinAlgError(f"SVD did not converge (gesdd info {info})")
    rot: FloatArray = vt.T @ u.T
    (a, b, c), (d, e, f), (g, hh, i) = rot.tolist()
    if a * (e * i - f * hh) - b * (d * i - f * g) + c * (d * hh - e * g) < 0.0:
        rot = (vt.T * np.array([1.0, 1.0, -1.0])) @ u.T  # a reflection: flip the last axis
    return rot, cd - rot @ cs


def _complete_hidden(
    y: FloatArray, hidden: BoolArray, lap: FloatArray, y0: FloatArray, eps: float
) -> FloatArray:
    """Place hidden nodes so that the ring keeps the template's local shape.

    Laplacian editing: with ``A`` the ring's cyclic second-difference operator and
    ``δ0 = A Y0`` the template's differential coordinates, rotated by the rigid motion
    ``(R, t)`` of the visible nodes (Kabsch), solve
    ``min ‖A Y − δ0 Rᵀ‖² + ε‖Y_H − (Y0_H Rᵀ + t)‖²`` over the hidden rows ``Y_H`` with
    the visible rows fixed.  A rigid motion of the template is reproduced exactly, and a
    mismatch at the boundary is spread smoothly (biharmonically) over the hidden arc
    instead of rescaling it.
    """
    h_idx = np.flatnonzero(hidden)
    v_idx = np.flatnonzero(~hidden)
    if v_idx.size >= 3:
        rot, trans = _kabsch(y0[v_idx], y[v_idx])
    else:
        rot, trans = np.eye(3), y[v_idx].mean(axis=0) - y0[v_idx].mean(axis=0)
    target = (lap @ y0) @ rot.T
    a_h = lap[:, h_idx]
    rhs_full = target - lap[:, v_idx] @ y[v_idx]
    a = a_h.T @ a_h
    a.flat[:: a.shape[0] + 1] += eps
    rhs = a_h.T @ rhs_full + eps * (y0[h_idx] @ rot.T + trans)
    out = y.copy()
    out[h_idx] = _solve(a, rhs)
    return out


def _rigid_fit(
    y: FloatArray, use: NDArray[np.intp], y0: FloatArray, iterations: int = 1
) -> tuple[FloatArray, FloatArray]:
    """Rigid motion of the template ring onto the nodes ``y[use]``, point-to-curve.

    Gauss–Newton (point-to-line ICP) steps of the template's Catmull–Rom curve onto the
    nodes: only the distance *across* the curve counts, so the fit is of the ring's
    shape and does not inherit the nodes' slide along it (a GMM leaves that unobserved),
    while the shape (an ellipse's axes, say) fixes the rotation about the ring's axis.
    A small damping keeps the least motion where the shape leaves a direction free (a
    circle's rotation about its axis).
    """
    pts = y[use]
    dense0 = _catmull_rom_dense(y0, 4)
    tang0 = _central(dense0)
    tang0 /= np.maximum(np.sqrt(np.einsum("ij,ij->i", tang0, tang0)), 1e-12)[:, None]
    rot, trans = _kabsch(y0[use], pts)
    eye3 = np.eye(3)
    for _ in range(iterations):
        moved = dense0 @ rot.T + trans
        j = _nearest(pts, moved)
        q = moved[j]  # (K, 3) closest curve samples
        tq = tang0[j] @ rot.T
        # Gauss–Newton on Σ‖P_k (q_k − p_k)‖², P_k = I − t_k t_kᵀ the normal-plane
        # projector: rows B_k = P_k J_k with J_k = d(q_k)/d(ω, δ) = [−[q_k]×, I], so
        # h = Σ BᵀB and, P_k being a projector, g = Σ Bᵀ(q_k − p_k).
        kq = q.shape[0]
        bmat = np.empty((kq, 3, 6))
        proj = bmat[:, :, 3:]
        np.multiply(tq[:, :, None], tq[:, None, :], out=proj)
        np.subtract(eye3, proj, out=proj)
        cross = np.zeros((kq, 3, 3))  # −[q]×
        cross[:, 0, 1], cross[:, 0, 2] = q[:, 2], -q[:, 1]
        cross[:, 1, 0], cross[:, 1, 2] = -q[:, 2], q[:, 0]
        cross[:, 2, 0], cross[:, 2, 1] = q[:, 1], -q[:, 0]
        np.matmul(proj, cross, out=bmat[:, :, :3])
        rows = bmat.reshape(3 * kq, 6)
        h = rows.T @ rows
        g = rows.T @ (q - pts).reshape(-1)
        h.flat[::7] += 1e-6 * float(np.trace(h)) + 1e-12
        step = -_solve(h, g)
        d_rot = Rotation.from_rotvec(step[:3]).as_matrix()
        rot = d_rot @ rot
        trans = d_rot @ trans + step[3:]
        if float(np.abs(step).max()) < 1e-7:
            break
    return rot, trans


def _rigid_completion(
    y: FloatArray, hidden: BoolArray, y0: FloatArray, rot: FloatArray, trans: FloatArray
) -> FloatArray:
    """Replace hidden nodes by the template's, moved rigidly (``rot``, ``trans``).

    The rigid motion comes from :func:`_rigid_fit` on the visible nodes, so it does not
    inherit their tangential drift (a GMM compresses a chain of nodes into a partial
    cloud).
    """
    h_idx = np.flatnonzero(hidden)
    v_idx = np.flatnonzero(~hidden)
    out = y.copy()
    rigid = y0 @ rot.T + trans
    out[h_idx] = rigid[h_idx]
    # Carry the visible border nodes' deformation (its part normal to the ring; the
    # tangential part is GMM drift) into each hidden run, blended linearly in index.
    m = y.shape[0]
    tang = _central(rigid)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
    off = y - rigid
    off -= np.einsum("ij,ij->i", off, tang)[:, None] * tang
    start = int(v_idx[0])
    i = 0
    while i < m:
        k = (start + i) % m
        if not hidden[k]:
            i += 1
            continue
        run = []
        while i < m and hidden[(start + i) % m]:
            run.append((start + i) % m)
            i += 1
        left = (run[0] - 1) % m
        right = (run[-1] + 1) % m
        n_run = len(run)
        f = (np.arange(1, n_run + 1) / (n_run + 1))[:, None]
        out[run] = rigid[run] + (1.0 - f) * off[left] + f * off[right]
    return out


# ------------------------------------------------------------------- compiled engine
# Plain loops compiled by numba (soibag.accel.Kernel) for engine="numba".  They compute
# what the numpy helpers above compute, in the same order of decisions; only the
# rounding of float64 sums differs.  The E-step's float32 products and exponentials stay
# on numpy in both engines: any other implementation rounds them differently (float32,
# ~1e-7 relative), which the EM would carry into the nodes.


def _nb_matmul(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a @ b`` for small 2-D arrays, skipping ``a``'s zeros (banded operators)."""
    n, k = a.shape
    out = np.zeros((n, b.shape[1]))
    for i in range(n):
        for c in range(k):
            f = a[i, c]
            if f != 0.0:
                for j in range(b.shape[1]):
                    out[i, j] += f * b[c, j]
    return out


def _nb_solve(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a⁻¹ b`` for a small dense square ``a`` and 2-D ``b``: LU with partial pivoting
    (what LAPACK ``gesv`` does).  Raises :class:`numpy.linalg.LinAlgError` when singular.
    """
    n = a.shape[0]
    lu = a.copy()
    x = b.copy()
    nk = x.shape[1]
    for c in range(n):
        p = c
        best = abs(lu[c, c])
        for r in range(c + 1, n):
            v = abs(lu[r, c])
            if v > best:
                best = v
                p = r
        if not best > 0.0:
            raise np.linalg.LinAlgError("singular matrix")
        if p != c:
            for j in range(n):
                lu[c, j], lu[p, j] = lu[p, j], lu[c, j]
            for j in range(nk):
                x[c, j], x[p, j] = x[p, j], x[c, j]
        piv = lu[c, c]
        for r in range(c + 1, n):
            f = lu[r, c] / piv
            if f != 0.0:
                for j in range(c + 1, n):
                    lu[r, j] -= f * lu[c, j]
                for j in range(nk):
                    x[r, j] -= f * x[c, j]
    for c in range(n - 1, -1, -1):
        for j in range(nk):
            s = x[c, j]
            for r in range(c + 1, n):
                s -= lu[c, r] * x[r, j]
            x[c, j] = s / lu[c, c]
    return x


def _nb_rotation_polar(h: FloatArray) -> FloatArray:
    """The rotation ``V diag(1, 1, ±1) Uᵀ`` of :func:`_kabsch` for ``h = U S Vᵀ`` (3, 3).

    Cyclic Jacobi eigen-decomposition of ``hᵀh = V S² Vᵀ``, then ``u_i = h v_i / s_i``
    for the two largest (orthogonalised), ``u_3 = u_1 × u_2``.  The result does not
    depend on the signs or order an SVD picks, so it equals LAPACK's to rounding.
    """
    s = np.zeros((3, 3))
    for a in range(3):
        for b in range(3):
            s[a, b] = h[0, a] * h[0, b] + h[1, a] * h[1, b] + h[2, a] * h[2, b]
    v = np.eye(3)
    for _ in range(50):
        off = s[0, 1] * s[0, 1] + s[0, 2] * s[0, 2] + s[1, 2] * s[1, 2]
        if not off > 1e-36 * (s[0, 0] ** 2 + s[1, 1] ** 2 + s[2, 2] ** 2):
            break
        for p in range(2):
            for q in range(p + 1, 3):
                if s[p, q] == 0.0:
                    continue
                theta = (s[q, q] - s[p, p]) / (2.0 * s[p, q])
                tt = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    tt = -tt
                c = 1.0 / np.sqrt(tt * tt + 1.0)
                sn = tt * c
                for k in range(3):  # s ← Jᵀ s J
                    skp = s[k, p]
                    skq = s[k, q]
                    s[k, p] = c * skp - sn * skq
                    s[k, q] = sn * skp + c * skq
                for k in range(3):
                    spk = s[p, k]
                    sqk = s[q, k]
                    s[p, k] = c * spk - sn * sqk
                    s[q, k] = sn * spk + c * sqk
                for k in range(3):
                    vkp = v[k, p]
                    vkq = v[k, q]
                    v[k, p] = c * vkp - sn * vkq
                    v[k, q] = sn * vkp + c * vkq
    # eigenvectors by decreasing eigenvalue (a stable 3-element sort)
    o0, o1, o2 = 0, 1, 2
    if s[o1, o1] > s[o0, o0]:
        o0, o1 = o1, o0
    if s[o2, o2] > s[o1, o1]:
        o1, o2 = o2, o1
        if s[o1, o1] > s[o0, o0]:
            o0, o1 = o1, o0
    vs = np.empty((3, 3))
    for k in range(3):
        vs[k, 0] = v[k, o0]
        vs[k, 1] = v[k, o1]
        vs[k, 2] = v[k, o2]
    # v_3 = v_1 × v_2 makes V a rotation; U from h v_i
    vs[0, 2] = vs[1, 0] * vs[2, 1] - vs[2, 0] * vs[1, 1]
    vs[1, 2] = vs[2, 0] * vs[0, 1] - vs[0, 0] * vs[2, 1]
    vs[2, 2] = vs[0, 0] * vs[1, 1] - vs[1, 0] * vs[0, 1]
    u = np.zeros((3, 3))
    for c in range(2):
        for k in range(3):
            u[k, c] = h[k, 0] * vs[0, c] + h[k, 1] * vs[1, c] + h[k, 2] * vs[2, c]
    # normalise u_1, then Gram–Schmidt u_2 ⟂ u_1 (s_2 > 0 for any ring: ≥ 3 nodes not
    # on one line; a rank-1 h leaves u_2 free, as in an SVD)
    n1 = max(np.sqrt(u[0, 0] ** 2 + u[1, 0] ** 2 + u[2, 0] ** 2), 1e-300)
    for k in range(3):
        u[k, 0] /= n1
    d12 = u[0, 0] * u[0, 1] + u[1, 0] * u[1, 1] + u[2, 0] * u[2, 1]
    for k in range(3):
        u[k, 1] -= d12 * u[k, 0]
    n2 = np.sqrt(u[0, 1] ** 2 + u[1, 1] ** 2 + u[2, 1] ** 2)
    if not n2 > 1e-300:
        # any unit vector ⟂ u_1
        k0 = 0 if abs(u[0, 0]) < 0.6 else 1
        e = np.zeros(3)
        e[k0] = 1.0
        de = e[0] * u[0, 0] + e[1] * u[1, 0] + e[2] * u[2, 0]
        for k in range(3):
            u[k, 1] = e[k] - de * u[k, 0]
        n2 = np.sqrt(u[0, 1] ** 2 + u[1, 1] ** 2 + u[2, 1] ** 2)
    for k in range(3):
        u[k, 1] /= n2
    # u_3 = u_1 × u_2 and v_3 = v_1 × v_2: U and V are rotations, so V Uᵀ is the proper
    # rotation _kabsch returns (its reflection fix picks exactly this third term)
    u[0, 2] = u[1, 0] * u[2, 1] - u[2, 0] * u[1, 1]
    u[1, 2] = u[2, 0] * u[0, 1] - u[0, 0] * u[2, 1]
    u[2, 2] = u[0, 0] * u[1, 1] - u[1, 0] * u[0, 1]
    rot = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            rot[a, b] = vs[a, 0] * u[b, 0] + vs[a, 1] * u[b, 1] + vs[a, 2] * u[b, 2]
    return rot


def _nb_setup(
    y0s: FloatArray, beta: float, ring: bool, k: int, reg: float, tau: float, lam: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`_kernel`, :func:`_lle_weights` and the M-step's fixed parts, as loops.

    Returns ``G`` (M, M), ``λI + τΦG`` (M, M) and ``τΦY0`` (M, 3).
    """
    m = y0s.shape[0]
    g = np.empty((m, m))
    if ring:
        e = np.empty(m)
        for i in range(m):
            j = (i + 1) % m
            d0 = y0s[j, 0] - y0s[i, 0]
            d1 = y0s[j, 1] - y0s[i, 1]
            d2 = y0s[j, 2] - y0s[i, 2]
            e[i] = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        s = np.cumsum(e)
        total = s[m - 1]
        for i in range(m):
            s[i] -= e[i]
        radius = total / (2.0 * np.pi)
        for i in range(m):
            for j in range(m):
                d = 2.0 * radius * np.sin(np.abs(s[i] - s[j]) * (np.pi / total))
                g[i, j] = np.exp(-(d * d) / (2.0 * beta * beta))
    else:
        for i in range(m):
            for j in range(m):
                ab = y0s[i, 0] * y0s[j, 0] + y0s[i, 1] * y0s[j, 1] + y0s[i, 2] * y0s[j, 2]
                aa = y0s[i, 0] * y0s[i, 0] + y0s[i, 1] * y0s[i, 1] + y0s[i, 2] * y0s[i, 2]
                bb = y0s[j, 0] * y0s[j, 0] + y0s[j, 1] * y0s[j, 1] + y0s[j, 2] * y0s[j, 2]
                d2 = max(-2.0 * ab + aa + bb, 0.0)
                g[i, j] = np.exp(-d2 / (2.0 * beta * beta))
    # LLE weights over cyclic index neighbours: I − L
    kk = min(k, (m - 1) // 2)
    nn = 2 * kk
    iml = np.eye(m)
    nb = np.empty(nn, dtype=np.int64)
    diff = np.empty((nn, 3))
    gram = np.empty((nn, nn))
    ones = np.ones((nn, 1))
    for i in range(m):
        for a in range(nn):
            off = a - kk if a < kk else a - kk + 1
            nb[a] = (i + off) % m
            for d in range(3):
                diff[a, d] = y0s[nb[a], d] - y0s[i, d]
        tr = 0.0
        for a in range(nn):
            for b in range(nn):
                gram[a, b] = (
                    diff[a, 0] * diff[b, 0] + diff[a, 1] * diff[b, 1] + diff[a, 2] * diff[b, 2]
                )
            tr += gram[a, a]
        add = (tr if tr > 0.0 else 1.0) * reg
        for a in range(nn):
            gram[a, a] += add
        wts = _NB_SOLVE(gram, ones)
        tot = wts.sum()
        for a in range(nn):
            iml[i, nb[a]] -= wts[a, 0] / tot
    phi = _NB_MATMUL(np.ascontiguousarray(iml.T), iml)
    reg0 = tau * _NB_MATMUL(phi, g)
    for i in range(m):
        reg0[i, i] += lam
    tau_phi_y0 = tau * _NB_MATMUL(phi, y0s)
    return g, reg0, tau_phi_y0


def _nb_kabsch(src: FloatArray, dst: FloatArray) -> tuple[FloatArray, FloatArray]:
    """:func:`_kabsch` as loops (the rotation by :func:`_nb_rotation_polar`)."""
    n = src.shape[0]
    cs = np.zeros(3)
    cd = np.zeros(3)
    for i in range(n):
        for d in range(3):
            cs[d] += src[i, d]
            cd[d] += dst[i, d]
    cs /= n
    cd /= n
    h = np.zeros((3, 3))
    for i in range(n):
        for a in range(3):
            sa = src[i, a] - cs[a]
            for b in range(3):
                h[a, b] += sa * (dst[i, b] - cd[b])
    rot = _NB_ROTATION(h)
    trans = np.empty(3)
    for a in range(3):
        trans[a] = cd[a] - (rot[a, 0] * cs[0] + rot[a, 1] * cs[1] + rot[a, 2] * cs[2])
    return rot, trans


def _nb_complete_hidden(
    y: FloatArray, hidden: BoolArray, y0: FloatArray, eps: float
) -> FloatArray:
    """:func:`_complete_hidden` with the ring's cyclic second differences ``lap``."""
    m = y.shape[0]
    nh = 0
    for i in range(m):
        if hidden[i]:
            nh += 1
    nv = m - nh
    h_idx = np.empty(nh, dtype=np.int64)
    v_idx = np.empty(nv, dtype=np.int64)
    ih = 0
    iv = 0
    for i in range(m):
        if hidden[i]:
            h_idx[ih] = i
            ih += 1
        else:
            v_idx[iv] = i
            iv += 1
    if nv >= 3:
        src = np.empty((nv, 3))
        dst = np.empty((nv, 3))
        for a in range(nv):
            for d in range(3):
                src[a, d] = y0[v_idx[a], d]
                dst[a, d] = y[v_idx[a], d]
        rot, trans = _NB_KABSCH(src, dst)
    else:
        rot = np.eye(3)
        trans = np.zeros(3)
        for d in range(3):
            sy = 0.0
            s0 = 0.0
            for a in range(nv):
                sy += y[v_idx[a], d]
                s0 += y0[v_idx[a], d]
            trans[d] = sy / nv - s0 / nv
    # lap = I − (shift₊ + shift₋)/2; rhs_full = (lap Y0) Rᵀ − lap[:, V] Y_V
    rhs_full = np.empty((m, 3))
    for i in range(m):
        ip = (i + 1) % m
        im = (i - 1) % m
        l0 = np.empty(3)
        for d in range(3):
            l0[d] = y0[i, d] - 0.5 * y0[ip, d] - 0.5 * y0[im, d]
        for d in range(3):
            t = rot[d, 0] * l0[0] + rot[d, 1] * l0[1] + rot[d, 2] * l0[2]
            lv = 0.0
            if not hidden[i]:
                lv += y[i, d]
            if not hidden[ip]:
                lv -= 0.5 * y[ip, d]
            if not hidden[im]:
                lv -= 0.5 * y[im, d]
            rhs_full[i, d] = t - lv
    # a_h = lap[:, H] (m, nh)
    a_h = np.zeros((m, nh))
    for c in range(nh):
        j = h_idx[c]
        a_h[j, c] += 1.0
        a_h[(j - 1) % m, c] -= 0.5  # row j−1 has −0.5 at column j (its +1 neighbour)
        a_h[(j + 1) % m, c] -= 0.5
    a_ht = np.ascontiguousarray(a_h.T)
    ata = _NB_MATMUL(a_ht, a_h)
    for c in range(nh):
        ata[c, c] += eps
    rhs = _NB_MATMUL(a_ht, rhs_full)
    for c in range(nh):
        j = h_idx[c]
        for d in range(3):
            rt = rot[d, 0] * y0[j, 0] + rot[d, 1] * y0[j, 1] + rot[d, 2] * y0[j, 2]
            rhs[c, d] += eps * (rt + trans[d])
    sol = _NB_SOLVE(ata, rhs)
    out = y.copy()
    for c in range(nh):
        for d in range(3):
            out[h_idx[c], d] = sol[c, d]
    return out


def _nb_mstep(
    p1: FloatArray,
    px: FloatArray,
    pt1: FloatArray,
    xx: FloatArray,
    n_p: float,
    g: FloatArray,
    reg0: FloatArray,
    y0s: FloatArray,
    tau_phi_y0: FloatArray,
    use_tau: bool,
    reg_scale: float,
    y: FloatArray,
    hidden: BoolArray,
    n_hidden: int,
) -> tuple[FloatArray, float, float]:
    """The M-step, hidden-node completion, σ² and the stopping step, as loops.

    Returns the new nodes (M, 3), the unfloored σ² and the largest node motion across
    the ring (normalised units).
    """
    m = p1.shape[0]
    a = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            a[i, j] = p1[i] * g[i, j] + reg_scale * reg0[i, j]
    b = np.empty((m, 3))
    for i in range(m):
        for d in range(3):
            t = px[i, d] - p1[i] * y0s[i, d]
            if use_tau:
                t -= reg_scale * tau_phi_y0[i, d]
            b[i, d] = t
    y_new = y0s + _NB_MATMUL(g, _NB_SOLVE(a, b))
    if n_hidden > 0:
        y_new = _NB_COMPLETE_HIDDEN(y_new, hidden, y0s, 1e-6)
    s_x = 0.0
    for n in range(xx.shape[0]):
        s_x += pt1[n] * xx[n]
    s_xy = 0.0
    s_y = 0.0
    for i in range(m):
        yy = 0.0
        for d in range(3):
            s_xy += px[i, d] * y_new[i, d]
            yy += y_new[i, d] * y_new[i, d]
        s_y += p1[i] * yy
    s2 = (s_x - 2.0 * s_xy + s_y) / (3.0 * n_p)
    # |dy|² − (dy·t)²/|t|²: the squared motion normal to the tangent t
    step2 = -np.inf
    for i in range(m):
        ip = (i + 1) % m
        im = (i - 1) % m
        dt = 0.0
        dd = 0.0
        tt = 0.0
        for d in range(3):
            dy = y_new[i, d] - y[i, d]
            tg = y_new[ip, d] - y_new[im, d]
            dt += dy * tg
            dd += dy * dy
            tt += tg * tg
        p2 = dd - dt * dt / max(tt, 1e-24)
        if np.isnan(p2):
            return y_new, s2, np.nan  # as numpy's max: a NaN motion never converges
        if p2 > step2:
            step2 = p2
    return y_new, s2, np.sqrt(max(step2, 0.0))


def _nb_catmull_rom(nodes: FloatArray, coef: FloatArray) -> FloatArray:
    """:func:`_catmull_rom_dense` as loops, ``coef`` (per_segment, 4)."""
    m = nodes.shape[0]
    ps = coef.shape[0]
    out = np.empty((m * ps, 3))
    for i in range(m):
        for s in range(ps):
            for d in range(3):
                v = 0.0
                for c in range(4):
                    v += coef[s, c] * nodes[(i + c - 1) % m, d]
                out[i * ps + s, d] = v
    return out


def _nb_nearest(a: FloatArray, b: FloatArray) -> NDArray[np.int64]:
    """:func:`_nearest` as loops: argmin over ``b``'s rows of ``‖b‖² − 2 a·b``."""
    out = np.empty(a.shape[0], dtype=np.int64)
    bb = np.empty(b.shape[0])
    for q in range(b.shape[0]):
        bb[q] = b[q, 0] * b[q, 0] + b[q, 1] * b[q, 1] + b[q, 2] * b[q, 2]
    for p in range(a.shape[0]):
        best = np.inf
        arg = 0
        for q in range(b.shape[0]):
            v = -2.0 * (a[p, 0] * b[q, 0] + a[p, 1] * b[q, 1] + a[p, 2] * b[q, 2]) + bb[q]
            if v < best:
                best = v
                arg = q
        out[p] = arg
    return out


def _nb_rotvec_matrix(v0: float, v1: float, v2: float) -> FloatArray:
    """Rotation matrix of a rotation vector, through the unit quaternion (as scipy)."""
    angle = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if angle <= 1e-3:
        a2 = angle * angle
        sc = 0.5 - a2 / 48.0 + a2 * a2 / 3840.0
    else:
        sc = np.sin(angle / 2.0) / angle
    x = v0 * sc
    y = v1 * sc
    z = v2 * sc
    w = np.cos(angle / 2.0)
    r = np.empty((3, 3))
    r[0, 0] = x * x - y * y - z * z + w * w
    r[1, 0] = 2.0 * (x * y + z * w)
    r[2, 0] = 2.0 * (x * z - y * w)
    r[0, 1] = 2.0 * (x * y - z * w)
    r[1, 1] = -x * x + y * y - z * z + w * w
    r[2, 1] = 2.0 * (y * z + x * w)
    r[0, 2] = 2.0 * (x * z + y * w)
    r[1, 2] = 2.0 * (y * z - x * w)
    r[2, 2] = -x * x - y * y + z * z + w * w
    return r


def _nb_rigid_fit(
    y: FloatArray, use: NDArray[np.int64], y0: FloatArray, coef: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """:func:`_rigid_fit` (one Gauss–Newton step) as loops."""
    k = use.shape[0]
    pts = np.empty((k, 3))
    src = np.empty((k, 3))
    for a in range(k):
        for d in range(3):
            pts[a, d] = y[use[a], d]
            src[a, d] = y0[use[a], d]
    dense0 = _NB_CATMULL_ROM(y0, coef)
    nd = dense0.shape[0]
    tang0 = np.empty((nd, 3))
    for i in range(nd):
        ip = (i + 1) % nd
        im = (i - 1) % nd
        s = 0.0
        for d in range(3):
            t = dense0[ip, d] - dense0[im, d]
            tang0[i, d] = t
            s += t * t
        nrm = max(np.sqrt(s), 1e-12)
        for d in range(3):
            tang0[i, d] /= nrm
    rot, trans = _NB_KABSCH(src, pts)
    moved = np.empty((nd, 3))
    for i in range(nd):
        for d in range(3):
            moved[i, d] = (
                dense0[i, 0] * rot[d, 0] + dense0[i, 1] * rot[d, 1] + dense0[i, 2] * rot[d, 2]
            ) + trans[d]
    j = _NB_NEAREST(pts, moved)
    # Gauss–Newton on Σ‖P_k (q_k − p_k)‖², rows B_k = P_k [−[q_k]×, I]
    h = np.zeros((6, 6))
    gv = np.zeros(6)
    bk = np.empty((3, 6))
    for a in range(k):
        q = moved[j[a]]
        tq = np.empty(3)
        for d in range(3):
            ja = j[a]
            tq[d] = tang0[ja, 0] * rot[d, 0] + tang0[ja, 1] * rot[d, 1] + tang0[ja, 2] * rot[d, 2]
        cross = np.zeros((3, 3))
        cross[0, 1] = q[2]
        cross[0, 2] = -q[1]
        cross[1, 0] = -q[2]
        cross[1, 2] = q[0]
        cross[2, 0] = q[1]
        cross[2, 1] = -q[0]
        for r in range(3):
            for c in range(3):
                bk[r, 3 + c] = (1.0 if r == c else 0.0) - tq[r] * tq[c]
        for r in range(3):
            for c in range(3):
                bk[r, c] = bk[r, 3] * cross[0, c] + bk[r, 4] * cross[1, c] + bk[r, 5] * cross[2, c]
        for r in range(3):
            res = q[r] - pts[a, r]
            for c in range(6):
                gv[c] += bk[r, c] * res
                for c2 in range(6):
                    h[c, c2] += bk[r, c] * bk[r, c2]
    tr = 0.0
    for c in range(6):
        tr += h[c, c]
    for c in range(6):
        h[c, c] += 1e-6 * tr + 1e-12
    step = -_NB_SOLVE(h, gv.reshape(6, 1))[:, 0]
    d_rot = _NB_ROTVEC(step[0], step[1], step[2])
    trans2 = np.empty(3)
    for d in range(3):
        trans2[d] = (
            d_rot[d, 0] * trans[0] + d_rot[d, 1] * trans[1] + d_rot[d, 2] * trans[2]
        ) + step[3 + d]
    return _NB_MATMUL(d_rot, rot), trans2


def _nb_rigid_completion(
    y: FloatArray, hidden: BoolArray, y0: FloatArray, rot: FloatArray, trans: FloatArray
) -> FloatArray:
    """:func:`_rigid_completion` as loops."""
    m = y.shape[0]
    rigid = np.empty((m, 3))
    for i in range(m):
        for d in range(3):
            rt = y0[i, 0] * rot[d, 0] + y0[i, 1] * rot[d, 1] + y0[i, 2] * rot[d, 2]
            rigid[i, d] = rt + trans[d]
    off = np.empty((m, 3))
    for i in range(m):
        ip = (i + 1) % m
        im = (i - 1) % m
        t = np.empty(3)
        s = 0.0
        for d in range(3):
            t[d] = rigid[ip, d] - rigid[im, d]
            s += t[d] * t[d]
        nrm = max(np.sqrt(s), 1e-12)
        dot = 0.0
        for d in range(3):
            t[d] /= nrm
            off[i, d] = y[i, d] - rigid[i, d]
            dot += off[i, d] * t[d]
        for d in range(3):
            off[i, d] -= dot * t[d]
    out = y.copy()
    start = -1
    for i in range(m):
        if not hidden[i]:
            start = i
            break
    i = 0
    while i < m:
        kk = (start + i) % m
        if not hidden[kk]:
            i += 1
            continue
        first = kk
        n_run = 0
        while i < m and hidden[(start + i) % m]:
            n_run += 1
            i += 1
        left = (first - 1) % m
        right = (first + n_run) % m
        for r in range(n_run):
            idx = (first + r) % m
            f = (r + 1) / (n_run + 1)
            for d in range(3):
                out[idx, d] = rigid[idx, d] + (1.0 - f) * off[left, d] + f * off[right, d]
    return out


def _nb_even_spacing(
    nodes: FloatArray, coef: FloatArray, anchors: FloatArray, use_anchors: bool
) -> FloatArray:
    """:func:`_even_spacing` as loops (``anchors`` ignored unless ``use_anchors``)."""
    m = nodes.shape[0]
    ps = coef.shape[0]
    dense = _NB_CATMULL_ROM(nodes, coef)
    nd = dense.shape[0]
    step = np.empty((nd, 3))
    seg = np.empty(nd)
    for i in range(nd):
        ip = (i + 1) % nd
        s = 0.0
        for d in range(3):
            t = dense[ip, d] - dense[i, d]
            step[i, d] = t
            s += t * t
        seg[i] = np.sqrt(s)
    cum = np.empty(nd + 1)
    cum[0] = 0.0
    acc = 0.0
    for i in range(nd):
        acc += seg[i]
        cum[i + 1] = acc
    total = cum[nd]
    if total <= 0.0:
        return nodes.copy()
    s_old = np.empty(m)
    if use_anchors:
        j = _NB_NEAREST(anchors, dense)
        for a in range(m):
            ja = j[a]
            num = 0.0
            for d in range(3):
                num += (anchors[a, d] - dense[ja, d]) * step[ja, d]
            t_proj = num / max(seg[ja] ** 2, 1e-300)
            s_old[a] = cum[ja] + min(max(t_proj, -1.0), 1.0) * seg[ja]
    else:
        for a in range(m):
            s_old[a] = cum[a * ps]
    sn = 0.0
    cs = 0.0
    for a in range(m):
        ang = (s_old[a] - a * (total / m)) * (2.0 * np.pi / total)
        sn += np.sin(ang)
        cs += np.cos(ang)
    off = np.arctan2(sn, cs) * total / (2.0 * np.pi)
    out = np.empty((m, 3))
    for a in range(m):
        s_new = (a * (total / m) + off) % total
        # numpy.searchsorted(cum, s_new, side="right") − 1: the last cum[i] <= s_new
        lo = 0
        hi = nd + 1
        while lo < hi:
            mid = (lo + hi) // 2
            if cum[mid] <= s_new:
                lo = mid + 1
            else:
                hi = mid
        idx = min(lo - 1, nd - 1)
        ln = seg[idx]
        t = (s_new - cum[idx]) / ln if ln > 0.0 else 0.0
        for d in range(3):
            out[a, d] = dense[idx, d] + t * step[idx, d]
    return out

_NB_MATMUL = Kernel(_nb_matmul)
_NB_SOLVE = Kernel(_nb_solve)
_NB_ROTATION = Kernel(_nb_rotation_polar)
_NB_SETUP = Kernel(_nb_setup)
_NB_KABSCH = Kernel(_nb_kabsch)
_NB_COMPLETE_HIDDEN = Kernel(_nb_complete_hidden)
_NB_MSTEP = Kernel(_nb_mstep)
_NB_CATMULL_ROM = Kernel(_nb_catmull_rom)
_NB_NEAREST = Kernel(_nb_nearest)
_NB_ROTVEC = Kernel(_nb_rotvec_matrix)
_NB_RIGID_FIT = Kernel(_nb_rigid_fit)
_NB_RIGID_COMPLETION = Kernel(_nb_rigid_completion)
_NB_EVEN_SPACING = Kernel(_nb_even_spacing)
#: The kernels ``_register`` calls (the others are compiled into them).
_NB_KERNELS = (_NB_SETUP, _NB_MSTEP, _NB_RIGID_FIT, _NB_RIGID_COMPLETION, _NB_EVEN_SPACING)


def _nb_warm() -> float:
    """Compile (or load from numba's disk cache) the numba engine's kernels, once.

    Each kernel is called on a small ring with the argument types ``_register`` passes
    (contiguous float64 arrays, a bool mask, int64 indices), so no later call compiles.
    Returns the seconds spent (0 when all were ready): the caller keeps them out of the
    registration's time budget, so a first frame never stops early because it compiled.
    """
    if all(getattr(k.compiled, "signatures", ()) for k in _NB_KERNELS):
        return 0.0
    t = time.perf_counter()
    ang = np.arange(8) * (np.pi / 4.0)
    ring = np.stack([np.cos(ang), np.sin(ang), 0.1 * np.cos(2.0 * ang)], axis=1)
    g, reg0, tau_phi_y0 = _NB_SETUP(ring, 1.0, True, 2, 1e-8, 5.0, 100.0)
    hidden = np.zeros(8, dtype=bool)
    hidden[0] = True
    pxo = np.ones((8, _D + 1))
    _NB_MSTEP(
        pxo[:, _D].copy(), pxo[:, :_D].copy(), np.ones(4), np.ones(4), 8.0, g, reg0, ring,
        tau_phi_y0, True, 0.1, ring, hidden, 1,
    )
    rot, trans = _NB_RIGID_FIT(ring, (~hidden).nonzero()[0], ring, _CR_COEF_4)
    _NB_RIGID_COMPLETION(ring, hidden, ring, rot, trans)
    _NB_EVEN_SPACING(ring, _CR_COEF_4, ring, True)
    return time.perf_counter() - t


def prepare_engine(engine: str = "auto") -> float:
    """Compile (or load from numba's disk cache) the numba engine's kernels now.

    :class:`SPRTracker` does this when it is built and :func:`spr_register` on its first
    call (outside its time budget).  Call it earlier when a first delay would hurt: numba
    holds Python's GIL for up to ~0.1 s at a time while it loads (and for seconds while it
    compiles), which an in-process thread with a deadline — a robot's feedback reader,
    :class:`soibag.hardware.cr5.DualCR5`'s watchdog — sees as a stall.  So prepare the
    engine before connecting the arms.

    Parameters
    ----------
    engine : {"auto", "numpy", "numba"}
        As ``SPRConfig.engine``; nothing is done (and numba is not imported) when it
        resolves to ``"numpy"``.

    Returns
    -------
    float
        Seconds spent: ~30 s on the very first use (compiling), well under 1 s in a new
        process with the cache, 0 once prepared.

    Raises
    ------
    ValueError
        ``engine`` is not one of :data:`soibag.accel.ENGINES`.
    ModuleNotFoundError
        ``engine="numba"`` and numba is not installed.
    """
    if resolve_engine(engine, "engine") != "numba":
        return 0.0
    return _nb_warm()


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

    Returns
    -------
    SPRResult
        ``nodes`` in the input's order and orientation.

    Raises
    ------
    ValueError
        Empty cloud, NaN/inf, fewer points than nodes, wrong shapes, negative or all-zero
        weights, or a degenerate (zero-size) node ring.
    """
    t0 = time.perf_counter()
    cfg = SPRConfig() if config is None else config
    if not isinstance(cfg, SPRConfig):
        raise TypeError(f"config must be an SPRConfig, got {type(cfg).__name__}")
    y0 = check_ring(nodes, "nodes").copy()
    m = y0.shape[0]
    x = _check_cloud(cloud, m)
    wts: FloatArray | None = None
    if weights is not None:
        wts = check_array(weights, "weights", shape=(x.shape[0],))
        if np.any(wts < 0.0):
            raise ValueError("weights must be non-negative")
        if float(wts.sum()) <= 0.0:
            raise ValueError("weights must not all be zero")
    prior_vis = _check_visibility(visibility, m)
    warn_length_scale(np.ptp(x, axis=0), "the extent of cloud")
    warn_length_scale(np.ptp(y0, axis=0), "the extent of nodes")
    return _register(x, y0, cfg, wts, prior_vis, t0)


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
) -> SPRResult:
    """:func:`spr_register` on validated input (``y0`` owned by the callee)."""
    m = y0.shape[0]
    # Normalise by the template ring: centroid and RMS radius.
    centre = y0.sum(axis=0) / m
    dev = y0 - centre
    scale = float(np.sqrt(float(np.einsum("md,md->", dev, dev)) / m))
    if not scale > 0.0:
        raise ValueError("nodes are degenerate: all keypoints coincide")
    if cfg.voxel is not None:
        x, cw = voxel_downsample(x, cfg.voxel, weights=wts, check=False)
    else:
        cw = np.ones(x.shape[0]) if wts is None else wts
    xs = (x - centre) / scale
    y0s = (y0 - centre) / scale
    n_pts = xs.shape[0]
    mass = float(cw.sum())

    compiled = resolve_engine(cfg.engine, "engine") == "numba"
    if compiled:
        t0 += _nb_warm()  # compiling is not part of the registration's time budget
        g, reg0, tau_phi_y0 = _NB_SETUP(
            y0s, cfg.beta, cfg.kernel == "ring", cfg.neighbors, cfg.lle_reg, cfg.tau, cfg.lambda_
        )
    else:
        g = _kernel(y0s, cfg.beta, cfg.kernel)
        lmat = _lle_weights(y0s, cfg.neighbors, cfg.lle_reg)
        iml = np.eye(m) - lmat
        phi = iml.T @ iml
        # λ I + τ Φ G  and  τ Φ Y0  (the M-step's fixed parts)
        reg0 = cfg.tau * (phi @ g)
        reg0.flat[:: m + 1] += cfg.lambda_
        tau_phi_y0 = cfg.tau * (phi @ y0s)
    lap: FloatArray | None = None  # the ring's second differences, built when first needed

    xx = np.einsum("nd,nd->n", xs, xs)
    if cfg.sigma2_init is not None:
        sigma2 = cfg.sigma2_init / scale**2
    else:
        yy0 = np.einsum("md,md->m", y0s, y0s)
        tot = (
            mass * float(yy0.sum()) + m * float(cw @ xx) - 2.0 * float((cw @ xs) @ y0s.sum(axis=0))
        )
        sigma2 = max(tot / (_D * m * mass), 1e-12)
    s2min = cfg.sigma2_min / scale**2
    sigma2 = max(sigma2, s2min)

    y = y0s.copy()
    hidden = ~prior_vis
    converged = False
    it = 0
    p1 = np.zeros(m)
    n_p = 0.0
    # Augmented coordinates: one matmul gives the whole exponent -|x - y|²/(2σ²), and one
    # more gives P·X and P·1 together.
    # The M×N E-step runs in float32 (half the memory traffic, twice the exp
    # throughput); exponents are O(50) at most, so the posteriors keep ~1e-5 accuracy.
    x_aug = np.empty((_D + 2, n_pts), dtype=np.float32)
    x_aug[:_D] = xs.T
    x_aug[_D] = xx
    x_aug[_D + 1] = 1.0
    x_one = np.empty((n_pts, _D + 1), dtype=np.float32)
    x_one[:, :_D] = xs
    x_one[:, _D] = 1.0
    x_scaled = np.empty_like(x_one)
    y_aug = np.empty((m, _D + 2), dtype=np.float32)
    ones_m = np.ones(m, dtype=np.float32)
    cw32 = cw.astype(np.float32)
    near_buf = np.empty((m, n_pts), dtype=np.float32)
    edge = float(_edge_lengths(y0s).sum()) / m
    vis_r2 = None if cfg.visibility_radius is None else (cfg.visibility_radius * edge) ** 2
    vis_min = cfg.visibility_fraction * mass / m
    for it in range(1, cfg.iterations + 1):
        # ---- E-step (dense M×N, clamped exponents) ----
        inv2s = 0.5 / sigma2
        y_aug[:, :_D] = y * (2.0 * inv2s)
        y_aug[:, _D] = -inv2s
        y_aug[:, _D + 1] = -inv2s * np.einsum("md,md->m", y, y)
        e = y_aug @ x_aug  # (M, N) exponents
        hidden = ~prior_vis
        if vis_r2 is not None:
            # point mass within max(r, 2.5σ) of each node (exponent > −radius²/2σ²)
            np.greater(e, np.float32(-inv2s * max(vis_r2, 6.25 * sigma2)), out=near_buf)
            near_mass = near_buf @ cw32
            hidden = hidden | (near_mass < vis_min)
        n_vis = int(m - np.count_nonzero(hidden))
        if n_vis == 0:
            logger.debug("spr_register: no node has data near it (iteration %d)", it)
            break
        np.maximum(e, np.float32(-_EXP_CLAMP), out=e)
        np.exp(e, out=e)  # unnormalised Gaussian responses
        # Hidden nodes keep competing for the points near them (so a node at the edge of
        # an occlusion is not pulled onto the visible side) but get no data term.
        c_out = (2.0 * np.pi * sigma2) ** (_D / 2) * cfg.w / (1.0 - cfg.w) * m / mass
        gsum = (ones_m @ e).astype(np.float64)
        den = gsum + c_out
        if n_vis < m:
            e[hidden] = 0.0
            gsum = (ones_m @ e).astype(np.float64)
        scale_n = cw / den
        pt1 = gsum * scale_n
        np.multiply(x_one, scale_n[:, None], out=x_scaled)  # P = e·diag(scale_n)
        pxo = (e @ x_scaled).astype(np.float64)
        px = pxo[:, :_D]
        p1 = pxo[:, _D]
        n_p = float(p1.sum())
        if n_p <= 1e-12 * mass:
            logger.debug("spr_register: posterior mass vanished (iteration %d)", it)
            break
        # ---- M-step: (d(P1) G + μσ²(λI + τΦG)) W = PX − d(P1)Y0 − μσ²τ Φ Y0 ----
        # both regularisers carry μσ² and the same annealing factor: one scalar
        reg_scale = cfg.anneal ** (it - 1) * (n_p / m) * sigma2
        if compiled:
            # the same M-step, completion, σ² and stopping step as below, as loops
            y_new, s2, step = _NB_MSTEP(
                np.ascontiguousarray(p1), np.ascontiguousarray(px), pt1, xx, n_p, g, reg0,
                y0s, tau_phi_y0, cfg.tau > 0.0, reg_scale, y, hidden, m - n_vis,
            )
            sigma2 = max(s2, s2min)
        else:
            a = p1[:, None] * g
            a += reg_scale * reg0
            b = px - p1[:, None] * y0s
            if cfg.tau > 0.0:
                b -= reg_scale * tau_phi_y0
            wmat = _solve(a, b)
            y_new = y0s + g @ wmat
            if n_vis < m:
                # hidden nodes follow the local structure: least ||(I − L) Y||² over them with
                # the visible nodes fixed (a rigid motion of the template is reproduced)
                if lap is None:
                    ring_idx = np.arange(m)
                    lap = np.eye(m)
                    lap[ring_idx, (ring_idx + 1) % m] -= 0.5
                    lap[ring_idx, (ring_idx - 1) % m] -= 0.5
                y_new = _complete_hidden(y_new, hidden, lap, y0s, 1e-6)
            # ---- σ² update ----
            yy_new = np.einsum("md,md->m", y_new, y_new)
            s2 = (
                float(pt1 @ xx) - 2.0 * float(np.sum(px * y_new)) + float(p1 @ yy_new)
            ) / (_D * n_p)
            sigma2 = max(s2, s2min)
            # scale-free test on the motion across the ring: the slide along it is not
            # observable (and is reset by the even-spacing projection)
            # |dy|² − (dy·t)²/|t|² is the squared motion normal to the tangent t
            dy = y_new - y
            tang = _central(y_new)
            dt = np.einsum("md,md->m", dy, tang)
            perp2 = np.einsum("md,md->m", dy, dy)
            perp2 -= dt * dt / np.maximum(np.einsum("md,md->m", tang, tang), 1e-24)
            step = float(np.sqrt(max(float(perp2.max()), 0.0)))
        y = y_new
        if step < cfg.tol:
            converged = True
            break
        if time.perf_counter() - t0 > cfg.max_time:
            logger.debug("spr_register: time budget reached after %d iterations", it)
            break

    if not np.all(np.isfinite(y)):  # defensive: never hand back NaN
        logger.warning("spr_register: non-finite nodes, returning the template")
        y = y0s.copy()
        converged = False
    if cfg.even_spacing:
        n_hidden = int(np.count_nonzero(hidden))
        if n_hidden <= m - 3 and compiled:
            rot, trans = _NB_RIGID_FIT(y, (~hidden).nonzero()[0], y0s, _CR_COEF_4)
            if n_hidden > 0:
                y = _NB_RIGID_COMPLETION(y, hidden, y0s, rot, trans)
            y = _NB_EVEN_SPACING(y, _CR_COEF_4, y0s @ rot.T + trans, True)
        elif n_hidden <= m - 3:
            rot, trans = _rigid_fit(y, (~hidden).nonzero()[0], y0s)
            if n_hidden > 0:
                y = _rigid_completion(y, hidden, y0s, rot, trans)
            # the template's nodes, moved rigidly, fix where node 0 goes (identity)
            y = _even_spacing(y, anchors=y0s @ rot.T + trans)
        elif compiled:
            y = _NB_EVEN_SPACING(y, _CR_COEF_4, y, False)
        else:
            y = _even_spacing(y)
    out = y * scale + centre
    return SPRResult(
        nodes=out,
        sigma2=float(sigma2 * scale**2),
        iterations=it,
        converged=converged,
        time_s=time.perf_counter() - t0,
        hidden=hidden.copy(),
        inlier_fraction=min(1.0, n_p / mass) if mass > 0.0 else 0.0,
        n_points=n_pts,
        spacing_cv=spacing_cv(out, check=False),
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
        A known first estimate (otherwise the first cloud is passed to :func:`init_ring`).
    perimeter : float, optional
        The rim's known length, metres.  A (re)initialised ring must be within
        0.7–1.4 times it (without it: times the previous estimate's length), so a partial
        arc or clutter does not replace the estimate.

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
        self._warm = dataclasses.replace(cfg, sigma2_init=self.motion**2)
        prepare_engine(cfg.engine)  # compile now rather than in the first frame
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

    def _lost(self, t0: float, reason: str, *, iterations: int = 0) -> SPRResult:
        self.n_lost += 1
        logger.info("SPRTracker: frame lost: %s", reason)
        nodes = np.zeros((0, 3)) if self._nodes is None else self._nodes.copy()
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
        self, x: FloatArray, weights: FloatArray | None
    ) -> tuple[SPRResult | None, str]:
        try:
            ring = init_ring(x, self.n_nodes)
        except ValueError as exc:
            logger.debug("SPRTracker: reinitialisation failed: %s", exc)
            return None, f"no ring could be built from the cloud ({exc})"
        if self._nodes is not None:
            ring = align_ring(ring, self._nodes)
        res = spr_register(x, ring, self.config, weights=weights)
        why = self._failure(res)
        if why:
            return None, why
        ref = self.perimeter
        if ref is None and self._nodes is not None:
            ref = float(_edge_lengths(self._nodes).sum())
        if ref is not None:
            # a rim does not change its length: a ring built from a partial arc or from
            # clutter is rejected rather than replacing a good estimate
            ratio = float(_edge_lengths(res.nodes).sum()) / ref
            if not 0.7 <= ratio <= 1.4:
                logger.debug("SPRTracker: reinitialised ring has %.2f x the length", ratio)
                return None, (
                    f"the ring built from the cloud is {ratio:.2f} x the rim's length "
                    "(outside 0.7-1.4: a partial arc or clutter)"
                )
        return dataclasses.replace(res, reinitialised=True), ""

    def update(
        self,
        cloud: ArrayLike,
        *,
        weights: ArrayLike | None = None,
        visibility: ArrayLike | None = None,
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

        Returns
        -------
        SPRResult
            With ``lost`` / ``reinitialised`` flags; ``time_s`` covers the whole update.
            A lost frame keeps the last estimate (never NaN) and says why in ``reason``.

        Raises
        ------
        ValueError
            A cloud with NaN/inf or of the wrong shape (bad input, not a lost frame).
        """
        t0 = time.perf_counter()
        x = check_array(cloud, "cloud", shape=(None, 3))
        wts = None
        if weights is not None:
            wts = check_array(weights, "weights", shape=(x.shape[0],))
            if np.any(wts < 0.0):
                raise ValueError("weights must be non-negative")
        if x.shape[0] < self.n_nodes:
            return self._lost(
                t0,
                f"too few points: the cloud has {x.shape[0]}, the tracker needs at least "
                f"n_nodes = {self.n_nodes} (the rim is out of view, or the segmentation "
                "or the depth range rejects it)",
            )
        if wts is not None and float(wts.sum()) <= 0.0:
            return self._lost(t0, "the point weights sum to zero")
        res: SPRResult | None = None
        why = ""
        if self._nodes is not None:
            # the cloud and weights are validated above, the nodes are our own estimate
            prior_vis = _check_visibility(visibility, self.n_nodes)
            res = _register(x, self._nodes.copy(), self._warm, wts, prior_vis, time.perf_counter())
            track_why = self._failure(res)
            if track_why:
                logger.info("SPRTracker: tracking lost (%s), reinitialising", track_why)
                res, why = self._reinitialise(x, wts)
                why = f"{track_why}; reinitialisation failed too: {why}"
        else:
            res, why = self._reinitialise(x, wts)
            why = f"the first estimate could not be built: {why}"
        if res is None:
            # lost frames only: a cloud in millimetres blows sigma up, and says so here
            warn_length_scale(np.ptp(x, axis=0), "the extent of cloud")
            return self._lost(t0, why)
        if res.reinitialised:
            self.n_reinitialised += 1
        self._nodes = res.nodes.copy()
        self._sigma2 = res.sigma2
        return dataclasses.replace(res, time_s=time.perf_counter() - t0)
