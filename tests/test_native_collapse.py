"""The native solver's collapsed-row stage (``solver/native_collapsed_row.py``) and its KKT certificate.

References: the per-instance cvxpy solve (``tests/reference.py``), the cvxpylayers backend, the interior
point of the same solver. Each case is checked to be what it claims: the instances end in the collapsed-row
stage (``stage_of``), the mean moves, one active row has ``P^T a = 0`` beside another active row that is not
parallel to it, and some use slack on the collapsed row; the certificate is shown to refuse points that are
feasible but not optimal.
"""

from __future__ import annotations

import collections

import torch
from helpers import cvxpylayers_solution
from instance_suite import Batch, limit_instances, spread
from reference import reference_solve

from torch_mppi_cbf.solver.native import NativeSafeDistribution
from torch_mppi_cbf.solver.native_collapsed_row import collapse_candidates, kkt_certificate

RHO = 1e4
COLLAPSE = NativeSafeDistribution.stage_index("collapsed row")
F64 = torch.float64


def _structure(batch: Batch, mean, scale, slack):
    """Per instance: the mean moved, an active row with ``P^T a = 0``, two active rows not on one line, slack used."""
    resid = (batch.A @ mean[..., None]).squeeze(-1) - batch.b + slack - spread(batch.A, scale, batch.c, "gaussian")
    act = resid <= 1e-7 * (1.0 + batch.b.abs())
    vertex = act & ((batch.A @ scale).norm(dim=-1) <= 1e-9)
    u = batch.A / batch.A.norm(dim=-1, keepdim=True)
    pair = act.unsqueeze(-1) & act.unsqueeze(-2) & ((u @ u.mT).abs() < 1.0 - 1e-6)
    moved = (mean - batch.mu0).abs().amax(-1) > 1e-6
    return moved, vertex.any(-1), pair.flatten(1).any(-1), slack.amax(-1) > 1e-6


def test_collapse_stage_ends_moving_mean_programs_and_matches_cvxpy():
    """Programs of a robot with limits whose CBF row the nominal breaks (the mean has to move): most end in
    the collapsed-row stage (not in the interior point), where the mean moves, a row's
    scale is collapsed and a second, non-parallel row binds; some need slack. There the solution equals the
    cvxpylayers backend's (1e-6), the interior point's (1e-7) and, on a few of each kind, the per-instance
    cvxpy solve (1e-6)."""
    batch = limit_instances(160, 2, seed=12, mean_moves=1.0)
    solver = NativeSafeDistribution(2, 6, form="gaussian", slack_penalty=RHO)
    stage = solver.stage_of(*batch.args)
    assert int((stage == COLLAPSE).sum()) >= 0.5 * len(batch), collections.Counter(stage.tolist())
    sub = batch.select((stage == COLLAPSE).nonzero().squeeze(-1))
    with torch.no_grad():
        mean, scale, slack, ok = solver(*sub.args)
        im, iP, is_, conv = solver.run_stage("interior point", *sub.args)[:4]
    assert bool(ok.all()) and bool(conv.all())
    moved, vertex, pair, slacked = _structure(sub, mean, scale, slack)
    assert bool(moved.all()) and bool(vertex.all()) and int(pair.sum()) >= 0.8 * len(sub), (moved.sum(), vertex.sum(), pair.sum())
    assert int(slacked.sum()) >= 3, int(slacked.sum())
    for x, y in zip((mean, scale, slack), (im, iP, is_)):
        torch.testing.assert_close(x, y, rtol=1e-7, atol=1e-7)
    ref = cvxpylayers_solution(sub, "gaussian", rho=RHO)  # the per-instance reference where SCS does not converge
    for x, y in zip((mean, scale, slack), ref[:3]):
        torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-6)
    for kind in (pair & ~slacked, slacked):
        for i in kind.nonzero().squeeze(-1)[:2].tolist():
            r = reference_solve(*(t[i].numpy() for t in sub.args[:4]), float(sub.c[i]), "gaussian")
            assert int((r["dual"] > 1e-6).sum()) >= 2
            for x, key in zip((mean, scale, slack), ("mean", "scale", "slack")):
                torch.testing.assert_close(x[i], torch.as_tensor(r[key]), rtol=1e-6, atol=1e-6)


def test_kkt_certificate_accepts_optima_and_refuses_other_feasible_points():
    """At the interior point's optima of a mixed batch the certificate holds (where the multipliers are
    unique: most instances); at feasible points near them that are not optimal (the scale shrunk further,
    the mean moved further along a feasible direction), which cost more, it fails on every instance."""
    batch = limit_instances(120, 2, seed=13, mean_moves=0.6)
    solver = NativeSafeDistribution(2, 6, form="gaussian", slack_penalty=RHO)
    with torch.no_grad():
        im, iP, is_, conv = solver.run_stage("interior point", *batch.args)[:4]
    assert bool(conv.all())
    args = dict(rho=RHO, feas_tol=1e-9)
    at_opt = kkt_certificate(*batch.args, im, iP, is_, **args)
    assert int(at_opt.sum()) >= 0.8 * len(batch), int(at_opt.sum())
    # feasible but worse: shrink the scale by 1 % (every spread shrinks, every row still holds), where that
    # costs more (not where the optimal scale is 0: nothing changes there)
    def cost(mean, scale, slack):
        return (mean - batch.mu0).abs().sum(-1) + (scale - batch.P0).flatten(1).norm(dim=-1) + RHO * slack.sum(-1)

    dearer = cost(im, 0.99 * iP, is_) > cost(im, iP, is_) + 1e-6
    assert int(dearer.sum()) >= 0.5 * len(batch), int(dearer.sum())
    worse = kkt_certificate(*batch.args, im, 0.99 * iP, is_, **args)
    assert int((worse & dearer).sum()) == 0, (worse & dearer).nonzero().squeeze(-1).tolist()
    # the mean moved by 1e-3 in the first of eight directions that keeps every row (limits included) satisfied
    dirs = torch.tensor([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=F64) * 1e-3
    margin = (batch.A @ im[..., None]).squeeze(-1) - batch.b + is_ - spread(batch.A, iP, batch.c, "gaussian")  # (B, J)
    gain = (margin.unsqueeze(-1) + batch.A @ dirs.T).amin(1) >= 0  # (B, 8): every row still holds
    ok = gain.any(-1)
    step = dirs[gain.to(torch.int8).argmax(-1)] * ok[:, None]
    assert int(ok.sum()) >= 10, int(ok.sum())
    moved = kkt_certificate(*batch.args, im + step, iP, is_, **args)
    assert int((moved & ok).sum()) == 0 and bool((cost(im + step, iP, is_) > cost(im, iP, is_))[ok].all())


def test_collapse_candidates_never_beat_the_optimum_and_stay_feasible():
    """Every returned point (certified or not) is feasible with its slack and costs at least the interior
    point's optimum (1e-8): the stage's enumeration evaluates feasible points only."""
    batch = limit_instances(150, 2, seed=14, mean_moves=0.7, on_limit=0.4)
    solver = NativeSafeDistribution(2, 6, form="gaussian", slack_penalty=RHO)
    with torch.no_grad():
        co = collapse_candidates(*batch.args, rho=RHO, feas_tol=1e-9, par_tol=1e-12)
        im, iP, is_, conv = solver.run_stage("interior point", *batch.args)[:4]
    assert bool(conv.all())
    resid = (batch.A @ co.mean[..., None]).squeeze(-1) - batch.b + co.slack - spread(batch.A, co.scale, batch.c, "gaussian")
    assert float(resid.min()) >= -1e-9 and float(co.slack.min()) >= 0.0
    opt = (im - batch.mu0).abs().sum(-1) + (iP - batch.P0).flatten(1).norm(dim=-1) + RHO * is_.sum(-1)
    assert bool((co.cost >= opt - 1e-8 * (1.0 + opt)).all())
    f = co.found
    assert int(f.sum()) >= 0.4 * len(batch), int(f.sum())
    torch.testing.assert_close(co.cost[f], opt[f], rtol=1e-9, atol=1e-9)


def test_collapse_stage_float32_fixed_modes_and_gradients():
    """float32 data: computed in float64, equal to the float64 solve to float32 rounding; the fixed-shape modes
    (``dense``; ``bounded``: the stage runs on the buffer) return the same solutions; with gradients wanted the
    same solution, finite gradients (their values: the next test)."""
    batch = limit_instances(60, 1, seed=15, mean_moves=1.0)
    compact = NativeSafeDistribution(2, 5, form="gaussian", slack_penalty=RHO)
    on = compact.stage_of(*batch.args) == COLLAPSE
    assert int(on.sum()) >= 25
    with torch.no_grad():
        ref = compact(*batch.args)
        f32 = compact(*(t.float() for t in batch.args))
        for fb in ("dense", "bounded"):
            out = NativeSafeDistribution(2, 5, form="gaussian", slack_penalty=RHO, fallback=fb, capacity=64)(*batch.args)
            assert bool(out[3][on].all())
            for x, y in zip(out[:3], ref[:3]):
                torch.testing.assert_close(x[on], y[on], rtol=1e-7, atol=1e-7)
    assert f32[0].dtype == torch.float32 and bool(f32[3].all())
    for x, y in zip(f32[:3], ref[:3]):
        torch.testing.assert_close(x[on].double(), y[on], rtol=1e-4, atol=1e-5)
    grads = [t.clone().requires_grad_() for t in batch.args]
    tracked = compact(*grads)
    for x, y in zip(tracked[:3], ref[:3]):
        torch.testing.assert_close(x.detach(), y, rtol=1e-7, atol=1e-7)
    sum(t.sum() for t in tracked[:3]).backward()
    assert all(torch.isfinite(t.grad).all() for t in grads)


def _directional(solver_or_fn, args, weights, direction):
    """``(B,)`` the derivative of a fixed linear functional of each instance's solution along ``direction``."""
    inputs = [t.clone().requires_grad_(True) for t in args]
    out = solver_or_fn(*inputs)
    value = sum((o * w).flatten(1).sum(-1) for o, w in zip(out[:3], weights)).sum()
    grads = torch.autograd.grad(value, inputs)
    return sum((g * d).reshape(g.shape[0], -1).sum(-1) for g, d in zip(grads, direction))


def test_collapse_stage_derivatives_match_central_differences():
    """With every input requiring grad the stage serves its programs (the derivative of the selected structure:
    the collapsed row, the mean's vertex and the norm's breakpoint or stationary point). Along a random
    direction of all five inputs it equals central differences of the solver's values (which the other tests
    check against cvxpy) wherever the solution is smooth at the differences' scale. These programs (limits at
    the nominal, the mean moving) are often at a kink: there the one-sided quotients differ, no derivative
    exists, and the interior point's and cvxpylayers' generalised derivatives differ from this one too."""
    batch = limit_instances(60, 1, seed=15, mean_moves=1.0)
    solver = NativeSafeDistribution(2, 5, form="gaussian", slack_penalty=RHO)
    tracked = [t.clone().requires_grad_(True) for t in batch.args]
    with torch.enable_grad():
        route = solver._compact(tuple(tracked), record=True)  # the routing of a solve with gradients
    sub = batch.select((route == COLLAPSE).nonzero().squeeze(-1))
    B = len(sub)
    assert B >= 25, collections.Counter(route.tolist())
    g = torch.Generator().manual_seed(4)
    weights = [torch.randn(shape, generator=g, dtype=F64) for shape in ((B, 2), (B, 2, 2), (B, 5))]
    direction = [torch.randn(t.shape, generator=g, dtype=F64) for t in sub.args]
    native = _directional(solver, sub.args, weights, direction)
    h = 1e-5
    with torch.no_grad():
        f = lambda a: sum((o * w).flatten(1).sum(-1) for o, w in zip(solver(*a)[:3], weights))  # noqa: E731
        f0 = f(sub.args)
        fp, fm = f([t + h * d for t, d in zip(sub.args, direction)]), f([t - h * d for t, d in zip(sub.args, direction)])
    central = (fp - fm) / (2 * h)
    smooth = ((fp - f0) / h - (f0 - fm) / h).abs() <= 1e-4 * (1.0 + central.abs())
    assert int(smooth.sum()) >= 0.6 * B, int(smooth.sum())
    err = (native - central).abs() / (1.0 + central.abs())
    assert float(err[smooth].max()) < 1e-5, float(err[smooth].max())


def test_collapse_stage_interior_norm_from_a_rollout():
    """A program of an MPPI-CBF rollout of the double integrator with limit rows (three CBF rows, the four limits
    ``|u_k| <= 2``; digits rounded): the optimum collapses the scale along the violated CBF row and keeps a
    norm ``t = ||P||_F`` strictly between 0 and its largest value ``||n n^T P0||``, at a stationary point of the
    reduced cost (not a breakpoint: both coordinates of the mean move, the one other active row is a limit).
    It ends in the collapsed-row stage and equals the per-instance cvxpy solve (1e-6)."""
    A = torch.tensor([[[-0.3158, -3.3602], [-2.0129, -1.6632], [-3.7100, 0.0339], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]], dtype=F64)
    b = torch.tensor([[-19.807, 3.3817, -45.429, -1.8725, -1.6301, -2.1275, -2.3699]], dtype=F64)
    mu0, P0, c = torch.zeros(1, 2, dtype=F64), 0.5 * torch.eye(2, dtype=F64)[None], torch.tensor([2.878], dtype=F64)
    batch = Batch(A, b, mu0, P0, c, family="limits")
    solver = NativeSafeDistribution(2, 7, form="gaussian", slack_penalty=RHO)
    assert solver.stage_of(*batch.args).tolist() == [COLLAPSE]
    with torch.no_grad():
        mean, scale, slack, ok = solver(*batch.args)
    assert bool(ok.all())
    moved, vertex, pair, slacked = _structure(batch, mean, scale, slack)
    assert bool(vertex[0]) and bool(pair[0]) and not bool(slacked[0])
    assert float((mean - mu0).abs().min()) > 1e-3  # both coordinates move
    n = torch.tensor([3.3602, -0.3158], dtype=F64) / torch.tensor([3.3602, -0.3158], dtype=F64).norm()  # normal of row 0
    t, t0 = float(scale.norm()), float((P0[0].T @ n).norm())
    assert 1e-3 < t < t0 - 1e-3, (t, t0)
    r = reference_solve(*(x[0].numpy() for x in batch.args[:4]), float(c[0]), "gaussian")
    for x, key in zip((mean, scale, slack), ("mean", "scale", "slack")):
        torch.testing.assert_close(x[0], torch.as_tensor(r[key]), rtol=1e-6, atol=1e-6)
    # the stationary point's derivative (the norm inside its piece), against the interior point's, every input
    tracked = [t.clone().requires_grad_(True) for t in batch.args]
    with torch.enable_grad():
        assert solver._compact(tuple(tracked), record=True).tolist() == [COLLAPSE]
    g = torch.Generator().manual_seed(5)
    weights = [torch.randn(shape, generator=g, dtype=F64) for shape in ((1, 2), (1, 2, 2), (1, 7))]
    direction = [torch.randn(t.shape, generator=g, dtype=F64) for t in batch.args]
    native = _directional(solver, batch.args, weights, direction)
    ip = _directional(lambda *a: solver.run_stage("interior point", *a), batch.args, weights, direction)
    assert abs(float(native - ip)) < 1e-6 * (1.0 + abs(float(ip)))


def test_certificate_refuses_wrong_slack_and_stage_handles_zero_rows_and_empty_batches():
    """Slack where no row needs it (extra slack on a tight row, or on a row that holds) costs more and is
    refused; a zero row ``0 >= b`` with ``b > 0`` needs its slack ``b`` (certified with it, refused without);
    float32 inputs are checked the same; an empty batch returns empty tensors."""
    batch = limit_instances(80, 1, seed=16, mean_moves=1.0)
    solver = NativeSafeDistribution(2, 5, form="gaussian", slack_penalty=RHO)
    with torch.no_grad():
        im, iP, is_, conv = solver.run_stage("interior point", *batch.args)[:4]
    args = dict(rho=RHO, feas_tol=1e-9)
    ok = kkt_certificate(*batch.args, im, iP, is_, **args)
    assert int(ok.sum()) >= 60 and bool(conv.all())
    for j in (0, 3):  # the CBF row and a limit row: 1e-3 more slack
        extra = is_.clone()
        extra[:, j] += 1e-3
        assert int((kkt_certificate(*batch.args, im, iP, extra, **args) & ok).sum()) == 0
    f32 = kkt_certificate(*(t.float() for t in batch.args), im.float(), iP.float(), is_.float(), rho=RHO, feas_tol=1e-5)
    assert int((f32 & ok).sum()) >= 0.9 * int(ok.sum())
    # a zero row appended: b = 0.7 needs slack 0.7 (cost + rho 0.7), b = -0.7 none
    for bz in (0.7, -0.7):
        A = torch.cat([batch.A, torch.zeros(len(batch), 1, 2, dtype=F64)], 1)
        b = torch.cat([batch.b, torch.full((len(batch), 1), bz, dtype=F64)], 1)
        co = collapse_candidates(A, b, batch.mu0, batch.P0, batch.c, rho=RHO, feas_tol=1e-9, par_tol=1e-12)
        assert int((co.found & ok).sum()) >= 0.9 * int(ok.sum())
        torch.testing.assert_close(co.slack[co.found, -1], torch.full_like(co.slack[co.found, -1], max(bz, 0.0)))
        if bz > 0:
            no = co.slack.clone()
            no[:, -1] = 0.0
            assert not bool(kkt_certificate(A, b, batch.mu0, batch.P0, batch.c, co.mean, co.scale, no, **args).any())
    empty = collapse_candidates(*(t[:0] for t in batch.args), rho=RHO, feas_tol=1e-9, par_tol=1e-12)
    assert empty.found.shape == (0,) and empty.mean.shape == (0, 2) and empty.slack.shape == (0, 5)


def test_collapse_stage_gradients_stay_finite_without_noise_on_a_channel():
    """A sampling scale with no spread on one channel (``P0 = diag(0.41, 0)``: ``C = 0`` for a collapsed limit
    row): the fixed-shape drivers run every pass of the stage on every instance and keep one, and a discarded
    pass's stationary point must not send a nan through the square root's derivative at zero (the derivatives
    w.r.t. ``A`` and ``P0`` in "dense" and "bounded")."""
    A = torch.tensor([[[-2.649579525105078, 1.1780295150182065], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]], dtype=F64)
    b = torch.tensor([[3.0371290912976745, -1.5861705187946717, -2.4138294812053283, -4.0, 0.0]], dtype=F64)
    mu0, P0 = torch.zeros(1, 2, dtype=F64), torch.tensor([[[0.4113662689677083, 0.0], [0.0, 0.0]]], dtype=F64)
    c = torch.tensor([1.6895785064866857], dtype=F64)
    means = []
    for fallback in ("compact", "dense", "bounded"):
        solver = NativeSafeDistribution(2, 5, form="gaussian", slack_penalty=RHO, fallback=fallback)
        args = [t.clone().requires_grad_() for t in (A, b, mu0, P0, c)]
        mean, scale, slack, ok = solver(*args)
        assert bool(ok.all())
        (mean.sum() + scale.sum() + slack.sum()).backward()
        assert all(bool(torch.isfinite(t.grad).all()) for t in args), fallback
        means.append(mean.detach())
    for m in means[1:]:
        torch.testing.assert_close(m, means[0], rtol=1e-9, atol=1e-9)
