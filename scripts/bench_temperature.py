"""Fixed temperatures against ``lambda_="auto"`` for MPPI and MPPI-CBF on the library's scene families; a section
of BENCHMARKS.md (docs/tuning-a-new-robot.md reads it).

Temperatures (:data:`TEMPERATURES`): fixed ``lambda in {0.01, 0.1, 0.5, 1, 10}`` and ``lambda_="auto"`` with
``target_ess in {0.05, 0.1, 0.3}`` (the temperature chosen per call so that the weights' effective sample size is
``target_ess K``). Families (:data:`FAMILIES`), every scene run with seeds ``0 .. N-1`` (fields: field ``i`` with
seed ``i``):

* ``paper``: the paper's unicycle scenes ``single`` and ``narrow`` (no limits, the controllers' default noise,
  the identity covariance);
* ``fields``: cluttered fields (:func:`torch_mppi_cbf.experiments.fields.cluttered_field`), the unicycle;
* ``models``: the ``single`` scene for the double integrator and the dynamic unicycle (``|u_i| <= 2``, as
  ``bench_models`` runs them) and the kinematic bicycle (``0 <= v <= 2``, ``|delta| <= 0.6``), noise std a
  quarter of each channel's largest ``|limit|`` (0.5 for ``|u| <= 2``: bench_models' noise), the condition each model
  needs (:func:`~torch_mppi_cbf.cbf.conditions.condition_for`: ``hocbf`` for relative degree two);
* ``scaled``: ``single`` and the fields with the cost times 100 (scenario field ``cost_scale``; MPPI's collision
  penalty times 100 too, so the whole trajectory cost scales): ``lambda_="auto"`` sees the same weights,
  a fixed ``lambda`` acts as ``lambda / 100``.

K = 100, T = 20; the N episodes of a (scene kind, controller, temperature) run as one batched controller
(E = N environments, :func:`~torch_mppi_cbf.experiments.episodes.run_batch`), so ms per call is the batch's;
episodes stop at the goal, the first collision, a deadlock (less than 0.25 m of progress over 40 steps) or the
step limit; one torch thread.

Example:
    python scripts/bench_temperature.py                      # the full table (21.5 minutes on 2 shared cores)
    python scripts/bench_temperature.py --quick --no-write   # smoke test (2 seeds, K = 8, T = 4, 5 steps)
    python scripts/bench_temperature.py --families models --temperatures "auto 0.1" --noise-scale 2 --no-write
                                                             # a noise sweep point (--horizon: a horizon sweep)
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import statistics
import sys
import tempfile

import torch

from torch_mppi_cbf.experiments import ControllerConfig, Episode, Rules, Scene, run_sweep
from torch_mppi_cbf.experiments.stats import wilson_interval
from torch_mppi_cbf.experiments.tables import markdown_table, write_section

START, END = "<!-- bench_temperature:start -->", "<!-- bench_temperature:end -->"
RULES = Rules(stop_on_collision=True, stop_on_stall=True, stall_window=40, stall_progress=0.25)
TEMPERATURES = {"0.01": {"lambda_": 0.01}, "0.1": {"lambda_": 0.1}, "0.5": {"lambda_": 0.5}, "1": {"lambda_": 1.0},
                "10": {"lambda_": 10.0}, "auto 0.05": {"lambda_": "auto", "target_ess": 0.05},
                "auto 0.1": {"lambda_": "auto", "target_ess": 0.1}, "auto 0.3": {"lambda_": "auto", "target_ess": 0.3}}
"""Column label -> temperature options."""
CONTROLLERS = {"MPPI": "mppi", "MPPI-CBF": "mppi-cbf"}
SCALE = 100.0
PENALTY = 1e4
"""MPPI's collision penalty per unsafe state (its default), times :data:`SCALE` in the scaled family."""
MODELS = {"double-integrator": ((-2.0, -2.0), (2.0, 2.0)), "dynamic-unicycle": ((-2.0, -2.0), (2.0, 2.0)),
          "bicycle": ((0.0, -0.6), (2.0, 0.6))}
"""Model -> (u_min, u_max) of the ``models`` family."""


def _diag(std) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(s * s if i == j else 0.0 for j in range(len(std))) for i, s in enumerate(std))


def _noise(lo, hi, scale: float = 1.0) -> tuple[tuple[float, ...], ...]:
    """``diag(0.25 scale max(|u_min|, |u_max|))^2``: a quarter of each channel's largest ``|limit|``, times ``scale``."""
    return _diag([0.25 * scale * max(abs(a), abs(b)) for a, b in zip(lo, hi)])


def kinds(family: str, fields: int, noise_scale: float = 1.0) -> list[tuple[str, list[Scene], dict]]:
    """``(row label, scenes (one per seed), extra controller options)`` of a family's scene kinds; ``noise_scale``
    multiplies the sampling standard deviation (the unicycle's default: 1 per channel)."""
    default = {} if noise_scale == 1.0 else {"noise_sigma": _diag([noise_scale] * 2)}
    if family == "paper":
        return [(k, [Scene(k)] * fields, default) for k in ("single", "narrow")]
    if family == "fields":
        return [("fields", [Scene("field", seed=i) for i in range(fields)], default)]
    if family == "models":
        return [(f"{m} single", [Scene("single", dynamics=m, u_min=lo, u_max=hi)] * fields,
                 {"noise_sigma": _noise(lo, hi, noise_scale)}) for m, (lo, hi) in MODELS.items()]
    if family == "scaled":
        return [(f"single, cost x{SCALE:g}", [Scene("single", cost_scale=SCALE)] * fields, default),
                (f"fields, cost x{SCALE:g}", [Scene("field", seed=i, cost_scale=SCALE) for i in range(fields)], default)]
    raise ValueError(f"--families: unknown family {family!r}; choose from {FAMILIES}")


FAMILIES = ("paper", "fields", "models", "scaled")


def parse_option(text: str) -> tuple[str, float | str]:
    """``"alpha=2"`` -> ``("alpha", 2.0)``; ``"limits=rows"`` -> ``("limits", "rows")``.

    Raises:
        SystemExit: naming ``--cbf-option``, for text without ``=``.
    """
    name, eq, value = text.partition("=")
    if not name or not eq or not value:
        raise SystemExit(f"--cbf-option: expected NAME=VALUE, got {text!r}")
    try:
        return name, float(value)
    except ValueError:
        return name, value


def episodes(families, seeds: int, samples: int, horizon: int, max_steps, temperatures,
             noise_scale: float = 1.0, cbf_options: dict | None = None) -> tuple[list[Episode], dict]:
    """The episodes (scene kind, controller, temperature major: a batch holds one kind) and ``{setup key: row}``."""
    out, rows = [], {}
    for family in families:
        for label, scenes, extra in kinds(family, seeds, noise_scale):
            for name, ctrl in CONTROLLERS.items():
                for temp in temperatures:
                    opts = {**TEMPERATURES[temp], **extra}
                    if ctrl == "mppi-cbf":
                        opts.update(cbf_options or {})
                    if ctrl == "mppi":
                        opts["collision_penalty"] = PENALTY * (SCALE if "cost x" in label else 1.0)
                    cfg = ControllerConfig(ctrl, samples, horizon, options=opts, label=f"{name}, lambda {temp}")
                    for seed, scene in enumerate(scenes):
                        ep = Episode(scene, cfg, seed, 0.0, max_steps)
                        out.append(ep)
                        rows[ep.setup_key] = (label, name, temp)
    return out, rows


def summarize(records, rows) -> dict:
    """Per ``(scene kind, controller, temperature)``: counts, cost of the successes, ESS and ms per call."""
    by: dict = {}
    for rec in records:
        by.setdefault(rows[rec.key], []).append(rec)
    out = {}
    for key, recs in by.items():
        costs = [r.total_cost for r in recs if r.success and r.total_cost is not None]
        ess = [r.ess for r in recs if r.ess is not None]
        out[key] = {"n": len(recs), "success": sum(r.success for r in recs), "collided": sum(r.collided for r in recs),
                    "deadlocked": sum(r.deadlocked for r in recs), "errors": sum(r.error is not None for r in recs),
                    "cost": statistics.fmean(costs) if costs else None,
                    "cost_sd": statistics.stdev(costs) if len(costs) > 1 else None,
                    "ess": statistics.fmean(ess) if ess else None, "ess_min": min(ess, default=None),
                    "ess_max": max(ess, default=None),
                    "ms": statistics.median(r.ms_per_step for r in recs if r.ms_per_step is not None)
                    if any(r.ms_per_step is not None for r in recs) else None}
    return out


def _f(x, fmt) -> str:
    return "-" if x is None else format(x, fmt)


def tables(stats: dict, temperatures, samples: int) -> str:
    """The compact table (success / collisions per temperature) and the full one (every measure)."""
    kinds_ = list(dict.fromkeys((k[0], k[1]) for k in stats))
    head = ["scene", "controller"] + [f"lambda {t}" for t in temperatures]
    rows = []
    for kind, ctrl in kinds_:
        cells = []
        for t in temperatures:
            s = stats.get((kind, ctrl, t))
            cells.append("-" if s is None else f"{s['success']}/{s['n']}" + (f" ({s['collided']} coll.)" if s["collided"] else ""))
        rows.append([kind, ctrl] + cells)
    compact = markdown_table(head, rows)
    head = ["scene", "controller", "lambda", "success [95 % CI]", "collisions", "deadlocks",
            "cost of successes, mean (sd)", f"ESS of K = {samples}, mean [min, max]", "ms per call (batch)"]
    rows = []
    for (kind, ctrl, t), s in stats.items():
        lo, hi = wilson_interval(int(s["success"]), int(s["n"]))
        rows.append([kind, ctrl, t, f"{s['success']}/{s['n']} [{100 * lo:.0f}, {100 * hi:.0f} %]", str(s["collided"]),
                     str(s["deadlocked"]), f"{_f(s['cost'], '.0f')} ({_f(s['cost_sd'], '.0f')})",
                     f"{_f(s['ess'], '.1f')} [{_f(s['ess_min'], '.1f')}, {_f(s['ess_max'], '.1f')}]", _f(s["ms"], ".1f")])
    return compact + "\n\n" + markdown_table(head, rows)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="2 seeds, K = 8, T = 4, 5 steps (a smoke test)")
    p.add_argument("--seeds", type=int, default=5, help="seeds (and fields) per scene kind (default 5)")
    p.add_argument("--families", default=",".join(FAMILIES), help=f"comma separated, of {FAMILIES}")
    p.add_argument("--temperatures", default=",".join(TEMPERATURES), help=f"comma separated, of {list(TEMPERATURES)}")
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--max-steps", type=int, default=None, help="step limit (default: each scenario's)")
    p.add_argument("--noise-scale", type=float, default=1.0,
                   help="factor on every sampling standard deviation (a noise sweep; default 1)")
    p.add_argument("--cbf-option", action="append", default=[], metavar="NAME=VALUE",
                   help="an option of MPPI-CBF's configurations, e.g. alpha=2 or limits=rows (repeatable)")
    p.add_argument("--results", default=None, help="the engine's JSON-lines file (default: a temporary one)")
    p.add_argument("--resume", action="store_true", help="reuse the episodes already in --results")
    p.add_argument("--no-write", action="store_true", help="print only, do not update BENCHMARKS.md")
    a = p.parse_args(argv)
    families = [f.strip() for f in a.families.split(",") if f.strip()]
    temps = [t.strip() for t in a.temperatures.split(",") if t.strip()]
    if sorted(set(families) - set(FAMILIES)):
        raise SystemExit(f"--families: unknown {sorted(set(families) - set(FAMILIES))}; choose from {FAMILIES}")
    if sorted(set(temps) - set(TEMPERATURES)):
        raise SystemExit(f"--temperatures: unknown {sorted(set(temps) - set(TEMPERATURES))}; choose from {list(TEMPERATURES)}")
    if not a.noise_scale > 0:
        raise SystemExit(f"--noise-scale: expected a number > 0, got {a.noise_scale}")
    if a.quick:
        a.seeds, a.samples, a.horizon, a.max_steps = 2, 8, 4, 5
    torch.set_num_threads(1)
    eps, rows = episodes(families, a.seeds, a.samples, a.horizon, a.max_steps, temps, a.noise_scale,
                         dict(parse_option(o) for o in a.cbf_option))
    path = a.results or os.path.join(tempfile.mkdtemp(), "temperature.jsonl")
    result = run_sweep(eps, path, rules=RULES, loop="batch", batch_size=a.seeds, resume=a.resume,
                       progress=not a.quick, command=" ".join(sys.argv))
    stats = summarize(result.of(eps), rows)
    prov = result.provenance
    command = shlex.join(["python", "scripts/bench_temperature.py", *(argv if argv is not None else sys.argv[1:])])
    text = "\n".join([
        tables(stats, temps, a.samples), "",
        f"Families {', '.join(families)}; {a.seeds} seeds (fields) per scene kind, K = {a.samples}, T = {a.horizon}, "
        f"noise std x {a.noise_scale:g}, " + "".join(f"MPPI-CBF {o}, " for o in a.cbf_option) +
        f"step limit {a.max_steps or 'the scenario' + chr(39) + 's'}; {RULES.describe()}. Success: reached without "
        f"collision; cost: the paper's running cost summed over a successful episode (unscaled in the scaled rows); "
        f"ESS: each episode's mean over its control calls; ms per call: median over episodes of the batch's "
        f"(E = {a.seeds}) mean time per control call. {result.duration_s / 60:.1f} min on {prov['machine']['platform']} "
        f"({os.cpu_count()} cores, shared), {torch.get_num_threads()} torch thread, torch {torch.__version__}, "
        f"Python {platform.python_version()}.", "", f"Command: `{command}`"])
    print(text)
    if result.errors:
        print(f"error: {result.errors} episode(s) raised (see {path})", file=sys.stderr)
    if not a.no_write and not a.quick:
        write_section("BENCHMARKS.md", START, END, "## Temperature: fixed against automatic\n\n" + text)
    return stats


if __name__ == "__main__":
    main()
