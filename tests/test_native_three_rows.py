"""The native solver's three-row stage (``solver/native_three_rows.py``): three rows binding at once.

References: the interior point of the same solver, the cvxpylayers backend. The instances are the programs
MPPI-CBF solves for a double integrator with ``condition="hocbf"`` and its limits as rows in a cluttered field
(``tools/instance_suite.py: model_pool``); those the three-row stage serves are checked to be what it claims:
three rows active, the mean moving, the scale shrunk without collapsing.
"""

from __future__ import annotations

import torch
from helpers import solve_against_references
from instance_suite import model_pool, spread

from torch_mppi_cbf.solver.native import NativeSafeDistribution
from torch_mppi_cbf.solver.native_common import pressing_order
from torch_mppi_cbf.solver.native_three_rows import three_row_candidates

RHO = 1e4
THREE = NativeSafeDistribution.stage_index("three rows")


def test_three_row_stage_serves_limit_programs_and_matches_references():
    pool = model_pool("double-integrator", 20, fields=1, envs=8, steps=4)
    solver = NativeSafeDistribution(2, pool.A.shape[1], form="gaussian", slack_penalty=RHO)
    stage = solver.stage_of(*pool.args)
    on = stage == THREE
    assert int(on.sum()) >= 20 and int(on.sum()) >= 2 * int((stage == len(solver.STAGES) - 1).sum()), (int(on.sum()),)
    sub = pool.select(on.nonzero().squeeze(-1)[:60])
    mean, scale, slack, ok, conv = solve_against_references(solver, sub, tol=1e-7, count=6, rho=RHO)
    assert bool(ok.all()) and bool(conv.all()) and float(slack.abs().max()) == 0.0
    resid = (sub.A @ mean[..., None]).squeeze(-1) - sub.b - spread(sub.A, scale, sub.c, "gaussian")
    active = (resid <= 1e-7 * (1.0 + sub.b.abs())) & (sub.A.norm(dim=-1) > 0)
    assert bool((active.sum(-1) >= 3).all())
    assert bool(((mean - sub.mu0).abs().amax(-1) > 1e-6).all())
    assert bool(((sub.A @ scale).norm(dim=-1)[active] > 1e-6).all())  # not collapsed


def test_three_row_stage_derivative_matches_central_differences_and_the_interior_point():
    """With every input requiring grad the stage serves the programs where exactly its three rows are active
    (one Newton step of the certified system with the data's graph); along a random direction of each input
    the derivative equals central differences of the solver and the interior point's implicit derivative. The
    programs where a fourth row binds too (four limit rows equally tight, the mean at the nominal) are not
    served with a derivative (the triple's would miss that row)."""
    pool = model_pool("double-integrator", 20, fields=1, envs=8, steps=4)
    J = pool.A.shape[1]
    solver = NativeSafeDistribution(2, J, form="gaussian", slack_penalty=RHO)
    tracked = [t.clone().requires_grad_(True) for t in pool.args]
    with torch.enable_grad():
        route = solver._compact(tuple(tracked), record=True)
    sub = pool.select((route == THREE).nonzero().squeeze(-1)[:40])
    B = len(sub)
    assert B >= 20
    with torch.no_grad():
        mean, scale, slack, _ = solver(*sub.args)
    resid = (sub.A @ mean[..., None]).squeeze(-1) - sub.b + slack - spread(sub.A, scale, sub.c, "gaussian")
    assert bool((((resid.abs() <= 1e-8 * (1.0 + sub.b.abs())) & (sub.A.norm(dim=-1) > 0)).sum(-1) == 3).all())
    g = torch.Generator().manual_seed(0)
    weights = [torch.randn(shape, generator=g, dtype=torch.float64) for shape in ((B, 2), (B, 2, 2), (B, J))]

    def functional(fn, args):
        out = fn(*args)
        return sum((o * w).flatten(1).sum(-1) for o, w in zip(out[:3], weights))

    def directional(fn, direction):
        inputs = [t.clone().requires_grad_(True) for t in sub.args]
        grads = torch.autograd.grad(functional(fn, inputs).sum(), inputs)
        return sum((gr * d).reshape(B, -1).sum(-1) for gr, d in zip(grads, direction))

    ip = lambda *a: solver.run_stage("interior point", *a)  # noqa: E731
    h = 1e-5
    for k in range(5):  # one input at a time: A, b, mu0, P0, c
        direction = [torch.randn(t.shape, generator=g, dtype=torch.float64) if i == k else torch.zeros_like(t)
                     for i, t in enumerate(sub.args)]  # fmt: skip
        native = directional(solver, direction)
        with torch.no_grad():
            f0 = functional(solver, sub.args)
            fp = functional(solver, [t + h * d for t, d in zip(sub.args, direction)])
            fm = functional(solver, [t - h * d for t, d in zip(sub.args, direction)])
        central = (fp - fm) / (2 * h)
        smooth = ((fp - f0) / h - (f0 - fm) / h).abs() <= 1e-4 * (1.0 + central.abs())
        assert int(smooth.sum()) >= 0.9 * B
        assert float(((native - central).abs() / (1.0 + central.abs()))[smooth].max()) < 1e-6, k
        ref = directional(ip, direction)
        assert float(((native - ref).abs() / (1.0 + ref.abs())).max()) < 1e-6, k
    # the stage alone on the pool's other programs, with gradients: where it certifies a point, it offers its
    # derivative exactly where three rows are active there (a fourth one binding: not served)
    rest = pool.select((route != THREE).nonzero().squeeze(-1)[:400])
    cand = solver.run_stage("three rows", *[t.clone().requires_grad_(True) for t in rest.args])
    found = cand.found
    resid = (rest.A @ cand.mean.detach()[..., None]).squeeze(-1) - rest.b - spread(rest.A, cand.scale.detach(), rest.c, "gaussian")
    three = ((resid.abs() <= 1e-8 * (1.0 + rest.b.abs())) & (rest.A.norm(dim=-1) > 0)).sum(-1) == 3
    assert int((found & ~three).sum()) >= 10  # certified points with a fourth active row exist here
    assert torch.equal(cand.grad_ok[found], three[found])


def test_three_row_candidates_degenerate_input():
    """Fewer than three rows, an empty batch and a point no triple certifies give finite points, not found."""
    A = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]], dtype=torch.float64)
    args = (A, torch.tensor([[0.5, 0.5]], dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64),
            torch.eye(2, dtype=torch.float64)[None], torch.tensor([1.0], dtype=torch.float64))
    for x in (args, tuple(t[:0] for t in args)):
        cand = three_row_candidates(*x, rho=RHO, feas_tol=1e-9)
        assert not bool(cand.found.any()) and all(bool(torch.isfinite(t).all()) for t in cand[:3])
    A3 = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]], dtype=torch.float64)  # every row holds with margin
    args3 = (A3, torch.tensor([[-5.0, -5.0, -5.0]], dtype=torch.float64), *args[2:])
    cand = three_row_candidates(*args3, rho=RHO, feas_tol=1e-9)
    assert not bool(cand.found.any()) and torch.equal(cand.mean, args3[2])


def test_three_row_lead_triple_first_finds_what_all_systems_at_once_find():
    """Compact mode on a large batch runs the systems of the lead triple (the three most pressing rows) first and
    those of the other triples only on the instances it leaves; a small batch runs all at once. Both certify the
    same instances at the same points, on programs of which the lead triple serves most, the others some."""
    from torch_mppi_cbf.solver import native_three_rows as n3

    pool = model_pool("double-integrator", 20, fields=2, envs=8, steps=4)
    solver = NativeSafeDistribution(2, pool.A.shape[1], form="gaussian", slack_penalty=RHO)
    sub = pool.select((solver.stage_of(*pool.args) >= THREE - 1).nonzero().squeeze(-1)[:400])
    runs = {}
    for lead_first in (0, 10**9):
        n3.LEAD_FIRST, saved = lead_first, n3.LEAD_FIRST
        try:
            with torch.no_grad():
                runs[lead_first] = n3._solve(*sub.args, rho=RHO, feas_tol=1e-9, rows=4, iters=12, first=6)
        finally:
            n3.LEAD_FIRST = saved
    (found, mean, scale, chosen), joint = runs[0], runs[10**9]
    assert torch.equal(found, joint[0]) and int(found.sum()) >= 100
    assert torch.allclose(mean[found], joint[1][found], atol=1e-8) and torch.allclose(scale[found], joint[2][found], atol=1e-8)
    top = pressing_order(*sub.args)[:, :3].sort(-1).values
    on_lead = (chosen[1][found].sort(-1).values == top[found]).all(-1)
    assert int(found.sum()) // 2 < int(on_lead.sum()) < int(found.sum())


def test_three_row_compact_mode_finds_what_the_fixed_budget_finds():
    """Compact mode (the admissible patterns only, the instances certified after ``first`` steps stopping, the
    certificate on the converged systems) certifies the same instances as every system on the whole budget, at
    the same points; and every pattern it drops is one no certified system of the fixed run has."""
    from torch_mppi_cbf.solver.native_three_rows import _admissible

    pool = model_pool("double-integrator", 20, fields=1, envs=8, steps=4)
    solver = NativeSafeDistribution(2, pool.A.shape[1], form="gaussian", slack_penalty=RHO)
    sub = pool.select((solver.stage_of(*pool.args) >= THREE - 1).nonzero().squeeze(-1))
    fixed = three_row_candidates(*sub.args, rho=RHO, feas_tol=1e-9)
    compact = three_row_candidates(*sub.args, rho=RHO, feas_tol=1e-9, first=6)
    assert int(fixed.found.sum()) >= 20
    assert torch.equal(fixed.found, compact.found)
    f = fixed.found
    assert torch.allclose(compact.mean[f], fixed.mean[f], atol=1e-8) and torch.allclose(compact.scale[f], fixed.scale[f], atol=1e-8)
    # the admissibility test against the multipliers of certified points: sigma = A_S^T lambda with lambda > 0
    g = torch.Generator().manual_seed(0)
    a = torch.randn(4000, 3, 2, generator=g, dtype=torch.float64)
    lam = torch.rand(4000, 3, generator=g, dtype=torch.float64) + 0.01
    sigma = (lam.unsqueeze(-1) * a).sum(1)  # in the cone of the rows
    assert bool(_admissible(a, sigma / sigma.abs().amax(-1, keepdim=True)).all())  # one coordinate at |1|, any other
    # one coordinate moving, the other staying: (A_S^T lambda)_0 = sign(v) is met by lambda / |v|
    one = torch.stack([sigma[:, 0].sign(), torch.zeros(4000, dtype=torch.float64)], -1)
    assert bool(_admissible(a, one).all())
    assert bool(_admissible(a, torch.stack([torch.zeros(4000, dtype=torch.float64), sigma[:, 1].sign()], -1)).all())
    assert not bool(_admissible(a.abs(), -one.abs()).any())  # every row pushes the coordinate up: down is not met
    both = sigma.sign()
    inside = _admissible(a, both)
    # a sign pattern outside the cone: no positive combination equals it (checked by a least-squares solve)
    out = ~inside
    A2 = a[out].mT  # (n, 2, 3)
    sol = torch.linalg.lstsq(A2, both[out].unsqueeze(-1)).solution.squeeze(-1)
    null = torch.linalg.svd(A2).Vh[:, -1]  # the one-dimensional null space: every solution is sol + t null
    # lambda(t) = sol + t null > 0 for some t iff the interval of t is not empty
    inf = torch.full_like(sol, torch.inf)
    lo = torch.where(null > 0, -sol / null, torch.where(null < 0, -inf, torch.where(sol > 0, -inf, inf))).amax(-1)
    hi = torch.where(null < 0, -sol / null, torch.where(null > 0, inf, torch.where(sol > 0, inf, -inf))).amin(-1)
    assert bool((lo >= hi - 1e-9).all())
    assert int(inside.sum()) > 0 and int(out.sum()) > 0


def test_newton_line_search_gives_the_same_points_with_the_jacobian_at_every_trial_or_at_the_best(monkeypatch):
    """Newton's line search evaluates the Jacobian at every trial step length (small batches: fewer operations)
    or at the chosen one only (large batches: less arithmetic), by ``JACOBIAN_AT_BEST``; the iterates, so the
    points, are the same either way (the three-row and the two-row stages, which share the rule)."""
    from torch_mppi_cbf.solver import native_three_rows, native_two_rows

    from instance_suite import random_instances

    later = NativeSafeDistribution.stage_index("two rows")
    subs = []
    for pool in (model_pool("double-integrator", 20, fields=1, envs=8, steps=4), random_instances(400, 5, 2, seed=3, violated=(1, 3))):
        solver = NativeSafeDistribution(2, pool.A.shape[1], form="gaussian", slack_penalty=RHO)
        subs.append((solver, pool.select((solver.stage_of(*pool.args) >= later).nonzero().squeeze(-1)[:40])))
    out = {}
    for threshold in (0, 10**9):
        monkeypatch.setattr(native_two_rows, "JACOBIAN_AT_BEST", threshold)
        monkeypatch.setattr(native_three_rows, "JACOBIAN_AT_BEST", threshold)
        with torch.no_grad():
            out[threshold] = [solver.run_stage(name, *sub.args) for solver, sub in subs
                              for name in ("two rows", "three rows", "two rows, more")]  # fmt: skip
    served = [int(a.served.sum()) for a in out[0]]
    assert served[1] > 0 and served[3] > 0, served  # three rows on the limit programs, two rows on random ones
    for a, b in zip(out[0], out[10**9]):
        assert torch.equal(a.served, b.served)
        assert torch.equal(a.mean, b.mean) and torch.equal(a.scale, b.scale) and torch.equal(a.slack, b.slack)
