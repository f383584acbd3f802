r"""Machinery shared by the sampling controllers: options, buffers, noise, constraint rows, the MPPI update law.

Every controller of this package runs, per call ``u = ctrl(x, t)`` and for ``E`` independent environments
at once (``x`` of shape ``(E, n)``; a single state ``(n,)`` is ``E = 1`` squeezed):

1. draw ``eps ~ N(0, I)`` of shape ``(E, K, T, m)`` from the controller's generator;
2. roll out ``K`` perturbed copies of the nominal sequence ``U (E, T, m)`` (:meth:`SamplingController._rollout`,
   the only Python loop is over the horizon; horizon step ``k`` is evaluated at time ``t + k dt``), giving
   perturbations ``delta u (E, K, T, m)`` and costs ``S (E, K)``;
3. apply the update law, paper eq. ``discrete_update_law``,

   .. math::

       U \leftarrow U + \sum_k w_k\,\delta u_k,\qquad
       w_k = \frac{\exp(-(S_k - \min_l S_l)/\lambda)}{\sum_j \exp(-(S_j - \min_l S_l)/\lambda)} ,

   where subtracting ``min S`` (Algorithm 1's ``beta``) is the log-sum-exp shift that keeps the weights
   finite for any ``lambda``;
4. output ``U_0`` (filtered by :class:`~torch_mppi_cbf.controllers.ShieldedMPPI`, and by MPPI-CBF when it
   knows a disturbance), then shift the sequence, ``U_i <- U_{i+1}``, ``U_{T-1} <- u_init`` (Algorithm 1's
   last lines).

If anything non-finite appears in the update, the environment keeps its previous nominal (reported in
``ctrl.last.fallback``), so actions are never NaN.

**Time.** ``ctrl(x, t)`` takes the current time ``t`` in seconds (a float, or a tensor ``()`` / ``(E,)``).
Without ``t`` the controller uses its own clock: 0 at construction and after :meth:`~SamplingController.reset`,
advanced by ``dynamics.dt`` after every call. Only time-varying barriers (moving obstacles) read it.

**Constraint rows** (:meth:`SamplingController.rows`): the CBF condition (:mod:`torch_mppi_cbf.conditions`)
of every barrier row, then one row per finite action limit, all as ``A d >= b`` on the perturbation ``d``
of the applied control.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from ..barriers import Barrier
from ..conditions import (
    CONDITIONS,
    RELATIVE_DEGREE,
    LinearClassK,
    Rows,
    cbf_rows,
    chance_margin,
    check_gain,
    lie_derivatives,
    limit_rows,
)
from ..costs import CollisionPenalty, FunctionCost
from ..dynamics import ControlAffineDynamics
from ..safe_distribution import BACKENDS, DEFAULT_BACKEND, FORMS, chance_constant

__all__ = [
    "CONDITIONS",
    "DEFAULT_ALPHA",
    "DEFAULT_GAMMA",
    "DEFAULT_LAMBDA",
    "Diagnostics",
    "SamplingController",
]

# Chosen by measurement with scripts/tune_alpha.py (table in the project report / BENCHMARKS.md).
DEFAULT_ALPHA = 5.0
DEFAULT_LAMBDA = 1.0
DEFAULT_GAMMA = 0.3
COST_CHUNK_BYTES = 2**20
"""Eager rollouts evaluate the running cost on chunks of horizon steps whose largest temporaries take
about this many bytes, ``E K (2 J + n + m)`` entries per step (the barrier's offsets ``p - o_j`` have two per
row): the whole rollout at once for small batches, where fewer operations win, single steps for large
ones, where temporaries beyond the cache cost more than the operations saved (chosen by timing MPPI on the
unicycle, K from 10^2 to 10^4, J = 3 and 20, float32 and float64: a budget in bytes serves both dtypes)."""
VOID_ROW_TOL = 1e-9
"""A barrier row with ``max |L_g h| <= VOID_ROW_TOL (1 + |h|)`` at every state of a call is void (relative degree > 1)."""


@dataclass(frozen=True, eq=False)
class Diagnostics:
    """What the last control step did. Holds references to tensors the step computed anyway; the
    derived quantities (``ess``, ``safe_fraction``, ``max_slack``) are computed only when read.

    Shapes are given for a batch of ``E`` environments; for a single state ``(n,)`` the leading ``E``
    is dropped.

    Attributes:
        states: ``(E, K, T+1, n)`` sample trajectories including the start state.
        perturbations: ``(E, K, T, m)`` sampled ``delta u`` (applied control = nominal + perturbation).
        costs: ``(E, K)`` rollout costs ``S``.
        weights: ``(E, K)`` normalised weights of eq. ``discrete_update_law``.
        status: ``(E, K, T)`` int64 :class:`~torch_mppi_cbf.Status` of each safe-distribution solve
            (zeros for controllers that solve none).
        slack: ``(E, K, T, J)`` slack of each solve (zeros for controllers that solve none); ``J`` counts
            the barrier rows and then the action-limit rows.
        nominal: ``(E, T, m)`` the updated sequence before the shift; ``nominal[..., 0, :]`` is the
            unfiltered action.
        action: ``(E, m)`` the returned action.
        fallback: ``(E,)`` bool, the update was non-finite and the previous nominal was used.
        filter_slack: ``(E, J)`` violation of the action filter's constraints (``None`` without a filter).
        filter_status: ``(E,)`` int64 status of the action filter (``None`` without a filter).
        time: ``(E,)`` time of the call (horizon step ``k`` is at ``time + k dt``).
        dt: the dynamics' time step.
    """

    states: torch.Tensor
    perturbations: torch.Tensor
    costs: torch.Tensor
    weights: torch.Tensor
    status: torch.Tensor
    slack: torch.Tensor
    nominal: torch.Tensor
    action: torch.Tensor
    fallback: torch.Tensor
    filter_slack: torch.Tensor | None = None
    filter_status: torch.Tensor | None = None
    barrier: Barrier | None = field(default=None, repr=False)
    time: torch.Tensor | None = None
    dt: float = 0.0

    @property
    def ess(self) -> torch.Tensor:
        """``(E,)`` effective sample size ``1 / sum_k w_k^2``."""
        return 1.0 / (self.weights.detach() ** 2).sum(-1)

    @property
    def safe_fraction(self) -> torch.Tensor:
        """``(E,)`` fraction of samples whose predicted states (steps ``1..T``) all have ``min_j h_j >= 0``
        (each at its predicted time)."""
        states = self.states[..., 1:, :].detach()  # (E, K, T, n)
        t = None
        if self.barrier.time_varying and self.time is not None:
            T = states.shape[-2]
            steps = torch.arange(1, T + 1, dtype=states.dtype, device=states.device) * self.dt
            t = self.time.to(states.dtype)[..., None, None] + steps  # (E, 1, T)
        h = self.barrier(states, t)  # (E, K, T, J)
        return (h.amin(-1).amin(-1) >= 0).to(h.dtype).mean(-1)

    @property
    def max_slack(self) -> torch.Tensor:
        """``()`` largest slack of any solve in the step (the action filter's included)."""
        s = self.slack.detach().amax() if self.slack.numel() else self.slack.new_zeros(())
        if self.filter_slack is not None and self.filter_slack.numel():
            s = torch.maximum(s, self.filter_slack.detach().amax())
        return s

    @property
    def min_slack_violation(self) -> torch.Tensor:
        """Alias of :attr:`max_slack` (the contract's name for logging)."""
        return self.max_slack


def perturb(eps: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
    """``L eps`` for draws ``eps (..., m)`` and a factor ``L (m, m)``: ``F.linear`` (the least overhead for
    small batches; as fast as a matmul for large ones)."""
    return F.linear(eps, L)


def available_memory(device: torch.device | str = "cpu") -> int | None:
    """Bytes available for new tensors on ``device``: ``MemAvailable`` of ``/proc/meminfo`` (else
    ``os.sysconf`` free pages) for the CPU, free plus cached-unused memory for CUDA; ``None`` if unknown."""
    device = torch.device(device)
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free + torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device))
    if device.type != "cpu":
        return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _is_real(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _positive_int(name: str, value) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value!r}")
    return value


def _choice(name: str, value, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name}: must be one of {set(choices)}, got {value!r}")
    return value


def _limits(u_min, u_max, m: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """``(m,)`` lower and upper limits (``-inf`` / ``inf`` where absent), validated."""
    out = []
    for name, value, fill in (("u_min", u_min, -math.inf), ("u_max", u_max, math.inf)):
        if value is None:
            out.append(torch.full((m,), fill, dtype=dtype))
            continue
        try:
            t = torch.as_tensor(value, dtype=dtype)
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{name}: expected {m} numbers (+-inf allowed), got {value!r}") from err
        if t.dim() == 0:
            t = t.expand(m)
        if t.shape != (m,):
            raise ValueError(f"{name}: expected shape ({m},) (one limit per control channel), got {tuple(t.shape)}")
        if bool(torch.isnan(t).any()) or bool((t == -fill).any()):
            raise ValueError(f"{name}: expected numbers or {fill} (no limit), got {t.tolist()}")
        out.append(t.clone())
    lo, hi = out
    if bool((lo > hi).any()):
        raise ValueError(f"u_min, u_max: expected u_min <= u_max per channel, got {lo.tolist()} and {hi.tolist()}")
    return lo, hi


def _disturbance_factor(value, m: int, dtype: torch.dtype) -> torch.Tensor | None:
    """``(m, m)`` factor ``L`` of the disturbance ``w = L eps`` from ``(m,)`` standard deviations or ``(m, m)``."""
    if value is None:
        return None
    try:
        t = torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"disturbance_sigma: expected ({m},) standard deviations or an ({m}, {m}) factor, got {value!r}") from err
    if t.dim() == 0:
        t = t.expand(m)
    if t.shape == (m,):
        if not bool(torch.isfinite(t).all()) or bool((t < 0).any()):
            raise ValueError(f"disturbance_sigma: expected finite standard deviations >= 0, got {t.tolist()}")
        return torch.diag(t)
    if t.shape != (m, m):
        raise ValueError(f"disturbance_sigma: expected shape ({m},) or ({m}, {m}), got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError("disturbance_sigma: expected finite values, got NaN or inf")
    return t.clone()


class SamplingController(nn.Module):
    """Base class of :class:`MPPI`, :class:`ShieldedMPPI`, :class:`MPPICBF` and :class:`FilteredMPPI`
    (module docstring).

    Args:
        dynamics: the model, state ``(n,)``, control ``(m,)``: a :class:`~torch_mppi_cbf.dynamics.ControlAffineDynamics`
            (the package's models, or :class:`~torch_mppi_cbf.dynamics.FunctionDynamics` around a plain
            ``step(x, u)`` function).
        cost: running cost ``q(x, u, dynamics) -> (...)``, e.g. :class:`~torch_mppi_cbf.costs.GoalCost`, or a
            plain function ``q(x, u)`` (pytorch_mppi's ``running_cost``; wrapped in
            :class:`~torch_mppi_cbf.costs.FunctionCost`). Evaluated inside the horizon loop on chunks
            of steps, ``(E, c, K, n)`` (one step, ``(E, K, n)``, when compiled), so it must broadcast over
            leading dimensions and treat each state independently.
        barrier: the safe set ``{h >= 0}`` (:class:`~torch_mppi_cbf.barriers.Barrier`, ``J`` rows).
        num_samples: ``K``.
        horizon: ``T``.
        lambda_: temperature ``lambda > 0`` of eq. ``discrete_update_law``.
        noise_sigma: ``(m, m)`` covariance ``Sigma_0`` of the perturbations, default identity (paper).
        delta: violation probability; the default ``c`` is ``Phi^{-1}(1 - delta)``.
        alpha: class-K gain, ``alpha(h) = alpha h``: a float (learnable, log-parametrised,
            :attr:`log_alpha`), or an ``nn.Module`` ``k(h, x) -> (..., J)`` returning a positive gain per
            row (``alpha(h) = k(h, x) h``, learnable with the module's parameters, :attr:`alpha_net`).
            For ``condition="hocbf"`` the gain of ``psi_1 = dh/dt + L_f h + alpha h``.
        alpha2: the second gain of ``condition="hocbf"`` (``L_f psi_1 + L_g psi_1 u >= -alpha2 psi_1``),
            a float or a module like ``alpha``; default ``alpha``'s float value (or ``DEFAULT_ALPHA``).
        c: trust-region constant (learnable, log-parametrised), default ``Phi^{-1}(1 - delta)``.
        gamma: decay ``gamma in (0, 1]`` of ``condition="discrete"``.
        form: ``"gaussian"`` or ``"paper"`` chance constraint (see :mod:`torch_mppi_cbf.safe_distribution`).
        backend: ``"native"`` or ``"cvxpylayers"`` safe-distribution solver.
        condition: ``"continuous"`` (the paper's ``dh/dt + L_f h + L_g h v >= -alpha h``), ``"discrete"``
            (``h(x_{t+1}) >= (1 - gamma) h(x_t)`` linearised around the nominal next state) or ``"hocbf"``
            (relative degree two, :func:`~torch_mppi_cbf.conditions.hocbf_rows`).
        u_min, u_max: ``(m,)`` action limits (``-inf`` / ``inf`` allowed; default none). MPPI clamps the
            sampled and returned controls; MPPI-CBF and the shield add them as rows of their program and
            the returned action always respects them.
        disturbance_sigma: ``(m,)`` standard deviations or an ``(m, m)`` factor ``L`` of a disturbance
            ``w = L eps`` on the applied control (the executed plant's); used by the shield and MPPI-CBF
            (see there). Default none.
        collision_penalty: weight of the indicator ``1[min_j h_j(x) < 0]`` added to the running cost;
            default per controller (``1e4`` for MPPI and the shield, ``0`` for MPPI-CBF).
        slack_penalty: rho of the safe-distribution program.
        u_init: ``(m,)`` value appended to the shifted nominal, default zeros.
        detach_nominal: detach the nominal sequence between calls (default), so each call's graph
            (action w.r.t. ``alpha``, ``c``) is independent of the previous ones. With False the graph
            spans calls (backpropagation through the closed loop): backpropagate once over the window,
            or call :meth:`detach_` after each backward.
        seed: seed of the controller's own generator (reproducible runs).
        generator: a ``torch.Generator`` to draw from instead (exclusive with ``seed``).
        num_envs: fix the batch ``E``; by default it is taken from the first call after construction
            or :meth:`reset` (``(n,)`` -> single, ``(E, n)`` -> ``E``).
        compile: run each horizon step as one ``torch.compile(fullgraph=True)`` graph (compiled on the
            first call per shape, dtype and device, then cached; see ``docs/controllers.md`` for the
            compile time and when it pays). Default False (eager).

    Raises:
        ValueError: an unknown option or an invalid value, naming the argument; a barrier whose rows are
            structurally void for the condition (relative degree two with a first-order condition, or
            one with ``condition="hocbf"``).
    """

    _default_collision_penalty: float = 1e4
    _uses_cbf: bool = True
    """The controller imposes the CBF condition (MPPI only penalises collisions)."""
    _reports: bool = True
    """The horizon step reports a status and slack per sample (MPPI solves nothing: zeros)."""
    _finite_perturbations: bool = False
    """The perturbations are finite by construction (MPPI: the noise scale times normal draws, clamped to
    the limits), so the update skips the pass that zeroes non-finite ones (a pass over ``(E, K, T, m)``)."""
    _step_workspace: int = 32
    """Temporaries of one horizon step alive at once, in units of a sample's per-step data
    ``J (m + 1) + m^2 + n + m`` (:meth:`memory_estimate`; calibrated against the peaks that
    ``scripts/bench_controllers.py`` measures)."""
    _OPTIONS = (
        "num_samples", "horizon", "lambda_", "noise_sigma", "delta", "alpha", "alpha2", "c", "gamma", "form",
        "backend", "condition", "u_min", "u_max", "disturbance_sigma", "collision_penalty", "slack_penalty",
        "u_init", "detach_nominal", "seed", "generator", "num_envs", "compile",
    )  # fmt: skip

    def __init__(
        self,
        dynamics: ControlAffineDynamics,
        cost: nn.Module,
        barrier: Barrier,
        *,
        num_samples: int = 100,
        horizon: int = 20,
        lambda_: float = DEFAULT_LAMBDA,
        noise_sigma=None,
        delta: float = 0.002,
        alpha=DEFAULT_ALPHA,
        alpha2=None,
        c: float | None = None,
        gamma: float = DEFAULT_GAMMA,
        form: str = "gaussian",
        backend: str = DEFAULT_BACKEND,
        condition: str = "continuous",
        u_min=None,
        u_max=None,
        disturbance_sigma=None,
        collision_penalty: float | None = None,
        slack_penalty: float = 1e4,
        u_init=None,
        detach_nominal: bool = True,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        num_envs: int | None = None,
        compile: bool = False,  # noqa: A002 (the option's name)
        **unknown,
    ) -> None:
        super().__init__()
        if unknown:
            raise ValueError(
                f"{type(self).__name__}: unknown option(s) {sorted(unknown)}; valid options are "
                + ", ".join(self._options())
            )
        if not isinstance(dynamics, ControlAffineDynamics):
            raise ValueError(f"dynamics: expected a ControlAffineDynamics, got {type(dynamics).__name__}")
        if not isinstance(cost, nn.Module):
            if not callable(cost):
                raise ValueError(f"cost: expected an nn.Module cost(x, u, dynamics) or a callable fn(x, u), got {type(cost).__name__}")
            cost = FunctionCost(cost)
        if not isinstance(barrier, Barrier):
            raise ValueError(f"barrier: expected a Barrier, got {type(barrier).__name__}")
        self.dynamics, self.cost, self.barrier = dynamics, cost, barrier
        n, m = dynamics.state_dim, dynamics.control_dim
        self.state_dim, self.control_dim = n, m
        self.num_samples = _positive_int("num_samples", num_samples)
        self.horizon = _positive_int("horizon", horizon)
        if not (_is_real(lambda_) and lambda_ > 0):
            raise ValueError(f"lambda_: expected a finite float > 0, got {lambda_!r}")
        self.lambda_ = float(lambda_)
        c_default = chance_constant(delta)  # validates delta
        self.delta = float(delta)
        if c is not None:
            check_gain("c", c)
        if not (_is_real(gamma) and 0 < gamma <= 1):
            raise ValueError(f"gamma: expected a float in (0, 1], got {gamma!r}")
        self.gamma = float(gamma)
        self.form = _choice("form", form, FORMS)
        self.backend = _choice("backend", backend, BACKENDS)
        self.condition = _choice("condition", condition, CONDITIONS)
        if collision_penalty is None:
            collision_penalty = self._default_collision_penalty
        if not (_is_real(collision_penalty) and collision_penalty >= 0):
            raise ValueError(f"collision_penalty: expected a finite float >= 0, got {collision_penalty!r}")
        self.penalty = CollisionPenalty(barrier, collision_penalty) if collision_penalty > 0 else None
        if not (_is_real(slack_penalty) and slack_penalty > 0):
            raise ValueError(f"slack_penalty: expected a finite float > 0, got {slack_penalty!r}")
        self.slack_penalty = float(slack_penalty)
        if not isinstance(detach_nominal, bool):
            raise ValueError(f"detach_nominal: expected a bool, got {detach_nominal!r}")
        self.detach_nominal = detach_nominal
        if seed is not None and generator is not None:
            raise ValueError("seed, generator: give at most one of them")
        if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
            raise ValueError(f"seed: expected an int or None, got {seed!r}")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(f"generator: expected a torch.Generator or None, got {type(generator).__name__}")
        self._seed, self._generator = seed, generator
        if num_envs is not None:
            _positive_int("num_envs", num_envs)
        self.num_envs = num_envs
        if not isinstance(compile, bool):
            raise ValueError(f"compile: expected a bool, got {compile!r}")
        self.compile_rollout = compile

        dtype = torch.get_default_dtype()
        # Class-K gains: a learnable log-parametrised scalar, or a module k(h, x) > 0 per row.
        self.log_alpha, self.alpha_net = self._gain_param("alpha", alpha, dtype)
        self.log_alpha2, self.alpha2_net = None, None
        if self.condition == "hocbf":
            if alpha2 is None:
                alpha2 = alpha if not isinstance(alpha, nn.Module) else DEFAULT_ALPHA
            self.log_alpha2, self.alpha2_net = self._gain_param("alpha2", alpha2, dtype)
        elif alpha2 is not None:
            raise ValueError(f"alpha2: only used with condition='hocbf', got condition={self.condition!r}")
        self._check_relative_degree()

        sigma = torch.eye(m, dtype=dtype) if noise_sigma is None else torch.as_tensor(noise_sigma, dtype=dtype)
        if sigma.shape != (m, m):
            raise ValueError(f"noise_sigma: expected an ({m}, {m}) covariance, got shape {tuple(sigma.shape)}")
        if not (bool(torch.isfinite(sigma).all()) and torch.allclose(sigma, sigma.mT)):
            raise ValueError("noise_sigma: expected a finite symmetric matrix")
        if torch.linalg.cholesky_ex(sigma).info.item() != 0:
            raise ValueError("noise_sigma: expected a positive definite matrix")
        u0 = torch.zeros(m, dtype=dtype) if u_init is None else torch.as_tensor(u_init, dtype=dtype)
        if u0.shape != (m,) or not bool(torch.isfinite(u0).all()):
            raise ValueError(f"u_init: expected a finite tensor of shape ({m},), got shape {tuple(u0.shape)}")
        lo, hi = _limits(u_min, u_max, m, dtype)
        if bool(((u0 < lo) | (u0 > hi)).any()):
            raise ValueError(f"u_init: expected within [u_min, u_max] = [{lo.tolist()}, {hi.tolist()}], got {u0.tolist()}")
        self.has_limits = bool(torch.isfinite(lo).any() or torch.isfinite(hi).any())
        self.register_buffer("u_min", lo)
        self.register_buffer("u_max", hi)
        self.register_buffer("_lo_idx", torch.isfinite(lo).nonzero().flatten(), persistent=False)
        self.register_buffer("_hi_idx", torch.isfinite(hi).nonzero().flatten(), persistent=False)
        self.num_barrier_rows = barrier.num_constraints
        self.num_constraints = barrier.num_constraints + int(self._lo_idx.numel() + self._hi_idx.numel())
        self.register_buffer("disturbance_scale", _disturbance_factor(disturbance_sigma, m, dtype))
        self.register_buffer("noise_sigma", sigma)
        self.register_buffer("u_init", u0)
        self._batch: tuple[int, ...] | None = (num_envs,) if num_envs is not None else None
        self.register_buffer("nominal", u0.expand(*(self._batch or ()), self.horizon, m).clone())
        self.register_buffer("clock", torch.zeros(self._batch or (), dtype=dtype), persistent=False)
        self.log_c = nn.Parameter(torch.tensor(math.log(c if c is not None else c_default), dtype=dtype))
        self._void_checks = 3  # calls left on which void barrier rows are looked for (then never: no sync)
        self.last: Diagnostics | None = None
        self._check_memory(num_envs or 1, torch.device("cpu"), dtype)

    @classmethod
    def _options(cls) -> tuple[str, ...]:
        return cls._OPTIONS + getattr(cls, "_EXTRA_OPTIONS", ())

    def memory_estimate(self, num_envs: int = 1, dtype: torch.dtype | None = None) -> int:
        """Bytes one control step needs (without autograd): what the rollout keeps for the update law and
        :attr:`last` (draws ``eps`` and perturbations ``(E, K, T, m)``, states ``(E, K, T+1, n)``, status and
        slack ``(E, K, T, J)`` where solved) plus one horizon step's temporaries (``_step_workspace`` times a
        sample's per-step data). With gradients (``alpha``, ``c`` learned) every step's temporaries are
        kept for the backward pass: about ``T`` times the second part.

        Args:
            num_envs: ``E``.
            dtype: default the module's.
        """
        E, K, T = num_envs, self.num_samples, self.horizon
        n, m, J = self.state_dim, self.control_dim, self.num_constraints
        size = (dtype or self.noise_sigma.dtype).itemsize
        kept = E * K * (2 * T * m + (T + 1) * n) * size
        if self._reports:
            kept += E * K * T * (8 + J * size)
        return kept + E * K * self._step_workspace * (J * (m + 1) + m * m + n + m) * size

    def _check_memory(self, num_envs: int, device: torch.device, dtype: torch.dtype) -> None:
        need, free = self.memory_estimate(num_envs, dtype), available_memory(device)
        if free is not None and need > free:
            gib = 2.0**30
            raise ValueError(
                f"num_samples, horizon: K={self.num_samples}, T={self.horizon} with E={num_envs} environment(s) "
                f"(n={self.state_dim}, m={self.control_dim}, J={self.num_constraints}, {dtype}) need about "
                f"{need / gib:.3g} GiB per control step, more than the {free / gib:.3g} GiB available on {device}; "
                "reduce num_samples, horizon or num_envs"
            )

    @staticmethod
    def _gain_param(name: str, value, dtype):
        if isinstance(value, nn.Module):
            return None, value
        value = check_gain(name, value)
        return nn.Parameter(torch.tensor(math.log(value), dtype=dtype)), None

    def _check_relative_degree(self) -> None:
        """Structural check (an error here; the rollout warns where only the states show it)."""
        if not self._uses_cbf:
            return
        need = RELATIVE_DEGREE[self.condition]
        got = getattr(self.dynamics, "position_relative_degree", None)
        if got is None or not getattr(self.barrier, "position_only", False):
            return
        if need == 1 and got >= 2:
            raise ValueError(
                f"barrier: rows 0..{self.barrier.num_constraints - 1} have L_g h = 0 for {type(self.dynamics).__name__} "
                f"(the control enters the position only through its derivatives: relative degree {got}); the "
                f"condition {self.condition!r} would be void. Use condition='hocbf' (the higher-order CBF)."
            )
        if need == 2 and got == 1:
            raise ValueError(
                f"condition: 'hocbf' needs relative degree two, but {type(self.dynamics).__name__} has L_g h != 0 "
                "for this barrier (relative degree one); use condition='continuous' or 'discrete'"
            )

    # ----------------------------------------------------------------- parameters and derived tensors
    @property
    def alpha(self) -> torch.Tensor | None:
        """``()`` class-K gain ``exp(log_alpha) > 0`` (``None`` for a learned gain); assign a float to set it."""
        return None if self.log_alpha is None else self.log_alpha.exp()

    @alpha.setter
    def alpha(self, value: float) -> None:
        value = check_gain("alpha", value)
        if self.log_alpha is None:
            raise ValueError("alpha: this controller's gain is a module (alpha_net); set its parameters instead")
        with torch.no_grad():
            self.log_alpha.fill_(math.log(value))

    @property
    def alpha2(self) -> torch.Tensor | None:
        """``()`` second gain of ``condition="hocbf"`` (``None`` otherwise or when learned)."""
        return None if self.log_alpha2 is None else self.log_alpha2.exp()

    @alpha2.setter
    def alpha2(self, value: float) -> None:
        value = check_gain("alpha2", value)
        if self.log_alpha2 is None:
            raise ValueError("alpha2: only a scalar gain of condition='hocbf' can be set")
        with torch.no_grad():
            self.log_alpha2.fill_(math.log(value))

    @property
    def c(self) -> torch.Tensor:
        """``()`` trust-region constant ``exp(log_c) > 0``; assign a float to set it."""
        return self.log_c.exp()

    @c.setter
    def c(self, value: float) -> None:
        value = check_gain("c", value)
        with torch.no_grad():
            self.log_c.fill_(math.log(value))

    @property
    def noise_scale(self) -> torch.Tensor:
        """``(m, m)`` lower Cholesky factor ``L`` of ``noise_sigma`` (recomputed on every read, never stale)."""
        return torch.linalg.cholesky(self.noise_sigma)

    def class_k(self):
        """The class-K terms ``(alpha, alpha2)`` as callables ``(h, x) -> (..., J)`` (gains read once)."""
        return self._class_k(self.log_alpha, self.alpha_net), self._class_k(self.log_alpha2, self.alpha2_net)

    @staticmethod
    def _class_k(log_gain, net):
        if net is not None:
            return lambda h, x: net(h, x) * h
        if log_gain is None:
            return None
        return LinearClassK(log_gain.exp())

    def extra_repr(self) -> str:
        return (
            f"K={self.num_samples}, T={self.horizon}, lambda_={self.lambda_}, condition={self.condition!r}, "
            f"form={self.form!r}, backend={self.backend!r}"
        )

    # ----------------------------------------------------------------------------------- state handling
    def reset(self, seed: int | None = None) -> None:
        """Nominal sequence back to ``u_init``, clock to 0; with ``seed``, also reseed the generator.

        Unless ``num_envs`` was given, the batch shape is taken again from the next call.
        """
        if seed is not None:
            if not isinstance(seed, int) or isinstance(seed, bool):
                raise ValueError(f"seed: expected an int or None, got {seed!r}")
            self._seed, self._generator = seed, None
        self._batch = (self.num_envs,) if self.num_envs is not None else None
        self.nominal = self.u_init.expand(*(self._batch or ()), self.horizon, self.control_dim).clone()
        self.clock = self.clock.new_zeros(self._batch or ())
        self.last = None

    def detach_(self) -> "SamplingController":
        """Cut the graph carried by the nominal sequence (truncated backpropagation through time).

        With ``detach_nominal=False`` each call's action depends on the previous calls through the
        nominal, so a ``backward()`` per call would traverse (already freed) graphs of earlier calls:
        either backpropagate once through the whole window, or call ``detach_()`` after each backward.
        """
        self.nominal = self.nominal.detach()
        return self

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # The nominal's shape depends on the batch seen so far; adopt the saved one.
        saved = state_dict.get(prefix + "nominal")
        if isinstance(saved, torch.Tensor) and saved.shape != self.nominal.shape and saved.dim() >= 2:
            self.nominal = self.nominal.new_empty(saved.shape)
            self._batch = tuple(saved.shape[:-2])
            self.clock = self.clock.new_zeros(self._batch)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _generator_on(self, device: torch.device) -> torch.Generator:
        g = self._generator
        if g is None or g.device.type != device.type:
            new = torch.Generator(device=device)
            if g is not None:  # a user generator on another device seeds one on ours
                new.manual_seed(int(torch.randint(0, 2**62, (1,), generator=g)))
            elif self._seed is not None:
                new.manual_seed(self._seed)
            else:
                new.seed()
            self._generator = g = new
        return g

    def _prepare_state(self, x) -> tuple[torch.Tensor, bool]:
        ref = self.noise_sigma
        if not isinstance(x, torch.Tensor):
            try:
                x = torch.as_tensor(x)
            except (TypeError, ValueError, RuntimeError) as err:
                raise ValueError(f"x: expected a tensor of shape (n,) or (E, n), got {type(x).__name__}") from err
        if not (x.is_floating_point() or x.dtype in (torch.int32, torch.int64)):
            raise ValueError(f"x: expected a real tensor, got dtype {x.dtype}")
        n = self.state_dim
        if x.dim() not in (1, 2) or x.shape[-1] != n:
            raise ValueError(f"x: expected shape ({n},) or (E, {n}), got {tuple(x.shape)}")
        if not bool(torch.isfinite(x.detach()).all()):
            raise ValueError("x: expected finite state values, got NaN or inf")
        x = x.to(dtype=ref.dtype, device=ref.device)
        batch = tuple(x.shape[:-1])
        if self._batch is None:
            self._check_memory(max(1, math.prod(batch)), x.device, x.dtype)
            self._batch = batch
            self.nominal = self.u_init.expand(*batch, self.horizon, self.control_dim).clone()
            self.clock = self.clock.new_zeros(batch)
        elif batch != self._batch:
            want = f"({n},)" if self._batch == () else f"({self._batch[0]}, {n})"
            raise ValueError(
                f"x: expected shape {want} (the batch of this controller; call reset() to change it), "
                f"got {tuple(x.shape)}"
            )
        return x.reshape(-1, n), batch == ()

    def _prepare_time(self, t, E: int) -> torch.Tensor:
        """``(E,)`` times of the call: ``t`` (float, ``()`` or ``(E,)``) or the clock."""
        ref = self.noise_sigma
        if t is None:
            return self.clock.reshape(-1).expand(E)
        try:
            tt = torch.as_tensor(t, dtype=ref.dtype, device=ref.device)
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"t: expected a number or a tensor of shape () or ({E},), got {type(t).__name__}") from err
        if tt.shape not in ((), (E,)):
            raise ValueError(f"t: expected a number or a tensor of shape () or ({E},), got shape {tuple(tt.shape)}")
        if not bool(torch.isfinite(tt.detach()).all()):
            raise ValueError("t: expected a finite time, got NaN or inf")
        return tt.expand(E)

    # --------------------------------------------------------------------------------------- forward
    def forward(self, x, t=None) -> torch.Tensor:
        """One control step.

        Args:
            x: state ``(n,)`` or ``(E, n)`` (converted to the module's dtype and device).
            t: current time in seconds (float or tensor ``()`` / ``(E,)``); default the controller's
                clock (module docstring).

        Returns:
            action ``(m,)`` or ``(E, m)``; differentiable w.r.t. ``alpha`` and ``c`` where they enter.

        Raises:
            ValueError: wrong shape, non-finite state or time, or a batch other than the controller's.
        """
        x, single = self._prepare_state(x)
        E, K, T, m = x.shape[0], self.num_samples, self.horizon, self.control_dim
        time = self._prepare_time(t, E)
        U = self.nominal.reshape(E, T, m)
        eps = torch.randn(
            (E, K, T, m), generator=self._generator_on(x.device), dtype=x.dtype, device=x.device
        )
        states, du, S, status, slack = self._rollout(x, U, eps, time)
        S = torch.where(torch.isfinite(S), S, torch.inf)
        w = torch.softmax(-(S - S.amin(-1, keepdim=True)) / self.lambda_, -1)  # (E, K)
        if not self._finite_perturbations:
            du = torch.nan_to_num(du, nan=0.0, posinf=0.0, neginf=0.0)  # one pass (the same as a where on isfinite)
        # sum_k w_k du_k as one batched product on the layout the rollout made (time-major or not): no copy
        if du.is_contiguous():
            U_new = U + (w[:, None, :] @ du.reshape(E, K, T * m)).reshape(E, T, m)
        else:
            U_new = U + (w[:, None, None, :] @ du.transpose(1, 2)).squeeze(-2)
        ok = torch.isfinite(U_new).flatten(1).all(-1)  # all-infinite costs give NaN weights
        U_new = torch.where(ok[:, None, None], U_new, U)
        action, filter_slack, filter_status = self._filter(x, U_new[:, 0], time)
        shifted = torch.cat((U_new[:, 1:], self.u_init.expand(E, 1, m)), 1)
        self.nominal = (shifted.detach() if self.detach_nominal else shifted).reshape(self.nominal.shape)
        self.clock = (time.detach() + self.dynamics.dt).reshape(self.clock.shape)
        if self._void_checks > 0:
            self._void_checks -= 1
            self._warn_void_rows(states, time)
        pick = (lambda t: t[0]) if single else (lambda t: t)
        opt = (lambda t: None if t is None else pick(t))
        self.last = Diagnostics(
            states=pick(states), perturbations=pick(du), costs=pick(S), weights=pick(w),
            status=pick(status), slack=pick(slack), nominal=pick(U_new), action=pick(action),
            fallback=pick(~ok), filter_slack=opt(filter_slack), filter_status=opt(filter_status),
            barrier=self.barrier, time=pick(time), dt=self.dynamics.dt,
        )  # fmt: skip
        return pick(action)

    # ------------------------------------------------------------------------------ the horizon loop
    def _rollout(
        self, x: torch.Tensor, U: torch.Tensor, eps: torch.Tensor, t: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Roll out ``K`` samples per environment: the one horizon loop every controller shares.

        Each step ``k`` (:meth:`_step`) samples the applied controls (:meth:`_sample_step`, the controller's
        own part), advances the model and adds the running cost ``q(x_{k+1}, v_k)`` (plus the penalty) to
        ``S``: the cost is accumulated inside the loop on ``(E, K, n)`` tensors that stay in cache, never
        on the whole ``(E, K, T, n)`` rollout. States, perturbations, status and slack are written into
        preallocated buffers (no list of ``T`` tensors and no stack: one copy each). With ``compile=True``
        the step runs as one ``torch.compile(fullgraph=True)`` graph (:meth:`_compiled_step`).

        Args:
            x: ``(E, n)`` start states.
            U: ``(E, T, m)`` nominal sequences.
            eps: ``(E, K, T, m)`` standard-normal draws.
            t: ``(E,)`` times of the start states.

        Returns:
            states ``(E, K, T+1, n)``, perturbations ``(E, K, T, m)``, costs ``(E, K)``,
            status ``(E, K, T)`` and slack ``(E, K, T, J)``.
        """
        E, K, T, m = eps.shape
        n, J, dt = x.shape[-1], self.num_constraints, self.dynamics.dt
        compiled = self._compiled_step() if self.compile_rollout else None
        inv = self._loop_invariants(E * K)
        moving = self.barrier.time_varying
        te = t[:, None]  # (E, 1): time of the samples' start states
        xt = x.unsqueeze(1).expand(E, K, n)
        # time-major buffers (E, T, K, .): each step writes one contiguous block (a strided write into
        # (E, K, T, .) touches a cache line per sample); the returned views are (E, K, T, .)
        states = x.new_empty(E, T + 1, K, n)
        # open-loop samples (MPPI: they do not depend on the state) are drawn for the whole horizon at once
        # in eager mode: a few passes over (E, K, T, m) instead of a few small ops per step
        pre = None if compiled is not None else self._open_loop_samples(U, eps, inv)
        if pre is None:
            du = x.new_empty(E, T, K, m)
        else:
            v_all, du = pre  # (E, T, K, m)
        if self._reports:
            status = torch.zeros((E, T, K), dtype=torch.int64, device=x.device)
            slack = x.new_zeros(E, T, K, J)
        states[:, 0] = xt
        S = x.new_zeros(E, K)
        # eager: the cost of a chunk of steps at once, right after them (still in cache): one evaluation
        # of the whole rollout for small batches (fewest ops), a step at a time for large ones (least traffic)
        chunk = max(1, min(T, COST_CHUNK_BYTES // (E * K * (2 * self.num_barrier_rows + n + m) * x.element_size())))
        start = 0
        for k in range(T):
            tk = te + k * dt if moving else None
            if compiled is not None:
                xt, du_k, S, status_k, slack_k = compiled(xt, U[:, None, k], eps[:, :, k], tk, S, inv)
            elif pre is not None:
                xt = self.dynamics.step(xt, v_all[:, k])
            else:
                v, du_k, status_k, slack_k = self._sample_step(xt, U[:, None, k], eps[:, :, k], tk, inv)
                xt = self.dynamics.step(xt, v)
            states[:, k + 1] = xt
            if pre is None:
                du[:, k] = du_k
            if self._reports:
                status[:, k] = status_k
                slack[:, k] = slack_k
            if compiled is None and (k + 1 - start == chunk or k == T - 1):
                times = None
                if moving:  # (E, c, 1): the predicted states' times
                    times = te[:, :, None] + torch.arange(start + 1, k + 2, dtype=x.dtype, device=x.device)[:, None] * dt
                vs = v_all[:, start : k + 1] if pre is not None else U[:, start : k + 1, None] + du[:, start : k + 1]
                S = S + self._stage_cost(states[:, start + 1 : k + 2], vs, times).sum(1)
                start = k + 1
        if not self._reports:  # nothing is solved: views of one zero, no memory
            status = torch.zeros((), dtype=torch.int64, device=x.device).expand(E, K, T)
            slack = x.new_zeros(()).expand(E, K, T, J)
        else:
            status, slack = status.transpose(1, 2), slack.transpose(1, 2)
        return states.transpose(1, 2), du.transpose(1, 2), S, status, slack

    def _step(self, xt, ut, eps_k, tk, S, inv):
        """One horizon step: ``(x_{k+1}, delta u_k, S + q(x_{k+1}, v_k), status_k, slack_k)``.

        ``xt (E, K, n)``, ``ut (E, 1, m)``, ``eps_k (E, K, m)``, ``tk (E, 1)`` or ``None`` (static barrier),
        ``S (E, K)``, ``inv`` the tensors of :meth:`_loop_invariants`. Free of host synchronisation.
        """
        v, du_k, status_k, slack_k = self._sample_step(xt, ut, eps_k, tk, inv)
        xt = self.dynamics.step(xt, v)
        return xt, du_k, S + self._stage_cost(xt, v, None if tk is None else tk + self.dynamics.dt), status_k, slack_k

    def _compiled_step(self):
        """:meth:`_step` under ``torch.compile(fullgraph=True, dynamic=False)``, created once per controller;
        torch compiles it once per shape, dtype and device (and grad mode) and caches each graph."""
        fn = self.__dict__.get("_compiled")
        if fn is None:
            fn = self.__dict__["_compiled"] = torch.compile(self._step, fullgraph=True, dynamic=False)
        return fn

    def _loop_invariants(self, batch: int) -> tuple:
        """Tensors the horizon step needs, computed once per call for ``batch = E K`` samples."""
        return (self.noise_scale,)

    def _open_loop_samples(self, U, eps, inv):
        """Eager only: ``(v, delta u)``, both time-major ``(E, T, K, m)``, for controllers whose samples do not depend on the
        state (drawn for the whole horizon at once); ``None`` (the default): per step, :meth:`_sample_step`."""
        return None

    def _sample_step(self, xt, ut, eps_k, tk, inv):
        """The controller's part of a horizon step: applied controls ``v (E, K, m)``, perturbations
        ``delta u_k (E, K, m)`` (what the update law weighs), and ``status_k (E, K)``, ``slack_k (E, K, J)``
        (``None`` for controllers that solve nothing)."""
        raise NotImplementedError

    def _stage_cost(self, nxt: torch.Tensor, v: torch.Tensor, t: torch.Tensor | None) -> torch.Tensor:
        """``q(x_{k+1}, v_k) (+ penalty at x_{k+1})``, ``(...)``, the time ``t`` (broadcastable) placing the penalty
        of a time-varying barrier."""
        q = self.cost(nxt, v, self.dynamics)
        if self.penalty is not None:
            q = q + self.penalty(nxt, t)
        return q

    def _filter(self, x: torch.Tensor, u: torch.Tensor, t: torch.Tensor):
        """Post-process the action ``(E, m)`` at times ``t (E,)``; returns ``(action, filter_slack, filter_status)``."""
        return self.clamp(u), None, None

    def clamp(self, u: torch.Tensor) -> torch.Tensor:
        """``u`` clamped to ``[u_min, u_max]`` (the identity without limits)."""
        if not self.has_limits:
            return u
        return torch.minimum(torch.maximum(u, self.u_min), self.u_max)

    def _running_cost(self, states: torch.Tensor, v: torch.Tensor, t: torch.Tensor | None = None) -> torch.Tensor:
        """``S = sum_t q(x_{t+1}, v_t) (+ penalty)`` for states ``(E, K, T+1, n)``, controls ``(E, K, T, m)``, on the
        whole rollout at once: the reference the loop's accumulated cost (:meth:`_rollout`) is checked against.
        ``t (E,)`` places the collision penalty of a time-varying barrier at each predicted state's time."""
        nxt = states[:, :, 1:]
        return self._stage_cost(nxt, v, self._horizon_times(t, nxt, 1)).sum(-1)

    def _horizon_times(self, t: torch.Tensor | None, states: torch.Tensor, first: int):
        """Times ``(E, 1, T)`` of the predicted states ``(E, K, T, n)`` (steps ``first..first+T-1``), or
        ``None`` for a static barrier."""
        if t is None or not self.barrier.time_varying:
            return None
        T = states.shape[-2]
        steps = torch.arange(first, first + T, dtype=states.dtype, device=states.device) * self.dynamics.dt
        return t[:, None, None] + steps

    def rows(self, x: torch.Tensor, u: torch.Tensor, t=None, *, class_k=None) -> Rows:
        r"""Constraint rows ``A d >= b`` on a perturbation ``d`` of the control ``u`` (module docstring).

        The barrier rows of :attr:`condition` (:func:`~torch_mppi_cbf.conditions.cbf_rows`), then one row per
        finite action limit (:func:`~torch_mppi_cbf.conditions.limit_rows`).

        Args:
            x: ``(..., n)`` states.
            u: ``(..., m)`` controls around which the perturbation is taken (broadcastable to ``x``).
            t: time of ``x`` (``None``, float, or tensor broadcastable to ``x.shape[:-1]``).
            class_k: ``(alpha, alpha2)`` from :meth:`class_k` (callers in the horizon loop pass it once
                computed); default computed here.

        Returns:
            :class:`~torch_mppi_cbf.conditions.Rows`: ``A (..., J, m)``, ``b (..., J)`` and ``h (..., J_b)``
            (``J = J_b`` barrier rows plus the limit rows).
        """
        alpha, alpha2 = self.class_k() if class_k is None else class_k
        A, b, h = cbf_rows(self.condition, self.barrier, self.dynamics, x, u, t, alpha=alpha, alpha2=alpha2, gamma=self.gamma)
        if self.has_limits:
            shape = torch.broadcast_shapes(A.shape[:-2], u.shape[:-1])
            Al, bl = limit_rows(u.expand(*shape, u.shape[-1]), self.u_min, self.u_max, self._lo_idx, self._hi_idx)
            A = torch.cat((A.expand(*shape, *A.shape[-2:]), Al), -2)
            b = torch.cat((b.expand(*shape, b.shape[-1]), bl), -1)
        return Rows(A, b, h)

    def disturbance_margin(self, A: torch.Tensor) -> torch.Tensor:
        """``c ||L_w^T a_j||`` (or its square, ``form="paper"``) of the disturbance on the applied control,
        ``(..., J)``: zero without ``disturbance_sigma``."""
        if self.disturbance_scale is None:
            return A.new_zeros(()).expand(A.shape[:-1])
        return chance_margin(A, self.disturbance_scale, self.c, self.form)

    def _warn_void_rows(self, states: torch.Tensor, t: torch.Tensor) -> None:
        """Warn once if a barrier row is void (``L_g h = 0``) at every predicted state of a call while the
        condition needs relative degree one (the structural case is an error at construction)."""
        if not self._uses_cbf or RELATIVE_DEGREE[self.condition] != 1:
            return
        with torch.no_grad():
            xs = states.detach()
            u = self.nominal.reshape(-1, self.horizon, self.control_dim)
            u = torch.cat((u, u[:, -1:]), 1).reshape(*xs.shape[:1], 1, self.horizon + 1, self.control_dim)
            h, _, lgh = lie_derivatives(self.barrier, self.dynamics, xs, u, self._horizon_times(t, xs, 0))
            void = (lgh.abs().amax(-1) <= VOID_ROW_TOL * (1.0 + h.abs())).reshape(-1, h.shape[-1]).all(0)
        if bool(void.any()):
            self._void_checks = 0
            rows = void.nonzero().flatten().tolist()
            warnings.warn(
                f"{type(self).__name__}: barrier row(s) {rows} have L_g h = 0 at every predicted state of this "
                f"call: the {self.condition!r} CBF condition is void there (relative degree > 1). Use "
                "condition='hocbf' (the higher-order CBF) for barriers of relative degree two.",
                RuntimeWarning,
                stacklevel=3,
            )
