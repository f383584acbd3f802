r"""Machinery shared by the sampling controllers: options, buffers, noise, the MPPI update law.

Every controller of this package runs, per call ``u = ctrl(x)`` and for ``E`` independent environments
at once (``x`` of shape ``(E, n)``; a single state ``(n,)`` is ``E = 1`` squeezed):

1. draw ``eps ~ N(0, I)`` of shape ``(E, K, T, m)`` from the controller's generator;
2. roll out ``K`` perturbed copies of the nominal sequence ``U (E, T, m)`` (:meth:`SamplingController._rollout`,
   the only Python loop is over the horizon), giving perturbations ``delta u (E, K, T, m)`` and costs
   ``S (E, K)``;
3. apply the update law, paper eq. ``discrete_update_law``,

   .. math::

       U \leftarrow U + \sum_k w_k\,\delta u_k,\qquad
       w_k = \frac{\exp(-(S_k - \min_l S_l)/\lambda)}{\sum_j \exp(-(S_j - \min_l S_l)/\lambda)} ,

   where subtracting ``min S`` (Algorithm 1's ``beta``) is the log-sum-exp shift that keeps the weights
   finite for any ``lambda``;
4. output ``U_0`` (filtered by :class:`~torch_mppi_cbf.controllers.ShieldedMPPI`), then shift the
   sequence, ``U_i <- U_{i+1}``, ``U_{T-1} <- u_init`` (Algorithm 1's last lines).

If anything non-finite appears in the update, the environment keeps its previous nominal (reported in
``ctrl.last.fallback``), so actions are never NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

from ..barriers import Barrier
from ..costs import CollisionPenalty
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

CONDITIONS = ("continuous", "discrete")

# Chosen by measurement with scripts/tune_alpha.py (table in the project report / BENCHMARKS.md).
DEFAULT_ALPHA = 5.0
DEFAULT_LAMBDA = 1.0
DEFAULT_GAMMA = 0.3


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
        slack: ``(E, K, T, J)`` slack of each solve (zeros for controllers that solve none).
        nominal: ``(E, T, m)`` the updated sequence before the shift; ``nominal[..., 0, :]`` is the
            unfiltered action.
        action: ``(E, m)`` the returned action.
        fallback: ``(E,)`` bool, the update was non-finite and the previous nominal was used.
        filter_slack: ``(E, J)`` violation of the shield's QP constraint (``None`` without a shield).
        filter_status: ``(E,)`` int64 status of the shield's QP (``None`` without a shield).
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

    @property
    def ess(self) -> torch.Tensor:
        """``(E,)`` effective sample size ``1 / sum_k w_k^2``."""
        return 1.0 / (self.weights.detach() ** 2).sum(-1)

    @property
    def safe_fraction(self) -> torch.Tensor:
        """``(E,)`` fraction of samples whose predicted states (steps ``1..T``) all have ``min_j h_j >= 0``."""
        h = self.barrier(self.states[..., 1:, :].detach())  # (E, K, T, J)
        return (h.amin(-1).amin(-1) >= 0).to(h.dtype).mean(-1)

    @property
    def max_slack(self) -> torch.Tensor:
        """``()`` largest slack of any solve in the step (the shield's QP included)."""
        s = self.slack.detach().amax() if self.slack.numel() else self.slack.new_zeros(())
        if self.filter_slack is not None:
            s = torch.maximum(s, self.filter_slack.detach().amax())
        return s

    @property
    def min_slack_violation(self) -> torch.Tensor:
        """Alias of :attr:`max_slack` (the contract's name for logging)."""
        return self.max_slack


# Upper bound on the gains alpha and c: exp(log_alpha) and alpha * h must stay finite in float32.
GAIN_MAX = 1e30


def _check_gain(name: str, value) -> float:
    if not (_is_real(value) and 0 < value < GAIN_MAX):
        raise ValueError(f"{name}: expected a finite float > 0 and < {GAIN_MAX:g}, got {value!r}")
    return float(value)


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


class SamplingController(nn.Module):
    """Base class of :class:`MPPI`, :class:`ShieldedMPPI` and :class:`MPPICBF` (module docstring).

    Args:
        dynamics: control-affine model, state ``(n,)``, control ``(m,)``.
        cost: running cost ``q(x, u, dynamics) -> (...)``, e.g. :class:`~torch_mppi_cbf.costs.GoalCost`.
        barrier: the safe set ``{h >= 0}`` (:class:`~torch_mppi_cbf.barriers.Barrier`, ``J`` rows).
        num_samples: ``K``.
        horizon: ``T``.
        lambda_: temperature ``lambda > 0`` of eq. ``discrete_update_law``.
        noise_sigma: ``(m, m)`` covariance ``Sigma_0`` of the perturbations, default identity (paper).
        delta: violation probability; the default ``c`` is ``Phi^{-1}(1 - delta)``.
        alpha: linear class-K gain, ``alpha(h) = alpha h`` (learnable, log-parametrised).
        c: trust-region constant (learnable, log-parametrised), default ``Phi^{-1}(1 - delta)``.
        gamma: decay ``gamma in (0, 1]`` of ``condition="discrete"``.
        form: ``"gaussian"`` or ``"paper"`` chance constraint (see :mod:`torch_mppi_cbf.safe_distribution`).
        backend: ``"native"`` or ``"cvxpylayers"`` safe-distribution solver.
        condition: ``"continuous"`` (the paper's ``L_f h + L_g h v >= -alpha h``) or ``"discrete"``
            (``h(x_{t+1}) >= (1 - gamma) h(x_t)`` linearised around the nominal next state).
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

    Raises:
        ValueError: an unknown option or an invalid value, naming the argument.
    """

    _default_collision_penalty: float = 1e4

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
        alpha: float = DEFAULT_ALPHA,
        c: float | None = None,
        gamma: float = DEFAULT_GAMMA,
        form: str = "gaussian",
        backend: str = DEFAULT_BACKEND,
        condition: str = "continuous",
        collision_penalty: float | None = None,
        slack_penalty: float = 1e4,
        u_init=None,
        detach_nominal: bool = True,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        num_envs: int | None = None,
        **unknown,
    ) -> None:
        super().__init__()
        if unknown:
            raise ValueError(
                f"{type(self).__name__}: unknown option(s) {sorted(unknown)}; valid options are num_samples, "
                "horizon, lambda_, noise_sigma, delta, alpha, c, gamma, form, backend, condition, "
                "collision_penalty, slack_penalty, u_init, detach_nominal, seed, generator, num_envs"
            )
        if not isinstance(dynamics, ControlAffineDynamics):
            raise ValueError(f"dynamics: expected a ControlAffineDynamics, got {type(dynamics).__name__}")
        if not isinstance(cost, nn.Module):
            raise ValueError(f"cost: expected an nn.Module cost(x, u, dynamics), got {type(cost).__name__}")
        if not isinstance(barrier, Barrier):
            raise ValueError(f"barrier: expected a Barrier, got {type(barrier).__name__}")
        self.dynamics, self.cost, self.barrier = dynamics, cost, barrier
        n, m = dynamics.state_dim, dynamics.control_dim
        self.state_dim, self.control_dim, self.num_constraints = n, m, barrier.num_constraints
        self.num_samples = _positive_int("num_samples", num_samples)
        self.horizon = _positive_int("horizon", horizon)
        if not (_is_real(lambda_) and lambda_ > 0):
            raise ValueError(f"lambda_: expected a finite float > 0, got {lambda_!r}")
        self.lambda_ = float(lambda_)
        c_default = chance_constant(delta)  # validates delta
        self.delta = float(delta)
        _check_gain("alpha", alpha)
        if c is not None:
            _check_gain("c", c)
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

        dtype = torch.get_default_dtype()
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
        self.register_buffer("noise_sigma", sigma)
        self.register_buffer("u_init", u0)
        self._batch: tuple[int, ...] | None = (num_envs,) if num_envs is not None else None
        self.register_buffer("nominal", u0.expand(*(self._batch or ()), self.horizon, m).clone())
        self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha), dtype=dtype))
        self.log_c = nn.Parameter(torch.tensor(math.log(c if c is not None else c_default), dtype=dtype))
        self.last: Diagnostics | None = None

    # ----------------------------------------------------------------- parameters and derived tensors
    @property
    def alpha(self) -> torch.Tensor:
        """``()`` class-K gain ``exp(log_alpha) > 0``; assign a float to set it."""
        return self.log_alpha.exp()

    @alpha.setter
    def alpha(self, value: float) -> None:
        value = _check_gain("alpha", value)
        with torch.no_grad():
            self.log_alpha.fill_(math.log(value))

    @property
    def c(self) -> torch.Tensor:
        """``()`` trust-region constant ``exp(log_c) > 0``; assign a float to set it."""
        return self.log_c.exp()

    @c.setter
    def c(self, value: float) -> None:
        value = _check_gain("c", value)
        with torch.no_grad():
            self.log_c.fill_(math.log(value))

    @property
    def noise_scale(self) -> torch.Tensor:
        """``(m, m)`` lower Cholesky factor ``L`` of ``noise_sigma`` (recomputed on every read, never stale)."""
        return torch.linalg.cholesky(self.noise_sigma)

    def extra_repr(self) -> str:
        return (
            f"K={self.num_samples}, T={self.horizon}, lambda_={self.lambda_}, condition={self.condition!r}, "
            f"form={self.form!r}, backend={self.backend!r}"
        )

    # ----------------------------------------------------------------------------------- state handling
    def reset(self, seed: int | None = None) -> None:
        """Nominal sequence back to ``u_init``; with ``seed``, also reseed the generator.

        Unless ``num_envs`` was given, the batch shape is taken again from the next call.
        """
        if seed is not None:
            if not isinstance(seed, int) or isinstance(seed, bool):
                raise ValueError(f"seed: expected an int or None, got {seed!r}")
            self._seed, self._generator = seed, None
        self._batch = (self.num_envs,) if self.num_envs is not None else None
        self.nominal = self.u_init.expand(*(self._batch or ()), self.horizon, self.control_dim).clone()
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
            self._batch = batch
            self.nominal = self.u_init.expand(*batch, self.horizon, self.control_dim).clone()
        elif batch != self._batch:
            want = f"({n},)" if self._batch == () else f"({self._batch[0]}, {n})"
            raise ValueError(
                f"x: expected shape {want} (the batch of this controller; call reset() to change it), "
                f"got {tuple(x.shape)}"
            )
        return x.reshape(-1, n), batch == ()

    # --------------------------------------------------------------------------------------- forward
    def forward(self, x) -> torch.Tensor:
        """One control step.

        Args:
            x: state ``(n,)`` or ``(E, n)`` (converted to the module's dtype and device).

        Returns:
            action ``(m,)`` or ``(E, m)``; differentiable w.r.t. ``alpha`` and ``c`` where they enter.

        Raises:
            ValueError: wrong shape, non-finite state, or a batch other than the controller's.
        """
        x, single = self._prepare_state(x)
        E, K, T, m = x.shape[0], self.num_samples, self.horizon, self.control_dim
        U = self.nominal.reshape(E, T, m)
        eps = torch.randn(
            (E, K, T, m), generator=self._generator_on(x.device), dtype=x.dtype, device=x.device
        )
        states, du, S, status, slack = self._rollout(x, U, eps)
        S = torch.where(torch.isfinite(S), S, torch.inf)
        w = torch.softmax(-(S - S.amin(-1, keepdim=True)) / self.lambda_, -1)  # (E, K)
        du = torch.where(torch.isfinite(du), du, 0.0)
        U_new = U + torch.einsum("ek,ektm->etm", w, du)
        ok = torch.isfinite(U_new).flatten(1).all(-1)  # all-infinite costs give NaN weights
        U_new = torch.where(ok[:, None, None], U_new, U)
        action, filter_slack, filter_status = self._filter(x, U_new[:, 0])
        shifted = torch.cat((U_new[:, 1:], self.u_init.expand(E, 1, m)), 1)
        self.nominal = (shifted.detach() if self.detach_nominal else shifted).reshape(self.nominal.shape)
        pick = (lambda t: t[0]) if single else (lambda t: t)
        opt = (lambda t: None if t is None else pick(t))
        self.last = Diagnostics(
            states=pick(states), perturbations=pick(du), costs=pick(S), weights=pick(w),
            status=pick(status), slack=pick(slack), nominal=pick(U_new), action=pick(action),
            fallback=pick(~ok), filter_slack=opt(filter_slack), filter_status=opt(filter_status),
            barrier=self.barrier,
        )  # fmt: skip
        return pick(action)

    # ------------------------------------------------------------------------------ hooks and helpers
    def _rollout(
        self, x: torch.Tensor, U: torch.Tensor, eps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Roll out ``K`` samples per environment.

        Args:
            x: ``(E, n)`` start states.
            U: ``(E, T, m)`` nominal sequences.
            eps: ``(E, K, T, m)`` standard-normal draws.

        Returns:
            states ``(E, K, T+1, n)``, perturbations ``(E, K, T, m)``, costs ``(E, K)``,
            status ``(E, K, T)`` and slack ``(E, K, T, J)``.
        """
        raise NotImplementedError

    def _filter(self, x: torch.Tensor, u: torch.Tensor):
        """Post-process the action ``(E, m)``; returns ``(action, filter_slack, filter_status)``."""
        return u, None, None

    def _running_cost(self, states: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``S = sum_t q(x_{t+1}, v_t) (+ penalty)`` for states ``(E, K, T+1, n)``, controls ``(E, K, T, m)``.

        Evaluated once on the whole rollout (not inside the horizon loop).
        """
        nxt = states[:, :, 1:]
        q = self.cost(nxt, v, self.dynamics)
        if self.penalty is not None:
            q = q + self.penalty(nxt)
        return q.sum(-1)

    def _cbf_rows(
        self, x: torch.Tensor, u: torch.Tensor, alpha: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        r"""Linear CBF condition on a perturbation ``d`` of the control ``u``: ``A d >= b``.

        * ``condition="continuous"`` (paper): ``L_f h + L_g h (u + d) >= -alpha h``, so
          ``A = L_g h(x)`` and ``b = -alpha h - L_f h - A u``.
        * ``condition="discrete"``: ``h(x_{t+1}) >= (1 - gamma) h(x_t)`` linearised around the nominal next
          state ``x^+ = step(x, u)``: ``h(x^+) + \nabla h(x^+) G(x) dt\, d >= (1 - gamma) h(x)``, so
          ``A = \nabla h(x^+) G(x) dt`` and ``b = (1 - gamma) h(x) - h(x^+)``.

        Args:
            x: ``(..., n)`` states.
            u: ``(..., m)`` controls around which the perturbation is taken.
            alpha: ``()`` the class-K gain, default :attr:`alpha` (callers in the horizon loop pass it
                once computed).

        Returns:
            ``A (..., J, m)``, ``b (..., J)`` and ``h(x) (..., J)``.
        """
        if self.condition == "continuous":
            h, lfh, lgh = self.barrier.lie_derivatives(x, self.dynamics)
            alpha = self.alpha if alpha is None else alpha
            b = -alpha * h - lfh - (lgh @ u.unsqueeze(-1)).squeeze(-1)
            return lgh, b, h
        dyn = self.dynamics
        h = self.barrier(x)
        hp, dhp = self.barrier.jacobian(dyn.step(x, u))
        A = (dhp @ dyn.G(x)) * dyn.dt
        return A, (1.0 - self.gamma) * h - hp, h
