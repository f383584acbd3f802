"""Benchmark: native vs cvxpylayers safe-distribution solver, ms per batch (the solver tables of BENCHMARKS.md).

Suites (``--suite``):

* ``mix``: the problems the MPPI-CBF controller solves in cluttered fields
  (``tools/instance_suite.py: controller_mix``, cached in ``tools/data/``: J = 3 and J = 20, B = 1000,
  stratified so that at least 30% have two or more active rows and at least 5% are infeasible; the
  shares measured are printed).
* ``unicycle`` (default): unicycle rows near circular obstacles (``tools/instance_suite.py: unicycle_instances``,
  the robot 0.05-1.5 m outside the nearest obstacle), J in ``--Js``, B in ``--sizes``.
* ``limits``: action limits on both channels of ``m = 2`` (``tools/instance_suite.py: axis_instances``: rows
  on the coordinate axes, two of them violated on different axes, 20% of the instances with a contradicting
  pair, and one row off the axes that holds at the nominal), J in ``--Js`` (default 4 and 8, the last row off
  the axes).
* ``cbf-limits``: a robot with action limits near obstacles (``tools/instance_suite.py: limit_instances``: CBF
  rows off the axes, some violated, and the four limit rows, a quarter of the nominals on a limit), J in
  ``--Js`` (default 5 and 6: one and two CBF rows).
* ``general``: random general programs (``tools/instance_suite.py: random_instances``: random rows, ``mu0 != 0``,
  ``P0`` a random factor, zero to three rows violated at the nominal, 10% of the instances with a contradicting
  pair: infeasible), m in {2, 3, 4}, J in {1, 2, 3, 5, 8}, float64, B = 40 and 1000 (``--quick``: m in {2, 3},
  J in {2, 5}, B = 40), with the largest difference of mean, scale and slack to cvxpylayers on the instances
  both report solved.
* ``models``: the programs MPPI-CBF solves for ``DoubleIntegrator2D`` and ``DynamicUnicycle`` with
  ``condition="hocbf"`` and the limits ``|u_k| <= 2`` as rows in 20-circle cluttered fields
  (``tools/instance_suite.py: model_pool``; ``--Js N``: N circles), B = 40 and 1000 random programs of each pool
  (``--quick``: a small pool, B = 40).
* ``moving-mean``: the same with row 0 violated at the mean itself (``limit_instances(..., mean_moves=1)``: a
  relative-degree-two robot whose CBF row the nominal breaks, the mean has to move; where the limits leave too
  little room, slack), J in ``--Js`` (default 5 and 6).

Both backends are timed on the forward solve of the same batch (inputs not requiring grad), native as
the median of several runs after a warm-up, cvxpylayers once (it converts to float64 whatever the input
dtype, so the mix times it once per (J, form), on the float64 batch, and both dtypes are compared with
that time). For B above ``--max-cvx-batch`` the cvxpylayers time is measured on the first
``--max-cvx-batch`` instances and scaled linearly in B (it solves the instances one by one); such cells
are marked ``*``. The stage columns are the shares of instances each stage of the native solver
certifies (``NativeSafeDistribution.stage_of``).

``--compile`` measures instead ``torch.compile(fullgraph=True)`` of the native solver with
``fallback="bounded"`` on the mix: graph breaks (``torch._dynamo.explain``), compile time, and compiled
vs eager time.

Usage::

    python scripts/bench_solver.py [--suite mix|unicycle|limits|cbf-limits|moving-mean|general|models] [--form gaussian|paper] [--quick] [--max-cvx-batch 1000]
                                   [--threads N] [--clock wall|process] [--sizes ...] [--Js ...] [--compile] [--no-write]
"""

from __future__ import annotations

import argparse
import collections
import os
import pathlib
import platform
import re
import statistics
import sys
import time
import warnings

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from instance_suite import (  # noqa: E402
    active_rows, axis_instances, classify, controller_mix, limit_instances, model_pool, random_instances, unicycle_instances,
)

from torch_mppi_cbf.solver.cvxpylayers_backend import CvxpyLayersSafeDistribution  # noqa: E402
from torch_mppi_cbf.solver.native import NativeSafeDistribution  # noqa: E402

RHO = 1e4


def markers(form: str, suite: str = "unicycle") -> tuple[str, str]:
    """BENCHMARKS.md section markers: one section per suite and form (the unicycle gaussian one keeps the
    plain name)."""
    if suite == "unicycle":
        tag = "bench_solver" if form == "gaussian" else f"bench_solver:{form}"
    else:
        tag = f"bench_solver:{suite}:{form}"
    return f"<!-- {tag}:start -->", f"<!-- {tag}:end -->"


# wall-clock (time.perf_counter) or the CPU time of the process (time.process_time: on a shared machine
# it does not count the time the process waits for a core; with one torch thread and SCS's one thread it
# is the work done); set by --clock
CLOCK = time.perf_counter
WARMUP = 3
"""Native solver: untimed calls before the timed ones."""


def _time(fn, repeats: int) -> float:
    for _ in range(WARMUP):  # the first calls after a pause are ~10% slower (caches, allocator)
        fn()
    runs = []
    for _ in range(repeats):
        t0 = CLOCK()
        fn()
        runs.append(CLOCK() - t0)
    return statistics.median(runs)


def _cvx_time(cvx, args, nb: int) -> float:
    """Seconds for the first ``nb`` instances through the cvxpylayers backend (one run)."""
    sub = [t[:nb] for t in args]
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = CLOCK()
        cvx(*sub)
        return CLOCK() - t0


def _cvx_default_time(form: str, rho: float) -> float:
    """Seconds for one B=1000, J=3 float64 batch through the cvxpylayers backend at diffcp's default SCS settings."""
    import torch_mppi_cbf.solver.cvxpylayers_backend as cvx_mod

    batch = unicycle_instances(1000, 3, seed=103, dtype=torch.float64)
    layer = CvxpyLayersSafeDistribution(2, 3, form=form, norm="fro", slack_penalty=rho)
    saved = cvx_mod.SOLVER_ARGS
    cvx_mod.SOLVER_ARGS = {"solve_method": "SCS"}
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = CLOCK()
            layer(*batch.args)
            return CLOCK() - t0
    finally:
        cvx_mod.SOLVER_ARGS = saved


def _cvx_solver_args() -> str:
    from torch_mppi_cbf.solver.cvxpylayers_backend import SOLVER_ARGS

    return ", ".join(f"{k}={v}" for k, v in SOLVER_ARGS.items())


def _stage_shares(native: NativeSafeDistribution, args) -> list[float]:
    stage = native.stage_of(*args)
    return [float((stage == i).double().mean()) for i in range(len(native.STAGES))]


def _provenance(argv, threads_note: str = "") -> list[str]:
    import cvxpy
    import cvxpylayers
    import diffcp

    load = " / ".join(f"{v:.2f}" for v in os.getloadavg())
    clock = "wall-clock" if CLOCK is time.perf_counter else "CPU time of the process (time.process_time)"
    return [
        f"Times: {clock}.",
        "",
        f"Machine: {platform.platform()}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs "
        f"(torch threads {torch.get_num_threads()}{threads_note}), load average (1/5/15 min) at the end {load} (shared machine). "
        f"Versions: python {platform.python_version()}, torch {torch.__version__}, "
        f"cvxpy {cvxpy.__version__}, cvxpylayers {cvxpylayers.__version__}, diffcp {diffcp.__version__}.",
        "",
        "Command: `" + " ".join(["python scripts/bench_solver.py", *(argv if argv is not None else sys.argv[1:])]) + "`",
    ]


def _write(table: str, form: str, suite: str) -> None:
    path = ROOT / "BENCHMARKS.md"
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    START, END = markers(form, suite)
    section = f"{START}\n{table}\n{END}"
    if START in text and END in text:
        text = re.sub(re.escape(START) + r".*?" + re.escape(END), lambda _: section, text, flags=re.S)
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    path.write_text(text)
    print(f"\nwrote {path}")


def _row_line(r) -> str:
    dt, J, B, tn, tc, scaled, shares = r
    st = " | ".join(f"{100 * s:.1f}%" for s in shares)
    return f"| {dt} | {J} | {B} | {tn:.3f} | {tc:.1f}{' *' if scaled else ''} | {tc / tn:.0f}x | {st} |"


STAGE_HEAD = "| " + " | ".join(stage.name for stage in NativeSafeDistribution.STAGES) + " |"
STAGE_RULE = "|---" * len(NativeSafeDistribution.STAGES) + "|"


def _limit_instances(B: int, J: int, *, seed: int, dtype: torch.dtype):
    return axis_instances(B, J - 1, extra=1, seed=seed, dtype=dtype)


def _cbf_limit_instances(B: int, J: int, *, seed: int, dtype: torch.dtype):
    return limit_instances(B, J - 4, seed=seed, dtype=dtype)


class _WithoutCollapse(NativeSafeDistribution):
    """The native solver with its collapsed-row stage switched off (for the moving-mean comparison)."""

    STAGES = tuple(stage for stage in NativeSafeDistribution.STAGES if stage.name != "collapsed row")


def _moving_mean_instances(B: int, J: int, *, seed: int, dtype: torch.dtype):
    return limit_instances(B, J - 4, seed=seed, dtype=dtype, mean_moves=1.0)


SUITE_TEXT = {
    "unicycle": "Instances: unicycle rows near circular obstacles as the MPPI-CBF controller builds them "
                "(`tools/instance_suite.py: unicycle_instances`, m = 2). ",
    "limits": "Instances: action limits on both channels, rows on the coordinate axes, two violated on different axes, "
              "20% with a contradicting pair, the last row off the axes (`tools/instance_suite.py: axis_instances`, m = 2). ",
    "cbf-limits": "Instances: a robot with action limits |u_k| <= 2 near obstacles, J - 4 CBF rows off the axes (row 0 "
                  "violated at the nominal scale with a positive margin at the mean, row 1 with probability 0.6) and the "
                  "four limit rows, a quarter of the nominals on a limit (`tools/instance_suite.py: limit_instances`, m = 2). ",
    "moving-mean": "Instances: as cbf-limits, but row 0 violated at the mean itself (the mean has to move; slack where the "
                   "limits leave too little room: `tools/instance_suite.py: limit_instances(..., mean_moves=1)`, m = 2). ",
}


def run_unicycle(args, argv, suite: str = "unicycle") -> str:
    sizes = (100, 1000) if args.quick else (100, 1000, 10000)
    if args.sizes is not None:
        sizes = tuple(int(v) for v in args.sizes.split(","))
    default_Js = {"unicycle": "1,3,8", "limits": "4,8", "cbf-limits": "5,6", "moving-mean": "5,6"}[suite]
    Js = tuple(int(v) for v in (default_Js if args.Js == "1,3,8" else args.Js).split(","))
    make = {"unicycle": unicycle_instances, "limits": _limit_instances, "cbf-limits": _cbf_limit_instances,
            "moving-mean": _moving_mean_instances}[suite]
    repeats = 3 if args.quick else 21
    rows, without = [], []
    for dtype in (torch.float32, torch.float64):
        for J in Js:
            native = NativeSafeDistribution(2, J, form=args.form, slack_penalty=RHO)
            cvx = CvxpyLayersSafeDistribution(2, J, form=args.form, norm="fro", slack_penalty=RHO)
            for B in sizes:
                batch = make(B, J, seed=100 + J, dtype=dtype)
                with torch.no_grad():
                    t_nat = _time(lambda: native(*batch.args), repeats)
                    nb = min(B, args.max_cvx_batch)
                    t_cvx = _cvx_time(cvx, batch.args, nb) * B / nb
                    shares = _stage_shares(native, batch.args)
                rows.append((str(dtype).replace("torch.", ""), J, B, t_nat * 1e3, t_cvx * 1e3, nb < B, shares))
                print(_row_line(rows[-1]), flush=True)
                if suite == "moving-mean":  # the same solver without its collapsed-row stage, side by side
                    off = _WithoutCollapse(2, J, form=args.form, slack_penalty=RHO)
                    with torch.no_grad():
                        without.append((rows[-1][0], J, B, _time(lambda: off(*batch.args), max(3, repeats // 3)) * 1e3))
    lines = [
        f"Safe-distribution solver, form={args.form!r}, norm='fro', rho={RHO:g}: forward solve of one batch, ms "
        f"(native: median of {repeats} after {WARMUP} warm-up calls; cvxpylayers: one run of this library's cvxpylayers backend, "
        f"diffcp with solver arguments {_cvx_solver_args()}, i.e. solved to high accuracy; looser SCS settings are "
        "faster and less exact).",
        SUITE_TEXT[suite]
        + "The stage columns are the shares of instances "
        "each stage of the native solver certifies.",
        "",
        "| dtype | J | B | native (ms) | cvxpylayers (ms) | ratio " + STAGE_HEAD,
        "|---|---|---|---|---|---" + STAGE_RULE,
    ]
    lines += [_row_line(r) for r in rows]
    if without:
        lines += ["", "Without the collapsed-row stage (its programs then go to the interior point), same batches, same run: "
                  + "; ".join(f"{dt}, J = {J}, B = {B}: {t:.1f} ms ({t / r[3]:.1f}x the time with it)"
                              for (dt, J, B, t), r in zip(without, rows)) + "."]
    ref = next((r for r in rows if r[0] == "float64" and r[1] == 3 and r[2] == 1000), None)
    if ref is not None:
        t_default = _cvx_default_time(args.form, RHO)
        lines += [
            "",
            f"Against cvxpylayers at diffcp's default SCS settings (`solve_method='SCS'`, SCS's default eps), float64, "
            f"J = 3, B = 1000: {t_default * 1e3:.1f} ms, i.e. {t_default * 1e3 / ref[3]:.0f}x the native time of the "
            "table (measured in the same run).",
        ]
    if any(r[5] for r in rows):
        lines += ["", f"`*` cvxpylayers measured on the first {args.max_cvx_batch} instances and scaled linearly to B."]
    return "\n".join(lines + [""] + _provenance(argv))


def _composition(batch, form) -> str:
    """Kinds of the mix from the interior point's solution (an algorithm independent of the closed forms)."""
    _, J, m = batch.A.shape
    with torch.no_grad():
        mean, scale, slack, _ = NativeSafeDistribution(m, J, form=form).run_stage("interior point", *batch.args)[:4]
    kinds, _ = classify(batch, mean, scale, slack, form)
    two = float((active_rows(batch, mean, scale, slack, form) >= 2).double().mean())
    n = collections.Counter(kinds)
    B = len(batch)
    return (f"J = {J}: {100 * two:.1f}% with two or more active rows, {100 * n['infeasible'] / B:.1f}% infeasible "
            f"(inactive {100 * n['inactive'] / B:.1f}%, one row {100 * n['single'] / B:.1f}%, "
            f"two or more without slack {100 * n['multi'] / B:.1f}%)")  # fmt: skip


def run_mix(args, argv) -> str:
    Js = (3, 20) if args.Js == "1,3,8" else tuple(int(v) for v in args.Js.split(","))
    B = 1000 if args.sizes is None else int(args.sizes.split(",")[0])
    repeats = 3 if args.quick else 21
    rows, comp = [], []
    for J in Js:
        base = controller_mix(J, args.form, B=B)
        comp.append(_composition(base, args.form))
        cvx = CvxpyLayersSafeDistribution(2, J, form=args.form, norm="fro", slack_penalty=RHO)
        nb = min(B, args.max_cvx_batch)
        t_cvx = _cvx_time(cvx, base.args, nb) * B / nb
        for dtype in (torch.float32, torch.float64):
            batch = base.to(dtype)
            native = NativeSafeDistribution(2, J, form=args.form, slack_penalty=RHO)
            with torch.no_grad():
                t_nat = _time(lambda: native(*batch.args), repeats)
                shares = _stage_shares(native, batch.args)
            rows.append((str(dtype).replace("torch.", ""), J, B, t_nat * 1e3, t_cvx * 1e3, nb < B, shares))
            print(_row_line(rows[-1]), flush=True)
    lines = [
        f"Safe-distribution solver on the controller mix, form={args.form!r}, norm='fro', rho={RHO:g}: forward solve "
        f"of one batch, ms (native: median of {repeats} after {WARMUP} warm-up calls, `fallback='compact'`; cvxpylayers: one run "
        f"of this library's cvxpylayers backend on the float64 batch, diffcp with solver arguments {_cvx_solver_args()}; "
        "both dtypes are compared with that one time).",
        "Instances: the problems the MPPI-CBF controller solves in cluttered fields, stratified "
        "(`tools/instance_suite.py: controller_mix`, cached in `tools/data/`). Composition, from the interior "
        "point's solution: " + "; ".join(comp) + ". The stage columns are the shares of instances each stage of "
        "the native solver certifies.",
        "",
        "| dtype | J | B | native (ms) | cvxpylayers (ms) | ratio " + STAGE_HEAD,
        "|---|---|---|---|---|---" + STAGE_RULE,
    ]
    lines += [_row_line(r) for r in rows]
    if any(r[5] for r in rows):
        lines += ["", f"`*` cvxpylayers measured on the first {args.max_cvx_batch} instances and scaled linearly to B."]
    return "\n".join(lines + [""] + _provenance(argv))


def _against_cvx(native, cvx, batch, repeats: int, max_cvx: int) -> tuple:
    """``(native ms, cvxpylayers ms, scaled, max diff, solved by both, of, slack share, stage shares)`` of one batch:
    the native solve (median of ``repeats``) and cvxpylayers (one run, on at most ``max_cvx`` instances, scaled
    linearly), the largest difference of mean, scale and slack on the instances both report solved."""
    B = len(batch)
    with torch.no_grad():
        t_nat = _time(lambda: native(*batch.args), repeats)
        nat = native(*batch.args)
        nb = min(B, max_cvx)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = CLOCK()
            ref = cvx(*(t[:nb] for t in batch.args))
            t_cvx = (CLOCK() - t0) * B / nb
        both = ref[3] & nat[3][:nb]
        diff = max(float((x[:nb] - y)[both].abs().max()) if bool(both.any()) else 0.0 for x, y in zip(nat[:3], ref[:3]))
        slack = float((nat[2].amax(-1) > 1e-6).double().mean())
        shares = _stage_shares(native, batch.args)
    return t_nat * 1e3, t_cvx * 1e3, nb < B, diff, int(both.sum()), nb, slack, shares


def _against_table(rows, label: str) -> list[str]:
    """The table of :func:`_against_cvx` rows, each led by its ``label`` cells."""
    lines = ["| " + label + " | B | native (ms) | cvxpylayers (ms) | ratio | max diff | solved | slack " + STAGE_HEAD,
             "|---" * (label.count("|") + 1) + "|---|---|---|---|---|---|---" + STAGE_RULE]  # fmt: skip
    for lead, B, (tn, tc, scaled, diff, nboth, nb, inf, shares) in rows:
        st = " | ".join(f"{100 * v:.1f}%" for v in shares)
        lines.append(f"| {lead} | {B} | {tn:.2f} | {tc:.1f}{' *' if scaled else ''} | {tc / tn:.0f}x | {diff:.1e} | "
                     f"{nboth}/{nb} | {100 * inf:.0f}% | {st} |")  # fmt: skip
    return lines


def run_general(args, argv) -> str:
    """The ``general`` suite (module docstring): native against cvxpylayers on random general programs."""
    ms, Js, sizes = ((2, 3), (2, 5), (40,)) if args.quick else ((2, 3, 4), (1, 2, 3, 5, 8), (40, 1000))
    if args.sizes is not None:
        sizes = tuple(int(v) for v in args.sizes.split(","))
    repeats = 3 if args.quick else 11
    rows = []
    for m in ms:
        for J in Js:
            native = NativeSafeDistribution(m, J, form=args.form, slack_penalty=RHO)
            cvx = CvxpyLayersSafeDistribution(m, J, form=args.form, norm="fro", slack_penalty=RHO)
            for B in sizes:
                batch = random_instances(B, J, m, seed=1000 * m + J, violated=(0, min(J, 3)), contradict=0.1 if J >= 2 else 0.0,
                                         form=args.form)  # fmt: skip
                r = _against_cvx(native, cvx, batch, repeats, args.max_cvx_batch)
                rows.append((f"{m} | {J}", B, r))
                print(f"m={m} J={J} B={B}: native {r[0]:.2f} ms, cvxpylayers {r[1]:.1f} ms, {r[1] / r[0]:.0f}x, max diff {r[3]:.1e}", flush=True)
    lines = [
        f"Safe-distribution solver on random general programs, form={args.form!r}, norm='fro', rho={RHO:g}, float64: forward "
        f"solve of one batch, ms (native: median of {repeats} after {WARMUP} warm-up calls, `fallback='compact'`; cvxpylayers: "
        f"one run of this library's cvxpylayers backend, diffcp with solver arguments {_cvx_solver_args()}).",
        "Instances: `tools/instance_suite.py: random_instances` (random rows, `mu0 != 0`, `P0` a random factor, zero to three "
        "rows violated at the nominal, 10% with a contradicting pair for J >= 2). `max diff`: the largest difference of mean, "
        "scale and slack to cvxpylayers on the instances both report solved (`solved`: their count); `slack`: the share of "
        "instances whose solution uses slack. The stage columns are the shares of instances each stage of the native "
        "solver certifies.",
        "",
        *_against_table(rows, "m | J"),
    ]
    if any(r[2][2] for r in rows):
        lines += ["", f"`*` cvxpylayers measured on the first {args.max_cvx_batch} instances and scaled linearly to B."]
    return "\n".join(lines + [""] + _provenance(argv))


def run_models(args, argv) -> str:
    """The ``models`` suite (module docstring): the programs of acceleration-controlled robots with limit rows."""
    sizes = (40,) if args.quick else (40, 1000)
    if args.sizes is not None:
        sizes = tuple(int(v) for v in args.sizes.split(","))
    pool_kw = dict(fields=1, envs=4, steps=2) if args.quick else dict(fields=4, envs=8, steps=6)
    repeats = 3 if args.quick else 11
    circles = 20 if args.Js == "1,3,8" else int(args.Js.split(",")[0])
    rows, layers = [], {}
    for model in ("double-integrator", "dynamic-unicycle"):
        pool = model_pool(model, circles, **pool_kw)
        J = pool.A.shape[1]
        native = NativeSafeDistribution(2, J, form="gaussian", slack_penalty=RHO)
        if J not in layers:  # canonicalised once per J (it takes seconds)
            layers[J] = CvxpyLayersSafeDistribution(2, J, form="gaussian", norm="fro", slack_penalty=RHO)
        cvx = layers[J]
        g = torch.Generator().manual_seed(0)
        for B in sizes:
            batch = pool.select(torch.randperm(len(pool), generator=g)[: min(B, len(pool))])
            r = _against_cvx(native, cvx, batch, repeats, args.max_cvx_batch)
            rows.append((f"{model} | {J}", len(batch), r))
            print(f"{model} B={len(batch)}: native {r[0]:.2f} ms, cvxpylayers {r[1]:.1f} ms, {r[1] / r[0]:.0f}x, max diff {r[3]:.1e}", flush=True)
    lines = [
        f"Safe-distribution solver on the programs of acceleration-controlled robots, form='gaussian', norm='fro', rho={RHO:g}, "
        f"float64: forward solve of one batch, ms (native: median of {repeats} after {WARMUP} warm-up calls; cvxpylayers: one "
        f"run, diffcp with solver arguments {_cvx_solver_args()}).",
        "Instances: `tools/instance_suite.py: model_pool` (MPPI-CBF with `condition=\"hocbf\"`, `limits=\"rows\"`, "
        f"`|u_k| <= 2`, in {circles}-circle cluttered fields; " + ", ".join(f"{k} {v}" for k, v in pool_kw.items()) + "), B random "
        "programs of the pool. Columns as in the general suite.",
        "",
        *_against_table(rows, "model | J"),
    ]
    if any(r[2][2] for r in rows):
        lines += ["", f"`*` cvxpylayers measured on the first {args.max_cvx_batch} instances and scaled linearly to B."]
    return "\n".join(lines + [""] + _provenance(argv))


def run_compile(args, argv) -> str:
    """``torch.compile(fullgraph=True)`` of the bounded mode on the mix: graph breaks, compile time, speed."""
    import torch._dynamo

    Js = (3, 20) if args.Js == "1,3,8" else tuple(int(v) for v in args.Js.split(","))
    repeats = 3 if args.quick else 21
    out = []
    for J in Js:
        batch = controller_mix(J, args.form, B=1000)
        for dtype in (torch.float32, torch.float64):
            data = batch.to(dtype).args
            native = NativeSafeDistribution(2, J, form=args.form, fallback="bounded", capacity=args.capacity)
            torch._dynamo.reset()
            explain = torch._dynamo.explain(native)(*data)
            fn = torch.compile(native, fullgraph=True)
            with torch.no_grad():
                t0 = time.perf_counter()  # compilation: wall-clock (it may use worker processes)
                res = fn(*data)
                t_compile = time.perf_counter() - t0
                t_comp = _time(lambda: fn(*data), repeats)
                t_eager = _time(lambda: native(*data), repeats)
                ref = native(*data)
            diff = max(float((x - y).abs().max()) for x, y in zip(res[:3], ref[:3]))
            out.append((str(dtype).replace("torch.", ""), J, explain.graph_count, explain.graph_break_count, t_compile, t_eager * 1e3, t_comp * 1e3, diff))
            print(out[-1], flush=True)
    lines = [
        f"`torch.compile(fullgraph=True)` of the native solver, `fallback='bounded'` (capacity {args.capacity}), "
        f"form={args.form!r}, on the controller mix (B = 1000): graphs and graph breaks from `torch._dynamo.explain`, "
        "the first call's time (compilation included), and eager vs compiled time per call (median of "
        f"{repeats} after {WARMUP} warm-up calls); `max |diff|` is the largest difference of mean, scale and slack to eager.",
        "",
        "| dtype | J | graphs | graph breaks | first call (s) | eager (ms) | compiled (ms) | speed-up | max diff |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for dt, J, g, gb, tc, te, tp, d in out:
        lines.append(f"| {dt} | {J} | {g} | {gb} | {tc:.1f} | {te:.3f} | {tp:.3f} | {te / tp:.1f}x | {d:.1e} |")
    return "\n".join(lines + [""] + _provenance(argv))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", choices=("unicycle", "mix", "limits", "cbf-limits", "moving-mean", "general", "models"), default="unicycle")
    parser.add_argument("--quick", action="store_true", help="B in {100, 1000} only, fewer repeats")
    parser.add_argument("--max-cvx-batch", type=int, default=1000, help="largest batch solved by cvxpylayers; larger B scaled linearly")
    parser.add_argument("--form", choices=("gaussian", "paper"), default="gaussian")
    parser.add_argument("--no-write", action="store_true", help="print only, do not update BENCHMARKS.md")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--sizes", default=None, help="comma-separated batch sizes (default 100,1000,10000; --quick 100,1000; mix: 1000)")
    parser.add_argument("--Js", default="1,3,8", help="comma-separated constraint counts (default 1,3,8; mix: 3,20)")
    parser.add_argument("--compile", action="store_true", help="torch.compile measurements of fallback='bounded' on the mix")
    parser.add_argument("--capacity", type=int, default=32, help="--compile: the bounded mode's capacity")
    parser.add_argument("--clock", choices=("wall", "process"), default="wall",
                        help="wall-clock, or the process's CPU time (robust on a loaded shared machine; use with --threads 1)")
    args = parser.parse_args(argv)
    global CLOCK
    CLOCK = time.perf_counter if args.clock == "wall" else time.process_time
    if args.max_cvx_batch < 1:
        raise ValueError(f"--max-cvx-batch: expected a positive int, got {args.max_cvx_batch}")
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads: expected a positive int, got {args.threads}")
        torch.set_num_threads(args.threads)
    if args.compile:
        table, suite = run_compile(args, argv), "compile"
    elif args.suite == "mix":
        table, suite = run_mix(args, argv), "mix"
    elif args.suite == "general":
        table, suite = run_general(args, argv), "general"
    elif args.suite == "models":
        table, suite = run_models(args, argv), "models"
    elif args.suite in ("limits", "cbf-limits", "moving-mean"):
        table, suite = run_unicycle(args, argv, suite=args.suite), args.suite
    else:
        table, suite = run_unicycle(args, argv), "unicycle"
    print()
    print(table)
    if not args.no_write:
        _write(table, args.form, suite)


if __name__ == "__main__":
    main()
