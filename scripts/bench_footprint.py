#!/usr/bin/env python
"""A 1.0 x 0.4 m rectangular unicycle in cluttered fields: MPPI-CBF with the body rows of a disc cover
(:class:`~torch_mppi_cbf.cbf.footprint.BodyBarrier`, ``Footprint.rectangle(1.0, 0.4)``: 3 discs of radius 0.260 m)
against MPPI-CBF with every obstacle radius inflated by the circumscribed disc (0.539 m), the point barrier.

Each episode runs on a field of :func:`~torch_mppi_cbf.experiments.fields.cluttered_field` (the paper's unicycle,
from ``(0, 0)`` heading to ``(8, 0)``) in closed loop (:func:`~torch_mppi_cbf.sim.runner.run_episode`); the
collision test is of the true rectangle: a 17 x 17 grid of its points, boundary included, at every executed state
against the exact distance to the circles (:meth:`~torch_mppi_cbf.sim.scenarios.Scenario.clearance`). Printed per
variant: successes (reached without a rectangle collision), rectangle collisions, reached, the least rectangle
clearance, and the mean time per control call (same process, same thread count, alternating variants per seed).

The program's objective is the paper's (``--objective paper``, the default here): with the body rows the turn rate
enters every active row (``dh/dtheta != 0``), so the programs leave the parallel-row closed form (two active rows: the
two-row stage; three: the interior point), and with ``objective="explore"`` one call at the start
of field 0 (K = 32, T = 10) took 3.3 s against 47 ms with the paper's objective (docs/obstacles.md; ``--first-call``
measures it, ``--objective explore`` runs the episodes with it).

Usage: ``python scripts/bench_footprint.py [--seeds 0 1 2 3 4] [--samples 120] [--horizon 20] [--obstacles 14]
[--min-gap 0.6] [--objective paper]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import platform
import sys

import torch

from torch_mppi_cbf import MPPICBF, BodyBarrier, Footprint, run_episode
from torch_mppi_cbf.experiments.fields import cluttered_field

LENGTH, WIDTH = 1.0, 0.4


def rectangle_clearance(scenario, states: torch.Tensor, n: int = 17) -> torch.Tensor:
    """``(S,)`` the least signed distance of the true ``LENGTH x WIDTH`` rectangle at each state ``(S, 3)`` to the
    scenario's obstacles (dense grid of the body; exact obstacle distances, each state at its time)."""
    xs = torch.linspace(-LENGTH / 2, LENGTH / 2, n, dtype=states.dtype)
    ys = torch.linspace(-WIDTH / 2, WIDTH / 2, n, dtype=states.dtype)
    local = torch.stack(torch.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    c, s = states[:, 2:3].cos(), states[:, 2:3].sin()
    pts = torch.stack((states[:, None, 0] + c * local[:, 0] - s * local[:, 1],
                       states[:, None, 1] + s * local[:, 0] + c * local[:, 1]), -1)  # (S, P, 2)
    times = (torch.arange(states.shape[0], dtype=states.dtype) * scenario.dt)[:, None]
    return scenario.clearance(pts, times).amin(-1)


def controller(scenario, variant: str, samples: int, horizon: int, seed: int, objective: str = "paper"):
    """MPPI-CBF with the body rows (``"footprint"``, ``"footprint-min"``: ``reduce="min"``) or inflated radii."""
    fp = Footprint.rectangle(LENGTH, WIDTH)
    if variant.startswith("footprint"):
        barrier = BodyBarrier(scenario.barrier(), fp, reduce="min" if variant == "footprint-min" else "none")
    else:  # every radius grown by the rectangle's circumscribed disc
        inflate = math.hypot(LENGTH, WIDTH) / 2
        grown = dataclasses.replace(scenario, obstacles=tuple((x, y, r + inflate) for x, y, r in scenario.obstacles))
        barrier = grown.barrier()
    kw = {k: list(getattr(scenario, k)) for k in ("u_min", "u_max") if getattr(scenario, k, None) is not None}
    return MPPICBF(scenario.dynamics(), scenario.cost(), barrier, num_samples=samples, horizon=horizon, seed=seed,
                  objective=objective, **kw)


def first_call(args) -> int:
    """The time of one control call at the start of each field: both objectives, three variants (one process)."""
    import time

    print(f"# torch {torch.__version__}, threads {args.threads}; {' '.join(sys.argv)}")
    print("| field | objective | footprint (3J rows) | footprint, reduce='min' (J rows) | inflated radii (J rows) |")
    print("|---|---|---|---|---|")
    for seed in args.seeds:
        sc = cluttered_field(seed, num_obstacles=args.obstacles, min_gap=args.min_gap)
        x = torch.tensor(sc.start)
        for objective in ("paper", "floor", "explore"):
            ms = []
            for v in ("footprint", "footprint-min", "inflated"):
                ctrl = controller(sc, v, args.samples, args.horizon, seed, objective)
                with torch.no_grad():
                    t0 = time.perf_counter()
                    ctrl(x)
                ms.append(1e3 * (time.perf_counter() - t0))
            print(f"| {seed} | {objective} | " + " | ".join(f"{m:.0f} ms" for m in ms) + " |", flush=True)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--samples", type=int, default=120)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--obstacles", type=int, default=14)
    p.add_argument("--min-gap", type=float, default=0.6)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--objective", default="paper", choices=("paper", "floor", "explore"))
    p.add_argument("--first-call", action="store_true",
                   help="time only the first control call at the start of each field, the three objectives, three variants")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.first_call:
        return first_call(args)
    variants = ("footprint", "inflated")
    stats = {v: {"success": 0, "collided": 0, "reached": 0, "clear": math.inf, "ms": []} for v in variants}
    print(f"# torch {torch.__version__}, python {platform.python_version()}, {platform.machine()}, threads {args.threads}")
    print(f"# {' '.join(sys.argv)}")
    for seed in args.seeds:
        sc = cluttered_field(seed, num_obstacles=args.obstacles, min_gap=args.min_gap)
        for v in (variants if seed % 2 == 0 else variants[::-1]):
            ctrl = controller(sc, v, args.samples, args.horizon, seed, args.objective)
            with torch.no_grad():
                res = run_episode(ctrl, sc, seed=seed)
            clear = float(rectangle_clearance(sc, res.states).min())
            st = stats[v]
            hit = clear < 0
            st["success"] += int(res.reached and not hit)
            st["collided"] += int(hit)
            st["reached"] += int(res.reached)
            st["clear"] = min(st["clear"], clear)
            st["ms"].append(res.ms_per_step)
            print(f"seed {seed} {v:9s}: reached {res.reached!s:5s} rectangle collision {hit!s:5s} "
                  f"least rectangle clearance {clear:+.3f} m, steps {res.steps}, {res.ms_per_step:.1f} ms/call", flush=True)
    n = len(args.seeds)
    print(f"\n| MPPI-CBF ({args.objective}), {LENGTH:g} x {WIDTH:g} m body | success | rectangle collisions | reached | least clearance (m) | ms per call |")
    print("|---|---|---|---|---|---|")
    for v in variants:
        st = stats[v]
        label = "footprint (3 discs r = 0.260 m)" if v == "footprint" else "radii + 0.539 m (circumscribed disc)"
        print(f"| {label} | {st['success']}/{n} | {st['collided']}/{n} | {st['reached']}/{n} | {st['clear']:+.3f} | "
              f"{sum(st['ms']) / n:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
