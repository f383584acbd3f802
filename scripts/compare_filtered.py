"""FilteredMPPI (per-sample CBF-filtered rollouts) against MPPI, the shield and MPPI-CBF: success, collisions, steps, ms per step.

Scenes: the built-in ``single`` and ``narrow`` scenarios (``--seeds`` controller/plant seeds each) and the
cluttered fields ``cluttered_field(0 .. --fields - 1)`` (episode seed 0 each), at every ``K`` of
``--samples``, with the deterministic plant and with the Gaussian disturbance of ``--disturbance``
(``Scenario.disturbance``; the controllers are not told about it). One torch thread. Prints one row per
(scene family, K, disturbance, controller); ``--out`` also writes one JSON line per episode.

Example:
    python scripts/compare_filtered.py                 # the full grid (K = 30, 100; disturbance 0 and 1)
    python scripts/compare_filtered.py --quick         # smoke test: K = 16, T = 5, 15 steps, one scene each
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
import time

import torch

from torch_mppi_cbf.experiments.fields import cluttered_field
from torch_mppi_cbf.runner import build_controller, run_episode
from torch_mppi_cbf.scenarios import Scenario


def scenes(fields: int, seeds: int):
    """``(family, scene, scenario, episode seed)`` of the grid."""
    for name in ("single", "narrow"):
        for seed in range(seeds):
            yield name, name, Scenario.builtin(name), seed
    for f in range(fields):
        yield "clutter", f"cluttered_field({f})", cluttered_field(f), 0


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", default="mppi,shield,mppi-cbf,filtered")
    p.add_argument("--samples", default="30,100")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--disturbance", default="0,1", help="plant disturbance std per channel, comma-separated")
    p.add_argument("--fields", type=int, default=10, help="cluttered fields 0 .. N-1")
    p.add_argument("--seeds", type=int, default=3, help="episode seeds of each built-in scenario")
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the scenario's)")
    p.add_argument("--out", default=None, help="JSON lines, one per episode")
    p.add_argument("--quick", action="store_true", help="K=16, T=5, 15 steps, one seed, one field")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    names = a.controllers.split(",")
    Ks = [16] if a.quick else [int(k) for k in a.samples.split(",")]
    sigmas = [float(s) for s in a.disturbance.split(",")]
    T, max_steps = (5, 15) if a.quick else (a.horizon, a.max_steps)
    fields, seeds = (1, 1) if a.quick else (a.fields, a.seeds)
    out = open(a.out, "w") if a.out else None
    print(f"# {platform.node()} {platform.machine()}, torch {torch.__version__}, 1 thread, T={T}, "
          f"command: python scripts/compare_filtered.py {' '.join(sys.argv[1:] if argv is None else argv)}")
    print("| scenes | K | disturbance | controller | episodes | success | collided | timeout | median steps (success) | median ms/step |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    tic = time.time()
    for K in Ks:
        for sigma in sigmas:
            records: dict[tuple[str, str], list[dict]] = {}
            for family, scene, scenario, seed in scenes(fields, seeds):
                scenario = dataclasses.replace(scenario, disturbance=sigma)
                for name in names:
                    ctrl = build_controller(name, scenario, samples=K, horizon=T)
                    res = run_episode(ctrl, scenario, seed=seed, max_steps=max_steps)
                    rec = dict(family=family, scene=scene, seed=seed, K=K, T=T, disturbance=sigma, controller=name, reached=res.reached,
                               collided=res.collided, steps=res.steps, ms_per_step=res.ms_per_step,
                               min_barrier=res.min_barrier_overall, failure=res.failure)
                    records.setdefault((family, name), []).append(rec)
                    if out:
                        out.write(json.dumps(rec) + "\n")
            for (family, name), rs in records.items():
                ok = [r for r in rs if r["reached"] and not r["collided"]]
                timeout = sum(not r["reached"] and not r["collided"] for r in rs)
                steps = statistics.median(r["steps"] for r in ok) if ok else float("nan")
                ms = statistics.median(r["ms_per_step"] for r in rs)
                print(f"| {family} | {K} | {sigma:g} | {name} | {len(rs)} | {len(ok)} | "
                      f"{sum(r['collided'] for r in rs)} | {timeout} | {steps:g} | {ms:.1f} |", flush=True)
    print(f"# {time.time() - tic:.0f} s")
    if out:
        out.close()


if __name__ == "__main__":
    main()
