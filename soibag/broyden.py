"""Online estimation of the deformation Jacobian by Broyden's update (Sec. IV-D, eq4, eq41).

The local model of eq4 is ``y_t = J_t u_t`` with ``y_t = x_t − x_{t−1}`` the rim
displacement (flat, row-major, ``3 n_x``) and ``u_t = r_t − r_{t−1}`` the pose increment
(12,).  The bag's mechanics are unknown, so ``Ĵ_t`` is corrected after every step by the
rank-one Broyden update (eq41)

    ``Ĵ_t = Ĵ_{t−1} + ε (y_t − Ĵ_{t−1} u_t) u_tᵀ / (u_tᵀ u_t)``,

with the gain ``ε ∈ (0, 1]``: ``ε = 1`` makes ``Ĵ_t u_t = y_t`` exactly (the secant
condition), smaller values average out the tracker's noise.  The update only changes
``Ĵ`` along ``u_t``, so ``Ĵ`` converges to the true Jacobian of a linear plant only under
persistent excitation (commands that span all 12 directions over time).

:func:`probe_jacobian` gives the starting estimate ``Ĵ_0`` by small ± motions of each of the
12 degrees of freedom in turn (central differences).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._validate import (
    check_array,
    check_int,
    check_positive,
    check_ring,
    check_unit_interval,
)
from soibag.errors import RobotError
from soibag.hardware.protocols import DualArm
from soibag.hardware.safety import SafetyLimits, saturate

__all__ = [
    "DEFAULT_PROBE_STEP",
    "MIN_STEP",
    "BroydenJacobian",
    "broyden_update",
    "probe_jacobian",
]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)

#: Smallest command norm ``‖u‖₂`` (metres and radians mixed, as in eq41) for which the
#: update is applied: below it (``uᵀu < MIN_STEP²`` = 1e-12) the secant direction is
#: dominated by rounding and sensor noise, so the estimate is left unchanged.
MIN_STEP = 1e-6

#: Default probe motion of :func:`probe_jacobian`: 5 mm per position coordinate and
#: 0.03 rad per rotation-vector coordinate, for both arms.
DEFAULT_PROBE_STEP: tuple[float, ...] = (0.005,) * 3 + (0.03,) * 3 + (0.005,) * 3 + (0.03,) * 3


def _check_jacobian(J: ArrayLike, name: str) -> FloatArray:
    arr = check_array(J, name, shape=(None, 12))
    if arr.shape[0] < 9 or arr.shape[0] % 3:
        raise ValueError(f"{name} must have shape (3 n_x, 12) with n_x ≥ 3, got {arr.shape}")
    return arr


def _check_dx(dx: ArrayLike, rows: int) -> FloatArray:
    arr = np.asarray(dx, dtype=np.float64) if not isinstance(dx, np.ndarray) else dx
    if arr.ndim == 2:  # a rim displacement (n_x, 3): flatten row-major as eq1 does
        arr = check_array(arr, "dx", shape=(rows // 3, 3)).reshape(-1)
    return check_array(arr, "dx", shape=(rows,))


def broyden_update(
    J: ArrayLike,
    dx: ArrayLike,
    du: ArrayLike,
    *,
    gain: float = 1.0,
    min_step: float = MIN_STEP,
) -> FloatArray:
    """One Broyden update of the deformation Jacobian estimate (eq41).

    Parameters
    ----------
    J : array_like, shape (3 n_x, 12)
        The previous estimate ``Ĵ_{t−1}``.
    dx : array_like, shape (3 n_x,) or (n_x, 3)
        The measured rim displacement ``y_t = x_t − x_{t−1}``, metres (an ``(n_x, 3)``
        array is flattened row-major).
    du : array_like, shape (12,)
        The applied pose increment ``u_t = r_t − r_{t−1}``, metres and radians.
    gain : float, optional
        ``ε ∈ (0, 1]`` (default 1, the classic secant update).
    min_step : float, optional
        Skip the update when ``‖u_t‖₂ < min_step`` (default :data:`MIN_STEP` = 1e-6).

    Returns
    -------
    ndarray, shape (3 n_x, 12)
        ``Ĵ_t`` — a new array; a copy of ``J`` when the update is skipped.

    Raises
    ------
    ValueError
        Shapes that disagree, NaN or infinite entries, a gain outside ``(0, 1]``.
    """
    Jm = _check_jacobian(J, "J")
    y = _check_dx(dx, Jm.shape[0])
    u = check_array(du, "du", shape=(12,))
    eps = check_unit_interval(gain, "gain", open_low=True)
    min_step = check_positive(min_step, "min_step", allow_zero=True)
    uu = float(u @ u)
    if uu < min_step * min_step or uu == 0.0:
        return Jm.copy()
    out: FloatArray = Jm + np.outer((eps / uu) * (y - Jm @ u), u)
    return out


class BroydenJacobian:
    """The running Jacobian estimate ``Ĵ_t`` of eq41.

    Parameters
    ----------
    J0 : array_like, shape (3 n_x, 12)
        The initial estimate (for example from :func:`probe_jacobian`).
    gain : float, optional
        ``ε ∈ (0, 1]`` of eq41.  Default 0.5: each update moves half-way to the secant
        condition, which halves the variance a noisy tracker injects (the paper does not
        state its ``ε``).
    min_step : float, optional
        Commands with ``‖u‖₂`` below it leave the estimate unchanged (default
        :data:`MIN_STEP`).

    Attributes
    ----------
    n_updates : int
        Updates applied so far.
    n_skipped : int
        Updates skipped because the command was too small.
    """

    def __init__(self, J0: ArrayLike, *, gain: float = 0.5, min_step: float = MIN_STEP) -> None:
        self._J0 = _check_jacobian(J0, "J0").copy()
        self._J = self._J0.copy()
        self.gain = check_unit_interval(gain, "gain", open_low=True)
        self.min_step = check_positive(min_step, "min_step", allow_zero=True)
        self.n_updates = 0
        self.n_skipped = 0

    @property
    def J(self) -> FloatArray:
        """The current estimate ``Ĵ_t``, shape (3 n_x, 12) (a read-only view)."""
        view = self._J.view()
        view.flags.writeable = False
        return view

    @property
    def n_x(self) -> int:
        """Number of rim keypoints the estimate is for."""
        return int(self._J.shape[0]) // 3

    def update(self, dx: ArrayLike, du: ArrayLike) -> FloatArray:
        """Apply eq41 with the latest measured displacement and command.

        Parameters
        ----------
        dx : array_like, shape (3 n_x,) or (n_x, 3)
            ``y_t = x_t − x_{t−1}``, metres.
        du : array_like, shape (12,)
            ``u_t = r_t − r_{t−1}`` (use the *measured* pose change when the arm reports
            one: a saturated or refused command did not move the arm by ``u``).

        Returns
        -------
        ndarray, shape (3 n_x, 12)
            The new estimate (a copy).
        """
        u = check_array(du, "du", shape=(12,))
        y = _check_dx(dx, self._J.shape[0])
        if float(u @ u) < self.min_step * self.min_step or not np.any(u):
            self.n_skipped += 1
            return self._J.copy()
        self._J = broyden_update(self._J, y, u, gain=self.gain, min_step=self.min_step)
        self.n_updates += 1
        return self._J.copy()

    def reset(self, J0: ArrayLike | None = None) -> None:
        """Return to the initial estimate (or to a new one) and zero the counters.

        Parameters
        ----------
        J0 : array_like, shape (3 n_x, 12), optional
            The new initial estimate; default the one given at construction.
        """
        if J0 is not None:
            new = _check_jacobian(J0, "J0")
            if new.shape != self._J0.shape:
                raise ValueError(f"J0 must have shape {self._J0.shape}, got {new.shape}")
            self._J0 = new.copy()
        self._J = self._J0.copy()
        self.n_updates = 0
        self.n_skipped = 0

    def __repr__(self) -> str:
        return (
            f"BroydenJacobian(n_x={self.n_x}, gain={self.gain:.4g}, "
            f"n_updates={self.n_updates}, n_skipped={self.n_skipped})"
        )


def _observe(observe: Callable[[], ArrayLike], n_x: int | None, settle: int) -> FloatArray:
    for _ in range(settle):
        observe()
    x = check_ring(observe(), "observe()", n=n_x)
    return x.reshape(-1).copy()


def probe_jacobian(
    arm: DualArm,
    observe: Callable[[], ArrayLike],
    *,
    step: float | ArrayLike = DEFAULT_PROBE_STEP,
    settle: int = 0,
    min_motion: float = 0.5,
    return_tol: float = 1e-6,
    max_return_steps: int = 10,
    limits: SafetyLimits | None = None,
    guard: Callable[[FloatArray, FloatArray], FloatArray] | None = None,
    fallback: ArrayLike | None = None,
) -> FloatArray:
    """The initial Jacobian ``Ĵ_0`` from small ± motions of each degree of freedom.

    For each of the 12 entries ``k`` of the pose in turn the arm moves by ``+s_k e_k``, the
    rim is observed, the arm moves back, then by ``−s_k e_k``, observed, and back again;
    column ``k`` is the central difference ``(x⁺ − x⁻) / (r⁺_k − r⁻_k)`` with the
    *measured* poses (``arm.poses()``), so a partly executed motion still gives the
    right slope.  Finally the arm is stepped back to its starting pose.

    Parameters
    ----------
    arm : DualArm
        The two arms holding the bag; commanded only through ``step``.
    observe : callable
        ``observe() -> (n_x, 3)``: the current rim estimate, metres (for example the
        camera, perception and tracker wrapped in one call).
    step : float or array_like of 12 float, optional
        The probe motion ``s_k`` per pose entry, metres and radians (default
        :data:`DEFAULT_PROBE_STEP`: 5 mm and 0.03 rad).  A scalar applies to all 12.
    settle : int, optional
        Observations discarded after each motion before the one used (a tracker
        catching up; default 0).
    min_motion : float, optional
        Raise when the measured motion along ``k`` is below this fraction of the
        commanded ``2 s_k`` (the arm refused or saturated the probe; default 0.5).
    return_tol : float, optional
        Largest per-entry pose difference to the start accepted at the end (default
        1e-6 m or rad).
    max_return_steps : int, optional
        Corrective steps allowed to get back to the start (default 10).
    limits : SafetyLimits, optional
        The per-period limits of the loop's own commands: every probe, undo and return
        motion passes through :func:`~soibag.hardware.safety.saturate` first, so a
        probe never moves an arm further in one period than a command may, nor pulls
        the grasps past their distance limit.  A probe cut short on one side gives a
        one-sided difference (the slope uses the measured poses); default None sends
        the motions as they are (an arm that saturates itself).
    guard : callable, optional
        ``guard(u, r) -> u``: the loop's command guard (for example
        :meth:`soibag.loop.guards.CommandGuard.apply`, which keeps the grippers and the
        rim they hold clear of the object and the obstacles).  It chooses each entry's
        probe directions (see Notes); default None probes both directions.
    fallback : array_like, shape (3 n_x, 12), optional
        An estimate to keep for the entries that cannot be probed — both directions
        blocked by ``guard``, or ``limits`` leaving too little motion (a re-probe with a
        gripper wedged between obstacles, say): those columns are copied from it (logged)
        instead of being set to 0 or raising.  Default None: a blocked entry's column is
        0 and too little motion raises, as for a first probe, which has no estimate.

    Returns
    -------
    ndarray, shape (3 n_x, 12)
        ``Ĵ_0``; column ``k`` is the rim displacement per unit of pose entry ``k``.

    Notes
    -----
    *Directions.*  With a ``guard``, before probing entry ``k`` each direction ``±s_k e_k``
    is offered to it at the current pose: a direction the guard changes (beyond what
    ``limits`` alone do) would bring a gripper or its held rim too near the object or an
    obstacle, and is not sent.  Both clear: the central difference above.  One clear:
    a one-sided difference in that direction, against an observation at the start pose
    (``(x⁺ − x_0)/(r⁺_k − r_{0,k})``; the same two observations).  Neither (a gripper
    within the clearance of a wall cannot turn either way about it without swinging some
    of the rim it holds nearer): entry ``k`` is not probed, its column is 0 (logged; the
    guard would cut such commands too, and the Broyden updates learn it once the entry
    moves).  A grasp beside an obstacle is so never probed into it.

    The slope of a rotation entry uses the difference of the measured rotation vectors,
    which is the applied increment for small probes away from ``|φ| = π`` (where the
    rotation vector wraps).  Each motion is undone right after its observation, so a
    probe never accumulates more than one step away from the start.

    Raises
    ------
    ValueError
        A bad ``step`` or an observation that is not a finite ``(n_x, 3)`` ring (or
        changes size).
    RobotError
        A probe motion that was not executed, the limits leaving less than
        ``min_motion · s_k`` of motion along entry ``k`` in both directions together,
        or an arm that does not return to its start.  On any error the arm is stopped
        (``arm.stop()``) before it propagates.
    """
    if not isinstance(arm, DualArm):
        raise TypeError(f"arm must implement DualArm, got {type(arm).__name__}")
    if not callable(observe):
        raise TypeError("observe must be a zero-argument callable returning the rim (n_x, 3)")
    steps = np.asarray(step, dtype=np.float64)
    s = np.full(12, check_positive(float(steps), "step")) if steps.ndim == 0 else None
    if s is None:
        s = check_array(steps, "step", shape=(12,))
        if np.any(s <= 0.0):
            raise ValueError(f"step must be positive, got {s.tolist()}")
    settle = check_int(settle, "settle", minimum=0)
    min_motion = check_unit_interval(min_motion, "min_motion")
    return_tol = check_positive(return_tol, "return_tol")
    max_return_steps = check_int(max_return_steps, "max_return_steps", minimum=0)
    if limits is not None and not isinstance(limits, SafetyLimits):
        raise TypeError(f"limits must be a SafetyLimits or None, got {type(limits).__name__}")
    if guard is not None and not callable(guard):
        raise TypeError(f"guard must be a callable guard(u, r) -> u, got {type(guard).__name__}")

    def send(u: FloatArray) -> FloatArray:
        if limits is not None:
            u = saturate(u, limits, check_array(arm.poses(), "arm.poses()", shape=(12,)))
        arm.step(u)
        return u

    def clear(u: FloatArray) -> bool:
        """The guard leaves the (limited) probe motion ``u`` as it is."""
        if guard is None:
            return True
        r = check_array(arm.poses(), "arm.poses()", shape=(12,))
        want = u if limits is None else saturate(u, limits, r)
        got = np.asarray(guard(u, r), dtype=np.float64)
        return got.shape == (12,) and bool(np.allclose(got, want, rtol=1e-9, atol=1e-12))

    try:
        r0 = check_array(arm.poses(), "arm.poses()", shape=(12,)).copy()
        n_x = _observe(observe, None, settle).size // 3
        keep = None if fallback is None else check_array(fallback, "fallback",
                                                         shape=(3 * n_x, 12))  # fmt: skip
        J = np.empty((3 * n_x, 12))
        for k in range(12):
            e = np.zeros(12)
            e[k] = s[k]
            signs = [sign for sign in (1.0, -1.0) if clear(sign * e)]
            if not signs:  # not probed: the guard would cut its commands as well
                logger.warning(
                    "probe of pose entry %d skipped: both directions would bring a gripper "
                    "or the rim it holds too near the object or an obstacle (its column is "
                    "%s until the Broyden updates learn it)",
                    k, "0" if keep is None else "the previous estimate's",
                )  # fmt: skip
                J[:, k] = 0.0 if keep is None else keep[:, k]
                continue
            if len(signs) == 1:
                logger.info("probe of pose entry %d: one-sided (%+g), the other side is "
                            "blocked", k, signs[0])  # fmt: skip
            samples: list[tuple[FloatArray, float]] = []
            allowed = 0.0  # the motion along k the limits let through, both sides
            if len(signs) == 1:  # the start pose as the other side
                r = check_array(arm.poses(), "arm.poses()", shape=(12,))
                samples.append((_observe(observe, n_x, settle), float(r[k])))
            for sign in signs:
                u = send(sign * e)
                allowed += sign * float(u[k])
                r = check_array(arm.poses(), "arm.poses()", shape=(12,))
                samples.append((_observe(observe, n_x, settle), float(r[k])))
                send(-u)
            if signs == [1.0]:  # [start, +]
                (xm, rm), (xp, rp) = samples
            else:  # [+, −] or [−, start]
                (xp, rp), (xm, rm) = samples
            moved = rp - rm
            if not allowed >= min_motion * s[k] and keep is not None:
                logger.info("probe of pose entry %d: the limits allow only %.3g of motion; "
                            "the estimate's column kept", k, allowed)  # fmt: skip
                J[:, k] = keep[:, k]
                continue
            if not allowed >= min_motion * s[k]:
                raise RobotError(
                    f"probe of pose entry {k} ({_ENTRIES[k]}): the safety limits allow only "
                    f"{allowed:.3g} of motion (the probe asks {2.0 * s[k]:.3g})"
                    + _workspace_note(limits, r0, k)
                )
            if not moved >= min_motion * allowed:
                note = _workspace_note(limits, r0, k)
                raise RobotError(
                    f"probe of pose entry {k} ({_ENTRIES[k]}) moved {moved:.3g} instead of "
                    f"{allowed:.3g}: "
                    + (note.removeprefix(": ") if note else
                       "the arm refused or saturated it (lower step or check the limits)")
                )  # fmt: skip
            J[:, k] = (xp - xm) / moved
        _return_to(send, arm, r0, s, return_tol, max_return_steps)
    except BaseException:
        arm.stop()
        raise
    logger.debug("probe_jacobian: |J|_F = %.4g", float(np.linalg.norm(J)))
    return J


#: What each entry of the pose vector ``r`` (12,) is, for messages.
_ENTRIES: tuple[str, ...] = tuple(
    f"{side} {what}" for side in ("left", "right")
    for what in ("x", "y", "z", "rotation x", "rotation y", "rotation z")
)  # fmt: skip


def _workspace_note(limits: SafetyLimits | None, r0: FloatArray, k: int) -> str:
    """Why ``limits`` cut the probe of entry ``k`` from ``r0``: that coordinate starts
    outside the workspace ("" if it does not)."""
    if limits is None or k % 6 >= 3:  # a rotation entry: no workspace
        return ""
    side, axis = ("left", "right")[k // 6], "xyz"[k % 6]
    outside = [w for w in limits.outside_workspace(r0) if w.startswith(f"the {side} tool "
               f"point's {axis} ")]  # fmt: skip
    if not outside:
        return ""
    return (
        f": {'; '.join(outside)} (SafetyLimits.workspace_min/max); an arm outside the "
        "workspace may only move back into it, so the probe's return motion was cut.  "
        "Start the grasps inside the workspace, or give limits whose workspace holds "
        "them (LoopConfig.guards.limits)"
    )


def _return_to(
    send: Callable[[FloatArray], FloatArray],
    arm: DualArm,
    r0: FloatArray,
    s: FloatArray,
    tol: float,
    max_steps: int,
) -> None:
    """Step the arm back to ``r0`` in moves no larger than the probe steps (``send``)."""
    for _ in range(max_steps):
        err = r0 - check_array(arm.poses(), "arm.poses()", shape=(12,))
        if float(np.max(np.abs(err))) <= tol:
            return
        send(np.clip(err, -s, s))
    off = float(np.max(np.abs(r0 - check_array(arm.poses(), "arm.poses()", shape=(12,)))))
    if off > tol:
        raise RobotError(
            f"probe_jacobian: the arm did not return to its start within {max_steps} "
            f"corrective steps (off by {off:.3g})"
        )
