"""The controllers' options are declared once (controllers/options.py, ``OPTIONS``): every controller's signature,
docstring, validation and unknown-option error agree with that table."""

from __future__ import annotations

import doctest
import inspect
import math
import pathlib
import pydoc
import re

import pytest
import torch

from torch_mppi_cbf.cbf.barriers import CircleObstacles
from torch_mppi_cbf.controllers import MPPI, MPPICBF, FilteredMPPI, SamplingController, ShieldedMPPI
from torch_mppi_cbf.controllers.options import (
    ARGUMENTS,
    OPTIONS,
    TYPES,
    Option,
    args_section,
    check,
    controller_classes,
    options_for,
    source_docstring,
    with_args_section,
)
from torch_mppi_cbf.costs import GoalCost
from torch_mppi_cbf.dynamics import Unicycle

CLASSES = (SamplingController, MPPI, ShieldedMPPI, MPPICBF, FilteredMPPI)
CONTROLLERS = CLASSES[1:]
COMMON = (
    "num_samples", "horizon", "lambda_", "target_ess", "noise_sigma", "noise_correlation", "delta", "alpha", "alpha2", "c", "gamma", "form", "backend",
    "condition", "u_min", "u_max", "disturbance_sigma", "collision_penalty", "slack_penalty", "u_init",
    "detach_nominal", "seed", "generator", "num_envs", "compile", "terminal_cost", "num_threads",
)  # fmt: skip
OWN = {SamplingController: (), MPPI: (), ShieldedMPPI: ("filter_penalty",), MPPICBF: ("filter_penalty", "compile_capacity", "objective", "spread_weight", "spread_floor", "safe_update", "limits"),
       FilteredMPPI: ("chance_margin", "screen")}  # fmt: skip


def _parts():
    return Unicycle(), GoalCost([4.0, 4.0]), CircleObstacles([[2.2, 2.0]], [0.5])


@pytest.mark.parametrize("cls", CLASSES)
def test_each_class_accepts_the_common_options_and_its_own(cls):
    assert [o.name for o in options_for(cls)] == list(COMMON + OWN[cls])


@pytest.mark.parametrize("cls", CLASSES)
def test_signature_lists_the_table_options_with_their_defaults(cls):
    """The class's own ``__init__`` (written in source, not inherited) takes the three positional arguments, then
    every option the table gives the class as a keyword-only parameter with the table's default (same value and
    type), then ``**unknown`` (refused with a ValueError); ``inspect.signature(cls)`` shows the same."""
    assert "__init__" in vars(cls)
    params = list(inspect.signature(cls.__init__).parameters.values())
    assert [p.name for p in params[:4]] == ["self", *ARGUMENTS]
    assert all(p.kind is p.POSITIONAL_OR_KEYWORD and p.default is p.empty for p in params[1:4])
    assert params[-1].name == "unknown" and params[-1].kind is params[-1].VAR_KEYWORD
    options = params[4:-1]
    table = options_for(cls)
    assert [p.name for p in options] == [o.name for o in table]
    for p, o in zip(options, table):
        assert p.kind is p.KEYWORD_ONLY, p.name
        assert type(p.default) is type(o.default) and p.default == o.default, (p.name, p.default, o.default)
    assert list(inspect.signature(cls).parameters) == [p.name for p in params[1:]]


def _args(doc: str) -> dict[str, str]:
    """The entries of a docstring's ``Args`` section, by name, each on one line."""
    section = doc[doc.index("\n    Args:\n") + len("\n    Args:\n") :].split("\n\n")[0]
    entries = re.split(r"\n(?=        \w+: )", section)
    return {e.split(":")[0].strip(): " ".join(e.split()) for e in entries}


@pytest.mark.parametrize("cls", CLASSES)
def test_docstring_args_list_every_argument_and_option_from_the_table(cls):
    """One ``Args`` section, before ``Raises``/``Example``, with an entry per argument and option in signature
    order, each the table's description, valid values and default (and, for an option the class ignores, so);
    ``help()`` prints it."""
    doc = cls.__doc__
    assert doc.count("\n    Args:\n") == 1
    for section in ("Raises:", "Example:"):
        if f"\n    {section}" in doc:
            assert doc.index("\n    Args:\n") < doc.index(f"\n    {section}")
    args = _args(doc)
    assert list(args) == [*ARGUMENTS, *(o.name for o in options_for(cls))]
    for name, text in ARGUMENTS.items():
        assert args[name] == f"{name}: {text}"
    for o in options_for(cls):
        usage = ""  # an option not every controller uses: who does (the base class), or that this one ignores it
        if not o.used_by_class(cls):
            usage = f" Used by {', '.join(o.used_by)}." if cls is SamplingController else f" Accepted and unused by {cls.__name__}."
        assert args[o.name] == f"{o.name}: {o.doc} Values: {o.expects}; default ``{o.default!r}``.{usage}"
    text = pydoc.render_doc(cls, renderer=pydoc.plaintext)
    for o in options_for(cls):  # the signature, with its annotation and default, and the Args entry
        assert re.search(rf"\b{o.name}: '[^']+' = {re.escape(repr(o.default))}[,)]", text), o.name
        assert f"|      {o.name}: {o.doc[:40]}" in text


@pytest.mark.parametrize("cls", CLASSES)
def test_source_docstrings_hold_the_args_section_the_table_makes(cls):
    """The ``Args`` section is in the source (what an IDE reads, statically) and is what :data:`OPTIONS` makes;
    nothing is added at import, so ``__doc__`` is the source text. A stale section (an option's default edited
    in the table but not in the docstring) is rewritten; regenerate with ``python scripts/write_option_docs.py --write``."""
    src = source_docstring(cls)
    assert with_args_section(src, cls) == src, "stale Args section: run python scripts/write_option_docs.py --write"
    assert cls.__doc__ == src and args_section(cls) in src
    stale = src.replace("default\n            ``100``", "default ``50``").replace("default ``100``", "default ``50``")
    assert stale != src and with_args_section(stale, cls) == src
    section = args_section(cls)  # without one: inserted before Raises/Example, or at the end
    bare = src.replace(section + "\n", "") if section + "\n" in src else src.replace(section, "")
    assert bare != src and with_args_section(bare, cls) == src
    assert set(controller_classes()) == set(CLASSES)


def test_mppi_ignores_the_cbf_options_and_mppi_cbf_uses_them():
    assert {o.name for o in options_for(MPPI) if not o.used_by_class(MPPI)} == {
        "delta", "alpha", "alpha2", "c", "gamma", "form", "backend", "condition", "disturbance_sigma", "slack_penalty"}
    assert all(o.used_by_class(MPPICBF) for o in options_for(MPPICBF))
    assert {o.name for o in options_for(ShieldedMPPI) if not o.used_by_class(ShieldedMPPI)} == {"backend", "slack_penalty"}


@pytest.mark.parametrize("cls", CONTROLLERS)
def test_unknown_options_are_named_with_the_sorted_valid_list(cls):
    valid = ", ".join(sorted(COMMON + OWN[cls]))
    message = f"{cls.__name__}: unknown option(s) ['aaa', 'zz']; valid options are {valid}"
    with pytest.raises(ValueError, match="^" + re.escape(message) + "$"):
        cls(*_parts(), zz=1, aaa=2)
    for name in {"filter_penalty", "compile_capacity", "objective", "spread_weight", "spread_floor", "safe_update", "limits", "chance_margin", "screen"} - set(OWN[cls]):  # another's option
        with pytest.raises(ValueError, match=re.escape(f"unknown option(s) [{name!r}]")):
            cls(*_parts(), **{name: OPTIONS[name].default})


@pytest.mark.parametrize("cls", CONTROLLERS)
def test_subclasses_pass_every_common_option_to_the_base(cls, monkeypatch):
    """Each subclass hands every common option it was given, and the unknown ones, to ``SamplingController``."""
    seen = {}

    class Stop(Exception):
        pass

    def record(self, dynamics, cost, barrier, **kwargs):
        seen.update(kwargs)
        raise Stop

    monkeypatch.setattr(SamplingController, "__init__", record)
    given = {name: object() for name in COMMON}
    with pytest.raises(Stop):
        cls(*_parts(), **given, bogus=3)
    assert seen.keys() == {*COMMON, "bogus"} and all(seen[k] is v for k, v in given.items())


def test_own_options_reach_the_controllers():
    parts = _parts()
    assert ShieldedMPPI(*parts, filter_penalty=7).filter_penalty == 7.0
    ctrl = MPPICBF(*parts, filter_penalty=3.5, compile_capacity=4)
    assert (ctrl.filter_penalty, ctrl.compile_capacity) == (3.5, 4)
    ctrl = FilteredMPPI(*parts, chance_margin=True, screen=3)
    assert (ctrl.chance_margin, ctrl.screen) == (True, 3)
    assert FilteredMPPI(*parts, screen=None).screen is None


def test_table_is_well_formed():
    names = {cls.__name__ for cls in CLASSES}
    for o in OPTIONS.values():
        assert o.types and set(o.types) <= set(TYPES) and o.doc and not o.doc.endswith(" ")
        assert set(o.classes) <= names and set(o.used_by) <= names, o.name
        if not {"vector", "matrix"} & set(o.types):
            assert check(o.name, o.default) is o.default  # every default passes its own declaration
    with pytest.raises(ValueError, match="types"):
        Option("x", 1, ("integer",), "doc")
    with pytest.raises(ValueError, match="choices"):
        Option("x", "a", ("str",), "doc")
    with pytest.raises(ValueError, match="default"):
        Option("x", None, ("int",), "doc")
    with pytest.raises(TypeError, match="tensor option"):
        check("u_min", [1.0, 2.0])


def _outside(o: Option) -> list:
    """A value just outside each bound of ``o``, and a string no option takes."""
    step = 1 if "int" in o.types else 1e-9
    out = [o.gt, o.lt]
    out += [None if o.ge is None else o.ge - step, None if o.le is None else o.le + step]
    return [v for v in out if v is not None] + ["x"]


BOUNDED = [o for o in OPTIONS.values() if not {"vector", "matrix", "generator"} & set(o.types)]


@pytest.mark.parametrize("option", BOUNDED, ids=lambda o: o.name)
def test_constructors_refuse_values_outside_the_declaration(option):
    """The constructor refuses what the table refuses (each bound, a wrong type), naming the option, with the
    message the table derives; it accepts the boundary values the table accepts."""
    cls = next(c for c in CONTROLLERS if option.accepted_by(c))
    extra = {"condition": "hocbf"} if option.name == "alpha2" else {}
    for bad in _outside(option):
        with pytest.raises(ValueError, match="^" + re.escape(f"{option.name}: ")) as err:
            check(option.name, bad)
        with pytest.raises(ValueError, match="^" + re.escape(str(err.value)) + "$"):
            cls(*_parts(), **extra, **{option.name: bad})
    for good in (option.ge, option.le):
        if good is not None:
            assert check(option.name, good) == good


def test_derived_descriptions_and_messages():
    expects = {name: OPTIONS[name].expects for name in ("num_samples", "compile_capacity", "lambda_", "gamma", "delta",
                                                         "seed", "screen", "form", "num_envs", "generator",
                                                         "num_threads")}  # fmt: skip
    assert expects == {
        "num_samples": "a positive int", "compile_capacity": "an int >= 0", "lambda_": "a finite float > 0 or 'auto'",
        "gamma": "a float in (0, 1]", "delta": "a float in (0, 0.5)", "seed": "an int or None",
        "screen": "a positive int, None or 'auto'", "form": "'gaussian' or 'paper'", "num_envs": "a positive int or None",
        "generator": "a torch.Generator or None", "num_threads": "a positive int or None",
    }  # fmt: skip
    with pytest.raises(ValueError, match=r"^generator: expected a torch.Generator or None, got int$"):
        check("generator", 3)
    with pytest.raises(ValueError, match=r"^form: must be one of \['gaussian', 'paper'\], got 'x'$"):
        check("form", "x")
    with pytest.raises(ValueError, match=r"^num_envs: expected a positive int, got 0$"):
        check("num_envs", 0)
    for bad in (math.nan, math.inf, True):
        with pytest.raises(ValueError, match="^lambda_: expected a finite float > 0"):
            check("lambda_", bad)
    assert check("alpha", torch.nn.Identity()) is not None and check("screen", "auto") == "auto"


def test_the_controllers_doc_example_runs():
    """The ``>>>`` examples of docs/controllers.md's Python blocks hold."""
    path = pathlib.Path(__file__).resolve().parents[1] / "docs" / "controllers.md"
    blocks = re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for i, block in enumerate(blocks):
        runner.run(doctest.DocTestParser().get_doctest(block, {}, f"controllers.md[{i}]", str(path), 0))
    assert runner.tries >= 5 and runner.failures == 0


@pytest.mark.parametrize("cls", CONTROLLERS)
def test_default_alpha_follows_the_time_step(cls):
    """``alpha=None`` (the default): ``alpha dt = DEFAULT_ALPHA_DT = 0.5`` for the first-order conditions;
    ``DEFAULT_ALPHA`` for both gains of ``hocbf``; a given ``alpha`` is kept."""
    from torch_mppi_cbf.controllers.options import DEFAULT_ALPHA, DEFAULT_ALPHA_DT
    from torch_mppi_cbf.dynamics import DoubleIntegrator2D

    assert DEFAULT_ALPHA_DT == 0.5 and DEFAULT_ALPHA == 5.0
    barrier = CircleObstacles([[2.2, 2.0]], [0.5])
    for dt in (0.05, 0.1, 0.2):
        for condition in ("continuous", "discrete"):
            ctrl = cls(Unicycle(dt=dt), GoalCost([4.0, 4.0]), barrier, num_samples=4, horizon=2, condition=condition)
            assert float(ctrl.log_alpha.detach().exp()) == pytest.approx(0.5 / dt, rel=1e-6)
            assert ctrl.log_alpha2 is None
        given = cls(Unicycle(dt=dt), GoalCost([4.0, 4.0]), barrier, num_samples=4, horizon=2, alpha=2.0)
        assert float(given.log_alpha.detach().exp()) == pytest.approx(2.0, rel=1e-6)
        hocbf = cls(DoubleIntegrator2D(dt=dt), GoalCost([4.0, 4.0]), barrier, num_samples=4, horizon=2, condition="hocbf")
        assert float(hocbf.log_alpha.detach().exp()) == pytest.approx(5.0, rel=1e-6)
        assert float(hocbf.log_alpha2.detach().exp()) == pytest.approx(5.0, rel=1e-6)
