r"""Shielded MPPI, paper Sec. IV-B: MPPI whose action is filtered by the chance-constrained CBF-QP."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from ..cbf.barriers import Barrier
from ..dynamics import ControlAffineDynamics
from ..cbf.projection import project_halfspaces
from ..solver.safe_distribution import DEFAULT_BACKEND, Status, feasibility_tolerance
from .mppi import MPPI
from .options import DEFAULT_GAMMA, DEFAULT_LAMBDA, TensorLike, check

__all__ = ["ShieldedMPPI", "project_halfspaces", "chance_rows", "filter_action"]


def chance_rows(ctrl, x: torch.Tensor, u: torch.Tensor, t, scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Halfspaces ``A d >= r`` of the chance-constrained CBF-QP on a correction ``d`` of ``u``.

    The rows of ``ctrl.rows(x, u, t)`` (barrier rows, then limit rows); the barrier rows get the margin
    ``c ||scale^T a_j||`` (``form="gaussian"``; its square for ``"paper"``) of a Gaussian ``scale eps`` on the
    applied control; the limit rows stay hard. Returns ``A (E, J, m)``, ``r (E, J)``.
    """
    A, b, _ = ctrl.rows(x, u, t)
    Jb = ctrl.num_barrier_rows
    spread = torch.linalg.vector_norm(A[..., :Jb, :] @ scale, dim=-1)  # ||scale^T a_j||
    margin = ctrl.c * (spread if ctrl.form == "gaussian" else spread**2)
    return A, torch.cat((b[..., :Jb] + margin, b[..., Jb:]), -1)


def filter_action(ctrl, A: torch.Tensor, r: torch.Tensor, u: torch.Tensor, penalty: float):
    """``u + d`` with ``d`` the exact projection onto ``A d >= r`` (:func:`~torch_mppi_cbf.cbf.projection.project_halfspaces`),
    clamped to the controller's limits; returns ``(action (E, m), slack (E, J), status (E,))``, the status
    INFEASIBLE where the halfspaces do not intersect (the least-violating action is returned)."""
    d, _ = project_halfspaces(A, r, penalty)
    out = u + d
    ok = torch.isfinite(out).all(-1, keepdim=True)
    out = ctrl.clamp(torch.where(ok, out, u))
    slack = (r - (A @ (out - u).unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
    tol = feasibility_tolerance(u.dtype)
    feasible = (slack.detach() <= tol * (1.0 + r.detach().abs())).all(-1)
    status = torch.where(feasible, Status.SOLVED.value, Status.INFEASIBLE.value).to(torch.int64)
    return out, slack, status


class ShieldedMPPI(MPPI):
    r"""MPPI with a chance-constrained CBF safety filter (paper Sec. IV-B, eq. ``simple_QP``).

    The MPPI action ``u_MPPI`` is replaced by

    .. math::

        u = \arg\min_u \|u - u_\mathrm{MPPI}\|^2 \quad\text{s.t.}\quad
        \Pr\bigl(\partial_t h + L_f h(x) + L_g h(x)\,(u + w) \ge -\alpha h(x)\bigr) \ge 1 - \delta ,
        \quad u_\min \le u \le u_\max ,

    where ``w`` is the actuation noise of eq. ``dynamics`` (``G (dW + u dt)``): ``w ~ N(0, Sigma_0)`` with
    the sampling covariance (the paper's model), or the executed plant's disturbance when
    ``disturbance_sigma`` is given. With ``w = L eps`` the executed ``L_g h_j (u + w)`` is normal with
    standard deviation ``||L^T A_j^T||`` (``A = L_g h``), so each chance constraint is the halfspace

    .. math::

        A_j u \ge b_j + c\,\|L^\top A_j^\top\|_2 \ (\text{form="gaussian"}),\qquad
        A_j u \ge b_j + c\,\|L^\top A_j^\top\|_2^2 \ (\text{form="paper"}),

    with ``b`` from the condition (:mod:`torch_mppi_cbf.cbf.conditions`: continuous, discrete or hocbf). The QP
    over the halfspaces and the action limits is solved exactly by
    :func:`~torch_mppi_cbf.cbf.projection.project_halfspaces` (any ``J``). If they do not intersect, the
    least-violating action is returned and its violation is reported in ``ctrl.last.filter_slack`` with
    ``filter_status == Status.INFEASIBLE``; the returned action always respects the limits.

    It samples and updates exactly like :class:`~torch_mppi_cbf.controllers.MPPI`; its one option of its own
    is ``filter_penalty``.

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
            default ``0.002``.
        alpha: class-K gain, ``alpha(h) = alpha h``: a float (learnable, log-parametrised, :attr:`log_alpha`), or an
            ``nn.Module`` ``k(h, x) -> (..., J)`` returning a positive gain per row (``alpha(h) = k(h, x) h``,
            learnable with the module's parameters, :attr:`alpha_net`). For ``condition="hocbf"`` the gain of
            ``psi_1 = dh/dt + L_f h + alpha h``. ``None``: ``DEFAULT_ALPHA_DT / dt`` (``alpha dt = 0.5``: the margin
            at most halves per Euler step; 10 at the paper's ``dt = 0.05``), ``DEFAULT_ALPHA`` (5) with
            ``condition="hocbf"``. Values: a float in (0, 1e+30), an nn.Module or None; default ``None``.
        alpha2: the second gain of ``condition="hocbf"`` (``L_f psi_1 + L_g psi_1 u >= -alpha2 psi_1``), a float or
            a module like ``alpha``; ``None``: ``alpha``'s float value (``DEFAULT_ALPHA`` for a module ``alpha``).
            Only with ``condition="hocbf"``. Values: a float in (0, 1e+30), an nn.Module or None; default ``None``.
        c: trust-region constant (learnable, log-parametrised, :attr:`log_c`); ``None``: ``Phi^{-1}(1 - delta)``.
            Values: a float in (0, 1e+30) or None; default ``None``.
        gamma: decay ``gamma in (0, 1]`` of ``condition="discrete"``. Values: a float in (0, 1]; default ``0.3``.
        form: the chance constraint, ``c ||P^T a||`` (``"gaussian"``) or ``c ||P^T a||^2`` (``"paper"``), see
            :mod:`torch_mppi_cbf.solver.safe_distribution`. Values: 'gaussian' or 'paper'; default ``'gaussian'``.
        backend: the safe-distribution solver: ``"native"`` (batched torch) or ``"cvxpylayers"`` (SCS). Values:
            'native' or 'cvxpylayers'; default ``'native'``. Accepted and unused by ShieldedMPPI.
        condition: the CBF condition: ``"continuous"`` (the paper's ``dh/dt + L_f h + L_g h v >= -alpha h``),
            ``"discrete"`` (``h(x_{t+1}) >= (1 - gamma) h(x_t)`` linearised around the nominal next state) or
            ``"hocbf"`` (relative degree two, :func:`~torch_mppi_cbf.cbf.conditions.hocbf_rows`). Values:
            'continuous', 'discrete' or 'hocbf'; default ``'continuous'``.
        u_min: ``(m,)`` lower action limits (a number: every channel; ``-inf``: none on a channel); ``None``: no
            limits. MPPI clamps the sampled and returned controls; the shield adds the limits to its QP; MPPI-CBF
            clamps its samples (``limits="saturate"``) or adds them as rows of its program (``limits="rows"``); the
            returned action always respects them. Values: (m,) numbers or None; default ``None``.
        u_max: ``(m,)`` upper action limits (a number: every channel; ``inf``: none on a channel); ``None``: no
            limits. Used as ``u_min``. Values: (m,) numbers or None; default ``None``.
        disturbance_sigma: ``(m,)`` standard deviations (``>= 0``) or an ``(m, m)`` factor ``L`` of a disturbance
            ``w = L eps`` on the applied control (the executed plant's): the shield's QP, MPPI-CBF's program and
            action filter and FilteredMPPI's rows carry its chance margin; ``None``: none. Values: (m,) numbers, an
            (m, m) matrix or None; default ``None``.
        collision_penalty: weight of the indicator ``1[min_j h_j(x) < 0]`` added to the running cost; ``None``: the
            controller's default (``1e4`` for MPPI, the shield and FilteredMPPI, ``0`` for MPPI-CBF). Values: a
            finite float >= 0 or None; default ``None``.
        slack_penalty: rho, the weight of the slack in the safe-distribution program. Values: a finite float > 0;
            default ``10000.0``. Accepted and unused by ShieldedMPPI.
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
        filter_penalty: rho of the softened action QP (the shield's; MPPI-CBF's with ``disturbance_sigma``), used
            where its halfspaces do not intersect. Values: a finite float > 0; default ``1000000.0``.
    """

    _uses_cbf = True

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
        filter_penalty: float = 1e6,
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
        self.filter_penalty = float(check("filter_penalty", filter_penalty))

    def filter_rows(self, x: torch.Tensor, u: torch.Tensor, t=None) -> tuple[torch.Tensor, torch.Tensor]:
        """The QP's halfspaces on the correction ``d = u_filtered - u``: ``A d >= r``, ``(E, J, m)``, ``(E, J)``."""
        scale = self.noise_scale if self.disturbance_scale is None else self.disturbance_scale
        return chance_rows(self, x, u, t, scale)

    def _filter(self, x, u, t):
        A, r = self.filter_rows(x, u, t)
        return filter_action(self, A, r, u, self.filter_penalty)
