r"""Gradient-based tuning through the closed loop: a differentiable rollout of ``E`` scenes at once, its loss
terms, a batched evaluation and a learned class-K gain.

The pieces a user puts in their own training loop::

    scenes = SceneBatch.from_scenarios([cluttered_field(s) for s in range(8)])
    ctrl = scenes.controller(num_samples=30, alpha=0.5)             # MPPICBF with one row set per scene
    opt = torch.optim.Adam([ctrl.log_alpha, ctrl.log_c], lr=0.2)
    for it in range(60):
        r = rollout(ctrl, scenes, steps=10, seed=it)                 # differentiable closed loop
        loss = r.loss(cost=1e-3, safety=0.1, progress=1.0) + 0.01 * mean_gain(ctrl, r)
        opt.zero_grad(); loss.backward(); opt.step()

:func:`fit` is that loop over whole episodes, window by window (``scripts/tune.py`` uses it).

**The closed loop** (:class:`ClosedLoop`, :func:`rollout`): the package's closed loop
(:class:`~torch_mppi_cbf.sim.loop.Loop`) with gradients on and the loss terms as its observer. ``E``
environments (:class:`~torch_mppi_cbf.sim.loop.SceneBatch`: one scene each, every obstacle kind, their own
starts, goals and disturbances) are controlled by one controller built for the batch (per-environment
barrier and goals ``(E, 2)``). Each control step ``t``

.. math::

    u_t = \pi_\theta(x_t),\qquad
    x_{t+1} = \begin{cases} \mathrm{step}(x_t, \mathrm{sat}(u_t) + w_t) & \text{environment active} \\
                            x_t & \text{finished (at the goal) or out of steps} \end{cases},
    \qquad w_t \sim \mathcal N(0, \operatorname{diag}\sigma_e^2),

where ``pi_theta`` is the controller (``theta``: ``log_alpha``, ``log_c``, or a learned gain's weights),
``sat`` the clamp to the scenes' actuator limits (none by default) and ``w`` the executed plant's
disturbance (:class:`~torch_mppi_cbf.sim.plant.Plant`, one generator per environment; zero for a
deterministic scene). Seeds follow the loop's one rule: a batch run with ``seed`` runs the episode seeds
``seed, seed + 1, ...`` (environment ``e``'s plant seeded with ``plant_seed(seed + e)``, as a batch of
consecutive episodes of the experiment engine) and the controller's generator is seeded with ``seed``.
The gradient of a loss with respect to
``theta`` flows through the reparameterised samples ``delta u = mu + P eps``, the safe-distribution layer
(``mu``, ``P`` as functions of ``alpha``, ``c``), the importance weights ``w_k(S)``, the executed actions and
the dynamics ``x_{t+1}(x_t, u_t)`` (the plant's noise carries no gradient).

**Truncation.** By default (``bptt="truncated"``) the controller's nominal sequence is detached between
control steps: ``u_t`` depends on ``theta`` through step ``t``'s sampling and update and through the
executed states, but not through the nominals the previous steps handed over. ``bptt="full"`` keeps the
nominal attached too (the total derivative of the closed loop, what finite differences measure). A run
starts from detached states and a detached nominal, so a second rollout and a second ``backward()`` never
reach a freed graph.

**Loss terms** (:class:`Rollout`, each ``(E,)``, finished environments contribute nothing after they
finish): with ``a_{e,t}`` the activity mask (environment ``e`` neither at the goal nor out of steps before
step ``t``), ``S`` the number of steps, ``p`` the position, ``g_e`` the goal,

* running cost (the controllers' own, eq. ``sim_cost_function``, at the state each action leads to):
  ``cost_e = (1/S) sum_t a_{e,t} q(x_{e,t+1}, u_{e,t})``;
* safety, a smooth barrier penalty of scale ``s`` (:data:`SAFETY_SCALE`):
  ``safety_e = (1/S) sum_t a_{e,t} sum_j softplus(-h_j(x_{e,t+1}) / s)``; padding rows (``h = PAD_VALUE``)
  add nothing;
* progress, the share of the achievable progress toward the goal the rollout did not make:
  ``progress_e = relu(1 - (d_{e,0} - d_{e,S}) / min(d_{e,0} - tol_e, v_des S dt))``, ``d_{e,t} = ||p_{e,t} - g_e||``;
  zero for a robot that covers the distance a straight run at ``v_des`` would (or reaches the goal),
  one for a stalled robot: it punishes stalling, which the running cost alone barely does over a short
  window.

:meth:`Rollout.loss` combines them (mean over the environments of the weighted sum).

**Evaluation** (:func:`evaluate`): full episodes of a batch of scenes without gradient, to the goal or
each scene's step limit, with the outcome flags of the benchmarks: reached, collided (some executed state
with ``min_j h_j < 0``, computed by :meth:`~torch_mppi_cbf.sim.scenarios.Scenario.min_barrier`, independent
of the controller, each state at its time), deadlocked (the one deadlock test,
:meth:`~torch_mppi_cbf.sim.loop.Rules.deadlocked`: not reached, at least ``deadlock_window`` steps, and the
distance to the goal decreased by less than ``deadlock_progress`` metres over the last
``deadlock_window`` steps), timed out (the rest of the unreached).

**A learned class-K gain** (:class:`ClassKNet`): ``alpha(h) = k(h, x) h`` with a small network ``k > 0``.

Measured behaviour of these losses on cluttered fields (``docs/tuning.md``): beyond a few units of
``alpha`` the loss is flat (the CBF rows are inactive along most of a trajectory), so a price on the gain
(:func:`mean_gain`) is what keeps an optimizer from drifting to large gains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .controllers.base import SamplingController
from .sim.loop import Loop, Rules, SceneBatch, Step

__all__ = [
    "BPTT",
    "SAFETY_SCALE",
    "ClassKNet",
    "ClosedLoop",
    "Evaluation",
    "Rollout",
    "SceneBatch",
    "evaluate",
    "fit",
    "mean_gain",
    "rollout",
]

BPTT = ("truncated", "full")
SAFETY_SCALE = 0.05
"""Default scale ``s`` of the safety term ``softplus(-h / s)`` (``h`` in m^2: ``h = d^2 - r^2``)."""
DEADLOCK_WINDOW = Rules().stall_window
DEADLOCK_PROGRESS = Rules().stall_progress
"""The defaults of the one deadlock test (:class:`~torch_mppi_cbf.sim.loop.Rules`): less than 0.25 m closer to
the goal over the last 40 steps (2 s at dt = 0.05)."""


# ------------------------------------------------------------------------------------------ rollout
@dataclass(frozen=True, eq=False)
class Rollout:
    """``S`` control steps of ``E`` environments (module docstring for the loss terms).

    Attributes:
        states: ``(E, S+1, n)`` executed states (the window's start included).
        actions: ``(E, S, m)`` the controller's actions (the plant adds its disturbance to them).
        h: ``(E, S+1, J)`` barrier rows at the executed states (padding rows :data:`~torch_mppi_cbf.cbf.barriers.PAD_VALUE`).
        active: ``(E, S)`` bool, environment not finished (goal or step limit) before step ``t``.
        reached: ``(E,)`` bool, at the goal at the end.
        cost, safety, progress: ``(E,)`` the loss terms.
    """

    states: torch.Tensor
    actions: torch.Tensor
    h: torch.Tensor
    active: torch.Tensor
    reached: torch.Tensor
    cost: torch.Tensor
    safety: torch.Tensor
    progress: torch.Tensor

    @property
    def steps(self) -> torch.Tensor:
        """``(E,)`` number of active steps."""
        return self.active.sum(-1)

    @property
    def collided(self) -> torch.Tensor:
        """``(E,)`` bool, some executed state has ``min_j h_j < 0``."""
        return (self.h.detach().amin(-1) < 0).any(-1)

    def loss(self, cost: float = 1.0, safety: float = 1.0, progress: float = 1.0) -> torch.Tensor:
        """``()`` mean over environments of ``cost * cost_e + safety * safety_e + progress * progress_e``."""
        return (cost * self.cost + safety * self.safety + progress * self.progress).mean()


class _Window:
    """Observer: the states (with their graph), actions and activity of the control steps of one window."""

    def __init__(self, x: torch.Tensor) -> None:
        self.xs, self.us, self.active = [x], [], []

    def on_step(self, loop: Loop, step: Step) -> None:
        self.xs.append(step.x_next)
        self.us.append(step.u)
        self.active.append(step.active)


class ClosedLoop(Loop):
    """A batch of episodes, advanced window by window (truncated backpropagation through an episode).

    The package's closed loop (:class:`~torch_mppi_cbf.sim.loop.Loop`) with gradients on, its states in the
    controller's dtype and on its device. Constructing it applies the seeding rule (the controller's and the
    global generator reset with ``seed``, one plant generator per environment from its episode seed).
    :meth:`run` advances every environment ``steps`` control steps and returns the window's
    :class:`Rollout`; call it under ``torch.no_grad()`` to advance without a graph (for instance to reach
    the later parts of an episode before a differentiable window).

    Args:
        controller: a :class:`~torch_mppi_cbf.controllers.base.SamplingController` for the batch (e.g.
            :meth:`SceneBatch.controller`), whose barrier and cost hold the scenes.
        scenes: the :class:`~torch_mppi_cbf.sim.loop.SceneBatch`.
        seed: the controller's generator seed for this batch of episodes (it draws every environment's
            samples, so an environment's noise depends on the whole batch's seed).
        seeds: the ``E`` environments' episode seeds (their plants are seeded with
            :func:`~torch_mppi_cbf.sim.plant.plant_seed` of them); default ``seed + e`` (for ``E = 1`` the plant
            :func:`~torch_mppi_cbf.sim.runner.run_episode` builds for ``seed``).
        safety_scale: ``s`` of the safety term.

    Raises:
        ValueError: a controller that is not a ``SamplingController`` or whose batch, state or dynamics
            do not match the scenes; wrong ``seeds``; a non-positive ``safety_scale``.
    """

    def __init__(
        self,
        controller: SamplingController,
        scenes: SceneBatch,
        *,
        seed: int,
        seeds: Sequence[int] | None = None,
        safety_scale: float = SAFETY_SCALE,
    ) -> None:
        if not isinstance(controller, SamplingController):
            raise ValueError(f"controller: expected a SamplingController, got {type(controller).__name__}")
        if not isinstance(scenes, SceneBatch):
            raise ValueError(f"scenes: expected a SceneBatch, got {type(scenes).__name__}")
        E = scenes.num_envs
        if controller.num_envs not in (None, E):
            raise ValueError(f"controller: built for num_envs={controller.num_envs}, the scenes have E = {E}")
        if controller.barrier.batch_shape not in ((), (E,)):
            raise ValueError(
                f"controller: its barrier has environment batch {controller.barrier.batch_shape}, the scenes E = {E}"
            )
        if controller.state_dim != scenes.start.shape[-1] or abs(controller.dynamics.dt - scenes.dt) > 1e-12:
            raise ValueError(
                f"controller: expected state dimension {scenes.start.shape[-1]} and dt = {scenes.dt}, got "
                f"{controller.state_dim} and {controller.dynamics.dt}"
            )
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ValueError(f"seed: expected an int, got {seed!r}")
        seeds = [seed + e for e in range(E)] if seeds is None else list(seeds)
        if len(seeds) != E or any(isinstance(s, bool) or not isinstance(s, int) for s in seeds):
            raise ValueError(f"seeds: expected {E} ints, got {seeds!r}")
        if not (isinstance(safety_scale, (int, float)) and math.isfinite(safety_scale) and safety_scale > 0):
            raise ValueError(f"safety_scale: expected a finite float > 0, got {safety_scale!r}")
        ref = controller.noise_sigma
        super().__init__(controller, scenes, seeds=seeds, controller_seed=seed, dtype=ref.dtype, device=ref.device,
                         grad=True)
        self.safety_scale = float(safety_scale)
        self.dynamics = self.plant.dynamics
        self.barrier = scenes.barrier().to(ref.device, ref.dtype)

    def finished(self) -> torch.Tensor:
        """``(E,)`` bool: the environment's episode ended (at the goal, out of steps, or failed)."""
        return self.done.clone()

    def run(self, steps: int, *, bptt: str = "truncated") -> Rollout:
        """Advance ``steps`` control steps (module docstring); returns the window's :class:`Rollout`.

        Raises:
            ValueError: ``steps`` not a positive int, or an unknown ``bptt``.
        """
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps: expected a positive int, got {steps!r}")
        if bptt not in BPTT:
            raise ValueError(f"bptt: must be one of {sorted(BPTT)}, got {bptt!r}")
        ctrl = self.controller
        ctrl.detach_()  # the previous window's graph ends here
        self.x = self.x.detach()
        window = _Window(self.x)
        keep = ctrl.detach_nominal
        ctrl.detach_nominal = bptt == "truncated"
        try:
            self.advance(steps, observers=[window])
        finally:
            ctrl.detach_nominal = keep
        if bptt == "full":
            ctrl.detach_()
        states, actions, active = torch.stack(window.xs, 1), torch.stack(window.us, 1), torch.stack(window.active, 1)
        return self._losses(states, actions, active)

    def _losses(self, states: torch.Tensor, actions: torch.Tensor, active: torch.Tensor) -> Rollout:
        S = actions.shape[1]
        a = active.to(states.dtype)
        times = (self.t - S + torch.arange(S + 1, device=states.device, dtype=states.dtype)) * self.scenes.dt
        h = self.barrier(states, times.expand(states.shape[:-1]))  # (E, S+1, J), each state at its time
        nxt = states[:, 1:]
        q = self.controller.cost(nxt, actions, self.dynamics)  # (E, S): q(x_{t+1}, u_t)
        cost = (a * q).sum(-1) / S
        safety = (a * F.softplus(-h[:, 1:] / self.safety_scale).sum(-1)).sum(-1) / S
        d = self.distance(states)
        reach = torch.clamp(torch.minimum(d[:, 0] - self.tol, torch.full_like(self.tol, self.scenes.v_des * S * self.scenes.dt)),
                            min=1e-6)  # fmt: skip
        progress = torch.where(active[:, 0], F.relu(1.0 - (d[:, 0] - d[:, -1]) / reach), 0.0)
        reached = d[:, -1].detach() <= self.tol
        return Rollout(states, actions, h, active, reached, cost, safety, progress)


def rollout(
    controller: SamplingController,
    scenes: SceneBatch,
    steps: int,
    *,
    seed: int,
    bptt: str = "truncated",
    seeds: Sequence[int] | None = None,
    safety_scale: float = SAFETY_SCALE,
) -> Rollout:
    """``steps`` differentiable control steps of every scene from its start (:class:`ClosedLoop`).

    Example:
        >>> from torch_mppi_cbf.sim.scenarios import Scenario
        >>> scenes = SceneBatch.from_scenarios([Scenario.builtin("single"), Scenario.builtin("narrow")])
        >>> ctrl = scenes.controller(num_samples=8, horizon=5, alpha=0.5)
        >>> r = rollout(ctrl, scenes, steps=3, seed=0)
        >>> r.states.shape, r.loss().requires_grad
        (torch.Size([2, 4, 3]), True)
        >>> r.loss().backward(); bool(ctrl.log_alpha.grad != 0)
        True
    """
    loop = ClosedLoop(controller, scenes, seed=seed, seeds=seeds, safety_scale=safety_scale)
    return loop.run(steps, bptt=bptt)


def mean_gain(controller: SamplingController, r: Rollout, h_near: float = 1.0) -> torch.Tensor:
    r"""``()`` the mean class-K gain the rollout used: ``alpha`` for a scalar gain; for a learned gain
    ``k(h, x)`` the mean of ``k_j(h(x_t), x_t)`` over the active steps' executed states and the rows with
    ``h_j < h_near`` (the obstacles near enough to matter; padding rows never are).

    As a loss term (``w * mean_gain``, :func:`fit`'s ``gain_penalty``) it prefers the smallest gain that
    does not cost progress. Beyond a few units the CBF rows are inactive along most of a trajectory, so the
    rollout's loss is flat in ``alpha`` (its gradient vanishes) and an optimizer without a price on the
    gain drifts to gains that pass obstacles grazing and stall in front of clusters. The price is linear
    in the gain: its pull on ``log alpha``, ``w alpha``, is negligible at small gains (where the
    progress term's gradient must win) and grows in the flat region.
    """
    if controller.alpha_net is None:
        return controller.alpha
    x, h = r.states[:, :-1], r.h[:, :-1]
    near = (h.detach() < h_near) & r.active[..., None]
    k = controller.alpha_net(h, x)
    return torch.where(near, k, 0.0).sum() / near.sum().clamp(min=1)


def fit(
    controller: SamplingController,
    scenes: SceneBatch,
    optimizer: torch.optim.Optimizer,
    *,
    iterations: int,
    window: int = 20,
    episode_steps: int | None = None,
    min_active: float = 0.25,
    weights: dict[str, float] | None = None,
    seed: int = 0,
    bptt: str = "truncated",
    scheduler=None,
    bounds: dict | None = None,
    max_grad_norm: float | None = None,
    gain_penalty: float = 0.0,
    callback=None,
) -> list[dict[str, float]]:
    """A training loop: truncated backpropagation through episodes of the whole batch, window by window.

    Each iteration advances the current batch of episodes (:class:`ClosedLoop`) by ``window`` control
    steps, takes the loss ``Rollout.loss(**weights)`` of that window and one ``optimizer`` step. A new
    batch of episodes (the scenes' starts, the next seed ``seed, seed + 1, ...``) begins when fewer than
    ``min_active`` of the environments are still running or after ``episode_steps`` steps (a window
    of a few stragglers gives a gradient of a few scenes, and Adam keeps moving along its momentum on
    the near-zero gradients of an almost finished batch). Windows after the first start where the
    previous one ended (with the parameters updated since), so the whole episode, the slow approach
    to a cluster and the stall in front of it included, is trained on without a gradient-free burn-in.
    The loss of a window is ``Rollout.loss(**weights) + gain_penalty * mean_gain(controller, rollout)``.

    Args:
        controller: built for ``scenes`` (its parameters are what ``optimizer`` updates).
        scenes: the training :class:`SceneBatch`.
        optimizer: over the parameters to learn (e.g. ``[ctrl.log_alpha, ctrl.log_c]``).
        iterations: optimizer steps.
        window: control steps per iteration.
        episode_steps: length of an episode batch (default the scenes' largest ``max_steps``).
        min_active: share of running environments below which a new episode batch begins.
        weights: keyword arguments of :meth:`Rollout.loss` (default all 1).
        seed: the first episode batch's seed.
        bptt: ``"truncated"`` or ``"full"`` (within a window).
        scheduler: a learning-rate scheduler of ``optimizer``, stepped after every optimizer step.
        bounds: ``{parameter: (low, high)}`` (``None`` for no bound on a side): the parameter is clamped
            into the interval after every optimizer step (projected gradient), e.g. ``{ctrl.log_c:
            (math.log(c_min), None)}``.
        max_grad_norm: clip the gradient of the optimizer's parameters to this norm before each step
            (``torch.nn.utils.clip_grad_norm_``). The closed loop's gradient is heavy-tailed: a window
            whose trajectories pass near a switching point (a row becoming active, an obstacle passed on
            the other side) can give a gradient a hundred times the typical one, which would dominate
            Adam's moments for many steps.
        gain_penalty: weight of :func:`mean_gain` in the loss.
        callback: called with each iteration's record (e.g. to log it).

    Returns:
        One record per iteration: ``iteration``, ``episode``, ``step`` (the window's first control step),
        ``loss``, ``cost``, ``safety``, ``progress``, ``active`` (share of active environment-steps),
        ``grad_norm`` (of every parameter the optimizer holds, before clipping).

    Raises:
        ValueError: non-positive ``iterations``, ``window``, ``episode_steps`` or ``max_grad_norm``;
            ``min_active`` outside ``(0, 1]``.
    """
    if not (isinstance(min_active, (int, float)) and 0 < min_active <= 1):
        raise ValueError(f"min_active: expected a share in (0, 1], got {min_active!r}")
    if max_grad_norm is not None and not (isinstance(max_grad_norm, (int, float)) and max_grad_norm > 0):
        raise ValueError(f"max_grad_norm: expected a float > 0 or None, got {max_grad_norm!r}")
    for name, v in (("iterations", iterations), ("window", window), ("episode_steps", episode_steps)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ValueError(f"{name}: expected a positive int, got {v!r}")
    episode_steps = int(scenes.max_steps.max()) if episode_steps is None else episode_steps
    params = [p for group in optimizer.param_groups for p in group["params"]]
    weights = dict(weights or {})
    episode, loop, records = 0, None, []
    for it in range(iterations):
        if loop is None or loop.t >= episode_steps or float((~loop.finished()).double().mean()) < min_active:
            loop = ClosedLoop(controller, scenes, seed=seed + episode)
            episode += 1
        start = loop.t
        r = loop.run(window, bptt=bptt)
        loss = r.loss(**weights)
        if gain_penalty:
            loss = loss + gain_penalty * mean_gain(controller, r)
        optimizer.zero_grad()
        loss.backward()
        grads = [p.grad.detach().reshape(-1) for p in params if p.grad is not None]
        grad_norm = float(torch.linalg.vector_norm(torch.cat(grads))) if grads else 0.0
        if max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        with torch.no_grad():
            for p, (lo, hi) in (bounds or {}).items():
                p.clamp_(min=lo, max=hi)
        record = {
            "iteration": it, "episode": episode - 1, "step": start, "loss": float(loss.detach()),
            "cost": float(r.cost.detach().mean()), "safety": float(r.safety.detach().mean()),
            "progress": float(r.progress.detach().mean()),
            "active": float(r.active.double().mean()), "grad_norm": grad_norm,
        }  # fmt: skip
        records.append(record)
        if callback is not None:
            callback(record)
    return records


# ------------------------------------------------------------------------------------------ evaluation
@dataclass(frozen=True, eq=False)
class Evaluation:
    """Outcomes of full episodes of a batch (module docstring for the definitions).

    Attributes:
        reached, collided, deadlocked, timed_out: ``(E,)`` bool.
        steps: ``(E,)`` int64 control steps executed (to the goal or the limit).
        min_barrier: ``(E,)`` least ``min_j h_j`` over each episode's executed states.
        states: ``(E, S+1, n)`` executed states (frozen after an environment finished).
    """

    reached: torch.Tensor
    collided: torch.Tensor
    deadlocked: torch.Tensor
    timed_out: torch.Tensor
    steps: torch.Tensor
    min_barrier: torch.Tensor
    states: torch.Tensor

    @property
    def success(self) -> torch.Tensor:
        """``(E,)`` reached without collision."""
        return self.reached & ~self.collided

    def summary(self) -> dict[str, float | int]:
        """Rates over the batch and the median steps of the successful episodes (NaN if none)."""
        rate = lambda b: float(b.double().mean())  # noqa: E731
        ok = self.steps[self.success]
        return {
            "episodes": int(self.reached.numel()),
            "success_rate": rate(self.success),
            "collision_rate": rate(self.collided),
            "deadlock_rate": rate(self.deadlocked),
            "timeout_rate": rate(self.timed_out),
            "median_steps": float(ok.double().median()) if ok.numel() else math.nan,
        }


@torch.no_grad()
def evaluate(
    controller: SamplingController,
    scenes: SceneBatch,
    *,
    seed: int,
    seeds: Sequence[int] | None = None,
    deadlock_window: int = DEADLOCK_WINDOW,
    deadlock_progress: float = DEADLOCK_PROGRESS,
    chunk: int = 10,
) -> Evaluation:
    """Full episodes of every scene (to the goal or its ``max_steps``), without gradient.

    Args:
        controller, scenes, seed, seeds: as :class:`ClosedLoop`.
        deadlock_window: ``W`` steps of the deadlock test (:class:`~torch_mppi_cbf.sim.loop.Rules`' ``stall_window``).
        deadlock_progress: ``X`` metres (``stall_progress``): an unreached episode of at least ``W`` steps is
            deadlocked if its distance to the goal decreased by less than ``X`` over its last ``W`` steps.
        chunk: steps advanced between checks whether every environment finished.

    Returns:
        The :class:`Evaluation`.

    Raises:
        ValueError: as :class:`ClosedLoop`, or a non-positive ``deadlock_window`` / negative
            ``deadlock_progress``.
    """
    if isinstance(deadlock_window, bool) or not isinstance(deadlock_window, int) or deadlock_window < 1:
        raise ValueError(f"deadlock_window: expected a positive int, got {deadlock_window!r}")
    if not (isinstance(deadlock_progress, (int, float)) and math.isfinite(deadlock_progress) and deadlock_progress >= 0):
        raise ValueError(f"deadlock_progress: expected a finite float >= 0, got {deadlock_progress!r}")
    rules = Rules(stall_window=deadlock_window, stall_progress=float(deadlock_progress))
    loop = ClosedLoop(controller, scenes, seed=seed, seeds=seeds)
    states = [loop.x[:, None]]
    while not bool(loop.finished().all()):
        states.append(loop.run(chunk).states[:, 1:])
    xs = torch.cat(states, 1).to("cpu", torch.float64)
    steps = loop.steps.cpu()
    E = scenes.num_envs
    times = torch.arange(xs.shape[1], dtype=torch.float64) * scenes.dt
    min_h = torch.stack([scenes.scenarios[e].min_barrier(xs[e, : int(steps[e]) + 1, :2], times[: int(steps[e]) + 1]).amin()
                         for e in range(E)])  # fmt: skip
    d = torch.linalg.vector_norm(xs[..., :2] - scenes.goal[:, None], dim=-1)  # (E, S+1)
    reached = d[torch.arange(E), steps] <= scenes.goal_tolerance
    failed = torch.tensor([f is not None for f in loop.failures])
    deadlocked = rules.deadlocked(d, steps, reached) & ~failed
    return Evaluation(reached, min_h < 0, deadlocked, ~reached & ~deadlocked, steps, min_h, xs)


# ------------------------------------------------------------------------------------------ learned gain
class ClassKNet(nn.Module):
    r"""A learned class-K gain ``k(h, x) > 0`` per barrier row: ``alpha(h) = k(h, x) h``.

    .. math::

        k(h, x)_j = \kappa\,\frac{\operatorname{softplus}(\mathrm{MLP}(\phi_j))}{\ln 2}, \qquad
        \kappa = e^{\log\kappa},

    with row features ``phi_j`` computed from ``h`` alone (``sq(v) = v / (1 + |v|)``, and ``h`` of a padding
    row ignored because it is huge):

    1. ``sq(h_j / h_s)``: the row's own barrier value (near or far from its obstacle);
    2. ``sq(min_k h_k / h_s)``: the nearest obstacle's value (shared by the rows);
    3. ``sq((h_j - min_k h_k) / h_s)``: how far the row is from being the nearest;
    4. ``log(1 + sum_k exp(-max(h_k, 0) / h_s))``: a soft count of the obstacles within about ``h_s``.

    ``x`` is accepted (the controllers call ``k(h, x)``) but not used: positions, headings and goals differ
    between scenes, and a gain meant for unseen scenes should depend on what the barrier says about the
    surroundings, not on where they are. ``k`` is positive and bounded on bounded features, so
    ``alpha(h) = k h`` is an admissible class-K term in the comparison sense used by the CBF condition
    (``-k h >= -k_max h`` for ``h >= 0``). The last layer starts at zero, so ``k = kappa = init_gain``
    everywhere at the start (the scalar gain it is compared with).

    Args:
        hidden: width of the two hidden layers.
        init_gain: ``kappa`` at the start.
        h_scale: ``h_s`` (m^2).

    Example:
        >>> k = ClassKNet(init_gain=2.0)
        >>> k(torch.tensor([[0.1, 1.0, 1e6]]), torch.zeros(1, 3))
        tensor([[2., 2., 2.]], grad_fn=<DivBackward0>)
    """

    def __init__(self, hidden: int = 16, init_gain: float = 1.0, h_scale: float = 0.5) -> None:
        super().__init__()
        if isinstance(hidden, bool) or not isinstance(hidden, int) or hidden < 1:
            raise ValueError(f"hidden: expected a positive int, got {hidden!r}")
        for name, v in (("init_gain", init_gain), ("h_scale", h_scale)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a finite float > 0, got {v!r}")
        self.h_scale = float(h_scale)
        self.log_scale = nn.Parameter(torch.tensor(math.log(init_gain)))
        self.net = nn.Sequential(nn.Linear(4, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 1))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def features(self, h: torch.Tensor) -> torch.Tensor:
        """``(..., J) -> (..., J, 4)`` the row features ``phi`` (class docstring)."""
        sq = lambda v: v / (1.0 + v.abs())  # noqa: E731
        z = h / self.h_scale
        zmin = z.amin(-1, keepdim=True)
        count = torch.log1p(torch.exp(-F.relu(z)).sum(-1, keepdim=True))
        return torch.stack(torch.broadcast_tensors(sq(z), sq(zmin), sq(z - zmin), count), -1)

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``k(h, x)``: ``h (..., J)``, ``x (..., n)`` -> ``(..., J)`` positive gains."""
        phi = self.features(h.to(self.log_scale.dtype))
        return self.log_scale.exp() * F.softplus(self.net(phi).squeeze(-1)) / math.log(2.0)
