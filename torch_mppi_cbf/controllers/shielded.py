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
from .options import DEFAULT_ALPHA, DEFAULT_GAMMA, DEFAULT_LAMBDA, TensorLike, check, document_options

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


@document_options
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
        lambda_: float = DEFAULT_LAMBDA,
        noise_sigma: TensorLike | None = None,
        delta: float = 0.002,
        alpha: float | nn.Module = DEFAULT_ALPHA,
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
        filter_penalty: float = 1e6,
        **unknown,
    ) -> None:
        super().__init__(
            dynamics, cost, barrier, num_samples=num_samples, horizon=horizon, lambda_=lambda_,
            noise_sigma=noise_sigma, delta=delta, alpha=alpha, alpha2=alpha2, c=c, gamma=gamma, form=form,
            backend=backend, condition=condition, u_min=u_min, u_max=u_max, disturbance_sigma=disturbance_sigma,
            collision_penalty=collision_penalty, slack_penalty=slack_penalty, u_init=u_init,
            detach_nominal=detach_nominal, seed=seed, generator=generator, num_envs=num_envs, compile=compile,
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
