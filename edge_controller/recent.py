"""A window of recent values and its quantiles, for the delays the schedulers expect.

np.median on a 25-value deque costs tens of microseconds (conversion, partition); a fleet asks
several times per vehicle per step. Sorting 25 floats in Python costs about a microsecond, and it
is done once per new value however often the quantiles are read.
"""

from __future__ import annotations

import collections
import math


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
        if not self._values:
            return math.nan
        if self._sorted is None:
            self._sorted = sorted(self._values)
        s = self._sorted
        pos = q * (len(s) - 1)
        lo = int(pos)
        hi = min(lo + 1, len(s) - 1)
        return s[lo] + (s[hi] - s[lo]) * (pos - lo)

    def median(self) -> float:
        return self.quantile(0.5)
