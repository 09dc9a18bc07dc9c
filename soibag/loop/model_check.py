"""The model check: is the Jacobian estimate still predicting the plant?

A trust-region ratio over the last ``window`` commands: the improvement of the mean
keypoint distance to each command's own target that the rim made, over the improvement
``Ĵ u`` predicted.  A rim deforms very differently slack and near taut, and the Broyden
update (eq41), correcting one direction a step, can keep promising progress in a
direction that makes none or goes back; when it does, the estimate is re-probed.  A
probe is a noisy local slope, so a re-probed estimate replaces the current one only if
it explains the window's measured motions better (eq41's secant condition).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag.broyden import BroydenJacobian
from soibag.errors import ControlFault
from soibag.loop.fields import config_field, validate_fields
from soibag.loop.targets import mean_distance

__all__ = ["JacobianConfig", "ModelCheck", "ModelCheckConfig"]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)


@dataclass(frozen=True, repr=False)
class ModelCheckConfig:
    """The model check: is the Jacobian estimate still predicting the plant?

    Over the last ``window`` commands, the improvement of the mean keypoint distance to
    each command's own target that the rim made is compared with the improvement
    ``Ĵ u`` predicted (a trust-region ratio); a ratio below ``min_agreement`` asks for a
    re-probe.  The same window of measured motions is the evidence a re-probed estimate
    must explain better to be taken.

    Parameters
    ----------
    window : int, optional
        Commands in the window, control periods.
    min_agreement : float, optional
        Least realised over predicted improvement, in [0, 1).
    min_predicted : float, optional
        A window whose predicted improvement adds up to less than this is tracking noise
        and is not judged, m.
    max_reprobes : int, optional
        Re-probes per run (0 never re-probes), probes.
    """

    window: int = config_field(15, "control periods", "count")
    min_agreement: float = config_field(0.25, "ratio", "fraction")
    min_predicted: float = config_field(0.01, "m", "positive")
    max_reprobes: int = config_field(3, "probes", "count0")

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        validate_fields(self, "model")


@dataclass(frozen=True, repr=False)
class JacobianConfig:
    """The deformation Jacobian: its probe and its Broyden update (eq41).

    Parameters
    ----------
    probe_translation : float, optional
        Size of each translational probing motion of
        :func:`~soibag.broyden.probe_jacobian`, m.
    probe_rotation : float, optional
        Size of each rotational probing motion, rad.
    broyden_gain : float, optional
        Gain ``ε`` of eq41, in (0, 1].
    broyden_min_step : float, optional
        No update when the measured pose change ``‖Δr‖`` is below this (a motion smaller
        than the tracking noise teaches only noise), m and rad alike.
    """

    probe_translation: float = config_field(0.005, "m", "positive")
    probe_rotation: float = config_field(0.03, "rad", "positive")
    broyden_gain: float = config_field(0.5, "gain", "gain")
    broyden_min_step: float = config_field(0.002, "m and rad", "positive")

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        validate_fields(self, "jacobian")


class ModelCheck:
    """The window of predictions and motions that judges a Jacobian estimate.

    It also holds the estimate itself (:attr:`jacobian`, eq41) and the rim and pose of
    the last command, so that each step's measured motion both updates the estimate and
    enters the window.

    Parameters
    ----------
    config : ModelCheckConfig
        The window, the least agreement, the noise floor and the re-probe budget.
    jacobian : JacobianConfig, optional
        The Broyden gain and least step.
    n_x : int, optional
        Keypoints of the rim (the estimate is ``(3 n_x, 12)``); 0 checks no shape.

    Attributes
    ----------
    wants_probe : bool
        The estimate has stopped predicting the plant: re-probe it.
    n_reprobes : int
        Re-probes asked for so far.
    jacobian : BroydenJacobian or None
        The estimate (None before :meth:`set`).
    """

    def __init__(
        self, config: ModelCheckConfig, jacobian: JacobianConfig | None = None, n_x: int = 0
    ) -> None:
        self.config = config
        self.jacobian_config = JacobianConfig() if jacobian is None else jacobian
        self.shape = (3 * n_x, 12)
        self.jacobian: BroydenJacobian | None = None
        self._prev: tuple[FloatArray, FloatArray] | None = None  # (x, r) of the last command
        self.wants_probe = False
        self.n_reprobes = 0
        # (predicted error after the command, the error it started from, its target)
        self._pending: tuple[float, float, FloatArray] | None = None
        self._agreement: list[tuple[float, float]] = []  # (predicted, realised) gains
        self._motions: list[tuple[FloatArray, FloatArray]] = []  # (Δx flat, Δr)

    def _checked(self, J: ArrayLike, what: str) -> FloatArray:
        a = np.asarray(J, dtype=np.float64)
        if a.ndim != 2 or (self.shape[0] and a.shape != self.shape):
            raise ControlFault(f"{what} has shape {a.shape}, expected {self.shape}")
        if not np.all(np.isfinite(a)):
            raise ControlFault(f"{what} holds NaN or infinite values")
        return a

    def set(self, J0: ArrayLike) -> None:
        """Start the Broyden estimate from ``J0`` (3 n_x, 12), m per m or rad.

        No Broyden update spans the motions made before (a probe's), and the request and
        the prediction window are cleared.

        Raises
        ------
        ControlFault
            Wrong shape or not finite.
        """
        jc = self.jacobian_config
        J = self._checked(J0, "the Jacobian")
        self.jacobian = BroydenJacobian(J, gain=jc.broyden_gain, min_step=jc.broyden_min_step)
        self._prev = None
        self.restart()

    def offer(self, J: ArrayLike) -> bool:
        """Take a re-probed estimate only if it explains the window's motions better.

        ``J`` replaces the estimate (as :meth:`set`) only if its residual over the
        measured motions, ``Σ_t ‖Δx_t − J Δr_t‖`` (eq41's secant condition), is no larger
        than the current estimate's (:meth:`residuals`).  Either way the request is
        cleared, the window restarts and no Broyden update spans the probe.

        Returns
        -------
        bool
            True if ``J`` was taken.

        Raises
        ------
        ControlFault
            Wrong shape or not finite, or no current estimate.
        """
        Jn = self._checked(J, "the Jacobian")
        if self.jacobian is None:
            raise ControlFault("no current Jacobian estimate: call set_jacobian() first")
        new, cur = self.residuals(Jn, np.asarray(self.jacobian.J, dtype=np.float64))
        take = new <= cur
        logger.info("re-probed Jacobian: residual over the last %d motions %.1f mm vs %.1f mm: %s",
                    self.n_motions, new * 1e3, cur * 1e3,
                    "taken" if take else "kept the current estimate")  # fmt: skip
        if take:
            self.set(Jn)
        else:
            self._prev = None
            self.restart()
        return take

    def update(self, x: FloatArray, r: FloatArray) -> FloatArray:
        """The estimate after the motion since the last command, then the check on ``x``.

        Parameters
        ----------
        x : ndarray, shape (n_x, 3)
            The rim now, m.
        r : ndarray, shape (12,)
            The pose now, m and rad.

        Returns
        -------
        ndarray, shape (3 n_x, 12)
            ``Ĵ_t``.

        Raises
        ------
        ControlFault
            No estimate yet, or it went bad.
        """
        if self.jacobian is None:
            raise ControlFault("no Jacobian estimate: call set_jacobian() first")
        if self._prev is not None:
            dx, dr = (x - self._prev[0]).ravel(), r - self._prev[1]
            self.add_motion(dx, dr)
            self.jacobian.update(dx, dr)
        J = self._checked(self.jacobian.J, "the Jacobian estimate")
        self.check(x)
        return J

    def sent(self, x: FloatArray, r: FloatArray, J: FloatArray, u: FloatArray,
             target: FloatArray) -> None:  # fmt: skip
        """Record the command ``u`` sent from rim ``x`` at pose ``r`` toward ``target``."""
        self.expect(x, x + (J @ u).reshape(-1, 3), target)
        self._prev = (x, r)

    @property
    def n_motions(self) -> int:
        """Measured motions in the window (the evidence of :meth:`residuals`)."""
        return len(self._motions)

    def restart(self) -> None:
        """A new estimate: clear the request and the prediction window (not the motions)."""
        self.wants_probe = False
        self._pending = None
        self._agreement = []

    def add_motion(self, dx: FloatArray, dr: FloatArray) -> None:
        """Record one measured motion: rim change (3 n_x,) m, pose change (12,) m and rad."""
        self._motions = [*self._motions, (dx, dr)][-self.config.window :]

    def expect(self, x: FloatArray, predicted: FloatArray, target: FloatArray) -> None:
        """Record what the command just sent should do.

        Parameters
        ----------
        x : ndarray, shape (n_x, 3)
            The rim when the command was computed, m.
        predicted : ndarray, shape (n_x, 3)
            ``x + Ĵ u``, m.
        target : ndarray, shape (n_x, 3)
            The command's first target, m.
        """
        t = target[None]
        self._pending = (
            float(mean_distance(predicted, t, check=False)[0]),
            float(mean_distance(x, t, check=False)[0]),
            target.copy(),
        )

    def check(self, x: FloatArray) -> bool:
        """Judge the last command on the rim it produced; True when a re-probe is asked.

        Parameters
        ----------
        x : ndarray, shape (n_x, 3)
            The rim now, m.
        """
        cfg = self.config
        if self._pending is None:
            return False
        predicted, start, target = self._pending
        self._pending = None
        realised = start - float(mean_distance(x, target[None], check=False)[0])
        self._agreement.append((start - predicted, realised))
        if len(self._agreement) < cfg.window:
            return False
        self._agreement = self._agreement[-cfg.window :]
        p = sum(a for a, _ in self._agreement)
        q = sum(b for _, b in self._agreement)
        if (
            p > cfg.min_predicted
            and q < cfg.min_agreement * p
            and self.n_reprobes < cfg.max_reprobes
        ):
            self.wants_probe = True
            self.n_reprobes += 1
            self._agreement = []
            logger.info(
                "the Jacobian estimate promised %.1f mm, the rim moved %.1f mm: re-probing",
                p * 1e3,
                q * 1e3,
            )
            return True
        return False

    def residuals(self, J_new: FloatArray, J_old: FloatArray) -> tuple[float, float]:
        """``Σ_t ‖Δx_t − J Δr_t‖`` over the window's motions for two estimates, m.

        Parameters
        ----------
        J_new, J_old : ndarray, shape (3 n_x, 12)
            The re-probed and the current estimate.

        Returns
        -------
        new, old : float
            Both residuals (0, 0 with no motion recorded).
        """
        if not self._motions:
            return 0.0, 0.0
        dx = np.stack([m[0] for m in self._motions])
        dr = np.stack([m[1] for m in self._motions])
        new = float(np.linalg.norm(dx - dr @ J_new.T, axis=1).sum())
        old = float(np.linalg.norm(dx - dr @ J_old.T, axis=1).sum())
        return new, old
