"""scripts/reproduce_paper.py: the plan of every mode, the tables, an end-to-end --smoke run.

The end-to-end run (``--smoke``, 40 short episodes, 20 per plant, on 2 spawned workers) is made once per module; the
tests then check its files, recompute the table statistics from the raw episode records, rerun one
episode in this process to check reproducibility across processes, and resume it.
"""

from __future__ import annotations

import json
import math
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

from helpers import import_script

from torch_mppi_cbf.experiments.tables import parse_markdown_tables

from torch_mppi_cbf.experiments.episodes import run_single

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "reproduce_paper.py"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("single_traj", "cost_single", "single_plot", "multi_traj", "cost_multi", "multi_samples_0.35s",
           "multi_samples_3.5s")


rp = import_script("reproduce_paper.py")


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
    S = rp.setup
    compared = lambda gap, n, d=0.0: [S("narrow", gap, "mppi", "gaussian", n, 20, d), S("narrow", gap, "mppi", "gaussian", n, 40, d),
                                      S("narrow", gap, "shield", "gaussian", n, 20, d),
                                      S("narrow", gap, "mppi-cbf", "gaussian", n, 20, d),
                                      S("narrow", gap, "mppi-cbf", "paper", n, 20, d),
                                      S("narrow", gap, "filtered", "gaussian", n, 20, d)]  # fmt: skip
    assert quick.table_main() == [
        S("single", None, "mppi-cbf", "gaussian", 50, 20), S("single", None, "mppi-cbf", "gaussian", 10, 20),
        S("single", None, "mppi", "gaussian", 50, 20), S("single", None, "mppi", "gaussian", 10, 20),
        S("narrow", 0.2, "mppi", "gaussian", 10, 40), S("narrow", 0.2, "mppi-cbf", "gaussian", 10, 20),
        S("narrow", 0.2, "mppi", "gaussian", 50, 40), S("narrow", 0.2, "mppi-cbf", "gaussian", 50, 20)]
    assert quick.table_efficiency() == compared(0.2, 10) + compared(0.2, 50)
    assert quick.table_gap() == compared(0.1, 50) + compared(0.2, 50) + compared(0.4, 50)
    assert quick.table_efficiency(1.0) == compared(0.2, 10, 1.0) + compared(0.2, 50, 1.0)
    # Shared episodes are run once: 4 single + 2 narrow-figure configurations inside Table 2, Table 3's gap
    # 0.2 row inside Table 2; the stochastic plant doubles every table.
    assert len(quick.all_setups()) == 28 and len(quick.all_setups((0.0, 1.0))) == 56
    jobs = rp.episode_jobs(quick)
    assert len(jobs) == 56 == len({j.ident for j in jobs})
    both = rp.episode_jobs(quick, disturbances=(0.0, 1.0))
    assert len(both) == 112 == len({j.ident for j in both})
    assert {j.setup_key for j in both} - {j.setup_key for j in jobs} == {s.key for s in quick.all_setups((1.0,))}
    assert all(k.endswith("_dist1") for k in {s.key for s in quick.all_setups((1.0,))})


def test_full_plan_matches_the_brief():
    full = rp.PLANS["full"]
    assert full.seeds == 20 and full.max_steps == 200
    assert sorted(c.config.samples for c in full.table_efficiency()) == sorted(
        [n for n in (10, 20, 50, 100, 200, 500) for _ in range(6)])
    assert {rp._gap(s) for s in full.table_gap()} == {0.1, 0.2, 0.4}
    assert {s.config.samples for s in full.table_gap()} == {50}
    jobs = rp.episode_jobs(full, disturbances=(0.0, rp.DISTURBANCE))
    assert f"The full run is {len(jobs)} episodes ({len(jobs) // 2} per plant)" in rp.__doc__
    # Seed 0 of each figure configuration keeps what its figure needs: 0.35 s = step 7, 3.5 s = step 70.
    fig = {j.setup_key: j.keep for j in jobs if j.seed == 0 and (j.keep.trajectory or j.keep.sample_steps)}
    assert fig["single_mppi-cbf-gaussian_N100_T20"].sample_steps == (7,)
    assert fig["single_mppi_N500_T20"].sample_steps == () and fig["single_mppi_N500_T20"].trajectory
    assert fig["narrow-gap0.2_mppi_N50_T40"].sample_steps == (7, 70) and fig["narrow-gap0.2_mppi_N50_T40"].last_samples
    assert all(not (j.keep.trajectory or j.keep.sample_steps) for j in jobs if j.seed != 0 or j.disturbance != 0)


def test_plan_validation():
    with pytest.raises(ValueError, match="samples_figure_samples: expected one of single_samples"):
        rp.Plan("x", 1, (10,), 50, (10,), (10,), (0.2,), 10, 12)
    with pytest.raises(ValueError, match="seeds: expected a positive integer, got 0"):
        rp.Plan("x", 0, (10,), 10, (10,), (10,), (0.2,), 10, 12)


def test_update_readme_replaces_only_the_section(tmp_path):
    results = tmp_path / "results.md"
    results.write_text(f"# t\nintro\n{rp.README_START}\nold\n{rp.README_END}\ntail\n")
    rp.update_readme(str(results), "| a |\n")
    assert results.read_text() == f"# t\nintro\n{rp.README_START}\n| a |\n{rp.README_END}\ntail\n"
    results.write_text("# t\nno markers\n")
    with pytest.raises(ValueError, match="--results: expected .* to contain one '<!-- results:start -->'"):
        rp.update_readme(str(results), "x")
    # The command line fails before running anything: the results page and the README need their markers.
    readme = tmp_path / "README.md"
    readme.write_text(f"# t\n{rp.HEADLINE_START}\n{rp.HEADLINE_END}\n")
    res = _run("--smoke", "--out", str(tmp_path / "o"), "--update-readme", "--readme", str(readme),
               "--results", str(results))
    assert res.returncode == 2 and "error: --results: expected" in res.stderr
    results.write_text(f"{rp.README_START}\n{rp.README_END}\n")
    readme.write_text("# no markers\n")
    res = _run("--smoke", "--out", str(tmp_path / "o"), "--update-readme", "--readme", str(readme),
               "--results", str(results))
    assert res.returncode == 2 and "error: --readme: expected" in res.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("args", "message"), [(("--seeds", "0"), "--seeds: expected a positive integer, got 0"),
                                                (("--workers", "0"), "--workers: expected a positive integer, got 0"),
                                                (("--disturbance", "-1"), "--disturbance: expected a finite number >= 0")])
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


_tables = parse_markdown_tables


def _episodes(out) -> list[dict]:
    lines = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert lines[0]["type"] == "run" and lines[0]["schema_version"] == 1 and lines[-1]["event"] == "end"
    prov = lines[0]["provenance"]
    assert prov["versions"]["torch"] == torch.__version__ and "reproduce_paper.py" in prov["command"]
    return [r for r in lines if r["type"] == "episode"]


def test_smoke_writes_every_figure_and_table(smoke):
    out, res = smoke
    plan = rp.PLANS["smoke"]
    for name in FIGURES:
        assert (out / f"{name}.png").read_bytes()[:8] == PNG_MAGIC
    assert "Estimated duration: ~" in res.stdout and re.search(r"Duration: [\d.]+ min", res.stdout)
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["figures"]) == set(FIGURES)
    tables = _tables((out / "tables.md").read_text())
    assert len(tables) == 8  # Tables 1, 2 (pivot and all statistics), 3 for each plant
    for d, (main, pivot, eff, gap) in zip((0.0, rp.DISTURBANCE), (tables[:4], tables[4:])):
        for t, setups in ((main, plan.table_main(d)), (eff, plan.table_efficiency(d)), (gap, plan.table_gap(d))):
            assert tuple(t[0]) == rp.TABLE_COLUMNS and len(t) == 1 + len(setups)
            for row, s in zip(t[1:], setups):  # each row states its configuration
                c, gap_ = s.config, rp._gap(s)
                assert row[:7] == [s.scene.name, "-" if gap_ is None else f"{gap_:g}", c.controller,
                                   "-" if c.controller == "mppi" else c.form, str(c.samples), str(c.horizon), "0..0"]
                st = summary["configs"][s.key]["stats"]
                assert row[7] == f"{st['success_rate']:.2f} [{st['success']['ci95'][0]:.2f}, " \
                                 f"{st['success']['ci95'][1]:.2f}] {st['successes']}/1"
        assert pivot[0] == ["controller", "form", "T", "gap", "seeds", "N=10"] and len(pivot) == 7
    assert summary["tables"]["main"] == [s.key for s in plan.table_main()]
    assert summary["tables"]["main_dist1"] == [s.key for s in plan.table_main(1.0)]
    assert "### Stochastic plant, disturbance 1 per control channel" in (out / "tables.md").read_text()


def test_smoke_statistics_match_the_episode_records(smoke):
    out, _ = smoke
    plan = rp.PLANS["smoke"]
    records = _episodes(out)
    assert len(records) == len(rp.episode_jobs(plan, disturbances=(0.0, 1.0))) == 40
    summary = json.loads((out / "summary.json").read_text())
    for key, entry in summary["configs"].items():
        recs = [r for r in records if r["key"] == key]
        assert [r["seed"] for r in recs] == [0] and recs[0]["error"] is None
        assert recs[0]["disturbance"] == entry["setup"]["disturbance"]
        s = entry["stats"]
        # Recomputed from the raw records: success = reached and not collided.
        assert s["success_rate"] == np.mean([r["reached"] and not r["collided"] for r in recs])
        assert s["collision_rate"] == np.mean([r["collided"] for r in recs])
        assert 0.0 <= s["safe_fraction"] <= 1.0 and s["ms_per_step"] > 0 and s["ess"] >= 1.0
        assert all(1 <= r["steps"] <= plan.max_steps for r in recs)
        # The recorded trajectory (figure episodes) gives the recorded minimum barrier value.
        scenario = rp.Scene(entry["setup"]["scene"]["name"], entry["setup"]["scene"]["params"]).scenario()
        for r in recs:
            if "states" in r["data"]:
                xy = torch.tensor(r["data"]["states"], dtype=torch.float64)[:, :2]
                h = scenario.min_barrier(xy).min()
                assert float(h) == pytest.approx(r["min_barrier"], abs=1e-4)
                assert r["collided"] == bool(h < 0)
        cbf = entry["setup"]["config"]["controller"] == "mppi-cbf"
        assert (s["solver_ms"] is not None) == cbf  # time inside the safe-distribution layer
        if cbf:
            assert 0 < s["solver_ms"] <= s["ms_per_step"]
        # TensorBoard: one run per configuration and seed.
        assert list((out / "tb" / key / "0").glob("events.out.tfevents.*"))
    # Figure episodes keep their rollouts: step 7, and for the narrow figures the last call (12 < 70 steps).
    narrow = next(r for r in records if r["key"] == "narrow-gap0.2_mppi-cbf-gaussian_N10_T20")
    assert sorted(narrow["data"]["samples"], key=int) == ["7", str(narrow["steps"] - 1)]
    states = torch.tensor(narrow["data"]["samples"]["7"]["states"])
    assert states.shape == (10, 21, 3)
    assert torch.allclose(states[:, 0], torch.tensor(narrow["data"]["states"][7]), atol=1e-5)  # rollouts start at x_7
    # The disturbance changes the episodes (same seeds, same controllers).
    by_key = {r["key"]: r for r in records}
    assert sum(by_key[k]["total_cost"] != by_key[k + "_dist1"]["total_cost"] for k in by_key if "_dist" not in k) >= 15


def test_episode_reproducible_across_processes(smoke):
    out, _ = smoke
    records = {r["key"]: r for r in _episodes(out)}
    jobs = rp.episode_jobs(rp.PLANS["smoke"], disturbances=(0.0, 1.0))
    job = next(j for j in jobs if j.setup_key == "single_mppi-cbf-gaussian_N10_T20")
    noisy = next(j for j in jobs if j.setup_key == "narrow-gap0.1_mppi_N10_T20_dist1")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in the workers
    try:
        again = run_single(job)
        again_noisy = run_single(noisy)
    finally:
        torch.set_num_threads(threads)
    assert again.error is None
    assert again.data["states"] == records[job.setup_key]["data"]["states"]
    assert again.data["samples"] == records[job.setup_key]["data"]["samples"]
    # The plant's disturbance is seeded per episode: the same numbers in this process.
    rec = records[noisy.setup_key]
    assert (again_noisy.total_cost, again_noisy.min_barrier, again_noisy.steps) == (
        rec["total_cost"], rec["min_barrier"], rec["steps"])


def test_resume_reuses_every_episode(smoke, tmp_path):
    out, _ = smoke
    copy = tmp_path / "paper"
    subprocess.run(["cp", "-r", str(out), str(copy)], check=True)
    before = json.loads((copy / "summary.json").read_text())
    res = _run("--smoke", "--out", str(copy), "--resume", "--quiet")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "40 reused" in res.stdout and "0 to run" in res.stdout and "Estimating" not in res.stdout
    after = json.loads((copy / "summary.json").read_text())
    assert after["configs"] == before["configs"]
    assert len(_episodes(copy)) == 40
    # A record made with other gains is not reused.
    lines = (copy / "episodes.jsonl").read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if json.loads(line)["type"] == "episode")
    rec = json.loads(lines[first])
    rec["params"]["lambda_"] = 123.0
    lines[first] = json.dumps(rec)
    (copy / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    res = _run("--smoke", "--out", str(copy), "--resume", "--quiet")
    assert res.returncode == 0 and "39 reused" in res.stdout and "1 to run" in res.stdout
    assert math.isfinite(json.loads((copy / "summary.json").read_text())["meta"]["duration_s"])
