"""``lambda_="auto"``: the temperature chosen per call and environment for a target effective sample size."""

from __future__ import annotations

import math

import pytest
import torch

from torch_mppi_cbf import MPPI, MPPICBF, CircleObstacles, GoalCost, Unicycle
from torch_mppi_cbf.controllers.base import auto_temperature

F64 = torch.float64


def _ess(gap, lam):
    w = torch.softmax(-gap / lam, -1)
    return 1.0 / (w * w).sum(-1)


def test_auto_temperature_hits_the_target_effective_sample_size():
    """The returned temperature's weights have the target ESS (to the bisection's precision), for gaps of very
    different scales, and a larger target gives a larger temperature."""
    g = torch.Generator().manual_seed(0)
    gap = torch.rand(6, 80, generator=g, dtype=F64) * torch.tensor([1e-3, 1.0, 10.0, 1e3, 1e5, 3.0], dtype=F64)[:, None]
    gap = gap - gap.amin(-1, keepdim=True)
    for target in (2.0, 8.0, 40.0):
        lam = auto_temperature(gap, target)
        assert lam.shape == (6, 1)
        torch.testing.assert_close(_ess(gap, lam), torch.full((6,), target, dtype=F64), rtol=1e-6, atol=0)
    assert bool((auto_temperature(gap, 40.0) > auto_temperature(gap, 8.0)).all())


def test_auto_temperature_with_non_finite_costs():
    """Infinite gaps weigh nothing: the target is met among the finite ones; a row with one finite cost gets
    ESS 1 and a finite temperature; no NaN."""
    g = torch.Generator().manual_seed(1)
    gap = torch.rand(2, 40, generator=g, dtype=F64) * 5
    gap[0, 20:] = math.inf
    gap[1, 1:] = math.inf
    gap = gap - gap.amin(-1, keepdim=True)
    lam = auto_temperature(gap, 10.0)
    assert bool(torch.isfinite(lam).all())
    ess = _ess(gap, lam)
    assert float(ess[0]) == pytest.approx(10.0, rel=1e-6) and float(ess[1]) == pytest.approx(1.0)


@pytest.mark.parametrize("cls", [MPPI, MPPICBF])
def test_controllers_with_auto_temperature_weigh_at_the_target(cls):
    ctrl = cls(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), num_samples=60, horizon=8,
               lambda_="auto", target_ess=0.25, seed=0).double()  # fmt: skip
    x = torch.zeros(2, 3, dtype=F64)
    for _ in range(2):
        u = ctrl(x)
        assert bool(torch.isfinite(u).all())
        torch.testing.assert_close(ctrl.last.ess, torch.full((2,), 15.0, dtype=F64), rtol=1e-5, atol=0)


@pytest.mark.parametrize("kw, name", [(dict(lambda_="hot"), "lambda_"), (dict(lambda_=0.0), "lambda_"),
                                      (dict(target_ess=0.0), "target_ess"), (dict(target_ess=1.5), "target_ess")])
def test_auto_temperature_options_are_validated(kw, name):
    with pytest.raises(ValueError, match=name):
        MPPI(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), **kw)


def test_cli_takes_lambda_auto_and_the_target(tmp_path):
    import json

    from torch_mppi_cbf.app.cli import main

    out = tmp_path / "run"
    main(["run", "--scenario", "single", "--controller", "mppi", "--samples", "20", "--horizon", "4", "--seeds", "0:1",
          "--max-steps", "2", "--lambda", "auto", "--target-ess", "0.2", "--out", str(out)])
    opts = json.loads((out / "metrics.json").read_text())["config"]["controller_options"]
    assert opts["lambda_"] == {"value": "auto", "source": "flag"} and opts["target_ess"]["value"] == 0.2
    assert main(["run", "--scenario", "single", "--controller", "mppi", "--samples", "20", "--horizon", "4",
                 "--lambda", "hot", "--out", str(tmp_path / "bad")]) == 2  # the usage error of --lambda
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("shape, parts", [((3, 50), 16), ((2, 3000), 4), ((5, 6000), 2)])
def test_auto_temperature_every_grid_size(shape, parts):
    """Whatever grid the batch's size selects (16, 4 or 2 parts per step), the temperature's weights have the
    target ESS (1e-6) and it equals a plain 48-step bisection's (1e-9 relative in ``log lambda``'s bracket)."""
    from torch_mppi_cbf.controllers.base import _temperature_grid

    g = torch.Generator().manual_seed(sum(shape))
    gap = torch.rand(*shape, generator=g, dtype=F64).pow(3) * 50.0
    gap = gap - gap.amin(-1, keepdim=True)
    target = 0.07 * shape[1]
    lam = auto_temperature(gap, target)
    torch.testing.assert_close(_ess(gap, lam), torch.full((shape[0],), target, dtype=F64), rtol=1e-6, atol=0)
    scale = gap.mean(-1, keepdim=True)
    lo, hi = torch.log(scale * 1e-9), torch.log(scale * 1e9)
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        small = _ess(gap, mid.exp()).unsqueeze(-1) < target
        lo, hi = torch.where(small, mid, lo), torch.where(small, hi, mid)
    torch.testing.assert_close(lam.log(), 0.5 * (lo + hi), rtol=0, atol=1e-9 * float((hi - lo).abs().max() * 2**48))
    assert _temperature_grid(gap.numel()) == parts


def test_auto_temperature_huge_gaps_and_leading_dimensions():
    """float32 gaps near its range (``mean * 1e9`` overflows) still give finite weights at the target ESS, and
    any leading dimensions give each row's own temperature (``(..., K) -> (..., 1)``)."""
    g = torch.Generator().manual_seed(3)
    huge = torch.rand(2, 60, generator=g) * 1e30
    huge = huge - huge.amin(-1, keepdim=True)
    lam = auto_temperature(huge, 12.0)
    assert bool(torch.isfinite(lam).all())
    torch.testing.assert_close(_ess(huge.double(), lam.double()), torch.full((2,), 12.0, dtype=F64), rtol=1e-4, atol=0)
    gap = torch.rand(2, 3, 50, generator=g, dtype=F64) * 4.0
    lam = auto_temperature(gap, 9.0)
    assert lam.shape == (2, 3, 1)
    torch.testing.assert_close(lam, torch.stack([auto_temperature(gap[i], 9.0) for i in range(2)]), rtol=0, atol=0)
    torch.testing.assert_close(auto_temperature(gap[0, 0], 9.0), lam[0, 0], rtol=0, atol=0)
