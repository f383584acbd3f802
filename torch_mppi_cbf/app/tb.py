"""TensorBoard logging of episodes: one run directory per configuration and seed.

:func:`episode_writer` opens ``<root>/<seed>`` (the CLI uses ``root = OUT/tb``). Pass the writer to
:func:`~torch_mppi_cbf.sim.runner.run_episode`, which writes the per-step scalars ``cost`` (eq.
``sim_cost_function``), ``min_barrier`` (``min_j h_j(x_t, t dt)``, moving obstacles at the state's time),
``safe_sample_fraction``, ``ess``, ``ms_per_step`` (wall clock) and ``solver_ms`` (solver time, when the
controller reports it) against the control step; then :func:`log_episode` adds the episode summary under
``episode/``.

Experiment code only: the controllers never import this module.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

from torch.utils.tensorboard import SummaryWriter

from ..sim.runner import EpisodeResult

__all__ = ["episode_writer", "log_episode"]


def episode_writer(root: str | os.PathLike[str], seed: int, config: dict[str, Any] | None = None) -> SummaryWriter:
    """A ``SummaryWriter`` for the run ``<root>/<seed>``; ``config`` is stored as JSON text.

    Args:
        root: directory holding one run per seed of one configuration.
        seed: the episode's seed (the run directory's name).
        config: the configuration (written once as the text ``config``), or ``None``.

    Returns:
        The writer; close it after the episode.
    """
    writer = SummaryWriter(log_dir=os.path.join(os.fspath(root), str(seed)))
    if config is not None:
        writer.add_text("config", "```\n" + json.dumps(config, indent=2, default=str) + "\n```", 0)
    return writer


def log_episode(writer: SummaryWriter, result: EpisodeResult) -> None:
    """Write the episode summary: ``episode/{reached,collided,steps,total_cost,min_barrier,min_clearance,...}``.

    Scalars that are NaN (e.g. no step executed, or no safe fraction reported) are left out.
    """
    summary = {
        "episode/reached": float(result.reached),
        "episode/collided": float(result.collided),
        "episode/steps": float(result.steps),
        "episode/total_cost": result.total_cost,
        "episode/min_barrier": result.min_barrier_overall,
        "episode/min_clearance": result.min_clearance,
        "episode/safe_sample_fraction": result.mean_safe_fraction,
        "episode/ms_per_step": result.ms_per_step,
    }
    for tag, value in summary.items():
        if math.isfinite(value):
            writer.add_scalar(tag, value, 0)
    if result.failure is not None:
        writer.add_text("episode/failure", result.failure, 0)
    writer.flush()
