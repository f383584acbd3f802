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
* :func:`controller_mix` - the problems the MPPI-CBF controller itself solves in cluttered fields
  (:func:`rollout_pool`: the ``(A, b, mu0, P0, c)`` it hands to its solver, captured by a forward
  pre-hook on ``ctrl.layer.solver``), stratified by kind to a fixed composition and cached under
  ``tools/data/`` (regenerate with ``python tools/instance_suite.py --write-mix``).

Ties (non-unique optima) have probability zero in both families: the entries of the random rows are
continuous, so ``|a_jk|`` never tie and ``c ||a||_2 != ||a||_inf``; the unicycle rows are ``[a, 0]``
with ``c > 1``, so the mean moves along ``v`` and the scale is cheaper than the mean; contradicting
pairs are anti-parallel with different norms (the tie ``a_2 = -a_1`` would make the slack split
non-unique). :func:`classify` labels instances from a reference solution, and drops the ones close
to an active-set change (a row whose residual is neither clearly zero nor clearly positive), where a
1e-5 comparison would test the reference's tolerance rather than the solver.
"""

from __future__ import annotations

import argparse
import collections
import math
from dataclasses import dataclass
from pathlib import Path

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

    def select(self, idx: torch.Tensor) -> "Batch":
        """The instances ``idx`` (an index or mask tensor) of this batch."""
        return Batch(*(t[idx] for t in self.args), family=self.family)

    def __len__(self) -> int:
        return self.A.shape[0]


def _seeded(seed: int):
    """A seeded generator and ``U(*shape, lo, hi)``: float64 uniform draws from it (the families' sampler)."""
    g = torch.Generator().manual_seed(seed)

    def U(*shape, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=torch.float64)

    return g, U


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
    g, U = _seeded(seed)
    f64 = torch.float64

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
    g, U = _seeded(seed)
    f64 = torch.float64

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


def parallel_instances(
    B: int,
    J: int,
    m: int,
    *,
    seed: int = 0,
    form: str = "gaussian",
    infeasible: float = 0.3,
    extra: int = 0,
    dtype: torch.dtype = torch.float64,
) -> Batch:
    """Rows parallel to one random direction ``u`` (``a_j = k_j u``, ``|k_j|`` in ``[0.3, 2]``, either sign),
    several violated at ``(mu0, P0)``, some instances infeasible, plus ``extra`` random non-parallel rows.

    Each parallel row is violated at ``(mu0, P0)`` by up to 1.5 with probability 0.6 (else it holds by
    0.05..1). A share ``infeasible`` of the instances gets a lower row (``k > 0``) and an upper row
    (``k < 0``) that no mean satisfies together even with the scale collapsed (``b_i / k_i - b_j / k_j``
    in ``[0.2, 1]``), so that slack is needed. The ``extra`` rows come last and hold at ``(mu0, P0)``
    by 2..4 (they may still bind once the mean moves: the certificate's dropped rows).

    Returns:
        :class:`Batch` with ``family="parallel"``.
    """
    g, U = _seeded(seed)
    f64 = torch.float64

    u = torch.randn(B, m, generator=g, dtype=f64)
    u = u / u.norm(dim=-1, keepdim=True)
    k = U(B, J, lo=0.3, hi=2.0) * torch.where(torch.rand(B, J, generator=g) < 0.5, -1.0, 1.0).to(f64)
    k[:, 0], k[:, 1] = k[:, 0].abs(), -k[:, 1].abs()  # a lower and an upper row in every instance
    A = k[..., None] * u[:, None, :]
    mu0 = 0.3 * torch.randn(B, m, generator=g, dtype=f64)
    P0 = 0.4 * torch.eye(m, dtype=f64) + 0.15 * torch.randn(B, m, m, generator=g, dtype=f64)
    c = U(B, lo=0.5, hi=3.5)
    margin = torch.where(torch.rand(B, J, generator=g) < 0.6, -U(B, J, lo=0.0, hi=1.5), U(B, J, lo=0.05, hi=1.0))
    r0 = (A @ P0).norm(dim=-1)
    spread = c[:, None] * (r0.square() if form == "paper" else r0)
    b = (A @ mu0[..., None]).squeeze(-1) - spread - margin
    pick = U(B) < infeasible
    b[:, 1] = torch.where(pick, k[:, 1] * (b[:, 0] / k[:, 0] - U(B, lo=0.2, hi=1.0)), b[:, 1])
    if extra:
        E = torch.randn(B, extra, m, generator=g, dtype=f64)
        rE = (E @ P0).norm(dim=-1)
        sE = c[:, None] * (rE.square() if form == "paper" else rE)
        bE = (E @ mu0[..., None]).squeeze(-1) - sE - U(B, extra, lo=2.0, hi=4.0)
        A, b = torch.cat([A, E], 1), torch.cat([b, bE], 1)
    return Batch(A.to(dtype), b.to(dtype), mu0.to(dtype), P0.to(dtype), c.to(dtype), family="parallel")


def axis_instances(
    B: int,
    J: int,
    *,
    seed: int = 0,
    infeasible: float = 0.2,
    extra: int = 0,
    c_range: tuple[float, float] = (0.5, 3.5),
    form: str = "gaussian",
    dtype: torch.dtype = torch.float64,
) -> Batch:
    """Rows on the coordinate axes of ``m = 2``, as action limits (``+-e_k``) and the unicycle's ``[a, 0]``
    rows are: ``a_j = k_j e_{axis_j}`` with ``|k_j|`` in ``[0.3, 2]`` and either sign, plus ``extra`` random
    rows off the axes.

    Rows 0 and 1 lie on different axes and are violated at ``(mu0, P0)`` (two saturated channels: two
    active rows that are not parallel); each further axis row is violated by up to 1.5 with probability 0.6
    (else it holds by 0.05..1). A share ``infeasible`` of the instances (``J >= 3``) gets row 2 on row 0's
    axis with the opposite sign and a right-hand side that no mean satisfies together with row 0
    (``b_0 / k_0 - b_2 / k_2`` in ``[0.2, 1]`` above the feasible range), so that slack is needed. The
    ``extra`` rows come last and hold at ``(mu0, P0)`` by 2..4 (they may still bind once the mean moves).

    Returns:
        :class:`Batch` with ``family="axis"``.
    """
    g, U = _seeded(seed)
    f64 = torch.float64

    axis = torch.randint(0, 2, (B, J), generator=g)
    axis[:, 1] = 1 - axis[:, 0]
    k = U(B, J, lo=0.3, hi=2.0) * torch.where(torch.rand(B, J, generator=g) < 0.5, -1.0, 1.0).to(f64)
    pick = (U(B) < infeasible) & (J >= 3)
    if J >= 3:
        axis[:, 2] = torch.where(pick, axis[:, 0], axis[:, 2])
        k[:, 2] = torch.where(pick, -torch.sign(k[:, 0]) * k[:, 2].abs(), k[:, 2])
    A = k[..., None] * torch.nn.functional.one_hot(axis, 2).to(f64)
    mu0 = 0.3 * torch.randn(B, 2, generator=g, dtype=f64)
    P0 = 0.4 * torch.eye(2, dtype=f64) + 0.15 * torch.randn(B, 2, 2, generator=g, dtype=f64)
    c = U(B, lo=c_range[0], hi=c_range[1])
    violated = torch.rand(B, J, generator=g) < 0.6
    violated[:, :2] = True
    margin = torch.where(violated, -U(B, J, lo=0.05, hi=1.5), U(B, J, lo=0.05, hi=1.0))
    r0 = (A @ P0).norm(dim=-1)
    spread_ = c[:, None] * (r0.square() if form == "paper" else r0)
    b = (A @ mu0[..., None]).squeeze(-1) - spread_ - margin
    if J >= 3:
        # rows 0 and 2 on one axis with opposite signs: y >= b_0 / k_0 and y <= b_2 / k_2 (k_2 < 0 when
        # k_0 > 0); with the scale collapsed they need b_2 / k_2 >= b_0 / k_0 (k_0 > 0), so put it below
        s0 = torch.sign(k[:, 0])
        b[:, 2] = torch.where(pick, k[:, 2] * (b[:, 0] / k[:, 0] - s0 * U(B, lo=0.2, hi=1.0)), b[:, 2])
    if extra:
        E = torch.randn(B, extra, 2, generator=g, dtype=f64)
        rE = (E @ P0).norm(dim=-1)
        sE = c[:, None] * (rE.square() if form == "paper" else rE)
        bE = (E @ mu0[..., None]).squeeze(-1) - sE - U(B, extra, lo=2.0, hi=4.0)
        A, b = torch.cat([A, E], 1), torch.cat([b, bE], 1)
    return Batch(A.to(dtype), b.to(dtype), mu0.to(dtype), P0.to(dtype), c.to(dtype), family="axis")


def limit_instances(
    B: int,
    n_cbf: int,
    *,
    seed: int = 0,
    u_max: float = 2.0,
    on_limit: float = 0.25,
    mean_moves: float = 0.0,
    form: str = "gaussian",
    dtype: torch.dtype = torch.float64,
) -> Batch:
    """Programs of a robot with action limits near obstacles (``m = 2``), as MPPI-CBF with limit rows
    meets them: ``n_cbf`` CBF rows off the axes and the four limit rows on the perturbation ``d``.

    Limits ``|u_k + d_k| <= u_max`` of a nominal ``u`` in ``[-u_max, u_max]^2`` give the rows ``-e_k d >= u_k -
    u_max`` and ``e_k d >= -u_max - u_k``; a share ``on_limit`` of the instances has one channel of the
    nominal exactly on a limit (a saturated nominal: no margin at the mean, the scale must collapse along
    that axis). The sampling mean is ``mu0 = 0``, the scale ``P0 = sigma I`` plus a small random part
    (``sigma`` in ``[0.3, 1]``). CBF rows have norm ``0.5..3.5``; row 0, and row 1 with probability 0.6,
    is violated at ``(0, P0)`` with a positive margin at the mean (``e0 = a^T mu0 - b`` a share ``0.05..0.9``
    of ``c ||P0^T a||``: near an obstacle, not inside it), the others hold by ``0.1..5``. In a share
    ``mean_moves`` of the instances row 0 is violated at the mean itself (``e0 = -(0.05..1.5) ||a||``: a
    relative-degree-two robot whose CBF row the nominal breaks, so the mean has to move; where the limits
    leave too little room, slack is needed).

    Returns:
        :class:`Batch` with ``family="limits"``, rows ordered CBF rows first, then ``+e_0, -e_0, +e_1, -e_1``.
    """
    g, U = _seeded(seed)
    f64 = torch.float64
    ang = U(B, n_cbf, lo=0.0, hi=2 * torch.pi)
    Ac = U(B, n_cbf, lo=0.5, hi=3.5)[..., None] * torch.stack([ang.cos(), ang.sin()], -1)
    sigma = U(B, lo=0.3, hi=1.0)
    P0 = sigma[:, None, None] * torch.eye(2, dtype=f64) + 0.1 * sigma[:, None, None] * torch.randn(B, 2, 2, generator=g, dtype=f64)
    c = U(B, lo=1.5, hi=3.0)
    r0 = (Ac @ P0).norm(dim=-1)
    spread_ = c[:, None] * (r0.square() if form == "paper" else r0)
    press = torch.rand(B, n_cbf, generator=g) < 0.6
    press[:, 0] = True
    e0 = torch.where(press, U(B, n_cbf, lo=0.05, hi=0.9) * spread_, spread_ + U(B, n_cbf, lo=0.1, hi=5.0))
    bc = -e0  # mu0 = 0
    u = U(B, 2, lo=-u_max, hi=u_max)
    sat = U(B) < on_limit
    k = torch.randint(0, 2, (B,), generator=g)
    side = torch.where(torch.rand(B, generator=g) < 0.5, -1.0, 1.0).to(f64)
    u = torch.where(sat[:, None] & (torch.arange(2)[None] == k[:, None]), side[:, None] * u_max, u)
    if mean_moves > 0:  # drawn last: the instances of mean_moves = 0 are those of before the option
        moves = U(B) < mean_moves
        bc = bc.clone()
        bc[:, 0] = torch.where(moves, U(B, lo=0.05, hi=1.5) * Ac[:, 0].norm(dim=-1), bc[:, 0])
    eye = torch.eye(2, dtype=f64)
    Al = torch.stack([eye[0], -eye[0], eye[1], -eye[1]]).expand(B, 4, 2)
    bl = torch.stack([-u_max - u[:, 0], u[:, 0] - u_max, -u_max - u[:, 1], u[:, 1] - u_max], -1)
    A, b = torch.cat([Ac, Al], 1), torch.cat([bc, bl], 1)
    return Batch(A.to(dtype), b.to(dtype), torch.zeros(B, 2, dtype=dtype), P0.to(dtype), c.to(dtype), family="limits")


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


def active_rows(batch: Batch, mean: torch.Tensor, scale: torch.Tensor, slack: torch.Tensor, form: str, tight: float = 1e-7) -> torch.Tensor:
    """``(B,)`` number of live rows active at a solution (residual ``a^T mu - b + s - spread`` below
    ``tight (1 + |b|)``), rows with slack included."""
    A, b = batch.A, batch.b
    resid = (A @ mean[..., None]).squeeze(-1) - b + slack - spread(A, scale, batch.c, form)
    live = A.abs().amax(-1) > 0
    return ((resid <= tight * (1.0 + b.abs())) & live).sum(-1)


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


# ----------------------------------------------------------------------------------------------------
# Instances from controller rollouts in cluttered fields

DATA = Path(__file__).resolve().parent / "data"
# Target composition of a stratified mix: shares of B per kind (classified from a solution). "multi" is
# feasible with two or more active rows; an infeasible instance has its slack row and the row that
# contradicts it active, so the instances with two or more active rows are "multi" + "infeasible" (35%),
# and 15% are infeasible. In the gaussian form parallel rows bind together only with slack (see
# tests/test_native_backend.py::test_gaussian_parallel_rows_bind_together_only_with_slack), so a
# shortfall of "multi" is made up with "infeasible" (SPILL).
MIX_SHARES = {"inactive": 0.25, "single": 0.40, "multi": 0.20, "infeasible": 0.15}
SPILL = {"multi": "infeasible"}
# Pools per (J, form): fields, environments per field, control steps (the controller solves
# horizon * samples * envs problems per step).
MIX_POOL = {3: dict(fields=16, envs=8, steps=5), 20: dict(fields=4, envs=8, steps=5)}


def cluttered_field(J: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A cluttered field of ``J`` circles between a start near the origin and a goal beyond them.

    The circles' centres are uniform in a box ``[0.5, 0.5 + W] x [-H/2, H/2]`` with
    ``W = 0.9 sqrt(J) + 0.5`` and ``H = 0.5 sqrt(J) + 1.2`` (about one circle per 0.4 m^2 whatever ``J``:
    three circles make a tight cluster, twenty a dense corridor), radii uniform in ``[0.3, 0.6]``;
    circles may overlap, which makes pockets and walls that squeeze the robot between obstacles.

    Returns:
        ``centres (J, 2)``, ``radii (J,)``, ``goal (2,)`` and the box ``(W, H)`` (float64).
    """
    g = torch.Generator().manual_seed(10_000 + seed)
    f64 = torch.float64
    W, H = 0.9 * math.sqrt(J) + 0.5, 0.5 * math.sqrt(J) + 1.2
    x = 0.5 + W * torch.rand(J, generator=g, dtype=f64)
    y = H * (torch.rand(J, generator=g, dtype=f64) - 0.5)
    radii = 0.3 + 0.3 * torch.rand(J, generator=g, dtype=f64)
    return torch.stack([x, y], -1), radii, torch.tensor([W + 1.5, 0.0], dtype=f64), torch.tensor([W, H], dtype=f64)


def rollout_pool(
    J: int, *, form: str, seed: int = 0, fields: int = 6, envs: int = 8, steps: int = 5, samples: int = 32, horizon: int = 8
) -> Batch:
    """Every safe-distribution problem the MPPI-CBF controller solves in ``fields`` cluttered fields.

    Per field (:func:`cluttered_field`), one :class:`~torch_mppi_cbf.MPPICBF` (unicycle, goal cost, the
    field's circles as barriers, ``form``, float64) drives ``envs`` robots for ``steps`` control steps.
    Half of the robots start inside an obstacle (at 20-90% of its radius from the centre), the others
    at random points of the field's box, all with random headings, so that rollouts start and run
    inside obstacles and between them (``h < 0``: rows that need the speed, contradicting rows,
    infeasible instances). The problems are captured by a forward pre-hook on ``ctrl.layer.solver``
    (the only thing this depends on: that the controller hands its problems to that module),
    ``samples * envs`` per horizon step.

    Returns:
        :class:`Batch` (``m = 2``) with ``family="rollout"``.
    """
    from torch_mppi_cbf import MPPICBF, CircleObstacles, GoalCost, Unicycle

    def build(fs, centres, radii, goal, L):
        g = torch.Generator().manual_seed(20_000 + fs)
        ctrl = MPPICBF(
            Unicycle(), GoalCost(goal), CircleObstacles(centres, radii), num_samples=samples, horizon=horizon,
            form=form, seed=fs, num_envs=envs, objective="explore", alpha=5.0,  # the pool as captured before the floor
        )  # fmt: skip                                                          # objective and the dt-scaled gain
        inside = torch.rand(envs, generator=g) < 0.5
        which = torch.randint(0, J, (envs,), generator=g)
        ang = 2 * math.pi * torch.rand(envs, generator=g, dtype=torch.float64)
        rad = radii[which] * (0.2 + 0.7 * torch.rand(envs, generator=g, dtype=torch.float64))
        p_in = centres[which] + rad[:, None] * torch.stack([ang.cos(), ang.sin()], -1)
        box = torch.rand(envs, 2, generator=g, dtype=torch.float64)
        p_out = torch.stack([0.5 + box[:, 0] * L[0], (box[:, 1] - 0.5) * L[1]], -1)
        p = torch.where(inside[:, None], p_in, p_out)
        theta = 2 * math.pi * torch.rand(envs, generator=g, dtype=torch.float64) - math.pi
        return ctrl, torch.cat([p, theta[:, None]], -1)

    return _captured(build, J, seed=seed, fields=fields, steps=steps, family="rollout")


def _captured(build, J: int, *, seed: int, fields: int, steps: int, family: str) -> Batch:
    """The programs a controller hands its solver (a forward pre-hook on ``ctrl.layer.solver``) over ``steps``
    control steps in each of ``fields`` cluttered fields, in float64: ``build(fs, centres, radii, goal, L)``
    returns the field's controller and start states (``fs = 1000 seed + f``)."""
    captured: list[tuple[torch.Tensor, ...]] = []
    saved = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        for f in range(fields):
            fs = 1000 * seed + f
            ctrl, x = build(fs, *cluttered_field(J, fs))
            hook = ctrl.layer.solver.register_forward_pre_hook(lambda mod, args: captured.append(tuple(a.detach().clone() for a in args)))
            with torch.no_grad():
                for _ in range(steps):
                    x = ctrl.dynamics.step(x, ctrl(x))
            hook.remove()
    finally:
        torch.set_default_dtype(saved)
    A, b, mu0, P0, c = (torch.cat([cap[i] for cap in captured]) for i in range(5))
    return Batch(A, b, mu0, P0, c, family=family)


def model_pool(
    model: str, J: int, *, seed: int = 0, fields: int = 4, envs: int = 8, steps: int = 5, samples: int = 32, horizon: int = 8,
    limit: float = 2.0,
) -> Batch:  # fmt: skip
    """Every safe-distribution program MPPI-CBF solves for an acceleration-controlled robot with limit rows in
    ``fields`` cluttered fields (:func:`cluttered_field`): ``model`` ``"double-integrator"``
    (:class:`~torch_mppi_cbf.DoubleIntegrator2D`) or ``"dynamic-unicycle"``
    (:class:`~torch_mppi_cbf.DynamicUnicycle`), ``condition="hocbf"``, ``limits="rows"`` with ``|u_k| <= limit``,
    the gaussian form, ``objective="explore"``, float64; ``envs`` robots per field from random points of the field's box (outside the
    circles, else the origin) at random speeds up to 1.5 m/s in random directions, ``steps`` control steps. Captured by a forward pre-hook on ``ctrl.layer.solver``
    (``J + 2 m`` rows per program: the circles' and the four limits).

    Returns:
        :class:`Batch` (``m = 2``) with ``family=model``.
    """
    from torch_mppi_cbf import MPPICBF, CircleObstacles, DoubleIntegrator2D, DynamicUnicycle, GoalCost

    make = {"double-integrator": DoubleIntegrator2D, "dynamic-unicycle": DynamicUnicycle}[model]

    def build(fs, centres, radii, goal, L):
        g = torch.Generator().manual_seed(30_000 + fs)
        ctrl = MPPICBF(make(), GoalCost(goal), CircleObstacles(centres, radii), num_samples=samples, horizon=horizon,
                       condition="hocbf", limits="rows", u_min=[-limit, -limit], u_max=[limit, limit], seed=fs,
                       num_envs=envs, objective="explore")  # fmt: skip
        box = torch.rand(envs, 2, generator=g, dtype=torch.float64)
        p = torch.stack([0.5 + box[:, 0] * L[0], (box[:, 1] - 0.5) * L[1]], -1)
        free = ((p[:, None] - centres).norm(dim=-1) > radii + 0.1).all(-1)
        p = torch.where(free[:, None], p, torch.tensor([0.0, 0.0], dtype=torch.float64))
        x = torch.zeros(envs, ctrl.dynamics.state_dim, dtype=torch.float64)
        x[:, :2] = p
        speed = 1.5 * torch.rand(envs, generator=g, dtype=torch.float64)  # moving, towards obstacles or not
        heading = 2 * math.pi * torch.rand(envs, generator=g, dtype=torch.float64) - math.pi
        if model == "dynamic-unicycle":
            x[:, 2], x[:, 3] = heading, speed
        else:
            x[:, 2], x[:, 3] = speed * heading.cos(), speed * heading.sin()
        return ctrl, x

    return _captured(build, J, seed=seed, fields=fields, steps=steps, family=model)


def _classify_native(batch: Batch, form: str, chunk: int = 4096) -> tuple[list[str], torch.Tensor]:
    """Kinds (:func:`classify`) of a pool from the native solver's solution (for the stratification only:
    the tests check the composition against independent references)."""
    from torch_mppi_cbf.solver.native import NativeSafeDistribution

    _, J, m = batch.A.shape
    solver = NativeSafeDistribution(m, J, form=form)
    kinds, clear = [], []
    with torch.no_grad():
        for i in range(0, len(batch), chunk):
            part = Batch(*(t[i : i + chunk] for t in batch.args), family=batch.family)
            mean, scale, slack, conv = solver(*part.args)
            k, cl = classify(part, mean, scale, slack, form)
            kinds += k
            clear.append(cl & conv)
    return kinds, torch.cat(clear)


def stratify(kinds: list[str], clear: torch.Tensor, B: int, shares: dict[str, float], seed: int, spill: dict[str, str] | None = None) -> torch.Tensor:
    """Indices of ``B`` clear-cut instances with the kinds in the proportions ``shares``, in a seeded random
    order. A kind short of instances gives all it has; its shortfall goes to ``spill[kind]`` as far as
    that has instances, then to the kinds with instances to spare, largest share first."""
    g = torch.Generator().manual_seed(seed)
    pools = {k: [i for i, (kk, c) in enumerate(zip(kinds, clear.tolist())) if kk == k and c] for k in shares}
    want = {k: int(round(B * s)) for k, s in shares.items()}
    want[max(shares, key=shares.get)] += B - sum(want.values())
    take = {k: min(want[k], len(pools[k])) for k in shares}
    for k, to in (spill or {}).items():
        extra = want[k] - take[k]
        take[to] = min(take[to] + extra, len(pools[to]))
    short = B - sum(take.values())
    while short > 0:
        spare = [k for k in sorted(shares, key=lambda k: -shares[k]) if len(pools[k]) > take[k]]
        if not spare:
            raise ValueError(f"stratify: the pool has only {sum(take.values())} clear-cut instances, asked for {B}")
        for k in spare:
            n = min(len(pools[k]) - take[k], short)
            take[k] += n
            short -= n
            if short == 0:
                break
    idx = []
    for k in shares:
        pool = torch.tensor(pools[k], dtype=torch.long)
        idx.append(pool[torch.randperm(len(pool), generator=g)[: take[k]]])
    idx = torch.cat(idx)
    return idx[torch.randperm(len(idx), generator=g)]


def mix_path(J: int, form: str) -> Path:
    return DATA / f"mix_J{J}_{form}.pt"


def controller_mix(J: int, form: str, *, B: int = 1000, seed: int = 0, cache: bool = True) -> Batch:
    """``B`` instances the MPPI-CBF controller solves in cluttered fields, stratified by kind.

    The pool is :func:`rollout_pool` with ``MIX_POOL[J]``; every instance is classified from the native
    solver's solution (:func:`classify`: active rows, slack; instances near an active-set change are
    left out) and :func:`stratify` draws ``B`` of them with the shares ``MIX_SHARES`` (the shares
    actually obtained are in the cached file's ``"shares"``). The result is cached in
    ``tools/data/mix_J{J}_{form}.pt`` (float64, under 1 MB) and read from there when present and
    ``cache`` is true; ``python tools/instance_suite.py --write-mix`` regenerates all four files.

    Returns:
        :class:`Batch` (``m = 2``, ``family="rollout"``).
    """
    path = mix_path(J, form)
    if cache and path.exists():
        data = torch.load(path, weights_only=True)
        if data["B"] >= B:
            return Batch(*(data[k][:B] for k in ("A", "b", "mu0", "P0", "c")), family="rollout")
    pool = rollout_pool(J, form=form, seed=seed, **MIX_POOL[J])
    kinds, clear = _classify_native(pool, form)
    idx = stratify(kinds, clear, B, MIX_SHARES, seed, SPILL)
    batch = Batch(*(t[idx].contiguous() for t in pool.args), family="rollout")
    counts = collections.Counter(kinds[i] for i in idx.tolist())
    pool_counts = collections.Counter(k for k, c in zip(kinds, clear.tolist()) if c)
    DATA.mkdir(exist_ok=True)
    torch.save(
        {
            "A": batch.A, "b": batch.b, "mu0": batch.mu0, "P0": batch.P0, "c": batch.c, "B": B, "J": J, "form": form,
            "seed": seed, "pool": MIX_POOL[J], "pool_size": len(pool), "pool_kinds": dict(pool_counts),
            "shares": {k: counts[k] / B for k in MIX_SHARES},
            "command": "python tools/instance_suite.py --write-mix",
        },
        path,
    )  # fmt: skip
    return batch


def suite_ref_path(form: str) -> Path:
    return DATA / f"suite_ref_{form}.pt"


def suite_reference(form: str, *, cache: bool = True) -> list[tuple[torch.Tensor, ...]]:
    """The cvxpylayers backend's solution (``mean, scale, slack, converged``) of each batch of :func:`suite`.

    Solving the 2,200 instances one by one through diffcp takes about 30 s per form on a small CPU, so the
    solutions are cached in ``tools/data/suite_ref_{form}.pt`` together with the instances they solve:
    the cache is used only where its instances are those :func:`suite` builds in this run to within
    ``1e-12 (1 + |x|)`` (otherwise the reference is solved again, live). :func:`suite` builds them with
    float64 torch ops whose last bits depend on the CPU's vector kernels (measured: up to 7e-15 apart with
    ``ATEN_CPU_CAPABILITY=default``), and a change of 1e-12 in the data moves the solutions far less than
    the 1e-5 at which the tests compare them. ``python tools/instance_suite.py --write-suite-ref`` rewrites
    both.
    """
    import warnings

    from torch_mppi_cbf.solver.cvxpylayers_backend import CvxpyLayersSafeDistribution

    batches = suite(form)
    path = suite_ref_path(form)
    if cache and path.exists():
        data = torch.load(path, weights_only=True)
        same = len(data["inputs"]) == len(batches) and all(
            len(x) == len(batch.args)
            and all(u.shape == v.shape and torch.allclose(u, v, rtol=1e-12, atol=1e-12) for u, v in zip(x, batch.args))
            for x, batch in zip(data["inputs"], batches)
        )
        if same:
            return [tuple(r) for r in data["solutions"]]
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # diffcp's "Solved/Inaccurate" on a few instances
        for batch in batches:
            _, J, m = batch.A.shape
            layer = CvxpyLayersSafeDistribution(m, J, form=form, norm="fro", slack_penalty=1e4)
            with torch.no_grad():
                out.append(tuple(t.detach() for t in layer(*batch.args)))
    if not cache:
        DATA.mkdir(exist_ok=True)
        torch.save(
            {"inputs": [list(b.args) for b in batches], "solutions": [list(r) for r in out], "form": form,
             "command": "python tools/instance_suite.py --write-suite-ref"},
            path,
        )  # fmt: skip
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Regenerate the cached controller-rollout mixes and suite references under tools/data/.")
    parser.add_argument("--write-mix", action="store_true", help="rebuild tools/data/mix_J{3,20}_{gaussian,paper}.pt")
    parser.add_argument("--write-suite-ref", action="store_true", help="rebuild tools/data/suite_ref_{gaussian,paper}.pt")
    parser.add_argument("--J", default="3,20")
    parser.add_argument("--forms", default="gaussian,paper")
    args = parser.parse_args()
    if not (args.write_mix or args.write_suite_ref):
        parser.error("nothing to do: pass --write-mix or --write-suite-ref")
    if args.write_suite_ref:
        for form in args.forms.split(","):
            suite_reference(form, cache=False)
            print(f"suite reference {form}: {suite_ref_path(form)}")
    if not args.write_mix:
        raise SystemExit(0)
    for J in (int(v) for v in args.J.split(",")):
        for form in args.forms.split(","):
            controller_mix(J, form, cache=False)
            data = torch.load(mix_path(J, form), weights_only=True)
            print(f"J={J} {form}: pool {data['pool_size']} ({data['pool_kinds']}), shares {data['shares']}")
