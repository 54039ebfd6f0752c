"""The Python blocks of the pages run as written (each page's blocks in order, in one namespace, in an empty directory)."""

import re
from pathlib import Path

import pytest

pytest.importorskip("placo")

DOCS = Path(__file__).resolve().parents[1] / "docs"


PAGES = sorted(p.name for p in DOCS.glob("*.md") if "```python" in p.read_text())


@pytest.mark.parametrize("page", PAGES)
def test_the_python_blocks_of_the_page_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"```python\n(.*?)```", (DOCS / page).read_text(), re.S)
    assert blocks, f"docs/{page} has no Python block"
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, f"docs/{page}", "exec"), namespace)  # noqa: S102 - the docs' own examples
