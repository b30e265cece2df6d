"""A window of recent values and its quantiles, for the delays the schedulers expect.

np.median on a 25-value deque costs tens of microseconds (conversion, partition); a fleet asks
several times per vehicle per step. Sorting 25 floats in Python costs about a microsecond, and it
is done once per new value however often the quantiles are read.
"""

from __future__ import annotations

import collections
import math


def quantile(values, q: float) -> float:
    """The q-quantile (0..1) of `values` by linear interpolation between order statistics, as
    numpy's default; NaN when there are none. For the few values a window holds."""
    return sorted_quantile(sorted(values), q)


def sorted_quantile(s: list, q: float) -> float:
    """The same of values already sorted."""
    if not s:
        return math.nan
    pos = q * (len(s) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


class Recent:
    """The last `size` values; quantiles by linear interpolation between order statistics (as
    numpy's default)."""

    def __init__(self, size: int) -> None:
        self._values: collections.deque[float] = collections.deque(maxlen=size)
        self._sorted: list[float] | None = None

    def append(self, value: float) -> None:
        self._values.append(float(value))
        self._sorted = None

    def __len__(self) -> int:
        return len(self._values)

    def quantile(self, q: float) -> float:
        """The q-quantile (0..1) of the values held; NaN when there are none."""
        if self._sorted is None:
            self._sorted = sorted(self._values)
        return sorted_quantile(self._sorted, q)

    def median(self) -> float:
        return self.quantile(0.5)
