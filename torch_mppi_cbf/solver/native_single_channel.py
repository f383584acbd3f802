r"""Closed form of the safe-distribution program whose rows all act on one control channel (gaussian form).

The unicycle's rows are ``A_j = [L_g h_j, 0]``: every row weighs the speed channel only, whatever the number
of obstacles. For such an instance (channel ``i``, ``a_j = k_j e_i``) the mean enters only through
``y = mu_i`` and the scale only through ``xi = ||P^T e_i||`` (row ``i`` of ``P``); ``||mu - mu0||_1 >= |y - y0|``
and ``||P - P0||_F >= xi0 - xi`` (``y0 = mu0_i``, ``xi0 = ||P0^T e_i||``), with equality for the moves
``mu = mu0 + (y - y0) e_i`` and ``P = P0 - (1 - xi / xi0) e_i e_i^T P0`` (row ``i`` of ``P0`` scaled). Dividing row
``j`` by ``|k_j|`` (gaussian form: ``c ||P^T a_j|| = c |k_j| xi``), every row with ``k_j > 0`` reads
``y >= beta_j + c xi`` and every row with ``k_j < 0`` reads ``y <= beta_j - c xi``, ``beta_j = b_j / k_j``: all
the lower rows have the slope ``c``, all the upper ones ``-c``, so only the tightest of each side can bind,

.. math::

    \min_{y,\ 0 \le \xi \le \xi_0}\ |y - y_0| + \xi_0 - \xi
    \quad\text{s.t.}\quad \beta_L + c\,\xi \le y \le \beta_U - c\,\xi,
    \qquad \beta_L = \max_{k_j > 0} \beta_j,\ \beta_U = \min_{k_j < 0} \beta_j .

Where ``beta_L <= beta_U`` it is feasible without slack, and a unit of relief costs ``1 / c`` in scale and ``1``
in mean: for ``c >= 1`` the scale shrinks first, ``xi = clamp(min(xi0, (y0 - beta_L) / c, (beta_U - y0) / c), 0)``
and ``y = clamp(y0, beta_L, beta_U)`` (the paper's collapse of the speed channel at a binding row); for
``c < 1`` the mean moves first, ``xi = clamp(min(xi0, (beta_U - beta_L) / (2 c)), 0)`` and
``y = clamp(y0, beta_L + c xi, beta_U - c xi)``. Both are the exact optimum (at ``c = 1`` both are optimal), with
any number of rows. Zero rows hold where ``b_j <= 0``.

This is the parallel-row program of :mod:`.native_parallel_rows` in the special case ``u = e_i``, its lines of
one slope per side, so no pairwise crossings are needed: about 40 tensor operations for the whole batch
whatever ``J``, against the general closed form's selection among ``O(max_rows^2)`` candidates and its
certificate. :class:`~.native_parallel_rows.ParallelRows` serves it first when no derivative is wanted
(gaussian form); instances outside it (rows on two channels, contradicting rows that need slack, the paper
form) go to the general closed form. With derivatives wanted it does not run, so they are those of the
general stages (the single-channel structure would miss changes of ``A`` off the channel).
"""

from __future__ import annotations

import torch

from .native_common import Candidate

__all__ = ["single_channel_candidates"]


def single_channel_candidates(A: torch.Tensor, b: torch.Tensor, mu0: torch.Tensor, P0: torch.Tensor, c: torch.Tensor, *,
                              feas_tol: float) -> Candidate | None:
    """The exact optimum of every instance whose rows all act on one channel and hold together without slack
    (module docstring); ``found`` marks those, the others get the nominal point (not certified).

    Args:
        A: ``(B, J, m)``.
        b: ``(B, J)``.
        mu0: ``(B, m)``.
        P0: ``(B, m, m)``.
        c: ``(B,)``, positive.
        feas_tol: relative tolerance of the zero rows' test ``b_j <= 0``.

    Returns:
        :class:`~.native_common.Candidate` (``cost`` None), zero slack everywhere; None where no instance has its
        rows on one channel (known on the host: one synchronisation).
    """
    B, J, m = A.shape
    on = (A != 0).any(1)  # (B, m): the channels some row weighs
    single = on.sum(-1) <= 1  # (B,): one channel (or none: every row zero)
    if not bool(single.any()):  # the one host synchronisation
        return None
    k = (A * on.unsqueeze(1)).sum(-1)  # (B, J): a_j = k_j e_i
    zero = k == 0
    beta = b / torch.where(zero, 1.0, k)
    lo = torch.where(k > 0, beta, -torch.inf).amax(-1)  # (B,) beta_L
    hi = torch.where(k < 0, beta, torch.inf).amin(-1)  # (B,) beta_U
    ok = single & (~zero | (b <= feas_tol * (1.0 + b.abs()))).all(-1) & (lo <= hi)
    y0 = (mu0 * on).sum(-1)
    row = (P0 * on.unsqueeze(-1)).sum(1)  # (B, m): row i of P0
    xi0 = torch.linalg.vector_norm(row, dim=-1)
    shrink = c >= 1.0
    xi = torch.where(shrink, torch.minimum((y0 - lo) / c, (hi - y0) / c), (hi - lo) / (2.0 * c))
    xi = torch.minimum(xi, xi0).clamp_min(0.0)
    cx = torch.where(shrink, 0.0, c * xi)
    y = torch.maximum(torch.minimum(y0, hi - cx), lo + cx)
    ok = ok & torch.isfinite(y) & torch.isfinite(xi)
    y = torch.where(ok, y, y0)
    xi = torch.where(ok, xi, xi0)
    mean = mu0 + on * (y - y0).unsqueeze(-1)
    f = torch.where(xi0 > 0, xi / torch.where(xi0 > 0, xi0, 1.0), 1.0)  # row i of P0 scaled by xi / xi0
    scale = P0 * torch.where(on, f.unsqueeze(-1), 1.0).unsqueeze(-1)
    return Candidate(mean, scale, torch.zeros_like(b), ok)
