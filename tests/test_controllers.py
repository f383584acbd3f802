"""MPPI, shielded MPPI and MPPI-CBF: update law, safety of the samples, the shield's QP, gradients, errors."""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest
import torch
from torch import nn

from helpers import make_controller

from torch_mppi_cbf.cbf.barriers import Barrier, CircleObstacles
from torch_mppi_cbf.controllers import MPPI, MPPICBF, FilteredMPPI, ShieldedMPPI, project_halfspaces
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import SingleIntegrator2D, Unicycle
from torch_mppi_cbf.solver.safe_distribution import Status

D = torch.float64
ALL = (MPPI, ShieldedMPPI, MPPICBF)
# Close to the obstacle (h = 0.27) and heading straight at it.
NEAR = torch.tensor([1.6, 1.6, math.atan2(0.4, 0.6)])


@pytest.mark.parametrize("cls", ALL)
def test_update_law_weights_and_shift(cls):
    ctrl = make_controller(cls, seed=0, lambda_=30.0)
    ctrl(torch.zeros(3))
    u_prev = ctrl.nominal.clone()
    ctrl(torch.tensor([0.1, 0.0, 0.2]))
    last = ctrl.last
    # Weights of eq. discrete_update_law, recomputed independently in float64.
    S = last.costs.double()
    w_ref = torch.exp(-S / 30.0 - torch.logsumexp(-S / 30.0, 0))
    torch.testing.assert_close(last.weights.double(), w_ref, rtol=1e-5, atol=1e-7)
    assert abs(float(last.weights.detach().sum()) - 1.0) < 1e-5
    torch.testing.assert_close(last.nominal, u_prev + (last.weights[:, None, None] * last.perturbations).sum(0))
    # Shift (Algorithm 1's last lines): U_i <- U_{i+1}, U_{T-1} <- u_init = 0.
    torch.testing.assert_close(ctrl.nominal, torch.cat((last.nominal[1:], torch.zeros(1, 2))))
    if cls is not ShieldedMPPI:
        torch.testing.assert_close(last.action, last.nominal[0])
    assert last.states.shape == (32, 9, 3) and last.status.shape == (32, 8) and last.slack.shape == (32, 8, 1)
    torch.testing.assert_close(last.states[:, 0], torch.tensor([0.1, 0.0, 0.2]).expand(32, 3))
    assert 1.0 <= float(last.ess) <= 32.0


@pytest.mark.parametrize("cls", ALL)
def test_seeds_reproduce_and_differ(cls):
    x = torch.tensor([0.5, 0.2, 0.4])
    a = [make_controller(cls, seed=s)(x) for s in (3, 3, 4)]
    assert torch.equal(a[0], a[1])
    assert not torch.allclose(a[0], a[2])
    g = torch.Generator().manual_seed(3)
    assert torch.equal(make_controller(cls, generator=g)(x), a[0])  # a generator seeded alike gives the same run
    ctrl = make_controller(cls, seed=3)
    first = ctrl(x)
    ctrl.reset(seed=3)
    assert torch.equal(ctrl.nominal, torch.zeros(8, 2)) and torch.equal(ctrl(x), first)


@pytest.mark.parametrize("cls", ALL)
def test_batch_of_independent_environments(cls):
    xs = torch.tensor([[0.0, 0.0, 0.0], [1.6, 1.6, 0.6], [3.0, 1.0, 1.0]])
    ctrl = make_controller(cls, seed=5)
    u = ctrl(xs)
    assert u.shape == (3, 2) and ctrl.nominal.shape == (3, 8, 2)
    last = ctrl.last
    assert last.states.shape == (3, 32, 9, 3) and last.costs.shape == (3, 32) and last.ess.shape == (3,)
    assert last.safe_fraction.shape == (3,) and last.slack.shape == (3, 32, 8, 1)
    # Each environment has its own noise ...
    assert not torch.allclose(last.perturbations[0], last.perturbations[2])
    # ... and depends only on its own state: moving environment 1 leaves environments 0 and 2 unchanged.
    xs2 = xs.clone()
    xs2[1] = torch.tensor([2.5, 1.0, -0.5])
    u2 = make_controller(cls, seed=5)(xs2)
    torch.testing.assert_close(u2[[0, 2]], u[[0, 2]], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(u2[1], u[1])
    # E = 1 draws exactly the noise of the single-state controller.
    torch.testing.assert_close(make_controller(cls, seed=5)(xs[:1])[0], make_controller(cls, seed=5)(xs[0]))
    with pytest.raises(ValueError, match=r"x: expected shape \(3, 3\) \(the batch of this controller"):
        ctrl(xs[:2])


def test_mppi_cbf_samples_are_safe_where_mppi_samples_are_not():
    # Nominal forward at v = 2 toward the obstacle: most MPPI rollouts hit it within T = 10 steps.
    kw = dict(K=200, T=10, u_init=[2.0, 0.0], seed=0)
    mppi, cbf = make_controller(MPPI, **kw), make_controller(MPPICBF, **kw)
    mppi(NEAR), cbf(NEAR)
    assert float(mppi.last.safe_fraction) < 0.5
    assert float(cbf.last.safe_fraction) > 0.95
    # Every per-step safe-distribution problem was solved without slack ...
    assert bool((cbf.last.status == Status.SOLVED.value).all()) and float(cbf.last.max_slack) == 0.0
    # ... and the sampled controls satisfy the per-step CBF condition at about the 1 - delta rate:
    # recompute A, b of the applied control from the recorded states and the nominal.
    st, du = cbf.last.states, cbf.last.perturbations
    nominal = torch.full((10, 2), 0.0) + torch.tensor([2.0, 0.0])
    A, b, _ = cbf.rows(st[:, :-1], nominal.expand(200, 10, 2))
    # Where the scale collapses along a row the sample sits on the boundary: allow float32 rounding.
    holds = ((A @ du.unsqueeze(-1)).squeeze(-1) >= b - 1e-5 * (1 + b.abs())).all(-1)
    assert float(holds.double().mean()) >= 0.98
    assert bool((A.abs().amax(-1) > 0.1).any())  # the constraint is really there (rows non-trivial)


def test_shield_output_satisfies_qp_and_matches_cvxpy():
    ctrl = make_controller(ShieldedMPPI, seed=0, u_init=[2.0, 0.0]).double()
    x = NEAR.double()
    u = ctrl(x)
    u_mppi = ctrl.last.nominal[0]
    A, r = ctrl.filter_rows(x[None], u_mppi[None])
    A, r = A[0], r[0]
    d = u - u_mppi
    assert float(d.detach().norm()) > 1e-3  # the filter is active in this configuration
    assert bool(((A @ d) >= r - 1e-6).all())
    assert ctrl.last.filter_status.item() == Status.SOLVED.value
    # Independent reference: the QP of eq. simple_QP written in cvxpy.
    uu = cp.Variable(2)
    L = np.linalg.cholesky(ctrl.noise_sigma.numpy())
    Lgh = ctrl.barrier.lie_derivatives(x, ctrl.dynamics)[2].numpy()
    h = ctrl.barrier(x).numpy()
    rhs = -float(ctrl.alpha.detach()) * h + float(ctrl.c.detach()) * np.linalg.norm(Lgh @ L, axis=1)
    cp.Problem(cp.Minimize(cp.sum_squares(uu - u_mppi.numpy())), [Lgh @ uu >= rhs]).solve(solver=cp.CLARABEL)
    np.testing.assert_allclose(u.detach().numpy(), uu.value, atol=1e-6)


def test_project_halfspaces_matches_cvxpy_including_parallel_and_infeasible_rows():
    gen = torch.Generator().manual_seed(0)
    J, m, E = 3, 2, 12
    A = torch.randn(E, J, m, generator=gen, dtype=D)
    A[:4, :, 1] = 0.0  # unicycle-like: all rows parallel
    r = torch.randn(E, J, generator=gen, dtype=D)
    A[-1] = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]], dtype=D)  # x >= 1 and x <= -1: infeasible
    r[-1] = torch.tensor([1.0, 1.0, 0.5], dtype=D)
    d, viol = project_halfspaces(A, r)
    infeasible = 0
    for e in range(E - 1):
        z = cp.Variable(m)
        prob = cp.Problem(cp.Minimize(cp.sum_squares(z)), [A[e].numpy() @ z >= r[e].numpy()])
        prob.solve(solver=cp.CLARABEL)
        if prob.status == cp.OPTIMAL:
            np.testing.assert_allclose(d[e].numpy(), z.value, atol=1e-6)
            assert bool((A[e] @ d[e] >= r[e] - 1e-8).all()) and float(viol[e].max()) < 1e-8
        else:  # parallel rows can contradict: the softened problem (rho = 1e6) in cvxpy
            s = cp.Variable(J)
            cp.Problem(cp.Minimize(1e6 * cp.sum_squares(s) + cp.sum_squares(z)), [A[e].numpy() @ z + s >= r[e].numpy()]).solve(solver=cp.CLARABEL)
            np.testing.assert_allclose(d[e].numpy(), z.value, atol=1e-6)
            infeasible += 1
            assert float(viol[e].max()) > 1e-3  # reported
    assert infeasible >= 1  # the case is exercised
    assert bool((viol >= 0).all()) and float(viol[-1].max()) > 0.9
    # Infeasible pair: x stays at the middle (0), y >= 0.5 holds.
    np.testing.assert_allclose(d[-1].numpy(), [0.0, 0.5], atol=1e-6)


def test_project_halfspaces_many_rows_matches_cvxpy():
    """J = 20 rows in m = 2 and m = 3 (beyond an enumeration of 2^J supports): the least-norm feasible
    point of the primal active sets of at most m rows is the QP's optimum (per-instance cvxpy)."""
    gen = torch.Generator().manual_seed(1)
    for m in (2, 3):
        E, J = 16, 20
        A = torch.randn(E, J, m, generator=gen, dtype=D)
        z0 = 2.0 * torch.randn(E, m, 1, generator=gen, dtype=D)  # a feasible point by construction
        r = (A @ z0).squeeze(-1) - torch.rand(E, J, generator=gen, dtype=D)
        d, viol = project_halfspaces(A, r)
        active = 0
        for e in range(E):
            z = cp.Variable(m)
            prob = cp.Problem(cp.Minimize(cp.sum_squares(z)), [A[e].numpy() @ z >= r[e].numpy()])
            prob.solve(solver=cp.CLARABEL)
            assert prob.status == cp.OPTIMAL
            np.testing.assert_allclose(d[e].numpy(), z.value, atol=1e-6)
            assert float(viol[e].max()) < 1e-8
            active += int(((A[e].numpy() @ z.value - r[e].numpy()) < 1e-7).sum())
        assert active >= E  # the projection is not the trivial d = 0


@pytest.mark.parametrize("cls", (ShieldedMPPI, MPPICBF))
def test_start_inside_obstacle_reports_slack_and_stays_finite(cls):
    ctrl = make_controller(cls, seed=0)
    x = torch.tensor([2.2, 2.0, 0.3])  # the obstacle's centre: L_g h = 0 while -alpha h > 0
    for _ in range(3):
        u = ctrl(x)
        assert bool(torch.isfinite(u).all())
        x = ctrl.dynamics.step(x, u.detach())
    ctrl.reset()
    ctrl(torch.tensor([2.2, 2.0, 0.3]))
    assert float(ctrl.last.max_slack) > 0.1
    if cls is MPPICBF:
        assert bool((ctrl.last.status[:, 0] == Status.INFEASIBLE.value).all())
        torch.testing.assert_close(ctrl.last.slack[:, 0, 0], (ctrl.alpha * 0.25).detach().expand(32), rtol=1e-3, atol=1e-4)
    else:
        assert ctrl.last.filter_status.item() == Status.INFEASIBLE.value


@pytest.mark.parametrize("cls", ALL)
def test_lambda_extremes_are_finite(cls):
    x = torch.tensor([0.5, 0.2, 0.4])
    cold, hot = make_controller(cls, seed=0, lambda_=1e-6), make_controller(cls, seed=0, lambda_=1e6)
    assert bool(torch.isfinite(cold(x)).all()) and bool(torch.isfinite(hot(x)).all())
    assert int(cold.last.weights.argmax()) == int(cold.last.costs.argmin()) and float(cold.last.weights.detach().max()) > 0.99
    assert float((hot.last.weights.detach() - 1 / 32).abs().max()) < 1e-3


class _NaNCost(nn.Module):
    def forward(self, x, u, dynamics):
        return torch.full(x.shape[:-1], float("nan"), dtype=x.dtype)


def test_non_finite_update_falls_back_to_the_nominal():
    ctrl = MPPI(Unicycle(), _NaNCost(), CircleObstacles([[2.2, 2.0]], [0.5]), num_samples=8, horizon=4, seed=0, u_init=[1.0, 0.5])
    u = ctrl(torch.zeros(3))
    torch.testing.assert_close(u, torch.tensor([1.0, 0.5]))
    assert bool(ctrl.last.fallback)


@pytest.mark.parametrize("cls", (ShieldedMPPI, MPPICBF))
def test_action_is_differentiable_in_alpha_and_c(cls):
    # MPPI-CBF at rest near the obstacle: the rows are active but only shrink the scale part way, so
    # both alpha and c move the samples (with v = 2 toward it the v-scale collapses and c drops out).
    ctrl = make_controller(cls, seed=0, u_init=[2.0 if cls is ShieldedMPPI else 0.0, 0.0], T=6).double()
    x = NEAR.double()
    ctrl(x).sum().backward()
    for p in (ctrl.log_alpha, ctrl.log_c):
        assert p.grad is not None and bool(torch.isfinite(p.grad)) and float(p.grad.abs()) > 1e-8
    # Two consecutive calls (the nominal is detached in between), then one backward of their sum.
    ctrl.zero_grad()
    x1 = ctrl.dynamics.step(x, ctrl(x))
    loss = ctrl(x1).sum() + x1.sum()
    loss.backward()
    assert bool(torch.isfinite(ctrl.log_alpha.grad)) and float(ctrl.log_alpha.grad.abs()) > 0


def test_gradient_matches_finite_differences_for_the_shield():
    ctrl = make_controller(ShieldedMPPI, seed=0, u_init=[2.0, 0.0]).double()
    x = NEAR.double()
    ctrl(x)[0].backward()
    g = float(ctrl.log_alpha.grad)
    vals = []
    for s in (1e-5, -1e-5):
        c2 = make_controller(ShieldedMPPI, seed=0, u_init=[2.0, 0.0]).double()
        c2.alpha = float(ctrl.alpha.detach()) * math.exp(s)
        vals.append(float(c2(x)[0].detach()))
    assert abs(g - (vals[0] - vals[1]) / 2e-5) < 1e-4 * (1 + abs(g))


def test_noise_sigma_is_the_single_source_of_the_sampling_covariance():
    ctrl = make_controller(MPPI, K=4000, T=2, seed=0)
    ctrl.noise_sigma = torch.tensor([[0.25, 0.1], [0.1, 0.5]])  # no stale Cholesky cache
    ctrl(torch.zeros(3))
    du = ctrl.last.perturbations.reshape(-1, 2).double()
    torch.testing.assert_close(du.T.cov(), torch.tensor([[0.25, 0.1], [0.1, 0.5]], dtype=D), atol=0.03, rtol=0)


def test_discrete_and_continuous_rows_against_hand_formulas():
    dyn = SingleIntegrator2D()
    obs = CircleObstacles([[1.0, 0.5]], [0.3])
    ctrl = make_controller(MPPICBF, dyn=dyn, barrier=obs, condition="discrete", gamma=0.2, seed=0).double()
    x, u = torch.tensor([0.2, -0.4], dtype=D), torch.tensor([0.7, 1.1], dtype=D)
    o = torch.tensor([1.0, 0.5], dtype=D)
    h = lambda p: ((p - o) ** 2).sum() - 0.09  # noqa: E731
    xp = x + 0.05 * u
    A, b, _ = ctrl.rows(x, u)
    torch.testing.assert_close(A[0], 2 * (xp - o) * 0.05)
    torch.testing.assert_close(b[0], 0.8 * h(x) - h(xp))
    cont = make_controller(MPPICBF, dyn=dyn, barrier=obs, alpha=1.5, seed=0).double()
    A, b, _ = cont.rows(x, u)
    torch.testing.assert_close(A[0], 2 * (x - o))
    torch.testing.assert_close(b[0], -1.5 * h(x) - A[0] @ u)
    # Both conditions drive the controller (general rows with two non-zero entries).
    for c in (ctrl, cont):
        assert bool(torch.isfinite(c(torch.tensor([0.6, 0.3]))).all())


def test_state_dict_round_trip():
    src = make_controller(MPPICBF, seed=0, alpha=3.0)
    src(torch.zeros(2, 3))
    dst = make_controller(MPPICBF, seed=0)
    dst.load_state_dict(src.state_dict())
    assert torch.equal(dst.nominal, src.nominal) and dst.nominal.shape == (2, 8, 2)
    torch.testing.assert_close(dst.alpha, torch.tensor(3.0))
    assert set(src.state_dict()) == {"noise_sigma", "u_init", "u_min", "u_max", "nominal", "log_alpha", "log_c"} | {
        k for k in src.state_dict() if k.startswith(("dynamics.", "cost.", "barrier.", "layer."))
    }


def test_bad_input_errors():
    ctrl = make_controller(MPPICBF, seed=0)
    with pytest.raises(ValueError, match="x: expected finite state values, got NaN"):
        ctrl(torch.tensor([0.0, float("nan"), 0.0]))
    with pytest.raises(ValueError, match=r"x: expected shape \(3,\) or \(E, 3\), got \(2,\)"):
        ctrl(torch.zeros(2))
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['num_sample'\]"):
        make_controller(MPPI, num_sample=3)
    with pytest.raises(ValueError, match="form: must be one of"):
        make_controller(MPPICBF, form="exact")
    with pytest.raises(ValueError, match="backend: must be one of"):
        make_controller(MPPI, backend="gpu")
    with pytest.raises(ValueError, match="condition: must be one of"):
        make_controller(MPPI, condition="sampled")
    with pytest.raises(ValueError, match="lambda_: expected a finite float > 0"):
        make_controller(MPPI, lambda_=0.0)
    with pytest.raises(ValueError, match=r"gamma: expected a float in \(0, 1\]"):
        make_controller(MPPI, gamma=1.5)
    with pytest.raises(ValueError, match="noise_sigma: expected a positive definite"):
        make_controller(MPPI, noise_sigma=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="num_samples: expected a positive int"):
        make_controller(MPPI, K=0)
    with pytest.raises(ValueError, match=r"delta: expected a float in \(0, 0.5\)"):
        make_controller(MPPI, delta=0.7)
    with pytest.raises(ValueError, match="seed, generator: give at most one"):
        make_controller(MPPI, seed=1, generator=torch.Generator())
    with pytest.raises(ValueError, match="alpha: expected a finite float > 0"):
        ctrl.alpha = -1.0


@pytest.mark.parametrize("condition", ["continuous", "discrete"])
def test_mppi_cbf_rollout_statuses_match_per_step_layer_solves(condition):
    # The rollout calls the layer's unchecked entry point and computes the status once after the loop;
    # recompute every step's problem from the recorded states and solve it with the public, checked
    # layer call. A cheap slack (rho = 0.01) next to the passage makes some solves use it.
    s = 1.2 / math.sqrt(2.0)
    narrow = CircleObstacles([[2.0 - s, 2.0 + s], [2.0, 2.0], [2.0 + s, 2.0 - s]], [0.5, 0.5, 0.5])
    ctrl = make_controller(MPPICBF, K=64, T=6, barrier=narrow, condition=condition, seed=0, u_init=[2.0, 0.0], slack_penalty=1e-2).double()
    x = torch.tensor([1.9, 1.9, 0.8], dtype=D)
    ctrl(x)  # sets the batch; the second call starts from a non-trivial nominal
    U = ctrl.nominal.clone()
    ctrl(x)
    last = ctrl.last
    A, b, _ = ctrl.rows(last.states[:, :-1], U.expand(64, 6, 2))
    sol = ctrl.layer(A.reshape(-1, 3, 2), b.reshape(-1, 3), torch.zeros(2, dtype=D), ctrl.noise_scale, ctrl.c.detach())
    assert torch.equal(last.status.reshape(-1), sol.status)
    torch.testing.assert_close(last.slack.reshape(-1, 3), sol.slack, rtol=1e-9, atol=1e-12)
    assert bool((last.status == Status.INFEASIBLE.value).any()) and bool((last.status == Status.SOLVED.value).any())


def test_drift_free_tracks_the_zero_drift():
    class Drift(Unicycle):
        def f(self, x):
            return torch.ones_like(x)

    assert Unicycle().drift_free and SingleIntegrator2D().drift_free and not Drift().drift_free
    obs = CircleObstacles([[2.2, 2.0]], [0.5])
    x = torch.tensor([[1.0, 0.5, 0.3]], dtype=D)
    assert float(obs.lie_derivatives(x, Drift())[1].abs().min()) > 0.1  # the override is not skipped


def test_reset_restores_a_fresh_controller_and_keeps_a_fixed_batch():
    """``reset(seed)`` makes the controller a fresh one built with that seed (same nominal, clock, no diagnostics,
    same actions); with ``num_envs`` the batch stays fixed across the reset (nominal ``(E, T, m)``, another batch
    rejected); the seed is validated."""
    xs = torch.tensor([[0.5, 0.2, 0.4], [1.0, 0.0, 0.0]])
    ctrl, fresh = make_controller(MPPI, K=8, T=3, num_envs=2, seed=1), make_controller(MPPI, K=8, T=3, num_envs=2, seed=4)
    ctrl(xs, t=2.0)
    ctrl.reset(seed=4)
    assert ctrl.last is None and ctrl.nominal.shape == (2, 3, 2) and torch.equal(ctrl.clock, torch.zeros(2))
    torch.testing.assert_close(ctrl.nominal, fresh.nominal, rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"x: expected shape \(2, 3\)"):
        ctrl(xs[0])
    torch.testing.assert_close(ctrl(xs), fresh(xs), rtol=0, atol=0)
    torch.testing.assert_close(ctrl.clock, fresh.clock, rtol=0, atol=0)
    for bad in (1.5, True, "3"):
        with pytest.raises(ValueError, match="seed: expected an int or None"):
            ctrl.reset(seed=bad)


class _StateGain(nn.Module):
    """A class-K gain module ``k(h, x) = 1 + h^2 + x_0^2 > 0`` (depends on both arguments)."""

    def forward(self, h, x):
        return 1.0 + h.square() + x[..., :1].square()


def test_gain_modules_enter_the_rows_as_k_h_x_times_h():
    """``alpha`` as a module: the continuous rows' ``b = -k(h, x) h - L_f h - L_g h u`` (against the float gain
    ``alpha = 1``: ``b_1 + h - k(h, x) h``, same ``A``); ``alpha2`` as a module of constant gain 3 gives the hocbf
    rows of ``alpha2 = 3.0``."""
    from torch_mppi_cbf.dynamics import DoubleIntegrator2D

    x = torch.tensor([[0.5, 1.6, 0.3], [1.0, 2.5, -0.2]], dtype=D)
    u = torch.tensor([[1.0, 0.2], [0.5, -0.3]], dtype=D)
    net, one = make_controller(MPPICBF, alpha=_StateGain()).double(), make_controller(MPPICBF, alpha=1.0).double()
    A, b, h = (v.detach() for v in net.rows(x, u))
    A1, b1, _ = (v.detach() for v in one.rows(x, u))
    torch.testing.assert_close(A, A1)
    torch.testing.assert_close(b, b1 + h - (1.0 + h.square() + x[:, :1].square()) * h, rtol=1e-12, atol=1e-12)

    class Three(nn.Module):
        def forward(self, h, x):
            return torch.full_like(h, 3.0)

    xd = torch.tensor([[1.2, 1.1, 1.0, 1.0], [0.5, 0.5, -0.3, 0.8]], dtype=D)
    rows = [make_controller(MPPICBF, dyn=DoubleIntegrator2D(), condition="hocbf", alpha=2.0, alpha2=a2).double().rows(xd, u)
            for a2 in (Three(), 3.0)]  # fmt: skip
    for net_part, float_part in zip(rows[0], rows[1]):  # the float alpha2 is held as log(3) in float32: rtol 1e-6
        torch.testing.assert_close(net_part.detach(), float_part.detach(), rtol=1e-6, atol=1e-12)
    two = make_controller(MPPICBF, dyn=DoubleIntegrator2D(), condition="hocbf", alpha=2.0, alpha2=2.0).double().rows(xd, u)
    assert float((two.b - rows[1].b).detach().abs().max()) > 1e-3  # alpha2 matters in these rows


def test_rows_broadcast_a_single_state_over_a_batch_of_controls_with_limits():
    """``rows(x (n,), u (K, m))`` with action limits: the rows of ``x`` repeated ``K`` times (barrier rows, then
    the limit rows ``+-e_i``)."""
    ctrl = make_controller(MPPICBF, u_min=[-1.0, -2.0], u_max=[3.0, 2.0]).double()
    x = torch.tensor([1.6, 1.6, 0.5], dtype=D)
    u = torch.tensor([[1.0, 0.2], [0.5, -0.3], [2.0, 1.0]], dtype=D)
    A, b, _ = ctrl.rows(x, u)
    A_ref, b_ref, _ = ctrl.rows(x.expand(3, 3), u)
    assert A.shape == (3, 5, 2) and b.shape == (3, 5)
    torch.testing.assert_close(A.detach(), A_ref.detach())
    torch.testing.assert_close(b.detach(), b_ref.detach())
    torch.testing.assert_close(b[:, 1:].detach(), torch.cat((torch.tensor([-1.0, -2.0]) - u, u - torch.tensor([3.0, 2.0])), -1))


@pytest.mark.parametrize("cls", [MPPI, MPPICBF])
def test_compile_true_runs_the_step_through_torch_compile(monkeypatch, cls):
    """``compile=True`` hands the horizon step to ``torch.compile(fullgraph=True, dynamic=False)`` once per controller
    (recorded here and run as is) and gives the eager rollout, call after call: action, costs and int64 statuses,
    with a moving obstacle (times per step) and with a static one (and action limits for MPPI)."""
    calls = []
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: calls.append((fn, kw)) or fn)
    moving = lambda: CircleObstacles([[2.2, 2.0]], [0.5], velocities=[[-0.5, 0.0]])  # noqa: E731
    # (MPPI-CBF without limits: their rows send its solves to the interior point, which compile_capacity=0 leaves out)
    limits = {"u_min": [-1.0, -1.0], "u_max": [2.2, 1.0]} if cls is MPPI else {}
    for barrier, limits in ((moving, {}), (lambda: CircleObstacles([[2.2, 2.0]], [0.5]), limits)):
        calls.clear()
        runs = [make_controller(cls, K=8, T=3, barrier=barrier(), seed=2, u_init=[2.0, 0.0], compile=c, **limits).double()
                for c in (False, True)]  # fmt: skip
        for t in (0.4, 0.45):
            out = [ctrl(NEAR.double(), t=t) for ctrl in runs]
            torch.testing.assert_close(out[1], out[0], rtol=1e-9, atol=1e-12)
            torch.testing.assert_close(runs[1].last.costs, runs[0].last.costs, rtol=1e-9, atol=1e-9)
            torch.testing.assert_close(runs[1].last.perturbations, runs[0].last.perturbations, rtol=1e-9, atol=1e-12)
            assert runs[0].last.status.dtype == runs[1].last.status.dtype == torch.int64
        assert len(calls) == 1 and calls[0][0] == runs[1]._step and calls[0][1] == {"fullgraph": True, "dynamic": False}


class _NearlyVoid(Barrier):
    """Three rows on the single integrator (``L_g h = dh/dx``): ``h_0 = 3e-9 p_x + 5`` (``|L_g h| = 3e-9``, under
    ``VOID_ROW_TOL (1 + |h|) = 6e-9``: void), ``h_1 = 6.5e-9 p_x + 5`` (over it: not void) and ``h_2 = p_y + 5``."""

    num_constraints = 3

    def forward(self, x, t=None):
        return torch.stack((3e-9 * x[..., 0] + 5.0, 6.5e-9 * x[..., 0] + 5.0, x[..., 1] + 5.0), -1)


def test_void_row_warning_names_exactly_the_rows_under_the_threshold():
    """The void-row warning (relative degree > 1 at every predicted state) compares each row's own ``max |L_g h|``
    with ``VOID_ROW_TOL (1 + |h|)``: here only row 0."""
    from torch_mppi_cbf.controllers.rows import VOID_ROW_TOL

    assert VOID_ROW_TOL == 1e-9  # the thresholds of _NearlyVoid's rows
    ctrl = FilteredMPPI(SingleIntegrator2D(), GoalCost([4.0, 4.0]), _NearlyVoid(), num_samples=8, horizon=3, seed=0).double()
    with pytest.warns(RuntimeWarning, match=r"barrier row\(s\) \[0\] have L_g h = 0"):
        ctrl(torch.tensor([0.1, 0.2], dtype=D))


def test_states_as_lists_and_integers_are_converted_and_the_memory_check_uses_the_call_batch(monkeypatch):
    """A state given as a list or an integer tensor is converted (the float state's action on the same seed), a bool
    or a non-numeric one is refused; the first call's memory check is that of its own batch (E = 1 fits where the
    available memory lies between the estimates of E = 1 and E = 2)."""
    from torch_mppi_cbf.controllers import options

    ref = make_controller(MPPI, K=8, T=3, seed=0)(torch.tensor([1.0, 0.0, 0.0]))
    for x in ([1.0, 0.0, 0.0], [1, 0, 0], torch.tensor([1, 0, 0]), torch.tensor([1, 0, 0], dtype=torch.int32)):
        torch.testing.assert_close(make_controller(MPPI, K=8, T=3, seed=0)(x), ref, rtol=0, atol=0)
    for bad, match in ((torch.tensor([True, False, False]), "x: expected a real tensor"), ("abc", "x: expected a tensor")):
        with pytest.raises(ValueError, match=match):
            make_controller(MPPI, K=8, T=3)(bad)
    # The CPU's by default: MemAvailable of /proc/meminfo (Linux), read from a given file (the machine's own
    # value moves with whatever else runs on it) ...
    import io
    import os

    def given_meminfo(path, *args, **kwargs):
        assert path == "/proc/meminfo"
        return io.StringIO("MemTotal:       16000000 kB\nMemFree:         1000000 kB\nMemAvailable:    8123456 kB\n")

    monkeypatch.setattr(options, "open", given_meminfo, raising=False)
    assert options.available_memory() == 8123456 * 1024

    # ... without /proc/meminfo (not Linux): the free physical pages
    def no_meminfo(*args, **kwargs):
        raise OSError("no /proc/meminfo")

    monkeypatch.setattr(options, "open", no_meminfo, raising=False)
    sysconf = {"SC_AVPHYS_PAGES": 1234567, "SC_PAGE_SIZE": 4096}
    monkeypatch.setattr(os, "sysconf", lambda name: sysconf[name])
    assert options.available_memory("cpu") == 1234567 * 4096
    monkeypatch.undo()
    # and on this machine a number of bytes no larger than its physical memory
    free = options.available_memory()
    assert isinstance(free, int) and 0 < free <= os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    ctrl = make_controller(MPPI, K=8, T=3, seed=0)
    one, two = ctrl.memory_estimate(1), ctrl.memory_estimate(2)
    assert one < two
    monkeypatch.setattr(options, "available_memory", lambda device="cpu": (one + two) // 2)
    torch.testing.assert_close(ctrl(torch.tensor([1.0, 0.0, 0.0])), ref, rtol=0, atol=0)
    with pytest.raises(ValueError, match="with E=2 environment"):
        make_controller(MPPI, K=8, T=3)(torch.zeros(2, 3))


def test_mppi_perturbations_are_time_major_with_the_noise_covariance():
    """MPPI draws its open-loop perturbations for the whole horizon as ``L eps`` written time-major (the
    recorded ``(K, T, m)`` tensor is a view of a contiguous ``(T, K, m)`` buffer); with a correlated
    ``noise_sigma`` their covariance over K = 20000 samples is ``noise_sigma`` within sampling error."""
    sigma = torch.tensor([[0.5, 0.2], [0.2, 0.3]], dtype=torch.float64)
    ctrl = make_controller(MPPI, K=20000, T=2, seed=4, noise_sigma=sigma).double()
    ctrl(torch.tensor([0.5, 0.2, 0.4], dtype=torch.float64))
    du = ctrl.last.perturbations  # (K, T, m)
    assert du.shape == (20000, 2, 2) and du.transpose(0, 1).is_contiguous()
    for t in range(2):
        torch.testing.assert_close(torch.cov(du[:, t].T), sigma, rtol=0.0, atol=0.03)
        assert float(du[:, t].mean(0).abs().max()) < 0.02


@pytest.mark.parametrize("cls", ALL)
def test_update_law_where_the_perturbations_are_contiguous(cls):
    """``T = 1`` or ``K = 1`` (the perturbations' layout is then contiguous), two environments:
    ``U <- U + sum_k w_k du_k`` per environment with the recorded weights and perturbations, the weights
    ``softmax(-(S - min S) / lambda)`` of the recorded costs."""
    xs = torch.stack((NEAR, torch.tensor([0.5, 0.2, 0.4]))).double()
    for K, T in ((8, 1), (1, 3)):
        ctrl = make_controller(cls, K=K, T=T, seed=3, u_init=[2.0, 0.0], lambda_=0.5).double()
        ctrl(xs)
        last = ctrl.last
        assert last.perturbations.shape == (2, K, T, 2) and last.nominal.shape == (2, T, 2)
        w = torch.softmax(-(last.costs - last.costs.amin(-1, keepdim=True)) / 0.5, -1)
        torch.testing.assert_close(last.weights, w)
        torch.testing.assert_close(last.nominal, ctrl.u_init + (w[..., None, None] * last.perturbations).sum(1))
        assert float((last.nominal - ctrl.u_init).detach().abs().max()) > 1e-3  # the update moved the nominal


@pytest.mark.parametrize("cls", [MPPI, FilteredMPPI])
def test_cost_accumulated_in_chunks_that_do_not_divide_the_horizon(monkeypatch, cls):
    """The eager rollout adds the running cost per chunk of steps; with chunks of 2 steps over a horizon of 3 the
    cost is still ``sum_t q(x_{t+1}, v_t) + penalty`` of the recorded rollout (``GoalCost`` and ``CollisionPenalty``
    written out per step)."""
    from torch_mppi_cbf.controllers import base
    from torch_mppi_cbf.costs import CollisionPenalty

    ctrl = make_controller(cls, K=8, T=3, seed=1, u_init=[2.0, 0.0], collision_penalty=50.0).double()
    E, K, J, n, m = 1, 8, 1, 3, 2
    monkeypatch.setattr(base, "COST_CHUNK_BYTES", 2 * E * K * (2 * J + n + m) * 8)  # chunks of 2 steps (float64)
    ctrl(NEAR.double())
    last = ctrl.last
    v = ctrl.u_init + last.perturbations
    goal, pen = GoalCost([4.0, 4.0]).double(), CollisionPenalty(ctrl.barrier, 50.0)
    assert ctrl.num_barrier_rows == J
    paid = sum(pen(last.states[:, t + 1]) for t in range(3))
    ref = sum(goal(last.states[:, t + 1], v[:, t], ctrl.dynamics) for t in range(3)) + paid
    torch.testing.assert_close(last.costs, ref, rtol=1e-12, atol=1e-9)
    assert cls is FilteredMPPI or float(paid.max()) > 0  # MPPI's samples pay the penalty here


def test_detach_nominal_false_keeps_the_graph_across_calls():
    """``detach_nominal=False``: the nominal after a call carries the graph of the action w.r.t. ``alpha`` (default:
    detached); ``detach_()`` cuts it."""
    x = NEAR.double()
    for detach in (True, False):
        ctrl = make_controller(MPPICBF, K=8, T=3, seed=0, u_init=[2.0, 0.0], detach_nominal=detach).double()
        ctrl(x)
        assert ctrl.nominal.requires_grad is (not detach)
    assert not ctrl.detach_().nominal.requires_grad


def test_safe_fraction_of_a_moving_obstacle_at_the_predicted_times():
    """``last.safe_fraction`` of a moving obstacle: the fraction of samples whose predicted states ``x_k``
    (k = 1..T) all have ``h(x_k, t + k dt) >= 0``, with the call's time ``t`` and the model's ``dt`` recorded."""
    obs = CircleObstacles([[2.6, 2.0]], [0.5], velocities=[[-8.0, 0.0]])
    ctrl = make_controller(MPPI, K=16, T=4, barrier=obs, seed=0, u_init=[2.0, 0.0]).double()
    ctrl(NEAR.double(), t=0.05)
    last = ctrl.last
    assert float(last.time) == 0.05 and last.dt == ctrl.dynamics.dt
    times = 0.05 + ctrl.dynamics.dt * torch.arange(1, 5, dtype=D)
    frac = (obs(last.states[:, 1:], times.expand(16, 4)).amin(-1) >= 0).all(-1).double().mean()
    static = (obs(last.states[:, 1:], torch.full((16, 4), 0.05, dtype=D)).amin(-1) >= 0).all(-1).double().mean()
    assert float(frac) != float(static)  # the obstacle's motion over the horizon matters here
    torch.testing.assert_close(last.safe_fraction, frac)


class _VoidFromTimeOne(Barrier):
    """``h = a(t) p_x + 5`` on the single integrator, ``a(t) = 1`` before ``t = 1`` and ``3e-9`` from then on: the
    row is void (``L_g h = a``) at every predicted state of a call from ``t = 1`` on, and only there."""

    num_constraints = 1
    time_varying = True

    def forward(self, x, t=None):
        t = torch.zeros((), dtype=x.dtype) if t is None else torch.as_tensor(t, dtype=x.dtype)
        return (torch.where(t < 1.0, 1.0, 3e-9) * x[..., 0] + 5.0 + 0.0 * t).unsqueeze(-1)  # (0 t: dh/dt = 0 by autograd)


@pytest.mark.parametrize("times, warns", [((0.0, 0.0, 5.0), True), ((0.0, 0.0, 0.0, 5.0), False)])
def test_void_rows_are_looked_for_on_the_first_three_calls_at_their_times(times, warns):
    """The void-row check runs on the first three calls only (then never: no host synchronisation), each at its
    own predicted times: a row void from ``t = 1`` on warns on the third call at ``t = 5``, not on the fourth."""
    import warnings

    ctrl = FilteredMPPI(SingleIntegrator2D(), GoalCost([4.0, 4.0]), _VoidFromTimeOne(), num_samples=8, horizon=3, seed=0).double()
    x = torch.tensor([0.1, 0.2], dtype=D)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for t in times:
            ctrl(x, t)
    void = [w for w in caught if "have L_g h = 0" in str(w.message)]
    assert len(void) == int(warns)


class _GoalDistance(nn.Module):
    """``phi(x) = w ||p - g||^2`` with the goal ``g`` a buffer (moved with the controller)."""

    def __init__(self, goal, w):
        super().__init__()
        self.register_buffer("goal", torch.tensor(goal))
        self.w = w

    def forward(self, x):
        return self.w * ((x[..., :2] - self.goal) ** 2).sum(-1)


def test_terminal_cost_by_hand_at_a_known_final_state():
    """Samples of a vanishing spread from rest stay at the start ``(1, 2)``: with no running cost, every
    sample's cost is the terminal cost there, ``3 ((1 - 4)^2 + (2 - 4)^2) = 39``."""
    ctrl = MPPI(SingleIntegrator2D(), lambda x, u: x.new_zeros(x.shape[:-1]), CircleObstacles([[-5.0, -5.0]], [0.5]),
                num_samples=8, horizon=5, noise_sigma=1e-24 * torch.eye(2), seed=0,
                terminal_cost=_GoalDistance([4.0, 4.0], 3.0)).double()
    assert ctrl.terminal_cost.goal.dtype == D  # a module moves with the controller
    ctrl(torch.tensor([1.0, 2.0], dtype=D))
    torch.testing.assert_close(ctrl.last.costs, torch.full((8,), 39.0, dtype=D), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("cls", [MPPI, ShieldedMPPI, MPPICBF, FilteredMPPI])
def test_terminal_cost_adds_phi_of_each_samples_last_state(cls):
    """Same draws with and without ``terminal_cost``: the costs differ by ``phi`` of each sample's last
    predicted state (a function here), per environment; the terminal pull changes the action (a temperature
    at the costs' scale, so that the weights are spread over the samples: at ``lambda = 1`` one sample
    carries all of them with or without ``phi``)."""
    phi = lambda x: 50.0 * ((x[..., :2] - x.new_tensor([4.0, 0.0])) ** 2).sum(-1)  # noqa: E731
    x = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.2, 0.3]], dtype=D)
    plain = make_controller(cls, K=16, T=6, double=True, seed=2, lambda_=500.0)
    with_phi = make_controller(cls, K=16, T=6, double=True, seed=2, lambda_=500.0, terminal_cost=phi)
    plain(x)
    with_phi(x)
    xT = plain.last.states[:, :, -1]
    torch.testing.assert_close(with_phi.last.states, plain.last.states)
    torch.testing.assert_close(with_phi.last.costs - plain.last.costs, phi(xT))
    assert not torch.allclose(with_phi.last.action, plain.last.action)


def test_terminal_cost_errors_name_the_option():
    with pytest.raises(ValueError, match="^terminal_cost: expected an nn.Module, a function or None, got int$"):
        make_controller(MPPI, terminal_cost=3)
    ctrl = make_controller(MPPI, K=4, T=3, terminal_cost=lambda x: x.sum())
    with pytest.raises(ValueError, match=r"terminal_cost: expected a cost of shape \(1, 4\) for states of shape \(1, 4, 3\)"):
        ctrl(torch.zeros(3))


@pytest.mark.parametrize("cls", [MPPI, MPPICBF])
def test_inactive_environments_keep_their_nominal_and_leave_the_others_unchanged(cls):
    """``active`` False: the environment may hold NaN, gets ``u_init``, keeps its nominal and clock; the
    active ones get the actions of the same draws with any state in the inactive row."""
    x = torch.tensor([[0.0, 0.0, 0.8], [0.5, 0.2, 0.3], [1.0, 1.0, 0.0]], dtype=D)
    u_init = torch.tensor([0.5, 0.0])
    masked = make_controller(cls, K=16, T=6, double=True, seed=3, u_init=u_init, num_envs=3)
    plain = make_controller(cls, K=16, T=6, double=True, seed=3, u_init=u_init, num_envs=3)
    masked(x, 0.0)
    plain(x, 0.0)
    before, clock = masked.nominal.clone(), masked.clock.clone()
    x2 = x.clone()
    x2[1] = float("nan")
    active = torch.tensor([True, False, True])
    u = masked(x2, 0.05, active=active)
    u_ref = plain(x, 0.05)
    torch.testing.assert_close(u[active], u_ref[active])
    torch.testing.assert_close(masked.nominal[active], plain.nominal[active])
    assert torch.equal(u[1], u_init.to(D)) and torch.equal(masked.nominal[1], before[1])
    assert masked.clock[1] == clock[1] and masked.clock[0] == plain.clock[0]
    # restart environment 1 alone
    masked.reset_envs(torch.tensor([False, True, False]))
    assert torch.equal(masked.nominal[1], u_init.to(D).expand(6, 2)) and masked.clock[1] == 0
    torch.testing.assert_close(masked.nominal[0], plain.nominal[0])
    with pytest.raises(ValueError, match=r"active: expected a bool tensor of shape \(3,\)"):
        masked(x, active=torch.ones(3))
    with pytest.raises(ValueError, match=r"x: expected finite state values \(of the active environments\)"):
        masked(x2, active=torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="active: only for a batch of states"):
        make_controller(cls)(torch.zeros(3), active=torch.ones(1, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"envs: expected a bool tensor of shape \(3,\)"):
        masked.reset_envs([True])
    with pytest.raises(ValueError, match="envs: the controller holds no batch"):
        make_controller(cls).reset_envs(torch.ones(1, dtype=torch.bool))
