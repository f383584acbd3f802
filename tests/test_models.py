"""Robot models beyond the kinematic unicycle, the high-order CBF, relative-degree checks, bring-your-own step."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings

import pytest
import torch

from helpers import import_script

from torch_mppi_cbf import MPPI, MPPICBF, CircleObstacles, GoalCost, Scenario, ShieldedMPPI
from torch_mppi_cbf.cbf.conditions import LinearClassK, hocbf_autograd, hocbf_rows, lie_derivatives
from torch_mppi_cbf.dynamics import (
    DoubleIntegrator2D,
    DynamicUnicycle,
    FunctionDynamics,
    KinematicBicycle,
    SingleIntegrator2D,
    Unicycle,
    make_dynamics,
)

D = torch.float64


def _rand(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=D)


@pytest.mark.parametrize(
    "dyn, x, u, expected",
    [
        (DoubleIntegrator2D(dt=0.1), [1.0, 2.0, 0.5, -1.0], [2.0, -3.0], [1.05, 1.9, 0.7, -1.3]),
        (DynamicUnicycle(dt=0.1), [1.0, 2.0, math.pi / 2, 2.0], [1.0, 0.5], [1.0, 2.2, math.pi / 2 + 0.05, 2.1]),
        (KinematicBicycle(dt=0.1, wheelbase=0.5), [0.0, 0.0, 0.0], [2.0, math.atan(0.25)], [0.2, 0.0, 0.1]),
        (KinematicBicycle(dt=0.1, wheelbase=0.5, speed_state=True), [0.0, 0.0, 0.0, 2.0], [1.0, math.atan(0.25)],
         [0.2, 0.0, 0.1, 2.1]),
    ],
)
def test_euler_steps_by_hand(dyn, x, u, expected):
    out = dyn.double().step(torch.tensor(x, dtype=D), torch.tensor(u, dtype=D))
    torch.testing.assert_close(out, torch.tensor(expected, dtype=D), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dyn", [DoubleIntegrator2D(), DynamicUnicycle(), Unicycle(), SingleIntegrator2D()])
def test_control_affine_models_f_G_step_and_drift_jacobian(dyn):
    n, m = dyn.state_dim, dyn.control_dim
    x, u = _rand(7, n), _rand(7, m, seed=1)
    # the (possibly hand-written) step is the Euler step of f + G u
    torch.testing.assert_close(dyn.step(x, u), x + (dyn.f(x) + (dyn.G(x) @ u.unsqueeze(-1)).squeeze(-1)) * dyn.dt)
    # analytic drift Jacobian against autograd (the base class's) and central differences
    auto = type(dyn).__mro__[1].drift_jacobian(dyn, x) if type(dyn).drift_jacobian is not Unicycle.drift_jacobian else None
    ref = torch.func.vmap(torch.func.jacrev(dyn.f))(x)
    torch.testing.assert_close(dyn.drift_jacobian(x), ref)
    if auto is not None:
        torch.testing.assert_close(auto, ref)
    e = 1e-6
    fd = torch.stack([(dyn.f(x + e * torch.eye(n, dtype=D)[i]) - dyn.f(x - e * torch.eye(n, dtype=D)[i])) / (2 * e)
                      for i in range(n)], -1)
    torch.testing.assert_close(dyn.drift_jacobian(x), fd, rtol=1e-6, atol=1e-8)
    assert dyn.speed(x, u).shape == (7,)


@pytest.mark.parametrize("speed_state", [False, True])
def test_bicycle_linearisation_is_the_jacobian_around_the_control(speed_state):
    dyn = KinematicBicycle(wheelbase=0.4, speed_state=speed_state).double()
    n = dyn.state_dim
    x, u = _rand(6, n), 0.4 * _rand(6, 2, seed=2)
    x[:, 3:] = x[:, 3:].abs() + 0.5
    f, G = dyn.affine_parts(x, u)
    F = lambda uu: dyn.rate(x, uu)  # noqa: E731
    torch.testing.assert_close(f + (G @ u.unsqueeze(-1)).squeeze(-1), F(u))  # exact at u
    e = 1e-6
    fd = torch.stack([(F(u + e * torch.eye(2, dtype=D)[k]) - F(u - e * torch.eye(2, dtype=D)[k])) / (2 * e) for k in range(2)], -1)
    torch.testing.assert_close(G, fd, rtol=1e-6, atol=1e-8)
    assert dyn.position_relative_degree == (2 if speed_state else 1) and not dyn.control_affine
    # a step function wrapper linearises the same way by autograd
    wrapped = FunctionDynamics(dyn.step, n, 2, dyn.dt)
    f2, G2 = wrapped.affine_parts(x, u)
    torch.testing.assert_close(G2, G)
    torch.testing.assert_close(f2, f)


def _centre_bicycle_rate(x, u, L, lr, speed_state):
    """The centre-of-mass kinematic bicycle written out: ``beta = atan(l_r tan(delta) / L)``,
    ``dp = v (cos(theta + beta), sin(theta + beta))``, ``dtheta = v sin(beta) / l_r`` (``dv = a``)."""
    th, delta = x[..., 2], u[..., 1]
    v = x[..., 3] if speed_state else u[..., 0]
    beta = torch.atan(lr * torch.tan(delta) / L)
    rows = [v * torch.cos(th + beta), v * torch.sin(th + beta), v * torch.sin(beta) / lr]
    return torch.stack(rows + ([u[..., 0]] if speed_state else []), -1)


@pytest.mark.parametrize("speed_state", [False, True])
@pytest.mark.parametrize("lr", [None, 0.15, 0.4])
def test_centre_reference_bicycle_against_its_equations(speed_state, lr):
    """``reference="center"``: the rate is the written-out model, its linearisation the finite-difference
    Jacobian around the control, and the centre is the rear-axle model's point ``p_r + l_r (cos, sin)(theta)``
    moved along the rear-axle model (with the rear axle's speed ``v cos(beta)``)."""
    L = 0.4
    dyn = KinematicBicycle(wheelbase=L, speed_state=speed_state, reference="center", rear_length=lr).double()
    lr = L / 2 if lr is None else lr
    assert dyn.rear_length == lr
    n = dyn.state_dim
    x, u = _rand(6, n), 0.5 * _rand(6, 2, seed=2)
    x[:, 3:] = x[:, 3:].abs() + 0.5
    torch.testing.assert_close(dyn.rate(x, u), _centre_bicycle_rate(x, u, L, lr, speed_state))
    torch.testing.assert_close(dyn.step(x, u), x + dyn.dt * _centre_bicycle_rate(x, u, L, lr, speed_state))
    f, G = dyn.affine_parts(x, u)
    torch.testing.assert_close(f + (G @ u.unsqueeze(-1)).squeeze(-1), dyn.rate(x, u))
    e = 1e-6
    F = lambda uu: dyn.rate(x, uu)  # noqa: E731
    fd = torch.stack([(F(u + e * torch.eye(2, dtype=D)[k]) - F(u - e * torch.eye(2, dtype=D)[k])) / (2 * e) for k in range(2)], -1)
    torch.testing.assert_close(G, fd, rtol=1e-6, atol=1e-8)
    # kinematic consistency with the rear-axle model: d/dt (p_r + l_r (cos, sin)(theta)) = the centre's velocity
    rear = KinematicBicycle(wheelbase=L).double()
    th, v, delta = x[:, 2], (x[:, 3] if speed_state else u[:, 0]), u[:, 1]
    v_rear = v * torch.cos(torch.atan(lr * torch.tan(delta) / L))
    r = rear.rate(x[:, :3], torch.stack((v_rear, delta), -1))  # the rear axle's (dp_r, dtheta)
    normal = torch.stack((-torch.sin(th), torch.cos(th)), -1)
    torch.testing.assert_close(dyn.rate(x, u)[:, :2], r[:, :2] + lr * r[:, 2:3] * normal)
    torch.testing.assert_close(dyn.rate(x, u)[:, 2], r[:, 2])
    assert dyn.position_relative_degree == (None if speed_state else 1)


def test_bicycle_reference_validation_and_a_controller_on_the_centre_model():
    with pytest.raises(ValueError, match=r"reference: must be one of \['center', 'rear'\], got 'front'"):
        KinematicBicycle(reference="front")
    with pytest.raises(ValueError, match="rear_length: only with reference='center'"):
        KinematicBicycle(rear_length=0.2)
    for bad in (0.0, -0.1, 0.6, float("nan")):
        with pytest.raises(ValueError, match="rear_length"):
            KinematicBicycle(wheelbase=0.5, reference="center", rear_length=bad)
    # the rear axle is the same model as l_r -> 0 of the centre's
    x, u = _rand(5, 3), 0.5 * _rand(5, 2, seed=3)
    near = KinematicBicycle(wheelbase=0.4, reference="center", rear_length=1e-9).double()
    torch.testing.assert_close(near.rate(x, u), KinematicBicycle(wheelbase=0.4).double().rate(x, u))
    ctrl = MPPICBF(KinematicBicycle(wheelbase=0.4, reference="center"), GoalCost([4.0, 4.0]),
                   CircleObstacles([[2.2, 2.0]], [0.5]), num_samples=32, horizon=8, seed=0)
    x = torch.zeros(3)
    for _ in range(5):
        x = ctrl.dynamics.step(x, ctrl(x))
    assert bool(torch.isfinite(x).all()) and float(x[:2].norm()) > 0


def test_function_dynamics_of_a_control_affine_model_is_exact():
    dyn = DynamicUnicycle().double()
    wrapped = FunctionDynamics(dyn.step, 4, 2, dyn.dt, speed=dyn.speed)
    x = _rand(5, 4)
    for u in (torch.zeros(5, 2, dtype=D), _rand(5, 2, seed=3)):
        f, G = wrapped.affine_parts(x, u)
        torch.testing.assert_close(f, dyn.f(x))
        torch.testing.assert_close(G, dyn.G(x))
    with pytest.raises(ValueError, match="step: expected a callable"):
        FunctionDynamics(None, 4, 2, 0.05)
    with pytest.raises(ValueError, match="position_relative_degree"):
        FunctionDynamics(dyn.step, 4, 2, 0.05, position_relative_degree=3)


@pytest.mark.parametrize("dyn", [DoubleIntegrator2D(), DynamicUnicycle()])
@pytest.mark.parametrize("moving", [False, True])
def test_hocbf_analytic_terms_match_autograd_and_finite_differences(dyn, moving):
    dyn = dyn.double()
    vel = [[0.3, -0.2], [0.0, 0.5]] if moving else None
    obs = CircleObstacles([[1.0, 0.5], [-0.5, 2.0]], [0.3, 0.6], velocities=vel).double()
    n = dyn.state_dim
    x, t, u = _rand(5, n), torch.rand(5, dtype=D), _rand(5, 2, seed=4)
    k1 = torch.tensor(1.7, dtype=D)
    analytic = obs.hocbf_terms(x, dyn, t, k1)
    auto = hocbf_autograd(obs, dyn, x, u, t, LinearClassK(k1))
    for a, b in zip(analytic, auto):
        torch.testing.assert_close(a, b)
    # psi_1 along the flow: d/ds psi_1(x + s (f + G u), t + s) at s = 0 equals drift + L_g psi_1 u
    h, psi, drift, lg = analytic
    xdot = dyn.f(x) + (dyn.G(x) @ u.unsqueeze(-1)).squeeze(-1)
    e = 1e-6
    psi_at = lambda s: obs.hocbf_terms(x + s * xdot, dyn, t + s, k1)[1]  # noqa: E731
    fd = (psi_at(e) - psi_at(-e)) / (2 * e)
    torch.testing.assert_close(drift + (lg @ u.unsqueeze(-1)).squeeze(-1), fd, rtol=1e-6, atol=1e-6)
    # psi_1 = dh/dt + L_f h + k1 h, and h is relative degree two (L_g h = 0)
    h2, lfh, lgh = obs.lie_derivatives(x, dyn, t)
    torch.testing.assert_close(psi, lfh + k1 * h2)
    assert float(lgh.abs().max()) == 0.0
    # the rows: A = L_g psi_1, b = -alpha2 psi_1 - drift - A u
    A, b, _ = hocbf_rows(obs, dyn, x, u, t, LinearClassK(k1), LinearClassK(torch.tensor(2.5, dtype=D)))
    torch.testing.assert_close(A, lg)
    torch.testing.assert_close(b, -2.5 * psi - drift - (lg @ u.unsqueeze(-1)).squeeze(-1))
    assert float(A.abs().min()) > 0  # the second-order rows are not void


@pytest.mark.parametrize("dyn", [DoubleIntegrator2D(), DynamicUnicycle(), KinematicBicycle(speed_state=True)])
def test_position_parts_are_the_dense_parts_entry_by_entry(dyn):
    """``position_parts``: ``f``, the position's rows of ``df/dx`` and ``G`` entry by entry, the models' overrides
    with ``None`` exactly where the dense part is zero at every state and floats where it is that constant
    (the analytic high-order terms skip the zeros; the default reads the dense parts)."""
    dyn = dyn.double()
    n, m = dyn.state_dim, dyn.control_dim
    x = _rand(64, n, seed=7)
    fs, Jp, Gs = dyn.position_parts(x)
    dense = (dyn.f(x), dyn.drift_jacobian(x)[..., :2, :], dyn.G(x))
    for got, ref in ((fs, dense[0]), (Jp, dense[1].unbind(-2)), (Gs, dense[2].unbind(-2))):
        entries = got if ref is dense[0] else [v for row in got for v in row]
        want = ref.unbind(-1) if ref is dense[0] else [c for r in ref for c in r.unbind(-1)]
        assert len(entries) == len(want)
        for e, w in zip(entries, want):
            if e is None:
                assert float(w.abs().max()) == 0.0
            elif isinstance(e, float):
                assert bool((w == e).all())
            else:
                torch.testing.assert_close(e, w, rtol=0, atol=0)
    assert len(fs) == n and all(len(row) == n for row in Jp) and len(Gs) == n and all(len(row) == m for row in Gs)


def test_a_subclass_that_overrides_a_part_gets_the_dense_parts():
    """A model derived from one with sparse ``position_parts`` that overrides ``f``, ``G`` or ``drift_jacobian``
    reads the dense parts: its rows are those of its own overrides, not of the parent's zeros."""

    class Pushed(DoubleIntegrator2D):
        def f(self, x):
            return super().f(x) + torch.tensor([0.5, 0.0, 0.3, 0.0], dtype=x.dtype)

        def drift_jacobian(self, x):
            return super().drift_jacobian(x)

    dyn, ref = Pushed().double(), DoubleIntegrator2D().double()
    x = _rand(6, 4, seed=8)
    fs, _, _ = dyn.position_parts(x)
    assert all(v is not None for v in fs) and float(fs[2].min()) == 0.3
    obs = CircleObstacles([[1.0, 0.5]], [0.3]).double()
    k1 = torch.tensor(1.3, dtype=D)
    mine, theirs = obs.hocbf_terms(x, dyn, None, k1), obs.hocbf_terms(x, ref, None, k1)
    auto = hocbf_autograd(obs, dyn, x, torch.zeros(6, 2, dtype=D), None, LinearClassK(k1))
    for a, b in zip(mine, auto):
        torch.testing.assert_close(a, b)
    assert not torch.allclose(mine[1], theirs[1])  # the push enters psi_1


def test_relative_degree_two_with_a_first_order_condition_is_an_error():
    obs = CircleObstacles([[1.0, 0.0]], [0.3])
    for dyn in (DoubleIntegrator2D(), DynamicUnicycle(), KinematicBicycle(speed_state=True)):
        for cls in (MPPICBF, ShieldedMPPI):
            with pytest.raises(ValueError, match=r"barrier: rows 0\.\.0 have L_g h = 0 .* Use condition='hocbf'"):
                cls(dyn, GoalCost([2.0, 0.0]), obs)
        MPPI(dyn, GoalCost([2.0, 0.0]), obs)  # MPPI only penalises collisions: fine
        MPPICBF(dyn, GoalCost([2.0, 0.0]), obs, condition="hocbf")
    with pytest.raises(ValueError, match="condition: 'hocbf' needs relative degree two"):
        MPPICBF(Unicycle(), GoalCost([2.0, 0.0]), obs, condition="hocbf")
    with pytest.raises(ValueError, match="alpha2: only used with condition='hocbf'"):
        MPPICBF(Unicycle(), GoalCost([2.0, 0.0]), obs, alpha2=2.0)


def test_void_rows_of_an_unknown_model_warn_once():
    """A double integrator given as a plain step function: the structure is unknown, the rollout shows
    L_g h = 0 at every state, the controller warns once (naming the row and the hocbf condition)."""
    di = DoubleIntegrator2D()
    user = FunctionDynamics(di.step, 4, 2, di.dt, speed=di.speed)
    ctrl = MPPICBF(user, GoalCost([2.0, 0.0]), CircleObstacles([[1.0, 0.0]], [0.3]), num_samples=8, horizon=4, seed=0)
    x = torch.tensor([0.0, 0.0, 1.0, 0.0])
    with pytest.warns(RuntimeWarning, match=r"barrier row\(s\) \[0\] have L_g h = 0 .*condition='hocbf'"):
        ctrl(x)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctrl(x)  # once
    # with the high-order condition the same user model gets real rows (autograd second derivatives)
    hocbf = MPPICBF(user, GoalCost([2.0, 0.0]), CircleObstacles([[1.0, 0.0]], [0.3]), num_samples=8, horizon=4,
                    seed=0, condition="hocbf")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        hocbf(x)
    ref = MPPICBF(di, GoalCost([2.0, 0.0]), CircleObstacles([[1.0, 0.0]], [0.3]), num_samples=8, horizon=4,
                  seed=0, condition="hocbf")
    first = hocbf.last.action
    torch.testing.assert_close(first, ref(x), rtol=1e-4, atol=1e-5)  # autograd vs analytic circles, same draws


@pytest.mark.parametrize("name", ["double-integrator", "dynamic-unicycle"])
def test_hocbf_controllers_keep_the_double_integrator_out_of_the_obstacle(name):
    """Heading at v = 1.5 straight at an obstacle 0.8 m ahead (braking distance 0.56 m at |a| <= 2, and
    psi_1(x_0) = 2 d.v + alpha_1 h > 0 with alpha_1 = 4): MPPI-CBF and the shield with the high-order
    condition stay outside (h >= 0) for 30 steps, where coasting enters the obstacle; the first-order condition
    could not even be constructed. Horizon 4: safety comes from the condition at every step, not from the
    look-ahead (and each horizon step of MPPI-CBF is a solve of K programs with active limit rows)."""
    sc = Scenario(start=(0.0, 0.0, 0.0, 0.0), goal=(3.0, 0.0), obstacles=[(1.2, 0.0, 0.4)], model=name,
                  u_min=[-2.0, -2.0], u_max=[2.0, 2.0])
    dyn = sc.dynamics()
    x0 = torch.tensor([0.0, 0.0, 1.5, 0.0] if name == "double-integrator" else [0.0, 0.0, 0.0, 1.5])
    coast = x0.clone()
    for _ in range(30):
        coast = dyn.step(coast, torch.zeros(2))
        if float(sc.min_barrier(coast[:2])) < 0:
            break
    assert float(sc.min_barrier(coast[:2])) < 0  # without control the robot hits the obstacle within 30 steps
    for cls in (MPPICBF, ShieldedMPPI):
        ctrl = cls(dyn, sc.cost(), sc.barrier(), num_samples=32, horizon=4, seed=0, condition="hocbf",
                   u_min=sc.u_min, u_max=sc.u_max, noise_sigma=0.25 * torch.eye(2), alpha=4.0, alpha2=4.0)
        x, hmin = x0.clone(), math.inf
        for _ in range(30):
            u = ctrl(x)
            assert bool((u.abs() <= 2.0 + 1e-6).all())
            x = dyn.step(x, u.detach())
            hmin = min(hmin, float(sc.min_barrier(x[:2])))
        assert hmin >= 0.0, (cls.__name__, hmin)


def test_scenario_dynamics_and_limits_fields(tmp_path):
    sc = Scenario(start=(0, 0, 0.3, 1.0), goal=(4, 4), obstacles=[(2, 2, 0.5)],
                  model={"type": "dynamic-unicycle"}, u_min=[-2, None], u_max=[2, 1.5])
    assert sc.model == ("dynamic-unicycle", ()) and sc.u_min == (-2.0, -math.inf)
    d = sc.to_dict()
    assert d["dynamics"] == "dynamic-unicycle" and d["u_min"] == [-2.0, None]
    path = tmp_path / "s.json"
    sc.to_json(path)
    assert Scenario.from_json(path) == sc and json.loads(path.read_text())["u_max"] == [2.0, 1.5]
    bike = Scenario.from_dict({**d, "start": [0, 0, 0], "dynamics": {"type": "bicycle", "wheelbase": 0.3}, "u_min": None,
                               "u_max": None})
    assert isinstance(bike.dynamics(), KinematicBicycle) and bike.dynamics().wheelbase == 0.3
    assert isinstance(make_dynamics("double-integrator", 0.1), DoubleIntegrator2D)
    for data, match in [
        ({**d, "start": [0, 0, 0]}, r"'start': expected 4 numbers \[x, y, theta, v\]"),
        ({**d, "dynamics": "hovercraft"}, "Scenario field 'dynamics': dynamics: must be one of"),
        ({**d, "dynamics": {"type": "bicycle", "mass": 3}}, r"unknown parameter\(s\) \['mass'\]"),
        ({**d, "u_min": [0, 0, 0]}, "Scenario field 'u_min': expected 2 numbers or null"),
        ({**d, "u_min": [3, 0]}, "expected u_min <= u_max"),
    ]:
        with pytest.raises(ValueError, match=match):
            Scenario.from_dict(data)
    di = Scenario.builtin("narrow").with_dynamics("double-integrator", u_min=[-2, -2], u_max=[2, 2])
    assert di.start == (0.0, 0.0, 0.0, 0.0) and di.obstacles == Scenario.builtin("narrow").obstacles
    plant = di.plant(seed=0)
    x = plant.step(torch.zeros(4, dtype=D), torch.tensor([5.0, -5.0], dtype=D))  # saturates at +-2
    torch.testing.assert_close(x, torch.tensor([0.0, 0.0, 0.1, -0.1], dtype=D))


def test_bench_models_quick_table_matches_its_records(tmp_path, capsys):
    """scripts/bench_models.py --quick end to end: the modes its docstring states, every (model, scene,
    controller) row against the raw records, the scenes' models and limits, --collect reproducing the table."""
    from torch_mppi_cbf.experiments import load_records, wilson_interval
    from torch_mppi_cbf.experiments.tables import parse_markdown_tables

    bm = import_script("bench_models.py")
    for mode in bm.MODES.values():
        assert f"* {mode.describe()}\n" in bm.__doc__
    threads = torch.get_num_threads()
    try:
        assert bm.main(["--quick", "--out", str(tmp_path / "q"), "--quiet"]) == 0
        assert bm.main(["--quick", "--collect", str(tmp_path / "q" / "episodes.jsonl"), "--out", str(tmp_path / "c")]) == 0
    finally:
        torch.set_num_threads(threads)
    records = load_records(tmp_path / "q" / "episodes.jsonl")
    quick = bm.MODES["quick"]
    assert len(records) == len(bm.MODELS) * len(bm.SCENES) * len(quick.controllers) * quick.seeds
    assert all(r.error is None and r.steps <= 4 for r in records)
    table = parse_markdown_tables((tmp_path / "q" / "tables.md").read_text())[0]
    assert tuple(table[0]) == bm.HEADER and len(table) == 1 + len(records) // quick.seeds
    for row in table[1:]:
        recs = [r for r in records if (r.scene["params"]["dynamics"], r.scene["name"], r.config["name"]) == tuple(row[:3])]
        k, n = sum(r.outcome == "success" for r in recs), len(recs)
        lo, hi = wilson_interval(k, n)
        assert n == quick.seeds and row[3] == f"{k / n:.2f} [{lo:.2f}, {hi:.2f}] {k}/{n}"
        assert row[4].endswith(f"{sum(r.collided for r in recs)}/{n}")
        # nearest to the goal among the failures (4 steps: none reaches it), from the kept positions
        def goal(r):
            scene = bm.Scene("field", seed=r.seed) if row[1] == "field" else bm.Scene(row[1])
            return torch.tensor(scene.scenario().goal, dtype=torch.float64)

        near = sorted(float((torch.tensor(r.data["positions"], dtype=torch.float64) - goal(r)).norm(dim=-1).min())
                      for r in recs if not r.success)
        assert len(near) == n and all(len(r.data["positions"]) == r.steps + 1 for r in recs)
        assert row[-1] == f"{(near[0] + near[1]) / 2:.2f} [{near[0]:.2f}, {near[-1]:.2f}]"
    sc = bm.MODES["quick"].cases("double-integrator", "narrow")[0][0].scenario()
    assert sc.model[0] == "double-integrator" and sc.u_min == (-2.0, -2.0) and sc.u_max == (2.0, 2.0)
    assert sc.obstacles == Scenario.builtin("narrow").obstacles
    # the table of --collect is the table of the run
    collected = parse_markdown_tables((tmp_path / "c" / "tables.md").read_text())[0]
    assert [r[:8] for r in collected] == [r[:8] for r in table]
    assert bm.main(["--quick", "--seeds", "0"]) == 2
    assert bm.main(["--quick", "--controllers", "pid"]) == 2
    assert "error: --controllers: must be among" in capsys.readouterr().err
    assert bm.parse_variant("mppi-cbf:alpha=2,form=paper") == ("mppi-cbf", (("alpha", 2.0), ("form", "paper")))
    with pytest.raises(ValueError, match="--variant: expected NAME:key=value"):
        bm.parse_variant("mppi-cbf:alpha")


@pytest.mark.parametrize("dyn", [Unicycle(), SingleIntegrator2D(), DoubleIntegrator2D(), DynamicUnicycle(),
                                 KinematicBicycle(wheelbase=0.4), KinematicBicycle(wheelbase=0.4, speed_state=True)],
                         ids=lambda d: f"{type(d).__name__}-{d.state_dim}")
def test_models_on_two_batch_dimensions_against_single_state_autograd(dyn):
    """The controllers call the models on ``(E, K, n)`` batches: every part on a ``(2, 3, n)`` batch equals the
    single-state references (autograd Jacobians of the drift and of the rate in the control, the Euler step)."""
    dyn = dyn.double()
    n, m = dyn.state_dim, dyn.control_dim
    x, u = _rand(2, 3, n, seed=4), 0.4 * _rand(2, 3, m, seed=5)
    x[..., 3:] = x[..., 3:].abs() + 0.5
    rate = dyn.rate if isinstance(dyn, KinematicBicycle) else (
        lambda xx, uu: dyn.f(xx) + dyn.G(xx) @ uu)
    f_u, G_u = dyn.affine_parts(x, u)
    f, G, J, step = dyn.f(x), dyn.G(x), dyn.drift_jacobian(x), dyn.step(x, u)
    assert f_u.shape == f.shape == step.shape == (2, 3, n) and G_u.shape == G.shape == (2, 3, n, m)
    assert J.shape == (2, 3, n, n)
    for i in range(2):
        for j in range(3):
            xi, ui = x[i, j], u[i, j]
            G_ref = torch.func.jacrev(lambda uu: rate(xi, uu))(ui)
            torch.testing.assert_close(G_u[i, j], G_ref)
            torch.testing.assert_close(f_u[i, j], rate(xi, ui) - G_ref @ ui)
            torch.testing.assert_close(G[i, j], torch.func.jacrev(lambda uu: rate(xi, uu))(torch.zeros(m, dtype=D)))
            torch.testing.assert_close(f[i, j], rate(xi, torch.zeros(m, dtype=D)))
            torch.testing.assert_close(J[i, j], torch.func.jacrev(dyn.f)(xi))
            torch.testing.assert_close(step[i, j], xi + rate(xi, ui) * dyn.dt)


def test_function_dynamics_speed_and_dimension_validation():
    """The default speed is ``||u||`` over the control axis (closed form on a ``(2, 3, m)`` batch); a given speed
    function gets ``(x, u)``; ``state_dim``/``control_dim`` must be positive ints, named in the error."""
    x, u = _rand(2, 3, 4), _rand(2, 3, 2, seed=6)
    dyn = FunctionDynamics(lambda xx, uu: xx, 4, 2, 0.1)
    torch.testing.assert_close(dyn.speed(x, u), (u[..., 0] ** 2 + u[..., 1] ** 2).sqrt())
    given = FunctionDynamics(lambda xx, uu: xx, 4, 2, 0.1, speed=lambda xx, uu: uu[..., 1] - xx[..., 0])
    torch.testing.assert_close(given.speed(x, u), u[..., 1] - x[..., 0])
    step = lambda xx, uu: xx  # noqa: E731
    for bad in (0, -1, 2.0, True):  # 1 is valid: the scalar model of the next test
        with pytest.raises(ValueError, match="^state_dim: expected a positive int"):
            FunctionDynamics(step, bad, 2, 0.1)
        with pytest.raises(ValueError, match="^control_dim: expected a positive int"):
            FunctionDynamics(step, 4, bad, 0.1)


def test_function_dynamics_broadcasts_the_control_batch_and_keeps_its_declarations():
    """``affine_parts`` broadcasts a control batch with more dimensions than the state (``x (3, n)``,
    ``u (2, 3, m)``) against the exact parts of the wrapped control-affine model; one-dimensional models and the
    declared relative degree 1 or 2 are kept."""
    dyn = DynamicUnicycle().double()
    wrapped = FunctionDynamics(dyn.step, 4, 2, dyn.dt)
    x, u = _rand(3, 4, seed=7), _rand(2, 3, 2, seed=8)
    f, G = wrapped.affine_parts(x, u)
    torch.testing.assert_close(f, dyn.f(x).expand(2, 3, 4))
    torch.testing.assert_close(G, dyn.G(x).expand(2, 3, 4, 2))
    for degree in (1, 2):
        assert FunctionDynamics(dyn.step, 4, 2, dyn.dt, position_relative_degree=degree).position_relative_degree == degree
    scalar = FunctionDynamics(lambda xx, uu: xx + 0.1 * xx * uu, 1, 1, 0.1)  # dx/dt = x u: G = x
    xs = _rand(5, 1, seed=9)
    torch.testing.assert_close(scalar.affine_parts(xs, _rand(5, 1, seed=10))[1], xs.unsqueeze(-1))


def test_defaults_wheelbase_validation_and_double_integrator_speed():
    """The documented defaults (the paper's ``dt = 0.05`` s, wheelbase 0.5 m: a bicycle turning at steering
    ``atan(0.25)`` and speed 2 turns at ``2 * 0.25 / 0.5 = 1`` rad/s); ``wheelbase`` must be a finite float > 0
    and is named in the error; the double integrator's speed is ``||(v_x, v_y)||``."""
    for dyn in (DynamicUnicycle(), KinematicBicycle(), KinematicBicycle(speed_state=True), DoubleIntegrator2D()):
        assert dyn.dt == 0.05
    rate = KinematicBicycle().double().rate(torch.zeros(3, dtype=D), torch.tensor([2.0, math.atan(0.25)], dtype=D))
    torch.testing.assert_close(rate, torch.tensor([2.0, 0.0, 1.0], dtype=D))
    for bad in (0, 0.0, -0.5, math.inf, math.nan, True, "0.5"):
        with pytest.raises(ValueError, match="^wheelbase: expected a finite float > 0"):
            KinematicBicycle(wheelbase=bad)
    x = _rand(5, 4, seed=11)
    torch.testing.assert_close(DoubleIntegrator2D().speed(x, _rand(5, 2)), (x[:, 2] ** 2 + x[:, 3] ** 2).sqrt())


def test_function_dynamics_parts_are_detached_or_differentiable_in_the_control():
    """Without inputs that require grad the parts carry no graph; with a control that requires grad, ``G_u`` of
    a bicycle (``d theta_dot / d delta = v sec^2(delta) / L``) is differentiable in ``u`` with the closed-form
    derivatives ``sec^2(delta) / L`` in ``v`` and ``2 v sec^2(delta) tan(delta) / L`` in ``delta``."""
    bike = KinematicBicycle(wheelbase=0.4).double()
    wrapped = FunctionDynamics(bike.step, 3, 2, bike.dt)
    x, u = _rand(4, 3, seed=12), 0.4 * _rand(4, 2, seed=13)
    f, G = wrapped.affine_parts(x, u)
    assert not f.requires_grad and not G.requires_grad
    u = u.requires_grad_(True)
    f, G = wrapped.affine_parts(x, u)
    assert G.requires_grad and f.requires_grad
    grad = torch.autograd.grad(G[:, 2, 1].sum(), u)[0]
    v, delta = u[:, 0].detach(), u[:, 1].detach()
    sec2 = 1 + delta.tan() ** 2
    torch.testing.assert_close(grad, torch.stack((sec2 / 0.4, 2 * v * sec2 * delta.tan() / 0.4), -1))


def test_make_dynamics_lists_the_model_parameters_without_dt():
    """An unknown parameter names the model's own keyword parameters (``dt`` is the separate argument)."""
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['radius'\]; valid: \['wheelbase', 'speed_state', 'reference', 'rear_length'\]$"):
        make_dynamics("bicycle", 0.1, radius=1.0)
    with pytest.raises(ValueError, match=r"valid: \[\]$"):
        make_dynamics("unicycle", 0.1, wheelbase=1.0)
    made = make_dynamics("bicycle", 0.1, wheelbase=0.3)
    assert made.wheelbase == 0.3 and made.dt == 0.1


def test_jacobians_of_parts_that_do_not_depend_on_their_argument_are_zero():
    """A learned constant (a parameter, so the output requires grad without depending on the argument): the
    autograd drift Jacobian and the autograd ``G_u`` are zero, not an error."""
    p = torch.nn.Parameter(torch.tensor([1.0, -2.0], dtype=D))

    class Drifting(SingleIntegrator2D):
        def f(self, x):
            return p.expand(x.shape)

    x = _rand(3, 2, seed=14)
    torch.testing.assert_close(Drifting().drift_jacobian(x), torch.zeros(3, 2, 2, dtype=D))
    wrapped = FunctionDynamics(lambda xx, uu: xx + 0.1 * p, 2, 2, 0.1)
    f, G = wrapped.affine_parts(x, _rand(3, 2, seed=15))
    torch.testing.assert_close(G, torch.zeros(3, 2, 2, dtype=D))
    torch.testing.assert_close(f, p.detach().expand(3, 2))


def test_a_batch_of_bicycles_gives_each_environment_its_own_run():
    """A model that is not control-affine (the kinematic bicycle: rows from its linearisation around the nominal,
    also in the first calls' void-row check) in a batch of E = 2 environments: each environment's action is that of
    its own E = 1 controller on the same draws."""
    x = torch.tensor([[0.0, 0.0, 0.3], [1.0, 0.5, -0.2]], dtype=D)
    make = lambda: MPPICBF(KinematicBicycle(wheelbase=0.4), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]),  # noqa: E731
                           num_samples=8, horizon=3, u_init=[1.0, 0.0]).double()  # fmt: skip
    batch = make()
    eps = torch.randn(2, 8, 3, batch._noise_width, generator=torch.Generator().manual_seed(0), dtype=D)
    rollout = batch._rollout
    batch._rollout = lambda x_, U, e, t: rollout(x_, U, eps, t)
    u = batch(x)
    for k in range(2):
        one = make()
        rollout_k = one._rollout
        one._rollout = lambda x_, U, e, t, k=k: rollout_k(x_, U, eps[k : k + 1], t)
        torch.testing.assert_close(u[k], one(x[k]), rtol=1e-9, atol=1e-12)
    assert float((u[0] - u[1]).abs().max()) > 1e-3  # the environments differ


def test_arrival_radius_cost_scenario_scene_batch_and_bench_option(tmp_path, capsys):
    """The arrival option end to end: GoalCost's speed reference ``v_des min(1, d / R)`` against the closed
    form (d = 3, 0.5, 0 with R = 1), R = 0 the paper's cost exactly, validation naming the argument; the
    scenario field (JSON round trip, a negative radius refused by name), the scene parameter, the batched
    scenes' shared cost (a mixed batch refused); bench_models' --arrive reaching the episodes' scenes and the
    table's scene column."""
    dyn = DoubleIntegrator2D(dt=0.05)
    goal = torch.tensor([4.0, 0.0], dtype=torch.float64)
    x = torch.tensor([[1.0, 0.0, 0.5, 0.0], [3.5, 0.0, 0.5, 0.0], [4.0, 0.0, 0.5, 0.0]], dtype=torch.float64)
    u = torch.zeros(3, 2, dtype=torch.float64)
    d = torch.tensor([3.0, 0.5, 0.0], dtype=torch.float64)
    v_ref = 2.0 * torch.clamp(d / 1.0, max=1.0)
    expected = 10.0 * d**2 + (v_ref - 0.5) ** 2
    torch.testing.assert_close(GoalCost(goal, arrive_radius=1.0)(x, u, dyn), expected)
    torch.testing.assert_close(GoalCost(goal, arrive_radius=0.0)(x, u, dyn), 10.0 * d**2 + (2.0 - 0.5) ** 2, rtol=0, atol=0)
    with pytest.raises(ValueError, match="arrive_radius"):
        GoalCost(goal, arrive_radius=-1.0)
    # the gradient at the goal itself is finite (the distance's square root is floored)
    xg = x[2:].clone().requires_grad_()
    GoalCost(goal, arrive_radius=1.0)(xg, u[2:], dyn).sum().backward()
    assert bool(torch.isfinite(xg.grad).all())
    # scenario field, scene parameter, batched scenes
    s = Scenario.builtin("single").with_dynamics("double-integrator")
    s1 = dataclasses.replace(s, arrive_radius=1.0)
    assert Scenario.from_dict(json.loads(json.dumps(s1.to_dict()))) == s1 and s1.cost().arrive_radius == 1.0
    assert Scenario.from_dict(s.to_dict()).arrive_radius == 0.0
    with pytest.raises(ValueError, match="Scenario field 'arrive_radius'"):
        dataclasses.replace(s, arrive_radius=-0.5)
    from torch_mppi_cbf.experiments import Scene
    from torch_mppi_cbf.tuning import SceneBatch

    sc = Scene("single", arrive_radius=1.0, dynamics="double-integrator").scenario()
    assert sc.arrive_radius == 1.0 and sc.model[0] == "double-integrator"
    assert SceneBatch.from_scenarios([s1, s1]).cost().arrive_radius == 1.0
    with pytest.raises(ValueError, match="arrive_radius"):
        SceneBatch.from_scenarios([s, s1])
    from torch_mppi_cbf.experiments import episodes

    assert episodes.SceneBatch([s1, s1]).cost().arrive_radius == 1.0  # the episode engine's batch of scenes
    with pytest.raises(ValueError, match="arrive_radius"):
        episodes.SceneBatch([s, s1])
    bm = import_script("bench_models.py")
    threads = torch.get_num_threads()
    try:
        assert bm.main(["--quick", "--arrive", "1", "--models", "double-integrator", "--scenes", "single",
                        "--controllers", "mppi", "--out", str(tmp_path / "a"), "--quiet"]) == 0
    finally:
        torch.set_num_threads(threads)
    from torch_mppi_cbf.experiments import load_records

    records = load_records(tmp_path / "a" / "episodes.jsonl")
    assert records and all(r.scene["params"]["arrive_radius"] == 1.0 for r in records)
    text = (tmp_path / "a" / "tables.md").read_text()
    assert "| double-integrator | single, arrive 1 m | MPPI (penalty) |" in text and "arrival radius 1 m" in text
    assert bm.main(["--quick", "--arrive", "-1"]) == 2
    assert "error: --arrive: expected a distance >= 0" in capsys.readouterr().err
