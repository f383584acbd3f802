"""Walls, boxes and ellipses (torch_mppi_cbf.cbf.shapes): analytic derivatives against autograd and finite
differences, the geometry against brute-force references, per-environment padding, unions."""

from __future__ import annotations

import math

import pytest
import torch

from helpers import AutogradDoubleIntegrator, AutogradOnly, finite_difference_jacobian as _fd

from torch_mppi_cbf import BoxObstacles, EllipseObstacles, Walls
from torch_mppi_cbf.cbf.barriers import PAD_VALUE, Barrier, BarrierUnion, CircleObstacles
from torch_mppi_cbf.dynamics import ControlAffineDynamics, Unicycle
from torch_mppi_cbf.cbf.shapes import box_signed_distance, ellipse_signed_distance, union

DT = torch.float64


class WindyUnicycle(Unicycle):
    """A unicycle pushed by a constant wind (non-zero drift in the position rows)."""

    def f(self, x):
        return torch.stack((torch.full_like(x[..., 0], 0.3), torch.full_like(x[..., 0], -0.2), 0.1 * x[..., 0]), -1)


def _walls(moving):
    return Walls([[0.0, 1.0], [0.5, -1.0], [-2.0, 0.0]], [[0.0, -2.0], [0.3, 1.0], [1.0, 0.5]],
                 velocities=[[0.1, -0.4], [0.0, 0.2], [-0.3, 0.0]] if moving else None)


def _boxes(moving):
    return BoxObstacles([[0.0, 0.0], [2.0, 1.0], [-1.0, 2.0]], [[2.0, 1.0], [0.5, 1.5], [1.0, 1.0]], [0.0, 0.7, -2.0],
                        velocities=[[0.5, 0.0], [0.0, -1.0], [0.3, 0.3]] if moving else None)


def _ellipses(moving):
    return EllipseObstacles([[0.0, 0.0], [2.0, 1.0]], [[2.0, 0.5], [0.7, 1.2]], [0.4, -1.0],
                            velocities=[[1.0, 0.5], [-0.2, 0.0]] if moving else None)


SHAPES = {"walls": _walls, "boxes": _boxes, "ellipses": _ellipses}


def _states(n=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, generator=g, dtype=DT) * torch.tensor([8.0, 8.0, 6.0], dtype=DT) - torch.tensor([4.0, 3.0, 3.0], dtype=DT)
    t = torch.rand(n, generator=g, dtype=DT) * 2.0
    return x, t



@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving"])
@pytest.mark.parametrize("kind", sorted(SHAPES))
def test_derivatives_match_autograd_and_finite_differences(kind, moving):
    bar = SHAPES[kind](moving).double()
    assert bar.time_varying == moving and bar.position_only
    x, t = _states()
    h, dh = bar.jacobian(x, t)
    torch.testing.assert_close(h, bar(x, t))
    h_ref, dh_ref = Barrier.jacobian(bar, x, t)  # the base class: autograd through forward
    torch.testing.assert_close(dh, dh_ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(dh, _fd(lambda y: bar(y, t), x), rtol=1e-6, atol=1e-6)
    assert bool((dh[..., 2] == 0).all())  # the heading never enters
    ht = bar.partial_t(x, t)
    if moving:
        torch.testing.assert_close(ht, Barrier.partial_t(bar, x, t), rtol=1e-10, atol=1e-10)
        fd_t = (bar(x, t + 1e-6) - bar(x, t - 1e-6)) / 2e-6
        torch.testing.assert_close(ht, fd_t, rtol=1e-6, atol=1e-6)
        assert float(ht.abs().amax()) > 0.1
    else:
        assert bool((ht == 0).all())
    for dyn in (Unicycle(0.05).double(), WindyUnicycle(0.05).double()):
        ours = bar.lie_derivatives(x, dyn, t)
        ref = Barrier.lie_derivatives(bar, x, dyn, t)
        for a, b in zip(ours, ref):
            torch.testing.assert_close(a.expand(b.shape), b, rtol=1e-10, atol=1e-10)
    # a scalar time and no time at all (t = 0) broadcast
    torch.testing.assert_close(bar(x, 0.5), bar(x, torch.full((len(x),), 0.5, dtype=DT)))
    torch.testing.assert_close(bar(x), bar(x, 0.0))


def test_box_cases_cover_faces_corners_and_inside():
    """The derivative test's states really visit the three regions of the box distance."""
    bar = _boxes(False).double()
    x, _ = _states()
    local = x[:, None, :2] - bar.anchors
    c, s = bar.angles.cos(), bar.angles.sin()
    l = torch.stack((c * local[..., 0] + s * local[..., 1], c * local[..., 1] - s * local[..., 0]), -1)
    q = l.abs() - bar.extents  # the half sizes
    inside = (q < 0).all(-1)
    corner = (q > 0).all(-1)
    face = ~inside & ~corner
    assert int(inside.sum()) >= 10 and int(corner.sum()) >= 100 and int(face.sum()) >= 100


def _perimeter(half_w, half_h, per_side=4000):
    s = torch.linspace(-1.0, 1.0, per_side, dtype=DT)
    return torch.cat([
        torch.stack((s * half_w, torch.full_like(s, -half_h)), -1),
        torch.stack((s * half_w, torch.full_like(s, half_h)), -1),
        torch.stack((torch.full_like(s, -half_w), s * half_h), -1),
        torch.stack((torch.full_like(s, half_w), s * half_h), -1),
    ])


def test_box_is_the_exact_signed_distance_against_a_dense_boundary():
    half = torch.tensor([1.0, 0.4], dtype=DT)
    g = torch.Generator().manual_seed(1)
    p = (torch.rand(300, 2, generator=g, dtype=DT) * 2 - 1) * torch.tensor([3.0, 2.0], dtype=DT)
    ref = torch.cdist(p, _perimeter(1.0, 0.4)).amin(-1)
    inside = (p.abs() < half).all(-1)
    ref = torch.where(inside, -ref, ref)
    assert 20 <= int(inside.sum()) <= 280
    torch.testing.assert_close(box_signed_distance(p, half), ref, rtol=0, atol=1e-3)
    # rotated, translated and moving: the barrier is that distance in the box's frame
    a = 0.6
    bar = BoxObstacles([[1.0, -1.0]], [[2.0, 0.8]], [a], velocities=[[0.5, 0.25]]).double()
    t = 2.0
    c = torch.tensor([1.0 + 0.5 * t, -1.0 + 0.25 * t], dtype=DT)
    R = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=DT)
    world = c + p @ R.T
    torch.testing.assert_close(bar(world, t)[:, 0], ref, rtol=0, atol=1e-3)


def test_box_gradient_is_unit_and_points_away_outside():
    bar = _boxes(False).double()
    far = torch.tensor([[30.0, -40.0, 0.0], [-100.0, 3.0, 1.0], [0.5, 60.0, 0.0]], dtype=DT)
    h, dh = bar.jacobian(far)
    torch.testing.assert_close(torch.linalg.vector_norm(dh[..., :2], dim=-1), torch.ones_like(h))
    x, _ = _states()
    h, dh = bar.jacobian(x)
    torch.testing.assert_close(torch.linalg.vector_norm(dh[..., :2], dim=-1), torch.ones_like(h))
    # outside, following the gradient by s increases the distance by s (a distance function)
    out = h > 0.05
    step = x[:, None, :2] + 0.05 * dh[..., :2]
    moved = torch.stack([bar(step[:, j], None)[:, j] for j in range(3)], -1)
    torch.testing.assert_close(moved[out], h[out] + 0.05, rtol=0, atol=1e-9)


def test_box_gradient_derivatives_are_finite_where_a_component_of_the_gradient_vanishes():
    """The analytic gradient's first and second derivatives (``condition="hocbf"`` differentiates the rows built
    from it again, for the gains' gradient) at points where a component of the gradient is 0 (beside a face,
    inside) and at corners: finite, each equal to central differences of the one before. Taking the sign of
    the local coordinates by ``copysign`` gave 0 / 0 in the double backward there."""
    from torch_mppi_cbf.cbf.shapes import _box_gradient

    half = torch.tensor([1.0, 0.5], dtype=DT)
    pts = torch.tensor([[1.5, 0.0], [1.5, 0.2], [0.0, -2.0], [-1.5, 0.1], [0.1, 0.05], [-0.3, -0.2],
                        [1.5, 0.8], [-1.3, -0.9]], dtype=DT)  # fmt: skip
    w = torch.tensor([0.7, -1.3], dtype=DT)  # a fixed combination of the two components

    def first(p, create_graph=False):
        p = p.clone().requires_grad_(True)
        (jac,) = torch.autograd.grad((_box_gradient(p, half)[1] * w).sum(), p, create_graph=create_graph)
        return p, jac

    def central(f):
        e = 1e-6
        return torch.stack([((f(pts + e * d) - f(pts - e * d)) * w).sum(-1) / (2 * e) for d in torch.eye(2, dtype=DT)], -1)

    p, jac = first(pts, create_graph=True)
    (second,) = torch.autograd.grad((jac * w).sum(), p)
    assert bool(torch.isfinite(jac).all()) and bool(torch.isfinite(second).all())
    torch.testing.assert_close(jac.detach(), central(lambda q: _box_gradient(q, half)[1]), rtol=0, atol=1e-6)
    torch.testing.assert_close(second, central(lambda q: first(q)[1]), rtol=0, atol=1e-5)
    assert float(second[-2:].abs().min()) > 0.1  # the corners' gradient turns: the check is not of zeros only


def test_ellipse_distance_against_a_dense_boundary_and_barrier_sign():
    axes = torch.tensor([2.0, 0.5], dtype=DT)
    phi = torch.linspace(0, 2 * math.pi, 40_001, dtype=DT)
    boundary = torch.stack((2.0 * phi.cos(), 0.5 * phi.sin()), -1)
    g = torch.Generator().manual_seed(2)
    p = (torch.rand(300, 2, generator=g, dtype=DT) * 2 - 1) * torch.tensor([3.0, 1.5], dtype=DT)
    p = torch.cat((p, torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.3], [3.0, 0.0], [0.0, -2.0]], dtype=DT)))
    inside = (p / axes).square().sum(-1) < 1
    ref = torch.cdist(p, boundary).amin(-1)
    ref = torch.where(inside, -ref, ref)
    assert 30 <= int(inside.sum()) <= 270
    torch.testing.assert_close(ellipse_signed_distance(p, axes), ref, rtol=0, atol=2e-4)
    bar = EllipseObstacles([[0.0, 0.0]], [[2.0, 0.5]]).double()
    h = bar(p)[:, 0]
    assert torch.equal(h < 0, inside)


def test_ellipse_with_equal_axes_is_the_circle_barrier():
    x, t = _states()
    ell = EllipseObstacles([[1.0, 2.0], [-1.0, 0.0]], [[0.5, 0.5], [1.2, 1.2]], [0.3, 2.0],
                           velocities=[[1.0, 0.0], [0.0, -0.5]]).double()
    circ = CircleObstacles([[1.0, 2.0], [-1.0, 0.0]], [0.5, 1.2], velocities=[[1.0, 0.0], [0.0, -0.5]]).double()
    dyn = WindyUnicycle().double()
    for a, b in zip(ell.lie_derivatives(x, dyn, t), circ.lie_derivatives(x, dyn, t)):
        torch.testing.assert_close(a, b)


def test_walls_are_signed_distances_on_the_normal_side():
    w = Walls([[0.0, 1.0], [2.0, 0.0]], [[0.0, -5.0], [3.0, 4.0]]).double()
    p = torch.tensor([[7.0, 0.0], [2.0, 0.0], [2.0 + 0.6, 0.8]], dtype=DT)
    torch.testing.assert_close(w(p), torch.tensor([[1.0, 3.0], [1.0, 0.0], [0.2, 1.0]], dtype=DT))
    torch.testing.assert_close(w.normals, torch.tensor([[0.0, -1.0], [0.6, 0.8]], dtype=DT))


@pytest.mark.parametrize("kind", sorted(SHAPES))
def test_per_environment_parameters_with_padding(kind):
    """``(E, N, ...)`` parameters with masked rows equal each scene's own barrier on its real rows."""
    full = SHAPES[kind](True).double()
    N = full.num_constraints
    E, K = 3, 5
    counts = [N, 1, 2 if N > 2 else 1]
    mask = torch.tensor([[j < c for j in range(N)] for c in counts])
    params = {"walls": ("anchors", "normals"), "boxes": ("anchors", "sizes", "angles"),
              "ellipses": ("anchors", "axes", "angles")}[kind]
    tensors = [getattr(full, p) for p in params]
    # each environment gets the shapes shifted by e (so the environments differ), padded rows garbage
    batched = []
    for i, p in enumerate(tensors):
        rows = [p + (e if i == 0 else 0.0) for e in range(E)]
        batched.append(torch.stack(rows))
    vel = full.velocities.expand(E, N, 2)
    cls = type(full)
    bar = cls(*batched, velocities=vel, mask=mask).double()
    assert bar.batch_shape == (E,)
    g = torch.Generator().manual_seed(3)
    x = torch.randn(E, K, 3, generator=g, dtype=DT) * 2
    t = torch.rand(E, 1, generator=g, dtype=DT)
    dyn = WindyUnicycle().double()
    h, drift, lgh = bar.lie_derivatives(x, dyn, t)
    hj, dh = bar.jacobian(x, t)
    ht = bar.partial_t(x, t)
    assert h.shape == (E, K, N) and lgh.shape == (E, K, N, 2) and dh.shape == (E, K, N, 3)
    for e in range(E):
        c = counts[e]
        own = cls(*[p[e, :c] for p in batched], velocities=vel[e, :c]).double()
        ref = own.lie_derivatives(x[e], dyn, t[e])
        for a, b in zip((h[e, :, :c], drift[e, :, :c], lgh[e, :, :c]), ref):
            torch.testing.assert_close(a, b.expand(a.shape))
        torch.testing.assert_close(dh[e, :, :c], own.jacobian(x[e], t[e])[1])
        torch.testing.assert_close(ht[e, :, :c], own.partial_t(x[e], t[e]))
        torch.testing.assert_close(bar(x, t)[e, :, :c], own(x[e], t[e]))
        # padding rows never bind and carry no derivative
        assert bool((h[e, :, c:] == PAD_VALUE).all()) and bool((hj[e, :, c:] == PAD_VALUE).all())
        for z in (drift[e, :, c:], lgh[e, :, c:], dh[e, :, c:], ht[e, :, c:]):
            assert bool((z == 0).all())
    with pytest.raises(ValueError, match="leading environment dimension"):
        bar(torch.zeros(3))


def _mixed_parts():
    return [CircleObstacles([[1.0, 1.0]], [0.5], velocities=[[0.2, 0.0]]), _walls(False), _boxes(True), _ellipses(False)]


def test_union_of_kinds_stacks_rows():
    parts = [p.double() for p in _mixed_parts()]
    u = union(parts)
    assert isinstance(u, BarrierUnion) and u.num_constraints == 1 + 3 + 3 + 2 and u.time_varying
    x, t = _states(50)
    dyn = WindyUnicycle().double()
    torch.testing.assert_close(u(x, t), torch.cat([p(x, t) for p in parts], -1))
    torch.testing.assert_close(u.jacobian(x, t)[1], torch.cat([p.jacobian(x, t)[1] for p in parts], -2))
    torch.testing.assert_close(u.partial_t(x, t), torch.cat([p.partial_t(x, t) for p in parts], -1))
    for a, b in zip(u.lie_derivatives(x, dyn, t), Barrier.lie_derivatives(u, x, dyn, t)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    single = parts[1]
    assert union([single]) is single


def test_barrier_union_lie_derivatives_with_parts_of_different_sizes():
    parts = [p.double() for p in _mixed_parts()]
    u = BarrierUnion(parts)
    x, t = _states(5)
    got = u.lie_derivatives(x, Unicycle().double(), t)
    each = [p.lie_derivatives(x, Unicycle().double(), t) for p in parts]
    for k in range(3):
        ref = torch.cat([e[k].expand(*x.shape[:-1], *e[k].shape[-(2 if k == 2 else 1):]) for e in each], -2 if k == 2 else -1)
        torch.testing.assert_close(got[k], ref)
    assert u.position_only and len({p.num_constraints for p in parts}) > 1


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: BoxObstacles([[0.0, 0.0]], [[1.0, 0.0]]), r"sizes: expected all > 0"),
        (lambda: BoxObstacles([[0.0, 0.0]], [[1.0, 1.0], [1.0, 1.0]]), r"sizes: expected shape \(1, 2\)"),
        (lambda: BoxObstacles([[0.0, 0.0]], [[1.0, 1.0]], [0.0, 1.0]), r"angles: expected shape \(1,\)"),
        (lambda: EllipseObstacles([[0.0, 0.0]], [[-1.0, 1.0]]), r"axes: expected all > 0"),
        (lambda: EllipseObstacles([[0.0, math.nan]], [[1.0, 1.0]]), r"centers: expected finite"),
        (lambda: EllipseObstacles([0.0, 0.0], [1.0, 1.0]), r"centers: expected shape \(N, 2\)"),
        (lambda: Walls([[0.0, 0.0]], [[0.0, 0.0]]), r"normals: expected non-zero"),
        (lambda: Walls([[0.0, 0.0]], [[0.0, 1.0]], velocities=[[1.0]]), r"velocities: expected shape \(1, 2\)"),
        (lambda: Walls([[0.0, 0.0]], [[0.0, 1.0]], mask=[1]), r"mask: expected a bool tensor"),
        (lambda: BoxObstacles([[0.0, 0.0]], "wide"), r"sizes: expected a tensor of numbers"),
    ],
)
def test_bad_parameters_name_the_argument(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_padded_rows_may_hold_invalid_values():
    # only real rows are validated: a padding row's zero size is replaced by a harmless one
    b = BoxObstacles([[0.0, 0.0], [9.0, 9.0]], [[1.0, 1.0], [0.0, 0.0]], mask=torch.tensor([True, False]))
    h, dh = b.jacobian(torch.tensor([[3.0, 0.0, 0.0]]))
    assert h[0, 1] == PAD_VALUE and bool(torch.isfinite(dh).all())


def test_float32_modules_and_dtype_conversion():
    x, t = _states(20)
    for kind, make in SHAPES.items():
        b32 = make(True)
        assert b32.anchors.dtype == torch.float32
        h32 = b32(x.float(), t.float())
        torch.testing.assert_close(h32.double(), b32.double()(x, t), rtol=1e-4, atol=1e-4)


def test_dynamics_without_position_rows_is_not_special():
    """Only G's position rows enter L_g h (a single integrator in the plane: L_g h = grad h)."""

    class Planar(ControlAffineDynamics):
        def __init__(self):
            super().__init__(2, 2, 0.1)

        def f(self, x):
            return torch.zeros_like(x)

        def G(self, x):
            return torch.eye(2, dtype=x.dtype).expand(*x.shape[:-1], 2, 2)

    bar = _boxes(False).double()
    x = _states(30)[0][:, :2]
    _, _, lgh = bar.lie_derivatives(x, Planar(), None)
    torch.testing.assert_close(lgh, bar.jacobian(x)[1])



@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving"])
@pytest.mark.parametrize("kind", sorted(SHAPES))
def test_hocbf_rows_through_the_analytic_derivatives(kind, moving):
    """The relative-degree-two condition differentiates the analytic Lie derivatives once more (autograd
    in conditions.hocbf_rows). Against finite differences of ``psi_1 = dh/dt + L_f h + alpha_1 h`` along
    the drift and the input directions; static shapes also against autograd through ``h`` alone."""
    from torch_mppi_cbf.cbf.conditions import hocbf_rows

    bar, dyn = SHAPES[kind](moving).double(), AutogradDoubleIntegrator().double()
    g = torch.Generator().manual_seed(5)
    x = torch.cat((_states(200)[0][:, :2], torch.randn(200, 2, generator=g, dtype=DT)), -1)
    t = torch.rand(200, generator=g, dtype=DT)
    u = torch.randn(200, 2, generator=g, dtype=DT)
    a1, a2 = (lambda h, x: 2.0 * h), (lambda h, x: 3.0 * h)
    A, b, h = hocbf_rows(bar, dyn, x, u, t, a1, a2)
    assert float(A.detach().abs().amax()) > 0.1  # the rows are not void

    def psi(y, s):
        hh, drift, _ = bar.lie_derivatives(y, dyn, s)
        return drift + a1(hh, y)

    eps = 1e-6
    f, G = dyn.f(x), dyn.G(x)
    drift_fd = (psi(x + eps * f, t + eps) - psi(x - eps * f, t - eps)) / (2 * eps)
    A_fd = torch.stack([(psi(x + eps * G[..., k], t) - psi(x - eps * G[..., k], t)) / (2 * eps) for k in range(2)], -1)
    torch.testing.assert_close(A, A_fd, rtol=1e-5, atol=1e-5)
    b_fd = -a2(psi(x, t), x) - drift_fd - (A_fd @ u.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(b, b_fd, rtol=1e-5, atol=1e-5)
    if not moving:
        for ours, ref in zip((A, b, h), hocbf_rows(AutogradOnly(bar), dyn, x, u, t, a1, a2)):
            torch.testing.assert_close(ours, ref, rtol=1e-9, atol=1e-9)
