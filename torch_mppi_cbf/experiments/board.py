"""Sweep statistics as TensorBoard scalars: one run per configuration family, a curve per metric.

For example the clutter benchmark writes, per controller variant, ``success_rate/disturbance_1`` against
the number of samples ``K`` as the step, so TensorBoard overlays the variants' curves.
"""

from __future__ import annotations

import math
import os
import shutil
from typing import Iterable

__all__ = ["write_scalars"]


def write_scalars(root: str | os.PathLike[str], run: str, points: Iterable[tuple[str, int, float | None]]) -> str:
    """Write ``(tag, step, value)`` points to the run ``<root>/<run>`` (emptied first); ``None`` or non-finite
    values are left out. Returns the run directory."""
    from torch.utils.tensorboard import SummaryWriter

    path = os.path.join(os.fspath(root), run)
    shutil.rmtree(path, ignore_errors=True)
    writer = SummaryWriter(log_dir=path)
    try:
        for tag, step, value in points:
            if value is not None and math.isfinite(value):
                writer.add_scalar(tag, float(value), int(step))
    finally:
        writer.close()
    return path
