r"""The safe-distribution program when the scale collapses along one row: closed form, ``m = 2``, gaussian form.

Near an obstacle, a robot with relative degree two (the double integrator, the dynamic unicycle) meets
programs whose CBF row is violated at the nominal: the mean has to move. Buying margin through the scale
costs ``1 / (c ||a||)`` per unit, through the mean at least ``1 / ||a||_inf``; with ``c = 2.88 > 1`` the
scale goes first, down to ``P^T a = 0``, and the mean moves the rest of the way, to the row's boundary
``a^T mu = b`` (every sample on it). Meanwhile a limit row, or a second obstacle's row, binds: these are
the programs no earlier stage covers (two non-parallel rows active, the mean moving). Measured on MPPI-CBF
rollouts of both models with limit rows (``scripts/step_times.py``), every program that reached the
interior point had this structure: one active row with ``P^T a = 0``.

**The reduced program.** Fix the collapsed row ``a`` and let ``n`` be the unit normal of ``a`` (``m = 2``:
``n = (-a_2, a_1) / ||a||``). ``P^T a = 0`` says ``P = n w^T``; every other row sees the scale through
``||P^T a_i|| = |n^T a_i| ||w||`` and the objective is ``||P - P_0||_F^2 = C + ||P_0^T n - w||^2`` with
``C = ||P_0||_F^2 - ||P_0^T n||^2``, so the best ``w`` of a given norm ``t`` is ``t P_0^T n / t_0``
(``t_0 = ||P_0^T n||``) and the program becomes one in ``(d, t) = (mu - mu_0, ||w||)``:

.. math::

    \min_{d,\ 0 \le t \le t_0}\ \|d\|_1 + \sqrt{C + (t_0 - t)^2}
    + \rho \textstyle\sum_i \max(0, -(a_i^\top d + e_i - c\,|n^\top a_i|\,t)) ,

with ``e_i = a_i^T mu_0 - b_i`` and ``n^T a = 0`` for the collapsed row itself (every row may take slack:
a robot whose limits keep it from the boundary). For fixed ``t`` this is a piecewise-linear program in
``d`` in the plane: its optimum lies on a vertex of the arrangement of the rows' lines ``a_i^T d = c |n^T
a_i| t - e_i`` and the two axes (where ``|d|_1`` and the slack terms change slope), so it is one of the
pairwise intersections ``d(t) = d_0 + d_1 t``, affine in ``t``. Along one candidate the cost is convex in
``t`` and piecewise ``alpha + s t + sqrt(C + (t_0 - t)^2)`` between the breakpoints where a component of
``d(t)`` or a row's margin crosses zero; its minimiser is a breakpoint (the ends ``0`` and ``t_0``
included) or a stationary point ``t = t_0 - s sqrt(C / (1 - s^2))`` (``0 <= s < 1``) of one piece. All of
them are evaluated exactly, for every pair of lines and each of the two rows of least normalised margin at
``(mu_0, P_0)`` as the collapsed one; the least cost over the lot is the reduced program's optimum.

**Certificate.** The reduced program is the full one restricted to a structure, so its optimum is the full
program's only when the structure is right: :func:`kkt_certificate` checks the KKT conditions of the full
program at the point (any point, any ``m``): multipliers ``lambda`` of the active rows and, for the rows
with ``P^T a_j = 0`` (the cone's vertex), subgradients ``u_j = c lambda_j v_j``, ``||v_j|| <= 1``, solved by
least squares from stationarity in ``P`` and in the moving coordinates of the mean, then ``0 <= lambda <=
rho`` (``lambda_j = rho`` where the slack is used), ``|A^T lambda|_k <= 1`` on the coordinates that stay,
``||u_j|| <= c lambda_j`` and the residual at rounding level. A certified point is the global optimum (the
program is convex); the others go on to the interior point.

**Derivatives.** The same computation carries the data's autograd graph where the inputs require grad, and
the selection (the collapsed row, the pair of lines, the point along the candidate: ``argmin`` and the sort
of the breakpoints) picks one structure, so the derivative is that of the selected structure's formulas:
the collapsed row's normal ``n``, the vertex ``d(t) = d_0 + d_1 t`` of its two lines, and ``t`` either a
breakpoint (a crossing ``-v_0 / v_1``, ``0`` or ``t_0``) or the stationary point of its piece, whose slope
is computed from the signs at the piece's midpoint (detached), not as a difference quotient across the
piece's kinked ends. With respect to every input, ``A`` included (no structure is assumed of it); where the
active set changes it is the one-sided derivative of the structure selected (central differences:
``tests/test_native_collapse.py``). The ordering of the rows and the certificate take no derivative. Runs in
float64 whatever the input dtype; results are cast back.
"""

from __future__ import annotations

import torch

from ..threads import lapack
from .native_common import Candidate, Prior, Stage, pairs, pressing_order, tolerances

__all__ = ["CollapsedRow", "collapse_candidates", "kkt_certificate"]


MAX_ACTIVE = 8  # active rows the certificate takes (m = 2: more are degenerate; such points are refused)


@torch.no_grad()
def kkt_certificate(A, b, mu0, P0, c, mean, scale, slack, *, rho: float, feas_tol: float) -> torch.Tensor:
    r"""``(B,)`` bool: ``(mean, scale, slack)`` satisfies the KKT conditions of the full program (gaussian form).

    The Lagrangian ``||mu - mu0||_1 + ||P - P0||_F + rho sum s - sum_j lambda_j (a_j^T mu - b_j + s_j - c
    ||P^T a_j||)`` is stationary in ``P`` iff ``(P - P0) / ||P - P0||_F + sum_j c lambda_j a_j yhat_j^T +
    sum_{j collapsed} a_j u_j^T = 0`` (``yhat_j = P^T a_j / ||P^T a_j||``; at the vertex ``P^T a_j = 0``
    the subgradient ``a_j u_j^T`` with ``||u_j|| <= c lambda_j``), in the mean iff ``(A^T lambda)_k =
    sign(d_k)`` where ``d_k != 0`` and ``|(A^T lambda)_k| <= 1`` elsewhere, in the slack iff ``lambda_j <=
    rho`` with equality where ``s_j > 0``. The multipliers (of the active rows only: complementarity) are
    the least-squares solution of the equalities (a collapsed row that enters none of them gets the least
    multiplier its subgradient and, for an axis row, the mean's bound allow); the inequalities and the residual are then checked.
    Where the multipliers are not unique the least-squares choice may miss valid ones (and a point with
    more than :data:`MAX_ACTIVE` active rows is refused): a refusal, never a false certificate. A point with ``P = P0`` is not certified here (its stationarity in ``P`` is an
    inequality).
    """
    f64 = torch.float64
    A, b, mu0, P0, c, mean, scale, slack = (t.to(f64) for t in (A, b, mu0, P0, c, mean, scale, slack))
    B, J, m = A.shape
    tiny = torch.finfo(f64).tiny
    d, D = mean - mu0, scale - P0
    nD = D.flatten(1).norm(dim=-1)
    Y = A @ scale  # (B, J, m): row j is (P^T a_j)^T
    rn = Y.norm(dim=-1)
    an = A.norm(dim=-1)
    live = an > 0
    Amean = (A @ mean.unsqueeze(-1)).squeeze(-1)
    g = Amean - b + slack - c[:, None] * rn
    tol = feas_tol * (1.0 + b.abs() + Amean.abs() + c[:, None] * rn)
    # every row, zero rows included (0 >= b_j - s_j: their slack is max(0, b_j))
    feasible = (g >= -tol).all(-1) & (slack >= -tol).all(-1)
    dead_ok = (live | (slack <= b.clamp_min(0.0) + tol)).all(-1)
    active = live & (g <= tol)
    uses_slack = slack > tol
    coll = active & (rn <= feas_tol * (1.0 + an * P0.flatten(1).norm(dim=-1, keepdim=True)))
    moving = d.abs() > feas_tol * (1.0 + mu0.abs())
    # only active rows carry multipliers: solve over the first MAX_ACTIVE of them (an instance with more is
    # not certified), so that the system's size does not grow with J
    Jc = min(J, MAX_ACTIVE)
    few = (active.sum(-1) <= Jc) & ~(uses_slack & ~active & live).any(-1) & dead_ok  # (slack beyond a tight row: not optimal)
    sel = torch.argsort((~active).to(torch.int8), dim=-1, stable=True)[:, :Jc]  # (B, Jc) active rows first
    A, Y, rn = A.gather(1, sel.unsqueeze(-1).expand(-1, -1, m)), Y.gather(1, sel.unsqueeze(-1).expand(-1, -1, m)), rn.gather(1, sel)
    active, coll, uses_slack = active.gather(1, sel), coll.gather(1, sel), uses_slack.gather(1, sel)
    J = Jc
    # unknowns x = (lambda (J), u (J, m)); equations: P (m^2) and mean (m); lambda_j = rho where the slack
    # is used (known: moved to the right-hand side)
    yhat = Y / rn.clamp_min(tiny).unsqueeze(-1)
    col_lam = (c[:, None, None, None] * A.unsqueeze(-1) * yhat.unsqueeze(-2)).flatten(2)  # (B, J, m^2): vec(c a_j yhat_j^T)
    col_lam = torch.where(coll.unsqueeze(-1), 0.0, col_lam)
    eye_m = torch.eye(m, dtype=f64, device=A.device)
    col_u = (A[:, :, None, :, None] * eye_m[None, None, :, None, :]).flatten(3)  # (B, J, m [l], m^2): vec(a_j e_l^T)
    mean_rows = torch.where(moving[:, None, :], A, 0.0)  # (B, J, m): lambda_j's entries in the mean equations
    M_lam = torch.cat([col_lam, mean_rows], -1)  # (B, J, E): column of lambda_j
    M_u = torch.cat([col_u, col_u.new_zeros(B, J, m, m)], -1).flatten(1, 2)  # (B, J m, E)
    M = torch.cat([M_lam, M_u], 1).mT  # (B, E, U)
    fixed = active & uses_slack
    lam_fixed = torch.where(fixed, rho, 0.0).to(f64)
    rhs = torch.cat([-(D / nD.clamp_min(tiny)[:, None, None]).flatten(1), torch.where(moving, torch.sign(d), 0.0)], -1)
    rhs = rhs - (M_lam.mT @ lam_fixed.unsqueeze(-1)).squeeze(-1)
    free = torch.cat([active & ~fixed, coll.unsqueeze(-1).expand(B, J, m).flatten(1)], -1)  # (B, U)
    # least squares on the free columns, equilibrated (multipliers near rho beside subgradients near 1)
    M = torch.where(free.unsqueeze(1), M, 0.0)
    cn = M.norm(dim=1)  # (B, U)
    free = free & (cn > 0)
    Ms = M / torch.where(free, cn, 1.0).unsqueeze(1)
    H = Ms.mT @ Ms + torch.diag_embed(torch.where(free, 1e-14, 1.0))
    xs = lapack(torch.linalg.solve_ex, H, (Ms.mT @ rhs.unsqueeze(-1)))[0].squeeze(-1)
    x = torch.where(free, xs / torch.where(free, cn, 1.0), 0.0)
    res = ((M @ x.unsqueeze(-1)).squeeze(-1) - rhs).abs().amax(-1)
    lam, U = x[:, :J] + lam_fixed, x[:, J:].reshape(B, J, m)
    # a collapsed row in none of the mean's equations (a limit on a coordinate that stays) has its multiplier
    # bounded below by ||u_j|| / c and, on an axis row a_j = sigma |a_jk| e_k, by |(A^T lambda)_k| <= 1
    # (the others' share v_k on that coordinate): the least value that meets both
    unbound = coll & ~fixed & ~(moving[:, None, :] & (A != 0)).any(-1)
    on_axis = (A != 0).sum(-1) == 1
    k_of = (A != 0).to(torch.int8).argmax(-1)  # (B, J) the coordinate of an axis row
    a_k = A.gather(-1, k_of.unsqueeze(-1)).squeeze(-1)
    v = (A.mT @ torch.where(unbound, 0.0, lam).unsqueeze(-1)).squeeze(-1)  # (B, m)
    lower = (-1.0 - torch.sign(a_k) * v.gather(1, k_of)) / a_k.abs().clamp_min(tiny)
    lam = torch.where(unbound, torch.maximum(U.norm(dim=-1) / c[:, None], torch.where(on_axis, lower, 0.0)), lam)
    stationary = res <= 1e-7
    signs = ((lam >= -1e-9) & (lam <= rho * (1.0 + 1e-9))).all(-1)
    vertex = ((U.norm(dim=-1) <= c[:, None] * lam + 1e-9) | ~coll).all(-1)
    stays = (((A.mT @ lam.unsqueeze(-1)).squeeze(-1).abs() <= 1.0 + 1e-9) | moving).all(-1)
    finite = torch.isfinite(x).all(-1) & torch.isfinite(scale).flatten(1).all(-1) & torch.isfinite(mean).all(-1)
    return feasible & few & stationary & signs & vertex & stays & finite & (nD > feas_tol)


CHUNK_ENTRIES = 2**21  # per pass: the enumeration holds (chunk, pairs, points, rows) margins, O(K^4) per instance


def _chunk(K: int) -> int:
    """Instances per pass for a working set of ``K`` rows (``(K + 2)(K + 1) / 2`` pairs, ``2 K + 7`` points)."""
    return max(1, CHUNK_ENTRIES // ((K + 2) * (K + 1) // 2 * (2 * K + 7) * K))


def collapse_candidates(
    A, b, mu0, P0, c, *, rho: float, feas_tol: float, par_tol: float, rows: int = 2, max_rows: int = 5,
    adaptive: bool = True,
) -> Candidate:
    """The optimum of every instance with the scale collapsed along one of its ``rows`` rows of least
    normalised margin at ``(mu0, P0)`` (module docstring), and whether it is certified. ``m = 2``, gaussian
    form; differentiable where the inputs require grad (the derivative of the selected structure, module
    docstring).

    The enumeration costs ``O(K^4)`` per instance for ``K`` rows (pairs of lines, points along each, rows
    evaluated at each), so it runs on a working set: the ``max_rows`` rows of least normalised margin at
    ``(mu0, P0)`` (spread included); the point is certified against all ``J`` rows (a dropped row it violates
    is charged its slack and fails the certificate), and where a dropped row is violated, a further pass
    takes twice the rows, up to ``J``.

    Args:
        A: ``(B, J, 2)``.
        b: ``(B, J)``.
        mu0: ``(B, 2)``.
        P0: ``(B, 2, 2)``.
        c: ``(B,)``, positive.
        rho: slack penalty.
        feas_tol: relative feasibility tolerance of the certificate.
        par_tol: pairs of lines with ``|det| <= par_tol ||a_p|| ||a_q||`` are parallel (no vertex).
        rows: how many rows (least normalised margin first) are tried as the collapsed one, one after the
            other: the next only on the instances the last did not certify.
        max_rows: rows of the first working set.
        adaptive: gather the instances left by index for the next row and the next working set (a host
            synchronisation each); ``False``: the first working set only, every row tried on every instance
            (fixed shapes).

    Returns:
        :class:`~.native_common.Candidate` in the dtype of ``A``: where not
        ``found``, the best point found if any, else ``(mu0, P0)``, with the slack that makes it feasible.
    """
    if A.shape[-1] != 2:
        raise ValueError(f"A: the collapsed-row stage needs m = 2, got m = {A.shape[-1]}")
    dtype = A.dtype
    f64 = torch.float64
    A, b, mu0, P0, c = (t.to(f64) for t in (A, b, mu0, P0, c))
    B, J, _ = A.shape
    if B == 0:
        empty = torch.zeros(0, dtype=torch.bool, device=A.device)
        return Candidate(mu0.to(dtype), P0.to(dtype), b.new_zeros(0, J).to(dtype), empty, b.new_zeros(0).to(dtype))
    order = pressing_order(A, b, mu0, P0, c)  # (B, J) most pressing rows first (no derivative: a selection)
    data = (A, b, mu0, P0, c)

    def solve(idx, K, rank):
        """``mean, scale, ok`` of the instances ``idx`` on their ``K`` most pressing rows (in that order)."""
        sel = order.index_select(0, idx)[:, :K]
        sub = [t.index_select(0, idx) for t in data]
        sub[0] = sub[0].gather(1, sel.unsqueeze(-1).expand(-1, -1, 2))
        sub[1] = sub[1].gather(1, sel)
        n = _chunk(K)
        parts = [_collapse_point(*(t[i : i + n] for t in sub), rho=rho, par_tol=par_tol, rank=rank)
                 for i in range(0, idx.numel(), n)]  # fmt: skip
        return tuple(torch.cat(z) for z in zip(*parts))

    def finish(idx, mean, scale, ok):
        sub = [t.index_select(0, idx) for t in data]
        Ai, bi, mu0i, P0i, ci = sub
        Amean = (Ai @ mean.unsqueeze(-1)).squeeze(-1)
        g = Amean - bi - ci[:, None] * (Ai @ scale).norm(dim=-1)
        # the slack that makes the point feasible (margins within 1e-12 of the data count as met)
        slack = torch.where(g < -1e-12 * (1.0 + bi.abs() + Amean.abs()), -g, 0.0)
        with torch.no_grad():
            found = ok & kkt_certificate(*(t.detach() for t in (Ai, bi, mu0i, P0i, ci, mean, scale, slack)), rho=rho,
                                         feas_tol=feas_tol)  # fmt: skip
        return mean, scale, slack, found

    everyone = torch.arange(B, device=A.device)
    K = min(max_rows, J)
    mean, scale, slack, found = finish(everyone, *solve(everyone, K, 0))

    def more(K, rank, need):
        """The pass ``(K, rank)`` on the instances ``need`` (B,) bool, kept where it certifies."""
        nonlocal mean, scale, slack, found
        if adaptive:
            idx = need.nonzero().squeeze(-1)
            new = finish(idx, *solve(idx, K, rank))
            take = new[3]
            mean, scale, slack = (t.index_copy(0, idx[take], v[take]) for t, v in zip((mean, scale, slack), new[:3]))
            found = found.index_copy(0, idx[take], new[3][take])
        else:  # fixed shapes, no data-dependent indexing (compiled controllers)
            new = finish(everyone, *solve(everyone, K, rank))
            take = new[3] & need
            mean, scale, slack = (torch.where(take.view(-1, *([1] * (v.dim() - 1))), v, t) for t, v in zip((mean, scale, slack), new[:3]))
            found = found | take

    for rank in range(1, min(rows, K)):  # the next row as the collapsed one, where not yet certified
        if adaptive and bool(found.all()):
            break
        more(K, rank, ~found)
    while adaptive and K < J:  # a larger working set where the best point violates a dropped row
        need = ~found & (slack.detach().gather(1, order[:, K:]) > 0).any(-1)
        if not bool(need.any()):
            break
        K = min(J, 2 * K)
        for rank in range(min(rows, K)):
            more(K, rank, need & ~found)
            if not bool((need & ~found).any()):
                break
    with torch.no_grad():
        cost = (mean - mu0).abs().sum(-1) + (scale - P0).flatten(1).norm(dim=-1) + rho * slack.sum(-1)
    return Candidate(mean.to(dtype), scale.to(dtype), slack.to(dtype), found, cost.to(dtype))


def _collapse_point(A, b, mu0, P0, c, *, rho: float, par_tol: float, rank: int):
    """``mean, scale`` of the reduced program's optimum with row ``rank`` collapsed (the rows come sorted
    by :func:`~.native_common.pressing_order`), and ``(B,)`` whether a candidate exists (float64 in and out)."""
    f64 = torch.float64
    B, J, m = A.shape
    dev = A.device
    tiny = torch.finfo(f64).tiny
    Amu0 = (A @ mu0.unsqueeze(-1)).squeeze(-1)
    e = Amu0 - b  # (B, J) margin at the mean
    an = A.norm(dim=-1)
    live = an > 0
    R = 1
    cand = torch.full((B, 1), rank, dtype=torch.long, device=dev)  # (B, 1) the collapsed row
    a = A.gather(1, cand.unsqueeze(-1).expand(B, R, m))  # (B, R, 2) the collapsed row
    ok_row = an.gather(1, cand) > 0
    nvec = torch.stack([-a[..., 1], a[..., 0]], -1) / an.gather(1, cand).clamp_min(tiny).unsqueeze(-1)  # (B, R, 2)
    w0 = (nvec.unsqueeze(-2) @ P0.unsqueeze(1)).squeeze(-2)  # (B, R, 2) = P0^T n
    t0 = w0.norm(dim=-1)  # (B, R)
    C = (P0.square().sum((-1, -2))[:, None] - t0.square()).clamp_min(0.0)
    na = (nvec @ A.mT).abs()  # (B, R, J): |n^T a_i|
    # lines: the J rows and the two axes, a_l^T d = beta0 + beta1 t
    normals = torch.cat([A, torch.eye(2, dtype=f64, device=dev).expand(B, 2, 2)], 1)  # (B, L, 2)
    L = J + 2
    beta0 = torch.cat([-e, e.new_zeros(B, 2)], -1)[:, None, :].expand(B, R, L)
    beta1 = torch.cat([c[:, None, None] * na, na.new_zeros(B, R, 2)], -1)
    line_ok = torch.cat([live, live.new_ones(B, 2)], -1)
    ip, iq = pairs(L, dev)
    Np, Nq = normals[:, ip], normals[:, iq]  # (B, Q, 2)
    det = Np[..., 0] * Nq[..., 1] - Np[..., 1] * Nq[..., 0]  # (B, Q)
    pair_ok = (det.abs() > par_tol * Np.norm(dim=-1) * Nq.norm(dim=-1)) & line_ok[:, ip] & line_ok[:, iq]
    idet = torch.where(pair_ok, 1.0 / torch.where(pair_ok, det, 1.0), 0.0)[:, None, :]  # (B, 1, Q)

    def vertex(beta):  # (B, R, L) -> (B, R, Q, 2): the intersection of lines p and q for right-hand sides beta
        bp, bq = beta[..., ip], beta[..., iq]
        x = (Nq[:, None, :, 1] * bp - Np[:, None, :, 1] * bq) * idet
        y = (Np[:, None, :, 0] * bq - Nq[:, None, :, 0] * bp) * idet
        return torch.stack([x, y], -1)

    d0, d1 = vertex(beta0), vertex(beta1)  # d(t) = d0 + d1 t
    # every row's margin along the candidate, g0 + g1 t (the collapsed row's spread is 0); any row may take slack
    g0 = d0 @ A.mT.unsqueeze(1) + e[:, None, None, :]  # (B, R, Q, J)
    g1 = d1 @ A.mT.unsqueeze(1) - c[:, None, None, None] * na.unsqueeze(2)
    ok = pair_ok.unsqueeze(1) & ok_row.unsqueeze(-1)  # (B, R, Q)
    T0 = t0[..., None, None]

    def cross(v0, v1):  # zero of v0 + v1 t (0 where v1 = 0)
        nz = v1.abs() > tiny
        return torch.where(nz, -v0 / torch.where(nz, v1, 1.0), 0.0)

    def linear_part(t):  # |d(t)|_1 + rho sum_j max(0, -g_j(t)) at t (B, R, Q, P)
        dt = d0.unsqueeze(-2) + d1.unsqueeze(-2) * t.unsqueeze(-1)  # (B, R, Q, P, 2)
        g = g0.unsqueeze(-2) + g1.unsqueeze(-2) * t.unsqueeze(-1)  # (B, R, Q, P, J)
        return dt, dt.abs().sum(-1) + rho * torch.where(live[:, None, None, None, :], (-g).clamp_min(0.0), 0.0).sum(-1)

    # the breakpoints of the piecewise-linear part (a coordinate of d or a row's margin crosses zero) and the
    # ends, sorted; on each piece the part is linear (its slope from its values at the piece's ends)
    bp = torch.cat([torch.zeros_like(g0[..., :1]), T0.expand_as(g0[..., :1]), cross(d0, d1), cross(g0, g1)], -1)
    bp = torch.minimum(bp.clamp_min(0.0), T0).sort(-1).values  # (B, R, Q, N)
    width = bp[..., 1:] - bp[..., :-1]
    wide = width > tiny
    # each piece's slope from the signs at its midpoint: sum_k sign(d_k) d1_k - rho sum_{g_j < 0} g1_j (the
    # signs detached, so that a derivative of the slope is that of the piece's formula, not of a difference
    # quotient across its kinked ends)
    with torch.no_grad():
        mid = (0.5 * (bp[..., 1:] + bp[..., :-1])).unsqueeze(-1)
        d_mid = d0.unsqueeze(-2) + d1.unsqueeze(-2) * mid
        g_mid = g0.unsqueeze(-2) + g1.unsqueeze(-2) * mid
        sgn = d_mid.sign()  # (B, R, Q, N-1, 2)
        short = (live[:, None, None, None, :] & (g_mid < 0)).to(f64)  # (B, R, Q, N-1, J)
    slope = (sgn * d1.unsqueeze(-2)).sum(-1) - rho * (short * g1.unsqueeze(-2)).sum(-1)
    slope = torch.where(wide, slope, 0.0)
    # stationary point of slope t + sqrt(C + (t0 - t)^2): t = t0 - s sqrt(C / (1 - s^2)), 0 <= s < 1
    ok_s = wide & (slope >= 0) & (slope < 1)
    sq = torch.where(ok_s, slope, 0.0)
    # the root's argument guarded where it can vanish (C = 0: no spread off the collapsed row), so that a
    # discarded candidate's zero gradient does not meet the root's infinite derivative (a nan)
    Cs = C[..., None, None].expand_as(sq)
    live_s = ok_s & (Cs > 0)
    root = torch.where(live_s, Cs / (1.0 - sq.square()), 1.0).sqrt()
    stat = torch.where(ok_s, T0 - sq * torch.where(live_s, root, 0.0), bp[..., :-1])
    stat = torch.minimum(torch.maximum(stat, bp[..., :-1]), bp[..., 1:])
    pts = torch.cat([bp, stat], -1)  # (B, R, Q, P)
    dt, lin = linear_part(pts)
    cost = lin + (C[..., None, None] + (T0 - pts).square()).sqrt()
    cost = torch.where(ok.unsqueeze(-1) & torch.isfinite(cost), cost, torch.inf)
    best = cost.flatten(1).argmin(-1)  # (B,)
    any_ok = torch.isfinite(cost.flatten(1).gather(1, best[:, None]).squeeze(1))
    Q, T = ip.numel(), pts.shape[-1]
    r_idx = best // (Q * T)
    ar = torch.arange(B, device=dev)
    t = pts.flatten(1).gather(1, best[:, None]).squeeze(1)
    d = dt.flatten(1, 3)[ar, best]  # (B, 2)
    n, w, tz = nvec[ar, r_idx], w0[ar, r_idx], t0[ar, r_idx]
    scale = n.unsqueeze(-1) * (torch.where(tz > tiny, t / tz.clamp_min(tiny), 0.0)[:, None] * w).unsqueeze(-2)
    mean = torch.where(any_ok[:, None], mu0 + d, mu0)
    return mean, torch.where(any_ok[:, None, None], scale, P0), any_ok


class CollapsedRow(Stage):
    """The optimum with the scale collapsed along one of the rows of least normalised margin (module
    docstring), gaussian form, ``m = 2``, with or without gradient (the derivative of the selected
    structure); certified by :func:`kkt_certificate`. Compact mode gathers the instances left for the next
    row and the next working set (``adaptive``)."""

    name = "collapsed row"

    def applies(self, solver, *, grad_A: bool, track: bool) -> bool:
        return solver.form == "gaussian" and solver.m == 2

    def solve(self, solver, data, prior: Prior, *, fixed: bool) -> Candidate:
        feas_tol, par_tol = tolerances(data[0].dtype)
        return collapse_candidates(*data, rho=solver.slack_penalty, feas_tol=feas_tol, par_tol=par_tol, adaptive=not fixed)
