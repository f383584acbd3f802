r"""Exact batched Euclidean projection onto an intersection of halfspaces (the action filters' QP).

.. math::

    \min_d\ \tfrac12\|d\|^2 \quad\text{s.t.}\quad A d \ge r, \qquad A \in \mathbb R^{J\times m}

is the CBF-QP of the paper's shield (eq. ``simple_QP``, with ``d = u - u_MPPI``) and of MPPI-CBF's action
filter under a disturbance. Solved exactly, batched, without iterations:

1. **Feasible instances** (:func:`min_norm_correction`): if ``0`` is infeasible the optimum lies on a
   facet ``{a_j^T d = r_j}``, and a facet's best point is the same problem one dimension lower (in one
   dimension an interval clamp); every candidate is verified against all rows and the feasible one of
   least norm is selected. Exact, ``O(J^m)`` work per instance, no host synchronisation.
2. **Infeasible instances** (no candidate feasible: the halfspaces do not intersect). The softened
   problem ``min 1/2 ||d||^2 + rho/2 ||s||^2 s.t. A d + s >= r`` has the dual
   ``max_{lambda >= 0} lambda^T r - 1/2 lambda^T M lambda``, ``M = A A^T + I / rho`` positive definite, and
   ``d = A^T lambda``. Every dual support ``S`` gives ``lambda_S = M_SS^{-1} r_S``; the dual-feasible one
   with the largest value is the optimum. Enumerated over all ``2^J`` supports for ``J <= 10``; for larger
   ``J`` over the supports within the ``10`` rows most violated at ``d = 0`` (``r_j / ||a_j||``), which is
   the least-violating point of those rows (exact when the rest stay satisfied, reported either way).

The violation ``max(0, r - A d)`` is returned for the caller's status. Differentiable through the selected
candidate; computed in float64.
"""

from __future__ import annotations

import functools
import itertools

import torch

from ..layout import row_norm, rows_times
from ..threads import lapack

__all__ = ["project_halfspaces", "min_norm_correction", "MAX_DUAL_ROWS"]

MAX_DUAL_ROWS = 10
"""Rows enumerated exactly (all ``2^J`` supports) by the infeasible stage."""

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
        n = row_norm(A)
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
    r"""Exact least-norm correction onto an intersection of halfspaces, batched (synchronisation-free: see Screening).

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
    synchronisation); any beyond that keep ``d_k`` and are reported with ``exact`` False. In eager mode on a
    CPU the re-solve is skipped where every instance passed the check (one host synchronisation, which costs
    nothing there, against a full solve of the re-solved share: the same result); compiled, or on another
    device, it always runs and the call has no host synchronisation. Cost ``O(k^m + J m)``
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
    n = row_norm(A)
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
    slack = rn - rows_times(An, d)
    # infeasible screened: infeasible overall; the rows' excess over the tolerance summed (a float reduction)
    certified = ~ok | ((slack - tol * (1.0 + rn.abs())).clamp_min(0.0).sum(-1) == 0.0)
    if A.device.type == "cpu" and not torch.compiler.is_compiling() and bool(certified.all()):
        # eager on a CPU, every screened point certified (the common case): the re-solve below would change
        # nothing. One host synchronisation (free there: the data is on the host), against a full solve of the
        # share's J rows; compiled or on another device the re-solve always runs (no synchronisation)
        return d.reshape(*batch, m), ok.reshape(batch), certified.reshape(batch)
    F = min(B, -(-B // FALLBACK_SHARE))
    redo = (~certified).to(rn.dtype).topk(F).indices  # (F,): the uncertified first
    d_f, ok_f = _solve(An[redo], rn[redo], keep[redo], tol)
    use = ~certified[redo]
    d = d.index_put((redo,), torch.where(use.unsqueeze(-1), d_f, d[redo]))
    ok = ok.index_put((redo,), torch.where(use, ok_f, ok[redo]))
    exact = certified.index_put((redo,), certified[redo] | use)
    return d.reshape(*batch, m), ok.reshape(batch), exact.reshape(batch)


@functools.lru_cache(maxsize=16)
def _dual_masks(J: int) -> torch.Tensor:
    """``(2^J, J)`` bool, every subset of ``J`` rows (built with inference mode off: it outlives the call)."""
    with torch.inference_mode(False):
        return torch.tensor(list(itertools.product((False, True), repeat=J)), dtype=torch.bool)


def project_halfspaces(A: torch.Tensor, r: torch.Tensor, penalty: float = 1e6) -> tuple[torch.Tensor, torch.Tensor]:
    """The projection of the module docstring for a batch.

    Args:
        A: ``(E, J, m)`` rows.
        r: ``(E, J)`` right-hand sides (``A d >= r``).
        penalty: rho of the softened problem used where the halfspaces do not intersect.

    Returns:
        ``d (E, m)`` and the violation ``max(0, r - A d) (E, J)``, in the dtype of ``A``.

    Example:
        >>> A = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
        >>> d, viol = project_halfspaces(A, torch.tensor([[1.0, -2.0]]))
        >>> d, viol
        (tensor([[1., 0.]]), tensor([[0., 0.]]))
    """
    E, J, m = A.shape
    A64, r64 = A.double(), r.double()
    if J == 0:
        return A.new_zeros(E, m), A.new_zeros(E, 0)
    G = A64 @ A64.mT  # (E, J, J)
    d_hard, any_ok, _ = min_norm_correction(A64, r64)  # stage 1: exact where the halfspaces intersect
    any_ok = any_ok & torch.isfinite(d_hard).all(-1)

    d_soft = _soft(A64, r64, G, penalty)
    d = torch.where(any_ok[:, None], d_hard, d_soft)
    viol = (r64 - (A64 @ d.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
    return d.to(A.dtype), viol.to(A.dtype)


def _soft(A: torch.Tensor, r: torch.Tensor, G: torch.Tensor, penalty: float) -> torch.Tensor:
    """Softened projection by dual support enumeration (module docstring, stage 2): ``d (E, m)``."""
    E, J, m = A.shape
    if J > MAX_DUAL_ROWS:  # the most violated rows at d = 0
        an = row_norm(A).clamp_min(1e-300)
        keep = (r / an).topk(MAX_DUAL_ROWS, dim=-1).indices  # (E, Jc)
        A = A.gather(1, keep[..., None].expand(E, MAX_DUAL_ROWS, m))
        r = r.gather(1, keep)
        G = A @ A.mT
        J = MAX_DUAL_ROWS
    masks = _dual_masks(J).to(A.device)
    eye = torch.eye(J, dtype=A.dtype, device=A.device)
    M = G + eye / penalty
    both = masks[:, :, None] & masks[:, None, :]
    Ms = torch.where(both, M[:, None], eye)  # identity outside S forces lambda = 0 there
    rs = torch.where(masks, r[:, None], 0.0)
    lam = lapack(torch.linalg.solve, Ms, rs)
    valid = ((lam >= 0) | ~masks).all(-1)
    value = (lam * r[:, None]).sum(-1) - 0.5 * (lam * (M[:, None] @ lam.unsqueeze(-1)).squeeze(-1)).sum(-1)
    best = torch.where(valid, value, -torch.inf).argmax(-1)  # the empty support (lambda = 0) is always valid
    lam = lam.gather(1, best[:, None, None].expand(-1, 1, J)).squeeze(1).clamp_min(0.0)
    return (A.mT @ lam.unsqueeze(-1)).squeeze(-1)
