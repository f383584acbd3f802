#!/usr/bin/env python
r"""Reproduce the experiments of the paper's Sec. V (every figure, plus the tables below) with one command.

    torch-mppi-cbf reproduce --quick --out runs/paper-quick
    torch-mppi-cbf reproduce --resume        # continue an interrupted run from OUT/episodes.jsonl
    torch-mppi-cbf reproduce --disturbance 0 # the deterministic plant only
    torch-mppi-cbf reproduce --update-readme # in the repository: also write docs/results.md and the README headline
    make reproduce                           # = python scripts/reproduce_paper.py --update-readme (a wrapper of this)

Scenarios (:mod:`torch_mppi_cbf.sim.scenarios`): ``single`` (Sec. V-B) and ``narrow`` (Sec. V-C, our coordinates,
surface gap 0.2 unless swept). Controllers (:func:`torch_mppi_cbf.sim.runner.build_controller`, their default
gains): MPPI (Sec. IV-A, eq. ``discrete_update_law``, cost eq. ``sim_cost_function`` + 1e4 indicator),
the shield (Sec. IV-B, eq. ``simple_QP``) and MPPI-CBF (Sec. IV-C, Algorithm 1, safe-distribution program
eq. ``SDP for MPPI_CBF``) in the chance-constraint forms ``gaussian`` and ``paper``.

**The plant.** Every table runs twice: with the deterministic plant the controllers model, and with the
stochastic plant of the paper's eq. ``dynamics``, ``dx = f dt + G (dW + u dt)``, discretised as a Gaussian
disturbance ``w ~ N(0, sigma^2 I)`` on each applied control channel (:mod:`torch_mppi_cbf.sim.plant`).
``--disturbance SIGMA`` (default 1.0) sets the level. Why 1.0: the paper's MPPI samples its perturbations
from ``N(0, Sigma_0)`` with ``Sigma_0 = I``, and in the path-integral model those perturbations *are* the
control noise the system is subject to (the shield's chance constraint, Sec. IV-B, assumes exactly this
``w ~ N(0, Sigma_0)`` on the applied control); ``sigma = 1`` per channel is that model (a Brownian intensity
``sigma sqrt(dt) = 0.22`` per sqrt-second at ``dt = 0.05``). ``--disturbance 0`` runs the deterministic
tables only. The controllers do not know the disturbance (no ``disturbance_sigma``): they are the paper's.

Figures (PNG under ``OUT/``; obstacles to scale; one line per configuration, seed 0, deterministic plant):

* ``single_traj.png``: Figs. ``single_CBF_traj`` (a) and ``single_MPPI_traj`` (b): single obstacle,
  MPPI-CBF and MPPI, N in {500, 200, 100, 50} samples, T = 20.
* ``cost_single.png``: Fig. ``cost_single``: running cost eq. ``sim_cost_function`` over time, one panel per N.
* ``single_plot.png``: Fig. ``single_plot``: the N = 100 sample rollouts at t = 0.35 s (step 7),
  coloured by rollout cost, MPPI (a) and MPPI-CBF (b).
* ``multi_traj.png`` / ``cost_multi.png``: Figs. ``multi_traj`` / ``cost_multi``: narrow passage,
  MPPI with T = 40 against MPPI-CBF with T = 20, N in {50, 100}.
* ``multi_samples_0.35s.png`` / ``multi_samples_3.5s.png``: their sample rollouts at t = 0.35 s and 3.5 s
  (Figs. ``multi_MPPI_sample`` / ``multi_MPPI_CBF_sample``). An episode that ended earlier shows its
  last control call instead; the panel title gives the time actually shown.

Tables (``OUT/tables.md``, per plant; with ``--update-readme`` also ``docs/results.md`` between
``<!-- results:start -->`` and ``<!-- results:end -->`` and the README's headline table between
``<!-- paper-headline:start -->`` and ``<!-- paper-headline:end -->``, nothing else of either file touched),
each row over the seeds 0..S-1:

* Table 1: every figure configuration above: success rate (goal reached, no collision) and collision rate
  with Wilson 95 % intervals and counts, deadlocks (not reached; less than 0.25 m of progress over the
  last 40 steps), steps to goal (median and inter-quartile range over *successful* episodes only; "-" when
  none), minimum barrier value ``min_t min_j h_j(x_t)`` (worst and median over seeds), fraction of safe
  samples (mean over control steps and seeds), ms per control step (median over seeds of the episode mean).
* Table 2 (sample efficiency, the paper's central claim): narrow passage, N in {10, 20, 50, 100, 200, 500},
  MPPI (T = 20 and T = 40), the shield (T = 20), MPPI-CBF gaussian and paper (T = 20), and (not in the
  paper) MPPI over CBF-filtered rollouts (``filtered``, :class:`~torch_mppi_cbf.controllers.filtered.FilteredMPPI`,
  T = 20).
* Table 3: gap of the narrow passage in {0.1, 0.2, 0.4}, N = 50, the same six configurations.

Also ``OUT/summary.json`` (all table data, machine-readable), ``OUT/episodes.jsonl`` (one
:class:`~torch_mppi_cbf.experiments.records.EpisodeRecord` per episode with the run's provenance, the
basis of ``--resume``), and a TensorBoard run per configuration and seed under ``OUT/tb/<config>/<seed>``
with the per-step scalars of :func:`torch_mppi_cbf.sim.runner.run_episode` (cost, min_barrier,
safe_sample_fraction, ess, ms_per_step, solver_ms = time inside the safe-distribution layer, where the
controller has one) and the episode summary of :func:`torch_mppi_cbf.app.tb.log_episode`.

An episode is identified by (configuration, disturbance, seed, step limit); one shared by several tables
or figures is run once. The sweep is the experiment engine's (:mod:`torch_mppi_cbf.experiments`): episodes
run in ``--workers`` spawned processes (or on Ray, ``--executor ray``) with one torch thread each; seed
``s`` seeds the controller's generator (and the global one) and, through ``plant_seed``, the plant's
disturbance, so a rerun reproduces every trajectory (timings aside).

Modes (the test asserts that these lines match the code):

* full: seeds 0..19; single N {500, 200, 100, 50}; samples figure N 100; narrow figures N {50, 100}; efficiency N {10, 20, 50, 100, 200, 500}; gaps {0.1, 0.2, 0.4} at N 50; max_steps 200
* --quick: seeds 0..1; single N {50, 10}; samples figure N 50; narrow figures N {10, 50}; efficiency N {10, 50}; gaps {0.1, 0.2, 0.4} at N 50; max_steps 60
* --smoke: seeds 0..0; single N {10}; samples figure N 10; narrow figures N {10}; efficiency N {10}; gaps {0.1, 0.2, 0.4} at N 10; max_steps 12

The full run is 2240 episodes (1120 per plant). It prints an estimate of its duration at the start (from
timing one episode per controller type) and the measured duration at the end; see docs/results.md for
the measured durations.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import torch

from torch_mppi_cbf.experiments import ControllerConfig, Keep, Scene, Setup, make_executor, summarize
from torch_mppi_cbf.experiments.engine import Sweep, estimate_seconds, script_main
from torch_mppi_cbf.experiments.executors import EXECUTORS
from torch_mppi_cbf.experiments.records import EpisodeRecord, json_safe
from torch_mppi_cbf.experiments.tables import (braces, markdown_table, num, rate_cell, read_section_bounds,
                                               replace_section, steps_cell)
from torch_mppi_cbf.sim.scenarios import Scenario

__all__ = ["Plan", "PLANS", "setup", "episode_jobs", "render_tables", "headline_table", "update_readme", "main"]

PROG = "torch-mppi-cbf reproduce"
README_START = "<!-- results:start -->"
README_END = "<!-- results:end -->"
HEADLINE_START = "<!-- paper-headline:start -->"
HEADLINE_END = "<!-- paper-headline:end -->"
SAMPLE_TIMES = (0.35, 3.5)
"""Times (s) of the sample-rollout figures: Fig. ``single_plot`` (0.35 s) and Sec. V-C's text (3.5 s)."""
NARROW_GAP = 0.2
"""Gap of the narrow passage outside the gap sweep (:func:`torch_mppi_cbf.sim.scenarios.narrow`'s default)."""
DISTURBANCE = 1.0
"""Default ``--disturbance``: the paper's ``Sigma_0 = I`` (module docstring)."""


# ----------------------------------------------------------------------------------------- configurations
def setup(scenario: str, gap: float | None, controller: str, form: str, samples: int, horizon: int,
          disturbance: float = 0.0) -> Setup:
    """One table row: the scene (``single``, or ``narrow`` with ``gap``), the controller, the plant."""
    scene = Scene(scenario) if gap is None else Scene(scenario, gap=gap)
    return Setup(scene, ControllerConfig(controller, samples, horizon, form), disturbance)


COMPARED = (("mppi", "gaussian", 20), ("mppi", "gaussian", 40), ("shield", "gaussian", 20),
            ("mppi-cbf", "gaussian", 20), ("mppi-cbf", "paper", 20), ("filtered", "gaussian", 20))
"""Table 2/3's ``(controller, form, T)``: the paper's five, and MPPI over CBF-filtered rollouts (not in the paper)."""


def compared_controllers(scenario: str, gap: float | None, samples: int, d: float) -> list[Setup]:
    """Table 2/3's configurations (:data:`COMPARED`): MPPI T=20 and T=40, the shield, MPPI-CBF gaussian and
    paper, the filtered rollouts (T=20)."""
    return [setup(scenario, gap, c, f, samples, t, d) for c, f, t in COMPARED]


def _gap(s: Setup) -> float | None:
    return dict(s.scene.params).get("gap")


@dataclass(frozen=True)
class Plan:
    """What a mode runs (see the module docstring's "Modes"), per plant disturbance ``d``.

    Attributes:
        name: ``"full"``, ``"quick"`` or ``"smoke"``.
        seeds: number of seeds ``S`` (seeds ``0..S-1``).
        single_samples: N of Figs. ``single_*_traj`` / ``cost_single`` (T = 20).
        samples_figure_samples: N of Fig. ``single_plot`` (one of ``single_samples``).
        narrow_samples: N of Figs. ``multi_traj`` / ``cost_multi`` (MPPI T = 40, MPPI-CBF T = 20).
        efficiency_samples: N of Table 2.
        gaps: gaps of Table 3.
        gap_samples: N of Table 3.
        max_steps: episode step limit.
    """

    name: str
    seeds: int
    single_samples: tuple[int, ...]
    samples_figure_samples: int
    narrow_samples: tuple[int, ...]
    efficiency_samples: tuple[int, ...]
    gaps: tuple[float, ...]
    gap_samples: int
    max_steps: int

    def __post_init__(self) -> None:
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"seeds: expected a positive integer, got {self.seeds!r}")
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ValueError(f"max_steps: expected a positive integer, got {self.max_steps!r}")
        if self.samples_figure_samples not in self.single_samples:
            raise ValueError(f"samples_figure_samples: expected one of single_samples {self.single_samples}, "
                             f"got {self.samples_figure_samples!r}")

    def describe(self) -> str:
        """One line, as in the module docstring."""
        label = "full" if self.name == "full" else f"--{self.name}"
        return (f"{label}: seeds 0..{self.seeds - 1}; single N {braces(self.single_samples)}; samples figure N "
                f"{self.samples_figure_samples}; narrow figures N {braces(self.narrow_samples)}; efficiency N "
                f"{braces(self.efficiency_samples)}; gaps {braces(self.gaps)} at N {self.gap_samples}; "
                f"max_steps {self.max_steps}")

    # -- the setups of each figure and table
    def single_setups(self, d: float = 0.0) -> dict[str, list[Setup]]:
        """Figs. ``single_CBF_traj`` / ``single_MPPI_traj``: ``{"mppi-cbf": [...], "mppi": [...]}`` per N."""
        return {c: [setup("single", None, c, "gaussian", n, 20, d) for n in self.single_samples]
                for c in ("mppi-cbf", "mppi")}

    def narrow_setups(self, d: float = 0.0) -> list[Setup]:
        """Fig. ``multi_traj``: MPPI T=40 and MPPI-CBF (gaussian) T=20 for each N."""
        return [s for n in self.narrow_samples for s in (
            setup("narrow", NARROW_GAP, "mppi", "gaussian", n, 40, d),
            setup("narrow", NARROW_GAP, "mppi-cbf", "gaussian", n, 20, d))]

    def table_main(self, d: float = 0.0) -> list[Setup]:
        """Table 1: every figure configuration."""
        single = self.single_setups(d)
        return single["mppi-cbf"] + single["mppi"] + self.narrow_setups(d)

    def table_efficiency(self, d: float = 0.0) -> list[Setup]:
        """Table 2: narrow passage, the six configurations of :data:`COMPARED` x N."""
        return [s for n in self.efficiency_samples for s in compared_controllers("narrow", NARROW_GAP, n, d)]

    def table_gap(self, d: float = 0.0) -> list[Setup]:
        """Table 3: the six configurations x gap at N = gap_samples."""
        return [s for g in self.gaps for s in compared_controllers("narrow", g, self.gap_samples, d)]

    def all_setups(self, disturbances: Sequence[float] = (0.0,)) -> list[Setup]:
        """Every distinct setup, in first-use order."""
        return list(dict.fromkeys(s for d in disturbances
                                  for s in self.table_main(d) + self.table_efficiency(d) + self.table_gap(d)))


PLANS = {
    "full": Plan("full", 20, (500, 200, 100, 50), 100, (50, 100), (10, 20, 50, 100, 200, 500),
                 (0.1, 0.2, 0.4), 50, 200),
    "quick": Plan("quick", 2, (50, 10), 50, (10, 50), (10, 50), (0.1, 0.2, 0.4), 50, 60),
    "smoke": Plan("smoke", 1, (10,), 10, (10,), (10,), (0.1, 0.2, 0.4), 10, 12),
}


def sample_step(t: float, dt: float) -> int:
    """The control step at time ``t`` (``round(t / dt)``: 0.35 s -> 7 at ``dt = 0.05``)."""
    return int(round(t / dt))


def episode_jobs(plan: Plan, tb_root: str | None = None, disturbances: Sequence[float] = (0.0,),
                 max_steps: int | None = None) -> list:
    """Every episode of ``plan`` for each plant disturbance, each once, with the figure requirements of
    seed 0 (deterministic plant) merged in."""
    max_steps = plan.max_steps if max_steps is None else max_steps
    need = {s: Keep(tensorboard=tb_root) for s in plan.all_setups(disturbances)}
    dt = Scenario.builtin("single").dt
    figure = Keep(trajectory=True)
    for s in plan.table_main():
        need[s] = need[s].merge(figure)
    for ss in plan.single_setups().values():
        for s in ss:
            if s.config.samples == plan.samples_figure_samples:
                need[s] = need[s].merge(Keep(sample_steps=(sample_step(SAMPLE_TIMES[0], dt),)))
    for s in plan.narrow_setups():
        need[s] = need[s].merge(Keep(sample_steps=tuple(sample_step(t, dt) for t in SAMPLE_TIMES), last_samples=True))
    plain = Keep(tensorboard=tb_root)
    return [s.episode(seed, max_steps, keep if seed == 0 else plain) for s, keep in need.items()
            for seed in range(plan.seeds)]


# ------------------------------------------------------------------------------------------------ tables
TABLE_COLUMNS = ("scenario", "gap", "controller", "form", "N", "T", "seeds", "success", "collision", "deadlock",
                 "steps to goal: median [IQR]", "min h: worst (median)", "safe samples", "ms/step")
EFFICIENCY_PREFIX = ("controller", "form", "T", "gap", "seeds")


def _row(s: Setup, st: dict[str, Any]) -> list[str]:
    seeds = st["seeds"]
    c, gap = s.config, _gap(s)
    return [s.scene.name, "-" if gap is None else f"{gap:g}", c.controller, "-" if c.controller == "mppi" else c.form,
            str(c.samples), str(c.horizon), f"{seeds[0]}..{seeds[-1]}" if seeds else "-",
            rate_cell(st["success"]), rate_cell(st["collision"]), str(st["deadlocks"]), steps_cell(st),
            f"{num(st['min_barrier_worst'], '.3f')} ({num(st['min_barrier_median'], '.3f')})",
            num(st["safe_fraction"]), num(st["ms_per_step"], ".1f")]


def _plant(d: float) -> str:
    return "deterministic plant" if d == 0 else f"stochastic plant, disturbance {d:g} per control channel"


def _pivot(plan: Plan, stats: dict[str, dict[str, Any]], d: float, samples: Sequence[int]) -> str:
    """Table 2's pivot: success / collision per configuration (rows) and N (columns)."""
    eff = plan.table_efficiency(d)
    rows = []
    for proto in compared_controllers("narrow", NARROW_GAP, plan.efficiency_samples[0], d):
        c = proto.config
        seeds = stats[proto.key]["seeds"]
        row = [c.controller, "-" if c.controller == "mppi" else c.form, str(c.horizon), f"{NARROW_GAP:g}",
               f"{seeds[0]}..{seeds[-1]}"]
        for n in samples:
            st = stats[next(s for s in eff if s.config == c.replace(samples=n)).key]
            row.append(f"{st['success_rate']:.2f} / {st['collision_rate']:.2f}")
        rows.append(row)
    return markdown_table(EFFICIENCY_PREFIX + tuple(f"N={n}" for n in samples), rows)


def render_tables(plan: Plan, stats: dict[str, dict[str, Any]], meta: dict[str, Any]) -> str:
    """The Markdown of Tables 1-3 per plant (``stats``: :func:`~torch_mppi_cbf.experiments.stats.summarize`
    by setup key)."""

    def table(setups: Sequence[Setup]) -> str:
        return markdown_table(TABLE_COLUMNS, [_row(s, stats[s.key]) for s in setups])

    # MPPI has no CBF: only its temperature matters.
    params = "; ".join(f"{c}: " + ", ".join(f"{k}={v}" for k, v in p.items()
                                            if k in (("lambda_",) if c == "mppi" else ("alpha", "c", "lambda_")))
                       for c, p in meta["params"].items())
    parts = [
        f"Mode `{plan.name}` ({plan.describe()}), plants: " + ", ".join(_plant(d) for d in meta["disturbances"])
        + f"; {meta['episodes']} episodes, measured {meta['duration_s'] / 60:.1f} min on {meta['executor']} "
        f"(`{meta['command']}`). Controller gains: {params}.",
        "Success: goal reached without collision; collision: some executed state inside an obstacle; both with "
        "Wilson 95 % intervals and counts. Deadlock: not reached, and the distance to the goal decreased by less "
        "than 0.25 m over the last 40 steps of the episode. Steps to goal: over the successful episodes only "
        "(\"-\" when none). min h: `min_t min_j h_j(x_t)` over the executed states, worst (median) over seeds; "
        "< 0 is a collision. Safe samples: fraction of the N sample rollouts with `min_j h_j >= 0` at every "
        "predicted step, mean over control steps and seeds. ms/step: median over seeds of the mean wall-clock "
        "time of a control call (one torch thread, workers in parallel).",
    ]
    for i, d in enumerate(meta["disturbances"]):
        mark = "" if i == 0 else "'" * i
        parts += [
            f"### {_plant(d).capitalize()}",
            f"**Table 1{mark}. Figure configurations** (single obstacle: Figs. single_CBF_traj / single_MPPI_traj; "
            f"narrow passage: Fig. multi_traj), {_plant(d)}.\n\n" + table(plan.table_main(d)),
            f"**Table 2{mark}. Sample efficiency, narrow passage**, {_plant(d)}: success rate / collision rate "
            "against the number of samples N.\n\n" + _pivot(plan, stats, d, plan.efficiency_samples)
            + f"\n\nTable 2{mark}, all statistics:\n\n" + table(plan.table_efficiency(d)),
            f"**Table 3{mark}. Gap of the narrow passage**, N = {plan.gap_samples}, {_plant(d)}.\n\n"
            + table(plan.table_gap(d)),
        ]
    errors = sum(s["errors"] for s in stats.values())
    if errors:
        parts.append(f"**{errors} episode(s) raised an exception** (see `error` in episodes.jsonl); they count "
                     "as unsuccessful.")
    return "\n\n".join(parts) + "\n"


def headline_table(plan: Plan, stats: dict[str, dict[str, Any]], meta: dict[str, Any]) -> str:
    """The README's headline: Table 2's pivot (success / collision) at the smallest, a middle and the
    largest N, per plant."""
    n = plan.efficiency_samples
    samples = sorted({n[0], n[len(n) // 2], n[-1]})
    parts = []
    for d in meta["disturbances"]:
        parts.append(f"Narrow passage (gap {NARROW_GAP:g}), {_plant(d)}, {plan.seeds} seeds: success rate / "
                     "collision rate.\n\n" + _pivot(plan, stats, d, samples))
    return "\n\n".join(parts) + (f"\n\nFrom `{meta['command']}` ({meta['duration_s'] / 60:.1f} min); every "
                                 "table and the figures: [docs/results.md](docs/results.md).\n")


def update_readme(path: str, text: str, start: str = README_START, end: str = README_END,
                  name: str = "--results") -> None:
    """Replace what lies between ``start`` and ``end`` in ``path`` by ``text`` (nothing else changes).

    Raises:
        ValueError: naming ``name``, if ``path`` cannot be read or lacks exactly one ordered pair of markers.
    """
    replace_section(path, start, end, text, name=name)


# ----------------------------------------------------------------------------------------------- figures
def _trajectory(rec: EpisodeRecord) -> tuple[torch.Tensor, torch.Tensor]:
    return (torch.tensor(rec.data["states"], dtype=torch.float64).reshape(-1, 3),
            torch.tensor(rec.data["step_costs"], dtype=torch.float64))


def _samples(rec: EpisodeRecord, step: int) -> tuple[int, torch.Tensor, torch.Tensor] | None:
    """The recorded rollouts at ``step``, else the last recorded ones (episode ended earlier)."""
    samples = rec.data.get("samples") or {}
    if not samples:
        return None
    t = step if str(step) in samples else max(int(k) for k in samples)
    s = samples[str(t)]
    return t, torch.tensor(s["states"], dtype=torch.float64), torch.tensor(s["costs"], dtype=torch.float64)


def make_figures(plan: Plan, out: str, figure_records: dict[str, EpisodeRecord]) -> dict[str, str]:
    """Write the figures of the module docstring from the seed-0 records; returns ``{figure: path}``."""
    import matplotlib.pyplot as plt

    from torch_mppi_cbf.app.plotting import draw_scenario, plot_costs, plot_samples, plot_trajectories

    paths: dict[str, str] = {}
    single = Scenario.builtin("single")
    dt = single.dt

    def save(fig, name: str) -> None:
        path = os.path.join(out, name)
        fig.tight_layout()
        fig.savefig(path, dpi=150, bbox_inches="tight")
        plt.close(fig)
        paths[os.path.splitext(name)[0]] = path

    # Figs. single_CBF_traj / single_MPPI_traj
    setups = plan.single_setups()
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    for ax, (ctrl, label) in zip(axes, (("mppi-cbf", "(a) MPPI-CBF"), ("mppi", "(b) MPPI"))):
        trajs = [_trajectory(figure_records[s.key])[0] for s in setups[ctrl]]
        plot_trajectories(single, trajs, title=f"{label}, single obstacle, T = 20, seed 0",
                          labels=[f"N = {s.config.samples}" for s in setups[ctrl]], ax=ax)
    save(fig, "single_traj.png")

    # Fig. cost_single: one panel per N, both controllers
    fig, axes = plt.subplots(1, len(plan.single_samples), figsize=(4.2 * len(plan.single_samples), 3.6),
                             squeeze=False, sharey=True)
    for ax, cbf, mppi in zip(axes[0], setups["mppi-cbf"], setups["mppi"]):
        plot_costs([_trajectory(figure_records[s.key])[1] for s in (cbf, mppi)], title=f"N = {cbf.config.samples}",
                   labels=["MPPI-CBF", "MPPI"], dt=dt, ax=ax)
    fig.suptitle("Running cost q (eq. sim_cost_function), single obstacle, T = 20, seed 0")
    save(fig, "cost_single.png")

    # Fig. single_plot: sample rollouts at t = 0.35 s
    step = sample_step(SAMPLE_TIMES[0], dt)
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2))
    for ax, (ctrl, label) in zip(axes, (("mppi", "(a) MPPI"), ("mppi-cbf", "(b) MPPI-CBF"))):
        s = next(s for s in setups[ctrl] if s.config.samples == plan.samples_figure_samples)
        _sample_panel(ax, single, figure_records[s.key], step, f"{label}, {s.config.samples} samples", dt,
                      plot_samples, draw_scenario)
    save(fig, "single_plot.png")

    # Figs. multi_traj / cost_multi
    narrow_setups = plan.narrow_setups()
    narrow_sc = narrow_setups[0].scene.scenario()
    labels = [f"{s.config.name}, N = {s.config.samples}" for s in narrow_setups]
    recs = [figure_records[s.key] for s in narrow_setups]
    fig, ax = plt.subplots(figsize=(6, 6))
    plot_trajectories(narrow_sc, [_trajectory(r)[0] for r in recs], labels=labels, ax=ax,
                      title=f"Narrow passage (gap {NARROW_GAP:g}), seed 0")
    save(fig, "multi_traj.png")
    fig, ax = plt.subplots(figsize=(6.5, 4))
    plot_costs([_trajectory(r)[1] for r in recs], labels=labels, dt=dt, ax=ax,
               title=f"Running cost q, narrow passage (gap {NARROW_GAP:g}), seed 0")
    save(fig, "cost_multi.png")

    # Figs. multi_MPPI_sample / multi_MPPI_CBF_sample at 0.35 s and 3.5 s
    for t in SAMPLE_TIMES:
        step = sample_step(t, dt)
        n = len(plan.narrow_samples)
        fig, axes = plt.subplots(n, 2, figsize=(12, 5.2 * n), squeeze=False)
        for i, samples in enumerate(plan.narrow_samples):
            for j, s in enumerate(s for s in narrow_setups if s.config.samples == samples):
                _sample_panel(axes[i, j], narrow_sc, figure_records[s.key], step,
                              f"{s.config.name}, {samples} samples", dt, plot_samples, draw_scenario)
        save(fig, f"multi_samples_{t:g}s.png")
    return paths


def _sample_panel(ax, scenario: Scenario, rec: EpisodeRecord, step: int, label: str, dt: float,
                  plot_samples, draw_scenario) -> None:
    """Sample rollouts of the control call at ``step`` (or the last one) with the executed path so far."""
    got = _samples(rec, step)
    if got is None:
        draw_scenario(ax, scenario)
        ax.set_title(f"{label}: no control call recorded")
        return
    t, states, costs = got
    note = "" if t == step else f"\n(episode ended before t = {step * dt:.2f} s: its last control call)"
    states_exec = _trajectory(rec)[0][: t + 1] if "states" in rec.data else None
    plot_samples(scenario, states, costs, executed=states_exec, ax=ax,
                 title=f"{label} at t = {t * dt:.2f} s{note}")


# --------------------------------------------------------------------------------------------- main
def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    """The options (``prog``: the command shown in the usage line and recorded with the results)."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="a reduced sweep, under two minutes on 2 cores")
    mode.add_argument("--smoke", action="store_true", help="the smallest sweep (used by the test suite)")
    parser.add_argument("--out", default=os.path.join("runs", "paper"), help="output directory (default runs/paper)")
    parser.add_argument("--seeds", type=int, default=None, help="number of seeds 0..N-1 (default: 20 full, 2 quick)")
    parser.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the mode's)")
    parser.add_argument("--disturbance", type=float, default=DISTURBANCE, metavar="SIGMA",
                        help="also run every table with this plant disturbance per control channel (default 1.0, "
                        "the paper's Sigma_0 = I; 0: the deterministic plant only)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--executor", default="local", choices=EXECUTORS, help="local processes or Ray")
    parser.add_argument("--address", default=None, help="Ray cluster address (--executor ray; default a local instance)")
    parser.add_argument("--resume", action="store_true", help="reuse the matching records of OUT/episodes.jsonl")
    parser.add_argument("--update-readme", action="store_true", help="write the tables into docs/results.md "
                        f"({README_START} ... {README_END}) and the headline into README.md "
                        f"({HEADLINE_START} ... {HEADLINE_END})")
    parser.add_argument("--readme", default="README.md",
                        help="README for --update-readme (default README.md in the current directory)")
    parser.add_argument("--results", default=os.path.join("docs", "results.md"),
                        help="results page for --update-readme (default docs/results.md in the current directory)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _plan(args: argparse.Namespace) -> Plan:
    plan = PLANS["quick" if args.quick else "smoke" if args.smoke else "full"]
    if args.seeds is not None:
        if isinstance(args.seeds, bool) or args.seeds < 1:
            raise ValueError(f"--seeds: expected a positive integer, got {args.seeds}")
        plan = Plan(**{**asdict(plan), "seeds": args.seeds})
    if args.max_steps is not None:
        if args.max_steps < 1:
            raise ValueError(f"--max-steps: expected a positive integer, got {args.max_steps}")
        plan = Plan(**{**asdict(plan), "max_steps": args.max_steps})
    return plan


def _params_by_type(setups: Sequence[Setup], records: dict[str, EpisodeRecord]) -> dict[str, dict[str, Any]]:
    """Gains per controller type (they do not depend on N, T, the scenario or the plant)."""
    out: dict[str, dict[str, Any]] = {}
    for s in setups:
        c = s.config
        name = c.controller if c.controller == "mppi" else f"{c.controller} ({c.form})"
        if s.key in records and records[s.key].params:
            out.setdefault(name, records[s.key].params)
    return out


def run(args: argparse.Namespace) -> int:
    """The sweep, figures, tables and summary; returns the exit code (1 if an episode raised)."""
    import math

    plan = _plan(args)
    if args.workers < 1:
        raise ValueError(f"--workers: expected a positive integer, got {args.workers}")
    if not (math.isfinite(args.disturbance) and args.disturbance >= 0):
        raise ValueError(f"--disturbance: expected a finite number >= 0, got {args.disturbance}")
    if args.update_readme:  # files without markers fail now, not after the sweep
        read_section_bounds(args.results, README_START, README_END, name="--results")
        read_section_bounds(args.readme, HEADLINE_START, HEADLINE_END, name="--readme")
    executor = make_executor(args.executor, workers=args.workers, address=args.address)
    torch.set_num_threads(1)
    out = args.out
    os.makedirs(out, exist_ok=True)
    disturbances = (0.0,) if args.disturbance == 0 else (0.0, float(args.disturbance))
    jobs = episode_jobs(plan, os.path.join(out, "tb"), disturbances)
    setups = plan.all_setups(disturbances)
    command = args.command
    sweep = Sweep(jobs, os.path.join(out, "episodes.jsonl"), resume=args.resume)
    print(f"{plan.describe()}\n{len(setups)} configurations, {len(jobs)} episodes "
          f"({len(sweep.reused)} reused from {sweep.path}, {len(sweep.todo)} to run) on {args.workers} worker(s)")
    if sweep.todo:
        print("Estimating the duration (one episode per controller type):")
        est = estimate_seconds(sweep.todo, args.workers)
        print(f"Estimated duration: ~{(est + 10.0) / 60:.1f} min in all (longer if episodes stall until max_steps "
              f"= {plan.max_steps}, or the cores are shared)", flush=True)
    result = sweep.run(executor, progress=not args.quiet, command=command)

    # Statistics, tables, summary, figures.
    by_setup = {s.key: [result.records[s.episode(seed, plan.max_steps).ident] for seed in range(plan.seeds)]
                for s in setups}
    stats = {key: summarize(recs) for key, recs in by_setup.items()}
    figure_records = {ep.setup_key: result.records[ep.ident] for ep in jobs
                      if ep.keep.trajectory or ep.keep.sample_steps}
    figures = make_figures(plan, out, figure_records)
    meta = {
        "mode": plan.name, "plan": asdict(plan), "describe": plan.describe(), "episodes": len(jobs),
        "episodes_run": result.ran, "workers": args.workers, "executor": executor.describe(),
        "duration_s": result.duration_s, "command": command, "disturbances": list(disturbances),
        "provenance": result.provenance, "torch": torch.__version__,
        "params": _params_by_type(setups, {k: v[0] for k, v in by_setup.items()}),
        "notes": {
            "success": "goal reached (||p - p_d|| <= goal_tolerance) without collision",
            "deadlock": "not reached; the distance to the goal decreased by less than 0.25 m over the last 40 steps",
            "steps": "steps to goal over successful episodes only (None when none)",
            "min_barrier": "min over executed states of min_j h_j; worst and median over seeds",
            "safe_fraction": "fraction of sample rollouts with min_j h_j >= 0 at all predicted steps, "
                             "mean over control steps and seeds",
            "ms_per_step": "median over seeds of the mean wall-clock ms per control call (1 torch thread)",
            "disturbance": "std of the plant's Gaussian disturbance per control channel (0: deterministic)",
        },
    }
    tables = render_tables(plan, stats, meta)
    with open(os.path.join(out, "tables.md"), "w", encoding="utf-8") as fh:
        fh.write("# Reproduction of the paper's Sec. V\n\n" + tables)
    summary = {
        "meta": meta,
        "configs": {s.key: {"setup": s.as_dict(), "params": by_setup[s.key][0].params, "stats": stats[s.key]}
                    for s in setups},
        "tables": {f"{name}{'' if d == 0 else f'_dist{d:g}'}": [s.key for s in fn(d)] for d in disturbances
                   for name, fn in (("main", plan.table_main), ("sample_efficiency", plan.table_efficiency),
                                    ("gap_sweep", plan.table_gap))},
        "figures": figures,
    }
    with open(os.path.join(out, "summary.json"), "w", encoding="utf-8") as fh:
        json.dump(json_safe(summary), fh, indent=1, allow_nan=False)
        fh.write("\n")
    if args.update_readme:
        update_readme(args.results, tables)
        update_readme(args.readme, headline_table(plan, stats, meta), HEADLINE_START, HEADLINE_END, "--readme")
    print(tables)
    print(f"Wrote {out}/tables.md, summary.json, episodes.jsonl, {len(figures)} figures, tb/. "
          f"Duration: {result.duration_s / 60:.1f} min ({result.duration_s:.0f} s) for {result.ran} episodes run.")
    if result.errors:
        print(f"error: {result.errors} episode(s) raised an exception (see episodes.jsonl)", file=sys.stderr)
    return 1 if result.errors else 0


def main(argv: Sequence[str] | None = None, prog: str = PROG, defaults: dict[str, Any] | None = None) -> int:
    """Entry point (``argv`` default ``sys.argv[1:]``; ``prog``: the command recorded with the results;
    ``defaults``: other option defaults, e.g. the repository's ``readme``); returns 0, 1 (an episode raised), 2
    (invalid argument: ``error: ...`` on stderr) or 130 (interrupted; ``--resume`` continues)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(prog)
    parser.set_defaults(**(defaults or {}), command=shlex.join([*shlex.split(prog), *argv]))
    return script_main(parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
