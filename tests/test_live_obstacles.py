"""Live obstacles: barriers of a fixed capacity updated in place between control steps
(:meth:`~torch_mppi_cbf.cbf.barriers.ObstacleRows.update`), against barriers and controllers built fresh on
the same obstacles; the mask at every call; the observation time; ``ctrl.barrier = other``; the errors."""

from __future__ import annotations

import os
import warnings

import pytest
import torch
from helpers import make_controller

from torch_mppi_cbf import MPPI, MPPICBF
from torch_mppi_cbf.cbf.barriers import PAD_VALUE, BarrierUnion, CircleObstacles, obstacle_version
from torch_mppi_cbf.cbf.shapes import BoxObstacles, EllipseObstacles, Walls
from torch_mppi_cbf.dynamics import Unicycle

DT = torch.float64
CAPACITY = 5


def _obstacles(kind: str, M: int, seed: int, batch=()):
    """``M`` moving obstacles of ``kind`` near the unicycle's way from the origin to (4, 4): the update's
    keyword arguments (positions at the observation time, sizes, headings, velocities)."""
    g = torch.Generator().manual_seed(seed)
    centers = 0.6 + 2.8 * torch.rand(*batch, M, 2, generator=g, dtype=DT)
    velocities = 0.5 * torch.randn(*batch, M, 2, generator=g, dtype=DT)
    sizes = 0.3 + 0.4 * torch.rand(*batch, M, 2, generator=g, dtype=DT)
    angles = torch.rand(*batch, M, generator=g, dtype=DT) * 3.0
    if kind == "circles":
        return {"centers": centers, "radii": sizes[..., 0], "velocities": velocities}
    if kind == "ellipses":
        return {"centers": centers, "axes": sizes, "angles": angles, "velocities": velocities}
    return {"centers": centers, "sizes": 2.0 * sizes, "angles": angles, "velocities": velocities}


CLASSES = {"circles": CircleObstacles, "ellipses": EllipseObstacles, "boxes": BoxObstacles}


def _fresh(kind: str, obs: dict, t_obs: float = 0.0, rows=None):
    """The barrier built on the obstacles ``obs`` observed at ``t_obs`` (positions moved back to ``t = 0``),
    rows ``rows`` only (default all)."""
    obs = {k: v if rows is None else v[rows] for k, v in obs.items()}
    obs["centers"] = obs["centers"] - obs["velocities"] * t_obs
    cls = CLASSES[kind]
    args = [obs.pop("centers"), obs.pop({"circles": "radii", "ellipses": "axes", "boxes": "sizes"}[kind])]
    if "angles" in obs:
        args.append(obs.pop("angles"))
    default = torch.get_default_dtype()
    torch.set_default_dtype(DT)  # the constructors convert to the default dtype
    try:
        return cls(*args, **obs)
    finally:
        torch.set_default_dtype(default)


def _live(kind: str, batch=()):
    return CLASSES[kind].with_capacity(CAPACITY, moving=True, batch_shape=batch).double()


@pytest.mark.parametrize("kind", sorted(CLASSES))
def test_update_equals_a_barrier_built_on_the_obstacles(kind):
    """After ``update`` (fewer rows than the capacity, per-environment masks, an observation time), every
    term equals the barrier built on the present rows with positions moved back to ``t = 0``; absent rows are
    ``PAD_VALUE`` with zero derivatives."""
    E, M, t_obs = 3, 4, 0.7
    bar = _live(kind, (E,))
    obs = _obstacles(kind, M, 1, (E,))
    mask = torch.tensor([[True, True, True, True], [True, False, True, False], [False, False, False, True]])
    bar.update(**obs, mask=mask, t=t_obs)
    g = torch.Generator().manual_seed(2)
    x = torch.randn(E, 6, 3, generator=g, dtype=DT) * 2
    t = 1.0 + torch.rand(E, 1, generator=g, dtype=DT)
    dyn = Unicycle().double()
    h, drift, lgh = bar.lie_derivatives(x, dyn, t)
    dh = bar.jacobian(x, t)[1]
    ht = bar.partial_t(x, t)
    for e in range(E):
        rows = mask[e].nonzero().flatten()
        own = _fresh(kind, {k: v[e] for k, v in obs.items()}, t_obs, rows)
        for a, b in zip((h[e][:, rows], drift[e][:, rows], lgh[e][:, rows]), own.lie_derivatives(x[e], dyn, t[e])):
            torch.testing.assert_close(a, b.expand(a.shape))
        torch.testing.assert_close(dh[e][:, rows], own.jacobian(x[e], t[e])[1])
        torch.testing.assert_close(ht[e][:, rows], own.partial_t(x[e], t[e]))
        absent = torch.ones(CAPACITY, dtype=torch.bool)
        absent[rows] = False
        assert bool((h[e][:, absent] == PAD_VALUE).all())
        for z in (drift[e][:, absent], lgh[e][:, absent], dh[e][:, absent], ht[e][:, absent]):
            assert bool((z == 0).all())


def test_update_writes_in_place_without_host_synchronisation(forbid_sync):
    """The buffers keep their identity (holders see the values), and ``update`` of tensors on the barrier's
    device does no data-dependent host synchronisation."""
    bar = _live("ellipses")
    before = {name: buf.data_ptr() for name, buf in bar.named_buffers()}
    obs = _obstacles("ellipses", 3, 4)
    with forbid_sync():
        bar.update(**obs, mask=torch.tensor([True, False, True]), t=torch.tensor(2.0, dtype=DT))
    assert {name: buf.data_ptr() for name, buf in bar.named_buffers()} == before
    torch.testing.assert_close(bar.centers[:3], obs["centers"])
    torch.testing.assert_close(bar.half_extents[:3], obs["axes"])
    assert bar.mask.tolist() == [True, False, True, False, False] and float(bar.t_obs) == 2.0


def test_one_naming_of_the_stored_fields_and_the_aliases():
    """``centers``, ``velocities``, ``mask``, ``t_obs`` on every shape, ``half_extents`` on the rotated ones;
    the old names read the same tensors and cannot be assigned."""
    walls = Walls([[0.0, 1.0]], [[0.0, -1.0]], velocities=[[0.0, 0.0]])
    box = BoxObstacles([[1.0, 2.0]], [[2.0, 1.0]])
    ell = EllipseObstacles([[1.0, 2.0]], [[2.0, 1.0]])
    circ = CircleObstacles([[1.0, 2.0]], [0.5])
    for b in (walls, box, ell, circ):
        names = dict(b.named_buffers())
        assert {"centers", "mask", "t_obs"} <= set(names) and "anchors" not in names
    assert walls.points is walls.centers and box.anchors is box.centers
    assert box.extents is box.half_extents and torch.equal(box.sizes, 2 * box.half_extents)
    assert ell.axes is ell.half_extents
    with pytest.raises(AttributeError):
        box.anchors = torch.zeros(1, 2)


@pytest.mark.parametrize("kind", sorted(CLASSES))
@pytest.mark.parametrize("cls", [MPPI, MPPICBF], ids=["mppi", "mppi_cbf"])
def test_updates_between_calls_give_the_actions_of_fresh_controllers(cls, kind):
    """A controller whose obstacles change at every call (positions, velocities, shapes, count and mask,
    observed at the call's time) returns the actions of a controller built on that call's obstacles alone,
    with the same nominal sequence and random draws."""
    kw = {"collision_penalty": 1e4} if cls is MPPICBF else {}
    gen = torch.Generator().manual_seed(5)
    live = make_controller(cls, K=48, T=8, barrier=_live(kind), double=True, num_envs=2, generator=gen, **kw)
    x = torch.tensor([[0.0, 0.0, 0.8], [0.3, -0.2, 0.6]], dtype=DT)
    steps = [(4, None), (4, torch.tensor([True, False, True, True])), (2, None), (5, torch.tensor([False, True, True, False, True]))]
    for i, (M, mask) in enumerate(steps):
        t = 0.05 * i
        obs = _obstacles(kind, M, 10 + i)
        live.barrier.update(**obs, mask=mask, t=t)
        rows = torch.arange(M) if mask is None else mask.nonzero().flatten()
        fresh = make_controller(cls, K=48, T=8, barrier=_fresh(kind, obs, t, rows), double=True, num_envs=2,
                                generator=torch.Generator().set_state(gen.get_state()), **kw)
        fresh.nominal.copy_(live.nominal)
        u_fresh = fresh(x, t)
        u_live = live(x, t)
        torch.testing.assert_close(u_live, u_fresh, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(live.last.costs, fresh.last.costs, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(live.last.safe_fraction, fresh.last.safe_fraction)
        x = live.dynamics.step(x, u_live)


@pytest.mark.parametrize("cls", [MPPI, MPPICBF], ids=["mppi", "mppi_cbf"])
def test_the_observation_time_convention(cls):
    """Obstacles observed at ``t_obs`` with ``ctrl(x, t_obs)``: the actions of a controller whose obstacles
    were given at 0 at the positions extrapolated back, called at the same time, and of one given the observed
    positions at 0 and called at 0."""
    # one obstacle moving across the robot's way (at t_obs), one aside
    obs = {"centers": torch.tensor([[0.25, 0.3], [3.0, -2.0]], dtype=DT), "radii": torch.tensor([0.3, 0.3], dtype=DT),
           "velocities": torch.tensor([[1.0, 0.0], [0.0, 0.5]], dtype=DT)}
    t_obs = 1.5
    x = torch.tensor([[0.0, 0.0, 0.8], [0.3, -0.2, 0.6]], dtype=DT)

    def run(barrier, t):
        ctrl = make_controller(cls, K=48, T=8, barrier=barrier, double=True, num_envs=2, seed=3)
        return ctrl(x, t), ctrl.last.costs

    live = _live("circles")
    live.update(**obs, t=t_obs)
    u, S = run(live, t_obs)
    for barrier, t in ((_fresh("circles", obs, t_obs), t_obs), (_fresh("circles", obs, 0.0), 0.0)):
        u_ref, S_ref = run(barrier, t)
        torch.testing.assert_close(u, u_ref, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(S, S_ref, rtol=1e-6, atol=1e-6)
    # a stale observation time (0) places the obstacle elsewhere: the convention is not vacuous here
    stale = _live("circles")
    stale.update(**obs, t=0.0)
    assert not torch.allclose(run(stale, t_obs)[1], S, atol=1.0)


def test_mask_changes_take_effect_at_any_call_and_in_the_diagnostics():
    """An obstacle on the robot's way: the penalty and the safety count see it while present, not once
    masked (mask given at a later call, the first call's rows all present), and again when unmasked."""
    on_way = {"centers": torch.tensor([[0.4, 0.4], [3.0, -3.0]], dtype=DT), "radii": torch.tensor([0.3, 0.3], dtype=DT)}
    bar = CircleObstacles(**on_way).double()  # built with every row present
    ctrl = make_controller(MPPI, K=64, T=10, barrier=bar, double=True, seed=0)
    x = torch.tensor([0.0, 0.0, 0.785], dtype=DT)
    fractions = []
    for mask in (None, torch.tensor([False, True]), torch.tensor([True, True])):
        bar.update(**on_way, mask=mask)
        ctrl.reset(seed=0)
        ctrl(x, 0.0)
        fractions.append(float(ctrl.last.safe_fraction))
    assert fractions[0] < 1.0 and fractions[1] == 1.0 and fractions[2] == fractions[0]


def test_diagnostics_refuse_a_barrier_updated_after_the_step():
    bar = _live("circles")
    ctrl = make_controller(MPPI, K=16, T=4, barrier=bar, double=True, seed=0)
    bar.update(**_obstacles("circles", 2, 0))
    ctrl(torch.zeros(3, dtype=DT), 0.0)
    ctrl.last.safe_fraction  # noqa: B018 (read before the update: fine)
    bar.update(**_obstacles("circles", 2, 1))
    with pytest.raises(RuntimeError, match="safe_fraction: the barrier's obstacles were updated"):
        ctrl.last.safe_fraction  # noqa: B018
    # a part of a union counts as an update of the union
    union = BarrierUnion([_live("circles"), _live("boxes")])
    v = obstacle_version(union)
    union.parts[1].update(**_obstacles("boxes", 1, 0))
    assert obstacle_version(union) == v + 1


def test_absent_rows_do_not_warn_as_void_rows():
    """Rows absent at every predicted state have ``L_g h = 0`` by design: no void-row warning."""
    bar = CircleObstacles.with_capacity(4).double()
    bar.update(torch.tensor([[2.2, 2.0]], dtype=DT), torch.tensor([0.5], dtype=DT))
    ctrl = make_controller(MPPICBF, K=16, T=4, barrier=bar, double=True, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for _ in range(3):
            ctrl(torch.zeros(3, dtype=DT))


@pytest.mark.parametrize("cls", [MPPI, MPPICBF], ids=["mppi", "mppi_cbf"])
def test_assigning_a_barrier_replaces_it_in_the_penalty_or_is_refused(cls):
    """``ctrl.barrier = other`` with the same rows: the rows, the penalty and the diagnostics use ``other``
    (the actions of a controller built on it); other rows or batch: a ``ValueError``."""
    first, second = _fresh("circles", _obstacles("circles", 3, 1)), _fresh("circles", _obstacles("circles", 3, 2))
    kw = {"collision_penalty": 1e4}
    x = torch.tensor([0.0, 0.0, 0.8], dtype=DT)
    ctrl = make_controller(cls, K=48, T=8, barrier=first, double=True, seed=4, **kw)
    ctrl.barrier = second
    assert ctrl.barrier is second and ctrl.penalty.barrier is second
    ref = make_controller(cls, K=48, T=8, barrier=second, double=True, seed=4, **kw)
    torch.testing.assert_close(ctrl(x, 0.0), ref(x, 0.0), rtol=1e-9, atol=1e-9)
    assert ctrl.last.barrier is second
    with pytest.raises(ValueError, match=r"barrier: expected J = 3 rows and batch_shape \(\)"):
        ctrl.barrier = _fresh("circles", _obstacles("circles", 2, 1))
    with pytest.raises(ValueError, match="barrier: expected a Barrier"):
        ctrl.barrier = "circles"
    assert ctrl.barrier is second and ctrl.penalty.barrier is second


def test_update_errors_name_the_argument():
    circ = CircleObstacles.with_capacity(3, batch_shape=(2,))
    ok = torch.zeros(2, 2, 2)
    cases = [
        (dict(centers=torch.zeros(2, 4, 2)), r"centers: 4 obstacles exceed the capacity N = 3"),
        (dict(centers=torch.zeros(2, 2)), r"centers: expected shape \(2, M, 2\) with M <= 3"),
        (dict(centers=torch.zeros(3, 2, 2)), r"centers: expected shape \(2, M, 2\)"),
        (dict(centers=ok, radii=torch.ones(2, 3)), r"radii: expected shape \(2, 2\)"),
        (dict(centers=ok, velocities=torch.zeros(2, 2, 2)), "velocities: this barrier was built static"),
        (dict(centers=ok, mask=torch.ones(2, 2)), "mask: expected a bool tensor of shape"),
        (dict(centers=ok, mask=torch.ones(2, 3, dtype=torch.bool)), "mask: expected a bool tensor of shape"),
        (dict(centers=ok, t=torch.zeros(3)), r"t: expected a number or a tensor of shape \(\) or \(2,\)"),
        (dict(centers="here"), "centers: expected a tensor of numbers"),
        (dict(centers=ok, radii=-torch.ones(2, 2), check_values=True), "radii: expected all > 0"),
        (dict(centers=ok * float("nan"), check_values=True), "centers: expected finite values"),
    ]
    for kwargs, match in cases:
        with pytest.raises(ValueError, match=match):
            circ.update(**kwargs)
    # nothing of a refused update was written
    assert not bool(circ.mask.any()) and bool((circ.centers == 0).all())
    # a negative radius of an absent row is accepted (its value is never used)
    circ.update(ok, -torch.ones(2, 2), mask=torch.zeros(2, 2, dtype=torch.bool), check_values=True)
    box = BoxObstacles.with_capacity(2, moving=True)
    with pytest.raises(ValueError, match=r"sizes: expected shape \(1, 2\)"):
        box.update(torch.zeros(1, 2), sizes=torch.ones(2))
    with pytest.raises(ValueError, match=r"angles: expected shape \(1,\)"):
        box.update(torch.zeros(1, 2), angles=torch.ones(1, 2))
    with pytest.raises(ValueError, match=r"velocities: expected shape \(1, 2\)"):
        box.update(torch.zeros(1, 2), velocities=torch.ones(2, 2))
    with pytest.raises(ValueError, match="normals: expected non-zero vectors"):
        Walls.with_capacity(2).update([[0.0, 0.0]], [[0.0, 0.0]], check_values=True)
    for bad, match in ((0, "capacity: expected a positive int"), (2.0, "capacity"), (True, "capacity")):
        with pytest.raises(ValueError, match=match):
            EllipseObstacles.with_capacity(bad)
    with pytest.raises(ValueError, match="batch_shape: expected a tuple of positive ints"):
        EllipseObstacles.with_capacity(2, batch_shape=(0,))


def test_walls_update_normalises_the_normals():
    walls = Walls.with_capacity(2)
    walls.update([[0.0, 1.0], [0.0, -1.0]], [[0.0, -2.0], [0.0, 3.0]])
    torch.testing.assert_close(walls(torch.tensor([3.0, 0.25, 0.0])), torch.tensor([0.75, 1.25]))


@pytest.mark.skipif(os.environ.get("TORCH_MPPI_CBF_COMPILE") != "1", reason="compiling takes minutes: TORCH_MPPI_CBF_COMPILE=1")
def test_compiled_mppi_sees_the_updates():
    """``compile=True``: the compiled horizon step reads the updated buffers (positions, velocities, mask,
    observation time): the eager controller's actions and costs at every call."""
    gen_a, gen_b = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    a = make_controller(MPPI, K=32, T=6, barrier=_live("circles"), double=True, num_envs=2, generator=gen_a, compile=True)
    b = make_controller(MPPI, K=32, T=6, barrier=_live("circles"), double=True, num_envs=2, generator=gen_b)
    x = torch.tensor([[0.0, 0.0, 0.8], [0.3, -0.2, 0.6]], dtype=DT)
    for i, mask in enumerate((None, torch.tensor([True, False, True]), None)):
        obs = _obstacles("circles", 3, 20 + i)
        for c in (a, b):
            c.barrier.update(**obs, mask=mask, t=0.05 * i)
        torch.testing.assert_close(a(x, 0.05 * i), b(x, 0.05 * i))
        torch.testing.assert_close(a.last.costs, b.last.costs)
