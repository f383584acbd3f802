"""The exploring safe distribution: the weighted scale term, saturated limits, the next-state disturbance rows.

References: the per-instance cvxpy solve of the weighted program written directly (``tests/reference.py``,
``spread_weight``), the closed-form guarantee of ``w > c ||a||_2 / ||a||_inf`` (the scale is kept), finite
differences, and the rows rebuilt from the controller's own rows at another gain.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from reference import reference_solve
from torch_mppi_cbf import MPPICBF, SafeDistributionLayer, solve_safe_distribution
from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import Unicycle
from torch_mppi_cbf.solver.native import NativeSafeDistribution
from torch_mppi_cbf.solver.safe_distribution import chance_constant

F64 = torch.float64
RHO = 1e4
C = chance_constant(0.002)


def _instances(B: int, J: int, m: int, seed: int):
    """Random rows, violated at the nominal by a margin in (0.2, 2): the programs must move."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, J, m, generator=g, dtype=F64)
    mu0 = 0.3 * torch.randn(B, m, generator=g, dtype=F64)
    L = torch.randn(B, m, m, generator=g, dtype=F64)
    P0 = torch.linalg.cholesky(L @ L.mT + 0.5 * torch.eye(m, dtype=F64))
    r0 = torch.linalg.vector_norm(A @ P0, dim=-1)
    gap = 0.2 + 1.8 * torch.rand(B, J, generator=g, dtype=F64)
    b = (A @ mu0[..., None]).squeeze(-1) - C * r0 + gap
    return A, b, mu0, P0


@pytest.mark.parametrize("form", ["gaussian", "paper"])
@pytest.mark.parametrize("w", [2.0, 6.0])
def test_weighted_program_matches_the_weighted_reference(form, w):
    """Native solver with ``spread_weight`` against cvxpy of ``||mu - mu0||_1 + w ||P - P0||_F + rho sum s``."""
    A, b, mu0, P0 = _instances(6, 1, 2, seed=3)
    sol = solve_safe_distribution(A, b, mu0, P0, c=C, form=form, spread_weight=w, slack_penalty=RHO)
    for i in range(A.shape[0]):
        ref = reference_solve(A[i].numpy(), b[i].numpy(), mu0[i].numpy(), P0[i].numpy(), C, form, spread_weight=w)
        torch.testing.assert_close(sol.mean[i], torch.as_tensor(ref["mean"]), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(sol.scale[i], torch.as_tensor(ref["scale"]), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(sol.slack[i], torch.as_tensor(ref["slack"]), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_both_backends_solve_the_same_weighted_program(form):
    """Two rows (the interior point's and SCS's territory): native and cvxpylayers agree on the weighted program,
    and its objective value equals the reference's."""
    A, b, mu0, P0 = _instances(3, 2, 2, seed=11)
    w = 3.0
    nat = solve_safe_distribution(A, b, mu0, P0, c=C, form=form, spread_weight=w)
    cvx = solve_safe_distribution(A, b, mu0, P0, c=C, form=form, spread_weight=w, backend="cvxpylayers")
    for i in range(A.shape[0]):
        ref = reference_solve(A[i].numpy(), b[i].numpy(), mu0[i].numpy(), P0[i].numpy(), C, form, spread_weight=w)
        for sol, tol in ((nat, 1e-5), (cvx, 1e-3)):
            value = float((sol.mean[i] - mu0[i]).abs().sum() + w * torch.linalg.matrix_norm(sol.scale[i] - P0[i])
                          + RHO * sol.slack[i].sum())
            assert abs(value - ref["value"]) <= tol * (1 + abs(ref["value"]))
            torch.testing.assert_close(sol.mean[i], torch.as_tensor(ref["mean"]), rtol=tol, atol=tol)


@pytest.mark.parametrize("m", [2, 3])
def test_a_weight_above_c_sqrt_m_keeps_the_spread_of_every_one_row_program(m):
    """``w > c ||a||_2 / ||a||_inf`` (``<= c sqrt(m)``): the optimum keeps ``P = P0`` and the chance constraint
    holds at the nominal spread; at ``w = 1`` (the paper's objective) the same programs shrink the scale."""
    A, b, mu0, P0 = _instances(64, 1, m, seed=5 + m)
    w = 1.05 * C * math.sqrt(m)
    sol = solve_safe_distribution(A, b, mu0, P0, c=C, spread_weight=w)
    assert bool(sol.feasible.all())
    torch.testing.assert_close(sol.scale, P0, rtol=0, atol=1e-9)
    a = A[:, 0]
    lhs = (a * sol.mean).sum(-1) - b[:, 0]
    assert bool((lhs >= C * torch.linalg.vector_norm((P0.mT @ a[..., None]).squeeze(-1), dim=-1) - 1e-9).all())
    paper = solve_safe_distribution(A, b, mu0, P0, c=C)
    assert float((paper.scale - P0).abs().amax()) > 1e-2  # the weight is what keeps the spread


def test_many_rows_with_a_common_direction_keep_the_spread():
    """Rows inside a cone around ``d``: ``a_j^T d >= ||a_j||`` for ``d = e_1 / cos(angle)``, so
    ``w > c ||d||_1`` keeps the scale (docs/solver.md's guarantee for several rows)."""
    g = torch.Generator().manual_seed(2)
    B, J = 32, 3
    angle = 0.5
    th = (torch.rand(B, J, generator=g, dtype=F64) - 0.5) * 2 * angle
    A = torch.stack((th.cos(), th.sin()), -1) * (0.5 + torch.rand(B, J, 1, generator=g, dtype=F64))
    P0 = torch.eye(2, dtype=F64).expand(B, 2, 2)
    b = C * torch.linalg.vector_norm(A, dim=-1) + torch.rand(B, J, generator=g, dtype=F64)
    d1 = 1.0 / math.cos(angle)
    sol = solve_safe_distribution(A, b, None, P0, c=C, spread_weight=1.01 * C * d1)
    assert bool(sol.feasible.all())
    torch.testing.assert_close(sol.scale, P0, rtol=0, atol=1e-7)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_weighted_program_gradients_against_finite_differences(form):
    """Derivatives w.r.t. ``b``, ``c`` and the weight itself (a one-row closed-form instance)."""
    A = torch.tensor([[[1.3, -0.4]]], dtype=F64)
    mu0 = torch.tensor([[0.1, -0.2]], dtype=F64)
    P0 = torch.tensor([[[0.5, 0.0], [0.1, 0.4]]], dtype=F64)
    layer = SafeDistributionLayer(2, 1, form=form, slack_penalty=RHO)

    def f(b, c, w):
        mean, scale, slack, _ = layer.solve_prepared(A, b, mu0, P0, c, w)
        return mean, scale, slack

    inputs = (torch.tensor([[0.9]], dtype=F64), torch.tensor([2.0], dtype=F64), torch.tensor([1.7], dtype=F64))
    inputs = tuple(t.requires_grad_(True) for t in inputs)
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-3)


@pytest.mark.parametrize("bad", [0.5, float("nan"), float("inf"), torch.tensor([2.0, 3.0])])
def test_bad_spread_weight_is_refused_by_name(bad):
    A, b, mu0, P0 = _instances(1, 1, 2, seed=0)
    with pytest.raises(ValueError, match="spread_weight"):
        solve_safe_distribution(A, b, mu0, P0, spread_weight=bad)


def _ctrl(**kw):
    # alpha = 5: the gain the states of these tests were chosen at (rows that bind there)
    opts = dict(num_samples=48, horizon=12, seed=0, noise_sigma=[[1.0, 0.0], [0.0, 4.0]], objective="explore", alpha=5.0)
    opts.update(kw)
    return MPPICBF(Unicycle(), GoalCost([4.0, 0.0]), CircleObstacles([[2.0, 0.9]], [0.5]), **opts).double()


@pytest.mark.parametrize("kw, name", [
    (dict(objective="fast"), "objective"), (dict(limits="clip"), "limits"), (dict(spread_weight=0.5), "spread_weight"),
    (dict(objective="paper", spread_weight=3.0), "spread_weight"),
])  # fmt: skip
def test_controller_options_are_validated(kw, name):
    with pytest.raises(ValueError, match=name):
        _ctrl(**kw)


def test_from_rest_with_a_limit_at_the_nominal_the_robot_moves():
    """``u_min = [0, -2]``, ``u_init = 0``: MPPI-CBF (explore, saturate) drives towards the goal and
    every action and sample respects the limits exactly; the paper's program with limit rows stays put."""
    lim = dict(u_min=[0.0, -2.0], u_max=[1.5, 2.0])
    x0 = torch.tensor([0.0, 0.0, 0.0], dtype=F64)
    progress = {}
    for name, kw in (("explore", {}), ("paper", dict(objective="paper", limits="rows"))):
        ctrl, x = _ctrl(**lim, **kw), x0.clone()
        for _ in range(25):
            u = ctrl(x)
            assert bool(torch.isfinite(u).all())
            assert 0.0 <= float(u[0]) <= 1.5 and -2.0 <= float(u[1]) <= 2.0
            if name == "explore":  # the limit rows are not in the program: their slack is reported as zero
                assert ctrl.last.slack.shape[-1] == ctrl.num_constraints
                assert float(ctrl.last.slack[..., ctrl.num_barrier_rows:].abs().amax()) == 0.0
            x = ctrl.dynamics.step(x, u)
        progress[name] = float(x[0])
    assert progress["explore"] > 1.0
    assert progress["paper"] < 0.2


def test_next_state_disturbance_rows_are_the_stricter_of_the_two_conditions():
    """With ``disturbance_sigma`` (continuous condition), a barrier row's bound is
    ``max(b(alpha), b(1/dt) + c ||L_w^T a||)``: the decay condition and the next-state chance constraint,
    the latter read from the same controller's rows at the gain ``1/dt``."""
    dist = [0.4, 0.1]
    ctrl = _ctrl(disturbance_sigma=dist, alpha=2.0)
    fast = _ctrl(disturbance_sigma=dist, alpha=1.0 / ctrl.dynamics.dt)
    g = torch.Generator().manual_seed(4)
    x = torch.cat((4 * torch.rand(200, 2, generator=g, dtype=F64) - 1, 6 * torch.rand(200, 1, generator=g, dtype=F64)), -1)
    u = torch.randn(200, 2, generator=g, dtype=F64)
    A, b, h = ctrl.rows(x, u)
    _, b_fast, _ = fast.rows(x, u)
    m_w = ctrl.c.detach() * torch.linalg.vector_norm(A @ ctrl.disturbance_scale, dim=-1)  # L_w = diag(dist) as stored
    got = b + ctrl.disturbance_margin(A, h, x, ctrl.class_k()[0])
    # the stored gain is exp(log_alpha), 1/dt up to rounding: the next-state row is b(1/dt) = b(gain) + (gain - 1/dt) h
    b_next = b_fast + (fast.alpha.detach() - 1.0 / ctrl.dynamics.dt) * h + m_w
    torch.testing.assert_close(got.detach(), torch.maximum(b, b_next).detach(), rtol=0, atol=1e-12)
    far = (h > ctrl.dynamics.dt * (m_w + 2.0 * h)).squeeze(-1)
    assert bool(far.any()) and bool((~far).any())  # both regimes are exercised


def test_diagnostics_tell_which_channel_lost_its_spread():
    """At a row that binds at the nominal (heading at an obstacle close ahead), the paper's program collapses
    the speed channel's spread (``ctrl.last.collapsed``), the exploring one keeps it; the ratio is the
    first step's sample spread over the nominal's, per channel, checked against the recorded perturbations."""
    x = torch.tensor([1.48, 0.9, 0.0], dtype=F64)  # 2 cm from the circle's surface, heading at it
    ratios = {}
    for objective in ("paper", "explore"):
        ctrl = _ctrl(objective=objective, num_samples=200)
        ctrl(x)
        last = ctrl.last
        expected = last.perturbations[:, 0].std(0) / torch.sqrt(torch.diag(ctrl.noise_sigma))
        torch.testing.assert_close(last.spread_ratio, expected, rtol=1e-9, atol=1e-12)
        ratios[objective] = last.spread_ratio
        assert last.collapsed.shape == (2,) and last.binding.shape == ()
    assert bool(ratios["paper"][0] < 0.1) and bool(ratios["explore"][0] > 0.8)


def test_protocol_fields_and_the_benchmark_scripts_quick_modes():
    """The protocol's fields overlap, carry the limits and start clear of every inflated circle; both
    benchmark scripts run their ``--quick`` modes and count every episode."""
    import runpy
    from pathlib import Path

    from torch_mppi_cbf.experiments.fields import PROTOCOL, PROTOCOL_LIMITS, protocol_field

    sc = protocol_field(3)
    assert (sc.u_min, sc.u_max) == PROTOCOL_LIMITS and len(sc.obstacles) == PROTOCOL.num_obstacles
    circles = torch.tensor([o[:3] for o in sc.obstacles], dtype=F64)
    d = torch.cdist(circles[:, :2], circles[:, :2]) - circles[:, 2, None] - circles[None, :, 2]
    assert bool((d + torch.eye(len(circles), dtype=F64) * 1e9 < 0).any())  # some circles overlap
    start = torch.tensor(sc.start[:2], dtype=F64)
    assert bool((torch.linalg.vector_norm(circles[:, :2] - start, dim=-1) - circles[:, 2] >= PROTOCOL.start_clearance).all())
    scripts = Path(__file__).resolve().parents[1] / "scripts"
    stats = runpy.run_path(str(scripts / "bench_protocol.py"))["main"](["--quick", "--no-write"])
    assert sorted(stats) == sorted(f"{name}, {dist}" for name in ("mppi", "mppi-cbf (floor)", "mppi-cbf (explore)",
                                                                                "mppi-cbf (paper)")
                                   for dist in ("euclidean", "geodesic"))
    assert all(s["n"] == 2 and s["errors"] == 0 for s in stats.values())
    counts = runpy.run_path(str(scripts / "bench_from_rest.py"))["main"](["--quick"])
    assert len(counts) == 36 and all(n == 1 for n, _, _ in counts.values())  # 6 variants, 3 scenes, 2 distances


def test_box_minimum_is_the_least_row_value_over_the_box():
    """``box_minimum`` against brute force over the box's corners (a linear function's minimum on a box),
    with one-sided and absent limits giving ``-inf`` only where the row weighs the open side."""
    ctrl = _ctrl(u_min=[-0.5, -2.0], u_max=[1.5, 2.0])
    g = torch.Generator().manual_seed(1)
    A = torch.randn(50, 3, 2, generator=g, dtype=F64)
    A[:5, :, 1] = 0.0  # rows on one channel only
    u = torch.randn(50, 2, generator=g, dtype=F64) * 0.3
    corners = torch.tensor([[lo, hi] for lo in (-0.5, 1.5) for hi in (-2.0, 2.0)], dtype=F64)  # (4, 2)
    brute = ((corners[None, None] - u[:, None, None]) * A[:, :, None]).sum(-1).amin(-1)
    torch.testing.assert_close(ctrl.box_minimum(A, u), brute, rtol=0, atol=1e-12)
    half = _ctrl(u_min=[0.0, -2.0])  # no upper limits
    a = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]], dtype=F64)
    assert half.box_minimum(a, torch.zeros(1, 2, dtype=F64)).tolist() == [[0.0, -math.inf]]


def test_rows_the_box_implies_leave_the_samples_at_the_nominal_spread():
    """``limits="saturate"``: a row every clamped sample satisfies (the box's least value of ``a^T d`` is above
    ``b``) is void, so its program keeps ``mu = 0, P = P0`` and the sample is ``clamp(U + P0 eps)``; with
    ``limits="rows"`` the same row is in the program and moves the mean."""
    # the obstacle ahead allows any speed up to far beyond u_max: its row is implied by the box
    lim = dict(u_min=[-0.2, -1.0], u_max=[0.3, 1.0])
    x = torch.tensor([0.9, 0.9, 0.0], dtype=F64)
    ctrl = _ctrl(**lim, num_samples=64)
    A, b, _ = ctrl.rows(x, torch.zeros(2, dtype=F64), limits=False)
    assert bool((ctrl.box_minimum(A, torch.zeros(2, dtype=F64)) >= b).all())
    assert float(b[0] + ctrl.c * torch.linalg.vector_norm(A[0] @ ctrl.noise_scale)) > 0  # binds with the spread
    ctrl(x)
    du = ctrl.last.perturbations[:, 0]
    # every first-step sample is a clamped draw of N(0, P0 P0^T): the first step's programs left it
    assert bool((ctrl.last.status[:, 0] == 0).all()) and float(ctrl.last.slack[:, 0].abs().max()) < 1e-12
    assert bool(((du >= ctrl.u_min) & (du <= ctrl.u_max)).all())  # U = u_init = 0: the samples are the controls
    assert float(ctrl.last.spread_ratio[1]) > 0.15  # omega keeps its (clamped) spread
    rows = _ctrl(**lim, num_samples=64, limits="rows")
    rows(x)
    assert float(rows.last.perturbations[:, 0, 0].mean()) < float(du[:, 0].mean()) - 0.05  # the row moved the mean


def test_explore_gradient_benchmark_runs():
    """``scripts/bench_explore_grad.py`` at a tiny size: the three objectives timed, with and without gradients."""
    import runpy
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "bench_explore_grad.py"
    out = runpy.run_path(str(script))["main"](["--fields", "1", "--samples", "4", "--horizon", "2", "--calls", "1"])
    assert sorted(out) == ["explore", "floor", "paper"] and all(len(t) == 2 and min(t) > 0 for t in out.values())


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_mean_in_box_keeps_every_row_and_the_largest_uniform_spread(form):
    """``limits="saturate"``: a program mean beyond a limit is clamped into the box and the scale shrunk by
    the largest ``k <= 1`` that keeps each row as the program held it (checked row by row, and one row binds
    where ``k < 1``); a mean inside the box, or one whose rows fail at the clamped mean, is left as it is."""
    ctrl = _ctrl(u_min=[-0.5, -2.0], u_max=[1.5, 2.0], form=form)
    g = torch.Generator().manual_seed(3)
    B, J, m = 400, 3, 2
    u = torch.rand(B, m, generator=g, dtype=F64) * torch.tensor([2.0, 4.0], dtype=F64) - torch.tensor([0.5, 2.0], dtype=F64)
    mean = torch.randn(B, m, generator=g, dtype=F64) * 2.0
    scale = torch.randn(B, m, m, generator=g, dtype=F64) * 0.5
    A = torch.randn(B, J, m, generator=g, dtype=F64)
    c = torch.full((B,), 2.5, dtype=F64)
    spread = torch.linalg.vector_norm(A @ scale, dim=-1)
    need = c[:, None] * (spread if form == "gaussian" else spread**2)
    slack = torch.where(torch.rand(B, J, generator=g, dtype=F64) < 0.2, 0.3, 0.0)
    b = (A @ mean.unsqueeze(-1)).squeeze(-1) + slack - need - torch.rand(B, J, generator=g, dtype=F64) * 0.5  # feasible
    out_mean, out_scale = ctrl.mean_in_box(A, b, slack, mean, scale, u, c)
    lo, hi = ctrl.u_min - u, ctrl.u_max - u
    outside = ((mean < lo) | (mean > hi)).any(-1)
    inside_mean = mean.clamp(lo, hi)
    holds_at_box = ((A @ inside_mean.unsqueeze(-1)).squeeze(-1) - b + slack >= 0).all(-1)
    moved = outside & holds_at_box
    assert int(moved.sum()) > 50 and int((outside & ~holds_at_box).sum()) > 5 and int((~outside).sum()) > 20
    assert torch.equal(out_mean[~moved], mean[~moved]) and torch.equal(out_scale[~moved], scale[~moved])
    torch.testing.assert_close(out_mean[moved], inside_mean[moved])
    k = (out_scale[moved] / scale[moved]).flatten(1)
    assert bool((k.amax(-1) - k.amin(-1) < 1e-12).all()) and bool(((k[:, 0] >= 0) & (k[:, 0] <= 1)).all())  # uniform
    margin = (A @ out_mean.unsqueeze(-1)).squeeze(-1) - b + slack
    new = torch.linalg.vector_norm(A @ out_scale, dim=-1)
    new_need = c[:, None] * (new if form == "gaussian" else new**2)
    assert bool((margin[moved] >= new_need[moved] - 1e-10).all())  # every row as the program held it
    shrunk = k[:, 0] < 1
    gap = (margin[moved] - new_need[moved]).amin(-1)
    assert int(shrunk.sum()) > 20 and bool((gap[shrunk] < 1e-9).all())  # the largest k: a row binds


def test_mean_in_box_batch_inside_returns_it_unchanged():
    """A batch whose program means all lie inside the box comes back as given (the eager shortcut), with the
    same values and gradient as the full selection computes for it (the compiled path's)."""
    ctrl = _ctrl(u_min=[-0.5, -2.0], u_max=[1.5, 2.0])
    g = torch.Generator().manual_seed(4)
    B, J, m = 50, 3, 2
    u = torch.zeros(B, m, dtype=F64)
    mean = (torch.rand(B, m, generator=g, dtype=F64) * 0.8 - 0.4).requires_grad_()
    scale = torch.randn(B, m, m, generator=g, dtype=F64) * 0.3
    A = torch.randn(B, J, m, generator=g, dtype=F64)
    b = (A @ mean.detach().unsqueeze(-1)).squeeze(-1) - 5.0
    slack, c = torch.zeros(B, J, dtype=F64), torch.full((B,), 2.5, dtype=F64)
    out_mean, out_scale = ctrl.mean_in_box(A, b, slack, mean, scale, u, c)
    assert out_mean is mean and out_scale is scale
    ctrl.compile_rollout = True  # the selection without the shortcut
    ref_mean, ref_scale = ctrl.mean_in_box(A, b, slack, mean, scale, u, c)
    assert torch.equal(ref_mean, mean) and torch.equal(ref_scale, scale)
    (g1,) = torch.autograd.grad(ref_mean.square().sum(), mean)
    (g2,) = torch.autograd.grad(out_mean.square().sum(), mean)
    assert torch.equal(g1, g2)
