"""Milliseconds per command of this library's MPPI, MPPI-CBF, shield and filtered MPPI, side by side with
pytorch_mppi 0.9.1 on the identical problem, eager and compiled, with the peak memory of a step.

The problem: the unicycle (``dt = 0.05``), the paper's goal cost (:class:`~torch_mppi_cbf.costs.GoalCost`),
``J`` circles of ``cluttered_field(0, num_obstacles=J)`` (start ``(0, 0, 0)``, goal ``(8, 0)``), identity
noise, ``lambda = 1``, the same ``K``, ``T`` and dtype for every controller. pytorch_mppi gets the same
dynamics (``Unicycle.step``) and running cost ``GoalCost + 10^4 1[min_j h_j < 0]`` (MPPI's indicator
penalty); it adds its own perturbation cost ``lambda U^T Sigma^-1 eps`` (part of its algorithm). Each
controller runs its own closed loop from the start (the state changes every call), under
``torch.no_grad()``; the median of the timed calls after the warm-up is reported.

Peak memory: the largest total size of the tensors allocated during one control step and alive at once
(a dispatch mode that follows every storage; CPU has no allocator statistics), next to
:meth:`~torch_mppi_cbf.controllers.SamplingController.memory_estimate`.

Compiled (``compile=True``, ``torch.compile(fullgraph=True)`` of the horizon step): compile time (wall and
process CPU seconds of the first call), the compiled step time, and the number of calls after which the
compilation pays (compile time / time saved per call). pytorch_mppi's own ``.compile()`` is timed beside.

Writes BENCHMARKS.md between ``<!-- bench_controllers:start -->`` and ``<!-- bench_controllers:end -->``
(only that section) and a PNG of time against K (``docs/bench_controllers.png``).

``--models-only``: the robots of ``scripts/count_ops.py`` in the 20-circle field ``cluttered_field(3)``: the
unicycle (the paper's CBF condition) and, at rest, ``DoubleIntegrator2D`` and ``DynamicUnicycle`` with
``condition="hocbf"`` and the limits ``|u_i| <= 2`` (MPPI-CBF: as rows, ``limits="rows"``; FilteredMPPI, MPPI and
pytorch_mppi: the actuator's saturation, pytorch_mppi's ``u_min``/``u_max``), MPPI, FilteredMPPI, MPPI-CBF and
pytorch_mppi side by side at ``--model-samples`` (default 100 and 1000), T = 20, float32, each called on the
field's start state (the median of ``--repeats`` calls after ``--warmup``). Each under two thread settings, alternated call by call,
``1 thread`` (``torch.set_num_threads(1)``) and ``default`` (torch's intra-op threads at start-up; this
library's controllers keep their default ``num_threads=1`` around their hot path, pytorch_mppi runs with
them), and two load conditions, ``idle`` and ``loaded``: ``--load`` (default 2) busy Python processes, the
load generator of ``scripts/bench_threads.py`` (each spinning on float arithmetic, started before and stopped
after the condition's timings). Its own section of BENCHMARKS.md (``bench_controllers:models``).

Example:
    python scripts/bench_controllers.py                     # the full grid (about 25 min on 2 cores)
    python scripts/bench_controllers.py --quick --no-write  # smoke test
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import os
import platform
import statistics
import sys
import time
import weakref
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from torch_mppi_cbf import DoubleIntegrator2D, DynamicUnicycle, GoalCost, Unicycle
from torch_mppi_cbf.controllers import MPPI, MPPICBF, FilteredMPPI, ShieldedMPPI
from torch_mppi_cbf.costs import CollisionPenalty
from torch_mppi_cbf.experiments.fields import cluttered_field
from torch_mppi_cbf.experiments.tables import benchmark_section, markdown_table, publish, write_section

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_threads import Load  # noqa: E402  (the load generator, scripts/bench_threads.py)

DEFAULT_THREADS = torch.get_num_threads()  # torch's intra-op threads at start-up, before main sets --threads
MODEL_MARKERS = ("<!-- bench_controllers:models:start -->", "<!-- bench_controllers:models:end -->")

START, END = "<!-- bench_controllers:start -->", "<!-- bench_controllers:end -->"
HAVE_THEIRS = importlib.util.find_spec("pytorch_mppi") is not None
"""pytorch_mppi (the ``[bench]`` extra) installed: without it its column is ``nan`` (the rest still runs)."""
COMPILED_MARKERS = ("<!-- bench_controllers:compiled:start -->", "<!-- bench_controllers:compiled:end -->")
CONTROLLERS = {"mppi": MPPI, "mppi-cbf": MPPICBF, "shield": ShieldedMPPI, "filtered": FilteredMPPI}
DTYPES = {"float32": torch.float32, "float64": torch.float64}
MIB = 2.0**20


class PeakMemory(TorchDispatchMode):
    """Peak bytes of the storages created while active and alive at once (views counted once)."""

    def __init__(self) -> None:
        super().__init__()
        self.refs: dict[int, int] = {}
        self.size: dict[int, int] = {}
        self.live = self.peak = 0

    def _drop(self, ptr: int) -> None:
        self.refs[ptr] -= 1
        if not self.refs[ptr]:
            del self.refs[ptr]
            self.live -= self.size.pop(ptr)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor) and (ptr := t.untyped_storage().data_ptr()):
                if ptr not in self.refs:
                    self.refs[ptr], self.size[ptr] = 0, t.untyped_storage().nbytes()
                    self.live += self.size[ptr]
                    self.peak = max(self.peak, self.live)
                self.refs[ptr] += 1
                weakref.finalize(t, self._drop, ptr)
        return out


def problem(J: int, dtype: torch.dtype):
    sc = cluttered_field(0, num_obstacles=J)
    return sc.dynamics(), sc.cost().to(dtype), sc.barrier().to(dtype), sc.start_tensor().to(dtype)


def make(name: str, J: int, K: int, T: int, dtype, compile: bool = False):  # noqa: A002
    """``(step_fn, reset_state, ctrl)`` for one controller of the benchmark."""
    dyn, cost, barrier, x0 = problem(J, dtype)
    if name == "pytorch_mppi":
        from pytorch_mppi import MPPI as TheirMPPI

        penalty = CollisionPenalty(barrier, 1e4)
        ctrl = TheirMPPI(dyn.step, lambda x, u: cost(x, u, dyn) + penalty(x), 3, torch.eye(2, dtype=dtype),
                         num_samples=K, horizon=T, lambda_=1.0)  # fmt: skip
        if compile:
            ctrl.compile()
        return ctrl.command, dyn, x0, None
    # compiled MPPI-CBF: closed forms only in the graph (every unicycle instance is certified by them)
    extra = {"compile_capacity": 0} if compile and name == "mppi-cbf" else {}
    ctrl = CONTROLLERS[name](dyn, cost, barrier, num_samples=K, horizon=T, seed=0, compile=compile, **extra).to(dtype)
    return ctrl, dyn, x0, ctrl


CLOCK = {"wall": time.perf_counter, "process": time.process_time}
clock = time.perf_counter


@torch.no_grad()
def run(name, J, K, T, dtype, repeats, warmup, *, compile=False, memory=False):  # noqa: A002
    """Median ms per command (``--clock``), the first call's wall and CPU seconds, and the peak MiB of one step."""
    fn, dyn, x, ctrl = make(name, J, K, T, dtype, compile)
    w0, c0 = time.perf_counter(), time.process_time()
    x = dyn.step(x, fn(x))
    first = (time.perf_counter() - w0, time.process_time() - c0)
    times = []
    for i in range(max(0, warmup - 1) + repeats):
        t0 = clock()
        u = fn(x)
        times.append((clock() - t0) * 1e3)
        x = dyn.step(x, u)
    peak = None
    if memory:
        if ctrl is not None:
            ctrl.last = None  # what the previous call kept is not this step's
        with PeakMemory() as pm:
            fn(x)
        peak = pm.peak / MIB
    return statistics.median(times[max(0, warmup - 1) :]), first, peak




MODEL_CONTROLLERS = ("pytorch_mppi", "MPPI", "FilteredMPPI", "MPPI-CBF")


def model_case(case: str, K: int, T: int):
    """``{controller: (call, x)}`` of one ``--models-only`` case (module docstring), float32."""
    field = cluttered_field(3)
    bar, cost = field.barrier(), GoalCost(field.goal)
    if case == "unicycle":
        dyn, x, lim = Unicycle(), torch.tensor([*field.start[:2], field.start[2]]), None
    else:
        dyn = DoubleIntegrator2D() if case == "double integrator" else DynamicUnicycle()
        x, lim = torch.tensor([*field.start[:2], 0.0, 0.0]), 2.0  # at rest
    box = {} if lim is None else {"u_min": -lim, "u_max": lim}
    cbf = {} if lim is None else {"condition": "hocbf", **box}
    out = {}
    if HAVE_THEIRS:
        from pytorch_mppi import MPPI as TheirMPPI

        penalty = CollisionPenalty(bar, 1e4)
        theirs = {} if lim is None else {"u_min": torch.full((2,), -lim), "u_max": torch.full((2,), lim)}
        their = TheirMPPI(dyn.step, lambda x_, u_: cost(x_, u_, dyn) + penalty(x_), x.numel(), torch.eye(2),
                          num_samples=K, horizon=T, lambda_=1.0, **theirs)  # fmt: skip
        out["pytorch_mppi"] = their.command
    common = dict(num_samples=K, horizon=T, seed=0)
    out["MPPI"] = MPPI(dyn, cost, bar, **common, **box)
    out["FilteredMPPI"] = FilteredMPPI(dyn, cost, bar, **common, **cbf)
    out["MPPI-CBF"] = MPPICBF(dyn, cost, bar, **common, **cbf, **({} if lim is None else {"limits": "rows"}))
    return out, x


@torch.no_grad()
def time_settings(built: dict, settings, repeats: int, warmup: int) -> dict:
    """``{(label, controller): ms}``, the median of ``repeats`` calls of each controller of ``built[label] = (ctrls,
    x)`` under each thread setting ``(label, threads)``, the settings alternated round by round (their order
    reversed every other round), so that a drift of this shared machine's load between them does not enter the
    ratio of their times."""
    for label, threads in settings:
        torch.set_num_threads(threads)
        ctrls, x = built[label]
        for call in ctrls.values():
            for _ in range(warmup):
                call(x)
    times = {(label, name): [] for label, _ in settings for name in built[label][0]}
    for r in range(repeats):
        for label, threads in settings if r % 2 == 0 else settings[::-1]:
            torch.set_num_threads(threads)
            ctrls, x = built[label]
            for name, call in ctrls.items():
                t0 = clock()
                call(x)
                times[label, name].append((clock() - t0) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def models_section(a, argv) -> dict:
    """The ``--models-only`` table: ``{(case, K, threads, load, controller): ms}``, printed and written."""
    cases = ("unicycle", "double integrator", "dynamic unicycle")
    Ks = [16] if a.quick else [int(v) for v in a.model_samples.split(",")]
    T = 4 if a.quick else 20
    settings = (("1 thread", 1), ("default", DEFAULT_THREADS))
    results, t0, load0 = {}, time.perf_counter(), os.getloadavg()
    try:
        for cond, count in (("idle", 0), ("loaded", a.load)):
            with Load(count):
                for case in cases:
                    for K in Ks:
                        built = {label: model_case(case, K, T) for label, _ in settings}
                        for (label, name), ms in time_settings(built, settings, a.repeats, a.warmup).items():
                            results[case, K, label, cond, name] = ms
                        for label, _ in settings:
                            print(f"{cond} {case} K={K} {label}: " + ", ".join(
                                f"{n} {results[case, K, label, cond, n]:.1f} ms" for n in built[label][0]), flush=True)  # fmt: skip
    finally:
        torch.set_num_threads(a.threads)
    nan = float("nan")
    rows = []
    for (case, K, label, cond, name), ms in results.items():
        if name != "MPPI":
            continue
        get = {n: results.get((case, K, label, cond, n), nan) for n in MODEL_CONTROLLERS}
        ref1 = results.get((case, K, "1 thread", cond, "MPPI-CBF"), nan)
        rows.append([case, str(K), label, cond, *(f"{get[n]:.1f}" for n in MODEL_CONTROLLERS),
                     f"{get['MPPI-CBF'] / get['MPPI']:.1f}", f"{get['FilteredMPPI'] / get['MPPI']:.1f}",
                     f"{get['MPPI-CBF'] / get['pytorch_mppi']:.1f}", f"{get['MPPI-CBF'] / ref1:.2f}"])  # fmt: skip
    head = ["robot", "K", "threads", "load", *(f"{n} (ms)" for n in MODEL_CONTROLLERS), "MPPI-CBF / MPPI",
            "FilteredMPPI / MPPI", "MPPI-CBF / pytorch_mppi", "MPPI-CBF / its 1-thread time"]  # fmt: skip
    theirs = importlib.metadata.version("pytorch-mppi") if HAVE_THEIRS else "not installed (nan)"
    body = benchmark_section(
        "Robots side by side: threads and load", markdown_table(head, rows),
        f"`scripts/bench_controllers.py --models-only` (module docstring): the 20-circle field `cluttered_field(3)`, "
        f"T = {T}, float32, the field's start state; the median of {a.repeats} calls after {a.warmup} ({a.clock} "
        f"clock), the two thread settings alternated call by call; `default` = {DEFAULT_THREADS} threads (torch's at start-up; this library's controllers keep "
        f"`num_threads=1` around their hot path); `loaded`: {a.load} busy processes (`scripts/bench_threads.py`'s load "
        f"generator). {(time.perf_counter() - t0) / 60:.1f} min on {platform.machine()} ({os.cpu_count()} cores, shared; "
        f"load average {load0[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end), torch {torch.__version__}, "
        f"pytorch_mppi {theirs}, Python {platform.python_version()}.",
        "bench_controllers.py", argv)  # fmt: skip
    publish(body, *MODEL_MARKERS, write=not (a.quick or a.no_write), path=a.output)
    return results


def plot(rows, path: Path, T: int, J: int, dtype: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sel = sorted((r for r in rows if (r["T"], r["J"], r["dtype"]) == (T, J, dtype)), key=lambda r: r["K"])
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in ("pytorch_mppi", *CONTROLLERS):
        ax.loglog([r["K"] for r in sel], [r[name] for r in sel], marker="o", label=name)
    ax.set_xlabel("K (samples)")
    ax.set_ylabel("ms per command (median)")
    ax.set_title(f"unicycle, T={T}, J={J}, {dtype}, eager, 1 thread")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def compiled_table(compiled) -> list[str]:
    """Markdown lines of the compiled table: ``(dtype, T, J, K, name, wall, cpu, eager, compiled, pays)`` rows."""
    lines = ["| dtype | T | J | K | controller | compile (s wall / CPU) | eager (ms) | compiled (ms) | speed-up | pays after (calls) |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for dt, T, J, K, name, wall, cpu, eager, comp, pays in compiled:
        lines.append(f"| {dt} | {T} | {J} | {K} | {name} | {wall:.0f} / {cpu:.0f} | {eager:.2f} | {comp:.2f} | {eager / comp:.2f} | "
                     + ("never" if pays == float("inf") else f"{pays:.0f}") + " |")  # fmt: skip
    return lines


def report(a, argv, rows, compiled, Ts, Js, dts, load0, t_start) -> None:
    """Print the tables (and write them to BENCHMARKS.md and the PNG unless --quick / --no-write)."""
    minutes = (time.perf_counter() - t_start) / 60
    load1 = os.getloadavg()
    try:
        theirs = importlib.metadata.version("pytorch-mppi")
    except importlib.metadata.PackageNotFoundError:
        theirs = "not installed"
    lines = [
        f"Controller step time against pytorch_mppi {theirs}: unicycle, `cluttered_field(0, num_obstacles=J)`, GoalCost, "
        f"identity noise, lambda = 1, median of {a.repeats} calls ({a.repeats_large} at K >= 10^5) after {a.warmup} "
        f"warm-up, {a.clock} clock, closed loop from the start, `torch.no_grad()`, eager. Ratios are measured side by side in one run.",
        "",
        f"- machine: {platform.machine()} ({platform.system()}), {os.cpu_count()} cores, torch threads {torch.get_num_threads()}; "
        f"load average {load0[0]:.1f} at the start, {load1[0]:.1f} at the end (shared machine: absolute times are noisy)",
        f"- versions: python {platform.python_version()}, torch {torch.__version__}, pytorch_mppi {theirs}",
        f"- run time {minutes:.1f} min",
        "- n/a / nan: not run in this configuration (--skip-large)" if a.skip_large else "- every controller ran at every K",
        f"- command: `python scripts/bench_controllers.py {' '.join(sys.argv[1:] if argv is None else argv)}`",
        "",
        "| dtype | T | J | K | pytorch_mppi (ms) | MPPI (ms) | MPPI-CBF (ms) | shield (ms) | filtered (ms) | MPPI / pytorch_mppi "
        "| MPPI-CBF / pytorch_mppi | MPPI-CBF / MPPI | peak MiB MPPI / MPPI-CBF / filtered | estimate MiB MPPI-CBF |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        th, pk = r["pytorch_mppi"], r["peak"]
        lines.append(
            f"| {r['dtype']} | {r['T']} | {r['J']} | {r['K']} | {th:.2f} | {r['mppi']:.2f} | {r['mppi-cbf']:.2f} | {r['shield']:.2f} "
            f"| {r['filtered']:.2f} | {r['mppi'] / th:.2f} | {r['mppi-cbf'] / th:.2f} | {r['mppi-cbf'] / r['mppi']:.2f} "
            f"| {' / '.join(f'{pk[n]:.1f}' if n in pk else 'n/a' for n in ('mppi', 'mppi-cbf', 'filtered'))} | {r['estimate']:.1f} |"
        )
    if compiled:
        lines += [
            "",
            "Compiled (`compile=True`: the horizon step under `torch.compile(fullgraph=True)`; pytorch_mppi: its "
            "`.compile()` of dynamics and cost). Compile = the first call (wall / process CPU seconds); pays after = "
            "compile wall time / time saved per call.",
            "",
        ] + compiled_table(compiled)
    png = a.png or (None if a.quick or a.no_write else "docs/bench_controllers.png")
    if png:
        plot(rows, Path(png), Ts[0], Js[0], dts[0])
        lines += ["", f"![time against K, T={Ts[0]}, J={Js[0]}, {dts[0]}]({os.path.relpath(png, Path(a.output).parent)})"]
    body = "\n".join(lines)
    print(body)
    if not (a.quick or a.no_write):
        write_section(a.output, START, END, body)


def report_compiled(a, argv, compiled, load0, t_start) -> None:
    """``--compiled-only``: the compiled table alone, in its own section of BENCHMARKS.md."""
    minutes = (time.perf_counter() - t_start) / 60
    lines = [
        "Compiled controllers (`python scripts/bench_controllers.py --compiled-only ...`): `compile=True` runs the horizon "
        "step under `torch.compile(fullgraph=True)`; MPPI-CBF with `compile_capacity=0` (the solver's closed forms only "
        "in the graph). Compile = the first call (wall / process CPU seconds); pays after = compile wall time / time "
        f"saved per call; median of {a.repeats} calls after {a.warmup} warm-up, {a.clock} clock.",
        "",
        f"- machine: {platform.machine()} ({platform.system()}), {os.cpu_count()} cores, torch threads {torch.get_num_threads()}; "
        f"load average {load0[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end (shared machine)",
        f"- versions: python {platform.python_version()}, torch {torch.__version__}; "
        f"run time {minutes:.1f} min",
        f"- command: `python scripts/bench_controllers.py {' '.join(sys.argv[1:] if argv is None else argv)}`",
        "",
    ] + compiled_table(compiled)
    body = "\n".join(lines)
    print(body)
    if not (a.quick or a.no_write):
        write_section(a.output, *COMPILED_MARKERS, body)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", default="100,1000,10000,100000")
    p.add_argument("--horizons", default="20,40")
    p.add_argument("--obstacles", default="3,20", help="J values")
    p.add_argument("--dtypes", default="float32,float64")
    p.add_argument("--repeats", type=int, default=10, help="timed calls (median reported)")
    p.add_argument("--repeats-large", type=int, default=3, help="timed calls at K >= 10^5")
    p.add_argument("--warmup", type=int, default=3, help="untimed calls (>= 3: the CBF controllers check for void rows on their first 3 calls)")
    p.add_argument("--compiled", default="1000:20:3:float32,10000:20:3:float32",
                   help="K:T:J:dtype configurations also run with compile=True ('' for none)")  # fmt: skip
    p.add_argument("--skip-large", default="", help="controllers not run at K >= 10^5 (n/a in the table), e.g. mppi-cbf,filtered")
    p.add_argument("--compiled-controllers", default="pytorch_mppi,mppi,mppi-cbf,shield,filtered")
    p.add_argument("--clock", default="wall", choices=tuple(CLOCK),
                   help="per-call time: wall (perf_counter) or process CPU time (steadier on a loaded machine)")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1: the machine is shared)")
    p.add_argument("--output", default="BENCHMARKS.md")
    p.add_argument("--png", default=None, help="PNG of time against K (default docs/bench_controllers.png; --quick: none)")
    p.add_argument("--no-write", action="store_true", help="print only")
    p.add_argument("--quick", action="store_true", help="K=16, T=4, J=3, float32, 2 calls; prints only")
    p.add_argument("--compiled-only", action="store_true",
                   help="only the --compiled configurations, to their own section of --output")
    p.add_argument("--models-only", action="store_true",
                   help="only the robots side by side (threads and load), to their own section of --output")
    p.add_argument("--model-samples", default="100,1000", help="--models-only: K values")
    p.add_argument("--load", type=int, default=2, help="--models-only: busy processes of the loaded condition")
    a = p.parse_args(argv)
    if a.load < 0:
        raise SystemExit(f"--load: expected an int >= 0, got {a.load}")
    for flag, value in (("repeats", a.repeats), ("repeats-large", a.repeats_large)):
        if value < 1:
            raise SystemExit(f"--{flag}: expected a positive int, got {value}")
    torch.set_num_threads(a.threads)
    global clock
    clock = CLOCK[a.clock]
    if a.models_only:
        if a.quick:
            a.repeats, a.warmup, a.load = 1, 1, 1
        return models_section(a, argv)
    if a.quick:
        a.samples, a.horizons, a.obstacles, a.dtypes, a.repeats, a.warmup, a.compiled = "16", "4", "3", "float32", 2, 1, ""
    Ks, Ts, Js = ([int(v) for v in s.split(",")] for s in (a.samples, a.horizons, a.obstacles))
    dts = a.dtypes.split(",")
    load0, t_start = os.getloadavg(), time.perf_counter()
    rows = []
    for dt in [] if a.compiled_only else dts:
        for T in Ts:
            for J in Js:
                for K in Ks:
                    reps = a.repeats_large if K >= 100_000 else a.repeats
                    r = {"dtype": dt, "T": T, "J": J, "K": K, "peak": {}}
                    for name in ("pytorch_mppi", *CONTROLLERS):
                        if (K >= 100_000 and name in a.skip_large.split(",")) or (name == "pytorch_mppi" and not HAVE_THEIRS):
                            r[name] = float("nan")
                            continue
                        r[name], _, peak = run(name, J, K, T, DTYPES[dt], reps, a.warmup, memory=name != "pytorch_mppi")
                        if peak is not None:
                            r["peak"][name] = peak
                    r["estimate"] = make("mppi-cbf", J, K, T, DTYPES[dt])[3].memory_estimate(1, DTYPES[dt]) / MIB
                    rows.append(r)
                    th = r["pytorch_mppi"]
                    print(f"{dt} T={T} J={J} K={K}: " + ", ".join(f"{n} {r[n]:.2f} ms" for n in ("pytorch_mppi", *CONTROLLERS))
                          + f"; MPPI / pytorch_mppi = {r['mppi'] / th:.2f}, MPPI-CBF / pytorch_mppi = {r['mppi-cbf'] / th:.2f}",
                          flush=True)  # fmt: skip
    if not a.compiled_only:
        report(a, argv, rows, [], Ts, Js, dts, load0, t_start)  # the eager tables first: a long compile cannot lose them
    compiled = []
    for spec in filter(None, a.compiled.split(",")):
        K, T, J, dt = spec.split(":")
        K, T, J = int(K), int(T), int(J)
        reps = a.repeats_large if K >= 100_000 else a.repeats
        for name in a.compiled_controllers.split(","):
            if name == "pytorch_mppi" and not HAVE_THEIRS:
                continue
            eager, _, _ = run(name, J, K, T, DTYPES[dt], reps, a.warmup)
            comp, (wall, cpu), _ = run(name, J, K, T, DTYPES[dt], reps, a.warmup, compile=True)
            pays = wall * 1e3 / (eager - comp) if eager > comp else float("inf")
            compiled.append((dt, T, J, K, name, wall, cpu, eager, comp, pays))
            print(f"compiled {name} {dt} T={T} J={J} K={K}: compile {wall:.0f} s wall ({cpu:.0f} s CPU), "
                  f"eager {eager:.2f} ms, compiled {comp:.2f} ms", flush=True)  # fmt: skip
            if a.compiled_only:
                report_compiled(a, argv, compiled, load0, t_start)
            else:
                report(a, argv, rows, compiled, Ts, Js, dts, load0, t_start)  # after each: a stuck compile loses nothing


if __name__ == "__main__":
    main()
