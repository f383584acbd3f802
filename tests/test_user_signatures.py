"""User code written with fewer arguments than the library passes (a time-invariant barrier ``forward(self, x)``,
a cost ``forward(self, x, u)``) runs, and gives the actions of the same code written with the full signature;
code that needs more arguments than the library passes is refused at construction, saying what to write."""

import pytest
import torch

from torch_mppi_cbf import MPPI, MPPICBF, Barrier, BarrierUnion, CircleObstacles, FilteredMPPI, GoalCost, ShieldedMPPI
from torch_mppi_cbf.costs import FunctionCost
from torch_mppi_cbf.dynamics import ControlAffineDynamics, FunctionDynamics, Unicycle

CENTER, RADIUS = (1.2, 1.0), 0.4


def _disc(x):
    d = x[..., :2] - torch.tensor(CENTER, dtype=x.dtype)
    return ((d * d).sum(-1) - RADIUS**2).unsqueeze(-1)


class DiscWithTime(Barrier):
    """The reference: the full signature, ignoring ``t``."""

    num_constraints = 1

    def forward(self, x, t=None):
        return _disc(x)


class DiscNoTime(Barrier):
    """A time-invariant barrier as the first release documented it: ``forward(self, x)``."""

    num_constraints = 1

    def forward(self, x):
        return _disc(x)


class DiscTimeRequired(Barrier):
    num_constraints = 1

    def forward(self, x, t):
        return _disc(x)


class DiscTimeKeyword(Barrier):
    num_constraints = 1

    def forward(self, x, *, t=None):
        return _disc(x)


class GoalNoDynamics(torch.nn.Module):
    """A cost module written ``forward(self, x, u)``: the unicycle's goal cost without the model argument."""

    def __init__(self):
        super().__init__()
        self.goal = GoalCost(torch.tensor([2.5, 2.0]))

    def forward(self, x, u):
        return self.goal(x, u, Unicycle())


class GoalWithDynamics(GoalNoDynamics):
    def forward(self, x, u, dynamics):
        return self.goal(x, u, Unicycle())


def _episode(cls, barrier, cost, steps=4, **kw):
    ctrl = cls(Unicycle(), cost, barrier, num_samples=16, horizon=5, seed=3, **kw)
    x, actions = torch.tensor([0.0, 0.0, 0.6]), []
    for _ in range(steps):
        u = ctrl(x)
        actions.append(u)
        x = ctrl.dynamics.step(x, u)
    return torch.stack(actions)


CONTROLLERS = [MPPI, ShieldedMPPI, MPPICBF, FilteredMPPI]


@pytest.mark.parametrize("cls", CONTROLLERS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("variant", [DiscNoTime, DiscTimeRequired, DiscTimeKeyword], ids=lambda c: c.__name__)
def test_barrier_written_without_t_gives_the_actions_of_the_full_signature(cls, variant):
    cost = GoalCost(torch.tensor([2.5, 2.0]))
    want = _episode(cls, DiscWithTime(), cost)
    got = _episode(cls, variant(), cost)
    assert torch.isfinite(want).all() and want.abs().sum() > 0
    assert torch.equal(got, want)
    # in a union with a library barrier, as a part
    circle = CircleObstacles([[2.0, 0.3]], [0.3])
    assert torch.equal(_episode(cls, BarrierUnion([variant(), circle]), cost),
                       _episode(cls, BarrierUnion([DiscWithTime(), circle]), cost))


def test_adapted_barrier_methods_accept_the_library_calls():
    x = torch.tensor([[0.0, 0.0, 0.5], [1.0, 2.0, 0.0]])
    ref = DiscWithTime()
    for b in (DiscNoTime(), DiscTimeRequired(), DiscTimeKeyword()):
        for h in (b(x), b(x, 0.5), b(x, t=0.5)):
            assert torch.equal(h, ref(x))
        assert torch.equal(b.jacobian(x, 0.5)[1], ref.jacobian(x)[1])
        assert torch.equal(b.lie_derivatives(x, Unicycle(), 0.5)[2], ref.lie_derivatives(x, Unicycle())[2])
    assert DiscNoTime.ignores_time == {"forward"} and not DiscTimeRequired.ignores_time


@pytest.mark.parametrize("cls", [MPPI, MPPICBF], ids=lambda c: c.__name__)
def test_cost_written_without_dynamics_gives_the_actions_of_the_full_signature(cls):
    want = _episode(cls, DiscWithTime(), GoalWithDynamics())
    assert torch.equal(_episode(cls, DiscWithTime(), GoalNoDynamics()), want)
    # plain functions of (x, u) and of (x, u, dynamics)
    goal = GoalNoDynamics()
    assert torch.equal(_episode(cls, DiscWithTime(), lambda x, u: goal(x, u)), want)
    assert torch.equal(_episode(cls, DiscWithTime(), lambda x, u, dynamics: goal(x, u)), want)


def test_cost_module_without_dynamics_is_wrapped_and_moves_with_the_controller():
    ctrl = MPPI(Unicycle(), GoalNoDynamics(), DiscNoTime(), num_samples=8, horizon=3)
    assert isinstance(ctrl.cost, FunctionCost) and isinstance(ctrl.cost.fn, GoalNoDynamics)
    assert ctrl.double().cost.fn.goal.goal.dtype == torch.float64


class _Model(ControlAffineDynamics):
    def __init__(self):
        super().__init__(3, 2, 0.05)

    def G(self, x):  # noqa: N802
        return Unicycle().G(x)

    def speed(self, x, u):
        return u[..., 0]


def test_dynamics_written_with_the_library_signature_runs_like_the_library_model():
    class Drift(_Model):
        def f(self, x):
            return torch.zeros_like(x)

    cost = GoalCost(torch.tensor([2.5, 2.0]))
    ctrl = MPPICBF(Drift(), cost, DiscNoTime(), num_samples=16, horizon=4, seed=0)
    u = ctrl(torch.tensor([0.0, 0.0, 0.6]))
    assert u.shape == (2,) and torch.isfinite(u).all()


def test_signatures_that_need_more_than_the_library_passes_are_refused_at_construction():
    class TwoTimes(Barrier):
        num_constraints = 1

        def forward(self, x, t, s):
            return _disc(x)

    with pytest.raises(ValueError, match=r"^barrier: TwoTimes\.forward\(self, x, t, s\) does not take the library's call "
                       r"forward\(x, t\); write `def forward\(self, x, t=None\)`, or `def forward\(self, x\)` for a "
                       r"time-invariant barrier$"):
        TwoTimes()

    class Moving(DiscNoTime):
        time_varying = True

    with pytest.raises(ValueError, match=r"^barrier: Moving is time_varying but Moving\.forward take\(s\) no time t; "
                       r"write `def forward\(self, x, t=None\)`"):
        MPPICBF(Unicycle(), GoalCost(torch.tensor([2.5, 2.0])), Moving(), num_samples=8, horizon=3)
    with pytest.raises(ValueError, match=r"^barriers\[1\]: Moving is time_varying"):
        BarrierUnion([DiscWithTime(), Moving()])

    class FourArgCost(torch.nn.Module):
        def forward(self, x, u, dynamics, weights):
            return x.sum(-1)

    with pytest.raises(ValueError, match=r"^cost: FourArgCost\(x, u, dynamics, weights\) does not take the library's "
                       r"call cost\(x, u\) or cost\(x, u, dynamics\); write"):
        MPPI(Unicycle(), FourArgCost(), DiscNoTime(), num_samples=8, horizon=3)

    class TimedModel(_Model):
        def f(self, x, t):
            return torch.zeros_like(x)

    with pytest.raises(ValueError, match=r"^dynamics: TimedModel\.f\(self, x, t\) does not take the library's call "
                       r"f\(x\) \(a model does not depend on the time\); write `def f\(self, x\)`$"):
        TimedModel()
    with pytest.raises(ValueError, match=r"^step: <lambda>\(x, u, t\) does not take the library's call step\(x, u\)"):
        FunctionDynamics(lambda x, u, t: x, 3, 2, 0.05)
