r"""CBF conditions as linear rows on a control perturbation: ``A d >= b`` (one module for every controller).

Every controller of the package, the tuning API and the safe-distribution program consume the same
thing: for a state ``x``, a time ``t`` and a control ``u`` around which the perturbation ``d`` is taken,
rows ``A (..., J, m)``, ``b (..., J)`` such that the condition on the applied control ``u + d`` is
``A d >= b``. The program never needs to know which condition made its rows. With ``alpha(h)`` the
class-K term (a callable ``(h, x) -> alpha(h)``; the controllers' default is the paper's linear
``alpha h``, Definition ``def:CBF``; a learned gain ``k(h, x) h`` is also accepted):

* ``"continuous"`` (the paper's): ``dh/dt + L_f h + L_g h (u + d) >= -alpha(h)``, so ``A = L_g h`` and
  ``b = -alpha(h) - dh/dt - L_f h - A u``.
* ``"discrete"``: ``h(x_{t+1}, t + dt) >= (1 - gamma) h(x_t, t)`` linearised around the nominal next
  state ``x^+ = step(x, u)``: ``A = grad h(x^+, t + dt) G(x) dt``, ``b = (1 - gamma) h(x, t) - h(x^+, t + dt)``.
* ``"hocbf"``: the high-order (exponential) CBF for barriers of relative degree two (:func:`hocbf_rows`).

:func:`limit_rows` turns action limits ``u_min <= u + d <= u_max`` into rows of the same kind, and
:func:`chance_margin` the spread ``c ||L^T a_j||`` of a Gaussian disturbance ``L w`` on the applied control.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import torch

from ..dynamics import ControlAffineDynamics
from ..layout import rows_times
from ..local_grad import local_grad, ordinary
from .barriers import Barrier, row_copies

__all__ = [
    "CONDITIONS",
    "GAIN_MAX",
    "check_gain",
    "Rows",
    "cbf_rows",
    "continuous_rows",
    "discrete_rows",
    "hocbf_rows",
    "hocbf_autograd",
    "lie_derivatives",
    "LinearClassK",
    "limit_rows",
    "chance_margin",
    "condition_for",
]

CONDITIONS = ("continuous", "discrete", "hocbf")
RELATIVE_DEGREE = {"continuous": 1, "discrete": 1, "hocbf": 2}
"""Relative degree of the barrier each condition needs (``L_g h != 0`` for 1; ``L_g h = 0``, ``L_g L_f h != 0`` for 2)."""


def condition_for(dynamics) -> tuple[str, str]:
    """The condition a position barrier of ``dynamics`` needs, and why, from its ``position_relative_degree``.

    ``"hocbf"`` for relative degree two (the control enters the position only through its derivatives:
    ``L_g h = 0``); ``"continuous"`` (the paper's) for relative degree one or an undeclared one.

    Example:
        >>> from torch_mppi_cbf.dynamics import DoubleIntegrator2D
        >>> condition_for(DoubleIntegrator2D())[0]
        'hocbf'
    """
    degree = getattr(dynamics, "position_relative_degree", None)
    name = type(dynamics).__name__
    if degree == 2:
        return "hocbf", f"{name} has relative degree 2 for position barriers (L_g h = 0): 'hocbf' is the condition for it"
    if degree == 1:
        return "continuous", f"{name} has relative degree 1 for position barriers: the paper's 'continuous' condition"
    return "continuous", f"{name} declares no relative degree: the paper's 'continuous' condition"


class Rows(NamedTuple):
    """Linear rows ``A d >= b`` on the perturbation ``d`` of the applied control, and ``h`` at ``(x, t)``."""

    A: torch.Tensor
    b: torch.Tensor
    h: torch.Tensor


GAIN_MAX = 1e30
"""Upper bound on a scalar gain: ``exp(log_alpha)`` and ``alpha h`` must stay finite in float32."""


def check_gain(name: str, value) -> float:
    """``value`` as a float in ``(0, GAIN_MAX)``, or a ValueError naming ``name``."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not (ok and 0 < value < GAIN_MAX):
        raise ValueError(f"{name}: expected a finite float > 0 and < {GAIN_MAX:g}, got {value!r}")
    return float(value)


ClassKFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class LinearClassK:
    """The linear class-K term ``alpha(h) = gain h`` (``gain`` a scalar tensor, e.g. ``exp(log_alpha)``).

    Analytic paths (the circles' high-order CBF) read :attr:`gain`; any other callable ``(h, x)`` is
    differentiated by autograd.
    """

    __slots__ = ("gain",)

    def __init__(self, gain: torch.Tensor) -> None:
        self.gain = gain

    def __call__(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.gain * h


def lie_derivatives(barrier: Barrier, dynamics: ControlAffineDynamics, x: torch.Tensor, u: torch.Tensor, t):
    """``h``, ``dh/dt + L_f h`` and ``L_g h`` at ``(x, t)``; for a model that is not control-affine, with the
    parts ``(f_u, G_u)`` of its linearisation around ``u`` (:meth:`~torch_mppi_cbf.dynamics.ControlAffineDynamics.affine_parts`)."""
    if dynamics.control_affine:
        return barrier.lie_derivatives(x, dynamics, t)
    f, G = dynamics.affine_parts(x, u)
    h, dh = barrier.jacobian(x, t)
    drift = (dh @ f.unsqueeze(-1)).squeeze(-1)
    if barrier.time_varying:
        drift = drift + barrier.partial_t(x, t)
    return h, drift, dh @ G


def continuous_rows(
    barrier: Barrier, dynamics: ControlAffineDynamics, x: torch.Tensor, u: torch.Tensor, t, alpha: ClassKFn
) -> Rows:
    """The paper's condition ``dh/dt + L_f h + L_g h (u + d) >= -alpha(h)`` (module docstring).

    Args:
        barrier: ``J`` rows.
        dynamics: control-affine model.
        x: ``(..., n)`` states.
        u: ``(..., m)`` controls (broadcastable against ``x``'s leading dimensions).
        t: time (``None``, float or tensor broadcastable to ``x.shape[:-1]``).
        alpha: class-K term ``(h, x) -> (..., J)``.

    Returns:
        :class:`Rows` ``A = L_g h``, ``b = -alpha(h) - dh/dt - L_f h - A u``, ``h``.
    """
    h, lfh, lgh = lie_derivatives(barrier, dynamics, x, u, t)
    b = -alpha(h, x) - lfh - rows_times(lgh, u)
    return Rows(lgh, b, h)


def discrete_rows(
    barrier: Barrier, dynamics: ControlAffineDynamics, x: torch.Tensor, u: torch.Tensor, t, gamma: float
) -> Rows:
    """``h(x^+, t + dt) + grad h(x^+, t + dt) G(x) dt d >= (1 - gamma) h(x, t)``, ``x^+ = step(x, u)``."""
    h = barrier(x, t)
    tn = None if t is None and not barrier.time_varying else _plus(t, dynamics.dt)
    hp, dhp = barrier.jacobian(dynamics.step(x, u), tn)
    A = (dhp @ dynamics.affine_parts(x, u)[1]) * dynamics.dt
    return Rows(A, (1.0 - gamma) * h - hp, h)


def hocbf_rows(
    barrier: Barrier,
    dynamics: ControlAffineDynamics,
    x: torch.Tensor,
    u: torch.Tensor,
    t,
    alpha1: ClassKFn,
    alpha2: ClassKFn,
) -> Rows:
    r"""High-order CBF for relative degree two (exponential CBF; Nguyen & Sreenath 2016, Xiao & Belta 2019).

    With ``L_g h = 0``, the first derivative of ``h`` along the system does not depend on ``u``; define

    .. math::

        \psi_1(x, t) = \partial_t h + L_f h + \alpha_1(h),

    and require the CBF condition of ``psi_1``, which is affine in ``u``:

    .. math::

        \partial_t \psi_1 + L_f \psi_1 + L_g \psi_1\,(u + d) \ge -\alpha_2(\psi_1),

    so ``A = L_g psi_1 = grad psi_1^T G`` and ``b = -alpha_2(psi_1) - dpsi_1/dt - L_f psi_1 - A u``. If
    ``h(x_0) >= 0`` and ``psi_1(x_0) >= 0``, both sets ``{h >= 0}`` and ``{psi_1 >= 0}`` are forward invariant.
    ``grad psi_1`` involves second derivatives of ``h`` and the Jacobian of the drift: the barrier's
    :meth:`~torch_mppi_cbf.cbf.barriers.CircleObstacles.hocbf_terms` when it has one (analytic: circles, with
    a control-affine model and a linear ``alpha_1``), else autograd through the barrier's Jacobian and the
    model's :meth:`~torch_mppi_cbf.dynamics.ControlAffineDynamics.affine_parts` around ``u``.

    Returns:
        :class:`Rows` ``(A, b, h)`` (``h`` the barrier itself, not ``psi_1``).
    """
    terms = getattr(barrier, "hocbf_terms", None)
    if terms is not None and dynamics.control_affine and isinstance(alpha1, LinearClassK):
        h, psi, dpsi_drift, lg_psi = terms(x, dynamics, t, alpha1.gain)
    else:
        h, psi, dpsi_drift, lg_psi = hocbf_autograd(barrier, dynamics, x, u, t, alpha1)
    b = -alpha2(psi, x) - dpsi_drift - rows_times(lg_psi, u)
    return Rows(lg_psi, b, h)


def hocbf_autograd(barrier: Barrier, dynamics: ControlAffineDynamics, x: torch.Tensor, u: torch.Tensor, t, alpha1: ClassKFn):
    """``h, psi_1, dpsi_1/dt + L_f psi_1, L_g psi_1`` (``(..., J)``, ``(..., J, m)``) by autograd, with ``x``
    and ``t`` independent inputs and the model's parts linearised around ``u`` (the reference the analytic
    :meth:`~torch_mppi_cbf.cbf.barriers.CircleObstacles.hocbf_terms` is tested against).

    One backward pass for all ``J`` rows (:func:`~torch_mppi_cbf.cbf.barriers.row_copies`): row ``j`` is
    evaluated at its own copy of the state, so the gradient of ``sum_j psi_j`` with respect to the copies is
    the Jacobian ``dpsi/dx (..., J, n)`` (``J`` times the barrier's arithmetic, one pass instead of ``J``)."""
    create_graph = torch.is_grad_enabled()
    J = barrier.num_constraints
    shape = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    with local_grad():
        x, u, t = ordinary(x), ordinary(u), ordinary(t)
        xg = x.expand(*shape, x.shape[-1])
        xg = xg if xg.requires_grad else xg.detach().requires_grad_(True)
        xr = row_copies(xg, J)  # (..., J, n)
        tr = None
        if barrier.time_varying:
            tt = torch.as_tensor(0.0 if t is None else t, dtype=x.dtype, device=x.device).expand(shape)
            tr = tt.detach().clone().requires_grad_(True).unsqueeze(-1).expand(*shape, J)
        f, G = dynamics.affine_parts(xr, u.unsqueeze(-2))  # (..., J, n), (..., J, n, m): equal copies
        h, dh = barrier.jacobian(xr, tr if tr is not None else t)  # (..., J, J), (..., J, J, n)
        psi = (dh @ f.unsqueeze(-1)).squeeze(-1) + alpha1(h, xr)
        if tr is not None:
            psi = psi + barrier.partial_t(xr, tr)
        h, psi = h.diagonal(dim1=-2, dim2=-1), psi.diagonal(dim1=-2, dim2=-1)  # row j at copy j
        inputs = (xr,) if tr is None else (xr, tr)
        grads = torch.autograd.grad(psi.sum(), inputs, create_graph=True, allow_unused=True)
    f, G = f[..., 0, :], G[..., 0, :, :]
    dpsi = torch.zeros_like(xr) if grads[0] is None else grads[0]  # (..., J, n)
    drift = (dpsi @ f.unsqueeze(-1)).squeeze(-1)
    if tr is not None and grads[1] is not None:
        drift = drift + grads[1]
    out = (h, psi, drift, dpsi @ G)
    return out if create_graph else tuple(o.detach() for o in out)


def _plus(t, dt: float):
    return dt if t is None else t + dt


def cbf_rows(
    condition: str,
    barrier: Barrier,
    dynamics: ControlAffineDynamics,
    x: torch.Tensor,
    u: torch.Tensor,
    t=None,
    *,
    alpha: ClassKFn | None = None,
    alpha2: ClassKFn | None = None,
    gamma: float = 0.3,
) -> Rows:
    """Rows of ``condition`` (one of :data:`CONDITIONS`) at ``(x, t)`` around ``u`` (module docstring).

    Raises:
        ValueError: an unknown condition, or a missing gain it needs.
    """
    if condition == "continuous":
        if alpha is None:
            raise ValueError("alpha: the continuous condition needs a class-K gain")
        return continuous_rows(barrier, dynamics, x, u, t, alpha)
    if condition == "discrete":
        return discrete_rows(barrier, dynamics, x, u, t, gamma)
    if condition == "hocbf":
        if alpha is None or alpha2 is None:
            raise ValueError("alpha, alpha2: the hocbf condition needs both class-K gains")
        return hocbf_rows(barrier, dynamics, x, u, t, alpha, alpha2)
    raise ValueError(f"condition: must be one of {sorted(CONDITIONS)}, got {condition!r}")


def limit_rows(
    u: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, lo_idx: torch.Tensor, hi_idx: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Action limits ``u_min <= u + d <= u_max`` as rows ``A d >= b``, for the finite limits only.

    ``d_k >= u_min_k - u_k`` (row ``e_k``) for ``k`` in ``lo_idx`` and ``-d_k >= u_k - u_max_k`` (row
    ``-e_k``) for ``k`` in ``hi_idx``.

    Args:
        u: ``(..., m)`` controls around which ``d`` is taken.
        lower, upper: ``(m,)`` limits (``-inf`` / ``inf`` where absent).
        lo_idx, hi_idx: ``(L,)``, ``(H,)`` int64 channels with a finite lower / upper limit.

    Returns:
        ``A (..., L + H, m)`` and ``b (..., L + H)``.
    """
    m = u.shape[-1]
    eye = torch.eye(m, dtype=u.dtype, device=u.device)
    A = torch.cat((eye[lo_idx], -eye[hi_idx]), 0)  # (L + H, m)
    b = torch.cat((lower[lo_idx] - u[..., lo_idx], u[..., hi_idx] - upper[hi_idx]), -1)
    return A.expand(*b.shape[:-1], *A.shape), b


def chance_margin(A: torch.Tensor, scale: torch.Tensor, c, form: str = "gaussian") -> torch.Tensor:
    """Margin ``c ||scale^T a_j||`` (``form="gaussian"``) or ``c ||scale^T a_j||^2`` (``"paper"``): ``(..., J)``.

    With ``w = scale eps``, ``eps ~ N(0, I)``, added to the applied control, ``a_j^T w`` is normal with
    standard deviation ``||scale^T a_j||``, so ``a_j^T (u + w) >= b_j`` holds with probability
    ``1 - delta`` iff ``a_j^T u >= b_j + c ||scale^T a_j||`` with ``c = Phi^{-1}(1 - delta)``.
    """
    spread = torch.linalg.vector_norm(A @ scale, dim=-1)
    return c * (spread if form == "gaussian" else spread.square())
