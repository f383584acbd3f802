"""The Python examples of the README and docs pages (getting-started, obstacles, models) are executed, so they cannot drift
from the code."""

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "docs" / "getting-started.md", ROOT / "docs" / "obstacles.md", ROOT / "docs" / "models.md"]
BLOCKS = [(page.relative_to(ROOT), block) for page in PAGES
          for block in re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S)]


def test_readme_has_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_example_runs(index):
    page, block = BLOCKS[index]
    exec(compile(block, f"{page}[python block {index}]", "exec"), {})
