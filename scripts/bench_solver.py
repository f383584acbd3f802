"""Benchmark: native vs cvxpylayers safe-distribution solver, ms per batch (the solver table of BENCHMARKS.md).

Instances are the rows the MPPI-CBF controller builds for the unicycle near circular obstacles
(``tests/instance_suite.py: unicycle_instances``, the robot 0.05-1.5 m outside the nearest obstacle,
c = Phi^{-1}(0.998)). Both backends are timed on the forward solve of the same batch (inputs not requiring
grad), native as the median of several runs after a warm-up, cvxpylayers once. For B above
``--max-cvx-batch`` the cvxpylayers time is measured on the first ``--max-cvx-batch`` instances and scaled
linearly in B (it solves the instances one by one); such cells are marked ``*``.

Usage::

    python scripts/bench_solver.py [--quick] [--max-cvx-batch 1000] [--form gaussian] [--threads N] [--no-write]
"""

from __future__ import annotations

import argparse
import datetime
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
sys.path.insert(0, str(ROOT / "tests"))

from instance_suite import unicycle_instances  # noqa: E402

from torch_mppi_cbf.backends.cvxpylayers_backend import CvxpyLayersSafeDistribution  # noqa: E402
from torch_mppi_cbf.backends.native import NativeSafeDistribution  # noqa: E402
from torch_mppi_cbf.backends.native_closed_form import closed_form_candidates, parallel_pair_candidates  # noqa: E402


def markers(form: str) -> tuple[str, str]:
    """BENCHMARKS.md section markers: one section per form (the gaussian one keeps the plain name)."""
    tag = "bench_solver" if form == "gaussian" else f"bench_solver:{form}"
    return f"<!-- {tag}:start -->", f"<!-- {tag}:end -->"


def _time(fn, repeats: int) -> float:
    fn()  # warm-up
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def _cvx_default_time(form: str, rho: float) -> float:
    """Seconds for one B=1000, J=3 float64 batch through the cvxpylayers backend at diffcp's default SCS settings."""
    import torch_mppi_cbf.backends.cvxpylayers_backend as cvx_mod

    batch = unicycle_instances(1000, 3, seed=103, dtype=torch.float64)
    layer = CvxpyLayersSafeDistribution(2, 3, form=form, norm="fro", slack_penalty=rho)
    saved = cvx_mod.SOLVER_ARGS
    cvx_mod.SOLVER_ARGS = {"solve_method": "SCS"}
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = time.perf_counter()
            layer(*batch.args)
            return time.perf_counter() - t0
    finally:
        cvx_mod.SOLVER_ARGS = saved


def _cvx_solver_args() -> str:
    from torch_mppi_cbf.backends.cvxpylayers_backend import SOLVER_ARGS

    return ", ".join(f"{k}={v}" for k, v in SOLVER_ARGS.items())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="B in {100, 1000} only, fewer repeats")
    parser.add_argument("--max-cvx-batch", type=int, default=1000, help="largest batch solved by cvxpylayers; larger B scaled linearly")
    parser.add_argument("--form", choices=("gaussian", "paper"), default="gaussian")
    parser.add_argument("--no-write", action="store_true", help="print only, do not update BENCHMARKS.md")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--sizes", default=None, help="comma-separated batch sizes (default 100,1000,10000; --quick 100,1000)")
    parser.add_argument("--Js", default="1,3,8", help="comma-separated constraint counts (default 1,3,8)")
    args = parser.parse_args(argv)
    if args.max_cvx_batch < 1:
        raise ValueError(f"--max-cvx-batch: expected a positive int, got {args.max_cvx_batch}")
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads: expected a positive int, got {args.threads}")
        torch.set_num_threads(args.threads)

    sizes = (100, 1000) if args.quick else (100, 1000, 10000)
    if args.sizes is not None:
        sizes = tuple(int(v) for v in args.sizes.split(","))
    Js = tuple(int(v) for v in args.Js.split(","))
    repeats = 3 if args.quick else 7
    rho = 1e4
    rows = []
    for dtype in (torch.float32, torch.float64):
        for J in Js:
            native = NativeSafeDistribution(2, J, form=args.form, slack_penalty=rho)
            cvx = CvxpyLayersSafeDistribution(2, J, form=args.form, norm="fro", slack_penalty=rho)
            for B in sizes:
                batch = unicycle_instances(B, J, seed=100 + J, dtype=dtype)
                with torch.no_grad():
                    t_nat = _time(lambda: native(*batch.args), repeats)
                    nb = min(B, args.max_cvx_batch)
                    sub = [t[:nb] for t in batch.args]
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        t0 = time.perf_counter()
                        cvx(*sub)
                        t_cvx = (time.perf_counter() - t0) * B / nb
                    # shares of the batch solved by the pair stage and sent to the interior point
                    tol = 1e-9 if dtype == torch.float64 else 1e-5
                    opt = closed_form_candidates(*batch.args, form=args.form, rho=rho, feas_tol=tol)[3]
                    found = parallel_pair_candidates(
                        *batch.args, form=args.form, rho=rho, feas_tol=tol, par_tol=1e-12 if dtype == torch.float64 else 1e-6
                    )[3]
                pair = float((~opt & found).double().mean())
                ipm = float((~opt & ~found).double().mean())
                rows.append((str(dtype).replace("torch.", ""), J, B, t_nat * 1e3, t_cvx * 1e3, nb < B, pair, ipm))
                r = rows[-1]
                print(f"{r[0]:8s} J={J} B={B:6d}  native {r[3]:9.3f} ms  cvxpylayers {r[4]:10.1f} ms{'*' if r[5] else ' '}  ratio {r[4] / r[3]:8.0f}x  pairs {100 * r[6]:.1f}%  IPM {100 * r[7]:.1f}%", flush=True)

    import cvxpy
    import cvxpylayers
    import diffcp

    lines = [
        f"Safe-distribution solver, form={args.form!r}, norm='fro', rho={rho:g}: forward solve of one batch, ms "
        f"(native: median of {repeats} after a warm-up; cvxpylayers: one run of this library's cvxpylayers backend, "
        f"diffcp with solver arguments {_cvx_solver_args()}, i.e. solved to high accuracy; looser SCS settings are "
        "faster and less exact).",
        "Instances: unicycle rows near circular obstacles as the MPPI-CBF controller builds them "
        "(`tests/instance_suite.py: unicycle_instances`, m = 2). `pairs` and `IPM` are the shares of instances the "
        "native solver leaves to its parallel-pair closed form and to its interior-point fallback (the rest: "
        "the single-row closed form).",
        "",
        "| dtype | J | B | native (ms) | cvxpylayers (ms) | ratio | pairs | IPM |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for dt, J, B, tn, tc, scaled, pair, ipm in rows:
        lines.append(f"| {dt} | {J} | {B} | {tn:.3f} | {tc:.1f}{' *' if scaled else ''} | {tc / tn:.0f}x | {100 * pair:.1f}% | {100 * ipm:.1f}% |")
    # The same comparison against cvxpylayers at diffcp's default SCS accuracy (faster, less exact).
    ref = next((r for r in rows if r[0] == "float64" and r[1] == 3 and r[2] == 1000), None)
    t_default = _cvx_default_time(args.form, rho) if ref is not None else None
    lines += [] if ref is None else [
        "",
        f"Against cvxpylayers at diffcp's default SCS settings (`solve_method='SCS'`, SCS's default eps), float64, "
        f"J = 3, B = 1000: {t_default * 1e3:.1f} ms, i.e. {t_default * 1e3 / ref[3]:.0f}x the native time of the "
        "table (measured in the same run).",
    ]
    if any(r[5] for r in rows):
        lines.append("")
        lines.append(f"`*` cvxpylayers measured on the first {args.max_cvx_batch} instances and scaled linearly to B.")
    lines += [
        "",
        f"Machine: {platform.platform()}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs "
        f"(torch threads {torch.get_num_threads()}). Versions: python {platform.python_version()}, torch {torch.__version__}, "
        f"cvxpy {cvxpy.__version__}, cvxpylayers {cvxpylayers.__version__}, diffcp {diffcp.__version__}. "
        f"Date: {datetime.date.today().isoformat()}.",
        "",
        "Command: `" + " ".join(["python scripts/bench_solver.py", *(argv if argv is not None else sys.argv[1:])]) + "`",
    ]
    table = "\n".join(lines)
    print()
    print(table)
    if not args.no_write:
        path = ROOT / "BENCHMARKS.md"
        text = path.read_text() if path.exists() else "# Benchmarks\n"
        START, END = markers(args.form)
        section = f"{START}\n{table}\n{END}"
        if START in text and END in text:
            text = re.sub(re.escape(START) + r".*?" + re.escape(END), lambda _: section, text, flags=re.S)
        else:
            text = text.rstrip("\n") + "\n\n" + section + "\n"
        path.write_text(text)
        print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
