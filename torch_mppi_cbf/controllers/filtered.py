r"""MPPI over per-sample CBF-filtered rollouts (Guaranteed-Safe MPPI style): every sampled control is projected
onto the CBF condition inside the rollout, so MPPI optimises over the filtered ("safe") system.

The projection, :func:`~torch_mppi_cbf.cbf.projection.min_norm_correction`, is exact for any number of rows ``J``
and control dimension ``m``, batched and free of host synchronisation (no data-dependent branch), in
``O(J^m)`` work per instance (``J^2`` for the package's two-input models).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from ..cbf.barriers import Barrier
from ..cbf.conditions import chance_margin
from ..dynamics import ControlAffineDynamics
from ..cbf.projection import min_norm_correction
from ..solver.safe_distribution import DEFAULT_BACKEND, Status, feasibility_tolerance
from .base import SamplingController, perturb
from .options import DEFAULT_ALPHA, DEFAULT_GAMMA, DEFAULT_LAMBDA, TensorLike, check, document_options

__all__ = ["FilteredMPPI"]

AUTO_SCREEN = 2
AUTO_SCREEN_ROWS = 8
AUTO_SCREEN_ENTRIES = 2**16
"""``screen="auto"`` of :class:`FilteredMPPI`: screen to ``AUTO_SCREEN`` rows where there are at least
``AUTO_SCREEN_ROWS`` rows and a horizon step's problems hold at least ``AUTO_SCREEN_ENTRIES`` row pairs
(``E K J^2``); otherwise the full solve costs fewer ops (measured with ``scripts/compare_filtered.py --timing``)."""


@document_options
class FilteredMPPI(SamplingController):
    r"""MPPI whose every sampled control is filtered by the CBF condition inside the rollout.

    Guaranteed-Safe MPPI (arXiv 2410.02154) optimises over a "safe system": at every horizon step ``k``
    (time ``t_k = t + k dt``) each sample's applied control ``v = U_k + delta u`` (``delta u = L eps``,
    ``L L^T = noise_sigma``, as in :class:`~torch_mppi_cbf.controllers.MPPI`) is replaced by its least-norm
    correction onto the CBF condition at the sample's own state,

    .. math::

        v^\mathrm{f} = \mathrm{clamp}\bigl(v + d^\star\bigr),\qquad
        d^\star = \arg\min_d \|d\|^2 \ \text{s.t.}\ A_j(x_k)\, d \ge b_j(x_k, v) + \text{margin}_j ,

    with the rows of :meth:`~torch_mppi_cbf.controllers.base.SamplingController.rows` (the barrier rows of
    ``condition``, :mod:`torch_mppi_cbf.cbf.conditions`: continuous, discrete, hocbf, time-varying; then the finite
    action limits as rows), and ``x_{k+1} = step(x_k, v^f)``. For one row of the paper's continuous condition
    this is the closed form

    .. math::

        v^\mathrm{f} = v + \frac{\max\bigl(0, -(\partial_t h + L_f h + L_g h\, v + \alpha h)\bigr)}
        {\|L_g h\|^2}\, L_g h^\top ;

    for several rows the exact projection onto their intersection, :func:`~torch_mppi_cbf.cbf.projection.min_norm_correction` (``O(J^2)``
    per sample for two inputs; with ``screen = k`` first on the ``k`` rows closest to binding, with an
    optimality certificate and an exact re-solve of uncertified samples). The exact projection is used rather
    than a composite barrier (the smooth minimum ``-(1/k) log sum exp(-k h_j)`` as one row) because it keeps
    each row's own condition (the composite is conservative by up to ``log(J) / k``, needs ``k`` tuned, and
    with action limits still leaves a projection onto several rows) and consumes rows only, so every
    condition and the limit rows work unchanged. Its price: about 70 small batched tensor ops per horizon
    step (one row: the closed form, about 20), which in eager PyTorch costs about as much as MPPI-CBF's
    closed-form safe-distribution program (``scripts/compare_filtered.py --timing``).

    The update law (eq. ``discrete_update_law``) weighs the filtered perturbations
    ``delta u^f = v^f - U_k`` (``ctrl.last.perturbations``), and the cost (with MPPI's indicator penalty,
    which only the samples the filter could not keep safe pay) is evaluated on the filtered rollout. Each
    sample's filter result lands in ``ctrl.last.status (K, T)``: SOLVED; INFEASIBLE where the rows do not
    intersect (the least-violating candidate of :func:`~torch_mppi_cbf.cbf.projection.min_norm_correction` is applied) or the clamp to the
    limits broke a row; INACCURATE where screening could not certify the point (rare, see there). The
    residual violation ``max(0, b - A (v^f - v))`` of every row after the clamp is ``ctrl.last.slack (K, T, J)``.

    **Chance margin** (``chance_margin=True``, and always with ``disturbance_sigma``): the barrier rows are
    tightened by ``c ||L^T a_j||`` (its square for ``form="paper"``) with ``L`` the disturbance factor if given,
    else ``chol(noise_sigma)`` (the shield's convention, :func:`~torch_mppi_cbf.controllers.shielded.chance_rows`),
    so each filtered control satisfies the condition under a Gaussian ``L eps`` on the executed control with
    probability ``>= 1 - delta`` per row.

    Guaranteed: every filtered sample satisfies the linearised condition (with its margin) at every step
    where the rows intersect (status SOLVED), up to rounding. The returned action ``U_0 = sum_k w_k v^f_{k,0}``
    is a convex combination of controls that satisfy the same rows at the current state: for the
    continuous and hocbf conditions (``A`` and ``b + A v`` depend on the state only) it satisfies them too,
    when every sample's first step is SOLVED (no separate action filter is needed); the discrete condition
    linearises around each sample's own next state, so there this holds only approximately. Not
    guaranteed: safety between and after the horizon's Euler steps (the condition is imposed at each step's
    start), rows that do not intersect (reported), rows with ``L_g h = 0`` (skipped: no correction can
    change them; reported in ``slack``).

    The horizon loop has no host synchronisation (no ``.item()``, ``bool(tensor)``, ``nonzero()``): it can be
    compiled with ``torch.compile(fullgraph=True)``. The action is differentiable w.r.t. ``alpha`` and ``c``
    (where a row is active) through the filter. Related: MPPI-DBaS (arXiv 2502.14387) embeds the barrier in
    the sampled dynamics as a barrier state instead of projecting the controls.

    Example:
        >>> from torch_mppi_cbf.dynamics import Unicycle; from torch_mppi_cbf.cbf.barriers import CircleObstacles; from torch_mppi_cbf.costs import GoalCost
        >>> ctrl = FilteredMPPI(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]),
        ...                     num_samples=64, seed=0)
        >>> ctrl(torch.zeros(3)).shape
        torch.Size([2])
        >>> bool((ctrl.last.status == 0).all())  # every sample's filter was feasible
        True
    """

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
        chance_margin: bool = False,
        screen: int | str | None = "auto",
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
        self.chance_margin = check("chance_margin", chance_margin)
        self.screen = check("screen", screen)

    def screen_rows(self, batch: int) -> int | None:
        """The ``screen`` of :func:`~torch_mppi_cbf.cbf.projection.min_norm_correction` for ``batch = E K`` problems per horizon step."""
        if self.screen != "auto":
            return self.screen
        J = self.num_constraints
        return AUTO_SCREEN if J >= AUTO_SCREEN_ROWS and batch * J * J >= AUTO_SCREEN_ENTRIES else None

    def margin_scale(self) -> torch.Tensor | None:
        """``(m, m)`` factor ``L`` of the chance margin: the disturbance's, else (``chance_margin``) the noise's, else None."""
        if self.disturbance_scale is not None:
            return self.disturbance_scale
        return self.noise_scale if self.chance_margin else None

    def filter_rows(self, x: torch.Tensor, v: torch.Tensor, t=None, *, class_k=None, scale=None):
        """The filter's rows on a correction ``d`` of ``v``: ``A (..., J, m)``, ``b (..., J)``; with ``scale`` (the
        margin's factor, :meth:`margin_scale`) the barrier rows carry the chance margin."""
        A, b, _ = self.rows(x, v, t, class_k=class_k)
        if scale is None:
            return A, b
        Jb = self.num_barrier_rows
        return A, torch.cat((b[..., :Jb] + chance_margin(A[..., :Jb, :], scale, self.c, self.form), b[..., Jb:]), -1)

    def _loop_invariants(self, batch):
        return self.noise_scale, self.margin_scale()

    def _sample_step(self, xt, ut, eps_k, tk, inv):
        L, scale = inv
        E, K, _ = eps_k.shape
        v = ut + perturb(eps_k, L)  # (E, K, m), covariance L L^T
        A, b = self.filter_rows(xt, v, tk, class_k=self.class_k(), scale=scale)
        d, _, exact = min_norm_correction(A, b, screen=self.screen_rows(E * K))
        vf = self.clamp(v + d)
        # the residual violation of every row after the clamp (a non-finite row, from a sample whose state
        # blew up, counts as void, as in MPPI-CBF; its cost is non-finite)
        slack = torch.nan_to_num((b - (A * (vf - v).unsqueeze(-2)).sum(-1)).clamp_min(0.0), nan=0.0, posinf=0.0)
        held = (slack.detach() <= feasibility_tolerance(xt.dtype) * (1.0 + b.detach().abs())).all(-1)
        status = torch.where(held, Status.SOLVED.value, Status.INFEASIBLE.value)
        status = torch.where(exact, status, Status.INACCURATE.value)
        return vf, vf - ut, status, slack
