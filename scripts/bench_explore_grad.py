"""One MPPI-CBF call on a batch of cluttered fields, with and without gradients, per objective.

What the exploring objective costs where gradients are wanted (tuning): with them, the parallel-row closed form
does not serve programs with two or more parallel rows binding, which the kept spread makes common in clutter,
and they go to the interior point. The default objective (``"floor"``) is timed beside the two.

Example:
    python scripts/bench_explore_grad.py            # 4 fields, K = 30, T = 20, 3 calls each
"""

from __future__ import annotations

import argparse
import platform
import time

import torch

from torch_mppi_cbf.experiments.fields import cluttered_field
from torch_mppi_cbf.sim.loop import SceneBatch


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--fields", type=int, default=4)
    p.add_argument("--samples", type=int, default=30)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--calls", type=int, default=3)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    scenes = SceneBatch.from_scenarios([cluttered_field(i) for i in range(a.fields)])
    x = torch.stack([torch.tensor(s.start, dtype=torch.float32) for s in scenes.scenarios])
    out = {}
    print("| objective | with gradients (s per call) | without (s per call) |\n|---|---|---|")
    for objective in ("floor", "paper", "explore"):  # floor: the default
        ctrl = scenes.controller(num_samples=a.samples, horizon=a.horizon, objective=objective)
        times = []
        for grad in (True, False):
            with torch.set_grad_enabled(grad):
                ctrl(x)  # warm-up
                t0 = time.perf_counter()
                for _ in range(a.calls):
                    ctrl(x)
                times.append((time.perf_counter() - t0) / a.calls)
        out[objective] = times
        print(f"| {objective} | {times[0]:.3f} | {times[1]:.3f} |")
    print(f"\n{a.fields} cluttered fields, K = {a.samples}, T = {a.horizon}; torch {torch.__version__}, 1 thread, "
          f"{platform.machine()}, Python {platform.python_version()}")
    return out


if __name__ == "__main__":
    main()
