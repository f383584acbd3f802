"""FilteredMPPI (per-sample CBF-filtered rollouts) and its exact projection min_norm_correction."""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest
import torch

from helpers import AutogradDoubleIntegrator, make_controller, run_script

from torch_mppi_cbf import FilteredMPPI as TopLevelFilteredMPPI
from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.controllers import MPPI, FilteredMPPI
from torch_mppi_cbf.cbf.projection import min_norm_correction
from torch_mppi_cbf.cbf.projection import FALLBACK_SHARE
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import SingleIntegrator2D
from torch_mppi_cbf.cbf.projection import project_halfspaces
from torch_mppi_cbf.sim.runner import CONTROLLERS, build_controller, run_episode
from torch_mppi_cbf.solver.safe_distribution import Status
from torch_mppi_cbf.sim.scenarios import Scenario

D = torch.float64
NEAR = torch.tensor([1.6, 1.6, math.atan2(0.4, 0.6)])  # h = 0.27, heading straight at the obstacle


def _qp(A: np.ndarray, r: np.ndarray):
    """Per-instance reference: ``min ||d||^2 s.t. A d >= r`` (cvxpy, Clarabel); ``None`` if infeasible."""
    d = cp.Variable(A.shape[1])
    prob = cp.Problem(cp.Minimize(cp.sum_squares(d)), [A @ d >= r])
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return d.value if prob.status == cp.OPTIMAL else None


def _random_rows(gen, E, J, m, parallel=0, duplicate=0, contradict=0):
    """Rows around a feasible point ``z0`` (``0`` often infeasible); the first ``parallel`` instances act on the
    first input only (unicycle-like), the last ``duplicate`` repeat a row scaled, and instances
    ``parallel .. parallel + contradict`` get two opposite rows ``a d >= 1``, ``-a d >= 1`` (infeasible)."""
    A = torch.randn(E, J, m, generator=gen, dtype=D)
    A[:parallel, :, 1:] = 0.0
    z0 = 3.0 * torch.randn(E, m, 1, generator=gen, dtype=D)
    r = (A @ z0).squeeze(-1) - 0.5 * torch.rand(E, J, generator=gen, dtype=D)
    if J > 1 and duplicate:
        A[-duplicate:, 1], r[-duplicate:, 1] = 3.0 * A[-duplicate:, 0], 3.0 * r[-duplicate:, 0]
    if J > 1 and contradict:
        bad = slice(parallel, parallel + contradict)
        A[bad, 1], r[bad, :2] = -A[bad, 0], 1.0
    return A, r


@pytest.mark.parametrize("m, J", [(2, 1), (2, 2), (2, 3), (2, 6), (2, 12), (3, 4), (1, 5)])
def test_min_norm_correction_matches_a_per_instance_qp(m, J):
    gen = torch.Generator().manual_seed(10 * m + J)
    E = 24
    A, r = _random_rows(gen, E, J, m, parallel=6 if m > 1 else 0, duplicate=4, contradict=3)
    d, feasible, exact = min_norm_correction(A, r)
    assert bool(exact.all()) and bool(torch.isfinite(d).all())
    active = infeasible = 0
    for e in range(E):
        ref = _qp(A[e].numpy(), r[e].numpy())
        if ref is None:
            infeasible += 1
            assert not bool(feasible[e])  # reported, and the point is one of the candidates (finite)
            continue
        assert bool(feasible[e])
        np.testing.assert_allclose(d[e].numpy(), ref, atol=1e-6)
        active += int(np.linalg.norm(ref) > 1e-6)
    assert active >= E // 6  # many instances need a real correction (not d = 0)
    assert infeasible == (3 if J > 1 else 0)  # exactly the contradictory instances


def test_infeasible_instances_are_reported_and_least_violating_among_facet_points():
    # 1: x >= 1 and x <= -1 contradict, y >= 0.5 does not: every facet point violates by 2 in squares 4, and
    #    the facets x = +-1 also meet y >= 0.5. 2: x >= 3 and x <= 2.8: the facet points x = 3 or x = 2.8 violate
    #    by 0.2, and y >= 0 holds there.
    A = torch.tensor([[[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]]], dtype=D).repeat(2, 1, 1)
    r = torch.tensor([[1.0, 1.0, 0.5], [3.0, -2.8, 0.0]], dtype=D)
    d, feasible, exact = min_norm_correction(A, r)
    assert not bool(feasible.any()) and bool(exact.all())
    viol = (r - (A @ d.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
    torch.testing.assert_close(viol.square().sum(-1), torch.tensor([4.0, 0.04], dtype=D))
    assert abs(abs(float(d[0, 0])) - 1.0) < 1e-12 and abs(float(d[0, 1]) - 0.5) < 1e-12
    assert min(abs(float(d[1, 0]) - 3.0), abs(float(d[1, 0]) - 2.8)) < 1e-12 and abs(float(d[1, 1])) < 1e-12


def test_min_norm_correction_agrees_with_project_halfspaces_and_skips_void_rows():
    gen = torch.Generator().manual_seed(3)
    A, r = _random_rows(gen, 64, 5, 2, parallel=8)
    d, feasible, _ = min_norm_correction(A, r)
    d_ref, viol = project_halfspaces(A, r)
    ok = viol.amax(-1) < 1e-9
    assert bool((feasible == ok).all()) and int(ok.sum()) > 32
    torch.testing.assert_close(d[ok], d_ref[ok], atol=1e-8, rtol=0)
    # a zero row (L_g h = 0) and a flagged one are skipped: no NaN, the rest is solved as without them
    A2, r2 = A.clone(), r.clone()
    A2[:, 0], r2[:, 0] = 0.0, 1.0
    void = torch.zeros(64, 5, dtype=torch.bool)
    void[:, 1] = True
    d2, feasible2, _ = min_norm_correction(A2, r2, void)
    d3, feasible3, _ = min_norm_correction(A[:, 2:], r[:, 2:])
    assert bool(torch.isfinite(d2).all()) and bool((feasible2 == feasible3).all())
    torch.testing.assert_close(d2, d3)


def test_screening_is_exact_where_certified_and_reports_the_rest():
    gen = torch.Generator().manual_seed(4)
    B = 256
    A, r = _random_rows(gen, B, 20, 2)
    r = r - 3.0 * torch.rand(B, 20, generator=gen, dtype=D)  # many rows far from binding
    d_full, ok_full, _ = min_norm_correction(A, r)
    assert int(ok_full.sum()) > B // 2
    for k in (1, 3):
        d, ok, exact = min_norm_correction(A, r, screen=k)
        both = exact & ok_full
        assert int((both & (d_full.norm(dim=-1) > 1e-6)).sum()) > B // 4  # many corrected, certified instances
        torch.testing.assert_close(d[both], d_full[both], atol=1e-9, rtol=0)
        assert bool((ok[ok_full]).all())  # a relaxation of a feasible problem is feasible
    # One screened row, by hand: the closed form on the row of largest r_j / ||a_j||, certified iff it
    # satisfies every row. Only ceil(B / FALLBACK_SHARE) uncertified instances are re-solved on all rows;
    # the others are reported (exact False) and are not the optimum.
    n = A.norm(dim=-1)
    top = (r / n).argmax(-1)
    a, rt = A[torch.arange(B), top], r[torch.arange(B), top]
    d1 = (rt.clamp_min(0.0) / a.square().sum(-1))[:, None] * a
    uncertified = ((r - (A @ d1.unsqueeze(-1)).squeeze(-1)) > 1e-9 * (1 + r.abs())).any(-1)
    budget = math.ceil(B / FALLBACK_SHARE)
    assert int(uncertified.sum()) > budget  # the budget is exceeded in this batch
    d, _, exact = min_norm_correction(A, r, screen=1)
    assert int((~exact).sum()) == int(uncertified.sum()) - budget
    assert bool(uncertified[~exact].all())
    torch.testing.assert_close(d[~exact], d1[~exact])
    lost = ~exact & ok_full
    assert int(lost.sum()) > 0 and float((d[lost] - d_full[lost]).norm(dim=-1).min()) > 1e-6


def test_one_row_closed_form_of_the_paper():
    # Single integrator: L_g h = 2 (p - o)^T, general rows. At the first horizon step all samples share x0, so
    # each filtered control is v + max(0, -(L_g h v + alpha h)) L_g h^T / ||L_g h||^2 with v = U_0 + L eps_0.
    dyn, obs = SingleIntegrator2D(), CircleObstacles([[1.0, 0.5]], [0.3])
    ctrl = make_controller(FilteredMPPI, dyn=dyn, barrier=obs, K=64, T=3, alpha=2.0, seed=7, u_init=[1.5, 0.4]).double()
    x = torch.tensor([0.45, 0.3], dtype=D)
    ctrl(x)
    eps = torch.randn((1, 64, 3, 2), generator=torch.Generator().manual_seed(7), dtype=D)[0]
    v = torch.tensor([1.5, 0.4], dtype=D) + eps[:, 0]  # noise_sigma = I
    g = 2.0 * (x - torch.tensor([1.0, 0.5], dtype=D))
    h = float(((x - torch.tensor([1.0, 0.5], dtype=D)) ** 2).sum() - 0.09)
    lift = (-(v @ g + 2.0 * h)).clamp_min(0.0)
    expected = v + lift[:, None] * g / g.square().sum()
    torch.testing.assert_close(ctrl.last.nominal.new_tensor([1.5, 0.4]) + ctrl.last.perturbations[:, 0], expected)
    assert int((lift > 1e-3).sum()) >= 10 and int((lift == 0).sum()) >= 5  # both branches occur


def test_filtered_samples_are_safe_where_mppi_samples_are_not():
    kw = dict(K=200, T=10, u_init=[2.0, 0.0], seed=0)
    mppi, filt = make_controller(MPPI, **kw), make_controller(FilteredMPPI, **kw)
    mppi(NEAR), filt(NEAR)
    assert float(mppi.last.safe_fraction) < 0.5
    last = filt.last
    assert bool((last.status == Status.SOLVED.value).all()) and float(last.max_slack) < 1e-4
    assert float(last.safe_fraction) == 1.0
    # Every filtered control satisfies the CBF condition at the recorded state it was applied in:
    # around the applied control the rows need no correction, b(x_k, v_k) <= 0.
    v = torch.tensor([2.0, 0.0]) + last.perturbations
    A, b, _ = filt.rows(last.states[:, :-1], v)
    assert float(b.detach().max()) <= 1e-5
    raw = torch.randn((1, 200, 10, 2), generator=torch.Generator().manual_seed(0))[0]
    A0, b0, _ = filt.rows(last.states[:, :-1], torch.tensor([2.0, 0.0]) + raw)
    assert float((b0 > 1e-3).double().mean()) > 0.2  # the raw samples would violate it often


def test_update_law_uses_the_filtered_perturbations():
    ctrl = make_controller(FilteredMPPI, seed=1, u_init=[2.0, 0.0], lambda_=10.0).double()
    x = NEAR.double()
    ctrl(x)
    U = ctrl.nominal.clone()
    ctrl(ctrl.dynamics.step(x, ctrl.last.action))
    last = ctrl.last
    # the rollout used the filtered controls U + du: states and costs recomputed from them
    v = U + last.perturbations
    xs = [last.states[:, 0]]
    for k in range(8):
        xs.append(ctrl.dynamics.step(xs[-1], v[:, k]))
    torch.testing.assert_close(torch.stack(xs, 1), last.states)
    torch.testing.assert_close(ctrl._running_cost(last.states[None], v[None])[0], last.costs)
    w = torch.softmax(-(last.costs - last.costs.min()) / 10.0, 0)
    torch.testing.assert_close(last.nominal, U + (w[:, None, None] * last.perturbations).sum(0))
    # ... and they differ from the raw draws L eps (the filter was active)
    raw_gen = torch.Generator().manual_seed(1)
    torch.randn((1, 32, 8, 2), generator=raw_gen, dtype=D)
    raw = torch.randn((1, 32, 8, 2), generator=raw_gen, dtype=D)[0]
    assert float((last.perturbations.detach() - raw).abs().max()) > 0.1
    # convexity: the returned action satisfies the continuous condition at x like every sample's first step
    A, b, _ = ctrl.rows(last.states[0, 0], last.action)
    assert float(b.detach().max()) <= 1e-9


def test_seeds_reproduce_and_environments_are_independent():
    x = torch.tensor([0.5, 0.2, 0.4])
    a = [make_controller(FilteredMPPI, seed=s)(x) for s in (3, 3, 4)]
    assert torch.equal(a[0], a[1]) and not torch.allclose(a[0], a[2])
    g = torch.Generator().manual_seed(3)
    assert torch.equal(make_controller(FilteredMPPI, generator=g)(x), a[0])
    xs = torch.stack((torch.zeros(3), NEAR, torch.tensor([3.0, 1.0, 1.0])))
    u = make_controller(FilteredMPPI, seed=5)(xs)
    xs2 = xs.clone()
    xs2[1] = torch.tensor([2.5, 1.0, -0.5])
    ctrl = make_controller(FilteredMPPI, seed=5)
    u2 = ctrl(xs2)
    torch.testing.assert_close(u2[[0, 2]], u[[0, 2]], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(u2[1], u[1])
    assert ctrl.last.status.shape == (3, 32, 8) and ctrl.last.slack.shape == (3, 32, 8, 1)
    assert ctrl.last.safe_fraction.shape == (3,)
    torch.testing.assert_close(make_controller(FilteredMPPI, seed=5)(xs[1:2])[0], make_controller(FilteredMPPI, seed=5)(xs[1]))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_float32_and_float64(dtype):
    ctrl = make_controller(FilteredMPPI, seed=2, u_init=[2.0, 0.0]).to(dtype)
    u = ctrl(NEAR)
    assert u.dtype == dtype and ctrl.last.states.dtype == dtype and bool(torch.isfinite(u).all())
    assert bool((ctrl.last.status == Status.SOLVED.value).all()) and float(ctrl.last.safe_fraction) == 1.0


def test_gradient_in_alpha_is_finite_and_matches_finite_differences():
    ctrl = make_controller(FilteredMPPI, seed=0, u_init=[2.0, 0.0], T=6).double()
    x = NEAR.double()
    ctrl(x)[0].backward()
    g = float(ctrl.log_alpha.grad)
    assert math.isfinite(g) and abs(g) > 1e-6  # the filter is active: alpha moves the action
    vals = []
    for s in (1e-6, -1e-6):
        c2 = make_controller(FilteredMPPI, seed=0, u_init=[2.0, 0.0], T=6).double()
        c2.alpha = float(ctrl.alpha.detach()) * math.exp(s)
        vals.append(float(c2(x)[0].detach()))
    assert abs(g - (vals[0] - vals[1]) / 2e-6) < 1e-4 * (1 + abs(g))


@pytest.mark.parametrize(
    "case", ["discrete", "hocbf", "moving", "limits", "margin"],
)
@torch.no_grad()  # hocbf's autograd rows keep a graph otherwise
def test_every_condition_and_option_keeps_the_samples_on_the_rows(case):
    kw: dict = dict(K=48, T=6, seed=0)
    x, t = NEAR, None
    if case == "discrete":
        kw.update(dyn=SingleIntegrator2D(), condition="discrete", u_init=[2.0, 2.0])
        x = torch.tensor([1.2, 1.1])
    elif case == "hocbf":
        kw.update(dyn=AutogradDoubleIntegrator(), condition="hocbf", alpha=2.0, alpha2=2.0, u_init=[1.0, 1.0])
        x = torch.tensor([1.2, 1.1, 1.0, 1.0])
    elif case == "moving":
        kw.update(barrier=CircleObstacles([[3.2, 2.0]], [0.5], velocities=[[-1.0, 0.0]]), u_init=[2.0, 0.0])
        t = 1.0  # the obstacle is at (2.2, 2.0) now and keeps coming
    elif case == "limits":
        kw.update(u_min=[-0.5, -1.0], u_max=[2.5, 1.0], u_init=[2.0, 0.0])
    else:
        kw.update(chance_margin=True, u_init=[2.0, 0.0])
    ctrl = make_controller(FilteredMPPI, **kw)
    u = ctrl(x, t)
    last = ctrl.last
    assert bool(torch.isfinite(u).all()) and int((last.status == Status.SOLVED.value).sum()) >= 0.95 * last.status.numel()
    U = torch.tensor(kw["u_init"])
    v = U + last.perturbations
    times = None if t is None else t + 0.05 * torch.arange(6.0)
    A, b = ctrl.filter_rows(last.states[:, :-1], v, times, scale=ctrl.margin_scale())
    solved = last.status == Status.SOLVED.value
    assert float(b[solved].max()) <= 1e-4 and float(A[..., 0, :].norm(dim=-1).min()) > 1e-3  # rows not void
    corrected = (last.perturbations - torch.randn((1, 48, 6, 2), generator=torch.Generator().manual_seed(0))[0]).norm(dim=-1)
    assert float(corrected.max()) > 1e-2  # the filter acted in this configuration
    if case == "limits":
        assert bool(((v >= ctrl.u_min - 1e-6) & (v <= ctrl.u_max + 1e-6)).all())
        assert bool(((u >= ctrl.u_min) & (u <= ctrl.u_max)).all())
    if case == "margin":  # tighter than the plain condition by c ||L^T a||
        A0, b0 = ctrl.filter_rows(last.states[:, :-1], v)
        torch.testing.assert_close(b - b0, ctrl.c.detach() * A0[..., 0, :].norm(dim=-1, keepdim=True))


def test_void_rows_do_not_produce_nan_and_are_reported():
    ctrl = make_controller(FilteredMPPI, seed=0)
    x = torch.tensor([2.2, 2.0, 0.3])  # the obstacle's centre: L_g h = 0 while -alpha h > 0
    u = ctrl(x)
    assert bool(torch.isfinite(u).all()) and bool(torch.isfinite(ctrl.last.perturbations).all())
    first = ctrl.last.status[:, 0]
    assert bool((first == Status.INFEASIBLE.value).all())
    torch.testing.assert_close(ctrl.last.slack[:, 0, 0], (ctrl.alpha * 0.25).detach().expand(32), rtol=1e-4, atol=1e-5)


def test_registered_in_the_runner_cli_and_top_level(tmp_path):
    assert "filtered" in CONTROLLERS and TopLevelFilteredMPPI is FilteredMPPI
    scenario = Scenario.builtin("single")
    ctrl = build_controller("filtered", scenario, samples=16, horizon=6, chance_margin=True)
    assert isinstance(ctrl, FilteredMPPI) and ctrl.chance_margin
    res = run_episode(ctrl, scenario, max_steps=5, seed=0)
    assert res.steps == 5 and not res.collided and bool(torch.isfinite(res.safe_fraction).all())
    # the CLI (--controller filtered), its metrics and TensorBoard scalars
    import json

    from torch_mppi_cbf.app import cli

    rc = cli.main(["run", "--scenario", "narrow", "--controller", "filtered", "--samples", "8", "--horizon", "4",
                   "--seeds", "0:1", "--max-steps", "4", "--quiet", "--out", str(tmp_path)])
    assert rc == 0
    rec = json.loads((tmp_path / "metrics.json").read_text())["records"][0]
    assert rec["steps"] == 4 and rec["safe_sample_fraction"] == 1.0
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tb").rglob("*"))
    with pytest.raises(ValueError, match="screen: expected a positive int, None or 'auto'"):
        make_controller(FilteredMPPI, screen=0)
    auto = make_controller(FilteredMPPI, barrier=CircleObstacles(torch.rand(20, 2) * 5, torch.full((20,), 0.2)))
    assert auto.screen_rows(100) is None and auto.screen_rows(1000) == 2 and make_controller(FilteredMPPI).screen_rows(10**6) is None
    with pytest.raises(ValueError, match="chance_margin: expected a bool"):
        make_controller(FilteredMPPI, chance_margin=1)


@pytest.mark.parametrize("options", [{}, {"screen": 2, "u_min": [-1.0, -2.0], "u_max": [3.0, 2.0], "chance_margin": True}])
def test_horizon_loop_does_not_synchronise(forbid_sync, options, monkeypatch):
    """No ``.item()``, ``bool(tensor)``, ``nonzero()`` or ``.tolist()`` in the rollout on the path torch.compile
    traces (``torch.compiler.is_compiling()`` True: what torch.compile(fullgraph=True) and CUDA graphs need; on
    the CPU in eager mode the screened projection may synchronise to skip its re-solve): they raise while it runs."""
    ctrl = make_controller(FilteredMPPI, barrier=CircleObstacles([[2.2, 2.0], [1.0, 2.5], [3.0, 0.8]], [0.5, 0.3, 0.4]), **options)
    args = (NEAR[None], torch.full((1, 8, 2), 0.5), torch.randn(1, 32, 8, 2), torch.zeros(1))

    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    with forbid_sync():
        states, du, S, status, slack = ctrl._rollout(*args)
    assert bool(torch.isfinite(S).all()) and bool((status == Status.SOLVED.value).any())


def test_compare_script_quick_runs(capsys, tmp_path):
    mod = run_script("compare_filtered.py", run_name="compare")
    mod["main"](["--quick", "--out", str(tmp_path / "episodes.jsonl")])
    out = capsys.readouterr().out
    assert "| clutter | 8 | 1 | filtered | 1 |" in out and "| single | 8 | 0 | mppi-cbf | 1 |" in out
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 2 * 3 * 4  # disturbances x scenes x controllers
    mod["main"](["--projection", "--quick"])
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith(("| unicycle", "| random"))]
    assert len(rows) == 2 and all(float(row.split("|")[7]) < 1e-4 for row in rows)  # agrees with project_halfspaces
    mod["main"](["--timing", "--quick"])
    assert "| cluttered_field(0) | 8 | filtered screen=2 |" in capsys.readouterr().out


def test_screened_rollouts_match_the_full_projection():
    from torch_mppi_cbf.experiments.fields import cluttered_field

    scenario = cluttered_field(1)
    x = torch.tensor([2.0, 0.3, 0.0])  # among the obstacles
    runs = {}
    for screen in ("auto", None):
        ctrl = build_controller("filtered", scenario, samples=200, horizon=5, screen=screen, u_init=[2.0, 0.0])
        with torch.no_grad():
            runs[screen] = (ctrl(x), ctrl.last, ctrl.screen_rows(200))
    (u_a, last_a, k_a), (u_f, last_f, k_f) = runs["auto"], runs[None]
    assert k_a == 2 and k_f is None  # E K J^2 = 200 * 20^2 >= 2^16: screened
    assert not bool((last_a.status == Status.INACCURATE.value).any())
    torch.testing.assert_close(last_a.perturbations, last_f.perturbations, atol=1e-5, rtol=0)
    torch.testing.assert_close(u_a, u_f, atol=1e-5, rtol=0)
    raw = torch.randn((1, 200, 5, 2), generator=torch.Generator().manual_seed(0))[0]  # build_controller's seed 0
    corrected = ((last_f.perturbations - raw).norm(dim=-1) > 1e-3).sum()
    assert int(corrected) >= 20  # the filter corrected many samples here


def test_screen_validation_and_the_auto_thresholds_at_equality():
    """``screen`` accepts any int >= 1 and rejects bools and floats; ``"auto"`` screens from exactly
    ``AUTO_SCREEN_ROWS`` rows and ``E K J^2 = AUTO_SCREEN_ENTRIES`` on (the docstring's "at least")."""
    from torch_mppi_cbf.controllers.filtered import AUTO_SCREEN, AUTO_SCREEN_ENTRIES, AUTO_SCREEN_ROWS

    assert make_controller(FilteredMPPI, screen=1).screen_rows(10) == 1
    for bad in (True, 2.5, 0):
        with pytest.raises(ValueError, match="screen: expected a positive int, None or 'auto'"):
            make_controller(FilteredMPPI, screen=bad)
    J = AUTO_SCREEN_ROWS
    auto = make_controller(FilteredMPPI, barrier=CircleObstacles(torch.arange(2.0 * J).reshape(J, 2) + 10.0, torch.full((J,), 0.2)))
    assert auto.num_constraints == J
    edge = AUTO_SCREEN_ENTRIES // (J * J)
    assert edge * J * J == AUTO_SCREEN_ENTRIES  # the batch that meets the threshold exactly
    assert auto.screen_rows(edge) == AUTO_SCREEN and auto.screen_rows(edge - 1) is None


def test_filter_rows_are_those_of_the_moving_obstacle_at_the_given_time():
    """A moving obstacle's rows at time ``t`` (continuous condition ``L_g h d >= -alpha h - L_g h v - dh/dt``)
    are those of a static obstacle at its position ``c + w t``, less ``dh/dt`` (central differences in t)."""
    moving = make_controller(FilteredMPPI, barrier=CircleObstacles([[3.2, 2.0]], [0.5], velocities=[[-1.0, 0.0]]), condition="continuous").double()
    static = make_controller(FilteredMPPI, barrier=CircleObstacles([[3.2 - 1.5, 2.0]], [0.5]), condition="continuous").double()
    x = torch.tensor([[0.5, 1.6, 0.3], [1.0, 2.5, -0.2]], dtype=torch.float64)
    v = torch.tensor([[1.0, 0.2], [0.5, -0.3]], dtype=torch.float64)
    t, e = torch.tensor(1.5, dtype=torch.float64), 1e-6
    A_m, b_m = moving.filter_rows(x, v, t)
    A_s, b_s = static.filter_rows(x, v)
    torch.testing.assert_close(A_m, A_s)
    dh_dt = (moving.barrier(x, t + e) - moving.barrier(x, t - e)) / (2 * e)
    assert bool((dh_dt.abs() > 0.1).all())  # the obstacle's motion matters here
    torch.testing.assert_close(b_m, b_s - dh_dt, rtol=1e-6, atol=1e-8)


def test_filter_rows_chance_margin_of_the_paper_form():
    """With ``chance_margin`` the barrier rows carry ``c ||L^T a_j||^2`` for ``form="paper"`` (closed form on the
    noise covariance ``Sigma = 0.3 I``, so ``L = sqrt(0.3) I``: ``0.3 c ||a_j||^2``), not the gaussian
    ``c ||L^T a_j||``."""
    ctrl = make_controller(FilteredMPPI, form="paper", chance_margin=True, noise_sigma=[[0.3, 0.0], [0.0, 0.3]], condition="continuous").double()
    x = torch.tensor([[0.5, 1.6, 0.3], [1.0, 2.5, -0.2]], dtype=torch.float64)
    v = torch.tensor([[1.0, 0.2], [0.5, -0.3]], dtype=torch.float64)
    A, b = ctrl.filter_rows(x, v)
    _, b_m = ctrl.filter_rows(x, v, scale=ctrl.margin_scale())
    L = ctrl.margin_scale()  # sqrt(0.3) I, computed in float32 before .double()
    torch.testing.assert_close(L, 0.3**0.5 * torch.eye(2, dtype=torch.float64), rtol=1e-6, atol=0)
    margin = ctrl.c * L[0, 0] ** 2 * A[..., 0, :].square().sum(-1)
    assert bool((margin - ctrl.c * 0.3**0.5 * A[..., 0, :].norm(dim=-1)).abs().min() > 1e-3)  # the forms differ here
    torch.testing.assert_close(b_m[..., 0], b[..., 0] + margin)


class _GivenRows(FilteredMPPI):
    """A FilteredMPPI whose filter rows are given (``given = (A, b)``), to place each sample's residual."""

    given: tuple[torch.Tensor, torch.Tensor]

    def filter_rows(self, x, v, t=None, *, class_k=None, scale=None):
        return self.given


def _given_rows_step(A, b, **kw):
    """One horizon step of :class:`_GivenRows` at ``v = 0`` (``u = 0``, ``eps = 0``) for rows ``A (1, K, J, 2)``."""
    K, J = b.shape[-2:]
    ctrl = _GivenRows(SingleIntegrator2D(), GoalCost([4.0, 4.0]), CircleObstacles(torch.arange(2.0 * J).reshape(J, 2), torch.full((J,), 0.1)),
                      num_samples=K, horizon=2, **kw).double()
    ctrl.given = (A, b)
    zeros = torch.zeros(1, K, 2, dtype=D)
    return ctrl._sample_step(zeros, zeros[:, :1], zeros, None, ctrl._loop_invariants(K))


def test_sample_step_slack_and_status_at_the_feasibility_threshold():
    """Residual ``max(0, b - A (v^f - v))`` per sample and row, non-finite rows void (slack 0), status SOLVED iff every
    row's residual is at most ``1e-6 (1 + |b_j|)`` (float64). Rows ``d_1 >= 1``, ``-d_1 >= s - 1`` contradict by ``s``:
    the least-violating point leaves ``s`` on one of them, whose ``|b_j|`` is 1 or ``1 - s``, so the threshold is
    ``2e-6`` up to ``1e-12``; ``s = 1.5e-6`` is within it, ``2.5e-6`` is not."""
    s = torch.tensor([0.0, 1.5e-6, 2.5e-6, 0.1, 0.0, 0.0], dtype=D)
    A = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=D).expand(1, 6, 2, 2).clone()
    b = torch.stack((torch.ones(6, dtype=D), s - 1.0), -1)[None]
    A[0, 0, 1], b[0, 0] = torch.tensor([0.0, 1.0], dtype=D), torch.tensor([0.5, -1.0], dtype=D)  # feasible: d = (0.5, 0)
    b[0, 4, 0], b[0, 5, 0] = torch.inf, torch.nan  # a blown-up sample's rows: skipped
    vf, du, status, slack = _given_rows_step(A, b)
    torch.testing.assert_close(du, vf)  # u = 0
    torch.testing.assert_close(vf[0, 0], torch.tensor([0.5, 0.0], dtype=D))
    torch.testing.assert_close(vf[0, 4:], torch.tensor([[0.0, 0.0], [0.0, 0.0]], dtype=D))  # -d_1 >= -1 holds at 0
    torch.testing.assert_close(slack.amax(-1)[0], s, rtol=0, atol=1e-12)
    assert float(slack[0, 4, 0]) == 0.0 and float(slack[0, 5, 0]) == 0.0 and bool((slack >= 0).all())
    residual = (b - (A @ vf.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
    torch.testing.assert_close(slack[0, :4], residual[0, :4], rtol=0, atol=1e-15)
    assert status[0, :5].tolist() == [Status.SOLVED.value] * 2 + [Status.INFEASIBLE.value] * 2 + [Status.SOLVED.value]


def test_sample_step_screens_large_batches_and_reports_uncertified_samples():
    """``screen="auto"`` at ``E K J^2 = 1 * 1024 * 8^2 = 2^16`` screens to 2 rows: the samples it certifies (and the
    re-solved share) get the full projection (status not INACCURATE), the others keep the screened point,
    which violates some row, and are reported INACCURATE; ``screen=None`` gives the full projection everywhere."""
    gen = torch.Generator().manual_seed(0)
    K, J = 1024, 8
    A, b = _random_rows(gen, K, J, 2)  # feasible everywhere (around a point z0), many rows near binding
    A, b = A[None], b[None]
    d_full, feasible, _ = min_norm_correction(A, b)
    assert bool(feasible.all())
    runs = {screen: _given_rows_step(A, b, screen=screen) for screen in ("auto", None)}
    vf, _, status, slack = runs[None]
    assert bool((status == Status.SOLVED.value).all())
    torch.testing.assert_close(vf, d_full)
    vf, _, status, slack = runs["auto"]
    reported = status == Status.INACCURATE.value
    assert int(reported.sum()) > K // 4  # screening left many samples uncertified in this batch
    torch.testing.assert_close(vf[~reported], d_full[~reported])
    assert bool((slack[reported].amax(-1) > 1e-6).all())  # not the optimum: a row is violated
    assert bool((status[~reported] == Status.SOLVED.value).all())


def test_screened_correction_skips_its_re_solve_only_where_it_changes_nothing(monkeypatch):
    """Eager on a CPU, ``min_norm_correction`` skips the re-solve of the uncertified share when every screened
    point is certified: the same ``d``, ``feasible`` and ``exact`` as the fixed-size path compile takes, on
    batches with and without uncertified instances."""
    gen = torch.Generator().manual_seed(11)
    for near in (False, True):  # every row slack at 0 (all certified), rows around a point away from 0 (some not)
        A, r = _random_rows(gen, 300, 12, 2)
        if not near:
            r = -1.0 - torch.rand(300, 12, generator=gen, dtype=D)
        eager = min_norm_correction(A, r, screen=2)
        with monkeypatch.context() as mp:
            mp.setattr(torch.compiler, "is_compiling", lambda: True)
            fixed = min_norm_correction(A, r, screen=2)
        for x, y in zip(eager, fixed):
            assert torch.equal(x, y)
        if near:
            assert not bool(eager[2].all())  # some uncertified: the re-solve ran in both
        else:
            assert bool(eager[2].all())  # every instance certified: the re-solve was skipped
