r"""The compiled engine of the fast MPC backend: :class:`soibag.mpc.ShapeMPC` as plain loops.

Three :class:`soibag.accel.Kernel` functions run the algorithm of the numpy engine
(``ShapeMPC._solve_fast``; the notes of :mod:`soibag.mpc` explain the method) step for
step: the same linear terms ``Ĝ = ĴᵀĴ`` and ``q``, the eigendecomposition of ``Ĝ``, the
primal–dual active-set phase from the previous solution's held bounds with the same face
solves (the Schur complement ``(H⁻¹)_AA`` when at most half the entries are held, ``H_FF``
otherwise), the same projected-gradient KKT test, releases and holds, the same projected
Newton fallback (same start, ε-active set, face solves and Armijo arc search), and the
same command, prediction and cost.  Only the order of the floating-point sums differs
(loops instead of BLAS) and the eigendecomposition is LAPACK's ``syevd`` instead of
``syev``, so both engines agree to rounding.

``(H⁻¹)_AA`` is assembled entry by entry, for the rows being factored only, as
``Σ_p Qa[k,p] Qa[k',p] N[j,j',p]`` with ``N[j,j',p] = Σ_l Qg[j,l] Qg[j',l] / (la_p lg_l +
1)`` (once per solve): ``h`` products per entry instead of the ``12 h`` of ``S D Sᵀ``.
Its Cholesky factor is kept and updated from one face solve to the next (rows dropped
by rank-one updates, new rows added by substitution) instead of refactored.

The kernels keep no state: the caller (:class:`soibag.mpc.ShapeMPC`) owns every array.
numba cannot read a clock, so the time budget is checked by the caller between calls:

* :data:`SOLVE_KERNEL` — linear terms, eigendecomposition, the active-set phase (at most
  ``max_pdas`` face solves, bounded work) and, when it converges, the command; otherwise
  the projected Newton start;
* :data:`NEWTON_KERNEL` — one iteration of the projected Newton loop (its residual and
  budget tests first; the command once it stops);
* :data:`FINISH_KERNEL` — the command from the current iterate (a budget ran out).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from soibag.accel import Kernel

__all__ = [
    "CONTINUE",
    "DONE_ITERATION_LIMIT",
    "DONE_OPTIMAL",
    "DONE_TIME_LIMIT",
    "FINISH_KERNEL",
    "I_HELD",
    "I_ITER",
    "I_PN_BUDGET",
    "I_PN_ITER",
    "NEWTON_KERNEL",
    "NOT_FINITE",
    "NOT_POSITIVE_DEFINITE",
    "SOLVE_KERNEL",
    "STATE_SIZE",
    "S_COST",
    "workspace_size",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Return codes: the solve is done (command written) with this status.
DONE_OPTIMAL, DONE_ITERATION_LIMIT, DONE_TIME_LIMIT = 0, 2, 3
#: Return code: the projected Newton phase goes on (call :data:`NEWTON_KERNEL` again).
CONTINUE = 1
#: Return codes: the inputs overflow (non-finite ``Ĝ`` or ``q``); a face solve of the
#: projected Newton phase met a matrix that is not positive definite.
NOT_FINITE, NOT_POSITIVE_DEFINITE = -1, -2

#: Slots of the integer state ``ist``: size of the held set (−1: none yet), active-set
#: iterations, projected Newton iterations and budget, a warm start exists, the
#: projected Newton ``N`` table is built.
I_HELD, I_ITER, I_PN_ITER, I_PN_BUDGET, I_HAS_PREV, I_NPN, I_LVALID = 0, 1, 2, 3, 4, 5, 6
#: Slot of the kind of matrix the cached factor is of (:data:`SCHUR` or :data:`H_FF`).
I_LKIND = 7
#: The face matrices :func:`_face_solve` factors: ``(H⁻¹)_AA`` and ``H_FF``.
SCHUR, H_FF = 0, 1
#: Length of the integer state's header; the flat indices of the rows of the cached
#: Cholesky factor of ``(H⁻¹)_AA`` follow it (``12 h`` slots).
STATE_SIZE = 8

#: Slots of the scalars at the head of the float workspace.
S_QQ, S_COST, S_TOL2, S_EPS, S_MAXABS = 0, 1, 2, 3, 4
_N_SCALARS = 8


def workspace_size(h: int, n3: int) -> int:
    """Length of the float workspace of the kernels.

    Parameters
    ----------
    h : int
        Horizon.
    n3 : int
        ``3 n_x``, the length of a flat rim.

    Returns
    -------
    int
        Scalars, ``Ĝ`` and its eigendecomposition, the ``(h, 12)`` tables and iterates,
        the ``(12, 12, h)`` table of ``H⁻¹``'s entries, the ``(h, 3 n_x)`` errors
        ``x_t − G_{t+i}`` and a ``(12 h, 12 h)`` Cholesky factor.
    """
    n = 12 * h
    return _N_SCALARS + 3 * 144 + 12 + 9 * n + 144 * h + h * n3 + n * n


def _views(ws: FloatArray, h: int, n3: int) -> tuple[FloatArray, ...]:
    """The named parts of the float workspace (views; the layout of workspace_size)."""
    n = 12 * h
    o = _N_SCALARS
    G = ws[o : o + 144].reshape(12, 12)
    Qg = ws[o + 144 : o + 288].reshape(12, 12)
    QgT = ws[o + 288 : o + 432].reshape(12, 12)
    o += 432
    lg = ws[o : o + 12]
    o += 12
    Q = ws[o : o + n].reshape(h, 12)
    inv = ws[o + n : o + 2 * n].reshape(h, 12)
    inv_pn = ws[o + 2 * n : o + 3 * n].reshape(h, 12)
    wq = ws[o + 3 * n : o + 4 * n].reshape(h, 12)
    zs = ws[o + 4 * n : o + 5 * n].reshape(h, 12)
    z = ws[o + 5 * n : o + 6 * n]
    y = ws[o + 6 * n : o + 7 * n]
    grad = ws[o + 7 * n : o + 8 * n]
    bv = ws[o + 8 * n : o + 9 * n]
    o += 9 * n
    K = ws[o : o + 144 * h].reshape(12, 12, h)
    o += 144 * h
    E = ws[o : o + h * n3].reshape(h, n3)
    o += h * n3
    L = ws[o : o + n * n].reshape(n, n)
    return G, Qg, QgT, lg, Q, inv, inv_pn, wq, zs, z, y, grad, bv, K, E, L


def _mul12(A: FloatArray, X: FloatArray, out: FloatArray) -> None:
    """out = A X for X with 12 columns (the 12 sums of a row kept in registers)."""
    for k in range(A.shape[0]):
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = s9 = s10 = s11 = 0.0
        for p in range(A.shape[1]):
            c = A[k, p]
            s0 += c * X[p, 0]
            s1 += c * X[p, 1]
            s2 += c * X[p, 2]
            s3 += c * X[p, 3]
            s4 += c * X[p, 4]
            s5 += c * X[p, 5]
            s6 += c * X[p, 6]
            s7 += c * X[p, 7]
            s8 += c * X[p, 8]
            s9 += c * X[p, 9]
            s10 += c * X[p, 10]
            s11 += c * X[p, 11]
        out[k, 0] = s0
        out[k, 1] = s1
        out[k, 2] = s2
        out[k, 3] = s3
        out[k, 4] = s4
        out[k, 5] = s5
        out[k, 6] = s6
        out[k, 7] = s7
        out[k, 8] = s8
        out[k, 9] = s9
        out[k, 10] = s10
        out[k, 11] = s11


def _two_sided(
    A: FloatArray, X: FloatArray, B: FloatArray, out: FloatArray, tmp: FloatArray
) -> None:
    """out = (A X) B."""
    MUL12(A, X, tmp)
    MUL12(tmp, B, out)


def _matvec(At: FloatArray, G: FloatArray, V: FloatArray, out: FloatArray, tmp: FloatArray) -> None:
    """out = Ã V Ĝ + V: the scaled Hessian times V (h, 12)."""
    MUL12(At, V, tmp)
    MUL12(tmp, G, out)
    for k in range(V.shape[0]):
        for j in range(V.shape[1]):
            out[k, j] += V[k, j]


def _n_table(Qg: FloatArray, QgT: FloatArray, iv: FloatArray, Nt: FloatArray) -> None:
    """``Nt[j, j', p] = Σ_l Qg[j, l] Qg[j', l] iv[p, l]`` (``N_p = Qg diag(iv[p]) Qgᵀ``)."""
    h = iv.shape[0]
    S = np.empty((12, 12))
    Np = np.empty((12, 12))
    for p in range(h):
        for j in range(12):
            for col in range(12):
                S[j, col] = Qg[j, col] * iv[p, col]
        MUL12(S, QgT, Np)
        for j in range(12):
            for jj in range(12):
                Nt[j, jj, p] = Np[j, jj]


def _drop_row(U: FloatArray, rows: IntArray, v: int, r: int) -> None:
    """Remove row and column ``r`` of the matrix ``UᵀU`` (``U = U[:v, :v]`` upper).

    The rows and columns after ``r`` move up and left, and the trailing block takes the
    rank-one update by the removed row (``U33'ᵀU33' = U33ᵀU33 + u23 u23ᵀ``), O(v²).
    """
    m = v - r - 1
    x = np.empty(m)
    for t in range(m):
        x[t] = U[r, r + 1 + t]
    for i in range(r):  # rows above: drop column r
        for j in range(r + 1, v):
            U[i, j - 1] = U[i, j]
    for i in range(r + 1, v):  # rows below: up one, left one
        for j in range(i, v):
            U[i - 1, j - 1] = U[i, j]
        rows[i - 1] = rows[i]
    for k in range(m):
        kk = r + k
        ukk = U[kk, kk]
        rr = math.sqrt(ukk * ukk + x[k] * x[k])
        c = rr / ukk
        sn = x[k] / ukk
        U[kk, kk] = rr
        for i in range(k + 1, m):
            ui = (U[kk, r + i] + sn * x[i]) / c
            U[kk, r + i] = ui
            x[i] = c * x[i] - sn * ui


def _face_solve(
    kind: int,
    QQ: FloatArray,
    Nt: FloatArray,
    At: FloatArray,
    G: FloatArray,
    idx: IntArray,
    na: int,
    U: FloatArray,
    ist: IntArray,
    r: FloatArray,
    aux: FloatArray,
) -> bool:
    """Solve ``M x = r`` in place for a face matrix M on idx[:na], by a kept Cholesky factor.

    ``kind`` :data:`SCHUR`: ``M = (H⁻¹)_AA`` with ``(H⁻¹)[(k, j), (k', j')] = Σ_p QQ[k,
    k', p] Nt[j, j', p]`` (``QQ[k, k', p] = Qa[k, p] Qa[k', p]``; ``Nt`` from
    _n_table); :data:`H_FF`: ``M = H_FF`` with entries ``Ã[k, k'] Ĝ[j, j'] + δ``.  Entries
    are computed for the rows being factored only.

    The factor ``M = UᵀU`` (``U`` upper, so that the columns of ``Uᵀ`` are contiguous
    rows) of the previous call is updated rather than recomputed when it is of the same
    kind: the set changes by a few entries between face solves.  Its rows that left the
    set are dropped (a rank-one update each, :func:`_drop_row`; or, when that costs
    more, the rows from the first of them on are refactored), ``idx`` is reordered to list the
    kept rows first (``r`` and ``aux`` along with it: the face minimiser does not depend
    on the order), and only the new rows are factored, by substitution.  The rows'
    indices are in ``ist[STATE_SIZE:]``, their count in ``ist[I_LVALID]`` (0 when ``Ĝ``
    changes).  False when the matrix is not numerically positive definite.
    """
    rows = ist[STATE_SIZE:]
    h = Nt.shape[2]
    n = 12 * h
    pos = np.full(n, -1, dtype=np.int64)
    for a in range(na):
        pos[idx[a]] = a
    v = ist[I_LVALID] if ist[I_LKIND] == kind else 0
    ist[I_LKIND] = kind
    # drop the rows that left (O(v²) each) unless refactoring the rows after the first of
    # them (the prefix before it stays) costs less
    cost_drop = 0.0
    first = v
    kept = v
    for i in range(v - 1, -1, -1):
        if pos[rows[i]] < 0:
            cost_drop += float(kept - i - 1) ** 2
            kept -= 1
            first = i
    if cost_drop * 12.0 <= float(kept) ** 3 - float(first) ** 3:
        for i in range(v - 1, -1, -1):
            if pos[rows[i]] < 0:
                DROP_ROW(U, rows, v, i)
                v -= 1
    else:
        v = first
    if v > 0:  # the kept rows first, in the factor's order
        order = np.empty(na, dtype=np.int64)
        used = np.zeros(na, dtype=np.bool_)
        for i in range(v):
            order[i] = pos[rows[i]]
            used[order[i]] = True
        c = v
        for a in range(na):
            if not used[a]:
                order[c] = a
                c += 1
        i2 = idx[:na].copy()
        r2 = r[:na].copy()
        a2 = aux[:na].copy()
        for a in range(na):
            idx[a] = i2[order[a]]
            r[a] = r2[order[a]]
            aux[a] = a2[order[a]]
    t = np.empty(n)
    for i in range(v, na):  # new column i of U: Uᵀ U[:i, i] = M[:i, i]
        ki, ji = idx[i] // 12, idx[i] % 12
        if kind == SCHUR:
            for j in range(i + 1):
                kj, jj = idx[j] // 12, idx[j] % 12
                s0 = 0.0
                for p in range(h):
                    s0 += QQ[ki, kj, p] * Nt[ji, jj, p]
                t[j] = s0
        else:
            for j in range(i + 1):
                t[j] = At[ki, idx[j] // 12] * G[ji, idx[j] % 12]
            t[i] += 1.0
        d = t[i]
        for j in range(i):  # forward substitution, column-wise (contiguous rows of U)
            u = t[j] / U[j, j]
            U[j, i] = u
            d -= u * u
            for q in range(j + 1, i):
                t[q] -= u * U[j, q]
        if not d > 0.0:
            ist[I_LVALID] = i
            return False
        U[i, i] = math.sqrt(d)
        rows[i] = idx[i]
    ist[I_LVALID] = na
    for j in range(na):  # Uᵀ t = r, column-wise
        rj = r[j] / U[j, j]
        r[j] = rj
        for q in range(j + 1, na):
            r[q] -= rj * U[j, q]
    for i in range(na - 1, -1, -1):  # U x = t
        sv = r[i]
        for q in range(i + 1, na):
            sv -= U[i, q] * r[q]
        r[i] = sv / U[i, i]
    return True


def _finish(
    y: FloatArray,
    sr: FloatArray,
    J: FloatArray,
    x: FloatArray,
    E: FloatArray,
    w: FloatArray,
    ipar: IntArray,
    fpar: FloatArray,
    ws: FloatArray,
    ist: IntArray,
    prev: FloatArray,
    U: FloatArray,
    pred: FloatArray,
) -> None:
    """U = y / √ρ, the predicted rims and the cost (eq43, eq44); y becomes the warm start."""
    h, m = U.shape
    n3 = x.shape[0]
    cost = 0.0
    for k in range(h):
        for j in range(m):
            U[k, j] = y[k * m + j] / sr[k, j]
            cost += y[k * m + j] * y[k * m + j]
    cum = np.zeros(m)
    sd = 0.0
    for k in range(h):
        for j in range(m):
            cum[j] += U[k, j]
        sk = 0.0
        for r in range(n3):
            s = 0.0
            for j in range(m):
                s += cum[j] * J[r, j]
            pred[k, r] = s + x[r]
            e = s + E[k, r]
            sk += e * e
        sd += sk if ipar[3] else w[k] * sk
    ws[S_COST] = cost + (fpar[6] * sd if ipar[3] else sd)
    for i in range(h * m):
        prev[i] = y[i]
    ist[I_HAS_PREV] = 1


def _hold_from(
    y: FloatArray, hi: FloatArray, held: IntArray, bv: FloatArray, ist: IntArray
) -> None:
    """The bounds y holds (|y_i| ≥ hi_i) as the next solve's first guess."""
    c = 0
    for i in range(y.shape[0]):
        if abs(y[i]) >= hi[i]:
            held[c] = i
            bv[c] = y[i]
            c += 1
    ist[I_HELD] = c


MUL12 = Kernel(_mul12)
TWO_SIDED = Kernel(_two_sided)
MATVEC = Kernel(_matvec)
N_TABLE = Kernel(_n_table)
FACE_SOLVE = Kernel(_face_solve)
DROP_ROW = Kernel(_drop_row)
FINISH = Kernel(_finish)
HOLD_FROM = Kernel(_hold_from)
VIEWS = Kernel(_views)


def _solve(
    At: FloatArray,
    Qa: FloatArray,
    QaT: FloatArray,
    QQ: FloatArray,
    la: FloatArray,
    la_inv: FloatArray,
    C: FloatArray,
    w: FloatArray,
    sr: FloatArray,
    hi: FloatArray,
    ipar: IntArray,
    fpar: FloatArray,
    x: FloatArray,
    J: FloatArray,
    T: FloatArray,
    ws: FloatArray,
    ist: IntArray,
    held: IntArray,
    prev: FloatArray,
    U: FloatArray,
    pred: FloatArray,
) -> int:
    """Linear terms, ``Ĝ``'s eigendecomposition and the active-set phase (SOLVE_KERNEL).

    Parameters
    ----------
    At, Qa, QaT : ndarray, shape (h, h)
        ``Ã`` of the scaled Hessian, its eigenvectors and their transpose.
    QQ : ndarray, shape (h, h, h)
        ``Qa[k, p] Qa[k', p]``.
    la, la_inv : ndarray, shape (h,)
        Eigenvalues of ``Ã`` (clipped at 0) and their inverses (used when ``ipar[2]``).
    C : ndarray, shape (h, h)
        ``R^-½ Lᵀ W`` (``q = C E Ĵ``).
    w : ndarray, shape (h,)
        State weights ``w_i``.
    sr : ndarray, shape (h, 12)
        ``√ρ_i`` per entry (``u = y / sr``).
    hi : ndarray, shape (12 h,)
        The box of ``y``: ``|y| ≤ hi``.
    ipar : ndarray of int64, shape (4,)
        Active-set iterations, warm start, ``la_inv`` usable, uniform state weight.
    fpar : ndarray of float64, shape (7,)
        ``tol``, ``max |Ã|``, ``12 h · max hi``, ``max hi``, ``min (hi − lo)``, the input
        limit of the overflow guard, the uniform state weight.
    x : ndarray, shape (3 n_x,)
        The rim, flat, metres.
    J : ndarray, shape (3 n_x, 12)
        ``Ĵ``.
    T : ndarray, shape (h, 3 n_x)
        The waypoints, flat, metres.
    ws : ndarray
        Float workspace (:func:`workspace_size`).
    ist : ndarray of int64, shape (STATE_SIZE,)
        Integer state, kept between solves.
    held : ndarray of int64, shape (12 h,)
        Flat indices of the held bounds (the first ``ist[I_HELD]``; their values are in
        the workspace), kept between solves.
    prev : ndarray, shape (12 h,)
        The previous solution in ``y`` (the warm start).
    U : ndarray, shape (h, 12)
        Output: the commands.
    pred : ndarray, shape (h, 3 n_x)
        Output: the predicted rims, flat.

    Returns
    -------
    int
        :data:`DONE_OPTIMAL` (outputs written), :data:`CONTINUE` (projected Newton is
        next) or :data:`NOT_FINITE`.
    """
    h = At.shape[0]
    m = 12
    n = m * h
    n3 = x.shape[0]
    G, Qg, QgT, lg, Q, inv, inv_pn, wq, zs, z, y, grad, bv, K, E, L = VIEWS(ws, h, n3)
    zf = zs.reshape(n)
    Qf = Q.reshape(n)
    tmp = np.empty((h, m))
    # --- linear terms: e_i = x_t − G_{t+i}, Ĝ = ĴᵀĴ, q = C E Ĵ; the overflow guard
    s_in = 0.0
    for r in range(n3):
        s_in += x[r] * x[r]
        for j in range(m):
            s_in += J[r, j] * J[r, j]
    for k in range(h):
        for r in range(n3):
            s_in += T[k, r] * T[k, r]
            E[k, r] = x[r] - T[k, r]
    MUL12(J.T, J, G)  # (exactly symmetric: the same products summed in the same order)
    EJ = np.empty((h, m))
    MUL12(E, J, EJ)
    MUL12(C, EJ, Q)
    qq = 0.0
    for i in range(n):
        qq += Qf[i] * Qf[i]
    ws[S_QQ] = qq
    if not s_in <= fpar[5]:
        tr = 0.0
        for j in range(m):
            tr += G[j, j]
        if not math.isfinite(qq + tr):
            return NOT_FINITE
    # --- H⁻¹ = P diag(inv) Pᵀ with P = Qa ⊗ Qg
    lgv, Qgv = np.linalg.eigh(G)
    for j in range(m):
        lg[j] = max(lgv[j], 0.0) if lgv[0] < 0.0 else lgv[j]  # Ĝ is PSD
        for jj in range(m):
            Qg[j, jj] = Qgv[j, jj]
            QgT[jj, j] = Qgv[j, jj]
    for k in range(h):
        for j in range(m):
            if ipar[2]:
                inv[k, j] = la_inv[k] / (lg[j] + la_inv[k])
            else:
                inv[k, j] = 1.0 / (la[k] * lg[j] + 1.0)
    TWO_SIDED(QaT, Q, Qg, wq, tmp)
    for k in range(h):
        for j in range(m):
            wq[k, j] = -wq[k, j] * inv[k, j]
    TWO_SIDED(Qa, wq, QgT, zs, tmp)  # the unconstrained minimiser
    max_abs = fpar[1] * lg[m - 1] + 1.0
    ws[S_MAXABS] = max_abs
    scale = math.sqrt(qq) + max_abs * fpar[2]
    tol2 = fpar[0] * max(scale, 1e-300)
    tol2 *= tol2
    # --- the primal–dual active-set phase from the previous held bounds
    ist[I_LVALID] = 0  # (a new Ĝ: no factor rows to keep)
    na = ist[I_HELD] if (ipar[1] and ist[I_HELD] >= 0) else 0
    idx = held
    n_ready = False
    mark = np.zeros(n, dtype=np.bool_)
    zc = np.empty(n)
    lam = np.empty(n)
    Lam = np.zeros((h, m))
    Lf = Lam.reshape(n)
    W = np.empty((h, m))
    Wf = W.reshape(n)
    Yc = np.empty((h, m))
    Yf = Yc.reshape(n)
    V = np.empty((h, m))
    last = n + 1
    converged = False
    has_z = False
    iterations = 0
    for it in range(1, ipar[0] + 1):
        iterations = it
        if na == 0:
            for i in range(n):
                zc[i] = zf[i]
        elif 2 * na <= n:
            # the face z_A = b by the Schur complement: (H⁻¹)_AA λ = b − zs_A, λ = ∇f(z)_A,
            # z = zs + H⁻¹ E_A λ
            if not n_ready:
                N_TABLE(Qg, QgT, inv, K)
                n_ready = True
            for a in range(na):
                lam[a] = bv[a] - zf[idx[a]]
            if not FACE_SOLVE(SCHUR, QQ, K, At, G, idx, na, L, ist, lam, bv):
                break
            for i in range(n):
                Lf[i] = 0.0
            for a in range(na):
                Lf[idx[a]] = lam[a]
            TWO_SIDED(QaT, Lam, Qg, W, tmp)
            for k in range(h):
                for j in range(m):
                    W[k, j] = wq[k, j] + inv[k, j] * W[k, j]
            TWO_SIDED(Qa, W, QgT, zc.reshape(h, m), tmp)
            for a in range(na):
                zc[idx[a]] = bv[a]  # exactly on the bounds
        else:  # most bounds held: factor H_FF
            for i in range(n):
                zc[i] = 0.0
                mark[i] = False
            for a in range(na):
                zc[idx[a]] = bv[a]
                mark[idx[a]] = True
            free = np.empty(n - na, dtype=np.int64)
            nf = 0
            for i in range(n):
                if not mark[i]:
                    free[nf] = i
                    nf += 1
            Z2 = zc.reshape(h, m)
            if nf:
                MATVEC(At, G, Z2, W, tmp)
                rhs = np.empty(nf)
                for a in range(nf):
                    rhs[a] = -(Wf[free[a]] + Qf[free[a]])
                if not FACE_SOLVE(H_FF, QQ, K, At, G, free, nf, L, ist, rhs, np.empty(nf)):
                    break
                for a in range(nf):
                    zc[free[a]] = rhs[a]
            MATVEC(At, G, Z2, W, tmp)
            for a in range(na):
                lam[a] = Wf[idx[a]] + Qf[idx[a]]
        has_z = True
        for i in range(n):
            z[i] = zc[i]
        # accepted on the KKT test at the clipped iterate: y + clip(Ã Y Ĝ + q), box symmetric
        for i in range(n):
            Yf[i] = min(max(z[i], -hi[i]), hi[i])
        MUL12(At, Yc, tmp)
        MUL12(tmp, G, V)
        r2 = 0.0
        for k in range(h):
            for j in range(m):
                bound = hi[k * m + j]
                rr = min(max(V[k, j] + Q[k, j], -bound), bound) + Yc[k, j]
                r2 += rr * rr
        if r2 <= tol2:
            converged = True
            break
        n_out = 0
        for i in range(n):
            if abs(z[i]) > hi[i]:
                n_out += 1
        n_keep = 0
        for a in range(na):
            if lam[a] * bv[a] < 0.0:
                n_keep += 1
        violations = n_out + na - n_keep
        if violations == 0 or violations >= last:
            break  # rounding, or not getting closer: projected Newton finishes
        last = violations
        if n_keep < na:  # release the held bounds of the wrong sign
            cnt = 0
            for a in range(na):
                if lam[a] * bv[a] < 0.0:
                    idx[cnt] = idx[a]
                    bv[cnt] = bv[a]
                    cnt += 1
            na = cnt
        for i in range(n):  # hold the free entries that left the box
            if abs(z[i]) > hi[i]:
                idx[na] = i
                bv[na] = math.copysign(hi[i], z[i])
                na += 1
    ist[I_ITER] = iterations
    if converged:
        ist[I_HELD] = na
        for i in range(n):
            y[i] = Yf[i]
        FINISH(y, sr, J, x, E, w, ipar, fpar, ws, ist, prev, U, pred)
        return DONE_OPTIMAL
    # --- the projected Newton start: the better of the iterate and the warm start
    for k in range(h):
        for j in range(m):
            inv_pn[k, j] = 1.0 / (la[k] * lg[j] + 1.0)
    ist[I_NPN] = 1 if n_ready else 0
    for i in range(n):
        y[i] = min(max(z[i] if has_z else zf[i], -hi[i]), hi[i])
    g2 = np.empty((h, m))
    g2f = g2.reshape(n)
    MATVEC(At, G, y.reshape(h, m), g2, tmp)
    y0 = np.zeros(n)
    if ipar[1] and ist[I_HAS_PREV]:
        for i in range(n):
            y0[i] = prev[i]
    g0 = np.empty((h, m))
    g0f = g0.reshape(n)
    MATVEC(At, G, y0.reshape(h, m), g0, tmp)
    v_y = 0.0
    v_0 = 0.0
    for i in range(n):
        v_y += y[i] * ((g2f[i] + Qf[i]) + Qf[i])
        v_0 += y0[i] * ((g0f[i] + Qf[i]) + Qf[i])
    if v_0 < v_y:
        for i in range(n):
            y[i] = y0[i]
        MATVEC(At, G, y.reshape(h, m), g2, tmp)
    for i in range(n):
        grad[i] = g2f[i] + Qf[i]
    scale = math.sqrt(qq) + max_abs * n * fpar[3]
    tol2 = fpar[0] * max(scale, 1e-300)
    tol2 *= tol2
    ws[S_TOL2] = tol2
    ws[S_EPS] = 1e-3 * fpar[4]
    ist[I_PN_ITER] = 0
    return CONTINUE


def _newton(
    At: FloatArray,
    Qa: FloatArray,
    QaT: FloatArray,
    QQ: FloatArray,
    la: FloatArray,
    la_inv: FloatArray,
    C: FloatArray,
    w: FloatArray,
    sr: FloatArray,
    hi: FloatArray,
    ipar: IntArray,
    fpar: FloatArray,
    x: FloatArray,
    J: FloatArray,
    T: FloatArray,
    ws: FloatArray,
    ist: IntArray,
    held: IntArray,
    prev: FloatArray,
    U: FloatArray,
    pred: FloatArray,
    time_ok: bool,
) -> int:
    """One projected Newton iteration (NEWTON_KERNEL; soibag.mpc's ``_projected_newton``).

    Parameters
    ----------
    At, Qa, QaT, QQ, la, la_inv, C, w, sr, hi, ipar, fpar, x, J, T, ws, ist, held, prev, U, pred
        As for :data:`SOLVE_KERNEL`, after it returned :data:`CONTINUE`.
    time_ok : bool
        The time budget is not exhausted.

    Returns
    -------
    int
        :data:`CONTINUE` after a step; else a ``DONE_*`` status (outputs written) or
        :data:`NOT_POSITIVE_DEFINITE`.
    """
    h = At.shape[0]
    m = 12
    n = m * h
    n3 = x.shape[0]
    G, Qg, QgT, _lg, _Q, inv, inv_pn, _wq, _zs, _z, y, grad, bv, K, E, L = VIEWS(ws, h, n3)
    pg2 = 0.0
    for i in range(n):
        pgi = min(max(y[i] - grad[i], -hi[i]), hi[i]) - y[i]
        pg2 += pgi * pgi
    status = -1
    if pg2 <= ws[S_TOL2]:
        status = DONE_OPTIMAL
    elif ist[I_PN_ITER] >= ist[I_PN_BUDGET]:
        status = DONE_ITERATION_LIMIT
    elif not time_ok:
        status = DONE_TIME_LIMIT
    if status >= 0:
        HOLD_FROM(y, hi, held, bv, ist)
        FINISH(y, sr, J, x, E, w, ipar, fpar, ws, ist, prev, U, pred)
        return status
    ist[I_PN_ITER] += 1
    tmp = np.empty((h, m))
    # the ε-active set: near a bound with the gradient pushing into it
    eps = min(ws[S_EPS], math.sqrt(pg2))
    active = np.zeros(n, dtype=np.bool_)
    acts = np.empty(n, dtype=np.int64)
    free = np.empty(n, dtype=np.int64)
    na = 0
    nf = 0
    for i in range(n):
        if (y[i] <= -hi[i] + eps and grad[i] > 0.0) or (y[i] >= hi[i] - eps and grad[i] < 0.0):
            active[i] = True
            acts[na] = i
            na += 1
        else:
            free[nf] = i
            nf += 1
    # the face solve d_A = 0, (H d)_F = −∇f_F (_KroneckerQuadratic.face_solve)
    d = np.zeros(n)
    D2 = d.reshape(h, m)
    R = np.empty((h, m))
    Rf = R.reshape(n)
    for i in range(n):
        Rf[i] = -grad[i]
    Wk = np.empty((h, m))
    W2 = np.empty((h, m))
    if na == 0:
        TWO_SIDED(QaT, R, Qg, Wk, tmp)
        for k in range(h):
            for j in range(m):
                Wk[k, j] *= inv_pn[k, j]
        TWO_SIDED(Qa, Wk, QgT, D2, tmp)
    elif nf == 0:
        pass
    elif na * na * n + na**3 / 3.0 < nf**3 / 3.0 + nf * nf:
        # Schur: d = H⁻¹ (r − E_A μ) with (H⁻¹)_AA μ = (H⁻¹ r)_A
        if ist[I_NPN] == 0:  # (H⁻¹'s table, shared with the active-set phase)
            N_TABLE(Qg, QgT, inv, K)
            ist[I_NPN] = 1
        TWO_SIDED(QaT, R, Qg, Wk, tmp)
        for k in range(h):
            for j in range(m):
                W2[k, j] = Wk[k, j] * inv_pn[k, j]
        Hr = np.empty((h, m))
        TWO_SIDED(Qa, W2, QgT, Hr, tmp)
        Hrf = Hr.reshape(n)
        mu = np.empty(na)
        for a in range(na):
            mu[a] = Hrf[acts[a]]
        if not FACE_SOLVE(SCHUR, QQ, K, At, G, acts, na, L, ist, mu, np.empty(na)):
            return NOT_POSITIVE_DEFINITE
        Mu = np.zeros((h, m))
        Muf = Mu.reshape(n)
        for a in range(na):
            Muf[acts[a]] = mu[a]
        TWO_SIDED(QaT, Mu, Qg, W2, tmp)
        for k in range(h):
            for j in range(m):
                W2[k, j] = (Wk[k, j] - W2[k, j]) * inv_pn[k, j]
        TWO_SIDED(Qa, W2, QgT, D2, tmp)
        for a in range(na):
            d[acts[a]] = 0.0
    else:  # few free entries: factor H_FF
        rhs = np.empty(nf)
        for a in range(nf):
            rhs[a] = Rf[free[a]]
        if not FACE_SOLVE(H_FF, QQ, K, At, G, free, nf, L, ist, rhs, np.empty(nf)):
            return NOT_POSITIVE_DEFINITE
        for a in range(nf):
            d[free[a]] = rhs[a]
    # steepest descent on the held bounds; Armijo along the projection arc
    gg = 0.0
    for i in range(n):
        if active[i]:
            d[i] -= grad[i]
            gg += grad[i] * grad[i]
    gd = 0.0
    for i in range(n):
        gd += grad[i] * d[i]
    slope = -gd - gg
    alpha = 1.0
    accepted = False
    s = np.empty((h, m))
    sf = s.reshape(n)
    Hs = np.empty((h, m))
    Hsf = Hs.reshape(n)
    for _ in range(60):
        for i in range(n):
            sf[i] = min(max(y[i] + alpha * d[i], -hi[i]), hi[i]) - y[i]
        MATVEC(At, G, s, Hs, tmp)
        gs = 0.0
        sHs = 0.0
        ga = 0.0
        for i in range(n):
            gs += grad[i] * sf[i]
            sHs += sf[i] * Hsf[i]
            if active[i]:
                ga += grad[i] * sf[i]
        if -gs - 0.5 * sHs >= 1e-4 * (alpha * slope - ga):
            accepted = True
            break
        alpha *= 0.5
    if not accepted:  # rounding only: no step improves the value any more
        HOLD_FROM(y, hi, held, bv, ist)
        FINISH(y, sr, J, x, E, w, ipar, fpar, ws, ist, prev, U, pred)
        return DONE_ITERATION_LIMIT
    for i in range(n):
        y[i] = y[i] + sf[i]
        grad[i] += Hsf[i]
    return CONTINUE


def _finish_now(
    At: FloatArray,
    Qa: FloatArray,
    QaT: FloatArray,
    QQ: FloatArray,
    la: FloatArray,
    la_inv: FloatArray,
    C: FloatArray,
    w: FloatArray,
    sr: FloatArray,
    hi: FloatArray,
    ipar: IntArray,
    fpar: FloatArray,
    x: FloatArray,
    J: FloatArray,
    T: FloatArray,
    ws: FloatArray,
    ist: IntArray,
    held: IntArray,
    prev: FloatArray,
    U: FloatArray,
    pred: FloatArray,
) -> int:
    """The command from the projected Newton start (FINISH_KERNEL: a budget ran out).

    Parameters
    ----------
    At, Qa, QaT, QQ, la, la_inv, C, w, sr, hi, ipar, fpar, x, J, T, ws, ist, held, prev, U, pred
        As for :data:`SOLVE_KERNEL`, after it returned :data:`CONTINUE`.

    Returns
    -------
    int
        :data:`DONE_OPTIMAL` (the caller knows which budget ran out).
    """
    h = At.shape[0]
    views = VIEWS(ws, h, x.shape[0])
    y, bv, E = views[10], views[12], views[14]
    HOLD_FROM(y, hi, held, bv, ist)
    FINISH(y, sr, J, x, E, w, ipar, fpar, ws, ist, prev, U, pred)
    return DONE_OPTIMAL


#: Linear terms, eigendecomposition, active-set phase (:func:`_solve`), compiled on first use.
SOLVE_KERNEL = Kernel(_solve)
#: One projected Newton iteration (:func:`_newton`), compiled on first use.
NEWTON_KERNEL = Kernel(_newton)
#: The command from the current iterate (:func:`_finish_now`), compiled on first use.
FINISH_KERNEL = Kernel(_finish_now)
