r"""The closed loop: one controller against ``E`` simulated scenes.

:class:`SceneBatch` holds ``E`` :class:`~torch_mppi_cbf.scenarios.Scenario` s as the world of one
controller: their starts, goals, tolerances, step limits and disturbances as tensors, one batched
barrier whose rows come from the scenes' obstacles (every kind, moving ones included), the goal cost
with one goal per scene, and the bookkeeping of each scene in closed form (:meth:`SceneBatch.min_barrier`,
:meth:`SceneBatch.clearance`, the scenes' own :meth:`~torch_mppi_cbf.scenarios.Scenario.min_barrier`
and :meth:`~torch_mppi_cbf.scenarios.Scenario.clearance` on the batch at once).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

from .scenarios import ObstacleTable, Scenario, barrier_of

__all__ = ["SceneBatch"]


class SceneBatch:
    """``E`` scenes as one controller's world: shared model, time step and limits; per-scene starts, goals,
    tolerances, step limits, disturbances and obstacles.

    Quacks like a :class:`~torch_mppi_cbf.scenarios.Scenario` for
    :func:`~torch_mppi_cbf.runner.build_controller` (``dynamics()``, ``cost()``, ``barrier()``, ``u_min``,
    ``u_max``), with an environment dimension ``E`` first in the barrier's and the cost's parameters.

    Args:
        scenarios: the ``E`` scenes; they must share ``dt``, ``v_des``, ``arrive_radius``, the robot
            ``model`` and the actuator limits ``u_min`` / ``u_max`` (one controller, one cost, one plant
            model for the batch).

    Attributes:
        scenarios: the scenes (a tuple).
        start: ``(E, n)`` start states (float64).
        goal: ``(E, 2)`` goals (float64).
        goal_tolerance: ``(E,)`` (float64).
        max_steps: ``(E,)`` int64 step limits.
        disturbance: ``(E, m)`` standard deviations of the plants' disturbance (float64).
        dt, v_des, arrive_radius, model: shared by every scene.
        u_min, u_max: the scenes' shared actuator limits (as in :class:`~torch_mppi_cbf.scenarios.Scenario`:
            ``m`` numbers with ``-inf`` / ``inf`` for none, or ``None``).

    Raises:
        ValueError: no scene, a non-:class:`~torch_mppi_cbf.scenarios.Scenario`, or scenes that differ in a
            shared field.

    Example:
        >>> b = SceneBatch([Scenario.builtin("single"), Scenario.builtin("crossing")])
        >>> b.num_envs, b.barrier().batch_shape, b.time_varying
        (2, (2,), True)
        >>> p = torch.tensor([[2.2, 1.0], [4.0, 0.0]], dtype=torch.float64)  # one position per scene
        >>> [round(v, 6) for v in b.clearance(p, torch.tensor([0.0, 0.8], dtype=torch.float64)).tolist()]
        [0.5, -0.8]
    """

    SHARED = ("dt", "v_des", "arrive_radius", "model", "u_min", "u_max")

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
        self.u_min, self.u_max = first.u_min, first.u_max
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
        """:class:`~torch_mppi_cbf.costs.GoalCost` with per-environment goals ``(E, 2)`` (default dtype)."""
        from .costs import GoalCost

        return GoalCost(self.goal.to(torch.get_default_dtype()), v_des=self.v_des, arrive_radius=self.arrive_radius)

    def barrier(self):
        """Every scene's obstacles as one barrier with an environment dimension (default dtype): the rows of
        each kind stacked as in :meth:`~torch_mppi_cbf.scenarios.Scenario.barrier`, parameters ``(E, N, ...)``,
        a scene's rows padded with ``mask`` False to the largest count of each kind
        (:func:`~torch_mppi_cbf.scenarios.barrier_of`)."""
        return barrier_of([s.obstacle_records() for s in self.scenarios], batched=True)

    def controller(self, cls=None, **options):
        """A controller for the batch: ``cls(dynamics, cost, barrier, num_envs=E, **options)``, with the scenes'
        actuator limits as its ``u_min`` / ``u_max`` unless ``options`` set them.

        Args:
            cls: a :class:`~torch_mppi_cbf.controllers.base.SamplingController` subclass (default
                :class:`~torch_mppi_cbf.MPPICBF`).
            **options: its options (``num_samples``, ``alpha``, ...).
        """
        if cls is None:
            from .controllers.mppi_cbf import MPPICBF as cls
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

        Scene ``e``'s entries are :meth:`~torch_mppi_cbf.scenarios.Scenario.min_barrier` of ``scenarios[e]``
        (the same closed forms, :class:`~torch_mppi_cbf.scenarios.ObstacleTable`).

        Raises:
            ValueError: positions without the environment dimension ``E`` first or without 2 coordinates last.
        """
        return self._table(positions).barrier_values(positions, t)

    def clearance(self, positions: torch.Tensor, t=None) -> torch.Tensor:
        r"""Signed distance (m) to each scene's nearest obstacle, negative inside (as :meth:`min_barrier`; scene
        ``e``'s entries are :meth:`~torch_mppi_cbf.scenarios.Scenario.clearance` of ``scenarios[e]``)."""
        return self._table(positions).signed_distance(positions, t)

    def plant(self, seeds: Sequence[int | None] | None = None, dtype: torch.dtype = torch.float64,
              device: torch.device | str | None = None):
        """The executed system of the ``E`` scenes: :class:`~torch_mppi_cbf.plant.Plant` with one generator per
        environment, environment ``e``'s seeded with :func:`~torch_mppi_cbf.plant.plant_seed` of its episode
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
