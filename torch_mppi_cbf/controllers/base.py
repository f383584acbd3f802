r"""The sampling controllers' base class: construction, buffers, noise, the horizon loop, the MPPI update law.

Every controller of this package runs, per call ``u = ctrl(x, t)`` and for ``E`` independent environments
at once (``x`` of shape ``(E, n)``; a single state ``(n,)`` is ``E = 1`` squeezed):

1. draw ``eps ~ N(0, I)`` of shape ``(E, K, T, m)`` from the controller's generator (``(E, K, T, 2 m)`` for
   MPPI-CBF's ``objective="floor"``);
2. roll out ``K`` perturbed copies of the nominal sequence ``U (E, T, m)`` (:meth:`SamplingController._rollout`,
   the only Python loop is over the horizon; horizon step ``k`` is evaluated at time ``t + k dt``), giving
   perturbations ``delta u (E, K, T, m)`` and costs ``S (E, K)`` (the running costs of the predicted states, plus
   ``terminal_cost(x_T)`` of the last one where given);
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

**Obstacles.** The controller reads its barrier at every call (its rows, the collision penalty, the
diagnostics): obstacles updated in place between calls
(:meth:`~torch_mppi_cbf.cbf.barriers.ObstacleRows.update`, e.g. ``ctrl.barrier.update(centers, t=t)``) take
effect at the next call. Assigning ``ctrl.barrier = other`` replaces it everywhere (the penalty included) if
``other`` has the same rows and environment batch; anything else is refused.

**Inference mode.** A call with gradients disabled (``torch.no_grad()``, the usual closed loop) runs the horizon
loop under ``torch.inference_mode()`` where every part the loop calls is this library's own (:attr:`inference_mode`
``None``, the default: each module of the controller a class of the package, not a subclass written elsewhere, and
no wrapped function of the user's, ``FunctionCost`` or ``FunctionDynamics``): no autograd bookkeeping per
operation, which the eager step, set by its number of operations, pays at every one of them (docs/controllers.md,
"Speed, compilation and memory"). Code of the user's stays out of it, because ``torch.enable_grad()`` does nothing
in inference mode: an autograd Jacobian guarded by ``requires_grad`` would silently give zeros there.
``ctrl.inference_mode = True`` turns it on whatever the parts (for code that runs no autograd), ``False`` off. The
loop's results are copied out as ordinary tensors (:func:`_ordinary`), so the nominal sequence, the clock and
``ctrl.last`` hold none of inference mode's tensors and may enter a later computation with gradients. The
library's own Jacobians by autograd run with inference mode off (:mod:`torch_mppi_cbf.local_grad`); where the
loop still needs autograd on its own tensors (the high-order CBF by autograd, which differentiates through the
class-K gain), the call's loop fails in inference mode with autograd's error and runs again without it, and
:attr:`inference_mode` turns False for good (any other error is raised as it is). With gradients enabled, or
``compile=True``, the loop runs as it is; inside the caller's own inference mode it runs in that, and the nominal
sequence and the clock are still stored as ordinary tensors.

**Modules.** The loop lives here (:class:`SamplingController`: construction, state handling, ``forward``, the
horizon loop); the options' defaults, validators and memory budget in :mod:`.options`, the class-K gains and
constraint rows in :mod:`.rows`, the record of a step in :mod:`.diagnostics`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from ..cbf.barriers import Barrier, check_time_use, obstacle_version
from ..cbf.conditions import CONDITIONS
from ..costs import CollisionPenalty
from ..dynamics import ControlAffineDynamics
from ..local_grad import library_code
from ..solver.safe_distribution import DEFAULT_BACKEND, chance_constant
from ..threads import intra_op_threads
from .diagnostics import Diagnostics
from .options import (
    DEFAULT_ALPHA,
    DEFAULT_GAMMA,
    DEFAULT_LAMBDA,
    MemoryBudget,
    TensorLike,
    action_limits,
    check,
    check_model,
    disturbance_factor,
    initial_control,
    noise_covariance,
    reject_unknown,
)
from .rows import ConstraintRows

__all__ = [
    "auto_temperature",
    "intra_op_threads",
    "CONDITIONS",
    "DEFAULT_ALPHA",
    "DEFAULT_GAMMA",
    "DEFAULT_LAMBDA",
    "Diagnostics",
    "SamplingController",
]

COST_CHUNK_BYTES = 2**20
"""Eager rollouts evaluate the running cost on chunks of horizon steps whose largest temporaries take
about this many bytes, ``E K (2 J + n + m)`` entries per step (the barrier's offsets ``p - o_j`` have two per
row): the whole rollout at once for small batches, where fewer operations win, single steps for large
ones, where temporaries beyond the cache cost more than the operations saved (chosen by timing MPPI on the
unicycle, K from 10^2 to 10^4, J = 3 and 20, float32 and float64: a budget in bytes serves both dtypes)."""


def _autograd_error(err: RuntimeError) -> bool:
    """``err`` is autograd's refusal in inference mode (a tensor made there saved for backward, a gradient of a
    value without a graph, ``requires_grad`` set on an inference tensor)."""
    text = str(err).lower()
    return "inference" in text or "grad" in text


def _ordinary(t: torch.Tensor) -> torch.Tensor:
    """``t`` (made in inference mode) as an ordinary tensor: a copy in its own layout (a broadcast view, e.g.
    the zero status of a controller that solves nothing, stays a view of one copied element per broadcast
    dimension)."""
    if not t.is_inference():
        return t
    one = tuple(slice(0, 1) if st == 0 and n > 1 else slice(None) for st, n in zip(t.stride(), t.shape))
    return t[one].clone().expand(t.shape)


def perturb(eps: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
    """``L eps`` for draws ``eps (..., m)`` and a factor ``L (m, m)``: ``F.linear`` (the least overhead for
    small batches; as fast as a matmul for large ones)."""
    return F.linear(eps, L)


AUTO_TEMPERATURE_BITS = 48
"""The bracket of :func:`auto_temperature` on ``log lambda`` shrinks by ``2^48`` (a bisection's 48 steps)."""


def _temperature_grid(n: int) -> int:
    """Parts of :func:`auto_temperature`'s grid per step for ``n = E K`` costs: 16 (12 steps) where the number
    of tensor operations sets the time, 4 (24 steps) and 2 (a bisection) as the arithmetic grows (measured with
    one thread on this project's CPU: ``E K = 100``: 0.33 ms against a bisection's 1.13 ms; ``5 000``: 1.16 against
    1.55; ``50 000``: the bisection fastest)."""
    return 16 if n <= 2000 else 4 if n <= 20000 else 2


def auto_temperature(gap: torch.Tensor, target: float) -> torch.Tensor:
    r"""The temperature ``lambda (E, 1)`` whose weights ``softmax(-gap / lambda)`` have the effective sample size
    ``1 / sum_k w_k^2`` closest to ``target`` (a number of samples), per row of ``gap (E, K) >= 0`` (any leading
    dimensions: ``(..., K) -> (..., 1)``).

    The effective sample size grows monotonically from 1 (``lambda -> 0``, only the best sample) to ``K``
    (``lambda -> inf``, uniform over the finite costs), so a fixed number of search steps on ``log lambda``
    within ``[1e-9, 1e9]`` times the mean finite gap finds it without host synchronisation: each step evaluates
    the interior points of a grid of the bracket at once (16 parts for small batches, :func:`_temperature_grid`)
    and keeps the part where the size crosses the target, until the bracket has shrunk by ``2^48`` (a bisection's
    48 steps in 12 steps of batched evaluations where the number of tensor operations, not their size, sets the
    time). Rows with a single finite cost get the bracket's top. Not differentiated: callers pass a detached
    ``gap``.
    """
    finite = torch.isfinite(gap)
    scale = torch.where(finite, gap, 0.0).sum(-1, keepdim=True) / finite.sum(-1, keepdim=True).clamp_min(1)
    scale = scale.clamp_min(torch.finfo(gap.dtype).tiny ** 0.5)
    # the bracket in log space (scale * 1e9 overflows float32 for gaps above ~3e29: the top is then finite here,
    # its temperature exp(top) = inf, uniform weights, as a bisection's would be)
    log_scale = torch.log(scale)
    lo, hi = log_scale - 9.0 * math.log(10.0), log_scale + 9.0 * math.log(10.0)
    G = _temperature_grid(gap.numel())
    frac = torch.arange(G + 1, dtype=gap.dtype, device=gap.device) / G
    neg, concentrated = -gap.unsqueeze(-2), 1.0 / target  # sum_k w_k^2 above it: too concentrated
    for _ in range(AUTO_TEMPERATURE_BITS // (G.bit_length() - 1)):
        grid = lo + (hi - lo) * frac  # (..., G + 1)
        w = torch.softmax(neg / grid[..., 1:-1].exp().unsqueeze(-1), -1)  # (..., G - 1, K) at the interior points
        # the points too concentrated are those below the crossing (monotone): their count is its part
        n = ((w * w).sum(-1) > concentrated).sum(-1, keepdim=True)
        lo, hi = grid.gather(-1, n), grid.gather(-1, n + 1)
    return (0.5 * (lo + hi)).exp()


class SamplingController(ConstraintRows, MemoryBudget, nn.Module):
    """Base class of :class:`MPPI`, :class:`ShieldedMPPI`, :class:`MPPICBF` and :class:`FilteredMPPI`
    (module docstring).

    ``Args`` is written into this source from the declarations of
    :data:`~torch_mppi_cbf.controllers.options.OPTIONS` by ``scripts/write_option_docs.py``
    (:func:`~torch_mppi_cbf.controllers.options.write_docstrings`); the signature lists the same options and defaults.

    Args:
        dynamics: the model, state ``(n,)``, control ``(m,)``: a
            :class:`~torch_mppi_cbf.dynamics.ControlAffineDynamics` (the package's models, or
            :class:`~torch_mppi_cbf.dynamics.FunctionDynamics` around a plain ``step(x, u)`` function).
        cost: running cost ``q(x, u, dynamics) -> (...)``, e.g. :class:`~torch_mppi_cbf.costs.GoalCost`, or a plain
            function ``q(x, u)`` (pytorch_mppi's ``running_cost``) or a module written ``forward(self, x, u)`` (both
            wrapped in :class:`~torch_mppi_cbf.costs.FunctionCost`). Evaluated inside the horizon loop on chunks of
            steps, ``(E, c, K, n)`` (one step, ``(E, K, n)``, when compiled), so it must broadcast over leading
            dimensions and treat each state independently.
        barrier: the safe set ``{h >= 0}`` (:class:`~torch_mppi_cbf.cbf.barriers.Barrier`, ``J`` rows; called
            ``barrier(x, t)``, or ``barrier(x)`` where its ``forward`` takes no ``t``).
        num_samples: ``K``, the sampled control sequences per environment and call. Values: a positive int; default
            ``100``.
        horizon: ``T``, the horizon steps of every sample. Values: a positive int; default ``20``.
        lambda_: temperature ``lambda > 0`` of the update law, eq. ``discrete_update_law``; ``"auto"``: chosen at
            every call, per environment, so that the weights' effective sample size is ``target_ess K``
            (:func:`~torch_mppi_cbf.controllers.base.auto_temperature`; not differentiated). Values: a finite float
            > 0 or 'auto'; default ``1.0``.
        target_ess: with ``lambda_="auto"``: the effective sample size the temperature aims at, as a share of ``K``.
            Values: a float in (0, 1]; default ``0.1``.
        noise_sigma: ``(m, m)`` covariance ``Sigma_0`` of the perturbations (symmetric positive definite); ``None``:
            the identity (paper). Values: an (m, m) matrix or None; default ``None``.
        noise_correlation: ``beta in [0, 1)``: the perturbations' correlation between consecutive horizon steps;
            each sample's step ``k >= 1`` is drawn from ``N(u_k + beta delta u_{k-1}, (1 - beta^2) Sigma_0)`` given
            its previous perturbation ``delta u_{k-1}`` (after the safety and the limits), an AR(1) process whose
            steps have the marginal ``N(u_k, Sigma_0)`` without them; the safe-distribution program, the filter's
            margin and the update see that conditional distribution. ``0``: independent steps (the paper). Values: a
            float in [0, 1); default ``0.0``.
        delta: violation probability; the default ``c`` is ``Phi^{-1}(1 - delta)``. Values: a float in (0, 0.5);
            default ``0.002``. Used by ShieldedMPPI, MPPICBF, FilteredMPPI.
        alpha: class-K gain, ``alpha(h) = alpha h``: a float (learnable, log-parametrised, :attr:`log_alpha`), or an
            ``nn.Module`` ``k(h, x) -> (..., J)`` returning a positive gain per row (``alpha(h) = k(h, x) h``,
            learnable with the module's parameters, :attr:`alpha_net`). For ``condition="hocbf"`` the gain of
            ``psi_1 = dh/dt + L_f h + alpha h``. ``None``: ``DEFAULT_ALPHA_DT / dt`` (``alpha dt = 0.5``: the margin
            at most halves per Euler step; 10 at the paper's ``dt = 0.05``), ``DEFAULT_ALPHA`` (5) with
            ``condition="hocbf"``. Values: a float in (0, 1e+30), an nn.Module or None; default ``None``. Used by
            ShieldedMPPI, MPPICBF, FilteredMPPI.
        alpha2: the second gain of ``condition="hocbf"`` (``L_f psi_1 + L_g psi_1 u >= -alpha2 psi_1``), a float or
            a module like ``alpha``; ``None``: ``alpha``'s float value (``DEFAULT_ALPHA`` for a module ``alpha``).
            Only with ``condition="hocbf"``. Values: a float in (0, 1e+30), an nn.Module or None; default ``None``.
            Used by ShieldedMPPI, MPPICBF, FilteredMPPI.
        c: trust-region constant (learnable, log-parametrised, :attr:`log_c`); ``None``: ``Phi^{-1}(1 - delta)``.
            Values: a float in (0, 1e+30) or None; default ``None``. Used by ShieldedMPPI, MPPICBF, FilteredMPPI.
        gamma: decay ``gamma in (0, 1]`` of ``condition="discrete"``. Values: a float in (0, 1]; default ``0.3``.
            Used by ShieldedMPPI, MPPICBF, FilteredMPPI.
        form: the chance constraint, ``c ||P^T a||`` (``"gaussian"``) or ``c ||P^T a||^2`` (``"paper"``), see
            :mod:`torch_mppi_cbf.solver.safe_distribution`. Values: 'gaussian' or 'paper'; default ``'gaussian'``.
            Used by ShieldedMPPI, MPPICBF, FilteredMPPI.
        backend: the safe-distribution solver: ``"native"`` (batched torch) or ``"cvxpylayers"`` (SCS). Values:
            'native' or 'cvxpylayers'; default ``'native'``. Used by MPPICBF.
        condition: the CBF condition: ``"continuous"`` (the paper's ``dh/dt + L_f h + L_g h v >= -alpha h``),
            ``"discrete"`` (``h(x_{t+1}) >= (1 - gamma) h(x_t)`` linearised around the nominal next state) or
            ``"hocbf"`` (relative degree two, :func:`~torch_mppi_cbf.cbf.conditions.hocbf_rows`). Values:
            'continuous', 'discrete' or 'hocbf'; default ``'continuous'``. Used by ShieldedMPPI, MPPICBF,
            FilteredMPPI.
        u_min: ``(m,)`` lower action limits (a number: every channel; ``-inf``: none on a channel); ``None``: no
            limits. MPPI clamps the sampled and returned controls; the shield adds the limits to its QP; MPPI-CBF
            clamps its samples (``limits="saturate"``) or adds them as rows of its program (``limits="rows"``); the
            returned action always respects them. Values: (m,) numbers or None; default ``None``.
        u_max: ``(m,)`` upper action limits (a number: every channel; ``inf``: none on a channel); ``None``: no
            limits. Used as ``u_min``. Values: (m,) numbers or None; default ``None``.
        disturbance_sigma: ``(m,)`` standard deviations (``>= 0``) or an ``(m, m)`` factor ``L`` of a disturbance
            ``w = L eps`` on the applied control (the executed plant's): the shield's QP, MPPI-CBF's program and
            action filter and FilteredMPPI's rows carry its chance margin; ``None``: none. Values: (m,) numbers, an
            (m, m) matrix or None; default ``None``. Used by ShieldedMPPI, MPPICBF, FilteredMPPI.
        collision_penalty: weight of the indicator ``1[min_j h_j(x) < 0]`` added to the running cost; ``None``: the
            controller's default (``1e4`` for MPPI, the shield and FilteredMPPI, ``0`` for MPPI-CBF). Values: a
            finite float >= 0 or None; default ``None``.
        slack_penalty: rho, the weight of the slack in the safe-distribution program. Values: a finite float > 0;
            default ``10000.0``. Used by MPPICBF.
        u_init: ``(m,)`` control appended to the shifted nominal sequence, within the action limits; ``None``:
            zeros. Values: (m,) numbers or None; default ``None``.
        detach_nominal: detach the nominal sequence between calls, so each call's graph (action w.r.t. ``alpha``,
            ``c``) is independent of the previous ones. With False the graph spans calls (backpropagation through
            the closed loop): backpropagate once over the window, or call :meth:`detach_` after each backward.
            Values: a bool; default ``True``.
        seed: seed of the controller's own generator (reproducible runs); ``None``: a random one. Values: an int or
            None; default ``None``.
        generator: a ``torch.Generator`` to draw from instead of a seeded one (exclusive with ``seed``). Values: a
            torch.Generator or None; default ``None``.
        num_envs: fix the batch ``E``; ``None``: taken from the first call after construction or :meth:`reset`
            (``(n,)`` -> single, ``(E, n)`` -> ``E``). Values: a positive int or None; default ``None``.
        compile: run each horizon step as one ``torch.compile(fullgraph=True)`` graph (compiled on the first call
            per shape, dtype and device, then cached; ``docs/controllers.md`` says what the compile costs and when
            it pays); False: eager. Values: a bool; default ``False``.
        terminal_cost: cost ``phi(x_T) -> (E, K)`` of each sample's last predicted state ``x_T (E, K, n)`` (the
            state after the ``T`` steps), added to its rollout cost ``S`` (pytorch_mppi's ``terminal_state_cost``):
            an ``nn.Module`` (moved and saved with the controller) or a function; ``None``: none. Values: an
            nn.Module, a function or None; default ``None``.
        num_threads: torch's intra-op threads during each call (the rollout, the solver, the update; the caller's
            ``torch.get_num_threads()`` is restored afterwards, also on an exception): the default 1 keeps small
            eager operations from opening parallel regions whose thread pool spin-waits, many times slower on a
            loaded machine; ``torch.set_num_threads`` is process-wide, so other Python threads running torch during
            the call see it too. ``None``: torch's setting, untouched (large batches on many idle cores). Not
            switched for a controller on a GPU (``docs/controllers.md``, "Threads"). Values: a positive int or None;
            default ``1``.

    Raises:
        ValueError: an unknown option or an invalid value, naming the argument; a barrier whose rows are
            structurally void for the condition (relative degree two with a first-order condition, or
            one with ``condition="hocbf"``).
    """

    _default_collision_penalty: float = 1e4
    _reports: bool = True
    """The horizon step reports a status and slack per sample (MPPI solves nothing: zeros)."""
    _finite_perturbations: bool = False
    """The perturbations are finite by construction (MPPI: the noise scale times normal draws, clamped to
    the limits), so the update skips the pass that zeroes non-finite ones (a pass over ``(E, K, T, m)``)."""

    def __init__(
        self,
        dynamics: ControlAffineDynamics,
        cost: nn.Module | Callable,
        barrier: Barrier,
        *,
        num_samples: int = 100,
        horizon: int = 20,
        lambda_: float | str = DEFAULT_LAMBDA,
        target_ess: float = 0.1,
        noise_sigma: TensorLike | None = None,
        noise_correlation: float = 0.0,
        delta: float = 0.002,
        alpha: float | nn.Module | None = None,
        alpha2: float | nn.Module | None = None,
        c: float | None = None,
        gamma: float = DEFAULT_GAMMA,
        form: str = "gaussian",
        backend: str = DEFAULT_BACKEND,
        condition: str = "continuous",
        u_min: TensorLike | None = None,
        u_max: TensorLike | None = None,
        disturbance_sigma: TensorLike | None = None,
        collision_penalty: float | None = None,
        slack_penalty: float = 1e4,
        u_init: TensorLike | None = None,
        detach_nominal: bool = True,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        num_envs: int | None = None,
        compile: bool = False,  # noqa: A002 (the option's name)
        terminal_cost: nn.Module | Callable | None = None,
        num_threads: int | None = 1,
        **unknown,
    ) -> None:
        super().__init__()
        reject_unknown(type(self), unknown)
        self.dynamics, self.cost, self.barrier = check_model(dynamics, cost, barrier)
        n, m = dynamics.state_dim, dynamics.control_dim
        self.state_dim, self.control_dim = n, m
        self.num_samples = check("num_samples", num_samples)
        self.horizon = check("horizon", horizon)
        lam = check("lambda_", lambda_)
        self.lambda_ = lam if lam == "auto" else float(lam)
        self.target_ess = float(check("target_ess", target_ess))
        c_default = chance_constant(check("delta", delta))
        self.delta = float(delta)
        check("c", c)
        self.gamma = float(check("gamma", gamma))
        self.form = check("form", form)
        self.backend = check("backend", backend)
        self.condition = check("condition", condition)
        if collision_penalty is None:
            collision_penalty = self._default_collision_penalty
        check("collision_penalty", collision_penalty)
        self.penalty = CollisionPenalty(barrier, collision_penalty) if collision_penalty > 0 else None
        self.slack_penalty = float(check("slack_penalty", slack_penalty))
        self.detach_nominal = check("detach_nominal", detach_nominal)
        if seed is not None and generator is not None:
            raise ValueError("seed, generator: give at most one of them")
        self._seed, self._generator = check("seed", seed), check("generator", generator)
        self.num_envs = check("num_envs", num_envs)
        self.compile_rollout = check("compile", compile)
        self.terminal_cost = check("terminal_cost", terminal_cost)
        self.num_threads = check("num_threads", num_threads)

        dtype = torch.get_default_dtype()
        self._init_gains(alpha, alpha2, c if c is not None else c_default, dtype)
        self._check_relative_degree()

        sigma = noise_covariance(noise_sigma, m, dtype)
        u0 = initial_control(u_init, m, dtype)
        lo, hi = action_limits(u_min, u_max, m, dtype, u0)
        self.has_limits = bool(torch.isfinite(lo).any() or torch.isfinite(hi).any())
        self.register_buffer("u_min", lo)
        self.register_buffer("u_max", hi)
        self.register_buffer("_lo_idx", torch.isfinite(lo).nonzero().flatten(), persistent=False)
        self.register_buffer("_hi_idx", torch.isfinite(hi).nonzero().flatten(), persistent=False)
        self.num_barrier_rows = barrier.num_constraints
        self.num_constraints = barrier.num_constraints + int(self._lo_idx.numel() + self._hi_idx.numel())
        self.register_buffer("disturbance_scale", disturbance_factor(disturbance_sigma, m, dtype))
        self.register_buffer("noise_sigma", sigma)
        self.noise_correlation = float(check("noise_correlation", noise_correlation))
        self.register_buffer("u_init", u0)
        self._batch: tuple[int, ...] | None = (num_envs,) if num_envs is not None else None
        self.register_buffer("nominal", u0.expand(*(self._batch or ()), self.horizon, m).clone())
        self.register_buffer("clock", torch.zeros(self._batch or (), dtype=dtype), persistent=False)
        self._void_checks = 3  # calls left on which void barrier rows are looked for (then never: no sync)
        self.last: Diagnostics | None = None
        self._check_memory(num_envs or 1, torch.device("cpu"), dtype)

    def __setattr__(self, name: str, value) -> None:
        if name == "barrier" and "barrier" in self.__dict__.get("_modules", {}):
            self._replace_barrier(value)
            return
        super().__setattr__(name, value)

    def _replace_barrier(self, barrier) -> None:
        """``ctrl.barrier = barrier``: the controller's barrier and its collision penalty's, if ``barrier`` has
        the rows (``J``, which size the programs) and the environment batch of the one it replaces."""
        old = self._modules["barrier"]
        if not isinstance(barrier, Barrier):
            raise ValueError(f"barrier: expected a Barrier, got {type(barrier).__name__}")
        check_time_use(barrier)
        if barrier.num_constraints != old.num_constraints or barrier.batch_shape != old.batch_shape:
            raise ValueError(
                f"barrier: expected J = {old.num_constraints} rows and batch_shape {old.batch_shape} (the controller's "
                f"programs are sized at construction), got J = {barrier.num_constraints}, batch_shape "
                f"{barrier.batch_shape}; give the controller a barrier of enough capacity and update its obstacles "
                "in place (barrier.update(...)), or build a new controller"
            )
        self._modules["barrier"] = barrier
        try:
            self._check_relative_degree()
        except ValueError:
            self._modules["barrier"] = old
            raise
        if self.penalty is not None:
            self.penalty.barrier = barrier
        self._void_checks = 3

    # ----------------------------------------------------------------- parameters and derived tensors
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

    def reset_envs(self, envs) -> None:
        """The nominal sequences and clocks of the environments ``envs`` back to ``u_init`` and 0, the others'
        kept: an environment that finished starts a new episode without rebuilding the controller.

        Args:
            envs: ``(E,)`` bool, the environments to reset.

        Raises:
            ValueError: ``envs`` not a bool tensor of shape ``(E,)``, or no batch of environments yet.
        """
        if self._batch is None or len(self._batch) != 1:
            raise ValueError("envs: the controller holds no batch of environments (give num_envs, or call it on (E, n) states first)")
        m = self._env_mask("envs", envs, self._batch[0])
        self.nominal = torch.where(m[:, None, None], self.u_init.expand_as(self.nominal), self.nominal)
        self.clock = torch.where(m, self.clock.new_zeros(()), self.clock)

    def _env_mask(self, name: str, value, E: int) -> torch.Tensor:
        """``value`` as an ``(E,)`` bool tensor on the controller's device (no host synchronisation)."""
        try:
            m = torch.as_tensor(value, device=self.noise_sigma.device)
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{name}: expected a bool tensor of shape ({E},), got {type(value).__name__}") from err
        if m.dtype != torch.bool or m.shape != (E,):
            raise ValueError(f"{name}: expected a bool tensor of shape ({E},), got {m.dtype} {tuple(m.shape)}")
        return m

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

    def _prepare_state(self, x, active=None) -> tuple[torch.Tensor, bool, torch.Tensor | None]:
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
        keep = None
        if active is not None:
            if x.dim() != 2:
                raise ValueError(f"active: only for a batch of states (E, {n}), got a single state {tuple(x.shape)}")
            keep = self._env_mask("active", active, x.shape[0])
            x = x.to(dtype=ref.dtype, device=ref.device)
            if not bool((torch.isfinite(x.detach()).all(-1) | ~keep).all()):
                raise ValueError("x: expected finite state values (of the active environments), got NaN or inf")
            x = torch.where(keep[:, None], x, 0.0)  # inactive: any values, replaced by a finite stand-in
        elif not bool(torch.isfinite(x.detach()).all()):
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
        return x.reshape(-1, n), batch == (), keep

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
    def forward(self, x, t=None, *, active=None) -> torch.Tensor:
        """One control step.

        Args:
            x: state ``(n,)`` or ``(E, n)`` (converted to the module's dtype and device).
            t: current time in seconds (float or tensor ``()`` / ``(E,)``); default the controller's
                clock (module docstring).
            active: optional ``(E,)`` bool, the environments still running: an inactive one (finished) may
                hold any state (NaN included), returns ``u_init`` and keeps its nominal sequence and clock;
                its samples are still computed (fixed shapes), from a zero stand-in state, and its
                diagnostics mean nothing. :meth:`reset_envs` restarts environments.

        Returns:
            action ``(m,)`` or ``(E, m)``; differentiable w.r.t. ``alpha`` and ``c`` where they enter.

        Raises:
            ValueError: wrong shape, non-finite state or time, or a batch other than the controller's.

        The call runs with ``num_threads`` intra-op threads (:func:`intra_op_threads`; the caller's count is
        restored on return).
        """
        with intra_op_threads(self.num_threads, self.noise_sigma.device):
            return self._forward(x, t, active)

    def _forward(self, x, t, active) -> torch.Tensor:
        """:meth:`forward`'s body, run with the controller's intra-op threads."""
        x, single, keep = self._prepare_state(x, active)
        E, K, T, m = x.shape[0], self.num_samples, self.horizon, self.control_dim
        time = self._prepare_time(t, E)
        U = self.nominal.reshape(E, T, m)
        eps = torch.randn(
            (E, K, T, self._noise_width), generator=self._generator_on(x.device), dtype=x.dtype, device=x.device
        )
        states, du, S, status, slack = self._loop(x, U, eps, time)
        if self.terminal_cost is not None:
            S = S + self._terminal_cost(states[:, :, -1])
        S = torch.where(torch.isfinite(S), S, torch.inf)
        W = self._update_costs(x, U, du, S, time)  # the costs the update law weighs (MPPI-CBF: safe first steps)
        gap = W - W.amin(-1, keepdim=True)  # (E, K), >= 0 (inf for non-finite costs)
        lam = auto_temperature(gap.detach(), self.target_ess * K) if self.lambda_ == "auto" else self.lambda_
        w = torch.softmax(-gap / lam, -1)  # (E, K)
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
        clock = time.detach() + self.dynamics.dt
        if keep is not None:  # inactive environments: u_init, their nominal and clock kept
            action = torch.where(keep[:, None], action, self.u_init)
            shifted = torch.where(keep[:, None, None], shifted, U)
            clock = torch.where(keep, clock, self.clock.reshape(-1))
        nominal = (shifted.detach() if self.detach_nominal else shifted).reshape(self.nominal.shape)
        clock = clock.reshape(self.clock.shape)
        if torch.is_inference_mode_enabled():  # the caller's inference mode: the state kept is ordinary all the same
            with torch.inference_mode(False):
                nominal, clock = nominal.clone(), clock.clone()
        self.nominal, self.clock = nominal, clock
        if self._void_checks > 0:
            self._void_checks -= 1
            self._warn_void_rows(states, time)
        pick = (lambda t: t[0]) if single else (lambda t: t)
        opt = (lambda t: None if t is None else pick(t))
        self.last = Diagnostics(
            states=pick(states), perturbations=pick(du), costs=pick(S), weights=pick(w),
            status=pick(status), slack=pick(slack), nominal=pick(U_new), action=pick(action),
            fallback=pick(~ok), filter_slack=opt(filter_slack), filter_status=opt(filter_status),
            barrier=self.barrier, time=pick(time), dt=self.dynamics.dt, noise_scale=self.noise_scale,
            barrier_version=obstacle_version(self.barrier),
        )  # fmt: skip
        return pick(action)

    # ------------------------------------------------------------------------------ the horizon loop
    inference_mode: bool | None = None
    """Run the loop of a call without gradients in inference mode: ``None`` (default) where every part is this
    library's own, ``True`` always, ``False`` never (module docstring, "Inference mode")."""

    def _library_loop(self) -> bool:
        """Every module of the controller is a class of this package (not a subclass written elsewhere) and none
        runs a function of the user's (``runs_user_code``)."""
        for mod in self.modules():
            if getattr(mod, "runs_user_code", False):
                return False
            if not (library_code(mod) or type(mod).__module__.startswith("torch.nn.")):
                return False
        return True

    def _loop(self, x, U, eps, t):
        """:meth:`_rollout`, in inference mode where no gradient is wanted (module docstring, "Inference mode")."""
        on = self.inference_mode
        if torch.is_grad_enabled() or self.compile_rollout or on is False or torch.is_inference_mode_enabled():
            return self._rollout(x, U, eps, t)  # (a caller already in inference mode gets its own tensors)
        if on is None and not self._library_loop():
            return self._rollout(x, U, eps, t)
        try:
            with torch.inference_mode():
                rollout = self._rollout(x, U, eps, t)
        except RuntimeError as err:
            if not _autograd_error(err):
                raise
            # the loop runs autograd on its own tensors (a Jacobian of the high-order CBF that saves a class-K gain
            # made in the loop): the loop again without inference mode, and so from now on
            self.inference_mode = False
            return self._rollout(x, U, eps, t)
        return tuple(_ordinary(r) for r in rollout)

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
            eps: ``(E, K, T, w)`` standard-normal draws (``w = m``; ``2 m`` for MPPI-CBF's floor objective).
            t: ``(E,)`` times of the start states.

        Returns:
            states ``(E, K, T+1, n)``, perturbations ``(E, K, T, m)``, costs ``(E, K)``,
            status ``(E, K, T)`` and slack ``(E, K, T, J)``.
        """
        E, K, T = eps.shape[:3]
        m = self.control_dim
        n, J, dt = x.shape[-1], self.num_constraints, self.dynamics.dt
        compiled = self._compiled_step() if self.compile_rollout else None
        inv = self._loop_invariants(E * K)
        beta = self.noise_correlation
        # noise_correlation: step k >= 1 of a sample is drawn around u_k + beta du_{k-1} with the scale
        # sqrt(1 - beta^2) P0 (the AR(1) conditional), which the step's program or filter sees as its nominal
        inv_next = inv if beta == 0.0 else self._loop_invariants(E * K, math.sqrt(1.0 - beta * beta) * self.noise_scale)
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
            if pre is not None:  # eager open-loop samples (never with compile)
                xt = self.dynamics.step(xt, v_all[:, k])
            else:
                ut, inv_k = U[:, None, k], inv
                if beta != 0.0:  # the sample's own nominal (E, K, m), the same shape at every step (no recompilation)
                    ut = ut.expand(E, K, m) if k == 0 else ut + beta * du[:, k - 1]
                    inv_k = inv if k == 0 else inv_next
                if compiled is not None:
                    xt, du_k, S, status_k, slack_k = compiled(xt, ut, eps[:, :, k], tk, S, inv_k)
                else:
                    v, du_k, status_k, slack_k = self._sample_step(xt, ut, eps[:, :, k], tk, inv_k)
                    xt = self.dynamics.step(xt, v)
            states[:, k + 1] = xt
            if pre is None:
                du[:, k] = du_k if beta == 0.0 or k == 0 else du_k + beta * du[:, k - 1]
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

        ``xt (E, K, n)``, ``ut (E, 1, m)`` (``(E, K, m)``, each sample's own, with ``noise_correlation``), ``eps_k (E, K, m)``,
        ``tk (E, 1)`` or ``None`` (static barrier),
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

    @property
    def _noise_width(self) -> int:
        """Standard normals drawn per sample and horizon step (the last dimension of ``eps``): ``m``."""
        return self.control_dim

    def _update_costs(self, x, U, du, S, t):
        """The costs ``(E, K)`` that the update law weighs, from the rollout costs ``S``: ``S`` itself."""
        return S

    def _loop_invariants(self, batch: int, scale: torch.Tensor | None = None) -> tuple:
        """Tensors the horizon step needs, computed once per call for ``batch = E K`` samples, with the sampling
        scale ``scale`` (default :attr:`noise_scale`, ``P0``; ``sqrt(1 - beta^2) P0`` for the steps after the
        first with ``noise_correlation = beta``)."""
        return (self.noise_scale if scale is None else scale,)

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

    def _terminal_cost(self, xT: torch.Tensor) -> torch.Tensor:
        """``phi(x_T) (E, K)`` of the last predicted states ``xT (E, K, n)`` (the ``terminal_cost`` option)."""
        phi = self.terminal_cost(xT)
        if not isinstance(phi, torch.Tensor) or phi.shape != xT.shape[:-1]:
            got = tuple(phi.shape) if isinstance(phi, torch.Tensor) else type(phi).__name__
            raise ValueError(f"terminal_cost: expected a cost of shape {tuple(xT.shape[:-1])} for states of shape "
                             f"{tuple(xT.shape)} (one per sample), got {got}")
        return phi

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

