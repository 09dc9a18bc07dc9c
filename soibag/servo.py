"""One-step shape-servoing laws, the paper's Table 2 baselines (IBVS and SSVS).

Both implement :class:`soibag.control.ShapeController` with the same Jacobian estimate
``Ĵ`` (eq41) and the same hard saturation ``|u_k| ≤ u_max[k]`` (element-wise clipping,
the box of :class:`~soibag.mpc.ShapeMPC`) as the MPC, so a comparison isolates the control
law.  They servo to a *static* goal: only ``targets[0]`` is used (the pipeline hands them
``x†`` and then ``x*``, not the path ``G``).  With ``e = vec(x_t − targets[0])`` (3 n_x,):

* :class:`IBVSController` — the classic image-based visual servo, a damped pseudo-inverse
  proportional law (Ren et al. 2020, as the paper cites):
  ``u = −κ (ĴᵀĴ + μ² E)⁻¹ Ĵᵀ e``.
* :class:`SSVSController` — a model-free shape servo after Navarro-Alarcon et al.'s
  "universal" shape servoing (Hao et al. 2011 in the paper): the Jacobian-transpose
  gradient law ``u = −κ Ĵᵀ e``, a gradient step on ``½‖e‖²``.

What they leave out compared with the MPC (eq42–eq45): no horizon (one step, no look-ahead
along ``G``, so no preview of where the rim must go next), no input weight ``Λ2`` (no
smoothing of ``ū``), and the bound is applied *after* the law (clipping changes the
direction of ``u`` when one entry saturates, where the MPC re-optimises the others under
the bound).  SSVS also ignores the conditioning of ``Ĵ``: poorly observed directions move
slowly and well observed ones fast.

The returned :class:`ServoSolution` has ``u_seq`` of shape ``(h, 12)`` with
``u`` in row 0 and zeros after it (the law plans one step), ``predicted`` the one-step
prediction ``x_t + Ĵ u`` repeated over the ``h`` rows, ``cost`` ``‖x_t + Ĵ u −
targets[0]‖²`` (m²), ``status="closed_form"`` and ``iterations=0``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import lapack

from soibag._format import summary_repr
from soibag._validate import check_array, check_int, check_positive, check_ring
from soibag.control import DEFAULT_U_MAX, as_command_bound

__all__ = ["IBVSController", "SSVSController", "ServoSolution"]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False, repr=False)
class ServoSolution:
    """One solve of a servo law.

    Attributes
    ----------
    u : ndarray, shape (12,)
        The saturated command, m and rad per control period.
    u_seq : ndarray, shape (h, 12)
        ``u`` in row 0, zeros after it (the law plans one step).
    predicted : ndarray, shape (h, n_x, 3)
        The one-step prediction ``x_t + Ĵ u`` repeated over the ``h`` rows, m.
    cost : float
        ``‖x_t + Ĵ u − targets[0]‖²``, m².
    status : str
        ``"closed_form"``.
    solve_time_s : float
        Wall-clock time of the solve, s.
    iterations : int
        0 (nothing iterative).
    success : bool
        True.
    """

    u: FloatArray
    u_seq: FloatArray
    predicted: FloatArray
    cost: float
    status: str
    solve_time_s: float
    iterations: int = 0
    success: bool = True

    __repr__ = summary_repr


class _OneStepServo:
    """Validation, saturation and the returned solution shared by the two laws."""

    #: These laws servo to a static goal, not along ``G``: the loop's servo supervisor
    #: hands them ``x†``, then ``x*`` (:class:`soibag.control.ShapeController`).
    follows_path: bool = False

    def __init__(self, n_x: int, gain: float, u_max: float | ArrayLike, horizon: int) -> None:
        self.n_x = check_int(n_x, "n_x", minimum=3)
        self.gain = check_positive(gain, "gain")
        self.u_max = as_command_bound(u_max)
        self.horizon = check_int(horizon, "horizon", minimum=1)

    def _law(self, J: FloatArray, e: FloatArray) -> FloatArray:  # pragma: no cover
        raise NotImplementedError

    def reset(self) -> None:
        """Nothing to forget: the laws have no state (the protocol's member)."""

    def solve(self, x: ArrayLike, J: ArrayLike, targets: ArrayLike) -> ServoSolution:
        """The saturated command toward ``targets[0]``.

        Parameters
        ----------
        x : array_like, shape (n_x, 3)
            Current rim ``x_t``, metres.
        J : array_like, shape (3 n_x, 12)
            Jacobian estimate ``Ĵ_t`` (eq41).
        targets : array_like, shape (h, n_x, 3)
            Any ``h`` ≥ 1; only ``targets[0]`` (the static goal) is used.

        Returns
        -------
        ServoSolution
            See the module notes for what each field holds.

        Raises
        ------
        ValueError
            ``x``, ``J`` or ``targets`` of the wrong shape or not finite.
        """
        t0 = time.perf_counter()
        xr = check_ring(x, "x", n=self.n_x)
        Jm = check_array(J, "J", shape=(3 * self.n_x, 12))
        T = check_array(targets, "targets", shape=(None, self.n_x, 3))
        if T.shape[0] < 1:
            raise ValueError("targets must hold at least one rim, got shape (0, n_x, 3)")
        e = (xr - T[0]).reshape(-1)
        u = np.clip(self._law(Jm, e), -self.u_max, self.u_max)
        h = T.shape[0]
        u_seq = np.zeros((h, 12))
        u_seq[0] = u
        x1 = xr.reshape(-1) + Jm @ u
        r = x1 - T[0].reshape(-1)
        return ServoSolution(
            u=u,
            u_seq=u_seq,
            predicted=np.broadcast_to(x1.reshape(self.n_x, 3), (h, self.n_x, 3)).copy(),
            cost=float(r @ r),
            status="closed_form",
            solve_time_s=time.perf_counter() - t0,
            iterations=0,
            success=True,
        )


class IBVSController(_OneStepServo):
    """Damped pseudo-inverse proportional servo ``u = −κ (ĴᵀĴ + μ² E)⁻¹ Ĵᵀ e`` (IBVS).

    Parameters
    ----------
    n_x : int
        Number of rim keypoints.
    gain : float, optional
        ``κ`` > 0, the fraction of the (linearised) error removed per period before
        saturation; default 0.5.
    damping : float, optional
        ``μ`` ≥ 0 (units of ``Ĵ``'s singular values): regularises the inverse where
        ``Ĵ`` is nearly rank deficient; default 0.01.
    u_max : float or array_like of 12 float, optional
        The hard saturation (default :data:`soibag.control.DEFAULT_U_MAX`).
    horizon : int, optional
        The number of waypoints the caller should pass (only the first is used);
        default 1.

    Notes
    -----
    Ren et al. 2020 (the paper's IBVS reference): ``u = −κ Ĵ⁺ e`` with ``Ĵ⁺`` the
    pseudo-inverse; the damping ``μ`` (Levenberg–Marquardt) keeps it bounded when ``Ĵ``
    loses rank.  Computed by one 12×12 Cholesky solve.
    """

    def __init__(
        self,
        n_x: int,
        *,
        gain: float = 0.5,
        damping: float = 0.01,
        u_max: float | ArrayLike = DEFAULT_U_MAX,
        horizon: int = 1,
    ) -> None:
        super().__init__(n_x, gain, u_max, horizon)
        self.damping = check_positive(damping, "damping", allow_zero=True)

    def _law(self, J: FloatArray, e: FloatArray) -> FloatArray:
        A = J.T @ J
        A[np.diag_indices(12)] += self.damping**2
        _c, sol, info = lapack.dposv(A, J.T @ e)
        if info != 0:
            raise ValueError(
                "J is rank deficient and damping is 0: the pseudo-inverse law is undefined "
                "(set damping > 0)"
            )
        out: FloatArray = -self.gain * sol
        return out

    def __repr__(self) -> str:
        return f"IBVSController(n_x={self.n_x}, gain={self.gain:.4g}, damping={self.damping:.4g})"


class SSVSController(_OneStepServo):
    """Model-free Jacobian-transpose shape servo ``u = −κ Ĵᵀ e`` (SSVS).

    Parameters
    ----------
    n_x : int
        Number of rim keypoints.
    gain : float, optional
        ``κ`` > 0, 1/m²·(m or rad) per m of error; the unsaturated linear loop converges
        for ``κ < 2 / σ_max(Ĵ)²``.  Default 0.05 (stable for ``σ_max`` up to 6, a rim of a
        few dozen keypoints moving with the grippers).
    u_max : float or array_like of 12 float, optional
        The hard saturation (default :data:`soibag.control.DEFAULT_U_MAX`).
    horizon : int, optional
        The number of waypoints the caller should pass (only the first is used);
        default 1.

    Notes
    -----
    Navarro-Alarcon et al.'s universal shape servoing (Hao et al. 2011 as the paper cites)
    drives the shape error down its gradient through the Jacobian's transpose, needing no
    inverse of ``Ĵ``; this is that law with a scalar gain.
    """

    def __init__(
        self,
        n_x: int,
        *,
        gain: float = 0.05,
        u_max: float | ArrayLike = DEFAULT_U_MAX,
        horizon: int = 1,
    ) -> None:
        super().__init__(n_x, gain, u_max, horizon)

    def _law(self, J: FloatArray, e: FloatArray) -> FloatArray:
        out: FloatArray = -self.gain * (J.T @ e)
        return out

    def __repr__(self) -> str:
        return f"SSVSController(n_x={self.n_x}, gain={self.gain:.4g})"
