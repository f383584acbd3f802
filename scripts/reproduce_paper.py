#!/usr/bin/env python
r"""Reproduce the experiments of the paper's Sec. V (every figure, plus the tables below) with one command.

    make reproduce                                   # = .venv/bin/python scripts/reproduce_paper.py
    python scripts/reproduce_paper.py --quick --out runs/paper-quick
    python scripts/reproduce_paper.py --resume       # continue an interrupted run from OUT/episodes.jsonl
    python scripts/reproduce_paper.py --update-readme  # also put the tables into README.md

Scenarios (:mod:`torch_mppi_cbf.scenarios`): ``single`` (Sec. V-B) and ``narrow`` (Sec. V-C, our coordinates,
surface gap 0.2 unless swept). Controllers (:func:`torch_mppi_cbf.runner.build_controller`, their default
gains): MPPI (Sec. IV-A, eq. ``discrete_update_law``, cost eq. ``sim_cost_function`` + 1e4 indicator),
the shield (Sec. IV-B, eq. ``simple_QP``) and MPPI-CBF (Sec. IV-C, Algorithm 1, safe-distribution program
eq. ``SDP for MPPI_CBF``) in the chance-constraint forms ``gaussian`` and ``paper``.

Figures (PNG under ``OUT/``; obstacles to scale; one line per configuration, seed 0):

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

Tables (``OUT/tables.md``; with ``--update-readme`` also README.md between ``<!-- results:start -->`` and
``<!-- results:end -->``, nothing else of the README touched), each row over the seeds 0..S-1:

* Table 1: every figure configuration above: success rate (goal reached, no collision), collision rate,
  steps to goal (median and inter-quartile range over *successful* episodes only; "-" when none),
  minimum barrier value ``min_t min_j h_j(x_t)`` (worst and median over seeds), fraction of safe samples
  (mean over control steps and seeds), ms per control step (median over seeds of the episode mean).
* Table 2 (sample efficiency, the paper's central claim): narrow passage, N in {10, 20, 50, 100, 200, 500},
  MPPI (T = 20 and T = 40), the shield (T = 20), MPPI-CBF gaussian and paper (T = 20).
* Table 3: gap of the narrow passage in {0.1, 0.2, 0.4}, N = 50, the same five configurations.

Also ``OUT/summary.json`` (all table data, machine-readable), ``OUT/episodes.jsonl`` (one record per
episode, the basis of ``--resume``), and a TensorBoard run per configuration and seed under
``OUT/tb/<config>/<seed>`` with the per-step scalars of :func:`torch_mppi_cbf.runner.run_episode` (cost,
min_barrier, safe_sample_fraction, ess, ms_per_step, solver_ms = time inside the safe-distribution layer,
where the controller has one) and the episode summary of :func:`torch_mppi_cbf.tb.log_episode`.

An episode is identified by (configuration, seed, step limit); one shared by several tables or figures is
run once. Episodes run in ``--workers`` spawned processes with one torch thread each; seed ``s`` seeds the
controller's generator (and the global one), so a rerun reproduces every trajectory (timings aside).

Modes (the test asserts that these lines match the code):

* full: seeds 0..19; single N {500, 200, 100, 50}; samples figure N 100; narrow figures N {50, 100}; efficiency N {10, 20, 50, 100, 200, 500}; gaps {0.1, 0.2, 0.4} at N 50; max_steps 200
* --quick: seeds 0..1; single N {50, 10}; samples figure N 50; narrow figures N {10, 50}; efficiency N {10, 50}; gaps {0.1, 0.2, 0.4} at N 50; max_steps 60
* --smoke: seeds 0..0; single N {10}; samples figure N 10; narrow figures N {10}; efficiency N {10}; gaps {0.1, 0.2, 0.4} at N 10; max_steps 12

The full run is 960 episodes. It prints an estimate of its duration at the start (from timing one episode
per controller type) and the measured duration at the end. Measured on 2 shared CPU cores with
``--workers 2`` and the controller defaults of 2026-12-13 (alpha 5, lambda 1): ``--quick`` 48 episodes in
29-48 s, ``--smoke`` 17 episodes in 10 s, the full run 3.5-4.2 min with ``--workers 2`` on an otherwise idle
machine (12.7 min with ``--workers 1`` while other jobs shared the cores).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import shutil
import signal
import statistics
import sys
import time
import traceback
from dataclasses import asdict, dataclass
from typing import Any, Iterable, Sequence

import torch

from torch_mppi_cbf.runner import EpisodeResult, build_controller, run_episode
from torch_mppi_cbf.scenarios import Scenario

__all__ = [
    "Config",
    "Plan",
    "PLANS",
    "episode_jobs",
    "run_job",
    "summarize_records",
    "render_tables",
    "update_readme",
    "main",
]

README_START = "<!-- results:start -->"
README_END = "<!-- results:end -->"
SAMPLE_TIMES = (0.35, 3.5)
"""Times (s) of the sample-rollout figures: Fig. ``single_plot`` (0.35 s) and Sec. V-C's text (3.5 s)."""
NARROW_GAP = 0.2
"""Gap of the narrow passage outside the gap sweep (:func:`torch_mppi_cbf.scenarios.narrow`'s default)."""


# ----------------------------------------------------------------------------------------- configurations
@dataclass(frozen=True, order=True)
class Config:
    """One controller configuration on one scenario (an episode is a configuration and a seed).

    Attributes:
        scenario: ``"single"`` or ``"narrow"``.
        gap: surface gap of the narrow passage; ``None`` for ``single``.
        controller: ``"mppi"``, ``"shield"`` or ``"mppi-cbf"``.
        form: chance-constraint form (``"gaussian"`` or ``"paper"``); unused by MPPI.
        samples: ``N = K`` samples.
        horizon: ``T`` steps.
    """

    scenario: str
    gap: float | None
    controller: str
    form: str
    samples: int
    horizon: int

    @property
    def key(self) -> str:
        """File-system safe identifier, also the TensorBoard directory: ``narrow-gap0.2_mppi-cbf-paper_N50_T20``."""
        where = self.scenario if self.gap is None else f"{self.scenario}-gap{self.gap:g}"
        ctrl = self.controller if self.controller == "mppi" else f"{self.controller}-{self.form}"
        return f"{where}_{ctrl}_N{self.samples}_T{self.horizon}"

    @property
    def name(self) -> str:
        """Human-readable controller name for legends: ``MPPI-CBF (paper), T=20``."""
        base = {"mppi": "MPPI", "shield": "shield", "mppi-cbf": "MPPI-CBF"}[self.controller]
        form = "" if self.controller == "mppi" else f" ({self.form})"
        return f"{base}{form}, T={self.horizon}"

    def scenario_obj(self) -> Scenario:
        """The :class:`~torch_mppi_cbf.scenarios.Scenario`."""
        if self.gap is None:
            return Scenario.builtin(self.scenario)
        return Scenario.builtin(self.scenario, gap=self.gap)

    def build(self, seed: int) -> torch.nn.Module:
        """The controller (default gains) with its generator seeded by ``seed``."""
        return build_controller(self.controller, self.scenario_obj(), samples=self.samples, horizon=self.horizon,
                                form=self.form, seed=seed)


def five_controllers(scenario: str, gap: float | None, samples: int) -> list[Config]:
    """Table 2/3's configurations: MPPI T=20 and T=40, the shield, MPPI-CBF gaussian and paper (T=20)."""
    return [
        Config(scenario, gap, "mppi", "gaussian", samples, 20),
        Config(scenario, gap, "mppi", "gaussian", samples, 40),
        Config(scenario, gap, "shield", "gaussian", samples, 20),
        Config(scenario, gap, "mppi-cbf", "gaussian", samples, 20),
        Config(scenario, gap, "mppi-cbf", "paper", samples, 20),
    ]


def _set(values: Iterable[Any]) -> str:
    return "{" + ", ".join(f"{v:g}" for v in values) + "}"


@dataclass(frozen=True)
class Plan:
    """What a mode runs (see the module docstring's "Modes").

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
        return (f"{label}: seeds 0..{self.seeds - 1}; single N {_set(self.single_samples)}; samples figure N "
                f"{self.samples_figure_samples}; narrow figures N {_set(self.narrow_samples)}; efficiency N "
                f"{_set(self.efficiency_samples)}; gaps {_set(self.gaps)} at N {self.gap_samples}; "
                f"max_steps {self.max_steps}")

    # -- the configurations of each figure and table
    def single_configs(self) -> dict[str, list[Config]]:
        """Figs. ``single_CBF_traj`` / ``single_MPPI_traj``: ``{"mppi-cbf": [...], "mppi": [...]}`` per N."""
        return {c: [Config("single", None, c, "gaussian", n, 20) for n in self.single_samples]
                for c in ("mppi-cbf", "mppi")}

    def narrow_configs(self) -> list[Config]:
        """Fig. ``multi_traj``: MPPI T=40 and MPPI-CBF (gaussian) T=20 for each N."""
        return [cfg for n in self.narrow_samples for cfg in (
            Config("narrow", NARROW_GAP, "mppi", "gaussian", n, 40),
            Config("narrow", NARROW_GAP, "mppi-cbf", "gaussian", n, 20))]

    def table_main(self) -> list[Config]:
        """Table 1: every figure configuration."""
        single = self.single_configs()
        return single["mppi-cbf"] + single["mppi"] + self.narrow_configs()

    def table_efficiency(self) -> list[Config]:
        """Table 2: narrow passage, five configurations x N."""
        return [c for n in self.efficiency_samples for c in five_controllers("narrow", NARROW_GAP, n)]

    def table_gap(self) -> list[Config]:
        """Table 3: five configurations x gap at N = gap_samples."""
        return [c for g in self.gaps for c in five_controllers("narrow", g, self.gap_samples)]

    def all_configs(self) -> list[Config]:
        """Every distinct configuration, in first-use order."""
        return list(dict.fromkeys(self.table_main() + self.table_efficiency() + self.table_gap()))


PLANS = {
    "full": Plan("full", 20, (500, 200, 100, 50), 100, (50, 100), (10, 20, 50, 100, 200, 500),
                 (0.1, 0.2, 0.4), 50, 200),
    "quick": Plan("quick", 2, (50, 10), 50, (10, 50), (10, 50), (0.1, 0.2, 0.4), 50, 60),
    "smoke": Plan("smoke", 1, (10,), 10, (10,), (10,), (0.1, 0.2, 0.4), 10, 12),
}


# ----------------------------------------------------------------------------------------------- episodes
@dataclass(frozen=True)
class Job:
    """One episode to run: the configuration, the seed and what to keep beyond the scalar record.

    Attributes:
        config: the configuration.
        seed: the seed.
        max_steps: the step limit.
        sample_steps: control steps whose sample rollouts to keep (figure episodes).
        last_samples: also keep the last control call's rollouts if a ``sample_steps`` entry is not
            reached (the episode ended first).
        trajectory: keep the executed states and running costs (figure episodes).
        tb_root: TensorBoard root (``OUT/tb``); the run is ``tb_root/<config.key>/<seed>``.
    """

    config: Config
    seed: int
    max_steps: int
    sample_steps: tuple[int, ...] = ()
    last_samples: bool = False
    trajectory: bool = False
    tb_root: str | None = None

    @property
    def ident(self) -> tuple[str, int, int]:
        return (self.config.key, self.seed, self.max_steps)


def sample_step(t: float, dt: float) -> int:
    """The control step at time ``t`` (``round(t / dt)``: 0.35 s -> 7 at ``dt = 0.05``)."""
    return int(round(t / dt))


def episode_jobs(plan: Plan, tb_root: str | None = None, max_steps: int | None = None) -> list[Job]:
    """Every episode of ``plan``, each once, with the figure requirements of seed 0 merged in.

    Ordered with the expensive controllers (MPPI-CBF, large N) first, which balances the workers.
    """
    max_steps = plan.max_steps if max_steps is None else max_steps
    need: dict[Config, dict[str, Any]] = {c: {"steps": set(), "last": False, "traj": False}
                                          for c in plan.all_configs()}
    dt = Scenario.builtin("single").dt
    for cfg in plan.table_main():
        need[cfg]["traj"] = True
    for cfgs in plan.single_configs().values():
        for cfg in cfgs:
            if cfg.samples == plan.samples_figure_samples:
                need[cfg]["steps"].add(sample_step(SAMPLE_TIMES[0], dt))
    for cfg in plan.narrow_configs():
        need[cfg]["steps"].update(sample_step(t, dt) for t in SAMPLE_TIMES)
        need[cfg]["last"] = True
    jobs = []
    for cfg, req in need.items():
        for seed in range(plan.seeds):
            fig = seed == 0
            jobs.append(Job(cfg, seed, max_steps, tuple(sorted(req["steps"])) if fig else (),
                            req["last"] and fig, req["traj"] and fig, tb_root))
    cost = {"mppi": 1.0, "shield": 2.0, "mppi-cbf": 10.0}
    return sorted(jobs, key=lambda j: -cost[j.config.controller] * j.config.samples ** 0.5 * j.config.horizon)


def controller_params(ctrl: torch.nn.Module) -> dict[str, Any]:
    """The gains a record was produced with (``--resume`` reuses a record only if they still match)."""
    out: dict[str, Any] = {}
    for name in ("alpha", "c", "lambda_", "gamma", "delta", "slack_penalty", "condition", "backend", "form"):
        value = getattr(ctrl, name, None)
        if isinstance(value, torch.Tensor):
            value = float(value.detach())
        if isinstance(value, float):
            value = float(f"{value:.6g}")  # equal across processes, robust to float32 round trips
        if value is not None:
            out[name] = value
    penalty = getattr(ctrl, "penalty", None)
    out["collision_penalty"] = float(getattr(penalty, "weight", 0.0)) if penalty is not None else 0.0
    return out


class _SolverTimer:
    """Wraps a controller so its ``last`` diagnostics also report ``solver_ms``.

    ``solver_ms`` is the wall-clock time spent inside the controller's
    :class:`~torch_mppi_cbf.SafeDistributionLayer` submodules during the call (forward pre/post hooks);
    controllers without one report none (NaN in the record, left out of TensorBoard).
    """

    def __init__(self, ctrl: torch.nn.Module) -> None:
        from torch_mppi_cbf.safe_distribution import SafeDistributionLayer

        self.ctrl = ctrl
        self.last: Any = None
        self._seconds = 0.0
        self._tic = 0.0
        self.layers = [m for m in ctrl.modules() if isinstance(m, SafeDistributionLayer)]
        for layer in self.layers:  # hook the backend module: every solve goes through it
            layer.solver.register_forward_pre_hook(self._start)
            layer.solver.register_forward_hook(self._stop)

    def _start(self, module, args) -> None:
        self._tic = time.perf_counter()

    def _stop(self, module, args, output) -> None:
        self._seconds += time.perf_counter() - self._tic

    def reset(self, seed: int | None = None) -> None:
        self.ctrl.reset(seed=seed)
        self.last = None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        self._seconds = 0.0
        u = self.ctrl(x)
        solver_ms = 1e3 * self._seconds if self.layers else None
        self.last = _DiagView(self.ctrl.last, solver_ms)
        return u


class _DiagView:
    """The controller's diagnostics with a ``solver_ms`` attribute added (read-only delegation)."""

    def __init__(self, diag: Any, solver_ms: float | None) -> None:
        self._diag, self.solver_ms = diag, solver_ms

    def __getattr__(self, name: str) -> Any:
        return getattr(self._diag, name)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _rounded(t: torch.Tensor, digits: int = 6) -> list:
    """Nested lists of ``digits`` significant digits (keeps episodes.jsonl small)."""
    return [float(f"{v:.{digits}g}") for v in t.reshape(-1).tolist()] if t.dim() <= 1 else \
        [_rounded(r, digits) for r in t]


def _nanmean(t: torch.Tensor) -> float | None:
    t = t[torch.isfinite(t)]
    return float(t.mean()) if t.numel() else None


def record_from_result(job: Job, result: EpisodeResult, params: dict[str, Any]) -> dict[str, Any]:
    """The ``episodes.jsonl`` record of one episode."""
    rec: dict[str, Any] = {
        "key": job.config.key, "config": asdict(job.config), "seed": job.seed, "max_steps": job.max_steps,
        "params": params, "reached": bool(result.reached), "collided": bool(result.collided),
        "success": bool(result.success), "steps": int(result.steps),
        "min_barrier": _finite(result.min_barrier_overall), "safe_fraction": _finite(result.mean_safe_fraction),
        "ess": _nanmean(result.ess), "solver_ms": _nanmean(result.solver_ms),
        "ms_per_step": _finite(result.ms_per_step), "total_cost": _finite(result.total_cost),
        "failure": result.failure, "error": None,
        "sample_steps": list(job.sample_steps), "last_samples": job.last_samples, "trajectory": job.trajectory,
    }
    if job.trajectory:
        rec["states"] = _rounded(result.states)
        rec["step_costs"] = _rounded(result.step_costs)
    if job.sample_steps:
        keep = {t for t in job.sample_steps if t in result.samples}
        if job.last_samples and len(keep) < len(job.sample_steps) and result.samples:
            keep.add(max(result.samples))
        rec["samples"] = {str(t): {"states": _rounded(result.samples[t][0].double()),
                                   "costs": _rounded(result.samples[t][1].double())} for t in sorted(keep)}
    return rec


def run_job(job: Job) -> dict[str, Any]:
    """Run one episode (in a worker) and return its record; an exception becomes ``record["error"]``.

    The TensorBoard run ``tb_root/<key>/<seed>`` is emptied first, so a rerun does not duplicate scalars.
    """
    try:
        ctrl = job.config.build(job.seed)
        params = controller_params(ctrl)
        timed = _SolverTimer(ctrl)
        writer = None
        if job.tb_root is not None:
            from torch_mppi_cbf.tb import episode_writer

            root = os.path.join(job.tb_root, job.config.key)
            shutil.rmtree(os.path.join(root, str(job.seed)), ignore_errors=True)
            writer = episode_writer(root, job.seed, {**asdict(job.config), "seed": job.seed,
                                                     "max_steps": job.max_steps, **params})
        # All steps are recorded when the last call may be needed; the record keeps only the wanted ones.
        record_at = range(job.max_steps) if job.last_samples else job.sample_steps
        try:
            with torch.no_grad():  # evaluation: no gradient w.r.t. alpha / c is needed
                result = run_episode(timed, job.config.scenario_obj(), max_steps=job.max_steps, writer=writer,
                                     record_samples_at=record_at, seed=job.seed)
            if writer is not None:
                from torch_mppi_cbf.tb import log_episode

                log_episode(writer, result)
        finally:
            if writer is not None:
                writer.close()
        return record_from_result(job, result, params)
    except Exception as exc:  # a broken configuration must not lose the rest of a long sweep
        return {"key": job.config.key, "config": asdict(job.config), "seed": job.seed, "max_steps": job.max_steps,
                "params": {}, "reached": False, "collided": False, "success": False, "steps": 0,
                "min_barrier": None, "safe_fraction": None, "ess": None, "solver_ms": None, "ms_per_step": None,
                "total_cost": None, "failure": None,
                "error": "".join(traceback.format_exception_only(type(exc), exc)).strip(),
                "sample_steps": list(job.sample_steps), "last_samples": job.last_samples,
                "trajectory": job.trajectory}


def _init_worker() -> None:
    torch.set_num_threads(1)  # W workers on W cores: no oversubscription
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle (it terminates the pool)


def record_matches(rec: dict[str, Any], job: Job, params: dict[str, Any]) -> bool:
    """``rec`` (from episodes.jsonl) answers ``job``: same episode, same gains, the figure data present."""
    if (rec.get("key"), rec.get("seed"), rec.get("max_steps")) != job.ident or rec.get("error"):
        return False
    if rec.get("params") != params:
        return False
    if job.trajectory and "states" not in rec:
        return False
    if job.sample_steps:
        have = set(rec.get("samples", {}))
        if not set(rec.get("sample_steps", [])) >= set(job.sample_steps) or not have:
            return False
        if job.last_samples and not rec.get("last_samples"):
            return False
    return True


def load_records(path: str) -> list[dict[str, Any]]:
    """Records of ``episodes.jsonl``; a truncated last line (interrupted write) is skipped."""
    if not os.path.exists(path):
        return []
    out = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


# -------------------------------------------------------------------------------------------- statistics
def _quartiles(values: Sequence[float]) -> tuple[float, float, float]:
    """Median and the quartiles (linear interpolation between order statistics)."""
    v = torch.tensor(sorted(values), dtype=torch.float64)
    q = torch.quantile(v, torch.tensor([0.25, 0.5, 0.75], dtype=torch.float64))
    return float(q[1]), float(q[0]), float(q[2])


def summarize_records(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Statistics of one configuration over its seeds.

    * ``success_rate``: reached the goal without a collision; ``collision_rate``: some executed state has
      ``min_j h_j < 0``. Both over all ``n`` episodes (an episode that raised counts as neither).
    * ``steps_median``, ``steps_q1``, ``steps_q3``: over the successful episodes only (``None`` if none).
    * ``min_barrier_worst`` / ``min_barrier_median``: min / median over episodes of ``min_t min_j h_j(x_t)``.
    * ``safe_fraction``: mean over episodes of the per-step mean fraction of safe sample rollouts.
    * ``ms_per_step``: median over episodes of the mean control-call time; ``solver_ms``: same for the
      time inside the safe-distribution layer (``None`` without one); ``ess``: mean effective sample size.

    Raises:
        ValueError: for an empty ``records``.
    """
    if not records:
        raise ValueError("records: expected at least one episode record, got none")
    n = len(records)
    ok = [r for r in records if r["success"]]
    q = _quartiles([r["steps"] for r in ok]) if ok else (None, None, None)

    def vals(name: str) -> list[float]:
        return [r[name] for r in records if r.get(name) is not None]

    hb, sf, ms, sol, ess = (vals(k) for k in ("min_barrier", "safe_fraction", "ms_per_step", "solver_ms", "ess"))
    return {
        "episodes": n,
        "seeds": sorted(r["seed"] for r in records),
        "success_rate": len(ok) / n,
        "collision_rate": sum(bool(r["collided"]) for r in records) / n,
        "successes": len(ok),
        "steps_median": q[0], "steps_q1": q[1], "steps_q3": q[2],
        "min_barrier_worst": min(hb) if hb else None,
        "min_barrier_median": statistics.median(hb) if hb else None,
        "safe_fraction": statistics.fmean(sf) if sf else None,
        "ms_per_step": statistics.median(ms) if ms else None,
        "solver_ms": statistics.median(sol) if sol else None,
        "ess": statistics.fmean(ess) if ess else None,
        "failures": sum(r.get("failure") is not None for r in records),
        "errors": sum(r.get("error") is not None for r in records),
    }


# ------------------------------------------------------------------------------------------------ tables
TABLE_COLUMNS = ("scenario", "gap", "controller", "form", "N", "T", "seeds", "success", "collision",
                 "steps to goal: median [IQR]", "min h: worst (median)", "safe samples", "ms/step")
EFFICIENCY_PREFIX = ("controller", "form", "T", "gap", "seeds")


def _num(x: float | None, fmt: str = ".2f") -> str:
    return "-" if x is None else format(x, fmt)


def _row(cfg: Config, s: dict[str, Any]) -> list[str]:
    seeds = s["seeds"]
    steps = "-" if s["steps_median"] is None else \
        f"{s['steps_median']:g} [{s['steps_q1']:g}, {s['steps_q3']:g}]"
    return [cfg.scenario, "-" if cfg.gap is None else f"{cfg.gap:g}", cfg.controller,
            "-" if cfg.controller == "mppi" else cfg.form, str(cfg.samples), str(cfg.horizon),
            f"{seeds[0]}..{seeds[-1]}" if seeds else "-",
            f"{s['success_rate']:.2f}", f"{s['collision_rate']:.2f}", steps,
            f"{_num(s['min_barrier_worst'], '.3f')} ({_num(s['min_barrier_median'], '.3f')})",
            _num(s["safe_fraction"]), _num(s["ms_per_step"], ".1f")]


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def render_tables(plan: Plan, stats: dict[str, dict[str, Any]], meta: dict[str, Any]) -> str:
    """The Markdown of Tables 1-3 (``stats``: :func:`summarize_records` by configuration key)."""

    def table(cfgs: Sequence[Config]) -> str:
        return _markdown(TABLE_COLUMNS, [_row(c, stats[c.key]) for c in cfgs])

    # MPPI has no CBF: only its temperature matters.
    params = "; ".join(f"{c}: " + ", ".join(f"{k}={v}" for k, v in p.items()
                                            if k in (("lambda_",) if c == "mppi" else ("alpha", "c", "lambda_")))
                       for c, p in meta["params"].items())
    parts = [
        f"Mode `{plan.name}` ({plan.describe()}), {meta['episodes']} episodes, measured "
        f"{meta['duration_s'] / 60:.1f} min on {meta['workers']} worker(s) (`{meta['command']}`). "
        f"Controller gains: {params}.",
        "Success: goal reached without collision. Steps to goal: over the successful episodes only "
        "(\"-\" when none). min h: `min_t min_j h_j(x_t)` over the executed states, worst (median) over seeds; "
        "< 0 is a collision. Safe samples: fraction of the N sample rollouts with `min_j h_j >= 0` at every "
        "predicted step, mean over control steps and seeds. ms/step: median over seeds of the mean wall-clock "
        "time of a control call (one torch thread, workers in parallel).",
        "**Table 1. Figure configurations** (single obstacle: Figs. single_CBF_traj / single_MPPI_traj; "
        "narrow passage: Fig. multi_traj).\n\n" + table(plan.table_main()),
    ]
    eff = plan.table_efficiency()
    groups = list(dict.fromkeys(Config(c.scenario, c.gap, c.controller, c.form, 0, c.horizon) for c in eff))
    pivot = []
    for g in groups:
        seeds = stats[next(c for c in eff if (c.controller, c.form, c.horizon) == (g.controller, g.form,
                                                                                 g.horizon)).key]["seeds"]
        row = [g.controller, "-" if g.controller == "mppi" else g.form, str(g.horizon), f"{g.gap:g}",
               f"{seeds[0]}..{seeds[-1]}"]
        for n in plan.efficiency_samples:
            s = stats[Config(g.scenario, g.gap, g.controller, g.form, n, g.horizon).key]
            row.append(f"{s['success_rate']:.2f} / {s['collision_rate']:.2f}")
        pivot.append(row)
    parts.append(
        "**Table 2. Sample efficiency, narrow passage**: success rate / collision rate against the number of "
        "samples N.\n\n" + _markdown(EFFICIENCY_PREFIX + tuple(f"N={n}" for n in plan.efficiency_samples),
                                     pivot)
        + "\n\nTable 2, all statistics:\n\n" + table(eff))
    parts.append(f"**Table 3. Gap of the narrow passage**, N = {plan.gap_samples}.\n\n" + table(plan.table_gap()))
    errors = sum(s["errors"] for s in stats.values())
    if errors:
        parts.append(f"**{errors} episode(s) raised an exception** (see `error` in episodes.jsonl); they count "
                     "as unsuccessful.")
    return "\n\n".join(parts) + "\n"


def _readme_parts(path: str) -> tuple[str, str]:
    """``path``'s text before ``<!-- results:start -->`` and after ``<!-- results:end -->``.

    Raises:
        ValueError: if ``path`` cannot be read or lacks exactly one ordered pair of markers.
    """
    try:
        with open(path, encoding="utf-8") as fh:
            old = fh.read()
    except OSError as exc:
        raise ValueError(f"--readme: cannot read {path!r} ({exc.strerror})") from None
    starts, ends = old.count(README_START), old.count(README_END)
    if starts != 1 or ends != 1 or old.index(README_START) > old.index(README_END):
        raise ValueError(f"--readme: expected {path!r} to contain one {README_START!r} followed by one "
                         f"{README_END!r}, got {starts} start and {ends} end marker(s)")
    head, rest = old.split(README_START)
    return head, rest.split(README_END)[1]


def update_readme(path: str, text: str) -> None:
    """Replace what lies between ``<!-- results:start -->`` and ``<!-- results:end -->`` in ``path`` by ``text``.

    Raises:
        ValueError: if ``path`` cannot be read or lacks exactly one ordered pair of markers.
    """
    head, tail = _readme_parts(path)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(head + README_START + "\n" + text.rstrip("\n") + "\n" + README_END + tail)


# ----------------------------------------------------------------------------------------------- figures
def _trajectory(rec: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    return (torch.tensor(rec["states"], dtype=torch.float64).reshape(-1, 3),
            torch.tensor(rec["step_costs"], dtype=torch.float64))


def _samples(rec: dict[str, Any], step: int) -> tuple[int, torch.Tensor, torch.Tensor] | None:
    """The recorded rollouts at ``step``, else the last recorded ones (episode ended earlier)."""
    samples = rec.get("samples") or {}
    if not samples:
        return None
    t = step if str(step) in samples else max(int(k) for k in samples)
    s = samples[str(t)]
    return t, torch.tensor(s["states"], dtype=torch.float64), torch.tensor(s["costs"], dtype=torch.float64)


def make_figures(plan: Plan, out: str, figure_records: dict[str, dict[str, Any]]) -> dict[str, str]:
    """Write the figures of the module docstring from the seed-0 records; returns ``{figure: path}``."""
    import matplotlib.pyplot as plt

    from torch_mppi_cbf.plotting import draw_scenario, plot_costs, plot_samples, plot_trajectories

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
    cfgs = plan.single_configs()
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    for ax, (ctrl, label) in zip(axes, (("mppi-cbf", "(a) MPPI-CBF"), ("mppi", "(b) MPPI"))):
        trajs = [_trajectory(figure_records[c.key])[0] for c in cfgs[ctrl]]
        plot_trajectories(single, trajs, title=f"{label}, single obstacle, T = 20, seed 0",
                          labels=[f"N = {c.samples}" for c in cfgs[ctrl]], ax=ax)
    save(fig, "single_traj.png")

    # Fig. cost_single: one panel per N, both controllers
    fig, axes = plt.subplots(1, len(plan.single_samples), figsize=(4.2 * len(plan.single_samples), 3.6),
                             squeeze=False, sharey=True)
    for ax, cbf, mppi in zip(axes[0], cfgs["mppi-cbf"], cfgs["mppi"]):
        plot_costs([_trajectory(figure_records[c.key])[1] for c in (cbf, mppi)], title=f"N = {cbf.samples}",
                   labels=["MPPI-CBF", "MPPI"], dt=dt, ax=ax)
    fig.suptitle("Running cost q (eq. sim_cost_function), single obstacle, T = 20, seed 0")
    save(fig, "cost_single.png")

    # Fig. single_plot: sample rollouts at t = 0.35 s
    step = sample_step(SAMPLE_TIMES[0], dt)
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2))
    for ax, (ctrl, label) in zip(axes, (("mppi", "(a) MPPI"), ("mppi-cbf", "(b) MPPI-CBF"))):
        cfg = next(c for c in cfgs[ctrl] if c.samples == plan.samples_figure_samples)
        _sample_panel(ax, single, figure_records[cfg.key], step, f"{label}, {cfg.samples} samples", dt,
                      plot_samples, draw_scenario)
    save(fig, "single_plot.png")

    # Figs. multi_traj / cost_multi
    narrow_cfgs = plan.narrow_configs()
    narrow_sc = narrow_cfgs[0].scenario_obj()
    labels = [f"{c.name}, N = {c.samples}" for c in narrow_cfgs]
    recs = [figure_records[c.key] for c in narrow_cfgs]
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
            for j, cfg in enumerate(c for c in narrow_cfgs if c.samples == samples):
                _sample_panel(axes[i, j], narrow_sc, figure_records[cfg.key], step,
                              f"{cfg.name}, {cfg.samples} samples", dt, plot_samples, draw_scenario)
        save(fig, f"multi_samples_{t:g}s.png")
    return paths


def _sample_panel(ax, scenario: Scenario, rec: dict[str, Any], step: int, label: str, dt: float,
                  plot_samples, draw_scenario) -> None:
    """Sample rollouts of the control call at ``step`` (or the last one) with the executed path so far."""
    got = _samples(rec, step)
    if got is None:
        draw_scenario(ax, scenario)
        ax.set_title(f"{label}: no control call recorded")
        return
    t, states, costs = got
    note = "" if t == step else f"\n(episode ended before t = {step * dt:.2f} s: its last control call)"
    states_exec = _trajectory(rec)[0][: t + 1] if "states" in rec else None
    plot_samples(scenario, states, costs, executed=states_exec, ax=ax,
                 title=f"{label} at t = {t * dt:.2f} s{note}")


# ------------------------------------------------------------------------------------------ time estimate
def estimate_seconds(jobs: Sequence[Job], workers: int, log=print) -> float:
    """Expected wall-clock seconds of ``jobs``, from one timed episode per controller type.

    A type is (controller, form, T). Its reference episode runs on the narrow passage with N = 100 for
    the jobs' step limit, giving the step count ``S`` and the mean ms per step at N = 100. The first 5
    control steps at the largest N of the type's jobs, against the reference's first 5, give the growth
    with N (linear in N, at least half the N = 100 cost). Each job is then ``S * ms(N)``; the sum is
    divided by ``min(workers, cpu count)``. Approximate: episode lengths and solver effort vary across
    configurations and seeds, and the cores may be shared.
    """
    by_type: dict[tuple[str, str, int], list[Job]] = {}
    for j in jobs:
        by_type.setdefault((j.config.controller, j.config.form, j.config.horizon), []).append(j)
    total = 0.0
    head = 5
    for (ctrl, form, horizon), group in by_type.items():
        max_steps = group[0].max_steps
        ref = Config("narrow", NARROW_GAP, ctrl, form, 100, horizon)
        n_max = max(j.config.samples for j in group)
        with torch.no_grad():
            res = run_episode(ref.build(0), ref.scenario_obj(), max_steps=max_steps, seed=0)
            ratio = 1.0
            if n_max != 100 and res.steps:
                big = Config("narrow", NARROW_GAP, ctrl, form, n_max, horizon)
                big_ms = run_episode(big.build(0), big.scenario_obj(), max_steps=min(head, max_steps),
                                     seed=0).step_ms
                ratio = float(big_ms.mean() / res.step_ms[: big_ms.numel()].mean())
        ms100 = res.ms_per_step if res.steps else 0.0
        slope = 0.0 if n_max == 100 else (ratio - 1.0) / (n_max - 100)
        seconds = sum(res.steps * ms100 * max(0.5, 1.0 + slope * (j.config.samples - 100)) / 1e3 for j in group)
        log(f"  {ref.name}: {res.steps} steps x {ms100:.1f} ms at N=100 (x{ratio:.2f} at N={n_max})"
            f" -> {len(group)} episodes ~ {seconds:.0f} s")
        total += seconds
    return total / max(1, min(workers, os.cpu_count() or 1))


# --------------------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="a reduced sweep, under two minutes on 2 cores")
    mode.add_argument("--smoke", action="store_true", help="the smallest sweep (used by the test suite)")
    parser.add_argument("--out", default=os.path.join("runs", "paper"), help="output directory (default runs/paper)")
    parser.add_argument("--seeds", type=int, default=None, help="number of seeds 0..N-1 (default: 20 full, 2 quick)")
    parser.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the mode's)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--resume", action="store_true", help="reuse the matching records of OUT/episodes.jsonl")
    parser.add_argument("--update-readme", action="store_true", help="write the tables into the README's results "
                        f"section ({README_START} ... {README_END})")
    parser.add_argument("--readme", default=os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                                         "README.md"), help="README for --update-readme")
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


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def run(args: argparse.Namespace) -> int:
    """The sweep, figures, tables and summary; returns the exit code (1 if an episode raised)."""
    from tqdm import tqdm

    t_start = time.perf_counter()
    plan = _plan(args)
    if args.workers < 1:
        raise ValueError(f"--workers: expected a positive integer, got {args.workers}")
    if args.update_readme:
        _readme_parts(args.readme)  # a README without markers fails now, not after the sweep
    torch.set_num_threads(1)
    out = args.out
    os.makedirs(out, exist_ok=True)
    tb_root = os.path.join(out, "tb")
    jobs = episode_jobs(plan, tb_root)
    configs = plan.all_configs()
    params = {c.key: controller_params(c.build(0)) for c in configs}
    episodes_path = os.path.join(out, "episodes.jsonl")

    done: dict[tuple[str, int, int], dict[str, Any]] = {}
    if args.resume:
        by_ident = {(r.get("key"), r.get("seed"), r.get("max_steps")): r for r in load_records(episodes_path)}
        for job in jobs:
            rec = by_ident.get(job.ident)
            if rec is not None and record_matches(rec, job, params[job.config.key]):
                done[job.ident] = rec
    else:
        open(episodes_path, "w").close()
    todo = [j for j in jobs if j.ident not in done]
    print(f"{plan.describe()}\n{len(configs)} configurations, {len(jobs)} episodes "
          f"({len(done)} reused from {episodes_path}, {len(todo)} to run) on {args.workers} worker(s)")
    if todo:
        print("Estimating the duration (one episode per controller type):")
        est = estimate_seconds(todo, args.workers)
        # Plus what has passed already (the timing) and about 10 s for the workers' start and the figures.
        est += time.perf_counter() - t_start + 10.0
        print(f"Estimated duration: ~{est / 60:.1f} min in all (longer if episodes stall until max_steps "
              f"= {plan.max_steps}, or the cores are shared)", flush=True)

    errors = 0
    with open(episodes_path, "a", encoding="utf-8") as log, \
            tqdm(total=len(jobs), initial=len(done), unit="episode", disable=args.quiet, file=sys.stderr,
                 dynamic_ncols=True) as bar:
        def take(rec: dict[str, Any]) -> None:
            nonlocal errors
            done[(rec["key"], rec["seed"], rec["max_steps"])] = rec
            log.write(json.dumps(_json_safe(rec)) + "\n")
            log.flush()
            if rec["error"]:
                errors += 1
                tqdm.write(f"warning: {rec['key']} seed {rec['seed']}: {rec['error']}", file=sys.stderr)
            bar.set_postfix_str(f"{rec['key']} s{rec['seed']}: {rec['steps']} steps"
                                f"{' reached' if rec['reached'] else ''}{' COLLIDED' if rec['collided'] else ''}")
            bar.update(1)

        if args.workers == 1 or len(todo) <= 1:
            for job in todo:
                take(run_job(job))
        else:
            ctx = multiprocessing.get_context("spawn")
            with ctx.Pool(args.workers, initializer=_init_worker) as pool:
                for rec in pool.imap_unordered(run_job, todo, chunksize=1):
                    take(rec)

    # Statistics, tables, summary, figures.
    stats = {c.key: summarize_records([done[(c.key, s, plan.max_steps)] for s in range(plan.seeds)])
             for c in configs}
    figure_records = {j.config.key: done[j.ident] for j in jobs if j.trajectory or j.sample_steps}
    figures = make_figures(plan, out, figure_records)
    duration = time.perf_counter() - t_start
    meta = {
        "mode": plan.name, "plan": asdict(plan), "describe": plan.describe(), "episodes": len(jobs),
        "episodes_run": len(todo), "workers": args.workers, "duration_s": duration,
        "command": " ".join(["python", "scripts/reproduce_paper.py"] + sys.argv[1:]),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"), "torch": torch.__version__,
        "params": {name: p for name, p in _params_by_type(configs, params).items()},
        "notes": {
            "success": "goal reached (||p - p_d|| <= goal_tolerance) without collision",
            "steps": "steps to goal over successful episodes only (None when none)",
            "min_barrier": "min over executed states of min_j h_j; worst and median over seeds",
            "safe_fraction": "fraction of sample rollouts with min_j h_j >= 0 at all predicted steps, "
                             "mean over control steps and seeds",
            "ms_per_step": "median over seeds of the mean wall-clock ms per control call (1 torch thread)",
        },
    }
    tables = render_tables(plan, stats, meta)
    with open(os.path.join(out, "tables.md"), "w", encoding="utf-8") as fh:
        fh.write("# Reproduction of the paper's Sec. V\n\n" + tables)
    summary = {
        "meta": meta,
        "configs": {c.key: {"config": asdict(c), "params": params[c.key], "stats": stats[c.key]} for c in configs},
        "tables": {"main": [c.key for c in plan.table_main()],
                   "sample_efficiency": [c.key for c in plan.table_efficiency()],
                   "gap_sweep": [c.key for c in plan.table_gap()]},
        "figures": figures,
    }
    with open(os.path.join(out, "summary.json"), "w", encoding="utf-8") as fh:
        json.dump(_json_safe(summary), fh, indent=1, allow_nan=False)
        fh.write("\n")
    if args.update_readme:
        update_readme(args.readme, tables)
    print(tables)
    print(f"Wrote {out}/tables.md, summary.json, episodes.jsonl, {len(figures)} figures, tb/. "
          f"Duration: {duration / 60:.1f} min ({duration:.0f} s) for {len(todo)} episodes run.")
    if errors:
        print(f"error: {errors} episode(s) raised an exception (see episodes.jsonl)", file=sys.stderr)
    return 1 if errors else 0


def _params_by_type(configs: Sequence[Config], params: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Gains per controller type (they do not depend on N, T or the scenario)."""
    out: dict[str, dict[str, Any]] = {}
    for c in configs:
        name = c.controller if c.controller == "mppi" else f"{c.controller} ({c.form})"
        out.setdefault(name, params[c.key])
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns 0, 1 (an episode raised), 2 (invalid argument: ``error: ...`` on stderr) or 130
    (interrupted; ``--resume`` continues)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else 2
    try:
        return run(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # the finished episodes are already in episodes.jsonl
        print(f"\ninterrupted: rerun with --resume --out {args.out} to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
