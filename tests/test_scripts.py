"""The benchmark and experiment scripts run (in their smallest modes) and print what they claim."""

from __future__ import annotations

import math
import os
import re
import sys

import pytest
import torch
from helpers import run_script


def test_bench_solver_smoke(capsys):
    run_script("bench_solver.py")["main"](["--sizes", "16", "--Js", "1,3", "--max-cvx-batch", "16", "--no-write", "--threads", "1"])
    out = capsys.readouterr().out
    rows = re.findall(r"^\| (float32|float64) \| (\d) \| 16 \| ([\d.]+) \| ([\d.]+) \| (\d+)x \|", out, flags=re.M)
    assert {(r[0], r[1]) for r in rows} == {(d, j) for d in ("float32", "float64") for j in ("1", "3")}
    for _, _, native_ms, cvx_ms, ratio in rows:
        # the printed times are rounded (native to 3 decimals, cvxpylayers to 1), the ratio is computed from
        # the unrounded times: it lies between the ratios of the rounding intervals' ends (how long the solves
        # take is the machine's business, not the test's)
        native, cvx = float(native_ms), float(cvx_ms)
        assert native >= 0 and cvx >= 0
        lo = max(0.0, cvx - 0.05) / (native + 0.0005)
        hi = (cvx + 0.05) / (native - 0.0005) if native > 0.0005 else math.inf
        assert lo - 0.5 <= int(ratio) <= hi + 0.5, (ratio, native, cvx)


def test_bench_solver_general_suite(capsys):
    """``--suite general``: a row per (m, J) of the quick grid, and the native solution within 1e-5 of
    cvxpylayers on every instance both report solved (most of them)."""
    run_script("bench_solver.py")["main"](["--suite", "general", "--quick", "--sizes", "12", "--max-cvx-batch", "12", "--no-write",
                                           "--threads", "1"])  # fmt: skip
    out = capsys.readouterr().out
    rows = re.findall(r"^\| (\d) \| (\d) \| 12 \| [\d.]+ \| [\d.]+ \| \d+x \| ([\d.e+-]+) \| (\d+)/12 \|", out, flags=re.M)
    assert {(r[0], r[1]) for r in rows} == {(m, j) for m in ("2", "3") for j in ("2", "5")}, out
    for _, _, diff, solved in rows:
        assert float(diff) <= 1e-5 and int(solved) >= 8, (diff, solved)


def test_bench_solver_models_suite(capsys):
    """``--suite models --quick``: a row per model, the native solution within 1e-5 of cvxpylayers where both solve."""
    run_script("bench_solver.py")["main"](["--suite", "models", "--quick", "--Js", "4", "--sizes", "10", "--max-cvx-batch", "10",
                                           "--no-write", "--threads", "1"])  # fmt: skip
    out = capsys.readouterr().out
    rows = re.findall(r"^\| ([a-z-]+) \| 8 \| 10 \| [\d.]+ \| [\d.]+ \| \d+x \| ([\d.e+-]+) \| (\d+)/10 \|", out, flags=re.M)
    assert {r[0] for r in rows} == {"double-integrator", "dynamic-unicycle"}, out
    for _, diff, solved in rows:
        assert float(diff) <= 1e-5 and int(solved) >= 7, (diff, solved)


def test_forms_monte_carlo_quick(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["forms_monte_carlo.py", "--quick"])
    table = run_script("forms_monte_carlo.py")["main"]()
    rows = [line.split("|")[1:-1] for line in table.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert len(rows) == 10
    for label, form, spread, measured, se, predicted in ([c.strip() for c in r] for r in rows):
        measured, se, predicted = float(measured), float(se), float(predicted)
        if float(spread) == 0.0:  # scale collapsed along a: every sample sits on the boundary
            assert measured == 0.0, label
            continue
        assert abs(measured - predicted) <= 4 * max(se, 1e-12), (label, form)
        if form == "gaussian":
            assert predicted == pytest.approx(0.002)


def test_check_cuda_runs_without_cuda(capsys):
    import torch

    code = run_script("check_cuda.py")["main"]()
    assert code == 0
    if not torch.cuda.is_available():
        assert "CUDA is not available" in capsys.readouterr().out


def test_tune_alpha_tiny(capsys, tmp_path):
    run_script("tune_alpha.py")["main"](
        ["--controllers", "mppi-cbf", "--scenarios", "single", "--alphas", "5", "--lambdas", "1",
         "--samples", "8", "--seeds", "2", "--max-steps", "5", "--horizon", "5"]
    )
    out = capsys.readouterr().out
    assert "mppi-cbf" in out and "single" in out
    run_script("tune_alpha.py")["main"](
        ["--controllers", "mppi-cbf", "--scenarios", "single,crossing", "--from-rest", "--alphas", "10", "--lambdas", "1",
         "--samples", "8", "--seeds", "1", "--max-steps", "3", "--horizon", "3"]
    )
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| mppi-cbf")]
    # crossing has no from-rest case; single has both, the limits named in the scene's key
    assert len(rows) == 3 and sum("u_min" in r for r in rows) == 1 and not any("crossing" in r and "u_min" in r for r in rows)
    script = run_script("tune_alpha.py")
    with pytest.raises(SystemExit):  # --option needs NAME=FLOAT
        script["main"](["--controllers", "mppi-cbf", "--option", "spread_floor"])
    script["main"](["--controllers", "mppi-cbf", "--scenarios", "single", "--alphas", "10", "--lambdas", "1", "--samples", "8",
                    "--seeds", "1", "--max-steps", "2", "--horizon", "3", "--option", "delta=0.05", "--out", str(tmp_path)])
    assert any(line.startswith("| mppi-cbf | single") for line in capsys.readouterr().out.splitlines())
    import json
    from statistics import NormalDist

    recs = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    recs = [r for r in recs if "outcome" in r]
    # the controller was built with the option: c = Phi^-1(1 - delta) of delta = 0.05, not of the default 0.002
    assert recs and all(r["params"]["c"] == pytest.approx(NormalDist().inv_cdf(0.95), rel=1e-5) for r in recs)


def test_step_times_prints_each_step_and_the_stage_shares(capsys):
    """``scripts/step_times.py``: one line per control step with its time and the shares of the step's programs
    per stage of the native solver (summing to 100%), and the mean of the step times."""
    import torch

    run_script("step_times.py")["main"](["--envs", "2", "--steps", "3", "--samples", "8", "--horizon", "3"])
    assert torch.is_grad_enabled()  # the script's no_grad is a context, not a global change
    out = capsys.readouterr().out
    lines = re.findall(r"^(\d+) \| (\d+) \| (.*)$", out, flags=re.M)
    assert [int(k) for k, _, _ in lines] == [0, 1, 2]
    from torch_mppi_cbf.solver.native import NativeSafeDistribution

    for _, _, shares in lines:
        values = [float(v.strip().rstrip("%")) for v in shares.split("|")]
        assert len(values) == len(NativeSafeDistribution.STAGES) and abs(sum(values) - 100.0) <= 0.3
    mean = float(re.search(r"^mean (\d+) ms per control step over 3 steps$", out, flags=re.M).group(1))
    assert abs(mean - sum(int(ms) for _, ms, _ in lines) / 3) <= 1.0


def test_bench_temperature_quick_rows_ess_and_scale_invariance(tmp_path, capsys):
    """scripts/bench_temperature.py --quick end to end: a row per (scene kind, controller, temperature) with its
    2 episodes; ``lambda_="auto"`` reaches its ESS target (0.3 K = 2.4 of K = 8); and the cost times 100 (the
    scaled family) leaves the episodes of ``lambda_="auto"`` unchanged and makes a fixed ``lambda = 10`` the same
    as ``lambda = 0.1`` on the unscaled cost (the weights ``softmax(-S / lambda)`` see ``S / lambda`` only)."""
    from torch_mppi_cbf.experiments import load_records

    path = tmp_path / "t.jsonl"
    script = run_script("bench_temperature.py")
    stats = script["main"](["--quick", "--no-write", "--families", "paper,scaled", "--temperatures", "0.1,10,auto 0.3",
                            "--results", str(path)])
    out = capsys.readouterr().out
    assert "Command: `python scripts/bench_temperature.py --quick" in out
    kinds = ("single", "narrow", "single, cost x100", "fields, cost x100")
    assert set(stats) == {(k, c, t) for k in kinds for c in ("MPPI", "MPPI-CBF") for t in ("0.1", "10", "auto 0.3")}
    assert all(s["n"] == 2 and s["errors"] == 0 for s in stats.values())
    for ctrl in ("MPPI", "MPPI-CBF"):
        assert stats[("single", ctrl, "auto 0.3")]["ess"] == pytest.approx(2.4, rel=1e-6)
    rows = {}
    for rec in load_records(path):
        scaled = rec.scene["params"].get("cost_scale", 1.0) != 1.0
        rows[(rec.scene["name"], scaled, rec.config["controller"], str(rec.config["options"]["lambda_"]), rec.seed)] = rec
    compared = 0
    for (name, scaled, ctrl, lam, seed), rec in rows.items():
        if name != "single" or not scaled:
            continue
        twin = rows[(name, False, ctrl, {"10.0": "0.1", "auto": "auto"}.get(lam, ""), seed)] if lam != "0.1" else None
        if twin is None:
            continue
        assert rec.total_cost == pytest.approx(twin.total_cost, rel=1e-4) and rec.ess == pytest.approx(twin.ess, rel=1e-4)
        compared += 1
    assert compared == 8  # 2 controllers x (lambda 10, auto) x 2 seeds


def test_bench_autograd_rows_quick_checks_the_one_pass_jacobian_against_the_per_row_loop(capsys):
    mod = run_script("bench_autograd_rows.py")
    assert mod["main"](["--quick", "--no-write"]) == 0  # it exits with a message where the two disagree
    assert "| hocbf rows" in capsys.readouterr().out
    # the reference itself: against hocbf_autograd on a second scene (the script's check, made here independently)
    model, barrier, _, xs, us = mod["scene"](3, 5, seed=1)
    k = mod["LinearClassK"](torch.tensor(2.0))
    for got, ref in zip(mod["hocbf_autograd"](barrier, model, xs, us, 0.3, k), mod["per_row_hocbf"](barrier, model, xs, us, 0.3, k)):
        torch.testing.assert_close(got.detach(), ref, rtol=1e-4, atol=1e-4)


def test_bench_pendulum_quick():
    """gymnasium's Pendulum-v1 (extra [sim]): every controller runs its episode, its actions within the torque
    limits and finite, and the script's model is the environment's own step."""
    gym = pytest.importorskip("gymnasium")
    mod = run_script("bench_pendulum.py")
    env = gym.make("Pendulum-v1")
    env.reset(seed=5)
    x = torch.tensor(env.unwrapped.state, dtype=torch.float64)
    for u in (-2.0, 0.7, 2.0):
        env.step([u])
        x = mod["pendulum_step"](x, torch.tensor([u], dtype=torch.float64))
        torch.testing.assert_close(x, torch.tensor(env.unwrapped.state, dtype=torch.float64), rtol=1e-6, atol=1e-6)
    # the condition at alpha = 5 on the executed step: dh/dt = (h1 - h0) / dt >= -alpha h0 on both rows
    outside, dt, alpha = mod["outside_decay"], mod["DT"], mod["SLOW_ALPHA"]
    edge = 4.0 + dt * alpha * (6.0 - 4.0)  # row 6 - theta_dot decays at exactly -alpha h
    assert not outside(4.0, edge - 1e-6) and outside(4.0, edge + 1e-6)
    assert not outside(-4.0, -edge + 1e-6) and outside(-4.0, -edge - 1e-6)  # the other row, mirrored
    assert not outside(4.0, 3.9) and outside(0.0, -1.6)  # receding; towards -6 faster than alpha (6 - 0) dt = 1.5
    out = mod["main"](["--quick", "--no-write"])
    assert set(out) >= set(mod["VARIANTS"][:-1])
    for runs in out.values():
        assert len(runs) == 1 and all(math.isfinite(r["return"]) and r["umax"] <= 2.0 and 0 <= r["outside"] <= 1 for r in runs)


def test_count_ops_quick_attributes_every_operation_to_a_part():
    """The op counter's parts add up to the total and MPPI issues none of MPPI-CBF's parts (the counter itself:
    tests/test_op_count.py)."""
    mod = run_script("count_ops.py")
    out = mod["main"](["--quick"])
    assert len(out) == 12
    for (case, label, K), r in out.items():
        ops = r["ops"]
        assert abs(sum(ops[p] for p in mod["PARTS"]) - ops["total"]) < 1e-9
        assert r["ms"] > 0
        if label == "MPPI":
            assert ops["solve"] == ops["rows"] == ops["status"] == 0 and ops["rest"] > 0
        elif label == "FilteredMPPI":  # the filter is no safe-distribution program
            assert ops["solve"] == 0 and ops["rows"] > 0
        else:
            assert ops["solve"] > 0 and ops["rows"] > 0 and ops["total"] > out[case, "MPPI", K]["ops"]["total"]


def test_bench_layout_quick_times_every_operation_in_both_layouts():
    """scripts/bench_layout.py --quick: a row per operation, positive times in both layouts, the ratio their quotient."""
    script = run_script("bench_layout.py")
    rows, book = script["main"](["--quick"])
    assert len(rows) == 10 and len({r[0] for r in rows}) == 10
    for _, inner, outer, ratio in rows:
        assert float(inner) > 0 and float(outer) > 0
        assert abs(float(ratio) - float(inner) / float(outer)) <= 0.05 + 0.05 * float(inner) / float(outer)
    # the bookkeeping table: a positive time per operation; its two forms of the bound lo agree
    assert len(book) == 11 and all(float(us) > 0 for _, us in book)
    ops = dict(script["bookkeeping"](16, 5))
    torch.testing.assert_close(ops["lo, float: (b s + s - 1) / k+, max over rows"](),
                               ops["lo, masked: where(k > 0, b / k, -inf).amax(-1)"](), rtol=0, atol=0)


def test_ab_checkout_against_this_checkout_gives_the_same_actions():
    """scripts/ab_checkout.py with --old this very checkout: every controller's action identical, positive times."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    rows = run_script("ab_checkout.py")["main"](["--old", root, "--samples", "8", "--cases", "unicycle", "--rounds", "1"])
    assert [r[2] for r in rows] == ["MPPI", "FilteredMPPI", "MPPI-CBF", "MPPI-CBF, paper"]
    assert all(float(r[3]) > 0 and float(r[4]) > 0 and float(r[6]) == 0.0 for r in rows)


def test_ab_checkout_solver_against_this_checkout_gives_the_same_points():
    """scripts/ab_checkout.py --solver with --old this very checkout: identical solutions, positive times."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    rows = run_script("ab_checkout.py")["main"](["--old", root, "--solver", "--quick", "--samples", "40", "--cases", "double,general-m3-J4",
                                                 "--rounds", "1"])  # fmt: skip
    assert [r[0] for r in rows] == ["double", "general-m3-J4"] and [int(r[1]) for r in rows] == [40, 40]
    assert all(float(r[3]) > 0 and float(r[4]) > 0 and float(r[6]) == 0.0 for r in rows)
    with pytest.raises(SystemExit):  # a general pool is a solver pool only
        run_script("ab_checkout.py")["main"](["--old", root, "--cases", "general-m3-J4"])


def test_count_ip_quick_counts_iterations_and_operations():
    """The interior point's counter: operations per iteration and polish are positive and the same whatever the
    instances (fixed shapes of one family), the early exit runs fewer iterations than the budget with a
    shrinking batch, and every instance it counts is one the solver routes to the interior point."""
    mod = run_script("count_ip.py")
    out = mod["main"](["--quick"])
    assert set(out) == set(mod["QUICK"])
    for (form, m, J), r in out.items():
        assert r is not None and r["n"] > 0 and r["converged"] == r["n"]
        assert r["per_iter"] > 0 and r["polish"] > 0 and r["ms"] > 0
        assert 0 < r["iters"] <= 40 and 0 < r["share"] <= 1.0
        again = mod["ip_instances"](form, m, J, 60)
        assert again[0].shape[0] == r["n"]


def test_bench_grad_quick_times_both_modes_with_finite_gradients():
    """Every robot's call timed without and with the gradient (the script raises on a non-finite one)."""
    mod = run_script("bench_grad.py")
    ms = mod["main"](["--quick"])
    cases = {case for case, _ in ms}
    assert cases == {"unicycle", "double integrator, hocbf, limit rows", "dynamic unicycle, hocbf, limit rows"}
    assert all(ms[c, False] > 0 and ms[c, True] > 0 for c in cases)


def test_count_stage_ops_quick_attributes_the_highway_calls_to_stages():
    """The stage counter on highway-env (extra [sim]): every control call counted and timed once, the first
    stage runs in every horizon step and serves programs, the stages' operations are part of the total, the
    wrapped methods are restored (the counter itself: tests/test_op_count.py)."""
    pytest.importorskip("highway_env")
    from torch_mppi_cbf.controllers.mppi_cbf import MPPICBF
    from torch_mppi_cbf.solver.native import NativeSafeDistribution

    before = MPPICBF.forward, [type(s).solve for s in NativeSafeDistribution.STAGES]
    mod = run_script("count_stage_ops.py")
    probe, records = mod["main"](["--quick"])
    assert (MPPICBF.forward, [type(s).solve for s in NativeSafeDistribution.STAGES]) == before
    assert probe.calls == len(probe.times) == 2 and len(records) == 1 and not records[0].crashed
    assert probe.stage_calls["parallel rows"] == 2 * 4  # the first stage: every horizon step (T = 4) of both calls
    assert probe.served["parallel rows"] > 0 and probe.ops["parallel rows"] > 0 and probe.ops["other"] > 0
    assert set(probe.ops) <= {s.name for s in NativeSafeDistribution.STAGES} | {"other"}
