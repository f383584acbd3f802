r"""The memory layout of the constraint rows, and the reductions over them that stay fast in it.

At the controllers' sizes (``K`` samples times ``J`` rows, ``m = 2`` to ``4`` controls) an eager CPU step is
set less by the arithmetic than by which kernel path each operation takes, and a last dimension of size ``m``
that is innermost in memory sends most of them down the slow one. In one run of ``scripts/bench_layout.py``
(the shared 2-core CPU, torch 2.13.0, one thread, ``(1000, 20, 2)`` float32) building the rows from their
columns, a broadcast product into that dimension, a sum or a maximum over it each took 66 to 144
microseconds, against 5 to 13 for the same work with the last dimension outermost. The rows ``A (..., J, m)``
are therefore built column by column and stacked on a new *first* dimension, then moved last
(:func:`from_columns`, a view): ``A[..., k]`` is a contiguous slice, reductions over the last dimension run
over the outermost one, and elementwise operations on ``A`` keep the layout. The exception is
``torch.linalg.vector_norm``: 219 microseconds over an innermost last dimension, 2.5 milliseconds over an
outermost one, where :func:`row_norm` reduces the squares instead (23). Values are the same in either layout;
only the time differs (``BENCHMARKS.md``, "The rows' memory layout").
"""

from __future__ import annotations

import torch

__all__ = ["cat_rows", "from_columns", "row_norm", "rows_times", "spread_norm"]


def from_columns(cols: list[torch.Tensor] | tuple[torch.Tensor, ...]) -> torch.Tensor:
    """``(..., J, m)`` from ``m`` columns ``(..., J)``: stacked on a new first dimension and moved last (a view
    whose last dimension is outermost in memory; module docstring)."""
    return torch.stack(tuple(cols), 0).movedim(0, -1)


def row_norm(A: torch.Tensor) -> torch.Tensor:
    """``||a_j||`` over the last dimension of ``A (..., m)``, as ``torch.linalg.vector_norm(A, dim=-1)``.

    In the rows' layout (last dimension not innermost) and without a derivative the squares are summed and
    rooted (module docstring); a contiguous ``A`` keeps ``vector_norm``, faster there; with ``A`` requiring grad
    ``vector_norm`` on a contiguous copy (its subgradient at a zero row is zero, the root's derivative there
    is not finite).
    """
    if A.requires_grad or A.stride(-1) == 1:
        return torch.linalg.vector_norm(A.contiguous(), dim=-1)
    return A.square().sum(-1).sqrt()


def cat_rows(parts: list[torch.Tensor] | tuple[torch.Tensor, ...]) -> torch.Tensor:
    """Rows ``(..., J_i, m)`` (broadcastable leading dimensions already expanded) concatenated along the rows,
    in the rows' layout (``torch.cat`` would interleave the last dimension again)."""
    return torch.cat([p.movedim(-1, 0) for p in parts], -1).movedim(0, -1)


def spread_norm(A: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """``||P^T a_j||`` for rows ``A (..., J, m)`` and scales ``P (..., m, m)`` (leading dimensions those of
    ``A`` without ``J``), as ``torch.linalg.vector_norm(A @ P, dim=-1)``.

    Without a derivative and for ``m <= 4``: per column ``q`` of ``A P``, ``m`` multiply-adds over ``(..., J)``,
    their squares summed and rooted (a batched product with an inner dimension of ``m`` and the norm over its
    last dimension cost several times as much on a CPU: module docstring); otherwise the product and
    ``vector_norm``."""
    m = A.shape[-1]
    if A.requires_grad or P.requires_grad or m > 4:
        return torch.linalg.vector_norm(A @ P, dim=-1)
    sq = None
    for q in range(P.shape[-1]):
        col = A[..., 0] * P[..., None, 0, q]
        for i in range(1, m):
            col = torch.addcmul(col, A[..., i], P[..., None, i, q])
        sq = col * col if sq is None else torch.addcmul(sq, col, col)
    return sq.sqrt()


def rows_times(A: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``(A @ v.unsqueeze(-1)).squeeze(-1)`` for rows ``A (..., J, m)`` and ``v (..., m)``: for ``m <= 4`` as ``m``
    multiply-adds (a batched product with so small an inner dimension is several times slower on CPU)."""
    m = A.shape[-1]
    if m > 4:
        return (A @ v.unsqueeze(-1)).squeeze(-1)
    out = A[..., 0] * v[..., None, 0]
    for k in range(1, m):
        out = torch.addcmul(out, A[..., k], v[..., None, k])
    return out
