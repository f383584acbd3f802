"""``objective="floor"``: a fixed share of the sampling spread that no row removes.

References: the per-instance cvxpy solve of the floor program written from its statement (``tests/reference.py``
with the rows tightened by the floor's margin and the nominal scale ``sqrt(1 - rho^2) P0``), the sample moments
and violation frequency of 40,000 draws, and central finite differences.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from reference import reference_solve
from torch_mppi_cbf import MPPICBF
from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import Unicycle
from torch_mppi_cbf.controllers.options import DEFAULT_SPREAD_FLOOR

F64 = torch.float64
X_AT = torch.tensor([1.48, 0.9, 0.0], dtype=F64)  # 2 cm from the circle's surface, heading at it: the row binds


def _ctrl(**kw):
    opts = dict(num_samples=64, horizon=8, seed=0, objective="floor")
    opts.update(kw)
    return MPPICBF(Unicycle(), GoalCost([4.0, 0.0]), CircleObstacles([[2.0, 0.9]], [0.5]), **opts).double()


@pytest.mark.parametrize("rho", [0.2, 0.5])
def test_samples_keep_the_floor_match_the_reference_program_and_hold_the_row(rho):
    """One step, one program for every sample: the samples' mean is the reference optimum's, their covariance
    ``P P^T + rho^2 P0 P0^T``, the speed channel keeps at least ``rho`` of its spread where the paper's
    objective collapses it, and the CBF row holds for all but ``delta`` of the draws."""
    K = 40_000
    ctrl = _ctrl(num_samples=K, horizon=1, spread_floor=rho, noise_sigma=[[1.0, 0.3], [0.3, 0.8]])
    ctrl(X_AT)
    du = ctrl.last.perturbations[:, 0].detach()  # (K, m)
    A, b, _ = ctrl.rows(X_AT, torch.zeros(2, dtype=F64))
    A, b = A.detach().numpy(), b.detach().numpy()
    P0, c = ctrl.noise_scale.detach().numpy(), float(ctrl.c.detach())
    tight = b + c * rho * np.linalg.norm(A @ P0, axis=-1)  # the floor's margin
    ref = reference_solve(A, tight, np.zeros(2), math.sqrt(1 - rho**2) * P0, c)
    assert float(ref["slack"].max()) < 1e-8  # the reference program is feasible without slack
    mean, cov = du.mean(0).numpy(), np.cov(du.numpy().T)
    expected_cov = ref["scale"] @ ref["scale"].T + rho**2 * P0 @ P0.T
    se = np.sqrt(np.diag(expected_cov) / K)
    assert np.all(np.abs(mean - ref["mean"]) < 5 * se), (mean, ref["mean"])
    np.testing.assert_allclose(cov, expected_cov, atol=0.05 * np.abs(expected_cov).max())
    assert float(ctrl.last.spread_ratio[0]) >= 0.97 * rho
    violated = float(((du.numpy() @ A.T) < b).mean())
    delta = 0.002
    assert violated <= delta + 4 * math.sqrt(delta / K)
    paper = MPPICBF(Unicycle(), GoalCost([4.0, 0.0]), CircleObstacles([[2.0, 0.9]], [0.5]), num_samples=2000, horizon=1,
                    seed=0, objective="paper", noise_sigma=[[1.0, 0.3], [0.3, 0.8]]).double()
    paper(X_AT)
    assert float(paper.last.spread_ratio[0]) < 0.1  # what the floor prevents


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_floor_margin_is_the_fixed_parts_chance_margin(form):
    """``c ||F^T a_j||`` (gaussian) or ``c ||F^T a_j||^2`` (paper) per row, from rows of any batch."""
    ctrl = _ctrl(form=form, spread_floor=0.3)
    g = torch.Generator().manual_seed(1)
    A = torch.randn(5, 3, 2, generator=g, dtype=F64)
    F = 0.3 * ctrl.noise_scale
    c = torch.full((5,), 2.5, dtype=F64)
    got = ctrl.floor_margin(A, F, c)
    for i in range(5):
        for j in range(3):
            f = float(torch.linalg.vector_norm(F.T @ A[i, j]))
            assert float(got[i, j]) == pytest.approx(2.5 * (f if form == "gaussian" else f * f), rel=1e-12)


def test_the_floor_objective_is_differentiable_in_c():
    """The first step's samples w.r.t. ``log c`` (the program and the floor's margin depend on it): autograd
    against central differences, same draws."""
    def first_step(log_c):
        ctrl = _ctrl(num_samples=16, horizon=2, c=1.5)
        with torch.no_grad():
            ctrl.log_c.copy_(log_c)
        ctrl.log_c.requires_grad_(True)
        ctrl(X_AT)
        return ctrl.last.perturbations[:, 0].sum(), ctrl

    base = torch.tensor(math.log(1.5), dtype=F64)
    value, ctrl = first_step(base)
    (grad,) = torch.autograd.grad(value, ctrl.log_c)
    h = 1e-6
    fd = (first_step(base + h)[0] - first_step(base - h)[0]) / (2 * h)
    assert abs(float(grad)) > 1e-3  # the row binds: the samples move with c
    assert float(grad) == pytest.approx(float(fd), rel=1e-4, abs=1e-7)


def test_from_rest_with_a_limit_at_the_nominal_the_floor_moves_the_robot():
    """``u_min = [0, -2]``, ``u_init = 0``: with the floor objective the robot drives towards the goal, every
    action within the limits."""
    ctrl, x = _ctrl(u_min=[0.0, -2.0], u_max=[1.5, 2.0]), torch.zeros(3, dtype=F64)
    for _ in range(25):
        u = ctrl(x)
        assert bool(torch.isfinite(u).all()) and 0.0 <= float(u[0]) <= 1.5 and -2.0 <= float(u[1]) <= 2.0
        x = ctrl.dynamics.step(x, u)
    assert float(x[0]) > 1.0


def test_default_floor_and_draws():
    ctrl = _ctrl()
    assert ctrl.spread_floor == DEFAULT_SPREAD_FLOOR
    assert _ctrl(objective="explore").spread_floor is None
    assert ctrl._noise_width == 4 and _ctrl(objective="paper")._noise_width == 2


@pytest.mark.parametrize("kw", [dict(spread_floor=0.0), dict(spread_floor=1.0), dict(spread_floor=float("nan")),
                                dict(spread_floor=0.3, objective="explore"), dict(spread_floor=0.3, objective="paper"),
                                dict(spread_floor="0.3")])
def test_bad_spread_floor_is_refused_by_name(kw):
    with pytest.raises(ValueError, match="spread_floor"):
        _ctrl(**kw)


def test_where_the_floor_does_not_fit_the_samples_are_the_papers_program():
    """Between two circles 1 cm away on either side, the rows leave the x channel a room far narrower than the
    floor's margins: the floored program needs slack, so the samples come from the paper's program (its
    mean and covariance, per the independent cvxpy solve), every program reported solved, the rows held."""
    from torch_mppi_cbf.dynamics import SingleIntegrator2D

    K, r = 20_000, 0.5
    ctrl = MPPICBF(SingleIntegrator2D(), GoalCost([0.0, 3.0]), CircleObstacles([[r + 0.01, 0.0], [-r - 0.01, 0.0]], [r, r]),
                   num_samples=K, horizon=1, seed=0, objective="floor").double()
    x = torch.zeros(2, dtype=F64)
    ctrl(x)
    du = ctrl.last.perturbations[:, 0].detach().numpy()
    A, b, _ = ctrl.rows(x, torch.zeros(2, dtype=F64))
    A, b = A.detach().numpy(), b.detach().numpy()
    L, c, rho = ctrl.noise_scale.detach().numpy(), float(ctrl.c.detach()), ctrl.spread_floor
    floored = reference_solve(A, b + c * rho * np.linalg.norm(A @ L, axis=-1), np.zeros(2), math.sqrt(1 - rho**2) * L, c)
    assert float(floored["slack"].max()) > 0.1  # the floor does not fit
    paper = reference_solve(A, b, np.zeros(2), L, c)
    assert float(paper["slack"].max()) < 1e-8
    cov = paper["scale"] @ paper["scale"].T
    se = np.sqrt(np.diag(cov) / K) + 1e-9
    assert np.all(np.abs(du.mean(0) - paper["mean"]) < 5 * se + 1e-6)
    np.testing.assert_allclose(np.cov(du.T), cov, atol=0.03 * np.abs(cov).max())
    assert int(ctrl.last.status[:, 0].max()) == 0  # Status.SOLVED for every sample
    assert float(((du @ A.T) < b).any(-1).mean()) <= 2 * 0.002 + 4 * math.sqrt(0.004 / K)
