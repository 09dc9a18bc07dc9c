"""Tests of soibag.mpc: both backends against an independent bounded least squares, the
closed form, the box QP against enumeration, closed-loop tracking and bad input."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from soibag.control import MPCSolution, ShapeController, target_window
from soibag.mpc import BoxQPResult, MPCConfig, ShapeMPC, box_qp, mpc_cost


def literal_matrices(
    x: np.ndarray, J: np.ndarray, targets: np.ndarray, cfg: MPCConfig
) -> tuple[np.ndarray, np.ndarray]:
    """eq43/eq44 as printed: x̄ = D x + Θ ū with Θ = L_h ⊗ Ĵ, stacked into ‖A ū − b‖²."""
    h = cfg.horizon
    n3 = J.shape[0]
    L = np.tril(np.ones((h, h)))
    Theta = np.kron(L, J)
    D = np.kron(np.ones((h, 1)), np.eye(n3))
    lam1 = np.kron(np.diag(cfg.state_weights), np.eye(n3))
    lam2 = np.kron(np.diag(cfg.input_weights), np.eye(12))
    target = targets.reshape(-1)
    A = np.vstack([np.sqrt(lam1) @ Theta, np.sqrt(lam2)])
    b = np.concatenate([np.sqrt(lam1) @ (target - D @ x.reshape(-1)), np.zeros(12 * h)])
    return A, b


def reference_solution(
    x: np.ndarray, J: np.ndarray, targets: np.ndarray, cfg: MPCConfig
) -> tuple[np.ndarray, float]:
    """Bounded-variable least squares (Stark–Parker active set) on the literal matrices."""
    A, b = literal_matrices(x, J, targets, cfg)
    bound = np.tile(cfg.u_bound, cfg.horizon)
    res = lsq_linear(A, b, bounds=(-bound, bound), method="bvls", tol=1e-14, lsmr_tol=None)
    z = res.x
    return z.reshape(cfg.horizon, 12), float(np.sum((A @ z - b) ** 2))


def random_problem(
    n_x: int, h: int, seed: int, reach: float = 0.05
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n_x, 3)) * 0.1
    J = rng.normal(size=(3 * n_x, 12)) * 0.5
    steps = rng.normal(size=(h, n_x, 3)) * reach
    targets = x[None] + np.cumsum(steps, axis=0)
    return x, J, targets


CASES = [
    (3, 2, 0, 0.05, {}),
    (4, 3, 1, 0.05, {"u_max": 0.004}),
    (5, 4, 2, 0.02, {"state_weight": (1.0, 0.5, 2.0, 3.0), "input_weight": (0.1, 0.01, 0.02, 1.0)}),
    (6, 5, 3, 0.2, {"input_weight": 1e-3}),
]


@pytest.mark.parametrize(("n_x", "h", "seed", "reach", "options"), CASES)
def test_backends_equal_each_other_and_bounded_least_squares(
    n_x: int, h: int, seed: int, reach: float, options: dict[str, object]
) -> None:
    x, J, targets = random_problem(n_x, h, seed, reach)
    cfg = MPCConfig(horizon=h, **options)  # type: ignore[arg-type]
    u_ref, cost_ref = reference_solution(x, J, targets, cfg)
    bound = cfg.u_bound
    fast = ShapeMPC(n_x, cfg).solve(x, J, targets)
    ref = ShapeMPC(n_x, cfg, backend="cvxpy").solve(x, J, targets)
    n_active = int(np.sum(np.isclose(np.abs(u_ref), bound, rtol=0, atol=1e-12)))
    assert 0 < n_active < u_ref.size  # the case really has bounds active (and free entries)
    for sol in (fast, ref):
        assert sol.success
        assert np.all(np.abs(sol.u_seq) <= bound)  # held exactly, no tolerance
        np.testing.assert_array_equal(sol.u, sol.u_seq[0])
        assert sol.cost == pytest.approx(cost_ref, rel=1e-6)
    assert fast.cost == pytest.approx(cost_ref, rel=1e-10)
    np.testing.assert_allclose(fast.u_seq, u_ref, rtol=0, atol=1e-9)
    # Clarabel stops at its default gap tolerance: u agrees to ~1e-4 of the bound
    np.testing.assert_allclose(ref.u_seq, u_ref, rtol=0, atol=1e-3 * bound.max())
    # predicted rims: eq43 literally
    A_pred = np.kron(np.tril(np.ones((h, h))), J) @ fast.u_seq.reshape(-1)
    pred = np.tile(x.reshape(-1), h) + A_pred
    np.testing.assert_allclose(fast.predicted.reshape(-1), pred, atol=1e-12)
    assert mpc_cost(x, J, targets, fast.u_seq, cfg) == pytest.approx(fast.cost, rel=1e-12)


def test_unconstrained_case_is_the_closed_form() -> None:
    n_x, h = 6, 4
    x, J, targets = random_problem(n_x, h, 11)
    cfg = MPCConfig(horizon=h, u_max=1e3, input_weight=(0.02, 0.03, 0.05, 0.1))
    A, b = literal_matrices(x, J, targets, cfg)
    H = A.T @ A  # = Θᵀ Λ1 Θ + Λ2
    g = A.T @ b  # = Θᵀ Λ1 (x̄* − D x)
    z = np.linalg.solve(H, g)
    assert np.max(np.abs(z)) < 1e3  # really unconstrained
    for backend in ("fast", "cvxpy"):
        sol = ShapeMPC(n_x, cfg, backend=backend).solve(x, J, targets)
        tol = 1e-10 if backend == "fast" else 1e-6
        np.testing.assert_allclose(sol.u_seq.reshape(-1), z, rtol=0, atol=tol * np.abs(z).max())


def test_warm_start_changes_nothing_but_the_work() -> None:
    n_x, h = 8, 6
    warm = ShapeMPC(n_x, MPCConfig(horizon=h))
    cold = ShapeMPC(n_x, MPCConfig(horizon=h, warm_start=False))
    for seed in range(6):
        x, J, targets = random_problem(n_x, h, 20 + seed, 0.03)
        a, b = warm.solve(x, J, targets), cold.solve(x, J, targets)
        np.testing.assert_allclose(a.u_seq, b.u_seq, rtol=0, atol=1e-10)
    warm.reset()
    assert warm._prev is None


def kkt_by_enumeration(H: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The box-QP minimiser by trying every assignment of free / at-lo / at-hi."""
    n = q.size
    best, best_val = None, np.inf
    for pattern in itertools.product((0, 1, 2), repeat=n):
        p = np.array(pattern)
        z = np.where(p == 1, lo, np.where(p == 2, hi, 0.0))
        free = p == 0
        if free.any():
            rhs = -(q[free] + H[np.ix_(free, ~free)] @ z[~free])
            z[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
        if np.all(z >= lo - 1e-12) and np.all(z <= hi + 1e-12):
            val = 0.5 * z @ H @ z + q @ z
            if val < best_val:
                best, best_val = z, val
    assert best is not None
    return best


@pytest.mark.parametrize("seed", range(5))
def test_box_qp_matches_enumeration(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 6
    M = rng.normal(size=(n, n))
    H = M @ M.T + 0.05 * np.eye(n)
    q = rng.normal(size=n) * 2.0
    lo = -rng.uniform(0.1, 1.0, n)
    hi = rng.uniform(0.1, 1.0, n)
    want = kkt_by_enumeration(H, q, lo, hi)
    res = box_qp(H, q, lo, hi, z0=rng.uniform(lo, hi))
    assert isinstance(res, BoxQPResult) and res.success and res.status == "optimal"
    np.testing.assert_allclose(res.z, want, rtol=0, atol=1e-9)
    assert np.all(res.z >= lo) and np.all(res.z <= hi)
    assert res.value == pytest.approx(0.5 * want @ H @ want + q @ want, rel=1e-10)


def test_box_qp_budgets_and_bad_input() -> None:
    rng = np.random.default_rng(9)
    n = 40
    M = rng.normal(size=(n, n))
    H = M @ M.T + 1e-3 * np.eye(n)
    q = rng.normal(size=n) * 10.0
    lo, hi = -np.ones(n), np.ones(n)
    res = box_qp(H, q, lo, hi, max_iterations=1)
    assert res.status == "iteration_limit" and not res.success
    assert np.all(res.z >= lo) and np.all(res.z <= hi) and np.isfinite(res.value)
    assert res.value <= 0.0  # no worse than the start z = 0
    with pytest.raises(ValueError, match="H"):
        box_qp(np.ones((3, 4)), np.ones(3), -np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="q"):
        box_qp(np.eye(3), np.ones(2), -np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="lo"):
        box_qp(np.eye(3), np.ones(3), np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="positive definite"):
        box_qp(-np.eye(3), np.ones(3), -np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="H"):
        box_qp(np.full((3, 3), np.nan), np.ones(3), -np.ones(3), np.ones(3))


def test_iteration_budget_of_the_mpc_gives_a_feasible_flagged_answer() -> None:
    n_x, h = 10, 8
    x, J, targets = random_problem(n_x, h, 31, 0.3)
    sol = ShapeMPC(n_x, MPCConfig(horizon=h, max_iterations=1)).solve(x, J, targets)
    full = ShapeMPC(n_x, MPCConfig(horizon=h)).solve(x, J, targets)
    assert full.success
    assert not sol.success and sol.status == "iteration_limit" and sol.iterations == 1
    assert np.all(np.abs(sol.u_seq) <= MPCConfig().u_bound) and np.isfinite(sol.cost)
    assert sol.cost >= full.cost


def test_closed_loop_tracks_a_path_on_a_linear_plant() -> None:
    """The MPC with a Broyden-free exact model follows a path to within 0.5 mm."""
    rng = np.random.default_rng(12)
    n_x, h = 12, 6
    t = np.linspace(0.0, 2.0 * np.pi, n_x, endpoint=False)
    x0 = np.column_stack([0.1 * np.cos(t), 0.08 * np.sin(t), np.zeros(n_x)])
    J = np.zeros((3 * n_x, 12))
    for i in range(n_x):
        wl = 0.5 * (1.0 + np.cos(t[i]))
        J[3 * i : 3 * i + 3, 0:3] = wl * np.eye(3)
        J[3 * i : 3 * i + 3, 6:9] = (1.0 - wl) * np.eye(3)
    J[:, [3, 4, 5, 9, 10, 11]] = 0.02 * rng.normal(size=(3 * n_x, 6))
    # reachable goal: the plant's own image of a pose change, reached along 30 waypoints
    r_goal = np.r_[0.04, 0.02, 0.08, 0.0, 0.0, 0.0, -0.03, 0.01, 0.08, 0.0, 0.0, 0.0]
    path = np.array([x0 + (J @ (s * r_goal)).reshape(n_x, 3) for s in np.linspace(0, 1, 30)])
    ctrl = ShapeMPC(n_x, MPCConfig(horizon=h))
    x = x0.copy()
    index = 0
    errors = []

    def dist(k: int) -> float:
        return float(np.max(np.linalg.norm(x - path[k], axis=1)))

    for _ in range(120):
        # advance past every waypoint reached or already left behind
        while index < len(path) - 1 and (dist(index) < 2e-3 or dist(index + 1) < dist(index)):
            index += 1
        sol = ctrl.solve(x, J, target_window(path, index, h))
        assert np.all(np.abs(sol.u) <= MPCConfig().u_bound)
        x = x + (J @ sol.u).reshape(n_x, 3)
        errors.append(float(np.max(np.linalg.norm(x - path[-1], axis=1))))
    assert index == len(path) - 1
    assert errors[-1] < 5e-4
    assert errors[-1] < 0.01 * errors[0]


def test_user_constraints_on_the_reference_backend() -> None:
    n_x, h = 4, 3
    x, J, targets = random_problem(n_x, h, 41, 0.05)
    cfg = MPCConfig(horizon=h, backend="cvxpy")
    free = ShapeMPC(n_x, cfg).solve(x, J, targets)
    cap = 0.5 * float(np.abs(free.u_seq[:, 0]).max())

    def limit_first_entry(u: object, predicted: object) -> list[object]:
        return [u[:, 0] <= cap, u[:, 0] >= -cap]  # type: ignore[index]

    mpc = ShapeMPC(n_x, cfg, constraints=limit_first_entry)
    assert mpc.problem.problem.is_dpp()
    sol = mpc.solve(x, J, targets)
    assert sol.success
    assert np.all(np.abs(sol.u_seq[:, 0]) <= cap + 1e-7)
    assert sol.cost >= free.cost - 1e-9
    with pytest.raises(ValueError, match="cvxpy"):
        ShapeMPC(n_x, MPCConfig(horizon=h), constraints=limit_first_entry)


def test_reference_problem_is_dpp_and_built_once() -> None:
    mpc = ShapeMPC(5, MPCConfig(horizon=3, backend="cvxpy"))
    p = mpc.problem
    assert p.problem.is_dpp()
    assert p.u.shape == (3, 12) and p.predicted.shape == (3, 15)
    x, J, targets = random_problem(5, 3, 2)
    mpc.solve(x, J, targets)
    assert mpc.problem is p


def test_solution_shapes_and_repr() -> None:
    mpc = ShapeMPC(7, horizon=4)
    assert repr(mpc) == "ShapeMPC(n_x=7, horizon=4, backend='fast')"
    assert isinstance(mpc, ShapeController)
    assert mpc.horizon == 4
    x, J, targets = random_problem(7, 4, 3)
    sol = mpc.solve(x.tolist(), J, targets)  # array-likes are accepted
    assert isinstance(sol, MPCSolution)
    assert sol.u.shape == (12,) and sol.u_seq.shape == (4, 12) and sol.predicted.shape == (4, 7, 3)
    assert sol.solve_time_s > 0.0 and sol.iterations >= 0
    text = repr(sol)
    assert "\n" not in text and text.startswith("MPCSolution(") and "array(4, 12)" in text


@pytest.mark.parametrize(
    ("which", "value", "match"),
    [
        ("x", np.ones((6, 3)), "x"),
        ("x", np.full((5, 3), np.nan), "x"),
        ("J", np.ones((15, 11)), "J"),
        ("J", np.ones((12, 12)), "J"),
        ("J", np.r_[np.ones((14, 12)), np.full((1, 12), np.inf)], "J"),
        ("J", np.r_[np.full((1, 12), np.inf), np.full((1, 12), -np.inf), np.ones((13, 12))], "J"),
        ("x", np.r_[np.full((1, 3), np.inf), np.full((1, 3), -np.inf), np.ones((3, 3))], "x"),
        ("targets", np.ones((2, 5, 3)), "targets"),
        ("targets", np.ones((3, 4, 3)), "targets"),
        ("targets", np.full((3, 5, 3), np.nan), "targets"),
    ],
)
@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
def test_solve_bad_input(which: str, value: np.ndarray, match: str, backend: str) -> None:
    x, J, targets = random_problem(5, 3, 0)
    args = {"x": x, "J": J, "targets": targets, which: value}
    mpc = ShapeMPC(5, horizon=3, backend=backend)
    with pytest.raises(ValueError, match=match):
        mpc.solve(args["x"], args["J"], args["targets"])


def test_huge_input_overflowing_the_solve_is_refused() -> None:
    x, J, targets = random_problem(5, 3, 0)
    J = J.copy()
    J[0, :] = 1e200  # finite, but ĴᵀĴ overflows
    with pytest.raises(ValueError, match="overflow"):
        ShapeMPC(5, horizon=3).solve(x, J, targets)
    J[0, :] = 1e307  # the sum in the quick finiteness test overflows: the careful one runs
    with pytest.raises(ValueError, match="overflow"):
        ShapeMPC(5, horizon=3).solve(x, J, targets)


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"horizon": 0}, ValueError),
        ({"horizon": 2.5}, TypeError),
        ({"state_weight": -1.0}, ValueError),
        ({"state_weight": (1.0, 2.0)}, ValueError),
        ({"input_weight": 0.0}, ValueError),
        ({"input_weight": (1.0,) * 9 + (0.0,)}, ValueError),
        ({"u_max": 0.0}, ValueError),
        ({"u_max": (0.01,) * 11}, ValueError),
        ({"u_max": np.nan}, ValueError),
        ({"backend": "osqp"}, ValueError),
        ({"max_iterations": 0}, ValueError),
        ({"time_limit": 0.0}, ValueError),
        ({"tol": 1.0}, ValueError),
        ({"warm_start": 1}, TypeError),
    ],
)
def test_config_bad_values(kwargs: dict[str, object], error: type[Exception]) -> None:
    with pytest.raises(error):
        MPCConfig(**kwargs)  # type: ignore[arg-type]


def test_config_normalises_sequences_and_overrides() -> None:
    cfg = MPCConfig(horizon=3, state_weight=np.array([1.0, 2.0, 3.0]), u_max=0.01)
    assert cfg.state_weight == (1.0, 2.0, 3.0)
    np.testing.assert_array_equal(cfg.state_weights, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(cfg.input_weights, [0.01] * 3)
    np.testing.assert_array_equal(cfg.u_bound, np.full(12, 0.01))
    assert ShapeMPC(4, cfg, horizon=3, u_max=0.02).config.u_max == 0.02
    with pytest.raises(TypeError, match="unknown MPC option"):
        ShapeMPC(4, cfg, horizont=3)
    # the numba engine is gone: its argument is refused, by name
    with pytest.raises(TypeError, match="engine"):
        MPCConfig(engine="numpy")  # type: ignore[call-arg]
    with pytest.raises(TypeError, match="engine"):
        ShapeMPC(4, engine="numpy")
    with pytest.raises(TypeError, match="config"):
        ShapeMPC(4, {"horizon": 3})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_x"):
        ShapeMPC(2)


def test_benchmark_smoke_and_its_problems_have_bounds_active() -> None:
    from soibag.benchmarks.mpc import closed_loop_problems, realistic_jacobian, run

    problems = closed_loop_problems(12, 5, 6, rng=1)
    assert len(problems) == 6 and problems[0].targets.shape == (5, 12, 3)
    cfg = MPCConfig(horizon=5)
    sol = ShapeMPC(12, cfg).solve(problems[-1].x, problems[-1].J, problems[-1].targets)
    assert np.any(np.isclose(np.abs(sol.u_seq), cfg.u_bound, rtol=0, atol=1e-12))
    J = realistic_jacobian(problems[0].x, (0, 6), rng=0)
    assert J.shape == (36, 12) and np.all(np.isfinite(J))
    text = run(quick=True)
    # both sets: the linear plant's and the problems recorded from the simulated loop
    assert text.count("median CPU ms") == 2 and text.count("max |du| vs ref") == 2
    assert "recorded from the closed loop" in text
    # the CPU-time ratio column of the fast rows: fast is faster on both sets
    rows = [line for line in text.splitlines() if line.startswith("| fast")]
    assert len(rows) == 2
    ratios = [float(row.split("|")[5].strip().rstrip("x")) for row in rows]
    assert min(ratios) > 1.0


@pytest.mark.parametrize("state_weight", [(1.0, 0.5, 2.0, 3.0), (0.0, 1.0, 0.0, 2.0)])
def test_structured_inverse_and_hessian_match_numpy_kron(state_weight: tuple[float, ...]) -> None:
    """H⁻¹ from the two small eigendecompositions, and H = Ã ⊗ Ĝ + E, against numpy."""
    h = 4
    mpc = ShapeMPC(5, horizon=h, state_weight=state_weight, input_weight=(0.01, 0.02, 0.1, 1.0))
    J = np.random.default_rng(5).normal(size=(15, 12))
    G = J.T @ J
    H = np.kron(mpc._basis.At, G) + np.eye(12 * h)
    np.testing.assert_allclose(mpc._hessian(G), H, rtol=1e-15, atol=0)
    M, lg_max = mpc._inverse(G)
    np.testing.assert_allclose(M @ H, np.eye(12 * h), rtol=0, atol=1e-11)
    assert lg_max == pytest.approx(np.linalg.eigvalsh(G)[-1], rel=1e-13)


@pytest.mark.parametrize("seed", range(4))
def test_y_bound_maps_back_into_the_command_box(seed: int) -> None:
    """|y| ≤ hi_y ⇒ |y / √ρ_i| ≤ u_max in floating point, and on the bound when it can be."""
    from soibag import mpc as mpc_module

    rng = np.random.default_rng(seed)
    h = 7
    u_max = rng.uniform(1e-4, 0.1, 12)
    sr = np.sqrt(10.0 ** rng.uniform(-4, 1, h))
    hi = mpc_module._round_trip_bound(u_max, sr)
    s = np.repeat(sr, 12)
    up = np.tile(u_max, h)
    assert np.all(hi / s <= up)  # the bound itself maps into the box ...
    assert np.all(np.nextafter(hi, 0.0) / s <= up)  # ... and so does all below it
    assert np.all(np.abs(hi - s * up) <= 4 * np.spacing(s * up))  # an ulp or so moved
    # where no float maps exactly onto u_max, the next one up leaves the box
    short = hi / s < up
    assert np.all(np.nextafter(hi[short], np.inf) / s[short] > up[short])
    assert np.mean(hi / s == up) > 0.5  # and mostly one does
    with pytest.raises(ValueError, match="underflows"):
        mpc_module._round_trip_bound(np.full(12, 1e-300), np.full(2, 1e-30))


def test_per_step_weights_with_zero_state_weights() -> None:
    """w_i = 0 at some steps (Ã singular) and per-step ρ_i: still the exact solution."""
    n_x, h = 5, 5
    cfg = MPCConfig(
        horizon=h,
        state_weight=(0.0, 0.0, 1.0, 0.0, 2.0),
        input_weight=(0.003, 0.05, 0.01, 0.2, 0.02),
        u_max=0.004,
    )
    x, J, targets = random_problem(n_x, h, 123, 0.08)
    mpc = ShapeMPC(n_x, cfg)
    assert mpc._basis.la_inv is None  # Ã singular: the 1 / (la·lg + 1) path without 1 / la
    u_ref, cost_ref = reference_solution(x, J, targets, cfg)
    assert 0 < np.sum(np.isclose(np.abs(u_ref), cfg.u_bound, rtol=0, atol=1e-12)) < u_ref.size
    sol = mpc.solve(x, J, targets)
    assert sol.success
    assert np.all(np.abs(sol.u_seq) <= cfg.u_bound)
    np.testing.assert_allclose(sol.u_seq, u_ref, rtol=0, atol=1e-9)
    assert sol.cost == pytest.approx(cost_ref, rel=1e-10)


def test_warm_start_survives_a_jacobian_change() -> None:
    """A new Ĵ (a re-probe) invalidates the held set: the warm solve stays exact."""
    n_x, h = 6, 5
    cfg = MPCConfig(horizon=h, u_max=0.003)
    warm = ShapeMPC(n_x, cfg)
    cold = ShapeMPC(n_x, cfg, warm_start=False)
    x, J, targets = random_problem(n_x, h, 7, 0.06)
    J_new = np.random.default_rng(99).normal(size=J.shape) * 0.5
    held = []
    for Jk in (J, J, J_new, J_new, -J):
        u_ref, cost_ref = reference_solution(x, Jk, targets, cfg)
        a, c = warm.solve(x, Jk, targets), cold.solve(x, Jk, targets)
        assert a.success and c.success
        np.testing.assert_allclose(a.u_seq, u_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(c.u_seq, u_ref, rtol=0, atol=1e-9)
        assert a.cost == pytest.approx(cost_ref, rel=1e-10)
        held.append(frozenset(np.flatnonzero(np.isclose(np.abs(u_ref), 0.003, rtol=0, atol=1e-12))))
    assert held[1] != held[2] and held[3] != held[4]  # the change really moved the set


@pytest.mark.parametrize(("x_scale", "j_scale"), [(1.0, 1e100), (1e150, 1.0), (1.0, 1e-60)])
def test_extreme_but_finite_inputs_solve_without_warnings(x_scale: float, j_scale: float) -> None:
    """Inputs past the overflow-free limit take the guarded path: no warning, a KKT point."""
    x, J, targets = random_problem(5, 3, 0)
    x, J, targets = x * x_scale, J * j_scale, targets * x_scale
    mpc = ShapeMPC(5, horizon=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sol = mpc.solve(x, J, targets)
    assert sol.success and np.isfinite(sol.cost)
    assert np.all(np.abs(sol.u_seq) <= mpc.config.u_bound)
    assert sol.cost == pytest.approx(mpc_cost(x, J, targets, sol.u_seq, mpc.config), rel=1e-9)


def test_extreme_weights_take_the_guarded_path_and_stay_exact() -> None:
    """A config whose constants leave no overflow-free range still solves exactly."""
    n_x, h = 4, 3
    cfg = MPCConfig(horizon=h, state_weight=1e200, input_weight=2e198, u_max=0.004)
    mpc = ShapeMPC(n_x, cfg)
    assert mpc._input_limit < 1.0  # every input goes through np.errstate
    x, J, targets = random_problem(n_x, h, 1, 0.005)
    u_ref, cost_ref = reference_solution(x, J, targets, cfg)
    assert 0 < np.sum(np.isclose(np.abs(u_ref), 0.004, rtol=0, atol=1e-12)) < u_ref.size / 2
    sol = mpc.solve(x, J, targets)
    assert sol.success
    np.testing.assert_allclose(sol.u_seq, u_ref, rtol=0, atol=1e-9)
    assert sol.cost == pytest.approx(cost_ref, rel=1e-9)


def test_rank_deficient_jacobian() -> None:
    """Ĵ with DoF that move nothing (ĴᵀĴ singular, eigenvalues at rounding level)."""
    n_x, h = 5, 4
    cfg = MPCConfig(horizon=h)
    x, J, targets = random_problem(n_x, h, 17, 0.04)
    J = J.copy()
    J[:, [3, 4, 5]] = 0.0  # the left wrist does nothing
    J[:, 9] = J[:, 10]  # two entries that act alike
    u_ref, cost_ref = reference_solution(x, J, targets, cfg)
    sol = ShapeMPC(n_x, cfg).solve(x, J, targets)
    assert sol.success
    np.testing.assert_allclose(sol.u_seq, u_ref, rtol=0, atol=1e-9)
    assert sol.cost == pytest.approx(cost_ref, rel=1e-10)
    np.testing.assert_allclose(sol.u_seq[:, 3:6], 0.0, rtol=0, atol=1e-13)  # Λ2 alone acts


def test_config_is_read_only() -> None:
    mpc = ShapeMPC(5, horizon=3)
    with pytest.raises(AttributeError):
        mpc.config = MPCConfig(horizon=4)  # type: ignore[misc]
    assert mpc.horizon == 3


@pytest.mark.parametrize(("u_max", "reach"), [(1e-4, 0.2), (0.004, 0.3)])
def test_fast_backend_when_most_bounds_are_held(u_max: float, reach: float) -> None:
    """Most entries at a bound (the face solve factors H_FF) and a warm sequence."""
    n_x, h = 6, 5
    cfg = MPCConfig(horizon=h, u_max=u_max)
    mpc = ShapeMPC(n_x, cfg)
    held = []
    for seed in range(4):
        x, J, targets = random_problem(n_x, h, 60 + seed, reach)
        sol = mpc.solve(x, J, targets)
        u_ref, cost_ref = reference_solution(x, J, targets, cfg)
        assert sol.success
        assert np.all(np.abs(sol.u_seq) <= cfg.u_bound)
        np.testing.assert_allclose(sol.u_seq, u_ref, rtol=0, atol=1e-9)
        assert sol.cost == pytest.approx(cost_ref, rel=1e-10)
        held.append(np.mean(np.isclose(np.abs(u_ref), u_max, rtol=0, atol=1e-12)))
    assert max(held) > 0.5  # the case really holds most bounds


def test_active_set_falls_back_to_projected_newton(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the active-set phase cut to one iteration the projected Newton phase finishes."""
    from soibag import mpc as mpc_module

    n_x, h = 8, 6
    x, J, targets = random_problem(n_x, h, 77, 0.1)
    cfg = MPCConfig(horizon=h)
    u_ref, cost_ref = reference_solution(x, J, targets, cfg)
    full = ShapeMPC(n_x, cfg).solve(x, J, targets)
    monkeypatch.setattr(mpc_module, "_PDAS_ITERATIONS", 1)
    cut = ShapeMPC(n_x, cfg).solve(x, J, targets)
    assert full.success and cut.success
    assert cut.iterations > 1  # the cold start needs more than one face solve
    for sol in (full, cut):
        np.testing.assert_allclose(sol.u_seq, u_ref, rtol=0, atol=1e-9)
        assert sol.cost == pytest.approx(cost_ref, rel=1e-10)


def test_warm_start_with_per_step_weights_along_a_sequence() -> None:
    """Per-step ρ_i scale each step's y differently: the warm guess must still be exact."""
    n_x, h = 6, 5
    cfg = MPCConfig(
        horizon=h,
        state_weight=(1.0, 2.0, 0.5, 1.0, 3.0),
        input_weight=(0.001, 0.01, 0.05, 0.002, 0.02),
    )
    warm = ShapeMPC(n_x, cfg)
    x, J, targets = random_problem(n_x, h, 90, 0.04)
    n_held = []
    for step in range(6):
        u_ref, cost_ref = reference_solution(x, J, targets, cfg)
        n_held.append(int(np.sum(np.isclose(np.abs(u_ref), cfg.u_bound, rtol=0, atol=1e-12))))
        sol = warm.solve(x, J, targets)
        assert sol.success
        np.testing.assert_allclose(sol.u_seq, u_ref, rtol=0, atol=1e-9)
        assert sol.cost == pytest.approx(cost_ref, rel=1e-10)
        x = x + (J @ sol.u).reshape(n_x, 3)  # the plant follows the model
        targets = np.concatenate([targets[1:], targets[-1:] + 0.03]) if step % 2 else targets
    assert min(n_held) > 0  # bounds held at every step
