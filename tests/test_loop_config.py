"""Every field of the loop's configuration is validated, and the message names its unit."""

from __future__ import annotations

import dataclasses
import math

import pytest

from soibag.loop import (
    GateConfig,
    GoalConfig,
    GuardConfig,
    JacobianConfig,
    JudgeConfig,
    LoopConfig,
    ModelCheckConfig,
    PathConfig,
    PerceptionConfig,
    ServoConfig,
    StallDetector,
)

SECTIONS = {
    "path": PathConfig,
    "gate": GateConfig,
    "goal": GoalConfig,
    "servo": ServoConfig,
    "model": ModelCheckConfig,
    "jacobian": JacobianConfig,
    "guards": GuardConfig,
    "judge": JudgeConfig,
    "perception": PerceptionConfig,
}
# per validation kind: values it must refuse
BAD = {
    "positive": [0.0, -1.0, math.nan, math.inf, "1"],
    "nonneg": [-1e-3, math.nan, math.inf],
    "count": [0, -1, 1.5, True],
    "count0": [-1, 2.0, True],
    "fraction": [-0.1, 1.0, math.nan],
    "gain": [0.0, 1.5, math.nan],
    "flag": [1, "yes", None],
}


def declared() -> list[tuple[str, type, dataclasses.Field[object]]]:
    out = []
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            out.append((section, cls, f))
    return out


def test_every_field_is_declared_with_a_unit_or_checked_by_hand() -> None:
    for section, _, f in declared():
        if f.name in ("limits", "held_points"):  # checked in GuardConfig.__post_init__
            continue
        assert f.metadata.get("unit") and f.metadata.get("kind") in BAD, f"{section}.{f.name}"


@pytest.mark.parametrize(
    ("section", "cls", "f"),
    [d for d in declared() if "kind" in d[2].metadata],
    ids=lambda v: getattr(v, "name", str(v)),
)
def test_a_bad_value_is_refused_naming_the_field_and_its_unit(
    section: str, cls: type, f: dataclasses.Field[object]
) -> None:
    label = f"{section}.{f.name} ({f.metadata['unit']})"
    for value in BAD[f.metadata["kind"]]:
        with pytest.raises((ValueError, TypeError)) as info:
            cls(**{f.name: value})
        assert label in str(info.value), (value, str(info.value))


def test_the_defaults_are_valid_and_every_constant_has_one_home() -> None:
    cfg = LoopConfig()
    # the former stall_steps's roles are separate fields now, each with its own meaning
    assert cfg.path.skip_steps == cfg.gate.stall_steps == cfg.goal.stall_steps == 15
    assert cfg.gate.give_up_steps == 30 and cfg.goal.max_recentres == 2
    assert cfg.gate.placement_shift == 0.05 and cfg.gate.placement_step == 0.02
    assert cfg.goal.recentre_angle == 0.5 and cfg.guards.idle_command == 1e-6


def test_held_points_and_limits_are_checked() -> None:
    with pytest.raises(ValueError, match=r"guards.held_points \(m\) must have shape"):
        GuardConfig(held_points=[[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="finite"):
        GuardConfig(held_points=[[[math.nan, 0.0, 0.0]], [[0.0, 0.0, 0.0]]])
    with pytest.raises(TypeError, match=r"guards\.limits"):
        GuardConfig(limits="tight")  # type: ignore[arg-type]
    g = GuardConfig(held_points=[[[0.0, 0.0, -0.03]], [[0.0, 0.0, -0.03]]])
    assert g.held_points == (((0.0, 0.0, -0.03),), ((0.0, 0.0, -0.03),))  # frozen, hashable


def test_loop_config_refuses_wrong_sections_and_supervisors() -> None:
    with pytest.raises(TypeError, match="gate must be a GateConfig"):
        LoopConfig(gate={"enabled": False})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="supervisor must be one of auto, path, servo"):
        LoopConfig(supervisor="mine")
    with pytest.raises(TypeError, match="planner_config"):
        LoopConfig(planner_config={})  # type: ignore[arg-type]


def test_with_options_replaces_by_dotted_name() -> None:
    cfg = LoopConfig().with_options(
        {"gate.enabled": False, "goal.tol": 0.01, "supervisor": "servo"}
    )
    assert not cfg.gate.enabled and cfg.goal.tol == 0.01 and cfg.supervisor == "servo"
    assert cfg.path == PathConfig()  # untouched sections stay
    with pytest.raises(ValueError, match="unknown section 'gates'"):
        LoopConfig().with_options({"gates.enabled": False})
    with pytest.raises(ValueError, match="gate has: enabled, fraction"):
        LoopConfig().with_options({"gate.open": False})
    with pytest.raises(ValueError, match="unknown loop option 'tol'"):
        LoopConfig().with_options({"tol": 0.01})
    with pytest.raises(ValueError, match=r"goal.tol \(m\) must be positive"):
        LoopConfig().with_options({"goal.tol": -1.0})


def test_stall_detector_counts_steps_without_progress() -> None:
    d = StallDetector(3, 0.001)
    assert not d.update(0.05)  # first value: the best
    assert [d.update(e) for e in (0.0495, 0.0499, 0.0500)] == [False, False, True]
    assert not d.update(0.040)  # progress restarts the count
    d.reset()
    assert d.best == math.inf and d.since == 0 and not d.stalled
    with pytest.raises(ValueError, match="steps must be at least 1"):
        StallDetector(0, 0.001)
    with pytest.raises(ValueError, match="progress must be positive"):
        StallDetector(3, 0.0)
