r"""The executed system: the paper's stochastic dynamics, discretised, with its own seeded generator.

Paper eq. ``dynamics``: ``dx = f(x) dt + G(x) (dW + u dt)``. Over a step ``dt`` the Brownian increment is
``Delta W ~ N(0, Sigma_W dt)``; writing it as ``w dt`` (a disturbance on the applied control, held over
the step), the Euler-Maruyama step is

.. math::

    x_{t+1} = x_t + \bigl(f(x_t) + G(x_t)\,(u_t + w_t)\bigr)\,\Delta t,
    \qquad w_t \sim \mathcal N\bigl(0, \operatorname{diag}(\sigma^2)\bigr),\quad \sigma^2 = \sigma_W^2 / \Delta t ,

so a disturbance of standard deviation ``sigma`` per control channel (the scenario field
``"disturbance"``) is a Brownian intensity ``sigma_W = sigma sqrt(dt)``. ``sigma = 0`` is the deterministic
plant every controller models. The disturbance is drawn from the plant's own generator, seeded per
episode and independent of the controller's, so a seed reproduces an episode exactly.

A plant steps any dynamics with ``step(x, u)`` (the control-affine models, or a plain step function
wrapped by :class:`~torch_mppi_cbf.dynamics.FunctionDynamics`): ``step(x, u + w)``. It is differentiable in
``x`` and ``u`` (the disturbance carries no gradient), so the tuning rollout backpropagates through it.
"""

from __future__ import annotations

import math

import torch

__all__ = ["Plant", "plant_seed", "check_disturbance"]

_PLANT_STREAM = 0x5EED_D157_0B5E
"""Offset that separates the plant's random stream from the controller's for the same episode seed."""


def plant_seed(seed: int) -> int:
    """The plant generator's seed for episode ``seed`` (a stream disjoint from the controller's ``seed``)."""
    return (int(seed) * 0x9E3779B1 + _PLANT_STREAM) % (2**63 - 1)


def check_disturbance(value, m: int, name: str = "disturbance") -> tuple[float, ...]:
    """``value`` (a number or ``m`` numbers, finite, ``>= 0``) as a tuple of ``m`` floats.

    Raises:
        ValueError: naming ``name``, for a wrong length, a non-number, a non-finite or negative entry.
    """
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * m
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise ValueError(f"{name}: expected a number or a list of {m} numbers (std per control channel), got {value!r}")
    if len(value) != m:
        raise ValueError(f"{name}: expected a number or {m} numbers (one per control channel), got {len(value)}: {list(value)!r}")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ValueError(f"{name}[{i}]: expected a finite number >= 0, got {v!r}")
        out.append(float(v))
    return tuple(out)


class Plant:
    """The executed (simulated) system with an optional Gaussian disturbance on the applied control.

    Args:
        dynamics: the model whose ``step(x, u)`` is executed (module docstring).
        disturbance: standard deviation ``sigma`` of ``w`` per control channel: a number or ``m`` numbers
            ``>= 0`` (default 0: deterministic).
        seed: seed of the plant's generator (``None``: drawn from the OS; use :func:`plant_seed` to
            derive it from an episode seed).
        dtype: the dtype states are stepped in (default float64, the runner's bookkeeping precision).
        u_min, u_max: actuator limits (``m`` numbers, ``+-inf`` for none, or ``None``): the commanded
            control saturates there before the disturbance is added.

    Raises:
        ValueError: an invalid ``disturbance`` or ``seed``.

    Example:
        >>> from torch_mppi_cbf.dynamics import Unicycle
        >>> plant = Plant(Unicycle(), disturbance=0.0)
        >>> plant.step(torch.zeros(3, dtype=torch.float64), torch.tensor([2.0, 0.0], dtype=torch.float64))
        tensor([0.1000, 0.0000, 0.0000], dtype=torch.float64)
    """

    def __init__(self, dynamics, disturbance=0.0, *, seed: int | None = None, dtype: torch.dtype = torch.float64,
                 u_min=None, u_max=None) -> None:
        self.dynamics = dynamics
        m = dynamics.control_dim
        self.disturbance = check_disturbance(disturbance, m)
        lims = []
        for name, value, fill in (("u_min", u_min, -math.inf), ("u_max", u_max, math.inf)):
            t = torch.full((m,), fill, dtype=dtype) if value is None else torch.as_tensor(value, dtype=dtype)
            if t.shape != (m,) or bool(torch.isnan(t).any()):
                raise ValueError(f"{name}: expected {m} numbers (+-inf allowed) or None, got {value!r}")
            lims.append(t)
        self.u_min, self.u_max = lims
        self.limited = bool(torch.isfinite(self.u_min).any() or torch.isfinite(self.u_max).any())
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise ValueError(f"seed: expected an int or None, got {seed!r}")
        self.dtype = dtype
        self._sigma = torch.tensor(self.disturbance, dtype=dtype)
        self.stochastic = any(s > 0 for s in self.disturbance)
        self.generator = torch.Generator()
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """Reseed the generator (``None``: from the OS)."""
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(int(seed))

    def noise(self, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        """``w`` of shape ``(*shape, m)`` in the dtype and on the device of ``like`` (zeros if deterministic)."""
        m = len(self.disturbance)
        if not self.stochastic:
            return like.new_zeros((*shape, m))
        eps = torch.randn((*shape, m), generator=self.generator, dtype=torch.float64)
        return (eps * self._sigma.to(torch.float64)).to(dtype=like.dtype, device=like.device)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x' = step(sat(u) + w)``: ``x (..., n)``, ``u (..., m)`` -> ``(..., n)``; one draw of ``w`` per state,
        ``sat`` the clamp to the actuator limits."""
        w = self.noise(tuple(u.shape[:-1]), u)
        if self.limited:
            u = torch.minimum(torch.maximum(u, self.u_min.to(u)), self.u_max.to(u))
        return self.dynamics.step(x, u + w)

    __call__ = step

    def __repr__(self) -> str:
        return f"Plant({type(self.dynamics).__name__}, disturbance={list(self.disturbance)})"
