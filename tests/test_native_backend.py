"""The native safe-distribution solver against independent references.

References: the cvxpylayers backend (Clarabel through diffcp, its own cone formulation with the LMI of
eq. ``SDP for MPPI_CBF`` for the paper form), the per-instance cvxpy problem of ``tests/reference.py``,
hand-derived closed forms and finite differences (gradcheck).
"""

from __future__ import annotations

import collections
import math
import warnings

import pytest
import torch
from instance_suite import (
    KINDS,
    Batch,
    active_rows,
    classify,
    limit_instances,
    parallel_instances,
    random_instances,
    spread,
    suite,
    suite_reference,
    unicycle_instances,
)
from reference import reference_solve

from helpers import close_per_instance, cvxpylayers_solution

from torch_mppi_cbf import SafeDistributionLayer
from torch_mppi_cbf.solver.cvxpylayers_backend import CvxpyLayersSafeDistribution
from torch_mppi_cbf.solver.native import NativeSafeDistribution, feasible_completion
from torch_mppi_cbf.solver.native_single_row import single_row_candidates
from torch_mppi_cbf.solver.native_parallel_rows import parallel_rows_candidates

RHO = 1e4
F64 = torch.float64
# Minimum number of instances of each kind (classified from the cvxpylayers solution) per form.
MIN_KINDS = {"inactive": 300, "single": 700, "multi": 300, "infeasible": 100}


def _cvx(form: str, m: int, J: int) -> CvxpyLayersSafeDistribution:
    return CvxpyLayersSafeDistribution(m, J, form=form, norm="fro", slack_penalty=RHO)


@pytest.fixture(scope="module", params=["gaussian", "paper"])
def solved_suite(request):
    """The fixed suite solved by the cvxpylayers backend (the reference; cached with its instances, see
    ``instance_suite.suite_reference``) and the native one."""
    form = request.param
    out = []
    for batch, ref in zip(suite(form), suite_reference(form)):
        _, J, m = batch.A.shape
        nat = NativeSafeDistribution(m, J, form=form, slack_penalty=RHO)(*batch.args)
        out.append((batch, ref, nat))
    return form, out


def test_suite_agreement(solved_suite):
    """>= 2,000 instances of every kind agree with the cvxpylayers backend to 1e-5 (float64)."""
    form, batches = solved_suite
    counts = collections.Counter()
    compared = dropped = 0
    for batch, (rm, rP, rs, rc), (nm, nP, ns, nc) in batches:
        kinds, clear = classify(batch, rm, rP, rs, form)
        keep = clear & rc
        dropped += int((~keep).sum())
        counts.update(k for k, ok in zip(kinds, keep.tolist()) if ok)
        assert bool(nc.all()), f"native not converged on {int((~nc).sum())} instances ({batch.family})"
        ok = close_per_instance(nm, rm, 1e-5) & close_per_instance(nP, rP, 1e-5) & close_per_instance(ns, rs, 1e-5)
        bad = (keep & ~ok).nonzero().squeeze(-1).tolist()
        assert not bad, f"{form} {batch.family} {tuple(batch.A.shape)}: disagree on {bad[:10]}"
        compared += int(keep.sum())
    assert compared >= 2000, compared
    assert dropped <= 0.02 * (compared + dropped), dropped  # near active-set changes or reference not converged
    for kind in KINDS:
        assert counts[kind] >= MIN_KINDS[kind], (form, dict(counts))


def test_suite_feasible_and_no_worse(solved_suite):
    """Native solutions are primal feasible and their cost is no worse than the reference's."""
    form, batches = solved_suite
    for batch, (rm, rP, rs, rc), (nm, nP, ns, _) in batches:
        resid = (batch.A @ nm[..., None]).squeeze(-1) - batch.b + ns - spread(batch.A, nP, batch.c, form)
        assert bool((resid >= -1e-8 * (1 + batch.b.abs())).all())
        assert bool((ns >= -1e-9).all())

        def cost(mu, P, s):
            return (mu - batch.mu0).abs().sum(-1) + (P - batch.P0).flatten(1).norm(dim=-1) + RHO * s.sum(-1)

        cn, cr = cost(nm, nP, ns), cost(rm, rP, rs)
        assert bool((cn <= cr + 1e-7 * (1 + cr))[rc].all())


def _single_row(a, b, mu0, P0, c):
    t = lambda x: torch.as_tensor(x, dtype=F64)[None]  # noqa: E731
    return t(a)[:, None, :], t([b]), t(mu0), t(P0), t(c)


def test_closed_form_gaussian_hand_derived():
    """Single row, gaussian: scale shrinks along a (rate c||a||) before the mean moves (rate ||a||_inf)."""
    a, c, P0, mu0 = torch.tensor([2.0, 1.0], dtype=F64), 2.0, torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64)
    r0 = float(a.norm())  # ||P0^T a||
    solver = NativeSafeDistribution(2, 1, form="gaussian", slack_penalty=RHO)
    # deficit delta = b + c r0 (mu0 = 0) below the scale capacity c r0: only the scale changes,
    # D = -(delta / c) a a^T / (r0 ||a||^2) (here P0 = I so v = a)
    delta = 0.5 * c * r0
    mean, scale, slack, _ = solver(*_single_row(a, delta - c * r0, mu0, P0, c))
    expected_scale = P0 - (delta / c) / r0 * torch.outer(a, a) / a.square().sum()
    torch.testing.assert_close(scale[0], expected_scale, rtol=0, atol=1e-12)
    torch.testing.assert_close(mean[0], mu0, rtol=0, atol=1e-12)
    # deficit above capacity: the scale collapses along a (P^T a = 0), the rest moves mean_0 by rest / |a_0|
    delta = c * r0 + 3.0
    mean, scale, slack, _ = solver(*_single_row(a, delta - c * r0, mu0, P0, c))
    torch.testing.assert_close(scale[0].T @ a, torch.zeros(2, dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(mean[0], torch.tensor([3.0 / 2.0, 0.0], dtype=F64), rtol=0, atol=1e-12)
    assert float(slack.abs().max()) == 0.0


@pytest.mark.parametrize("form", ["gaussian", "paper"])
@pytest.mark.parametrize("c", [0.4, 1.0, 2.878])
def test_closed_form_vs_per_instance_cvxpy(form, c):
    """Single active row with every ordering of the rates (small c: the mean beats the scale)."""
    batch = random_instances(12, 1, 3, seed=7, violated=(1, 1), form=form)
    batch = Batch(batch.A, batch.b, batch.mu0, batch.P0, torch.full_like(batch.c, c), "random")
    # recompute b for this c so that the row is violated by a margin in (0, 2)
    r0 = (batch.A @ batch.P0).norm(dim=-1)
    gap = torch.linspace(0.05, 2.0, 12, dtype=F64)[:, None]
    b = (batch.A @ batch.mu0[..., None]).squeeze(-1) - c * (r0.square() if form == "paper" else r0) + gap
    mean, scale, slack, conv = NativeSafeDistribution(3, 1, form=form, slack_penalty=RHO)(batch.A, b, batch.mu0, batch.P0, batch.c)
    assert bool(conv.all())
    for i in range(12):
        ref = reference_solve(batch.A[i].numpy(), b[i].numpy(), batch.mu0[i].numpy(), batch.P0[i].numpy(), c, form)
        assert ref["dual"][0] > 1e-6  # the row is really active
        torch.testing.assert_close(mean[i], torch.as_tensor(ref["mean"]), rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(scale[i], torch.as_tensor(ref["scale"]), rtol=1e-6, atol=1e-6)


def _grad_batches(form: str) -> list[Batch]:
    """Instances away from non-smooth points: no zero rows, scale not collapsed onto a row."""
    out = []
    for batch in (
        unicycle_instances(20, 3, seed=31),
        random_instances(40, 3, 2, seed=32, violated=(2, 3), form=form),
        random_instances(40, 4, 3, seed=33, violated=(2, 4), form=form),
    ):
        out.append(batch)
    return out


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_gradients_match_cvxpylayers(form):
    """Vector-Jacobian products w.r.t. A, b, mu0, P0, c agree with diffcp's to 1e-4 relative."""
    g = torch.Generator().manual_seed(0)
    checked = collections.Counter()
    for batch in _grad_batches(form):
        B, J, m = batch.A.shape
        W = [torch.randn(B, *s, generator=g, dtype=F64) for s in ((m,), (m, m), (J,))]
        grads, outs = [], []
        for solver in (NativeSafeDistribution(m, J, form=form, slack_penalty=RHO), _cvx(form, m, J)):
            inp = [t.clone().requires_grad_(True) for t in batch.args]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                out = solver(*inp)
            loss = sum((o * w).sum() for o, w in zip(out[:3], W))
            grads.append(torch.autograd.grad(loss, inp))
            outs.append([o.detach() for o in out])
        rm, rP, rs, rc = outs[1]
        kinds, clear = classify(batch, rm, rP, rs, form, clear=1e-3)
        # exclude the gaussian cone vertex (an active row with P^T a = 0): not differentiable there
        resid = (batch.A @ rm[..., None]).squeeze(-1) - batch.b + rs - spread(batch.A, rP, batch.c, form)
        vertex = ((batch.A @ rP).norm(dim=-1) < 1e-6) & (resid < 1e-6)
        smooth = clear & rc & ~vertex.any(-1)
        for name, gn, gc in zip(("A", "b", "mu0", "P0", "c"), *grads):
            d = (gn - gc).reshape(B, -1).abs().amax(-1)
            scale_ = gc.reshape(B, -1).abs().amax(-1) + 1.0
            bad = (smooth & (d > 1e-4 * scale_)).nonzero().squeeze(-1).tolist()
            assert not bad, f"{form} {batch.family} grad {name}: {bad}, rel {(d / scale_)[bad].tolist()}"
        checked.update(k for k, ok in zip(kinds, smooth.tolist()) if ok)
    assert checked["single"] >= 10 and checked["multi"] >= 10, dict(checked)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_gradcheck(form):
    """Finite differences on a closed-form instance (one active row) and an interior-point one (two)."""
    a = torch.tensor([[[1.3, -0.4, 0.2]]], dtype=F64)
    a2 = torch.tensor([[[1.3, -0.4, 0.2], [0.3, 1.1, -0.5]]], dtype=F64)
    mu0 = torch.tensor([[0.1, -0.2, 0.3]], dtype=F64)
    P0 = torch.tensor([[[0.5, 0.1, 0.0], [0.0, 0.4, 0.1], [0.1, 0.0, 0.6]]], dtype=F64)
    c = torch.tensor([2.0], dtype=F64)
    # the interior-point solution is accurate to ~1e-8, so its central differences carry ~1e-8 / eps of
    # noise: eps = 1e-4 (truncation ~eps^2) with atol 1e-3; its gradients are also checked against
    # diffcp at 1e-4 in test_gradients_match_cvxpylayers
    for A, b, eps, atol in ((a, torch.tensor([[0.9]], dtype=F64), 1e-6, 1e-6), (a2, torch.tensor([[0.9, 0.7]], dtype=F64), 1e-4, 1e-3)):
        solver = NativeSafeDistribution(3, A.shape[1], form=form, slack_penalty=RHO)
        _, _, _, conv = solver(A, b, mu0, P0, c)
        assert bool(conv.all())

        def f(A, b, mu0, P0, c):
            mean, scale, slack, _ = solver(A, b, mu0, P0, c)
            return mean, scale, slack

        inputs = tuple(t.clone().requires_grad_(True) for t in (A, b, mu0, P0, c))
        assert torch.autograd.gradcheck(f, inputs, eps=eps, atol=atol, rtol=1e-3)


def test_two_rows_really_use_the_interior_point():
    """The gradcheck's second instance has two active rows (so the IPM path is what is checked)."""
    A = torch.tensor([[[1.3, -0.4, 0.2], [0.3, 1.1, -0.5]]], dtype=F64)
    b = torch.tensor([[0.9, 0.7]], dtype=F64)
    mu0 = torch.tensor([0.1, -0.2, 0.3], dtype=F64).numpy()
    P0 = torch.tensor([[0.5, 0.1, 0.0], [0.0, 0.4, 0.1], [0.1, 0.0, 0.6]], dtype=F64).numpy()
    for form in ("gaussian", "paper"):
        ref = reference_solve(A[0].numpy(), b[0].numpy(), mu0, P0, 2.0, form)
        assert (ref["dual"] > 1e-6).all()


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_float32_matches_float64(form):
    """float32 in, float32 out: within 1e-3 relative of float64 (closed form in float32 rounding; the
    interior-point fallback runs in float64 and is exact up to the float32 rounding of the data)."""
    for batch in (unicycle_instances(300, 3, seed=41, gap=(-0.3, 1.0)), random_instances(200, 3, 3, seed=42, form=form)):
        _, J, m = batch.A.shape
        solver = NativeSafeDistribution(m, J, form=form, slack_penalty=RHO)
        m64, P64, s64, c64 = solver(*batch.args)
        m32, P32, s32, c32 = solver(*batch.to(torch.float32).args)
        assert m32.dtype == torch.float32 and bool(c32.all())
        ok = close_per_instance(m32.double(), m64, 1e-3) & close_per_instance(P32.double(), P64, 1e-3) & close_per_instance(s32.double(), s64, 1e-3)
        assert bool(ok.all()), (~ok).nonzero().squeeze(-1).tolist()


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_solve_without_gradient_returns_ordinary_tensors(form):
    """With no input requiring grad, compact mode solves in inference mode: the same solution as with
    gradients on (every stage: the batch reaches the interior point), returned as ordinary tensors that
    later autograd code and in-place updates accept."""
    batch = random_instances(60, 4, 3, seed=52, violated=(0, 4), zero_rows=0.2, form=form)
    solver = NativeSafeDistribution(3, 4, form=form, slack_penalty=RHO)
    assert int((solver.stage_of(*batch.args) == len(solver.STAGES) - 1).sum()) >= 5
    plain = solver(*batch.args)
    grads = [t.clone().requires_grad_() for t in batch.args]
    tracked = solver(*grads)
    for x, y in zip(plain, tracked):
        assert not x.is_inference() and not x.requires_grad
        torch.testing.assert_close(x, y.detach(), rtol=0.0, atol=1e-12)
    w = torch.ones(3, dtype=batch.A.dtype, requires_grad=True)
    (plain[0] * w).sum().backward()  # an inference tensor could not be saved for backward
    torch.testing.assert_close(w.grad, plain[0].sum(0))
    plain[1].mul_(2.0)  # nor updated in place outside inference mode


def test_constants_cached_during_a_solve_without_gradient_serve_later_gradients():
    """The stages' cached constants (candidate tables, cone masks) first built in an inference-mode solve
    are ordinary tensors: a later solve with gradients through every stage uses them (an inference
    tensor cannot be saved for backward)."""
    from torch_mppi_cbf.solver import native_single_row, native_common, native_parallel_rows

    for fn in (native_common.pairs, native_single_row._own_row, native_parallel_rows._tables, native_parallel_rows._arange):
        fn.cache_clear()
    batch = limit_instances(60, 1, seed=53)  # one CBF row and four limit rows: J = 5
    for form in ("gaussian", "paper"):
        solver = NativeSafeDistribution(2, 5, form=form, slack_penalty=RHO)
        solver(*batch.args)  # the first solve: builds the caches, in inference mode
        for fn in (native_parallel_rows._tables, native_parallel_rows._arange):
            assert fn.cache_info().currsize > 0
        # A without gradient: the axis-aligned stage serves only such solves (see AxisAligned.applies)
        args = [batch.A] + [t.clone().requires_grad_() for t in batch.args[1:]]
        mean, scale, slack, _ = solver(*args)
        (mean.sum() + scale.sum() + slack.sum()).backward()
        assert all(torch.isfinite(t.grad).all() for t in args[1:])
        reached = {solver.STAGES[i].name for i in solver.stage_of(*batch.args).tolist()}  # the routing without gradient
        # every stage's constants: with gradients, the collapsed-row and three-row stages' programs (stages without
        # a derivative) go to the interior point
        # (without derivatives the first stage's separable case and the axis-aligned stage, which runs before the
        # single-row one, serve the gaussian instances with binding limit rows here)
        need = {"parallel rows", "scale only"} | (set() if form == "gaussian" else {"single row"})
        assert need <= reached and reached & {"collapsed row", "three rows", "interior point"}, reached


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_dense_and_compact_fallback_agree(form):
    batch = random_instances(100, 4, 3, seed=51, violated=(0, 4), zero_rows=0.2, form=form)
    a = NativeSafeDistribution(3, 4, form=form, fallback="compact")(*batch.args)
    d = NativeSafeDistribution(3, 4, form=form, fallback="dense")(*batch.args)
    for x, y in zip(a, d):
        torch.testing.assert_close(x, y, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_float32_with_gradients_gives_float32_in_every_mode(form):
    """float32 data with every input requiring grad: float32 solutions and derivatives in every mode, within
    1e-5 relative of the float64 solve (the parallel-row stage selects its structure in float64 and rebuilds
    its point in the input dtype, the structure's sign included: compact mode writes the later stages'
    points into the first stage's, so every stage's point has the input dtype)."""
    batch = random_instances(60, 4, 3, seed=52, violated=(0, 4), zero_rows=0.2, form=form)
    with torch.no_grad():
        ref = NativeSafeDistribution(3, 4, form=form, slack_penalty=RHO)(*batch.args)
    for fallback in ("compact", "dense", "bounded"):
        solver = NativeSafeDistribution(3, 4, form=form, slack_penalty=RHO, fallback=fallback, capacity=64)
        inputs = [t.float().requires_grad_(True) for t in batch.args]
        mean, scale, slack, ok = solver(*inputs)
        assert bool(ok.all()) and all(t.dtype == torch.float32 for t in (mean, scale, slack))
        grads = torch.autograd.grad(mean.sum() + scale.sum() + slack.sum(), inputs)
        assert all(g.dtype == torch.float32 and bool(torch.isfinite(g).all()) for g in grads)
        for x, y in zip((mean, scale, slack), ref[:3]):
            torch.testing.assert_close(x.detach().double(), y, rtol=1e-5, atol=1e-5)


def test_bounded_buffer_with_spare_slots_keeps_the_closed_form_points_and_derivatives():
    """``fallback="bounded"`` with a buffer larger than the instances the closed forms leave: the spare slots
    hold instances the closed forms served (their data detached there); the buffer's stages may certify
    them too (the scale-only stage does, on this batch), and they keep the closed-form point and its
    derivative: values and derivatives equal compact mode's. (The buffer's stages take only the instances
    still open.)"""
    batch = limit_instances(40, 1, seed=21)  # one CBF row and four limit rows: J = 5
    stage = NativeSafeDistribution(2, 5, form="gaussian").stage_of(*batch.args)
    closed = stage <= max(NativeSafeDistribution.stage_index(n) for n in ("axis-aligned", "single row"))
    assert int(closed.sum()) >= 20 and int((~closed).sum()) >= 5
    with torch.no_grad():  # the scale-only stage certifies closed-form instances: the case is exercised
        sc = NativeSafeDistribution(2, 5, form="gaussian").run_stage("scale only", *batch.args, fixed=True)
    assert int((sc.found & closed).sum()) >= 10
    inputs = [t.clone().requires_grad_(True) for t in batch.args[1:]]
    got = []
    for fallback in ("compact", "bounded"):
        solver = NativeSafeDistribution(2, 5, form="gaussian", fallback=fallback, capacity=64)
        mean, scale, slack, ok = solver(batch.A, *inputs)
        assert bool(ok.all())
        got.append((mean, scale, slack) + torch.autograd.grad(mean.sum() + scale.sum() + slack.sum(), inputs))
    for x, y in zip(*got):
        torch.testing.assert_close(x[closed], y[closed], rtol=1e-9, atol=1e-9)


def test_bounded_without_a_buffer_returns_finite_feasible_points_with_a_derivative_wanted():
    """``fallback="bounded"``, ``capacity=0`` (compile's default), every input requiring grad: an instance the closed
    forms leave (two hocbf rows of the double integrator and its four limit rows, as MPPI-CBF built them) whose
    closed-form candidates are not finite gets the nominal with the slack that makes it feasible: finite, not
    converged, its slack the feasible completion of its point, a finite (zero) derivative; without a derivative
    wanted the closed forms' finite point."""
    A = torch.tensor([[[-1.31, -1.2919210875036815], [-3.31, -0.2919210875036815], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0],
                       [0.0, -1.0]]], dtype=F64)  # fmt: skip
    b = torch.tensor([[1.9987423759325211, -5.322504648525625, -2.5, -2.100000001490116, -1.5, -1.8999999985098839]], dtype=F64)
    mu0, P0, c = torch.zeros(1, 2, dtype=F64), torch.eye(2, dtype=F64)[None], torch.tensor([2.878161707759917], dtype=F64)
    solver = NativeSafeDistribution(2, 6, form="gaussian", fallback="bounded", capacity=0)
    inputs = [t.clone().requires_grad_(True) for t in (A, b, mu0, P0, c)]
    mean, scale, slack, ok = solver(*inputs)
    assert not bool(ok.any())
    assert all(bool(torch.isfinite(t).all()) for t in (mean, scale, slack))
    torch.testing.assert_close(slack, feasible_completion(A, b, mean, scale, c, form="gaussian"), rtol=0, atol=1e-12)
    grads = torch.autograd.grad(mean.sum() + scale.sum() + slack.sum(), inputs, allow_unused=True)
    assert all(g is None or bool(torch.isfinite(g).all()) for g in grads)
    with torch.no_grad():
        plain = solver(A, b, mu0, P0, c)
    assert all(bool(torch.isfinite(t).all()) for t in plain[:3]) and not bool(plain[3].any())
    torch.testing.assert_close(plain[2], feasible_completion(A, b, plain[0], plain[1], c, form="gaussian"), rtol=0, atol=1e-9)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_infeasible_instances(form):
    """Contradicting rows: finite outputs, feasible False and the slack of the per-instance cvxpy solve."""
    a = torch.tensor([0.8, -0.3], dtype=F64)
    A = torch.stack([a, -1.5 * a], 0)[None].repeat(3, 1, 1)
    # a u >= 1 and -1.5 a u >= b_1 > -1.5 contradict; the norms differ, so the slack split is unique
    b = torch.tensor([[1.0, 1.0], [0.5, 2.0], [2.0, -1.0]], dtype=F64)
    layer = SafeDistributionLayer(2, 2, form=form, backend="native")
    sol = layer(A, b)
    assert not bool(sol.feasible.any())
    assert all(bool(torch.isfinite(t).all()) for t in (sol.mean, sol.scale, sol.slack))
    for i in range(3):
        ref = reference_solve(A[i].numpy(), b[i].numpy(), [0.0, 0.0], torch.eye(2).numpy(), layer_c(), form)
        assert ref["slack"].max() > 1e-3
        torch.testing.assert_close(sol.slack[i], torch.as_tensor(ref["slack"]), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(sol.mean[i], torch.as_tensor(ref["mean"]), rtol=1e-5, atol=1e-5)


def layer_c() -> float:
    from torch_mppi_cbf import chance_constant

    return chance_constant(0.002)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
@pytest.mark.parametrize("b_zero_row", [-0.5, 0.0, 0.7])
def test_zero_rows_no_nan(form, b_zero_row):
    """a_j = 0: slack max(0, b_j), the rest solved as without the row; values and gradients finite."""
    A = torch.tensor([[[1.0, 0.5], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]], dtype=F64, requires_grad=True)
    b = torch.tensor([[0.4, b_zero_row], [b_zero_row, -1.0]], dtype=F64, requires_grad=True)
    mu0 = torch.zeros(2, 2, dtype=F64, requires_grad=True)
    P0 = torch.eye(2, dtype=F64).repeat(2, 1, 1).requires_grad_(True)
    c = torch.tensor([2.0, 2.0], dtype=F64, requires_grad=True)
    for fallback in ("compact", "dense"):
        mean, scale, slack, conv = NativeSafeDistribution(2, 2, form=form, fallback=fallback)(A, b, mu0, P0, c)
        assert bool(conv.all())
        torch.testing.assert_close(slack[0, 1], torch.tensor(max(0.0, b_zero_row), dtype=F64))
        torch.testing.assert_close(slack[1], torch.tensor([max(0.0, b_zero_row), 0.0], dtype=F64))
        ref = reference_solve(A[0, :1].detach().numpy(), b[0, :1].detach().numpy(), [0, 0], torch.eye(2).numpy(), 2.0, form)
        torch.testing.assert_close(mean[0].detach(), torch.as_tensor(ref["mean"]), rtol=1e-6, atol=1e-6)
        grads = torch.autograd.grad((mean.sum() + scale.sum() + slack.sum()), (A, b, mu0, P0, c))
        assert all(bool(torch.isfinite(g).all()) for g in grads)
    # the interior point itself on these instances (zero rows enter it as void rows, so an all-zero
    # instance with b_j = 0 is not degenerate) gives the same values and finite gradients
    solver = NativeSafeDistribution(2, 2, form=form)
    im, iP, is_, conv = solver.run_stage("interior point", A, b, mu0, P0, c, fixed=True)[:4]
    assert bool(conv.all())
    torch.testing.assert_close(is_, slack, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(im, mean, rtol=1e-8, atol=1e-8)
    grads = torch.autograd.grad((im.sum() + iP.sum() + is_.sum()), (A, b, mu0, P0, c))
    assert all(bool(torch.isfinite(g).all()) for g in grads)


def test_empty_and_single_batch():
    solver = NativeSafeDistribution(2, 3, form="gaussian")
    batch = unicycle_instances(5, 3, seed=3)
    out0 = solver(*(t[:0] for t in batch.args))
    assert [tuple(t.shape) for t in out0] == [(0, 2), (0, 2, 2), (0, 3), (0,)]
    out1 = solver(*(t[2:3] for t in batch.args))
    out5 = solver(*batch.args)
    for x, y in zip(out1, out5):
        torch.testing.assert_close(x, y[2:3])


def test_bad_options():
    with pytest.raises(ValueError, match="fallback: must be one of"):
        NativeSafeDistribution(2, 1, form="gaussian", fallback="sparse")
    with pytest.raises(ValueError, match="norm: the native backend supports norm='fro' only"):
        NativeSafeDistribution(2, 1, form="gaussian", norm="spectral")
    with pytest.raises(ValueError, match="form: must be one of"):
        NativeSafeDistribution(2, 1, form="lmi")
    with pytest.raises(ValueError, match="max_iter: expected a positive int"):
        NativeSafeDistribution(2, 1, form="gaussian", max_iter=0)
    with pytest.raises(ValueError, match="capacity: expected an int >= 0, got -1"):
        NativeSafeDistribution(2, 1, form="gaussian", fallback="bounded", capacity=-1)
    with pytest.raises(ValueError, match="capacity: expected an int >= 0, got True"):
        NativeSafeDistribution(2, 1, form="gaussian", fallback="bounded", capacity=True)
    with pytest.raises(ValueError, match="max_rows: expected a positive int, got 1.5"):
        NativeSafeDistribution(2, 1, form="gaussian", max_rows=1.5)
    with pytest.raises(ValueError, match="screen: expected a bool, got 1"):
        NativeSafeDistribution(2, 1, form="gaussian", screen=1)
    with pytest.raises(ValueError, match="fallback: must be one of .*'bounded'"):
        NativeSafeDistribution(2, 1, form="gaussian", fallback="sparse")


def test_is_the_default_backend():
    layer = SafeDistributionLayer(2, 1)
    assert isinstance(layer.solver, NativeSafeDistribution)
    assert math.isclose(layer.solver.slack_penalty, 1e4)


def _stages(batch: Batch, form: str, max_rows: int = 4):
    """``(single-row optimal (B,), parallel-row outputs)`` in float64."""
    opt = single_row_candidates(*batch.args, form=form, rho=RHO, feas_tol=1e-9)[3]
    r1 = parallel_rows_candidates(*batch.args, form=form, rho=RHO, feas_tol=1e-9, par_tol=1e-12, max_rows=max_rows)
    return opt, r1


def _ipm(batch: Batch, form: str):
    """The interior point (+ polish) on every instance and every row: an algorithm independent of the
    closed forms."""
    _, J, m = batch.A.shape
    return NativeSafeDistribution(m, J, form=form, slack_penalty=RHO).run_stage("interior point", *batch.args)[:4]


def _active(ref) -> int:
    return int((ref["dual"] > 1e-6).sum())


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_parallel_rows_many_rows_with_slack_against_references(form):
    """Five parallel rows of either sign (plus one non-parallel row), infeasible instances included: the
    parallel-row closed form certifies instances the single-row form cannot, with two or more active rows
    and with slack, and equals the cvxpylayers backend (1e-6) and the per-instance cvxpy solve (1e-6).

    (Not the interior point: with the scale collapsed onto ``u`` and two rows active, every row cone is at
    its vertex and the duals are not unique, so it converges only to ~1e-5 there and cannot be polished.)"""
    batch = parallel_instances(300, 5, 3, seed=5, form=form, infeasible=0.35, extra=1)
    opt, r1 = _stages(batch, form, max_rows=6)
    new = r1.found & ~opt
    assert int(new.sum()) >= 60, int(new.sum())
    rm, rP, rs, _ = cvxpylayers_solution(batch, form, rho=RHO)
    sel = r1.found
    ok = close_per_instance(r1.mean, rm, 1e-6) & close_per_instance(r1.scale, rP, 1e-6) & close_per_instance(r1.slack, rs, 1e-6)
    assert bool(ok[sel].all()), (sel & ~ok).nonzero().squeeze(-1).tolist()
    kinds, _ = classify(batch, rm, rP, rs, form)
    two = active_rows(batch, rm, rP, rs, form) >= 2
    assert int((new & two).sum()) >= 40
    assert sum(1 for k, n in zip(kinds, new.tolist()) if n and k == "infeasible") >= 20
    if form == "paper":  # feasible ones too (gaussian: see test_gaussian_parallel_rows_bind_together_only_with_slack)
        assert sum(1 for k, n in zip(kinds, new.tolist()) if n and k == "multi") >= 3
    checked = collections.Counter()
    for i in new.nonzero().squeeze(-1).tolist():
        kind = kinds[i]
        if checked[kind] >= 3 or kind not in ("multi", "infeasible"):
            continue
        ref = reference_solve(*(t[i].numpy() for t in batch.args[:4]), float(batch.c[i]), form)
        if kind == "multi":
            assert _active(ref) >= 2
        else:
            assert ref["slack"].max() > 1e-3
        for x, key in ((r1.mean, "mean"), (r1.scale, "scale"), (r1.slack, "slack")):
            torch.testing.assert_close(x[i], torch.as_tensor(ref[key]), rtol=1e-6, atol=1e-6)
        checked[kind] += 1
    assert checked["infeasible"] >= 3 and (form == "gaussian" or checked["multi"] >= 1), dict(checked)


def test_gaussian_parallel_rows_bind_together_only_with_slack():
    """Gaussian form, parallel rows, ``c ||u||_2 > ||u||_inf``: shrinking the scale buys margin at rate
    ``c`` per unit cost against ``||u||_inf`` for the mean, so from any point where a lower and an upper
    row both bind, moving along one of them towards ``y = y0`` (shrinking the scale) pays: two rows bind
    together at the optimum only when a row needs slack. Checked on the cvxpylayers solutions of the
    parallel family: every instance with two active rows is infeasible."""
    batch = parallel_instances(200, 4, 2, seed=9, form="gaussian", infeasible=0.3)
    batch = Batch(batch.A, batch.b, batch.mu0, batch.P0, batch.c.clamp_min(1.0), "parallel")  # c >= 1 >= ||u||_inf
    rm, rP, rs, _ = cvxpylayers_solution(batch, "gaussian", rho=RHO)
    kinds, clear = classify(batch, rm, rP, rs, "gaussian")
    two = (active_rows(batch, rm, rP, rs, "gaussian") >= 2) & clear
    assert int(two.sum()) >= 20
    assert all(kinds[i] == "infeasible" for i in two.nonzero().squeeze(-1).tolist())


def test_unicycle_batches_end_in_the_parallel_row_stage():
    """Unicycle rows (all parallel), the benchmark's batches with robots inside obstacles: the parallel-row
    stage certifies every instance (J = 3), among them two-row and infeasible ones, equal to the
    per-instance cvxpy solve."""
    for form in ("gaussian", "paper"):
        batch = unicycle_instances(1000, 3, seed=103, gap=(-0.5, 1.0))
        opt, r1 = _stages(batch, form)
        assert bool(r1.found.all())
        hard = (~opt).nonzero().squeeze(-1)
        assert hard.numel() >= 30, hard.numel()
        for i in hard[:3].tolist():
            ref = reference_solve(*(t[i].numpy() for t in batch.args[:4]), float(batch.c[i]), form)
            torch.testing.assert_close(r1.mean[i], torch.as_tensor(ref["mean"]), rtol=1e-6, atol=1e-6)
            torch.testing.assert_close(r1.scale[i], torch.as_tensor(ref["scale"]), rtol=1e-6, atol=1e-6)
            torch.testing.assert_close(r1.slack[i], torch.as_tensor(ref["slack"]), rtol=1e-6, atol=1e-6)


def test_parallel_rows_certify_only_optima_on_generic_rows():
    """Generic (non-parallel) rows: the stage reduces to the row of largest norm alone, and whatever it
    certifies is the optimum (the interior point's, 1e-8); it certifies no instance with two active rows."""
    for form in ("gaussian", "paper"):
        batch = random_instances(300, 4, 3, seed=61, violated=(1, 4), form=form)
        _, r1 = _stages(batch, form)
        im, iP, is_, conv = _ipm(batch, form)
        sel = r1.found & conv
        assert int(sel.sum()) >= 10
        ok = close_per_instance(r1.mean, im, 1e-8) & close_per_instance(r1.scale, iP, 1e-8) & close_per_instance(r1.slack, is_, 1e-8)
        assert bool(ok[sel].all())
        kinds, _ = classify(batch, im, iP, is_, form)
        assert not any(k == "multi" for k, f in zip(kinds, r1.found.tolist()) if f)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_parallel_rows_gradients(form):
    """Parallel-row instances with two or more rows in the structure (A fixed, so the stage is used): finite
    differences w.r.t. b, mu0, P0, c; where the interior point's implicit derivative exists (no row cone at
    its vertex), the same VJPs as it to 1e-5 (with A requiring grad these instances go to it). One-row
    structures use the stage with A requiring grad too: its derivative w.r.t. A equals the interior point's."""
    batch = parallel_instances(400, 4, 3, seed=7, form=form, infeasible=0.3)
    opt, r1 = _stages(batch, form)
    im, iP, is_, conv = _ipm(batch, form)
    kinds, clear = classify(batch, r1.mean, r1.scale, r1.slack, form, clear=1e-3)
    resid = (batch.A @ r1.mean[..., None]).squeeze(-1) - batch.b + r1.slack - spread(batch.A, r1.scale, batch.c, form)
    vertex = (((batch.A @ r1.scale).norm(dim=-1) < 1e-6) & (resid < 1e-6)).any(-1)  # gaussian cone vertex
    cand = clear & r1.found & ~opt
    multi = [i for i in cand.nonzero().squeeze(-1).tolist() if kinds[i] in ("multi", "infeasible")]
    solver = NativeSafeDistribution(3, 4, form=form, slack_penalty=RHO)
    idx = torch.tensor(multi[:3])
    A, b, mu0, P0, c = (t[idx] for t in batch.args)

    def f(b, mu0, P0, c):
        return solver(A, b, mu0, P0, c)[:3]

    inputs = tuple(t.clone().requires_grad_(True) for t in (b, mu0, P0, c))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)
    g = torch.Generator().manual_seed(1)
    smooth = [i for i in multi if not bool(vertex[i]) and bool(conv[i])][:3]
    assert len(smooth) >= (3 if form == "paper" else 1), len(smooth)
    idx = torch.tensor(smooth)
    sub = [t[idx] for t in batch.args]
    W = [torch.randn(s_, generator=g, dtype=F64) for s_ in ((len(smooth), 3), (len(smooth), 3, 3), (len(smooth), 4))]
    grads = []
    for a_grad in (False, True):  # True: A requires grad -> these instances go to the interior point
        inp = [t.clone().requires_grad_(True) for t in sub]
        inp[0].requires_grad_(a_grad)
        out = solver(*inp)[:3]
        loss = sum((o * w).sum() for o, w in zip(out, W))
        grads.append(torch.autograd.grad(loss, inp[1:]))
    for gp, gi in zip(*grads):
        torch.testing.assert_close(gp, gi, rtol=1e-5, atol=1e-5)
    # one-row structures with A requiring grad: parallel rows vs the interior point, every input
    one = [i for i in (clear & conv & ~vertex & r1.found).nonzero().squeeze(-1).tolist() if kinds[i] == "single"][:6]
    assert len(one) == 6
    idx = torch.tensor(one)
    sub = [t[idx] for t in batch.args]
    W = [torch.randn(s_, generator=g, dtype=F64) for s_ in ((len(one), 3), (len(one), 3, 3), (len(one), 4))]
    grads = []
    for use_ipm in (False, True):
        inp = [t.clone().requires_grad_(True) for t in sub]
        out = solver.run_stage("interior point", *inp)[:3] if use_ipm else solver(*inp)[:3]
        grads.append(torch.autograd.grad(sum((o * w).sum() for o, w in zip(out, W)), inp))
    for gp, gi in zip(*grads):
        torch.testing.assert_close(gp, gi, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
@pytest.mark.parametrize("fallback", ["compact", "dense", "bounded"])
def test_empty_batch_gives_empty_results_in_every_driver(form, fallback):
    solver = NativeSafeDistribution(2, 3, form=form, fallback=fallback)
    f64 = torch.float64
    A = torch.zeros(0, 3, 2, dtype=f64, requires_grad=True)
    mean, scale, slack, ok = solver(A, torch.zeros(0, 3, dtype=f64), torch.zeros(0, 2, dtype=f64),
                                    torch.zeros(0, 2, 2, dtype=f64), torch.zeros(0, dtype=f64))  # fmt: skip
    assert (mean.shape, scale.shape, slack.shape, ok.shape) == ((0, 2), (0, 2, 2), (0, 3), (0,))
    assert ok.dtype == torch.bool and mean.dtype == f64
