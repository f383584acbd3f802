"""Independent per-instance reference of the safe-distribution program (cvxpy + Clarabel).

Written directly from the problem statement, without the LMIs of the cvxpylayers backend: the paper
form is the quadratic ``A_j mu - b_j + s_j >= c ||P^T A_j^T||^2`` (the Schur complement of eq.
``SDP for MPPI_CBF``), the gaussian form the second-order cone ``... >= c ||P^T A_j^T||``, the spectral
norm ``cp.sigma_max``. Used by the tests of both backends.

Solved with SCS at ``eps = 1e-12`` rather than Clarabel: on one-row instances with a closed-form optimum,
SCS is within 1e-12 of it, while Clarabel (even at 1e-9 tolerances) stops up to 2e-5 away in the paper
form, which is too coarse for 1e-6 comparisons (measured; see the cvxpylayers backend's notes).

``1e-12`` is at the rounding floor of SCS's scaled residuals: on some instances they stall just above
it and SCS stops at ``max_iters`` with ``optimal_inaccurate`` (measured: a paper-form instance with two
active parallel rows, 200,000 iterations at 1e-12 without reaching it, while 1e-11 converges in 1,075
iterations to within 3e-12 of the closed-form optimum). The solve therefore tries ``eps`` 1e-12, then
1e-11, then 1e-10 (each warm-started from the last), and returns the first that SCS reports optimal,
with the ``eps`` used; it never returns an inaccurate solution.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

# SCS tolerances tried in turn (module docstring): the first that SCS reports optimal is used.
SCS_EPS = (1e-12, 1e-11, 1e-10)


def reference_solve(
    A: np.ndarray,
    b: np.ndarray,
    mu0: np.ndarray,
    P0: np.ndarray,
    c: float,
    form: str = "gaussian",
    norm: str = "fro",
    slack_penalty: float = 1e4,
    *,
    solver: str = "SCS",
    spread_weight: float = 1.0,
) -> dict[str, np.ndarray | float]:
    """Solve one instance.

    Args:
        A: ``(J, m)`` rows.
        b: ``(J,)``.
        mu0: ``(m,)``.
        P0: ``(m, m)``.
        c: the trust-region constant, > 0.
        form: ``"gaussian"`` or ``"paper"``.
        norm: ``"fro"`` or ``"spectral"``.
        slack_penalty: rho.
        spread_weight: ``w``, the weight of the scale term ``w ||P - P0||`` (1: the paper's objective).
        solver: ``"SCS"`` (default, eps 1e-12 or the next that converges) or ``"CLARABEL"`` (tolerances
            1e-9; coarser, see above).

    Returns:
        ``dict(mean (m,), scale (m, m), slack (J,), value float, dual (J,), eps)``; ``dual`` holds the
        multipliers of the chance constraints (``> 0`` on active rows), ``eps`` the SCS tolerance used
        (None for Clarabel).

    Raises:
        RuntimeError: no tolerance gave an optimal solution.
    """
    A, b, mu0, P0 = (np.asarray(x, dtype=np.float64) for x in (A, b, mu0, P0))
    J, m = A.shape
    mu, P, s = cp.Variable(m), cp.Variable((m, m)), cp.Variable(J)
    chance = []
    for j in range(J):
        spread = P.T @ A[j]
        rhs = c * cp.sum_squares(spread) if form == "paper" else c * cp.norm(spread, 2)
        chance.append(rhs <= A[j] @ mu - b[j] + s[j])
    dist = cp.norm(P - P0, "fro") if norm == "fro" else cp.sigma_max(P - P0)
    problem = cp.Problem(cp.Minimize(cp.norm1(mu - mu0) + spread_weight * dist + slack_penalty * cp.sum(s)), [*chance, s >= 0])
    eps_used = None
    if solver == "SCS":
        for eps in SCS_EPS:
            # measured need at 1e-12: <= ~2,200 iterations where it converges at all
            problem.solve(solver="SCS", eps=eps, max_iters=20_000, warm_start=eps_used is not None)
            eps_used = eps
            if problem.status == cp.OPTIMAL:
                break
    else:
        problem.solve(solver="CLARABEL", tol_gap_abs=1e-9, tol_gap_rel=1e-9, tol_feas=1e-9)
    if problem.status != cp.OPTIMAL:
        raise RuntimeError(f"reference solve failed: {problem.status}")
    return {
        "mean": mu.value,
        "scale": P.value,
        "slack": s.value,
        "value": float(problem.value),
        "dual": np.array([float(np.squeeze(con.dual_value)) for con in chance]),
        "eps": eps_used,
    }


def spread(A: np.ndarray, P: np.ndarray, c: float, form: str) -> np.ndarray:
    """``(J,)`` the right-hand side ``c ||P^T A_j^T||`` (gaussian) or ``c ||P^T A_j^T||^2`` (paper)."""
    r = np.linalg.norm(np.asarray(A) @ np.asarray(P), axis=-1)
    return c * (r if form == "gaussian" else r**2)


def make_instance(
    m: int, J: int, n_active: int, form: str, seed: int, c: float = 2.878
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """A random instance built so that ``n_active`` rows are violated at the nominal ``(mu0, P0)``.

    Rows have norms in ``[0.5, 1.5]`` and pairwise ``|cos| < 0.7`` (so that two violated rows are not
    both fixed by one move); violated rows miss by ``0.3..1.0``, the others hold with a margin
    ``1..2``. Whether the violated rows are active *at the solution* is for the caller to assert.

    Returns:
        ``A (J, m), b (J,), mu0 (m,), P0 (m, m), c``.
    """
    rng = np.random.default_rng(seed)
    while True:
        A = rng.normal(size=(J, m))
        A *= rng.uniform(0.5, 1.5, size=(J, 1)) / np.linalg.norm(A, axis=1, keepdims=True)
        U = A / np.linalg.norm(A, axis=1, keepdims=True)
        if J == 1 or np.abs(U @ U.T - np.eye(J)).max() < 0.7:
            break
    mu0 = 0.1 * rng.normal(size=m)
    P0 = 0.5 * np.eye(m) + 0.1 * rng.normal(size=(m, m))
    nominal = A @ mu0 - spread(A, P0, c, form)
    miss = np.where(np.arange(J) < n_active, rng.uniform(0.3, 1.0, size=J), -rng.uniform(1.0, 2.0, size=J))
    return A, nominal + miss, mu0, P0, c
