r"""Controllers side by side on scenes of your choice: ``torch-mppi-cbf compare``.

    torch-mppi-cbf compare --scenes single,narrow --controllers mppi,shield,mppi-cbf --seeds 0:10
    torch-mppi-cbf compare --scenes my_scene.json --controllers mppi-cbf --variant mppi-cbf:alpha=2,form=paper
    torch-mppi-cbf compare --scenes crossing --seeds 0:20 --disturbance 1 --workers 2 --resume

Every controller of ``--controllers`` (names of :data:`torch_mppi_cbf.sim.runner.CONTROLLERS`, their defaults,
``K = --samples``, ``T = --horizon``) and every ``--variant`` runs one single-robot episode per scene of
``--scenes`` (built-in names of :data:`~torch_mppi_cbf.sim.scenarios.BUILTIN_SCENARIOS` or scenario ``.json``
files) and seed of ``--seeds`` (``A:B``: seeds ``A .. B-1``; the seed drives the controller's sampling and the
plant's disturbance, ``--disturbance`` per control channel, default 0: the deterministic plant). The sweep is
the experiment engine's (:func:`~torch_mppi_cbf.experiments.engine.run_sweep`): episodes stop at the goal or the
step limit (the scene's, or ``--max-steps``), and run in ``--workers`` processes.

The table, one row per (scene, controller): episodes, success (goal reached without a collision) and collision
rates with Wilson 95 % intervals and counts, steps to goal (median [IQR] over the successful episodes, "-" when
none), the minimum clearance (signed distance in m to the nearest obstacle, minimised over an episode; the worst
and the median over the episodes) and ms per control step (median over the episodes of their mean).

Writes, under ``--out`` (default ``runs/compare``): ``episodes.jsonl`` (one record per episode with provenance;
``--resume`` reuses the matching ones), ``table.md``, ``summary.json`` (the statistics per row) and TensorBoard
scalars per episode under ``tb/``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from typing import Any, Sequence

__all__ = ["PROG", "HEADER", "build_parser", "scenes_of", "configs_of", "table", "main"]

PROG = "torch-mppi-cbf compare"
HEADER = ("scene", "controller", "episodes", "success", "collision", "steps to goal: median [IQR]",
          "min clearance: worst (median)", "ms/step")


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    """The options (``prog``: the command shown in the usage line and recorded with the results)."""
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", default="single,narrow", metavar="A,B,...",
                   help="built-in scene names or scenario .json files, comma separated (default single,narrow)")
    p.add_argument("--controllers", default="mppi,shield,mppi-cbf", metavar="A,B,...",
                   help="controllers, comma separated (default mppi,shield,mppi-cbf)")
    p.add_argument("--variant", action="append", default=[], metavar="CONTROLLER:key=value,...",
                   help="an extra configuration, e.g. mppi-cbf:alpha=2,form=paper (repeatable)")
    p.add_argument("--seeds", default="0:5", help="A:B runs seeds A..B-1 (default 0:5)")
    p.add_argument("--samples", type=int, default=100, help="number of samples K (default 100)")
    p.add_argument("--horizon", type=int, default=20, help="horizon T (default 20)")
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: each scene's)")
    p.add_argument("--disturbance", type=float, default=0.0, metavar="SIGMA",
                   help="std of the plant's Gaussian disturbance per control channel (default 0)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--out", default=os.path.join("runs", "compare"), help="output directory (default runs/compare)")
    p.add_argument("--resume", action="store_true", help="reuse the matching records of OUT/episodes.jsonl")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def scenes_of(text: str) -> list:
    """``"single,my.json"`` -> ``[(label, scene)]``: the names as given and the engine's scenes (``Scene("single")``,
    ``Scene("file", path=<absolute>)``).

    Raises:
        ValueError: naming ``--scenes``, for an empty list, an unknown name or a file that does not load.
    """
    from ..experiments import Scene
    from ..sim.scenarios import BUILTIN_SCENARIOS, Scenario

    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise ValueError(f"--scenes: expected comma-separated built-in scene names or .json files, got {text!r}")
    out = []
    for name in names:
        if name in BUILTIN_SCENARIOS:
            out.append((name, Scene(name)))
        elif name.endswith(".json"):
            try:
                Scenario.from_json(name)  # fails here, naming the flag, rather than in a worker
            except (OSError, ValueError) as err:
                raise ValueError(f"--scenes: {name!r}: {err}") from None
            out.append((name, Scene("file", path=os.path.abspath(name))))
        else:
            raise ValueError(f"--scenes: {name!r} is neither a built-in scene {sorted(BUILTIN_SCENARIOS)} "
                             "nor a .json file")
    if len({s.key for _, s in out}) != len(out):
        raise ValueError(f"--scenes: a scene is given twice (or two files share a name), got {text!r}")
    return out


def configs_of(controllers: str, variants: Sequence[str], samples: int, horizon: int) -> list:
    """The configurations: each of ``controllers`` with its defaults, then each ``--variant``.

    Raises:
        ValueError: naming ``--controllers`` or ``--variant``.
    """
    from ..experiments import ControllerConfig
    from ..sim.runner import CONTROLLERS
    from .bench_clutter import parse_variant

    names = [t.strip() for t in controllers.split(",") if t.strip()]
    bad = [n for n in names if n not in CONTROLLERS]
    if bad or not (names or variants):
        raise ValueError(f"--controllers: expected names among {list(CONTROLLERS)}, got {controllers!r}")
    out = [ControllerConfig(n, samples, horizon) for n in names]
    for text in variants:
        name, options = parse_variant(text)
        opts = dict(options)
        form = opts.pop("form", "gaussian")
        out.append(ControllerConfig(name, samples, horizon, str(form), options=opts))
    if len({c.key for c in out}) != len(out):
        raise ValueError(f"--controllers, --variant: a configuration is given twice, got {controllers!r} "
                         f"and {list(variants)}")
    return out


def table(rows: Sequence[tuple[str, str, dict[str, Any]]]) -> str:
    """The Markdown table of ``(scene, controller, statistics)`` rows
    (:func:`~torch_mppi_cbf.experiments.stats.summarize`)."""
    from ..experiments.tables import markdown_table, num, rate_cell, steps_cell

    return markdown_table(HEADER, [
        [scene, label, str(s["episodes"]), rate_cell(s["success"]), rate_cell(s["collision"]), steps_cell(s),
         f"{num(s['min_clearance_worst'], '.3f')} ({num(s['min_clearance_median'], '.3f')})",
         num(s["ms_per_step"], ".1f")] for scene, label, s in rows])


def run(args: argparse.Namespace) -> int:
    """The sweep, the table and the summary; returns 1 if an episode raised, else 0."""
    import math

    from .cli import parse_seeds

    seeds = parse_seeds(args.seeds)
    for flag, v in (("--samples", args.samples), ("--horizon", args.horizon), ("--workers", args.workers)):
        if v < 1:
            raise ValueError(f"{flag}: expected a positive integer, got {v}")
    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError(f"--max-steps: expected a positive integer, got {args.max_steps}")
    if not (math.isfinite(args.disturbance) and args.disturbance >= 0):
        raise ValueError(f"--disturbance: expected a finite number >= 0, got {args.disturbance}")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ValueError(f"--out: expected a directory (created if missing), got {args.out!r}, an existing file")
    scenes = scenes_of(args.scenes)
    configs = configs_of(args.controllers, args.variant, args.samples, args.horizon)

    import torch

    from ..experiments import Grid, Keep, cases, make_executor, run_sweep, summarize
    from ..experiments.records import json_safe

    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    keep = Keep(positions=True, tensorboard=os.path.join(args.out, "tb"))
    grid = Grid(configs, cases([s for _, s in scenes], seeds), disturbances=(float(args.disturbance),), max_steps=args.max_steps,
                keep=keep)
    episodes = grid.episodes()
    print(f"{len(configs)} configuration(s) x {len(scenes)} scene(s) x {len(seeds)} seed(s) = {len(episodes)} "
          f"episodes, K = {args.samples}, T = {args.horizon}, disturbance {args.disturbance:g}", flush=True)
    res = run_sweep(episodes, os.path.join(args.out, "episodes.jsonl"),
                    executor=make_executor("local", workers=args.workers), resume=args.resume,
                    progress=not args.quiet, command=args.command)
    rows, stats = [], {}
    for label, scene in scenes:
        for cfg in configs:
            recs = res.of([ep for ep in episodes if ep.scene == scene and ep.config == cfg])
            s = summarize(recs)
            rows.append((label, cfg.name, s))
            stats[f"{scene.key}|{cfg.key}"] = s
    text = table(rows)
    meta = (f"`{args.command}`: K = {args.samples}, T = {args.horizon}, seeds {seeds.start}..{seeds.stop - 1}, "
            f"disturbance {args.disturbance:g}, step limit {args.max_steps or 'of each scene'}; "
            f"{res.duration_s:.1f} s, {res.ran} episodes run, {res.reused} reused.")
    with open(os.path.join(args.out, "table.md"), "w", encoding="utf-8") as fh:
        fh.write(f"# Controllers compared\n\n{meta}\n\n{text}\n")
    with open(os.path.join(args.out, "summary.json"), "w", encoding="utf-8") as fh:
        json.dump(json_safe({"command": args.command, "provenance": res.provenance, "stats": stats,
                             "scenes": {label: s.as_dict() for label, s in scenes}, "configs": [c.key for c in configs]}),
                  fh, indent=1, allow_nan=False)
        fh.write("\n")
    print(meta + "\n\n" + text)
    print(f"Wrote {args.out}/table.md, summary.json, episodes.jsonl, tb/.")
    if res.errors:
        print(f"error: {res.errors} episode(s) raised an exception (see {args.out}/episodes.jsonl)", file=sys.stderr)
    return 1 if res.errors else 0


def main(argv: Sequence[str] | None = None, prog: str = PROG) -> int:
    """Entry point; returns 0, 1 (an episode raised), 2 (invalid argument: ``error: ...`` on stderr) or 130
    (interrupted; ``--resume`` continues)."""
    from ..experiments.engine import script_main

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(prog)
    parser.set_defaults(command=shlex.join([*shlex.split(prog), *argv]))
    return script_main(parser, run, argv)
