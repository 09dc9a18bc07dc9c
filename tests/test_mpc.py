"""Tests of soibag.mpc: both backends against an independent bounded least squares, the
closed form, the box QP against enumeration, closed-loop tracking and bad input."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from soibag import accel
from soibag.accel import numba_available
from soibag.control import MPCSolution, ShapeController, target_window
from soibag.mpc import BoxQPResult, MPCConfig, ShapeMPC, box_qp, mpc_cost

#: The fast backend's engines to test: numba's only when it is installed (the fast extra).
ENGINES = ["numpy", "numba"] if numba_available() else ["numpy"]
needs_numba = pytest.mark.skipif(not numba_available(), reason="numba (the fast extra) missing")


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


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize(("n_x", "h", "seed", "reach", "options"), CASES)
def test_backends_equal_each_other_and_bounded_least_squares(
    n_x: int, h: int, seed: int, reach: float, options: dict[str, object], engine: str
) -> None:
    x, J, targets = random_problem(n_x, h, seed, reach)
    cfg = MPCConfig(horizon=h, engine=engine, **options)  # type: ignore[arg-type]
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


@pytest.mark.parametrize("engine", ENGINES)
def test_unconstrained_case_is_the_closed_form(engine: str) -> None:
    n_x, h = 6, 4
    x, J, targets = random_problem(n_x, h, 11)
    cfg = MPCConfig(horizon=h, u_max=1e3, input_weight=(0.02, 0.03, 0.05, 0.1), engine=engine)
    A, b = literal_matrices(x, J, targets, cfg)
    H = A.T @ A  # = Θᵀ Λ1 Θ + Λ2
    g = A.T @ b  # = Θᵀ Λ1 (x̄* − D x)
    z = np.linalg.solve(H, g)
    assert np.max(np.abs(z)) < 1e3  # really unconstrained
    for backend in ("fast", "cvxpy"):
        sol = ShapeMPC(n_x, cfg, backend=backend).solve(x, J, targets)
        tol = 1e-10 if backend == "fast" else 1e-6
        np.testing.assert_allclose(sol.u_seq.reshape(-1), z, rtol=0, atol=tol * np.abs(z).max())


@pytest.mark.parametrize("engine", ENGINES)
def test_warm_start_changes_nothing_but_the_work(engine: str) -> None:
    n_x, h = 8, 6
    warm = ShapeMPC(n_x, MPCConfig(horizon=h, engine=engine))
    cold = ShapeMPC(n_x, MPCConfig(horizon=h, warm_start=False, engine=engine))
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


@pytest.mark.parametrize("engine", ENGINES)
def test_iteration_budget_of_the_mpc_gives_a_feasible_flagged_answer(engine: str) -> None:
    n_x, h = 10, 8
    x, J, targets = random_problem(n_x, h, 31, 0.3)
    sol = ShapeMPC(n_x, MPCConfig(horizon=h, max_iterations=1, engine=engine)).solve(x, J, targets)
    full = ShapeMPC(n_x, MPCConfig(horizon=h, engine=engine)).solve(x, J, targets)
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
    assert repr(mpc) == f"ShapeMPC(n_x=7, horizon=4, backend='fast', engine={mpc.engine!r})"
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
@pytest.mark.parametrize("backend", ["numpy", "numba", "cvxpy"])
def test_solve_bad_input(which: str, value: np.ndarray, match: str, backend: str) -> None:
    if backend == "numba" and not numba_available():
        pytest.skip("numba (the fast extra) missing")
    x, J, targets = random_problem(5, 3, 0)
    args = {"x": x, "J": J, "targets": targets, which: value}
    engine = "numpy" if backend == "cvxpy" else backend
    mpc = ShapeMPC(5, horizon=3, backend="cvxpy" if backend == "cvxpy" else "fast", engine=engine)
    with pytest.raises(ValueError, match=match):
        mpc.solve(args["x"], args["J"], args["targets"])


@pytest.mark.parametrize("engine", ENGINES)
def test_huge_input_overflowing_the_solve_is_refused(engine: str) -> None:
    x, J, targets = random_problem(5, 3, 0)
    J = J.copy()
    J[0, :] = 1e200  # finite, but ĴᵀĴ overflows
    with pytest.raises(ValueError, match="overflow"):
        ShapeMPC(5, horizon=3, engine=engine).solve(x, J, targets)
    J[0, :] = 1e307  # the sum in the quick finiteness test overflows: the careful one runs
    with pytest.raises(ValueError, match="overflow"):
        ShapeMPC(5, horizon=3, engine=engine).solve(x, J, targets)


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
        ({"engine": "cuda"}, ValueError),
        ({"engine": "NUMBA"}, ValueError),
        ({"engine": None}, ValueError),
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
    # the CPU-time ratio column of each fast engine's row: fast is faster on both sets
    rows = [line for line in text.splitlines() if line.startswith("| fast, engine")]
    assert len(rows) == 2 * len(ENGINES)
    ratios = [float(row.split("|")[5].strip().rstrip("x")) for row in rows]
    assert min(ratios) > 1.0


def test_kronecker_quadratic_matches_the_dense_hessian() -> None:
    """The fast backend's products with H and H⁻¹ (never forming them) against numpy."""
    from soibag import mpc as mpc_module

    h, m = 4, 12
    rng = np.random.default_rng(5)
    L = np.tril(np.ones((h, h)))
    A = L.T @ np.diag(rng.uniform(0.5, 2.0, h)) @ L * 30.0
    J = rng.normal(size=(15, m))
    G = J.T @ J
    ops = mpc_module._KroneckerQuadratic(mpc_module._StepBasis(A, m), G)
    H = np.kron(A, G) + np.eye(h * m)
    v = rng.normal(size=h * m)
    np.testing.assert_allclose(ops.inv_matvec(v), np.linalg.solve(H, v), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ops.matvec(v), H @ v, rtol=1e-13, atol=1e-12)
    # face solves: d_A = 0 and (H d)_F = r_F, by the Schur complement (few held) and by
    # H_FF (most held)
    for n_held in (5, 40):
        active = np.zeros(h * m, dtype=bool)
        active[rng.choice(h * m, n_held, replace=False)] = True
        d = ops.face_solve(active, v)
        free = ~active
        want = np.linalg.solve(H[np.ix_(free, free)], v[free])
        np.testing.assert_array_equal(d[active], 0.0)
        np.testing.assert_allclose(d[free], want, rtol=0, atol=1e-12)


def test_rows_of_the_kronecker_basis_match_numpy_kron() -> None:
    """Rows of Qa ⊗ Qg from the two per-config tables, as the Schur face solve builds them."""
    from soibag import mpc as mpc_module

    h, m = 5, 12
    rng = np.random.default_rng(8)
    M = rng.normal(size=(h, h))
    basis = mpc_module._StepBasis(M @ M.T, m)
    Qg = np.linalg.qr(rng.normal(size=(m, m)))[0]
    QgT = np.ascontiguousarray(Qg.T)
    P = np.kron(basis.Qa, Qg)
    idx = np.array([0, 3, 13, 25, 47, 59])
    rows = basis.Qa_rep.take(idx, axis=0) * QgT.take(basis.qg_index.take(idx, axis=0))
    np.testing.assert_allclose(rows, P[idx], rtol=0, atol=1e-15)
    # the same from an F-ordered Qg (as LAPACK returns it): take copies, same values
    rows_f = basis.Qa_rep.take(idx, axis=0) * np.asfortranarray(Qg).T.take(
        basis.qg_index.take(idx, axis=0)
    )
    np.testing.assert_array_equal(rows_f, rows)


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


@pytest.mark.parametrize("engine", ENGINES)
def test_per_step_weights_with_zero_state_weights(engine: str) -> None:
    """w_i = 0 at some steps (Ã singular) and per-step ρ_i: still the exact solution."""
    n_x, h = 5, 5
    cfg = MPCConfig(
        engine=engine,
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


@pytest.mark.parametrize("engine", ENGINES)
def test_warm_start_survives_a_jacobian_change(engine: str) -> None:
    """A new Ĵ (a re-probe) invalidates the held set: the warm solve stays exact."""
    n_x, h = 6, 5
    cfg = MPCConfig(horizon=h, u_max=0.003, engine=engine)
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


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize(("x_scale", "j_scale"), [(1.0, 1e100), (1e150, 1.0), (1.0, 1e-60)])
def test_extreme_but_finite_inputs_solve_without_warnings(
    x_scale: float, j_scale: float, engine: str
) -> None:
    """Inputs past the overflow-free limit take the guarded path: no warning, a KKT point."""
    x, J, targets = random_problem(5, 3, 0)
    x, J, targets = x * x_scale, J * j_scale, targets * x_scale
    mpc = ShapeMPC(5, horizon=3, engine=engine)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sol = mpc.solve(x, J, targets)
    assert sol.success and np.isfinite(sol.cost)
    assert np.all(np.abs(sol.u_seq) <= mpc.config.u_bound)
    assert sol.cost == pytest.approx(mpc_cost(x, J, targets, sol.u_seq, mpc.config), rel=1e-9)


@pytest.mark.parametrize("engine", ENGINES)
def test_extreme_weights_take_the_guarded_path_and_stay_exact(engine: str) -> None:
    """A config whose constants leave no overflow-free range still solves exactly."""
    n_x, h = 4, 3
    cfg = MPCConfig(horizon=h, state_weight=1e200, input_weight=2e198, u_max=0.004, engine=engine)
    mpc = ShapeMPC(n_x, cfg)
    assert mpc._input_limit < 1.0  # every input goes through np.errstate
    x, J, targets = random_problem(n_x, h, 1, 0.005)
    u_ref, cost_ref = reference_solution(x, J, targets, cfg)
    assert 0 < np.sum(np.isclose(np.abs(u_ref), 0.004, rtol=0, atol=1e-12)) < u_ref.size / 2
    sol = mpc.solve(x, J, targets)
    assert sol.success
    np.testing.assert_allclose(sol.u_seq, u_ref, rtol=0, atol=1e-9)
    assert sol.cost == pytest.approx(cost_ref, rel=1e-9)


@pytest.mark.parametrize("engine", ENGINES)
def test_rank_deficient_jacobian(engine: str) -> None:
    """Ĵ with DoF that move nothing (ĴᵀĴ singular, eigenvalues at rounding level)."""
    n_x, h = 5, 4
    cfg = MPCConfig(horizon=h, engine=engine)
    x, J, targets = random_problem(n_x, h, 17, 0.04)
    J = J.copy()
    J[:, [3, 4, 5]] = 0.0  # the left wrist does nothing
    J[:, 9] = J[:, 10]  # two entries that act alike
    u_ref, cost_ref = reference_solution(x, J, targets, cfg)
    sol = ShapeMPC(n_x, cfg).solve(x, J, targets)
    assert sol.success
    np.testing.assert_allclose(sol.u_seq, u_ref, rtol=0, atol=1e-9)
    assert sol.cost == pytest.approx(cost_ref, rel=1e-10)
    np.testing.assert_allclose(sol.u_seq[:, 3:6], 0.0, rtol=0, atol=1e-15)  # Λ2 alone acts


def test_config_is_read_only() -> None:
    mpc = ShapeMPC(5, horizon=3)
    with pytest.raises(AttributeError):
        mpc.config = MPCConfig(horizon=4)  # type: ignore[misc]
    assert mpc.horizon == 3


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize(("u_max", "reach"), [(1e-4, 0.2), (0.004, 0.3)])
def test_fast_backend_when_most_bounds_are_held(u_max: float, reach: float, engine: str) -> None:
    """Most entries at a bound (the face solve factors H_FF) and a warm sequence."""
    n_x, h = 6, 5
    cfg = MPCConfig(horizon=h, u_max=u_max, engine=engine)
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


@pytest.mark.parametrize("engine", ENGINES)
def test_active_set_falls_back_to_projected_newton(
    monkeypatch: pytest.MonkeyPatch, engine: str
) -> None:
    """With the active-set phase cut to one iteration the projected Newton phase finishes."""
    from soibag import mpc as mpc_module

    n_x, h = 8, 6
    x, J, targets = random_problem(n_x, h, 77, 0.1)
    cfg = MPCConfig(horizon=h, engine=engine)
    u_ref, cost_ref = reference_solution(x, J, targets, cfg)
    full = ShapeMPC(n_x, cfg).solve(x, J, targets)
    monkeypatch.setattr(mpc_module, "_PDAS_ITERATIONS", 1)
    cut = ShapeMPC(n_x, cfg).solve(x, J, targets)
    assert full.success and cut.success
    assert cut.iterations > 1  # the cold start needs more than one face solve
    for sol in (full, cut):
        np.testing.assert_allclose(sol.u_seq, u_ref, rtol=0, atol=1e-9)
        assert sol.cost == pytest.approx(cost_ref, rel=1e-10)


@pytest.mark.parametrize("engine", ENGINES)
def test_warm_start_with_per_step_weights_along_a_sequence(engine: str) -> None:
    """Per-step ρ_i scale each step's y differently: the warm guess must still be exact."""
    n_x, h = 6, 5
    cfg = MPCConfig(
        engine=engine,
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


def test_engine_choice_and_a_missing_numba(monkeypatch: pytest.MonkeyPatch) -> None:
    """"auto" is numba when it imports, numpy otherwise; "numba" without numba is an error."""
    expected = "numba" if numba_available() else "numpy"
    assert ShapeMPC(5, horizon=3).engine == expected
    assert ShapeMPC(5, horizon=3, engine="numpy").engine == "numpy"
    assert "engine=" in repr(ShapeMPC(5, horizon=3))
    monkeypatch.setattr(accel, "numba_available", lambda: False)
    assert MPCConfig(engine="auto").engine == "auto"  # the request is kept, resolved later
    mpc = ShapeMPC(5, horizon=3)
    assert mpc.engine == "numpy"
    x, J, targets = random_problem(5, 3, 4)
    u_ref, _ = reference_solution(x, J, targets, mpc.config)
    np.testing.assert_allclose(mpc.solve(x, J, targets).u_seq, u_ref, rtol=0, atol=1e-9)
    with pytest.raises(ModuleNotFoundError, match=r"soibag\[fast\]"):
        MPCConfig(engine="numba")
    with pytest.raises(ModuleNotFoundError, match="numba"):
        ShapeMPC(5, horizon=3, engine="numba")


def _run_sequence(
    problems: list[tuple[np.ndarray, np.ndarray, np.ndarray]], cfg: MPCConfig
) -> dict[str, list[MPCSolution]]:
    """Both engines through the same sequence, each warm-started from its own last solve."""
    n_x = problems[0][0].shape[0]
    out: dict[str, list[MPCSolution]] = {}
    for engine in ("numpy", "numba"):
        mpc = ShapeMPC(n_x, cfg, engine=engine)
        out[engine] = [mpc.solve(x, J, T) for x, J, T in problems]
    return out


def _loop_sequence(
    n_x: int, h: int, n: int, seed: int
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    from soibag.benchmarks.mpc import closed_loop_problems

    return [(p.x, p.J, p.targets) for p in closed_loop_problems(n_x, h, n, rng=seed)]


@needs_numba
@pytest.mark.parametrize(
    "options",
    [
        {},  # the loop's MPC
        {"u_max": 0.002},  # most entries held: H_FF faces, projected Newton
        {"state_weight": (1.0, 2.0, 0.5, 1.0, 3.0, 1.0, 0.0, 2.0, 1.0, 4.0),
         "input_weight": (0.001, 0.01, 0.05, 0.002, 0.02, 0.01, 0.01, 0.1, 0.003, 0.01)},
    ],
)
def test_engines_agree_to_rounding_along_a_loop_sized_sequence(options: dict[str, object]) -> None:
    """n_x = 32, h = 10, warm-started along a closed loop: same u to rounding, same path.

    Both engines run the same decisions (the same iterations on every problem), and both
    are the bounded least squares solution of the literal eq44 matrices.
    """
    problems = _loop_sequence(32, 10, 24, seed=3)
    cfg = MPCConfig(horizon=10, **options)  # type: ignore[arg-type]
    sols = _run_sequence(problems, cfg)
    a, b = sols["numpy"], sols["numba"]
    assert [s.iterations for s in a] == [s.iterations for s in b]
    assert [s.status for s in a] == [s.status for s in b] == ["optimal"] * len(problems)
    for sa, sb in zip(a, b, strict=True):
        np.testing.assert_allclose(sb.u_seq, sa.u_seq, rtol=0, atol=1e-11)
        np.testing.assert_allclose(sb.predicted, sa.predicted, rtol=0, atol=1e-11)
        assert sb.cost == pytest.approx(sa.cost, rel=1e-12)
        assert np.all(np.abs(sb.u_seq) <= cfg.u_bound)
    held = [np.mean(np.isclose(np.abs(s.u_seq), cfg.u_bound, rtol=0, atol=1e-12)) for s in b]
    assert max(held) > 0.1  # bounds are active along the sequence
    for k in (0, len(problems) // 2, len(problems) - 1):  # and both are the exact answer
        u_ref, cost_ref = reference_solution(*problems[k], cfg)
        np.testing.assert_allclose(b[k].u_seq, u_ref, rtol=0, atol=1e-9)
        assert b[k].cost == pytest.approx(cost_ref, rel=1e-10)
    if options.get("u_max") == 0.002:
        assert max(held) > 0.5 and max(s.iterations for s in b) > 4  # H_FF and Newton ran


@needs_numba
def test_engines_agree_across_jacobian_changes_and_rank_deficiency() -> None:
    """Re-probed, sign-flipped and rank-deficient Ĵ in one warm sequence, cut PDAS budget."""
    n_x, h = 8, 6
    x, J, targets = random_problem(n_x, h, 5, 0.08)
    J_low = J.copy()
    J_low[:, [3, 4, 5]] = 0.0
    J_low[:, 9] = J_low[:, 10]
    J_new = np.random.default_rng(1).normal(size=J.shape) * 0.5
    seq = [(x, Jk, targets) for Jk in (J, J, J_new, J_low, J_low, -J, J_new)]
    cfg = MPCConfig(horizon=h, u_max=0.003)
    sols = _run_sequence(seq, cfg)
    for (xk, Jk, Tk), sa, sb in zip(seq, sols["numpy"], sols["numba"], strict=True):
        assert sa.iterations == sb.iterations and sa.status == sb.status == "optimal"
        np.testing.assert_allclose(sb.u_seq, sa.u_seq, rtol=0, atol=1e-12)
        u_ref, cost_ref = reference_solution(xk, Jk, Tk, cfg)
        np.testing.assert_allclose(sb.u_seq, u_ref, rtol=0, atol=1e-9)
        assert sb.cost == pytest.approx(cost_ref, rel=1e-10)


@needs_numba
def test_numba_engine_takes_any_memory_layout_and_keeps_its_budgets() -> None:
    """Fortran-ordered and strided inputs solve the same; a tiny time budget is flagged."""
    n_x, h = 7, 5
    x, J, targets = random_problem(n_x, h, 8, 0.2)
    cfg = MPCConfig(horizon=h, u_max=0.002)
    want = ShapeMPC(n_x, cfg, engine="numpy").solve(x, J, targets)
    got = ShapeMPC(n_x, cfg, engine="numba").solve(
        np.asfortranarray(x), np.asfortranarray(J), np.asfortranarray(targets)
    )
    np.testing.assert_allclose(got.u_seq, want.u_seq, rtol=0, atol=1e-12)
    wide = np.zeros((3 * n_x, 24))
    wide[:, ::2] = J
    got = ShapeMPC(n_x, cfg, engine="numba").solve(x, wide[:, ::2], targets)
    np.testing.assert_allclose(got.u_seq, want.u_seq, rtol=0, atol=1e-12)
    assert want.iterations > 1  # the case needs more than the first face solve
    # read-only inputs (the loop's Jacobian is one) run the kernels compiled for the
    # writable layout: no compile inside a timed solve, so no spent time budget
    from soibag import _mpc_kernel

    frozen = [a.copy() for a in (x, J, targets)]
    for a in frozen:
        a.flags.writeable = False
    n_sigs = len(_mpc_kernel.SOLVE_KERNEL.compiled.signatures)
    got = ShapeMPC(n_x, cfg, engine="numba").solve(*frozen)
    assert got.status == "optimal" and got.iterations == want.iterations
    np.testing.assert_allclose(got.u_seq, want.u_seq, rtol=0, atol=1e-12)
    assert len(_mpc_kernel.SOLVE_KERNEL.compiled.signatures) == n_sigs
    slow = ShapeMPC(n_x, cfg, engine="numba", time_limit=1e-9, warm_start=False)
    sol = slow.solve(x, J, targets)
    assert sol.status == "time_limit" and not sol.success
    assert np.all(np.abs(sol.u_seq) <= cfg.u_bound) and sol.cost >= want.cost
