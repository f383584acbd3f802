"""The native solver's axis-aligned stage (``solver/native_axis_aligned.py``): action limits on both channels.

References: the per-instance cvxpy solve (``tests/reference.py``), the cvxpylayers backend, the interior
point of the same solver, central finite differences. Each case is checked to be what it claims: the
instances end in the axis stage (``stage_of``), have two active rows on different axes or need slack.
"""

from __future__ import annotations

import collections

import pytest
import torch
from helpers import cvxpylayers_solution
from instance_suite import Batch, axis_instances, classify, spread
from reference import reference_solve

from torch_mppi_cbf.solver.native import NativeSafeDistribution
from torch_mppi_cbf.solver.native_axis_aligned import axis_candidates

RHO = 1e4
AXIS = NativeSafeDistribution.stage_index("axis-aligned")
IPM = NativeSafeDistribution.stage_index("interior point")


def _axis_batch(**kw) -> tuple[Batch, NativeSafeDistribution, torch.Tensor]:
    """An axis-instance batch (two axis rows violated, one off-axis row) and the instances the axis stage ends."""
    batch = axis_instances(kw.pop("B", 160), 4, extra=1, seed=kw.pop("seed", 5), **kw)
    solver = NativeSafeDistribution(2, 5, form="gaussian", slack_penalty=kw.get("rho", RHO))
    stage = solver.stage_of(*batch.args)
    return batch, solver, stage


def _cvxpylayers(batch: Batch, rho: float = RHO):
    """The cvxpylayers backend's solution, the per-instance reference where SCS does not converge."""
    return cvxpylayers_solution(batch, "gaussian", rho=rho)


def test_axis_stage_ends_two_saturated_channels_and_matches_cvxpy():
    """Most instances (two violated rows on different axes, some contradicting pairs) end in the axis stage or,
    without derivatives, in the first stage's separable case (:mod:`~torch_mppi_cbf.solver.native_separable`:
    ``c >= 1``, no slack), not in the interior point; there the solution equals the cvxpylayers backend's (1e-6)
    and, on a few multi-row and infeasible instances, the per-instance cvxpy solve (1e-6)."""
    batch, solver, stage = _axis_batch()
    counts = collections.Counter(stage.tolist())
    closed = (stage == AXIS) | (stage == 0)
    assert int(closed.sum()) >= 0.5 * len(batch) and counts[AXIS] >= 0.2 * len(batch), counts
    idx = closed.nonzero().squeeze(-1)
    sub = batch.select(idx)
    with torch.no_grad():
        nat = solver(*sub.args)
    assert bool(nat[3].all())
    kinds, clear = classify(sub, *nat[:3], "gaussian")
    resid = (sub.A @ nat[0][..., None]).squeeze(-1) - sub.b + nat[2] - spread(sub.A, nat[1], sub.c, "gaussian")
    act = resid <= 1e-7 * (1.0 + sub.b.abs())
    # two active rows on different axes (rows 0 and 1, not parallel): what neither earlier stage covers
    crossed = act[:, 0] & act[:, 1] & clear
    assert int(crossed.sum()) >= 10 and collections.Counter(kinds)["infeasible"] >= 5, collections.Counter(kinds)
    ref = _cvxpylayers(sub)
    for x, y in zip(nat[:3], ref[:3]):
        torch.testing.assert_close(x[clear], y[clear], rtol=1e-6, atol=1e-6)
    checked = collections.Counter()
    for i, k in enumerate(kinds):
        if not bool(clear[i]) or k not in ("multi", "infeasible") or checked[k] >= 2:
            continue
        r = reference_solve(*(t[i].numpy() for t in sub.args[:4]), float(sub.c[i]), "gaussian")
        assert int((r["dual"] > 1e-6).sum()) >= 2
        for x, key in zip(nat[:3], ("mean", "scale", "slack")):
            torch.testing.assert_close(x[i], torch.as_tensor(r[key]), rtol=1e-6, atol=1e-6)
        checked[k] += 1
    assert checked == {"multi": 2, "infeasible": 2}, dict(checked)


@pytest.mark.parametrize("rho,c_range", [(0.7, (0.5, 3.5)), (RHO, (0.2, 0.9))])
def test_axis_stage_when_slack_is_cheap_or_c_below_one(rho, c_range):
    """The branches of the reduced program: slack cheaper than the mean (``rho |k_j| < 1`` for ``|k_j| < 1/rho``),
    and ``c < 1``, where shrinking the scale does not beat moving the mean and an axis's optimum lies
    inside a piece (the stationary candidates). Against the cvxpylayers backend, 1e-6."""
    batch = axis_instances(120, 4, extra=1, seed=9, c_range=c_range)
    solver = NativeSafeDistribution(2, 5, form="gaussian", slack_penalty=rho)
    stage = solver.stage_of(*batch.args)
    idx = (stage == AXIS).nonzero().squeeze(-1)
    assert idx.numel() >= 30, collections.Counter(stage.tolist())
    sub = batch.select(idx)
    with torch.no_grad():
        nat = solver(*sub.args)
    _, clear = classify(sub, *nat[:3], "gaussian")
    ref = _cvxpylayers(sub, rho)
    for x, y in zip(nat[:3], ref[:3]):
        torch.testing.assert_close(x[clear], y[clear], rtol=1e-6, atol=1e-6)
    if rho < 1:  # slack used on feasible rows: the mean is dearer
        assert int((nat[2] > 1e-6).any(-1).sum()) >= 10
    else:  # both scale rows shrunk only partly somewhere: an interior candidate
        f = (nat[1] - sub.P0).norm(dim=-1) / sub.P0.norm(dim=-1)  # (B, 2) share of each row removed
        assert int(((f > 1e-3) & (f < 1 - 1e-3)).all(-1).sum()) >= 5


def test_axis_stage_derivatives_against_finite_differences_and_the_interior_point():
    """Gradients of the axis stage's solution in ``b, mu0, P0, c`` against central finite differences
    (gradcheck, float64) and against the interior point's implicit derivative on the same instances."""
    batch, solver, stage = _axis_batch(B=60, seed=3)
    # the instances the axis stage serves with derivatives wanted (without, the separable ones end in the first stage)
    idx = ((stage == AXIS) | (stage == 0)).nonzero().squeeze(-1)[:6]
    A, b, mu0, P0, c = batch.select(idx).args
    kinds, clear = classify(batch.select(idx), *solver(A, b, mu0, P0, c)[:3], "gaussian")
    assert bool(clear.all()) and set(kinds) & {"multi", "infeasible"}
    weights = [torch.randn(s, generator=torch.Generator().manual_seed(1), dtype=torch.float64) for s in ((6, 2), (6, 2, 2), (6, 5))]

    def loss(fn, *args):
        out = fn(A, *args)
        return sum((w * o).sum() for w, o in zip(weights, out[:3]))

    inputs = tuple(t.clone().requires_grad_(True) for t in (b, mu0, P0, c))
    assert torch.autograd.gradcheck(lambda *a: loss(solver, *a), inputs, eps=1e-7, atol=1e-5, rtol=1e-4)
    g_axis = torch.autograd.grad(loss(solver, *inputs), inputs)
    ipm = lambda A_, *a: solver.run_stage("interior point", A_, *a)
    g_ipm = torch.autograd.grad(loss(ipm, *inputs), inputs)
    # where slack is needed, the axis rows of the scale collapse to zero: the apex of their cones, where the
    # interior point's implicit derivative is not the derivative (the finite differences above are the
    # reference there); the feasible instances are compared
    kinds_feasible = torch.tensor([k != "infeasible" for k in kinds])
    assert int(kinds_feasible.sum()) >= 2
    for x, y in zip(g_axis, g_ipm):
        torch.testing.assert_close(x[kinds_feasible], y[kinds_feasible], rtol=1e-5, atol=1e-5)


def test_axis_stage_in_the_fixed_modes_float32_and_with_a_differentiable_A():
    """``fallback="bounded"`` with ``capacity=0`` (no interior point: the compiled controllers' mode) certifies
    the axis instances with the same solution as ``"compact"``; float32 input gives float32 within 1e-3; with
    ``A`` requiring grad (``a_grad="exact"``) the stage is skipped (the interior point serves them: its
    derivative covers changes of ``A`` off the axes) and the solution is unchanged."""
    batch, solver, stage = _axis_batch(B=60, seed=4)
    idx = (stage == AXIS).nonzero().squeeze(-1)
    sub = batch.select(idx)
    with torch.no_grad():
        ref = solver(*sub.args)
        out = NativeSafeDistribution(2, 5, form="gaussian", fallback="bounded", capacity=0)(*sub.args)
        o32 = solver(*sub.to(torch.float32).args)
    assert bool(out[3].all())
    for x, y, z in zip(out[:3], ref[:3], o32[:3]):
        torch.testing.assert_close(x, y, rtol=1e-9, atol=1e-9)
        assert z.dtype == torch.float32
        torch.testing.assert_close(z.double(), y, rtol=1e-3, atol=1e-3)
    A = sub.A.clone().requires_grad_(True)
    assert not solver.STAGES[AXIS].applies(solver, grad_A=A.requires_grad, track=True)
    got = solver(A, *sub.args[1:])
    for x, y in zip(got[:3], ref[:3]):
        torch.testing.assert_close(x.detach(), y, rtol=1e-6, atol=1e-6)


def test_axis_candidates_certificate_and_validation():
    """``found`` is False where an off-axis row that the reduced program dropped is violated by its point (that
    point is then feasible through slack), and the function refuses ``m != 2``."""
    batch = axis_instances(40, 3, seed=2)
    A, b, mu0, P0, c = batch.args
    cand = axis_candidates(A, b, mu0, P0, c, rho=RHO, feas_tol=1e-9, par_tol=1e-12)
    # an off-axis row through the candidate's mean, tightened so that the candidate violates it
    a_new = torch.tensor([1.0, 1.0], dtype=torch.float64).expand(40, 1, 2)
    b_new = (a_new @ cand.mean[..., None]).squeeze(-1) + 0.5
    A2, b2 = torch.cat([A, a_new], 1), torch.cat([b, b_new], 1)
    cand2 = axis_candidates(A2, b2, mu0, P0, c, rho=RHO, feas_tol=1e-9, par_tol=1e-12)
    assert bool(cand.found.all()) and not bool(cand2.found.any())
    resid = (A2 @ cand2.mean[..., None]).squeeze(-1) - b2 + cand2.slack - spread(A2, cand2.scale, c, "gaussian")
    assert bool((resid >= -1e-9).all())
    with pytest.raises(ValueError, match="m = 2"):
        axis_candidates(torch.zeros(1, 1, 3), torch.zeros(1, 1), torch.zeros(1, 3), torch.eye(3)[None], torch.ones(1),
                        rho=RHO, feas_tol=1e-9, par_tol=1e-12)
