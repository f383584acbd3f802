"""Figures of the paper's Sec. V: executed trajectories, cost over time, sample rollouts coloured by cost.

* :func:`plot_trajectories`: Figs. ``single_CBF_traj`` / ``single_MPPI_traj`` / ``multi_traj``: one line
  per episode, obstacles to scale (equal aspect), start and goal marked, collisions marked.
* :func:`plot_costs`: Figs. ``cost_single`` / ``cost_multi``: running cost eq. ``sim_cost_function``
  against time for several runs.
* :func:`plot_samples`: Fig. ``single_plot``: the ``K`` sample rollouts of one control call coloured by
  their cost (red high, blue low).
* :func:`plot_animation`: one episode as an animated GIF (the robot and the moving obstacles over time).

:func:`draw_scenario` draws every obstacle kind: circles, boxes and ellipses to scale, walls as their
unsafe half-plane (clipped to the axes), moving obstacles at several times (faded) up to the last one
with the track of their centre.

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
from matplotlib.patches import Circle, Ellipse, Patch, Polygon  # noqa: E402

from ..sim.runner import EpisodeResult  # noqa: E402
from ..sim.scenarios import HEADED, Box, Obstacle, Scenario, Wall  # noqa: E402
from ..sim.scenarios import Circle as CircleObstacle  # noqa: E402
from ..sim.scenarios import Ellipse as EllipseObstacle  # noqa: E402

__all__ = ["draw_scenario", "obstacle_patch", "plot_trajectories", "plot_costs", "plot_samples", "plot_animation"]

OBSTACLE_STYLE = dict(facecolor="0.2", edgecolor="black", zorder=2)
WALL_STYLE = dict(facecolor="0.55", edgecolor="black", hatch="//", zorder=1)
WALL_REACH = 1e3
"""Half-width (m) of the rectangle that stands for a wall's unsafe half-plane (the axes clip it)."""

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


def _center(o: Obstacle, t: float) -> tuple[float, float]:
    (x, y), v = o.center, o.velocity or (0.0, 0.0)
    return x + v[0] * t, y + v[1] * t


def _box_corners(o: Box, t: float) -> np.ndarray:
    c, s = np.cos(o.angle), np.sin(o.angle)
    w, h = 0.5 * np.asarray(o.size)
    local = np.array([[-w, -h], [w, -h], [w, h], [-w, h]])
    return np.asarray(_center(o, t)) + local @ np.array([[c, s], [-s, c]])


def _extent(o: Obstacle) -> float:
    """Radius of a circle around the obstacle's centre that contains it (0 for walls)."""
    if isinstance(o, CircleObstacle):
        return o.radius
    if isinstance(o, Box):
        return 0.5 * float(np.hypot(*o.size))
    return max(o.axes) if isinstance(o, EllipseObstacle) else 0.0


def _wall_polygon(o: Wall) -> np.ndarray:
    """The unsafe side as a rectangle of half-width :data:`WALL_REACH` along the wall."""
    n = np.asarray(o.normal) / np.linalg.norm(o.normal)
    tangent, q = np.array([-n[1], n[0]]), np.asarray(o.point)
    a, b = q - WALL_REACH * tangent, q + WALL_REACH * tangent
    return np.array([a, b, b - WALL_REACH * n, a - WALL_REACH * n])


def obstacle_patch(o: Obstacle, t: float = 0.0, **style) -> Patch:
    """A matplotlib patch of obstacle ``o`` at time ``t`` (walls: their unsafe side, :data:`WALL_REACH` wide)."""
    if isinstance(o, CircleObstacle):
        return Circle(_center(o, t), o.radius, **style)
    if isinstance(o, Box):
        return Polygon(_box_corners(o, t), closed=True, **style)
    if isinstance(o, EllipseObstacle):
        return Ellipse(_center(o, t), 2 * o.axes[0], 2 * o.axes[1], angle=np.degrees(o.angle), **style)
    if isinstance(o, Wall):
        return Polygon(_wall_polygon(o), closed=True, **style)
    raise ValueError(f"obstacle: expected a Circle, Wall, Box or Ellipse record, got {type(o).__name__}")


def _set_center(patch: Patch, o: Obstacle, t: float) -> None:
    """Move ``patch`` (from :func:`obstacle_patch`) to the obstacle's position at time ``t``."""
    if isinstance(patch, Polygon):
        patch.set_xy(_box_corners(o, t))
    else:
        patch.set_center(_center(o, t))


def draw_scenario(ax: Axes, scenario: Scenario, times: Sequence[float] = (0.0,)) -> None:
    """Obstacles (dark, to scale; walls hatched), the goal (blue disc of radius ``goal_tolerance``), the start.

    Moving obstacles are drawn at each of ``times`` (s), fading towards the earlier ones, the last one
    solid, with the dashed track of their centre from the first time to the last (not at all for empty
    ``times``). Walls are their
    unsafe half-plane, clipped to the axes (they do not enlarge the data limits; the foot of the start
    and the goal on each wall's line does, so the wall shows). Sets equal aspect.
    """
    times = [float(t) for t in times]
    ends = np.array([scenario.start[:2], scenario.goal], dtype=float)
    for o in scenario.obstacle_records():
        if isinstance(o, Wall):
            ax.add_artist(obstacle_patch(o, **WALL_STYLE))  # add_artist: no autoscale to the 1 km patch
            n = np.asarray(o.normal) / np.linalg.norm(o.normal)
            ax.update_datalim(ends - ((ends - np.asarray(o.point)) @ n)[:, None] * n)
        elif o.velocity is None:
            ax.add_patch(obstacle_patch(o, **OBSTACLE_STYLE))
        elif times:
            for i, t in enumerate(times):
                fade = 1.0 if i == len(times) - 1 else 0.15 + 0.45 * i / max(len(times) - 1, 1)
                ax.add_patch(obstacle_patch(o, t, **{**OBSTACLE_STYLE, "facecolor": "tab:red", "alpha": fade}))
            track = np.array([_center(o, times[0]), _center(o, times[-1])])
            ax.plot(track[:, 0], track[:, 1], linestyle="--", color="tab:red", linewidth=1.0, zorder=2)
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
    obstacle_times: Sequence[float] | None = None,
    ax: Axes | None = None,
) -> Figure:
    """Executed trajectories over the scenario, one line per episode.

    Args:
        scenario: obstacles, start and goal to draw.
        results: episodes, or ``(S+1, n)`` state tensors (position in the first two entries).
        path: where to save (PNG by extension), or ``None``.
        title: axes title.
        labels: one legend label per result (default: ``"run i"``).
        obstacle_times: times (s) at which to draw the moving obstacles (:func:`draw_scenario`); default
            six times from the start to the end of the longest episode.
        ax: draw here instead of a new figure.

    Returns:
        The figure. The first colliding state of an episode (``min_j h_j(x_t, t) < 0``, state ``t`` at
        time ``t dt``) is marked with a red cross; an episode that failed (non-finite action) ends with a
        black square.

    Raises:
        ValueError: if ``labels`` does not match ``results`` in length.
    """
    if labels is not None and len(labels) != len(results):
        raise ValueError(f"labels: expected {len(results)} labels (one per result), got {len(labels)}")
    fig, ax = _axes(ax)
    if obstacle_times is None:
        steps = max((len(res.states if isinstance(res, EpisodeResult) else res) - 1 for res in results), default=0)
        obstacle_times = np.linspace(0.0, steps * scenario.dt, 6)
    draw_scenario(ax, scenario, obstacle_times)
    collision_labelled = False
    for i, res in enumerate(results):
        states = res.states if isinstance(res, EpisodeResult) else res
        xy = _numpy(states)[:, :2]
        (line,) = ax.plot(xy[:, 0], xy[:, 1], linewidth=1.5, label=labels[i] if labels else f"run {i}", zorder=3)
        h = _numpy(scenario.min_barrier(torch.as_tensor(xy), torch.arange(len(xy), dtype=torch.float64) * scenario.dt))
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
        results: episodes (their :attr:`~torch_mppi_cbf.sim.runner.EpisodeResult.step_costs`) or ``(S,)``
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
    time: float = 0.0,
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
        time: the call's time (s): moving obstacles are drawn there and at the horizon's end.
        ax: draw here instead of a new figure.

    Raises:
        ValueError: if ``states`` is not ``(K, T+1, n)`` with ``n >= 2`` or ``costs`` not ``(K,)``.
    """
    if states.ndim != 3 or states.shape[-1] < 2:
        raise ValueError(f"states: expected shape (K, T+1, n) with n >= 2, got {tuple(states.shape)}")
    if costs.shape != states.shape[:1]:
        raise ValueError(f"costs: expected shape ({states.shape[0]},) (one per sample), got {tuple(costs.shape)}")
    fig, ax = _axes(ax, (5.5, 5.0))
    draw_scenario(ax, scenario, (time + (states.shape[1] - 1) * scenario.dt, time))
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


def plot_animation(
    scenario: Scenario,
    result: EpisodeResult | torch.Tensor,
    path: PathLike,
    title: str = "",
    *,
    stride: int = 1,
    fps: float | None = None,
    dpi: int = 72,
) -> str:
    """One episode as an animated GIF (matplotlib's ``PillowWriter``): frame ``k`` shows the executed path
    up to state ``k``, the robot there (with its heading, ``x[2]``, for the scenario's models that have one,
    :data:`~torch_mppi_cbf.sim.scenarios.HEADED`) and every moving obstacle
    at time ``k dt``; the whole path is drawn faintly, and the static obstacles as in :func:`draw_scenario`.
    The view is the scene at ``t = 0`` and the path, grown by twice the size of the largest moving obstacle.

    Args:
        scenario: obstacles, start, goal and ``dt``.
        result: the episode, or its ``(S+1, n)`` states.
        path: the ``.gif`` file to write.
        title: axes title (the frame's time is appended).
        stride: draw every ``stride``-th state (the last state is always drawn).
        fps: frames per second (default real time, ``1 / (stride dt)``, at most 25).
        dpi: resolution of the frames.

    Returns:
        The path written.

    Raises:
        ValueError: ``path`` not ending in ``.gif``, ``stride`` not a positive integer, ``fps <= 0``, or
            states that are not ``(S+1, n)`` with ``n >= 2``.
    """
    from matplotlib.animation import PillowWriter

    path = os.fspath(path)
    if not path.lower().endswith(".gif"):
        raise ValueError(f"path: expected a .gif file, got {path!r}")
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride: expected a positive integer, got {stride!r}")
    if fps is not None and not fps > 0:
        raise ValueError(f"fps: expected a number > 0, got {fps!r}")
    states = _numpy(result.states if isinstance(result, EpisodeResult) else result)
    if states.ndim != 2 or states.shape[1] < 2:
        raise ValueError(f"states: expected shape (S+1, n) with n >= 2, got {tuple(states.shape)}")
    frames = list(range(0, len(states), stride))
    if frames[-1] != len(states) - 1:
        frames.append(len(states) - 1)
    dt = scenario.dt
    fig, ax = _axes(None)
    draw_scenario(ax, scenario, ())  # moving obstacles are drawn per frame below
    moving = [o for o in scenario.obstacle_records() if o.velocity is not None]
    patches = [ax.add_patch(obstacle_patch(o, 0.0, **{**OBSTACLE_STYLE, "facecolor": "tab:red"})) for o in moving]
    ax.plot(states[:, 0], states[:, 1], color="tab:orange", linewidth=0.8, alpha=0.3, zorder=3)
    # the frame: the scene at t = 0 and the executed path, grown by twice the largest moving obstacle
    # (so that one passing near the path shows); moving obstacles may leave it
    ax.autoscale_view()
    grow = 2.0 * max((_extent(o) for o in moving), default=0.0)
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    ax.set_xlim(x0 - grow, x1 + grow)
    ax.set_ylim(y0 - grow, y1 + grow)
    ax.set_aspect("equal", adjustable="box")  # fixed limits: the axes box, not the limits, keeps the aspect
    ax.set_autoscale_on(False)
    for o in moving:
        track = np.array([_center(o, 0.0), _center(o, (len(states) - 1) * dt)])
        ax.plot(track[:, 0], track[:, 1], linestyle="--", color="tab:red", linewidth=1.0, zorder=2)
    (trail,) = ax.plot([], [], color="tab:orange", linewidth=1.5, zorder=3)
    (robot,) = ax.plot([], [], marker="o", color="tab:orange", markeredgecolor="black", linestyle="none", zorder=5)
    headed = scenario.model[0] in HEADED and states.shape[1] >= 3
    heading = ax.quiver([states[0, 0]], [states[0, 1]], [1.0], [0.0], color="black", angles="xy", scale_units="xy",
                        scale=2.0, width=0.006, zorder=6, visible=headed)  # 0.5 m long
    ax.legend(fontsize="small", loc="best")

    def draw(k: int):
        for patch, o in zip(patches, moving):
            _set_center(patch, o, k * dt)
        trail.set_data(states[: k + 1, 0], states[: k + 1, 1])
        robot.set_data(states[k : k + 1, 0], states[k : k + 1, 1])
        heading.set_offsets(states[k : k + 1, :2])
        if headed:
            heading.set_UVC(np.cos(states[k, 2]), np.sin(states[k, 2]))
        ax.set_title(f"{title}{', ' if title else ''}t = {k * dt:.2f} s")

    writer = PillowWriter(fps=fps if fps is not None else min(25.0, 1.0 / (stride * dt)))
    try:
        with writer.saving(fig, path, dpi):
            for k in frames:  # one draw per frame (FuncAnimation would draw twice)
                draw(k)
                writer.grab_frame()
    finally:
        plt.close(fig)
    return path
