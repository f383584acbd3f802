r"""Native (pure torch) batched solver of the safe-distribution program, the default backend.

Solves, for every problem of a batch (paper eq. ``convex_opt``; ``SDP for MPPI_CBF`` for the paper form),

.. math::

    \min_{\mu, P, s}\ \|\mu - \mu_0\|_1 + \|P - P_0\|_F + \rho \textstyle\sum_j s_j
    \quad\text{s.t.}\quad a_j^\top\mu - b_j + s_j \ge c\,\|P^\top a_j\| \ (\text{gaussian})
    \ \text{or}\ c\,\|P^\top a_j\|^2 \ (\text{paper}),\qquad s \ge 0,

exactly, in two stages:

1. **Closed form** (:mod:`.native_closed_form`): the no-change point and, per row, the optimum of the
   problem with that row alone (a greedy allocation of the margin to the scale, the mean and the slack
   by their rates). A candidate that satisfies every other row is the global optimum. This covers all
   instances with at most one active row, i.e. almost every instance a controller produces.
2. **Parallel pairs** (:func:`.native_closed_form.parallel_pair_candidates`): two active rows with
   ``a_i = kappa a_j`` (all the unicycle's rows are parallel), a two-variable problem solved in closed
   form and certified by its KKT multipliers; used when ``A`` carries no gradient (see there).
3. **Interior point** (:mod:`.native_ipm`): the remaining instances (two or more active rows,
   contradicting rows) are solved by a batched primal-dual interior-point method on the conic form.

Derivatives: closed-form instances (single rows and parallel pairs) are differentiated by autograd
through the closed-form expressions; interior-point instances by implicit differentiation at the
solution (one Newton step of the KKT system whose value is zero and whose derivative is the
implicit-function derivative). Where the
active set changes (a row becomes active, the scale reaches its capacity, the mean coordinate
``argmax_k |a_jk|`` switches), the solution is continuous but not differentiable; the closed form then
returns the one-sided derivative of the branch it selected (ties resolved by the lowest index, the
``torch.minimum`` / ``clamp`` convention at a kink), the interior point a smoothed generalised
derivative (the central-path derivative at the final barrier parameter).

Host synchronisation: ``fallback="compact"`` (default) tests whether every instance is solved by the
closed form (one host synchronisation; nothing more when it is), else gathers the remaining instances
with one index compaction, runs the pair stage on them and the IPM on those it leaves, with an
early-exit test every few iterations (more synchronisations, only while the fallback runs), and
scatters back. ``fallback="dense"`` runs the pair stage and the IPM on the whole batch with a fixed
iteration budget and selects per instance with ``torch.where``: zero host synchronisations (for CUDA graphs / fully asynchronous pipelines), at the cost of the IPM
on every instance.
"""

from __future__ import annotations

import torch
from torch import nn

from .native_closed_form import closed_form_candidates, parallel_pair_candidates
from .native_ipm import Cones, ConeLayout, build_problem, default_settings, implicit_step, ipm_solve, strictly_feasible_start

__all__ = ["NativeSafeDistribution", "FALLBACKS"]

FALLBACKS = ("compact", "dense")


class NativeSafeDistribution(nn.Module):
    """Exact, batched, differentiable native solver (module docstring), ``norm="fro"`` only.

    Args:
        m: control dimension.
        J: number of constraint rows per problem.
        form: ``"gaussian"`` or ``"paper"``.
        norm: must be ``"fro"``.
        slack_penalty: rho > 0.
        fallback: ``"compact"`` (IPM on the instances that need it; default) or ``"dense"`` (IPM on the
            whole batch, no host synchronisation).
        max_iter: interior-point iteration budget (default 40; the fallback always runs in float64).

    Example:
        >>> solver = NativeSafeDistribution(2, 1, form="gaussian", slack_penalty=1e4)
        >>> A = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64)
        >>> mean, scale, slack, ok = solver(A, torch.tensor([[1.0]]).double(), torch.zeros(1, 2).double(),
        ...                                 torch.eye(2).double()[None], torch.tensor([2.0]).double())
        >>> round(float(mean[0, 0]), 6), bool(ok[0])
        (1.0, True)
    """

    def __init__(
        self,
        m: int,
        J: int,
        *,
        form: str,
        norm: str = "fro",
        slack_penalty: float = 1e4,
        fallback: str = "compact",
        max_iter: int | None = None,
    ) -> None:
        super().__init__()
        if form not in ("gaussian", "paper"):
            raise ValueError(f"form: must be one of {{'gaussian', 'paper'}}, got {form!r}")
        if norm != "fro":
            raise ValueError(f"norm: the native backend supports norm='fro' only, got {norm!r}")
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback: must be one of {set(FALLBACKS)}, got {fallback!r}")
        if max_iter is not None and (not isinstance(max_iter, int) or max_iter < 1):
            raise ValueError(f"max_iter: expected a positive int or None, got {max_iter!r}")
        self.m, self.J, self.form, self.norm = m, J, form, norm
        self.slack_penalty = float(slack_penalty)
        self.fallback = fallback
        self.max_iter = max_iter
        self.layout = ConeLayout(m, J, form)
        self.cones = Cones(self.layout)

    def extra_repr(self) -> str:
        return f"m={self.m}, J={self.J}, form={self.form!r}, slack_penalty={self.slack_penalty:g}, fallback={self.fallback!r}"

    def forward(
        self, A: torch.Tensor, b: torch.Tensor, mu0: torch.Tensor, P0: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Solve a validated batch.

        Args:
            A: ``(B, J, m)`` rows.
            b: ``(B, J)``.
            mu0: ``(B, m)``.
            P0: ``(B, m, m)``.
            c: ``(B,)``, positive.

        Returns:
            ``mean (B, m)``, ``scale (B, m, m)``, ``slack (B, J)`` (differentiable with respect to all
            five inputs, dtype and device of ``A``) and ``converged (B,)`` bool.
        """
        f64 = A.dtype == torch.float64
        feas_tol = 1e-9 if f64 else 1e-5
        mean, scale, slack, optimal = closed_form_candidates(
            A, b, mu0, P0, c, form=self.form, rho=self.slack_penalty, feas_tol=feas_tol
        )
        # the pair stage's derivative is exact except with respect to A (see its docstring)
        pairs = not (torch.is_grad_enabled() and A.requires_grad)

        def pair(A, b, mu0, P0, c):
            return parallel_pair_candidates(
                A, b, mu0, P0, c, form=self.form, rho=self.slack_penalty, feas_tol=feas_tol, par_tol=1e-12 if f64 else 1e-6
            )

        if self.fallback == "dense":
            if pairs:
                pm, pP, ps, found = pair(A, b, mu0, P0, c)
                use = (~optimal & found)[:, None]
                mean, slack = torch.where(use, pm, mean), torch.where(use, ps, slack)
                scale = torch.where(use[..., None], pP, scale)
                optimal = optimal | found
            mi, Pi, si, conv = self._ipm(A, b, mu0, P0, c, check_every=0)
            keep = optimal[:, None]
            mean = torch.where(keep, mean, mi)
            scale = torch.where(keep[..., None], scale, Pi)
            slack = torch.where(keep, slack, si)
            return mean, scale, slack, optimal | conv
        converged = torch.ones_like(optimal)
        if bool(optimal.all()):  # the one host synchronisation of "compact" when no fallback is needed
            return mean, scale, slack, converged
        need = (~optimal).nonzero().squeeze(-1)
        if pairs:
            pm, pP, ps, found = pair(A[need], b[need], mu0[need], P0[need], c[need])
            hit, need = need[found], need[~found]
            mean, scale, slack = mean.index_put((hit,), pm[found]), scale.index_put((hit,), pP[found]), slack.index_put((hit,), ps[found])
            if need.numel() == 0:
                return mean, scale, slack, converged
        mi, Pi, si, conv = self._ipm(A[need], b[need], mu0[need], P0[need], c[need], check_every=4)
        mean = mean.index_put((need,), mi)
        scale = scale.index_put((need,), Pi)
        slack = slack.index_put((need,), si)
        converged = converged.index_put((need,), conv)
        return mean, scale, slack, converged

    def _ipm(self, A, b, mu0, P0, c, *, check_every: int):
        """Interior point on a (sub)batch: ``mean, scale, slack`` (differentiable) and ``converged``."""
        lay = self.layout
        dtype = A.dtype
        # The fallback runs in float64 whatever the input dtype: the NT-scaled normal equations lose
        # about half the digits near the solution, which float32 cannot spare (the closed form, the hot
        # path, stays in the input dtype). Results and gradients are cast back.
        A, b, mu0, P0, c = (t.to(torch.float64) for t in (A, b, mu0, P0, c))
        settings = default_settings(torch.float64, check_every)
        if self.max_iter is not None:
            settings = type(settings)(self.max_iter, settings.feastol, settings.gaptol, settings.converged_tol, check_every)
        G, h, q = build_problem(lay, A, b, mu0, P0, c, self.slack_penalty)
        with torch.no_grad():
            start = strictly_feasible_start(lay, A.detach(), b.detach(), mu0.detach(), P0.detach(), c.detach(), self.slack_penalty)
            x, s, z, conv = ipm_solve(G.detach(), h.detach(), q, start, self.cones, settings)
        if torch.is_grad_enabled() and any(t.requires_grad for t in (A, b, mu0, P0, c)):
            x = implicit_step(G, h, q, x, s, z, self.cones)
        m = lay.m
        B = A.shape[0]
        mean = mu0 + x[:, :m]
        scale = P0 + x[:, lay.o_D : lay.o_D + m * m].reshape(B, m, m)
        slack = x[:, lay.o_s :]
        return mean.to(dtype), scale.to(dtype), slack.to(dtype), conv
