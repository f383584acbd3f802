r"""What a sweep runs, as plain picklable data: scenes, controller configurations, episodes, grids.

* :class:`Scene`: a scenario by factory name and parameters (``Scene("narrow", gap=0.1)``, every built-in
  scene by its name, ``Scene("field", seed=17)`` for :func:`~torch_mppi_cbf.experiments.fields.cluttered_field`,
  ``Scene("file", path=...)``), so a worker process or a Ray node rebuilds it from a few bytes.
* :class:`ControllerConfig`: a controller of :data:`torch_mppi_cbf.sim.runner.CONTROLLERS` with ``K``, ``T``,
  the chance-constraint form and further options (``alpha``, ``lambda_``, ``condition``, ...); the option
  value :data:`PLANT` (``disturbance_sigma="plant"``) stands for the episode's true disturbance.
* :class:`Setup`: a scene, a configuration and a disturbance (a table row, over seeds);
* :class:`Episode`: a setup, a seed, a step limit, and what to keep (:class:`Keep`).
* :class:`Grid`: the product configurations x disturbances x cases, a case being a ``(scene, seed)`` pair.

Keys are file-system safe strings: ``narrow-gap0.2_mppi-cbf-gaussian_N50_T20`` (deterministic plant),
``field-seed3_mppi_N30_T20_dist1`` (disturbance 1.0).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

from ..sim.runner import CONTROLLERS, build_controller
from ..sim.scenarios import GOAL_DISTANCES, Scenario, boxes, corridor, crossing, narrow, single
from .fields import cluttered_field, protocol_field

__all__ = ["PLANT", "SCENES", "Scene", "ControllerConfig", "Keep", "Setup", "Episode", "Grid", "cases", "field_cases",
           "goal_distance_params", "goal_distance_of", "parse_goal_distances"]

PLANT = "plant"
"""Option value that resolves to the episode's disturbance (``disturbance_sigma=PLANT``: the controller
knows the true disturbance; ``"plant*0.5"``: half of it)."""

SCENES: dict[str, Callable[..., Scenario]] = {
    "single": single,
    "narrow": narrow,
    "crossing": crossing,
    "corridor": corridor,
    "boxes": boxes,
    "field": cluttered_field,
    "protocol": protocol_field,
    "file": lambda path: Scenario.from_json(path),
}
"""Scene factories by name (``Scene.name``); their keyword arguments are ``Scene.params``: every built-in
scene of :data:`~torch_mppi_cbf.sim.scenarios.BUILTIN_SCENARIOS`, the generator's fields (boxes, ellipses and
moving circles with its kind options) and scenario files."""

SCENARIO_PARAMS = ("arrive_radius", "cost_scale", "goal_distance")
"""Scene parameters applied to the factory's scenario as fields (e.g. ``Scene("single", arrive_radius=1.0)``,
``Scene("field", seed=3, cost_scale=100.0)``)."""
MODEL_PARAMS = ("dynamics", "u_min", "u_max")
"""Scene parameters every factory accepts: the robot model and its action limits
(:meth:`~torch_mppi_cbf.sim.scenarios.Scenario.with_dynamics`), e.g. ``Scene("narrow", dynamics="double-integrator",
u_min=(-2, -2), u_max=(2, 2))``."""

def goal_distance_params(goal_distance) -> dict[str, Any]:
    """The scene parameters of a running cost's distance to the goal: none for the paper's ``"euclidean"`` (so
    its scenes keep their keys and earlier records), else ``{"goal_distance": goal_distance}``."""
    return {} if goal_distance == "euclidean" else {"goal_distance": goal_distance}


def goal_distance_of(params) -> str:
    """A record's or scene's ``goal_distance`` from its parameters, as a label: ``"euclidean"`` when absent,
    ``"geodesic (clearance 0)"`` for a kind with parameters."""
    value = dict(params).get("goal_distance", "euclidean")
    if isinstance(value, str):
        return value
    kind, extra = value  # (kind, ((parameter, value), ...))
    return f"{kind} ({', '.join(f'{k} {v:g}' for k, v in extra)})"


def parse_goal_distances(text: str, flag: str = "--goal-distance") -> list[str]:
    """A comma separated list of :data:`~torch_mppi_cbf.sim.scenarios.GOAL_DISTANCES` (a script's flag).

    Raises:
        ValueError: naming ``flag``, for an empty list or an unknown kind.
    """
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    if not kinds or sorted(set(kinds) - set(GOAL_DISTANCES)):
        raise ValueError(f"{flag}: expected a comma separated list of {list(GOAL_DISTANCES)}, got {text!r}")
    return kinds


OPTION_KEYS = {"disturbance_sigma": "dsig-", "collision_penalty": "penalty"}
"""Short names of options in configuration keys (``_dsig-plant``: the true disturbance is known)."""

CONTROLLER_NAMES = {"mppi": "MPPI", "shield": "shield", "mppi-cbf": "MPPI-CBF"}
"""Display names; a controller not listed is shown by its name."""


def _frozen(value: Any) -> Any:
    """Lists (nested) as tuples, so configurations hash."""
    if isinstance(value, (list, tuple)):
        return tuple(_frozen(v) for v in value)
    return value


def _text(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple):
        return ",".join(_text(v) for v in value)
    return str(value).replace("*", "x")


def _plant_factor(value: Any) -> float | None:
    """1 for :data:`PLANT`, the factor of ``"plant*<factor>"``, else ``None``."""
    if value == PLANT:
        return 1.0
    if isinstance(value, str) and value.startswith(PLANT + "*"):
        try:
            return float(value[len(PLANT) + 1:])
        except ValueError:
            raise ValueError(f"options: expected {PLANT!r} or '{PLANT}*<number>', got {value!r}") from None
    return None


def _params(params: dict[str, Any] | Iterable[tuple[str, Any]]) -> tuple[tuple[str, Any], ...]:
    items = params.items() if isinstance(params, dict) else params
    return tuple(sorted((str(k), _frozen(v)) for k, v in items))


@dataclass(frozen=True)
class Scene:
    """A scenario by factory name (:data:`SCENES`) and keyword parameters.

    Args:
        name: a key of :data:`SCENES`.
        **params: the factory's arguments (numbers, strings, tuples).

    Raises:
        ValueError: an unknown name.

    Example:
        >>> Scene("narrow", gap=0.1).key, len(Scene("field", seed=3).scenario().obstacles)
        ('narrow-gap0.1', 20)
    """

    name: str
    params: tuple[tuple[str, Any], ...] = ()

    def __init__(self, name: str, params: Iterable[tuple[str, Any]] | dict[str, Any] = (), **kwargs: Any) -> None:
        if name not in SCENES:
            raise ValueError(f"scene: must be one of {sorted(SCENES)}, got {name!r}")
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "params", _params({**dict(_params(params)), **kwargs}))

    @property
    def key(self) -> str:
        """``name`` then ``-<param><value>`` per parameter (``narrow-gap0.2``, ``field-seed3``); ``file-<stem>``."""
        if self.name == "file":
            return "file-" + os.path.splitext(os.path.basename(str(dict(self.params).get("path", ""))))[0]
        return self.name + "".join(f"-{k}{_text(v)}" for k, v in self.params)

    def scenario(self) -> Scenario:
        """The :class:`~torch_mppi_cbf.sim.scenarios.Scenario` (built afresh: scenes are cheap), for the model
        and limits of :data:`MODEL_PARAMS` when given."""
        params = dict(self.params)
        model = {k: params.pop(k) for k in MODEL_PARAMS if k in params}
        fields_ = {k: params.pop(k) for k in SCENARIO_PARAMS if k in params}
        scenario = SCENES[self.name](**params)
        if fields_:
            scenario = dataclasses.replace(scenario, **fields_)
        if not model:
            return scenario
        limits = {k: list(v) if isinstance(v, tuple) else v for k, v in model.items() if k != "dynamics"}
        return scenario.with_dynamics(model.get("dynamics", scenario.model), **limits)

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "params": dict(self.params), "key": self.key}


@dataclass(frozen=True)
class ControllerConfig:
    """A controller configuration: :func:`~torch_mppi_cbf.sim.runner.build_controller`'s arguments but the seed.

    Args:
        controller: a name of :data:`torch_mppi_cbf.sim.runner.CONTROLLERS`.
        samples: ``K``.
        horizon: ``T``.
        form: chance-constraint form (``"gaussian"`` or ``"paper"``; unused by MPPI).
        options: further controller options (a dict or ``(name, value)`` pairs), e.g. ``{"alpha": 2.0}``;
            ``disturbance_sigma=PLANT`` is the episode's disturbance.
        label: display name for tables and legends (default from the controller, form and options).

    Raises:
        ValueError: an unknown controller or a non-positive ``samples`` / ``horizon``.
    """

    controller: str
    samples: int
    horizon: int = 20
    form: str = "gaussian"
    options: tuple[tuple[str, Any], ...] = ()
    label: str = ""

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller: must be one of {sorted(CONTROLLERS)}, got {self.controller!r}")
        for name in ("samples", "horizon"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
        object.__setattr__(self, "options", _params(self.options))

    @property
    def key(self) -> str:
        """``mppi-cbf-gaussian_N50_T20`` (MPPI without the form), then ``_<option><value>`` per option."""
        ctrl = self.controller if self.controller == "mppi" else f"{self.controller}-{self.form}"
        opts = "".join(f"_{OPTION_KEYS.get(k, k.rstrip('_'))}{_text(v)}" for k, v in self.options)
        return f"{ctrl}_N{self.samples}_T{self.horizon}{opts}"

    @property
    def base_name(self) -> str:
        """``MPPI-CBF (paper)``: the label, or the controller's display name with its form."""
        if self.label:
            return self.label
        base = CONTROLLER_NAMES.get(self.controller, self.controller)
        return base if self.controller == "mppi" else f"{base} ({self.form})"

    @property
    def name(self) -> str:
        """Legend name: ``MPPI-CBF (paper), T=20``."""
        return f"{self.base_name}, T={self.horizon}"

    def replace(self, **changes: Any) -> ControllerConfig:
        """A copy with ``changes`` (e.g. ``samples=100``)."""
        return dataclasses.replace(self, **changes)

    @property
    def knows_disturbance(self) -> bool:
        """Some option is :data:`PLANT` (or ``"plant*<factor>"``)."""
        return any(_plant_factor(v) is not None for _, v in self.options)

    def resolved_options(self, disturbance: Sequence[float]) -> dict[str, Any]:
        """The options with :data:`PLANT` replaced by ``disturbance`` (a list per channel), and
        ``"plant*<factor>"`` by the disturbance times the factor."""
        out = {}
        for k, v in self.options:
            factor = _plant_factor(v)
            out[k] = ([factor * float(d) for d in disturbance] if factor is not None else
                      list(v) if isinstance(v, tuple) else v)
        return out

    def build(self, scenario, seed: int | None, disturbance: Sequence[float] = (0.0, 0.0), **extra: Any):
        """The controller for ``scenario`` (a :class:`~torch_mppi_cbf.sim.scenarios.Scenario`, or any object
        with ``dynamics()``, ``cost()`` and ``barrier()``, such as a batch of scenes), its generator seeded
        by ``seed``; ``extra`` options (e.g. ``num_envs``) are added to the configuration's."""
        return build_controller(self.controller, scenario, samples=self.samples, horizon=self.horizon,
                                form=self.form, seed=seed, **self.resolved_options(disturbance), **extra)

    def as_dict(self) -> dict[str, Any]:
        return {"controller": self.controller, "samples": self.samples, "horizon": self.horizon, "form": self.form,
                "options": {k: v for k, v in self.options}, "label": self.label, "key": self.key,
                "name": self.base_name}


@dataclass(frozen=True)
class Keep:
    """What an episode keeps beyond its scalar record (payloads of ``EpisodeRecord.data``).

    Attributes:
        trajectory: the executed states and running costs (``digits`` significant digits).
        positions: the executed positions only, ``digits`` significant digits (cheap enough for every episode).
        sample_steps: control steps whose sample rollouts to keep (single-robot episodes only).
        last_samples: also keep the last control call's rollouts if a ``sample_steps`` entry is not reached.
        tensorboard: TensorBoard root; a single-robot episode writes its per-step scalars to
            ``<root>/<key>/<seed>`` (``None``: none).
        diagnostics: per-step CBF diagnostics and the cause of a collision (batched episodes only; see
            :func:`~torch_mppi_cbf.experiments.episodes.run_batch`).
        digits: significant digits of the kept states, costs and positions (default 6; 17 keeps the float64
            values exactly).

    Raises:
        ValueError: ``digits`` not an integer in ``1 .. 17``.
    """

    trajectory: bool = False
    positions: bool = False
    sample_steps: tuple[int, ...] = ()
    last_samples: bool = False
    tensorboard: str | None = None
    diagnostics: bool = False
    digits: int = 6

    def __post_init__(self) -> None:
        d = self.digits
        if isinstance(d, bool) or not isinstance(d, int) or not 1 <= d <= 17:
            raise ValueError(f"digits: expected an integer in 1 .. 17, got {d!r}")

    def merge(self, other: Keep) -> Keep:
        """Everything either keeps (the more digits)."""
        return Keep(self.trajectory or other.trajectory, self.positions or other.positions,
                    tuple(sorted(set(self.sample_steps) | set(other.sample_steps))),
                    self.last_samples or other.last_samples, self.tensorboard or other.tensorboard,
                    self.diagnostics or other.diagnostics, max(self.digits, other.digits))


def _disturbance(value) -> float | tuple[float, ...]:
    vals = value if isinstance(value, (list, tuple)) else (value,)
    for v in vals:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ValueError(f"disturbance: expected finite numbers >= 0, got {value!r}")
    return tuple(float(v) for v in value) if isinstance(value, (list, tuple)) else float(value)


def _zero(d) -> bool:
    return d == 0.0 if isinstance(d, float) else not any(d)


@dataclass(frozen=True)
class Setup:
    """A scene, a controller configuration and a disturbance: what a table row aggregates over seeds.

    Attributes:
        scene: the scene.
        config: the controller configuration.
        disturbance: the plant's disturbance (std per control channel; a number for all channels).
    """

    scene: Scene
    config: ControllerConfig
    disturbance: float | tuple[float, ...] = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "disturbance", _disturbance(self.disturbance))

    @property
    def key(self) -> str:
        """``narrow-gap0.2_mppi_N10_T20`` (``_dist1`` appended when the disturbance is not zero)."""
        d = self.disturbance
        return f"{self.scene.key}_{self.config.key}" + ("" if _zero(d) else f"_dist{_text(d)}")

    def episode(self, seed: int, max_steps: int | None = None, keep: Keep | None = None) -> Episode:
        """The episode of this setup with ``seed``."""
        return Episode(self.scene, self.config, seed, self.disturbance, max_steps, keep or Keep())

    def as_dict(self) -> dict[str, Any]:
        d = self.disturbance
        return {"scene": self.scene.as_dict(), "config": self.config.as_dict(),
                "disturbance": list(d) if isinstance(d, tuple) else d, "key": self.key}


@dataclass(frozen=True)
class Episode:
    """One episode to run (see :class:`~torch_mppi_cbf.experiments.records.EpisodeRecord` for the seeds).

    Attributes:
        scene: the scene.
        config: the controller configuration.
        seed: the episode seed (controller generator; plant via ``plant_seed``).
        disturbance: the plant's disturbance (std per control channel; a number for all channels).
        max_steps: the step limit (``None``: the scenario's).
        keep: what to keep beyond the record.
    """

    scene: Scene
    config: ControllerConfig
    seed: int
    disturbance: float | tuple[float, ...] = 0.0
    max_steps: int | None = None
    keep: Keep = field(default_factory=Keep)

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"seed: expected an int, got {self.seed!r}")
        object.__setattr__(self, "disturbance", _disturbance(self.disturbance))
        if self.max_steps is not None and (isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int)
                                           or self.max_steps < 1):
            raise ValueError(f"max_steps: expected a positive integer or None, got {self.max_steps!r}")

    @property
    def setup(self) -> Setup:
        """The episode's :class:`Setup` (scene, configuration, disturbance)."""
        return Setup(self.scene, self.config, self.disturbance)

    @property
    def setup_key(self) -> str:
        """:attr:`Setup.key` of the episode's setup."""
        return self.setup.key

    def scenario(self) -> Scenario:
        """The scene's scenario with this episode's disturbance."""
        return dataclasses.replace(self.scene.scenario(), disturbance=self.disturbance)

    def steps(self, scenario: Scenario | None = None) -> int:
        """The step limit (``max_steps``, else the scenario's)."""
        if self.max_steps is not None:
            return self.max_steps
        return (scenario or self.scene.scenario()).max_steps

    @property
    def ident(self) -> tuple[str, int, int]:
        """``(setup_key, seed, step limit)``, as :attr:`EpisodeRecord.ident`."""
        return (self.setup_key, self.seed, self.steps())

    def replace(self, **changes: Any) -> Episode:
        return dataclasses.replace(self, **changes)


def cases(scenes: Iterable[Scene], seeds: Iterable[int]) -> list[tuple[Scene, int]]:
    """Every scene with every seed."""
    return list(itertools.product(scenes, seeds))


def field_cases(count: int, first: int = 0, **overrides: Any) -> list[tuple[Scene, int]]:
    """``count`` cluttered fields ``first .. first + count - 1``, field ``i`` run with seed ``i``."""
    return [(Scene("field", seed=i, **overrides), i) for i in range(first, first + count)]


@dataclass(frozen=True)
class Grid:
    """A sweep declared as a grid: configurations x disturbances x cases.

    Attributes:
        configs: the controller configurations.
        cases: ``(scene, seed)`` pairs (:func:`cases`, :func:`field_cases`).
        disturbances: plant disturbances (std per control channel).
        max_steps: the step limit (``None``: each scenario's).
        keep: what every episode keeps.
    """

    configs: Sequence[ControllerConfig]
    cases: Sequence[tuple[Scene, int]]
    disturbances: Sequence[float] = (0.0,)
    max_steps: int | None = None
    keep: Keep = field(default_factory=Keep)

    def episodes(self) -> list[Episode]:
        """The episodes, configuration-major (then disturbance, then case)."""
        return [Episode(scene, cfg, seed, d, self.max_steps, self.keep)
                for cfg in self.configs for d in self.disturbances for scene, seed in self.cases]

    def __len__(self) -> int:
        return len(self.configs) * len(self.disturbances) * len(self.cases)
