"""Dynamics, barriers and costs against hand values and autograd."""

from __future__ import annotations

import math

import itertools

import pytest
import torch

from torch_mppi_cbf.cbf.barriers import PAD_VALUE, Barrier, BarrierUnion, CircleObstacles, as_time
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


def test_circle_values_on_strided_sample_batches_match_per_state_formula():
    """The barrier flattens the sample dimensions of static obstacles (a view where it can, a copy where it
    cannot): on a rollout-shaped, transposed (non-contiguous) batch and a per-step slice of it, h, its
    Jacobian and its Lie derivatives equal ``||p - o||^2 - r^2`` and its derivatives state by state."""
    from torch_mppi_cbf.dynamics import DoubleIntegrator2D

    obs = CircleObstacles([[2.2, 2.0], [0.0, 1.0], [-1.0, 0.5]], [0.5, 0.3, 0.7]).double()
    gen = torch.Generator().manual_seed(7)
    buf = torch.randn(2, 5, 4, 4, generator=gen, dtype=torch.float64)  # (E, T, K, n) time-major
    for x in (buf.transpose(1, 2), buf[:, 2:3]):  # (E, K, T, n) strided; (E, 1, K, n) one step
        h = obs(x)
        dh = obs.jacobian(x)[1]
        lfh, lgh = obs.lie_derivatives(x, DoubleIntegrator2D())[1:]
        assert h.shape == (*x.shape[:-1], 3) and dh.shape == (*x.shape[:-1], 3, 4)
        for idx in itertools.product(*(range(d) for d in x.shape[:-1])):
            p = x[idx][:2]
            ref = torch.stack([((p - o) ** 2).sum() - r**2 for o, r in zip(obs.centers, obs.radii)])
            torch.testing.assert_close(h[idx], ref, rtol=1e-14, atol=1e-14)
            grad = torch.cat([2.0 * (p - obs.centers), torch.zeros(3, 2, dtype=torch.float64)], -1)
            torch.testing.assert_close(dh[idx], grad, rtol=1e-14, atol=1e-14)
            # double integrator: p' = v (drift), the control enters v only: L_f h = 2 (p - o)^T v, L_g h = 0
            torch.testing.assert_close(lfh[idx], 2.0 * (p - obs.centers) @ x[idx][2:], rtol=1e-13, atol=1e-13)
            assert bool((lgh[idx] == 0).all())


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


class _Wave(Barrier):
    """An autograd-default barrier (no analytic overrides) with closed-form derivatives: ``v = 0.5``,
    ``h_1 = (x_0 - v t)^2 + x_1^2 - 1``, ``h_2 = x_0 x_1 + t^2 x_0``; static (``t`` ignored) if ``moving`` is False."""

    num_constraints = 2

    def __init__(self, moving=True):
        super().__init__()
        self.time_varying = moving

    def forward(self, x, t=None):
        tt = as_time(t, x) if self.time_varying else x.new_zeros(())
        return torch.stack(((x[..., 0] - 0.5 * tt) ** 2 + x[..., 1] ** 2 - 1, x[..., 0] * x[..., 1] + tt**2 * x[..., 0]), -1)


def test_autograd_default_barrier_time_derivative_and_graphs_against_closed_forms():
    """The base class's autograd ``partial_t``, ``jacobian`` and ``lie_derivatives`` against the closed forms
    ``dh/dt = (-2 v (x_0 - v t), 2 t x_0)``, ``dh/dx``; the graph kept (to ``x`` and ``t``) only when asked."""
    wave, dyn = _Wave(), _DriftUnicycle()
    x = torch.tensor([[1.0, 0.5, 0.3], [0.2, -2.5, -1.0]], dtype=D)
    t = 0.7
    dt_ref = torch.stack((-1.0 * (x[:, 0] - 0.35), 2 * t * x[:, 0]), -1)
    ht = wave.partial_t(x, t)
    torch.testing.assert_close(ht, dt_ref, rtol=0, atol=1e-12)  # t in x's dtype (float64)
    assert ht.dtype == D and not ht.requires_grad
    torch.testing.assert_close(wave.partial_t(x), torch.stack((-1.0 * x[:, 0], 0 * x[:, 0]), -1))  # t = None: 0
    dh_ref = torch.stack(
        (torch.stack((2 * (x[:, 0] - 0.35), 2 * x[:, 1], 0 * x[:, 0]), -1), torch.stack((x[:, 1] + t * t, x[:, 0], 0 * x[:, 0]), -1)), -2
    )
    h, dh = wave.jacobian(x, t)
    torch.testing.assert_close(dh, dh_ref)
    assert not dh.requires_grad and not h.requires_grad
    _, lfh, lgh = wave.lie_derivatives(x, dyn, t)
    torch.testing.assert_close(lfh, (dh_ref @ dyn.f(x)[..., None])[..., 0] + dt_ref)
    torch.testing.assert_close(lgh, dh_ref @ dyn.G(x))
    # graphs: d/dx0 of sum_j dh_j/dt = -2 v + 2 t; d/dt of it = 2 v^2 + 2 x_0; d/dx of sum dh = (3, 3, 0)
    xg = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(wave.partial_t(xg, t).sum(), xg)
    torch.testing.assert_close(g[:, 0], torch.full((2,), -1.0 + 2 * t, dtype=D))
    tg = torch.tensor(t, dtype=D, requires_grad=True)
    (gt,) = torch.autograd.grad(wave.partial_t(x, tg).sum(), tg)
    torch.testing.assert_close(gt, (0.5 + 2 * x[:, 0]).sum())
    (gx,) = torch.autograd.grad(wave.jacobian(xg, t)[1].sum(), xg)
    torch.testing.assert_close(gx, torch.tensor([[3.0, 3.0, 0.0]] * 2, dtype=D))
    # a static barrier: dh/dt = 0 of shape (..., J), also for two batch dimensions
    xs = torch.randn(2, 3, 3, dtype=D)
    assert torch.equal(_Wave(moving=False).partial_t(xs, t), torch.zeros(2, 3, 2, dtype=D))
    assert repr(_Wave()) == "_Wave(J=2, time-varying)" and repr(_Wave(moving=False)) == "_Wave(J=2)"


def test_padded_moving_environment_batch_against_each_scene_alone():
    """A per-environment batch (E = 2, N = 3; scene 1's middle row a padding row) of moving circles against each
    scene built alone from its real rows: ``h``, ``dh/dx``, ``dh/dt``, the Lie derivatives and the high-order CBF
    terms; a padding row is ``PAD_VALUE`` with zero derivatives; states ``(E, n)`` as well as ``(E, K, n)``."""
    from torch_mppi_cbf.dynamics import DoubleIntegrator2D

    centers = torch.tensor([[[2.0, 1.0], [0.0, 3.0], [-1.0, -1.0]], [[1.0, -2.0], [9.0, 9.0], [3.0, 3.0]]], dtype=D)
    radii = torch.tensor([[0.5, 0.7, 0.3], [0.4, 0.0, 0.6]], dtype=D)
    vel = torch.tensor([[[0.3, 0.0], [0.0, -0.2], [0.1, 0.1]], [[-0.4, 0.2], [1.0, 1.0], [0.0, 0.5]]], dtype=D)
    mask = torch.tensor([[True, True, True], [True, False, True]])
    obs = CircleObstacles(centers, radii, velocities=vel, mask=mask).double()
    assert obs.batch_shape == (2,) and obs.num_constraints == 3
    x = torch.randn(2, 4, 4, generator=torch.Generator().manual_seed(1), dtype=D) * 2
    t, dyn, gain = 0.6, DoubleIntegrator2D(), torch.tensor(1.5, dtype=D)
    h, (_, dh), ht = obs(x, t), obs.jacobian(x, t), obs.partial_t(x, t)
    lie, hocbf = obs.lie_derivatives(x, dyn, t), obs.hocbf_terms(x, dyn, t, gain)
    lie3 = obs.lie_derivatives(x[..., :3], Unicycle(), t)  # a drift-free model: the drift term is the motion's alone
    torch.testing.assert_close(obs(x[:, 0], t), h[:, 0])  # one state per environment, (E, n)
    for e in range(2):
        m = mask[e]
        alone = CircleObstacles(centers[e, m], radii[e, m], velocities=vel[e, m]).double()
        xe = x[e]
        torch.testing.assert_close(h[e][:, m], alone(xe, t))
        torch.testing.assert_close(dh[e][:, m], alone.jacobian(xe, t)[1])
        torch.testing.assert_close(ht[e][:, m], alone.partial_t(xe, t))
        for got, ref in zip(lie, alone.lie_derivatives(xe, dyn, t)):
            torch.testing.assert_close(got[e][:, m], ref)
        for got, ref in zip(lie3, alone.lie_derivatives(xe[..., :3], Unicycle(), t)):
            torch.testing.assert_close(got[e][:, m], ref)
        for got, ref in zip(hocbf, alone.hocbf_terms(xe, dyn, t, gain)):
            torch.testing.assert_close(got[e][:, m], ref)
    pad = ~mask[1]
    for value in (h[1][:, pad], lie[0][1][:, pad], hocbf[0][1][:, pad], hocbf[1][1][:, pad]):
        assert value.shape == (4, 1) and torch.all(value == PAD_VALUE)
    for deriv in (dh, ht, lie[1], lie[2], lie3[1], lie3[2], hocbf[2], hocbf[3]):  # (E, K, J) or (E, K, J, n | m)
        assert deriv.shape[:3] == (2, 4, 3) and deriv.dim() <= 4 and torch.all(deriv[1][:, pad] == 0)
        assert deriv[1][:, ~pad].abs().amax() > 0 or deriv is lie[2]  # L_g h = 0 for the double integrator (G_p = 0)


def test_circle_dtype_names_mask_and_union_against_its_parts():
    """Parameters held in the default dtype; each bad argument named; a union's rows and derivatives are its
    parts' stacked, and its validation (empty, not a Barrier, different environment batches)."""
    obs = CircleObstacles(torch.tensor([[1.0, 2.0]], dtype=D), torch.tensor([0.5], dtype=D), velocities=torch.tensor([[0.1, 0.0]], dtype=D))
    assert obs.centers.dtype == obs.radii.dtype == obs.velocities.dtype == torch.get_default_dtype()
    good = dict(centers=[[1.0, 2.0]], radii=[0.5], velocities=[[0.0, 1.0]])
    for name in good:
        with pytest.raises(ValueError, match=f"^{name}: expected a tensor of numbers"):
            CircleObstacles(**(good | {name: [["a", "b"]] if name != "radii" else ["a"]}))
    with pytest.raises(ValueError, match=r"^centers: expected shape \(N, 2\)"):
        CircleObstacles([[1.0, 2.0, 3.0]], [0.5])
    for mask in ([1.0], [True, True]):
        with pytest.raises(ValueError, match="^mask: expected a bool tensor of shape"):
            CircleObstacles([[1.0, 2.0]], [0.5], mask=mask)
    static = CircleObstacles([[0.0, 0.0], [1.0, 1.0]], [0.5, 0.5])
    assert torch.equal(static.partial_t(torch.zeros(2, 3, 3), 0.5), torch.zeros(2, 3, 2))
    moving = CircleObstacles([[[0.0, 0.0]], [[1.0, 1.0]]], [[0.5], [0.3]], velocities=[[[1.0, 0.0]], [[0.0, -1.0]]]).double()
    fixed = CircleObstacles([[[2.0, 0.0], [0.0, 2.0]], [[-1.0, 0.0], [3.0, 1.0]]], [[0.5, 0.4], [0.3, 0.2]]).double()
    union = BarrierUnion([moving, fixed])
    assert (union.num_constraints, union.time_varying, union.batch_shape, union.position_only) == (3, True, (2,), True)
    assert repr(union).startswith("BarrierUnion(\n  J=3, time-varying, batch_shape=(2,)")
    x, t, dyn = torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(2), dtype=D), 0.6, _DriftUnicycle()
    assert torch.equal(union(x, t), torch.cat((moving(x, t), fixed(x, t)), -1))
    assert torch.equal(union.partial_t(x, t), torch.cat((moving.partial_t(x, t), torch.zeros(2, 4, 2, dtype=D)), -1))
    for xs in (x, x[:, 0]):  # states (E, K, n) and (E, n)
        for got, a, b, dim in zip(union.jacobian(xs, t), moving.jacobian(xs, t), fixed.jacobian(xs, t), (-1, -2)):
            assert torch.equal(got, torch.cat((a, b), dim))
        lie = (union.lie_derivatives(xs, dyn, t), moving.lie_derivatives(xs, dyn, t), fixed.lie_derivatives(xs, dyn, t))
        for got, a, b, dim in zip(*lie, (-1, -1, -2)):
            assert torch.equal(got, torch.cat((a, b), dim))
    with pytest.raises(ValueError, match="^barriers: expected at least one Barrier, got none$"):
        BarrierUnion([])
    with pytest.raises(ValueError, match=r"^barriers\[1\]: expected a Barrier, got int$"):
        BarrierUnion([moving, 3])
    with pytest.raises(ValueError, match=r"^barriers: expected one batch_shape for all parts, got \[\(\), \(2,\)\]$"):
        BarrierUnion([static, moving])
