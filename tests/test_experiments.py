"""The experiment engine: statistics against independent references, records, grids, the episode loops
(batched against single, the stopping rules against hand-computed events), resume, calibration, Ray."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from scipy import stats as scipy_stats

from helpers import one_torch_thread

from torch_mppi_cbf.app import cli
from torch_mppi_cbf.experiments import (PLANT, ControllerConfig, Episode, EpisodeRecord, Grid, Keep, Rules, Scene,
                                        Setup, cases, field_cases, load_records, run_batch, run_single, run_sweep,
                                        summarize, wilson_interval)
from torch_mppi_cbf.experiments import compute, episodes as episodes_mod, grid as grid_mod
from torch_mppi_cbf.experiments.engine import Sweep, plan_tasks
from torch_mppi_cbf.experiments.episodes import stall_step
from torch_mppi_cbf.experiments.records import RecordLog
from torch_mppi_cbf.experiments.stats import quartiles, rate
from torch_mppi_cbf.experiments.tables import markdown_table, replace_section
from torch_mppi_cbf.sim.scenarios import Scenario


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread for the whole module, as the engine's workers run."""
    with one_torch_thread():
        yield


# ------------------------------------------------------------------------------------------- statistics
@pytest.mark.parametrize(("k", "n"), [(0, 1), (0, 10), (3, 10), (10, 10), (1, 100), (50, 100), (99, 100), (7, 1000)])
def test_wilson_interval_against_scipy_and_the_score_test(k, n):
    lo, hi = wilson_interval(k, n)
    ref = scipy_stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert (lo, hi) == pytest.approx((ref.low, ref.high), abs=1e-12)
    # The interval is where the score test does not reject: |p_hat - p| = z sqrt(p (1 - p) / n) at interior ends.
    z, p_hat = scipy_stats.norm.ppf(0.975), k / n
    for end in (lo, hi):
        if 0 < end < 1:
            assert abs(p_hat - end) == pytest.approx(z * math.sqrt(end * (1 - end) / n), rel=1e-9)
    assert lo <= p_hat <= hi


def test_wilson_interval_rejects_bad_counts():
    for k, n in ((-1, 5), (6, 5), (0, 0)):
        with pytest.raises(ValueError, match="k, n: expected 0 <= k <= n"):
            wilson_interval(k, n)
    with pytest.raises(ValueError, match="k: expected an integer"):
        wilson_interval(1.5, 5)
    assert str(rate(19, 20)) == "0.95 [0.76, 0.99] (19/20)"


def test_quartiles_match_numpy():
    rng = np.random.default_rng(0)
    for size in (1, 2, 5, 8, 31):
        v = rng.normal(size=size).tolist()
        assert quartiles(v) == pytest.approx(tuple(np.percentile(v, [25, 50, 75])))
    assert quartiles([None, float("nan")]) is None


def _rec(seed, outcome, steps, h=0.5, ms=3.0, batch=1, **kw):
    flags = dict(reached=outcome == "success", collided=outcome == "collision", deadlocked=outcome == "deadlock",
                 timed_out=outcome == "timeout")
    flags.update(kw)
    return EpisodeRecord(key="k", scene={}, config={}, disturbance=0.0, seed=seed, max_steps=200, params={}, rules={},
                         executor={"batch_size": batch}, outcome=outcome, steps=steps, min_barrier=h,
                         min_clearance=None if h is None else h / 2, safe_fraction=0.9, ess=4.0, ms_per_step=ms, **flags)


def test_summary_counts_rates_and_steps_over_successes_only():
    steps = [41, 37, 55, 60, 44]
    recs = [_rec(i, "success", s, h=0.1 * i) for i, s in enumerate(steps)]
    recs += [_rec(5, "collision", 30, h=-0.2, reached=True), _rec(6, "deadlock", 80, h=0.3),
             _rec(7, "timeout", 200), _rec(8, "error", 0, h=None, ms=None)]
    s = summarize(recs)
    assert (s["successes"], s["collisions"], s["deadlocks"], s["timeouts"], s["errors"]) == (5, 1, 1, 1, 1)
    assert s["success_rate"] == pytest.approx(5 / 9) and s["collision"]["ci95"] == list(wilson_interval(1, 9))
    q1, med, q3 = np.percentile(steps, [25, 50, 75])  # independent reference (linear interpolation)
    assert (s["steps_q1"], s["steps_median"], s["steps_q3"]) == pytest.approx((q1, med, q3))
    assert s["min_barrier_worst"] == pytest.approx(-0.2) and s["min_clearance_worst"] == pytest.approx(-0.1)
    assert s["min_barrier_median"] == pytest.approx(float(np.median([r.min_barrier for r in recs[:-1]])))
    assert s["seeds"] == list(range(9)) and s["batch_sizes"] == [1]
    none = summarize([_rec(0, "timeout", 200)])
    assert none["steps_median"] is None and none["success_rate"] == 0.0
    with pytest.raises(ValueError, match="records: expected at least one episode record"):
        summarize([])


def test_cli_summary_comes_from_the_engine_statistics():
    recs = [{"seed": i, "reached": r, "collided": c, "steps": 10 + i, "min_barrier": 0.1, "safe_sample_fraction": None,
             "ms_per_step": 1.0} for i, (r, c) in enumerate([(True, False), (True, True), (False, False)])]
    s = cli.summarize(recs)
    assert (s["episodes"], s["successes"], s["collisions"]) == (3, 1, 1)
    assert s["success_ci95"] == list(wilson_interval(1, 3)) and s["collision_ci95"] == list(wilson_interval(1, 3))


def test_tables_and_sections(tmp_path):
    assert markdown_table(["a"], [["1"], ["2"]]).splitlines() == ["| a |", "|---|", "| 1 |", "| 2 |"]
    with pytest.raises(ValueError, match=r"rows\[0\]: expected 2 cells, got 1"):
        markdown_table(["a", "b"], [["1"]])
    page = tmp_path / "p.md"
    page.write_text("head\n<!-- s -->\nold\n<!-- e -->\ntail\n")
    replace_section(page, "<!-- s -->", "<!-- e -->", "new")
    assert page.read_text() == "head\n<!-- s -->\nnew\n<!-- e -->\ntail\n"
    with pytest.raises(ValueError, match="--docs: expected .* one '<!-- x -->'"):
        replace_section(page, "<!-- x -->", "<!-- e -->", "new", name="--docs")


# ----------------------------------------------------------------------------------------------- records
def test_record_log_round_trip_and_provenance(tmp_path):
    path = tmp_path / "r.jsonl"
    recs = [_rec(0, "success", 10), _rec(1, "timeout", 200, h=float("nan"))]
    with RecordLog(path, command="cmd a") as log:
        for r in recs:
            log.append(r)
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert [x["type"] for x in lines] == ["run", "episode", "episode", "run"]
    start, end = lines[0], lines[-1]
    assert start["schema_version"] == 1 and start["provenance"]["command"] == "cmd a"
    assert start["provenance"]["versions"]["torch"] == torch.__version__ and start["provenance"]["machine"]["cpus"]
    assert end["event"] == "end" and end["completed"] and end["duration_s"] >= 0
    assert lines[2]["min_barrier"] is None and lines[1]["success"] is True  # strict JSON, derived success
    with open(path, "a") as fh:
        fh.write('{"type": "episode", "key": "trunc')  # an interrupted write
    back = load_records(path)
    assert [r.seed for r in back] == [0, 1] and back[0] == recs[0] and back[1].min_barrier is None
    with pytest.raises(ValueError, match="outcome: must be one of"):
        _rec(0, "crashed", 1)


# -------------------------------------------------------------------------------------------------- grid
def test_grid_keys_and_product():
    cfg = ControllerConfig("mppi-cbf", 50, 20, "paper", options={"alpha": 2.0})
    assert cfg.key == "mppi-cbf-paper_N50_T20_alpha2" and cfg.name == "MPPI-CBF (paper), T=20"
    assert ControllerConfig("mppi", 10).key == "mppi_N10_T20"
    ep = Episode(Scene("narrow", gap=0.1), ControllerConfig("mppi", 10), 3, 1.0)
    assert ep.setup_key == "narrow-gap0.1_mppi_N10_T20_dist1" and ep.ident == (ep.setup_key, 3, 200)
    assert Setup(Scene("single"), ControllerConfig("mppi", 10)).episode(0).setup_key == "single_mppi_N10_T20"
    assert ep.scenario().disturbance == (1.0, 1.0)
    known = ControllerConfig("mppi-cbf", 10, options={"disturbance_sigma": PLANT})
    assert known.resolved_options((0.5, 0.5)) == {"disturbance_sigma": [0.5, 0.5]}
    assert known.build(ep.scenario(), 0, (0.5, 0.5)).disturbance_scale.diagonal().tolist() == [0.5, 0.5]
    g = Grid([cfg, known], field_cases(3), disturbances=(0.0, 2.0))
    eps = g.episodes()
    assert len(eps) == len(g) == 12 and len({e.ident for e in eps}) == 12
    assert eps[0].scene.key == "field-seed0" and [e.seed for e in eps[:3]] == [0, 1, 2]
    assert len(cases([Scene("single"), Scene("narrow")], range(4))) == 8
    with pytest.raises(ValueError, match="scene: must be one of"):
        Scene("moon")
    with pytest.raises(ValueError, match="controller: must be one of"):
        ControllerConfig("pid", 10)
    with pytest.raises(ValueError, match="disturbance: expected finite numbers >= 0"):
        Episode(Scene("single"), cfg, 0, -1.0)


# --------------------------------------------------------------------------------------- episode loops
class Straight(torch.nn.Module):
    """A deterministic stand-in controller: speed ``v`` along the heading (stops at ``x >= stop_x``)."""

    def __init__(self, v=2.0, stop_x=math.inf):
        super().__init__()
        self.v, self.stop_x = v, stop_x
        self.last = None

    def reset(self, seed=None):
        pass

    def forward(self, x):
        v = torch.where(x[..., 0] >= self.stop_x, 0.0, self.v)
        return torch.stack((v, torch.zeros_like(v)), -1)


def _stand_in(monkeypatch, **kw):
    monkeypatch.setattr(grid_mod.ControllerConfig, "build", lambda self, *a, **k: Straight(**kw))


def _line(obstacles=((2.0, 0.0, 0.5),), goal=(4.0, 0.0), steps=100):
    return Scenario(start=(0, 0, 0), goal=goal, obstacles=obstacles, max_steps=steps)


def test_batch_of_one_reproduces_run_episode_bitwise():
    for cfg, d in ((ControllerConfig("mppi-cbf", 16, 8), 0.0), (ControllerConfig("mppi", 16, 8), 1.0)):
        ep = Episode(Scene("field", seed=1), cfg, 1, d, 15, Keep(trajectory=True))
        single, batch = run_single(ep), run_batch([ep])[0]
        assert single.error is None and batch.error is None
        assert single.data["states"] == batch.data["states"] and single.outcome == batch.outcome
        assert (single.min_barrier, single.total_cost) == (batch.min_barrier, batch.total_cost)
        assert single.executor["batch_size"] == batch.executor["batch_size"] == 1


@pytest.mark.parametrize("loop", ["single", "batch"])
def test_every_field_the_generator_makes_runs_in_both_loops(tmp_path, loop):
    """Boxes, ellipses and moving circles: the batch's barrier and bookkeeping come from the scenes (one
    scene per environment, each kind padded), the single loop's records from the scene's closed forms."""
    kinds = [dict(box_fraction=0.4, moving_fraction=0.2), dict(ellipse_fraction=0.5), {}]
    cases_ = [(Scene("field", seed=i, **kw), i) for i, kw in enumerate(kinds)]
    grid = Grid([ControllerConfig("mppi", samples=16), ControllerConfig("mppi-cbf", samples=8, horizon=5)], cases_,
                disturbances=(0.0, 0.5), max_steps=4)
    res = run_sweep(grid.episodes(), tmp_path / "e.jsonl", loop=loop, batch_size=3, progress=False)
    assert res.errors == 0 and res.ran == len(grid) == 12
    for rec, ep in zip(res.of(grid.episodes()), grid.episodes()):
        assert rec.error is None and rec.steps == 4 and rec.executor["batch_size"] == (3 if loop == "batch" else 1)
        sc = ep.scenario()
        assert rec.min_clearance is not None and (rec.min_clearance < 0) == (rec.min_barrier < 0)
        start = float(sc.clearance(sc.start_tensor()[:2]))
        assert rec.min_clearance <= start


def test_plant_noise_of_an_environment_does_not_depend_on_its_batch(monkeypatch):
    _stand_in(monkeypatch)
    field = lambda seed: Scene("field", seed=seed)  # noqa: E731
    cfg = ControllerConfig("mppi", 8)
    eps = [Episode(field(s), cfg, s, 1.0, 40, Keep(trajectory=True)) for s in (0, 1, 2)]
    rules = Rules(stop_on_collision=True)  # environments end at different steps: the others run on frozen
    together = run_batch(eps, rules)
    assert len({r.steps for r in together}) > 1
    for ep, rec in zip(eps, together):
        alone = run_batch([ep], rules)[0]
        assert alone.data["states"] == rec.data["states"], ep.seed  # same plant draws, frozen when done
        assert rec.executor["batch_size"] == 3 and alone.executor["batch_size"] == 1
    assert together[0].data["states"] != together[1].data["states"]  # seeds give different disturbances
    with pytest.raises(ValueError, match="a batch runs one controller configuration and one disturbance"):
        run_batch([eps[0], eps[1].replace(disturbance=0.0)])


def test_compaction_keeps_the_running_environments_and_their_past():
    cfg = ControllerConfig("mppi", 16, 6)
    eps = [Episode(Scene("field", seed=s), cfg, s, 2.0, 60, Keep(trajectory=True)) for s in range(4)]
    rules = Rules(stop_on_collision=True)
    plain, compacted = run_batch(eps, rules, compact=False), run_batch(eps, rules)
    (step, size, _), *_ = compacted[0].executor["compactions"]
    assert size <= 2 and plain[0].executor["compactions"] == []
    running = [i for i, r in enumerate(plain) if r.steps > step]
    assert 0 < len(running) == size
    for a, b in zip(plain, compacted):
        # Identical up to the compaction (the same batch noise); afterwards a freshly seeded generator.
        assert a.data["states"][: step + 1] == b.data["states"][: step + 1]
        if a.steps <= step:
            assert a.data["states"] == b.data["states"] and a.outcome == b.outcome
    assert compacted[0].executor["full_batch_ms"] > 0


def test_collision_stop_at_the_first_state_inside(monkeypatch):
    _stand_in(monkeypatch)  # straight at 2 m/s through a circle at x = 2, r = 0.5: x_t = 0.1 t
    monkeypatch.setitem(grid_mod.SCENES, "line", _line)
    ep = Episode(Scene("line"), ControllerConfig("mppi", 8), 0, 0.0, None, Keep(trajectory=True))
    x = [0.0]
    for _ in range(60):
        x.append(x[-1] + 0.1)  # the Euler steps, by hand
    first_inside = next(t for t, v in enumerate(x) if abs(v - 2.0) < 0.5)
    at_goal = next(t for t, v in enumerate(x) if abs(v - 4.0) <= 0.1)
    for rules in (Rules(stop_on_collision=True), Rules()):
        single, batch = run_single(ep, rules), run_batch([ep], rules)[0]
        for rec in (single, batch):
            assert rec.outcome == "collision" and rec.collided
            if rules.stop_on_collision:
                assert rec.steps == first_inside and not rec.reached
            else:  # it drives on through the obstacle to the goal: reached, and still a collision
                assert rec.steps == at_goal and rec.reached
        assert single.data["states"] == batch.data["states"]
    assert run_batch([ep], Rules(stop_on_collision=True))[0].min_barrier < 0


def test_stall_is_a_deadlock_at_the_first_window_without_progress(monkeypatch):
    _stand_in(monkeypatch, stop_x=0.95)  # drives to x = 1 and stops there, 3 m before the goal
    monkeypatch.setitem(grid_mod.SCENES, "line", lambda: _line(obstacles=((2.0, 3.0, 0.5),)))
    rules = Rules(stop_on_stall=True, stall_window=10, stall_progress=0.25)
    ep = Episode(Scene("line"), ControllerConfig("mppi", 8), 0, 0.0, 100, Keep(trajectory=True))
    x = [min(0.1 * t, 1.0) for t in range(101)]  # hand-computed positions
    d = [4.0 - v for v in x]
    expected = next(s for s in range(10, 101) if d[s - 10] - d[s] < 0.25)
    assert stall_step(torch.tensor(d), rules) == expected
    for rec in (run_single(ep, rules), run_batch([ep], rules)[0]):
        assert rec.outcome == "deadlock" and rec.deadlocked and rec.steps == expected
    rec = run_batch([ep], Rules(stall_window=10))[0]  # no stop: a deadlock at the step limit
    assert rec.outcome == "deadlock" and rec.steps == 100
    assert run_batch([ep.replace(max_steps=5)], rules)[0].outcome == "timeout"


def test_collision_causes_from_the_condition_at_the_executed_action(monkeypatch):
    """Straight at 2 m/s into a circle at x = 2 (r = 0.55), deterministic plant. At the step that enters
    (x = 1.4 -> 1.5), h = 0.36 - 0.3025 and dh/dt = 2 (x - 2) v = -2.4: the condition dh/dt >= -alpha h is
    violated for alpha = 5 (residual -2.11) and holds for alpha = 100 (residual 3.35), where the Euler step
    crosses anyway."""
    from torch_mppi_cbf.controllers import MPPI

    class StraightMPPI(MPPI):  # a controller with the library's rows that always drives straight on
        def forward(self, x, t=None):
            return x.new_tensor([2.0, 0.0]).expand(*x.shape[:-1], 2)

    def build(self, world, seed, disturbance, **extra):
        return StraightMPPI(world.dynamics(), world.cost(), world.barrier(), num_samples=2, horizon=2,
                            alpha=dict(self.options)["alpha"])

    monkeypatch.setattr(grid_mod.ControllerConfig, "build", build)
    monkeypatch.setitem(grid_mod.SCENES, "line", lambda: _line(obstacles=((2.0, 0.0, 0.55),)))
    h14 = 0.6**2 - 0.55**2
    for alpha, cause, residual in ((5.0, "condition violated", 2 * -0.6 * 2 + 5 * h14),
                                   (100.0, "Euler step", 2 * -0.6 * 2 + 100 * h14)):
        ep = Episode(Scene("line"), ControllerConfig("mppi", 2, 2, options={"alpha": alpha}), 0, 0.0, 40,
                     Keep(diagnostics=True))
        rec = run_batch([ep], Rules(stop_on_collision=True))[0]
        diag = rec.data["diagnostics"]
        assert rec.outcome == "collision" and diag["cause"] == cause
        at = diag["at_collision"]
        assert at["step"] == 14 and at["residual"] == pytest.approx(residual, abs=1e-4)
        assert at["h"] == pytest.approx(h14, abs=1e-9) and at["h_det"] < 0 and at["spread"] == 0.0


def test_scene_batch_pads_obstacles():
    a, b = _line(), _line(obstacles=((2.0, 0.0, 0.5), (3.0, 1.0, 0.2)))
    world = episodes_mod.SceneBatch([a, b])
    bar = world.barrier()
    assert bar.batch_shape == (2,) and bar.num_constraints == 2
    x = torch.tensor([[3.0, 1.0, 0.0], [3.0, 1.0, 0.0]], dtype=torch.float64)
    ref = torch.tensor([float(a.min_barrier(x[0, :2])), float(b.min_barrier(x[1, :2]))], dtype=torch.float64)
    assert torch.allclose(world.min_barrier(x[:, :2]), ref)
    # one goal per scene: the batch's cost has per-environment goals (the engine and tuning share this batch)
    other = episodes_mod.SceneBatch([a, _line(goal=(5.0, 0.0))])
    assert other.cost().goal.tolist() == [[4.0, 0.0], [5.0, 0.0]]
    with pytest.raises(ValueError, match=r"scenarios: expected one dt for the batch"):
        episodes_mod.SceneBatch([a, dataclasses.replace(a, dt=0.1)])


# ---------------------------------------------------------------------------------------------- engine
def test_tasks_group_by_configuration_and_cap_the_samples():
    eps = Grid([ControllerConfig("mppi", 10), ControllerConfig("mppi-cbf", 1000)], field_cases(5)).episodes()
    tasks = plan_tasks(eps, loop="batch", batch_size=4, max_batch_samples=2000)
    sizes = sorted((t.episodes[0].config.controller, len(t.episodes)) for t in tasks)
    assert sizes == [("mppi", 1), ("mppi", 4), ("mppi-cbf", 1), ("mppi-cbf", 2), ("mppi-cbf", 2)]
    assert tasks[0].episodes[0].config.controller == "mppi-cbf"  # expensive first
    assert len(plan_tasks(eps)) == 10
    with pytest.raises(ValueError, match="loop: must be one of"):
        plan_tasks(eps, loop="gpu")


def test_sweep_resume_reuses_matching_records(tmp_path):
    eps = Grid([ControllerConfig("mppi", 8, 5)], cases([Scene("single")], range(3)), max_steps=6).episodes()
    path = tmp_path / "e.jsonl"
    first = run_sweep(eps, path, progress=False, loop="batch", batch_size=3)
    assert first.ran == 3 and first.reused == 0 and first.errors == 0
    again = Sweep(eps, path, resume=True, loop="batch", batch_size=3)
    assert len(again.reused) == 3 and not again.todo
    assert len(Sweep(eps, path, resume=True, loop="single").reused) == 0  # another loop kind is another run
    assert len(Sweep(eps, path, resume=True, loop="batch", rules=Rules(stop_on_stall=True)).reused) == 0
    changed = [e.replace(config=e.config.replace(options={"lambda_": 3.0})) for e in eps]
    assert len(Sweep(changed, path, resume=True, loop="batch").reused) == 0  # other gains
    res = again.run(progress=False)
    assert res.of(eps) == first.of(eps) and res.ran == 0


def test_engine_scenes_are_every_builtin_scene_and_positions_can_be_kept_exactly(tmp_path):
    from torch_mppi_cbf.sim.scenarios import BUILTIN_SCENARIOS

    for name in BUILTIN_SCENARIOS:
        assert Scene(name).scenario() == Scenario.builtin(name) and Scene(name).key == name
    eps = Grid([ControllerConfig("mppi", 8, 4)], cases([Scene("crossing")], range(2)), max_steps=6,
               keep=Keep(positions=True, digits=17)).episodes()
    path = tmp_path / "e.jsonl"
    recs = run_sweep(eps, path, progress=False).of(eps)
    for ep, rec in zip(eps, recs):
        sc = ep.scenario()
        ctrl = ep.config.build(sc, ep.seed, sc.disturbance)
        from torch_mppi_cbf import run_episode

        ref = run_episode(ctrl, sc, max_steps=6, seed=ep.seed)
        assert torch.equal(torch.tensor(rec.data["positions"], dtype=torch.float64), ref.states[:, :2])  # exact
        assert rec.data["digits"] == 17 and rec.min_clearance == ref.min_clearance
    assert "digits" not in run_single(eps[0].replace(keep=Keep(positions=True))).data  # the default goes unsaid
    # a record of fewer digits does not answer an episode that asks for more
    run_sweep([e.replace(keep=Keep(positions=True)) for e in eps], path, progress=False)
    assert len(Sweep(eps, path, resume=True).reused) == 0
    with pytest.raises(ValueError, match="digits: expected an integer in 1 .. 17"):
        Keep(digits=18)


def test_calibration_interpolates_log_log(monkeypatch):
    monkeypatch.setattr(compute, "latency_ms", lambda cfg, *a, **k: 0.01 * cfg.samples)  # ms = K / 100
    got = compute.calibrate_samples(ControllerConfig("mppi", 100), 50.0, [], "unused", ladder=(100, 1000, 10_000, 30_000))
    assert got["samples"] == 5000 and got["bracket"] == [1000, 10_000]
    assert got["ladder"] == [[100, 1.0], [1000, 10.0], [10_000, 100.0]]  # stops above the target
    assert compute.calibrate_samples(ControllerConfig("mppi", 100), 1e6, [], "unused", ladder=(100,))["samples"] == 100


# -------------------------------------------------------------------------------------------------- Ray
def test_ray_executor_gives_the_same_records(tmp_path):
    ray = pytest.importorskip("ray")
    from torch_mppi_cbf.experiments import RayExecutor

    eps = Grid([ControllerConfig("mppi", 8, 5)], field_cases(2), disturbances=(1.0,), max_steps=8).episodes()
    local = run_sweep(eps, tmp_path / "local.jsonl", progress=False)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        with RayExecutor() as ex:
            assert ex.workers == 2
            remote = run_sweep(eps, tmp_path / "ray.jsonl", executor=ex, progress=False)
        assert ray.is_initialized()  # the executor leaves an instance it did not start
    finally:
        ray.shutdown()
    key = lambda r: (r.ident, r.outcome, r.steps, r.min_barrier, r.total_cost)  # noqa: E731
    assert [key(r) for r in remote.of(eps)] == [key(r) for r in local.of(eps)] and remote.errors == 0
    assert len(load_records(tmp_path / "ray.jsonl")) == 2


def test_write_section_replaces_appends_and_creates(tmp_path):
    from torch_mppi_cbf.experiments.tables import write_section

    path = tmp_path / "B.md"
    write_section(path, "<!-- a:start -->", "<!-- a:end -->", "one\n")
    assert path.read_text() == "# Benchmarks\n\n<!-- a:start -->\none\n<!-- a:end -->\n"
    path.write_text("# B\nintro\n<!-- a:start -->\nold\n<!-- a:end -->\ntail\n")
    write_section(path, "<!-- a:start -->", "<!-- a:end -->", "new")
    assert path.read_text() == "# B\nintro\n<!-- a:start -->\nnew\n<!-- a:end -->\ntail\n"
    write_section(path, "<!-- b:start -->", "<!-- b:end -->", "two")
    assert path.read_text().endswith("tail\n\n<!-- b:start -->\ntwo\n<!-- b:end -->\n")
