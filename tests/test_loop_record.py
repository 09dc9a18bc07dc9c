"""Outcomes, reasons and the recorder's refusals (hand-made records, no closed loop)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from soibag.errors import SoibagWarning
from soibag.loop import Outcome, Phase, RunRecorder, judge_bagging
from soibag.loop.record import build_report
from soibag.objects import catalogue

OBJ = catalogue()["coffee_box"]  # bottom 10 x 6 cm at z = 0.4 m
V = OBJ.bottom_vertices()


def ring(a: float, b: float, z: float, cx: float = 0.0) -> np.ndarray:
    t = 2 * np.pi * np.arange(32) / 32
    return np.column_stack([cx + a * np.cos(t), b * np.sin(t), np.full(32, z)])


def header() -> dict[str, Any]:
    return {"type": "start", "object": OBJ.name, "perimeter": 0.68, "n_x": 32, "gamma": 0.05,
            "controller": "mpc", "bottom_vertices": V.tolist(), "penetration_tol": 0.005,
            "max_stretch": 0.1, "enclose_margin": 0.003}  # fmt: skip


def step(x: np.ndarray, phase: Phase) -> dict[str, Any]:
    return {"type": "step", "phase": phase.value, "estimate": x.tolist(), "error": 0.01,
            "command": [0.0] * 12, "penetration": 0.0, "stretch": 0.0,
            "timings": dict.fromkeys(("capture", "perception", "tracking", "jacobian",
                                      "control", "arm"), 0.001)}  # fmt: skip


def end(outcome: Outcome, fault: str | None = None) -> dict[str, Any]:
    return {"type": "end", "outcome": outcome.value, "fault": fault, "setup_s": {},
            "n_replans": 0, "time_s": 1.0}  # fmt: skip


def final(x: np.ndarray) -> dict[str, Any]:
    return {"type": "final", "estimate": x.tolist(), "penetration": 0.0, "stretch": 0.0}


GOOD = ring(0.12, 0.08, 0.46)  # around the box, 6 cm up: bagged
LOW_OFF = ring(0.12, 0.08, 0.31, cx=0.09)  # 9 cm below the bottom and a vertex outside


def test_a_bagged_run_reports_bagged() -> None:
    rep = build_report(header(), None, [step(GOOD, Phase.AT_GOAL)], final(GOOD),
                       end(Outcome.BAGGED))  # fmt: skip
    assert rep.success and rep.outcome is Outcome.BAGGED and rep.reason == "bagged"
    assert rep.phases == (Phase.AT_GOAL,)


def test_the_reason_says_why_it_stopped_and_every_failed_criterion() -> None:
    steps = [step(LOW_OFF, Phase.HOLD_GATE), step(LOW_OFF, Phase.PLACE)]
    rep = build_report(header(), None, steps, final(LOW_OFF), end(Outcome.NEVER_ENCIRCLED))
    assert not rep.success and rep.outcome is Outcome.NEVER_ENCIRCLED
    assert rep.reason.startswith("gave up below the gate")
    v = rep.verdict
    assert v is not None and not v.enclosed and v.clearance < 0
    # both failures, with their values: never "does not enclose" alone beside a clearance
    # of -9 cm (the new user's report)
    assert "outside the rim" in rep.reason and f"{v.clearance * 100:.1f} cm" in rep.reason
    assert v.reason in rep.reason
    out = build_report(header(), None, steps, final(LOW_OFF), end(Outcome.OUT_OF_STEPS))
    assert out.outcome is Outcome.OUT_OF_STEPS and out.reason.startswith("out of steps (2 sent)")


def test_a_fault_is_reported_with_its_kind() -> None:
    rep = build_report(header(), None, [], None, end(Outcome.LOST_TRACK, "lost track of the rim"))
    assert rep.outcome is Outcome.LOST_TRACK and rep.reason == "lost track of the rim"
    assert not rep.success and rep.verdict is None


def test_bagged_at_the_goal_but_not_on_the_final_frame_is_not_bagged() -> None:
    rep = build_report(header(), None, [step(GOOD, Phase.AT_GOAL)], final(LOW_OFF),
                       end(Outcome.BAGGED))  # fmt: skip
    assert not rep.success and rep.outcome is Outcome.STALLED_AT_GOAL


def test_the_verdict_names_how_far_inside_or_outside() -> None:
    from scipy.optimize import brentq

    from soibag.geometry import signed_clearance

    s = brentq(lambda s: signed_clearance(V[:, :2], GOOD[:, :2] + [s, 0]) - 0.0015, 0.0, 0.2)
    inside = judge_bagging(GOOD + np.array([s, 0.0, 0.0]), V, gamma=0.05, enclose_margin=0.003)
    assert not inside.success and "by only" in inside.reason and "needs 3.0 mm" in inside.reason
    assert 0.0 < inside.enclose_clearance < 0.003
    out = judge_bagging(LOW_OFF, V, gamma=0.05)
    assert out.enclose_clearance < 0 and "; " in out.reason  # two criteria failed


def write(path: Path, records: list[dict[str, Any]]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")


def test_replay_refuses_an_unknown_phase_with_its_line(tmp_path: Path) -> None:
    bad = step(GOOD, Phase.AT_GOAL)
    bad["phase"] = "levitating"
    write(tmp_path / "r.jsonl", [header(), step(GOOD, Phase.AT_GOAL), bad, end(Outcome.BAGGED)])
    with pytest.raises(ValueError, match=r"r.jsonl:3: unknown phase 'levitating'"):
        RunRecorder.replay(tmp_path / "r.jsonl")


def test_replay_refuses_an_unknown_outcome_with_its_line(tmp_path: Path) -> None:
    e = end(Outcome.BAGGED)
    e["outcome"] = "sort_of"
    write(tmp_path / "r.jsonl", [header(), step(GOOD, Phase.AT_GOAL), final(GOOD), e])
    with pytest.raises(ValueError, match=r"r.jsonl:4: unknown outcome 'sort_of'"):
        RunRecorder.replay(tmp_path / "r.jsonl")


def test_a_record_cut_short_replays_as_interrupted(tmp_path: Path) -> None:
    write(tmp_path / "r.jsonl", [header(), step(GOOD, Phase.FOLLOW_PATH)])
    with (tmp_path / "r.jsonl").open("a") as fh:
        fh.write('{"type": "step", "pha')  # the crash cut this line
    with pytest.warns(SoibagWarning, match=r"r.jsonl: skipping unreadable line 3"):
        rep = RunRecorder.replay(tmp_path / "r.jsonl")
    assert rep.outcome is Outcome.INTERRUPTED and not rep.success and rep.steps == 1
