"""The controllers against independent references.

Every check recomputes what a controller did from what it recorded (``ctrl.last``) with code that does not
go through the controller: the Euler rollout written out, the costs from ``GoalCost`` and
``CollisionPenalty``, the perturbations from the draws, the safe-distribution and shield programs per
instance in cvxpy, the violation rate of the samples by Monte Carlo against ``delta``. Each case asserts
that it is what it claims (a collision penalised, a row active, a filter moving the action, a nominal
that differs between environments), so that a wrong controller fails.

The draws are injected through the documented rollout hook ``_rollout(x, U, eps, t)`` (``_feed``): two
controllers then see the same ``eps`` whatever their batch or dtype.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import cvxpy as cp
import numpy as np
import pytest
import torch

from reference import reference_solve
from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.controllers import MPPI, MPPICBF, ShieldedMPPI
from torch_mppi_cbf.controllers.shielded import filter_action
from torch_mppi_cbf.costs import CollisionPenalty, GoalCost
from torch_mppi_cbf.dynamics import DoubleIntegrator2D, SingleIntegrator2D, Unicycle
from torch_mppi_cbf.solver.safe_distribution import SafeDistributionLayer, Status, feasibility_tolerance

D = torch.float64
ALL = (MPPI, ShieldedMPPI, MPPICBF)
# A correlated sampling covariance: its Cholesky factor L is lower triangular, so L != L^T.
SIGMA = [[0.5, 0.3], [0.3, 0.4]]
SMALL_SIGMA = [[0.05, 0.03], [0.03, 0.04]]
PAPER = dict(objective="paper", limits="rows", safe_update=False)
"""The paper's program and update (its objective, the limits as chance rows, every sample weighed): the tests
that rebuild its programs."""


def _weight(ctrl):
    """The weight of the scale term the controller's programs use (``None``: the paper's objective)."""
    return None if ctrl.objective == "paper" else ctrl.spread_weight_of(ctrl.c.detach())
# Close to the obstacle (h = 0.27) and heading straight at it (unicycle).
NEAR = (1.6, 1.6, math.atan2(0.4, 0.6))
# Three circles for the single integrator: near (0, 0) the first two bind when driving along (1.5, 1.5).
OBS3 = ([[1.0, 0.2], [0.2, 1.0], [-1.5, -1.5]], [0.6, 0.5, 0.3])


pytestmark = pytest.mark.usefixtures("one_thread")


def _feed(ctrl, draws: list[torch.Tensor]) -> list[torch.Tensor]:
    """Make ``ctrl`` use ``draws`` (one ``(E, K, T, m)`` tensor per call, in turn) instead of its own
    generator's; returns the list, which each call empties by one."""
    rollout = ctrl._rollout

    def fed(x, U, eps, t):
        mine = draws.pop(0)
        assert mine.shape == eps.shape
        return rollout(x, U, mine.to(eps), t)

    ctrl._rollout = fed
    return draws


def _unicycle_euler(x: torch.Tensor, v: torch.Tensor, dt: float) -> torch.Tensor:
    """``x + dt (v cos th, v sin th, w)`` written out."""
    return x + dt * torch.stack((v[..., 0] * x[..., 2].cos(), v[..., 0] * x[..., 2].sin(), v[..., 1]), -1)


def _si_ctrl(cls, obs=OBS3, **kw):
    """The single integrator near ``obs``; ``alpha = 5`` (``alpha dt = 0.25``), the gain these states were chosen
    at: the CBF rows bind there (the default ``alpha dt = 0.5`` leaves some of them inactive)."""
    opts = dict(num_samples=16, horizon=4, noise_sigma=SMALL_SIGMA, u_init=[1.5, 1.5], seed=0, alpha=5.0)
    opts.update(kw)
    return cls(SingleIntegrator2D(), GoalCost([3.0, 3.0]), CircleObstacles(*obs), **opts).double()


# ------------------------------------------------------------------------------------ rollout and update
@pytest.mark.parametrize("cls, penalty, objective", [(MPPI, None, None), (ShieldedMPPI, None, None), (MPPICBF, None, "explore"),
                                                     (MPPICBF, None, "paper"), (MPPICBF, None, "floor"),
                                                     (MPPICBF, 50.0, "explore")])  # fmt: skip
def test_rollout_costs_and_update_against_references(cls, penalty, objective):
    """States are the Euler rollout of nominal + perturbation, costs are GoalCost + CollisionPenalty at
    ``x_{t+1}`` (weight 1e4 for MPPI and the shield, 0 by default for MPPI-CBF), perturbations are
    ``L eps`` (MPPI) or ``mu + P eps`` of the per-step safe distribution (MPPI-CBF), and the nominal is
    updated by the softmax weights of those costs, then shifted: over two calls, the second from a
    nominal that is not ``u_init``."""
    K, T, lam = 32, 8, 30.0
    dyn = Unicycle()
    barrier = CircleObstacles([[2.2, 2.0]], [0.5])
    goal = GoalCost([4.0, 4.0])
    extra = {} if penalty is None else {"collision_penalty": penalty}
    if objective is not None:
        extra["objective"] = objective
    ctrl = cls(dyn, goal, barrier, num_samples=K, horizon=T, lambda_=lam, noise_sigma=SIGMA, u_init=[2.0, 0.0],
               seed=0, **extra).double()  # fmt: skip
    weight = {MPPI: 1e4, ShieldedMPPI: 1e4, MPPICBF: 0.0}[cls] if penalty is None else penalty
    gen = torch.Generator().manual_seed(7)
    width = 4 if objective == "floor" else 2  # the floor objective draws m more normals for its fixed part
    draws = _feed(ctrl, [torch.randn(K, T, width, generator=gen, dtype=D)[None] for _ in range(2)])
    eps_all = [d[0].clone() for d in draws]
    L = torch.tensor(np.linalg.cholesky(ctrl.noise_sigma.numpy()))  # SIGMA in the float32 it was given as
    # MPPI-CBF's samples avoid the obstacle: its penalty case starts inside it (h = -0.15)
    x = torch.tensor(NEAR if penalty is None else (2.0, 1.75, 0.3), dtype=D)
    collided = 0
    for call in range(2):
        U = ctrl.nominal.clone()
        u = ctrl(x)
        last, eps = ctrl.last, eps_all[call]
        st, du = last.states, last.perturbations
        v = U + du  # applied controls (no limits)
        assert torch.equal(st[:, 0], x.expand(K, 3))
        torch.testing.assert_close(st[:, 1:], _unicycle_euler(st[:, :-1], v, dyn.dt), rtol=0, atol=1e-12)
        if cls is MPPICBF:
            # per-step programs rebuilt from the recorded states, solved by the public, checked layer
            A, b, _ = ctrl.rows(st[:, :-1], U.expand(K, T, 2))
            A1, b1, c = A.reshape(-1, 1, 2), b.reshape(-1, 1), ctrl.c.detach()
            if objective == "floor":  # rows tightened by the fixed part rho L eps' (the paper's program where infeasible)
                rho = ctrl.spread_floor
                fm = c * rho * torch.linalg.vector_norm(A1 @ L, dim=-1)
                sol = ctrl.layer(A1, b1 + fm, torch.zeros(2, dtype=D), math.sqrt(1 - rho**2) * L, c)
                assert bool(sol.feasible.all())  # one row: the floor is always kept
                ref = (sol.mean + (sol.scale @ eps[..., :2].reshape(-1, 2, 1)).squeeze(-1)
                       + (rho * L @ eps[..., 2:].reshape(-1, 2, 1)).squeeze(-1))
            else:
                sol = ctrl.layer(A1, b1, torch.zeros(2, dtype=D), L, c, spread_weight=_weight(ctrl))
                ref = sol.mean + (sol.scale @ eps.reshape(-1, 2, 1)).squeeze(-1)
            torch.testing.assert_close(du.reshape(-1, 2), ref.detach(), rtol=0, atol=1e-9)
            shrunk = torch.linalg.matrix_norm(sol.scale - L) > 1e-3
            moved = torch.linalg.vector_norm(sol.mean, dim=-1) > 1e-3
            if objective in ("paper", "floor"):
                assert bool(shrunk.any())  # the programs really moved the distribution
            else:  # one row and w > c sqrt(2): the spread is kept, the mean moves
                assert not bool(shrunk.any()) and bool(moved.any())
        else:
            torch.testing.assert_close(du, eps @ L.T, rtol=0, atol=1e-12)
        unsafe = (barrier(st[:, 1:]).amin(-1) < 0).to(D)
        collided += int(unsafe.sum())
        S = (goal(st[:, 1:], v, dyn) + CollisionPenalty(barrier, weight)(st[:, 1:])).sum(-1)
        torch.testing.assert_close(last.costs, S, rtol=1e-12, atol=1e-9)
        w = torch.softmax(-(S - S.min()) / lam, 0)
        torch.testing.assert_close(last.weights, w, rtol=1e-9, atol=1e-12)
        nominal = U + (w[:, None, None] * du).sum(0)
        torch.testing.assert_close(last.nominal, nominal, rtol=0, atol=1e-12)
        torch.testing.assert_close(ctrl.nominal, torch.cat((nominal[1:], ctrl.u_init[None])), rtol=0, atol=1e-12)
        if cls is not ShieldedMPPI:
            torch.testing.assert_close(u, nominal[0], rtol=0, atol=1e-12)
        # the running cost at x_t instead of x_{t+1} gives other costs
        assert float((goal(st[:, :-1], v, dyn).sum(-1) - S).abs().max()) > 1.0
        x = dyn.step(x, u.detach())
    assert not draws  # both calls used the injected draws
    if weight:
        assert collided > 0  # the penalty really entered some costs
    if cls is MPPI:  # MPPI's rollouts hit the obstacle: the penalty is what the weights see
        assert bool((last.costs > 1e4).any())


# --------------------------------------------------------------------- batches, dtypes and their reruns
@pytest.mark.parametrize("cls", ALL)
def test_batch_matches_its_single_environment_reruns_over_several_calls(cls):
    """E = 3 environments over three calls equal three E = 1 controllers given the same draws: each
    environment keeps its own nominal (which differ after the first call)."""
    E, K, T, calls = 3, 16, 5, 3
    gen = torch.Generator().manual_seed(3)
    make = lambda: cls(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), num_samples=K,  # noqa: E731
                       horizon=T, noise_sigma=SIGMA, seed=0).double()  # fmt: skip
    batch = make()
    draws = [torch.randn(E, K, T, batch._noise_width, generator=gen, dtype=D) for _ in range(calls)]
    _feed(batch, list(draws))
    singles = [make() for _ in range(E)]
    for e, ctrl in enumerate(singles):
        _feed(ctrl, [d[e : e + 1] for d in draws])
    xs = torch.tensor([[0.0, 0.0, 0.0], list(NEAR), [3.0, 1.0, 1.0]], dtype=D)
    xe = xs.clone()
    for call in range(calls):
        u = batch(xs)
        for e, ctrl in enumerate(singles):
            ue = ctrl(xe[e : e + 1])[0]
            torch.testing.assert_close(u[e], ue, rtol=0, atol=1e-9)
            torch.testing.assert_close(batch.nominal[e], ctrl.nominal[0], rtol=0, atol=1e-9)
            xe[e] = ctrl.dynamics.step(xe[e], ue.detach())
        xs = batch.dynamics.step(xs, u.detach())
        if call == 0:
            assert float((batch.nominal[0] - batch.nominal[1]).abs().max()) > 1e-2  # distinct nominals


@pytest.mark.parametrize("cls", ALL)
def test_float32_matches_float64_on_the_same_draws(cls):
    """``.double()`` converts every buffer; float32 and float64 controllers agree on the same draws."""
    K, T = 16, 6
    gen = torch.Generator().manual_seed(5)
    make = lambda: cls(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), num_samples=K,  # noqa: E731
                       horizon=T, noise_sigma=SIGMA, lambda_=30.0, u_init=[1.0, 0.0], seed=0)  # fmt: skip
    c32, c64 = make(), make().double()
    draws = [torch.randn(1, K, T, c32._noise_width, generator=gen, dtype=D) for _ in range(2)]
    assert c64.nominal.dtype == D and c64.noise_sigma.dtype == D and c64.barrier.centers.dtype == D
    _feed(c32, list(draws)), _feed(c64, list(draws))
    x32 = torch.tensor([NEAR])
    x64 = x32.double()
    for _ in range(2):
        u32, u64 = c32(x32), c64(x32)  # a float32 state is converted to the module's dtype
        assert u32.dtype == torch.float32 and u64.dtype == D and c64.last.states.dtype == D
        torch.testing.assert_close(u32.double(), u64, rtol=0, atol=2e-4)
        torch.testing.assert_close(c32.last.costs.double(), c64.last.costs, rtol=1e-4, atol=1e-3)
        assert abs(float(c64.last.weights.detach().sum()) - 1.0) < 1e-12
        x64 = c64.dynamics.step(x64, u64.detach())
        x32 = x64.float()
    assert float(u64.detach().abs().max()) > 0.1  # not the trivial zero action


# --------------------------------------------------------------------- the samples' chance constraint
def test_mppi_cbf_sample_violation_rate_is_delta_with_a_partly_reduced_scale():
    """Per row, ``Pr(a^T du < b) <= delta`` with equality where the chance constraint is active. Here the
    single integrator at rest near the obstacle, a correlated ``noise_sigma`` and ``delta = 0.05``: the
    program shrinks the scale along the row to about 2/3 (neither untouched nor collapsed), and the
    Monte Carlo rate of K = 4000 samples is checked two-sided against ``delta`` (at ``alpha = 5``, where the row
    binds so). With ``P`` in place of
    ``P^T`` the rate would be 0.13; with half of ``c``, about 0.2."""
    K, delta = 4000, 0.05
    obs = CircleObstacles([[1.0, 0.0]], [0.5])
    ctrl = MPPICBF(SingleIntegrator2D(), GoalCost([3.0, 1.0]), obs, num_samples=K, horizon=1, delta=delta,
                   noise_sigma=SIGMA, seed=0, objective="explore", alpha=5.0).double()  # fmt: skip
    c = NormalDist().inv_cdf(1 - delta)
    assert ctrl.delta == delta and abs(float(ctrl.c.detach()) - c) < 1e-6  # the default c = Phi^{-1}(1 - delta)
    x = torch.tensor([0.35, 0.1], dtype=D)
    ctrl(x)
    A, b, _ = (t.detach() for t in ctrl.rows(x, torch.zeros(2, dtype=D)))  # the nominal is u_init = 0
    ref = reference_solve(A.numpy(), b.numpy(), np.zeros(2), np.linalg.cholesky(ctrl.noise_sigma.numpy()), c)
    a, b = A[0], b[0]
    P0 = torch.tensor(np.linalg.cholesky(ctrl.noise_sigma.numpy()))
    mu, P = torch.tensor(ref["mean"]), torch.tensor(ref["scale"])
    sd, sd0 = float(torch.linalg.vector_norm(P.T @ a)), float(torch.linalg.vector_norm(P0.T @ a))
    assert ref["dual"][0] > 1e-3 and abs(float(a @ mu - b) - c * sd) < 1e-6  # the row is active ...
    assert 0.5 * sd0 < sd < 0.8 * sd0  # ... and the scale along it only partly reduced
    du = ctrl.last.perturbations[:, 0]
    rate = float(((du @ a) < b).double().mean())
    tol = 4.5 * math.sqrt(delta * (1 - delta) / K)
    assert abs(rate - delta) < tol, rate
    transposed = NormalDist().cdf(-float(a @ mu - b) / float(torch.linalg.vector_norm(P @ a)))
    assert abs(transposed - delta) > 2 * tol  # the orientation of the scale is visible here


def test_controller_delta_and_c():
    make = lambda **kw: MPPICBF(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), **kw)  # noqa: E731
    assert abs(float(make().c) - NormalDist().inv_cdf(1 - 0.002)) < 1e-6 and make().delta == 0.002
    assert abs(float(make(delta=0.1).c) - NormalDist().inv_cdf(0.9)) < 1e-6
    assert abs(float(make(delta=0.1, c=0.7).c) - 0.7) < 1e-6  # c given overrides delta
    assert make(delta=0.1).layer.slack_penalty == 1e4 and make(slack_penalty=3.0).layer.slack_penalty == 3.0


# ------------------------------------------------------------------------------------------- the shield
def _shield_reference(x, u_mppi, L, alpha, c, gamma, dt, form, condition):
    """The chance-constrained CBF-QP of eq. ``simple_QP`` for the single integrator in cvxpy; returns the
    action and the constraint residuals there."""
    centers, radii = (np.array(t) for t in OBS3)
    h = lambda p: ((p - centers) ** 2).sum(-1) - radii**2  # noqa: E731
    if condition == "continuous":  # L_g h u >= -alpha h (no drift, static circles)
        A = 2 * (x - centers)
        lhs = lambda u: A @ u  # noqa: E731
        rhs = -alpha * h(x)
    else:  # h(x+) + grad h(x+) dt (u - u_mppi) >= (1 - gamma) h(x), x+ = x + dt u_mppi
        xp = x + dt * u_mppi
        A = 2 * (xp - centers) * dt
        lhs = lambda u: h(xp) + A @ (u - u_mppi)  # noqa: E731
        rhs = (1 - gamma) * h(x)
    spread = np.linalg.norm(A @ L, axis=-1)  # ||L^T a_j||
    rhs = rhs + c * (spread if form == "gaussian" else spread**2)
    u = cp.Variable(2)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u - u_mppi)), [lhs(u) >= rhs])
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert prob.status == cp.OPTIMAL
    return u.value, lhs(u.value) - rhs


@pytest.mark.parametrize("condition", ["continuous", "discrete"])
@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_shield_matches_cvxpy_with_three_rows_correlated_noise_and_two_environments(form, condition):
    ctrl = _si_ctrl(ShieldedMPPI, form=form, condition=condition, delta=0.05)
    X = torch.tensor([[0.1, 0.1], [0.15, -0.05]], dtype=D)
    u = ctrl(X)
    u_mppi = ctrl.last.nominal[:, 0]
    assert bool((ctrl.last.filter_status == Status.SOLVED.value).all())
    L = np.linalg.cholesky(ctrl.noise_sigma.numpy())
    active = 0
    for e in range(2):
        ref, res = _shield_reference(X[e].numpy(), u_mppi[e].detach().numpy(), L, float(ctrl.alpha.detach()), float(ctrl.c.detach()),
                                     ctrl.gamma, ctrl.dynamics.dt, form, condition)  # fmt: skip
        assert float((u[e] - u_mppi[e]).norm()) > 0.1  # the filter moves this environment's action
        np.testing.assert_allclose(u[e].detach().numpy(), ref, atol=1e-6)
        assert res.min() > -1e-7
        active += int((np.abs(res) < 1e-6).sum())
    assert active >= 2  # rows really bind at the reference


# ---------------------------------------------------------- MPPI-CBF's form and backend, on the same draws
def test_mppi_cbf_paper_form_and_cvxpylayers_backend_on_the_same_draws():
    K, T = 3, 2
    gen = torch.Generator().manual_seed(11)
    draws = [torch.randn(1, K, T, 2, generator=gen, dtype=D)]
    X = torch.tensor([0.1, 0.1], dtype=D)
    out = {}
    for key, kw in {"native": {}, "paper": {"form": "paper"}, "cvxpylayers": {"backend": "cvxpylayers"}}.items():
        ctrl = _si_ctrl(MPPICBF, num_samples=K, horizon=T, **kw, **PAPER)
        assert (ctrl.layer.form, ctrl.layer.backend) == (kw.get("form", "gaussian"), kw.get("backend", "native"))
        _feed(ctrl, list(draws))
        out[key] = (ctrl(X).detach(), ctrl.last, ctrl)
    # the cvxpylayers backend solves the same programs as the native one: where SCS converges (a program it
    # stops short on, which depends on how its iterations round on the machine, is INACCURATE with a usable
    # point, not the optimum), and the action where it converges on all of them
    converged = out["cvxpylayers"][1].status != Status.INACCURATE.value  # (K, T)
    assert bool(converged.any())
    assert bool((out["native"][1].status != Status.INACCURATE.value).all())
    torch.testing.assert_close(out["cvxpylayers"][1].perturbations[converged], out["native"][1].perturbations[converged], rtol=0, atol=2e-5)
    if bool(converged.all()):
        torch.testing.assert_close(out["cvxpylayers"][0], out["native"][0], rtol=0, atol=2e-5)
    # the paper form: every sample is mu + P eps of its own program, solved per instance in cvxpy
    _, last, ctrl = out["paper"]
    U = ctrl.u_init.expand(K, T, 2)
    A, b, _ = (t.detach() for t in ctrl.rows(last.states[:, :-1], U))
    L = np.linalg.cholesky(ctrl.noise_sigma.numpy())
    for k in range(K):
        for t in range(T):
            ref = reference_solve(A[k, t].numpy(), b[k, t].numpy(), np.zeros(2), L, float(ctrl.c.detach()), form="paper")
            du = ref["mean"] + ref["scale"] @ draws[0][0, k, t].numpy()
            np.testing.assert_allclose(last.perturbations[k, t].detach().numpy(), du, atol=1e-5)
    assert float((out["paper"][1].perturbations - out["native"][1].perturbations).abs().max()) > 1e-2  # the form matters


def test_mppi_cbf_slack_penalty_other_than_1e4_against_the_reference():
    """rho = 0.5 next to the obstacles: cheaper to pay slack than to move, so the solves use slack; each
    step's solution equals the per-instance reference at rho = 0.5 (and not the one at 1e4)."""
    rho = 0.5
    ctrl = _si_ctrl(MPPICBF, num_samples=2, horizon=2, slack_penalty=rho, **PAPER)
    x = torch.tensor([0.4, 0.3], dtype=D)
    ctrl(x)
    last = ctrl.last
    A, b, _ = (t.detach() for t in ctrl.rows(last.states[:, :-1], ctrl.u_init.expand(2, 2, 2)))
    L = np.linalg.cholesky(ctrl.noise_sigma.numpy())
    used = 0
    for k in range(2):
        for t in range(2):
            ref = reference_solve(A[k, t].numpy(), b[k, t].numpy(), np.zeros(2), L, float(ctrl.c.detach()), slack_penalty=rho)
            np.testing.assert_allclose(last.slack[k, t].detach().numpy(), np.maximum(ref["slack"], 0), atol=1e-5)
            hard = reference_solve(A[k, t].numpy(), b[k, t].numpy(), np.zeros(2), L, float(ctrl.c.detach()))
            used += int(ref["slack"].max() > 1e-3 and np.abs(ref["slack"] - hard["slack"]).max() > 1e-3)
    assert used >= 1  # rho changes the solution here
    assert bool((last.status == Status.INFEASIBLE.value).any())


# ---------------------------------------------------------------------------- statuses of the solves
def test_native_non_convergence_is_reported_as_inaccurate():
    """Two binding circles (general rows): the collapsed-row stage serves these programs; without it (taken out
    of this solver's table) they need the interior point, and with a budget of one iteration the ones it does
    not finish are INACCURATE, exactly those the solver reports not converged. With the stage back none is
    INACCURATE. (The paper's objective: its programs are solved with the controller's ``P0`` and ``c`` as
    given.)"""
    ctrl = _si_ctrl(MPPICBF, **PAPER)
    X = torch.tensor([[0.1, 0.1], [0.15, -0.05]], dtype=D)
    ctrl(X)
    assert bool((ctrl.last.status == Status.SOLVED.value).all())
    solver = ctrl.layer.solver
    solver.STAGES = tuple(s for s in type(solver).STAGES if s.name != "collapsed row")
    solver.max_iter = 1
    U = ctrl.nominal.clone()
    u = ctrl(X)
    last = ctrl.last
    assert bool(torch.isfinite(u).all())
    A, b, _ = ctrl.rows(last.states[:, :, :-1], U[:, None].expand(2, 16, 4, 2))
    n = 2 * 16 * 4
    A, b = A.detach().reshape(n, 3, 2), b.detach().reshape(n, 3)
    P0, c = ctrl.noise_scale.expand(n, 2, 2), ctrl.c.detach().expand(n)
    # the same programs solved the same way (the controller's rows carry alpha's gradient: A requiring grad)
    *_, converged = solver(A.requires_grad_(), b, torch.zeros(n, 2, dtype=D), P0, c)
    inaccurate = last.status.reshape(-1) == Status.INACCURATE.value
    assert torch.equal(inaccurate, ~converged)
    assert 0 < int(inaccurate.sum()) < n  # some finish in one iteration, most do not
    # with the collapsed-row stage back it certifies them (one iteration of the interior point is then enough for
    # what is left), with or without gradient: every status SOLVED or INFEASIBLE
    del solver.STAGES
    for grad in (True, False):
        with torch.set_grad_enabled(grad):
            ctrl.nominal.data.copy_(U)
            ctrl(X)
        assert not bool((ctrl.last.status == Status.INACCURATE.value).any()), grad


def test_feasibility_threshold_at_the_boundary():
    """Slack up to ``tol (1 + |b|)`` counts as zero (tol 1e-6 in float64, 1e-3 in float32)."""
    for dtype, tol in ((D, 1e-6), (torch.float32, 1e-3)):
        assert feasibility_tolerance(dtype) == tol
        b = torch.tensor([[0.0], [3.0], [0.0], [3.0]], dtype=dtype)
        bound = tol * (1 + b.abs())
        slack = bound * torch.tensor([[0.999], [0.999], [1.001], [1.001]], dtype=dtype)
        feasible, status = SafeDistributionLayer.status(slack, b, torch.ones(4, dtype=torch.bool))
        assert feasible.tolist() == [True, True, False, False]
        assert status.tolist() == [Status.SOLVED, Status.SOLVED, Status.INFEASIBLE, Status.INFEASIBLE]
        _, status = SafeDistributionLayer.status(slack, b, torch.tensor([True, False, True, False]))
        assert status.tolist() == [Status.SOLVED, Status.INACCURATE, Status.INFEASIBLE, Status.INACCURATE]


# -------------------------------------------------------------------------------------------- devices
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device for the generator")
@pytest.mark.parametrize("cls", ALL)
def test_generator_on_another_device_seeds_the_controllers(cls):
    """A CUDA generator drives a CPU controller: it seeds one on the CPU, reproducibly."""
    make = lambda g: cls(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), num_samples=16,  # noqa: E731
                         horizon=4, generator=g)  # fmt: skip
    x = torch.tensor([0.5, 0.2, 0.4])
    a, b, c = (make(torch.Generator(device="cuda").manual_seed(s))(x) for s in (1, 1, 2))
    assert a.device.type == "cpu" and torch.equal(a, b) and not torch.allclose(a, c)


def test_shield_filters_at_the_time_of_the_call_for_moving_obstacles():
    """A moving circle ``c(t) = c0 + v t``: the QP at time ``t`` has ``L_g h u >= -alpha h - dh/dt`` with
    ``h = ||p - c(t)||^2 - r^2`` and ``dh/dt = -2 (p - c(t)) . v`` (cvxpy), and differs from the one at 0."""
    c0, v, r = np.array([0.9, 0.2]), np.array([-0.4, 0.3]), 0.4
    obs = CircleObstacles([c0.tolist()], [r], velocities=[v.tolist()])
    x = torch.tensor([0.1, 0.1], dtype=D)
    L = None
    actions = {}
    for t in (0.0, 0.8):
        ctrl = ShieldedMPPI(SingleIntegrator2D(), GoalCost([3.0, 3.0]), obs, num_samples=8, horizon=3,
                            noise_sigma=SMALL_SIGMA, u_init=[1.5, 1.0], seed=0, alpha=5.0).double()  # fmt: skip
        u = ctrl(x, t).detach()
        u_mppi = ctrl.last.nominal[0].detach().numpy()
        L = np.linalg.cholesky(ctrl.noise_sigma.numpy())
        d = x.numpy() - (c0 + v * t)
        a = 2 * d
        rhs = -float(ctrl.alpha.detach()) * (d @ d - r**2) + 2 * d @ v + float(ctrl.c.detach()) * np.linalg.norm(a @ L)
        z = cp.Variable(2)
        cp.Problem(cp.Minimize(cp.sum_squares(z - u_mppi)), [a @ z >= rhs]).solve(solver=cp.CLARABEL)
        assert float(np.linalg.norm(u.numpy() - u_mppi)) > 0.1  # the filter is active
        np.testing.assert_allclose(u.numpy(), z.value, atol=1e-6)
        actions[t] = u
    assert float((actions[0.0] - actions[0.8]).abs().max()) > 1e-2


def test_unknown_option_lists_the_controller_specific_options():
    for cls in (ShieldedMPPI, MPPICBF):
        with pytest.raises(ValueError, match=r"unknown option\(s\) \['bogus'\]; valid options are .*filter_penalty"):
            cls(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), bogus=1)


def test_load_state_dict_adopts_the_saved_batch():
    make = lambda **kw: MPPI(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), num_samples=4,  # noqa: E731
                             horizon=3, seed=0, **kw)  # fmt: skip
    batched, single = make(), make()
    batched(torch.zeros(2, 3)), single(torch.zeros(3))
    for src, x, other in ((batched, torch.zeros(2, 3), torch.zeros(3, 3)), (single, torch.zeros(3), torch.zeros(2, 3))):
        dst = make(num_envs=5)  # a batch the saved state replaces
        dst.load_state_dict(src.state_dict())
        assert torch.equal(dst.nominal, src.nominal) and dst.clock.shape == src.nominal.shape[:-2]
        assert dst(x).shape == x.shape[:-1] + (2,)  # runs on the saved batch ...
        with pytest.raises(ValueError, match="the batch of this controller"):
            dst(other)  # ... and only on it
    # the same batch: the state is loaded in place and the clock is kept
    batched.load_state_dict(single.state_dict() | {"nominal": torch.ones(2, 3, 2)})
    assert torch.equal(batched.nominal, torch.ones(2, 3, 2)) and torch.allclose(batched.clock, torch.full((2,), 0.05))
    missing = {k: v for k, v in single.state_dict().items() if k != "nominal"}
    assert "nominal" in single.load_state_dict(missing, strict=False).missing_keys


def test_filter_action_status_threshold_penalty_and_non_finite_rows():
    """The action QP on hand-made halfspaces ``d_1 >= a`` and ``d_1 <= a - g`` (contradictory by ``g``):
    the least-violating point's slack decides SOLVED (``<= 1e-6 (1 + |r|)`` in float64) or INFEASIBLE, per
    environment; the softening weight is the one given; an environment with a NaN row keeps its action
    and leaves the others alone."""
    ctrl = _si_ctrl(ShieldedMPPI, obs=([[1.0, 0.0]], [0.5]))
    A = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=D).expand(4, 2, 2).clone()
    A[3, 0, 0] = math.nan
    r = torch.tensor([[3.0, -(3.0 - 2e-6)], [3.0, -(3.0 - 6e-6)], [1.0, -2.0], [1.0, -2.0]], dtype=D)
    u = torch.tensor([0.0, 0.5], dtype=D).expand(4, 2)
    out, slack, status = filter_action(ctrl, A, r, u, 1e6)
    bound = 1e-6 * (1 + r.abs())
    assert 0.3 * bound[0, 0] < slack[0, 0] <= bound[0, 0]  # within tolerance, not far below it
    assert bound[1, 0] < slack[1, 0] < 1.2 * bound[1, 0]  # just beyond it
    assert status.shape == (4,) and status.tolist() == [Status.SOLVED, Status.INFEASIBLE, Status.SOLVED, Status.INFEASIBLE]
    torch.testing.assert_close(out[2], torch.tensor([1.0, 0.5], dtype=D))  # the feasible projection
    torch.testing.assert_close(out[3], u[3])  # the NaN row: the action is kept
    # rho = 10: min d^2 + 10 (3 - d)^2 gives d = 30/11, the slack 3/11
    out, slack, status = filter_action(ctrl, A[:1], r[:1], u[:1], 10.0)
    torch.testing.assert_close(out[0], torch.tensor([30 / 11, 0.5], dtype=D))
    torch.testing.assert_close(slack[0], torch.tensor([3 / 11, 0.0], dtype=D))
    assert status.tolist() == [Status.INFEASIBLE]


def test_shield_margin_uses_the_disturbance_when_given():
    """With ``disturbance_sigma`` the shield's margin is ``c ||L_w^T a_j||`` of the disturbance, not of the
    sampling covariance."""
    x, u = torch.tensor([[0.1, 0.1]], dtype=D), torch.tensor([[1.5, 1.5]], dtype=D)
    for dist in (None, [0.3, 0.05]):
        ctrl = _si_ctrl(ShieldedMPPI, disturbance_sigma=dist)
        A, b, _ = ctrl.rows(x, u)
        Af, rf = ctrl.filter_rows(x, u)
        L = np.linalg.cholesky(ctrl.noise_sigma.numpy()) if dist is None else np.diag(dist)
        margin = float(ctrl.c.detach()) * np.linalg.norm(A[0].detach().numpy() @ L, axis=-1)
        torch.testing.assert_close(Af, A)
        np.testing.assert_allclose((rf - b)[0].detach().numpy(), margin, rtol=1e-6)


def test_mppi_cbf_with_limits_and_a_disturbance_against_references():
    """Action limits as rows (``limits="rows"``, the paper's objective) and a known disturbance: each step's
    program has the barrier rows tightened to the stricter of the decay condition and the next state's chance
    constraint (``relu(c ||L_w^T a_j|| + alpha h - h / dt)``) and the limit rows ``+-e_i`` (written out here, not from ``ctrl.rows``), the applied
    control is the clamped ``U + mu + P eps`` and the states its Euler rollout; the returned action is the
    projection of ``U_0`` onto the tightened halfspaces and the limits (cvxpy)."""
    K, T, lo, hi = 4, 2, [-0.5, -0.5], [1.6, 1.5]
    Lw = np.diag([0.2, 0.1])
    # a cheap slack (rho = 0.05): the programs give up the limit rows' margin, so samples get clamped
    ctrl = _si_ctrl(MPPICBF, num_samples=K, horizon=T, u_min=lo, u_max=hi, disturbance_sigma=[0.2, 0.1], slack_penalty=0.05,
                    **PAPER)
    gen = torch.Generator().manual_seed(2)
    draws = _feed(ctrl, [torch.randn(1, K, T, 2, generator=gen, dtype=D)])
    eps = draws[0][0].clone()
    x = torch.tensor([0.1, 0.1], dtype=D)
    u = ctrl(x).detach()
    last = ctrl.last
    st, du = last.states.detach(), last.perturbations.detach()
    U = ctrl.u_init.expand(T, 2)
    centers, radii = (torch.tensor(t, dtype=D) for t in OBS3)
    alpha, c, dt = float(ctrl.alpha.detach()), float(ctrl.c.detach()), ctrl.dynamics.dt
    P0 = torch.tensor(np.linalg.cholesky(ctrl.noise_sigma.numpy()))
    clamped = 0
    for k in range(K):
        for t in range(T):
            p = st[k, t]
            a = 2 * (p - centers)  # (3, 2) barrier rows on the perturbation of U_t
            h = ((p - centers) ** 2).sum(-1) - radii**2
            m_w = c * torch.linalg.vector_norm(a @ torch.tensor(Lw), dim=-1)
            b = -alpha * h - a @ U[t] + (m_w + alpha * h - h / dt).clamp_min(0.0)  # the next-state chance row where stricter
            eye = torch.eye(2, dtype=D)
            A = torch.cat((a, eye, -eye))
            b = torch.cat((b, torch.tensor(lo, dtype=D) - U[t], U[t] - torch.tensor(hi, dtype=D)))
            ref = reference_solve(A.numpy(), b.numpy(), np.zeros(2), P0.numpy(), c, slack_penalty=0.05)
            v = U[t] + torch.tensor(ref["mean"] + ref["scale"] @ eps[k, t].numpy())
            v_clamped = v.clamp(ctrl.u_min, ctrl.u_max)
            clamped += int(float((v - v_clamped).abs().max()) > 1e-9)
            torch.testing.assert_close(du[k, t], v_clamped - U[t], rtol=0, atol=1e-5)
            # the slack shows the tightening (with a cheap slack the samples themselves may not)
            np.testing.assert_allclose(last.slack[k, t].detach().numpy(), np.maximum(ref["slack"], 0), atol=1e-5)
            torch.testing.assert_close(st[k, t + 1], p + ctrl.dynamics.dt * (U[t] + du[k, t]), rtol=0, atol=1e-12)
    # the action: the projection of the updated U_0 onto the chance-constrained halfspaces and the limits
    a = 2 * (x - centers).numpy()
    h = (((x - centers) ** 2).sum(-1) - radii**2).numpy()
    rhs = -alpha * h + np.maximum(c * np.linalg.norm(a @ Lw, axis=-1) + alpha * h - h / dt, 0.0)
    u0 = last.nominal[0].detach().numpy()
    assert (a @ u0 - rhs).min() < -0.1  # U_0 (the samples paid slack) violates them: the filter is active
    z = cp.Variable(2)
    cons = [a @ z >= rhs, z >= lo, z <= hi]
    cp.Problem(cp.Minimize(cp.sum_squares(z - u0)), cons).solve(solver=cp.CLARABEL, tol_gap_abs=1e-10,
                                                                 tol_gap_rel=1e-10, tol_feas=1e-10)  # fmt: skip
    np.testing.assert_allclose(u.numpy(), z.value, atol=1e-6)
    assert last.filter_status.tolist() == Status.SOLVED
    assert clamped >= 1  # some sampled controls hit a limit and were clamped


def test_mppi_with_limits_and_a_moving_obstacle_against_references():
    """MPPI clamps the sampled controls to the limits (the update uses the clamped perturbations) and
    penalises a predicted state colliding with the obstacle where the obstacle is at that state's time."""
    K, T, lo, hi, t0 = 64, 6, [-1.0, -1.0], [1.8, 1.2], 0.7
    obs = CircleObstacles([[1.1, 0.5]], [0.4], velocities=[[-0.5, 0.0]])
    goal = GoalCost([3.0, 1.0])
    ctrl = MPPI(SingleIntegrator2D(), goal, obs, num_samples=K, horizon=T, noise_sigma=SIGMA, u_init=[1.5, 0.5],
                u_min=lo, u_max=hi, seed=0).double()  # fmt: skip
    gen = torch.Generator().manual_seed(4)
    eps = torch.randn(1, K, T, 2, generator=gen, dtype=D)
    _feed(ctrl, [eps.clone()])
    x = torch.tensor([0.2, 0.3], dtype=D)
    ctrl(x, t0)
    last = ctrl.last
    L = torch.tensor(np.linalg.cholesky(ctrl.noise_sigma.numpy()))
    U = ctrl.u_init.expand(T, 2)
    v = (U + eps[0] @ L.T).clamp(ctrl.u_min, ctrl.u_max)  # the limits in the float32 they were given as
    assert float((v - (U + eps[0] @ L.T)).abs().max()) > 0.1  # clamping happened
    torch.testing.assert_close(last.perturbations, v - U, rtol=0, atol=1e-12)
    st = last.states
    torch.testing.assert_close(st[:, 1:], st[:, :-1] + ctrl.dynamics.dt * v, rtol=0, atol=1e-12)
    times = t0 + ctrl.dynamics.dt * torch.arange(1, T + 1, dtype=D)
    hit = obs(st[:, 1:], times.expand(K, T)).amin(-1) < 0
    hit_static = obs(st[:, 1:], torch.full((K, T), t0, dtype=D)).amin(-1) < 0
    assert bool((hit != hit_static).any())  # where the obstacle is when matters here
    S = (goal(st[:, 1:], v, ctrl.dynamics) + 1e4 * hit.to(D)).sum(-1)
    torch.testing.assert_close(last.costs, S, rtol=1e-12, atol=1e-9)
    assert last.status.dtype == torch.int64 and last.status.shape == (K, T) and not bool(last.status.any())


def test_collision_penalty_boundary_dtype_time_and_weight():
    """``weight 1[min_j h_j(x, t) < 0]``: the boundary ``h = 0`` is safe, the result has the states' dtype,
    the time moves the obstacle, and a negative weight is an error naming it."""
    obs = CircleObstacles([[0.0, 0.0]], [1.0], velocities=[[1.0, 0.0]])
    pen = CollisionPenalty(obs, 7.0)
    x = torch.tensor([[1.0, 0.0], [0.5, 0.0], [2.0, 0.0]], dtype=D)  # on the boundary, inside, outside at t = 0
    out = pen(x, torch.zeros(3, dtype=D))
    assert out.dtype == D and out.tolist() == [0.0, 7.0, 0.0]
    assert pen(x, torch.full((3,), 1.5, dtype=D)).tolist() == [7.0, 0.0, 7.0]  # the centre is at (1.5, 0)
    with pytest.raises(ValueError, match="weight: expected a finite float >= 0"):
        CollisionPenalty(obs, -1.0)


def test_mppi_cbf_rows_at_the_predicted_times_of_a_moving_obstacle():
    """Each horizon step's program is built at its time ``t + k dt`` (moving obstacle): the samples are
    ``mu + P eps`` of the programs at those times, which differ from the programs at the call's time."""
    K, T, t0 = 6, 3, 0.7
    obs = CircleObstacles([[0.9, 0.3]], [0.4], velocities=[[-0.8, 0.2]])
    ctrl = MPPICBF(SingleIntegrator2D(), GoalCost([3.0, 3.0]), obs, num_samples=K, horizon=T, noise_sigma=SMALL_SIGMA,
                   u_init=[1.0, 0.5], seed=0, objective="explore").double()  # fmt: skip
    gen = torch.Generator().manual_seed(9)
    eps = torch.randn(1, K, T, 2, generator=gen, dtype=D)
    _feed(ctrl, [eps.clone()])
    ctrl(torch.tensor([0.1, 0.1], dtype=D), t0)
    st, du = ctrl.last.states.detach(), ctrl.last.perturbations.detach()
    U = ctrl.u_init.expand(K, T, 2)
    L = ctrl.noise_scale
    times = t0 + ctrl.dynamics.dt * torch.arange(T, dtype=D)

    def samples(tt):
        A, b, _ = (v.detach() for v in ctrl.rows(st[:, :-1], U, tt))
        sol = ctrl.layer(A.reshape(-1, 1, 2), b.reshape(-1, 1), torch.zeros(2, dtype=D), L, ctrl.c.detach(),
                         spread_weight=_weight(ctrl))
        return (sol.mean + (sol.scale @ eps[0].reshape(-1, 2, 1)).squeeze(-1)).detach()

    ref = samples(times.expand(K, T))
    torch.testing.assert_close(du.reshape(-1, 2), ref, rtol=0, atol=1e-9)
    assert float((ref - samples(torch.full((K, T), t0, dtype=D))).abs().max()) > 1e-3  # the times matter here


class _BlowUp(SingleIntegrator2D):
    """The single integrator, except that a control with ``u_1 > 0.6`` throws the state to ``to``: ``1e200``
    (finite, but ``h = ||p - o||^2 - r^2`` overflows to inf there) or ``inf`` (the rows ``A`` too are non-finite)."""

    def __init__(self, to: float = 1e200):
        super().__init__()
        self.to = to

    def step(self, x, u):
        return torch.where((u[..., 1:] > 0.6), torch.full_like(x, self.to), super().step(x, u))


@pytest.mark.parametrize("to", [1e200, math.inf])
def test_mppi_cbf_void_rows_for_samples_whose_state_blew_up(to):
    """A sample whose state blew up (finite rows ``A`` but ``b = -inf``, or a non-finite ``A`` too) gets the void
    row ``0 >= 0``: its later solves are SOLVED without slack, its cost is non-finite and its weight zero, the
    other samples (in the same batched solve) are the per-step programs' ``mu + P eps``, and the action is finite."""
    K, T = 16, 3
    obs = CircleObstacles(*OBS3)
    ctrl = MPPICBF(_BlowUp(to), GoalCost([3.0, 3.0]), obs, num_samples=K, horizon=T, noise_sigma=SMALL_SIGMA,
                   u_init=[1.5, 0.5], seed=0, objective="explore").double()  # fmt: skip
    gen = torch.Generator().manual_seed(1)
    eps = torch.randn(1, K, T, 2, generator=gen, dtype=D)
    _feed(ctrl, [eps.clone()])
    u = ctrl(torch.tensor([0.1, 0.1], dtype=D))
    last = ctrl.last
    assert bool(torch.isfinite(u).all())
    blown = (last.states[:, 1] == to).all(-1)
    assert 0 < int(blown.sum()) < K  # some samples blew up at the first step, not all
    A, b, _ = (v.detach() for v in ctrl.rows(last.states[:, 1], ctrl.u_init.expand(K, 2)))
    assert not bool(torch.isfinite(b[blown]).any())  # the case claimed: b non-finite, A finite only for 1e200
    assert bool(torch.isfinite(A[blown]).all()) if to < math.inf else not bool(torch.isfinite(A[blown]).all(-1).any())
    assert bool((last.status[blown, 1:] == Status.SOLVED.value).all()) and float(last.slack[blown].abs().max()) < 1e-12
    assert not bool(torch.isfinite(last.costs[blown]).any()) and float(last.weights[blown].abs().max()) == 0.0
    # void rows leave the nominal distribution: the blown samples' later perturbations are P0 eps
    P0 = ctrl.noise_scale
    torch.testing.assert_close(last.perturbations[blown, 1:].detach(), eps[0, blown, 1:] @ P0.T, rtol=0, atol=1e-9)
    ok = ~blown
    A, b, _ = (v.detach() for v in ctrl.rows(last.states[ok, 1], ctrl.u_init.expand(int(ok.sum()), 2)))
    sol = ctrl.layer(A, b, torch.zeros(2, dtype=D), ctrl.noise_scale, ctrl.c.detach(), spread_weight=_weight(ctrl))
    ref = sol.mean + (sol.scale @ eps[0, ok, 1].unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(last.perturbations[ok, 1].detach(), ref.detach(), rtol=0, atol=1e-9)
    assert float((ref.detach() - eps[0, ok, 1] @ P0.T).abs().max()) > 1e-3  # their programs are not void


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_void_rows_against_isfinite(dtype):
    """``void_rows`` voids exactly the rows with a non-finite entry of ``A`` or ``b`` (``torch.isfinite``), and
    those marked in ``also``; every other row is returned unchanged, huge finite entries included."""
    from torch_mppi_cbf.controllers.mppi_cbf import void_rows

    gen = torch.Generator().manual_seed(5)
    A = torch.randn(40, 6, 3, generator=gen, dtype=dtype) * 1e3
    b = torch.randn(40, 6, generator=gen, dtype=dtype)
    big = torch.finfo(dtype).max
    A[0, 1, 2], A[1, 0, 0], A[2, 5, 1], b[3, 2], b[4, 4], A[5, 3] = math.inf, -math.inf, math.nan, -math.inf, math.nan, big
    b[6, 0] = big
    also = torch.zeros(40, 6, dtype=torch.bool)
    also[7, 1] = True
    want = ~(torch.isfinite(A).all(-1) & torch.isfinite(b)) | also
    assert int(want.sum()) == 6
    Av, bv = void_rows(A, b, also)
    assert torch.equal(Av, torch.where(want.unsqueeze(-1), 0.0, A)) and torch.equal(bv, torch.where(want, 0.0, b))
    Av, bv = void_rows(A, b)
    assert torch.equal(bv == 0, ~torch.isfinite(b) | ~torch.isfinite(A).all(-1) | (b == 0))


def test_mppi_cbf_collision_penalty_at_the_predicted_times():
    """MPPI-CBF with a collision penalty, starting inside a moving obstacle (the programs use slack): the
    penalty of each predicted state is taken where the obstacle is at that state's time."""
    K, T, t0 = 16, 4, 0.3
    obs = CircleObstacles([[0.3, 0.2]], [0.3], velocities=[[2.0, 0.0]])
    goal = GoalCost([3.0, 3.0])
    ctrl = MPPICBF(SingleIntegrator2D(), goal, obs, num_samples=K, horizon=T, noise_sigma=SIGMA, u_init=[1.0, 0.0],
                   collision_penalty=100.0, seed=0).double()  # fmt: skip
    ctrl(torch.tensor([0.85, 0.25], dtype=D), t0)
    last = ctrl.last
    st, v = last.states.detach(), ctrl.u_init + last.perturbations.detach()
    times = (t0 + ctrl.dynamics.dt * torch.arange(1, T + 1, dtype=D)).expand(K, T)
    hit = obs(st[:, 1:], times).amin(-1) < 0
    assert bool((hit != (obs(st[:, 1:], torch.full((K, T), t0, dtype=D)).amin(-1) < 0)).any())  # time matters
    torch.testing.assert_close(last.costs.detach(), (goal(st[:, 1:], v, ctrl.dynamics) + 100.0 * hit.to(D)).sum(-1))


@pytest.mark.parametrize("cls", (ShieldedMPPI, MPPICBF))
def test_filter_penalty_is_validated_and_kept(cls):
    make = lambda p: cls(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), filter_penalty=p)  # noqa: E731
    assert make(0.5).filter_penalty == 0.5 and make(3).filter_penalty == 3.0 and make(1e6).filter_penalty == 1e6
    assert isinstance(make(3).filter_penalty, float)
    for bad in (0.0, -1.0, math.inf, math.nan, True, "1e6", None):
        with pytest.raises(ValueError, match="filter_penalty: expected a finite float > 0"):
            make(bad)


def test_goal_cost_per_environment_goals_against_the_formula():
    """``q = w_pos ||p_d[e] - p||^2 + w_vel (v_d - v)^2`` with one goal per environment, states ``(E, K, n)``."""
    goals = torch.tensor([[4.0, 4.0], [1.0, -2.0]], dtype=D)
    cost = GoalCost(goals, v_des=1.5, w_pos=3.0, w_vel=0.5).double()
    x = torch.tensor([[[0.0, 1.0, 0.3], [2.0, 2.0, 0.0]], [[1.0, 0.0, 1.0], [0.0, 0.0, 0.0]]], dtype=D)
    u = torch.tensor([0.5, 0.1], dtype=D)
    ref = 3.0 * ((goals[:, None] - x[..., :2]) ** 2).sum(-1) + 0.5 * (1.5 - 0.5) ** 2
    torch.testing.assert_close(cost(x, u, Unicycle()), ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_disturbance_margin_closed_form_and_zero_without_a_disturbance(form):
    """``disturbance_margin(A)`` is ``c ||L_w^T a_j||`` (its square for ``form="paper"``) per row, ``(..., J)``, with
    the disturbance's factor ``L_w`` (a full ``(m, m)`` one here); without ``disturbance_sigma``, zeros of that shape."""
    Lw = np.array([[0.3, 0.0], [0.2, 0.1]])
    A = torch.tensor([[[[1.0, -2.0], [0.5, 0.4]]] * 3] * 2, dtype=D) * torch.arange(1.0, 4.0, dtype=D)[:, None, None]
    assert A.shape == (2, 3, 2, 2)
    ctrl = _si_ctrl(MPPICBF, disturbance_sigma=Lw.tolist(), form=form, c=1.7)
    # the controller holds L_w and c in float32 before .double(): the reference uses the values it holds
    L, c = ctrl.disturbance_scale.numpy(), float(ctrl.c.detach())
    np.testing.assert_allclose(L, Lw, rtol=1e-7, atol=0)
    assert abs(c - 1.7) < 1e-6
    spread = np.linalg.norm(A.numpy() @ L, axis=-1)
    ref = c * (spread if form == "gaussian" else spread**2)
    assert np.abs(spread - spread**2).min() > 0.05  # the forms differ on these rows
    np.testing.assert_allclose(ctrl.disturbance_margin(A).detach().numpy(), ref, rtol=1e-12)
    none = _si_ctrl(MPPICBF, form=form).disturbance_margin(A)
    assert none.shape == (2, 3, 2) and bool((none == 0).all())


def test_compile_capacity_is_validated_and_sets_the_compiled_solver():
    """``compile_capacity`` (default 0) is kept and becomes the capacity of the compiled step's bounded native
    solver; ``compile=True`` needs the native backend. (Construction only: nothing is compiled before a call.)"""
    from torch_mppi_cbf.solver.native import NativeSafeDistribution

    make = lambda **kw: MPPICBF(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), **kw)  # noqa: E731
    for kw, capacity in (({}, 0), ({"compile_capacity": 5, "form": "paper", "slack_penalty": 50.0}, 5)):
        ctrl = make(compile=True, u_min=[-1.0, -2.0], limits="rows", **kw)  # J = 1 barrier row + 2 limit rows
        solver = ctrl.layer.solver
        assert ctrl.compile_capacity == capacity and isinstance(solver, NativeSafeDistribution)
        assert solver.fallback == "bounded" and solver.capacity == capacity
        assert (solver.m, solver.J, solver.form) == (2, 3, kw.get("form", "gaussian"))
        assert solver.slack_penalty == kw.get("slack_penalty", 1e4)
    assert make(compile_capacity=3).compile_capacity == 3
    for bad in (-1, True, 2.5, "3", None):
        with pytest.raises(ValueError, match="compile_capacity: expected an int >= 0"):
            make(compile_capacity=bad)
    with pytest.raises(ValueError, match="compile: needs backend='native'"):
        make(compile=True, backend="cvxpylayers")


def test_mppi_cbf_action_filter_at_the_time_of_the_call_for_moving_obstacles():
    """With a known disturbance MPPI-CBF filters its action: the projection of ``U_0`` onto
    ``L_g h u >= -alpha h - dh/dt + relu(c ||L_w^T a|| + alpha h - h / dt)`` with the moving circle where it is at the call's time
    ``t`` (``h = ||p - c(t)||^2 - r^2``, ``dh/dt = -2 (p - c(t)) . v``; cvxpy), not where it was at 0."""
    c0, w, r, t = np.array([0.9, 0.2]), np.array([-0.4, 0.3]), 0.4, 0.8
    Lw = np.diag([0.2, 0.1])
    obs = CircleObstacles([c0.tolist()], [r], velocities=[w.tolist()])
    ctrl = MPPICBF(SingleIntegrator2D(), GoalCost([3.0, 3.0]), obs, num_samples=8, horizon=3, noise_sigma=SMALL_SIGMA,
                   u_init=[1.5, 1.0], disturbance_sigma=[0.2, 0.1], slack_penalty=0.05, seed=0, alpha=5.0).double()  # fmt: skip
    x = torch.tensor([0.1, 0.1], dtype=D)
    u = ctrl(x, t).detach().numpy()
    u0 = ctrl.last.nominal[0].detach().numpy()
    alpha, c = float(ctrl.alpha.detach()), float(ctrl.c.detach())
    projections = []
    for time in (t, 0.0):
        d = x.numpy() - (c0 + w * time)
        a = 2 * d
        h = d @ d - r**2
        rhs = -alpha * h + 2 * d @ w + max(c * np.linalg.norm(a @ Lw) + alpha * h - h / ctrl.dynamics.dt, 0.0)
        z = cp.Variable(2)
        cp.Problem(cp.Minimize(cp.sum_squares(z - u0)), [a @ z >= rhs]).solve(solver=cp.CLARABEL, tol_gap_abs=1e-10,
                                                                           tol_gap_rel=1e-10, tol_feas=1e-10)  # fmt: skip
        projections.append(z.value)
    assert float(np.linalg.norm(u - u0)) > 0.1  # the filter is active
    assert float(np.linalg.norm(projections[0] - projections[1])) > 1e-2  # the obstacle's motion matters
    np.testing.assert_allclose(u, projections[0], atol=1e-6)
    assert ctrl.last.filter_status.tolist() == Status.SOLVED


def test_action_limits_scalars_infinities_equal_bounds_dtype_and_refusals():
    """``u_min``/``u_max``: a scalar is every channel's limit, ``-inf``/``inf`` is no limit, equal bounds are allowed,
    both (and the disturbance factor) are held in the default dtype; NaN, the wrong infinity and ``u_min > u_max``
    are refused, naming the bound; ``disturbance_sigma``: a scalar, ``(m,)`` deviations or an ``(m, m)`` factor,
    non-finite, negative, misshapen or non-numeric values refused."""
    def make(**kw):
        return MPPI(SingleIntegrator2D(), GoalCost([3.0, 3.0]), CircleObstacles(*OBS3), num_samples=2, horizon=1, **kw)

    ctrl = make(u_min=-1.0, u_max=torch.tensor([math.inf, -1.0], dtype=D), u_init=[-1.0, -1.0],
                disturbance_sigma=torch.tensor([0.1, 0.2], dtype=D))
    assert torch.equal(ctrl.u_min, torch.tensor([-1.0, -1.0])) and torch.equal(ctrl.u_max, torch.tensor([math.inf, -1.0]))
    assert ctrl.u_min.dtype == ctrl.u_max.dtype == ctrl.disturbance_scale.dtype == torch.get_default_dtype()
    assert torch.equal(ctrl.disturbance_scale, torch.diag(torch.tensor([0.1, 0.2])))
    assert torch.equal(make(u_min=[-math.inf, -2.0]).u_min, torch.tensor([-math.inf, -2.0]))
    # the disturbance: a scalar is every channel's standard deviation, an (m, m) factor is kept as given
    assert torch.equal(make(disturbance_sigma=0.3).disturbance_scale, torch.diag(torch.tensor([0.3, 0.3])))
    assert torch.equal(make(disturbance_sigma=[0.0, 0.1]).disturbance_scale, torch.diag(torch.tensor([0.0, 0.1])))
    factor = [[0.1, 0.0], [0.05, 0.2]]
    assert torch.equal(make(disturbance_sigma=factor).disturbance_scale, torch.tensor(factor))
    for kw, match in (
        (dict(u_min=[math.nan, 0.0]), r"^u_min: expected numbers or -inf \(no limit\)"),
        (dict(u_min=[math.inf, 0.0]), r"^u_min: expected numbers or -inf \(no limit\)"),
        (dict(u_max=[1.0, math.nan]), r"^u_max: expected numbers or inf \(no limit\)"),
        (dict(u_max=[-math.inf, 1.0]), r"^u_max: expected numbers or inf \(no limit\)"),
        (dict(u_min=[0.5, -1.0], u_max=[0.4, 1.0]), r"^u_min, u_max: expected u_min <= u_max per channel"),
        (dict(disturbance_sigma=[0.1, math.nan]), r"^disturbance_sigma: expected finite standard deviations >= 0"),
        (dict(disturbance_sigma=-0.1), r"^disturbance_sigma: expected finite standard deviations >= 0"),
        (dict(disturbance_sigma=[[0.1, 0.0], [math.inf, 0.2]]), r"^disturbance_sigma: expected finite values"),
        (dict(disturbance_sigma=[0.1, 0.2, 0.3]), r"^disturbance_sigma: expected shape \(2,\) or \(2, 2\)"),
        (dict(disturbance_sigma="abc"), r"^disturbance_sigma: expected \(2,\) standard deviations"),
    ):
        with pytest.raises(ValueError, match=match):
            make(**kw)


def test_memory_estimate_counts_the_kept_tensors_and_a_step_workspace():
    """The estimate is its documented sum, written out for MPPI (no status or slack kept): draws and perturbations
    ``E K T m``, states ``E K (T + 1) n`` and ``8`` workspaces of ``J (m + 1) + m^2 + n + m`` per sample, times the
    item size; so linear in ``E`` (default 1) and twice as large in float64; MPPI-CBF adds status and slack."""
    ctrl = MPPI(SingleIntegrator2D(), GoalCost([3.0, 3.0]), CircleObstacles(*OBS3), num_samples=5, horizon=3)
    K, T, n, m, J = 5, 3, 2, 2, 3
    per_env = K * (2 * T * m + (T + 1) * n) * 4 + K * 8 * (J * (m + 1) + m * m + n + m) * 4
    assert ctrl.memory_estimate() == per_env and ctrl.memory_estimate(3) == 3 * per_env
    assert ctrl.memory_estimate(2, torch.float64) == 4 * per_env
    # MPPI-CBF also keeps each sample's status (8 bytes) and slack (J numbers) per step, and 32 workspaces
    cbf = MPPICBF(SingleIntegrator2D(), GoalCost([3.0, 3.0]), CircleObstacles(*OBS3), num_samples=5, horizon=3)
    assert cbf._step_workspace == 32 and cbf.memory_estimate() == (
        K * (2 * T * m + (T + 1) * n) * 4 + K * T * (8 + J * 4) + K * 32 * (J * (m + 1) + m * m + n + m) * 4)


def test_default_sizes_and_number_options_refuse_bools_floats_infinities_and_strings():
    """``num_samples = 100``, ``horizon = 20`` by default; ``num_samples`` takes positive ints only (not ``2.5``,
    ``True``), ``lambda_`` finite positive reals only (not ``inf``, ``True``, ``"1"``)."""
    def make(**kw):
        return MPPI(SingleIntegrator2D(), GoalCost([3.0, 3.0]), CircleObstacles(*OBS3), **kw)

    ctrl = make()
    assert (ctrl.num_samples, ctrl.horizon) == (100, 20)
    for bad in (2.5, True, 0):
        with pytest.raises(ValueError, match="^num_samples: expected a positive int"):
            make(num_samples=bad)
    for bad in (math.inf, True, "1"):
        with pytest.raises(ValueError, match="^lambda_: "):
            make(lambda_=bad)


@pytest.mark.parametrize("cls", ALL)
def test_plain_function_cost_is_the_running_cost_of_the_rollouts(cls):
    """A plain ``fn(x, u)`` given as ``cost`` (as pytorch_mppi takes it) is the running cost: the recorded
    costs are its sums over the recorded states and applied controls (plus the collision penalty), and a
    non-callable is refused naming the argument."""
    fn = lambda x, u: (x - torch.tensor([3.0, 3.0], dtype=x.dtype)).square().sum(-1) + 0.1 * u.square().sum(-1)  # noqa: E731
    ctrl = cls(SingleIntegrator2D(), fn, CircleObstacles(*OBS3), num_samples=8, horizon=3, noise_sigma=SMALL_SIGMA,
               u_init=[1.5, 1.5], seed=0).double()  # fmt: skip
    x = torch.tensor([0.0, 0.0], dtype=D)
    U = ctrl.nominal.clone()
    ctrl(x)
    st, v = ctrl.last.states, U + ctrl.last.perturbations
    weight = {MPPI: 1e4, ShieldedMPPI: 1e4, MPPICBF: 0.0}[cls]
    S = fn(st[:, 1:], v).sum(-1) + CollisionPenalty(CircleObstacles(*OBS3), weight)(st[:, 1:]).sum(-1)
    torch.testing.assert_close(ctrl.last.costs, S, rtol=1e-12, atol=1e-9)
    with pytest.raises(ValueError, match="cost"):
        cls(SingleIntegrator2D(), 3.0, CircleObstacles(*OBS3))


@pytest.mark.parametrize("name, value", [("horizon", 0), ("horizon", 2.5), ("num_envs", 0), ("num_samples", -3)])
def test_size_options_are_refused_naming_the_option(name, value):
    """A size that is not a positive int is refused with a ValueError that starts with the option's name."""
    with pytest.raises(ValueError, match=rf"^{name}: expected"):
        MPPI(SingleIntegrator2D(), GoalCost([3.0, 3.0]), CircleObstacles(*OBS3), **{name: value})


def test_scalar_options_at_their_bounds_and_the_default_second_gain():
    """Bounds of the scalar options (gamma in (0, 1], penalties, c, seed), each refusal naming its option;
    a collision penalty below 1 is kept; ``condition="hocbf"`` without ``alpha2`` takes ``alpha`` when it is
    a scalar and the default 5 when ``alpha`` is a module."""
    def make(cls=MPPI, dyn=None, **kw):
        return cls(dyn or SingleIntegrator2D(), GoalCost([3.0, 3.0]), CircleObstacles(*OBS3), **kw)

    for kw, name in (({"gamma": 0.0}, "gamma"), ({"gamma": 1.5}, "gamma"), ({"collision_penalty": "x"}, "collision_penalty"),
                     ({"slack_penalty": 0.0}, "slack_penalty"), ({"slack_penalty": "x"}, "slack_penalty"),
                     ({"c": -1.0}, "c"), ({"seed": 1.5}, "seed")):  # fmt: skip
        with pytest.raises(ValueError, match=rf"^{name}: "):
            make(**kw)
    assert make(gamma=1.0).gamma == 1.0
    assert make(collision_penalty=0.5).penalty.weight == 0.5 and make(collision_penalty=0.0).penalty is None

    class Gain(torch.nn.Module):
        def forward(self, h, x):
            return 3.0 * h

    di = DoubleIntegrator2D()
    assert float(make(MPPICBF, di, condition="hocbf", alpha=2.0).alpha2.detach()) == pytest.approx(2.0)
    assert float(make(MPPICBF, di, condition="hocbf", alpha=Gain()).alpha2.detach()) == pytest.approx(5.0)


def test_tensor_options_take_the_default_dtype_and_bad_ones_are_refused():
    """``noise_sigma`` and ``u_init`` given as float64 tensors are stored in the default dtype (the module
    converts as a whole later); a non-symmetric ``noise_sigma``, a non-finite ``u_init`` and a bad ``alpha2``
    are refused naming the option."""
    def make(cls=MPPI, dyn=None, **kw):
        return cls(dyn or SingleIntegrator2D(), GoalCost([3.0, 3.0]), CircleObstacles(*OBS3), **kw)

    ctrl = make(noise_sigma=torch.tensor(SIGMA, dtype=D), u_init=torch.tensor([0.5, 0.5], dtype=D))
    assert ctrl.noise_sigma.dtype == ctrl.u_init.dtype == ctrl.nominal.dtype == torch.get_default_dtype()
    for kw, name in (({"noise_sigma": [[1.0, 0.5], [0.0, 1.0]]}, "noise_sigma"), ({"u_init": [float("nan"), 0.0]}, "u_init")):
        with pytest.raises(ValueError, match=rf"^{name}: "):
            make(**kw)
    with pytest.raises(ValueError, match=r"^alpha2: "):
        make(MPPICBF, DoubleIntegrator2D(), condition="hocbf", alpha2=-1.0)


def test_one_sided_limits_clamp_and_u_init_outside_the_limits_is_refused():
    """Only ``u_max`` given (``u_min`` unbounded): the samples and the action are clamped to it; a ``u_init``
    outside the limits is refused naming it."""
    ctrl = MPPI(SingleIntegrator2D(), GoalCost([3.0, 3.0]), CircleObstacles(*OBS3), num_samples=16, horizon=3,
                noise_sigma=[[4.0, 0.0], [0.0, 4.0]], u_max=[0.5, 0.5], seed=0)  # fmt: skip
    u = ctrl(torch.tensor([-2.0, -2.0]))
    applied = ctrl.last.perturbations  # (K, T, m): the applied controls, the nominal being u_init = 0
    assert bool((u <= 0.5).all()) and float(u.max()) == pytest.approx(0.5)  # the goal pulls it to the limit
    assert bool((applied <= 0.5 + 1e-6).all())
    with pytest.raises(ValueError, match=r"^u_init: "):
        MPPI(SingleIntegrator2D(), GoalCost([3.0, 3.0]), CircleObstacles(*OBS3), u_init=[1.0, 0.0], u_max=[0.5, 0.5])


def test_memory_check_counts_one_environment_when_none_is_given(monkeypatch):
    """Construction refuses a configuration whose estimate exceeds the free memory (here: set between the
    one- and the two-environment estimates): accepted without ``num_envs`` (one environment), refused with
    ``num_envs=2`` naming the sizes; no diagnostics before the first call."""
    import torch_mppi_cbf.controllers.options as options

    def make(**kw):
        return MPPI(SingleIntegrator2D(), GoalCost([3.0, 3.0]), CircleObstacles(*OBS3), num_samples=64, horizon=8, **kw)

    probe = make()
    assert probe.last is None
    one, two = probe.memory_estimate(1), probe.memory_estimate(2)
    assert one < two
    monkeypatch.setattr(options, "available_memory", lambda device="cpu": (one + two) // 2)
    make()
    with pytest.raises(ValueError, match=r"^num_samples, horizon: "):
        make(num_envs=2)
