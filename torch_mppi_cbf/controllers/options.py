r"""The controllers' options, declared once (:data:`OPTIONS`), their validation and docs; the memory budget.

Each :class:`Option` records an option's name, default, accepted types and values (choices, bounds), a
description, and the controller classes that accept and use it. Derived from the table:

* the ``__init__`` signatures of the controllers list the options :func:`options_for` gives their class,
  with the same defaults (written out in source, so ``help()``, ``inspect.signature`` and an IDE show them;
  a test holds each signature to the table);
* :func:`check` validates a value against its declaration, with a ``ValueError`` naming the option;
* :func:`reject_unknown` refuses a keyword the table does not give the class, listing the valid ones;
* :func:`args_section` is the ``Args`` section of a controller's docstring, written into the source by
  :func:`write_docstrings` (``python scripts/write_option_docs.py``), so ``help()`` and an IDE
  show the same text; a test holds the source to the table.

The table carries what a JSON Schema of the options needs: the types (:data:`TYPES`), default, choices,
bounds (``gt``, ``ge``, ``lt``, ``le``), whether ``None`` is accepted, and the description. The
tensor-valued options (``noise_sigma``, ``u_min``, ``u_max``, ``u_init``, ``disturbance_sigma``) are converted
where the control dimension ``m`` is known (:func:`noise_covariance`, :func:`initial_control`,
:func:`action_limits`, :func:`disturbance_factor`); relations between options (``seed`` or ``generator``,
``alpha2`` only with ``condition="hocbf"``, ``u_init`` within the limits, ``compile`` needs the native
backend) are checked by the constructors.

:class:`MemoryBudget` is the part of :class:`~torch_mppi_cbf.controllers.base.SamplingController` that sizes a
control step (:meth:`MemoryBudget.memory_estimate`) against the memory the device has (:func:`available_memory`)
and refuses, at construction and on the first call, a step that cannot fit.
"""

from __future__ import annotations

import math
import os
import re
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Union

import torch
from torch import nn

from ..cbf.barriers import Barrier, check_time_use
from ..cbf.conditions import CONDITIONS, GAIN_MAX
from ..costs import as_cost
from ..dynamics import ControlAffineDynamics
from ..solver.safe_distribution import BACKENDS, DEFAULT_BACKEND, FORMS

__all__ = [
    "ARGUMENTS",
    "DEFAULT_ALPHA",
    "DEFAULT_ALPHA_DT",
    "DEFAULT_GAMMA",
    "DEFAULT_LAMBDA",
    "OPTIONS",
    "TYPES",
    "MemoryBudget",
    "Option",
    "available_memory",
    "check",
    "args_section",
    "options_for",
    "reject_unknown",
    "source_docstring",
    "with_args_section",
    "write_docstrings",
]

# Chosen by measurement with scripts/tune_alpha.py (table in docs/controllers.md, "Defaults chosen by measurement").
DEFAULT_ALPHA_DT = 0.5
"""``alpha = None`` with a first-order condition (``"continuous"``, ``"discrete"``): ``alpha = DEFAULT_ALPHA_DT / dt``,
so that ``alpha dt = 0.5``: the condition lets the barrier's margin at most halve per Euler step
(``h_{k+1} >= (1 - alpha dt) h_k`` to first order), whatever the model's time step."""
DEFAULT_ALPHA = 5.0
"""``alpha = None`` with ``condition="hocbf"`` (both gains), and ``alpha2``'s default beside a module ``alpha``."""
DEFAULT_LAMBDA = 1.0
DEFAULT_GAMMA = 0.3
EXPLORE_MARGIN = 1.05
DEFAULT_SPREAD_FLOOR = 0.3
"""``spread_floor`` of ``objective="floor"`` when not given (``docs/solver.md``, "The floor objective")."""
"""``spread_weight = EXPLORE_MARGIN c sqrt(m)`` by default: strictly above the weight that keeps every one-row
program's spread (:mod:`torch_mppi_cbf.solver.safe_distribution`)."""

TensorLike = Union[torch.Tensor, float, Sequence[float], Sequence[Sequence[float]]]
"""A tensor option's value: a tensor, or numbers (nested lists) that ``torch.as_tensor`` takes."""

TYPES = MappingProxyType({
    "int": "an int (not a bool)",
    "float": "a finite real number (an int or a float, not a bool)",
    "bool": "True or False",
    "str": "one of the option's choices",
    "vector": "(m,) numbers, one per control channel (a list or a tensor)",
    "matrix": "an (m, m) matrix (nested lists or a tensor)",
    "module": "a torch.nn.Module",
    "callable": "a function (any callable that is not a module)",
    "generator": "a torch.Generator",
})  # fmt: skip
"""The kinds of value an option accepts (:attr:`Option.types`)."""

_PHRASES = {"bool": "a bool", "vector": "(m,) numbers", "matrix": "an (m, m) matrix", "module": "an nn.Module",
            "callable": "a function", "generator": "a torch.Generator"}  # fmt: skip
ALL = ("SamplingController",)
"""Accepted or used by every controller (the base class and its subclasses)."""
CBF = ("ShieldedMPPI", "MPPICBF", "FilteredMPPI")
"""The controllers that impose the CBF condition (MPPI only penalises collisions)."""


def _is_real(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _alternatives(parts: list[str]) -> str:
    return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " or " + parts[-1]


@dataclass(frozen=True)
class Option:
    """One controller option.

    Attributes:
        name: the keyword.
        default: the value the signatures give it (``None``: the meaning ``doc`` states).
        types: the kinds of value accepted, keys of :data:`TYPES`.
        doc: what it does (one paragraph, without the default: the docs add it).
        choices: the valid strings (with ``"str"`` in ``types``).
        gt, ge, lt, le: bounds of an ``"int"`` or ``"float"`` value (``>``, ``>=``, ``<``, ``<=``).
        nullable: ``None`` is accepted.
        classes: names of the controller classes that accept it (with their subclasses).
        used_by: names of the classes whose behaviour it changes (with their subclasses); the others accept
            it so that every controller is built from the same options.
        expected: the error message's description of a valid value, where it is not :attr:`expects`.
    """

    name: str
    default: Any
    types: tuple[str, ...]
    doc: str
    choices: tuple[str, ...] = ()
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    nullable: bool = False
    classes: tuple[str, ...] = ALL
    used_by: tuple[str, ...] = ALL
    expected: str = ""

    def __post_init__(self) -> None:
        if not self.types or set(self.types) - set(TYPES):
            raise ValueError(f"types: expected kinds from {sorted(TYPES)}, got {self.types!r}")
        if ("str" in self.types) != bool(self.choices):
            raise ValueError(f"choices: expected choices exactly for a 'str' option, got {self.choices!r}")
        if self.default is None and not self.nullable:
            raise ValueError(f"default: {self.name!r} has the default None but does not accept None")

    @property
    def expects(self) -> str:
        """A valid value in words: ``"a positive int or None"``, ``"a float in (0, 1]"``, ``"'gaussian' or 'paper'"``."""
        parts = []
        for kind in self.types:
            if kind == "int":
                low = self.ge if self.ge is not None else None if self.gt is None else self.gt + 1
                parts.append("an int" if low is None else "a positive int" if low == 1 else f"an int >= {low:g}")
            elif kind == "float":
                parts.append(self._float_phrase())
            elif kind != "str":
                parts.append(_PHRASES[kind])
        if self.nullable:
            parts.append("None")
        parts += [repr(c) for c in self.choices]
        return _alternatives(parts)

    def _float_phrase(self) -> str:
        low = (">", self.gt) if self.gt is not None else (">=", self.ge) if self.ge is not None else None
        high = ("<", self.lt) if self.lt is not None else ("<=", self.le) if self.le is not None else None
        if low and high:
            return f"a float in {'(' if low[0] == '>' else '['}{low[1]:g}, {high[1]:g}{')' if high[0] == '<' else ']'}"
        bound = low or high
        return "a finite float" if bound is None else f"a finite float {bound[0]} {bound[1]:g}"

    def _in_range(self, value) -> bool:
        return ((self.gt is None or value > self.gt) and (self.ge is None or value >= self.ge)
                and (self.lt is None or value < self.lt) and (self.le is None or value <= self.le))  # fmt: skip

    def check(self, value):
        """``value``, unchanged, if the declaration accepts it; else a ``ValueError`` naming the option.

        For the options whose values are Python scalars, strings, modules or generators; the tensor
        options (``"vector"``, ``"matrix"``) are converted by :func:`noise_covariance`, :func:`initial_control`,
        :func:`action_limits` and :func:`disturbance_factor`, which know ``m``.
        """
        if {"vector", "matrix"} & set(self.types):
            raise TypeError(f"{self.name}: a tensor option, converted by its own function")
        kinds = self.types
        if (
            (value is None and self.nullable)
            or ("module" in kinds and isinstance(value, nn.Module))
            or ("callable" in kinds and callable(value) and not isinstance(value, (type, torch.Tensor)))
            or ("generator" in kinds and isinstance(value, torch.Generator))
            or ("bool" in kinds and isinstance(value, bool))
            or ("int" in kinds and isinstance(value, int) and not isinstance(value, bool) and self._in_range(value))
            or ("float" in kinds and _is_real(value) and self._in_range(value))
            or ("str" in kinds and isinstance(value, str) and value in self.choices)
        ):
            return value
        if kinds == ("str",):
            raise ValueError(f"{self.name}: must be one of {sorted(self.choices)}, got {value!r}")
        got = type(value).__name__ if set(kinds) <= {"module", "callable", "generator"} else repr(value)
        raise ValueError(f"{self.name}: expected {self.expected or self.expects}, got {got}")

    def accepted_by(self, cls: type) -> bool:
        """``cls`` (a controller class) takes this option."""
        return any(k.__name__ in self.classes for k in cls.__mro__)

    def used_by_class(self, cls: type) -> bool:
        """``cls`` (a controller class) uses this option (the others accept and ignore it)."""
        return any(k.__name__ in self.used_by for k in cls.__mro__)


_GAIN = f"a finite float > 0 and < {GAIN_MAX:g}"

_DECLARED = (
    Option("num_samples", 100, ("int",), "``K``, the sampled control sequences per environment and call.", ge=1),
    Option("horizon", 20, ("int",), "``T``, the horizon steps of every sample.", ge=1),
    Option("lambda_", DEFAULT_LAMBDA, ("float", "str"), "temperature ``lambda > 0`` of the update law, eq. "
           "``discrete_update_law``; ``\"auto\"``: chosen at every call, per environment, so that the weights' effective "
           "sample size is ``target_ess K`` (:func:`~torch_mppi_cbf.controllers.base.auto_temperature`; not "
           "differentiated).", gt=0, choices=("auto",), expected="a finite float > 0 or 'auto'"),
    Option("target_ess", 0.1, ("float",), "with ``lambda_=\"auto\"``: the effective sample size the temperature aims at, "
           "as a share of ``K``.", gt=0, le=1),
    Option("noise_sigma", None, ("matrix",), "``(m, m)`` covariance ``Sigma_0`` of the perturbations (symmetric positive "
           "definite); ``None``: the identity (paper).", nullable=True),
    Option("noise_correlation", 0.0, ("float",), "``beta in [0, 1)``: the perturbations' correlation between consecutive "
           "horizon steps; each sample's step ``k >= 1`` is drawn from ``N(u_k + beta delta u_{k-1}, (1 - beta^2) Sigma_0)`` "
           "given its previous perturbation ``delta u_{k-1}`` (after the safety and the limits), an AR(1) process whose "
           "steps have the marginal ``N(u_k, Sigma_0)`` without them; the safe-distribution program, the filter's margin "
           "and the update see that conditional distribution. ``0``: independent steps (the paper).", ge=0, lt=1),
    Option("delta", 0.002, ("float",), "violation probability; the default ``c`` is ``Phi^{-1}(1 - delta)``.", gt=0, lt=0.5,
           used_by=CBF),
    Option("alpha", None, ("float", "module"), "class-K gain, ``alpha(h) = alpha h``: a float (learnable, "
           "log-parametrised, :attr:`log_alpha`), or an ``nn.Module`` ``k(h, x) -> (..., J)`` returning a positive gain per "
           "row (``alpha(h) = k(h, x) h``, learnable with the module's parameters, :attr:`alpha_net`). For "
           "``condition=\"hocbf\"`` the gain of ``psi_1 = dh/dt + L_f h + alpha h``. ``None``: ``DEFAULT_ALPHA_DT / dt`` "
           "(``alpha dt = 0.5``: the margin at most halves per Euler step; 10 at the paper's ``dt = 0.05``), "
           "``DEFAULT_ALPHA`` (5) with ``condition=\"hocbf\"``.", gt=0, lt=GAIN_MAX, nullable=True, used_by=CBF,
           expected=_GAIN),
    Option("alpha2", None, ("float", "module"), "the second gain of ``condition=\"hocbf\"`` (``L_f psi_1 + L_g psi_1 u >= "
           "-alpha2 psi_1``), a float or a module like ``alpha``; ``None``: ``alpha``'s float value (``DEFAULT_ALPHA`` "
           "for a module ``alpha``). Only with ``condition=\"hocbf\"``.", gt=0, lt=GAIN_MAX, nullable=True, used_by=CBF,
           expected=_GAIN),
    Option("c", None, ("float",), "trust-region constant (learnable, log-parametrised, :attr:`log_c`); ``None``: "
           "``Phi^{-1}(1 - delta)``.", gt=0, lt=GAIN_MAX, nullable=True, used_by=CBF, expected=_GAIN),
    Option("gamma", DEFAULT_GAMMA, ("float",), "decay ``gamma in (0, 1]`` of ``condition=\"discrete\"``.", gt=0, le=1,
           used_by=CBF),
    Option("form", "gaussian", ("str",), "the chance constraint, ``c ||P^T a||`` (``\"gaussian\"``) or ``c ||P^T a||^2`` "
           "(``\"paper\"``), see :mod:`torch_mppi_cbf.solver.safe_distribution`.", choices=FORMS, used_by=CBF),
    Option("backend", DEFAULT_BACKEND, ("str",), "the safe-distribution solver: ``\"native\"`` (batched torch) or "
           "``\"cvxpylayers\"`` (SCS).", choices=BACKENDS, used_by=("MPPICBF",)),
    Option("condition", "continuous", ("str",), "the CBF condition: ``\"continuous\"`` (the paper's ``dh/dt + L_f h + L_g h "
           "v >= -alpha h``), ``\"discrete\"`` (``h(x_{t+1}) >= (1 - gamma) h(x_t)`` linearised around the nominal next "
           "state) or ``\"hocbf\"`` (relative degree two, :func:`~torch_mppi_cbf.cbf.conditions.hocbf_rows`).",
           choices=CONDITIONS, used_by=CBF),
    Option("u_min", None, ("vector",), "``(m,)`` lower action limits (a number: every channel; ``-inf``: none on a "
           "channel); ``None``: no limits. MPPI clamps the sampled and returned controls; the shield adds the limits "
           "to its QP; MPPI-CBF clamps its samples (``limits=\"saturate\"``) or adds them as rows of its program "
           "(``limits=\"rows\"``); the returned action always respects them.", nullable=True),
    Option("u_max", None, ("vector",), "``(m,)`` upper action limits (a number: every channel; ``inf``: none on a "
           "channel); ``None``: no limits. Used as ``u_min``.", nullable=True),
    Option("disturbance_sigma", None, ("vector", "matrix"), "``(m,)`` standard deviations (``>= 0``) or an ``(m, m)`` "
           "factor ``L`` of a disturbance ``w = L eps`` on the applied control (the executed plant's): the shield's QP, "
           "MPPI-CBF's program and action filter and FilteredMPPI's rows carry its chance margin; ``None``: none.",
           nullable=True, used_by=CBF),
    Option("collision_penalty", None, ("float",), "weight of the indicator ``1[min_j h_j(x) < 0]`` added to the running "
           "cost; ``None``: the controller's default (``1e4`` for MPPI, the shield and FilteredMPPI, ``0`` for MPPI-CBF).",
           ge=0, nullable=True, expected="a finite float >= 0"),
    Option("slack_penalty", 1e4, ("float",), "rho, the weight of the slack in the safe-distribution program.", gt=0,
           used_by=("MPPICBF",)),
    Option("u_init", None, ("vector",), "``(m,)`` control appended to the shifted nominal sequence, within the action "
           "limits; ``None``: zeros.", nullable=True),
    Option("detach_nominal", True, ("bool",), "detach the nominal sequence between calls, so each call's graph (action "
           "w.r.t. ``alpha``, ``c``) is independent of the previous ones. With False the graph spans calls "
           "(backpropagation through the closed loop): backpropagate once over the window, or call :meth:`detach_` "
           "after each backward."),
    Option("seed", None, ("int",), "seed of the controller's own generator (reproducible runs); ``None``: a random one.",
           nullable=True),
    Option("generator", None, ("generator",), "a ``torch.Generator`` to draw from instead of a seeded one (exclusive with "
           "``seed``).", nullable=True),
    Option("num_envs", None, ("int",), "fix the batch ``E``; ``None``: taken from the first call after construction or "
           ":meth:`reset` (``(n,)`` -> single, ``(E, n)`` -> ``E``).", ge=1, nullable=True, expected="a positive int"),
    Option("compile", False, ("bool",), "run each horizon step as one ``torch.compile(fullgraph=True)`` graph (compiled "
           "on the first call per shape, dtype and device, then cached; ``docs/controllers.md`` says what the compile "
           "costs and when it pays); False: eager."),
    Option("terminal_cost", None, ("module", "callable"), "cost ``phi(x_T) -> (E, K)`` of each sample's last predicted "
           "state ``x_T (E, K, n)`` (the state after the ``T`` steps), added to its rollout cost ``S`` (pytorch_mppi's "
           "``terminal_state_cost``): an ``nn.Module`` (moved and saved with the controller) or a function; ``None``: none.",
           nullable=True),
    Option("num_threads", 1, ("int",), "torch's intra-op threads during each call (the rollout, the solver, the update; "
           "the caller's ``torch.get_num_threads()`` is restored afterwards, also on an exception): the default 1 keeps "
           "small eager operations from opening parallel regions whose thread pool spin-waits, many times slower on a "
           "loaded machine; ``torch.set_num_threads`` is process-wide, so other Python threads running torch during the "
           "call see it too. ``None``: torch's setting, untouched (large batches on many idle cores). Not switched for a "
           "controller on a GPU (``docs/controllers.md``, \"Threads\").", ge=1, nullable=True),
    Option("filter_penalty", 1e6, ("float",), "rho of the softened action QP (the shield's; MPPI-CBF's with "
           "``disturbance_sigma``), used where its halfspaces do not intersect.", gt=0,
           classes=("ShieldedMPPI", "MPPICBF"), used_by=("ShieldedMPPI", "MPPICBF")),
    Option("compile_capacity", 0, ("int",), "with ``compile=True``, the instances per horizon step the interior point "
           "takes (0: closed forms only; a capacity > 0 puts the interior point's fixed iteration budget in the graph, "
           "whose compile takes more than 30 minutes on a 2-core CPU).", ge=0, classes=("MPPICBF",),
           used_by=("MPPICBF",)),
    Option("objective", "floor", ("str",), "the safe-distribution program's objective: ``\"floor\"``: the samples are "
           "``mu + P eps + rho P0 eps'`` with a fixed part ``rho P0`` (``rho = spread_floor``) that no row removes, the rows "
           "tightened by its chance margin and the paper's objective on the rest, so a binding row shrinks the spread to "
           "the floor and moves the mean by the floor's margin only (where the floor does not fit between the rows, the "
           "sample's program is the paper's, ``MPPICBF.solve_with_floor``); ``\"explore\"`` weighs the change of the "
           "sampling scale by ``spread_weight``, so a binding row moves the mean by the whole chance margin and keeps the "
           "spread; ``\"paper\"``: the paper's ``||mu - mu0||_1 + ||P - P0||_F`` (eq. ``convex_opt``), which can collapse "
           "a channel's spread where a row binds at the nominal. ``docs/solver.md`` states the three and what each "
           "guarantees.", choices=("floor", "explore", "paper"), classes=("MPPICBF",), used_by=("MPPICBF",)),
    Option("spread_weight", None, ("float",), "``w >= 1`` of ``w ||P - P0||_F`` with ``objective=\"explore\"``; ``None``: "
           "``EXPLORE_MARGIN c sqrt(m)`` (``EXPLORE_MARGIN = 1.05``), above the ``c sqrt(m)`` that keeps the spread of every "
           "one-row program exactly (:mod:`torch_mppi_cbf.solver.safe_distribution`). Only with ``objective=\"explore\"``.",
           ge=1, nullable=True, classes=("MPPICBF",), used_by=("MPPICBF",), expected="a finite float >= 1"),
    Option("spread_floor", None, ("float",), "``rho`` of ``objective=\"floor\"``: the share of the nominal sampling "
           "scale ``P0`` that every sample keeps whatever the rows (the covariance is at least ``rho^2 Sigma_0``); "
           "``None``: ``DEFAULT_SPREAD_FLOOR``. Only with ``objective=\"floor\"``.", gt=0, lt=1, nullable=True,
           classes=("MPPICBF",), used_by=("MPPICBF",)),
    Option("safe_update", True, ("bool",), "the update law weighs only the samples whose first control satisfies every "
           "barrier row of the condition at the current state, wherever at least one does (``MPPICBF.safe_update_costs``): "
           "the rows are linear in the control and the same for every sample there, so the weighted mean, the action, "
           "satisfies them too (before ``disturbance_sigma``'s filter); False: the paper's update of every sample, "
           "whose best one can be one of the ``delta`` tail that breaks a row.", classes=("MPPICBF",),
           used_by=("MPPICBF",)),
    Option("limits", "saturate", ("str",), "how MPPI-CBF treats ``u_min``/``u_max``: ``\"saturate\"``: the samples and the "
           "returned action are clamped to the box (the actuator's saturation) and the program holds the barrier rows "
           "only, so a limit at the nominal (``u_min = 0``, ``u_init = 0``) keeps the samples on its inner side instead "
           "of collapsing their spread, a barrier row that every clamped sample satisfies is dropped, and a program mean "
           "beyond a limit is moved into the box with its spread scaled to keep the rows (``MPPICBF.mean_in_box``); ``\"rows\"``: the limits are chance rows of the program (each sample within "
           "them with probability ``1 - delta``), which keeps samples away from the limits.", choices=("saturate", "rows"),
           classes=("MPPICBF",), used_by=("MPPICBF",)),
    Option("chance_margin", False, ("bool",), "tighten the barrier rows by the chance margin ``c ||L^T a_j||`` (its square "
           "for ``form=\"paper\"``) with ``L = chol(noise_sigma)``; with ``disturbance_sigma`` the margin is always "
           "applied, with the disturbance's factor.",
           classes=("FilteredMPPI",), used_by=("FilteredMPPI",)),
    Option("screen", "auto", ("int", "str"), "rows screened per sample (:func:`~torch_mppi_cbf.cbf.projection.min_norm_correction`): "
           "a positive int, ``None`` (all rows, ``O(J^2)``) or ``\"auto\"``: ``AUTO_SCREEN = 2`` rows where ``J >= 8`` and "
           "``E K J^2 >= 2^16`` (many samples among many obstacles), else all rows. Screening pays only for large "
           "batches: for small ones its extra ops (the certificate, the fixed-size re-solve) cost more than the "
           "``J^2`` work they save.", choices=("auto",), ge=1, nullable=True, classes=("FilteredMPPI",),
           used_by=("FilteredMPPI",)),
)  # fmt: skip

OPTIONS: Mapping[str, Option] = MappingProxyType({o.name: o for o in _DECLARED})
"""Every controller option by name, in the order of the signatures."""

ARGUMENTS = MappingProxyType({
    "dynamics": "the model, state ``(n,)``, control ``(m,)``: a :class:`~torch_mppi_cbf.dynamics.ControlAffineDynamics` "
                "(the package's models, or :class:`~torch_mppi_cbf.dynamics.FunctionDynamics` around a plain "
                "``step(x, u)`` function).",
    "cost": "running cost ``q(x, u, dynamics) -> (...)``, e.g. :class:`~torch_mppi_cbf.costs.GoalCost`, or a plain "
            "function ``q(x, u)`` (pytorch_mppi's ``running_cost``) or a module written ``forward(self, x, u)`` (both wrapped "
            "in :class:`~torch_mppi_cbf.costs.FunctionCost`). "
            "Evaluated inside the horizon loop on chunks of steps, ``(E, c, K, n)`` (one step, ``(E, K, n)``, when "
            "compiled), so it must broadcast over leading dimensions and treat each state independently.",
    "barrier": "the safe set ``{h >= 0}`` (:class:`~torch_mppi_cbf.cbf.barriers.Barrier`, ``J`` rows; called "
               "``barrier(x, t)``, or ``barrier(x)`` where its ``forward`` takes no ``t``).",
})  # fmt: skip
"""The positional arguments every controller takes ahead of its options, and what they are."""


def options_for(cls: type) -> tuple[Option, ...]:
    """The options controller class ``cls`` accepts, in the order of its signature."""
    return tuple(o for o in OPTIONS.values() if o.accepted_by(cls))


def check(name: str, value):
    """``value`` validated against the declaration of option ``name`` (:meth:`Option.check`)."""
    return OPTIONS[name].check(value)


def reject_unknown(cls: type, unknown: Mapping[str, Any]) -> None:
    """A ``ValueError`` naming the keywords in ``unknown`` and listing the options of ``cls``, if there are any."""
    if unknown:
        valid = sorted(o.name for o in options_for(cls))
        raise ValueError(f"{cls.__name__}: unknown option(s) {sorted(unknown)}; valid options are " + ", ".join(valid))


def _entry(name: str, text: str) -> str:
    return textwrap.fill(f"{name}: {text}", width=116, initial_indent=" " * 8, subsequent_indent=" " * 12,
                         break_long_words=False, break_on_hyphens=False)  # fmt: skip


def _usage(o: Option, cls: type) -> str:
    """What the docs of ``cls`` add about who uses ``o``: nothing where ``cls`` does; which classes do, for the
    base class; that ``cls`` ignores it, for another controller."""
    if o.used_by_class(cls):
        return ""
    if cls.__name__ in ALL:
        return f" Used by {', '.join(o.used_by)}."
    return f" Accepted and unused by {cls.__name__}."


def args_section(cls: type) -> str:
    """The ``Args`` section of the docstring of controller class ``cls``: its arguments (:data:`ARGUMENTS`) and
    options (:func:`options_for`: description, valid values, default, and whether the class ignores it), indented
    for a class docstring, ending in a newline."""
    lines = ["    Args:"] + [_entry(name, text) for name, text in ARGUMENTS.items()]
    for o in options_for(cls):
        note = _usage(o, cls)
        lines.append(_entry(o.name, f"{o.doc} Values: {o.expects}; default ``{o.default!r}``.{note}"))
    return "\n".join(lines) + "\n"


_SECTION = re.compile(r"^    (Args|Raises|Returns|Example|Examples|Attributes):$", flags=re.M)


def with_args_section(doc: str, cls: type) -> str:
    """``doc`` (a class docstring as written in its source) with its ``Args`` section replaced by
    :func:`args_section` of ``cls``, or the section inserted before ``Raises``/``Example`` (at the end if
    there is neither)."""
    section = args_section(cls)
    at = re.search(r"^    Args:$", doc, flags=re.M)
    if at:
        nxt = _SECTION.search(doc, at.end())
        end = nxt.start() if nxt else len(doc.rstrip(" "))
        tail = doc[end:] if nxt else "    "
        return doc[: at.start()] + section + ("\n" if nxt else "") + tail
    at = re.search(r"^    (Raises|Example|Examples):$", doc, flags=re.M)
    if at:
        return doc[: at.start()] + section + "\n" + doc[at.start() :]
    return doc.rstrip() + "\n\n" + section + "    "


def controller_classes() -> tuple[type, ...]:
    """The classes whose docstrings carry an ``Args`` section written from :data:`OPTIONS`."""
    from .base import SamplingController
    from .filtered import FilteredMPPI
    from .mppi import MPPI
    from .mppi_cbf import MPPICBF
    from .shielded import ShieldedMPPI

    return (SamplingController, MPPI, ShieldedMPPI, MPPICBF, FilteredMPPI)


def _docstring_span(cls: type) -> tuple[str, int, int, str]:
    """(source file, offset of the docstring's text, end of it, its text) of ``cls``'s class docstring."""
    import ast
    import inspect

    path = inspect.getsourcefile(cls)
    with open(path, encoding="utf-8") as fh:
        src = fh.read()
    node = next(n for n in ast.walk(ast.parse(src)) if isinstance(n, ast.ClassDef) and n.name == cls.__name__)
    expr = node.body[0]
    lines = src.splitlines(keepends=True)
    start = sum(len(line) for line in lines[: expr.lineno - 1]) + expr.col_offset
    end = sum(len(line) for line in lines[: expr.end_lineno - 1]) + expr.end_col_offset
    literal = src[start:end]
    quote = literal.index('"""')
    return path, start + quote + 3, end - 3, src


def source_docstring(cls: type) -> str:
    """The class docstring of ``cls`` as written in its source file (what an IDE reads)."""
    path, a, b, src = _docstring_span(cls)
    return src[a:b]


def write_docstrings(classes: Sequence[type] | None = None) -> list[str]:
    """Write the ``Args`` sections (:func:`with_args_section`) into the source docstrings of ``classes``
    (default :func:`controller_classes`); returns the files changed. Run after editing :data:`OPTIONS`:
    ``python scripts/write_option_docs.py`` (a test fails while they differ)."""
    changed = []
    for cls in classes or controller_classes():
        path, a, b, src = _docstring_span(cls)
        doc = src[a:b]
        new = with_args_section(doc, cls)
        if "\\" in args_section(cls) or '"""' in args_section(cls):
            raise ValueError(f"{cls.__name__}: the Args section holds a backslash or triple quote; rephrase the option docs")
        if new != doc:
            with open(path, "w", encoding="utf-8") as fh:
                fh.write(src[:a] + new + src[b:])
            changed.append(path)
    return changed


def check_model(dynamics, cost, barrier) -> tuple[ControlAffineDynamics, nn.Module, Barrier]:
    """The three positional arguments, validated; a plain function ``cost(x, u)`` or a module written
    ``forward(self, x, u)`` is wrapped in :class:`~torch_mppi_cbf.costs.FunctionCost`
    (:func:`~torch_mppi_cbf.costs.as_cost`); a barrier is checked by
    :func:`~torch_mppi_cbf.cbf.barriers.check_time_use`."""
    if not isinstance(dynamics, ControlAffineDynamics):
        raise ValueError(f"dynamics: expected a ControlAffineDynamics, got {type(dynamics).__name__}")
    if not callable(cost):
        raise ValueError(f"cost: expected an nn.Module cost(x, u, dynamics) or a callable fn(x, u), got {type(cost).__name__}")
    cost = as_cost(cost)
    if not isinstance(barrier, Barrier):
        raise ValueError(f"barrier: expected a Barrier, got {type(barrier).__name__}")
    return dynamics, cost, check_time_use(barrier)


def noise_covariance(value, m: int, dtype: torch.dtype) -> torch.Tensor:
    """``(m, m)`` covariance ``noise_sigma`` (the identity for ``None``), validated: finite, symmetric, positive definite."""
    sigma = torch.eye(m, dtype=dtype) if value is None else torch.as_tensor(value, dtype=dtype)
    if sigma.shape != (m, m):
        raise ValueError(f"noise_sigma: expected an ({m}, {m}) covariance, got shape {tuple(sigma.shape)}")
    if not (bool(torch.isfinite(sigma).all()) and torch.allclose(sigma, sigma.mT)):
        raise ValueError("noise_sigma: expected a finite symmetric matrix")
    if torch.linalg.cholesky_ex(sigma).info.item() != 0:
        raise ValueError("noise_sigma: expected a positive definite matrix")
    return sigma


def initial_control(value, m: int, dtype: torch.dtype) -> torch.Tensor:
    """``(m,)`` control ``u_init`` (zeros for ``None``), validated finite."""
    u0 = torch.zeros(m, dtype=dtype) if value is None else torch.as_tensor(value, dtype=dtype)
    if u0.shape != (m,) or not bool(torch.isfinite(u0).all()):
        raise ValueError(f"u_init: expected a finite tensor of shape ({m},), got shape {tuple(u0.shape)}")
    return u0


def action_limits(u_min, u_max, m: int, dtype: torch.dtype, u_init: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(m,)`` lower and upper limits (``-inf`` / ``inf`` where absent), validated, with ``u_init`` ``(m,)`` within them."""
    out = []
    for name, value, fill in (("u_min", u_min, -math.inf), ("u_max", u_max, math.inf)):
        if value is None:
            out.append(torch.full((m,), fill, dtype=dtype))
            continue
        try:
            t = torch.as_tensor(value, dtype=dtype)
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{name}: expected {m} numbers (+-inf allowed), got {value!r}") from err
        if t.dim() == 0:
            t = t.expand(m)
        if t.shape != (m,):
            raise ValueError(f"{name}: expected shape ({m},) (one limit per control channel), got {tuple(t.shape)}")
        if bool(torch.isnan(t).any()) or bool((t == -fill).any()):
            raise ValueError(f"{name}: expected numbers or {fill} (no limit), got {t.tolist()}")
        out.append(t.clone())
    lo, hi = out
    if bool((lo > hi).any()):
        raise ValueError(f"u_min, u_max: expected u_min <= u_max per channel, got {lo.tolist()} and {hi.tolist()}")
    if bool(((u_init < lo) | (u_init > hi)).any()):
        raise ValueError(f"u_init: expected within [u_min, u_max] = [{lo.tolist()}, {hi.tolist()}], got {u_init.tolist()}")
    return lo, hi


def disturbance_factor(value, m: int, dtype: torch.dtype) -> torch.Tensor | None:
    """``(m, m)`` factor ``L`` of the disturbance ``w = L eps`` from ``(m,)`` standard deviations or ``(m, m)``."""
    if value is None:
        return None
    try:
        t = torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"disturbance_sigma: expected ({m},) standard deviations or an ({m}, {m}) factor, got {value!r}") from err
    if t.dim() == 0:
        t = t.expand(m)
    if t.shape == (m,):
        if not bool(torch.isfinite(t).all()) or bool((t < 0).any()):
            raise ValueError(f"disturbance_sigma: expected finite standard deviations >= 0, got {t.tolist()}")
        return torch.diag(t)
    if t.shape != (m, m):
        raise ValueError(f"disturbance_sigma: expected shape ({m},) or ({m}, {m}), got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError("disturbance_sigma: expected finite values, got NaN or inf")
    return t.clone()



def available_memory(device: torch.device | str = "cpu") -> int | None:
    """Bytes available for new tensors on ``device``: ``MemAvailable`` of ``/proc/meminfo`` (else
    ``os.sysconf`` free pages) for the CPU, free plus cached-unused memory for CUDA; ``None`` if unknown."""
    device = torch.device(device)
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free + torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device))
    if device.type != "cpu":
        return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


class MemoryBudget:
    """The memory budget of a control step (a mixin of :class:`~torch_mppi_cbf.controllers.base.SamplingController`)."""

    _step_workspace: int = 32
    """Temporaries of one horizon step alive at once, in units of a sample's per-step data
    ``J (m + 1) + m^2 + n + m`` (:meth:`memory_estimate`; calibrated against the peaks that
    ``scripts/bench_controllers.py`` measures)."""

    def memory_estimate(self, num_envs: int = 1, dtype: torch.dtype | None = None) -> int:
        """Bytes one control step needs (without autograd): what the rollout keeps for the update law and
        :attr:`last` (draws ``eps`` and perturbations ``(E, K, T, m)``, states ``(E, K, T+1, n)``, status and
        slack ``(E, K, T, J)`` where solved) plus one horizon step's temporaries (``_step_workspace`` times a
        sample's per-step data). With gradients (``alpha``, ``c`` learned) every step's temporaries are
        kept for the backward pass: about ``T`` times the second part.

        Args:
            num_envs: ``E``.
            dtype: default the module's.
        """
        E, K, T = num_envs, self.num_samples, self.horizon
        n, m, J = self.state_dim, self.control_dim, self.num_constraints
        size = (dtype or self.noise_sigma.dtype).itemsize
        kept = E * K * (2 * T * m + (T + 1) * n) * size
        if self._reports:
            kept += E * K * T * (8 + J * size)
        return kept + E * K * self._step_workspace * (J * (m + 1) + m * m + n + m) * size

    def _check_memory(self, num_envs: int, device: torch.device, dtype: torch.dtype) -> None:
        need, free = self.memory_estimate(num_envs, dtype), available_memory(device)
        if free is not None and need > free:
            gib = 2.0**30
            raise ValueError(
                f"num_samples, horizon: K={self.num_samples}, T={self.horizon} with E={num_envs} environment(s) "
                f"(n={self.state_dim}, m={self.control_dim}, J={self.num_constraints}, {dtype}) need about "
                f"{need / gib:.3g} GiB per control step, more than the {free / gib:.3g} GiB available on {device}; "
                "reduce num_samples, horizon or num_envs"
            )

