r"""Shielded MPPI, paper Sec. IV-B: MPPI whose action is filtered by the chance-constrained CBF-QP."""

from __future__ import annotations

import itertools

import torch

from ..safe_distribution import Status, feasibility_tolerance
from .mppi import MPPI

__all__ = ["ShieldedMPPI", "project_halfspaces"]

# Active sets are enumerated: 2^J candidates per problem.
MAX_SHIELD_CONSTRAINTS = 10


def _subset_masks(J: int) -> torch.Tensor:
    """``(2^J, J)`` bool, every subset of the ``J`` rows."""
    return torch.tensor(list(itertools.product((False, True), repeat=J)), dtype=torch.bool)


def project_halfspaces(
    A: torch.Tensor, r: torch.Tensor, masks: torch.Tensor, penalty: float = 1e6
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Batched exact projection onto ``J`` halfspaces, least violating where they do not intersect.

    .. math::

        \min_d\ \tfrac12\|d\|^2 \quad\text{s.t.}\quad A d \ge r
        \qquad\Bigl(\text{softened: } \min_{d, s}\ \tfrac12\|d\|^2 + \tfrac{\rho}{2}\|s\|^2
        \ \text{s.t.}\ A d + s \ge r\Bigr).

    1. *Active set from the softened problem.* Its dual is the non-negative quadratic program
       ``max_{lambda >= 0} lambda^T r - 1/2 lambda^T M lambda`` with ``M = A A^T + I / rho``, positive
       definite even when the rows of ``A`` are parallel (the unicycle's rows ``(a_j, 0)`` always are),
       and ``d = A^T lambda``, ``s = lambda / rho``. For every subset ``S`` of rows (``masks``) the
       candidate ``lambda_S = M_SS^{-1} r_S`` (zero elsewhere) is dual feasible if ``lambda_S >= 0``; the
       optimum is one of them (its support solves the stationarity equations) and no dual-feasible point
       beats it, so the dual-feasible candidate with the largest dual value is the exact optimum.
    2. *Polish.* On that active set the hard optimum is the least-norm solution of ``A_S d = r_S``,
       ``d = A_S^T (A_S A_S^T)^+ r_S`` (pseudo-inverse: parallel rows are fine). It is returned where it
       satisfies every row, i.e. wherever the halfspaces intersect (exact, no ``1/rho`` error);
       otherwise the softened optimum is returned: the least-squares violation for large ``rho``.

    Computed in float64; differentiable through the selected candidate.

    Args:
        A: ``(E, J, m)`` rows.
        r: ``(E, J)`` right-hand sides.
        masks: ``(C, J)`` bool subsets (all ``2^J`` of them).
        penalty: rho of the softened problem.

    Returns:
        ``d (E, m)`` and the softened multipliers ``lambda (E, J)``, in the dtype of ``A``.
    """
    A64, r64 = A.double(), r.double()
    J = A.shape[-2]
    eye = torch.eye(J, dtype=torch.float64, device=A.device)
    AAt = A64 @ A64.mT
    M = AAt + eye / penalty  # (E, J, J)
    both = masks[:, :, None] & masks[:, None, :]  # (C, J, J)
    Ms = torch.where(both, M[:, None], eye)  # (E, C, J, J); identity outside S forces lambda = 0 there
    rs = torch.where(masks, r64[:, None], 0.0)  # (E, C, J)
    lam = torch.linalg.solve(Ms, rs)
    valid = ((lam >= 0) | ~masks).all(-1)
    value = (lam * r64[:, None]).sum(-1) - 0.5 * (lam * (M[:, None] @ lam.unsqueeze(-1)).squeeze(-1)).sum(-1)
    best = torch.where(valid, value, -torch.inf).argmax(-1)  # the empty set (lambda = 0) is always valid
    lam = lam.gather(1, best[:, None, None].expand(-1, 1, J)).squeeze(1).clamp_min(0.0)
    d_soft = (A64.mT @ lam.unsqueeze(-1)).squeeze(-1)
    active = masks[best]  # (E, J)
    G = torch.where(active[:, :, None] & active[:, None, :], AAt, 0.0)
    lam_hard = (torch.linalg.pinv(G, rtol=1e-10, hermitian=True) @ torch.where(active, r64, 0.0).unsqueeze(-1))
    d_hard = (A64.mT @ lam_hard).squeeze(-1)
    tol = 1e-9 * (1.0 + r64.abs())
    ok = (((A64 @ d_hard.unsqueeze(-1)).squeeze(-1) >= r64 - tol).all(-1) & torch.isfinite(d_hard).all(-1))
    d = torch.where(ok[:, None], d_hard, d_soft)
    return d.to(A.dtype), lam.to(A.dtype)


class ShieldedMPPI(MPPI):
    r"""MPPI with a chance-constrained CBF safety filter (paper Sec. IV-B, eq. ``simple_QP``).

    The MPPI action ``u_MPPI`` is replaced by

    .. math::

        u = \arg\min_u \|u - u_\mathrm{MPPI}\|^2 \quad\text{s.t.}\quad
        \Pr\bigl(L_g h(x)\,(u + w) \ge -\alpha h(x) - L_f h(x)\bigr) \ge 1 - \delta ,

    where ``w ~ N(0, Sigma_0)`` is the actuation noise of eq. ``dynamics`` (``G (dW + u dt)``). The
    executed ``L_g h_j (u + w)`` is normal with standard deviation ``||L^T A_j^T||`` (``Sigma_0 = L L^T``,
    ``A = L_g h``), so each chance constraint is the halfspace

    .. math::

        A_j u \ge b_j + c\,\|L^\top A_j^\top\|_2 \ (\text{form="gaussian"}),\qquad
        A_j u \ge b_j + c\,A_j \Sigma_0 A_j^\top \ (\text{form="paper"}),

    with ``b = -alpha h - L_f h`` (or the linearised discrete condition, ``condition="discrete"``). The QP
    over the ``J`` halfspaces is solved exactly by :func:`project_halfspaces` (``J <= 10``). If the
    halfspaces do not intersect, the least-violating action is returned and its violation is reported
    in ``ctrl.last.filter_slack`` with ``filter_status == Status.INFEASIBLE``.

    Args:
        *args, **kwargs: as :class:`~torch_mppi_cbf.controllers.MPPI` (it samples and updates exactly like MPPI).
        filter_penalty: rho of the softened QP (default ``1e6``).

    Raises:
        ValueError: more than 10 barrier rows, or the base class's errors.
    """

    def __init__(self, *args, filter_penalty: float = 1e6, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        J = self.num_constraints
        if J > MAX_SHIELD_CONSTRAINTS:
            raise ValueError(
                f"barrier: ShieldedMPPI enumerates 2^J active sets and supports J <= {MAX_SHIELD_CONSTRAINTS}, got J={J}"
            )
        if not (isinstance(filter_penalty, (int, float)) and 0 < filter_penalty < float("inf")):
            raise ValueError(f"filter_penalty: expected a finite float > 0, got {filter_penalty!r}")
        self.filter_penalty = float(filter_penalty)
        self.register_buffer("_masks", _subset_masks(J), persistent=False)

    def filter_rows(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The QP's halfspaces on the correction ``d = u_filtered - u``: ``A d >= r``, ``(E, J, m)``, ``(E, J)``."""
        A, b, _ = self._cbf_rows(x, u)
        spread = torch.linalg.vector_norm(A @ self.noise_scale, dim=-1)  # ||L^T A_j^T||
        margin = spread if self.form == "gaussian" else spread**2
        return A, b + self.c * margin

    def _filter(self, x, u):
        A, r = self.filter_rows(x, u)
        d, _ = project_halfspaces(A, r, self._masks, self.filter_penalty)
        out = u + d
        ok = torch.isfinite(out).all(-1, keepdim=True)
        out = torch.where(ok, out, u)
        slack = (r - (A @ (out - u).unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
        tol = feasibility_tolerance(x.dtype)
        feasible = (slack.detach() <= tol * (1.0 + r.detach().abs())).all(-1)
        status = torch.where(feasible, Status.SOLVED.value, Status.INFEASIBLE.value).to(torch.int64)
        return out, slack, status

