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
from numpy.typing import NDArray

from soibag._format import summary_repr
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

    Parameters
    ----------
    config : ModelCheckConfig
        The window, the least agreement, the noise floor and the re-probe budget.

    Attributes
    ----------
    wants_probe : bool
        The estimate has stopped predicting the plant: re-probe it.
    n_reprobes : int
        Re-probes asked for so far.
    """

    def __init__(self, config: ModelCheckConfig) -> None:
        self.config = config
        self.wants_probe = False
        self.n_reprobes = 0
        # (predicted error after the command, the error it started from, its target)
        self._pending: tuple[float, float, FloatArray] | None = None
        self._agreement: list[tuple[float, float]] = []  # (predicted, realised) gains
        self._motions: list[tuple[FloatArray, FloatArray]] = []  # (Δx flat, Δr)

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
            float(mean_distance(predicted, t)[0]),
            float(mean_distance(x, t)[0]),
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
        realised = start - float(mean_distance(x, target[None])[0])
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
