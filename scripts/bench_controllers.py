"""Milliseconds per control step of MPPI, shielded MPPI and MPPI-CBF (narrow passage, T = 20).

Writes the table to BENCHMARKS.md between ``<!-- bench_controllers:start -->`` and
``<!-- bench_controllers:end -->`` (the file is created if missing; only that section is replaced) and
prints the MPPI-CBF / MPPI ratio per K.

Example:
    python scripts/bench_controllers.py --samples 100,1000,10000 --repeats 20
    python scripts/bench_controllers.py --quick   # smoke test, does not touch BENCHMARKS.md
"""

from __future__ import annotations

import argparse
import datetime
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from torch_mppi_cbf.barriers import CircleObstacles
from torch_mppi_cbf.controllers import MPPI, MPPICBF, FilteredMPPI, ShieldedMPPI
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import Unicycle

START, END = "<!-- bench_controllers:start -->", "<!-- bench_controllers:end -->"
CONTROLLERS = {"mppi": MPPI, "shield": ShieldedMPPI, "mppi-cbf": MPPICBF, "filtered": FilteredMPPI}


def narrow() -> CircleObstacles:
    s = 1.2 / math.sqrt(2.0)
    return CircleObstacles([[2.0 - s, 2.0 + s], [2.0, 2.0], [2.0 + s, 2.0 - s]], [0.5, 0.5, 0.5])


@torch.no_grad()
def time_controller(cls, K: int, T: int, repeats: int, warmup: int, backend: str) -> float:
    """Median ms of one call along a closed-loop run from the start (states change every call)."""
    dyn = Unicycle()
    ctrl = cls(dyn, GoalCost([4.0, 4.0]), narrow(), num_samples=K, horizon=T, seed=0, backend=backend)
    x = torch.zeros(3)
    times = []
    for i in range(warmup + repeats):
        t0 = time.perf_counter()
        u = ctrl(x)
        times.append((time.perf_counter() - t0) * 1e3)
        x = dyn.step(x, u)
    return statistics.median(times[warmup:])


def write_section(path: Path, body: str) -> None:
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    section = f"{START}\n{body}\n{END}"
    if START in text and END in text:
        head, rest = text.split(START, 1)
        text = head + section + rest.split(END, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    path.write_text(text)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", default="100,1000,10000")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--repeats", type=int, default=20, help="timed calls (median reported)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    p.add_argument("--backend", default="native", choices=("native", "cvxpylayers"))
    p.add_argument("--output", default="BENCHMARKS.md")
    p.add_argument("--quick", action="store_true", help="K=16, T=4, 2 calls; prints only")
    a = p.parse_args(argv)
    if a.threads is not None:
        torch.set_num_threads(a.threads)
    Ks = [16] if a.quick else [int(k) for k in a.samples.split(",")]
    T, repeats, warmup = (4, 2, 1) if a.quick else (a.horizon, a.repeats, a.warmup)
    rows = {}
    for K in Ks:
        rows[K] = {name: time_controller(cls, K, T, repeats, warmup, a.backend) for name, cls in CONTROLLERS.items()}
        r = rows[K]
        print(f"K={K}: " + ", ".join(f"{n} {v:.2f} ms" for n, v in r.items()) + f"; MPPI-CBF/MPPI = {r['mppi-cbf'] / r['mppi']:.2f}", flush=True)
    lines = [
        f"Controller step time, narrow passage (3 obstacles), T={T}, median of {repeats} calls after {warmup} warm-up, "
        f"backend={a.backend!r}.",
        "",
        f"- machine: {platform.machine()} {platform.processor() or ''} ({platform.system()}), torch threads {torch.get_num_threads()}",
        f"- versions: python {platform.python_version()}, torch {torch.__version__}",
        f"- date: {datetime.date.today().isoformat()}",
        f"- command: `python scripts/bench_controllers.py {' '.join(sys.argv[1:] if argv is None else argv)}`",
        "",
        "| K | MPPI (ms) | shield (ms) | MPPI-CBF (ms) | MPPI-CBF / MPPI |",
        "|---|---|---|---|---|",
    ]
    for K, r in rows.items():
        lines.append(f"| {K} | {r['mppi']:.2f} | {r['shield']:.2f} | {r['mppi-cbf']:.2f} | {r['mppi-cbf'] / r['mppi']:.2f} |")
    body = "\n".join(lines)
    print(body)
    if not a.quick:
        write_section(Path(a.output), body)


if __name__ == "__main__":
    main()
