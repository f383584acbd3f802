"""Learn MPPI-CBF's class-K gain alpha and trust-region constant c by gradient through the closed loop.

Training scenes: random cluttered fields of the package's generator (``cluttered_field(seed)``, seeds
``0 .. F-1``, 20 obstacles) plus the built-in ``single`` and ``narrow``. Held-out scenes: fields with seeds
``1000 ..`` (never trained on), each run with the held-out controller seeds ``10000 ..`` (training uses
``0 ..``). Training (:func:`torch_mppi_cbf.tuning.fit`): Adam on ``log alpha`` and ``log c`` (or the
weights of a learned gain, ``--gain mlp``, :class:`~torch_mppi_cbf.tuning.ClassKNet`), cosine-annealed
learning rate, truncated backpropagation through episodes of all training scenes at once, windows of
``--window`` control steps, loss ``w_cost cost + w_safety safety + w_progress progress``
(:mod:`torch_mppi_cbf.tuning`). Evaluation before and after (and for a grid of scalar alphas with
``--grid``): full held-out episodes (:func:`~torch_mppi_cbf.tuning.evaluate`; deadlocked = not reached and
less than 0.25 m closer to the goal over the last 40 steps).

**Your scenes**: ``--scenes A,B,...`` (built-in names or scenario ``.json`` files, one model, cost and set of
limits for all) replaces the training scenes, ``--heldout-scenes`` the held-out set (default: the ``--scenes``
themselves, run with the held-out controller seeds; then "held-out" means unseen sampling noise only).

Writes, under ``--out`` (default ``runs/tune``, ``runs/tune/mlp`` with ``--gain mlp``): TensorBoard scalars
(``tb/``: loss terms, alpha, c, gradient norms per iteration), ``loss.png`` (the loss curve and the
gains), ``episodes.jsonl`` (one record per held-out episode), ``summary.json`` (``before``, ``after``
and ``grid`` blocks with alpha, c, success / collision / deadlock / timeout rates, Wilson 95% intervals and
median steps; the configuration, the command, machine, versions and duration) and ``gains.json``, the tuned
gains as ``torch-mppi-cbf run --gains`` reads them (:func:`gains_file`; with ``--gain mlp`` it points to the
network's weights, ``gain.pt``).

    torch-mppi-cbf tune --scenes my_scene.json --out runs/tune-mine
    torch-mppi-cbf run --scenario my_scene.json --controller mppi-cbf --samples 30 --horizon 20 --seeds 0:5 \\
        --gains runs/tune-mine/gains.json --out runs/mine

The full runs (measured on 2 shared cores at load average 8 to 12, one torch thread: the scalar run 15
minutes, 10 of them training; the held-out grid adds 1 to 3 minutes per alpha, 31 minutes with the grid
below; the MLP run 21 minutes)::

    torch-mppi-cbf tune --grid 0.5,1,2,5,10,20   # scalar alpha, c from alpha0 = 0.5, then a grid of alphas
    torch-mppi-cbf tune --gain mlp               # the learned gain, same scenes, budget and held-out set
    torch-mppi-cbf tune --grid-only --grid 2,5,10 --grid-c 1.6452726125717163 --out runs/tune/grid_c1645
    torch-mppi-cbf tune --table runs/tune/summary.json runs/tune/mlp/summary.json runs/tune/grid_c1645/grid.json
    torch-mppi-cbf tune --quick                  # smoke test, well under a minute
    torch-mppi-cbf tune --bench-step --bench-output BENCHMARKS.md  # time one tuning step, write its section

(``python scripts/tune.py`` in the repository is the same command, writing ``--bench-step`` into its BENCHMARKS.md.)

``lambda_`` is not learned: it is a plain float option of the controllers, not a parameter (a learnable
``log_lambda`` belongs in the controller base class), and at the default ``lambda = 1`` the weights are
nearly one-hot on these costs, so its gradient is tiny and noisy.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from torch_mppi_cbf.experiments.fields import cluttered_field
from torch_mppi_cbf.experiments.stats import wilson_interval
from torch_mppi_cbf.experiments.tables import write_section
from torch_mppi_cbf.solver.safe_distribution import chance_constant
from torch_mppi_cbf.sim.scenarios import Scenario
from torch_mppi_cbf.tuning import ClassKNet, ClosedLoop, SceneBatch, evaluate, fit

PROG = "torch-mppi-cbf tune"
HELDOUT_FIELD_SEED, HELDOUT_CTRL_SEED = 1000, 10_000
BENCH_START, BENCH_END = "<!-- tune_step:start -->", "<!-- tune_step:end -->"


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    """The options (``prog``: the command shown in the usage line and recorded with the results)."""
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--gain", choices=("scalar", "mlp"), default="scalar", help="scalar alpha or a learned gain k(h, x)")
    p.add_argument("--alpha0", type=float, default=0.5, help="starting alpha (the MLP's starting gain)")
    p.add_argument("--c0", type=float, default=chance_constant(0.002), help="starting c (default Phi^-1(1 - 0.002))")
    p.add_argument("--c-min", type=float, default=chance_constant(0.05),
                   help="lower bound of c (default Phi^-1(0.95): at least 95%% per-row confidence)")
    p.add_argument("--iterations", type=int, default=60)
    p.add_argument("--lr", type=float, default=0.2, help="Adam learning rate of log alpha, log c (and the MLP's log scale)")
    p.add_argument("--lr-net", type=float, default=0.03, help="Adam learning rate of the MLP's weights")
    p.add_argument("--window", type=int, default=10, help="control steps per iteration")
    p.add_argument("--episode-steps", type=int, default=160, help="training episode length")
    p.add_argument("--min-active", type=float, default=0.25, help="new training episodes below this share of running scenes")
    p.add_argument("--max-grad-norm", type=float, default=0.3, help="gradient clipping norm")
    p.add_argument("--gain-penalty", type=float, default=0.01, help="weight of the mean gain in the loss")
    p.add_argument("--weights", default="0.001,0.1,1", help="cost,safety,progress weights of the loss")
    p.add_argument("--samples", type=int, default=30)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--scenes", default=None, metavar="A,B,...",
                   help="training scenes: built-in names or scenario .json files (default: --train-fields random "
                   "fields plus single and narrow)")
    p.add_argument("--heldout-scenes", default=None, metavar="A,B,...",
                   help="held-out scenes, as --scenes (default: the --scenes, or --heldout-fields random fields)")
    p.add_argument("--train-fields", type=int, default=14, help="training fields (plus single and narrow)")
    p.add_argument("--heldout-fields", type=int, default=24)
    p.add_argument("--heldout-base", type=int, default=HELDOUT_FIELD_SEED,
                   help="first held-out field seed (e.g. 500 for a validation set)")
    p.add_argument("--heldout-seeds", type=int, default=2, help="controller seeds per held-out field")
    p.add_argument("--grid", default="", help="comma-separated scalar alphas to evaluate on the held-out set")
    p.add_argument("--grid-c", type=float, default=None,
                   help="c of the grid's alphas (default the tuned c: the grid then differs from the tuned gains in alpha only)")
    p.add_argument("--grid-only", action="store_true",
                   help="no training: evaluate the --grid alphas at --grid-c on the held-out set, write grid.json and exit")
    p.add_argument("--out", default=None, help="output directory (default runs/tune, runs/tune/mlp for --gain mlp)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="tiny smoke configuration")
    p.add_argument("--bench-step", action="store_true", help="time one tuning step (E=16, H=20, K=64, T=20) and exit")
    p.add_argument("--bench-output", default=None, metavar="PAGE",
                   help="--bench-step: also write the timing into PAGE between its tune_step markers")
    p.add_argument("--replot", metavar="SUMMARY", help="redraw loss.png next to a summary.json from its history and exit")
    p.add_argument("--table", metavar="SUMMARY", nargs="+", help="print the held-out results of summary.json files as a markdown table and exit")
    return p


def parse(argv, prog: str = PROG, defaults: dict | None = None) -> argparse.Namespace:
    """The parsed and checked options (``SystemExit`` with argparse's message for a bad one)."""
    p = build_parser(prog)
    p.set_defaults(**(defaults or {}))
    a = p.parse_args(argv)
    if not 0 < a.c_min <= a.c0:
        p.error(f"--c-min: expected 0 < c_min <= c0 = {a.c0:g}, got {a.c_min:g}")
    if a.grid_c is not None and not (math.isfinite(a.grid_c) and a.grid_c > 0):
        p.error(f"--grid-c: expected a finite c > 0, got {a.grid_c:g}")
    try:
        grid = [float(v) for v in a.grid.split(",") if v.strip()]
    except ValueError:
        p.error(f"--grid: expected comma-separated floats, got {a.grid!r}")
    if any(not (math.isfinite(g) and g > 0) for g in grid):
        p.error(f"--grid: expected positive alphas, got {a.grid!r}")
    if a.grid_only and (not grid or a.grid_c is None):
        p.error("--grid-only: needs --grid and --grid-c")
    if a.out is None:
        a.out = "runs/tune" if a.gain == "scalar" else "runs/tune/mlp"
    if a.quick:
        a.iterations, a.window, a.episode_steps, a.samples, a.horizon = 3, 4, 8, 8, 8
        a.train_fields, a.heldout_fields, a.heldout_seeds = 1, 2, 1
    return a


def scene_list(text: str, flag: str) -> list[tuple[str, Scenario]]:
    """``"single,my.json"`` -> ``[(label, Scenario)]``: built-in names and scenario ``.json`` files.

    Raises:
        ValueError: naming ``flag``, for an empty list, an unknown name or a file that does not load.
    """
    from torch_mppi_cbf.sim.scenarios import BUILTIN_SCENARIOS

    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise ValueError(f"{flag}: expected comma-separated built-in scene names or .json files, got {text!r}")
    out = []
    for name in names:
        if name in BUILTIN_SCENARIOS:
            out.append((name, Scenario.builtin(name)))
        elif name.endswith(".json"):
            try:
                out.append((name, Scenario.from_json(name)))
            except (OSError, ValueError) as err:
                raise ValueError(f"{flag}: {name!r}: {err}") from None
        else:
            raise ValueError(f"{flag}: {name!r} is neither a built-in scene {sorted(BUILTIN_SCENARIOS)} nor a .json file")
    return out


def scenes_of(a) -> tuple[SceneBatch, SceneBatch]:
    """Training scenes (``--scenes``, else fields, single, narrow) and held-out scenes (``--heldout-scenes``, else
    the ``--scenes``, else fields); step limits cut short to 12 with --quick. Sets ``a.train_labels`` and
    ``a.heldout_labels``."""
    dense = {} if not a.quick else {"num_obstacles": 6, "max_steps": 12}
    if a.scenes is not None:
        train_named = scene_list(a.scenes, "--scenes")
    else:
        train_named = [(f"field {s}", cluttered_field(s, **dense)) for s in range(a.train_fields)]
        train_named += [("single", Scenario.builtin("single")), ("narrow", Scenario.builtin("narrow"))]
    if a.heldout_scenes is not None:
        held_named = scene_list(a.heldout_scenes, "--heldout-scenes")
    elif a.scenes is not None:
        held_named = list(train_named)
    else:
        held_named = [(f"field {a.heldout_base + s}", cluttered_field(a.heldout_base + s, **dense))
                      for s in range(a.heldout_fields)]
    if a.quick:
        train_named = [(n, dataclasses.replace(s, max_steps=min(12, s.max_steps))) for n, s in train_named]
        held_named = [(n, dataclasses.replace(s, max_steps=min(12, s.max_steps))) for n, s in held_named]
    a.train_labels, a.heldout_labels = [n for n, _ in train_named], [n for n, _ in held_named]
    try:
        train = SceneBatch.from_scenarios([s for _, s in train_named])
    except ValueError as err:
        raise ValueError(f"--scenes: {err}") from None
    try:
        held = SceneBatch.from_scenarios([s for _, s in held_named])
    except ValueError as err:
        raise ValueError(f"--heldout-scenes: {err}") from None
    return train, held


def gains_file(path: Path, gain: str, alpha: float | None, c: float, net: ClassKNet | None = None,
               command: str = "") -> dict:
    """Write the tuned gains as ``torch-mppi-cbf run --gains`` reads them; returns the JSON object::

        {"kind": "torch_mppi_cbf.gains", "schema": 1, "controller": "mppi-cbf", "gain": "scalar", "alpha": A,
         "c": C, "command": ...}

    With ``gain = "mlp"``: ``"alpha": null`` and ``"mlp": {"hidden", "h_scale", "state": "gain.pt"}``, the
    :class:`~torch_mppi_cbf.tuning.ClassKNet` whose ``state_dict`` is saved next to the file (``state`` is
    relative to the file's folder).
    """
    data = {"kind": "torch_mppi_cbf.gains", "schema": 1, "controller": "mppi-cbf", "gain": gain,
            "alpha": None if alpha is None else float(alpha), "c": float(c), "command": command}
    if net is not None:
        state = path.with_name("gain.pt")
        torch.save(net.state_dict(), state)
        data["mlp"] = {"hidden": net.net[0].out_features, "h_scale": net.h_scale, "state": state.name}
    path.write_text(json.dumps(data, indent=2) + "\n")
    return data


def held_out(a, held: SceneBatch, label: str, gain, c: float, records: list) -> dict:
    """Evaluate the gains on every held-out field and controller seed; appends episode records."""
    outcomes = []
    for s in range(a.heldout_seeds):
        ctrl = held.controller(num_samples=a.samples, horizon=a.horizon, alpha=gain, c=c)
        ev = evaluate(ctrl, held, seed=HELDOUT_CTRL_SEED + s)
        outcomes.append(ev)
        for e in range(held.num_envs):
            records.append({
                "phase": label, **_scene_id(a, e), "controller_seed": HELDOUT_CTRL_SEED + s,
                "reached": bool(ev.reached[e]), "collided": bool(ev.collided[e]), "deadlocked": bool(ev.deadlocked[e]),
                "timed_out": bool(ev.timed_out[e]), "steps": int(ev.steps[e]), "min_barrier": float(ev.min_barrier[e]),
            })  # fmt: skip
    cat = lambda name: torch.cat([getattr(ev, name) for ev in outcomes])  # noqa: E731
    success, n = cat("reached") & ~cat("collided"), len(outcomes) * held.num_envs
    steps = cat("steps")[success]
    block = {"alpha": gain if isinstance(gain, float) else None, "gain": "scalar" if isinstance(gain, float) else "mlp", "c": c}
    for key, flag in (("success", success), ("collision", cat("collided")), ("deadlock", cat("deadlocked")), ("timeout", cat("timed_out"))):
        k = int(flag.sum())
        block[f"{key}_rate"], block[f"{key}_ci95"] = k / n, [round(v, 4) for v in wilson_interval(k, n)]
    block.update(episodes=n, median_steps=float(steps.double().median()) if steps.numel() else None,
                 min_barrier=float(cat("min_barrier").min()))  # fmt: skip
    print(f"[{label}] " + ", ".join(f"{k}={v}" for k, v in block.items()), flush=True)
    return block


def _scene_id(a, e: int) -> dict:
    """The record's scene: ``field_seed`` of a generated held-out field, else ``scene`` (the name or file)."""
    if a.scenes is None and a.heldout_scenes is None:
        return {"field_seed": a.heldout_base + e}
    return {"scene": a.heldout_labels[e]}


def commit() -> str:
    """The checkout's ``git describe --always --dirty`` (``"unknown"`` outside a git checkout)."""
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=10, check=False)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def plot(records: list[dict], weights: dict[str, float], path: Path, gain: str, alpha0: float) -> None:
    """The loss per window (thin) and its mean per completed training episode (bold), its weighted terms, the
    gains (the last episode, cut short by the iteration budget, is left out of the means)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [r["iteration"] for r in records]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(8, 3), dpi=100)
    for key, color in (("loss", "k"), ("cost", "C0"), ("safety", "C1"), ("progress", "C2")):
        w = 1.0 if key == "loss" else weights[key]
        ax.plot(it, [w * r[key] for r in records], color=color, lw=0.6, alpha=0.5 if key == "loss" else 0.8,
                label=key if key == "loss" else f"{w:g} x {key}")  # fmt: skip
    episodes = sorted({r["episode"] for r in records})[:-1] or [0]
    mid = [statistics.mean(r["iteration"] for r in records if r["episode"] == e) for e in episodes]
    ax.plot(mid, [statistics.mean(r["loss"] for r in records if r["episode"] == e) for e in episodes], "k-o",
            lw=2, ms=3, label="loss, episode mean")  # fmt: skip
    ax.set_xlabel("iteration (one window of control steps)")
    ax.legend(fontsize=7)
    ax.set_title(f"MPPI-CBF tuning ({gain} gain, alpha0 = {alpha0:g})", fontsize=9)
    ax2.plot(it, [r["alpha"] for r in records], label="alpha" if gain == "scalar" else "kappa (the MLP's scale)")
    ax2.plot(it, [r["c"] for r in records], label="c")
    ax2.set_xlabel("iteration")
    ax2.set_yscale("log")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def table(paths: list[str]) -> str:
    """The held-out blocks (before, after, grid) of ``summary.json`` files as one markdown table."""
    pct = lambda b, key: f"{b[key + '_rate']:.2f} [{b[key + '_ci95'][0]:.2f}, {b[key + '_ci95'][1]:.2f}]"  # noqa: E731
    lines = ["| run | gains | alpha | c | success [95% CI] | collision | deadlock | timeout | median steps |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for path in paths:
        saved = json.loads(Path(path).read_text())
        blocks = [(k, saved[k]) for k in ("before", "after") if k in saved] + [("grid", g) for g in saved["grid"]]
        for name, b in blocks:
            alpha = f"{b['alpha']:.3g}" if b["alpha"] is not None else "MLP k(h)"
            steps = "-" if b["median_steps"] is None else f"{b['median_steps']:g}"
            run = "grid only" if saved["config"].get("grid_only") else f"{saved['config']['gain']} run"
            lines.append(f"| {run} | {name} | {alpha} | {b['c']:.3g} | {pct(b, 'success')} | "
                         f"{pct(b, 'collision')} | {pct(b, 'deadlock')} | {pct(b, 'timeout')} | {steps} |")  # fmt: skip
    return "\n".join(lines)


def bench_step(a) -> None:
    """Time the forward and the backward of one tuning step (E=16, H=20, K=64, T=20), float32 and float64."""
    scenes = SceneBatch.from_scenarios([cluttered_field(s) for s in range(16)])
    E, H, K, T, repeats = 16, 20, 64, 20, 3
    if a.quick:
        scenes, E, H, K, T, repeats = SceneBatch.from_scenarios([cluttered_field(0, num_obstacles=4)]), 1, 2, 8, 4, 1
    rows = []
    for dtype in (torch.float32, torch.float64):
        default = torch.get_default_dtype()
        torch.set_default_dtype(dtype)
        try:
            ctrl = scenes.controller(num_samples=K, horizon=T, alpha=2.0)
        finally:
            torch.set_default_dtype(default)
        fwd, bwd = [], []
        for r in range(repeats):
            loop = ClosedLoop(ctrl, scenes, seed=r)
            t0 = time.perf_counter()
            loss = loop.run(H).loss(cost=1e-3)
            t1 = time.perf_counter()
            loss.backward()
            fwd.append(t1 - t0)
            bwd.append(time.perf_counter() - t1)
        rows.append((str(dtype).replace("torch.", ""), statistics.median(fwd), statistics.median(bwd)))
        print(f"tune step {rows[-1][0]}: forward {rows[-1][1]:.2f} s, backward {rows[-1][2]:.2f} s", flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    lines = [
        f"One tuning step: forward (`ClosedLoop.run`, E={E} cluttered fields of 20 obstacles, H={H} control steps of "
        f"MPPI-CBF with K={K}, T={T}, native backend) and backward of `Rollout.loss`, median of {repeats}.",
        "",
        f"- machine: {platform.machine()} ({platform.system()}), {os.cpu_count()} cores, torch threads {torch.get_num_threads()}, "
        f"load average {load:.1f} at the end (shared machine)",
        f"- versions: python {platform.python_version()}, torch {torch.__version__}",
        f"- command: `{a.command}`",
        "",
        "| dtype | forward (s) | backward (s) | step (s) | per control step (ms) |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {d} | {f:.2f} | {b:.2f} | {f + b:.2f} | {(f + b) / H * 1e3:.0f} |" for d, f, b in rows]
    body = "\n".join(lines)
    print(body)
    if not a.quick and a.bench_output is not None:
        write_section(a.bench_output, BENCH_START, BENCH_END, body)


def _config(a) -> dict:
    return {k: v for k, v in vars(a).items() if k not in ("argv", "command")}


def _scene_lists(a) -> dict:
    """The summary's scene lists: field seeds, or the names and files given."""
    fields = a.scenes is None and a.heldout_scenes is None
    return {"train_fields": list(range(a.train_fields)) + ["single", "narrow"] if a.scenes is None else [],
            "train_scenes": a.train_labels,
            "heldout_fields": [a.heldout_base + s for s in range(a.heldout_fields)] if fields else [],
            "heldout_scenes": a.heldout_labels}


def main(argv=None, prog: str = PROG, defaults: dict | None = None) -> dict | None:
    """Run what the options ask (module docstring); returns the summary written (``None`` for ``--bench-step`` and
    ``--table``). ``prog``: the command recorded with the results; ``defaults``: other option defaults."""
    argv = list(sys.argv[1:] if argv is None else argv)
    a = parse(argv, prog, defaults)
    a.argv = argv
    a.command = " ".join([prog, *(shlex.quote(v) for v in argv)]).rstrip()
    torch.set_num_threads(a.threads)
    if a.bench_step:
        bench_step(a)
        return None
    if a.table:
        print(table(a.table))
        return None
    if a.replot:
        saved = json.loads(Path(a.replot).read_text())
        cfg = saved["config"]
        weights = dict(zip(("cost", "safety", "progress"), (float(v) for v in cfg["weights"].split(","))))
        plot(saved["history"], weights, Path(a.replot).parent / "loss.png", cfg["gain"], cfg["alpha0"])
        return saved
    started, t0, revision = datetime.datetime.now().isoformat(timespec="seconds"), time.perf_counter(), commit()
    train, held = scenes_of(a)  # bad scenes fail before anything is written
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    w_cost, w_safety, w_progress = (float(v) for v in a.weights.split(","))
    episodes: list[dict] = []
    command = a.command
    if a.grid_only:
        grid = [held_out(a, held, f"grid alpha={g:g}", g, a.grid_c, episodes) for g in (float(v) for v in a.grid.split(",") if v.strip())]
        with open(out / "grid_episodes.jsonl", "w", encoding="utf-8") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in episodes)
        saved = {"schema": 1, "command": command, "grid": grid, "config": _config(a), **_scene_lists(a),
                 "heldout_controller_seeds": [HELDOUT_CTRL_SEED + s for s in range(a.heldout_seeds)],
                 "total_seconds": round(time.perf_counter() - t0, 1), "started": started, "commit": revision}  # fmt: skip
        (out / "grid.json").write_text(json.dumps(saved, indent=2) + "\n")
        print(f"wrote {out / 'grid.json'} ({saved['total_seconds']:.0f} s)")
        return saved

    if a.gain == "scalar":
        ctrl = train.controller(num_samples=a.samples, horizon=a.horizon, alpha=a.alpha0, c=a.c0)
        groups = [{"params": [ctrl.log_alpha, ctrl.log_c]}]
        gain_now = lambda: float(ctrl.alpha.detach())  # noqa: E731
        gain_value = gain_now
    else:
        net = ClassKNet(init_gain=a.alpha0)
        ctrl = train.controller(num_samples=a.samples, horizon=a.horizon, alpha=net, c=a.c0)
        groups = [{"params": [net.log_scale, ctrl.log_c]}, {"params": list(net.net.parameters()), "lr": a.lr_net}]
        gain_now = lambda: net  # noqa: E731
        gain_value = lambda: float(net.log_scale.detach().exp())  # noqa: E731
    before = held_out(a, held, "before", gain_now() if a.gain == "mlp" else a.alpha0, a.c0, episodes)

    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(log_dir=str(out / "tb"))
    opt = torch.optim.Adam(groups, lr=a.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.iterations, eta_min=a.lr / 10)
    log_params = {"log_alpha": ctrl.log_alpha if a.gain == "scalar" else net.log_scale, "log_c": ctrl.log_c}

    def on_iteration(r: dict) -> None:
        r.update(alpha=gain_value(), c=float(ctrl.c.detach()))
        for name, p in log_params.items():
            r[f"grad_{name}"] = float(p.grad) if p.grad is not None else 0.0
        for key in ("loss", "cost", "safety", "progress", "active", "alpha", "c", "grad_norm", "grad_log_alpha", "grad_log_c"):
            writer.add_scalar(f"train/{key}", r[key], r["iteration"])
        print(f"it {r['iteration']:3d} ep {r['episode']} step {r['step']:3d}: loss {r['loss']:.4f} (cost {r['cost']:.1f}, "
              f"safety {r['safety']:.4f}, progress {r['progress']:.3f}), alpha {r['alpha']:.3f}, c {r['c']:.3f}, "
              f"|grad| {r['grad_norm']:.3g}, {time.perf_counter() - t0:.0f} s", flush=True)  # fmt: skip

    t_fit = time.perf_counter()
    records = fit(ctrl, train, opt, iterations=a.iterations, window=a.window, episode_steps=a.episode_steps,
                  min_active=a.min_active, weights=dict(cost=w_cost, safety=w_safety, progress=w_progress),
                  scheduler=sched, bounds={ctrl.log_c: (math.log(a.c_min), None)}, max_grad_norm=a.max_grad_norm,
                  gain_penalty=a.gain_penalty,
                  callback=on_iteration)  # fmt: skip
    writer.close()
    train_s = time.perf_counter() - t_fit
    after = held_out(a, held, "after", gain_now(), float(ctrl.c.detach()), episodes)
    grid_c = float(ctrl.c.detach()) if a.grid_c is None else a.grid_c
    grid = [held_out(a, held, f"grid alpha={g:g}", g, grid_c, episodes) for g in (float(v) for v in a.grid.split(",") if v.strip())]
    plot(records, dict(cost=w_cost, safety=w_safety, progress=w_progress), out / "loss.png", a.gain, a.alpha0)
    gains = gains_file(out / "gains.json", a.gain, after["alpha"], after["c"], net if a.gain == "mlp" else None,
                       command)
    with open(out / "episodes.jsonl", "w", encoding="utf-8") as fh:
        fh.writelines(json.dumps(r) + "\n" for r in episodes)
    summary = {
        "schema": 1,
        "command": command,
        "before": before,
        "after": after,
        "grid": grid,
        "config": _config(a),
        **_scene_lists(a),
        "gains": gains,
        "heldout_controller_seeds": [HELDOUT_CTRL_SEED + s for s in range(a.heldout_seeds)],
        "deadlock": "not reached and less than 0.25 m closer to the goal over the last 40 steps",
        "train_seconds": round(train_s, 1),
        "total_seconds": round(time.perf_counter() - t0, 1),
        "started": started,
        "commit": revision,
        "machine": f"{platform.machine()} ({platform.system()}), {os.cpu_count()} cores, torch threads {torch.get_num_threads()}",
        "versions": {"python": platform.python_version(), "torch": torch.__version__},
        "history": records,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {out / 'summary.json'}, {out / 'gains.json'}, {out / 'loss.png'} ({summary['total_seconds']:.0f} s)")
    return summary


if __name__ == "__main__":
    main()
