r"""The sweep engine: episodes -> tasks -> an executor -> records (JSON lines), with resume.

:func:`run_sweep` takes the episodes of a grid (:class:`~torch_mppi_cbf.experiments.grid.Grid`), reuses
the matching records of an earlier run of the same results file (``resume``), groups the rest into
tasks, runs them on an executor (:mod:`~torch_mppi_cbf.experiments.executors`: local worker processes by
default, Ray for a cluster) with a progress bar, and appends every record as it arrives
(:class:`~torch_mppi_cbf.experiments.records.RecordLog`). A task is

* ``loop="single"``: one episode with its own controller (:func:`~torch_mppi_cbf.experiments.episodes.run_single`,
  through :func:`torch_mppi_cbf.sim.runner.run_episode`: per-step TensorBoard scalars and sample rollouts
  available), or
* ``loop="batch"``: up to ``batch_size`` episodes of one configuration and disturbance as the
  environments of one batched controller (:func:`~torch_mppi_cbf.experiments.episodes.run_batch`), at
  most ``max_batch_samples`` samples ``E K`` per batch (memory).

A record is reused by ``resume`` when its identity (setup key, seed, step limit), the controller's gains
(rebuilt now), the rules and the loop kind match, and it holds the payloads the episode asks for.
Batches of a resumed run are formed from the episodes still missing, so their composition (and with it
the controller noise of a batched episode, see its ``executor`` field) can differ from an uninterrupted run.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Sequence

import torch

from ..sim.runner import run_episode
from .episodes import Rules, controller_params, run_batch, run_single
from .executors import LocalExecutor
from .grid import Episode
from .records import EpisodeRecord, RecordLog, latest, load_records

__all__ = ["LOOPS", "Task", "Sweep", "SweepResult", "execute", "plan_tasks", "record_matches", "run_sweep",
           "estimate_seconds", "script_main"]

LOOPS = ("single", "batch")

COST_WEIGHT = {"mppi-cbf": 10.0, "shield": 2.0}
"""Relative cost of a sample-step per controller (task ordering only: expensive tasks first balance the
workers); unlisted controllers count as 1."""


@dataclass(frozen=True)
class Task:
    """Episodes run together: one (``loop="single"``) or one batch (``loop="batch"``)."""

    episodes: tuple[Episode, ...]
    loop: str
    rules: Rules

    @property
    def cost(self) -> float:
        cfg = self.episodes[0].config
        return COST_WEIGHT.get(cfg.controller, 1.0) * cfg.samples**0.5 * cfg.horizon * len(self.episodes)


def execute(task: Task) -> list[EpisodeRecord]:
    """Run a task (in a worker); returns its records (an episode that raised has ``error`` set)."""
    if task.loop == "batch":
        return run_batch(task.episodes, task.rules)
    return [run_single(ep, task.rules) for ep in task.episodes]


def plan_tasks(episodes: Sequence[Episode], *, rules: Rules = Rules(), loop: str = "single", batch_size: int = 1,
               max_batch_samples: int = 40_000) -> list[Task]:
    """Group ``episodes`` into tasks (module docstring), most expensive first.

    Raises:
        ValueError: an unknown ``loop`` or a non-positive ``batch_size`` / ``max_batch_samples``.
    """
    if loop not in LOOPS:
        raise ValueError(f"loop: must be one of {sorted(LOOPS)}, got {loop!r}")
    for name, v in (("batch_size", batch_size), ("max_batch_samples", max_batch_samples)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: expected a positive integer, got {v!r}")
    if loop == "single":
        tasks = [Task((ep,), loop, rules) for ep in episodes]
    else:
        groups: dict[Any, list[Episode]] = {}
        for ep in episodes:
            groups.setdefault((ep.config, ep.disturbance), []).append(ep)
        tasks = []
        for (cfg, _), eps in groups.items():
            size = max(1, min(batch_size, max_batch_samples // cfg.samples))
            tasks += [Task(tuple(eps[i: i + size]), loop, rules) for i in range(0, len(eps), size)]
    return sorted(tasks, key=lambda t: -t.cost)


def record_matches(rec: EpisodeRecord, episode: Episode, params: dict[str, Any], rules: Rules, loop: str) -> bool:
    """``rec`` answers ``episode``: same episode, gains, rules and loop kind, no error, the payloads present."""
    if rec.ident != episode.ident or rec.error is not None or rec.params != params:
        return False
    if rec.rules != asdict(rules) or rec.executor.get("loop", "single") != loop:
        return False
    keep, data = episode.keep, rec.data
    if (keep.trajectory or keep.positions) and data.get("digits", 6) < keep.digits:
        return False
    if keep.trajectory and "states" not in data:
        return False
    if keep.positions and "positions" not in data:
        return False
    if keep.sample_steps:
        if not set(data.get("sample_steps", [])) >= set(keep.sample_steps) or not data.get("samples"):
            return False
        if keep.last_samples and not data.get("last_samples"):
            return False
    return True


@dataclass
class SweepResult:
    """What :func:`run_sweep` returns.

    Attributes:
        records: the record of every requested episode by identity (reused or run).
        reused, ran: episode counts.
        errors: records with ``error`` set among those run.
        duration_s: wall-clock seconds of the sweep.
        provenance: the results file's provenance (versions, machine, command, start and end time).
    """

    records: dict[tuple[str, int, int], EpisodeRecord]
    reused: int
    ran: int
    errors: int
    duration_s: float
    provenance: dict[str, Any] = field(default_factory=dict)

    def of(self, episodes: Sequence[Episode]) -> list[EpisodeRecord]:
        """The records of ``episodes``, in their order."""
        return [self.records[ep.ident] for ep in episodes]


def _with_loop(records: list[EpisodeRecord], loop: str) -> list[EpisodeRecord]:
    for r in records:
        r.executor["loop"] = loop
    return records


class Sweep:
    """A sweep prepared: the distinct episodes, the records reused from ``path`` and the episodes to run.

    Args: as :func:`run_sweep` (``episodes``, ``path``, ``rules``, ``loop``, ``batch_size``,
    ``max_batch_samples``, ``resume``).

    Attributes:
        episodes: the distinct episodes by identity (duplicates run once).
        reused: the records reused (``resume``), by identity.
        todo: the episodes to run.
    """

    def __init__(self, episodes: Sequence[Episode], path: str | os.PathLike[str], *, rules: Rules = Rules(),
                 loop: str = "single", batch_size: int = 1, max_batch_samples: int = 40_000,
                 resume: bool = False) -> None:
        self.path, self.rules, self.loop, self.resume = path, rules, loop, resume
        self.episodes: dict[tuple[str, int, int], Episode] = {}
        for ep in episodes:
            self.episodes.setdefault(ep.ident, ep)
        self.reused: dict[tuple[str, int, int], EpisodeRecord] = {}
        if resume:
            old = latest(load_records(path))
            params: dict[Any, dict[str, Any]] = {}
            for ident, ep in self.episodes.items():
                rec = old.get(ident)
                if rec is None:
                    continue
                key = (ep.config, ep.disturbance)
                if key not in params:
                    sc = ep.scenario()
                    params[key] = controller_params(ep.config.build(sc, 0, sc.disturbance))
                if record_matches(rec, ep, params[key], rules, loop):
                    self.reused[ident] = rec
        self.todo = [ep for ident, ep in self.episodes.items() if ident not in self.reused]
        self.tasks = plan_tasks(self.todo, rules=rules, loop=loop, batch_size=batch_size,
                                max_batch_samples=max_batch_samples)

    def run(self, executor=None, *, progress: bool = True, command=None,
            on_record: Callable[[EpisodeRecord], None] | None = None) -> SweepResult:
        """Run the tasks (see :func:`run_sweep`) and return every episode's record."""
        from tqdm import tqdm

        t0 = time.perf_counter()
        done = dict(self.reused)
        executor = executor if executor is not None else LocalExecutor(1)
        errors = 0
        log = RecordLog(self.path, resume=self.resume, command=command)
        with log, tqdm(total=len(self.episodes), initial=len(done), unit="episode", disable=not progress,
                       file=sys.stderr, dynamic_ncols=True) as bar:
            with executor:  # re-entrant: a caller's enclosing `with` keeps the workers for several sweeps
                for records in executor.map_unordered(execute, self.tasks):
                    for rec in _with_loop(records, self.loop):
                        done[rec.ident] = rec
                        log.append(rec)
                        if rec.error is not None:
                            errors += 1
                            tqdm.write(f"warning: {rec.key} seed {rec.seed}: {rec.error}", file=sys.stderr)
                        if on_record is not None:
                            on_record(rec)
                    last = records[-1]
                    bar.set_postfix_str(f"{last.key} s{last.seed}: {last.steps} steps, {last.outcome}")
                    bar.update(len(records))
        return SweepResult(done, len(self.reused), len(self.todo), errors, time.perf_counter() - t0, log.provenance)


def run_sweep(
    episodes: Sequence[Episode],
    path: str | os.PathLike[str],
    *,
    rules: Rules = Rules(),
    executor=None,
    loop: str = "single",
    batch_size: int = 1,
    max_batch_samples: int = 40_000,
    resume: bool = False,
    progress: bool = True,
    command=None,
    on_record: Callable[[EpisodeRecord], None] | None = None,
) -> SweepResult:
    """Run ``episodes`` (duplicates by identity run once) into the results file ``path``.

    Args:
        episodes: what to run.
        path: the JSON-lines results file (appended with ``resume``, else rewritten).
        rules: stops and the deadlock window (:class:`~torch_mppi_cbf.experiments.episodes.Rules`).
        executor: an executor (default :class:`~torch_mppi_cbf.experiments.executors.LocalExecutor` with one
            worker: in this process). Executors are re-entrant: enter one around several sweeps to keep its
            workers (or Ray instance) between them.
        loop, batch_size, max_batch_samples: see :func:`plan_tasks`.
        resume: reuse matching records of ``path`` (module docstring).
        progress: a tqdm progress bar (stderr) over episodes.
        command: the command line for the provenance (default ``sys.argv``).
        on_record: called with each new record (after it is written).

    Returns:
        :class:`SweepResult`.
    """
    sweep = Sweep(episodes, path, rules=rules, loop=loop, batch_size=batch_size, max_batch_samples=max_batch_samples,
                  resume=resume)
    return sweep.run(executor, progress=progress, command=command, on_record=on_record)


def estimate_seconds(episodes: Sequence[Episode], workers: int, log=print) -> float:
    """Expected wall-clock seconds of single-robot ``episodes``, from one timed episode per controller type.

    A type is (controller, form, T, options, disturbance). Its reference episode is the type's first
    episode with ``K = 100`` for its step limit, giving the step count ``S`` and the mean ms per step at
    ``K = 100``. The first 5 control steps at the largest ``K`` of the type, against the reference's
    first 5, give the growth with ``K`` (linear, at least half the ``K = 100`` cost). Each episode is then
    ``S * ms(K)``; the sum is divided by ``min(workers, cpu count)``. Approximate: episode lengths and
    solver effort vary across scenes and seeds, and the cores may be shared.
    """
    by_type: dict[Any, list[Episode]] = {}
    for ep in episodes:
        c = ep.config
        by_type.setdefault((c.controller, c.form, c.horizon, c.options, ep.disturbance), []).append(ep)
    total = 0.0
    head = 5
    for group in by_type.values():
        first = group[0]
        sc = first.scenario()
        max_steps = first.steps(sc)
        ref = first.config.replace(samples=100)
        k_max = max(ep.config.samples for ep in group)
        with torch.no_grad():
            res = run_episode(ref.build(sc, 0, sc.disturbance), sc, max_steps=max_steps, seed=0)
            ratio = 1.0
            if k_max != 100 and res.steps:
                big = first.config.replace(samples=k_max)
                big_ms = run_episode(big.build(sc, 0, sc.disturbance), sc, max_steps=min(head, max_steps),
                                     seed=0).step_ms
                ratio = float(big_ms.mean() / res.step_ms[: big_ms.numel()].mean())
        ms100 = res.ms_per_step if res.steps else 0.0
        slope = 0.0 if k_max == 100 else (ratio - 1.0) / (k_max - 100)
        seconds = sum(res.steps * ms100 * max(0.5, 1.0 + slope * (ep.config.samples - 100)) / 1e3 for ep in group)
        log(f"  {ref.name}: {res.steps} steps x {ms100:.1f} ms at N=100 (x{ratio:.2f} at N={k_max})"
            f" -> {len(group)} episodes ~ {seconds:.0f} s")
        total += seconds
    return total / max(1, min(workers, os.cpu_count() or 1))


def script_main(parser, run: Callable[[Any], int], argv: Sequence[str] | None = None) -> int:
    """The entry point of a sweep script: parse ``argv``, ``run(args)``; returns its code, 2 for a usage error
    or a ``ValueError`` (``error: ...`` on stderr, no traceback), 130 when interrupted (the finished episodes
    are in the results file: ``--resume`` continues)."""
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed its message; return instead of exiting
        return int(exc.code) if isinstance(exc.code, int) else 2
    try:
        return run(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ninterrupted: rerun with --resume --out {getattr(args, 'out', 'OUT')} to continue", file=sys.stderr)
        return 130
