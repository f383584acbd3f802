"""``noise_correlation``: perturbations correlated between horizon steps (an AR(1) process).

With ``beta = noise_correlation`` a sample's step ``k >= 1`` is drawn from ``N(u_k + beta du_{k-1}, (1 - beta^2)
Sigma_0)`` given its previous perturbation ``du_{k-1}`` (after the safety and the limits). Checked against
references written out here: the recursion from the draws (MPPI, with and without limits, and FilteredMPPI
where no row acts), the stationary marginal ``Sigma_0`` and lag-one covariance ``beta Sigma_0`` by Monte
Carlo, MPPI-CBF's per-step programs as the conditional ones per instance in cvxpy, the invariants and the
filter's margin at the conditional scale, the compiled step's code path, and the option's validation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from helpers import make_controller
from reference import reference_solve
from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.cbf.shapes import BoxObstacles
from torch_mppi_cbf.controllers import MPPI, MPPICBF, FilteredMPPI, ShieldedMPPI
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import DoubleIntegrator2D, KinematicBicycle, SingleIntegrator2D, Unicycle

D = torch.float64
SIGMA = [[0.5, 0.3], [0.3, 0.4]]  # correlated channels: L != L^T
SMALL_SIGMA = [[0.05, 0.03], [0.03, 0.04]]
OBS3 = ([[1.0, 0.2], [0.2, 1.0], [-1.5, -1.5]], [0.6, 0.5, 0.3])

pytestmark = pytest.mark.usefixtures("one_thread")


def _feed(ctrl, eps: torch.Tensor) -> None:
    """Make ``ctrl``'s next call use the draws ``eps (E, K, T, w)`` instead of its generator's."""
    rollout = ctrl._rollout

    def fed(x, U, e, t):
        assert e.shape == eps.shape
        ctrl._rollout = rollout
        return rollout(x, U, eps.to(e), t)

    ctrl._rollout = fed


def _si(cls, obs=OBS3, **kw):
    opts = dict(num_samples=4, horizon=5, noise_sigma=SMALL_SIGMA, u_init=[1.5, 1.5], seed=0, alpha=5.0)
    opts.update(kw)
    return cls(SingleIntegrator2D(), GoalCost([3.0, 3.0]), CircleObstacles(*obs), **opts).double()


@pytest.mark.parametrize("limits", [False, True])
@pytest.mark.parametrize("cls", [MPPI, ShieldedMPPI])
def test_mppi_perturbations_are_the_ar1_recursion_of_the_draws(cls, limits):
    """``du_0 = L e_0``, ``du_k = clamp(U_k + beta du_{k-1} + sqrt(1 - beta^2) L e_k) - U_k`` (no clamp without
    limits), written out from the draws; with ``beta = 0`` the draws' independent steps."""
    K, T, beta = 6, 5, 0.6
    kw = dict(u_min=[1.2, -1.0], u_max=[1.8, 2.0]) if limits else {}
    eps = torch.randn(1, K, T, 2, generator=torch.Generator().manual_seed(3), dtype=D)
    x = torch.tensor([-2.0, 0.0], dtype=D)  # far from the obstacles (the shield's filter does not act)
    out = {}
    for b in (0.0, beta):
        ctrl = _si(cls, num_samples=K, horizon=T, noise_correlation=b, **kw)
        assert ctrl.noise_correlation == b
        U, L = ctrl.nominal.clone().reshape(T, 2), ctrl.noise_scale  # SMALL_SIGMA in the float32 it was given as
        _feed(ctrl, eps)
        ctrl(x)
        du = ctrl.last.perturbations
        ref, prev = [], torch.zeros(K, 2, dtype=D)
        for k in range(T):
            d = (b * prev if k else 0.0) + (math.sqrt(1 - b * b) if k else 1.0) * eps[0, :, k] @ L.T
            v = U[k] + d
            if limits:
                v = torch.minimum(torch.maximum(v, ctrl.u_min), ctrl.u_max)
            prev = v - U[k]
            ref.append(prev)
        torch.testing.assert_close(du, torch.stack(ref, 1), rtol=0, atol=1e-12)
        out[b] = du
    if limits:
        clamped = out[beta] + torch.tensor([1.5, 1.5], dtype=D)
        assert bool(((clamped == ctrl.u_min) | (clamped == ctrl.u_max)).any())  # the limits clamped some carried perturbations
    assert float((out[beta] - out[0.0]).abs().max()) > 1e-2  # the correlation changes the samples


def test_marginal_is_sigma_and_lag_one_covariance_beta_sigma():
    """Monte Carlo over K = 40000 samples: each step's perturbations have the covariance ``Sigma_0`` and
    consecutive ones the cross-covariance ``beta Sigma_0`` (independent steps: 0), within 5 standard errors."""
    K, T, beta = 40000, 4, 0.7
    ctrl = _si(MPPI, num_samples=K, horizon=T, noise_sigma=SIGMA, noise_correlation=beta, u_init=[0.0, 0.0])
    ctrl(torch.tensor([-2.0, 0.0], dtype=D))
    du = ctrl.last.perturbations  # (K, T, 2)
    S = ctrl.noise_sigma
    se = 5 * float(S.diagonal().max()) * math.sqrt(2.0 / K)
    for k in range(T):
        cov = du[:, k].T @ du[:, k] / K
        assert float((cov - S).abs().max()) < se, (k, cov)
    for k in range(1, T):
        lag = du[:, k].T @ du[:, k - 1] / K
        assert float((lag - beta * S).abs().max()) < se, (k, lag)
        assert float((lag - beta ** 2 * S).abs().max()) > 3 * se  # one step's correlation, not two


def test_filtered_mppi_without_active_rows_is_the_ar1_recursion():
    """FilteredMPPI far from the obstacles (no row acts, no limits): its perturbations are MPPI's AR(1) of the
    same draws."""
    K, T, beta = 5, 4, 0.5
    eps = torch.randn(1, K, T, 2, generator=torch.Generator().manual_seed(5), dtype=D)
    x = torch.tensor([-4.0, 3.0], dtype=D)
    got = []
    for cls in (MPPI, FilteredMPPI):
        ctrl = _si(cls, num_samples=K, horizon=T, noise_correlation=beta)
        _feed(ctrl, eps)
        ctrl(x)
        got.append(ctrl.last.perturbations)
    torch.testing.assert_close(got[1], got[0], rtol=0, atol=1e-12)


def test_mppi_cbf_programs_are_the_conditional_ones_against_cvxpy():
    """The paper's program at each step ``k >= 1`` is solved around the conditional nominal: per instance in cvxpy,
    ``mu_0 = beta du_{k-1}`` and ``P_0 = sqrt(1 - beta^2) L`` (step 0: ``0`` and ``L``), and the sample is
    ``mean + scale e_k``. At this state every program shrinks the scale only partly (neither kept nor collapsed),
    so the draws, the conditional mean and the conditional scale all enter every sample."""
    K, T, beta = 3, 3, 0.6
    ctrl = _si(MPPICBF, num_samples=K, horizon=T, noise_correlation=beta, objective="paper", limits="rows",
               safe_update=False)
    eps = torch.randn(1, K, T, 2, generator=torch.Generator().manual_seed(11), dtype=D)
    _feed(ctrl, eps)
    ctrl(torch.tensor([-0.5, 0.0], dtype=D))
    last = ctrl.last
    U = ctrl.u_init.expand(K, T, 2)
    A, b, _ = (t.detach() for t in ctrl.rows(last.states[:, :-1], U))
    L = np.linalg.cholesky(ctrl.noise_sigma.numpy())
    du = last.perturbations.detach().numpy()
    c = float(ctrl.c.detach())
    moved = 0
    for k in range(K):
        for t in range(T):
            mu0 = beta * du[k, t - 1] if t else np.zeros(2)
            P0 = math.sqrt(1 - beta * beta) * L if t else L
            ref = reference_solve(A[k, t].numpy(), b[k, t].numpy(), mu0, P0, c)
            np.testing.assert_allclose(du[k, t], ref["mean"] + ref["scale"] @ eps[0, k, t].numpy(), atol=1e-5)
            moved += int(np.linalg.norm(ref["scale"] - P0) > 1e-3 and np.linalg.norm(ref["scale"]) > 1e-3)
    assert moved == K * T
    assert len({tuple(np.round(d, 6)) for d in du[:, 1]}) == K  # the samples differ


_MODELS = {
    # moving circles (the rows at the predicted times), the speed limit at the nominal's side
    "unicycle": (Unicycle, lambda: CircleObstacles([[0.9, 0.9], [0.3, 1.2]], [0.4, 0.3], velocities=[[-0.2, 0.0], [0.0, 0.0]]),
                 [0.3, 0.3, 0.8], dict(alpha=3.0, u_init=[1.0, 0.0]), dict(u_min=[0.0, -2.0], u_max=[1.2, 2.0])),
    "double integrator": (DoubleIntegrator2D, lambda: CircleObstacles([[0.9, 0.9]], [0.4]), [0.3, 0.3, 0.6, 0.6],
                          dict(alpha=2.0, alpha2=2.0, condition="hocbf", u_init=[0.5, 0.5]),
                          dict(u_min=[-1.0, -1.0], u_max=[1.0, 1.0])),
    "bicycle": (KinematicBicycle, lambda: BoxObstacles([[1.0, 1.0]], [[0.5, 0.4]], [0.3]), [0.3, 0.3, 0.8],
                dict(alpha=3.0, u_init=[1.0, 0.0]), dict(u_min=[0.0, -0.5], u_max=[1.5, 0.5])),
}  # fmt: skip
_STEP_CASES = [
    ("unicycle", MPPICBF, {}), ("unicycle", MPPICBF, {"objective": "explore"}),
    ("unicycle", MPPICBF, {"objective": "paper", "limits": "rows"}),
    ("unicycle", MPPICBF, {"disturbance_sigma": [[0.02, 0.0], [0.0, 0.02]]}),
    ("double integrator", MPPICBF, {}), ("double integrator", MPPICBF, {"limits": "rows"}),
    ("bicycle", MPPICBF, {}), ("unicycle", FilteredMPPI, {"chance_margin": True}), ("double integrator", FilteredMPPI, {}),
    ("unicycle", MPPI, {}), ("bicycle", ShieldedMPPI, {}),
]  # fmt: skip


@pytest.mark.parametrize("limits", [False, True])
@pytest.mark.parametrize("model, cls, extra", _STEP_CASES)
def test_each_later_step_is_a_first_step_around_the_conditional_nominal(model, cls, extra, limits):
    """Step ``k >= 1`` of a correlated rollout is, sample by sample, the first step of an independent controller
    with ``noise_sigma = (1 - beta^2) Sigma_0``, run at the sample's state ``x_k`` and time with the nominal
    ``u_k + beta du_{k-1}`` (K environments of one sample each, the same draws): ``du_k - beta du_{k-1}`` is that
    controller's perturbation. Over the objectives, the limits as clamps and as rows, a disturbance, the filter,
    hocbf rows, a moving obstacle and a box, with and without action limits."""
    dyn, bar, x0, base_kw, lim_kw = _MODELS[model]
    kw = {**base_kw, **extra, **(lim_kw if limits else {})}
    sigma = torch.tensor([[0.5, 0.2], [0.2, 0.4]], dtype=D)
    beta, K, T, t0 = 0.6, 12, 4, 0.1

    def build(scale, samples, horizon, **more):
        return cls(dyn(), GoalCost([3.0, 3.0]), bar(), num_samples=samples, horizon=horizon, noise_sigma=scale * sigma,
                   seed=0, **kw, **more).double()  # fmt: skip

    ctrl = build(1.0, K, T, noise_correlation=beta)
    w = ctrl._noise_width
    eps = torch.randn(1, K, T, w, generator=torch.Generator().manual_seed(7), dtype=D)
    _feed(ctrl, eps)
    ctrl(torch.tensor(x0, dtype=D), t0)
    du, states = ctrl.last.perturbations.detach(), ctrl.last.states.detach()
    U = ctrl.u_init.expand(T, 2)
    moved = 0.0
    for k in range(1, T):
        first = build(1 - beta * beta, 1, 1, num_envs=K)
        first.nominal = (U[k] + beta * du[:, k - 1]).reshape(K, 1, 2).clone()
        _feed(first, eps[0, :, k].reshape(K, 1, 1, w))
        first(states[:, k], torch.full((K,), t0 + k * ctrl.dynamics.dt, dtype=D))
        want = first.last.perturbations.detach()[:, 0, 0]
        # the same programs in batches of another composition: the native solver's tolerance, not round-off
        torch.testing.assert_close(du[:, k] - beta * du[:, k - 1], want, rtol=0, atol=1e-6)
        moved = max(moved, float((want - eps[0, :, k, :2] @ first.noise_scale.T).abs().max()))
    if cls is not MPPI and not (cls is ShieldedMPPI):
        assert moved > 1e-3  # the safety (or the limits) moved some samples: the case checks a program or filter
    elif limits:
        assert moved > 1e-3  # the clamp acted


def test_invariants_and_filter_margin_at_the_conditional_scale():
    """The steps after the first get the invariants of the scale ``sqrt(1 - beta^2) L``: the same tensors as a
    controller whose ``noise_sigma`` is ``(1 - beta^2) Sigma_0`` (MPPI-CBF with its floor, the explore objective's
    weight, FilteredMPPI's chance margin)."""
    # beta = sqrt(3) / 2: 1 - beta^2 = 1 / 4 and a dyadic Sigma_0, exact in the float32 the options are given in
    sigma, beta = [[0.5, 0.25], [0.25, 0.375]], math.sqrt(3) / 2
    s2 = 0.25
    for cls, kw in ((MPPICBF, {}), (MPPICBF, {"objective": "explore"}), (FilteredMPPI, {"chance_margin": True})):
        ctrl = _si(cls, noise_sigma=sigma, noise_correlation=beta, **kw)
        ref = _si(cls, noise_sigma=[[s2 * v for v in row] for row in sigma], **kw)
        got = ctrl._loop_invariants(7, math.sqrt(s2) * ctrl.noise_scale)
        want = ref._loop_invariants(7)
        flat = lambda t: [x for x in torch.utils._pytree.tree_leaves(t) if isinstance(x, torch.Tensor)]  # noqa: E731
        assert len(flat(got)) == len(flat(want)) > 0
        for g, w in zip(flat(got), flat(want)):
            torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-14)
        # the first step keeps the full scale
        for g, w in zip(flat(ctrl._loop_invariants(7)), flat(_si(cls, noise_sigma=sigma, **kw)._loop_invariants(7))):
            torch.testing.assert_close(g, w, rtol=0, atol=0)


@pytest.mark.parametrize("cls", [MPPI, ShieldedMPPI, FilteredMPPI, MPPICBF])
def test_compiled_code_path_gives_the_eager_action_with_correlation(no_compile, cls):
    """``compile=True`` (its Python run as is) gives the eager action, costs and perturbations with
    ``noise_correlation``, call after call: the unicycle next to three circles, whose programs the closed forms
    certify (so MPPI-CBF's default ``compile_capacity=0`` leaves nothing to the interior point)."""
    circles = lambda: CircleObstacles([[2.2, 2.0], [1.0, 2.5], [3.0, 0.8]], [0.5, 0.3, 0.4])  # noqa: E731
    runs = [make_controller(cls, 16, 5, circles(), Unicycle(), double=True, noise_correlation=0.5, seed=4,
                            u_init=[2.0, 0.0], compile=c) for c in (False, True)]  # fmt: skip
    x = torch.tensor([1.6, 1.6, math.atan2(0.4, 0.6)], dtype=D)  # close to a circle, heading at it
    for _ in range(2):
        u = [ctrl(x) for ctrl in runs]
        torch.testing.assert_close(u[1], u[0], rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(runs[1].last.costs, runs[0].last.costs, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(runs[1].last.perturbations, runs[0].last.perturbations, rtol=1e-10, atol=1e-12)
        x = runs[0].dynamics.step(x, u[0].detach())


@pytest.mark.parametrize("value", [1.0, -0.1, math.nan, math.inf, True, "0.5"])
def test_noise_correlation_out_of_range_is_refused(value):
    with pytest.raises(ValueError, match="noise_correlation"):
        make_controller(MPPICBF, noise_correlation=value)
