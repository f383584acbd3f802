"""The closed loop's pieces: one scene batch of every obstacle kind (its barrier and bookkeeping against each
scene's own), the core loop (against hand-computed episodes and the single-environment run), the rules."""

from __future__ import annotations

import pytest
import torch

from torch_mppi_cbf.barriers import PAD_VALUE
from torch_mppi_cbf.experiments.fields import cluttered_field
from torch_mppi_cbf.loop import SceneBatch
from torch_mppi_cbf.scenarios import BUILTIN_SCENARIOS, GROUPS, Scenario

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
