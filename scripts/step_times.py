#!/usr/bin/env python
"""Time of each control step along a closed loop, and where the native solver's programs end.

One batched controller of ``--envs`` robots on a scene of ``scripts/bench_models.py`` (same model, limits,
noise, K, T), stepped ``--steps`` times on the deterministic plant (saturating at the limits) by the
package's closed loop (:class:`~torch_mppi_cbf.sim.loop.Loop`, timed); per control step an observer prints the
wall time of the call and, for MPPI-CBF, the share of the step's programs each stage
of the native solver certifies (``NativeSafeDistribution.stage_of`` on the programs captured by a forward
pre-hook, run after the timed call and not timed). This is what shows where the time of a step goes as the
robots approach an obstacle.

    python scripts/step_times.py --model dynamic-unicycle --scene single --envs 10 --steps 45
    python scripts/step_times.py --model dynamic-unicycle --scene narrow --saturation    # limits not as rows
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_models import CONFIGS, LIMIT, MODELS, NOISE_STD  # noqa: E402

from torch_mppi_cbf.experiments import Scene  # noqa: E402
from torch_mppi_cbf.sim.loop import Loop, SceneBatch  # noqa: E402
from torch_mppi_cbf.sim.runner import build_controller  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="dynamic-unicycle", choices=tuple(MODELS))
    p.add_argument("--scene", default="single", help="single, narrow or field:SEED")
    p.add_argument("--envs", type=int, default=10)
    p.add_argument("--steps", type=int, default=45)
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--saturation", action="store_true", help="MPPI-CBF without limit rows (the plant saturates)")
    p.add_argument("--controller", default="mppi-cbf", choices=("mppi", "shield", "mppi-cbf"))
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    with torch.no_grad():  # evaluation (a context: main() called from a test must not change the grad mode)
        run(a)


def run(a: argparse.Namespace) -> None:
    lim = dict(dynamics=a.model, u_min=(-LIMIT, -LIMIT), u_max=(LIMIT, LIMIT))
    name, _, seed = a.scene.partition(":")
    scene = Scene(name, seed=int(seed or 0), **lim) if name == "field" else Scene(name, **lim)
    sc = scene.scenario()
    key = {"mppi": "mppi", "shield": "shield", "mppi-cbf": "mppi-cbf" if a.saturation else "mppi-cbf-rows"}[a.controller]
    ctrl_name, opts, label = CONFIGS[key]
    noise = ((NOISE_STD**2, 0.0), (0.0, NOISE_STD**2))
    ctrl = build_controller(ctrl_name, sc, samples=a.samples, horizon=a.horizon, seed=0, num_envs=a.envs,
                            noise_sigma=noise, **opts)  # fmt: skip
    solver = getattr(getattr(ctrl, "layer", None), "solver", None)
    captured: list = []
    if solver is not None and hasattr(solver, "stage_of"):
        solver.register_forward_pre_hook(lambda mod, args: captured.append(tuple(t.clone() for t in args)))
    # robots a few cm apart, so that their rollouts differ
    starts = [dataclasses.replace(sc, start=(sc.start[0], sc.start[1] + float(dy), *sc.start[2:]))
              for dy in torch.linspace(-0.05, 0.05, a.envs).tolist()]
    loop = Loop(ctrl, SceneBatch(starts), timed=True)
    print(f"{label}, {a.model}, {a.scene}, E = {a.envs}, K = {a.samples}, T = {a.horizon}")
    print("step | ms | " + (" | ".join(stage.name for stage in solver.STAGES) if captured is not None and solver is not None else ""))
    times: list[float] = []

    class Shares:
        def on_step(self, loop, step) -> None:
            shares = ""
            if captured:
                stage = torch.cat([solver.stage_of(*args) for args in captured])
                shares = " | ".join(f"{100 * float((stage == i).double().mean()):.1f}%" for i in range(len(solver.STAGES)))
                captured.clear()
            times.append(step.ms)
            print(f"{step.k} | {step.ms:.0f} | {shares}", flush=True)

    loop.advance(a.steps, observers=[Shares()])
    print(f"mean {sum(times) / a.steps:.0f} ms per control step over {a.steps} steps")


if __name__ == "__main__":
    main()
