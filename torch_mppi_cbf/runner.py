r"""Closed-loop episodes: build a controller for a :class:`~torch_mppi_cbf.scenarios.Scenario` and run it.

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

import inspect
import math
import time
from typing import Any, Callable, Iterable, Protocol

import torch
from torch import nn

from .loop import EpisodeResult, running_cost
from .plant import plant_seed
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
            rejected by the controller.

    Returns:
        The controller module; ``u = ctrl(x)`` maps ``(n,)`` states to ``(m,)`` actions.

    Raises:
        ValueError: for an unknown ``name``, non-positive ``samples``/``horizon``, or (from the
            controller) any invalid option.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"controller: must be one of {set(CONTROLLERS)}, got {name!r}")
    for arg, value in (("samples", samples), ("horizon", horizon)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{arg}: expected a positive integer, got {value!r}")
    # Imported here so scenarios/plots work (and fail clearly) independently of the controller layer.
    if name == "mppi":
        from .controllers.mppi import MPPI as cls
    elif name == "shield":
        from .controllers.shielded import ShieldedMPPI as cls
    elif name == "mppi-cbf":
        from .controllers.mppi_cbf import MPPICBF as cls
    else:
        from .controllers.filtered import FilteredMPPI as cls
    kwargs: dict[str, Any] = dict(num_samples=samples, horizon=horizon, form=form, backend=backend, seed=seed)
    for key in ("u_min", "u_max"):  # the scenario's actuator limits
        if getattr(scenario, key, None) is not None:
            kwargs[key] = list(getattr(scenario, key))
    if alpha is not None:
        kwargs["alpha"] = alpha
    kwargs.update(options)
    ctrl = cls(scenario.dynamics(), scenario.cost(), scenario.barrier(), **kwargs)
    if device is not None or dtype is not None:
        ctrl = ctrl.to(device=device, dtype=dtype)
    return ctrl


def _scalar(diag: Any, name: str) -> float:
    """A scalar diagnostic ``diag.name`` as float, NaN when absent."""
    value = getattr(diag, name, None)
    if value is None:
        return math.nan
    return float(torch.as_tensor(value).detach().float().mean())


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

    Each step: stop if ``||p_t - p_d|| <= goal_tolerance``; else ``u_t = controller(x_t)`` and
    ``x_{t+1} = plant(x_t, u_t)`` (default: the scenario's :meth:`~torch_mppi_cbf.scenarios.Scenario.plant`,
    the Euler(-Maruyama) step of eq. ``dynamics`` in float64 with the scenario's ``disturbance``, its
    generator seeded with :func:`~torch_mppi_cbf.plant.plant_seed` of ``seed``, independent of the
    controller's). The loop also stops at ``max_steps`` or at a non-finite action or
    state (recorded as :attr:`EpisodeResult.failure`, ``reached = False``). A collision does not stop
    the episode; it is recorded.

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
            :class:`~torch_mppi_cbf.plant.Plant` of its own).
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
    if plant is None:
        plant = scenario.plant(None if seed is None else plant_seed(seed))
    reset = getattr(controller, "reset", None)
    if seed is not None:
        torch.manual_seed(seed)  # for controllers that draw from the global generator
    if reset is not None:
        # The contract's reset(seed) reseeds the controller's own generator.
        if seed is not None and "seed" in inspect.signature(reset).parameters:
            reset(seed=seed)
        else:
            reset()

    goal = scenario.goal_tensor()
    x = scenario.start_tensor()
    states, actions = [x], []
    safe, ess, solver_ms, step_ms = [], [], [], []
    samples: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    failure: str | None = None

    def at_goal(state: torch.Tensor) -> bool:
        return bool(torch.linalg.vector_norm(state[:2] - goal) <= scenario.goal_tolerance)

    reached = at_goal(x)
    while not reached and len(actions) < max_steps:
        t = len(actions)
        tic = time.perf_counter()
        with torch.no_grad():  # evaluation: no graph through alpha and c across the episode
            u = controller(x)
        if isinstance(u, torch.Tensor) and u.is_cuda:
            torch.cuda.synchronize(u.device)  # time the work, not the kernel launch
        ms = 1e3 * (time.perf_counter() - tic)
        u = torch.as_tensor(u).detach().to("cpu", torch.float64).reshape(-1)
        if not torch.isfinite(u).all():
            failure = f"non-finite action {u.tolist()} at step {t}"
            break
        x_next = plant(x, u).detach().to("cpu", torch.float64)
        if not torch.isfinite(x_next).all():
            failure = f"non-finite state {x_next.tolist()} at step {t + 1}"
            break
        diag = getattr(controller, "last", None)
        safe.append(_scalar(diag, "safe_fraction"))
        ess.append(_scalar(diag, "ess"))
        solver_ms.append(_scalar(diag, "solver_ms"))
        step_ms.append(ms)
        if t in record_at and diag is not None:
            samples[t] = (diag.states.detach().to("cpu").clone(), diag.costs.detach().to("cpu").clone())
        if writer is not None:
            cost = float(running_cost(scenario, x, u))
            h = float(scenario.min_barrier(x[:2], t * scenario.dt))
            for tag, value in (
                ("cost", cost),
                ("min_barrier", h),
                ("safe_sample_fraction", safe[-1]),
                ("ess", ess[-1]),
                ("ms_per_step", ms),
                ("solver_ms", solver_ms[-1]),
            ):
                if math.isfinite(value):
                    writer.add_scalar(tag, value, t)
        actions.append(u)
        states.append(x_next)
        x = x_next
        reached = at_goal(x)
        if on_step is not None:
            on_step(len(actions))

    state_t = torch.stack(states)
    action_t = torch.stack(actions) if actions else torch.zeros(0, scenario.dynamics().control_dim, dtype=torch.float64)
    times = torch.arange(len(states), dtype=torch.float64) * scenario.dt
    min_h = scenario.min_barrier(state_t[:, :2], times)
    clearance = scenario.clearance(state_t[:, :2], times)
    step_ms_t = torch.tensor(step_ms, dtype=torch.float64)
    return EpisodeResult(
        states=state_t,
        actions=action_t,
        step_costs=running_cost(scenario, state_t[:-1], action_t),
        min_barrier=min_h,
        safe_fraction=torch.tensor(safe, dtype=torch.float64),
        ess=torch.tensor(ess, dtype=torch.float64),
        solver_ms=torch.tensor(solver_ms, dtype=torch.float64),
        step_ms=step_ms_t,
        ms_per_step=float(step_ms_t.mean()) if step_ms else math.nan,
        reached=reached and failure is None,
        collided=bool((clearance < 0).any()),
        steps=len(actions),
        failure=failure,
        samples=samples,
        clearance=clearance,
    )
