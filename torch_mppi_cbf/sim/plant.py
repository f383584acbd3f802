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

    :meth:`step` is the plant step of every closed loop of the package (single episodes, batches of
    environments, the differentiable tuning loop): saturation at the actuator limits, the disturbance,
    the model's step.

    One environment (``envs=None``, the default): one generator draws the disturbance of every state
    given to :meth:`step` (one draw per state). ``E`` environments (``envs=E``): states carry the
    environment dimension first, ``x (E, ..., n)``, and each environment draws from its own generator
    with its own ``sigma``, so an environment's disturbance does not depend on the others (or on how many
    run beside it).

    Args:
        dynamics: the model whose ``step(x, u)`` is executed (module docstring).
        disturbance: standard deviation ``sigma`` of ``w`` per control channel: a number or ``m`` numbers
            ``>= 0`` (default 0: deterministic); with ``envs=E`` also ``E`` rows of ``m`` numbers, one
            per environment.
        seed: seed of the plant's generator (``None``: drawn from the OS; use :func:`plant_seed` to
            derive it from an episode seed); with ``envs=E``, ``E`` seeds (entries ``None`` drawn from the
            OS) or ``None`` for all.
        dtype: the dtype states are stepped in (default float64, the runner's bookkeeping precision).
        u_min, u_max: actuator limits (``m`` numbers, ``+-inf`` for none, or ``None``): the commanded
            control saturates there before the disturbance is added.
        envs: ``None`` (one environment) or the number of environments ``E``.

    Raises:
        ValueError: an invalid ``disturbance``, ``seed``, limit or ``envs``, naming the argument.

    Example:
        >>> from torch_mppi_cbf.dynamics import Unicycle
        >>> plant = Plant(Unicycle(), disturbance=0.0)
        >>> plant.step(torch.zeros(3, dtype=torch.float64), torch.tensor([2.0, 0.0], dtype=torch.float64))
        tensor([0.1000, 0.0000, 0.0000], dtype=torch.float64)
        >>> two = Plant(Unicycle(), [[0.0, 0.0], [0.5, 0.5]], seed=[1, 2], envs=2)
        >>> two.noise((2,), torch.zeros(2))[0].tolist()
        [0.0, 0.0]
    """

    def __init__(self, dynamics, disturbance=0.0, *, seed=None, dtype: torch.dtype = torch.float64,
                 u_min=None, u_max=None, envs: int | None = None) -> None:
        self.dynamics = dynamics
        m = dynamics.control_dim
        if envs is not None and (isinstance(envs, bool) or not isinstance(envs, int) or envs < 1):
            raise ValueError(f"envs: expected a positive integer or None, got {envs!r}")
        self.envs = envs
        rows = _rows(disturbance, m, envs)
        self.disturbance = rows[0] if envs is None else tuple(rows)
        lims = []
        for name, value, fill in (("u_min", u_min, -math.inf), ("u_max", u_max, math.inf)):
            t = torch.full((m,), fill, dtype=dtype) if value is None else torch.as_tensor(value, dtype=dtype)
            if t.shape != (m,) or bool(torch.isnan(t).any()):
                raise ValueError(f"{name}: expected {m} numbers (+-inf allowed) or None, got {value!r}")
            lims.append(t)
        self.u_min, self.u_max = lims
        self.limited = bool(torch.isfinite(self.u_min).any() or torch.isfinite(self.u_max).any())
        self.dtype = dtype
        # sigma in the plant's dtype (as it is stepped), applied to float64 draws
        self._sigma = torch.tensor(rows, dtype=dtype)
        self._noisy = [any(s > 0 for s in row) for row in rows]
        self.stochastic = any(self._noisy)
        self.generators = [torch.Generator() for _ in rows]
        self.reset(seed)

    @property
    def generator(self) -> torch.Generator:
        """The generator of a one-environment plant."""
        if self.envs is not None:
            raise ValueError(f"generator: a plant of envs={self.envs} environments has one per environment (generators)")
        return self.generators[0]

    def reset(self, seed=None) -> None:
        """Reseed the generator(s): ``seed`` as in the constructor (``None``: from the OS)."""
        seeds = _seeds(seed, self.envs)
        for g, s in zip(self.generators, seeds):
            if s is None:
                g.seed()
            else:
                g.manual_seed(int(s))

    def noise(self, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        """``w`` of shape ``(*shape, m)`` in the dtype and on the device of ``like`` (zeros if deterministic).

        With ``E`` environments ``shape`` starts with ``E`` and environment ``e``'s entries are drawn from
        its own generator (none drawn for a deterministic environment).

        Raises:
            ValueError: with ``E`` environments, a ``shape`` that does not start with ``E``.
        """
        m = self.dynamics.control_dim
        if self.envs is None:
            if not self.stochastic:
                return like.new_zeros((*shape, m))
            eps = torch.randn((*shape, m), generator=self.generators[0], dtype=torch.float64)
            return (eps * self._sigma[0].to(torch.float64)).to(dtype=like.dtype, device=like.device)
        if not shape or shape[0] != self.envs:
            raise ValueError(f"shape: expected the environment dimension {self.envs} first, got {tuple(shape)}")
        rest = (*shape[1:], m)
        w = [torch.randn(rest, generator=g, dtype=torch.float64) * s.to(torch.float64) if noisy
             else torch.zeros(rest, dtype=torch.float64)
             for g, s, noisy in zip(self.generators, self._sigma, self._noisy)]  # fmt: skip
        return torch.stack(w).to(dtype=like.dtype, device=like.device)

    def saturate(self, u: torch.Tensor) -> torch.Tensor:
        """``sat(u)``: the commanded control clamped to the actuator limits (``u`` itself without limits)."""
        if not self.limited:
            return u
        return torch.minimum(torch.maximum(u, self.u_min.to(u)), self.u_max.to(u))

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x' = step(x, sat(u) + w)``: ``x (..., n)``, ``u (..., m)`` -> ``(..., n)``; one draw of ``w`` per
        state (:meth:`noise`), ``sat`` the clamp to the actuator limits (:meth:`saturate`)."""
        w = self.noise(tuple(u.shape[:-1]), u)
        return self.dynamics.step(x, self.saturate(u) + w)

    __call__ = step

    def __repr__(self) -> str:
        envs = "" if self.envs is None else f", envs={self.envs}"
        dist = list(self.disturbance) if self.envs is None else [list(r) for r in self.disturbance]
        return f"Plant({type(self.dynamics).__name__}, disturbance={dist}{envs})"


def _rows(disturbance, m: int, envs: int | None) -> list[tuple[float, ...]]:
    """The disturbance as one row per environment (one row without ``envs``)."""
    if isinstance(disturbance, torch.Tensor):
        disturbance = disturbance.tolist()
    nested = isinstance(disturbance, (list, tuple)) and len(disturbance) > 0 and all(
        isinstance(r, (list, tuple)) for r in disturbance)
    if envs is None or not nested:
        row = check_disturbance(disturbance, m)
        return [row] * (envs or 1)
    if len(disturbance) != envs:
        raise ValueError(f"disturbance: expected {envs} rows (one per environment), got {len(disturbance)}")
    return [check_disturbance(r, m, f"disturbance[{e}]") for e, r in enumerate(disturbance)]


def _seeds(seed, envs: int | None) -> list:
    """``seed`` as one entry per generator, validated."""
    def one(s, name):
        if s is not None and (isinstance(s, bool) or not isinstance(s, int)):
            raise ValueError(f"{name}: expected an int or None, got {s!r}")
        return s

    if envs is None:
        return [one(seed, "seed")]
    if seed is None:
        return [None] * envs
    if isinstance(seed, (str, bytes)) or not hasattr(seed, "__len__") or len(seed) != envs:
        raise ValueError(f"seed: expected {envs} seeds (one per environment) or None, got {seed!r}")
    return [one(s, f"seed[{e}]") for e, s in enumerate(seed)]
