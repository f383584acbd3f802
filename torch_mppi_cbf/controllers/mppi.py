r"""MPPI, paper Sec. IV-A: Gaussian perturbations of the nominal sequence, indicator-penalised cost."""

from __future__ import annotations

import torch

from .base import SamplingController, perturb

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
    _reports = False  # nothing is solved: status and slack are zeros
    _finite_perturbations = True  # noise scale times normal draws (a non-finite scale fails the update's check)
    _step_workspace = 8  # a step's temporaries: the model and the cost only (measured peaks, BENCHMARKS.md)

    def _open_loop_samples(self, U, eps, inv):
        (L,) = inv
        # time-major: each step then reads a contiguous block, not a cache line per sample (F.linear of the
        # transposed view writes its output contiguous: the transposing copy and the product in one pass less)
        du = perturb(eps.transpose(1, 2), L)  # (E, T, K, m), covariance L L^T
        v = self.clamp(U.unsqueeze(2) + du)
        return v, (v - U.unsqueeze(2) if self.has_limits else du)

    def _sample_step(self, xt, ut, eps_k, tk, inv):
        (L,) = inv
        du = perturb(eps_k, L)  # (E, K, m), covariance L L^T
        v = self.clamp(ut + du)
        # with limits the update weighs the clamped perturbations, as pytorch_mppi does
        return v, (v - ut if self.has_limits else du), None, None
