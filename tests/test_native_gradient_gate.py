"""The native solver's derivatives on batches routed through several stages: finite, and the derivative of
the point each instance keeps (against central finite differences of the solver itself, float64, whose values
the other tests check against cvxpy).

What it guards, in all three drivers where it applies:
- no nan derivative with respect to ``A``, ``b``, ``P0`` and ``c``: the zero gradient of a point a stage
  computed and the driver discarded must not meet an infinite local derivative of that stage's arithmetic
  (:class:`~torch_mppi_cbf.solver.native_common.GradientGate`); about 1 % of random gaussian-form instances
  without the gate;
- the interior point's derivative where its KKT system is singular (programs with slack whose scale collapses
  to zero: a fifth of the ``m = 2, J = 5`` batch), by its least-squares step;
- the scale-only stage's derivative where a row's spread has nearly collapsed (its derivative step regularised
  per row) and after its multipliers are converged (the full Newton budget with a derivative wanted).
"""

from __future__ import annotations

import pytest
import torch
from instance_suite import random_instances

from torch_mppi_cbf.solver.native import NativeSafeDistribution
from torch_mppi_cbf.solver.native_common import GradientGate

RHO = 1e4
F64 = torch.float64
# (m, J, seed): random gaussian-form families whose batches of 300 reach every stage, the interior point included
FAMILIES = [(2, 2, 0), (2, 5, 1), (2, 8, 1), (3, 3, 0), (4, 3, 1)]


def _batch(m: int, J: int, seed: int, B: int = 300):
    return random_instances(B, J, m, seed=seed, form="gaussian", contradict=0.1, violated=(0, min(J, 3)))


def _weights(batch, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    B, J, m = batch.A.shape
    return [torch.randn(shape, generator=g, dtype=F64) for shape in ((B, m), (B, m, m), (B, J))]


def _functional(solver, weights, args) -> torch.Tensor:
    """``(B,)`` a fixed random linear functional of each instance's solution ``(mean, scale, slack)``."""
    out = solver(*args)
    return sum((o * w).flatten(1).sum(-1) for o, w in zip(out[:3], weights))


@pytest.mark.parametrize("fallback", ["compact", "dense", "bounded"])
@pytest.mark.parametrize("family", FAMILIES, ids=lambda f: f"m{f[0]}-J{f[1]}-s{f[2]}")
def test_derivatives_are_finite_and_match_finite_differences(family, fallback):
    m, J, seed = family
    batch = _batch(m, J, seed)
    B = len(batch)
    # bounded: a buffer the size of the batch, so every instance gets its exact point (the capacity's cut-off
    # is tested below)
    solver = NativeSafeDistribution(m, J, form="gaussian", slack_penalty=RHO, fallback=fallback, capacity=B)
    w = _weights(batch)
    args = [t.clone().requires_grad_(True) for t in batch.args]
    grads = torch.autograd.grad(_functional(solver, w, args).sum(), args)
    finite = torch.stack([torch.isfinite(g.reshape(B, -1)).all(-1) for g in grads]).all(0)
    assert bool(finite.all()), f"non-finite derivatives at instances {(~finite).nonzero().squeeze(-1).tolist()}"

    # directional derivative along a random direction of all five inputs, per instance
    g = torch.Generator().manual_seed(2)
    D = [torch.randn(t.shape, generator=g, dtype=F64) for t in batch.args]
    D[4] = 0.1 * D[4]
    h = 1e-6
    with torch.no_grad():
        f0 = _functional(solver, w, batch.args)
        fp = _functional(solver, w, [t + h * d for t, d in zip(batch.args, D)])
        fm = _functional(solver, w, [t - h * d for t, d in zip(batch.args, D)])
    analytic = sum((gr * d).reshape(B, -1).sum(-1) for gr, d in zip(grads, D))
    central = (fp - fm) / (2 * h)
    # the solution is piecewise smooth: where the active set changes within h the two one-sided quotients
    # differ, and no derivative exists; compare elsewhere
    smooth = ((fp - f0) / h - (f0 - fm) / h).abs() <= 1e-4 * (1.0 + central.abs())
    assert int(smooth.sum()) >= 0.95 * B
    err = (analytic - central).abs() / (1.0 + central.abs())
    assert float(err[smooth].max()) < 1e-5


def test_bounded_with_a_small_buffer_has_finite_derivatives():
    """Instances beyond the interior point's buffer keep the best closed-form point; their derivative is that
    point's, finite."""
    batch = _batch(3, 3, 0)
    solver = NativeSafeDistribution(3, 3, form="gaussian", slack_penalty=RHO, fallback="bounded", capacity=8)
    args = [t.clone().requires_grad_(True) for t in batch.args]
    grads = torch.autograd.grad(_functional(solver, _weights(batch), args).sum(), args)
    assert all(bool(torch.isfinite(gr).all()) for gr in grads)


def test_gate_passes_the_kept_instances_and_zeros_the_rest():
    x = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], requires_grad=True)
    y = torch.tensor([0.0, 1.0, 2.0], requires_grad=True)
    gate = GradientGate()
    gx, gy = gate((x, y))
    assert torch.equal(gx, x) and torch.equal(gy, y)
    # a derivative that is nan at the discarded instance 1 (0 * inf)
    loss = (gx * torch.tensor([[1.0], [float("inf")], [2.0]]) * torch.tensor([[1.0], [0.0], [1.0]])).sum() + (3 * gy).sum()
    gate.keep = torch.tensor([True, False, True])
    loss.backward()
    assert torch.equal(x.grad, torch.tensor([[1.0, 1.0], [0.0, 0.0], [2.0, 2.0]]))
    assert torch.equal(y.grad, torch.tensor([3.0, 0.0, 3.0]))
    # without a mask the gate is the identity in both directions
    z = torch.ones(2, requires_grad=True)
    (GradientGate()((z,))[0] * 2).sum().backward()
    assert torch.equal(z.grad, torch.tensor([2.0, 2.0]))
    # a tensor that does not require grad passes as it is (the stages read requires_grad to pick their
    # derivative: the parallel-row stage would send the unicycle's programs on when only b requires it)
    a, w = torch.ones(3, 2), torch.ones(3, requires_grad=True)
    ga, gw = GradientGate()((a, w))
    assert ga is a and not ga.requires_grad and gw.requires_grad
