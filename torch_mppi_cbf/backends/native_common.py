r"""What the native solver's stages share: tolerances, cached constant tensors, the rows' order of pressure,
the least slack that makes a point feasible, the objective, and per-instance selection.

Cached constants: the native solver runs in inference mode when no derivative is wanted
(:mod:`.native`), but a cache outlives the call: a constant first built there would be an inference
tensor, which later autograd code cannot save for backward. :func:`constant_cache` builds them with
inference mode off.
"""

from __future__ import annotations

import functools
import itertools

import torch

__all__ = ["constant_cache", "detach_where", "feasible_completion", "objective", "pairs", "pick", "pressing_order",
           "tolerances"]  # fmt: skip


def constant_cache(maxsize: int):
    """``functools.lru_cache(maxsize)`` for a builder of constant tensors, run with inference mode off."""

    def wrap(fn):
        @functools.lru_cache(maxsize=maxsize)
        @functools.wraps(fn)
        def build(*args):
            with torch.inference_mode(False):
                return fn(*args)

        return build

    return wrap


def tolerances(dtype: torch.dtype) -> tuple[float, float]:
    """``(feas_tol, par_tol)`` of the stages' certificates for data of ``dtype``: the relative tolerance of
    "the point satisfies a row" and of "two rows are parallel"."""
    return (1e-9, 1e-12) if dtype == torch.float64 else (1e-5, 1e-6)


@constant_cache(32)
def pairs(L: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(p, q)``: the pairs ``p < q`` of ``range(L)``, in lexicographic order, as two index tensors."""
    p, q = zip(*itertools.combinations(range(L), 2))
    return torch.tensor(p, device=device), torch.tensor(q, device=device)


@torch.no_grad()
def pressing_order(A: torch.Tensor, b: torch.Tensor, mu0: torch.Tensor, P0: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """``(B, J)`` the rows by normalised margin at ``(mu0, P0)``, least first: ``(a_j^T mu0 - b_j - c
    ||P0^T a_j||) / ||a_j||`` (zero rows last). The working sets of the scale-only and the collapsed-row
    stages take the first rows."""
    an = A.norm(dim=-1)
    margin = (A @ mu0.unsqueeze(-1)).squeeze(-1) - b - c[:, None] * (A @ P0).norm(dim=-1)
    press = torch.where(an > 0, margin / an.clamp_min(torch.finfo(A.dtype).tiny), torch.inf)
    return torch.argsort(press, dim=-1, stable=True)


def feasible_completion(A, b, mean, scale, c, *, form: str) -> torch.Tensor:
    r"""``(B, J)`` the least slack with which ``(mean, scale)`` is feasible,
    ``s_j = max(0, b_j + c phi(P^T a_j) - a_j^T mu)`` (its cost is then an upper bound on the optimum).

    Differentiable in all inputs (the square root is floored: zero derivative at ``P^T a_j = 0``).
    """
    tiny = torch.finfo(A.dtype).tiny
    AP = A @ scale  # (B, J, m): row j is (P^T a_j)^T
    wsq = AP.square().sum(-1)
    spread = c[:, None] * (wsq if form == "paper" else wsq.clamp_min(tiny).sqrt())
    return (b + spread - (A @ mean.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)


def objective(mean, scale, slack, mu0, P0, rho: float) -> torch.Tensor:
    """``(B,)`` the program's objective ``||mu - mu0||_1 + ||P - P0||_F + rho sum_j s_j``."""
    return (mean - mu0).abs().sum(-1) + (scale - P0).flatten(1).norm(dim=-1) + rho * slack.sum(-1)


def pick(mask: torch.Tensor, new, old):
    """Per instance ``new`` where ``mask (B,)`` else ``old`` (tuples of ``(B, ...)`` tensors)."""
    return tuple(torch.where(mask.view(-1, *([1] * (n.dim() - 1))), n, o) for n, o in zip(new, old))


def detach_where(mask: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``t`` with the instances where ``mask (B,)`` detached (no derivative flows to them)."""
    return torch.where(mask.view(-1, *([1] * (t.dim() - 1))), t.detach(), t)
