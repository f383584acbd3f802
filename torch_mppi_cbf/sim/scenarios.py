r"""Simulation scenarios of the paper's Sec. V: a unicycle, obstacles (circles, walls, boxes, ellipses), a goal.

A :class:`Scenario` is plain data (a frozen, validated dataclass) with a JSON form::

    {"start": [x, y, theta], "goal": [x, y], "obstacles": [[x, y, r], ...],
     "v_des": 2.0, "dt": 0.05, "goal_tolerance": 0.1, "max_steps": 200, "disturbance": 0.0,
     "dynamics": "unicycle", "u_min": null, "u_max": null, "arrive_radius": 0.0,
     "cost_scale": 1.0, "controller": {"condition": "continuous", "alpha": 5.0}}

(every field but ``start``, ``goal`` and ``obstacles`` optional; the complete schema, generated from these
definitions, is ``scenario.schema.json`` next to this module, :func:`~torch_mppi_cbf.sim.schema.scenario_schema`,
and ``docs/scenarios.md``)

and factories for the model pieces the controllers need: :meth:`Scenario.dynamics` (the unicycle of
Sec. V-A, eq. ``dynamics``), :meth:`Scenario.barrier` (``h_j = ||p - o_j||^2 - r_j^2`` for circles, Sec.
V-B, and the shapes of :mod:`torch_mppi_cbf.cbf.shapes`) and :meth:`Scenario.cost` (the running cost eq.
``sim_cost_function``).

**Obstacles.** Each entry of ``"obstacles"`` is either the original ``[x, y, r]`` (a static circle) or an
object with a ``"type"`` (angles in radians, counter-clockwise; ``velocity`` optional, constant, m/s;
the obstacle's centre at time ``t`` is ``center + velocity t``)::

    {"type": "circle", "center": [x, y], "radius": r, "velocity": [vx, vy]}
    {"type": "wall", "point": [x, y], "normal": [nx, ny]}          # safe side: where the normal points
    {"type": "box", "center": [x, y], "size": [w, h], "angle": a, "velocity": [vx, vy]}
    {"type": "ellipse", "center": [x, y], "axes": [a, b], "angle": a, "velocity": [vx, vy]}

``size`` is the box's full width and height along its own axes, ``axes`` the ellipse's semi-axes. A
static circle is stored as the tuple ``(x, y, r)`` whichever form it came in (``to_dict`` writes
``[x, y, r]``); the other obstacles as records :class:`Circle` (moving), :class:`Wall`, :class:`Box`,
:class:`Ellipse`. The episode bookkeeping evaluates them in closed form at each state's time
(:meth:`Scenario.min_barrier`, :meth:`Scenario.clearance`), independently of the controllers' barrier
modules.

Built-ins (:meth:`Scenario.builtin`):

* ``"single"``: Sec. V-B. Start ``(0, 0)`` with heading ``0``, one obstacle at ``(2.2, 2.0)`` of radius
  ``0.5``, target ``(4, 4)``, ``v_des = 2``, ``dt = 0.05``. The paper gives the start position but not
  the heading; ``0`` is our choice.
* ``"narrow"``: Sec. V-C, :func:`narrow` with ``gap = 0.2``. The paper gives *no* coordinates for the
  narrow passage ("the distance between each circle is much smaller comparing to the radius"); ours is
  three circles of radius ``0.5`` centred on the line ``x + y = 4`` (across the straight path from the
  start to the target), the middle one at ``(2, 2)``.
* ``"crossing"``: :func:`crossing`, a circle crossing the straight path at speed, timed to hit a robot
  that ignores it.
* ``"corridor"``: :func:`corridor`, two walls and a cross wall (two boxes) with an off-centre doorway.
* ``"boxes"``: :func:`boxes`, a walled room cluttered with boxes (some rotated) and an ellipse.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import MISSING, asdict, dataclass, fields
from typing import Any, Callable, ClassVar, Sequence

import torch

from ..dynamics import MODELS, make_dynamics
from .plant import check_disturbance
from ..cbf.shapes import box_signed_distance, ellipse_signed_distance

__all__ = [
    "Scenario",
    "BUILTIN_SCENARIOS",
    "OBSTACLE_TYPES",
    "GOAL_DISTANCES",
    "Circle",
    "Wall",
    "Box",
    "Ellipse",
    "single",
    "narrow",
    "crossing",
    "corridor",
    "boxes",
    "CONTROLLER_FIELDS",
]

BUILTIN_SCENARIOS = ("single", "narrow", "crossing", "corridor", "boxes")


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


# ---------------------------------------------------------------------------------------------- obstacles
def _point(name: str, value: Any) -> tuple[float, float]:
    return _vector(name, value, 2, "[x, y]")


def _radius(name: str, value: Any) -> float:
    r = _number(name, value)
    if r <= 0:
        raise ValueError(f"Scenario field {name!r}: expected a radius > 0, got {r!r}")
    return r


def _extents(name: str, value: Any) -> tuple[float, float]:
    v = _vector(name, value, 2, "[w, h] or [a, b]")
    if min(v) <= 0:
        raise ValueError(f"Scenario field {name!r}: expected two numbers > 0, got {list(v)!r}")
    return v


def _normal(name: str, value: Any) -> tuple[float, float]:
    v = _vector(name, value, 2, "[nx, ny]")
    if v == (0.0, 0.0):
        raise ValueError(f"Scenario field {name!r}: expected a non-zero normal, got {list(v)!r}")
    return v


def _velocity(name: str, value: Any) -> tuple[float, float] | None:
    return None if value is None else _vector(name, value, 2, "[vx, vy]")


def _rotate(d: torch.Tensor, c, s) -> torch.Tensor:
    """``R(angle)^T d`` with ``c = cos(angle)``, ``s = sin(angle)``: an offset in a shape's own frame."""
    return torch.stack((c * d[..., 0] + s * d[..., 1], c * d[..., 1] - s * d[..., 0]), -1)


class Obstacle:
    """Base of the obstacle records (:class:`Circle`, :class:`Wall`, :class:`Box`, :class:`Ellipse`).

    Frozen dataclasses of floats, validated on construction (the message names ``<type>.<field>``, or
    ``obstacles[i].<field>`` when read as a scenario entry), with the JSON form :meth:`to_dict` and the
    closed-form geometry the episode bookkeeping uses: :meth:`barrier_value` (the barrier of
    :meth:`Scenario.barrier`, evaluated here without the controllers' modules) and :meth:`signed_distance`
    (the exact Euclidean signed distance, m, negative inside). Positions are ``(..., 2)`` tensors, times
    ``t`` tensors broadcastable to ``positions.shape[:-1]``.

    Each kind's closed forms are written once, as functions of the offset ``d = p - a(t)`` from its
    anchor ``a(t) = anchor + velocity t`` and of its constants (:meth:`terms`), so that a batch of scenes
    (:class:`ObstacleTable`) evaluates the very same expressions on padded tensors of those constants.
    """

    type: ClassVar[str]
    anchor_field: ClassVar[str] = "center"
    _CHECKS: ClassVar[dict[str, Callable[[str, Any], Any]]]
    velocity: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        for name, check in self._CHECKS.items():
            object.__setattr__(self, name, check(f"{self.type}.{name}", getattr(self, name)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``{"type": ..., field: value}`` (lists for pairs; no ``velocity`` when static)."""
        out: dict[str, Any] = {"type": self.type}
        for name in self._CHECKS:
            value = getattr(self, name)
            if value is not None:
                out[name] = list(value) if isinstance(value, tuple) else value
        return out

    @property
    def reach(self) -> float:
        """The radius of a disc around :attr:`anchor` that holds the obstacle (0 for a wall, which is unbounded)."""
        return 0.0

    @property
    def anchor(self) -> tuple[float, float]:
        """The point ``a`` (at ``t = 0``) the closed forms measure the offset from (a centre, a wall's point)."""
        return getattr(self, self.anchor_field)

    def _offset(self, positions: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``p - (anchor + velocity t)``: ``(..., 2)``."""
        a = positions.new_tensor(self.anchor)
        if self.velocity is not None:
            a = a + positions.new_tensor(self.velocity) * t.unsqueeze(-1)
        return positions - a

    def terms(self, like: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The constants of this kind's closed forms, in the dtype and on the device of ``like``."""
        raise NotImplementedError

    @staticmethod
    def value_of(d: torch.Tensor, *terms: torch.Tensor) -> torch.Tensor:
        """``h`` from the offset ``d (..., 2)`` and the :meth:`terms` (broadcastable): ``(...)``."""
        raise NotImplementedError

    @staticmethod
    def distance_of(d: torch.Tensor, *terms: torch.Tensor) -> torch.Tensor:
        """The signed distance from the offset ``d (..., 2)`` and the :meth:`terms`: ``(...)``."""
        raise NotImplementedError

    def barrier_value(self, positions: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``h(p, t)`` of this obstacle's barrier row: ``(...)``."""
        return self.value_of(self._offset(positions, t), *self.terms(positions))

    def signed_distance(self, positions: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Exact signed Euclidean distance to the obstacle (m), negative inside: ``(...)``."""
        return self.distance_of(self._offset(positions, t), *self.terms(positions))


@dataclass(frozen=True)
class Circle(Obstacle):
    """A disc of ``radius`` around ``center + velocity t``; ``h = ||p - c(t)||^2 - r^2`` (Sec. V-B).

    Example:
        >>> Circle(center=(0, 0), radius=0.5, velocity=(1, 0)).to_dict()
        {'type': 'circle', 'center': [0.0, 0.0], 'radius': 0.5, 'velocity': [1.0, 0.0]}
    """

    type: ClassVar[str] = "circle"
    _CHECKS: ClassVar[dict] = {"center": _point, "radius": _radius, "velocity": _velocity}
    center: tuple[float, float]
    radius: float
    velocity: tuple[float, float] | None = None

    @property
    def reach(self) -> float:
        return self.radius

    def terms(self, like):
        return like.new_tensor(self.radius**2), like.new_tensor(self.radius)

    @staticmethod
    def value_of(d, r2, r):
        return (d * d).sum(-1) - r2

    @staticmethod
    def distance_of(d, r2, r):
        return torch.linalg.vector_norm(d, dim=-1) - r


@dataclass(frozen=True)
class Wall(Obstacle):
    """The half-plane wall through ``point``; the safe side is where ``normal`` points. ``h = n^T (p - q)``
    with the unit normal (the signed distance to the wall's line).

    Example:
        >>> Wall(point=(0, 1), normal=(0, -2)).signed_distance(torch.tensor([0.0, 0.25]), torch.tensor(0.0))
        tensor(0.7500)
    """

    type: ClassVar[str] = "wall"
    anchor_field: ClassVar[str] = "point"
    _CHECKS: ClassVar[dict] = {"point": _point, "normal": _normal}
    point: tuple[float, float]
    normal: tuple[float, float]

    def terms(self, like):
        n = like.new_tensor(self.normal)
        return n, torch.linalg.vector_norm(n)

    @staticmethod
    def value_of(d, n, norm):
        return (d * n).sum(-1) / norm

    distance_of = value_of


@dataclass(frozen=True)
class Box(Obstacle):
    """A ``size = (w, h)`` rectangle centred at ``center + velocity t``, its width axis at ``angle`` (radians,
    counter-clockwise). ``h`` is the exact signed distance (:class:`~torch_mppi_cbf.cbf.shapes.BoxObstacles`)."""

    type: ClassVar[str] = "box"
    _CHECKS: ClassVar[dict] = {"center": _point, "size": _extents, "angle": _number, "velocity": _velocity}
    center: tuple[float, float]
    size: tuple[float, float]
    angle: float = 0.0
    velocity: tuple[float, float] | None = None

    @property
    def reach(self) -> float:
        return 0.5 * math.hypot(*self.size)

    def terms(self, like):
        return like.new_tensor(math.cos(self.angle)), like.new_tensor(math.sin(self.angle)), 0.5 * like.new_tensor(self.size)

    @staticmethod
    def value_of(d, c, s, half):
        return box_signed_distance(_rotate(d, c, s), half)

    distance_of = value_of


@dataclass(frozen=True)
class Ellipse(Obstacle):
    """An ellipse of semi-axes ``axes = (a, b)`` centred at ``center + velocity t``, its ``a`` axis at
    ``angle``. ``h = a b (l_x^2 / a^2 + l_y^2 / b^2 - 1)`` (:class:`~torch_mppi_cbf.cbf.shapes.EllipseObstacles`);
    the signed distance is the exact one (:func:`~torch_mppi_cbf.cbf.shapes.ellipse_signed_distance`)."""

    type: ClassVar[str] = "ellipse"
    _CHECKS: ClassVar[dict] = {"center": _point, "axes": _extents, "angle": _number, "velocity": _velocity}
    center: tuple[float, float]
    axes: tuple[float, float]
    angle: float = 0.0
    velocity: tuple[float, float] | None = None

    @property
    def reach(self) -> float:
        return max(self.axes)

    def terms(self, like):
        a, b = self.axes
        return (like.new_tensor(math.cos(self.angle)), like.new_tensor(math.sin(self.angle)), like.new_tensor(b / a),
                like.new_tensor(a / b), like.new_tensor(a * b), like.new_tensor(self.axes))

    @staticmethod
    def value_of(d, c, s, ba, ab, prod, axes):
        loc = _rotate(d, c, s)
        return ba * loc[..., 0].square() + ab * loc[..., 1].square() - prod

    @staticmethod
    def distance_of(d, c, s, ba, ab, prod, axes):
        return ellipse_signed_distance(_rotate(d, c, s), axes)


_TYPES: dict[str, type[Obstacle]] = {cls.type: cls for cls in (Circle, Wall, Box, Ellipse)}
OBSTACLE_TYPES = tuple(_TYPES)
"""The ``"type"`` values of the obstacle objects."""


def _obstacle(value: Any, name: str) -> tuple[float, float, float] | Obstacle:
    """One ``obstacles`` entry, validated (errors name ``name`` and the field); a static circle as ``(x, y, r)``."""
    if isinstance(value, Obstacle):
        value = value.to_dict()
    if isinstance(value, dict):
        if "type" not in value:
            raise ValueError(f"Scenario field '{name}.type': missing (one of {list(OBSTACLE_TYPES)})")
        kind = value["type"]
        if kind not in _TYPES:
            raise ValueError(f"Scenario field '{name}.type': must be one of {list(OBSTACLE_TYPES)}, got {kind!r}")
        cls = _TYPES[kind]
        known = list(cls._CHECKS)
        unknown = sorted(set(value) - {"type", *known})
        if unknown:
            raise ValueError(f"Scenario field '{name}.{unknown[0]}': unknown field; valid fields are {['type', *known]}")
        missing = [f.name for f in fields(cls) if f.default is MISSING and f.name not in value]
        if missing:
            raise ValueError(f"Scenario field '{name}.{missing[0]}': missing (a {kind} needs {['type', *known]})")
        record = cls(**{k: cls._CHECKS[k](f"{name}.{k}", v) for k, v in value.items() if k != "type"})
        if isinstance(record, Circle) and record.velocity is None:
            return (*record.center, record.radius)
        return record
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise ValueError(
            f"Scenario field {name!r}: expected [x, y, r] or an object with a 'type' (one of "
            f"{list(OBSTACLE_TYPES)}), got {value!r}"
        )
    x, y, r = _vector(name, value, 3, "[x, y, r]")
    if r <= 0:
        raise ValueError(f"Scenario field {name!r}: expected a radius r > 0, got {r!r}")
    return (x, y, r)


def _record(entry: tuple[float, float, float] | Obstacle) -> Obstacle:
    return Circle(center=entry[:2], radius=entry[2]) if isinstance(entry, tuple) else entry


GROUPS: tuple[tuple[type[Obstacle], bool], ...] = (
    (Circle, False), (Circle, True), (Wall, False), (Box, False), (Box, True), (Ellipse, False), (Ellipse, True))
"""The kinds in the order their rows are stacked in a scene's barrier: static circles, moving circles,
walls, static boxes, moving boxes, static ellipses, moving ellipses (each group in the scene's order)."""


def _group(records: Sequence[Obstacle], cls: type[Obstacle], moving: bool) -> list[Obstacle]:
    return [o for o in records if type(o) is cls and (o.velocity is not None) == moving]


_PAD = {"center": (0.0, 0.0), "point": (0.0, 0.0), "velocity": (0.0, 0.0), "radius": 1.0, "normal": (0.0, 1.0),
        "size": (1.0, 1.0), "axes": (1.0, 1.0), "angle": 0.0}
"""Field values of a padding row (finite and valid; the barrier modules mask the row anyway)."""


def barrier_of(scenes: Sequence[Sequence[Obstacle]], *, batched: bool):
    """The barrier of one scene (``batched=False``: ``scenes`` holds one scene's records) or of ``E`` scenes
    (``batched=True``: parameters ``(E, N, ...)``, each scene's rows padded with ``mask`` False to the
    largest count of its group), in the default dtype.

    Rows of every kind stacked (:func:`~torch_mppi_cbf.cbf.shapes.union`) in the order of :data:`GROUPS`:
    ``CircleObstacles`` with ``h_j = ||p - o_j||^2 - r_j^2`` (Sec. V-B), walls, boxes and ellipses of
    :mod:`torch_mppi_cbf.cbf.shapes`, moving ones with their velocities. Row ``j`` of a group is the same
    obstacle in every environment's batch row and in that scene's own barrier.
    """
    from ..cbf.barriers import CircleObstacles
    from ..cbf.shapes import BoxObstacles, EllipseObstacles, Walls, union

    dtype = torch.get_default_dtype()
    parts = []
    for cls, moving in GROUPS:
        rows = [_group(records, cls, moving) for records in scenes]
        N = max(len(r) for r in rows)
        if N == 0:
            continue

        def tensor(name: str) -> torch.Tensor:
            table = [[getattr(r[j], name) if j < len(r) else _PAD[name] for j in range(N)] for r in rows]
            return torch.tensor(table if batched else table[0], dtype=dtype)

        extra: dict[str, Any] = {"velocities": tensor("velocity") if moving else None}
        if batched:
            extra["mask"] = torch.tensor([[j < len(r) for j in range(N)] for r in rows])
        if cls is Circle:
            parts.append(CircleObstacles(tensor("center"), tensor("radius"), **extra))
        elif cls is Wall:
            parts.append(Walls(tensor("point"), tensor("normal"), mask=extra.get("mask")))
        else:
            shape, extent = (BoxObstacles, "size") if cls is Box else (EllipseObstacles, "axes")
            parts.append(shape(tensor("center"), tensor(extent), tensor("angle"), **extra))
    return union(parts)


def _with_body(obstacles, scenario: "Scenario"):
    """``obstacles`` seen by the scenario's body (:class:`~torch_mppi_cbf.cbf.footprint.BodyBarrier`, the
    footprint in the default dtype), or as they are without a footprint."""
    if scenario.footprint is None:
        return obstacles
    from ..cbf.footprint import BodyBarrier

    return BodyBarrier.for_model(obstacles, scenario.footprint_model(torch.get_default_dtype()), scenario.dynamics())


class ObstacleTable:
    """The obstacles of ``E`` scenes as padded tensors, evaluated with the records' own closed forms.

    Per kind of :data:`GROUPS`: anchors ``(E, N, 2)``, velocities (moving groups), the kind's constants
    (:meth:`Obstacle.terms`) and a mask of the real rows. :meth:`barrier_values` and :meth:`signed_distance`
    give, per environment, the least value over its own obstacles: the same expressions as
    :meth:`Scenario.min_barrier` and :meth:`Scenario.clearance` of each scene, on the batch at once.

    Args:
        scenes: ``E`` tuples of obstacle records (:meth:`Scenario.obstacle_records`).
        dtype, device: of the tables.
    """

    def __init__(self, scenes: Sequence[Sequence[Obstacle]], dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None) -> None:
        like = torch.zeros((), dtype=dtype, device=device)
        self.num_envs = len(scenes)
        self.groups = []
        for cls, moving in GROUPS:
            rows = [_group(records, cls, moving) for records in scenes]
            N = max(len(r) for r in rows)
            if N == 0:
                continue
            first = next(r[0] for r in rows if r)  # pads every row: valid constants, masked below
            padded = [r + [first] * (N - len(r)) for r in rows]
            anchors = like.new_tensor([[o.anchor for o in r] for r in padded])
            velocities = like.new_tensor([[o.velocity for o in r] for r in padded]) if moving else None
            per = [[o.terms(like) for o in r] for r in padded]  # E x N x (terms of the kind)
            terms = tuple(torch.stack([torch.stack([per_o[i] for per_o in per_e]) for per_e in per])
                          for i in range(len(per[0][0])))
            mask = torch.tensor([[j < len(r) for j in range(N)] for r in rows], device=device)
            self.groups.append((cls, anchors, velocities, terms, mask))

    @staticmethod
    def _aligned(param: torch.Tensor, positions: torch.Tensor, event: int) -> torch.Tensor:
        """``param (E, N, *event)`` viewed as ``(E, 1, ..., 1, N, *event)`` against ``positions (E, ..., 2)``."""
        extra = positions.dim() - 2
        shape = param.shape
        return param.reshape(shape[0], *([1] * extra), *shape[1:])

    def _least(self, method: str, positions: torch.Tensor, t) -> torch.Tensor:
        if positions.dim() < 2 or positions.shape[0] != self.num_envs or positions.shape[-1] != 2:
            raise ValueError(f"positions: expected shape ({self.num_envs}, ..., 2), got {tuple(positions.shape)}")
        t = positions.new_zeros(()) if t is None else torch.as_tensor(t, dtype=positions.dtype, device=positions.device)
        out = None
        for cls, anchors, velocities, terms, mask in self.groups:
            a = self._aligned(anchors, positions, 2)
            if velocities is not None:
                a = a + self._aligned(velocities, positions, 2) * t[..., None, None]
            d = positions[..., None, :] - a
            values = getattr(cls, method)(d, *(self._aligned(z, positions, z.dim() - 2) for z in terms))
            least = torch.where(self._aligned(mask, positions, 0), values, torch.inf).amin(-1)
            out = least if out is None else torch.minimum(out, least)
        return out

    def barrier_values(self, positions: torch.Tensor, t=None) -> torch.Tensor:
        """``(E, ...)`` ``min_j h_j(p, t)`` of each environment's obstacles, positions ``(E, ..., 2)``, ``t``
        broadcastable to ``positions.shape[:-1]`` (``None``: 0)."""
        return self._least("value_of", positions, t)

    def signed_distance(self, positions: torch.Tensor, t=None) -> torch.Tensor:
        """``(E, ...)`` the least signed distance (m) to each environment's obstacles (as :meth:`barrier_values`)."""
        return self._least("distance_of", positions, t)


CONTROLLER_FIELDS_NOT_HERE = {
    "num_samples": "the flag --samples", "horizon": "the flag --horizon", "seed": "the flag --seeds",
    "generator": "not a JSON value", "num_envs": "one scene is one environment",
    "u_min": "the scenario field 'u_min'", "u_max": "the scenario field 'u_max'",
}
"""The controller options a scenario's ``controller`` object does not hold, and where they are set instead."""


def controller_fields() -> tuple[str, ...]:
    """The keys of a scenario's ``controller`` object: the options of
    :data:`~torch_mppi_cbf.controllers.options.OPTIONS` with a JSON value, but those of
    :data:`CONTROLLER_FIELDS_NOT_HERE`."""
    from ..controllers.options import OPTIONS

    return tuple(n for n in OPTIONS if n not in CONTROLLER_FIELDS_NOT_HERE)


def _frozen(value: Any) -> Any:
    """Nested lists (and tensors) as nested tuples: hashable, compared by value."""
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    return tuple(_frozen(v) for v in value) if isinstance(value, (list, tuple)) else value


def _thawed(value: Any) -> Any:
    return [_thawed(v) for v in value] if isinstance(value, tuple) else value


def _json_numbers(name: str, value: Any, depth: int) -> Any:
    """A number (``depth`` 0), a list of numbers (1) or a list of lists (2), finite; or a ValueError naming ``name``."""
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if isinstance(value, (list, tuple)) and depth > 0:
        return tuple(_json_numbers(f"{name}[{i}]", v, depth - 1) for i, v in enumerate(value))
    return _number(name, value)


def _controller_options(value: Any, m: int) -> tuple[tuple[str, Any], ...]:
    """The ``controller`` field, validated against the options' declarations (errors name
    ``controller.<option>``), as sorted ``(name, value)`` pairs with nested tuples for lists."""
    from ..controllers import options as opts

    if value is None:
        return ()
    if isinstance(value, tuple) and all(isinstance(p, tuple) and len(p) == 2 for p in value):
        value = dict(value)
    if not isinstance(value, dict):
        raise ValueError(f"Scenario field 'controller': expected an object of controller options, got {value!r}")
    valid = controller_fields()
    out = {}
    for key, v in value.items():
        field = f"controller.{key}"
        if key in CONTROLLER_FIELDS_NOT_HERE:
            raise ValueError(f"Scenario field {field!r}: not a scenario field (set by {CONTROLLER_FIELDS_NOT_HERE[key]})")
        if key not in valid:
            raise ValueError(f"Scenario field {field!r}: unknown controller option; valid options are {list(valid)}")
        option = opts.OPTIONS[key]
        try:
            if v is None and option.nullable:
                pass
            elif key == "noise_sigma":
                v = _json_numbers(field, v, 2)
                opts.noise_covariance(_thawed(v), m, torch.float64)
            elif key == "u_init":
                v = _json_numbers(field, v, 1)
                opts.initial_control(_thawed(v), m, torch.float64)
            elif key == "disturbance_sigma":
                v = _json_numbers(field, v, 2)
                opts.disturbance_factor(_thawed(v), m, torch.float64)
            elif isinstance(v, (torch.nn.Module, torch.Generator)):
                raise ValueError(f"{key}: expected a JSON value (a number, string, bool or list), got {type(v).__name__}")
            else:
                option.check(v)
        except ValueError as exc:
            text = str(exc)
            text = text.split(": ", 1)[1] if text.startswith(f"{key}: ") else text
            if text.startswith("Scenario field "):
                raise
            raise ValueError(f"Scenario field {field!r}: {text}") from None
        out[key] = v
    return tuple(sorted(out.items()))


@dataclass(frozen=True)
class Scenario:
    """A unicycle navigation problem among obstacles (paper Sec. V; module docstring for the obstacle kinds).

    Attributes:
        start: ``(n,)`` initial state, ``n`` the model's state dimension: ``(x, y, theta)`` for the unicycle
            (the default) and the bicycle, ``(x, y)``, ``(x, y, vx, vy)``, ``(x, y, theta, v)`` for the single and
            double integrators and the dynamic unicycle (or the bicycle with ``speed_state``).
        goal: ``(2,)`` target position ``p_d``.
        obstacles: ``N >= 1`` obstacles: static circles ``(x, y, r)``, ``r > 0``, and records
            :class:`Circle` (moving), :class:`Wall`, :class:`Box`, :class:`Ellipse` (given as records,
            ``[x, y, r]`` lists or JSON objects with a ``"type"``).
        v_des: desired speed ``v_d`` of eq. ``sim_cost_function``.
        dt: time step ``Delta t`` of eq. ``discrete_update_law`` (s), ``> 0``.
        goal_tolerance: the episode is reached when ``||p - p_d|| <= goal_tolerance``, ``> 0``.
        max_steps: episode length limit (control steps), a positive integer.
        disturbance: standard deviation of the Gaussian disturbance added to each applied control
            channel at every step (the paper's ``G dW`` term, :mod:`torch_mppi_cbf.sim.plant`): a number or one
            per channel, finite and ``>= 0``; stored as one float per channel. Default 0, the
            deterministic plant.
        model: the robot model, JSON key ``"dynamics"``: a name of :data:`~torch_mppi_cbf.dynamics.MODELS`
            (``"unicycle"``, the default and the paper's; ``"dynamic-unicycle"``, ``"double-integrator"``,
            ``"bicycle"``, ``"single-integrator"``) or an object ``{"type": name, **parameters}`` (e.g.
            ``{"type": "bicycle", "wheelbase": 0.4, "speed_state": true}``). The start's length is the
            model's state dimension. Stored as ``(name, ((parameter, value), ...))``.
        u_min, u_max: action limits, one number per control channel (JSON ``null`` for no limit in a
            channel, stored as ``-inf`` / ``inf``), or ``None``. The controllers and the plant respect them.
        arrive_radius: ``>= 0``; where positive, the cost's speed reference falls linearly to zero within
            this distance of the goal (:class:`~torch_mppi_cbf.costs.GoalCost`, not in the paper: a robot
            whose speed is a state can then stop at the goal). Default 0, the paper's cost.
        cost_scale: ``> 0``, a factor on the controllers' running cost (``GoalCost`` with ``w_pos = 10 s``,
            ``w_vel = s``): a cost in other units, for measuring what a temperature does with the cost's scale.
            The episode's reported cost (:func:`~torch_mppi_cbf.sim.loop.running_cost`) stays the paper's.
            Default 1.
        footprint: the robot's body, JSON ``null`` (the default: a point, the paper's) or an object:
            ``{"type": "circle", "radius": r}``, ``{"type": "rectangle", "length": l, "width": w}`` (optional
            ``"discs"``, the count covering it, and ``"center"``, its centre in the body frame) or ``{"type":
            "discs", "offsets": [[x, y], ...], "radii": [r, ...]}`` (:class:`~torch_mppi_cbf.cbf.footprint.Footprint`:
            offsets along the body's axes from the state's position, ``+x`` the heading). With a footprint the
            controllers' barrier is :class:`~torch_mppi_cbf.cbf.footprint.BodyBarrier` (every disc against every
            obstacle, no radius to inflate by hand) and the collision test is the discs' (:meth:`body_clearance`;
            they cover a rectangle, so a collision of the discs may leave the true rectangle clear: the count is
            conservative). :meth:`min_barrier` and :meth:`clearance` stay those of the reference point. Stored as
            ``(type, ((parameter, value), ...))``; a footprint other than a centred circle needs a model with a
            heading.
        goal_distance: the distance to the goal in the controllers' running cost: ``"euclidean"`` (the
            default, the paper's ``||p_d - p||``) or ``"geodesic"``, the length of the shortest way round the
            static obstacles (:class:`~torch_mppi_cbf.cost_to_go.DistanceField`; no local minimum in front of
            obstacles across the way), also as an object ``{"type": "geodesic", "resolution": 0.1, "clearance":
            0.5, "obstacle_weight": 100.0, "padding": 2.0}`` (grid spacing in m; the clearance within which a
            path's cost rises, so that the way round prefers wide gaps; the cost of a unit of path inside an
            obstacle; the margin of the tabulated box around the start, the goal and the obstacles). With
            a footprint the free space is where the reference point clears every obstacle by the body's
            largest disc. Moving obstacles are left to the barrier. Stored as ``(type, ((parameter,
            value), ...))``.
        controller: options of the controller run on this scene (the CLI's ``run`` passes them; its flags
            override them): an object whose keys are options of
            :data:`~torch_mppi_cbf.controllers.options.OPTIONS` (:func:`controller_fields`: ``condition``,
            ``alpha``, ``alpha2``, ``c``, ``delta``, ``lambda_``, ``noise_sigma``, ...), each value validated
            against the option's declaration (errors name ``controller.<option>``). Stored as sorted
            ``(name, value)`` pairs (lists as tuples); default empty.

    Sequences are stored as tuples of floats, so a scenario is hashable and compares by value.

    Raises:
        ValueError: naming the field, for a wrong length, a non-numeric or non-finite entry, a
            non-positive radius, ``dt`` or ``goal_tolerance``, a negative ``v_des``, or a
            non-positive or non-integer ``max_steps``, or a goal inside an obstacle (at ``t = 0``). Errors in
            an obstacle name its index and field, e.g. ``'obstacles[3].radius'``. A start inside an
            obstacle is allowed (the episode then counts as collided; the CLI warns).

    Example:
        >>> s = Scenario(start=(0, 0, 0), goal=(4, 4), obstacles=[(2.2, 2.0, 0.5)])
        >>> s.obstacles
        ((2.2, 2.0, 0.5),)
    """

    start: tuple[float, float, float]
    goal: tuple[float, float]
    obstacles: tuple[tuple[float, float, float] | Obstacle, ...]
    v_des: float = 2.0
    dt: float = 0.05
    goal_tolerance: float = 0.1
    max_steps: int = 200
    disturbance: float | tuple[float, ...] = 0.0
    model: Any = "unicycle"
    u_min: tuple[float, ...] | None = None
    u_max: tuple[float, ...] | None = None
    arrive_radius: float = 0.0
    cost_scale: float = 1.0
    controller: Any = ()
    footprint: Any = None
    goal_distance: Any = "euclidean"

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
            raise ValueError(f"Scenario field 'obstacles': expected a list of obstacles ([x, y, r] or objects), got {obstacles!r}")
        if len(obstacles) == 0:
            raise ValueError("Scenario field 'obstacles': expected at least one [x, y, r] row or obstacle object, got none")
        set_(self, "obstacles", tuple(_obstacle(o, f"obstacles[{i}]") for i, o in enumerate(obstacles)))
        set_(self, "v_des", _number("v_des", self.v_des))
        if self.v_des < 0:
            raise ValueError(f"Scenario field 'v_des': expected a speed >= 0, got {self.v_des!r}")
        set_(self, "arrive_radius", _number("arrive_radius", self.arrive_radius))
        if self.arrive_radius < 0:
            raise ValueError(f"Scenario field 'arrive_radius': expected a distance >= 0, got {self.arrive_radius!r}")
        set_(self, "cost_scale", _number("cost_scale", self.cost_scale))
        if self.cost_scale <= 0:
            raise ValueError(f"Scenario field 'cost_scale': expected a number > 0, got {self.cost_scale!r}")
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
        set_(self, "controller", _controller_options(self.controller, m))
        set_(self, "footprint", _footprint_spec(self.footprint))
        set_(self, "goal_distance", _goal_distance_spec(self.goal_distance))
        if self.footprint is not None and not self.footprint_model().rotation_free and self.model[0] not in HEADED:
            raise ValueError(f"Scenario field 'footprint': a {self.footprint[0]} footprint turns with the heading, and the model "
                             f"{self.model[0]!r} has none (use a circle centred on the position)")
        # A goal inside an obstacle cannot be reached safely: an episode would only run out its steps.
        # (A start inside one is allowed: the controllers must keep running and report it.)
        h = self.barrier_values(self.goal_tensor(), 0.0)
        for i in range(h.shape[-1]):
            if h[i] < 0:
                raise ValueError(
                    f"Scenario field 'goal': inside obstacles[{i}] (h = {float(h[i]):.4g} < 0) at t = 0, "
                    "unreachable without collision"
                )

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
        """A built-in scenario by name (one of :data:`BUILTIN_SCENARIOS`); ``kwargs`` go to its factory.

        Raises:
            ValueError: for an unknown name.
        """
        factories = {"single": single, "narrow": narrow, "crossing": crossing, "corridor": corridor, "boxes": boxes}
        if name not in factories:
            raise ValueError(f"scenario: must be one of {sorted(BUILTIN_SCENARIOS)} or a .json path, got {name!r}")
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
        d["obstacles"] = [list(o) if isinstance(o, tuple) else o.to_dict() for o in self.obstacles]
        d["disturbance"] = list(self.disturbance)
        name, params = self.model
        del d["model"]
        d["dynamics"] = name if not params else {"type": name, **dict(params)}
        for key in ("u_min", "u_max"):
            v = getattr(self, key)
            d[key] = None if v is None else [x if math.isfinite(x) else None for x in v]
        d["controller"] = {k: _thawed(v) for k, v in self.controller}
        d["footprint"] = None if self.footprint is None else {"type": self.footprint[0], **{k: _thawed(v) for k, v in self.footprint[1]}}
        kind, params = self.goal_distance
        d["goal_distance"] = kind if params == _GOAL_DISTANCE_DEFAULTS.get(kind, ()) else {"type": kind, **dict(params)}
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
        """``(N, 3)`` rows ``(x, y, r)`` of a scene of static circles only.

        Raises:
            ValueError: the scene has an obstacle of another kind or a moving one (use
                :meth:`obstacle_records`).
        """
        for i, o in enumerate(self.obstacles):
            if not isinstance(o, tuple):
                raise ValueError(f"obstacle_tensor: needs static circles only; obstacles[{i}] is a {'moving ' * (o.velocity is not None)}{o.type}")
        return torch.tensor(self.obstacles, dtype=dtype, device=device)

    def obstacle_records(self) -> tuple[Obstacle, ...]:
        """Every obstacle as a record (static circles as :class:`Circle` without velocity), in order."""
        return tuple(_record(o) for o in self.obstacles)

    @property
    def time_varying(self) -> bool:
        """Some obstacle moves (its barrier depends on time)."""
        return any(o.velocity is not None for o in self.obstacle_records())

    def _per_obstacle(self, method: str, positions: torch.Tensor, t) -> torch.Tensor:
        t = positions.new_zeros(()) if t is None else torch.as_tensor(t, dtype=positions.dtype, device=positions.device)
        return torch.stack([getattr(o, method)(positions, t) for o in self.obstacle_records()], -1)

    def barrier_values(self, positions: torch.Tensor, t=None) -> torch.Tensor:
        r"""``h_j(p, t)`` of every obstacle, in the order of :attr:`obstacles`: ``(..., 2) -> (..., N)``.

        Closed forms (:class:`Obstacle`'s :meth:`~Obstacle.barrier_value`): circles ``||p - o_j(t)||^2 -
        r_j^2`` (Sec. V-B), walls ``n_j^T (p - q_j)``, boxes their exact signed distance, ellipses ``a b
        (||l / (a, b)||^2 - 1)``; evaluated here, not through the controllers' barrier modules, so that
        the episode bookkeeping is independent of the controllers' model.

        Args:
            positions: ``(..., 2)``.
            t: time in seconds (``None``: 0), a float or a tensor broadcastable to ``positions.shape[:-1]``.
        """
        return self._per_obstacle("barrier_value", positions, t)

    def min_barrier(self, positions: torch.Tensor, t=None) -> torch.Tensor:
        r"""``min_j h_j(p, t)`` (:meth:`barrier_values`) for positions ``(..., 2)`` at times ``t`` -> ``(...)``.

        For static circles ``min_j ||p - o_j||^2 - r_j^2`` (Sec. V-B). Its sign is the collision test;
        its units differ between kinds (m^2 for circles and ellipses, m for walls and boxes): see
        :meth:`clearance` for a distance.
        """
        return self.barrier_values(positions, t).amin(-1)

    def clearance(self, positions: torch.Tensor, t=None) -> torch.Tensor:
        r"""Signed Euclidean distance (m) to the nearest obstacle, negative inside one: ``(..., 2) -> (...)``.

        Exact geometry per obstacle (:meth:`Obstacle.signed_distance`: ``||p - o(t)|| - r`` for circles,
        the wall's line distance, the box's signed distance, the ellipse's by a root search), so its sign
        agrees with :meth:`min_barrier`'s.
        """
        return self._per_obstacle("signed_distance", positions, t).amin(-1)

    def footprint_model(self, dtype: torch.dtype = torch.float64):
        """The robot's body (:attr:`footprint`) as a :class:`~torch_mppi_cbf.cbf.footprint.Footprint` with
        tensors of ``dtype`` (float64: the bookkeeping's), or None."""
        return None if self.footprint is None else _footprint_of(self.footprint, dtype)

    def body_clearance(self, states: torch.Tensor, t=None) -> torch.Tensor:
        r"""Signed distance (m) of the robot's body to the nearest obstacle, negative where they overlap: states
        ``(..., n) -> (...)``, ``t`` as in :meth:`clearance`.

        Without a footprint, :meth:`clearance` of the position; with one, ``min_d (clearance(c_d) - r_d)``
        over its discs (centres ``c_d`` from the position and the heading, radii ``r_d``).
        """
        fp = self.footprint_model()
        if fp is None:
            return self.clearance(states[..., :2], t)
        from ..cbf.footprint import heading_index_of

        centres = fp.centers(states, heading_index_of(self.dynamics()))  # (..., D, 2)
        t = None if t is None else torch.as_tensor(t, dtype=states.dtype, device=states.device).unsqueeze(-1)
        return (self.clearance(centres, t) - fp.radii.to(states)).amin(-1)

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
        """The scene's barrier in the default dtype: ``CircleObstacles`` with ``h_j = ||p - o_j||^2 - r_j^2``
        (Sec. V-B) for a scene of static circles; in general the rows of every kind stacked
        (:func:`~torch_mppi_cbf.cbf.shapes.union`), in the order static circles, moving circles, walls, static
        boxes, moving boxes, static ellipses, moving ellipses (each group in the order of :attr:`obstacles`;
        :func:`barrier_of`). With a :attr:`footprint`, those obstacles seen by every disc of the body
        (:class:`~torch_mppi_cbf.cbf.footprint.BodyBarrier`).
        """
        return _with_body(barrier_of([self.obstacle_records()], batched=False), self)

    def plant(self, seed: int | None = None):
        """The executed system: :class:`~torch_mppi_cbf.sim.plant.Plant` of the unicycle (float64) with this
        scenario's ``disturbance``, its generator seeded by ``seed``."""
        from .plant import Plant

        return Plant(self.dynamics().double(), self.disturbance, seed=seed, u_min=self.u_min, u_max=self.u_max)

    def cost(self):
        """``GoalCost``: eq. ``sim_cost_function``, ``q = 10 ||p_d - p||^2 + (v_d - v)^2`` (with the arrival
        radius, if any), times :attr:`cost_scale`; with ``goal_distance="geodesic"`` the distance around the
        static obstacles (:meth:`distance_field`) in place of ``||p_d - p||``."""
        from ..costs import GoalCost

        s = self.cost_scale
        return GoalCost(self.goal_tensor(torch.get_default_dtype()), v_des=self.v_des, w_pos=10.0 * s, w_vel=s,
                        arrive_radius=self.arrive_radius, distance=self.distance_field())

    def field_bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """``(lower, upper)``: the box around the start, the goal and the static obstacles' extents (circles,
        boxes, ellipses; a wall's point), widened by ``goal_distance``'s ``padding``, that a geodesic
        :attr:`goal_distance` tabulates."""
        pts = [(self.start[0], self.start[1], 0.0), (*self.goal, 0.0)]
        pts += [(*o.anchor, o.reach) for o in self.obstacle_records() if o.velocity is None]
        pad = dict(self.goal_distance[1]).get("padding", dict(_GOAL_DISTANCE_DEFAULTS["geodesic"])["padding"])
        lower = tuple(min(p[k] - p[2] for p in pts) - pad for k in (0, 1))
        upper = tuple(max(p[k] + p[2] for p in pts) + pad for k in (0, 1))
        return lower, upper

    def static_clearance(self, positions: torch.Tensor) -> torch.Tensor:
        """Signed distance (m) to the nearest static obstacle, less the footprint's largest disc radius (if
        any): ``(..., 2) -> (...)``; ``inf`` in a scene whose obstacles all move."""
        static = [o for o in self.obstacle_records() if o.velocity is None]
        if not static:
            return positions.new_full(positions.shape[:-1], math.inf)
        t = positions.new_zeros(())
        d = torch.stack([o.signed_distance(positions, t) for o in static], -1).amin(-1)
        fp = self.footprint_model(positions.dtype)
        return d if fp is None else d - fp.radii.max()

    def distance_field(self, lower=None, upper=None):
        """The :class:`~torch_mppi_cbf.cost_to_go.DistanceField` of a geodesic :attr:`goal_distance` (``None``
        for ``"euclidean"``): the free space of :meth:`static_clearance`, over ``[lower, upper]``
        (default :meth:`field_bounds`)."""
        kind, params = self.goal_distance
        if kind == "euclidean":
            return None
        from ..cost_to_go import DistanceField

        params = dict(params)
        if lower is None or upper is None:
            lower, upper = self.field_bounds()
        return DistanceField.solve(self.static_clearance, self.goal, lower, upper, resolution=params["resolution"],
                                   obstacle_weight=params["obstacle_weight"], clearance=params["clearance"])


STATE_NAMES = {
    "unicycle": "[x, y, theta]",
    "single-integrator": "[x, y]",
    "double-integrator": "[x, y, vx, vy]",
    "dynamic-unicycle": "[x, y, theta, v]",
}
HEADED = ("unicycle", "dynamic-unicycle", "bicycle")
"""Models whose third state entry is the heading."""


def _typed(value, field: str, what: str, *, names: bool):
    """``(type, params)`` of a spec given as an object ``{"type": ..., **params}``, an already normalised
    ``(type, params)`` pair or (``names``) a bare type name; ``None`` for anything else (the caller's error)."""
    if isinstance(value, tuple) and len(value) == 2 and isinstance(value[0], str):
        return value[0], dict(value[1])
    if names and isinstance(value, str):
        return value, {}
    if isinstance(value, dict):
        if "type" not in value:
            raise ValueError(f"Scenario field {field!r}: expected {what} with a 'type', got {value!r}")
        params = dict(value)
        return params.pop("type"), params
    return None


def _model_spec(value) -> tuple[str, tuple[tuple[str, Any], ...]]:
    """``"name"``, ``{"type": name, **params}`` or an already normalised ``(name, params)``, validated."""
    spec = _typed(value, "dynamics", "a name or an object", names=True)
    if spec is None:
        raise ValueError(f"Scenario field 'dynamics': expected one of {sorted(MODELS)} or an object {{'type': ...}}, got {value!r}")
    name, params = spec
    try:
        make_dynamics(name, 0.05, **params)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"Scenario field 'dynamics': {exc}") from None
    return name, tuple(sorted(params.items()))


_GOAL_DISTANCE_DEFAULTS = {"euclidean": (), "geodesic": (("clearance", 0.5), ("obstacle_weight", 100.0), ("padding", 2.0),
                                                          ("resolution", 0.1))}
"""The kinds of :attr:`Scenario.goal_distance` and their parameters' defaults (sorted by name)."""
GOAL_DISTANCES = tuple(_GOAL_DISTANCE_DEFAULTS)
"""The kinds of :attr:`Scenario.goal_distance`: ``"euclidean"`` (the paper's, the default) and ``"geodesic"``."""


def _goal_distance_spec(value):
    """``"euclidean"``, ``"geodesic"``, ``{"type": ..., **params}`` or an already normalised ``(type, params)``,
    validated, every parameter filled in (:attr:`Scenario.goal_distance`)."""
    spec = _typed(value, "goal_distance", f"one of {sorted(_GOAL_DISTANCE_DEFAULTS)} or an object", names=True)
    if spec is None:
        raise ValueError(f"Scenario field 'goal_distance': expected one of {sorted(_GOAL_DISTANCE_DEFAULTS)} or an object "
                         f"{{'type': 'geodesic', ...}}, got {value!r}")
    kind, params = spec
    if kind not in _GOAL_DISTANCE_DEFAULTS:
        raise ValueError(f"Scenario field 'goal_distance.type': must be one of {sorted(_GOAL_DISTANCE_DEFAULTS)}, got {kind!r}")
    defaults = dict(_GOAL_DISTANCE_DEFAULTS[kind])
    unknown = sorted(set(params) - set(defaults))
    if unknown:
        raise ValueError(f"Scenario field 'goal_distance.{unknown[0]}': unknown for {kind!r} (fields: {sorted(defaults)})")
    out = {**defaults, **{k: _number(f"goal_distance.{k}", v) for k, v in params.items()}}
    for k, v in out.items():
        low_ok = v >= 1 if k == "obstacle_weight" else (v >= 0 if k in ("padding", "clearance") else v > 0)
        if not low_ok:
            bound = {"obstacle_weight": ">= 1", "padding": ">= 0", "clearance": ">= 0"}.get(k, "> 0")
            raise ValueError(f"Scenario field 'goal_distance.{k}': expected a number {bound}, got {v!r}")
    return kind, tuple(sorted(out.items()))


_FOOTPRINT_KEYS = {"circle": ({"radius"}, set()), "rectangle": ({"length", "width"}, {"discs", "center"}),
                   "discs": ({"offsets", "radii"}, set())}  # required and optional parameters per type


def _footprint_spec(value):
    """``None``, ``{"type": ..., **params}`` or an already normalised ``(type, params)``, validated
    (:attr:`Scenario.footprint`)."""
    if value is None:
        return None
    spec = _typed(value, "footprint", f"null or an object (one of {sorted(_FOOTPRINT_KEYS)})", names=False)
    if spec is None:
        raise ValueError(f"Scenario field 'footprint': expected null or an object {{'type': ...}}, got {value!r}")
    kind, params = spec
    if kind not in _FOOTPRINT_KEYS:
        raise ValueError(f"Scenario field 'footprint.type': must be one of {sorted(_FOOTPRINT_KEYS)}, got {kind!r}")
    required, optional = _FOOTPRINT_KEYS[kind]
    unknown = sorted(set(params) - required - optional)
    if unknown:
        raise ValueError(f"Scenario field 'footprint.{unknown[0]}': unknown for a {kind} footprint (fields: {sorted(required | optional)})")
    missing = sorted(required - set(params))
    if missing:
        raise ValueError(f"Scenario field 'footprint.{missing[0]}': missing for a {kind} footprint")
    spec = (kind, tuple(sorted((k, _frozen(v)) for k, v in params.items())))
    try:
        _footprint_of(spec)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"Scenario field 'footprint': {exc}") from None
    return spec


def _footprint_of(spec, dtype: torch.dtype = torch.float64):
    """The :class:`~torch_mppi_cbf.cbf.footprint.Footprint` of a normalised footprint spec, its tensors of
    ``dtype`` (built from the numbers in that dtype, not rounded through another)."""
    from ..cbf.footprint import Footprint

    kind, params = spec[0], dict(spec[1])
    saved = torch.get_default_dtype()
    torch.set_default_dtype(dtype)  # Footprint builds its tensors in the default dtype
    try:
        if kind == "circle":
            return Footprint.circle(params["radius"])
        if kind == "rectangle":
            discs = params.get("discs")
            if discs is not None and (isinstance(discs, bool) or not isinstance(discs, int) or discs < 1):
                raise ValueError(f"discs: expected a positive integer, got {discs!r}")
            return Footprint.rectangle(params["length"], params["width"], n_discs=discs, center=tuple(params.get("center", (0.0, 0.0))))
        return Footprint.discs([list(o) for o in params["offsets"]], list(params["radii"]))
    finally:
        torch.set_default_dtype(saved)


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


def crossing(speed: float = 3.0, radius: float = 0.8, meet: float = 0.8) -> Scenario:
    r"""A circle crossing the straight path at ``speed``, timed to hit a robot that ignores it.

    Start ``(0, 0, 0)``, goal ``(8, 0)``, ``v_des = 2``, ``dt = 0.05``. The circle of ``radius`` starts at
    ``(4, -speed meet)`` and moves at ``(0, speed)``: it crosses the straight path at ``(4, 0)`` at
    ``t = meet``. The package's controllers drive at about 5 m/s on an open field (the position term of
    eq. ``sim_cost_function`` outweighs ``v_des``) and pass ``x = 4`` at ``t = 0.75 .. 0.8 s`` there, so a
    robot blind to the obstacle meets it (``scripts/bench_obstacles.py`` measures this: MPPI-CBF built
    without the moving obstacle collides on every seed).

    Raises:
        ValueError: if ``speed``, ``radius`` or ``meet`` is not a finite number ``> 0``.
    """
    speed, meet = _number("speed", speed), _number("meet", meet)
    if speed <= 0 or meet <= 0:
        raise ValueError(f"speed, meet: expected numbers > 0, got {speed!r}, {meet!r}")
    radius = _radius("radius", radius)
    obstacle = Circle(center=(4.0, round(-speed * meet, 9)), radius=radius, velocity=(0.0, speed))
    return Scenario(start=(0.0, 0.0, 0.0), goal=(8.0, 0.0), obstacles=(obstacle,), v_des=2.0, dt=0.05)


def corridor(door_center: float = 0.5, door_width: float = 0.6) -> Scenario:
    r"""A corridor between two walls, closed by a cross wall with a doorway.

    Walls ``y <= 1`` and ``y >= -1`` (half-planes); at ``x = 4`` a cross wall of thickness ``0.2`` made of
    two boxes that leave a doorway of ``door_width`` centred at ``y = door_center``. The default doorway,
    ``0.2 < y < 0.8``, is off the straight path ``y = 0``: the lower jamb blocks it, so a robot must
    steer up through the door. Start ``(0, 0, 0)``, goal ``(8, 0)``, ``v_des = 2``, ``dt = 0.05``.

    Raises:
        ValueError: if the doorway does not fit inside the corridor.
    """
    door_center = _number("door_center", door_center)
    door_width = _number("door_width", door_width)
    lo, hi = door_center - door_width / 2, door_center + door_width / 2
    if not (door_width > 0 and -1.0 < lo and hi < 1.0):
        raise ValueError(
            f"door_center, door_width: expected a doorway of width > 0 inside the corridor -1 < y < 1, got [{lo}, {hi}]"
        )
    jamb = 1.5  # the cross wall's boxes run into the side walls
    obstacles = (
        Wall(point=(0.0, 1.0), normal=(0.0, -1.0)),
        Wall(point=(0.0, -1.0), normal=(0.0, 1.0)),
        Box(center=(4.0, (lo - jamb) / 2), size=(0.2, lo + jamb)),
        Box(center=(4.0, (hi + jamb) / 2), size=(0.2, jamb - hi)),
    )
    return Scenario(start=(0.0, 0.0, 0.0), goal=(8.0, 0.0), obstacles=obstacles, v_des=2.0, dt=0.05)


def boxes() -> Scenario:
    r"""A walled room ``[-1, 9] x [-3, 3]`` cluttered with seven boxes (five rotated) and an ellipse.

    Start ``(0, 0, 0)``, goal ``(8, 0)``, ``v_des = 2``, ``dt = 0.05``. The boxes block the straight path
    (the first at ``x = 2``); neighbouring obstacles are at least ``0.46`` apart (the narrowest gap is
    between the ellipse and the box at ``(6.8, 1.1)``).
    """
    room = (
        Wall(point=(-1.0, 0.0), normal=(1.0, 0.0)),
        Wall(point=(9.0, 0.0), normal=(-1.0, 0.0)),
        Wall(point=(0.0, -3.0), normal=(0.0, 1.0)),
        Wall(point=(0.0, 3.0), normal=(0.0, -1.0)),
    )
    clutter = (
        Box(center=(2.0, 0.1), size=(0.8, 0.8), angle=0.3),
        Box(center=(3.4, -1.3), size=(1.2, 0.6), angle=-0.5),
        Box(center=(3.8, 1.3), size=(0.6, 1.4)),
        Box(center=(5.4, -0.1), size=(0.7, 0.7), angle=math.pi / 4),
        Box(center=(6.8, 1.1), size=(1.0, 0.5), angle=0.4),
        Box(center=(7.0, -1.3), size=(0.6, 0.9)),
        Box(center=(1.2, -1.9), size=(1.0, 0.4), angle=0.2),
        Ellipse(center=(5.6, 2.0), axes=(0.8, 0.35), angle=-0.3),
    )
    return Scenario(start=(0.0, 0.0, 0.0), goal=(8.0, 0.0), obstacles=room + clutter, v_des=2.0, dt=0.05)
