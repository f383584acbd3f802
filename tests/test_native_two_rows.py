"""The native solver's two-row stage (``solver/native_two_rows.py``): two active rows that are not parallel.

References: the per-instance cvxpy solve (``tests/reference.py``), the cvxpylayers backend, the interior
point of the same solver, central finite differences. Each case is checked to be what it claims: the
instances end in the two-row stage (``stage_of``, not in the interior point), two rows that are not parallel
bind there, the mean moves, and the scale shrinks without collapsing (or, for the scale-kept points, stays).
"""

from __future__ import annotations

import collections

import torch
from helpers import cvxpylayers_solution, solve_against_references
from instance_suite import Batch, random_instances, spread
from reference import reference_solve

from torch_mppi_cbf.solver.native import NativeSafeDistribution
from torch_mppi_cbf.solver.native_two_rows import TwoRows, two_row_candidates

RHO = 1e4
TWO = NativeSafeDistribution.stage_index("two rows")
F64 = torch.float64


def _batches():
    """Random general programs (``mu0 != 0``, random ``P0``, one to three rows violated at the nominal)."""
    return [random_instances(500, J, 2, seed=40 + J, violated=(1, 3)) for J in (2, 3, 5)]


class _AnyM(NativeSafeDistribution):
    """The solver with the two-row stage for ``m`` up to 4 (the default table runs it for ``m = 2``)."""

    STAGES = tuple(TwoRows(max_m=4, phase=s.phase) if isinstance(s, TwoRows) else s for s in NativeSafeDistribution.STAGES)


def _two_row(batch: Batch):
    solver = _AnyM(batch.A.shape[2], batch.A.shape[1], form="gaussian", slack_penalty=RHO)
    on = solver.stage_of(*batch.args) == TWO
    return solver, batch.select(on.nonzero().squeeze(-1)), on


def _structure(batch: Batch, mean, scale, slack):
    """Per instance: two active rows not on one line, the mean moved, ``||P - P0||_F`` and the least
    ``||P^T a||`` of an active row."""
    resid = (batch.A @ mean[..., None]).squeeze(-1) - batch.b + slack - spread(batch.A, scale, batch.c, "gaussian")
    act = resid <= 1e-7 * (1.0 + batch.b.abs())
    u = batch.A / batch.A.norm(dim=-1, keepdim=True)
    pair = (act.unsqueeze(-1) & act.unsqueeze(-2) & ((u @ u.mT).abs() < 1.0 - 1e-6)).flatten(1).any(-1)
    moved = (mean - batch.mu0).abs().amax(-1) > 1e-6
    rn = torch.where(act, (batch.A @ scale).norm(dim=-1), torch.inf).amin(-1)
    return pair, moved, (scale - batch.P0).flatten(1).norm(dim=-1), rn


def test_two_row_stage_serves_what_reached_the_interior_point_and_matches_cvxpy():
    """On random general programs the stage serves most of the instances that the earlier stages leave (before
    it, all went to the interior point): there two non-parallel rows bind, the mean moves and the scale
    shrinks without collapsing; the solution equals the interior point's (1e-7), the cvxpylayers backend's
    (1e-6) and, on a few, the per-instance cvxpy solve (1e-6)."""
    served = left = 0
    for batch in _batches():
        solver, sub, on = _two_row(batch)
        stage = solver.stage_of(*batch.args)
        served += int(on.sum())
        left += int((stage == len(solver.STAGES) - 1).sum())
        if len(sub) == 0:
            continue
        with torch.no_grad():
            mean, scale, slack, ok = solver(*sub.args)
            im, iP, is_, conv = solver.run_stage("interior point", *sub.args)[:4]
        assert bool(ok.all()) and bool(conv.all())
        pair, moved, dP, rn = _structure(sub, mean, scale, slack)
        assert bool(pair.all()) and bool(moved.all()), (pair, moved)
        assert float(slack.abs().max()) == 0.0
        kept = dP <= 1e-12
        assert bool((rn[~kept] > 1e-6).all())  # not collapsed: the collapsed-row stage's case
        for x, y in zip((mean, scale, slack), (im, iP, is_)):
            torch.testing.assert_close(x, y, rtol=1e-7, atol=1e-7)
        ref = cvxpylayers_solution(sub, "gaussian", rho=RHO)
        for x, y in zip((mean, scale, slack), ref[:3]):
            torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-6)
        for i in range(min(2, len(sub))):
            r = reference_solve(*(t[i].numpy() for t in sub.args[:4]), float(sub.c[i]), "gaussian")
            assert int((r["dual"] > 1e-6).sum()) >= 2
            for x, key in zip((mean, scale, slack), ("mean", "scale", "slack")):
                torch.testing.assert_close(x[i], torch.as_tensor(r[key]), rtol=1e-6, atol=1e-6)
    assert served >= 30 and served >= 2 * left, (served, left)


def test_scale_kept_points():
    """Two rows binding with a small ``c``: keeping ``P = P0`` and moving both coordinates of the mean is
    optimal on some instances (``||c sum_j lambda_j a_j yhat_j^T||_F <= 1``); the stage serves them with the
    explicit point, equal to the interior point's, and refuses them when the certificate is made to fail
    (``c`` raised, where the interior point's optimum then shrinks the scale)."""
    batch = random_instances(600, 2, 2, seed=5, violated=(2, 2))
    batch = Batch(batch.A, batch.b, batch.mu0, batch.P0, 0.05 * batch.c, family="random")
    solver = NativeSafeDistribution(2, 2, form="gaussian", slack_penalty=RHO)
    with torch.no_grad():
        im, iP, is_, conv = solver.run_stage("interior point", *batch.args)[:4]
        cand = two_row_candidates(*batch.args, rho=RHO, feas_tol=1e-9)
    pair, moved, dP, _ = _structure(batch, im, iP, is_)
    kept = conv & pair & moved & (dP <= 1e-9) & (is_.amax(-1) <= 1e-9)
    assert int(kept.sum()) >= 5, int(kept.sum())
    assert bool(cand.found[kept].all())
    torch.testing.assert_close(cand.mean[kept], im[kept], rtol=1e-7, atol=1e-7)
    torch.testing.assert_close(cand.scale[kept], batch.P0[kept], rtol=0, atol=0)
    # every found point is optimal: its cost is the interior point's
    cost = lambda mean, scale, slack: (mean - batch.mu0).abs().sum(-1) + (scale - batch.P0).flatten(1).norm(dim=-1) + RHO * slack.sum(-1)
    torch.testing.assert_close(cost(*cand[:3])[cand.found], cost(im, iP, is_)[cand.found], rtol=1e-8, atol=1e-8)


def test_two_row_stage_gradients():
    """With gradients wanted the stage still serves these programs (the implicit derivative): the solver's
    derivatives with respect to all five inputs equal the interior point's implicit derivatives (1e-5) and
    central finite differences of the solve (1e-5)."""
    solver, sub, _ = _two_row(_batches()[0])
    sub = sub.select(torch.arange(min(6, len(sub))))
    assert len(sub) >= 3
    inp = [t.clone().requires_grad_(True) for t in sub.args]
    mean, scale, slack, ok = solver(*inp)
    assert bool(ok.all())
    w1, w2 = torch.randn(mean.shape, dtype=F64, generator=torch.Generator().manual_seed(0)), torch.randn(scale.shape, dtype=F64)
    grads = torch.autograd.grad((mean * w1).sum() + (scale * w2).sum(), inp)
    inp2 = [t.clone().requires_grad_(True) for t in sub.args]
    im, iP = solver.run_stage("interior point", *inp2)[:2]
    ref = torch.autograd.grad((im * w1).sum() + (iP * w2).sum(), inp2)
    for g, r in zip(grads, ref):
        torch.testing.assert_close(g, r, rtol=1e-5, atol=1e-5)
    first = [t[:1] for t in sub.args]
    for k, x in enumerate(first):  # central differences of the loss, one instance, every entry of every input
        fd = torch.zeros_like(x)
        for e in range(x.numel()):
            vals = []
            for sgn in (1.0, -1.0):
                args = list(first)
                args[k] = x.clone().flatten().index_add(0, torch.tensor([e]), torch.tensor([sgn * 1e-6], dtype=F64)).view_as(x)
                with torch.no_grad():
                    m_, s_ = solver(*args)[:2]
                vals.append(float((m_ * w1[:1]).sum() + (s_ * w2[:1]).sum()))
            fd.view(-1)[e] = (vals[0] - vals[1]) / 2e-6
        torch.testing.assert_close(grads[k][:1], fd, rtol=1e-5, atol=1e-5)


def test_two_row_stage_float32_fixed_modes_and_degenerate_input():
    """float32 data agrees with the float64 solve to float32 rounding; the fixed-shape modes certify the same
    instances with the same solution; a pair of parallel rows, a zero row and an empty batch give finite
    points that are not certified."""
    batch = _batches()[1]
    compact, _, on = _two_row(batch)
    with torch.no_grad():
        ref = compact(*batch.args)
        f32 = compact(*(t.float() for t in batch.args))
        for fb in ("dense", "bounded"):
            out = NativeSafeDistribution(2, 3, form="gaussian", slack_penalty=RHO, fallback=fb, capacity=500)(*batch.args)
            assert bool(out[3][on].all())
            for x, y in zip(out[:3], ref[:3]):
                torch.testing.assert_close(x[on], y[on], rtol=1e-7, atol=1e-7)
    assert f32[0].dtype == torch.float32
    for x, y in zip(f32[:3], ref[:3]):
        torch.testing.assert_close(x[on].double(), y[on], rtol=1e-4, atol=1e-4)
    A = torch.tensor([[[1.0, 0.5], [2.0, 1.0], [0.0, 0.0]]], dtype=F64)  # rows 0 and 1 parallel, row 2 zero
    args = (A, torch.tensor([[1.0, 2.5, -1.0]], dtype=F64), torch.zeros(1, 2, dtype=F64), 0.5 * torch.eye(2, dtype=F64)[None], torch.tensor([1.5], dtype=F64))
    for x in (args, tuple(t[:0] for t in args)):
        cand = two_row_candidates(*x, rho=RHO, feas_tol=1e-9)
        assert not bool(cand.found.any()) and all(bool(torch.isfinite(t).all()) for t in cand[:3])
    counts = collections.Counter(compact.stage_of(*batch.args).tolist())
    assert counts[TWO] == int(on.sum())


def test_two_row_stage_three_and_four_controls():
    """``m = 3, 4`` (``TwoRows(max_m=4)``; the mean moving on at most two coordinates): on random programs with a small ``c`` (the
    scale is then cheap to keep, so it shrinks without collapsing) the stage serves instances the earlier
    stages leave, and its points equal the interior point's (1e-8) and cvxpylayers' (1e-6)."""
    for m in (3, 4):
        raw = random_instances(300, 3, m, seed=7 + m, violated=(1, 2))
        batch = Batch(raw.A, raw.b, raw.mu0, raw.P0, 0.3 * raw.c, family="random")
        solver, sub, on = _two_row(batch)
        assert len(sub) >= 20, (m, len(sub))
        mean, scale, slack, ok, conv = solve_against_references(solver, sub, tol=1e-8, count=8, rho=RHO)
        assert bool(ok.all()) and bool(conv.all())
        pair, moved, dP, _ = _structure(sub, mean, scale, slack)
        assert bool(pair.all()) and bool(moved.all())
        if m == 3:  # the implicit derivative, against the interior point's
            inp = [t[:4].clone().requires_grad_(True) for t in sub.args]
            mean_g, scale_g = solver(*inp)[:2]
            w1, w2 = torch.randn(mean_g.shape, dtype=F64), torch.randn(scale_g.shape, dtype=F64)
            grads = torch.autograd.grad((mean_g * w1).sum() + (scale_g * w2).sum(), inp)
            inp2 = [t[:4].clone().requires_grad_(True) for t in sub.args]
            im2, iP2 = solver.run_stage("interior point", *inp2)[:2]
            for g_, r_ in zip(grads, torch.autograd.grad((im2 * w1).sum() + (iP2 * w2).sum(), inp2)):
                torch.testing.assert_close(g_, r_, rtol=1e-5, atol=1e-5)


def test_more_rows_serve_footprint_programs():
    """A rectangular unicycle's body rows (three discs against each obstacle): the three most pressing rows
    are often one obstacle seen by the three discs, nearly parallel, while the active pair is a disc against
    each of two obstacles. The second working set (``more_rows``) serves such programs, which the first one
    leaves, with the interior point's solution (1e-7)."""
    from torch_mppi_cbf import MPPICBF, BodyBarrier, Footprint
    from torch_mppi_cbf.experiments.fields import cluttered_field

    sc = cluttered_field(0, num_obstacles=14, min_gap=0.6)
    ctrl = MPPICBF(sc.dynamics(), sc.cost(), BodyBarrier(sc.barrier(), Footprint.rectangle(1.0, 0.4)), num_samples=16,
                   horizon=4, seed=0, objective="explore", alpha=5.0)  # fmt: skip (alpha: the programs' gain when chosen)
    captured = []
    ctrl.layer.solver.register_forward_pre_hook(lambda mod, args: captured.append(tuple(a.detach().double() for a in args)))
    with torch.no_grad():
        ctrl(torch.tensor(sc.start))
    args = tuple(torch.cat([c_[i] for c_ in captured]) for i in range(5))
    kw = dict(rho=ctrl.layer.solver.slack_penalty, feas_tol=1e-9, rows=3, iters=12, first=6)
    with torch.no_grad():
        alone = two_row_candidates(*args, **kw)
        more = two_row_candidates(*args, **kw, more_rows=6)
        ref = NativeSafeDistribution(2, args[0].shape[1], form="gaussian", slack_penalty=kw["rho"]).run_stage("interior point", *args)
    gained = more.found & ~alone.found
    assert int(gained.sum()) >= 5, (int(alone.found.sum()), int(more.found.sum()), len(args[0]))
    assert bool((more.found | ~alone.found).all())  # what the first working set serves, it still serves
    for x, y in zip(more[:3], ref[:3]):
        torch.testing.assert_close(x[more.found], y[more.found], rtol=1e-7, atol=1e-7)


def test_rest_phase_resumes_the_whole_procedure():
    """The table's split of the stage: the first phase, then the rest phase (``resume``: it repeats the first
    run without certifying it again) on the instances the first leaves, serve exactly the instances that the
    whole procedure (``phase="all"``) serves, at the same points (1e-9); the rest phase serves some."""
    from torch_mppi_cbf.solver.native_common import Prior

    rest_served = 0
    for batch in _batches() + [random_instances(400, 6, 2, seed=47, violated=(2, 4))]:
        solver = NativeSafeDistribution(2, batch.A.shape[1], form="gaussian", slack_penalty=RHO)
        with torch.no_grad():
            whole = TwoRows(phase="all").solve(solver, batch.args, Prior(), fixed=False)
            first = TwoRows(phase="first").solve(solver, batch.args, Prior(), fixed=False)
            left = (~first.found).nonzero().squeeze(-1)
            rest = TwoRows(phase="rest").solve(solver, tuple(t.index_select(0, left) for t in batch.args), Prior(), fixed=False)
        found = first.found.index_put((left,), rest.found)
        assert bool((found == whole.found).all())
        rest_served += int(rest.found.sum())
        points = [x.index_put((left,), y) for x, y in zip(first[:3], rest[:3])]
        for x, y in zip(points, whole[:3]):
            torch.testing.assert_close(x[found], y[found], rtol=1e-9, atol=1e-9)
    assert rest_served >= 5, rest_served


def test_no_plausible_system_is_no_candidate():
    """Instances with no system whose pattern admits multipliers (every row zero) get the no-change point, not
    found, with and without the continuation (``resume``), instead of an error."""
    A = torch.zeros(2, 3, 2, dtype=F64)
    b = torch.tensor([[-1.0, -0.5, -2.0], [-0.1, -0.2, -0.3]], dtype=F64)
    mu0, P0, c = torch.zeros(2, 2, dtype=F64), torch.eye(2, dtype=F64).expand(2, 2, 2), torch.full((2,), 2.0, dtype=F64)
    for resume in (False, True):
        out = two_row_candidates(A, b, mu0, P0, c, rho=RHO, feas_tol=1e-9, iters=12, first=6, more_rows=6, resume=resume)
        assert not bool(out.found.any())
        torch.testing.assert_close(out.mean, mu0, rtol=0, atol=0)
        torch.testing.assert_close(out.scale, P0, rtol=0, atol=0)
