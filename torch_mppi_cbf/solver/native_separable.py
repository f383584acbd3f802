r"""Closed form of the safe-distribution program whose binding rows lie on the control axes (gaussian form).

Two families of the controllers' programs have it: the unicycle's rows ``A_j = [L_g h_j, 0]`` all weigh the
speed channel only, and an acceleration-controlled robot with its action limits as rows (``+-e_i``) has, away
from the obstacles, only the limits binding, its CBF rows holding. A row on axis ``i`` (``a_j = k_j e_i``) sees
the mean through ``y_i = mu_i`` and the scale through ``xi_i = ||P^T e_i||`` (row ``i`` of ``P``). Dividing it by
``|k_j|`` (gaussian form: ``c ||P^T a_j|| = c |k_j| xi_i``), a row with ``k_j > 0`` reads ``y_i >= beta_j + c xi_i``
and one with ``k_j < 0`` reads ``y_i <= beta_j - c xi_i``, ``beta_j = b_j / k_j``: every lower row of a channel has
the slope ``c``, every upper one ``-c``, so only the tightest of each side can bind,
``lo_i + c xi_i <= y_i <= hi_i - c xi_i`` with ``lo_i = max beta_j`` over the lower rows of channel ``i`` and
``hi_i = min beta_j`` over its upper rows. As ``||mu - mu0||_1 >= sum_i |y_i - y0_i|`` and
``||P - P0||_F >= ||xi0 - xi||_2`` (each row of ``P - P0`` is at least the change of its norm; equality for the
moves ``mu_i = y_i`` and each row of ``P0`` scaled by ``xi_i / xi0_i``), the program over the axis rows is

.. math::

    \min_{y,\ 0 \le \xi \le \xi_0}\ \sum_i |y_i - y_{0,i}| + \|\xi_0 - \xi\|_2
    \quad\text{s.t.}\quad lo_i + c\,\xi_i \le y_i \le hi_i - c\,\xi_i .

**Separable cases, exact.** Where ``lo_i <= hi_i`` for every channel (no slack needed):

* ``c >= 1``: the scale shrinks first, ``xi_i = clamp(min(xi0_i, (y0_i - lo_i) / c, (hi_i - y0_i) / c), 0)``,
  ``y_i = clamp(y0_i, lo_i, hi_i)`` (the paper's collapse of a channel at a binding row). A move of ``y_i`` by
  ``eps`` costs ``eps`` and lowers the shrink that channel needs by at most ``eps / c``, hence the 2-norm by at
  most ``eps / c <= eps`` (it is 1-Lipschitz in each coordinate): no move pays except into ``[lo_i, hi_i]``,
  and the least shrink per channel gives the least 2-norm.
* one channel carrying rows, any ``c``: for ``c < 1`` the mean moves first, ``xi = clamp(min(xi0,
  (hi - lo) / (2 c)), 0)``, ``y = clamp(y0, lo + c xi, hi - c xi)`` (a unit of relief costs ``1`` in mean and
  ``1 / c`` in scale).

(Two channels with ``c < 1`` couple through the 2-norm: left to :mod:`.native_axis_aligned`.) The rows off
the axes do not enter; the point is a relaxation's optimum, so where it satisfies them (checked in the full
space) it is the program's optimum, ``found``. Zero rows hold where ``b_j <= 0``. Where no row binds at all
(any model) the point is the nominal ``(mu0, P0)``.

About 90 tensor operations for the whole batch whatever ``J`` (no candidates; about 135 where rows off the
axes are checked at the point), counted for ``B = 1000``, ``J = 20``, ``m = 2``.

**One channel.** Where every row of the batch lies on one axis ``i`` (one column of ``A`` carries all its
nonzero entries, found by one reduction and a host synchronisation: the unicycle's rows ``[L_g h_j, 0]``), the
per-row bookkeeping (which channel, which side) is the sign of ``k_j = a_ji``, and the stage computes ``lo``,
``hi`` and the zero rows' test in float arithmetic on ``(B, J)``: ``lo = max_j n_j / k_j^+`` with ``k^+ =
max(k, 0) + 0`` and ``n_j = b_j`` where ``k_j > 0``, ``-1`` elsewhere (``-1 / +0 = -inf``), ``hi`` the same on
``-k``, a zero row failing where ``max(b_j - tol', 0)`` is positive. A batch with a bound ``b_j = -inf`` (a row
that always holds, whose numerator would be ``-inf`` times 0) takes the general form. The result is the general
formula's, bit for bit but for the sign of a zero (``tests/test_native_separable.py``; 20 000 random batches
with infinite, NaN, huge and signed-zero entries and a positive finite ``c``, a scratch comparison, agreed on
every value). On this CPU a comparison that makes a bool tensor, a ``where``, a ``masked_fill`` or a maximum over
a last dimension of ``J`` costs 5 to 16 times a multiply at ``(1000, 20)``,
and this form has few of them (``BENCHMARKS.md``, "The rows' bookkeeping: masks against float arithmetic",
``scripts/bench_layout.py``: the bound ``lo`` in 73 against 128 microseconds).
:class:`~.native_parallel_rows.ParallelRows` runs it first when no derivative is wanted (gaussian form); the
instances it leaves go to the general closed forms. With derivatives wanted it does not run, so they are the
general stages' (this structure would miss changes of ``A`` off the axes).
"""

from __future__ import annotations

import math

import torch

from ..layout import rows_times, spread_norm
from .native_common import Candidate, constant_cache

__all__ = ["separable_candidates"]


@constant_cache(16)
def _constants(m: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(ones(m), arange(m))`` in ``dtype``."""
    return torch.ones(m, dtype=dtype, device=device), torch.arange(m, dtype=dtype, device=device)


def separable_candidates(A: torch.Tensor, b: torch.Tensor, mu0: torch.Tensor, P0: torch.Tensor, c: torch.Tensor, *,
                         feas_tol: float) -> Candidate:
    """The exact optimum of every instance whose binding rows lie on the axes in a separable case (module
    docstring); ``found`` marks those, the others get the nominal point (not certified).

    Args:
        A: ``(B, J, m)``.
        b: ``(B, J)``.
        mu0: ``(B, m)``.
        P0: ``(B, m, m)``.
        c: ``(B,)``, positive.
        feas_tol: relative tolerance of the certificate (the rows off the axes, the zero rows).

    Returns:
        :class:`~.native_common.Candidate` (``cost`` None), zero slack everywhere.
    """
    B, J, m = A.shape
    if A.numel():
        # the columns that carry an entry (NaN counts: amax propagates it); at most one, and no bound -inf (a row
        # that always holds: its numerator below would be -inf times 0), the one-channel form
        stats = torch.cat((A.abs().amax((0, 1)), b.fmin(b.new_tensor(math.inf)).amin().reshape(1))).tolist()  # (NaN b: +inf)
        carried = [i for i, v in enumerate(stats[:m]) if v != 0.0]
        if len(carried) <= 1 and stats[m] != -math.inf:
            return _one_channel(A, b, mu0, P0, c, carried[0] if carried else 0, feas_tol=feas_tol)
    return _channels(A, b, mu0, P0, c, feas_tol=feas_tol)


def _channels(A: torch.Tensor, b: torch.Tensor, mu0: torch.Tensor, P0: torch.Tensor, c: torch.Tensor, *,
              feas_tol: float) -> Candidate:
    """:func:`separable_candidates` on rows on any axes (module docstring)."""
    B, J, m = A.shape
    # (B, J)-sized work is what costs here (a few microseconds per operation at the controllers' sizes): the
    # reductions over the m entries of a row as products with constant vectors, the nonzero pattern as
    # floats (no boolean intermediate of A's size), the per-channel work on (B, m)
    ones, index = _constants(m, A.dtype, A.device)
    nzf = torch.maximum(A.abs().sign(), (A - A).nan_to_num(1.0))  # 1 where a_ji != 0, NaN included (sign(NaN) is 0)
    cnt = nzf @ ones  # (B, J) channels each row weighs
    axis = cnt == 1
    k = A @ ones  # (B, J): a_j = k_j e_i on its axis
    ch = nzf @ index  # (B, J): that axis (on the others any index: their entries are masked)
    ch = (ch if m == 2 else ch.clamp(0, m - 1)).long()
    beta = b / k  # only read on axis rows (k != 0 there)
    # per channel, the tightest lower and upper row (scatter-reduced over the rows: (B, J) work)
    lo = torch.full((B, m), -torch.inf, dtype=A.dtype, device=A.device).scatter_reduce(
        1, ch, torch.where(axis & ~(k <= 0), beta, -torch.inf), "amax")  # (a NaN k: a NaN bound, refused below)
    hi = torch.full((B, m), torch.inf, dtype=A.dtype, device=A.device).scatter_reduce(
        1, ch, torch.where(axis & (k < 0), beta, torch.inf), "amin")
    cc = c.unsqueeze(-1)
    shrink = cc >= 1.0
    xi0 = (P0.square() @ ones).sqrt()  # (B, m): the rows' norms (as a product: see above)
    xi = torch.where(shrink, torch.minimum(mu0 - lo, hi - mu0) / cc, (hi - lo) / (2.0 * cc))
    xi = torch.minimum(xi, xi0).clamp_min(0.0)
    cx = torch.where(shrink, 0.0, cc * xi)
    y = torch.maximum(torch.minimum(mu0, hi - cx), lo + cx)
    scale = P0 * torch.where(xi0 > 0, xi / xi0, 1.0).unsqueeze(-1)  # (no derivative through this stage)
    # the certificate: separable, no slack on the axes, the zero rows and the rows off the axes hold at the point;
    # a zero row holds where b_j <= tol (1 + |b_j|), i.e. b_j <= tol / (1 - tol)
    zero = cnt == 0
    fails = (zero & ~(b <= feas_tol / (1.0 - feas_tol))).any(-1)  # (a NaN b_j fails)
    if not bool((axis | zero).all()):  # rows off the axes (a host synchronisation; none for the unicycle)
        Ay = rows_times(A, y)
        spread = c.unsqueeze(-1) * spread_norm(A, scale)
        tol = feas_tol * (1.0 + b.abs() + Ay.abs() + spread)
        fails = fails | ~(axis | zero | (Ay - b - spread >= -tol)).all(-1)
    # c < 1 with two channels carrying rows couples them (left to the axis-aligned stage); a channel carries
    # rows where it has a finite bound (b finite: void rows are zero rows)
    used = (lo > -torch.inf) | (hi < torch.inf)
    coupled = (c < 1.0) & (used.to(A.dtype) @ ones > 1.0)
    # a point with a non-finite coordinate (NaN times zero) is refused, never certified; lo > hi: slack needed
    bad = ((y + xi) * 0.0 @ ones != 0.0) | (lo > hi).any(-1)
    ok = ~(fails | coupled | bad)
    mean = torch.where(ok.unsqueeze(-1), y, mu0)
    scale = torch.where(ok.view(B, 1, 1), scale, P0)
    return Candidate(mean, scale, torch.zeros_like(b), ok)


@constant_cache(16)
def _others(m: int, i: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The channels but ``i`` (an index ``(m - 1,)``) and ``m - 1`` ones."""
    idx = torch.tensor([j for j in range(m) if j != i], device=device)
    return idx, torch.ones(m - 1, dtype=dtype, device=device)


def _one_channel(A: torch.Tensor, b: torch.Tensor, mu0: torch.Tensor, P0: torch.Tensor, c: torch.Tensor, i: int, *,
                 feas_tol: float) -> Candidate:
    """:func:`separable_candidates` where no column of ``A`` but ``i`` has a nonzero entry (module docstring,
    "One channel"): the same point and certificate, in float arithmetic over the rows."""
    B, J, m = A.shape
    ones = _constants(m, A.dtype, A.device)[0]
    k = A[..., i]  # (B, J): a_j = k_j e_i (a contiguous slice in the rows' layout)
    # lo = max of b_j / k_j over k_j > 0 and hi = min over k_j < 0 (a NaN k_j: a NaN bound, refused below, as
    # the general form): numerators -1 over +0 (-inf) outside the side, so no mask and no where over (B, J)
    kp = k.clamp_min(0.0) + 0.0  # (+ 0: -0 becomes +0)
    sp = kp.sign()
    lo = (torch.addcmul(sp - 1.0, b, sp) / kp).max(-1).values
    kn = (-k).clamp_min(0.0) + 0.0
    sn = kn.sign()
    hi = -(torch.addcmul(sn - 1.0, b, sn) / kn).max(-1).values  # b_j / -k_j = -(b_j / k_j)
    # a zero row (k_j = 0) holds where b_j <= tol / (1 - tol): the excess over that summed over the zero rows
    zero = 1.0 - k.abs().sign()
    fails = ((b - feas_tol / (1.0 - feas_tol)).clamp_min(0.0) * zero) @ _constants(J, A.dtype, A.device)[0] > 0.0
    mu = mu0[:, i]
    xi0 = (P0.square() @ ones).sqrt()  # (B, m)
    xi0_i = xi0[:, i]
    shrink = c >= 1.0
    xi = torch.where(shrink, torch.minimum(mu - lo, hi - mu) / c, (hi - lo) / (2.0 * c))
    xi = torch.minimum(xi, xi0_i).clamp_min(0.0)
    cx = torch.where(shrink, 0.0, c * xi)
    y = torch.maximum(torch.minimum(mu, hi - cx), lo + cx)
    # refused as in the general form: a non-finite coordinate of the point (the other channels keep mu0 and
    # the norms of their rows of P0), lo > hi (slack needed), a zero row that fails
    finite = (y + xi) * 0.0
    if m > 1:
        idx, ones_rest = _others(m, i, A.dtype, A.device)
        finite = finite + ((mu0 + xi0).index_select(1, idx) * 0.0) @ ones_rest
    bad = (finite != 0.0) | (lo > hi) | fails
    ok = ~bad
    y = torch.where(ok, y, mu)
    ratio = torch.where(ok & (xi0_i > 0), xi / xi0_i, 1.0)
    one = torch.ones_like(ratio)
    mean = torch.stack([y if j == i else mu0[:, j] for j in range(m)], -1)
    scale = P0 * torch.stack([ratio if j == i else one for j in range(m)], -1).unsqueeze(-1)
    return Candidate(mean, scale, torch.zeros_like(b), ok)
