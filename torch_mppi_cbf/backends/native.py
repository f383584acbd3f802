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

from .native_axis import axis_candidates
from .native_closed_form import closed_form_candidates
from .native_collapse import collapse_candidates
from .native_common import detach_where, feasible_completion, objective, pick, pressing_order, tolerances
from .native_ipm import Cones, ConeLayout, build_problem, default_settings, implicit_step, ipm_solve, polish, strictly_feasible_start
from .native_rank_one import rank_one_candidates
from .native_scale import scale_candidates

__all__ = ["NativeSafeDistribution", "FALLBACKS", "A_GRADS", "screen_rows", "feasible_completion"]

FALLBACKS = ("compact", "dense", "bounded")
A_GRADS = ("exact", "parallel")


def _positive_int(name: str, value) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value!r}")
    return value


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
    Zero rows are not screened (they decouple; see :mod:`.native_closed_form`).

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
        self._cones: dict[int, Cones] = {}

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
    SCALE_ITERS = 12  # Newton steps of the scale-only stage, at most
    STAGES = ("rank-one", "rank-one, more rows", "single row", "axis-aligned", "scale only", "collapsed row", "interior point")

    @torch.no_grad()
    def stage_of(self, A, b, mu0, P0, c) -> torch.Tensor:
        """``(B,)`` int64: the stage that certifies each instance in ``fallback="compact"`` (an index into
        :attr:`STAGES`; the further rank-one passes run only when ``J > max_rows``), as a solve without
        gradient routes it (with gradients wanted, the collapsed-row stage's programs go to the interior
        point). For reports and tests."""
        stage = torch.full((A.shape[0],), len(self.STAGES) - 1, dtype=torch.long, device=A.device)
        r, found = self._rank_one(A, b, mu0, P0, c)
        stage[found] = 0
        rest = (~found).nonzero().squeeze(-1)
        if rest.numel():
            for pos, _, found2, left in self._rank_one_passes(tuple(t[rest] for t in (A, b, mu0, P0, c)), r.slack[rest]):
                stage[rest[pos[found2]]] = 1
                rest = rest[left]
        if rest.numel():
            opt = self._single(*(t[rest] for t in (A, b, mu0, P0, c)))[3]
            stage[rest[opt]] = 2
            rest = rest[~opt]
        if rest.numel() and self._use_axis(A):
            ax = self._axis(*(t[rest] for t in (A, b, mu0, P0, c))).found
            stage[rest[ax]] = 3
            rest = rest[~ax]
        if rest.numel():
            sc = self._scale(*(t[rest] for t in (A, b, mu0, P0, c))).found
            stage[rest[sc]] = 4
            rest = rest[~sc]
        if rest.numel() and self._use_collapse(A, b, mu0, P0, c):
            stage[rest[self._collapse(*(t[rest] for t in (A, b, mu0, P0, c))).found]] = 5
        return stage

    def _rank_one(self, A, b, mu0, P0, c, with_cost=False, prefer=None, rows=None):
        feas_tol, par_tol = tolerances(A.dtype)
        # a further pass (prefer given) takes more rows (``rows``; default twice), those an earlier point violated first
        if rows is None:
            rows = self.max_rows if prefer is None else min(self.J, 2 * self.max_rows)
        K = rows
        kw = dict(form=self.form, rho=self.slack_penalty, feas_tol=feas_tol, par_tol=par_tol, max_rows=K, with_cost=with_cost)
        # the candidates take O(K^3) memory per instance: passes with many rows run in chunks of at most
        # ~2^24 candidate entries (the instances they serve are few: those the earlier passes left)
        per = (K + 1) ** 2 * K
        chunk = max(1, 2**24 // per)
        if A.shape[0] <= chunk or prefer is None:
            r = rank_one_candidates(A, b, mu0, P0, c, prefer=prefer, **kw)
        else:
            parts = [rank_one_candidates(*(t[i : i + chunk] for t in (A, b, mu0, P0, c)), prefer=prefer[i : i + chunk], **kw)
                     for i in range(0, A.shape[0], chunk)]  # fmt: skip
            r = type(parts[0])(*(None if parts[0][k] is None else torch.cat([p[k] for p in parts]) for k in range(len(parts[0]))))
        # the rank-one derivative misses changes of A that break the parallelism of a multi-row structure
        found = r.found & ~r.multi if r.multi is not None and self.a_grad == "exact" else r.found
        return r, found

    def _rank_one_passes(self, sub, prev):
        """The further rank-one passes of ``fallback="compact"`` on the instances ``sub`` the first pass left
        (``prev (B', J)``: its points' slack): twice the rows each time up to ``J``, the rows the last point
        violated first, and only where every such row is parallel to the stage's direction (a violated row off
        it is one the stage cannot take, however many rows it keeps; the later stages serve those).

        Yields, per pass, ``pos`` (indices into the instances left before the pass), the pass's
        :class:`~.native_rank_one.RankOne` on them and its ``found`` (certified), and ``left`` (over the
        instances left before the pass: still uncertified); the caller then keeps only those."""
        K = self.max_rows
        while K < self.J:
            K = min(self.J, 2 * K)
            hope = self._parallel_violations(sub[0], prev)
            if not bool(hope.any()):
                return
            hi = hope.nonzero().squeeze(-1)
            r2, found2 = self._rank_one(*(t.index_select(0, hi) for t in sub), prefer=prev.index_select(0, hi) > 0, rows=K)
            left = torch.ones_like(hope).index_fill(0, hi[found2], False)
            yield hi, r2, found2, left
            prev = prev.index_copy(0, hi, r2.slack)[left]
            sub = tuple(t[left] for t in sub)

    @torch.no_grad()
    def _parallel_violations(self, A, violated) -> torch.Tensor:
        """``(B,)`` bool: every row with ``violated > 0`` is parallel to the row of largest norm (the
        direction of the rank-one stage), so that a rank-one pass with more rows can serve the instance."""
        par_tol = tolerances(A.dtype)[1]
        an2 = A.square().sum(-1)
        u = A.gather(1, an2.argmax(-1)[:, None, None].expand(-1, 1, A.shape[-1]))  # (B, 1, m)
        u = u / u.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(A.dtype).tiny)
        off = (A - (A * u).sum(-1, keepdim=True) * u).square().sum(-1) > par_tol**2 * an2
        return ~((violated > 0) & off).any(-1)

    def _single(self, A, b, mu0, P0, c):
        return closed_form_candidates(A, b, mu0, P0, c, form=self.form, rho=self.slack_penalty, feas_tol=tolerances(A.dtype)[0])

    def _use_axis(self, A) -> bool:
        """The axis-aligned stage applies: gaussian form, ``m = 2``, and no exact derivative in ``A`` wanted."""
        grad_A = torch.is_grad_enabled() and A.requires_grad
        return self.form == "gaussian" and self.m == 2 and not (grad_A and self.a_grad == "exact")

    def _axis(self, A, b, mu0, P0, c, adaptive: bool = True):
        feas_tol, par_tol = tolerances(A.dtype)
        return axis_candidates(A, b, mu0, P0, c, rho=self.slack_penalty, feas_tol=feas_tol, par_tol=par_tol,
                               max_rows=self.max_rows, adaptive=adaptive)

    def _use_collapse(self, A, b, mu0, P0, c) -> bool:
        """The collapsed-row stage applies: gaussian form, ``m = 2``, and no derivative wanted (it has none:
        with gradients its programs go to the interior point, whose implicit derivative is exact)."""
        track = torch.is_grad_enabled() and any(t.requires_grad for t in (A, b, mu0, P0, c))
        return self.form == "gaussian" and self.m == 2 and not track

    def _collapse(self, A, b, mu0, P0, c, adaptive: bool = True):
        feas_tol, par_tol = tolerances(A.dtype)
        return collapse_candidates(A, b, mu0, P0, c, rho=self.slack_penalty, feas_tol=feas_tol, par_tol=par_tol, adaptive=adaptive)

    def _scale(self, A, b, mu0, P0, c, check_every: int = 4):
        feas_tol, par_tol = tolerances(A.dtype)
        kw = dict(form=self.form, rho=self.slack_penalty, feas_tol=feas_tol, par_tol=par_tol, iters=self.SCALE_ITERS)
        if not check_every:
            return scale_candidates(A, b, mu0, P0, c, check_every=0, **kw)
        # compact: only the instances it can certify (every row holds at the mean; where one does not, the
        # mean must move or slack is needed), gathered by index; the others get the feasible no-change point
        with torch.no_grad():
            Amu0 = (A @ mu0.unsqueeze(-1)).squeeze(-1)
            e0 = Amu0 - b
            live = A.abs().amax(-1) > 0
            ok = ~(live & (e0 < -feas_tol * (1.0 + b.abs() + Amu0.abs()))).any(-1)
        idx = ok.nonzero().squeeze(-1)
        data = tuple(t.index_select(0, idx) for t in (A, b, mu0, P0, c))
        sc = self._scale_working_set(data, kw, check_every)
        if bool(ok.all()):
            return sc
        slack = feasible_completion(A, b, mu0, P0, c, form=self.form)
        with torch.no_grad():
            cost = (self.slack_penalty * slack.sum(-1)).index_copy(0, idx, sc.cost)
        return type(sc)(mu0.index_copy(0, idx, sc.mean), P0.index_copy(0, idx, sc.scale), slack.index_copy(0, idx, sc.slack),
                        torch.zeros_like(ok).index_copy(0, idx, sc.found), cost)  # fmt: skip

    SCALE_ROWS = 6  # rows of the scale-only stage's working set (compact mode)

    def _scale_runs(self, data, kw, check_every: int):
        # a short first run (most instances are certified within a few steps), the rest again with the full budget
        sc = scale_candidates(*data, check_every=0, **{**kw, "iters": check_every})
        if not bool(sc.found.all()):
            rest = (~sc.found).nonzero().squeeze(-1)
            sc2 = scale_candidates(*(t.index_select(0, rest) for t in data), check_every=check_every, **kw)
            sc = type(sc)(*(t.index_copy(0, rest, v) for t, v in zip(sc, sc2)))
        return sc

    def _scale_working_set(self, data, kw, check_every: int):
        """The scale-only stage on the :attr:`SCALE_ROWS` rows of least normalised margin at ``(mu0, P0)``
        (its Newton systems grow with the rows): a point certified there is optimal for all ``J`` rows when
        the dropped rows hold at it (their multipliers are 0); where one does not, again on all rows."""
        A, b, mu0, P0, c = data
        J = A.shape[1]
        if J <= self.SCALE_ROWS:
            return self._scale_runs(data, kw, check_every)
        sel = pressing_order(A, b, mu0, P0, c)[:, : self.SCALE_ROWS]
        sub = (A.gather(1, sel.unsqueeze(-1).expand(-1, -1, A.shape[-1])), b.gather(1, sel), mu0, P0, c)
        sc = self._scale_runs(sub, kw, check_every)
        slack = feasible_completion(A, b, sc.mean, sc.scale, c, form=self.form)  # every row, at the point
        with torch.no_grad():
            Amu0 = (A @ mu0.unsqueeze(-1)).squeeze(-1)
            held = (slack <= kw["feas_tol"] * (1.0 + b.abs() + Amu0.abs())).all(-1)
            again = sc.found & ~held
        found = sc.found & held
        slack = torch.where(found.unsqueeze(-1), 0.0, slack)
        with torch.no_grad():
            cost = (sc.scale - P0).flatten(1).norm(dim=-1) + self.slack_penalty * slack.sum(-1)
        out = type(sc)(sc.mean, sc.scale, slack, found, cost.to(sc.cost.dtype))
        if bool(again.any()):  # a dropped row binds: all rows for those
            ai = again.nonzero().squeeze(-1)
            full = self._scale_runs(tuple(t.index_select(0, ai) for t in data), kw, check_every)
            out = type(sc)(*(t.index_copy(0, ai, v) for t, v in zip(out, full)))
        return out

    def _compact(self, A, b, mu0, P0, c):
        r, found = self._rank_one(A, b, mu0, P0, c)
        if bool(found.all()):  # the one host synchronisation of "compact" when the first stage suffices
            return r.mean, r.scale, r.slack, found
        converged = torch.ones_like(found)
        mean, scale, slack = r.mean, r.scale, r.slack
        rest = (~found).nonzero().squeeze(-1)
        sub = tuple(t.index_select(0, rest) for t in (A, b, mu0, P0, c))
        # further rank-one passes (see _rank_one_passes)
        for pos, r2, _, left in self._rank_one_passes(sub, r.slack.index_select(0, rest)):
            mean, scale, slack = (t.index_put((rest[pos],), v) for t, v in zip((mean, scale, slack), r2[:3]))
            if not bool(left.any()):
                return mean, scale, slack, converged
            rest, sub = rest[left], tuple(t[left] for t in sub)
        # the closed-form stages, then the scale-only stage: each writes its points (certified or feasible)
        # and passes the instances it does not certify on; the interior point's screening bound is the
        # last closed-form point (the scale-only stage's uncertified point is the no-change point)
        need, pm, pP = rest, None, None
        stages = [(self._single, True)] + ([(self._axis, True)] if self._use_axis(A) else []) + [(self._scale, False)]
        stages += [(self._collapse, False)] if self._use_collapse(A, b, mu0, P0, c) else []
        for stage, bound in stages:
            out = stage(*sub)
            mean, scale, slack = (t.index_put((need,), v) for t, v in zip((mean, scale, slack), out[:3]))
            if bool(out[3].all()):
                return mean, scale, slack, converged
            keep = ~out[3]
            need, sub = need[keep], tuple(t[keep] for t in sub)
            pm, pP = (out[0][keep], out[1][keep]) if bound else (pm[keep], pP[keep])
        rows = None
        if self.screen:
            with torch.no_grad():
                ps = feasible_completion(sub[0], sub[1], pm, pP, sub[4], form=self.form)
                rows = self._ipm_rows(*sub, objective(pm, pP, ps, sub[2], sub[3], self.slack_penalty))
        mi, Pi, si, conv, gok = self._ipm_full(*sub, check_every=4, rows=rows)
        # rank-one optima sent here for their derivative w.r.t. A (a_grad="exact"): where the implicit
        # derivative does not exist (a degenerate point), keep the rank-one point and its derivative
        rk = ((r.found & ~found).index_select(0, need) & ~gok)
        mi, Pi, si = pick(rk, tuple(t.index_select(0, need) for t in (r.mean, r.scale, r.slack)), (mi, Pi, si))
        mean, scale, slack = (t.index_put((need,), v) for t, v in zip((mean, scale, slack), (mi, Pi, si)))
        return mean, scale, slack, converged.index_put((need,), conv | rk)

    def _fixed(self, A, b, mu0, P0, c, *, bounded: bool):
        """``"dense"`` and ``"bounded"``: fixed shapes, no host synchronisation."""
        B = A.shape[0]
        rho = self.slack_penalty
        second = self.J > self.max_rows
        r, found = self._rank_one(A, b, mu0, P0, c, with_cost=True)
        routed = r.found & ~found  # rank-one optima that want the implicit derivative (a_grad="exact")
        mean, scale, slack, cost = r.mean, r.scale, r.slack, r.cost
        if second and not bounded:
            r2, found2 = self._rank_one(A, b, mu0, P0, c, with_cost=True, prefer=r.slack > 0)
            mean, scale, slack, cost = pick(found2 & ~found, (r2.mean, r2.scale, r2.slack, r2.cost), (mean, scale, slack, cost))
            found = found | found2
        sm, sP, ss, opt = self._single(A, b, mu0, P0, c)
        # where nothing is certified: the better closed-form point, made feasible by slack
        ss = torch.where(opt[:, None], ss, feasible_completion(A, b, sm, sP, c, form=self.form))
        with torch.no_grad():
            cost_single = objective(sm, sP, ss, mu0, P0, rho)
            use_single = ~found & (opt | (cost_single < cost))
            cost = torch.where(use_single, cost_single, cost)
        mean, scale, slack = pick(use_single, (sm, sP, ss), (mean, scale, slack))
        closed = found | opt
        if self._use_axis(A):
            ax = self._axis(A, b, mu0, P0, c, adaptive=False)  # fixed shapes: no host synchronisation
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
            data = [detach_where(~need, t) for t in (A, b, mu0, P0, c)]
            sc = self._scale(*data, check_every=0)
            mi, Pi, si, conv, gok = self._ipm_full(*data, check_every=0)
            rk = routed & ~gok  # no implicit derivative there: keep the rank-one point (see _compact)
            mi, Pi, si = pick(rk, (r.mean, r.scale, r.slack), (mi, Pi, si))
            if self._use_collapse(A, b, mu0, P0, c):
                co = self._collapse(*data, adaptive=False)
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
        data = [detach_where(~valid, t.index_select(0, idx)) for t in (A, b, mu0, P0, c)]
        cur = [t.index_select(0, idx) for t in (mean, scale, slack)]
        done = torch.zeros_like(valid)
        if second:  # the second rank-one pass, on the buffer
            r2, found2 = self._rank_one(*data, prefer=r.slack.index_select(0, idx) > 0)
            cur = pick(found2, r2[:3], cur)
            done = found2
        sc = self._scale(*data, check_every=0)  # the scale-only stage on the buffer, fixed iterations
        cur = pick(sc.found & ~done, sc[:3], cur)
        done = done | sc.found
        if self._use_collapse(A, b, mu0, P0, c):  # the collapsed-row stage on the buffer (no derivative wanted)
            co = self._collapse(*data, adaptive=False)
            cur = pick(co.found & ~done, co[:3], cur)
            done = done | co.found
        mi, Pi, si, conv, gok = self._ipm_full(*data, check_every=0)
        rk = routed.index_select(0, idx) & ~gok  # no implicit derivative there: keep the rank-one point
        mi, Pi, si = pick(rk, tuple(t.index_select(0, idx) for t in (r.mean, r.scale, r.slack)), (mi, Pi, si))
        cur = pick(valid & ~done, (mi, Pi, si), cur)
        mean, scale, slack = (t.index_copy(0, idx, v) for t, v in zip((mean, scale, slack), cur))
        served = torch.zeros_like(need).index_copy(0, idx, valid & (done | conv | rk))
        return mean, scale, slack, closed | served

    @torch.no_grad()
    def _ipm_rows(self, A, b, mu0, P0, c, bound):
        """``(B', J')`` indices of the rows the interior point keeps (compact mode): the rows not screened
        out, most pressing first, padded with screened rows (harmless: they hold strictly)."""
        scr = screen_rows(A, b, mu0, P0, c, bound, form=self.form)
        live = A.abs().amax(-1) > 0
        keep = live & ~scr
        Jk = max(1, int(keep.sum(-1).max()))
        if Jk >= self.J:
            return None
        # order: kept rows first (by index), then the others
        order = torch.argsort((~keep).to(torch.int8), dim=-1, stable=True)
        return order[:, :Jk]

    def _cones_for(self, J: int) -> Cones:
        if J not in self._cones:
            self._cones[J] = Cones(ConeLayout(self.m, J, self.form))
        return self._cones[J]

    def _ipm(self, A, b, mu0, P0, c, *, check_every: int, rows: torch.Tensor | None = None):
        """Interior point (+ polish) on a (sub)batch: ``mean, scale, slack`` (differentiable) and ``converged``."""
        return self._ipm_full(A, b, mu0, P0, c, check_every=check_every, rows=rows)[:4]

    def _ipm_full(self, A, b, mu0, P0, c, *, check_every: int, rows: torch.Tensor | None = None):
        """:meth:`_ipm` and ``(B,)`` bool: the implicit derivative exists (True where none is needed).

        ``rows (B, J')``: solve with these rows only (the others were screened out: zero slack). Zero rows
        decouple: they enter as the void row ``0 >= -1`` and get ``s_j = max(0, b_j - a_j^T mean)`` after.
        """
        dtype = A.dtype
        Afull, bfull = A, b
        if rows is not None:
            A = A.gather(1, rows[..., None].expand(-1, -1, A.shape[-1]))
            b = b.gather(1, rows)
        Jk = A.shape[1]
        cones = self._cones_for(Jk)
        lay = cones.lay
        # The fallback runs in float64 whatever the input dtype: the NT-scaled normal equations lose
        # about half the digits near the solution, which float32 cannot spare (the closed form, the hot
        # path, stays in the input dtype). Results and gradients are cast back.
        A, b, mu0, P0, c = (t.to(torch.float64) for t in (A, b, mu0, P0, c))
        with torch.no_grad():
            zero = A.abs().amax(-1) == 0  # (B, Jk)
        bv = torch.where(zero, -1.0, b)
        settings = default_settings(torch.float64, check_every)
        if self.max_iter is not None:
            settings = type(settings)(self.max_iter, settings.feastol, settings.gaptol, settings.converged_tol, check_every)
        G, h, q = build_problem(lay, A, bv, mu0, P0, c, self.slack_penalty)
        with torch.no_grad():
            start = strictly_feasible_start(lay, A.detach(), bv.detach(), mu0.detach(), P0.detach(), c.detach(), self.slack_penalty)
            x, s, z, conv = ipm_solve(G.detach(), h.detach(), q, start, cones, settings)
            x, s, z, merit = polish(G.detach(), h.detach(), q, x, s, z, cones)
            conv = conv | (merit <= settings.converged_tol)
        grad_ok = torch.ones_like(conv)
        if torch.is_grad_enabled() and any(t.requires_grad for t in (A, bv, mu0, P0, c)):
            x, grad_ok = implicit_step(G, h, q, x, s, z, cones, return_ok=True)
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
        return mean, scale, slack, conv, grad_ok
