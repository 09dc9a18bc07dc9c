"""Tests of soibag.spr_gmm: SPR EM registration, init_ring and SPRTracker."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from helpers import no_soibag_warning
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from soibag.errors import UnitsWarning
from soibag.perception import voxel_downsample
from soibag.spr_gmm import (
    SPRConfig,
    SPRResult,
    SPRTracker,
    init_ring,
    spr_register,
)
from soibag.synthetic import RimCurve, sample_rim_cloud

M = 40


def _dist_to(points: np.ndarray, dense: np.ndarray) -> np.ndarray:
    return np.sqrt(np.min(np.sum((points[:, None, :] - dense[None]) ** 2, axis=2), axis=1))


def _signed_area_z(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _cv(ring: np.ndarray) -> float:
    e = np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1)
    return float(e.std() / e.mean())


def _best_shift(a: np.ndarray, b: np.ndarray) -> tuple[int, bool]:
    best = (np.inf, 0, False)
    for rev in (False, True):
        src = a[::-1] if rev else a
        for s in range(a.shape[0]):
            c = float(np.sum((np.roll(src, -s, axis=0) - b) ** 2))
            if c < best[0]:
                best = (c, s, rev)
    return best[1], best[2]


@pytest.fixture(scope="module")
def scene() -> tuple[RimCurve, RimCurve]:
    prev = RimCurve()
    now = prev.moved(
        translation=(0.005, -0.003, 0.002),
        rotation=Rotation.from_rotvec([0.01, -0.008, 0.02]).as_matrix(),
        aspect=0.585,
        saddle=0.012,
    )
    return prev, now


WARM = SPRConfig(sigma2_init=0.01**2)


# ------------------------------------------------------------------------ registration
def test_recovers_gmm_centroids_within_noise() -> None:
    """Cloud drawn from the GMM itself (Gaussian blobs at known nodes) → nodes recovered."""
    rng = np.random.default_rng(0)
    truth = RimCurve().nodes(M)
    pts = np.repeat(truth, 120, axis=0) + rng.normal(0.0, 0.002, size=(M * 120, 3))
    init = truth + np.array([0.004, -0.003, 0.002])
    res = spr_register(pts, init, SPRConfig(sigma2_init=0.01**2, voxel=None, w=0.01))
    err = np.linalg.norm(res.nodes - truth, axis=1)
    # the centroid of 120 samples of 2 mm noise has a 0.3 mm standard error per axis
    assert err.max() < 1.5e-3
    assert np.sqrt(res.sigma2) == pytest.approx(0.002, rel=0.25)
    assert res.converged and res.iterations < 50
    assert isinstance(res, SPRResult) and res.nodes.shape == (M, 3)


def test_fits_the_rim_and_beats_the_start(scene: tuple[RimCurve, RimCurve]) -> None:
    prev, now = scene
    cloud = sample_rim_cloud(now, 5000, n_outliers=500, noise=0.002, rng=1)
    init = prev.nodes(M)
    res = spr_register(cloud.points, init, WARM)
    rim = _dist_to(res.nodes, cloud.dense)
    assert np.sqrt(np.mean(rim**2)) < 1.5e-3
    start_err = np.sqrt(np.mean(np.sum((init - cloud.nodes) ** 2, axis=1)))
    err = np.sqrt(np.mean(np.sum((res.nodes - cloud.nodes) ** 2, axis=1)))
    assert err < 0.5 * start_err
    assert res.spacing_cv < 0.02
    assert 0.8 < res.inlier_fraction < 1.0
    assert not res.hidden.any()


def test_weights_equal_duplicated_points(scene: tuple[RimCurve, RimCurve]) -> None:
    """Weight 2 on every point is exactly the cloud with every point twice."""
    prev, now = scene
    cloud = sample_rim_cloud(now, 800, n_outliers=80, noise=0.002, rng=2)
    cfg = dataclasses.replace(WARM, voxel=None)
    init = prev.nodes(M)
    a = spr_register(cloud.points, init, cfg, weights=np.full(880, 2.0))
    b = spr_register(np.vstack([cloud.points, cloud.points]), init, cfg)
    # equal up to the float32 rounding of the E-step (a micrometre is 1e-6 m)
    np.testing.assert_allclose(a.nodes, b.nodes, atol=1e-7)
    assert a.sigma2 == pytest.approx(b.sigma2, rel=1e-3)
    assert a.iterations == b.iterations


def test_voxel_downsampled_weighted_matches_full(scene: tuple[RimCurve, RimCurve]) -> None:
    prev, now = scene
    cloud = sample_rim_cloud(now, 5000, n_outliers=500, noise=0.002, rng=3)
    cfg = dataclasses.replace(WARM, voxel=None)
    init = prev.nodes(M)
    full = spr_register(cloud.points, init, cfg)
    cent, counts = voxel_downsample(cloud.points, 0.005)
    assert cent.shape[0] < 0.5 * cloud.points.shape[0]
    down = spr_register(cent, init, cfg, weights=counts)
    diff = np.linalg.norm(full.nodes - down.nodes, axis=1)
    assert diff.max() < 1.0e-3
    # unweighted centroids are a different (wrong) cloud: outlier voxels count as much as
    # rim voxels; the weighted answer is the closer one
    plain = spr_register(cent, init, cfg)
    assert np.abs(plain.inlier_fraction - full.inlier_fraction) > np.abs(
        down.inlier_fraction - full.inlier_fraction
    )
    # and the built-in voxel option is the same computation
    built_in = spr_register(cloud.points, init, dataclasses.replace(WARM, voxel=0.005))
    np.testing.assert_allclose(built_in.nodes, down.nodes, atol=1e-12)


def test_outliers_30_percent_close_to_clean(scene: tuple[RimCurve, RimCurve]) -> None:
    prev, now = scene
    clean = sample_rim_cloud(now, 3500, n_outliers=0, noise=0.002, rng=4)
    noisy = sample_rim_cloud(now, 3500, n_outliers=1500, noise=0.002, rng=4)
    init = prev.nodes(M)
    a = spr_register(clean.points, init, WARM)
    b = spr_register(noisy.points, init, WARM)
    assert np.linalg.norm(a.nodes - b.nodes, axis=1).max() < 3e-3
    assert np.sqrt(np.mean(_dist_to(b.nodes, noisy.dense) ** 2)) < 2e-3
    assert b.inlier_fraction < a.inlier_fraction


def test_without_outlier_term_outliers_hurt(scene: tuple[RimCurve, RimCurve]) -> None:
    """The uniform component matters: w = 0 on a cloud with 30 % outliers is worse."""
    prev, now = scene
    noisy = sample_rim_cloud(now, 3500, n_outliers=1500, noise=0.002, rng=4)
    init = prev.nodes(M)
    with_w = spr_register(noisy.points, init, WARM)
    no_w = spr_register(noisy.points, init, dataclasses.replace(WARM, w=0.0))
    assert np.mean(_dist_to(no_w.nodes, noisy.dense)) > 2 * np.mean(
        _dist_to(with_w.nodes, noisy.dense)
    )


@pytest.mark.parametrize("start", [0.1, 0.55, 0.85])
def test_occluded_arc_hidden_nodes_follow_structure(
    scene: tuple[RimCurve, RimCurve], start: float
) -> None:
    prev, now = scene
    cloud = sample_rim_cloud(now, 5000, n_outliers=500, noise=0.002, occlusion=(start, 0.25), rng=5)
    res = spr_register(cloud.points, prev.nodes(M), WARM)
    truly_hidden = ~cloud.node_visible
    interior = truly_hidden & np.roll(truly_hidden, 1) & np.roll(truly_hidden, -1)
    assert np.all(res.hidden[interior])
    d = _dist_to(res.nodes, cloud.dense)
    assert d[truly_hidden].max() < 0.010
    assert np.sqrt(np.mean(d[~truly_hidden] ** 2)) < 2e-3
    assert res.spacing_cv < 0.05


def test_occlusion_without_visibility_prior_is_worse(scene: tuple[RimCurve, RimCurve]) -> None:
    prev, now = scene
    cloud = sample_rim_cloud(now, 5000, n_outliers=500, noise=0.002, occlusion=(0.85, 0.25), rng=5)
    hid = ~cloud.node_visible
    with_prior = spr_register(cloud.points, prev.nodes(M), WARM)
    plain = spr_register(
        cloud.points,
        prev.nodes(M),
        dataclasses.replace(WARM, visibility_radius=None, even_spacing=False),
    )
    assert not plain.hidden.any()
    assert (
        _dist_to(with_prior.nodes, cloud.dense)[hid].max()
        < 0.7 * _dist_to(plain.nodes, cloud.dense)[hid].max()
    )


def test_explicit_visibility_prior(scene: tuple[RimCurve, RimCurve]) -> None:
    prev, now = scene
    cloud = sample_rim_cloud(now, 3000, n_outliers=0, noise=0.002, rng=6)
    vis = np.ones(M, dtype=bool)
    vis[10:16] = False
    res = spr_register(
        cloud.points,
        prev.nodes(M),
        dataclasses.replace(WARM, visibility_radius=None),
        visibility=vis,
    )
    assert np.array_equal(res.hidden, ~vis)
    assert _dist_to(res.nodes, cloud.dense)[~vis].max() < 0.006


def test_euclidean_kernel_also_works(scene: tuple[RimCurve, RimCurve]) -> None:
    prev, now = scene
    cloud = sample_rim_cloud(now, 3000, n_outliers=300, noise=0.002, rng=7)
    res = spr_register(cloud.points, prev.nodes(M), dataclasses.replace(WARM, kernel="euclidean"))
    assert np.sqrt(np.mean(_dist_to(res.nodes, cloud.dense) ** 2)) < 2e-3


def test_iteration_and_time_budgets(scene: tuple[RimCurve, RimCurve]) -> None:
    prev, now = scene
    cloud = sample_rim_cloud(now, 2000, n_outliers=0, rng=8)
    one = spr_register(cloud.points, prev.nodes(M), dataclasses.replace(WARM, iterations=1))
    assert one.iterations == 1 and not one.converged
    quick = spr_register(
        cloud.points, prev.nodes(M), dataclasses.replace(WARM, max_time=1e-9, tol=1e-12)
    )
    assert quick.iterations == 1 and not quick.converged
    assert np.all(np.isfinite(quick.nodes))


def test_cloud_far_from_nodes_never_nan() -> None:
    nodes = RimCurve().nodes(M)
    far = np.random.default_rng(0).normal(size=(500, 3)) * 0.01 + [10.0, 10.0, 10.0]
    res = spr_register(far, nodes, SPRConfig(sigma2_init=1e-4))
    assert np.all(np.isfinite(res.nodes)) and np.isfinite(res.sigma2)


def test_scale_invariance(scene: tuple[RimCurve, RimCurve]) -> None:
    """Units do not matter: the same scene in millimetres gives the same nodes × 1000."""
    prev, now = scene
    cloud = sample_rim_cloud(now, 2000, n_outliers=200, noise=0.002, rng=9)
    cfg_m = dataclasses.replace(WARM, voxel=None, sigma2_min=1e-7)
    cfg_mm = dataclasses.replace(WARM, voxel=None, sigma2_init=1e-4 * 1e6, sigma2_min=1e-1)
    a = spr_register(cloud.points, prev.nodes(M), cfg_m)
    with pytest.warns(UnitsWarning, match="millimetres"):  # it works, and says so
        b = spr_register(cloud.points * 1000.0, prev.nodes(M) * 1000.0, cfg_mm)
    np.testing.assert_allclose(b.nodes, a.nodes * 1000.0, atol=1e-6)


# ---------------------------------------------------------------------------- init_ring
def test_init_ring_ordered_even_ccw(scene: tuple[RimCurve, RimCurve]) -> None:
    _, now = scene
    cloud = sample_rim_cloud(now, 5000, n_outliers=500, noise=0.002, rng=10)
    ring = init_ring(cloud.points, M)
    assert ring.shape == (M, 3)
    assert _signed_area_z(ring) > 0.0
    assert _cv(ring) < 0.05
    assert np.sqrt(np.mean(_dist_to(ring, cloud.dense) ** 2)) < 4e-3
    # consecutive nodes are neighbours on the true rim: no crossing
    idx = np.argmin(np.sum((ring[:, None] - cloud.dense[None]) ** 2, axis=2), axis=1)
    steps = np.diff(np.append(idx, idx[0])) % cloud.dense.shape[0]
    assert np.all(steps < cloud.dense.shape[0] // 10)
    # node 0 lies towards +x of the rim's centre
    centre = ring.mean(axis=0)
    assert ring[0, 0] - centre[0] > 0.5 * np.max(ring[:, 0] - centre[0])


@settings(max_examples=12, deadline=None)
@given(
    yaw=st.floats(-np.pi, np.pi),
    tilt=st.floats(-0.6, 0.6),
    aspect=st.floats(0.4, 1.0),
)
def test_init_ring_orientation_property(yaw: float, tilt: float, aspect: float) -> None:
    rot = Rotation.from_rotvec([tilt, 0.0, 0.0]) * Rotation.from_rotvec([0.0, 0.0, yaw])
    curve = RimCurve(aspect=aspect, rotation=rot.as_matrix())
    cloud = sample_rim_cloud(curve, 1500, n_outliers=50, noise=0.001, rng=0)
    ring = init_ring(cloud.points, 24)
    normal = rot.as_matrix()[:, 2]
    centred = ring - ring.mean(axis=0)
    area_vec = 0.5 * np.sum(np.cross(centred, np.roll(centred, -1, axis=0)), axis=0)
    assert float(area_vec @ normal) > 0.0  # counter-clockwise about the rim normal (≈ +z)
    assert float(area_vec[2]) > 0.0
    assert _cv(ring) < 0.08


def test_init_ring_rejects_degenerate() -> None:
    line = np.column_stack([np.linspace(0, 1, 100), np.zeros(100), np.zeros(100)])
    with pytest.raises(ValueError):
        init_ring(line, 10)
    with pytest.raises(ValueError):
        init_ring(np.zeros((100, 3)), 10)


# ------------------------------------------------------------------------------ tracker
def _sequence(n: int) -> list[RimCurve]:
    out = []
    for k in range(n):
        ph = 2 * np.pi * k / 40
        out.append(
            RimCurve(
                aspect=0.6 + 0.05 * np.sin(ph),
                saddle=0.01 + 0.004 * np.sin(2 * ph),
                center=np.array([0.02 * np.sin(ph), 0.01 * (1 - np.cos(ph)), 0.5]),
                rotation=Rotation.from_rotvec(
                    [0.03 * np.sin(ph), 0.0, 0.1 * np.sin(ph)]
                ).as_matrix(),
            )
        )
    return out


def test_tracker_follows_sequence_without_flips() -> None:
    tracker = SPRTracker(M)
    assert tracker.nodes is None
    prev = None
    for k, curve in enumerate(_sequence(12)):
        cloud = sample_rim_cloud(curve, 2500, n_outliers=250, noise=0.002, rng=k)
        res = tracker.update(cloud.points)
        assert not res.lost
        assert res.reinitialised == (k == 0)
        assert np.sqrt(np.mean(_dist_to(res.nodes, cloud.dense) ** 2)) < 2e-3
        assert _signed_area_z(res.nodes) > 0.0
        if prev is not None:
            assert _best_shift(res.nodes, prev) == (0, False)
        prev = res.nodes
    assert tracker.n_lost == 0 and tracker.n_reinitialised == 1


def test_tracker_lost_frame_keeps_estimate() -> None:
    tracker = SPRTracker(M)
    before = tracker.update(np.zeros((0, 3)))
    assert before.lost and before.nodes.shape == (0, 3)
    curve = RimCurve()
    first = tracker.update(sample_rim_cloud(curve, 2000, n_outliers=0, rng=0).points)
    assert not first.lost
    lost = tracker.update(np.zeros((0, 3)))
    assert lost.lost and not lost.converged
    np.testing.assert_array_equal(lost.nodes, first.nodes)
    assert np.all(np.isfinite(lost.nodes))
    few = tracker.update(np.ones((5, 3)))
    assert few.lost
    # scattered noise with no rim in it: lost, estimate kept
    junk = np.random.default_rng(1).uniform(-1, 1, size=(300, 3)) + np.array([3.0, 0.0, 0.0])
    res = tracker.update(junk)
    assert res.lost and np.all(np.isfinite(res.nodes))
    np.testing.assert_array_equal(res.nodes, first.nodes)
    assert tracker.n_lost >= 3
    # each lost frame says why
    assert "too few points" in before.reason and "0" in before.reason
    assert "too few points" in few.reason and f"n_nodes = {M}" in few.reason
    assert res.reason  # the junk: some failure of tracking and of reinitialisation
    assert "reinitialisation failed" in res.reason
    assert first.reason == ""


def test_tracker_partial_arc_is_lost_not_reinitialised() -> None:
    """With only 15 % of the rim in view the tracker keeps its estimate (and says so)."""
    tracker = SPRTracker(M)
    curve = RimCurve()
    first = tracker.update(sample_rim_cloud(curve, 2000, n_outliers=0, rng=0).points)
    far = curve.moved(translation=(0.2, 0.0, 0.0))
    arc = sample_rim_cloud(far, 600, n_outliers=0, occlusion=(0.1, 0.85), rng=2)
    res = tracker.update(arc.points)
    assert res.lost and not res.reinitialised
    np.testing.assert_array_equal(res.nodes, first.nodes)
    assert "reinitialisation failed" in res.reason
    # with the rim's known length even the first frame refuses a partial arc
    fresh = SPRTracker(M, perimeter=curve.perimeter)
    assert fresh.update(arc.points).lost and fresh.nodes is None
    assert not fresh.update(sample_rim_cloud(curve, 2000, rng=3).points).lost


def test_tracker_recovers_after_jump_with_identity() -> None:
    tracker = SPRTracker(M)
    curve = RimCurve()
    first = tracker.update(sample_rim_cloud(curve, 2000, n_outliers=0, rng=0).points)
    jumped = curve.moved(translation=(0.25, 0.1, 0.0))
    cloud = sample_rim_cloud(jumped, 2000, n_outliers=0, rng=1)
    res = tracker.update(cloud.points)
    assert res.reinitialised and not res.lost
    assert np.sqrt(np.mean(_dist_to(res.nodes, cloud.dense) ** 2)) < 2e-3
    # identity kept: the re-initialised ring is aligned with the previous one
    assert _best_shift(res.nodes - [0.25, 0.1, 0.0], first.nodes) == (0, False)


def test_tracker_initial_estimate() -> None:
    curve = RimCurve()
    tracker = SPRTracker(M, initial=curve.nodes(M))
    res = tracker.update(sample_rim_cloud(curve, 2000, rng=0).points)
    assert not res.reinitialised and not res.lost


# ---------------------------------------------------------------------------- bad input
def test_bad_inputs_raise() -> None:
    nodes = RimCurve().nodes(M)
    cloud = sample_rim_cloud(RimCurve(), 500, n_outliers=0, rng=0).points
    with pytest.raises(ValueError, match="cloud"):
        spr_register(np.zeros((0, 3)), nodes)
    bad = cloud.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="cloud"):
        spr_register(bad, nodes)
    bad[3, 1] = np.inf
    with pytest.raises(ValueError, match="cloud"):
        spr_register(bad, nodes)
    with pytest.raises(ValueError, match="cloud"):
        spr_register(cloud[:10], nodes)
    with pytest.raises(ValueError, match="cloud"):
        spr_register(cloud[:, :2], nodes)
    with pytest.raises(ValueError, match="nodes"):
        spr_register(cloud, nodes[:, :2])
    with pytest.raises(ValueError, match="nodes"):
        spr_register(cloud, nodes[:2])
    with pytest.raises(ValueError, match="nodes"):
        spr_register(cloud, np.zeros((M, 3)))
    with pytest.raises(TypeError, match="config"):
        spr_register(cloud, nodes, {"w": 0.1})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="weights"):
        spr_register(cloud, nodes, weights=-np.ones(500))
    with pytest.raises(ValueError, match="weights"):
        spr_register(cloud, nodes, weights=np.ones(10))
    with pytest.raises(ValueError, match="weights"):
        spr_register(cloud, nodes, weights=np.zeros(500))
    with pytest.raises(ValueError, match="visibility"):
        spr_register(cloud, nodes, visibility=np.ones(5, dtype=bool))
    with pytest.raises(TypeError, match="visibility"):
        spr_register(cloud, nodes, visibility=np.ones(M))
    with pytest.raises(ValueError, match="cloud"):
        init_ring(cloud[:5], M)
    with pytest.raises(ValueError, match="n_nodes"):
        init_ring(cloud, 2)
    with pytest.raises(ValueError, match="cloud"):
        SPRTracker(M).update(bad)
    with pytest.raises(ValueError, match="n_nodes"):
        SPRTracker(2)
    with pytest.raises(ValueError, match="initial"):
        SPRTracker(M, initial=nodes[:10])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"w": 1.0},
        {"w": -0.1},
        {"beta": 0.0},
        {"lambda_": -1.0},
        {"tau": float("nan")},
        {"iterations": 0},
        {"tol": 0.0},
        {"anneal": 0.0},
        {"kernel": "cosine"},
        {"sigma2_init": -1.0},
        {"voxel": 0.0},
        {"max_time": 0.0},
        {"neighbors": 0},
    ],
)
def test_config_validation(kwargs: dict[str, object]) -> None:
    with pytest.raises((ValueError, TypeError)):
        SPRConfig(**kwargs)  # type: ignore[arg-type]


def _metric(report: str, name: str) -> str:
    row = next(line for line in report.splitlines() if line.startswith(f"| {name}"))
    return row.split("|")[2].strip()


def test_benchmark_smoke() -> None:
    from soibag.benchmarks import run_kernel

    report = run_kernel("spr", quick=True)
    for row in ("5.5k", "soibag spr", "tracking sequence", "ordering flips"):
        assert row in report
    # what it measured: the tracker never lost, flipped or slipped, and its nodes are on
    # the rim within a few millimetres
    for name in ("ordering flips", "frames whose identity slipped", "lost frames",
                 "reinitialisations after frame 0"):
        assert _metric(report, name) == "0", name
    mean_rms, max_node = (float(v) for v in _metric(report, "node-to-rim RMS").split("/"))
    assert mean_rms < 2.0 and max_node < 10.0
    # the anchored tracker keeps the hidden grasp's rim closer than the cloud alone does
    rows = {r.split("|")[1].strip(): r.split("|")[2:-1] for r in report.splitlines()
            if r.startswith(("| anchored ", "| cloud only "))}  # fmt: skip
    assert float(rows["anchored"][0]) < 0.5 * float(rows["cloud only"][0])
    assert rows["anchored"][3].strip() == rows["cloud only"][3].strip() == "0"


def test_benchmark_against_pycpd() -> None:
    pytest.importorskip("pycpd")
    from soibag.benchmarks import run_kernel

    report = run_kernel("spr", quick=True)
    rows = [line.split("|") for line in report.splitlines() if "| soibag spr" in line]
    assert len(rows) >= 1  # the quick run: the 5.5k case
    for row in rows:
        speed = float(row[9].strip().rstrip("x"))
        node_ratio = float(row[11])
        assert speed > 1.0  # faster than pycpd run to convergence
        assert node_ratio < 1.0  # and closer to the true nodes


def test_tracker_cloud_in_millimetres_is_lost_with_reason_and_warning() -> None:
    curve = RimCurve()
    tracker = SPRTracker(M)
    assert not tracker.update(sample_rim_cloud(curve, 2000, n_outliers=0, rng=0).points).lost
    mm = sample_rim_cloud(curve, 2000, n_outliers=0, rng=1).points * 1000.0
    with pytest.warns(UnitsWarning, match="millimetres"):
        res = tracker.update(mm)
    assert res.lost
    assert "sigma blow-up" in res.reason or "ring" in res.reason


def test_tracker_sigma_blow_up_reason() -> None:
    curve = RimCurve()
    tracker = SPRTracker(M, max_sigma=1e-6)  # nothing can be that tight
    res = tracker.update(sample_rim_cloud(curve, 2000, n_outliers=0, noise=0.002, rng=0).points)
    assert res.lost and "sigma blow-up" in res.reason and "max_sigma" in res.reason


def test_tracker_occluded_reason() -> None:
    curve = RimCurve()
    tracker = SPRTracker(M, min_visible=1.0, initial=curve.nodes(M))
    cloud = sample_rim_cloud(curve, 2000, n_outliers=0, occlusion=(0.0, 0.5), rng=0).points
    res = tracker.update(cloud)
    assert res.lost and "min_visible" in res.reason


def test_result_repr_is_one_line() -> None:
    curve = RimCurve()
    res = SPRTracker(M).update(sample_rim_cloud(curve, 2000, n_outliers=0, rng=0).points)
    text = repr(res)
    assert text.startswith("SPRResult(nodes=array(40, 3)") and "\n" not in text


def test_perimeter_in_millimetres_warns() -> None:
    with pytest.warns(UnitsWarning, match="perimeter = 680 m.*millimetres"):
        SPRTracker(M, perimeter=680.0)


def test_spr_register_and_init_ring_in_millimetres_warn() -> None:
    curve = RimCurve()
    cloud = sample_rim_cloud(curve, 1000, n_outliers=0, rng=0).points
    with no_soibag_warning():
        spr_register(cloud, curve.nodes(M))
        init_ring(cloud, M)
    with pytest.warns(UnitsWarning) as rec:
        spr_register(cloud * 1000.0, curve.nodes(M) * 1000.0)
    text = "\n".join(str(w.message) for w in rec)
    assert "extent of cloud" in text and "extent of nodes" in text
    with pytest.warns(UnitsWarning, match="extent of cloud.*millimetres"):
        init_ring(cloud * 1000.0, M)


def test_engine_argument_is_gone() -> None:
    with pytest.raises(TypeError, match="engine"):
        SPRConfig(engine="numpy")  # type: ignore[call-arg]


def test_hidden_completion_reproduces_a_rigid_motion() -> None:
    """The Laplacian editing of the hidden nodes keeps a rigidly moved template exactly."""
    from soibag.spr_gmm import _Completion

    y0 = RimCurve().nodes(M)
    rot = Rotation.from_rotvec([0.2, -0.1, 0.4]).as_matrix()
    moved = y0 @ rot.T + np.array([0.01, -0.02, 0.03])
    hidden = np.zeros(M, dtype=bool)
    hidden[5:17] = True
    other = hidden.copy()
    hidden[30:33] = True
    complete = _Completion(y0)  # one instance: the sets' prepared operators are reused
    for h in (hidden, other, hidden):
        y = moved.copy()
        y[h] = 0.0
        complete(y, h)
        np.testing.assert_allclose(y, moved, atol=1e-9)


# ----------------------------------------------------------------------------- anchors
def _hidden_arc_scene(kw: dict[str, float], start: float) -> tuple[RimCurve, RimCurve, object]:
    prev = RimCurve()
    now = prev.moved(translation=(0.005, -0.003, 0.002), **kw)
    cloud = sample_rim_cloud(now, 5000, n_outliers=500, noise=0.002, occlusion=(start, 0.3), rng=5)
    return prev, now, cloud


@pytest.mark.parametrize(
    ("kw", "start"),
    [({"aspect": 0.5, "saddle": 0.03}, 0.1), ({"aspect": 0.45, "sag": 0.05}, 0.55),
     ({"saddle": 0.04}, 0.1)],
)  # fmt: skip
def test_anchors_place_a_hidden_arc_that_deformed(kw: dict[str, float], start: float) -> None:
    """A hidden arc that bent away from the template's rigid motion: three true rim
    points where the tracked arc is worst (as grippers hold the rim there) bring the
    hidden nodes to the true curve; the visible nodes stay where the cloud puts them."""
    prev, now, cloud = _hidden_arc_scene(kw, start)
    hid = ~cloud.node_visible
    plain = spr_register(cloud.points, prev.nodes(M), WARM)
    err = _dist_to(plain.nodes, cloud.dense)
    j = np.flatnonzero(hid)[np.argmax(err[hid])]
    anchors = now.nodes(M)[[j - 1, j, (j + 1) % M]]
    held = spr_register(cloud.points, prev.nodes(M), WARM, anchors=anchors)
    d = _dist_to(held.nodes, cloud.dense)
    assert err[hid].max() > 0.02  # the template's rigid motion misplaces the arc
    assert d[hid].max() < 0.008
    assert np.sqrt(np.mean(d[~hid] ** 2)) < 2e-3
    # what is reported describes the cloud: the anchored node is still hidden from it
    assert held.hidden[j] and held.n_points == plain.n_points
    assert held.spacing_cv < 0.05


def test_no_anchors_zero_weight_and_an_empty_set_are_the_plain_registration(
    scene: tuple[RimCurve, RimCurve],
) -> None:
    prev, now = scene
    cloud = sample_rim_cloud(now, 3000, n_outliers=200, noise=0.002, occlusion=(0.3, 0.2), rng=7)
    plain = spr_register(cloud.points, prev.nodes(M), WARM)
    for kwargs in ({"anchors": now.nodes(M)[:3], "anchor_weight": 0.0},
                   {"anchors": np.zeros((0, 3))}):  # fmt: skip
        other = spr_register(cloud.points, prev.nodes(M), WARM, **kwargs)  # type: ignore[arg-type]
        np.testing.assert_array_equal(other.nodes, plain.nodes)
        np.testing.assert_array_equal(other.hidden, plain.hidden)


def test_a_heavier_anchor_pulls_its_node_closer() -> None:
    """One anchor 1 cm outside a fully visible rim: the fitted curve comes closer to it
    as its weight grows against the cloud's pull, and passes through it when the anchor
    outweighs the cloud near it."""
    from soibag.frames import resample_ring

    curve = RimCurve()
    nodes = curve.nodes(M)
    cloud = sample_rim_cloud(curve, 3000, n_outliers=0, noise=0.001, rng=8)
    radial = nodes[5] - nodes.mean(axis=0)
    anchor = nodes[5] + 0.01 * radial / np.linalg.norm(radial)
    gaps = []
    for w in (0.0, 0.5, 2.0, 20.0, 200.0):
        res = spr_register(cloud.points, nodes, WARM, anchors=anchor[None], anchor_weight=w)
        ring = resample_ring(res.nodes, 2000)
        gaps.append(float(np.min(np.linalg.norm(ring - anchor, axis=1))))
    assert gaps[0] > 0.008 and all(a > b for a, b in itertools.pairwise(gaps))
    assert gaps[-1] < 0.0015


def test_the_tracker_follows_a_hidden_gripper_with_its_held_points() -> None:
    """On the simulator: the right grasp's rim is cut from every cloud (as a gripper or
    the object hides it) while that arm moves 8 cm out and 4 cm down.  Without anchors
    the hidden arc keeps the template's shape and falls behind; with the held points as
    anchors it follows the gripper."""
    from soibag.frames import resample_ring
    from soibag.loop.grasps import GraspMonitor
    from soibag.objects import catalogue
    from soibag.perception import rim_cloud
    from soibag.scenarios import bagging_start
    from soibag.sim import BagRimSim, SimDepthCamera

    def worst_error(anchored: bool) -> float:
        start = bagging_start(catalogue()["coffee_box"], 1000)
        start["center"] = start["center"] - np.array([0.0, 0.0, 0.2])  # clear of the box
        sim = BagRimSim(**start)
        camera = SimDepthCamera(sim, rng=1000)
        held_at = GraspMonitor(held_offsets=sim.held_offsets()).held_points
        tracker = SPRTracker(32, perimeter=0.68)
        u = np.zeros(12)
        u[6], u[8] = 0.002, -0.001
        worst = 0.0
        for k in range(41):
            held = held_at(sim.poses())
            centre = held[1].mean(axis=0)
            cloud = rim_cloud(camera.capture())
            cloud = cloud[np.linalg.norm(cloud - centre, axis=1) > 0.08]
            res = tracker.update(cloud, anchors=held.reshape(-1, 3) if anchored else None)
            assert not res.lost
            ring = resample_ring(res.nodes, 600)
            truth = sim.rim()
            near = truth[np.linalg.norm(truth - centre, axis=1) < 0.08]
            if k:
                worst = max(worst, float(_dist_to(near, ring).max()))
                sim.step(u) if k < 40 else None
            else:
                sim.step(u)
        return worst

    assert worst_error(False) > 0.02
    assert worst_error(True) < 0.012


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"anchors": np.full((2, 3), np.nan)}, "anchors"),
     ({"anchors": np.zeros((2, 2))}, "anchors"),
     ({"anchors": np.zeros(3)}, "anchors"),
     ({"anchors": np.zeros((1, 3)), "anchor_weight": -1.0}, "anchor_weight"),
     ({"anchors": np.zeros((1, 3)), "anchor_weight": float("nan")}, "anchor_weight")],
)  # fmt: skip
def test_bad_anchors_raise(kwargs: dict[str, object], match: str) -> None:
    curve = RimCurve()
    cloud = sample_rim_cloud(curve, 500, n_outliers=0, rng=9).points
    with pytest.raises(ValueError, match=match):
        spr_register(cloud, curve.nodes(M), WARM, **kwargs)  # type: ignore[arg-type]
    tracker = SPRTracker(M, initial=curve.nodes(M))
    with pytest.raises(ValueError, match=match):
        tracker.update(cloud, **kwargs)  # type: ignore[arg-type]


def test_cloud_nodes_keep_the_cameras_word_against_a_wrong_anchor(
    scene: tuple[RimCurve, RimCurve],
) -> None:
    """Anchors 12 mm off the true rim, in a hidden arc (a grasp that slipped while the
    gripper still believes it holds the rim there): ``nodes`` are pulled toward them,
    ``cloud_nodes`` stay where the cloud alone puts the arc (as the plain registration
    does) — and where the cloud shows the rim both are on it."""
    prev, now = scene
    cloud = sample_rim_cloud(now, 5000, n_outliers=300, noise=0.002, occlusion=(0.55, 0.25), rng=3)
    hid = ~cloud.node_visible
    plain = spr_register(cloud.points, prev.nodes(M), WARM)
    np.testing.assert_array_equal(plain.cloud_nodes, plain.nodes)  # no anchors: the same
    j = np.flatnonzero(hid)[np.flatnonzero(hid).size // 2]
    true = now.nodes(M)
    off = true[[j - 1, j, j + 1]] + np.array([0.0, 0.0, 0.012])
    res = spr_register(cloud.points, prev.nodes(M), WARM, anchors=off)
    pulled = np.min(np.linalg.norm(res.nodes - off[1], axis=1))
    kept = np.min(np.linalg.norm(res.cloud_nodes - off[1], axis=1))
    free = np.min(np.linalg.norm(plain.nodes - off[1], axis=1))
    assert pulled < 0.5 * free and abs(kept - free) < 0.003
    seen = ~res.hidden  # where the cloud shows the rim, both rings are on it
    for ring in (res.nodes, res.cloud_nodes):
        assert float(_dist_to(ring[seen], cloud.dense).max()) < 0.004


def test_set_estimate_replaces_the_warm_start() -> None:
    curve = RimCurve()
    moved = curve.moved(translation=(0.03, 0.0, 0.0))
    cloud = sample_rim_cloud(moved, 3000, n_outliers=0, noise=0.001, rng=4).points
    tracker = SPRTracker(M, initial=curve.nodes(M))
    tracker.set_estimate(moved.nodes(M))
    np.testing.assert_array_equal(tracker.nodes, moved.nodes(M))
    res = tracker.update(cloud)
    assert not res.lost and not res.reinitialised
    assert float(_dist_to(res.nodes, moved.points()).max()) < 0.004
    for bad, match in ((np.zeros((M - 1, 3)), "nodes"), (np.full((M, 3), np.nan), "nodes")):
        with pytest.raises(ValueError, match=match):
            tracker.set_estimate(bad)
