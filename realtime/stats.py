"""Statistics of timing samples: a ring with percentiles, summaries, and units for reports.

Samples are in seconds. Reports show microseconds (or milliseconds) rounded to 0.1, with None
for a value that is missing or not finite, so a JSON status never carries NaN or inf.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

_H_LO = 1e-7  # histogram: values <= 0.1 us fall in bin 0
_H_RATIO = 1.02  # 2 % wide bins up to 10 s
_H_LOGR = math.log(_H_RATIO)
_H_BINS = int(math.log(10.0 / _H_LO) / _H_LOGR) + 2


class RingStats:
    """Cheap statistics of a non-negative quantity (seconds, typically).

    The last `size` samples are kept in a preallocated ring (O(1) insert, `values()` for
    analysis of the recent window); percentiles come from an all-time histogram of 2 %-wide
    log-spaced bins (0.1 us .. 10 s), so they cost microseconds whatever the sample count
    and are accurate to about 1 %. `max`, `count` and `mean()` are exact and all-time.
    `size` must be a power of two.
    """

    __slots__ = ("_buf", "_hist", "_mask", "count", "max", "total")

    def __init__(self, size: int = 16384) -> None:
        if size <= 0 or size & (size - 1):
            raise ValueError(f"ring size must be a power of two, got {size}")
        self._buf = np.zeros(size)
        self._hist = np.zeros(_H_BINS, dtype=np.int64)
        self._mask = size - 1
        self.count = 0
        self.max = -math.inf
        self.total = 0.0

    def add(self, x: float) -> None:
        self._buf[self.count & self._mask] = x
        self.count += 1
        self.total += x
        if x > self.max:
            self.max = x
        if x > _H_LO:
            i = int(math.log(x / _H_LO) / _H_LOGR) + 1
            self._hist[i if i < _H_BINS else _H_BINS - 1] += 1
        else:
            self._hist[0] += 1

    def values(self) -> np.ndarray:
        """The samples in the recent window (unordered)."""
        n = min(self.count, self._mask + 1)
        return self._buf[:n]

    def percentiles(self, qs: tuple[float, ...]) -> tuple[float, ...]:
        """All-time percentiles (0-100), to the histogram's resolution; NaN when empty."""
        if self.count == 0:
            return tuple(math.nan for _ in qs)
        cum = np.cumsum(self._hist)
        out = []
        for q in qs:
            i = int(np.searchsorted(cum, q / 100.0 * cum[-1], side="left"))
            v = 0.0 if i == 0 else _H_LO * _H_RATIO ** (i - 0.5)
            out.append(min(v, self.max))
        return tuple(out)

    def mean(self) -> float:
        return self.total / self.count if self.count else math.nan

    def reset(self) -> None:
        self.count = 0
        self.max = -math.inf
        self.total = 0.0
        self._hist[:] = 0


def _finite(x: float, digits: int = 1) -> float | None:
    """Round for reports; None for NaN/inf (JSON-safe)."""
    return round(x, digits) if math.isfinite(x) else None


def to_us(x: float | None) -> float | None:
    """x s in us rounded to 0.1 us; None when x is None, NaN or infinite."""
    return None if x is None or not math.isfinite(x) else round(1e6 * x, 1)


def to_ms(x: float | None) -> float | None:
    """x s in ms rounded to 0.1 ms; None when x is None, NaN or infinite."""
    return None if x is None or not math.isfinite(x) else round(1e3 * x, 1)


def percentile_summary(samples: Sequence[float] | np.ndarray, scale: float = 1.0
                       ) -> dict[str, float | None]:
    """p50, p99, p99.9 and max of `samples` times `scale` (1e6: s to us); None when empty."""
    x = np.asarray(samples, dtype=float)
    if x.size == 0:
        return {"p50": None, "p99": None, "p999": None, "max": None}
    x = x * scale
    p50, p99, p999 = (float(v) for v in np.percentile(x, (50.0, 99.0, 99.9)))
    return {"p50": p50, "p99": p99, "p999": p999, "max": float(np.max(x))}
