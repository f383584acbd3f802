"""The shared seam: the stochastic plant, time-varying and per-environment barriers, condition rows, limits."""

from __future__ import annotations

import math

import pytest
import torch

from torch_mppi_cbf import CircleObstacles, GoalCost, MPPICBF, Scenario, ShieldedMPPI, Unicycle, MPPI, run_episode
from torch_mppi_cbf.cbf.barriers import Barrier, BarrierUnion
from torch_mppi_cbf.cbf.conditions import continuous_rows, discrete_rows, limit_rows
from torch_mppi_cbf.dynamics import SingleIntegrator2D
from torch_mppi_cbf.sim.plant import Plant, plant_seed

D = torch.float64


def test_plant_is_the_euler_maruyama_step_with_its_own_generator():
    dyn = Unicycle(dt=0.1)
    x = torch.tensor([0.3, -0.2, 0.7], dtype=D)
    u = torch.tensor([1.0, 0.5], dtype=D)
    torch.testing.assert_close(Plant(dyn, 0.0).step(x, u), dyn.step(x, u))
    p = Plant(dyn, [0.5, 2.0], seed=7)
    w = torch.randn(2, generator=torch.Generator().manual_seed(7), dtype=D) * torch.tensor([0.5, 2.0], dtype=D)
    torch.testing.assert_close(p.step(x, u), dyn.step(x, u + w))  # x' = x + (f + G (u + w)) dt
    # Statistics of w: N(0, diag(sigma^2)), independent of the global and of the controller's generators.
    torch.manual_seed(0)
    ws = Plant(dyn, [0.5, 2.0], seed=1).noise((20000,), x)
    torch.testing.assert_close(ws.std(0), torch.tensor([0.5, 2.0], dtype=D), rtol=0.03, atol=0)
    assert float(ws.mean(0).abs().max()) < 0.05
    assert plant_seed(3) != 3 and plant_seed(3) == plant_seed(3)


def test_plant_of_environments_draws_each_from_its_own_generator_and_saturates():
    """``envs=E``: environment ``e`` draws from its own generator with its own sigma (none drawn for a
    deterministic one), exactly the draws of a one-environment plant of that seed, whatever runs beside it."""
    dyn = Unicycle(dt=0.1)
    x = torch.tensor([[0.3, -0.2, 0.7], [1.0, 2.0, -0.3], [0.0, 0.0, 0.0]], dtype=D)
    u = torch.tensor([[1.0, 0.5], [3.0, -2.0], [0.5, 0.0]], dtype=D)
    sig = [[0.5, 2.0], [0.0, 0.0], [1.0, 0.1]]
    plant = Plant(dyn, sig, seed=[7, 8, 9], envs=3, u_min=[-1.0, -1.0], u_max=[2.0, 1.0])
    alone = [Plant(dyn, s, seed=k, u_min=[-1.0, -1.0], u_max=[2.0, 1.0]) for s, k in zip(sig, (7, 8, 9))]
    for _ in range(3):  # several steps: the generators advance independently
        got = plant.step(x, u)
        for e, p in enumerate(alone):
            assert torch.equal(got[e], p.step(x[e], u[e])), e
    assert torch.equal(plant.saturate(u), torch.tensor([[1.0, 0.5], [2.0, -1.0], [0.5, 0.0]], dtype=D))
    assert plant.disturbance == ((0.5, 2.0), (0.0, 0.0), (1.0, 0.1)) and plant.stochastic
    assert torch.equal(plant.noise((3,), x)[1], torch.zeros(2, dtype=D))  # deterministic environment
    same = Plant(dyn, 0.5, seed=[1, 1], envs=2).noise((2, 4), x)  # one number for every environment
    assert same.shape == (2, 4, 2) and torch.equal(same[0], same[1])
    with pytest.raises(ValueError, match=r"shape: expected the environment dimension 3 first"):
        plant.noise((2,), x)
    with pytest.raises(ValueError, match=r"seed: expected 3 seeds"):
        Plant(dyn, sig, seed=[1, 2], envs=3)
    with pytest.raises(ValueError, match=r"disturbance: expected 3 rows"):
        Plant(dyn, sig[:2], envs=3)
    with pytest.raises(ValueError, match=r"envs: expected a positive integer"):
        Plant(dyn, envs=0)


@pytest.mark.parametrize("bad, match", [(-0.1, r"disturbance\[0\]: expected a finite number >= 0"),
                                        ([1.0], "expected a number or 2 numbers"),
                                        (float("nan"), r"disturbance\[0\]"), ("x", "expected a number or a list")])
def test_disturbance_validation(bad, match):
    with pytest.raises(ValueError, match=match):
        Plant(Unicycle(), bad)
    with pytest.raises(ValueError, match="Scenario field 'disturbance'"):
        Scenario(start=(0, 0, 0), goal=(4, 4), obstacles=[(2, 2, 0.5)], disturbance=bad)


def test_episode_with_disturbance_is_reproducible_and_differs_from_deterministic():
    sc = Scenario.builtin("single")
    noisy = Scenario.from_dict({**sc.to_dict(), "disturbance": 1.0})
    assert noisy.disturbance == (1.0, 1.0) and Scenario.from_dict(noisy.to_dict()) == noisy
    ctrl = MPPI(sc.dynamics(), sc.cost(), sc.barrier(), num_samples=16, horizon=5, seed=0)
    a = run_episode(ctrl, noisy, max_steps=8, seed=3)
    b = run_episode(ctrl, noisy, max_steps=8, seed=3)
    c = run_episode(ctrl, sc, max_steps=8, seed=3)
    assert torch.equal(a.states, b.states) and torch.equal(a.actions, b.actions)
    assert torch.equal(a.actions[0], c.actions[0])  # the controller's draws are unchanged by the plant's
    assert not torch.allclose(a.states[1:], c.states[1:])


class _AutogradCircle(Barrier):
    """The moving circle written plainly, derivatives by the base class's autograd."""

    time_varying = True
    num_constraints = 2

    def __init__(self, centers, radii, velocities):
        super().__init__()
        self.c, self.r, self.v = (torch.as_tensor(t, dtype=D) for t in (centers, radii, velocities))

    def forward(self, x, t=None):
        t = torch.as_tensor(0.0 if t is None else t, dtype=x.dtype)
        o = self.c + self.v * t.reshape(*t.shape, 1, 1)
        return ((x[..., None, :2] - o) ** 2).sum(-1) - self.r**2


def test_moving_circles_analytic_derivatives_match_autograd():
    args = ([[1.0, 0.5], [-0.5, 2.0]], [0.3, 0.6], [[0.4, -0.2], [0.0, 1.0]])
    fast = CircleObstacles(*args[:2], velocities=args[2]).double()
    ref = _AutogradCircle(*args)
    x = torch.randn(5, 4, 3, dtype=D)
    t = torch.rand(5, 4, dtype=D) * 3
    dyn = Unicycle()
    torch.testing.assert_close(fast(x, t), ref(x, t))
    for a, b in zip(fast.jacobian(x, t), ref.jacobian(x, t)):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(fast.partial_t(x, t), ref.partial_t(x, t))
    for a, b in zip(fast.lie_derivatives(x, dyn, t), ref.lie_derivatives(x, dyn, t)):
        torch.testing.assert_close(a, b)
    # finite difference in t of h at fixed x
    e = 1e-6
    torch.testing.assert_close(fast.partial_t(x, t), (fast(x, t + e) - fast(x, t - e)) / (2 * e), rtol=1e-6, atol=1e-6)
    assert float(fast.partial_t(x, t).abs().min()) > 0  # really time-varying


def test_per_environment_circles_and_padding():
    centers = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[2.0, 2.0], [9.0, 9.0]]])
    radii = torch.tensor([[0.5, 0.5], [1.0, 1.0]])
    mask = torch.tensor([[True, True], [True, False]])
    obs = CircleObstacles(centers, radii, mask=mask)
    assert obs.batch_shape == (2,)
    x = torch.randn(2, 7, 3)
    h = obs(x)
    for e in range(2):
        ref = CircleObstacles(centers[e], radii[e])(x[e])
        torch.testing.assert_close(h[e, :, 0], ref[:, 0])
    assert bool((h[1, :, 1] == 1e6).all())  # padding never binds
    _, lfh, lgh = obs.lie_derivatives(x, Unicycle())
    assert bool((lgh[1, :, 1] == 0).all())
    with pytest.raises(ValueError, match="leading environment dimension"):
        obs(torch.zeros(3))


def test_union_stacks_rows():
    a = CircleObstacles([[0.0, 0.0]], [1.0])
    b = CircleObstacles([[3.0, 0.0], [0.0, 3.0]], [1.0, 1.0], velocities=[[1.0, 0.0], [0.0, 0.0]])
    u = BarrierUnion([a, b])
    x, t = torch.randn(6, 3), torch.tensor(0.7)
    assert u.time_varying and u.num_constraints == 3
    torch.testing.assert_close(u(x, t), torch.cat((a(x), b(x, t)), -1))
    parts = [a.lie_derivatives(x, Unicycle(), t), b.lie_derivatives(x, Unicycle(), t)]
    for k, got in enumerate(u.lie_derivatives(x, Unicycle(), t)):
        torch.testing.assert_close(got, torch.cat([p[k] for p in parts], -2 if k == 2 else -1))
    with pytest.raises(ValueError, match="barriers: expected at least one"):
        BarrierUnion([])


def test_time_varying_rows_by_hand():
    """dh/dt enters the continuous condition; the discrete one evaluates h at t + dt."""
    dyn = SingleIntegrator2D(dt=0.1)
    obs = CircleObstacles([[1.0, 0.0]], [0.5], velocities=[[-1.0, 0.0]]).double()
    x, u, t = torch.tensor([0.0, 0.2], dtype=D), torch.tensor([0.3, -0.1], dtype=D), 0.4
    o = torch.tensor([1.0 - t, 0.0], dtype=D)
    h = ((x - o) ** 2).sum() - 0.25
    dhdt = -2 * (x - o) @ torch.tensor([-1.0, 0.0], dtype=D)
    A, b, hh = continuous_rows(obs, dyn, x, u, t, lambda h, x: 2.0 * h)
    torch.testing.assert_close(A[0], 2 * (x - o))
    torch.testing.assert_close(b[0], -2.0 * h - dhdt - A[0] @ u)
    A, b, _ = discrete_rows(obs, dyn, x, u, t, 0.3)
    xp, op = x + 0.1 * u, torch.tensor([1.0 - t - 0.1, 0.0], dtype=D)
    torch.testing.assert_close(A[0], 2 * (xp - op) * 0.1)
    torch.testing.assert_close(b[0], 0.7 * h - (((xp - op) ** 2).sum() - 0.25))


def test_limit_rows_and_controllers_respect_limits():
    u = torch.tensor([[0.5, -1.0]])
    lo, hi = torch.tensor([-1.0, -math.inf]), torch.tensor([1.0, 2.0])
    A, b = limit_rows(u, lo, hi, torch.tensor([0]), torch.tensor([0, 1]))
    torch.testing.assert_close(A[0], torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]]))
    torch.testing.assert_close(b[0], torch.tensor([-1.5, -0.5, -3.0]))  # d >= lo - u, -d >= u - hi
    sc = Scenario.builtin("single")
    x = torch.tensor([1.6, 1.6, 0.6])
    for cls in (MPPI, ShieldedMPPI, MPPICBF):
        ctrl = cls(sc.dynamics(), sc.cost(), sc.barrier(), num_samples=32, horizon=6, seed=0,
                   u_min=[-0.5, -1.0], u_max=[0.8, 1.0], noise_sigma=0.25 * torch.eye(2))
        for _ in range(3):
            a = ctrl(x)
            assert bool((a >= torch.tensor([-0.5, -1.0]) - 1e-7).all() and (a <= torch.tensor([0.8, 1.0]) + 1e-7).all())
        v = ctrl.last.nominal.detach()
        assert bool((v >= torch.tensor([-0.5, -1.0]) - 1e-6).all() and (v <= torch.tensor([0.8, 1.0]) + 1e-6).all())
    with pytest.raises(ValueError, match="u_min, u_max: expected u_min <= u_max"):
        MPPI(sc.dynamics(), sc.cost(), sc.barrier(), u_min=[1.0, 0.0], u_max=[0.0, 1.0])
    with pytest.raises(ValueError, match=r"u_max: expected shape \(2,\)"):
        MPPI(sc.dynamics(), sc.cost(), sc.barrier(), u_max=[1.0, 0.0, 2.0])


def test_controller_clock_and_time_argument():
    obs = CircleObstacles([[1.0, 0.0]], [0.4], velocities=[[0.0, 1.0]])
    ctrl = MPPICBF(Unicycle(), GoalCost([2.0, 0.0]), obs, num_samples=16, horizon=4, seed=0)
    x = torch.zeros(3)
    ctrl(x)
    assert float(ctrl.clock) == pytest.approx(0.05) and float(ctrl.last.time) == 0.0
    ctrl(x, t=2.0)
    assert float(ctrl.clock) == pytest.approx(2.05)
    ctrl.reset()
    assert float(ctrl.clock) == 0.0
    # the rows of horizon step k are those of the obstacle at t + k dt (alpha = 5: there they bind)
    a = MPPICBF(Unicycle(), GoalCost([2.0, 0.0]), obs, num_samples=16, horizon=4, seed=0, alpha=5.0)
    b = MPPICBF(Unicycle(), GoalCost([2.0, 0.0]), obs, num_samples=16, horizon=4, seed=0, alpha=5.0)
    ua, ub = a(x, t=0.0), b(x, t=0.5)
    assert not torch.allclose(ua, ub)
    with pytest.raises(ValueError, match="t: expected a finite time"):
        a(x, t=float("inf"))


def test_hocbf_autograd_of_a_moving_autograd_barrier_matches_the_analytic_circles():
    """The default partial_t keeps the graph to t, so the high-order rows of a barrier known only by
    its forward contain d^2 h / dt^2 (here 2 ||v_o||^2): the autograd path equals the analytic circles."""
    from torch_mppi_cbf.cbf.conditions import LinearClassK, hocbf_autograd
    from torch_mppi_cbf.dynamics import DoubleIntegrator2D

    args = ([[1.0, 0.5], [-0.5, 2.0]], [0.3, 0.6], [[0.4, -0.2], [0.0, 1.0]])
    dyn = DoubleIntegrator2D().double()
    x, u, t = torch.randn(6, 4, dtype=D), torch.randn(6, 2, dtype=D), torch.rand(6, dtype=D)
    k = LinearClassK(torch.tensor(1.3, dtype=D))
    ref = CircleObstacles(*args[:2], velocities=args[2]).double().hocbf_terms(x, dyn, t, k.gain)
    got = hocbf_autograd(_AutogradCircle(*args), dyn, x, u, t, k)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b)
