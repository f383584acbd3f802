"""MPPI, the shield and MPPI-CBF on the built-in obstacle scenes: success, collisions, steps,
clearance over seeds; the table of ``docs/obstacles.md``.

Every scene of :data:`torch_mppi_cbf.sim.scenarios.BUILTIN_SCENARIOS` (``crossing``, ``corridor``, ``boxes``
and the paper's ``single`` and ``narrow``) with each controller of the CLI at ``K`` samples and horizon
``T``, deterministic plant, one episode per seed: a grid on the experiment engine
(:func:`~torch_mppi_cbf.experiments.engine.run_sweep`, single-robot episodes; the seed drives the
controller's sampling), the positions kept exactly. The row ``blind`` is MPPI without its collision penalty, a robot that
ignores every obstacle: it shows where a scene's obstacles are in the way. The table goes to
the page ``--output`` (``docs/obstacles.md`` in the repository) between ``<!-- bench_obstacles:start -->`` and
``<!-- bench_obstacles:end -->`` (the file is created if missing), with a figure of the MPPI-CBF runs
(``--figure``); without ``--output`` it is printed only.

Example:
    torch-mppi-cbf bench obstacles                          # K = 100, T = 20, seeds 0..9, printed
    torch-mppi-cbf bench obstacles --quick                  # smoke test (K = 8, T = 4, 5 steps, seed 0)
    python scripts/bench_obstacles.py                       # in the repository: also writes docs/obstacles.md
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from torch_mppi_cbf.controllers.rows import default_alpha
from torch_mppi_cbf.experiments import ControllerConfig, EpisodeRecord, Grid, Keep, Scene, cases, run_sweep
from torch_mppi_cbf.experiments.grid import goal_distance_params
from torch_mppi_cbf.experiments.stats import wilson_interval
from torch_mppi_cbf.experiments.tables import write_section
from torch_mppi_cbf.sim.runner import CONTROLLERS as RUNNER_CONTROLLERS
from torch_mppi_cbf.sim.scenarios import BUILTIN_SCENARIOS, GOAL_DISTANCES, Scenario

PROG = "torch-mppi-cbf bench obstacles"
START, END = "<!-- bench_obstacles:start -->", "<!-- bench_obstacles:end -->"
# every controller of the runner with its defaults, and MPPI without its collision penalty
CONTROLLERS = {**{name: (name, {}) for name in RUNNER_CONTROLLERS}, "blind": ("mppi", {"collision_penalty": 0.0})}
KEEP = Keep(positions=True, digits=17)
"""The executed positions, exactly (the notes below the table read the end states)."""


@dataclass(frozen=True)
class Run:
    """What the table and the notes read of one episode record."""

    seed: int
    states: torch.Tensor
    steps: int
    reached: bool
    collided: bool
    min_clearance: float
    ms_per_step: float

    @property
    def success(self) -> bool:
        return self.reached and not self.collided

    @classmethod
    def of(cls, rec: EpisodeRecord) -> Run:
        if rec.error is not None:
            raise RuntimeError(f"{rec.key} seed {rec.seed}: {rec.error}")
        return cls(rec.seed, torch.tensor(rec.data["positions"], dtype=torch.float64), rec.steps, rec.reached,
                   rec.collided, rec.min_clearance, rec.ms_per_step)


def config(label: str, K: int, T: int) -> ControllerConfig:
    """The configuration of a row: a controller of the runner, or ``blind``."""
    name, options = CONTROLLERS[label]
    return ControllerConfig(name, K, T, options=options, label=label)


def run(scenes, controllers, seeds, K, T, max_steps, goal_distance: str = "euclidean"):
    """``{(scene, controller): [Run per seed]}``: the grid scenes x controllers x seeds on the engine, the
    scenes' running cost with ``goal_distance`` (the scene field)."""
    configs = {label: config(label, K, T) for label in controllers}
    scene_of = {name: Scene(name, **goal_distance_params(goal_distance)) for name in scenes}
    grid = Grid(list(configs.values()), cases(list(scene_of.values()), seeds), max_steps=max_steps, keep=KEEP)
    with tempfile.TemporaryDirectory() as tmp:
        res = run_sweep(grid.episodes(), os.path.join(tmp, "episodes.jsonl"), progress=False)
    out = {}
    for scene in scenes:
        for label in controllers:
            r = [Run.of(res.records[ep.ident]) for ep in grid.episodes()
                 if ep.scene == scene_of[scene] and ep.config == configs[label]]
            out[scene, label] = r
            print(f"{scene:9s} {label:9s} success {sum(x.success for x in r)}/{len(r)} collided "
                  f"{sum(x.collided for x in r)}/{len(r)} min clearance {min(x.min_clearance for x in r):.3f}", flush=True)
    return out


def table(results) -> str:
    head = ("| scene | controller | episodes | success | collided (95% CI) | stalled | median steps | "
            "worst min clearance (m) | median min clearance (m) | ms/step |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for (scene, label), r in results.items():
        n = len(r)
        hit = sum(x.collided for x in r)
        lo, hi = wilson_interval(hit, n)
        stalled = sum(not x.reached and not x.collided for x in r)
        ok = [x.steps for x in r if x.success]
        clear = [x.min_clearance for x in r]
        lines.append(
            f"| {scene} | {label} | {n} | {sum(x.success for x in r)} | {hit} ({100 * lo:.0f}-{100 * hi:.0f}%) | "
            f"{stalled} | {statistics.median(ok) if ok else '-'} | {min(clear):.3f} | {statistics.median(clear):.3f} | "
            f"{statistics.median(x.ms_per_step for x in r):.1f} |"
        )
    return "\n".join(lines)


def crossing_times(results) -> str:
    """When the blind robots pass ``x = 4`` on ``crossing`` (where the circle crosses at ``t = 0.8 s``)."""
    runs = results.get(("crossing", "blind"))
    if not runs:
        return ""
    dt = Scenario.builtin("crossing").dt
    times = [dt * int((r.states[:, 0] >= 4.0).nonzero()[0]) for r in runs if bool((r.states[:, 0] >= 4.0).any())]
    if not times:
        return ""
    return (f"On `crossing` the blind robots pass x = 4 at t = {min(times):.2f} .. {max(times):.2f} s "
            f"({len(times)} of {len(runs)} get there), the circle crosses (4, 0) at t = 0.80 s.\n\n")


def stalls(results) -> str:
    """Where the stalled episodes (neither reached nor collided) of MPPI-CBF ended."""
    lines = []
    for (scene, label), runs in results.items():
        sc = Scenario.builtin(scene)
        for r in runs:
            if label == "mppi-cbf" and not r.reached and not r.collided:
                end = r.states[-1]
                h = sc.barrier_values(end[:2], r.steps * sc.dt)
                clearance = sc.clearance(r.states, torch.arange(r.steps + 1, dtype=torch.float64) * sc.dt)
                still = float((end[:2] - r.states[max(0, r.steps - 100), :2]).norm())
                lines.append(f"{scene} seed {r.seed}: ends at ({end[0]:.2f}, {end[1]:.2f}), clearance {float(clearance[-1]):.1e} m "
                             f"to obstacles[{int(h.argmin())}], moved {still:.4f} m in its last 100 steps")
    return ("MPPI-CBF stalls: " + "; ".join(lines) + ".\n\n") if lines else ""


def figure(results, path: Path) -> None:
    import matplotlib.pyplot as plt

    from torch_mppi_cbf.app.plotting import plot_trajectories

    scenes = [s for s in ("crossing", "corridor", "boxes") if (s, "mppi-cbf") in results]
    fig, axes = plt.subplots(1, len(scenes), figsize=(4.2 * len(scenes), 3.6), squeeze=False)
    snapshots = [0.0, 0.4, 0.8, 1.2]  # crossing: the circle and every robot at these times
    for ax, scene in zip(axes[0], scenes):
        r = results[scene, "mppi-cbf"]
        sc = Scenario.builtin(scene)
        plot_trajectories(sc, [x.states for x in r], None, f"MPPI-CBF, {scene}", labels=[f"seed {x.seed}" for x in r],
                          obstacle_times=snapshots, ax=ax)
        ax.get_legend().remove()
        if sc.time_varying:
            for k, t in enumerate(snapshots):
                xy = torch.stack([x.states[min(round(t / sc.dt), x.steps), :2] for x in r])
                ax.plot(xy[:, 0], xy[:, 1], "o", color="black", alpha=0.15 + 0.85 * k / (len(snapshots) - 1),
                        markersize=3, zorder=6)
            ax.set_title(f"MPPI-CBF, {scene} (robots and circle at t = {', '.join(map(str, snapshots))} s)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)




def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    """The options (``prog``: the command shown in the usage line and recorded with the table)."""
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--scenes", default=",".join(BUILTIN_SCENARIOS))
    p.add_argument("--controllers", default=",".join(CONTROLLERS))
    p.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1")
    p.add_argument("--goal-distance", default="euclidean", choices=GOAL_DISTANCES,
                   help="the running cost's distance to the goal (the scene field goal_distance; default the paper's)")
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--max-steps", type=int, default=None, help="default: each scene's (200)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--output", default=None, metavar="PAGE",
                   help="write the table into PAGE between its bench_obstacles markers (created if missing)")
    p.add_argument("--figure", default=None, help="PNG of the MPPI-CBF runs on crossing, corridor and boxes")
    p.add_argument("--no-write", action="store_true", help="print only (even with --output)")
    p.add_argument("--quick", action="store_true", help="K=8, T=4, 5 steps, seed 0 (smoke test)")
    return p


def main(argv=None, prog: str = PROG, defaults: dict | None = None) -> str:
    """Run the grid, print the table (and write it into ``--output``); returns the table's text. ``prog``: the
    command recorded with the table; ``defaults``: other option defaults (the repository's ``output``)."""
    p = build_parser(prog)
    p.set_defaults(**(defaults or {}))
    argv = list(sys.argv[1:] if argv is None else argv)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    scenes, controllers = a.scenes.split(","), a.controllers.split(",")
    for name, valid, given in (("--scenes", BUILTIN_SCENARIOS, scenes), ("--controllers", tuple(CONTROLLERS), controllers)):
        bad = [g for g in given if g not in valid]
        if bad:
            p.error(f"{name}: must be among {list(valid)}, got {bad}")
    K, T, n, steps = (8, 4, 1, 5) if a.quick else (a.samples, a.horizon, a.seeds, a.max_steps)
    tic = time.perf_counter()
    results = run(scenes, controllers, range(n), K, T, steps, a.goal_distance)
    minutes = (time.perf_counter() - tic) / 60
    cmd = " ".join([prog, *argv])
    dts = sorted({Scenario.builtin(name).dt for name in scenes})
    gain = ", ".join(f"{default_alpha('continuous', dt):g} at dt = {dt:g}" for dt in dts)
    body = (
        f"K = {K}, T = {T}, seeds 0..{n - 1}, deterministic plant, the CBF controllers' class-K gain the default "
        f"alpha = 1 / (2 dt) ({gain}), step limit "
        f"{steps if steps is not None else 'of each scene (200)'}, distance to the goal {a.goal_distance}; `{cmd.strip()}` "
        f"({minutes:.1f} min on {platform.machine()} with {torch.get_num_threads()} torch "
        f"thread(s), load average {os.getloadavg()[0]:.1f} at the end on the shared machine, torch {torch.__version__}, "
        f"Python {platform.python_version()}).\n\n"
        f"{table(results)}\n\n"
        f"{crossing_times(results)}"
        f"{stalls(results)}"
        "success: reached the goal without a collision; collided: some executed state inside an obstacle at its "
        "time (exact geometry, `Scenario.clearance`); stalled: neither reached nor collided within the step limit; "
        "median steps over the successful episodes; min clearance: the signed distance (m) to the nearest obstacle, "
        "minimised over the episode, then the worst and the median over the episodes; blind: MPPI without its "
        "collision penalty (it ignores the obstacles)."
    )
    print(body)
    if a.output is not None and not a.no_write:
        write_section(a.output, START, END, body)
        if a.figure:
            figure(results, Path(a.figure))
    return body


if __name__ == "__main__":
    main()
