"""The ``num_threads`` option: each call runs with that many intra-op threads and restores the caller's count."""

from __future__ import annotations

import pytest
import torch

from helpers import make_controller, run_script
from instance_suite import random_instances
from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.controllers import MPPI, MPPICBF, FilteredMPPI, ShieldedMPPI
from torch_mppi_cbf.controllers.base import intra_op_threads
from torch_mppi_cbf.solver.native import NativeSafeDistribution
from torch_mppi_cbf.threads import lapack
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import Unicycle

CONTROLLERS = (MPPI, ShieldedMPPI, MPPICBF, FilteredMPPI)


class _Recording(GoalCost):
    """A goal cost that records ``torch.get_num_threads()`` at each evaluation and raises on demand."""

    def __init__(self):
        super().__init__([4.0, 4.0])
        self.seen, self.fail = [], False

    def forward(self, x, u, dynamics):
        self.seen.append(torch.get_num_threads())
        if self.fail:
            raise RuntimeError("cost failed")
        return super().forward(x, u, dynamics)


@pytest.fixture
def caller_threads():
    """The caller runs torch with 3 intra-op threads (any count other than 1); restored after the test."""
    old = torch.get_num_threads()
    torch.set_num_threads(3)
    yield 3
    torch.set_num_threads(old)


@pytest.mark.parametrize("cls", CONTROLLERS)
def test_the_call_runs_with_num_threads_and_restores_the_callers_count(cls, caller_threads):
    cost = _Recording()
    ctrl = cls(Unicycle(), cost, CircleObstacles([[2.2, 2.0]], [0.5]), num_samples=8, horizon=3, seed=0)
    assert ctrl.num_threads == 1
    ctrl(torch.tensor([0.0, 0.0, 0.0]))
    assert cost.seen and set(cost.seen) == {1}
    assert torch.get_num_threads() == caller_threads
    cost.fail, cost.seen[:] = True, []
    with pytest.raises(RuntimeError, match="cost failed"):
        ctrl(torch.tensor([0.0, 0.0, 0.0]))
    assert cost.seen == [1] and torch.get_num_threads() == caller_threads  # restored on the exception too
    untouched = cls(ctrl.dynamics, _Recording(), ctrl.barrier, num_samples=8, horizon=3, seed=0, num_threads=None)
    untouched(torch.tensor([0.0, 0.0, 0.0]))
    assert set(untouched.cost.seen) == {caller_threads} and torch.get_num_threads() == caller_threads
    two = cls(ctrl.dynamics, _Recording(), ctrl.barrier, num_samples=8, horizon=3, seed=0, num_threads=2)
    two(torch.tensor([0.0, 0.0, 0.0]))
    assert set(two.cost.seen) == {2} and torch.get_num_threads() == caller_threads


@pytest.mark.parametrize("cls", CONTROLLERS)
def test_results_do_not_depend_on_the_thread_setting(cls, caller_threads):
    """Same seed, same states: the actions and nominal sequences of ``num_threads=1`` and ``None`` (the
    caller's 3 threads) agree over a few calls (float64, to rounding)."""
    a = make_controller(cls, K=64, T=6, double=True, seed=5)
    b = make_controller(cls, K=64, T=6, double=True, seed=5, num_threads=None)
    assert (a.num_threads, b.num_threads) == (1, None)
    x = torch.tensor([0.3, -0.2, 0.4], dtype=torch.float64)
    for _ in range(3):
        torch.testing.assert_close(a(x), b(x), rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(a.nominal, b.nominal, rtol=1e-10, atol=1e-12)


def test_intra_op_threads_switches_only_where_asked(caller_threads):
    with intra_op_threads(1, torch.device("cpu")):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == caller_threads
    for n, device in ((None, "cpu"), (1, "cuda"), (1, "meta"), (caller_threads, "cpu")):
        with intra_op_threads(n, torch.device(device)):
            assert torch.get_num_threads() == caller_threads
    with pytest.raises(ValueError, match="boom"):
        with intra_op_threads(2, torch.device("cpu")):
            assert torch.get_num_threads() == 2
            raise ValueError("boom")
    assert torch.get_num_threads() == caller_threads


def test_lapack_calls_trace_into_one_graph():
    """Under ``torch.compile(fullgraph=True)`` the thread switch around a LAPACK call is left out of the graph
    (``torch.get_num_threads`` would break it: the native solver could not be compiled whole); the compiled
    function's result is the eager one."""

    def f(A, b):
        return lapack(torch.linalg.solve_ex, A, b)[0] * 2.0

    A = torch.eye(3).expand(4, 3, 3) * torch.arange(1.0, 5.0)[:, None, None] + 0.1
    b = torch.ones(4, 3, 1)
    torch.testing.assert_close(torch.compile(f, fullgraph=True, backend="eager")(A, b), f(A, b))


@pytest.mark.parametrize("bad, got", [(0, "0"), (-2, "-2"), (1.5, "1.5"), (True, "True"), ("2", "'2'")])
def test_invalid_num_threads_is_refused_naming_the_option(bad, got):
    with pytest.raises(ValueError, match=f"^num_threads: expected a positive int or None, got {got}$"):
        make_controller(MPPI, num_threads=bad)


def test_bench_threads_quick_runs(caller_threads):
    """The benchmark's quick mode runs every controller and variant, idle and loaded, and restores the threads."""
    results = run_script("bench_threads.py")["main"](["--quick", "--no-write", "--load", "1"])
    assert set(results) == {"idle", "loaded"}
    for r in results.values():
        assert len(r) == 3 * 4 and all(v > 0 for v in r.values())
    assert torch.get_num_threads() == caller_threads


def test_solver_does_not_depend_on_the_callers_threads(caller_threads):
    """The interior point's factorisations run with one thread (``torch_mppi_cbf.threads.lapack``): its solution
    with the caller's three threads equals the one-thread solution (with torch 2.13.0's batched LU on three
    threads, MKL reported DLASWP errors here and the solution moved by 3e-8), and the caller's count is kept."""
    batch = random_instances(48, 40, 2, seed=3, violated=(2, 3))
    solver = NativeSafeDistribution(2, 40, form="gaussian", slack_penalty=1e4)
    with torch.no_grad():
        many = solver.run_stage("interior point", *batch.args)
        assert torch.get_num_threads() == caller_threads
        torch.set_num_threads(1)
        one = solver.run_stage("interior point", *batch.args)
    for x, y in zip(many[:3], one[:3]):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)
    seen = []
    torch.set_num_threads(caller_threads)
    lapack(lambda A: seen.append(torch.get_num_threads()), torch.eye(2))
    assert seen == [1] and torch.get_num_threads() == caller_threads
