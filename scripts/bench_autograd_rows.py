#!/usr/bin/env python
"""Autograd Jacobians of the barrier rows: one backward pass for all rows against one pass per row.

The library's autograd paths (``Barrier.jacobian``, ``Barrier.partial_t``, ``hocbf_autograd``) evaluate row
``j`` at its own copy of the state (:func:`torch_mppi_cbf.cbf.barriers.row_copies`) and take one backward
pass; this script times them against the per-row loop (``J`` backward passes, written out here as the
reference) on a kinematic bicycle (centre reference, speed state) among two walls and moving boxes, checks
that both give the same rows, and times FilteredMPPI with ``condition="hocbf"`` on the same barrier.

    python scripts/bench_autograd_rows.py [--boxes 6] [--samples 100] [--repeats 20] [--no-write]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import torch

from torch_mppi_cbf import FilteredMPPI
from torch_mppi_cbf.cbf.barriers import BarrierUnion
from torch_mppi_cbf.cbf.conditions import LinearClassK, hocbf_autograd
from torch_mppi_cbf.cbf.shapes import BoxObstacles, Walls
from torch_mppi_cbf.dynamics import KinematicBicycle

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TITLE = "## Autograd Jacobians of the barrier rows: one backward pass against one per row"


def per_row_hocbf(barrier, dynamics, x, u, t, alpha1):
    """``hocbf_autograd``'s quantities with one backward pass per row (the reference)."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        tg = torch.as_tensor(t, dtype=x.dtype).expand(x.shape[:-1]).detach().clone().requires_grad_(True)
        f, G = dynamics.affine_parts(xg, u)
        rows_h = barrier(xg, tg)
        grads = [torch.autograd.grad(rows_h[..., j].sum(), xg, create_graph=True, retain_graph=True)[0]
                 for j in range(rows_h.shape[-1])]
        dh = torch.stack(grads, -2)
        ht = torch.stack([torch.autograd.grad(rows_h[..., j].sum(), tg, create_graph=True, retain_graph=True)[0]
                          for j in range(rows_h.shape[-1])], -1)
        psi = (dh @ f.unsqueeze(-1)).squeeze(-1) + alpha1(rows_h, xg) + ht
        outs = [torch.autograd.grad(psi[..., j].sum(), (xg, tg), retain_graph=True) for j in range(psi.shape[-1])]
    dpsi = torch.stack([o[0] for o in outs], -2)
    drift = (dpsi @ f.unsqueeze(-1)).squeeze(-1) + torch.stack([o[1] for o in outs], -1)
    return rows_h.detach(), psi.detach(), drift.detach(), (dpsi @ G).detach()


def scene(boxes: int, samples: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    model = KinematicBicycle(dt=0.2, wheelbase=5.0, speed_state=True, reference="center")
    walls = Walls([[0.0, -1.0], [0.0, 9.0]], [[0.0, 1.0], [0.0, -1.0]])
    centers = torch.rand(boxes, 2, generator=g) * torch.tensor([80.0, 8.0]) + torch.tensor([10.0, 0.0])
    cars = BoxObstacles(centers, torch.tensor([[11.0, 5.0]]).expand(boxes, 2), torch.zeros(boxes),
                        velocities=torch.tensor([[22.0, 0.0]]).expand(boxes, 2))
    barrier = BarrierUnion([walls, cars])
    x0 = torch.tensor([0.0, 4.0, 0.0, 25.0])
    xs = x0 + torch.randn(samples, 4, generator=g) * torch.tensor([1.0, 0.5, 0.02, 1.0])
    us = torch.randn(samples, 2, generator=g) * torch.tensor([2.0, 0.03])
    return model, barrier, x0, xs, us


def timed(fn, repeats: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats * 1e3


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--boxes", type=int, default=6)
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--calls", type=int, default=3, help="FilteredMPPI calls timed per variant")
    p.add_argument("--quick", action="store_true", help="K = 16, 2 repeats, 1 call")
    p.add_argument("--no-write", action="store_true", help="print only, leave BENCHMARKS.md alone")
    a = p.parse_args(argv)
    if a.quick:
        a.samples, a.repeats, a.calls = 16, 2, 1
    torch.set_num_threads(1)
    model, barrier, x0, xs, us = scene(a.boxes, a.samples)
    k = LinearClassK(torch.tensor(1.0))
    ours = hocbf_autograd(barrier, model, xs, us, 0.0, k)
    ref = per_row_hocbf(barrier, model, xs, us, 0.0, k)
    err = max(float((o.detach() - r).abs().max() / (1.0 + r.abs().max())) for o, r in zip(ours, ref))
    if not err < 1e-5:
        raise SystemExit(f"the two Jacobians disagree: relative error {err:.2e}")
    t_one = timed(lambda: hocbf_autograd(barrier, model, xs, us, 0.0, k), a.repeats)  # both with autograd on
    t_loop = timed(lambda: per_row_hocbf(barrier, model, xs, us, 0.0, k), a.repeats)
    ctrl = FilteredMPPI(model, lambda x, u: (x[..., 3] - 30.0) ** 2 + (x[..., 1] - 4.0) ** 2, barrier,
                        num_samples=a.samples, horizon=15, condition="hocbf", alpha=1.0, alpha2=1.0,
                        noise_sigma=torch.diag(torch.tensor([4.0, 0.0009])), u_min=[-5.0, -0.785],
                        u_max=[5.0, 0.785], seed=0)
    t_call = timed(lambda: ctrl(x0, 0.0), a.calls)
    J = barrier.num_constraints
    command = " ".join(["python scripts/bench_autograd_rows.py", *(argv if argv is not None else sys.argv[1:])])
    lines = [
        TITLE, "",
        f"`{command}`; {platform.processor() or platform.machine()}, torch {torch.__version__}, Python "
        f"{platform.python_version()}, 1 thread, float32. Bicycle (centre, speed state), 2 walls and {a.boxes} moving "
        f"boxes (J = {J}), K = {a.samples} states; the two agree to {err:.1e} (relative).", "",
        "| quantity | one pass per row (reference) | one pass for all rows (library) | ratio |", "|---|---|---|---|",
        f"| hocbf rows (h, psi_1, drift, L_g psi_1) | {t_loop:.2f} ms | {t_one:.2f} ms | {t_loop / t_one:.1f}x |",
        "", f"FilteredMPPI with these rows (`condition=\"hocbf\"`, T = 15): {t_call:.1f} ms per call.", "",
    ]
    text = "\n".join(lines)
    print(text)
    if not a.no_write:
        path = os.path.join(ROOT, "BENCHMARKS.md")
        body = open(path).read()
        if TITLE in body:
            start = body.index(TITLE)
            end = body.find("\n## ", start + len(TITLE))
            body = body[:start] + text + ("" if end < 0 else body[end:])
        else:
            body = body.rstrip("\n") + "\n\n" + text
        with open(path, "w") as f:
            f.write(body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
