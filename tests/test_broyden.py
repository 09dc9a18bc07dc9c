"""Tests of soibag.broyden: eq41 by hand, convergence on a linear plant, the probe."""

from __future__ import annotations

import numpy as np
import pytest

from soibag.broyden import (
    DEFAULT_PROBE_STEP,
    MIN_STEP,
    BroydenJacobian,
    broyden_update,
    probe_jacobian,
)
from soibag.errors import RobotError
from soibag.hardware.protocols import DualArm

N_X = 5


def eq41_by_hand(J: np.ndarray, y: np.ndarray, u: np.ndarray, eps: float) -> np.ndarray:
    """eq41 written element by element with explicit loops."""
    rows, cols = J.shape
    uu = 0.0
    for k in range(cols):
        uu += u[k] * u[k]
    out = J.copy()
    for i in range(rows):
        pred = 0.0
        for k in range(cols):
            pred += J[i, k] * u[k]
        for j in range(cols):
            out[i, j] = J[i, j] + eps * (y[i] - pred) * u[j] / uu
    return out


@pytest.mark.parametrize("gain", [1.0, 0.3])
def test_update_is_eq41(gain: float) -> None:
    rng = np.random.default_rng(1)
    J = rng.normal(size=(3 * N_X, 12))
    y = rng.normal(size=3 * N_X) * 0.01
    u = rng.normal(size=12) * 0.005
    got = broyden_update(J, y, u, gain=gain)
    np.testing.assert_allclose(got, eq41_by_hand(J, y, u, gain), rtol=0, atol=1e-12)


def test_full_gain_meets_the_secant_condition_and_keeps_orthogonal_directions() -> None:
    rng = np.random.default_rng(2)
    J = rng.normal(size=(3 * N_X, 12))
    y = rng.normal(size=3 * N_X)
    u = rng.normal(size=12)
    new = broyden_update(J, y, u)
    np.testing.assert_allclose(new @ u, y, atol=1e-12)
    w = rng.normal(size=12)
    w -= (w @ u) / (u @ u) * u  # orthogonal to u: the update must not touch it
    np.testing.assert_allclose(new @ w, J @ w, atol=1e-12)


def test_rim_shaped_displacement_is_flattened_row_major() -> None:
    rng = np.random.default_rng(3)
    J = rng.normal(size=(3 * N_X, 12))
    y = rng.normal(size=(N_X, 3))
    u = rng.normal(size=12)
    np.testing.assert_array_equal(broyden_update(J, y, u), broyden_update(J, y.reshape(-1), u))


def test_tiny_command_skips_and_returns_a_copy() -> None:
    J = np.ones((3 * N_X, 12))
    u = np.full(12, 0.1 * MIN_STEP / np.sqrt(12))
    out = broyden_update(J, np.ones(3 * N_X), u)
    np.testing.assert_array_equal(out, J)
    assert out is not J
    out2 = broyden_update(J, np.ones(3 * N_X), np.zeros(12), min_step=0.0)
    np.testing.assert_array_equal(out2, J)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"J": np.ones((14, 12))}, "J"),
        ({"J": np.ones((15, 11))}, "J"),
        ({"dx": np.ones(14)}, "dx"),
        ({"dx": np.full(15, np.nan)}, "dx"),
        ({"du": np.ones(11)}, "du"),
        ({"du": np.r_[np.ones(11), np.inf]}, "du"),
        ({"gain": 0.0}, "gain"),
        ({"gain": 1.5}, "gain"),
    ],
)
def test_update_bad_input(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"J": np.ones((15, 12)), "dx": np.ones(15), "du": np.ones(12)}
    gain = kwargs.pop("gain", 1.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        broyden_update(args["J"], args["dx"], args["du"], gain=gain)  # type: ignore[arg-type]


@pytest.mark.parametrize("gain", [1.0, 0.5])
def test_converges_to_the_true_jacobian_under_persistent_excitation(gain: float) -> None:
    rng = np.random.default_rng(4)
    J_true = rng.normal(size=(3 * N_X, 12))
    est = BroydenJacobian(J_true + rng.normal(size=J_true.shape), gain=gain)
    err0 = np.linalg.norm(est.J - J_true)
    for _ in range(600):
        u = rng.normal(size=12) * 0.005  # random directions: persistently exciting
        est.update(J_true @ u, u)
    assert np.linalg.norm(est.J - J_true) < 1e-6 * err0
    assert est.n_updates == 600 and est.n_skipped == 0


def test_without_excitation_only_the_excited_direction_is_learned() -> None:
    rng = np.random.default_rng(5)
    J_true = rng.normal(size=(3 * N_X, 12))
    J0 = J_true + rng.normal(size=J_true.shape)
    est = BroydenJacobian(J0, gain=1.0)
    u = np.zeros(12)
    u[0] = 0.005
    for _ in range(50):
        est.update(J_true @ u, u)
    np.testing.assert_allclose(est.J[:, 0], J_true[:, 0], atol=1e-12)
    np.testing.assert_array_equal(est.J[:, 1:], J0[:, 1:])


def test_estimator_counts_skips_resets_and_protects_its_state() -> None:
    J0 = np.eye(15, 12)
    est = BroydenJacobian(J0)
    est.update(np.ones(15), np.zeros(12))
    assert (est.n_updates, est.n_skipped) == (0, 1)
    est.update(np.ones(15), np.ones(12))
    assert est.n_updates == 1
    with pytest.raises(ValueError):
        est.J[0, 0] = 5.0  # read-only view
    est.reset()
    np.testing.assert_array_equal(est.J, J0)
    assert (est.n_updates, est.n_skipped) == (0, 0)
    est.reset(2.0 * J0)
    np.testing.assert_array_equal(est.J, 2.0 * J0)
    with pytest.raises(ValueError, match="J0"):
        est.reset(np.ones((18, 12)))
    with pytest.raises(ValueError, match="dx"):
        est.update(np.ones(18), np.ones(12))
    assert "n_updates=0" in repr(est)
    with pytest.raises(ValueError, match="gain"):
        BroydenJacobian(J0, gain=2.0)
    with pytest.raises(ValueError, match="J0"):
        BroydenJacobian(np.ones((15, 12)) * np.nan)


class LinearArm:
    """A fake DualArm whose rim moves as x = x0 + J (r − r0), optionally under-actuated."""

    def __init__(
        self,
        J: np.ndarray,
        x0: np.ndarray,
        *,
        actuation: float = 1.0,
        clip: float | None = None,
    ) -> None:
        self.J = J
        self.x0 = x0
        self.r0 = np.linspace(-0.1, 0.1, 12)
        self.r = self.r0.copy()
        self.actuation = actuation
        self.clip = clip
        self.stopped = 0
        self.steps = 0

    def poses(self) -> np.ndarray:
        return self.r.copy()

    def step(self, u: np.ndarray) -> None:
        u = np.asarray(u, dtype=float)
        if self.clip is not None:
            u = np.clip(u, -self.clip, self.clip)
        self.r = self.r + self.actuation * u
        self.steps += 1

    def stop(self) -> None:
        self.stopped += 1

    def observe(self) -> np.ndarray:
        return (self.x0.reshape(-1) + self.J @ (self.r - self.r0)).reshape(-1, 3)


def test_probe_recovers_a_linear_jacobian_and_returns_the_arm() -> None:
    rng = np.random.default_rng(6)
    J = rng.normal(size=(3 * N_X, 12))
    arm = LinearArm(J, rng.normal(size=(N_X, 3)))
    assert isinstance(arm, DualArm)
    got = probe_jacobian(arm, arm.observe)
    np.testing.assert_allclose(got, J, rtol=0, atol=1e-9)
    np.testing.assert_allclose(arm.poses(), arm.r0, rtol=0, atol=1e-15)
    assert arm.stopped == 0 and arm.steps == 48


def test_probe_uses_measured_motion_and_corrects_its_way_back() -> None:
    rng = np.random.default_rng(7)
    J = rng.normal(size=(3 * N_X, 12))
    arm = LinearArm(J, rng.normal(size=(N_X, 3)), actuation=0.9)  # moves 90 % of a command
    got = probe_jacobian(arm, arm.observe, step=0.004, settle=2)
    np.testing.assert_allclose(got, J, rtol=0, atol=1e-9)
    np.testing.assert_allclose(arm.poses(), arm.r0, rtol=0, atol=1e-6)


def test_probe_refused_motion_raises_and_stops_the_arm() -> None:
    rng = np.random.default_rng(8)
    arm = LinearArm(rng.normal(size=(3 * N_X, 12)), rng.normal(size=(N_X, 3)), clip=1e-4)
    with pytest.raises(RobotError, match="probe of pose entry 0"):
        probe_jacobian(arm, arm.observe)
    assert arm.stopped == 1


def test_probe_from_outside_the_workspace_names_the_bound() -> None:
    """A grasp below the workspace (an object placed at the origin, the bag hanging below
    it): saturate lets the arm only move back in, so the probe's return is cut; the error
    names the bound and the value instead of "the arm refused or saturated it"."""
    from soibag.hardware.safety import SafetyLimits

    rng = np.random.default_rng(9)
    arm = LinearArm(rng.normal(size=(3 * N_X, 12)), rng.normal(size=(N_X, 3)))
    arm.r0 = np.array([-0.1, 0.0, -0.11, 0.0, 0.0, 0.0, 0.1, 0.0, 0.05, 0.0, 0.0, 0.0])
    arm.r = arm.r0.copy()
    limits = SafetyLimits(0.01, 0.05)  # the default workspace: z in [0, 1.5] m
    with pytest.raises(RobotError) as info:
        probe_jacobian(arm, arm.observe, limits=limits)
    msg = str(info.value)
    assert msg.startswith("probe of pose entry 2 (left z) moved 0 instead of 0.005: ")
    assert "the left tool point's z = -0.11 m is below workspace_min z = 0 m" in msg
    assert "right tool point" not in msg  # inside: not named
    assert "refused or saturated" not in msg
    assert arm.stopped == 1
    # inside the workspace the same probe works
    arm.r0[2] = 0.05
    arm.r = arm.r0.copy()
    np.testing.assert_allclose(probe_jacobian(arm, arm.observe, limits=limits), arm.J, atol=1e-9)


def test_probe_observer_failure_stops_the_arm() -> None:
    arm = LinearArm(np.ones((3 * N_X, 12)), np.zeros((N_X, 3)))
    calls = {"n": 0}

    def observe() -> np.ndarray:
        calls["n"] += 1
        if calls["n"] > 3:
            return np.full((N_X, 3), np.nan)
        return arm.observe()

    with pytest.raises(ValueError, match="observe"):
        probe_jacobian(arm, observe)
    assert arm.stopped == 1


def test_probe_bad_arguments() -> None:
    arm = LinearArm(np.ones((3 * N_X, 12)), np.zeros((N_X, 3)))
    with pytest.raises(TypeError, match="arm"):
        probe_jacobian(object(), arm.observe)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="observe"):
        probe_jacobian(arm, None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="step"):
        probe_jacobian(arm, arm.observe, step=-0.01)
    with pytest.raises(ValueError, match="step"):
        probe_jacobian(arm, arm.observe, step=np.ones(11))
    assert len(DEFAULT_PROBE_STEP) == 12


class RecordingArm(LinearArm):
    """A LinearArm that keeps every command with the pose it was sent from."""

    def __init__(self, J: np.ndarray, x0: np.ndarray, r0: np.ndarray) -> None:
        super().__init__(J, x0)
        self.r0 = r0.copy()
        self.r = r0.copy()
        self.sent: list[tuple[np.ndarray, np.ndarray]] = []

    def step(self, u: np.ndarray) -> None:
        self.sent.append((np.asarray(u, dtype=float).copy(), self.r.copy()))
        super().step(u)


def test_probe_respects_the_loops_limits_at_the_grasp_distance_limit() -> None:
    # the safety gap: the probe's ±5 mm motions bypassed the saturation of the loop's
    # commands, so a re-probe with the grasps at their distance limit pulled them past
    # it.  With limits every motion is saturated; on a linear plant the one-sided
    # difference of a probe cut short is still the exact slope.
    from soibag.hardware.safety import SafetyLimits

    rng = np.random.default_rng(9)
    J = rng.normal(size=(3 * N_X, 12))
    limits = SafetyLimits(max_translation_step=0.01, max_rotation_step=0.05,
                          max_grasp_distance=0.30)
    r0 = np.zeros(12)
    # 0.1 mm inside the distance limit, where the loop's grasp guard leaves them: a 5 mm
    # sideways probe lengthens the distance by 0.005² / 0.6 ≈ 42 µm, which passes
    r0[0:3] = [-0.14995, 0.0, 0.4]
    r0[6:9] = [0.14995, 0.0, 0.4]
    arm = RecordingArm(J, rng.normal(size=(N_X, 3)), r0)
    got = probe_jacobian(arm, arm.observe, limits=limits)
    np.testing.assert_allclose(got, J, rtol=0, atol=1e-9)
    np.testing.assert_allclose(arm.poses(), r0, rtol=0, atol=1e-12)
    assert arm.sent  # every motion, probe, undo or return, within the limits
    for u, r in arm.sent:
        assert limits.violations(u, r) == []
    def widest(a: RecordingArm) -> float:
        return max(float(np.linalg.norm((r + u)[6:9] - (r + u)[0:3])) for u, r in a.sent)

    # the outward probes along the grasp axis were cut to the 0.1 mm left (one-sided)
    assert widest(arm) <= 0.30
    # without the limits the same probe pulls the grasps ~5 mm past the limit
    bare = RecordingArm(J, rng.normal(size=(N_X, 3)), r0)
    probe_jacobian(bare, bare.observe)
    assert any(limits.violations(u, r) for u, r in bare.sent)
    assert widest(bare) == pytest.approx(0.3049, abs=1e-6)


def test_probe_limits_leaving_no_room_raise() -> None:
    from soibag.hardware.safety import SafetyLimits

    rng = np.random.default_rng(10)
    arm = LinearArm(rng.normal(size=(3 * N_X, 12)), rng.normal(size=(N_X, 3)))
    # a step limit of 1 mm lets through 2 mm of a 10 mm (±5 mm) probe: below half a step
    limits = SafetyLimits(max_translation_step=0.001, max_rotation_step=0.05,
                          max_grasp_distance=1.0, min_grasp_distance=0.0)
    arm.r = arm.r0 = np.r_[0.0, 0.0, 0.4, 0.0, 0.0, 0.0, 0.2, 0.0, 0.4, 0.0, 0.0, 0.0]
    with pytest.raises(RobotError, match="safety limits allow only"):
        probe_jacobian(arm, arm.observe, limits=limits)
    assert arm.stopped == 1
    with pytest.raises(TypeError, match="limits"):
        probe_jacobian(arm, arm.observe, limits=object())  # type: ignore[arg-type]
    # a re-probe with an estimate to keep: the translations (1 mm of 5 mm) keep its
    # columns, the rotations (within the limit) are probed
    keep = rng.normal(size=(3 * N_X, 12))
    arm.r = arm.r0.copy()
    got = probe_jacobian(arm, arm.observe, limits=limits, fallback=keep)
    for k in (0, 1, 2, 6, 7, 8):
        np.testing.assert_array_equal(got[:, k], keep[:, k])
    for k in (3, 4, 5, 9, 10, 11):
        np.testing.assert_allclose(got[:, k], arm.J[:, k], rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="fallback"):
        probe_jacobian(arm, arm.observe, limits=limits, fallback=keep[:, :6])

