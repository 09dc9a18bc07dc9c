"""The user guide's code blocks run, in order, in one namespace."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib
import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "guide.md"


def test_guide_code_blocks_run() -> None:
    matplotlib.use("Agg")
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(encoding="utf-8"), re.S)
    assert len(blocks) >= 5
    namespace: dict[str, object] = {}
    for i, code in enumerate(blocks):
        exec(compile(code, f"{DOC.name}[block {i}]", "exec"), namespace)


def test_getting_started_code_blocks_run(tmp_path: Path) -> None:
    import pytest

    matplotlib.use("Agg")
    page = DOC.parent / "getting-started.md"
    blocks = re.findall(r"```python\n(.*?)```", page.read_text(encoding="utf-8"), re.S)
    assert blocks
    mp = pytest.MonkeyPatch()
    mp.chdir(tmp_path)
    try:
        namespace: dict[str, object] = {}
        for i, code in enumerate(blocks):
            exec(compile(code, f"{page.name}[block {i}]", "exec"), namespace)
    finally:
        mp.undo()
    assert (tmp_path / "bagging_sois.png").stat().st_size > 10_000
    text = page.read_text(encoding="utf-8")
    assert "pip install soibag" not in text and "pip install -e ." in text


def test_no_page_tells_users_to_install_from_an_index() -> None:
    root = DOC.parents[1]
    pages = [root / "README.md", *sorted((root / "docs").rglob("*.md"))]
    for page in pages:
        text = page.read_text(encoding="utf-8")
        assert not re.search(r"pip install\s+[\"']?soibag", text), page.name


#: LoopConfig's flat fields of before its sub-configurations (``path``, ``gate``, ...).
FLAT_FIELDS = ("waypoint_tol", "lookahead", "path_step", "stall_steps", "stall_improvement",
               "encircle_fraction", "encircle_clearance", "goal_tol", "max_extra_lift",
               "lift_step", "clearance_margin", "penetration_tol", "max_stretch",
               "enclose_margin", "tool_clearance", "held_points", "limits", "probe_translation",
               "probe_rotation", "broyden_gain", "broyden_min_step", "max_reprobes",
               "min_agreement", "depth_offset", "replan_distance", "max_replans")  # fmt: skip


def test_no_page_or_example_uses_a_flat_loop_config_field() -> None:
    root = DOC.parents[1]
    examples = root / "examples"
    files = [root / "README.md", *sorted((root / "docs").rglob("*.md")),
             *sorted(examples.glob("*.py")), examples / "notebook.ipynb"]  # fmt: skip
    flat = re.compile(rf"LoopConfig\((?:[^()]*, )?(?:{'|'.join(FLAT_FIELDS)})=|"
                      rf"LoopConfig\.(?:{'|'.join(FLAT_FIELDS)})\b")  # fmt: skip
    for path in files:
        text = path.read_text(encoding="utf-8")
        assert not flat.search(text), f"{path.name}: {flat.search(text)}"


TUTORIALS = [*sorted((DOC.parent / "tutorials").glob("*.md")), DOC.parent / "extending.md"]


def _run_page(page: Path, tmp_path: Path) -> int:
    import pytest

    matplotlib.use("Agg")
    blocks = re.findall(r"```python\n(.*?)```", page.read_text(encoding="utf-8"), re.S)
    mp = pytest.MonkeyPatch()
    mp.chdir(tmp_path)  # figures a page saves land here, not in the repository
    try:
        namespace: dict[str, object] = {}
        for i, code in enumerate(blocks):
            exec(compile(code, f"{page.name}[block {i}]", "exec"), namespace)
    finally:
        mp.undo()
    return len(blocks)


def test_tutorial_pages_exist() -> None:
    names = {p.stem for p in TUTORIALS}
    assert {"estimation", "soi", "planning", "control", "extending"} <= names


@pytest.mark.parametrize("page", TUTORIALS, ids=lambda p: p.stem)
def test_tutorial_code_blocks_run(page: Path, tmp_path: Path) -> None:
    assert _run_page(page, tmp_path) >= 2


def test_embedding_page(tmp_path: Path) -> None:
    """The tested loop runs; the ROS 2 sketch only calls soibag names that exist."""
    import importlib
    import inspect

    page = DOC.parent / "embedding.md"
    assert _run_page(page, tmp_path) >= 1
    text = page.read_text(encoding="utf-8")
    sketch = "".join(re.findall(r"```py\n(.*?)```", text, re.S))
    assert "rclpy" in sketch and "Sketch" in text
    imports = re.findall(r"^from (soibag[\w.]*) import ([\w, ]+)$", sketch, re.M)
    assert imports
    for module, names in imports:
        mod = importlib.import_module(module)
        for name in names.split(","):
            assert hasattr(mod, name.strip()), f"{module}.{name.strip()}"
    from soibag.loop import BaggingController, BaggingTask, ControlFault, LoopConfig

    step = inspect.signature(BaggingController.step).parameters
    assert list(step)[:3] == ["self", "cloud_or_rim", "poses"]
    init = inspect.signature(BaggingController.__init__).parameters
    for kw in ("controller", "config", "rng"):
        assert kw in init
    assert {"obj", "perimeter"} <= set(inspect.signature(BaggingTask).parameters)
    assert {"reason", "kind"} <= set(inspect.signature(ControlFault).parameters)
    from soibag.objects import catalogue

    bc = BaggingController(BaggingTask(catalogue()["coffee_box"], 0.68), config=LoopConfig())
    # every member of the controller the page names
    for attr in ("finished", "verdict", "outcome", "phase", "set_jacobian", "offer_jacobian",
                 "wants_probe", "observe", "step", "limits", "guard"):  # fmt: skip
        assert hasattr(bc, attr), attr
        assert f"bc.{attr}" in text, attr
    for section in ("path", "gate", "goal", "servo", "model", "jacobian", "guards", "judge",
                    "perception"):  # fmt: skip
        assert hasattr(LoopConfig(), section) and f"`{section}`" in text, section
    # no flat LoopConfig field of before the sub-configurations is left on the page
    for old in ("goal_tol", "LoopConfig.limits", "LoopConfig(held_points", "`tool_clearance`"):
        assert old not in text, old
