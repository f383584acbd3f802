"""The tuning API: the differentiable closed loop against finite differences and the other backend, truncation,
repeated backward passes, finished environments, the learned gain, per-environment goals, the evaluation."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from helpers import run_script

from torch_mppi_cbf import MPPICBF, GoalCost, Unicycle, run_episode
from torch_mppi_cbf.sim.scenarios import Scenario
from torch_mppi_cbf.tuning import ClassKNet, ClosedLoop, SceneBatch, evaluate, fit, mean_gain, rollout

# Two scenes with different obstacle counts (padding), starts and goals; the second one with a disturbance
# (the stochastic plant). Both head at an obstacle close ahead, so the CBF rows are active.
SCENES = (
    Scenario(start=(0.0, 0.0, 0.0), goal=(4.0, 0.0), obstacles=[(0.9, 0.05, 0.5)]),
    Scenario(start=(0.0, 0.0, 0.7), goal=(3.0, 3.0), obstacles=[(0.8, 0.7, 0.4), (0.2, 1.5, 0.3)], disturbance=0.5),
)
WEIGHTS = dict(cost=1e-2, safety=1.0, progress=1.0)


pytestmark = pytest.mark.usefixtures("one_thread")


def _controller(scenes: SceneBatch, **kw):
    opts = dict(num_samples=12, horizon=5, alpha=1.0)
    opts.update(kw)
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)  # built in float64 (not converted: the gains stay exact)
    try:
        return scenes.controller(**opts)
    finally:
        torch.set_default_dtype(default)


def _objective(log_alpha: float, log_c: float, steps: int, bptt: str, **kw) -> torch.Tensor:
    scenes = SceneBatch.from_scenarios(SCENES)
    ctrl = _controller(scenes, **kw)
    with torch.no_grad():
        ctrl.log_alpha.fill_(log_alpha)
        ctrl.log_c.fill_(log_c)
    return ctrl, rollout(ctrl, scenes, steps, seed=3, bptt=bptt)


def _grad(steps: int, bptt: str, **kw):
    ctrl, r = _objective(0.0, 1.0, steps, bptt, **kw)
    return torch.autograd.grad(r.loss(**WEIGHTS), (ctrl.log_alpha, ctrl.log_c)), r


def test_full_bptt_gradient_matches_central_differences_and_truncation_drops_paths():
    # the paper's objective: on these scenes its truncated gradient differs measurably from the full one
    (g_alpha, g_c), r = _grad(3, "full", objective="paper")
    assert r.actions.dtype == torch.float64 and not r.reached.any() and r.active.all()
    assert abs(float(g_alpha)) > 1e-3 and abs(float(g_c)) > 1e-3  # both gains matter here

    def f(la: float, lc: float) -> float:
        with torch.no_grad():  # same seeds: the controller's and every plant's noise are identical
            return float(_objective(la, lc, 3, "full", objective="paper")[1].loss(**WEIGHTS))

    eps = 1e-5
    fd_alpha = (f(eps, 1.0) - f(-eps, 1.0)) / (2 * eps)
    fd_c = (f(0.0, 1.0 + eps) - f(0.0, 1.0 - eps)) / (2 * eps)
    assert float(g_alpha) == pytest.approx(fd_alpha, rel=1e-5, abs=1e-8)
    assert float(g_c) == pytest.approx(fd_c, rel=1e-5, abs=1e-8)

    # the truncated gradient lacks the paths through the handed-over nominals: measurably different
    (t_alpha, t_c), _ = _grad(3, "truncated", objective="paper")
    assert abs(float(t_alpha) - fd_alpha) > 1e-3 * abs(fd_alpha) + 1e-6
    assert abs(float(t_c) - fd_c) > 1e-3 * abs(fd_c) + 1e-6
    # with one control step there is no handed-over nominal: both are the same gradient
    (a1, c1), _ = _grad(1, "full")
    (b1, d1), _ = _grad(1, "truncated")
    assert float(a1) == float(b1) and float(c1) == float(d1) and float(a1) != 0.0


def test_native_and_cvxpylayers_backends_give_the_same_closed_loop_gradient():
    scenes = SceneBatch.from_scenarios(SCENES[:1])
    grads, converged = [], {"native": [], "cvxpylayers": []}
    for backend in ("native", "cvxpylayers"):
        ctrl = _controller(scenes, num_samples=4, horizon=2, backend=backend)
        # every solve's converged flags (the solver's fourth output)
        ctrl.layer.solver.register_forward_hook(lambda mod, args, out, seen=converged[backend]: seen.append(bool(out[3].all())))
        r = rollout(ctrl, scenes, 2, seed=1, bptt="full")
        grads.append(torch.stack(torch.autograd.grad(r.loss(**WEIGHTS), (ctrl.log_alpha, ctrl.log_c))))
    native, cvx = grads
    assert (native.abs() > 1e-4).all() and torch.isfinite(cvx).all() and all(converged["native"])
    # The same gradient where SCS converges on every program of the loop; a program it stops short on
    # (which depends on how its iterations round on the machine) has a usable point, not the optimum.
    assert converged["cvxpylayers"]
    if all(converged["cvxpylayers"]):
        torch.testing.assert_close(cvx, native, rtol=1e-4, atol=1e-7)

    # and both are the derivative of this closed loop: central differences of the (native) objective
    def f(la: float, lc: float) -> float:
        ctrl = _controller(scenes, num_samples=4, horizon=2)
        with torch.no_grad():
            ctrl.log_alpha.fill_(la)
            ctrl.log_c.fill_(lc)
            return float(rollout(ctrl, scenes, 2, seed=1, bptt="full").loss(**WEIGHTS))

    la, lc, eps = float(ctrl.log_alpha.detach()), float(ctrl.log_c.detach()), 1e-5
    fd = torch.tensor([(f(la + eps, lc) - f(la - eps, lc)) / (2 * eps), (f(la, lc + eps) - f(la, lc - eps)) / (2 * eps)],
                      dtype=torch.float64)  # fmt: skip
    torch.testing.assert_close(native, fd, rtol=1e-5, atol=1e-8)
    if all(converged["cvxpylayers"]):
        torch.testing.assert_close(cvx, fd, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("bptt", ["truncated", "full"])
def test_two_rollouts_and_two_backward_passes(bptt):
    scenes = SceneBatch.from_scenarios(SCENES)
    ctrl = _controller(scenes)
    grads = []
    for seed in (0, 1):
        r = rollout(ctrl, scenes, 2, seed=seed, bptt=bptt)
        ctrl.zero_grad()
        r.loss().backward()
        grads.append(ctrl.log_alpha.grad.clone())
    assert all(torch.isfinite(g) and g != 0 for g in grads) and grads[0] != grads[1]
    # windows of one episode: each run starts from detached states and nominal
    loop = ClosedLoop(ctrl, scenes, seed=0)
    for _ in range(2):
        ctrl.zero_grad()
        loop.run(2, bptt=bptt).loss().backward()
        assert torch.isfinite(ctrl.log_c.grad)
    assert loop.t == 4


def test_finished_environments_stop_contributing():
    at_goal = Scenario(start=(4.0, 4.0, 0.0), goal=(4.0, 4.0), obstacles=[(2.2, 2.0, 0.5)])
    scenes = SceneBatch.from_scenarios([SCENES[0], at_goal])
    ctrl = _controller(scenes)
    r = rollout(ctrl, scenes, 3, seed=0)
    assert r.active[0].all() and not r.active[1].any() and r.reached.tolist() == [False, True]
    assert (r.states[1] == r.states[1, :1]).all()  # frozen at the goal
    for term in (r.cost, r.safety, r.progress):
        assert term[0] != 0 and term[1] == 0
    grads = torch.autograd.grad(r.cost[1] + r.safety[1] + r.progress[1], (ctrl.log_alpha, ctrl.log_c), allow_unused=True)
    assert all(g is None or g == 0 for g in grads)


def test_learned_gain_starts_as_the_scalar_and_gets_gradients():
    scenes = SceneBatch.from_scenarios(SCENES)
    scalar = _controller(scenes, alpha=2.0)
    r_s = rollout(scalar, scenes, 2, seed=0)
    r_s.loss(**WEIGHTS).backward()
    net = ClassKNet(init_gain=2.0).double()
    learned = _controller(scenes, alpha=net)
    assert learned.alpha_net is net and learned.log_alpha is None
    r_n = rollout(learned, scenes, 2, seed=0)
    r_n.loss(**WEIGHTS).backward()
    # the last layer starts at zero: k = kappa = 2 everywhere, the same closed loop and gain gradient (up to
    # the rounding of exp(log 2) softplus(0) / ln 2 against exp(log 2), ~1e-16, amplified along the loop)
    torch.testing.assert_close(r_n.states, r_s.states, rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(net.log_scale.grad, scalar.log_alpha.grad, rtol=1e-6, atol=1e-9)
    assert net.net[-1].weight.grad.abs().sum() > 0
    # once the output layer is non-zero the hidden layers learn too
    with torch.no_grad():
        net.net[-1].weight.normal_(0, 0.3, generator=torch.Generator().manual_seed(0))
    net.zero_grad()
    rollout(learned, scenes, 2, seed=0).loss(**WEIGHTS).backward()
    assert net.net[0].weight.grad.abs().sum() > 0
    # the gain penalty: alpha for a scalar; for the net the mean k over the near rows it used
    torch.testing.assert_close(mean_gain(scalar, r_s), torch.tensor(2.0, dtype=torch.float64))
    k = net(r_n.h[:, :-1], r_n.states[:, :-1])
    near = (r_n.h[:, :-1] < 1.0) & r_n.active[..., None]
    assert 0 < near.sum() < near.numel()  # some rows near, some not: the mask matters
    torch.testing.assert_close(mean_gain(learned, r_n), k[near].mean())
    h = torch.tensor([[-0.2, 0.0, 0.3, 5.0, 1e6]], dtype=torch.float64)
    assert (net(h, torch.zeros(1, 3, dtype=torch.float64)) > 0).all()


def test_goal_cost_per_environment_goals_match_one_cost_per_goal():
    goals = torch.tensor([[4.0, 4.0], [1.0, -2.0], [0.0, 3.0]])
    x, u = torch.randn(3, 5, 7, 3), torch.randn(3, 5, 7, 2)
    batched = GoalCost(goals, v_des=1.5)(x, u, Unicycle())
    for e in range(3):
        torch.testing.assert_close(batched[e], GoalCost(goals[e], v_des=1.5)(x[e], u[e], Unicycle()))
    with pytest.raises(ValueError, match=r"goal: expected a finite tensor of shape \(2,\) or \(E, 2\), got shape \(2, 3\)"):
        GoalCost(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="goal: expected a finite tensor .* got NaN or inf"):
        GoalCost([float("nan"), 0.0])


def test_scene_batch_and_closed_loop_validation():
    other_dt = dataclasses.replace(SCENES[0], dt=0.1)
    with pytest.raises(ValueError, match=r"scenarios: expected one dt for the batch"):
        SceneBatch.from_scenarios([SCENES[0], other_dt])
    with pytest.raises(ValueError, match="scenarios: expected at least one Scenario"):
        SceneBatch.from_scenarios([])
    with pytest.raises(ValueError, match=r"scenarios: expected one model for the batch"):
        SceneBatch.from_scenarios([SCENES[0], SCENES[0].with_dynamics("double-integrator")])
    with pytest.raises(ValueError, match=r"scenarios: expected one u_max for the batch"):
        SceneBatch.from_scenarios([SCENES[0], dataclasses.replace(SCENES[0], u_max=(1.0, 1.0))])
    # every obstacle kind batches (the tuning loop and the engine share one SceneBatch): a box scene's row
    # beside a circle scene's, each padded where the other has none
    box = Scenario(start=(0, 0, 0), goal=(4, 0), obstacles=[{"type": "box", "center": [2, 0], "size": [1, 1]}])
    mixed = SceneBatch.from_scenarios([SCENES[0], box])
    rows = mixed.barrier().double()(torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(rows, torch.tensor([[0.1**2 + 0.05**2 - 0.25, 1e6], [1e6, 0.5]], dtype=torch.float64))
    scenes = SceneBatch.from_scenarios(SCENES)
    ctrl = _controller(scenes)
    with pytest.raises(ValueError, match="controller: built for num_envs=2, the scenes have E = 1"):
        ClosedLoop(ctrl, SceneBatch.from_scenarios(SCENES[:1]), seed=0)
    with pytest.raises(ValueError, match="seeds: expected 2 ints"):
        ClosedLoop(ctrl, scenes, seed=0, seeds=[1])
    with pytest.raises(ValueError, match="bptt: must be one of"):
        ClosedLoop(ctrl, scenes, seed=0).run(2, bptt="none")
    with pytest.raises(ValueError, match="steps: expected a positive int"):
        ClosedLoop(ctrl, scenes, seed=0).run(0)


def test_actuator_limits_reach_the_controller_and_saturate_the_executed_plant():
    limited = [dataclasses.replace(s, u_min=(0.0, -1.0), u_max=(0.8, 1.0)) for s in SCENES]
    scenes = SceneBatch.from_scenarios(limited)
    assert scenes.limited and list(scenes.u_max) == [0.8, 1.0]
    ctrl = _controller(scenes)
    assert ctrl.u_min.tolist() == [0.0, -1.0] and ctrl.u_max.tolist() == [0.8, 1.0]  # the scenes' limits by default
    # a controller without limits commands more than the actuators deliver: the executed (deterministic)
    # robot moves at the saturated speed, dt * 0.8 per step
    free = SceneBatch.from_scenarios([Scenario(start=(0, 0, 0), goal=(4, 0), obstacles=[(2.0, 3.0, 0.5)], u_max=(0.8, 1.0))])
    # (the paper's objective: explore's programs keep the spread and slow the mean down near the obstacle's rows)
    wide = _controller(free, u_min=None, u_max=None, u_init=[2.0, 0.0], objective="paper")
    assert not torch.isfinite(wide.u_max).any()
    r = rollout(wide, free, 3, seed=0)
    assert (r.actions[0, :, 0] > 0.8).all()
    moved = torch.linalg.vector_norm(r.states[0, 1:, :2] - r.states[0, :-1, :2], dim=-1)
    torch.testing.assert_close(moved, torch.full_like(moved, 0.8 * SCENES[0].dt), rtol=1e-9, atol=1e-12)


def test_evaluate_reproduces_run_episode_and_tells_deadlock_from_timeout():
    noisy = Scenario(start=(0, 0, 0), goal=(2, 0), obstacles=[(1.0, 0.25, 0.3)], max_steps=60, disturbance=0.5)
    scenes = SceneBatch.from_scenarios([noisy])
    torch.set_default_dtype(torch.float64)
    try:  # the same controller for one scene (unbatched barrier and goal)
        single = MPPICBF(noisy.dynamics(), noisy.cost(), noisy.barrier(), num_samples=16, horizon=20, alpha=5.0)
    finally:
        torch.set_default_dtype(torch.float32)
    ref = run_episode(single, noisy, seed=4)
    ev = evaluate(_controller(scenes, num_samples=16, horizon=20, alpha=single.alpha.item()), scenes, seed=4)
    assert ref.success and ev.success.tolist() == [True] and int(ev.steps[0]) == ref.steps
    torch.testing.assert_close(ev.states[0, : ref.steps + 1], ref.states, rtol=0, atol=1e-12)

    # a wall across the way (stalls in front of it) and a free run cut short by its step limit
    wall = Scenario(start=(0, 0, 0), goal=(4, 0), obstacles=[(1.2, y, 0.5) for y in (-1.8, -0.9, 0.0, 0.9, 1.8)], max_steps=40)
    short = Scenario(start=(0, 0, 0), goal=(4, 0), obstacles=[(2.0, 3.0, 0.5)], max_steps=15)
    scenes = SceneBatch.from_scenarios([wall, short])
    ev = evaluate(_controller(scenes, num_samples=16, horizon=10, alpha=5.0), scenes, seed=0, deadlock_window=20)
    assert ev.steps.tolist() == [40, 15] and not ev.reached.any() and not ev.collided.any()
    assert ev.deadlocked.tolist() == [True, False] and ev.timed_out.tolist() == [False, True]
    assert ev.summary()["deadlock_rate"] == 0.5


def test_tune_script_quick(tmp_path):
    summary = run_script("tune.py")["main"](["--quick", "--out", str(tmp_path)])
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["command"].startswith("python scripts/tune.py --quick")
    for block in ("before", "after"):
        for key in ("alpha", "c", "success_rate", "collision_rate", "deadlock_rate", "median_steps"):
            assert key in on_disk[block]
    assert on_disk["before"]["alpha"] == 0.5 and on_disk["after"]["alpha"] == pytest.approx(summary["history"][-1]["alpha"])
    assert on_disk["after"]["alpha"] != 0.5 and len(on_disk["history"]) == 3  # three Adam steps moved it
    assert (tmp_path / "loss.png").stat().st_size > 0 and any((tmp_path / "tb").iterdir())
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 2 * on_disk["before"]["episodes"]
    script = run_script("tune.py")
    rows = script["table"]([str(tmp_path / "summary.json")]).splitlines()[2:]
    assert [r.split("|")[2].strip() for r in rows] == ["before", "after"]
    assert rows[1].split("|")[3].strip() == f"{on_disk['after']['alpha']:.3g}"
    # the grid alone, at a given c
    only = script["main"](["--quick", "--grid-only", "--grid", "5", "--grid-c", "2.0", "--out", str(tmp_path / "grid")])
    assert [(g["alpha"], g["c"], g["episodes"]) for g in only["grid"]] == [(5.0, 2.0, 2)]
    assert json.loads((tmp_path / "grid" / "grid.json").read_text())["grid"] == only["grid"]
    with pytest.raises(SystemExit):
        script["main"](["--quick", "--grid-only", "--grid", "5"])  # no --grid-c


def test_tune_bench_step_quick(tmp_path, capsys):
    bench = tmp_path / "BENCHMARKS.md"
    run_script("tune.py")["main"](
        ["--bench-step", "--quick", "--bench-output", str(bench)]
    )
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| float")]
    assert [r.split("|")[1].strip() for r in rows] == ["float32", "float64"]
    assert all(float(r.split("|")[4]) > 0 for r in rows) and not bench.exists()  # --quick only prints


def test_fit_restarts_episodes_clips_and_projects():
    at_goal = Scenario(start=(4.0, 4.0, 0.0), goal=(4.0, 4.0), obstacles=[(2.2, 2.0, 0.5)])
    scenes = SceneBatch.from_scenarios([SCENES[0], at_goal])
    ctrl = _controller(scenes, num_samples=8, horizon=4)
    opt = torch.optim.SGD([ctrl.log_alpha, ctrl.log_c], lr=10.0)
    low = float(ctrl.log_c.detach()) + 0.5  # above the start and beyond what a clipped step reaches: projected onto it
    records = fit(ctrl, scenes, opt, iterations=3, window=2, min_active=0.6, weights=WEIGHTS,
                  bounds={ctrl.log_c: (low, None)}, max_grad_norm=1e-3)  # fmt: skip
    # half the scenes start finished (< min_active): every iteration begins a new batch of episodes
    assert [r["episode"] for r in records] == [0, 1, 2] and all(r["step"] == 0 for r in records)
    assert float(ctrl.log_c.detach()) == pytest.approx(low, abs=1e-12)
    assert abs(float(ctrl.log_alpha.detach())) <= 3 * 10.0 * 1e-3 + 1e-12  # clipped: lr * 1e-3 per step at most
    assert all(r["grad_norm"] > 1e-3 for r in records)  # the clipping was active
    with pytest.raises(ValueError, match="min_active: expected a share in"):
        fit(ctrl, scenes, opt, iterations=1, min_active=0.0)


def test_one_seeding_rule_plant_of_environment_e_runs_episode_seed_seed_plus_e():
    """The loops' one rule: environment ``e`` of a batch run from ``seed`` runs episode seed ``seed + e`` and its
    plant is seeded with ``plant_seed(seed + e)``, as the engine seeds a batch of consecutive episodes
    (``run_batch``: ``plant_seed(episode.seed)``). A rule of the tuning loop's own, ``plant_seed(seed) + e``,
    agrees with it for ``E = 1`` (and environment 0) and gives other disturbance draws for the environments
    ``e >= 1`` of a stochastic batch: tuning results of such batches depend on which rule holds."""
    from torch_mppi_cbf.sim.plant import Plant, plant_seed

    noisy = dataclasses.replace(SCENES[1], disturbance=0.7)
    scenes = SceneBatch.from_scenarios([noisy, noisy, noisy])
    ctrl = _controller(scenes)
    loop = ClosedLoop(ctrl, scenes, seed=5)
    x = torch.zeros(3, dtype=torch.float64)
    drawn = loop.plant.noise((3,), x)
    for e in range(3):
        alone = Plant(noisy.dynamics(), 0.7, seed=plant_seed(5 + e)).noise((), x)
        assert torch.equal(drawn[e], alone), e
    offset = Plant(noisy.dynamics(), 0.7, seed=plant_seed(5) + 1).noise((), x)
    assert not torch.equal(drawn[1], offset)
    # explicit episode seeds
    assert torch.equal(ClosedLoop(ctrl, scenes, seed=5, seeds=[9, 8, 7]).plant.noise((3,), x)[2],
                       Plant(noisy.dynamics(), 0.7, seed=plant_seed(7)).noise((), x))


def test_evaluate_deadlock_is_the_engines_rule_at_least_a_window_of_steps():
    """One deadlock test (:meth:`Rules.deadlocked`): an unreached episode is deadlocked only if it ran at least
    ``W`` steps. A test that compares shorter episodes against their start would call a robot held still for
    15 steps with ``W = 20`` deadlocked; the engine's records (and this evaluation) call it a timeout."""
    held = [Scenario(start=(0, 0, 0), goal=(4, 0), obstacles=[(2.0, 3.0, 0.5)], max_steps=n, u_min=(0.0, -1.0),
                     u_max=(0.0, 1.0)) for n in (15, 25)]  # the actuators deliver no speed: the robot stays put
    scenes = SceneBatch.from_scenarios(held)
    ev = evaluate(_controller(scenes, u_min=None, u_max=None), scenes, seed=0, deadlock_window=20)
    assert ev.steps.tolist() == [15, 25] and bool((ev.states[..., :2] == 0).all())
    assert ev.deadlocked.tolist() == [False, True] and ev.timed_out.tolist() == [True, False]
