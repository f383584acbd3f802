#!/usr/bin/env python
"""Controllers of another checkout against this one, side by side in one process: time per control call.

The machine these numbers come from is shared and its load moves a single run's times by up to 2x, so a
speed change is measured here as a ratio of calls alternated within one process: the other checkout's package
(``--old``, a directory holding a ``torch_mppi_cbf`` package, e.g. ``git archive <commit> torch_mppi_cbf | tar
-x -C DIR``) is copied to a temporary directory under another name, both are built on the same case and
seed, each call's process CPU time is taken in alternating order, and the medians are compared. The actions of
the two are printed beside the times (the largest difference), so that a change meant to keep the behaviour
shows that it does.

Cases: :func:`count_ops.cases`' (``scripts/count_ops.py``): the unicycle in the 20-circle field, and the double
integrator and the dynamic unicycle with ``condition="hocbf"`` and limit rows; MPPI, FilteredMPPI, MPPI-CBF and
MPPI-CBF with the paper's objective; ``K`` samples, ``T = 20``, float32, one thread.

Usage: ``python scripts/ab_checkout.py --old DIR [--samples 100,1000] [--cases unicycle,double,dynamic]
[--rounds 9]``. Prints only (a comparison of two checkouts belongs in the note that reports it).
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import shutil
import statistics
import sys
import tempfile
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import count_ops  # noqa: E402 (the benchmark's cases, scripts/count_ops.py)

ALIAS = "torch_mppi_cbf_old"
CASES = ("unicycle", "double", "dynamic")


def load_old(directory: str):
    """The package under ``directory/torch_mppi_cbf`` imported as :data:`ALIAS` (a renamed copy)."""
    src = os.path.join(directory, "torch_mppi_cbf")
    if not os.path.isdir(src):
        raise SystemExit(f"--old: expected a directory holding a torch_mppi_cbf package, got {directory!r}")
    tmp = tempfile.mkdtemp(prefix="ab_checkout_")
    dst = os.path.join(tmp, ALIAS)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
    for root, _, files in os.walk(dst):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(root, name)
                with open(path) as f:
                    text = f.read()
                with open(path, "w") as f:
                    f.write(re.sub(r"\btorch_mppi_cbf\b", ALIAS, text))
    sys.path.insert(0, tmp)
    return importlib.import_module(ALIAS)


def build(pkg: str, case: str, K: int) -> dict:
    """``{controller: (ctrl, x)}`` of ``case`` (a prefix of a :func:`count_ops.cases` case) from package ``pkg``."""
    return {label: (ctrl, x) for name, label, ctrl, x in count_ops.cases(K, 20, importlib.import_module(pkg))
            if name.startswith(case)}  # fmt: skip


def compare(case: str, K: int, rounds: int) -> list[list[str]]:
    old, new = build(ALIAS, case, K), build("torch_mppi_cbf", case, K)
    times = {(v, c): [] for v in ("old", "new") for c in old}
    rows = []
    with torch.no_grad():
        diff = {}
        for c in old:
            for _ in range(2):
                old[c][0](old[c][1])
                new[c][0](new[c][1])
            diff[c] = float((old[c][0](old[c][1]) - new[c][0](new[c][1])).abs().max())
        for r in range(rounds):
            for c in old:
                order = (("old", old[c]), ("new", new[c])) if r % 2 == 0 else (("new", new[c]), ("old", old[c]))
                for v, (ctrl, x) in order:
                    start = time.process_time()
                    ctrl(x)
                    ctrl(x)
                    times[v, c].append((time.process_time() - start) / 2 * 1e3)
    for c in old:
        o, n = statistics.median(times["old", c]), statistics.median(times["new", c])
        rows.append([case, str(K), c, f"{o:.1f}", f"{n:.1f}", f"{n / o:.2f}", f"{diff[c]:.1e}"])
    return rows


def main(argv: list[str] | None = None) -> list[list[str]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--old", required=True, help="a directory holding the other checkout's torch_mppi_cbf package")
    p.add_argument("--samples", default="100,1000")
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--rounds", type=int, default=9)
    a = p.parse_args(argv)
    try:
        samples = [int(s) for s in a.samples.split(",")]
    except ValueError:
        p.error(f"--samples: expected comma-separated ints, got {a.samples!r}")
    cases = a.cases.split(",")
    if any(c not in CASES for c in cases):
        p.error(f"--cases: expected a comma-separated subset of {CASES}, got {a.cases!r}")
    if a.rounds < 1 or min(samples) < 1:
        p.error("--rounds and --samples: positive ints")
    load_old(a.old)
    from torch_mppi_cbf.experiments.tables import markdown_table

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rows = [row for K in samples for case in cases for row in compare(case, K, a.rounds)]
    finally:
        torch.set_num_threads(threads)
    print(markdown_table(["case", "K", "controller", "old (ms)", "new (ms)", "new / old", "largest action difference"], rows))
    print(f"\nmedian of {a.rounds} alternating rounds of 2 calls each, process CPU time, one thread; T = 20, float32")
    return rows


if __name__ == "__main__":
    main()
