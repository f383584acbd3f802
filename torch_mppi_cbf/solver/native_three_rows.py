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
optimum. Without gradient only (its programs go on to the interior point when a derivative is wanted).
Runs in float64 whatever the input dtype.
"""

from __future__ import annotations

import itertools

import torch

from ..threads import lapack
from .native_collapsed_row import kkt_certificate
from .native_common import Candidate, Prior, Stage, constant_cache, feasible_completion, pressing_order, tolerances
from .native_scale_only import _inverse
from .native_two_rows import _STEPS, _held

__all__ = ["ThreeRows", "three_row_candidates"]


@constant_cache(16)
def _systems(L: int, device: torch.device):
    """``(rows (C, 3) positions of the triple in the working set, sigma (C, 2))``: every triple of ``L`` rows and
    every pattern of the two coordinates but both staying."""
    triples = list(itertools.combinations(range(L), 3))
    pats = [s for s in itertools.product((-1.0, 0.0, 1.0), repeat=2) if s != (0.0, 0.0)]
    combos = [(t, s) for t in triples for s in pats]
    return (torch.tensor([t for t, _ in combos], device=device),
            torch.tensor([s for _, s in combos], dtype=torch.float64, device=device))  # fmt: skip


def _evaluate(z: torch.Tensor, a, b, mu0, P0, c, sigma, *, jac: bool = True):
    """Residual ``F (N, 5)`` at ``z = (u (3), d (2))``, the point ``(mu, P)`` and (``jac``) ``dF / dz``."""
    u, d = z[:, :3], z[:, 3:]
    moving = sigma != 0
    an2 = a.square().sum(-1)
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
    dataS = tuple(t.unsqueeze(0).expand(S, *t.shape).reshape(S * N, *t.shape[1:]) for t in data)
    F, _, _, dF = _evaluate(z, *data)
    rows = torch.arange(N, device=z.device)
    for _ in range(iters):
        step, info = lapack(torch.linalg.solve_ex, dF, -F.unsqueeze(-1))
        step = torch.nan_to_num(step.squeeze(-1), nan=0.0, posinf=0.0, neginf=0.0)
        step = torch.where((info == 0).unsqueeze(-1), step, 0.0)
        step = step * (3.0 / step[:, :3].abs().amax(-1, keepdim=True).clamp_min(3.0))  # u moves at most 3 per step
        zt = (z + steps[:, None, None] * step).reshape(S * N, 5)
        Ft, _, _, dFt = _evaluate(zt, *dataS)
        kbest = torch.nan_to_num(Ft.norm(dim=-1), nan=torch.inf).view(S, N).argmin(0) * N + rows
        z, F, dF = zt[kbest], Ft[kbest], dFt[kbest]
    return z


@torch.no_grad()
def three_row_candidates(A, b, mu0, P0, c, *, rho: float, feas_tol: float, rows: int = 4, iters: int = 12) -> Candidate:
    """The stage's candidate for every instance (module docstring): the first certified system's point, elsewhere
    the feasible no-change point ``(mu0, P0)`` with its least slack (not found)."""
    dt = A.dtype
    A, b, mu0, P0, c = (t.to(torch.float64) for t in (A, b, mu0, P0, c))
    B, J, m = A.shape
    L = min(J, rows)
    dev = A.device
    found = torch.zeros(B, dtype=torch.bool, device=dev)
    mean, scale = mu0, P0
    if B > 0 and L >= 3:
        pos, sig = _systems(L, dev)
        C = pos.shape[0]
        work = pressing_order(A, b, mu0, P0, c)[:, :L]
        tri = work.gather(1, pos.reshape(1, -1).expand(B, -1)).view(B * C, 3)
        inst = torch.arange(B, device=dev).repeat_interleave(C)
        i = inst.unsqueeze(-1)
        data = (A[i, tri], b[i, tri], mu0[inst], P0[inst], c[inst], sig.repeat(B, 1))
        z0 = torch.cat([A.new_full((B * C, 3), -1.0), A.new_zeros(B * C, 2)], -1)
        z = _newton(z0, data, iters)
        F, mu, P = _evaluate(z, *data, jac=False)
        inst_data = tuple(t.index_select(0, inst) for t in (A, b, mu0, P0, c))
        ok = torch.isfinite(F).all(-1) & (F.abs().amax(-1) <= 1e-10) & _held(inst_data, mu, P, feas_tol)
        cert = ok & kkt_certificate(*inst_data, mu, P, torch.zeros_like(inst_data[1]), rho=rho, feas_tol=feas_tol)
        cert = cert.view(B, C)
        found = cert.any(-1)
        pick = torch.arange(B, device=dev) * C + cert.to(torch.int8).argmax(-1)
        mean = torch.where(found.unsqueeze(-1), mu[pick], mu0)
        scale = torch.where(found[:, None, None], P[pick], P0)
    slack = torch.where(found.unsqueeze(-1), 0.0, feasible_completion(A, b, mean, scale, c, form="gaussian"))
    return Candidate(mean.to(dt), scale.to(dt), slack.to(dt), found)


class ThreeRows(Stage):
    """Three active rows (module docstring), gaussian form, ``m = 2``, solves without gradient only; certified by
    the KKT conditions of the full program.

    Args:
        rows: the working set (every triple of its rows is tried).
        iters: Newton steps.
    """

    name = "three rows"

    def __init__(self, rows: int = 4, iters: int = 12) -> None:
        self.rows, self.iters = rows, iters

    def applies(self, solver, *, grad_A: bool, track: bool) -> bool:
        return solver.form == "gaussian" and solver.m == 2 and solver.J >= 3 and not track

    def solve(self, solver, data, prior: Prior, *, fixed: bool) -> Candidate:
        feas_tol, _ = tolerances(torch.float64)  # it solves in float64 whatever the input dtype
        return three_row_candidates(*data, rho=solver.slack_penalty, feas_tol=feas_tol, rows=self.rows, iters=self.iters)
