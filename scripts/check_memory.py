"""Resident memory stays flat over 10^4 control calls of MPPI-CBF in a closed loop.

Runs ``MPPICBF`` (unicycle, ``cluttered_field(0, num_obstacles=J)``, small ``K``) for ``--calls`` control
steps with gradients enabled (the default mode, where the action carries a graph w.r.t. ``alpha`` and
``c``), stepping the plant with the returned action, and prints the resident set size (``VmRSS`` of
``/proc/self/status``) every ``--every`` calls. The growth between the end of the warm-up (the first
tenth of the calls) and the last call must stay below ``--tolerance`` MiB: no graph, history or cache is
kept from call to call (``detach_nominal`` cuts the graph, ``ctrl.last`` is replaced). Exits 1 otherwise.

Writes one line to BENCHMARKS.md between ``<!-- memory:start -->`` and ``<!-- memory:end -->``.

Example:
    python scripts/check_memory.py              # 10^4 calls
    python scripts/check_memory.py --quick      # 60 calls, prints only (unless --output)
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import torch

from torch_mppi_cbf.controllers import MPPICBF
from torch_mppi_cbf.experiments.fields import cluttered_field
from torch_mppi_cbf.experiments.tables import write_section

START, END = "<!-- memory:start -->", "<!-- memory:end -->"


def rss_mib() -> float:
    """Resident set size of this process in MiB (``VmRSS``)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("VmRSS not found in /proc/self/status")




def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=10_000)
    p.add_argument("--every", type=int, default=1000, help="print RSS every this many calls")
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--obstacles", type=int, default=3)
    p.add_argument("--tolerance", type=float, default=8.0, help="allowed RSS growth after the warm-up, MiB")
    p.add_argument("--output", default=None, help="file for the memory section (default BENCHMARKS.md; --quick: none)")
    p.add_argument("--quick", action="store_true", help="60 calls, RSS every 10")
    a = p.parse_args(argv)
    if a.quick:
        a.calls, a.every = 60, 10
    torch.set_num_threads(1)
    sc = cluttered_field(0, num_obstacles=a.obstacles)
    dyn = sc.dynamics()
    ctrl = MPPICBF(dyn, sc.cost(), sc.barrier(), num_samples=a.samples, horizon=a.horizon, seed=0)
    x0 = sc.start_tensor()
    x, warm, rss, t0 = x0, None, [], time.perf_counter()
    for i in range(1, a.calls + 1):
        u = ctrl(x)  # gradients on: the action's graph must not survive the next call
        x = dyn.step(x, u.detach())
        if not bool(torch.isfinite(x).all()) or float((x[:2] - torch.tensor(sc.goal)).norm()) < 0.2:
            x = x0  # back to the start: the loop keeps exercising the obstacles
        if i == max(1, a.calls // 10):
            warm = rss_mib()
        if i % a.every == 0 or i == a.calls:
            rss.append((i, rss_mib()))
            print(f"call {i:6d}: RSS {rss[-1][1]:8.1f} MiB", flush=True)
    growth = rss[-1][1] - warm
    flat = growth <= a.tolerance
    seconds = time.perf_counter() - t0
    verdict = "flat" if flat else "GROWING"
    summary = (
        f"MPPICBF K={a.samples}, T={a.horizon}, J={a.obstacles}, {a.calls} calls with gradients on: RSS {warm:.1f} MiB after "
        f"the warm-up ({max(1, a.calls // 10)} calls), {rss[-1][1]:.1f} MiB at the end, growth {growth:+.1f} MiB "
        f"(tolerance {a.tolerance} MiB): {verdict}."
    )
    print(summary)
    body = "\n".join([
        summary,
        "",
        f"- RSS (MiB) every {a.every} calls: " + ", ".join(f"{r:.0f}" for _, r in rss),
        f"- machine: {platform.machine()} ({platform.system()}), torch {torch.__version__}, python {platform.python_version()}, "
        f"1 thread; {seconds:.0f} s",
        f"- command: `python scripts/check_memory.py {' '.join(sys.argv[1:] if argv is None else argv)}`",
    ])  # fmt: skip
    output = a.output or (None if a.quick else "BENCHMARKS.md")
    if output:
        write_section(output, START, END, body)
    return 0 if flat else 1


if __name__ == "__main__":
    sys.exit(main())
