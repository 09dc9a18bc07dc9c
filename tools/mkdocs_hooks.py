"""mkdocs hook: each tutorial block's printed output and figures, shown under the block.

``tools/gen_docs.py tutorials`` runs the ``python`` blocks of every page in
``docs/tutorials/`` and records, per block, its code, what it printed and the figures it
saved, in ``docs/figures/outputs/<page>/outputs.json``.  This hook (``hooks:`` in
``mkdocs.yml``) inserts them after each block whose code is still the recorded one; it runs
nothing.  ``tests/test_docs.py`` fails when a block's record is missing or stale.
"""

from __future__ import annotations

import json
import logging
import posixpath
import re
from pathlib import Path
from typing import Any

#: The blocks of a page that run (the same pattern as tests/test_guide.py's).
BLOCK = re.compile(r"```python\n(.*?)```", re.S)

log = logging.getLogger("mkdocs.hooks.outputs")


def outputs_of(docs_dir: Path, page: str) -> list[dict[str, Any]] | None:
    """The records of page ``page`` (a path inside ``docs_dir``), or None without any."""
    store = docs_dir / "figures" / "outputs" / Path(page).with_suffix("") / "outputs.json"
    if not store.is_file():
        return None
    records: list[dict[str, Any]] = json.loads(store.read_text(encoding="utf-8"))
    return records


def render(record: dict[str, Any], page: str) -> str:
    """The Markdown shown under a block: its output, then its figures."""
    parts = []
    folder = posixpath.join("figures", "outputs", posixpath.splitext(page)[0])
    up = posixpath.relpath(folder, posixpath.dirname(page) or ".")
    if record.get("output"):
        parts.append(f'<p class="block-output">Output</p>\n\n```text\n{record["output"]}\n```')
    for name in record.get("figures", []):
        parts.append(f"![{name.partition('_')[2]}]({up}/{name})")
    return "\n\n".join(parts)


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any, **_: Any) -> str:
    """Insert the recorded outputs after their blocks (mkdocs's page hook)."""
    src = page.file.src_uri
    records = outputs_of(Path(config["docs_dir"]), src)
    if records is None:
        return markdown
    count = 0

    def after(match: re.Match[str]) -> str:
        nonlocal count
        i, count = count, count + 1
        if i >= len(records) or records[i]["code"] != match.group(1):
            log.info("%s: block %d has no recorded output (run tools/gen_docs.py)", src, i)
            return match.group(0)
        shown = render(records[i], src)
        return match.group(0) + ("\n\n" + shown if shown else "")

    return BLOCK.sub(after, markdown)
