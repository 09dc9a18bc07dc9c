"""The bag's perimeter in the loop: measured when unknown, checked when given.

:class:`~soibag.loop.task.BaggingTask` takes the perimeter ``ω`` or ``None``.  The
loop's policy (:class:`PerimeterConfig`, carried out by
:class:`~soibag.loop.controller.BaggingController`):

1. **At the first frame** (the grasps apart, as the run starts) the perimeter is
   measured (:func:`soibag.perimeter.measure_perimeter`): on a frame that shows at least
   80 % of the rim, from the length of a ring registered to it (``"ring"``, ±1 %);
   on a partly hidden one, from the hanging rim's curve fitted to the visible arcs with
   its length free (``"arc_fit"``, ±2.5–5 %, and biased by up to 7 % on some views).

   * ``perimeter=None``: the measurement is used (``source="measured"``), or, when the
     view does not allow one, the run is refused before anything moves:
     ``ControlFault("cannot measure the perimeter: the first frame shows 31% of the
     rim …", kind="poor_view")``.
   * A given perimeter is checked against it (:func:`inconsistent`: more than
     ``tolerance`` of ``ω`` *and* more than three of the measurement's uncertainties
     apart).  An inconsistent one is reported — a :class:`~soibag.errors.
     PerimeterWarning` and a log line, and an event in the report.  A ``"ring"``
     measurement replaces it (``source="corrected"``).  An ``"arc_fit"`` one does not
     overrule the user on its own (``action="disputed"``): the given value stands unless
     the first frame cannot be completed with it (:func:`~soibag.spr_gmm.complete_ring`
     refuses a view that shows no rim of that length), in which case the loop retries
     with the measurement (``"corrected"``).  A consistent or unmeasurable check leaves
     the given value (``"consistent"``, ``"unchecked"``).

2. **While running**, each frame that shows at least ``min_visible`` (80 %) of the rim
   adds its tracked rim's length (:func:`soibag.perimeter.tracked_rim_length`) to
   :class:`PerimeterMonitor`; after ``min_frames`` such frames their median is a
   measurement to about 1 % (the 32-keypoint ring reads 0.5–1 % short).  When the
   perimeter in use is inconsistent with it (the same test), the loop switches to it: a
   given perimeter is reported as wrong (:class:`~soibag.errors.PerimeterWarning`), a
   measured one is refined (logged).  The bagging SOI is recomputed with the new ``ω``
   and — if the rim does not yet encircle the object and the supervisor follows a plan —
   ``G`` is re-planned from the tracked rim (not counted against ``path.max_replans``);
   later, only the SOI's perimeter, the tracker and the success test's stretch change.
   At most ``max_switches`` switches a run.  A rim that an object hides from the camera
   for the whole run (a wide object at a hard start) is never seen whole: the perimeter
   then stays as the first frame left it.

Every measurement and decision is kept (:attr:`BaggingController.perimeter_events`) and
written to the run's record; :class:`~soibag.loop.record.BaggingReport` says which
perimeter the run ended with and where it came from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from soibag._format import summary_repr
from soibag.loop.fields import config_field, validate_fields
from soibag.perimeter import TRACKED_MIN_VISIBLE, PerimeterMeasurement, tracked_rim_length

__all__ = [
    "PerimeterConfig",
    "PerimeterEvent",
    "PerimeterMonitor",
    "describe_switch",
    "inconsistent",
    "nan_if_none",
]

#: Least relative uncertainty of a tracked-rim measurement (the tracker's own bias).
TRACKED_FLOOR = 0.005


@dataclass(frozen=True, repr=False)
class PerimeterConfig:
    """How the loop measures and checks the bag's perimeter (:mod:`soibag.loop.perimeter`).

    Parameters
    ----------
    check_first_frame : bool, optional
        Measure the perimeter at the first frame even when the task gives it, and check
        the given value (always measured when the task gives None).
    monitor : bool, optional
        Measure it on well-seen tracked rims while running, and switch to the
        measurement when the perimeter in use is inconsistent with it.
    tolerance : float, optional
        A perimeter in use that differs from a measurement by more than this share of
        itself (and by more than three of the measurement's uncertainties) is
        inconsistent with it, ratio (a "few per cent": 0.03).
    min_visible : float, optional
        Least visible fraction of a frame whose tracked rim counts, ratio.
    min_frames : int, optional
        Well-seen frames before the monitor's median counts, frames.
    window : int, optional
        The monitor's median is over the last this many well-seen frames, frames.
    replan : bool, optional
        Re-plan ``G`` after a switch while the rim does not yet encircle the object.
    max_switches : int, optional
        Most switches of the perimeter in use in one run, switches.
    """

    check_first_frame: bool = config_field(True, "flag", "flag")
    monitor: bool = config_field(True, "flag", "flag")
    tolerance: float = config_field(0.03, "ratio", "fraction")
    min_visible: float = config_field(TRACKED_MIN_VISIBLE, "ratio", "fraction")
    min_frames: int = config_field(8, "frames", "count")
    window: int = config_field(30, "frames", "count")
    replan: bool = config_field(True, "flag", "flag")
    max_switches: int = config_field(2, "switches", "count0")

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        validate_fields(self, "perimeter")
        if self.window < self.min_frames:
            raise ValueError(
                f"perimeter.window (frames) must be at least perimeter.min_frames "
                f"({self.min_frames}), got {self.window}"
            )


def inconsistent(perimeter: float, measurement: PerimeterMeasurement, tolerance: float) -> bool:
    """Whether ``perimeter`` disagrees with ``measurement`` beyond its uncertainty.

    Parameters
    ----------
    perimeter : float
        The perimeter in use, m.
    measurement : PerimeterMeasurement
        A measurement (``ok``).
    tolerance : float
        Relative tolerance (:attr:`PerimeterConfig.tolerance`).

    Returns
    -------
    bool
        ``|ω − ω̂| > max(tolerance·ω, 3·σ)``.
    """
    bound = max(tolerance * perimeter, 3.0 * measurement.uncertainty)
    return abs(perimeter - measurement.perimeter) > bound


@dataclass(frozen=True, repr=False)
class PerimeterEvent:
    """One perimeter measurement and what the loop did with it.

    Attributes
    ----------
    step : int
        The control period (-1: the first frame, before any command).
    measurement : PerimeterMeasurement
        The measurement.
    action : str
        ``"used"`` (perimeter None: the measurement is the perimeter), ``"consistent"``
        (the perimeter in use stands), ``"corrected"`` (a given perimeter replaced),
        ``"refined"`` (a measured one replaced), ``"disputed"`` (a given perimeter
        inconsistent with a first-frame arc fit: reported, kept), ``"refused"``
        (perimeter None and no measurement) or ``"unchecked"`` (the view allows no
        check: the given one stands).
    before, after : float
        The perimeter in use before and after, m (``nan`` before a measurement of an
        unknown one).
    message : str
        The decision in words.
    """

    step: int
    measurement: PerimeterMeasurement
    action: str
    before: float
    after: float
    message: str

    __repr__ = summary_repr

    def to_dict(self) -> dict[str, Any]:
        """The event as JSON-able scalars (for the run's record)."""
        m = self.measurement
        return {
            "step": self.step, "action": self.action, "before": self.before,
            "after": self.after, "method": m.method, "measured": m.perimeter,
            "uncertainty": m.uncertainty, "visible_fraction": m.visible_fraction,
            "n_frames": m.n_frames, "ok": m.ok, "message": self.message,
        }  # fmt: skip


class PerimeterMonitor:
    """The perimeter measured on well-seen tracked rims while the loop runs.

    Parameters
    ----------
    config : PerimeterConfig
        ``min_visible``, ``min_frames`` and ``window``.
    """

    def __init__(self, config: PerimeterConfig) -> None:
        self.config = config
        self._lengths: list[float] = []
        self._visible: list[float] = []

    def reset(self) -> None:
        """Forget the lengths (after a switch: the next estimate starts afresh)."""
        self._lengths.clear()
        self._visible.clear()

    @property
    def n_frames(self) -> int:
        """Well-seen frames in the window."""
        return len(self._lengths)

    def add(self, nodes: np.ndarray, visible: float) -> bool:
        """Take one tracked rim (n_x, 3), m, with the share of it its frame shows.

        Returns whether it counted (``visible >= min_visible``).
        """
        if not visible >= self.config.min_visible:
            return False
        try:
            length = tracked_rim_length(nodes)
        except ValueError:  # coincident nodes: not a measurement
            return False
        self._lengths.append(length)
        self._visible.append(float(visible))
        if len(self._lengths) > self.config.window:
            del self._lengths[0], self._visible[0]
        return True

    def estimate(self) -> PerimeterMeasurement | None:
        """The median of the window's lengths, or None before ``min_frames`` of them.

        Its uncertainty is ``1.4826 × MAD`` of the lengths, at least
        :data:`TRACKED_FLOOR` (0.5 %) of the median.
        """
        n = len(self._lengths)
        if n < self.config.min_frames:
            return None
        arr = np.asarray(self._lengths)
        med = float(np.median(arr))
        spread = 1.4826 * float(np.median(np.abs(arr - med)))
        return PerimeterMeasurement(
            perimeter=med,
            uncertainty=max(spread, TRACKED_FLOOR * med),
            visible_fraction=float(np.median(self._visible)),
            method="tracked_rim",
            n_frames=n,
            ok=True,
            reason="",
            fit=None,
            time_s=0.0,
        )


def describe_switch(
    before: float, measurement: PerimeterMeasurement, given: bool, where: str
) -> str:
    """The message of a switch: "the perimeter given (0.714 m) is 5.1% longer than ...".

    Parameters
    ----------
    before : float
        The perimeter in use, m.
    measurement : PerimeterMeasurement
        The measurement it is replaced by.
    given : bool
        ``before`` is the task's (else an earlier measurement).
    where : str
        Where it was measured ("on the tracked rim").

    Returns
    -------
    str
    """
    rel = before / measurement.perimeter - 1.0
    what = "given" if given else "measured before"
    way = "longer" if rel > 0.0 else "shorter"
    return (
        f"the perimeter {what} ({before:.3f} m) is {abs(rel):.1%} {way} than the rim's, "
        f"measured {where} as {measurement.describe()}: using the measured "
        f"{measurement.perimeter:.3f} m"
    )


def nan_if_none(value: float | None) -> float:
    """``value``, or ``nan`` for None (a perimeter not known yet).

    Parameters
    ----------
    value : float or None
        A perimeter, m.

    Returns
    -------
    float
    """
    return math.nan if value is None else float(value)
