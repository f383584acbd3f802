#!/usr/bin/env python
"""The rows' memory layout: one tensor operation's time on ``(K, J, m)`` rows, last dimension innermost or outermost.

The constraint rows ``A (..., J, m)`` of the controllers are built in the layout of :mod:`torch_mppi_cbf.layout`
(``m`` columns stacked on a new first dimension and moved last: a view whose last dimension is the outermost
in memory). This script times, for the controllers' sizes (``K`` samples, ``J`` rows, ``m`` controls, float32,
one thread), the operations the rows go through in both layouts: building them from ``m`` columns, a broadcast
of a ``(K, J, 1)`` factor, a product with a vector, sums, maxima and norms over the last dimension, and the
reductions :func:`torch_mppi_cbf.layout.row_norm` uses in place of ``torch.linalg.vector_norm``. Each cell is
the median over ``--rounds`` rounds of the mean of ``--calls`` calls (process CPU time).

A second table (its own section, ``bench_layout:bookkeeping``) times the bookkeeping over one column ``(K, J)``
that the native solver's closed forms do per row: a multiply, a comparison, a ``where``, a ``masked_fill``,
reductions over the ``J`` rows, and the bound ``lo = max_j b_j / k_j`` over the rows with ``k_j > 0`` in the
masked form and in the float-arithmetic form of :mod:`torch_mppi_cbf.solver.native_separable` ("One channel").

Usage: ``python scripts/bench_layout.py [--samples 1000] [--rows 20] [--controls 2] [--rounds 7] [--calls 200]
[--no-write] [--quick]`` (``--quick``: K = 16, J = 4, 3 calls, for the tests; never writes).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from torch_mppi_cbf.experiments.tables import benchmark_section, machine_line, markdown_table, publish
from torch_mppi_cbf.layout import from_columns, row_norm

START, END = "<!-- bench_layout:start -->", "<!-- bench_layout:end -->"
BOOK = ("<!-- bench_layout:bookkeeping:start -->", "<!-- bench_layout:bookkeeping:end -->")


def operations(K: int, J: int, m: int):
    """``(name, build(layout) -> zero-argument callable)``: each operation on rows of that layout."""
    gen = torch.Generator().manual_seed(0)
    cols = [torch.randn(K, J, generator=gen) for _ in range(m)]
    v, w, f = torch.randn(m, generator=gen), torch.randn(K, m, generator=gen), torch.randn(K, J, 1, generator=gen)
    mask = torch.rand(K, J, generator=gen) > 0.5

    def rows(layout):
        return torch.stack(cols, -1) if layout == "innermost" else from_columns(cols)

    return [
        ("build from m columns", lambda lay: (lambda: torch.stack(cols, -1)) if lay == "innermost" else (lambda: from_columns(cols))),
        ("broadcast product A * f, f (K, J, 1)", lambda lay: (lambda A=rows(lay): A * f)),
        ("where over rows, mask (K, J, 1)", lambda lay: (lambda A=rows(lay): torch.where(mask.unsqueeze(-1), 0.0, A))),
        ("A @ v, v (m,)", lambda lay: (lambda A=rows(lay): A @ v)),
        ("A @ w, w (K, m, 1)", lambda lay: (lambda A=rows(lay): A @ w.unsqueeze(-1))),
        ("A.sum(-1)", lambda lay: (lambda A=rows(lay): A.sum(-1))),
        ("A.abs().amax(-1)", lambda lay: (lambda A=rows(lay): A.abs().amax(-1))),
        ("torch.linalg.vector_norm(A, dim=-1)", lambda lay: (lambda A=rows(lay): torch.linalg.vector_norm(A, dim=-1))),
        ("row_norm(A) (squares summed, rooted)", lambda lay: (lambda A=rows(lay): row_norm(A))),
        ("A[..., 0] + A[..., 1] (two columns)", lambda lay: (lambda A=rows(lay): A[..., 0] + A[..., 1])),
    ]


def bookkeeping(K: int, J: int):
    """``(name, zero-argument callable)``: the per-row bookkeeping of the closed forms on one ``(K, J)`` column
    (module docstring)."""
    gen = torch.Generator().manual_seed(1)
    k, b = torch.randn(K, J, generator=gen), torch.randn(K, J, generator=gen)
    beta, ones = b / k, torch.ones(J)

    def lo_float():
        kp = k.clamp_min(0.0) + 0.0
        sp = kp.sign()
        return (torch.addcmul(sp - 1.0, b, sp) / kp).max(-1).values

    return [
        ("b * k (multiply)", lambda: b * k),
        ("k > 0 (comparison, bool)", lambda: k > 0),
        ("k.clamp_min(0) + 0, sign (the float mask)", lambda: (k.clamp_min(0.0) + 0.0).sign()),
        ("torch.where(k > 0, beta, -inf)", lambda: torch.where(k > 0, beta, -torch.inf)),
        ("beta.masked_fill(k <= 0, -inf)", lambda: beta.masked_fill(k <= 0, -torch.inf)),
        ("beta.amax(-1) (over the rows)", lambda: beta.amax(-1)),
        ("beta.max(-1).values", lambda: beta.max(-1).values),
        ("beta.sum(-1)", lambda: beta.sum(-1)),
        ("beta @ ones(J)", lambda: beta @ ones),
        ("lo, masked: where(k > 0, b / k, -inf).amax(-1)", lambda: torch.where(k > 0, b / k, -torch.inf).amax(-1)),
        ("lo, float: (b s + s - 1) / k+, max over rows", lo_float),
    ]


def _time(fn, rounds: int, calls: int) -> float:
    fn()
    per = []
    for _ in range(rounds):
        start = time.process_time()
        for _ in range(calls):
            fn()
        per.append((time.process_time() - start) / calls * 1e6)
    return statistics.median(per)


def measure_bookkeeping(K: int, J: int, rounds: int, calls: int) -> list[list[str]]:
    """``[name, us]`` per :func:`bookkeeping` operation."""
    return [[name, f"{_time(fn, rounds, calls):.1f}"] for name, fn in bookkeeping(K, J)]


def measure(K: int, J: int, m: int, rounds: int, calls: int) -> list[list[str]]:
    out = []
    for name, make in operations(K, J, m):
        times = {}
        for layout in ("innermost", "outermost"):
            times[layout] = _time(make(layout), rounds, calls)
        out.append([name, f"{times['innermost']:.1f}", f"{times['outermost']:.1f}", f"{times['innermost'] / times['outermost']:.2g}"])
    return out


def main(argv: list[str] | None = None) -> list[list[str]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--rows", type=int, default=20)
    p.add_argument("--controls", type=int, default=2)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--calls", type=int, default=200)
    p.add_argument("--no-write", action="store_true", help="print only, do not update BENCHMARKS.md")
    p.add_argument("--quick", action="store_true", help="a tiny run (tests); never writes")
    a = p.parse_args(argv)
    for flag in ("samples", "rows", "controls", "rounds", "calls"):
        if getattr(a, flag) < 1:
            p.error(f"--{flag}: expected a positive int, got {getattr(a, flag)}")
    if a.controls < 2:
        p.error("--controls: at least 2 (the two-column row)")
    if a.quick:
        a.samples, a.rows, a.rounds, a.calls = 16, 4, 1, 3
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    start = time.perf_counter()
    try:
        rows = measure(a.samples, a.rows, a.controls, a.rounds, a.calls)
        book = measure_bookkeeping(a.samples, a.rows, a.rounds, a.calls)
    finally:
        torch.set_num_threads(threads)
    table = markdown_table(["operation", "last dimension innermost (us)", "outermost: the rows' layout (us)", "ratio"], rows)
    caption = (f"One operation on rows `A ({a.samples}, {a.rows}, {a.controls})`, float32, one thread, process CPU time: the median "
               f"of {a.rounds} rounds of the mean of {a.calls} calls; `innermost`: `torch.stack(columns, -1)` (contiguous), "
               f"`outermost`: `torch_mppi_cbf.layout.from_columns` (module docstring of the script). "
               + machine_line((time.perf_counter() - start) / 60))  # fmt: skip
    text = benchmark_section("The rows' memory layout", table, caption, "bench_layout.py", argv)
    publish(text, START, END, write=not a.no_write and not a.quick)
    caption = (f"One operation on a column `({a.samples}, {a.rows})` of the rows (`k`: a row's entry on its axis, `b`: its "
               f"bound, `beta = b / k`), float32, one thread, process CPU time: the median of {a.rounds} rounds of the mean "
               f"of {a.calls} calls (module docstring of the script). "
               + machine_line((time.perf_counter() - start) / 60))  # fmt: skip
    text = benchmark_section("The rows' bookkeeping: masks against float arithmetic", markdown_table(["operation", "us"], book),
                             caption, "bench_layout.py", argv)  # fmt: skip
    publish(text, *BOOK, write=not a.no_write and not a.quick)
    return rows, book


if __name__ == "__main__":
    main()
