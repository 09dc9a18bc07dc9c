"""What the supervisor's phases share: :class:`LoopState`."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from soibag.ellipse_fit import BaggingSOI
from soibag.errors import ControlFault
from soibag.geometry import points_in_polygon, polygon_distance
from soibag.loop.config import LoopConfig
from soibag.loop.judge import (
    BaggingVerdict,
    JudgeConfig,
    Outcome,
    clearance_bound,
    judge_bagging,
)
from soibag.loop.targets import gate_ceiling, mean_distance, realigned, vertical_rise
from soibag.planning import SOIPlan

__all__ = ["LoopState"]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Judgement:
    """The inputs of one success test asked for by :meth:`LoopState.judge_later`."""

    x: FloatArray
    seen: NDArray[np.bool_] | None
    penetration: float
    stretch: float
    judge: JudgeConfig
    perimeter: float | None


@dataclass
class LoopState:
    """What the phases share: the task's geometry, the plan and the rim's place on it.

    Build one with :meth:`LoopState.start`; :meth:`observe` brings it up to date with
    each tracked rim.  The fields below ``plan`` are derived per step or per plan.

    Attributes
    ----------
    config : LoopConfig
    bottom : ndarray, shape (n_v, 3)
        The object's bottom outline ``V``, m.
    gamma : float
        ``γ`` of the task, m.
    horizon : int
        Targets per step.
    soi : BaggingSOI
        ``x†`` and ``x*``.
    plan : SOIPlan or None
        The path ``G`` (None for the servo supervisor).
    x : ndarray of shape (n_x, 3), or None
        The last rim observed, m.
    path : ndarray of shape (K, n_x, 3), or None
        ``G`` now: re-aligned to the rim, placed, risen vertically above the ceiling, m
        (the servo supervisor: ``x†`` and ``x*``).
    index : int
        The current waypoint of ``path``.
    offset : ndarray, shape (3,)
        The placement's horizontal shift of ``G``, m.
    placed : bool
        The rim was placed under this plan (the gate's fallback).
    encircles : bool
        The gate is open.
    ceiling : float
        The mean height the held rim may rise to, m (:func:`~soibag.loop.targets.gate_ceiling`).
    cap : int
        The last waypoint the rim may follow while the gate is shut.
    low_goal : ndarray of shape (n_x, 3), or None
        ``x†`` lowered to the ceiling while the gate is shut, m (None when open).
    lift : float
        The goal's extra lift, m.
    centred : tuple of (ndarray, float), or None
        The re-centred goal (n_x, 3), m, and the lift when it was made.
    error : float
        Mean keypoint distance to the current target, m.
    goal_error : float
        Mean keypoint distance to the goal, m.
    verdict : BaggingVerdict or None
        The success test's last judgement at the goal (a property: a judgement asked
        for with :meth:`judge_later` is computed when first read).
    estimate_verdict : BaggingVerdict or None
        The same test on the tracked rim taken whole (its unseen keypoints where the
        tracker put them): the best estimate, which decides the goal's lift and
        re-centring — motions that are safe to try — while only :attr:`verdict` can end
        the run bagged (a property, as :attr:`verdict`).
    max_penetration : float
        Deepest a rim was inside the object so far, m.
    max_stretch : float
        Largest rim stretch so far.
    n_skips, n_centred, n_replans : int
        Waypoints skipped, goals re-centred, re-plans so far.
    outcome : Outcome or None
        Set by the phase that ended the run.
    planned_clearance : float
        How far the outline lies inside the plan's ``x†``, m: the gate opens at
        ``gate.fraction`` of it (set by :meth:`new_plan`).
    perimeter : float or None
        The rim's length ``ω``, m: the success test bounds the arcs the camera did not
        see with it (:func:`~soibag.loop.judge.hidden_arcs`).
    observed : ndarray of bool, shape (n_x,), or None
        Which keypoints of the last rim had data (None: all, as for a caller's estimate).
    surface : callable or None
        The object's signed distance (N, 3) -> (N,), m: a rim cannot pass through the
        object, which bounds where an unseen arc can be.
    """

    config: LoopConfig
    bottom: FloatArray
    gamma: float
    horizon: int
    soi: BaggingSOI
    plan: SOIPlan | None = None
    x: FloatArray | None = None
    path: FloatArray | None = None  # G now: re-aligned, placed, risen (K, n_x, 3)
    index: int = 0
    offset: FloatArray = field(default_factory=lambda: np.zeros(3))
    placed: bool = False
    encircles: bool = False
    ceiling: float = math.inf
    cap: int = 0
    low_goal: FloatArray | None = None  # x† under the shut gate, or None when open
    lift: float = 0.0
    centred: tuple[FloatArray, float] | None = None  # (goal, lift then)
    error: float = math.inf  # to the current target, m
    goal_error: float = math.inf  # to the goal, m
    _verdicts: tuple[BaggingVerdict, BaggingVerdict] | None = field(
        default=None, init=False, repr=False
    )
    _pending: _Judgement | None = field(default=None, init=False, repr=False)
    max_penetration: float = 0.0
    max_stretch: float = -math.inf
    n_skips: int = 0
    n_centred: int = 0
    n_replans: int = 0
    outcome: Outcome | None = None  # set by a terminal phase
    planned_clearance: float = field(default=math.inf, init=False)
    perimeter: float | None = None
    observed: NDArray[np.bool_] | None = None
    surface: Callable[[FloatArray], FloatArray] | None = None

    @classmethod
    def start(
        cls,
        config: LoopConfig,
        bottom: FloatArray,
        gamma: float,
        horizon: int,
        soi: BaggingSOI,
        *,
        perimeter: float | None = None,
        surface: Callable[[FloatArray], FloatArray] | None = None,
    ) -> LoopState:
        """A state before the first rim, with no plan (``perimeter``: the rim's ``ω``, m;
        ``surface``: the object's signed distance)."""
        return cls(config, np.asarray(bottom, dtype=np.float64), float(gamma), int(horizon), soi,
                   perimeter=perimeter, surface=surface)  # fmt: skip

    def new_plan(self, plan: SOIPlan) -> None:
        """Take a (new) plan: the rim's place on it, the placement and the goal start afresh."""
        self.plan = plan
        self.index = 0
        self.offset = np.zeros(3)
        self.placed = False
        self.encircles = False
        self.lift = 0.0
        self.centred = None
        self.planned_clearance = polygon_distance(
            self.bottom[:, :2], plan.pre_bagging[-1][:, :2], check=False
        )

    @property
    def n_pre(self) -> int:
        """Waypoints of the pre-bagging stage (``x†`` is ``G[n_pre − 1]``)."""
        return 0 if self.plan is None else int(self.plan.pre_bagging.shape[0])

    def judge(self, x: FloatArray) -> BaggingVerdict:
        """The success test on ``x`` with the run's worst penetration and stretch, its
        unseen keypoints (:attr:`observed`) judged by where their arcs could be."""
        self.judge_later(x)
        verdict = self.verdict
        assert verdict is not None  # just asked for
        return verdict

    def judge_later(self, x: FloatArray) -> None:
        """Ask for :meth:`judge` on ``x``, computed when :attr:`verdict`,
        :attr:`estimate_verdict` or :meth:`bagged_with_margin` first needs it.

        The test's inputs (the rim, the seen keypoints, the worst penetration and
        stretch, the margins) are taken now, so the judgement is the one :meth:`judge`
        would make now, whenever it is computed; a later call replaces it.  At the goal
        most steps need none: the rim is still rising to the height the test asks for
        (:meth:`bagged_with_margin` knows that from
        :func:`~soibag.loop.judge.clearance_bound`).
        """
        seen = self.observed
        if seen is not None and (self.perimeter is None or seen.shape != (x.shape[0],)):
            seen = None
        self._pending = _Judgement(
            x.copy(), None if seen is None else seen.copy(), self.max_penetration,
            self.max_stretch, self.config.judge, self.perimeter,
        )  # fmt: skip
        self._verdicts = None

    def _judged(self) -> tuple[BaggingVerdict, BaggingVerdict] | None:
        p = self._pending
        if p is not None:
            j = p.judge
            sure = judge_bagging(
                p.x, self.bottom, gamma=self.gamma, penetration=p.penetration,
                stretch=p.stretch, penetration_tol=j.penetration_tol,
                max_stretch=j.max_stretch, enclose_margin=j.enclose_margin, observed=p.seen,
                perimeter=p.perimeter, length_tol=j.length_tol, surface=self.surface,
            )  # fmt: skip
            best = sure
            if p.seen is not None and not bool(np.all(p.seen)):
                best = judge_bagging(
                    p.x, self.bottom, gamma=self.gamma, penetration=p.penetration,
                    stretch=p.stretch, penetration_tol=j.penetration_tol,
                    max_stretch=j.max_stretch, enclose_margin=j.enclose_margin,
                )  # fmt: skip
            self._verdicts, self._pending = (sure, best), None
        return self._verdicts

    @property
    def verdict(self) -> BaggingVerdict | None:
        """The success test's last judgement at the goal (None: none asked for yet)."""
        both = self._judged()
        return None if both is None else both[0]

    @property
    def estimate_verdict(self) -> BaggingVerdict | None:
        """The same test on the tracked rim taken whole (None: none asked for yet)."""
        both = self._judged()
        return None if both is None else both[1]

    @property
    def clearance_goal(self) -> float:
        """The lowest point's height above the bottom that ends the run bagged, m."""
        return 0.5 * self.gamma + self.config.goal.clearance_margin

    def bagged_with_margin(self) -> bool:
        """The last verdict holds and its lowest point is ``clearance_goal`` up."""
        p = self._pending
        if p is not None and (
            clearance_bound(p.x, self.bottom, p.seen, check=False) < self.clearance_goal
        ):
            return False  # not high enough, whatever the test says: it need not be computed
        v = self.verdict
        return v is not None and v.success and v.clearance >= self.clearance_goal

    def goal(self) -> FloatArray:
        """The goal now: ``x*`` of ``G`` (or its re-centred shape) raised by the lift."""
        if self.centred is not None:
            shape, lift0 = self.centred
            moved: FloatArray = shape + np.array([0.0, 0.0, self.lift - lift0])
            return moved
        if self.path is None:  # pragma: no cover - observe() sets it
            raise RuntimeError("no path: observe() a rim first")
        out: FloatArray = self.path[-1] + np.array([0.0, 0.0, self.lift])
        return out

    def encircling(self, x: FloatArray) -> bool:
        """The gate's test on ``x`` (with hysteresis); True with the gate off."""
        gate = self.config.gate
        if not gate.enabled or self.plan is None:
            return True
        v, ring = self.bottom[:, :2], x[:, :2]
        if not bool(np.all(points_in_polygon(v, ring, check=False))):
            return False
        if self.encircles:
            return True  # once open, the gate shuts only when a vertex is out
        return polygon_distance(v, ring, check=False) >= gate.fraction * self.planned_clearance

    def _set_path(self, x: FloatArray) -> FloatArray:
        plan = self.plan
        if plan is None:  # pragma: no cover - the path supervisor plans first
            raise RuntimeError("no plan")
        cfg = self.config
        self.ceiling = gate_ceiling(
            float(self.bottom[:, 2].min()), x, cfg.gate.clearance, check=False
        )
        G = plan.waypoints
        if cfg.path.realign_targets:
            G = realigned(G, x, self.index)
        if np.any(self.offset):
            G = G + self.offset
        if cfg.gate.enabled:
            G = vertical_rise(G, self.n_pre, self.ceiling, check=False)
        self.path = G
        return G

    def observe(self, x: FloatArray, replan: Callable[[FloatArray], SOIPlan]) -> bool:
        """Bring the path, the index and the gate up to date with the rim ``x``.

        Parameters
        ----------
        x : ndarray, shape (n_x, 3)
            The tracked rim, m.
        replan : callable
            ``replan(x) -> SOIPlan``, called when the rim strayed ``replan_distance``
            from every remaining waypoint (at most ``max_replans`` times).

        Returns
        -------
        bool
            Whether it re-planned.

        Raises
        ------
        ControlFault
            The rim strayed once more after the last re-plan allowed.
        """
        cfg = self.config
        self.x = x
        G = self._set_path(x)
        remaining = mean_distance(x, G[self.index :], check=False)
        replanned = float(remaining.min()) > cfg.path.replan_distance
        if replanned:
            if self.n_replans >= cfg.path.max_replans:
                raise ControlFault(
                    f"the rim strayed {float(remaining.min()) * 100:.1f} cm from the path "
                    f"after {self.n_replans} re-plans"
                )
            self.n_replans += 1
            logger.info("rim strayed from the path: re-planning (%d)", self.n_replans)
            self.new_plan(replan(x))
            G = self._set_path(x)
            remaining = mean_distance(x, G, check=False)
        K = G.shape[0]
        near = int(np.argmin(remaining[: cfg.path.lookahead + 1]))
        self.index += near
        err = float(remaining[near])
        if err < cfg.path.waypoint_tol and self.index < K - 1:
            self.index += 1
            err = float(mean_distance(x, G[self.index : self.index + 1], check=False)[0])
        self.encircles = self.encircling(x)
        self.low_goal, self.cap = None, K - 1
        if cfg.gate.enabled and not self.encircles:
            xd = G[self.n_pre - 1]
            self.low_goal = xd + np.array(
                [0.0, 0.0, min(0.0, self.ceiling - float(xd[:, 2].mean()))]
            )
            above = np.nonzero(G[:, :, 2].mean(axis=1) > self.ceiling)[0]
            self.cap = max(int(above[0]) - 1, 0) if above.size else K - 1
        self.goal_error = float(mean_distance(x, self.goal()[None], check=False)[0])
        self.error = err
        return replanned

    @property
    def held_by_gate(self) -> bool:
        """The gate is shut and the rim has come up to its cap."""
        return self.low_goal is not None and self.index >= self.cap

    @property
    def at_last_waypoint(self) -> bool:
        """The index is at ``G``'s last waypoint."""
        return self.path is not None and self.index >= self.path.shape[0] - 1

    def hold(self, targets: FloatArray) -> FloatArray:
        """``targets`` (n_x, 3) repeated over the horizon."""
        return np.repeat(targets[None], self.horizon, axis=0)
