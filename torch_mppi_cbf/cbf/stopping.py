r"""Stopping-distance barriers: obstacle barriers of relative degree one for acceleration-controlled models.

A position barrier ``h(p)`` of a model whose control is an acceleration (:class:`~torch_mppi_cbf.dynamics.DoubleIntegrator2D`,
:class:`~torch_mppi_cbf.dynamics.DynamicUnicycle`, :class:`~torch_mppi_cbf.dynamics.KinematicBicycle` with
``speed_state=True``) has relative degree two and needs the high-order condition (``condition="hocbf"``), which
under bounded accelerations has no feasibility guarantee: the decay it asks for can exceed what the brakes
give. :class:`StoppingDistance` wraps any obstacle barrier (circles, ellipses, boxes, walls, static or moving,
or a :class:`~torch_mppi_cbf.cbf.barriers.BarrierUnion` of them) into the barrier of Wang, Ames and Egerstedt
(2017, "Safety barrier certificates for collision-free multirobot systems", IEEE T-RO), per obstacle ``j``

.. math::

    h_j(x, t) = s(d_j) + \dot d_j,\qquad
    s(d) = \sqrt{2 a (d + \epsilon)} - \sqrt{2 a \epsilon}\ (d \ge 0),\quad s(d) = \frac{a\,d}{\sqrt{2 a \epsilon}}\ (d < 0),

with ``a = a_max`` the braking acceleration, ``d_j = d_j(p - o_j(t))`` the clearance to obstacle ``j`` (below),
and the closing rate ``dot d_j = grad d_j . (f_p(x) - v_j)``: ``f_p = f(x)[:2]`` the position's velocity (the drift's
position rows) and ``v_j`` the obstacle's velocity. ``s`` is the speed from which braking at ``a`` stops within
``d`` (``sqrt(2 a d)``, regularised by ``epsilon`` so that its slope ``a / sqrt(2 a (d + eps))`` stays finite at contact,
and continued linearly, C^1, inside the obstacle): ``h_j >= 0`` says the approach ``-dot d_j`` is no faster than the
brakes can undo within the clearance. ``h`` depends on the velocity, so the acceleration enters ``L_g h``:
relative degree one, and the first-order conditions apply (``condition="continuous"`` or ``"discrete"``).

**Clearance.** The Euclidean (signed) distance for every shape: circles ``||p - o|| - r`` (the distance form,
not the wrapped barrier's ``||p - o||^2 - r^2``), walls and boxes their barriers' own signed distances, ellipses
the exact distance to the ellipse (nearest point by a grid of 16 angles and six safeguarded Newton steps, the
derivatives from the nearest point: the unit normal, and the curvature ``kappa / (1 + kappa d)`` along the
tangent). All have ``||grad d|| = 1`` and, outside the obstacle, a positive semi-definite Hessian (the distance to
a convex set is convex). Absent rows (``mask`` False) have the value :data:`~torch_mppi_cbf.cbf.barriers.PAD_VALUE`
and zero derivatives.

**Guarantee** (per obstacle row, for the continuous-time model with the obstacle at constant velocity; ``H`` the
Hessian of ``d``, ``w = f_p - v_j``): ``dh/dt = s'(d) dot d + grad d . dot f_p + w^T H w``.

* :class:`~torch_mppi_cbf.dynamics.DoubleIntegrator2D` with ``|u_i| <= a_max`` (a box) or ``||u|| <= a_max``:
  at every state with ``h_j >= 0`` the braking input ``u = a_max grad d_j`` (within both) gives
  ``dh_j/dt >= s'(d) h_j + a (1 - s / (s + sqrt(2 a eps))) >= 0``, so the CBF condition
  ``dh_j/dt >= -alpha h_j`` holds for every ``alpha > 0``: **the condition of one row is always feasible within
  the limits** (tested on random states), and ``{h_j >= 0}`` is forward invariant under it, which keeps
  ``d_j >= 0`` (``h_j >= 0`` implies ``dot d_j >= -s(d_j)``, which cannot take ``d_j`` below zero).
* :class:`~torch_mppi_cbf.dynamics.DynamicUnicycle` and :class:`~torch_mppi_cbf.dynamics.KinematicBicycle`
  (``speed_state=True``), ``|a| <= a_max``: braking acts along the heading only. The input ``a = a_max
  sign(grad d . e_theta)``, no turning (``omega = 0``, ``delta = 0``), gives ``d ddot = a_max |cos psi| + w^T H w``,
  ``psi`` the angle between the heading and ``grad d``, hence ``dh/dt >= -a_max (s / (s + sqrt(2 a eps)) - |cos psi|)``
  at ``h = 0``: the condition is feasible where the heading is along the clearance gradient (``|cos psi| = 1``:
  following a car in its lane, a head-on approach), and also wherever the approach is receding
  (``dot d >= 0``: coasting gives ``dh/dt >= 0``). It is **not guaranteed** for an oblique approach, where braking
  alone closes the normal gap at only ``a_max |cos psi|`` and the steering must help. For the bicycle with
  ``reference="center"`` the steering also turns the position's velocity (the slip angle ``beta``): ``f_p`` is the
  velocity at zero steering ``v e_theta``; the condition's rows are exact to first order (the model's
  linearisation around the nominal, :meth:`~torch_mppi_cbf.dynamics.KinematicBicycle.affine_parts`) and the
  braking input above (``delta = 0``, so ``beta = 0``) keeps its guarantee.
* Not guaranteed: several rows jointly (two obstacles can ask for opposite brakings), the condition over a whole
  Euler step (it is imposed at the step's start), obstacles that accelerate. ``a_max`` must not exceed the
  braking the action limits allow (the double integrator: the smallest bound of either channel; the unicycle and
  the bicycle: the acceleration channel's, in both directions); a smaller ``a_max`` is more conservative.

**Boxes by axes** (``boxes="axes"``). The Euclidean clearance of a box makes a car that passes beside it look
like an oblique approach: behind a slower car in the next lane the clearance to the box's corner shrinks at
almost the whole relative speed, and the row asks for a braking that the lateral gap makes unnecessary. Outside
a box is outside at least one of its two slabs, so per box ``j``, in its frame (``l = R_j^T (p - o_j)``, half
sizes ``(a_x, a_y)``, closing velocity ``R_j^T w``),

.. math::

    g_k = |l_k| - a_k,\qquad h_{j,k} = s_k(g_k) + \dot g_k\ (k = x, y),\qquad
    h_j = \frac{1}{\kappa}\left(\log\left(e^{\kappa h_{j,x}} + e^{\kappa h_{j,y}}\right) - \log 2\right),

``s_x`` with the braking ``a_max``, ``s_y`` with ``a_lat`` (the lateral braking that steering gives), ``kappa``
the ``sharpness``. ``h_j <= max_k h_{j,k}`` (the ``log 2`` shift), so ``h_j >= 0`` keeps one axis's stopping
condition: following a car in its slab (``g_y < 0``) it is the longitudinal stopping distance, beside it
(``g_y >= 0``) the lateral one, at the corner whichever holds. Inside the box (both gaps negative) ``h_j >= 0``
needs ``dot g_k >= |g_k| sqrt(a_k / (2 eps))`` on one axis: the states of the safe set in a box lie within
``dot g_k sqrt(2 eps / a_k)`` of a face they are leaving at ``dot g_k`` (0.06 s of that speed at ``eps = 0.01``,
``a = 5``), as for the Euclidean clearance (tested). Feasibility: each axis's barrier alone is as discussed
above (braking along ``x``; along ``y`` the steering's lateral acceleration, which a bicycle at speed ``v`` has up
to ``v^2 tan(delta_max) / L``, so ``a_lat`` beyond it at low speed is not guaranteed), but **not the joined row**:
the smooth maximum also weighs the axis that cannot be held, and for the double integrator there are states on
``h_j = 0`` near a box where no input within the limits keeps ``dh_j/dt >= 0`` (a 4 x 2 box, ``a = 2``: the best
rate -0.34, tested). ``h_j`` jumps across a
box's centre line ``l_k = 0`` outside the box (the gap's rate changes sign there), by an amount weighted by
``exp(kappa (s_k(-a_k) - h_{j,other}))``: negligible where ``s_k(-a_k) = -a_k sqrt(a_k / (2 eps))`` lies well
below the other axis's value (-7.9 m/s for a half size of 0.5 m at ``a = 5``, ``eps = 0.01``); keep the Euclidean
clearance for boxes thin along an axis. Boxes only; other shapes keep the Euclidean clearance.

**Collision semantics.** ``h_j < 0`` means "cannot stop in time", not a collision. :meth:`StoppingDistance.collision_values`
returns the wrapped obstacles' values, whose sign is the collision test; the controllers' indicator penalty
(:class:`~torch_mppi_cbf.costs.CollisionPenalty`) reads it, so ``collision_penalty`` penalises contact with the
obstacle itself. ``ctrl.last.safe_fraction`` reads ``h`` (the controller's safe set, a subset of the
collision-free one). Live obstacles: :meth:`StoppingDistance.update` (or the wrapped barrier's ``update``)
writes into the wrapped barrier's buffers, which this barrier reads at every call.
"""

from __future__ import annotations

import functools
import math

import torch

from ..dynamics import ControlAffineDynamics, DoubleIntegrator2D, DynamicUnicycle, KinematicBicycle
from .barriers import PAD_VALUE, Barrier, BarrierUnion, CircleObstacles, align, obstacle_version
from .shapes import BoxObstacles, EllipseObstacles, Walls, _box_gradient, ellipse_foot_angle

__all__ = ["BOX_CLEARANCES", "StoppingDistance", "clearance"]

BOX_CLEARANCES = ("distance", "axes")
SHARPNESS_MAX = 100.0


@functools.lru_cache(maxsize=16)
def _axes_braking(a_x: float, a_y: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``(a_x, a_y)`` as a tensor, built once per values, dtype and device (no host-to-device copy per call),
    with inference mode off (an inference tensor could not be saved for a later backward)."""
    with torch.inference_mode(False):
        return torch.tensor([a_x, a_y], dtype=dtype, device=device)

_SHAPES = (CircleObstacles, EllipseObstacles, BoxObstacles, Walls)
_GRID = 16
_NEWTON = 6


def _rotate_hessian(Hl: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    return R @ Hl @ R.mT


def _ellipse_nearest(local: torch.Tensor, ab: torch.Tensor) -> torch.Tensor:
    """Angle ``phi (..., N)`` of the nearest point ``(a cos phi, b sin phi)`` of the ellipse (detached), by a grid
    of :data:`_GRID` angles and :data:`_NEWTON` safeguarded Newton steps (as
    :func:`~torch_mppi_cbf.cbf.shapes.ellipse_signed_distance`, on a coarser grid: outside the ellipse the squared
    distance has one local minimum, the ellipse's evolute lying inside it; the test compares both to 1e-12 outside
    for aspect ratios up to 10)."""
    with torch.no_grad():
        return ellipse_foot_angle(local, ab, grid=_GRID, iters=_NEWTON)


def _ellipse_clearance(local, ab):
    """Signed distance, unit normal and Hessian (in the ellipse's frame) from the nearest point."""
    a, b = ab[..., 0], ab[..., 1]
    lx, ly = local[..., 0], local[..., 1]
    phi = _ellipse_nearest(local, ab)
    # one Newton step from the (detached) minimiser: the value is unchanged to first order and the angle's
    # derivative in the point is the implicit function's, so autograd through the clearance is exact
    c, s = phi.cos(), phi.sin()
    ex, ey = lx - a * c, ly - b * s
    f1 = ex * a * s - ey * b * c
    f2 = (a * s).square() + (b * c).square() + ex * a * c + ey * b * s
    phi = phi - f1 / torch.where(f2.detach() > 0, f2, 1.0)
    c, s = phi.cos(), phi.sin()
    normal = torch.stack((b * c, a * s), -1)  # outward normal at (a cos phi, b sin phi), |.| = sqrt(b^2 c^2 + a^2 s^2)
    speed = torch.linalg.vector_norm(normal, dim=-1)
    n = normal / speed.unsqueeze(-1)
    dist = ((local - torch.stack((a * c, b * s), -1)) * n).sum(-1)  # signed: along the outward normal
    kappa = (a * b) / speed.pow(3)
    t = torch.stack((-n[..., 1], n[..., 0]), -1)
    k = kappa / (1.0 + kappa * dist).clamp_min(1e-6)  # the distance's curvature at that distance
    H = (k[..., None, None] * t.unsqueeze(-1)) * t.unsqueeze(-2)
    return dist, n, H


def clearance(shape: Barrier, x: torch.Tensor, t=None):
    r"""The Euclidean clearance of the position ``x[..., :2]`` to the obstacles of ``shape`` (module docstring).

    Args:
        shape: :class:`~torch_mppi_cbf.cbf.barriers.CircleObstacles`, :class:`~torch_mppi_cbf.cbf.shapes.EllipseObstacles`,
            :class:`~torch_mppi_cbf.cbf.shapes.BoxObstacles` or :class:`~torch_mppi_cbf.cbf.shapes.Walls`.
        x: ``(..., n)`` states.
        t: time (as the barrier's).

    Returns:
        ``d (..., N)``, ``grad d (..., N, 2)``, its Hessian ``(..., N, 2, 2)`` (all with respect to the position;
        zero rows for absent obstacles, whose ``d`` is :data:`~torch_mppi_cbf.cbf.barriers.PAD_VALUE`) and the
        obstacles' velocities ``(..., N, 2)`` aligned with ``x`` (``None`` when static).

    Example:
        >>> d, g, H, v = clearance(CircleObstacles([[3.0, 4.0]], [1.0]), torch.tensor([0.0, 0.0]))
        >>> d, g
        (tensor([4.]), tensor([[-0.6000, -0.8000]]))
    """
    off = shape._offset(x, t)  # (..., N, 2): p - o_j(t)
    eye = torch.eye(2, dtype=off.dtype, device=off.device)
    if isinstance(shape, CircleObstacles):
        rho = torch.linalg.vector_norm(off, dim=-1).clamp_min(torch.finfo(off.dtype).tiny)
        n = off / rho.unsqueeze(-1)
        d = rho - align(shape.radii, x, shape._batch_dims, 1)
        H = (eye - n.unsqueeze(-1) * n.unsqueeze(-2)) / rho[..., None, None]
    elif isinstance(shape, Walls):
        n = shape._align(shape.normals, x, 2).expand(off.shape)
        d = (off * n).sum(-1)
        H = off.new_zeros(()).expand(*off.shape, 2)
    elif isinstance(shape, BoxObstacles):
        local, R, half = shape._frame(x, off)
        d, gl = _box_gradient(local, half)
        corner = ((local.abs() - half) > 0).all(-1)  # nearest point a corner: the distance to a point
        Hl = (eye - gl.unsqueeze(-1) * gl.unsqueeze(-2)) / d.clamp_min(torch.finfo(d.dtype).tiny)[..., None, None]
        Hl = torch.where(corner[..., None, None], Hl, 0.0)
        n = (R @ gl.unsqueeze(-1)).squeeze(-1)
        H = _rotate_hessian(Hl, R)
    elif isinstance(shape, EllipseObstacles):
        local, R, ab = shape._frame(x, off)
        d, nl, Hl = _ellipse_clearance(local, ab.expand(local.shape))
        n = (R @ nl.unsqueeze(-1)).squeeze(-1)
        H = _rotate_hessian(Hl, R)
    else:
        raise ValueError(f"obstacles: expected one of {[c.__name__ for c in _SHAPES]}, got {type(shape).__name__}")
    vo = None if shape.velocities is None else align(shape.velocities, x, shape._batch_dims, 2)
    if shape._padded:
        m = align(shape.mask, x, shape._batch_dims, 1)
        d = torch.where(m, d, PAD_VALUE)
        n = torch.where(m.unsqueeze(-1), n, 0.0)
        H = torch.where(m[..., None, None], H, 0.0)
    return d, n, H, vo


def _position_velocity(dynamics: ControlAffineDynamics, x: torch.Tensor):
    """``f_p = f(x)[:2] (..., 2)`` and ``df_p/dx (..., 2, n)``: closed forms for the library's models, else the
    model's ``f`` and :meth:`~torch_mppi_cbf.dynamics.ControlAffineDynamics.drift_jacobian`."""
    n = x.shape[-1]
    if isinstance(dynamics, DoubleIntegrator2D):
        J = torch.zeros(2, n, dtype=x.dtype, device=x.device)
        J[0, 2] = J[1, 3] = 1.0
        return x[..., 2:4], J.expand(*x.shape[:-1], 2, n)
    if isinstance(dynamics, (DynamicUnicycle, KinematicBicycle)):  # f_p = v e_theta (the bicycle at zero steering)
        th, v = x[..., 2], x[..., 3]
        c, s = th.cos(), th.sin()
        zero = torch.zeros_like(v)
        J = torch.stack((torch.stack((zero, zero, -v * s, c), -1), torch.stack((zero, zero, v * c, s), -1)), -2)
        return torch.stack((v * c, v * s), -1), J
    return dynamics.f(x)[..., :2], dynamics.drift_jacobian(x)[..., :2, :]


def _check_dynamics(dynamics) -> None:
    if not isinstance(dynamics, ControlAffineDynamics):
        raise ValueError(f"dynamics: expected a ControlAffineDynamics, got {type(dynamics).__name__}")
    name = type(dynamics).__name__
    if isinstance(dynamics, KinematicBicycle):
        if not dynamics.speed_state:
            raise ValueError(
                "dynamics: KinematicBicycle(speed_state=False) takes the speed as a control (relative degree one for "
                "position barriers); use the position barrier with condition='continuous', or speed_state=True")
        return  # reference="center": the steering enters the position through the slip (module docstring)
    if dynamics.position_relative_degree == 1:
        raise ValueError(
            f"dynamics: {name} controls the position's velocity directly (relative degree one for position "
            "barriers); use the position barrier with condition='continuous'")
    gen = torch.Generator().manual_seed(0)
    x = 3.0 * torch.randn(16, dynamics.state_dim, generator=gen, dtype=torch.get_default_dtype())
    with torch.no_grad():
        Gp = dynamics.G(x)[..., :2, :]
    if not bool(torch.isfinite(Gp).all()) or bool((Gp.abs() > 1e-9).any()):
        raise ValueError(
            f"dynamics: {name} has non-zero position rows of G (the control enters the position's velocity "
            "directly); the stopping-distance barrier needs a model whose control is an acceleration (G's first "
            "two rows zero)")


class StoppingDistance(Barrier):
    r"""Stopping-distance barrier ``h_j = s(d_j) + dot d_j`` around the obstacles of a position barrier (module docstring).

    Args:
        obstacles: the obstacles: :class:`~torch_mppi_cbf.cbf.barriers.CircleObstacles`,
            :class:`~torch_mppi_cbf.cbf.shapes.EllipseObstacles`, :class:`~torch_mppi_cbf.cbf.shapes.BoxObstacles`,
            :class:`~torch_mppi_cbf.cbf.shapes.Walls` (static or moving, with environment dimensions or padding),
            or a :class:`~torch_mppi_cbf.cbf.barriers.BarrierUnion` of them. Held, not copied: updates of its
            buffers (``obstacles.update(...)``) are seen at the next call.
        dynamics: the model whose position's velocity ``f(x)[:2]`` is the closing rate's (an
            acceleration-controlled one: the position rows of ``G`` zero, or
            :class:`~torch_mppi_cbf.dynamics.KinematicBicycle` with ``speed_state=True``).
        a_max: the braking acceleration ``a > 0`` the barrier assumes (at most what the action limits give).
        eps: ``epsilon > 0`` (m), the regularisation of ``sqrt(2 a d)`` at contact (default 0.01).
        boxes: the clearance to :class:`~torch_mppi_cbf.cbf.shapes.BoxObstacles`: ``"distance"`` (default, the
            Euclidean distance as for every shape) or ``"axes"``, per box the smooth maximum of one
            stopping-distance barrier per axis of the box (module docstring, "Boxes by axes"): a car beside the
            box (a lateral gap of a few centimetres, ``s_y(g_y) >= log 2 / k``) is safe whatever its speed along
            it. Other shapes keep the distance.
        a_lat: ``boxes="axes"``: the braking along the box's local ``y`` axis (its second size: across a car
            box given as (length, width)), which steering gives a car (default ``a_max``).
        sharpness: ``boxes="axes"``: ``k`` (s/m) of the smooth maximum, in ``(0, 100]`` (default 2).

    Raises:
        ValueError: ``a_max``, ``eps``, ``a_lat`` or ``sharpness`` not a finite float ``> 0`` (``sharpness`` above
            100), ``boxes`` not one of
            :data:`BOX_CLEARANCES`, ``obstacles`` not one of the shapes above, or a ``dynamics`` that is not
            acceleration-controlled, naming the argument.

    Example:
        >>> from torch_mppi_cbf.dynamics import DoubleIntegrator2D
        >>> bar = StoppingDistance(CircleObstacles([[3.0, 0.0]], [1.0]), DoubleIntegrator2D(), a_max=2.0, eps=1e-9)
        >>> bar(torch.tensor([0.0, 0.0, 2.0, 0.0]))  # d = 2, closing at 2 m/s: sqrt(2 * 2 * 2) - 2
        tensor([0.8284])
    """

    position_only = False

    def __init__(self, obstacles: Barrier, dynamics: ControlAffineDynamics, a_max: float, *, eps: float = 0.01,
                 boxes: str = "distance", a_lat: float | None = None, sharpness: float = 2.0) -> None:
        super().__init__()
        parts = list(obstacles.parts) if isinstance(obstacles, BarrierUnion) else [obstacles]
        for i, p in enumerate(parts):
            if not isinstance(p, _SHAPES):
                where = "obstacles" if not isinstance(obstacles, BarrierUnion) else f"obstacles.parts[{i}]"
                raise ValueError(
                    f"{where}: expected a position barrier of obstacles ({', '.join(c.__name__ for c in _SHAPES)}), "
                    f"got {type(p).__name__}")
        _check_dynamics(dynamics)
        if boxes not in BOX_CLEARANCES:
            raise ValueError(f"boxes: must be one of {BOX_CLEARANCES}, got {boxes!r}")
        a_lat = a_max if a_lat is None else a_lat
        for name, value in (("a_max", a_max), ("eps", eps), ("a_lat", a_lat), ("sharpness", sharpness)):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
            if not ok:
                raise ValueError(f"{name}: expected a finite float > 0, got {value!r}")
        if sharpness > SHARPNESS_MAX:
            raise ValueError(f"sharpness: expected at most {SHARPNESS_MAX:g} s/m (k h overflows beyond), got {sharpness!r}")
        self.obstacles = obstacles
        self.dynamics = dynamics
        self.a_max = float(a_max)
        self.eps = float(eps)
        self.boxes, self.a_lat, self.sharpness = boxes, float(a_lat), float(sharpness)
        self._parts = parts
        self._last_partial = None
        self.num_constraints = obstacles.num_constraints
        self.time_varying = obstacles.time_varying

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.obstacles.batch_shape

    def extra_repr(self) -> str:
        axes = f", boxes='axes', a_lat={self.a_lat}, sharpness={self.sharpness}" if self.boxes == "axes" else ""
        return super().extra_repr() + f", a_max={self.a_max}, eps={self.eps}{axes}"

    def update(self, *args, **kwargs) -> None:
        """The wrapped obstacles' ``update`` (:meth:`~torch_mppi_cbf.cbf.barriers.ObstacleRows.update`), in place."""
        self.obstacles.update(*args, **kwargs)

    def collision_values(self, x: torch.Tensor, t=None) -> torch.Tensor:
        """The wrapped obstacles' values ``(..., J)``: negative exactly in collision (the indicator penalty's test)."""
        return self.obstacles.collision_values(x, t)

    def _speed(self, d: torch.Tensor, a=None):
        """``s(d)`` and ``s'(d)`` at the braking ``a`` (a float, or a tensor broadcasting with ``d``; default ``a_max``)."""
        a = self.a_max if a is None else a
        root = math.sqrt(2.0 * a * self.eps) if isinstance(a, float) else (2.0 * a * self.eps).sqrt()
        inside = d < 0
        q = (2.0 * a * (d.clamp_min(0.0) + self.eps)).sqrt()
        s = torch.where(inside, (a / root) * d, q - root)
        ds = torch.where(inside, a / root, a / q)
        return s, ds

    def _box_axes(self, part, x, t, fp, Jfp, derivatives: bool):
        """``boxes="axes"``: ``h = smax_k(s_k(g_k) + dot g_k)`` over the box's two axes (class docstring)."""
        off = part._offset(x, t)
        local, R, half = part._frame(x, off)
        vo = None if part.velocities is None else align(part.velocities, x, part._batch_dims, 2)
        w = fp.unsqueeze(-2) if vo is None else fp.unsqueeze(-2) - vo  # (..., N, 2)
        sign = torch.ones_like(local).copysign(local)  # + at +0
        gap = local.abs() - half  # (..., N, 2): the slabs' signed gaps
        wl = (w.unsqueeze(-2) @ R).squeeze(-2)  # R^T w: the closing velocity in the box's frame
        sp, ds = self._speed(gap, _axes_braking(self.a_max, self.a_lat, x.dtype, x.device))
        ha = sp + sign * wl  # (..., N, 2)
        k = self.sharpness
        h = (torch.logsumexp(k * ha, -1) - math.log(2.0)) / k
        pad = ~align(part.mask, x, part._batch_dims, 1) if part._padded else None
        if pad is not None:
            h = torch.where(pad, PAD_VALUE, h)
        if not derivatives:
            return h, None, None
        weight = torch.softmax(k * ha, -1) * sign  # dh/dha_k times d|l_k|/dl_k
        gp = (R @ (weight * ds).unsqueeze(-1)).squeeze(-1)  # dh/dp (..., N, 2)
        gv = (R @ weight.unsqueeze(-1)).squeeze(-1)  # dh/dw: the closing velocity's weight
        dx = gv @ Jfp
        dx = dx + torch.cat((gp, gp.new_zeros(()).expand(*gp.shape[:-1], x.shape[-1] - 2)), -1)
        dt = None if vo is None else -(gp * vo).sum(-1)
        if pad is not None:
            dx = torch.where(pad.unsqueeze(-1), 0.0, dx)
            dt = None if dt is None else torch.where(pad, 0.0, dt)
        return h, dx, dt

    def _terms(self, x: torch.Tensor, t, derivatives: bool):
        fp, Jfp = _position_velocity(self.dynamics, x) if derivatives else (_position_velocity(self.dynamics, x)[0], None)
        out = []
        for part in self._parts:
            if self.boxes == "axes" and isinstance(part, BoxObstacles):
                out.append(self._box_axes(part, x, t, fp, Jfp, derivatives))
                continue
            d, g, H, vo = clearance(part, x, t)
            w = fp.unsqueeze(-2) if vo is None else fp.unsqueeze(-2) - vo  # (..., N, 2)
            s, ds = self._speed(d)
            h = s + (g * w).sum(-1)
            pad = (d >= PAD_VALUE) if part._padded else None
            if pad is not None:
                h = torch.where(pad, PAD_VALUE, h)
            if not derivatives:
                out.append((h, None, None))
                continue
            gp = ds.unsqueeze(-1) * g + (H @ w.unsqueeze(-1)).squeeze(-1)  # dh/dp (..., N, 2)
            dx = g @ Jfp  # the closing rate's dependence on the velocity states
            dx = dx + torch.cat((gp, gp.new_zeros(()).expand(*gp.shape[:-1], x.shape[-1] - 2)), -1)
            dt = None if vo is None else -(gp * vo).sum(-1)
            if pad is not None:
                dx = torch.where(pad.unsqueeze(-1), 0.0, dx)
                dt = None if dt is None else torch.where(pad, 0.0, dt)
            out.append((h, dx, dt))
        return out

    def forward(self, x: torch.Tensor, t=None) -> torch.Tensor:
        return torch.cat([h for h, _, _ in self._terms(x, t, False)], -1)

    def _all(self, x, t):
        terms = self._terms(x, t, True)
        h = torch.cat([o[0] for o in terms], -1)
        dh = torch.cat([o[1] for o in terms], -2)
        dts = [o[2] if o[2] is not None else o[0].new_zeros(()).expand(o[0].shape) for o in terms]
        return h, dh, torch.cat([d.expand(h_.shape) for d, (h_, _, _) in zip(dts, terms)], -1)

    def jacobian(self, x: torch.Tensor, t=None) -> tuple[torch.Tensor, torch.Tensor]:
        h, dh, ht = self._all(x, t)
        # the conditions of a model that is not control-affine ask for dh/dt next, at the same (x, t): kept for it
        self._last_partial = (x, t, obstacle_version(self.obstacles), ht) if self.time_varying else None
        return h, dh

    def partial_t(self, x: torch.Tensor, t=None) -> torch.Tensor:
        if not self.time_varying:
            return x.new_zeros(()).expand(*x.shape[:-1], self.num_constraints)
        last, self._last_partial = self._last_partial, None
        if last is not None and last[0] is x and last[1] is t and last[2] == obstacle_version(self.obstacles):
            return last[3]
        return self._all(x, t)[2]

    def lie_derivatives(self, x, dynamics, t=None):
        h, dh, ht = self._all(x, t)
        drift = (dh @ dynamics.f(x).unsqueeze(-1)).squeeze(-1)
        if self.time_varying:
            drift = drift + ht
        return h, drift, dh @ dynamics.G(x)
