"""Intra-op threads of torch on the CPU: a scoped switch (:func:`intra_op_threads`), and batched LAPACK
factorisations run with one thread (:func:`lapack`).

**Why one thread for LAPACK.** With two or more intra-op threads, torch 2.13.0+cpu's batched LU
(``torch.linalg.lu_factor_ex``, and with it ``solve``, ``solve_ex`` and ``inv_ex``, which factor by ``getrf``)
printed ``Intel oneMKL ERROR: Parameter 6 was incorrect on entry to DLASWP`` on this project's 2-core machine
and returned different factors: the interior point's solution of 166 footprint programs (``J = 42``) moved by
3.7e-7 against the one-thread solve, which the one-thread factorisation restores exactly. The batches these
solvers factor are small (the LAPACK call is cheap next to the Python around it), so the switch costs nothing
measurable; :func:`lapack` makes it for every such call of the native solver and the action filter.
"""

from __future__ import annotations

import contextlib

import torch

__all__ = ["intra_op_threads", "lapack"]


@contextlib.contextmanager
def intra_op_threads(num_threads: int | None, device: torch.device):
    """Run the block with ``num_threads`` intra-op threads (``torch.set_num_threads``), then restore the caller's
    ``torch.get_num_threads()``, also when the block raises.

    Nothing is switched for ``num_threads=None``, for a device other than the CPU (CUDA kernels do not use
    torch's CPU thread pool), when the count is already ``num_threads``, or while ``torch.compile`` traces the
    block (the switch is a side effect a graph cannot hold: the compiled code runs with the caller's count,
    which the controllers set around their call). ``torch.set_num_threads`` is process-wide: other Python
    threads running torch while the block runs see the count too. A switch costs well under a microsecond
    (``docs/controllers.md``, "Threads").
    """
    if num_threads is None or device.type != "cpu" or torch.compiler.is_compiling():
        yield
        return
    old = torch.get_num_threads()
    if old == num_threads:
        yield
        return
    torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def lapack(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` (a batched LAPACK factorisation or solve of ``torch.linalg``) with one intra-op
    thread on the CPU (module docstring); the first argument's device decides."""
    with intra_op_threads(1, args[0].device):
        return fn(*args, **kwargs)
