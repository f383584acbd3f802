"""From rest with a speed limit at the nominal: MPPI-CBF's objectives and limit semantics on the built-in scenes.

The unicycle with ``u_min = (0, -omega_max)`` (no reversing) and the default ``u_init = 0``: the speed limit
binds at the nominal. Rows: MPPI-CBF at its defaults (``objective="floor"``, ``limits="saturate"``), with ``objective="explore"``, the
paper's program with the limits as chance rows (``objective="paper"``, ``limits="rows"``), at its defaults with
perturbations correlated between horizon steps (``noise_correlation=0.7``), and MPPI without and with it; scenes
``single``, ``narrow`` and ``corridor``, seeds 0..N-1, deterministic plant, on the experiment engine; each with
the running cost's distance to the goal of ``--goal-distance`` (``euclidean``, the paper's, and ``geodesic``,
the shortest way round the obstacles: the scene field ``goal_distance``).

Example:
    python scripts/bench_from_rest.py --seeds 10
    python scripts/bench_from_rest.py --quick       # smoke test (1 seed, K = 8, T = 4, 5 steps)
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile

import torch

from torch_mppi_cbf.experiments import ControllerConfig, Grid, Scene, run_sweep
from torch_mppi_cbf.experiments.grid import goal_distance_of, goal_distance_params, parse_goal_distances
from torch_mppi_cbf.sim.loop import Rules

SCENES = ("single", "narrow", "corridor")
LIMITS = dict(u_min=(0.0, -4.0), u_max=(3.0, 4.0))
VARIANTS = {
    "MPPI-CBF (floor, saturate: the defaults)": ("mppi-cbf", {}),
    "MPPI-CBF (explore, saturate)": ("mppi-cbf", {"objective": "explore"}),
    "MPPI-CBF (paper, rows)": ("mppi-cbf", {"objective": "paper", "limits": "rows"}),
    "MPPI-CBF (floor, saturate, noise_correlation=0.7)": ("mppi-cbf", {"noise_correlation": 0.7}),
    "MPPI": ("mppi", {}),
    "MPPI (noise_correlation=0.7)": ("mppi", {"noise_correlation": 0.7}),
}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--goal-distance", default="euclidean,geodesic", help="comma separated, of euclidean, geodesic")
    p.add_argument("--quick", action="store_true")
    a = p.parse_args(argv)
    try:
        dists = parse_goal_distances(a.goal_distance)
    except ValueError as exc:
        raise SystemExit(str(exc)) from None
    if a.quick:
        a.seeds, a.samples, a.horizon, a.max_steps = 1, 8, 4, 5
    torch.set_num_threads(1)
    configs = [ControllerConfig(c, a.samples, a.horizon, options=o, label=label) for label, (c, o) in VARIANTS.items()]
    cases = [(Scene(name, **LIMITS, **goal_distance_params(d)), s)
             for d in dists for name in SCENES for s in range(a.seeds)]
    path = os.path.join(tempfile.mkdtemp(), "from_rest.jsonl")
    result = run_sweep(Grid(configs, cases, max_steps=a.max_steps).episodes(), path, progress=False,
                       rules=Rules(stop_on_stall=True), command=" ".join(sys.argv))
    counts: dict = {}
    for rec in result.records.values():
        key = (rec.config["label"], goal_distance_of(rec.scene["params"]), rec.scene["name"])
        n, ok, coll = counts.get(key, (0, 0, 0))
        counts[key] = (n + 1, ok + int(rec.reached and not rec.collided), coll + int(rec.collided))
    rows = ["| controller | distance to the goal | " + " | ".join(SCENES) + " |", "|---|---|" + "---|" * len(SCENES)]
    for d in dists:
        for label in VARIANTS:
            cells = []
            for name in SCENES:
                n, ok, coll = counts.get((label, d, name), (0, 0, 0))
                cells.append(f"{ok}/{n}" + (f" ({coll} coll.)" if coll else ""))
            rows.append(f"| {label} | {d} | " + " | ".join(cells) + " |")
    print("\n".join(rows))
    print(f"\nreached without collision / episodes; u_min = {LIMITS['u_min']}, u_max = {LIMITS['u_max']}, u_init = 0, "
          f"K = {a.samples}, T = {a.horizon}; torch {torch.__version__}, 1 thread, {platform.machine()}, "
          f"Python {platform.python_version()}")
    return counts


if __name__ == "__main__":
    main()
