#!/usr/bin/env python
"""What a gradient costs: one MPPI-CBF call with and without the derivative of its action w.r.t. ``alpha`` and ``c``.

Tuning the gains by gradient (``docs/tuning.md``) differentiates every safe-distribution program of the rollout;
the native solver's stages then serve what they can differentiate (the collapsed-row stage, the scale-only
stage with its full Newton budget) and send the rest to the interior point's implicit derivative. This script
times, per robot, a call under ``torch.no_grad()`` and a call followed by ``backward()`` of the action's sum
(the gradient reaches ``log_alpha`` and ``log_c``), side by side in alternating rounds.

Cases: the unicycle in the 20-circle cluttered field (``cluttered_field(3)``, the paper's CBF condition), the
double integrator and the dynamic unicycle there, with ``condition="hocbf"`` and the limits ``|u_i| <= 2`` as
rows (``limits="rows"``), started at 0.5 m/s towards the field; MPPI-CBF at its defaults otherwise, ``K``
samples, ``T = 20``, float32, one state, one torch thread.

Usage: ``python scripts/bench_grad.py [--samples 100] [--rounds 5] [--no-write] [--quick]`` (``--quick``: K = 8,
T = 4, one round, for the tests; never writes).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from torch_mppi_cbf import MPPICBF, DoubleIntegrator2D, DynamicUnicycle, GoalCost, Unicycle
from torch_mppi_cbf.experiments.fields import cluttered_field
from torch_mppi_cbf.experiments.tables import benchmark_section, machine_line, markdown_table, publish

START, END = "<!-- bench_grad:start -->", "<!-- bench_grad:end -->"


def cases(K: int, T: int):
    """``(case, ctrl, x)``: MPPI-CBF on each robot (module docstring)."""
    field = cluttered_field(3)
    bar, cost = field.barrier(), GoalCost(field.goal)
    limits = {"condition": "hocbf", "u_min": -2.0, "u_max": 2.0, "limits": "rows"}
    x_uni = torch.tensor([*field.start[:2], field.start[2]])
    x_di = torch.tensor([*field.start[:2], 0.5, 0.0])  # moving at 0.5 m/s along x
    x_du = torch.tensor([*field.start[:2], 0.0, 0.5])  # heading 0, speed 0.5 m/s
    for case, dyn, x, kw in (("unicycle", Unicycle(), x_uni, {}),
                             ("double integrator, hocbf, limit rows", DoubleIntegrator2D(), x_di, limits),
                             ("dynamic unicycle, hocbf, limit rows", DynamicUnicycle(), x_du, limits)):  # fmt: skip
        yield case, MPPICBF(dyn, cost, bar, num_samples=K, horizon=T, seed=0, **kw), x


def call(ctrl, x, grad: bool) -> float:
    """Seconds of one call (with ``grad``: and the backward of the action's sum)."""
    start = time.perf_counter()
    if grad:
        u = ctrl(x)
        ctrl.zero_grad()
        u.sum().backward()
        if not all(bool(torch.isfinite(p.grad).all()) for p in (ctrl.log_alpha, ctrl.log_c)):
            raise RuntimeError("bench_grad: a non-finite gradient")
    else:
        with torch.no_grad():
            ctrl(x)
    return time.perf_counter() - start


def measure(K: int, T: int, rounds: int) -> dict:
    built = list(cases(K, T))
    times = {(case, g): [] for case, _, _ in built for g in (False, True)}
    for case, ctrl, x in built:  # warm-up
        call(ctrl, x, False)
        call(ctrl, x, True)
    for _ in range(rounds):  # alternating: every case and mode once per round
        for case, ctrl, x in built:
            for g in (False, True):
                times[case, g].append(call(ctrl, x, g))
    return {key: 1e3 * statistics.median(v) for key, v in times.items()}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--no-write", action="store_true", help="print only, do not update BENCHMARKS.md")
    p.add_argument("--quick", action="store_true", help="a tiny run (tests); never writes")
    a = p.parse_args(argv)
    for flag, value in (("samples", a.samples), ("horizon", a.horizon), ("rounds", a.rounds)):
        if value < 1:
            raise SystemExit(f"--{flag}: expected a positive int, got {value}")
    if a.quick:
        a.samples, a.horizon, a.rounds = 8, 4, 1
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    start = time.perf_counter()
    try:
        ms = measure(a.samples, a.horizon, a.rounds)
    finally:
        torch.set_num_threads(threads)
    rows = [[case, f"{ms[case, False]:.0f}", f"{ms[case, True]:.0f}", f"{ms[case, True] / ms[case, False]:.1f}"]
            for case in dict.fromkeys(c for c, _ in ms)]  # fmt: skip
    text = benchmark_section(
        "What a gradient costs (MPPI-CBF, tuning)",
        markdown_table(["case", "ms per call, no gradient", "ms per call + backward", "ratio"], rows),
        f"One MPPI-CBF call (defaults, K = {a.samples}, T = {a.horizon}, float32, one state) under `torch.no_grad()` "
        f"and one followed by `backward()` of the action's sum (to `log_alpha`, `log_c`); median of {a.rounds} "
        f"alternating rounds, one thread. {machine_line((time.perf_counter() - start) / 60)}",
        "bench_grad.py", argv)  # fmt: skip
    publish(text, START, END, write=not a.no_write and not a.quick)
    return ms


if __name__ == "__main__":
    main()
