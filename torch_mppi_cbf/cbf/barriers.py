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

:class:`CircleObstacles` (static or moving at constant velocity, optionally padded per environment) and
:class:`BarrierUnion` (rows of several barriers stacked) are defined here; walls, boxes and ellipses in
:mod:`torch_mppi_cbf.cbf.shapes`.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from ..dynamics import ControlAffineDynamics
from ..signatures import arity, describe

__all__ = ["Barrier", "BarrierUnion", "CircleObstacles", "align", "as_time", "check_time_use", "PAD_VALUE"]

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
"""The barrier methods the library calls with a time, and the arguments before it: ``forward(x, t)``, ...,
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
        """``h(x, t)`` ``(..., J)`` and ``dh/dx`` ``(..., J, n)`` by autograd (one backward pass per row)."""
        create_graph = torch.is_grad_enabled() and x.requires_grad
        with torch.enable_grad():
            xg = x if x.requires_grad else x.detach().requires_grad_(True)
            h = self(xg, t)
            rows = [
                torch.autograd.grad(h[..., j].sum(), xg, create_graph=create_graph, retain_graph=True)[0]
                for j in range(h.shape[-1])  # loop over constraints J, not samples
            ]
        dh = torch.stack(rows, -2)
        if not create_graph:
            h, dh = h.detach(), dh.detach()
        return h, dh

    def partial_t(self, x: torch.Tensor, t=None) -> torch.Tensor:
        """``dh/dt (..., J)`` at fixed ``x``: zero for a static barrier, else by autograd (forward mode
        is not needed: ``J`` rows share one scalar ``t`` per state, so one backward of ``h.sum()`` per
        row would be wasteful; the time enters through ``t`` broadcast to ``x.shape[:-1]``)."""
        if not self.time_varying:
            return x.new_zeros(()).expand(*x.shape[:-1], self.num_constraints)
        tt = as_time(t, x).expand(x.shape[:-1])
        create_graph = torch.is_grad_enabled() and (x.requires_grad or tt.requires_grad)
        with torch.enable_grad():
            # keep a caller's graph to t (the high-order CBF differentiates dh/dt again in t)
            tg = tt if tt.requires_grad else tt.detach().clone().requires_grad_(True)
            h = self(x, tg)
            rows = [
                torch.autograd.grad(h[..., j].sum(), tg, create_graph=create_graph, retain_graph=True)[0]
                for j in range(h.shape[-1])
            ]
        out = torch.stack(rows, -1)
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


class CircleObstacles(Barrier):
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

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.centers.shape[: self._batch_dims])

    def _offset(self, x: torch.Tensor, t) -> torch.Tensor:
        """``p - o_j(t)``: ``(..., J, 2)``."""
        bd = self._batch_dims
        if self.velocities is None and x.dim() > bd + 2:
            # static obstacles: the sample dimensions as one (a view for the controllers' states); size-1
            # dimensions with large strides, as in a step of a rollout buffer, make the broadcast several
            # times slower on CPU
            flat = x.reshape(*x.shape[:bd], -1, x.shape[-1])
            return self._offset(flat, t).view(*x.shape[:-1], self.num_constraints, 2)
        centers = align(self.centers, x, bd, 2)
        if self.velocities is not None:
            tt = as_time(t, x)
            tt = tt.reshape(*tt.shape, 1, 1) if tt.dim() else tt
            centers = centers + align(self.velocities, x, bd, 2) * tt
        return x[..., None, :2] - centers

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
        d = self._offset(x, t)
        h = _sqnorm(d) - align(self.radii, x, self._batch_dims, 1).square()
        g = 2.0 * d  # dh/dp, (..., J, 2)
        if dynamics.drift_free and self.velocities is None:
            lfh = h.new_zeros(()).expand(h.shape)
        else:
            fp = dynamics.f(x)[..., None, :2] if not dynamics.drift_free else 0.0
            if self.velocities is not None:
                fp = fp - align(self.velocities, x, self._batch_dims, 2)
            lfh = (g * fp).sum(-1)
        lgh = g @ dynamics.G(x)[..., :2, :]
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

        Returns:
            ``h``, ``psi_1``, ``dpsi_1/dt + L_f psi_1`` (``(..., J)``) and ``L_g psi_1`` (``(..., J, m)``).
        """
        d = self._offset(x, t)  # (..., J, 2)
        h = _sqnorm(d) - align(self.radii, x, self._batch_dims, 1).square()
        f = dynamics.f(x)
        w = f[..., None, :2]
        vo = None
        if self.velocities is not None:
            vo = align(self.velocities, x, self._batch_dims, 2)
            w = w - vo
        psi = 2.0 * (d * w).sum(-1) + gain * h
        Jfp = dynamics.drift_jacobian(x)[..., :2, :]  # (..., 2, n)
        grad = 2.0 * (d @ Jfp)  # (..., J, n)
        n = x.shape[-1]
        pos = 2.0 * (w + gain * d)  # (..., J, 2)
        grad = grad + torch.cat((pos, pos.new_zeros(()).expand(*pos.shape[:-1], n - 2)), -1)
        drift = (grad @ f.unsqueeze(-1)).squeeze(-1)
        if vo is not None:
            drift = drift - 2.0 * (vo * w).sum(-1) - 2.0 * gain * (d * vo).sum(-1)
        lg = grad @ dynamics.G(x)
        if self._padded:
            m = align(self.mask, x, self._batch_dims, 1)
            h, psi = torch.where(m, h, PAD_VALUE), torch.where(m, psi, PAD_VALUE)
            drift, lg = torch.where(m, drift, 0.0), torch.where(m[..., None], lg, 0.0)
        return h, psi, drift, lg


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
