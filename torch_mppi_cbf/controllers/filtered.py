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
from ..layout import rows_times
from ..cbf.projection import min_norm_correction
from ..solver.safe_distribution import DEFAULT_BACKEND, SafeDistributionLayer
from .base import SamplingController, perturb
from .options import DEFAULT_GAMMA, DEFAULT_LAMBDA, TensorLike, check

__all__ = ["FilteredMPPI"]

AUTO_SCREEN = 2
AUTO_SCREEN_ROWS = 8
AUTO_SCREEN_ENTRIES = 2**16
"""``screen="auto"`` of :class:`FilteredMPPI`: screen to ``AUTO_SCREEN`` rows where there are at least
``AUTO_SCREEN_ROWS`` rows and a horizon step's problems hold at least ``AUTO_SCREEN_ENTRIES`` row pairs
(``E K J^2``); otherwise the full solve costs fewer ops (measured with ``scripts/compare_filtered.py --timing``)."""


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

    Compiled, or on a device other than the CPU, the horizon loop has no host synchronisation (no ``.item()``,
    ``bool(tensor)``, ``nonzero()``): it can be compiled with ``torch.compile(fullgraph=True)`` and captured in a
    CUDA graph. In eager mode on a CPU the screened projection synchronises once per step to skip a re-solve
    that would change nothing (:func:`~torch_mppi_cbf.cbf.projection.min_norm_correction`). The action is differentiable w.r.t. ``alpha`` and ``c``
    (where a row is active) through the filter. Related: MPPI-DBaS (arXiv 2502.14387) embeds the barrier in
    the sampled dynamics as a barrier state instead of projecting the controls.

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
            'native' or 'cvxpylayers'; default ``'native'``. Accepted and unused by FilteredMPPI.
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
            default ``10000.0``. Accepted and unused by FilteredMPPI.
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
        chance_margin: tighten the barrier rows by the chance margin ``c ||L^T a_j||`` (its square for
            ``form="paper"``) with ``L = chol(noise_sigma)``; with ``disturbance_sigma`` the margin is always
            applied, with the disturbance's factor. Values: a bool; default ``False``.
        screen: rows screened per sample (:func:`~torch_mppi_cbf.cbf.projection.min_norm_correction`): a positive
            int, ``None`` (all rows, ``O(J^2)``) or ``"auto"``: ``AUTO_SCREEN = 2`` rows where ``J >= 8`` and ``E K
            J^2 >= 2^16`` (many samples among many obstacles), else all rows. Screening pays only for large batches:
            for small ones its extra ops (the certificate, the fixed-size re-solve) cost more than the ``J^2`` work
            they save. Values: a positive int, None or 'auto'; default ``'auto'``.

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
        chance_margin: bool = False,
        screen: int | str | None = "auto",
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
        self.chance_margin = check("chance_margin", chance_margin)
        self.screen = check("screen", screen)

    def screen_rows(self, batch: int) -> int | None:
        """The ``screen`` of :func:`~torch_mppi_cbf.cbf.projection.min_norm_correction` for ``batch = E K`` problems per horizon step."""
        if self.screen != "auto":
            return self.screen
        J = self.num_constraints
        return AUTO_SCREEN if J >= AUTO_SCREEN_ROWS and batch * J * J >= AUTO_SCREEN_ENTRIES else None

    def margin_scale(self, scale: torch.Tensor | None = None) -> torch.Tensor | None:
        """``(m, m)`` factor ``L`` of the chance margin: the disturbance's, else (``chance_margin``) the noise's (``scale``,
        default :attr:`noise_scale`; the conditional ``sqrt(1 - beta^2) L`` after the first step with
        ``noise_correlation``), else None."""
        if self.disturbance_scale is not None:
            return self.disturbance_scale
        if not self.chance_margin:
            return None
        return self.noise_scale if scale is None else scale

    def filter_rows(self, x: torch.Tensor, v: torch.Tensor, t=None, *, class_k=None, scale=None):
        """The filter's rows on a correction ``d`` of ``v``: ``A (..., J, m)``, ``b (..., J)``; with ``scale`` (the
        margin's factor, :meth:`margin_scale`) the barrier rows carry the chance margin."""
        A, b, _ = self.rows(x, v, t, class_k=class_k)
        if scale is None:
            return A, b
        Jb = self.num_barrier_rows
        return A, torch.cat((b[..., :Jb] + chance_margin(A[..., :Jb, :], scale, self.c, self.form), b[..., Jb:]), -1)

    def _loop_invariants(self, batch, scale=None):
        scale = self.noise_scale if scale is None else scale
        return scale, self.margin_scale(scale)

    def _sample_step(self, xt, ut, eps_k, tk, inv):
        L, scale = inv
        E, K, _ = eps_k.shape
        v = ut + perturb(eps_k, L)  # (E, K, m), covariance L L^T
        A, b = self.filter_rows(xt, v, tk, class_k=self.class_k(), scale=scale)
        d, _, exact = min_norm_correction(A, b, screen=self.screen_rows(E * K))
        vf = self.clamp(v + d)
        # the residual violation of every row after the clamp (a non-finite row, from a sample whose state
        # blew up, counts as void, as in MPPI-CBF; its cost is non-finite)
        slack = torch.nan_to_num((b - rows_times(A, vf - v)).clamp_min(0.0), nan=0.0, posinf=0.0)
        # SOLVED where every row holds within the tolerance, INFEASIBLE where not, INACCURATE where screening
        # could not certify the point: the programs' statuses, with ``exact`` as "converged"
        _, status = SafeDistributionLayer.status(slack, b, exact)
        return vf, vf - ut, status, slack
