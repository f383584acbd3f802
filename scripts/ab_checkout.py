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

With ``--solver``, the native solver instead of the controllers: ``--samples`` programs (default 1000) of the
pools ``scripts/bench_solver.py`` measures (``unicycle``: ``tools/instance_suite.py: controller_mix``, J = 20;
``double`` and ``dynamic``: ``model_pool`` of the double integrator and the dynamic unicycle with limit rows,
as ``--suite models``; ``general-mM-JJ``, e.g. ``general-m3-J5``: ``random_instances`` of ``--suite general``, seed 0;
``--quick``: smaller pools, for the tests), float64, ``rho = 1e4``; the largest difference of mean, scale and
slack is printed beside the times.

Usage: ``python scripts/ab_checkout.py --old DIR [--samples 100,1000] [--cases unicycle,double,dynamic,...]
[--rounds 9] [--solver [--quick]]``. Prints only (a comparison of two checkouts belongs in the note that reports
it).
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


SOLVER_POOLS = {"double": "double-integrator", "dynamic": "dynamic-unicycle"}


def _general(case: str) -> tuple[int, int] | None:
    """``(m, J)`` of a ``general-mM-JJ`` pool name, else None."""
    match = re.fullmatch(r"general-m([1-9])-J([1-9][0-9]*)", case)
    return None if match is None else (int(match.group(1)), int(match.group(2)))


def solver_batch(case: str, B: int, quick: bool):
    """``B`` programs (float64) of ``case``'s pool: the first ``B`` of a seed-0 permutation (``scripts/bench_solver.py``
    draws its B = 40 batch so, then its B = 1000 batch from the same generator: another draw of the same pool)."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tools"))
    from instance_suite import controller_mix, model_pool

    if case == "unicycle":
        return controller_mix(20, "gaussian", B=B)
    general = _general(case)
    if general is not None:
        from instance_suite import random_instances

        m, J = general
        return random_instances(B, J, m, seed=0, form="gaussian")
    pool = model_pool(SOLVER_POOLS[case], 20, **(dict(fields=1, envs=4, steps=2) if quick else dict(fields=4, envs=8, steps=6)))
    g = torch.Generator().manual_seed(0)
    return pool.select(torch.randperm(len(pool), generator=g)[: min(B, len(pool))])


def compare_solver(case: str, B: int, rounds: int, quick: bool) -> list[list[str]]:
    """The native solver of both checkouts on ``B`` programs of ``case`` (``--solver``)."""
    batch = solver_batch(case, B, quick)
    J, m = batch.A.shape[1:]
    solvers = {v: importlib.import_module(pkg + ".solver.native").NativeSafeDistribution(m, J, form="gaussian", slack_penalty=1e4)
               for v, pkg in (("old", ALIAS), ("new", "torch_mppi_cbf"))}  # fmt: skip
    times = {"old": [], "new": []}
    with torch.no_grad():
        out = {v: s(*batch.args) for v, s in solvers.items()}
        diff = max(float((x - y).abs().max()) for x, y in zip(out["old"][:3], out["new"][:3]))
        for r in range(rounds):
            for v in ("old", "new") if r % 2 == 0 else ("new", "old"):
                start = time.process_time()
                solvers[v](*batch.args)
                times[v].append((time.process_time() - start) * 1e3)
    o, n = statistics.median(times["old"]), statistics.median(times["new"])
    return [[case, str(len(batch)), "native solver", f"{o:.1f}", f"{n:.1f}", f"{n / o:.2f}", f"{diff:.1e}"]]


def main(argv: list[str] | None = None) -> list[list[str]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--old", required=True, help="a directory holding the other checkout's torch_mppi_cbf package")
    p.add_argument("--samples", default=None, help="comma-separated K (controllers; default 100,1000) or B (--solver; default 1000)")
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--solver", action="store_true", help="the native solver on the pools of bench_solver.py instead of the controllers")
    p.add_argument("--quick", action="store_true", help="with --solver: smaller pools (for the tests)")
    a = p.parse_args(argv)
    if a.quick and not a.solver:
        p.error("--quick: only with --solver")
    if a.samples is None:
        a.samples = "1000" if a.solver else "100,1000"
    try:
        samples = [int(s) for s in a.samples.split(",")]
    except ValueError:
        p.error(f"--samples: expected comma-separated ints, got {a.samples!r}")
    cases = a.cases.split(",")
    if any(c not in CASES and (not a.solver or _general(c) is None) for c in cases):
        p.error(f"--cases: expected a comma-separated subset of {CASES} (with --solver also general-mM-JJ), got {a.cases!r}")
    if a.rounds < 1 or min(samples) < 1:
        p.error("--rounds and --samples: positive ints")
    load_old(a.old)
    from torch_mppi_cbf.experiments.tables import markdown_table

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        if a.solver:
            rows = [row for B in samples for case in cases for row in compare_solver(case, B, a.rounds, a.quick)]
        else:
            rows = [row for K in samples for case in cases for row in compare(case, K, a.rounds)]
    finally:
        torch.set_num_threads(threads)
    if a.solver:
        print(markdown_table(["pool", "B", "", "old (ms)", "new (ms)", "new / old", "largest difference"], rows))
        print(f"\nmedian of {a.rounds} alternating calls, process CPU time, one thread; float64, rho = 1e4")
        return rows
    print(markdown_table(["case", "K", "controller", "old (ms)", "new (ms)", "new / old", "largest action difference"], rows))
    print(f"\nmedian of {a.rounds} alternating rounds of 2 calls each, process CPU time, one thread; T = 20, float32")
    return rows


if __name__ == "__main__":
    main()
