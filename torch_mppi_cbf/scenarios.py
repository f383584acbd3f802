r"""Simulation scenarios of the paper's Sec. V: a unicycle, circular obstacles, a goal.

A :class:`Scenario` is plain data (a frozen, validated dataclass) with a JSON form::

    {"start": [x, y, theta], "goal": [x, y], "obstacles": [[x, y, r], ...],
     "v_des": 2.0, "dt": 0.05, "goal_tolerance": 0.1, "max_steps": 200, "disturbance": 0.0}

and factories for the model pieces the controllers need: :meth:`Scenario.dynamics` (the unicycle of
Sec. V-A, eq. ``dynamics``), :meth:`Scenario.barrier` (``h_j = ||p - o_j||^2 - r_j^2``, Sec. V-B) and
:meth:`Scenario.cost` (the running cost eq. ``sim_cost_function``).

Built-ins (:meth:`Scenario.builtin`):

* ``"single"``: Sec. V-B. Start ``(0, 0)`` with heading ``0``, one obstacle at ``(2.2, 2.0)`` of radius
  ``0.5``, target ``(4, 4)``, ``v_des = 2``, ``dt = 0.05``. The paper gives the start position but not
  the heading; ``0`` is our choice.
* ``"narrow"``: Sec. V-C, :func:`narrow` with ``gap = 0.2``. The paper gives *no* coordinates for the
  narrow passage ("the distance between each circle is much smaller comparing to the radius"); ours is
  three circles of radius ``0.5`` centred on the line ``x + y = 4`` (across the straight path from the
  start to the target), the middle one at ``(2, 2)``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import MISSING, asdict, dataclass, fields
from typing import Any

import torch

from .dynamics import MODELS, make_dynamics
from .plant import check_disturbance

__all__ = ["Scenario", "BUILTIN_SCENARIOS", "single", "narrow"]

BUILTIN_SCENARIOS = ("single", "narrow")


def _number(name: str, value: Any) -> float:
    """``value`` as a finite float, or a ValueError naming the field ``name``."""
    # bool is an int subclass: `true` in a JSON file is a typo, not 1.0.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"Scenario field {name!r}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"Scenario field {name!r}: expected a finite number, got {value!r}")
    return float(value)


def _vector(name: str, value: Any, length: int, what: str) -> tuple[float, ...]:
    """``value`` as a tuple of ``length`` finite floats, or a ValueError naming ``name``."""
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise ValueError(f"Scenario field {name!r}: expected a list of {length} numbers {what}, got {value!r}")
    if len(value) != length:
        raise ValueError(
            f"Scenario field {name!r}: expected {length} numbers {what}, got {len(value)}: {list(value)!r}"
        )
    return tuple(_number(f"{name}[{i}]", v) for i, v in enumerate(value))


@dataclass(frozen=True)
class Scenario:
    """A unicycle navigation problem among circular obstacles (paper Sec. V).

    Attributes:
        start: ``(3,)`` initial state ``(x, y, theta)``.
        goal: ``(2,)`` target position ``p_d``.
        obstacles: ``(N, 3)`` circles ``(x, y, r)``, ``r > 0``, ``N >= 1``.
        v_des: desired speed ``v_d`` of eq. ``sim_cost_function``.
        dt: time step ``Delta t`` of eq. ``discrete_update_law`` (s), ``> 0``.
        goal_tolerance: the episode is reached when ``||p - p_d|| <= goal_tolerance``, ``> 0``.
        max_steps: episode length limit (control steps), a positive integer.
        disturbance: standard deviation of the Gaussian disturbance added to each applied control
            channel at every step (the paper's ``G dW`` term, :mod:`torch_mppi_cbf.plant`): a number or one
            per channel, finite and ``>= 0``; stored as one float per channel. Default 0, the
            deterministic plant.
        model: the robot model, JSON key ``"dynamics"``: a name of :data:`~torch_mppi_cbf.dynamics.MODELS`
            (``"unicycle"``, the default and the paper's; ``"dynamic-unicycle"``, ``"double-integrator"``,
            ``"bicycle"``, ``"single-integrator"``) or an object ``{"type": name, **parameters}`` (e.g.
            ``{"type": "bicycle", "wheelbase": 0.4, "speed_state": true}``). The start's length is the
            model's state dimension. Stored as ``(name, ((parameter, value), ...))``.
        u_min, u_max: action limits, one number per control channel (JSON ``null`` for no limit in a
            channel, stored as ``-inf`` / ``inf``), or ``None``. The controllers and the plant respect them.

    Sequences are stored as tuples of floats, so a scenario is hashable and compares by value.

    Raises:
        ValueError: naming the field, for a wrong length, a non-numeric or non-finite entry, a
            non-positive radius, ``dt`` or ``goal_tolerance``, a negative ``v_des``, or a
            non-positive or non-integer ``max_steps``, or a goal inside an obstacle. A start inside an
            obstacle is allowed (the episode then counts as collided; the CLI warns).

    Example:
        >>> s = Scenario(start=(0, 0, 0), goal=(4, 4), obstacles=[(2.2, 2.0, 0.5)])
        >>> s.obstacles
        ((2.2, 2.0, 0.5),)
    """

    start: tuple[float, float, float]
    goal: tuple[float, float]
    obstacles: tuple[tuple[float, float, float], ...]
    v_des: float = 2.0
    dt: float = 0.05
    goal_tolerance: float = 0.1
    max_steps: int = 200
    disturbance: float | tuple[float, ...] = 0.0
    model: Any = "unicycle"
    u_min: tuple[float, ...] | None = None
    u_max: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: normalise through the base class
        set_(self, "model", _model_spec(self.model))
        dt = _number("dt", self.dt)
        if dt <= 0:
            raise ValueError(f"Scenario field 'dt': expected a number > 0, got {dt!r}")
        set_(self, "dt", dt)
        dyn = self.dynamics()
        n, m = dyn.state_dim, dyn.control_dim
        set_(self, "start", _vector("start", self.start, n, STATE_NAMES.get(self.model[0], f"(a {n}-state)")))
        set_(self, "goal", _vector("goal", self.goal, 2, "[x, y]"))
        obstacles = self.obstacles
        if isinstance(obstacles, torch.Tensor):
            obstacles = obstacles.tolist()
        if isinstance(obstacles, (str, bytes)) or not hasattr(obstacles, "__len__"):
            raise ValueError(f"Scenario field 'obstacles': expected a list of [x, y, r] rows, got {obstacles!r}")
        if len(obstacles) == 0:
            raise ValueError("Scenario field 'obstacles': expected at least one [x, y, r] row, got none")
        rows = tuple(_vector(f"obstacles[{i}]", o, 3, "[x, y, r]") for i, o in enumerate(obstacles))
        for i, (_, _, r) in enumerate(rows):
            if r <= 0:
                raise ValueError(f"Scenario field 'obstacles[{i}]': expected a radius r > 0, got {r!r}")
        set_(self, "obstacles", rows)
        set_(self, "v_des", _number("v_des", self.v_des))
        if self.v_des < 0:
            raise ValueError(f"Scenario field 'v_des': expected a speed >= 0, got {self.v_des!r}")
        for name in ("dt", "goal_tolerance"):
            value = _number(name, getattr(self, name))
            if value <= 0:
                raise ValueError(f"Scenario field {name!r}: expected a number > 0, got {value!r}")
            set_(self, name, value)
        steps = self.max_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"Scenario field 'max_steps': expected a positive integer, got {steps!r}")
        set_(self, "disturbance", check_disturbance(self.disturbance, m, name="Scenario field 'disturbance'"))
        for name, fill in (("u_min", -math.inf), ("u_max", math.inf)):
            value = getattr(self, name)
            if value is not None:
                if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != m:
                    raise ValueError(f"Scenario field {name!r}: expected {m} numbers or null (one per control channel), got {value!r}")
                value = tuple(fill if v is None or v == fill else _number(f"{name}[{i}]", v) for i, v in enumerate(value))
            set_(self, name, value)
        if self.u_min is not None and self.u_max is not None and any(a > b for a, b in zip(self.u_min, self.u_max)):
            raise ValueError(f"Scenario field 'u_min': expected u_min <= u_max per channel, got {self.u_min} and {self.u_max}")
        # A goal inside an obstacle cannot be reached safely: an episode would only run out its steps.
        # (A start inside one is allowed: the controllers must keep running and report it.)
        gx, gy = self.goal
        for i, (ox, oy, r) in enumerate(rows):
            h = (gx - ox) ** 2 + (gy - oy) ** 2 - r**2
            if h < 0:
                raise ValueError(f"Scenario field 'goal': inside obstacles[{i}] (h = {h:.4g} < 0), unreachable without collision")

    # ------------------------------------------------------------------ construction / serialisation
    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Scenario:
        """Build from a dict with the JSON keys; unknown or missing keys are errors.

        Raises:
            ValueError: naming the unknown or missing field, or the invalid one (see the class).
        """
        if not isinstance(data, dict):
            raise ValueError(f"Scenario: expected a JSON object with fields {cls.field_names()}, got {data!r}")
        known = cls.field_names()
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"Scenario field {unknown[0]!r}: unknown field; valid fields are {known}")
        required = [f.name for f in fields(cls) if f.default is MISSING]
        missing = [k for k in required if k not in data]
        if missing:
            raise ValueError(f"Scenario field {missing[0]!r}: missing (required fields: {required})")
        data = dict(data)
        if "dynamics" in data:
            data["model"] = data.pop("dynamics")
        return cls(**data)

    @classmethod
    def from_json(cls, path: str | os.PathLike[str]) -> Scenario:
        """Read a scenario file.

        Raises:
            ValueError: if the file cannot be read, is not valid JSON, or is not a valid scenario
                (the message names the field).
        """
        try:
            with open(path, encoding="utf-8") as fh:
                text = fh.read()
        except OSError as exc:
            raise ValueError(f"scenario file {str(path)!r}: cannot be read ({exc.strerror})") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(
                f"scenario file {str(path)!r}: invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}"
            ) from None
        try:
            return cls.from_dict(data)
        except ValueError as exc:
            raise ValueError(f"scenario file {str(path)!r}: {exc}") from None

    @classmethod
    def builtin(cls, name: str, **kwargs: Any) -> Scenario:
        """A built-in scenario by name (``"single"`` or ``"narrow"``); ``kwargs`` go to its factory.

        Raises:
            ValueError: for an unknown name.
        """
        factories = {"single": single, "narrow": narrow}
        if name not in factories:
            raise ValueError(f"scenario: must be one of {set(BUILTIN_SCENARIOS)} or a .json path, got {name!r}")
        return factories[name](**kwargs)

    @staticmethod
    def field_names() -> list[str]:
        """The JSON keys, in order (the field ``model`` is the key ``"dynamics"``)."""
        return ["dynamics" if f.name == "model" else f.name for f in fields(Scenario)]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (lists, not tuples); :meth:`from_dict` inverts it exactly."""
        d = asdict(self)
        d["start"] = list(self.start)
        d["goal"] = list(self.goal)
        d["obstacles"] = [list(o) for o in self.obstacles]
        d["disturbance"] = list(self.disturbance)
        name, params = self.model
        del d["model"]
        d["dynamics"] = name if not params else {"type": name, **dict(params)}
        for key in ("u_min", "u_max"):
            v = getattr(self, key)
            d[key] = None if v is None else [x if math.isfinite(x) else None for x in v]
        return d

    def to_json(self, path: str | os.PathLike[str]) -> None:
        """Write the scenario file read by :meth:`from_json`."""
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(self.to_dict(), fh, indent=2)
            fh.write("\n")

    # ------------------------------------------------------------------ tensors and model pieces
    def start_tensor(
        self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """``(3,)`` initial state."""
        return torch.tensor(self.start, dtype=dtype, device=device)

    def goal_tensor(
        self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """``(2,)`` target position."""
        return torch.tensor(self.goal, dtype=dtype, device=device)

    def obstacle_tensor(
        self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """``(N, 3)`` rows ``(x, y, r)``."""
        return torch.tensor(self.obstacles, dtype=dtype, device=device)

    def min_barrier(self, positions: torch.Tensor) -> torch.Tensor:
        r"""``min_j h_j(p) = min_j ||p - o_j||^2 - r_j^2`` (Sec. V-B) for positions ``(..., 2)`` -> ``(...)``.

        Computed here in closed form (not through :class:`~torch_mppi_cbf.barriers.CircleObstacles`)
        so that the episode bookkeeping is independent of the controllers' model.
        """
        obs = self.obstacle_tensor(positions.dtype, positions.device)
        d2 = (positions[..., None, :] - obs[:, :2]).square().sum(-1)
        return (d2 - obs[:, 2].square()).amin(-1)

    def dynamics(self):
        """The robot model (:attr:`model`) with this scenario's ``dt``; by default the unicycle of Sec. V-A."""
        name, params = self.model
        return make_dynamics(name, self.dt, **dict(params))

    def with_dynamics(self, model, *, u_min=None, u_max=None) -> Scenario:
        """The same scene for another robot model: the start keeps its position (and its heading where both
        models have one); other state entries (speeds) start at 0. ``u_min``/``u_max`` as the fields.

        Example:
            >>> Scenario.builtin("single").with_dynamics("double-integrator").start
            (0.0, 0.0, 0.0, 0.0)
        """
        spec = _model_spec(model)
        target = make_dynamics(spec[0], self.dt, **dict(spec[1]))
        start = [0.0] * target.state_dim
        start[:2] = self.start[:2]
        if self.model[0] in HEADED and spec[0] in HEADED:
            start[2] = self.start[2]
        d = self.to_dict()
        d.update(start=start, dynamics=model, u_min=u_min, u_max=u_max)
        if len(self.disturbance) != target.control_dim:
            d["disturbance"] = self.disturbance[0]
        return Scenario.from_dict(d)

    def barrier(self):
        """``CircleObstacles`` with ``h_j = ||p - o_j||^2 - r_j^2`` (Sec. V-B), in the default dtype."""
        from .barriers import CircleObstacles

        obs = self.obstacle_tensor(torch.get_default_dtype())
        return CircleObstacles(obs[:, :2], obs[:, 2])

    def plant(self, seed: int | None = None):
        """The executed system: :class:`~torch_mppi_cbf.plant.Plant` of the unicycle (float64) with this
        scenario's ``disturbance``, its generator seeded by ``seed``."""
        from .plant import Plant

        return Plant(self.dynamics().double(), self.disturbance, seed=seed, u_min=self.u_min, u_max=self.u_max)

    def cost(self):
        """``GoalCost``: eq. ``sim_cost_function``, ``q = 10 ||p_d - p||^2 + (v_d - v)^2``."""
        from .costs import GoalCost

        return GoalCost(self.goal_tensor(torch.get_default_dtype()), v_des=self.v_des)


STATE_NAMES = {
    "unicycle": "[x, y, theta]",
    "single-integrator": "[x, y]",
    "double-integrator": "[x, y, vx, vy]",
    "dynamic-unicycle": "[x, y, theta, v]",
}
HEADED = ("unicycle", "dynamic-unicycle", "bicycle")
"""Models whose third state entry is the heading."""


def _model_spec(value) -> tuple[str, tuple[tuple[str, Any], ...]]:
    """``"name"``, ``{"type": name, **params}`` or an already normalised ``(name, params)``, validated."""
    if isinstance(value, tuple) and len(value) == 2 and isinstance(value[0], str):
        name, params = value[0], dict(value[1])
    elif isinstance(value, str):
        name, params = value, {}
    elif isinstance(value, dict):
        if "type" not in value:
            raise ValueError(f"Scenario field 'dynamics': expected a name or an object with a 'type', got {value!r}")
        params = dict(value)
        name = params.pop("type")
    else:
        raise ValueError(f"Scenario field 'dynamics': expected one of {sorted(MODELS)} or an object {{'type': ...}}, got {value!r}")
    try:
        make_dynamics(name, 0.05, **params)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"Scenario field 'dynamics': {exc}") from None
    return name, tuple(sorted(params.items()))


def single() -> Scenario:
    """Sec. V-B: start ``(0, 0, 0)``, obstacle ``(2.2, 2.0)`` of radius ``0.5``, target ``(4, 4)``.

    The heading ``0`` of the start state is our choice; the paper does not state it.
    """
    return Scenario(start=(0.0, 0.0, 0.0), goal=(4.0, 4.0), obstacles=((2.2, 2.0, 0.5),), v_des=2.0, dt=0.05)


def narrow(gap: float = 0.2, radius: float = 0.5) -> Scenario:
    r"""Sec. V-C narrow passage: three circles across the straight path, surface gap ``gap`` apart.

    The paper gives no coordinates for this scenario. Ours: circles of radius ``radius`` centred on
    the line ``x + y = 4`` (perpendicular to the start-target segment), the middle one at ``(2, 2)``,
    the others at ``(2, 2) +- (2 radius + gap) (1, -1) / sqrt(2)``, so neighbouring surfaces are
    exactly ``gap`` apart. Start ``(0, 0, 0)``, target ``(4, 4)``, ``v_des = 2``, ``dt = 0.05`` as in
    Sec. V-B. ``gap`` in ``{0.1, 0.2, 0.4}`` is the planned gap sweep.

    Raises:
        ValueError: if ``gap`` is not a finite number ``> 0`` or ``radius`` not ``> 0``.
    """
    gap = _number("gap", gap)
    radius = _number("radius", radius)
    if gap <= 0:
        raise ValueError(f"gap: expected a surface gap > 0 between the narrow-passage circles, got {gap!r}")
    if radius <= 0:
        raise ValueError(f"radius: expected a radius > 0, got {radius!r}")
    step = (2.0 * radius + gap) / math.sqrt(2.0)  # centre spacing along the unit direction (1, -1)/sqrt(2)
    obstacles = tuple((2.0 + k * step, 2.0 - k * step, radius) for k in (-1, 0, 1))
    return Scenario(start=(0.0, 0.0, 0.0), goal=(4.0, 4.0), obstacles=obstacles, v_des=2.0, dt=0.05)
