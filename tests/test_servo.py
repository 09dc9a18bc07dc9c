"""Tests of soibag.servo: the IBVS and SSVS laws against their formulas, saturation,
closed-loop convergence to a static goal, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from soibag.control import DEFAULT_U_MAX, MPCSolution, ShapeController, check_controller
from soibag.servo import IBVSController, ServoSolution, SSVSController

N_X = 6


def problem(seed: int, scale: float = 1e-3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(N_X, 3)) * 0.1
    J = rng.normal(size=(3 * N_X, 12))
    goal = x + rng.normal(size=(N_X, 3)) * scale
    return x, J, goal[None]


def test_ibvs_is_the_pseudo_inverse_law_without_damping() -> None:
    x, J, targets = problem(0)
    ctrl = IBVSController(N_X, gain=0.7, damping=0.0, u_max=10.0)
    sol = ctrl.solve(x, J, targets)
    e = (x - targets[0]).reshape(-1)
    np.testing.assert_allclose(sol.u, -0.7 * np.linalg.pinv(J) @ e, rtol=0, atol=1e-12)


def test_ibvs_damped_law() -> None:
    x, J, targets = problem(1)
    mu, kappa = 0.3, 0.4
    sol = IBVSController(N_X, gain=kappa, damping=mu, u_max=10.0).solve(x, J, targets)
    e = (x - targets[0]).reshape(-1)
    want = -kappa * np.linalg.solve(J.T @ J + mu**2 * np.eye(12), J.T @ e)
    np.testing.assert_allclose(sol.u, want, rtol=0, atol=1e-12)
    # the damped law equals the SVD form Σ σ/(σ² + μ²) v uᵀ
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    np.testing.assert_allclose(
        sol.u, -kappa * Vt.T @ ((s / (s**2 + mu**2)) * (U.T @ e)), atol=1e-12
    )


def test_ssvs_is_the_jacobian_transpose_law() -> None:
    x, J, targets = problem(2)
    sol = SSVSController(N_X, gain=0.2, u_max=10.0).solve(x, J, targets)
    e = (x - targets[0]).reshape(-1)
    np.testing.assert_allclose(sol.u, -0.2 * J.T @ e, rtol=0, atol=1e-14)


@pytest.mark.parametrize("cls", [IBVSController, SSVSController])
def test_saturation_clips_each_entry_and_only_first_target_is_used(cls: type) -> None:
    x, J, targets = problem(3, scale=0.5)
    ctrl = cls(N_X, u_max=DEFAULT_U_MAX)
    unsat = cls(N_X, u_max=1e6)
    extra = np.concatenate([targets, targets + 1.0, targets - 1.0])  # h = 3
    sol = ctrl.solve(x, J, extra)
    raw = unsat.solve(x, J, targets).u
    bound = np.asarray(DEFAULT_U_MAX)
    np.testing.assert_array_equal(sol.u, np.clip(raw, -bound, bound))
    assert np.any(np.abs(raw) > bound)  # saturation was really exercised
    assert isinstance(sol, ServoSolution) and not isinstance(sol, MPCSolution)
    assert isinstance(ctrl, ShapeController)
    assert sol.u_seq.shape == (3, 12) and sol.predicted.shape == (3, N_X, 3)
    np.testing.assert_array_equal(sol.u_seq[0], sol.u)
    np.testing.assert_array_equal(sol.u_seq[1:], 0.0)
    x1 = x + (J @ sol.u).reshape(N_X, 3)
    for k in range(3):
        np.testing.assert_allclose(sol.predicted[k], x1, atol=1e-15)
    assert sol.cost == pytest.approx(float(np.sum((x1 - targets[0]) ** 2)), rel=1e-12)
    assert sol.status == "closed_form" and sol.success and sol.iterations == 0


@pytest.mark.parametrize("cls", [IBVSController, SSVSController])
def test_closed_loop_converges_to_a_static_goal(cls: type) -> None:
    """On x_{t+1} = x_t + J u with a reachable goal, the error falls below 1e-6 m."""
    rng = np.random.default_rng(4)
    J = rng.normal(size=(3 * N_X, 12)) * 0.5
    x = rng.normal(size=(N_X, 3)) * 0.1
    goal = x + (J @ (rng.normal(size=12) * 0.01)).reshape(N_X, 3)
    # SSVS: the gradient law is stable for κ < 2/σ_max² and slow along σ_min
    sigma_max = float(np.linalg.norm(J, 2))
    ctrl = cls(N_X, gain=0.5 if cls is IBVSController else 1.0 / sigma_max**2)
    err0 = float(np.max(np.abs(x - goal)))
    for _ in range(400 if cls is IBVSController else 3000):
        x = x + (J @ ctrl.solve(x, J, goal[None]).u).reshape(N_X, 3)
    assert float(np.max(np.abs(x - goal))) < 1e-6 < err0


def test_bad_input_and_settings() -> None:
    x, J, targets = problem(5)
    ctrl = IBVSController(N_X)
    with pytest.raises(ValueError, match="J"):
        ctrl.solve(x, J[:, :11], targets)
    with pytest.raises(ValueError, match="x"):
        ctrl.solve(np.full((N_X, 3), np.nan), J, targets)
    with pytest.raises(ValueError, match="targets"):
        ctrl.solve(x, J, targets[0])
    with pytest.raises(ValueError, match="targets"):
        ctrl.solve(x, J, np.zeros((0, N_X, 3)))
    with pytest.raises(ValueError, match="rank deficient"):
        IBVSController(N_X, damping=0.0).solve(x, np.zeros_like(J), targets)
    with pytest.raises(ValueError, match="gain"):
        SSVSController(N_X, gain=0.0)
    with pytest.raises(ValueError, match="damping"):
        IBVSController(N_X, damping=-1.0)
    with pytest.raises(ValueError, match="u_max"):
        SSVSController(N_X, u_max=np.ones(11))
    with pytest.raises(ValueError, match="horizon"):
        SSVSController(N_X, horizon=0)
    assert "gain=0.5" in repr(IBVSController(N_X)) and "SSVS" in repr(SSVSController(N_X))
    IBVSController(N_X).reset()  # stateless, but part of the pipeline's expectations


@pytest.mark.parametrize("cls", [IBVSController, SSVSController])
def test_servo_laws_implement_the_protocol_and_return_a_servo_solution(cls: type) -> None:
    ctrl = cls(N_X, horizon=2)
    check_controller(ctrl)  # solve, reset, horizon, follows_path
    assert ctrl.horizon == 2 and cls(N_X).horizon == 1
    # a servo law takes static goals: the loop's "auto" supervisor gives it x†, then x*
    assert ctrl.follows_path is False
    x, J, targets = problem(6)
    sol = ctrl.solve(x, J, np.concatenate([targets, targets]))
    assert type(sol) is ServoSolution
    assert sol.u.shape == (12,) and sol.u_seq.shape == (2, 12)
    assert sol.predicted.shape == (2, N_X, 3) and sol.solve_time_s >= 0.0
    assert repr(sol).startswith("ServoSolution(") and "\n" not in repr(sol)
    ctrl.reset()
    np.testing.assert_array_equal(ctrl.solve(x, J, targets).u, cls(N_X).solve(x, J, targets).u)
