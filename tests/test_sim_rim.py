"""Tests of soibag.sim.rim.BagRimSim against closed forms and independent scipy solves."""

from __future__ import annotations

import logging
import math
import re

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from soibag.errors import SafetyViolation, UnitsWarning
from soibag.geometry import box_signed_distance_and_normal
from soibag.hardware.protocols import DualArm
from soibag.hardware.safety import SafetyLimits
from soibag.objects import catalogue
from soibag.scene import Box, Scene
from soibag.sim import BagRimSim, GraspSlip


def polygon_circumradius(perimeter: float, n: int) -> float:
    return perimeter / (2.0 * n * math.sin(math.pi / n))


def edge_lengths(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.roll(x, -1, axis=0) - x, axis=1)


def test_is_a_dual_arm_with_the_documented_shapes() -> None:
    sim = BagRimSim(n_nodes=24)
    assert isinstance(sim, DualArm)
    assert sim.poses().shape == (12,)
    assert sim.rim().shape == (24, 3)
    assert sim.grasp_positions().shape == (2, 3)
    assert sim.grasp_transforms().shape == (2, 4, 4)
    assert sim.clamped.shape == (2, 3)
    assert sim.perimeter == pytest.approx(0.68)
    assert sim.last_step is not None and sim.last_step.success
    sim.stop()  # quasi-static: nothing to halt, and the state is unchanged
    assert sim.rim().shape == (24, 3)


def test_stiff_ring_without_gravity_returns_to_a_circle_of_the_right_radius() -> None:
    n = 32
    # start squeezed (grasps 4 cm closer than the circle's diameter) ...
    radius = polygon_circumradius(0.68, n)
    sim = BagRimSim(n_nodes=n, gravity=0.0, stiffness=5e-3, separation=2 * radius - 0.04)
    squeezed = sim.rim()
    # ... then open them to the diameter and turn the pair by 0.2 rad about z
    angle = 0.2
    steps = 8
    for _ in range(steps):
        u = np.zeros(12)
        u[0], u[6] = -0.02 / steps, 0.02 / steps
        sim.step(u)
    centre = sim.grasp_positions().mean(axis=0)
    rot = Rotation.from_rotvec([0.0, 0.0, angle / steps])
    for _ in range(steps):
        p = sim.grasp_positions()
        new = centre + rot.apply(p - centre)
        r = sim.poses()
        u = np.zeros(12)
        for g in range(2):
            u[6 * g : 6 * g + 3] = new[g] - p[g]
            phi = Rotation.from_rotvec(r[6 * g + 3 : 6 * g + 6])
            u[6 * g + 3 : 6 * g + 6] = (rot * phi).as_rotvec() - r[6 * g + 3 : 6 * g + 6]
        sim.step(u)
        assert sim.last_step is not None and sim.last_step.success
    x = sim.rim()
    c = x.mean(axis=0)
    dist = np.linalg.norm(x - c, axis=1)
    assert np.ptp(x[:, 2]) < 1e-4  # planar (horizontal)
    np.testing.assert_allclose(dist, radius, atol=2e-4)
    assert np.max(np.abs(x - squeezed)) > 0.01  # it really moved
    # the ring turned with the grasps: node 0 sits where the left handle points
    left_dir = (x[0] - c)[:2] / np.linalg.norm((x[0] - c)[:2])
    expected = np.array([-math.cos(angle), -math.sin(angle)])
    np.testing.assert_allclose(left_dir, expected, atol=1e-3)


def _hanging_chain_reference(a: np.ndarray, b: np.ndarray, m: int, l0: float) -> np.ndarray:
    """Independent discrete hanging chain: m free nodes between fixed a and b, edges l0.

    Minimises the gravitational energy Σ z_i under exact edge-length constraints with
    SLSQP, from a start below the chord (so it finds the hanging, not an inverted, shape).
    """
    t = np.linspace(0.0, 1.0, m + 2)[1:-1, None]
    start = a + t * (b - a) - np.array([0.0, 0.0, 0.1]) * np.sin(np.pi * t)

    def full(y: np.ndarray) -> np.ndarray:
        return np.vstack([a, y.reshape(m, 3), b])

    cons = {
        "type": "eq",
        "fun": lambda y: np.sum(np.diff(full(y), axis=0) ** 2, axis=1) - l0**2,
    }
    res = minimize(
        lambda y: float(np.sum(y.reshape(m, 3)[:, 2])),
        start.ravel(),
        jac=lambda y: np.tile([0.0, 0.0, 1.0], m),
        constraints=[cons],
        method="SLSQP",
        options={"maxiter": 500, "ftol": 1e-14},
    )
    assert res.success
    out: np.ndarray = res.x.reshape(m, 3)
    return out


def test_hanging_ring_without_stiffness_matches_a_scipy_chain() -> None:
    n = 24
    sim = BagRimSim(n_nodes=n, stiffness=0.0, axial_stiffness=1e4, separation=0.2)
    assert sim.last_step is not None and sim.last_step.success
    x = sim.rim()
    l0 = sim.perimeter / n
    for chain in sim._chains:  # each free arc hangs between two clamped nodes
        a, b = x[(chain[0] - 1) % n], x[(chain[-1] + 1) % n]
        ref = _hanging_chain_reference(a, b, chain.size, l0)
        np.testing.assert_allclose(x[chain], ref, atol=3e-4)
        assert np.min(ref[:, 2]) < min(a[2], b[2]) - 0.05  # it really sags


def typical_commands(seed: int, n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        u = np.zeros(12)
        u[[0, 1, 2, 6, 7, 8]] = rng.uniform(-3e-3, 3e-3, 6)
        u[[3, 4, 5, 9, 10, 11]] = rng.uniform(-0.02, 0.02, 6)
        out.append(u)
    return out


def test_edge_lengths_are_held_in_normal_use() -> None:
    sim = BagRimSim(n_nodes=32)
    l0 = sim.perimeter / 32
    for u in typical_commands(3, 12):
        sim.step(u)
        assert sim.last_step is not None and sim.last_step.success
        lengths = edge_lengths(sim.rim())
        assert np.max(np.abs(lengths / l0 - 1.0)) < 0.01
        assert abs(sim.strain) < 0.01
        assert not sim.taut


def test_rotating_one_grasp_moves_the_rim_rigidly_near_it() -> None:
    n = 32
    sim = BagRimSim(n_nodes=n)
    x0 = sim.rim()
    p = sim.grasp_positions()[0]
    u = np.zeros(12)
    u[3] = 0.05  # left gripper: 0.05 rad about x, about its tool point
    sim.step(u)
    x1 = sim.rim()
    rigid = p + Rotation.from_rotvec([0.05, 0.0, 0.0]).apply(x0 - p)
    clamped = sim.clamped[0]
    np.testing.assert_allclose(x1[clamped], rigid[clamped], atol=1e-12)
    for i in (int(clamped[0]) - 1, int(clamped[-1]) + 1):  # the free neighbours
        moved = np.linalg.norm(x1[i % n] - x0[i % n])
        off = np.linalg.norm(x1[i % n] - rigid[i % n])
        assert moved > 1e-3
        assert off < 0.1 * moved
    np.testing.assert_array_equal(x1[sim.clamped[1]], x0[sim.clamped[1]])  # other grasp


def test_no_node_enters_the_object_while_the_rim_is_raised_around_it() -> None:
    obj = catalogue()["coffee_box"]
    # off-centre, so one side of the rim runs into the box's bottom and is pushed aside
    sim = BagRimSim(n_nodes=32, obj=obj, center=(0.0, 0.085, 0.31))
    u = np.zeros(12)
    u[2] = u[8] = 0.005
    contacts = 0
    for _ in range(28):
        sim.step(u)
        assert sim.last_step is not None and sim.last_step.success
        assert np.all(obj.signed_distance(sim.rim()) > 0.0)
        contacts = max(contacts, sim.last_step.n_contacts)
    assert contacts > 0
    assert sim.rim()[:, 2].max() > obj.bounds[0, 2]  # the rim did rise past the bottom


def test_starts_held_open_below_the_object() -> None:
    obj = catalogue()["grapefruit"]
    sim = BagRimSim(n_nodes=24, obj=obj)
    x = sim.rim()
    assert np.all(x[:, 2] < obj.bounds[0, 2])
    np.testing.assert_allclose(x[:, :2].mean(axis=0), obj.centroid[:2], atol=0.01)
    assert sim.obj is obj


def test_box_obstacle_contact() -> None:
    box = Box(center=(0.0, 0.0, 0.33), size=(0.05, 0.4, 0.02))  # a bar across the rim
    sim = BagRimSim(n_nodes=32, scene=Scene(obstacles=[box]), center=(0.0, 0.0, 0.28))
    u = np.zeros(12)
    u[2] = u[8] = 0.005
    contacts = 0
    for _ in range(24):
        sim.step(u)
        assert sim.last_step is not None and sim.last_step.success
        d, _ = box_signed_distance_and_normal(sim.rim(), box.center, box.size, box.rotation)
        assert np.all(d > 0.0)
        contacts = max(contacts, sim.last_step.n_contacts)
    assert contacts > 0


def test_box_signed_distance_matches_brute_force() -> None:
    rng = np.random.default_rng(0)
    rot = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    c, s = np.array([0.1, 0.0, 0.2]), np.array([0.1, 0.2, 0.05])
    pts = c + rng.uniform(-0.2, 0.2, (200, 3))
    d, nrm = box_signed_distance_and_normal(pts, c, s, rot)
    # brute force: distance to a dense sampling of the box's surface
    g = np.linspace(-0.5, 0.5, 41)
    faces = []
    for axis in range(3):
        a, b = np.meshgrid(g, g)
        for side in (-0.5, 0.5):
            f = np.zeros((a.size, 3))
            f[:, axis] = side
            f[:, (axis + 1) % 3] = a.ravel()
            f[:, (axis + 2) % 3] = b.ravel()
            faces.append(f)
    surf = c + (np.vstack(faces) * s) @ rot.T
    brute = np.min(np.linalg.norm(pts[:, None] - surf[None], axis=2), axis=1)
    inside = np.all(np.abs((pts - c) @ rot) <= s / 2, axis=1)
    np.testing.assert_allclose(np.abs(d), brute, atol=3e-3)
    assert np.all((d < 0) == inside)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0)


def test_taut_flag_and_strain_when_pulled_apart() -> None:
    sim = BagRimSim(n_nodes=24)
    assert not sim.taut and sim.slack > 0.1
    for _ in range(200):
        if sim.taut:
            break
        u = np.zeros(12)
        step = max(1e-3, min(3e-3, sim.slack * 0.1))
        u[0], u[6] = -step, step
        sim.step(u)
        # past the buckling point the symmetric rim is a saddle: still converges
        assert sim.last_step is not None and sim.last_step.success
    assert sim.taut
    assert sim.slack <= 0.005
    assert sim.strain > 0.0


def test_tearing_pull_and_grasp_into_object_are_refused() -> None:
    sim = BagRimSim(n_nodes=24)
    before = sim.rim()
    u = np.zeros(12)
    u[0], u[6] = -0.2, 0.2
    with pytest.raises(SafetyViolation, match="tear"):
        sim.step(u)
    np.testing.assert_array_equal(sim.rim(), before)

    obj = catalogue()["coffee_box"]
    sim = BagRimSim(n_nodes=24, obj=obj)
    up = np.zeros(12)
    x_left = sim.grasp_positions()[0]
    up[0:3] = obj.centroid - x_left + np.array([0.0, 0.0, 0.0])  # drive the left grasp inside
    before = sim.rim()
    with pytest.raises(SafetyViolation, match="object"):
        sim.step(up)
    np.testing.assert_array_equal(sim.rim(), before)


def test_safety_limits_refuse_large_commands() -> None:
    lim = SafetyLimits(0.005, 0.05)
    sim = BagRimSim(n_nodes=24, limits=lim)
    u = np.zeros(12)
    u[0] = 0.004
    sim.step(u)  # within limits
    u[0] = 0.02
    with pytest.raises(SafetyViolation, match="safety limits"):
        sim.step(u)


def test_deterministic_per_seed() -> None:
    cmds = typical_commands(5, 4)
    a, b, c = (BagRimSim(n_nodes=24, rng=seed) for seed in (11, 11, 12))
    for u in cmds:
        a.step(u)
        b.step(u)
    np.testing.assert_array_equal(a.rim(), b.rim())
    assert a.physics == b.physics
    assert a.physics != c.physics
    assert BagRimSim(n_nodes=24).physics.friction == pytest.approx(0.3)  # nominal, no rng


def test_randomised_population_spans_the_stated_ranges() -> None:
    phys = [BagRimSim(n_nodes=16, rng=s).physics for s in range(8)]
    per = np.array([p.perimeter for p in phys])
    assert np.all((per >= 0.68 * 0.98) & (per <= 0.68 * 1.02)) and np.ptp(per) > 0
    fr = np.array([p.friction for p in phys])
    assert np.all((fr >= 0.1) & (fr <= 0.6))


def test_bad_input_raises_clear_errors() -> None:
    sim = BagRimSim(n_nodes=16)
    before = sim.rim()
    with pytest.raises(ValueError, match="NaN"):
        sim.step(np.full(12, np.nan))
    with pytest.raises(ValueError, match="u must have shape"):
        sim.step(np.zeros(6))
    np.testing.assert_array_equal(sim.rim(), before)
    with pytest.raises(ValueError, match="perimeter"):
        BagRimSim(perimeter=-0.68)
    with pytest.raises(ValueError, match="n_nodes"):
        BagRimSim(n_nodes=0)
    with pytest.raises(ValueError, match="n_nodes"):
        BagRimSim(n_nodes=6)
    with pytest.raises(TypeError, match="n_nodes"):
        BagRimSim(n_nodes=16.5)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="unknown physical"):
        BagRimSim(bogus=1.0)
    with pytest.raises(ValueError, match="stiffness"):
        BagRimSim(n_nodes=16, stiffness=-1.0)
    with pytest.raises(ValueError, match="fabric_share"):
        BagRimSim(n_nodes=16, fabric_share=1.5)
    with pytest.raises(ValueError, match="friction"):
        BagRimSim(n_nodes=16, friction=float("nan"))
    with pytest.raises(TypeError, match="rng"):
        BagRimSim(n_nodes=16, rng="seed")  # type: ignore[arg-type]


def test_non_converged_step_is_reported(caplog: pytest.LogCaptureFixture) -> None:
    sim = BagRimSim(n_nodes=24, max_iterations=1, tol=1e-12)
    u = np.zeros(12)
    u[0], u[6], u[5] = -0.01, 0.01, 0.1
    with caplog.at_level(logging.WARNING, logger="soibag.sim.rim"):
        sim.step(u)
    assert sim.last_step is not None
    assert not sim.last_step.success
    assert "budget" in sim.last_step.message
    assert sim.last_step.iterations == 1
    assert np.all(np.isfinite(sim.rim()))
    assert any("not converged" in r.getMessage() for r in caplog.records)


def test_benchmark_smoke() -> None:
    from soibag.benchmarks.sim import run

    report = run(quick=True)
    for row in ("step (mixed Newton), free", "SLSQP reference", "nearly taut", "capture"):
        assert row in report
    # what it measured: the same equilibrium as SLSQP, faster, and taut differs from slack
    gap = float(re.search(r"equilibria ([\d.]+) µm", report).group(1))
    speed = float(re.search(r"speed-up ([\d.]+)×", report).group(1))
    diff = float(re.search(r"relative Frobenius difference ([\d.]+) %", report).group(1))
    assert gap < 1000.0 and speed > 1.0 and diff > 30.0


def test_energy_gradient_matches_finite_differences_in_contact() -> None:
    obj = catalogue()["coffee_box"]
    sim = BagRimSim(n_nodes=24, obj=obj, center=(0.0, 0.07, 0.31))
    u = np.zeros(12)
    u[2] = u[8] = 0.005
    while sim.last_step is not None and sim.last_step.n_contacts == 0:
        sim.step(u)
    sim.step(u)  # friction anchors now exist
    prob = sim._problem()
    assert prob.fric_nodes.size > 0
    rng = np.random.default_rng(0)
    y = sim.rim()[sim._free_nodes].ravel() + rng.normal(0.0, 2e-4, 3 * sim._free_nodes.size)
    g = prob.gradient(y)
    h = 1e-7
    eye = np.eye(y.size)
    fd = np.array([(prob.energy(y + h * e) - prob.energy(y - h * e)) / (2 * h) for e in eye])
    np.testing.assert_allclose(g, fd, atol=1e-5 * max(1.0, float(np.max(np.abs(g)))))


def test_odd_node_count_and_single_node_clamps() -> None:
    for kw in ({"n_nodes": 25}, {"n_nodes": 16, "clamp_nodes": 1}):
        # a generous wall-clock budget: the test is of the node counts, not of the speed
        # (the default 0.5 s per step can run out on a loaded machine)
        sim = BagRimSim(**kw, time_budget=10.0)  # type: ignore[arg-type]
        for u in typical_commands(9, 3):
            sim.step(u)
            assert sim.last_step is not None and sim.last_step.success
        assert abs(sim.strain) < 0.01


def banded_to_dense(ab: np.ndarray) -> np.ndarray:
    """Symmetric dense matrix from upper banded storage (scipy.linalg.solveh_banded's)."""
    u, m = ab.shape[0] - 1, ab.shape[1]
    out = np.zeros((m, m))
    for k in range(u + 1):  # row u - k holds the k-th superdiagonal
        diag = ab[u - k, k:]
        out[np.arange(m - k), np.arange(k, m)] = diag
        out[np.arange(k, m), np.arange(m - k)] = diag
    return out


@pytest.mark.parametrize("case", ["free", "contact", "single clamp"])
def test_banded_hessian_matches_differences_of_the_gradient(case: str) -> None:
    if case == "contact":
        sim = BagRimSim(n_nodes=24, obj=catalogue()["coffee_box"], center=(0.0, 0.07, 0.31))
        u = np.zeros(12)
        u[2] = u[8] = 0.005
        while sim.last_step is not None and sim.last_step.n_contacts == 0:
            sim.step(u)
        sim.step(u)  # friction anchors now exist
    elif case == "single clamp":
        sim = BagRimSim(n_nodes=16, clamp_nodes=1)  # bending couples the two arcs
    else:
        sim = BagRimSim(n_nodes=24)
    prob = sim._problem()
    if case == "contact":
        assert prob.fric_nodes.size > 0
    rng = np.random.default_rng(1)
    y = sim.rim()[sim._free_nodes].ravel() + rng.normal(0.0, 1e-4, 3 * sim._free_nodes.size)
    _, g, ab = prob.evaluate(y, 2)
    assert g is not None and ab is not None
    dense = banded_to_dense(ab)
    h = 1e-8
    fd = np.empty_like(dense)
    for j in range(y.size):
        e = np.zeros(y.size)
        e[j] = h
        fd[:, j] = (prob.gradient(y + e) - prob.gradient(y - e)) / (2 * h)
    scale = float(np.max(np.abs(dense)))
    np.testing.assert_allclose(dense, 0.5 * (fd + fd.T), atol=1e-5 * scale)
    assert np.max(np.abs(dense)) > 0.0


def test_lowest_eigenpair_matches_a_dense_eigensolver() -> None:
    from soibag.sim.rim import _lowest_eigenpair

    rng = np.random.default_rng(2)
    m, u = 40, 5
    a = rng.normal(size=(m, m))
    dense = a + a.T
    dense[np.abs(np.subtract.outer(np.arange(m), np.arange(m))) > u] = 0.0
    ab = np.zeros((u + 1, m))
    for k in range(u + 1):
        ab[u - k, k:] = np.diag(dense, k)
    lam, vec = _lowest_eigenpair(ab)
    w, v = np.linalg.eigh(dense)
    assert lam == pytest.approx(w[0], abs=1e-10)
    assert abs(float(vec @ v[:, 0])) == pytest.approx(1.0, abs=1e-10)
    np.testing.assert_allclose(dense @ vec, lam * vec, atol=1e-9)


@pytest.mark.parametrize("case", ["distinct", "degenerate", "one definite"])
def test_lowest_eigenpair_of_uncoupled_blocks(case: str) -> None:
    from soibag.sim.rim import _lowest_eigenpair

    rng = np.random.default_rng(3)
    m1, m2, u = 18, 21, 4
    dense = np.zeros((m1 + m2, m1 + m2))
    for lo, hi in ((0, m1), (m1, m1 + m2)):
        a = rng.normal(size=(hi - lo, hi - lo))
        blk = a + a.T
        blk[np.abs(np.subtract.outer(np.arange(hi - lo), np.arange(hi - lo))) > u] = 0.0
        dense[lo:hi, lo:hi] = blk
    w1 = np.linalg.eigvalsh(dense[:m1, :m1])[0]
    w2 = np.linalg.eigvalsh(dense[m1:, m1:])[0]
    if case == "degenerate":  # shift the second block so both share the lowest eigenvalue
        dense[m1:, m1:] += (w1 - w2) * np.eye(m2)
    elif case == "one definite":  # the first block positive definite
        dense[:m1, :m1] += (1.0 - w1) * np.eye(m1)
    m = m1 + m2
    ab = np.zeros((u + 1, m))
    for k in range(u + 1):
        ab[u - k, k:] = np.diag(dense, k)
    lam, vec = _lowest_eigenpair(ab, [(0, m1), (m1, m)])
    w = np.linalg.eigvalsh(dense)
    assert lam == pytest.approx(w[0], abs=1e-10)
    assert np.linalg.norm(vec) == pytest.approx(1.0)
    np.testing.assert_allclose(dense @ vec, lam * vec, atol=1e-8)


def test_perimeter_in_millimetres_warns() -> None:
    with pytest.warns(UnitsWarning, match="perimeter = 680 m.*millimetres"):
        BagRimSim(perimeter=680.0, n_nodes=16, time_budget=0.05, max_iterations=5)


def test_step_report_repr_is_one_line() -> None:
    sim = BagRimSim()
    text = repr(sim.last_step)
    assert text.startswith("StepReport(success=True") and "\n" not in text


# ---------------------------------------------------------------- grasp slip (fault injection)


def held_in_world(offsets: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Independent carry of gripper-frame points to the world: p_g + R(φ_g) o, (2, k, 3)."""
    out = np.empty_like(offsets)
    for g in range(2):
        rot = Rotation.from_rotvec(pose[6 * g + 3 : 6 * g + 6])
        out[g] = pose[6 * g : 6 * g + 3] + rot.apply(offsets[g])
    return out


def free_arcs(sim: BagRimSim) -> list[np.ndarray]:
    """The rim's free arcs (node indices in ring order) between the two clamps."""
    n = sim.n_nodes
    clamped = set(sim.clamped.ravel().tolist())
    start = int(sim.clamped[0, -1])
    arcs: list[list[int]] = [[]]
    for i in range(1, n + 1):
        j = (start + i) % n
        if j in clamped:
            if arcs[-1]:
                arcs.append([])
        else:
            arcs[-1].append(j)
    return [np.array(a) for a in arcs if a]


def test_a_scheduled_slip_moves_the_truth_but_not_what_the_gripper_believes() -> None:
    slip = np.array([0.0, 0.0, -0.01])
    sim = BagRimSim(n_nodes=24, faults=(GraspSlip(grasp=0, at_step=3, offset=slip),))
    nominal = sim.held_offsets()
    u = np.zeros(12)
    u[2] = u[8] = 0.003  # raise both arms 3 mm per step
    for k in range(1, 7):
        sim.step(u)
        assert sim.step_count == k
        assert sim.last_step is not None and sim.last_step.success
        np.testing.assert_array_equal(sim.held_offsets(), nominal)  # the gripper's belief
        truth = sim.clamped_positions()
        believed = held_in_world(nominal, sim.poses())
        moved = np.linalg.norm(truth - believed, axis=2)
        if k < 3:
            np.testing.assert_allclose(moved, 0.0, atol=1e-12)
            np.testing.assert_array_equal(sim.grasp_slip(), 0.0)
        else:  # from the third step on, the left rim sits 1 cm lower in its gripper
            np.testing.assert_allclose(truth[0] - believed[0], np.tile(slip, (3, 1)), atol=1e-12)
            np.testing.assert_allclose(moved[1], 0.0, atol=1e-12)
            np.testing.assert_allclose(sim.grasp_slip(), [slip, [0.0, 0.0, 0.0]], atol=1e-15)
    # the rim keeps its length: the same nodes stay clamped, the edges are near rest length
    assert abs(sim.strain) < 2e-3
    np.testing.assert_allclose(edge_lengths(sim.rim()), sim.perimeter / 24, rtol=5e-3)


def test_slipped_clamp_follows_a_rotated_gripper_at_its_new_offset() -> None:
    sim = BagRimSim(n_nodes=24)
    slip = np.array([0.004, 0.0, -0.008])
    sim.slip(1, slip)
    assert sim.step_count == 0  # a slip is not a control step
    u = np.zeros(12)
    u[9:12] = [0.05, -0.03, 0.04]  # turn the right gripper
    for _ in range(4):
        sim.step(u)
        assert sim.last_step is not None and sim.last_step.success
    truth = sim.clamped_positions()
    slipped = sim.held_offsets() + np.stack([np.zeros(3), slip])[:, None]
    np.testing.assert_allclose(truth, held_in_world(slipped, sim.poses()), atol=1e-12)
    believed = held_in_world(sim.held_offsets(), sim.poses())
    assert np.linalg.norm(truth[1] - believed[1], axis=1).min() > 0.008


def test_after_a_slip_the_hanging_arcs_match_a_scipy_chain() -> None:
    """The slipped state is a true equilibrium: each free arc (no bending stiffness) is the
    discrete hanging chain between its new end points, solved independently by SLSQP."""
    n = 24
    sim = BagRimSim(n_nodes=n, stiffness=0.0, axial_stiffness=1e4, separation=0.2)
    sim.slip(0, (0.0, 0.0, -0.012))
    assert sim.last_step is not None and sim.last_step.success
    x = sim.rim()
    l0 = sim.perimeter / n
    arcs = free_arcs(sim)
    assert len(arcs) == 2
    for arc in arcs:
        a, b = x[(arc[0] - 1) % n], x[(arc[-1] + 1) % n]
        ref = _hanging_chain_reference(a, b, arc.size, l0)
        np.testing.assert_allclose(x[arc], ref, atol=3e-4)
    # the left end of each arc really dropped by the slip
    left = sim.clamped[0]
    np.testing.assert_allclose(x[left, 2] - x[sim.clamped[1], 2], -0.012, atol=1e-12)


def test_a_refused_step_leaves_the_slip_pending() -> None:
    sim = BagRimSim(n_nodes=24, faults=[GraspSlip(grasp=1, at_step=1, offset=(0.0, 0.0, -0.01))])
    before = sim.rim()
    tear = np.zeros(12)
    tear[0], tear[6] = -0.2, 0.2
    with pytest.raises(SafetyViolation, match="tear"):
        sim.step(tear)
    np.testing.assert_array_equal(sim.rim(), before)
    assert sim.step_count == 0
    np.testing.assert_array_equal(sim.grasp_slip(), 0.0)
    sim.step(np.zeros(12))  # the next accepted step carries the slip
    assert sim.step_count == 1
    np.testing.assert_allclose(sim.grasp_slip()[1], [0.0, 0.0, -0.01])


def test_the_same_faults_give_the_same_run() -> None:
    faults = (GraspSlip(0, 2, (0.0, 0.003, -0.01)), GraspSlip(1, 3, (0.0, 0.0, -0.005)))
    a, b = (BagRimSim(n_nodes=24, rng=3, faults=faults) for _ in range(2))
    for u in typical_commands(2, 4):
        a.step(u)
        b.step(u)
    np.testing.assert_array_equal(a.rim(), b.rim())
    np.testing.assert_allclose(a.grasp_slip(), [[0.0, 0.003, -0.01], [0.0, 0.0, -0.005]])
    assert a.faults == faults


def test_bad_slips_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match=r"GraspSlip\.grasp"):
        GraspSlip(grasp=2, at_step=1, offset=(0.0, 0.0, -0.01))
    with pytest.raises(TypeError, match=r"GraspSlip\.grasp"):
        GraspSlip(grasp=0.5, at_step=1, offset=(0.0, 0.0, -0.01))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"GraspSlip\.at_step"):
        GraspSlip(grasp=0, at_step=0, offset=(0.0, 0.0, -0.01))
    with pytest.raises(ValueError, match=r"GraspSlip\.offset"):
        GraspSlip(grasp=0, at_step=1, offset=(0.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match=r"GraspSlip\.offset must have shape"):
        GraspSlip(grasp=0, at_step=1, offset=(0.0, 0.01))
    with pytest.raises(TypeError, match="faults must be a sequence"):
        BagRimSim(n_nodes=16, faults=GraspSlip(0, 1, (0.0, 0.0, -0.01)))  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"faults\[0\]"):
        BagRimSim(n_nodes=16, faults=("slip",))  # type: ignore[list-item]
    sim = BagRimSim(n_nodes=16)
    before = sim.rim()
    with pytest.raises(ValueError, match=r"GraspSlip\.grasp"):
        sim.slip(3, (0.0, 0.0, -0.01))
    with pytest.raises(ValueError, match=r"GraspSlip\.offset"):
        sim.slip(0, (0.0, 0.0, float("inf")))
    with pytest.raises(ValueError, match=r"offset.*tear"):
        sim.slip(0, (-0.3, 0.0, 0.0))  # would pull the rim apart
    np.testing.assert_array_equal(sim.rim(), before)
    np.testing.assert_array_equal(sim.grasp_slip(), 0.0)
    obj = catalogue()["coffee_box"]
    sim = BagRimSim(n_nodes=24, obj=obj)
    up = obj.centroid - sim.clamped_positions()[0].mean(axis=0)
    with pytest.raises(ValueError, match=r"offset.*object"):
        sim.slip(0, up)  # would push the held rim into the box
    assert GraspSlip(0, 1, (0.0, 0.0, -0.01)).describe() == "grasp 0 by (0.0, 0.0, -10.0) mm"
