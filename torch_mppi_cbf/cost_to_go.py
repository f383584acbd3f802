r"""A cost-to-go around obstacles: the geodesic distance to the goal on a grid (not in the paper).

The paper's running cost (eq. ``sim_cost_function``) measures the straight-line distance to the goal. Among
obstacles it has local minima: in front of a cluster that lies across the start-goal segment every way
round first leads away from the goal, and a sampling controller whose horizon does not reach past the
cluster stands still there (MPPI and MPPI-CBF alike; the public cluttered-field protocol's deadlocks,
``scripts/bench_protocol.py``). :class:`DistanceField` replaces that distance by the length of the shortest
path around the obstacles,

.. math::  d(p) = \min_{\gamma:\ p \to p_d} \int_\gamma w(\gamma(s))\, ds, \qquad
           w = 1 \text{ in free space}, \quad w = w_\mathrm{obs} \text{ inside an obstacle},

so a way round that is longer than the straight line but passes the obstacles costs less than standing in
front of them. With a ``clearance`` ``c_0 > 0`` a unit of path within ``c_0`` of an obstacle costs
``w = 1 + (w_obs - 1) (1 - c / c_0)^2`` at clearance ``c``: the shortest way then prefers a wide gap to a
tight one a controller with a chance margin cannot pass. Inside obstacles the path is not forbidden but ``w_obs`` times as expensive (default 100):
the field is finite everywhere (a goal walled in stays reachable in the cost; the controller's barrier, not
the cost, keeps the robot out), and inside an obstacle it falls towards the cheapest exit.

Computed once (:meth:`DistanceField.solve`) by Dijkstra's algorithm (``scipy.sparse.csgraph``) on a grid of
spacing ``resolution``, 16 neighbours per node (the 8 adjacent ones and the 8 knight moves), each edge costing
its length times Simpson's rule of ``w`` at its ends and its midpoint; the goal is joined to the corners of
its cell by their exact distances. Evaluated (:meth:`DistanceField.forward`) by bilinear interpolation
between nodes, differentiable in the position; outside the grid the value at the nearest grid point plus
the distance to it; within :data:`GOAL_CELLS` cells of the goal blended linearly in the distance into the
exact ``|p - p_d|`` (bilinear interpolation alone flattens the minimum there by up to about half a cell, and
a robot then circles the goal instead of reaching its tolerance).

Accuracy and guarantee (``c_0 = 0``): in free space a grid path along the 16 directions is at most ``1 / cos(13.28 deg) - 1
= 2.7 %`` longer than the straight segment it replaces (the widest angle between neighbouring directions is
``atan(1/2) = 26.57 deg``), plus ``O(resolution)`` where the path passes an obstacle's boundary. Every node
other than the goal's has a neighbour of smaller value (its predecessor on a shortest path), whatever
``c_0``: the field has no local minimum on the grid away from the goal, which is what removes the deadlocks
above.

Only obstacles given to :meth:`~DistanceField.solve` are seen: built from a scene
(:meth:`~torch_mppi_cbf.sim.scenarios.Scenario.cost` with ``goal_distance="geodesic"``), the static ones;
moving obstacles are left to the barrier.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
from torch import nn

from .costs import _positive_float

__all__ = ["DistanceField", "NEIGHBOURS", "MAX_NODES", "GOAL_CELLS"]

NEIGHBOURS = ((0, 1), (1, 0), (1, 1), (1, -1), (1, 2), (2, 1), (1, -2), (2, -1))
"""The grid's undirected edges as ``(row, column)`` steps: the 4 adjacent and diagonal ones and the 4
knight moves, each used in both directions (16 neighbours per node)."""

GOAL_CELLS = 2.0
"""Radius, in cells, of the blend into the exact distance around the goal (:meth:`DistanceField.forward`)."""

MAX_NODES = 4_000_000
"""The largest grid :meth:`DistanceField.solve` builds (nodes per field); a coarser ``resolution`` beyond."""


def _pair(name: str, value) -> torch.Tensor:
    v = torch.as_tensor(value, dtype=torch.float64)
    if v.shape != (2,) or not bool(torch.isfinite(v).all()):
        raise ValueError(f"{name}: expected 2 finite numbers [x, y], got {value!r}")
    return v


def _free_of(free) -> Callable[[torch.Tensor], torch.Tensor]:
    """``free`` as a function ``(..., 2) -> (...)`` that is ``>= 0`` in free space: a callable as given, or a
    :class:`~torch_mppi_cbf.cbf.barriers.Barrier` (its obstacles' least collision value at ``t = 0``)."""
    from .cbf.barriers import Barrier

    if isinstance(free, Barrier):
        return lambda p: free.collision_values(p.to(_dtype_of(free)), None).amin(-1).to(p.dtype)
    if not callable(free):
        raise ValueError(f"free: expected a callable (..., 2) -> (...) that is >= 0 in free space, or a Barrier; got {type(free).__name__}")
    return free


def _dtype_of(barrier) -> torch.dtype:
    """The dtype of a barrier's tensors (its first floating buffer; the default dtype if it has none)."""
    for b in barrier.buffers():
        if b.is_floating_point():
            return b.dtype
    return torch.get_default_dtype()


class DistanceField(nn.Module):
    r"""The geodesic distance to a goal around obstacles, tabulated on a grid (module docstring).

    Buffers: ``values`` ``(H, W)``, or ``(E, H, W)`` for one field per environment (:meth:`stack`), in the
    default dtype (float64 tables are kept in float64); ``origin`` ``(2,)``, the position of node ``(0, 0)``.
    Node ``(i, j)`` sits at ``origin + resolution (j, i)``: rows along ``y``, columns along ``x``.

    Args:
        values: the distances at the nodes, ``(H, W)`` or ``(E, H, W)``, ``H, W >= 2``, finite.
        origin: ``(2,)`` position of node ``(0, 0)``.
        resolution: the grid spacing (m), ``> 0``.
        goal: ``None`` or the goal, ``(2,)`` (``(E, 2)`` for ``(E, H, W)`` values): within :data:`GOAL_CELLS`
            cells of it the field blends into the exact distance (:meth:`solve` passes it).

    Example:
        >>> from torch_mppi_cbf.cbf.barriers import CircleObstacles
        >>> field = DistanceField.solve(CircleObstacles([[0.0, 0.0]], [1.0]), goal=(3.0, 0.0),
        ...                             lower=(-4.0, -3.0), upper=(4.0, 3.0), resolution=0.1)
        >>> straight, around = field(torch.tensor([[3.0, 2.0], [-3.0, 0.0]], dtype=torch.float64))
        >>> round(float(straight), 2)                    # free line of sight: the Euclidean distance
        2.0
        >>> exact = 2 * (8**0.5 + math.atan(8**-0.5))    # two tangents and the arc between them
        >>> 0 < float(around) - exact < 0.027 * exact
        True
    """

    def __init__(self, values, origin, resolution: float, goal=None) -> None:
        super().__init__()
        values = torch.as_tensor(values)
        if not values.is_floating_point():
            values = values.to(torch.get_default_dtype())
        if values.dim() not in (2, 3) or min(values.shape[-2:]) < 2 or values.shape[0] < 1:
            raise ValueError(f"values: expected a tensor of shape (H, W) or (E, H, W) with H, W >= 2, got shape {tuple(values.shape)}")
        if not bool(torch.isfinite(values).all()):
            raise ValueError("values: expected finite distances, got NaN or inf")
        self.register_buffer("values", values)
        self.register_buffer("origin", _pair("origin", origin).to(values.dtype))
        self.resolution = _positive_float("resolution", resolution)
        if goal is not None:
            goal = torch.as_tensor(goal, dtype=values.dtype)
            if goal.shape != (*values.shape[:-2], 2) or not bool(torch.isfinite(goal).all()):
                raise ValueError(f"goal: expected None or finite positions of shape {(*values.shape[:-2], 2)}, got {tuple(goal.shape)}")
        self.register_buffer("goal", goal)
        H, W = values.shape[-2:]
        self.register_buffer("_top", torch.tensor([W - 1.0, H - 1.0], dtype=values.dtype), persistent=False)
        self.register_buffer("_stride", torch.tensor([1, W]), persistent=False)
        self.register_buffer("_corners", torch.tensor([0, 1, W, W + 1]), persistent=False)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """``(E,)`` for one field per environment, else ``()``."""
        return tuple(self.values.shape[:-2])

    @property
    def grid_shape(self) -> tuple[int, int]:
        """``(H, W)``: rows (along ``y``) and columns (along ``x``)."""
        return tuple(self.values.shape[-2:])

    def extra_repr(self) -> str:
        batch = f", batch_shape={self.batch_shape}" if self.batch_shape else ""
        return f"grid_shape={self.grid_shape}, resolution={self.resolution}{batch}"

    @classmethod
    def solve(cls, free, goal, lower, upper, *, resolution: float = 0.1, obstacle_weight: float = 100.0,
              clearance: float = 0.0) -> DistanceField:
        r"""Tabulate the geodesic distance to ``goal`` over the box ``[lower, upper]``.

        Args:
            free: where the robot may be: a function of positions ``(..., 2) -> (...)`` that is ``>= 0`` in free
                space and negative inside obstacles (a clearance, a barrier value: only its sign is read), or a
                :class:`~torch_mppi_cbf.cbf.barriers.Barrier` (its obstacles' least
                :meth:`~torch_mppi_cbf.cbf.barriers.Barrier.collision_values` at ``t = 0``).
            goal: ``(2,)`` the goal position; inside ``[lower, upper]``.
            lower, upper: ``(2,)`` corners of the tabulated box (``lower < upper``).
            resolution: grid spacing (m), ``> 0``; at most :data:`MAX_NODES` nodes.
            obstacle_weight: ``w_obs >= 1``, the cost of a unit of path inside an obstacle.
            clearance: ``c_0 >= 0`` (m): within ``c_0`` of an obstacle a unit of path costs
                ``1 + (w_obs - 1) (1 - c / c_0)^2`` at clearance ``c`` (``free`` must then be a signed distance),
                so the shortest way prefers wide gaps to tight ones; 0 (default): free space costs 1 up to
                the obstacles' boundary.

        Raises:
            ValueError: naming the argument, for a goal outside the box, an empty box, a grid of more than
                :data:`MAX_NODES` nodes, a ``free`` that is not callable or returns a wrong shape or NaN.
        """
        import numpy as np
        import scipy.sparse as sp
        from scipy.sparse.csgraph import dijkstra

        fn = _free_of(free)
        goal, lower, upper = _pair("goal", goal), _pair("lower", lower), _pair("upper", upper)
        res = _positive_float("resolution", resolution)
        w_obs = _positive_float("obstacle_weight", obstacle_weight)
        c0 = _positive_float("clearance", clearance, allow_zero=True)
        if w_obs < 1:
            raise ValueError(f"obstacle_weight: expected a float >= 1, got {obstacle_weight!r}")
        if not bool((lower < upper).all()):
            raise ValueError(f"upper: expected upper > lower in both coordinates, got lower {lower.tolist()} and upper {upper.tolist()}")
        if not bool(((goal >= lower) & (goal <= upper)).all()):
            raise ValueError(f"goal: expected a position inside the box [lower, upper], got {goal.tolist()}")
        W, H = (int(math.ceil(float(n) - 1e-9)) + 1 for n in (upper - lower) / res)
        if H * W > MAX_NODES:
            raise ValueError(f"resolution: {res} m gives a grid of {H} x {W} nodes (at most {MAX_NODES}); choose a coarser one")

        # w at the nodes and the edges' midpoints: a grid of half the spacing, node (i, j) at (2i, 2j)
        ys, xs = (lower[k] + 0.5 * res * torch.arange(2 * n - 1, dtype=torch.float64) for k, n in ((1, H), (0, W)))
        half = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1)  # (2H-1, 2W-1, 2)
        value = fn(half)
        if not isinstance(value, torch.Tensor) or value.shape != half.shape[:-1]:
            got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(f"free: expected a tensor of shape {tuple(half.shape[:-1])} for positions {tuple(half.shape)}, got {got}")
        if bool(torch.isnan(value).any()):
            raise ValueError("free: returned NaN")
        value = value.detach().to(torch.float64)
        near = (1.0 - value / c0).clamp(0.0, 1.0).square() if c0 > 0 else torch.zeros_like(value)
        w = torch.where(value >= 0, 1.0 + (w_obs - 1.0) * near, w_obs).numpy()

        idx = np.arange(H * W).reshape(H, W)
        src, dst, cost = [], [], []
        for di, dj in NEIGHBOURS:
            i0, i1 = slice(0, H - di), slice(di, H)
            j0, j1 = (slice(0, W - dj), slice(dj, W)) if dj >= 0 else (slice(-dj, W), slice(0, W + dj))
            a, b = idx[i0, j0], idx[i1, j1]
            ia, ja = np.divmod(a, W)
            ends = w[2 * ia, 2 * ja] + w[2 * (ia + di), 2 * (ja + dj)]
            mid = w[2 * ia + di, 2 * ja + dj]
            src.append(a.ravel()), dst.append(b.ravel())
            cost.append((res * math.hypot(di, dj) * (ends + 4.0 * mid) / 6.0).ravel())
        # the goal: a node of its own joined to the corners of its cell by their exact distances
        g = ((goal - lower) / res).numpy()
        gj, gi = (min(int(math.floor(g[k])), n - 2) for k, n in ((0, W), (1, H)))
        for ci, cj in ((gi, gj), (gi + 1, gj), (gi, gj + 1), (gi + 1, gj + 1)):
            src.append(np.array([H * W])), dst.append(np.array([idx[ci, cj]]))
            corner = np.array([cj - g[0], ci - g[1]]) * res
            cost.append(np.array([max(float(np.hypot(*corner)) * w[2 * ci, 2 * cj], 1e-12)]))
        graph = sp.csr_matrix((np.concatenate(cost), (np.concatenate(src), np.concatenate(dst))), shape=(H * W + 1,) * 2)
        d = dijkstra(graph, directed=False, indices=H * W)[: H * W].reshape(H, W)
        return cls(torch.from_numpy(d).to(torch.get_default_dtype()), lower, res, goal)

    @classmethod
    def stack(cls, fields: Sequence[DistanceField]) -> DistanceField:
        """One field per environment, ``values (E, H, W)``, from ``E`` unbatched fields on the same grid.

        Raises:
            ValueError: no fields, a batched one, or fields on different grids (shape, origin, resolution).
        """
        if len(fields) == 0:
            raise ValueError("fields: expected at least one DistanceField")
        first = fields[0]
        for i, f in enumerate(fields):
            if not isinstance(f, DistanceField) or f.batch_shape:
                raise ValueError(f"fields[{i}]: expected an unbatched DistanceField")
            if f.grid_shape != first.grid_shape or f.resolution != first.resolution or not torch.equal(f.origin, first.origin):
                raise ValueError(f"fields[{i}]: on another grid than fields[0] (shape, origin and resolution must agree)")
        goals = [f.goal for f in fields]
        goal = None if any(g is None for g in goals) else torch.stack(goals)
        return cls(torch.stack([f.values for f in fields]), first.origin, first.resolution, goal)

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        r"""``d(p)``: positions ``(..., 2) -> (...)``; for one field per environment ``p (E, ..., 2)``.

        Bilinear between the nodes (differentiable in ``p``); outside the grid, the value at the nearest
        grid point plus the Euclidean distance to it; within :data:`GOAL_CELLS` cells of the goal (if given)
        ``lerp(|p - p_d|, d, |p - p_d| / (GOAL_CELLS resolution))``, exact at the goal. 35 tensor operations
        whatever the batch (the profiler's count; the straight-line cost is 10 in all).
        """
        g = (p - self.origin.to(p)) / self.resolution
        top = self._top.to(p)
        inside = torch.minimum(g.clamp_min(0.0), top)
        beyond = torch.linalg.vector_norm(g - inside, dim=-1) * self.resolution
        corner = torch.minimum(inside.detach().floor(), top - 1)
        fx, fy = (inside - corner).unbind(-1)
        base = (corner.long() * self._stride).sum(-1)  # node (i, j) -> i W + j
        index = base.unsqueeze(-1) + self._corners  # (..., 4): (i, j), (i, j + 1), (i + 1, j), (i + 1, j + 1)
        table = self.values.to(p.dtype).flatten(-2)
        if self.batch_shape:
            v = table.gather(1, index.reshape(index.shape[0], -1)).reshape(index.shape)
        else:
            v = table[index]
        v00, v01, v10, v11 = v.unbind(-1)
        d = torch.lerp(torch.lerp(v00, v01, fx), torch.lerp(v10, v11, fx), fy) + beyond
        if self.goal is None:
            return d
        goal = self.goal.to(p)
        if self.batch_shape:
            goal = goal.reshape(goal.shape[0], *([1] * (p.dim() - 2)), 2)
        exact = torch.linalg.vector_norm(p - goal, dim=-1)
        return torch.lerp(exact, d, (exact / (GOAL_CELLS * self.resolution)).clamp(max=1.0))
