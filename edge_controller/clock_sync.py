"""TIMESYNC-based estimate of the vehicle clock against ours.

offset_ns = vehicle clock - edge clock. A reply's tc1 is the vehicle's clock when it received
our request, so with a symmetric link offset = tc1 - (ts1 + t_rx) / 2.

Filter: queueing only ever adds to a round trip, so the samples with the smallest round trips
carry the least error. Like PX4 we reject slow samples, but relative to the smallest round trip
in the recent window (PX4's fixed 10 ms cut would reject every sample on a link with a deliberate
50 ms delay); the estimate is the median offset of the samples kept. What no two-way method can
see is an asymmetric delay: it is split evenly, biasing the offset by half the asymmetry.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from mavlink_bridge.messages import Timesync


@dataclass(frozen=True)
class SyncSample:
    t_edge_ns: int  # our monotonic clock when the reply arrived
    rtt_ns: int
    offset_ns: int


class ClockSync:
    def __init__(
        self, window: int = 32, tolerance_ns: int = 1_000_000, tolerance_frac: float = 0.1
    ) -> None:
        self.tolerance_ns = tolerance_ns  # keep samples within this of the smallest round trip
        self.tolerance_frac = tolerance_frac  # ... or within this fraction of it, if larger
        self._pending: deque[int] = deque(maxlen=64)  # ts1 of requests not yet answered
        self.samples: deque[SyncSample] = deque(maxlen=window)
        # The estimate changes only with a new sample; every state and command maps through it.
        self._offset_ns: int | None = None

    def request(self, now_ns: int) -> Timesync:
        self._pending.append(now_ns)
        return Timesync(tc1_ns=0, ts1_ns=now_ns)

    def on_reply(self, msg: Timesync, t_rx_ns: int) -> SyncSample | None:
        """Take a reply; replies to requests we did not send (or already used) are ignored."""
        if msg.tc1_ns == 0 or msg.ts1_ns not in self._pending:
            return None
        self._pending.remove(msg.ts1_ns)
        rtt = t_rx_ns - msg.ts1_ns
        if rtt < 0:
            return None
        sample = SyncSample(t_rx_ns, rtt, msg.tc1_ns - (msg.ts1_ns + t_rx_ns) // 2)
        self.samples.append(sample)
        self._offset_ns = None
        return sample

    @property
    def synced(self) -> bool:
        return bool(self.samples)

    def kept(self) -> list[SyncSample]:
        """The samples whose round trip is within the tolerance of the smallest recent one."""
        if not self.samples:
            return []
        min_rtt = min(s.rtt_ns for s in self.samples)
        limit = min_rtt + max(self.tolerance_ns, int(self.tolerance_frac * min_rtt))
        return [s for s in self.samples if s.rtt_ns <= limit]

    @property
    def offset_ns(self) -> int:
        if self._offset_ns is None:
            kept = self.kept()
            if not kept:
                raise RuntimeError("no TIMESYNC reply yet")
            offsets = sorted(s.offset_ns for s in kept)
            self._offset_ns = offsets[len(offsets) // 2]
        return self._offset_ns

    def to_vehicle_s(self, t_edge_ns: int) -> float:
        return (t_edge_ns + self.offset_ns) / 1e9

    def to_edge_ns(self, t_vehicle_s: float) -> int:
        return int(t_vehicle_s * 1e9) - self.offset_ns
