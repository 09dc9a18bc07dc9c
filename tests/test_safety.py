"""Tests of soibag.hardware.safety: limits are never exceeded, whatever the command holds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soibag.errors import SafetyViolation
from soibag.hardware.safety import SafetyLimits, saturate

LIMITS = SafetyLimits(
    max_translation_step=0.01,
    max_rotation_step=0.05,
    workspace_min=(-0.5, -0.5, 0.1),
    workspace_max=(0.5, 0.5, 0.9),
    max_grasp_distance=0.34,
    min_grasp_distance=0.05,
)
POSES = np.array([-0.1, 0.0, 0.4, 0.0, 0.0, 0.0, 0.1, 0.0, 0.4, 0.0, 0.0, 0.0])


def check_all_limits(out: np.ndarray, limits: SafetyLimits, poses: np.ndarray) -> None:
    """Independent check of every limit (written from the definitions, not the module)."""
    assert out.shape == (12,)
    assert np.all(np.isfinite(out))
    for arm in (0, 6):
        assert np.linalg.norm(out[arm : arm + 3]) <= limits.max_translation_step
        assert np.linalg.norm(out[arm + 3 : arm + 6]) <= limits.max_rotation_step
        p = poses[arm : arm + 3]
        q = p + out[arm : arm + 3]
        lo = np.minimum(limits.workspace_min, p)
        hi = np.maximum(limits.workspace_max, p)
        assert np.all(q >= lo - 1e-15) and np.all(q <= hi + 1e-15)
    d0 = np.linalg.norm(poses[6:9] - poses[0:3])
    d1 = np.linalg.norm(poses[6:9] + out[6:9] - poses[0:3] - out[0:3])
    # the tool points themselves are only representable to an ulp of their coordinates
    # (and two norm implementations differ by an ulp of the distance)
    scale = max(d0, float(np.abs(poses[0:3]).max()), float(np.abs(poses[6:9]).max()))
    tol = 1e-15 + 8 * np.finfo(float).eps * scale
    assert d1 <= max(limits.max_grasp_distance, d0) + tol
    assert d1 >= min(limits.min_grasp_distance, d0) - tol


huge = st.floats(min_value=-1e300, max_value=1e300, allow_nan=False, allow_infinity=False)
moderate = st.floats(min_value=-0.05, max_value=0.05, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(u=st.lists(st.one_of(huge, moderate), min_size=12, max_size=12))
def test_saturate_never_exceeds_limits(u: list[float]) -> None:
    out = saturate(np.array(u), LIMITS, POSES)
    check_all_limits(out, LIMITS, POSES)


@settings(max_examples=200, deadline=None)
@given(
    u=st.lists(moderate, min_size=12, max_size=12),
    pl=st.lists(st.floats(-0.6, 0.6), min_size=3, max_size=3),
    pr=st.lists(st.floats(-0.6, 0.6), min_size=3, max_size=3),
)
def test_saturate_from_any_state_never_makes_a_violation_worse(
    u: list[float], pl: list[float], pr: list[float]
) -> None:
    poses = np.zeros(12)
    poses[0:3] = pl
    poses[6:9] = pr
    poses[[2, 8]] = np.abs(poses[[2, 8]]) + 0.05  # some start outside the box, some in
    out = saturate(np.array(u), LIMITS, poses)
    check_all_limits(out, LIMITS, poses)


def test_small_command_passes_unchanged() -> None:
    u = np.array([1e-3, -2e-3, 1e-3, 0.01, 0.0, -0.01, -1e-3, 0.0, 2e-3, 0.0, 0.02, 0.0])
    np.testing.assert_array_equal(saturate(u, LIMITS, POSES), u)


def test_large_translation_keeps_direction_and_hits_the_limit() -> None:
    u = np.zeros(12)
    u[0:3] = [3.0, 4.0, 0.0]  # 5 m: scaled to 1 cm along (0.6, 0.8, 0)
    out = saturate(u, LIMITS, np.array([0.0, 0, 0.4, 0, 0, 0, 0.2, 0, 0.4, 0, 0, 0]))
    np.testing.assert_allclose(out[0:3], [0.006, 0.008, 0.0], rtol=1e-8)
    np.testing.assert_array_equal(out[3:], 0.0)


def test_workspace_clips_at_the_wall() -> None:
    poses = POSES.copy()
    poses[[2, 8]] = 0.105  # 5 mm above the floor of the workspace
    u = np.zeros(12)
    u[2] = -0.01
    out = saturate(u, LIMITS, poses)
    assert poses[2] + out[2] == pytest.approx(0.1)


def test_grasp_distance_limit_stops_tearing_pull() -> None:
    poses = POSES.copy()
    poses[0], poses[6] = -0.165, 0.165  # 0.33 m apart; limit 0.34
    u = np.zeros(12)
    u[0], u[6] = -0.01, 0.01  # would reach 0.35 m
    out = saturate(u, LIMITS, poses)
    d1 = np.linalg.norm(poses[6:9] + out[6:9] - poses[0:3] - out[0:3])
    assert d1 == pytest.approx(0.34, abs=1e-9)
    assert d1 <= 0.34


def test_grasps_cannot_collide() -> None:
    poses = POSES.copy()
    poses[0], poses[6] = -0.03, 0.03  # 6 cm apart; minimum 5 cm
    u = np.zeros(12)
    u[0], u[6] = 0.01, -0.01
    out = saturate(u, LIMITS, poses)
    d1 = np.linalg.norm(poses[6:9] + out[6:9] - poses[0:3] - out[0:3])
    assert d1 >= 0.05
    assert d1 == pytest.approx(0.05, abs=1e-9)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_command_is_refused(bad: float) -> None:
    u = np.zeros(12)
    u[4] = bad
    with pytest.raises(SafetyViolation, match="NaN or infinite"):
        saturate(u, LIMITS, POSES)


def test_bad_shapes_and_types() -> None:
    with pytest.raises(ValueError, match="u must have shape"):
        saturate(np.zeros(11), LIMITS, POSES)
    with pytest.raises(ValueError, match="poses"):
        saturate(np.zeros(12), LIMITS, np.zeros(6))
    poses = POSES.copy()
    poses[0] = np.nan
    with pytest.raises(ValueError, match="poses"):
        saturate(np.zeros(12), LIMITS, poses)
    with pytest.raises(TypeError, match="SafetyLimits"):
        saturate(np.zeros(12), {"max_translation_step": 0.01}, POSES)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        saturate(None, LIMITS, POSES)  # type: ignore[arg-type]


def test_limits_validation() -> None:
    with pytest.raises(ValueError, match="max_translation_step"):
        SafetyLimits(-0.01, 0.05)
    with pytest.raises(ValueError, match="max_rotation_step"):
        SafetyLimits(0.01, float("nan"))
    with pytest.raises(ValueError, match="workspace_min"):
        SafetyLimits(0.01, 0.05, workspace_min=(0, 0, 1), workspace_max=(1, 1, 1))
    with pytest.raises(ValueError, match="workspace_max must have shape"):
        SafetyLimits(0.01, 0.05, workspace_max=(1, 1))
    with pytest.raises(ValueError, match="min_grasp_distance"):
        SafetyLimits(0.01, 0.05, max_grasp_distance=0.1, min_grasp_distance=0.2)
    with pytest.raises(ValueError, match="max_grasp_distance"):
        SafetyLimits(0.01, 0.05, max_grasp_distance=0.0)


def test_limits_are_frozen_with_defaults() -> None:
    lim = SafetyLimits(0.01, 0.05)
    assert lim.max_grasp_distance > 0.0
    assert np.all(lim.workspace_min < lim.workspace_max)
    with pytest.raises(dataclasses.FrozenInstanceError):
        lim.max_translation_step = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        lim.workspace_min[0] = 5.0


def test_violations_names_the_broken_limits() -> None:
    u = np.zeros(12)
    u[0] = 0.02
    u[9] = 0.2
    names = LIMITS.violations(u, POSES)
    assert "max_translation_step (left)" in names
    assert "max_rotation_step (right)" in names
    assert LIMITS.violations(saturate(u, LIMITS, POSES), POSES) == []


def check_workspace_exactly(out: np.ndarray, limits: SafetyLimits, poses: np.ndarray) -> None:
    """The tool points the robot will compute, ``p + u`` in float64, lie in the box exactly."""
    for arm in (0, 6):
        p = poses[arm : arm + 3]
        q = p + out[arm : arm + 3]
        assert np.all(q >= np.minimum(limits.workspace_min, p))
        assert np.all(q <= np.maximum(limits.workspace_max, p))


@st.composite
def limits_and_poses(draw: st.DrawFn) -> tuple[SafetyLimits, np.ndarray]:
    lo = np.array(draw(st.lists(st.floats(-2.0, -0.01), min_size=3, max_size=3)))
    hi = np.array(draw(st.lists(st.floats(0.01, 2.0), min_size=3, max_size=3)))
    limits = SafetyLimits(
        max_translation_step=draw(st.floats(1e-6, 10.0)),
        max_rotation_step=draw(st.floats(1e-6, 10.0)),
        workspace_min=lo,
        workspace_max=hi,
        max_grasp_distance=draw(st.floats(0.03, 3.0)),
        min_grasp_distance=draw(st.sampled_from([0.0, 0.005, 0.02])),
    )
    scale = draw(st.sampled_from([0.01, 0.5, 3.0, 1e6]))  # in, near and far outside the box
    poses = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=12, max_size=12))) * scale
    if draw(st.booleans()):  # grasps (nearly) on top of each other
        poses[6:9] = poses[0:3] + np.array(
            draw(st.lists(st.floats(-1e-3, 1e-3), min_size=3, max_size=3))
        )
    return limits, poses


@settings(max_examples=300, deadline=None)
@given(lp=limits_and_poses(), u=st.lists(st.one_of(huge, moderate), min_size=12, max_size=12))
def test_saturate_with_random_limits_and_states(
    lp: tuple[SafetyLimits, np.ndarray], u: list[float]
) -> None:
    limits, poses = lp
    out = saturate(np.array(u), limits, poses)
    check_all_limits(out, limits, poses)
    check_workspace_exactly(out, limits, poses)


def test_clipping_at_a_wall_never_lands_an_ulp_outside() -> None:
    # p + (hi - p) rounds above hi for about one (p, hi) pair in five: random walls and
    # starts, the left arm pushed 10 m through its upper corner, the right one through
    # its lower corner
    rng = np.random.default_rng(0)
    for _ in range(300):
        lo, hi = -rng.uniform(0.01, 2.0, 3), rng.uniform(0.01, 2.0, 3)
        limits = SafetyLimits(
            10.0,
            0.05,
            workspace_min=lo,
            workspace_max=hi,
            max_grasp_distance=10.0,
            min_grasp_distance=0.0,
        )
        poses = np.zeros(12)
        poses[0:3] = rng.uniform(lo, hi)
        poses[6:9] = rng.uniform(lo, hi)
        u = np.zeros(12)
        u[0:3] = 10.0 / np.sqrt(3.0)
        u[6:9] = -10.0 / np.sqrt(3.0)
        out = saturate(u, limits, poses)
        check_workspace_exactly(out, limits, poses)
        check_all_limits(out, limits, poses)
        np.testing.assert_allclose(poses[0:3] + out[0:3], hi, rtol=0, atol=1e-12)
        np.testing.assert_allclose(poses[6:9] + out[6:9], lo, rtol=0, atol=1e-12)


def test_arm_outside_and_grasps_too_far_apart_may_only_come_back() -> None:
    poses = np.zeros(12)
    poses[0:3] = [-0.8, 0.0, 0.4]  # left arm 0.3 m outside the box in x
    poses[6:9] = [0.3, 0.0, 0.4]  # 1.1 m apart, far beyond 0.34 m
    away = np.zeros(12)
    away[0], away[6] = -0.01, 0.01
    out = saturate(away, LIMITS, poses)
    np.testing.assert_array_equal(out[[0, 6]], 0.0)  # neither further out nor further apart
    back = -away
    np.testing.assert_allclose(saturate(back, LIMITS, poses), back)


def test_zero_and_inconsistent_limits_are_refused() -> None:
    with pytest.raises(ValueError, match="max_translation_step"):
        SafetyLimits(0.0, 0.05)
    with pytest.raises(ValueError, match="max_rotation_step"):
        SafetyLimits(0.01, 0.0)
    with pytest.raises(ValueError, match="min_grasp_distance"):
        SafetyLimits(0.01, 0.05, max_grasp_distance=0.1, min_grasp_distance=0.1)
    with pytest.raises(ValueError, match="min_grasp_distance"):
        SafetyLimits(0.01, 0.05, min_grasp_distance=-0.01)
    with pytest.raises(ValueError, match="workspace diagonal"):  # box 3.5 cm across
        SafetyLimits(
            0.01,
            0.05,
            workspace_min=(0, 0, 0),
            workspace_max=(0.02, 0.02, 0.02),
            min_grasp_distance=0.05,
        )
    with pytest.raises(ValueError, match="workspace_min"):
        SafetyLimits(0.01, 0.05, workspace_min=(0, np.nan, 0))
    with pytest.raises(ValueError, match="workspace_min"):  # inverted box
        SafetyLimits(0.01, 0.05, workspace_min=(1, 1, 1), workspace_max=(0, 0, 0))
    with pytest.raises(TypeError, match="max_grasp_distance"):
        SafetyLimits(0.01, 0.05, max_grasp_distance="far")  # type: ignore[arg-type]


def test_zero_minimum_distance_and_coincident_grasps() -> None:
    limits = dataclasses.replace(LIMITS, min_grasp_distance=0.0)
    poses = POSES.copy()
    poses[6:9] = poses[0:3]
    u = np.zeros(12)
    u[0], u[6] = 0.5, -0.5
    out = saturate(u, limits, poses)
    check_all_limits(out, limits, poses)
    # from 1 mm apart the 5 mm minimum of LIMITS lets the grasps only separate
    poses[6] = poses[0] + 1e-3
    out = saturate(u, LIMITS, poses)
    assert out[6] - out[0] >= 0.0
    check_all_limits(out, LIMITS, poses)


def test_violations_bad_input() -> None:
    with pytest.raises(ValueError, match="u"):
        LIMITS.violations(np.zeros(3), POSES)
    with pytest.raises(ValueError, match="poses"):
        LIMITS.violations(np.zeros(12), np.full(12, np.nan))


def test_integers_beyond_float64_are_refused_naming_the_argument() -> None:
    with pytest.raises(ValueError, match="u contains values too large"):
        saturate([10**400] + [0] * 11, LIMITS, POSES)
    with pytest.raises(ValueError, match="max_translation_step"):
        SafetyLimits(10**400, 0.05)


def test_outside_workspace_names_the_point_the_axis_and_the_bound() -> None:
    assert LIMITS.outside_workspace(POSES) == []
    poses = POSES.copy()
    poses[2] = -0.11  # the left grasp 21 cm below the box (workspace_min z = 0.1)
    poses[6] = 0.7  # the right one 20 cm beyond workspace_max x = 0.5
    assert LIMITS.outside_workspace(poses) == [
        "the left tool point's z = -0.11 m is below workspace_min z = 0.1 m",
        "the right tool point's x = 0.7 m is above workspace_max x = 0.5 m",
    ]
    # on the bound, or within tol of it, is inside
    poses = POSES.copy()
    poses[2], poses[8] = 0.1, 0.9 + 1e-12
    assert LIMITS.outside_workspace(poses) == []
    assert LIMITS.outside_workspace(poses, tol=0.0) == [
        "the right tool point's z = 0.9 m is above workspace_max z = 0.9 m"
    ]
    # a rotation entry far out is not a position
    poses[3] = 10.0
    assert LIMITS.outside_workspace(poses) == []


def test_outside_workspace_bad_input() -> None:
    with pytest.raises(ValueError, match="poses"):
        LIMITS.outside_workspace(np.zeros(6))
    with pytest.raises(ValueError, match="poses"):
        LIMITS.outside_workspace(np.full(12, np.nan))
    with pytest.raises(ValueError, match="poses"):
        LIMITS.outside_workspace([])
