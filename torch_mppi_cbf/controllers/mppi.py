r"""MPPI, paper Sec. IV-A: Gaussian perturbations of the nominal sequence, indicator-penalised cost."""

from __future__ import annotations

import torch

from .base import SamplingController

__all__ = ["MPPI"]


class MPPI(SamplingController):
    r"""Model predictive path integral control (paper Sec. IV-A, eq. ``discrete_update_law``).

    Each call samples ``delta u = L eps`` with ``L L^T = noise_sigma`` for ``K`` copies of the nominal
    ``U (T, m)``, rolls out ``x_{t+1} = step(x_t, v_t)`` with ``v_t = clamp(U_t + delta u_t, u_min, u_max)``,
    scores

    .. math::  S_k = \sum_{t=0}^{T-1} q(x_{t+1}, v_t) + 10^4\,\mathbf 1[\min_j h_j(x_{t+1}) < 0]

    (eq. ``sim_cost_function`` plus the paper's indicator penalty; ``collision_penalty`` sets the
    weight) and updates ``U`` by the weighted perturbations ``v - U`` (with action limits the clamped
    ones, as pytorch_mppi does, so the update stays within the limits). The barrier enters only the
    penalty.

    All options are those of :class:`~torch_mppi_cbf.controllers.base.SamplingController`; ``alpha``,
    ``c``, ``form``, ``backend`` and ``condition`` are accepted (uniform construction) but unused.

    Example:
        >>> from torch_mppi_cbf.dynamics import Unicycle; from torch_mppi_cbf.barriers import CircleObstacles; from torch_mppi_cbf.costs import GoalCost
        >>> ctrl = MPPI(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]),
        ...             num_samples=64, seed=0)
        >>> ctrl(torch.zeros(3)).shape
        torch.Size([2])
    """

    _uses_cbf = False  # the barrier enters only the penalty: no relative-degree requirement

    def _rollout(self, x, U, eps, t):
        E, K, T, m = eps.shape
        du = eps @ self.noise_scale.mT  # (E, K, T, m), covariance L L^T
        v = self.clamp(U.unsqueeze(1) + du)
        if self.has_limits:
            du = v - U.unsqueeze(1)
        xt = x.unsqueeze(1).expand(E, K, x.shape[-1])
        states = [xt]
        for k in range(T):
            xt = self.dynamics.step(xt, v[:, :, k])
            states.append(xt)
        states = torch.stack(states, 2)
        S = self._running_cost(states, v, t)
        zero = x.new_zeros(())
        status = torch.zeros((), dtype=torch.int64, device=x.device).expand(E, K, T)
        return states, du, S, status, zero.expand(E, K, T, self.num_constraints)
