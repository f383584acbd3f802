"""Scenarios, the episode runner, TensorBoard logging, plotting and the command line (paper Sec. V)."""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import re
import os
import statistics
import subprocess
import sys
from dataclasses import dataclass

import pytest
import torch
from torch import nn

import torch_mppi_cbf
from torch_mppi_cbf.app import cli
from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import Unicycle
from torch_mppi_cbf.app.plotting import plot_costs, plot_samples, plot_trajectories
from torch_mppi_cbf.sim.runner import EpisodeResult, build_controller, run_episode
from torch_mppi_cbf.sim.scenarios import Scenario, narrow, single

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------- stand-in controller
@dataclass
class _Diag:
    """Diagnostics in the contract's shape (single environment)."""

    states: torch.Tensor  # (K, T+1, n)
    costs: torch.Tensor  # (K,)
    weights: torch.Tensor  # (K,)
    ess: torch.Tensor  # ()
    safe_fraction: torch.Tensor  # ()


class ProportionalController(nn.Module):
    """Turn towards the goal and drive at ``v_des`` (slower near it); fake ``last`` diagnostics.

    ``noise`` > 0 adds generator noise to the action so seeding can be observed; ``nan_at`` returns a
    NaN action at that call.
    """

    def __init__(self, scenario: Scenario, K: int = 6, T: int = 4, noise: float = 0.0, nan_at: int | None = None):
        super().__init__()
        self.goal = scenario.goal_tensor()
        self.v_des, self.K, self.T, self.noise, self.nan_at = scenario.v_des, K, T, noise, nan_at
        self.generator = torch.Generator().manual_seed(12345)
        self.calls = 0
        self.resets = 0
        self.last = None

    def reset(self, seed: int | None = None) -> None:
        self.resets += 1
        if seed is not None:
            self.generator.manual_seed(seed)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e = self.goal - x[:2]
        dist = torch.linalg.vector_norm(e)
        err = torch.atan2(e[1], e[0]) - x[2]
        err = torch.atan2(err.sin(), err.cos())
        u = torch.stack((torch.clamp(4.0 * dist, max=self.v_des), 8.0 * err))
        u = u + self.noise * torch.randn(2, generator=self.generator, dtype=u.dtype)
        states = x.expand(self.K, self.T + 1, 3) + torch.linspace(0, 1, self.K)[:, None, None]
        self.last = _Diag(states=states, costs=torch.arange(self.K, dtype=torch.float64) + self.calls,
                          weights=torch.full((self.K,), 1.0 / self.K), ess=torch.tensor(0.5 * self.K),
                          safe_fraction=torch.tensor(0.25 + 0.5 * (self.calls % 2)))
        if self.calls == self.nan_at:
            u = torch.full_like(u, math.nan)
        self.calls += 1
        return u


class ListWriter:
    """Collects ``add_scalar`` calls (the SummaryWriter subset run_episode uses)."""

    def __init__(self):
        self.scalars: dict[str, list[tuple[int, float]]] = {}

    def add_scalar(self, tag, value, step):
        self.scalars.setdefault(tag, []).append((step, value))


def _open_scenario(**kw) -> Scenario:
    base = dict(start=(0.0, 0.0, 0.0), goal=(2.0, 1.0), obstacles=[(5.0, 5.0, 0.5)])
    base.update(kw)
    return Scenario(**base)


# ----------------------------------------------------------------------------- scenarios
def test_scenario_json_round_trip(tmp_path):
    for s in (single(), narrow(0.1), Scenario(start=[1, 2, 0.3], goal=[-1, 4], obstacles=[[0, 0, 1], [3, 1, 0.2]],
                                               v_des=1.5, dt=0.1, goal_tolerance=0.2, max_steps=17)):
        path = tmp_path / "s.json"
        s.to_json(path)
        back = Scenario.from_json(path)
        assert back == s
        data = json.loads(path.read_text())
        assert sorted(data) == sorted(Scenario.field_names())
        assert Scenario.from_dict(data) == s


def test_cost_scale_multiplies_the_controllers_cost_not_the_reported_one():
    """``cost_scale = s``: the scenario's and the batch's ``GoalCost`` are ``s`` times the paper's closed form
    ``10 ||p_d - p||^2 + (v_d - v)^2`` (the unicycle's ``v = u_0``); ``running_cost`` stays the closed form."""
    from torch_mppi_cbf.sim.loop import SceneBatch, running_cost

    gen = torch.Generator().manual_seed(0)
    x = torch.randn(7, 3, generator=gen, dtype=torch.float64)
    u = torch.randn(7, 2, generator=gen, dtype=torch.float64)
    paper = 10.0 * ((torch.tensor([4.0, 4.0], dtype=torch.float64) - x[:, :2]) ** 2).sum(-1) + (2.0 - u[:, 0]) ** 2
    scaled = Scenario.from_dict({**single().to_dict(), "cost_scale": 100.0})
    dyn = Unicycle().double()
    torch.testing.assert_close(scaled.cost().double()(x, u, dyn), 100.0 * paper)
    torch.testing.assert_close(single().cost().double()(x, u, dyn), paper)
    batch = SceneBatch([scaled, dataclasses.replace(narrow(), cost_scale=100.0)])
    torch.testing.assert_close(batch.cost().double()(x.expand(2, 7, 3), u, dyn), 100.0 * paper.expand(2, 7))
    torch.testing.assert_close(running_cost(scaled, x, u), paper)
    with pytest.raises(ValueError, match="one cost_scale"):
        SceneBatch([scaled, single()])


def _write(tmp_path, data) -> str:
    path = tmp_path / "bad.json"
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return str(path)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d.pop("goal"), r"'goal': missing"),
        (lambda d: d.pop("start"), r"'start': missing"),
        (lambda d: d.update(start=[0.0, 0.0]), r"'start': expected 3 numbers"),
        (lambda d: d.update(goal=[1.0, 2.0, 3.0]), r"'goal': expected 2 numbers"),
        (lambda d: d.update(obstacles=[[1.0, 2.0]]), r"'obstacles\[0\]': expected 3 numbers"),
        (lambda d: d.update(obstacles=[[2.2, 2.0, -0.5]]), r"'obstacles\[0\]': expected a radius r > 0"),
        (lambda d: d.update(obstacles=[]), r"'obstacles': expected at least one"),
        (lambda d: d.update(v_des="fast"), r"'v_des': expected a number"),
        (lambda d: d.update(start=[0, "x", 0]), r"'start\[1\]': expected a number"),
        (lambda d: d.update(dt=True), r"'dt': expected a number"),
        (lambda d: d.update(dt=0.0), r"'dt': expected a number > 0"),
        (lambda d: d.update(goal_tolerance=-1), r"'goal_tolerance': expected a number > 0"),
        (lambda d: d.update(max_steps=20.5), r"'max_steps': expected a positive integer"),
        (lambda d: d.update(max_steps=0), r"'max_steps': expected a positive integer"),
        (lambda d: d.update(speed=2.0), r"'speed': unknown field"),
        (lambda d: d.update(goal=[2.2, 2.1]), r"'goal': inside obstacles\[0\]"),
        (lambda d: d.update(cost_scale=0.0), r"'cost_scale': expected a number > 0"),
    ],
)
def test_scenario_file_errors_name_the_field(tmp_path, edit, match):
    data = single().to_dict()
    edit(data)
    with pytest.raises(ValueError, match=match):
        Scenario.from_json(_write(tmp_path, data))


def test_scenario_file_invalid_json_and_missing_file(tmp_path):
    with pytest.raises(ValueError, match=r"invalid JSON at line 1"):
        Scenario.from_json(_write(tmp_path, '{"start": [0, 0, 0],'))
    with pytest.raises(ValueError, match=r"expected a JSON object"):
        Scenario.from_json(_write(tmp_path, "[1, 2]"))
    with pytest.raises(ValueError, match=r"cannot be read"):
        Scenario.from_json(tmp_path / "nope.json")


def test_builtin_single_is_paper_v_b():
    s = Scenario.builtin("single")
    assert s.start[:2] == (0.0, 0.0) and s.goal == (4.0, 4.0)
    assert s.obstacles == ((2.2, 2.0, 0.5),)
    assert (s.v_des, s.dt) == (2.0, 0.05)
    with pytest.raises(ValueError, match=r"scenario: must be one of"):
        Scenario.builtin("double")


@pytest.mark.parametrize("gap", [0.1, 0.2, 0.4])
def test_builtin_narrow_geometry(gap):
    s = Scenario.builtin("narrow", gap=gap) if gap != 0.2 else Scenario.builtin("narrow")
    obs = torch.tensor(s.obstacles, dtype=torch.float64)
    assert obs.shape == (3, 3)
    centres, radii = obs[:, :2], obs[:, 2]
    assert torch.equal(radii, torch.full((3,), 0.5, dtype=torch.float64))
    torch.testing.assert_close(centres.sum(-1), torch.full((3,), 4.0, dtype=torch.float64), rtol=0, atol=1e-12)
    assert any(torch.allclose(c, torch.tensor([2.0, 2.0], dtype=torch.float64)) for c in centres)
    # Order the circles along the line and measure the surface gaps between neighbours.
    order = torch.argsort(centres[:, 0])
    c, r = centres[order], radii[order]
    gaps = torch.linalg.vector_norm(c[1:] - c[:-1], dim=-1) - r[1:] - r[:-1]
    torch.testing.assert_close(gaps, torch.full((2,), gap, dtype=torch.float64), rtol=0, atol=1e-12)
    # The straight start-goal segment x = y is blocked by the middle circle.
    assert float(s.min_barrier(torch.tensor([2.0, 2.0], dtype=torch.float64))) < 0


def test_narrow_rejects_bad_gap():
    with pytest.raises(ValueError, match=r"gap: expected a surface gap > 0"):
        narrow(gap=0.0)
    with pytest.raises(ValueError, match=r"'gap': expected a number"):
        narrow(gap="wide")


def test_min_barrier_matches_circle_obstacles():
    s = narrow(0.2)
    x = torch.randn(50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 2 + 2
    obs = s.obstacle_tensor()
    ref = CircleObstacles(obs[:, :2], obs[:, 2]).double()(x).amin(-1)
    torch.testing.assert_close(s.min_barrier(x[:, :2]), ref)


# ----------------------------------------------------------------------------- seeds / summary
@pytest.mark.parametrize("text", ["3", "3:3", "4:2", "a:b", "-1:2", "1:2:3", "", ":"])
def test_parse_seeds_errors(text):
    with pytest.raises(ValueError, match=r"--seeds: expected A:B"):
        cli.parse_seeds(text)


def test_parse_seeds_range():
    assert cli.parse_seeds("0:3") == range(0, 3)
    assert list(cli.parse_seeds("5:7")) == [5, 6]


def test_summarize_statistics():
    keys = ("seed", "reached", "collided", "steps", "min_barrier", "safe_sample_fraction", "ms_per_step")
    rows = [
        (0, True, False, 10, 0.3, 0.2, 5.0),
        (1, True, True, 20, -0.1, 0.4, 1.0),
        (2, False, False, 30, 0.2, None, 3.0),
        (3, True, False, 41, 0.1, 0.9, 2.0),
    ]
    recs = [dict(zip(keys, row)) for row in rows]
    s = cli.summarize(recs)
    assert list(s) == list(cli.SUMMARY_KEYS)
    assert s["success_rate"] == 2 / 4  # seeds 0 and 3 (seed 1 collided, seed 2 did not reach)
    assert s["collision_rate"] == 1 / 4
    assert s["median_steps"] == (10 + 41) / 2  # successful episodes only
    assert s["mean_safe_sample_fraction"] == pytest.approx((0.2 + 0.4 + 0.9) / 3)
    assert s["median_ms_per_step"] == (2.0 + 3.0) / 2
    none = cli.summarize([dict(recs[2])])
    assert none["median_steps"] is None and none["success_rate"] == 0.0
    assert none["mean_safe_sample_fraction"] is None
    with pytest.raises(ValueError, match="records"):
        cli.summarize([])


# ----------------------------------------------------------------------------- run_episode
def test_run_episode_reaches_and_stops():
    s = _open_scenario(max_steps=500)
    ctrl = ProportionalController(s)
    writer = ListWriter()
    res = run_episode(ctrl, s, writer=writer, record_samples_at=(0, 3, 10_000))
    assert res.reached and not res.collided and res.failure is None
    S = res.steps
    assert 0 < S < 500 and ctrl.calls == S and ctrl.resets == 1
    assert res.states.shape == (S + 1, 3) and res.actions.shape == (S, 2)
    for name in ("step_costs", "safe_fraction", "ess", "solver_ms", "step_ms"):
        assert getattr(res, name).shape == (S,), name
    assert res.min_barrier.shape == (S + 1,)
    goal = s.goal_tensor()
    dist = torch.linalg.vector_norm(res.states[:, :2] - goal, dim=-1)
    # Stopped at the first state within tolerance.
    assert dist[-1] <= s.goal_tolerance and bool((dist[:-1] > s.goal_tolerance).all())
    # The executed trajectory is the unicycle's Euler rollout of the recorded actions.
    dyn = Unicycle(s.dt).double()
    torch.testing.assert_close(res.states[1:], dyn.step(res.states[:-1], res.actions))
    # Running cost of the executed steps equals GoalCost (eq. sim_cost_function).
    ref = GoalCost(goal, v_des=s.v_des).double()(res.states[:-1], res.actions, dyn)
    torch.testing.assert_close(res.step_costs, ref)
    # Diagnostics read from controller.last.
    torch.testing.assert_close(res.ess, torch.full((S,), 3.0, dtype=torch.float64))
    torch.testing.assert_close(res.safe_fraction[:2], torch.tensor([0.25, 0.75], dtype=torch.float64))
    assert bool(res.solver_ms.isnan().all()) and bool((res.step_ms >= 0).all())
    assert res.ms_per_step == pytest.approx(float(res.step_ms.mean()))
    assert sorted(res.samples) == [0, 3]
    st, co = res.samples[3]
    assert st.shape == (6, 5, 3) and torch.equal(co, torch.arange(6, dtype=torch.float64) + 3)
    # Writer: one scalar per step for each reported tag, none for the unreported solver time.
    assert set(writer.scalars) == {"cost", "min_barrier", "safe_sample_fraction", "ess", "ms_per_step"}
    assert [t for t, _ in writer.scalars["cost"]] == list(range(S))
    torch.testing.assert_close(torch.tensor([v for _, v in writer.scalars["cost"]], dtype=torch.float64),
                               res.step_costs)


def test_run_episode_step_limit_and_start_at_goal():
    s = _open_scenario(goal=(10.0, 0.0), obstacles=[(5.0, 3.0, 0.5)])
    res = run_episode(ProportionalController(s), s, max_steps=7)
    assert res.steps == 7 and not res.reached and res.states.shape == (8, 3)
    at_goal = _open_scenario(goal=(0.05, 0.0))
    ctrl = ProportionalController(at_goal)
    res = run_episode(ctrl, at_goal)
    assert res.reached and res.steps == 0 and ctrl.calls == 0
    assert res.states.shape == (1, 3) and res.actions.shape == (0, 2) and math.isnan(res.ms_per_step)
    with pytest.raises(ValueError, match="max_steps"):
        run_episode(ctrl, at_goal, max_steps=0)


def test_run_episode_collision_at_start_counts():
    # Only the start (0, 0) lies inside the obstacle: the first step (0.1 forward) leaves it for good.
    s = _open_scenario(goal=(3.0, 0.0), obstacles=[(-0.2, 0.0, 0.25)])
    res = run_episode(ProportionalController(s), s)
    assert res.min_barrier[0] < 0 and bool((res.min_barrier[1:] > 0).all())
    assert res.collided and res.reached and not res.success
    clean = _open_scenario(goal=(3.0, 0.0), obstacles=[(1.5, 1.0, 0.3)])
    res = run_episode(ProportionalController(clean), clean)
    assert not res.collided and res.success and res.min_barrier_overall > 0


def test_run_episode_collision_mid_path():
    # An obstacle across the straight path: the proportional controller drives through it.
    s = _open_scenario(goal=(3.0, 0.0), obstacles=[(1.5, 0.0, 0.3)])
    res = run_episode(ProportionalController(s), s)
    assert res.collided and res.min_barrier[0] > 0 and res.reached


def test_run_episode_nan_action_is_recorded_not_raised():
    s = _open_scenario()
    res = run_episode(ProportionalController(s, nan_at=3), s)
    assert res.failure is not None and "non-finite action" in res.failure
    assert not res.reached and res.steps == 3 and bool(torch.isfinite(res.actions).all())


def test_run_episode_seed_reseeds_controller():
    s = _open_scenario()
    a = run_episode(ProportionalController(s, noise=0.3), s, seed=4, max_steps=20)
    b = run_episode(ProportionalController(s, noise=0.3), s, seed=4, max_steps=20)
    c = run_episode(ProportionalController(s, noise=0.3), s, seed=5, max_steps=20)
    assert torch.equal(a.actions, b.actions) and not torch.equal(a.actions, c.actions)


# ----------------------------------------------------------------------------- plotting
def test_plots_write_pngs(tmp_path):
    s = _open_scenario(goal=(3.0, 0.0), obstacles=[(1.5, 0.0, 0.3), (2.0, 1.0, 0.2)])
    res = [run_episode(ProportionalController(s), s), run_episode(ProportionalController(s, noise=0.5), s, seed=1)]
    fig = plot_trajectories(s, res, None, "t", labels=["a", "b"])
    ax = fig.axes[0]
    assert ax.get_aspect() == 1.0
    assert sum(line.get_marker() == "x" for line in ax.get_lines()) == sum(r.collided for r in res) == 2
    assert len(ax.patches) == len(s.obstacles) + 1  # obstacles + goal disc
    for fn, args in (
        (plot_trajectories, (s, res)),
        (plot_costs, (res,)),
        (plot_samples, (s, torch.randn(8, 5, 3), torch.rand(8) * 100 + 1)),
    ):
        path = tmp_path / f"{fn.__name__}.png"
        fn(*args, path, "title")
        assert path.read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(ValueError, match=r"costs: expected shape \(8,\)"):
        plot_samples(s, torch.randn(8, 5, 3), torch.rand(7), None)
    with pytest.raises(ValueError, match=r"states: expected shape \(K, T\+1, n\)"):
        plot_samples(s, torch.randn(8, 5), torch.rand(8), None)
    with pytest.raises(ValueError, match="labels"):
        plot_costs(res, None, labels=["one"])


# ----------------------------------------------------------------------------- CLI
def _scalars(run_dir: str) -> dict[str, list[float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir)
    acc.Reload()
    return {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_cli_end_to_end_with_stand_in(tmp_path, monkeypatch, capsys):
    options = []

    def fake_build(name, scenario, *, samples, horizon, seed, **kw):
        options.append((name, samples, horizon, seed, kw))
        return ProportionalController(scenario, K=samples, T=horizon, noise=0.2)

    monkeypatch.setattr(cli, "build_controller", fake_build)
    from torch_mppi_cbf.app import plotting

    plots, results, real_plot, real_run = [], [], plotting.plot_samples, cli.run_episode
    monkeypatch.setattr(plotting, "plot_samples", lambda *a, **kw: (plots.append(kw), real_plot(*a, **kw)))
    monkeypatch.setattr(cli, "run_episode", lambda *a, **kw: results.append(real_run(*a, **kw)) or results[-1])
    scen = tmp_path / "scen.json"
    _open_scenario(goal=(3.0, 0.0), obstacles=[(1.5, 0.0, 0.3)], max_steps=300).to_json(scen)
    out = tmp_path / "out"
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)  # the default --threads 1 sets one thread
        rc = cli.main(["run", "--scenario", str(scen), "--controller", "mppi", "--samples", "5", "--horizon", "3",
                       "--seeds", "2:5", "--plot-samples-at", "1", "--out", str(out)])
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
    assert rc == 0, capsys.readouterr().err
    # the sample plot of step 1 (seed 2): the executed states x_0, x_1 and the time 1 * dt
    assert torch.equal(plots[0]["executed"], results[0].states[:2]) and plots[0]["time"] == pytest.approx(0.05)
    metrics = json.loads((out / "metrics.json").read_text())
    assert list(metrics) == ["config", "records", "summary"]
    assert metrics["config"]["seeds"] == [2, 3, 4] and metrics["config"]["max_steps"] == 300
    recs = metrics["records"]
    assert [r["seed"] for r in recs] == [2, 3, 4]
    for r in recs:
        assert list(r) == list(cli.RECORD_KEYS)
        assert r["reached"] and r["collided"]  # drives straight through the obstacle
        assert r["min_barrier"] < 0 and 0 < r["steps"] < 300 and r["ms_per_step"] >= 0
    # The summary is the statistics of the records written.
    assert metrics["summary"] == cli.summarize(recs)
    assert metrics["summary"]["success_rate"] == 0.0 and metrics["summary"]["median_steps"] is None
    assert (out / "trajectories.png").read_bytes()[:8] == PNG_MAGIC
    assert (out / "samples_2.png").read_bytes()[:8] == PNG_MAGIC
    for seed in (2, 3, 4):
        assert glob.glob(str(out / "tb" / str(seed) / "events.out.tfevents.*"))
    sc = _scalars(str(out / "tb" / "3"))
    for tag in ("cost", "min_barrier", "safe_sample_fraction", "ess", "ms_per_step"):
        assert len(sc[tag]) == recs[1]["steps"], tag
    assert sc["episode/steps"] == [recs[1]["steps"]]
    # the defaults of the options reach the builder, one controller per seed; num_threads=None: --threads
    # (default 1) sets torch's count for the run and the controller leaves it
    defaults = dict(form="gaussian", backend="native", alpha=None, dtype=None, condition="continuous", num_threads=None)
    assert options == [("mppi", 5, 3, seed, defaults) for seed in (2, 3, 4)]
    assert min(sc["min_barrier"]) == pytest.approx(recs[1]["min_barrier"], rel=1e-6)
    assert statistics.fmean(sc["safe_sample_fraction"]) == pytest.approx(recs[1]["safe_sample_fraction"])


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--seeds", "3:1"], r"error: --seeds: expected A:B"),
        (["--seeds", "0:1", "--gap", "0.3"], r"error: --gap: only applies to --scenario narrow"),
        (["--seeds", "0:1", "--samples", "0"], r"error: --samples: expected a positive integer"),
        (["--seeds", "0:1", "--max-steps", "-2"], r"error: --max-steps: expected a positive integer"),
        # from the controller, naming the flag
        (["--seeds", "0:1", "--controller", "shield", "--alpha", "-1"], r"error: --alpha: expected a finite float > 0"),
        (["--seeds", "0:1", "--lambda", "0"], r"error: --lambda: expected a finite float > 0 or 'auto', got 0.0$"),
        (["--seeds", "0:1", "--controller", "mppi-cbf", "--c", "-1"], r"error: --c: expected a finite float > 0"),
        (["--seeds", "0:1", "--controller", "filtered", "--delta", "0.7"], r"error: --delta: expected a float in \(0, 0.5\)"),
        (["--seeds", "0:1", "--controller", "shield", "--alpha2", "2"], r"error: --alpha2"),
        # a flag the controller does not use, with a value other than its default
        (["--seeds", "0:1", "--backend", "cvxpylayers"], r"error: --backend: --controller mppi does not use it \(it "
         r"applies to --controller mppi-cbf\); drop --backend or choose one of those controllers$"),
        (["--seeds", "0:1", "--controller", "shield", "--backend", "cvxpylayers"], r"error: --backend: --controller shield"),
        (["--seeds", "0:1", "--delta", "0.01"], r"error: --delta: --controller mppi does not use it \(it applies to "
         r"--controller filtered / mppi-cbf / shield\)"),
        (["--seeds", "0:1", "--threads", "-1"], r"error: --threads: expected a non-negative integer"),
    ],
)
def test_cli_value_errors_are_clean(tmp_path, capsys, argv, match):
    base = {"--scenario": "single", "--controller": "mppi", "--samples": "4", "--horizon": "3",
            "--out": str(tmp_path / "o")}
    for k in argv[::2]:
        base.pop(k, None)
    full = ["run"] + [a for kv in base.items() for a in kv] + argv
    assert cli.main(full) == 2
    err = capsys.readouterr().err
    assert re.search(match, err) and "Traceback" not in err
    assert not (tmp_path / "o").exists()  # validated before any output is written


def test_cli_bad_scenario_file_and_unknown_option(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    data = single().to_dict()
    data["obstacles"] = [[2.2, 2.0, -0.5]]
    bad.write_text(json.dumps(data))
    common = ["--controller", "mppi", "--samples", "4", "--horizon", "3", "--seeds", "0:1", "--out", str(tmp_path)]
    assert cli.main(["run", "--scenario", str(bad)] + common) == 2
    assert "error: scenario file" in capsys.readouterr().err
    assert cli.main(["run", "--scenario", "nowhere"] + common) == 2
    assert "error: --scenario: must be one of" in capsys.readouterr().err
    assert cli.main(["run", "--scenario", "single", "--bogus", "1"] + common) == 2
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err
    assert cli.main(["run", "--scenario", "single", "--controller", "pid"] + common[2:]) == 2
    assert "invalid choice: 'pid'" in capsys.readouterr().err
    assert not (tmp_path / "metrics.json").exists()


def test_build_controller_rejects_bad_name():
    with pytest.raises(ValueError, match=r"controller: must be one of"):
        build_controller("pid", single(), samples=4, horizon=3)
    with pytest.raises(ValueError, match=r"samples: expected a positive integer"):
        build_controller("mppi", single(), samples=0, horizon=3)


@pytest.mark.parametrize("name", ["mppi", "shield", "mppi-cbf"])
def test_cli_real_controllers_tiny(tmp_path, name, capsys):
    out = tmp_path / name
    rc = cli.main(["run", "--scenario", "single", "--controller", name, "--samples", "8", "--horizon", "4",
                   "--seeds", "0:1", "--max-steps", "5", "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    rec = json.loads((out / "metrics.json").read_text())["records"][0]
    assert rec["steps"] == 5 and not rec["reached"] and not rec["collided"]
    assert 0.0 <= rec["safe_sample_fraction"] <= 1.0


def test_run_episode_real_mppi_seeded_and_samples():
    s = single()
    ctrl = build_controller("mppi", s, samples=16, horizon=5, seed=0)
    a = run_episode(ctrl, s, seed=3, max_steps=8, record_samples_at=(2,))
    b = run_episode(ctrl, s, seed=3, max_steps=8)  # same controller, reset and reseeded
    c = run_episode(ctrl, s, seed=4, max_steps=8)
    assert torch.equal(a.actions, b.actions) and not torch.equal(a.actions, c.actions)
    states, costs = a.samples[2]
    assert states.shape == (16, 6, 3) and costs.shape == (16,)
    # The recorded rollouts start at the executed state of that step.
    torch.testing.assert_close(states[:, 0].double(), a.states[2].expand(16, 3), rtol=0, atol=1e-5)


def test_cli_start_inside_obstacle_warns_and_runs(tmp_path, capsys):
    data = single().to_dict()
    data["start"] = [2.2, 2.0, 0.0]  # the obstacle's centre
    path = tmp_path / "inside.json"
    path.write_text(json.dumps(data))
    out = tmp_path / "o"
    argv = ["run", "--scenario", str(path), "--controller", "mppi-cbf", "--samples", "8", "--horizon", "4",
            "--seeds", "0:1", "--max-steps", "3", "--quiet", "--out", str(out)]
    assert cli.main(argv) == 0
    assert "warning: the start [2.2, 2.0] is inside an obstacle" in capsys.readouterr().err
    rec = json.loads((out / "metrics.json").read_text())["records"][0]
    assert rec["collided"] is True and rec["min_barrier"] == pytest.approx(-0.25)


@pytest.mark.parametrize(
    "argv, expect",
    [
        (["--controller", "shield", "--form", "paper", "--backend", "native", "--alpha", "2.5", "--condition",
          "discrete", "--dtype", "float64", "--disturbance", "0.1", "--lambda", "0.5", "--delta", "0.01", "--seeds", "1:3"],
         dict(form="paper", backend="native", alpha=2.5, condition="discrete", dtype=torch.float64,
              disturbance=[0.1, 0.1], dynamics="unicycle", obstacles=1, lambda_=0.5, delta=0.01)),
        (["--controller", "mppi-cbf", "--c", "1.5", "--seeds", "0:1"],
         dict(form="gaussian", backend="native", alpha=None, condition="continuous", dtype=torch.float32,
              disturbance=[0.0, 0.0], dynamics="unicycle", obstacles=1, c=1.5)),
        (["--controller", "mppi-cbf", "--form", "paper", "--scenario", "narrow", "--gap", "0.3", "--seeds", "0:1"],
         dict(form="paper", backend="native", alpha=None, condition="continuous", dtype=torch.float32,
              disturbance=[0.0, 0.0], dynamics="unicycle", obstacles=3)),
        (["--controller", "mppi", "--scenario", "corridor", "--goal-distance", "geodesic", "--seeds", "0:1"],
         dict(form="gaussian", backend="native", alpha=None, condition="continuous", dtype=torch.float32,
              disturbance=[0.0, 0.0], dynamics="unicycle", obstacles=4, goal_distance="geodesic")),
        (["--controller", "shield", "--dynamics", "double-integrator", "--condition", "hocbf", "--alpha2", "3.0",
          "--alpha", "1.5", "--seeds", "4:5"],
         dict(form="gaussian", backend="native", alpha=1.5, alpha2=3.0, condition="hocbf", dtype=torch.float32,
              disturbance=[0.0, 0.0], dynamics="double-integrator", obstacles=1)),
    ],
)
def test_cli_options_reach_the_controllers_and_metrics(tmp_path, monkeypatch, capsys, argv, expect):
    """The options are in the controllers the CLI builds (the real ones) and in ``metrics.json``'s config."""
    built = []

    def recording_build(*args, **kw):
        ctrl = build_controller(*args, **kw)
        built.append((kw["seed"], ctrl))
        return ctrl

    monkeypatch.setattr(cli, "build_controller", recording_build)
    out = tmp_path / "o"
    base = ["--samples", "3", "--horizon", "2", "--max-steps", "1", "--quiet", "--out", str(out)]
    scenario = [] if "--scenario" in argv else ["--scenario", "single"]
    assert cli.main(["run", *argv, *scenario, *base]) == 0, capsys.readouterr().err
    seeds = cli.parse_seeds(argv[argv.index("--seeds") + 1])
    assert [seed for seed, _ in built] == list(seeds)
    names = {"mppi": "MPPI", "mppi-cbf": "MPPICBF", "shield": "ShieldedMPPI"}
    for _, ctrl in built:
        assert type(ctrl).__name__ == names[argv[1]]
        assert (ctrl.num_samples, ctrl.horizon, ctrl.form, ctrl.backend) == (3, 2, expect["form"], expect["backend"])
        assert ctrl.condition == expect["condition"] and ctrl.noise_sigma.dtype == expect["dtype"]
        assert ctrl.num_barrier_rows == expect["obstacles"]
        if expect["alpha"] is not None:
            assert float(ctrl.alpha.detach()) == pytest.approx(expect["alpha"])
        if "alpha2" in expect:
            assert float(ctrl.alpha2.detach()) == pytest.approx(expect["alpha2"])
        assert ctrl.lambda_ == expect.get("lambda_", 1.0) and ctrl.delta == expect.get("delta", 0.002)
        if "c" in expect:
            assert float(ctrl.c.detach()) == pytest.approx(expect["c"])
        if argv[1] == "mppi-cbf":
            assert (ctrl.layer.form, ctrl.layer.backend) == (expect["form"], expect["backend"])
        assert type(ctrl.dynamics).__name__ == {"unicycle": "Unicycle", "double-integrator": "DoubleIntegrator2D"}[expect["dynamics"]]
        assert (ctrl.cost.distance is not None) == (expect.get("goal_distance") == "geodesic")
    metrics = json.loads((out / "metrics.json").read_text())
    config = metrics["config"]
    assert config["seeds"] == list(seeds) and (config["samples"], config["horizon"]) == (3, 2)
    assert config["controller"] == argv[1] and config["max_steps"] == 1
    assert (config["form"], config["backend"], config["alpha"], config["condition"]) == (
        expect["form"], expect["backend"], expect["alpha"], expect["condition"])
    assert config["dtype"] == ("float64" if expect["dtype"] == torch.float64 else None)
    assert config["disturbance"] == expect["disturbance"] and config["alpha2"] == expect.get("alpha2")
    assert config["goal_distance"] == expect.get("goal_distance", "euclidean")
    assert (config["lambda"], config["delta"], config["c"]) == (expect.get("lambda_"), expect.get("delta"), expect.get("c"))
    assert config["dynamics"] == expect["dynamics"] and len(config["scenario_spec"]["obstacles"]) == expect["obstacles"]
    assert config["gap"] == (0.3 if "--gap" in argv else None)
    assert [r["seed"] for r in metrics["records"]] == list(seeds) and all(r["steps"] == 1 for r in metrics["records"])


def test_cli_parser_requires_its_options_and_scenario_options_build_the_scene(tmp_path, capsys):
    """Each required option and the subcommand are usage errors when missing, ``--form``/``--backend`` take only
    their choices; ``--gap``, ``--dynamics`` and ``--disturbance`` build the scene they name (against
    :class:`Scenario` built directly), a file's limits kept under ``--dynamics`` of its own model."""
    parser = cli.build_parser()
    req = ["--scenario", "single", "--controller", "mppi", "--samples", "3", "--horizon", "2", "--seeds", "0:1", "--out", "o"]
    for i in range(0, len(req), 2):
        with pytest.raises(SystemExit):
            parser.parse_args(["run", *req[:i], *req[i + 2 :]])
    for bad in ([], ["--form", "normal"], ["--backend", "qpth"], ["--condition", "cbf"], ["--dynamics", "tank"],
                ["--dtype", "float16"]):
        with pytest.raises(SystemExit):
            parser.parse_args(["run", *req, *bad] if bad else [])
    ok = parser.parse_args(["run", *req, "--form", "gaussian", "--backend", "native", "--dtype", "float32"])
    assert (ok.form, ok.backend, ok.dtype, ok.alpha, ok.command) == ("gaussian", "native", "float32", None, "run")

    def scene(*extra):
        return cli._scenario(parser.parse_args(["run", *req[2:], *extra]))

    assert scene("--scenario", "narrow", "--gap", "0.3") == Scenario.builtin("narrow", gap=0.3) != Scenario.builtin("narrow")
    path = tmp_path / "limits.json"
    _open_scenario(u_min=(-1.0, -0.5), u_max=(1.5, 0.5)).to_json(path)
    assert scene("--scenario", str(path), "--dynamics", "unicycle") == Scenario.from_json(path)  # the file's limits
    assert scene("--scenario", str(path), "--dynamics", "double-integrator") == Scenario.from_json(path).with_dynamics(
        "double-integrator")
    assert scene("--scenario", "single", "--disturbance", "0").disturbance == (0.0, 0.0)
    with pytest.raises(ValueError, match="^--disturbance: expected a finite number >= 0, got -0.5"):
        scene("--scenario", "single", "--disturbance", "-0.5")


def test_record_of_writes_undefined_numbers_as_none():
    """``min_barrier``, ``safe_sample_fraction``, ``ms_per_step`` are ``None`` where not finite (JSON ``null``)."""
    from types import SimpleNamespace

    undefined = SimpleNamespace(reached=False, collided=False, steps=0, min_barrier_overall=math.inf,
                                mean_safe_fraction=math.nan, ms_per_step=-math.inf)
    rec = cli.record_of(3, undefined)
    assert rec == dict(seed=3, reached=False, collided=False, steps=0, min_barrier=None, safe_sample_fraction=None,
                       ms_per_step=None)
    assert cli.record_of(3, SimpleNamespace(**{**vars(undefined), "min_barrier_overall": 0.5}))["min_barrier"] == 0.5


def test_cli_at_the_option_boundaries_matches_run_episode(tmp_path, monkeypatch, capsys):
    """The smallest legal values (``--samples 1 --horizon 1``, ``--threads 0``: torch's count kept,
    ``--plot-samples-at 0``) are accepted; a start exactly on an obstacle's boundary (``h = 0``, safe) is not warned
    about; the record of a disturbed episode is ``run_episode``'s for the controller built with that seed; the sample
    plot gets the executed states up to its step; the plots and the ``--gif`` animation (every second state) are
    written; the TensorBoard run holds the config."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torch_mppi_cbf.app import plotting

    path, out = tmp_path / "edge.json", tmp_path / "o"
    scenario = _open_scenario(obstacles=[(0.5, 0.0, 0.5)], disturbance=0.2)  # the start (0, 0) on the circle
    scenario.to_json(path)
    assert float(scenario.min_barrier(scenario.start_tensor()[:2])) == 0.0
    plots, real = [], plotting.plot_samples
    monkeypatch.setattr(plotting, "plot_samples", lambda *a, **kw: (plots.append(kw), real(*a, **kw)))
    argv = ["run", "--scenario", str(path), "--controller", "mppi", "--samples", "1", "--horizon", "1", "--seeds", "1:2",
            "--max-steps", "3", "--threads", "0", "--plot-samples-at", "0", "--gif", "--quiet", "--out", str(out)]
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert cli.main(argv) == 0
        assert torch.get_num_threads() == 2
        # the reference episode on the same two threads: the same computation, compared exactly
        ref = run_episode(build_controller("mppi", scenario, samples=1, horizon=1, seed=1), scenario, max_steps=3, seed=1)
    finally:
        torch.set_num_threads(threads)
    assert "warning" not in capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["scenario"] == str(path)
    assert ref.steps == 3 and {k: v for k, v in metrics["records"][0].items() if k != "ms_per_step"} == {
        k: v for k, v in cli.record_of(1, ref).items() if k != "ms_per_step"}
    assert torch.equal(plots[0]["executed"], ref.states[:1])
    for name in ("samples_1.png", "costs.png", "trajectories.png"):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name
    from PIL import Image

    with Image.open(out / "episode_1.gif") as gif:  # every second state of x_0..x_3, and the last: x_0, x_2, x_3
        assert gif.n_frames == 3
    acc = EventAccumulator(str(out / "tb" / "1"))
    acc.Reload()
    text = acc.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
    assert json.loads(text.strip("`\n")) == json.loads(json.dumps(metrics["config"], default=str))


def test_cli_main_returns_argparse_exit_codes(capsys):
    """``main`` returns instead of exiting: 0 for ``--help``, 2 for a usage error (argparse's codes)."""
    assert cli.main(["--help"]) == 0 and "usage: torch-mppi-cbf" in capsys.readouterr().out
    assert cli.main(["run"]) == 2 and "the following arguments are required" in capsys.readouterr().err


def test_cli_plots_get_the_seed_labels_and_dt_and_a_stopped_episode_warns_on_stderr(tmp_path, monkeypatch, capsys):
    """The trajectory and cost plots are given one label per seed and the scenario's dt (the cost plot's time
    axis in seconds); an episode stopped by a non-finite action is reported on stderr, not stdout."""
    from torch_mppi_cbf.app import plotting

    calls = {}
    for name in ("plot_trajectories", "plot_costs"):
        real = getattr(plotting, name)
        monkeypatch.setattr(plotting, name, lambda *a, _n=name, _r=real, **kw: (calls.setdefault(_n, kw), _r(*a, **kw))[1])
    monkeypatch.setattr(cli, "build_controller", lambda name, scenario, *, samples, horizon, seed, **kw:
                        ProportionalController(scenario, K=samples, T=horizon, nan_at=2 if seed == 1 else None))  # fmt: skip
    scen = tmp_path / "scen.json"
    scenario = _open_scenario(goal=(3.0, 0.0), obstacles=[(1.5, 1.0, 0.3)], max_steps=20)
    scenario.to_json(scen)
    rc = cli.main(["run", "--scenario", str(scen), "--controller", "mppi", "--samples", "3", "--horizon", "2",
                   "--seeds", "0:2", "--out", str(tmp_path / "out"), "--quiet"])  # fmt: skip
    captured = capsys.readouterr()
    err, out = captured.err, captured.out
    assert rc == 0
    assert calls["plot_trajectories"]["labels"] == ["seed 0", "seed 1"] == calls["plot_costs"]["labels"]
    assert calls["plot_costs"]["dt"] == pytest.approx(scenario.dt) and scenario.dt != 1.0
    assert "warning: seed 1: episode stopped: non-finite action" in err and "episode stopped" not in out


def test_cli_out_naming_a_file_version_and_flag_names(tmp_path, capsys):
    """``--out`` naming an existing file is an error naming ``--out`` (no traceback, nothing written); ``--version``
    prints the package's version; errors about controller arguments name the flags (:func:`cli.flag_error`)."""
    out = tmp_path / "taken"
    out.write_text("not a directory")
    argv = ["run", "--scenario", "single", "--controller", "mppi", "--samples", "3", "--horizon", "2", "--seeds", "0:1",
            "--quiet", "--out", str(out)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert re.fullmatch(r"error: --out: expected a directory \(created if missing\), got '.*taken', an existing file\n", err)
    assert out.read_text() == "not a directory"
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out == f"torch-mppi-cbf {torch_mppi_cbf.__version__}\n"
    assert str(cli.flag_error(ValueError("lambda_: expected a finite float > 0, got 0"))) == (
        "--lambda: expected a finite float > 0, got 0")
    assert str(cli.flag_error(ValueError("alpha2, condition: x"))) == "--alpha2, --condition: x"
    kept = ValueError("u_min, u_max: expected u_min <= u_max")  # no flag sets u_min: the message is kept
    assert cli.flag_error(kept) is kept


def test_choice_lists_in_errors_are_sorted_and_the_same_in_every_process():
    """An invalid choice lists the valid values sorted, whatever the string hash seed of the process."""
    code = ("import sys\n"  # this checkout, not an installed copy
            "sys.meta_path[:] = [f for f in sys.meta_path if 'editable' not in repr(f).lower()]\n"
            "from torch_mppi_cbf.controllers.options import check\n"
            "from torch_mppi_cbf.sim.runner import build_controller\n"
            "for f in (lambda: check('condition', 'x'), lambda: build_controller('pid', None, samples=1, horizon=1)):\n"
            "    try: f()\n"
            "    except ValueError as e: print(e)\n")
    outs = set()
    for seed in ("1", "2", "3"):
        env = {**os.environ, "PYTHONHASHSEED": seed, "PYTHONPATH": os.pathsep.join(sys.path)}
        outs.add(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout)
    assert outs == {"condition: must be one of ['continuous', 'discrete', 'hocbf'], got 'x'\n"
                    "controller: must be one of ['filtered', 'mppi', 'mppi-cbf', 'shield'], got 'pid'\n"}


def test_cli_errors_and_help_do_not_import_plotting_or_tensorboard():
    """``--help``, ``--version`` and an invalid value return before matplotlib, TensorBoard and cvxpy are imported."""
    code = ("import sys\n"
            "sys.meta_path[:] = [f for f in sys.meta_path if 'editable' not in repr(f).lower()]\n"
            "from torch_mppi_cbf.app import cli\n"
            "codes = [cli.main(['--version']), cli.main(['run', '--scenario', 'single', '--controller', 'mppi', '--samples',"
            " '4', '--horizon', '3', '--seeds', '0:1', '--lambda', '0', '--out', 'unused'])]\n"
            "print(codes, sorted({m.split('.')[0] for m in sys.modules} & {'matplotlib', 'tensorboard', 'cvxpy', 'cvxpylayers'}))\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert done.stdout.splitlines()[-1] == "[0, 2] []"
    assert "error: --lambda:" in done.stderr


def test_run_records_the_gains_the_controller_was_built_with(tmp_path):
    """``metrics.json``'s ``config.params``: the gains as built. No ``--alpha``: the default follows the scenario's
    ``dt`` (``1 / (2 dt)``: 10 at the built-in 0.05, 5 at 0.1); ``config.alpha`` keeps the flag's value (None)."""
    scen = tmp_path / "slow.json"
    scen.write_text(json.dumps({**single().to_dict(), "dt": 0.1}))
    for scenario, want in (("single", 10.0), (str(scen), 5.0)):
        out = tmp_path / f"out{want:g}"
        rc = cli.main(["run", "--scenario", scenario, "--controller", "mppi-cbf", "--samples", "4", "--horizon", "2",
                       "--seeds", "0:1", "--max-steps", "1", "--out", str(out), "--quiet"])
        assert rc == 0
        config = json.loads((out / "metrics.json").read_text())["config"]
        assert config["alpha"] is None and config["params"]["alpha"] == pytest.approx(want)
    out = tmp_path / "given"
    assert cli.main(["run", "--scenario", "single", "--controller", "mppi-cbf", "--samples", "4", "--horizon", "2",
                     "--seeds", "0:1", "--max-steps", "1", "--alpha", "2.5", "--out", str(out), "--quiet"]) == 0
    config = json.loads((out / "metrics.json").read_text())["config"]
    assert config["alpha"] == 2.5 and config["params"]["alpha"] == pytest.approx(2.5)
