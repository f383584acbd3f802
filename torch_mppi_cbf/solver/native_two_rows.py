r"""Two active rows that are not parallel, gaussian form, ``m >= 2``: Newton on two multipliers.

The closed forms before this stage cover one active row, parallel rows, rows on the axes, the mean kept
(:mod:`.native_scale_only`) and one row's scale collapsed (:mod:`.native_collapsed_row`, ``m = 2``). What they
leave, in a two-dimensional action space, is mostly one case: **two rows, not parallel, both binding, the
mean moving and the scale shrinking but not collapsed**. It is what a car among other cars meets (two cars'
stopping-distance rows, ``torch-mppi-cbf bench highway``: 99.6 % of the programs that reached the interior
point there) and what a footprint's body rows produce. This stage solves it exactly, for any ``m`` (the
solver's table runs it for ``m = 2``: :class:`TwoRows`' ``max_m``).

**Reduction.** Fix the active pair ``(a_1, a_2)`` and the mean's pattern: the L1 term moves at most two
coordinates ``(k, l)`` where two rows bind (``A^T lambda`` lies in the plane of ``a_1, a_2``: a third
coordinate at ``|(A^T lambda)_i| = 1`` is not generic), each up, down or staying (``sigma`` in ``{+1, -1,
0}``): both moving (four signs per pair of coordinates) or one (two signs, its partner staying), the others
at ``mu0``. With ``A_2`` the ``2 x 2`` matrix of the rows on ``(k, l)`` (invertible), stationarity in ``P`` of
the Lagrangian ``||mu - mu0||_1 + ||P - P0||_F - sum_j lambda_j (a_j^T mu - b_j - c ||P^T a_j||)`` gives

.. math::

    P(\kappa) = (I + \kappa_1 a_1 a_1^\top + \kappa_2 a_2 a_2^\top)^{-1} P_0, \qquad
    \lambda_j = \frac{\kappa_j\, n_j}{c\, D},\quad n_j = \|P^\top a_j\|,\ D = \|P - P_0\|_F ,

and the two active rows fix the move ``d = A_2^{-1}(b + c n - A mu0)`` of the two coordinates (for ``m = 2``,
``mu(kappa) = A^{-1}(b + c n)``). Stationarity in the mean is ``A^T lambda in d||mu - mu0||_1``:
``(A^T lambda)_k = sigma_k`` on a moving coordinate, ``d_k = 0`` on a staying one (and ``|(A^T lambda)_i| <=
1`` on the others, checked by the certificate). That is two equations ``F(kappa) = 0`` in two unknowns, solved by Newton in
``u_j = log(kappa_j ||a_j||^2)`` (so ``kappa > 0``), with the analytic Jacobian
(``dP / d kappa_l = -M a_l y_l^T``, ``M = (I + K)^{-1}``, ``y_l = P^T a_l``), a fixed number of steps, each
the best of five step lengths (full, halved, quartered, a tenth, none) by ``||F||``, from ``u = -1``.
Every pair of the :attr:`TwoRows.rows` rows of least normalised margin, every pattern, all batched. The
fixed-shape modes run every system for ``iters`` steps, with no host synchronisation. Compact mode runs
``first`` steps on the systems whose pattern admits multipliers ``lambda >= 0`` (both coordinates moving:
``lambda = A_2^{-T} sigma >= 0``; one: a row pushing it towards ``sigma_k``), then the systems of the instances
left for the remaining steps, continued and restarted from ``u = 0`` and ``u = 2`` (a run can stall in a
valley of ``||F||`` where both ``kappa -> 0``), then the instances still left on the further pairs of the
``more_rows`` most pressing rows.

**Scale kept.** Where the optimum keeps ``P = P0`` and moves both coordinates, ``d = A_2^{-1}(b + c n_0 -
A mu0)`` and ``lambda = A_2^{-T} sigma`` are explicit; ``P0`` is stationary iff ``||c sum_j lambda_j a_j
yhat_j^T||_F <= 1`` (the subdifferential of ``||P - P0||_F`` at ``P0`` is the unit ball), checked with the
signs, ``0 <= lambda <= rho``, ``|(A^T lambda)_i| <= 1`` on every coordinate and every row.

**Certificate.** A Newton point (``||F||`` at rounding level) is certified by the KKT conditions of the
*full* program, every row (:func:`.native_collapsed_row.kkt_certificate`: feasibility, multipliers from the
point, their signs, the mean's subgradient, no slack): the program is convex, so a certified point is the
global optimum, whatever pair or pattern produced it. Instances none of whose systems certifies (three
active rows, slack on a binding row, a collapsed scale with gradients wanted, a Newton that did not
converge) go on to the interior point.

**Derivatives.** At the certified ``u*`` with ``F(u*) = 0``, one more Newton step evaluated with the data's
autograd graph and the Jacobian detached, ``u = u* - J^{-1} F(u*; A, b, mu0, P0, c)``, has value ``u*`` and
the implicit-function derivative; ``mu`` and ``P`` are then rebuilt from it, differentiable in all five
inputs, for any change of ``A``. Where the active set or the pattern changes, the one-sided derivative of
the branch found. The scale-kept points are differentiated through their explicit formula.

Runs in float64 whatever the input dtype (as the interior point); results are cast back.
"""

from __future__ import annotations

import itertools

import torch

from .native_collapsed_row import kkt_certificate
from .native_common import Candidate, Prior, Stage, adjugate2, constant_cache, detach_where, feasible_completion, pressing_order, tolerances
from .native_scale_only import _inverse

__all__ = ["TwoRows", "two_row_candidates"]

_STEPS = (1.0, 0.5, 0.25, 0.1, 0.0)  # step lengths tried per Newton step (0: keep the point)
_START = -1.0  # the first run's start, u = log(kappa ||a||^2) for both rows
_RESTARTS = (0.0, 2.0)  # compact mode's second run: starts beside the continued first run
# Newton's line search: above this many trial systems (step lengths times systems) the Jacobian is evaluated at
# the chosen step length only, the others' residuals alone (less arithmetic, a few more operations); below it,
# at every trial with its residual (fewer operations, which set the time of small batches). The same iterates.
JACOBIAN_AT_BEST = 256  # the crossover measured on the highway and model pools (one thread)
PARALLEL_COS = 0.9  # compact mode's further pairs: where two rows of the working set have cos >= this


@constant_cache(16)
def _systems(L: int, m: int, dtype: torch.dtype, device: torch.device, beyond: int = 0):
    """The systems of ``L`` working rows and ``m`` coordinates: ``(rows, coords, sigma)`` (each ``(C, 2)``) of
    the Newton systems and of the scale-kept ones. ``rows``: the pair's positions in the working set;
    ``coords``: the two coordinates through which the mean sees the rows (module docstring), ``sigma`` their
    pattern. Newton: for every pair of coordinates both moving (four signs), and for every coordinate moving
    alone (two signs, the next coordinate staying); scale-kept: both moving."""
    pair = [(p, q) for p, q in itertools.combinations(range(L), 2) if q >= beyond]  # (beyond: the pairs not yet tried)
    both = [((k, l), sg) for k, l in itertools.combinations(range(m), 2) for sg in itertools.product((-1.0, 1.0), repeat=2)]
    alone = [((k, (k + 1) % m), (sg, 0.0)) for k in range(m) for sg in (-1.0, 1.0)]
    out = []
    for pats in (both + alone, both):
        combos = [(p, cs) for p in pair for cs in pats]
        out += [torch.tensor([p for p, _ in combos], device=device), torch.tensor([cs[0] for _, cs in combos], device=device),
                torch.tensor([cs[1] for _, cs in combos], dtype=dtype, device=device)]  # fmt: skip
    return tuple(out)


class _Pairs:
    """The data of a batch of systems: the pair's rows ``a (N, 2, m)``, the instance's data, the coordinates
    ``coords (N, 2)`` that move or stay by the pattern ``sigma (N, 2)`` (the others stay at ``mu0``)."""

    def __init__(self, a, b, mu0, P0, c, coords, sigma):
        self.a, self.b, self.mu0, self.P0, self.c, self.coords, self.sigma = a, b, mu0, P0, c, coords, sigma
        self.moving = sigma != 0
        self.an2 = a.square().sum(-1)  # (N, 2)
        a2 = a.gather(-1, coords.unsqueeze(-2).expand(-1, 2, -1))  # (N, 2, 2): the rows on the two coordinates
        adj, det = adjugate2(a2)
        self.ainv = adj / det  # inf where they are parallel there (never certified)
        self.r0 = b - (a @ mu0.unsqueeze(-1)).squeeze(-1)  # b_j - a_j^T mu0

    def mean(self, d: torch.Tensor) -> torch.Tensor:
        """``mu0`` moved by ``d (N, 2)`` on the two coordinates."""
        return self.mu0.scatter_add(-1, self.coords, d)

    def index(self, idx: torch.Tensor) -> "_Pairs":
        """The systems ``idx``."""
        new = _Pairs.__new__(_Pairs)
        for k, v in vars(self).items():
            setattr(new, k, v.index_select(0, idx))
        return new

    def expand(self, S: int) -> "_Pairs":
        """The same systems ``S`` times over (for ``S`` step lengths at once)."""
        new = _Pairs.__new__(_Pairs)
        for k, v in vars(self).items():
            setattr(new, k, v.unsqueeze(0).expand(S, *v.shape).reshape(S * v.shape[0], *v.shape[1:]))
        return new


def _evaluate(u: torch.Tensor, s: _Pairs, *, jac: bool = True):
    """``F(u)``, ``mu(u)``, ``P(u)`` and (``jac``) the Jacobian ``dF / du (N, 2, 2)`` (module docstring)."""
    kap = u.exp() / s.an2  # (N, 2)
    M = _inverse((s.a.mT * kap.unsqueeze(-2)) @ s.a)  # (I + K)^{-1}
    P = M @ s.P0
    Y = s.a @ P  # row j: y_j^T = (P^T a_j)^T
    n = Y.norm(dim=-1)
    E = P - s.P0
    D = E.flatten(1).norm(dim=-1)
    cD = (s.c * D).unsqueeze(-1)
    lam = kap * n / cD
    d = (s.ainv @ (s.r0 + s.c.unsqueeze(-1) * n).unsqueeze(-1)).squeeze(-1)  # both rows active
    g = (lam.unsqueeze(-2) @ s.a).squeeze(-2).gather(-1, s.coords)  # (A^T lambda) on the two coordinates
    F = torch.where(s.moving, g - s.sigma, d)
    if not jac:
        return F, s.mean(d), P
    W = s.a @ M  # row l: (M a_l)^T
    dn = -(Y @ Y.mT) * (W @ s.a.mT) / n.unsqueeze(-1)  # dn_k / dkappa_l = -(y_k . y_l)(a_l^T M a_k) / n_k
    dD = -((W @ E) * Y).sum(-1) / D.unsqueeze(-1)  # dD / dkappa_l = -(a_l^T M E y_l) / D
    dlam = (torch.diag_embed(n) + kap.unsqueeze(-1) * dn) / cD.unsqueeze(-1) - (lam / D.unsqueeze(-1)).unsqueeze(-1) * dD.unsqueeze(-2)
    dg = (s.a.mT @ dlam).gather(-2, s.coords.unsqueeze(-1).expand(-1, -1, 2))
    dF = torch.where(s.moving.unsqueeze(-1), dg, s.c[:, None, None] * (s.ainv @ dn))
    return F, s.mean(d), P, dF * kap.unsqueeze(-2)


def _newton_step(u: torch.Tensor, F: torch.Tensor, dF: torch.Tensor) -> torch.Tensor:
    """``-dF^{-1} F`` (finite: zero where the Jacobian is singular), shortened to at most 3 in each entry
    (the direction kept: it is the one along which ``||F||`` decreases)."""
    adj, det = adjugate2(dF)
    du = torch.nan_to_num(-(adj @ F.unsqueeze(-1)).squeeze(-1) / det.squeeze(-1), nan=0.0, posinf=0.0, neginf=0.0)
    return du * (3.0 / du.abs().amax(-1, keepdim=True).clamp_min(3.0))


@torch.no_grad()
def _newton(s: _Pairs, u: torch.Tensor, iters: int) -> torch.Tensor:
    """``u`` after ``iters`` Newton steps, each the best step length by ``||F||``."""
    N = s.a.shape[0]
    steps = torch.tensor(_STEPS, dtype=s.a.dtype, device=s.a.device)
    S = len(_STEPS)
    sS = s.expand(S)
    F, _, _, dF = _evaluate(u, s)
    rows = torch.arange(N, device=u.device)
    for _ in range(iters):
        ut = (u + steps[:, None, None] * _newton_step(u, F, dF)).reshape(S * N, 2)
        at_best = S * N > JACOBIAN_AT_BEST
        Ft, _, _, *dFt = _evaluate(ut, sS, jac=not at_best)
        k = torch.nan_to_num(Ft.norm(dim=-1), nan=torch.inf).view(S, N).argmin(0) * N + rows  # the longest of the best
        u = ut[k]
        F, _, _, dF = _evaluate(u, s) if at_best else (Ft[k], None, None, dFt[0][k])
    return u


def _held(inst_data, mu, P, feas_tol: float) -> torch.Tensor:
    """``(N,)`` every row of the instance holds at ``(mu, P)`` without slack (and the point is finite)."""
    A, b, mu0, P0, c = inst_data
    slack = feasible_completion(A, b, mu, P, c, form="gaussian")
    Amean = (A @ mu.unsqueeze(-1)).squeeze(-1)
    return (slack <= feas_tol * (1.0 + b.abs() + Amean.abs())).all(-1) & torch.isfinite(mu).all(-1)


@torch.no_grad()
def _certify_newton(s: _Pairs, u: torch.Tensor, inst_data, *, rho: float, feas_tol: float, compact: bool):
    """``(certified (N,), mu (N, 2), P (N, 2, 2))`` of Newton systems: converged, every row held, and the full
    program's KKT conditions (on the converged systems only in compact mode: a gather, fewer rows to solve)."""
    F, mu, P = _evaluate(u, s, jac=False)
    ok = torch.isfinite(F).all(-1) & (F.abs().amax(-1) <= 1e-10) & _held(inst_data, mu, P, feas_tol)
    idx = ok.nonzero().squeeze(-1) if compact else None
    if idx is not None and idx.numel() == 0:  # none converged and held: nothing to certify
        return ok, mu, P
    sub = (lambda t: t) if idx is None else (lambda t: t.index_select(0, idx))
    A, b, mu0, P0, c = (sub(t) for t in inst_data)
    kkt = kkt_certificate(A, b, mu0, P0, c, sub(mu), sub(P), torch.zeros_like(b), rho=rho, feas_tol=feas_tol)
    return (ok & kkt if idx is None else torch.zeros_like(ok).index_copy(0, idx, kkt)), mu, P


@torch.no_grad()
def _certify_kept(s: _Pairs, inst_data, *, rho: float, feas_tol: float):
    """``(certified (N,), mu (N, m), P (N, m, m))`` of the scale-kept points: the mean moved on the two
    coordinates so that both rows hold with ``P = P0``, ``lambda = A_2^{-T} sigma`` (``A_2`` the rows on those
    coordinates): the signs of the move, ``0 <= lambda <= rho``, ``|(A^T lambda)_i| <= 1`` on the other
    coordinates, ``P0`` stationary, every row held."""
    mu = _kept_mean(s)
    lam = (s.ainv.mT @ s.sigma.unsqueeze(-1)).squeeze(-1)
    d = (mu - s.mu0).gather(-1, s.coords)
    signs = (torch.sign(d) == s.sigma).all(-1) & (d.abs() > feas_tol * (1.0 + s.mu0.gather(-1, s.coords).abs())).all(-1)
    g = (lam.unsqueeze(-2) @ s.a).squeeze(-2)  # A^T lambda, every coordinate
    stays = (g.abs() <= 1.0 + 1e-9).all(-1)
    yhat = (s.a @ s.P0) / (s.a @ s.P0).norm(dim=-1, keepdim=True)
    G = s.c[:, None, None] * (s.a.mT @ (lam.unsqueeze(-1) * yhat))  # c sum_j lambda_j a_j yhat_j^T
    ok = signs & stays & (lam >= 0).all(-1) & (lam <= rho).all(-1) & (G.flatten(1).norm(dim=-1) <= 1.0 - 1e-12)
    return ok & _held(inst_data, mu, s.P0, feas_tol), mu, s.P0


def _kept_mean(s: _Pairs) -> torch.Tensor:
    """The scale-kept point's mean: both rows active at ``P = P0``, moved on the two coordinates."""
    n0 = (s.a @ s.P0).norm(dim=-1)
    return s.mean((s.ainv @ (s.r0 + s.c.unsqueeze(-1) * n0).unsqueeze(-1)).squeeze(-1))


def _systems_of(data, inst: torch.Tensor, rows: torch.Tensor, coords: torch.Tensor, sigma: torch.Tensor) -> _Pairs:
    """The systems of instances ``inst (N,)`` on the row pairs ``rows (N, 2)``, coordinates ``coords (N, 2)``
    and patterns ``sigma (N, 2)``."""
    A, b, mu0, P0, c = data
    i = inst.unsqueeze(-1)
    return _Pairs(A[i, rows], b[i, rows], mu0[inst], P0[inst], c[inst], coords, sigma)


def two_row_candidates(A, b, mu0, P0, c, *, rho: float, feas_tol: float, rows: int = 3, iters: int = 12,
                       first: int | None = None, more_rows: int | None = None, resume: bool = False,
                       _beyond: int = 0) -> Candidate:  # fmt: skip
    """The stage's candidate for every instance (module docstring): the first certified system's point
    (``found``), elsewhere the feasible no-change point ``(mu0, P0)`` with its least slack (not found).

    Args:
        A, b, mu0, P0, c: the batch (``m >= 2``).
        rho: slack penalty.
        feas_tol: relative tolerance of the certificate.
        rows: the working set, the rows of least normalised margin at ``(mu0, P0)`` (every pair of them).
        iters: Newton steps.
        first: compact mode: Newton steps of a first run, certified, then the systems of the instances it
            leaves continue to ``iters`` (one host synchronisation). None: ``iters`` at once.
        more_rows: compact mode: the instances left are tried again on the pairs of the ``more_rows`` most
            pressing rows that the first working set did not hold, where two of its rows are nearly parallel
            (``cos >= PARALLEL_COS``, pointing the same way: rows of one obstacle seen by several discs fill the
            first working set so; elsewhere its pairs were the most pressing ones, and the further pairs
            served none of the double integrator's programs with limit rows, ``tools/instance_suite.py:
            model_pool``, while taking three quarters of the stage's time there).
        resume: compact mode, the instances that a first run of ``first`` steps on this working set left (the
            table's ``"rest"`` phase): that run is repeated for its end point, the start of the continuation,
            without certifying its systems or the scale-kept ones again (they certified none of these).
    """
    dt = A.dtype
    data = tuple(t.to(torch.float64) for t in (A, b, mu0, P0, c))
    A, b, mu0, P0, c = data
    B, J, m = A.shape
    L = min(J, rows)
    dev = A.device
    if B == 0 or L < 2:
        slack = feasible_completion(A, b, mu0, P0, c, form="gaussian")
        return Candidate(mu0.to(dt), P0.to(dt), slack.to(dt), torch.zeros(B, dtype=torch.bool, device=dev))
    pos_n, crd_n, sig_n, pos_k, crd_k, sig_k = _systems(L, m, torch.float64, dev, _beyond)
    Cn = pos_n.shape[0]
    pos, crd, sig = torch.cat([pos_n, pos_k]), torch.cat([crd_n, crd_k]), torch.cat([sig_n, sig_k])
    C = pos.shape[0]
    with torch.no_grad():
        det_data = tuple(t.detach() for t in data)
        work = pressing_order(*det_data)[:, :L]  # (B, L)
        flat_rows = work.gather(1, pos.reshape(1, -1).expand(B, -1)).view(B * C, 2)  # the rows of each system
        flat_sig, flat_crd = sig.repeat(B, 1), crd.repeat(B, 1)
        inst = torch.arange(B, device=dev).repeat_interleave(C)  # (B C,) the instance of each system
        kept = torch.arange(B * C, device=dev).remainder(C) >= Cn  # the scale-kept systems
        s = _systems_of(det_data, inst, flat_rows, flat_crd, flat_sig)
        inst_data = tuple(t.index_select(0, inst) for t in det_data)
        kw = dict(rho=rho, feas_tol=feas_tol)
        # the scale-kept points are explicit: certified as they are; Newton runs on the other systems, in
        # compact mode only on those whose pattern admits multipliers lambda >= 0 (both coordinates moving:
        # lambda = A^{-T} sigma; one: some row with the sign of sigma_k in that coordinate)
        cert = torch.zeros(B * C, dtype=torch.bool, device=dev)
        mu, P = s.mu0.clone(), s.P0.clone()
        u = s.b.new_full((B * C, 2), _START)

        def certify(idx, newton: bool):
            sub, data_i = s.index(idx), tuple(t.index_select(0, idx) for t in inst_data)
            if newton:
                out = _certify_newton(sub, u.index_select(0, idx), data_i, compact=first is not None, **kw)
            else:
                out = _certify_kept(sub, data_i, **kw)
            return tuple(t.index_copy(0, idx, v) for t, v in zip((cert, mu, P), out))

        base = torch.arange(B, device=dev).unsqueeze(-1) * C  # static index sets (no host synchronisation)
        if not resume:
            cert, mu, P = certify((base + torch.arange(Cn, C, device=dev)).flatten(), False)
        one = s.moving.sum(-1) == 1
        a2 = s.a.gather(-1, s.coords.unsqueeze(-2).expand(-1, 2, -1))
        signed = ((a2 * s.sigma.unsqueeze(-2)) > 0).any(-2)  # (N, 2): a row pushes the coordinate towards sigma
        lam_sigma = (s.ainv.mT @ s.sigma.unsqueeze(-1)).squeeze(-1)
        plausible = ~kept & torch.where(one, (signed & s.moving).any(-1), (lam_sigma >= 0).all(-1))
        run = (base + torch.arange(Cn, device=dev)).flatten() if first is None else plausible.nonzero().squeeze(-1)
        steps = iters if first is None else min(first, iters)
        u = u.index_copy(0, run, _newton(s.index(run), u.index_select(0, run), steps))
        if not resume:
            cert, mu, P = certify(run, True)
        left = ~cert.view(B, C).any(-1)
        go_on = first is not None and steps < iters and (resume or bool(left.any()))
        rest = (plausible & left.repeat_interleave(C)).nonzero().squeeze(-1) if go_on else None
        if rest is not None and rest.numel() > 0:  # (none plausible, e.g. every row zero: nothing to continue)
            # the systems of the instances the first run leaves, continued and restarted from two other
            # points (a run can stall in a valley of ||F|| where both kappa -> 0), the first certified copy kept
            n = rest.numel()
            idx = rest.repeat(len(_RESTARTS) + 1)
            u0 = torch.cat([u.index_select(0, rest)] + [s.b.new_full((n, 2), v) for v in _RESTARTS])
            u_r = _newton(s.index(idx), u0, iters - steps)
            c_r, mu_r, P_r = _certify_newton(s.index(idx), u_r, tuple(t.index_select(0, idx) for t in inst_data),
                                             compact=True, **kw)  # fmt: skip
            copy = c_r.view(-1, n).to(torch.int8).argmax(0) * n + torch.arange(n, device=dev)  # first certified copy
            u, mu, P = u.index_copy(0, rest, u_r[copy]), mu.index_copy(0, rest, mu_r[copy]), P.index_copy(0, rest, P_r[copy])
            cert = cert.index_copy(0, rest, c_r[copy])
        cert = cert.view(B, C)
        found = cert.any(-1)
        pick = torch.arange(B, device=dev) * C + cert.to(torch.int8).argmax(-1)  # the first certified system
    if not torch.is_grad_enabled() or not any(t.requires_grad for t in data):
        mean, scale = mu[pick], P[pick]
    else:  # the implicit derivative (module docstring), on the selected systems only
        k = kept[pick]
        here = torch.arange(B, device=dev)
        # each branch sees the data only where it is the one returned (no derivative through the other's
        # arithmetic, which may be singular there)
        sel = _systems_of(tuple(detach_where(k | ~found, t) for t in data), here, flat_rows[pick], flat_crd[pick], flat_sig[pick])
        up = torch.where((k | ~found).unsqueeze(-1), 0.0, u[pick])
        F, _, _, dF = _evaluate(up, sel)
        adj, det = adjugate2(dF.detach())
        _, mean_n, scale_n = _evaluate(up - torch.nan_to_num((adj @ F.unsqueeze(-1)).squeeze(-1) / det.squeeze(-1)), sel, jac=False)
        kd = _systems_of(tuple(detach_where(~k | ~found, t) for t in data), here, flat_rows[pick], flat_crd[pick], flat_sig[pick])
        mean_k = _kept_mean(kd)
        mean = torch.where(k.unsqueeze(-1), mean_k, mean_n)
        scale = torch.where(k[:, None, None], P0, scale_n)
    mean = torch.where(found.unsqueeze(-1), mean, mu0)
    scale = torch.where(found[:, None, None], scale, P0)
    slack = torch.where(found.unsqueeze(-1), 0.0, feasible_completion(A, b, mean, scale, c, form="gaussian"))
    out = Candidate(mean.to(dt), scale.to(dt), slack.to(dt), found)
    if first is not None and more_rows is not None and min(J, more_rows) > L and not bool(found.all()):
        # only where the working set holds a nearly parallel pair (one obstacle seen by several discs: the
        # pairs it lacks are what the further rows add); elsewhere its pairs were the most pressing ones
        with torch.no_grad():
            w = A.gather(1, work.unsqueeze(-1).expand(-1, -1, m))
            w = w / w.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)
            near = ((w @ w.mT) >= PARALLEL_COS).triu(1).flatten(1).any(-1)
        left = (~found & near).nonzero().squeeze(-1)
    else:
        left = None
    if left is not None and left.numel() > 0:
        again = two_row_candidates(*(t.index_select(0, left) for t in data), rho=rho, feas_tol=feas_tol, rows=more_rows,
                                   iters=iters, first=first, _beyond=L)  # fmt: skip
        out = out.index_copy(left, Candidate(*(t.to(dt) for t in again[:3]), again.found))
    return out


class TwoRows(Stage):
    """Two active rows that are not parallel (module docstring), gaussian form, ``2 <= m <= max_m``; certified by the
    KKT conditions of the full program, differentiable (implicit derivative).

    Args:
        rows: the working set (rows of least normalised margin; every pair of them is tried).
        iters: Newton steps.
        first: compact mode: the steps of a first run; the instances it leaves continue to ``iters``.
        more_rows: compact mode: the instances still left, on the further pairs of this many rows.
        phase: ``"all"`` (the whole procedure); ``"first"``, compact mode's first run only (``first`` steps on
            the plausible systems of the working set), the instances it leaves going on; ``"rest"`` (named ``"two
            rows, more"``), the rest of the procedure on what the first phase left (``resume``: its run repeated for
            the continuation's start, not certified again, nor the scale-kept points: on those instances they
            certified none), serving none in the fixed-shape modes (where ``"first"`` runs the whole fixed
            budget). The table splits the stage around
            :class:`~.native_three_rows.ThreeRows`: the first run serves most two-row programs cheaply (a car among
            cars), and the three-row programs (a CBF row with two limits) reach their stage without the
            continuation and further pairs, which cannot serve them.
        max_m: the largest control dimension it runs for (its patterns grow as ``m^2``). Default 2: on random
            general programs with ``m = 3`` the programs left by the earlier stages mostly collapse a row's scale
            (which this stage does not cover), and running it there doubled the solve time (``python
            scripts/bench_solver.py --suite general``: m = 3, J = 5, B = 1000, 1266 -> 2461 ms); a table with
            ``TwoRows(max_m=4)`` serves the programs whose scale shrinks without collapsing (a small ``c``).
    """

    name = "two rows"

    def __init__(self, rows: int = 3, iters: int = 12, first: int = 6, max_m: int = 2, more_rows: int = 6,
                 phase: str = "all") -> None:  # fmt: skip
        if phase not in ("all", "first", "rest"):
            raise ValueError(f"phase: must be one of ['all', 'first', 'rest'], got {phase!r}")
        self.rows, self.iters, self.first, self.max_m, self.more_rows = rows, iters, first, max_m, more_rows
        self.phase = phase
        if phase == "rest":
            self.name = "two rows, more"

    def applies(self, solver, *, grad_A: bool, track: bool) -> bool:
        return solver.form == "gaussian" and 2 <= solver.m <= self.max_m and solver.J >= 2

    def solve(self, solver, data, prior: Prior, *, fixed: bool) -> Candidate:
        feas_tol, _ = tolerances(torch.float64)  # it solves in float64 whatever the input dtype
        kw = dict(rho=solver.slack_penalty, feas_tol=feas_tol, rows=self.rows)
        if fixed:
            if self.phase == "rest":  # the first phase ran the whole fixed budget
                A, b, mu0, P0, c = data
                slack = feasible_completion(A, b, mu0, P0, c, form="gaussian")
                return Candidate(mu0, P0, slack, torch.zeros(A.shape[0], dtype=torch.bool, device=A.device))
            return two_row_candidates(*data, iters=self.iters, first=None, more_rows=None, **kw)
        if self.phase == "first":
            return two_row_candidates(*data, iters=self.first, first=self.first, more_rows=None, **kw)
        # "all" runs the whole procedure; "rest" resumes after the first phase's run (which served none of these)
        return two_row_candidates(*data, iters=self.iters, first=self.first, more_rows=self.more_rows,
                                  resume=self.phase == "rest", **kw)  # fmt: skip
