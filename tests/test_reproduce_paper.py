"""scripts/reproduce_paper.py: the plan of every mode, the statistics, the tables, an end-to-end --smoke run.

The end-to-end run (``--smoke``, 17 short episodes on 2 spawned workers) is made once per module; the
tests then check its files, recompute the table statistics from the raw episode records, rerun one
episode in this process to check reproducibility across processes, and resume it.
"""

from __future__ import annotations

import importlib.util
import json
import math
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "reproduce_paper.py"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("single_traj", "cost_single", "single_plot", "multi_traj", "cost_multi", "multi_samples_0.35s",
           "multi_samples_3.5s")


def _load():
    spec = importlib.util.spec_from_file_location("reproduce_paper", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["reproduce_paper"] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


rp = _load()


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


# ------------------------------------------------------------------------------------------------ plans
def test_modes_are_what_the_docstring_says():
    for plan in rp.PLANS.values():
        assert f"* {plan.describe()}\n" in rp.__doc__
    quick = rp.PLANS["quick"]
    assert quick.describe() == (
        "--quick: seeds 0..1; single N {50, 10}; samples figure N 50; narrow figures N {10, 50}; "
        "efficiency N {10, 50}; gaps {0.1, 0.2, 0.4} at N 50; max_steps 60")
    C = rp.Config
    five = lambda gap, n: [C("narrow", gap, "mppi", "gaussian", n, 20), C("narrow", gap, "mppi", "gaussian", n, 40),
                           C("narrow", gap, "shield", "gaussian", n, 20),
                           C("narrow", gap, "mppi-cbf", "gaussian", n, 20),
                           C("narrow", gap, "mppi-cbf", "paper", n, 20)]  # fmt: skip
    assert quick.table_main() == [
        C("single", None, "mppi-cbf", "gaussian", 50, 20), C("single", None, "mppi-cbf", "gaussian", 10, 20),
        C("single", None, "mppi", "gaussian", 50, 20), C("single", None, "mppi", "gaussian", 10, 20),
        C("narrow", 0.2, "mppi", "gaussian", 10, 40), C("narrow", 0.2, "mppi-cbf", "gaussian", 10, 20),
        C("narrow", 0.2, "mppi", "gaussian", 50, 40), C("narrow", 0.2, "mppi-cbf", "gaussian", 50, 20)]
    assert quick.table_efficiency() == five(0.2, 10) + five(0.2, 50)
    assert quick.table_gap() == five(0.1, 50) + five(0.2, 50) + five(0.4, 50)
    # Shared episodes are run once: 4 single + 2 narrow-figure configurations inside Table 2, Table 3's gap
    # 0.2 row inside Table 2.
    assert len(quick.all_configs()) == 24
    jobs = rp.episode_jobs(quick)
    assert len(jobs) == 48 == len({j.ident for j in jobs})


def test_full_plan_matches_the_brief():
    full = rp.PLANS["full"]
    assert full.seeds == 20 and full.max_steps == 200
    assert sorted(c.samples for c in full.table_efficiency()) == sorted(
        [n for n in (10, 20, 50, 100, 200, 500) for _ in range(5)])
    assert {c.gap for c in full.table_gap()} == {0.1, 0.2, 0.4} and {c.samples for c in full.table_gap()} == {50}
    jobs = rp.episode_jobs(full)
    assert f"The full run is {len(jobs)} episodes" in rp.__doc__
    # Seed 0 of each figure configuration keeps what its figure needs: 0.35 s = step 7, 3.5 s = step 70.
    fig = {j.config.key: j for j in jobs if j.seed == 0 and (j.trajectory or j.sample_steps)}
    assert fig["single_mppi-cbf-gaussian_N100_T20"].sample_steps == (7,)
    assert fig["single_mppi_N500_T20"].sample_steps == () and fig["single_mppi_N500_T20"].trajectory
    assert fig["narrow-gap0.2_mppi_N50_T40"].sample_steps == (7, 70) and fig["narrow-gap0.2_mppi_N50_T40"].last_samples
    assert all(not (j.trajectory or j.sample_steps) for j in jobs if j.seed != 0)


def test_plan_validation():
    with pytest.raises(ValueError, match="samples_figure_samples: expected one of single_samples"):
        rp.Plan("x", 1, (10,), 50, (10,), (10,), (0.2,), 10, 12)
    with pytest.raises(ValueError, match="seeds: expected a positive integer, got 0"):
        rp.Plan("x", 0, (10,), 10, (10,), (10,), (0.2,), 10, 12)


# ------------------------------------------------------------------------------------------- statistics
def _rec(seed, reached, collided, steps, h=0.5, sf=0.9, ms=3.0):
    return {"seed": seed, "reached": reached, "collided": collided, "success": reached and not collided,
            "steps": steps, "min_barrier": h, "safe_fraction": sf, "ms_per_step": ms, "solver_ms": None,
            "ess": 4.0, "failure": None, "error": None}


def test_summary_steps_over_successful_episodes_only():
    steps = [41, 37, 55, 60, 44]
    recs = [_rec(i, True, False, s, h=0.1 * i) for i, s in enumerate(steps)]
    recs += [_rec(5, True, True, 30, h=-0.2), _rec(6, False, False, 200, h=0.3)]  # collided / timed out
    s = rp.summarize_records(recs)
    assert s["success_rate"] == pytest.approx(5 / 7) and s["collision_rate"] == pytest.approx(1 / 7)
    q1, med, q3 = np.percentile(steps, [25, 50, 75])  # independent reference (linear interpolation)
    assert (s["steps_q1"], s["steps_median"], s["steps_q3"]) == pytest.approx((q1, med, q3))
    assert s["min_barrier_worst"] == pytest.approx(-0.2)
    assert s["min_barrier_median"] == pytest.approx(float(np.median([r["min_barrier"] for r in recs])))
    assert s["seeds"] == list(range(7))
    none = rp.summarize_records([_rec(0, False, False, 200)])
    assert none["steps_median"] is None and none["success_rate"] == 0.0
    cfg = rp.Config("narrow", 0.2, "mppi", "gaussian", 10, 20)
    row = rp._row(cfg, none)
    assert row[rp.TABLE_COLUMNS.index("steps to goal: median [IQR]")] == "-"
    with pytest.raises(ValueError, match="records: expected at least one episode record"):
        rp.summarize_records([])


def test_update_readme_replaces_only_the_section(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# t\nintro\n{rp.README_START}\nold\n{rp.README_END}\ntail\n")
    rp.update_readme(str(readme), "| a |\n")
    assert readme.read_text() == f"# t\nintro\n{rp.README_START}\n| a |\n{rp.README_END}\ntail\n"
    readme.write_text("# t\nno markers\n")
    with pytest.raises(ValueError, match="--readme: expected .* to contain one '<!-- results:start -->'"):
        rp.update_readme(str(readme), "x")
    # The command line fails before running anything.
    res = _run("--smoke", "--out", str(tmp_path / "o"), "--update-readme", "--readme", str(readme))
    assert res.returncode == 2 and "error: --readme: expected" in res.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("args", "message"), [(("--seeds", "0"), "--seeds: expected a positive integer, got 0"),
                                                (("--workers", "0"), "--workers: expected a positive integer, got 0")])
def test_bad_arguments(tmp_path, args, message):
    res = _run("--smoke", "--out", str(tmp_path / "o"), *args)
    assert res.returncode == 2 and f"error: {message}" in res.stderr


# ------------------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    res = _run("--smoke", "--out", str(out), "--workers", "2", "--quiet")
    assert res.returncode == 0, res.stderr[-3000:]
    return out, res


def _tables(text: str) -> list[list[list[str]]]:
    """Markdown tables of ``text`` as lists of rows (header first), separator rows dropped."""
    tables, current = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            if not re.fullmatch(r"\|(---\|)+", line):
                current.append([c.strip() for c in line.strip("|").split("|")])
        elif current:
            tables.append(current)
            current = []
    return tables


def test_smoke_writes_every_figure_and_table(smoke):
    out, res = smoke
    plan = rp.PLANS["smoke"]
    for name in FIGURES:
        assert (out / f"{name}.png").read_bytes()[:8] == PNG_MAGIC
    assert "Estimated duration: ~" in res.stdout and re.search(r"Duration: [\d.]+ min", res.stdout)
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["figures"]) == set(FIGURES)
    tables = _tables((out / "tables.md").read_text())
    main, pivot, eff, gap = tables
    for t, cfgs in ((main, plan.table_main()), (eff, plan.table_efficiency()), (gap, plan.table_gap())):
        assert tuple(t[0]) == rp.TABLE_COLUMNS and len(t) == 1 + len(cfgs)
        for row, cfg in zip(t[1:], cfgs):  # each row states its configuration
            assert row[:7] == [cfg.scenario, "-" if cfg.gap is None else f"{cfg.gap:g}", cfg.controller,
                               "-" if cfg.controller == "mppi" else cfg.form, str(cfg.samples), str(cfg.horizon),
                               "0..0"]
    assert pivot[0] == ["controller", "form", "T", "gap", "seeds", "N=10"] and len(pivot) == 6
    assert summary["tables"]["main"] == [c.key for c in plan.table_main()]


def test_smoke_statistics_match_the_episode_records(smoke):
    out, _ = smoke
    plan = rp.PLANS["smoke"]
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(records) == len(rp.episode_jobs(plan)) == 17
    summary = json.loads((out / "summary.json").read_text())
    for key, entry in summary["configs"].items():
        recs = [r for r in records if r["key"] == key]
        assert [r["seed"] for r in recs] == [0] and recs[0]["error"] is None
        s = entry["stats"]
        # Recomputed from the raw records: success = reached and not collided.
        assert s["success_rate"] == np.mean([r["reached"] and not r["collided"] for r in recs])
        assert s["collision_rate"] == np.mean([r["collided"] for r in recs])
        assert 0.0 <= s["safe_fraction"] <= 1.0 and s["ms_per_step"] > 0 and s["ess"] >= 1.0
        assert all(1 <= r["steps"] <= plan.max_steps for r in recs)
        # The recorded trajectory (figure episodes) gives the recorded minimum barrier value.
        for r in recs:
            if "states" in r:
                xy = torch.tensor(r["states"], dtype=torch.float64)[:, :2]
                h = rp.Config(**entry["config"]).scenario_obj().min_barrier(xy).min()
                assert float(h) == pytest.approx(r["min_barrier"], abs=1e-4)
                assert r["collided"] == bool(h < 0)
        cbf = entry["config"]["controller"] == "mppi-cbf"
        assert (s["solver_ms"] is not None) == cbf  # time inside the safe-distribution layer
        if cbf:
            assert 0 < s["solver_ms"] <= s["ms_per_step"]
        # TensorBoard: one run per configuration and seed.
        assert list((out / "tb" / key / "0").glob("events.out.tfevents.*"))
    # Figure episodes keep their rollouts: step 7, and for the narrow figures the last call (12 < 70 steps).
    narrow = next(r for r in records if r["key"] == "narrow-gap0.2_mppi-cbf-gaussian_N10_T20")
    assert sorted(narrow["samples"], key=int) == ["7", str(narrow["steps"] - 1)]
    states = torch.tensor(narrow["samples"]["7"]["states"])
    assert states.shape == (10, 21, 3)
    assert torch.allclose(states[:, 0], torch.tensor(narrow["states"][7]), atol=1e-5)  # rollouts start at x_7


def test_episode_reproducible_across_processes(smoke):
    out, _ = smoke
    records = {r["key"]: r for r in map(json.loads, (out / "episodes.jsonl").read_text().splitlines())}
    job = next(j for j in rp.episode_jobs(rp.PLANS["smoke"]) if j.config.key == "single_mppi-cbf-gaussian_N10_T20")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in the workers
    try:
        again = rp.run_job(job)
    finally:
        torch.set_num_threads(threads)
    assert again["error"] is None
    assert again["states"] == records[job.config.key]["states"]
    assert again["samples"] == records[job.config.key]["samples"]


def test_resume_reuses_every_episode(smoke, tmp_path):
    out, _ = smoke
    copy = tmp_path / "paper"
    subprocess.run(["cp", "-r", str(out), str(copy)], check=True)
    before = json.loads((copy / "summary.json").read_text())
    res = _run("--smoke", "--out", str(copy), "--resume", "--quiet")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "17 reused" in res.stdout and "0 to run" in res.stdout and "Estimating" not in res.stdout
    after = json.loads((copy / "summary.json").read_text())
    assert after["configs"] == before["configs"]
    assert len((copy / "episodes.jsonl").read_text().splitlines()) == 17
    # A record made with other gains is not reused.
    lines = (copy / "episodes.jsonl").read_text().splitlines()
    rec = json.loads(lines[0])
    rec["params"]["lambda_"] = 123.0
    (copy / "episodes.jsonl").write_text("\n".join([json.dumps(rec)] + lines[1:]) + "\n")
    res = _run("--smoke", "--out", str(copy), "--resume", "--quiet")
    assert res.returncode == 0 and "16 reused" in res.stdout and "1 to run" in res.stdout
    assert math.isfinite(json.loads((copy / "summary.json").read_text())["meta"]["duration_s"])
