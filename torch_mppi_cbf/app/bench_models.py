#!/usr/bin/env python
r"""Robots of relative degree two under the high-order CBF: the table of docs/models.md.

    torch-mppi-cbf bench models                  # the full table (see docs/models.md for its duration)
    torch-mppi-cbf bench models --quick          # K = 8, T = 5, 2 seeds, 4 steps: seconds (the test runs it)
    torch-mppi-cbf bench models --first-seed 100 --seeds 5 --variant mppi-cbf:alpha=2,alpha2=2
                                                    # exploration on a validation set (seeds / fields >= 100)
    torch-mppi-cbf bench models --update-docs    # in the repository: also write the table into docs/models.md
    torch-mppi-cbf bench models --collect a/episodes.jsonl,b/episodes.jsonl --update-docs
                                                    # the table from runs made side by side (no new episodes)
    torch-mppi-cbf bench models --arrive 1 --models double-integrator --scenes single,narrow
                                                    # every controller's cost with an arrival radius of 1 m

**Models** (:data:`MODELS`): the dynamic unicycle ``(x, y, theta, v)``, control ``(a, omega)``, ``|a|, |omega|
<= 2``, and the planar double integrator ``(x, y, v_x, v_y)``, control ``(a_x, a_y)``, ``|a_x|, |a_y| <= 2``,
both starting at rest. **Scenes**: ``single`` and ``narrow`` (gap 0.2 m) with seeds ``s0 .. s0 + N - 1``,
and the cluttered fields ``s0 .. s0 + N - 1`` (:func:`torch_mppi_cbf.experiments.fields.cluttered_field`),
field ``i`` with seed ``i``. **Controllers** (:data:`CONFIGS`, K = 100, T = 20, noise std 0.5 per channel):
MPPI with the indicator penalty (clamping its samples and action to the limits), the CBF shield and
MPPI-CBF, both with ``condition="hocbf"`` (alpha = alpha2 = 5) and the limits as rows of their program.
``--variant NAME:key=value,...`` adds a configuration (e.g. other gains). With the limits as rows of its
program, MPPI-CBF's programs where a CBF row binds together with a limit go to the native solver's interior
point near obstacles (those where only limits bind have a closed form), too slow for the full table on 2
cores: the full run has MPPI-CBF with the limits as the plant's saturation only (``mppi-cbf``), and
``--controllers ...,mppi-cbf-rows`` adds the limit-row configuration (docs/models.md).

**Episodes** stop at the goal, the first collision, a deadlock (less than 0.25 m of progress over 40
steps) or the step limit; the N episodes of a configuration and scene kind run as the environments of
one batched controller (:func:`~torch_mppi_cbf.experiments.episodes.run_batch`), so **ms/step** is the
time of one control step of that batch (E = N robots), not one robot's latency.

Modes (the test asserts that these lines match the code):

* full: K 100, T 20; seeds 10 from 0; step limit: the scenario's; controllers mppi, shield, mppi-cbf
* --quick: K 8, T 5; seeds 2 from 0; step limit: 4; controllers mppi, shield, mppi-cbf
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from dataclasses import dataclass
from typing import Any, Sequence

import torch

from torch_mppi_cbf.experiments import ControllerConfig, Episode, Keep, Rules, Scene, run_sweep, summarize
from torch_mppi_cbf.experiments.engine import script_main
from torch_mppi_cbf.experiments.records import json_safe, load_records, provenance
from torch_mppi_cbf.experiments.stats import group
from torch_mppi_cbf.experiments.tables import (markdown_table, num, rate_cell, read_section_bounds, replace_section,
                                               steps_cell)

PROG = "torch-mppi-cbf bench models"
RULES = Rules(stop_on_collision=True, stop_on_stall=True, stall_window=40, stall_progress=0.25)
LIMIT = 2.0
MODELS = {"dynamic-unicycle": "|a|, |omega| <= 2", "double-integrator": "|a_x|, |a_y| <= 2"}
"""The models and their limits (``u_min = -2``, ``u_max = 2`` on both channels)."""
SCENES = ("single", "narrow", "field")
NOISE_STD = 0.5
HOCBF = {"condition": "hocbf"}
CONFIGS: dict[str, tuple[str, dict[str, Any], str]] = {
    "mppi": ("mppi", {}, "MPPI (penalty)"),
    "shield": ("shield", HOCBF, "shield (hocbf)"),
    "mppi-cbf": ("mppi-cbf", {**HOCBF, "u_min": None, "u_max": None}, "MPPI-CBF (hocbf, limits by saturation)"),
    "mppi-cbf-rows": ("mppi-cbf", HOCBF, "MPPI-CBF (hocbf, limit rows)"),
}
"""Name -> (runner controller, options beside K, T and the noise, label). The limits come from the scene:
``mppi-cbf`` drops them from its program (the plant still saturates), ``mppi-cbf-rows`` has them as rows
(too slow for the full run on 2 cores: docs/models.md)."""
MARKERS = ("<!-- models:start -->", "<!-- models:end -->")
ARRIVE_MARKERS = ("<!-- models:arrive:start -->", "<!-- models:arrive:end -->")
"""docs/models.md sections: the paper's cost, and every controller's cost with an arrival radius (``--arrive``)."""
HEADER = ("model", "scene", "controller", "success", "collision", "deadlock", "timeout", "steps (success)",
          "ms/step (batch)", "min clearance (m)", "nearest to goal, failures (m)")


@dataclass(frozen=True)
class Mode:
    """What a run covers."""

    name: str
    samples: int
    horizon: int
    seeds: int
    first_seed: int = 0
    max_steps: int | None = None
    controllers: tuple[str, ...] = ("mppi", "shield", "mppi-cbf")
    scenes: tuple[str, ...] = SCENES
    models: tuple[str, ...] = tuple(MODELS)
    extra: tuple[tuple[str, tuple], ...] = ()
    arrive: float = 0.0

    def describe(self) -> str:
        label = "full" if self.name == "full" else f"--{self.name}"
        text = (f"{label}: K {self.samples}, T {self.horizon}; seeds {self.seeds} from {self.first_seed}; step limit: "
                f"{'the scenario' + chr(39) + 's' if self.max_steps is None else self.max_steps}; controllers "
                + ", ".join(self.controllers))
        for ctrl, opts in self.extra:
            text += f"; variant {ctrl}: " + ", ".join(f"{k}={v}" for k, v in opts)
        if self.models != tuple(MODELS):
            text += "; models " + ", ".join(self.models)
        if self.scenes != SCENES:
            text += "; scenes " + ", ".join(self.scenes)
        if self.arrive:
            text += f"; arrival radius {self.arrive:g} m (every controller's cost)"
        return text

    def configs(self) -> list[ControllerConfig]:
        noise = ((NOISE_STD**2, 0.0), (0.0, NOISE_STD**2))
        def config(name: str, extra: tuple = ()) -> ControllerConfig:
            ctrl, opts, label = CONFIGS[name]
            label += "".join(f", {k}={v:g}" if isinstance(v, float) else f", {k}={v}" for k, v in extra)
            return ControllerConfig(ctrl, self.samples, self.horizon, options={"noise_sigma": noise, **opts, **dict(extra)},
                                    label=label)

        return [config(c) for c in self.controllers] + [config(c, o) for c, o in self.extra]

    def cases(self, model: str, kind: str) -> list[tuple[Scene, int]]:
        lim = dict(dynamics=model, u_min=(-LIMIT, -LIMIT), u_max=(LIMIT, LIMIT))
        if self.arrive:
            lim["arrive_radius"] = self.arrive
        seeds = range(self.first_seed, self.first_seed + self.seeds)
        if kind == "field":
            return [(Scene("field", seed=i, **lim), i) for i in seeds]
        return [(Scene(kind, **lim), i) for i in seeds]

    def episodes(self) -> list[Episode]:
        """Model-, then scene-, then configuration-major: the N episodes of a (model, scene, configuration)
        are consecutive, so batches of N hold one scene kind (one goal)."""
        return [Episode(scene, cfg, seed, 0.0, self.max_steps, keep=Keep(positions=True)) for model in self.models
                for kind in self.scenes for cfg in self.configs() for scene, seed in self.cases(model, kind)]


MODES = {"full": Mode("full", 100, 20, 10),
         "quick": Mode("quick", 8, 5, 2, max_steps=4)}


def parse_variant(text: str) -> tuple[str, tuple]:
    """``"mppi-cbf:alpha=2,alpha2=2"`` -> ``("mppi-cbf", (("alpha", 2.0), ("alpha2", 2.0)))``.

    Raises:
        ValueError: naming ``--variant``, for an unknown controller or a malformed option.
    """
    name, _, opts = text.partition(":")
    items = [item.partition("=") for item in opts.split(",")] if opts else []
    if name not in CONFIGS or not items or any(not k or not eq for k, eq, _ in items):
        raise ValueError(f"--variant: expected NAME:key=value,... with a name of {set(CONFIGS)}, got {text!r}")
    return name, tuple((k, _number_or_text(v)) for k, _, v in items)


def _number_or_text(value: str) -> float | str:
    try:
        return float(value)
    except ValueError:
        return value  # e.g. form=paper


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    """The options (``prog``: the command shown in the usage line and recorded with the results)."""
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="the reduced mode (see the module docstring)")
    p.add_argument("--seeds", type=int, help="seeds (and fields) per configuration")
    p.add_argument("--first-seed", type=int, help="first seed / field (exploration: use a set disjoint from 0..9)")
    p.add_argument("--max-steps", type=int, help="step limit (default: the scenario's)")
    p.add_argument("--controllers", help="comma-separated subset of " + ",".join(CONFIGS))
    p.add_argument("--models", help="comma-separated subset of " + ",".join(MODELS))
    p.add_argument("--scenes", help="comma-separated subset of " + ",".join(SCENES))
    p.add_argument("--variant", action="append", default=[], help="CONTROLLER:key=value,... an extra configuration")
    p.add_argument("--arrive", type=float, help="arrival radius R (m) of every controller's cost: the speed "
                   "reference falls to 0 within R of the goal (default 0, the paper's cost)")
    p.add_argument("--out", default=os.path.join("runs", "models"), help="output folder (default runs/models)")
    p.add_argument("--resume", action="store_true", help="reuse the episodes of --out")
    p.add_argument("--collect", help="comma-separated episodes.jsonl files: the table from their records, no run")
    p.add_argument("--update-docs", action="store_true", help="write the table into docs/models.md")
    p.add_argument("--docs", default=os.path.join("docs", "models.md"), help=argparse.SUPPRESS)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _mode(args: argparse.Namespace) -> Mode:
    mode = MODES["quick" if args.quick else "full"]
    changes: dict[str, Any] = {}
    for name, low in (("seeds", 1), ("first_seed", 0), ("max_steps", 1)):
        value = getattr(args, name)
        if value is not None:
            if value < low:
                raise ValueError(f"--{name.replace('_', '-')}: expected an integer >= {low}, got {value}")
            changes[name] = value
    for name, valid in (("controllers", tuple(CONFIGS)), ("scenes", SCENES), ("models", tuple(MODELS))):
        if getattr(args, name) is not None:
            names = tuple(getattr(args, name).split(","))
            unknown = sorted(set(names) - set(valid))
            if unknown:
                raise ValueError(f"--{name}: must be among {set(valid)}, got {unknown}")
            changes[name] = names
    if args.variant:
        changes["extra"] = tuple(parse_variant(v) for v in args.variant)
    if args.arrive is not None:
        if not args.arrive >= 0:
            raise ValueError(f"--arrive: expected a distance >= 0, got {args.arrive}")
        changes["arrive"] = float(args.arrive)
    return dataclasses.replace(mode, **changes)


def nearest_to_goal(record) -> float | None:
    """The least distance to the goal over an episode's kept positions (None: positions not kept)."""
    positions = record.data.get("positions") if isinstance(record.data, dict) else None
    if positions is None:
        return None
    scene = record.scene
    goal = torch.tensor(Scene(scene["name"], **scene["params"]).scenario().goal, dtype=torch.float64)
    return float(torch.linalg.vector_norm(torch.tensor(positions, dtype=torch.float64)[:, :2] - goal, dim=-1).min())


def failures_cell(records: Sequence) -> str:
    """Median [min, max] of :func:`nearest_to_goal` over the episodes that did not reach the goal: a
    failure just outside the goal tolerance (0.1 m) is a near miss, not a stop in front of an obstacle.
    "-" when every episode succeeded, "n/a" when a failed episode kept no positions (older runs)."""
    failed = [nearest_to_goal(r) for r in records if not r.success]
    if not failed:
        return "-"
    if any(d is None for d in failed):
        return "n/a"
    failed.sort()
    mid = failed[len(failed) // 2] if len(failed) % 2 else 0.5 * (failed[len(failed) // 2 - 1] + failed[len(failed) // 2])
    return f"{mid:.2f} [{failed[0]:.2f}, {failed[-1]:.2f}]"


def scene_label(scene: dict) -> str:
    """The scene kind, with the arrival radius of the cost when one is set (``single, arrive 1 m``)."""
    arrive = scene["params"].get("arrive_radius")
    return scene["name"] + (f", arrive {arrive:g} m" if arrive else "")


def table(records: Sequence) -> tuple[str, dict]:
    """The Markdown table (a row per model, scene kind and configuration) and its statistics."""
    groups = group(records, lambda r: (r.scene["params"]["dynamics"], scene_label(r.scene), r.config["name"]))
    stats = {k: summarize(v) for k, v in groups.items()}
    rows = [[model, kind, name, rate_cell(s["success"]), rate_cell(s["collision"]), rate_cell(s["deadlock"]),
             rate_cell(s["timeout"]), steps_cell(s), num(s["ms_per_step"], ".0f"), num(s["min_clearance_worst"], ".3f"),
             failures_cell(groups[(model, kind, name)])]
            for (model, kind, name), s in stats.items()]
    return markdown_table(HEADER, rows), stats


def run(args: argparse.Namespace) -> int:
    mode = _mode(args)
    if args.update_docs:  # a page without its markers fails now, not after the run
        read_section_bounds(args.docs, *(ARRIVE_MARKERS if mode.arrive else MARKERS), name="--update-docs")
    torch.set_num_threads(1)
    out = args.out
    os.makedirs(out, exist_ok=True)
    episodes = mode.episodes()
    command = " ".join([args.prog] + _argv(args))
    if args.collect:
        # The table from finished runs (e.g. one per controller subset, run side by side): no new episodes.
        found = {r.ident: r for path in args.collect.split(",") for r in load_records(path) if r.error is None}
        records = [found[ep.ident] for ep in episodes if ep.ident in found]
        if not records:
            raise ValueError(f"--collect: no records of this mode's episodes in {args.collect!r}")
        prov, errors = provenance(command), 0
        timing = (f"collected from {len(records)} of the {len(episodes)} episodes in {args.collect}, run side by side "
                  f"on {prov['machine']['platform']}")
        missing = sorted({(dict(ep.scene.params)["dynamics"], scene_label(ep.scene.as_dict()), ep.config.base_name) for ep in episodes
                          if ep.ident not in found})
    else:
        res = run_sweep(episodes, os.path.join(out, "episodes.jsonl"), rules=RULES, loop="batch",
                        batch_size=mode.seeds, resume=args.resume, progress=not args.quiet, command=command)
        records, prov, errors, missing = res.of(episodes), res.provenance, res.errors, []
        timing = (f"{res.duration_s / 60:.1f} min on "
                  f"{prov['machine']['platform']}")
    text, stats = table(records)
    meta = (f"Measured with `{command}` ({mode.describe()}; {len(records)} episodes), {timing}, "
            f"{prov['machine']['cpus']} CPUs shared with other jobs, one torch thread; versions: "
            + ", ".join(f"{k} {v}" for k, v in prov["versions"].items()) + ". " + RULES.describe()
            + ". Rates with Wilson 95 % intervals and counts; steps: median [IQR] over successful episodes; ms/step: "
            f"median over the configuration's episodes of the mean time of a control step of their batch "
            f"(E = {mode.seeds} robots in one controller); min clearance: the worst over the episodes; nearest to "
            f"goal, failures: the least distance to the goal of the episodes that did not reach it (goal tolerance "
            f"0.1 m), median [min, max] (n/a: positions not kept by that run).")
    if missing:
        meta += " Not reached in the time available: " + "; ".join(" / ".join(m) for m in missing) + "."
    body = meta + "\n\n" + text + "\n"
    with open(os.path.join(out, "tables.md"), "w", encoding="utf-8") as fh:
        fh.write("# Robot models under the high-order CBF\n\n" + body)
    with open(os.path.join(out, "summary.json"), "w", encoding="utf-8") as fh:
        json.dump(json_safe({"mode": dataclasses.asdict(mode), "describe": mode.describe(), "provenance": prov,
                             "missing": missing, "stats": {"|".join(k): s for k, s in stats.items()}}),
                  fh, indent=1, allow_nan=False)
        fh.write("\n")
    if args.update_docs:
        replace_section(args.docs, *(ARRIVE_MARKERS if mode.arrive else MARKERS), body, name="--update-docs")
    print(body)
    if errors:
        print(f"error: {errors} episode(s) raised an exception (see {out}/episodes.jsonl)", file=sys.stderr)
    return 1 if errors else 0


def _argv(args: argparse.Namespace) -> list[str]:
    """The arguments of this run that change what it measures (for the table's command line)."""
    out = ["--quick"] if args.quick else []
    for name in ("seeds", "first_seed", "max_steps", "controllers", "models", "scenes", "arrive"):
        v = getattr(args, name)
        if v is not None:
            out += [f"--{name.replace('_', '-')}", str(v)]
    for v in args.variant:
        out += ["--variant", v]
    return out + (["--collect", args.collect] if args.collect else [])


def main(argv: Sequence[str] | None = None, prog: str = PROG, defaults: dict[str, Any] | None = None) -> int:
    """Entry point (``prog``: the command recorded with the results; ``defaults``: other option defaults, e.g. the
    repository's ``docs`` page); returns 0, 1 (an episode raised), 2 (invalid argument) or 130 (interrupted)."""
    parser = build_parser(prog)
    parser.set_defaults(**(defaults or {}), prog=prog)
    return script_main(parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
