"""The scenario file's JSON Schema (generated, shipped, printed), the ``controller`` field, the condition the
model needs, and the examples of docs/scenarios.md (validated and run through the CLI's ``run``)."""

import copy
import json
import pathlib
import re
import tomllib

import pytest
import torch
from json_schema_subset import check_keywords, errors

from torch_mppi_cbf.app import cli
from torch_mppi_cbf.cbf.conditions import condition_for
from torch_mppi_cbf.controllers.options import OPTIONS
from torch_mppi_cbf.dynamics import MODELS, make_dynamics
from torch_mppi_cbf.experiments.fields import cluttered_field
from torch_mppi_cbf.sim.runner import build_controller
from torch_mppi_cbf.sim.scenarios import BUILTIN_SCENARIOS, CONTROLLER_FIELDS_NOT_HERE, Scenario, controller_fields
from torch_mppi_cbf.sim.schema import SCHEMA_PATH, load_schema, scenario_schema, schema_text, write_schema

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "scenarios.md"
EXAMPLES = re.findall(r"```json\n(.*?)```", PAGE.read_text(), flags=re.S)
SCHEMA = scenario_schema()
MODEL_SPECS = ["unicycle", "single-integrator", "double-integrator", "dynamic-unicycle", "bicycle",
               {"type": "bicycle", "speed_state": True}]


def test_the_schema_file_is_the_generated_schema_and_package_data():
    """Fails while ``scenario.schema.json`` is stale: ``python scripts/write_scenario_schema.py --write``."""
    assert SCHEMA_PATH.read_text(encoding="utf-8") == schema_text()
    assert load_schema() == SCHEMA
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert "scenario.schema.json" in data["torch_mppi_cbf.sim"]
    check_keywords(SCHEMA)  # the validator implements every keyword the schema uses


def test_the_schema_has_every_field_obstacle_kind_model_and_option():
    props = SCHEMA["properties"]
    assert list(props) == Scenario.field_names()
    assert SCHEMA["required"] == ["start", "goal", "obstacles"] and SCHEMA["additionalProperties"] is False
    kinds = [b["properties"]["type"]["const"] for b in props["obstacles"]["items"]["anyOf"][1:]]
    assert kinds == ["circle", "wall", "box", "ellipse"]
    assert props["dynamics"]["anyOf"][0]["enum"] == list(MODELS)
    options = props["controller"]["properties"]
    assert list(options) == list(controller_fields())
    assert set(controller_fields()) | set(CONTROLLER_FIELDS_NOT_HERE) == set(OPTIONS)
    assert options["condition"]["enum"] == ["continuous", "discrete", "hocbf"]
    assert options["delta"]["exclusiveMinimum"] == 0 and options["delta"]["exclusiveMaximum"] == 0.5
    for name in props:  # every field documented on the page
        assert f"`{name}`" in PAGE.read_text(), name


def _builtin_and_generated():
    scenes = [Scenario.builtin(name) for name in BUILTIN_SCENARIOS] + [cluttered_field(0)]
    scenes += [Scenario.from_dict({**Scenario.builtin("narrow").to_dict(), "goal_distance": g})
               for g in ("geodesic", {"type": "geodesic", "clearance": 0.2, "resolution": 0.05})]
    scenes += [Scenario.builtin("single").with_dynamics(m, u_min=[-2.0, None], u_max=[2.0, 2.0]) for m in MODEL_SPECS[1:]]
    return scenes


def test_every_builtin_scenario_validates_against_the_schema():
    for scenario in _builtin_and_generated():
        doc = json.loads(json.dumps(scenario.to_dict()))
        assert errors(doc, SCHEMA) == [], doc


BAD = [
    ({"colour": "red"}, r"'colour': unknown field"),
    ({"obstacles": []}, "obstacles"),
    ({"obstacles": [{"type": "circle", "center": [0, 5], "radius": -1}]}, r"obstacles\[0\]\.radius"),
    ({"obstacles": [{"type": "hexagon"}]}, r"obstacles\[0\]\.type"),
    ({"obstacles": [{"type": "box", "center": [0, 5], "size": [1, 1], "spin": 1}]}, r"obstacles\[0\]\.spin"),
    ({"max_steps": 0}, "max_steps"),
    ({"dt": 0}, "'dt'"),
    ({"v_des": -1}, "v_des"),
    ({"goal": [1, 2, 3]}, "'goal'"),
    ({"dynamics": "tank"}, "dynamics"),
    ({"dynamics": {"type": "bicycle", "mass": 2}}, "dynamics"),
    ({"controller": {"alpha": -1}}, r"'controller\.alpha': expected a finite float > 0"),
    ({"controller": {"alpha": True}}, r"'controller\.alpha'"),
    ({"controller": {"delta": 0.7}}, r"'controller\.delta': expected a float in \(0, 0\.5\)"),
    ({"controller": {"lambda_": 0}}, r"'controller\.lambda_': expected a finite float > 0"),
    ({"controller": {"condition": "cbf"}}, r"'controller\.condition': must be one of"),
    ({"controller": {"form": "normal"}}, r"'controller\.form'"),
    ({"controller": {"noise": 1.0}}, r"'controller\.noise': unknown controller option; valid options are"),
    ({"controller": {"horizon": 10}}, r"'controller\.horizon': not a scenario field \(set by the flag --horizon\)"),
    ({"controller": {"noise_sigma": [[1, "a"], [0, 1]]}}, r"'controller\.noise_sigma\[0\]\[1\]'"),
    ({"controller": {"screen": "all"}}, r"'controller\.screen'"),
    ({"controller": []}, r"'controller': expected an object"),
    ({"goal_distance": "manhattan"}, r"'goal_distance\.type'"),
    ({"goal_distance": {"type": "geodesic", "grid": 0.1}}, r"'goal_distance\.grid'"),
    ({"goal_distance": {"type": "geodesic", "resolution": 0}}, r"'goal_distance\.resolution'"),
    ({"goal_distance": {"type": "geodesic", "clearance": -1}}, r"'goal_distance\.clearance'"),
]


@pytest.mark.parametrize("change, match", BAD)
def test_the_schema_and_the_loader_reject_the_same_structural_errors(change, match):
    """Independent checks of one document: the schema (with the subset validator) and ``Scenario.from_dict``."""
    doc = {**Scenario.builtin("single").to_dict(), **change}
    assert errors(doc, SCHEMA), change
    with pytest.raises(ValueError, match=match):
        Scenario.from_dict(doc)


def test_the_loader_checks_what_the_schema_cannot():
    base = Scenario.builtin("single").to_dict()
    for change, match in [({"start": [0, 0]}, "'start': expected 3 numbers"),
                          ({"controller": {"noise_sigma": [[1, 0], [0, -1]]}}, r"controller\.noise_sigma': expected a positive definite"),
                          ({"controller": {"u_init": [0.0]}}, r"controller\.u_init'"),
                          ({"u_min": [1, 1], "u_max": [0, 0]}, "u_min <= u_max")]:
        doc = {**base, **change}
        assert errors(doc, SCHEMA) == []
        with pytest.raises(ValueError, match=match):
            Scenario.from_dict(doc)


def test_the_subset_validator_agrees_with_jsonschema_where_installed():
    jsonschema = pytest.importorskip("jsonschema")
    validator = jsonschema.Draft202012Validator(SCHEMA)
    docs = [json.loads(json.dumps(s.to_dict())) for s in _builtin_and_generated()] + [json.loads(e) for e in EXAMPLES]
    docs += [{**Scenario.builtin("single").to_dict(), **change} for change, _ in BAD]
    for doc in docs:
        assert validator.is_valid(doc) == (errors(doc, SCHEMA) == []), doc


def test_controller_options_round_trip_and_compare_by_value(tmp_path):
    d = Scenario.builtin("single").to_dict()
    options = {"alpha": 2.0, "condition": "discrete", "noise_sigma": [[1.0, 0.0], [0.0, 2.0]], "screen": None}
    s = Scenario.from_dict({**d, "controller": options})
    assert s.controller == (("alpha", 2.0), ("condition", "discrete"), ("noise_sigma", ((1.0, 0.0), (0.0, 2.0))),
                            ("screen", None))
    s.to_json(tmp_path / "s.json")
    back = Scenario.from_json(tmp_path / "s.json")
    assert back == s and hash(back) == hash(s) and back.to_dict()["controller"] == options
    assert Scenario.builtin("single").controller == () and d["controller"] == {}
    with pytest.raises(ValueError, match=r"'controller\.alpha': expected a JSON value"):
        Scenario.from_dict({**d, "controller": {"alpha": torch.nn.Linear(1, 1)}})


@pytest.mark.parametrize("spec", MODEL_SPECS, ids=str)
def test_the_default_condition_is_what_the_relative_degree_needs(spec):
    """``condition_for`` against the controllers' own checks: the default builds, the other order is refused."""
    s = Scenario.builtin("single").with_dynamics(spec)
    dyn = s.dynamics()
    condition, reason = condition_for(dyn)
    assert condition == ("hocbf" if dyn.position_relative_degree == 2 else "continuous")
    assert f"relative degree {dyn.position_relative_degree}" in reason
    ctrl = build_controller("mppi-cbf", s, samples=4, horizon=2)  # no condition: the model's
    assert ctrl.condition == condition
    other = "continuous" if condition == "hocbf" else "hocbf"
    with pytest.raises(ValueError, match="relative degree"):
        build_controller("mppi-cbf", s, samples=4, horizon=2, condition=other)


def _run(tmp_path, scenario, *extra, controller="mppi-cbf"):
    out = tmp_path / "out"
    argv = ["run", "--scenario", str(scenario), "--controller", controller, "--samples", "6", "--horizon", "3",
            "--seeds", "0:1", "--max-steps", "2", "--quiet", "--out", str(out), *extra]
    return cli.main(argv), out


def _write(tmp_path, doc, name="s.json"):
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("index", range(len(EXAMPLES)))
def test_docs_examples_validate_and_run_through_the_cli(tmp_path, capsys, index):
    doc = json.loads(EXAMPLES[index])
    assert errors(doc, SCHEMA) == []
    scenario = Scenario.from_dict(doc)
    rc, out = _run(tmp_path, _write(tmp_path, doc))
    assert rc == 0, capsys.readouterr().err
    config = json.loads((out / "metrics.json").read_text())["config"]
    assert config["condition"] == dict(scenario.controller).get("condition", condition_for(scenario.dynamics())[0])
    assert json.loads((out / "metrics.json").read_text())["records"][0]["steps"] == 2
    for name, value in scenario.controller:
        assert config["controller_options"][name] == {"value": json.loads(json.dumps(value)), "source": "scenario"}


def test_the_docs_have_an_example_per_model():
    models = [Scenario.from_dict(json.loads(e)).model for e in EXAMPLES]
    names = {(name, dict(params).get("speed_state", False)) for name, params in models}
    assert names == {(m, False) for m in MODELS} | {("bicycle", True)}


def test_run_records_the_default_condition_and_why(tmp_path, capsys):
    doc = Scenario.builtin("single").with_dynamics("double-integrator").to_dict()
    rc, out = _run(tmp_path, _write(tmp_path, doc), controller="shield")
    assert rc == 0, capsys.readouterr().err
    config = json.loads((out / "metrics.json").read_text())["config"]
    assert (config["condition"], config["condition_source"]) == ("hocbf", "default")
    assert "DoubleIntegrator2D has relative degree 2" in config["condition_reason"]
    assert config["controller_options"]["condition"] == {"value": "hocbf", "source": "default"}


def test_flags_override_the_file_and_the_record_says_which(tmp_path, capsys, monkeypatch):
    built = []
    monkeypatch.setattr(cli, "build_controller", lambda *a, **kw: built.append(kw) or build_controller(*a, **kw))
    doc = {**Scenario.builtin("single").to_dict(), "controller": {"alpha": 2.0, "lambda_": 0.5, "condition": "discrete",
                                                                 "objective": "paper"}}
    rc, out = _run(tmp_path, _write(tmp_path, doc), "--alpha", "3.0", controller="shield")
    assert rc == 0, capsys.readouterr().err
    assert "note: scenario field controller.objective: --controller shield does not take it" in capsys.readouterr().err
    assert (built[0]["alpha"], built[0]["lambda_"], built[0]["condition"]) == (3.0, 0.5, "discrete")
    assert "objective" not in built[0]
    config = json.loads((out / "metrics.json").read_text())["config"]
    assert config["alpha"] == 3.0 and config["lambda"] == 0.5 and config["ignored_options"] == ["objective"]
    assert config["controller_options"]["alpha"] == {"value": 3.0, "source": "flag"}
    assert config["controller_options"]["lambda_"] == {"value": 0.5, "source": "scenario"}
    assert (config["condition"], config["condition_source"]) == ("discrete", "scenario field 'controller.condition'")
    rc, out = _run(tmp_path, _write(tmp_path, doc), "--condition", "continuous", controller="shield")
    assert rc == 0 and json.loads((out / "metrics.json").read_text())["config"]["condition_source"] == "--condition"


@pytest.mark.parametrize(
    "change, extra, match",
    [
        ({"dynamics": "double-integrator", "start": [0, 0, 0, 0], "controller": {"condition": "continuous"}}, (),
         r"^error: scenario field 'controller\.condition': 'continuous': the double-integrator model has relative "
         r"degree 2 for the scenario's obstacles, which needs the condition 'hocbf'"),
        ({"dynamics": "double-integrator", "start": [0, 0, 0, 0]}, ("--condition", "discrete"),
         r"^error: --condition discrete: the double-integrator model has relative degree 2"),
        ({"dynamics": "bicycle"}, ("--condition", "hocbf"),
         r"^error: --condition hocbf: the bicycle model has relative degree 1 .* 'continuous' or 'discrete'"),
        ({"controller": {"alpha2": 2.0}}, (), r"^error: scenario field 'controller\.alpha2': only used with the "
         r"condition 'hocbf', and the condition is 'continuous' \(Unicycle has relative degree 1"),
        ({"controller": {"c": 1e40}}, (), r"^error: scenario file '.*': Scenario field 'controller\.c': expected a "
         r"finite float > 0"),
        ({"u_max": [1.0, 1.0], "controller": {"u_init": [0.0, 5.0]}}, (),
         r"^error: scenario field 'controller\.u_init': expected within \[u_min, u_max\]"),
        ({}, ("--lambda", "-1"), r"^error: --lambda: expected a finite float > 0"),
    ],
)
def test_cli_errors_name_the_flag_or_the_field_written(tmp_path, capsys, change, extra, match):
    rc, out = _run(tmp_path, _write(tmp_path, {**Scenario.builtin("single").to_dict(), **change}), *extra)
    err = capsys.readouterr().err
    assert rc == 2 and re.search(match, err, flags=re.M), err
    assert not out.exists()


def test_print_schema_prints_the_package_file(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.build_parser().parse_args(["run", "--print-schema"])
    assert exc.value.code == 0
    assert json.loads(capsys.readouterr().out) == load_schema()
    assert cli.main(["run", "--print-schema"]) == 0
    assert capsys.readouterr().out == SCHEMA_PATH.read_text(encoding="utf-8")


def test_the_void_row_warning_advises_hocbf_only_where_it_applies():
    """A relative-degree-one model whose predicted states all have L_g h = 0 (heading along a wall, speed clamped
    to 0): the warning says hocbf does not apply; a model of unknown degree still gets the hocbf advice."""
    from torch_mppi_cbf import MPPICBF
    from torch_mppi_cbf.cbf.shapes import Walls
    from torch_mppi_cbf.costs import GoalCost
    from torch_mppi_cbf.dynamics import FunctionDynamics

    wall = Walls([[0.0, 1.0]], [[0.0, -1.0]])
    for spec in ("bicycle", "unicycle"):
        dyn = make_dynamics(spec, 0.05)
        ctrl = MPPICBF(dyn, GoalCost([4.0, 0.0]), wall, num_samples=8, horizon=4, seed=0, u_min=[0, 0], u_max=[0, 0])
        with pytest.warns(RuntimeWarning, match=r"relative degree one .* 'hocbf' does not apply") as record:
            ctrl(torch.zeros(3))
        assert "Use condition='hocbf'" not in str(record[0].message)
        with pytest.raises(ValueError, match="'hocbf' needs relative degree two"):  # the advice is consistent
            MPPICBF(make_dynamics(spec, 0.05), GoalCost([4.0, 0.0]), copy.deepcopy(wall), condition="hocbf")
    uni = make_dynamics("unicycle", 0.05)
    user = FunctionDynamics(uni.step, 3, 2, uni.dt)
    ctrl = MPPICBF(user, GoalCost([4.0, 0.0]), wall, num_samples=8, horizon=4, seed=0, u_min=[0, 0], u_max=[0, 0])
    with pytest.warns(RuntimeWarning, match=r"Use condition='hocbf'"):
        ctrl(torch.zeros(3))


def test_the_write_script_reports_a_stale_file_and_rewrites_it(tmp_path, monkeypatch, capsys):
    from helpers import import_script

    script = import_script("write_scenario_schema.py")
    assert script.main([]) == 0
    stale = tmp_path / "scenario.schema.json"
    stale.write_text("{}\n")
    monkeypatch.setattr(script, "SCHEMA_PATH", stale)
    monkeypatch.setattr(script, "write_schema", lambda: write_schema(stale))
    assert script.main([]) == 1 and "stale" in capsys.readouterr().out
    assert script.main(["--write"]) == 0 and stale.read_text() == schema_text()
    assert script.main([]) == 0
