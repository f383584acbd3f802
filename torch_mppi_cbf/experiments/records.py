r"""Episode records: one record type per episode, written as JSON lines with the run's provenance.

A results file (``episodes.jsonl``) is a sequence of JSON objects, one per line, each with a ``"type"``:

* ``{"type": "run", "event": "start", "schema_version": 1, "provenance": {...}}`` when a sweep starts
  (and again when it is resumed): package versions, machine, command, start time
  (:func:`provenance`);
* ``{"type": "episode", ...}``: one :class:`EpisodeRecord` per finished episode, appended and flushed as
  it arrives, so an interrupted sweep loses nothing it finished;
* ``{"type": "run", "event": "end", "end_time": ..., "duration_s": ...}`` when the sweep ends.

:func:`load_records` reads the episodes back (a truncated last line, from an interrupted write, is
skipped). Non-finite numbers are written as ``null``.
"""

from __future__ import annotations

import json
import math
import os
import platform
import socket
import sys
import time
from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import Any, Iterable, Sequence

import torch

__all__ = [
    "OUTCOMES",
    "SCHEMA_VERSION",
    "EpisodeRecord",
    "RecordLog",
    "json_safe",
    "load_records",
    "provenance",
    "latest",
    "rounded",
]

SCHEMA_VERSION = 1
"""Version of the episode record schema (bumped when a field changes meaning)."""

OUTCOMES = ("success", "collision", "deadlock", "timeout", "failure", "error")
"""An episode's outcome, exclusive and checked in this order of precedence (see :class:`EpisodeRecord`)."""


def json_safe(obj: Any) -> Any:
    """``obj`` with non-finite floats replaced by ``None`` (strict JSON), tuples as lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def rounded(t: torch.Tensor, digits: int = 6) -> list:
    """Nested lists of ``t`` rounded to ``digits`` significant digits (keeps the JSON lines small)."""
    if t.dim() <= 1:
        return [float(f"{v:.{digits}g}") for v in t.reshape(-1).tolist()]
    return [rounded(r, digits) for r in t]


@dataclass
class EpisodeRecord:
    """One closed-loop episode: what ran, how it ended, and the numbers behind the tables.

    An episode is a scene, a controller configuration, a disturbance and a seed. The seed seeds the
    controller's generator (for a batch of environments: the batch's first episode's seed seeds the
    batch's one generator, see ``executor``) and, through :func:`~torch_mppi_cbf.sim.plant.plant_seed`, the
    plant's disturbance, so the plant's noise of an episode does not depend on the batch it ran in.

    Attributes:
        key: identifies the setup (scene, controller configuration, disturbance); with ``seed`` and
            ``max_steps`` the episode.
        scene: ``{"name", "params", "key"}`` of the :class:`~torch_mppi_cbf.experiments.grid.Scene`.
        config: the :class:`~torch_mppi_cbf.experiments.grid.ControllerConfig` (``controller, samples,
            horizon, form, options, key``).
        disturbance: standard deviation of the plant's disturbance, a number (every control channel) or one
            per channel, as the episode declared it.
        seed: the episode seed.
        max_steps: the step limit.
        params: the controller's gains (``alpha``, ``c``, ``lambda_``, ...) as built.
        rules: the :class:`~torch_mppi_cbf.experiments.episodes.Rules` (stops and the deadlock window).
        executor: how it ran: ``batch_size`` (1: its own controller, the single-robot episode), and for a
            batch ``batch_index`` (the environment's index), ``controller_seed`` and ``batch_seeds``. The
            controller's sampling noise of a batched episode differs from its ``batch_size = 1`` run.
        outcome: one of :data:`OUTCOMES`: ``error`` (the episode raised), ``failure`` (a non-finite action
            or state stopped it), ``collision`` (some executed state has ``min_j h_j < 0``, the start
            included), ``success`` (reached the goal without collision), ``deadlock`` (not reached; the
            distance to the goal decreased by less than ``rules.stall_progress`` over the last
            ``rules.stall_window`` steps), ``timeout`` (anything else: the step limit came first).
        reached, collided, deadlocked, timed_out: the flags (``collided`` and ``reached`` may both hold;
            the outcome is then ``collision``).
        steps: executed control steps.
        min_barrier: ``min_t min_j h_j(x_t, t)`` over the executed states (``h = ||p - o||^2 - r^2`` for
            circles; :meth:`~torch_mppi_cbf.sim.scenarios.Scenario.min_barrier`).
        min_clearance: ``min_t`` of the signed distance to the nearest obstacle at the state's time, the least
            distance to an obstacle surface (m; negative inside; :meth:`~torch_mppi_cbf.sim.scenarios.Scenario.clearance`).
        safe_fraction: mean over steps of the fraction of sample rollouts that stayed safe.
        ess: mean effective sample size; ``solver_ms``: mean time per control call inside the
            safe-distribution layer (of the whole batch when batched); ``ms_per_step``: mean wall-clock time
            of a control call (of the whole batch when batched: not one robot's latency then).
        total_cost: sum of the running cost eq. ``sim_cost_function``.
        failure: why a failure stopped the episode; ``error``: the exception of an error.
        data: optional payloads: ``states`` and ``step_costs``, ``positions`` (``(S+1, 2)``), to 6
            significant digits (or ``digits``, when the episode asked for another precision), ``samples``
            (``{step: {"states", "costs"}}``), and the ``sample_steps`` / ``last_samples`` / ``trajectory`` /
            ``positions_kept`` / ``digits`` requests behind them.
    """

    key: str
    scene: dict[str, Any]
    config: dict[str, Any]
    disturbance: float | list[float]
    seed: int
    max_steps: int
    params: dict[str, Any]
    rules: dict[str, Any]
    executor: dict[str, Any]
    outcome: str
    reached: bool
    collided: bool
    deadlocked: bool
    timed_out: bool
    steps: int
    min_barrier: float | None = None
    min_clearance: float | None = None
    safe_fraction: float | None = None
    ess: float | None = None
    solver_ms: float | None = None
    ms_per_step: float | None = None
    total_cost: float | None = None
    failure: str | None = None
    error: str | None = None
    data: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome: must be one of {OUTCOMES}, got {self.outcome!r}")

    @property
    def success(self) -> bool:
        """Reached the goal without a collision."""
        return self.outcome == "success"

    @property
    def ident(self) -> tuple[str, int, int]:
        """``(key, seed, max_steps)``: the episode's identity (what ``--resume`` matches)."""
        return (self.key, self.seed, self.max_steps)

    @property
    def batch_size(self) -> int:
        """``executor["batch_size"]``: 1 for a single-robot episode."""
        return int(self.executor.get("batch_size", 1))

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of the record (``"type": "episode"`` first, ``success`` included)."""
        return json_safe({"type": "episode", **asdict(self), "success": self.success})

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EpisodeRecord:
        """Inverse of :meth:`to_dict` (``type`` and ``success`` are derived and dropped).

        Raises:
            ValueError: a missing field or an unknown outcome.
        """
        names = {f.name for f in fields(cls)}
        missing = sorted(f.name for f in fields(cls)
                         if f.name not in data and f.default is MISSING and f.default_factory is MISSING)
        if missing:
            raise ValueError(f"episode record: missing field(s) {missing}")
        return cls(**{k: v for k, v in data.items() if k in names})


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "torch": torch.__version__}
    for name in ("torch_mppi_cbf", "numpy", "cvxpy", "cvxpylayers", "ray"):
        module = sys.modules.get(name)
        version = getattr(module, "__version__", None) if module is not None else None
        if version is not None:
            out[name] = str(version)
    return out


def provenance(command: Sequence[str] | str | None = None) -> dict[str, Any]:
    """Where and with what a sweep runs: package versions, machine, command, start time.

    Args:
        command: the command line (default ``sys.argv``).
    """
    if command is None:
        command = sys.argv
    if not isinstance(command, str):
        command = " ".join(command)
    return {
        "versions": _versions(),
        "machine": {"platform": platform.platform(), "processor": platform.machine(), "cpus": os.cpu_count(),
                    "host": socket.gethostname(), "torch_threads": torch.get_num_threads()},
        "command": command,
        "start_time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


class RecordLog:
    """Appends records to a JSON-lines results file (module docstring).

    Args:
        path: the file.
        resume: keep the file's records (append); otherwise start it afresh.
        command: for the provenance (default ``sys.argv``).

    Use as a context manager: the start line is written on entry, the end line on exit.
    """

    def __init__(self, path: str | os.PathLike[str], *, resume: bool = False, command=None) -> None:
        self.path = os.fspath(path)
        self.resume = resume
        self.provenance = provenance(command)
        self._fh = None
        self._t0 = 0.0

    def __enter__(self) -> RecordLog:
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        self._fh = open(self.path, "a" if self.resume else "w", encoding="utf-8")
        self._t0 = time.perf_counter()
        self._write({"type": "run", "event": "start", "schema_version": SCHEMA_VERSION,
                     "provenance": self.provenance})
        return self

    def _write(self, obj: dict[str, Any]) -> None:
        self._fh.write(json.dumps(json_safe(obj), allow_nan=False) + "\n")
        self._fh.flush()

    def append(self, record: EpisodeRecord) -> None:
        """Write one record (flushed)."""
        self._write(record.to_dict())

    def __exit__(self, *exc) -> None:
        duration = time.perf_counter() - self._t0
        self.provenance["end_time"] = time.strftime("%Y-%m-%d %H:%M:%S")
        self.provenance["duration_s"] = duration
        self._write({"type": "run", "event": "end", "end_time": self.provenance["end_time"],
                     "duration_s": duration, "completed": exc[0] is None})
        self._fh.close()
        self._fh = None


def load_records(path: str | os.PathLike[str]) -> list[EpisodeRecord]:
    """The episode records of a results file, in file order (``[]`` if it does not exist).

    Lines that are not episode records of this schema (run lines, a truncated last line, records of an
    older layout) are skipped.
    """
    if not os.path.exists(path):
        return []
    out = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            try:
                obj = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(obj, dict) and obj.get("type") == "episode":
                try:
                    out.append(EpisodeRecord.from_dict(obj))
                except (TypeError, ValueError):
                    continue
    return out


def latest(records: Iterable[EpisodeRecord]) -> dict[tuple[str, int, int], EpisodeRecord]:
    """The last record of each episode identity (a rerun's record supersedes an older one)."""
    return {r.ident: r for r in records}
