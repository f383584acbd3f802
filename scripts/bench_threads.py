#!/usr/bin/env python
"""Time per control call of MPPI, FilteredMPPI and MPPI-CBF under three thread settings, idle and under load.

The unicycle in a 20-circle cluttered field (:func:`~torch_mppi_cbf.experiments.fields.cluttered_field`, seed 0),
``K = 100`` and ``1000`` samples, ``T = 20``, float32, each controller called on the field's start state. Variants:

* ``1 thread``: ``torch.set_num_threads(1)`` by the caller, ``num_threads=None`` (what the scripts and the CLI do);
* ``default, None``: torch's default intra-op threads (``torch.get_num_threads()`` at start-up), ``num_threads=None``;
* ``default, option``: torch's default threads around the call, the controller's default ``num_threads=1``;
* ``option, after an op``: the same, each call right after an untimed multi-threaded torch operation of the caller
  (a 256 x 256 matrix product on the default threads, as the caller's own torch code would run), whose pool
  workers may still spin-wait when the call starts (GNU OpenMP's default wait policy; ``OMP_WAIT_POLICY=PASSIVE``
  in the environment makes them sleep: docs/controllers.md, "Threads").

Each load condition: ``idle`` (no load of the script's own; the machine's other users are not stopped) and
``loaded``: ``--load`` (default 2) busy Python processes (multiprocessing, each spinning on float arithmetic),
started before and stopped after that condition's timings. Per controller and ``K`` the variants alternate,
``--rounds`` rounds of ``--calls`` timed calls each (after 2 warm-up calls); reported: the median over rounds of
the mean time per call, and the ratios to ``1 thread`` in the same condition. Also timed: a pair of
``torch.set_num_threads`` calls (what the option adds per call).

Usage: ``python scripts/bench_threads.py [--rounds 5] [--calls 3] [--load 2] [--no-write] [--quick]``
(``--quick``: K = 20, T = 5, one round of one call, for the tests; never writes).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import shlex
import statistics
import sys
import time

import torch

from torch_mppi_cbf.experiments.fields import cluttered_field
from torch_mppi_cbf.experiments.tables import markdown_table, write_section
from torch_mppi_cbf.sim.runner import build_controller

START, END = "<!-- bench_threads:start -->", "<!-- bench_threads:end -->"
CONTROLLERS = (("MPPI", "mppi"), ("FilteredMPPI", "filtered"), ("MPPICBF", "mppi-cbf"))
VARIANTS = ("1 thread", "default, None", "default, option", "option, after an op")


def _spin(stop) -> None:  # a load process: float arithmetic until told to stop
    x = 1.0
    while not stop.is_set():
        for _ in range(100_000):
            x = x * 1.000001 + 1e-9


class Load:
    """``count`` busy processes while the block runs (``count = 0``: none)."""

    def __init__(self, count: int) -> None:
        self.count = count

    def __enter__(self) -> "Load":
        ctx = multiprocessing.get_context("fork")
        self.stop = ctx.Event()
        self.procs = [ctx.Process(target=_spin, args=(self.stop,), daemon=True) for _ in range(self.count)]
        for p in self.procs:
            p.start()
        time.sleep(0.2 if self.count else 0.0)
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        for p in self.procs:
            p.join(5)
            if p.is_alive():
                p.terminate()
                p.join()


def set_threads_pair_us(default: int, reps: int = 20000) -> float:
    """Microseconds of ``torch.set_num_threads(1); torch.set_num_threads(default)`` (median of 5 batches)."""
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(reps):
            torch.set_num_threads(1)
            torch.set_num_threads(default)
        times.append((time.perf_counter() - t0) / reps * 1e6)
    return statistics.median(times)


_CALLER_OP = torch.randn(256, 256)


def time_calls(ctrl, x, threads: int, calls: int, after_op: bool = False) -> float:
    """Mean seconds per call of ``ctrl(x)`` with ``threads`` intra-op threads set by the caller; ``after_op``: each
    call right after an untimed matrix product of the caller on those threads."""
    torch.set_num_threads(threads)
    total = 0.0
    for _ in range(calls):
        if after_op:
            _CALLER_OP @ _CALLER_OP
        t0 = time.perf_counter()
        ctrl(x)
        total += time.perf_counter() - t0
    return total / calls


def measure(samples, horizon: int, rounds: int, calls: int, default: int) -> dict:
    """``{(controller, K, variant): median seconds per call}`` in the current load condition."""
    sc = cluttered_field(0)
    x = torch.tensor(sc.start, dtype=torch.float32)
    out = {}
    for label, name in CONTROLLERS:
        for K in samples:
            ctrls = {v: build_controller(name, sc, samples=K, horizon=horizon, seed=0,
                                         num_threads=None if v in ("1 thread", "default, None") else 1) for v in VARIANTS}
            threads = {v: 1 if v == "1 thread" else default for v in VARIANTS}
            for v in VARIANTS:  # warm-up
                time_calls(ctrls[v], x, threads[v], 2)
            times = {v: [] for v in VARIANTS}
            for r in range(rounds):
                order = VARIANTS if r % 2 == 0 else VARIANTS[::-1]
                for v in order:
                    times[v].append(time_calls(ctrls[v], x, threads[v], calls, after_op=v == "option, after an op"))
            for v in VARIANTS:
                out[label, K, v] = statistics.median(times[v])
    torch.set_num_threads(default)
    return out


def single_ops(K: int = 1000, T: int = 20, J: int = 20) -> dict:
    """``{name: (function, description)}``: single operations at the sizes of a ``K``-sample, ``T``-step call
    with ``J`` barrier rows (``m = 2`` controls, ``n = 3`` states)."""
    g = torch.Generator().manual_seed(0)
    eps = torch.randn(1, T, K, 2, generator=g)
    L = torch.tensor([[1.0, 0.0], [0.3, 0.9]])
    kj = torch.randn(K, J, generator=g)
    kjm = torch.randn(K, J, 2, generator=g)
    w = torch.softmax(torch.randn(1, K, generator=g), -1)
    du = torch.randn(1, K, T * 2, generator=g)
    spd = torch.eye(2) + 0.1 * kjm[:, 0, :, None] * kjm[:, 0, None, :]  # (K, m, m) positive definite
    idx = torch.randint(0, J, (K, 4), generator=g)
    rows = torch.randn(K * T, J, generator=g)
    return {
        "randn (1, T, K, m)": (lambda: torch.randn(1, T, K, 2, generator=g), f"{T * K * 2} entries"),
        "F.linear(eps, L)": (lambda: torch.nn.functional.linear(eps, L), f"{T * K * 2} entries"),
        "add (K, J)": (lambda: kj + kj, f"{K * J} entries"),
        "add (K, J, m)": (lambda: kjm + kjm, f"{K * J * 2} entries"),
        "where (K T, J)": (lambda: torch.where(rows > 0, rows, 0.0), f"{K * T * J} entries"),
        "sum over m of (K, J, m)": (lambda: kjm.sum(-1), f"{K * J * 2} entries"),
        "amin over J of (K T, J)": (lambda: rows.amin(-1), f"{K * T * J} entries"),
        "softmax over K": (lambda: torch.softmax(w, -1), f"{K} entries"),
        "w @ du (bmm)": (lambda: w[:, None, :] @ du, f"(1, 1, {K}) @ (1, {K}, {2 * T})"),
        "bmm (K, J, m) @ (K, m, m)": (lambda: kjm @ spd, f"{K} products"),
        "cholesky (K, m, m)": (lambda: torch.linalg.cholesky(spd), f"{K} factors"),
        "gather (K, 4) of (K, J)": (lambda: kj.gather(1, idx), f"{K * 4} entries"),
        "topk 4 of (K, J)": (lambda: kj.topk(4, -1), f"{K} rows"),
    }


def time_ops(ops: dict, threads: int, reps: int) -> dict:
    """``{name: median microseconds}`` of each op with ``threads`` intra-op threads (5 batches of ``reps``)."""
    torch.set_num_threads(threads)
    out = {}
    for name, (fn, _) in ops.items():
        fn()
        batches = []
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(reps):
                fn()
            batches.append((time.perf_counter() - t0) / reps * 1e6)
        out[name] = statistics.median(batches)
    return out


def ops_section(load: int, reps: int, default: int) -> str:
    """The single-op table: each op at 1 and ``default`` threads, idle and with ``load`` busy processes."""
    ops = single_ops()
    res = {}
    for cond, count in (("idle", 0), ("loaded", load)):
        with Load(count):
            runs = {1: [], default: []}
            for r in range(3):  # alternate the thread counts
                for n in ((1, default) if r % 2 == 0 else (default, 1)):
                    runs[n].append(time_ops(ops, n, reps))
            res[cond] = {n: {k: statistics.median(d[k] for d in v) for k in ops} for n, v in runs.items()}
    torch.set_num_threads(default)
    rows = []
    for name, (_, size) in ops.items():
        row = [name, size]
        for cond in ("idle", "loaded"):
            one, many = res[cond][1][name], res[cond][default][name]
            row += [f"{one:.1f}", f"{many:.1f}", f"{many / one:.2f}x"]
        rows.append(row)
    head = ["operation", "size"]
    for cond in ("idle", "loaded"):
        head += [f"{cond}: 1 thread (us)", f"{default} threads (us)", "ratio"]
    return markdown_table(head, rows)


def table(results: dict, samples) -> str:
    rows = []
    for label, _ in CONTROLLERS:
        for K in samples:
            row = [label, str(K)]
            for cond in ("idle", "loaded"):
                r = results[cond]
                one = r[label, K, "1 thread"]
                row += [f"{1e3 * one:.1f}", f"{1e3 * r[label, K, 'default, None']:.1f}",
                        f"{1e3 * r[label, K, 'default, option']:.1f}", f"{1e3 * r[label, K, 'option, after an op']:.1f}",
                        f"{r[label, K, 'default, None'] / one:.2f}x", f"{r[label, K, 'default, option'] / one:.2f}x",
                        f"{r[label, K, 'option, after an op'] / one:.2f}x"]
            rows.append(row)
    head = ["controller", "K"]
    for cond in ("idle", "loaded"):
        head += [f"{cond}: 1 thread (ms)", "default, None (ms)", "default, option (ms)", "option, after an op (ms)",
                 "None / 1 thread", "option / 1 thread", "after an op / 1 thread"]
    return markdown_table(head, rows)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--calls", type=int, default=3)
    p.add_argument("--load", type=int, default=2, help="busy processes of the loaded condition")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--no-write", action="store_true", help="print only, do not update BENCHMARKS.md")
    p.add_argument("--ops", action="store_true", help="time single operations instead (K = 1000, T = 20, J = 20)")
    p.add_argument("--quick", action="store_true", help="a tiny run (tests); never writes")
    a = p.parse_args(argv)
    for flag in ("rounds", "calls", "horizon"):
        if getattr(a, flag) < 1:
            raise SystemExit(f"--{flag}: expected a positive int, got {getattr(a, flag)}")
    if a.load < 0:
        raise SystemExit(f"--load: expected an int >= 0, got {a.load}")
    samples = (100, 1000)
    if a.quick:
        samples, a.horizon, a.rounds, a.calls = (20,), 5, 1, 1
    default = torch.get_num_threads()
    start = time.perf_counter()
    command = shlex.join(["python", "scripts/bench_threads.py", *(argv if argv is not None else sys.argv[1:])])
    if a.ops:
        text = "\n".join([
            ops_section(a.load, 20 if a.quick else 300, default), "",
            f"Single operations at the sizes of a K = 1000, T = 20 call with J = 20 rows (float32); median over 3 "
            f"alternating runs of the median of 5 batches of {20 if a.quick else 300} calls; `loaded`: {a.load} busy "
            f"Python processes started by the script. {(time.perf_counter() - start) / 60:.1f} min on "
            f"{platform.machine()}, {os.cpu_count()} cores shared with other users, torch {torch.__version__}.",
            "", f"Command: `{command}`"])
        print(text)
        if not a.no_write and not a.quick:
            write_section("BENCHMARKS.md", START.replace(":start", ":ops:start"), END.replace(":end", ":ops:end"),
                          "## Intra-op threads: single operations\n\n" + text)
        return {}
    pair = set_threads_pair_us(default, 200 if a.quick else 20000)
    results = {}
    loads = {}
    for cond, count in (("idle", 0), ("loaded", a.load)):
        with Load(count):
            results[cond] = measure(samples, a.horizon, a.rounds, a.calls, default)
            loads[cond] = os.getloadavg()[0]
    text = "\n".join([
        table(results, samples), "",
        f"Unicycle in the 20-circle cluttered field (seed 0), T = {a.horizon}, float32, one state; median over "
        f"{a.rounds} alternating rounds of the mean of {a.calls} calls. `1 thread`: `torch.set_num_threads(1)`, "
        f"`num_threads=None`; `default, None`: torch's default {default} intra-op threads, `num_threads=None`; "
        f"`default, option`: {default} threads around the call, the controller's default `num_threads=1`; `option, after an "
        f"op`: the same, each call right after an untimed 256 x 256 matrix product on the {default} threads. "
        f"OMP_WAIT_POLICY: {os.environ.get('OMP_WAIT_POLICY', 'not set')}. "
        f"`loaded`: {a.load} busy Python processes started by the script. A pair of `torch.set_num_threads` calls "
        f"(the option's switch and restore) took {pair:.2f} us. {(time.perf_counter() - start) / 60:.1f} min on "
        f"{platform.machine()} ({platform.processor() or platform.system()}), {os.cpu_count()} cores shared with other "
        f"users (1-minute load average {loads['idle']:.1f} at the end of idle, {loads['loaded']:.1f} of loaded), "
        f"torch {torch.__version__} ({torch.get_num_interop_threads()} inter-op threads), Python "
        f"{platform.python_version()}.", "", f"Command: `{command}`"])
    print(text)
    if not a.no_write and not a.quick:
        write_section("BENCHMARKS.md", START, END, "## Intra-op threads\n\n" + text)
    return results


if __name__ == "__main__":
    main()
