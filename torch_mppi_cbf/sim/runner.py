r"""Closed-loop episodes: build a controller for a :class:`~torch_mppi_cbf.sim.scenarios.Scenario` and run it.

:func:`build_controller` maps a name (``"mppi"``, ``"shield"``, ``"mppi-cbf"``, ``"filtered"``) to the controller
of the paper's Sec. IV-A, IV-B or IV-C, or to MPPI over CBF-filtered rollouts, with the scenario's dynamics,
cost and barrier. :func:`run_episode`
applies it in closed loop to the simulated unicycle (Euler step of eq. ``dynamics``) and returns an
:class:`EpisodeResult` with the executed trajectory and the per-step diagnostics the experiments of
Sec. V report (running cost eq. ``sim_cost_function``, barrier margin, safe-sample fraction, ESS,
computation time).

This module is experiment code: the controllers never import it.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Iterable, Protocol

import torch
from torch import nn

from .loop import EpisodeLog, EpisodeResult, Loop, SceneBatch, Step, per_env, running_cost
from .scenarios import Scenario

__all__ = [
    "CONTROLLERS",
    "EpisodeResult",
    "ScalarWriter",
    "build_controller",
    "run_episode",
    "running_cost",
]

CONTROLLERS = ("mppi", "shield", "mppi-cbf", "filtered")
"""Controller names: MPPI (Sec. IV-A), shielded MPPI (Sec. IV-B), MPPI-CBF (Sec. IV-C, Algorithm 1), MPPI over
CBF-filtered rollouts (Guaranteed-Safe MPPI style)."""

class ScalarWriter(Protocol):
    """What :func:`run_episode` needs from a writer: ``torch.utils.tensorboard.SummaryWriter`` fits."""

    def add_scalar(self, tag: str, scalar_value: float, global_step: int) -> Any: ...


def build_controller(
    name: str,
    scenario: Scenario,
    *,
    samples: int,
    horizon: int,
    form: str = "gaussian",
    backend: str = "native",
    alpha: float | None = None,
    seed: int | None = 0,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
    **options: Any,
) -> nn.Module:
    """The controller ``name`` for ``scenario``, with ``K = samples`` rollouts of ``T = horizon`` steps.

    Args:
        name: ``"mppi"`` (:class:`~torch_mppi_cbf.controllers.mppi.MPPI`, Sec. IV-A), ``"shield"``
            (:class:`~torch_mppi_cbf.controllers.shielded.ShieldedMPPI`, Sec. IV-B, eq. ``simple_QP``) or
            ``"mppi-cbf"`` (:class:`~torch_mppi_cbf.controllers.mppi_cbf.MPPICBF`, Algorithm 1) or ``"filtered"``
            (:class:`~torch_mppi_cbf.controllers.filtered.FilteredMPPI`, per-sample CBF-filtered rollouts).
        scenario: provides the dynamics (its model, the unicycle by default), cost (``GoalCost``), barrier
            and action limits (``u_min``/``u_max``, when it has them).
        samples: number of samples ``K`` (positive).
        horizon: horizon ``T`` (positive).
        form: chance-constraint form of the safe-distribution program (``"gaussian"`` or ``"paper"``).
        backend: safe-distribution / QP solver backend (``"native"`` or ``"cvxpylayers"``).
        alpha: CBF class-K gain; ``None`` keeps the controller's default.
        seed: seed of the controller's sampling generator (``None``: nondeterministic).
        device, dtype: move the controller there (``None``: leave the default).
        **options: further keyword arguments of the controller (e.g. ``lambda_``); unknown ones are
            rejected by the controller. Without ``condition``: what the model's relative degree needs
            (:func:`~torch_mppi_cbf.cbf.conditions.condition_for`: ``"hocbf"`` for relative degree two, else
            ``"continuous"``). The scenario's ``controller`` options are not read here (the CLI's ``run``
            passes them).

    Returns:
        The controller module; ``u = ctrl(x)`` maps ``(n,)`` states to ``(m,)`` actions.

    Raises:
        ValueError: for an unknown ``name``, non-positive ``samples``/``horizon``, or (from the
            controller) any invalid option.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"controller: must be one of {sorted(CONTROLLERS)}, got {name!r}")
    for arg, value in (("samples", samples), ("horizon", horizon)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{arg}: expected a positive integer, got {value!r}")
    # Imported here so scenarios/plots work (and fail clearly) independently of the controller layer.
    if name == "mppi":
        from ..controllers.mppi import MPPI as cls
    elif name == "shield":
        from ..controllers.shielded import ShieldedMPPI as cls
    elif name == "mppi-cbf":
        from ..controllers.mppi_cbf import MPPICBF as cls
    else:
        from ..controllers.filtered import FilteredMPPI as cls
    kwargs: dict[str, Any] = dict(num_samples=samples, horizon=horizon, form=form, backend=backend, seed=seed)
    for key in ("u_min", "u_max"):  # the scenario's actuator limits
        if getattr(scenario, key, None) is not None:
            kwargs[key] = list(getattr(scenario, key))
    if alpha is not None:
        kwargs["alpha"] = alpha
    kwargs.update(options)
    if "condition" not in kwargs:  # what the model's relative degree needs
        from ..cbf.conditions import condition_for

        kwargs["condition"] = condition_for(scenario.dynamics())[0]
    ctrl = cls(scenario.dynamics(), scenario.cost(), scenario.barrier(), **kwargs)
    if device is not None or dtype is not None:
        ctrl = ctrl.to(device=device, dtype=dtype)
    return ctrl


class _Writer:
    """Observer: the per-step TensorBoard scalars of :func:`run_episode` (``global_step = t``)."""

    def __init__(self, writer: ScalarWriter, scenario: Scenario) -> None:
        self.writer, self.scenario = writer, scenario

    def on_step(self, loop: Loop, step: Step) -> None:
        if not bool(step.moved[0]):
            return
        x, u, t = step.x[0].to("cpu", torch.float64), step.u[0].to("cpu", torch.float64), step.k
        scalars = {name: float(per_env(step.diag, name, step, 1, False)[0])
                   for name in ("safe_fraction", "ess", "solver_ms")}
        for tag, value in (
            ("cost", float(running_cost(self.scenario, x, u))),
            ("min_barrier", float(self.scenario.min_barrier(x[:2], t * self.scenario.dt))),
            ("safe_sample_fraction", scalars["safe_fraction"]),
            ("ess", scalars["ess"]),
            ("ms_per_step", step.ms),
            ("solver_ms", scalars["solver_ms"]),
        ):
            if math.isfinite(value):
                self.writer.add_scalar(tag, value, t)


class _Progress:
    """Observer: ``on_step(executed steps)`` after each executed step."""

    def __init__(self, fn: Callable[[int], Any]) -> None:
        self.fn = fn

    def on_step(self, loop: Loop, step: Step) -> None:
        if bool(step.moved[0]):
            self.fn(int(loop.steps[0]))


def run_episode(
    controller: Callable[[torch.Tensor], torch.Tensor],
    scenario: Scenario,
    *,
    max_steps: int | None = None,
    writer: ScalarWriter | None = None,
    record_samples_at: Iterable[int] = (),
    seed: int | None = None,
    plant: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    on_step: Callable[[int], Any] | None = None,
) -> EpisodeResult:
    r"""Run ``controller`` in closed loop on ``scenario`` from its start state.

    The package's closed loop (:class:`~torch_mppi_cbf.sim.loop.Loop`) with one environment and an unbatched
    controller. Each step: stop if ``||p_t - p_d|| <= goal_tolerance``; else ``u_t = controller(x_t)`` and
    ``x_{t+1} = plant(x_t, u_t)`` (default: the scenario's plant, the Euler(-Maruyama) step of eq.
    ``dynamics`` in float64 with the scenario's ``disturbance`` and actuator limits,
    :meth:`~torch_mppi_cbf.sim.plant.Plant.step`, its generator seeded with
    :func:`~torch_mppi_cbf.sim.plant.plant_seed` of ``seed``, independent of the controller's). The loop also
    stops at ``max_steps`` or at a non-finite action or state (recorded as :attr:`EpisodeResult.failure`,
    ``reached = False``). A collision does not stop the episode; it is recorded.

    Time: state ``x_t`` is at time ``t dt`` (the start at 0). The controller is called as ``controller(x_t)``
    and keeps its own clock (the package's controllers start it at 0 on ``reset`` and advance it by
    ``dt`` per call, so it matches); the bookkeeping (``min_barrier``, ``clearance``, ``collided``, the
    writer's ``min_barrier``) evaluates moving obstacles at each state's time.

    Args:
        controller: ``(n,) -> (m,)``; ``controller.reset()`` is called first if it exists, and
            ``controller.last`` (contract diagnostics: ``states``, ``costs``, ``ess``,
            ``safe_fraction``, optionally ``solver_ms``) is read after each call if present.
        scenario: start, goal, obstacles, tolerance and default ``max_steps``.
        max_steps: step limit (``None``: ``scenario.max_steps``).
        writer: if given, per-step scalars ``cost``, ``min_barrier``, ``safe_sample_fraction``, ``ess``,
            ``ms_per_step`` (and ``solver_ms`` when reported) are written with ``global_step = t``.
        record_samples_at: control steps ``t`` whose sample rollouts to keep (Fig. ``single_plot``:
            ``t = 0.35 s / dt = 7``).
        seed: if given, reseed the global ``torch`` generator and call ``controller.reset(seed=seed)``
            (the contract's reseed of the controller's own generator) instead of ``controller.reset()``;
            it also seeds the default plant's disturbance (``None``: drawn from the OS).
        plant: ``(x (n,), u (m,)) -> x'`` overriding the simulated system (e.g. model mismatch, or a
            :class:`~torch_mppi_cbf.sim.plant.Plant` of its own).
        on_step: called with the number of executed steps after each step (progress bars).

    Returns:
        The :class:`EpisodeResult`.

    Raises:
        ValueError: for a non-positive ``max_steps`` or a negative ``record_samples_at`` entry.
    """
    if max_steps is None:
        max_steps = scenario.max_steps
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps: expected a positive integer, got {max_steps!r}")
    record_at = {int(t) for t in record_samples_at}
    if any(t < 0 for t in record_at):
        raise ValueError(f"record_samples_at: expected step indices >= 0, got {sorted(record_at)}")
    loop = Loop(controller, SceneBatch([scenario]), seeds=[seed], limits=[max_steps], plant=plant, batched=False,
                timed=True)
    log = EpisodeLog(loop, record_at)
    observers = [log] + ([_Writer(writer, scenario)] if writer is not None else [])
    loop.advance(observers=observers + ([_Progress(on_step)] if on_step is not None else []))
    return log.result(loop, 0)
