r"""Running costs of the paper's experiments (Sec. V-B).

* :class:`GoalCost`: eq. ``sim_cost_function``, ``q = w_pos ||p_d - p||^2 + w_vel (v_d - v)^2`` (optionally with the
  geodesic distance around obstacles in place of ``||p_d - p||``, :mod:`torch_mppi_cbf.cost_to_go`).
* :class:`CollisionPenalty`: the indicator term MPPI adds, ``10000 * 1[p in complement(C)]``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .cbf.barriers import Barrier, align
from .dynamics import ControlAffineDynamics
from .local_grad import library_code
from .signatures import arity, describe

__all__ = ["GoalCost", "CollisionPenalty", "FunctionCost", "as_cost"]


def _positive_float(name: str, value, *, allow_zero: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}: expected a finite float {bound}, got {value!r}")
    return float(value)


class GoalCost(nn.Module):
    r"""Goal-reaching running cost, paper eq. ``sim_cost_function``.

    .. math::  q(x, u) = w_\mathrm{pos}\,\|p_d - p(x)\|_2^2 + w_\mathrm{vel}\,(v_d - v(x, u))^2

    where ``p(x)`` is :meth:`ControlAffineDynamics.position` and ``v`` :meth:`ControlAffineDynamics.speed`
    (the unicycle's forward speed including the sampled perturbation).

    **Arrival** (``arrive_radius = R > 0``, not in the paper): the speed reference falls linearly to zero
    within ``R`` of the goal, ``v_d (x) = v_des min(1, ||p_d - p(x)|| / R)``. The paper's cost asks for
    ``v_d`` at the goal itself, which a robot whose speed is a state (the double integrator, the dynamic
    unicycle) cannot hold while stopping there: it passes the goal and circles back. A radius of the
    braking distance at the actuator limit, ``v_des^2 / (2 a_max)`` (1 m for ``v_des = 2``, ``|a| <= 2``),
    lets it arrive. ``R = 0`` (default) is the paper's cost.

    **Around obstacles** (``distance``, not in the paper): a :class:`~torch_mppi_cbf.cost_to_go.DistanceField`
    solved for the same goal replaces the straight-line distance by the length of the shortest way round
    the obstacles, ``q = w_pos d(p)^2 + w_vel (v_d - v)^2`` (the arrival radius then measures ``d`` too).
    The straight-line cost has local minima in front of obstacles that lie across the way to the goal,
    where a controller whose horizon does not reach past them stands still; ``d`` has none on its grid.

    Per-environment goals: ``goal`` of shape ``(E, 2)`` gives environment ``e`` the target ``goal[e]``; the
    states then carry the environment dimension first, ``x (E, ..., n)`` (as for a per-environment
    barrier, :func:`~torch_mppi_cbf.cbf.barriers.align`), e.g. the controllers' samples ``(E, K, T, n)``.

    Args:
        goal: ``(2,)`` target position ``p_d``, or ``(E, 2)``: one per environment.
        v_des: desired speed ``v_d`` (paper: 2).
        w_pos: position weight (paper: 10).
        w_vel: speed weight (paper: 1).
        arrive_radius: ``R >= 0``, the distance within which the speed reference falls to zero (0: off).
        distance: ``None`` (the paper's straight-line distance) or a
            :class:`~torch_mppi_cbf.cost_to_go.DistanceField` solved for ``goal``, with one field per
            environment (:meth:`~torch_mppi_cbf.cost_to_go.DistanceField.stack`) for per-environment goals.

    Raises:
        ValueError: naming the argument: a goal of a wrong shape or not finite, a negative weight or radius,
            a ``distance`` that is not a ``DistanceField`` or whose environments differ from the goal's.

    Example:
        >>> from torch_mppi_cbf.dynamics import Unicycle
        >>> GoalCost(torch.tensor([4.0, 4.0]))(torch.zeros(3), torch.tensor([2.0, 0.0]), Unicycle())
        tensor(320.)
        >>> two = GoalCost(torch.tensor([[4.0, 4.0], [1.0, 0.0]]))  # E = 2 environments, one goal each
        >>> two(torch.zeros(2, 5, 3), torch.tensor([2.0, 0.0]), Unicycle()).shape  # x (E, K, n)
        torch.Size([2, 5])
    """

    def __init__(self, goal, v_des: float = 2.0, w_pos: float = 10.0, w_vel: float = 1.0, arrive_radius: float = 0.0,
                 distance=None) -> None:
        super().__init__()
        goal = torch.as_tensor(goal, dtype=torch.get_default_dtype())
        if goal.dim() not in (1, 2) or goal.shape[-1] != 2 or goal.shape[0] < 1:
            raise ValueError(f"goal: expected a finite tensor of shape (2,) or (E, 2), got shape {tuple(goal.shape)}")
        if not bool(torch.isfinite(goal).all()):
            raise ValueError("goal: expected a finite tensor of shape (2,) or (E, 2), got NaN or inf")
        if not (isinstance(v_des, (int, float)) and math.isfinite(v_des)):
            raise ValueError(f"v_des: expected a finite float, got {v_des!r}")
        self.register_buffer("goal", goal)
        self.v_des = float(v_des)
        self.w_pos = _positive_float("w_pos", w_pos, allow_zero=True)
        self.w_vel = _positive_float("w_vel", w_vel, allow_zero=True)
        self.arrive_radius = _positive_float("arrive_radius", arrive_radius, allow_zero=True)
        if distance is not None:
            from .cost_to_go import DistanceField

            if not isinstance(distance, DistanceField):
                raise ValueError(f"distance: expected None or a DistanceField, got {type(distance).__name__}")
            if distance.batch_shape != tuple(goal.shape[:-1]):
                raise ValueError(f"distance: a field with batch shape {distance.batch_shape} for goals of shape "
                                 f"{tuple(goal.shape)} (one field per environment: DistanceField.stack)")
        self.distance = distance

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """``(E,)`` for per-environment goals, else ``()``."""
        return tuple(self.goal.shape[:-1])

    def extra_repr(self) -> str:
        batch = f", batch_shape={self.batch_shape}" if self.batch_shape else ""
        arrive = f", arrive_radius={self.arrive_radius}" if self.arrive_radius else ""
        return f"v_des={self.v_des}, w_pos={self.w_pos}, w_vel={self.w_vel}{arrive}{batch}"

    def forward(self, x: torch.Tensor, u: torch.Tensor, dynamics: ControlAffineDynamics) -> torch.Tensor:
        """``q(x, u)``: ``(..., n), (..., m) -> (...)``; ``x (E, ..., n)`` for per-environment goals."""
        if self.distance is None:
            e = align(self.goal, x, self.goal.dim() - 1, 1) - dynamics.position(x)
            d2 = (e * e).sum(-1)
        else:
            d2 = self.distance(dynamics.position(x)).square()
        v_ref = self.v_des
        if self.arrive_radius:
            # the square root floored: no infinite derivative at the goal itself
            v_ref = self.v_des * (d2.clamp_min(torch.finfo(d2.dtype).tiny).sqrt() / self.arrive_radius).clamp(max=1.0)
        return self.w_pos * d2 + self.w_vel * (v_ref - dynamics.speed(x, u)) ** 2


class CollisionPenalty(nn.Module):
    r"""Indicator penalty of the MPPI baseline (paper Sec. V-B): ``weight * 1[min_j h_j(x) < 0]``.

    ``h`` is the barrier's :meth:`~torch_mppi_cbf.cbf.barriers.Barrier.collision_values`: the barrier itself, or
    for a stopping-distance barrier (:class:`~torch_mppi_cbf.cbf.stopping.StoppingDistance`) its obstacles, so the
    penalty is on contact.

    Args:
        barrier: defines the safe set ``C = {h >= 0}``.
        weight: penalty per unsafe state (paper: 10000), ``>= 0``.
    """

    def __init__(self, barrier: Barrier, weight: float = 1e4) -> None:
        super().__init__()
        if not isinstance(barrier, Barrier):
            raise ValueError(f"barrier: expected a Barrier, got {type(barrier).__name__}")
        self.barrier = barrier
        self.weight = _positive_float("weight", weight, allow_zero=True)

    def forward(self, x: torch.Tensor, t=None) -> torch.Tensor:
        """``(..., n) -> (...)`` at time ``t`` (for a time-varying barrier); piecewise constant, so it
        carries no gradient."""
        return self.weight * (self.barrier.collision_values(x, t).amin(-1) < 0).to(x.dtype)


class FunctionCost(nn.Module):
    """A plain running cost ``fn(x, u) -> (...)`` (pytorch_mppi's ``running_cost(state, action)``) as a cost module.

    (:attr:`runs_user_code`: a function that is not the package's own keeps the controllers' loop out of
    inference mode unless told otherwise, :mod:`torch_mppi_cbf.controllers.base`, "Inference mode".)

    The controllers call costs as ``cost(x, u, dynamics)`` inside their horizon loop, on chunks of steps
    ``x (E, c, K, n)``, ``u (E, c, K, m)`` (one step ``(E, K, n)`` when compiled; the whole rollout
    ``(E, K, T, n)`` in ``_running_cost``): ``fn`` must treat each state independently and broadcast over
    leading dimensions (a function written for ``(K, n)`` states with ``...`` indexing does). Plain
    callables given as a controller's ``cost``, and cost modules written ``forward(self, x, u)``, are
    wrapped in this class (:func:`as_cost`); a function of three arguments is called ``fn(x, u, dynamics)``.

    Example:
        >>> cost = FunctionCost(lambda x, u: (x**2).sum(-1) + 0.1 * (u**2).sum(-1))
        >>> cost(torch.ones(4, 3), torch.ones(4, 2), None)
        tensor([3.2000, 3.2000, 3.2000, 3.2000])
    """

    @property
    def runs_user_code(self) -> bool:
        """The wrapped function is not this package's own (:func:`~torch_mppi_cbf.local_grad.library_code`)."""
        return not library_code(self.fn)

    def __init__(self, fn) -> None:
        super().__init__()
        if not callable(fn):
            raise ValueError(f"cost: expected a callable fn(x, u) or an nn.Module cost(x, u, dynamics), got {type(fn).__name__}")
        a = arity(fn.forward if isinstance(fn, nn.Module) else fn)
        if a is not None and not (a.takes(2) or a.takes(3)):
            raise ValueError(
                f"cost: {describe(fn.forward if isinstance(fn, nn.Module) else fn, getattr(fn, '__name__', type(fn).__name__))} "
                "does not take the library's call cost(x, u) or cost(x, u, dynamics); write `def cost(x, u)` "
                "(or, for a module, `def forward(self, x, u, dynamics)`)"
            )
        self.fn = fn
        self.passes_dynamics = a is not None and not a.takes(2)
        """``fn`` is called as ``fn(x, u, dynamics)`` (it needs three arguments), else as ``fn(x, u)``."""

    def forward(self, x: torch.Tensor, u: torch.Tensor, dynamics=None) -> torch.Tensor:
        return self.fn(x, u, dynamics) if self.passes_dynamics else self.fn(x, u)


def as_cost(cost) -> nn.Module:
    """A controller's ``cost`` argument as a module called ``cost(x, u, dynamics)``: a module whose
    ``forward`` takes ``(x, u, dynamics)`` unchanged; a module written ``forward(self, x, u)`` (or a plain
    function ``fn(x, u)`` or ``fn(x, u, dynamics)``) wrapped in :class:`FunctionCost`.

    Raises:
        ValueError: naming ``cost``, for something not callable or a ``forward`` that does not take
            ``(x, u)`` or ``(x, u, dynamics)``.
    """
    if isinstance(cost, nn.Module):
        a = arity(cost.forward)
        if a is None or a.takes(3):
            return cost
    return FunctionCost(cost)
