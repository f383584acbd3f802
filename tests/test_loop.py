"""The closed loop's pieces: one scene batch of every obstacle kind (its barrier and bookkeeping against each
scene's own), the core loop (against hand-computed episodes and the single-environment run), the rules."""

from __future__ import annotations

import math

import pytest
import torch

from torch_mppi_cbf.cbf.barriers import PAD_VALUE
from torch_mppi_cbf.experiments.fields import cluttered_field
from torch_mppi_cbf.sim.loop import EpisodeLog, Loop, Rules, SceneBatch
from torch_mppi_cbf.sim.scenarios import BUILTIN_SCENARIOS, GROUPS, Scenario

DT = torch.float64


def _scenes():
    """Every built-in scene and fields with boxes, ellipses and moving circles: every kind, padded."""
    return [Scenario.builtin(n) for n in BUILTIN_SCENARIOS] + [
        cluttered_field(s, num_obstacles=8, box_fraction=0.3, ellipse_fraction=0.2, moving_fraction=0.3)
        for s in range(3)]


def test_scene_batch_bookkeeping_is_each_scenes_own_closed_form():
    scenes = _scenes()
    batch = SceneBatch(scenes)
    g = torch.Generator().manual_seed(0)
    p = torch.rand(len(scenes), 40, 2, generator=g, dtype=DT) * 10 - 2
    t = torch.rand(len(scenes), 40, generator=g, dtype=DT) * 3
    h, c = batch.min_barrier(p, t), batch.clearance(p, t)
    assert h.shape == c.shape == (len(scenes), 40)
    for e, s in enumerate(scenes):  # the same expressions: bitwise equal
        assert torch.equal(h[e], s.min_barrier(p[e], t[e])), e
        assert torch.equal(c[e], s.clearance(p[e], t[e])), e
    assert torch.equal(h < 0, c < 0) and int((c < 0).sum()) > 10
    # one time for every state; no time: 0
    assert torch.equal(batch.min_barrier(p, 1.5)[3], scenes[3].min_barrier(p[3], 1.5))
    assert torch.equal(batch.min_barrier(p)[2], scenes[2].min_barrier(p[2]))
    with pytest.raises(ValueError, match=r"positions: expected shape \(8, \.\.\., 2\)"):
        batch.min_barrier(p[:3])


def test_scene_batch_barrier_rows_are_each_scenes_own_rows_padded():
    scenes = _scenes()
    default = torch.get_default_dtype()
    torch.set_default_dtype(DT)
    try:
        batched = SceneBatch(scenes).barrier()
        own = [s.barrier() for s in scenes]
    finally:
        torch.set_default_dtype(default)
    assert batched.batch_shape == (len(scenes),) and batched.time_varying
    g = torch.Generator().manual_seed(1)
    x = torch.cat((torch.rand(len(scenes), 30, 2, generator=g, dtype=DT) * 10 - 2, torch.zeros(len(scenes), 30, 1, dtype=DT)), -1)
    t = torch.rand(len(scenes), 30, generator=g, dtype=DT) * 3
    rows = batched(x, t)
    # the group sizes of the batch: the largest count of each kind over the scenes
    counts = [[sum(type(o) is cls and (o.velocity is not None) == moving for o in s.obstacle_records())
               for cls, moving in GROUPS] for s in scenes]
    sizes = [max(col) for col in zip(*counts)]
    assert rows.shape == (len(scenes), 30, sum(sizes))
    for e, s in enumerate(scenes):
        real = torch.cat([torch.arange(sum(sizes[:k]), sum(sizes[:k]) + counts[e][k]) for k in range(len(GROUPS))])
        pad = sorted(set(range(sum(sizes))) - set(real.tolist()))
        torch.testing.assert_close(rows[e][:, real], own[e](x[e], t[e]), rtol=1e-12, atol=1e-12)
        assert bool((rows[e][:, pad] == PAD_VALUE).all())
        # and the rows' minimum is the scene's closed-form min_barrier
        torch.testing.assert_close(rows[e].amin(-1), s.min_barrier(x[e, :, :2], t[e]), rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------------------------ the loop
class Straight(torch.nn.Module):
    """Speed ``v`` along the heading for every environment held; NaN for environment ``nan_env`` from step ``nan_at``."""

    def __init__(self, v=2.0, nan_env=None, nan_at=0):
        super().__init__()
        self.v, self.nan_env, self.nan_at, self.calls, self.last = v, nan_env, nan_at, 0, None

    def reset(self, seed=None):
        self.calls = 0

    def forward(self, x):
        u = torch.stack((torch.full_like(x[..., 0], self.v), torch.zeros_like(x[..., 0])), -1)
        if self.nan_env is not None and self.calls >= self.nan_at:
            u[self.nan_env] = math.nan
        self.calls += 1
        return u


def _line(goal=(4.0, 0.0), obstacles=((2.0, 3.0, 0.5),), steps=100, **kw):
    return Scenario(start=(0, 0, 0), goal=goal, obstacles=obstacles, max_steps=steps, **kw)


def test_loop_freezes_finished_environments_and_records_why_they_ended():
    """x_t = 0.1 t along the line (2 m/s, dt = 0.05): at the goal after 39 steps, the limit at 10, a NaN action at 3."""
    scenes = SceneBatch([_line(), _line(steps=10), _line()])
    loop = Loop(Straight(nan_env=2, nan_at=3), scenes, seeds=[0, 1, 2])
    log = EpisodeLog(loop)
    loop.advance(observers=[log])
    assert loop.steps.tolist() == [39, 10, 3] and loop.done.all() and loop.t == 39
    assert loop.failures[:2] == [None, None] and loop.failures[2] == "non-finite action [nan, nan] at step 3"
    results = [log.result(loop, e) for e in range(3)]
    assert [r.reached for r in results] == [True, False, False] and results[2].failure == loop.failures[2]
    x = torch.arange(40, dtype=DT) * 0.1
    torch.testing.assert_close(results[0].states[:, 0], x, rtol=0, atol=1e-12)
    assert torch.equal(log.xs[-1][1], log.xs[10][1]) and torch.equal(log.xs[-1][2], log.xs[3][2])  # frozen
    with pytest.raises(ValueError, match="steps: expected a positive int or None"):
        loop.advance(0)


def test_loop_stops_at_a_moving_obstacle_at_its_time_and_at_a_stall():
    """A circle crossing the line: at t = 0 it is far off the robot's path, it arrives when the robot does."""
    crossing = _line(goal=(8.0, 0.0), obstacles=[{"type": "circle", "center": [2.0, -2.0], "radius": 0.3,
                                                  "velocity": [0.0, 2.0]}])
    loop = Loop(Straight(), SceneBatch([crossing]), seeds=[0], rules=Rules(stop_on_collision=True))
    loop.advance()
    t = int(loop.steps[0])
    p = loop.x[:, :2]
    assert float(crossing.min_barrier(p[0], t * 0.05)) < 0 and float(crossing.min_barrier(p[0])) > 0
    assert float(crossing.min_barrier(p[0] - torch.tensor([0.1, 0.0], dtype=DT), (t - 1) * 0.05)) >= 0
    stall = Loop(Straight(v=0.0), SceneBatch([_line()]), seeds=[0], rules=Rules(stop_on_stall=True, stall_window=5))
    stall.advance()
    assert stall.steps.tolist() == [5] and Rules(stall_window=5).deadlocked(torch.full((6,), 4.0, dtype=DT), 5, False)


def test_single_and_batched_runs_record_diagnostics_at_the_controllers_precision():
    """One loop, one conversion: a diagnostic is kept in float64 as the controller reports it, in single and
    batched runs alike (rounding a scalar diagnostic to float32 in one of them would make a float64
    controller's ``ess`` and ``safe_fraction`` differ between them in the float32 rounding)."""
    from torch_mppi_cbf import run_episode
    from types import SimpleNamespace

    class Reporting(Straight):
        def forward(self, x):
            u = super().forward(x)
            third = torch.full(x.shape[:-1], 1.0 / 3.0, dtype=DT)
            self.last = SimpleNamespace(ess=third, safe_fraction=third)
            return u

    s = _line(steps=3)
    single = run_episode(Reporting(), s)
    assert single.ess.tolist() == [1.0 / 3.0] * 3 and single.safe_fraction.tolist() == [1.0 / 3.0] * 3
    loop = Loop(Reporting(), SceneBatch([s, s]), seeds=[0, 1], limits=[3, 3])
    log = EpisodeLog(loop)
    loop.advance(observers=[log])
    for e in range(2):
        assert torch.equal(log.result(loop, e).ess, single.ess) and torch.equal(log.result(loop, e).states, single.states)


def test_loop_validation():
    scenes = SceneBatch([_line(), _line()])
    with pytest.raises(ValueError, match="seeds: expected 2 episode seeds"):
        Loop(Straight(), scenes, seeds=[0])
    with pytest.raises(ValueError, match=r"batched: an unbatched controller \(x \(n,\)\) runs one scene"):
        Loop(Straight(), scenes, batched=False)
    with pytest.raises(ValueError, match="limits: expected 2 step limits"):
        Loop(Straight(), scenes, limits=[3])
    with pytest.raises(ValueError, match="plant: expected an object with step"):
        Loop(Straight(), scenes, plant=lambda x, u: x)
    with pytest.raises(ValueError, match="scenes: expected a SceneBatch"):
        Loop(Straight(), _line())
