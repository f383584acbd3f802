"""A validator for the subset of JSON Schema (draft 2020-12) that ``scenario.schema.json`` uses.

``jsonschema`` is not among the package's dependencies; the tests validate documents with :func:`errors`,
which implements exactly the keywords of :data:`KEYWORDS` (and refuses a schema with any other, so a keyword
the generator starts to use cannot be silently ignored): ``type``, ``enum``, ``const``, ``properties``,
``required``, ``additionalProperties``, ``items``, ``minItems``, ``maxItems``, ``minimum``, ``maximum``,
``exclusiveMinimum``, ``exclusiveMaximum``, ``anyOf``, and the annotations ``$schema``, ``title``,
``description``, ``default``.
"""

from __future__ import annotations

import math
from typing import Any

KEYWORDS = frozenset({
    "type", "enum", "const", "properties", "required", "additionalProperties", "items", "minItems", "maxItems",
    "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "anyOf",
    "$schema", "title", "description", "default",
})  # fmt: skip


def _is(kind: str, value: Any) -> bool:
    if kind == "object":
        return isinstance(value, dict)
    if kind == "array":
        return isinstance(value, list)
    if kind == "string":
        return isinstance(value, str)
    if kind == "boolean":
        return isinstance(value, bool)
    if kind == "null":
        return value is None
    if kind == "integer":
        return isinstance(value, int) and not isinstance(value, bool) or (isinstance(value, float) and value.is_integer())
    if kind == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    raise ValueError(f"type: unknown JSON type {kind!r}")


def check_keywords(schema: Any, path: str = "#") -> None:
    """A ``ValueError`` naming the place of the first keyword outside :data:`KEYWORDS`."""
    if isinstance(schema, dict):
        unknown = sorted(set(schema) - KEYWORDS)
        if unknown:
            raise ValueError(f"{path}: unsupported keyword(s) {unknown}")
        for key in ("items", "additionalProperties"):
            if isinstance(schema.get(key), dict):
                check_keywords(schema[key], f"{path}/{key}")
        for name, sub in schema.get("properties", {}).items():
            check_keywords(sub, f"{path}/properties/{name}")
        for i, sub in enumerate(schema.get("anyOf", ())):
            check_keywords(sub, f"{path}/anyOf/{i}")


def errors(value: Any, schema: dict, path: str = "$") -> list[str]:
    """The violations of ``schema`` by ``value`` (empty: valid), each naming its place (``$.controller.alpha``)."""
    out: list[str] = []
    if "type" in schema:
        kinds = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_is(k, value) for k in kinds):
            return [f"{path}: expected {' or '.join(kinds)}, got {value!r}"]
    if "const" in schema and value != schema["const"]:
        out.append(f"{path}: expected {schema['const']!r}, got {value!r}")
    if "enum" in schema and not any(value == e and type(value) is type(e) for e in schema["enum"]):
        out.append(f"{path}: expected one of {schema['enum']}, got {value!r}")
    if _is("number", value):
        for key, ok in (("minimum", lambda b: value >= b), ("maximum", lambda b: value <= b),
                        ("exclusiveMinimum", lambda b: value > b), ("exclusiveMaximum", lambda b: value < b)):
            if key in schema and not ok(schema[key]):
                out.append(f"{path}: {key} {schema[key]}, got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            out.append(f"{path}: not a JSON number: {value!r}")
    if isinstance(value, list):
        if "minItems" in schema and len(value) < schema["minItems"]:
            out.append(f"{path}: expected at least {schema['minItems']} items, got {len(value)}")
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            out.append(f"{path}: expected at most {schema['maxItems']} items, got {len(value)}")
        if "items" in schema:
            for i, item in enumerate(value):
                out += errors(item, schema["items"], f"{path}[{i}]")
    if isinstance(value, dict):
        props = schema.get("properties", {})
        for name in schema.get("required", ()):
            if name not in value:
                out.append(f"{path}.{name}: missing")
        for name, item in value.items():
            if name in props:
                out += errors(item, props[name], f"{path}.{name}")
            elif schema.get("additionalProperties") is False:
                out.append(f"{path}.{name}: not allowed")
            elif isinstance(schema.get("additionalProperties"), dict):
                out += errors(item, schema["additionalProperties"], f"{path}.{name}")
    if "anyOf" in schema:
        branches = [errors(value, sub, path) for sub in schema["anyOf"]]
        if all(branches):
            out.append(f"{path}: matches none of {len(branches)} alternatives ({min(branches, key=len)[0]})")
    return out
