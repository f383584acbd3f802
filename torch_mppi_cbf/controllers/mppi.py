r"""MPPI, paper Sec. IV-A: Gaussian perturbations of the nominal sequence, indicator-penalised cost."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from ..cbf.barriers import Barrier
from ..dynamics import ControlAffineDynamics
from ..solver.safe_distribution import DEFAULT_BACKEND
from .base import SamplingController, perturb
from .options import DEFAULT_ALPHA, DEFAULT_GAMMA, DEFAULT_LAMBDA, TensorLike, document_options

__all__ = ["MPPI"]


@document_options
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

    Its options are those of :class:`~torch_mppi_cbf.controllers.base.SamplingController`; the ones only the
    CBF controllers use are accepted (every controller is built from the same options) and ignored, as
    ``Args`` says.

    Example:
        >>> from torch_mppi_cbf.dynamics import Unicycle; from torch_mppi_cbf.cbf.barriers import CircleObstacles; from torch_mppi_cbf.costs import GoalCost
        >>> ctrl = MPPI(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]),
        ...             num_samples=64, seed=0)
        >>> ctrl(torch.zeros(3)).shape
        torch.Size([2])
    """

    _uses_cbf = False  # the barrier enters only the penalty: no relative-degree requirement
    _reports = False  # nothing is solved: status and slack are zeros
    _finite_perturbations = True  # noise scale times normal draws (a non-finite scale fails the update's check)
    _step_workspace = 8  # a step's temporaries: the model and the cost only (measured peaks, BENCHMARKS.md)

    def __init__(
        self,
        dynamics: ControlAffineDynamics,
        cost: nn.Module | Callable,
        barrier: Barrier,
        *,
        num_samples: int = 100,
        horizon: int = 20,
        lambda_: float = DEFAULT_LAMBDA,
        noise_sigma: TensorLike | None = None,
        delta: float = 0.002,
        alpha: float | nn.Module = DEFAULT_ALPHA,
        alpha2: float | nn.Module | None = None,
        c: float | None = None,
        gamma: float = DEFAULT_GAMMA,
        form: str = "gaussian",
        backend: str = DEFAULT_BACKEND,
        condition: str = "continuous",
        u_min: TensorLike | None = None,
        u_max: TensorLike | None = None,
        disturbance_sigma: TensorLike | None = None,
        collision_penalty: float | None = None,
        slack_penalty: float = 1e4,
        u_init: TensorLike | None = None,
        detach_nominal: bool = True,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        num_envs: int | None = None,
        compile: bool = False,  # noqa: A002 (the option's name)
        **unknown,
    ) -> None:
        super().__init__(
            dynamics, cost, barrier, num_samples=num_samples, horizon=horizon, lambda_=lambda_,
            noise_sigma=noise_sigma, delta=delta, alpha=alpha, alpha2=alpha2, c=c, gamma=gamma, form=form,
            backend=backend, condition=condition, u_min=u_min, u_max=u_max, disturbance_sigma=disturbance_sigma,
            collision_penalty=collision_penalty, slack_penalty=slack_penalty, u_init=u_init,
            detach_nominal=detach_nominal, seed=seed, generator=generator, num_envs=num_envs, compile=compile,
            **unknown,
        )  # fmt: skip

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
