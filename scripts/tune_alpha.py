"""Sweep alpha (and lambda_, gamma) of the controllers on the paper's scenarios; prints a success table.

Chooses the defaults ``DEFAULT_ALPHA`` / ``DEFAULT_LAMBDA`` / ``DEFAULT_GAMMA`` of
:mod:`torch_mppi_cbf.controllers.base` by measurement. Scenarios: :meth:`Scenario.builtin` ``single`` and
``narrow`` (paper Sec. V-B, V-C: start ``(0, 0)`` heading 0, goal ``(4, 4)``, ``v_des = 2``, ``dt = 0.05``,
goal tolerance 0.1), or any built-in scene (``--scenarios single,narrow,crossing,corridor,boxes``), at most
``--max-steps`` steps; ``--from-rest`` adds each scene from rest with a speed limit at the nominal (``u_min = (0,
-4)``, ``u_max = (3, 4)``, ``u_init = 0``: the limits of ``scripts/bench_from_rest.py``); ``--option NAME=VALUE``
sets a further (float) controller option in every configuration.

The grid (controller x scenario x K x alpha x lambda x gamma, seeds ``--seed .. --seed + --seeds - 1``)
runs on the experiment engine (:mod:`torch_mppi_cbf.experiments`): the seeds of one configuration are
``E`` environments of one batched controller (``loop="batch"``), its generator seeded with the first
seed; each environment's plant is seeded with its own seed. An episode stops at the goal, the step limit
or a deadlock (less than 0.25 m of progress towards the goal over 40 steps); a collision is recorded, not
stopped. Rates come with Wilson 95 % intervals.

The sweeps behind the defaults (docs/controllers.md, "Defaults chosen by measurement")::

    python scripts/tune_alpha.py --controllers mppi-cbf --alphas 0.5,1,2,5,10 --lambdas 1,10,100 --samples 50,100 --seeds 10
    python scripts/tune_alpha.py --controllers mppi-cbf --scenarios narrow --alphas 5,10 --lambdas 1,10 --samples 100 --seeds 10
    python scripts/tune_alpha.py --controllers mppi-cbf --scenarios single --alphas 5,10 --lambdas 1,10 --samples 200,500 --seeds 10
    python scripts/tune_alpha.py --controllers mppi,shield --alphas 5 --lambdas 1,10 --samples 50,100 --seeds 10
    python scripts/tune_alpha.py --controllers mppi-cbf --condition discrete --alphas 5 --lambdas 1 --gammas 0.1,0.3,0.6 --samples 50 --seeds 10

The default ``alpha = DEFAULT_ALPHA_DT / dt`` (10 on these scenes, ``dt = 0.05``), at the controllers' current defaults::

    python scripts/tune_alpha.py --controllers mppi-cbf --scenarios single,narrow,crossing,corridor,boxes --from-rest --alphas 5,10,20 --lambdas 1 --samples 100 --seeds 20 --workers 2
    python scripts/tune_alpha.py --controllers filtered,shield --scenarios single,narrow,crossing,corridor,boxes --from-rest --alphas 5,10 --lambdas 1 --samples 100 --seeds 20 --workers 2
    python scripts/tune_alpha.py --controllers mppi --scenarios single,narrow,crossing,corridor,boxes --from-rest --alphas 10 --lambdas 1 --samples 100 --seeds 20
"""

from __future__ import annotations

import argparse
import itertools
import os
import tempfile

import torch

from torch_mppi_cbf.experiments import ControllerConfig, Grid, Rules, Scene, cases, make_executor, run_sweep, summarize
from torch_mppi_cbf.experiments.executors import EXECUTORS
from torch_mppi_cbf.experiments.stats import group
from torch_mppi_cbf.experiments.tables import markdown_table, num, rate_cell

FROM_REST = dict(u_min=(0.0, -4.0), u_max=(3.0, 4.0))
"""``--from-rest``: no reversing, the speed limit at the nominal ``u_init = 0``."""
REST_SCENES = ("single", "narrow", "corridor")
"""The scenes ``--from-rest`` adds (of those given)."""
HEADER = ("controller", "scenario", "K", "alpha", "lambda", "gamma", "success", "collision", "deadlock", "timeout",
          "steps (median of successes)", "ms/step (batch of E)")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", default="mppi-cbf")
    p.add_argument("--scenarios", default="single,narrow")
    p.add_argument("--alphas", default="0.5,1,2,5")
    p.add_argument("--lambdas", default="10")
    p.add_argument("--gammas", default="0.1", help="used with --condition discrete")
    p.add_argument("--condition", default="continuous", choices=("continuous", "discrete"))
    p.add_argument("--samples", default="50,100")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--seeds", type=int, default=10, help="number of environments (seeds) per configuration")
    p.add_argument("--seed", type=int, default=0, help="first seed (it also seeds the batched controller)")
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--from-rest", action="store_true", help="also single, narrow, corridor with u_min = (0, -4), u_max = (3, 4)")
    p.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                   help="a further controller option for every configuration, a float (repeatable), e.g. spread_floor=0.4")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1: in this process)")
    p.add_argument("--executor", default="local", choices=EXECUTORS)
    p.add_argument("--out", default=None, help="directory for episodes.jsonl (default: a temporary one)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    floats = lambda s: [float(v) for v in s.split(",")]  # noqa: E731
    extra = {}
    for item in a.option:
        name, sep, value = item.partition("=")
        try:
            extra[name] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name:
            p.error(f"--option: expected NAME=FLOAT, got {item!r}")
    configs = [
        ControllerConfig(name, K, a.horizon, options={"alpha": alpha, "lambda_": lam, "gamma": gamma,
                                                      "condition": a.condition, **extra})
        for name, K, alpha, lam, gamma in itertools.product(
            a.controllers.split(","), [int(k) for k in a.samples.split(",")], floats(a.alphas), floats(a.lambdas),
            floats(a.gammas))
    ]  # fmt: skip
    scenes = [Scene(name) for name in a.scenarios.split(",")]
    if a.from_rest:
        scenes += [Scene(name, **FROM_REST) for name in a.scenarios.split(",") if name in REST_SCENES]
    grid = Grid(configs, cases(scenes, range(a.seed, a.seed + a.seeds)), max_steps=a.max_steps)
    rules = Rules(stop_on_stall=True)
    print(f"# tune_alpha: T={a.horizon}, {a.seeds} seeds (envs), condition={a.condition}, max_steps={a.max_steps}; "
          + rules.describe())
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(a.out or tmp, "episodes.jsonl")
        result = run_sweep(grid.episodes(), path, rules=rules, executor=make_executor(a.executor, workers=a.workers),
                           loop="batch", batch_size=a.seeds, progress=False)
    rows = []
    for recs in group(result.of(grid.episodes()), lambda r: r.key).values():
        s, r, opts = summarize(recs), recs[0], recs[0].config["options"]
        rows.append([r.config["controller"], r.scene["key"], str(r.config["samples"]), f"{opts['alpha']:g}",
                     f"{opts['lambda_']:g}", f"{opts['gamma']:g}", rate_cell(s["success"]), rate_cell(s["collision"]),
                     rate_cell(s["deadlock"]), rate_cell(s["timeout"]), num(s["steps_median"], "g"),
                     num(s["ms_per_step"], ".1f")])
    print(markdown_table(HEADER, rows), flush=True)


if __name__ == "__main__":
    main()
