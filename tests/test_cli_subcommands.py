"""The experiment subcommands of ``torch-mppi-cbf`` (reproduce, bench, compare, tune) and ``run --gains``, each run
from a temporary current directory: what they write lands there (never in the repository or the package), and
they need nothing from scripts/."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

from helpers import one_torch_thread

from torch_mppi_cbf.app import cli
from torch_mppi_cbf.experiments import load_records
from torch_mppi_cbf.experiments.tables import parse_markdown_tables

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCENE = {"start": [0.0, 0.0, 0.0], "goal": [3.0, 0.0], "obstacles": [[1.5, 0.3, 0.4]], "max_steps": 40}


@pytest.fixture
def cwd(tmp_path, monkeypatch):
    """A fresh current directory, with one scenario file ``scene.json``."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scene.json").write_text(json.dumps(SCENE))
    with one_torch_thread():
        yield tmp_path


def _files(root: pathlib.Path) -> set[str]:
    return {str(p.relative_to(root)).split(os.sep)[0] for p in root.iterdir()}


@pytest.mark.parametrize("argv", [["reproduce"], ["bench"], ["bench", "clutter"], ["bench", "obstacles"],
                                  ["bench", "models"], ["compare"], ["tune"]])
def test_help_of_each_subcommand(argv, capsys):
    assert cli.main([*argv, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: torch-mppi-cbf {' '.join(argv)}")


def test_top_level_help_lists_the_subcommands(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in ("run", *cli.SUBCOMMANDS))
    assert cli.main(["bench", "nope"]) == 2
    assert "invalid choice: 'nope'" in capsys.readouterr().err


def test_reproduce_smoke_writes_only_under_the_current_directory(cwd, capsys):
    code = cli.main(["reproduce", "--smoke", "--disturbance", "0", "--max-steps", "3", "--workers", "1", "--quiet",
                     "--out", "paper"])
    assert code == 0
    assert _files(cwd) == {"scene.json", "paper"}
    summary = json.loads((cwd / "paper" / "summary.json").read_text())
    assert summary["meta"]["command"].startswith("torch-mppi-cbf reproduce --smoke")
    assert {pathlib.Path(p).name for p in summary["figures"].values()} <= {p.name for p in (cwd / "paper").iterdir()}
    # every row of Table 2 counts the seed-0 episode of its configuration
    tables = parse_markdown_tables((cwd / "paper" / "tables.md").read_text())
    assert len(tables) >= 3 and all(len(t) > 1 for t in tables)
    # --update-readme without the files (a pip user has no README): an error naming the flag, nothing run
    capsys.readouterr()
    assert cli.main(["reproduce", "--smoke", "--update-readme", "--out", "again"]) == 2
    assert "error: --results: cannot read" in capsys.readouterr().err and not (cwd / "again").exists()


def test_bench_clutter_and_obstacles_quick(cwd, capsys):
    code = cli.main(["bench", "clutter", "--quick", "--fields", "1", "--max-steps", "4", "--samples", "8",
                     "--controllers", "shield,mppi-cbf", "--no-variants", "--latency-fields", "1", "--workers", "1",
                     "--quiet", "--out", "clutter"])
    assert code == 0
    records = load_records(cwd / "clutter" / "episodes.jsonl")
    assert {r.config["controller"] for r in records} == {"shield", "mppi-cbf"} and all(r.steps <= 4 for r in records)
    assert json.loads((cwd / "clutter" / "summary.json").read_text())["command"].startswith(
        "torch-mppi-cbf bench clutter --quick")
    assert cli.main(["bench", "clutter", "--export", "fields", "--fields", "2"]) == 0
    assert sorted(p.name for p in (cwd / "fields").iterdir()) == ["field_0.json", "field_1.json"]
    capsys.readouterr()
    assert cli.main(["bench", "obstacles", "--quick", "--scenes", "single", "--controllers", "mppi,blind"]) == 0
    out = capsys.readouterr().out
    assert "torch-mppi-cbf bench obstacles --quick" in out and "| single | blind | 1 |" in out
    assert _files(cwd) == {"scene.json", "clutter", "fields"}  # the obstacles table is printed only
    assert cli.main(["bench", "clutter", "--quick", "--update-docs", "--out", "x"]) == 2
    assert "error: --update-docs: cannot read" in capsys.readouterr().err and not (cwd / "x").exists()


def test_compare_on_a_scenario_file_matches_its_records(cwd, capsys):
    code = cli.main(["compare", "--scenes", "scene.json,single", "--controllers", "mppi,mppi-cbf", "--seeds", "0:2",
                     "--samples", "8", "--horizon", "4", "--max-steps", "6", "--quiet", "--out", "cmp"])
    assert code == 0
    records = load_records(cwd / "cmp" / "episodes.jsonl")
    assert len(records) == 2 * 2 * 2 and all(r.error is None and r.steps <= 6 for r in records)
    table = parse_markdown_tables((cwd / "cmp" / "table.md").read_text())[0]
    assert [tuple(r[:3]) for r in table[1:]] == [(s, c, "2") for s in ("scene.json", "single")
                                                 for c in ("MPPI, T=4", "MPPI-CBF (gaussian), T=4")]
    controller = {"MPPI, T=4": "mppi", "MPPI-CBF (gaussian), T=4": "mppi-cbf"}
    for row in table[1:]:
        scene = "file" if row[0] == "scene.json" else row[0]
        recs = [r for r in records if r.scene["name"] == scene and r.config["controller"] == controller[row[1]]]
        assert len(recs) == 2
        assert row[3].endswith(f"{sum(r.success for r in recs)}/2") and row[4].endswith(f"{sum(r.collided for r in recs)}/2")
        assert row[6].startswith(f"{min(r.min_clearance for r in recs):.3f}")
    # a resumed run reuses every record
    assert cli.main(["compare", "--scenes", "scene.json,single", "--controllers", "mppi,mppi-cbf", "--seeds", "0:2",
                     "--samples", "8", "--horizon", "4", "--max-steps", "6", "--quiet", "--out", "cmp", "--resume"]) == 0
    assert "0 episodes run, 8 reused" in capsys.readouterr().out
    for argv, message in ((["--scenes", "nowhere"], "--scenes: 'nowhere' is neither"),
                          (["--scenes", "missing.json"], "--scenes: 'missing.json'"),
                          (["--controllers", "pid"], "--controllers: expected names among"),
                          (["--seeds", "3:1"], "--seeds: expected A:B")):
        assert cli.main(["compare", *argv, "--out", "bad"]) == 2
        assert f"error: {message}" in capsys.readouterr().err
    assert _files(cwd) == {"scene.json", "cmp"}


def test_tune_on_a_scenario_file_writes_gains_that_run_uses(cwd, monkeypatch, capsys):
    assert cli.main(["tune", "--quick", "--scenes", "scene.json", "--out", "tuned"]) == 0
    summary = json.loads((cwd / "tuned" / "summary.json").read_text())
    gains = json.loads((cwd / "tuned" / "gains.json").read_text())
    assert summary["train_scenes"] == summary["heldout_scenes"] == ["scene.json"] and summary["train_fields"] == []
    assert gains["gain"] == "scalar" and gains["alpha"] == summary["after"]["alpha"] != 0.5  # Adam moved it
    assert gains["c"] == summary["after"]["c"] and summary["command"].startswith("torch-mppi-cbf tune --quick")
    built = []

    def spy(*args, **kwargs):
        built.append(real(*args, **kwargs))
        return built[-1]

    real = cli.build_controller
    monkeypatch.setattr(cli, "build_controller", spy)
    assert cli.main(["run", "--scenario", "scene.json", "--controller", "mppi-cbf", "--samples", "8", "--horizon", "4",
                     "--seeds", "0:1", "--max-steps", "3", "--gains", "tuned/gains.json", "--out", "r", "--quiet"]) == 0
    assert float(built[0].alpha.detach()) == pytest.approx(gains["alpha"])
    assert float(built[0].c.detach()) == pytest.approx(gains["c"])
    config = json.loads((cwd / "r" / "metrics.json").read_text())["config"]
    assert config["gains"] == {"file": "tuned/gains.json", "alpha": gains["alpha"], "c": gains["c"]}
    capsys.readouterr()
    (cwd / "bad.json").write_text(json.dumps({**gains, "c": -1}))
    for argv, message in ((["--gains", "bad.json"], "--gains: 'c' in 'bad.json': expected a finite number > 0"),
                          (["--gains", "scene.json"], "--gains: expected the gains.json of `torch-mppi-cbf tune`"),
                          (["--gains", "none.json"], "--gains: cannot read 'none.json'"),
                          (["--gains", "tuned/gains.json", "--c", "2"], "--gains, --c: --gains sets alpha and c"),
                          (["--gains", "tuned/gains.json", "--controller", "mppi"], "--gains: tuned gains are MPPI-CBF's")):
        assert cli.main(["run", "--scenario", "scene.json", "--controller", "mppi-cbf", "--samples", "8", "--horizon",
                         "4", "--seeds", "0:1", "--out", "bad", *argv]) == 2
        assert f"error: {message}" in capsys.readouterr().err
    assert cli.main(["tune", "--quick", "--scenes", "nowhere"]) == 2
    assert "error: --scenes: 'nowhere' is neither" in capsys.readouterr().err
    assert _files(cwd) == {"scene.json", "tuned", "r", "bad.json"}


def test_learned_gain_file_loads_into_run(cwd):
    assert cli.main(["tune", "--quick", "--gain", "mlp", "--scenes", "scene.json,single", "--out", "mlp"]) == 0
    gains = json.loads((cwd / "mlp" / "gains.json").read_text())
    assert gains["alpha"] is None and gains["mlp"]["state"] == "gain.pt" and (cwd / "mlp" / "gain.pt").exists()
    options = cli.read_gains(str(cwd / "mlp" / "gains.json"))
    import torch

    saved = torch.load(cwd / "mlp" / "gain.pt", weights_only=True)
    assert options["c"] == gains["c"]
    assert all(torch.equal(options["alpha"].state_dict()[k], v) for k, v in saved.items())
    assert cli.main(["run", "--scenario", "scene.json", "--controller", "mppi-cbf", "--samples", "8", "--horizon", "4",
                     "--seeds", "0:1", "--max-steps", "2", "--gains", "mlp/gains.json", "--out", "r", "--quiet"]) == 0


def test_subcommands_import_nothing_from_scripts(tmp_path):
    """From a directory outside the repository, with the package alone on the path: the subcommands' help and a
    tiny compare run load no module from scripts/ (nor matplotlib for --help)."""
    code = (
        "import sys\n"
        "sys.meta_path[:] = [f for f in sys.meta_path if 'editable' not in repr(f).lower()]\n"
        "import torch_mppi_cbf\n"
        "print(torch_mppi_cbf.__file__)\n"
        "from torch_mppi_cbf.app.cli import main\n"
        "codes = [main([*a, '--help']) for a in (['reproduce'], ['bench', 'clutter'], ['bench', 'obstacles'],"
        " ['bench', 'models'], ['compare'], ['tune'])]\n"
        "helped = 'matplotlib' in sys.modules\n"
        "codes.append(main(['compare', '--scenes', 'single', '--controllers', 'mppi', '--seeds', '0:1', '--samples', '4',"
        " '--horizon', '3', '--max-steps', '2', '--quiet', '--out', 'c']))\n"
        "files = [getattr(m, '__file__', None) or '' for m in list(sys.modules.values())]\n"
        "print(codes, helped, [f for f in files if 'scripts' in f.split('/')])\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}  # this checkout's package, not scripts/, tests/ or tools/
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                          check=True, timeout=300)
    lines = done.stdout.strip().splitlines()
    assert lines[0] == str(ROOT / "torch_mppi_cbf" / "__init__.py")
    assert lines[-1] == "[0, 0, 0, 0, 0, 0, 0] False []"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]
