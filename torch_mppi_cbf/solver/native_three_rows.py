r"""Three active rows, ``m = 2``, gaussian form: Newton on the active set's optimality conditions.

What the two-row stage (:mod:`.native_two_rows`) leaves is mostly three rows binding at once: an
acceleration-controlled robot's CBF row with two of its limit rows (``scripts/bench_solver.py --suite
models``), or two discs of a footprint against one obstacle and one against another. This stage solves the
case where the three rows bind, the mean moves and the scale shrinks without collapsing.

**The system.** For an active triple ``S`` and a pattern of the mean's coordinates (each moving up, down or
staying, not both staying), stationarity in ``P`` gives, as for two rows,
``P(kappa) = (I + sum_{j in S} kappa_j a_j a_j^T)^{-1} P0`` and ``lambda_j = kappa_j n_j / (c D)``
(``n_j = ||P^T a_j||``, ``D = ||P - P0||_F``). With the mean's move ``d`` (two unknowns) the equations are

.. math::

    a_j^\top(\mu_0 + d) - b_j - c\, n_j(\kappa) = 0 \ (j \in S), \qquad
    (A_S^\top \lambda)_k = \sigma_k \ (k \text{ moving}), \qquad d_k = 0 \ (k \text{ staying}),

five equations in ``(u, d)`` with ``u_j = log(kappa_j ||a_j||^2)``, solved by Newton (analytic Jacobian, the
blocks of :func:`.native_two_rows._evaluate`; the ``5 x 5`` systems by a batched LU with one thread), each
step the best of five lengths by the residual, every triple of the :attr:`ThreeRows.rows` most pressing rows
and every pattern batched.

**Certificate.** As for two rows: a converged point (residual at rounding level) that satisfies every row
and the KKT conditions of the full program (:func:`.native_collapsed_row.kkt_certificate`) is the global
optimum.

**Derivatives.** Where the inputs require grad, one Newton step of each instance's certified system with the
data's autograd graph and the Jacobian detached: its value is the point, its derivative the implicit one of
the system (with respect to every input, ``A`` included: the equations hold the triple's rows as they are),
exact where the active triple and the pattern are stable. Where a fourth row is active at the point (four
limit rows equally tight around a nominal mean that stays), the triple's derivative misses it: those
instances are not served with a derivative (``grad_ok``) and go on. Runs in float64 whatever the input dtype.
"""

from __future__ import annotations

import itertools

import torch

from ..threads import lapack
from .native_collapsed_row import kkt_certificate
from .native_common import Candidate, Prior, Stage, constant_cache, detach_where, feasible_completion, pressing_order, tolerances
from .native_scale_only import _inverse
from .native_two_rows import _STEPS, JACOBIAN_AT_BEST, _held

__all__ = ["ThreeRows", "three_row_candidates"]


LEAD_FIRST = 1024
"""Compact mode: a batch with more systems than this runs the lead triple's first (:func:`_solve`)."""


@constant_cache(16)
def _systems(L: int, device: torch.device):
    """``(rows (C, 3) positions of the triple in the working set, sigma (C, 2))``: every triple of ``L`` rows and
    every pattern of the two coordinates but both staying."""
    triples = list(itertools.combinations(range(L), 3))
    pats = [s for s in itertools.product((-1.0, 0.0, 1.0), repeat=2) if s != (0.0, 0.0)]
    combos = [(t, s) for t in triples for s in pats]
    return (torch.tensor([t for t, _ in combos], device=device),
            torch.tensor([s for _, s in combos], dtype=torch.float64, device=device))  # fmt: skip


def _evaluate(z: torch.Tensor, a, b, mu0, P0, c, sigma, *, jac: bool = True, an2: torch.Tensor | None = None):
    """Residual ``F (N, 5)`` at ``z = (u (3), d (2))``, the point ``(mu, P)`` and (``jac``) ``dF / dz``; ``an2``:
    ``||a_j||^2 (N, 3)`` where the caller has it (Newton evaluates the same systems many times)."""
    u, d = z[:, :3], z[:, 3:]
    moving = sigma != 0
    an2 = a.square().sum(-1) if an2 is None else an2
    kap = u.exp() / an2  # (N, 3)
    M = _inverse((a.mT * kap.unsqueeze(-2)) @ a)
    P = M @ P0
    Y = a @ P
    n = Y.norm(dim=-1)
    E = P - P0
    D = E.flatten(1).norm(dim=-1)
    cD = (c * D).unsqueeze(-1)
    lam = kap * n / cD
    mu = mu0 + d
    act = (a @ mu.unsqueeze(-1)).squeeze(-1) - b - c.unsqueeze(-1) * n  # (N, 3)
    g = (lam.unsqueeze(-2) @ a).squeeze(-2)  # (N, 2)
    F = torch.cat([act, torch.where(moving, g - sigma, d)], -1)
    if not jac:
        return F, mu, P
    W = a @ M
    dn = -(Y @ Y.mT) * (W @ a.mT) / n.unsqueeze(-1)  # (N, 3, 3): dn_j / dkappa_l
    dD = -((W @ E) * Y).sum(-1) / D.unsqueeze(-1)
    dlam = (torch.diag_embed(n) + kap.unsqueeze(-1) * dn) / cD.unsqueeze(-1) - (lam / D.unsqueeze(-1)).unsqueeze(-1) * dD.unsqueeze(-2)
    k = kap.unsqueeze(-2)
    top = torch.cat([-c[:, None, None] * dn * k, a], -1)  # (N, 3, 5): activity rows
    eye2 = torch.eye(2, dtype=z.dtype, device=z.device).expand(z.shape[0], 2, 2)
    stat = torch.cat([(a.mT @ dlam) * k, torch.zeros_like(eye2)], -1)  # (N, 2, 5): stationarity rows
    stay = torch.cat([torch.zeros_like(stat[..., :3]), eye2], -1)  # d_k = 0
    bottom = torch.where(moving.unsqueeze(-1), stat, stay)
    return F, mu, P, torch.cat([top, bottom], -2)


@torch.no_grad()
def _newton(z, data, iters: int):
    """``z`` after ``iters`` Newton steps, each the best of :data:`_STEPS` by ``||F||``."""
    N = z.shape[0]
    steps = torch.tensor(_STEPS, dtype=z.dtype, device=z.device)
    S = len(_STEPS)
    def repeat(t):  # the systems S times over, one copy per step length
        return t.unsqueeze(0).expand(S, *t.shape).reshape(S * N, *t.shape[1:])

    an2 = data[0].square().sum(-1)
    dataS, an2S = tuple(repeat(t) for t in data), repeat(an2)
    F, _, _, dF = _evaluate(z, *data, an2=an2)
    rows = torch.arange(N, device=z.device)
    for _ in range(iters):
        step, info = lapack(torch.linalg.solve_ex, dF, -F.unsqueeze(-1))
        step = torch.nan_to_num(step.squeeze(-1), nan=0.0, posinf=0.0, neginf=0.0)
        step = torch.where((info == 0).unsqueeze(-1), step, 0.0)
        step = step * (3.0 / step[:, :3].abs().amax(-1, keepdim=True).clamp_min(3.0))  # u moves at most 3 per step
        zt = (z + steps[:, None, None] * step).reshape(S * N, 5)
        at_best = S * N > JACOBIAN_AT_BEST  # (as in the two-row stage's Newton)
        Ft, _, _, *dFt = _evaluate(zt, *dataS, jac=not at_best, an2=an2S)
        kbest = torch.nan_to_num(Ft.norm(dim=-1), nan=torch.inf).view(S, N).argmin(0) * N + rows
        z = zt[kbest]
        F, _, _, dF = _evaluate(z, *data, an2=an2) if at_best else (Ft[kbest], None, None, dFt[0][kbest])
    return z


def _admissible(a: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """``(N,)`` bool: the pattern ``sigma (N, 2)`` can be met by multipliers ``lambda > 0`` of the triple ``a (N, 3,
    2)`` (a necessary condition of the certificate, whose multipliers of active rows are positive): both coordinates
    moving, ``A_S^T lambda = sigma``, so ``sigma`` lies in the cone of the three rows, the union of the cones of
    their pairs in the plane (Caratheodory), tested by cross products with a margin (kept where a pair is nearly
    parallel); one moving, ``(A_S^T lambda)_k = sigma_k``, so some row has ``sigma_k a_jk > 0``. Never drops a
    system that could be certified; the fixed-shape mode keeps every system."""
    both = (sigma != 0).all(-1)
    one = (sigma.unsqueeze(-2) * a).sum(-1).amax(-1) > 0  # (N,): a row pushes the moving coordinate its way
    inside = torch.zeros_like(both)
    an = a.norm(dim=-1).amax(-1)  # (N,)
    tol_s = 1e-9 * an * sigma.norm(dim=-1)  # the margins in the units of the crosses with sigma ...
    tol_a = 1e-9 * an.square()  # ... and of those of two rows
    for i, j in ((0, 1), (0, 2), (1, 2)):
        ai, aj = a[:, i], a[:, j]
        cij = ai[:, 0] * aj[:, 1] - ai[:, 1] * aj[:, 0]
        ci = ai[:, 0] * sigma[:, 1] - ai[:, 1] * sigma[:, 0]  # cross(a_i, sigma)
        cj = sigma[:, 0] * aj[:, 1] - sigma[:, 1] * aj[:, 0]  # cross(sigma, a_j)
        flat = cij.abs() <= tol_a
        sg = torch.where(cij >= 0, 1.0, -1.0)
        inside = inside | flat | ((ci * sg >= -tol_s) & (cj * sg >= -tol_s))
    return torch.where(both, inside, one)


@torch.no_grad()
def _certified(z, data, inst, inst_of, *, rho: float, feas_tol: float, compact: bool):
    """``(certified (N,), mu, P)`` of the systems ``z (N, 5)`` on ``data``, instance ``inst (N,)`` of the batch
    ``inst_of`` (the instances' data): converged, every row held, the full program's KKT conditions. Compact mode
    tests the rows and the KKT conditions on the converged systems only (a gather)."""
    F, mu, P = _evaluate(z, *data, jac=False)
    conv = torch.isfinite(F).all(-1) & (F.abs().amax(-1) <= 1e-10)
    idx = conv.nonzero().squeeze(-1) if compact else torch.arange(z.shape[0], device=z.device)
    if compact and idx.numel() == 0:  # none converged: nothing to certify (the size is known after nonzero)
        return conv, mu, P
    pick = inst.index_select(0, idx)
    sub = tuple(t.index_select(0, pick) for t in inst_of)
    mu_i, P_i = mu.index_select(0, idx), P.index_select(0, idx)
    ok = _held(sub, mu_i, P_i, feas_tol) & kkt_certificate(*sub, mu_i, P_i, torch.zeros_like(sub[1]), rho=rho,
                                                           feas_tol=feas_tol)  # fmt: skip
    ok = ok & conv.index_select(0, idx)
    return torch.zeros_like(conv).index_copy(0, idx, ok), mu, P


def three_row_candidates(A, b, mu0, P0, c, *, rho: float, feas_tol: float, rows: int = 4, iters: int = 12,
                         first: int | None = None) -> Candidate:  # fmt: skip
    """The stage's candidate for every instance (module docstring): the first certified system's point, elsewhere
    the feasible no-change point ``(mu0, P0)`` with its least slack (not found). Where the inputs require grad,
    the certified point carries the implicit derivative of its system (module docstring).

    ``first``: compact mode (host synchronisations): ``first`` Newton steps on every system, the instances
    certified then are done, the systems of the others run the remaining ``iters - first`` steps (each
    system's iterates are those of one run of ``iters`` steps); the rows and the KKT conditions are tested on
    the converged systems only. None: fixed shapes, ``iters`` steps on every system."""
    dt = A.dtype
    graph = torch.is_grad_enabled() and any(t.requires_grad for t in (A, b, mu0, P0, c))
    A, b, mu0, P0, c = (t.to(torch.float64) for t in (A, b, mu0, P0, c))
    with torch.no_grad():
        found, mean, scale, chosen = _solve(*(t.detach() for t in (A, b, mu0, P0, c)), rho=rho, feas_tol=feas_tol,
                                            rows=rows, iters=iters, first=first)  # fmt: skip
    grad_ok = None
    if graph and chosen is not None:
        # one Newton step of the chosen system with the data's graph and the Jacobian detached: value ~z, derivative
        # the implicit one; every input (A included: the system holds the triple's rows whatever they are)
        z, tri, sig = chosen
        i = torch.arange(A.shape[0], device=A.device).unsqueeze(-1)
        sel = tuple(detach_where(~found, t) for t in (A[i, tri], b[i, tri], mu0, P0, c))
        F, _, _, dF = _evaluate(z, *sel, sig)
        step, info = lapack(torch.linalg.solve_ex, dF.detach(), F.unsqueeze(-1))
        ok = found & (info == 0)
        step = torch.where(ok.unsqueeze(-1), step.squeeze(-1), 0.0).nan_to_num(0.0, 0.0, 0.0)
        _, mu_g, P_g = _evaluate(z - step, *sel, sig, jac=False)
        mean = torch.where(ok.unsqueeze(-1), mu_g, mean)
        scale = torch.where(ok[:, None, None], P_g, scale)
        # the system's derivative is the program's only where exactly its three rows are active: at a point where
        # a fourth binds too (four limit rows equally tight, the mean at the nominal) it misses that row
        with torch.no_grad():
            Amean = (A @ mean.unsqueeze(-1)).squeeze(-1)
            margin = Amean - b - c[:, None] * (A @ scale).norm(dim=-1)
            active = (margin.abs() <= feas_tol * (1.0 + b.abs() + Amean.abs())) & (A.abs().amax(-1) > 0)
            grad_ok = ok & (active.sum(-1) == 3)
    slack = torch.where(found.unsqueeze(-1), 0.0, feasible_completion(A, b, mean, scale, c, form="gaussian"))
    return Candidate(mean.to(dt), scale.to(dt), slack.to(dt), found, None, grad_ok)


def _solve(A, b, mu0, P0, c, *, rho: float, feas_tol: float, rows: int, iters: int, first: int | None):
    """:func:`three_row_candidates` without derivatives: ``found (B,)``, ``mean``, ``scale`` and, where some system
    ran, ``(z (B, 5), triple (B, 3), sigma (B, 2))`` of each instance's chosen system (None otherwise).

    Compact mode on a large batch (more than :data:`LEAD_FIRST` systems): the systems of the lead triple (the three
    most pressing rows, the one most programs it serves have active) run first, on every instance, and only the
    instances they leave run the systems of the other triples (less arithmetic; a small batch, whose time is its
    number of operations, runs all its systems at once). Either way an instance gets a certified system's point."""
    B, J, m = A.shape
    L = min(J, rows)
    if first is not None and first < iters and L > 3 and B * _systems(L, A.device)[0].shape[0] > LEAD_FIRST:
        out = _run(A, b, mu0, P0, c, rho=rho, feas_tol=feas_tol, L=L, iters=iters, first=first, lead=True)
        left = (~out[0]).nonzero().squeeze(-1)
        if left.numel() == 0:
            return out
        rest = _run(*(t.index_select(0, left) for t in (A, b, mu0, P0, c)), rho=rho, feas_tol=feas_tol, L=L, iters=iters,
                    first=first, lead=False)  # fmt: skip
        found, mean, scale = (t.index_copy(0, left, v) for t, v in zip(out[:3], rest[:3]))
        chosen = tuple(t.index_copy(0, left, v) for t, v in zip(out[3], rest[3]))
        return found, mean, scale, chosen
    return _run(A, b, mu0, P0, c, rho=rho, feas_tol=feas_tol, L=L, iters=iters, first=first, lead=None)


def _run(A, b, mu0, P0, c, *, rho: float, feas_tol: float, L: int, iters: int, first: int | None, lead: bool | None):
    """:func:`_solve` on the systems of the lead triple only (``lead`` True), of the others (False) or all (None)."""
    B, J, m = A.shape
    dev = A.device
    found = torch.zeros(B, dtype=torch.bool, device=dev)
    mean, scale, chosen = mu0, P0, None
    if B > 0 and L >= 3:
        pos, sig = _systems(L, dev)
        if lead is not None:
            on = (pos == torch.arange(3, device=dev)).all(-1)  # the triple (0, 1, 2) of the working set
            pos, sig = pos[on if lead else ~on], sig[on if lead else ~on]
        C = pos.shape[0]
        work = pressing_order(A, b, mu0, P0, c)[:, :L]
        tri = work.gather(1, pos.reshape(1, -1).expand(B, -1)).view(B * C, 3)
        inst = torch.arange(B, device=dev).repeat_interleave(C)
        i = inst.unsqueeze(-1)
        data = (A[i, tri], b[i, tri], mu0[inst], P0[inst], c[inst], sig.repeat(B, 1))
        z = torch.cat([A.new_full((B * C, 3), -1.0), A.new_zeros(B * C, 2)], -1)
        compact = first is not None and first < iters
        system = torch.arange(B * C, device=dev)
        first_cert = torch.full((B,), B * C, dtype=torch.long, device=dev)  # the first certified system
        mu_all, P_all, z_all = mu0.index_select(0, inst), P0.index_select(0, inst), z.clone()
        tri_all, sig_all = tri, data[5]
        if compact:  # only the systems whose pattern positive multipliers can meet
            keep = _admissible(data[0], data[5]).nonzero().squeeze(-1)
            z, inst, system = z.index_select(0, keep), inst.index_select(0, keep), system.index_select(0, keep)
            data = tuple(t.index_select(0, keep) for t in data)
        done_steps = 0
        for steps in ((first, iters - first) if compact else (iters,)):
            z = _newton(z, data, steps)
            done_steps += steps
            cert, mu, P = _certified(z, data, inst, (A, b, mu0, P0, c), rho=rho, feas_tol=feas_tol, compact=compact)
            mu_all, P_all, z_all = mu_all.index_copy(0, system, mu), P_all.index_copy(0, system, P), z_all.index_copy(0, system, z)
            first_cert = first_cert.scatter_reduce(0, inst, torch.where(cert, system, B * C), "amin")
            if done_steps < iters:  # compact mode: the systems of the instances not yet certified go on
                keep = (first_cert.index_select(0, inst) == B * C).nonzero().squeeze(-1)
                if keep.numel() == 0:
                    break
                z, inst, system = z.index_select(0, keep), inst.index_select(0, keep), system.index_select(0, keep)
                data = tuple(t.index_select(0, keep) for t in data)
        found = first_cert < B * C
        pick = first_cert.clamp_max(B * C - 1)
        mean = torch.where(found.unsqueeze(-1), mu_all[pick], mu0)
        scale = torch.where(found[:, None, None], P_all[pick], P0)
        chosen = (z_all[pick], tri_all[pick], sig_all[pick])
    return found, mean, scale, chosen


class ThreeRows(Stage):
    """Three active rows (module docstring), gaussian form, ``m = 2``, with or without gradient (the implicit
    derivative of the certified system); certified by the KKT conditions of the full program.

    Args:
        rows: the working set (every triple of its rows is tried).
        iters: Newton steps.
        first: compact mode: the steps after which the instances certified stop (:func:`three_row_candidates`).
    """

    name = "three rows"

    def __init__(self, rows: int = 4, iters: int = 12, first: int = 6) -> None:
        self.rows, self.iters, self.first = rows, iters, first

    def applies(self, solver, *, grad_A: bool, track: bool) -> bool:
        return solver.form == "gaussian" and solver.m == 2 and solver.J >= 3

    def solve(self, solver, data, prior: Prior, *, fixed: bool) -> Candidate:
        feas_tol, _ = tolerances(torch.float64)  # it solves in float64 whatever the input dtype
        return three_row_candidates(*data, rho=solver.slack_penalty, feas_tol=feas_tol, rows=self.rows, iters=self.iters,
                                    first=None if fixed else self.first)
