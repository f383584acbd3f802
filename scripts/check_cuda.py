"""Device check: the native safe-distribution solver and the controllers give on CUDA what they give on the
CPU, and timings of the solver and of the controllers (eager, ``compile=True``, CUDA graphs).

For float64 and float32, both forms, a mixed batch (unicycle rows near obstacles, random rows with
several active rows, zero rows and contradictions) is solved on the CPU and on CUDA with
``fallback="compact"`` and ``"dense"``; the table shows the largest difference of mean, scale and slack,
relative to ``1 + |cpu value|``. Then one timing row per dtype for B = 10^5 unicycle instances
(J = 3, gaussian), synchronised, median of 5 after a warm-up.

Controllers (MPPI, MPPI-CBF, shield, filtered; float64 and float32): one rollout (``_rollout``, the horizon
loop with its costs, statuses and slacks) from the same draws ``eps`` on the CPU and on CUDA, compared
relative to ``1 + |cpu value|`` (statuses exactly). Then milliseconds per control step
(unicycle, ``cluttered_field(0, num_obstacles=3)``, T = 20, float32, K up to 10^5, synchronised, median of
5): eager, ``compile=True`` (the horizon step under ``torch.compile(fullgraph=True)``), and the rollout of
the compiled controller captured in a CUDA graph and replayed (static inputs, no host synchronisation).

Exits 0 with a message when CUDA is unavailable (nothing to check), 1 on a mismatch.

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
sys.path.insert(0, str(ROOT / "tools"))

from instance_suite import random_instances, unicycle_instances  # noqa: E402

from torch_mppi_cbf.solver.native import NativeSafeDistribution  # noqa: E402
from torch_mppi_cbf.controllers import MPPI, MPPICBF, FilteredMPPI, ShieldedMPPI  # noqa: E402
from torch_mppi_cbf.experiments.fields import cluttered_field  # noqa: E402

CONTROLLERS = {"mppi": MPPI, "mppi-cbf": MPPICBF, "shield": ShieldedMPPI, "filtered": FilteredMPPI}
CTRL_TOL = {torch.float64: 1e-8, torch.float32: 2e-3}  # float32: 20 Euler steps of rounding differences


def _controller(name: str, K: int, T: int, dtype, device, *, compile: bool = False):  # noqa: A002
    sc = cluttered_field(0, num_obstacles=3)
    ctrl = CONTROLLERS[name](sc.dynamics(), sc.cost(), sc.barrier(), num_samples=K, horizon=T, seed=0, compile=compile)
    return ctrl.to(dtype=dtype, device=device), sc.start_tensor().to(dtype=dtype, device=device)


@torch.no_grad()
def check_controllers() -> bool:
    """One rollout from the same draws on the CPU and on CUDA: states, perturbations, costs, slack, status."""
    dev = torch.device("cuda")
    print(f"\n{'controller':10s} {'dtype':8s} {'max rel diff':>12s} {'status equal':>12s}  ok")
    all_ok = True
    for dtype in (torch.float64, torch.float32):
        for name in CONTROLLERS:
            K, T = 256, 20
            cpu, x = _controller(name, K, T, dtype, "cpu")
            gpu, _ = _controller(name, K, T, dtype, dev)
            U = torch.full((1, T, 2), 1.0, dtype=dtype) * torch.tensor([1.5, 0.2], dtype=dtype)
            eps = torch.randn((1, K, T, 2), generator=torch.Generator().manual_seed(1), dtype=dtype)
            t = torch.zeros(1, dtype=dtype)
            a = cpu._rollout(x[None], U, eps, t)
            b = gpu._rollout(*(z.to(dev) for z in (x[None], U, eps, t)))
            diff = max(float(((g.cpu() - c).abs() / (1 + c.abs())).max()) for g, c in zip((b[0], b[1], b[2], b[4]), (a[0], a[1], a[2], a[4])))
            same = bool((b[3].cpu() == a[3]).all())
            ok = diff <= CTRL_TOL[dtype] and same
            all_ok &= ok
            print(f"{name:10s} {str(dtype)[6:]:8s} {diff:12.2e} {str(same):>12s}  {'yes' if ok else 'NO'}")
    return all_ok


def _median_ms(fn, runs: int = 5) -> float:
    fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


@torch.no_grad()
def time_controllers(samples=(1000, 10_000, 100_000), T: int = 20) -> None:
    """ms per control step: eager, compile=True (first call = compile, reported), and a CUDA graph replay of
    the compiled controller's rollout."""
    dev = torch.device("cuda")
    dtype = torch.float32
    print(f"\n{'controller':10s} {'K':>7s} {'eager ms':>9s} {'compile s':>9s} {'compiled ms':>11s} {'graph ms':>9s}")
    for name in CONTROLLERS:
        for K in samples:
            eager, x = _controller(name, K, T, dtype, dev)
            t_eager = _median_ms(lambda: eager(x))
            comp, _ = _controller(name, K, T, dtype, dev, compile=True)
            t0 = time.perf_counter()
            comp(x)
            torch.cuda.synchronize()
            t_compile = time.perf_counter() - t0
            t_comp = _median_ms(lambda: comp(x))
            # CUDA graph of the rollout (static inputs; the compiled step has no host synchronisation)
            U = comp.nominal.reshape(1, T, 2).clone()
            eps = torch.randn((1, K, T, 2), device=dev, dtype=dtype)
            t = torch.zeros(1, device=dev, dtype=dtype)
            xs = x[None].clone()
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                for _ in range(2):
                    comp._rollout(xs, U, eps, t)
            torch.cuda.current_stream().wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            try:
                with torch.cuda.graph(graph):
                    comp._rollout(xs, U, eps, t)
                t_graph = f"{_median_ms(graph.replay):9.3f}"
            except RuntimeError as err:  # capture refused (e.g. a synchronising op): say so, keep going
                t_graph = f"{'failed':>9s}  ({str(err).splitlines()[0][:60]})"
            print(f"{name:10s} {K:7d} {t_eager:9.3f} {t_compile:9.1f} {t_comp:11.3f} {t_graph}", flush=True)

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
            from torch_mppi_cbf.solver.native_single_row import single_row_candidates

            opt = single_row_candidates(*args, form="gaussian", rho=1e4, feas_tol=1e-9 if dtype == torch.float64 else 1e-5)[3]
        print(f"{str(dtype)[6:]:8s} {100_000:7d} {3:2d} {1e3 * statistics.median(runs):10.3f} {100 * (1 - float(opt.double().mean())):10.2f}")
    all_ok &= check_controllers()
    time_controllers()
    print("\nall match" if all_ok else "\nMISMATCH")
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())
