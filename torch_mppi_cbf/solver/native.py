r"""Native (pure torch) batched solver of the safe-distribution program, the default backend.

Solves, for every problem of a batch (paper eq. ``convex_opt``; ``SDP for MPPI_CBF`` for the paper form),

.. math::

    \min_{\mu, P, s}\ \|\mu - \mu_0\|_1 + \|P - P_0\|_F + \rho \textstyle\sum_j s_j
    \quad\text{s.t.}\quad a_j^\top\mu - b_j + s_j \ge c\,\|P^\top a_j\| \ (\text{gaussian})
    \ \text{or}\ c\,\|P^\top a_j\|^2 \ (\text{paper}),\qquad s \ge 0,

exactly, in stages; each certifies its result (a relaxation's optimum that is feasible is optimal, or a
converged interior point), and an instance goes on to the next stage only if it is not certified. The
stages, in the order of the one table :attr:`NativeSafeDistribution.STAGES` (each a
:class:`~.native_common.Stage` with one result type, :class:`~.native_common.Candidate`):

1. **Parallel rows** (:mod:`.native_parallel_rows`): the rows parallel to the row of largest norm (all the
   unicycle's rows are) reduce the program exactly to a two-variable convex program in
   ``(u^T mu, ||P^T u||)``, solved in closed form for any number of rows, slack included (infeasible
   instances: robots inside an obstacle, contradicting rows). The controllers' unicycle batches end
   here. The first pass takes the ``max_rows`` rows of least margin; where its point violates a dropped
   row, further passes take twice the rows (those violated first) up to ``J``. Without derivatives
   (gaussian form) the instances whose binding rows lie on the control axes in a separable case (the
   unicycle's rows, the action limits of a robot away from the obstacles, no row binding) are solved before
   it by the closed form of :mod:`.native_separable` (clamps per channel, all ``J`` rows, no candidates).
2. **Axis-aligned rows** (:mod:`.native_axis_aligned`, gaussian form, ``m = 2``): the program over the rows that
   lie on a coordinate axis (action limits, the unicycle's rows), any number of them active, in closed
   form; certified where it satisfies the other rows. Covers two saturated channels at once.
3. **Single row** (:mod:`.native_single_row`): per row, the optimum of the program with that row alone
   (a greedy allocation of the margin to the scale, the mean and the slack); certified where it
   satisfies every other row. Covers the general (non-parallel) instances with at most one active row.
4. **Scale only** (:mod:`.native_scale_only`, any ``m``, both forms): the optimum where the mean stays and no
   slack is used, only the scale shrinks, found by projected Newton steps on the ``J`` multipliers of the
   squared rows (``P = (I + A^T diag(kappa) A)^{-1} P0``), rows with no margin at the mean collapsing the
   scale exactly; certified by the KKT conditions of the full program (the mean's and the slack's
   multipliers within their bounds). Covers the programs of robots with limit rows near obstacles: a CBF
   row off the axes binding with a limit or with another obstacle's row.
5. **Collapsed row** (:mod:`.native_collapsed_row`, gaussian form, ``m = 2``, with or without gradient):
   the optimum with the scale collapsed along one row (``P^T a = 0``, the mean moved to that row's
   boundary, the row's slack allowed), the other rows binding as they may: a program in the mean and one
   norm, solved exactly by enumerating the vertices of the rows' lines (affine in the norm) and the
   minimisers along them; certified by the KKT conditions of the full program
   (:func:`.native_collapsed_row.kkt_certificate`). Covers a relative-degree-two robot's CBF row violated at
   the nominal while a limit or another obstacle's row binds. With gradients these programs go on to the interior point.
6. **Two rows** (:mod:`.native_two_rows`, gaussian form, ``m = 2``, with or without gradient): two active
   rows that are not parallel, the mean moving and the scale shrinking without collapsing (a car between
   two cars' stopping-distance rows), by Newton on the two multipliers of the scale's stationarity, every
   pair of the most pressing rows and every pattern of the mean's move batched; certified by
   :func:`.native_collapsed_row.kkt_certificate` on every row.
   The table runs its first Newton run here and the rest of the procedure (the first run repeated for its end
   point, not certified again, then the continuation, restarts and further pairs) as stage 8 on what reaches
   it, after the three-row stage, which serves the programs the continuation cannot.
7. **Three rows** (:mod:`.native_three_rows`, gaussian form, ``m = 2``, with or without gradient): three
   active rows, the mean moving (an acceleration-controlled robot's CBF row with two limit rows), by Newton on
   the active set's optimality conditions in ``(log kappa, d)``, every triple of the four most pressing rows
   and every pattern; certified like the two-row points.
8. **Two rows, more**: the rest of the two-row procedure.
9. **Interior point** (:mod:`.native_interior_point`): the rest (four or more active rows, or a
   Newton run that did not converge), by a batched
   primal-dual interior-point method on the conic form, then Newton steps on its optimality conditions
   (:func:`.native_interior_point.polish`: from ~1e-8 to ~1e-15). Rows that provably cannot bind are screened out
   first (:func:`screen_rows`, compact mode: given an upper bound on the optimum, the least cost of the points the
   earlier stages gave the instance, each made feasible with the least slack), so it runs on fewer rows. It is
   the table's last stage: a faster interior
   point, a new closed form or a screening plugs in as a stage.

Derivatives: closed-form instances are differentiated by autograd through the closed-form expressions
of the selected structure; interior-point instances by implicit differentiation at the solution (one
Newton step of the KKT system whose value is zero and whose derivative is the implicit-function
derivative). When ``A`` requires grad, parallel-row instances with two or more rows in their structure
go to the next stages (the parallel-row derivative misses changes of ``A`` that break the parallelism; see
:mod:`.native_parallel_rows`). Where the active set changes, the solution is continuous but not
differentiable; the closed forms then return the one-sided derivative of the branch they selected, the
interior point a smoothed generalised derivative (the central-path derivative at the final barrier
parameter). Both drivers pass each stage's inputs through a
:class:`~.native_common.GradientGate` that lets only the instances whose point the driver keeps from that
stage send a derivative back (a discarded point's zero gradient times an infinite local derivative of the
stage's arithmetic would otherwise put a nan into the data's gradient); in ``"bounded"`` mode the
instances beyond the buffer keep a closed-form point without a derivative. Under ``torch.compile`` the
gates are left out (their masks are set after their forward, which a traced backward cannot read).

Two drivers run the table (``fallback``), over the stages that apply to the solve (a static test of
``m``, ``J``, the form and the derivatives wanted, :meth:`~.native_common.Stage.applies`); the first stage
runs on every instance, the last (the interior point) serves every instance that reaches it:

* ``"compact"`` (default): each stage on the instances the earlier stages left, gathered by index; it
  writes its points and passes the instances it does not serve on. One host synchronisation
  (``found.all()``) when the first stage certifies the whole batch, the common case; otherwise a
  synchronisation per stage and the interior point's early-exit tests. :meth:`~NativeSafeDistribution.stage_of`
  is this driver's record of the stage that served each instance.
* ``"dense"`` and ``"bounded"``, the fixed-shape driver: no host synchronisation, fixed shapes, selection
  with ``torch.where``. The whole-batch stages (:attr:`~.native_common.Stage.whole_batch`: the first
  parallel-row pass, the single-row and the axis-aligned closed forms) run on every instance; where none
  certifies one, the best of their points by cost, made feasible with slack, is kept. The other stages
  run on a buffer, each taking the instances still open where it serves them, the interior point all of
  them, with fixed iteration budgets. ``"dense"``: every stage in table order, the buffer the whole batch
  (the data of the instances already served detached, so that a degenerate one cannot send a non-finite
  derivative through an unselected branch): the interior point runs on every instance. ``"bounded"``:
  the whole-batch stages first, then the buffer of the first ``capacity`` instances they leave (a stable
  ``argsort`` of the need mask, no boolean indexing), gathered, solved and scattered back. Instances
  beyond the capacity are reported not converged (status INACCURATE) and keep the best closed-form point
  (feasible, not optimal; where it is not finite, the nominal ``(mu0, P0)`` with the slack that makes it feasible). ``torch.compile(fullgraph=True)`` takes it whole. ``capacity=0``
  leaves the buffer out altogether (closed forms only: the smallest graph, exact wherever they certify
  every instance, e.g. the unicycle's parallel rows).
"""

from __future__ import annotations

import torch
from torch import nn

from .native_axis_aligned import AxisAligned
from .native_collapsed_row import CollapsedRow
from .native_common import Candidate, GradientGate, Prior, Stage, detach_where, feasible_completion, objective, pick
from .native_interior_point import InteriorPoint, screen_rows
from .native_parallel_rows import MoreParallelRows, ParallelRows
from .native_scale_only import ScaleOnly
from .native_single_row import SingleRow
from .native_three_rows import ThreeRows
from .native_two_rows import TwoRows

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
        max_rows: rows entering the parallel-row closed form (default 4; see :mod:`.native_parallel_rows`).
        screen: drop the rows that cannot bind (:func:`screen_rows`) before the interior point
            (``fallback="compact"`` only; the other modes keep fixed shapes). Never changes the solution.
        a_grad: when ``A`` requires grad, how parallel-row instances with two or more rows in their
            structure are differentiated: ``"exact"`` (default) by the interior point's implicit
            derivative (exact for every change of ``A``; where it does not exist, a degenerate point, the
            parallel-row derivative is kept), ``"parallel"`` by the parallel-row derivative, exact for changes of
            ``A`` that keep the rows parallel (the unicycle's rows ``[L_g h_j, 0]`` stay so whatever the
            state: its controllers lose nothing with it, and skip the interior point).

    Attributes:
        STAGES: the stages in order (:class:`~.native_common.Stage`), the one table both drivers run.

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
            raise ValueError(f"form: must be one of ['gaussian', 'paper'], got {form!r}")
        if norm != "fro":
            raise ValueError(f"norm: the native backend supports norm='fro' only, got {norm!r}")
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback: must be one of {sorted(FALLBACKS)}, got {fallback!r}")
        if max_iter is not None and (not isinstance(max_iter, int) or max_iter < 1):
            raise ValueError(f"max_iter: expected a positive int or None, got {max_iter!r}")
        if not isinstance(screen, bool):
            raise ValueError(f"screen: expected a bool, got {screen!r}")
        if a_grad not in A_GRADS:
            raise ValueError(f"a_grad: must be one of {sorted(A_GRADS)}, got {a_grad!r}")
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

    STAGES: tuple[Stage, ...] = (ParallelRows(), MoreParallelRows(), AxisAligned(), SingleRow(), ScaleOnly(), CollapsedRow(),
                                 TwoRows(phase="first"), ThreeRows(), TwoRows(phase="rest"), InteriorPoint())  # fmt: skip

    @classmethod
    def stage_index(cls, name: str) -> int:
        """The position in :attr:`STAGES` of the stage called ``name`` (what :meth:`stage_of` reports)."""
        names = [stage.name for stage in cls.STAGES]
        if name not in names:
            raise ValueError(f"name: must be one of {names}, got {name!r}")
        return names.index(name)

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
        data = (A, b, mu0, P0, c)
        if A.shape[0] == 0:  # an empty batch: empty results (the stages' reshapes need at least one instance)
            return mu0.clone(), P0.clone(), b * 0.0, torch.ones(0, dtype=torch.bool, device=A.device)
        if self.fallback != "compact":
            return self._fixed(data, bounded=self.fallback == "bounded")
        if torch.is_grad_enabled() and any(t.requires_grad for t in data):
            return self._compact(data)
        # no derivative wanted: solve in inference mode (no autograd bookkeeping per operation, ~10% of
        # the closed forms' time, which is set by the number of operations), returning ordinary tensors
        # (a caller already in inference mode, the controllers' loop without gradients, takes its own)
        if torch.is_inference_mode_enabled():
            return self._compact(data)
        with torch.inference_mode():
            out = self._compact(data)
        return tuple(t.clone() for t in out)

    @torch.no_grad()
    def stage_of(self, A, b, mu0, P0, c) -> torch.Tensor:
        """``(B,)`` int64: the stage that serves each instance in ``fallback="compact"`` (an index into
        :attr:`STAGES`), as a solve without gradient routes it (with ``A`` requiring grad, the axis-aligned stage
        and the parallel-row stage's programs with two or more rows in their structure go on to later stages
        under ``a_grad="exact"``): the compact driver's record, without the interior
        point's solve (it serves every instance that reaches it). For reports and tests."""
        return self._compact((A, b, mu0, P0, c), record=True)

    def run_stage(self, name: str, A, b, mu0, P0, c, *, fixed: bool = False) -> Candidate:
        """The stage called ``name`` alone on a batch, every instance and every row (no earlier stage:
        the interior point without screening), in compact mode or, with ``fixed``, the fixed-shape one (compact mode: None where
        the stage can serve none of the batch, as the driver reads it). For tests and reports."""
        return self.STAGES[self.stage_index(name)].solve(self, (A, b, mu0, P0, c), Prior(), fixed=fixed)

    # ------------------------------------------------------------------------------------ drivers
    def _stages(self, data) -> list[tuple[int, Stage]]:
        """``(index, stage)`` of the stages that apply to this solve, in table order."""
        grad = torch.is_grad_enabled()
        grad_A, track = grad and data[0].requires_grad, grad and any(t.requires_grad for t in data)
        return [(i, stage) for i, stage in enumerate(self.STAGES) if stage.applies(self, grad_A=grad_A, track=track)]

    def _compact(self, data, *, record: bool = False):
        """``fallback="compact"``: the solution, or with ``record`` the ``(B,)`` index of the serving stage."""
        # the first stage applies to every solve, the last serves every instance that reaches it
        # with a derivative wanted, each stage's inputs pass through a gate that lets only the instances whose
        # point is kept from it send a derivative back (GradientGate: no nan from the points discarded)
        track = torch.is_grad_enabled() and any(t.requires_grad for t in data)

        def gate(g: GradientGate, d):
            return g(d) if track else d

        first = GradientGate()
        start = self.STAGES[0].solve(self, gate(first, data), Prior(), fixed=False)
        served = start.served
        stage = torch.where(served, 0, len(self.STAGES) - 1) if record else None
        if bool(served.all()):  # the one host synchronisation of "compact" when the first stage suffices
            return stage if record else (start.mean, start.scale, start.slack, served)  # (the gate: open)
        first.keep = served
        _, *middle, (_, terminal) = self._stages(data)
        point, converged = start[:3], torch.ones_like(served)
        need = (~served).nonzero().squeeze(-1)
        sub = tuple(t.index_select(0, need) for t in data)
        # the points the stages gave the instances still open, as (their indices, mean, scale): the interior
        # point's screening bound is the least cost among them (:meth:`_bound`), computed only if it runs
        points = [(None, start.mean, start.scale)]
        for i, s in middle:
            keep = GradientGate()
            cand = s.solve(self, gate(keep, sub), Prior(start, need), fixed=False)
            if cand is None:  # it served none of them
                continue
            point = tuple(t.index_put((need,), v) for t, v in zip(point, cand[:3]))
            ok = cand.served
            keep.keep = ok
            if record:
                stage[need[ok]] = i
            if bool(ok.all()):
                return stage if record else (*point, converged)
            points.append((need, cand.mean, cand.scale))
            keep = ~ok
            need, sub = need[keep], tuple(t[keep] for t in sub)
        if record:
            return stage
        last = GradientGate()
        cand = terminal.solve(self, gate(last, sub), Prior(start, need, self._bound(points, data, need)), fixed=False)
        kept = self._kept(cand, start, need)  # these keep the first stage's point
        last.keep, first.keep = ~kept, served.index_put((need,), kept)
        point = tuple(t.index_put((need,), v) for t, v in zip(point, self._keep_start(cand, start, need)))
        return (*point, converged.index_put((need,), cand.found | kept))

    def _bound(self, points, data, need) -> torch.Tensor:
        """``(B',)`` an upper bound on the optimum of the instances ``need``: the least cost among the points the
        stages gave them (``points``: ``(indices or None for all, mean, scale)``), each with the least slack that
        makes it feasible (:func:`feasible_completion`), in float64 and raised by ``1e-9`` relative (rounding never
        lets it fall below the cost of a feasible point); ``inf`` where no point is finite."""
        with torch.no_grad():
            data = tuple(t.detach().to(torch.float64) for t in data)
            best = torch.full((data[0].shape[0],), torch.inf, dtype=torch.float64, device=data[0].device)
            for idx, mean, scale in points:
                A, b, mu0, P0, c = data if idx is None else tuple(t.index_select(0, idx) for t in data)
                mean, scale = mean.detach().to(torch.float64), scale.detach().to(torch.float64)
                cost = objective(mean, scale, feasible_completion(A, b, mean, scale, c, form=self.form), mu0, P0, self.slack_penalty)
                cost = torch.where(torch.isnan(cost), torch.inf, cost * (1.0 + 1e-9))
                best = torch.fmin(best, cost) if idx is None else best.index_copy(0, idx, torch.fmin(best.index_select(0, idx), cost))
            return best.index_select(0, need)

    @staticmethod
    def _kept(cand: Candidate, start: Candidate, idx) -> torch.Tensor:
        """``(B',)`` bool: the first stage's point stays (instances ``idx``, None: all): it is optimal, sent on
        for a derivative (``a_grad="exact"``), and the last stage has none there (a degenerate point)."""
        if cand.grad_ok is None:
            return torch.zeros_like(cand.found)
        found = start.found if idx is None else start.found.index_select(0, idx)
        return found & ~cand.grad_ok

    def _keep_start(self, cand: Candidate, start: Candidate, idx):
        """The last stage's point, the first stage's where :meth:`_kept`."""
        kept = self._kept(cand, start, idx)
        point = start[:3] if idx is None else tuple(t.index_select(0, idx) for t in start[:3])
        return pick(kept, point, cand[:3])

    def _fixed(self, data, *, bounded: bool):
        """``"dense"`` and ``"bounded"``: fixed shapes, no host synchronisation."""
        (_, first), *rest = self._stages(data)
        # with a derivative wanted, every stage's inputs pass a GradientGate; ``src`` records which run's point
        # each instance holds (0: the first stage), and the gates open for those instances at the end. Not while
        # torch.compile traces: the gate's mask is set after its forward, which a traced backward cannot see
        track = torch.is_grad_enabled() and any(t.requires_grad for t in data) and not torch.compiler.is_compiling()
        gates: list[tuple[GradientGate, bool, int]] = []  # (gate, on the buffer, run)

        def run(s: Stage, d, prior: Prior, buffer: bool) -> Candidate:
            if not track:
                return s.solve(self, d, prior, fixed=True)
            gates.append((GradientGate(), buffer, len(gates)))
            return s.solve(self, gates[-1][0](d), prior, fixed=True)

        start = run(first, data, Prior(), False)
        point, cost, served = start[:3], start.cost, start.served
        src = torch.zeros_like(served, dtype=torch.int16)
        terminal = self.STAGES[-1]
        if not bounded:  # every stage in table order, on every instance
            for _, s in rest:
                if s.whole_batch:
                    point, cost, served, take = self._fallback(run(s, data, Prior(start), False), point, cost, served)
                    src = torch.where(take, len(gates) - 1, src) if track else src
                    continue
                sub = tuple(detach_where(served, t) for t in data)
                point, took, mine, kept = self._take(run(s, sub, Prior(start), False), s is terminal, start, None, point, ~served)
                src = torch.where(mine, len(gates) - 1, torch.where(kept, 0, src)) if track else src
                served = served | took
            if track:
                self._open(gates, src, None)
            return (*point, served)
        for _, s in rest:
            if s.whole_batch:
                point, cost, served, take = self._fallback(run(s, data, Prior(start), False), point, cost, served)
                src = torch.where(take, len(gates) - 1, src) if track else src
        buffered = [s for _, s in rest if not s.whole_batch]
        F = min(self.capacity, data[0].shape[0])
        if F == 0 or not buffered:  # closed forms only: the instances they leave keep the feasible closed-form point
            if track:  # (without a derivative: see below)
                self._open(gates, torch.where(served, src, -1), None)
                point = tuple(detach_where(~served, t) for t in point)
            return (*self._finite(point, data, served), served)
        # the first F instances that need more, in order, without a host synchronisation
        need = ~served
        idx = torch.argsort(need.to(torch.int8), descending=True, stable=True)[:F]  # (F,)
        valid = need.index_select(0, idx)  # (F,) the slot holds an instance that needs it
        sub = tuple(detach_where(~valid, t.index_select(0, idx)) for t in data)
        cur, open_, cur_src = tuple(t.index_select(0, idx) for t in point), valid, src.index_select(0, idx)
        for s in buffered:
            cur, took, mine, kept = self._take(run(s, sub, Prior(start, idx), True), s is terminal, start, idx, cur, open_)
            cur_src = torch.where(mine, len(gates) - 1, torch.where(kept, 0, cur_src)) if track else cur_src
            open_ = open_ & ~took
        point = tuple(t.index_copy(0, idx, v) for t, v in zip(point, cur))
        # beyond the buffer: the closed-form point, feasible but not optimal, without a derivative (that point's
        # is not the solution's, and where the closed form does not serve an instance it need not be finite)
        beyond = ~served & ~torch.zeros_like(served).index_copy(0, idx, valid)
        if track:
            self._open(gates, torch.where(beyond, -1, src.index_copy(0, idx, cur_src)), cur_src)
            point = tuple(detach_where(beyond, t) for t in point)
        return (*self._finite(point, data, ~beyond), served | torch.zeros_like(served).index_copy(0, idx, valid & ~open_))

    def _finite(self, point, data, kept: torch.Tensor):
        """``"bounded"``: the instances left to the closed forms (not ``kept``) whose point is not finite (a closed
        form that does not serve an instance need not give a finite point) get the nominal ``(mu0, P0)`` with the
        slack that makes it feasible (:func:`feasible_completion`), without a derivative, as the others left."""
        A, b, mu0, P0, c = data
        mean, scale, slack = point
        bad = ~kept & ~(torch.isfinite(mean).all(-1) & torch.isfinite(scale).flatten(1).all(-1) & torch.isfinite(slack).all(-1))
        with torch.no_grad():
            nominal = (mu0, P0, feasible_completion(A, b, mu0, P0, c, form=self.form))
        return pick(bad, tuple(t.detach() for t in nominal), point)

    @staticmethod
    def _open(gates, src: torch.Tensor, buffer_src: torch.Tensor | None) -> None:
        """Each gate of a fixed-shape solve opened for the instances (or buffer slots) whose point its run gave."""
        for gate, on_buffer, k in gates:
            gate.keep = (buffer_src if on_buffer else src) == k

    @staticmethod
    def _fallback(cand: Candidate, point, cost, served):
        """A whole-batch stage's candidate merged: taken where it serves the instance or, where nothing has
        yet, where its point costs less than the one held."""
        with torch.no_grad():
            take = ~served & (cand.found | (cand.cost < cost))
            cost = torch.where(take, cand.cost, cost)
        return pick(take, cand[:3], point), cost, served | cand.served, take

    def _take(self, cand: Candidate, terminal: bool, start: Candidate, idx, point, open_):
        """A buffer stage's candidate merged into ``point`` on the instances ``open_``: where it serves them
        (the last stage: all of them, its point or the first stage's, :meth:`_keep_start`). Returns the
        point, the ``(B',)`` instances served, those that now hold this stage's point and those that hold the
        first stage's."""
        if not terminal:
            took = open_ & cand.served
            return pick(took, cand[:3], point), took, took, torch.zeros_like(took)
        kept = open_ & self._kept(cand, start, idx)
        point = pick(open_, self._keep_start(cand, start, idx), point)
        return point, open_ & cand.found | kept, open_ & ~kept, kept
