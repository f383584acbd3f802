"""The cvxpylayers backend of the safe-distribution program against independent references.

References: per-instance cvxpy solves written without LMIs (``tests/reference.py``), closed-form
optima of one-row problems derived below, the Gaussian tail probability (Monte Carlo), and finite
differences (gradcheck).
"""

from __future__ import annotations

import functools
import math
import sys
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest
import torch

from torch_mppi_cbf.solver import cvxpylayers_backend
from torch_mppi_cbf.solver.cvxpylayers_backend import CvxpyLayersSafeDistribution
from torch_mppi_cbf.solver.safe_distribution import Status, chance_constant, solve_safe_distribution

sys.path.insert(0, str(Path(__file__).parent))
from helpers import scs_converges  # noqa: E402
from reference import make_instance, reference_solve, spread  # noqa: E402

RHO = 1e4
C = chance_constant(0.002)  # 2.878


@functools.lru_cache(maxsize=None)
def backend(m: int, J: int, form: str, norm: str = "fro") -> CvxpyLayersSafeDistribution:
    return CvxpyLayersSafeDistribution(m, J, form=form, norm=norm, slack_penalty=RHO)


def solve(instances, form, norm="fro"):
    """Solve a list of ``(A, b, mu0, P0, c)`` numpy instances in one batched backend call.

    ``ok`` is checked to be exactly where SCS, run alone on the problem, reaches its tolerance
    (``scs_converges``): SCS at eps 1e-12 stops short on a few problems, and which ones depends on how its
    iterations round on the machine. The callers compare the converged solutions with their references and
    check the others with :func:`assert_usable`.
    """
    A, b, mu0, P0, c = (torch.tensor(np.stack([np.asarray(x[k], dtype=np.float64) for x in instances])) for k in range(5))
    J, m = A.shape[1:]
    solver = backend(m, J, form, norm)
    mean, scale, slack, ok = solver(A, b, mu0, P0, c)
    assert torch.equal(ok, scs_converges(solver, A, b, mu0, P0, c))
    return mean.numpy(), scale.numpy(), slack.numpy(), ok.numpy()


def converges(instance, form, norm="fro") -> bool:
    """SCS reaches its tolerance on this one numpy instance ``(A, b, mu0, P0, c)`` (see ``solve``)."""
    A, b, mu0, P0 = (torch.tensor(np.asarray(x, dtype=np.float64))[None] for x in instance[:4])
    J, m = A.shape[1:]
    c = torch.tensor([float(instance[4])], dtype=torch.float64)
    return bool(scs_converges(backend(m, J, form, norm), A, b, mu0, P0, c)[0])


def assert_usable(instance, mean, scale, slack, form, norm="fro"):
    """What the backend returns where SCS stops short: a point feasible to 1e-6 (1 + |b_j|) whose objective
    is at most that of the nominal point ``(mu0, P0, s0)`` plus 1e-6 (1 + it) (the backend's
    ``_CONVERGED_TOL``), ``s0`` the least slack making ``(mu0, P0)`` feasible."""
    A, b, mu0, P0, c = (np.asarray(x, dtype=np.float64) for x in instance)
    tol = cvxpylayers_backend._CONVERGED_TOL
    assert np.isfinite(mean).all() and np.isfinite(scale).all() and np.isfinite(slack).all()
    assert (residual(A, b, mean, scale, slack, c, form) >= -tol * (1 + np.abs(b))).all()
    assert (slack >= -tol * (1 + np.abs(b))).all()
    s0 = np.maximum(0.0, spread(A, P0, c, form) - A @ mu0 + b)
    bound = objective(mu0, P0, s0, mu0, P0, norm)
    assert objective(mean, scale, slack, mu0, P0, norm) <= bound + tol * (1 + bound)


def objective(mean, scale, slack, mu0, P0, norm="fro"):
    dist = np.linalg.norm(scale - P0, "fro" if norm == "fro" else 2)
    return np.abs(mean - mu0).sum() + dist + RHO * slack.sum()


def residual(A, b, mean, scale, slack, c, form):
    """``(J,)`` ``A_j mu - b_j + s_j - spread_j``: >= 0 when feasible, 0 on an active row."""
    return A @ mean - b + slack - spread(A, scale, c, form)


# --------------------------------------------------------------------------------------------------
# Random instances against the per-instance reference


CASES = [(m, J, k) for m in (2, 3) for J in (1, 2, 3) for k in range(min(J, 2) + 1)]


@pytest.mark.parametrize("form", ["gaussian", "paper"])
@pytest.mark.parametrize("m,J,n_active", CASES)
def test_random_instances_match_reference(form, m, J, n_active):
    seeds = range(3)
    instances = [make_instance(m, J, n_active, form, seed=100 * J + 10 * m + s) for s in seeds]
    mean, scale, slack, ok = solve(instances, form)
    # SOLVER_ARGS: SCS needs <= 2,150 of its 20,000 iterations on these instances, a stop short is the
    # exception (see ``solve``)
    assert ok.any()
    for i, (A, b, mu0, P0, c) in enumerate(instances):
        ref = reference_solve(A, b, mu0, P0, c, form, "fro", RHO)
        res = residual(A, b, ref["mean"], ref["scale"], ref["slack"], c, form)
        # The case is what it claims: rows < n_active are active (tight, no slack, multiplier > 0),
        # the others hold strictly with a zero multiplier.
        active = np.arange(J) < n_active
        np.testing.assert_allclose(res[active], 0.0, atol=1e-8)
        assert (ref["dual"][active] > 1e-3).all(), ref["dual"]
        assert (res[~active] > 1e-3).all() and (np.abs(ref["dual"][~active]) < 1e-7).all()
        np.testing.assert_allclose(ref["slack"], 0.0, atol=1e-9)
        if n_active == 0:  # nothing to fix: the nominal distribution is optimal
            np.testing.assert_allclose(ref["mean"], mu0, atol=1e-9)
            np.testing.assert_allclose(ref["scale"], P0, atol=1e-9)
        if not ok[i]:
            assert_usable(instances[i], mean[i], scale[i], slack[i], form)
            continue
        np.testing.assert_allclose(mean[i], ref["mean"], atol=1e-6)
        np.testing.assert_allclose(scale[i], ref["scale"], atol=1e-6)
        np.testing.assert_allclose(slack[i], ref["slack"], atol=1e-6)
        assert objective(mean[i], scale[i], slack[i], mu0, P0) == pytest.approx(ref["value"], abs=1e-7)


def test_paper_form_is_built_as_the_lmi():
    """form="paper" holds one (m+1)x(m+1) PSD constraint per row (eq. ``SDP for MPPI_CBF``) and no SOC
    on the rows, so the random-instance test above compares the LMI with the quadratic rewriting."""
    m, J = 3, 2
    problem = backend(m, J, "paper").problem
    psd = [con for con in problem.constraints if isinstance(con, cp.constraints.PSD)]
    assert [con.args[0].shape for con in psd] == [(m + 1, m + 1)] * J
    assert not any(isinstance(con, cp.constraints.SOC) for con in problem.constraints)
    gaussian = backend(m, J, "gaussian").problem
    assert not any(isinstance(con, cp.constraints.PSD) for con in gaussian.constraints)


# --------------------------------------------------------------------------------------------------
# Closed forms of one-row problems
#
# One row a, nominal (mu0, P0), v = P0^T a, g = ||v||, e0 = a.mu0 - b (the margin at mu0).
# (i) Scale: the least Frobenius change X = P0 - P with ||P^T a|| <= r is (g - r)/||a||, attained only
#     by X = (1 - r/g) a v^T / ||a||^2 (X^T a = w has least norm ||w||/||a|| at X = a w^T/||a||^2, and
#     the shortest w with ||v - w|| <= r is w = (1 - r/g) v).
# (ii) Mean: the least ||d||_1 with a.d >= e > 0 is e/||a||_inf, attained only by moving the coordinate
#     i* = argmax |a_i| (when unique) by sign(a_i*) e/|a_i*|.
# The row couples the two only through the scalar r = ||P^T a||, so the problem reduces to
#     min_{0 <= r <= g}  f(r) = (g - r)/||a|| + max(0, h(r) - e0)/||a||_inf,
# with h(r) = c r (gaussian) or c r^2 (paper); the slack (cost rho per unit) is never cheaper than
# moving the mean (cost 1/||a||_inf per unit) here.


def _row_case(a, P0, mu0, b):
    a, P0, mu0 = (np.asarray(x, dtype=np.float64) for x in (a, P0, mu0))
    v = P0.T @ a
    return a, P0, mu0, v, np.linalg.norm(v), np.linalg.norm(a), np.abs(a).max(), a @ mu0 - b


def _closed_form_point(a, P0, mu0, v, g, r, move):
    P = P0 - (1.0 - r / g) * np.outer(a, v) / (a @ a)
    mu = mu0.copy()
    i = np.argmax(np.abs(a))
    mu[i] += np.sign(a[i]) * move / abs(a[i])
    return mu, P


def _check_one_row(form, a, P0, mu0, b, mu_star, P_star, value):
    instance = (a[None], np.array([b]), mu0, P0, C)
    mean, scale, slack, ok = solve([instance], form)
    if not ok[0]:  # SCS stopped short on this machine (see ``solve``)
        assert_usable(instance, mean[0], scale[0], slack[0], form)
        return
    np.testing.assert_allclose(mean[0], mu_star, atol=1e-7)
    np.testing.assert_allclose(scale[0], P_star, atol=1e-7)
    np.testing.assert_allclose(slack[0], 0.0, atol=1e-8)
    assert objective(mean[0], scale[0], slack[0], mu0, P0) == pytest.approx(value, abs=1e-8)


def test_gaussian_one_row_scale_partly_reduced():
    # h(r) = c r. For r > e0/c the slope of f is -1/||a|| + c/||a||_inf > 0 because c||a|| > ||a||_inf
    # (shrinking the scale buys margin at 1/(c||a||) per unit, moving the mean at 1/||a||_inf): so the
    # scale shrinks first. With 0 < e0 < c g the optimum is r* = e0/c, mean unchanged,
    # value (g - e0/c)/||a||.
    a, P0, mu0, v, g, na, ninf, e0 = _row_case([0.6, -0.8], [[0.5, 0.1], [-0.05, 0.4]], [0.1, -0.2], b=0.05)
    assert C * na > ninf and 0.0 < e0 < C * g  # the regime claimed
    r = e0 / C
    mu, P = _closed_form_point(a, P0, mu0, v, g, r, move=0.0)
    _check_one_row("gaussian", a, P0, mu0, 0.05, mu, P, (g - r) / na)


def test_gaussian_one_row_scale_fully_reduced_and_mean_moves():
    # e0 < 0: even r = 0 leaves the margin short by -e0, so the scale is fully reduced along a
    # (P^T a = 0) and the mean moves by -e0 along i* = argmax|a_i| (here i* = 1, a_1 < 0, so mu_1 drops).
    # Value g/||a|| + (-e0)/||a||_inf.
    a, P0, mu0, v, g, na, ninf, e0 = _row_case([0.6, -0.8], [[0.5, 0.1], [-0.05, 0.4]], [0.1, -0.2], b=0.7)
    assert e0 < 0.0
    mu, P = _closed_form_point(a, P0, mu0, v, g, 0.0, move=-e0)
    assert mu[1] < mu0[1] and mu[0] == mu0[0]
    _check_one_row("gaussian", a, P0, mu0, 0.7, mu, P, g / na - e0 / ninf)


def test_paper_one_row_interior_optimum():
    # h(r) = c r^2. Where the mean moves (c r^2 > e0), f'(r) = -1/||a|| + 2 c r/||a||_inf vanishes at
    # r* = ||a||_inf / (2 c ||a||); it is the optimum when r* < g and c r*^2 > e0: the scale is partly
    # reduced AND the mean moves by c r*^2 - e0. Value (g - r*)/||a|| + (c r*^2 - e0)/||a||_inf.
    for a, P0 in (([1.0, 0.0], np.eye(2)), ([0.6, -0.8], [[0.5, 0.1], [-0.05, 0.4]])):
        a, P0, mu0, v, g, na, ninf, e0 = _row_case(a, P0, [0.1, -0.2], b=0.5)
        r = ninf / (2 * C * na)
        assert r < g and C * r**2 > e0  # the regime claimed
        move = C * r**2 - e0
        mu, P = _closed_form_point(a, P0, mu0, v, g, r, move=move)
        _check_one_row("paper", a, P0, mu0, 0.5, mu, P, (g - r) / na + move / ninf)


def test_paper_one_row_scale_only():
    # With e0 >= c r*^2 the margin is met by the scale alone: f is decreasing up to sqrt(e0/c) (no mean
    # cost) and increasing after it (f' >= 0 there since sqrt(e0/c) >= r*), so r = sqrt(e0/c) < g.
    a, P0, mu0, v, g, na, ninf, e0 = _row_case([0.6, -0.8], [[0.5, 0.1], [-0.05, 0.4]], [0.1, -0.2], b=0.05)
    r = math.sqrt(e0 / C)
    assert ninf / (2 * C * na) <= r < g
    mu, P = _closed_form_point(a, P0, mu0, v, g, r, move=0.0)
    _check_one_row("paper", a, P0, mu0, 0.05, mu, P, (g - r) / na)


# --------------------------------------------------------------------------------------------------
# Spectral norm (the paper's Lemma LMI)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_spectral_norm_matches_sigma_max_reference(form):
    m, J = 2, 2
    problem = backend(m, J, form, "spectral").problem
    lemma = [con for con in problem.constraints if isinstance(con, cp.constraints.PSD) and con.args[0].shape == (2 * m, 2 * m)]
    assert len(lemma) == 1  # built as [[tI, X], [X^T, tI]] >> 0, not with sigma_max
    instances = [make_instance(m, J, k, form, seed=7 + k) for k in (0, 1, 2)]
    instances.append((np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([0.3, 0.2]), np.zeros(2), np.eye(2), C))
    mean, scale, slack, ok = solve(instances, form, "spectral")
    mean_f, scale_f, slack_f, ok_f = solve(instances, form, "fro")
    assert ok.any()  # as in test_random_instances_match_reference
    for i, (A, b, mu0, P0, c) in enumerate(instances):
        ref = reference_solve(A, b, mu0, P0, c, form, "spectral", RHO)
        if not ok[i]:
            assert_usable(instances[i], mean[i], scale[i], slack[i], form, "spectral")
            continue
        # The spectral-norm optimum need not be unique in P, so compare the value and feasibility.
        assert objective(mean[i], scale[i], slack[i], mu0, P0, "spectral") == pytest.approx(ref["value"], abs=1e-6)
        assert (residual(A, b, mean[i], scale[i], slack[i], c, form) >= -1e-8).all()
        np.testing.assert_allclose(slack[i], ref["slack"], atol=1e-6)
        # Same feasibility as the Frobenius problem: slack is needed exactly when no distribution works.
        fro = slack_f[i] if ok_f[i] else reference_solve(A, b, mu0, P0, c, form, "fro", RHO)["slack"]
        assert (slack[i] > 1e-6).any() == (fro > 1e-6).any()
    assert (slack[-1] > 0.1).any()  # the contradicting pair is indeed infeasible (a usable point too needs slack)


# --------------------------------------------------------------------------------------------------
# Infeasible instances: the slack returns the least-violating distribution


def test_zero_row_inside_obstacle():
    # A_1 = 0 with b_1 > 0 ("robot inside an obstacle"): 0 - b_1 + s_1 >= c ||P^T 0|| = 0 forces
    # s_1 = b_1 whatever mean and scale do, so the second, satisfiable row is solved as if alone.
    for form in ("gaussian", "paper"):
        A2, b2, mu0, P0, c = make_instance(2, 1, 1, form, seed=5)
        A = np.vstack([np.zeros((1, 2)), A2])
        b = np.r_[0.4, b2]
        sol = solve_safe_distribution(
            torch.tensor(A)[None], torch.tensor(b)[None], torch.tensor(mu0), torch.tensor(P0), c=c, form=form, backend="cvxpylayers"
        )
        ref = reference_solve(A, b, mu0, P0, c, form, "fro", RHO)
        np.testing.assert_allclose(ref["slack"], [0.4, 0.0], atol=1e-8)
        ok = converges((A, b, mu0, P0, c), form)  # INACCURATE where SCS stops short (see ``solve``)
        assert not sol.feasible.item() and sol.status.item() == (Status.INFEASIBLE if ok else Status.INACCURATE)
        for t in (sol.mean, sol.scale, sol.slack):
            assert torch.isfinite(t).all()
        if not ok:
            assert_usable((A, b, mu0, P0, c), sol.mean[0].numpy(), sol.scale[0].numpy(), sol.slack[0].numpy(), form)
            continue
        np.testing.assert_allclose(sol.slack[0].numpy(), ref["slack"], atol=1e-6)
        np.testing.assert_allclose(sol.mean[0].numpy(), ref["mean"], atol=1e-6)
        np.testing.assert_allclose(sol.scale[0].numpy(), ref["scale"], atol=1e-6)


def test_contradicting_rows_closed_form():
    # Rows a and -a with b_1 + b_2 > 0: adding them, s_1 + s_2 >= b_1 + b_2 + 2 c r (gaussian). The
    # scale is fully reduced along a (r = 0 saves 2 c rho per unit of r at a cost of 1/||a||), and with
    # -b_2 < a.mu0 < b_1 the mean stays (moving it shifts slack between the rows at no saving):
    # s = (b_1 - a.mu0, b_2 + a.mu0), P = P0 - a v^T/||a||^2, value g/||a|| + rho (b_1 + b_2).
    a = np.array([0.6, -0.8])
    P0 = np.array([[0.5, 0.1], [-0.05, 0.4]])
    mu0 = np.array([0.1, -0.2])
    A, b = np.vstack([a, -a]), np.array([0.3, 0.2])
    assert -b[1] < a @ mu0 < b[0]
    v = P0.T @ a
    sol = solve_safe_distribution(
        torch.tensor(A)[None], torch.tensor(b)[None], torch.tensor(mu0), torch.tensor(P0), backend="cvxpylayers"
    )
    ref = reference_solve(A, b, mu0, P0, C, "gaussian", "fro", RHO)
    s_star = np.array([b[0] - a @ mu0, b[1] + a @ mu0])
    np.testing.assert_allclose(ref["slack"], s_star, atol=1e-8)
    instance = (A, b, mu0, P0, C)
    point = lambda sol: tuple(t[0].numpy() for t in (sol.mean, sol.scale, sol.slack))  # noqa: E731
    ok = converges(instance, "gaussian")  # INACCURATE where SCS stops short (see ``solve``)
    assert not sol.feasible.item() and sol.status.item() == (Status.INFEASIBLE if ok else Status.INACCURATE)
    if ok:
        np.testing.assert_allclose(sol.slack[0].numpy(), s_star, atol=1e-6)
        np.testing.assert_allclose(sol.mean[0].numpy(), mu0, atol=1e-6)
        np.testing.assert_allclose(sol.scale[0].numpy(), P0 - np.outer(a, v) / (a @ a), atol=1e-6)
        value = np.linalg.norm(v) / np.linalg.norm(a) + RHO * b.sum()
        assert objective(*point(sol), mu0, P0) == pytest.approx(value, rel=1e-9)
    else:
        assert_usable(instance, *point(sol), "gaussian")
    # The paper form of the same pair: compared with the reference only (r* = 1/(4 c rho ||a||) > 0).
    sol_p = solve_safe_distribution(torch.tensor(A)[None], torch.tensor(b)[None], torch.tensor(mu0), torch.tensor(P0), form="paper", backend="cvxpylayers")
    ref_p = reference_solve(A, b, mu0, P0, C, "paper", "fro", RHO)
    ok = converges(instance, "paper")
    assert sol_p.status.item() == (Status.INFEASIBLE if ok else Status.INACCURATE)
    if ok:
        np.testing.assert_allclose(sol_p.slack[0].numpy(), ref_p["slack"], atol=1e-6)
    else:
        assert_usable(instance, *point(sol_p), "paper")


# --------------------------------------------------------------------------------------------------
# Gradients


def _grad_inputs(instances):
    return [
        torch.tensor(np.stack([np.asarray(x[k], dtype=np.float64) for x in instances])).requires_grad_(True) for k in range(5)
    ]


@pytest.mark.parametrize(
    "form,m,J,n_active",
    [("gaussian", 2, 1, 1), ("paper", 2, 1, 1), ("gaussian", 3, 2, 2), ("paper", 2, 2, 2)],
)
def test_gradcheck(form, m, J, n_active):
    # SCS stops at eps 1e-12, so the solution carries noise that depends on its iteration path: measured up
    # to 1e-10 (the paper-form two-row instances under other BLAS kernels and SCS settings; 1e-12 here). A
    # central difference with step h then has ~1e-10/h of noise on top of an O(h^2) truncation error
    # (~1e-8 at h = 1e-3 on these instances): h = 1e-4 keeps the sum at ~1e-6 (measured: below 1e-8 on every
    # path tried, where h = 1e-6 gave 5e-5), under atol=1e-5 (the Jacobian entries are O(1)). The instances
    # are away from active-set changes: every margin, multiplier and moved coordinate is far from zero
    # relative to the step.
    instances = [make_instance(m, J, n_active, form, seed=100 * J + 10 * m + s) for s in (0, 1)]
    # diffcp differentiates SCS's point: the instances SCS converges on (see ``solve``)
    instances = [inst for inst in instances if converges(inst, form)]
    assert instances
    solver = backend(m, J, form)
    inputs = _grad_inputs(instances)
    assert torch.autograd.gradcheck(lambda *x: solver(*x)[:3], inputs, eps=1e-4, atol=1e-5, rtol=1e-4)


def test_gradient_of_c_closed_form():
    # Gaussian, partly reduced (see above): value V(c) = (g - e0/c)/||a||, so dV/dc = e0/(c^2 ||a||).
    a = np.array([0.6, -0.8])
    P0 = np.array([[0.5, 0.1], [-0.05, 0.4]])
    mu0 = np.array([0.1, -0.2])
    b = 0.05
    e0 = a @ mu0 - b
    A, bt, m0, P0t = (torch.tensor(x)[None] for x in (a[None], np.array([b]), mu0, P0))
    c = torch.tensor([C], dtype=torch.float64, requires_grad=True)
    mean, scale, slack, ok = backend(2, 1, "gaussian")(A, bt, m0, P0t, c)
    if not converges((a[None], np.array([b]), mu0, P0, C), "gaussian"):  # SCS stopped short (see ``solve``)
        assert not ok.item()
        assert_usable((a[None], np.array([b]), mu0, P0, C), *(t[0].detach().numpy() for t in (mean, scale, slack)), "gaussian")
        return
    assert ok.item()
    value = (mean - m0).abs().sum() + torch.linalg.matrix_norm(scale - P0t)
    (dc,) = torch.autograd.grad(value.sum(), c)
    assert dc.item() == pytest.approx(e0 / (C**2 * np.linalg.norm(a)), rel=1e-5)


# --------------------------------------------------------------------------------------------------
# Chance constraints by Monte Carlo


def _violation_rates(sol, A, b, num, seed):
    g = torch.Generator().manual_seed(seed)
    u = sol.sample(num, generator=g)[:, 0]  # (num, m)
    return (u @ A.T < b).double().mean(0).numpy()  # (J,)


def test_gaussian_form_meets_delta_by_monte_carlo():
    # Two active rows, scale partly reduced (||P^T a_j|| > 0): each holds with probability exactly
    # 1 - delta, so the violation frequency is delta within sampling error (3 standard errors).
    delta, num = 0.002, 100_000
    A, b, mu0, P0, c = make_instance(2, 2, 2, "gaussian", seed=120)
    sol = solve_safe_distribution(torch.tensor(A)[None], torch.tensor(b)[None], torch.tensor(mu0), torch.tensor(P0), delta=delta, backend="cvxpylayers")
    instance = (A, b, mu0, P0, chance_constant(delta))
    if not converges(instance, "gaussian"):  # SCS stopped short (see ``solve``): only the usable point is promised
        assert sol.status.item() == Status.INACCURATE
        assert_usable(instance, *(t[0].numpy() for t in (sol.mean, sol.scale, sol.slack)), "gaussian")
        return
    r = np.linalg.norm(A @ sol.scale[0].numpy(), axis=1)
    res = residual(A, b, sol.mean[0].numpy(), sol.scale[0].numpy(), 0.0, chance_constant(delta), "gaussian")
    assert (r > 0.05).all() and np.abs(res).max() < 1e-7  # both rows active with spread left
    freq = _violation_rates(sol, torch.tensor(A), torch.tensor(b), num, seed=0)
    se = math.sqrt(delta * (1 - delta) / num)
    assert (freq <= delta + 3 * se).all(), freq
    assert (freq >= delta - 3 * se).all(), freq  # and the constraint is not over-conservative


def test_paper_form_violation_matches_prediction():
    # Paper form, active row: A_j mu - b_j = c r_j^2 with r_j = ||P^T A_j^T||, so the violation
    # probability is Phi(-(A_j mu - b_j)/r_j) = Phi(-c r_j): above delta when r_j < 1.
    num = 100_000
    A, b, mu0, P0, c = make_instance(2, 1, 1, "paper", seed=3)
    sol = solve_safe_distribution(torch.tensor(A)[None], torch.tensor(b)[None], torch.tensor(mu0), torch.tensor(P0), form="paper", backend="cvxpylayers")
    if not converges((A, b, mu0, P0, C), "paper"):  # SCS stopped short (see ``solve``): only the usable point is promised
        assert sol.status.item() == Status.INACCURATE
        assert_usable((A, b, mu0, P0, C), *(t[0].numpy() for t in (sol.mean, sol.scale, sol.slack)), "paper")
        return
    r = np.linalg.norm(A @ sol.scale[0].numpy(), axis=1)
    res = residual(A, b, sol.mean[0].numpy(), sol.scale[0].numpy(), 0.0, C, "paper")
    assert np.abs(res).max() < 1e-7 and (r < 1.0).all()
    p = 0.5 * np.array([math.erfc(C * rj / math.sqrt(2.0)) for rj in r])
    assert (p > 0.002).all()
    freq = _violation_rates(sol, torch.tensor(A), torch.tensor(b), num, seed=1)
    se = np.sqrt(p * (1 - p) / num)
    assert (np.abs(freq - p) <= 3 * se).all(), (freq, p)


# --------------------------------------------------------------------------------------------------
# dtype, failures


def test_float32_in_float32_out_matches_float64():
    instances = [make_instance(2, 2, k, "gaussian", seed=40 + k) for k in (1, 2)]
    x64 = [torch.tensor(np.stack([np.asarray(x[k], dtype=np.float64) for x in instances])) for k in range(5)]
    solver = backend(2, 2, "gaussian")
    out64 = solver(*x64)
    out32 = solver(*(t.float() for t in x64))
    # converged where SCS converges on the float32 data (see ``solve``); compared where both runs converged
    assert torch.equal(out32[3], scs_converges(solver, *(t.float().double() for t in x64)))
    both = (out64[3] & out32[3]).numpy()
    assert both.any()
    for a, b in zip(out64[:3], out32[:3]):
        assert b.dtype == torch.float32
        np.testing.assert_allclose(b.numpy()[both], a.numpy()[both], atol=1e-5)


def test_failed_solves_fall_back_to_nominal(monkeypatch):
    # A solver error on the batch falls back to per-instance solves; the instance that still fails
    # returns (mu0, P0, s0) with converged False, s0 the least slack making (mu0, P0) feasible.
    instances = [make_instance(2, 1, 1, "gaussian", seed=s) for s in (0, 1)]
    solver = CvxpyLayersSafeDistribution(2, 1, form="gaussian", norm="fro", slack_penalty=RHO)
    real = solver.layer
    bad_b = float(instances[1][1][0])

    class Flaky(torch.nn.Module):
        def forward(self, *params, **kwargs):
            if params[0].shape[0] > 1 or float(params[2][0, 0]) == bad_b:
                raise RuntimeError("solver exploded")
            return real(*params, **kwargs)

    monkeypatch.setattr(solver, "layer", Flaky())
    x = [torch.tensor(np.stack([np.asarray(i[k], dtype=np.float64) for i in instances])) for k in range(5)]
    mean, scale, slack, ok = solver(*x)
    first = converges(instances[0], "gaussian")  # True unless SCS stops short on it (see ``solve``)
    assert ok.tolist() == [first, False]
    if first:
        ref = reference_solve(*instances[0], "gaussian", "fro", RHO)
        np.testing.assert_allclose(mean[0].numpy(), ref["mean"], atol=1e-6)
    else:
        assert_usable(instances[0], mean[0].numpy(), scale[0].numpy(), slack[0].numpy(), "gaussian")
    A, b, mu0, P0, c = instances[1]
    np.testing.assert_array_equal(mean[1].numpy(), mu0)
    np.testing.assert_array_equal(scale[1].numpy(), P0)
    s0 = np.maximum(0.0, spread(A, P0, c, "gaussian") - A @ mu0 + b)
    assert s0[0] > 0.1
    np.testing.assert_allclose(slack[1].numpy(), s0, atol=1e-12)


def test_unconverged_solver_output_is_flagged(monkeypatch):
    # Two SCS iterations cannot reach the optimum: the returned point fails the feasibility/value check,
    # so the layer reports INACCURATE with the finite nominal fallback, never NaN. (Measured: the point after
    # two iterations misses its rows by ~6 and costs 1.4e5 against the nominal point's 1.3e4, far outside
    # the 1e-6 relative slack of the check, so rounding on another machine cannot make it usable.)
    monkeypatch.setitem(cvxpylayers_backend.SOLVER_ARGS, "max_iters", 2)
    monkeypatch.setitem(cvxpylayers_backend.SOLVER_ARGS, "acceleration_lookback", 0)
    A, b, mu0, P0, c = make_instance(2, 2, 2, "gaussian", seed=11)
    solver = CvxpyLayersSafeDistribution(2, 2, form="gaussian", norm="fro", slack_penalty=RHO)
    x = [torch.tensor(np.asarray(v, dtype=np.float64))[None] for v in (A, b, mu0, P0, c)]
    mean, scale, slack, ok = solver(*x)
    assert not ok.item()
    np.testing.assert_array_equal(mean[0].numpy(), mu0)
    np.testing.assert_array_equal(scale[0].numpy(), P0)
    np.testing.assert_allclose(slack[0].numpy(), np.maximum(0.0, spread(A, P0, c, "gaussian") - A @ mu0 + b), atol=1e-12)


def test_all_zero_rows_program_reports_its_slack():
    # Every row zero: 0 - b_j + s_j >= 0 is all there is, so the unique optimum is (mu0, P0, s = b+), here
    # s = (0.3, 0) next to a feasible problem in a batch of two. SCS may stop at max_iters on this degenerate
    # program (diffcp warns "Solved/Inaccurate": status INACCURATE) or converge (INFEASIBLE), depending on
    # how its iterations round on the machine; both are correct answers, SOLVED (no slack reported) never is.
    A = np.zeros((2, 2, 2))
    A[1] = [[1.0, 0.0], [0.0, 1.0]]
    b = np.array([[0.3, -1.0], [0.2, -1.0]])
    sol = solve_safe_distribution(torch.tensor(A), torch.tensor(b), backend="cvxpylayers")
    status = sol.status.tolist()
    assert status[0] in (Status.INACCURATE, Status.INFEASIBLE), status
    # and the one this machine's SCS gives (the second problem SOLVED where SCS converges on it, see ``solve``)
    ok = converges((A[0], b[0], np.zeros(2), np.eye(2), C), "gaussian"), converges((A[1], b[1], np.zeros(2), np.eye(2), C), "gaussian")
    assert status == [Status.INFEASIBLE if ok[0] else Status.INACCURATE, Status.SOLVED if ok[1] else Status.INACCURATE]
    assert not sol.feasible[0]
    if status[0] == Status.INFEASIBLE:
        # converged: SCS at eps 1e-12 (SOLVER_ARGS), residuals at most 1e-12 (1 + 1.3) and objective gap at
        # most 1e-12 (1 + 3000), which bounds the distance ||mu - mu0||_1 + ||P - P0||_F by 3e-9
        tol_slack = tol_point = 1e-8
    else:
        # Not converged: the backend keeps SCS's point only if it is feasible to t = _CONVERGED_TOL, i.e.
        # s_j >= b_j - t (1 + |b_j|), and its objective is at most rho sum(b+) + t (1 + 3000) with
        # rho sum(b+) = 3000; else it returns (mu0, P0, b+) exactly. Then s_0 - 0.3 lies in [-1.3 t, 2.3 t],
        # s_1 in [-2 t, 1.6 t], and the distance ||mu - mu0||_1 + ||P - P0||_F <= 3001 t + rho 3.3 t.
        tol = cvxpylayers_backend._CONVERGED_TOL
        tol_slack, tol_point = 2.3 * tol, 3001 * tol + RHO * 3.3 * tol
    np.testing.assert_allclose(sol.slack[0].numpy(), [0.3, 0.0], atol=tol_slack)
    np.testing.assert_allclose(sol.mean[0].numpy(), np.zeros(2), atol=tol_point)
    np.testing.assert_allclose(sol.scale[0].numpy(), np.eye(2), atol=tol_point)
    if ok[1]:
        assert sol.feasible[1]
        ref = reference_solve(A[1], b[1], np.zeros(2), np.eye(2), C)
        np.testing.assert_allclose(sol.scale[1].numpy(), ref["scale"], atol=1e-6)
    else:
        assert_usable((A[1], b[1], np.zeros(2), np.eye(2), C), *(t[1].numpy() for t in (sol.mean, sol.scale, sol.slack)), "gaussian")


def test_inaccurate_but_usable_point_is_kept(monkeypatch):
    # diffcp's "Solved/Inaccurate" warning, forced for one problem of a batch of two (the solver's output is
    # the real one): the batch is re-solved one by one to find the culprit; its point is feasible and no
    # worse than the nominal, so it is kept (not replaced by the nominal fallback) and reported INACCURATE,
    # the other problem SOLVED.
    # two instances of test_random_instances_match_reference (m = 2, J = 2, both rows active)
    (A0, b0, mu00, P00, _), (A1, b1, mu01, P01, _) = (make_instance(2, 2, 2, "gaussian", seed=s) for s in (220, 221))
    flagged = float(b0[0])
    calls = []
    real = cvxpylayers_backend._solve

    def flag_one(layer, params, args):
        out, _ = real(layer, params, args)
        calls.append(params[0].shape[0])
        return out, bool((params[2][:, 0] == flagged).any())

    monkeypatch.setattr(cvxpylayers_backend, "_solve", flag_one)
    A, b, mu0, P0 = (torch.tensor(np.stack([x0, x1])) for x0, x1 in ((A0, A1), (b0, b1), (mu00, mu01), (P00, P01)))
    sol = solve_safe_distribution(A, b, mu0, P0, c=C, backend="cvxpylayers")
    assert calls == [2, 1, 1]  # the batch, then each problem alone
    assert sol.status.tolist() == [Status.INACCURATE, Status.SOLVED]
    for i, (Ai, bi, mui, Pi) in enumerate(((A0, b0, mu00, P00), (A1, b1, mu01, P01))):
        ref = reference_solve(Ai, bi, mui, Pi, C)
        np.testing.assert_allclose(sol.mean[i].numpy(), ref["mean"], atol=1e-6)
        np.testing.assert_allclose(sol.scale[i].numpy(), ref["scale"], atol=1e-6)
        np.testing.assert_allclose(sol.slack[i].numpy(), ref["slack"], atol=1e-6)
    # the kept point is the solver's, not the nominal fallback (mu0, P0, s0): the optimum shrinks the scale
    # and needs no slack, where s0 >= 0.3 (both rows miss by 0.3..1.0 at the nominal)
    assert np.abs(sol.scale[0].numpy() - P00).max() > 1e-1 and sol.slack[0].abs().max() < 1e-6
