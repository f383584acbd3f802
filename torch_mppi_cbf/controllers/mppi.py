r"""MPPI, paper Sec. IV-A: Gaussian perturbations of the nominal sequence, indicator-penalised cost."""

from __future__ import annotations

import math

from collections.abc import Callable

import torch
from torch import nn

from ..cbf.barriers import Barrier
from ..dynamics import ControlAffineDynamics
from ..solver.safe_distribution import DEFAULT_BACKEND
from .base import SamplingController, perturb
from .options import DEFAULT_GAMMA, DEFAULT_LAMBDA, TensorLike

__all__ = ["MPPI"]


def ar1_matrix(T: int, beta: float, like: torch.Tensor) -> torch.Tensor:
    """``(T, T)`` lower-triangular ``M`` with ``e = M n`` the AR(1) process of ``noise_correlation = beta`` over
    independent draws ``n``: ``e_0 = n_0``, ``e_k = beta e_{k-1} + sqrt(1 - beta^2) n_k``, so ``M_k0 = beta^k`` and
    ``M_kj = sqrt(1 - beta^2) beta^(k-j)`` for ``1 <= j <= k`` (dtype and device of ``like``)."""
    k = torch.arange(T, dtype=like.dtype, device=like.device)
    lag = k[:, None] - k[None, :]
    M = torch.where(lag >= 0, beta ** lag.clamp_min(0.0), 0.0)
    M[:, 1:] *= math.sqrt(1.0 - beta * beta)
    return M


class MPPI(SamplingController):
    r"""Model predictive path integral control (paper Sec. IV-A, eq. ``discrete_update_law``).

    Each call samples ``delta u = L eps`` with ``L L^T = noise_sigma`` for ``K`` copies of the nominal
    ``U (T, m)``, rolls out ``x_{t+1} = step(x_t, v_t)`` with ``v_t = clamp(U_t + delta u_t, u_min, u_max)``,
    scores

    .. math::  S_k = \sum_{t=0}^{T-1} q(x_{t+1}, v_t) + 10^4\,\mathbf 1[\min_j h_j(x_{t+1}) < 0]

    (eq. ``sim_cost_function`` plus the paper's indicator penalty; ``collision_penalty`` sets the
    weight) and updates ``U`` by the weighted perturbations ``v - U`` (with action limits the clamped
    ones, as pytorch_mppi does, so the update stays within the limits). The barrier enters only the
    penalty.

    Its options are those of :class:`~torch_mppi_cbf.controllers.base.SamplingController`; the ones only the
    CBF controllers use are accepted (every controller is built from the same options) and ignored, as
    ``Args`` says.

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
            default ``0.002``. Accepted and unused by MPPI.
        alpha: class-K gain, ``alpha(h) = alpha h``: a float (learnable, log-parametrised, :attr:`log_alpha`), or an
            ``nn.Module`` ``k(h, x) -> (..., J)`` returning a positive gain per row (``alpha(h) = k(h, x) h``,
            learnable with the module's parameters, :attr:`alpha_net`). For ``condition="hocbf"`` the gain of
            ``psi_1 = dh/dt + L_f h + alpha h``. ``None``: ``DEFAULT_ALPHA_DT / dt`` (``alpha dt = 0.5``: the margin
            at most halves per Euler step; 10 at the paper's ``dt = 0.05``), ``DEFAULT_ALPHA`` (5) with
            ``condition="hocbf"``. Values: a float in (0, 1e+30), an nn.Module or None; default ``None``. Accepted
            and unused by MPPI.
        alpha2: the second gain of ``condition="hocbf"`` (``L_f psi_1 + L_g psi_1 u >= -alpha2 psi_1``), a float or
            a module like ``alpha``; ``None``: ``alpha``'s float value (``DEFAULT_ALPHA`` for a module ``alpha``).
            Only with ``condition="hocbf"``. Values: a float in (0, 1e+30), an nn.Module or None; default ``None``.
            Accepted and unused by MPPI.
        c: trust-region constant (learnable, log-parametrised, :attr:`log_c`); ``None``: ``Phi^{-1}(1 - delta)``.
            Values: a float in (0, 1e+30) or None; default ``None``. Accepted and unused by MPPI.
        gamma: decay ``gamma in (0, 1]`` of ``condition="discrete"``. Values: a float in (0, 1]; default ``0.3``.
            Accepted and unused by MPPI.
        form: the chance constraint, ``c ||P^T a||`` (``"gaussian"``) or ``c ||P^T a||^2`` (``"paper"``), see
            :mod:`torch_mppi_cbf.solver.safe_distribution`. Values: 'gaussian' or 'paper'; default ``'gaussian'``.
            Accepted and unused by MPPI.
        backend: the safe-distribution solver: ``"native"`` (batched torch) or ``"cvxpylayers"`` (SCS). Values:
            'native' or 'cvxpylayers'; default ``'native'``. Accepted and unused by MPPI.
        condition: the CBF condition: ``"continuous"`` (the paper's ``dh/dt + L_f h + L_g h v >= -alpha h``),
            ``"discrete"`` (``h(x_{t+1}) >= (1 - gamma) h(x_t)`` linearised around the nominal next state) or
            ``"hocbf"`` (relative degree two, :func:`~torch_mppi_cbf.cbf.conditions.hocbf_rows`). Values:
            'continuous', 'discrete' or 'hocbf'; default ``'continuous'``. Accepted and unused by MPPI.
        u_min: ``(m,)`` lower action limits (a number: every channel; ``-inf``: none on a channel); ``None``: no
            limits. MPPI clamps the sampled and returned controls; the shield adds the limits to its QP; MPPI-CBF
            clamps its samples (``limits="saturate"``) or adds them as rows of its program (``limits="rows"``); the
            returned action always respects them. Values: (m,) numbers or None; default ``None``.
        u_max: ``(m,)`` upper action limits (a number: every channel; ``inf``: none on a channel); ``None``: no
            limits. Used as ``u_min``. Values: (m,) numbers or None; default ``None``.
        disturbance_sigma: ``(m,)`` standard deviations (``>= 0``) or an ``(m, m)`` factor ``L`` of a disturbance
            ``w = L eps`` on the applied control (the executed plant's): the shield's QP, MPPI-CBF's program and
            action filter and FilteredMPPI's rows carry its chance margin; ``None``: none. Values: (m,) numbers, an
            (m, m) matrix or None; default ``None``. Accepted and unused by MPPI.
        collision_penalty: weight of the indicator ``1[min_j h_j(x) < 0]`` added to the running cost; ``None``: the
            controller's default (``1e4`` for MPPI, the shield and FilteredMPPI, ``0`` for MPPI-CBF). Values: a
            finite float >= 0 or None; default ``None``.
        slack_penalty: rho, the weight of the slack in the safe-distribution program. Values: a finite float > 0;
            default ``10000.0``. Accepted and unused by MPPI.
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

    Example:
        >>> from torch_mppi_cbf.dynamics import Unicycle; from torch_mppi_cbf.cbf.barriers import CircleObstacles; from torch_mppi_cbf.costs import GoalCost
        >>> ctrl = MPPI(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]),
        ...             num_samples=64, seed=0)
        >>> ctrl(torch.zeros(3)).shape
        torch.Size([2])
    """

    _uses_cbf = False  # the barrier enters only the penalty: no relative-degree requirement
    _reports = False  # nothing is solved: status and slack are zeros
    _finite_perturbations = True  # noise scale times normal draws (a non-finite scale fails the update's check)
    _step_workspace = 8  # a step's temporaries: the model and the cost only (measured peaks, BENCHMARKS.md)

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
        super().__init__(
            dynamics, cost, barrier, num_samples=num_samples, horizon=horizon, lambda_=lambda_, target_ess=target_ess,
            noise_sigma=noise_sigma, noise_correlation=noise_correlation, delta=delta, alpha=alpha, alpha2=alpha2, c=c, gamma=gamma, form=form,
            backend=backend, condition=condition, u_min=u_min, u_max=u_max, disturbance_sigma=disturbance_sigma,
            collision_penalty=collision_penalty, slack_penalty=slack_penalty, u_init=u_init,
            detach_nominal=detach_nominal, seed=seed, generator=generator, num_envs=num_envs, compile=compile,
            terminal_cost=terminal_cost, num_threads=num_threads,
            **unknown,
        )  # fmt: skip

    def _open_loop_samples(self, U, eps, inv):
        beta = self.noise_correlation
        if beta != 0.0 and self.has_limits:  # each step's draw follows the previous clamped one: per step
            return None
        (L,) = inv
        # time-major: each step then reads a contiguous block, not a cache line per sample (F.linear of the
        # transposed view writes its output contiguous: the transposing copy and the product in one pass less)
        du = perturb(eps.transpose(1, 2), L)  # (E, T, K, m), covariance L L^T
        if beta != 0.0:  # without limits the AR(1) recursion is linear: du_k = sum_j M_kj L eps_j, one product
            E, T, K, m = du.shape
            du = (ar1_matrix(T, beta, du) @ du.reshape(E, T, K * m)).reshape(E, T, K, m)
        v = self.clamp(U.unsqueeze(2) + du)
        return v, (v - U.unsqueeze(2) if self.has_limits else du)

    def _sample_step(self, xt, ut, eps_k, tk, inv):
        (L,) = inv
        du = perturb(eps_k, L)  # (E, K, m), covariance L L^T
        v = self.clamp(ut + du)
        # with limits the update weighs the clamped perturbations, as pytorch_mppi does
        return v, (v - ut if self.has_limits else du), None, None
