"""TIMESYNC-based estimate of the vehicle clock against ours.

offset_ns = vehicle clock - edge clock. A reply's tc1 is the vehicle's clock when it received
our request, so with a symmetric link offset = tc1 - (ts1 + t_rx) / 2.

Filter: queueing only ever adds to a round trip, so the samples with the smallest round trips
carry the least error. Like PX4 we reject slow samples, but relative to the smallest round trip
in the recent window (PX4's fixed 10 ms cut would reject every sample on a link with a deliberate
50 ms delay); the estimate is the median offset of the samples kept. What no two-way method can
see is an asymmetric delay: it is split evenly, biasing the offset by half the asymmetry.

Where both hosts' wall clocks (CLOCK_REALTIME) are disciplined to one time (PTP, NTP), source
"disciplined" takes the offset from one-way stamps instead: the vehicle's SYSTEM_TIME says the
wall time at an exact vehicle time, and our own wall-minus-monotonic maps that wall time onto
our clock, with no assumption on how long the message took. TIMESYNC still runs then, for the
round trip. Its error is the two wall clocks' disagreement (PTP: microseconds; NTP: about a
millisecond on a LAN), not half the link's asymmetry.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from mavlink_bridge.messages import SystemTime, Timesync

CLOCK_SOURCES = ("timesync", "disciplined")


@dataclass(frozen=True)
class SyncSample:
    t_edge_ns: int  # our monotonic clock when the reply arrived
    rtt_ns: int
    offset_ns: int


def disciplined_offset_ns(msg: SystemTime, wall_minus_mono_ns: int) -> int:
    """vehicle clock - edge clock from one SYSTEM_TIME: the vehicle was at time_boot_ms when
    the shared wall clock read time_unix_usec; our monotonic clock read that wall time less
    `wall_minus_mono_ns` (our CLOCK_REALTIME - CLOCK_MONOTONIC)."""
    return msg.time_boot_ms * 1_000_000 - (msg.time_unix_usec * 1_000 - wall_minus_mono_ns)


class ClockSync:
    def __init__(
        self,
        window: int = 32,
        tolerance_ns: int = 1_000_000,
        tolerance_frac: float = 0.1,
        source: str = "timesync",
    ) -> None:
        if source not in CLOCK_SOURCES:
            raise ValueError(f"clock source must be one of {list(CLOCK_SOURCES)}, got {source!r}")
        self.source = source
        # The latest one-way offset (source "disciplined"): exact to the stamps' microsecond,
        # so no filter; it follows a slip of the vehicle's clock at the next SYSTEM_TIME.
        self.disciplined_ns: int | None = None
        self.tolerance_ns = tolerance_ns  # keep samples within this of the smallest round trip
        self.tolerance_frac = tolerance_frac  # ... or within this fraction of it, if larger
        self._pending: deque[int] = deque(maxlen=64)  # ts1 of requests not yet answered
        self.samples: deque[SyncSample] = deque(maxlen=window)
        # The estimate changes only with a new sample; every state and command maps through it,
        # and every step asks for the kept samples' smallest round trip.
        self._offset_ns: int | None = None
        self._kept: list[SyncSample] | None = None
        self._min_rtt_ns: int | None = None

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
        self._offset_ns = self._kept = None
        return sample

    def on_system_time(self, msg: SystemTime, wall_minus_mono_ns: int) -> int | None:
        """Take the vehicle's SYSTEM_TIME; its offset, or None if the vehicle's wall clock is
        unset (time_unix_usec 0, as PX4 sends before GPS or NTP time)."""
        if msg.time_unix_usec <= 0:
            return None
        offset = disciplined_offset_ns(msg, wall_minus_mono_ns)
        self.disciplined_ns = offset
        if self.source == "disciplined":
            self._offset_ns = None
        return offset

    @property
    def synced(self) -> bool:
        if self.source == "disciplined":
            return self.disciplined_ns is not None and bool(self.samples)
        return bool(self.samples)

    def kept(self) -> list[SyncSample]:
        """The samples whose round trip is within the tolerance of the smallest recent one."""
        if self._kept is None:
            if not self.samples:
                return []
            self._min_rtt_ns = min_rtt = min(s.rtt_ns for s in self.samples)
            limit = min_rtt + max(self.tolerance_ns, int(self.tolerance_frac * min_rtt))
            self._kept = [s for s in self.samples if s.rtt_ns <= limit]
        return list(self._kept)

    def min_rtt_ns(self) -> int | None:
        """The smallest recent round trip (None before the first sample)."""
        if self._kept is None:
            self.kept()
        return self._min_rtt_ns

    @property
    def offset_ns(self) -> int:
        if self._offset_ns is None and self.source == "disciplined":
            if self.disciplined_ns is None:
                raise RuntimeError("no SYSTEM_TIME yet")
            self._offset_ns = self.disciplined_ns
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
