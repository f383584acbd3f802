"""How the library calls user code: the arguments a barrier, cost or model method receives, checked once.

The library calls a barrier as ``barrier(x, t)``, a cost as ``cost(x, u, dynamics)`` and a model as
``dynamics.step(x, u)``, ``dynamics.f(x)``, ``dynamics.G(x)``. User code written with fewer arguments
(a time-invariant barrier ``forward(self, x)``, a cost ``forward(self, x, u)``) is adapted when its class
is defined or its object built: the adapted call passes only the arguments the code takes. Code that needs
more arguments than the library passes is refused at construction, with a ``ValueError`` that says what
signature to write. :func:`arity` reads a signature once (never in a hot path).
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass

__all__ = ["Arity", "arity", "describe"]

_POSITIONAL = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)


@dataclass(frozen=True)
class Arity:
    """The positional arguments a callable takes.

    Attributes:
        required: positional arguments without a default.
        most: the most positional arguments it takes (``inf`` with ``*args``).
        keywords: names of its keyword-only arguments with a default (``t`` given by keyword).
        required_keywords: names of its keyword-only arguments without a default (never passed: refused).
    """

    required: int
    most: float
    keywords: frozenset[str]
    required_keywords: frozenset[str]

    def takes(self, count: int) -> bool:
        """``count`` positional arguments are accepted (and no required keyword is left)."""
        return self.required <= count <= self.most and not self.required_keywords


def arity(fn, *, unbound: bool = False) -> Arity | None:
    """The :class:`Arity` of ``fn`` (without ``self`` where ``unbound``: a function defined in a class body);
    ``None`` where Python gives no signature (some builtins): then it is called as documented."""
    try:
        params = list(inspect.signature(fn).parameters.values())
    except (TypeError, ValueError):
        return None
    if unbound:
        params = params[1:]
    pos = [p for p in params if p.kind in _POSITIONAL]
    most = math.inf if any(p.kind is inspect.Parameter.VAR_POSITIONAL for p in params) else len(pos)
    kw = [p for p in params if p.kind is inspect.Parameter.KEYWORD_ONLY]
    return Arity(
        required=sum(p.default is p.empty for p in pos),
        most=most,
        keywords=frozenset(p.name for p in kw if p.default is not p.empty),
        required_keywords=frozenset(p.name for p in kw if p.default is p.empty),
    )


def describe(fn, name: str) -> str:
    """``name`` with ``fn``'s signature, e.g. ``"MyBarrier.forward(self, x, t, s)"``, for error messages."""
    try:
        return f"{name}{inspect.signature(fn)}"
    except (TypeError, ValueError):
        return name
