r"""A robot body larger than a point: a footprint of discs, and the obstacle barriers of that body.

The obstacle barriers (:class:`~torch_mppi_cbf.cbf.barriers.CircleObstacles`, the shapes of
:mod:`torch_mppi_cbf.cbf.shapes`) keep the point ``p = x[..., :2]`` out of the obstacles. A body is a union of
``D`` discs fixed in the body frame (:class:`Footprint`): disc ``d`` has its centre ``o_d`` (body frame,
relative to the state's reference point) and its radius ``r_d``; at the state ``x`` with heading
``theta = x[..., heading_index]`` its centre is

.. math:: q_d(x) = p + R(\theta)\,o_d ,\qquad R(\theta) = \begin{pmatrix}\cos\theta & -\sin\theta\\ \sin\theta & \cos\theta\end{pmatrix}.

Disc ``d`` is clear of obstacle ``j`` iff ``q_d`` is clear of obstacle ``j`` grown by ``r_d`` (its Minkowski sum
with the disc), and :class:`BodyBarrier` has one row per obstacle ``j`` and disc ``d`` for that grown obstacle:

* circles (radius ``r_j``): ``h_jd = ||q_d - o_j||^2 - (r_j + r_d)^2``, exact (the grown circle is a circle);
* walls and boxes (``h_j`` the signed distance ``sd_j``): ``h_jd = sd_j(q_d) - r_d``, exact (the grown set is
  ``{sd_j <= r_d}``);
* ellipses: ``h_jd = sd_j(q_d) - r_d`` with the exact signed distance to the ellipse
  (:func:`ellipse_distance`), exact too. The ellipse barrier ``a b (l_x^2/a^2 + l_y^2/b^2 - 1)`` of
  :class:`~torch_mppi_cbf.cbf.shapes.EllipseObstacles` is not a distance, and growing the semi-axes to
  ``(a + r, b + r)`` is not conservative for an elongated ellipse: for ``a = 4, b = 1`` the point
  ``(3.842, 1.372)``, at distance 0.95 from the ellipse (along its normal at parametric angle 30 degrees),
  lies outside the ellipse of semi-axes ``(5, 2)`` (``(x/5)^2 + (y/2)^2 = 1.061``), so a disc of radius 1
  there overlaps the ellipse while the grown ellipse calls it clear (a test checks it).

So ``h_jd >= 0`` for every ``d`` implies the body (the union of the discs) does not meet obstacle ``j``; a
footprint that covers the real body (:meth:`Footprint.rectangle`) makes the rows conservative for it.
Absent rows (``mask`` False) stay absent (``h = PAD_VALUE``, zero derivatives); moving obstacles, live
updates (:meth:`~torch_mppi_cbf.cbf.barriers.ObstacleRows.update` of the wrapped barrier) and environment
dimensions work as for the wrapped barrier, whose buffers the rows read at every call.

**Derivatives** are analytic: ``dh_jd/dp = g_jd``, ``dh_jd/dtheta = g_jd^T R'(theta) o_d`` with ``g_jd`` the
obstacle barrier's gradient at ``q_d`` (``2 (q_d - o_j)`` for circles, the unit normal for the distances);
``dh/dt = -g_jd^T v_j`` for a moving obstacle. The heading makes the rows depend on more than the position,
so the position-only fast paths of the controllers (the circles' analytic high-order terms) do not apply:
``condition="hocbf"`` goes through autograd. For a model with relative degree two in position
(:class:`~torch_mppi_cbf.dynamics.DynamicUnicycle`), an off-centre disc's row has relative degree one in
the turn rate (``theta`` is driven by ``omega`` directly), which the high-order condition does not use: its
first step ``psi_1 = dh/dt + L_f h + alpha_1 h`` omits ``L_g h u``; with ``condition="hocbf"`` the rows are
a heuristic there, exact for discs centred at the reference point.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

from .barriers import Barrier, BarrierUnion, CircleObstacles, align, as_time, check_time_use
from .shapes import BoxObstacles, EllipseObstacles, PlanarShapes, Walls

__all__ = ["Footprint", "BodyBarrier", "ellipse_distance", "heading_index_of"]

_BISECTION_STEPS = 30
"""Bisection steps on the nearest point's parametric angle in ``[0, pi/2]`` (``pi/2 / 2^30 < 2e-9`` rad), then one
Newton step that also carries the implicit derivative."""


def ellipse_distance(local: torch.Tensor, axes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Exact signed distance to an axis-aligned ellipse centred at the origin, and its gradient.

    By symmetry the nearest boundary point of ``l`` lies in the quadrant of ``l``; with ``(x, y) = (|l_x|, |l_y|)``
    it is ``e(phi) = (a cos phi, b sin phi)``, ``phi`` in ``[0, pi/2]`` the root of
    ``f(phi) = a x sin phi - b y cos phi - (a^2 - b^2) sin phi cos phi`` (the derivative of
    ``||(x, y) - e(phi)||^2 / 2``), which is ``<= 0`` at 0, ``>= 0`` at ``pi/2`` and has one root in between for
    ``x, y > 0`` (Eberly, "Distance from a point to an ellipse": the foot point in the quadrant is unique):
    found by bisection, then one Newton step (differentiable: ``phi``'s derivative in ``l`` is the implicit
    one, so second derivatives through the gradient are right). The signed distance is
    ``((x, y) - e(phi))^T n(phi)`` with the outward unit normal ``n(phi) ~ (b cos phi, a sin phi)``, and its
    gradient in ``l`` is ``n(phi)`` with the signs of ``l`` restored.

    Args:
        local: ``(..., 2)`` points in the ellipse's frame.
        axes: ``(..., 2)`` semi-axes ``(a, b) > 0`` (broadcastable).

    Returns:
        ``sd (...)`` (negative inside) and ``d sd / d local (..., 2)``.

    Example:
        >>> sd, g = ellipse_distance(torch.tensor([[3.0, 0.0], [0.0, 0.0]]), torch.tensor([2.0, 1.0]))
        >>> sd, g.round(decimals=6)
        (tensor([ 1., -1.]), tensor([[1., 0.],
                [0., 1.]]))
    """
    local, axes = torch.broadcast_tensors(local, axes)
    a, b = axes[..., 0], axes[..., 1]
    x, y = local[..., 0].abs(), local[..., 1].abs()
    k = a * a - b * b

    def slope(phi):
        c, s = phi.cos(), phi.sin()
        return a * x * s - b * y * c - k * s * c, a * x * c + b * y * s - k * (c * c - s * s)

    with torch.no_grad():
        lo, hi = torch.zeros_like(x), torch.full_like(x, 0.5 * math.pi)
        for _ in range(_BISECTION_STEPS):  # fixed count: no host synchronisation
            mid = 0.5 * (lo + hi)
            left = slope(mid)[0] < 0  # the root lies right of mid
            lo, hi = torch.where(left, mid, lo), torch.where(left, hi, mid)
        phi0 = 0.5 * (lo + hi)
    f1, f2 = slope(phi0)
    phi = (phi0 - torch.where(f2 > 0, f1 / torch.where(f2 > 0, f2, 1.0), 0.0)).clamp(0.0, 0.5 * math.pi)
    c, s = phi.cos(), phi.sin()
    nx, ny = b * c, a * s
    norm = torch.hypot(nx, ny)
    nx, ny = nx / norm, ny / norm
    sd = (x - a * c) * nx + (y - b * s) * ny
    grad = torch.stack((nx.copysign(local[..., 0]), ny.copysign(local[..., 1])), -1)
    return sd, grad


def _tensor(name: str, value) -> torch.Tensor:
    try:
        return torch.as_tensor(value, dtype=torch.get_default_dtype())
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{name}: expected a tensor of numbers, got {type(value).__name__}") from err


def _positive(name: str, value) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not (ok and value > 0):
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    return float(value)


class Footprint:
    r"""A robot body as ``D`` discs fixed in the body frame: centres ``offsets (D, 2)``, radii ``radii (D,)``.

    The offsets are relative to the state's reference point (the position ``x[..., :2]``), along the body's
    axes (``+x`` forward, the heading; ``+y`` to the left). Build one with :meth:`discs`, :meth:`circle`
    or :meth:`rectangle`; use it with :class:`BodyBarrier`.

    Attributes:
        offsets: ``(D, 2)`` disc centres ``o_d``.
        radii: ``(D,)`` disc radii ``r_d > 0``.
        rectangle_shape: ``(length, width, cx, cy)`` for a footprint built by :meth:`rectangle` (the rectangle
            it covers), else ``None``.

    Example:
        >>> fp = Footprint.rectangle(1.0, 0.4, n_discs=3)
        >>> fp.offsets[:, 0], round(float(fp.radii[0]), 4)
        (tensor([-0.3333,  0.0000,  0.3333]), 0.2603)
    """

    def __init__(self, offsets, radii, *, rectangle_shape: tuple[float, float, float, float] | None = None) -> None:
        offsets = _tensor("offsets", offsets)
        radii = _tensor("radii", radii)
        if offsets.dim() != 2 or offsets.shape[-1] != 2 or offsets.shape[0] < 1:
            raise ValueError(f"offsets: expected shape (D, 2) with D >= 1, got {tuple(offsets.shape)}")
        if radii.shape != offsets.shape[:1]:
            raise ValueError(f"radii: expected shape ({offsets.shape[0]},) (one per offset), got {tuple(radii.shape)}")
        if not bool(torch.isfinite(offsets).all()):
            raise ValueError("offsets: expected finite values, got NaN or inf")
        if not bool(torch.isfinite(radii).all()):
            raise ValueError("radii: expected finite values, got NaN or inf")
        if not bool((radii > 0).all()):
            raise ValueError(f"radii: expected all > 0, got min {float(radii.min())}")
        self.offsets, self.radii, self.rectangle_shape = offsets, radii, rectangle_shape

    @classmethod
    def discs(cls, offsets, radii) -> "Footprint":
        """``D`` discs: centres ``offsets (D, 2)`` in the body frame, radii ``(D,)`` (a number: the same for all).

        Raises:
            ValueError: wrong shapes, non-finite values or a radius ``<= 0``, naming the argument.
        """
        offsets = _tensor("offsets", offsets)
        radii = _tensor("radii", radii)
        if radii.dim() == 0 and offsets.dim() == 2:
            radii = radii.expand(offsets.shape[:1]).clone()
        return cls(offsets, radii)

    @classmethod
    def circle(cls, radius: float) -> "Footprint":
        """One disc of ``radius`` centred at the reference point (rotation-free)."""
        return cls([[0.0, 0.0]], [_positive("radius", radius)])

    @classmethod
    def rectangle(cls, length: float, width: float, n_discs: int | None = None, center=(0.0, 0.0)) -> "Footprint":
        r"""A ``length x width`` rectangle (length along the heading), covered by ``n_discs`` equal discs.

        The cover: the rectangle is cut along its length into ``n`` cells of ``(length / n) x width``; disc ``i``
        is the circumscribed disc of cell ``i``, centred at ``(cx - length/2 + (i + 1/2) length / n, cy)`` with
        radius

        .. math:: r = \sqrt{(\mathrm{length} / 2n)^2 + (\mathrm{width} / 2)^2} ,

        so the union of the discs contains the rectangle (each cell lies in its disc), and no point of the
        cover is farther than ``r - min(length / 2n, width / 2)`` from the rectangle (a disc's farthest points
        from its cell are on the cell's axes). More discs fit tighter (``r -> width / 2``); ``n_discs = 1`` is
        the circumscribed disc, radius ``sqrt(length^2 + width^2) / 2``.

        Args:
            length: ``> 0``, along the body's ``x`` axis (forward).
            width: ``> 0``, along the body's ``y`` axis.
            n_discs: ``>= 1``; default ``ceil(length / width)`` (cells close to square).
            center: ``(cx, cy)``, the rectangle's centre in the body frame (e.g. ahead of a rear axle).

        Raises:
            ValueError: a non-positive or non-finite size, ``n_discs`` not a positive int, a bad ``center``.
        """
        length, width = _positive("length", length), _positive("width", width)
        if n_discs is None:
            n_discs = max(1, math.ceil(length / width - 1e-9))
        if not isinstance(n_discs, int) or isinstance(n_discs, bool) or n_discs < 1:
            raise ValueError(f"n_discs: expected a positive int, got {n_discs!r}")
        c = _tensor("center", center)
        if c.shape != (2,) or not bool(torch.isfinite(c).all()):
            raise ValueError(f"center: expected two finite numbers (cx, cy), got {center!r}")
        cx, cy = float(c[0]), float(c[1])
        cell = length / n_discs
        xs = [cx - 0.5 * length + (i + 0.5) * cell for i in range(n_discs)]
        r = math.hypot(0.5 * cell, 0.5 * width)
        return cls([[xi, cy] for xi in xs], [r] * n_discs, rectangle_shape=(length, width, cx, cy))

    @property
    def num_discs(self) -> int:
        """``D``."""
        return int(self.radii.shape[0])

    @property
    def rotation_free(self) -> bool:
        """Every disc is centred at the reference point: the body does not change with the heading."""
        return bool((self.offsets == 0).all())

    @property
    def bounding_radius(self) -> float:
        """``max_d ||o_d|| + r_d``: the radius of the smallest disc about the reference point holding the footprint."""
        return float((torch.linalg.vector_norm(self.offsets, dim=-1) + self.radii).max())

    def centers(self, x: torch.Tensor, heading_index: int | None) -> torch.Tensor:
        """The disc centres ``q_d = p + R(theta) o_d`` at states ``x (..., n)``: ``(..., D, 2)``."""
        o = self.offsets.to(x)
        p = x[..., None, :2]
        if heading_index is None:
            return p + o
        th = x[..., heading_index, None]
        c, s = th.cos(), th.sin()
        return p + torch.stack((c * o[:, 0] - s * o[:, 1], s * o[:, 0] + c * o[:, 1]), -1)

    def __repr__(self) -> str:
        if self.rectangle_shape is not None:
            L, W, cx, cy = self.rectangle_shape
            return f"Footprint.rectangle({L:g}, {W:g}, n_discs={self.num_discs}, center=({cx:g}, {cy:g}))"
        return f"Footprint.discs(offsets={self.offsets.tolist()}, radii={self.radii.tolist()})"


_HEADED = ("Unicycle", "DynamicUnicycle", "KinematicBicycle")
_HEADLESS = ("SingleIntegrator2D", "DoubleIntegrator2D")


def heading_index_of(dynamics) -> int | None:
    """The state index of the heading of a model of :mod:`torch_mppi_cbf.dynamics` (2 for the unicycles and the
    bicycle), ``None`` for the point models (the integrators: no heading).

    Raises:
        ValueError: another model (pass ``heading_index`` to :class:`BodyBarrier` yourself).
    """
    names = {c.__name__ for c in type(dynamics).__mro__}
    if names & set(_HEADED):
        return 2
    if names & set(_HEADLESS):
        return None
    raise ValueError(
        f"dynamics: {type(dynamics).__name__} is not one of the models with a known heading ({', '.join(_HEADED + _HEADLESS)}); "
        "build BodyBarrier(obstacles, footprint, heading_index=...) with the heading's state index"
    )


def _leaves(barrier: Barrier, name: str) -> list[Barrier]:
    """The obstacle barriers of ``barrier`` (a union's parts, recursively), or a ValueError naming ``name``."""
    if isinstance(barrier, BarrierUnion):
        return [leaf for i, part in enumerate(barrier.parts) for leaf in _leaves(part, f"{name}.parts[{i}]")]
    if isinstance(barrier, (CircleObstacles, Walls, BoxObstacles, EllipseObstacles)):
        return [barrier]
    raise ValueError(
        f"{name}: expected CircleObstacles, Walls, BoxObstacles, EllipseObstacles or a BarrierUnion of them, "
        f"got {type(barrier).__name__} (a footprint needs the obstacle's geometry, not only its h)"
    )


class BodyBarrier(Barrier):
    r"""The obstacle rows of a body (:class:`Footprint`) instead of a point (module docstring for the math).

    Row ``(j, d)`` keeps disc ``d`` of the footprint out of obstacle ``j`` of ``obstacles``: ``J D`` rows,
    ordered obstacle-major (row ``j D + d``), or with ``reduce="min"`` the ``J`` rows ``min_d h_jd`` (the
    derivatives of the minimising disc: an element of the Clarke gradient where two discs tie). Units: m^2 for
    circles, m for walls, boxes and ellipses (a distance).

    ``obstacles`` stays a submodule: its :meth:`~torch_mppi_cbf.cbf.barriers.ObstacleRows.update` reaches these
    rows, ``.to()``/``.double()`` move both, and :attr:`batch_shape`, :attr:`time_varying` and the mask are
    its.

    Args:
        obstacles: :class:`~torch_mppi_cbf.cbf.barriers.CircleObstacles`, :class:`~torch_mppi_cbf.cbf.shapes.Walls`,
            :class:`~torch_mppi_cbf.cbf.shapes.BoxObstacles`, :class:`~torch_mppi_cbf.cbf.shapes.EllipseObstacles`,
            or a :class:`~torch_mppi_cbf.cbf.barriers.BarrierUnion` of them.
        footprint: the body.
        heading_index: the state index of the heading ``theta`` (2 for the unicycles and the bicycle; see
            :func:`heading_index_of` and :meth:`for_model`), or ``None``: the footprint is not rotated (its axes
            stay the world's, for a model without heading).
        reduce: ``"none"`` (``J D`` rows) or ``"min"`` (``J`` rows).

    Raises:
        ValueError: an obstacle barrier of another kind, a footprint that is not a :class:`Footprint`, a
            ``heading_index`` that is not ``None`` or an int ``>= 2``, an unknown ``reduce``; at a call, states
            with no entry ``heading_index``.

    Example:
        >>> obs = CircleObstacles([[2.0, 0.0]], [0.5])
        >>> body = BodyBarrier(obs, Footprint.discs([[0.3, 0.0], [-0.3, 0.0]], 0.2))
        >>> body(torch.tensor([0.0, 0.0, 0.0]))  # discs at x = 0.3 and -0.3: 1.7^2 - 0.7^2, 2.3^2 - 0.7^2
        tensor([2.4000, 4.8000])
    """

    def __init__(self, obstacles: Barrier, footprint: Footprint, *, heading_index: int | None = 2,
                 reduce: str = "none") -> None:
        super().__init__()
        if not isinstance(obstacles, Barrier):
            raise ValueError(f"obstacles: expected a Barrier, got {type(obstacles).__name__}")
        leaves = _leaves(obstacles, "obstacles")
        check_time_use(obstacles, "obstacles")
        if not isinstance(footprint, Footprint):
            raise ValueError(f"footprint: expected a Footprint, got {type(footprint).__name__}")
        if heading_index is not None and (not isinstance(heading_index, int) or isinstance(heading_index, bool)
                                          or heading_index < 2):
            raise ValueError(f"heading_index: expected None or an int >= 2 (0 and 1 are the position), got {heading_index!r}")
        if reduce not in ("none", "min"):
            raise ValueError(f"reduce: must be one of ['min', 'none'], got {reduce!r}")
        self.obstacles = obstacles
        self._leaves = leaves  # plain list (the modules are registered through obstacles)
        self.footprint = footprint
        self.register_buffer("offsets", footprint.offsets.clone())
        self.register_buffer("disc_radii", footprint.radii.clone())
        self.heading_index = None if footprint.rotation_free else heading_index
        self.reduce = reduce
        self.num_discs = footprint.num_discs
        self.num_obstacles = obstacles.num_constraints
        self.num_constraints = self.num_obstacles * (1 if reduce == "min" else self.num_discs)
        self.time_varying = obstacles.time_varying

    @classmethod
    def for_model(cls, obstacles: Barrier, footprint: Footprint, dynamics, *, reduce: str = "none") -> "BodyBarrier":
        """The body rows for ``dynamics``' state: the heading index from :func:`heading_index_of`.

        Raises:
            ValueError: a model without heading (the integrators) and a footprint that is not rotation-free
                (its orientation would be undefined; build ``BodyBarrier(..., heading_index=None)`` to keep it
                unrotated), or a model of unknown heading.
        """
        index = heading_index_of(dynamics)
        if index is None and isinstance(footprint, Footprint) and not footprint.rotation_free:
            raise ValueError(
                f"footprint: {type(dynamics).__name__} has no heading, so a footprint with off-centre discs has no "
                "orientation; use a rotation-free footprint (Footprint.circle) or BodyBarrier(obstacles, footprint, "
                "heading_index=None) to keep it aligned with the world's axes"
            )
        return cls(obstacles, footprint, heading_index=index, reduce=reduce)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.obstacles.batch_shape

    @property
    def position_only(self) -> bool:
        """Without a heading (a rotation-free footprint or ``heading_index=None``) the rows depend on the position only."""
        return self.heading_index is None

    def _centres(self, x: torch.Tensor):
        """``q (..., D, 2)`` and ``dq/dtheta (..., D, 2)`` (``None`` without heading)."""
        o = self.offsets
        p = x[..., None, :2]
        if self.heading_index is None:
            return p + o, None
        if x.shape[-1] <= self.heading_index:
            raise ValueError(
                f"x: states of size {x.shape[-1]} have no heading at heading_index={self.heading_index}; "
                "build BodyBarrier with the heading's index (or heading_index=None for a model without heading)"
            )
        th = x[..., self.heading_index, None]
        c, s = th.cos(), th.sin()
        ox, oy = o[:, 0], o[:, 1]
        ro = torch.stack((c * ox - s * oy, s * ox + c * oy), -1)  # R(theta) o_d
        return p + ro, torch.stack((-ro[..., 1], ro[..., 0]), -1)  # d(R o)/dtheta = R' o = (-(R o)_y, (R o)_x)

    def _leaf_rows(self, leaf: Barrier, q: torch.Tensor, t, want_t: bool):
        """``h (..., D, J)``, ``dh/dq (..., D, J, 2)`` and ``dh/dt (..., D, J)`` (or ``None``) of one obstacle
        barrier at the disc centres ``q (..., D, 2)``, the disc radii added, absent rows masked."""
        r = self.disc_radii[:, None]  # (D, 1) against (..., D, J)
        d = leaf._offset(q, t)  # (..., D, J, 2): q - o_j(t)
        if isinstance(leaf, CircleObstacles):
            rj = align(leaf.radii, q, leaf._batch_dims, 1)
            h = d[..., 0].square() + d[..., 1].square() - (rj + r).square()
            g = 2.0 * d
        elif isinstance(leaf, EllipseObstacles):
            local, R, ab = leaf._frame(q, d)
            sd, gl = ellipse_distance(local, ab)
            h, g = sd - r, (R @ gl.unsqueeze(-1)).squeeze(-1)
        else:  # walls and boxes: signed distances
            sd, g = leaf._gradient(q, d)
            h = sd - r
        ht = None
        if want_t and leaf.velocities is not None:
            ht = -(g * align(leaf.velocities, q, leaf._batch_dims, 2)).sum(-1)
        elif want_t:
            ht = h.new_zeros(()).expand(h.shape)
        mask = leaf._pad if isinstance(leaf, CircleObstacles) else leaf._masked
        out = mask(q, h, g) if ht is None else mask(q, h, g, ht)
        return out if ht is not None else (*out, None)

    def _rows(self, x: torch.Tensor, t, *, grad: bool, want_t: bool = False):
        """``h (..., R)``, ``dh/dx (..., R, n)`` (if ``grad``) and ``dh/dt (..., R)`` (if ``want_t``)."""
        q, dq = self._centres(x)
        tt = as_time(t, x)
        tq = tt.unsqueeze(-1) if tt.dim() else tt  # the disc dimension of q
        parts = [self._leaf_rows(leaf, q, tq, want_t) for leaf in self._leaves]
        h = torch.cat([p[0] for p in parts], -1) if len(parts) > 1 else parts[0][0]  # (..., D, J)
        g = torch.cat([p[1] for p in parts], -2) if len(parts) > 1 else parts[0][1]  # (..., D, J, 2)
        ht = None
        if want_t:
            hts = [p[2].expand(p[0].shape) for p in parts]
            ht = torch.cat(hts, -1) if len(hts) > 1 else hts[0]
        dh = None
        if grad:
            n = x.shape[-1]
            cols = [g]
            if self.heading_index is not None:
                k = self.heading_index
                dth = (g * dq.unsqueeze(-2)).sum(-1, keepdim=True)  # (..., D, J, 1)
                zero = g.new_zeros(()).expand(*g.shape[:-1], 1)
                cols += [zero.expand(*g.shape[:-1], k - 2), dth, zero.expand(*g.shape[:-1], n - k - 1)]
            else:
                cols.append(g.new_zeros(()).expand(*g.shape[:-1], n - 2))
            dh = torch.cat(cols, -1)  # (..., D, J, n)
        lead = h.shape[:-2]
        if self.reduce == "min":
            idx = h.argmin(-2, keepdim=True)  # (..., 1, J): the binding disc per obstacle
            h_out = h.gather(-2, idx).squeeze(-2)
            if dh is not None:
                dh = dh.gather(-3, idx.unsqueeze(-1).expand(*idx.shape, dh.shape[-1])).squeeze(-3)
            if ht is not None:
                ht = ht.gather(-2, idx).squeeze(-2)
            return h_out, dh, ht
        R = self.num_constraints
        h = h.transpose(-1, -2).reshape(*lead, R)  # (..., J, D) -> obstacle-major rows
        if dh is not None:
            dh = dh.transpose(-2, -3).reshape(*lead, R, dh.shape[-1])
        if ht is not None:
            ht = ht.transpose(-1, -2).reshape(*lead, R)
        return h, dh, ht

    def forward(self, x: torch.Tensor, t=None) -> torch.Tensor:
        return self._rows(x, t, grad=False)[0]

    def jacobian(self, x: torch.Tensor, t=None) -> tuple[torch.Tensor, torch.Tensor]:
        h, dh, _ = self._rows(x, t, grad=True)
        return h, dh

    def partial_t(self, x: torch.Tensor, t=None) -> torch.Tensor:
        if not self.time_varying:
            return x.new_zeros(()).expand(*x.shape[:-1], self.num_constraints)
        return self._rows(x, t, grad=False, want_t=True)[2]

    def lie_derivatives(self, x, dynamics, t=None):
        h, dh, ht = self._rows(x, t, grad=True, want_t=self.time_varying)
        lfh = h.new_zeros(()).expand(h.shape) if dynamics.drift_free else (dh @ dynamics.f(x).unsqueeze(-1)).squeeze(-1)
        if ht is not None:
            lfh = lfh + ht
        return h, lfh, dh @ dynamics.G(x)

    def extra_repr(self) -> str:
        return (f"J={self.num_constraints} ({self.num_obstacles} obstacles x {self.num_discs} discs"
                f"{', min over discs' if self.reduce == 'min' else ''}), heading_index={self.heading_index}")
