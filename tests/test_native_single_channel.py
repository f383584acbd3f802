"""The single-channel closed form of the native solver (torch_mppi_cbf.solver.native_single_channel) against the
per-instance cvxpy problem and the general parallel-row closed form; the instances it must leave to the other
stages; the solver's route through it (no derivative wanted) against the route without it (derivatives wanted)."""

from __future__ import annotations

import pytest
import torch
from instance_suite import unicycle_instances
from reference import reference_solve

from torch_mppi_cbf.solver.native import NativeSafeDistribution
from torch_mppi_cbf.solver.native_parallel_rows import parallel_rows_candidates
from torch_mppi_cbf.solver.native_single_channel import single_channel_candidates

F64 = torch.float64
RHO = 1e4
TOL = 1e-12


def _instances(n, J, m, *, seed, c_range, zero_share=0.1):
    """Rows ``k_j e_i`` on one random channel per instance (either sign, some zero rows with ``b_j <= 0``), bounds
    around the nominal's margin so that rows on both sides bind or hold."""
    g = torch.Generator().manual_seed(seed)
    ch = torch.randint(0, m, (n,), generator=g)
    k = torch.randn(n, J, generator=g, dtype=F64) * 1.5
    zero = torch.rand(n, J, generator=g) < zero_share
    k = torch.where(zero, 0.0, k)
    A = torch.zeros(n, J, m, dtype=F64)
    A[torch.arange(n), :, ch] = k
    mu0 = 0.3 * torch.randn(n, m, generator=g, dtype=F64)
    P0 = 0.5 * torch.eye(m, dtype=F64) + 0.2 * torch.randn(n, m, m, generator=g, dtype=F64)
    lo, hi = c_range
    c = lo + (hi - lo) * torch.rand(n, generator=g, dtype=F64)
    y0 = mu0[torch.arange(n), ch]
    r0 = P0[torch.arange(n), ch].norm(dim=-1)
    gap = 1.6 * torch.rand(n, J, generator=g, dtype=F64) - 1.2  # > 0: the row misses at the nominal
    b = k * y0[:, None] - c[:, None] * k.abs() * r0[:, None] + gap * k.abs()
    b = torch.where(zero, -torch.rand(n, J, generator=g, dtype=F64), b)
    return A, b, mu0, P0, c


def _objective(mean, scale, mu0, P0):
    return (mean - mu0).abs().sum(-1) + (scale - P0).flatten(1).norm(dim=-1)


def _feasible(A, b, mean, scale, c, tol=1e-9):
    margin = (A @ mean.unsqueeze(-1)).squeeze(-1) - b - c[:, None] * (A @ scale).norm(dim=-1)
    return (margin >= -tol * (1.0 + b.abs())).all(-1)


@pytest.mark.parametrize("c_range", [(1.2, 3.0), (0.3, 0.9)], ids=["scale first", "mean first"])
def test_optimum_against_per_instance_cvxpy(c_range):
    A, b, mu0, P0, c = _instances(16, 3, 2, seed=1, c_range=c_range)
    one = single_channel_candidates(A, b, mu0, P0, c, feas_tol=TOL)
    assert int(one.found.sum()) >= 10  # most hold together without slack
    assert bool(_feasible(A, b, one.mean, one.scale, c)[one.found].all())
    value = _objective(one.mean, one.scale, mu0, P0)
    for i in one.found.nonzero().squeeze(-1).tolist():
        ref = reference_solve(A[i].numpy(), b[i].numpy(), mu0[i].numpy(), P0[i].numpy(), float(c[i]), "gaussian", slack_penalty=RHO)
        assert abs(float(value[i]) - ref["value"]) <= 1e-6 * (1.0 + abs(ref["value"])), (i, float(value[i]), ref["value"])
        torch.testing.assert_close(one.mean[i], torch.as_tensor(ref["mean"]), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(one.scale[i], torch.as_tensor(ref["scale"]), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("m", [2, 3])
@pytest.mark.parametrize("J", [1, 4, 12])
def test_agrees_with_the_general_parallel_row_closed_form(m, J):
    A, b, mu0, P0, c = _instances(400, J, m, seed=2 + J, c_range=(0.3, 3.0))
    one = single_channel_candidates(A, b, mu0, P0, c, feas_tol=TOL)
    ref = parallel_rows_candidates(A, b, mu0, P0, c, form="gaussian", rho=RHO, feas_tol=TOL, par_tol=1e-9, max_rows=J)
    ok = one.found
    assert float(ok.double().mean()) > 0.5
    assert bool(ref.found[ok].all()) and bool((ref.slack[ok] <= 1e-9).all())  # certified there too, no slack
    torch.testing.assert_close(one.mean[ok], ref.mean[ok], rtol=0, atol=1e-9)
    torch.testing.assert_close(one.scale[ok], ref.scale[ok], rtol=0, atol=1e-9)
    # where it refuses, the program needs slack (contradicting rows) or a zero row with b_j > 0
    assert bool((ref.slack[~ok].sum(-1) > 0).all())


def test_refuses_what_it_does_not_cover():
    A, b, mu0, P0, c = _instances(50, 3, 2, seed=3, c_range=(0.5, 2.0), zero_share=0.0)
    base = single_channel_candidates(A, b, mu0, P0, c, feas_tol=TOL).found
    # a row off the channel: two channels (none of the batch: None, the caller's cue; half of it: those refused)
    A2 = A.clone()
    A2[:, 1, :] = A2[:, 1, :].flip(-1) + 0.3
    assert single_channel_candidates(A2, b, mu0, P0, c, feas_tol=TOL) is None
    A2[25:] = A[25:]
    half = single_channel_candidates(A2, b, mu0, P0, c, feas_tol=TOL).found
    assert not bool(half[:25].any()) and bool((half[25:] == base[25:]).all())
    # contradicting rows: y >= 1 and y <= -1 on the same channel
    Ac = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]], dtype=F64)
    bc = torch.tensor([[1.0, 1.0]], dtype=F64)
    one = single_channel_candidates(Ac, bc, torch.zeros(1, 2, dtype=F64), torch.eye(2, dtype=F64)[None], torch.ones(1, dtype=F64), feas_tol=TOL)
    assert not bool(one.found.any())
    # a zero row that does not hold (0 >= 1)
    bz = b.clone()
    Az = A.clone()
    Az[:, 0] = 0.0
    bz[:, 0] = 1.0
    assert not bool(single_channel_candidates(Az, bz, mu0, P0, c, feas_tol=TOL).found.any())
    assert bool(base.any())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_solver_route_without_derivatives_matches_the_one_with(dtype):
    """Without derivatives the parallel-row stage serves single-channel batches by this closed form; with them by
    the general closed form and the later stages: the solutions agree, including the instances it leaves (slack,
    two channels) and the unicycle's own rows."""
    A, b, mu0, P0, c = _instances(120, 4, 2, seed=4, c_range=(0.3, 3.0))
    A[:10, 2] = torch.tensor([0.4, -0.7], dtype=F64)  # ten instances with a row off the channel
    U = unicycle_instances(200, 5, seed=5)
    solver = NativeSafeDistribution(2, 4, form="gaussian", slack_penalty=RHO)
    usolver = NativeSafeDistribution(2, 5, form="gaussian", slack_penalty=RHO)
    for sol, data in ((solver, (A, b, mu0, P0, c)), (usolver, (U.A, U.b, U.mu0, U.P0, U.c))):
        data = tuple(t.to(dtype) for t in data)
        with torch.no_grad():
            fast = sol(*data)
        tracked = tuple(t.clone().requires_grad_(True) for t in data)
        slow = sol(*tracked)
        tol = 1e-9 if dtype == F64 else 2e-5
        for x, y in zip(fast[:3], slow[:3]):
            torch.testing.assert_close(x, y.detach(), rtol=tol, atol=tol)
        assert bool((fast[3] == slow[3]).all())
    # the unicycle's rows all end in the first stage without derivatives
    with torch.no_grad():
        stage = usolver.stage_of(U.A, U.b, U.mu0, U.P0, U.c)
    assert bool((stage == 0).all())
