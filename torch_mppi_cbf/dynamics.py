r"""Control-affine dynamics (paper eq. ``dynamics``) and their Euler discretisation.

The paper's stochastic system is ``dx = f(x) dt + G(x) (dW + u dt)``; sampling-based controllers
simulate its drift with the perturbation folded into the applied control,

.. math::

    x_{t+1} = x_t + \bigl(f(x_t) + G(x_t)\,v_t\bigr)\,\Delta t, \qquad v_t = u_t + \delta u_t ,

which is Algorithm 1's "simulate discrete dynamic" line. All methods broadcast over leading batch
dimensions: states are ``(..., n)``, controls ``(..., m)``.

Models (each constructible with ``dt=`` alone): :class:`Unicycle` (the paper's), :class:`SingleIntegrator2D`,
:class:`DoubleIntegrator2D`, :class:`DynamicUnicycle`, :class:`KinematicBicycle`, and
:class:`FunctionDynamics` for a plain ``step(x, u) -> x_next`` function (pytorch_mppi style).

**Relative degree.** Position barriers (obstacles) see the control directly only if it enters the
position's derivative: :attr:`ControlAffineDynamics.position_relative_degree` is 1 for the unicycle, the
single integrator and the kinematic bicycle, 2 for the double integrator, the dynamic unicycle and the
bicycle with speed as a state (the first-order CBF condition is then void, ``L_g h = 0``: use
``condition="hocbf"``), ``None`` where unknown.

**Not control-affine models** (:attr:`ControlAffineDynamics.control_affine` False: the bicycle's steering
angle, a user's step function): the CBF conditions use :meth:`ControlAffineDynamics.affine_parts`, the
linearisation ``F(x, u') ~ f_u(x) + G_u(x) u'`` around the control ``u`` the perturbation is taken about
(exact for control-affine models, first order otherwise).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .local_grad import library_code, local_grad, ordinary
from .signatures import arity, describe

__all__ = [
    "ControlAffineDynamics",
    "Unicycle",
    "SingleIntegrator2D",
    "DoubleIntegrator2D",
    "DynamicUnicycle",
    "KinematicBicycle",
    "FunctionDynamics",
    "MODELS",
    "make_dynamics",
]


def _zero_drift(self, x: torch.Tensor) -> torch.Tensor:
    """Drift ``f(x) = 0``: ``(..., n) -> (..., n)``."""
    return torch.zeros_like(x)


_MODEL_METHODS = (("f", ("x",)), ("G", ("x",)), ("step", ("x", "u")), ("speed", ("x", "u")), ("position", ("x",)),
                  ("affine_parts", ("x", "u")), ("drift_jacobian", ("x",)), ("forward", ("x", "u")))
"""The model methods the library calls, with the arguments it passes."""


class ControlAffineDynamics(nn.Module):
    """Base class of ``dx = f(x) dt + G(x) u dt`` (paper eq. ``dynamics`` without the noise term).

    Subclasses implement :meth:`f`, :meth:`G` and :meth:`speed`; :meth:`step` is the explicit Euler step.
    The first two state coordinates are the planar position (used by the obstacle barriers and costs).

    Args:
        state_dim: ``n``.
        control_dim: ``m``.
        dt: time step in seconds, finite and > 0.

    Raises:
        ValueError: ``dt`` not a finite positive number.
    """

    position_relative_degree: int | None = None
    """Relative degree of a position barrier ``h(p)`` (module docstring); ``None``: unknown."""
    control_affine: bool = True
    """``f`` and ``G`` are exact (False: :meth:`affine_parts` linearises around a control)."""
    _signature_problem: str | None = None

    def __init_subclass__(cls, **kwargs) -> None:
        # the methods the library calls, with their arguments: a model is time-invariant (no t)
        super().__init_subclass__(**kwargs)
        problems = []
        for name, args in _MODEL_METHODS:
            fn = cls.__dict__.get(name)
            a = None if fn is None or not callable(fn) else arity(fn, unbound=True)
            if a is not None and not a.takes(len(args)):
                call = ", ".join(args)
                problems.append(
                    f"{describe(fn, f'{cls.__name__}.{name}')} does not take the library's call {name}({call}) "
                    f"(a model does not depend on the time); write `def {name}(self, {call})`"
                )
        cls._signature_problem = "; ".join(problems) or None

    def __init__(self, state_dim: int, control_dim: int, dt: float) -> None:
        if self._signature_problem is not None:
            raise ValueError(f"dynamics: {self._signature_problem}")
        super().__init__()
        if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: expected a finite float > 0, got {dt!r}")
        self.state_dim, self.control_dim, self.dt = int(state_dim), int(control_dim), float(dt)

    def extra_repr(self) -> str:
        return f"n={self.state_dim}, m={self.control_dim}, dt={self.dt}"

    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift ``f(x)``: ``(..., n) -> (..., n)``."""
        raise NotImplementedError

    @property
    def drift_free(self) -> bool:
        """``f`` is identically zero (the class uses the shared zero drift, not an override), so
        ``L_f h = 0`` and barriers may skip computing it."""
        return type(self).f is _zero_drift

    def G(self, x: torch.Tensor) -> torch.Tensor:  # noqa: N802 - the paper's symbol
        """Input matrix ``G(x)``: ``(..., n) -> (..., n, m)``."""
        raise NotImplementedError

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Euler step ``x + (f(x) + G(x) u) dt``: ``(..., n), (..., m) -> (..., n)``."""
        return x + (self.f(x) + (self.G(x) @ u.unsqueeze(-1)).squeeze(-1)) * self.dt

    def affine_parts(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``f_u (..., n)`` and ``G_u (..., n, m)`` with ``dx/dt ~ f_u + G_u u'`` near ``u' = u``.

        For a control-affine model ``(f(x), G(x))`` whatever ``u``; otherwise the first-order
        linearisation around ``u`` (see the module docstring).
        """
        return self.f(x), self.G(x)

    def drift_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """``df/dx (..., n, n)`` (autograd, one backward pass per state coordinate; models override it
        analytically). Used by the high-order CBF's analytic path."""
        with local_grad():
            xg = ordinary(x).detach().requires_grad_(True)
            f = self.f(xg)
            if not f.requires_grad:  # a constant drift (e.g. zero)
                return x.new_zeros(()).expand(*x.shape, x.shape[-1])
            rows = [torch.autograd.grad(f[..., i].sum(), xg, retain_graph=True, allow_unused=True)[0]
                    for i in range(f.shape[-1])]
        rows = [torch.zeros_like(x) if r is None else r for r in rows]
        return torch.stack(rows, -2)

    def position_parts(self, x: torch.Tensor, jacobian: bool = True) -> tuple[list, list | None, list]:
        """The parts of the model that analytic barrier rows read, entry by entry: ``f_l`` (``n`` entries), the
        position's rows of ``df/dx`` (``[[df_0/dx_l], [df_1/dx_l]]``; ``None`` without ``jacobian``) and ``G_lk``
        (``n`` lists of ``m``), each a tensor ``(...)``, a float, or ``None`` for a structural zero (an entry that is
        zero for every state). This default reads them off :meth:`f`, :meth:`drift_jacobian` and :meth:`G`, none
        zero; models whose parts are sparse override it, and the rows skip their zeros
        (:meth:`~torch_mppi_cbf.cbf.barriers.CircleObstacles.lie_derivatives` and ``hocbf_terms``). An override
        holds only for the class that wrote it: a subclass that overrides :meth:`f`, :meth:`G` or
        :meth:`drift_jacobian` gets this default (:meth:`_parts_hold`)."""
        f, G = self.f(x), self.G(x)
        n, m = self.state_dim, self.control_dim
        Jp = None
        if jacobian:
            Jf = self.drift_jacobian(x)
            Jp = [[Jf[..., i, l] for l in range(n)] for i in (0, 1)]
        return [f[..., l] for l in range(n)], Jp, [[G[..., l, k] for k in range(m)] for l in range(n)]

    def _parts_hold(self, owner: type) -> bool:
        """The sparse :meth:`position_parts` written for class ``owner`` apply to this model: it overrides none of
        ``f``, ``G`` and ``drift_jacobian``."""
        return all(getattr(type(self), name) is getattr(owner, name) for name in ("f", "G", "drift_jacobian"))

    def position(self, x: torch.Tensor) -> torch.Tensor:
        """Planar position ``(..., n) -> (..., 2)`` (the first two coordinates)."""
        return x[..., :2]

    def speed(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Speed entering the velocity cost of eq. ``sim_cost_function``: ``(..., m) -> (...)``."""
        raise NotImplementedError

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Alias of :meth:`step`."""
        return self.step(x, u)


class Unicycle(ControlAffineDynamics):
    r"""Unicycle of paper Sec. V-A: ``x = (p_x, p_y, theta)``, ``u = (v, omega)``.

    .. math::

        \dot p_x = v\cos\theta,\quad \dot p_y = v\sin\theta,\quad \dot\theta = \omega ,

    so ``f = 0`` and ``G = [[cos theta, 0], [sin theta, 0], [0, 1]]``.

    Args:
        dt: time step, default 0.05 s (the paper's).

    Example:
        >>> dyn = Unicycle()
        >>> dyn.step(torch.zeros(3), torch.tensor([2.0, 1.0]))
        tensor([0.1000, 0.0000, 0.0500])
    """

    position_relative_degree = 1

    def __init__(self, dt: float = 0.05) -> None:
        super().__init__(3, 2, dt)

    f = _zero_drift

    def G(self, x: torch.Tensor) -> torch.Tensor:  # noqa: N802
        th = x[..., 2]
        zero, one = torch.zeros_like(th), torch.ones_like(th)
        return torch.stack((th.cos(), zero, th.sin(), zero, zero, one), -1).unflatten(-1, (3, 2))  # one stack

    def position_parts(self, x: torch.Tensor, jacobian: bool = True) -> tuple[list, list | None, list]:
        # f = 0, G = [[cos, 0], [sin, 0], [0, 1]]
        if not self._parts_hold(Unicycle):
            return super().position_parts(x, jacobian)
        th = x[..., 2]
        none = [None, None, None]
        return none, [none, none] if jacobian else None, [[th.cos(), None], [th.sin(), None], [None, 1.0]]

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        # Same as the base Euler step, written out: avoids building G for (K, n, m) batches in the hot loop.
        # One stack and one fused update instead of three: fewer ops per horizon step, same arithmetic.
        th, v, w = x[..., 2], u[..., 0], u[..., 1]
        vc, vs = v * th.cos(), v * th.sin()
        return x + torch.stack((vc, vs, w.expand(vc.shape)), -1) * self.dt

    def speed(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return u[..., 0]


class SingleIntegrator2D(ControlAffineDynamics):
    """Planar single integrator ``x = (p_x, p_y)``, ``u = (v_x, v_y)``: ``f = 0``, ``G = I``.

    Its barrier rows ``L_g h = 2 (p - o)^T`` have two non-zero entries, which exercises the general
    (non-axis-aligned) path of the safe-distribution solver.

    Args:
        dt: time step, default 0.05 s.
    """

    position_relative_degree = 1

    def __init__(self, dt: float = 0.05) -> None:
        super().__init__(2, 2, dt)

    f = _zero_drift

    def G(self, x: torch.Tensor) -> torch.Tensor:  # noqa: N802
        eye = torch.eye(2, dtype=x.dtype, device=x.device)
        return eye.expand(*x.shape[:-1], 2, 2)

    def position_parts(self, x: torch.Tensor, jacobian: bool = True) -> tuple[list, list | None, list]:
        # f = 0, G = I
        if not self._parts_hold(SingleIntegrator2D):
            return super().position_parts(x, jacobian)
        return [None, None], [[None, None], [None, None]] if jacobian else None, [[1.0, None], [None, 1.0]]

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + u * self.dt

    def speed(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(u, dim=-1)


def _positive(name: str, value) -> float:
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name}: expected a finite float > 0, got {value!r}")
    return float(value)


class DoubleIntegrator2D(ControlAffineDynamics):
    r"""Planar double integrator: ``x = (p_x, p_y, v_x, v_y)``, ``u = (a_x, a_y)`` (acceleration).

    ``f = (v_x, v_y, 0, 0)``, ``G = [[0, 0], [0, 0], [1, 0], [0, 1]]``: position barriers have relative
    degree two (``condition="hocbf"``). The speed of the cost is ``||v||``.

    Args:
        dt: time step, default 0.05 s.

    Example:
        >>> DoubleIntegrator2D().step(torch.tensor([0.0, 0.0, 1.0, 0.0]), torch.tensor([0.0, 2.0]))
        tensor([0.0500, 0.0000, 1.0000, 0.1000])
    """

    position_relative_degree = 2

    def __init__(self, dt: float = 0.05) -> None:
        super().__init__(4, 2, dt)

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat((x[..., 2:4], torch.zeros_like(x[..., 2:4])), -1)

    def G(self, x: torch.Tensor) -> torch.Tensor:  # noqa: N802
        eye = torch.eye(2, dtype=x.dtype, device=x.device)
        return torch.cat((torch.zeros_like(eye), eye), 0).expand(*x.shape[:-1], 4, 2)

    def drift_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        J = torch.zeros(4, 4, dtype=x.dtype, device=x.device)
        J[0, 2] = J[1, 3] = 1.0
        return J.expand(*x.shape[:-1], 4, 4)

    def position_parts(self, x: torch.Tensor, jacobian: bool = True) -> tuple[list, list | None, list]:
        # f = (v_x, v_y, 0, 0), df_p/dx = [E_3; E_4] (the velocity), G = [0; I]
        if not self._parts_hold(DoubleIntegrator2D):
            return super().position_parts(x, jacobian)
        Jp = [[None, None, 1.0, None], [None, None, None, 1.0]] if jacobian else None
        return [x[..., 2], x[..., 3], None, None], Jp, [[None, None], [None, None], [1.0, None], [None, 1.0]]

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        v = x[..., 2:4]
        return x + torch.cat((v, u.expand(v.shape)), -1) * self.dt

    def speed(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(x[..., 2:4], dim=-1)


class DynamicUnicycle(ControlAffineDynamics):
    r"""Unicycle with speed as a state: ``x = (p_x, p_y, theta, v)``, ``u = (a, omega)``.

    .. math:: \dot p_x = v\cos\theta,\quad \dot p_y = v\sin\theta,\quad \dot\theta = \omega,\quad \dot v = a ,

    so ``f = (v cos theta, v sin theta, 0, 0)`` and ``G = [[0, 0], [0, 0], [0, 1], [1, 0]]``: position
    barriers have relative degree two. The speed of the cost is the state ``v``.

    Args:
        dt: time step, default 0.05 s.

    Example:
        >>> DynamicUnicycle().step(torch.tensor([0.0, 0.0, 0.0, 2.0]), torch.tensor([1.0, 0.5]))
        tensor([0.1000, 0.0000, 0.0250, 2.0500])
    """

    position_relative_degree = 2

    def __init__(self, dt: float = 0.05) -> None:
        super().__init__(4, 2, dt)

    def f(self, x: torch.Tensor) -> torch.Tensor:
        th, v = x[..., 2], x[..., 3]
        zero = torch.zeros_like(v)
        return torch.stack((v * th.cos(), v * th.sin(), zero, zero), -1)

    def G(self, x: torch.Tensor) -> torch.Tensor:  # noqa: N802
        G = torch.zeros(4, 2, dtype=x.dtype, device=x.device)
        G[3, 0] = G[2, 1] = 1.0
        return G.expand(*x.shape[:-1], 4, 2)

    def drift_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        th, v = x[..., 2], x[..., 3]
        c, s = th.cos(), th.sin()
        zero = torch.zeros_like(v)
        row0 = torch.stack((zero, zero, -v * s, c), -1)
        row1 = torch.stack((zero, zero, v * c, s), -1)
        zrow = torch.zeros_like(row0)
        return torch.stack((row0, row1, zrow, zrow), -2)

    def position_parts(self, x: torch.Tensor, jacobian: bool = True) -> tuple[list, list | None, list]:
        # f = (v cos, v sin, 0, 0), df_p/dx: (0, 0, -v sin, cos) and (0, 0, v cos, sin), G: a -> v, omega -> theta
        if not self._parts_hold(DynamicUnicycle):
            return super().position_parts(x, jacobian)
        th, v = x[..., 2], x[..., 3]
        c, s = th.cos(), th.sin()
        vc, vs = v * c, v * s
        Jp = [[None, None, -vs, c], [None, None, vc, s]] if jacobian else None
        return [vc, vs, None, None], Jp, [[None, None], [None, None], [None, 1.0], [1.0, None]]

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        th, v = x[..., 2], x[..., 3]
        a, w = u[..., 0], u[..., 1]
        vc, vs = v * th.cos(), v * th.sin()
        shape = vc.shape
        return x + torch.stack((vc, vs, w.expand(shape), a.expand(shape)), -1) * self.dt

    def speed(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x[..., 3]


class KinematicBicycle(ControlAffineDynamics):
    r"""Kinematic bicycle, wheelbase ``L``, steering angle ``delta``, its reference point on the axis at
    ``l_r`` from the rear axle (``reference="rear"``: ``l_r = 0``, the rear axle; ``"center"``: the centre of
    mass, ``l_r = rear_length``, default ``L / 2``, as highway-env and most driving simulators use).

    * ``speed_state=False``: ``x = (p_x, p_y, theta)``, ``u = (v, delta)``;
    * ``speed_state=True``: ``x = (p_x, p_y, theta, v)``, ``u = (a, delta)``;

    with ``v`` the speed of the reference point and ``beta`` its slip angle (zero at the rear axle):

    .. math:: \beta = \arctan\Big(\frac{l_r}{L}\tan\delta\Big),\quad
              \dot p_x = v\cos(\theta + \beta),\quad \dot p_y = v\sin(\theta + \beta),\quad
              \dot\theta = \frac{v}{L}\cos\beta\,\tan\delta\quad(,\ \dot v = a).

    (``dot theta = v sin(beta) / l_r`` for ``l_r > 0``; at the rear axle the model is
    ``dot p = v (cos theta, sin theta)``, ``dot theta = v tan(delta) / L``.)

    Not control-affine in ``delta`` (:attr:`control_affine` False): :meth:`step` is the exact Euler step,
    and the CBF conditions use :meth:`affine_parts`, the linearisation around the nominal control,
    exact to first order in the perturbation. ``f`` and ``G`` are that linearisation at ``u = 0``. Position
    barriers have relative degree 1 with ``speed_state`` False (``v`` is a control); with ``speed_state``
    True, 2 at the rear axle, while at the centre the steering enters the position at first order through
    ``beta`` (``d beta / d delta = (l_r / L) sec^2 delta / (1 + (l_r tan(delta) / L)^2)``) and the acceleration
    at second: no relative degree is declared there (:attr:`position_relative_degree` ``None``), so the
    controllers do not check the condition against it. The speed of the cost is ``v``.

    Args:
        dt: time step, default 0.05 s.
        wheelbase: ``L > 0``, default 0.5 m.
        speed_state: whether the speed is a state (default False).
        reference: ``"rear"`` (default) or ``"center"``: the point the state's position and speed refer to.
        rear_length: ``l_r in (0, L]``, the centre's distance from the rear axle (only with
            ``reference="center"``); ``None``: ``L / 2``.

    Raises:
        ValueError: a non-positive wheelbase, an unknown ``reference``, or ``rear_length`` outside ``(0, L]`` or
            given with ``reference="rear"``.

    Example:
        >>> KinematicBicycle().step(torch.zeros(3), torch.tensor([2.0, 0.0]))
        tensor([0.1000, 0.0000, 0.0000])
        >>> KinematicBicycle(reference="center", wheelbase=2.0).rate(torch.zeros(3), torch.tensor([1.0, 0.7854]))
        tensor([0.8944, 0.4472, 0.4472])
    """

    control_affine = False
    REFERENCES = ("rear", "center")

    def __init__(self, dt: float = 0.05, wheelbase: float = 0.5, speed_state: bool = False, reference: str = "rear",
                 rear_length: float | None = None) -> None:
        if not isinstance(speed_state, bool):
            raise ValueError(f"speed_state: expected a bool, got {speed_state!r}")
        if reference not in self.REFERENCES:
            raise ValueError(f"reference: must be one of {sorted(self.REFERENCES)}, got {reference!r}")
        super().__init__(4 if speed_state else 3, 2, dt)
        self.wheelbase = _positive("wheelbase", wheelbase)
        self.speed_state = speed_state
        self.reference = reference
        if reference == "rear":
            if rear_length is not None:
                raise ValueError(f"rear_length: only with reference='center', got {rear_length!r}")
            self.rear_length = 0.0
        else:
            lr = self.wheelbase / 2 if rear_length is None else _positive("rear_length", rear_length)
            if lr > self.wheelbase:
                raise ValueError(f"rear_length: expected a float in (0, wheelbase = {self.wheelbase:g}], got {lr!r}")
            self.rear_length = lr
        self.position_relative_degree = (2 if reference == "rear" else None) if speed_state else 1

    def extra_repr(self) -> str:
        ref = f", reference='center', rear_length={self.rear_length}" if self.reference == "center" else ""
        return super().extra_repr() + f", wheelbase={self.wheelbase}, speed_state={self.speed_state}{ref}"

    def _v(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x[..., 3] if self.speed_state else u[..., 0]

    def _slip(self, delta: torch.Tensor):
        """``tan(delta)``, ``k tan(delta)`` (``k = l_r / L``) and ``cos(beta) = 1 / sqrt(1 + (k tan delta)^2)``."""
        s = delta.tan()
        ks = (self.rear_length / self.wheelbase) * s
        return s, ks, (1.0 + ks.square()).rsqrt()

    def rate(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``dx/dt = F(x, u)``: ``(..., n)``."""
        th, v, delta = x[..., 2], self._v(x, u), u[..., 1]
        if self.rear_length:
            s, ks, cb = self._slip(delta)
            heading = th + ks.atan()  # theta + beta
            parts = [v * heading.cos(), v * heading.sin(), v * cb * s / self.wheelbase]
        else:
            parts = [v * th.cos(), v * th.sin(), v * delta.tan() / self.wheelbase]
        if self.speed_state:
            parts.append(u[..., 0].expand(parts[0].shape))
        shape = torch.broadcast_shapes(*(p.shape for p in parts))
        return torch.stack([p.expand(shape) for p in parts], -1)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + self.rate(x, u) * self.dt

    def affine_parts(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        th, v, delta = x[..., 2], self._v(x, u), u[..., 1]
        F = self.rate(x, u)
        zero = torch.zeros_like(F[..., 0])
        s, ks, cb = self._slip(delta)
        sec2 = 1.0 + s.square()
        L = self.wheelbase
        # d theta_dot / d delta = v sec^2(delta) cos^3(beta) / L (the rear axle: cos beta = 1)
        d_delta = (v * sec2 * cb.pow(3) / L).expand(zero.shape)
        if self.rear_length:  # the position turns with beta: d beta / d delta = k sec^2(delta) cos^2(beta)
            heading = th + ks.atan()
            dbeta = (self.rear_length / L) * sec2 * cb.square()
            c, sn = heading.cos().expand(zero.shape), heading.sin().expand(zero.shape)
            dpx, dpy = -v * sn * dbeta, v * c * dbeta
        else:
            c, sn = th.cos().expand(zero.shape), th.sin().expand(zero.shape)
            dpx = dpy = zero
        dpx, dpy = dpx.expand(zero.shape), dpy.expand(zero.shape)
        if self.speed_state:  # u = (a, delta)
            cols = [torch.stack((zero, zero, zero, zero + 1.0), -1), torch.stack((dpx, dpy, d_delta, zero), -1)]
        else:  # u = (v, delta)
            d_v = (cb * s / L).expand(zero.shape)
            cols = [torch.stack((c, sn, d_v), -1), torch.stack((dpx, dpy, d_delta), -1)]
        G = torch.stack(cols, -1)  # (..., n, 2)
        return F - (G @ u.expand(*F.shape[:-1], 2).unsqueeze(-1)).squeeze(-1), G

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return self.affine_parts(x, x.new_zeros(2))[0]

    def G(self, x: torch.Tensor) -> torch.Tensor:  # noqa: N802
        return self.affine_parts(x, x.new_zeros(2))[1]

    def speed(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self._v(x, u)


class FunctionDynamics(ControlAffineDynamics):
    r"""A plain step function ``step(x, u) -> x_next`` as a model (bring your own, as pytorch_mppi users do).

    The function must broadcast over leading dimensions (``x (..., n)``, ``u (..., m)``) and be
    differentiable. The rollouts call it as given; the CBF conditions need the control-affine parts,
    obtained by autograd around the control ``u`` the perturbation is taken about:
    ``F(x, u) = (step(x, u) - x) / dt``, ``G_u = dF/du``, ``f_u = F(x, u) - G_u u``. Exact for control-affine
    models (then ``G_u`` does not depend on ``u``); a first-order linearisation otherwise.
    ``f``/``G`` are the parts at ``u = 0``.

    Args:
        step: ``(x (..., n), u (..., m)) -> (..., n)``.
        state_dim, control_dim: ``n``, ``m``.
        dt: the step's duration.
        speed: optional ``(x, u) -> (...)`` for the cost's velocity term (default ``||u||``).
        position_relative_degree: declare it if known (default ``None``: the controllers then check
            ``L_g h`` on the states they meet and warn when a row is void).

    Example:
        >>> dyn = FunctionDynamics(lambda x, u: x + 0.1 * u, 2, 2, dt=0.1)
        >>> f, G = dyn.affine_parts(torch.zeros(2), torch.ones(2))
        >>> f, G
        (tensor([0., 0.]), tensor([[1., 0.],
                [0., 1.]]))
    """

    @property
    def runs_user_code(self) -> bool:
        """The step (or speed) function is not this package's own: it keeps the controllers' loop out of
        inference mode unless told otherwise (:func:`~torch_mppi_cbf.local_grad.library_code`)."""
        return not all(library_code(fn) for fn in (self._step, self._speed) if fn is not None)

    control_affine = False

    def __init__(self, step, state_dim: int, control_dim: int, dt: float, *, speed=None,
                 position_relative_degree: int | None = None) -> None:
        if not callable(step):
            raise ValueError(f"step: expected a callable step(x, u) -> x_next, got {type(step).__name__}")
        for name, v in (("state_dim", state_dim), ("control_dim", control_dim)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive int, got {v!r}")
        if speed is not None and not callable(speed):
            raise ValueError(f"speed: expected a callable speed(x, u) or None, got {type(speed).__name__}")
        for name, fn in (("step", step), ("speed", speed)):
            a = None if fn is None else arity(fn)
            if a is not None and not a.takes(2):
                raise ValueError(
                    f"{name}: {describe(fn, getattr(fn, '__name__', name))} does not take the library's call "
                    f"{name}(x, u) (a model does not depend on the time); write `def {name}(x, u)`"
                )
        if position_relative_degree not in (None, 1, 2):
            raise ValueError(f"position_relative_degree: expected 1, 2 or None, got {position_relative_degree!r}")
        super().__init__(state_dim, control_dim, dt)
        self._step, self._speed = step, speed
        self.position_relative_degree = position_relative_degree

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self._step(x, u)

    def affine_parts(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shape = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        x = x.expand(*shape, x.shape[-1])
        create = torch.is_grad_enabled() and (x.requires_grad or u.requires_grad)
        with local_grad():
            x, ug = ordinary(x), ordinary(u.expand(*shape, u.shape[-1]))
            ug = ug if ug.requires_grad else ug.detach().requires_grad_(True)
            F = (self._step(x, ug) - x) / self.dt
            cols = [torch.autograd.grad(F[..., i].sum(), ug, create_graph=create, retain_graph=True, allow_unused=True)[0]
                    for i in range(self.state_dim)]
        G = torch.stack([torch.zeros_like(ug) if c is None else c for c in cols], -2)  # (..., n, m)
        f = F - (G @ ug.unsqueeze(-1)).squeeze(-1)
        return (f, G) if create else (f.detach(), G.detach())

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return self.affine_parts(x, x.new_zeros(self.control_dim))[0]

    def G(self, x: torch.Tensor) -> torch.Tensor:  # noqa: N802
        return self.affine_parts(x, x.new_zeros(self.control_dim))[1]

    def speed(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if self._speed is not None:
            return self._speed(x, u)
        return torch.linalg.vector_norm(u, dim=-1)


MODELS = {
    "unicycle": Unicycle,
    "single-integrator": SingleIntegrator2D,
    "double-integrator": DoubleIntegrator2D,
    "dynamic-unicycle": DynamicUnicycle,
    "bicycle": KinematicBicycle,
}
"""The models a scenario names (its ``"dynamics"`` field), with the keyword parameters of each class."""


def make_dynamics(name: str, dt: float, **params) -> ControlAffineDynamics:
    """The model ``name`` of :data:`MODELS` with time step ``dt`` and its parameters (e.g. ``wheelbase``).

    Raises:
        ValueError: an unknown name or parameter.
    """
    if name not in MODELS:
        raise ValueError(f"dynamics: must be one of {sorted(MODELS)}, got {name!r}")
    cls = MODELS[name]
    import inspect

    allowed = [p for p in inspect.signature(cls).parameters if p != "dt"]
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise ValueError(f"dynamics {name!r}: unknown parameter(s) {unknown}; valid: {allowed}")
    return cls(dt=dt, **params)
