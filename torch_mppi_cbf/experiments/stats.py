r"""Summary statistics of episodes: rates with Wilson 95 % intervals and counts, medians, quartiles.

A rate ``k / n`` comes with the Wilson score interval (Wilson 1927), the set of proportions ``p`` the
score test does not reject at level ``1 - 0.95``:

.. math::

    \frac{|\hat p - p|}{\sqrt{p (1 - p) / n}} \le z
    \iff p \in \frac{\hat p + z^2/(2n) \pm z \sqrt{\hat p (1 - \hat p)/n + z^2/(4 n^2)}}{1 + z^2/n},
    \qquad z = \Phi^{-1}(0.975) = 1.95996 .

Unlike the normal-approximation interval it stays inside ``[0, 1]`` and is not degenerate at ``k = 0``
or ``k = n`` (0 of 100 gives ``[0, 0.037]``). Quartiles interpolate linearly between order statistics
(numpy's default); a median of an even count is the mean of the two middle values.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

from .records import OUTCOMES, EpisodeRecord

__all__ = ["Z95", "Rate", "wilson_interval", "rate", "quartiles", "median", "mean", "summarize", "group"]

Z95 = 1.959963984540054
"""``Phi^{-1}(0.975)``: the two-sided 95 % normal quantile."""


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of the proportion ``k / n`` (module docstring).

    Raises:
        ValueError: unless ``0 <= k <= n`` are integers with ``n >= 1``, and ``z > 0``.

    Example:
        >>> lo, hi = wilson_interval(0, 100)
        >>> round(lo, 4), round(hi, 4)
        (0.0, 0.037)
    """
    for name, v in (("k", k), ("n", n)):
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"{name}: expected an integer, got {v!r}")
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"k, n: expected 0 <= k <= n and n >= 1, got k={k}, n={n}")
    if not (math.isfinite(z) and z > 0):
        raise ValueError(f"z: expected a finite number > 0, got {z!r}")
    p = k / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    # At k = 0 (k = n) the lower (upper) end is exactly 0 (1); clip the rounding.
    return (0.0 if k == 0 else max(0.0, centre - half), 1.0 if k == n else min(1.0, centre + half))


@dataclass(frozen=True)
class Rate:
    """A proportion ``count / n`` with its Wilson 95 % interval ``[low, high]``."""

    count: int
    n: int
    low: float
    high: float

    @property
    def value(self) -> float:
        """``count / n``."""
        return self.count / self.n

    def as_dict(self) -> dict[str, Any]:
        """``{"rate", "count", "n", "ci95"}``."""
        return {"rate": self.value, "count": self.count, "n": self.n, "ci95": [self.low, self.high]}

    def __str__(self) -> str:
        return f"{self.value:.2f} [{self.low:.2f}, {self.high:.2f}] ({self.count}/{self.n})"


def rate(count: int, n: int) -> Rate:
    """The :class:`Rate` ``count / n`` (Wilson 95 % interval)."""
    lo, hi = wilson_interval(count, n)
    return Rate(count, n, lo, hi)


def _values(values: Iterable[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(v)]


def quartiles(values: Iterable[float | None]) -> tuple[float, float, float] | None:
    """``(q1, median, q3)`` of the finite values (linear interpolation), ``None`` if there are none."""
    v = sorted(_values(values))
    if not v:
        return None

    def q(p: float) -> float:
        pos = p * (len(v) - 1)
        lo = math.floor(pos)
        hi = min(lo + 1, len(v) - 1)
        return v[lo] + (pos - lo) * (v[hi] - v[lo])

    return q(0.25), q(0.5), q(0.75)


def median(values: Iterable[float | None]) -> float | None:
    """Median of the finite values (``None`` if none)."""
    v = _values(values)
    return statistics.median(v) if v else None


def mean(values: Iterable[float | None]) -> float | None:
    """Mean of the finite values (``None`` if none)."""
    v = _values(values)
    return statistics.fmean(v) if v else None


def group(records: Iterable[EpisodeRecord], by: Callable[[EpisodeRecord], Any]) -> dict[Any, list[EpisodeRecord]]:
    """Records by ``by(record)``, in first-seen order."""
    out: dict[Any, list[EpisodeRecord]] = {}
    for r in records:
        out.setdefault(by(r), []).append(r)
    return out


def summarize(records: Sequence[EpisodeRecord]) -> dict[str, Any]:
    """Statistics of a set of episodes (one table row).

    * ``episodes``, ``seeds`` (sorted); per outcome of :data:`~torch_mppi_cbf.experiments.records.OUTCOMES`
      the count (``successes``, ``collisions``, ``deadlocks``, ``timeouts``, ``failures``, ``errors``), and
      for success, collision, deadlock and timeout the rate over all episodes with its Wilson interval
      (``success_rate`` and ``success``: ``{"rate", "count", "n", "ci95"}``, and so on);
    * ``steps_median``, ``steps_q1``, ``steps_q3``: over the successful episodes only (``None`` if none:
      a failed episode's length is not a time to goal);
    * ``min_barrier_worst`` / ``min_barrier_median``, ``min_clearance_worst`` / ``min_clearance_median``:
      min / median over episodes;
    * ``safe_fraction``, ``ess``: means over episodes; ``ms_per_step``, ``solver_ms``: medians over
      episodes of their means per control call (of a whole batch for batched episodes: see
      ``batch_sizes``);
    * ``batch_sizes``: the distinct ``executor["batch_size"]`` values.

    Raises:
        ValueError: for an empty ``records``.
    """
    if not records:
        raise ValueError("records: expected at least one episode record, got none")
    n = len(records)
    counts = {o: sum(r.outcome == o for r in records) for o in OUTCOMES}
    rates = {o: rate(counts[o], n) for o in ("success", "collision", "deadlock", "timeout")}
    q = quartiles(r.steps for r in records if r.success) or (None, None, None)
    hb = [r.min_barrier for r in records]
    hc = [r.min_clearance for r in records]
    worst = lambda v: min(_values(v), default=None)  # noqa: E731
    out: dict[str, Any] = {
        "episodes": n,
        "seeds": sorted(r.seed for r in records),
        "successes": counts["success"], "collisions": counts["collision"], "deadlocks": counts["deadlock"],
        "timeouts": counts["timeout"], "failures": counts["failure"], "errors": counts["error"],
    }  # fmt: skip
    for o, r in rates.items():
        out[f"{o}_rate"] = r.value
        out[o] = r.as_dict()
    out.update({
        "steps_median": q[1], "steps_q1": q[0], "steps_q3": q[2],
        "min_barrier_worst": worst(hb), "min_barrier_median": median(hb),
        "min_clearance_worst": worst(hc), "min_clearance_median": median(hc),
        "safe_fraction": mean(r.safe_fraction for r in records),
        "ms_per_step": median(r.ms_per_step for r in records),
        "solver_ms": median(r.solver_ms for r in records),
        "ess": mean(r.ess for r in records),
        "batch_sizes": sorted({r.batch_size for r in records}),
    })  # fmt: skip
    return out
