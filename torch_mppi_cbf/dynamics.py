r"""Control-affine dynamics (paper eq. ``dynamics``) and their Euler discretisation.

The paper's stochastic system is ``dx = f(x) dt + G(x) (dW + u dt)``; sampling-based controllers
simulate its drift with the perturbation folded into the applied control,

.. math::

    x_{t+1} = x_t + \bigl(f(x_t) + G(x_t)\,v_t\bigr)\,\Delta t, \qquad v_t = u_t + \delta u_t ,

which is Algorithm 1's "simulate discrete dynamic" line. All methods broadcast over leading batch
dimensions: states are ``(..., n)``, controls ``(..., m)``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["ControlAffineDynamics", "Unicycle", "SingleIntegrator2D"]


def _zero_drift(self, x: torch.Tensor) -> torch.Tensor:
    """Drift ``f(x) = 0``: ``(..., n) -> (..., n)``."""
    return torch.zeros_like(x)


class ControlAffineDynamics(nn.Module):
    """Base class of ``dx = f(x) dt + G(x) u dt`` (paper eq. ``dynamics`` without the noise term).

    Subclasses implement :meth:`f`, :meth:`G` and :meth:`speed`; :meth:`step` is the explicit Euler step.
    The first two state coordinates are the planar position (used by the obstacle barriers and costs).

    Args:
        state_dim: ``n``.
        control_dim: ``m``.
        dt: time step in seconds, finite and > 0.

    Raises:
        ValueError: ``dt`` not a finite positive number.
    """

    def __init__(self, state_dim: int, control_dim: int, dt: float) -> None:
        super().__init__()
        if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: expected a finite float > 0, got {dt!r}")
        self.state_dim, self.control_dim, self.dt = int(state_dim), int(control_dim), float(dt)

    def extra_repr(self) -> str:
        return f"n={self.state_dim}, m={self.control_dim}, dt={self.dt}"

    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift ``f(x)``: ``(..., n) -> (..., n)``."""
        raise NotImplementedError

    @property
    def drift_free(self) -> bool:
        """``f`` is identically zero (the class uses the shared zero drift, not an override), so
        ``L_f h = 0`` and barriers may skip computing it."""
        return type(self).f is _zero_drift

    def G(self, x: torch.Tensor) -> torch.Tensor:  # noqa: N802 - the paper's symbol
        """Input matrix ``G(x)``: ``(..., n) -> (..., n, m)``."""
        raise NotImplementedError

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Euler step ``x + (f(x) + G(x) u) dt``: ``(..., n), (..., m) -> (..., n)``."""
        return x + (self.f(x) + (self.G(x) @ u.unsqueeze(-1)).squeeze(-1)) * self.dt

    def position(self, x: torch.Tensor) -> torch.Tensor:
        """Planar position ``(..., n) -> (..., 2)`` (the first two coordinates)."""
        return x[..., :2]

    def speed(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Speed entering the velocity cost of eq. ``sim_cost_function``: ``(..., m) -> (...)``."""
        raise NotImplementedError

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Alias of :meth:`step`."""
        return self.step(x, u)


class Unicycle(ControlAffineDynamics):
    r"""Unicycle of paper Sec. V-A: ``x = (p_x, p_y, theta)``, ``u = (v, omega)``.

    .. math::

        \dot p_x = v\cos\theta,\quad \dot p_y = v\sin\theta,\quad \dot\theta = \omega ,

    so ``f = 0`` and ``G = [[cos theta, 0], [sin theta, 0], [0, 1]]``.

    Args:
        dt: time step, default 0.05 s (the paper's).

    Example:
        >>> dyn = Unicycle()
        >>> dyn.step(torch.zeros(3), torch.tensor([2.0, 1.0]))
        tensor([0.1000, 0.0000, 0.0500])
    """

    def __init__(self, dt: float = 0.05) -> None:
        super().__init__(3, 2, dt)

    f = _zero_drift

    def G(self, x: torch.Tensor) -> torch.Tensor:  # noqa: N802
        th = x[..., 2]
        zero, one = torch.zeros_like(th), torch.ones_like(th)
        col_v = torch.stack((th.cos(), th.sin(), zero), -1)
        col_w = torch.stack((zero, zero, one), -1)
        return torch.stack((col_v, col_w), -1)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        # Same as the base Euler step, written out: avoids building G for (K, n, m) batches in the hot loop.
        # One stack and one fused update instead of three: fewer ops per horizon step, same arithmetic.
        th, v, w = x[..., 2], u[..., 0], u[..., 1]
        vc, vs = v * th.cos(), v * th.sin()
        return x + torch.stack((vc, vs, w.expand(vc.shape)), -1) * self.dt

    def speed(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return u[..., 0]


class SingleIntegrator2D(ControlAffineDynamics):
    """Planar single integrator ``x = (p_x, p_y)``, ``u = (v_x, v_y)``: ``f = 0``, ``G = I``.

    Its barrier rows ``L_g h = 2 (p - o)^T`` have two non-zero entries, which exercises the general
    (non-axis-aligned) path of the safe-distribution solver.

    Args:
        dt: time step, default 0.05 s.
    """

    def __init__(self, dt: float = 0.05) -> None:
        super().__init__(2, 2, dt)

    f = _zero_drift

    def G(self, x: torch.Tensor) -> torch.Tensor:  # noqa: N802
        eye = torch.eye(2, dtype=x.dtype, device=x.device)
        return eye.expand(*x.shape[:-1], 2, 2)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + u * self.dt

    def speed(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(u, dim=-1)
