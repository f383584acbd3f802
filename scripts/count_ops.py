#!/usr/bin/env python
"""Eager tensor operations per horizon step of MPPI and MPPI-CBF, by part, beside their time per control call.

In eager mode on a CPU each tensor operation costs a few microseconds of dispatch whatever its size, so at the
controllers' sizes the number of operations per horizon step, not the arithmetic, sets the time (BENCHMARKS.md,
"Intra-op threads: single operations"). This script counts them with a ``TorchDispatchMode`` (every operation
that reaches a kernel, under ``torch.no_grad()``), attributed to the part of the step that issued it:

* ``solve``: the safe-distribution programs (:meth:`~torch_mppi_cbf.SafeDistributionLayer.solve_prepared`, all
  its calls in the step: with ``objective="floor"`` also the paper's program where the floor does not fit);
* ``rows``: the CBF condition's rows (:meth:`~torch_mppi_cbf.controllers.rows.ConstraintRows.rows`);
* ``status``: the programs' statuses; ``floor``: the floor's margin; ``void``: the void rows' guard;
* ``rest``: everything else of the call (sampling, the model's step, the costs, the update law), per step.

Cases: the unicycle in the 20-circle cluttered field (``cluttered_field(3)``, the paper's CBF condition), and the
double integrator and the dynamic unicycle there, at rest, with ``condition="hocbf"`` and the limits
``|u_i| <= 2`` (MPPI-CBF: as rows, ``limits="rows"``; FilteredMPPI and MPPI: the actuator's saturation);
``K`` samples, ``T = 20``, float32, one state (the field's start). Times: one thread, the median over
``--rounds`` alternating rounds of the mean of ``--calls`` calls after two warm-up calls.

Usage: ``python scripts/count_ops.py [--samples 100,1000] [--rounds 5] [--calls 3] [--no-write] [--quick]``
(``--quick``: K = 16, T = 4, one round of one call, for the tests; never writes).
"""

from __future__ import annotations

import argparse
import functools
import importlib
import inspect
import statistics
import time

import torch

import torch_mppi_cbf
import torch_mppi_cbf.controllers.mppi_cbf as mppi_cbf
from torch_mppi_cbf import MPPICBF
from torch_mppi_cbf.controllers.rows import ConstraintRows
from torch_mppi_cbf.experiments.op_count import OperationCounter
from torch_mppi_cbf.experiments.tables import benchmark_section, machine_line, markdown_table, publish
from torch_mppi_cbf.solver.safe_distribution import SafeDistributionLayer

START, END = "<!-- count_ops:start -->", "<!-- count_ops:end -->"
PARTS = ("solve", "rows", "status", "floor", "void", "rest")
CONTROLLERS = (("MPPI", "MPPI", {}), ("FilteredMPPI", "FilteredMPPI", {}), ("MPPI-CBF", "MPPICBF", {}),
               ("MPPI-CBF, paper", "MPPICBF", {"objective": "paper"}))  # (label, class name in the package, options)


def _labelled(counter: OperationCounter):
    """Wrap the parts' functions so that ``counter`` attributes their operations (undone on exit)."""
    targets = [(SafeDistributionLayer, "solve_prepared", "solve"), (ConstraintRows, "rows", "rows"),
               (SafeDistributionLayer, "status", "status"), (MPPICBF, "floor_margin", "floor"),
               (mppi_cbf, "void_rows", "void")]  # fmt: skip
    saved = []
    for owner, name, part in targets:
        raw = inspect.getattr_static(owner, name)
        fn = getattr(owner, name)

        def wrap(*a, _fn=fn, _part=part, **k):
            with counter.label(_part):
                return _fn(*a, **k)

        wrap = functools.wraps(fn)(wrap)
        setattr(owner, name, staticmethod(wrap) if isinstance(raw, staticmethod) else wrap)
        saved.append((owner, name, raw))
    return saved


def count(ctrl, x, horizon: int) -> dict:
    """Operations per horizon step of one call, by part (:data:`PARTS`) and ``total``."""
    counter = OperationCounter("rest")
    saved = _labelled(counter)
    try:
        with torch.no_grad(), counter:
            ctrl(x)
    finally:
        for owner, name, raw in saved:
            setattr(owner, name, raw)
    out = {p: counter.counts[p] / horizon for p in PARTS}
    out["total"] = counter.total / horizon
    return out


def cases(K: int, T: int, package=None):
    """``(case, controller, ctrl, x)`` of the benchmark; ``package``: the ``torch_mppi_cbf`` module to build them
    from (default this one; ``scripts/ab_checkout.py`` passes another checkout's)."""
    P = torch_mppi_cbf if package is None else package
    field = importlib.import_module(P.__name__ + ".experiments.fields").cluttered_field(3)
    bar, cost = field.barrier(), P.GoalCost(field.goal)
    x_uni = torch.tensor([*field.start[:2], field.start[2]])
    x_acc = torch.tensor([*field.start[:2], 0.0, 0.0])  # at rest (the dynamic unicycle heading 0)
    limits = {"condition": "hocbf", "u_min": -2.0, "u_max": 2.0, "limits": "rows"}
    for case, dyn, x, kw in (("unicycle", P.Unicycle(), x_uni, {}),
                             ("double integrator, hocbf, limit rows", P.DoubleIntegrator2D(), x_acc, limits),
                             ("dynamic unicycle, hocbf, limit rows", P.DynamicUnicycle(), x_acc, limits)):  # fmt: skip
        for label, name, extra in CONTROLLERS:
            cls = getattr(P, name)
            opts = dict(num_samples=K, horizon=T, seed=0, **extra)
            if name == "MPPI":
                opts.update({k: v for k, v in kw.items() if k in ("u_min", "u_max")})
            elif name == "FilteredMPPI":
                opts.update({k: v for k, v in kw.items() if k != "limits"})
            else:
                opts.update(kw)
            yield case, label, cls(dyn, cost, bar, **opts), x


def time_call(ctrl, x, calls: int) -> float:
    with torch.no_grad():
        start = time.perf_counter()
        for _ in range(calls):
            ctrl(x)
        return (time.perf_counter() - start) / calls


def measure(samples, T: int, rounds: int, calls: int) -> dict:
    results = {}
    for K in samples:
        built = list(cases(K, T))
        for case, label, ctrl, x in built:
            with torch.no_grad():
                for _ in range(2):
                    ctrl(x)
            results[case, label, K] = {"ops": count(ctrl, x, T), "times": []}
        for _ in range(rounds):  # alternating: every controller once per round
            for case, label, ctrl, x in built:
                results[case, label, K]["times"].append(time_call(ctrl, x, calls))
    for r in results.values():
        r["ms"] = 1e3 * statistics.median(r["times"])
    return results


def table(results: dict) -> str:
    rows = []
    for (case, label, K), r in results.items():
        base = results[case, "MPPI", K]["ms"]
        ops = r["ops"]
        rows.append([case, label, str(K), f"{ops['total']:.0f}", *(f"{ops[p]:.0f}" for p in PARTS), f"{r['ms']:.1f}",
                     f"{r['ms'] / base:.1f}"])  # fmt: skip
    head = ["case", "controller", "K", "ops per step", *(f"{p}" for p in PARTS), "ms per call", "/ MPPI"]
    return markdown_table(head, rows)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", default="100,1000", help="comma-separated K")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--calls", type=int, default=3)
    p.add_argument("--no-write", action="store_true", help="print only, do not update BENCHMARKS.md")
    p.add_argument("--quick", action="store_true", help="a tiny run (tests); never writes")
    a = p.parse_args(argv)
    try:
        samples = tuple(int(s) for s in a.samples.split(","))
    except ValueError:
        raise SystemExit(f"--samples: expected comma-separated ints, got {a.samples!r}") from None
    for flag, value in (("horizon", a.horizon), ("rounds", a.rounds), ("calls", a.calls), ("samples", min(samples))):
        if value < 1:
            raise SystemExit(f"--{flag}: expected positive ints, got {value}")
    if a.quick:
        samples, a.horizon, a.rounds, a.calls = (16,), 4, 1, 1
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    start = time.perf_counter()
    try:
        results = measure(samples, a.horizon, a.rounds, a.calls)
    finally:
        torch.set_num_threads(threads)
    text = benchmark_section(
        "Tensor operations per horizon step", table(results),
        f"Operations that reach a kernel (a `TorchDispatchMode`, under `torch.no_grad()`) per horizon step of one call, "
        f"by the part that issued them (module docstring of the script); T = {a.horizon}, float32, one state; "
        f"`ms per call`: one thread, median over {a.rounds} alternating rounds of the mean of {a.calls} calls; "
        f"`/ MPPI`: against MPPI in the same case and run. {machine_line((time.perf_counter() - start) / 60)}",
        "count_ops.py", argv)  # fmt: skip
    publish(text, START, END, write=not a.no_write and not a.quick)
    return results


if __name__ == "__main__":
    main()
