"""The native solver's scale-only stage (``solver/native_scale_only.py``): rows off the axes binding together.

References: the per-instance cvxpy solve (``tests/reference.py``), the cvxpylayers backend, the interior
point of the same solver, central finite differences (``gradcheck``). Each case is checked to be what it
claims: the instances end in the scale stage (``stage_of``), have two or more active rows that are not
parallel, have a nominal on its limit (the collapse), or need the mean to move (refused).
"""

from __future__ import annotations

import collections

import pytest
import torch
from helpers import cvxpylayers_solution
from instance_suite import Batch, limit_instances, random_instances, spread
from reference import reference_solve

from torch_mppi_cbf.solver.native import NativeSafeDistribution
from torch_mppi_cbf.solver.native_common import Prior
from torch_mppi_cbf.solver.native_scale_only import ScaleOnly, scale_candidates

RHO = 1e4
SCALE = NativeSafeDistribution.stage_index("scale only")
IPM = NativeSafeDistribution.stage_index("interior point")
F64 = torch.float64


def _active(batch: Batch, mean, scale, slack, form: str) -> torch.Tensor:
    resid = (batch.A @ mean[..., None]).squeeze(-1) - batch.b + slack - spread(batch.A, scale, batch.c, form)
    return resid <= 1e-7 * (1.0 + batch.b.abs())


def _not_parallel(batch: Batch, act: torch.Tensor) -> torch.Tensor:
    """``(B,)`` two active rows that are not on one line."""
    u = batch.A / batch.A.norm(dim=-1, keepdim=True)
    cos = (u @ u.mT).abs()
    pair = act.unsqueeze(-1) & act.unsqueeze(-2) & (cos < 1.0 - 1e-6)
    return pair.flatten(1).any(-1)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_scale_stage_ends_limit_programs_and_matches_cvxpy(form):
    """Programs of a robot with limits near obstacles (two CBF rows and four limit rows): most end in the
    scale stage (not in the interior point), with two or more active rows that are not
    parallel and, for a saturated nominal, a collapsed axis; there the solution equals the cvxpylayers
    backend's (1e-6) and, on a few of each kind, the per-instance cvxpy solve (1e-6)."""
    batch = limit_instances(120, 2, seed=7, form=form)
    solver = NativeSafeDistribution(2, 6, form=form, slack_penalty=RHO)
    stage = solver.stage_of(*batch.args)
    assert int((stage == SCALE).sum()) >= 0.4 * len(batch), collections.Counter(stage.tolist())
    sub = batch.select((stage == SCALE).nonzero().squeeze(-1))
    with torch.no_grad():
        mean, scale, slack, ok = solver(*sub.args)
    assert bool(ok.all())
    torch.testing.assert_close(mean, sub.mu0, rtol=0, atol=0)  # the mean stays, no slack
    assert float(slack.abs().max()) == 0.0
    act = _active(sub, mean, scale, slack, form)
    multi = _not_parallel(sub, act)
    e0 = (sub.A @ sub.mu0[..., None]).squeeze(-1) - sub.b
    collapsed = (e0[:, 2:] == 0).any(-1) & act[:, 2:].any(-1)
    # (paper form: a row with no margin at the mean has no multiplier, c ||P^T a||^2 <= 0 has a vanishing
    # gradient on its boundary, and the optimum moves the mean: the stage refuses those)
    assert int(multi.sum()) >= 10, int(multi.sum())
    assert int(collapsed.sum()) >= 3 if form == "gaussian" else int(collapsed.sum()) == 0, int(collapsed.sum())
    ref = cvxpylayers_solution(sub, form, rho=RHO)  # the per-instance reference where SCS does not converge
    for x, y in zip((mean, scale, slack), ref[:3]):
        torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-6)
    for kind in (multi & ~collapsed, collapsed):
        for i in kind.nonzero().squeeze(-1)[:2].tolist():
            r = reference_solve(*(t[i].numpy() for t in sub.args[:4]), float(sub.c[i]), form)
            assert int((r["dual"] > 1e-6).sum()) >= 2
            for x, key in zip((mean, scale, slack), ("mean", "scale", "slack")):
                torch.testing.assert_close(x[i], torch.as_tensor(r[key]), rtol=1e-6, atol=1e-6)


def test_scale_stage_any_m_and_refusals():
    """``m = 3`` random instances: the certified ones equal the interior point's solution (1e-8); the refused
    ones are those where the mean moves or slack is used (the interior point's solution leaves the mean or
    has slack on every refused instance it converges on), so a refusal is never a missed optimum here."""
    batch = random_instances(120, 5, 3, seed=41, violated=(2, 3), form="gaussian")
    solver = NativeSafeDistribution(3, 5, form="gaussian", slack_penalty=RHO)
    with torch.no_grad():
        sc = scale_candidates(*batch.args, form="gaussian", rho=RHO, feas_tol=1e-9, par_tol=1e-12)
        im, iP, is_, conv = solver.run_stage("interior point", *batch.args)[:4]
    assert bool(conv.all())
    found = sc.found
    assert 10 <= int(found.sum()) <= len(batch) - 10, int(found.sum())
    torch.testing.assert_close(sc.scale[found], iP[found], rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(sc.mean[found], im[found], rtol=0, atol=1e-9)
    moved = ((im - batch.mu0).abs().amax(-1) > 1e-7) | (is_.amax(-1) > 1e-7)
    assert bool(moved[~found].all())
    # every returned point is feasible (slack where it is not certified) and costs at least the optimum
    resid = (batch.A @ sc.mean[..., None]).squeeze(-1) - batch.b + sc.slack - spread(batch.A, sc.scale, batch.c, "gaussian")
    assert float(resid.min()) >= -1e-9
    opt = (im - batch.mu0).abs().sum(-1) + (iP - batch.P0).flatten(1).norm(dim=-1) + RHO * is_.sum(-1)
    assert bool((sc.cost >= opt - 1e-8).all())


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_scale_stage_gradcheck(form):
    """Finite differences (all five inputs) on an instance with two active rows off the axes and on one whose
    nominal sits on a limit (the collapsed axis: a linear constraint on the scale; gaussian form only, the
    paper form's optimum moves the mean there)."""
    A = torch.tensor([[[1.3, -0.4], [0.3, 1.1], [0.0, -1.0]]], dtype=F64)
    P0 = torch.tensor([[[0.6, 0.1], [-0.05, 0.5]]], dtype=F64)
    mu0 = torch.zeros(1, 2, dtype=F64)
    c = torch.tensor([2.0], dtype=F64)
    r0 = (A @ P0).norm(dim=-1)
    phi = r0.square() if form == "paper" else r0
    for e0_limit in (3.0, 0.0) if form == "gaussian" else (3.0,):
        e0 = torch.stack([0.4 * c * phi[:, 0], 0.5 * c * phi[:, 1], torch.full_like(c, e0_limit)], -1)
        b = -e0
        args = (A, b, mu0, P0, c)
        with torch.no_grad():
            r = scale_candidates(*args, form=form, rho=RHO, feas_tol=1e-9, par_tol=1e-12)
        assert bool(r.found.all())
        act = _active(Batch(*args, family="limits"), r.mean, r.scale, r.slack, form)[0]
        # two rows off the axes bind; with the axis collapsed the scale has one direction left, in which
        # only the tighter CBF row binds (beside the limit)
        assert act.tolist() == [True, True, False] if e0_limit else (bool(act[2]) and int(act[:2].sum()) == 1)

        if e0_limit:
            def f(A, b, mu0, P0, c):
                out = scale_candidates(A, b, mu0, P0, c, form=form, rho=RHO, feas_tol=1e-9, par_tol=1e-12)
                return out.mean, out.scale, out.slack

            inp = [t.clone().requires_grad_(True) for t in args]
        else:
            # at e0 = 0 the solution is not differentiable in the limit row's margin (b_2, and mu0 through
            # it): one side needs the mean to move. Every other input is checked.
            def f(A, b01, P0, c, b=b):
                b_ = torch.cat([b01, b[:, 2:]], -1)
                out = scale_candidates(A, b_, mu0, P0, c, form=form, rho=RHO, feas_tol=1e-9, par_tol=1e-12)
                return out.mean, out.scale, out.slack

            inp = [t.clone().requires_grad_(True) for t in (A, b[:, :2], P0, c)]
        assert torch.autograd.gradcheck(f, inp, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_scale_stage_float32_and_fixed_modes():
    """float32 data: the stage computes in float64 and agrees with the float64 solve to float32 rounding; the
    fixed-shape mode (``bounded``: the stage runs on its buffer before the interior point) certifies the
    same instances and returns the same solution."""
    batch = limit_instances(60, 2, seed=8)
    compact = NativeSafeDistribution(2, 6, form="gaussian", slack_penalty=RHO)
    on = compact.stage_of(*batch.args) == SCALE
    assert int(on.sum()) >= 20
    with torch.no_grad():
        ref = compact(*batch.args)
        f32 = compact(*(t.float() for t in batch.args))
        for fb in ("bounded",):
            out = NativeSafeDistribution(2, 6, form="gaussian", slack_penalty=RHO, fallback=fb, capacity=64)(*batch.args)
            assert bool(out[3][on].all())
            for x, y in zip(out[:3], ref[:3]):
                torch.testing.assert_close(x[on], y[on], rtol=1e-9, atol=1e-9)
    assert f32[0].dtype == torch.float32 and bool(f32[3].all())
    for x, y in zip(f32[:3], ref[:3]):
        torch.testing.assert_close(x[on].double(), y[on], rtol=1e-4, atol=1e-5)


def _dropped_row_binds(J: int, c: float = 2.0) -> Batch:
    """One program whose working set (six rows) leaves out a row that binds at the solution: ``P0 =
    diag(1, 0.01)``, ``mu0 = 0``; a row along ``(1, 1) / sqrt 2`` violated at ``P0`` (margin ``0.3 c`` at the
    mean against a spread of ``0.71 c``), five rows along ``(1, 0)`` that hold with margin ``0.02..0.06 c`` to
    spare, and a row along ``(0, 1)`` with ``0.09 c`` to spare, the least pressing: shrinking the scale along the
    first row turns ``P^T (0, 1)`` (spread ``0.01 c`` at ``P0``) into ``0.1 c``, where it binds; the rest zero rows."""
    A, b = torch.zeros(1, J, 2, dtype=F64), -torch.ones(1, J, dtype=F64)
    A[0, 0], b[0, 0] = torch.tensor([1.0, 1.0], dtype=F64) / 2**0.5, -0.3 * c
    for k in range(5):
        A[0, 1 + k], b[0, 1 + k] = torch.tensor([1.0, 0.0], dtype=F64), -(1.02 + 0.01 * k) * c
    A[0, 6], b[0, 6] = torch.tensor([0.0, 1.0], dtype=F64), -0.1 * c
    P0 = torch.diag(torch.tensor([1.0, 0.01], dtype=F64)).unsqueeze(0)
    return Batch(A, b, torch.zeros(1, 2, dtype=F64), P0, torch.full((1,), c, dtype=F64), family="limits")


def test_scale_stage_working_set_equals_all_rows():
    """Compact mode runs the scale stage on its ``rows`` most pressing rows: with extra rows (random
    directions, margins of 0.4 to 1.5 times their spread at P0) the solution equals the stage on all rows to
    1e-9 on every instance, and instances where a dropped row binds at the working set's point are solved
    again on all rows (a program built so, :func:`_dropped_row_binds`, the last of the batch: its solution
    has the dropped row active and equals cvxpy's)."""
    base = limit_instances(100, 2, seed=9)
    g = torch.Generator().manual_seed(10)
    B, extra = len(base), 6
    ang = 2 * torch.pi * torch.rand(B, extra, generator=g, dtype=F64)
    Ax = (0.5 + 2.0 * torch.rand(B, extra, 1, generator=g, dtype=F64)) * torch.stack([ang.cos(), ang.sin()], -1)
    spread0 = base.c[:, None] * (Ax @ base.P0).norm(dim=-1)
    bx = -(0.4 + 1.1 * torch.rand(B, extra, generator=g, dtype=F64)) * spread0  # margin at the mean, mu0 = 0
    hand = _dropped_row_binds(base.A.shape[1] + extra)
    batch = Batch(*(torch.cat([x, y], 0) for x, y in zip((torch.cat([base.A, Ax], 1), torch.cat([base.b, bx], 1), base.mu0, base.P0, base.c), hand.args)),
                  family="limits")  # fmt: skip
    J = batch.A.shape[1]
    solver = NativeSafeDistribution(2, J, form="gaussian", slack_penalty=RHO)
    full_calls = []

    class Counted(ScaleOnly):
        def _runs(self, data, kw):
            if data[0].shape[1] == J:
                full_calls.append(data[0].shape[0])
            return super()._runs(data, kw)

    stage, everything = Counted(), Counted(rows=J)  # the working set, all rows
    assert J > stage.rows
    with torch.no_grad():
        ws = stage.solve(solver, batch.args, Prior(), fixed=False)
        ref = everything.solve(solver, batch.args, Prior(), fixed=False)
    assert sum(full_calls[:-1] or [0]) >= 1, full_calls  # the rerun on all rows happened (the last call is ref's)
    assert int(ref.found.sum()) >= 20 and bool((ws.found == ref.found).all())
    f = ref.found
    for x, y in zip(ws[:3], ref[:3]):
        torch.testing.assert_close(x[f], y[f], rtol=1e-9, atol=1e-9)
    # the built program: certified, its dropped row (row 6) active with row 0, cvxpy's solution
    assert bool(ws.found[-1])
    act = _active(hand, ws.mean[-1:], ws.scale[-1:], ws.slack[-1:], "gaussian")[0]
    assert bool(act[0]) and bool(act[6]) and int(act.sum()) == 2, act
    r = reference_solve(*(t[0].numpy() for t in hand.args[:4]), float(hand.c[0]), "gaussian")
    torch.testing.assert_close(ws.scale[-1], torch.as_tensor(r["scale"]), rtol=0, atol=1e-6)
    torch.testing.assert_close(ws.mean[-1], torch.as_tensor(r["mean"]), rtol=0, atol=1e-6)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_scale_stage_early_exit_equals_full_budget(form):
    """The early-exit run (instances leave once certified or at the scale-only optimum the certificate
    refuses) certifies exactly the instances the full fixed budget does, at the same point (1e-9), on
    programs of a robot with limits (the mean stays in most) and random ones (the mean must move in many),
    m = 2 and 3."""
    batches = [limit_instances(150, 2, seed=21, form=form, mean_moves=0.3),
               random_instances(150, 4, 2, seed=22, form=form), random_instances(150, 5, 3, seed=23, form=form)]  # fmt: skip
    for batch in batches:
        kw = dict(form=form, rho=RHO, feas_tol=1e-9, par_tol=1e-12, iters=12)
        with torch.no_grad():
            full = scale_candidates(*batch.args, check_every=0, **kw)
            early = scale_candidates(*batch.args, check_every=4, **kw)
        assert int(full.found.sum()) >= 10 and int((~full.found).sum()) >= 10, int(full.found.sum())
        assert bool((early.found == full.found).all())
        f = full.found
        for x, y in zip(early[:3], full[:3]):
            torch.testing.assert_close(x[f], y[f], rtol=1e-9, atol=1e-9)


def test_two_by_two_adjugate_and_inverse_against_linalg():
    """The explicit 2 x 2 arithmetic the Newton stages use (``adjugate2``, ``_inverse``) against LAPACK:
    general and symmetric matrices, the inverse of ``I + K`` for PSD ``K`` (also for m = 3, the LAPACK path)."""
    from torch_mppi_cbf.solver.native_common import adjugate2
    from torch_mppi_cbf.solver.native_scale_only import _inverse

    g = torch.Generator().manual_seed(3)
    X = torch.randn(200, 2, 2, generator=g, dtype=torch.float64) * torch.logspace(-3, 3, 200, dtype=torch.float64)[:, None, None]
    adj, det = adjugate2(X)
    assert det.shape == (200, 1, 1)
    torch.testing.assert_close(det.reshape(-1), torch.linalg.det(X), rtol=1e-12, atol=0.0)
    torch.testing.assert_close(adj / det, torch.linalg.inv(X), rtol=1e-9, atol=0.0)
    S = X @ X.mT
    adj_s, det_s = adjugate2(S, symmetric=True)
    torch.testing.assert_close(adj_s, adjugate2(S)[0], rtol=0.0, atol=0.0)  # the symmetric shortcut is exact
    torch.testing.assert_close(det_s.reshape(-1), torch.linalg.det(S), rtol=1e-9, atol=1e-12 * S.abs().amax())
    for m in (2, 3):
        F = torch.randn(50, m, m, generator=g, dtype=torch.float64) * 10.0
        K = F @ F.mT
        eye = torch.eye(m, dtype=torch.float64)
        torch.testing.assert_close(_inverse(K), torch.linalg.inv(eye + K), rtol=1e-10, atol=1e-14)
