"""Figures of the paper's Sec. V: executed trajectories, cost over time, sample rollouts coloured by cost.

* :func:`plot_trajectories`: Figs. ``single_CBF_traj`` / ``single_MPPI_traj`` / ``multi_traj``: one line
  per episode, obstacles to scale (equal aspect), start and goal marked, collisions marked.
* :func:`plot_costs`: Figs. ``cost_single`` / ``cost_multi``: running cost eq. ``sim_cost_function``
  against time for several runs.
* :func:`plot_samples`: Fig. ``single_plot``: the ``K`` sample rollouts of one control call coloured by
  their cost (red high, blue low).

Each function draws into ``ax`` (a new figure if ``None``), saves to ``path`` if given and returns the
figure, so scripts can compose panels. Uses the non-interactive Agg backend. Experiment code only: the
controllers never import this module.
"""

from __future__ import annotations

import os
from typing import Sequence

import matplotlib

matplotlib.use("Agg")  # headless: files only, never a window

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.colors import LogNorm, Normalize  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from .runner import EpisodeResult  # noqa: E402
from .scenarios import Scenario  # noqa: E402

__all__ = ["draw_scenario", "plot_trajectories", "plot_costs", "plot_samples"]

PathLike = str | os.PathLike[str]


def _axes(ax: Axes | None, figsize: tuple[float, float] = (5.0, 5.0)) -> tuple[Figure, Axes]:
    if ax is not None:
        return ax.figure, ax
    fig, ax = plt.subplots(figsize=figsize)
    return fig, ax


def _finish(fig: Figure, path: PathLike | None) -> Figure:
    if path is not None:
        fig.savefig(os.fspath(path), dpi=150, bbox_inches="tight")
        plt.close(fig)  # saved figures are not kept open (many seeds / sweeps)
    return fig


def _numpy(x: torch.Tensor | np.ndarray) -> np.ndarray:
    return x.detach().cpu().double().numpy() if isinstance(x, torch.Tensor) else np.asarray(x, dtype=float)


def draw_scenario(ax: Axes, scenario: Scenario) -> None:
    """Obstacles (black discs, to scale), the goal (blue disc of radius ``goal_tolerance``), the start.

    Sets equal aspect so circles look like circles.
    """
    for x, y, r in scenario.obstacles:
        ax.add_patch(Circle((x, y), r, facecolor="0.2", edgecolor="black", zorder=2))
    gx, gy = scenario.goal
    ax.add_patch(Circle((gx, gy), scenario.goal_tolerance, facecolor="tab:blue", alpha=0.5, zorder=2))
    ax.plot([gx], [gy], marker="*", color="tab:blue", markersize=12, linestyle="none", label="goal", zorder=4)
    ax.plot([scenario.start[0]], [scenario.start[1]], marker="o", color="black", linestyle="none",
            label="start", zorder=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x")
    ax.set_ylabel("y")


def plot_trajectories(
    scenario: Scenario,
    results: Sequence[EpisodeResult | torch.Tensor],
    path: PathLike | None = None,
    title: str = "",
    *,
    labels: Sequence[str] | None = None,
    ax: Axes | None = None,
) -> Figure:
    """Executed trajectories over the scenario, one line per episode.

    Args:
        scenario: obstacles, start and goal to draw.
        results: episodes, or ``(S+1, n)`` state tensors (position in the first two entries).
        path: where to save (PNG by extension), or ``None``.
        title: axes title.
        labels: one legend label per result (default: ``"run i"``).
        ax: draw here instead of a new figure.

    Returns:
        The figure. The first colliding state of an episode (``min_j h_j < 0``) is marked with a red
        cross; an episode that failed (non-finite action) ends with a black square.

    Raises:
        ValueError: if ``labels`` does not match ``results`` in length.
    """
    if labels is not None and len(labels) != len(results):
        raise ValueError(f"labels: expected {len(results)} labels (one per result), got {len(labels)}")
    fig, ax = _axes(ax)
    draw_scenario(ax, scenario)
    collision_labelled = False
    for i, res in enumerate(results):
        states = res.states if isinstance(res, EpisodeResult) else res
        xy = _numpy(states)[:, :2]
        (line,) = ax.plot(xy[:, 0], xy[:, 1], linewidth=1.5, label=labels[i] if labels else f"run {i}", zorder=3)
        h = _numpy(scenario.min_barrier(torch.as_tensor(xy)))
        bad = np.flatnonzero(h < 0)
        if bad.size:
            ax.plot(xy[bad[0], 0], xy[bad[0], 1], marker="x", color="red", markersize=10, mew=2,
                    linestyle="none", label=None if collision_labelled else "collision", zorder=5)
            collision_labelled = True
        if isinstance(res, EpisodeResult) and res.failure is not None:
            ax.plot(xy[-1, 0], xy[-1, 1], marker="s", color=line.get_color(), markeredgecolor="black",
                    linestyle="none", zorder=5)
    ax.autoscale_view()
    ax.legend(fontsize="small", loc="best")
    if title:
        ax.set_title(title)
    return _finish(fig, path)


def plot_costs(
    results: Sequence[EpisodeResult | torch.Tensor],
    path: PathLike | None = None,
    title: str = "",
    *,
    labels: Sequence[str] | None = None,
    dt: float | None = None,
    log: bool = False,
    ax: Axes | None = None,
) -> Figure:
    """Running cost eq. ``sim_cost_function`` against time, one line per run (Fig. ``cost_single``).

    Args:
        results: episodes (their :attr:`~torch_mppi_cbf.runner.EpisodeResult.step_costs`) or ``(S,)``
            cost tensors.
        path: where to save, or ``None``.
        title: axes title.
        labels: one legend label per result (default ``"run i"``).
        dt: time step; the x axis is time (s) if given, else the control step.
        log: logarithmic cost axis.
        ax: draw here instead of a new figure.

    Raises:
        ValueError: if ``labels`` does not match ``results`` in length, or ``dt <= 0``.
    """
    if labels is not None and len(labels) != len(results):
        raise ValueError(f"labels: expected {len(results)} labels (one per result), got {len(labels)}")
    if dt is not None and not dt > 0:
        raise ValueError(f"dt: expected a time step > 0, got {dt!r}")
    fig, ax = _axes(ax, (6.0, 4.0))
    for i, res in enumerate(results):
        cost = _numpy(res.step_costs if isinstance(res, EpisodeResult) else res).reshape(-1)
        t = np.arange(cost.size) * (dt if dt is not None else 1.0)
        ax.plot(t, cost, linewidth=1.5, label=labels[i] if labels else f"run {i}")
    ax.set_xlabel("time (s)" if dt is not None else "control step")
    ax.set_ylabel("running cost q")
    if log:
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="best")
    if title:
        ax.set_title(title)
    return _finish(fig, path)


def plot_samples(
    scenario: Scenario,
    states: torch.Tensor,
    costs: torch.Tensor,
    path: PathLike | None = None,
    title: str = "",
    *,
    executed: torch.Tensor | None = None,
    log_color: bool = True,
    ax: Axes | None = None,
) -> Figure:
    """Sample rollouts of one control call coloured by their cost (Fig. ``single_plot``).

    Args:
        scenario: obstacles, start and goal to draw.
        states: ``(K, T+1, n)`` sample trajectories (position in the first two entries).
        costs: ``(K,)`` rollout costs ``S``; red is high, blue is low (``coolwarm``).
        path: where to save, or ``None``.
        title: axes title.
        executed: optional ``(S+1, n)`` executed trajectory to overlay (black).
        log_color: logarithmic colour scale (collision penalties of ``1e4`` dwarf the rest on a linear
            one); falls back to linear when some cost is ``<= 0``.
        ax: draw here instead of a new figure.

    Raises:
        ValueError: if ``states`` is not ``(K, T+1, n)`` with ``n >= 2`` or ``costs`` not ``(K,)``.
    """
    if states.ndim != 3 or states.shape[-1] < 2:
        raise ValueError(f"states: expected shape (K, T+1, n) with n >= 2, got {tuple(states.shape)}")
    if costs.shape != states.shape[:1]:
        raise ValueError(f"costs: expected shape ({states.shape[0]},) (one per sample), got {tuple(costs.shape)}")
    fig, ax = _axes(ax, (5.5, 5.0))
    draw_scenario(ax, scenario)
    xy = _numpy(states)[..., :2]
    c = _numpy(costs)
    finite = np.isfinite(c)
    lo, hi = (c[finite].min(), c[finite].max()) if finite.any() else (0.0, 1.0)
    if hi <= lo:
        hi = lo + 1.0  # constant costs: any colour, but a valid norm
    norm = LogNorm(lo, hi) if log_color and lo > 0 else Normalize(lo, hi)
    lines = LineCollection(list(xy), cmap="coolwarm", norm=norm, linewidths=0.8, alpha=0.8, zorder=3)
    lines.set_array(np.where(finite, c, hi))
    ax.add_collection(lines)
    if executed is not None:
        ex = _numpy(executed)[:, :2]
        ax.plot(ex[:, 0], ex[:, 1], color="black", linewidth=2.0, label="executed", zorder=4)
    fig.colorbar(lines, ax=ax, label="rollout cost S")
    ax.autoscale_view()
    ax.legend(fontsize="small", loc="best")
    if title:
        ax.set_title(title)
    return _finish(fig, path)
