"""The stopping-distance barrier (torch_mppi_cbf.cbf.stopping): values against closed forms, derivatives against
finite differences, the clearances against the shapes' geometry, the feasibility guarantee of the braking input,
moving and live obstacles, the controllers, the collision penalty's semantics and the argument checks."""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from helpers import finite_difference_jacobian as _fd, run_script

from torch_mppi_cbf import (
    MPPI,
    MPPICBF,
    BarrierUnion,
    BoxObstacles,
    CircleObstacles,
    DoubleIntegrator2D,
    DynamicUnicycle,
    EllipseObstacles,
    FilteredMPPI,
    FunctionDynamics,
    GoalCost,
    KinematicBicycle,
    ShieldedMPPI,
    SingleIntegrator2D,
    StoppingDistance,
    Unicycle,
    Walls,
)
from torch_mppi_cbf.cbf.barriers import PAD_VALUE, Barrier
from torch_mppi_cbf.cbf.conditions import lie_derivatives
from torch_mppi_cbf.cbf.shapes import box_signed_distance, ellipse_signed_distance
from torch_mppi_cbf.cbf.stopping import clearance
from torch_mppi_cbf.costs import CollisionPenalty

DT = torch.float64
A_MAX = 2.0


def _circles(moving):
    return CircleObstacles([[3.0, 0.5], [-2.0, 2.0]], [1.0, 0.6], velocities=[[0.5, -0.3], [0.0, 0.4]] if moving else None)


def _ellipses(moving):
    return EllipseObstacles([[0.0, 0.0], [2.0, 2.5]], [[2.0, 0.5], [0.7, 1.2]], [0.4, -1.0],
                            velocities=[[1.0, 0.5], [-0.2, 0.0]] if moving else None)


def _boxes(moving):
    return BoxObstacles([[0.0, 0.0], [2.0, 1.0]], [[2.0, 1.0], [0.5, 1.5]], [0.0, 0.7],
                        velocities=[[0.5, 0.0], [0.0, -1.0]] if moving else None)


def _walls(moving):
    return Walls([[0.0, 3.0], [-3.0, 0.0]], [[0.0, -2.0], [1.0, 0.5]], velocities=[[0.1, -0.4], [0.3, 0.0]] if moving else None)


SHAPES = {"circles": _circles, "ellipses": _ellipses, "boxes": _boxes, "walls": _walls}
MODELS = {
    "double_integrator": DoubleIntegrator2D,
    "dynamic_unicycle": DynamicUnicycle,
    "bicycle_rear": lambda: KinematicBicycle(speed_state=True, wheelbase=0.5),
    "bicycle_center": lambda: KinematicBicycle(speed_state=True, wheelbase=5.0, reference="center"),
}


def _states(dyn, n=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, dyn.state_dim, generator=g, dtype=DT) * 10.0 - 5.0
    return x, torch.rand(n, generator=g, dtype=DT) * 2.0


def _outside(shape, x, t, margin=0.05):
    """States at least ``margin`` outside every obstacle, away from the kinks of the box distance."""
    d = clearance(shape, x, t)[0]
    return (d > margin).all(-1)



def test_value_matches_the_closed_form_for_a_circle_and_a_moving_ellipse():
    bar = StoppingDistance(CircleObstacles([[3.0, 0.0]], [1.0]), DoubleIntegrator2D(), a_max=A_MAX, eps=0.01).double()
    x = torch.tensor([[0.0, 0.0, 1.5, 0.0], [0.0, 0.0, -1.0, 0.0], [3.0, 2.0, 0.0, -3.0]], dtype=DT)
    root = math.sqrt(2 * A_MAX * 0.01)
    s = lambda d: math.sqrt(2 * A_MAX * (d + 0.01)) - root  # noqa: E731
    # d = 2 approaching at 1.5; d = 2 receding at 1; d = 1 (above the centre) approaching at 3
    want = torch.tensor([[s(2.0) - 1.5], [s(2.0) + 1.0], [s(1.0) - 3.0]], dtype=DT)
    torch.testing.assert_close(bar(x), want, rtol=0, atol=1e-12)
    # inside: the linear continuation (a / sqrt(2 a eps)) d
    inside = torch.tensor([3.5, 0.0, 0.0, 0.0], dtype=DT)
    torch.testing.assert_close(bar(inside), torch.tensor([A_MAX / root * -0.5], dtype=DT), rtol=0, atol=1e-12)
    # a car behind a moving ellipse on its axis: d = 10 - 2.5, closing at 25 - 20
    car = EllipseObstacles([[10.0, 0.0]], [[2.5, 1.0]], velocities=[[20.0, 0.0]])
    bar = StoppingDistance(car, KinematicBicycle(speed_state=True, wheelbase=5.0, reference="center"), a_max=5.0, eps=1e-9).double()
    x = torch.tensor([0.0, 0.0, 0.0, 25.0], dtype=DT)
    want = math.sqrt(2 * 5.0 * (7.5 + 1e-9)) - math.sqrt(2 * 5.0 * 1e-9) - 5.0
    torch.testing.assert_close(bar(x), torch.tensor([want], dtype=DT), rtol=0, atol=1e-9)
    # at t = 1 s the ellipse is 20 m further (the state's position fixed)
    want1 = math.sqrt(2 * 5.0 * (27.5 + 1e-9)) - math.sqrt(2 * 5.0 * 1e-9) - 5.0
    torch.testing.assert_close(bar(x, 1.0), torch.tensor([want1], dtype=DT), rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_clearance_is_the_euclidean_distance_of_each_shape(name):
    previous = torch.get_default_dtype()
    torch.set_default_dtype(DT)  # the walls' normals normalised in float64
    try:
        shape = SHAPES[name](False)
    finally:
        torch.set_default_dtype(previous)
    g = torch.Generator().manual_seed(1)
    p = torch.rand(2000, 2, generator=g, dtype=DT) * 12.0 - 6.0
    d, grad, H, _ = clearance(shape, p)
    off = p[:, None, :] - shape.centers
    if name == "circles":
        want = torch.linalg.vector_norm(off, dim=-1) - shape.radii
    elif name == "walls":
        want = (off * shape.normals).sum(-1)
    else:
        c, s = shape.angles.cos(), shape.angles.sin()
        local = torch.stack((c * off[..., 0] + s * off[..., 1], -s * off[..., 0] + c * off[..., 1]), -1)
        fn = box_signed_distance if name == "boxes" else ellipse_signed_distance
        want = fn(local, shape.half_extents) if name == "boxes" else fn(local, shape.half_extents, iters=30)
    out = want > 1e-3
    torch.testing.assert_close(d[out], want[out], rtol=0, atol=1e-9)
    torch.testing.assert_close(torch.linalg.vector_norm(grad, dim=-1)[out], torch.ones_like(d[out]), rtol=0, atol=1e-9)
    # outside a convex obstacle the distance is convex: H positive semi-definite
    assert bool((torch.linalg.eigvalsh(H)[out] >= -1e-9).all())


@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving"])
@pytest.mark.parametrize("model", sorted(MODELS))
@pytest.mark.parametrize("name", sorted(SHAPES))
def test_derivatives_match_finite_differences(name, model, moving):
    dyn = MODELS[model]()
    shape = SHAPES[name](moving)
    bar = StoppingDistance(shape, dyn, a_max=A_MAX).double()
    x, t = _states(dyn)
    keep = _outside(bar.obstacles, x, t)
    x, t = x[keep], t[keep]
    _check_derivatives(bar, dyn, x, t)


def _check_derivatives(bar, dyn, x, t, flow_step: float = 1e-6) -> None:
    """``h``, ``dh/dx`` and ``dh/dt`` against finite differences, and the Lie derivatives along the model's flow:
    ``dh/dt + L_f h + L_g h u = d/dtau h(x + tau F(x, u), t + tau)`` (central differences of ``flow_step``)."""
    h, dh = bar.jacobian(x, t)
    torch.testing.assert_close(h, bar(x, t), rtol=0, atol=1e-12)
    torch.testing.assert_close(dh, _fd(lambda z: bar(z, t), x), rtol=1e-5, atol=1e-5)
    eps = 1e-6
    torch.testing.assert_close(bar.partial_t(x, t), (bar(x, t + eps) - bar(x, t - eps)) / (2 * eps), rtol=1e-5, atol=1e-5)
    u = torch.randn(x.shape[0], 2, generator=torch.Generator().manual_seed(2), dtype=DT)
    hh, drift, lgh = lie_derivatives(bar, dyn, x, u, t)
    F = dyn.rate(x, u) if hasattr(dyn, "rate") else dyn.f(x) + (dyn.G(x) @ u.unsqueeze(-1)).squeeze(-1)
    e = flow_step
    flow = (bar(x + e * F, t + e) - bar(x - e * F, t - e)) / (2 * e)
    torch.testing.assert_close(drift + (lgh @ u.unsqueeze(-1)).squeeze(-1), flow, rtol=1e-5, atol=1e-5)


def _braking_rows(bar, dyn, x, t):
    """``h``, ``dh/dt + L_f h`` and ``L_g h`` (the model's parts around ``u = 0``)."""
    h, drift, lgh = lie_derivatives(bar, dyn, x, torch.zeros(*x.shape[:-1], 2, dtype=x.dtype), t)
    return h, drift, lgh


@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving"])
@pytest.mark.parametrize("name", sorted(SHAPES))
def test_braking_at_the_limit_satisfies_the_condition_of_the_double_integrator(name, moving):
    """The guarantee: from every state with h_j >= 0 the input a_max grad d_j (within |u_i| <= a_max) gives
    dh_j/dt >= 0 >= -alpha h_j (the condition of that row is feasible within the limits)."""
    dyn = DoubleIntegrator2D()
    bar = StoppingDistance(SHAPES[name](moving), dyn, a_max=A_MAX).double()
    x, t = _states(dyn, n=20000, seed=3)
    x[:, 2:] *= 0.6  # speeds up to 3 m/s: a good share of states on both sides of h = 0
    h, drift, lgh = _braking_rows(bar, dyn, x, t)
    grad = clearance(bar.obstacles, x, t)[1]  # (S, J, 2)
    u = A_MAX * grad
    assert bool((u.abs() <= A_MAX + 1e-12).all())
    rate = drift + (lgh * u).sum(-1)
    safe = h >= 0
    assert 0.2 < safe.double().mean() < 0.95  # the check covers both sides
    assert bool((rate[safe] >= -1e-9).all()), float(rate[safe].min())


def test_braking_along_the_heading_holds_for_car_following_and_not_for_an_oblique_approach():
    car = EllipseObstacles([[20.0, 0.0]], [[2.5, 1.0]], velocities=[[15.0, 0.0]])
    for dyn in (DynamicUnicycle(), KinematicBicycle(dt=0.2, speed_state=True, wheelbase=5.0, reference="center")):
        bar = StoppingDistance(car, dyn, a_max=5.0).double()
        g = torch.Generator().manual_seed(4)
        n = 5000
        # in the lane behind the car (heading along its axis), gaps 0.5 to 40 m, speeds 0 to 40 m/s
        x = torch.stack((17.5 - 0.5 - 40 * torch.rand(n, generator=g, dtype=DT), torch.zeros(n, dtype=DT),
                         torch.zeros(n, dtype=DT), 40 * torch.rand(n, generator=g, dtype=DT)), -1)
        t = torch.zeros(n, dtype=DT)
        h, drift, lgh = _braking_rows(bar, dyn, x, t)
        u = torch.tensor([-5.0, 0.0], dtype=DT)  # full braking, no steering
        rate = drift + (lgh @ u).squeeze(-1) if lgh.dim() == 2 else drift + (lgh @ u.unsqueeze(-1)).squeeze(-1)
        safe = h >= 0
        assert 0.2 < safe.double().mean() < 0.95
        assert bool((rate[safe] >= -1e-9).all()), float(rate[safe].min())
    # approaching a wall at 60 degrees off its normal, at h = 0: braking alone falls short (a flat obstacle has no
    # curvature to help)
    dyn = DynamicUnicycle()
    bar = StoppingDistance(Walls([[0.0, 0.0]], [[1.0, 0.0]]), dyn, a_max=A_MAX).double()
    psi, dist = math.radians(60.0), 2.0
    v = (math.sqrt(2 * A_MAX * (dist + bar.eps)) - math.sqrt(2 * A_MAX * bar.eps)) / math.cos(psi)  # h = 0
    x = torch.tensor([[dist, 0.0, math.pi - psi, v]], dtype=DT)
    h, drift, lgh = _braking_rows(bar, dyn, x, torch.zeros(1, dtype=DT))
    assert abs(float(h)) < 1e-9
    assert float(drift + lgh[..., 0] * -A_MAX) < -0.1


def test_moving_obstacle_closing_speed_is_relative():
    dyn = DoubleIntegrator2D()
    obs = CircleObstacles([[5.0, 0.0]], [1.0], velocities=[[1.0, 0.0]])
    bar = StoppingDistance(obs, dyn, a_max=A_MAX).double()
    same = torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=DT)  # at the obstacle's velocity: no closing
    torch.testing.assert_close(bar(same, 2.0), torch.tensor([math.sqrt(2 * A_MAX * (6.0 + bar.eps)) - math.sqrt(2 * A_MAX * bar.eps)], dtype=DT))
    _, drift, _ = lie_derivatives(bar, dyn, same, torch.zeros(2, dtype=DT), 2.0)
    torch.testing.assert_close(drift, torch.zeros(1, dtype=DT), rtol=0, atol=1e-12)  # the gap is constant


def test_live_updates_through_the_wrapped_barrier_and_absent_rows():
    dyn = DoubleIntegrator2D()
    obs = CircleObstacles.with_capacity(3, moving=True)
    bar = StoppingDistance(obs, dyn, a_max=A_MAX)
    x = torch.tensor([0.0, 0.0, 1.0, 0.0])
    torch.testing.assert_close(bar(x), torch.full((3,), PAD_VALUE))
    h, dh = bar.jacobian(x)
    assert bool((dh == 0).all())
    ctrl = MPPICBF(dyn, GoalCost([5.0, 0.0]), bar, num_samples=16, horizon=5, u_min=-A_MAX, u_max=A_MAX)
    ctrl(x)
    obs.update([[4.0, 0.0]], [1.0], velocities=[[0.0, 0.0]])
    root = math.sqrt(2 * A_MAX * bar.eps)
    want = math.sqrt(2 * A_MAX * (3.0 + bar.eps)) - root - 1.0
    torch.testing.assert_close(bar(x), torch.tensor([want, PAD_VALUE, PAD_VALUE]))
    with pytest.raises(RuntimeError, match="safe_fraction"):
        ctrl.last.safe_fraction  # the version of the wrapped barrier counts
    bar.update([[2.0, 0.0], [0.0, 5.0]], [0.5, 1.0], velocities=[[0.0, 0.0], [0.0, 0.0]], t=1.0)
    torch.testing.assert_close(obs.centers[:2], torch.tensor([[2.0, 0.0], [0.0, 5.0]]))
    rows = ctrl.rows(x, torch.zeros(2), 1.0)
    torch.testing.assert_close(rows.h[:2], bar(x, 1.0)[:2])
    assert float(rows.h[2]) == PAD_VALUE
    ctrl(x, 1.0)
    assert torch.isfinite(ctrl.last.action).all()


@pytest.mark.parametrize("cls", [MPPI, MPPICBF, ShieldedMPPI, FilteredMPPI])
@pytest.mark.parametrize("condition", ["continuous", "discrete"])
def test_controllers_accept_it_with_the_first_order_conditions(cls, condition):
    if cls is MPPI and condition == "discrete":
        pytest.skip("MPPI imposes no condition")
    for dyn in (DoubleIntegrator2D(), DynamicUnicycle(), KinematicBicycle(dt=0.2, speed_state=True, wheelbase=5.0, reference="center")):
        obs = BarrierUnion([EllipseObstacles([[8.0, 0.0]], [[2.5, 1.0]], velocities=[[1.0, 0.0]]),
                            CircleObstacles([[4.0, 3.0]], [1.0]), Walls([[0.0, -4.0]], [[0.0, 1.0]])])
        bar = StoppingDistance(obs, dyn, a_max=A_MAX)
        kw = {} if cls is MPPI else {"condition": condition}
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            ctrl = cls(dyn, GoalCost([20.0, 0.0]), bar, num_samples=32, horizon=6, u_min=[-A_MAX, -0.5],
                       u_max=[A_MAX, 0.5], **kw)
            x = torch.zeros(dyn.state_dim)
            x[2 if isinstance(dyn, DoubleIntegrator2D) else 3] = 2.0
            for k in range(3):
                u = ctrl(x, 0.05 * k)
        assert u.shape == (2,) and bool(torch.isfinite(u).all())
        assert bool((u.abs() <= torch.tensor([A_MAX, 0.5]) + 1e-6).all())


def test_the_collision_penalty_reads_the_obstacles_not_the_stopping_condition():
    dyn = DoubleIntegrator2D()
    obs = CircleObstacles([[3.0, 0.0]], [1.0])
    bar = StoppingDistance(obs, dyn, a_max=A_MAX)
    fast = torch.tensor([0.0, 0.0, 5.0, 0.0])  # 2 m away at 5 m/s: cannot stop (h < 0), not in collision
    inside = torch.tensor([3.2, 0.0, -5.0, 0.0])  # in the obstacle
    assert float(bar(fast)) < 0 and float(obs(fast)) > 0
    penalty = CollisionPenalty(bar, 7.0)
    torch.testing.assert_close(penalty(torch.stack((fast, inside))), torch.tensor([0.0, 7.0]))
    torch.testing.assert_close(bar.collision_values(fast), obs(fast))
    union = BarrierUnion([bar, Walls([[0.0, 1.0]], [[0.0, -1.0]])])
    torch.testing.assert_close(union.collision_values(fast), torch.cat((obs(fast), torch.tensor([1.0]))))
    ctrl = MPPI(dyn, GoalCost([5.0, 0.0]), bar, num_samples=8, horizon=4)
    torch.testing.assert_close(ctrl.penalty(inside), torch.tensor(1e4))


def test_environment_dimensions_and_float32():
    dyn = DynamicUnicycle()
    obs = EllipseObstacles(torch.tensor([[[5.0, 0.0], [0.0, 5.0]], [[3.0, 1.0], [9.0, 9.0]]]), torch.ones(2, 2, 2) * 1.5,
                           mask=torch.tensor([[True, True], [True, False]]))
    bar = StoppingDistance(obs, dyn, a_max=A_MAX)
    x = torch.zeros(2, 7, 4)
    x[..., 3] = 1.0
    h, drift, lgh = bar.lie_derivatives(x, dyn)
    assert h.shape == (2, 7, 2) and lgh.shape == (2, 7, 2, 2) and h.dtype == torch.float32
    assert bool((h[1, :, 1] == PAD_VALUE).all()) and bool((lgh[1, :, 1] == 0).all())
    torch.testing.assert_close(h[0, 0, 0], torch.tensor(math.sqrt(2 * A_MAX * (3.5 + 0.01)) - math.sqrt(2 * A_MAX * 0.01) - 1.0))


def test_box_axes_with_environment_dimensions_padding_and_float32_matches_each_environment_alone():
    dyn = KinematicBicycle(dt=0.2, speed_state=True, wheelbase=5.0, reference="center")
    centers = torch.tensor([[[12.0, 4.0], [30.0, 0.0]], [[8.0, 0.0], [50.0, 8.0]]])
    sizes, angles = torch.tensor([[11.0, 5.0], [11.0, 5.0]]).expand(2, 2, 2), torch.tensor([[0.0, 0.1], [-0.05, 0.0]])
    vel, mask = torch.tensor([[[20.0, 0.0], [15.0, 0.0]], [[25.0, 0.5], [0.0, 0.0]]]), torch.tensor([[True, True], [True, False]])
    both = StoppingDistance(BoxObstacles(centers, sizes, angles, velocities=vel, mask=mask), dyn, a_max=5.0, boxes="axes")
    g = torch.Generator().manual_seed(5)
    x = torch.cat((torch.randn(2, 7, 2, generator=g) * 6, torch.randn(2, 7, 1, generator=g) * 0.1,
                   20 + 5 * torch.rand(2, 7, 1, generator=g)), -1)
    t = torch.tensor(0.4)
    h, drift, lgh = both.lie_derivatives(x, dyn, t)
    assert h.shape == (2, 7, 2) and lgh.shape == (2, 7, 2, 2) and h.dtype == torch.float32
    assert bool((h[1, :, 1] == PAD_VALUE).all()) and bool((lgh[1, :, 1] == 0).all()) and bool((drift[1, :, 1] == 0).all())
    for e in range(2):
        keep = mask[e]
        one = StoppingDistance(BoxObstacles(centers[e][keep], sizes[e][keep], angles[e][keep], velocities=vel[e][keep]), dyn,
                               a_max=5.0, boxes="axes")
        he, de, le = one.lie_derivatives(x[e], dyn, t)
        torch.testing.assert_close(h[e][:, keep], he)
        torch.testing.assert_close(drift[e][:, keep], de)
        torch.testing.assert_close(lgh[e][:, keep], le)


class _NotObstacles(Barrier):
    num_constraints = 1

    def forward(self, x, t=None):
        return x[..., :1]


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, True, "2"])
def test_bad_a_max_and_eps_are_refused(bad):
    obs = CircleObstacles([[3.0, 0.0]], [1.0])
    with pytest.raises(ValueError, match="a_max"):
        StoppingDistance(obs, DoubleIntegrator2D(), a_max=bad)
    with pytest.raises(ValueError, match="eps"):
        StoppingDistance(obs, DoubleIntegrator2D(), a_max=1.0, eps=bad)


def test_bad_obstacles_and_dynamics_are_refused():
    obs = CircleObstacles([[3.0, 0.0]], [1.0])
    with pytest.raises(ValueError, match="obstacles"):
        StoppingDistance(_NotObstacles(), DoubleIntegrator2D(), a_max=1.0)
    with pytest.raises(ValueError, match=r"obstacles.parts\[1\]"):
        StoppingDistance(BarrierUnion([obs, _NotObstacles()]), DoubleIntegrator2D(), a_max=1.0)
    with pytest.raises(ValueError, match="obstacles"):
        StoppingDistance(StoppingDistance(obs, DoubleIntegrator2D(), 1.0), DoubleIntegrator2D(), a_max=1.0)
    for dyn in (Unicycle(), SingleIntegrator2D(), KinematicBicycle()):
        with pytest.raises(ValueError, match="dynamics"):
            StoppingDistance(obs, dyn, a_max=1.0)
    # a model of undeclared relative degree whose control enters the position's velocity
    leaky = FunctionDynamics(lambda x, u: x + 0.05 * torch.cat((x[..., 2:] + 0.1 * u, u), -1), 4, 2, dt=0.05)
    with pytest.raises(ValueError, match="dynamics.*position rows of G"):
        StoppingDistance(obs, leaky, a_max=1.0)
    ok = FunctionDynamics(lambda x, u: x + 0.05 * torch.cat((x[..., 2:], u), -1), 4, 2, dt=0.05)
    StoppingDistance(obs, ok, a_max=1.0)
    with pytest.raises(ValueError, match="dynamics"):
        StoppingDistance(obs, "double integrator", a_max=1.0)


def test_bench_script_quick_runs_every_case():
    results = run_script("bench_stopping.py")["main"](["--quick", "--no-write", "--limits", "saturate,rows"])
    assert len(results) == 20  # 2 models x 2 scenes x 2 limits x 2 barriers, the bicycle with limits="saturate" only
    for eps in results.values():
        assert len(eps) == 1
        e = eps[0]
        assert 0.0 <= e["infeasible"] <= 1.0 and 0.0 <= e["beyond"] <= 1.0 and e["ms"] > 0
        assert math.isfinite(e["progress"])


def _axis_terms(boxes: BoxObstacles, dyn, x, t, a_x, a_y, eps):
    """Independent reference of ``boxes="axes"``: per box and axis ``s_k(|l_k| - a_k) + d/dt |l_k|``, the
    closing rate from the position's velocity along the heading (the models' ``f_p``) in the box's frame."""
    th = boxes.angles
    c, s = th.cos(), th.sin()
    o = boxes.centers + (t.unsqueeze(-1).unsqueeze(-1) * boxes.velocities if boxes.velocities is not None else 0.0)
    d = x[..., None, :2] - o  # (S, N, 2)
    lx, ly = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    v = torch.stack((x[..., 3] * x[..., 2].cos(), x[..., 3] * x[..., 2].sin()), -1).unsqueeze(-2)
    w = v - (boxes.velocities if boxes.velocities is not None else 0.0)
    wx, wy = c * w[..., 0] + s * w[..., 1], -s * w[..., 0] + c * w[..., 1]
    out = []
    for l, wl, half, a in ((lx, wx, boxes.half_extents[:, 0], a_x), (ly, wy, boxes.half_extents[:, 1], a_y)):
        g = l.abs() - half
        sq = torch.where(g >= 0, (2 * a * (g.clamp_min(0) + eps)).sqrt() - math.sqrt(2 * a * eps), a * g / math.sqrt(2 * a * eps))
        out.append((sq + torch.where(l >= 0, 1.0, -1.0) * wl, g, torch.where(l >= 0, 1.0, -1.0) * wl))
    return out


def _lane_boxes(moving=True):
    return BoxObstacles([[0.0, 0.0], [30.0, 4.0], [10.0, -3.0]], [[11.0, 5.0], [11.0, 5.0], [4.0, 2.0]], [0.0, 0.1, -0.6],
                        velocities=[[20.0, 0.0], [15.0, 0.5], [0.0, 0.0]] if moving else None)


@pytest.mark.parametrize("model", ["dynamic_unicycle", "bicycle_center", "bicycle_rear"])
def test_box_axes_value_is_the_smooth_maximum_of_the_axes_stopping_distances(model):
    dyn = MODELS[model]()
    boxes = _lane_boxes().double()
    bar = StoppingDistance(boxes, dyn, a_max=5.0, boxes="axes", a_lat=3.0, sharpness=1.5).double()
    g = torch.Generator().manual_seed(7)
    n = 2000
    x = torch.stack((60 * torch.rand(n, generator=g, dtype=DT) - 20, 16 * torch.rand(n, generator=g, dtype=DT) - 8,
                     0.6 * torch.rand(n, generator=g, dtype=DT) - 0.3, 35 * torch.rand(n, generator=g, dtype=DT)), -1)
    t = 2 * torch.rand(n, generator=g, dtype=DT)
    (hx, _, _), (hy, _, _) = _axis_terms(boxes, dyn, x, t, 5.0, 3.0, bar.eps)
    ref = (torch.logaddexp(1.5 * hx, 1.5 * hy) - math.log(2.0)) / 1.5
    torch.testing.assert_close(bar(x, t), ref, rtol=1e-10, atol=1e-10)
    assert bool((ref <= torch.maximum(hx, hy) + 1e-12).all())
    assert bool((ref >= torch.maximum(hx, hy) - math.log(2.0) / 1.5 - 1e-12).all())


@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving"])
@pytest.mark.parametrize("model", sorted(MODELS))
def test_box_axes_derivatives_match_finite_differences(model, moving):
    dyn = MODELS[model]()
    shape = BarrierUnion([_boxes(moving), _circles(moving)])  # the circles keep the Euclidean clearance
    bar = StoppingDistance(shape, dyn, a_max=A_MAX, boxes="axes", a_lat=1.0).double()
    x, t = _states(dyn)
    keep = _outside(shape.parts[0], x, t) & _outside(shape.parts[1], x, t)
    # away from the axes' kinks (|l_k| = 0, a gap at 0): the local coordinates of the boxes
    local = bar.obstacles.parts[0]._frame(x, bar.obstacles.parts[0]._offset(x, t))[0]
    half = bar.obstacles.parts[0].half_extents
    keep &= ((local.abs() > 0.05) & ((local.abs() - half).abs() > 0.05)).all(-1).all(-1)
    x, t = x[keep], t[keep]
    assert x.shape[0] > 50
    _check_derivatives(bar, dyn, x, t, flow_step=1e-7)  # the short bicycle turns fast (tan of a random steering)


def test_box_axes_passing_beside_a_slower_car_is_safe_and_following_is_the_stopping_distance():
    dyn = KinematicBicycle(dt=0.2, speed_state=True, wheelbase=5.0, reference="center")
    car = BoxObstacles([[10.0, 4.0]], [[11.0, 5.0]], [0.0], velocities=[[15.0, 0.0]])
    dist = StoppingDistance(car, dyn, a_max=5.0).double()
    axes = StoppingDistance(car, dyn, a_max=5.0, boxes="axes").double()
    t = torch.zeros(1, dtype=DT)
    # the next lane (1.5 m between the ego's centre and the box), 27 m/s: 12 m/s faster than the car, 4.5 m behind
    beside = torch.tensor([[0.0, 0.0, 0.0, 27.0]], dtype=DT)
    assert float(dist(beside, t)) < 0 < float(axes(beside, t))
    # in the car's lane: the longitudinal stopping distance s(gap) - closing speed, less the log 2 / kappa shift
    behind = torch.tensor([[-20.0, 4.0, 0.0, 22.0]], dtype=DT)
    gap, a, e = 30.0 - 5.5, 5.0, axes.eps
    ref = math.sqrt(2 * a * (gap + e)) - math.sqrt(2 * a * e) - 7.0
    assert abs(float(axes(behind, t)) - (ref - math.log(2.0) / axes.sharpness)) < 1e-6
    assert abs(float(dist(behind, t)) - ref) < 1e-6


def test_box_axes_safe_states_inside_a_box_are_near_a_face_they_leave():
    """Inside the box, h >= 0 only within dot g_k sqrt(2 eps / a_k) of a face left at dot g_k > 0."""
    dyn = DoubleIntegrator2D()
    boxes = BoxObstacles([[0.0, 0.0]], [[4.0, 2.0]], [0.3])
    bar = StoppingDistance(boxes, dyn, a_max=2.0, boxes="axes", a_lat=1.0, eps=0.05).double()
    g = torch.Generator().manual_seed(9)
    n = 200000
    x = torch.cat((4 * torch.rand(n, 2, generator=g, dtype=DT) - 2, 20 * torch.rand(n, 2, generator=g, dtype=DT) - 10), -1)
    t = torch.zeros(n, dtype=DT)
    c, s = math.cos(0.3), math.sin(0.3)
    lx, ly = c * x[:, 0] + s * x[:, 1], -s * x[:, 0] + c * x[:, 1]
    vx, vy = c * x[:, 2] + s * x[:, 3], -s * x[:, 2] + c * x[:, 3]
    gx, gy = lx.abs() - 2.0, ly.abs() - 1.0
    rx, ry = torch.where(lx >= 0, vx, -vx), torch.where(ly >= 0, vy, -vy)  # the gaps' rates
    inside = (gx < 0) & (gy < 0)
    safe = inside & (bar(x, t)[:, 0] >= 0)
    assert int(safe.sum()) > 100  # the property is exercised
    near = ((-gx <= rx.clamp_min(0) * math.sqrt(2 * 0.05 / 2.0) + 1e-12) | (-gy <= ry.clamp_min(0) * math.sqrt(2 * 0.05 / 1.0) + 1e-12))
    assert bool(near[safe].all())


def test_box_axes_joined_row_can_be_infeasible_within_the_limits_as_documented():
    """The docs' counterexample: the double integrator beside a 4 x 2 box, |a_i| <= 2, h = 0 (to 2e-5): the best
    rate over the box of inputs is -0.34, so no input keeps dh/dt >= -alpha h for any alpha up to 1000."""
    dyn = DoubleIntegrator2D()
    bar = StoppingDistance(BoxObstacles([[0.0, 0.0]], [[4.0, 2.0]], [0.0]), dyn, a_max=2.0, boxes="axes").double()
    x = torch.tensor([[-1.999, 4.936, 0.476, -3.5312]], dtype=DT)
    h, drift, lgh = _braking_rows(bar, dyn, x, torch.zeros(1, dtype=DT))
    best = drift + 2.0 * lgh.abs().sum(-1)  # max over |u_i| <= 2 of L_f h + L_g h u
    assert abs(float(h)) < 2e-5 and float(bar.obstacles(x)) > 3.9  # on the boundary, far from contact
    assert float(best) < -0.3 < -1000.0 * abs(float(h))


def test_box_axes_reads_its_gains_at_every_call_and_survives_inference_mode():
    dyn = DoubleIntegrator2D()
    x, t = torch.tensor([[-3.0, 2.5, 1.0, -1.0]]), torch.zeros(1)
    bar = StoppingDistance(_boxes(False), dyn, a_max=2.0, boxes="axes", a_lat=3.0)
    with torch.inference_mode():
        bar.jacobian(x, t)  # a first call in inference mode
    bar.a_lat = 1.0
    fresh = StoppingDistance(_boxes(False), dyn, a_max=2.0, boxes="axes", a_lat=1.0)
    torch.testing.assert_close(bar(x, t), fresh(x, t))
    xg = x.clone().requires_grad_(True)
    h, dh = bar.jacobian(xg, t)
    (h.sum() + dh.sum()).backward()  # the cached braking tensor is no inference tensor
    assert xg.grad is not None and bool(torch.isfinite(xg.grad).all())


@pytest.mark.parametrize("kw", [dict(boxes="corners"), dict(boxes="axes", a_lat=0.0), dict(boxes="axes", sharpness=-1.0),
                                dict(a_lat=math.nan), dict(sharpness=True), dict(sharpness=1e3)])
def test_bad_box_clearance_options_are_refused(kw):
    name = next(iter(kw)) if "boxes" not in kw or len(kw) == 1 else [k for k in kw if k != "boxes"][0]
    with pytest.raises(ValueError, match=name):
        StoppingDistance(_boxes(False), DoubleIntegrator2D(), a_max=1.0, **kw)
