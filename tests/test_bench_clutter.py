"""scripts/bench_clutter.py: its grid, a reduced --quick run end to end (tables against the raw records,
figures, TensorBoard, the equal-compute row), and --export into files the command line runs."""

from __future__ import annotations

import json
import pathlib

import pytest
import torch

from helpers import import_script

from torch_mppi_cbf.experiments.tables import parse_markdown_tables

from torch_mppi_cbf.app import cli
from torch_mppi_cbf.experiments import cluttered_field, load_records, wilson_interval
from torch_mppi_cbf.sim.runner import CONTROLLERS
from torch_mppi_cbf.sim.scenarios import Scenario

ROOT = pathlib.Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


bc = import_script("bench_clutter.py")


def test_modes_and_the_controller_list():
    for mode in bc.MODES.values():
        assert f"* {mode.describe()}\n" in bc.__doc__
    cfgs = bc.configs(100)
    cfgs_30 = bc.configs(30)
    # Every controller of the runner at its defaults, then the variants: a new controller joins by itself.
    assert [c for c in cfgs if c.horizon == 20 and c.form == "gaussian" and not c.options] == [
        bc.ControllerConfig(name, 100, 20) for name in CONTROLLERS]
    assert {(c.controller, c.horizon, c.form, c.options) for c in cfgs} >= {
        ("mppi", 40, "gaussian", ()), ("mppi-cbf", 20, "paper", ()),
        ("mppi-cbf", 20, "gaussian", (("disturbance_sigma", "plant"),))}
    full = bc.MODES["full"]
    episodes = full.episodes()
    assert len(episodes) == len({(e.setup_key, e.seed) for e in episodes}) == 3 * 4 * 100 * len(cfgs)
    quick = bc.MODES["quick"]
    assert all(not (e.config.knows_disturbance and e.disturbance > 0) for e in quick.episodes())  # its solver cost
    # Exploration: tuning fields disjoint from the benchmark's, one controller, extra variants.
    assert bc.parse_variant("mppi-cbf:condition=discrete,gamma=0.3") == (
        "mppi-cbf", (("condition", "discrete"), ("gamma", 0.3)))
    args = bc.build_parser().parse_args(["--first-field", "1000", "--fields", "3", "--samples", "30", "--disturbances",
                                         "1", "--controllers", "mppi-cbf", "--no-variants", "--variant",
                                         "mppi-cbf:disturbance_sigma=plant*0.5"])
    explore = bc._mode(args).episodes()
    assert {e.seed for e in explore} == {1000, 1001, 1002} and {e.config.key for e in explore} == {
        "mppi-cbf-gaussian_N30_T20", "mppi-cbf-gaussian_N30_T20_dsig-plantx0.5"}
    half = next(e for e in explore if e.config.options)
    assert half.config.resolved_options((1.0, 1.0)) == {"disturbance_sigma": [0.5, 0.5]}
    with pytest.raises(ValueError, match="--variant: expected CONTROLLER:key=value"):
        bc.parse_variant("pid:gain=1")
    # --skip leaves out configurations by their table name (the paper form: its solver cost at 20 rows).
    skip = bc._mode(bc.build_parser().parse_args(["--samples", "30", "--skip", "MPPI-CBF (paper)", "--skip",
                                                  "MPPI, T=40"]))
    assert [c.key for c in skip.configs(30)] == [c.key for c in cfgs_30 if c.form != "paper" and c.horizon == 20]
    assert "without MPPI-CBF (paper), MPPI, T=40" in skip.describe()
    with pytest.raises(ValueError, match="--skip: expected configuration names"):
        bc._mode(bc.build_parser().parse_args(["--skip", "MPPI-CBF (papr)"]))
    # --equal-fields: the equal-compute MPPI on the first fields of the cells it is compared with.
    eq = bc._mode(bc.build_parser().parse_args(["--fields", "20", "--equal-fields", "5"]))
    target = bc.ControllerConfig("mppi-cbf", eq.equal_samples, 20)
    assert [eq.equal_fields_of(d, target) for d in (0.0, 1.0)] == [5, 5] and "equal compute on 5 fields" in eq.describe()
    assert bc._mode(bc.build_parser().parse_args(["--fields", "3", "--equal-fields", "5"])).equal_fields_of(0.0, target) == 3
    # --goal-distance: the fields' running cost; the Euclidean fields keep their keys
    geo = bc._mode(bc.build_parser().parse_args(["--fields", "2", "--goal-distance", "geodesic"]))
    scenes = [scene for scene, _ in geo.cases(2)]
    assert all(s.scenario().goal_distance[0] == "geodesic" for s in scenes) and "distance to the goal geodesic" in geo.describe()
    assert [s.key for s, _ in bc._mode(bc.build_parser().parse_args(["--fields", "2"])).cases(2)] == ["field-seed0", "field-seed1"]


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("clutter")
    threads = torch.get_num_threads()
    try:
        code = bc.main(["--quick", "--fields", "2", "--max-steps", "8", "--samples", "8", "--equal-samples", "8",
                        "--latency-fields", "1", "--workers", "1", "--out", str(out), "--quiet"])
    finally:
        torch.set_num_threads(threads)
    assert code == 0
    return out


_tables = parse_markdown_tables


def test_quick_tables_match_the_records(quick):
    records = load_records(quick / "episodes.jsonl")
    cfgs = bc.configs(8)
    assert len(records) == 2 * len(cfgs) + 2 * (len(cfgs) - 1)  # the known-disturbance variant only at d = 0
    assert {r.executor["batch_size"] for r in records} == {2} and all(r.error is None for r in records)
    det, noisy, goals = _tables((quick / "tables.md").read_text())[:3]
    assert tuple(det[0]) == bc.HEADER
    for table, d in ((det, 0.0), (noisy, 1.0)):
        rows = {(row[0], row[2]): row for row in table[1:]}
        for cfg in cfgs:
            recs = [r for r in records if r.config["key"] == cfg.key and r.disturbance == d]
            if not recs:
                continue
            row = rows[(cfg.base_name, str(cfg.horizon))]
            k, n = sum(r.outcome == "success" for r in recs), len(recs)
            lo, hi = wilson_interval(k, n)
            assert row[4] == f"{k / n:.2f} [{lo:.2f}, {hi:.2f}] {k}/{n}"
            assert row[5].endswith(f"{sum(r.collided for r in recs)}/{n}")
            assert row[10] != "-"  # the single-robot latency
        assert any("equal compute" in row[0] for row in table[1:])
    assert goals[0] == ["goal", "configuration", "measured", "met"]
    latency = load_records(quick / "latency.jsonl")
    assert len(latency) == len(cfgs) and {r.batch_size for r in latency} == {1}
    summary = json.loads((quick / "summary.json").read_text())
    assert summary["calibration"]["ladder"] and summary["durations_s"]["grid"] > 0
    for name in ("fields_dist0", "fields_dist1"):
        assert (quick / f"{name}.png").read_bytes()[:8] == PNG_MAGIC
    runs = {p.parent.name for p in (quick / "tb").glob("*/events.out.tfevents.*")}
    assert {"mppi-cbf-gaussian_T20", "mppi_T40", "mppi_T20_equal-compute"} <= runs


def test_export_writes_fields_the_cli_runs(tmp_path):
    assert bc.main(["--export", str(tmp_path / "f"), "--fields", "2"]) == 0
    paths = sorted((tmp_path / "f").glob("field_*.json"))
    assert [p.name for p in paths] == ["field_0.json", "field_1.json"]
    assert Scenario.from_json(paths[1]) == cluttered_field(1)
    out = tmp_path / "run"
    assert cli.main(["run", "--scenario", str(paths[0]), "--controller", "mppi", "--samples", "8", "--horizon", "5",
                     "--seeds", "0:1", "--max-steps", "3", "--out", str(out), "--quiet"]) == 0
    assert json.loads((out / "metrics.json").read_text())["config"]["scenario_spec"]["obstacles"] == [
        list(o) for o in cluttered_field(0).obstacles]


def test_bad_arguments(capsys):
    assert bc.main(["--quick", "--fields", "0"]) == 2
    assert "error: --fields: expected a positive integer, got 0" in capsys.readouterr().err
    assert bc.main(["--quick", "--disturbances", "-1"]) == 2
