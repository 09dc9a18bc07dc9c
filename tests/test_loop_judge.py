"""The success test's treatment of what the camera did not see (soibag.loop.judge).

The regression behind it: in ``soibag bench robustness --seed 0`` object 04 (a cylinder of
15.9 cm diameter, 0.80 of the size limit), start 0, the rim got caught under the object's
bottom on one side; the top-down camera could not see that arc and the tracker completed
it around the object, so the loop said "bagged" while the true rim was not around the
object (a false success).  ``tests/data/caught_under_cylinder.npz`` holds that run's last
frame: the tracked rim, which keypoints had data, the simulator's true rim.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from soibag.benchmarks.robustness import generate_object_specs
from soibag.loop import judge_bagging
from soibag.loop.judge import hidden_arcs, unseen_evidence
from soibag.objects import catalogue

DATA = Path(__file__).resolve().parent / "data" / "caught_under_cylinder.npz"


def circle(r: float, z: float, n: int = 32, c: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    t = 2 * np.pi * np.arange(n) / n
    return np.column_stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t), np.full(n, z)])


def ring_length(x: np.ndarray) -> float:
    return float(np.linalg.norm(np.roll(x, -1, axis=0) - x, axis=1).sum())


# ------------------------------------------------------------------ hidden arcs and bounds


def test_hidden_arcs_bound_the_true_arc_of_a_circle() -> None:
    r, n = 0.68 / (2 * math.pi), 32
    x = circle(r, 0.45, n)
    seen = np.ones(n, dtype=bool)
    seen[[5, 6, 7]] = False
    seen[[20, 21]] = False
    arcs = hidden_arcs(x, seen, 0.68, length_tol=0.0)
    assert [(a.first, a.last) for a in arcs] == [(4, 8), (19, 22)]
    # by hand: ω minus the 32 − 4 − 3 = 25 seen edges, minus the other run's chord
    edge = 2 * r * math.sin(math.pi / n)
    chord = [2 * r * math.sin(4 * math.pi / n), 2 * r * math.sin(3 * math.pi / n)]
    budget = 0.68 - 25 * edge
    assert arcs[0].length == pytest.approx(budget - chord[1], abs=1e-12)
    assert arcs[1].length == pytest.approx(budget - chord[0], abs=1e-12)
    assert all(a.consistent for a in arcs)
    # every point of the true (circular) arc lies in its ellipsoid
    for a, (t0, t1) in zip(arcs, [(4, 8), (19, 22)], strict=True):
        t = np.linspace(t0, t1, 200) * 2 * math.pi / n
        p = np.column_stack([r * np.cos(t), r * np.sin(t), np.full(t.size, 0.45)])
        s = np.linalg.norm(p - a.a, axis=1) + np.linalg.norm(p - a.b, axis=1)
        assert np.all(s <= a.length + 1e-12)
    assert hidden_arcs(x, np.ones(n, dtype=bool), 0.68) == ()


def test_seen_arcs_longer_than_the_rim_are_inconsistent() -> None:
    x = circle(0.68 / (2 * math.pi) * 1.2, 0.45)  # 20 % too long a ring
    seen = np.ones(32, dtype=bool)
    seen[10:13] = False
    (arc,) = hidden_arcs(x, seen, 0.68)
    assert not arc.consistent
    assert arc.length == pytest.approx(float(np.linalg.norm(arc.b - arc.a)))


def test_lowest_and_sample_against_a_dense_parametrisation() -> None:
    gen = np.random.default_rng(3)
    for _ in range(5):
        a, b = gen.normal(size=3) * 0.05, gen.normal(size=3) * 0.05
        c = float(np.linalg.norm(b - a))
        (arc,) = hidden_arcs(
            np.vstack([a, b, (a + b) / 2 + [0, 0, 1.0]]), [True, True, False], 2 * c + 1.0
        )  # the hidden node far off: the arc is a (length-bound) rope from b to a
        # the prolate spheroid |p − a| + |p − b| = L, parametrised: semi-axes L/2, β
        half = 0.5 * arc.length
        beta = math.sqrt(half**2 - 0.25 * c**2)
        u = (arc.b - arc.a) / c
        e1 = np.cross(u, gen.normal(size=3))
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(u, e1)
        th, ph = np.meshgrid(np.linspace(0, math.pi, 400), np.linspace(0, 2 * math.pi, 400))
        mid = 0.5 * (arc.a + arc.b)
        pts = (
            mid
            + (half * np.cos(th))[..., None] * u
            + (beta * np.sin(th) * np.cos(ph))[..., None] * e1
            + (beta * np.sin(th) * np.sin(ph))[..., None] * e2
        ).reshape(-1, 3)
        assert arc.lowest() == pytest.approx(float(pts[:, 2].min()), abs=1e-4)
        grid = arc.sample(0.05)
        sums = np.linalg.norm(grid - arc.a, axis=1) + np.linalg.norm(grid - arc.b, axis=1)
        assert np.all(sums <= arc.length + 1e-9)
        assert grid[:, 2].min() <= arc.lowest() + 0.05


# ------------------------------------------------------------------ the verdict


def test_the_caught_under_rim_is_not_judged_bagged() -> None:
    d = np.load(DATA)
    x, seen, true_rim, v = d["tracked"], d["observed"], d["true_rim"], d["bottom_vertices"]
    obj = generate_object_specs(8, rng=0)[4].build()  # the run's object
    assert np.allclose(np.sort(obj.bottom_vertices()[:, 0]), np.sort(v[:, 0]))
    # the frame reproduces the false success: the ground truth is not bagged ...
    truth = judge_bagging(true_rim, v, gamma=0.05)
    assert not truth.enclosed and truth.clearance < 0.025
    # ... the tracked rim taken whole says bagged (the old verdict) ...
    assert judge_bagging(x, v, gamma=0.05, enclose_margin=0.003).success
    # ... and the unseen keypoints, judged by where they could be, do not
    assert not seen.all()
    for surface in (None, obj.signed_distance):
        verdict = judge_bagging(
            x, v, gamma=0.05, enclose_margin=0.003, observed=seen, perimeter=0.68,
            surface=surface,
        )  # fmt: skip
        assert not verdict.success and not verdict.enclosed
        assert "did not see" in verdict.reason
        assert verdict.n_hidden == int((~seen).sum())


def test_arcs_hidden_by_the_grippers_do_not_block_a_true_bag() -> None:
    obj = catalogue()["canned_pineapple"]  # radius 4.2 cm
    v = obj.bottom_vertices()
    z0 = float(v[:, 2].min())
    r = 0.68 / (2 * math.pi)
    x = circle(r, z0 + 0.04)
    t = 2 * np.pi * np.arange(32) / 32
    x[:, 2] += 0.03 * np.cos(t) ** 2  # held high at the grippers (along x), sagging between
    seen = np.ones(32, dtype=bool)
    seen[[31, 0, 1, 15, 16, 17]] = False  # three keypoints under each gripper, far from the can
    omega = ring_length(x)
    for surface in (None, obj.signed_distance):
        ok = judge_bagging(x, v, gamma=0.05, enclose_margin=0.003, observed=seen,
                           perimeter=omega, surface=surface)  # fmt: skip
        assert ok.success, ok.reason
        assert ok.enclose_clearance == pytest.approx(r - 0.042, abs=2e-3)
    # the lowest bound of an arc, by hand: the arc from keypoint 14 to 18 may have the whole
    # slack, ω(1 + 3 %) minus the 24 seen edges minus the other arc's chord
    edges = np.linalg.norm(np.roll(x, -1, axis=0) - x, axis=1)
    chord = float(np.linalg.norm(x[18] - x[14]))
    other = float(np.linalg.norm(x[2] - x[30]))
    length = 1.03 * omega - float(edges[seen & np.roll(seen, -1)].sum()) - other
    sag = math.sqrt((length / 2) ** 2 - (chord / 2) ** 2)  # AB is horizontal (symmetric)
    ev = unseen_evidence(x, seen, v, gamma=0.05, perimeter=omega)
    assert ev.lowest == pytest.approx(min(x[seen, 2].min(), x[14, 2] - sag), abs=1e-9)
    # held at the same height as the rest, the arcs' bound hangs below γ/2: no claim
    flat = circle(r, z0 + 0.04)
    low = judge_bagging(flat, v, gamma=0.05, observed=seen, perimeter=omega)
    assert not low.success and "could hang that low" in low.reason


def test_an_unseen_arc_is_cut_by_the_object() -> None:
    # a rim tight around the coffee box, the arc along one long side unseen: its
    # ellipsoid reaches over the outline; the box fills the part of it that lies above
    # the bottom, so the arc can pass inside the outline only *under* the box
    obj = catalogue()["coffee_box"]
    v = obj.bottom_vertices()
    z0 = float(v[:, 2].min())
    seen = np.ones(32, dtype=bool)
    seen[4:12] = False
    high = circle(0.068, z0 + 0.06)
    (arc,) = hidden_arcs(high, seen, ring_length(high))
    assert arc.lowest() > z0 + 0.01  # the ellipsoid stays above the bottom
    blind = judge_bagging(high, v, gamma=0.05, observed=seen, perimeter=ring_length(high))
    assert not blind.enclosed and "under the object" in blind.reason
    cut = judge_bagging(high, v, gamma=0.05, observed=seen, perimeter=ring_length(high),
                        surface=obj.signed_distance)  # fmt: skip
    assert cut.enclosed, cut.reason
    # lower, the ellipsoid reaches under the bottom: no enclosure either way
    low = circle(0.068, z0 + 0.02)
    assert hidden_arcs(low, seen, ring_length(low))[0].lowest() < z0 - 0.01
    for surface in (None, obj.signed_distance):
        verdict = judge_bagging(low, v, gamma=0.05, observed=seen, perimeter=ring_length(low),
                                surface=surface)  # fmt: skip
        assert not verdict.enclosed and "under the object" in verdict.reason


def test_too_few_seen_keypoints_prove_nothing_and_bad_input() -> None:
    v = catalogue()["coffee_box"].bottom_vertices()
    x = circle(0.1, float(v[:, 2].min()) + 0.04)
    seen = np.zeros(32, dtype=bool)
    seen[:2] = True
    verdict = judge_bagging(x, v, gamma=0.05, observed=seen, perimeter=0.68)
    assert not verdict.success and "saw only 2 of 32" in verdict.reason
    with pytest.raises(ValueError, match="observed"):
        judge_bagging(x, v, gamma=0.05, observed=np.ones(31, dtype=bool), perimeter=0.68)
    seen[:10] = True
    with pytest.raises(ValueError, match="perimeter"):
        judge_bagging(x, v, gamma=0.05, observed=seen)
    with pytest.raises(ValueError, match="at least two"):
        hidden_arcs(x, np.eye(32, dtype=bool)[0], 0.68)
    # every keypoint seen: the same verdict as without ``observed``
    full = judge_bagging(x, v, gamma=0.05, observed=np.ones(32, dtype=bool), perimeter=0.68)
    assert full == judge_bagging(x, v, gamma=0.05)


def test_clearance_bound_bounds_the_verdicts_clearance() -> None:
    # rims around the coffee box at several heights, tilted, with 0-12 keypoints unseen
    # at random runs: the verdict's clearance (its lowest point, an unseen arc's bound
    # included) is never above the bound, and equals it when every keypoint is seen
    from soibag.loop.judge import clearance_bound

    obj = catalogue()["coffee_box"]
    v = obj.bottom_vertices()
    zb = float(v[:, 2].min())
    rng = np.random.default_rng(7)
    t = 2.0 * np.pi * np.arange(32) / 32
    for trial in range(40):
        h = rng.uniform(-0.05, 0.08)
        rim = np.stack([0.11 * np.cos(t), 0.08 * np.sin(t),
                        zb + h + 0.02 * np.cos(t + rng.uniform(0, 6.3))], axis=1)  # fmt: skip
        seen = np.ones(32, dtype=bool)
        n_hidden = int(rng.integers(0, 13))
        start = int(rng.integers(0, 32))
        seen[(start + np.arange(n_hidden)) % 32] = False
        verdict = judge_bagging(rim, v, gamma=0.05, observed=seen, perimeter=0.68,
                                surface=obj.signed_distance)  # fmt: skip
        bound = clearance_bound(rim, v, seen)
        assert verdict.clearance <= bound + 1e-15, trial
        assert bound == pytest.approx(float(rim[seen, 2].min()) - zb, abs=1e-15)
        if n_hidden == 0:
            assert verdict.clearance == pytest.approx(bound, abs=1e-15)
    # no keypoint seen, or None: the lowest of all
    assert clearance_bound(rim, v, np.zeros(32, dtype=bool)) == pytest.approx(
        float(rim[:, 2].min()) - zb
    )
    assert clearance_bound(rim, v) == clearance_bound(rim, v, np.ones(32, dtype=bool))


def test_clearance_bound_bad_input() -> None:
    from soibag.loop.judge import clearance_bound

    v = catalogue()["coffee_box"].bottom_vertices()
    rim = np.zeros((32, 3))
    with pytest.raises(ValueError, match="rim"):
        clearance_bound(rim[:, :2], v)
    with pytest.raises(ValueError, match="rim"):
        clearance_bound(np.where(np.eye(32, 3) > 0, np.nan, rim), v)
    with pytest.raises(ValueError, match="at least 3 keypoints"):
        clearance_bound(rim[:2], v)
    with pytest.raises(ValueError, match="bottom_vertices"):
        clearance_bound(rim, v[:, :2])
    with pytest.raises(ValueError, match="observed"):
        clearance_bound(rim, v, np.ones(31, dtype=bool))
