"""The first frame under occlusion: completing the rim from its visible arcs (issue 19).

References are independent of the code under test: synthetic rims come from
:class:`soibag.synthetic.RimCurve` (its length solved on a dense polygon, its keypoints
equally spaced along that polygon — not the exact elliptic integrals and the equal-arc
sampler of :class:`soibag.geometry.Ellipse3D` that the fit uses); hard starts are
rendered by :class:`soibag.sim.SimDepthCamera` from :class:`soibag.sim.BagRimSim`'s
physical rim, and the share of it in view is measured with a k-d tree on the true rim.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from soibag.frames import align_ring, resample_ring
from soibag.geometry import Ellipse3D, ring_length
from soibag.objects import CATALOGUE_BOTTOM, BaggableObject
from soibag.perception import rim_cloud
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim, SimDepthCamera
from soibag.spr_gmm import (
    START_MIN_VISIBLE,
    RingCompletion,
    SPRTracker,
    complete_ring,
    init_ring,
    spr_register,
    visible_fraction,
)
from soibag.stable_projection import fit_ellipse_arcs
from soibag.synthetic import RimCurve, sample_rim_cloud

N = 32
OMEGA = 0.68
#: Mean keypoint distance to the true rim allowed for a completed planar rim, m.
KEYPOINT_TOL = 0.002
#: Relative error allowed for the completed ring's polygon length.
LENGTH_RTOL = 0.005
#: Error allowed for the visible fraction (about one 1 cm piece at each end of each gap).
VISIBLE_TOL = 0.04


def _curve(aspect: float, rotvec: tuple[float, float, float], saddle: float = 0.0) -> RimCurve:
    return RimCurve(
        perimeter=OMEGA,
        aspect=aspect,
        saddle=saddle,
        sag=0.0,
        center=np.array([0.05, -0.02, 0.35]),
        rotation=Rotation.from_rotvec(rotvec).as_matrix(),
    )


def _arcs_cloud(
    curve: RimCurve,
    hidden: list[tuple[float, float]],
    rng: int,
    *,
    n: int = 3000,
    n_outliers: int = 200,
) -> np.ndarray:
    """Points on ``curve`` outside the ``hidden`` arcs ((start, end) fractions of its
    length), with 2 mm noise and uniform outliers around the rim."""
    gen = np.random.default_rng(rng)
    u = np.arange(n) / n
    keep = np.ones(n, dtype=bool)
    for lo, hi in hidden:
        keep &= ~((u >= lo) & (u < hi))
    pts = curve.at(curve.arc_parameters(n)[keep]) + gen.normal(0.0, 0.002, (int(keep.sum()), 3))
    dense = curve.points()
    lo_b, hi_b = dense.min(axis=0) - 0.05, dense.max(axis=0) + 0.05
    out = lo_b + gen.random((n_outliers, 3)) * (hi_b - lo_b)
    return np.vstack([pts, out])[gen.permutation(pts.shape[0] + n_outliers)]


def _keypoint_error(ring: np.ndarray, dense: np.ndarray) -> float:
    """Mean distance from ``ring``'s keypoints to the true rim's, m.

    The true keypoints are ``len(ring)`` points equally spaced along the dense true rim
    (a closed polyline) from its point nearest to ``ring[0]`` — the same phase, so the
    distance measures the shape and the spacing, not where node 0 happens to sit — in
    the order :func:`soibag.frames.align_ring` finds nearest.
    """
    start = int(np.argmin(np.linalg.norm(dense - ring[0], axis=1)))
    truth = resample_ring(np.roll(dense, -start, axis=0), ring.shape[0])
    return float(np.linalg.norm(align_ring(ring, truth) - truth, axis=1).mean())


# ------------------------------------------------------------------- synthetic planar rims
@pytest.mark.parametrize(
    ("aspect", "rotvec", "start", "frac"),
    [
        (0.6, (0.0, 0.0, 0.0), 0.10, 0.40),
        (0.75, (0.2, -0.1, 0.5), 0.55, 0.50),
        (0.9, (-0.15, 0.25, 2.0), 0.30, 0.60),
        (0.5, (0.1, 0.1, -1.0), 0.80, 0.55),
    ],
)
def test_one_hidden_arc_is_completed(
    aspect: float, rotvec: tuple[float, float, float], start: float, frac: float
) -> None:
    curve = _curve(aspect, rotvec)
    cloud = sample_rim_cloud(curve, 3000, n_outliers=300, occlusion=(start, frac), rng=7).points
    truth = curve.nodes(N)
    comp = complete_ring(cloud, N, OMEGA)
    assert isinstance(comp, RingCompletion) and comp.ok, comp.reason
    assert comp.model == "ellipse"  # a planar rim keeps the planar model
    assert comp.ring.shape == (N, 3) and np.all(np.isfinite(comp.ring))
    assert _keypoint_error(comp.ring, curve.points()) < KEYPOINT_TOL
    assert ring_length(comp.ring) == pytest.approx(ring_length(truth), rel=LENGTH_RTOL)
    assert comp.visible_fraction == pytest.approx(1.0 - frac, abs=VISIBLE_TOL)
    assert comp.residual < 0.006  # 3 mm tube + 2 mm noise
    # init_ring alone cuts across the gap
    assert ring_length(init_ring(cloud, N)) < 0.95 * ring_length(truth)


@pytest.mark.parametrize(
    ("hidden", "seen"),
    [
        ([(0.05, 0.30), (0.55, 0.80)], 0.50),
        ([(0.20, 0.45), (0.60, 0.95)], 0.40),
    ],
)
def test_two_hidden_arcs_are_completed(hidden: list[tuple[float, float]], seen: float) -> None:
    curve = _curve(0.7, (0.15, -0.2, 0.8))
    cloud = _arcs_cloud(curve, hidden, rng=3)
    truth = curve.nodes(N)
    comp = complete_ring(cloud, N, OMEGA)
    assert comp.ok, comp.reason
    assert _keypoint_error(comp.ring, curve.points()) < KEYPOINT_TOL
    assert ring_length(comp.ring) == pytest.approx(ring_length(truth), rel=LENGTH_RTOL)
    assert comp.visible_fraction == pytest.approx(seen, abs=VISIBLE_TOL)


def test_node_order_follows_init_ring() -> None:
    # an upright rim: node 0 on the +x ray from the centre, counter-clockwise about +z,
    # as RimCurve.nodes and init_ring order them -- so no alignment is needed
    curve = _curve(0.65, (0.0, 0.0, 0.0))
    full = sample_rim_cloud(curve, 3000, n_outliers=0, rng=1).points
    part = sample_rim_cloud(curve, 3000, n_outliers=0, occlusion=(0.3, 0.5), rng=1).points
    truth = curve.nodes(N)
    comp = complete_ring(part, N, OMEGA)
    assert float(np.linalg.norm(comp.ring - truth, axis=1).mean()) < KEYPOINT_TOL
    ref = init_ring(full, N)
    assert float(np.linalg.norm(complete_ring(full, N, OMEGA).ring - ref, axis=1).max()) < 0.01
    # the same for a rim whose normal points down (the fit's own normal may): still +z
    flipped = _curve(0.65, (np.pi, 0.0, 0.0))
    ring = complete_ring(sample_rim_cloud(flipped, 2000, n_outliers=0, rng=2).points, N, OMEGA)
    x, y = ring.ring[:, 0], ring.ring[:, 1]
    assert float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)) > 0.0


# ------------------------------------------------------------------------------- the fit
def test_fit_recovers_an_exact_ellipse_through_half_of_it() -> None:
    rot = Rotation.from_rotvec([0.3, -0.2, 0.7]).as_matrix()
    true = Ellipse3D(np.array([0.1, 0.2, 0.4]), 0.13, 0.08, rot[:, 0], rot[:, 1])
    th = np.linspace(0.2, 0.2 + np.pi, 200)  # half of it, noiseless
    fit = fit_ellipse_arcs(true.point_at(th), true.perimeter)
    e = fit.ellipse
    assert fit.success and fit.model == "ellipse" and fit.saddle == 0.0
    assert e.perimeter == pytest.approx(true.perimeter, rel=1e-9)
    assert (e.a, e.b) == pytest.approx((0.13, 0.08), abs=1e-6)
    assert np.allclose(e.center, true.center, atol=1e-6)
    assert abs(float(e.normal @ true.normal)) == pytest.approx(1.0, abs=1e-9)
    assert fit.residual < 1e-7 and fit.inlier_fraction == 1.0
    assert float(true.distance(e.points(500)).max()) < 1e-6


def test_saddle_recovers_a_hanging_rim() -> None:
    # RimCurve's saddle is the model's h·cos 2θ; its 3-D length is ω
    curve = _curve(0.8, (0.1, 0.05, 0.4), saddle=0.035)
    cloud = _arcs_cloud(curve, [(0.15, 0.6)], rng=5, n=1200, n_outliers=60)
    bent = fit_ellipse_arcs(cloud, OMEGA, model="saddle")
    flat = fit_ellipse_arcs(cloud, OMEGA, model="ellipse")
    auto = fit_ellipse_arcs(cloud, OMEGA, model="auto")
    assert auto.model == "saddle" and auto.saddle == pytest.approx(bent.saddle)
    assert abs(bent.saddle) == pytest.approx(0.035, abs=0.003)
    assert bent.perimeter == pytest.approx(OMEGA, rel=1e-4)
    assert bent.residual < 0.5 * flat.residual
    assert _keypoint_error(bent.equal_arc_points(N), curve.points()) < KEYPOINT_TOL
    comp = complete_ring(cloud, N, OMEGA)
    assert comp.model == "saddle" and _keypoint_error(comp.ring, curve.points()) < KEYPOINT_TOL


# ------------------------------------------------------------------- a rendered hard start
def _big_box() -> BaggableObject:
    # 20 % bigger than the coffee box, placed like the catalogue's objects: bottom centre
    # at CATALOGUE_BOTTOM, up +z
    mesh = trimesh.creation.box(extents=(0.12, 0.08, 0.10))
    mesh.apply_translation(CATALOGUE_BOTTOM + np.array([0.0, 0.0, 0.05]))
    return BaggableObject("big_box", mesh)


@pytest.mark.parametrize("seed", [0, 5])
def test_hard_start_under_a_big_box(seed: int) -> None:
    sim = BagRimSim(**bagging_start(_big_box(), seed))
    cloud = rim_cloud(SimDepthCamera(sim, rng=seed).capture())
    omega = sim.perimeter
    # the share of the true rim in view: 1 mm samples with a cloud point within 1 cm
    dense = resample_ring(sim.rim(), int(omega / 0.001))
    seen = float((cKDTree(cloud).query(dense)[0] < 0.01).mean())
    assert 0.4 < seen < 0.7  # the box hides a large part of the rim
    r0 = init_ring(cloud, N)
    assert ring_length(r0) < 0.85 * omega  # the chord across the hidden arc
    tracker = SPRTracker(N, perimeter=omega)
    res = tracker.update(cloud)
    assert not res.lost and res.reinitialised, res.reason
    assert tracker.completion is not None and tracker.completion.model == "saddle"
    assert ring_length(res.nodes) == pytest.approx(omega, rel=0.03)
    assert _keypoint_error(res.nodes, dense) < 0.01 < _keypoint_error(r0, dense)
    assert res.visible_fraction == pytest.approx(seen, abs=0.06)
    assert tracker.completion.visible_fraction == pytest.approx(seen, abs=0.06)


# ----------------------------------------------------------------------- too poor a view
def test_a_view_of_a_fifth_of_the_rim_is_refused() -> None:
    curve = _curve(0.7, (0.1, 0.0, 0.2))
    cloud = sample_rim_cloud(curve, 3000, n_outliers=300, occlusion=(0.1, 0.8), rng=4).points
    comp = complete_ring(cloud, N, OMEGA)
    assert not comp.ok and comp.visible_fraction == pytest.approx(0.2, abs=VISIBLE_TOL)
    assert comp.reason.startswith(f"the frame shows {comp.visible_fraction:.0%} of the rim")
    assert "hidden from this camera" in comp.reason
    tracker = SPRTracker(N, perimeter=OMEGA)
    res = tracker.update(cloud)
    assert res.lost and not res.success and res.nodes.shape == (0, 3)
    assert res.reason.startswith(f"the first frame shows {comp.visible_fraction:.0%} of the rim")
    assert f"at least {START_MIN_VISIBLE:.0%}" in res.reason
    assert res.visible_fraction == pytest.approx(comp.visible_fraction)
    # a better view of the same rim starts the tracker
    good = sample_rim_cloud(curve, 3000, n_outliers=300, occlusion=(0.1, 0.45), rng=4).points
    res = tracker.update(good)
    assert not res.lost and res.reinitialised
    assert res.visible_fraction == pytest.approx(0.55, abs=VISIBLE_TOL)


def test_a_refused_reinitialisation_names_this_frame() -> None:
    curve = _curve(0.7, (0.0, 0.0, 0.0))
    tracker = SPRTracker(N, perimeter=OMEGA)
    assert not tracker.update(sample_rim_cloud(curve, 2000, n_outliers=0, rng=1).points).lost
    far = curve.moved(translation=(0.6, 0.0, 0.0))  # a jump the tracker cannot follow
    cloud = sample_rim_cloud(far, 2000, n_outliers=0, occlusion=(0.0, 0.8), rng=2).points
    res = tracker.update(cloud)
    assert res.lost and "reinitialisation failed too: this frame shows" in res.reason
    assert res.nodes.shape == (N, 3)  # the last estimate is kept


def test_the_wrong_perimeter_is_refused_by_the_fit() -> None:
    curve = _curve(0.7, (0.1, 0.0, 0.2))
    cloud = sample_rim_cloud(curve, 3000, n_outliers=300, occlusion=(0.1, 0.5), rng=4).points
    comp = complete_ring(cloud, N, 0.35)  # half the rim's length
    assert not comp.ok and "does not show a rim of perimeter 0.35 m" in comp.reason
    res = SPRTracker(N, perimeter=0.35).update(cloud)
    assert res.lost and res.reason.startswith("the first frame does not show a rim")


# ------------------------------------------------------------------ the visible fraction
def test_visible_fraction_of_known_arcs() -> None:
    th = np.linspace(0.0, 2.0 * np.pi, 720, endpoint=False)
    ring = np.column_stack([0.1 * np.cos(th), 0.1 * np.sin(th), np.zeros(720)])
    gen = np.random.default_rng(0)
    t = gen.uniform(0.0, 1.2 * np.pi, 2000)  # 60 % of the circle
    pts = np.column_stack([0.1 * np.cos(t), 0.1 * np.sin(t), gen.normal(0.0, 0.002, 2000)])
    k = np.ceil(ring_length(ring) / 0.01)
    assert visible_fraction(ring, pts) == pytest.approx(0.6, abs=1.5 / k)
    # a few stray points near the hidden arc do not make it seen
    tu = gen.uniform(1.3 * np.pi, 1.9 * np.pi, 15)
    stray = np.column_stack([0.1 * np.cos(tu), 0.1 * np.sin(tu), np.zeros(15)])
    assert visible_fraction(ring, np.vstack([pts, stray])) == pytest.approx(0.6, abs=1.5 / k)
    # points beyond the radius see nothing; an empty cloud sees nothing
    assert visible_fraction(ring, pts + np.array([0.0, 0.0, 0.05])) == 0.0
    assert visible_fraction(ring, np.zeros((0, 3))) == 0.0


def test_every_result_reports_the_visible_fraction() -> None:
    curve = RimCurve()
    full = sample_rim_cloud(curve, 2000, n_outliers=0, rng=0).points
    half = sample_rim_cloud(curve, 2000, n_outliers=0, occlusion=(0.2, 0.5), rng=0).points
    assert spr_register(full, curve.nodes(N)).visible_fraction > 0.97
    assert spr_register(half, curve.nodes(N)).visible_fraction == pytest.approx(0.5, abs=0.05)
    tracker = SPRTracker(N)  # no perimeter: init_ring, as before
    lost = tracker.update(np.zeros((0, 3)))
    assert lost.lost and lost.visible_fraction == 0.0
    res = tracker.update(full)
    assert tracker.completion is None and res.visible_fraction > 0.97
    res = tracker.update(half)
    assert not res.lost and res.visible_fraction == pytest.approx(0.5, abs=0.05)


# ------------------------------------------------------------------------------ bad input
def test_bad_input_names_the_argument() -> None:
    curve = _curve(0.7, (0.0, 0.0, 0.0))
    cloud = sample_rim_cloud(curve, 500, n_outliers=0, rng=0).points
    bad = cloud.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="cloud"):
        complete_ring(bad, N, OMEGA)
    with pytest.raises(ValueError, match="cloud"):
        complete_ring(cloud[:10], N, OMEGA)  # fewer points than nodes
    with pytest.raises(ValueError, match="cloud"):
        complete_ring(np.zeros((0, 3)), N, OMEGA)
    for p in (0.0, -0.68, np.nan):
        with pytest.raises(ValueError, match="perimeter"):
            complete_ring(cloud, N, p)
    line = np.column_stack([np.linspace(0.0, 0.3, 100), np.zeros(100), np.full(100, 0.4)])
    with pytest.raises(ValueError, match="cloud"):
        complete_ring(line, N, OMEGA)
    with pytest.raises(ValueError, match="n_nodes"):
        complete_ring(cloud, 2, OMEGA)
    with pytest.raises(ValueError, match="model"):
        complete_ring(cloud, N, OMEGA, model="circle")
    with pytest.raises(ValueError, match="weights"):
        complete_ring(cloud, N, OMEGA, weights=-np.ones(cloud.shape[0]))
    with pytest.raises(ValueError, match="min_visible"):
        complete_ring(cloud, N, OMEGA, min_visible=1.5)
    with pytest.raises(ValueError, match="cloud"):  # the tracker: bad input, not a lost frame
        SPRTracker(N, perimeter=OMEGA).update(bad)
    with pytest.raises(ValueError, match="min_view"):
        SPRTracker(N, perimeter=OMEGA, min_view=-0.1)
    # the fit itself
    with pytest.raises(ValueError, match="points"):
        fit_ellipse_arcs(bad, OMEGA)
    with pytest.raises(ValueError, match="points"):
        fit_ellipse_arcs(line, OMEGA)
    with pytest.raises(ValueError, match="points"):
        fit_ellipse_arcs(cloud[:4], OMEGA)
    with pytest.raises(ValueError, match="perimeter"):
        fit_ellipse_arcs(cloud, 0.0)
    with pytest.raises(ValueError, match="model"):
        fit_ellipse_arcs(cloud, OMEGA, model="bent")
    with pytest.raises(TypeError, match="init"):
        fit_ellipse_arcs(cloud, OMEGA, init="ellipse")  # type: ignore[arg-type]
    # the visible fraction
    with pytest.raises(ValueError, match="ring"):
        visible_fraction(cloud[:2], cloud)
    with pytest.raises(ValueError, match="radius"):
        visible_fraction(cloud[:10], cloud, radius=0.0)
    with pytest.raises(ValueError, match="cloud"):
        visible_fraction(cloud[:10], bad)


class MaskedCamera:
    """A camera whose image beyond a column shows nothing (a view of part of the rim)."""

    def __init__(self, camera: SimDepthCamera, keep: float) -> None:
        self.camera, self.keep = camera, keep

    def capture(self):  # type: ignore[no-untyped-def]
        import dataclasses

        frame = self.camera.capture()
        depth = frame.depth.copy()
        depth[:, int(self.keep * depth.shape[1]) :] = 0.0
        return dataclasses.replace(frame, depth=depth)


def test_the_loop_reports_a_poor_first_view_as_the_views_fault() -> None:
    from soibag.loop import BaggingTask, Outcome, run_bagging
    from soibag.objects import catalogue

    box = catalogue()["coffee_box"]
    sim = BagRimSim(**bagging_start(box, 1000))
    start = sim.poses()
    cam = MaskedCamera(SimDepthCamera(sim, rng=0), keep=0.45)
    rep = run_bagging(sim, cam, BaggingTask(box, 0.68), max_steps=5, rng=0)
    assert rep.outcome is Outcome.POOR_VIEW and not rep.success and rep.steps == 0
    assert "shows" in rep.reason and "% of the rim" in rep.reason, rep.reason
    np.testing.assert_array_equal(sim.poses(), start)  # refused before anything moved
