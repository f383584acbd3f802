r"""MPPI-CBF, paper Sec. IV-C and Algorithm 1: every sample is drawn from a safe distribution."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

from ..solver.native import NativeSafeDistribution
from ..cbf.barriers import Barrier
from ..dynamics import ControlAffineDynamics
from ..layout import rows_times
from ..solver.safe_distribution import DEFAULT_BACKEND, SafeDistributionLayer, feasibility_tolerance
from .base import SamplingController, perturb
from .options import DEFAULT_GAMMA, DEFAULT_LAMBDA, DEFAULT_SPREAD_FLOOR, EXPLORE_MARGIN, TensorLike, check
from .shielded import filter_action

__all__ = ["MPPICBF"]


def void_rows(
    A: torch.Tensor, b: torch.Tensor, also: torch.Tensor | None = None, *, sync: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows ``A (..., J, m)``, ``b (..., J)`` with each row that has a non-finite entry (a sample whose state blew
    up), or is marked in ``also (..., J)``, replaced by the void row ``0 >= 0``. ``sync``: where no row is void
    (the common case) the rows are returned as they are, after one host synchronisation (eager mode: on a CPU
    that costs less than the two selections over the rows)."""
    # a row's entries times zero add up to zero where they are finite, to nan where one is not, column by column
    # (a CPU's isfinite and a sum over so short a last dimension each cost ten times a multiply-add over (..., J),
    # and a temporary of A's size several of them)
    zero = b.new_zeros(())
    void = b * 0.0
    for k in range(A.shape[-1]):
        void = torch.addcmul(void, A[..., k], zero)
    void = void != 0.0
    if also is not None:
        void = void | also
    if sync and not bool(void.any()):
        return A, b
    return torch.where(void.unsqueeze(-1), 0.0, A), torch.where(void, 0.0, b)


class MPPICBF(SamplingController):
    r"""MPPI sampling from CBF-constrained Gaussians (paper Sec. IV-C, Algorithm 1).

    At each horizon step ``k`` (time ``t_k = t + k dt``) and for all ``E K`` samples at once, the constraint
    rows on the *applied* control ``v = U_k + delta u`` (:meth:`~torch_mppi_cbf.controllers.base.SamplingController.rows`:
    the CBF condition of :mod:`torch_mppi_cbf.cbf.conditions`, e.g. the paper's

    .. math::

        L_g h(x_k)\,\delta u \ge -\alpha h(x_k) - \partial_t h - L_f h(x_k) - L_g h(x_k)\,U_k =: b_k
        \qquad (A_k = L_g h(x_k)),

    then the action limits ``u_min <= U_k + delta u <= u_max`` as rows ``+-e_i``) define the safe-distribution
    program (eq. ``convex_opt`` / ``SDP for MPPI_CBF``, solved in one batched
    :class:`~torch_mppi_cbf.SafeDistributionLayer` call of ``B = E K`` problems)

    .. math::

        \min_{\mu, P, s} \|\mu - \mu_0\|_1 + \|P - P_0\|_F + \rho \textstyle\sum_j s_j
        \ \text{s.t.}\ A_{k,j}\mu - b_{k,j} + s_j \ge c\,\|P^\top A_{k,j}^\top\|
        \ (\text{or } c\|P^\top A_{k,j}^\top\|^2 \text{ for form="paper"}),

    with ``mu_0 = 0`` and ``P_0 = chol(noise_sigma)`` (the paper's ``N(0, Sigma_0)``). The perturbation is
    drawn by reparameterisation, ``delta u = mu + P eps``, so the action is differentiable w.r.t. ``alpha``
    and ``c`` through the layer, the samples and the weights. The state is propagated with
    ``x_{k+1} = step(x_k, v)`` (``v`` clamped to the limits, the actuator's saturation); after the loop the
    weights ``exp(-(S - min S)/lambda)`` update ``U`` (eq. ``update_law``) and the sequence is shifted
    (Algorithm 1's last lines). The cost is the paper's eq. ``sim_cost_function`` (no penalty unless
    ``collision_penalty > 0``).

    **A known disturbance** (``disturbance_sigma = L_w``: the executed control is ``u + w``, ``w = L_w eps``):

    * every barrier row of the samples' program is tightened by ``c ||L_w^T a_j||`` (its square for the
      paper form), so a sample's applied control satisfies the condition under the disturbance with
      probability at least ``1 - delta`` per row (``a^T(delta u + w)`` has standard deviation
      ``sqrt(||P^T a||^2 + ||L_w^T a||^2) <= ||P^T a|| + ||L_w^T a||``: conservative);
    * the returned action ``U_0`` (a weighted mean of samples, which need not satisfy the chance
      constraint itself) is projected onto ``{u : a_j^T u >= b_j + c ||L_w^T a_j||}`` and the limits, the
      chance-constrained CBF-QP of the shield (:func:`~torch_mppi_cbf.controllers.shielded.filter_action`).

    Guaranteed: per barrier row and per control step, the executed action satisfies the (continuous-time,
    linear-in-``u``) CBF condition with probability ``>= 1 - delta`` under the Gaussian disturbance, where
    that QP is feasible (else ``ctrl.last.filter_status`` is INFEASIBLE and the least-violating action is
    executed). Not guaranteed: the condition over a whole Euler step (it is imposed at the step's start),
    jointly over rows or over time (no union bound is taken), or for a disturbance other than the one given.

    Each safe-distribution solve's slack and status land in ``ctrl.last.slack (K, T, J)`` and
    ``ctrl.last.status (K, T)``. Non-finite rows (a sample whose state blew up) are replaced by the void
    constraint ``0 >= 0`` before the solve; that sample's cost is then non-finite and its weight zero.

    **Compiled** (``compile=True``): the native solver runs with ``fallback="bounded"`` (no host
    synchronisation: the closed forms for the whole batch, the interior point on a fixed buffer of
    ``compile_capacity`` instances they leave; beyond it a feasible, not optimal point with status INACCURATE),
    so each horizon step is one graph. Eager (default) uses ``fallback="compact"``. Both give the same
    samples wherever the closed forms or the buffer serve every instance (the unicycle: always).
    ``compile_capacity`` sets that buffer; ``compile_capacity=0`` leaves the interior point out of the graph
    (closed forms only: the instances they leave get the feasible closed-form point, status INACCURATE),
    which is what makes the compile affordable on a CPU (the interior point's fixed iteration budget is
    most of the graph).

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
            'native' or 'cvxpylayers'; default ``'native'``.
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
            default ``10000.0``.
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
        compile_capacity: with ``compile=True``, the instances per horizon step the interior point takes (0: closed
            forms only; a capacity > 0 puts the interior point's fixed iteration budget in the graph, whose compile
            takes more than 30 minutes on a 2-core CPU). Values: an int >= 0; default ``0``.
        objective: the safe-distribution program's objective: ``"floor"``: the samples are ``mu + P eps + rho P0
            eps'`` with a fixed part ``rho P0`` (``rho = spread_floor``) that no row removes, the rows tightened by
            its chance margin and the paper's objective on the rest, so a binding row shrinks the spread to the
            floor and moves the mean by the floor's margin only (where the floor does not fit between the rows, the
            sample's program is the paper's, ``MPPICBF.solve_with_floor``); ``"explore"`` weighs the change of the
            sampling scale by ``spread_weight``, so a binding row moves the mean by the whole chance margin and
            keeps the spread; ``"paper"``: the paper's ``||mu - mu0||_1 + ||P - P0||_F`` (eq. ``convex_opt``), which
            can collapse a channel's spread where a row binds at the nominal. ``docs/solver.md`` states the three
            and what each guarantees. Values: 'floor', 'explore' or 'paper'; default ``'floor'``.
        spread_weight: ``w >= 1`` of ``w ||P - P0||_F`` with ``objective="explore"``; ``None``: ``EXPLORE_MARGIN c
            sqrt(m)`` (``EXPLORE_MARGIN = 1.05``), above the ``c sqrt(m)`` that keeps the spread of every one-row
            program exactly (:mod:`torch_mppi_cbf.solver.safe_distribution`). Only with ``objective="explore"``.
            Values: a finite float >= 1 or None; default ``None``.
        spread_floor: ``rho`` of ``objective="floor"``: the share of the nominal sampling scale ``P0`` that every
            sample keeps whatever the rows (the covariance is at least ``rho^2 Sigma_0``); ``None``:
            ``DEFAULT_SPREAD_FLOOR``. Only with ``objective="floor"``. Values: a float in (0, 1) or None; default
            ``None``.
        safe_update: the update law weighs only the samples whose first control satisfies every barrier row of the
            condition at the current state, wherever at least one does (``MPPICBF.safe_update_costs``): the rows are
            linear in the control and the same for every sample there, so the weighted mean, the action, satisfies
            them too (before ``disturbance_sigma``'s filter); False: the paper's update of every sample, whose best
            one can be one of the ``delta`` tail that breaks a row. Values: a bool; default ``True``.
        limits: how MPPI-CBF treats ``u_min``/``u_max``: ``"saturate"``: the samples and the returned action are
            clamped to the box (the actuator's saturation) and the program holds the barrier rows only, so a limit
            at the nominal (``u_min = 0``, ``u_init = 0``) keeps the samples on its inner side instead of collapsing
            their spread, a barrier row that every clamped sample satisfies is dropped, and a program mean beyond a
            limit is moved into the box with its spread scaled to keep the rows (``MPPICBF.mean_in_box``);
            ``"rows"``: the limits are chance rows of the program (each sample within them with probability ``1 -
            delta``), which keeps samples away from the limits. Values: 'saturate' or 'rows'; default
            ``'saturate'``.

    Example:
        >>> from torch_mppi_cbf.dynamics import Unicycle; from torch_mppi_cbf.cbf.barriers import CircleObstacles; from torch_mppi_cbf.costs import GoalCost
        >>> ctrl = MPPICBF(Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5]),
        ...                num_samples=64, seed=0)
        >>> ctrl(torch.zeros(3)).shape
        torch.Size([2])
    """

    _default_collision_penalty = 0.0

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
        compile_capacity: int = 0,
        objective: str = "floor",
        spread_weight: float | None = None,
        spread_floor: float | None = None,
        safe_update: bool = True,
        limits: str = "saturate",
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
        self.compile_capacity = check("compile_capacity", compile_capacity)
        self.filter_penalty = float(check("filter_penalty", filter_penalty))
        self.objective = check("objective", objective)
        self.spread_weight = check("spread_weight", spread_weight)
        if self.spread_weight is not None and self.objective != "explore":
            raise ValueError(f"spread_weight: only with objective='explore', got objective={self.objective!r}")
        spread_floor = check("spread_floor", spread_floor)
        if spread_floor is not None and self.objective != "floor":
            raise ValueError(f"spread_floor: only with objective='floor', got objective={self.objective!r}")
        self.spread_floor = (DEFAULT_SPREAD_FLOOR if spread_floor is None else float(spread_floor)) if self.objective == "floor" else None
        self.safe_update = check("safe_update", safe_update)
        self.limits = check("limits", limits)
        # the rows of the program: the barrier rows, and the limit rows with limits="rows"
        self.num_program_rows = self.num_constraints if self.limits == "rows" else self.num_barrier_rows
        self._box_rows = self.limits == "saturate" and self.has_limits
        if self.compile_rollout and self.backend != "native":
            raise ValueError(f"compile: needs backend='native' (cvxpylayers cannot be traced), got backend={self.backend!r}")
        self.layer = SafeDistributionLayer(
            self.control_dim,
            self.num_program_rows,
            form=self.form,
            slack_penalty=self.slack_penalty,
            backend=self.backend,
        )
        if self.compile_rollout:
            # The compiled step must not synchronise: the native solver's fixed-shape mode, which runs the
            # interior point on a fixed buffer of the instances the closed forms leave (none for the unicycle).
            self.layer.solver = NativeSafeDistribution(
                self.control_dim, self.num_program_rows, form=self.form, slack_penalty=self.slack_penalty,
                fallback="bounded", capacity=compile_capacity,
            )

    @property
    def _noise_width(self) -> int:
        # objective="floor": m draws for the program's scale, m for the fixed floor
        return 2 * self.control_dim if self.spread_floor is not None else self.control_dim

    @property
    def _syncs(self) -> bool:
        """The step may synchronise with the host (eager mode: neither ``compile=True`` nor inside a trace)."""
        return not (self.compile_rollout or torch.compiler.is_compiling())

    def _loop_invariants(self, batch, scale=None):
        # Computed and broadcast to the solver's batch once per call: the step is overhead-bound in eager
        # mode (B small tensors per op), so every op saved there counts T times.
        P0, c = (self.noise_scale if scale is None else scale), self.c
        floor = None
        if self.spread_floor is not None:  # the program keeps sqrt(1 - rho^2) P0 of the nominal, rho P0 is fixed
            rho = self.spread_floor
            floor = (rho * P0, P0.expand(batch, *P0.shape), self.quadratic_terms(rho * P0) if self.control_dim <= 3 else None)
            P0 = math.sqrt(1.0 - rho * rho) * P0
        return (P0.new_zeros(()).expand(batch, self.control_dim), P0.expand(batch, *P0.shape), c.expand(batch),
                None if self.objective != "explore" else self.spread_weight_of(c).expand(batch), floor)  # fmt: skip

    @staticmethod
    def quadratic_terms(floor: torch.Tensor) -> list[tuple[int, int, torch.Tensor]]:
        """``(i, k, w_ik)`` with ``a^T F F^T a = sum w_ik a_i a_k`` over ``i <= k`` (``w_ii = Q_ii``, ``w_ik = 2 Q_ik``,
        ``Q = F F^T``): :meth:`floor_margin`'s form for ``m <= 3``, computed once per call."""
        Q = floor @ floor.mT
        m = Q.shape[-1]
        return [(i, k, Q[i, k] if i == k else 2.0 * Q[i, k]) for i in range(m) for k in range(i, m)]

    def floor_margin(self, A: torch.Tensor, floor: torch.Tensor, c: torch.Tensor, terms=None) -> torch.Tensor:
        r"""``objective="floor"``: the margin ``c ||F^T a_j||`` (``c ||F^T a_j||^2``, paper form) that the fixed
        part ``F = rho P0`` of the samples takes from each row ``a_j`` of ``A (B, J, m)``, for ``c (B,)``.

        The samples are ``u + mu + P eps + F eps'`` with independent standard normals, so ``a^T u`` has the
        variance ``||P^T a||^2 + ||F^T a||^2``. The program holds ``a^T mu - (b + margin) + s >= c ||P^T a||``;
        as ``sqrt(p^2 + f^2) <= p + f``, each row then holds with probability at least ``1 - delta`` (gaussian
        form; exact where the program removed ``P``'s spread along ``a``), and the paper form's variance bound
        ``c (||P^T a||^2 + ||F^T a||^2)`` holds exactly.
        """
        # ||F^T a||^2 = a^T (F F^T) a, as multiply-adds over the entries of a (m small: a product with an inner
        # dimension of m is several times slower on CPU); the floor under the root: a zero row's derivative is zero
        m = A.shape[-1]
        if m > 3:
            f = torch.linalg.vector_norm(A @ floor, dim=-1)  # (B, J)
            return c.unsqueeze(-1) * (f if self.form == "gaussian" else f.square())
        cols, fsq = A.unbind(-1), None
        for i, k, w in self.quadratic_terms(floor) if terms is None else terms:
            term = (cols[i].square() if i == k else cols[i] * cols[k]) * w
            fsq = term if fsq is None else fsq + term
        if self.form != "gaussian":
            return c.unsqueeze(-1) * fsq
        return c.unsqueeze(-1) * fsq.clamp_min(torch.finfo(fsq.dtype).tiny).sqrt()

    def box_minimum(self, A: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``min_{u_min <= v <= u_max} a_j^T (v - u)`` per row of ``A (..., J, m)`` around ``u (..., m)``
        (``-inf`` where a channel the row weighs has no limit on that side): a row ``a_j^T d >= b_j`` with
        ``b_j`` at most this holds for every clamped sample, whatever its draw."""
        lo, hi = (self.u_min - u).unsqueeze(-2), (self.u_max - u).unsqueeze(-2)  # (..., 1, m)
        low = torch.where(A > 0, A * lo, torch.where(A < 0, A * hi, torch.zeros_like(A)))
        return low.sum(-1)

    def mean_in_box(self, A, b, slack, mean, scale, u, c):
        r"""``limits="saturate"``: the program's sampling mean kept inside the box, its spread scaled to keep its rows.

        The program does not see the box: keeping its spread, it may move the mean ``u + mu`` beyond a limit,
        where every clamped sample lands on the limit and the spread is lost (a swing-up braking at a speed
        barrier: all samples at full reverse torque). Where that happens, the mean is clamped to the box,
        ``mu_b = clamp(mu, u_min - u, u_max - u)``, and the scale shrunk uniformly to ``k P`` with the largest
        ``k <= 1`` that keeps every row as the program held it, ``A_j mu_b - b_j + s_j >= c ||k P^T A_j^T||``
        (``k^2``, paper form), the program's slack ``s_j`` included. So each row's chance constraint holds as
        in the program (exact for the clamped samples of single-channel rows, as the program's); a sample
        whose rows do not all hold at ``mu_b`` with no spread keeps the program's solution. A mean inside
        the box is left as it is (in eager mode a batch of such means returns at once, after one host
        synchronisation: the rest of the arithmetic is most of the step's work outside the program where no
        mean leaves the box).

        Args:
            A, b, slack: ``(B, J, m)``, ``(B, J)``, ``(B, J)``: the program's rows and slack.
            mean, scale: ``(B, m)``, ``(B, m, m)``: its solution (deviations from ``u``).
            u: ``(B, m)`` the nominal controls.
            c: ``(B,)`` the chance constant.

        Returns:
            ``(mean, scale)`` as given, or moved into the box.
        """
        inside = torch.minimum(torch.maximum(mean, self.u_min - u), self.u_max - u)
        if self._syncs and not bool((inside != mean).any()):
            return mean, scale  # eager mode: every mean inside (one host synchronisation; compiled: the selection below)
        margin = (A @ inside.unsqueeze(-1)).squeeze(-1) - b + slack  # (B, J)
        spread = torch.linalg.vector_norm(A @ scale, dim=-1)  # ||P^T A_j^T||
        need = c.unsqueeze(-1) * (spread if self.form == "gaussian" else spread.square())
        k = torch.where(need > 0, margin / need.clamp_min(torch.finfo(need.dtype).tiny), math.inf).amin(-1).clamp(0.0, 1.0)
        k = k if self.form == "gaussian" else k.sqrt()
        move = (inside != mean).any(-1) & (margin >= 0).all(-1)
        return torch.where(move.unsqueeze(-1), inside, mean), torch.where(move[:, None, None], scale * k[:, None, None], scale)

    def solve_with_floor(self, A, b, mu0, P0, c, floor):
        r"""``objective="floor"``: the program with the floor's margin, and the paper's where that needs slack.

        The rows are tightened by :meth:`floor_margin` and the program solved with the nominal scale
        ``sqrt(1 - rho^2) P0`` and the paper's objective. Where it needs slack (rows pressing from opposite
        sides closer than the floor's margins: a gap narrower than the floor's spread, or a robot inside
        the chance margin), the floor cannot be kept: that sample's program is solved again without it, as
        the paper's program with ``P0``, and its samples carry no floor. So every row holds with the chance
        constraint's probability wherever either program is feasible, and the floor is dropped only where
        keeping it would break a row.

        In eager mode only the programs that need it are solved again (an index of them: one host
        synchronisation per horizon step where some do); compiled, all of them are, the results selected
        per sample.

        Args:
            A, b: ``(B, J, m)``, ``(B, J)`` the rows (void rows zero).
            mu0, P0, c: the program's nominal mean, its nominal scale ``sqrt(1 - rho^2) P0`` and ``c`` (batched).
            floor: ``(F, P0_full, terms)``: the floor ``rho P0`` ``(m, m)``, the nominal scale ``P0`` batched and
                :meth:`quadratic_terms` of ``F`` (None for ``m > 3``).

        Returns:
            ``(mean, scale, slack, converged, b, keep, status)``: the solution, the rows' bounds it holds (``b``
            plus the floor's margin where kept), ``keep (B,)`` bool, the floor kept, and the int64
            :class:`~torch_mppi_cbf.solver.safe_distribution.Status` of each program that was kept.
        """
        F, P0_full, terms = floor
        fm = self.floor_margin(A, F, c, terms)
        tight = b + fm
        mean, scale, slack, converged = self.layer.solve_prepared(A, tight, mu0, P0, c, None)
        keep, status = self.layer.status(slack, tight, converged)
        keep = keep & converged
        if self.compile_rollout:  # no host synchronisation: solve every program again, select
            alt = self.layer.solve_prepared(A, b, mu0, P0_full, c, None)
            pick = lambda x, y: torch.where(keep.reshape(-1, *([1] * (x.dim() - 1))), x, y)  # noqa: E731
            mean, scale, slack, converged = (pick(x, y) for x, y in zip((mean, scale, slack, converged), alt))
            status = pick(status, self.layer.status(alt[2], b, alt[3])[1])
            bounds = torch.where(keep.unsqueeze(-1), tight, b)
        else:
            redo = (~keep).nonzero().squeeze(-1)
            bounds = tight  # (no selection over the rows where every program kept the floor, the common case)
            if redo.numel():
                alt = self.layer.solve_prepared(A[redo], b[redo], mu0[redo], P0_full[redo], c[redo], None)
                mean, scale, slack, converged = (x.index_put((redo,), y) for x, y in zip((mean, scale, slack, converged), alt))
                status = status.index_put((redo,), self.layer.status(alt[2], b[redo], alt[3])[1])
                bounds = tight.index_put((redo,), b[redo])
        return mean, scale, slack, converged, bounds, keep, status

    def _update_costs(self, x, U, du, S, t):
        return self.safe_update_costs(x, U, du, S, t) if self.safe_update else S

    def safe_update_costs(self, x, U, du, S, t):
        r"""``safe_update=True``: the costs with ``inf`` for the samples whose first control breaks a barrier row.

        At the current state every sample's first program has the same rows ``A d >= b`` (the condition around
        the nominal ``u_0``, without the disturbance margin), linear in the perturbation ``d``. A sample whose
        applied first perturbation ``d_k`` (clamped to the limits) breaks one (beyond the feasibility tolerance)
        gets the weight zero, wherever some sample keeps them all: the action ``u_0 + sum_k w_k d_k`` is then a
        convex combination of points of the polyhedron and satisfies every row exactly. Without it the update
        weighs every sample, and with the temperature of most costs (an effective sample size near 1) its best
        sample is the action, which is one of the chance constraint's ``delta`` tail where that tail is cheaper
        (closer to the goal through the obstacle). Where no sample keeps the rows (they need slack), ``S`` is
        left as it is.

        Args:
            x: ``(E, n)`` states; ``U``: ``(E, T, m)`` the nominal; ``du``: ``(E, K, T, m)`` the perturbations;
            ``S``: ``(E, K)`` the rollout costs; ``t``: ``(E,)`` the times.

        Returns:
            ``(E, K)`` the costs the update law weighs.
        """
        tk = t[:, None] if self.barrier.time_varying else None
        A, b, _ = self.rows(x[:, None], U[:, None, 0], tk, limits=self.limits == "rows")  # (E, 1, J, m), (E, 1, J)
        A, b = A[:, 0], b[:, 0]
        A, b = void_rows(A, b)
        res = du[:, :, 0] @ A.mT - b[:, None]  # (E, K, J): >= 0 where a row holds
        tol = feasibility_tolerance(res.dtype) * (1.0 + b.abs())[:, None]
        safe = (res.detach() >= -tol).all(-1)  # (E, K)
        return torch.where(safe | ~safe.any(-1, keepdim=True), S, torch.inf)

    def spread_weight_of(self, c: torch.Tensor) -> torch.Tensor:
        """``()`` the weight ``w`` of the scale term for the constant ``c`` (``objective="explore"``):
        :attr:`spread_weight`, or ``EXPLORE_MARGIN c sqrt(m)`` (differentiable in ``c``)."""
        if self.spread_weight is not None:
            return c.new_tensor(self.spread_weight)
        return (EXPLORE_MARGIN * math.sqrt(self.control_dim)) * c

    def _sample_step(self, xt, ut, eps_k, tk, inv):
        mu0, P0, c, w, floor = inv
        E, K = eps_k.shape[:2]
        m = self.control_dim
        J, Jp, Jb, B = self.num_constraints, self.num_program_rows, self.num_barrier_rows, E * K
        class_k = self.class_k()
        A, b, h = self.rows(xt, ut, tk, class_k=class_k, limits=self.limits == "rows")
        if self.disturbance_scale is not None:  # the executed control carries the disturbance: tighten the barrier rows
            margin = self.disturbance_margin(A[..., :Jb, :], h, xt, class_k[0])
            b = torch.cat((b[..., :Jb] + margin, b[..., Jb:]), -1)
        # a row with any non-finite entry (a sample whose state blew up) becomes the void 0 >= 0
        # limits="saturate": a row every clamped sample satisfies is void too
        A, b = void_rows(A, b, self.box_minimum(A, ut) >= b if self._box_rows else None, sync=self._syncs)
        A, b = A.reshape(B, Jp, m), b.reshape(B, Jp)
        if floor is None:
            mean, scale, slack, converged = self.layer.solve_prepared(A, b, mu0, P0, c, w)
            keep = status = None
        else:  # objective="floor"
            mean, scale, slack, converged, b, keep, status = self.solve_with_floor(A, b, mu0, P0, c, floor)
        if self._box_rows:
            mean, scale = self.mean_in_box(A, b, slack, mean, scale, ut.expand(E, K, m).reshape(B, m), c)
        du = (mean + rows_times(scale, eps_k[..., :m].reshape(B, m))).reshape(E, K, m)  # reparameterised
        if keep is not None:
            du = du + keep.to(du.dtype).reshape(E, K, 1) * perturb(eps_k[..., m:], floor[0])
        v = self.clamp(ut + du)  # the actuator saturates (limits="saturate": the limits' semantics)
        if status is None:
            _, status = self.layer.status(slack, b, converged)
        if Jp < J:  # limits="saturate": the limit rows are not in the program, their slack is zero
            slack = torch.cat((slack, slack.new_zeros(()).expand(B, J - Jp)), -1)
        return v, (v - ut if self.has_limits else du), status.reshape(E, K), slack.reshape(E, K, J)

    def _filter(self, x, u, t):
        if self.disturbance_scale is None:
            return self.clamp(u), None, None
        class_k = self.class_k()
        A, b, h = self.rows(x, u, t, class_k=class_k)
        Jb = self.num_barrier_rows
        r = torch.cat((b[..., :Jb] + self.disturbance_margin(A[..., :Jb, :], h, x, class_k[0]), b[..., Jb:]), -1)
        return filter_action(self, A, r, u, self.filter_penalty)
