r"""The safe-distribution program when only the scale moves: a dual Newton method, any ``m``, both forms.

Near an obstacle, a robot with action limits meets programs where two or three rows that are not
parallel (a CBF row off the axes and a limit, or two obstacles' rows) bind together: none of the closed
forms of :mod:`.native_parallel_rows`, :mod:`.native_single_row` and :mod:`.native_axis_aligned` covers them. In many of
them (the share is what ``scripts/step_times.py`` reports for MPPI-CBF rollouts of the double integrator and
the dynamic unicycle with limit rows) the optimum keeps the mean at ``mu0`` and uses no slack: only the scale
shrinks. This stage solves that case exactly, and certifies it; where the mean must move it refuses.

**The scale-only program.** With ``mu = mu0`` and ``s = 0``, the program is the projection of ``P0`` onto
``{P : ||P^T a_j|| <= r_j}`` with ``r_j = e_j / c`` (gaussian) or ``r_j^2 = e_j / c`` (paper), ``e_j =
a_j^T mu0 - b_j >= 0`` the margin at the mean. Squaring objective and constraints keeps the minimiser:

.. math::

    \min_P\ \tfrac12 \|P - P_0\|_F^2 \quad\text{s.t.}\quad \tfrac12 \|P^\top a_j\|^2 \le \tfrac12 t_j ,
    \qquad t_j = r_j^2 .

For multipliers ``kappa >= 0`` the Lagrangian's minimiser is ``P(kappa) = (I + K)^{-1} P0`` with ``K =
A^T diag(kappa) A``, and the dual function is ``phi(kappa) = 1/2 tr(P0 P0^T) - 1/2 tr((I + K)^{-1} P0 P0^T)
- 1/2 sum_j kappa_j t_j``, concave, with

.. math::

    \partial_j \phi = \tfrac12 (\|y_j\|^2 - t_j), \qquad
    \partial_i \partial_j \phi = -(y_i^\top y_j)\,(a_i^\top (I + K)^{-1} a_j), \qquad y_j = P(\kappa)^\top a_j

(the Hessian is minus a Hadamard product of two Gram matrices: negative semidefinite). It is maximised
over ``kappa >= 0`` from ``kappa = 0`` by projected Newton steps (Bertsekas 1982: rows at zero with a
negative gradient stay there, Newton on the others): per step four directions, Newton on ``r_j / ||y_j|| = 1``
(linear in ``kappa`` for one row, so one row is solved in one step), Newton on ``g = 0``, a damped Newton and
a diagonal (Jacobi) step (several rows free but not all binding make the Hessian nearly singular), each with
a few step lengths along the projected arc, the best ``phi`` kept (the zero step among them, so ``phi`` never
decreases). Newton converges quadratically once the binding rows are found. ``J`` dual variables whatever
``m``: ``(J, J)`` solves and ``(m, m)`` inverses per step (explicit for ``m = 2``).

``||P^T a|| <= r`` depends on the line of ``a`` only, so of rows on one line only the tightest (least
``r_j / ||a_j||``) enters the Newton system. A row with no margin at the mean (``e_j = 0``: a nominal on its
limit) needs ``P^T a_j = 0``, a linear constraint: with ``Pi = I - A_Z^+ A_Z`` the projector onto the
complement of those rows, the rest is the same program in the data ``(A Pi, Pi P0)`` (``||Pi X - P0||^2 =
||Pi X - Pi P0||^2 + ||(I - Pi) P0||^2``).

**Certificate.** The point ``(mu0, P(kappa), 0)`` is optimal for the full program if the KKT conditions
hold with the multipliers of the unsquared rows. Stationarity in ``P`` of ``||P - P0||_F + sum_j lambda_j
c phi(||P^T a_j||)`` with ``P - P0 = -K P = -sum_j kappa_j a_j y_j^T`` gives ``lambda_j = kappa_j ||y_j|| /
(c ||P - P0||_F)`` (gaussian) or ``kappa_j / (2 c ||P - P0||_F)`` (paper). The mean stays iff ``0`` is in
the subdifferential of ``||mu - mu0||_1 - lambda^T A mu`` at ``mu0``: ``||A^T lambda||_inf <= 1``; no slack
iff ``lambda_j <= rho``. A collapsed row's multiplier is the least ``lambda_j`` with ``lambda_j c w_j = v_j``,
``||w_j|| <= 1`` (the cone's vertex), where ``sum_Z a_j v_j^T`` balances the rest of the stationarity in ``P``
(gaussian form; in the paper form ``c ||P^T a||^2 <= 0`` has no multiplier, its gradient vanishing there, and
the optimum moves the mean: never certified). With every row satisfied and complementary (``kappa_j > 0``
only on active rows), the point is the global optimum (the program is convex), ``found``; elsewhere the
returned point is made feasible by slack, not certified, and the next stage takes the instance. A row with
``e_j < 0`` (the mean must move or slack is needed) is never certified here.

**Derivatives.** At the returned ``kappa`` the active rows satisfy ``g_F(kappa; A, b, mu0, P0, c) = 0``.
One more Newton step on them, with the data's autograd graph and the Hessian detached, has value ~0 and
the implicit-function derivative as its derivative; ``P = (I + K)^{-1} P0`` is then differentiable in all
five inputs, with respect to any change of ``A`` (not only those that keep a structure). Where the active
set changes, the one-sided derivative of the active set found.

Runs in float64 whatever the input dtype (as the interior point, which it spares: the targets ``t_j`` are
squares); results are cast back.
"""

from __future__ import annotations

import torch

from ..threads import lapack
from .native_common import Candidate, Prior, Stage, adjugate2, constant_cache, feasible_completion, pressing_order, tolerances

__all__ = ["ScaleOnly", "scale_candidates"]

_STEPS = (1.0, 0.5, 0.25, 0.125, 1.0 / 32, 1.0 / 256, 0.0)  # step lengths tried along the projected arc


@constant_cache(16)
def _eye(m: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return torch.eye(m, dtype=dtype, device=device)


def _inverse(K: torch.Tensor) -> torch.Tensor:
    """``(I + K)^{-1}`` for symmetric positive semidefinite ``K (..., m, m)`` (explicit for ``m = 2``, the
    adjugate over the determinant, ``>= 1``: a batched LAPACK call per matrix costs more than the formula on
    this CPU)."""
    eye = _eye(K.shape[-1], K.dtype, K.device)
    if K.shape[-1] == 2:
        adj, det = adjugate2(eye + K, symmetric=True)
        return adj / det
    return lapack(torch.linalg.inv_ex, eye + K)[0]


def _gram(A: torch.Tensor, kappa: torch.Tensor) -> torch.Tensor:
    """``K = A^T diag(kappa) A``, ``(..., m, m)`` for ``A (B, J, m)`` and ``kappa (B, ..., J)``."""
    At = A.mT
    while At.dim() < kappa.dim() + 1:
        At = At.unsqueeze(1)
    return (At * kappa.unsqueeze(-2)) @ At.mT


def scale_candidates(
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
    iters: int = 30,
    check_every: int = 0,
) -> Candidate:
    """The scale-only optimum of every instance (module docstring) and whether it is certified.

    Args:
        A: ``(B, J, m)``.
        b: ``(B, J)``.
        mu0: ``(B, m)``.
        P0: ``(B, m, m)``.
        c: ``(B,)``, positive.
        form: ``"gaussian"`` or ``"paper"``.
        rho: slack penalty.
        feas_tol: relative feasibility tolerance of the certificate.
        par_tol: rows with ``|cos| >= 1 - par_tol`` lie on one line.
        iters: Newton steps (at most).
        check_every: ``k > 0``: an early-exit test every ``k`` steps (a host
            synchronisation each); ``0``: always ``iters`` steps, no synchronisation.

    Returns:
        :class:`~.native_common.Candidate` in the dtype of ``A``: the mean is ``mu0``; every instance gets a
        finite, feasible point (where not ``found``, its slack is the least that makes it feasible), and its
        ``cost``.
    """
    dtype = A.dtype
    f64 = torch.float64
    A, b, mu0, P0, c = (t.to(f64) for t in (A, b, mu0, P0, c))
    B, J, m = A.shape
    tiny = torch.finfo(f64).tiny
    paper = form == "paper"
    Amu0 = (A @ mu0.unsqueeze(-1)).squeeze(-1)
    e0 = Amu0 - b  # (B, J) margin at the mean
    with torch.no_grad():
        live = A.abs().amax(-1) > 0
        # rows with no margin at the mean (a nominal on its limit): the scale collapses along them
        ztol = feas_tol * (1.0 + b.abs() + Amu0.abs())
        Z = live & (e0.abs() <= ztol)
        newton_rows = live & ~Z
    # the collapse is the linear constraint a_j^T P = 0: project onto it (Pi = I - A_Z^+ A_Z) and solve
    # the rest in the projected data (a_k^T Pi, Pi P0), module docstring
    AZ = A * Z.unsqueeze(-1)
    GZ = AZ.mT @ AZ  # (B, m, m): sum over Z of a_j a_j^T
    with torch.no_grad():
        ev, U = torch.linalg.eigh(GZ)
        pos = ev > feas_tol * ev.abs().amax(-1, keepdim=True).clamp_min(tiny)
        Gp = (U * torch.where(pos, 1.0 / torch.where(pos, ev, 1.0), 0.0).unsqueeze(-2)) @ U.mT  # pseudo-inverse
        N = torch.eye(m, dtype=f64, device=A.device) - GZ @ Gp  # onto the null space of G_Z
    # its derivative at constant rank, written around the detached value (eigh's own backward is not
    # finite at repeated eigenvalues, e.g. G_Z = 0)
    dG = GZ - GZ.detach()
    GZp = Gp - Gp @ dG @ Gp + N @ dG @ Gp @ Gp + Gp @ Gp @ dG @ N
    AZp = GZp @ AZ.mT  # (B, m, J) = A_Z^+
    Pi = torch.eye(m, dtype=f64, device=A.device) - GZp @ GZ
    Ap, Pp = A @ Pi, Pi @ P0
    r_tgt = e0 / c[:, None]  # r_j (gaussian) or r_j^2 (paper)
    t = torch.where(newton_rows, r_tgt.clamp_min(0.0) if paper else r_tgt.clamp_min(0.0).square(), 0.0)
    with torch.no_grad():
        # ||P^T a|| <= r depends on the line of a only: of rows on one line (after the projection; the
        # collapse makes every row of m = 2 parallel), only the tightest, r_j / ||a_j||, can bind; the
        # others stay out of the Newton system (its Hessian would be singular)
        an = Ap.norm(dim=-1)
        newton_rows = newton_rows & (an > feas_tol * A.norm(dim=-1))
        u = Ap / an.clamp_min(tiny).unsqueeze(-1)
        same_line = (u @ u.mT).abs() >= 1.0 - par_tol
        rhat = torch.where(newton_rows, t.sqrt() / an.clamp_min(tiny), torch.inf)
        idx = torch.arange(J, device=A.device)
        tighter = (rhat.unsqueeze(-1) < rhat.unsqueeze(-2)) | ((rhat.unsqueeze(-1) == rhat.unsqueeze(-2)) & (idx[:, None] < idx[None, :]))
        dominated = (same_line & tighter & newton_rows.unsqueeze(-1)).any(-2)  # [i, j]: row i dominates row j
        newton_rows = newton_rows & ~dominated
    t = torch.where(newton_rows, t, 0.0)

    def grad_hess(kappa, A, t, P0):
        M = _inverse(_gram(A, kappa))
        Y = A @ M @ P0  # (B, J, m): row j is y_j^T
        g = 0.5 * (Y.square().sum(-1) - t)
        H = -(Y @ Y.mT) * (A @ M @ A.mT)
        return g, H

    eye = torch.eye(J, dtype=f64, device=A.device)

    def newton(g, H, free, reg=1e-12, own=False):
        """``(-H_FF + reg max diag I)^{-1} g_F`` on the free rows ``F``, zero elsewhere; ``g (B, [k,] J)``.
        ``own``: each row regularised by ``reg`` times its own diagonal entry instead (scale-free: a row whose
        spread has nearly collapsed has a diagonal many orders below the others')."""
        pair = free.unsqueeze(-1) & free.unsqueeze(-2)
        Hn = torch.where(pair, -H, 0.0)
        diag = Hn.diagonal(dim1=-2, dim2=-1).abs()
        Hn = Hn + eye * (torch.where(free, 0.0, 1.0) + reg * (diag if own else diag.amax(-1, keepdim=True))).unsqueeze(-1)
        if g.dim() == 3:
            step = lapack(torch.linalg.solve_ex, Hn.unsqueeze(1), g.unsqueeze(-1))[0].squeeze(-1)
        else:
            step = lapack(torch.linalg.solve_ex, Hn, g.unsqueeze(-1))[0].squeeze(-1)
        mask = free if g.dim() == 2 else free.unsqueeze(1)
        return torch.where(mask, step, 0.0).nan_to_num(0.0, 0.0, 0.0)

    steps = torch.tensor(_STEPS, dtype=f64, device=A.device)

    def iterate(kappa, Ad, td, Pd, S, r, rows):
        """One projected Newton step (module docstring) of the instances given."""
        g, H = grad_hess(kappa, Ad, td, Pd)
        free = rows & ((kappa > 0) | (g > 0))
        # Newton on r_j / ||y_j|| = 1 (linear in kappa for one row) and on g = 0, both along the arc
        yn = (2.0 * g + td).clamp_min(0.0).sqrt()
        w = torch.where(r > 0, yn.square() * (yn / r.clamp_min(tiny) - 1.0), g)
        # (several rows free but not all binding make H nearly singular: a damped Newton step and a
        # diagonal (Jacobi) step keep the ascent going until the free set is the binding one)
        gf = torch.where(free, g, 0.0)
        jacobi = gf / (-H.diagonal(dim1=-2, dim2=-1)).clamp_min(tiny)
        d = torch.cat([newton(torch.stack([torch.where(free, w, 0.0), gf], 1), H, free), newton(gf, H, free, 1e-3).unsqueeze(1),
                       jacobi.unsqueeze(1)], 1)  # (B, 4, J)  # fmt: skip
        trial = (kappa[:, None, None] + steps[:, None] * d.unsqueeze(2)).flatten(1, 2).clamp_min(0.0)  # (B, 2T, J)
        Mt = _inverse(_gram(Ad, trial))
        phi = -0.5 * (Mt * S.unsqueeze(1)).sum((-1, -2)) - 0.5 * (trial * td.unsqueeze(1)).sum(-1)
        phi = torch.where(torch.isfinite(phi), phi, -torch.inf)
        best = phi.max(1, keepdim=True).indices  # ties: the longest step
        return trial.gather(1, best.unsqueeze(-1).expand(-1, 1, J)).squeeze(1)

    with torch.no_grad():
        Ad, Pd, td = Ap.detach(), Pp.detach(), t.detach()
        S = Pd @ Pd.mT
        r = td.sqrt()
        kappa = torch.zeros_like(td)
        if not check_every:  # a fixed budget, every instance, no host synchronisation
            for _ in range(iters):
                kappa = iterate(kappa, Ad, td, Pd, S, r, newton_rows)
        else:
            # early exit: at each test the instances that are done leave the iteration (certified, or at the
            # scale-only program's optimum, which the full program's certificate refuses: more steps would only
            # refine a point the next stage takes anyway); it stops when none is left
            cert = (A, b, e0, Amu0, P0, c, Z, AZp, live)
            idx = None  # the instances still iterating (None: all)
            sub = (kappa, Ad, td, Pd, S, r, newton_rows)
            for it in range(iters):
                sub = (iterate(*sub),) + sub[1:]
                if (it + 1) % check_every or it + 1 == iters:
                    continue
                P = _inverse(_gram(sub[1], sub[0])) @ sub[3]
                cs = cert if idx is None else tuple(x.index_select(0, idx) for x in cert)
                found, _, optimal = _certify(sub[0], P, *cs, paper, rho, feas_tol, parts=True)
                left = ~(found | optimal)
                if not bool(left.any()):
                    break
                if not bool(left.all()):
                    kappa = sub[0] if idx is None else kappa.index_copy(0, idx, sub[0])
                    keep = left.nonzero().squeeze(-1)
                    idx = keep if idx is None else idx.index_select(0, keep)
                    sub = tuple(x.index_select(0, keep) for x in sub)
            kappa = sub[0] if idx is None else kappa.index_copy(0, idx, sub[0])
        g, H = grad_hess(kappa, Ad, td, Pd)
        free = newton_rows & (kappa > 0)
    # one Newton step with the data's graph: value ~kappa, derivative the implicit one (module docstring);
    # each row regularised on its own scale, so the derivative of a nearly collapsed row's multiplier (kappa_j
    # in the hundreds, its diagonal 1e-9 of the others') is not biased by the largest row's
    g_graph = grad_hess(kappa, Ap, t, Pp)[0] if torch.is_grad_enabled() else g
    kappa = (kappa + newton(torch.where(free, g_graph, 0.0), H, free, own=True)).clamp_min(0.0)
    scale = _inverse(_gram(Ap, kappa)) @ Pp
    mean = mu0
    with torch.no_grad():
        found = _certify(kappa, scale, A, b, e0, Amu0, P0, c, Z, AZp, live, paper, rho, feas_tol)[0]
    # zero rows decouple (slack max(0, b_j), written in a_j as the other stages do); elsewhere the slack
    # that makes an uncertified point feasible
    Amean = (A @ mean.unsqueeze(-1)).squeeze(-1)
    wsq = (A @ scale).square().sum(-1)
    spread = c[:, None] * (wsq if paper else wsq.clamp_min(tiny).sqrt())
    slack = torch.where(~live, (b - Amean).clamp_min(0.0), torch.where(found.unsqueeze(-1), 0.0, (b + spread - Amean).clamp_min(0.0)))
    with torch.no_grad():
        cost = (scale - P0).flatten(1).norm(dim=-1) + rho * slack.sum(-1)
    return Candidate(mean.to(dtype), scale.to(dtype), slack.to(dtype), found, cost.to(dtype))


class ScaleOnly(Stage):
    """The scale-only optimum (module docstring), any ``m``, both forms; certified by the KKT conditions of
    the full program. Compact mode runs it only on the instances it can certify (every row holds at the
    mean), on a working set of the :attr:`rows` most pressing rows, in one run from which, at each early-exit
    test, the instances that are done leave: certified, or at the scale-only program's optimum where the full
    program's certificate refuses it (the mean must move or slack is needed: further steps would refine a
    point the next stage replaces); the fixed-shape modes run :attr:`iters` steps on every instance of the buffer.

    Args:
        rows: rows of the working set (compact mode; its Newton systems grow with the rows).
        iters: Newton steps, at most.
        check_every: compact mode: steps between the early-exit tests.
    """

    name = "scale only"

    def __init__(self, rows: int = 6, iters: int = 12, check_every: int = 4) -> None:
        self.rows, self.iters, self.check_every = rows, iters, check_every

    def solve(self, solver, data, prior: Prior, *, fixed: bool) -> Candidate | None:
        A, b, mu0, P0, c = data
        feas_tol, par_tol = tolerances(A.dtype)
        kw = dict(form=solver.form, rho=solver.slack_penalty, feas_tol=feas_tol, par_tol=par_tol, iters=self.iters)
        if fixed:
            return scale_candidates(A, b, mu0, P0, c, check_every=0, **kw)
        # only the instances it can certify (every row holds at the mean; where one does not, the mean must
        # move or slack is needed), gathered by index; the others get the feasible no-change point
        with torch.no_grad():
            Amu0 = (A @ mu0.unsqueeze(-1)).squeeze(-1)
            e0 = Amu0 - b
            live = A.abs().amax(-1) > 0
            ok = ~(live & (e0 < -feas_tol * (1.0 + b.abs() + Amu0.abs()))).any(-1)
        idx = ok.nonzero().squeeze(-1)
        if idx.numel() == 0:  # a row violated at the mean in every instance: none for this stage
            return None
        sc = self._working_set(solver, tuple(t.index_select(0, idx) for t in data), kw)
        if bool(ok.all()):
            return sc
        slack = feasible_completion(A, b, mu0, P0, c, form=solver.form)
        with torch.no_grad():
            cost = (solver.slack_penalty * slack.sum(-1)).index_copy(0, idx, sc.cost)
        return Candidate(mu0.index_copy(0, idx, sc.mean), P0.index_copy(0, idx, sc.scale), slack.index_copy(0, idx, sc.slack),
                         torch.zeros_like(ok).index_copy(0, idx, sc.found), cost)  # fmt: skip

    def _runs(self, data, kw) -> Candidate:
        """One run, the instances that are done leaving it at each early-exit test (:func:`scale_candidates`;
        most are certified within a few steps). With a derivative wanted, the full budget for all: the
        derivative is taken at the returned multipliers, which the certificate accepts within its tolerances
        (1e-9 relative in the rows), with a binding row's still at zero among them. After a short run,
        derivatives off by up to 1e-5 relative on random programs; after the full budget they match central
        differences (``tests/test_native_gradient_gate.py``)."""
        if torch.is_grad_enabled() and any(t.requires_grad for t in data):
            return scale_candidates(*data, check_every=0, **kw)
        return scale_candidates(*data, check_every=self.check_every, **kw)

    def _working_set(self, solver, data, kw) -> Candidate:
        """The stage on the :attr:`rows` rows of least normalised margin at ``(mu0, P0)``: a point certified
        there is optimal for all ``J`` rows when the dropped rows hold at it (their multipliers are 0); where
        one does not, again on all rows."""
        A, b, mu0, P0, c = data
        if A.shape[1] <= self.rows:
            return self._runs(data, kw)
        sel = pressing_order(A, b, mu0, P0, c)[:, : self.rows]
        sub = (A.gather(1, sel.unsqueeze(-1).expand(-1, -1, A.shape[-1])), b.gather(1, sel), mu0, P0, c)
        sc = self._runs(sub, kw)
        slack = feasible_completion(A, b, sc.mean, sc.scale, c, form=solver.form)  # every row, at the point
        with torch.no_grad():
            Amu0 = (A @ mu0.unsqueeze(-1)).squeeze(-1)
            held = (slack <= kw["feas_tol"] * (1.0 + b.abs() + Amu0.abs())).all(-1)
            again = sc.found & ~held
        found = sc.found & held
        slack = torch.where(found.unsqueeze(-1), 0.0, slack)
        with torch.no_grad():
            cost = (sc.scale - P0).flatten(1).norm(dim=-1) + solver.slack_penalty * slack.sum(-1)
        out = Candidate(sc.mean, sc.scale, slack, found, cost.to(sc.cost.dtype))
        if bool(again.any()):  # a dropped row binds: all rows for those
            ai = again.nonzero().squeeze(-1)
            full = self._runs(tuple(t.index_select(0, ai) for t in data), kw)
            out = out.index_copy(ai, full)
        return out


@torch.no_grad()
def _certify(kappa, scale, A, b, e0, Amu0, P0, c, Z, AZp, live, paper, rho, feas_tol, parts: bool = False):
    """``(B,)`` the KKT certificate of ``(mu0, scale, 0)`` (module docstring) and the ``(B, J)`` margins; with
    ``parts`` also ``(B,)`` whether ``scale`` is the optimum of the scale-only program (every row held, the
    multipliers complementary: the KKT conditions of the squared program in ``kappa``), certified or not."""
    Y = A @ scale
    rn = Y.norm(dim=-1)
    spread = c[:, None] * (rn.square() if paper else rn)
    margin = e0 - spread
    tol = feas_tol * (1.0 + b.abs() + Amu0.abs() + spread)
    D = scale - P0
    nD = D.flatten(1).norm(dim=-1).clamp_min(torch.finfo(A.dtype).tiny)[:, None]
    cc = c[:, None]
    lam = kappa / (2.0 * cc * nD) if paper else kappa * rn / (cc * nD)
    # the collapsed rows' multipliers: the least lambda_j with lambda_j c w_j = v_j, ||w_j|| <= 1, where
    # sum_Z a_j v_j^T = -(D / ||D|| + sum_k lambda_k grad_P of row k) (stationarity in P at the vertex)
    c3 = c[:, None, None]
    dk = (2.0 * c3 * Y) if paper else c3 * Y / rn.clamp_min(torch.finfo(A.dtype).tiny).unsqueeze(-1)
    R = D / nD.unsqueeze(-1) + A.mT @ (lam.unsqueeze(-1) * dk)  # (B, m, m)
    V = -(AZp.mT @ R)  # (B, J, m), zero outside Z
    lam = torch.where(Z, V.norm(dim=-1) / cc, lam)
    # paper form: c ||y||^2 <= 0 has no multiplier (its gradient vanishes on it; the optimum moves the mean)
    collapse_ok = ~(Z.any(-1)) if paper else torch.ones_like(Z[:, 0])
    feasible = ((margin + tol >= 0) | ~live).all(-1)
    complementary = ((lam == 0) | (margin <= tol)).all(-1)
    stationary = (R + A.mT @ V).flatten(1).abs().amax(-1) <= 1e-7
    mean_stays = (A.mT @ lam.unsqueeze(-1)).squeeze(-1).abs().amax(-1) <= 1.0 + 1e-9
    no_slack = (lam <= rho).all(-1)
    finite = torch.isfinite(scale).flatten(1).all(-1) & torch.isfinite(lam).all(-1)
    found = feasible & complementary & stationary & mean_stays & no_slack & finite & collapse_ok
    if parts:
        return found, margin, feasible & complementary & finite
    return found, margin
