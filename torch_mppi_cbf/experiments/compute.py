r"""Equal-compute comparisons: the number of samples at which a configuration costs a target time per step.

:func:`calibrate_samples` times single-robot episodes (``E = 1``, the latency a robot sees) of a
configuration at a ladder of ``K``, and interpolates ``log ms`` linearly in ``log K`` between the two
ladder points that bracket the target, so that e.g. MPPI can be given the samples whose measured time per
control step matches MPPI-CBF's at ``K = 100``. Timings are wall-clock: on a shared machine, measure the
target and the ladder in the same process, one after the other, and report the ratio.
"""

from __future__ import annotations

import math
import os
from typing import Any, Sequence

from .engine import run_sweep
from .episodes import Rules
from .grid import ControllerConfig, Episode, Scene
from .stats import median

__all__ = ["calibrate_samples", "latency_ms"]


def latency_ms(config: ControllerConfig, scenes: Sequence[tuple[Scene, int]], path: str, *, max_steps: int | None = None,
               rules: Rules = Rules(), resume: bool = False) -> float | None:
    """Median over ``scenes`` of the mean ms per control step of single-robot episodes of ``config``
    (deterministic plant, in this process)."""
    eps = [Episode(scene, config, seed, 0.0, max_steps) for scene, seed in scenes]
    res = run_sweep(eps, path, rules=rules, loop="batch", batch_size=1, resume=resume, progress=False)
    return median(r.ms_per_step for r in res.of(eps))


def calibrate_samples(config: ControllerConfig, target_ms: float, scenes: Sequence[tuple[Scene, int]], path: str, *,
                      ladder: Sequence[int] = (100, 300, 1000, 3000, 10_000, 30_000, 100_000), max_steps: int = 30,
                      rules: Rules = Rules(), resume: bool = False) -> dict[str, Any]:
    """The ``K`` at which ``config`` takes ``target_ms`` per control step (module docstring).

    The ladder is climbed until a point exceeds the target; its episodes go to the results file ``path``
    (reused with ``resume``). Returns ``{"samples", "target_ms",
    "ladder": [[K, ms], ...], "bracket": [K_lo, K_hi] or None}``; ``samples`` is rounded to two significant
    digits, clipped to the ladder's ends when the target lies outside it.

    Raises:
        ValueError: a non-positive or non-finite ``target_ms`` or an empty ladder.
    """
    if not (isinstance(target_ms, (int, float)) and math.isfinite(target_ms) and target_ms > 0):
        raise ValueError(f"target_ms: expected a finite number > 0, got {target_ms!r}")
    if not ladder:
        raise ValueError("ladder: expected at least one sample count, got none")
    if not resume and os.path.exists(path):
        os.remove(path)  # the ladder's points are appended to one results file
    points: list[tuple[int, float]] = []
    for k in sorted(ladder):
        ms = latency_ms(config.replace(samples=k), scenes, path, max_steps=max_steps, rules=rules, resume=True)
        if ms is None:
            continue
        points.append((k, ms))
        if ms >= target_ms:
            break
    if not points:
        raise ValueError("calibrate_samples: no ladder point produced a timing")
    bracket = None
    if points[-1][1] < target_ms or len(points) == 1:
        k = points[-1][0] if points[-1][1] < target_ms else points[0][0]
    else:
        (k0, m0), (k1, m1) = points[-2], points[-1]
        bracket = [k0, k1]
        s = (math.log(target_ms) - math.log(m0)) / (math.log(m1) - math.log(m0)) if m1 > m0 else 1.0
        k = math.exp(math.log(k0) + s * (math.log(k1) - math.log(k0)))
    return {"samples": max(1, int(float(f"{k:.2g}"))), "target_ms": target_ms, "ladder": [list(p) for p in points],
            "bracket": bracket}
