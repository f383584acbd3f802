r"""MPPI-CBF, paper Sec. IV-C and Algorithm 1: every sample is drawn from a safe distribution."""

from __future__ import annotations

import torch

from ..safe_distribution import SafeDistributionLayer
from .base import SamplingController

__all__ = ["MPPICBF"]


class MPPICBF(SamplingController):
    r"""MPPI sampling from CBF-constrained Gaussians (paper Sec. IV-C, Algorithm 1).

    At each horizon step ``t`` and for all ``E K`` samples at once, the CBF condition on the *applied*
    control ``v = U_t + delta u`` (:meth:`~torch_mppi_cbf.controllers.base.SamplingController._cbf_rows`)

    .. math::

        L_g h(x_t)\,\delta u \ge -\alpha h(x_t) - L_f h(x_t) - L_g h(x_t)\,U_t =: b_t
        \qquad (A_t = L_g h(x_t))

    defines the safe-distribution program (eq. ``convex_opt`` / ``SDP for MPPI_CBF``, solved in one
    batched :class:`~torch_mppi_cbf.SafeDistributionLayer` call of ``B = E K`` problems)

    .. math::

        \min_{\mu, P, s} \|\mu - \mu_0\|_1 + \|P - P_0\|_F + \rho \textstyle\sum_j s_j
        \ \text{s.t.}\ A_{t,j}\mu - b_{t,j} + s_j \ge c\,\|P^\top A_{t,j}^\top\|
        \ (\text{or } c\|P^\top A_{t,j}^\top\|^2 \text{ for form="paper"}),

    with ``mu_0 = 0`` and ``P_0 = chol(noise_sigma)`` (the paper's ``N(0, Sigma_0)``). The perturbation is
    drawn by reparameterisation, ``delta u = mu + P eps``, so the action is differentiable w.r.t. ``alpha``
    and ``c`` through the layer, the samples and the weights. The state is propagated with
    ``x_{t+1} = step(x_t, U_t + delta u)``; after the loop the weights ``exp(-(S - min S)/lambda)`` update
    ``U`` (eq. ``update_law`` / ``discrete_update_law``) and the sequence is shifted (Algorithm 1's last lines). The cost is the
    paper's eq. ``sim_cost_function`` (no penalty unless ``collision_penalty > 0``).

    Each safe-distribution solve's slack and status land in ``ctrl.last.slack (K, T, J)`` and
    ``ctrl.last.status (K, T)``. Non-finite rows (a sample whose state blew up) are replaced by the void
    constraint ``0 >= 0`` before the solve; that sample's cost is then non-finite and its weight zero.

    Args:
        *args, **kwargs: as :class:`~torch_mppi_cbf.controllers.base.SamplingController`.

    Example:
        >>> from torch_mppi_cbf.dynamics import Unicycle; from torch_mppi_cbf.barriers import CircleObstacles; from torch_mppi_cbf.costs import GoalCost
        >>> ctrl = MPPICBF(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]),
        ...                num_samples=64, seed=0)
        >>> ctrl(torch.zeros(3)).shape
        torch.Size([2])
    """

    _default_collision_penalty = 0.0

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.layer = SafeDistributionLayer(
            self.control_dim,
            self.num_constraints,
            form=self.form,
            slack_penalty=self.slack_penalty,
            backend=self.backend,
        )

    def _rollout(self, x, U, eps):
        E, K, T, m = eps.shape
        J, B = self.num_constraints, E * K
        # Loop invariants, computed and broadcast to the solver's batch once per call: the loop body is
        # overhead-bound (B small tensors per op), so every op saved there counts T times.
        P0 = self.noise_scale
        mu0 = P0.new_zeros(()).expand(B, m)
        P0 = P0.expand(B, m, m)
        c = self.c.expand(B)
        alpha = self.alpha
        eps = eps.reshape(B, T, m, 1)
        layer = self.layer
        xt = x.unsqueeze(1).expand(E, K, x.shape[-1])
        states, dus, slacks, bs, convs = [xt], [], [], [], []
        for t in range(T):
            ut = U[:, None, t]  # (E, 1, m)
            A, b, _ = self._cbf_rows(xt, ut, alpha)
            # a row with any non-finite entry (a sample whose state blew up) becomes the void 0 >= 0
            bad = ~(torch.isfinite(A).all(-1) & torch.isfinite(b))
            A = torch.where(bad.unsqueeze(-1), 0.0, A).reshape(B, J, m)
            b = torch.where(bad, 0.0, b).reshape(B, J)
            # the layer's checked entry point minus the checks and the status (computed after the loop)
            mean, scale, slack, converged = layer._solve(A, b, mu0, P0, c)
            du = (mean + (scale @ eps[:, t]).squeeze(-1)).reshape(E, K, m)  # reparameterised
            xt = self.dynamics.step(xt, ut + du)
            states.append(xt)
            dus.append(du)
            slacks.append(slack)
            bs.append(b.detach())
            convs.append(converged)
        states = torch.stack(states, 2)
        du = torch.stack(dus, 2)  # (E, K, T, m)
        S = self._running_cost(states, U.unsqueeze(1) + du)
        slack = torch.stack(slacks, 1)  # (B, T, J)
        _, status = layer._status(slack, torch.stack(bs, 1), torch.stack(convs, 1))
        return states, du, S, status.reshape(E, K, T), slack.reshape(E, K, T, J)
