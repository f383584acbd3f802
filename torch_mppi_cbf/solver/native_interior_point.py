r"""Batched primal-dual interior-point method for the safe-distribution program (the native fallback).

The program of :mod:`torch_mppi_cbf.solver.safe_distribution` (eq. ``convex_opt`` with ``norm="fro"``) is
written as a linear cone program in ``x = (d (m), t (m), vec D (m^2), t_F, s (J))`` with ``d = mu - mu0``,
``D = P - P0`` (row-major ``vec``), ``t`` the epigraph of ``|d|`` and ``t_F`` that of ``||D||_F``:

.. math::

    \min_x\ q^\top x = \textstyle\sum_k t_k + t_F + \rho \sum_j s_j
    \quad\text{s.t.}\quad h - G x \in \mathcal K ,

where the cone ``K`` is the product of

* the nonnegative orthant of ``t_k - d_k``, ``t_k + d_k`` and ``s_j`` (``2m + J`` entries),
* the second-order cone ``(t_F, vec D)`` of dimension ``m^2 + 1``,
* per row ``j`` with ``g_j = a_j^T(mu0 + d) - b_j + s_j`` and ``w_j = (P0 + D)^T a_j``:
  ``(g_j, c w_j)`` in the SOC of dimension ``m + 1`` (``form="gaussian"``), or the rotated cone
  ``g_j >= c ||w_j||^2  <=>  (g_j + 1, 2 sqrt(c) w_j, g_j - 1)`` in the SOC of dimension ``m + 2``
  (``form="paper"``, the Schur complement of the LMI of eq. ``SDP for MPPI_CBF``).

The solver is the path-following method of CVXOPT's ``coneqp`` (Vandenberghe 2010, "The CVXOPT linear
and quadratic cone program solvers") without equality constraints: Nesterov-Todd scaling, Mehrotra
predictor-corrector, the dense ``n x n`` normal equations ``G^T W^{-2} G`` (``n = 2m + m^2 + 1 + J``,
at most 33 for ``m = 4``, ``J = 8``) by batched Cholesky; both directions without iterative refinement (the
predictor's only sets the step to the boundary and the centring; the corrector's loss of accuracy near active
cones only perturbs the step, which the polish corrects: on random general programs of both forms, m = 2 to 4,
J = 2 to 8, the points with and without a refinement step agree to 5e-13, and it takes 17 % less time without). With the
fixed budget (``check_every=0``) every instance runs the same number of iterations, converged ones frozen
(step zero), and nothing synchronises with the host; with an early-exit test every ``check_every``
iterations, the instances finished then leave the batch. It stops at ``1e-10`` (relative residuals) and the
Newton polish (:func:`polish`) takes the point to rounding level.

Differentiation is implicit, at the returned point ``(x, s, z)``: with ``F1 = G^T z + q`` and
``F2 = G x + s - h`` rebuilt from the differentiable data ``(G(theta), h(theta))`` and the complementarity
linearised with the final NT scaling ``W``, one Newton step ``dx = (G^T W^{-2} G)^{-1} (-F1 - G^T W^{-2}
F2)`` has value ~0 and the implicit-function derivative as its derivative; the solver returns
``x + (dx - dx.detach())``. This is the derivative of the central-path point at the final (tiny) ``mu``:
away from changes of the active set it equals the derivative of the solution up to ``O(mu)``; at a change
it is a smoothed (averaged) generalised derivative.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..threads import lapack
from .native_common import Candidate, Prior, Stage

__all__ = ["InteriorPoint", "interior_point", "screen_rows"]


@dataclass(frozen=True)
class ConeLayout:
    """Index layout of variables and cones for given ``(m, J, form)``."""

    m: int
    J: int
    form: str

    @property
    def n(self) -> int:
        """Number of variables ``2m + m^2 + 1 + J``."""
        return 2 * self.m + self.m * self.m + 1 + self.J

    @property
    def nl(self) -> int:
        """Orthant entries ``2m + J``."""
        return 2 * self.m + self.J

    @property
    def kf(self) -> int:
        """Dimension of the Frobenius cone."""
        return self.m * self.m + 1

    @property
    def kr(self) -> int:
        """Dimension of one row cone."""
        return self.m + 1 if self.form == "gaussian" else self.m + 2

    @property
    def M(self) -> int:
        """Total cone dimension."""
        return self.nl + self.kf + self.J * self.kr

    @property
    def degree(self) -> int:
        """Barrier degree: one per orthant entry and one per second-order cone."""
        return self.nl + 1 + self.J

    # variable offsets
    @property
    def o_t(self) -> int:
        return self.m

    @property
    def o_D(self) -> int:
        return 2 * self.m

    @property
    def o_tF(self) -> int:
        return 2 * self.m + self.m * self.m

    @property
    def o_s(self) -> int:
        return 2 * self.m + self.m * self.m + 1


# --------------------------------------------------------------------------------------------------
# Problem data
# --------------------------------------------------------------------------------------------------


def build_problem(
    lay: ConeLayout, A: torch.Tensor, b: torch.Tensor, mu0: torch.Tensor, P0: torch.Tensor, c: torch.Tensor, rho: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``G (B, M, n)``, ``h (B, M)``, ``q (n,)`` of the cone program (differentiable in the data)."""
    m, J, n = lay.m, lay.J, lay.n
    B = A.shape[0]
    dtype, device = A.dtype, A.device
    # Constant blocks: orthant rows t - d, t + d, s and the Frobenius cone (t_F, vec D), as h - G x.
    G_lp = torch.zeros(lay.nl, n, dtype=dtype, device=device)
    eye_m = torch.eye(m, dtype=dtype, device=device)
    G_lp[:m, :m] = eye_m
    G_lp[:m, lay.o_t : lay.o_t + m] = -eye_m
    G_lp[m : 2 * m, :m] = -eye_m
    G_lp[m : 2 * m, lay.o_t : lay.o_t + m] = -eye_m
    G_lp[2 * m :, lay.o_s :] = -torch.eye(J, dtype=dtype, device=device)
    G_f = torch.zeros(lay.kf, n, dtype=dtype, device=device)
    G_f[0, lay.o_tF] = -1.0
    G_f[1:, lay.o_D : lay.o_D + m * m] = -torch.eye(m * m, dtype=dtype, device=device)

    # Row cones. g_j = a_j^T mu0 - b_j + a_j^T d + s_j; (D^T a_j)_l = sum_k a_jk D_kl, i.e. the
    # (m, m^2) matrix kron(a_j^T, I_m) acting on the row-major vec(D).
    Amu0 = (A @ mu0.unsqueeze(-1)).squeeze(-1)  # (B, J)
    v = (A @ P0)  # (B, J, m): row j is (P0^T a_j)^T
    lin_g = torch.zeros(B, J, n, dtype=dtype, device=device)
    lin_g = lin_g.index_copy(2, torch.arange(m, device=device), A)
    lin_g = lin_g + torch.nn.functional.pad(
        torch.eye(J, dtype=dtype, device=device).expand(B, J, J), (lay.o_s, 0)
    )
    kron = (A[:, :, None, :, None] * eye_m[None, None, :, None, :]).reshape(B, J, m, m * m)  # (B,J,l,k*m+l')
    lin_w = torch.nn.functional.pad(kron, (lay.o_D, n - lay.o_D - m * m))  # (B, J, m, n)
    g0 = Amu0 - b
    if lay.form == "gaussian":
        cc = c[:, None, None, None]
        L = torch.cat([lin_g.unsqueeze(2), cc * lin_w], dim=2)  # (B, J, m+1, n)
        h_r = torch.cat([g0.unsqueeze(-1), c[:, None, None] * v], dim=-1)  # (B, J, m+1)
    else:
        sc = 2.0 * c.sqrt()
        L = torch.cat([lin_g.unsqueeze(2), sc[:, None, None, None] * lin_w, lin_g.unsqueeze(2)], dim=2)
        h_r = torch.cat([(g0 + 1.0).unsqueeze(-1), sc[:, None, None] * v, (g0 - 1.0).unsqueeze(-1)], dim=-1)
    G = torch.cat(
        [G_lp.expand(B, -1, -1), G_f.expand(B, -1, -1), -L.reshape(B, J * lay.kr, n)], dim=1
    )
    h = torch.cat([torch.zeros(B, lay.nl + lay.kf, dtype=dtype, device=device), h_r.reshape(B, -1)], dim=1)
    q = torch.zeros(n, dtype=dtype, device=device)
    q[lay.o_t : lay.o_t + m] = 1.0
    q[lay.o_tF] = 1.0
    q[lay.o_s :] = rho
    return G, h, q


# --------------------------------------------------------------------------------------------------
# Cone algebra on flat vectors (B, M). Every orthant entry is treated as a one-dimensional second-order
# cone, so the whole product cone is a list of SOCs described by segment matrices: one code path, a
# handful of matmuls per operation, no concatenation.
# --------------------------------------------------------------------------------------------------


class Cones:
    """Jordan algebra, NT scaling and step lengths on the product cone of a :class:`ConeLayout`."""

    def __init__(self, lay: ConeLayout) -> None:
        self.lay = lay
        dims = [1] * lay.nl + [lay.kf] + [lay.kr] * lay.J
        self.dims = dims
        self._cache: dict = {}

    def consts(self, dtype: torch.dtype, device: torch.device):
        """``(S (M, nc) membership, head (M,) mask, tail (M,) mask, jsign (M,), hidx (nc,))``."""
        key = (dtype, device)
        if key not in self._cache:
            with torch.inference_mode(False):  # cached beyond the call: never inference tensors (see .native_common)
                self._cache[key] = self._build(dtype, device)
        return self._cache[key]

    def _build(self, dtype: torch.dtype, device: torch.device):
        M, nc = self.lay.M, len(self.dims)
        S = torch.zeros(M, nc, dtype=dtype)
        head = torch.zeros(M, dtype=dtype)
        hidx = torch.zeros(nc, dtype=torch.long)
        o = 0
        for k, d in enumerate(self.dims):
            S[o : o + d, k] = 1.0
            head[o] = 1.0
            hidx[k] = o
            o += d
        tail = 1.0 - head
        jsign = head - tail
        return tuple(t.to(device) for t in (S, head, tail, jsign, hidx))

    def unit(self, like: torch.Tensor) -> torch.Tensor:
        return self.consts(like.dtype, like.device)[1]

    def min_eig(self, x: torch.Tensor) -> torch.Tensor:
        """``(B,)`` smallest spectral value ``x_0 - ||x_1||`` over all cones."""
        S, head, tail, jsign, hidx = self.consts(x.dtype, x.device)
        n1 = ((x * tail).square() @ S).sqrt()
        return (x[..., hidx] - n1).amin(-1)

    def det(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, nc)`` ``x0^2 - ||x1||^2`` as ``(x0 - ||x1||)(x0 + ||x1||)`` (no cancellation)."""
        S, head, tail, jsign, hidx = self.consts(x.dtype, x.device)
        n1 = ((x * tail).square() @ S).sqrt()
        x0 = x[..., hidx]
        return (x0 - n1) * (x0 + n1)

    def prod(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Jordan product ``x o y = (x^T y, x0 y1 + y0 x1)`` per cone."""
        S, head, tail, jsign, hidx = self.consts(x.dtype, x.device)
        x0 = x[..., hidx] @ S.T
        y0 = y[..., hidx] @ S.T
        return head * (((x * y) @ S) @ S.T) + tail * (x0 * y + y0 * x)

    def div(self, lam: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """``u`` with ``lam o u = r`` (``lam`` in the interior)."""
        S, head, tail, jsign, hidx = self.consts(lam.dtype, lam.device)
        l0 = lam[..., hidx]
        u0 = (l0 * r[..., hidx] - (lam * r * tail) @ S) / self.det(lam)
        u0e = u0 @ S.T
        return head * u0e + tail * (r - u0e * lam) / (l0 @ S.T)

    def nt_scaling(self, s: torch.Tensor, z: torch.Tensor):
        """NT scaling ``W = beta (2 v v^T - J)`` per cone (``W z = W^{-1} s = lambda``).

        Returns ``((beta (B, nc), v (B, M)), lam (B, M))`` (Vandenberghe 2010, Sec. 4).
        """
        S, head, tail, jsign, hidx = self.consts(s.dtype, s.device)
        ds, dz = self.det(s), self.det(z)
        sbar = s / (ds.sqrt() @ S.T)
        zbar = z / (dz.sqrt() @ S.T)
        gamma = ((1.0 + (sbar * zbar) @ S) / 2.0).sqrt()
        wbar = (sbar + jsign * zbar) / ((2.0 * gamma) @ S.T)
        v = (wbar + head) / ((2.0 * (wbar[..., hidx] + 1.0)).sqrt() @ S.T)
        beta = (ds / dz).sqrt().sqrt()
        scaling = (beta, v)
        return scaling, self.apply_w(scaling, z)

    def apply_w(self, scaling, x: torch.Tensor, inverse: bool = False) -> torch.Tensor:
        """``W x`` or ``W^{-1} x`` for ``x (B, M)``."""
        S, head, tail, jsign, hidx = self.consts(x.dtype, x.device)
        beta, v = scaling
        vv = jsign * v if inverse else v
        out = 2.0 * vv * (((vv * x) @ S) @ S.T) - jsign * x
        be = beta @ S.T
        return out / be if inverse else out * be

    def apply_winv_mat(self, scaling, G: torch.Tensor) -> torch.Tensor:
        """``W^{-1} G`` for ``G (B, M, n)``. The per-cone sums ``(Jv)^T G`` by the layout's blocks (the orthant's
        entries, the Frobenius cone, the ``J`` row cones of one size), not by products with the segment matrix:
        on a CPU a batched product with a broadcast ``(nc, M)`` factor costs about twice the slices and sums at
        the interior point's batches of a few hundred programs."""
        S, head, tail, jsign, hidx = self.consts(G.dtype, G.device)
        beta, v = scaling
        nl, kf, kr, J = self.lay.nl, self.lay.kf, self.lay.kr, self.lay.J
        jv = (jsign * v).unsqueeze(-1)  # (B, M, 1)
        X = jv * G
        proj = torch.cat([X[:, :nl], X[:, nl : nl + kf].sum(1, keepdim=True), X[:, nl + kf :].unflatten(1, (J, kr)).sum(2)], 1)
        each = torch.cat([proj[:, :nl], proj[:, nl : nl + 1].expand(-1, kf, -1), proj[:, nl + 1 :].repeat_interleave(kr, 1)], 1)
        out = 2.0 * jv * each - jsign[:, None] * G  # (B, M, n): (Jv)^T G of each entry's cone
        return out / (beta @ S.T).unsqueeze(-1)

    def max_step(self, lam: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """``(B,)`` the largest ``alpha`` with ``lam + alpha d`` in the cone (``inf`` if unbounded).

        ``lam + alpha d in K <=> e + alpha P(lam^{-1/2}) d in K``; with ``u = lam / sqrt(det lam)``,
        ``P(lam^{-1/2}) = det(lam)^{-1/2} [[u0, -u1^T], [-u1, I + u1 u1^T / (1 + u0)]]`` (a Lorentz boost).
        """
        S, head, tail, jsign, hidx = self.consts(lam.dtype, lam.device)
        a = self.det(lam).sqrt()  # (B, nc)
        u = lam / (a @ S.T)
        u0 = u[..., hidx]
        d0 = d[..., hidx]
        ut = u * tail
        u1d1 = (ut * d) @ S
        y0 = (u0 * d0 - u1d1) / a
        y1 = (tail * d - ut * (d0 @ S.T) + ut * ((u1d1 / (1.0 + u0)) @ S.T)) / (a @ S.T)
        worst = ((y1.square() @ S).sqrt() - y0).amax(-1)
        return torch.where(worst > 0, 1.0 / worst.clamp_min(1e-300), torch.full_like(worst, float("inf")))


# --------------------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IPMSettings:
    """Iteration budget and tolerances (relative to ``max(1, ||h||)`` and ``max(1, ||q||)``)."""

    max_iter: int
    feastol: float
    gaptol: float
    converged_tol: float
    check_every: int = 0  # 0: never synchronise (fixed budget); k: early exit test every k iterations


def default_settings(dtype: torch.dtype, check_every: int = 0) -> IPMSettings:
    if dtype == torch.float64:
        return IPMSettings(max_iter=40, feastol=1e-10, gaptol=1e-11, converged_tol=1e-8, check_every=check_every)
    return IPMSettings(max_iter=30, feastol=1e-6, gaptol=1e-6, converged_tol=1e-3, check_every=check_every)


def _gx(G: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``G x`` for ``G (B, M, n)``, ``x (B, n)``, as the row ``x^T G^T``: on a CPU a batched product with one row
    takes a quarter to a half of the time of the same product with one column (``(B, M, n) @ (B, n, 1)``)."""
    return (x.unsqueeze(-2) @ G.mT).squeeze(-2)


def _gtz(G: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """``G^T z`` for ``G (B, M, n)``, ``z (B, M)``, as the row ``z^T G`` (:func:`_gx`)."""
    return (z.unsqueeze(-2) @ G).squeeze(-2)


def _solve_normal(Gs: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve ``(Gs^T Gs) x = rhs`` for a batch, by Cholesky with a tiny diagonal shift."""
    H = Gs.mT @ Gs
    n = H.shape[-1]
    diag = H.diagonal(dim1=-2, dim2=-1)
    eps = torch.finfo(H.dtype).eps
    H = H + torch.diag_embed(eps * (1.0 + diag))
    L, _ = torch.linalg.cholesky_ex(H)
    return torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)


def strictly_feasible_start(
    lay: ConeLayout, A: torch.Tensor, b: torch.Tensor, mu0: torch.Tensor, P0: torch.Tensor, c: torch.Tensor, rho: float
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""A strictly feasible primal ``x`` and dual ``z`` in closed form (the method is then feasible-start).

    Primal: ``d = 0``, ``D = 0``, ``t = 1``, ``t_F = 1`` and ``s_j = 1 + max(0, spread_j - (a_j^T mu0 - b_j))``.
    Dual (``q = -G^T z``): row cones ``(eta, 0)`` with ``eta = min(1/2, rho/2) / (1 + sum_j ||a_j||_inf)``,
    orthant ``z^\pm_k = (1 \mp sigma_k) / 2`` with ``sigma_k = eta sum_j a_jk`` (so ``|sigma_k| <= 1/2``),
    ``z_{s_j} = rho - eta``, Frobenius cone ``(1, 0)``.
    """
    B, J, m = A.shape
    r0 = (A @ P0).norm(dim=-1)
    spread0 = c[:, None] * (r0.square() if lay.form == "paper" else r0)
    g0 = (A @ mu0.unsqueeze(-1)).squeeze(-1) - b
    x = A.new_zeros(B, lay.n)
    x[:, lay.o_t : lay.o_t + m] = 1.0
    x[:, lay.o_tF] = 1.0
    x[:, lay.o_s :] = 1.0 + (spread0 - g0).clamp_min(0.0)
    eta = min(0.5, 0.5 * rho) / (1.0 + A.abs().amax(-1).sum(-1))  # (B,)
    sigma = eta[:, None] * A.sum(1)  # (B, m)
    z = A.new_zeros(B, lay.M)
    z[:, :m] = (1.0 + sigma) / 2.0  # t - d >= 0
    z[:, m : 2 * m] = (1.0 - sigma) / 2.0  # t + d >= 0
    z[:, 2 * m : lay.nl] = rho - eta[:, None]
    z[:, lay.nl] = 1.0
    heads = lay.nl + lay.kf + lay.kr * torch.arange(J, device=A.device)
    z[:, heads] = eta[:, None]
    return x, z


def ipm_solve(
    G: torch.Tensor, h: torch.Tensor, q: torch.Tensor, start: tuple[torch.Tensor, torch.Tensor], cones: Cones, settings: IPMSettings
):
    """Solve ``min q^T x s.t. G x + s = h, s in K`` for a batch (all inputs detached).

    With ``settings.check_every = k > 0`` the instances found done at a test (every ``k`` iterations: converged,
    stalled at the rounding floor, or not finite) leave the batch, their best iterate written out, so that the
    later iterations run on the instances still open only (host synchronisations at each test: the tests of the
    mask and the gathers); with ``k = 0``
    every instance runs the whole budget, done ones frozen (step zero), on fixed shapes.

    Args:
        G: ``(B, M, n)``.
        h: ``(B, M)``.
        q: ``(n,)``.
        start: strictly feasible ``(x (B, n), z (B, M))``.
        cones: cone layout and algebra.
        settings: iteration budget and tolerances.

    Returns:
        ``x (B, n)``, ``s (B, M)``, ``z (B, M)`` and ``converged (B,)`` bool.
    """
    B, M, n = G.shape
    dtype = G.dtype
    e = cones.unit(G)
    deg = cones.lay.degree
    hn = torch.linalg.vector_norm(h, dim=-1).clamp_min(1.0)
    qn = torch.linalg.vector_norm(q).clamp_min(1.0)

    x, z = start
    s = h - _gx(G, x)

    done = torch.zeros(B, dtype=torch.bool, device=G.device)
    # The best iterate so far (by the largest of the three relative residuals) is what is returned:
    # once the gap reaches rounding level, further steps can only lose accuracy (the unscaled dual
    # update W^{-1} dz~ amplifies rounding on nearly active cones).
    best = (x, s, z)
    best_merit = torch.full((B,), float("inf"), dtype=dtype, device=G.device)
    # early exit: the output, written as instances finish; `act` maps the open batch to the full one
    out, act = None, None

    def residuals(x, s, z):
        rx = _gtz(G, z) + q
        rz = _gx(G, x) + s - h
        gap = (s * z).sum(-1)
        pres = torch.linalg.vector_norm(rz, dim=-1) / hn
        dres = torch.linalg.vector_norm(rx, dim=-1) / qn
        relgap = gap / hn  # absolute in the scale of the data: the rho-weighted cost would hide errors in x
        return rx, rz, gap, pres, dres, relgap

    for it in range(settings.max_iter):
        rx, rz, gap, pres, dres, relgap = residuals(x, s, z)
        finite = torch.isfinite(x).all(-1) & torch.isfinite(s).all(-1) & torch.isfinite(z).all(-1)
        merit = torch.where(finite, torch.maximum(torch.maximum(pres, dres), relgap.abs()), torch.full_like(pres, float("inf")))
        better = merit < best_merit
        best_merit = torch.where(better, merit, best_merit)
        bx = better.unsqueeze(-1)
        best = tuple(torch.where(bx, new, old) for new, old in zip((x, s, z), best))
        ok = (pres <= settings.feastol) & (dres <= settings.feastol) & (relgap <= settings.gaptol)
        done = done | ok | ~finite
        if settings.check_every and it % settings.check_every == 0:
            # an instance whose best merit is converged but stalled (less than halved since the last
            # check: the rounding floor of the scaled normal equations, module docstring) is done too:
            # further iterations would not change the best iterate it returns (the polish finishes it)
            if it > 0:
                done = done | ((best_merit > 0.5 * checked) & (best_merit <= settings.converged_tol))
            checked = best_merit
            if bool(done.any()):  # the finished instances leave the batch (their best is final)
                if out is None:
                    out = [t.clone() for t in best] + [best_merit.clone()]
                    act = torch.arange(B, device=G.device)
                fin = act[done]
                for o, t in zip(out, (*best, best_merit)):
                    o.index_copy_(0, fin, t[done])
                if bool(done.all()):
                    return (*out[:3], out[3] <= settings.converged_tol)
                keep = ~done
                act = act[keep]
                G, h, hn, x, s, z, best_merit, checked, gap, rx, rz = (
                    t[keep] for t in (G, h, hn, x, s, z, best_merit, checked, gap, rx, rz))
                best = tuple(t[keep] for t in best)
                done = done[keep]
        mu = gap / deg
        scaling, lam = cones.nt_scaling(s, z)
        Gs = cones.apply_winv_mat(scaling, G)  # (B, M, n) = W^{-1} G
        H = Gs.mT @ Gs
        Hd = H.diagonal(dim1=-2, dim2=-1)
        H = H + torch.diag_embed(torch.finfo(dtype).eps * (1.0 + Hd))
        L, _ = torch.linalg.cholesky_ex(H)
        def solve(bx, bz, bs):
            # G^T dz = bx, G dx + ds = bz, lam o (W dz + W^{-1} ds) = bs, via the normal equations;
            # also the scaled directions W^{-1} ds = u - dz~ and W dz = dz~ (for the step lengths)
            u = cones.div(lam, bs)
            v = u - cones.apply_w(scaling, bz, inverse=True)
            dx = torch.cholesky_solve((bx - _gtz(Gs, v)).unsqueeze(-1), L).squeeze(-1)
            dz_t = _gx(Gs, dx) + v
            ds_t = u - dz_t
            return dx, cones.apply_w(scaling, ds_t), cones.apply_w(scaling, dz_t, inverse=True), ds_t, dz_t

        def kkt(bs):
            # without iterative refinement (CVXOPT refines each solve once on the unscaled residuals): the scaled
            # solve's loss of accuracy in dz = W^{-1} dz~ near active cones only perturbs the direction, and the
            # Newton polish after the iterations takes the point to rounding level (module docstring)
            return solve(-rx, -rz, bs)

        def max_step(ds_t, dz_t):  # the step to the boundary of both, one call on the stacked pair
            both = cones.max_step(lam.repeat(2, 1), torch.cat([ds_t, dz_t]))
            return torch.minimum(both[: lam.shape[0]], both[lam.shape[0] :])

        lam2 = cones.prod(lam, lam)
        dx_a, _, _, ds_a, dz_a = kkt(-lam2)  # the predictor: the step to the boundary and the centering
        step_a = max_step(ds_a, dz_a).clamp(max=1.0)
        dsdz = (ds_a * dz_a).sum(-1)
        sig = ((1.0 - step_a) + step_a * step_a * dsdz / gap.clamp_min(torch.finfo(dtype).tiny)).clamp(0.0, 1.0) ** 3
        bs = -lam2 - cones.prod(ds_a, dz_a) + (sig * mu).unsqueeze(-1) * e
        dx, ds, dz, ds_t, dz_t = kkt(bs)
        step = (0.99 * max_step(ds_t, dz_t)).clamp(max=1.0)
        step = torch.where(done | ~torch.isfinite(step), torch.zeros_like(step), step)
        upd = step.unsqueeze(-1)
        x = x + upd * dx.nan_to_num()
        s = s + upd * ds.nan_to_num()
        z = z + upd * dz.nan_to_num()

    rx, rz, gap, pres, dres, relgap = residuals(x, s, z)
    finite = torch.isfinite(x).all(-1) & torch.isfinite(s).all(-1) & torch.isfinite(z).all(-1)
    merit = torch.where(finite, torch.maximum(torch.maximum(pres, dres), relgap.abs()), torch.full_like(pres, float("inf")))
    better = (merit < best_merit).unsqueeze(-1)
    x, s, z = (torch.where(better, new, old) for new, old in zip((x, s, z), best))
    best_merit = torch.minimum(merit, best_merit)
    if out is not None:
        for o, t in zip(out, (x, s, z, best_merit)):
            o.index_copy_(0, act, t)
        x, s, z, best_merit = out
    return x, s, z, best_merit <= settings.converged_tol


def _kkt_matrix(G: torch.Tensor, s: torch.Tensor, z: torch.Tensor, cones: Cones) -> torch.Tensor:
    """``(B, n + M, n + M)`` Jacobian of ``F = (G^T z + q, G x + s - h, s o z)`` in ``(x, z, s)``,
    ``[[0, G^T, 0], [G, 0, I], [0, Arw(s), Arw(z)]]`` (``Arw(v) y = v o y``, the Jordan product), with ``ds``
    eliminated through its identity block (``ds = -F_2 - G dx``): ``[[0, G^T], [-Arw(z) G, Arw(s)]]`` in
    ``(dx, dz)``, right-hand side ``(-F_1, -F_3 + z o F_2)`` (:func:`_newton_rhs`). Exact (the same step;
    the determinants agree up to sign), and ``(n + M)^3`` against ``(n + 2M)^3`` for the factorisation."""
    B, M, n = G.shape
    S, head, tail, jsign, hidx = cones.consts(G.dtype, G.device)
    same = S @ S.T  # (M, M) entries of one cone
    to_head = same * head[None, :]  # [i, j] = 1 if j is the head of the cone of i

    def arrow(v):  # (B, M, M) with arrow(v) y = v o y
        v0 = v[..., hidx] @ S.T
        return head[:, None] * same * v[:, None, :] + torch.diag_embed(tail * v0) + (tail * v)[..., None] * to_head

    return torch.cat(
        [torch.cat([G.new_zeros(B, n, n), G.mT], -1), torch.cat([-(arrow(z) @ G), arrow(s)], -1)], 1
    )


def _newton_rhs(F1: torch.Tensor, F2: torch.Tensor, F3: torch.Tensor | None, z: torch.Tensor, cones: Cones) -> torch.Tensor:
    """``(B, n + M)`` right-hand side of :func:`_kkt_matrix`'s reduced system for ``J_F d = -F`` (``F3`` None:
    zero)."""
    low = cones.prod(z, F2) if F3 is None else cones.prod(z, F2) - F3
    return torch.cat([-F1, low], -1)


def _factor(Jf: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """LU of ``Jf (B, N, N)`` and ``(B,)`` bool: the factorisation is usable (no zero pivot, finite,
    pivots above ``N eps`` of the largest). Unusable instances are factorised as the identity, so that
    solves (and their derivatives) stay finite; callers mask their result."""
    N = Jf.shape[-1]
    with torch.no_grad():
        LU, piv, info = lapack(torch.linalg.lu_factor_ex, Jf.detach())
        d = LU.diagonal(dim1=-2, dim2=-1).abs()
        ok = (info == 0) & torch.isfinite(LU).flatten(1).all(-1)
        ok = ok & (d.amin(-1) > N * torch.finfo(Jf.dtype).eps * d.amax(-1))
        # the identity's factorisation: LU = I, pivots 1..N (LAPACK's 1-based convention)
        LU = torch.where(ok[:, None, None], LU, torch.eye(N, dtype=Jf.dtype, device=Jf.device))
        piv = torch.where(ok[:, None], piv, torch.arange(1, N + 1, dtype=piv.dtype, device=piv.device))
    return LU, piv, ok


def _kkt_merit(G, h, q, x, s, z, cones) -> torch.Tensor:
    """``(B,)`` largest of the relative residuals of ``F`` (as :func:`ipm_solve` measures them, with the
    norm of ``s o z`` in place of the gap, which can be negative off the cone)."""
    hn = torch.linalg.vector_norm(h, dim=-1).clamp_min(1.0)
    qn = torch.linalg.vector_norm(q).clamp_min(1.0)
    rx = torch.linalg.vector_norm(_gtz(G, z) + q, dim=-1) / qn
    rz = torch.linalg.vector_norm(_gx(G, x) + s - h, dim=-1) / hn
    rc = torch.linalg.vector_norm(cones.prod(s, z), dim=-1) / hn
    merit = torch.maximum(torch.maximum(rx, rz), rc)
    finite = torch.isfinite(x).all(-1) & torch.isfinite(s).all(-1) & torch.isfinite(z).all(-1)
    return torch.where(finite, merit, torch.full_like(merit, float("inf")))


def polish(
    G: torch.Tensor, h: torch.Tensor, q: torch.Tensor, x: torch.Tensor, s: torch.Tensor, z: torch.Tensor,
    cones: Cones, steps: int = 2,
):
    r"""Refine an interior-point solution by Newton steps on the optimality conditions (all detached).

    The interior point stops where rounding in its NT-scaled normal equations stalls it (measured: the
    gap ``s^T z`` near ``1e-7`` on paper-form instances with two active rows, the solution then ~1e-8
    from the optimum, and a different batch composition stalls it elsewhere at that level). The
    optimality conditions ``F = (G^T z + q, G x + s - h, s o z) = 0`` have a nonsingular Jacobian at a
    strictly complementary solution, so full Newton steps from there converge quadratically (to
    ~1e-15). A step is kept only where it lowers the residual and leaves ``s`` and ``z`` in the cone
    up to ``1e-9 (1 + max |.|)``; where the Jacobian is singular (a degenerate instance) the point is
    returned unchanged.

    Returns:
        ``x, s, z`` and the ``(B,)`` merit of the returned point.
    """
    merit = _kkt_merit(G, h, q, x, s, z, cones)
    n, M = G.shape[2], G.shape[1]
    for _ in range(steps):
        LU, piv, ok = _factor(_kkt_matrix(G, s, z, cones))
        F1 = _gtz(G, z) + q
        F2 = _gx(G, x) + s - h
        d = torch.linalg.lu_solve(LU, piv, _newton_rhs(F1, F2, cones.prod(s, z), z, cones).unsqueeze(-1)).squeeze(-1)
        dx = d[:, :n]
        xn, zn, sn = x + dx, z + d[:, n:], s - F2 - _gx(G, dx)
        mn = _kkt_merit(G, h, q, xn, sn, zn, cones)
        slack_s = 1e-9 * (1.0 + sn.abs().amax(-1))
        slack_z = 1e-9 * (1.0 + zn.abs().amax(-1))
        keep = ok & (mn < merit) & (cones.min_eig(sn) >= -slack_s) & (cones.min_eig(zn) >= -slack_z)
        k = keep.unsqueeze(-1)
        x, s, z = torch.where(k, xn, x), torch.where(k, sn, s), torch.where(k, zn, z)
        merit = torch.where(keep, mn, merit)
    return x, s, z, merit


PINV_RTOL = 1e-12
"""Relative cut-off of :func:`_least_squares_step`'s pseudo-inverse: at the degenerate points of the
programs tested the singular values of the degeneracy sit at 1e-18 to 1e-21 of the largest, the others above
3e-8 (float64)."""


def _least_squares_step(K: torch.Tensor, rhs: torch.Tensor, n: int) -> torch.Tensor:
    """``(B, n)``: the ``x``-part of the least-squares solution ``K^+ rhs`` of the reduced Newton system ``K``
    (detached, singular) with the differentiable ``rhs`` (zero where either is not finite)."""
    with torch.no_grad():
        finite = torch.isfinite(K).flatten(1).all(-1) & torch.isfinite(rhs).all(-1)
        eye = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)
        pinv = torch.linalg.pinv(torch.where(finite[:, None, None], K, eye), rtol=PINV_RTOL)
    d = (pinv @ torch.where(finite[:, None], rhs, 0.0).unsqueeze(-1)).squeeze(-1)[:, :n]
    return torch.where(finite[:, None], d, 0.0)


def implicit_step(
    G: torch.Tensor, h: torch.Tensor, q: torch.Tensor, x: torch.Tensor, s: torch.Tensor, z: torch.Tensor, cones: Cones,
    return_ok: bool = False, fixed: bool = False,
):
    """``x`` carrying the implicit-function derivative of the solution with respect to ``(G, h)``.

    ``x, s, z`` are the detached solver output; ``G, h`` carry the graph of the problem data. With
    ``F = (G^T z + q, G x + s - h, s o z)`` (complementarity as the Jordan product), one Newton step
    ``dx`` of ``J_F [dx; dz; ds] = -F`` with ``J_F = [[0, G^T, 0], [G, 0, I], [0, Arw(s), Arw(z)]]``
    detached and ``F`` differentiable has value ~0 and derivative ``-J_F^{-1} dF/dtheta``, the
    implicit-function derivative (OptNet). ``J_F`` is nonsingular and well conditioned at a strictly
    complementary solution, unlike the NT-scaled normal equations at tiny ``mu``, so it is solved
    densely, ``ds`` eliminated (:func:`_kkt_matrix`: size ``n + M``, at most 114), for the interior-point
    instances only. Where ``J_F`` is singular (a degenerate solution: the programs with slack whose scale
    collapses to zero put every row cone at its apex, and the multipliers are not unique) the step is the
    least-squares one, ``J_F^+ (-F)`` (:func:`_least_squares_step`): its ``x``-part is the derivative wherever
    the solution is differentiable there (it matches central differences and the cvxpylayers backend, test),
    and a generalised derivative where it is not. ``fixed``: no host synchronisation (the fixed-shape modes,
    and always under ``torch.compile``): the pseudo-inverse of every instance's matrix, the least-squares step
    taken where the factorisation is not usable; otherwise of the singular ones only (an index of them). The
    returned tensor equals ``x`` in value; with ``return_ok``, also the ``(B,)`` mask of the instances whose
    ``J_F`` was factorised (not singular).
    """
    B, M, n = G.shape
    K = _kkt_matrix(G.detach(), s, z, cones)
    LU, piv, ok = _factor(K)
    F1 = _gtz(G, z) + q
    F2 = _gx(G, x) + s - h
    rhs = _newton_rhs(F1, F2, None, z, cones)
    dx = torch.linalg.lu_solve(LU, piv, rhs.unsqueeze(-1)).squeeze(-1)[:, :n]
    # a singular J_F (a degenerate solution: every row cone at its apex, the multipliers not unique): the
    # least-squares step J_F^+ (-F), whose x-part is the derivative wherever the solution is differentiable
    if fixed or torch.compiler.is_compiling():  # no host synchronisation: every instance
        dx = torch.where(ok.unsqueeze(-1), dx, _least_squares_step(K, rhs, n))
    else:
        deg = (~ok).nonzero().squeeze(-1)
        if deg.numel():
            dx = dx.index_put((deg,), _least_squares_step(K.index_select(0, deg), rhs.index_select(0, deg), n))
    x = x + (dx - dx.detach())
    return (x, ok) if return_ok else x


# --------------------------------------------------------------------------------------------------
# The stage: screening, the solve on the conic form, the solution in the program's variables
# --------------------------------------------------------------------------------------------------


@torch.no_grad()
def screen_rows(A, b, mu0, P0, c, bound: torch.Tensor, *, form: str) -> torch.Tensor:
    r"""``(B, J)`` bool: rows that cannot bind at the optimum, given an upper bound on its cost.

    Any point of cost at most ``C`` (the optimum, and the optimum of the program without any set of
    rows, a relaxation) has ``delta_mu + delta_P <= C`` (``delta_mu = ||mu - mu0||_1``,
    ``delta_P = ||P - P0||_F``; the slack costs are nonnegative). Row ``j``'s margin
    ``g_j = a_j^T mu - b_j - c phi(P^T a_j)`` then satisfies, by Hoelder and ``||(P - P0)^T a|| <=
    ||a||_2 delta_P``,

    * gaussian: ``g_j >= g_j0 - ||a||_inf delta_mu - c ||a||_2 delta_P >= g_j0 - max(||a||_inf, c ||a||_2) C``;
    * paper: ``r^2 - r0^2 <= ||a||_2 delta_P (2 r0 + ||a||_2 delta_P)`` (``r0 = ||P0^T a_j||``), so
      ``g_j >= g_j0 - max(||a||_inf C, c ||a||_2 C (2 r0 + ||a||_2 C))`` (the loss is convex in the split
      of ``C`` between ``delta_mu`` and ``delta_P``, so its maximum is at an end).

    A row whose margin at ``(mu0, P0)`` exceeds that loss strictly holds at the optimum of the program
    without it, which is therefore the optimum of the program with it: dropping the row changes nothing.
    Zero rows are not screened (they decouple; see :mod:`.native_single_row`).

    Args:
        A, b, mu0, P0, c: the batch.
        bound: ``(B,)`` the cost ``C`` of any feasible point.
        form: ``"gaussian"`` or ``"paper"``.
    """
    r0sq = (A @ P0).square().sum(-1)  # (B, J)
    g0 = (A @ mu0.unsqueeze(-1)).squeeze(-1) - b - c[:, None] * (r0sq if form == "paper" else r0sq.sqrt())
    an = A.norm(dim=-1)
    ainf = A.abs().amax(-1)
    C = bound[:, None]
    if form == "gaussian":
        loss = torch.maximum(ainf, c[:, None] * an) * C
    else:
        loss = torch.maximum(ainf * C, c[:, None] * an * C * (2.0 * r0sq.sqrt() + an * C))
    return (g0 > loss) & (an > 0)


@torch.no_grad()
def screened_rows(A, b, mu0, P0, c, bound: torch.Tensor, *, form: str) -> torch.Tensor | None:
    """``(B, J')`` indices of the rows the interior point keeps: the rows not screened out
    (:func:`screen_rows`), most pressing first, padded with screened rows (harmless: they hold strictly);
    None where no row can be dropped (one host synchronisation: ``J'`` is the batch's largest count)."""
    scr = screen_rows(A, b, mu0, P0, c, bound, form=form)
    live = A.abs().amax(-1) > 0
    keep = live & ~scr
    Jk = max(1, int(keep.sum(-1).max()))
    if Jk >= A.shape[1]:
        return None
    # order: kept rows first (by index), then the others
    order = torch.argsort((~keep).to(torch.int8), dim=-1, stable=True)
    return order[:, :Jk]


_CONES: dict[tuple[int, int, str], Cones] = {}


def _cones(m: int, J: int, form: str) -> Cones:
    """The cone algebra of ``(m, J, form)``, built once (it caches its constant tensors per dtype and device)."""
    key = (m, J, form)
    if key not in _CONES:
        _CONES[key] = Cones(ConeLayout(m, J, form))
    return _CONES[key]


def interior_point(
    A, b, mu0, P0, c, *, form: str, rho: float, check_every: int, max_iter: int | None = None, rows: torch.Tensor | None = None
) -> Candidate:
    """Interior point (+ polish) on a batch of the program, in the program's variables.

    Args:
        A, b, mu0, P0, c: the batch.
        form: ``"gaussian"`` or ``"paper"``.
        rho: slack penalty.
        check_every: ``k > 0``: the early-exit test every ``k`` iterations (a host synchronisation each);
            ``0``: the fixed iteration budget.
        max_iter: the iteration budget (None: :func:`default_settings`).
        rows: ``(B, J')`` solve with these rows only (the others were screened out: zero slack).

    Returns:
        :class:`~.native_common.Candidate`: ``mean, scale, slack`` (differentiable), ``found`` the
        interior point converged, ``grad_ok`` the implicit derivative exists (True where none is wanted).
        Zero rows decouple: they enter as the void row ``0 >= -1`` and get ``s_j = max(0, b_j - a_j^T mean)``
        after.
    """
    dtype = A.dtype
    Afull, bfull = A, b
    if rows is not None:
        A = A.gather(1, rows[..., None].expand(-1, -1, A.shape[-1]))
        b = b.gather(1, rows)
    Jk = A.shape[1]
    cones = _cones(A.shape[-1], Jk, form)
    lay = cones.lay
    # The fallback runs in float64 whatever the input dtype: the NT-scaled normal equations lose
    # about half the digits near the solution, which float32 cannot spare (the closed form, the hot
    # path, stays in the input dtype). Results and gradients are cast back.
    A, b, mu0, P0, c = (t.to(torch.float64) for t in (A, b, mu0, P0, c))
    with torch.no_grad():
        zero = A.abs().amax(-1) == 0  # (B, Jk)
    bv = torch.where(zero, -1.0, b)
    settings = default_settings(torch.float64, check_every)
    if max_iter is not None:
        settings = IPMSettings(max_iter, settings.feastol, settings.gaptol, settings.converged_tol, check_every)
    G, h, q = build_problem(lay, A, bv, mu0, P0, c, rho)
    with torch.no_grad():
        start = strictly_feasible_start(lay, A.detach(), bv.detach(), mu0.detach(), P0.detach(), c.detach(), rho)
        x, s, z, conv = ipm_solve(G.detach(), h.detach(), q, start, cones, settings)
        x, s, z, merit = polish(G.detach(), h.detach(), q, x, s, z, cones)
        conv = conv | (merit <= settings.converged_tol)
    grad_ok = torch.ones_like(conv)
    if torch.is_grad_enabled() and any(t.requires_grad for t in (A, bv, mu0, P0, c)):
        x, grad_ok = implicit_step(G, h, q, x, s, z, cones, return_ok=True, fixed=check_every == 0)
    m = lay.m
    B = A.shape[0]
    mean = mu0 + x[:, :m]
    scale = P0 + x[:, lay.o_D : lay.o_D + m * m].reshape(B, m, m)
    slack = x[:, lay.o_s :]
    # zero rows: the decoupled slack, written in a_j (derivative -mean with respect to a_j)
    slack = torch.where(zero, (b - (A @ mean.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0), slack)
    mean, scale, slack = mean.to(dtype), scale.to(dtype), slack.to(dtype)
    if rows is not None:
        slack = torch.zeros_like(bfull).scatter(1, rows, slack)
        # rows screened out hold strictly; zero rows among them still need their decoupled slack
        zfull = Afull.abs().amax(-1) == 0
        dropped = torch.ones_like(zfull).scatter(1, rows, False)
        zs = (bfull - (Afull @ mean.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
        slack = torch.where(zfull & dropped, zs, slack)
    return Candidate(mean, scale, slack, conv, None, grad_ok)


class InteriorPoint(Stage):
    """The last stage: every instance the others leave, by the interior point (+ polish) on the conic form
    (module docstring); ``found``: converged. Compact mode screens out the rows that cannot bind first
    (:func:`screen_rows`, with the least cost of the feasible points the earlier stages gave, :attr:`Prior.bound`; ``screen=True``)
    and tests for an early exit every 4 iterations; the fixed-shape modes run the fixed iteration budget on
    every row."""

    name = "interior point"

    def solve(self, solver, data, prior: Prior, *, fixed: bool) -> Candidate:
        A, b, mu0, P0, c = data
        rows = None
        if not fixed and solver.screen and prior.bound is not None:
            rows = screened_rows(*(t.to(torch.float64) for t in data), prior.bound.to(torch.float64), form=solver.form)
        return interior_point(A, b, mu0, P0, c, form=solver.form, rho=solver.slack_penalty, check_every=0 if fixed else 4,
                              max_iter=solver.max_iter, rows=rows)  # fmt: skip
