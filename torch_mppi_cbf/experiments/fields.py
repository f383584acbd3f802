r"""Randomized cluttered fields: a seeded scenario factory (the clutter benchmark's and the tuner's scenes).

A field is a :class:`~torch_mppi_cbf.sim.scenarios.Scenario` with a fixed start and goal and ``N`` circular
obstacles placed mostly along the corridor between them, as the public BR-MPPI benchmark does: a share
``corridor_fraction`` of the obstacles has its centre within ``band`` of the straight start-goal
segment, the rest anywhere in the field's bounding box. Radii are uniform in ``radius_range``; any two
obstacles keep a surface gap of at least ``min_gap``; the start and the goal keep a clearance of at
least ``start_clearance`` / ``goal_clearance`` from every obstacle surface. Placement is rejection
sampling from ``random.Random(seed)`` (obstacle by obstacle, ``max_tries`` each), so a seed gives the same
field on every machine and Python version.

A gap of ``min_gap`` between surfaces does not promise a passage: obstacles can still wall the corridor
off, which the benchmark then shows as timeouts or deadlocks of every controller.

**Obstacle kinds** (all off by default, so the default fields are circles only). Each
placed obstacle is a circle of radius ``r`` as above; the shares ``box_fraction``, ``ellipse_fraction``
and ``moving_fraction`` of the ``N`` obstacles (rounded to whole obstacles, chosen at random) become
instead

* a box inscribed in that circle (half-diagonal ``r``), its sides in the ratio ``k``;
* an ellipse of semi-axes ``(r, k r)``;
* a circle of radius ``r`` moving at constant velocity, direction uniform, speed uniform in
  ``speed_range`` (m/s);

with ``k`` uniform in ``aspect_range`` and the box or ellipse rotated by an angle uniform in
``[0, pi)``. Every shape fits in its circle, so the gaps and clearances above hold at ``t = 0`` (a moving
circle may later pass anywhere). The kinds are drawn from a second generator, ``random.Random(f"{seed}:kinds")``,
so the placement (centres, bounding radii) of a seed is the same with or without them.
"""

from __future__ import annotations

import json
import dataclasses
import math
import os
import random
from dataclasses import asdict, dataclass

from ..sim.scenarios import Box, Circle, Ellipse, Scenario

__all__ = ["FieldSpec", "cluttered_field", "export_fields", "PROTOCOL", "PROTOCOL_BODY", "PROTOCOL_LIMITS", "protocol_field"]


@dataclass(frozen=True)
class FieldSpec:
    """Parameters of :func:`cluttered_field` (the defaults are the clutter benchmark's).

    Attributes:
        num_obstacles: ``N``.
        start: ``(x, y, theta)``; the default heads at the goal.
        goal: ``(x, y)``.
        corridor_fraction: share of obstacles centred within ``band`` of the start-goal segment.
        band: half-width of the corridor (m).
        margin: the bounding box is the start-goal box grown by ``margin`` on every side (m).
        radius_range: ``(r_min, r_max)`` of the uniform radii (m).
        min_gap: least surface gap between two obstacles (m).
        allow_overlap: place obstacles without regard to each other (``min_gap`` unused): overlapping
            circles form larger, non-convex obstacles.
        start_clearance, goal_clearance: least distance from the start / goal to an obstacle surface (m).
        v_des, dt, goal_tolerance: as in :class:`~torch_mppi_cbf.sim.scenarios.Scenario`.
        max_steps: episode step limit (default: 3 times the straight-line time at ``v_des``).
        max_tries: placement attempts per obstacle before giving up.
        box_fraction, ellipse_fraction, moving_fraction: shares of the obstacles that are boxes, ellipses
            and moving circles (module docstring); each in ``[0, 1]``, their sum at most 1. Default 0.
        aspect_range: ``(k_min, k_max)`` in ``(0, 1]``: side ratio of the boxes, axis ratio of the ellipses.
        speed_range: ``(s_min, s_max)``, ``0 <= s_min <= s_max``: speeds of the moving circles (m/s).
    """

    num_obstacles: int = 20
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    goal: tuple[float, float] = (8.0, 0.0)
    corridor_fraction: float = 0.8
    band: float = 1.5
    margin: float = 1.5
    radius_range: tuple[float, float] = (0.2, 0.45)
    min_gap: float = 0.3
    allow_overlap: bool = False
    start_clearance: float = 0.6
    goal_clearance: float = 0.6
    v_des: float = 2.0
    dt: float = 0.05
    goal_tolerance: float = 0.1
    max_steps: int | None = None
    max_tries: int = 10_000
    box_fraction: float = 0.0
    ellipse_fraction: float = 0.0
    moving_fraction: float = 0.0
    aspect_range: tuple[float, float] = (0.3, 1.0)
    speed_range: tuple[float, float] = (0.3, 1.5)

    def __post_init__(self) -> None:
        n = self.num_obstacles
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"num_obstacles: expected a positive integer, got {n!r}")
        if not 0.0 <= self.corridor_fraction <= 1.0:
            raise ValueError(f"corridor_fraction: expected a number in [0, 1], got {self.corridor_fraction!r}")
        lo, hi = self.radius_range
        if not 0 < lo <= hi:
            raise ValueError(f"radius_range: expected 0 < r_min <= r_max, got {self.radius_range!r}")
        for name in ("band", "margin", "min_gap", "start_clearance", "goal_clearance"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: expected a number >= 0, got {getattr(self, name)!r}")
        shares = ("box_fraction", "ellipse_fraction", "moving_fraction")
        for name in shares:
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: expected a number in [0, 1], got {getattr(self, name)!r}")
        if sum(getattr(self, name) for name in shares) > 1.0 + 1e-12:
            raise ValueError(f"{', '.join(shares)}: expected a sum <= 1, got {[getattr(self, n) for n in shares]}")
        lo, hi = self.aspect_range
        if not 0 < lo <= hi <= 1:
            raise ValueError(f"aspect_range: expected 0 < k_min <= k_max <= 1, got {self.aspect_range!r}")
        lo, hi = self.speed_range
        if not 0 <= lo <= hi < math.inf:
            raise ValueError(f"speed_range: expected 0 <= s_min <= s_max (finite), got {self.speed_range!r}")

    @property
    def steps(self) -> int:
        """The step limit: ``max_steps`` or 3 times the straight-line time at ``v_des``."""
        if self.max_steps is not None:
            return self.max_steps
        dist = math.dist(self.start[:2], self.goal)
        return max(50, int(math.ceil(3.0 * dist / (max(self.v_des, 1e-6) * self.dt))))


def _segment_distance(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    L2 = dx * dx + dy * dy
    s = 0.0 if L2 == 0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / L2))
    return math.hypot(p[0] - ax - s * dx, p[1] - ay - s * dy)


def cluttered_field(seed: int, spec: FieldSpec | None = None, **overrides) -> Scenario:
    """A random cluttered field (module docstring) as a :class:`~torch_mppi_cbf.sim.scenarios.Scenario`.

    Args:
        seed: the field's seed (``random.Random(seed)``); different seeds give independent fields.
        spec: the parameters (default :class:`FieldSpec`).
        **overrides: fields of ``spec`` to replace, e.g. ``num_obstacles=16``.

    Returns:
        The scenario; its ``obstacles`` are ``num_obstacles`` entries in placement order: rows ``(x, y, r)``
        and, with the kind options, :class:`~torch_mppi_cbf.sim.scenarios.Box`,
        :class:`~torch_mppi_cbf.sim.scenarios.Ellipse` and moving :class:`~torch_mppi_cbf.sim.scenarios.Circle` records.

    Raises:
        ValueError: invalid parameters, or an obstacle that could not be placed in ``max_tries`` attempts
            (the field is too dense for its constraints).

    Example:
        >>> sc = cluttered_field(0, num_obstacles=5)
        >>> len(sc.obstacles), sc.goal
        (5, (8.0, 0.0))
        >>> mixed = cluttered_field(0, num_obstacles=5, box_fraction=0.4, moving_fraction=0.2)
        >>> sorted(o.type for o in mixed.obstacle_records())
        ['box', 'box', 'circle', 'circle', 'circle']
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed: expected an int, got {seed!r}")
    spec = spec or FieldSpec()
    if overrides:
        spec = FieldSpec(**{**asdict(spec), **overrides})
    rng = random.Random(seed)
    (sx, sy, _), (gx, gy) = spec.start, spec.goal
    box = (min(sx, gx) - spec.margin, max(sx, gx) + spec.margin, min(sy, gy) - spec.margin, max(sy, gy) + spec.margin)
    n_corridor = int(round(spec.corridor_fraction * spec.num_obstacles))
    dx, dy = gx - sx, gy - sy
    length = math.hypot(dx, dy)
    ux, uy = (dx / length, dy / length) if length > 0 else (1.0, 0.0)
    placed: list[tuple[float, float, float]] = []
    for i in range(spec.num_obstacles):
        for _ in range(spec.max_tries):
            r = rng.uniform(*spec.radius_range)
            if i < n_corridor:  # uniform along the segment, uniform across the band
                s, w = rng.uniform(0.0, length), rng.uniform(-spec.band, spec.band)
                x, y = sx + s * ux - w * uy, sy + s * uy + w * ux
            else:
                x, y = rng.uniform(box[0], box[1]), rng.uniform(box[2], box[3])
            if math.hypot(x - sx, y - sy) < r + spec.start_clearance:
                continue
            if math.hypot(x - gx, y - gy) < r + spec.goal_clearance:
                continue
            if not spec.allow_overlap and any(math.hypot(x - ox, y - oy) < r + orad + spec.min_gap for ox, oy, orad in placed):
                continue
            placed.append((round(x, 6), round(y, 6), round(r, 6)))
            break
        else:
            raise ValueError(
                f"cluttered_field: could not place obstacle {i} of {spec.num_obstacles} in {spec.max_tries} tries "
                f"(seed {seed}); lower num_obstacles or min_gap"
            )
    return Scenario(start=spec.start, goal=spec.goal, obstacles=_kinds(placed, seed, spec), v_des=spec.v_des,
                    dt=spec.dt, goal_tolerance=spec.goal_tolerance, max_steps=spec.steps)


def _kinds(placed: list[tuple[float, float, float]], seed: int, spec: FieldSpec) -> tuple:
    """Turn the shares of :class:`FieldSpec` into boxes, ellipses and moving circles (module docstring)."""
    n = len(placed)
    counts = [int(round(f * n)) for f in (spec.box_fraction, spec.ellipse_fraction, spec.moving_fraction)]
    if not any(counts):
        return tuple(placed)
    rng = random.Random(f"{seed}:kinds")
    order = list(range(n))
    rng.shuffle(order)
    kind = {}
    for label, count in zip(("box", "ellipse", "moving"), counts):
        for _ in range(count):
            if order:
                kind[order.pop()] = label
    out: list = []
    for i, (x, y, r) in enumerate(placed):
        label = kind.get(i)
        if label == "moving":
            heading, speed = rng.uniform(0.0, 2.0 * math.pi), rng.uniform(*spec.speed_range)
            velocity = (round(speed * math.cos(heading), 6), round(speed * math.sin(heading), 6))
            out.append(Circle(center=(x, y), radius=r, velocity=velocity))
        elif label is not None:
            k, angle = rng.uniform(*spec.aspect_range), round(rng.uniform(0.0, math.pi), 6)
            if label == "box":
                w = 2.0 * r / math.sqrt(1.0 + k * k)  # half-diagonal r: the box fits in its circle
                out.append(Box(center=(x, y), size=(round(w, 6), round(k * w, 6)), angle=angle))
            else:
                out.append(Ellipse(center=(x, y), axes=(r, round(k * r, 6)), angle=angle))
        else:
            out.append((x, y, r))
    return tuple(out)


def export_fields(directory: str | os.PathLike[str], seeds, spec: FieldSpec | None = None, **overrides) -> list[str]:
    """Write ``field_<seed>.json`` for each seed (runnable with ``torch-mppi-cbf run --scenario FILE``).

    Returns:
        The paths written.
    """
    os.makedirs(directory, exist_ok=True)
    paths = []
    for seed in seeds:
        path = os.path.join(os.fspath(directory), f"field_{seed}.json")
        cluttered_field(seed, spec, **overrides).to_json(path)
        paths.append(path)
    return paths


def describe(spec: FieldSpec | None = None) -> str:
    """One line stating the generator's parameters (for tables and records)."""
    return json.dumps(asdict(spec or FieldSpec()))


PROTOCOL_BODY = math.hypot(0.5, 0.2)
"""Radius of the disc that holds the protocol's 1.0 x 0.4 m robot body (the obstacles are inflated by it)."""

PROTOCOL = FieldSpec(num_obstacles=20, start=(-7.0, -3.6, math.atan2(7.2, 14.0)), goal=(7.0, 3.6), corridor_fraction=0.72,
                     band=1.5, margin=1.5, radius_range=(0.38 + PROTOCOL_BODY, 0.72 + PROTOCOL_BODY), allow_overlap=True,
                     start_clearance=0.3, goal_clearance=0.3, v_des=1.45, dt=0.1, goal_tolerance=0.45, max_steps=900)  # fmt: skip
"""The public cluttered-field protocol: 20 circles of radius 0.38-0.72 m (inflated by :data:`PROTOCOL_BODY`),
72 % of them within 1.5 m of the start-goal segment, overlaps allowed, start ``(-7, -3.6)`` heading at the
goal ``(7, 3.6)`` (tolerance 0.45 m), ``dt = 0.1``, 900 steps; with :data:`PROTOCOL_LIMITS`."""

PROTOCOL_LIMITS = ((-0.45, -2.2), (1.45, 2.2))
"""The protocol's unicycle limits ``(u_min, u_max)``: ``v in [-0.45, 1.45]`` m/s, ``|omega| <= 2.2`` rad/s."""


def protocol_field(seed: int) -> Scenario:
    """Field ``seed`` of the public cluttered-field protocol (:data:`PROTOCOL`), with its limits.

    The protocol's controllers sample with a standard deviation of 1.2 times each control's range
    (``noise_sigma = diag(2.28, 5.28)^2``), ``K = 240``, ``T = 36``, ``lambda = 0.5``
    (``scripts/bench_protocol.py``)."""
    lo, hi = PROTOCOL_LIMITS
    return dataclasses.replace(cluttered_field(seed, PROTOCOL), u_min=lo, u_max=hi)
