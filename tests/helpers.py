"""Helpers shared by several test modules: the test controller, an autograd double integrator, the
per-instance closeness of solver outputs, one torch thread, loading the scripts under ``scripts/``, and the
cvxpylayers references of instance batches (``tools/instance_suite.py``)."""

from __future__ import annotations

import contextlib
import importlib.util
import runpy
import sys
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import torch

from torch_mppi_cbf.cbf.barriers import Barrier, CircleObstacles
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import ControlAffineDynamics, Unicycle

if TYPE_CHECKING:
    from instance_suite import Batch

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


def cvxpylayers_solution(batch: Batch, form: str, *, rho: float = 1e4) -> tuple[torch.Tensor, ...]:
    """``mean, scale, slack`` of every instance of ``batch`` from the cvxpylayers backend, and the ``(B,)`` mask
    of the instances solved instead by the per-instance reference (``tests/reference.py``).

    SCS at eps 1e-12 sits at the rounding floor of its residuals: on some instances it stops at ``max_iters``
    (the backend then reports them not converged, with a usable or the nominal point), and which instances
    those are depends on how its iterations round on the machine. Those instances are solved again by the
    reference, which tries eps 1e-12, 1e-11, 1e-10 and raises if none converges, so every returned solution
    is one that SCS reports optimal at eps <= 1e-10, whatever the machine.
    """
    import warnings

    from reference import reference_solve
    from torch_mppi_cbf.solver.cvxpylayers_backend import CvxpyLayersSafeDistribution

    _, J, m = batch.A.shape
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # diffcp's "Solved/Inaccurate": those instances are re-solved below
        layer = CvxpyLayersSafeDistribution(m, J, form=form, norm="fro", slack_penalty=rho)
        mean, scale, slack, converged = (t.detach().clone() for t in layer(*batch.args))
    for i in (~converged).nonzero().squeeze(-1).tolist():
        ref = reference_solve(*(t[i].numpy() for t in batch.args[:4]), float(batch.c[i]), form, slack_penalty=rho)
        for out, key in ((mean, "mean"), (scale, "scale"), (slack, "slack")):
            out[i] = torch.as_tensor(ref[key], dtype=out.dtype)
    return mean, scale, slack, ~converged


def solve_against_references(solver, batch: Batch, *, tol: float, count: int, rho: float = 1e4) -> tuple[torch.Tensor, ...]:
    """Solve ``batch`` with the native ``solver`` (no gradient) and check it against the same solver's interior
    point on every instance (within ``tol``) and against :func:`cvxpylayers_solution` on the first ``count``
    (within 1e-6, the cvxpylayers backend's accuracy); returns ``mean, scale, slack, found`` and the interior
    point's ``converged``, for the caller's checks of the stage's claims."""
    with torch.no_grad():
        mean, scale, slack, found = solver(*batch.args)
        im, iP, is_, converged = solver.run_stage("interior point", *batch.args)[:4]
    for x, y in zip((mean, scale, slack), (im, iP, is_)):
        torch.testing.assert_close(x, y, rtol=tol, atol=tol)
    ref = cvxpylayers_solution(batch.select(torch.arange(count)), "gaussian", rho=rho)
    for x, y in zip((mean[:count], scale[:count], slack[:count]), ref[:3]):
        torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-6)
    return mean, scale, slack, found, converged


def scs_converges(solver, A: torch.Tensor, b: torch.Tensor, mu0: torch.Tensor, P0: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """``(B,)`` whether SCS, run alone on each problem with the settings of the cvxpylayers backend ``solver``
    (``SOLVER_ARGS``), reaches its tolerance: diffcp neither raises nor warns ``"Solved/Inaccurate"``.

    Which problems SCS stops short on at eps 1e-12 depends on how its iterations round on the machine; the
    backend's ``converged`` must equal this on every machine (diffcp solves the problems of a batch one by
    one, so a problem alone is solved as in the batch). ``A, b, mu0, P0`` are ``(B, J, m)``, ``(B, J)``,
    ``(B, m)``, ``(B, m, m)``, ``c`` is ``(B,)``.
    """
    from torch_mppi_cbf.solver import cvxpylayers_backend as cb

    A, b, mu0, P0, c = (t.detach().to(torch.float64) for t in (A, b, mu0, P0, c))
    cA = A * (c if solver.form == "gaussian" else c.sqrt())[:, None, None]  # as the backend scales the rows
    flags = []
    with torch.no_grad():
        for i in range(A.shape[0]):
            try:
                _, inaccurate = cb._solve(solver.layer, [t[i : i + 1] for t in (A, cA, b, mu0, P0)], cb.SOLVER_ARGS)
            except Exception:  # noqa: BLE001 - diffcp's SolverError: not converged
                inaccurate = True
            flags.append(not inaccurate)
    return torch.tensor(flags)


def finite_difference_jacobian(fn, x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Central differences of ``fn: (S, n) -> (S, J)`` w.r.t. each state coordinate: ``(S, J, n)``."""
    cols = []
    for i in range(x.shape[-1]):
        e = torch.zeros_like(x)
        e[..., i] = eps
        cols.append((fn(x + e) - fn(x - e)) / (2 * eps))
    return torch.stack(cols, -1)


class AutogradOnly(Barrier):
    """The same ``h`` as ``inner`` with every derivative from the base class's autograd (an independent reference)."""

    def __init__(self, inner):
        super().__init__()
        self.inner, self.num_constraints, self.time_varying = inner, inner.num_constraints, inner.time_varying

    def forward(self, x, t=None):
        return self.inner(x, t)
