"""Counting the tensor operations a piece of eager code issues, by the part that issued them.

In eager mode on a CPU each tensor operation costs a few microseconds of dispatch whatever its size, so at the
controllers' sizes the number of operations, not the arithmetic, sets the time (BENCHMARKS.md). The benchmark
scripts that count them (``scripts/count_ops.py``, ``count_stage_ops.py``, ``count_ip.py``) share
:class:`OperationCounter`: a ``TorchDispatchMode`` that counts every operation reaching a kernel, attributed to
the innermost label on its stack.

Example:
    >>> import torch
    >>> counter = OperationCounter()
    >>> with counter:
    ...     x = torch.ones(3) + 1.0
    ...     with counter.label("sum"):
    ...         _ = x.sum()
    >>> dict(counter.counts), counter.total
    ({'rest': 2, 'sum': 1}, 3)
"""

from __future__ import annotations

import collections
import contextlib

from torch.utils._python_dispatch import TorchDispatchMode

__all__ = ["OperationCounter"]


class OperationCounter(TorchDispatchMode):
    """Counts the operations that reach a kernel while it is entered, by the innermost label of :attr:`stack`.

    Args:
        default: the label at the bottom of the stack (what no :meth:`label` block claims).
    """

    def __init__(self, default: str = "rest") -> None:
        super().__init__()
        self.stack: list[str] = [default]
        self.counts: collections.Counter[str] = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.counts[self.stack[-1]] += 1
        return func(*args, **(kwargs or {}))

    @contextlib.contextmanager
    def label(self, name: str):
        """Attribute the block's operations to ``name`` (nested labels: the innermost)."""
        self.stack.append(name)
        try:
            yield
        finally:
            self.stack.pop()

    @property
    def total(self) -> int:
        """Every operation counted, whatever its label."""
        return sum(self.counts.values())
