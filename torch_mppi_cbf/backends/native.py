r"""Native (pure torch) batched solver of the safe-distribution program, the default backend.

Solves, for every problem of a batch (paper eq. ``convex_opt``; ``SDP for MPPI_CBF`` for the paper form),

.. math::

    \min_{\mu, P, s}\ \|\mu - \mu_0\|_1 + \|P - P_0\|_F + \rho \textstyle\sum_j s_j
    \quad\text{s.t.}\quad a_j^\top\mu - b_j + s_j \ge c\,\|P^\top a_j\| \ (\text{gaussian})
    \ \text{or}\ c\,\|P^\top a_j\|^2 \ (\text{paper}),\qquad s \ge 0,

exactly, in stages; each certifies its result (a relaxation's optimum that is feasible is optimal, or a
converged interior point), and an instance goes on to the next stage only if it is not certified:

1. **Parallel rows** (:mod:`.native_rank_one`): the rows parallel to the row of largest norm (all the
   unicycle's rows are) reduce the program exactly to a two-variable convex program in
   ``(u^T mu, ||P^T u||)``, solved in closed form for any number of rows, slack included (infeasible
   instances: robots inside an obstacle, contradicting rows). The controllers' unicycle batches end
   here. The first pass takes the ``max_rows`` rows of least margin; where its point violates a dropped
   row, further passes take twice the rows (those violated first) up to ``J``.
2. **Single row** (:mod:`.native_closed_form`): per row, the optimum of the program with that row alone
   (a greedy allocation of the margin to the scale, the mean and the slack); certified where it
   satisfies every other row. Covers the general (non-parallel) instances with at most one active row.
3. **Axis-aligned rows** (:mod:`.native_axis`, gaussian form, ``m = 2``): the program over the rows that
   lie on a coordinate axis (action limits, the unicycle's rows), any number of them active, in closed
   form; certified where it satisfies the other rows. Covers two saturated channels at once.
4. **Scale only** (:mod:`.native_scale`, any ``m``, both forms): the optimum where the mean stays and no
   slack is used, only the scale shrinks, found by projected Newton steps on the ``J`` multipliers of the
   squared rows (``P = (I + A^T diag(kappa) A)^{-1} P0``), rows with no margin at the mean collapsing the
   scale exactly; certified by the KKT conditions of the full program (the mean's and the slack's
   multipliers within their bounds). Covers the programs of robots with limit rows near obstacles: a CBF
   row off the axes binding with a limit or with another obstacle's row.
5. **Collapsed row** (:mod:`.native_collapse`, gaussian form, ``m = 2``, solves without gradient only):
   the optimum with the scale collapsed along one row (``P^T a = 0``, the mean moved to that row's
   boundary, the row's slack allowed), the other rows binding as they may: a program in the mean and one
   norm, solved exactly by enumerating the vertices of the rows' lines (affine in the norm) and the
   minimisers along them; certified by the KKT conditions of the full program
   (:func:`.native_collapse.kkt_certificate`). Covers a relative-degree-two robot's CBF row violated at
   the nominal while a limit or another obstacle's row binds. With gradients these programs go on to:
6. **Interior point** (:mod:`.native_ipm`): the rest (two or more active non-parallel rows), by a batched
   primal-dual interior-point method on the conic form, then Newton steps on its optimality conditions
   (:func:`.native_ipm.polish`: from ~1e-8 to ~1e-15). Rows that provably cannot bind are screened out
   first (:func:`screen_rows`), so it runs on fewer rows.

Derivatives: closed-form instances are differentiated by autograd through the closed-form expressions
of the selected structure; interior-point instances by implicit differentiation at the solution (one
Newton step of the KKT system whose value is zero and whose derivative is the implicit-function
derivative). When ``A`` requires grad, parallel-row instances with two or more rows in their structure
go to the next stages (the rank-one derivative misses changes of ``A`` that break the parallelism; see
:mod:`.native_rank_one`). Where the active set changes, the solution is continuous but not
differentiable; the closed forms then return the one-sided derivative of the branch they selected, the
interior point a smoothed generalised derivative (the central-path derivative at the final barrier
parameter).

Host synchronisation (``fallback``):

* ``"compact"`` (default): one host synchronisation (``found.all()``) when the first stage certifies the
  whole batch, the common case; otherwise the remaining instances are gathered by index and passed on,
  with a synchronisation per stage and the interior point's early-exit tests.
* ``"dense"``: every stage on the whole batch, the interior point with a fixed iteration budget,
  selection with ``torch.where``: no host synchronisation, at the cost of the interior point on every
  instance.
* ``"bounded"``: no host synchronisation either, and the interior point only on a fixed-size buffer:
  the first ``capacity`` instances left by the closed forms (a stable ``argsort`` of the need mask,
  no boolean indexing) are gathered, solved with a fixed iteration budget and scattered back.
  Instances beyond the capacity are reported not converged (status INACCURATE) and get the
  better of the closed-form candidates, made feasible with slack (finite, feasible, not optimal).
  Fixed shapes and no data-dependent Python branches: ``torch.compile(fullgraph=True)`` takes it
  whole. ``capacity=0`` leaves the interior point out altogether (closed forms only: the smallest graph,
  exact wherever they certify every instance, e.g. the unicycle's parallel rows).
"""

from __future__ import annotations

import torch
from torch import nn

from .native_axis import AxisAligned
from .native_closed_form import SingleRow
from .native_collapse import CollapsedRow
from .native_common import Prior, detach_where, feasible_completion, pick
from .native_ipm import InteriorPoint, screen_rows
from .native_rank_one import MoreParallelRows, ParallelRows, solve_rank_one
from .native_scale import ScaleOnly

__all__ = ["NativeSafeDistribution", "FALLBACKS", "A_GRADS", "screen_rows", "feasible_completion"]

FALLBACKS = ("compact", "dense", "bounded")
A_GRADS = ("exact", "parallel")


def _positive_int(name: str, value) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value!r}")
    return value


class NativeSafeDistribution(nn.Module):
    """Exact, batched, differentiable native solver (module docstring), ``norm="fro"`` only.

    Args:
        m: control dimension.
        J: number of constraint rows per problem.
        form: ``"gaussian"`` or ``"paper"``.
        norm: must be ``"fro"``.
        slack_penalty: rho > 0.
        fallback: ``"compact"`` (default), ``"dense"`` or ``"bounded"`` (module docstring).
        max_iter: interior-point iteration budget (default 40; the fallback always runs in float64).
        capacity: ``fallback="bounded"``: instances the interior point takes per call (default 32; 0: no
            interior point, closed forms only).
        max_rows: rows entering the parallel-row closed form (default 4; see :mod:`.native_rank_one`).
        screen: drop the rows that cannot bind (:func:`screen_rows`) before the interior point
            (``fallback="compact"`` only; the other modes keep fixed shapes). Never changes the solution.
        a_grad: when ``A`` requires grad, how parallel-row instances with two or more rows in their
            structure are differentiated: ``"exact"`` (default) by the interior point's implicit
            derivative (exact for every change of ``A``; where it does not exist, a degenerate point, the
            rank-one derivative is kept), ``"parallel"`` by the rank-one derivative, exact for changes of
            ``A`` that keep the rows parallel (the unicycle's rows ``[L_g h_j, 0]`` stay so whatever the
            state: its controllers lose nothing with it, and skip the interior point).

    Example:
        >>> solver = NativeSafeDistribution(2, 1, form="gaussian", slack_penalty=1e4)
        >>> A = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64)
        >>> mean, scale, slack, ok = solver(A, torch.tensor([[1.0]]).double(), torch.zeros(1, 2).double(),
        ...                                 torch.eye(2).double()[None], torch.tensor([2.0]).double())
        >>> round(float(mean[0, 0]), 6), bool(ok[0])
        (1.0, True)
    """

    def __init__(
        self,
        m: int,
        J: int,
        *,
        form: str,
        norm: str = "fro",
        slack_penalty: float = 1e4,
        fallback: str = "compact",
        max_iter: int | None = None,
        capacity: int = 32,
        max_rows: int = 4,
        screen: bool = True,
        a_grad: str = "exact",
    ) -> None:
        super().__init__()
        if form not in ("gaussian", "paper"):
            raise ValueError(f"form: must be one of {{'gaussian', 'paper'}}, got {form!r}")
        if norm != "fro":
            raise ValueError(f"norm: the native backend supports norm='fro' only, got {norm!r}")
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback: must be one of {set(FALLBACKS)}, got {fallback!r}")
        if max_iter is not None and (not isinstance(max_iter, int) or max_iter < 1):
            raise ValueError(f"max_iter: expected a positive int or None, got {max_iter!r}")
        if not isinstance(screen, bool):
            raise ValueError(f"screen: expected a bool, got {screen!r}")
        if a_grad not in A_GRADS:
            raise ValueError(f"a_grad: must be one of {set(A_GRADS)}, got {a_grad!r}")
        self.a_grad = a_grad
        self.m, self.J, self.form, self.norm = _positive_int("m", m), _positive_int("J", J), form, norm
        self.slack_penalty = float(slack_penalty)
        self.fallback = fallback
        self.max_iter = max_iter
        if not isinstance(capacity, int) or isinstance(capacity, bool) or capacity < 0:
            raise ValueError(f"capacity: expected an int >= 0, got {capacity!r}")
        self.capacity = capacity
        self.max_rows = _positive_int("max_rows", max_rows)
        self.screen = screen

    def extra_repr(self) -> str:
        extra = f", capacity={self.capacity}" if self.fallback == "bounded" else ""
        return f"m={self.m}, J={self.J}, form={self.form!r}, slack_penalty={self.slack_penalty:g}, fallback={self.fallback!r}{extra}"

    def forward(
        self, A: torch.Tensor, b: torch.Tensor, mu0: torch.Tensor, P0: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Solve a validated batch.

        Args:
            A: ``(B, J, m)`` rows.
            b: ``(B, J)``.
            mu0: ``(B, m)``.
            P0: ``(B, m, m)``.
            c: ``(B,)``, positive.

        Returns:
            ``mean (B, m)``, ``scale (B, m, m)``, ``slack (B, J)`` (differentiable with respect to all
            five inputs, dtype and device of ``A``) and ``converged (B,)`` bool.
        """
        if self.fallback != "compact":
            return self._fixed(A, b, mu0, P0, c, bounded=self.fallback == "bounded")
        if torch.is_grad_enabled() and any(t.requires_grad for t in (A, b, mu0, P0, c)):
            return self._compact(A, b, mu0, P0, c)
        # no derivative wanted: solve in inference mode (no autograd bookkeeping per operation, ~10% of
        # the closed forms' time, which is set by the number of operations), returning ordinary tensors
        with torch.inference_mode():
            out = self._compact(A, b, mu0, P0, c)
        return tuple(t.clone() for t in out)

    # ------------------------------------------------------------------------------------ stages
    STAGES = ("rank-one", "rank-one, more rows", "single row", "axis-aligned", "scale only", "collapsed row", "interior point")
    _RANK_ONE, _MORE, _SINGLE, _AXIS, _SCALE, _COLLAPSE, _IPM = (ParallelRows(), MoreParallelRows(), SingleRow(), AxisAligned(),
                                                                ScaleOnly(), CollapsedRow(), InteriorPoint())  # fmt: skip

    def _grad_mode(self, A, b, mu0, P0, c) -> dict:
        grad = torch.is_grad_enabled()
        return dict(grad_A=grad and A.requires_grad, track=grad and any(t.requires_grad for t in (A, b, mu0, P0, c)))

    @torch.no_grad()
    def stage_of(self, A, b, mu0, P0, c) -> torch.Tensor:
        """``(B,)`` int64: the stage that certifies each instance in ``fallback="compact"`` (an index into
        :attr:`STAGES`; the further rank-one passes run only when ``J > max_rows``), as a solve without
        gradient routes it (with gradients wanted, the collapsed-row stage's programs go to the interior
        point). For reports and tests."""
        data = (A, b, mu0, P0, c)
        mode = self._grad_mode(*data)
        stage = torch.full((A.shape[0],), len(self.STAGES) - 1, dtype=torch.long, device=A.device)
        r = self._RANK_ONE.solve(self, data, Prior(), fixed=False)
        found = r.served
        stage[found] = 0
        rest = (~found).nonzero().squeeze(-1)
        if rest.numel() and self._MORE.applies(self, **mode):
            more = self._MORE.solve(self, tuple(t[rest] for t in data), Prior(r, rest), fixed=False)
            if more is not None:
                stage[rest[more.served]] = 1
                rest = rest[~more.served]
        if rest.numel():
            opt = self._SINGLE.solve(self, tuple(t[rest] for t in data), Prior(), fixed=False).found
            stage[rest[opt]] = 2
            rest = rest[~opt]
        if rest.numel() and self._AXIS.applies(self, **mode):
            ax = self._AXIS.solve(self, tuple(t[rest] for t in data), Prior(), fixed=False).found
            stage[rest[ax]] = 3
            rest = rest[~ax]
        if rest.numel():
            sc = self._SCALE.solve(self, tuple(t[rest] for t in data), Prior(), fixed=False).found
            stage[rest[sc]] = 4
            rest = rest[~sc]
        if rest.numel() and self._COLLAPSE.applies(self, **mode):
            stage[rest[self._COLLAPSE.solve(self, tuple(t[rest] for t in data), Prior(), fixed=False).found]] = 5
        return stage

    def _use_axis(self, A) -> bool:
        """The axis-aligned stage applies (see :class:`~.native_axis.AxisAligned`)."""
        return self._AXIS.applies(self, grad_A=torch.is_grad_enabled() and A.requires_grad, track=False)

    def _use_collapse(self, A, b, mu0, P0, c) -> bool:
        """The collapsed-row stage applies (see :class:`~.native_collapse.CollapsedRow`)."""
        return self._COLLAPSE.applies(self, **self._grad_mode(A, b, mu0, P0, c))

    def _compact(self, A, b, mu0, P0, c):
        data = (A, b, mu0, P0, c)
        r = self._RANK_ONE.solve(self, data, Prior(), fixed=False)
        found = r.served
        if bool(found.all()):  # the one host synchronisation of "compact" when the first stage suffices
            return r.mean, r.scale, r.slack, found
        converged = torch.ones_like(found)
        mean, scale, slack = r.mean, r.scale, r.slack
        rest = (~found).nonzero().squeeze(-1)
        sub = tuple(t.index_select(0, rest) for t in data)
        if self.J > self.max_rows:  # further rank-one passes
            more = self._MORE.solve(self, sub, Prior(r, rest), fixed=False)
            if more is not None:
                mean, scale, slack = (t.index_put((rest,), v) for t, v in zip((mean, scale, slack), more[:3]))
                if bool(more.served.all()):
                    return mean, scale, slack, converged
                keep = ~more.served
                rest, sub = rest[keep], tuple(t[keep] for t in sub)
        # the closed-form stages, then the scale-only stage: each writes its points (certified or feasible)
        # and passes the instances it does not certify on; the interior point's screening bound is the
        # last closed-form point (the scale-only stage's uncertified point is the no-change point)
        need, pm, pP = rest, None, None
        stages = [(self._SINGLE, True)] + ([(self._AXIS, True)] if self._use_axis(A) else []) + [(self._SCALE, False)]
        stages += [(self._COLLAPSE, False)] if self._use_collapse(A, b, mu0, P0, c) else []
        for stage, bound in stages:
            out = stage.solve(self, sub, Prior(), fixed=False)
            mean, scale, slack = (t.index_put((need,), v) for t, v in zip((mean, scale, slack), out[:3]))
            if bool(out.found.all()):
                return mean, scale, slack, converged
            keep = ~out.found
            need, sub = need[keep], tuple(t[keep] for t in sub)
            pm, pP = (out[0][keep], out[1][keep]) if bound else (pm[keep], pP[keep])
        ip = self._IPM.solve(self, sub, Prior(bound=(pm, pP)), fixed=False)
        # rank-one optima sent here for their derivative w.r.t. A (a_grad="exact"): where the implicit
        # derivative does not exist (a degenerate point), keep the rank-one point and its derivative
        rk = ((r.found & ~found).index_select(0, need) & ~ip.grad_ok)
        mi, Pi, si = pick(rk, tuple(t.index_select(0, need) for t in (r.mean, r.scale, r.slack)), ip[:3])
        mean, scale, slack = (t.index_put((need,), v) for t, v in zip((mean, scale, slack), (mi, Pi, si)))
        return mean, scale, slack, converged.index_put((need,), ip.found | rk)

    def _fixed(self, A, b, mu0, P0, c, *, bounded: bool):
        """``"dense"`` and ``"bounded"``: fixed shapes, no host synchronisation."""
        data = (A, b, mu0, P0, c)
        B = A.shape[0]
        second = self.J > self.max_rows
        r = self._RANK_ONE.solve(self, data, Prior(), fixed=True)
        found = r.served
        routed = r.found & ~found  # rank-one optima that want the implicit derivative (a_grad="exact")
        mean, scale, slack, cost = r.mean, r.scale, r.slack, r.cost
        if second and not bounded:
            r2 = solve_rank_one(self, data, rows=min(self.J, 2 * self.max_rows), prefer=r.slack > 0, with_cost=True)
            found2 = r2.served
            mean, scale, slack, cost = pick(found2 & ~found, (r2.mean, r2.scale, r2.slack, r2.cost), (mean, scale, slack, cost))
            found = found | found2
        # where nothing is certified: the better closed-form point, made feasible by slack
        sg = self._SINGLE.solve(self, data, Prior(), fixed=True)
        with torch.no_grad():
            use_single = ~found & (sg.found | (sg.cost < cost))
            cost = torch.where(use_single, sg.cost, cost)
        mean, scale, slack = pick(use_single, sg[:3], (mean, scale, slack))
        closed = found | sg.found
        if self._use_axis(A):
            ax = self._AXIS.solve(self, data, Prior(), fixed=True)  # fixed shapes: no host synchronisation
            with torch.no_grad():
                use_axis = ~closed & (ax.found | (ax.cost < cost))
                cost = torch.where(use_axis, ax.cost, cost)
            mean, scale, slack = pick(use_axis, ax[:3], (mean, scale, slack))
            closed = closed | ax.found
        need = ~closed
        if not bounded:
            # the scale-only stage (fixed iterations) and the interior point on every instance; the data
            # of the instances they do not serve are detached, so that a degenerate one (say, a zero row
            # with b = 0) cannot send a non-finite derivative through the unselected branch
            sub = tuple(detach_where(~need, t) for t in data)
            sc = self._SCALE.solve(self, sub, Prior(), fixed=True)
            ip = self._IPM.solve(self, sub, Prior(), fixed=True)
            rk = routed & ~ip.grad_ok  # no implicit derivative there: keep the rank-one point (see _compact)
            mi, Pi, si = pick(rk, (r.mean, r.scale, r.slack), ip[:3])
            conv = ip.found
            if self._use_collapse(A, b, mu0, P0, c):
                co = self._COLLAPSE.solve(self, sub, Prior(), fixed=True)
                mi, Pi, si = pick(co.found, co[:3], (mi, Pi, si))
                conv = conv | co.found
            mi, Pi, si = pick(sc.found, sc[:3], (mi, Pi, si))
            mean, scale, slack = pick(need, (mi, Pi, si), (mean, scale, slack))
            return mean, scale, slack, closed | (need & (sc.found | conv | rk))
        F = min(self.capacity, B)
        if F == 0:  # closed forms only: the instances they leave keep the feasible closed-form point
            return mean, scale, slack, closed
        # the first F instances that need more, in order, without a host synchronisation
        idx = torch.argsort(need.to(torch.int8), descending=True, stable=True)[:F]  # (F,)
        valid = need.index_select(0, idx)  # (F,) the slot holds an instance that needs it
        sub = tuple(detach_where(~valid, t.index_select(0, idx)) for t in data)
        cur = [t.index_select(0, idx) for t in (mean, scale, slack)]
        done = torch.zeros_like(valid)
        if second:  # the second rank-one pass, on the buffer
            r2 = self._MORE.solve(self, sub, Prior(r, idx), fixed=True)
            cur = pick(r2.served, r2[:3], cur)
            done = r2.served
        sc = self._SCALE.solve(self, sub, Prior(), fixed=True)  # the scale-only stage on the buffer, fixed iterations
        cur = pick(sc.found & ~done, sc[:3], cur)
        done = done | sc.found
        if self._use_collapse(A, b, mu0, P0, c):  # the collapsed-row stage on the buffer (no derivative wanted)
            co = self._COLLAPSE.solve(self, sub, Prior(), fixed=True)
            cur = pick(co.found & ~done, co[:3], cur)
            done = done | co.found
        ip = self._IPM.solve(self, sub, Prior(), fixed=True)
        rk = routed.index_select(0, idx) & ~ip.grad_ok  # no implicit derivative there: keep the rank-one point
        mi, Pi, si = pick(rk, tuple(t.index_select(0, idx) for t in (r.mean, r.scale, r.slack)), ip[:3])
        cur = pick(valid & ~done, (mi, Pi, si), cur)
        mean, scale, slack = (t.index_copy(0, idx, v) for t, v in zip((mean, scale, slack), cur))
        served = torch.zeros_like(need).index_copy(0, idx, valid & (done | ip.found | rk))
        return mean, scale, slack, closed | served

    def _ipm(self, A, b, mu0, P0, c, *, check_every: int):
        """Interior point (+ polish) on a batch, every row: ``mean, scale, slack`` (differentiable) and ``converged``."""
        return self._ipm_full(A, b, mu0, P0, c, check_every=check_every)[:4]

    def _ipm_full(self, A, b, mu0, P0, c, *, check_every: int):
        """The interior-point stage on a batch, every row (:class:`~.native_common.Candidate`)."""
        return self._IPM.solve(self, (A, b, mu0, P0, c), Prior(), fixed=check_every == 0)
