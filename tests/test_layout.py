"""The rows' memory layout (``torch_mppi_cbf/layout.py``): same values as the contiguous layout, the last
dimension outermost, and ``row_norm`` against ``torch.linalg.vector_norm`` (values, gradients, zero rows)."""

from __future__ import annotations

import pytest
import torch

from torch_mppi_cbf import MPPICBF, CircleObstacles, DoubleIntegrator2D, GoalCost, Unicycle
from torch_mppi_cbf.cbf.barriers import position_rows_product
from torch_mppi_cbf.layout import from_columns, row_norm


def test_from_columns_is_the_stack_with_the_last_dimension_outermost():
    gen = torch.Generator().manual_seed(0)
    cols = [torch.randn(3, 5, 7, generator=gen) for _ in range(3)]
    A = from_columns(cols)
    assert A.shape == (3, 5, 7, 3) and torch.equal(A, torch.stack(cols, -1))
    assert A.stride(-1) == 3 * 5 * 7 and A[..., 1].is_contiguous()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_row_norm_against_vector_norm_in_both_layouts(dtype):
    gen = torch.Generator().manual_seed(1)
    cols = [torch.randn(50, 6, generator=gen, dtype=dtype) for _ in range(2)]
    cols[0][0, :3] = 0.0
    cols[1][0, :3] = 0.0  # zero rows
    for A in (torch.stack(cols, -1), from_columns(cols)):
        ref = torch.linalg.vector_norm(A, dim=-1)
        torch.testing.assert_close(row_norm(A), ref, rtol=4 * torch.finfo(dtype).eps, atol=0.0)
        assert bool((row_norm(A)[0, :3] == 0).all())
        X = A.detach().clone().requires_grad_(True)
        g, = torch.autograd.grad(row_norm(X).sum(), X)
        g_ref, = torch.autograd.grad(torch.linalg.vector_norm(X, dim=-1).sum(), X)
        assert bool(torch.isfinite(g).all()) and bool((g[0, :3] == 0).all())  # zero rows: subgradient 0, not nan
        torch.testing.assert_close(g, g_ref, rtol=8 * torch.finfo(dtype).eps, atol=0.0)


def test_rows_of_circles_in_the_rows_layout_match_the_products():
    """The circles' Lie derivative rows (built per column) against ``g @ G`` by matmul, and the barrier's own
    autograd Jacobian, for the unicycle and a model with drift (the high-order terms)."""
    gen = torch.Generator().manual_seed(2)
    obs = CircleObstacles(torch.randn(4, 2, generator=gen, dtype=torch.float64), torch.rand(4, generator=gen, dtype=torch.float64) + 0.2,
                          velocities=torch.randn(4, 2, generator=gen, dtype=torch.float64))  # fmt: skip
    x = torch.randn(8, 3, generator=gen, dtype=torch.float64)
    uni = Unicycle()
    h, lfh, lgh = obs.lie_derivatives(x, uni, 0.3)
    xr = x.clone().requires_grad_(True)
    dh = torch.autograd.grad(obs(xr, 0.3).sum(), xr)[0]  # each row's gradient is its own sample's (rows decouple)
    _, grad = obs.jacobian(x, 0.3)
    torch.testing.assert_close(grad.sum(-2), dh, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(lgh, grad @ uni.G(x), rtol=1e-12, atol=1e-12)
    g2 = torch.randn(8, 4, 2, generator=gen, dtype=torch.float64)
    G = uni.G(x)
    torch.testing.assert_close(position_rows_product(g2, G), g2 @ G[..., :2, :], rtol=1e-12, atol=1e-12)
    di = DoubleIntegrator2D()
    xd = torch.randn(8, 4, generator=gen, dtype=torch.float64)
    gain = torch.tensor(2.0, dtype=torch.float64)
    h, psi, drift, lg = obs.hocbf_terms(xd, di, 0.3, gain)
    # per obstacle, by autograd in (x, t): psi_j = grad_x h_j . f + dh_j/dt + gain h_j, and the terms of psi_j's
    # own derivative (each sample's row depends on its own state only, so the batch sums separate)
    xr = xd.clone().requires_grad_(True)
    t = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    for j in range(4):
        hj = obs(xr, t)[..., j]
        gx, gt = torch.autograd.grad(hj.sum(), (xr, t), create_graph=True)
        dt_j = -2.0 * ((xr[..., :2] - (obs.centers[j] + obs.velocities[j] * t)) * obs.velocities[j]).sum(-1)
        psi_j = (gx * di.f(xr)).sum(-1) + dt_j + gain * hj
        torch.testing.assert_close(psi[..., j], psi_j.detach(), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(h[..., j], hj.detach(), rtol=1e-12, atol=1e-12)
        gpx = torch.autograd.grad(psi_j.sum(), xr, retain_graph=True)[0]
        torch.testing.assert_close(lg[..., j, :], (gpx.unsqueeze(-2) @ di.G(xd)).squeeze(-2), rtol=1e-12, atol=1e-12)
    # the drift term as batched products (d = p - o(t), w = f_p - v_o): grad psi_1 = 2 d^T df_p/dx + 2 (w + k d)^T E
    d = xd[:, None, :2] - (obs.centers + obs.velocities * 0.3)
    w = di.f(xd)[:, None, :2] - obs.velocities
    grad = 2.0 * d @ di.drift_jacobian(xd)[..., :2, :] + torch.cat((2.0 * (w + gain * d), torch.zeros(8, 4, 2, dtype=torch.float64)), -1)
    ref = (grad @ di.f(xd).unsqueeze(-1)).squeeze(-1) - 2.0 * (obs.velocities * w).sum(-1) - 2.0 * gain * (d * obs.velocities).sum(-1)
    torch.testing.assert_close(drift, ref, rtol=1e-12, atol=1e-12)


def test_controller_actions_do_not_depend_on_the_rows_layout():
    """MPPI-CBF on rows in the contiguous layout (the Lie derivatives made contiguous) gives the same action as
    on the rows' layout, to rounding (the layout changes which kernels run, not the values)."""
    obs = CircleObstacles([[1.0, 0.2], [2.0, -0.3]], [0.4, 0.3])
    x = torch.tensor([0.0, 0.0, 0.1])

    class Contiguous(CircleObstacles):
        def lie_derivatives(self, x, dynamics, t=None):
            return tuple(v.contiguous() for v in super().lie_derivatives(x, dynamics, t))

    a = MPPICBF(Unicycle(), GoalCost([3.0, 0.0]), obs, num_samples=64, horizon=8, seed=0)
    b = MPPICBF(Unicycle(), GoalCost([3.0, 0.0]), Contiguous([[1.0, 0.2], [2.0, -0.3]], [0.4, 0.3]), num_samples=64, horizon=8, seed=0)
    torch.testing.assert_close(a(x), b(x), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("m", [2, 3, 5])
def test_spread_norm_cat_rows_and_rows_times_against_the_products(m):
    """``spread_norm`` (``||P^T a_j||``), ``rows_times`` (``A v``) and ``cat_rows`` against ``vector_norm``,
    matmul and ``torch.cat``, in both layouts, with and without a derivative (m = 5: the product path)."""
    from torch_mppi_cbf.layout import cat_rows, rows_times, spread_norm

    gen = torch.Generator().manual_seed(m)
    cols = [torch.randn(30, 7, generator=gen, dtype=torch.float64) for _ in range(m)]
    P = torch.randn(30, m, m, generator=gen, dtype=torch.float64)
    v = torch.randn(30, m, generator=gen, dtype=torch.float64)
    for A in (torch.stack(cols, -1), from_columns(cols)):
        torch.testing.assert_close(spread_norm(A, P), torch.linalg.vector_norm(A @ P, dim=-1), rtol=1e-13, atol=0.0)
        torch.testing.assert_close(rows_times(A, v), (A @ v.unsqueeze(-1)).squeeze(-1), rtol=1e-13, atol=1e-14)
        Ar = A.clone().requires_grad_(True)
        g, = torch.autograd.grad(spread_norm(Ar, P).sum(), Ar)
        g_ref, = torch.autograd.grad(torch.linalg.vector_norm(Ar @ P, dim=-1).sum(), Ar)
        torch.testing.assert_close(g, g_ref, rtol=1e-13, atol=0.0)
        L = torch.randn(30, 3, m, generator=gen, dtype=torch.float64)
        C = cat_rows((A, L))
        assert torch.equal(C, torch.cat((A, L), -2)) and C.stride(-1) == 30 * 10
