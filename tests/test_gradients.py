"""Gradients of the closed loop with respect to alpha and c, checked against finite differences.

A later tuning step differentiates through several control calls, so the test differentiates the sum of
three consecutive actions (nominal sequence kept attached, ``detach_nominal=False``) and compares with
central differences of the same closed loop re-run from scratch (same seed, hence the same noise).
"""

from __future__ import annotations

import pytest
import torch

from helpers import make_controller

from torch_mppi_cbf import MPPICBF, CircleObstacles, ShieldedMPPI

STATES = [(0.0, 0.0, 0.0), (0.1, 0.02, 0.1), (0.2, 0.05, 0.15)]


def _ahead(cls, **kw):
    """``cls`` in float64, heading straight at an obstacle 0.5 m ahead (the CBF rows are active); ``seed=0``
    and ``detach_nominal=False`` unless ``kw`` says otherwise."""
    return make_controller(cls, barrier=CircleObstacles([[1.0, 0.0]], [0.5]), double=True,
                           **{"seed": 0, "detach_nominal": False, **kw})


def _closed_loop(ctrl) -> torch.Tensor:
    return sum(ctrl(torch.tensor(x, dtype=torch.float64))[0] for x in STATES)


@pytest.mark.parametrize("cls", [MPPICBF, ShieldedMPPI])
def test_closed_loop_gradient_matches_finite_differences(cls):
    ctrl = _ahead(cls)
    g_alpha, g_c = torch.autograd.grad(_closed_loop(ctrl), (ctrl.log_alpha, ctrl.log_c))
    assert abs(float(g_alpha)) > 1e-2 and abs(float(g_c)) > 1e-2  # the constraints really are active

    def f(la: float, lc: float) -> float:
        other = _ahead(cls)
        with torch.no_grad():
            other.log_alpha.fill_(la)
            other.log_c.fill_(lc)
            return float(_closed_loop(other))

    la, lc, h = float(ctrl.log_alpha.detach()), float(ctrl.log_c.detach()), 1e-5
    fd_alpha = (f(la + h, lc) - f(la - h, lc)) / (2 * h)
    fd_c = (f(la, lc + h) - f(la, lc - h)) / (2 * h)
    # central differences in float64: truncation O(h^2) and rounding O(eps / h) ~ 1e-10
    assert float(g_alpha) == pytest.approx(fd_alpha, rel=1e-5, abs=1e-7)
    assert float(g_c) == pytest.approx(fd_c, rel=1e-5, abs=1e-7)


def test_detach_nominal_true_allows_a_backward_per_step():
    ctrl = _ahead(MPPICBF, detach_nominal=True)
    for x in STATES:
        u = ctrl(torch.tensor(x, dtype=torch.float64))
        assert ctrl.nominal.grad_fn is None  # nothing carried to the next call
        ctrl.zero_grad()
        u[0].backward()
        assert torch.isfinite(ctrl.log_alpha.grad) and torch.isfinite(ctrl.log_c.grad)


def test_detach_nominal_false_carries_the_graph_across_calls():
    ctrl = _ahead(MPPICBF, detach_nominal=False)
    ctrl(torch.tensor(STATES[0], dtype=torch.float64))
    assert ctrl.nominal.requires_grad and ctrl.nominal.grad_fn is not None


def test_detach_method_allows_truncated_backprop_with_attached_nominal():
    ctrl = _ahead(MPPICBF, detach_nominal=False)
    for x in STATES:
        u = ctrl(torch.tensor(x, dtype=torch.float64))
        ctrl.zero_grad()
        u[0].backward()  # would raise "backward through the graph a second time" without detach_()
        assert torch.isfinite(ctrl.log_alpha.grad)
        ctrl.detach_()
        assert ctrl.nominal.grad_fn is None


@pytest.mark.parametrize("name, value", [("alpha", 1e39), ("alpha", 0.0), ("c", 1e31), ("c", -1.0)])
def test_gains_out_of_range_are_rejected(name, value):
    with pytest.raises(ValueError, match=rf"{name}: expected a finite float > 0 and < 1e\+30"):
        _ahead(MPPICBF, **{name: value})
    ctrl = _ahead(MPPICBF)
    with pytest.raises(ValueError, match=rf"{name}: expected a finite float > 0 and < 1e\+30"):
        setattr(ctrl, name, value)
