"""The Python blocks of the robot pages run as written (each page's blocks in order, in one namespace)."""

import re
from pathlib import Path

import pytest

pytest.importorskip("placo")

DOCS = Path(__file__).resolve().parents[1] / "docs"


@pytest.mark.parametrize("page", ["robot.md", "robots.md", "safety.md"])
def test_the_python_blocks_of_the_page_run(page):
    blocks = re.findall(r"```python\n(.*?)```", (DOCS / page).read_text(), re.S)
    assert blocks, f"docs/{page} has no Python block"
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, f"docs/{page}", "exec"), namespace)  # noqa: S102 - the docs' own examples
