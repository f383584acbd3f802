r"""Closed-form solutions of the safe-distribution program with at most one active row (any rows).

(Parallel rows, any number of them active and with slack, have their own closed form:
:mod:`.native_parallel_rows`.)

For one row ``a`` (dropping ``j``) with ``v = P0^T a``, ``r0 = ||v||`` and deficit
``delta = c r0 - (a^T mu0 - b)`` (gaussian) or ``c r0^2 - (a^T mu0 - b)`` (paper), the program of eq.
``convex_opt`` restricted to that row buys margin from three sources (``D = P - P0``, ``d = mu - mu0``):

* the **scale**: the least ``||D||_F`` with ``D^T a = w`` is ``||w|| / ||a||`` (``D = a w^T / ||a||^2``),
  so shrinking ``r = ||P^T a||`` from ``r0`` costs ``(r0 - r) / ||a||`` and gains ``c (r0 - r)``
  (gaussian: constant rate ``c ||a||``, capacity ``c r0``) or ``c (r0^2 - r^2)`` (paper: marginal rate
  ``2 c r ||a||``, decreasing as ``r`` shrinks);
* the **mean**: the least ``||d||_1`` with ``a^T d = x`` is ``x / ||a||_inf`` along ``k* = argmax |a_k|``
  (rate ``||a||_inf``, unlimited);
* the **slack**: rate ``1 / rho``, unlimited.

A convex problem with linear-rate sources is solved greedily by rate. Of the two unlimited sources only
the better, ``R = max(||a||_inf, 1/rho)``, is used. Gaussian: the scale goes first, to its capacity,
iff ``c ||a|| > R`` (for ``c >= 1`` and ``rho ||a||_inf > 1`` always, since ``||a||_2 >= ||a||_inf``).
Paper: the scale shrinks while its marginal rate exceeds ``R``, i.e. down to
``r* = R / (2 c ||a||)`` (if ``r* < r0``), or less far if the deficit is covered first:
``r = sqrt(r0^2 - delta / c)``; the rest goes to the better unlimited source.

A candidate solved for row ``j`` alone is optimal for a relaxation, so its cost is a lower bound; if
it satisfies every other row it is the global optimum (the other rows' multipliers are zero in the KKT
system). Rows with ``a_j = 0`` decouple: they need the slack ``max(0, b_j)`` whatever the rest does.
The no-change point ``(mu0, P0)`` is the candidate of any satisfied row (zero deficit), so an instance
with every row satisfied needs no separate test.

Cost: about 120 tensor operations (views included) for the whole batch whatever ``J`` (the ``J`` candidates and their
``J x J`` cross-checks are batched tensors ``(B, J)`` and ``(B, J, J)``), the feasibility test under
``torch.no_grad`` (it selects, it is not differentiated), and the selected candidate assembled by
products with a one-hot of the choice rather than gathers.
"""

from __future__ import annotations

import torch

from .native_common import Candidate, Prior, Stage, constant_cache, feasible_completion, objective, tolerances

__all__ = ["SingleRow", "single_row_candidates"]


def single_row_candidates(
    A: torch.Tensor,
    b: torch.Tensor,
    mu0: torch.Tensor,
    P0: torch.Tensor,
    c: torch.Tensor,
    *,
    form: str,
    rho: float,
    feas_tol: float,
):
    """Best single-row (or no-change) candidate per instance, and whether it is provably optimal.

    Args:
        A: ``(B, J, m)``.
        b: ``(B, J)``.
        mu0: ``(B, m)``.
        P0: ``(B, m, m)``.
        c: ``(B,)``.
        form: ``"gaussian"`` or ``"paper"``.
        rho: slack penalty.
        feas_tol: relative tolerance of the test "the candidate satisfies the other rows".

    Returns:
        :class:`~.native_common.Candidate`: ``mean (B, m)``, ``scale (B, m, m)``, ``slack (B, J)`` of the
        selected candidate (differentiable, finite for every instance; the slack is the selected row's alone)
        and ``found (B,)`` bool: a candidate satisfies all rows, hence is optimal.
    """
    B, J, m = A.shape
    dtype, device = A.dtype, A.device
    paper = form == "paper"
    # floor of the square roots: sqrt(0) has an infinite derivative; the floor (1e-154 in float64) is
    # far below any rounding of the data and has zero derivative, which is the subgradient used at 0
    tiny = torch.finfo(dtype).tiny
    inv_rho = 1.0 / rho
    # Batch-innermost layout: every tensor below is (..., B) with B contiguous, so broadcasting over
    # rows and coordinates and the sums over m are plain vectorised loops over the batch (with B in
    # front, the size-m and size-J inner loops of a (B, J, m) layout cost more than the arithmetic).
    a = A.permute(1, 2, 0).contiguous()  # (J, m, B)
    bt = b.mT.contiguous()  # (J, B)
    mu = mu0.mT.contiguous()  # (m, B)
    P = P0.permute(1, 2, 0).contiguous()  # (m, m, B), P[k, l] = P0[:, k, l]

    an2 = a.square().sum(1)  # (J, B) ||a_j||^2
    live = an2 > 0  # zero rows decouple
    an2s = torch.where(live, an2, 1.0)
    an = an2s.sqrt()
    ainf, kstar = a.abs().max(1)  # (J, B); ties among |a_jk| are resolved by the lowest index
    v = (a.unsqueeze(2) * P).sum(1)  # (J, m, B): v_j = P0^T a_j
    r0sq = v.square().sum(1)
    r0 = r0sq.clamp_min(tiny).sqrt()
    Amu0 = (a * mu).sum(1)  # (J, B)
    spread0 = c * (r0sq if paper else r0)
    deficit = (spread0 - Amu0 + bt).clamp_min(0.0)  # (J, B) margin to buy for row j alone

    use_mean = ainf > inv_rho  # else the slack is the cheaper unlimited source
    rate = ainf.clamp_min(inv_rho)  # R
    if paper:
        # interior optimum of the scale: marginal rate 2 c r ||a|| falls to R at r* = R / (2 c ||a||)
        rstar = rate / ((2.0 * c) * an)
        cap = torch.where(live & (rstar < r0), c * (r0sq - rstar.square()), 0.0)
        gain = torch.minimum(deficit, cap)
        # r0 - r with r = sqrt(r0^2 - gain / c), written without cancellation
        g_c = gain / c
        r = (r0sq - g_c).clamp_min(tiny).sqrt()
        shrink = g_c / (r0 + r)
    else:
        # the scale is used iff its rate c ||a|| beats R (deficit >= 0, so min() is the capped gain)
        gain = torch.minimum(deficit, torch.where(live & (c * an > rate), spread0, 0.0))
        shrink = gain / c
    rest = deficit - gain
    x = torch.where(use_mean, rest, 0.0)  # a_j^T d
    s_row = rest - x
    cost = x / rate + shrink / an + rho * s_row  # (J, B) relaxation optimum

    # Candidate j: d_j = e_{k*} sgn(a_jk*) x / ||a||_inf = e_{k*} a_jk* x / R^2 (R = ||a||_inf where x > 0),
    # D_j = -f_j a_j v_j^T with f_j = shrink / (r0 ||a||^2) (zero where nothing shrinks).
    onehot_k = kstar.unsqueeze(1) == torch.arange(m, device=device).unsqueeze(-1)  # (J, m, B)
    Dm = (a * onehot_k) * (x / rate.square()).unsqueeze(1)  # (J, m, B)
    f = shrink / (r0 * an2s)  # (J, B)

    with torch.no_grad():  # the test selects a candidate; it is not differentiated
        # Other rows i under candidate j: a_i^T mu_j and P_j^T a_i = v_i - f_j (a_j . a_i) v_j.
        lhs = Amu0 + (Dm.unsqueeze(1) * a).sum(2)  # (Jc, Jr, B)
        fAA = f.unsqueeze(1) * (a.unsqueeze(1) * a).sum(2)  # (Jc, Jr, B) f_j a_j . a_i
        w = v - fAA.unsqueeze(2) * v.unsqueeze(1)  # (Jc, Jr, m, B)
        wsq = w.square().sum(2)
        spread = c * (wsq if paper else wsq.sqrt())
        # rows skipped by the test (the candidate's own row, zero rows) get an infinite tolerance
        tol = torch.where(live, feas_tol * (1.0 + bt.abs() + Amu0.abs() + spread0), torch.inf)
        resid = lhs - spread + ((tol - bt) + _own_row(J, dtype, device))  # (Jc, Jr, B), >= 0: row i holds
        cand_ok = (resid.amin(1) >= 0) & live  # (Jc, B)
        # Any feasible candidate is optimal; the largest cost (a lower bound on the optimum) is picked
        # so that a tolerance-accepted candidate is the least relaxed one.
        best, jsel = torch.where(cand_ok, cost, -1.0).max(0)  # (B,); ties -> lowest index
        # No live row at all: (mu0, P0) with the decoupled slack is optimal (candidate 0 is then
        # the no-change point: a zero row moves neither the mean nor the scale).
        optimal = (best >= 0) | (an2.amax(0) == 0)
        sel = (jsel == torch.arange(J, device=device).unsqueeze(-1)).to(dtype)  # (J, B) one-hot

    mean = mu + (sel.unsqueeze(1) * Dm).sum(0)  # (m, B)
    g = (sel * f).unsqueeze(1) * a  # (J, m, B)
    scale = P - (g.unsqueeze(2) * v.unsqueeze(1)).sum(0)  # (m, m, B): P0 - f_j a_j v_j^T, selected j
    # Zero rows: s_j = max(0, b_j - a_j^T mu), written in a_j so that the derivative with respect to
    # a_j is -mu (the spread term's value and derivative vanish at a_j = 0 in both forms: the paper
    # form is smooth there, the gaussian one takes the zero subgradient of ||P^T a||).
    zero_slack = (bt - (a * mean).sum(1)).clamp_min(0.0)
    slack = torch.where(live, sel * s_row, zero_slack)
    return Candidate(mean.mT.contiguous(), scale.permute(2, 0, 1).contiguous(), slack.mT.contiguous(), optimal)


@constant_cache(64)
def _own_row(J: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``(J, J, 1)``: ``+inf`` on the diagonal (candidate j satisfies its own row by construction), 0 off it."""
    eye = torch.eye(J, dtype=torch.bool, device=device).unsqueeze(-1)
    return torch.zeros((), dtype=dtype, device=device).masked_fill(eye, torch.inf)


class SingleRow(Stage):
    """Per row, the optimum with that row alone (module docstring); certified where it satisfies every other
    row. Where it does not, the fixed-shape modes make the point feasible with slack and cost it."""

    name = "single row"
    whole_batch = True

    def solve(self, solver, data, prior: Prior, *, fixed: bool) -> Candidate:
        A, b, mu0, P0, c = data
        cand = single_row_candidates(A, b, mu0, P0, c, form=solver.form, rho=solver.slack_penalty, feas_tol=tolerances(A.dtype)[0])
        if not fixed:
            return cand
        slack = torch.where(cand.found[:, None], cand.slack, feasible_completion(A, b, cand.mean, cand.scale, c, form=solver.form))
        with torch.no_grad():
            cost = objective(cand.mean, cand.scale, slack, mu0, P0, solver.slack_penalty)
        return Candidate(cand.mean, cand.scale, slack, cand.found, cost)
