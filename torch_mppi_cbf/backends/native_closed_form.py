r"""Closed-form solutions of the safe-distribution program with at most one active row.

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

import functools

import torch


def closed_form_candidates(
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
        ``mean (B, m)``, ``scale (B, m, m)``, ``slack (B, J)`` of the selected candidate (differentiable,
        finite for every instance) and ``optimal (B,)`` bool: a candidate satisfies all rows.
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
    return mean.mT.contiguous(), scale.permute(2, 0, 1).contiguous(), slack.mT.contiguous(), optimal


@functools.lru_cache(maxsize=64)
def _own_row(J: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``(J, J, 1)``: ``+inf`` on the diagonal (candidate j satisfies its own row by construction), 0 off it."""
    eye = torch.eye(J, dtype=torch.bool, device=device).unsqueeze(-1)
    return torch.zeros((), dtype=dtype, device=device).masked_fill(eye, torch.inf)


def _batch_last(A, b, mu0, P0):
    """``a (J, m, B)``, ``b (J, B)``, ``mu0 (m, B)``, ``P0 (m, m, B)``: the batch-innermost layout."""
    return A.permute(1, 2, 0).contiguous(), b.mT.contiguous(), mu0.mT.contiguous(), P0.permute(1, 2, 0).contiguous()


def parallel_pair_candidates(
    A: torch.Tensor,
    b: torch.Tensor,
    mu0: torch.Tensor,
    P0: torch.Tensor,
    c: torch.Tensor,
    *,
    form: str,
    rho: float,
    feas_tol: float,
    par_tol: float,
):
    r"""Optimum with two active **parallel** rows, certified by its KKT multipliers (the second stage).

    Rows ``a_i = kappa a_j`` (the unicycle's rows ``[L_g h_j, 0]`` are all parallel) see the mean only
    through ``y = a_j^T mu`` and the scale only through ``r = ||P^T a_j||`` (``||P^T a_i|| = |kappa| r``).
    By Hoelder, ``||mu - mu0||_1 >= |y - y0| / ||a_j||_inf`` and ``||P - P0||_F >= (r0 - r) / ||a_j||``, both
    attained by the rank-one moves of the single-row candidates, so the problem with rows ``{i, j}`` alone
    is, exactly, the two-variable convex program

    .. math::

        \min_{y,\ 0 \le r \le r_0}\ \frac{|y - y_0|}{\|a_j\|_\infty} + \frac{r_0 - r}{\|a_j\|}
        \quad\text{s.t.}\quad y - b_j \ge c\,r^q,\qquad \kappa y - b_i \ge c\,|\kappa|^q r^q

    (``q = 1`` gaussian, ``q = 2`` paper; zero slack). With both rows active,
    ``r^q = (b_i - kappa b_j) / (c (kappa - |kappa|^q))`` and ``y = b_j + c r^q``. Stationarity
    ``(sigma / ||a||_inf, -1 / ||a||) = lambda_j grad g_j + lambda_i grad g_i`` (``sigma = sign(y - y0)``,
    ``M = c q r^{q-1}``) gives ``lambda_i = (1 / (||a|| M) - sigma / ||a||_inf) / (|kappa|^q - kappa)`` and
    ``lambda_j = sigma / ||a||_inf - kappa lambda_i``; ``0 <= lambda <= rho`` (dual feasibility, the bound
    from the slack), ``0 < r < r0`` and ``y != y0`` certify the optimum of the pair problem (KKT is
    sufficient for a convex program). A certified candidate that satisfies every other row is the global
    optimum (a relaxation's optimum that is feasible).

    The derivative of the candidate is that of the active-set equations restricted to data that keep the
    rows parallel, so the caller uses this stage only when ``A`` carries no gradient (the derivative with
    respect to ``b, mu0, P0, c`` is exact: these keep the rows parallel).

    Args:
        A: ``(B, J, m)``.
        b: ``(B, J)``.
        mu0: ``(B, m)``.
        P0: ``(B, m, m)``.
        c: ``(B,)``.
        form: ``"gaussian"`` or ``"paper"``.
        rho: slack penalty.
        feas_tol: relative tolerance of the test "the candidate satisfies every row".
        par_tol: rows count as parallel when ``||a_i - kappa a_j|| <= par_tol ||a_i||``.

    Returns:
        ``mean (B, m)``, ``scale (B, m, m)``, ``slack (B, J)`` of the best certified pair candidate and
        ``found (B,)`` bool (where False the outputs are a finite placeholder).
    """
    B, J, m = A.shape
    dtype, device = A.dtype, A.device
    paper = form == "paper"
    tiny = torch.finfo(dtype).tiny
    a, bt, mu, P = _batch_last(A, b, mu0, P0)
    an2 = a.square().sum(1)  # (J, B)
    live = an2 > 0
    an2s = torch.where(live, an2, 1.0)
    an = an2s.sqrt()
    ainf, kstar = a.abs().max(1)
    ainfs = torch.where(live, ainf, 1.0)
    v = (a.unsqueeze(2) * P).sum(1)  # (J, m, B)
    r0sq = v.square().sum(1)
    r0 = r0sq.clamp_min(tiny).sqrt()
    Amu0 = (a * mu).sum(1)
    spread0 = c * (r0sq if paper else r0)
    AA = (a.unsqueeze(1) * a).sum(2)  # (Jj, Ji, B) a_j . a_i (symmetric)

    # pair (j, i) along the direction a_j: a_i = kappa a_j
    kap = AA / an2s.unsqueeze(1)
    with torch.no_grad():
        off = (a - kap.unsqueeze(2) * a.unsqueeze(1)).square().sum(2)  # ||a_i - kappa a_j||^2
        eye = torch.eye(J, dtype=torch.bool, device=device).unsqueeze(-1)
        par = (off <= par_tol**2 * an2) & live & live.unsqueeze(1) & ~eye
    kq = kap.square() if paper else kap.abs()  # |kappa|^q
    den = kap - kq
    den_ok = den != 0
    rq = (bt - kap * bt.unsqueeze(1)) / (c * torch.where(den_ok, den, 1.0))  # r^q
    rq_ok = rq > 0
    r = rq.clamp_min(tiny).sqrt() if paper else rq
    r0j, anj, ainfj = r0.unsqueeze(1), an.unsqueeze(1), ainfs.unsqueeze(1)
    x = bt.unsqueeze(1) + c * rq - Amu0.unsqueeze(1)  # y - y0 (signed)
    shrink = r0j - r
    with torch.no_grad():
        M = (2.0 * c) * r if paper else c.expand_as(r)
        beta = 1.0 / (anj * torch.where(M > 0, M, 1.0))
        alpha = x.sign() / ainfj
        lam_i = (beta - alpha) / torch.where(den_ok, -den, 1.0)
        lam_j = alpha - kap * lam_i
        cert = par & den_ok & rq_ok & (r < r0j) & (x != 0)
        cert = cert & (lam_i >= 0) & (lam_j >= 0) & (lam_i <= rho) & (lam_j <= rho)

    # candidate (j, i): d = e_{k*} a_jk* x / ||a_j||_inf^2, D = -f a_j v_j^T
    onehot_k = kstar.unsqueeze(1) == torch.arange(m, device=device).unsqueeze(-1)  # (J, m, B)
    Dm = ((a * onehot_k) / ainfs.square().unsqueeze(1)).unsqueeze(1) * x.unsqueeze(2)  # (Jj, Ji, m, B)
    f = shrink / (r0j * an2s.unsqueeze(1))  # (Jj, Ji, B)
    with torch.no_grad():
        lhs = Amu0 + (Dm.unsqueeze(2) * a).sum(3)  # (Jj, Ji, Jk, B)
        g = f.unsqueeze(2) * AA.unsqueeze(1)  # f (a_j . a_k)
        w = v - g.unsqueeze(3) * v.unsqueeze(1).unsqueeze(1)  # (Jj, Ji, Jk, m, B)
        wsq = w.square().sum(3)
        spread = c * (wsq if paper else wsq.sqrt())
        tol = torch.where(live, feas_tol * (1.0 + bt.abs() + Amu0.abs() + spread0), torch.inf)
        ok = cert & ((lhs - spread + (tol - bt)).amin(2) >= 0)  # (Jj, Ji, B)
        cost = x.abs() / ainfj + shrink / anj
        best, psel = torch.where(ok, cost, -1.0).reshape(J * J, B).max(0)
        found = best >= 0
        sel = (psel == torch.arange(J * J, device=device).unsqueeze(-1)).to(dtype).reshape(J, J, B)

    mean = mu + (sel.unsqueeze(2) * Dm).sum((0, 1))  # (m, B)
    gsel = ((sel * f).sum(1)).unsqueeze(1) * a  # (J, m, B): sum over partners i of the selected f, per j
    scale = P - (gsel.unsqueeze(2) * v.unsqueeze(1)).sum(0)
    zero_slack = (bt - (a * mean).sum(1)).clamp_min(0.0)
    slack = torch.where(live, 0.0, zero_slack)
    return mean.mT.contiguous(), scale.permute(2, 0, 1).contiguous(), slack.mT.contiguous(), found
