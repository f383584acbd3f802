r"""MPPI over per-sample CBF-filtered rollouts (Guaranteed-Safe MPPI style): every sampled control is projected
onto the CBF condition inside the rollout, so MPPI optimises over the filtered ("safe") system.

The projection, :func:`min_norm_correction`, is exact for any number of rows ``J`` and control dimension
``m``, batched and free of host synchronisation (no data-dependent branch), in ``O(J^m)`` work per instance
(``J^2`` for the package's two-input models).
"""

from __future__ import annotations

import torch

from ..conditions import chance_margin
from ..safe_distribution import Status, feasibility_tolerance
from .base import SamplingController

__all__ = ["FilteredMPPI", "min_norm_correction"]

_PARALLEL = 64.0
"""Rows whose unit normals are within ``_PARALLEL * eps`` (sine of the angle) of a line are parallel to it, and
feasibility is decided up to ``_PARALLEL * eps * (1 + |r|)``: rounding of the normalised rows, not a solver
tolerance."""


def _complement(u: torch.Tensor) -> torch.Tensor:
    """``(..., m, m - 1)`` orthonormal basis of the complement of the unit vectors ``u (..., m)``.

    ``m = 2``: the rotation by 90 degrees (exact zeros for axis-aligned rows); otherwise the last ``m - 1``
    columns of the Householder reflection that maps ``e_1`` to ``-sign(u_1) u`` (``||w||^2 >= 2``: no
    cancellation). A zero ``u`` gives some orthonormal basis.
    """
    m = u.shape[-1]
    if m == 2:
        return torch.stack((-u[..., 1], u[..., 0]), -1).unsqueeze(-1)
    s = torch.where(u[..., :1] >= 0, 1.0, -1.0)
    w = torch.cat((u[..., :1] + s, u[..., 1:]), -1)  # u + sign(u_1) e_1
    ww = w.unsqueeze(-1) * w.unsqueeze(-2)
    H = torch.eye(m, dtype=u.dtype, device=u.device) - 2.0 * ww / w.square().sum(-1)[..., None, None]
    return H[..., 1:]


def _facets(
    A: torch.Tensor, r: torch.Tensor, tol_r: torch.Tensor, tol: float, line: torch.Tensor | None = None, top: bool = False
):
    """Exact ``argmin ||d||`` s.t. ``A d >= r`` for ``A (..., J, m)``, ``r (..., J)``, by recursion over facets.

    If ``0`` is infeasible the optimum lies on the boundary, so on a facet ``{a_j^T d = r_j}``; on that
    hyperplane ``d = p_j + T_j z`` (``p_j = r_j a_j / ||a_j||^2`` its foot, ``T_j`` an orthonormal basis of
    ``a_j^perp``) and ``||d||^2 = ||p_j||^2 + ||z||^2``, so the facet's best point is the same problem in
    ``m - 1`` dimensions with rows ``T_j^T a_i`` and right-hand sides ``r_i - a_i^T p_j``. In one dimension it
    is ``0`` clamped to ``[max r_i/a_i (a_i > 0), min r_i/a_i (a_i < 0)]``, ignoring rows with
    ``|a_i| <= tol`` (parallel to the line), and the point is then *verified* against every row
    (``r_i - a_i z <= tol_r_i``), so a candidate is accepted only if it is feasible. The least norm over
    ``0`` and the accepted facet points is the optimum; if none is accepted, the facet point with the least
    sum of squared violations is returned.

    ``line`` (``(..., J)`` bool) says the rows are already unit (or zero where False), as at the top level.

    Returns ``d (..., m)``, ``ok (...)`` (the halfspaces intersect) and the violations ``(..., J)`` of ``d``
    (``None`` with ``top``: only the sub-problems need them).
    """
    m = A.shape[-1]
    if m == 1:
        a = A[..., 0]
        q = r / torch.where(a.abs() <= tol, 1.0, a)  # safe division: no inf/NaN in the unselected branch
        lo = torch.where(a > tol, q, -torch.inf).amax(-1, keepdim=True)
        hi = torch.where(a < -tol, q, torch.inf).amin(-1, keepdim=True)
        z = torch.minimum(lo.clamp_min(0.0), hi)  # (..., 1)
        viol = (r - a * z).clamp_min(0.0)
        return z, (viol <= tol_r).all(-1), viol
    if line is None:  # a sub-problem's rows are not unit
        n = torch.linalg.vector_norm(A, dim=-1)
        line = n > tol  # a row (nearly) parallel to the whole current subspace has no facet here
        inv = torch.where(line, n.clamp_min(tol).reciprocal(), 0.0)
        unit, rho = A * inv.unsqueeze(-1), r * inv  # rho: signed distance of each facet from 0
    else:
        unit, rho = A, r
    J = A.shape[-2]
    if m == 2:  # one batched matmul gives both u_j^T a_i and t_j^T a_i
        T = _complement(unit)[..., 0]  # (..., J, 2) each facet's direction
        cs = torch.cat((unit, T), -2) @ A.mT  # (..., 2J, J)
        cos, sub_A = cs[..., :J, :], cs[..., J:, :].unsqueeze(-1)
    else:
        T = _complement(unit)  # (..., J, m, m-1)
        cos = unit @ A.mT
        sub_A = (A.unsqueeze(-3).unsqueeze(-1) * T.unsqueeze(-3)).sum(-2)  # (..., J_facet, J_row, m-1)
    sub_r = r.unsqueeze(-2) - rho.unsqueeze(-1) * cos  # r_i - a_i^T p_j
    sub_tol = tol_r.unsqueeze(-2) + (tol * rho.abs()).unsqueeze(-1)
    z, found, viol = _facets(sub_A, sub_r, sub_tol, tol)  # (..., J, m-1), (..., J), (..., J, J)
    found = found & line
    walk = z * T if m == 2 else (T * z.unsqueeze(-2)).sum(-1)
    cand = rho.unsqueeze(-1) * unit + walk  # (..., J, m)
    any_found = found.any(-1, keepdim=True)
    norm = torch.where(found, rho.square() + z.square().sum(-1), torch.inf)
    key = torch.where(any_found, norm, viol.square().sum(-1))  # none feasible: the least squared violation
    best = key.argmin(-1, keepdim=True)
    d = cand.gather(-2, best.unsqueeze(-1).expand(*best.shape, m)).squeeze(-2)
    zero_ok = (r <= tol_r).all(-1, keepdim=True)
    ok = (zero_ok | any_found).squeeze(-1)
    if top:
        return d.masked_fill(zero_ok, 0.0), ok, None
    viol = viol.gather(-2, best.unsqueeze(-1).expand(*best.shape, J)).squeeze(-2)
    return d.masked_fill(zero_ok, 0.0), ok, viol.masked_fill(zero_ok, 0.0)


FALLBACK_SHARE = 8
"""With screening, up to ``ceil(B / FALLBACK_SHARE)`` uncertified instances per call are re-solved on all rows."""

AUTO_SCREEN = 2
AUTO_SCREEN_ROWS = 8
AUTO_SCREEN_ENTRIES = 2**16
"""``screen="auto"`` of :class:`FilteredMPPI`: screen to ``AUTO_SCREEN`` rows where there are at least
``AUTO_SCREEN_ROWS`` rows and a horizon step's problems hold at least ``AUTO_SCREEN_ENTRIES`` row pairs
(``E K J^2``); otherwise the full solve costs fewer ops (measured with ``scripts/compare_filtered.py --timing``)."""

VOID_CORRECTION = 1e9
"""A row ``a^T d >= r`` with ``||a|| VOID_CORRECTION <= 1 + |r|`` is void (``L_g h = 0`` up to rounding: relative
degree two, or a state at an obstacle's centre): it would ask for corrections beyond ``1e9``; it is skipped."""


def _solve(An: torch.Tensor, rn: torch.Tensor, keep: torch.Tensor, tol: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_facets` on unit rows (zero where not ``keep``): ``d (..., m)``, ``feasible (...)``."""
    if An.shape[-2] == 1:  # the closed form
        return rn.clamp_min(0.0) * An[..., 0, :], torch.ones_like(rn[..., 0], dtype=torch.bool)
    d, ok, _ = _facets(An, rn, tol * (1.0 + rn.abs()), tol, line=keep, top=True)
    return d, ok


def min_norm_correction(
    A: torch.Tensor, r: torch.Tensor, void: torch.Tensor | None = None, *, screen: int | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r"""Exact least-norm correction onto an intersection of halfspaces, batched and synchronisation-free.

    .. math::

        d^\star = \arg\min_d \|d\|^2 \quad\text{s.t.}\quad a_j^\top d \ge r_j,\quad j = 1..J

    (the CBF-QP of a per-sample filter; with ``J = 1`` the closed form ``d = max(0, r) a^T / ||a||^2``).
    Rows are normalised to unit normals; then, by recursion over facets (the optimum is ``0`` or lies on a
    facet, and a facet's best point is the same problem one dimension lower; in one dimension an interval
    clamp), every candidate is verified against all rows and the least-norm feasible one is selected with
    ``argmin``. Exact up to rounding (rows within ``64 eps`` of parallel count as parallel) for every ``J``
    and ``m``; work and memory ``O(J^m)`` per instance (``m = 2``: ``(J, J)`` tensors), no Python branch on
    values, so it compiles with ``fullgraph=True``. Differentiable (piecewise) in ``A`` and ``r`` through the
    selected candidate.

    **Screening** (``screen = k < J``): the problem is first solved on the ``k`` rows with the largest
    normalised violation at ``0`` (``r_j / ||a_j||``, the rows closest to binding). That point ``d_k`` is
    optimal for all rows iff it satisfies all of them (the ``k``-row problem is a relaxation), which is
    checked in ``O(J m)``: such instances are exact. Up to ``ceil(B / FALLBACK_SHARE)`` instances (of the ``B``
    in the batch) that fail the check are re-solved on all rows (a fixed-size gather, still without
    synchronisation); any beyond that keep ``d_k`` and are reported with ``exact`` False. Cost ``O(k^m + J m)``
    per instance plus ``O(J^m)`` for the re-solved eighth, instead of ``O(J^m)`` for all. Far obstacles have very
    negative ``r_j / ||a_j||`` and cannot bind. Where the screened rows do not intersect, neither do all
    rows: ``feasible`` is False and the screened problem's least-violating point is returned.

    Rows flagged ``void``, void rows (``||a_j|| VOID_CORRECTION <= 1 + |r_j|``: ``L_g h = 0`` up to rounding) and
    non-finite rows are skipped: no correction can change them. Where the other halfspaces do not
    intersect, ``feasible`` is False and ``d`` is the facet point with the least sum of squared violation
    distances ``sum_j max(0, r_j - a_j^T d)^2 / ||a_j||^2`` (least violating among the facet points, not
    necessarily overall; in one dimension the nearer end of the empty interval).

    Args:
        A: ``(..., J, m)`` rows.
        r: ``(..., J)`` right-hand sides.
        void: ``(..., J)`` bool, rows to skip (default none).
        screen: solve on the ``screen`` most violated rows first (above); ``None`` (default) or ``>= J``:
            all rows.

    Returns:
        ``d (..., m)``, ``feasible (...)`` bool (the non-void halfspaces intersect) and ``exact (...)`` bool
        (``d`` is the optimum over all rows where feasible; False only for uncertified screened instances
        beyond the re-solve budget).

    Example:
        >>> A = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]])  # x >= 1, y >= 1, x + y >= 1
        >>> d, feasible, exact = min_norm_correction(A, torch.tensor([[1.0, 1.0, 1.0]]))
        >>> d, feasible, exact
        (tensor([[1., 1.]]), tensor([True]), tensor([True]))
    """
    if screen is not None and (not isinstance(screen, int) or isinstance(screen, bool) or screen < 1):
        raise ValueError(f"screen: expected a positive int or None, got {screen!r}")
    J, m = A.shape[-2:]
    batch = A.shape[:-2]
    true = torch.ones(batch, dtype=torch.bool, device=A.device)
    if m == 0 or J == 0:
        return A.new_zeros(*batch, m), true, true
    tol = _PARALLEL * torch.finfo(A.dtype).eps
    n = torch.linalg.vector_norm(A, dim=-1)
    keep = (n * VOID_CORRECTION > 1.0 + r.abs()) & (n < torch.inf)  # False for NaN too
    if void is not None:
        keep = keep & ~void
    inv = torch.where(keep, n.clamp_min(1.0 / VOID_CORRECTION).reciprocal(), 0.0)
    # a skipped row becomes 0 >= -1: always satisfied, never a facet
    An = torch.where(keep.unsqueeze(-1), A * inv.unsqueeze(-1), 0.0)
    rn = torch.where(keep, r * inv, -1.0)
    if screen is None or screen >= J:
        d, ok = _solve(An, rn, keep, tol)
        return d, ok, true
    An, rn, keep = An.reshape(-1, J, m), rn.reshape(-1, J), keep.reshape(-1, J)
    B = An.shape[0]
    idx = rn.topk(screen, -1).indices  # (B, k)
    d, ok = _solve(An.gather(1, idx.unsqueeze(-1).expand(B, screen, m)), rn.gather(1, idx), keep.gather(1, idx), tol)
    slack = rn - (An @ d.unsqueeze(-1)).squeeze(-1)
    certified = ~ok | (slack <= tol * (1.0 + rn.abs())).all(-1)  # infeasible screened: infeasible overall
    F = min(B, -(-B // FALLBACK_SHARE))
    redo = (~certified).to(rn.dtype).topk(F).indices  # (F,): the uncertified first
    d_f, ok_f = _solve(An[redo], rn[redo], keep[redo], tol)
    use = ~certified[redo]
    d = d.index_put((redo,), torch.where(use.unsqueeze(-1), d_f, d[redo]))
    ok = ok.index_put((redo,), torch.where(use, ok_f, ok[redo]))
    exact = certified.index_put((redo,), certified[redo] | use)
    return d.reshape(*batch, m), ok.reshape(batch), exact.reshape(batch)


class FilteredMPPI(SamplingController):
    r"""MPPI whose every sampled control is filtered by the CBF condition inside the rollout.

    Guaranteed-Safe MPPI (arXiv 2410.02154) optimises over a "safe system": at every horizon step ``k``
    (time ``t_k = t + k dt``) each sample's applied control ``v = U_k + delta u`` (``delta u = L eps``,
    ``L L^T = noise_sigma``, as in :class:`~torch_mppi_cbf.controllers.MPPI`) is replaced by its least-norm
    correction onto the CBF condition at the sample's own state,

    .. math::

        v^\mathrm{f} = \mathrm{clamp}\bigl(v + d^\star\bigr),\qquad
        d^\star = \arg\min_d \|d\|^2 \ \text{s.t.}\ A_j(x_k)\, d \ge b_j(x_k, v) + \text{margin}_j ,

    with the rows of :meth:`~torch_mppi_cbf.controllers.base.SamplingController.rows` (the barrier rows of
    ``condition``, :mod:`torch_mppi_cbf.conditions`: continuous, discrete, hocbf, time-varying; then the finite
    action limits as rows), and ``x_{k+1} = step(x_k, v^f)``. For one row of the paper's continuous condition
    this is the closed form

    .. math::

        v^\mathrm{f} = v + \frac{\max\bigl(0, -(\partial_t h + L_f h + L_g h\, v + \alpha h)\bigr)}
        {\|L_g h\|^2}\, L_g h^\top ;

    for several rows the exact projection onto their intersection, :func:`min_norm_correction` (``O(J^2)``
    per sample for two inputs; with ``screen = k`` first on the ``k`` rows closest to binding, with an
    optimality certificate and an exact re-solve of uncertified samples). The exact projection is used rather
    than a composite barrier (the smooth minimum ``-(1/k) log sum exp(-k h_j)`` as one row) because it keeps
    each row's own condition (the composite is conservative by up to ``log(J) / k``, needs ``k`` tuned, and
    with action limits still leaves a projection onto several rows) and consumes rows only, so every
    condition and the limit rows work unchanged. Its price: about 70 small batched tensor ops per horizon
    step (one row: the closed form, about 20), which in eager PyTorch costs about as much as MPPI-CBF's
    closed-form safe-distribution program (``scripts/compare_filtered.py --timing``).

    The update law (eq. ``discrete_update_law``) weighs the filtered perturbations
    ``delta u^f = v^f - U_k`` (``ctrl.last.perturbations``), and the cost (with MPPI's indicator penalty,
    which only the samples the filter could not keep safe pay) is evaluated on the filtered rollout. Each
    sample's filter result lands in ``ctrl.last.status (K, T)``: SOLVED; INFEASIBLE where the rows do not
    intersect (the least-violating candidate of :func:`min_norm_correction` is applied) or the clamp to the
    limits broke a row; INACCURATE where screening could not certify the point (rare, see there). The
    residual violation ``max(0, b - A (v^f - v))`` of every row after the clamp is ``ctrl.last.slack (K, T, J)``.

    **Chance margin** (``chance_margin=True``, and always with ``disturbance_sigma``): the barrier rows are
    tightened by ``c ||L^T a_j||`` (its square for ``form="paper"``) with ``L`` the disturbance factor if given,
    else ``chol(noise_sigma)`` (the shield's convention, :func:`~torch_mppi_cbf.controllers.shielded.chance_rows`),
    so each filtered control satisfies the condition under a Gaussian ``L eps`` on the executed control with
    probability ``>= 1 - delta`` per row.

    Guaranteed: every filtered sample satisfies the linearised condition (with its margin) at every step
    where the rows intersect (status SOLVED), up to rounding. The returned action ``U_0 = sum_k w_k v^f_{k,0}``
    is a convex combination of controls that satisfy the same rows at the current state: for the
    continuous and hocbf conditions (``A`` and ``b + A v`` depend on the state only) it satisfies them too,
    when every sample's first step is SOLVED (no separate action filter is needed); the discrete condition
    linearises around each sample's own next state, so there this holds only approximately. Not
    guaranteed: safety between and after the horizon's Euler steps (the condition is imposed at each step's
    start), rows that do not intersect (reported), rows with ``L_g h = 0`` (skipped: no correction can
    change them; reported in ``slack``).

    The horizon loop has no host synchronisation (no ``.item()``, ``bool(tensor)``, ``nonzero()``): it can be
    compiled with ``torch.compile(fullgraph=True)``. The action is differentiable w.r.t. ``alpha`` and ``c``
    (where a row is active) through the filter. Related: MPPI-DBaS (arXiv 2502.14387) embeds the barrier in
    the sampled dynamics as a barrier state instead of projecting the controls.

    Args:
        *args, **kwargs: as :class:`~torch_mppi_cbf.controllers.base.SamplingController`.
        chance_margin: tighten the barrier rows by the chance margin (above); default False.
        screen: rows screened per sample (:func:`min_norm_correction`): a positive int, ``None`` (all rows,
            ``O(J^2)``) or ``"auto"`` (default): ``AUTO_SCREEN = 2`` rows where ``J >= 8`` and
            ``E K J^2 >= 2^16`` (many samples among many obstacles), else all rows. Screening pays only for
            large batches: for small ones its extra ops (the certificate, the fixed-size re-solve) cost more
            than the ``J^2`` work they save.

    Example:
        >>> from torch_mppi_cbf.dynamics import Unicycle; from torch_mppi_cbf.barriers import CircleObstacles; from torch_mppi_cbf.costs import GoalCost
        >>> ctrl = FilteredMPPI(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]),
        ...                     num_samples=64, seed=0)
        >>> ctrl(torch.zeros(3)).shape
        torch.Size([2])
        >>> bool((ctrl.last.status == 0).all())  # every sample's filter was feasible
        True
    """

    _EXTRA_OPTIONS = ("chance_margin", "screen")

    def __init__(self, *args, chance_margin: bool = False, screen: int | str | None = "auto", **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if not isinstance(chance_margin, bool):
            raise ValueError(f"chance_margin: expected a bool, got {chance_margin!r}")
        if screen not in (None, "auto") and (not isinstance(screen, int) or isinstance(screen, bool) or screen < 1):
            raise ValueError(f"screen: expected a positive int, None or 'auto', got {screen!r}")
        self.chance_margin = chance_margin
        self.screen = screen

    def screen_rows(self, batch: int) -> int | None:
        """The ``screen`` of :func:`min_norm_correction` for ``batch = E K`` problems per horizon step."""
        if self.screen != "auto":
            return self.screen
        J = self.num_constraints
        return AUTO_SCREEN if J >= AUTO_SCREEN_ROWS and batch * J * J >= AUTO_SCREEN_ENTRIES else None

    def margin_scale(self) -> torch.Tensor | None:
        """``(m, m)`` factor ``L`` of the chance margin: the disturbance's, else (``chance_margin``) the noise's, else None."""
        if self.disturbance_scale is not None:
            return self.disturbance_scale
        return self.noise_scale if self.chance_margin else None

    def filter_rows(self, x: torch.Tensor, v: torch.Tensor, t=None, *, class_k=None, scale=None):
        """The filter's rows on a correction ``d`` of ``v``: ``A (..., J, m)``, ``b (..., J)``; with ``scale`` (the
        margin's factor, :meth:`margin_scale`) the barrier rows carry the chance margin."""
        A, b, _ = self.rows(x, v, t, class_k=class_k)
        if scale is None:
            return A, b
        Jb = self.num_barrier_rows
        return A, torch.cat((b[..., :Jb] + chance_margin(A[..., :Jb, :], scale, self.c, self.form), b[..., Jb:]), -1)

    def _rollout(self, x, U, eps, t):
        E, K, T, m = eps.shape
        du = eps @ self.noise_scale.mT  # (E, K, T, m), covariance L L^T
        class_k, scale, screen = self.class_k(), self.margin_scale(), self.screen_rows(E * K)
        moving = self.barrier.time_varying
        te = t[:, None]  # (E, 1)
        xt = x.unsqueeze(1).expand(E, K, x.shape[-1])
        states, dus, rows, exacts = [xt], [], [], []
        for k in range(T):
            ut = U[:, None, k]  # (E, 1, m)
            v = ut + du[:, :, k]
            A, b = self.filter_rows(xt, v, te + k * self.dynamics.dt if moving else None, class_k=class_k, scale=scale)
            d, _, exact = min_norm_correction(A, b, screen=screen)
            vf = self.clamp(v + d)
            xt = self.dynamics.step(xt, vf)
            states.append(xt)
            dus.append(vf - ut)
            rows.append((A, b, vf - v))
            exacts.append(exact)
        states = torch.stack(states, 2)
        du = torch.stack(dus, 2)  # (E, K, T, m)
        S = self._running_cost(states, U.unsqueeze(1) + du, t)
        # Diagnostics once per rollout: the residual violation of every row after the clamp (a non-finite
        # row, from a sample whose state blew up, counts as void, as in MPPI-CBF; its cost is non-finite).
        A, b, dv = (torch.stack(z, 2) for z in zip(*rows))  # (E, K, T, J, m), (E, K, T, J), (E, K, T, m)
        slack = torch.nan_to_num((b - (A * dv.unsqueeze(-2)).sum(-1)).clamp_min(0.0), nan=0.0, posinf=0.0)
        tol = feasibility_tolerance(x.dtype)
        held = (slack.detach() <= tol * (1.0 + b.detach().abs())).all(-1)
        status = torch.where(held, Status.SOLVED.value, Status.INFEASIBLE.value)
        status = torch.where(torch.stack(exacts, 2), status, Status.INACCURATE.value)
        return states, du, S, status.to(torch.int64), slack
