r"""The JSON Schema of a scenario file, generated from the code's definitions.

:func:`scenario_schema` builds it from :class:`~torch_mppi_cbf.sim.scenarios.Scenario` (its fields, defaults
and the descriptions of its docstring's ``Attributes``), the obstacle records (their fields and checks), the
models of :data:`~torch_mppi_cbf.dynamics.MODELS` (their keyword parameters) and the controller options of
:data:`~torch_mppi_cbf.controllers.options.OPTIONS` a scenario holds
(:func:`~torch_mppi_cbf.sim.scenarios.controller_fields`: types, bounds, choices, descriptions). The package
ships it as ``scenario.schema.json`` next to this module (:data:`SCHEMA_PATH`, :func:`load_schema`;
``torch-mppi-cbf run --print-schema`` prints it); ``python scripts/write_scenario_schema.py --write``
regenerates it, and a test fails while the file and :func:`scenario_schema` differ.

The schema states the structure (keys, types, lengths, bounds, choices); :meth:`Scenario.from_dict
<torch_mppi_cbf.sim.scenarios.Scenario.from_dict>` checks what it cannot: the start's length against the
model's state dimension, ``u_min <= u_max``, a non-zero wall normal, a positive definite ``noise_sigma``, a
goal outside the obstacles, the relations between controller options.

Example:
    >>> schema = scenario_schema()
    >>> schema["required"], schema["properties"]["controller"]["properties"]["condition"]["enum"]
    (['start', 'goal', 'obstacles'], ['continuous', 'discrete', 'hocbf'])
"""

from __future__ import annotations

import inspect
import json
import re
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Any

__all__ = ["SCHEMA_PATH", "load_schema", "scenario_schema", "schema_text", "write_schema"]

SCHEMA_PATH = Path(__file__).with_name("scenario.schema.json")
"""The schema file of the package (package data)."""

_NUMBER = {"type": "number"}
_PAIR = {"type": "array", "items": _NUMBER, "minItems": 2, "maxItems": 2}


def _attributes(doc: str) -> dict[str, str]:
    """The ``Attributes:`` entries of a Google-style docstring, ``{name: text}`` (``a, b: text`` gives both)."""
    section = doc.split("Attributes:", 1)[1]
    section = re.split(r"\n\s*\n\s*(?:Sequences|Raises|Example)", section, maxsplit=1)[0]
    out: dict[str, str] = {}
    for match in re.finditer(r"^ {8}([\w, ]+): (.*?)(?=^ {8}[\w, ]+: |\Z)", section, flags=re.M | re.S):
        text = " ".join(match.group(2).split())
        for name in match.group(1).split(","):
            out[name.strip()] = text
    return out


def _obstacle_field(check) -> dict[str, Any]:
    from . import scenarios as sc

    pos_pair = {"type": "array", "items": {"type": "number", "exclusiveMinimum": 0}, "minItems": 2, "maxItems": 2}
    return {
        sc._point: _PAIR,
        sc._normal: {**_PAIR, "description": "non-zero"},
        sc._radius: {"type": "number", "exclusiveMinimum": 0},
        sc._extents: pos_pair,
        sc._number: _NUMBER,
        sc._velocity: {"anyOf": [_PAIR, {"type": "null"}], "description": "constant velocity (m/s); null: static"},
    }[check]


def _obstacles() -> dict[str, Any]:
    from .scenarios import Obstacle, _TYPES

    kinds = []
    for kind, cls in _TYPES.items():
        props = {"type": {"const": kind}} | {name: _obstacle_field(check) for name, check in cls._CHECKS.items()}
        required = ["type"] + [f.name for f in fields(cls) if f.default is MISSING]
        summary = " ".join((cls.__doc__ or "").split("\n\n")[0].split())
        kinds.append({"type": "object", "description": summary, "properties": props, "required": required,
                      "additionalProperties": False})
    circle = {"type": "array", "items": _NUMBER, "minItems": 3, "maxItems": 3,
              "description": "[x, y, r]: a static circle of radius r > 0"}
    doc = " ".join((Obstacle.__doc__ or "").split("\n\n")[0].split())
    return {"type": "array", "minItems": 1, "items": {"anyOf": [circle, *kinds]}, "description": doc}


def _parameter(default) -> dict[str, Any]:
    if isinstance(default, bool):
        return {"type": "boolean", "default": default}
    return {"type": "number", "exclusiveMinimum": 0, "default": default}


def _dynamics() -> dict[str, Any]:
    from ..dynamics import MODELS

    names = list(MODELS)
    objects = []
    for name, cls in MODELS.items():
        params = {p.name: _parameter(p.default) for p in inspect.signature(cls).parameters.values() if p.name != "dt"}
        if params:
            objects.append({"type": "object", "properties": {"type": {"const": name}} | params, "required": ["type"],
                            "additionalProperties": False})
    return {"anyOf": [{"enum": names}, *objects]}


def _option(option) -> dict[str, Any]:
    """One controller option as JSON Schema (the JSON-valued kinds of its declaration)."""
    variants: list[dict[str, Any]] = []
    bounds = {key: value for key, value in (("exclusiveMinimum", option.gt), ("minimum", option.ge),
                                            ("exclusiveMaximum", option.lt), ("maximum", option.le)) if value is not None}
    for kind in option.types:
        if kind == "int":
            variants.append({"type": "integer", **bounds})
        elif kind == "float":
            variants.append({"type": "number", **bounds})
        elif kind == "bool":
            variants.append({"type": "boolean"})
        elif kind == "str":
            variants.append({"enum": list(option.choices)})
        elif kind == "vector":
            variants += [_NUMBER, {"type": "array", "items": _NUMBER}]
        elif kind == "matrix":
            variants.append({"type": "array", "items": {"type": "array", "items": _NUMBER}})
    if option.nullable:
        variants.append({"type": "null"})
    out = variants[0] if len(variants) == 1 else {"anyOf": variants}
    doc = " ".join(option.doc.split())
    return {**out, "description": f"{doc} Default {json.dumps(option.default)}."}


def _footprint() -> dict[str, Any]:
    """The ``footprint`` field: null or one of the body shapes."""
    positive = {"type": "number", "exclusiveMinimum": 0}
    shape = lambda kind, props, required: {"type": "object", "additionalProperties": False, "required": ["type", *required],  # noqa: E731
                                            "properties": {"type": {"const": kind}, **props}}
    return {"anyOf": [
        {"type": "null"},
        shape("circle", {"radius": positive}, ["radius"]),
        shape("rectangle", {"length": positive, "width": positive, "discs": {"type": "integer", "minimum": 1}, "center": _PAIR},
              ["length", "width"]),
        shape("discs", {"offsets": {"type": "array", "items": _PAIR, "minItems": 1},
                        "radii": {"type": "array", "items": positive, "minItems": 1}}, ["offsets", "radii"]),
    ]}  # fmt: skip


def _goal_distance() -> dict[str, Any]:
    """The ``goal_distance`` field: a kind's name or a geodesic object with its grid parameters."""
    return {"anyOf": [
        {"enum": ["euclidean", "geodesic"]},
        {"type": "object", "additionalProperties": False, "required": ["type"],
         "properties": {"type": {"const": "geodesic"}, "resolution": {"type": "number", "exclusiveMinimum": 0},
                        "clearance": {"type": "number", "minimum": 0},
                        "obstacle_weight": {"type": "number", "minimum": 1}, "padding": {"type": "number", "minimum": 0}}},
        {"type": "object", "additionalProperties": False, "required": ["type"], "properties": {"type": {"const": "euclidean"}}},
    ]}  # fmt: skip


def scenario_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a scenario file (module docstring)."""
    from ..controllers.options import OPTIONS
    from ..dynamics import MODELS
    from .scenarios import Scenario, controller_fields

    docs = _attributes(Scenario.__doc__ or "")
    dims = sorted({MODELS[name](**kw).state_dim for name in MODELS for kw in ({}, {"speed_state": True})
                   if not kw or "speed_state" in inspect.signature(MODELS[name]).parameters})
    limit = {"anyOf": [{"type": "null"}, {"type": "array", "items": {"anyOf": [_NUMBER, {"type": "null"}]}}]}
    props: dict[str, Any] = {
        "start": {"type": "array", "items": _NUMBER, "minItems": dims[0], "maxItems": dims[-1]},
        "goal": _PAIR,
        "obstacles": _obstacles(),
        "v_des": {"type": "number", "minimum": 0},
        "dt": {"type": "number", "exclusiveMinimum": 0},
        "goal_tolerance": {"type": "number", "exclusiveMinimum": 0},
        "max_steps": {"type": "integer", "minimum": 1},
        "disturbance": {"anyOf": [{"type": "number", "minimum": 0},
                                  {"type": "array", "items": {"type": "number", "minimum": 0}}]},
        "dynamics": _dynamics(),
        "u_min": limit,
        "u_max": limit,
        "arrive_radius": {"type": "number", "minimum": 0},
        "cost_scale": {"type": "number", "exclusiveMinimum": 0},
        "controller": {"type": "object", "additionalProperties": False,
                       "properties": {name: _option(OPTIONS[name]) for name in controller_fields()}},
        "footprint": _footprint(),
        "goal_distance": _goal_distance(),
    }
    defaults = {f.name: f.default for f in fields(Scenario) if f.default is not MISSING}
    for f in fields(Scenario):
        key = "dynamics" if f.name == "model" else f.name
        entry = props[key]
        if f.name in defaults:
            value = defaults[f.name]
            entry["default"] = {} if f.name == "controller" else value
        if f.name in docs and "description" not in entry:
            entry["description"] = docs[f.name]
    assert list(props) == Scenario.field_names(), "every field of Scenario has an entry"
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "torch_mppi_cbf scenario",
        "description": "A scenario file of torch_mppi_cbf (Scenario.from_json; docs/scenarios.md). Generated by "
                       "torch_mppi_cbf.sim.schema.scenario_schema.",
        "type": "object",
        "properties": props,
        "required": [f.name for f in fields(Scenario) if f.default is MISSING],
        "additionalProperties": False,
    }


def schema_text() -> str:
    """:func:`scenario_schema` as the text of :data:`SCHEMA_PATH` (indented JSON and a newline)."""
    return json.dumps(scenario_schema(), indent=2) + "\n"


def write_schema(path: str | Path = SCHEMA_PATH) -> bool:
    """Write :func:`schema_text` to ``path``; whether the file changed."""
    path = Path(path)
    text = schema_text()
    if path.exists() and path.read_text(encoding="utf-8") == text:
        return False
    path.write_text(text, encoding="utf-8")
    return True


def load_schema() -> dict[str, Any]:
    """The schema file shipped with the package (:data:`SCHEMA_PATH`)."""
    from importlib.resources import files

    return json.loads(files("torch_mppi_cbf.sim").joinpath("scenario.schema.json").read_text(encoding="utf-8"))
