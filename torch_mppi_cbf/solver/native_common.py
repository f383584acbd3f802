r"""What the native solver's stages share: the stage protocol (:class:`Stage`, its one result type
:class:`Candidate`, and :class:`Prior`, what the stages before one leave it), tolerances, cached constant
tensors, the rows' order of pressure, the least slack that makes a point feasible, the objective, and
per-instance selection.

Cached constants: the native solver runs in inference mode when no derivative is wanted
(:mod:`.native`), but a cache outlives the call: a constant first built there would be an inference
tensor, which later autograd code cannot save for backward. :func:`constant_cache` builds them with
inference mode off.
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import torch

__all__ = ["Candidate", "GradientGate", "Prior", "Stage", "adjugate2", "constant_cache", "detach_where", "feasible_completion",
           "objective", "pairs", "pick", "pressing_order", "tolerances"]  # fmt: skip


def constant_cache(maxsize: int):
    """``functools.lru_cache(maxsize)`` for a builder of constant tensors, run with inference mode off."""

    def wrap(fn):
        @functools.lru_cache(maxsize=maxsize)
        @functools.wraps(fn)
        def build(*args):
            with torch.inference_mode(False):
                return fn(*args)

        return build

    return wrap


def tolerances(dtype: torch.dtype) -> tuple[float, float]:
    """``(feas_tol, par_tol)`` of the stages' certificates for data of ``dtype``: the relative tolerance of
    "the point satisfies a row" and of "two rows are parallel"."""
    return (1e-9, 1e-12) if dtype == torch.float64 else (1e-5, 1e-6)


@constant_cache(16)
def _cofactor_signs(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return torch.tensor([[1.0, -1.0], [-1.0, 1.0]], dtype=dtype, device=device)


def adjugate2(X: torch.Tensor, *, symmetric: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """``(adj X, det X)`` of ``(..., 2, 2)`` matrices (``X^{-1} = adj X / det X``), ``det X`` of shape
    ``(..., 1, 1)``, in five or six tensor operations whatever the batch: ``adj X`` is ``X`` flipped in both
    axes, transposed, times the cofactor signs (exact: no entry is computed), and ``det X = tr(adj(X) X) / 2``
    (``ad - bc`` twice over). ``symmetric``: ``X = X^T`` (the transpose left out). Picking the four entries
    and stacking them takes about twenty operations, and in eager mode on a CPU each costs a few microseconds
    whatever its size."""
    flip = X.flip((-2, -1))
    adj = (flip if symmetric else flip.mT) * _cofactor_signs(X.dtype, X.device)
    det = (adj * (X if symmetric else X.mT)).sum((-2, -1), keepdim=True) * 0.5
    return adj, det


@constant_cache(32)
def pairs(L: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(p, q)``: the pairs ``p < q`` of ``range(L)``, in lexicographic order, as two index tensors."""
    p, q = zip(*itertools.combinations(range(L), 2))
    return torch.tensor(p, device=device), torch.tensor(q, device=device)


@torch.no_grad()
def pressing_order(A: torch.Tensor, b: torch.Tensor, mu0: torch.Tensor, P0: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """``(B, J)`` the rows by normalised margin at ``(mu0, P0)``, least first: ``(a_j^T mu0 - b_j - c
    ||P0^T a_j||) / ||a_j||`` (zero rows last). The working sets of the scale-only and the collapsed-row
    stages take the first rows."""
    an = A.norm(dim=-1)
    margin = (A @ mu0.unsqueeze(-1)).squeeze(-1) - b - c[:, None] * (A @ P0).norm(dim=-1)
    press = torch.where(an > 0, margin / an.clamp_min(torch.finfo(A.dtype).tiny), torch.inf)
    return torch.argsort(press, dim=-1, stable=True)


def feasible_completion(A, b, mean, scale, c, *, form: str) -> torch.Tensor:
    r"""``(B, J)`` the least slack with which ``(mean, scale)`` is feasible,
    ``s_j = max(0, b_j + c phi(P^T a_j) - a_j^T mu)`` (its cost is then an upper bound on the optimum).

    Differentiable in all inputs (the square root is floored: zero derivative at ``P^T a_j = 0``).
    """
    tiny = torch.finfo(A.dtype).tiny
    AP = A @ scale  # (B, J, m): row j is (P^T a_j)^T
    wsq = AP.square().sum(-1)
    spread = c[:, None] * (wsq if form == "paper" else wsq.clamp_min(tiny).sqrt())
    return (b + spread - (A @ mean.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)


def objective(mean, scale, slack, mu0, P0, rho: float) -> torch.Tensor:
    """``(B,)`` the program's objective ``||mu - mu0||_1 + ||P - P0||_F + rho sum_j s_j``."""
    return (mean - mu0).abs().sum(-1) + (scale - P0).flatten(1).norm(dim=-1) + rho * slack.sum(-1)


def pick(mask: torch.Tensor, new, old):
    """Per instance ``new`` where ``mask (B,)`` else ``old`` (tuples of ``(B, ...)`` tensors)."""
    return tuple(torch.where(mask.view(-1, *([1] * (n.dim() - 1))), n, o) for n, o in zip(new, old))


def detach_where(mask: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``t`` with the instances where ``mask (B,)`` detached (no derivative flows to them)."""
    return torch.where(mask.view(-1, *([1] * (t.dim() - 1))), t.detach(), t)


class _Gate(torch.autograd.Function):
    """Identity on a tuple of ``(B, ...)`` tensors; backward passes the gradient of the instances the gate's
    mask keeps, zero elsewhere (:class:`GradientGate`)."""

    @staticmethod
    def forward(ctx, gate, *ts):
        ctx.gate = gate
        return tuple(t.view_as(t) for t in ts)  # (views: no copy; the stages never write into their inputs)

    @staticmethod
    def backward(ctx, *grads):
        keep = ctx.gate.keep
        if keep is None:  # the driver never said which instances it kept: pass everything
            return (None, *grads)
        return (None, *(None if g is None else torch.where(keep.view(-1, *([1] * (g.dim() - 1))), g, 0.0) for g in grads))


class GradientGate:
    r"""What a stage's derivative may reach: the inputs of a stage, gated so that only the instances whose
    point the driver keeps from that stage send a derivative back to the data.

    A stage computes a point for every instance it runs on; the compact driver keeps the points it serves
    and overwrites the rest. The rest then get a zero gradient from the output, but that zero still flows
    back through the stage's arithmetic, where at a point the stage does not serve a local derivative can be
    infinite (a division by a vanishing norm, the unselected branch of a ``torch.where``): ``0 * inf = nan``
    reaches ``A``, ``b``, ``P0`` and ``c`` of an instance that another stage solved exactly. The gate is the
    identity forward; its backward zeros the gradient of the instances outside :attr:`keep` (their exact
    contribution: their point was discarded), so a non-finite value can only come from the point kept.

    Usage: ``data = gate(data)`` before the stage runs, ``gate.keep = mask`` once the driver knows which of
    its points it keeps (before ``backward``). Only the tensors that require grad pass through the gate; the
    others are returned as they are (an autograd function's outputs all require grad, and the stages read
    ``requires_grad`` of their inputs to choose their derivative). The gate holds no host synchronisation.
    """

    __slots__ = ("keep",)

    def __init__(self) -> None:
        self.keep: torch.Tensor | None = None

    def __call__(self, data: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        tracked = [i for i, t in enumerate(data) if t.requires_grad]
        if not tracked:
            return tuple(data)
        out = list(data)
        for i, t in zip(tracked, _Gate.apply(self, *(data[i] for i in tracked))):
            out[i] = t
        return tuple(out)


# ------------------------------------------------------------------------------------------ stage protocol


class Candidate(NamedTuple):
    """What a stage returns for the instances it ran on: a point each and whether it is certified.

    The one result type of every stage. Every instance gets a finite point; where it is not ``found`` the
    point is a fallback, which only the fixed-shape modes keep (compact mode passes those instances on):
    there it is feasible (its slack covers the rows it violates) and ``cost`` is its objective.
    """

    mean: torch.Tensor
    """``(B, m)``."""
    scale: torch.Tensor
    """``(B, m, m)``."""
    slack: torch.Tensor
    """``(B, J)``."""
    found: torch.Tensor
    """``(B,)`` bool: the point is certified optimal (the interior point: converged)."""
    cost: torch.Tensor | None = None
    """``(B,)`` objective value of the point (detached); None where the mode does not read it."""
    grad_ok: torch.Tensor | None = None
    """``(B,)`` bool: the point's derivative is the one wanted (None: everywhere). A point ``found`` without
    it is optimal, but its derivative misses directions the caller asked for: a later stage serves it."""

    def index_copy(self, idx: torch.Tensor, other: "Candidate") -> "Candidate":
        """These instances with ``other``'s at the positions ``idx (B',)`` (``Tensor.index_copy`` per field)."""
        return Candidate(*(None if t is None else t.index_copy(0, idx, v) for t, v in zip(self, other)))

    @property
    def served(self) -> torch.Tensor:
        """``(B,)`` bool: certified, with the derivative wanted: the instances the stage serves."""
        return self.found if self.grad_ok is None else self.found & self.grad_ok


class Prior:
    """What the stages that ran before one leave for the instances it runs on, read on demand.

    Args:
        start: the first stage's candidate, on every instance of the batch.
        idx: ``(B',)`` the instances the stage runs on (None: all of them, in order).
        bound: ``(B',)`` an upper bound on each instance's optimum (the cost of a feasible point: the least over
            the points the stages before gave it, each with the least slack that makes it feasible), or None.
    """

    __slots__ = ("_start", "_idx", "bound")

    def __init__(self, start: Candidate | None = None, idx: torch.Tensor | None = None, bound=None) -> None:
        self._start, self._idx, self.bound = start, idx, bound

    def start_point(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``mean, scale, slack`` of the first stage's candidate on these instances."""
        if self._start is None:
            raise ValueError("prior: this stage reads the first stage's candidate, and none was given")
        point = self._start[:3]
        return point if self._idx is None else tuple(t.index_select(0, self._idx) for t in point)

    def violated(self) -> torch.Tensor:
        """``(B', J)`` bool: the rows the first stage's point violates (positive slack)."""
        if self._start is None:
            raise ValueError("prior: this stage reads the first stage's candidate, and none was given")
        s = self._start.slack
        return (s if self._idx is None else s.index_select(0, self._idx)) > 0


class Stage:
    """One stage of the native solver (:mod:`.native`): the programs it applies to, how it solves them in
    either mode, and what its certificate covers (each stage module's docstring states the math).

    Attributes:
        name: the stage's name, as :meth:`~.native.NativeSafeDistribution.stage_of` reports it.
        whole_batch: in the fixed-shape modes, the stage runs on every instance before the interior
            point's buffer is formed, and its uncertified points compete by cost as the fallback of the
            instances no stage certifies (cheap closed forms); otherwise it runs on the buffer (``"dense"``:
            every instance, the data of those already served detached).
    """

    name: str = ""
    whole_batch: bool = False

    def applies(self, solver, *, grad_A: bool, track: bool) -> bool:
        """Whether the stage runs for this solver and solve (a static test: no tensor is read).

        Args:
            solver: the :class:`~.native.NativeSafeDistribution` (its ``m``, ``J``, ``form`` and options).
            grad_A: a derivative with respect to ``A`` is wanted.
            track: a derivative with respect to any input is wanted.
        """
        return True

    def solve(self, solver, data: tuple[torch.Tensor, ...], prior: Prior, *, fixed: bool) -> Candidate | None:
        """The stage's candidate for every instance of ``data = (A, b, mu0, P0, c)``.

        ``fixed``: fixed shapes and no host synchronisation (``"dense"``, ``"bounded"``), and ``cost``
        filled in for the whole-batch stages; otherwise compact mode, which may gather instances by index
        and synchronise, and where a stage may return None: it certifies none of them (known on the host).
        """
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"
