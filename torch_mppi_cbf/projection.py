r"""Exact batched Euclidean projection onto an intersection of halfspaces (the action filters' QP).

.. math::

    \min_d\ \tfrac12\|d\|^2 \quad\text{s.t.}\quad A d \ge r, \qquad A \in \mathbb R^{J\times m}

is the CBF-QP of the paper's shield (eq. ``simple_QP``, with ``d = u - u_MPPI``) and of MPPI-CBF's action
filter under a disturbance. Solved exactly, batched, without iterations:

1. **Feasible instances (primal active sets).** The optimum ``d*`` satisfies KKT with multipliers that can
   be chosen supported on at most ``m`` linearly independent active rows (Caratheodory), and then ``d*`` is
   the least-norm solution of ``A_S d = r_S`` for that support ``S``. So every subset ``S`` of at most
   ``min(m, J)`` rows gives a candidate ``d_S = A_S^T (A_S A_S^T)^+ r_S`` (pseudo-inverse: parallel rows are
   fine); the feasible candidate of least norm is the optimum (``d*`` is among them and every feasible
   point has norm ``>= ||d*||``). ``sum_{s <= m} C(J, s)`` candidates (211 for ``J = 20``, ``m = 2``).
2. **Infeasible instances** (no candidate feasible: the halfspaces do not intersect). The softened
   problem ``min 1/2 ||d||^2 + rho/2 ||s||^2 s.t. A d + s >= r`` has the dual
   ``max_{lambda >= 0} lambda^T r - 1/2 lambda^T M lambda``, ``M = A A^T + I / rho`` positive definite, and
   ``d = A^T lambda``. Every dual support ``S`` gives ``lambda_S = M_SS^{-1} r_S``; the dual-feasible one
   with the largest value is the optimum. Enumerated over all ``2^J`` supports for ``J <= 10``; for larger
   ``J`` over the supports within the ``10`` rows most violated at ``d = 0`` (``r_j / ||a_j||``), which is
   the least-violating point of those rows (exact when the rest stay satisfied, reported either way).

The violation ``max(0, r - A d)`` is returned for the caller's status. Differentiable through the selected
candidate; computed in float64.
"""

from __future__ import annotations

import functools
import itertools

import torch

__all__ = ["project_halfspaces", "MAX_DUAL_ROWS"]

MAX_DUAL_ROWS = 10
"""Rows enumerated exactly (all ``2^J`` supports) by the infeasible stage."""


@functools.lru_cache(maxsize=64)
def _primal_subsets(J: int, k: int) -> tuple[tuple[int, ...], ...]:
    """Subsets of ``range(J)`` of sizes ``1..k``, grouped by size: ``((size, flat indices...), ...)``."""
    return tuple(tuple(itertools.combinations(range(J), s)) for s in range(1, k + 1))


@functools.lru_cache(maxsize=16)
def _dual_masks(J: int) -> torch.Tensor:
    """``(2^J, J)`` bool, every subset of ``J`` rows."""
    return torch.tensor(list(itertools.product((False, True), repeat=J)), dtype=torch.bool)


def _least_norm(G: torch.Tensor, A: torch.Tensor, r: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Candidates ``d_S`` ``(E, C, m)`` for subsets ``idx (C, s)`` (least-norm solutions of ``A_S d = r_S``)."""
    rows = A[:, idx]  # (E, C, s, m)
    rS = r[:, idx]  # (E, C, s)
    s = idx.shape[1]
    if s == 1:
        g = G.diagonal(dim1=-2, dim2=-1)[:, idx[:, 0]]  # (E, C)
        lam = torch.where(g > 0, rS[..., 0] / torch.where(g > 0, g, 1.0), 0.0).unsqueeze(-1)
    else:
        GSS = G[:, idx[:, :, None], idx[:, None, :]]  # (E, C, s, s)
        lam = (torch.linalg.pinv(GSS, rtol=1e-10, hermitian=True) @ rS.unsqueeze(-1)).squeeze(-1)
    return (rows * lam.unsqueeze(-1)).sum(-2)


def project_halfspaces(A: torch.Tensor, r: torch.Tensor, penalty: float = 1e6) -> tuple[torch.Tensor, torch.Tensor]:
    """The projection of the module docstring for a batch.

    Args:
        A: ``(E, J, m)`` rows.
        r: ``(E, J)`` right-hand sides (``A d >= r``).
        penalty: rho of the softened problem used where the halfspaces do not intersect.

    Returns:
        ``d (E, m)`` and the violation ``max(0, r - A d) (E, J)``, in the dtype of ``A``.

    Example:
        >>> A = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
        >>> d, viol = project_halfspaces(A, torch.tensor([[1.0, -2.0]]))
        >>> d, viol
        (tensor([[1., 0.]]), tensor([[0., 0.]]))
    """
    E, J, m = A.shape
    A64, r64 = A.double(), r.double()
    if J == 0:
        return A.new_zeros(E, m), A.new_zeros(E, 0)
    G = A64 @ A64.mT  # (E, J, J)
    tol = 1e-9 * (1.0 + r64.abs())

    def feasible(d):  # d (E, C, m) -> (E, C)
        return (((A64.unsqueeze(1) @ d.unsqueeze(-1)).squeeze(-1) >= r64.unsqueeze(1) - tol.unsqueeze(1)).all(-1)
                & torch.isfinite(d).all(-1))

    zero = A64.new_zeros(E, 1, m)
    cands, oks = [zero], [feasible(zero)]
    for subsets in _primal_subsets(J, min(m, J)):
        idx = torch.tensor(subsets, dtype=torch.long, device=A.device)
        d = _least_norm(G, A64, r64, idx)
        cands.append(d)
        oks.append(feasible(d))
    cand, ok = torch.cat(cands, 1), torch.cat(oks, 1)  # (E, C, m), (E, C)
    norm = torch.where(ok, cand.square().sum(-1), torch.inf)
    best = norm.argmin(-1)
    d_hard = cand.gather(1, best[:, None, None].expand(E, 1, m)).squeeze(1)
    any_ok = ok.any(-1)

    d_soft = _soft(A64, r64, G, penalty)
    d = torch.where(any_ok[:, None], d_hard, d_soft)
    viol = (r64 - (A64 @ d.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
    return d.to(A.dtype), viol.to(A.dtype)


def _soft(A: torch.Tensor, r: torch.Tensor, G: torch.Tensor, penalty: float) -> torch.Tensor:
    """Softened projection by dual support enumeration (module docstring, stage 2): ``d (E, m)``."""
    E, J, m = A.shape
    if J > MAX_DUAL_ROWS:  # the most violated rows at d = 0
        an = torch.linalg.vector_norm(A, dim=-1).clamp_min(1e-300)
        keep = (r / an).topk(MAX_DUAL_ROWS, dim=-1).indices  # (E, Jc)
        A = A.gather(1, keep[..., None].expand(E, MAX_DUAL_ROWS, m))
        r = r.gather(1, keep)
        G = A @ A.mT
        J = MAX_DUAL_ROWS
    masks = _dual_masks(J).to(A.device)
    eye = torch.eye(J, dtype=A.dtype, device=A.device)
    M = G + eye / penalty
    both = masks[:, :, None] & masks[:, None, :]
    Ms = torch.where(both, M[:, None], eye)  # identity outside S forces lambda = 0 there
    rs = torch.where(masks, r[:, None], 0.0)
    lam = torch.linalg.solve(Ms, rs)
    valid = ((lam >= 0) | ~masks).all(-1)
    value = (lam * r[:, None]).sum(-1) - 0.5 * (lam * (M[:, None] @ lam.unsqueeze(-1)).squeeze(-1)).sum(-1)
    best = torch.where(valid, value, -torch.inf).argmax(-1)  # the empty support (lambda = 0) is always valid
    lam = lam.gather(1, best[:, None, None].expand(-1, 1, J)).squeeze(1).clamp_min(0.0)
    return (A.mT @ lam.unsqueeze(-1)).squeeze(-1)
