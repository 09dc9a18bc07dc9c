"""Every public function and class documents each of its parameters (numpydoc); the docs
site shows every example's figures, the notebook and the tutorials' outputs, in order."""

from __future__ import annotations

import ast
import enum
import importlib
import importlib.util
import inspect
import pkgutil
import re
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import pytest

import soibag

SKIP_MODULES = {"soibag.__main__", "soibag.cli"}


def public_modules() -> Iterator[str]:
    for info in pkgutil.walk_packages(soibag.__path__, "soibag."):
        name = info.name
        if name in SKIP_MODULES or any(part.startswith("_") for part in name.split(".")[1:]):
            continue
        yield name


def documented_params(doc: str) -> set[str]:
    """Names in the 'Parameters' (and 'Attributes') sections of a numpydoc docstring."""
    names: set[str] = set()
    sections = re.split(r"\n\s*([A-Z][a-z]+(?: [A-Z][a-z]+)?)\n\s*-{3,}\n", "\n" + doc)
    for title, body in zip(sections[1::2], sections[2::2], strict=True):
        if title not in ("Parameters", "Other Parameters", "Attributes"):
            continue
        for line in body.splitlines():
            m = re.match(r"^\s{0,8}(\*{0,2}[A-Za-z_][\w, *]*?)\s*(:|$)", line)
            if m and not line.startswith(" " * 9):
                for part in m.group(1).split(","):
                    names.add(part.strip().lstrip("*"))
    return names


def public_callables() -> Iterator[tuple[str, object]]:
    for modname in public_modules():
        module = importlib.import_module(modname)
        for name in getattr(module, "__all__", []):
            obj = getattr(module, name)
            if (inspect.isfunction(obj) or inspect.isclass(obj)) and obj.__module__ == modname:
                yield f"{modname}.{name}", obj


CALLABLES = sorted(public_callables(), key=lambda t: t[0])


def test_there_are_public_callables() -> None:
    assert len(CALLABLES) > 20


@pytest.mark.parametrize(("qualname", "obj"), CALLABLES, ids=[q for q, _ in CALLABLES])
def test_every_parameter_documented(qualname: str, obj: object) -> None:
    doc = inspect.getdoc(obj)
    assert doc, f"{qualname} has no docstring"
    if inspect.isclass(obj):
        if issubclass(obj, BaseException | enum.Enum) or getattr(obj, "_is_protocol", False):
            return  # an Enum's signature is enum's functional API, not ours
        try:
            sig = inspect.signature(obj)
        except (TypeError, ValueError):
            return
    else:
        sig = inspect.signature(obj)  # type: ignore[arg-type]
    params = [
        p.name
        for p in sig.parameters.values()
        if p.name not in ("self", "cls")
        and not p.name.startswith("_")
        and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    ]
    missing = [p for p in params if p not in documented_params(doc)]
    assert not missing, f"{qualname}: parameters not documented: {missing}"


# ----------------------------------------------------------------------- the docs site
ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
EXAMPLES = ROOT / "examples"
#: The blocks of a page that run (tests/test_guide.py's pattern, and the hook's).
BLOCK = re.compile(r"```python\n(.*?)```", re.S)
REGENERATE = "regenerate with `python tools/gen_docs.py {part}` and commit the result"


def _hooks() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "mkdocs_hooks", ROOT / "tools" / "mkdocs_hooks.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _images(page: Path) -> list[str]:
    text = page.read_text(encoding="utf-8")
    return re.findall(r"!\[[^\]]*\]\(([^)\s]+)", text) + re.findall(
        r'<img [^>]*src="([^"]+)"', text
    )


def test_every_image_a_page_references_exists() -> None:
    pages = sorted(DOCS.rglob("*.md"))
    seen = 0
    for page in pages:
        for src in _images(page):
            assert not re.match(r"\w+://", src), f"{page.name}: {src} is not a file of the site"
            assert (page.parent / src).is_file(), f"{page.relative_to(DOCS)}: no image {src}"
            seen += 1
    # and those the hook shows under the tutorials' blocks
    hooks = _hooks()
    for page in sorted((DOCS / "tutorials").glob("*.md")):
        rel = page.relative_to(DOCS).as_posix()
        for record in hooks.outputs_of(DOCS, rel) or []:
            for src in re.findall(r"!\[[^\]]*\]\(([^)\s]+)", hooks.render(record, rel)):
                assert (page.parent / src).is_file(), f"{rel}: no image {src}"
                seen += 1
    assert seen >= 25, seen
    assert "figures/demo_run.png" in _images(DOCS / "index.md"), "the home page's run figure"


def _promised(script: Path) -> list[str]:
    """The figures an example's docstring names."""
    doc = ast.get_docstring(ast.parse(script.read_text(encoding="utf-8"))) or ""
    return sorted(set(re.findall(r"\b([\w-]+\.png)\b", doc)))


def test_every_example_is_in_the_gallery_with_its_figures() -> None:
    page = (DOCS / "examples.md").read_text(encoding="utf-8")
    marker = "<!-- The gallery below is generated by tools/gen_docs.py: do not edit it. -->"
    assert marker in page
    gallery = page.split(marker)[1]
    shown = set(_images(DOCS / "examples.md"))
    scripts = sorted(EXAMPLES.glob("[0-9][0-9]_*.py"))
    assert len(scripts) >= 7
    for script in scripts:
        assert f"### `{script.name}` {{ #{script.stem} }}" in gallery, (
            f"{script.name} is not in the gallery: " + REGENERATE.format(part="examples")
        )
        folder = DOCS / "figures" / "examples" / script.stem
        figures = sorted(p.name for p in folder.glob("*.png"))
        assert figures, f"{script.name} has no figure in the gallery"
        for name in _promised(script):
            assert name in figures, f"{script.name}: {name} missing; " + REGENERATE.format(
                part="examples"
            )
        for name in figures:
            assert f"figures/examples/{script.stem}/{name}" in shown, (script.name, name)
            assert (folder / name).stat().st_size < 400_000, f"{name}: keep the figures small"
        # the table above the gallery links to the script's section
        assert f"(#{script.stem})" in page.split(marker)[0], script.name


def test_tutorial_outputs_are_recorded_for_the_current_blocks() -> None:
    hooks = _hooks()
    pages = sorted((DOCS / "tutorials").glob("*.md"))
    assert len(pages) >= 4
    for page in pages:
        rel = page.relative_to(DOCS).as_posix()
        records = hooks.outputs_of(DOCS, rel)
        assert records is not None, f"{rel} has no recorded output: " + REGENERATE.format(
            part="tutorials"
        )
        blocks = BLOCK.findall(page.read_text(encoding="utf-8"))
        recorded = [r["code"] for r in records]
        stale = [i for i, (a, b) in enumerate(zip(blocks, recorded, strict=False)) if a != b]
        assert len(blocks) == len(recorded) and not stale, (
            f"{rel}: blocks {stale or 'count'} changed since their output was recorded; "
            + REGENERATE.format(part="tutorials")
        )
        assert any(r["output"] for r in records), f"{rel} shows no printed output"
        for record in records:  # a block that saves a figure shows it
            if ".savefig(" in record["code"]:
                assert record["figures"], f"{rel}: a block saves a figure the page does not show"
        assert any(r["figures"] for r in records), f"{rel} shows no figure"


def test_the_hook_shows_outputs_under_their_blocks_only() -> None:
    hooks = _hooks()
    page = DOCS / "tutorials" / "soi.md"
    markdown = page.read_text(encoding="utf-8")
    fake = SimpleNamespace(file=SimpleNamespace(src_uri="tutorials/soi.md"))
    out = hooks.on_page_markdown(markdown, page=fake, config={"docs_dir": str(DOCS)}, files=None)
    records = hooks.outputs_of(DOCS, "tutorials/soi.md")
    assert out.count('<p class="block-output">Output</p>') == sum(
        bool(r["output"]) for r in records
    )
    first = BLOCK.search(out)
    assert first is not None
    after = out[first.end() :]
    assert after.startswith('\n\n<p class="block-output">Output</p>\n\n```text\n')
    assert records[0]["output"] in after.split("```")[1]
    assert "![bagging_soi.png](../figures/outputs/tutorials/soi/" in out
    # a block edited since its output was recorded shows none; a page without records is kept
    edited = markdown.replace("print(soi)", "print(soi)  # edited", 1)
    out = hooks.on_page_markdown(edited, page=fake, config={"docs_dir": str(DOCS)}, files=None)
    assert BLOCK.search(out) is not None
    assert not out[BLOCK.search(out).end() :].startswith("\n\n<p")  # type: ignore[union-attr]
    other = SimpleNamespace(file=SimpleNamespace(src_uri="guide.md"))
    assert (
        hooks.on_page_markdown("x", page=other, config={"docs_dir": str(DOCS)}, files=None) == "x"
    )


def test_notebook_page_is_the_notebook_with_its_outputs() -> None:
    nbformat = pytest.importorskip("nbformat")
    source = nbformat.read(EXAMPLES / "notebook.ipynb", as_version=4)
    shown = nbformat.read(DOCS / "notebook.ipynb", as_version=4)
    assert [(c.cell_type, c.source) for c in shown.cells] == [
        (c.cell_type, c.source) for c in source.cells
    ], "docs/notebook.ipynb differs from examples/notebook.ipynb: " + REGENERATE.format(
        part="notebook"
    )
    code = [c for c in shown.cells if c.cell_type == "code"]
    assert all(c.execution_count is not None for c in code), "the stored copy was not run"
    images = [o for c in code for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 6
    errors = [o for c in code for o in c.outputs if o.output_type == "error"]
    assert not errors
    assert (DOCS / "notebook.ipynb").stat().st_size < 1_000_000


def _nav() -> list[Any]:
    yaml = pytest.importorskip("yaml")
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text(encoding="utf-8"))
    nav: list[Any] = config["nav"]
    return nav


def _pages(nav: list[Any]) -> list[tuple[str | None, str]]:
    out: list[tuple[str | None, str]] = []
    for item in nav:
        if isinstance(item, str):
            out.append((None, item))
            continue
        ((title, value),) = item.items()
        out += _pages(value) if isinstance(value, list) else [(title, value)]
    return out


def test_nav_holds_every_page_and_orders_the_api_by_stage() -> None:
    nav = _nav()
    listed = [page for _, page in _pages(nav)]
    on_disk = sorted(p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md"))
    assert sorted(p for p in listed if p.endswith(".md")) == on_disk
    assert "notebook.ipynb" in listed
    (api,) = [item["API"] for item in nav if isinstance(item, dict) and "API" in item]
    stages = [next(iter(s)) for s in api]
    assert stages[:8] == ["Estimation", "SOI generation", "Planning", "Motion", "The loop",
                          "Hardware", "Simulator", "Benchmarks"]  # fmt: skip
    # one naming style: "soibag.<module> — what it is", the page's own title the same
    for title, page in _pages(api):
        assert title is not None and re.fullmatch(r"soibag(\.\w+)* — \S.*", title), title
        text = (DOCS / page).read_text(encoding="utf-8")
        assert text.splitlines()[0] == f"# {title}", page
        module = title.split(" — ")[0]
        assert f"::: {module}" in text, f"{page} documents {module}"


def test_code_blocks_wrap_within_the_page() -> None:
    yaml = pytest.importorskip("yaml")
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text(encoding="utf-8"))
    assert "stylesheets/extra.css" in config["extra_css"]
    css = (DOCS / "stylesheets" / "extra.css").read_text(encoding="utf-8")
    rule = re.search(r"\.md-typeset pre > code[^{]*\{([^}]*)\}", css)
    assert rule is not None and "white-space: pre-wrap" in rule.group(1)
    # the build renders the stored notebook and never executes anything
    (jupyter,) = [p["mkdocs-jupyter"] for p in config["plugins"]
                  if isinstance(p, dict) and "mkdocs-jupyter" in p]  # fmt: skip
    assert jupyter["execute"] is False
