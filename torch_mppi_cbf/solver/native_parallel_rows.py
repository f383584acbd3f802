r"""Closed form of the safe-distribution program with parallel rows: any number of rows, either sign,
slack (infeasible instances) included.

**Reduction.** Let the rows be parallel, ``a_j = k_j u`` with ``||u||_2 = 1`` and signed ``k_j`` (all the
unicycle's rows are: ``A_j = [L_g h_j, 0]``, only the speed enters). Then the mean enters only through
``y = u^T mu`` and the scale only through ``r = ||P^T u||`` (``||P^T a_j|| = |k_j| r``). By Hoelder,
``||mu - mu0||_1 >= |y - y0| / ||u||_inf`` and ``||P - P0||_F >= ||(P - P0)^T u|| >= r0 - r``
(``y0 = u^T mu0``, ``r0 = ||v||``, ``v = P0^T u``), with equality for the moves

.. math::

    \mu = \mu_0 + e_{k^*} \frac{y - y_0}{u_{k^*}}\ \ (k^* = \arg\max_k |u_k|), \qquad
    P = P_0 - \Bigl(1 - \frac{r}{r_0}\Bigr) u v^\top ,

so the program is exactly the two-variable convex program, in ``xi = r^q`` (``q = 1`` gaussian,
``q = 2`` paper) and ``y``,

.. math::

    \min_{y,\ 0 \le \xi \le r_0^q}\ F(y, \xi) = \frac{|y - y_0|}{\|u\|_\infty} + r_0 - \xi^{1/q}
      + \rho \sum_j \bigl(b_j + c |k_j|^q \xi - k_j y\bigr)_+

(the optimal slack of row ``j`` is the positive part; increasing ``r`` beyond ``r0`` only costs).
``-xi^{1/q}`` is convex (linear for ``q = 1``), so ``F`` is convex, and piecewise linear in ``y``.

**Closed form.** Row ``j``'s zero-slack line is ``y = beta_j + gamma_j xi`` with ``beta_j = b_j / k_j``,
``gamma_j = c |k_j|^q / k_j``; add the line ``y = y0``. For fixed ``xi``, ``F`` is piecewise linear in ``y``
with kinks on these lines, so ``H(xi) = min_y F(y, xi) - (r0 - xi^{1/q})`` is attained on a line, and the
minimising line (hence ``H``, affine along it) changes only where two lines cross: ``H`` is polyhedral
convex with breakpoints among the pairwise crossings ``xi_pq``. The minimiser of the convex
``G(xi) = H(xi) + r0 - xi^{1/q}`` on ``[0, r0^q]`` is therefore a crossing, a bound, or (paper form only:
``-sqrt(xi)`` is strictly convex) a stationary point inside a piece of slope ``s > 0``,
``xi = 1 / (4 s^2)``. Evaluating ``F`` on every line at every such ``xi`` (``O(L^2)`` candidates for ``L``
lines, each ``O(L)``) and taking the least value is exact: the candidate set contains a minimiser.
The selection runs in float64 whatever the input dtype (the costs compared are of size
``rho * slack``, whose float32 rounding exceeds the differences between candidates).

**Rows used, certificate.** The direction ``u`` is that of the row of largest norm; the ``max_rows`` rows
parallel to it of least margin per unit norm at ``(mu0, P0)`` (``prefer``-red rows first) enter the
reduced program, the others (non-parallel rows included) are dropped. The reduced optimum is that of a relaxation, so if it
satisfies every dropped row (checked in the full space, relative tolerance ``feas_tol``) it is the
global optimum: ``found`` reports exactly that. Where it does not, the returned point is still
feasible (its slack covers the violated rows), just not certified.

**Derivatives.** The selected candidate is recomputed differentiably from its structure (which lines
and bound define it, which rows carry slack), so autograd gives the derivative of the active-set
equations. With respect to ``b, mu0, P0, c`` and to changes of ``A`` that keep the rows parallel it is
exact. When ``A`` requires grad, ``u`` is taken from a row that enters the structure, so the derivative
is exact in every direction of ``A`` when at most one row enters (the solution is then that row's
single-row closed form). When two or more rows enter (``grad_ok`` False), a change of ``A`` that breaks the
parallelism moves the solution off the rank-one family, which this derivative misses: callers that
need the derivative with respect to ``A`` solve those instances otherwise (see :mod:`.native`).
"""

from __future__ import annotations

import contextlib
import itertools
from typing import NamedTuple

import torch

from .native_common import Candidate, Prior, Stage, constant_cache, tolerances
from .native_separable import separable_candidates

__all__ = ["MoreParallelRows", "ParallelRows", "parallel_violations", "parallel_rows_candidates"]


class _Tables(NamedTuple):
    """Constant candidate layout for ``K`` kept rows (``L = K + 1`` lines; line 0 is ``y = y0``, line
    ``i >= 1`` the zero-slack line of kept row ``i - 1``).

    Breakpoints in ``xi``: ``0``, ``r0^q`` and the crossings of every pair ``p < q`` of lines,
    ``xi_pq = (beta_q - beta_p) / (gamma_p - gamma_q)``. Gaussian candidates: every line at ``xi = 0``,
    every line at ``xi = r0^q``, then every crossing on its first line. Paper: the breakpoints (the two
    bounds, then the crossings), each with every line.
    """

    p: torch.Tensor  # (n,) long: the pairs' lines
    q: torch.Tensor
    kind: torch.Tensor  # (P,) long: 0 xi = 0, 1 xi = r0^q, 2 crossing
    lp: torch.Tensor  # (P,) line of y
    l1: torch.Tensor  # (P,) the crossing's lines (0 where not a crossing)
    l2: torch.Tensor


@constant_cache(64)
def _tables(K: int, paper: bool, device: torch.device) -> _Tables:
    # plain Python, then one tensor per table (torch.compile traces this as constants)
    L = K + 1
    pairs = list(itertools.combinations(range(L), 2))
    bps = [(0, 0, 0), (1, 0, 0)] + [(2, p, q) for p, q in pairs]  # (kind, p, q)
    if paper:
        rows, lines = bps, [0] * len(bps)
    else:
        rows = [bps[0]] * L + [bps[1]] * L + bps[2:]
        lines = list(range(L)) * 2 + [p for p, _ in pairs]

    def long(x):
        return torch.tensor(x, dtype=torch.long, device=device)

    return _Tables(long([p for p, _ in pairs]), long([q for _, q in pairs]), long([r[0] for r in rows]), long(lines),
                   long([r[1] for r in rows]), long([r[2] for r in rows]))  # fmt: skip


def _select(k, b, inc, c, y0, r0sq, w, tol, *, paper: bool, rho: float, structure: bool):
    """The reduced program's minimiser and its structure (batch-last, float64; called without gradient).

    Args:
        k, b, inc, tol: ``(K, B)`` kept rows (``inc``: the row enters); ``c, y0, r0sq, w (B,)``.

    Returns:
        ``xi, y (B,)`` the minimiser; ``V (K, B)`` rows with positive slack; with ``structure``, the tuple
        ``kind (B,)`` (0: ``xi = 0``, 1: ``xi = r0^q``, 2: crossing of lines ``l1, l2``, 3: stationary
        point), ``lp, l1, l2 (B,)`` the lines (0: ``y = y0``, ``i >= 1``: kept row ``i - 1``) and
        ``sigma (B,)`` the sign of ``y - y0`` (else None).
    """
    K, B = k.shape
    L = K + 1
    T = _tables(K, paper, k.device)
    ke = k * inc  # rows that do not enter: (-1 + 0 xi - 0 y)_+ = 0, line y = y0
    ae = c * (ke.square() if paper else ke.abs())
    be = torch.where(inc, b, -1.0)
    ks = ke + ~inc
    xi0 = r0sq if paper else r0sq.sqrt()
    bet = torch.cat([y0[None], torch.where(inc, b / ks, y0)], 0)  # (L, B) the lines y = beta + gamma xi
    gam = torch.cat([torch.zeros_like(y0)[None], ae / ks], 0)
    rw = 1.0 / w

    def cost(X, Y):  # F - r0 at points (X, Y) (P, B), F = |y - y0| / w + r0 - xi^(1/q) + rho sum_j pen_j^+
        pen = torch.addcmul(torch.addcmul(be, ke, Y[:, None], value=-1.0), ae, X[:, None]).clamp_min_(0.0)
        root = X.sqrt() if paper else X
        return torch.addcmul(-root, (Y - y0).abs_(), rw).add_(pen.sum(1), alpha=rho)

    def ratio(num, den):  # xi = num / den in [0, r0^q]; parallel lines (den = 0) give a duplicate point
        return torch.minimum((num / den).nan_to_num_(0.0).clamp_min_(0.0), xi0)

    # the crossings of the pairs of lines, clamped to the bounds
    bp, gp = bet.index_select(0, T.p), gam.index_select(0, T.p)
    Xc = ratio(bet.index_select(0, T.q) - bp, gp - gam.index_select(0, T.q))
    if not paper:
        # F is piecewise linear: a minimiser is a vertex of the lines and the bounds
        X = torch.cat([torch.zeros_like(bet), xi0.expand(L, B), Xc], 0)
        Y = torch.cat([bet, torch.addcmul(bet, gam, xi0), torch.addcmul(bp, gp, Xc)], 0)
        best = cost(X, Y).min(0).indices[None]
        xi, y = X.gather(0, best)[0], Y.gather(0, best)[0]
        V = inc & (torch.addcmul(torch.addcmul(be, ke, y, value=-1.0), ae, xi) > tol)
        if not structure:
            return xi, y, V, None
        best = best[0]
        kind, lp, l1, l2 = T.kind[best], T.lp[best], T.l1[best], T.l2[best]
        return xi, y, V, (kind, lp, l1, l2, torch.sign(y - y0))
    # paper: every line at every breakpoint (for H), then the stationary point of each piece
    N = T.kind.numel()
    Xb = torch.cat([torch.zeros_like(xi0)[None], xi0[None], Xc], 0)  # (N, B) breakpoints
    Yb = torch.addcmul(bet, gam, Xb[:, None])  # (N, L, B): every line at every breakpoint
    Fb = cost(Xb[:, None].expand(N, L, B).reshape(N * L, B), Yb.view(N * L, B)).view(N, L, B)
    # H = min over lines of F + xi^(1/2) is affine between consecutive breakpoints, and
    # G = H + r0 - sqrt(xi) is stationary where its slope s equals 1 / (2 sqrt(xi))
    H = Fb.amin(1).add_(Xb.sqrt())
    xs, order = Xb.sort(0)
    Hs = H.gather(0, order)
    dx = xs[1:] - xs[:-1]
    slope = (Hs[1:] - Hs[:-1]) / dx
    xst = (0.25 / slope.square()).nan_to_num_(0.0)
    # outside its piece (or s <= 0) the stationary point is not a minimiser of the piece; clamped it
    # is a breakpoint, already a candidate
    xst = torch.where((slope > 0) & (xst > xs[:-1]) & (xst < xs[1:]), xst, 0.0)
    Ys = torch.addcmul(bet, gam, xst[:, None])  # (N - 1, L, B)
    Fs = cost(xst[:, None].expand(N - 1, L, B).reshape(-1, B), Ys.reshape(-1, B))
    best = torch.cat([Fb.view(N * L, B), Fs], 0).min(0).indices  # ties -> breakpoints first
    n, lp = best // L, best % L
    xi = torch.cat([Xb, xst], 0).gather(0, n[None])[0]
    y = torch.cat([Yb.view(N * L, B), Ys.reshape(-1, B)], 0).gather(0, best[None])[0]
    stat = n >= N
    n = n.clamp_max(N - 1)
    kind = torch.where(stat, 3, T.kind[n])
    l1, l2 = T.l1[n], T.l2[n]
    sigma = torch.sign(y - y0)
    V = inc & (torch.addcmul(torch.addcmul(be, ke, y, value=-1.0), ae, xi) > tol)
    # the stationary point from the analytic slope along line lp with the rows V carrying slack,
    # sigma gamma_lp / ||u||_inf + rho sum_V (a_j - k_j gamma_lp) (the difference quotient above only
    # located it)
    g = gam.gather(0, lp[None])[0]
    s = sigma * g * rw + rho * torch.where(V, ae - ke * g, 0.0).sum(0)
    xs = torch.where(stat, 0.25 / s.square(), xi)
    y = torch.where(stat, bet.gather(0, lp[None])[0] + g * xs, y)
    xi = xs
    return xi, y, V, (kind, lp, l1, l2, sigma) if structure else None


def parallel_rows_candidates(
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
    max_rows: int = 4,
    prefer: torch.Tensor | None = None,
    with_cost: bool = False,
) -> Candidate:
    """Optimum of the program over the rows parallel to its row of largest norm (module docstring).

    Args:
        A: ``(B, J, m)``.
        b: ``(B, J)``.
        mu0: ``(B, m)``.
        P0: ``(B, m, m)``.
        c: ``(B,)``.
        form: ``"gaussian"`` or ``"paper"``.
        rho: slack penalty.
        feas_tol: relative tolerance of the test "the point satisfies the dropped rows".
        par_tol: rows count as parallel to ``u`` when ``||a_j - (a_j^T u) u|| <= par_tol ||a_j||``.
        max_rows: at most this many rows enter the reduced program (``O(max_rows^3)`` work per instance).
        prefer: ``(B, J)`` bool, rows to keep before the others (a second pass gives the rows an earlier
            point violated), when ``J > max_rows``.
        with_cost: also return the objective value of the returned point.

    Returns:
        :class:`~.native_common.Candidate`: every instance gets a finite, feasible point (where not
        ``found``, its slack is the least that makes it feasible); ``cost`` (detached) only if asked for;
        ``grad_ok`` is None unless ``A`` requires grad, and then False where two or more rows enter the
        solution's structure (its derivative misses changes of ``A`` that break the parallelism: module
        docstring).
    """
    B, J, m = A.shape
    dtype, device = A.dtype, A.device
    paper = form == "paper"
    tiny = torch.finfo(dtype).tiny
    f64 = torch.float64
    grad_A = torch.is_grad_enabled() and A.requires_grad
    track = torch.is_grad_enabled() and any(t.requires_grad for t in (A, b, mu0, P0, c))
    # nothing is recorded when no input requires grad: the no-grad blocks are then skipped (each costs
    # about as much as an operation, and the time of this function is set by the number of operations)
    nograd = torch.no_grad if track else contextlib.nullcontext
    # batch-innermost layout, as in native_single_row
    a, bt, mu, P = _batch_last(A, b, mu0, P0)  # (J, m, B), (J, B), (m, B), (m, m, B)
    an2 = a.square().sum(1)  # (J, B)
    live = an2 > 0
    v = (a.unsqueeze(2) * P).sum(1)  # (J, m, B) v_j = P0^T a_j
    Amu0 = (a * mu).sum(1)
    with nograd():
        an2max, jd = an2.max(0)  # direction: the row of largest norm
    u = _unit_row(a, an2max, jd, tiny)  # (m, B)
    k = (a * u).sum(1)  # (J, B) a_j^T u
    y0 = (u * mu).sum(0)
    vu = (u.unsqueeze(1) * P).sum(0)  # (m, B) P0^T u
    r0sq = vu.square().sum(0)
    with nograd():
        w, kstar = u.abs().max(0)
        par = live & (torch.addcmul(a, k.unsqueeze(1), u, value=-1.0).square().sum(1) <= par_tol**2 * an2)
        tolb = bt.abs().mul_(feas_tol).add_(feas_tol)  # feas_tol (1 + |b_j|)
        if J > max_rows:  # keep the parallel rows of least margin per unit norm (reduced coordinates)
            ka = k.abs()
            tau = (k * y0 - bt - c * (ka.square() * r0sq if paper else ka * r0sq.sqrt())) / ka.clamp_min(tiny)
            if prefer is not None:
                tau = tau.masked_fill(prefer.T, -torch.inf)
            keep = tau.masked_fill(~par, torch.inf).topk(max_rows, dim=0, largest=False).indices  # (K, B)
            gk = lambda t: t.gather(0, keep)  # noqa: E731
        else:
            keep = None
            gk = lambda t: t  # noqa: E731
        to64 = (lambda t: t) if dtype == f64 else (lambda t: t.to(f64))  # noqa: E731
        xi_s, y_s, Vk, struct = _select(
            to64(gk(k)), to64(gk(bt)), gk(par), *(to64(t) for t in (c, y0, r0sq, w.clamp_min(tiny))),
            to64(gk(tolb)), paper=paper, rho=rho, structure=track,
        )  # fmt: skip
        V = Vk if keep is None else torch.zeros_like(live).scatter(0, keep, Vk)  # (J, B)

    multi = None
    if not track:
        xi, y = xi_s.to(dtype), y_s.to(dtype)
    else:
        kind, lp, l1, l2, sigma = struct
        sigma = sigma.to(dtype)  # selected in float64; the point is rebuilt in the input dtype
        with torch.no_grad():
            # lines -> rows (-1: the line y = y0); the rows that enter the structure
            lines = torch.stack([lp, torch.where(kind == 2, l1, 0), torch.where(kind == 2, l2, 0)], 0)  # (3, B)
            rows = lines - 1 if keep is None else torch.cat([torch.full_like(keep[:1], -1), keep], 0).gather(0, lines)
            inv = V | (torch.arange(J, device=device)[:, None, None] == rows).any(1)  # (J, B)
        if grad_A:  # u from a row of the structure: one-row structures are then exact in every direction of A
            with torch.no_grad():
                multi = inv.sum(0) >= 2
                row = torch.where(inv.any(0), inv.to(dtype).max(0).indices, jd)
                sgn = torch.sign(k.gather(0, row[None])[0])
                sgn = torch.where(sgn != 0, sgn, 1.0)
            u = _unit_row(a, an2.gather(0, row[None])[0], row, tiny) * sgn
            k = (a * u).sum(1)
            y0 = (u * mu).sum(0)
            vu = (u.unsqueeze(1) * P).sum(0)
            r0sq = vu.square().sum(0)
        # the selected candidate from its structure: xi = 0 | r0^q | crossing of lines l1, l2 | stationary
        ka = c * (k.square() if paper else k.abs())  # (J, B) coefficient of xi
        ks = torch.where(k != 0, k, 1.0)
        beta = torch.cat([y0[None], bt / ks], 0)  # (J + 1, B), line 0 first
        gamma = torch.cat([torch.zeros_like(y0)[None], ka / ks], 0)
        bl, gl = beta.gather(0, rows + 1), gamma.gather(0, rows + 1)  # (3, B): lines lp, l1, l2
        xi = (bl[2] - bl[1]) / torch.where(kind == 2, gl[1] - gl[2], 1.0)
        xi0 = r0sq if paper else r0sq.clamp_min(tiny).sqrt()
        xi = torch.where(kind == 1, xi0, torch.where(kind == 0, 0.0, xi))
        if paper:  # along line lp, rows V carrying slack: slope sigma gamma / ||u||_inf + rho sum_V (a - k gamma)
            uk = u.gather(0, kstar[None])[0].abs()
            slope = sigma * gl[0] / torch.where(uk > 0, uk, 1.0) + rho * torch.where(V, ka - k * gl[0], 0.0).sum(0)
            xi = torch.where(kind == 3, 0.25 / torch.where(kind == 3, slope, 1.0).square(), xi)
        y = bl[0] + gl[0] * xi
    # mean move e_{k*} (y - y0) / u_{k*} (u = 0 only where no row is live, and then y = y0)
    with nograd():
        ek = kstar == _arange(m, device)[:, None]  # (m, B) e_{k*}
    dy = (y - y0) / ((u * ek).sum(0) + (w == 0))
    d = ek * dy  # (m, B)
    # share of P0^T u removed, 1 - r / r0 (r0 = 0 forces r = 0, and then P0^T u = 0: no move)
    # (the floors: sqrt has an infinite derivative at 0; zero derivative is the subgradient used there)
    f = 1.0 - ((xi / r0sq.clamp_min(tiny)).clamp_min(tiny).sqrt() if paper else xi * r0sq.clamp_min(tiny).rsqrt())
    mean = mu0 + d.T
    scale = torch.addcmul(P0, (f * u).T.unsqueeze(-1), vu.T.unsqueeze(1), value=-1.0)

    # every row in the full space: margin a_j^T mean - b_j - c phi(P^T a_j), P^T a_j = v_j - f k_j P0^T u;
    # for a zero row the margin is a_j^T mean - b_j (the floor under the square root has zero derivative)
    wsq = torch.addcmul(v, (f * k).unsqueeze(1), vu, value=-1.0).square().sum(1)
    spread = c * (wsq if paper else wsq.clamp_min(tiny).sqrt())
    Amean = Amu0 + (a * d).sum(1)
    margin = Amean - bt - spread  # (J, B)
    with nograd():
        free = V | ~live  # rows whose slack is the positive part of -margin when certified
        tol = torch.add(tolb, Amu0.abs() + spread, alpha=feas_tol)
        found = ((margin + tol >= 0) | free).all(0)
        # slack: the rows V (and zero rows: max(0, b_j - a_j^T mean)) where certified, all violated rows otherwise
        keep_s = free | ~found
    slack = (-margin).clamp_min(0.0) * keep_s
    cost = None
    if with_cost:
        with torch.no_grad():
            cost = dy.abs() + f.abs() * r0sq.sqrt() + rho * slack.sum(0)
    return Candidate(mean, scale, slack.T.contiguous(), found, cost, None if multi is None else ~multi)


def solve_parallel_rows(solver, data, *, rows: int, prefer: torch.Tensor | None = None, with_cost: bool = False) -> Candidate:
    """:func:`parallel_rows_candidates` with the solver's options on ``rows`` rows (``prefer``: a further pass).

    A further pass's candidates take ``O(rows^3)`` memory per instance: with many rows it runs in chunks of
    at most ~2^24 candidate entries (the instances it serves are few: those the first pass left). With
    ``a_grad="parallel"`` the parallel-row derivative is accepted (``grad_ok`` None).
    """
    A = data[0]
    feas_tol, par_tol = tolerances(A.dtype)
    kw = dict(form=solver.form, rho=solver.slack_penalty, feas_tol=feas_tol, par_tol=par_tol, max_rows=rows, with_cost=with_cost)
    chunk = max(1, 2**24 // ((rows + 1) ** 2 * rows))
    if A.shape[0] <= chunk or prefer is None:
        r = parallel_rows_candidates(*data, prefer=prefer, **kw)
    else:
        parts = [parallel_rows_candidates(*(t[i : i + chunk] for t in data), prefer=prefer[i : i + chunk], **kw)
                 for i in range(0, A.shape[0], chunk)]  # fmt: skip
        r = Candidate(*(None if parts[0][k] is None else torch.cat([p[k] for p in parts]) for k in range(len(parts[0]))))
    return r if solver.a_grad == "exact" else Candidate(*r[:5])


@torch.no_grad()
def parallel_violations(A: torch.Tensor, violated: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: every row ``violated (B, J)`` is parallel to the row of largest norm (the direction of
    the parallel-row closed form), so that a pass with more rows can serve the instance."""
    par_tol = tolerances(A.dtype)[1]
    an2 = A.square().sum(-1)
    u = A.gather(1, an2.argmax(-1)[:, None, None].expand(-1, 1, A.shape[-1]))  # (B, 1, m)
    u = u / u.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(A.dtype).tiny)
    off = (A - (A * u).sum(-1, keepdim=True) * u).square().sum(-1) > par_tol**2 * an2
    return ~(violated & off).any(-1)


class ParallelRows(Stage):
    """The first stage: the parallel-row closed form on the ``max_rows`` parallel rows of least margin (module
    docstring), on every instance of every solve. Certified: a relaxation's optimum that satisfies the
    dropped rows."""

    name = "parallel rows"
    whole_batch = True

    def solve(self, solver, data, prior: Prior, *, fixed: bool) -> Candidate:
        tracked = torch.is_grad_enabled() and any(t.requires_grad for t in data)
        if fixed or tracked or solver.form != "gaussian":
            return solve_parallel_rows(solver, data, rows=solver.max_rows, with_cost=fixed)
        # compact mode, no derivative: the programs whose binding rows lie on the axes first (the unicycle's, the
        # limits of a robot away from the obstacles, none binding), in closed form (:mod:`.native_separable`);
        # the general closed form on the instances it leaves
        one = separable_candidates(*data, feas_tol=tolerances(data[0].dtype)[0])
        if bool(one.found.all()):
            return one
        rest = (~one.found).nonzero().squeeze(-1)
        return one.index_copy(rest, solve_parallel_rows(solver, tuple(t.index_select(0, rest) for t in data), rows=solver.max_rows))


class MoreParallelRows(Stage):
    """Further passes of the parallel-row closed form where ``J > max_rows``: twice the rows each time up to
    ``J``, the rows the first stage's point violated first (``prefer``), and, in compact mode, only where
    every such row is parallel to the closed form's direction (a violated row off it is one no pass can take,
    however many rows it keeps; the later stages serve those). The fixed-shape modes run one pass, with
    ``min(J, 2 max_rows)`` rows, on the interior point's buffer. Certified as the first pass."""

    name = "parallel rows, more rows"

    def applies(self, solver, *, grad_A: bool, track: bool) -> bool:
        return solver.J > solver.max_rows

    def solve(self, solver, data, prior: Prior, *, fixed: bool) -> Candidate | None:
        violated = prior.violated()
        if fixed:
            return solve_parallel_rows(solver, data, rows=min(solver.J, 2 * solver.max_rows), prefer=violated)
        K, out = solver.max_rows, None
        while K < solver.J:
            K = min(solver.J, 2 * K)
            hope = parallel_violations(data[0], violated)
            if out is not None:
                hope = hope & ~served
            if not bool(hope.any()):
                break
            hi = hope.nonzero().squeeze(-1)
            r = solve_parallel_rows(solver, tuple(t.index_select(0, hi) for t in data), rows=K, prefer=violated.index_select(0, hi))
            if out is None:  # the instances no pass takes keep the first stage's point
                out, found = prior.start_point(), torch.zeros_like(hope)
                grad_ok = None if r.grad_ok is None else torch.ones_like(hope)
            out = tuple(t.index_copy(0, hi, v) for t, v in zip(out, r[:3]))
            found = found.index_copy(0, hi, r.found)
            grad_ok = None if grad_ok is None else grad_ok.index_copy(0, hi, r.grad_ok)
            served = found if grad_ok is None else found & grad_ok
            if bool(served.all()):
                break
            violated = violated.index_copy(0, hi, r.slack > 0)
        return None if out is None else Candidate(*out, found, None, grad_ok)


@constant_cache(16)
def _arange(m: int, device: torch.device) -> torch.Tensor:
    return torch.arange(m, device=device)


def _onehot(idx: torch.Tensor, m: int, dtype: torch.dtype) -> torch.Tensor:
    """``(B, m)`` one-hot of ``idx (B,)`` (``torch.nn.functional.one_hot`` checks the range on the host)."""
    return (idx[:, None] == _arange(m, idx.device)).to(dtype)


def _unit_row(a: torch.Tensor, n2: torch.Tensor, row: torch.Tensor, tiny: float) -> torch.Tensor:
    """``(m, B)`` row ``row (B,)`` of ``a (J, m, B)``, of squared norm ``n2 (B,)``, normalised (zero for a zero row)."""
    J, m, B = a.shape
    return a.gather(0, row.view(1, 1, B).expand(1, m, B))[0] * n2.clamp_min(tiny).rsqrt()


def _batch_last(A, b, mu0, P0):
    """``a (J, m, B)``, ``b (J, B)``, ``mu0 (m, B)``, ``P0 (m, m, B)``: the batch-innermost layout."""
    return A.permute(1, 2, 0).contiguous(), b.mT.contiguous(), mu0.mT.contiguous(), P0.permute(1, 2, 0).contiguous()
