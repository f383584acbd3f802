r"""Closed form of the gaussian safe-distribution program with axis-aligned rows, for ``m = 2``.

Action limits are rows along the coordinate axes (``+-e_k``), and so are the unicycle's CBF rows
(``[L_g h_j, 0]``). Two limits on different channels bind together whenever both channels saturate:
two active rows that are not parallel, which neither :mod:`.native_parallel_rows` nor
:mod:`.native_single_row` covers. This stage solves the program restricted to the rows that lie on an
axis exactly, any number of them active, slack included, and certifies the result against the other rows.

**Reduction.** A row on axis ``k`` is ``a_j = alpha_j e_k``. It sees the mean only through ``y_k = mu_k``
and the scale only through ``r_k = ||P^T e_k||``, the norm of row ``k`` of ``P``: the gaussian row reads
``alpha_j y_k - b_j + s_j >= c |alpha_j| r_k``. The mean's cost is separable, ``||mu - mu0||_1 =
sum_k |y_k - y_{0k}|``, and the least ``||P - P0||_F`` with given row norms ``r_k <= r_{0k}`` is
``||r_0 - r||_2`` (shrink each row along itself: ``P_k = P_{0k} r_k / r_{0k}``; by the triangle inequality
no move does better). So the program is exactly

.. math::

    \min_{0 \le r \le r_0}\ \sum_k V_k(r_k) + \|r_0 - r\|_2, \qquad
    V_k(r) = \min_y\ |y - y_{0k}| + \rho \textstyle\sum_{j \in k} (b_j + c |\alpha_j| r - \alpha_j y)_+ ,

where ``V_k`` is the value of axis ``k``'s parallel-row program with the scale's cost left out. As in
:mod:`.native_parallel_rows`, ``V_k`` is convex and piecewise linear in ``r``, with kinks among ``0``, ``r_{0k}``
and the crossings of the lines ``y = y_{0k}``, ``y = (b_j + c |alpha_j| r) / alpha_j``; between kinks the
minimising ``y`` is a line.

**Candidates** (``m = 2``). Let ``delta = r_0 - r``. At a minimiser each ``r_k`` is a kink of ``V_k`` or lies
inside a piece of slope ``s_k``, where stationarity reads ``s_k = delta_k / ||delta||``. Both inside a
piece only if ``||s|| = 1``, and then the cost is constant along the ray ``delta / ||delta||`` up to a kink
of one axis: a kink pair is optimal too. So a minimiser is among the kink pairs and the points with one
axis at a kink (``delta_l``) and the other inside a piece, ``delta_k = s_k delta_l / sqrt(1 - s_k^2)``
clamped to the piece (clamped, it is a kink: a candidate anyway). ``V_k`` is evaluated exactly on them
(at the kinks by every line, inside a piece by linear interpolation, exact there), and the least total
cost is a global minimiser of the reduced program. The selection runs in float64 whatever the input dtype
(as the parallel-row stage's, for the same reason: costs of size ``rho * slack``).

**Rows used, certificate.** Rows count as on axis ``k = argmax_l |a_jl|`` when
``||a_j - a_jk e_k|| <= par_tol ||a_j||``; per axis the ``max_rows`` of least margin per unit norm at
``(mu0, P0)`` enter, the others (and every row off the axes) are dropped. The reduced optimum is that of a
relaxation: where it satisfies the dropped rows (relative tolerance ``feas_tol``) it is the global optimum,
``found``. Elsewhere the returned point is feasible (its slack covers the violated rows), not certified.

**Derivatives.** The minimiser is recomputed from the selected candidate's structure (its kinks, lines and
pieces) with the data's autograd graph, so the derivative is that of the active-set equations, with
respect to ``b, mu0, P0, c`` and to changes of ``A`` that keep its rows on their axes (action limits never
move; the unicycle's zero entry is structural). A change of ``A`` off the axes moves the solution off this
family, which the derivative misses: :mod:`.native` does not use the stage when ``A`` requires grad and
``a_grad="exact"``.

Cost: about twice the operations of the parallel-row stage's first pass (735 against 394 profiler events, B = 1000),
for the whole batch whatever ``J``; with ``adaptive`` only as many rows per axis as the batch has (two for
action limits), which keeps the candidate tensors small.
"""

from __future__ import annotations

import torch

from .native_common import Candidate, Prior, Stage, pairs, tolerances

__all__ = ["AxisAligned", "axis_candidates"]


def _safe_div(num: torch.Tensor, den: torch.Tensor, ok: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
    """``num / den`` where ``ok`` else ``fill``, with a finite derivative everywhere."""
    return torch.where(ok, num / torch.where(ok, den, 1.0), fill)


def axis_candidates(
    A: torch.Tensor,
    b: torch.Tensor,
    mu0: torch.Tensor,
    P0: torch.Tensor,
    c: torch.Tensor,
    *,
    rho: float,
    feas_tol: float,
    par_tol: float,
    max_rows: int = 4,
    adaptive: bool = False,
) -> Candidate:
    """Optimum of the gaussian program over its axis-aligned rows (module docstring), ``m = 2``.

    Args:
        A: ``(B, J, 2)``.
        b: ``(B, J)``.
        mu0: ``(B, 2)``.
        P0: ``(B, 2, 2)``.
        c: ``(B,)``.
        rho: slack penalty.
        feas_tol: relative tolerance of the test "the point satisfies the dropped rows".
        par_tol: a row lies on axis ``k`` when ``||a_j - a_jk e_k|| <= par_tol ||a_j||``.
        max_rows: rows per axis entering the reduced program.
        adaptive: take only as many rows per axis as the batch has on one axis (at most ``max_rows``): one
            host synchronisation, and much less work for action limits (two rows per axis).

    Returns:
        :class:`~.native_common.Candidate` in the dtype of ``A``: every instance gets a finite, feasible point
        (where not ``found``, its slack is the least that makes it feasible), and its ``cost``.
    """
    B, J, m = A.shape
    if m != 2:
        raise ValueError(f"A: the axis-aligned closed form is for m = 2 controls, got m = {m}")
    dtype, device = A.dtype, A.device
    f64 = torch.float64
    A, b, mu0, P0, c = (t.to(f64) for t in (A, b, mu0, P0, c))
    tiny = torch.finfo(f64).tiny
    arange_m = torch.arange(m, device=device)

    with torch.no_grad():
        an2 = A.square().sum(-1)  # (B, J)
        live = an2 > 0
        amax, axis = A.detach().abs().max(-1)  # (B, J); ties -> lowest index
        aligned = live & (an2 - amax.square() <= par_tol**2 * an2)
        on = aligned.unsqueeze(1) & (axis.unsqueeze(1) == arange_m[:, None])  # (B, m, J)
    K = min(J, max_rows)
    if adaptive:
        K = max(1, min(K, int(on.sum(-1).amax())))
    L = K + 1
    alpha = A.gather(-1, axis.unsqueeze(-1)).squeeze(-1)  # (B, J) signed coefficient on the axis
    r0 = P0.square().sum(-1).clamp_min(tiny).sqrt()  # (B, m): norms of the rows of P0
    with torch.no_grad():
        ka = alpha.abs().clamp_min(tiny)
        tau = (alpha * mu0.gather(1, axis) - b) / ka - c[:, None] * r0.gather(1, axis)  # margin per unit norm
        top = torch.where(on, tau.unsqueeze(1), torch.inf).topk(K, dim=-1, largest=False)
        keep, inc = top.indices, torch.isfinite(top.values)  # (B, m, K)
    flat = keep.flatten(1)
    al = alpha.gather(1, flat).view(B, m, K)
    bk = b.gather(1, flat).view(B, m, K)
    ke = torch.where(inc, al, 0.0)  # void rows: (-1 + 0 r - 0 y)_+ = 0, line y = y0
    be = torch.where(inc, bk, -1.0)
    ge = c[:, None, None] * ke.abs()  # coefficient of r
    y0 = mu0  # (B, m)
    # lines: 0 is y = y0, line i >= 1 the zero-slack line of kept row i - 1 (void rows: y = y0 again)
    beta = torch.cat([y0.unsqueeze(-1), _safe_div(be, ke, inc).where(inc, y0.unsqueeze(-1))], -1)  # (B, m, L)
    gamma = torch.cat([torch.zeros_like(y0).unsqueeze(-1), _safe_div(ge, ke, inc)], -1)

    def cost_on_lines(r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``F_k`` of every line at ``r (B, m, N)``: ``(B, m, N, L)`` and the lines' ``y``."""
        Y = beta.unsqueeze(2) + gamma.unsqueeze(2) * r.unsqueeze(-1)  # (B, m, N, L)
        pen = (be[:, :, None, None, :] + ge[:, :, None, None, :] * r[..., None, None]
               - ke[:, :, None, None, :] * Y.unsqueeze(-1)).clamp_min(0.0).sum(-1)  # fmt: skip
        return (Y - y0[:, :, None, None]).abs() + rho * pen, Y

    # kinks of V_k: 0, r0 and the crossings of line pairs, inside [0, r0]
    p, q = pairs(L, device)
    den = gamma[..., p] - gamma[..., q]
    with torch.no_grad():
        cross_ok = den.abs() > 0
    R0 = r0.unsqueeze(-1)
    xc = torch.minimum(_safe_div(beta[..., q] - beta[..., p], den, cross_ok).clamp_min(0.0), R0)
    kinks = torch.cat([torch.zeros_like(R0), R0, xc], -1)  # (B, m, N)
    N = kinks.shape[-1]
    with torch.no_grad():
        order = kinks.argsort(-1)
    xs = kinks.gather(-1, order)
    Fk, _ = cost_on_lines(xs)
    with torch.no_grad():
        lk = Fk.min(-1, keepdim=True).indices  # (argmin is several times slower on the CPU)
    Vs = Fk.gather(-1, lk).squeeze(-1)  # (B, m, N) V_k at the sorted kinks
    dx = xs[..., 1:] - xs[..., :-1]
    with torch.no_grad():
        piece = dx > 0
    slope = _safe_div(Vs[..., 1:] - Vs[..., :-1], dx, piece)  # (B, m, N - 1), in r
    D = R0 - xs  # (B, m, N) delta at the kinks

    # candidates: (i, j) kink pairs; axis 0 inside piece i with axis 1 at kink j; the converse
    def inner(k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Axis ``k`` inside each of its pieces, the other axis at each of its kinks: ``delta_k`` and ``V_k``,
        ``(B, N - 1, N)``."""
        s = slope[:, k].unsqueeze(-1)
        other = D[:, 1 - k].unsqueeze(1)
        d = s * other / (1.0 - s.square()).clamp_min(tiny).sqrt()
        lo, hi = D[:, k, 1:].unsqueeze(-1), D[:, k, :-1].unsqueeze(-1)  # the piece [xs_i, xs_i+1] in delta
        d = torch.minimum(torch.maximum(d, lo), hi)
        return d, Vs[:, k, :-1].unsqueeze(-1) + s * (D[:, k, :-1].unsqueeze(-1) - d)

    d0, v0 = inner(0)  # (B, N - 1, N): axis 0 inside piece i, axis 1 at kink j
    d1, v1 = inner(1)  # (B, N - 1, N): axis 1 inside piece j, axis 0 at kink i (transposed below)
    grid_d0 = D[:, 0].unsqueeze(-1).expand(B, N, N)
    grid_d1 = D[:, 1].unsqueeze(1).expand(B, N, N)
    grid_v = Vs[:, 0].unsqueeze(-1) + Vs[:, 1].unsqueeze(1)
    cand_d0 = torch.cat([grid_d0.flatten(1), d0.flatten(1), D[:, 0].unsqueeze(1).expand(B, N - 1, N).mT.flatten(1)], 1)
    cand_d1 = torch.cat([grid_d1.flatten(1), D[:, 1].unsqueeze(1).expand(B, N - 1, N).flatten(1), d1.mT.flatten(1)], 1)
    cand_v = torch.cat([grid_v.flatten(1), (v0 + Vs[:, 1].unsqueeze(1)).flatten(1),
                        (v1.mT + Vs[:, 0].unsqueeze(-1)).flatten(1)], 1)  # fmt: skip
    total = cand_v + (cand_d0.square() + cand_d1.square()).clamp_min(tiny).sqrt()
    with torch.no_grad():
        best = total.min(1, keepdim=True).indices  # ties -> kink pairs first
    delta = torch.stack([cand_d0.gather(1, best), cand_d1.gather(1, best)], 1)  # (B, m, 1)
    r = R0 - delta
    Fr, Yr = cost_on_lines(r)
    with torch.no_grad():
        lr = Fr.min(-1, keepdim=True).indices
    y = Yr.gather(-1, lr).squeeze(-1).squeeze(-1)  # (B, m)
    r = r.squeeze(-1)

    mean = y  # the mean moves only along the axes: y_k is its coordinate k
    with torch.no_grad():
        shrink_ok = r0 > torch.finfo(f64).tiny ** 0.5
    f = _safe_div(r, r0, shrink_ok, 1.0)  # row k of P scaled by r_k / r_0k
    scale = P0 * f.unsqueeze(-1)
    # every row in the full space
    wsq = (A @ scale).square().sum(-1)  # (B, J)
    spread = c[:, None] * wsq.clamp_min(tiny).sqrt()
    Amean = (A @ mean.unsqueeze(-1)).squeeze(-1)
    margin = Amean - b - spread
    with torch.no_grad():
        tol = feas_tol * (1.0 + b.abs() + Amean.abs() + spread)
        # (not a scatter of inc: the void entries of one axis repeat rows of the other, and duplicate
        # indices in a scatter keep an arbitrary one of the values)
        kept = torch.zeros(B, J, dtype=f64, device=device).scatter_add(1, flat, inc.flatten(1).to(f64)) > 0
        free = (kept & (margin < -tol)) | ~live  # kept rows carrying slack, zero rows (decoupled)
        found = ((margin + tol >= 0) | free).all(-1)
        keep_s = free | ~found.unsqueeze(-1)
    slack = (-margin).clamp_min(0.0) * keep_s
    with torch.no_grad():
        cost = (y - y0).abs().sum(-1) + (r0 - r).norm(dim=-1) + rho * slack.sum(-1)
    return Candidate(mean.to(dtype), scale.to(dtype), slack.to(dtype), found, cost.to(dtype))


class AxisAligned(Stage):
    """The program over the rows on the coordinate axes (module docstring), gaussian form, ``m = 2``;
    certified where its point satisfies the other rows. Not where a derivative with respect to ``A`` is
    wanted exactly (``a_grad="exact"``): it misses changes of ``A`` off the axes. Compact mode takes as many
    rows per axis as the batch has (``adaptive``)."""

    name = "axis-aligned"
    whole_batch = True

    def applies(self, solver, *, grad_A: bool, track: bool) -> bool:
        return solver.form == "gaussian" and solver.m == 2 and not (grad_A and solver.a_grad == "exact")

    def solve(self, solver, data, prior: Prior, *, fixed: bool) -> Candidate | None:
        feas_tol, par_tol = tolerances(data[0].dtype)
        if not fixed:
            # no row of the batch on an axis: the reduced program is empty, its optimum (mu0, P0) is certified
            # only where no row binds, (the first stage serves those); none here (one host synchronisation)
            with torch.no_grad():
                A = data[0].to(torch.float64)
                an2 = A.square().sum(-1)
                aligned = (an2 > 0) & (an2 - A.abs().amax(-1).square() <= par_tol**2 * an2)
            if not bool(aligned.any()):
                return None
        return axis_candidates(*data, rho=solver.slack_penalty, feas_tol=feas_tol, par_tol=par_tol, max_rows=solver.max_rows,
                               adaptive=not fixed)  # fmt: skip
