"""Position barriers with the high-order CBF against stopping-distance barriers, on acceleration-controlled models.

MPPI-CBF at its defaults but ``alpha = 5`` (:data:`ALPHA`; ``objective="floor"``, ``safe_update=True``, ``limits="saturate"``: the samples clamped,
the program holds the barrier rows only) and with ``limits="rows"`` (the limits as rows of the program), with action limits; two
barrier setups per model: the position barrier with ``condition="hocbf"`` and
:class:`~torch_mppi_cbf.cbf.stopping.StoppingDistance` around the same obstacles (``a_max`` the acceleration
limit) with ``condition="continuous"``. Models: ``DoubleIntegrator2D`` (``|a_i| <= 2``), ``DynamicUnicycle``
(``|a| <= 2``, ``|omega| <= 2``), ``KinematicBicycle(speed_state=True)`` (``|a| <= 2``, ``|delta| <= 0.6``, rear
axle, wheelbase 0.5; in the car-following scene the highway setup ``dt = 0.2``, wheelbase 5, ``reference="center"``,
``|a| <= 5``, ``|delta| <= 0.3``, ellipse cars). Scenes: ``clutter`` (8 static circles between start and goal,
laid out per seed) and ``follow`` (a slower car ahead in the lane, its gap and speed per seed; a second car in the
next lane for the bicycle). ``limits="rows"`` is not run for the bicycle: 8 to 9 s per call at K = 100, T = 15 (its
rows are not axis-aligned, so the interior point solves every program).

Per episode (one seed): ``infeasible`` the share of the horizon's safe-distribution programs with status
INFEASIBLE (``ctrl.last.status``), ``beyond limits`` the share of those programs with a barrier row that no action
within the limits satisfies (``max_{u_min <= v <= u_max} a_j^T v < b_j``, the rows at the sampled states,
linearised around ``u = 0`` for the bicycle), ``collided`` a state inside an obstacle (the obstacles' own
barrier < 0), ``reached`` within 0.5 m of the goal (clutter), ``progress`` the distance travelled along the lane
(follow), and the time per controller call (one torch thread). Cells: mean [min, max] over seeds.

Example:
    python scripts/bench_stopping.py --seeds 4
    python scripts/bench_stopping.py --seeds 4 --limits rows --scenes follow --models "double integrator,dynamic unicycle"
    python scripts/bench_stopping.py --quick --no-write   # smoke test (1 seed, K = 8, T = 4, 4 steps)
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
import warnings

import torch

from torch_mppi_cbf import (
    MPPICBF,
    CircleObstacles,
    DoubleIntegrator2D,
    DynamicUnicycle,
    EllipseObstacles,
    GoalCost,
    KinematicBicycle,
    StoppingDistance,
)
from torch_mppi_cbf.experiments.tables import write_section
from torch_mppi_cbf.solver.safe_distribution import Status

START, END = "<!-- bench_stopping:start -->", "<!-- bench_stopping:end -->"
MODELS = ("double integrator", "dynamic unicycle", "bicycle (speed state)")
SCENES = ("clutter", "follow")
VARIANTS = ("position + hocbf", "stopping + continuous")
LIMITS = ("saturate", "rows")
ALPHA = 5.0
"""The class-K gain of both setups (``alpha = alpha2`` for ``hocbf``): the gain the tables in docs/models.md and
BENCHMARKS.md were measured at, and the highway example's for the stopping-distance barrier (the continuous
condition's default would be ``1 / (2 dt)``: 10 at ``dt = 0.05``, 2.5 for the car at ``dt = 0.2``)."""


def model(name: str, scene: str):
    """``(dynamics, u_min, u_max, a_max)``."""
    if name == "double integrator":
        return DoubleIntegrator2D(), [-2.0, -2.0], [2.0, 2.0], 2.0
    if name == "dynamic unicycle":
        return DynamicUnicycle(), [-2.0, -2.0], [2.0, 2.0], 2.0
    if scene == "follow":
        return KinematicBicycle(dt=0.2, wheelbase=5.0, speed_state=True, reference="center"), [-5.0, -0.3], [5.0, 0.3], 5.0
    return KinematicBicycle(speed_state=True, wheelbase=0.5), [-2.0, -0.6], [2.0, 0.6], 2.0


def start_state(name: str, speed: float) -> torch.Tensor:
    if name == "double integrator":
        return torch.tensor([0.0, 0.0, speed, 0.0])
    return torch.tensor([0.0, 0.0, 0.0, speed])


def scene_setup(name: str, scene: str, seed: int):
    """``(obstacles, start state, goal, v_des, steps)``."""
    g = torch.Generator().manual_seed(1000 + seed)
    if scene == "clutter":
        centers, radii = [], []
        while len(centers) < 8:  # circles between start (0, 0) and goal (10, 0), apart from each other
            c = torch.rand(2, generator=g) * torch.tensor([6.0, 4.0]) + torch.tensor([2.0, -2.0])
            r = float(0.3 + 0.3 * torch.rand((), generator=g))
            if all(float((c - o).norm()) > r + q + 0.4 for o, q in zip(centers, radii)):
                centers.append(c)
                radii.append(r)
        obs = CircleObstacles(torch.stack(centers), torch.tensor(radii))
        return obs, start_state(name, 0.0), [10.0, 0.0], 2.0, 160
    gap = 6.0 + 4.0 * float(torch.rand((), generator=g))
    if name.startswith("bicycle"):  # highway: 25 m/s behind a car at 18-22 m/s, another car in the next lane
        speed = 18.0 + 4.0 * float(torch.rand((), generator=g))
        obs = EllipseObstacles([[5 * gap, 0.0], [5 * gap - 30.0, 4.0]], [[2.5, 1.0], [2.5, 1.0]],
                               velocities=[[speed, 0.0], [speed + 3.0, 0.0]])
        return obs, start_state(name, 25.0), [2000.0, 0.0], 25.0, 50
    speed = 1.0 + float(torch.rand((), generator=g))
    obs = CircleObstacles([[gap, 0.0]], [1.0], velocities=[[speed, 0.0]])
    return obs, start_state(name, 3.0), [200.0, 0.0], 3.0, 100


def rows_beyond_limits(ctrl, t: float) -> torch.Tensor:
    """``(K, T)`` bool: a barrier row at the sampled state that no action within the limits satisfies."""
    xs = ctrl.last.states[..., :-1, :]  # (K, T, n)
    times = t + torch.arange(xs.shape[-2], dtype=xs.dtype) * ctrl.dynamics.dt
    with torch.no_grad():
        A, b, _ = ctrl.rows(xs, torch.zeros(ctrl.control_dim, dtype=xs.dtype), times, limits=False)
    best = torch.maximum(A * ctrl.u_min, A * ctrl.u_max).sum(-1)  # max over the box of a_j^T v
    return (best < b - 1e-6 * (1.0 + b.abs())).any(-1)


def episode(name: str, scene: str, variant: str, seed: int, K: int, T: int, max_steps: int | None,
            limits: str = "saturate") -> dict:
    dyn, lo, hi, a_max = model(name, scene)
    obs, x, goal, v_des, steps = scene_setup(name, scene, seed)
    steps = steps if max_steps is None else min(steps, max_steps)
    if variant == "stopping + continuous":
        barrier, condition = StoppingDistance(obs, dyn, a_max=a_max), "continuous"
    else:
        barrier, condition = obs, "hocbf"
    torch.manual_seed(seed)
    cost = GoalCost(goal, v_des=v_des, arrive_radius=1.0 if scene == "clutter" else 0.0)
    ctrl = MPPICBF(dyn, cost, barrier, num_samples=K, horizon=T, u_min=lo, u_max=hi, condition=condition,
                  limits=limits, alpha=ALPHA)
    infeasible, beyond, times = [], [], []
    collided = reached = False
    t = 0.0
    for _ in range(steps):
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # void-row notices of the position barrier's rows
            t0 = time.perf_counter()
            u = ctrl(x, t)
            times.append(time.perf_counter() - t0)
        infeasible.append(float((ctrl.last.status == Status.INFEASIBLE.value).double().mean()))
        beyond.append(float(rows_beyond_limits(ctrl, t).double().mean()))
        x = dyn.step(x, u.detach())
        t += dyn.dt
        if float(obs(x, t).min()) < 0:
            collided = True
            break
        if scene == "clutter" and float((x[:2] - torch.tensor(goal)).norm()) < 0.5:
            reached = True
            break
    return {"infeasible": statistics.fmean(infeasible), "beyond": statistics.fmean(beyond), "collided": collided,
            "reached": reached, "progress": float(x[0]), "ms": 1e3 * statistics.median(times)}


def _cell(values, fmt="{:.1%}") -> str:
    return f"{fmt.format(statistics.fmean(values))} [{fmt.format(min(values))}, {fmt.format(max(values))}]"


def table(results: dict, seeds: int) -> str:
    lines = ["| model | scene | limits | barrier + condition | infeasible programs | rows beyond the limits | collisions | "
             "reached / progress (m) | ms per call |", "|---|---|---|---|---|---|---|---|---|"]
    for name in MODELS:
        for scene in SCENES:
            for limits, variant in ((lim, v) for lim in LIMITS for v in VARIANTS):
                eps = results.get((name, scene, limits, variant))
                if not eps:
                    continue
                ok = (f"{sum(e['reached'] for e in eps)}/{len(eps)}" if scene == "clutter"
                      else _cell([e["progress"] for e in eps], "{:.1f}"))
                lines.append(f"| {name} | {scene} | {limits} | {variant} | {_cell([e['infeasible'] for e in eps])} | "
                             f"{_cell([e['beyond'] for e in eps])} | {sum(e['collided'] for e in eps)}/{len(eps)} | "
                             f"{ok} | {statistics.median(e['ms'] for e in eps):.1f} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--horizon", type=int, default=15)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--models", default=",".join(MODELS), help="comma-separated subset of: " + ", ".join(MODELS))
    p.add_argument("--scenes", default=",".join(SCENES), help="comma-separated subset of: " + ", ".join(SCENES))
    p.add_argument("--limits", default="saturate", help="comma-separated subset of: " + ", ".join(LIMITS))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--no-write", action="store_true", help="print only, do not update BENCHMARKS.md")
    a = p.parse_args(argv)
    if a.quick:
        a.seeds, a.samples, a.horizon, a.max_steps = 1, 8, 4, 4
    picked = {}
    for flag, value, known in (("--models", a.models, MODELS), ("--scenes", a.scenes, SCENES), ("--limits", a.limits, LIMITS)):
        picked[flag] = [v.strip() for v in value.split(",")]
        for v in picked[flag]:
            if v not in known:
                raise SystemExit(f"{flag}: unknown value {v!r}; choose from {', '.join(known)}")
    torch.set_num_threads(1)
    results: dict = {}
    for name in picked["--models"]:
        for scene in picked["--scenes"]:
            for limits in picked["--limits"]:
                if limits == "rows" and name.startswith("bicycle"):
                    continue  # limits="rows": several seconds per call (the interior point on every program)
                for variant in VARIANTS:
                    results[(name, scene, limits, variant)] = [
                        episode(name, scene, variant, s, a.samples, a.horizon, a.max_steps, limits) for s in range(a.seeds)]
                    print(f"{name} / {scene} / {limits} / {variant}: done", file=sys.stderr, flush=True)
    out = table(results, a.seeds)
    command = shlex.join(["python", "scripts/bench_stopping.py", *(sys.argv[1:] if argv is None else argv)])
    out += (f"\n\nMPPI-CBF defaults but alpha = {ALPHA:g} (limits as given), K = {a.samples}, T = {a.horizon}, seeds 0..{a.seeds - 1}; cells: mean [min, max] "
            f"over seeds (ms: median of the per-episode medians). `{command}`; "
            f"{torch.get_num_threads()} thread, torch {torch.__version__}, {platform.machine()} ({os.cpu_count()} cores), "
            f"Python {platform.python_version()}.")
    print(out)
    if not a.no_write and not a.quick:
        tag = "-".join(picked["--limits"])
        write_section("BENCHMARKS.md", START.replace(":start", f":{tag}:start"), END.replace(":end", f":{tag}:end"),
                      f"## Stopping-distance barriers against the high-order CBF (limits: {', '.join(picked['--limits'])})\n\n" + out)
    return results


if __name__ == "__main__":
    main()
