"""Hand-written mutations (``MUT``: the controllers' costs, noise, gains, shield, nominal and solver
options, the CLI's options, the solver tolerance), applied one at a time to a copy of the repository, each
run against the reference tests (docs/mutation.md): not a test. Prints KILLED or SURVIVED per mutation.

Usage: ``python tools/mutation_cases.py [NAME ...]`` from the repository root (any Python with the
project's dependencies; the copy goes to a temporary directory).
"""

import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

SRC = pathlib.Path(__file__).resolve().parents[1]
# (name, file, original text, mutated text): each original occurs exactly once in its file.
MUT = [
    ("running cost at x_t", "torch_mppi_cbf/controllers/base.py", "nxt = states[:, :, 1:]", "nxt = states[:, :, :-1]"),
    ("no MPPI penalty", "torch_mppi_cbf/controllers/base.py", "_default_collision_penalty: float = 1e4", "_default_collision_penalty: float = 0.0"),
    ("scale.mT @ eps", "torch_mppi_cbf/controllers/mppi_cbf.py", "(scale @ eps[:, k])", "(scale.mT @ eps[:, k])"),
    ("half default c", "torch_mppi_cbf/controllers/base.py", "c if c is not None else c_default,", "c if c is not None else c_default / 2,"),
    ("shield L not L^T", "torch_mppi_cbf/controllers/shielded.py", "A[..., :Jb, :] @ scale, dim=-1", "A[..., :Jb, :] @ scale.mT, dim=-1"),
    ("shield paper unsquared", "torch_mppi_cbf/controllers/shielded.py", "(spread if ctrl.form == \"gaussian\" else spread**2)", "spread"),
    ("env 0 nominal", "torch_mppi_cbf/controllers/base.py", "U = self.nominal.reshape(E, T, m)", "U = self.nominal.reshape(E, T, m)[:1].expand(E, T, m)"),
    ("cli drops form", "torch_mppi_cbf/app/cli.py", "form=args.form, backend", "form=\"gaussian\", backend"),
    ("cli drops backend", "torch_mppi_cbf/app/cli.py", "backend=args.backend, alpha", "backend=\"native\", alpha"),
    ("cli drops dtype", "torch_mppi_cbf/app/cli.py", "seed=seed, dtype=dtype", "seed=seed, dtype=None"),
    ("MPPICBF gaussian form", "torch_mppi_cbf/controllers/mppi_cbf.py", "form=self.form,", "form=\"gaussian\","),
    ("MPPICBF native backend", "torch_mppi_cbf/controllers/mppi_cbf.py", "backend=self.backend,", "backend=\"native\","),
    ("ignore converged", "torch_mppi_cbf/controllers/mppi_cbf.py", "convs.append(converged)", "convs.append(torch.ones_like(converged))"),
    ("tol 1e-2", "torch_mppi_cbf/solver/safe_distribution.py", "return 1e-6 if dtype", "return 1e-2 if dtype"),
    ("slack penalty not passed", "torch_mppi_cbf/controllers/mppi_cbf.py", "slack_penalty=self.slack_penalty,", ""),
]


def main() -> None:
    only = sys.argv[1:]
    for name, path, old, new in MUT:
        if only and name not in only:
            continue
        dst = pathlib.Path(tempfile.mkdtemp()) / "copy"
        shutil.copytree(SRC, dst, ignore=shutil.ignore_patterns("mutants", ".git", "runs", "__pycache__"))
        f = dst / path
        text = f.read_text()
        assert text.count(old) == 1, (name, text.count(old))
        f.write_text(text.replace(old, new))
        tests = ["tests/test_controllers_reference.py"] + (["tests/test_scenarios_runner_cli.py", "-k", "options_reach or stand_in"] if "cli" in name else [])
        env = dict(os.environ, PYTHONPATH=str(dst), OMP_NUM_THREADS="1")
        r = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-o", "addopts=", *tests],
                           cwd=dst, env=env, capture_output=True, text=True)
        last = [l for l in r.stdout.splitlines() if "passed" in l or "failed" in l][-1:]
        failed = [l for l in r.stdout.splitlines() if l.startswith("FAILED")][:1]
        print(f"{name:28s} rc={r.returncode} {'KILLED' if r.returncode else 'SURVIVED'} {failed} {last}", flush=True)
        shutil.rmtree(dst.parent)


if __name__ == "__main__":
    main()
