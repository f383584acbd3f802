"""The public cluttered-field protocol: MPPI and MPPI-CBF (both objectives) on its fields; a section of BENCHMARKS.md.

The protocol (:data:`torch_mppi_cbf.experiments.fields.PROTOCOL`, scene ``"protocol"`` of the engine): 20 circles
of radius 0.38-0.72 m inflated by the disc of a 1.0 x 0.4 m body, 72 % along the start-goal segment, overlaps
allowed; the paper's unicycle with ``v in [-0.45, 1.45]`` m/s and ``|omega| <= 2.2`` rad/s, ``dt = 0.1``, 900
steps; every controller with ``K = 240``, ``T = 36``, ``lambda = 0.5`` and a sampling standard deviation of
1.2 times each control's range. A slow, range-limited robot with large sampling noise, a long horizon and a
body larger than a point: where a safe distribution that collapses its spread stands still.

Rows: MPPI (its collision penalty), MPPI-CBF with ``objective="floor"`` (the default), ``objective="explore"``
and ``objective="paper"`` (and, asked for by ``--controllers``, MPPI-CBF with ``lambda_="auto"``), each with the
running cost's distance to the goal of ``--goal-distance``: ``euclidean`` (the paper's straight-line
distance) and ``geodesic`` (the shortest way round the obstacles, :mod:`torch_mppi_cbf.cost_to_go`; the
scene's ``goal_distance``); each with success (reached without collision), collisions and deadlocks (no
progress over the engine's stall window) and their 95 % Wilson intervals over the fields. Episodes run on the
experiment engine (single-robot episodes, field ``i`` with seed ``i``).

Example:
    python scripts/bench_protocol.py --fields 20                # fields 0..19, both costs (about an hour on 2 cores)
    python scripts/bench_protocol.py --fields 100 --goal-distance geodesic
    python scripts/bench_protocol.py --quick --no-write         # smoke test (2 fields, K = 8, T = 4, 5 steps)
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile

import torch

from torch_mppi_cbf.experiments import ControllerConfig, Grid, Scene, run_sweep
from torch_mppi_cbf.experiments.grid import goal_distance_of, goal_distance_params, parse_goal_distances
from torch_mppi_cbf.experiments.fields import PROTOCOL_LIMITS
from torch_mppi_cbf.experiments.stats import wilson_interval
from torch_mppi_cbf.experiments.tables import write_section
from torch_mppi_cbf.sim.loop import Rules
from torch_mppi_cbf.sim.scenarios import GOAL_DISTANCES

START, END = "<!-- bench_protocol:start -->", "<!-- bench_protocol:end -->"
GEODESIC_START, GEODESIC_END = "<!-- bench_protocol:geodesic:start -->", "<!-- bench_protocol:geodesic:end -->"
LAMBDA = 0.5
STALL_WINDOW = 100
"""An episode that gains less than 0.25 m towards the goal over 100 steps (10 s) stops as a deadlock."""
NOISE_FACTOR = 1.2
"""Sampling standard deviation per channel, in units of the channel's range."""
VARIANTS = {
    "mppi": ("mppi", {}),
    "mppi-cbf (floor)": ("mppi-cbf", {"objective": "floor"}),
    "mppi-cbf (explore)": ("mppi-cbf", {"objective": "explore"}),
    "mppi-cbf (paper)": ("mppi-cbf", {"objective": "paper"}),
    "mppi-cbf (auto lambda)": ("mppi-cbf", {"lambda_": "auto"}),
}


def noise_sigma() -> list[list[float]]:
    """``diag(1.2 (u_max - u_min))^2``: the protocol's sampling covariance."""
    lo, hi = PROTOCOL_LIMITS
    std = [NOISE_FACTOR * (b - a) for a, b in zip(lo, hi)]
    return [[std[0] ** 2, 0.0], [0.0, std[1] ** 2]]


def configs(names, samples: int, horizon: int) -> list[ControllerConfig]:
    out = []
    for name in names:
        controller, options = VARIANTS[name]
        opts = {"lambda_": LAMBDA, "noise_sigma": tuple(map(tuple, noise_sigma())), **options}
        out.append(ControllerConfig(controller, samples, horizon, options=opts, label=name))
    return out


def row_label(record) -> str:
    """``"<configuration label>, <goal distance>"``: the configuration and the scene's cost."""
    return f"{record.config['label']}, {goal_distance_of(record.scene['params'])}"


def summarize(records) -> dict[str, dict[str, float]]:
    """Per row (:func:`row_label`): counts of success, collision and deadlock, and the mean step time."""
    by: dict[str, list] = {}
    for rec in records:
        by.setdefault(row_label(rec), []).append(rec)
    out = {}
    for label, recs in by.items():
        n = len(recs)
        succ = sum(bool(r.reached and not r.collided) for r in recs)
        coll = sum(bool(r.collided) for r in recs)
        dead = sum(bool(r.deadlocked) for r in recs)
        out[label] = {"n": n, "success": succ, "collided": coll, "deadlocked": dead,
                      "ms": sum(r.ms_per_step for r in recs) / n, "errors": sum(r.error is not None for r in recs)}
    return out


def field_times(seeds) -> str:
    """One line: the time to build each field's geodesic cost (its Dijkstra solve), min / median / max."""
    import statistics
    import time

    times, shape = [], None
    for seed in seeds:
        scene = Scene("protocol", seed=seed, goal_distance="geodesic").scenario()
        start = time.perf_counter()
        shape = scene.cost().distance.grid_shape
        times.append(1e3 * (time.perf_counter() - start))
    return (f"Building the geodesic cost (one Dijkstra solve per field, grids of about {shape[0]} x {shape[1]} nodes at "
            f"0.1 m): {min(times):.0f} / {statistics.median(times):.0f} / {max(times):.0f} ms (min / median / max over "
            f"{len(times)} fields).")


def table(stats: dict[str, dict[str, float]]) -> str:
    rows = ["| controller | distance to the goal | fields | success | 95 % CI | collisions | deadlocks | ms per step |",
            "|---|---|---|---|---|---|---|---|"]

    def order(item):
        name, dist = item[0].rsplit(", ", 1)
        kind = dist.split(" ")[0]
        return (GOAL_DISTANCES.index(kind) if kind in GOAL_DISTANCES else 9, dist, list(VARIANTS).index(name) if name in VARIANTS else 99)

    for label, s in sorted(stats.items(), key=order):
        lo, hi = wilson_interval(int(s["success"]), int(s["n"]))
        name, dist = label.rsplit(", ", 1)
        rows.append(f"| {name} | {dist} | {s['n']} | {s['success']}/{s['n']} | {100 * lo:.0f}-{100 * hi:.0f} % | "
                    f"{s['collided']} | {s['deadlocked']} | {s['ms']:.0f} |")
    return "\n".join(rows)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="2 fields, K = 8, T = 4, 5 steps (a smoke test)")
    p.add_argument("--fields", type=int, default=20, help="fields 0..N-1 (default 20)")
    p.add_argument("--first-field", type=int, default=0)
    p.add_argument("--controllers", default=",".join(list(VARIANTS)[:4]), help=f"comma separated, of {sorted(VARIANTS)}")
    p.add_argument("--goal-distance", default=",".join(GOAL_DISTANCES),
                   help=f"comma separated, of {list(GOAL_DISTANCES)}: the running cost's distance to the goal (default both)")
    p.add_argument("--clearance", type=float, default=None,
                   help="the geodesic cost's clearance (m; default: the scene field's default, 0.5)")
    p.add_argument("--samples", type=int, default=240)
    p.add_argument("--horizon", type=int, default=36)
    p.add_argument("--max-steps", type=int, default=None, help="step limit (default: the protocol's 900)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--paper-fields", type=int, default=None,
                   help="fields of the paper-objective row (default: --fields; its stalled episodes are the slow ones)")
    p.add_argument("--stall-window", type=int, default=STALL_WINDOW, help="steps without progress that end an episode")
    p.add_argument("--results", default=None, help="the engine's JSON-lines file (default: a temporary one)")
    p.add_argument("--resume", action="store_true", help="reuse the episodes already in --results")
    p.add_argument("--no-write", action="store_true", help="print only, do not update BENCHMARKS.md")
    a = p.parse_args(argv)
    names = [n.strip() for n in a.controllers.split(",") if n.strip()]
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        raise SystemExit(f"--controllers: unknown {unknown}; choose from {sorted(VARIANTS)}")
    try:
        dists = parse_goal_distances(a.goal_distance)
    except ValueError as exc:
        raise SystemExit(str(exc)) from None
    if a.quick:
        a.fields, a.samples, a.horizon, a.max_steps = 2, 8, 4, 5
    torch.set_num_threads(a.threads)
    episodes = []
    for dist in dists:
        extra = goal_distance_params(dist if dist != "geodesic" or a.clearance is None else
                                     (dist, (("clearance", a.clearance),)))
        cases = [(Scene("protocol", seed=i, **extra), i) for i in range(a.first_field, a.first_field + a.fields)]
        for cfg in configs(names, a.samples, a.horizon):
            n = a.paper_fields if (a.paper_fields is not None and cfg.label == "mppi-cbf (paper)") else a.fields
            episodes += Grid([cfg], cases[:n], max_steps=a.max_steps).episodes()
    path = a.results or os.path.join(tempfile.mkdtemp(), "protocol.jsonl")
    rules = Rules(stop_on_stall=True, stall_window=a.stall_window)
    result = run_sweep(episodes, path, rules=rules, resume=a.resume, progress=not a.quick, command=" ".join(sys.argv))
    stats = summarize(result.records.values())
    text = table(stats)
    if "geodesic" in dists:
        text += "\n\n" + field_times(range(a.first_field, a.first_field + a.fields))
    lines = [text, "", f"Fields {a.first_field}..{a.first_field + a.fields - 1}, K = {a.samples}, T = {a.horizon}, "
             f"lambda = {LAMBDA}, noise std {NOISE_FACTOR} x range, step limit {a.max_steps or 900}, an episode stops as a "
             f"deadlock after {a.stall_window} steps with less than 0.25 m of progress; "
             f"{torch.get_num_threads()} thread(s), torch {torch.__version__}, {platform.machine()} "
             f"({os.cpu_count()} cores), Python {platform.python_version()}; load average (1/5/15 min) at the end "
             f"{' / '.join(f'{v:.1f}' for v in os.getloadavg())} on the shared machine (the times per step are of runs that "
             "shared the cores with other benchmarks: compare them within a run). The best published controller on this "
             "protocol reaches 87 of 100 fields without a collision.",
             "", f"Command: `python scripts/bench_protocol.py {' '.join(argv if argv is not None else sys.argv[1:])}`"]
    out = "\n".join(lines)
    print(out)
    if not a.no_write and not a.quick:
        if dists == ["geodesic"]:  # a section of its own, beside the one with the paper's cost
            write_section("BENCHMARKS.md", GEODESIC_START, GEODESIC_END,
                          "## Public cluttered-field protocol, geodesic cost\n\n" + out)
        else:
            write_section("BENCHMARKS.md", START, END, "## Public cluttered-field protocol\n\n" + out)
    return stats


if __name__ == "__main__":
    main()
