#!/usr/bin/env python
"""The native interior point's tensor operations per iteration, its iterations and its time, on the programs it serves.

The interior point (:mod:`torch_mppi_cbf.solver.native_interior_point`) is the native solver's last stage: the
programs no closed form certifies. In eager mode its time is its number of tensor operations (a few microseconds
of dispatch each) times its iterations, plus the arithmetic of the batched ``(B, M, n)`` products where the batch
is large. For each family this script draws ``B`` random general programs (``tools/instance_suite.py:
random_instances``, as ``bench_solver.py --suite general``), keeps those the solver routes to the interior point
(``NativeSafeDistribution.stage_of``) and reports, on them:

* ``ops / iteration``: the operations that reach a kernel (a ``TorchDispatchMode``) in one iteration of
  :func:`~torch_mppi_cbf.solver.native_interior_point.ipm_solve` (the difference between budgets of two and one
  iterations, fixed shapes);
* ``iterations``: the iterations the early-exit driver runs (``check_every=4``, as the solver's compact mode),
  and the mean share of the instances still in the batch per iteration (finished ones leave it);
* ``polish ops``: the operations of the Newton polish after it;
* ``ms``: :func:`~torch_mppi_cbf.solver.native_interior_point.interior_point` on those instances, float64, one
  thread, the median of ``--repeats`` calls after one warm-up.

Usage: ``python scripts/count_ip.py [--batch 1000] [--repeats 3] [--no-write] [--quick]`` (``--quick``: B = 60, two
families, one call, for the tests; never writes).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

from torch_mppi_cbf.experiments.op_count import OperationCounter
from torch_mppi_cbf.experiments.tables import benchmark_section, machine_line, markdown_table, publish
from torch_mppi_cbf.solver import native_interior_point as nip
from torch_mppi_cbf.solver.native import NativeSafeDistribution

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from instance_suite import random_instances  # noqa: E402

START, END = "<!-- count_ip:start -->", "<!-- count_ip:end -->"
FAMILIES = tuple((form, m, J) for form in ("gaussian", "paper") for m in (2, 3, 4) for J in (2, 3, 5, 8))
QUICK = (("gaussian", 3, 3), ("paper", 2, 5))


def _ops(fn) -> int:
    counter = OperationCounter()
    with counter:
        fn()
    return counter.total


def ip_instances(form: str, m: int, J: int, B: int):
    """The programs among ``B`` random ones that the solver routes to the interior point (float64)."""
    bt = random_instances(B, J, m, seed=0, contradict=0.1 if J >= 2 else 0.0, form=form)
    data = (bt.A, bt.b, bt.mu0, bt.P0, bt.c)
    stage = NativeSafeDistribution(m, J, form=form).stage_of(*data)
    keep = stage == NativeSafeDistribution.stage_index("interior point")
    return tuple(t[keep] for t in data)


def iterations(G, h, q, start, cones, settings) -> tuple[int, float]:
    """Iterations the early-exit driver runs and the mean share of the batch open per iteration (the NT
    scaling is computed once per iteration, on the instances still open)."""
    sizes = []
    raw = cones.nt_scaling

    def counted(s, z):
        sizes.append(s.shape[0])
        return raw(s, z)

    cones.nt_scaling = counted
    try:
        nip.ipm_solve(G, h, q, start, cones, settings)
    finally:
        del cones.nt_scaling
    return len(sizes), (sum(sizes) / (len(sizes) * G.shape[0]) if sizes else 0.0)


def measure(form: str, m: int, J: int, B: int, repeats: int) -> dict | None:
    data = ip_instances(form, m, J, B)
    n = data[0].shape[0]
    if n == 0:
        return None
    A, b, mu0, P0, c = data
    cones = nip._cones(m, J, form)
    zero = A.abs().amax(-1) == 0
    bv = torch.where(zero, -1.0, b)
    G, h, q = nip.build_problem(cones.lay, A, bv, mu0, P0, c, 1e4)
    start = nip.strictly_feasible_start(cones.lay, A, bv, mu0, P0, c, 1e4)
    base = nip.default_settings(torch.float64)

    def budget(k):
        return nip.IPMSettings(k, base.feastol, base.gaptol, base.converged_tol, 0)

    per_iter = _ops(lambda: nip.ipm_solve(G, h, q, start, cones, budget(2))) - _ops(
        lambda: nip.ipm_solve(G, h, q, start, cones, budget(1)))
    its, share = iterations(G, h, q, start, cones, nip.default_settings(torch.float64, 4))
    x, s, z, _ = nip.ipm_solve(G, h, q, start, cones, nip.default_settings(torch.float64, 4))
    polish = _ops(lambda: nip.polish(G, h, q, x, s, z, cones))

    def call():
        return nip.interior_point(*data, form=form, rho=1e4, check_every=4)

    cand = call()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return {"n": n, "per_iter": per_iter, "iters": its, "share": share, "polish": polish,
            "ms": 1e3 * statistics.median(times), "converged": int(cand.found.sum())}  # fmt: skip


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=1000, help="random programs per family")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-write", action="store_true", help="print only, do not update BENCHMARKS.md")
    p.add_argument("--quick", action="store_true", help="a tiny run (tests); never writes")
    a = p.parse_args(argv)
    for flag, value in (("batch", a.batch), ("repeats", a.repeats)):
        if value < 1:
            raise SystemExit(f"--{flag}: expected a positive int, got {value}")
    families = QUICK if a.quick else FAMILIES
    if a.quick:
        a.batch, a.repeats = 60, 1
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    results = {}
    try:
        with torch.no_grad():
            for fam in families:
                results[fam] = measure(*fam, a.batch, a.repeats)
    finally:
        torch.set_num_threads(threads)
    rows = [[form, str(m), str(J), str(r["n"]), str(r["per_iter"]), str(r["iters"]), f"{100 * r['share']:.0f} %",
             str(r["polish"]), f"{r['ms']:.0f}", f"{r['converged']}/{r['n']}"]
            for (form, m, J), r in results.items() if r is not None]  # fmt: skip
    head = ["form", "m", "J", "instances", "ops / iteration", "iterations", "open per iteration", "polish ops", "ms",
            "converged"]  # fmt: skip
    text = benchmark_section(
        "The interior point: operations per iteration, iterations", markdown_table(head, rows),
        f"Of {a.batch} random general programs per family (`tools/instance_suite.py: random_instances`, seed 0), the "
        f"`instances` the native solver routes to its interior point; float64, one thread, `ms`: the median of "
        f"{a.repeats} calls of `interior_point` on them (module docstring of the script). "
        f"{machine_line((time.perf_counter() - t0) / 60)}",
        "count_ip.py", argv)  # fmt: skip
    publish(text, START, END, write=not a.no_write and not a.quick)
    return results


if __name__ == "__main__":
    main()
