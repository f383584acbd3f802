"""The Python examples of the README and of every page under docs/ are executed, so they cannot drift from the code.

Every ```python block runs (a block of ``>>>`` lines as a doctest), each in a fresh namespace, from the repository
root, with one torch thread. A block preceded by ``<!-- no-run: DURATION -->`` is not run: only long examples are
marked so, and the comment must state how long the example takes (a number and a unit) and the block must print
its progress. Every page has at least one block that runs.
"""

import doctest
import pathlib
import re

import pytest
from helpers import one_torch_thread

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"(?:<!-- no-run(?::(?P<why>.*?))? -->\s*\n)?```python\n(?P<code>.*?)```", flags=re.S)
BLOCKS = [(page.relative_to(ROOT), m.group("code"), m.group(0).startswith("<!-- no-run"), m.group("why"))
          for page in PAGES for m in FENCE.finditer(page.read_text())]
RUN = [(page, code) for page, code, skip, _ in BLOCKS if not skip]
DURATION = re.compile(r"\d+(?:\.\d+)?\s*(?:s|seconds?|min|minutes?|h|hours?)\b")


def test_every_page_has_an_example_that_runs():
    with_run = {page for page, _ in RUN}
    assert [str(p.relative_to(ROOT)) for p in PAGES if p.relative_to(ROOT) not in with_run] == []


def test_examples_not_run_state_their_duration_and_print_progress():
    skipped = [(page, code, why) for page, code, skip, why in BLOCKS if skip]
    for page, code, why in skipped:
        assert why and DURATION.search(why), f"{page}: a no-run example must state its duration: {why!r}"
        assert "print(" in code, f"{page}: a no-run example must print its progress"
    assert len(skipped) <= 2  # only the long examples


@pytest.mark.parametrize("index", range(len(RUN)), ids=[f"{page}-{i}" for i, (page, _) in enumerate(RUN)])
def test_docs_example_runs(index, monkeypatch):
    page, code = RUN[index]
    monkeypatch.chdir(ROOT)
    name = f"{page}[python block {index}]"
    with one_torch_thread():
        if code.lstrip().startswith(">>>"):
            test = doctest.DocTestParser().get_doctest(code, {}, name, str(page), 0)
            runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
            runner.run(test)
            assert runner.summarize(verbose=False).failed == 0, name
        else:
            exec(compile(code, name, "exec"), {"__name__": "__docs__"})
