"""Device check of the native safe-distribution solver: CUDA results match the CPU ones, and a timing row.

For float64 and float32, both forms, a mixed batch (unicycle rows near obstacles, random rows with
several active rows, zero rows and contradictions) is solved on the CPU and on CUDA with
``fallback="compact"`` and ``"dense"``; the table shows the largest difference of mean, scale and slack,
relative to ``1 + |cpu value|``. Then one timing row per dtype for B = 10^5 unicycle instances
(J = 3, gaussian), synchronised, median of 5 after a warm-up. Exits 0 with a message when CUDA is
unavailable.

Usage::

    python scripts/check_cuda.py
"""

from __future__ import annotations

import pathlib
import statistics
import sys
import time

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from instance_suite import random_instances, unicycle_instances  # noqa: E402

from torch_mppi_cbf.backends.native import NativeSafeDistribution  # noqa: E402

TOL = {torch.float64: 1e-8, torch.float32: 1e-4}


def main() -> int:
    if not torch.cuda.is_available():
        print("check_cuda: CUDA is not available (torch.cuda.is_available() is False); nothing to check.")
        return 0
    dev = torch.device("cuda")
    print(f"device: {torch.cuda.get_device_name(dev)}, torch {torch.__version__}")
    print(f"{'dtype':8s} {'form':9s} {'fallback':8s} {'batch':18s} {'max rel diff':>12s}  ok")
    all_ok = True
    for dtype in (torch.float64, torch.float32):
        for form in ("gaussian", "paper"):
            for batch in (unicycle_instances(2000, 3, seed=1, gap=(-0.3, 1.0)), random_instances(500, 4, 3, seed=2, violated=(0, 4), zero_rows=0.1, contradict=0.2, form=form)):
                _, J, m = batch.A.shape
                args = [t.to(dtype) for t in batch.args]
                for fallback in ("compact", "dense"):
                    solver = NativeSafeDistribution(m, J, form=form, fallback=fallback)
                    cpu = solver(*args)
                    gpu = solver(*(t.to(dev) for t in args))
                    diff = max(float(((g.cpu() - c).abs() / (1 + c.abs())).max()) for g, c in zip(gpu[:3], cpu[:3]))
                    ok = diff <= TOL[dtype] and bool((gpu[3].cpu() == cpu[3]).all())
                    all_ok &= ok
                    name = f"{batch.family} J={J} m={m}"
                    print(f"{str(dtype)[6:]:8s} {form:9s} {fallback:8s} {name:18s} {diff:12.2e}  {'yes' if ok else 'NO'}")
    print()
    print(f"{'dtype':8s} {'B':>7s} {'J':>2s} {'ms (cuda)':>10s} {'fallback %':>10s}")
    for dtype in (torch.float64, torch.float32):
        batch = unicycle_instances(100_000, 3, seed=3, dtype=dtype)
        args = [t.to(dev) for t in batch.args]
        solver = NativeSafeDistribution(2, 3, form="gaussian")
        with torch.no_grad():
            solver(*args)
            torch.cuda.synchronize()
            runs = []
            for _ in range(5):
                t0 = time.perf_counter()
                solver(*args)
                torch.cuda.synchronize()
                runs.append(time.perf_counter() - t0)
            from torch_mppi_cbf.backends.native_closed_form import closed_form_candidates

            opt = closed_form_candidates(*args, form="gaussian", rho=1e4, feas_tol=1e-9 if dtype == torch.float64 else 1e-5)[3]
        print(f"{str(dtype)[6:]:8s} {100_000:7d} {3:2d} {1e3 * statistics.median(runs):10.3f} {100 * (1 - float(opt.double().mean())):10.2f}")
    print("\nall match" if all_ok else "\nMISMATCH")
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())
