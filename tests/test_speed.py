"""The shared horizon loop: cost accumulated in the loop, the ``compile`` option, the memory check.

``torch.compile`` itself takes minutes on a small CPU: the checks that really compile run only with
``TORCH_MPPI_CBF_COMPILE=1`` (as in ``tests/test_solver_mix.py``); the fast tests run the compiled code
path (the step with its cost inside, the solver's ``fallback="bounded"``) with ``torch.compile`` replaced
by the identity, which is what the compiled graph computes.
"""

from __future__ import annotations

import math
import os

import pytest
import torch

from helpers import make_controller, run_script

import torch_mppi_cbf.controllers.base as base
import torch_mppi_cbf.controllers.options as options
from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.controllers import MPPI, MPPICBF, FilteredMPPI, ShieldedMPPI
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import Unicycle
from torch_mppi_cbf.solver.safe_distribution import Status

D = torch.float64
ALL = (MPPI, ShieldedMPPI, MPPICBF, FilteredMPPI)
NEAR = torch.tensor([1.6, 1.6, math.atan2(0.4, 0.6)], dtype=D)


def _cluttered(cls, K=24, T=6, barrier=None, **kw):
    """``cls`` in float64 for the unicycle; ``barrier`` defaults to three circles around the way to the goal."""
    barrier = barrier or CircleObstacles([[2.2, 2.0], [1.0, 2.5], [3.0, 0.8]], [0.5, 0.3, 0.4])
    return make_controller(cls, K, T, barrier, Unicycle(), double=True, **kw)


@pytest.mark.parametrize("chunk", [1, 2**40])
@pytest.mark.parametrize("cls", ALL)
def test_accumulated_cost_equals_whole_rollout_reference(monkeypatch, cls, chunk):
    """``S`` accumulated in the loop (per step or per chunk of steps) equals the cost of the whole recorded
    rollout, evaluated at once (with a moving obstacle, so the penalty's times matter, and action limits)."""
    monkeypatch.setattr(base, "COST_CHUNK_BYTES", chunk)
    moving = CircleObstacles([[2.2, 2.0], [1.0, 2.5]], [0.5, 0.3], velocities=[[-0.5, 0.0], [0.0, -0.8]])
    # (MPPI-CBF without limits: their rows are not parallel to the barrier's and send every solve to the
    # interior point, seconds on a loaded CPU; the limits' clamp is exercised by the others)
    limits = {} if cls is MPPICBF else {"u_min": [-1.0, -2.0], "u_max": [2.5, 2.0]}
    ctrl = _cluttered(cls, barrier=moving, seed=3, u_init=[2.0, 0.0], collision_penalty=50.0, **limits)
    x = torch.stack((NEAR, torch.tensor([0.2, 0.1, 0.3], dtype=D)))
    ctrl(x, t=0.3)
    U = ctrl.nominal.clone()
    ctrl(x, t=0.35)
    last = ctrl.last
    ref = ctrl._running_cost(last.states, U.unsqueeze(1) + last.perturbations, last.time)
    torch.testing.assert_close(last.costs, ref, rtol=1e-12, atol=1e-9)
    if cls in (MPPI, ShieldedMPPI):  # their samples pay the penalty, at each predicted state's own time
        assert not torch.allclose(ref, ctrl._running_cost(last.states, U.unsqueeze(1) + last.perturbations, last.time * 0))
    # the recorded states are the rollout of the recorded controls
    v = (U.unsqueeze(1) + last.perturbations).clamp(ctrl.u_min, ctrl.u_max)
    torch.testing.assert_close(last.states[:, :, 1:], ctrl.dynamics.step(last.states[:, :, :-1], v), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("cls", [MPPI, ShieldedMPPI, FilteredMPPI, MPPICBF])
def test_compiled_code_path_gives_the_eager_action(no_compile, cls):
    """``compile=True`` (its Python run as is) gives the eager action on the same seed, call after call
    (MPPI-CBF with its default ``compile_capacity=0``: the closed forms certify every unicycle instance, so
    its statuses are those of the eager solver too)."""
    eager, comp = _cluttered(cls, seed=5, u_init=[2.0, 0.0]), _cluttered(cls, seed=5, u_init=[2.0, 0.0], compile=True)
    x = NEAR.clone()
    for _ in range(3):
        u_e, u_c = eager(x), comp(x)
        torch.testing.assert_close(u_c, u_e, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(comp.last.costs, eager.last.costs, rtol=1e-10, atol=1e-10)
        assert torch.equal(comp.last.status, eager.last.status)
        x = eager.dynamics.step(x, u_e)


def test_compiled_mppi_cbf_step_does_not_synchronise_and_matches_eager(no_compile, forbid_sync):
    """With ``compile=True`` MPPI-CBF's horizon loop has no ``.item()``, ``bool(tensor)``, ``nonzero()``: they
    raise while it runs (the eager ``fallback="compact"`` synchronises once per step, so this is what
    ``fullgraph=True`` needs); from the same draws it gives the eager rollout. Checked with an interior-point
    buffer (``compile_capacity=4``), which runs its fixed budget whatever the instances: seconds per step
    outside a compiled graph, so the batch is tiny and the budget short."""
    ctrl, eager = _cluttered(MPPICBF, K=2, T=2, compile=True, compile_capacity=4), _cluttered(MPPICBF, K=2, T=2)
    assert ctrl.layer.solver.fallback == "bounded" and eager.layer.solver.fallback == "compact"
    # the closed forms certify every unicycle instance, so the buffer's interior point result is never used:
    # a short budget keeps the test fast without changing what it checks
    ctrl.layer.solver.max_iter = 2
    # the draws of the controller's objective (the default floor objective draws 2 m normals per step)
    args = (NEAR[None], torch.full((1, 2, 2), 1.5, dtype=D), torch.randn(1, 2, 2, ctrl._noise_width, dtype=D),
            torch.zeros(1, dtype=D))

    with forbid_sync():
        out = ctrl._rollout(*args)
    ref = eager._rollout(*args)
    for got, want in zip(out, ref):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
    assert bool((ref[3] == Status.SOLVED.value).all()) and float(ref[4].abs().max()) == 0.0
    with pytest.raises(AssertionError, match="host synchronisation"), forbid_sync():
        eager._rollout(*args)


def test_compile_option_is_validated():
    with pytest.raises(ValueError, match="compile: expected a bool, got 'yes'"):
        _cluttered(MPPI, compile="yes")
    with pytest.raises(ValueError, match="compile: expected a bool, got 1"):
        _cluttered(FilteredMPPI, compile=1)
    with pytest.raises(ValueError, match="compile: needs backend='native'"):
        _cluttered(MPPICBF, compile=True, backend="cvxpylayers")


@pytest.mark.parametrize("cls", [MPPI, MPPICBF])
def test_configuration_that_cannot_fit_is_refused_with_the_memory_it_needs(cls):
    with pytest.raises(ValueError, match=r"K=100000000, T=1000 .* need about [0-9.e+]+ GiB per control step, more than"):
        cls(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), num_samples=10**8, horizon=1000)
    # the estimate is at least what the tensors kept for the update law take: eps, perturbations, states
    ctrl = cls(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), num_samples=1000, horizon=10)
    assert ctrl.memory_estimate(4) >= 4 * 1000 * (2 * 10 * 2 + 11 * 3) * 4
    # a batch given at the first call is checked too (num_envs unknown at construction)
    big = cls(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]), num_samples=10**6, horizon=100)
    free = options.available_memory("cpu")
    envs = int(free // big.memory_estimate(1)) + 1
    with pytest.raises(ValueError, match=f"with E={envs} environment"):
        big(torch.zeros(envs, 3))


def test_bench_controllers_quick_runs_side_by_side(capsys, tmp_path):
    """The benchmark's quick mode (with pytorch_mppi's column where the ``[bench]`` extra is installed)."""
    mod = run_script("bench_controllers.py", run_name="bench")
    mod["main"](["--quick", "--threads", "1", "--png", str(tmp_path / "k.png")])
    out = capsys.readouterr().out
    assert "pytorch_mppi" in out and "MPPI-CBF / MPPI" in out and "peak MiB" in out
    assert (tmp_path / "k.png").stat().st_size > 0


def test_bench_controllers_models_quick_covers_every_robot_thread_setting_and_load(capsys):
    """``--models-only``: the three robots, both thread settings and both load conditions, each controller timed
    (pytorch_mppi where the ``[bench]`` extra is installed), the thread setting restored after, the table printed."""
    mod = run_script("bench_controllers.py", run_name="bench")
    out = mod["main"](["--models-only", "--quick"])
    names = set(mod["MODEL_CONTROLLERS"]) - (set() if mod["HAVE_THEIRS"] else {"pytorch_mppi"})
    cases = {"unicycle", "double integrator", "dynamic unicycle"}
    assert {k[0] for k in out} == cases and {k[2] for k in out} == {"1 thread", "default"}
    assert {k[3] for k in out} == {"idle", "loaded"} and {k[4] for k in out} == names
    assert len(out) == len(cases) * 2 * 2 * len(names) and all(v > 0 and math.isfinite(v) for v in out.values())
    assert torch.get_num_threads() == 1
    text = capsys.readouterr().out
    assert "MPPI-CBF / its 1-thread time" in text and "| double integrator | 16 | default | loaded |" in text


def test_bench_controllers_alternates_the_thread_settings():
    """``time_settings`` calls every controller ``repeats`` times under each setting (after ``warmup`` calls), the
    settings alternated round by round with the order reversed every other round, each under its thread count."""
    mod = run_script("bench_controllers.py", run_name="bench")
    log = []

    def controller(label):
        return lambda x: log.append((label, torch.get_num_threads()))

    built = {label: ({"c1": controller(label), "c2": controller(label)}, None) for label in ("one", "two")}
    saved = torch.get_num_threads()
    try:
        out = mod["time_settings"](built, (("one", 1), ("two", 2)), 4, 1)
    finally:
        torch.set_num_threads(saved)
    assert set(out) == {(label, c) for label in ("one", "two") for c in ("c1", "c2")}
    assert all(threads == (1 if label == "one" else 2) for label, threads in log)
    timed = [label for label, _ in log[4:]]  # after the warm-up calls (one per controller and setting)
    assert timed == ["one"] * 2 + ["two"] * 4 + ["one"] * 4 + ["two"] * 4 + ["one"] * 2


def test_check_memory_quick_runs(capsys, tmp_path):
    mod = run_script("check_memory.py", run_name="check")
    assert mod["main"](["--quick", "--output", str(tmp_path / "B.md")]) == 0
    out = capsys.readouterr().out
    assert "RSS" in out and "flat" in out
    assert "<!-- memory:start -->" in (tmp_path / "B.md").read_text()


@pytest.mark.skipif(os.environ.get("TORCH_MPPI_CBF_COMPILE") != "1", reason="compiling takes minutes: TORCH_MPPI_CBF_COMPILE=1")
@pytest.mark.parametrize("cls", ALL)
def test_compiled_rollout_matches_eager(cls):
    """Really compiled (``fullgraph=True``: a graph break would raise): the same action on the same seed."""
    eager, comp = _cluttered(cls, seed=7, u_init=[2.0, 0.0]), _cluttered(cls, seed=7, u_init=[2.0, 0.0], compile=True)
    x = NEAR.clone()
    with torch.no_grad():
        for _ in range(2):
            u_e, u_c = eager(x), comp(x)
            torch.testing.assert_close(u_c, u_e, rtol=1e-9, atol=1e-9)
            x = eager.dynamics.step(x, u_e)


def _tensors(obj) -> dict:
    return {k: v for k, v in vars(obj).items() if isinstance(v, torch.Tensor)}


@pytest.mark.parametrize("cls", ALL)
def test_a_call_without_gradients_runs_the_loop_in_inference_mode_and_leaves_ordinary_tensors(monkeypatch, cls):
    """Without gradients the horizon loop runs in inference mode (controllers/base.py, "Inference mode"): the
    action and the diagnostics are those of the same controller with gains frozen called with gradients on (the
    same arithmetic outside inference mode, bit for bit); the nominal, the clock and every diagnostic are ordinary
    tensors, which a later graph can use; a call with gradients after it still differentiates in the gains."""
    seen = []
    loop = base.SamplingController._rollout
    monkeypatch.setattr(base.SamplingController, "_rollout", lambda self, *a: seen.append(torch.is_inference_mode_enabled()) or loop(self, *a))
    ctrl, twin = _cluttered(cls, seed=3), _cluttered(cls, seed=3).requires_grad_(False)
    for _ in range(2):
        with torch.no_grad():
            u = ctrl(NEAR)
        v = twin(NEAR)
        torch.testing.assert_close(u, v, rtol=0, atol=0)
        for name, t in _tensors(ctrl.last).items():
            torch.testing.assert_close(t, getattr(twin.last, name), rtol=0, atol=0, equal_nan=True, msg=name)
    assert seen == [True, False, True, False] and ctrl.inference_mode is None
    for t in (ctrl.nominal, ctrl.clock, u, *_tensors(ctrl.last).values()):
        assert not t.is_inference()
    w = torch.ones(3, dtype=D, requires_grad=True)
    (ctrl.last.states * w).sum().backward()  # a diagnostic inside a graph (saved for backward)
    torch.testing.assert_close(w.grad, ctrl.last.states.flatten(0, -2).sum(0))
    if cls is not MPPI:  # the gains enter the action
        ctrl(NEAR).sum().backward()
        assert ctrl.log_alpha.grad is not None and bool(torch.isfinite(ctrl.log_alpha.grad).all())


class _PlainCircle(CircleObstacles):
    """A circle known only by ``h(x, t)``: its Jacobian and the high-order terms by autograd (the base class's)."""

    jacobian = base.Barrier.jacobian
    lie_derivatives = base.Barrier.lie_derivatives
    hocbf_terms = None


def test_a_loop_that_needs_autograd_on_its_tensors_runs_again_without_inference_mode():
    """With inference mode asked for (``inference_mode = True``; by default a barrier class written outside the
    library keeps the loop out of it): the high-order CBF by autograd differentiates through the class-K gain made
    in the loop, which inference mode cannot save for backward, so the first call runs the loop again without it,
    gives the action of a controller that never tried (``inference_mode = False``), and the controller stays out of
    inference mode; a barrier whose Jacobian alone is by autograd (the library's
    :func:`~torch_mppi_cbf.local_grad.local_grad`) keeps it."""
    from helpers import AutogradDoubleIntegrator

    make = lambda cond, dyn: make_controller(MPPICBF, 16, 5, _PlainCircle([[2.2, 2.0]], [0.5]), dyn, double=True, seed=1,  # noqa: E731
                                             condition=cond, u_min=-2.0, u_max=2.0, limits="rows")  # fmt: skip
    cases = (("hocbf", AutogradDoubleIntegrator, torch.tensor([1.2, 1.1, 0.4, 0.3], dtype=D), False),
             ("continuous", Unicycle, NEAR, True))  # fmt: skip
    for cond, dyn, x, stays in cases:
        ctrl, ref = make(cond, dyn()), make(cond, dyn())
        ctrl.inference_mode, ref.inference_mode = True, False
        with torch.no_grad():
            for _ in range(2):
                torch.testing.assert_close(ctrl(x), ref(x), rtol=0, atol=0)
        assert ctrl.inference_mode is stays, cond


def test_a_call_inside_the_callers_inference_mode_runs_as_it_is():
    """Called inside ``torch.inference_mode()`` the loop runs in the caller's mode (no copies out of it): the action
    of a ``torch.no_grad()`` call, and the library's Jacobians by autograd still work there (``local_grad``)."""
    make = lambda: _cluttered(MPPICBF, seed=4, barrier=_PlainCircle([[2.2, 2.0]], [0.5]))  # noqa: E731
    ctrl, ref = make(), make()
    with torch.inference_mode():
        u = ctrl(NEAR)
    with torch.no_grad():
        v = ref(NEAR)
    torch.testing.assert_close(u, v, rtol=0, atol=0)
    assert u.is_inference() and ctrl.inference_mode is None
    assert not ctrl.nominal.is_inference() and not ctrl.clock.is_inference()  # the kept state stays ordinary
    ctrl(NEAR).sum().backward()  # a call with gradients after it
    assert ctrl.log_alpha.grad is not None


def test_parts_written_outside_the_library_keep_the_loop_out_of_inference_mode(monkeypatch):
    """``inference_mode = None`` (the default): a barrier class written elsewhere, or a plain cost function of the
    user's (wrapped in ``FunctionCost``), keeps the loop out of inference mode (``torch.enable_grad()`` does nothing
    there, so an autograd Jacobian of the user's could silently change); the library's own parts, a wrapped method
    of a library object included, take it."""
    seen = []
    loop = base.SamplingController._rollout
    monkeypatch.setattr(base.SamplingController, "_rollout", lambda self, *a: seen.append(torch.is_inference_mode_enabled()) or loop(self, *a))
    plain = lambda x, u: (x[..., :2] - 4.0).square().sum(-1)  # noqa: E731
    circle = lambda: CircleObstacles([[2.2, 2.0]], [0.5])  # noqa: E731
    cases = ((_cluttered(MPPICBF), True), (_cluttered(MPPICBF, barrier=_PlainCircle([[2.2, 2.0]], [0.5])), False),
             (MPPI(Unicycle(), plain, circle(), num_samples=8, horizon=4), False),
             (MPPI(Unicycle(), GoalCost([4.0, 4.0]).forward, circle(), num_samples=8, horizon=4), True))  # fmt: skip
    for ctrl, on in cases:
        seen.clear()
        with torch.no_grad():
            ctrl(NEAR)
        assert seen == [on]