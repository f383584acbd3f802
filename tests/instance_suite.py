r"""Fixed, seeded instance suites for the safe-distribution solvers (tests and ``scripts/bench_solver.py``).

Two families, both in float64 numpy-free torch (deterministic for a given seed):

* :func:`unicycle_instances` - rows as the MPPI-CBF controller builds them for the unicycle
  ``x = (p_x, p_y, theta)``, ``u = (v, omega)``, ``G(x) = [[cos, 0], [sin, 0], [0, 1]]`` (paper eq.
  ``dynamics``) near circular obstacles ``h_j = ||p - o_j||^2 - r_j^2``: ``A_j = L_g h_j =
  [2 (p - o_j) . (cos theta, sin theta), 0]``, ``b_j = -alpha h_j - L_f h_j`` (``L_f h = 0``), shifted
  by a nominal control so that the variable is the perturbation: ``b_j - A_j u_nom``.
* :func:`random_instances` - Gaussian rows in ``m <= 4``, ``J <= 8``, with a prescribed number of
  violated rows at ``(mu0, P0)`` and optional contradicting pairs and zero rows (infeasible
  instances), and a random ``c`` so that the greedy order of the closed form (scale vs mean vs slack)
  takes every branch.

Ties (non-unique optima) have probability zero in both families: the entries of the random rows are
continuous, so ``|a_jk|`` never tie and ``c ||a||_2 != ||a||_inf``; the unicycle rows are ``[a, 0]``
with ``c > 1``, so the mean moves along ``v`` and the scale is cheaper than the mean; contradicting
pairs are anti-parallel with different norms (the tie ``a_2 = -a_1`` would make the slack split
non-unique). :func:`classify` labels instances from a reference solution, and drops the ones close
to an active-set change (a row whose residual is neither clearly zero nor clearly positive), where a
1e-5 comparison would test the reference's tolerance rather than the solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

C_DEFAULT = 2.878161739095483  # Phi^{-1}(1 - 0.002)


@dataclass(frozen=True)
class Batch:
    """One batch of problems with fixed ``(m, J)``: ``A (B, J, m)``, ``b (B, J)``, ``mu0 (B, m)``,
    ``P0 (B, m, m)``, ``c (B,)`` (float64) and a ``family`` label."""

    A: torch.Tensor
    b: torch.Tensor
    mu0: torch.Tensor
    P0: torch.Tensor
    c: torch.Tensor
    family: str

    @property
    def args(self) -> tuple[torch.Tensor, ...]:
        return self.A, self.b, self.mu0, self.P0, self.c

    def to(self, dtype: torch.dtype) -> "Batch":
        return Batch(*(t.to(dtype) for t in self.args), family=self.family)

    def __len__(self) -> int:
        return self.A.shape[0]


def unicycle_instances(
    B: int,
    J: int,
    *,
    seed: int = 0,
    alpha: float = 1.0,
    sigma: tuple[float, float] = (0.5, 0.5),
    gap: tuple[float, float] = (0.05, 1.5),
    c: float = C_DEFAULT,
    dtype: torch.dtype = torch.float64,
) -> Batch:
    """Unicycle rows near circular obstacles (the rows the controller produces).

    The robot is placed at distance ``gap`` outside the first obstacle, the other ``J - 1`` obstacles
    lie within a few metres of it (they may be near too); the heading and the nominal control
    ``u_nom = (v, omega)`` are random; ``mu0`` is a small perturbation mean and ``P0 = diag(sigma)``
    (the sampling noise), slightly randomised. Robots that end up inside another obstacle are kept:
    ``h_j < 0`` gives ``b_j > 0`` with possibly contradicting rows (infeasible instances).

    Args:
        B: number of instances.
        J: obstacles (rows) per instance.
        seed: generator seed.
        alpha: class-K gain of ``L_f h + L_g h u >= -alpha h``.
        sigma: nominal noise standard deviations ``(v, omega)``.
        gap: range of the distance from the robot to the first obstacle's boundary.
        c: chance constant.
        dtype: output dtype.

    Returns:
        :class:`Batch` with ``m = 2``.
    """
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64

    def U(*shape, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=f64)

    r = U(B, J, lo=0.4, hi=1.0)
    # first obstacle at the origin; the robot at distance r_0 + gap in a random direction
    phi = U(B, lo=-torch.pi, hi=torch.pi)
    d0 = r[:, 0] + U(B, lo=gap[0], hi=gap[1])
    p = torch.stack([d0 * phi.cos(), d0 * phi.sin()], -1)  # (B, 2)
    # other obstacles around the robot, 1..3.5 m away
    psi = U(B, J, lo=-torch.pi, hi=torch.pi)
    dist = U(B, J, lo=1.0, hi=3.5)
    o = p[:, None, :] + torch.stack([dist * psi.cos(), dist * psi.sin()], -1)
    o[:, 0] = 0.0
    theta = U(B, lo=-torch.pi, hi=torch.pi)
    heading = torch.stack([theta.cos(), theta.sin()], -1)  # (B, 2)
    rel = p[:, None, :] - o  # (B, J, 2)
    h = rel.square().sum(-1) - r.square()
    a_v = 2.0 * (rel * heading[:, None, :]).sum(-1)  # L_g h = [2 (p - o) . (cos, sin), 0]
    A = torch.stack([a_v, torch.zeros_like(a_v)], -1)
    u_nom = torch.stack([U(B, lo=0.0, hi=1.5), U(B, lo=-1.0, hi=1.0)], -1)
    b = -alpha * h - (A @ u_nom[..., None]).squeeze(-1)
    mu0 = 0.1 * torch.randn(B, 2, generator=g, dtype=f64)
    P0 = torch.diag_embed(torch.tensor(sigma, dtype=f64) * U(B, 2, lo=0.8, hi=1.2))
    cc = torch.full((B,), float(c), dtype=f64)
    return Batch(A.to(dtype), b.to(dtype), mu0.to(dtype), P0.to(dtype), cc.to(dtype), family="unicycle")


def random_instances(
    B: int,
    J: int,
    m: int,
    *,
    seed: int = 0,
    violated: tuple[int, int] = (0, 3),
    contradict: float = 0.0,
    zero_rows: float = 0.0,
    form: str = "gaussian",
    dtype: torch.dtype = torch.float64,
) -> Batch:
    """Random rows with a prescribed number of rows violated at ``(mu0, P0)``.

    Args:
        B: number of instances.
        J: rows per instance.
        m: control dimension.
        seed: generator seed.
        violated: inclusive range of the number of rows violated at ``(mu0, P0)``.
        contradict: fraction of instances whose row 1 is ``-k a_0`` (``k`` in ``[1.2, 2]``) with
            right-hand sides that no mean satisfies together (needs ``J >= 2``).
        zero_rows: fraction of instances whose last row is ``a = 0`` (with ``b`` of either sign).
        form: the form whose spread ``c ||P0^T a||`` or ``c ||P0^T a||^2`` sets the margins.
        dtype: output dtype.

    Returns:
        :class:`Batch`.
    """
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64

    def U(*shape, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=f64)

    A = torch.randn(B, J, m, generator=g, dtype=f64)
    mu0 = 0.5 * torch.randn(B, m, generator=g, dtype=f64)
    P0 = 0.4 * torch.eye(m, dtype=f64) + 0.2 * torch.randn(B, m, m, generator=g, dtype=f64)
    c = U(B, lo=0.5, hi=3.5)
    if J >= 2 and contradict > 0:
        pick = U(B) < contradict
        k = U(B, lo=1.2, hi=2.0)
        A[:, 1] = torch.where(pick[:, None], -k[:, None] * A[:, 0] + 0.3 * torch.randn(B, m, generator=g, dtype=f64), A[:, 1])
    nviol = torch.randint(violated[0], violated[1] + 1, (B,), generator=g)
    order = torch.rand(B, J, generator=g).argsort(-1)  # which rows are violated
    is_viol = order < nviol[:, None]
    margin = torch.where(is_viol, -U(B, J, lo=0.0, hi=2.0), U(B, J, lo=0.05, hi=1.0))
    r0 = (A @ P0).norm(dim=-1)
    spread = c[:, None] * (r0.square() if form == "paper" else r0)
    b = (A @ mu0[..., None]).squeeze(-1) - spread - margin
    if J >= 2 and contradict > 0:
        # make rows 0 and 1 jointly unsatisfiable for the picked instances: a_0 u >= b_0 and
        # -k a_0 u >= b_1 need b_1 <= -k b_0, so set b_1 = -k b_0 + extra
        extra = U(B, lo=0.2, hi=2.0)
        b[:, 1] = torch.where(pick, -k * b[:, 0] + extra, b[:, 1])
    if zero_rows > 0:
        zr = U(B) < zero_rows
        A[:, -1] = torch.where(zr[:, None], 0.0, A[:, -1])
        b[:, -1] = torch.where(zr, U(B, lo=-1.0, hi=1.0), b[:, -1])
    return Batch(A.to(dtype), b.to(dtype), mu0.to(dtype), P0.to(dtype), c.to(dtype), family="random")


def suite(form: str, dtype: torch.dtype = torch.float64) -> list[Batch]:
    """The fixed test suite for ``form``: 2,200 instances in 8 batches of fixed ``(m, J)``.

    Mixes every kind: no active row, one, two or more, infeasible (contradicting pairs, zero rows with
    ``b > 0``, robots inside an obstacle). Deterministic.
    """
    batches = [
        unicycle_instances(400, 1, seed=11, dtype=dtype),
        unicycle_instances(300, 3, seed=12, gap=(-0.3, 1.0), dtype=dtype),
        unicycle_instances(200, 8, seed=13, gap=(-0.2, 1.0), dtype=dtype),
        random_instances(500, 2, 2, seed=21, violated=(0, 2), contradict=0.25, form=form, dtype=dtype),
        random_instances(250, 3, 3, seed=22, violated=(0, 3), zero_rows=0.2, form=form, dtype=dtype),
        random_instances(150, 4, 4, seed=23, violated=(1, 3), contradict=0.2, form=form, dtype=dtype),
        random_instances(100, 8, 4, seed=24, violated=(0, 4), zero_rows=0.1, form=form, dtype=dtype),
        random_instances(300, 5, 1, seed=25, violated=(0, 3), form=form, dtype=dtype),
    ]
    return batches


KINDS = ("inactive", "single", "multi", "infeasible")


def spread(A: torch.Tensor, P: torch.Tensor, c: torch.Tensor, form: str) -> torch.Tensor:
    """``(B, J)`` right-hand side ``c ||P^T a_j||`` or ``c ||P^T a_j||^2``."""
    r = (A @ P).norm(dim=-1)
    return c[:, None] * (r.square() if form == "paper" else r)


def classify(batch: Batch, mean: torch.Tensor, scale: torch.Tensor, slack: torch.Tensor, form: str,
             tight: float = 1e-7, clear: float = 1e-4) -> tuple[list[str], torch.Tensor]:
    """Kind of each instance from a reference solution, and a mask of the clear-cut ones.

    A row is active when its residual ``a^T mu - b + s - spread`` is below ``tight (1 + |b|)``,
    inactive when above ``clear (1 + |b|)``; anything between is ambiguous (near an active-set change)
    and the instance is not clear-cut. An instance is infeasible when some slack exceeds ``tight``.
    """
    A, b = batch.A, batch.b
    resid = (A @ mean[..., None]).squeeze(-1) - b + slack - spread(A, scale, batch.c, form)
    sc = 1.0 + b.abs()
    active = resid <= tight * sc
    ambiguous = (resid > tight * sc) & (resid < clear * sc)
    live = A.abs().amax(-1) > 0
    infeasible = (slack > tight * sc).any(-1)
    n_active = (active & live).sum(-1)
    kinds = []
    for i in range(A.shape[0]):
        if bool(infeasible[i]):
            kinds.append("infeasible")
        else:
            kinds.append(("inactive", "single")[int(n_active[i])] if int(n_active[i]) < 2 else "multi")
    clear_cut = ~(ambiguous & live).any(-1)
    return kinds, clear_cut
