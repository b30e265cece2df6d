"""TIMESYNC-based estimate of the vehicle clock against ours (minimal: min-RTT sample).

offset_ns = vehicle clock - edge clock. A reply's tc1 is the vehicle's clock when it received
our request, so with a symmetric link offset = tc1 - (ts1 + t_rx) / 2. The sample with the
smallest round trip in the recent window has the least queueing in it, hence the estimate.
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
    def __init__(self, window: int = 32) -> None:
        self._pending: deque[int] = deque(maxlen=64)  # ts1 of requests not yet answered
        self.samples: deque[SyncSample] = deque(maxlen=window)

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
        return sample

    @property
    def synced(self) -> bool:
        return bool(self.samples)

    @property
    def offset_ns(self) -> int:
        if not self.samples:
            raise RuntimeError("no TIMESYNC reply yet")
        return min(self.samples, key=lambda s: s.rtt_ns).offset_ns

    def to_vehicle_s(self, t_edge_ns: int) -> float:
        return (t_edge_ns + self.offset_ns) / 1e9

    def to_edge_ns(self, t_vehicle_s: float) -> int:
        return int(t_vehicle_s * 1e9) - self.offset_ns
