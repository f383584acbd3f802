r"""Class-K gains and constraint rows of the sampling controllers.

:class:`ConstraintRows` is the part of :class:`~torch_mppi_cbf.controllers.base.SamplingController` that holds
the class-K gains (``alpha``, ``alpha2``: learnable log-parametrised scalars or modules; the trust-region
constant ``c``) and builds the rows (:meth:`ConstraintRows.rows`): the CBF condition
(:mod:`torch_mppi_cbf.cbf.conditions`) of every barrier row, then one row per finite action limit, all as
``A d >= b`` on the perturbation ``d`` of the applied control; the disturbance margin of those rows; and the
checks for void barrier rows (relative degree above what the condition needs).
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn

from ..cbf.barriers import PAD_VALUE
from ..cbf.conditions import (
    RELATIVE_DEGREE,
    LinearClassK,
    Rows,
    cbf_rows,
    chance_margin,
    check_gain,
    lie_derivatives,
    limit_rows,
)
from ..layout import cat_rows
from .options import DEFAULT_ALPHA, DEFAULT_ALPHA_DT, check

__all__ = ["VOID_ROW_TOL", "ConstraintRows", "default_alpha"]

VOID_ROW_TOL = 1e-9
"""A barrier row with ``max |L_g h| <= VOID_ROW_TOL (1 + |h|)`` at every state of a call is void (relative degree > 1)."""


def default_alpha(condition: str, dt: float) -> float:
    """The class-K gain of ``alpha = None``: ``DEFAULT_ALPHA_DT / dt`` for the first-order conditions (``alpha dt =
    0.5``: the condition lets the margin at most halve per Euler step, ``h_{k+1} >= (1 - alpha dt) h_k`` to first
    order; measured on the built-in scenes and the pendulum swing-up, docs/controllers.md), ``DEFAULT_ALPHA`` for
    ``condition="hocbf"`` (the gains measured with the acceleration-controlled robots, docs/models.md).

    Example:
        >>> default_alpha("continuous", 0.05), default_alpha("continuous", 0.1), default_alpha("hocbf", 0.05)
        (10.0, 5.0, 5.0)
    """
    return DEFAULT_ALPHA if condition == "hocbf" else DEFAULT_ALPHA_DT / float(dt)


class ConstraintRows:
    """Gains, constraint rows and void-row checks (a mixin of :class:`~torch_mppi_cbf.controllers.base.SamplingController`)."""

    _uses_cbf: bool = True
    """The controller imposes the CBF condition (MPPI only penalises collisions)."""

    def _init_gains(self, alpha, alpha2, c: float, dtype: torch.dtype) -> None:
        """The class-K gains (a learnable log-parametrised scalar, or a module ``k(h, x) > 0`` per row) and
        the trust-region constant ``c`` (log-parametrised), as parameters ``log_alpha``, ``log_alpha2``,
        ``log_c`` or submodules ``alpha_net``, ``alpha2_net``; ``alpha2`` only with ``condition="hocbf"``.
        ``alpha = None``: :func:`default_alpha`."""
        if alpha is None:
            alpha = default_alpha(self.condition, self.dynamics.dt)
        self.log_alpha, self.alpha_net = self._gain_param("alpha", alpha, dtype)
        self.log_alpha2, self.alpha2_net = None, None
        if self.condition == "hocbf":
            if alpha2 is None:
                alpha2 = alpha if not isinstance(alpha, nn.Module) else DEFAULT_ALPHA
            self.log_alpha2, self.alpha2_net = self._gain_param("alpha2", alpha2, dtype)
        elif alpha2 is not None:
            raise ValueError(f"alpha2: only used with condition='hocbf', got condition={self.condition!r}")
        self.log_c = nn.Parameter(torch.tensor(math.log(c), dtype=dtype))

    @staticmethod
    def _gain_param(name: str, value, dtype):
        if isinstance(value, nn.Module):
            return None, value
        value = float(check(name, value))
        return nn.Parameter(torch.tensor(math.log(value), dtype=dtype)), None

    def _check_relative_degree(self) -> None:
        """Structural check (an error here; the rollout warns where only the states show it)."""
        if not self._uses_cbf:
            return
        need = RELATIVE_DEGREE[self.condition]
        got = getattr(self.dynamics, "position_relative_degree", None)
        if got is None or not getattr(self.barrier, "position_only", False):
            return
        if need == 1 and got >= 2:
            raise ValueError(
                f"barrier: rows 0..{self.barrier.num_constraints - 1} have L_g h = 0 for {type(self.dynamics).__name__} "
                f"(the control enters the position only through its derivatives: relative degree {got}); the "
                f"condition {self.condition!r} would be void. Use condition='hocbf' (the higher-order CBF)."
            )
        if need == 2 and got == 1:
            raise ValueError(
                f"condition: 'hocbf' needs relative degree two, but {type(self.dynamics).__name__} has L_g h != 0 "
                "for this barrier (relative degree one); use condition='continuous' or 'discrete'"
            )

    @property
    def alpha(self) -> torch.Tensor | None:
        """``()`` class-K gain ``exp(log_alpha) > 0`` (``None`` for a learned gain); assign a float to set it."""
        return None if self.log_alpha is None else self.log_alpha.exp()

    @alpha.setter
    def alpha(self, value: float) -> None:
        value = check_gain("alpha", value)
        if self.log_alpha is None:
            raise ValueError("alpha: this controller's gain is a module (alpha_net); set its parameters instead")
        with torch.no_grad():
            self.log_alpha.fill_(math.log(value))

    @property
    def alpha2(self) -> torch.Tensor | None:
        """``()`` second gain of ``condition="hocbf"`` (``None`` otherwise or when learned)."""
        return None if self.log_alpha2 is None else self.log_alpha2.exp()

    @alpha2.setter
    def alpha2(self, value: float) -> None:
        value = check_gain("alpha2", value)
        if self.log_alpha2 is None:
            raise ValueError("alpha2: only a scalar gain of condition='hocbf' can be set")
        with torch.no_grad():
            self.log_alpha2.fill_(math.log(value))

    @property
    def c(self) -> torch.Tensor:
        """``()`` trust-region constant ``exp(log_c) > 0``; assign a float to set it."""
        return self.log_c.exp()

    @c.setter
    def c(self, value: float) -> None:
        value = check_gain("c", value)
        with torch.no_grad():
            self.log_c.fill_(math.log(value))

    def class_k(self):
        """The class-K terms ``(alpha, alpha2)`` as callables ``(h, x) -> (..., J)`` (gains read once)."""
        return self._class_k(self.log_alpha, self.alpha_net), self._class_k(self.log_alpha2, self.alpha2_net)

    @staticmethod
    def _class_k(log_gain, net):
        if net is not None:
            return lambda h, x: net(h, x) * h
        if log_gain is None:
            return None
        return LinearClassK(log_gain.exp())

    def rows(self, x: torch.Tensor, u: torch.Tensor, t=None, *, class_k=None, limits: bool = True) -> Rows:
        r"""Constraint rows ``A d >= b`` on a perturbation ``d`` of the control ``u`` (module docstring).

        The barrier rows of :attr:`condition` (:func:`~torch_mppi_cbf.cbf.conditions.cbf_rows`), then one row per
        finite action limit (:func:`~torch_mppi_cbf.cbf.conditions.limit_rows`).

        Args:
            x: ``(..., n)`` states.
            u: ``(..., m)`` controls around which the perturbation is taken (broadcastable to ``x``).
            t: time of ``x`` (``None``, float, or tensor broadcastable to ``x.shape[:-1]``).
            class_k: ``(alpha, alpha2)`` from :meth:`class_k` (callers in the horizon loop pass it once
                computed); default computed here.
            limits: append the limit rows (False: the barrier rows only).

        Returns:
            :class:`~torch_mppi_cbf.cbf.conditions.Rows`: ``A (..., J, m)``, ``b (..., J)`` and ``h (..., J_b)``
            (``J = J_b`` barrier rows plus the limit rows).
        """
        alpha, alpha2 = self.class_k() if class_k is None else class_k
        A, b, h = cbf_rows(self.condition, self.barrier, self.dynamics, x, u, t, alpha=alpha, alpha2=alpha2, gamma=self.gamma)
        if limits and self.has_limits:
            shape = torch.broadcast_shapes(A.shape[:-2], u.shape[:-1])
            Al, bl = limit_rows(u.expand(*shape, u.shape[-1]), self.u_min, self.u_max, self._lo_idx, self._hi_idx)
            A = cat_rows((A.expand(*shape, *A.shape[-2:]), Al.expand(*shape, *Al.shape[-2:])))
            b = torch.cat((b.expand(*shape, b.shape[-1]), bl), -1)
        return Rows(A, b, h)

    def disturbance_margin(self, A: torch.Tensor, h: torch.Tensor | None = None, x: torch.Tensor | None = None,
                           alpha=None) -> torch.Tensor:
        r"""The tightening of the barrier rows ``A (..., J_b, m)`` for the disturbance ``w = L_w eps`` on the
        applied control, ``(..., J_b)``: zero without ``disturbance_sigma``.

        Without ``h`` (or for the ``"discrete"`` and ``"hocbf"`` conditions): ``m_j = c ||L_w^T a_j||`` (its
        square for ``form="paper"``), the chance margin on the condition row itself.

        With ``h (..., J_b)``, the states ``x`` and the class-K term ``alpha`` (``condition="continuous"``):
        the row ``a_j^T v >= b_j`` (the decay condition) is replaced by the stricter of it and the chance
        constraint on the next state's barrier, ``Pr(h_j(x_{k+1}) >= 0) >= 1 - delta`` with the Euler step
        ``h_j(x_{k+1}) ~ h_j + dt (dh_j/dt + L_f h_j + a_j^T (v + w))``, i.e.
        ``a_j^T v >= b_j + alpha(h_j) - h_j / dt + m_j``; the margin is ``relu(m_j + alpha(h_j) - h_j / dt)``.
        Far from the set's boundary (``h_j > dt (m_j + alpha(h_j))``) the row is the undisturbed condition;
        at the boundary it is the full chance margin. The disturbance's probability sits on the next state's
        safety, whose one-step spread ``dt ||L_w^T a_j||`` is ``dt`` times smaller than the condition's.
        """
        if self.disturbance_scale is None:
            return A.new_zeros(()).expand(A.shape[:-1])
        margin = chance_margin(A, self.disturbance_scale, self.c, self.form)
        if h is None or self.condition != "continuous" or alpha is None:
            return margin
        return (margin + alpha(h, x) - h / self.dynamics.dt).clamp_min(0.0)

    def _warn_void_rows(self, states: torch.Tensor, t: torch.Tensor) -> None:
        """Warn once if a barrier row is void (``L_g h = 0``) at every predicted state of a call while the
        condition needs relative degree one (the structural case is an error at construction)."""
        if not self._uses_cbf or RELATIVE_DEGREE[self.condition] != 1:
            return
        with torch.no_grad():
            xs = states.detach()
            u = self.nominal.reshape(-1, self.horizon, self.control_dim)
            u = torch.cat((u, u[:, -1:]), 1).reshape(*xs.shape[:1], 1, self.horizon + 1, self.control_dim)
            h, _, lgh = lie_derivatives(self.barrier, self.dynamics, xs, u, self._horizon_times(t, xs, 0))
            absent = (h >= PAD_VALUE).reshape(-1, h.shape[-1])  # rows of absent obstacles are void by design
            void = (lgh.abs().amax(-1) <= VOID_ROW_TOL * (1.0 + h.abs())).reshape(-1, h.shape[-1])
            void = (void | absent).all(0) & ~absent.all(0)
        if bool(void.any()):
            self._void_checks = 0
            rows = void.nonzero().flatten().tolist()
            head = (f"{type(self).__name__}: barrier row(s) {rows} have L_g h = 0 at every predicted state of this "
                    f"call: the {self.condition!r} CBF condition is void there")
            if getattr(self.dynamics, "position_relative_degree", None) == 1 and getattr(self.barrier, "position_only", False):
                advice = (f". {type(self.dynamics).__name__} has relative degree one for position barriers, so these "
                          "states are ones where the control does not move h to first order (e.g. a heading along a "
                          "wall); 'hocbf' does not apply (it needs relative degree two), the rows act again "
                          "once the states change.")
            else:
                advice = (" (relative degree > 1). Use condition='hocbf' (the higher-order CBF) for barriers of "
                          "relative degree two.")
            warnings.warn(head + advice, RuntimeWarning, stacklevel=3)
