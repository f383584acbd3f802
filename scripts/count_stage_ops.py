#!/usr/bin/env python
"""Eager tensor operations per control call of MPPI-CBF in highway-env traffic, by native solver stage.

The driving example (:mod:`torch_mppi_cbf.app.highway`, its documented settings: the ego as a kinematic
bicycle, the other cars as live stopping-distance barriers, K = 100, T = 15) sends many programs past the
native solver's closed forms: the Newton and enumeration stages and the interior point run on batches of a few
to a few tens of programs, where each stage's number of tensor operations, not their size, sets its time
(BENCHMARKS.md, "Tensor operations per horizon step"). This script counts the operations that reach a kernel
(a ``TorchDispatchMode``, the control calls under ``torch.no_grad()`` as the example runs them) per control call,
attributed to the solver stage that issued them (``other``: everything outside the stages: rows, rollout,
costs, update law, the solver's driver), with each stage's calls and the programs it serves. Operation
counts do not depend on the machine's load, which moves the times of this shared machine by 2x; the time per
call (wall clock, one thread, with the counter off) is printed beside them for orientation.

Needs the ``[sim]`` extra (gymnasium, highway-env). Usage: ``python scripts/count_stage_ops.py [--seeds 0:3]
[--steps 40] [--no-write] [--quick]`` (``--quick``: one seed, 2 steps, K = 16, T = 4, for the tests; never
writes).
"""

from __future__ import annotations

import argparse
import collections
import statistics
import time

import torch

from torch_mppi_cbf.app import highway
from torch_mppi_cbf.controllers.mppi_cbf import MPPICBF
from torch_mppi_cbf.experiments.op_count import OperationCounter
from torch_mppi_cbf.experiments.tables import benchmark_section, machine_line, markdown_table, publish
from torch_mppi_cbf.solver.native import NativeSafeDistribution

START, END = "<!-- count_stage_ops:start -->", "<!-- count_stage_ops:end -->"


class _Probe:
    """Wraps each stage's ``solve`` and MPPI-CBF's ``forward`` (undone by :meth:`close`): per control call the
    operations by stage (while :attr:`counting`) or the wall time, and per stage its calls and programs served."""

    def __init__(self) -> None:
        self.counting = True
        self.counter: OperationCounter | None = None
        self.calls = 0
        self.ops = collections.Counter()
        self.stage_calls, self.served = collections.Counter(), collections.Counter()
        self.times: list[float] = []
        self.saved = []
        for stage in NativeSafeDistribution.STAGES:
            cls = type(stage)
            if any(c is cls for c, _, _ in self.saved):
                continue
            self._wrap_stage(cls)
        fwd = MPPICBF.forward
        self.saved.append((MPPICBF, "forward", fwd))
        probe = self

        def forward(ctrl, *a, **k):
            if not probe.counting:
                start = time.perf_counter()
                out = fwd(ctrl, *a, **k)
                probe.times.append(time.perf_counter() - start)
                return out
            probe.calls += 1
            probe.counter = OperationCounter("other")
            with probe.counter:
                out = fwd(ctrl, *a, **k)
            probe.ops.update(probe.counter.counts)
            probe.counter = None
            return out

        MPPICBF.forward = forward

    def _wrap_stage(self, cls) -> None:
        solve = cls.solve
        self.saved.append((cls, "solve", solve))
        probe = self

        def wrapped(stage, solver, data, prior, *, fixed):
            if probe.counter is None:
                return solve(stage, solver, data, prior, fixed=fixed)
            with probe.counter.label(stage.name):
                out = solve(stage, solver, data, prior, fixed=fixed)
            probe.stage_calls[stage.name] += 1
            probe.served[stage.name] += 0 if out is None else int(out.served.sum())
            return out

        cls.solve = wrapped

    def close(self) -> None:
        for owner, name, fn in reversed(self.saved):
            setattr(owner, name, fn)


def measure(seeds: range, steps: int, settings: highway.HighwaySettings) -> tuple[_Probe, list]:
    """Each seed's episode twice: once counting, once timing (the same trajectory: seeded controller and traffic)."""
    probe = _Probe()
    records = []
    try:
        for seed in seeds:
            probe.counting = True
            records.append(highway.run_episode("mppi-cbf", seed, settings, steps=steps))
            probe.counting = False
            highway.run_episode("mppi-cbf", seed, settings, steps=steps)
    finally:
        probe.close()
    return probe, records


def section(probe: _Probe, records: list, seeds: range, steps: int, settings: highway.HighwaySettings, minutes: float,
            argv) -> str:  # fmt: skip
    n = max(probe.calls, 1)
    names = [s.name for s in NativeSafeDistribution.STAGES]
    rows = [["all", f"{sum(probe.ops.values()) / n:.0f}", "-", "-"]]
    for name in names + ["other"]:
        if name not in probe.ops:
            continue
        calls = probe.stage_calls.get(name)
        rows.append([name, f"{probe.ops[name] / n:.0f}", "-" if calls is None else f"{calls / n:.2f}",
                     "-" if calls is None else f"{probe.served[name] / n:.1f}"])  # fmt: skip
    table = markdown_table(["stage", "operations per control call", "calls per control call", "programs served per call"], rows)
    t = sorted(probe.times)
    crashed = sum(r.crashed for r in records)
    caption = (f"MPPI-CBF in `highway-v0` traffic (`torch_mppi_cbf.app.highway`'s settings: K = {settings.samples}, "
               f"T = {settings.horizon}, {settings.cars} observed cars), seeds {seeds.start}..{seeds.stop - 1}, {steps} "
               f"control steps each ({n} calls; crashed {crashed}); operations that reach a kernel per control call, by "
               f"the native solver stage that issued them (`other`: the rest of the call). Time per call with the "
               f"counter off, one thread, wall clock: median {1e3 * statistics.median(t):.0f} ms, 90th percentile "
               f"{1e3 * t[int(0.9 * (len(t) - 1))]:.0f} ms, max {1e3 * t[-1]:.0f} ms (this shared machine's load moves "
               f"them by up to 2x, not the counts). " + machine_line(minutes))  # fmt: skip
    return benchmark_section("Native solver stages in highway traffic: operations per control call", table, caption,
                             "count_stage_ops.py", argv)  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0:3", help="START:STOP, traffic (and controller) seeds")
    p.add_argument("--steps", type=int, default=40, help="control steps per episode")
    p.add_argument("--no-write", action="store_true", help="print the section only")
    p.add_argument("--quick", action="store_true", help="one seed, 2 steps, K = 16, T = 4 (never writes)")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    settings = highway.HighwaySettings()
    try:
        lo, hi = (int(v) for v in a.seeds.split(":"))
    except ValueError:
        p.error(f"--seeds: expected START:STOP, got {a.seeds!r}")
    seeds, steps = range(lo, hi), a.steps
    if a.quick:
        seeds, steps = range(0, 1), 2
        settings.samples, settings.horizon = 16, 4
    if len(seeds) == 0 or steps < 1:
        p.error("--seeds and --steps: at least one seed and one step")
    start = time.time()
    probe, records = measure(seeds, steps, settings)
    text = section(probe, records, seeds, steps, settings, (time.time() - start) / 60, argv)
    publish(text, START, END, write=not (a.no_write or a.quick))
    return probe, records


if __name__ == "__main__":
    main()
