r"""Obstacle shapes beyond circles: half-plane walls, boxes and ellipses, as analytic barriers.

Every class implements the interface of :class:`~torch_mppi_cbf.cbf.barriers.Barrier` (``h(x, t)``,
:meth:`~PlanarShapes.jacobian`, :meth:`~PlanarShapes.partial_t`, :meth:`~PlanarShapes.lie_derivatives`,
environment dimensions :attr:`~PlanarShapes.batch_shape`, padding rows with ``mask``), with analytic
derivatives. ``h_j`` depends on the state only through the position ``p = x[..., :2]``, relative to the
shape's reference point (its buffer ``centers``) ``a_j(t) = a_j + v_j (t - t_obs)`` (static with
``velocities=None``, else moving at constant velocity: ``dh_j/dt = -dh_j/dp . v_j``; ``t_obs`` the time the
positions were observed, 0 at construction, set by :meth:`~torch_mppi_cbf.cbf.barriers.ObstacleRows.update`). With ``d = p - a_j(t)`` and, for the rotated shapes, the local
coordinates ``l = R(theta_j)^T d``:

* :class:`Walls`, half-planes: ``h_j = n_j^T (p - q_j)`` with the unit normal ``n_j`` (normalised here);
  the safe side is where the normal points. This is the exact signed distance to the wall's line.
* :class:`BoxObstacles`, boxes of size ``w x h`` rotated by ``theta``: ``h_j`` is the **exact signed
  distance** to the box (:func:`box_signed_distance`), positive outside. It is continuously differentiable
  everywhere outside the box (the distance to a convex set has the gradient ``(p - pi(p)) / ||p - pi(p)||``,
  ``pi`` the nearest point, which is continuous there), with ``||grad h|| = 1`` at every distance, so
  the gradient stays sane far away; it is not differentiable only at the four corners and on the box's
  inner medial axis (its diagonals near the corners), where the one-sided gradient used here is an
  element of the Clarke gradient. No C^1 function with a non-vanishing gradient can have a box (with its
  corners) as its zero set, so the alternative would have been a smoothed box that is *not* the box; the
  exact distance keeps ``sign(h)`` equal to the collision test.
* :class:`EllipseObstacles`, ellipses of semi-axes ``(a, b)`` rotated by ``theta``:
  ``h_j = a b (l_x^2 / a^2 + l_y^2 / b^2 - 1)``: smooth, zero set exactly the ellipse, and for ``a = b = r``
  exactly the circle barrier ``||p - o||^2 - r^2`` of
  :class:`~torch_mppi_cbf.cbf.barriers.CircleObstacles` (same units, m^2).

**Scale and alpha.** The conditions of :mod:`torch_mppi_cbf.cbf.conditions` with a linear class-K term
``alpha h`` are homogeneous in ``h`` (both sides scale with it, as do the chance margins ``c ||L^T a_j||``
of the Gaussian form), so a positive factor on ``h`` does not change the controllers; what matters is
``h / ||grad h||``, which near the boundary is the distance to it for every shape here (to first order),
as for the circles. So one ``alpha`` means the same on every shape near contact: the clearance may decay
at most like ``exp(-alpha t)``. Far away the distance barriers (walls, boxes) allow approach at rate
``alpha * distance``, the quadratic ones (circles, ellipses) about half that. A learned, non-linear gain
``alpha_net(h, x)`` (or the ``"paper"`` chance form) sees the units: m for walls and boxes, m^2 for
circles and ellipses.

Parameters may carry leading environment dimensions (centres ``(*batch, N, 2)``): a batch of scenes
with states ``(*batch, ..., n)``, padded with ``mask`` False rows (value
:data:`~torch_mppi_cbf.cbf.barriers.PAD_VALUE`, zero derivatives), as for the circles. Several kinds in one
scene are one barrier: :class:`~torch_mppi_cbf.cbf.barriers.BarrierUnion` (see :func:`union`).
"""

from __future__ import annotations

import math

import torch

from .barriers import PAD_VALUE, Barrier, BarrierUnion, ObstacleRows, align, dot2, position_rows_product
from ..dynamics import ControlAffineDynamics

__all__ = [
    "PlanarShapes",
    "Walls",
    "BoxObstacles",
    "EllipseObstacles",
    "box_signed_distance",
    "ellipse_signed_distance",
    "union",
]


def _tensor(name: str, value, dtype: torch.dtype) -> torch.Tensor:
    try:
        return torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{name}: expected a tensor of numbers, got {type(value).__name__}") from err


def _finite(name: str, value: torch.Tensor) -> None:
    if not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")


def box_signed_distance(local: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    r"""Signed Euclidean distance from points to an axis-aligned box centred at the origin.

    With ``q = |l| - s`` (per axis, ``s`` the half sizes): ``||max(q, 0)|| + min(max(q_x, q_y), 0)``,
    positive outside, zero on the boundary, minus the distance to the boundary inside.

    Args:
        local: ``(..., 2)`` points ``l`` in the box's frame.
        half: ``(..., 2)`` half sizes ``s > 0`` (broadcastable).

    Returns:
        ``(...)`` signed distances.

    Example:
        >>> box_signed_distance(torch.tensor([[3.0, 0.0], [3.0, 2.0], [0.0, 0.5]]), torch.tensor([1.0, 1.0]))
        tensor([ 2.0000,  2.2361, -0.5000])
    """
    q = local.abs() - half
    return torch.linalg.vector_norm(q.clamp_min(0.0), dim=-1) + q.amax(-1).clamp_max(0.0)


def _box_gradient(local: torch.Tensor, half: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance and its gradient w.r.t. ``local`` (outside: unit vector from the nearest point;
    inside and on the boundary: the normal of the nearest face)."""
    q = local.abs() - half
    qp = q.clamp_min(0.0)
    out = torch.linalg.vector_norm(qp, dim=-1, keepdim=True)
    qmax = q.amax(-1, keepdim=True)
    h = (out + qmax.clamp_max(0.0)).squeeze(-1)
    # inside or on the boundary (out = 0): the nearest face's axis, (q == max q); outside: qp / ||qp||. The
    # unused branch divides by 1, not by ~0, so its (zero) gradient stays finite through create_graph (hocbf)
    g = torch.where(out > 0, qp / torch.where(out > 0, out, 1.0), (q >= qmax).to(q.dtype))
    # the sign of each local coordinate (+ at +0), g >= 0: copysign without its ratio result / g, which is
    # 0 / 0 in the double backward where a component of g is 0
    return h, torch.where(local.signbit(), -g, g)


def ellipse_signed_distance(local: torch.Tensor, axes: torch.Tensor, iters: int = 8) -> torch.Tensor:
    r"""Exact signed Euclidean distance from points to an axis-aligned ellipse centred at the origin.

    The nearest boundary point ``e(phi) = (a cos phi, b sin phi)`` minimises ``||l - e(phi)||^2``; the
    minimiser is found on a grid of 256 angles and refined by ``iters`` safeguarded Newton steps on
    ``phi`` (steps clamped to the grid spacing), in the points' dtype. Geometry for bookkeeping and
    tests (collision and clearance), independent of :class:`EllipseObstacles`' barrier.

    Args:
        local: ``(..., 2)`` points in the ellipse's frame.
        axes: ``(..., 2)`` semi-axes ``(a, b) > 0`` (broadcastable).
        iters: Newton steps.

    Returns:
        ``(...)`` signed distances (negative inside).

    Example:
        >>> ellipse_signed_distance(torch.tensor([[3.0, 0.0], [0.0, 0.0], [0.0, 2.0]], dtype=torch.float64),
        ...                         torch.tensor([2.0, 1.0], dtype=torch.float64))
        tensor([ 1., -1.,  1.], dtype=torch.float64)
    """
    local, axes = torch.broadcast_tensors(local, axes)
    a, b = axes[..., 0], axes[..., 1]
    x, y = local[..., 0], local[..., 1]
    phi = ellipse_foot_angle(local, axes, grid=256, iters=iters)
    dist = torch.hypot(x - a * phi.cos(), y - b * phi.sin())
    inside = (x / a).square() + (y / b).square() < 1.0
    return torch.where(inside, -dist, dist)


def ellipse_foot_angle(local: torch.Tensor, axes: torch.Tensor, *, grid: int, iters: int) -> torch.Tensor:
    """Angle ``phi (...)`` of the boundary point ``e(phi) = (a cos phi, b sin phi)`` nearest to ``local (..., 2)``
    (ellipse frame, semi-axes ``axes (..., 2)``): the best of ``grid`` equally spaced angles, then ``iters``
    Newton steps on ``d/dphi ||l - e(phi)||^2 / 2``, each clamped to the grid spacing (a gradient step of that
    length where the second derivative is not positive). Differentiable as written; callers detach it."""
    a, b = axes[..., 0:1], axes[..., 1:2]
    x, y = local[..., 0:1], local[..., 1:2]
    step = 2.0 * math.pi / grid
    angles = torch.arange(grid, dtype=local.dtype, device=local.device) * step
    d2 = (x - a * angles.cos()).square() + (y - b * angles.sin()).square()
    phi = angles[d2.argmin(-1)].unsqueeze(-1)
    for _ in range(iters):
        c, s = phi.cos(), phi.sin()
        ex, ey = x - a * c, y - b * s  # l - e(phi)
        f1 = ex * a * s - ey * b * c  # d/dphi of ||l - e||^2 / 2
        f2 = (a * s).square() + (b * c).square() + ex * a * c + ey * b * s
        newton = f1 / torch.where(f2 > 0, f2, 1.0)
        phi = phi - torch.where(f2 > 0, newton, f1.sign() * step).clamp(-step, step)
    return phi.squeeze(-1)


class PlanarShapes(ObstacleRows, Barrier):
    r"""Base class: ``N`` planar shapes, each anchored at ``a_j(t) = a_j + v_j (t - t_obs)`` (module docstring).

    A subclass implements :meth:`_value` (``h (..., N)`` from the offsets ``d = p - a_j(t)``) and
    :meth:`_gradient` (``h`` and ``dh/dd (..., N, 2)``); this class provides the interface: time, the
    Jacobian (``dh/dx = [dh/dd, 0]``), ``dh/dt = -dh/dd . v``, the Lie derivatives with only the position
    rows of ``f`` and ``G`` (``dh/dt + L_f h = dh/dd . (f_p - v)``, ``L_g h = dh/dd G_p``), environment
    dimensions and padding; the rows are a fixed capacity updated in place
    (:meth:`~torch_mppi_cbf.cbf.barriers.ObstacleRows.update`). The reference points are the buffer
    ``centers`` for every shape (``anchors`` is a read-only alias).

    Args:
        anchors: ``(N, 2)`` or ``(*batch, N, 2)`` reference points at ``t = 0``.
        velocities: optional, same shape: constant velocities (a time-varying barrier).
        mask: optional bool ``(*batch, N)``: the real rows (default all).
        name: the argument name of ``anchors`` in error messages.

    Raises:
        ValueError: wrong shapes or non-finite values, naming the argument.
    """

    position_only = True
    """``h`` depends on ``x`` only through the position ``x[..., :2]``."""

    def __init__(self, anchors, *, velocities=None, mask=None, name: str = "centers") -> None:
        super().__init__()
        dtype = torch.get_default_dtype()
        anchors = _tensor(name, anchors, dtype)
        if anchors.dim() < 2 or anchors.shape[-1] != 2 or anchors.shape[-2] < 1:
            raise ValueError(f"{name}: expected shape (N, 2) or (*batch, N, 2) with N >= 1, got {tuple(anchors.shape)}")
        _finite(name, anchors)
        rows = anchors.shape[:-1]
        if mask is None:
            mask = torch.ones(rows, dtype=torch.bool)
        else:
            mask = torch.as_tensor(mask)
            if mask.dtype != torch.bool or mask.shape != rows:
                raise ValueError(f"mask: expected a bool tensor of shape {tuple(rows)}, got {mask.dtype} {tuple(mask.shape)}")
        if velocities is not None:
            velocities = _tensor("velocities", velocities, dtype)
            if velocities.shape != anchors.shape:
                raise ValueError(f"velocities: expected shape {tuple(anchors.shape)}, got {tuple(velocities.shape)}")
            _finite("velocities", velocities)
        self.register_buffer("centers", anchors)
        self.register_buffer("velocities", velocities)
        self.register_buffer("mask", mask)
        self.time_varying = velocities is not None
        self._padded = not bool(mask.all())
        self.num_constraints = int(anchors.shape[-2])
        self._batch_dims = anchors.dim() - 2
        self._init_rows()

    @property
    def anchors(self) -> torch.Tensor:
        """Read-only alias of the buffer ``centers`` (the shapes' reference points)."""
        return self.centers

    def _parameter(self, name: str, value, event: tuple[int, ...], *, positive: bool = False, pad: float = 1.0):
        """``value`` validated as ``(*batch, N, *event)``; padding rows set to ``pad`` (finite, harmless)."""
        t = _tensor(name, value, self.centers.dtype)
        want = tuple(self.mask.shape) + event
        if t.shape != want:
            raise ValueError(f"{name}: expected shape {want}, got {tuple(t.shape)}")
        _finite(name, t)
        m = self.mask.reshape(*self.mask.shape, *([1] * len(event)))
        if positive and not bool((t > 0).logical_or(~m).all()):
            raise ValueError(f"{name}: expected all > 0, got min {float(t[self.mask].min())}")
        return torch.where(m, t, pad)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.centers.shape[: self._batch_dims])

    def _align(self, param: torch.Tensor, x: torch.Tensor, event_dims: int) -> torch.Tensor:
        return align(param, x, self._batch_dims, event_dims)

    def _offset(self, x: torch.Tensor, t) -> torch.Tensor:
        """``d = p - a_j(t)``: ``(..., N, 2)``."""
        anchors = self._align(self.centers, x, 2)
        if self.velocities is not None:
            anchors = anchors + self._align(self.velocities, x, 2) * self._obs_time(t, x)
        return x[..., None, :2] - anchors

    def _masked(self, x: torch.Tensor, h: torch.Tensor, *others: torch.Tensor):
        """Padding rows: ``h = PAD_VALUE``, the derivatives ``others`` (``(..., N, *event)``) zero."""
        if not self._padded:
            return (h, *others)
        m = self._align(self.mask, x, 1)
        h = torch.where(m, h, PAD_VALUE)
        return (h, *(torch.where(m.reshape(*m.shape, *([1] * (o.dim() - h.dim()))), o, 0.0) for o in others))

    def _value(self, x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """``h (..., N)`` from the offsets ``d (..., N, 2)`` (``x`` aligns the parameters)."""
        raise NotImplementedError

    def _gradient(self, x: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``h (..., N)`` and ``dh/dd (..., N, 2)``."""
        raise NotImplementedError

    def forward(self, x: torch.Tensor, t=None) -> torch.Tensor:
        return self._masked(x, self._value(x, self._offset(x, t)))[0]

    def jacobian(self, x: torch.Tensor, t=None) -> tuple[torch.Tensor, torch.Tensor]:
        h, g = self._gradient(x, self._offset(x, t))
        rest = g.new_zeros(()).expand(*g.shape[:-1], x.shape[-1] - 2)
        return self._masked(x, h, torch.cat((g, rest), -1))

    def partial_t(self, x: torch.Tensor, t=None) -> torch.Tensor:
        if self.velocities is None:
            return x.new_zeros(()).expand(*x.shape[:-1], self.num_constraints)
        h, g = self._gradient(x, self._offset(x, t))
        return self._masked(x, h, -(g * self._align(self.velocities, x, 2)).sum(-1))[1]

    def lie_derivatives(
        self, x: torch.Tensor, dynamics: ControlAffineDynamics, t=None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h, g = self._gradient(x, self._offset(x, t))
        if dynamics.drift_free and self.velocities is None:
            drift = h.new_zeros(()).expand(h.shape)
        else:
            fp = 0.0 if dynamics.drift_free else dynamics.f(x)[..., None, :2]
            if self.velocities is not None:
                fp = fp - self._align(self.velocities, x, 2)
            drift = dot2(g, fp)
        lgh = position_rows_product(g, dynamics.G(x))
        return self._masked(x, h, drift, lgh)


class Walls(PlanarShapes):
    r"""Half-plane walls ``h_j(p, t) = n_j^T (p - q_j(t))``, ``n_j`` the unit normal (the safe side is where it
    points), ``q_j(t) = q_j + v_j t`` a point on the wall's line: the signed distance to the line.

    Args:
        points: ``(N, 2)`` or ``(*batch, N, 2)`` points ``q_j`` on the walls.
        normals: same shape, non-zero (normalised here).
        velocities: optional, same shape: the walls translate at constant velocity.
        mask: optional bool ``(*batch, N)``: the real rows.

    Raises:
        ValueError: wrong shapes, non-finite values or a zero normal (of a real row).

    Example:
        >>> w = Walls([[0.0, 1.0]], [[0.0, -2.0]])  # the wall y = 1, safe below it
        >>> w(torch.tensor([3.0, 0.25, 0.0]))
        tensor([0.7500])
    """

    _fields = {"normals": ("normals", (2,), 1.0, "nonzero")}
    _positions = "points"

    def __init__(self, points, normals, *, velocities=None, mask=None) -> None:
        super().__init__(points, velocities=velocities, mask=mask, name="points")
        normals = self._parameter("normals", normals, (2,))
        norm = torch.linalg.vector_norm(normals, dim=-1, keepdim=True)
        if not bool((norm > 0).all()):
            raise ValueError("normals: expected non-zero vectors, got a zero normal")
        self.register_buffer("normals", normals / norm)

    @property
    def points(self) -> torch.Tensor:
        """Read-only alias of the buffer ``centers``: the points ``q_j`` on the walls."""
        return self.centers

    @classmethod
    def _placeholders(cls, rows):
        return (torch.tensor([0.0, 1.0]).expand(*rows, 2),)

    def _prepare(self, arg, value):
        if arg != "normals":
            return value
        return value / torch.linalg.vector_norm(value, dim=-1, keepdim=True).clamp_min(torch.finfo(value.dtype).tiny)

    def update(self, points, normals=None, *, velocities=None, mask=None, t=0.0, check_values: bool = False) -> None:
        """The walls observed at time ``t`` into the first ``M`` rows, in place (as
        :meth:`CircleObstacles.update <torch_mppi_cbf.cbf.barriers.CircleObstacles.update>`): ``points (*batch, M, 2)``,
        optional ``normals`` of the same shape (normalised here; a zero normal gives a void row, refused with
        ``check_values``), ``velocities``, ``mask (*batch, M)``.

        Raises:
            ValueError: wrong shapes (more than ``N`` rows included), velocities for a static barrier, or (with
                ``check_values``) non-finite values or a zero normal, naming the argument.
        """
        self._write(points, {"normals": normals}, velocities, mask, t, check_values)

    def _value(self, x, d):
        return (d * self._align(self.normals, x, 2)).sum(-1)

    def _gradient(self, x, d):
        n = self._align(self.normals, x, 2)
        return (d * n).sum(-1), n.expand(d.shape)


class _Rotated(PlanarShapes):
    """Shapes with half extents ``e`` along their own axes (the buffer ``half_extents``), rotated by ``theta``
    (the buffer ``angles``): the local frame is ``l = R(theta)^T d``. ``R`` is computed from the angles in the
    dtype of the call (exactly orthonormal in float64 after ``.double()``)."""

    def __init__(self, centers, extents, angles, *, velocities, mask, extents_name: str, scale: float) -> None:
        super().__init__(centers, velocities=velocities, mask=mask, name="centers")
        self.register_buffer("half_extents", scale * self._parameter(extents_name, extents, (2,), positive=True))
        if angles is None:
            angles = torch.zeros(self.mask.shape)
        self.register_buffer("angles", self._parameter("angles", angles, (), pad=0.0))

    @property
    def extents(self) -> torch.Tensor:
        """Read-only alias of the buffer ``half_extents``."""
        return self.half_extents

    @classmethod
    def _placeholders(cls, rows):
        return (torch.ones(*rows, 2),)

    def update(self, centers, extents=None, angles=None, *, velocities=None, mask=None, t=0.0,
               check_values: bool = False) -> None:
        name = next(iter(self._fields))
        self._write(centers, {name: extents, "angles": angles}, velocities, mask, t, check_values)

    def _frame(self, x: torch.Tensor, d: torch.Tensor):
        """``l (..., N, 2)``, ``R (..., N, 2, 2)`` and the half extents ``(..., N, 2)`` aligned with ``x``."""
        theta = self._align(self.angles, x, 1)
        c, s = theta.cos(), theta.sin()
        R = torch.stack((c, -s, s, c), -1).unflatten(-1, (2, 2))
        return (d.unsqueeze(-2) @ R).squeeze(-2), R, self._align(self.half_extents, x, 2)  # l^T = d^T R


def _world(g: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """``R g``: a gradient in the shape's frame back to world coordinates."""
    return (R @ g.unsqueeze(-1)).squeeze(-1)


class BoxObstacles(_Rotated):
    r"""Boxes (rectangles), ``h_j`` the exact signed distance to box ``j`` (module docstring for why).

    With ``l = R(theta_j)^T (p - c_j(t))`` and the half sizes ``s_j = size_j / 2``:
    ``h_j = ||max(|l| - s_j, 0)|| + min(max_i (|l_i| - s_{j,i}), 0)`` (:func:`box_signed_distance`),
    ``dh_j/dp = R(theta_j) g`` with ``g = sign(l) max(|l| - s, 0) / ||max(|l| - s, 0)||`` outside and the
    nearest face's normal ``sign(l_i) e_i`` inside or on the boundary.

    Args:
        centers: ``(N, 2)`` or ``(*batch, N, 2)`` box centres ``c_j`` (at ``t = 0``).
        sizes: same shape: full side lengths ``(w, h) > 0`` along the box's own axes.
        angles: optional ``(*batch, N)`` rotations ``theta_j`` (radians, counter-clockwise; default 0,
            axis-aligned).
        velocities: optional, same shape as ``centers``: the boxes translate at constant velocity.
        mask: optional bool ``(*batch, N)``: the real rows.

    Raises:
        ValueError: wrong shapes, non-finite values or a size ``<= 0`` (of a real row).

    Example:
        >>> boxes = BoxObstacles([[0.0, 0.0]], [[2.0, 1.0]])
        >>> boxes(torch.tensor([[3.0, 0.0], [0.0, 0.25]]))
        tensor([[ 2.0000],
                [-0.2500]])
    """

    _fields = {"sizes": ("half_extents", (2,), 0.5, "positive"), "angles": ("angles", (), 1.0, None)}

    def __init__(self, centers, sizes, angles=None, *, velocities=None, mask=None) -> None:
        super().__init__(centers, sizes, angles, velocities=velocities, mask=mask, extents_name="sizes", scale=0.5)

    @property
    def sizes(self) -> torch.Tensor:
        """``(*batch, N, 2)`` full side lengths (the buffer ``half_extents`` holds the half sizes)."""
        return 2.0 * self.half_extents

    def update(self, centers, sizes=None, angles=None, *, velocities=None, mask=None, t=0.0,
               check_values: bool = False) -> None:
        """The boxes observed at time ``t`` into the first ``M`` rows, in place (as
        :meth:`CircleObstacles.update <torch_mppi_cbf.cbf.barriers.CircleObstacles.update>`): ``centers (*batch, M, 2)``,
        optional full ``sizes (*batch, M, 2)``, headings ``angles (*batch, M)``, ``velocities``, ``mask (*batch, M)``;
        a field left ``None`` keeps its rows' values.

        Raises:
            ValueError: wrong shapes (more than ``N`` rows included), velocities for a static barrier, or (with
                ``check_values``) non-finite values or a size ``<= 0``, naming the argument.
        """
        super().update(centers, sizes, angles, velocities=velocities, mask=mask, t=t, check_values=check_values)

    def _value(self, x, d):
        local, _, half = self._frame(x, d)
        return box_signed_distance(local, half)

    def _gradient(self, x, d):
        local, R, half = self._frame(x, d)
        h, g = _box_gradient(local, half)
        return h, _world(g, R)


class EllipseObstacles(_Rotated):
    r"""Ellipses, ``h_j = a_j b_j (l_x^2 / a_j^2 + l_y^2 / b_j^2 - 1)`` with ``l = R(theta_j)^T (p - c_j(t))``.

    The zero set is exactly the ellipse of semi-axes ``(a_j, b_j)``; the factor ``a_j b_j`` makes a circle
    (``a = b = r``) give the circle barrier ``||p - c||^2 - r^2``. ``dh_j/dp = R(theta_j) (2 (b/a) l_x,
    2 (a/b) l_y)``.

    Args:
        centers: ``(N, 2)`` or ``(*batch, N, 2)`` centres ``c_j`` (at ``t = 0``).
        axes: same shape: semi-axes ``(a, b) > 0`` along the ellipse's own axes.
        angles: optional ``(*batch, N)`` rotations ``theta_j`` of the ``a`` axis (radians,
            counter-clockwise; default 0).
        velocities: optional, same shape as ``centers``: the ellipses translate at constant velocity.
        mask: optional bool ``(*batch, N)``: the real rows.

    Raises:
        ValueError: wrong shapes, non-finite values or a semi-axis ``<= 0`` (of a real row).

    Example:
        >>> ell = EllipseObstacles([[0.0, 0.0]], [[2.0, 1.0]])
        >>> ell(torch.tensor([[2.0, 0.0], [0.0, 2.0]]))
        tensor([[0.],
                [6.]])
    """

    _fields = {"axes": ("half_extents", (2,), 1.0, "positive"), "angles": ("angles", (), 1.0, None)}

    def __init__(self, centers, axes, angles=None, *, velocities=None, mask=None) -> None:
        super().__init__(centers, axes, angles, velocities=velocities, mask=mask, extents_name="axes", scale=1.0)

    @property
    def axes(self) -> torch.Tensor:
        """``(*batch, N, 2)`` semi-axes ``(a, b)`` (the buffer ``half_extents``)."""
        return self.half_extents

    def update(self, centers, axes=None, angles=None, *, velocities=None, mask=None, t=0.0,
               check_values: bool = False) -> None:
        """The ellipses observed at time ``t`` into the first ``M`` rows, in place (as
        :meth:`CircleObstacles.update <torch_mppi_cbf.cbf.barriers.CircleObstacles.update>`): ``centers (*batch, M, 2)``,
        optional semi-axes ``axes (*batch, M, 2)``, headings ``angles (*batch, M)``, ``velocities``, ``mask (*batch, M)``;
        a field left ``None`` keeps its rows' values.

        Raises:
            ValueError: wrong shapes (more than ``N`` rows included), velocities for a static barrier, or (with
                ``check_values``) non-finite values or a semi-axis ``<= 0``, naming the argument.
        """
        super().update(centers, axes, angles, velocities=velocities, mask=mask, t=t, check_values=check_values)

    def _value(self, x, d):
        local, _, ab = self._frame(x, d)
        return ((ab.flip(-1) / ab) * local.square()).sum(-1) - ab.prod(-1)  # (b/a) l_x^2 + (a/b) l_y^2 - a b

    def _gradient(self, x, d):
        local, R, ab = self._frame(x, d)
        wl = (ab.flip(-1) / ab) * local
        return (wl * local).sum(-1) - ab.prod(-1), _world(2.0 * wl, R)


def union(barriers) -> Barrier:
    """One barrier from several (rows stacked, :class:`~torch_mppi_cbf.cbf.barriers.BarrierUnion`); a single part
    is returned as it is.

    Raises:
        ValueError: as :class:`~torch_mppi_cbf.cbf.barriers.BarrierUnion`.

    Example:
        >>> u = union([Walls([[0.0, 1.0], [0.0, -1.0]], [[0.0, -1.0], [0.0, 1.0]]), BoxObstacles([[4.0, 0.0]], [[1.0, 1.0]])])
        >>> u.num_constraints, u(torch.tensor([1.0, 0.0])).tolist()
        (3, [1.0, 1.0, 2.5])
    """
    barriers = list(barriers)
    if len(barriers) == 1 and isinstance(barriers[0], Barrier):
        return barriers[0]
    return BarrierUnion(barriers)
