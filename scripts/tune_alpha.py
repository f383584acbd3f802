"""Sweep alpha (and lambda_, gamma) of the controllers on the paper's scenarios; prints a success table.

Chooses the defaults ``DEFAULT_ALPHA`` / ``DEFAULT_LAMBDA`` / ``DEFAULT_GAMMA`` of
:mod:`torch_mppi_cbf.controllers.base` by measurement. Scenarios (paper Sec. V-B, V-C): start
``(0, 0)`` with heading 0, goal ``(4, 4)``, ``v_des = 2``, ``dt = 0.05``, goal tolerance 0.1, at most
200 steps;

* ``single``: one obstacle at ``(2.2, 2.0)``, radius 0.5;
* ``narrow``: three radius-0.5 circles centred on the line ``x + y = 4``, the middle one at ``(2, 2)``,
  0.2 apart (centre spacing 1.2 along the line).

An episode: ``u = ctrl(x); x = dyn.step(x, u)`` until ``||p - goal|| <= tol`` or the step limit; collided
if any executed state has ``min_j h_j < 0``. The seeds of one configuration run as ``E`` independent
environments of one batched controller (each with its own noise and nominal); finished environments
are frozen.

The sweeps behind the defaults (README, "Defaults chosen by measurement")::

    python scripts/tune_alpha.py --controllers mppi-cbf --alphas 0.5,1,2,5,10 --lambdas 1,10,100 --samples 50,100 --seeds 10
    python scripts/tune_alpha.py --controllers mppi-cbf --scenarios narrow --alphas 5,10 --lambdas 1,10 --samples 100 --seeds 10
    python scripts/tune_alpha.py --controllers mppi-cbf --scenarios single --alphas 5,10 --lambdas 1,10 --samples 200,500 --seeds 10
    python scripts/tune_alpha.py --controllers mppi,shield --alphas 5 --lambdas 1,10 --samples 50,100 --seeds 10
    python scripts/tune_alpha.py --controllers mppi-cbf --condition discrete --alphas 5 --lambdas 1 --gammas 0.1,0.3,0.6 --samples 50 --seeds 10
"""

from __future__ import annotations

import argparse
import itertools
import time

import torch

from torch_mppi_cbf.barriers import CircleObstacles
from torch_mppi_cbf.controllers import MPPI, MPPICBF, ShieldedMPPI
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import Unicycle
from torch_mppi_cbf.scenarios import Scenario

GOAL = (4.0, 4.0)
CONTROLLERS = {"mppi": MPPI, "shield": ShieldedMPPI, "mppi-cbf": MPPICBF}


def obstacles(name: str) -> tuple[list[list[float]], list[float]]:
    """Centres and radii of the built-in scenario ``name`` (:meth:`Scenario.builtin`)."""
    rows = Scenario.builtin(name).obstacles
    return [[x, y] for x, y, _ in rows], [r for _, _, r in rows]


@torch.no_grad()
def run_batch(ctrl, dyn, barrier, E: int, max_steps: int = 200, tol: float = 0.1):
    """Run ``E`` environments to the goal; returns reached (E,), collided (E,), steps (E,), ms/step."""
    goal = torch.tensor(GOAL)
    x = torch.zeros(E, 3)
    done = torch.zeros(E, dtype=torch.bool)
    collided = torch.zeros(E, dtype=torch.bool)
    steps = torch.full((E,), max_steps)
    t0 = time.perf_counter()
    k = 0
    for k in range(max_steps):
        u = ctrl(x)
        x = torch.where(done[:, None], x, dyn.step(x, u))
        collided |= ~done & (barrier(x).amin(-1) < 0)
        arrived = ~done & (torch.linalg.vector_norm(x[:, :2] - goal, dim=-1) <= tol)
        steps = torch.where(arrived, k + 1, steps)
        done |= arrived
        if bool(done.all()):
            break
    ms = (time.perf_counter() - t0) / (k + 1) * 1e3
    return done, collided, steps, ms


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
    p.add_argument("--seed", type=int, default=0, help="generator seed of the batched controller")
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    floats = lambda s: [float(v) for v in s.split(",")]  # noqa: E731
    dyn = Unicycle(dt=0.05)
    cost = GoalCost(torch.tensor(GOAL), v_des=2.0)
    print(f"# tune_alpha: T={a.horizon}, {a.seeds} seeds (envs), condition={a.condition}, max_steps={a.max_steps}")
    print("| controller | scenario | K | alpha | lambda | gamma | success | collision | stalled | steps (median of reached) | ms/step (batch) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, scen, K, alpha, lam, gamma in itertools.product(
        a.controllers.split(","), a.scenarios.split(","), [int(k) for k in a.samples.split(",")],
        floats(a.alphas), floats(a.lambdas), floats(a.gammas),
    ):  # fmt: skip
        barrier = CircleObstacles(*obstacles(scen))
        ctrl = CONTROLLERS[name](
            dyn, cost, barrier, num_samples=K, horizon=a.horizon, alpha=alpha, lambda_=lam,
            gamma=gamma, condition=a.condition, seed=a.seed,
        )  # fmt: skip
        reached, collided, steps, ms = run_batch(ctrl, dyn, barrier, a.seeds, a.max_steps)
        ok = reached & ~collided
        med = int(steps[reached].median()) if bool(reached.any()) else float("nan")
        print(
            f"| {name} | {scen} | {K} | {alpha:g} | {lam:g} | {gamma:g} | {ok.float().mean():.2f} | "
            f"{collided.float().mean():.2f} | {(~reached).float().mean():.2f} | {med} | {ms:.1f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
