#!/usr/bin/env python
r"""The cluttered-field benchmark: every controller on 100 random fields, with and without disturbance.

    torch-mppi-cbf bench clutter                      # the full grid (hours on 2 cores: see docs/results.md)
    torch-mppi-cbf bench clutter --quick              # 4 fields, K = 30, disturbance 0 and 1: about 2 min
    torch-mppi-cbf bench clutter --rest-fields 20     # the core cells at 100 fields, the others at 20
    torch-mppi-cbf bench clutter --export fields/     # write the fields as scenario JSON and exit
    torch-mppi-cbf bench clutter --update-docs        # in the repository: also write docs/results.md, BENCHMARKS.md, README

(``python scripts/bench_clutter.py`` in the repository is the same command.)

**Fields** (:func:`torch_mppi_cbf.experiments.fields.cluttered_field`, seeds ``0 .. F-1``): 20 circles of
radius 0.2-0.45 m, 80 % of them centred within 1.5 m of the straight segment from the start (0, 0),
heading 0, to the goal (8, 0), at least 0.3 m apart and 0.6 m from start and goal; ``v_des = 2``,
``dt = 0.05``, at most 240 steps. Field ``i`` runs with episode seed ``i``.

**Controllers**: every name of :data:`torch_mppi_cbf.sim.runner.CONTROLLERS` with its defaults (gaussian form,
T = 20), plus the variants of :data:`VARIANTS`: MPPI at T = 40, MPPI-CBF in the paper's form, and MPPI-CBF
that knows the plant's disturbance (``disturbance_sigma`` = the true one). A controller added to the
runner joins the benchmark without a change here; a variant of it is one line of :data:`VARIANTS`.
K in {30, 100, 300}; plant disturbance (std per control channel, :mod:`torch_mppi_cbf.sim.plant`) in
{0, 0.5, 1, 2}. **Equal compute**: MPPI with the K whose measured time per step (E = 1) matches MPPI-CBF
(gaussian)'s at K = 100 (:func:`~torch_mppi_cbf.experiments.compute.calibrate_samples`).

**Episodes** stop at the goal (success), the first collision (``min_j h_j < 0``), a deadlock (not reached,
less than 0.25 m of progress towards the goal over the last 40 steps) or the step limit (timeout).
The fields of one configuration and disturbance run as the environments of one batched controller
(``--batch-size``, default 100; :func:`~torch_mppi_cbf.experiments.episodes.run_batch`): each
environment's plant disturbance is seeded by its own episode seed, the controller's sampling noise is
the batch's (recorded in each record's ``executor``). The time per step of a batch is not a robot's
latency, so **ms/step** is measured separately: single-robot episodes (E = 1) on the first
``--latency-fields`` fields per configuration, deterministic plant, in this process.

Outputs (``--out``, default ``runs/clutter``): ``episodes.jsonl`` (one record per episode with provenance;
``--resume`` continues from it), ``latency.jsonl``, ``calibration.jsonl`` / ``calibration.json``,
``tables.md``, ``summary.json``, ``fields_dist<d>.png`` (the first fields with every controller's
trajectory at K = 100), ``deadlock.png`` (one deadlocked episode and its distance to the goal), and
TensorBoard scalars per configuration under ``tb/`` (a run per controller variant, ``<metric>/disturbance_<d>``
against K). ``--update-docs`` writes the tables into docs/results.md, the latency table into
BENCHMARKS.md and the headline into README.md (between their ``clutter`` markers).

Modes (the test asserts that these lines match the code):

* full: fields 100 (core) / 100 (rest); K {30, 100, 300} (core {30, 100}); disturbances {0, 0.5, 1, 2} (core {0, 1, 2}); latency fields 3; equal compute at K 100
* --quick: fields 4 (core) / 4 (rest); K {30} (core {30}); disturbances {0, 1} (core {0, 1}); known disturbance at d > 0: 0 fields; latency fields 1; equal compute at K 30
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shlex
import sys
from dataclasses import dataclass
from typing import Any, Sequence

import torch

from torch_mppi_cbf.experiments import (PLANT, ControllerConfig, Episode, Keep, Rules, make_executor, run_sweep,
                                        summarize)
from torch_mppi_cbf.experiments.board import write_scalars
from torch_mppi_cbf.experiments.compute import calibrate_samples, latency_ms
from torch_mppi_cbf.experiments.engine import script_main
from torch_mppi_cbf.experiments.executors import EXECUTORS
from torch_mppi_cbf.experiments.fields import FieldSpec, cluttered_field, describe, export_fields
from torch_mppi_cbf.experiments.grid import field_cases, goal_distance_params
from torch_mppi_cbf.experiments.records import EpisodeRecord, json_safe
from torch_mppi_cbf.experiments.stats import group, median
from torch_mppi_cbf.experiments.tables import (braces, markdown_table, num, rate_cell, read_section_bounds,
                                               replace_section, steps_cell)
from torch_mppi_cbf.sim.runner import CONTROLLERS
from torch_mppi_cbf.sim.scenarios import GOAL_DISTANCES

PROG = "torch-mppi-cbf bench clutter"
RULES = Rules(stop_on_collision=True, stop_on_stall=True, stall_window=40, stall_progress=0.25)
VARIANTS: dict[str, list[dict[str, Any]]] = {
    "mppi": [dict(horizon=40)],
    "mppi-cbf": [dict(form="paper"),
                 dict(options={"disturbance_sigma": PLANT}, label="MPPI-CBF (known disturbance)")],
}
"""Per controller, the variants run beside its default configuration (gaussian form, T = 20)."""
MARKERS = {name: (f"<!-- clutter{name}:start -->", f"<!-- clutter{name}:end -->") for name in ("", "-headline", "-speed")}


def configs(samples: int, controllers: Sequence[str] | None = None, extra: Sequence[tuple[str, tuple]] = (),
            variants: bool = True) -> list[ControllerConfig]:
    """Every controller of the runner (or of ``controllers``) at ``K = samples``, T = 20, then its
    :data:`VARIANTS` (unless ``variants`` is false) and the ``extra`` ``(controller, options)`` variants
    (``--variant``)."""
    out = []
    for name in controllers or CONTROLLERS:
        base = ControllerConfig(name, samples, 20)
        out += [base] + ([base.replace(**v) for v in VARIANTS.get(name, [])] if variants else [])
        out += [base.replace(options=opts) for ctrl, opts in extra if ctrl == name]
    return out


def parse_variant(text: str) -> tuple[str, tuple]:
    """``"mppi-cbf:condition=discrete,gamma=0.3"`` -> ``("mppi-cbf", (("condition", "discrete"), ("gamma", 0.3)))``.

    Raises:
        ValueError: naming ``--variant``, for an unknown controller or a malformed option.
    """
    name, _, opts = text.partition(":")
    if name not in CONTROLLERS or not opts:
        raise ValueError(f"--variant: expected CONTROLLER:key=value,... with a controller of {set(CONTROLLERS)}, "
                         f"got {text!r}")
    pairs = []
    for item in opts.split(","):
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ValueError(f"--variant: expected key=value, got {item!r} in {text!r}")
        try:
            pairs.append((key, float(value)))
        except ValueError:
            pairs.append((key, value))  # a string option (condition=discrete, disturbance_sigma=plant*0.5)
    return name, tuple(pairs)


@dataclass(frozen=True)
class Mode:
    """What a run covers: the core cells (K x disturbance) at ``fields`` fields, the others at ``rest_fields``."""

    name: str
    fields: int
    rest_fields: int
    samples: tuple[int, ...]
    core_samples: tuple[int, ...]
    disturbances: tuple[float, ...]
    core_disturbances: tuple[float, ...]
    latency_fields: int
    equal_samples: int
    known_fields: int | None = None
    equal_fields: int | None = None
    known_samples: tuple[int, ...] | None = None
    ladder: tuple[int, ...] = (300, 1000, 3000, 10_000, 30_000, 100_000)
    max_steps: int | None = None
    first_field: int = 0
    controllers: tuple[str, ...] | None = None
    extra: tuple[tuple[str, tuple], ...] = ()
    variants: bool = True
    skip: tuple[str, ...] = ()
    goal_distance: str = "euclidean"

    def configs(self, samples: int) -> list[ControllerConfig]:
        """:func:`configs` of this mode's controllers and extra variants, less those named in ``skip``
        (``--skip``, by table name, e.g. ``MPPI-CBF (paper)``)."""
        return [c for c in configs(samples, self.controllers, self.extra, self.variants) if c.name not in self.skip
                and c.base_name not in self.skip]

    def cases(self, count: int) -> list:
        """``count`` fields from ``first_field`` (field ``i`` with seed ``i``), their running cost with
        :attr:`goal_distance` (the scene field; the Euclidean fields keep their keys)."""
        return field_cases(count, self.first_field, **goal_distance_params(self.goal_distance))

    def describe(self) -> str:
        label = "full" if self.name == "full" else f"--{self.name}"
        known = "" if self.known_fields is None else (
            f"; known disturbance at d > 0: {self.known_fields} fields"
            + ("" if self.known_samples is None else f" at K {braces(self.known_samples)}"))
        if self.first_field:
            known += f"; fields from seed {self.first_field}"
        if self.controllers:
            known += f"; controllers {', '.join(self.controllers)}"
        if not self.variants:
            known += "; no default variants"
        if self.skip:
            known += "; without " + ", ".join(self.skip)
        if self.equal_fields is not None:
            known += f"; equal compute on {self.equal_fields} fields"
        for ctrl, opts in self.extra:
            known += f"; variant {ctrl}: " + ", ".join(f"{k}={v}" for k, v in opts)
        if self.goal_distance != "euclidean":
            known += f"; distance to the goal {self.goal_distance}"
        return (f"{label}: fields {self.fields} (core) / {self.rest_fields} (rest); K {braces(self.samples)} (core "
                f"{braces(self.core_samples)}); disturbances {braces(self.disturbances)} (core "
                f"{braces(self.core_disturbances)}){known}; latency fields {self.latency_fields}; equal compute at K "
                f"{self.equal_samples}")

    def fields_of(self, samples: int, d: float, cfg: ControllerConfig | None = None) -> int:
        """Fields of a cell; the known-disturbance variant at ``d > 0`` may run on fewer (its solver cost)."""
        core = samples in self.core_samples and d in self.core_disturbances
        n = self.fields if core else self.rest_fields
        if cfg is not None and d > 0 and cfg.knows_disturbance:
            if self.known_samples is not None and samples not in self.known_samples:
                return 0
            if self.known_fields is not None:
                n = min(n, self.known_fields)
        return n

    def equal_fields_of(self, d: float, target: ControllerConfig) -> int:
        """Fields of the equal-compute MPPI at disturbance ``d``: those of the cell it is compared with, or
        the first ``equal_fields`` of them (``--equal-fields``: its large K is slow in a batch)."""
        n = self.fields_of(self.equal_samples, d, target)
        return n if self.equal_fields is None else min(n, self.equal_fields)

    def episodes(self) -> list[Episode]:
        keep = Keep(positions=True, diagnostics=True)
        return [Episode(scene, cfg, seed, d, self.max_steps, keep) for k in self.samples for d in self.disturbances
                for cfg in self.configs(k) for scene, seed in self.cases(self.fields_of(k, d, cfg))]


MODES = {
    "full": Mode("full", 100, 100, (30, 100, 300), (30, 100), (0.0, 0.5, 1.0, 2.0), (0.0, 1.0, 2.0), 3, 100),
    "quick": Mode("quick", 4, 4, (30,), (30,), (0.0, 1.0), (0.0, 1.0), 1, 30, known_fields=0,
                  ladder=(100, 300, 1000)),
}


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(","))


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(","))


def _mode(args: argparse.Namespace) -> Mode:
    mode = MODES["quick" if args.quick else "full"]
    changes: dict[str, Any] = {}
    for name in ("fields", "rest_fields", "latency_fields", "max_steps", "equal_samples", "equal_fields"):
        value = getattr(args, name)
        if value is not None:
            if value < (0 if name == "latency_fields" else 1):
                raise ValueError(f"--{name.replace('_', '-')}: expected a positive integer, got {value}")
            changes[name] = value
    if args.fields is not None and args.rest_fields is None:
        changes["rest_fields"] = args.fields
    if args.known_fields is not None:
        if args.known_fields < 0:
            raise ValueError(f"--known-fields: expected an integer >= 0, got {args.known_fields}")
        changes["known_fields"] = args.known_fields
    if args.known_samples is not None:
        changes["known_samples"] = _ints(args.known_samples)
    if args.first_field is not None:
        if args.first_field < 0:
            raise ValueError(f"--first-field: expected an integer >= 0, got {args.first_field}")
        changes["first_field"] = args.first_field
    if args.controllers is not None:
        names = tuple(args.controllers.split(","))
        unknown = sorted(set(names) - set(CONTROLLERS))
        if unknown:
            raise ValueError(f"--controllers: must be among {set(CONTROLLERS)}, got {unknown}")
        changes["controllers"] = names
    if args.variant:
        changes["extra"] = tuple(parse_variant(v) for v in args.variant)
    if args.goal_distance is not None:
        changes["goal_distance"] = args.goal_distance
    if args.no_variants:
        changes["variants"] = False
    if args.skip:
        names = {n for k in mode.samples for c in mode.configs(k) for n in (c.name, c.base_name)}
        unknown = sorted(set(args.skip) - names)
        if unknown:
            raise ValueError(f"--skip: expected configuration names of the grid ({sorted(names)}), got {unknown}")
        changes["skip"] = tuple(args.skip)
    if args.samples is not None:
        changes["samples"] = changes["core_samples"] = _ints(args.samples)
    if args.core_samples is not None:
        changes["core_samples"] = _ints(args.core_samples)
    for name in ("disturbances", "core_disturbances"):
        text = getattr(args, name)
        if text is None:
            continue
        ds = _floats(text)
        if any(not (math.isfinite(d) and d >= 0) for d in ds):
            raise ValueError(f"--{name.replace('_', '-')}: expected finite numbers >= 0, got {text}")
        changes[name] = ds
        if name == "disturbances" and args.core_disturbances is None:
            changes["core_disturbances"] = ds
    return dataclasses.replace(mode, **changes)


# ------------------------------------------------------------------------------------------------ tables
HEADER = ("controller", "K", "T", "fields", "success", "collision", "deadlock", "timeout", "steps: median [IQR]",
          "min clearance (m): worst (median)", "ms/step (E=1)")


def _row(cfg: ControllerConfig, s: dict[str, Any], latency: float | None, note: str = "") -> list[str]:
    return [cfg.base_name + note, str(cfg.samples), str(cfg.horizon), str(s["episodes"]), rate_cell(s["success"]),
            rate_cell(s["collision"]), rate_cell(s["deadlock"]), rate_cell(s["timeout"]), steps_cell(s),
            f"{num(s['min_clearance_worst'], '.3f')} ({num(s['min_clearance_median'], '.3f')})", num(latency, ".1f")]


def tables(mode: Mode, stats: dict, latency: dict, equal: dict | None) -> str:
    """One table per disturbance: every configuration (and the equal-compute MPPI row)."""
    parts = []
    for d in mode.disturbances:
        rows = [_row(cfg, stats[(cfg.key, d)], latency.get(cfg.key)) for k in mode.samples for cfg in mode.configs(k)
                if (cfg.key, d) in stats]
        if equal is not None and (equal["config"].key, d) in stats:
            rows.append(_row(equal["config"], stats[(equal["config"].key, d)], latency.get(equal["config"].key),
                             f", equal compute to MPPI-CBF K={mode.equal_samples}"))
        plant = "deterministic plant" if d == 0 else f"disturbance {d:g} per control channel"
        parts.append(f"**Cluttered fields, {plant}.**\n\n" + markdown_table(HEADER, rows))
    return "\n\n".join(parts)


def headline(mode: Mode, stats: dict, equal: dict | None) -> str:
    """Success / collision at K = ``equal_samples`` per controller (rows) and disturbance (columns)."""
    k = mode.equal_samples if mode.equal_samples in mode.samples else mode.samples[0]
    cfgs = mode.configs(k) + ([equal["config"]] if equal is not None else [])
    rows = []
    for cfg in cfgs:
        name = cfg.base_name + (f" (equal compute, K={cfg.samples}" + (
            f", {equal['fields']} fields)" if equal["fields"] != mode.fields_of(k, mode.disturbances[0]) else ")")
            if equal and cfg == equal["config"] else f", T={cfg.horizon}" if cfg.controller == "mppi" else "")
        rows.append([name] + [f"{stats[(cfg.key, d)]['success_rate']:.2f} / {stats[(cfg.key, d)]['collision_rate']:.2f}"
                              f" / {stats[(cfg.key, d)]['deadlock_rate']:.2f}" if (cfg.key, d) in stats else "-"
                              for d in mode.disturbances])
    n = mode.fields_of(k, mode.disturbances[0])
    return (f"Cluttered fields ({n} fields, 20 circles each, K = {k}): success / collision / deadlock rate per plant "
            "disturbance.\n\n" + markdown_table(["controller"] + [f"disturbance {d:g}" for d in mode.disturbances], rows))


def goals(mode: Mode, stats: dict) -> str:
    """The benchmark's targets against the measurements (a table; "-" where the cell did not run)."""
    def get(cfg, d):
        return stats.get((cfg.key, d))

    rows = []
    for k in mode.samples:
        cbf = [c for c in mode.configs(k) if c.controller == "mppi-cbf"]
        for c in cbf:
            s = get(c, 0.0)
            if s:
                rows.append([f"zero collisions, deterministic, K={k}", c.base_name, f"{s['collisions']}/{s['episodes']}",
                             "yes" if s["collisions"] == 0 else "**no**"])
    for k in (30, 100):
        if k not in mode.samples or 1.0 not in mode.disturbances:
            continue
        # MPPI T = 40 is a variant of the baseline, not a sixth; cells that did not run are left out
        five = [c for c in configs(k, mode.controllers) if c.horizon == 20 and get(c, 1.0)]
        top = max(get(c, 1.0)["success_rate"] for c in five)
        best = [c.base_name for c in five if get(c, 1.0)["success_rate"] == top]
        cbf = ControllerConfig("mppi-cbf", k, 20)
        rows.append([f"MPPI-CBF highest success at disturbance 1, K={k}",
                     ", ".join(f"{c.base_name} {get(c, 1.0)['success_rate']:.2f}" for c in five),
                     f"best: {' = '.join(best)}", "yes" if get(cbf, 1.0)["success_rate"] == top else
                     ("MPPI-CBF variant only" if any("MPPI-CBF" in b for b in best) else "**no**")])
    for k in mode.samples:
        known = next((c for c in configs(k, mode.controllers) if c.knows_disturbance), None)
        if known is None:
            continue
        mppi = ControllerConfig("mppi", k, 20)
        base = get(ControllerConfig("mppi-cbf", k, 20), 0.0)  # MPPI-CBF in the deterministic benchmark
        for d, cap in ((1.0, 0.02), (2.0, 0.10)):
            s, m = get(known, d), get(mppi, d)
            if not s or not base or not m:
                continue
            drop = base["success_rate"] - s["success_rate"]
            extra = (f"success {s['success_rate']:.2f} vs MPPI-CBF deterministic {base['success_rate']:.2f}" if d == 1.0 else
                     f"success {s['success_rate']:.2f} vs MPPI {m['success_rate']:.2f}")
            met = s["collision_rate"] <= cap and (drop <= 0.05 if d == 1.0 else s["success_rate"] >= m["success_rate"])
            rows.append([f"known disturbance, d={d:g}, K={k}: collision <= {cap:.0%}, "
                         + ("success within 5 points of d=0" if d == 1.0 else "success >= MPPI's"),
                         known.base_name, f"collision {s['collision_rate']:.2f} ({s['collisions']}/{s['episodes']}); "
                         + extra, "yes" if met else "**no**"])
    return markdown_table(["goal", "configuration", "measured", "met"], rows)


CAUSES = ("disturbance", "condition violated", "Euler step")


def causes_table(mode: Mode, records: Sequence[EpisodeRecord]) -> str:
    """Per configuration and disturbance, the collisions by cause (:mod:`torch_mppi_cbf.experiments.episodes`):
    and how often the executed action broke the CBF condition (share of steps, all episodes)."""
    rows = []
    by = group(records, lambda r: (r.config["key"], r.disturbance))
    for (key, d), recs in by.items():
        diags = [r.data.get("diagnostics") for r in recs if r.data.get("diagnostics")]
        if not diags:
            continue
        cols = [sum(x["cause"] == c for x in diags) for c in CAUSES]
        steps = sum(x["steps"] for x in diags)
        violated = sum(x["violated_steps"] for x in diags)
        inf = [x["infeasible_share"] for x in diags if x.get("infeasible_share") is not None]
        rows.append([recs[0].config["name"], str(recs[0].config["samples"]), str(recs[0].config["horizon"]), f"{d:g}",
                     str(sum(r.collided for r in recs)), *map(str, cols),
                     num(violated / steps if steps else None, ".3f"), num(median(inf), ".3f") if inf else "-"])
    return markdown_table(("controller", "K", "T", "disturbance", "collisions", *CAUSES,
                           "steps breaking the condition", "infeasible programs (median share)"), rows)


def speed_table(mode: Mode, stats: dict, latency: dict, equal: dict | None) -> str:
    """Latency (E = 1) against the batched cost per environment."""
    rows = []
    cfgs = [c for k in mode.samples for c in mode.configs(k)] + ([equal["config"]] if equal else [])
    for cfg in cfgs:
        s = stats.get((cfg.key, 0.0))
        if s is None:
            continue
        E = max(s["batch_sizes"])
        batch = s["ms_per_step"]
        lat = latency.get(cfg.key)
        per_env = None if batch is None else batch / E
        rows.append([cfg.base_name, str(cfg.samples), str(cfg.horizon), num(lat, ".1f"), str(E), num(batch, ".1f"),
                     num(per_env, ".2f"), num(None if lat is None or not per_env else lat / per_env, ".1f")])
    return markdown_table(("controller", "K", "T", "ms/step, E=1", "batch E", "ms/step of the batch",
                           "ms/step per environment", "batching gain"), rows)


# ----------------------------------------------------------------------------------------------- figures
def _positions(rec: EpisodeRecord) -> torch.Tensor:
    return torch.tensor(rec.data["positions"], dtype=torch.float64)


def figures(mode: Mode, out: str, records: Sequence[EpisodeRecord], equal: dict | None) -> dict[str, str]:
    """``fields_dist<d>.png`` per disturbance and ``deadlock.png``."""
    import matplotlib.pyplot as plt

    from torch_mppi_cbf.app.plotting import plot_trajectories

    paths = {}
    k = mode.equal_samples if mode.equal_samples in mode.samples else mode.samples[0]
    by = {(r.config["key"], r.disturbance, r.seed): r for r in records}
    shown = min(4, mode.fields_of(k, mode.disturbances[0]))
    seeds = [seed for _, seed in mode.cases(shown)]
    for d in mode.disturbances:
        cols = min(2, shown)
        rows = (shown + cols - 1) // cols
        fig, axes = plt.subplots(rows, cols, figsize=(8 * cols, 5.2 * rows), squeeze=False)
        for n, ax in enumerate(axes.flat):
            if n >= shown:
                ax.axis("off")
                continue
            i = seeds[n]
            # an episode that failed with an error (an invalid variant) has no trajectory to draw
            cfgs = [c for c in mode.configs(k) if (c.key, d, i) in by and "positions" in (by[(c.key, d, i)].data or {})]
            plot_trajectories(cluttered_field(i), [_positions(by[(c.key, d, i)]) for c in cfgs], ax=ax,
                              labels=[f"{c.base_name}, T={c.horizon}: {by[(c.key, d, i)].outcome}" for c in cfgs],
                              title=f"field {i}, K = {k}, disturbance {d:g}")
            ax.legend(fontsize="x-small", loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3)
        path = os.path.join(out, f"fields_dist{d:g}.png")
        fig.tight_layout()
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        paths[f"fields_dist{d:g}"] = path
    dead = [r for r in records if r.outcome == "deadlock" and "positions" in r.data]
    if dead:
        pick = min(dead, key=lambda r: (r.config["controller"] != "mppi-cbf", r.disturbance != 0,
                                        abs(r.config["samples"] - k), r.seed))
        xy = _positions(pick)
        scenario = cluttered_field(pick.scene["params"]["seed"])
        goal = torch.tensor(scenario.goal, dtype=torch.float64)
        dist = torch.linalg.vector_norm(xy - goal, dim=-1)
        W = RULES.stall_window
        fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4.2))
        plot_trajectories(scenario, [xy], ax=a, labels=[f"{pick.config['name']}, K={pick.config['samples']}"],
                          title=f"Deadlock: field {pick.seed}, disturbance {pick.disturbance:g}, {pick.steps} steps")
        a.plot(xy[-W - 1:, 0], xy[-W - 1:, 1], color="red", linewidth=3, label=f"last {W} steps", zorder=4)
        a.legend(fontsize="small")
        t = torch.arange(len(dist)) * scenario.dt
        b.plot(t, dist)
        b.axvspan(float(t[-W - 1]), float(t[-1]), color="red", alpha=0.2,
                  label=f"progress {float(dist[-W - 1] - dist[-1]):.3f} m < {RULES.stall_progress:g} m")
        b.set_xlabel("t (s)")
        b.set_ylabel("distance to the goal (m)")
        b.legend()
        path = os.path.join(out, "deadlock.png")
        fig.tight_layout()
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        paths["deadlock"] = path
    return paths


# --------------------------------------------------------------------------------------------- main
def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    """The options (``prog``: the command shown in the usage line and recorded with the results)."""
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="4 fields, K = 30, disturbance 0 and 1 (about 2 minutes)")
    p.add_argument("--fields", type=int, default=None, help="fields of the core cells (default: the mode's)")
    p.add_argument("--rest-fields", type=int, default=None, help="fields of the other cells (default: --fields)")
    p.add_argument("--samples", default=None, help="K values, comma separated (all core)")
    p.add_argument("--disturbances", default=None, help="plant disturbances, comma separated (all core)")
    p.add_argument("--core-samples", default=None, help="the K of the core cells (default: all of --samples)")
    p.add_argument("--core-disturbances", default=None, help="the disturbances of the core cells (default: all)")
    p.add_argument("--latency-fields", type=int, default=None, help="fields of the E = 1 latency runs")
    p.add_argument("--equal-samples", type=int, default=None, help="MPPI-CBF's K that the equal-compute MPPI matches")
    p.add_argument("--equal-fields", type=int, default=None,
                   help="fields of the equal-compute MPPI (default: those of the MPPI-CBF cells it is compared with)")
    p.add_argument("--known-fields", type=int, default=None,
                   help="fields of the known-disturbance variant at disturbance > 0 (default: as the others; "
                   "--quick: 0)")
    p.add_argument("--known-samples", default=None, help="K of the known-disturbance variant at disturbance > 0")
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the field's, 240)")
    p.add_argument("--first-field", type=int, default=None, help="first field seed (default 0; e.g. 1000 for tuning "
                   "fields disjoint from the benchmark's)")
    p.add_argument("--controllers", default=None, help="only these controllers (comma separated)")
    p.add_argument("--variant", action="append", default=[], metavar="CONTROLLER:key=value,...",
                   help="an extra variant, e.g. mppi-cbf:condition=discrete,gamma=0.3 (repeatable)")
    p.add_argument("--goal-distance", default=None, choices=GOAL_DISTANCES,
                   help="the running cost's distance to the goal (the fields' goal_distance; default the paper's)")
    p.add_argument("--no-variants", action="store_true", help="leave out the default VARIANTS (MPPI T = 40, ...)")
    p.add_argument("--skip", action="append", default=[], metavar="NAME",
                   help="leave out a configuration by its table name, e.g. 'MPPI-CBF (paper)' or 'MPPI, T=40' "
                   "(repeatable)")
    p.add_argument("--batch-size", type=int, default=100, help="environments per batched controller (default 100)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--executor", default="local", choices=EXECUTORS)
    p.add_argument("--address", default=None, help="Ray cluster address (--executor ray)")
    p.add_argument("--out", default=os.path.join("runs", "clutter"))
    p.add_argument("--export", default=None, metavar="DIR", help="write the fields as scenario JSON into DIR and exit")
    p.add_argument("--resume", action="store_true", help="reuse the matching records in OUT")
    p.add_argument("--update-docs", action="store_true", help="write docs/results.md, BENCHMARKS.md and README.md sections")
    p.add_argument("--docs", default=".", help="repository root for --update-docs (default: the current directory)")
    p.add_argument("--quiet", action="store_true")
    return p


def _doc_targets(root: str) -> list[tuple[str, str]]:
    return [(os.path.join(root, "docs", "results.md"), ""), (os.path.join(root, "BENCHMARKS.md"), "-speed"),
            (os.path.join(root, "README.md"), "-headline")]


def run(args: argparse.Namespace) -> int:
    mode = _mode(args)
    if args.batch_size < 1 or args.workers < 1:
        raise ValueError(f"--batch-size, --workers: expected positive integers, got {args.batch_size}, {args.workers}")
    if args.export is not None:
        seeds = range(max(mode.fields, mode.rest_fields))
        paths = export_fields(args.export, seeds)
        print(f"Wrote {len(paths)} fields to {args.export} (run one: torch-mppi-cbf run --scenario {paths[0]} "
              "--controller mppi-cbf --samples 100 --horizon 20 --seeds 0:1 --out runs/field0)")
        return 0
    if args.update_docs:
        for path, name in _doc_targets(args.docs):
            read_section_bounds(path, *MARKERS[name], name="--update-docs")
    executor = make_executor(args.executor, workers=args.workers, address=args.address)
    torch.set_num_threads(1)
    out = args.out
    os.makedirs(out, exist_ok=True)
    command = args.command
    progress = not args.quiet
    episodes = mode.episodes()
    print(f"{mode.describe()}\n{len(episodes)} episodes; {RULES.describe()}", flush=True)
    durations: dict[str, float] = {}
    with executor:
        main = run_sweep(episodes, os.path.join(out, "episodes.jsonl"), rules=RULES, executor=executor, loop="batch",
                         batch_size=args.batch_size, max_batch_samples=200_000, resume=args.resume, progress=progress,
                         command=command)
        durations["grid"] = main.duration_s
        print(f"grid: {main.ran} episodes run, {main.reused} reused, {main.duration_s / 60:.1f} min", flush=True)

        # Latency: single robots (E = 1), deterministic plant, in this process one after the other.
        lat_cases = mode.cases(mode.latency_fields)
        lat_cfgs = [c for k in mode.samples for c in mode.configs(k)]
        lat_eps = [Episode(scene, c, seed, 0.0, mode.max_steps) for c in lat_cfgs for scene, seed in lat_cases]
        lat = run_sweep(lat_eps, os.path.join(out, "latency.jsonl"), rules=RULES, loop="batch", batch_size=1,
                        resume=args.resume, progress=progress, command=command)
        durations["latency"] = lat.duration_s
        latency = {cfg.key: median(r.ms_per_step for r in lat.of([e for e in lat_eps if e.config == cfg]))
                   for cfg in lat_cfgs}

        # Equal compute: MPPI at the K whose time per step matches MPPI-CBF (gaussian)'s at K = equal_samples.
        equal = None
        target_cfg = ControllerConfig("mppi-cbf", mode.equal_samples, 20)
        target = latency.get(target_cfg.key)
        if target is not None and "mppi" in (mode.controllers or CONTROLLERS):
            cal_path = os.path.join(out, "calibration.json")
            cal = None
            if args.resume and os.path.exists(cal_path):
                with open(cal_path, encoding="utf-8") as fh:
                    cal = json.load(fh)
                if cal.get("target_key") != target_cfg.key:
                    cal = None
            if cal is None:
                cal = calibrate_samples(ControllerConfig("mppi", 100, 20), target, lat_cases,
                                        os.path.join(out, "calibration.jsonl"), ladder=mode.ladder, rules=RULES,
                                        max_steps=min(30, mode.max_steps or 30))
                cal["target_key"] = target_cfg.key
                with open(cal_path, "w", encoding="utf-8") as fh:
                    json.dump(cal, fh, indent=1)
            eq_cfg = ControllerConfig("mppi", int(cal["samples"]), 20)
            # The fields and plants of the MPPI-CBF cells it is compared with.
            eq_eps = [Episode(scene, eq_cfg, seed, d, mode.max_steps, Keep(positions=True, diagnostics=True))
                      for d in mode.disturbances
                      for scene, seed in mode.cases(mode.equal_fields_of(d, target_cfg))]
            eq = run_sweep(eq_eps, os.path.join(out, "equal_compute.jsonl"), rules=RULES, executor=executor,
                           loop="batch", batch_size=args.batch_size, max_batch_samples=200_000, resume=args.resume,
                           progress=progress, command=command)
            durations["equal_compute"] = eq.duration_s
            latency[eq_cfg.key] = latency_ms(eq_cfg, lat_cases, os.path.join(out, "latency_equal.jsonl"),
                                             max_steps=mode.max_steps, rules=RULES, resume=args.resume)
            equal = {"config": eq_cfg, "calibration": cal, "records": eq.of(eq_eps),
                     "fields": mode.equal_fields_of(mode.disturbances[0], target_cfg)}

    records = main.of(episodes) + (equal["records"] if equal else [])
    stats = {key: summarize(recs) for key, recs in
             group(records, lambda r: (r.config["key"], r.disturbance)).items()}
    paths = figures(mode, out, main.of(episodes), equal)
    # TensorBoard: a run per controller variant, each metric against K, one curve per disturbance.
    cfg_of = {c.key: c for k in mode.samples for c in mode.configs(k)} | ({equal["config"].key: equal["config"]} if equal else {})
    points: dict[str, list] = {}
    for (key, d), s in stats.items():
        cfg = cfg_of[key]
        family = cfg.key.replace(f"_N{cfg.samples}", "") + ("_equal-compute" if equal and cfg == equal["config"] else "")
        points.setdefault(family, []).extend(
            (f"{m}/disturbance_{d:g}", cfg.samples, s[m])
            for m in ("success_rate", "collision_rate", "deadlock_rate", "timeout_rate", "steps_median",
                      "min_clearance_median"))
        points[family].append(("latency_ms", cfg.samples, latency.get(key)))
    for family, pts in points.items():
        write_scalars(os.path.join(out, "tb"), family, pts)

    prov = main.provenance
    total = sum(durations.values())
    meta = (f"Measured with `{command}` ({mode.describe()}; {len(records)} episodes), "
            f"{total / 60:.1f} min in all (grid "
            f"{durations['grid'] / 60:.1f} min on {executor.describe()}, latency {durations['latency'] / 60:.1f} min"
            + (f", equal compute {durations['equal_compute'] / 60:.1f} min" if "equal_compute" in durations else "")
            + f"). Machine: {prov['machine']['platform']}, {prov['machine']['cpus']} CPUs, shared with other jobs; "
            f"versions: " + ", ".join(f"{k} {v}" for k, v in prov["versions"].items()) + ". " + RULES.describe()
            + ". Rates with Wilson 95 % intervals and counts; steps over successful episodes; ms/step: median over "
            f"{mode.latency_fields} field(s) of single-robot (E = 1) episodes, deterministic plant, one torch thread.")
    if equal:
        c = equal["calibration"]
        meta += (f" Equal compute: MPPI K = {equal['config'].samples}, calibrated to MPPI-CBF (gaussian)'s "
                 f"{c['target_ms']:.1f} ms/step at K = {mode.equal_samples} (ladder K, ms: "
                 + ", ".join(f"{k}: {ms:.1f}" for k, ms in c["ladder"]) + ")"
                 + ("." if c["bracket"] else ": the target lies beyond the ladder, which was clipped at its end."))
    body = (meta + "\n\n" + tables(mode, stats, latency, equal) + "\n\n**Targets of the benchmark.**\n\n"
            + goals(mode, stats) + "\n\n**Collisions by cause** (at the step that entered the obstacle: "
            "`disturbance` = the disturbance-free step would have stayed outside; `condition violated` = the "
            "executed action broke the CBF condition; `Euler step` = the condition held, the discrete step "
            "crossed), and the share of steps whose executed action broke the CBF condition "
            "(`torch_mppi_cbf.experiments.episodes`):\n\n" + causes_table(mode, records) + "\n")
    speed = ("Clutter benchmark, time per control step: a single robot (E = 1, the latency) against the batched "
             "run of the benchmark (E fields in one controller), deterministic plant. " + meta.split(". Rates")[0]
             + ".\n\n" + speed_table(mode, stats, latency, equal) + "\n")
    head = headline(mode, stats, equal) + ("\n\nFrom `" + command + "`; every table: "
                                          "[docs/results.md](docs/results.md#cluttered-fields).\n")
    with open(os.path.join(out, "tables.md"), "w", encoding="utf-8") as fh:
        fh.write("# Cluttered-field benchmark\n\n" + body + "\n## Speed\n\n" + speed + "\n## Headline\n\n" + head)
    summary = {"mode": dataclasses.asdict(mode), "describe": mode.describe(), "command": command,
               "fields": describe(FieldSpec()), "rules": dataclasses.asdict(RULES), "durations_s": durations,
               "provenance": prov, "latency_ms": latency, "figures": paths,
               "calibration": equal["calibration"] if equal else None,
               "stats": {f"{k}|{d:g}": s for (k, d), s in stats.items()}}
    with open(os.path.join(out, "summary.json"), "w", encoding="utf-8") as fh:
        json.dump(json_safe(summary), fh, indent=1, allow_nan=False)
        fh.write("\n")
    if args.update_docs:
        for (path, name), text in zip(_doc_targets(args.docs), (body, speed, head)):
            replace_section(path, *MARKERS[name], text, name="--update-docs")
    print(body)
    print(f"Wrote {out}/tables.md, summary.json, episodes.jsonl, latency.jsonl, {len(paths)} figures, tb/. "
          f"Duration: {total / 60:.1f} min.")
    errors = main.errors + lat.errors + (sum(r.error is not None for r in equal["records"]) if equal else 0)
    if errors:
        print(f"error: {errors} episode(s) raised an exception (see the .jsonl files)", file=sys.stderr)
    return 1 if errors else 0


def main(argv: Sequence[str] | None = None, prog: str = PROG, defaults: dict[str, Any] | None = None) -> int:
    """Entry point (``argv`` default ``sys.argv[1:]``; ``prog``: the command recorded with the results;
    ``defaults``: other option defaults); returns 0, 1 (an episode raised), 2 (invalid argument: ``error: ...`` on
    stderr) or 130 (interrupted; ``--resume`` continues)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(prog)
    parser.set_defaults(**(defaults or {}), command=shlex.join([*shlex.split(prog), *argv]))
    return script_main(parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
