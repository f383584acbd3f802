"""The native interior point's driver (``solver/native_interior_point.py``): the reduced Newton system of its
polish and implicit derivative, and the early exit that drops finished instances from the batch.

References: the full Jacobian ``J_F = [[0, G^T, 0], [G, 0, I], [0, Arw(s), Arw(z)]]`` assembled here column by
column from the Jordan product (``Arw(v) e_i = v o e_i``), and the fixed-budget run of the same method.
"""

from __future__ import annotations

import pytest
import torch
from instance_suite import random_instances

from torch_mppi_cbf.solver import native_interior_point as nip

RHO = 1e4


def _problem(form: str, m: int, J: int, B: int = 40, seed: int = 0):
    bt = random_instances(B, J, m, seed=seed, contradict=0.1, form=form)
    cones = nip._cones(m, J, form)
    G, h, q = nip.build_problem(cones.lay, bt.A, bt.b, bt.mu0, bt.P0, bt.c, RHO)
    start = nip.strictly_feasible_start(cones.lay, bt.A, bt.b, bt.mu0, bt.P0, bt.c, RHO)
    return G, h, q, start, cones


def _arrow(v: torch.Tensor, cones) -> torch.Tensor:
    """``(B, M, M)`` with column ``i`` the Jordan product ``v o e_i``."""
    M = v.shape[-1]
    eye = torch.eye(M, dtype=v.dtype)
    return torch.stack([cones.prod(v, eye[i].expand_as(v)) for i in range(M)], -1)


@pytest.mark.parametrize("form", ["gaussian", "paper"])
def test_reduced_newton_step_equals_the_full_kkt_step(form):
    G, h, q, start, cones = _problem(form, 3, 3)
    with torch.no_grad():
        x, s, z, _ = nip.ipm_solve(G, h, q, start, cones, nip.IPMSettings(8, 1e-10, 1e-11, 1e-8, 0))  # mid-path
    B, M, n = G.shape
    I = torch.eye(M, dtype=G.dtype).expand(B, M, M)
    full = torch.cat([
        torch.cat([G.new_zeros(B, n, n), G.mT, G.new_zeros(B, n, M)], -1),
        torch.cat([G, G.new_zeros(B, M, M), I], -1),
        torch.cat([G.new_zeros(B, M, n), _arrow(s, cones), _arrow(z, cones)], -1)], 1)  # fmt: skip
    F1 = (G.mT @ z.unsqueeze(-1)).squeeze(-1) + q
    F2 = (G @ x.unsqueeze(-1)).squeeze(-1) + s - h
    F3 = cones.prod(s, z)
    d = torch.linalg.solve(full, -torch.cat([F1, F2, F3], -1))
    red = nip._kkt_matrix(G, s, z, cones)
    assert red.shape == (B, n + M, n + M)
    e = torch.linalg.solve(red, nip._newton_rhs(F1, F2, F3, z, cones))
    dx, dz = e[:, :n], e[:, n:]
    ds = -F2 - (G @ dx.unsqueeze(-1)).squeeze(-1)
    scale = 1.0 + d.abs().amax(-1, keepdim=True)
    torch.testing.assert_close(dx / scale, d[:, :n] / scale, atol=1e-9, rtol=0)
    torch.testing.assert_close(dz / scale, d[:, n : n + M] / scale, atol=1e-9, rtol=0)
    torch.testing.assert_close(ds / scale, d[:, n + M :] / scale, atol=1e-9, rtol=0)
    # the determinants agree up to sign: the reduced system is singular exactly where J_F is
    torch.testing.assert_close(torch.linalg.slogdet(red).logabsdet, torch.linalg.slogdet(full).logabsdet, atol=1e-6, rtol=1e-9)


@pytest.mark.parametrize("form,m,J", [("gaussian", 3, 3), ("gaussian", 4, 5), ("paper", 2, 5), ("paper", 3, 2)])
def test_early_exit_drops_finished_instances_and_matches_the_fixed_budget(form, m, J):
    """``check_every > 0``: finished instances leave the batch (the later iterations run on fewer), and every
    instance's point is the one of the full fixed budget to the solver's accuracy, with the same status."""
    G, h, q, start, cones = _problem(form, m, J, B=60, seed=3)
    base = nip.default_settings(torch.float64)
    sizes = []
    raw = cones.nt_scaling

    def counted(s, z):
        sizes.append(s.shape[0])
        return raw(s, z)

    with torch.no_grad():
        ref = nip.ipm_solve(G, h, q, start, cones, nip.IPMSettings(base.max_iter, base.feastol, base.gaptol, base.converged_tol, 0))
        cones.nt_scaling = counted
        try:
            out = nip.ipm_solve(G, h, q, start, cones, nip.default_settings(torch.float64, 4))
        finally:
            del cones.nt_scaling
    assert sizes[0] == G.shape[0] and sizes[-1] < G.shape[0]  # the batch shrank
    assert torch.equal(out[3], ref[3]) and bool(out[3].all())
    for a, b in zip(out[:3], ref[:3]):
        torch.testing.assert_close(a, b, atol=1e-7 * (1.0 + float(b.abs().max())), rtol=0)

