"""The scenario field ``footprint``: the robot's body in scenario files, the controllers' barrier and the
collision test of the closed loop. References: brute-force geometry (the discs' distances to circles in
closed form, the true rectangle sampled densely), the point robot's behaviour where no footprint is given."""

from __future__ import annotations

import math

import pytest
import torch

from torch_mppi_cbf import MPPICBF
from torch_mppi_cbf.cbf.footprint import BodyBarrier
from torch_mppi_cbf.sim.loop import EpisodeLog, Loop, SceneBatch, episode_result
from torch_mppi_cbf.sim.scenarios import Scenario

F64 = torch.float64
RECT = {"type": "rectangle", "length": 1.0, "width": 0.4, "discs": 3}


def _scene(**kw) -> Scenario:
    base = dict(start=(0.0, 0.0, 0.0), goal=(4.0, 0.0), obstacles=[(2.0, 0.9, 0.5)], dt=0.1, max_steps=30)
    return Scenario(**{**base, **kw})


def test_footprint_field_parses_round_trips_and_names_errors():
    s = _scene(footprint=RECT)
    assert s.footprint == ("rectangle", (("discs", 3), ("length", 1.0), ("width", 0.4)))
    again = Scenario.from_dict(s.to_dict())
    assert again == s and hash(again) == hash(s)
    assert s.to_dict()["footprint"] == RECT and _scene().to_dict()["footprint"] is None
    fp = s.footprint_model()
    assert fp.num_discs == 3 and fp.rectangle_shape == (1.0, 0.4, 0.0, 0.0)
    discs = _scene(footprint={"type": "discs", "offsets": [[0.3, 0.0], [-0.3, 0.0]], "radii": [0.2, 0.25]})
    assert Scenario.from_dict(discs.to_dict()) == discs
    bad = [
        ({"type": "triangle"}, "footprint.type"),
        ({"type": "circle"}, "footprint.radius"),
        ({"type": "circle", "radius": -1.0}, "footprint"),
        ({"type": "rectangle", "length": 1.0, "width": 0.4, "discs": 0}, "footprint"),
        ({"type": "circle", "radius": 0.3, "extra": 1}, "footprint.extra"),
        ({"type": "discs", "offsets": [[0.0, 0.0]], "radii": [0.1, 0.2]}, "footprint"),
        ("big", "footprint"),
    ]
    for value, name in bad:
        with pytest.raises(ValueError, match=name.replace(".", r"\.")):
            _scene(footprint=value)
    with pytest.raises(ValueError, match="footprint.*heading"):  # a rectangle turns; the double integrator has no heading
        _scene(start=(0.0, 0.0, 0.0, 0.0), model="double-integrator", footprint=RECT)
    _scene(start=(0.0, 0.0, 0.0, 0.0), model="double-integrator", footprint={"type": "circle", "radius": 0.3})


def test_body_clearance_against_geometry():
    """``body_clearance``: the least distance of the discs to the circle (closed form), at random poses; it is
    at most the true rectangle's signed distance (the discs cover it) and, where the rectangle is clear, within
    the cover's excess of it."""
    s = _scene(footprint=RECT)
    g = torch.Generator().manual_seed(0)
    states = torch.cat([torch.rand(200, 2, generator=g, dtype=F64) * 4 - torch.tensor([0.0, 1.0], dtype=F64),
                        (torch.rand(200, 1, generator=g, dtype=F64) * 2 - 1) * math.pi], -1)
    got = s.body_clearance(states)
    o, r = torch.tensor([2.0, 0.9], dtype=F64), 0.5
    c, si = states[:, 2].cos(), states[:, 2].sin()
    rad = math.hypot(1.0 / 6, 0.2)
    ref = torch.full((200,), math.inf, dtype=F64)
    for dx in (-1.0 / 3, 0.0, 1.0 / 3):
        q = states[:, :2] + torch.stack([c * dx, si * dx], -1)
        ref = torch.minimum(ref, (q - o).norm(dim=-1) - r - rad)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)
    # the true rectangle, sampled on a fine grid of its area
    u = torch.linspace(-0.5, 0.5, 41, dtype=F64)
    w = torch.linspace(-0.2, 0.2, 17, dtype=F64)
    U, W = torch.meshgrid(u, w, indexing="ij")
    pts = states[:, None, :2] + torch.stack([c[:, None] * U.flatten() - si[:, None] * W.flatten(),
                                             si[:, None] * U.flatten() + c[:, None] * W.flatten()], -1)
    true = ((pts - o).norm(dim=-1) - r).amin(-1)
    assert bool((got <= true + 1e-9).all())
    clear = true >= 0  # outside: within the cover's excess (its Hausdorff distance to the rectangle) plus the grid's spacing
    assert int(clear.sum()) >= 100 and bool((true - got <= rad - 1.0 / 6 + 0.02)[clear].all())
    assert torch.equal(_scene().body_clearance(states), _scene().clearance(states[:, :2]))


def test_scene_batch_builds_body_barrier_and_counts_body_collisions():
    """With a footprint the batch's controller sees one row per disc and obstacle, and a start where the body
    (not the position) overlaps an obstacle is a collision; without one, the same start is not."""
    s = _scene(footprint=RECT, start=(1.5, 0.45, 0.5))  # centre 0.2 m outside the circle, the front disc inside
    assert s.clearance(torch.tensor(s.start[:2], dtype=F64)) > 0 and s.body_clearance(s.start_tensor()) < 0
    batch = SceneBatch([s, _scene(footprint=RECT)])
    barrier = batch.barrier()
    assert isinstance(barrier, BodyBarrier)
    x = torch.tensor([s.start, (0.0, 0.0, 0.0)], dtype=torch.get_default_dtype())
    assert barrier(x).shape == (2, 3)
    assert batch.collided(x.to(F64), 0.0).tolist() == [True, False]
    assert SceneBatch([_scene(start=(1.5, 0.45, 0.5))]).collided(x[:1].to(F64), 0.0).tolist() == [False]
    with pytest.raises(ValueError, match="footprint"):
        SceneBatch([s, _scene()])
    res = episode_result(s, s.start_tensor()[None], torch.zeros(0, 2, dtype=F64), safe_fraction=torch.zeros(0),
                         ess=torch.zeros(0), solver_ms=torch.zeros(0), step_ms=torch.zeros(0))
    assert res.collided and float(res.clearance[0]) < 0


def test_closed_loop_with_a_footprint_keeps_the_body_clear():
    """MPPI-CBF on a scene whose gap lets the point through but not the body: with the footprint in the
    scenario, no disc of the executed states ever touches an obstacle, and the actions stay finite."""
    s = _scene(footprint={"type": "rectangle", "length": 0.8, "width": 0.4}, obstacles=[(2.0, 0.55, 0.4), (2.0, -0.75, 0.4)],
               max_steps=25)
    batch = SceneBatch([s])
    ctrl = batch.controller(MPPICBF, num_samples=48, horizon=10, seed=0)
    loop = Loop(ctrl, batch)
    log = EpisodeLog(loop)
    with torch.no_grad():
        loop.advance(observers=[log])
    res = log.result(loop, 0)
    assert res.failure is None and bool(torch.isfinite(res.actions).all())
    assert not res.collided and float(res.clearance.min()) >= 0.0
    torch.testing.assert_close(res.clearance, s.body_clearance(res.states, torch.arange(res.steps + 1, dtype=F64) * s.dt))


def test_runner_controller_sees_the_body():
    """``run``'s controller (one scene) gets the body rows too: ``Scenario.barrier()`` with a footprint."""
    from torch_mppi_cbf.sim.runner import build_controller

    s = _scene(footprint=RECT)
    ctrl = build_controller("mppi-cbf", s, samples=16, horizon=5, seed=0)
    assert isinstance(ctrl.barrier, BodyBarrier) and ctrl.barrier.num_constraints == 3
    assert not isinstance(_scene().barrier(), BodyBarrier)
