r"""The closed loop: one controller against ``E`` simulated scenes, step by step, with observers.

Every closed loop of the package is :class:`Loop`: single-robot episodes
(:func:`~torch_mppi_cbf.sim.runner.run_episode`, ``E = 1``, the controller called with ``(n,)`` states), the
experiment engine's batches (:func:`~torch_mppi_cbf.experiments.episodes.run_batch`), tuning's
differentiable loop (:class:`~torch_mppi_cbf.tuning.ClosedLoop`) and the scripts. What they keep differs,
and is an *observer*: an object whose ``on_step(loop, step)`` sees every :class:`Step` (the episode
histories of :class:`EpisodeLog`, TensorBoard scalars, sample rollouts, CBF diagnostics, timing, the
tuning loss).

**The world.** :class:`SceneBatch` holds ``E`` :class:`~torch_mppi_cbf.sim.scenarios.Scenario` s: their
starts, goals, tolerances, step limits and disturbances as tensors, one batched barrier whose rows come
from the scenes' obstacles (every kind, moving ones included), the goal cost with one goal per scene, the
plant of ``E`` environments (:meth:`SceneBatch.plant`) and the bookkeeping of each scene in closed form
(:meth:`SceneBatch.min_barrier`, :meth:`SceneBatch.clearance`: the scenes' own
:meth:`~torch_mppi_cbf.sim.scenarios.Scenario.min_barrier` and :meth:`~torch_mppi_cbf.sim.scenarios.Scenario.clearance`
on the batch at once).

**One control step** ``k`` (state ``x_k`` at time ``k dt``) of environment ``e``:

.. math::

    u_{e,k} = \pi(x_k)_e,\qquad
    x_{e,k+1} = \begin{cases} \mathrm{step}(x_{e,k}, \mathrm{sat}(u_{e,k}) + w_{e,k}) & e \text{ active} \\
                              x_{e,k} & e \text{ finished} \end{cases}

(:meth:`~torch_mppi_cbf.sim.plant.Plant.step`: ``sat`` the actuator limits, ``w`` the environment's
disturbance from its own generator). The controller acts on every environment it holds (all of them,
unless the engine compacted the batch); a finished environment is frozen and its later actions are
discarded. An environment finishes at its goal (``||p - p_d|| <= goal_tolerance``), at its step limit, at
a non-finite action or state (recorded as its ``failure``: a bug, recorded rather than raised so the
batch survives it), and, as the :class:`Rules` say, at its first collision (``min_j h_j(x, t) < 0``) or
its first stall.

**Seeding** (one rule for every loop). Environment ``e`` runs episode seed ``seeds[e]``: its plant's
generator is seeded with :func:`~torch_mppi_cbf.sim.plant.plant_seed` of it, so its disturbance does not
depend on the batch it runs in. The controller's generator (``controller.reset(seed=...)``) and the global
``torch`` generator (for controllers that draw from it) are seeded with the first environment's seed, so
with ``E > 1`` an environment's sampling noise depends on the batch. ``None``: nothing is reseeded (the
plant's generators draw from the OS).

**Gradients.** ``grad=False`` (evaluation) runs each step under ``torch.no_grad()``; ``grad=True`` leaves
the ambient grad mode, so the executed states carry the graph through the controller's actions and the
plant's step (the disturbance carries none): the tuning loop.
"""

from __future__ import annotations

import contextlib
import inspect
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Iterable, Protocol, Sequence

import torch

from ..cbf.barriers import align
from .scenarios import ObstacleTable, Scenario, _with_body, barrier_of

__all__ = ["EpisodeLog", "EpisodeResult", "Loop", "Observer", "Rules", "SceneBatch", "Step", "episode_result",
           "per_env", "reset_controller", "running_cost", "stall_step"]

W_POS = 10.0
W_VEL = 1.0
"""Weights of the running cost eq. ``sim_cost_function``: ``q = 10 ||p_d - p||^2 + (v_d - v)^2``."""


# ------------------------------------------------------------------------------------------------ rules
@dataclass(frozen=True)
class Rules:
    r"""When an episode stops besides the goal and the step limit, and what counts as a deadlock.

    A *stall* at step ``s`` is little progress over a window (the one deadlock test of the package):

    .. math::

        s \ge W \quad\text{and}\quad d_{s-W} - d_s < \Delta, \qquad d_t = \|p_t - p_d\| ,

    with ``W = stall_window`` steps (default 40, 2 s at ``dt = 0.05``) and ``Delta = stall_progress`` (default
    0.25 m; a robot at ``v_des = 2`` covers 4 m in 2 s). An episode that ends unreached, without a failure,
    with the stall condition holding at its last step is a **deadlock** (:meth:`deadlocked`). Stopping at
    the first event is the same as truncating a longer episode there (the states up to it do not depend
    on what follows).

    Attributes:
        stop_on_collision: stop at the first state with ``min_j h_j < 0``.
        stop_on_stall: stop at the first stall.
        stall_window: ``W`` (steps).
        stall_progress: ``Delta`` (m).

    Raises:
        ValueError: a non-positive window or a negative progress.
    """

    stop_on_collision: bool = False
    stop_on_stall: bool = False
    stall_window: int = 40
    stall_progress: float = 0.25

    def __post_init__(self) -> None:
        w = self.stall_window
        if isinstance(w, bool) or not isinstance(w, int) or w < 1:
            raise ValueError(f"stall_window: expected a positive integer, got {w!r}")
        if not (isinstance(self.stall_progress, (int, float)) and math.isfinite(self.stall_progress)
                and self.stall_progress >= 0):
            raise ValueError(f"stall_progress: expected a finite number >= 0, got {self.stall_progress!r}")

    def describe(self) -> str:
        """One sentence for tables."""
        stops = [s for s, on in (("collision", self.stop_on_collision), ("stall", self.stop_on_stall)) if on]
        return (f"deadlock: not reached and the distance to the goal decreased by less than {self.stall_progress:g} m "
                f"over the last {self.stall_window} steps; episodes stop at "
                + ", ".join(["the goal", "the step limit"] + [f"the first {s}" for s in stops]))

    def stalled(self, then: torch.Tensor, latest: torch.Tensor) -> torch.Tensor:
        """``d_{s-W} - d_s < Delta`` from the distances ``then = d_{s-W}`` and ``latest = d_s`` (any shape)."""
        return (then - latest) < self.stall_progress

    def deadlocked(self, distances: torch.Tensor, steps, reached) -> torch.Tensor:
        """Deadlocked episodes: not ``reached`` and stalled at their last step ``S = steps``, ``S >= W``.

        Args:
            distances: ``(..., S_max + 1)`` distances to the goal of the executed states (entries past an
                episode's ``steps`` are not read).
            steps: ``(...)`` executed steps (ints or a tensor).
            reached: ``(...)`` bools.

        Returns:
            ``(...)`` bool.
        """
        steps = torch.as_tensor(steps, device=distances.device)
        reached = torch.as_tensor(reached, device=distances.device)
        W = self.stall_window
        now = distances.gather(-1, steps[..., None]).squeeze(-1)
        then = distances.gather(-1, (steps - W).clamp(min=0)[..., None]).squeeze(-1)
        return ~reached & (steps >= W) & self.stalled(then, now)


def stall_step(distances: torch.Tensor, rules: Rules) -> int | None:
    """The first step ``s`` with ``s >= W`` and ``d_{s-W} - d_s < Delta`` (``None`` if none); ``distances (S+1,)``."""
    W = rules.stall_window
    if distances.numel() <= W:
        return None
    hit = rules.stalled(distances[:-W], distances[W:])  # index i: s = i + W
    idx = hit.nonzero()
    return int(idx[0]) + W if idx.numel() else None


# ------------------------------------------------------------------------------------------------ scenes
class SceneBatch:
    """``E`` scenes as one controller's world: shared model, time step and limits; per-scene starts, goals,
    tolerances, step limits, disturbances and obstacles.

    Quacks like a :class:`~torch_mppi_cbf.sim.scenarios.Scenario` for
    :func:`~torch_mppi_cbf.sim.runner.build_controller` (``dynamics()``, ``cost()``, ``barrier()``, ``u_min``,
    ``u_max``), with an environment dimension ``E`` first in the barrier's and the cost's parameters.

    Args:
        scenarios: the ``E`` scenes; they must share ``dt``, ``v_des``, ``arrive_radius``, ``cost_scale``, the robot
            ``model``, the actuator limits ``u_min`` / ``u_max``, the ``footprint`` and the ``goal_distance`` (one
            controller, one cost, one plant model for the batch).

    Attributes:
        scenarios: the scenes (a tuple).
        start: ``(E, n)`` start states (float64).
        goal: ``(E, 2)`` goals (float64).
        goal_tolerance: ``(E,)`` (float64).
        max_steps: ``(E,)`` int64 step limits.
        disturbance: ``(E, m)`` standard deviations of the plants' disturbance (float64).
        dt, v_des, arrive_radius, cost_scale, model: shared by every scene.
        u_min, u_max: the scenes' shared actuator limits (as in :class:`~torch_mppi_cbf.sim.scenarios.Scenario`:
            ``m`` numbers with ``-inf`` / ``inf`` for none, or ``None``).

    Raises:
        ValueError: no scene, a non-:class:`~torch_mppi_cbf.sim.scenarios.Scenario`, or scenes that differ in a
            shared field.

    Example:
        >>> b = SceneBatch([Scenario.builtin("single"), Scenario.builtin("crossing")])
        >>> b.num_envs, b.barrier().batch_shape, b.time_varying
        (2, (2,), True)
        >>> p = torch.tensor([[2.2, 1.0], [4.0, 0.0]], dtype=torch.float64)  # one position per scene
        >>> [round(v, 6) for v in b.clearance(p, torch.tensor([0.0, 0.8], dtype=torch.float64)).tolist()]
        [0.5, -0.8]
    """

    SHARED = ("dt", "v_des", "arrive_radius", "cost_scale", "model", "u_min", "u_max", "footprint", "goal_distance")

    def __init__(self, scenarios: Sequence[Scenario]) -> None:
        scenarios = tuple(scenarios)
        if not scenarios:
            raise ValueError("scenarios: expected at least one Scenario, got none")
        for i, s in enumerate(scenarios):
            if not isinstance(s, Scenario):
                raise ValueError(f"scenarios[{i}]: expected a Scenario, got {type(s).__name__}")
        for name in self.SHARED:
            values = list(dict.fromkeys(getattr(s, name) for s in scenarios))
            if len(values) > 1:
                raise ValueError(f"scenarios: expected one {name} for the batch (one controller), got {values}")
        first = scenarios[0]
        f64 = lambda rows: torch.tensor(rows, dtype=torch.float64)  # noqa: E731
        self.scenarios = scenarios
        self.start = f64([s.start for s in scenarios])
        self.goal = f64([s.goal for s in scenarios])
        self.goal_tolerance = f64([s.goal_tolerance for s in scenarios])
        self.max_steps = torch.tensor([s.max_steps for s in scenarios])
        self.disturbance = f64([s.disturbance for s in scenarios])
        self.dt, self.v_des, self.arrive_radius, self.model = first.dt, first.v_des, first.arrive_radius, first.model
        self.cost_scale = first.cost_scale
        self.u_min, self.u_max = first.u_min, first.u_max
        self.footprint = first.footprint_model()
        self._tables: dict[tuple[torch.dtype, torch.device], ObstacleTable] = {}

    @classmethod
    def from_scenarios(cls, scenarios: Sequence[Scenario]) -> SceneBatch:
        """``SceneBatch(scenarios)``."""
        return cls(scenarios)

    @property
    def num_envs(self) -> int:
        """``E``."""
        return len(self.scenarios)

    def __len__(self) -> int:
        return len(self.scenarios)

    @property
    def stochastic(self) -> bool:
        """Some scene has a disturbance."""
        return bool((self.disturbance > 0).any())

    @property
    def limited(self) -> bool:
        """The scenes have actuator limits."""
        return any(v is not None and any(math.isfinite(x) for x in v) for v in (self.u_min, self.u_max))

    @property
    def time_varying(self) -> bool:
        """Some scene has a moving obstacle."""
        return any(s.time_varying for s in self.scenarios)

    def limits(self) -> tuple[list[float], list[float]]:
        """``(u_min, u_max)`` as lists of ``m`` numbers (``-inf`` / ``inf`` where a scene has no limit)."""
        m = self.dynamics().control_dim
        lo = list(self.u_min) if self.u_min is not None else [-math.inf] * m
        hi = list(self.u_max) if self.u_max is not None else [math.inf] * m
        return lo, hi

    def dynamics(self):
        """The scenes' robot model with their ``dt`` (by default ``Unicycle(dt)``)."""
        return self.scenarios[0].dynamics()

    def cost(self):
        """:class:`~torch_mppi_cbf.costs.GoalCost` with per-environment goals ``(E, 2)`` (default dtype), times the
        scenes' ``cost_scale``; for a geodesic ``goal_distance`` one
        :class:`~torch_mppi_cbf.cost_to_go.DistanceField` per scene, on one grid over all the scenes' boxes."""
        from ..cost_to_go import DistanceField
        from ..costs import GoalCost

        s, field = self.cost_scale, None
        if self.scenarios[0].goal_distance[0] != "euclidean":
            boxes = [sc.field_bounds() for sc in self.scenarios]
            lower = tuple(min(b[0][k] for b in boxes) for k in (0, 1))
            upper = tuple(max(b[1][k] for b in boxes) for k in (0, 1))
            field = DistanceField.stack([sc.distance_field(lower, upper) for sc in self.scenarios])
        return GoalCost(self.goal.to(torch.get_default_dtype()), v_des=self.v_des, w_pos=10.0 * s, w_vel=s,
                        arrive_radius=self.arrive_radius, distance=field)

    def barrier(self):
        """Every scene's obstacles as one barrier with an environment dimension (default dtype): the rows of
        each kind stacked as in :meth:`~torch_mppi_cbf.sim.scenarios.Scenario.barrier`, parameters ``(E, N, ...)``,
        a scene's rows padded with ``mask`` False to the largest count of each kind
        (:func:`~torch_mppi_cbf.sim.scenarios.barrier_of`); with a footprint, seen by every disc of the body."""
        return _with_body(barrier_of([s.obstacle_records() for s in self.scenarios], batched=True), self.scenarios[0])

    def controller(self, cls=None, **options):
        """A controller for the batch: ``cls(dynamics, cost, barrier, num_envs=E, **options)``, with the scenes'
        actuator limits as its ``u_min`` / ``u_max`` unless ``options`` set them.

        Args:
            cls: a :class:`~torch_mppi_cbf.controllers.base.SamplingController` subclass (default
                :class:`~torch_mppi_cbf.MPPICBF`).
            **options: its options (``num_samples``, ``alpha``, ...).
        """
        if cls is None:
            from ..controllers.mppi_cbf import MPPICBF as cls
        if self.limited:
            lo, hi = self.limits()
            options = {"u_min": lo, "u_max": hi, **options}
        return cls(self.dynamics(), self.cost(), self.barrier(), num_envs=self.num_envs, **options)

    def _table(self, like: torch.Tensor) -> ObstacleTable:
        key = (like.dtype, like.device)
        if key not in self._tables:
            self._tables[key] = ObstacleTable([s.obstacle_records() for s in self.scenarios], like.dtype, like.device)
        return self._tables[key]

    def min_barrier(self, positions: torch.Tensor, t=None) -> torch.Tensor:
        r"""``min_j h_j(p, t)`` of each scene's own obstacles: positions ``(E, ..., 2)`` -> ``(E, ...)``, ``t`` (s)
        broadcastable to ``positions.shape[:-1]`` (``None``: 0).

        Scene ``e``'s entries are :meth:`~torch_mppi_cbf.sim.scenarios.Scenario.min_barrier` of ``scenarios[e]``
        (the same closed forms, :class:`~torch_mppi_cbf.sim.scenarios.ObstacleTable`).

        Raises:
            ValueError: positions without the environment dimension ``E`` first or without 2 coordinates last.
        """
        return self._table(positions).barrier_values(positions, t)

    def clearance(self, positions: torch.Tensor, t=None) -> torch.Tensor:
        r"""Signed distance (m) to each scene's nearest obstacle, negative inside (as :meth:`min_barrier`; scene
        ``e``'s entries are :meth:`~torch_mppi_cbf.sim.scenarios.Scenario.clearance` of ``scenarios[e]``)."""
        return self._table(positions).signed_distance(positions, t)

    def collided(self, x: torch.Tensor, t=None) -> torch.Tensor:
        """``(E,)`` bool: the robot at states ``x (E, n)`` overlaps an obstacle of its scene at time ``t``: the
        position inside one (``min_barrier < 0``), or with a footprint one of its discs
        (:meth:`~torch_mppi_cbf.sim.scenarios.Scenario.body_clearance` ``< 0``)."""
        if self.footprint is None:
            return self.min_barrier(x[:, :2], t) < 0
        from ..cbf.footprint import heading_index_of

        centres = self.footprint.centers(x, heading_index_of(self.dynamics()))  # (E, D, 2)
        t = None if t is None else torch.as_tensor(t, dtype=x.dtype, device=x.device)
        if t is not None and t.dim() == 1:
            t = t.unsqueeze(-1)
        return ((self.clearance(centres, t) - self.footprint.radii.to(x)).amin(-1)) < 0

    def plant(self, seeds: Sequence[int | None] | None = None, dtype: torch.dtype = torch.float64,
              device: torch.device | str | None = None):
        """The executed system of the ``E`` scenes: :class:`~torch_mppi_cbf.sim.plant.Plant` with one generator per
        environment, environment ``e``'s seeded with :func:`~torch_mppi_cbf.sim.plant.plant_seed` of its episode
        seed ``seeds[e]`` (``None``: drawn from the OS), its disturbance the scene's, the scenes' limits.

        Args:
            seeds: ``E`` episode seeds (default all ``None``).
            dtype, device: of the plant's states.

        Raises:
            ValueError: not ``E`` seeds.
        """
        from .plant import Plant, plant_seed

        seeds = [None] * self.num_envs if seeds is None else list(seeds)
        if len(seeds) != self.num_envs:
            raise ValueError(f"seeds: expected {self.num_envs} episode seeds (one per scene), got {len(seeds)}")
        dyn = self.dynamics().to(device=device, dtype=dtype)
        return Plant(dyn, self.disturbance.tolist(), envs=self.num_envs, dtype=dtype,
                     seed=[None if s is None else plant_seed(s) for s in seeds], u_min=self.u_min, u_max=self.u_max)


# ------------------------------------------------------------------------------------------------ results
def running_cost(scenario: Scenario, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    r"""Eq. ``sim_cost_function`` of the executed steps: ``q_t = 10 ||p_d - p_t||^2 + (v_d - v_t)^2``.

    Closed form with the scenario model's speed (the unicycle's ``v = u[..., 0]``), independent of the
    controllers' cost modules.

    Args:
        scenario: provides ``p_d`` and ``v_d``.
        states: ``(S, n)`` states ``x_0 .. x_{S-1}`` (position in the first two entries).
        actions: ``(S, m)`` actions applied in them (speed in the first entry).

    Returns:
        ``(S,)`` running costs.
    """
    goal = scenario.goal_tensor(states.dtype, states.device)
    speed = scenario.dynamics().speed(states, actions) if actions.shape[0] else actions.new_zeros(0)
    return W_POS * (goal - states[..., :2]).square().sum(-1) + W_VEL * (scenario.v_des - speed).square()


@dataclass(frozen=True)
class EpisodeResult:
    """One closed-loop episode (``S`` executed control steps).

    Attributes:
        states: ``(S+1, n)`` executed states, the start included (float64, CPU).
        actions: ``(S, m)`` applied actions.
        step_costs: ``(S,)`` running cost ``q(x_t, u_t)`` of eq. ``sim_cost_function`` (:func:`running_cost`).
        min_barrier: ``(S+1,)`` ``min_j h_j(x_t, t dt)`` of every executed state, each at its time
            (:meth:`~torch_mppi_cbf.sim.scenarios.Scenario.min_barrier`: state ``t`` is at time ``t dt``).
        safe_fraction: ``(S,)`` fraction of the controller's samples whose rollout stayed safe
            (``ctrl.last.safe_fraction``; NaN if the controller reports none).
        ess: ``(S,)`` effective sample size of the MPPI weights (``ctrl.last.ess``; NaN if none).
        solver_ms: ``(S,)`` time in the safe-distribution / QP solver if the controller reports it
            (``ctrl.last.solver_ms``), else NaN.
        step_ms: ``(S,)`` wall-clock time of each control call (ms; of the whole batch for a batch).
        ms_per_step: mean of ``step_ms`` (NaN for ``S = 0``).
        reached: the final position is within ``goal_tolerance`` of the goal (and no failure).
        collided: some executed state, the start included, is inside an obstacle at its time
            (``clearance < 0``, equivalently ``min_j h_j < 0``; with a footprint, the body overlaps one).
        steps: ``S``.
        failure: ``None``, or why the episode stopped early (a non-finite action or state: a bug,
            recorded rather than raised so a batch of episodes survives it).
        samples: ``{t: (states (K, T+1, n), costs (K,))}`` sample rollouts of the control calls at the
            requested steps ``t`` (those reached).
        clearance: ``(S+1,)`` signed distance (m) of every executed state to the nearest obstacle at its
            time (:meth:`~torch_mppi_cbf.sim.scenarios.Scenario.clearance`), negative inside; with a footprint,
            the body's (:meth:`~torch_mppi_cbf.sim.scenarios.Scenario.body_clearance`).
    """

    states: torch.Tensor
    actions: torch.Tensor
    step_costs: torch.Tensor
    min_barrier: torch.Tensor
    safe_fraction: torch.Tensor
    ess: torch.Tensor
    solver_ms: torch.Tensor
    step_ms: torch.Tensor
    ms_per_step: float
    reached: bool
    collided: bool
    steps: int
    failure: str | None = None
    samples: dict[int, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)
    clearance: torch.Tensor | None = None

    @property
    def success(self) -> bool:
        """Reached the goal without a collision."""
        return self.reached and not self.collided

    @property
    def min_barrier_overall(self) -> float:
        """``min_t min_j h_j(x_t)`` over the executed states (the start included)."""
        return float(self.min_barrier.min())

    @property
    def min_clearance(self) -> float:
        """``min_t`` :attr:`clearance` (m) over the executed states, the start included (NaN if not recorded)."""
        return math.nan if self.clearance is None else float(self.clearance.min())

    @property
    def mean_safe_fraction(self) -> float:
        """Mean over steps of :attr:`safe_fraction` (NaN for ``S = 0`` or when unreported)."""
        return float(self.safe_fraction.mean()) if self.steps else math.nan

    @property
    def total_cost(self) -> float:
        """Sum of :attr:`step_costs`."""
        return float(self.step_costs.sum())


def episode_result(scenario: Scenario, states: torch.Tensor, actions: torch.Tensor, *, safe_fraction: torch.Tensor,
                   ess: torch.Tensor, solver_ms: torch.Tensor, step_ms: torch.Tensor, failure: str | None = None,
                   samples: dict | None = None) -> EpisodeResult:
    """The :class:`EpisodeResult` of executed ``states (S+1, n)`` and ``actions (S, m)`` (float64) on ``scenario``:
    the bookkeeping in the scenario's closed forms, each state at its time ``t dt``."""
    S = actions.shape[0]
    times = torch.arange(S + 1, dtype=states.dtype) * scenario.dt
    min_h = scenario.min_barrier(states[:, :2], times)
    clearance = scenario.body_clearance(states, times)  # the position's without a footprint
    goal = scenario.goal_tensor(states.dtype)
    at_goal = bool(torch.linalg.vector_norm(states[-1, :2] - goal) <= scenario.goal_tolerance)
    return EpisodeResult(
        states=states, actions=actions, step_costs=running_cost(scenario, states[:-1], actions), min_barrier=min_h,
        safe_fraction=safe_fraction, ess=ess, solver_ms=solver_ms, step_ms=step_ms,
        ms_per_step=float(step_ms.mean()) if S else math.nan, reached=at_goal and failure is None,
        collided=bool((clearance < 0).any()), steps=S, failure=failure, samples=samples or {}, clearance=clearance,
    )  # fmt: skip


# ------------------------------------------------------------------------------------------------ the loop
def reset_controller(controller, seed: int | None) -> None:
    """The seeding rule of every loop: with ``seed``, reseed the global ``torch`` generator and call
    ``controller.reset(seed=seed)`` (the contract's reseed of the controller's own generator) where its
    ``reset`` takes a seed; else ``controller.reset()``. Controllers without ``reset`` are left alone."""
    if seed is not None:
        torch.manual_seed(seed)  # for controllers that draw from the global generator
    reset = getattr(controller, "reset", None)
    if reset is None:
        return
    if seed is not None and "seed" in inspect.signature(reset).parameters:
        reset(seed=seed)
    else:
        reset()


@dataclass(frozen=True, eq=False)
class Step:
    """One control step ``k`` of a :class:`Loop`, as its observers see it (tensors in the loop's dtype).

    Attributes:
        k: the step index (state ``x`` at time ``k dt``).
        x: ``(E, n)`` states before the step.
        u: ``(E, m)`` commanded actions (zeros for the environments the controller does not hold and for a
            non-finite action), before the plant's saturation.
        x_next: ``(E, n)`` states after the step (unchanged for the environments that did not move).
        active: ``(E,)`` bool, the environment's episode was running before the step.
        moved: ``(E,)`` bool, it executed the step (active, finite action and state).
        held: ``(E_held,)`` indices of the environments the controller acted on (``x[held]`` was its input).
        controller: the controller that acted.
        diag: its ``last`` diagnostics after the call (``None`` if it keeps none).
        ms: wall-clock time of the control call (ms; NaN unless the loop is timed).
        cpu_ms: CPU time of the calling thread during the call (ms; NaN unless timed).
    """

    k: int
    x: torch.Tensor
    u: torch.Tensor
    x_next: torch.Tensor
    active: torch.Tensor
    moved: torch.Tensor
    held: torch.Tensor
    controller: Any
    diag: Any
    ms: float
    cpu_ms: float


class Observer(Protocol):
    """What a :class:`Loop` calls after every step (:class:`Step`), after the episodes' ends are updated."""

    def on_step(self, loop: Loop, step: Step) -> None: ...


FIRST = object()
"""``Loop(controller_seed=FIRST)``, the default: the controller's seed is the first environment's episode seed."""


class _CallablePlant:
    """A plain plant ``fn(x (n,), u (m,)) -> x'`` of one environment, as the loop steps plants: ``(1, n)``."""

    def __init__(self, fn) -> None:
        self.fn = fn

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(self.fn(x[0], u[0])).reshape(1, -1)


class Loop:
    """``E`` environments of a :class:`SceneBatch` in closed loop with one controller (module docstring).

    Constructing it applies the seeding rule (:func:`reset_controller` with the controller seed), builds the
    plant and puts every environment at its start; :meth:`step` advances one control step, :meth:`advance`
    several or until every episode ended.

    Args:
        controller: ``x (E_held, n) -> u (E_held, m)``; with ``batched=False`` (``E = 1``) ``x (n,) -> u (m,)``.
        scenes: the world.
        seeds: ``E`` episode seeds (entries ``None``: not reseeded, the plant's generator from the OS;
            default all ``None``).
        controller_seed: the seed of the controller's generator and of the global one (default ``seeds[0]``).
        limits: ``(E,)`` step limits (default the scenes' ``max_steps``).
        rules: the stops (:class:`Rules`; the stall window is also what the deadlock test reads).
        plant: ``step(x (E, n), u (E, m)) -> (E, n)`` (default :meth:`SceneBatch.plant` of ``seeds``), or with
            ``batched=False`` also a plain callable ``fn(x (n,), u (m,))``.
        dtype, device: of the states (default float64 on the CPU, the bookkeeping precision).
        batched: the controller takes ``(E, n)`` states (``False``: ``E = 1`` and it takes ``(n,)``).
        grad: keep the graph (the ambient grad mode; the tuning loop) or run without one (evaluation).
        timed: time each control call (wall clock, CUDA synchronised, and the thread's CPU time).
        observers: called after every step, in order.

    Attributes:
        x: ``(E, n)`` current states; ``t``: steps taken (the states are at time ``t dt``); ``steps``:
        ``(E,)`` executed steps per environment; ``done``: ``(E,)`` bool; ``failures``: per environment
        ``None`` or what stopped it; ``controller``, ``held`` (``None``: all environments): what acts, on
        which environments (the engine's compaction replaces them).

    Raises:
        ValueError: ``scenes`` not a :class:`SceneBatch`, wrong ``seeds`` or ``limits``, ``batched=False`` with
            ``E != 1``, or a ``plant`` without ``step``.
    """

    def __init__(self, controller, scenes: SceneBatch, *, seeds: Sequence[int | None] | None = None,
                 controller_seed: int | None | object = FIRST, limits=None, rules: Rules = Rules(), plant=None,
                 dtype: torch.dtype = torch.float64, device: torch.device | str | None = None, batched: bool = True,
                 grad: bool = False, timed: bool = False, observers: Iterable[Observer] = ()) -> None:
        if not isinstance(scenes, SceneBatch):
            raise ValueError(f"scenes: expected a SceneBatch, got {type(scenes).__name__}")
        E = scenes.num_envs
        seeds = [None] * E if seeds is None else list(seeds)
        if len(seeds) != E:
            raise ValueError(f"seeds: expected {E} episode seeds (one per scene), got {len(seeds)}")
        if not batched and E != 1:
            raise ValueError(f"batched: an unbatched controller (x (n,)) runs one scene, got E = {E}")
        limits = scenes.max_steps if limits is None else torch.as_tensor(limits)
        if limits.shape != (E,):
            raise ValueError(f"limits: expected {E} step limits, got shape {tuple(limits.shape)}")
        self.scenes, self.rules, self.batched, self.grad, self.timed = scenes, rules, batched, grad, timed
        self.dtype = dtype
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self.observers = list(observers)
        self.controller, self.held = controller, None
        reset_controller(controller, seeds[0] if controller_seed is FIRST else controller_seed)
        if plant is None:
            plant = scenes.plant(seeds, dtype, self.device)
        elif not batched and callable(plant):
            plant = _CallablePlant(plant)  # fn(x (n,), u (m,)), as the unbatched controller sees states
        elif not hasattr(plant, "step"):
            raise ValueError(f"plant: expected an object with step(x (E, n), u (E, m)), got {type(plant).__name__}")
        self.plant = plant
        self.goal = scenes.goal.to(self.device, dtype)
        self.tol = scenes.goal_tolerance.to(self.device, dtype)
        self.limits = limits.to(self.device)
        self.m = scenes.dynamics().control_dim
        self.x = scenes.start.to(self.device, dtype)
        self.t = 0
        self.steps = torch.zeros(E, dtype=torch.long, device=self.device)
        self.failures: list[str | None] = [None] * E
        dist = self.distance(self.x.detach())
        self.done = (dist <= self.tol) | (self.limits <= 0)
        if rules.stop_on_collision:
            self.done |= scenes.collided(self.x, 0.0)
        self._distances = deque([dist], maxlen=rules.stall_window + 1) if rules.stop_on_stall else None

    @property
    def num_envs(self) -> int:
        """``E``."""
        return self.scenes.num_envs

    def distance(self, x: torch.Tensor) -> torch.Tensor:
        """``(E, ...)`` distance of states ``x (E, ..., n)`` to each environment's goal (differentiable)."""
        return torch.linalg.vector_norm(x[..., :2] - align(self.goal, x, 1, 1), dim=-1)

    def step(self) -> Step:
        """One control step of every environment (module docstring); returns it, after the observers saw it."""
        with contextlib.nullcontext() if self.grad else torch.no_grad():
            step = self._step()
        for obs in self.observers:
            obs.on_step(self, step)
        return step

    def _step(self) -> Step:
        E, m, k = self.num_envs, self.m, self.t
        x, active = self.x, ~self.done
        held = self.held
        inp = x[0] if not self.batched else x if held is None else x[held]
        ms = cpu_ms = math.nan
        if self.timed:
            tic, cpu = time.perf_counter(), time.thread_time()
        u = self.controller(inp)
        if self.timed:
            if isinstance(u, torch.Tensor) and u.is_cuda:
                torch.cuda.synchronize(u.device)  # time the work, not the kernel launch
            ms, cpu_ms = 1e3 * (time.perf_counter() - tic), 1e3 * (time.thread_time() - cpu)
        diag = getattr(self.controller, "last", None)
        u = torch.as_tensor(u).to(device=self.device, dtype=self.dtype)
        if not self.grad:
            u = u.detach()
        u = u.reshape(E if held is None else len(held), m)
        if held is not None:  # the environments not held are finished
            u = x.new_zeros(E, m).index_copy(0, held, u)
        ok_u = torch.isfinite(u.detach()).all(-1)
        u_ok = torch.where(ok_u[:, None], u, 0.0)  # a non-finite action ends its episode; the plant gets 0
        x_new = torch.as_tensor(self.plant.step(x, u_ok)).to(device=self.device, dtype=self.dtype)
        if not self.grad:
            x_new = x_new.detach()
        ok_x = torch.isfinite(x_new.detach()).all(-1)
        bad = active & ~(ok_u & ok_x)
        if bool(bad.any()):  # rare: a bug, recorded per environment
            for e in bad.nonzero().flatten().tolist():
                self.failures[e] = (f"non-finite action {u[e].tolist()} at step {k}" if not ok_u[e] else
                                    f"non-finite state {x_new[e].tolist()} at step {k + 1}")
        moved = active & ok_u & ok_x
        self.x = torch.where(moved[:, None], x_new, x)
        self.steps = self.steps + moved.long()
        self.t = k + 1
        self._finish(active, moved)
        return Step(k=k, x=x, u=u_ok, x_next=self.x, active=active, moved=moved,
                    held=torch.arange(E, device=self.device) if held is None else held, controller=self.controller,
                    diag=diag, ms=ms, cpu_ms=cpu_ms)

    def _finish(self, active: torch.Tensor, moved: torch.Tensor) -> None:
        """The episodes that end with this step: at the goal, the step limit, a failure, the rules' stops."""
        dist = self.distance(self.x.detach())
        ended = (active & ~moved) | (moved & (dist <= self.tol)) | (self.steps >= self.limits)
        if self.rules.stop_on_collision:
            ended |= moved & self.scenes.collided(self.x.detach(), self.t * self.scenes.dt)
        if self._distances is not None:
            self._distances.append(dist)
            if self.t >= self.rules.stall_window:
                ended |= moved & self.rules.stalled(self._distances[0], dist)
        self.done = self.done | ended

    def advance(self, steps: int | None = None, observers: Iterable[Observer] = ()) -> None:
        """``steps`` control steps (every environment, finished ones frozen), or with ``None`` until every
        episode ended; ``observers`` are added for these steps only.

        Raises:
            ValueError: ``steps`` not a positive int or ``None``.
        """
        if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
            raise ValueError(f"steps: expected a positive int or None, got {steps!r}")
        extra = list(observers)
        self.observers += extra
        try:
            if steps is None:
                while not bool(self.done.all()):
                    self.step()
            else:
                for _ in range(steps):
                    self.step()
        finally:
            for obs in extra:
                self.observers.remove(obs)


def per_env(diag: Any, name: str, step: Step, E: int, batched: bool) -> torch.Tensor:
    """``(E,)`` float64 diagnostic ``diag.name`` of the held environments (NaN for the others and when absent).

    A batched controller reports one value per held environment (or one for the batch); an unbatched one
    (``E = 1``) a value whose mean is the environment's."""
    out = torch.full((E,), math.nan, dtype=torch.float64)
    value = getattr(diag, name, None)
    if value is None:
        return out
    v = torch.as_tensor(value).detach().to("cpu", torch.float64)
    if not batched:
        return out.fill_(float(v.mean()))
    v = v.expand(len(step.held)) if v.numel() == 1 else v.reshape(len(step.held))
    return out.index_copy(0, step.held.cpu(), v)


class EpisodeLog:
    """An observer that keeps what :class:`EpisodeResult` reports: the executed states and actions, the
    controller's per-environment diagnostics (``safe_fraction``, ``ess``, ``solver_ms``), the time per step,
    and (unbatched loops) the sample rollouts of the requested steps.

    Args:
        loop: the loop it will observe (its start states are the first entries).
        record_samples_at: control steps whose sample rollouts (``diag.states``, ``diag.costs``) to keep, for
            a loop with an unbatched controller.
    """

    def __init__(self, loop: Loop, record_samples_at: Iterable[int] = ()) -> None:
        self.xs = [loop.x.detach().to("cpu", torch.float64)]
        self.us: list[torch.Tensor] = []
        self.safe: list[torch.Tensor] = []
        self.ess: list[torch.Tensor] = []
        self.solver: list[torch.Tensor] = []
        self.ms: list[float] = []
        self.record_at = {int(t) for t in record_samples_at}
        self.samples: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def on_step(self, loop: Loop, step: Step) -> None:
        E = loop.num_envs
        self.xs.append(step.x_next.detach().to("cpu", torch.float64))
        self.us.append(step.u.detach().to("cpu", torch.float64))
        for hist, name in ((self.safe, "safe_fraction"), (self.ess, "ess"), (self.solver, "solver_ms")):
            hist.append(per_env(step.diag, name, step, E, loop.batched))
        self.ms.append(step.ms)
        if step.k in self.record_at and step.diag is not None and bool(step.moved[0]) and not loop.batched:
            self.samples[step.k] = (step.diag.states.detach().to("cpu").clone(), step.diag.costs.detach().to("cpu").clone())

    def result(self, loop: Loop, e: int) -> EpisodeResult:
        """Environment ``e``'s :class:`EpisodeResult` (its first ``S = loop.steps[e]`` steps: an environment is
        active from the start until its episode ends)."""
        S = int(loop.steps[e])
        scenario = loop.scenes.scenarios[e]
        states = torch.stack([x[e] for x in self.xs[: S + 1]])
        m = loop.m
        col = lambda hist: torch.stack([h[e] for h in hist[:S]]) if S else torch.zeros(0, dtype=torch.float64)  # noqa: E731
        return episode_result(
            scenario, states, torch.stack([u[e] for u in self.us[:S]]) if S else torch.zeros(0, m, dtype=torch.float64),
            safe_fraction=col(self.safe), ess=col(self.ess), solver_ms=col(self.solver),
            step_ms=torch.tensor(self.ms[:S], dtype=torch.float64), failure=loop.failures[e],
            samples=dict(self.samples),
        )  # fmt: skip
