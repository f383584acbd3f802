r"""The safe-distribution program of MPPI-CBF (paper Sec. IV-C) and its batched, differentiable layer.

For each problem in a batch of ``B``, given ``J`` linear CBF constraints ``A_j u >= b_j`` on a control
perturbation ``u ~ N(mean, scale scale^T)`` and a nominal distribution ``N(mu0, P0 P0^T)``, find the
least change to the distribution such that every constraint holds with probability ``1 - delta``:

.. math::

    \min_{\mu, P, s}\ \|\mu - \mu_0\|_1 + w\,\|P - P_0\|_F + \rho \textstyle\sum_j s_j
    \quad\text{s.t.}\quad
    \begin{cases}
      A_j\mu - b_j + s_j \ge c\,\|P^\top A_j^\top\|_2   & \text{form = "gaussian"}\\
      A_j\mu - b_j + s_j \ge c\,\|P^\top A_j^\top\|_2^2 & \text{form = "paper"}
    \end{cases}
    \qquad s_j \ge 0 .

* ``form="gaussian"`` is the exact Gaussian chance constraint ``Pr(A_j u >= b_j) >= 1 - delta``:
  ``A_j u`` is normal with mean ``A_j mu`` and standard deviation ``||P^T A_j^T||``, so the constraint
  holds with probability ``Phi((A_j mu - b_j) / ||P^T A_j^T||)`` and ``c = Phi^{-1}(1 - delta)``.
* ``form="paper"`` is the paper's constraint ``A mu - c A Sigma A^T >= b`` (eq. ``convex_opt``), written
  in eq. ``SDP for MPPI_CBF`` as the LMI ``[[I, sqrt(c) A P], [sqrt(c) P^T A^T, A mu - b]] >= 0``. It
  bounds the *variance*, not the standard deviation, so its violation probability is
  ``Phi(-c ||P^T A^T||)``: below ``delta`` when ``||P^T A^T|| > 1``, above it when the spread is small.
* ``norm="fro"`` uses the Frobenius norm; ``norm="spectral"`` the spectral norm of the paper's Lemma,
  ``min t s.t. [[t I, X], [X^T, t I]] >= 0`` (cvxpylayers backend only).
* The slack ``s`` (weighted by ``slack_penalty``, rho) makes every instance solvable: a robot inside an
  obstacle or two contradicting constraints yield the least-violating distribution, reported per row.
* ``spread_weight`` ``w >= 1`` weighs the change of the scale against the move of the mean; ``w = 1`` is
  the paper's objective. Solved exactly as the unweighted program in ``P~ = w P``: its objective is
  ``||mu - mu0||_1 + ||P~ - w P0||_F`` and its constraint ``c / w`` (``c / w^2``, paper form) times the
  norm of ``P~^T A_j^T``, so both backends solve it unchanged and the derivatives flow through the
  rescaling. **What it guarantees** (gaussian form): if some direction ``d`` has ``A_j d >= ||A_j||_2`` for
  every row ``j`` and ``w > c ||d||_1``, the optimum keeps the scale, ``P = P0``, and moves only the mean
  (for any feasible ``(mu, P)`` with ``D = ||P - P0||_F``, ``(mu + c D d, P0)`` is feasible and costs
  ``c D ||d||_1 < w D`` more in the mean and ``w D`` less in the scale). One row: ``d = a / ||a||_inf``
  gives ``w > c ||a||_2 / ||a||_inf``, at most ``c sqrt(m)``, so ``w > c sqrt(m)`` keeps every one-row
  program's spread whatever the row. Where no such ``d`` is cheap enough (rows pressing from opposite
  sides), the scale may still shrink, at ``w`` times the paper's price.

Backends (chosen by name): ``"native"`` (pure torch, batched, exact; default) and ``"cvxpylayers"``
(the cvxpy problem through a :class:`cvxpylayers.torch.CvxpyLayer`). Both are differentiable with respect
to ``A``, ``b``, ``mu0``, ``P0`` and ``c``.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

__all__ = [
    "FORMS",
    "NORMS",
    "BACKENDS",
    "DEFAULT_BACKEND",
    "Status",
    "SafeDistribution",
    "SafeDistributionLayer",
    "solve_safe_distribution",
    "chance_constant",
]

FORMS = ("gaussian", "paper")
NORMS = ("fro", "spectral")
BACKENDS = ("native", "cvxpylayers")
DEFAULT_BACKEND = "native"


class Status(enum.IntEnum):
    """Per-problem solver status."""

    SOLVED = 0
    """All constraints hold without slack."""
    INFEASIBLE = 1
    """Solved, but some slack is positive: the least-violating distribution is returned."""
    INACCURATE = 2
    """The solver did not reach its tolerance; outputs are finite but may be inaccurate."""


@dataclass(frozen=True)
class SafeDistribution:
    """The solution of a batch of safe-distribution programs.

    Attributes:
        mean: ``(B, m)`` safe mean ``mu``.
        scale: ``(B, m, m)`` safe scale ``P``; the covariance is ``scale @ scale.mT``.
        slack: ``(B, J)`` constraint slack ``s >= 0`` (zero where the constraint holds unaided).
        feasible: ``(B,)`` bool, all slacks are (numerically) zero.
        status: ``(B,)`` int64 :class:`Status` per problem.
    """

    mean: torch.Tensor
    scale: torch.Tensor
    slack: torch.Tensor
    feasible: torch.Tensor
    status: torch.Tensor

    def sample(self, num: int | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw ``mean + scale @ eps`` with ``eps ~ N(0, I)``: ``(B, m)`` or ``(num, B, m)``."""
        shape = self.mean.shape if num is None else (num, *self.mean.shape)
        eps = torch.randn(shape, generator=generator, dtype=self.mean.dtype, device=self.mean.device)
        return self.mean + (self.scale @ eps.unsqueeze(-1)).squeeze(-1)


def chance_constant(delta: float) -> float:
    """``c = Phi^{-1}(1 - delta)``, the standard-normal quantile of the trust region probability."""
    if not (isinstance(delta, (int, float)) and 0.0 < float(delta) < 0.5):
        raise ValueError(f"delta: expected a float in (0, 0.5), got {delta!r}")
    return math.sqrt(2.0) * float(torch.special.erfinv(torch.tensor(1.0 - 2.0 * float(delta), dtype=torch.float64)))


def feasibility_tolerance(dtype: torch.dtype) -> float:
    """Slack below ``tol * (1 + |b_j|)`` counts as zero."""
    return 1e-6 if dtype == torch.float64 else 1e-3


# A backend solves the validated, fully batched problem:
#   fn(A (B,J,m), b (B,J), mu0 (B,m), P0 (B,m,m), c (B,), *, form, norm, slack_penalty)
#   -> (mean (B,m), scale (B,m,m), slack (B,J), converged (B,) bool)
BackendFn = Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name}: must be one of {sorted(choices)}, got {value!r}")


def _make_backend(backend: str, m: int, J: int, form: str, norm: str, slack_penalty: float) -> nn.Module:
    if backend == "native":
        from .native import NativeSafeDistribution

        return NativeSafeDistribution(m, J, form=form, norm=norm, slack_penalty=slack_penalty)
    from .cvxpylayers_backend import CvxpyLayersSafeDistribution

    return CvxpyLayersSafeDistribution(m, J, form=form, norm=norm, slack_penalty=slack_penalty)


def _shape(t: torch.Tensor) -> str:
    return str(tuple(t.shape))


class SafeDistributionLayer(nn.Module):
    """Batched, differentiable solver of the safe-distribution program (module docstring).

    Built once per ``(m, J, form, norm, slack_penalty, backend)``: the cvxpy problem is canonicalised
    once, the native solver precomputes its constant index tensors once.

    Args:
        m: control dimension.
        J: number of constraints per problem.
        form: ``"gaussian"`` (exact chance constraint) or ``"paper"`` (the paper's variance form).
        norm: ``"fro"`` or ``"spectral"`` for ``||P - P0||``.
        slack_penalty: rho, the weight of the slack in the objective.
        backend: ``"native"`` or ``"cvxpylayers"``.

    Example:
        >>> layer = SafeDistributionLayer(2, 1)
        >>> sol = layer(torch.tensor([[[1.0, 0.0]]]), torch.tensor([[1.0]]))
        >>> sol.feasible
        tensor([True])
    """

    def __init__(
        self,
        m: int,
        J: int,
        *,
        form: str = "gaussian",
        norm: str = "fro",
        slack_penalty: float = 1e4,
        backend: str = DEFAULT_BACKEND,
    ) -> None:
        super().__init__()
        if not isinstance(m, int) or m < 1:
            raise ValueError(f"m: expected a positive int, got {m!r}")
        if not isinstance(J, int) or J < 1:
            raise ValueError(f"J: expected a positive int, got {J!r}")
        _check_choice("form", form, FORMS)
        _check_choice("norm", norm, NORMS)
        _check_choice("backend", backend, BACKENDS)
        if not (isinstance(slack_penalty, (int, float)) and not isinstance(slack_penalty, bool) and math.isfinite(slack_penalty) and slack_penalty > 0):
            raise ValueError(f"slack_penalty: expected a finite float > 0, got {slack_penalty!r}")
        if backend == "native" and norm != "fro":
            raise ValueError(f"norm: backend='native' supports norm='fro' only, got {norm!r}; use backend='cvxpylayers'")
        self.m, self.J, self.form, self.norm, self.backend = m, J, form, norm, backend
        self.slack_penalty = float(slack_penalty)
        self.solver = _make_backend(backend, m, J, form, norm, self.slack_penalty)

    def extra_repr(self) -> str:
        return f"m={self.m}, J={self.J}, form={self.form!r}, norm={self.norm!r}, backend={self.backend!r}"

    def forward(
        self,
        A: torch.Tensor,
        b: torch.Tensor,
        mu0: torch.Tensor | None = None,
        P0: torch.Tensor | None = None,
        c: torch.Tensor | float | None = None,
        *,
        delta: float = 0.002,
        validate: bool = True,
        spread_weight: torch.Tensor | float | None = None,
    ) -> SafeDistribution:
        """Solve the batch.

        Args:
            A: ``(B, J, m)`` constraint rows.
            b: ``(B, J)`` right-hand sides.
            mu0: nominal mean ``(m,)`` or ``(B, m)``; default zeros.
            P0: nominal scale ``(m, m)`` or ``(B, m, m)``; default identity.
            c: trust-region constant, a float or a tensor ``()`` or ``(B,)`` (differentiable);
                default ``Phi^{-1}(1 - delta)``.
            delta: violation probability used when ``c`` is None, in ``(0, 0.5)``.
            validate: check shapes and finiteness (one host synchronisation); internal callers whose
                inputs are finite by construction pass False.
            spread_weight: ``w >= 1`` of the scale term, a float or a tensor ``()`` or ``(B,)``
                (differentiable); ``None``: 1, the paper's objective (module docstring).

        Returns:
            :class:`SafeDistribution` in the dtype and on the device of ``A``.

        Raises:
            ValueError: wrong shapes, non-finite values, ``delta`` outside (0, 0.5), ``c <= 0``.
        """
        A, b, mu0, P0, c = self._prepare(A, b, mu0, P0, c, delta, validate)
        w = None
        if spread_weight is not None:
            w = _as_tensor("spread_weight", spread_weight, A.dtype, A.device)
            if w.shape not in ((), (A.shape[0],)):
                raise ValueError(f"spread_weight: expected a scalar or shape ({A.shape[0]},), got {_shape(w)}")
            if not bool((torch.isfinite(w) & (w >= 1.0)).all()):
                raise ValueError(f"spread_weight: expected finite values >= 1, got {w.detach().flatten()[:4].tolist()}")
            w = w.expand(A.shape[0])
        mean, scale, slack, converged = self.solve_prepared(A, b, mu0, P0, c, w)
        feasible, status = self.status(slack, b, converged)
        return SafeDistribution(mean, scale, slack, feasible, status)

    def solve_prepared(
        self,
        A: torch.Tensor,
        b: torch.Tensor,
        mu0: torch.Tensor,
        P0: torch.Tensor,
        c: torch.Tensor,
        spread_weight: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The fast path, for callers that have already validated and broadcast their inputs.

        The controllers, the tuning rollout and compiled rollouts call this once per horizon step: no
        checks, no host synchronisation added by the layer (the backend's own behaviour aside, see
        :class:`~torch_mppi_cbf.solver.native.NativeSafeDistribution`'s ``fallback``), and no status,
        which the caller computes once for the whole horizon with :meth:`status`.

        Args:
            A: ``(B, J, m)`` rows; every entry finite.
            b: ``(B, J)``.
            mu0: ``(B, m)``.
            P0: ``(B, m, m)``.
            c: ``(B,)``, positive.
            spread_weight: ``(B,)`` weights ``w >= 1`` of the scale term, or ``None`` (``w = 1``).
            (one dtype and device for all)

        Returns:
            ``mean (B, m)``, ``scale (B, m, m)``, ``slack (B, J) >= 0`` and ``converged (B,)`` bool.
        """
        if spread_weight is None:
            mean, scale, slack, converged = self.solver(A, b, mu0, P0, c)
            return mean, scale, slack.clamp_min(0.0), converged
        # the weighted program is the unweighted one in P~ = w P (module docstring)
        w = spread_weight
        c_w = c / w if self.form == "gaussian" else c / (w * w)
        mean, scale, slack, converged = self.solver(A, b, mu0, w[:, None, None] * P0, c_w)
        return mean, scale / w[:, None, None], slack.clamp_min(0.0), converged

    @staticmethod
    def status(
        slack: torch.Tensor, b: torch.Tensor, converged: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``feasible (...)`` and int64 :class:`Status` ``(...)`` from ``slack (..., J)``, ``b (..., J)``
        and ``converged (...)``: slack below ``tol * (1 + |b_j|)`` (:func:`feasibility_tolerance`) counts
        as zero. Synchronisation-free (tensor ops only)."""
        tol = feasibility_tolerance(slack.dtype)
        # no slack beyond the tolerance: the excess summed over the rows is zero (NaN is not; a float sum over
        # the rows costs a third of a boolean comparison and reduction on a CPU, on every horizon step)
        excess = slack.detach() - tol * (1.0 + b.detach().abs())
        feasible = excess.clamp_min(0.0).sum(-1) == 0.0
        status = torch.where(
            converged,
            torch.where(feasible, Status.SOLVED.value, Status.INFEASIBLE.value),
            Status.INACCURATE.value,
        ).to(torch.int64)
        return feasible, status

    def _prepare(self, A, b, mu0, P0, c, delta, validate):
        if not isinstance(A, torch.Tensor) or not A.is_floating_point():
            got = f"dtype {A.dtype}" if isinstance(A, torch.Tensor) else type(A).__name__
            raise ValueError(f"A: expected a floating-point torch.Tensor of shape (B, {self.J}, {self.m}), got {got}")
        dtype, device = A.dtype, A.device
        if A.dim() != 3 or A.shape[1:] != (self.J, self.m):
            raise ValueError(f"A: expected shape (B, {self.J}, {self.m}), got {_shape(A)}")
        B = A.shape[0]
        b = _as_tensor("b", b, dtype, device)
        if b.shape != (B, self.J):
            raise ValueError(f"b: expected shape ({B}, {self.J}), got {_shape(b)}")
        if mu0 is None:
            mu0 = torch.zeros(self.m, dtype=dtype, device=device)
        mu0 = _as_tensor("mu0", mu0, dtype, device)
        if mu0.shape not in ((self.m,), (B, self.m)):
            raise ValueError(f"mu0: expected shape ({self.m},) or ({B}, {self.m}), got {_shape(mu0)}")
        if P0 is None:
            P0 = torch.eye(self.m, dtype=dtype, device=device)
        P0 = _as_tensor("P0", P0, dtype, device)
        if P0.shape not in ((self.m, self.m), (B, self.m, self.m)):
            raise ValueError(f"P0: expected shape ({self.m}, {self.m}) or ({B}, {self.m}, {self.m}), got {_shape(P0)}")
        if c is None or validate:
            c_default = chance_constant(delta)  # validates delta even when c is given
        if c is None:
            c = c_default
        elif validate and not isinstance(c, torch.Tensor):
            if not (isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) and c > 0):
                raise ValueError(f"c: expected a finite float > 0, got {c!r}")
        c = _as_tensor("c", c, dtype, device)
        if c.shape not in ((), (B,)):
            raise ValueError(f"c: expected a scalar or shape ({B},), got {_shape(c)}")
        if validate:
            for name, t in (("A", A), ("b", b), ("mu0", mu0), ("P0", P0), ("c", c)):
                if not bool(torch.isfinite(t).all()):
                    raise ValueError(f"{name}: expected finite values, got NaN or inf")
            if not bool((c > 0).all()):
                raise ValueError(f"c: expected c > 0, got min {float(c.min())}")
        mu0 = mu0.expand(B, self.m)
        P0 = P0.expand(B, self.m, self.m)
        c = c.expand(B)
        return A, b, mu0, P0, c


def _as_tensor(name: str, x, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        if not (x.is_floating_point() or x.dtype in (torch.int32, torch.int64)):
            raise ValueError(f"{name}: expected a real tensor, got dtype {x.dtype}")
        return x.to(dtype=dtype, device=device)
    try:
        return torch.as_tensor(x, dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{name}: expected a tensor or a number, got {type(x).__name__}") from err


_LAYER_CACHE: dict[tuple, SafeDistributionLayer] = {}


def solve_safe_distribution(
    A: torch.Tensor,
    b: torch.Tensor,
    mu0: torch.Tensor | None = None,
    P0: torch.Tensor | None = None,
    *,
    c: torch.Tensor | float | None = None,
    delta: float = 0.002,
    form: str = "gaussian",
    norm: str = "fro",
    slack_penalty: float = 1e4,
    backend: str = DEFAULT_BACKEND,
    spread_weight: torch.Tensor | float | None = None,
) -> SafeDistribution:
    """Solve a batch of safe-distribution programs (see the module docstring for the math).

    Layers are cached per ``(m, J, form, norm, slack_penalty, backend)`` so repeated calls reuse the
    canonicalised problem.

    Args:
        A: ``(B, J, m)`` constraint rows ``A_j`` of ``A_j u >= b_j``.
        b: ``(B, J)``.
        mu0: ``(m,)`` or ``(B, m)``, default zeros.
        P0: ``(m, m)`` or ``(B, m, m)``, default identity.
        c: trust-region constant (float or tensor ``()``/``(B,)``), default ``Phi^{-1}(1 - delta)``.
        delta: violation probability in ``(0, 0.5)``, default 0.002 (the paper's 99.8 %).
        form: ``"gaussian"`` or ``"paper"``.
        norm: ``"fro"`` or ``"spectral"``.
        slack_penalty: rho > 0, default 1e4.
        backend: ``"native"`` (default) or ``"cvxpylayers"``.
        spread_weight: ``w >= 1`` of the scale term (float or tensor ``()``/``(B,)``); ``None``: 1, the
            paper's objective.

    Returns:
        :class:`SafeDistribution` with ``mean (B, m)``, ``scale (B, m, m)``, ``slack (B, J)``,
        ``feasible (B,)`` and ``status (B,)``.

    Raises:
        ValueError: naming the offending argument.

    Example:
        >>> A = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64)
        >>> sol = solve_safe_distribution(A, torch.tensor([[0.5]], dtype=torch.float64))
        >>> bool((A[0, 0] @ sol.mean[0] - 0.5 >= 2.87 * torch.linalg.norm(sol.scale[0].T @ A[0, 0])).item())
        True
    """
    _check_choice("form", form, FORMS)
    _check_choice("norm", norm, NORMS)
    _check_choice("backend", backend, BACKENDS)
    chance_constant(delta)  # validates delta even when c is given
    if not (isinstance(slack_penalty, (int, float)) and not isinstance(slack_penalty, bool) and math.isfinite(slack_penalty) and slack_penalty > 0):
        raise ValueError(f"slack_penalty: expected a finite float > 0, got {slack_penalty!r}")
    if not isinstance(A, torch.Tensor) or A.dim() != 3:
        raise ValueError(f"A: expected a tensor of shape (B, J, m), got {_shape(A) if isinstance(A, torch.Tensor) else type(A).__name__}")
    m, J = int(A.shape[2]), int(A.shape[1])
    key = (m, J, form, norm, float(slack_penalty), backend)
    layer = _LAYER_CACHE.get(key)
    if layer is None:
        layer = SafeDistributionLayer(m, J, form=form, norm=norm, slack_penalty=slack_penalty, backend=backend)
        _LAYER_CACHE[key] = layer
    return layer(A, b, mu0, P0, c, delta=delta, spread_weight=spread_weight)
