"""Footprints and body barriers (torch_mppi_cbf.cbf.footprint) against brute-force geometry (dense samples of the
body and exact obstacle distances), closed forms, finite differences; every obstacle kind, moving obstacles, live
updates, environment dimensions, the mask, validation, and the controllers with the body rows."""

from __future__ import annotations

import math

import pytest
import torch

from helpers import AutogradOnly, finite_difference_jacobian as _fd, one_torch_thread

from torch_mppi_cbf import (
    MPPI,
    MPPICBF,
    BodyBarrier,
    BoxObstacles,
    DoubleIntegrator2D,
    DynamicUnicycle,
    EllipseObstacles,
    FilteredMPPI,
    Footprint,
    GoalCost,
    KinematicBicycle,
    ShieldedMPPI,
    Unicycle,
    Walls,
)
from torch_mppi_cbf.cbf.barriers import PAD_VALUE, Barrier, CircleObstacles, obstacle_version
from torch_mppi_cbf.cbf.conditions import cbf_rows, hocbf_rows
from torch_mppi_cbf.cbf.footprint import ellipse_distance
from torch_mppi_cbf.cbf.shapes import box_signed_distance, ellipse_signed_distance, union

DT = torch.float64


def _circles(moving=False):
    return CircleObstacles([[1.5, 0.5], [-1.0, 1.0], [0.5, -1.5]], [0.5, 0.8, 0.3],
                           velocities=[[0.4, 0.0], [0.0, -0.3], [0.2, 0.2]] if moving else None)


def _walls(moving=False):
    return Walls([[0.0, 2.0], [-2.5, 0.0]], [[0.0, -1.0], [1.0, 0.3]], velocities=[[0.0, -0.2], [0.1, 0.0]] if moving else None)


def _boxes(moving=False):
    return BoxObstacles([[1.5, 0.0], [-1.0, -1.5]], [[1.0, 0.6], [0.4, 1.4]], [0.3, -1.1],
                        velocities=[[0.3, 0.1], [0.0, 0.5]] if moving else None)


def _ellipses(moving=False):
    return EllipseObstacles([[1.0, 0.5], [-1.5, -1.0]], [[1.5, 0.3], [0.5, 0.9]], [0.5, -0.4],
                            velocities=[[-0.2, 0.3], [0.4, 0.0]] if moving else None)


KINDS = {"circles": _circles, "walls": _walls, "boxes": _boxes, "ellipses": _ellipses}


def _true_sd(kind: str, obs, pts: torch.Tensor, t: float = 0.0) -> torch.Tensor:
    """Exact signed distance of points ``(..., 2)`` to each obstacle ``(..., J)``, written from the obstacles' fields
    (independent of the barrier code): circles ``||p - o|| - r``, walls ``n^T (p - q)``, boxes and ellipses in their
    frames (:func:`box_signed_distance`, the grid-and-Newton :func:`ellipse_signed_distance`)."""
    c = obs.centers if obs.velocities is None else obs.centers + obs.velocities * (t - obs.t_obs)
    d = pts[..., None, :] - c
    if kind == "circles":
        return torch.linalg.vector_norm(d, dim=-1) - obs.radii
    if kind == "walls":
        return (d * obs.normals).sum(-1)
    th = obs.angles
    R = torch.stack((th.cos(), -th.sin(), th.sin(), th.cos()), -1).unflatten(-1, (2, 2))
    local = torch.einsum("...ji,...j->...i", R, d)  # R^T d
    if kind == "boxes":
        return box_signed_distance(local, obs.half_extents)
    return ellipse_signed_distance(local, obs.half_extents)


def _rectangle_points(L, W, n=41):
    """A dense grid of the ``L x W`` rectangle, boundary included: ``(n*n, 2)`` in the body frame."""
    xs, ys = torch.linspace(-L / 2, L / 2, n, dtype=DT), torch.linspace(-W / 2, W / 2, n, dtype=DT)
    return torch.stack(torch.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)


def _body_points(x: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
    """Body-frame points ``(P, 2)`` placed at states ``(S, 3)``: ``(S, P, 2)``."""
    c, s = x[:, 2:3].cos(), x[:, 2:3].sin()
    return torch.stack((x[:, None, 0] + c * local[:, 0] - s * local[:, 1], x[:, None, 1] + s * local[:, 0] + c * local[:, 1]), -1)


def _states(n=300, seed=0, span=3.0):
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, 3, generator=g, dtype=DT) * 2 - 1) * torch.tensor([span, span, math.pi], dtype=DT)
    return x



# ---------------------------------------------------------------- the footprint and its cover


@pytest.mark.parametrize("L, W, n", [(1.0, 0.4, None), (1.0, 0.4, 1), (1.0, 0.4, 5), (0.3, 0.9, None), (2.0, 2.0, 2)])
def test_rectangle_cover_contains_the_rectangle_and_its_excess_is_as_stated(L, W, n):
    fp = Footprint.rectangle(L, W, n_discs=n)
    pts = _rectangle_points(L, W)
    slack = torch.linalg.vector_norm(pts[:, None] - fp.offsets.to(DT), dim=-1) - fp.radii.to(DT)  # (P, D)
    assert bool((slack.amin(-1) <= 1e-6).all())  # every point of the rectangle lies in a disc
    D = fp.num_discs
    assert D == (n if n is not None else math.ceil(L / W))
    r = math.hypot(L / (2 * D), W / 2)
    torch.testing.assert_close(fp.radii.to(DT), torch.full((D,), r, dtype=DT), rtol=1e-6, atol=1e-7)
    # the farthest point of the cover from the rectangle: r - min(L / 2D, W / 2), attained
    ang = torch.linspace(0, 2 * math.pi, 4001, dtype=DT)
    circle = fp.offsets.to(DT)[:, None] + r * torch.stack((ang.cos(), ang.sin()), -1)  # (D, A, 2)
    out = box_signed_distance(circle.reshape(-1, 2), torch.tensor([L / 2, W / 2], dtype=DT))
    assert abs(float(out.max()) - (r - min(L / (2 * D), W / 2))) < 1e-5
    assert fp.rectangle_shape == (L, W, 0.0, 0.0)


def test_circumscribed_single_disc_and_bounding_radius():
    fp = Footprint.rectangle(1.0, 0.4, n_discs=1)
    assert abs(float(fp.radii[0]) - math.hypot(0.5, 0.2)) < 1e-6
    assert abs(fp.bounding_radius - math.hypot(0.5, 0.2)) < 1e-6
    three = Footprint.rectangle(1.0, 0.4, center=(0.3, 0.0))
    assert abs(three.bounding_radius - (0.3 + 1 / 3 + math.hypot(1 / 6, 0.2))) < 1e-6
    assert Footprint.circle(0.3).rotation_free and not three.rotation_free


# ---------------------------------------------------------------- values: closed forms and brute force


def test_disc_footprint_against_circles_is_the_closed_form():
    obs = _circles().double()
    offsets = torch.tensor([[0.4, 0.1], [-0.3, -0.2], [0.0, 0.0]], dtype=DT)
    radii = torch.tensor([0.2, 0.15, 0.1], dtype=DT)
    fp = Footprint.discs(offsets, radii)
    body = BodyBarrier(obs, fp).double()
    offsets, radii = fp.offsets.double(), fp.radii.double()  # as stored (the default dtype)
    x = _states(50)
    h = body(x)
    for s in range(0, 50, 7):
        px, py, th = x[s].tolist()
        for j in range(3):
            for d in range(3):
                ox, oy = offsets[d].tolist()
                q = (px + math.cos(th) * ox - math.sin(th) * oy, py + math.sin(th) * ox + math.cos(th) * oy)
                cx, cy = obs.centers[j].tolist()
                want = (q[0] - cx) ** 2 + (q[1] - cy) ** 2 - (float(obs.radii[j]) + float(radii[d])) ** 2
                assert abs(float(h[s, j * 3 + d]) - want) < 1e-12


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_rectangle_rows_are_conservative_against_brute_force(kind):
    """Wherever the true 1.0 x 0.4 rectangle meets an obstacle (dense samples of the body, the exact obstacle
    distance), the obstacle's rows are <= 0; and they are not vacuous (some clear states have all rows > 0)."""
    obs = KINDS[kind]().double()
    body = BodyBarrier(obs, Footprint.rectangle(1.0, 0.4)).double()
    x = _states(250 if kind == "ellipses" else 600, seed=1)
    h = body(x).unflatten(-1, (obs.num_constraints, body.num_discs)).amin(-1)  # (S, J)
    sd = _true_sd(kind, obs, _body_points(x, _rectangle_points(1.0, 0.4, 17))).amin(-2)  # (S, J) min over the body
    hit = sd <= 0
    assert bool(hit.any()) and bool((~hit).any())
    assert bool((h[hit] <= 0).all())
    assert bool((h[sd > 0.2] > 0).any())


@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving"])
@pytest.mark.parametrize("kind", sorted(KINDS))
def test_disc_rows_are_exact_minkowski_against_brute_force(kind, moving):
    """One disc of radius r at an offset: its row is <= 0 exactly when the disc meets the obstacle (dense samples of
    the disc), and for the distance shapes it equals the brute-force distance of the disc to the obstacle."""
    obs = KINDS[kind](moving).double()
    r = 0.35
    fp = Footprint.discs([[0.25, -0.1]], [r])
    body = BodyBarrier(obs, fp).double()
    x, t = _states(60 if kind == "ellipses" else 400, seed=2), 0.7
    h = body(x, t)
    ang = torch.linspace(0, 2 * math.pi, 721, dtype=DT)[:-1]  # the rim, 0.5 degree apart, and a coarse interior
    rim = r * torch.stack((ang.cos(), ang.sin()), -1)
    inner = torch.cat([rho * rim[::12] for rho in (0.0, 0.3, 0.6, 0.85)])
    disc = torch.cat((rim, inner)) + torch.tensor([0.25, -0.1], dtype=DT)
    sd = _true_sd(kind, obs, _body_points(x, disc), t).amin(-2)  # (S, J)
    clear = sd > 1e-3
    meets = sd < -1e-3
    assert bool(clear.any()) and bool(meets.any())
    assert bool((h[meets] <= 0).all()) and bool((h[clear] > 0).all())
    if kind != "circles":
        # the distance of the disc to the obstacle (outside): sd(q) - r, sampled to within r (1 - cos(0.25 deg)) < 1e-5
        torch.testing.assert_close(h[clear], sd[clear], rtol=0, atol=1e-4)


def test_ellipse_distance_matches_the_grid_reference_and_finite_differences():
    g = torch.Generator().manual_seed(3)
    pts = (torch.rand(1000, 2, generator=g, dtype=DT) * 2 - 1) * 5
    pts[:10, 1] = 0.0  # on the axes, inside and outside
    pts[10:20, 0] = 0.0
    for axes in ([3.0, 0.5], [0.5, 3.0], [1.0, 1.0], [2.0, 1.9]):
        ab = torch.tensor(axes, dtype=DT)
        sd, grad = ellipse_distance(pts, ab)
        torch.testing.assert_close(sd, ellipse_signed_distance(pts, ab, iters=20), rtol=0, atol=1e-9)
        away = (pts.abs() > 1e-3).all(-1) & (sd.abs() > 1e-3)
        fd = _fd(lambda p: ellipse_distance(p, ab)[0].unsqueeze(-1), pts).squeeze(-2)
        # medial axis (inside, on the major axis) is a crease; elsewhere the gradient is the FD one
        smooth = away & ((sd > 0) | (fd - grad).abs().amax(-1).lt(1e-3))
        assert float(smooth.double().mean()) > 0.9
        torch.testing.assert_close(grad[smooth], fd[smooth], rtol=0, atol=1e-5)
        torch.testing.assert_close(torch.linalg.vector_norm(grad, dim=-1), torch.ones(1000, dtype=DT))
        out = sd > 1e-3
        torch.testing.assert_close(grad[out], fd[out], rtol=0, atol=1e-5)  # outside: smooth everywhere


def test_inflating_ellipse_axes_is_not_conservative_but_the_body_rows_are():
    """The docstring's example: a disc of radius 1 at (3.842, 1.372) meets the ellipse (4, 1), the ellipse of
    semi-axes (5, 2) calls it clear, the body row does not."""
    p = torch.tensor([[3.8415933, 1.3717798]], dtype=DT)
    ell = EllipseObstacles([[0.0, 0.0]], [[4.0, 1.0]]).double()
    assert abs(float(ellipse_signed_distance(p, torch.tensor([4.0, 1.0], dtype=DT))) - 0.95) < 1e-6
    grown = EllipseObstacles([[0.0, 0.0]], [[5.0, 2.0]]).double()
    assert float(grown(p)) > 0
    body = BodyBarrier(ell, Footprint.circle(1.0), heading_index=None).double()
    torch.testing.assert_close(body(p), torch.tensor([[-0.05]], dtype=DT), rtol=0, atol=1e-6)


# ---------------------------------------------------------------- derivatives


@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving"])
@pytest.mark.parametrize("kind", sorted(KINDS))
def test_jacobian_partial_t_and_lie_derivatives_against_finite_differences(kind, moving):
    obs = KINDS[kind](moving).double()
    body = BodyBarrier(obs, Footprint.rectangle(1.0, 0.4, center=(0.2, 0.05)), heading_index=2).double()
    x = torch.cat((_states(200, seed=4), torch.rand(200, 1, dtype=DT)), -1)  # DynamicUnicycle states
    t = torch.rand(200, dtype=DT)
    h, dh = body.jacobian(x, t)
    fd = _fd(lambda y: body(y, t), x)
    # boxes: skip states whose nearest box feature switches within the FD step (corners, medial axis)
    ok = ((fd - dh).abs().amax(-1) < 1e-4) if kind == "boxes" else torch.ones_like(h, dtype=torch.bool)
    assert float(ok.double().mean()) > 0.97
    torch.testing.assert_close(dh[ok], fd[ok], rtol=0, atol=1e-5)
    assert float(dh[..., 2].abs().max()) > 0.1  # the heading enters
    torch.testing.assert_close(dh[..., 3], torch.zeros_like(h))
    eps = 1e-6
    ht_fd = (body(x, t + eps) - body(x, t - eps)) / (2 * eps)
    ht = body.partial_t(x, t)
    torch.testing.assert_close(ht[ok], ht_fd[ok], rtol=0, atol=1e-5)
    assert (float(ht.abs().max()) > 0.01) == moving
    dyn = DynamicUnicycle().double()
    h2, lf, lg = body.lie_derivatives(x, dyn, t)
    torch.testing.assert_close(h2, h)
    torch.testing.assert_close(lf, (dh @ dyn.f(x).unsqueeze(-1)).squeeze(-1) + ht)
    torch.testing.assert_close(lg, dh @ dyn.G(x))


def test_analytic_jacobian_matches_autograd_on_a_union_and_reduce_min():
    obs = union([_circles(True), _walls(), _boxes(), _ellipses(True)]).double()
    fp = Footprint.rectangle(1.0, 0.4)
    body = BodyBarrier(obs, fp).double()
    x, t = _states(100, seed=5), torch.rand(100, dtype=DT)
    h, dh = body.jacobian(x, t)
    ha, dha = Barrier.jacobian(body, x, t)
    torch.testing.assert_close(h, ha)
    torch.testing.assert_close(dh, dha, rtol=1e-9, atol=1e-9)
    assert body.num_constraints == obs.num_constraints * 3
    low = BodyBarrier(obs, fp, reduce="min").double()
    hm, dhm = low.jacobian(x, t)
    rows = h.unflatten(-1, (obs.num_constraints, 3))
    torch.testing.assert_close(hm, rows.amin(-1))
    idx = rows.argmin(-1)
    want = dh.unflatten(-2, (obs.num_constraints, 3)).gather(-2, idx[..., None, None].expand(-1, -1, 1, 3)).squeeze(-2)
    torch.testing.assert_close(dhm, want)
    torch.testing.assert_close(low.partial_t(x, t), body.partial_t(x, t).unflatten(-1, (obs.num_constraints, 3)).gather(-1, idx[..., None]).squeeze(-1))


# ---------------------------------------------------------------- live obstacles, batches, mask


def test_moving_obstacles_and_live_update_reach_the_body_rows():
    fp = Footprint.discs([[0.3, 0.0], [-0.3, 0.0]], [0.2, 0.2])
    live = CircleObstacles.with_capacity(3, moving=True).double()
    body = BodyBarrier(live, fp).double()
    x = _states(20, seed=6)
    v0 = obstacle_version(body)
    live.update([[1.0, 0.0], [0.0, 2.0]], [0.5, 0.4], velocities=[[1.0, 0.0], [0.0, -1.0]], t=1.0)
    assert obstacle_version(body) == v0 + 1
    h = body(x, 2.0)
    ref = BodyBarrier(CircleObstacles([[2.0, 0.0], [0.0, 1.0]], [0.5, 0.4]), fp).double()(x)
    torch.testing.assert_close(h[:, :4], ref)
    assert bool((h[:, 4:] == PAD_VALUE).all())  # the absent third obstacle, both discs
    _, dh = body.jacobian(x, 2.0)
    assert bool((dh[:, 4:] == 0).all())
    assert bool((body.partial_t(x, 2.0)[:, 4:] == 0).all())


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_environment_dimensions_and_mask(kind):
    a, b = KINDS[kind]().double(), KINDS[kind](True).double()
    # a batch of two scenes: the static obstacles, and the moving ones with the second row absent
    cls = type(a)
    fields = {"circles": ("radii",), "walls": ("normals",), "boxes": ("sizes", "angles"), "ellipses": ("axes", "angles")}[kind]
    vals = [torch.stack((getattr(a, f), getattr(b, f))) for f in fields]
    mask = torch.ones(2, a.num_constraints, dtype=torch.bool)
    mask[1, 1] = False
    batched = cls(torch.stack((a.centers, b.centers)), *vals, velocities=torch.stack((torch.zeros_like(b.velocities), b.velocities)),
                  mask=mask).double()
    fp = Footprint.rectangle(1.0, 0.4)
    body = BodyBarrier(batched, fp).double()
    assert body.batch_shape == (2,)
    x = torch.stack((_states(30, seed=7), _states(30, seed=8)))  # (E, S, 3)
    h, dh = body.jacobian(x, 0.5)
    ha, dha = BodyBarrier(a, fp).double().jacobian(x[0], 0.5)
    hb, dhb = BodyBarrier(b, fp).double().jacobian(x[1], 0.5)
    torch.testing.assert_close(h[0], ha)
    torch.testing.assert_close(dh[0], dha)
    D = fp.num_discs
    keep = torch.ones(a.num_constraints * D, dtype=torch.bool)
    keep[D:2 * D] = False
    torch.testing.assert_close(h[1][:, keep], hb[:, keep])
    torch.testing.assert_close(dh[1][:, keep], dhb[:, keep])
    assert bool((h[1][:, ~keep] == PAD_VALUE).all()) and bool((dh[1][:, ~keep] == 0).all())


def test_dtype_conversion_and_float32():
    body = BodyBarrier(_circles(), Footprint.rectangle(1.0, 0.4))
    assert body.offsets.dtype == torch.float32
    x = _states(5).float()
    assert body(x).dtype == torch.float32
    body.double()
    assert body.offsets.dtype == DT and body.obstacles.centers.dtype == DT and body(x.double()).dtype == DT


# ---------------------------------------------------------------- models without heading, validation


def test_models_without_heading():
    circle = Footprint.circle(0.3)
    body = BodyBarrier.for_model(_circles(), circle, DoubleIntegrator2D())
    assert body.heading_index is None and body.position_only
    x = torch.tensor([[0.0, 0.0, 5.0, -3.0]])
    torch.testing.assert_close(body(x), CircleObstacles(_circles().centers, _circles().radii + 0.3)(x))
    with pytest.raises(ValueError, match="footprint: DoubleIntegrator2D has no heading"):
        BodyBarrier.for_model(_circles(), Footprint.rectangle(1.0, 0.4), DoubleIntegrator2D())
    fixed = BodyBarrier(_circles(), Footprint.rectangle(1.0, 0.4), heading_index=None)  # unrotated, by choice
    h = fixed(torch.tensor([[0.0, 0.0, 0.0, 0.0]]))
    torch.testing.assert_close(h, fixed(torch.tensor([[0.0, 0.0, 2.0, 1.0]])))
    assert BodyBarrier.for_model(_circles(), Footprint.rectangle(1.0, 0.4), KinematicBicycle()).heading_index == 2
    assert not BodyBarrier(_circles(), Footprint.rectangle(1.0, 0.4)).position_only


@pytest.mark.parametrize("build, match", [
    (lambda: Footprint.discs([[0.0, 0.0]], [0.0]), "radii: expected all > 0"),
    (lambda: Footprint.discs([[0.0, 0.0]], [-1.0]), "radii: expected all > 0"),
    (lambda: Footprint.discs([[0.0, 0.0, 0.0]], [1.0]), "offsets: expected shape"),
    (lambda: Footprint.discs([[0.0, 0.0], [1.0, 0.0]], [1.0, 1.0, 1.0]), "radii: expected shape"),
    (lambda: Footprint.discs([[float("nan"), 0.0]], [1.0]), "offsets: expected finite"),
    (lambda: Footprint.discs([[0.0, 0.0]], [float("nan")]), "radii: expected finite"),
    (lambda: Footprint.discs("ab", [1.0]), "offsets: expected a tensor"),
    (lambda: Footprint.rectangle(0.0, 0.4), "length: expected a finite number > 0"),
    (lambda: Footprint.rectangle(1.0, float("nan")), "width: expected a finite number > 0"),
    (lambda: Footprint.rectangle(1.0, 0.4, n_discs=0), "n_discs: expected a positive int"),
    (lambda: Footprint.rectangle(1.0, 0.4, center=(0.0,)), "center: expected two finite numbers"),
    (lambda: Footprint.circle(-0.1), "radius: expected a finite number > 0"),
    (lambda: BodyBarrier(_circles(), "disc"), "footprint: expected a Footprint"),
    (lambda: BodyBarrier(object(), Footprint.circle(0.1)), "obstacles: expected a Barrier"),
    (lambda: BodyBarrier(union([_circles(), BodyBarrier(_walls(), Footprint.circle(0.1))]), Footprint.circle(0.1)),
     r"obstacles.parts\[1\]: expected CircleObstacles"),
    (lambda: BodyBarrier(_circles(), Footprint.rectangle(1.0, 0.4), heading_index=1), "heading_index: expected None or an int >= 2"),
    (lambda: BodyBarrier(_circles(), Footprint.rectangle(1.0, 0.4), reduce="max"), "reduce: must be one of"),
    (lambda: BodyBarrier.for_model(_circles(), Footprint.circle(0.1), object()), "dynamics: object is not one of"),
    (lambda: BodyBarrier(_circles(), Footprint.rectangle(1.0, 0.4), heading_index=3)(torch.zeros(3)), "x: states of size 3"),
])
def test_bad_input_names_the_argument(build, match):
    with pytest.raises(ValueError, match=match):
        build()


# ---------------------------------------------------------------- the controllers with body rows


def _rect_overlaps(xs: torch.Tensor, obs: CircleObstacles, L=1.0, W=0.4) -> torch.Tensor:
    """Whether the true rectangle at each state meets a circle (dense body samples): ``(S,)``."""
    sd = _true_sd("circles", obs, _body_points(xs, _rectangle_points(L, W, 21)))
    return (sd.amin(-2) <= 0).any(-1)


@pytest.mark.parametrize("condition", ["continuous", "discrete"])
def test_controller_rows_use_the_body_rows(condition):
    obs = CircleObstacles([[2.0, 0.3]], [0.4])
    body = BodyBarrier(obs, Footprint.rectangle(1.0, 0.4)).double()
    ctrl = MPPICBF(Unicycle(), GoalCost([4.0, 0.0]), body, num_samples=16, horizon=5, condition=condition).double()
    x = torch.tensor([[0.5, 0.0, 0.3]], dtype=DT)
    u = torch.tensor([[1.0, 0.2]], dtype=DT)
    rows = ctrl.rows(x, u, limits=False)
    ref = cbf_rows(condition, AutogradOnly(body), ctrl.dynamics, x, u, None, alpha=ctrl.class_k()[0], gamma=ctrl.gamma)
    for ours, want in zip(rows, ref):
        torch.testing.assert_close(ours, want, rtol=1e-9, atol=1e-9)
    assert rows.A.shape == (1, 3, 2) and float(rows.A[..., 1].abs().max()) > 0  # the turn rate enters



def test_hocbf_with_a_body_on_the_dynamic_unicycle_and_the_double_integrator():
    obs = CircleObstacles([[2.0, 0.3]], [0.4], velocities=[[-0.2, 0.0]]).double()
    body = BodyBarrier(obs, Footprint.rectangle(1.0, 0.4)).double()
    dyn = DynamicUnicycle().double()
    x = torch.tensor([[0.5, 0.0, 0.3, 1.0], [0.2, -0.4, -0.5, 0.5]], dtype=DT)
    u = torch.tensor([[0.5, 0.2], [0.0, -0.1]], dtype=DT)
    t = torch.tensor([0.2, 0.4], dtype=DT)
    a1, a2 = (lambda h, x: 2.0 * h), (lambda h, x: 3.0 * h)
    A, b, h = hocbf_rows(body, dyn, x, u, t, a1, a2)

    def psi(y, s):
        hh, drift, _ = body.lie_derivatives(y, dyn, s)
        return drift + a1(hh, y)

    eps = 1e-6
    G = dyn.G(x)
    A_fd = torch.stack([(psi(x + eps * G[..., k], t) - psi(x - eps * G[..., k], t)) / (2 * eps) for k in range(2)], -1)
    torch.testing.assert_close(A, A_fd, rtol=1e-6, atol=1e-6)
    ctrl = MPPICBF(dyn, GoalCost([4.0, 0.0]), body, num_samples=16, horizon=5, condition="hocbf").double()
    a = ctrl(x[0], 0.0)
    assert a.shape == (2,) and bool(torch.isfinite(a).all())
    di = MPPICBF(DoubleIntegrator2D(), GoalCost([4.0, 0.0]), BodyBarrier.for_model(CircleObstacles([[2.0, 0.3]], [0.4]),
                 Footprint.circle(0.3), DoubleIntegrator2D()), num_samples=16, horizon=5, condition="hocbf")
    assert bool(torch.isfinite(di(torch.tensor([0.0, 0.0, 0.5, 0.0]))).all())


@pytest.mark.parametrize("cls", [MPPI, MPPICBF, ShieldedMPPI, FilteredMPPI])
def test_every_controller_runs_with_a_body_barrier_and_live_obstacles(cls):
    live = CircleObstacles.with_capacity(4)
    body = BodyBarrier(union([live, Walls([[0.0, 1.5]], [[0.0, -1.0]])]), Footprint.rectangle(1.0, 0.4))
    ctrl = cls(Unicycle(), GoalCost([4.0, 0.0]), body, num_samples=32, horizon=6)
    live.update([[2.0, 0.4], [3.0, -0.6]], [0.3, 0.3])
    a = ctrl(torch.tensor([0.0, 0.0, 0.0]))
    assert a.shape == (2,) and bool(torch.isfinite(a).all())


def test_mppi_cbf_keeps_the_true_rectangle_clear_in_closed_loop():
    """A 1.0 x 0.4 body driving past a circle in its way: the rectangle (dense samples) never meets it, with
    three seeded controllers (unseeded, the test would draw a new generator each run)."""
    obs = CircleObstacles([[2.0, 0.25]], [0.3])
    straight = torch.stack((torch.linspace(0, 4, 81), torch.zeros(81), torch.zeros(81)), -1).double()
    assert bool(_rect_overlaps(straight, obs.double()).any())  # the straight path would hit it
    for seed in range(3):
        obs.float()  # (``obs.double()`` below converts the module in place)
        ctrl = MPPICBF(Unicycle(), GoalCost([4.0, 0.0]), BodyBarrier(obs, Footprint.rectangle(1.0, 0.4)), num_samples=32,
                       horizon=10, seed=seed)  # fmt: skip
        x, xs = torch.tensor([0.0, 0.0, 0.0]), []
        with torch.no_grad(), one_torch_thread():
            for k in range(60):
                x = ctrl.dynamics.step(x, ctrl(x, k * ctrl.dynamics.dt))
                xs.append(x)
        xs = torch.stack(xs).double()
        assert not bool(_rect_overlaps(xs, obs.double()).any()), seed
        assert float(xs[-1, 0]) > 2.3, seed  # it got past the obstacle


def test_bench_script_rectangle_clearance_is_the_rectangle_distance():
    """``scripts/bench_footprint.py``'s collision test: the rectangle's distance to a circle in closed form (the
    circle beside a long side, and ahead of a corner)."""
    from helpers import import_script

    from torch_mppi_cbf.sim.scenarios import Scenario

    bench = import_script("bench_footprint.py")
    sc = Scenario(start=(0.0, 0.0, 0.0), goal=(5.0, 0.0), obstacles=[(0.0, 1.0, 0.3)])
    states = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 2], [-0.5 - 0.3, 1.0 - 0.2 - 0.4, 0.0]], dtype=DT)
    want = torch.tensor([1.0 - 0.2 - 0.3, 1.0 - 0.5 - 0.3, math.hypot(0.3, 0.4) - 0.3], dtype=DT)
    torch.testing.assert_close(bench.rectangle_clearance(sc, states), want, rtol=0, atol=1e-9)
