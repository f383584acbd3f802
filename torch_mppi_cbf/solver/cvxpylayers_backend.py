r"""The safe-distribution program as a cvxpy problem behind a :class:`cvxpylayers.torch.CvxpyLayer`.

The problem of :mod:`torch_mppi_cbf.solver.safe_distribution` (paper Sec. IV-C, eq. ``convex_opt``) is written
once per ``(m, J, form, norm, slack_penalty)`` with cvxpy parameters and canonicalised once; every call
solves the whole batch with SCS through diffcp and differentiates through the cone program
(implicit differentiation of its residual map).

.. math::

    \min_{\mu, P, s}\ \|\mu - \mu_0\|_1 + \|P - P_0\|_{F \text{ or } 2} + \rho \textstyle\sum_j s_j,
    \qquad s \ge 0,

with, per row ``j``,

* ``form="gaussian"``: the second-order cone ``A_j\mu - b_j + s_j \ge \|P^\top (c A_j)^\top\|_2``;
* ``form="paper"``: the LMI of eq. ``SDP for MPPI_CBF``,
  ``[[I_m, P^\top (\sqrt{c} A_j)^\top], [\sqrt{c} A_j P, A_j\mu - b_j + s_j]] \succeq 0``, which by the
  Schur complement is ``A_j\mu - b_j + s_j \ge c\|P^\top A_j^\top\|_2^2``;
* ``norm="spectral"``: the Lemma's LMI ``\min t`` s.t. ``[[t I, X], [X^\top, t I]] \succeq 0``,
  ``X = P - P_0``, in place of ``\|P - P_0\|_F``.

DPP (disciplined parametrised programming) forbids a parameter times a parameter, so ``c`` never
enters the cvxpy problem: the rows are passed twice, as ``A`` (for ``A_j\mu``) and pre-scaled in torch as
``cA = c A`` (gaussian) or ``\sqrt{c} A`` (paper). The gradient with respect to ``c`` then flows through
that torch multiplication.

cvxpylayers 1.2 does not report the solver status: diffcp raises ``SolverError`` when SCS fails
(infeasible, unbounded, or any other failure) and only warns ``"Solved/Inaccurate."`` when SCS stops at
``max_iters``; cvxpylayers drops the status string. So a problem is ``converged`` when SCS neither
raised nor warned for it and the returned point is *usable*: finite, primal feasible to ``1e-6`` and no
worse than the trivially feasible point ``(mu0, P0, s0)``, ``s0`` the least slack that makes
``(mu0, P0)`` satisfy every row. A raised error or a warning on a batch re-solves its problems one by
one to find the culprits. An unusable point is replaced by ``(mu0, P0, s0)``; an inaccurate but usable
one is kept (both with ``converged = False``). Nothing returned is NaN.
"""

from __future__ import annotations

import warnings

import cvxpy as cp
import numpy as np
import torch
from cvxpylayers.torch import CvxpyLayer
from torch import nn

__all__ = ["CvxpyLayersSafeDistribution", "SOLVER_ARGS"]

# SCS (through diffcp) at eps 1e-12 with its default Anderson acceleration: on instances with known
# optimum (one active row, closed form) and against SCS at eps 1e-14 it is accurate to 1e-9 or better
# in mean and scale, at ~1-8 ms per instance. Clarabel through diffcp, even at 1e-10 tolerances,
# stops 1e-7..1e-4 away from the optimum in the paper form (its interior-point stopping test is on
# the objective gap, and these problems are flat along some directions), too coarse to check the
# native backend against at 1e-5.
SOLVER_ARGS: dict = {
    "solve_method": "SCS",
    "eps_abs": 1e-12,
    "eps_rel": 1e-12,
    # Measured need: <= 2,150 iterations on the test instances; degenerate ones (every row zero) stall,
    # and diffcp then retries once without acceleration, so this also caps their cost (~0.2 s).
    "max_iters": 20_000,
    # diffcp solves a batch in a thread pool of this size; the problems are tiny, so the pool
    # start-up costs more than it saves on a small machine.
    "n_jobs_forward": 1,
}
# Added only when a gradient is needed: diffcp's solve-only path hands every unknown keyword to
# the solver's settings and fails on them. ``mode="dense"`` differentiates with a dense factorisation of
# the (small) residual-map Jacobian, exact up to the solver accuracy, where the default LSQR iteration
# stops at its own tolerance.
_GRAD_ARGS: dict = {**SOLVER_ARGS, "mode": "dense", "n_jobs_backward": 1}

# Residual and objective slack (relative to 1 + |b|) below which the returned point counts as solved.
_CONVERGED_TOL = 1e-6


def _solve(layer: CvxpyLayer, params, args) -> tuple[tuple[torch.Tensor, ...], bool]:
    """Run the layer; also return whether diffcp warned that SCS stopped at ``max_iters``.

    The warning is consumed here because it is reported per problem as ``converged = False``.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = layer(*params, solver_args=args)
    inaccurate = False
    for w in caught:
        if "Solved/Inaccurate" in str(w.message):
            inaccurate = True
        else:  # not ours to swallow
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno, source=w.source)
    return out, inaccurate


class CvxpyLayersSafeDistribution(nn.Module):
    """Safe-distribution backend built on :class:`cvxpylayers.torch.CvxpyLayer` (module docstring).

    Args:
        m: control dimension.
        J: number of constraint rows per problem.
        form: ``"gaussian"`` (second-order cone) or ``"paper"`` (the LMI of eq. ``SDP for MPPI_CBF``).
        norm: ``"fro"`` or ``"spectral"`` (the Lemma's LMI).
        slack_penalty: rho > 0.

    Example:
        >>> solver = CvxpyLayersSafeDistribution(2, 1, form="gaussian", norm="fro", slack_penalty=1e4)
        >>> A = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64)
        >>> mean, scale, slack, ok = solver(A, torch.tensor([[1.0]]).double(), torch.zeros(1, 2).double(),
        ...                                 torch.eye(2).double()[None], torch.tensor([2.0]).double())
        >>> round(float(mean[0, 0]), 6), bool(ok[0])
        (1.0, True)
    """

    def __init__(self, m: int, J: int, *, form: str, norm: str, slack_penalty: float) -> None:
        super().__init__()
        if form not in ("gaussian", "paper"):
            raise ValueError(f"form: must be one of ['gaussian', 'paper'], got {form!r}")
        if norm not in ("fro", "spectral"):
            raise ValueError(f"norm: must be one of ['fro', 'spectral'], got {norm!r}")
        self.m, self.J, self.form, self.norm = m, J, form, norm
        self.slack_penalty = float(slack_penalty)

        A = cp.Parameter((J, m), name="A")
        cA = cp.Parameter((J, m), name="cA")  # c*A (gaussian) or sqrt(c)*A (paper), scaled in torch
        b = cp.Parameter(J, name="b")
        mu0 = cp.Parameter(m, name="mu0")
        P0 = cp.Parameter((m, m), name="P0")
        mu = cp.Variable(m, name="mean")
        P = cp.Variable((m, m), name="scale")
        s = cp.Variable(J, name="slack")

        margin = A @ mu - b + s  # (J,) A_j mu - b_j + s_j
        constraints = [s >= 0]
        if form == "gaussian":
            # ||P^T (c A_j)^T|| = c ||P^T A_j^T||: the row norms of (cA) P.
            constraints.append(cp.norm(cA @ P, 2, axis=1) <= margin)
        else:
            eye = np.eye(m)
            for j in range(J):
                row = cA[j : j + 1, :] @ P  # (1, m) sqrt(c) A_j P
                lmi = cp.bmat([[eye, row.T], [row, cp.reshape(margin[j], (1, 1), order="F")]])
                constraints.append(lmi >> 0)
        X = P - P0
        if norm == "fro":
            dist = cp.norm(X, "fro")
        else:
            t = cp.Variable(name="t")
            eye = np.eye(m)
            constraints.append(cp.bmat([[t * eye, X], [X.T, t * eye]]) >> 0)
            dist = t
        objective = cp.Minimize(cp.norm1(mu - mu0) + dist + self.slack_penalty * cp.sum(s))
        problem = cp.Problem(objective, constraints)
        if not problem.is_dpp():  # pragma: no cover - a construction error, not user input
            raise RuntimeError("safe-distribution problem is not DPP")
        self.problem = problem
        self.layer = CvxpyLayer(problem, parameters=[A, cA, b, mu0, P0], variables=[mu, P, s])

    def extra_repr(self) -> str:
        return f"m={self.m}, J={self.J}, form={self.form!r}, norm={self.norm!r}, slack_penalty={self.slack_penalty:g}"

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
            ``mean (B, m)``, ``scale (B, m, m)``, ``slack (B, J)`` in the dtype and on the device of
            ``A`` (differentiable with respect to all five inputs) and ``converged (B,)`` bool.
        """
        dtype, device = A.dtype, A.device
        B = A.shape[0]
        if B == 0:
            empty = A.new_zeros
            return empty(0, self.m), empty(0, self.m, self.m), empty(0, self.J), torch.zeros(0, dtype=torch.bool, device=device)
        # diffcp works in float64 on the CPU; solving there also makes float32 callers exact.
        A64, b64, mu064, P064, c64 = (t.to(dtype=torch.float64, device="cpu") for t in (A, b, mu0, P0, c))
        cA = A64 * (c64 if self.form == "gaussian" else c64.sqrt())[:, None, None]
        params = (A64, cA, b64, mu064, P064)
        args = _GRAD_ARGS if torch.is_grad_enabled() and any(p.requires_grad for p in params) else SOLVER_ARGS
        try:
            (mean, scale, slack), inaccurate = _solve(self.layer, params, args)
            solved = torch.full((B,), not inaccurate)
            if inaccurate and B > 1:  # which problems? (rare path: one warning per batch)
                mean, scale, slack, solved = self._solve_each(params, args)
        except Exception:  # noqa: BLE001 - any solver failure must stay inside this call
            mean, scale, slack, solved = self._solve_each(params, args)
        usable = self._check(mean, scale, slack, A64, b64, mu064, P064, c64)
        converged = solved & usable
        fb_mean, fb_scale, fb_slack = mu064, P064, self._fallback_slack(A64, b64, mu064, P064, c64)
        # An inaccurate but feasible point that is no worse than the nominal is kept (status INACCURATE);
        # anything else falls back to the nominal distribution with the slack it needs.
        keep = usable[:, None]
        # NaN-safe selection: torch.where masks the rejected branch and its gradient.
        mean = torch.where(keep, mean.nan_to_num(), fb_mean)
        scale = torch.where(keep[:, :, None], scale.nan_to_num(), fb_scale)
        slack = torch.where(keep, slack.nan_to_num(), fb_slack)
        out = tuple(t.to(dtype=dtype, device=device) for t in (mean, scale, slack))
        return (*out, converged.to(device))

    def _solve_each(self, params, args):
        """Per-instance solves after a batch failure or warning (error path only, hence the loop)."""
        B = params[0].shape[0]
        results = []
        for i in range(B):
            try:
                out, inaccurate = _solve(self.layer, [p[i : i + 1] for p in params], args)
                results.append((*out, not inaccurate))
            except Exception:  # noqa: BLE001
                A, _, b, mu0, P0 = (p[i : i + 1] for p in params)
                results.append((mu0, P0, torch.zeros_like(b), False))
        mean = torch.cat([r[0] for r in results])
        scale = torch.cat([r[1] for r in results])
        slack = torch.cat([r[2] for r in results])
        solved = torch.tensor([r[3] for r in results], dtype=torch.bool)
        return mean, scale, slack, solved

    def _spread(self, A: torch.Tensor, P: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """``(B, J)`` right-hand side ``c ||P^T A_j^T||`` (gaussian) or ``c ||P^T A_j^T||^2`` (paper)."""
        AP = A @ P  # (B, J, m), row j is A_j P, so its norm is ||P^T A_j^T||
        if self.form == "gaussian":
            return c[:, None] * torch.linalg.vector_norm(AP, dim=-1)
        return c[:, None] * AP.square().sum(-1)

    def _fallback_slack(self, A, b, mu0, P0, c) -> torch.Tensor:
        """Least slack making ``(mu0, P0)`` feasible: ``max(0, spread_j - A_j mu0 + b_j)``."""
        return (self._spread(A, P0, c) - (A @ mu0[..., None]).squeeze(-1) + b).clamp_min(0.0)

    def _objective(self, mean, scale, slack, mu0, P0) -> torch.Tensor:
        X = scale - P0
        dist = torch.linalg.matrix_norm(X, ord="fro" if self.norm == "fro" else 2)
        return (mean - mu0).abs().sum(-1) + dist + self.slack_penalty * slack.sum(-1)

    @torch.no_grad()
    def _check(self, mean, scale, slack, A, b, mu0, P0, c) -> torch.Tensor:
        """``(B,)`` the returned point is finite, primal feasible and no worse than ``(mu0, P0, s0)``."""
        finite = torch.isfinite(mean).all(-1) & torch.isfinite(scale).flatten(1).all(-1) & torch.isfinite(slack).all(-1)
        scale_b = 1.0 + b.abs()
        margin = (A @ mean.nan_to_num()[..., None]).squeeze(-1) - b + slack.nan_to_num()
        residual = margin - self._spread(A, scale.nan_to_num(), c)
        feasible = ((residual >= -_CONVERGED_TOL * scale_b) & (slack.nan_to_num() >= -_CONVERGED_TOL * scale_b)).all(-1)
        s0 = self._fallback_slack(A, b, mu0, P0, c)
        bound = self._objective(mu0, P0, s0, mu0, P0)
        value = self._objective(mean.nan_to_num(), scale.nan_to_num(), slack.nan_to_num(), mu0, P0)
        no_worse = value <= bound + _CONVERGED_TOL * (1.0 + bound)
        return finite & feasible & no_worse

