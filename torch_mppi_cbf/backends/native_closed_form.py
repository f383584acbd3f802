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
"""

from __future__ import annotations

import torch


def _safe(x: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """``x`` where ``ok``, else 1: a denominator whose unused branch has finite value and gradient."""
    return torch.where(ok, x, torch.ones_like(x))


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
    dtype = A.dtype
    paper = form == "paper"
    cB = c[:, None]  # (B, 1)

    an2 = A.square().sum(-1)  # (B, J) ||a_j||^2
    live = an2 > 0  # zero rows decouple
    an = _safe(an2, live).sqrt()
    absA = A.abs()
    ainf, kstar = absA.max(-1)  # (B, J); ties among |a_jk| are resolved by the lowest index
    sgn = torch.gather(A, -1, kstar.unsqueeze(-1)).squeeze(-1).sign()
    v = A @ P0  # (B, J, m): row j is (P0^T a_j)^T
    r0sq = v.square().sum(-1)
    r0_ok = r0sq > 0
    r0 = torch.where(r0_ok, _safe(r0sq, r0_ok).sqrt(), torch.zeros_like(r0sq))
    Amu0 = (A @ mu0.unsqueeze(-1)).squeeze(-1)
    spread0 = cB * (r0sq if paper else r0)
    deficit = (spread0 - Amu0 + b).clamp_min(0.0)  # (B, J) margin to buy for row j alone

    inv_rho = 1.0 / rho
    use_mean = ainf > inv_rho  # else the slack is the cheaper unlimited source
    rate = torch.where(use_mean, ainf, torch.full_like(ainf, inv_rho))  # R
    if paper:
        # interior optimum of the scale: marginal rate 2 c r ||a|| falls to R at r* = R / (2 c ||a||)
        rstar = rate / (2.0 * cB * an)
        cap = torch.where(live & (rstar < r0), cB * (r0sq - rstar.square()), torch.zeros_like(r0sq))
        gain = torch.minimum(deficit, cap)
        # r0 - r with r = sqrt(r0^2 - gain / c), written without cancellation
        rem = (r0sq - gain / cB).clamp_min(0.0)
        rem_ok = rem > 0
        r = torch.where(rem_ok, _safe(rem, rem_ok).sqrt(), torch.zeros_like(rem))
        shrink = torch.where(gain > 0, (gain / cB) / _safe(r0 + r, gain > 0), torch.zeros_like(gain))
    else:
        use_scale = live & (cB * an > rate)
        gain = torch.where(use_scale, torch.minimum(deficit, cB * r0), torch.zeros_like(deficit))
        shrink = gain / cB
    rest = deficit - gain
    x = torch.where(use_mean, rest, torch.zeros_like(rest))  # a_j^T d
    s_row = torch.where(use_mean, torch.zeros_like(rest), rest)
    cost = x / _safe(ainf, use_mean) + shrink / an + rho * s_row  # (B, J) relaxation optimum

    # Candidate j: d = e_{k*} sgn x / ||a||_inf, D = -(shrink / r0) a v^T / ||a||^2.
    dmag = torch.where(use_mean, sgn * x / _safe(ainf, use_mean), torch.zeros_like(x))  # (B, J)
    f = torch.where(r0_ok & live, shrink / (_safe(r0, r0_ok) * _safe(an2, live)), torch.zeros_like(shrink))
    # Other rows under candidate j: a_i^T mu_j and P_j^T a_i = v_i - f_j (a_j . a_i) v_j.
    Ak = torch.gather(A, -1, kstar.unsqueeze(1).expand(B, J, J)).mT  # (B, Jcand, Jrow) = a_i[k*_j]
    lhs = Amu0.unsqueeze(1) + Ak * dmag.unsqueeze(-1)  # (B, Jc, Jr)
    AAt = A @ A.mT  # (B, J, J) a_j . a_i
    w = v.unsqueeze(1) - (f.unsqueeze(-1) * AAt).unsqueeze(-1) * v.unsqueeze(2)  # (B, Jc, Jr, m)
    wsq = w.square().sum(-1)
    if paper:
        spread = cB.unsqueeze(-1) * wsq
    else:
        w_ok = wsq > 0
        spread = cB.unsqueeze(-1) * torch.where(w_ok, _safe(wsq, w_ok).sqrt(), torch.zeros_like(wsq))
    resid = lhs - b.unsqueeze(1) - spread  # (B, Jc, Jr)
    scale_ref = 1.0 + b.abs() + Amu0.abs() + spread0
    eye = torch.eye(J, dtype=torch.bool, device=A.device)
    ok_rows = (resid >= -feas_tol * scale_ref.unsqueeze(1)) | eye | ~live.unsqueeze(1)
    cand_ok = ok_rows.all(-1) & live  # (B, Jc)
    # No live row at all: (mu0, P0) with the decoupled slack is optimal.
    none_live = ~live.any(-1)
    # Any feasible candidate is optimal; the largest cost (a lower bound on the optimum) is picked
    # so that a tolerance-accepted candidate is the least relaxed one.
    score = torch.where(cand_ok, cost, torch.full_like(cost, -1.0))
    jsel = score.argmax(-1)  # (B,)
    optimal = cand_ok.any(-1) | none_live

    sel = jsel[:, None]
    d_sel = torch.gather(dmag, 1, sel).squeeze(1)
    k_sel = torch.gather(kstar, 1, sel).squeeze(1)
    f_sel = torch.gather(f, 1, sel)  # (B, 1)
    a_sel = torch.gather(A, 1, sel[..., None].expand(B, 1, m)).squeeze(1)  # (B, m)
    v_sel = torch.gather(v, 1, sel[..., None].expand(B, 1, m)).squeeze(1)
    onehot = torch.nn.functional.one_hot(k_sel, m).to(dtype)
    live_any = (~none_live).to(dtype)[:, None]
    mean = mu0 + live_any * d_sel[:, None] * onehot
    scale = P0 - (live_any * f_sel)[..., None] * a_sel[:, :, None] * v_sel[:, None, :]
    slack_sel = torch.gather(s_row, 1, sel)  # (B, 1)
    row_is_sel = torch.nn.functional.one_hot(jsel, J).to(torch.bool) & ~none_live[:, None]
    # Zero rows: s_j = max(0, b_j - a_j^T mu + spread_j(P)) = max(0, b_j), written in a_j so that the
    # derivative with respect to a_j is that of the smooth paper form (-mu) and, for the gaussian form,
    # uses the zero subgradient of ||P^T a|| at a = 0.
    Pa = (A @ scale)  # (B, J, m)
    pa2 = Pa.square().sum(-1)
    if paper:
        spread_sel = cB * pa2
    else:
        pa_ok = pa2 > 0
        spread_sel = cB * torch.where(pa_ok, _safe(pa2, pa_ok).sqrt(), torch.zeros_like(pa2))
    zero_slack = (b - (A @ mean.unsqueeze(-1)).squeeze(-1) + spread_sel).clamp_min(0.0)
    slack = torch.where(live, torch.where(row_is_sel, slack_sel.expand(B, J), torch.zeros_like(b)), zero_slack)
    return mean, scale, slack, optimal
