"""What a control step did: :class:`Diagnostics`, the record each controller keeps as ``ctrl.last``."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..cbf.barriers import Barrier, obstacle_version
from ..solver.safe_distribution import Status

INFEASIBLE = Status.INFEASIBLE.value

__all__ = ["Diagnostics", "COLLAPSED_RATIO"]

COLLAPSED_RATIO = 0.1
"""A channel whose sampled spread is below this share of the nominal's counts as collapsed (:attr:`Diagnostics.collapsed`)."""


@dataclass(frozen=True, eq=False)
class Diagnostics:
    """What the last control step did. Holds references to tensors the step computed anyway; the
    derived quantities (``ess``, ``safe_fraction``, ``max_slack``) are computed only when read.

    Shapes are given for a batch of ``E`` environments; for a single state ``(n,)`` the leading ``E``
    is dropped.

    Attributes:
        states: ``(E, K, T+1, n)`` sample trajectories including the start state.
        perturbations: ``(E, K, T, m)`` sampled ``delta u`` (applied control = nominal + perturbation).
        costs: ``(E, K)`` rollout costs ``S``.
        weights: ``(E, K)`` normalised weights of eq. ``discrete_update_law``.
        status: ``(E, K, T)`` int64 :class:`~torch_mppi_cbf.Status` of each safe-distribution solve
            (zeros for controllers that solve none).
        slack: ``(E, K, T, J)`` slack of each solve (zeros for controllers that solve none); ``J`` counts
            the barrier rows and then the action-limit rows.
        nominal: ``(E, T, m)`` the updated sequence before the shift; ``nominal[..., 0, :]`` is the
            unfiltered action.
        action: ``(E, m)`` the returned action.
        fallback: ``(E,)`` bool, the update was non-finite and the previous nominal was used.
        filter_slack: ``(E, J)`` violation of the action filter's constraints (``None`` without a filter).
        filter_status: ``(E,)`` int64 status of the action filter (``None`` without a filter).
        time: ``(E,)`` time of the call (horizon step ``k`` is at ``time + k dt``).
        dt: the dynamics' time step.
        noise_scale: ``(m, m)`` the nominal sampling scale ``P0`` (what :attr:`spread_ratio` compares with).
        barrier_version: :func:`~torch_mppi_cbf.cbf.barriers.obstacle_version` of the barrier at the step:
            :attr:`safe_fraction` evaluates the barrier when read, so it refuses to once the obstacles were
            updated in place since (read it before the next ``barrier.update``).

    **When the safety holds the robot.** :attr:`spread_ratio` is each control channel's spread of the
    first horizon step's samples relative to the nominal's, and :attr:`collapsed` flags the channels whose
    spread fell below :data:`COLLAPSED_RATIO` of it: a controller that samples no spread on a channel cannot
    find a way around along it (the paper's objective collapses the speed channel where a row binds at the
    nominal; ``objective="floor"``, the default, keeps ``spread_floor`` of it unless the floor does not fit
    between the rows, ``objective="explore"`` all of it). :attr:`binding` is the share of the first step's programs
    that needed slack (rows that could not hold, e.g. the robot already inside the safety margin).
    ``docs/controllers.md`` says what to change.
    """

    states: torch.Tensor
    perturbations: torch.Tensor
    costs: torch.Tensor
    weights: torch.Tensor
    status: torch.Tensor
    slack: torch.Tensor
    nominal: torch.Tensor
    action: torch.Tensor
    fallback: torch.Tensor
    filter_slack: torch.Tensor | None = None
    filter_status: torch.Tensor | None = None
    barrier: Barrier | None = field(default=None, repr=False)
    time: torch.Tensor | None = None
    dt: float = 0.0
    noise_scale: torch.Tensor | None = field(default=None, repr=False)
    barrier_version: int = 0

    @property
    def spread_ratio(self) -> torch.Tensor:
        """``(E, m)`` standard deviation over the samples of the first horizon step's perturbations, per
        control channel, divided by the nominal's ``sqrt(diag(P0 P0^T))`` (1: the full spread; 0: collapsed;
        below 1 also where the limits clamp the samples)."""
        du = self.perturbations[..., 0, :].detach()  # (E, K, m)
        nominal = torch.linalg.vector_norm(self.noise_scale.detach(), dim=-1)  # sqrt(diag(P0 P0^T))
        return du.std(-2) / nominal

    @property
    def collapsed(self) -> torch.Tensor:
        """``(E, m)`` bool: the channel's :attr:`spread_ratio` is below :data:`COLLAPSED_RATIO`."""
        return self.spread_ratio < COLLAPSED_RATIO

    @property
    def binding(self) -> torch.Tensor:
        """``(E,)`` share of the first horizon step's programs whose rows needed slack (status INFEASIBLE:
        slack beyond the feasibility tolerance)."""
        return (self.status[..., 0] == INFEASIBLE).to(self.slack.dtype).mean(-1)

    @property
    def ess(self) -> torch.Tensor:
        """``(E,)`` effective sample size ``1 / sum_k w_k^2``."""
        return 1.0 / (self.weights.detach() ** 2).sum(-1)

    @property
    def safe_fraction(self) -> torch.Tensor:
        """``(E,)`` fraction of samples whose predicted states (steps ``1..T``) all have ``min_j h_j >= 0``
        (each at its predicted time), with the obstacles of the step.

        Raises:
            RuntimeError: the barrier's obstacles were updated in place after the step (read this before).
        """
        if obstacle_version(self.barrier) != self.barrier_version:
            raise RuntimeError(
                "safe_fraction: the barrier's obstacles were updated after this step (barrier.update); read "
                "ctrl.last.safe_fraction before updating them"
            )
        states = self.states[..., 1:, :].detach()  # (E, K, T, n)
        t = None
        if self.barrier.time_varying and self.time is not None:
            T = states.shape[-2]
            steps = torch.arange(1, T + 1, dtype=states.dtype, device=states.device) * self.dt
            t = self.time.to(states.dtype)[..., None, None] + steps  # (E, 1, T)
        h = self.barrier(states, t)  # (E, K, T, J)
        return (h.amin(-1).amin(-1) >= 0).to(h.dtype).mean(-1)

    @property
    def max_slack(self) -> torch.Tensor:
        """``()`` largest slack of any solve in the step (the action filter's included)."""
        s = self.slack.detach().amax() if self.slack.numel() else self.slack.new_zeros(())
        if self.filter_slack is not None and self.filter_slack.numel():
            s = torch.maximum(s, self.filter_slack.detach().amax())
        return s

    @property
    def min_slack_violation(self) -> torch.Tensor:
        """Alias of :attr:`max_slack` (the contract's name for logging)."""
        return self.max_slack

