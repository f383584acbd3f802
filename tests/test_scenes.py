"""Obstacle kinds in scenarios: the JSON schema, time-aware bookkeeping, the built-in scenes, plots and
animations, the field generator's kind options, and the obstacle benchmark script."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import run_script

from torch_mppi_cbf.app import cli
from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.experiments.fields import FieldSpec, cluttered_field
from torch_mppi_cbf.app.plotting import _box_corners, plot_animation, plot_samples, plot_trajectories
from torch_mppi_cbf.sim.runner import CONTROLLERS, build_controller, run_episode
from torch_mppi_cbf.sim.scenarios import BUILTIN_SCENARIOS, Box, Circle, Ellipse, Scenario, Wall, crossing

DT = torch.float64
GIF_MAGIC = b"GIF89a"

MIXED = [
    [2.0, 3.0, 0.5],
    {"type": "circle", "center": [1.0, -2.0], "radius": 0.4, "velocity": [0.5, 1.0]},
    {"type": "wall", "point": [0.0, 5.0], "normal": [0.0, -2.0]},
    {"type": "box", "center": [4.0, 0.0], "size": [1.0, 0.5], "angle": 0.3},
    {"type": "ellipse", "center": [6.0, 2.0], "axes": [0.8, 0.3]},
    {"type": "box", "center": [3.0, -3.0], "size": [0.6, 0.6], "velocity": [0.0, 0.5]},
]


def _mixed(**kw) -> Scenario:
    return Scenario(**{"start": [0.0, 0.0, 0.0], "goal": [8.0, 0.0], "obstacles": MIXED, **kw})


class Straight:
    """Drives straight ahead at a constant speed (a robot that ignores every obstacle)."""

    def __init__(self, speed):
        self.speed = speed

    def __call__(self, x):
        return torch.tensor([self.speed, 0.0], dtype=DT)


# ----------------------------------------------------------------------------- schema
def test_mixed_obstacles_parse_into_records_and_round_trip(tmp_path):
    s = _mixed()
    kinds = [type(o) for o in s.obstacles]
    assert kinds == [tuple, Circle, Wall, Box, Ellipse, Box]
    assert s.obstacles[0] == (2.0, 3.0, 0.5) and s.obstacles[4].angle == 0.0 and s.obstacles[5].velocity == (0.0, 0.5)
    assert s.time_varying and not Scenario.builtin("single").time_varying
    for sc in [s] + [Scenario.builtin(name) for name in BUILTIN_SCENARIOS]:
        path = tmp_path / "s.json"
        sc.to_json(path)
        assert Scenario.from_json(path) == sc
        assert Scenario.from_dict(json.loads(path.read_text())) == sc
        assert Scenario.from_dict(sc.to_dict()).to_dict() == sc.to_dict()
    # a static circle object is the plain [x, y, r] row, whichever way it is written
    as_object = _mixed(obstacles=[{"type": "circle", "center": [2, 3], "radius": 0.5}])
    assert as_object == _mixed(obstacles=[[2, 3, 0.5]]) and as_object.to_dict()["obstacles"] == [[2.0, 3.0, 0.5]]
    # records passed directly are validated and kept
    assert _mixed(obstacles=[Wall(point=(0, 5), normal=(0, -1))]).obstacles == (Wall(point=(0.0, 5.0), normal=(0.0, -1.0)),)


@pytest.mark.parametrize(
    "index, edit, match",
    [
        (1, {"radius": -0.4}, r"'obstacles\[1\]\.radius': expected a radius > 0"),
        (1, {"velocity": [1.0]}, r"'obstacles\[1\]\.velocity': expected 2 numbers"),
        (1, {"type": "triangle"}, r"'obstacles\[1\]\.type': must be one of \['circle', 'wall', 'box', 'ellipse'\]"),
        (2, {"normal": [0, 0]}, r"'obstacles\[2\]\.normal': expected a non-zero normal"),
        (2, {"velocity": [0, 1]}, r"'obstacles\[2\]\.velocity': unknown field"),
        (3, {"size": [1.0, 0.0]}, r"'obstacles\[3\]\.size': expected two numbers > 0"),
        (3, {"angle": "steep"}, r"'obstacles\[3\]\.angle': expected a number"),
        (3, {"center": [4.0, math.inf]}, r"'obstacles\[3\]\.center\[1\]': expected a finite number"),
        (4, {"axes": [0.8]}, r"'obstacles\[4\]\.axes': expected 2 numbers"),
        (4, {"colour": "red"}, r"'obstacles\[4\]\.colour': unknown field; valid fields are \['type', 'center', 'axes'"),
    ],
)
def test_obstacle_errors_name_index_and_field(index, edit, match):
    obstacles = [dict(o) if isinstance(o, dict) else list(o) for o in MIXED]
    obstacles[index].update(edit)
    with pytest.raises(ValueError, match=match):
        _mixed(obstacles=obstacles)


@pytest.mark.parametrize(
    "entry, match",
    [
        ({"center": [0, 0], "radius": 1}, r"'obstacles\[0\]\.type': missing"),
        ({"type": "box", "center": [0, 0]}, r"'obstacles\[0\]\.size': missing"),
        ({"type": "wall", "normal": [0, 1]}, r"'obstacles\[0\]\.point': missing"),
        ("circle", r"'obstacles\[0\]': expected \[x, y, r\] or an object with a 'type'"),
        ([1.0, 2.0], r"'obstacles\[0\]': expected 3 numbers"),
    ],
)
def test_obstacle_structure_errors(entry, match):
    with pytest.raises(ValueError, match=match):
        _mixed(obstacles=[entry])


def test_record_construction_validates_with_its_own_name():
    with pytest.raises(ValueError, match=r"'ellipse\.axes': expected two numbers > 0"):
        Ellipse(center=(0, 0), axes=(1, -1))
    with pytest.raises(ValueError, match=r"'circle\.radius': expected a radius > 0"):
        Circle(center=(0, 0), radius=0)


@pytest.mark.parametrize(
    "obstacle, index",
    [
        ({"type": "box", "center": [8.0, 0.5], "size": [1.0, 1.2], "angle": 0.1}, 1),
        ({"type": "wall", "point": [7.0, 0.0], "normal": [-1.0, 0.0]}, 1),  # the goal is behind the wall
        ({"type": "ellipse", "center": [8.5, 0.0], "axes": [0.7, 0.2]}, 1),
        ({"type": "circle", "center": [8.0, -1.0], "radius": 1.2, "velocity": [0, 5]}, 1),  # at t = 0
    ],
)
def test_goal_inside_any_kind_is_an_error(obstacle, index):
    with pytest.raises(ValueError, match=rf"'goal': inside obstacles\[{index}\]"):
        _mixed(obstacles=[[2, 3, 0.5], obstacle])
    # a moving obstacle that only passes over the goal later is allowed
    _mixed(obstacles=[{"type": "circle", "center": [8.0, -3.0], "radius": 0.5, "velocity": [0, 1]}])


def test_obstacle_tensor_only_for_static_circles():
    assert Scenario.builtin("narrow").obstacle_tensor().shape == (3, 3)
    with pytest.raises(ValueError, match=r"obstacle_tensor: needs static circles only; obstacles\[1\] is a moving circle"):
        _mixed().obstacle_tensor()


# ----------------------------------------------------------------------------- bookkeeping
def test_min_barrier_and_clearance_are_time_aware_closed_forms():
    s = _mixed()
    g = torch.Generator().manual_seed(0)
    p = torch.rand(200, 2, generator=g, dtype=DT) * torch.tensor([9.0, 11.0], dtype=DT) - torch.tensor([1.0, 5.0], dtype=DT)
    t = torch.rand(200, generator=g, dtype=DT) * 3
    x = torch.cat((p, torch.zeros(200, 1, dtype=DT)), -1)
    rows = s.barrier().double()(x, t)
    assert rows.shape == (200, len(MIXED))
    values = s.barrier_values(p, t)
    # the controllers' rows are these values, grouped by kind (static circles, moving circles, walls,
    # static boxes, moving boxes, ellipses)
    torch.testing.assert_close(rows, values[:, [0, 1, 2, 3, 5, 4]])
    torch.testing.assert_close(s.min_barrier(p, t), rows.amin(-1))
    # the moving circle: closed form at the state's time
    c = torch.tensor([1.0, -2.0], dtype=DT) + t[:, None] * torch.tensor([0.5, 1.0], dtype=DT)
    torch.testing.assert_close(values[:, 1], (p - c).square().sum(-1) - 0.16)
    clear = s.clearance(p, t)
    torch.testing.assert_close(s._per_obstacle("signed_distance", p, t)[:, 1], (p - c).norm(dim=-1) - 0.4)
    assert torch.equal(clear < 0, s.min_barrier(p, t) < 0)
    assert int((clear < 0).sum()) >= 10  # some points are inside (the wall's side, mostly)
    # without t: time 0
    torch.testing.assert_close(s.min_barrier(p), s.min_barrier(p, torch.zeros(200, dtype=DT)))
    # a single position and a float time
    assert s.min_barrier(p[0], 1.5).shape == ()


def test_run_episode_evaluates_moving_obstacles_at_each_state_time():
    s = crossing()
    res = run_episode(Straight(5.0), s, max_steps=40)
    T = torch.arange(len(res.states), dtype=DT) * s.dt
    torch.testing.assert_close(res.min_barrier, s.min_barrier(res.states[:, :2], T))
    torch.testing.assert_close(res.clearance, s.clearance(res.states[:, :2], T))
    assert res.collided and res.min_clearance < -0.5  # it drives through the crossing circle
    # evaluated at t = 0 instead, the same states would never touch the obstacle (it starts 2.4 m away)
    assert float(s.min_barrier(res.states[:, :2]).min()) > 0
    assert res.clearance.argmin() == 16  # (4, 0) at t = 0.8 s: where the circle crosses


# ----------------------------------------------------------------------------- built-in scenes
def test_crossing_is_timed_to_hit_a_blind_robot():
    s = Scenario.builtin("crossing")
    (o,) = s.obstacles
    assert isinstance(o, Circle) and o.velocity == (0.0, 3.0) and o.radius == 0.8
    # at (4, 0) at t = 0.8 s; the circle is 2.4 m below the path at t = 0
    assert float(s.clearance(torch.tensor([4.0, 0.0], dtype=DT), 0.8)) == pytest.approx(-0.8)
    assert float(s.clearance(torch.tensor([4.0, 0.0], dtype=DT), 0.0)) == pytest.approx(2.4 - 0.8)
    for speed in (4.5, 5.0, 5.5):  # the controllers' free-field speed: ~5 m/s
        assert run_episode(Straight(speed), s, max_steps=40).collided, speed
    with pytest.raises(ValueError, match="speed, meet"):
        crossing(speed=0.0)


def test_corridor_doorway_and_walls():
    s = Scenario.builtin("corridor")
    kinds = [type(o) for o in s.obstacles]
    assert kinds == [Wall, Wall, Box, Box]
    ys = torch.linspace(-1.195, 1.195, 240, dtype=DT)  # midpoints of a 0.01 grid
    at_door = s.clearance(torch.stack((torch.full_like(ys, 4.0), ys), -1))
    free = ys[at_door > 0]
    # the cross wall is closed except for the doorway [0.2, 0.8], above the straight path
    assert float(free.min()) == pytest.approx(0.205) and float(free.max()) == pytest.approx(0.795)
    assert float(s.clearance(torch.tensor([4.0, 0.0], dtype=DT))) == pytest.approx(-0.1)  # inside the lower jamb
    assert float(s.clearance(torch.tensor([4.0, 0.5], dtype=DT))) == pytest.approx(0.3)  # the doorway's middle
    # between the cross wall and the ends, the corridor is 2 m wide
    assert float(s.clearance(torch.tensor([2.0, 0.0], dtype=DT))) == pytest.approx(1.0)


def _boundary(o, n=200):
    if isinstance(o, Box):
        c = _box_corners(o, 0.0)
        u = np.linspace(0, 1, n)[:, None]
        return torch.tensor(np.concatenate([c[i] + (c[(i + 1) % 4] - c[i]) * u for i in range(4)]))
    phi = torch.linspace(0, 2 * math.pi, 4 * n, dtype=DT)
    a, b = o.axes
    local = torch.stack((a * phi.cos(), b * phi.sin()), -1)
    ca, sa = math.cos(o.angle), math.sin(o.angle)
    return torch.tensor(o.center, dtype=DT) + local @ torch.tensor([[ca, sa], [-sa, ca]], dtype=DT)


def test_boxes_room_is_cluttered_with_rotated_boxes_and_passable_gaps():
    s = Scenario.builtin("boxes")
    recs = s.obstacle_records()
    walls = [o for o in recs if isinstance(o, Wall)]
    shapes = [o for o in recs if not isinstance(o, Wall)]
    assert len(walls) == 4 and sum(isinstance(o, Box) for o in shapes) == 7 and sum(isinstance(o, Ellipse) for o in shapes) == 1
    assert sum(isinstance(o, Box) and o.angle != 0 for o in shapes) == 5
    line = torch.stack((torch.linspace(0, 8, 801, dtype=DT), torch.zeros(801, dtype=DT)), -1)
    assert bool((s.clearance(line) < 0).any())  # the straight path is blocked
    zero = torch.tensor(0.0, dtype=DT)
    gaps = [float(p.signed_distance(_boundary(o), zero).min()) for o in shapes for p in recs if p is not o]
    assert min(gaps) >= 0.46 and min(gaps) < 0.47
    for point in (s.start[:2], s.goal):
        assert float(s.clearance(torch.tensor(point, dtype=DT))) > 0.5


def test_mppi_cbf_runs_on_every_builtin_scene():
    """A few steps at small K: finite actions, rows of every kind, time-varying rows moving with the clock."""
    for name in BUILTIN_SCENARIOS:
        s = Scenario.builtin(name)
        ctrl = build_controller("mppi-cbf", s, samples=8, horizon=4, seed=0, dtype=torch.float64)
        res = run_episode(ctrl, s, seed=0, max_steps=3)
        assert res.steps == 3 and res.failure is None and bool(torch.isfinite(res.actions).all()), name
        assert ctrl.barrier.num_constraints == len(s.obstacles)
    assert float(ctrl.last.time) == pytest.approx(2 * s.dt)


# ----------------------------------------------------------------------------- plots and the CLI
def test_plots_draw_every_kind(tmp_path):
    s = _mixed()
    res = run_episode(Straight(2.0), s, max_steps=30)
    fig = plot_trajectories(s, [res], tmp_path / "t.png", "mixed")
    assert (tmp_path / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ax = fig.axes[0]
    # 3 static shapes + 1 wall + 2 moving obstacles at 6 times + the goal disc
    assert len(ax.patches) == 3 + 1 + 2 * 6 + 1
    ylim = ax.get_ylim()
    assert ylim[1] >= 5.0  # the wall's line at y = 5 is in view
    fig = plot_samples(s, torch.randn(8, 5, 3, dtype=DT), torch.rand(8, dtype=DT) + 1, None, time=0.5)
    assert len(fig.axes[0].patches) == 3 + 1 + 2 * 2 + 1


def test_animation_writes_a_gif_with_one_frame_per_state(tmp_path):
    from PIL import Image

    s = crossing()
    res = run_episode(Straight(5.0), s, max_steps=9)
    path = plot_animation(s, res, tmp_path / "a.gif", "blind", stride=2)
    assert Path(path).read_bytes()[:6] == GIF_MAGIC
    with Image.open(path) as im:
        assert im.n_frames == 6  # states 0, 2, 4, 6, 8 and the last, 9
    with pytest.raises(ValueError, match=r"path: expected a \.gif file"):
        plot_animation(s, res, tmp_path / "a.png")
    with pytest.raises(ValueError, match="stride"):
        plot_animation(s, res, tmp_path / "a.gif", stride=0)


def test_cli_runs_a_new_scene_and_writes_gifs(tmp_path, monkeypatch, capsys):
    def fake_build(name, scenario, *, samples, horizon, seed, **kw):
        return Straight(5.0)

    monkeypatch.setattr(cli, "build_controller", fake_build)
    out = tmp_path / "o"
    rc = cli.main(["run", "--scenario", "crossing", "--controller", "mppi", "--samples", "4", "--horizon", "3",
                   "--seeds", "3:4", "--max-steps", "18", "--gif", "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert (out / "episode_3.gif").read_bytes()[:6] == GIF_MAGIC
    recs = json.loads((out / "metrics.json").read_text())["records"]
    assert all(r["collided"] for r in recs)  # time-aware: the blind robot meets the crossing circle
    assert cli.build_parser().parse_args(["run", "--scenario", "boxes", "--controller", "mppi", "--samples", "1",
                                          "--horizon", "1", "--seeds", "0:1", "--out", "x"]).gif is False


# ----------------------------------------------------------------------------- field generator
def test_field_kinds_keep_the_layout_and_are_seeded():
    base = cluttered_field(3)
    assert all(isinstance(o, tuple) for o in base.obstacles)
    mixed = cluttered_field(3, box_fraction=0.25, ellipse_fraction=0.25, moving_fraction=0.2, speed_range=(0.5, 1.0))
    assert mixed == cluttered_field(3, box_fraction=0.25, ellipse_fraction=0.25, moving_fraction=0.2, speed_range=(0.5, 1.0))
    assert mixed != cluttered_field(4, box_fraction=0.25, ellipse_fraction=0.25, moving_fraction=0.2, speed_range=(0.5, 1.0))
    recs = mixed.obstacle_records()
    counts = {k: sum(o.type == k for o in recs) for k in ("box", "ellipse", "circle")}
    assert counts == {"box": 5, "ellipse": 5, "circle": 10}
    moving = [o for o in recs if o.velocity is not None]
    assert len(moving) == 4 and all(isinstance(o, Circle) for o in moving)
    assert all(0.5 - 1e-6 <= math.hypot(*o.velocity) <= 1.0 + 1e-6 for o in moving)
    for old, new in zip(base.obstacle_records(), recs):  # same centres; every shape inside its circle
        assert new.center == old.center
        if isinstance(new, Box):
            assert math.hypot(*new.size) / 2 == pytest.approx(old.radius, abs=1e-5)
        elif isinstance(new, Ellipse):
            assert new.axes[0] == old.radius and new.axes[1] <= old.radius
        else:
            assert new.radius == old.radius
    with pytest.raises(ValueError, match="expected a sum <= 1"):
        FieldSpec(box_fraction=0.6, ellipse_fraction=0.6)
    with pytest.raises(ValueError, match="aspect_range"):
        FieldSpec(aspect_range=(0.5, 2.0))
    with pytest.raises(ValueError, match="speed_range"):
        FieldSpec(speed_range=(1.0, 0.5))


# ----------------------------------------------------------------------------- benchmark script
def test_bench_obstacles_quick(tmp_path, capsys):
    out = tmp_path / "obstacles.md"
    run_script("bench_obstacles.py")["main"](["--quick", "--output", str(out)])
    text = out.read_text()
    rows = [r.split("|")[1:-1] for r in text.splitlines() if r.startswith("| ") and "---" not in r]
    header, body = [c.strip() for c in rows[0]], rows[1:]
    assert header[:3] == ["scene", "controller", "episodes"]
    assert {r[0].strip() for r in body} == set(BUILTIN_SCENARIOS)
    assert {r[1].strip() for r in body} == {*CONTROLLERS, "blind"}
    for r in body:
        assert int(r[2]) == 1
    assert "bench_obstacles.py --quick" in text and "distance to the goal euclidean" in text
    geodesic = run_script("bench_obstacles.py")["main"](["--quick", "--no-write", "--scenes", "corridor",
                                                         "--controllers", "mppi", "--goal-distance", "geodesic"])
    assert "distance to the goal geodesic" in geodesic and "| corridor | mppi | 1 |" in geodesic


def test_new_scenes_with_a_relative_degree_two_model():
    """The union of shapes is position-only: a double integrator needs the high-order condition (the builder's
    default for it)."""
    s = Scenario.builtin("boxes").with_dynamics("double-integrator")
    assert s.barrier().position_only
    with pytest.raises(ValueError, match=r"rows 0\.\.11 have L_g h = 0 for DoubleIntegrator2D"):
        build_controller("mppi-cbf", s, samples=8, horizon=4, seed=0, condition="continuous")
    ctrl = build_controller("mppi-cbf", s, samples=8, horizon=4, seed=0)
    assert ctrl.condition == "hocbf"
    res = run_episode(ctrl, s, seed=0, max_steps=3)
    assert res.steps == 3 and res.failure is None and not res.collided
