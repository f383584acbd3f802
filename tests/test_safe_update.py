"""``safe_update``: the update law weighs only the samples whose first control keeps the barrier rows.

References: the CBF condition of the unicycle and a circle written out here (``h = ||p - o||^2 - r^2``,
``L_g h u = 2 (p - o)^T (cos th, sin th) v >= -alpha h``), not the controller's rows, and the softmax of the
recorded costs.
"""

from __future__ import annotations

import math

import pytest
import torch

from torch_mppi_cbf import MPPICBF
from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import Unicycle

F64 = torch.float64
CENTRE, RADIUS, ALPHA = (2.0, 0.9), 0.5, 5.0


def _ctrl(**kw):
    opts = dict(num_samples=200, horizon=10, seed=0, delta=0.3, noise_sigma=[[4.0, 0.0], [0.0, 1.0]], u_init=[2.0, 0.0],
                alpha=ALPHA)
    opts.update(kw)
    return MPPICBF(Unicycle(), GoalCost([4.0, 0.9]), CircleObstacles([CENTRE], [RADIUS]), **opts).double()


def _condition(x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``L_g h v + alpha h`` (>= 0: the condition holds) for controls ``v (..., 2)`` at the state ``x (3,)``."""
    d = x[:2] - torch.tensor(CENTRE, dtype=F64)
    h = d.square().sum() - RADIUS**2
    return 2.0 * (d[0] * torch.cos(x[2]) + d[1] * torch.sin(x[2])) * v[..., 0] + ALPHA * h


@pytest.mark.parametrize("objective", ["floor", "explore", "paper"])
def test_samples_that_break_the_first_row_get_no_weight_and_the_action_keeps_it(objective):
    """Heading at the circle 0.1 m away with ``delta = 0.3``: many samples' first controls break the condition.
    With ``safe_update`` their weights are exactly 0 and the action satisfies the condition; without it they
    carry weight."""
    x = torch.tensor([1.4, 0.9, 0.0], dtype=F64)
    weights = {}
    for safe in (True, False):
        ctrl = _ctrl(objective=objective, safe_update=safe)
        u = ctrl(x).detach()
        last = ctrl.last
        v0 = ctrl.u_init + last.perturbations[:, 0].detach()  # first applied controls (the nominal is u_init)
        broken = _condition(x, v0) < -1e-9
        assert 0 < int(broken.sum()) < ctrl.num_samples  # the case claimed
        weights[safe] = float(last.weights.detach()[broken].sum())
        if safe:
            assert weights[safe] == 0.0
            assert float(_condition(x, u)) >= -1e-9
            S = last.costs.detach()  # the recorded costs are the rollout's: the screened ones are not inf
            assert bool(torch.isfinite(S).all())
            ref = torch.softmax(-(torch.where(broken, math.inf, S) - S[~broken].min()), 0)
            torch.testing.assert_close(last.weights.detach(), ref, rtol=1e-9, atol=1e-12)
    assert weights[False] > 0.0  # without it they keep a (possibly tiny) weight


def test_where_no_sample_keeps_the_rows_every_sample_is_weighed():
    """Inside the circle the condition asks for more than any sample does: the update weighs all of them (the
    softmax of the recorded costs) and the action is finite."""
    x = torch.tensor([2.0, 0.7, 0.0], dtype=F64)  # 0.2 m from the centre, heading along the x axis
    ctrl = _ctrl(delta=0.002, noise_sigma=[[0.01, 0.0], [0.0, 0.01]], u_init=[0.0, 0.0])
    u = ctrl(x)
    last = ctrl.last
    v0 = last.perturbations[:, 0].detach()
    assert bool((_condition(x, v0) < -1e-9).all())
    S = last.costs.detach()
    torch.testing.assert_close(last.weights.detach(), torch.softmax(-(S - S.min()), 0), rtol=1e-9, atol=1e-12)
    assert bool(torch.isfinite(u).all())


def test_safe_update_is_validated():
    with pytest.raises(ValueError, match="safe_update"):
        _ctrl(safe_update=1)
    assert _ctrl().safe_update is True
