"""Violation rates of the two constraint forms of the safe-distribution program (the table of docs/solver.md).

For a few one-row instances (unicycle-like rows ``a = (a1, 0)`` and a generic ``m = 2`` row, with the
safe spread ``||P^T a||`` below and above 1) this solves the program in both forms at ``delta = 0.002``,
samples the returned Gaussian and prints a Markdown table of the measured frequency of ``a u < b`` with
its standard error, next to the prediction ``Phi(-(a mu - b) / ||P^T a||)``: ``Phi(-c) = delta`` for
``form="gaussian"`` and ``Phi(-c ||P^T a||)`` for ``form="paper"`` (eq. ``convex_opt``: it bounds the
variance, so it under-protects when ``||P^T a|| < 1`` and over-protects when ``> 1``).

Usage::

    python scripts/forms_monte_carlo.py            # 10^6 samples per instance
    python scripts/forms_monte_carlo.py --quick    # 10^5
"""

from __future__ import annotations

import argparse
import math

import torch

from torch_mppi_cbf.solver.safe_distribution import chance_constant, solve_safe_distribution

DELTA = 0.002

# (label, a, P0, margin e0 = a.mu0 - b at mu0 = 0)
INSTANCES = [
    ("unicycle a=(1.5, 0), P0=0.5 I, e0=0.3", (1.5, 0.0), ((0.5, 0.0), (0.0, 0.5)), 0.3),
    ("unicycle a=(1.5, 0), P0=2 I, e0=5", (1.5, 0.0), ((2.0, 0.0), (0.0, 2.0)), 5.0),
    ("unicycle a=(1.5, 0), P0=0.5 I, e0=-0.5 (mean moves)", (1.5, 0.0), ((0.5, 0.0), (0.0, 0.5)), -0.5),
    ("random a=(0.6, -0.8), P0=[[0.5, 0.1], [-0.05, 0.4]], e0=0.1", (0.6, -0.8), ((0.5, 0.1), (-0.05, 0.4)), 0.1),
    ("random a=(0.6, -0.8), P0=[[2.5, 0.5], [-0.25, 2]], e0=5", (0.6, -0.8), ((2.5, 0.5), (-0.25, 2.0)), 5.0),
]


def _phi_minus(x: float) -> float:
    """``Phi(-x)``, the standard-normal upper tail."""
    return 0.5 * math.erfc(x / math.sqrt(2.0))


def forms_table(num: int = 1_000_000, seed: int = 0) -> str:
    """Return the Markdown table (see the module docstring)."""
    A = torch.tensor([[inst[1]] for inst in INSTANCES], dtype=torch.float64)  # (B, 1, 2)
    P0 = torch.tensor([inst[2] for inst in INSTANCES], dtype=torch.float64)  # (B, 2, 2)
    b = -torch.tensor([[inst[3]] for inst in INSTANCES], dtype=torch.float64)  # mu0 = 0: e0 = -b
    c = chance_constant(DELTA)
    rows = [
        f"| instance | form | `\\|\\|P^T a\\|\\|` | violation (measured, {num:.0e} samples) | std. error | predicted |",
        "|---|---|---|---|---|---|",
    ]
    for form in ("gaussian", "paper"):
        sol = solve_safe_distribution(A, b, None, P0, delta=DELTA, form=form, backend="cvxpylayers")
        u = sol.sample(num, generator=torch.Generator().manual_seed(seed))  # (num, B, 2)
        # A fully reduced scale (P^T a = 0) puts every sample on the boundary a u = b: count a
        # violation only beyond rounding.
        violated = ((u * A[:, 0]).sum(-1) - b[:, 0] < -1e-9).double().mean(0)  # (B,)
        spread = torch.linalg.vector_norm(A[:, 0, None, :] @ sol.scale, dim=-1)[:, 0]  # (B,)
        margin = (A[:, 0] * sol.mean).sum(-1) - b[:, 0]
        for i, (label, *_rest) in enumerate(INSTANCES):
            r, p = float(spread[i]), float(violated[i])
            predicted = _phi_minus(float(margin[i]) / r) if r > 1e-9 else 0.0
            se = math.sqrt(p * (1 - p) / num)
            rows.append(f"| {label} | {form} | {r:.3f} | {p:.3g} | {se:.2g} | {predicted:.3g} |")
    return "\n".join(rows)


def main() -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10^5 samples instead of 10^6")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    table = forms_table(100_000 if args.quick else 1_000_000, args.seed)
    print(f"delta = {DELTA}, c = Phi^-1(1 - delta) = {chance_constant(DELTA):.4f}\n")
    print(table)
    return table


if __name__ == "__main__":
    main()
