r"""Control barrier functions and their Lie derivatives (paper Sec. IV-B, Definition ``def:CBF``).

A barrier maps a state to ``J`` values ``h_j(x)``; the safe set is ``C = {x : h_j(x) >= 0 for all j}``.
For control-affine dynamics ``dx = (f + G u) dt`` the CBF condition of the paper reads

.. math::

    L_f h_j(x) + L_g h_j(x)\,u \ge -\alpha\,h_j(x), \qquad
    L_f h = \nabla h^\top f,\quad L_g h = \nabla h^\top G ,

with the linear class-K function ``alpha(h) = alpha h``.
"""

from __future__ import annotations

import torch
from torch import nn

from .dynamics import ControlAffineDynamics

__all__ = ["Barrier", "CircleObstacles"]


class Barrier(nn.Module):
    """Base class: ``forward(x) -> h (..., J)``.

    Subclasses implement :meth:`forward` and set :attr:`num_constraints`. The Jacobian and the Lie
    derivatives default to autograd (differentiable: under grad mode the graph is kept, so gradients
    flow through them to earlier states); analytic subclasses override :meth:`jacobian`.
    """

    num_constraints: int

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``h(x)``: ``(..., n) -> (..., J)``."""
        raise NotImplementedError

    def jacobian(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``h(x)`` ``(..., J)`` and ``dh/dx`` ``(..., J, n)`` by autograd (one backward pass per row)."""
        create_graph = torch.is_grad_enabled() and x.requires_grad
        with torch.enable_grad():
            xg = x if x.requires_grad else x.detach().requires_grad_(True)
            h = self(xg)
            rows = [
                torch.autograd.grad(h[..., j].sum(), xg, create_graph=create_graph, retain_graph=True)[0]
                for j in range(h.shape[-1])  # loop over constraints J, not samples
            ]
        dh = torch.stack(rows, -2)
        if not create_graph:
            h, dh = h.detach(), dh.detach()
        return h, dh

    def lie_derivatives(
        self, x: torch.Tensor, dynamics: ControlAffineDynamics
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``h (..., J)``, ``L_f h (..., J)`` and ``L_g h (..., J, m)`` at ``x (..., n)``."""
        h, dh = self.jacobian(x)
        lfh = (dh @ dynamics.f(x).unsqueeze(-1)).squeeze(-1)
        lgh = dh @ dynamics.G(x)
        return h, lfh, lgh


class CircleObstacles(Barrier):
    r"""Circular obstacles, ``h_j(x) = ||p - o_j||^2 - r_j^2`` (paper Sec. V-B, V-C), ``p`` = ``x[..., :2]``.

    The Jacobian is analytic: ``dh_j/dp = 2 (p - o_j)`` and zero for the other state coordinates.

    Args:
        centers: ``(N, 2)`` obstacle centres ``o_j``.
        radii: ``(N,)`` radii ``r_j > 0``.

    Raises:
        ValueError: wrong shapes, non-finite values or a radius ``<= 0``.

    Example:
        >>> obs = CircleObstacles(torch.tensor([[2.2, 2.0]]), torch.tensor([0.5]))
        >>> obs(torch.tensor([2.2, 1.0, 0.0]))
        tensor([0.7500])
    """

    def __init__(self, centers, radii) -> None:
        super().__init__()
        centers = torch.as_tensor(centers, dtype=torch.get_default_dtype())
        radii = torch.as_tensor(radii, dtype=torch.get_default_dtype())
        if centers.dim() != 2 or centers.shape[1] != 2 or centers.shape[0] < 1:
            raise ValueError(f"centers: expected shape (N, 2) with N >= 1, got {tuple(centers.shape)}")
        if radii.shape != (centers.shape[0],):
            raise ValueError(f"radii: expected shape ({centers.shape[0]},), got {tuple(radii.shape)}")
        if not (bool(torch.isfinite(centers).all()) and bool(torch.isfinite(radii).all())):
            raise ValueError("centers, radii: expected finite values, got NaN or inf")
        if not bool((radii > 0).all()):
            raise ValueError(f"radii: expected all > 0, got min {float(radii.min())}")
        self.register_buffer("centers", centers)
        self.register_buffer("radii", radii)
        self.num_constraints = int(centers.shape[0])

    def extra_repr(self) -> str:
        return f"J={self.num_constraints}"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = x[..., None, :2] - self.centers  # (..., J, 2)
        return (d * d).sum(-1) - self.radii**2

    def jacobian(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d = x[..., None, :2] - self.centers
        h = (d * d).sum(-1) - self.radii**2
        pad = x.new_zeros(1).expand(*d.shape[:-1], x.shape[-1] - 2)
        return h, torch.cat((2.0 * d, pad), -1)

    def lie_derivatives(self, x, dynamics):
        # Only the position rows of f and G matter: dh/dx is zero elsewhere. Without drift L_f h is
        # zero; skipping it saves a multiply-reduce per horizon step of the controllers.
        d = x[..., None, :2] - self.centers
        h = (d * d).sum(-1) - self.radii**2
        g = 2.0 * d  # dh/dp, (..., J, 2)
        if dynamics.drift_free:
            lfh = h.new_zeros(()).expand(h.shape)
        else:
            lfh = (g * dynamics.f(x)[..., None, :2]).sum(-1)
        lgh = g @ dynamics.G(x)[..., :2, :]
        return h, lfh, lgh
