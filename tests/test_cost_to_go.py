"""The geodesic cost-to-go (torch_mppi_cbf.cost_to_go): against closed-form distances, finite differences,
the batched and unbatched fields, the scene field ``goal_distance``, and a closed loop it gets out of."""

import dataclasses
import math

import pytest
import torch

from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.cost_to_go import MAX_NODES, DistanceField
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import Unicycle
from torch_mppi_cbf.sim.loop import SceneBatch
from torch_mppi_cbf.sim.runner import build_controller, run_episode
from torch_mppi_cbf.sim.scenarios import Box, Circle, Scenario

F64 = torch.float64
RES = 0.1
SLOPE = 1.0 / math.cos(0.5 * math.atan(0.5))  # 16 directions: the widest gap between two is atan(1/2)


def _free(p):
    return torch.ones(p.shape[:-1], dtype=p.dtype)


def _points(n, lo, hi, seed):
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(n, 2, generator=g, dtype=F64)


@pytest.mark.parametrize("goal", [(0.3, 0.1), (0.0, 0.0), (-1.23, 2.71)])
def test_free_space_is_the_straight_line_within_the_grids_bound(goal):
    field = DistanceField.solve(_free, goal, (-5.0, -5.0), (5.0, 5.0), resolution=RES)
    p = _points(4000, -5.0, 5.0, seed=1)
    exact = torch.linalg.vector_norm(p - torch.tensor(goal, dtype=F64), dim=-1)
    d = field(p.to(field.values.dtype)).to(F64)
    assert bool((d >= exact - 1e-9).all())  # a grid path is never shorter than the segment
    assert float(field(torch.tensor(goal, dtype=field.values.dtype))) < 1e-6  # the goal is a node: 0 there
    assert bool((d <= SLOPE * exact + 0.5 * RES).all())


def _around_circle(p, goal, r):
    """The shortest path from p to goal round the disc |x| <= r (both outside it), in closed form."""
    a, b = p.norm(dim=-1), goal.norm()
    ta, tb = (a * a - r * r).sqrt(), (b * b - r * r).sqrt()
    cos = (p * goal).sum(-1) / (a * b)
    angle = torch.arccos(cos.clamp(-1, 1))
    blocked = angle > torch.arccos(r / a) + torch.arccos(r / b)
    wrapped = ta + tb + r * (angle - torch.arccos(r / a) - torch.arccos(r / b))
    return torch.where(blocked, wrapped, torch.linalg.vector_norm(p - goal, dim=-1))


def test_round_a_circle_against_the_closed_form():
    r, goal = 1.0, torch.tensor([3.0, 0.4], dtype=F64)
    field = DistanceField.solve(CircleObstacles(torch.tensor([[0.0, 0.0]], dtype=F64), torch.tensor([r], dtype=F64)),
                                goal, (-5.0, -4.0), (5.0, 4.0), resolution=RES)
    p = _points(3000, -4.0, 4.0, seed=2)
    p = p[p.norm(dim=-1) > r + 2 * RES]
    exact = _around_circle(p, goal, r)
    d = field(p.to(field.values.dtype)).to(F64)
    straight = torch.linalg.vector_norm(p - goal, dim=-1)
    behind = exact > straight + 0.2  # well hidden behind the disc
    assert int(behind.sum()) > 100
    assert bool((d >= exact - 0.5 * RES).all())  # an edge may clip the disc's boundary between its samples
    assert bool((d <= SLOPE * exact + 2 * RES).all())
    assert bool((d[behind] > straight[behind] + 0.15).all())  # it goes round


def test_inside_an_obstacle_the_path_costs_obstacle_weight_per_metre():
    # a box from wall to wall of the tabulated region: the only way to the goal crosses it
    box = Box(center=(0.0, 0.0), size=(0.6, 20.0))
    free = lambda p: box.signed_distance(p, p.new_zeros(()))  # noqa: E731
    for weight in (5.0, 100.0):
        field = DistanceField.solve(free, (2.0, 0.0), (-3.0, -2.0), (3.0, 2.0), resolution=RES, obstacle_weight=weight)
        d = field(torch.tensor([[-2.0, 0.0], [0.0, 0.0]], dtype=field.values.dtype)).to(F64)
        # straight across: 3.4 m in free space, 0.6 m inside (each boundary blurred by at most a cell)
        assert abs(float(d[0]) - (3.4 + 0.6 * weight)) <= RES * weight
        assert abs(float(d[1]) - (2.0 + 0.3 * (weight - 1))) <= RES * weight  # from the middle: the near exit
        assert math.isfinite(float(d[0]))


def test_clearance_prefers_the_wide_gap():
    # a wall across x = 0 (0.2 m thick) with a 0.3 m gap on the straight line and a 2 m gap at y in [2, 4]
    wall = [Box(center=(0.0, -2.575), size=(0.2, 4.85)), Box(center=(0.0, 1.075), size=(0.2, 1.85)),
            Box(center=(0.0, 4.5), size=(0.2, 1.0))]
    free = lambda p: torch.stack([b.signed_distance(p, p.new_zeros(())) for b in wall], -1).amin(-1)  # noqa: E731
    start = torch.tensor([[-2.0, 0.0]])
    tight = DistanceField.solve(free, (2.0, 0.0), (-3.0, -5.0), (3.0, 5.0), resolution=RES)
    wide = DistanceField.solve(free, (2.0, 0.0), (-3.0, -5.0), (3.0, 5.0), resolution=RES, clearance=0.5)
    assert float(tight(start.to(tight.values.dtype))) <= SLOPE * 4.0 + 2 * RES  # straight through the tight gap
    # round through the wide one: at least the way through its edge (2 hypot(2, 2)), at most a way that
    # keeps 0.5 m everywhere, (-2, 0) -> (-0.6, 3) -> (0.6, 3) -> (2, 0)
    d = float(wide(start.to(wide.values.dtype)))
    assert 2 * math.hypot(2.0, 2.0) <= d <= SLOPE * (2 * math.hypot(1.4, 3.0) + 1.2) + 2 * RES
    with pytest.raises(ValueError, match="clearance"):
        DistanceField.solve(free, (2.0, 0.0), (-3.0, -5.0), (3.0, 5.0), clearance=-1.0)


def test_gradient_matches_central_differences():
    field = DistanceField.solve(CircleObstacles([[0.0, 0.0]], [1.0]), (3.0, 0.0), (-4.0, -3.0), (4.0, 3.0), resolution=RES)
    field = field.double()
    p = torch.tensor([[-2.0337, 0.4113], [1.5171, 1.8829], [-3.0213, -2.2437], [5.3, 0.71]], dtype=F64, requires_grad=True)
    (g,) = torch.autograd.grad(field(p).sum(), p)
    eps = 1e-6
    for k in range(2):
        e = torch.zeros(2, dtype=F64)
        e[k] = eps
        fd = (field(p.detach() + e) - field(p.detach() - e)) / (2 * eps)
        torch.testing.assert_close(g[:, k], fd, rtol=1e-6, atol=1e-8)


def test_near_the_goal_the_exact_distance():
    """Within GOAL_CELLS cells of a goal off the nodes the field blends into |p - g|: exactly 0 at the goal, the
    Euclidean distance's own minimum (bilinear interpolation alone flattens it by up to half a cell)."""
    goal = torch.tensor([0.537, -0.261], dtype=F64)
    field = DistanceField.solve(_free, goal, (-1.0, -1.0), (1.0, 1.0), resolution=RES).double()
    assert float(field(goal)) < 1e-7  # 0 up to the goal buffer's float32 rounding
    ring = goal + 0.05 * torch.stack([torch.cos(t := torch.linspace(0, 6.28, 16, dtype=F64)), torch.sin(t)], -1)
    torch.testing.assert_close(field(ring), torch.full((16,), 0.05 * (1 - 0.25), dtype=F64) + 0.25 * field.__class__(
        field.values, field.origin, field.resolution)(ring))  # lerp(exact, bilinear, r / (2 cells)) at r = 0.05
    far = DistanceField(field.values, field.origin, field.resolution)  # no goal given: bilinear everywhere
    p = torch.tensor([[0.9, 0.9], [-0.8, 0.3]], dtype=F64)
    torch.testing.assert_close(field(p), far(p))


def test_outside_the_grid_the_nearest_value_plus_the_distance():
    field = DistanceField.solve(_free, (0.0, 0.0), (-1.0, -1.0), (1.0, 1.0), resolution=RES).double()
    d = field(torch.tensor([[4.0, 0.0], [1.0, 0.0], [-1.0, -5.0]], dtype=F64))
    edge = field(torch.tensor([[1.0, 0.0], [1.0, 0.0], [-1.0, -1.0]], dtype=F64))
    torch.testing.assert_close(d, edge + torch.tensor([3.0, 0.0, 4.0], dtype=F64))


def test_stacked_fields_equal_each_field_and_goal_cost_uses_them():
    goals = [(3.0, 0.5), (-2.0, -1.0)]
    fields = [DistanceField.solve(CircleObstacles([[0.0, 0.0]], [1.0]), g, (-4.0, -3.0), (4.0, 3.0), resolution=0.2)
              for g in goals]
    batch = DistanceField.stack(fields)
    assert batch.batch_shape == (2,)
    p = _points(2 * 7 * 5, -4.5, 4.5, seed=3).reshape(2, 7, 5, 2).to(batch.values.dtype)
    out = batch(p)
    for e in range(2):
        torch.testing.assert_close(out[e], fields[e](p[e]))
    cost = GoalCost(torch.tensor(goals), distance=batch)
    x = torch.cat([p, torch.zeros(2, 7, 5, 1, dtype=p.dtype)], -1)
    u = torch.zeros(2, 7, 5, 2, dtype=p.dtype)
    torch.testing.assert_close(cost(x, u, Unicycle()), 10.0 * out.square() + 4.0)


def test_goal_cost_in_free_space_is_the_papers_within_the_grids_bound():
    goal = torch.tensor([2.0, 1.0])
    plain = GoalCost(goal)
    geo = GoalCost(goal, distance=DistanceField.solve(_free, goal, (-3.0, -3.0), (4.0, 4.0), resolution=RES))
    x = torch.cat([_points(500, -3.0, 4.0, seed=4).float(), torch.zeros(500, 1)], -1)
    u = torch.zeros(500, 2)
    e = (plain(x, u, Unicycle()) - 4.0) / 10.0  # the squared distances
    g = (geo(x, u, Unicycle()) - 4.0) / 10.0
    assert bool((g >= e - 1e-4).all()) and bool((g.sqrt() <= SLOPE * e.sqrt() + 0.5 * RES).all())


def test_validation():
    good = dict(free=_free, goal=(0.0, 0.0), lower=(-1.0, -1.0), upper=(1.0, 1.0))
    cases = [
        (dict(goal=(3.0, 0.0)), "goal"),
        (dict(goal=(math.nan, 0.0)), "goal"),
        (dict(upper=(-2.0, 1.0)), "upper"),
        (dict(resolution=0.0), "resolution"),
        (dict(resolution=1e-4), "resolution"),
        (dict(obstacle_weight=0.5), "obstacle_weight"),
        (dict(free=3.0), "free"),
        (dict(free=lambda p: torch.ones(3)), "free"),
        (dict(free=lambda p: torch.full(p.shape[:-1], math.nan)), "free"),
    ]
    for change, name in cases:
        with pytest.raises(ValueError, match=name):
            args = {**good, **change}
            DistanceField.solve(args.pop("free"), **args)
    assert MAX_NODES < (2 / 1e-4) ** 2
    with pytest.raises(ValueError, match="values"):
        DistanceField(torch.zeros(5), (0.0, 0.0), 0.1)
    with pytest.raises(ValueError, match="values"):
        DistanceField(torch.full((3, 3), math.inf), (0.0, 0.0), 0.1)
    with pytest.raises(ValueError, match="origin"):
        DistanceField(torch.zeros(3, 3), (0.0,), 0.1)
    with pytest.raises(ValueError, match="goal"):
        DistanceField(torch.zeros(3, 3), (0.0, 0.0), 0.1, goal=torch.zeros(2, 2))  # one field, two goals
    a = DistanceField(torch.zeros(3, 3), (0.0, 0.0), 0.1)
    with pytest.raises(ValueError, match=r"fields\[1\]"):
        DistanceField.stack([a, DistanceField(torch.zeros(3, 4), (0.0, 0.0), 0.1)])
    with pytest.raises(ValueError, match=r"fields\[1\]"):
        DistanceField.stack([a, DistanceField(torch.zeros(3, 3), (0.0, 0.1), 0.1)])
    with pytest.raises(ValueError, match="distance"):
        GoalCost(torch.zeros(2, 2), distance=a)  # two goals, one field
    with pytest.raises(ValueError, match="distance"):
        GoalCost(torch.zeros(2), distance="geodesic")


def test_scene_field_goal_distance():
    s = Scenario.builtin("narrow")
    assert s.goal_distance == ("euclidean", ()) and s.cost().distance is None
    g = dataclasses.replace(s, goal_distance={"type": "geodesic", "resolution": 0.05})
    assert g.goal_distance == ("geodesic", (("clearance", 0.5), ("obstacle_weight", 100.0), ("padding", 2.0), ("resolution", 0.05)))
    assert Scenario.from_dict(g.to_dict()) == g
    assert Scenario.from_dict(dataclasses.replace(s, goal_distance="geodesic").to_dict()).to_dict()["goal_distance"] == "geodesic"
    field = g.cost().distance
    lower, upper = g.field_bounds()
    assert field.resolution == 0.05 and torch.equal(field.origin, torch.tensor(lower, dtype=field.origin.dtype))
    assert lower[0] <= min(o[0] - o[2] for o in s.obstacles) - 2.0 and upper[1] >= s.goal[1] + 2.0
    for bad, name in [("manhattan", "goal_distance.type"), ({"type": "geodesic", "grid": 1}, "goal_distance.grid"),
                      ({"type": "geodesic", "resolution": -1.0}, "goal_distance.resolution"),
                      ({"type": "geodesic", "obstacle_weight": 0.5}, "goal_distance.obstacle_weight"), (3, "goal_distance")]:
        with pytest.raises(ValueError, match=name):
            dataclasses.replace(s, goal_distance=bad)
    with pytest.raises(ValueError, match="goal_distance"):
        SceneBatch([s, g])


def test_scene_field_sees_static_obstacles_and_the_footprint():
    moving = Circle(center=(2.0, 0.0), radius=0.5, velocity=(0.0, 1.0))
    s = Scenario(start=(0.0, 0.0, 0.0), goal=(4.0, 0.0), obstacles=[moving, (2.0, 2.0, 0.5)],
                 goal_distance={"type": "geodesic", "clearance": 0.0})
    p = torch.tensor([[2.0, 0.0], [2.0, 1.3]], dtype=F64)
    torch.testing.assert_close(s.static_clearance(p), torch.tensor([1.5, 0.2], dtype=F64))  # the moving one left out
    body = dataclasses.replace(s, footprint={"type": "circle", "radius": 0.8})
    torch.testing.assert_close(body.static_clearance(p), torch.tensor([0.7, -0.6], dtype=F64))
    # straight through where the moving circle starts (round it: 4.13 m); from (0, 2.47) the segment passes
    # the static circle 0.65 m from its centre: clear for the point (the straight line), not for the body,
    # whose way is round the circle grown by its radius (closed form)
    q = torch.tensor([[0.0, 0.0], [0.0, 2.47]], dtype=torch.get_default_dtype())
    point, disc = s.cost().distance(q).tolist(), body.cost().distance(q).tolist()
    assert point[0] < 4.0 + 0.05
    assert math.hypot(4.0, 2.47) - 1e-4 <= point[1] <= SLOPE * math.hypot(4.0, 2.47)
    c = torch.tensor([2.0, 2.0], dtype=F64)
    grown = float(_around_circle(torch.tensor([[0.0, 2.47]], dtype=F64) - c, torch.tensor([4.0, 0.0], dtype=F64) - c, 1.3))
    assert grown > math.hypot(4.0, 2.47) + 0.15
    assert grown - 0.5 * RES <= disc[1] <= SLOPE * grown + 2 * RES
    batch = SceneBatch([s, dataclasses.replace(s, goal=(3.0, -1.0))])
    field = batch.cost().distance
    assert field.batch_shape == (2,)
    d = field(torch.tensor([[[4.0, 0.0]], [[3.0, -1.0]]], dtype=field.values.dtype))
    assert float(d.abs().max()) < 1e-6  # each scene's own goal


TRAP = Scenario(start=(0.0, 0.0, 0.0), goal=(5.0, 0.0), v_des=1.0, dt=0.1, goal_tolerance=0.2, max_steps=150,
                u_min=(-1.0, -2.0), u_max=(1.0, 2.0),
                obstacles=[(3.0, -1.2 + 0.4 * i, 0.3) for i in range(7)] + [(x, y, 0.3) for x in (1.8, 2.4) for y in (-1.2, 1.2)])
"""A cup of circles across the straight line, open towards the start: the straight-line cost's trap."""


def test_the_geodesic_cost_leaves_the_trap_the_straight_line_cost_holds():
    held = run_episode(build_controller("mppi", TRAP, samples=64, horizon=15, seed=0), TRAP, seed=0)
    assert not held.reached and float(held.states[-1, 0]) < 3.0  # stuck in the cup
    geodesic = dataclasses.replace(TRAP, goal_distance="geodesic")
    for name in ("mppi", "mppi-cbf"):
        for seed in range(2):
            out = run_episode(build_controller(name, geodesic, samples=64, horizon=15, seed=seed), geodesic, seed=seed)
            assert out.reached and not out.collided, (name, seed)


def test_the_scripts_goal_distance_helpers():
    from torch_mppi_cbf.experiments.grid import Scene, goal_distance_of, goal_distance_params, parse_goal_distances

    assert parse_goal_distances("euclidean, geodesic") == ["euclidean", "geodesic"]
    for bad in ("", "geodesic,manhattan"):
        with pytest.raises(ValueError, match="--goal-distance"):
            parse_goal_distances(bad)
    assert goal_distance_params("euclidean") == {} and Scene("narrow", **goal_distance_params("euclidean")).key == "narrow"
    scene = Scene("narrow", **goal_distance_params(("geodesic", (("clearance", 0.0),))))
    assert scene.scenario().goal_distance[1][0] == ("clearance", 0.0)
    assert goal_distance_of(scene.params) == "geodesic (clearance 0)" and goal_distance_of(()) == "euclidean"
