"""Every example script and the notebook run, headless, without writing into the repository."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
SCRIPTS = sorted(p.name for p in EXAMPLES.glob("[0-9][0-9]_*.py"))
NOTEBOOK = EXAMPLES / "notebook.ipynb"


def _env() -> dict[str, str]:
    env = dict(os.environ, MPLBACKEND="Agg", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    return env


def _tree() -> set[Path]:
    # the places an example could litter: the root, examples/ and docs/
    return {p for d in (ROOT, EXAMPLES, ROOT / "docs") for p in d.iterdir()}


def test_examples_found() -> None:
    assert len(SCRIPTS) >= 7, SCRIPTS
    assert NOTEBOOK.is_file()


@pytest.mark.parametrize("script", SCRIPTS)
def test_example_runs(tmp_path: Path, script: str) -> None:
    out = tmp_path / "out"
    before = _tree()
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / script), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=tmp_path,
        env=_env(),
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert proc.stdout.strip(), "an example prints a summary"
    assert _tree() == before, "the example wrote into the repository"
    for png in out.glob("*.png") if out.exists() else ():
        assert png.stat().st_size > 10_000, png.name
    doc = (EXAMPLES / script).read_text(encoding="utf-8")
    if ".png" in doc.split('"""')[1]:  # the docstring promises figures
        assert out.exists() and any(out.glob("*.png")), "no figure written"


def test_notebook_committed_without_outputs() -> None:
    nbformat = pytest.importorskip("nbformat")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert len(code) >= 8
    assert all(not c.outputs and c.execution_count is None for c in code)


def test_notebook_executes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    for key, value in _env().items():
        monkeypatch.setenv(key, value)  # the kernel inherits this environment
    monkeypatch.delenv("MPLBACKEND")  # the notebook selects the inline backend itself
    nb = nbformat.read(NOTEBOOK, as_version=4)
    before = _tree()
    client = nbclient.NotebookClient(
        nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # raises CellExecutionError, naming the cell, on any exception
    assert _tree() == before
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if "image/png" in o.get("data", {})]
    assert len(images) >= 6, "the notebook's figures were not displayed"
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.outputs)
    assert "independent check: (True, '')" in text
    # the outcomes its text states are checked in its cells, so a run that contradicts the
    # text fails here rather than printing something else
    code = "".join(c.source for c in nb.cells if c.cell_type == "code")
    assert code.count("assert ") >= 5
    assert "the simulator's true rim: BaggingVerdict(success=True" in text
