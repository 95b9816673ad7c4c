"""Loop statistics kept while running: log-binned latency histograms, one increment per tick.

``LatencyHistogram`` bins values on a log scale (16 bins per octave from 0.25 us), so p50,
p99 and max of millions of ticks cost one increment per tick and answer within 4.5%. The
exact distributions come afterwards from the per-tick record.
"""

from __future__ import annotations

import math

import numpy as np

_BINS_PER_OCTAVE = 16
_MIN_US = 0.25
_NBINS = 16 * 28  # up to ~67 s


class LatencyHistogram:
    """Log-binned histogram of non-negative microsecond values with exact max and count."""

    def __init__(self):
        self.counts = np.zeros(_NBINS + 1, dtype=np.int64)
        self.n = 0
        self.max = 0.0

    def add(self, us: float) -> None:
        if us > self.max:
            self.max = us
        self.n += 1
        if us <= _MIN_US:
            self.counts[0] += 1
            return
        i = int(_BINS_PER_OCTAVE * math.log2(us / _MIN_US)) + 1
        self.counts[i if i < _NBINS else _NBINS] += 1

    def percentile(self, q: float) -> float:
        """Upper edge of the bin holding the q-th percentile (us); 0 when empty."""
        if self.n == 0:
            return 0.0
        target = q / 100.0 * self.n
        c = np.cumsum(self.counts)
        i = int(np.searchsorted(c, target))
        if i == 0:
            return _MIN_US
        return min(_MIN_US * 2.0 ** (i / _BINS_PER_OCTAVE), self.max)

    def summary(self) -> dict:
        return {"p50": self.percentile(50), "p99": self.percentile(99), "max": self.max, "n": self.n}


class LoopHistograms:
    """The period and wake-up latency histograms the loop feeds every tick."""

    def __init__(self):
        self.period = LatencyHistogram()
        self.wake = LatencyHistogram()

    def add(self, period_us: float, late_us: float) -> None:
        if period_us > 0.0:
            self.period.add(period_us)
        self.wake.add(late_us if late_us > 0.0 else 0.0)
