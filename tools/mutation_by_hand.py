"""Mutmut mutants applied by hand, one at a time, to a copy of the repository and run against given tests
(docs/mutation.md: whether a test kills a mutant that mutmut reported surviving, without rerunning mutmut): not a
test.
Prints KILLED or SURVIVED per mutant.

Usage: ``python tools/mutation_by_hand.py TEST ... -- NAME ...`` from the repository root, with the dev extra's
mutmut and a ``mutants/`` that holds the mutants (``mutmut show NAME`` gives each one's diff; its ``-`` lines are
found in the source, after the unchanged lines before them where they occur more than once, and replaced by
its ``+`` lines with the source's indentation). The copy goes to a temporary directory.
"""

import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

SRC = pathlib.Path(__file__).resolve().parents[1]


def apply(root: pathlib.Path, diff: str) -> str | None:
    """Apply one ``mutmut show`` diff under ``root``; an error message if its lines are not found exactly once."""
    lines = diff.splitlines()
    path = next(line[4:].strip() for line in lines if line.startswith("--- "))
    body = [line for line in lines if not line.startswith(("---", "+++", "@@", "# "))]
    old = [line[1:] for line in body if line.startswith("-")]
    new = [line[1:] for line in body if line.startswith("+")]
    before = []
    for line in body:
        if line.startswith(("-", "+")):
            break
        before.append(line[1:].strip())
    file = root / path
    text = file.read_text().splitlines()
    stripped = [line.strip() for line in text]
    want = [line.strip() for line in old]
    hits = [k for k in range(len(text) - len(old) + 1) if stripped[k : k + len(old)] == want]
    if len(hits) > 1:
        hits = [k for k in hits if stripped[max(0, k - len(before)) : k] == before]
    if len(hits) != 1:
        return f"{len(hits)} matches in {path}"
    k = hits[0]
    indent = len(text[k]) - len(text[k].lstrip()) - (len(old[0]) - len(old[0].lstrip()))
    text[k : k + len(old)] = [" " * indent + line for line in new]
    file.write_text("\n".join(text) + "\n")
    return None


def main() -> None:
    args = sys.argv[1:]
    split = args.index("--")
    tests, names = args[:split], args[split + 1 :]
    mutmut = pathlib.Path(sys.executable).with_name("mutmut")
    for name in names:
        diff = subprocess.run([str(mutmut), "show", name], cwd=SRC, capture_output=True, text=True, check=True).stdout
        with tempfile.TemporaryDirectory() as tmp:
            dst = pathlib.Path(tmp) / "repo"
            shutil.copytree(SRC, dst, ignore=shutil.ignore_patterns("mutants", ".git", ".venv", "__pycache__", "runs"))
            error = apply(dst, diff)
            if error:
                print(f"{name}: NOT APPLIED ({error})", flush=True)
                continue
            run = subprocess.run(
                [sys.executable, "-m", "pytest", "-x", "-q", "-o", "addopts=", "-p", "no:cacheprovider", *tests],
                cwd=dst, env={**os.environ, "PYTHONPATH": str(dst), "OMP_NUM_THREADS": "1"}, capture_output=True, text=True,
            )  # fmt: skip
            # pytest exits 1 where a test failed; 0 all passed; anything else (a collection error) is not a kill
            verdict = {0: "SURVIVED", 1: "KILLED"}.get(run.returncode, f"ERROR (pytest exit {run.returncode})")
            print(f"{name}: {verdict}", flush=True)


if __name__ == "__main__":
    main()
