"""Dynamics, barriers and costs against hand values and autograd."""

from __future__ import annotations

import math

import pytest
import torch

from torch_mppi_cbf.barriers import Barrier, CircleObstacles
from torch_mppi_cbf.costs import CollisionPenalty, GoalCost
from torch_mppi_cbf.dynamics import ControlAffineDynamics, SingleIntegrator2D, Unicycle

D = torch.float64


class _DriftUnicycle(Unicycle):
    """Unicycle plus a drift, so that L_f h is not trivially zero."""

    def f(self, x):
        return torch.stack((-0.3 * x[..., 1], 0.2 * x[..., 0], torch.sin(x[..., 0])), -1)

    def step(self, x, u):
        return ControlAffineDynamics.step(self, x, u)


def test_unicycle_f_g_step_hand_values():
    dyn = Unicycle(dt=0.05)
    x = torch.tensor([1.0, -2.0, math.pi / 3], dtype=D)
    u = torch.tensor([2.0, -0.5], dtype=D)
    G = dyn.G(x)
    expected_G = torch.tensor([[0.5, 0.0], [math.sqrt(3) / 2, 0.0], [0.0, 1.0]], dtype=D)
    torch.testing.assert_close(G, expected_G)
    torch.testing.assert_close(dyn.f(x), torch.zeros(3, dtype=D))
    expected = torch.tensor([1.0 + 2 * 0.5 * 0.05, -2.0 + 2 * math.sqrt(3) / 2 * 0.05, math.pi / 3 - 0.025], dtype=D)
    torch.testing.assert_close(dyn.step(x, u), expected)
    # The written-out step equals the generic Euler step x + (f + G u) dt on a batch.
    xb, ub = torch.randn(4, 5, 3, dtype=D), torch.randn(4, 5, 2, dtype=D)
    torch.testing.assert_close(dyn.step(xb, ub), ControlAffineDynamics.step(dyn, xb, ub))
    assert dyn.speed(x, u).item() == 2.0
    assert dyn.G(xb).shape == (4, 5, 3, 2)


def test_single_integrator_hand_values():
    dyn = SingleIntegrator2D(dt=0.1)
    x, u = torch.tensor([1.0, 2.0], dtype=D), torch.tensor([3.0, -4.0], dtype=D)
    torch.testing.assert_close(dyn.step(x, u), torch.tensor([1.3, 1.6], dtype=D))
    torch.testing.assert_close(dyn.speed(x, u), torch.tensor(5.0, dtype=D))
    xb, ub = torch.randn(7, 2, dtype=D), torch.randn(7, 2, dtype=D)
    torch.testing.assert_close(dyn.step(xb, ub), ControlAffineDynamics.step(dyn, xb, ub))


@pytest.mark.parametrize("dyn", [Unicycle(), SingleIntegrator2D(), _DriftUnicycle()], ids=lambda d: type(d).__name__)
def test_circle_analytic_derivatives_match_autograd(dyn):
    gen = torch.Generator().manual_seed(0)
    obs = CircleObstacles(torch.tensor([[2.2, 2.0], [0.0, 1.0], [-1.0, 0.5]]), torch.tensor([0.5, 0.3, 0.7])).double()
    x = torch.randn(5, 4, dyn.state_dim, generator=gen, dtype=D) * 2
    h_a, dh_a = obs.jacobian(x)
    h_g, dh_g = Barrier.jacobian(obs, x)  # the autograd default of the base class
    torch.testing.assert_close(h_a, h_g)
    torch.testing.assert_close(dh_a, dh_g)
    lie_a = obs.lie_derivatives(x, dyn)
    lie_g = Barrier.lie_derivatives(obs, x, dyn)
    for a, g in zip(lie_a, lie_g):
        torch.testing.assert_close(a, g)
    assert lie_a[2].shape == (5, 4, 3, dyn.control_dim)
    if isinstance(dyn, _DriftUnicycle):
        assert lie_a[1].abs().max() > 0.1  # the drift really enters L_f h


def test_autograd_lie_derivatives_keep_the_graph():
    # Second derivatives through the autograd path equal those of the analytic path.
    obs = CircleObstacles([[2.2, 2.0]], [0.5]).double()
    dyn = Unicycle()
    x = torch.tensor([[1.0, 0.5, 0.3], [0.2, 2.5, -1.0]], dtype=D, requires_grad=True)
    (ga,) = torch.autograd.grad(obs.lie_derivatives(x, dyn)[2].sum(), x)
    (gg,) = torch.autograd.grad(Barrier.lie_derivatives(obs, x, dyn)[2].sum(), x)
    torch.testing.assert_close(ga, gg)
    assert ga.abs().max() > 0
    with torch.no_grad():  # also usable without grad mode
        h, dh = Barrier.jacobian(obs, x)
    assert not dh.requires_grad and dh.shape == (2, 1, 3)


def test_circle_hand_values_and_validation():
    obs = CircleObstacles([[2.2, 2.0], [0.0, 0.0]], [0.5, 1.0])
    h = obs(torch.tensor([2.2, 1.0, 0.0]))
    torch.testing.assert_close(h, torch.tensor([1.0 - 0.25, 2.2**2 + 1.0 - 1.0]))
    with pytest.raises(ValueError, match=r"centers: expected shape \(N, 2\)"):
        CircleObstacles([1.0, 2.0], [0.5])
    with pytest.raises(ValueError, match=r"radii: expected shape \(1,\)"):
        CircleObstacles([[1.0, 2.0]], [0.5, 0.2])
    with pytest.raises(ValueError, match="radii: expected all > 0"):
        CircleObstacles([[1.0, 2.0]], [0.0])
    with pytest.raises(ValueError, match="expected finite"):
        CircleObstacles([[float("nan"), 2.0]], [0.5])


def test_goal_cost_and_collision_penalty():
    dyn = Unicycle()
    cost = GoalCost(torch.tensor([4.0, 4.0]), v_des=2.0)
    x = torch.tensor([[1.0, 2.0, 0.3], [4.0, 4.0, 0.0]])
    u = torch.tensor([[0.5, 1.0], [2.0, -3.0]])
    # 10 * (3^2 + 2^2) + (2 - 0.5)^2 and 0.
    torch.testing.assert_close(cost(x, u, dyn), torch.tensor([130.0 + 2.25, 0.0]))
    pen = CollisionPenalty(CircleObstacles([[2.2, 2.0]], [0.5]))
    torch.testing.assert_close(pen(torch.tensor([[2.2, 2.1, 0.0], [2.2, 2.6, 0.0], [0.0, 0.0, 0.0]])), torch.tensor([1e4, 0.0, 0.0]))
    with pytest.raises(ValueError, match=r"goal: expected a finite tensor of shape \(2,\)"):
        GoalCost([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="w_pos: expected a finite float >= 0"):
        GoalCost([1.0, 2.0], w_pos=-1.0)
    with pytest.raises(ValueError, match="dt: expected a finite float > 0"):
        Unicycle(dt=0.0)


def test_goal_cost_zero_weights_one_environment_dtype_and_validation():
    """Zero weights are allowed (each term alone against the formula ``10 ||p_d - p||^2``, ``(v_d - v)^2``), a
    ``(1, 2)`` goal is one environment, the goal is held in the default dtype, and each bad weight is named."""
    dyn = Unicycle()
    x, u = torch.tensor([[1.0, 2.0, 0.3]]), torch.tensor([[0.5, 1.0]])
    torch.testing.assert_close(GoalCost([4.0, 4.0], w_vel=0.0)(x, u, dyn), torch.tensor([130.0]))
    torch.testing.assert_close(GoalCost([4.0, 4.0], w_pos=0.0)(x, u, dyn), torch.tensor([2.25]))
    # the defaults are the paper's v_d = 2, w_pos = 10, w_vel = 1: 10 (4^2 + 4^2) + (2 - 0)^2
    torch.testing.assert_close(GoalCost([4.0, 4.0])(torch.zeros(3), torch.zeros(2), dyn), torch.tensor(324.0))
    one = GoalCost([[4.0, 4.0]])
    assert one.batch_shape == (1,)
    torch.testing.assert_close(one(x[None], u, dyn), torch.tensor([[132.25]]))  # x (E = 1, K = 1, n)
    cost = GoalCost(torch.tensor([4.0, 4.0], dtype=torch.float64))
    assert cost.goal.dtype == torch.get_default_dtype() and cost(x, u, dyn).dtype == x.dtype
    for name, bad in (("w_pos", math.inf), ("w_pos", math.nan), ("w_vel", -1.0), ("w_vel", True), ("w_vel", "1")):
        with pytest.raises(ValueError, match=f"^{name}: expected a finite float >= 0"):
            GoalCost([1.0, 2.0], **{name: bad})
    for bad in (math.inf, math.nan, "2"):
        with pytest.raises(ValueError, match="^v_des: expected a finite float"):
            GoalCost([1.0, 2.0], v_des=bad)
    with pytest.raises(ValueError, match="^weight: expected a finite float >= 0"):
        CollisionPenalty(CircleObstacles([[2.2, 2.0]], [0.5]), weight=math.inf)
