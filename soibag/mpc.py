r"""Shape model-predictive control of the rim along the planned path (Sec. IV-D, eq42–eq45).

With the local model ``y_t = Ĵ_t u_t`` of eq4 held over the horizon (``Ĵ_t ≈ Ĵ_{t+h}``),
the predicted rims are (eq43)

.. math::

    \bar x_t = D x_t + \Theta \bar u_t,\qquad D = 1_h \otimes E_{3n_x},\qquad
    \Theta = L_h \otimes \hat J_t ,

i.e. ``x_{t+i|t} = x_t + Ĵ Σ_{j≤i} u_{t+j-1|t}`` (``L_h`` the lower-triangular matrix of
ones), and the commands minimise (eq44)

.. math::

    Q(\bar u_t) = (\bar x_t - \bar x^*_t)^\top \Lambda_1 (\bar x_t - \bar x^*_t)
                 + \bar u_t^\top \Lambda_2 \bar u_t
    \quad\text{s.t.}\quad |u_{t+i|t}| \le u_{\max}\ \text{(element-wise)},

with ``x̄*_t = [G_{t+1}, …, G_{t+h}]`` the next waypoints.  The box is the paper's "hard
saturation" of the command.  ``u_t`` is the first block of ``ū_t`` (eq45).

Here ``Λ1 = diag(w_1 … w_h) ⊗ E_{3n_x}`` and ``Λ2 = diag(ρ_1 … ρ_h) ⊗ E_12``: one weight
per horizon step (:class:`MPCConfig` takes a scalar, the same at every step, or ``h``
values).

**Backends.**  ``"fast"`` (default) uses the structure: with ``e_i = x_t − G_{t+i}``,
``Ĝ = ĴᵀĴ`` (12×12) and ``b_i = Ĵᵀ e_i``, computed once per solve, the cost is
``c + 2 (½ zᵀ H z + qᵀ z)`` with ``z = vec(ū)`` (row-major, 12h values whatever ``n_x``
is), ``H = (L_hᵀ W L_h) ⊗ Ĝ + diag(ρ) ⊗ E_12`` and ``q = vec(L_hᵀ W B)``.  In the scaled
variables ``y = (R^½ ⊗ E) z`` the Hessian is ``Ã ⊗ Ĝ + E`` with ``Ã = R^-½ L_hᵀ W L_h
R^-½`` fixed by the config (its eigendecomposition is done once), so ``H⁻¹ = P D Pᵀ``
with ``P = Q_Ã ⊗ Q_Ĝ`` from one 12×12 eigendecomposition per solve; ``H⁻¹`` is formed
from it by two small matrix products.  The box QP is then solved exactly by a
primal–dual active-set method (Hintermüller, Ito & Kunisch 2002): each iteration
minimises on the face of a guess ``A`` of the held bounds through the Schur complement
``(H⁻¹)_AA`` (rows and columns of ``H⁻¹``) — or, when most bounds are held, by factoring
``H_FF`` — and then releases the held bounds whose multiplier has the wrong sign and
holds the free entries that left the box.  The first guess is the bounds held by the
previous solution.  The answer is accepted only when the projected-gradient KKT test of
:func:`box_qp` passes on the true gradient at the returned point; when the active-set
phase stops lowering its count of KKT violations (it can cycle on strongly coupled
steps) the projected Newton method of :func:`box_qp` finishes from the better of its
iterate and the previous solution.

``"cvxpy"`` is the reference: the problem written literally with cvxpy Parameters (DPP,
built once) and solved by Clarabel; it is the one to extend with constraints of your own
(the ``constraints`` argument of :class:`ShapeMPC`).  Both give the same solution (see the
``mpc`` benchmark).

(The cost is the fourth numbered equation of Sec. IV-D, eq44 here; the paper's source
labels it ``eq37``.)
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import lapack

from soibag._format import summary_repr
from soibag._validate import (
    check_array,
    check_int,
    check_positive,
    check_ring,
)
from soibag.control import DEFAULT_U_MAX, MPCSolution, as_command_bound

if TYPE_CHECKING:
    import cvxpy as cp

__all__ = [
    "BoxQPResult",
    "CvxpyMPCProblem",
    "MPCConfig",
    "MPCSolution",
    "ShapeMPC",
    "box_qp",
    "mpc_cost",
]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)

_BACKENDS = ("fast", "cvxpy")

#: Primal–dual active-set iterations the fast MPC backend tries before projected Newton,
#: and how many in a row may fail to lower the count of KKT violations.
_PDAS_ITERATIONS = 30
_PDAS_STALLS = 3


def _per_step(value: object, name: str, h: int, *, positive: bool) -> FloatArray:
    """A scalar or ``h`` per-step weights as an ``(h,)`` array."""
    if isinstance(value, tuple):
        out = check_array(value, name, shape=(h,))
        if np.any(out < 0.0) or (positive and np.any(out == 0.0)):
            bound = "positive" if positive else "non-negative"
            raise ValueError(f"{name} must be {bound} at every step, got {out.tolist()}")
        return out.copy()
    return np.full(h, check_positive(value, name, allow_zero=not positive))


def _as_tuple(value: object) -> object:
    """Sequences and arrays as tuples of floats (hashable, frozen); scalars unchanged."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return value.item()
    if isinstance(value, np.ndarray | list | tuple):
        return tuple(float(v) for v in np.asarray(value, dtype=np.float64).ravel())
    return value


@dataclass(frozen=True)
class MPCConfig:
    """Settings of :class:`ShapeMPC` (eq42–eq45).

    Parameters
    ----------
    horizon : int, optional
        Prediction horizon ``h`` ≥ 1 (default 10).
    state_weight : float or sequence of float, optional
        ``Λ1``: a scalar ``w`` (``Λ1 = w·E``) or ``h`` values ``w_i`` ≥ 0, the weight of
        the squared rim error ``‖x_{t+i|t} − G_{t+i}‖²`` (m²) at step ``i`` (``Λ1 =
        diag(w) ⊗ E_{3n_x}``).  Default 1.
    input_weight : float or sequence of float, optional
        ``Λ2``: a scalar ``ρ`` > 0 or ``h`` values ``ρ_i`` > 0, the weight of ``‖u_{t+i-1|t}‖²``
        (``Λ2 = diag(ρ) ⊗ E_12``; metres and radians are weighed alike).  Default 0.01:
        with ``Ĵ`` entries of order one, a smoothing that barely slows tracking.
    u_max : float or sequence of 12 float, optional
        The hard saturation: ``|u_k| ≤ u_max[k]`` element-wise at every step, metres (and
        radians for the rotation-vector entries) per control period.  A scalar applies to
        all 12 entries.  Default :data:`soibag.control.DEFAULT_U_MAX` (5 mm, 0.05 rad).
    backend : {"fast", "cvxpy"}, optional
        ``"fast"`` (default): the structured exact box QP (an active-set phase, then the
        projected Newton method of :func:`box_qp` if needed);
        ``"cvxpy"``: the reference problem solved by Clarabel (needs cvxpy).
    max_iterations : int, optional
        Iteration budget of the fast solver, face solves of both phases together
        (default 100).
    time_limit : float, optional
        Time budget of the fast solver, seconds (default 0.05); the reference backend
        gives Clarabel ``max(1 s, time_limit)``.
    tol : float, optional
        Relative KKT tolerance of the fast solver: stop when the projected gradient
        ``‖y − P(y − ∇f)‖₂`` is below ``tol`` times the problem's scale (see
        :func:`box_qp`; default 1e-10, far below what changes the command).
    warm_start : bool, optional
        Start the fast solver from the previous solution: its held bounds are the first
        guess of the active set, and the solution itself a candidate start of the
        projected Newton phase (default True).  (Shifting them by one step, as the
        time shift of the horizon suggests, was right less often on the closed loop's
        sequences, whether the waypoints advanced or not.)

    Notes
    -----
    Sequences are stored as tuples; :attr:`state_weights`, :attr:`input_weights` and
    :attr:`u_bound` give them as arrays of the full length.
    """

    horizon: int = 10
    state_weight: float | tuple[float, ...] = 1.0
    input_weight: float | tuple[float, ...] = 0.01
    u_max: float | tuple[float, ...] = DEFAULT_U_MAX
    backend: str = "fast"
    max_iterations: int = 100
    time_limit: float = 0.05
    tol: float = 1e-10
    warm_start: bool = True

    def __post_init__(self) -> None:
        h = check_int(self.horizon, "horizon", minimum=1)
        object.__setattr__(self, "horizon", h)
        for name in ("state_weight", "input_weight", "u_max"):
            object.__setattr__(self, name, _as_tuple(getattr(self, name)))
        _per_step(self.state_weight, "state_weight", h, positive=False)
        _per_step(self.input_weight, "input_weight", h, positive=True)
        self._bound()
        if self.backend not in _BACKENDS:
            raise ValueError(f"backend must be one of {_BACKENDS}, got {self.backend!r}")
        object.__setattr__(
            self, "max_iterations", check_int(self.max_iterations, "max_iterations", minimum=1)
        )
        object.__setattr__(self, "time_limit", check_positive(self.time_limit, "time_limit"))
        tol = check_positive(self.tol, "tol")
        if tol >= 1.0:
            raise ValueError(f"tol must be below 1, got {tol}")
        object.__setattr__(self, "tol", tol)
        if not isinstance(self.warm_start, bool):
            raise TypeError(f"warm_start must be a bool, got {type(self.warm_start).__name__}")

    def _bound(self) -> FloatArray:
        return as_command_bound(self.u_max)

    @property
    def state_weights(self) -> FloatArray:
        """``w_i`` of ``Λ1``, shape (h,)."""
        return _per_step(self.state_weight, "state_weight", self.horizon, positive=False)

    @property
    def input_weights(self) -> FloatArray:
        """``ρ_i`` of ``Λ2``, shape (h,)."""
        return _per_step(self.input_weight, "input_weight", self.horizon, positive=True)

    @property
    def u_bound(self) -> FloatArray:
        """``u_max`` per command entry, shape (12,), metres and radians per period."""
        return self._bound()


@dataclass(frozen=True, eq=False, repr=False)
class BoxQPResult:
    """Solution of ``min ½ zᵀHz + qᵀz  s.t.  lo ≤ z ≤ hi`` by :func:`box_qp`.

    Attributes
    ----------
    z : ndarray, shape (n,)
        The minimiser (always within the box).
    value : float
        ``½ zᵀHz + qᵀz`` at ``z``.
    iterations : int
        Newton iterations taken.
    status : str
        ``"optimal"``, ``"iteration_limit"`` or ``"time_limit"``.
    kkt_residual : float
        ``‖z − P(z − ∇f)‖₂``, the projected-gradient residual (0 at the optimum).
    success : bool
        ``status == "optimal"``.
    """

    z: FloatArray
    value: float
    iterations: int
    status: str
    kkt_residual: float
    success: bool

    __repr__ = summary_repr


def box_qp(
    H: ArrayLike,
    q: ArrayLike,
    lo: ArrayLike,
    hi: ArrayLike,
    *,
    z0: ArrayLike | None = None,
    max_iterations: int = 100,
    time_limit: float = 0.05,
    tol: float = 1e-10,
) -> BoxQPResult:
    """Minimise a strictly convex quadratic over a box, exactly (projected Newton).

    ``min ½ zᵀHz + qᵀz  s.t.  lo ≤ z ≤ hi`` by Bertsekas' projected Newton method (1982):
    at each iterate the ε-active bounds (within ``ε = min(ε̄, ‖z − P(z − ∇f)‖_∞)`` of a
    bound with the gradient pushing into it) are held, the Newton step of the free
    variables solves ``H_FF d_F = −∇f_F`` (Cholesky), and an Armijo search along the
    projection arc ``P(z + α d)`` decreases the value at every step.  Once the active set
    is right the full step lands on the face's minimiser, so the method stops at the
    exact solution (to rounding) after finitely many steps in practice — two or three
    from a good warm start.  (The primal–dual active-set method needs fewer
    factorisations when it converges but cycles on the MPC's strongly coupled steps.)

    Parameters
    ----------
    H : array_like, shape (n, n)
        Symmetric positive-definite Hessian.
    q : array_like, shape (n,)
        Linear term.
    lo, hi : array_like, shape (n,)
        Bounds, ``lo < hi``.
    z0 : array_like, shape (n,), optional
        Start (projected onto the box); default the projection of 0.
    max_iterations : int, optional
        Iteration budget (both phases together).
    time_limit : float, optional
        Time budget, seconds.
    tol : float, optional
        Stop when ``‖z − P(z − ∇f)‖₂ ≤ tol · (‖q‖_∞ + n ‖H‖_max ‖(lo, hi)‖_∞)``.

    Returns
    -------
    BoxQPResult

    Raises
    ------
    ValueError
        Shapes that disagree, non-finite entries, ``lo ≥ hi`` somewhere, or an ``H``
        that is not positive definite (found by the Cholesky factorisation).
    """
    Hm = check_array(H, "H", shape=(None, None))
    n = Hm.shape[0]
    if Hm.shape != (n, n) or n == 0:
        raise ValueError(f"H must be a non-empty square matrix, got shape {Hm.shape}")
    qv = check_array(q, "q", shape=(n,))
    lov = check_array(lo, "lo", shape=(n,))
    hiv = check_array(hi, "hi", shape=(n,))
    if np.any(lov >= hiv):
        raise ValueError("lo must be below hi in every entry")
    z = np.zeros(n) if z0 is None else check_array(z0, "z0", shape=(n,)).copy()
    return _box_qp(
        _DenseQuadratic(Hm),
        qv,
        lov,
        hiv,
        z,
        check_int(max_iterations, "max_iterations", minimum=1),
        check_positive(time_limit, "time_limit"),
        check_positive(tol, "tol"),
    )


def _round_trip_bound(u_max: FloatArray, sr: FloatArray) -> FloatArray:
    """The bound ``hi`` (h·12,) of ``y = √ρ_i u`` with ``|y| ≤ hi ⇒ |fl(y / √ρ_i)| ≤ u_max``.

    ``u_max·√ρ_i`` moved by an ulp or two where needed, so that the division of a bound
    back to ``u`` never leaves the box (correctly rounded division is monotone) and lands
    on ``±u_max`` itself when some float does.
    """
    h = sr.size
    up = np.tile(u_max, h)
    s = np.repeat(sr, u_max.size)
    hi = s * up
    for _ in range(8):  # down until hi / s ≤ u_max (an ulp or two)
        over = hi / s > up
        if not over.any():
            break
        hi[over] = np.nextafter(hi[over], 0.0)
    for _ in range(8):  # then up while the next float still maps into the box
        nxt = np.nextafter(hi, np.inf)
        ok = (hi / s < up) & (nxt / s <= up)
        if not ok.any():
            break
        hi[ok] = nxt[ok]
    if not np.all(hi > 0.0) or np.any(hi / s > up):
        raise ValueError("u_max·√input_weight underflows float64: scale the command units")
    return hi


def _cholesky_solve(A: FloatArray, b: FloatArray) -> FloatArray:
    _c, x, info = lapack.dposv(A, b)
    if info != 0:
        raise ValueError("H must be positive definite (Cholesky failed)")
    out: FloatArray = x
    return out


class _DenseQuadratic:
    """The Hessian as a dense matrix."""

    def __init__(self, H: FloatArray) -> None:
        self.H = H
        self.max_abs = float(np.max(np.abs(H)))

    def matvec(self, v: FloatArray) -> FloatArray:
        out: FloatArray = self.H @ v
        return out

    def face_solve(self, active: NDArray[np.bool_], r: FloatArray) -> FloatArray:
        """``d`` with ``d_A = 0`` and ``(H d)_F = r_F`` (``A`` = ``active``, ``F`` the rest)."""
        d = np.zeros_like(r)
        idx = np.flatnonzero(~active)
        if idx.size == r.size:
            d[:] = _cholesky_solve(self.H, r)
        elif idx.size:
            d[idx] = _cholesky_solve(self.H[np.ix_(idx, idx)], r[idx])
        return d


def _face_minimizer(
    H: FloatArray, q: FloatArray, idx: NDArray[np.intp], b: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """The minimiser ``z`` of ``½ zᵀHz + qᵀz`` on the face ``z_idx = b`` and ``∇f(z)_idx``.

    ``H_FF z_F = −q_F − H_FA b`` by Cholesky; None when ``H_FF`` is not numerically
    positive definite.
    """
    z = np.zeros(q.size)
    z[idx] = b
    free = np.ones(q.size, dtype=bool)
    free[idx] = False
    free_idx = free.nonzero()[0]
    if free_idx.size:
        rows = H.take(free_idx, axis=0)
        rhs = np.dot(rows, z)
        rhs += q.take(free_idx)
        np.negative(rhs, out=rhs)
        _c, z_free, info = lapack.dposv(rows.take(free_idx, axis=1), rhs)
        if info != 0:
            return None
        z[free_idx] = z_free
    g = np.dot(H.take(idx, axis=0), z)
    g += q.take(idx)
    return z, g


class _StepBasis:
    """What the fast MPC backend needs of ``Ã`` (h × h), computed once per config.

    ``Ã = Qa diag(la) Qaᵀ`` and ``QQ[(k, k'), p] = Qa[k, p] Qa[k', p]``, shape (h², h): the
    table that gives ``H⁻¹`` from the eigendecomposition of ``Ĝ`` (see
    :meth:`ShapeMPC._inverse`).
    """

    def __init__(self, At: FloatArray) -> None:
        h = At.shape[0]
        la, Qa = np.linalg.eigh(At)
        self.At = At
        self.la = np.maximum(la, 0.0)[:, None]  # PSD; (h, 1) for the broadcast
        # 1 / la when Ã is definite (every w_i > 0 makes it so): 1 / (la·lg + 1) is then
        # (1/la) / (lg + 1/la), one numpy call fewer per solve
        with np.errstate(divide="ignore", over="ignore"):
            la_inv = 1.0 / self.la
        self.la_inv = la_inv if bool(np.all(np.isfinite(la_inv))) else None
        self.max_at = float(np.max(np.abs(At)))
        self.QQ = (Qa[:, None, :] * Qa[None, :, :]).reshape(h * h, h)


#: The warm start's guess of the held bounds: flat indices and their values (±hi_y).
_HeldSet = tuple[NDArray[np.intp], FloatArray]


def _box_qp(
    ops: _DenseQuadratic,
    q: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    z: FloatArray,
    max_iterations: int,
    time_limit: float,
    tol: float,
    box: tuple[float, float] | None = None,
) -> BoxQPResult:
    """:func:`box_qp` on validated input."""
    z, value, iterations, status, residual = _projected_newton(
        ops, q, lo, hi, z, max_iterations, time_limit, tol, box
    )
    return BoxQPResult(
        z=z,
        value=value,
        iterations=iterations,
        status=status,
        kkt_residual=residual,
        success=status == "optimal",
    )


def _projected_newton(
    ops: _DenseQuadratic,
    q: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    z: FloatArray,
    max_iterations: int,
    time_limit: float,
    tol: float,
    box: tuple[float, float] | None = None,
) -> tuple[FloatArray, float, int, str, float]:
    """The projected Newton loop of :func:`box_qp`: ``(z, value, iterations, status, residual)``.

    ``box`` is ``(max(|lo|, |hi|), min(hi − lo))`` when the caller knows it already.
    """
    t_end = time.perf_counter() + time_limit
    minimum, maximum, dot = np.minimum, np.maximum, np.dot
    z = minimum(maximum(z, lo), hi)
    if box is None:
        box = (max(float(hi.max()), -float(lo.min())), float((hi - lo).min()))
    scale = math.sqrt(float(dot(q, q))) + ops.max_abs * q.size * box[0]
    tol2 = tol * max(scale, 1e-300)
    tol2 *= tol2  # (not ** 2, which raises OverflowError where * gives inf)
    eps_bar = 1e-3 * box[1]
    grad = ops.matvec(z)
    grad += q
    res2 = math.inf
    iterations = 0
    status = "iteration_limit"
    while True:
        pg = z - grad  # projected gradient z − P(z − ∇f), 0 at the optimum (sign flipped)
        maximum(pg, lo, out=pg)
        minimum(pg, hi, out=pg)
        pg -= z
        res2 = float(dot(pg, pg))
        if res2 <= tol2:
            status = "optimal"
            break
        if iterations >= max_iterations:
            break
        if time.perf_counter() > t_end:
            status = "time_limit"
            break
        iterations += 1
        # the ε-active set: near a bound with the gradient pushing into it
        eps = min(eps_bar, math.sqrt(res2))
        active = ((z <= lo + eps) & (grad > 0.0)) | ((z >= hi - eps) & (grad < 0.0))
        d = ops.face_solve(active, -grad)
        g_act = grad * active
        d -= g_act  # steepest descent on the held bounds (the projection keeps them put)
        slope = -float(dot(grad, d)) - float(dot(g_act, g_act))  # −∇f_Fᵀ d_F > 0
        # Armijo along the projection arc (Bertsekas 1982), with the exact quadratic
        # decrease (no cancellation near the optimum)
        alpha = 1.0
        accepted = False
        trial = z + d
        for _ in range(60):
            maximum(trial, lo, out=trial)
            minimum(trial, hi, out=trial)
            s = trial
            s -= z
            Hs = ops.matvec(s)
            decrease = -float(dot(grad, s)) - 0.5 * float(dot(s, Hs))
            if decrease >= 1e-4 * (alpha * slope - float(dot(g_act, s))):
                accepted = True
                break
            alpha *= 0.5
            trial = z + alpha * d
        if not accepted:  # rounding only: no step can improve the value any more
            logger.debug("box_qp: line search stalled at residual %.3g", math.sqrt(res2))
            break
        z = z + s
        grad += Hs
    # ½ zᵀHz + qᵀz = zᵀ(½ (∇f − q) + q) = ½ zᵀ(∇f + q)
    value = 0.5 * float(dot(z, grad + q))
    return z, value, iterations, status, math.sqrt(res2)


def mpc_cost(
    x: ArrayLike, J: ArrayLike, targets: ArrayLike, u_seq: ArrayLike, config: MPCConfig
) -> float:
    """The eq44 cost ``Q(ū)`` of a command sequence, constant term included.

    Parameters
    ----------
    x : array_like, shape (n_x, 3)
        Current rim ``x_t``, metres.
    J : array_like, shape (3 n_x, 12)
        Jacobian estimate ``Ĵ_t``.
    targets : array_like, shape (h, n_x, 3)
        Waypoints ``G_{t+1} … G_{t+h}``, metres.
    u_seq : array_like, shape (h, 12)
        Commands ``u_{t|t} … u_{t+h-1|t}``.
    config : MPCConfig
        Supplies ``h`` and the weights.

    Returns
    -------
    float
        ``Σ_i w_i ‖x_{t+i|t} − G_{t+i}‖² + Σ_i ρ_i ‖u_{t+i-1|t}‖²``.
    """
    h = config.horizon
    xr = check_ring(x, "x")
    n_x = xr.shape[0]
    Jm = check_array(J, "J", shape=(3 * n_x, 12))
    T = check_array(targets, "targets", shape=(h, n_x, 3))
    U = check_array(u_seq, "u_seq", shape=(h, 12))
    pred = xr.reshape(1, -1) + np.cumsum(U, axis=0) @ Jm.T
    err = pred - T.reshape(h, -1)
    return float(
        config.state_weights @ np.einsum("ij,ij->i", err, err)
        + config.input_weights @ np.einsum("ij,ij->i", U, U)
    )


@dataclass(frozen=True, eq=False)
class CvxpyMPCProblem:
    """The reference problem of :class:`ShapeMPC`, built once with cvxpy (DPP).

    Attributes
    ----------
    problem : cvxpy.Problem
        eq44 with the box of eq45's saturation (and any user constraints).
    u : cvxpy.Variable, shape (h, 12)
        ``ū_t``, one row per step.
    predicted : cvxpy.Expression, shape (h, 3 n_x)
        ``x_{t+i|t}`` (eq43) as ``1 x_tᵀ + cumsum(ū) Ĵᵀ`` — no Kronecker product, so the
        problem stays DPP.
    x : cvxpy.Parameter, shape (3 n_x,)
        ``x_t`` flattened row-major.
    J : cvxpy.Parameter, shape (3 n_x, 12)
        ``Ĵ_t``.
    targets : cvxpy.Parameter, shape (h, 3 n_x)
        ``G_{t+1} … G_{t+h}``, flattened row-major.
    """

    problem: cp.Problem
    u: cp.Variable
    predicted: cp.Expression
    x: cp.Parameter
    J: cp.Parameter
    targets: cp.Parameter


#: A user hook adding constraints to the reference problem: ``(u, predicted) -> list``.
ConstraintHook = Callable[[Any, Any], Sequence[Any]]


class ShapeMPC:
    """Model-predictive shape servoing of the rim along ``G`` (eq42–eq45).

    Parameters
    ----------
    n_x : int
        Number of rim keypoints.
    config : MPCConfig, optional
        Settings; default ``MPCConfig()``.
    constraints : callable, optional
        Only with ``backend="cvxpy"``: called once, as ``constraints(u, predicted)``
        with the cvxpy variable ``u`` (h, 12) and the prediction expression
        ``predicted`` (h, 3 n_x), when the reference problem is built; it returns a
        list of extra cvxpy constraints (for example a floor
        ``predicted[:, 2::3] >= z_min``).  Parameters of your own may be used in them
        and set before each :meth:`solve`.
    **options
        :class:`MPCConfig` fields that override those of ``config`` (so
        ``ShapeMPC(30, horizon=5)`` works, and so does the controller registry's
        ``make_controller("mpc", 30, u_max=0.004)``).

    Notes
    -----
    The fast backend keeps the last solution and starts the next solve from it
    (``config.warm_start``); :meth:`reset` forgets it (after a re-plan).  ``config`` is
    read-only: what the fast backend derives from it is computed once, here.
    The reference problem is available as :attr:`problem` (built on first access).
    """

    def __init__(
        self,
        n_x: int,
        config: MPCConfig | None = None,
        *,
        constraints: ConstraintHook | None = None,
        **options: Any,
    ) -> None:
        self.n_x = check_int(n_x, "n_x", minimum=3)
        if config is None:
            config = MPCConfig()
        elif not isinstance(config, MPCConfig):
            raise TypeError(f"config must be an MPCConfig, got {type(config).__name__}")
        if options:
            unknown = sorted(set(options) - {f.name for f in dataclasses.fields(MPCConfig)})
            if unknown:
                raise TypeError(f"unknown MPC option(s) {', '.join(unknown)}")
            config = dataclasses.replace(config, **options)
        self._config: MPCConfig = config
        if constraints is not None:
            if config.backend != "cvxpy":
                raise ValueError(
                    "constraints need backend='cvxpy' (the fast backend solves the box QP only)"
                )
            if not callable(constraints):
                raise TypeError("constraints must be callable as constraints(u, predicted)")
        self._constraints = constraints
        h = config.horizon
        self._w = config.state_weights
        self._rho = config.input_weights
        self._umax = config.u_bound
        L = np.tril(np.ones((h, h)))
        self._L = L
        # the fast backend works in y = (R^½ ⊗ E) z, where Λ2 becomes E:
        # H_y = (R^-½ Lᵀ W L R^-½) ⊗ ĴᵀĴ + E, with Ã = R^-½ Lᵀ W L R^-½ fixed by the config
        sr = np.sqrt(self._rho)
        self._sr = np.repeat(sr, 12)
        self._basis = _StepBasis((L.T @ (self._w[:, None] * L)) / (sr[:, None] * sr[None, :]))
        self._C = (L.T * self._w[None, :]) / sr[:, None]  # q_y = vec(C B), C = R^-½ Lᵀ W
        self._w_flat = np.repeat(self._w, 3 * self.n_x)
        self._hi_y = _round_trip_bound(self._umax, sr)
        self._lo_y = -self._hi_y
        self._box = (float(self._hi_y.max()), float(2.0 * self._hi_y.min()))
        self._sr2 = self._sr.reshape(h, 12)
        self._n_box = 12 * h * self._box[0]  # the n·max|bound| of box_qp's stopping scale
        self._input_limit = self._overflow_free_limit()
        self._hi_y2 = self._hi_y.reshape(h, 12)
        self._lo_y2 = self._lo_y.reshape(h, 12)
        # the uniform Λ1 weight, when there is one (one dot product for the cost)
        self._w_uniform = float(self._w[0]) if np.all(self._w == self._w[0]) else None
        self._no_held: _HeldSet = (np.zeros(0, dtype=np.intp), np.zeros(0))
        # the warm start: the previous solution in y (h, 12), the flat indices of its held
        # bounds and their values (±hi_y)
        self._prev: FloatArray | None = None
        self._prev_held: _HeldSet | None = None
        self._problem: CvxpyMPCProblem | None = None

    def _overflow_free_limit(self) -> float:
        """The ``s = ‖x‖² + ‖Ĵ‖²_F + ‖targets‖²`` below which the fast solve cannot overflow.

        With every input norm at most ``M = √s``: ``‖E‖ ≤ (√h + 1) M``, ``‖Ĝ‖ ≤ M²``,
        ``‖q‖ ≤ ‖C‖ (√h + 1) M²``; the entries of ``H⁻¹`` are bounded by 1 and
        ``‖((H⁻¹)_AA)⁻¹‖ ≤ 1 + ‖Ã‖ M²``, so every multiplier, iterate, gradient and the
        cost stay below ``k·max(M², M⁴)`` with ``k`` the product below of the config's
        constants.  Capping that at 1e300 (float64 overflows at 1.8e308) leaves room for
        the rounding; such inputs need no (slow) ``np.errstate``, larger or non-finite
        ones take the guarded path.
        """
        n = 12 * self._config.horizon
        k = (
            (1.0 + float(self._basis.la.max()))
            * (1.0 + float(np.linalg.norm(self._C)))
            * (1.0 + float(np.linalg.norm(self._hi_y)))
            * (1.0 + float(self._w.max()))
            * (1.0 + float(np.linalg.norm(self._umax)) * self._config.horizon**2) ** 2
            * (n + 1.0) ** 2
        )
        return min(1e100, math.sqrt(1e300 / k))

    def __repr__(self) -> str:
        c = self.config
        return f"ShapeMPC(n_x={self.n_x}, horizon={c.horizon}, backend={c.backend!r})"

    @property
    def config(self) -> MPCConfig:
        """The settings (read-only: the fast backend's tables are derived from them)."""
        return self._config

    #: The MPC follows the planned path ``G`` (the loop paces its targets along it).
    follows_path: bool = True

    @property
    def horizon(self) -> int:
        """``h``, the number of waypoints :meth:`solve` expects."""
        return self.config.horizon

    def reset(self) -> None:
        """Forget the warm start (the next solve starts from zero commands)."""
        self._prev = None
        self._prev_held = None

    @property
    def problem(self) -> CvxpyMPCProblem:
        """The cvxpy reference problem (built on first access; needs cvxpy)."""
        if self._problem is None:
            self._problem = self._build_problem()
        return self._problem

    def _build_problem(self) -> CvxpyMPCProblem:
        import cvxpy

        cp: Any = cvxpy  # cvxpy's atoms are untyped
        h, n3 = self.config.horizon, 3 * self.n_x
        u = cp.Variable((h, 12), name="u")
        x = cp.Parameter(n3, name="x")
        J = cp.Parameter((n3, 12), name="J")
        targets = cp.Parameter((h, n3), name="targets")
        # eq43 without kron(L, J) (not DPP): x_{t+i|t} = x_t + J Σ_{j≤i} u_j
        predicted = np.ones((h, 1)) @ cp.reshape(x, (1, n3), order="C") + cp.cumsum(u, axis=0) @ J.T
        sw = np.sqrt(self._w)[:, None]
        sr = np.sqrt(self._rho)[:, None]
        objective = cp.sum_squares(cp.multiply(sw, predicted - targets)) + cp.sum_squares(
            cp.multiply(sr, u)
        )
        bound = np.tile(self._umax, (h, 1))
        cons: list[Any] = [u <= bound, u >= -bound]
        if self._constraints is not None:
            cons.extend(self._constraints(u, predicted))
        problem = cp.Problem(cp.Minimize(objective), cons)
        if not problem.is_dpp():  # pragma: no cover - guarded by the tests
            logger.warning("the MPC reference problem is not DPP: every solve recompiles it")
        return CvxpyMPCProblem(problem, u, predicted, x, J, targets)

    def _validate(
        self, x: ArrayLike, J: ArrayLike, targets: ArrayLike, *, quick: bool
    ) -> tuple[FloatArray, FloatArray, FloatArray, bool]:
        """The three arrays and whether their finiteness is still to be checked.

        With ``quick``, float64 arrays of the right shapes pass at once and the fast
        solve checks finiteness on the way (NaN and infinity propagate into ``ĴᵀĴ`` and
        ``q``), re-running the careful checks only to name the culprit.
        """
        n, h = self.n_x, self._config.horizon
        if (
            quick
            and type(x) is np.ndarray
            and type(J) is np.ndarray
            and type(targets) is np.ndarray
            and x.dtype == J.dtype == targets.dtype == np.float64
            and x.shape == (n, 3)
            and J.shape == (3 * n, 12)
            and targets.shape == (h, n, 3)
        ):
            return x, J, targets, True
        xr = check_ring(x, "x", n=n)
        Jm = check_array(J, "J", shape=(3 * n, 12))
        T = check_array(targets, "targets", shape=(h, n, 3))
        return xr, Jm, T, False

    def solve(self, x: ArrayLike, J: ArrayLike, targets: ArrayLike) -> MPCSolution:
        """Solve eq44 under the saturation box and return ``u_t`` (eq45).

        Parameters
        ----------
        x : array_like, shape (n_x, 3)
            Current rim ``x_t``, metres.
        J : array_like, shape (3 n_x, 12)
            Jacobian estimate ``Ĵ_t`` (eq41).
        targets : array_like, shape (h, n_x, 3)
            ``G_{t+1} … G_{t+h}``, metres (see :func:`soibag.control.target_window`).

        Returns
        -------
        MPCSolution
            ``cost`` is ``Q(ū)`` of eq44 including its constant term (m²).  A budget that
            runs out gives ``success=False`` with a feasible ``u`` no worse than the warm
            start; a failed reference solve (a user constraint made it infeasible) gives
            ``u = 0`` and the solver's status.

        Raises
        ------
        ValueError
            ``x``, ``J`` or ``targets`` of the wrong shape or not finite.
        """
        t0 = time.perf_counter()
        fast = self._config.backend == "fast"
        xr, Jm, T, unchecked = self._validate(x, J, targets, quick=fast)
        h = self._config.horizon
        if self._config.backend == "cvxpy":
            U, status, iterations = self._solve_cvxpy(xr, Jm, T)
            pred = xr.reshape(1, -1) + np.cumsum(U, axis=0) @ Jm.T
            err = pred - T.reshape(h, -1)
            cost = float(
                self._w @ np.einsum("ij,ij->i", err, err) + self._rho @ np.einsum("ij,ij->i", U, U)
            )
        else:
            U, pred, cost, status, iterations = self._solve_fast(xr, Jm, T, unchecked)
        return MPCSolution(
            u=U[0].copy(),
            u_seq=U,
            predicted=pred.reshape(h, self.n_x, 3),
            cost=cost,
            status=status,
            solve_time_s=time.perf_counter() - t0,
            iterations=iterations,
            success=status in ("optimal", "optimal_inaccurate"),
        )

    def _solve_fast(
        self, x: FloatArray, J: FloatArray, T: FloatArray, unchecked: bool
    ) -> tuple[FloatArray, FloatArray, float, str, int]:
        """``(U (h, 12), predicted (h, 3 n_x), cost, status, iterations)`` of the fast backend."""
        cfg = self._config
        h = cfg.horizon
        n = 12 * h
        dot = np.dot  # cheaper than @ on these small matrices (no ufunc machinery)
        # inputs of moderate size cannot overflow anywhere below (_overflow_free_limit;
        # vdot, plain BLAS, never warns); NaN fails the test too.  Others are guarded:
        # NaN or inf anywhere in x, J, targets reaches tr(ĴᵀĴ) or q (0·NaN is NaN), and
        # the products must not warn about it on the way
        vdot = np.vdot
        if float(vdot(x, x)) + float(vdot(J, J)) + float(vdot(T, T)) <= self._input_limit:
            x_row, E, G, Q, qq = self._linear_terms(x, J, T)
        else:
            with np.errstate(over="ignore", invalid="ignore"):
                x_row, E, G, Q, qq = self._linear_terms(x, J, T)
                finite = math.isfinite(qq + float(G.trace()))
            if not finite:
                if unchecked:
                    self._validate(x, J, T, quick=False)  # names the argument holding NaN
                raise ValueError(
                    "x, J or targets too large: ĴᵀĴ or Ĵᵀ(x − targets) overflows float64"
                )
        M, lg_max = self._inverse(G)
        q = Q.reshape(-1)
        zs = dot(M, q)  # −zs: the unconstrained minimiser
        np.negative(zs, out=zs)
        hi = self._hi_y
        scale = math.sqrt(qq) + (self._basis.max_at * lg_max + 1.0) * self._n_box
        tol2 = cfg.tol * max(scale, 1e-300)
        tol2 *= tol2  # (not ** 2, which raises OverflowError where * gives inf)
        # the first guess of the held bounds: the previous solution's (see warm_start)
        held = self._prev_held if cfg.warm_start else None
        idx, b = self._no_held if held is None else held
        t_end = time.perf_counter() + cfg.time_limit
        H: FloatArray | None = None
        z: FloatArray | None = None
        Y = zs.reshape(h, 12)
        best = n + 1  # fewest KKT violations so far
        stalls = 0
        converged = False
        iterations = 0
        n_pdas = min(cfg.max_iterations, _PDAS_ITERATIONS)
        for it in range(1, n_pdas + 1):
            iterations = it
            n_act = idx.size
            # the minimiser z on the face z_A = b of the held bounds A and λ = ∇f(z)_A
            if n_act == 0:
                z, lam = zs, b
            elif 2 * n_act <= n:
                # by the Schur complement: z = zs + (H⁻¹)_{:A} λ with (H⁻¹)_AA λ = b − zs_A
                rows = M.take(idx, axis=0)
                _c, lam, info = lapack.dposv(rows.take(idx, axis=1), b - zs.take(idx))
                if info != 0:  # (H⁻¹)_AA not numerically positive definite
                    break
                z = dot(lam, rows)
                z += zs
                z[idx] = b  # exactly on the bounds (the solve gives them to rounding)
            else:  # most bounds held: factor H_FF instead
                if H is None:
                    H = self._hessian(G)
                face = _face_minimizer(H, q, idx, b)
                if face is None:  # H_FF not numerically positive definite
                    break
                z, lam = face
            # KKT: the free entries inside the box (the held ones are on it exactly) and
            # the held bounds' multipliers −λ of the right sign (∇f pushing out of the box)
            out = (np.abs(z) > hi).nonzero()[0]
            keep = lam * b < 0.0
            n_keep = int(np.count_nonzero(keep))
            violations = out.size + n_act - n_keep
            stalls = stalls + 1 if violations >= best else 0
            best = min(best, violations)
            if (
                violations == 0
                or stalls > _PDAS_STALLS
                or it == n_pdas
                or time.perf_counter() > t_end
            ):
                # accepted only on the projected-gradient KKT test of box_qp, on the true
                # gradient at the clipped iterate: with V = Ã Y Ĝ + Q = ∇f − y and the box
                # symmetric, y − P(y − ∇f) = y + clip(V) (rounding can leave violations
                # that this test forgives)
                Yf = np.maximum(z, self._lo_y)
                np.minimum(Yf, hi, out=Yf)
                Y = Yf.reshape(h, 12)
                V = dot(dot(self._basis.At, Y), G)
                V += Q
                R = np.maximum(V, self._lo_y2)
                np.minimum(R, self._hi_y2, out=R)
                R += Y
                converged = float(vdot(R, R)) <= tol2
                break
            # release the held bounds of the wrong sign (never flip them to the opposite
            # bound: that cycles), hold the free entries that left the box
            if n_keep < n_act:
                idx, b = idx[keep], b[keep]
            if out.size:
                idx = np.concatenate((idx, out))
                b = np.concatenate((b, np.copysign(hi[out], z[out])))
        status = "optimal"
        if not converged:
            if H is None:
                H = self._hessian(G)
            y, status, more = self._finish_fast(H, q, zs if z is None else z, iterations, t_end)
            iterations += more
            Y = y.reshape(h, 12)
            idx = (np.abs(y) >= hi).nonzero()[0]
            b = y[idx]
        self._prev = Y
        self._prev_held = (idx, b)
        # back to u: |y| ≤ hi_y gives |u| ≤ u_max exactly (see _round_trip_bound)
        U = Y / self._sr2
        # eq43 and eq44: D = Ĵ Σ_{j≤i} u_j, x_{t+i|t} = x_t + D_i, x_{t+i|t} − G_{t+i} = e_i + D_i
        D = dot(dot(self._L, U), J.T)
        pred = D + x_row
        D += E
        if self._w_uniform is not None:
            cost = self._w_uniform * float(vdot(D, D))
        else:
            cost = float(vdot(self._w_flat * D.reshape(-1), D))
        cost += float(vdot(Y, Y))  # Σ ρ_i ‖u_i‖² = ‖y‖²
        if status != "optimal":
            logger.debug("ShapeMPC fast solve: %s after %d iterations", status, iterations)
        return U, pred, cost, status, iterations

    def _inverse(self, G: FloatArray) -> tuple[FloatArray, float]:
        """``(H⁻¹ (12h, 12h), λ_max(Ĝ))`` of the scaled Hessian ``H = Ã ⊗ Ĝ + E``.

        ``H⁻¹ = (Qa ⊗ Qg) diag(1 / (la ⊗ lg + 1)) (Qa ⊗ Qg)ᵀ`` from ``Ã``'s
        eigendecomposition (the config's) and ``Ĝ``'s (12 × 12), the only one per solve;
        its entries ``Σ_p Qa[k, p] Qa[k', p] N_p[j, j']`` with ``N_p = Qg diag(1 / (la_p
        lg + 1)) Qgᵀ`` take two matrix products, ``h`` terms each.
        """
        basis = self._basis
        h = self._config.horizon
        n = 12 * h
        lg, Qg, info = lapack.dsyev(G)
        if info != 0:  # pragma: no cover - LAPACK failure on a finite symmetric matrix
            raise ValueError("eigendecomposition of JᵀJ failed")
        if lg[0] < 0.0:  # Ĝ = ĴᵀĴ is PSD: no rounding below 0 (so 1 / (la·lg + 1) ∈ (0, 1])
            np.maximum(lg, 0.0, out=lg)
        if basis.la_inv is not None:
            inv = lg + basis.la_inv
            np.divide(basis.la_inv, inv, out=inv)
        else:
            inv = basis.la * lg
            inv += 1.0
            np.reciprocal(inv, out=inv)
        N = np.dot((Qg * inv[:, None, :]).reshape(n, 12), Qg.T)  # rows (p, j), columns j'
        K = np.dot(basis.QQ, N.reshape(h, 144))  # rows (k, k'), columns (j, j')
        return K.reshape(h, h, 12, 12).transpose(0, 2, 1, 3).reshape(n, n), float(lg[-1])

    def _hessian(self, G: FloatArray) -> FloatArray:
        """The scaled Hessian ``Ã ⊗ Ĝ + E``, shape (12h, 12h)."""
        n = 12 * self._config.horizon
        At = self._basis.At
        H = (At[:, None, :, None] * G[None, :, None, :]).reshape(n, n)
        H.flat[:: n + 1] += 1.0
        return H

    def _linear_terms(
        self, x: FloatArray, J: FloatArray, T: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, float]:
        """``(x_t row (1, 3n_x), E (h, 3n_x), Ĝ (12, 12), q (h, 12), ‖q‖²)`` of a solve."""
        dot = np.dot
        x_row = x.reshape(1, -1)
        E = x_row - T.reshape(self._config.horizon, -1)  # e_i = x_t − G_{t+i}
        G = dot(J.T, J)  # ĴᵀĴ, once per solve
        Q = dot(self._C, dot(E, J))  # q: rows b_i = Ĵᵀ e_i of E J, once per solve
        return x_row, E, G, Q, float(np.vdot(Q, Q))

    def _finish_fast(
        self, H: FloatArray, q: FloatArray, z: FloatArray, iterations: int, t_end: float
    ) -> tuple[FloatArray, str, int]:
        """Projected Newton from the better of the active-set iterate ``z`` and the warm start.

        Returns ``(y, status, iterations)``.
        """
        cfg = self._config
        ops = _DenseQuadratic(H)
        lo, hi = self._lo_y, self._hi_y
        prev = self._prev if cfg.warm_start else None
        y0 = np.zeros(q.size) if prev is None else prev.reshape(-1)  # in the box already
        y = np.minimum(np.maximum(z, lo), hi)
        if float(np.dot(y0, ops.matvec(y0) + 2.0 * q)) < float(np.dot(y, ops.matvec(y) + 2.0 * q)):
            y = y0
        budget = cfg.max_iterations - iterations
        remaining = t_end - time.perf_counter()
        if budget <= 0 or remaining <= 0.0:
            return y, ("iteration_limit" if budget <= 0 else "time_limit"), 0
        y, _, more, status, _ = _projected_newton(
            ops, q, lo, hi, y, budget, remaining, cfg.tol, self._box
        )
        return y, status, more

    def _solve_cvxpy(
        self, x: FloatArray, J: FloatArray, T: FloatArray
    ) -> tuple[FloatArray, str, int]:
        import cvxpy

        cp: Any = cvxpy
        p = self.problem
        prob: Any = p.problem
        h = self.config.horizon
        p.x.value = x.reshape(-1)
        p.J.value = J
        p.targets.value = T.reshape(h, -1)
        try:
            # Clarabel's defaults, bounded in time like every loop here (never binding)
            prob.solve(solver=cp.CLARABEL, time_limit=max(1.0, self.config.time_limit))
        except cp.error.SolverError as exc:
            logger.warning("ShapeMPC cvxpy solve failed: %s", exc)
            return np.zeros((h, 12)), "solver_error", 0
        status = str(prob.status)
        stats = prob.solver_stats
        iterations = int(stats.num_iters) if stats is not None and stats.num_iters else 0
        if p.u.value is None or status not in ("optimal", "optimal_inaccurate"):
            return np.zeros((h, 12)), status, iterations
        # the interior-point answer sits within ~1e-9 of the box: clip so it holds exactly
        U = np.clip(np.asarray(p.u.value, dtype=np.float64), -self._umax, self._umax)
        return U, status, iterations
