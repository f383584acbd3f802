"""The separable closed form of the native solver (torch_mppi_cbf.solver.native_separable) against the per-instance
cvxpy problem, the general parallel-row closed form and the axis-aligned stage; the instances it must leave to the
other stages; the solver's route through it (no derivative wanted) against the route without it (derivatives
wanted)."""

from __future__ import annotations

import pytest
import torch
from instance_suite import limit_instances, unicycle_instances
from reference import reference_solve

from torch_mppi_cbf.solver.native import NativeSafeDistribution
from torch_mppi_cbf.solver.native_axis_aligned import axis_candidates
from torch_mppi_cbf.solver.native_parallel_rows import parallel_rows_candidates
from torch_mppi_cbf.solver.native_separable import separable_candidates

F64 = torch.float64
RHO = 1e4
TOL = 1e-12


def _instances(n, J, m, *, seed, c_range, zero_share=0.1, channels=1, off_axis=0, axis=None):
    """Rows ``k_j e_i`` (either sign, some zero rows with ``b_j <= 0``) on ``channels`` random channels per
    instance, bounds around the nominal's margin so that rows on both sides bind or hold; ``off_axis`` more rows
    off the axes that hold at the nominal by a margin (they may or may not hold at the optimum). ``axis``: with
    one channel, that channel for every instance (the batch's other columns zero: the one-channel form)."""
    if axis is not None:
        A, b, mu0, P0, c = _instances(n, J, m, seed=seed, c_range=c_range, zero_share=zero_share)
        # the program is equivariant under a permutation of the channels (the mean's coordinates, the rows of P):
        # per instance, swap its channel with ``axis``
        src = (A != 0).any(1).to(torch.int64).argmax(-1)  # (n,) the instance's channel (0 where all rows are zero)
        perm = torch.arange(m).repeat(n, 1)
        perm[torch.arange(n), src], perm[torch.arange(n), axis] = axis, src
        A = A.gather(2, perm[:, None, :].expand(n, J, m))
        mu0 = mu0.gather(1, perm)
        P0 = P0.gather(1, perm[:, :, None].expand(n, m, m))
        return A, b, mu0, P0, c
    g = torch.Generator().manual_seed(seed)
    ch = torch.stack([torch.randperm(m, generator=g)[:channels] for _ in range(n)])  # (n, channels)
    pick = ch.gather(1, torch.randint(0, channels, (n, J), generator=g))  # (n, J) each row's channel
    k = torch.randn(n, J, generator=g, dtype=F64) * 1.5
    k = torch.where(torch.rand(n, J, generator=g) < zero_share, 0.0, k)
    A = torch.zeros(n, J, m, dtype=F64).scatter(2, pick.unsqueeze(-1), k.unsqueeze(-1))
    mu0 = 0.3 * torch.randn(n, m, generator=g, dtype=F64)
    P0 = 0.5 * torch.eye(m, dtype=F64) + 0.2 * torch.randn(n, m, m, generator=g, dtype=F64)
    lo, hi = c_range
    c = lo + (hi - lo) * torch.rand(n, generator=g, dtype=F64)
    y0 = mu0.gather(1, pick)
    r0 = P0.gather(1, pick.unsqueeze(-1).expand(n, J, m)).norm(dim=-1)
    gap = 1.6 * torch.rand(n, J, generator=g, dtype=F64) - 1.2  # > 0: the row misses at the nominal
    b = k * y0 - c[:, None] * k.abs() * r0 + gap * k.abs()
    b = torch.where(k == 0, -torch.rand(n, J, generator=g, dtype=F64), b)
    if off_axis:
        Ao = torch.randn(n, off_axis, m, generator=g, dtype=F64)
        nominal = (Ao @ mu0.unsqueeze(-1)).squeeze(-1) - c[:, None] * (Ao @ P0).norm(dim=-1)
        A = torch.cat((A, Ao), 1)
        b = torch.cat((b, nominal - 0.5 - torch.rand(n, off_axis, generator=g, dtype=F64)), 1)
    return A, b, mu0, P0, c


def _objective(mean, scale, mu0, P0):
    return (mean - mu0).abs().sum(-1) + (scale - P0).flatten(1).norm(dim=-1)


def _feasible(A, b, mean, scale, c, tol=1e-9):
    margin = (A @ mean.unsqueeze(-1)).squeeze(-1) - b - c[:, None] * (A @ scale).norm(dim=-1)
    return (margin >= -tol * (1.0 + b.abs())).all(-1)


CASES = {
    "one channel, scale first": dict(c_range=(1.2, 3.0)),
    "one channel, mean first": dict(c_range=(0.3, 0.9)),
    "the batch on one axis, scale first": dict(c_range=(1.2, 3.0), axis=1),
    "the batch on one axis, mean first": dict(c_range=(0.3, 0.9), axis=0),
    "two channels, scale first": dict(c_range=(1.0, 3.0), channels=2),
    "two channels and rows off the axes": dict(c_range=(1.0, 3.0), channels=2, off_axis=2),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_optimum_against_per_instance_cvxpy(case):
    A, b, mu0, P0, c = _instances(16, 4, 2, seed=1, **CASES[case])
    one = separable_candidates(A, b, mu0, P0, c, feas_tol=TOL)
    assert int(one.found.sum()) >= 6
    assert bool(_feasible(A, b, one.mean, one.scale, c)[one.found].all())
    value = _objective(one.mean, one.scale, mu0, P0)
    for i in one.found.nonzero().squeeze(-1).tolist():
        ref = reference_solve(A[i].numpy(), b[i].numpy(), mu0[i].numpy(), P0[i].numpy(), float(c[i]), "gaussian", slack_penalty=RHO)
        assert abs(float(value[i]) - ref["value"]) <= 1e-6 * (1.0 + abs(ref["value"])), (i, float(value[i]), ref["value"])
        torch.testing.assert_close(one.mean[i], torch.as_tensor(ref["mean"]), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(one.scale[i], torch.as_tensor(ref["scale"]), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("m", [2, 3])
@pytest.mark.parametrize("J", [1, 4, 12])
def test_one_channel_agrees_with_the_general_parallel_row_closed_form(m, J):
    A, b, mu0, P0, c = _instances(400, J, m, seed=2 + J, c_range=(0.3, 3.0))
    one = separable_candidates(A, b, mu0, P0, c, feas_tol=TOL)
    ref = parallel_rows_candidates(A, b, mu0, P0, c, form="gaussian", rho=RHO, feas_tol=TOL, par_tol=1e-9, max_rows=J)
    ok = one.found
    assert float(ok.double().mean()) > 0.5
    assert bool(ref.found[ok].all()) and bool((ref.slack[ok] <= 1e-9).all())  # certified there too, no slack
    torch.testing.assert_close(one.mean[ok], ref.mean[ok], rtol=0, atol=1e-9)
    torch.testing.assert_close(one.scale[ok], ref.scale[ok], rtol=0, atol=1e-9)
    # where it refuses, the program needs slack (contradicting rows) or a zero row with b_j > 0
    assert bool((ref.slack[~ok].sum(-1) > 0).all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(("m", "axis"), [(2, 0), (2, 1), (3, 2)])
def test_a_batch_on_one_axis_takes_the_one_channel_form_and_matches_the_general_one(m, axis, dtype, monkeypatch):
    """Every row of the batch on one axis (the unicycle's rows): the float-arithmetic form
    (``native_separable._one_channel``, module docstring "One channel") runs, and gives the general form's points
    and certificates (equal values: signed zeros aside, bit for bit), including the instances both refuse (slack
    needed, a zero row that fails, a NaN or an infinite entry) and non-finite or overflowing nominals; a batch with
    a bound ``-inf`` or a second column takes the general form."""
    import math

    from torch_mppi_cbf.solver import native_separable as ns

    A, b, mu0, P0, c = (t.to(dtype) for t in _instances(300, 12, m, seed=21 + m + axis, c_range=(0.3, 3.0), axis=axis))
    b[:40, 0] = torch.where(A[:40, 0, axis] == 0, 0.5, b[:40, 0])  # zero rows that fail
    A[40, 3, axis], b[41, 2], b[42, 5], P0[43, (axis + 1) % m, 0] = math.nan, math.inf, math.nan, math.inf
    mu0[44, (axis + 1) % m] = -math.inf
    mu0[45, axis] = math.inf  # an infinite nominal on the channel: the general form certifies a finite point
    A[46, 4, axis], b[46, 4] = -0.0, 0.25  # a zero row written -0
    b[47, 3] = torch.where(A[47, 3, axis] == 0, math.nan, b[47, 3])  # NaN: refused where it decides
    calls, original = [], ns._one_channel
    monkeypatch.setattr(ns, "_one_channel", lambda *a, **k: calls.append(1) or original(*a, **k))
    got = ns.separable_candidates(A, b, mu0, P0, c, feas_tol=TOL)
    want = ns._channels(A, b, mu0, P0, c, feas_tol=TOL)
    assert calls == [1]
    assert torch.equal(got.found, want.found)
    for x, y in zip(got[:3], want[:3]):
        assert torch.equal(x, y)
    assert 0.2 < float(got.found.double().mean()) < 0.95  # both certified and refused instances
    assert not bool(got.found[40:45].any()) and not bool(got.found[:40][(A[:40, 0, axis] == 0)].any())
    # a bound -inf (a row that always holds; NaN bounds beside it), or a second column carrying an entry: the
    # general form
    for edit in ("inf", "column"):
        calls.clear()
        A2, b2 = A.clone(), b.clone()
        if edit == "inf":
            b2[7, 1] = -math.inf
        else:
            A2[7, 2, (axis + 1) % m] = 0.5
        got = ns.separable_candidates(A2, b2, mu0, P0, c, feas_tol=TOL)
        assert calls == [], edit
        for x, y in zip(got, ns._channels(A2, b2, mu0, P0, c, feas_tol=TOL)[:4]):
            assert torch.equal(x, y)


@pytest.mark.parametrize("off_axis", [0, 3])
def test_two_channels_agree_with_the_axis_aligned_stage(off_axis):
    A, b, mu0, P0, c = _instances(400, 6, 2, seed=11 + off_axis, c_range=(1.0, 3.0), channels=2, off_axis=off_axis)
    one = separable_candidates(A, b, mu0, P0, c, feas_tol=TOL)
    ref = axis_candidates(A, b, mu0, P0, c, rho=RHO, feas_tol=TOL, par_tol=1e-9, max_rows=6)
    ok = one.found
    assert float(ok.double().mean()) > 0.3
    assert bool(ref.found[ok].all())
    torch.testing.assert_close(one.mean[ok], ref.mean[ok], rtol=0, atol=1e-9)
    torch.testing.assert_close(one.scale[ok], ref.scale[ok], rtol=0, atol=1e-9)


def test_refuses_what_it_does_not_cover():
    A, b, mu0, P0, c = _instances(60, 3, 2, seed=3, c_range=(0.5, 2.0), zero_share=0.0)
    base = separable_candidates(A, b, mu0, P0, c, feas_tol=TOL).found
    assert bool(base.any())
    # contradicting rows: y >= 1 and y <= -1 on the same channel
    Ac = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]], dtype=F64)
    bc = torch.tensor([[1.0, 1.0]], dtype=F64)
    one = separable_candidates(Ac, bc, torch.zeros(1, 2, dtype=F64), torch.eye(2, dtype=F64)[None], torch.ones(1, dtype=F64), feas_tol=TOL)
    assert not bool(one.found.any())
    # a zero row that does not hold (0 >= 1)
    Az, bz = A.clone(), b.clone()
    Az[:, 0], bz[:, 0] = 0.0, 1.0
    assert not bool(separable_candidates(Az, bz, mu0, P0, c, feas_tol=TOL).found.any())
    # a row off the axes that the point breaks: y_0 + y_1 >= 5 far above the nominal
    Ab = torch.cat((A, torch.tensor([1.0, 1.0], dtype=F64).expand(60, 1, 2)), 1)
    bb = torch.cat((b, torch.full((60, 1), 5.0, dtype=F64)), 1)
    assert not bool(separable_candidates(Ab, bb, mu0, P0, c, feas_tol=TOL).found.any())
    # two channels with c < 1 couple through the 2-norm: left to the axis-aligned stage
    A2, b2, mu2, P2, c2 = _instances(60, 4, 2, seed=4, c_range=(0.3, 0.9), channels=2, zero_share=0.0)
    two = (A2 != 0).any(1).all(-1)  # both channels carry rows
    assert bool(two.any()) and not bool(separable_candidates(A2, b2, mu2, P2, c2, feas_tol=TOL).found[two].any())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_solver_route_without_derivatives_matches_the_one_with(dtype):
    """Without derivatives the parallel-row stage serves these batches by this closed form first; with them by the
    general stages: the solutions agree, including the instances it leaves (slack, two channels with c < 1, rows
    off the axes that bind), on the unicycle's own rows and on limit rows with a CBF row."""
    batches = [(4, _instances(120, 4, 2, seed=5, c_range=(0.3, 3.0), channels=2, off_axis=0)),
               (5, (lambda u: (u.A, u.b, u.mu0, u.P0, u.c))(unicycle_instances(200, 5, seed=6))),
               (5, (lambda u: (u.A, u.b, u.mu0, u.P0, u.c))(limit_instances(120, 1, seed=7)))]  # fmt: skip
    for J, data in batches:
        sol = NativeSafeDistribution(2, J, form="gaussian", slack_penalty=RHO)
        data = tuple(t.to(dtype) for t in data)
        with torch.no_grad():
            fast = sol(*data)
        slow = sol(*(t.clone().requires_grad_(True) for t in data))
        tol = 1e-9 if dtype == F64 else 2e-5
        for x, y in zip(fast[:3], slow[:3]):
            torch.testing.assert_close(x, y.detach(), rtol=tol, atol=tol)
        assert bool((fast[3] == slow[3]).all())
    # the unicycle's rows all end in the first stage without derivatives
    U = unicycle_instances(200, 5, seed=6)
    with torch.no_grad():
        stage = NativeSafeDistribution(2, 5, form="gaussian", slack_penalty=RHO).stage_of(U.A, U.b, U.mu0, U.P0, U.c)
    assert bool((stage == 0).all())


def test_frozen_gains_take_the_no_derivative_route():
    """``ctrl.requires_grad_(False)``: no input of the programs requires grad, so a call with gradients enabled gives
    the action of a ``torch.no_grad()`` call, without a graph (docs/controllers.md)."""
    from torch_mppi_cbf import MPPICBF, GoalCost, Unicycle
    from torch_mppi_cbf.experiments.fields import cluttered_field

    field = cluttered_field(3)
    x = torch.tensor([*field.start[:2], field.start[2]])
    make = lambda: MPPICBF(Unicycle(), GoalCost(field.goal), field.barrier(), num_samples=32, horizon=6, seed=0)  # noqa: E731
    ref = make()
    with torch.no_grad():
        want = [ref(x) for _ in range(3)]
    frozen = make().requires_grad_(False)
    got = [frozen(x) for _ in range(3)]
    assert not any(u.requires_grad for u in got)
    for u, v in zip(got, want):
        torch.testing.assert_close(u, v, rtol=0, atol=0)


def test_a_row_with_a_nan_entry_is_never_certified():
    """A NaN entry counts as an entry: the row ``[nan, 1]`` is not an axis row, and the stage refuses the
    instance (``torch.sign(nan)`` is 0, so the nonzero pattern must not rest on the sign alone)."""
    import math

    from torch_mppi_cbf.solver.native_separable import separable_candidates

    f64 = torch.float64
    for row in ([math.nan, 1.0], [1.0, math.nan], [math.nan, 0.0]):
        A = torch.tensor([[row, [0.0, 1.0]]], dtype=f64)
        b = torch.tensor([[0.5, -1.0]], dtype=f64)
        r = separable_candidates(A, b, torch.zeros(1, 2, dtype=f64), torch.eye(2, dtype=f64)[None],
                                 torch.tensor([0.7], dtype=f64), feas_tol=1e-9)  # fmt: skip
        assert not bool(r.found.any()), row
