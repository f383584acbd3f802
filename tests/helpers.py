"""Helpers shared by several test modules: the test controller, an autograd double integrator, the
row-wise closeness of solver outputs, one torch thread, and loading the scripts under ``scripts/``."""

from __future__ import annotations

import contextlib
import importlib.util
import runpy
import sys
from pathlib import Path
from types import ModuleType

import torch

from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import ControlAffineDynamics, Unicycle

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def make_controller(cls, K=32, T=8, barrier=None, dyn=None, *, double=False, **kw):
    """``cls(dyn, GoalCost([4, 4]), barrier, num_samples=K, horizon=T, **kw)``, in float64 where ``double``.

    ``dyn`` defaults to a :class:`Unicycle`, ``barrier`` to one circle of radius 0.5 at ``(2.2, 2.0)``,
    both built per call (``.double()`` converts modules in place)."""
    barrier = barrier or CircleObstacles([[2.2, 2.0]], [0.5])
    ctrl = cls(dyn or Unicycle(), GoalCost([4.0, 4.0]), barrier, num_samples=K, horizon=T, **kw)
    return ctrl.double() if double else ctrl


class AutogradDoubleIntegrator(ControlAffineDynamics):
    """``x = (p, v)``, ``u`` = acceleration: position barriers have relative degree two. Only ``f`` and ``G``
    are written out: the drift Jacobian comes from the base class's autograd, a reference independent of
    :class:`~torch_mppi_cbf.dynamics.DoubleIntegrator2D`'s analytic one. The speed is ``||v||``."""

    def __init__(self):
        super().__init__(4, 2, 0.05)

    def f(self, x):
        return torch.cat((x[..., 2:], torch.zeros_like(x[..., 2:])), -1)

    def G(self, x):  # noqa: N802
        z, e = torch.zeros(2, 2, dtype=x.dtype), torch.eye(2, dtype=x.dtype)
        return torch.cat((z, e), 0).expand(*x.shape[:-1], 4, 2)

    def speed(self, x, u):
        return torch.linalg.vector_norm(x[..., 2:], dim=-1)


def close_per_instance(x: torch.Tensor, y: torch.Tensor, tol: float) -> torch.Tensor:
    """``(B,)`` every entry of instance ``i`` within ``tol (1 + |y|)``."""
    return ((x - y).abs() <= tol * (1.0 + y.abs())).reshape(x.shape[0], -1).all(-1)


@contextlib.contextmanager
def one_torch_thread():
    """One torch thread inside, the previous count restored after: a control step is many small ops, which
    extra threads slow down."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def run_script(name: str, run_name: str = "script_under_test") -> dict:
    """The globals of ``scripts/<name>`` run as module ``run_name`` (its ``__main__`` block does not run)."""
    return runpy.run_path(str(SCRIPTS / name), run_name=run_name)


def import_script(name: str) -> ModuleType:
    """``scripts/<name>`` imported as the module of its stem, registered in ``sys.modules`` (dataclasses
    resolve their module by name)."""
    stem = Path(name).stem
    spec = importlib.util.spec_from_file_location(stem, SCRIPTS / name)
    module = importlib.util.module_from_spec(spec)
    sys.modules[stem] = module
    spec.loader.exec_module(module)
    return module
