"""The native solver on the problems the MPPI-CBF controller solves in cluttered fields.

The mixes (``tools/instance_suite.py: controller_mix``, cached in ``tools/data/``) are stratified so that
at least 30% of the instances have two or more active rows and at least 5% are infeasible. References:
the cvxpylayers backend on a seeded subset of each mix (it takes milliseconds per instance: 200
instances at J = 3, 60 at J = 20) and the per-instance cvxpy solve (``tests/reference.py``) on a few
instances of each kind. The composition of a whole mix is counted on the native solution, which the
subset ties to the reference (same kinds, same solution to 1e-5). Also here: the ``bounded`` fallback
against ``compact``, screening, and gradients of the closed-form stages.

``torch.compile`` checks take minutes on a small CPU: they run only with ``TORCH_MPPI_CBF_COMPILE=1``
(``scripts/bench_solver.py --compile`` measures them).
"""

from __future__ import annotations

import collections
import os
from pathlib import Path
import warnings

import pytest
import torch

from instance_suite import Batch, active_rows, classify, controller_mix, mix_path, random_instances, spread
from reference import reference_solve
from helpers import close_per_instance, cvxpylayers_solution, run_script

from torch_mppi_cbf.solver.cvxpylayers_backend import CvxpyLayersSafeDistribution
from torch_mppi_cbf.solver.native import NativeSafeDistribution, screen_rows

RHO = 1e4
F64 = torch.float64
# instances of each mix compared with the cvxpylayers backend
SUBSET = {3: 200, 20: 60}
MIXES = [(3, "gaussian"), (3, "paper"), (20, "gaussian"), (20, "paper")]


@pytest.fixture(scope="module", params=MIXES, ids=[f"J{J}-{f}" for J, f in MIXES])
def mix(request):
    """A cached mix, the native solution, and the cvxpylayers solution of a seeded subset (the per-instance
    reference on the instances where SCS does not converge: ``cvxpylayers_solution``)."""
    J, form = request.param
    if not mix_path(J, form).exists():
        pytest.fail(f"missing {mix_path(J, form)}: run python tools/instance_suite.py --write-mix")
    batch = controller_mix(J, form)
    with torch.no_grad():
        nat = NativeSafeDistribution(2, J, form=form, slack_penalty=RHO)(*batch.args)
    idx = torch.randperm(len(batch), generator=torch.Generator().manual_seed(J))[: SUBSET[J]]
    sub = batch.select(idx)
    ref = cvxpylayers_solution(sub, form, rho=RHO)[:3]
    return J, form, batch, nat, idx, sub, ref


def test_mix_composition(mix):
    """What the mix claims: >= 30% with two or more active rows and >= 5% infeasible (counted on the native
    solution of every instance), and on the subset the cvxpylayers solution gives the same kinds and
    the same shares to within sampling error."""
    J, form, batch, nat, idx, sub, ref = mix
    two = active_rows(batch, *nat[:3], form) >= 2
    kinds, clear = classify(batch, *nat[:3], form)
    n = collections.Counter(kinds)
    assert float(two.double().mean()) >= 0.30, (float(two.double().mean()), dict(n))
    assert n["infeasible"] >= 0.05 * len(batch), dict(n)
    rkinds, rclear = classify(sub, *ref[:3], form)
    both = (rclear & clear[idx]).tolist()
    assert sum(both) >= 0.9 * len(idx)
    assert [k for k, b in zip(rkinds, both) if b] == [kinds[i] for i, b in zip(idx.tolist(), both) if b]
    rtwo = active_rows(sub, *ref[:3], form) >= 2
    assert float(rtwo.double().mean()) >= 0.30 - 3 * (0.25 / len(idx)) ** 0.5  # three standard errors
    assert sum(k == "infeasible" for k in rkinds) >= 0.05 * len(idx)


def test_mix_matches_cvxpylayers(mix):
    """Mean, scale and slack agree with the cvxpylayers backend to 1e-5 on every instance of the subset
    (infeasible instances included), and every native instance is converged."""
    J, form, batch, nat, idx, sub, ref = mix
    assert bool(nat[3].all())
    rm, rP, rs = ref
    nm, nP, ns = (t[idx] for t in nat[:3])
    ok = close_per_instance(nm, rm, 1e-5) & close_per_instance(nP, rP, 1e-5) & close_per_instance(ns, rs, 1e-5)
    bad = (~ok).nonzero().squeeze(-1).tolist()
    assert not bad, f"J={J} {form}: disagree on subset instances {bad[:10]}"
    compared = collections.Counter(classify(sub, rm, rP, rs, form)[0])
    assert compared["infeasible"] >= 5 and compared["single"] >= 10, dict(compared)


def test_mix_against_per_instance_cvxpy(mix):
    """Two instances of each kind with two or more active rows (and one with one row) equal the
    per-instance cvxpy solve to 1e-6."""
    J, form, batch, nat, idx, sub, ref = mix
    kinds, clear = classify(batch, *nat[:3], form)
    checked = collections.Counter()
    for i, (k, c) in enumerate(zip(kinds, clear.tolist())):
        if not c or checked[k] >= (1 if k in ("single", "inactive") else 2):
            continue
        r = reference_solve(*(t[i].numpy() for t in batch.args[:4]), float(batch.c[i]), form)
        if k in ("multi", "infeasible"):
            assert int((r["dual"] > 1e-6).sum()) >= 2
        for x, key in zip(nat[:3], ("mean", "scale", "slack")):
            torch.testing.assert_close(x[i], torch.as_tensor(r[key]), rtol=1e-6, atol=1e-6)
        checked[k] += 1
    assert checked["infeasible"] == 2 and checked["single"] == 1, dict(checked)


def test_mix_ends_in_the_closed_forms(mix):
    """Where the mixes' instances end: none needs the interior point, in either form. The parallel-row stage
    certifies them, with further passes (twice the rows each, those the last point violated first) for the
    J = 20 ones its first pass leaves (in the paper form most of them), so the benchmark's native time is
    that of the closed forms."""
    J, form, batch, nat, idx, sub, ref = mix
    stage = NativeSafeDistribution(2, J, form=form, slack_penalty=RHO).stage_of(*batch.args)
    assert int((stage >= 2).sum()) == 0, collections.Counter(stage.tolist())
    if form == "paper" and J == 20:
        assert float((stage == 1).double().mean()) >= 0.5  # the further passes do serve this mix
        return
    assert float((stage == 0).double().mean()) >= 0.98


def test_mix_float32(mix):
    """float32 in, float32 out, within 1e-3 relative of float64 (the selection of the parallel-row stage runs in
    float64 whatever the input dtype)."""
    J, form, batch, nat, *_ = mix
    with torch.no_grad():
        m32, P32, s32, c32 = NativeSafeDistribution(2, J, form=form, slack_penalty=RHO)(*batch.to(torch.float32).args)
    assert m32.dtype == torch.float32 and bool(c32.all())
    ok = close_per_instance(m32.double(), nat[0], 1e-3) & close_per_instance(P32.double(), nat[1], 1e-3) & close_per_instance(s32.double(), nat[2], 1e-3)
    assert bool(ok.all()), (~ok).nonzero().squeeze(-1).tolist()[:10]


def _needs_ipm(form: str) -> Batch:
    """Random rows with two to four violated: most instances need the interior point."""
    return random_instances(60, 4, 3, seed=71, violated=(2, 4), contradict=0.2, zero_rows=0.1, form=form)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_bounded_matches_compact(form):
    """``fallback="bounded"``: with the capacity above the instances the closed forms leave, the same
    solution as ``"compact"`` (1e-9); with a capacity of 5, the first 5 such instances (in batch order)
    are served and converged, the others are not converged (status INACCURATE), finite and feasible
    (the better closed-form point made feasible by slack); with a capacity of 0, all of them."""
    batch = _needs_ipm(form)
    compact = NativeSafeDistribution(3, 4, form=form)
    # the instances the closed forms leave: the bounded buffer serves them with the scale-only stage and the
    # interior point
    need = compact.stage_of(*batch.args) >= compact.stage_index("scale only")
    assert int(need.sum()) >= 20
    out_c = compact(*batch.args)
    out_b = NativeSafeDistribution(3, 4, form=form, fallback="bounded", capacity=64)(*batch.args)
    for x, y in zip(out_c[:3], out_b[:3]):
        torch.testing.assert_close(x, y, rtol=1e-9, atol=1e-9)
    assert bool(out_b[3].all())
    mean, scale, slack, conv = NativeSafeDistribution(3, 4, form=form, fallback="bounded", capacity=5)(*batch.args)
    served = need.nonzero().squeeze(-1)[:5]
    left = need.nonzero().squeeze(-1)[5:]
    assert bool(conv[served].all()) and not bool(conv[left].any()) and bool(conv[~need].all())
    for x, y in zip((mean, scale, slack), out_c[:3]):
        torch.testing.assert_close(x[~need], y[~need], rtol=0, atol=0)
        torch.testing.assert_close(x[served], y[served], rtol=1e-9, atol=1e-9)
    assert all(bool(torch.isfinite(t).all()) for t in (mean, scale, slack))
    resid = (batch.A @ mean[..., None]).squeeze(-1) - batch.b + slack - spread(batch.A, scale, batch.c, form)
    assert bool((resid[left] >= -1e-9 * (1 + batch.b[left].abs())).all())
    # capacity 0: no interior point at all; the instances the closed forms certify are untouched, the others
    # are not converged, finite and feasible
    mean, scale, slack, conv = NativeSafeDistribution(3, 4, form=form, fallback="bounded", capacity=0)(*batch.args)
    assert not bool(conv[need].any()) and bool(conv[~need].all())
    for x, y in zip((mean, scale, slack), out_c[:3]):
        torch.testing.assert_close(x[~need], y[~need], rtol=0, atol=0)
    assert all(bool(torch.isfinite(t).all()) for t in (mean, scale, slack))
    resid = (batch.A @ mean[..., None]).squeeze(-1) - batch.b + slack - spread(batch.A, scale, batch.c, form)
    assert bool((resid[need] >= -1e-9 * (1 + batch.b[need].abs())).all())


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_screening_never_changes_the_solution(form):
    """Rows screened out before the interior point (``screen_rows``: the margin at ``(mu0, P0)`` exceeds what
    any point cheaper than a feasible one can lose) leave the solution unchanged (1e-9 against the same
    solver without screening), and screening does drop rows here."""
    # (200 instances: about half of them reach the interior point, the scale-only stage certifies a third)
    batch = random_instances(200, 8, 3, seed=81, violated=(2, 3), form=form)
    on = NativeSafeDistribution(3, 8, form=form, screen=True)
    off = NativeSafeDistribution(3, 8, form=form, screen=False)
    need = on.stage_of(*batch.args) == on.stage_index("interior point")
    assert int(need.sum()) >= 20
    sub = batch.select(need.nonzero().squeeze(-1))
    for x, y in zip(on(*sub.args), off(*sub.args)):
        torch.testing.assert_close(x, y, rtol=1e-9, atol=1e-9)
    # the bound used by the solver (the single-row point made feasible) screens rows out here
    bound = torch.full((len(sub),), 0.0, dtype=F64)
    nat = off(*sub.args)
    cost = (nat[0] - sub.mu0).abs().sum(-1) + (nat[1] - sub.P0).flatten(1).norm(dim=-1) + RHO * nat[2].sum(-1)
    bound = cost * (1 + 1e-9)  # the optimum itself is a feasible point
    scr = screen_rows(*sub.args, bound, form=form)
    assert int(scr.sum()) >= 10  # about 1.5 % of the rows of these instances
    # and no screened row is active at the optimum
    resid = (sub.A @ nat[0][..., None]).squeeze(-1) - sub.b + nat[2] - spread(sub.A, nat[1], sub.c, form)
    assert bool((resid[scr] > 0).all())


def test_interior_point_screens_with_the_least_cost_of_the_stages_points(monkeypatch):
    """Compact mode's screening bound (``Prior.bound``) is, per instance, the least cost of the feasible points
    the earlier stages gave it (each with the least slack that makes it feasible): an upper bound on the optimum
    (the screening is then exact: ``screen_rows``). On the double integrator's high-order and limit programs that
    reach the interior point (24 rows), the Newton stages' points bound tightly enough that it drops rows there
    (the first stages' points need large slack, whose cost screens none out); the solution is the one without
    screening (these optima are flat: the same objective to 1e-9, the points to 1e-5) and cvxpylayers'."""
    from instance_suite import model_pool

    from torch_mppi_cbf.solver import native_interior_point as nip

    pool = model_pool("double-integrator", 20, fields=1, envs=8, steps=4)
    J = pool.A.shape[1]
    on = NativeSafeDistribution(2, J, form="gaussian", slack_penalty=RHO)
    off = NativeSafeDistribution(2, J, form="gaussian", slack_penalty=RHO, screen=False)
    need = on.stage_of(*pool.args) == on.stage_index("interior point")
    assert int(need.sum()) >= 10
    sub = pool.select(need.nonzero().squeeze(-1))
    seen = {}
    solve, interior_point = nip.InteriorPoint.solve, nip.interior_point

    def spy_solve(self, solver, data, prior, *, fixed):
        seen["bound"] = prior.bound
        return solve(self, solver, data, prior, fixed=fixed)

    def spy_ip(*args, rows=None, **kw):
        seen["rows"] = rows
        return interior_point(*args, rows=rows, **kw)

    monkeypatch.setattr(nip.InteriorPoint, "solve", spy_solve)
    monkeypatch.setattr(nip, "interior_point", spy_ip)
    with torch.no_grad():
        screened = on(*sub.args)
        rows, bound = seen["rows"], seen["bound"]
        full = off(*sub.args)
    assert bool(screened[3].all()) and bool(full[3].all())
    assert rows is not None and rows.shape == (len(sub), rows.shape[1]) and rows.shape[1] < J // 2, None if rows is None else rows.shape
    cost = [(p[0] - sub.mu0).abs().sum(-1) + (p[1] - sub.P0).flatten(1).norm(dim=-1) + RHO * p[2].sum(-1) for p in (screened, full)]
    assert bool((bound >= cost[1] * (1 - 1e-12)).all()) and bool(torch.isfinite(bound).all())  # an upper bound
    torch.testing.assert_close(cost[0], cost[1], rtol=1e-9, atol=1e-9)
    for x, y in zip(screened[:3], full[:3]):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5)
    ref = cvxpylayers_solution(sub.select(torch.arange(4)), "gaussian", rho=RHO)
    for x, y in zip(screened[:3], ref[:3]):
        torch.testing.assert_close(x[:4], y, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_mix_gradients_match_cvxpylayers(form):
    """Vector-Jacobian products w.r.t. A, b, mu0, P0, c on J = 3 mix instances of each kind agree with
    diffcp's to 1e-4 relative, with A requiring grad (the controllers' case: two-row structures then go
    to the interior point and its implicit derivative) and without (the parallel-row derivative, w.r.t. b,
    mu0, P0, c)."""
    batch = controller_mix(3, form)
    with torch.no_grad():
        mean, scale, slack, _ = NativeSafeDistribution(2, 3, form=form)(*batch.args)
    kinds, clear = classify(batch, mean, scale, slack, form, clear=1e-3)
    resid = (batch.A @ mean[..., None]).squeeze(-1) - batch.b + slack - spread(batch.A, scale, batch.c, form)
    vertex = (((batch.A @ scale).norm(dim=-1) < 1e-6) & (resid < 1e-6)).any(-1)  # gaussian cone vertex: not differentiable
    # diffcp differentiates SCS's point, so only instances SCS converges on are compared (which ones it stops
    # short on depends on how its iterations round on the machine): the first four of each kind it converges on
    cvx = CvxpyLayersSafeDistribution(2, 3, form=form, norm="fro", slack_penalty=RHO)
    pick = []
    for kind in ("single", "multi", "infeasible"):
        cand = [i for i, (k, c, v) in enumerate(zip(kinds, clear.tolist(), vertex.tolist())) if k == kind and c and not v][:12]
        if cand:
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                conv = cvx(*(t[cand] for t in batch.args))[3]
            pick += [i for i, ok in zip(cand, conv.tolist()) if ok][:4]
    idx = torch.tensor(pick)
    sub = batch.select(idx)
    B = len(idx)
    g = torch.Generator().manual_seed(3)
    W = [torch.randn(B, *s, generator=g, dtype=F64) for s in ((2,), (2, 2), (3,))]
    for a_grad in (True, False):
        grads = []
        for solver in (NativeSafeDistribution(2, 3, form=form), cvx):
            inp = [t.clone().requires_grad_(True) for t in sub.args]
            inp[0].requires_grad_(a_grad)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                out = solver(*inp)
            assert bool(out[3].all())  # the same SCS solves as the selection's
            loss = sum((o * w).sum() for o, w in zip(out[:3], W))
            grads.append(torch.autograd.grad(loss, inp[0 if a_grad else 1 :]))
        for gn, gc in zip(*grads):
            d = (gn - gc).reshape(B, -1).abs().amax(-1)
            scale_ = gc.reshape(B, -1).abs().amax(-1) + 1.0
            assert bool((d <= 1e-4 * scale_).all()), (form, a_grad, (d / scale_).tolist())
    # every kind in the paper's form; in the gaussian form the mix's multi-row and infeasible instances sit
    # at the cone's vertex (the scale collapses along the rows: not differentiable), singles only
    assert len(pick) >= (12 if form == "paper" else 4), [kinds[i] for i in pick]


@pytest.mark.skipif(os.environ.get("TORCH_MPPI_CBF_COMPILE") != "1", reason="minutes on a small CPU; set TORCH_MPPI_CBF_COMPILE=1")
@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_bounded_mode_compiles_without_graph_breaks(form):
    """``torch.compile(fullgraph=True)`` takes ``fallback="bounded"`` whole (no graph break, hence no host
    synchronisation) and gives the eager result: on the J = 3 mix (closed forms only) and on random rows
    that fill the interior point's buffer."""
    import torch._dynamo

    for m, J, args in ((2, 3, controller_mix(3, form).args), (3, 4, _needs_ipm(form).args)):
        solver = NativeSafeDistribution(m, J, form=form, fallback="bounded", capacity=16)
        torch._dynamo.reset()
        explain = torch._dynamo.explain(solver)(*args)
        assert explain.graph_break_count == 0, explain.break_reasons
        out = torch.compile(solver, fullgraph=True)(*args)
        for x, y in zip(out, solver(*args)):
            torch.testing.assert_close(x, y, rtol=1e-9, atol=1e-9)


def test_bench_solver_mix_smoke(capsys):
    """``scripts/bench_solver.py --suite mix`` in its smallest mode prints a row per (dtype, J) with stage shares."""
    import re

    main = run_script("bench_solver.py")["main"]
    main(["--suite", "mix", "--sizes", "16", "--Js", "3", "--max-cvx-batch", "16", "--no-write", "--threads", "1", "--quick"])
    out = capsys.readouterr().out
    rows = re.findall(r"^\| (float32|float64) \| 3 \| 16 \| ([\d.]+) \| ([\d.]+) \| (\d+)x \| ([\d.]+)% \| ([\d.]+)% \| ([\d.]+)% \| ([\d.]+)% \|", out, flags=re.M)
    assert {r[0] for r in rows} == {"float32", "float64"}
    for r in rows:
        assert abs(sum(float(v) for v in r[4:]) - 100.0) < 0.5
    assert "with two or more active rows" in out


def test_interior_point_stall_exit_keeps_the_solution(monkeypatch):
    """The interior point's early exit for converged instances whose merit has stalled (less than halved since
    the last check) returns the same points and flags as the full iteration budget (1e-9). The instances
    (``tests/data/ipm_stall.pt``: four gaussian programs of the double integrator with limit rows on ``narrow``,
    ``m = 2``, ``J = 7``) are ones that never reach the strict tolerances: without the stall exit they run to
    the iteration limit, with it they stop earlier (counted)."""
    import torch_mppi_cbf.solver.native_interior_point as ipm

    data = torch.load(Path(__file__).resolve().parent / "data" / "ipm_stall.pt")
    args = tuple(data[k] for k in ("A", "b", "mu0", "P0", "c"))
    solver = NativeSafeDistribution(2, 7, form="gaussian", slack_penalty=RHO)
    iterations = []
    scaling = ipm.Cones.nt_scaling

    def counted(self, *a):
        iterations[-1] += 1
        return scaling(self, *a)

    monkeypatch.setattr(ipm.Cones, "nt_scaling", counted)
    out = []
    for check in (4, 0):  # early exit, then the full budget
        iterations.append(0)
        with torch.no_grad():
            out.append(solver.run_stage("interior point", *args, fixed=check == 0))
    assert iterations[1] == 40 and iterations[0] < 40, iterations
    for x, y in zip(out[0][:3], out[1][:3]):
        torch.testing.assert_close(x, y, rtol=1e-9, atol=1e-9)
    assert bool((out[0][3] == out[1][3]).all()) and bool(out[1][3].all())
