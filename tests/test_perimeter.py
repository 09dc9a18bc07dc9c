"""The bag's perimeter measured at set-up and checked while running (issue 19, item 5).

References are independent of the code under test: the simulator's own bag
(:attr:`soibag.sim.BagRimSim.perimeter`, drawn ±2 % around 0.68 m per seed) and a static
rim of known polygon length rendered by :class:`soibag.sim.SimDepthCamera`.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from soibag.errors import PerimeterWarning, SoibagWarning
from soibag.geometry import Box, ring_length
from soibag.loop import (
    BaggingController,
    BaggingTask,
    ControlFault,
    LoopConfig,
    Outcome,
    RunRecorder,
    run_bagging,
)
from soibag.loop.perimeter import PerimeterConfig, PerimeterMonitor, inconsistent
from soibag.objects import catalogue
from soibag.perception import rim_cloud
from soibag.perimeter import (
    ARC_FIT_FLOOR,
    RING_FLOOR,
    PerimeterMeasurement,
    measure_perimeter,
    tracked_rim_length,
)
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim, SimDepthCamera
from soibag.sim.camera import StaticRim

COFFEE = catalogue()["coffee_box"]
#: A clear first frame (the rim held open, nothing above it): the measurement's error.
CLEAR_RTOL = 0.01
#: A hard start's first frame (the object hides 25–45 % of the rim): the error allowed.
HIDDEN_RTOL = 0.05
#: The run-time measurement (the tracked rim seen whole over 8 frames): its error.
TRACKED_RTOL = 0.015
#: A clear view of the static rim: the rendered tube's top reads 1–1.5 % long.
STATIC_RTOL = 0.02

_T = 2.0 * np.pi * np.arange(64) / 64
#: A static circle of radius 11 cm at 28 cm (its polygon is 0.6909 m long).
RING = np.column_stack([0.11 * np.cos(_T), 0.11 * np.sin(_T), np.full(64, 0.28)])
#: The length of the rendered circle, m.
STATIC_LENGTH = 2.0 * np.pi * 0.11
#: A plate above the rim hiding its left half from the top-down camera.
HALF_PLATE = Box(center=np.array([-0.03, 0.0, 0.40]), size=np.array([0.14, 0.4, 0.02]))
#: A plate above the rim hiding all but a fifth of it.
WIDE_PLATE = Box(center=np.array([-0.06, 0.0, 0.40]), size=np.array([0.29, 0.4, 0.02]))


class StillArm:
    """A DualArm that moves nothing (the static rim does not follow it)."""

    def __init__(self) -> None:
        self.r = np.zeros(12)
        self.steps = 0

    def poses(self) -> np.ndarray:
        return self.r.copy()

    def step(self, u: Any) -> None:
        self.steps += 1

    def stop(self) -> None:
        pass


def static_camera(rng: int, *occluders: Box) -> SimDepthCamera:
    return SimDepthCamera(StaticRim(RING, occluders=occluders), rng=rng, render_grippers=False)


def _perimeter_warnings(w: list[warnings.WarningMessage]) -> list[str]:
    return [str(m.message) for m in w if issubclass(m.category, PerimeterWarning)]


# ------------------------------------------------------------------- the measurement
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_measured_on_a_clear_first_frame(seed: int) -> None:
    sim = BagRimSim(rng=seed)  # held open, nothing above it
    m = measure_perimeter(rim_cloud(SimDepthCamera(sim, rng=seed).capture()))
    assert m.ok and not m.reason and m.method == "ring" and m.visible_fraction >= 0.8
    assert m.perimeter == pytest.approx(sim.perimeter, rel=CLEAR_RTOL)
    assert m.uncertainty == pytest.approx(RING_FLOOR * m.perimeter)
    assert abs(m.perimeter - sim.perimeter) <= m.uncertainty


@pytest.mark.parametrize(
    ("name", "seed"), [("canned_pineapple", 0), ("grapefruit", 1), ("triangular_prism", 1)]
)
def test_measured_on_a_partly_hidden_first_frame(name: str, seed: int) -> None:
    sim = BagRimSim(**bagging_start(catalogue()[name], seed))
    m = measure_perimeter(rim_cloud(SimDepthCamera(sim, rng=seed).capture()))
    assert m.ok and m.method == "arc_fit" and 0.5 < m.visible_fraction < 0.8
    assert m.perimeter == pytest.approx(sim.perimeter, rel=HIDDEN_RTOL)
    assert ARC_FIT_FLOOR * m.perimeter <= m.uncertainty <= 0.05 * m.perimeter
    assert abs(m.perimeter - sim.perimeter) <= 2.0 * m.uncertainty  # the stated uncertainty
    assert m.fit is not None and m.fit.perimeter == pytest.approx(m.perimeter, rel=1e-3)


def test_a_static_rim_half_hidden_and_whole() -> None:
    length = STATIC_LENGTH
    whole = measure_perimeter(rim_cloud(static_camera(1).capture()))
    assert whole.method == "ring" and whole.perimeter == pytest.approx(length, rel=STATIC_RTOL)
    half = measure_perimeter(rim_cloud(static_camera(1, HALF_PLATE).capture()))
    assert half.ok and half.method == "arc_fit"
    assert half.perimeter == pytest.approx(length, rel=HIDDEN_RTOL)
    assert abs(half.perimeter - length) <= 2.0 * half.uncertainty


def test_a_fifth_of_the_rim_cannot_be_measured() -> None:
    m = measure_perimeter(rim_cloud(static_camera(1, WIDE_PLATE).capture()),
                          where="the first frame")  # fmt: skip
    assert not m.ok and m.method == "arc_fit"
    assert m.reason.startswith("the first frame ") and "hidden from this camera" in m.reason


def test_tracked_rim_length_of_a_known_curve() -> None:
    t = 2.0 * np.pi * np.arange(32) / 32
    circle = np.column_stack([0.1 * np.cos(t), 0.1 * np.sin(t), np.zeros(32)])
    # the polygon of 32 chords is 0.16 % short; the spline through it is not
    assert ring_length(circle) < 0.999 * 2.0 * np.pi * 0.1
    assert tracked_rim_length(circle) == pytest.approx(2.0 * np.pi * 0.1, rel=2e-4)
    sim = BagRimSim(rng=0)
    assert tracked_rim_length(sim.rim()) == pytest.approx(sim.perimeter, rel=0.002)


# ------------------------------------------------------------------------- the policy
def test_perimeter_none_is_measured_and_reported(tmp_path: Path) -> None:
    path = tmp_path / "run.jsonl"
    with RunRecorder(path) as rec:
        rep = run_bagging(StillArm(), static_camera(2), BaggingTask(COFFEE, None),
                          max_steps=0, rng=0, recorder=rec)  # fmt: skip
    assert rep.perimeter_source == "measured"
    assert rep.perimeter == pytest.approx(STATIC_LENGTH, rel=STATIC_RTOL)
    (ev,) = rep.perimeter_events
    assert ev["action"] == "used" and ev["method"] == "ring" and ev["step"] == -1
    assert math.isnan(ev["before"]) and ev["after"] == rep.perimeter
    assert "perimeter measured at the first frame: 0.69" in ev["message"]
    again = RunRecorder.replay(path)  # the replay keeps it
    assert again.perimeter == rep.perimeter and again.perimeter_source == "measured"
    assert len(again.perimeter_events) == 1
    assert again.perimeter_events[0]["measured"] == ev["measured"]


def test_perimeter_none_on_a_poor_first_frame_is_refused_naming_the_view() -> None:
    cloud = rim_cloud(static_camera(1, WIDE_PLATE).capture())
    bc = BaggingController(BaggingTask(COFFEE, None))
    with pytest.raises(ControlFault) as err:
        bc.observe(cloud)
    assert err.value.kind == "poor_view"
    assert err.value.reason.startswith("cannot measure the perimeter: the first frame ")
    assert "of the rim" in err.value.reason and "hidden from this camera" in err.value.reason
    assert bc.perimeter is None and bc.perimeter_source == "unknown"
    with pytest.raises(ControlFault, match="not measured yet"):
        _ = bc.limits
    arm = StillArm()
    rep = run_bagging(arm, static_camera(1, WIDE_PLATE), BaggingTask(COFFEE, None), rng=0)
    assert rep.outcome is Outcome.POOR_VIEW and not rep.success and arm.steps == 0
    assert rep.reason.startswith("cannot measure the perimeter: the first frame ")
    assert math.isnan(rep.perimeter) and rep.perimeter_source == "unknown"
    assert [e["action"] for e in rep.perimeter_events] == ["refused"]


def test_a_perimeter_five_percent_long_is_noticed_at_a_clear_first_frame() -> None:
    given = 1.05 * STATIC_LENGTH
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        rep = run_bagging(StillArm(), static_camera(3), BaggingTask(COFFEE, given),
                          max_steps=0, rng=0)  # fmt: skip
    (msg,) = _perimeter_warnings(w)
    assert msg.startswith(f"the perimeter given ({given:.3f} m) is ") and "longer" in msg
    assert rep.perimeter_source == "corrected"
    assert rep.perimeter == pytest.approx(STATIC_LENGTH, rel=STATIC_RTOL)
    assert [e["action"] for e in rep.perimeter_events] == ["corrected"]
    assert issubclass(PerimeterWarning, SoibagWarning) and issubclass(SoibagWarning, UserWarning)


def test_a_perimeter_five_percent_long_is_noticed_once_the_rim_is_seen_whole() -> None:
    truth = STATIC_LENGTH
    cfg = LoopConfig().with_options({"perimeter.check_first_frame": False})
    bc = BaggingController(BaggingTask(COFFEE, 1.05 * truth), config=cfg, rng=0)
    half, whole = static_camera(1, HALF_PLATE), static_camera(4)
    bc.observe(rim_cloud(half.capture()))  # a partly hidden first frame
    assert bc.perimeter_source == "given" and not bc.perimeter_events
    bc.set_jacobian(np.zeros((3 * bc.task.n_x, 12)))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        for _ in range(12):  # the rim seen whole from now on
            bc.step(rim_cloud(whole.capture()), np.zeros(12))
    (msg,) = _perimeter_warnings(w)
    assert "measured on the tracked rim as" in msg and "using the measured" in msg
    assert bc.perimeter_source == "corrected"
    assert bc.perimeter == pytest.approx(truth, rel=TRACKED_RTOL)
    (ev,) = bc.perimeter_events
    assert ev.action == "corrected" and ev.measurement.method == "tracked_rim"
    assert ev.measurement.n_frames == cfg.perimeter.min_frames and ev.step == 7
    assert bc.soi is not None and bc.state is not None and bc.state.soi is bc.soi
    assert bc.soi.ellipse.points(2000).shape == (2000, 2)
    assert bc.limits.max_grasp_distance is not None


def test_a_short_perimeter_that_cannot_complete_the_first_frame_is_replaced() -> None:
    # a half-hidden first frame: the arc fit (±2.5 %) does not overrule the given value
    # on its own, but the ring completed with 0.95 ω is far longer than 0.95 ω
    given = 0.95 * STATIC_LENGTH
    bc = BaggingController(BaggingTask(COFFEE, given), rng=0)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        x0 = bc.observe(rim_cloud(static_camera(1, HALF_PLATE).capture()))
    (msg,) = _perimeter_warnings(w)
    assert msg.startswith(
        f"the first frame cannot be completed with the perimeter given ({given:.3f} m"
    )
    assert bc.perimeter_source == "corrected" and bc.perimeter != given
    assert bc.perimeter == pytest.approx(STATIC_LENGTH, rel=HIDDEN_RTOL)
    assert [e.action for e in bc.perimeter_events] == ["consistent", "corrected"]
    assert ring_length(x0) == pytest.approx(bc.perimeter, rel=0.05)


def test_a_given_perimeter_within_the_tolerance_stands() -> None:
    given = 1.01 * STATIC_LENGTH
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        rep = run_bagging(StillArm(), static_camera(3), BaggingTask(COFFEE, given),
                          max_steps=0, rng=0)  # fmt: skip
    assert not _perimeter_warnings(w)
    assert rep.perimeter == given and rep.perimeter_source == "given"
    assert [e["action"] for e in rep.perimeter_events] == ["consistent"]


def test_inconsistent_and_the_monitor() -> None:
    def meas(value: float, sigma: float) -> PerimeterMeasurement:
        return PerimeterMeasurement(value, sigma, 0.9, "tracked_rim", 8, True, "", None, 0.0)

    assert inconsistent(0.714, meas(0.68, 0.003), 0.03)  # 5 % off, well measured
    assert not inconsistent(0.69, meas(0.68, 0.003), 0.03)  # within the tolerance
    assert not inconsistent(0.714, meas(0.68, 0.02), 0.03)  # within 3 uncertainties
    mon = PerimeterMonitor(PerimeterConfig(min_frames=3, window=4))
    assert not mon.add(RING, 0.5) and mon.estimate() is None  # not seen well enough
    for _ in range(3):
        assert mon.add(RING, 0.9)
    est = mon.estimate()
    assert est is not None and est.n_frames == 3 and est.method == "tracked_rim"
    assert est.perimeter == pytest.approx(tracked_rim_length(RING))
    for _ in range(3):
        mon.add(RING, 0.9)
    assert mon.n_frames == 4  # the window
    mon.reset()
    assert mon.estimate() is None


# ------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("perimeter", "error"),
    [(-0.68, ValueError), (0.0, ValueError), (math.nan, ValueError), (math.inf, ValueError),
     ("0.68", TypeError), (True, TypeError), ([0.68], TypeError)],
)  # fmt: skip
def test_bad_perimeters_are_refused(perimeter: Any, error: type[Exception]) -> None:
    with pytest.raises(error, match="perimeter"):
        BaggingTask(COFFEE, perimeter)


def test_bad_input_to_the_measurement_names_the_argument() -> None:
    cloud = rim_cloud(static_camera(1).capture())
    bad = cloud.copy()
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="cloud"):
        measure_perimeter(bad)
    with pytest.raises(ValueError, match="cloud"):
        measure_perimeter(cloud[:3])
    with pytest.raises(ValueError, match="bounds"):
        measure_perimeter(cloud, bounds=(0.8, 0.5))
    with pytest.raises(ValueError, match="model"):
        measure_perimeter(cloud, model="circle")
    with pytest.raises(ValueError, match="weights"):
        measure_perimeter(cloud, weights=-np.ones(cloud.shape[0]))
    with pytest.raises(ValueError, match="nodes"):
        tracked_rim_length(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="window"):
        PerimeterConfig(min_frames=8, window=4)
    with pytest.raises(ValueError, match=r"perimeter\.tolerance"):
        LoopConfig().with_options({"perimeter.tolerance": -0.1})
    with pytest.raises(ValueError, match="unknown"):
        BaggingTask(COFFEE, None).known_perimeter  # noqa: B018
