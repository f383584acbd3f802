r"""Control barrier functions and their Lie derivatives (paper Sec. IV-B, Definition ``def:CBF``).

A barrier maps a state, and optionally a time, to ``J`` values ``h_j(x, t)``; the safe set is
``C(t) = {x : h_j(x, t) >= 0 for all j}``. For control-affine dynamics ``dx = (f + G u) dt`` the CBF
condition of the paper, with the time derivative a time-varying barrier adds, reads

.. math::

    \partial_t h_j(x, t) + L_f h_j(x, t) + L_g h_j(x, t)\,u \ge -\alpha\,h_j(x, t), \qquad
    L_f h = \nabla_x h^\top f,\quad L_g h = \nabla_x h^\top G .

The interface every barrier implements (one signature for static, moving and per-environment obstacles):

* ``h = barrier(x, t=None)``: ``x (..., n)`` -> ``(..., J)``. ``t`` is the time in seconds, ``None``
  (time 0), a float, or a tensor of shape ``()`` or broadcastable to ``x.shape[:-1]``. Static barriers
  ignore it.
* :meth:`Barrier.jacobian` ``(x, t)`` -> ``h (..., J)``, ``dh/dx (..., J, n)``;
  :meth:`Barrier.partial_t` ``(x, t)`` -> ``dh/dt (..., J)`` (zero unless :attr:`Barrier.time_varying`);
  :meth:`Barrier.lie_derivatives` ``(x, dynamics, t)`` -> ``h``, ``dh/dt + L_f h`` and ``L_g h (..., J, m)``.
  They default to autograd; analytic subclasses override them.
* Parameters may carry leading **environment dimensions** :attr:`Barrier.batch_shape` (for example a
  batch of ``E`` scenes with different obstacles, centres ``(E, N, 2)``): the leading dimensions of
  ``x`` then start with them, ``x (E, ..., n)``, and :func:`align` broadcasts a parameter over the
  dimensions in between.

**Live obstacles.** The obstacle barriers (:class:`CircleObstacles` and the shapes of
:mod:`torch_mppi_cbf.cbf.shapes`) hold ``N`` rows, fixed at construction (the capacity, :attr:`ObstacleRows.capacity`;
:meth:`ObstacleRows.with_capacity` builds them all absent), and take the obstacles observed at each control step
with :meth:`ObstacleRows.update`: positions, velocities, shapes and the mask are written in place into those
buffers (no new tensors, no host synchronisation), so every holder of the barrier (a controller's rows, its
collision penalty, its diagnostics) sees them. The stored fields have one naming across shapes: ``centers``
(the reference points), ``velocities``, ``mask``, ``t_obs``, and the shape's own (``radii``, ``half_extents``,
``angles``, ``normals``). **Time:** positions are given at the observation time ``t_obs`` (0 at construction);
a moving obstacle is at ``o_j(t) = o_j + v_j (t - t_obs)``, so a controller called ``ctrl(x, t)`` evaluates
horizon step ``k`` at ``o_j + v_j (t + k dt - t_obs)``.

:class:`CircleObstacles` (static or moving at constant velocity, optionally padded per environment) and
:class:`BarrierUnion` (rows of several barriers stacked) are defined here; walls, boxes and ellipses in
:mod:`torch_mppi_cbf.cbf.shapes`.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from ..dynamics import ControlAffineDynamics
from ..layout import from_columns
from ..local_grad import local_grad, ordinary
from ..signatures import arity, describe

__all__ = [
    "Barrier", "BarrierUnion", "CircleObstacles", "ObstacleRows", "align", "row_copies", "as_time", "check_time_use",
    "obstacle_version", "PAD_VALUE",
]

PAD_VALUE = 1e6
"""``h`` of a padding row (an absent obstacle of a per-environment batch): far from binding, zero gradient."""


def as_time(t, x: torch.Tensor) -> torch.Tensor:
    """``t`` (``None`` -> 0, float, or tensor) as a tensor in the dtype and on the device of ``x``.

    The result has shape ``()`` or the shape ``t`` had; it must broadcast against ``x.shape[:-1]``.
    """
    if t is None:
        return x.new_zeros(())
    return torch.as_tensor(t, dtype=x.dtype, device=x.device)


def _sqnorm(d: torch.Tensor) -> torch.Tensor:
    """``||d||^2`` over a last dimension of size 2 (a reduction over so short a dimension is several times
    slower on CPU than two multiplies)."""
    return torch.addcmul(d[..., 0].square(), d[..., 1], d[..., 1])


def position_rows_product(g: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """``g @ G[..., :2, :]``: gradients ``g (..., J, 2)`` in the position times the position rows of ``G (..., n, m)``,
    column by column as two multiply-adds over ``(..., J)``, in the rows' layout (:func:`~torch_mppi_cbf.layout.from_columns`:
    a batched product with an inner dimension of 2, or a broadcast into it, is several times slower on CPU)."""
    g0, g1 = g[..., 0], g[..., 1]
    return from_columns([torch.addcmul(g0 * G[..., None, 0, k], g1, G[..., None, 1, k]) for k in range(G.shape[-1])])


def dot2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(a * b).sum(-1)`` over a last dimension of size 2, as two multiplies (see :func:`_sqnorm`)."""
    return torch.addcmul(a[..., 0] * b[..., 0], a[..., 1], b[..., 1])


def row_copies(x: torch.Tensor, J: int) -> torch.Tensor:
    """``(..., n) -> (..., J, n)``: one copy of each state per barrier row, a view of ``x`` (no copy).

    The autograd Jacobians evaluate row ``j`` at copy ``j`` and take the diagonal of the ``(..., J, J)``
    result; the rows of a barrier depend on the state only through their own copy, so one backward pass of
    the rows' sum returns every row's gradient, ``(..., J, n)``, instead of ``J`` passes.
    """
    return x.unsqueeze(-2).expand(*x.shape[:-1], J, x.shape[-1])


def align(param: torch.Tensor, x: torch.Tensor, batch_dims: int, event_dims: int) -> torch.Tensor:
    """Broadcast a barrier parameter over the sample dimensions of ``x``.

    Args:
        param: ``(*batch, *event)`` with ``len(batch) == batch_dims`` (the barrier's environment
            dimensions) and ``len(event) == event_dims`` (e.g. ``(N, 2)`` for centres).
        x: ``(*batch, *extra, n)``: states whose leading dimensions start with the environment ones.
        batch_dims: number of environment dimensions of ``param``.
        event_dims: number of trailing dimensions that are the parameter's own.

    Returns:
        ``param`` viewed as ``(*batch, 1, ..., 1, *event)`` with one ``1`` per ``extra`` dimension.

    Raises:
        ValueError: ``x`` has fewer leading dimensions than the barrier's environment batch.
    """
    if batch_dims == 0:
        return param
    extra = x.dim() - 1 - batch_dims
    if extra < 0:
        raise ValueError(
            f"x: expected at least {batch_dims} leading environment dimension(s) {tuple(param.shape[:batch_dims])} "
            f"before the state dimension, got shape {tuple(x.shape)}"
        )
    shape = param.shape
    return param.reshape(*shape[:batch_dims], *([1] * extra), *shape[batch_dims:])


_TIMED_METHODS = (("forward", ("x",)), ("jacobian", ("x",)), ("partial_t", ("x",)), ("lie_derivatives", ("x", "dynamics")))
"""The barrier methods the library calls with a time, and the arguments ahead of it: ``forward(x, t)``, ...,
``lie_derivatives(x, dynamics, t)``."""


def _timed(fn, before: int, how: str):
    """``fn`` (a method taking the ``before`` arguments, and ``t`` as ``how`` says) as a method called
    ``(self, *before_args, t)``, with ``t`` positional or by keyword, default ``None``: ``how`` is
    ``"positional"`` (``fn`` needs ``t``), ``"keyword"`` (``fn`` takes ``t`` by keyword only) or ``"none"``
    (``fn`` takes no time: a time-invariant barrier; ``t`` is dropped)."""

    if how == "none":
        def method(self, *args, t=None):
            return fn(self, *args[:before])
    elif how == "keyword":
        def method(self, *args, t=None):
            return fn(self, *args[:before], t=args[before] if len(args) > before else t)
    else:
        def method(self, *args, t=None):
            return fn(self, *args[:before], args[before] if len(args) > before else t)

    method.__name__, method.__qualname__, method.__doc__ = fn.__name__, fn.__qualname__, fn.__doc__
    method.__module__ = fn.__module__
    return method


class Barrier(nn.Module):
    """Base class: ``forward(x, t=None) -> h (..., J)`` (module docstring for the interface).

    Subclasses implement :meth:`forward` and set :attr:`num_constraints` (and :attr:`time_varying` if ``h``
    depends on ``t``). The Jacobian, the time derivative and the Lie derivatives default to autograd
    (differentiable: under grad mode the graph is kept, so gradients flow through them to earlier
    states); analytic subclasses override them.

    A time-invariant barrier may write ``forward(self, x)`` (and ``jacobian(self, x)``, ...) without ``t``:
    the class adapts such methods when it is defined (the library's call ``barrier(x, t)`` then passes
    ``x`` only), and records them in :attr:`ignores_time`; such a barrier cannot be :attr:`time_varying`
    (:func:`check_time_use`). A method that needs more arguments than the library passes is refused when
    the barrier is built, with a ``ValueError`` saying what to write.
    """

    ignores_time: frozenset[str] = frozenset()
    """Methods of the class written without ``t`` (adapted: the library's time is dropped)."""
    _version: int = 0
    """Counts the in-place updates of the barrier's parameters (:meth:`ObstacleRows.update`)."""
    _signature_problem: str | None = None

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        ignored, problems = set(cls.ignores_time), []
        for name, before in _TIMED_METHODS:
            fn = cls.__dict__.get(name)
            a = None if fn is None or not callable(fn) else arity(fn, unbound=True)
            if a is None:
                continue
            n = len(before)
            how = ("positional" if a.required > n else None) if a.takes(n + 1) else (
                "keyword" if a.takes(n) and "t" in a.keywords else "none" if a.takes(n) else "refused")
            ignored.discard(name)
            if how == "refused":
                args = ", ".join(("self", *before))
                problems.append(
                    f"{describe(fn, f'{cls.__name__}.{name}')} does not take the library's call "
                    f"{name}({', '.join(before)}, t); write `def {name}({args}, t=None)`, or `def {name}({args})` "
                    "for a time-invariant barrier"
                )
            elif how is not None:
                setattr(cls, name, _timed(fn, n, how))
                if how == "none":
                    ignored.add(name)
        cls.ignores_time = frozenset(ignored)
        cls._signature_problem = "; ".join(problems) or None

    def __init__(self) -> None:
        if self._signature_problem is not None:
            raise ValueError(f"barrier: {self._signature_problem}")
        super().__init__()

    num_constraints: int
    time_varying: bool = False
    """``h`` depends on ``t`` (the CBF condition then carries ``dh/dt``)."""
    position_only: bool = False
    """``h`` depends on the state only through the position ``x[..., :2]`` (obstacles): its relative degree
    is then the model's ``position_relative_degree``, which the controllers check at construction."""

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading environment dimensions of the parameters (``()``: one scene for every state)."""
        return ()

    def forward(self, x: torch.Tensor, t=None) -> torch.Tensor:
        """``h(x, t)``: ``(..., n) -> (..., J)``."""
        raise NotImplementedError

    def jacobian(self, x: torch.Tensor, t=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``h(x, t)`` ``(..., J)`` and ``dh/dx`` ``(..., J, n)`` by autograd: one backward pass for all rows,
        row ``j`` evaluated at its own copy of the state (:func:`row_copies`)."""
        create_graph = torch.is_grad_enabled() and x.requires_grad
        J = self.num_constraints
        with local_grad():
            x, t = ordinary(x), ordinary(t)
            xg = x if x.requires_grad else x.detach().requires_grad_(True)
            xr = row_copies(xg, J)
            tr = t if not torch.is_tensor(t) or t.dim() == 0 else t.unsqueeze(-1)
            h = self(xr, tr).diagonal(dim1=-2, dim2=-1)  # (..., J): row j at copy j
            (dh,) = torch.autograd.grad(h.sum(), xr, create_graph=create_graph)
        if not create_graph:
            h, dh = h.detach(), dh.detach()
        return h, dh

    def partial_t(self, x: torch.Tensor, t=None) -> torch.Tensor:
        """``dh/dt (..., J)`` at fixed ``x``: zero for a static barrier, else by autograd, one backward pass for
        all rows: row ``j`` at its own copy of the time (``t`` broadcast to ``x.shape[:-1]``, then one copy per
        row)."""
        if not self.time_varying:
            return x.new_zeros(()).expand(*x.shape[:-1], self.num_constraints)
        J = self.num_constraints
        tt = as_time(t, x).expand(x.shape[:-1])
        create_graph = torch.is_grad_enabled() and (x.requires_grad or tt.requires_grad)
        with local_grad():
            x, tt = ordinary(x), ordinary(tt)
            # keep a caller's graph to t (the high-order CBF differentiates dh/dt again in t)
            tg = tt if tt.requires_grad else tt.detach().clone().requires_grad_(True)
            tr = tg.unsqueeze(-1).expand(*tg.shape, J)
            h = self(x.unsqueeze(-2), tr).diagonal(dim1=-2, dim2=-1)
            (out,) = torch.autograd.grad(h.sum(), tr, create_graph=create_graph)
        return out if create_graph else out.detach()

    def lie_derivatives(
        self, x: torch.Tensor, dynamics: ControlAffineDynamics, t=None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``h (..., J)``, the drift term ``dh/dt + L_f h (..., J)`` and ``L_g h (..., J, m)`` at ``x (..., n)``."""
        h, dh = self.jacobian(x, t)
        lfh = (dh @ dynamics.f(x).unsqueeze(-1)).squeeze(-1)
        if self.time_varying:
            lfh = lfh + self.partial_t(x, t)
        lgh = dh @ dynamics.G(x)
        return h, lfh, lgh

    def collision_values(self, x: torch.Tensor, t=None) -> torch.Tensor:
        """Values ``(..., J)`` whose sign is the collision test (negative: in collision), read by the indicator
        penalty (:class:`~torch_mppi_cbf.costs.CollisionPenalty`): ``h`` itself here; a barrier whose safe set is
        smaller than the collision-free one (:class:`~torch_mppi_cbf.cbf.stopping.StoppingDistance`) returns its
        obstacles' values."""
        return self(x, t)

    def extra_repr(self) -> str:
        moving = ", time-varying" if self.time_varying else ""
        batch = f", batch_shape={self.batch_shape}" if self.batch_shape else ""
        return f"J={self.num_constraints}{moving}{batch}"


def check_time_use(barrier: Barrier, name: str = "barrier") -> Barrier:
    """``barrier``, unless it is :attr:`~Barrier.time_varying` while a method the library calls with the time
    was written without ``t`` (:attr:`~Barrier.ignores_time`): then a ``ValueError`` naming ``name`` (its
    ``dh/dt`` would be computed from a function that ignores the time)."""
    if barrier.time_varying and barrier.ignores_time:
        cls = type(barrier).__name__
        names = ", ".join(sorted(barrier.ignores_time))
        raise ValueError(
            f"{name}: {cls} is time_varying but {cls}.{names} take(s) no time t; write `def forward(self, x, t=None)` "
            "for a moving barrier, or leave time_varying False for a time-invariant one"
        )
    return barrier


def _tensor(name: str, value, dtype: torch.dtype) -> torch.Tensor:
    try:
        t = torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{name}: expected a tensor of numbers, got {type(value).__name__}") from err
    return t


def obstacle_version(barrier: nn.Module) -> int:
    """The number of in-place updates (:meth:`ObstacleRows.update`) of ``barrier`` and its parts so far: a
    holder of the barrier compares it to tell whether the obstacles changed since it read them."""
    return sum(getattr(m, "_version", 0) for m in barrier.modules())


def _rows_tensor(name: str, value, ref: torch.Tensor, dtype=None) -> torch.Tensor:
    """``value`` as a tensor in ``ref``'s dtype (or ``dtype``) and on its device (no copy where it already is)."""
    try:
        return torch.as_tensor(value, dtype=ref.dtype if dtype is None else dtype, device=ref.device)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{name}: expected a tensor of numbers, got {type(value).__name__}") from err


class ObstacleRows:
    r"""Fixed-capacity obstacle rows updated in place (a mixin of the obstacle barriers).

    The barrier holds ``N`` rows (its :attr:`capacity`) in buffers: ``centers (*batch, N, 2)``, the shape's
    own fields (:attr:`_fields`), ``velocities`` (moving obstacles), ``mask (*batch, N)`` (the present rows) and
    ``t_obs`` (``batch_shape``: the time at which ``centers`` were observed). A moving obstacle is at
    ``o_j(t) = o_j + v_j (t - t_obs)``. An absent row (``mask`` False) has ``h = PAD_VALUE`` and zero
    derivatives: a CBF row ``0 >= b`` with ``b`` far below zero (never binding), nothing in a collision
    penalty or a safety count.
    """

    _fields: dict = {}
    """``argument -> (buffer, event shape, scale, check)``: the shape's own per-row fields :meth:`update` takes
    (``check``: ``"positive"``, ``"nonzero"`` or ``None``, applied with ``check_values=True``)."""
    _positions = "centers"
    """The name of the positions argument of :meth:`update` (``points`` for walls)."""

    @property
    def capacity(self) -> int:
        """``N``, the number of rows fixed at construction (present or absent)."""
        return self.num_constraints

    @classmethod
    def _placeholders(cls, rows: tuple[int, ...]) -> tuple:
        """Valid values of the shape's positional arguments for ``rows`` absent rows."""
        raise NotImplementedError

    @classmethod
    def with_capacity(cls, capacity: int, *, moving: bool = False, batch_shape: tuple[int, ...] = ()):
        """A barrier of ``capacity`` rows, all absent (``mask`` False), to be filled by :meth:`update`.

        Args:
            capacity: ``N >= 1``, the most obstacles it will hold.
            moving: hold velocities (a time-varying barrier; ``update(..., velocities=...)``).
            batch_shape: leading environment dimensions (e.g. ``(E,)``).

        Raises:
            ValueError: ``capacity`` not a positive int, or ``batch_shape`` not a tuple of positive ints.

        Example:
            >>> obs = CircleObstacles.with_capacity(4, moving=True)
            >>> obs.update([[2.0, 0.0]], [0.5], velocities=[[-1.0, 0.0]], t=1.0)
            >>> obs(torch.tensor([0.0, 0.0]), t=2.0)  # the obstacle at (1, 0); rows 1..3 absent
            tensor([7.5000e-01, 1.0000e+06, 1.0000e+06, 1.0000e+06])
        """
        if not isinstance(capacity, int) or isinstance(capacity, bool) or capacity < 1:
            raise ValueError(f"capacity: expected a positive int, got {capacity!r}")
        if not isinstance(moving, bool):
            raise ValueError(f"moving: expected a bool, got {moving!r}")
        batch = tuple(batch_shape) if isinstance(batch_shape, (tuple, list, torch.Size)) else None
        if batch is None or not all(isinstance(b, int) and not isinstance(b, bool) and b >= 1 for b in batch):
            raise ValueError(f"batch_shape: expected a tuple of positive ints, got {batch_shape!r}")
        rows = (*batch, capacity)
        return cls(torch.zeros(*rows, 2), *cls._placeholders(rows), velocities=torch.zeros(*rows, 2) if moving else None,
                   mask=torch.zeros(rows, dtype=torch.bool))

    def _init_rows(self) -> None:
        """The observation time buffer (0: positions at ``t = 0``); called by the constructors."""
        self.register_buffer("t_obs", torch.zeros(self.centers.shape[: self._batch_dims], dtype=self.centers.dtype))

    def _obs_time(self, t, x: torch.Tensor) -> torch.Tensor:
        """``t - t_obs``, shaped for the offsets of ``x`` (``()`` or with two trailing ones)."""
        tt = as_time(t, x) - align(self.t_obs, x, self._batch_dims, 0)
        return tt.reshape(*tt.shape, 1, 1) if tt.dim() else tt

    def update(self, *args, **kwargs) -> None:
        raise NotImplementedError

    def _write(self, positions, fields: dict, velocities, mask, t, check_values: bool) -> None:
        """Validate everything, then write it into the buffers (:meth:`update` of the subclasses)."""
        name, bd, N, batch = self._positions, self._batch_dims, self.capacity, self.batch_shape
        ref = self.centers
        p = _rows_tensor(name, positions, ref)
        if p.dim() != bd + 2 or tuple(p.shape[:bd]) != batch or p.shape[-1] != 2:
            want = ", ".join([*map(str, batch), "M", "2"])
            raise ValueError(f"{name}: expected shape ({want}) with M <= {N} obstacles, got {tuple(p.shape)}")
        M = p.shape[-2]
        if M > N:
            raise ValueError(
                f"{name}: {M} obstacles exceed the capacity N = {N} of this barrier (fixed at construction; "
                f"build it with with_capacity({M}) or more), got shape {tuple(p.shape)}"
            )
        rows = (*batch, M)
        staged = [(name, self.centers, p, None)]
        if velocities is not None:
            if self.velocities is None:
                raise ValueError(
                    "velocities: this barrier was built static (velocities=None); build it with velocities "
                    "(with_capacity(..., moving=True)) to update them"
                )
            v = _rows_tensor("velocities", velocities, ref)
            if v.shape != p.shape:
                raise ValueError(f"velocities: expected shape {tuple(p.shape)} (as {name}), got {tuple(v.shape)}")
            staged.append(("velocities", self.velocities, v, None))
        for arg, value in fields.items():
            if value is None:
                continue
            buffer, event, scale, check = self._fields[arg]
            v = _rows_tensor(arg, value, ref)
            if v.shape != (*rows, *event):
                raise ValueError(f"{arg}: expected shape {(*rows, *event)} (one per row of {name}), got {tuple(v.shape)}")
            staged.append((arg, getattr(self, buffer), v if scale == 1.0 else scale * v, check))
        present = None
        if mask is not None:
            try:
                present = torch.as_tensor(mask, device=ref.device)
            except (TypeError, ValueError, RuntimeError) as err:
                raise ValueError(f"mask: expected a bool tensor of shape {rows}, got {type(mask).__name__}") from err
            if present.dtype != torch.bool or present.shape != rows:
                raise ValueError(f"mask: expected a bool tensor of shape {rows}, got {present.dtype} {tuple(present.shape)}")
        tt = _rows_tensor("t", 0.0 if t is None else t, ref)
        if tt.shape not in ((), batch):
            raise ValueError(f"t: expected a number or a tensor of shape () or {batch}, got shape {tuple(tt.shape)}")
        if check_values:  # one host synchronisation per check
            keep = torch.ones(rows, dtype=torch.bool, device=ref.device) if present is None else present
            for arg, _, v, check in staged:
                m = keep.reshape(*rows, *([1] * (v.dim() - len(rows))))
                if not bool((torch.isfinite(v) | ~m).all()):
                    raise ValueError(f"{arg}: expected finite values, got NaN or inf")
                if check == "positive" and not bool(((v > 0) | ~m).all()):
                    raise ValueError(f"{arg}: expected all > 0 (of the present rows), got min {float(v[keep].min())}")
                if check == "nonzero" and not bool(((v != 0).any(-1, keepdim=True) | ~m).all()):
                    raise ValueError(f"{arg}: expected non-zero vectors, got a zero vector")
            if not bool(torch.isfinite(tt).all()):
                raise ValueError("t: expected a finite time, got NaN or inf")
        with torch.no_grad():
            for arg, buffer, v, _ in staged:
                buffer.narrow(bd, 0, M).copy_(self._prepare(arg, v))
            if present is None:
                self.mask.narrow(bd, 0, M).fill_(True)
            else:
                self.mask.narrow(bd, 0, M).copy_(present)
            self.mask.narrow(bd, M, N - M).fill_(False)
            self.t_obs.copy_(tt.expand(batch))
        # Python state only (no sync): the mask is applied at every call from now on unless all rows are present
        self._padded = M < N or present is not None
        self._version += 1

    def _prepare(self, arg: str, value: torch.Tensor) -> torch.Tensor:
        """A field's value as stored (the identity; walls normalise their normals)."""
        return value


class CircleObstacles(ObstacleRows, Barrier):
    r"""Circular obstacles, ``h_j(x, t) = ||p - o_j(t)||^2 - r_j^2`` (paper Sec. V-B, V-C), ``p = x[..., :2]``.

    Static (``o_j(t) = o_j``) or moving at constant velocity, ``o_j(t) = o_j + v_j t`` (then
    ``dh_j/dt = -2 (p - o_j(t))^T v_j``). Derivatives are analytic: ``dh_j/dp = 2 (p - o_j(t))``, zero for
    the other state coordinates.

    Centres may carry environment dimensions (``(E, N, 2)``, radii ``(E, N)``): a batch of ``E`` scenes,
    with states ``(E, ..., n)``. Scenes with fewer obstacles are padded with ``mask`` False; a padding
    row has the constant value :data:`PAD_VALUE` and zero derivatives, so it never binds.

    Args:
        centers: ``(N, 2)`` or ``(*batch, N, 2)`` obstacle centres ``o_j`` (at ``t = 0``).
        radii: ``(N,)`` or ``(*batch, N)`` radii ``r_j > 0``.
        velocities: optional, same shape as ``centers``: constant velocities ``v_j`` (a time-varying
            barrier).
        mask: optional bool, same shape as ``radii``: which rows are real obstacles (default all).

    The rows are a fixed capacity: :meth:`update` writes the obstacles observed at a control step into them
    (fewer than ``N``, the rest absent), :meth:`~ObstacleRows.with_capacity` builds them empty; positions
    are at the observation time ``t_obs`` (0 here), ``o_j(t) = o_j + v_j (t - t_obs)``.

    Raises:
        ValueError: wrong shapes, non-finite values or a radius ``<= 0`` (of a real row).

    Example:
        >>> obs = CircleObstacles(torch.tensor([[2.2, 2.0]]), torch.tensor([0.5]))
        >>> obs(torch.tensor([2.2, 1.0, 0.0]))
        tensor([0.7500])
        >>> moving = CircleObstacles([[0.0, 0.0]], [0.5], velocities=[[1.0, 0.0]])
        >>> moving(torch.tensor([2.0, 0.0]), t=1.0)
        tensor([0.7500])
    """

    position_only = True
    _fields = {"radii": ("radii", (), 1.0, "positive")}

    def __init__(self, centers, radii, *, velocities=None, mask=None) -> None:
        super().__init__()
        dtype = torch.get_default_dtype()
        centers = _tensor("centers", centers, dtype)
        radii = _tensor("radii", radii, dtype)
        if centers.dim() < 2 or centers.shape[-1] != 2 or centers.shape[-2] < 1:
            raise ValueError(f"centers: expected shape (N, 2) or (*batch, N, 2) with N >= 1, got {tuple(centers.shape)}")
        if radii.shape != centers.shape[:-1]:
            raise ValueError(f"radii: expected shape {tuple(centers.shape[:-1])}, got {tuple(radii.shape)}")
        if mask is None:
            mask = torch.ones(radii.shape, dtype=torch.bool)
        else:
            mask = torch.as_tensor(mask)
            if mask.dtype != torch.bool or mask.shape != radii.shape:
                raise ValueError(f"mask: expected a bool tensor of shape {tuple(radii.shape)}, got {mask.dtype} {tuple(mask.shape)}")
        if velocities is not None:
            velocities = _tensor("velocities", velocities, dtype)
            if velocities.shape != centers.shape:
                raise ValueError(f"velocities: expected shape {tuple(centers.shape)}, got {tuple(velocities.shape)}")
            if not bool(torch.isfinite(velocities).all()):
                raise ValueError("velocities: expected finite values, got NaN or inf")
        if not (bool(torch.isfinite(centers).all()) and bool(torch.isfinite(radii).all())):
            raise ValueError("centers, radii: expected finite values, got NaN or inf")
        if not bool((radii[mask] > 0).all()):
            raise ValueError(f"radii: expected all > 0, got min {float(radii[mask].min())}")
        self.register_buffer("centers", centers)
        self.register_buffer("radii", torch.where(mask, radii, 1.0))
        self.register_buffer("mask", mask)
        self.register_buffer("velocities", velocities)
        self.time_varying = velocities is not None
        self._padded = not bool(mask.all())
        self.num_constraints = int(centers.shape[-2])
        self._batch_dims = centers.dim() - 2
        self._init_rows()

    @classmethod
    def _placeholders(cls, rows):
        return (torch.ones(rows),)

    def update(self, centers, radii=None, *, velocities=None, mask=None, t=0.0, check_values: bool = False) -> None:
        r"""Write the obstacles observed at time ``t`` into the first ``M`` rows, in place; rows ``M..N-1`` absent.

        No new tensors and no host synchronisation (unless ``check_values``): a controller holding this
        barrier sees the update in its rows, its collision penalty and its diagnostics at its next call.
        A field left ``None`` keeps the values its rows hold (e.g. constant radii).

        Args:
            centers: ``(*batch, M, 2)`` positions at time ``t``, ``M <= N`` (:attr:`~ObstacleRows.capacity`).
            radii: optional ``(*batch, M)`` radii.
            velocities: optional ``(*batch, M, 2)`` velocities (only for a barrier built moving).
            mask: optional bool ``(*batch, M)``: which of the ``M`` rows are present (default all).
            t: the observation time (a number, or a tensor ``()`` or ``batch_shape``; default 0): a
                controller called ``ctrl(x, t')`` places obstacle ``j`` at ``o_j + v_j (t' + k dt - t)``.
            check_values: also check that the values are finite and the radii of the present rows positive
                (a host synchronisation).

        Raises:
            ValueError: a shape other than the ones above (more than ``N`` rows included), velocities for a
                static barrier, or (with ``check_values``) a non-finite value or a radius ``<= 0``, naming the
                argument.
        """
        self._write(centers, {"radii": radii}, velocities, mask, t, check_values)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.centers.shape[: self._batch_dims])

    def _offset(self, x: torch.Tensor, t) -> torch.Tensor:
        """``p - o_j(t)``: ``(..., J, 2)``, in the rows' layout (:func:`~torch_mppi_cbf.layout.from_columns`)."""
        return from_columns(self._offset_xy(x, t))

    def _offset_xy(self, x: torch.Tensor, t) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_offset` by coordinate, two ``(..., J)``: what the analytic rows read (no ``(..., J, 2)``
        tensor: at the controllers' sizes each one that is made and read again costs as much as several of
        ``(..., J)``, out of the cache)."""
        bd = self._batch_dims
        if self.velocities is None and x.dim() > bd + 2:
            # static obstacles: the sample dimensions as one (a view for the controllers' states); size-1
            # dimensions with large strides, as in a step of a rollout buffer, make the broadcast several
            # times slower on CPU
            flat = x.reshape(*x.shape[:bd], -1, x.shape[-1])
            return tuple(c.view(*x.shape[:-1], self.num_constraints) for c in self._offset_xy(flat, t))
        centers = align(self.centers, x, bd, 2)
        if self.velocities is not None:
            centers = centers + align(self.velocities, x, bd, 2) * self._obs_time(t, x)
        # per coordinate (torch_mppi_cbf.layout: a broadcast into an innermost last dimension of size 2 costs
        # several times as much on a CPU)
        return x[..., 0, None] - centers[..., 0], x[..., 1, None] - centers[..., 1]

    def _pad(self, x: torch.Tensor, h: torch.Tensor, *others: torch.Tensor):
        if not self._padded:
            return (h, *others)
        m = align(self.mask, x, self._batch_dims, 1)
        h = torch.where(m, h, PAD_VALUE)
        return (h, *(torch.where(m.reshape(*m.shape, *([1] * (o.dim() - h.dim()))), o, 0.0) for o in others))

    def forward(self, x: torch.Tensor, t=None) -> torch.Tensor:
        d = self._offset(x, t)
        h = _sqnorm(d) - align(self.radii, x, self._batch_dims, 1).square()
        return self._pad(x, h)[0]

    def jacobian(self, x: torch.Tensor, t=None) -> tuple[torch.Tensor, torch.Tensor]:
        d = self._offset(x, t)
        h = _sqnorm(d) - align(self.radii, x, self._batch_dims, 1).square()
        pad = x.new_zeros(1).expand(*d.shape[:-1], x.shape[-1] - 2)
        return self._pad(x, h, torch.cat((2.0 * d, pad), -1))

    def partial_t(self, x: torch.Tensor, t=None) -> torch.Tensor:
        if self.velocities is None:
            return x.new_zeros(()).expand(*x.shape[:-1], self.num_constraints)
        d = self._offset(x, t)
        ht = -2.0 * (d * align(self.velocities, x, self._batch_dims, 2)).sum(-1)
        return self._pad(x, ht.new_zeros(()).expand(ht.shape), ht)[1]

    def lie_derivatives(self, x, dynamics, t=None):
        # Only the position rows of f and G matter: dh/dx is zero elsewhere. Without drift and motion
        # the drift term is zero; skipping it saves a multiply-reduce per horizon step of the controllers.
        # dh/dp = 2 d, by coordinate; the factor 2 on the small operands (exact: a power of two); the model's parts
        # entry by entry, its structural zeros skipped (ControlAffineDynamics.position_parts)
        dx, dy = self._offset_xy(x, t)
        h = torch.addcmul(dx.square(), dy, dy) - align(self.radii, x, self._batch_dims, 1).square()
        fs, _, Gs = dynamics.position_parts(x, jacobian=False)
        if dynamics.drift_free and self.velocities is None:
            lfh = h.new_zeros(()).expand(h.shape)
        else:
            w = [None if dynamics.drift_free else _column(v) for v in fs[:2]]
            if self.velocities is not None:
                vo = align(self.velocities, x, self._batch_dims, 2)
                w = [-vo[..., i] if w[i] is None else w[i] - vo[..., i] for i in (0, 1)]
            lfh = _or_zero(_dot(dx, dy, _double(w[0]), _double(w[1])), dx)
        two = [[_double(_column(v)) for v in row] for row in Gs[:2]]
        lgh = from_columns([_or_zero(_dot(dx, dy, two[0][k], two[1][k]), dx) for k in range(len(Gs[0]))])
        return self._pad(x, h, lfh, lgh)

    def hocbf_terms(self, x: torch.Tensor, dynamics: ControlAffineDynamics, t, gain: torch.Tensor):
        r"""Analytic terms of the high-order CBF (:func:`~torch_mppi_cbf.cbf.conditions.hocbf_rows`) with
        ``alpha_1(h) = gain h``, for a control-affine model whose control does not enter the position
        (``G_p = 0``). With ``d = p - o(t)``, ``w = f_p(x) - v_o``:

        .. math::

            \psi_1 = 2 d^	op w + k h,\qquad
            
abla_x\psi_1 = 2 w^	op E + 2 d^	op rac{\partial f_p}{\partial x} + 2k\,d^	op E,\qquad
            \partial_t\psi_1 = -2 v_o^	op w - 2k\,d^	op v_o ,

        ``E = [I_2\ 0]`` the position selector, ``df_p/dx`` from :meth:`~torch_mppi_cbf.dynamics.ControlAffineDynamics.drift_jacobian`.
        The model's parts are read entry by entry
        (:meth:`~torch_mppi_cbf.dynamics.ControlAffineDynamics.position_parts`) and its structural zeros skipped:
        the double integrator's and the dynamic unicycle's rows take 74 and 87 tensor operations per horizon
        step in the 20-circle field, against 174 and 187 with the dense parts (``scripts/count_ops.py``); against the
        dense form on random states (both dtypes, static and moving circles, and the bicycle's default parts) the
        values are the same bit for bit.

        Returns:
            ``h``, ``psi_1``, ``dpsi_1/dt + L_f psi_1`` (``(..., J)``) and ``L_g psi_1`` (``(..., J, m)``).
        """
        # per coordinate over (..., J) and per state column (the rows' layout, torch_mppi_cbf.layout: batched
        # products with inner dimensions of 2 and n cost several times as much on a CPU)
        dx, dy = self._offset_xy(x, t)  # (..., J) each: p - o_j(t)
        h = torch.addcmul(dx * dx, dy, dy) - align(self.radii, x, self._batch_dims, 1).square()
        # the model's parts entry by entry, its structural zeros (None) skipped (ControlAffineDynamics.position_parts)
        fs, Jp, Gs = dynamics.position_parts(x)
        fs, Jp, Gs = [_column(v) for v in fs], [[_column(v) for v in row] for row in Jp], [[_column(v) for v in row] for row in Gs]
        wx, wy = _or_zero(fs[0], dx), _or_zero(fs[1], dx)
        vo = None
        if self.velocities is not None:
            vo = align(self.velocities, x, self._batch_dims, 2)
            wx, wy = wx - vo[..., 0], wy - vo[..., 1]
        psi = 2.0 * torch.addcmul(dx * wx, dy, wy) + gain * h
        n = x.shape[-1]
        grad = [_double(_dot(dx, dy, Jp[0][l], Jp[1][l])) for l in range(n)]  # (..., J) each, or None
        grad[0] = _sum(grad[0], 2.0 * (wx + gain * dx))
        grad[1] = _sum(grad[1], 2.0 * (wy + gain * dy))
        drift = None
        for l in range(n):
            drift = _mac(drift, grad[l], fs[l])
        drift = _or_zero(drift, dx)
        if vo is not None:
            drift = drift - 2.0 * torch.addcmul(vo[..., 0] * wx, vo[..., 1], wy) - 2.0 * gain * torch.addcmul(dx * vo[..., 0], dy, vo[..., 1])
        cols = []
        for k in range(len(Gs[0])):
            col = None
            for l in range(n):
                col = _mac(col, grad[l], Gs[l][k])
            cols.append(_or_zero(col, dx))
        lg = from_columns(cols)
        if self._padded:
            m = align(self.mask, x, self._batch_dims, 1)
            h, psi = torch.where(m, h, PAD_VALUE), torch.where(m, psi, PAD_VALUE)
            drift, lg = torch.where(m, drift, 0.0), torch.where(m[..., None], lg, 0.0)
        return h, psi, drift, lg


def _times(a, b):
    """``a * b`` for entries that are tensors, floats or ``None`` (a structural zero: the product is one too)."""
    if a is None or b is None:
        return None
    if isinstance(b, float) and b == 1.0:
        return a
    return a * b


def _mac(acc, a, b):
    """``acc + a * b`` for entries that are tensors, floats or ``None`` (a structural zero), as one multiply-add
    where all three are tensors."""
    if a is None or b is None:
        return acc
    if acc is None:
        return _times(a, b)
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        return torch.addcmul(acc, a, b)
    return acc + _times(a, b)


def _dot(dx: torch.Tensor, dy: torch.Tensor, a, b):
    """``dx a + dy b`` for entries ``a, b`` (tensors, floats or ``None``), as :func:`_mac` writes it."""
    return _mac(_times(dx, a), dy, b)


def _column(v):
    """A model's part ``(...)`` as a column ``(..., 1)`` against the rows ``(..., J)``; a float or ``None`` as it is."""
    return v[..., None] if isinstance(v, torch.Tensor) else v


def _sum(*terms):
    """The sum of the entries that are not ``None`` (``None`` if all are)."""
    out = None
    for t in terms:
        if t is not None:
            out = t if out is None else out + t
    return out


def _double(t):
    return None if t is None else 2.0 * t


def _or_zero(t, like: torch.Tensor):
    """``t``, or zeros shaped and typed like ``like`` where it is a structural zero."""
    return torch.zeros_like(like) if t is None else t


class BarrierUnion(Barrier):
    """Several barriers as one, their rows stacked: ``h = cat(h_1, ..., h_k)`` along the last dimension.

    The union's safe set is the intersection of theirs (every row must hold). It is time-varying if any
    part is; the parts must agree on their environment dimensions.

    Args:
        barriers: the parts (at least one), e.g. circles and walls.

    Raises:
        ValueError: an empty list, a part that is not a :class:`Barrier`, or different ``batch_shape``s.

    Example:
        >>> u = BarrierUnion([CircleObstacles([[0.0, 0.0]], [1.0]), CircleObstacles([[3.0, 0.0], [0.0, 3.0]], [1.0, 1.0])])
        >>> u.num_constraints, u(torch.tensor([1.5, 0.0])).shape
        (3, torch.Size([3]))
    """

    def __init__(self, barriers: Sequence[Barrier]) -> None:
        super().__init__()
        barriers = list(barriers)
        if not barriers:
            raise ValueError("barriers: expected at least one Barrier, got none")
        for i, b in enumerate(barriers):
            if not isinstance(b, Barrier):
                raise ValueError(f"barriers[{i}]: expected a Barrier, got {type(b).__name__}")
        for i, b in enumerate(barriers):
            check_time_use(b, f"barriers[{i}]")
        shapes = {b.batch_shape for b in barriers}
        if len(shapes) > 1:
            raise ValueError(f"barriers: expected one batch_shape for all parts, got {sorted(shapes)}")
        self.parts = nn.ModuleList(barriers)
        self.num_constraints = sum(b.num_constraints for b in barriers)
        self.time_varying = any(b.time_varying for b in barriers)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.parts[0].batch_shape

    @property
    def position_only(self) -> bool:
        """Every part depends on the position only (then the union does)."""
        return all(p.position_only for p in self.parts)

    def forward(self, x: torch.Tensor, t=None) -> torch.Tensor:
        return torch.cat([b(x, t) for b in self.parts], -1)

    def collision_values(self, x: torch.Tensor, t=None) -> torch.Tensor:
        return torch.cat([b.collision_values(x, t) for b in self.parts], -1)

    def jacobian(self, x: torch.Tensor, t=None) -> tuple[torch.Tensor, torch.Tensor]:
        hs, ds = zip(*(b.jacobian(x, t) for b in self.parts))
        return torch.cat(hs, -1), torch.cat(ds, -2)

    def partial_t(self, x: torch.Tensor, t=None) -> torch.Tensor:
        return torch.cat([b.partial_t(x, t).expand(*x.shape[:-1], b.num_constraints) for b in self.parts], -1)

    def lie_derivatives(self, x, dynamics, t=None):
        hs, fs, gs = zip(*(b.lie_derivatives(x, dynamics, t) for b in self.parts))
        lead = torch.broadcast_shapes(*(h.shape[:-1] for h in hs))  # the leading dims only: parts differ in J
        return (
            torch.cat([h.expand(*lead, h.shape[-1]) for h in hs], -1),
            torch.cat([f.expand(*lead, f.shape[-1]) for f in fs], -1),
            torch.cat([g.expand(*lead, *g.shape[-2:]) for g in gs], -2),
        )
