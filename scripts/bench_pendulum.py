"""A torque-limited swing-up with a speed barrier: gymnasium's ``Pendulum-v1`` driven by MPPI and MPPI-CBF.

An environment nobody here wrote (the optional extra ``[sim]`` installs gymnasium). The controllers' model is
the environment's own step (``g = 10``, ``m = l = 1``, ``dt = 0.05``, semi-implicit Euler, speed clipped to
8 rad/s, as :class:`~torch_mppi_cbf.dynamics.FunctionDynamics`), their cost its reward negated,
``angle_normalize(theta)^2 + 0.1 theta_dot^2 + 0.001 u^2``, the torque limits ``|u| <= 2`` as ``u_min`` /
``u_max``, and a barrier ``|theta_dot| <= 6`` (two rows, ``6 - theta_dot`` and ``6 + theta_dot``; MPPI sees it as
its collision penalty). The swing-up needs saturated torque: it pumps energy at the limits.

Rows: MPPI; MPPI-CBF at its defaults (``limits="saturate"``: the samples and the action clamped to the box, a
program mean beyond a limit moved into it; ``objective="floor"``; ``alpha = DEFAULT_ALPHA_DT / dt = 10``), at its
defaults with ``alpha = 5`` (``alpha dt = 0.25``) and ``alpha = 20``
(``alpha dt = 1``), with the exploring objective (also at ``alpha = 5``), with the paper's objective, and with the limits as
chance rows of the program (``limits="rows"``) with the paper's or the exploring objective; pytorch_mppi 0.9.1's MPPI where installed (extra ``[bench]``; no barrier). Per
controller over the seeds: the episode return (the sum of gymnasium's rewards), the share of steps beyond the
speed barrier (``|theta_dot| > 6``), the share of steps outside the barrier's condition at ``alpha = 5``
(:func:`outside_decay`: steps that no controller holding that condition could take), the largest ``|u|`` applied (within the limits) and the time per call.
Every controller starts from the environment's ``reset(seed=s)`` state and samples with its own seed ``s``.

Example:
    python scripts/bench_pendulum.py --seeds 10
    python scripts/bench_pendulum.py --quick --no-write   # smoke test (1 seed, K = 8, T = 4, 5 steps)
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import shlex
import statistics
import sys
import time

import torch

from torch_mppi_cbf import MPPI, MPPICBF, Barrier, FunctionDynamics
from torch_mppi_cbf.experiments.tables import write_section

START, END = "<!-- bench_pendulum:start -->", "<!-- bench_pendulum:end -->"
G, MASS, LENGTH, DT, MAX_SPEED, MAX_TORQUE = 10.0, 1.0, 1.0, 0.05, 8.0, 2.0
SPEED_LIMIT = 6.0
SLOW_ALPHA = 5.0
"""The gain of the condition column (``alpha dt = 0.25`` here: half the default's)."""
VARIANTS = ("MPPI", "MPPI-CBF (saturate, floor: the defaults)", "MPPI-CBF (the defaults, alpha 5)",
            "MPPI-CBF (the defaults, alpha 20)",
            "MPPI-CBF (saturate, explore)", "MPPI-CBF (saturate, explore, alpha 5)", "MPPI-CBF (saturate, paper)",
            "MPPI-CBF (rows, paper)", "MPPI-CBF (rows, explore)", "pytorch_mppi 0.9.1")


def pendulum_step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """gymnasium's ``Pendulum-v1`` step on states ``(..., 2) = (theta, theta_dot)`` and torques ``(..., 1)``."""
    th, thdot = x[..., 0], x[..., 1]
    thdot = thdot + (3 * G / (2 * LENGTH) * torch.sin(th) + 3.0 / (MASS * LENGTH**2) * u[..., 0]) * DT
    thdot = thdot.clamp(-MAX_SPEED, MAX_SPEED)
    return torch.stack((th + thdot * DT, thdot), -1)


def angle_normalize(th: torch.Tensor) -> torch.Tensor:
    return torch.remainder(th + math.pi, 2 * math.pi) - math.pi


def cost(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """gymnasium's reward negated."""
    return angle_normalize(x[..., 0]) ** 2 + 0.1 * x[..., 1] ** 2 + 0.001 * u[..., 0] ** 2


class SpeedLimit(Barrier):
    """``h = (limit - theta_dot, limit + theta_dot)``: ``|theta_dot| <= limit``."""

    num_constraints = 2

    def __init__(self, limit: float = SPEED_LIMIT) -> None:
        super().__init__()
        self.limit = float(limit)

    def forward(self, x):
        return torch.stack((self.limit - x[..., 1], self.limit + x[..., 1]), -1)


def controller(name: str, samples: int, horizon: int, seed: int, noise: float, lam: float):
    dyn = FunctionDynamics(pendulum_step, 2, 1, DT)
    common = dict(num_samples=samples, horizon=horizon, noise_sigma=[[noise**2]], lambda_=lam, u_min=[-MAX_TORQUE],
                  u_max=[MAX_TORQUE], seed=seed)
    if name == "MPPI":
        return MPPI(dyn, cost, SpeedLimit(), **common)
    if name.startswith("MPPI-CBF"):
        options = {"MPPI-CBF (saturate, floor: the defaults)": {}, "MPPI-CBF (the defaults, alpha 20)": {"alpha": 20.0},
                   "MPPI-CBF (the defaults, alpha 5)": {"alpha": 5.0},
                   "MPPI-CBF (saturate, explore)": {"objective": "explore"},
                   "MPPI-CBF (saturate, explore, alpha 5)": {"objective": "explore", "alpha": 5.0},
                   "MPPI-CBF (saturate, paper)": {"objective": "paper"},
                   "MPPI-CBF (rows, paper)": {"limits": "rows", "objective": "paper"},
                   "MPPI-CBF (rows, explore)": {"limits": "rows", "objective": "explore"}}[name]
        return MPPICBF(dyn, cost, SpeedLimit(), **{"condition": "continuous", **options}, **common)
    import pytorch_mppi

    torch.manual_seed(seed)
    ctrl = pytorch_mppi.MPPI(pendulum_step, lambda x, u: cost(x, u), 2, torch.tensor([[noise**2]]), num_samples=samples,
                             horizon=horizon, lambda_=lam, u_min=torch.tensor([-MAX_TORQUE]), u_max=torch.tensor([MAX_TORQUE]))
    return lambda x: ctrl.command(x)


def episode(name: str, seed: int, a) -> dict:
    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    env.reset(seed=seed)
    ctrl = controller(name, a.samples, a.horizon, seed, a.noise, a.lam)
    total, beyond, outside, umax, times = 0.0, 0, 0, 0.0, []
    with torch.no_grad():
        for _ in range(a.steps):
            x = torch.tensor(env.unwrapped.state, dtype=torch.get_default_dtype())
            start = time.perf_counter()
            u = ctrl(x)
            times.append(time.perf_counter() - start)
            u = u.reshape(1).to(torch.float64)
            if not bool(torch.isfinite(u).all()):
                raise RuntimeError(f"{name}: non-finite action {u}")
            _, reward, _, _, _ = env.step(u.numpy())
            total += float(reward)
            umax = max(umax, abs(float(u[0])))
            speed = float(env.unwrapped.state[1])
            beyond += int(abs(speed) > SPEED_LIMIT)
            outside += int(outside_decay(float(x[1]), speed))
    env.close()
    return {"return": total, "beyond": beyond / a.steps, "outside": outside / a.steps, "umax": umax,
            "ms": 1e3 * statistics.median(times)}


def outside_decay(speed: float, speed_next: float, alpha: float = SLOW_ALPHA) -> bool:
    """Whether the executed step leaves the barrier's continuous condition at the gain ``alpha``: the step's
    ``dh/dt = (h(x_{k+1}) - h(x_k)) / dt`` (exactly the derivative at ``x_k`` of the semi-implicit Euler model while
    the speed is not clipped) below ``-alpha h(x_k)`` on either row."""
    rows = ((SPEED_LIMIT - speed, SPEED_LIMIT - speed_next), (SPEED_LIMIT + speed, SPEED_LIMIT + speed_next))
    return any((h1 - h0) / DT < -alpha * h0 - 1e-9 for h0, h1 in rows)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--samples", type=int, default=200)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--noise", type=float, default=2.0, help="sampling standard deviation of the torque (N m)")
    p.add_argument("--lam", type=float, default=1.0, help="temperature lambda")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--no-write", action="store_true", help="print only, do not update BENCHMARKS.md")
    a = p.parse_args(argv)
    if a.quick:
        a.seeds, a.samples, a.horizon, a.steps = 1, 8, 4, 5
    torch.set_num_threads(1)
    try:
        import pytorch_mppi  # noqa: F401

        names = VARIANTS
    except ImportError:
        names = VARIANTS[:-1]
    out = {}
    for name in names:
        runs = [episode(name, s, a) for s in range(a.seeds)]
        out[name] = runs
        r = [e["return"] for e in runs]
        print(f"{name}: return {statistics.mean(r):.1f} [{min(r):.1f}, {max(r):.1f}]", flush=True)
    rows = [f"| controller | return, mean [min, max] | steps beyond the speed barrier | steps outside alpha = {SLOW_ALPHA:g}'s "
            "condition | largest \\|u\\| | ms per call (median) |", "|---|---|---|---|---|---|"]
    for name, runs in out.items():
        r = [e["return"] for e in runs]
        rows.append(f"| {name} | {statistics.mean(r):.1f} [{min(r):.1f}, {max(r):.1f}] | "
                    f"{100 * statistics.mean(e['beyond'] for e in runs):.1f} % | "
                    f"{100 * statistics.mean(e['outside'] for e in runs):.1f} % | {max(e['umax'] for e in runs):.3f} | "
                    f"{statistics.mean(e['ms'] for e in runs):.1f} |")
    text = "\n".join(rows) + (
        f"\n\nSeeds 0..{a.seeds - 1} (gymnasium's reset seed and the controllers' sampling seed), {a.steps} steps, K = "
        f"{a.samples}, T = {a.horizon}, noise std {a.noise} N m, lambda {a.lam}, |u| <= {MAX_TORQUE}, barrier |theta_dot| <= "
        f"{SPEED_LIMIT}; torch {torch.__version__}, 1 thread, {platform.machine()} ({os.cpu_count()} cores), "
        f"Python {platform.python_version()}.\n\nCommand: `python scripts/bench_pendulum.py "
        f"{shlex.join(argv if argv is not None else sys.argv[1:])}`")
    print(text)
    if not a.no_write and not a.quick:
        write_section("BENCHMARKS.md", START, END, "## Torque-limited swing-up (gymnasium Pendulum-v1)\n\n" + text)
    return out


if __name__ == "__main__":
    main()
