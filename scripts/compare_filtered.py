"""FilteredMPPI (per-sample CBF-filtered rollouts) against MPPI, the shield and MPPI-CBF: success, collisions, steps, ms per step.

Scenes: the built-in ``single`` and ``narrow`` scenarios (``--seeds`` controller/plant seeds each) and the
cluttered fields ``cluttered_field(0 .. --fields - 1)`` (episode seed 0 each), at every ``K`` of
``--samples``, with the deterministic plant and with the Gaussian disturbance of ``--disturbance``
(``Scenario.disturbance``; the controllers are told about it only with ``--aware``): per ``K`` and
disturbance a grid of single-robot episodes on the experiment engine
(:func:`~torch_mppi_cbf.experiments.engine.run_sweep`). One torch thread. Prints one row per (scene family,
K, disturbance, controller); ``--out`` also writes one JSON line per episode.

``--projection`` instead times the per-sample filter's projection, :func:`~torch_mppi_cbf.controllers.min_norm_correction`
(all rows, and screened to ``AUTO_SCREEN = 2`` rows), against :func:`~torch_mppi_cbf.cbf.projection.project_halfspaces` on ``B`` instances
of ``J`` rows: the rows FilteredMPPI builds on ``cluttered_field(0)`` (unicycle: every barrier row acts on the
speed only) and random general rows, and reports their largest disagreement.

``--timing`` instead times one control call of each controller (FilteredMPPI with its default ``screen="auto"``
and with ``screen=k`` for each ``k`` of ``--screens``) along a closed-loop run on ``narrow`` and
``cluttered_field(0)`` (the package's loop, :class:`~torch_mppi_cbf.sim.loop.Loop`, timed), the controllers
interleaved call by call so that a shared machine's load hits them alike: median wall-clock and CPU
(thread) time per call, and the CPU-time ratio to MPPI.

Example:
    python scripts/compare_filtered.py                 # the full grid (K = 30, 100; disturbance 0 and 1)
    python scripts/compare_filtered.py --timing --samples 30,100,1000   # ms per control step
    python scripts/compare_filtered.py --quick         # smoke test: K = 8, T = 3, 5 steps, one scene each
    python scripts/compare_filtered.py --projection    # projection timings (B = 100, 1000; J = 3, 20)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time

import torch

from torch_mppi_cbf.controllers.filtered import AUTO_SCREEN
from torch_mppi_cbf.experiments import ControllerConfig, Episode, Scene, run_sweep
from torch_mppi_cbf.experiments.fields import cluttered_field
from torch_mppi_cbf.sim.loop import Loop, SceneBatch
from torch_mppi_cbf.cbf.projection import min_norm_correction, project_halfspaces
from torch_mppi_cbf.sim.runner import build_controller
from torch_mppi_cbf.sim.scenarios import Scenario


def scenes(fields: int, seeds: int):
    """``(family, scene, engine scene, episode seed)`` of the grid."""
    for name in ("single", "narrow"):
        for seed in range(seeds):
            yield name, name, Scene(name), seed
    for f in range(fields):
        yield "clutter", f"cluttered_field({f})", Scene("field", seed=f), 0


def closed_loop(ctrl, scenario: Scenario, **options) -> Loop:
    """One environment of ``scenario`` in closed loop with ``ctrl`` (``x (n,)``), its states in float32 as the
    controller's, the deterministic plant."""
    return Loop(ctrl, SceneBatch([scenario]), batched=False, dtype=torch.float32, **options)


def rollout_rows(B: int, J: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``B`` instances of the filter's rows at FilteredMPPI's sampled states on a field of ``J`` obstacles."""
    scenario = cluttered_field(0, num_obstacles=J)
    ctrl = build_controller("filtered", scenario, samples=-(-B // 20), horizon=20, u_init=[2.0, 0.0])
    closed_loop(ctrl, scenario).advance(20)  # drive into the field: rows near obstacles
    with torch.no_grad():
        last = ctrl.last  # the filter's input: the sampled states with raw controls U + L eps (noise_sigma = I)
        v = last.nominal + torch.randn(last.perturbations.shape, generator=torch.Generator().manual_seed(0))
        A, b = ctrl.filter_rows(last.states[:, :-1], v)
    return A.reshape(-1, J, 2)[:B], b.reshape(-1, J)[:B]


def time_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        fn()
        times.append(time.perf_counter() - tic)
    return 1e3 * statistics.median(times)


def projection_table(quick: bool) -> None:
    gen = torch.Generator().manual_seed(0)
    print(f"| rows | B | J | all rows (ms) | screen={AUTO_SCREEN} (ms) | project_halfspaces (ms) | max diff (feasible) | "
          "corrected | infeasible |")
    print("|---|---|---|---|---|---|---|---|---|")
    for B in (16,) if quick else (100, 1000):
        for J in (3,) if quick else (3, 20):
            for kind in ("unicycle", "random"):
                if kind == "unicycle":
                    A, r = rollout_rows(B, J)
                else:
                    A = torch.randn(B, J, 2, generator=gen)
                    r = (A @ (2.0 * torch.randn(B, 2, 1, generator=gen))).squeeze(-1) - torch.rand(B, J, generator=gen)
                reps = 3 if quick else 20
                full = time_ms(lambda: min_norm_correction(A, r), reps)
                screened = time_ms(lambda: min_norm_correction(A, r, screen=AUTO_SCREEN), reps)
                ref = time_ms(lambda: project_halfspaces(A, r), 1 if J > 10 else reps)
                d, ok, _ = min_norm_correction(A, r)
                d_ref, viol = project_halfspaces(A.double(), r.double())
                diff = float((d.double() - d_ref)[ok].norm(dim=-1).max()) if bool(ok.any()) else float("nan")
                moved = int((d.norm(dim=-1) > 1e-6).sum())
                print(f"| {kind} | {B} | {J} | {full:.3f} | {screened:.3f} | {ref:.2f} | {diff:.1e} | {moved} | "
                      f"{int((~ok).sum())} |", flush=True)


SPEED_SCENES = (("narrow", Scenario.builtin("narrow")), ("cluttered_field(0)", cluttered_field(0)))


def timing_table(names: list[str], Ks: list[int], T: int, repeats: int, screens: list[int]) -> None:
    variants = [(n, {}) for n in names] + [("filtered", {"screen": k}) for k in screens if "filtered" in names]
    print("| scene | K | controller | ms/step (wall) | ms/step (CPU) | CPU / MPPI |")
    print("|---|---|---|---|---|---|")
    for scene, scenario in SPEED_SCENES:
        for K in Ks:
            loops = [closed_loop(build_controller(n, scenario, samples=K, horizon=T, **kw), scenario, timed=True)
                     for n, kw in variants]
            wall: list[list[float]] = [[] for _ in loops]
            cpu: list[list[float]] = [[] for _ in loops]
            for i in range(repeats + 2):  # two warm-up calls
                for c, loop in enumerate(loops):
                    step = loop.step()
                    if i >= 2:
                        wall[c].append(step.ms / 1e3)
                        cpu[c].append(step.cpu_ms / 1e3)
            base = statistics.median(cpu[0])
            for (n, kw), w, c in zip(variants, wall, cpu):
                label = n + "".join(f" {k}={v}" for k, v in kw.items())
                print(f"| {scene} | {K} | {label} | {1e3 * statistics.median(w):.2f} | {1e3 * statistics.median(c):.2f} | "
                      f"{statistics.median(c) / base:.2f} |", flush=True)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", default="mppi,shield,mppi-cbf,filtered")
    p.add_argument("--samples", default="30,100", help="K values (the grid's; with --timing e.g. 30,100,1000)")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--disturbance", default="0,1", help="plant disturbance std per channel, comma-separated")
    p.add_argument("--fields", type=int, default=10, help="cluttered fields 0 .. N-1")
    p.add_argument("--seeds", type=int, default=3, help="episode seeds of each built-in scenario")
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the scenario's)")
    p.add_argument("--out", default=None, help="JSON lines, one per episode")
    p.add_argument("--aware", action="store_true", help="tell the shield, MPPI-CBF and FilteredMPPI the disturbance "
                   "(disturbance_sigma: chance margins and, for MPPI-CBF, its action filter)")
    p.add_argument("--quick", action="store_true", help="K=8, T=3, 5 steps, one seed, one field")
    p.add_argument("--projection", action="store_true", help="time the projections instead (module docstring)")
    p.add_argument("--timing", action="store_true", help="time the control steps instead (module docstring)")
    p.add_argument("--repeats", type=int, default=20, help="timed calls per controller with --timing")
    p.add_argument("--screens", default="none,2", help="with --timing, also FilteredMPPI(screen=k) for these k "
                   "('none': all rows; the default row is screen='auto')")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    if a.projection:
        print(f"# {platform.node()} {platform.machine()}, torch {torch.__version__}, 1 thread, float32, median of 20 "
              "calls (project_halfspaces at J = 20: one call)")
        projection_table(a.quick)
        return
    if a.timing:
        T, repeats = (3, 2) if a.quick else (a.horizon, a.repeats)
        print(f"# {platform.node()} {platform.machine()}, torch {torch.__version__}, 1 thread, float32, T={T}, "
              f"median of {repeats} calls after 2 warm-up, controllers interleaved")
        screens = [None if k == "none" else int(k) for k in a.screens.split(",")] if a.screens else []
        timing_table(a.controllers.split(","), [8] if a.quick else [int(k) for k in a.samples.split(",")], T, repeats,
                     screens)
        return
    names = a.controllers.split(",")
    Ks = [8] if a.quick else [int(k) for k in a.samples.split(",")]
    sigmas = [float(s) for s in a.disturbance.split(",")]
    T, max_steps = (3, 5) if a.quick else (a.horizon, a.max_steps)
    fields, seeds = (1, 1) if a.quick else (a.fields, a.seeds)
    out = open(a.out, "w") if a.out else None
    print(f"# {platform.node()} {platform.machine()}, torch {torch.__version__}, 1 thread, T={T}, "
          f"command: python scripts/compare_filtered.py {' '.join(sys.argv[1:] if argv is None else argv)}")
    print("| scenes | K | disturbance | controller | episodes | success | collided | timeout | median steps (success) | median ms/step |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    tic = time.time()
    for K in Ks:
        for sigma in sigmas:
            told = {name: {"disturbance_sigma": sigma} if a.aware and sigma > 0 and name != "mppi" else {}
                    for name in names}
            configs = {name: ControllerConfig(name, K, T, options=told[name]) for name in names}
            grid = [(family, scene, seed, name, Episode(sc, configs[name], seed, sigma, max_steps))
                    for family, scene, sc, seed in scenes(fields, seeds) for name in names]
            with tempfile.TemporaryDirectory() as tmp:
                res = run_sweep([ep for *_, ep in grid], os.path.join(tmp, "episodes.jsonl"), progress=False)
            records: dict[tuple[str, str], list[dict]] = {}
            for family, scene, seed, name, ep in grid:
                r = res.records[ep.ident]
                if r.error is not None:
                    raise RuntimeError(f"{r.key} seed {r.seed}: {r.error}")
                rec = dict(family=family, scene=scene, seed=seed, K=K, T=T, disturbance=sigma, controller=name,
                           told=bool(told[name]), reached=r.reached, collided=r.collided, steps=r.steps,
                           ms_per_step=r.ms_per_step, min_barrier=r.min_barrier, failure=r.failure)
                records.setdefault((family, name), []).append(rec)
                if out:
                    out.write(json.dumps(rec) + "\n")
                    out.flush()
            for (family, name), rs in records.items():
                ok = [r for r in rs if r["reached"] and not r["collided"]]
                timeout = sum(not r["reached"] and not r["collided"] for r in rs)
                steps = statistics.median(r["steps"] for r in ok) if ok else float("nan")
                ms = statistics.median(r["ms_per_step"] for r in rs if r["ms_per_step"] is not None)
                print(f"| {family} | {K} | {sigma:g} | {name} | {len(rs)} | {len(ok)} | "
                      f"{sum(r['collided'] for r in rs)} | {timeout} | {steps:g} | {ms:.1f} |", flush=True)
    print(f"# {time.time() - tic:.0f} s")
    if out:
        out.close()


if __name__ == "__main__":
    main()
