"""The link fault model sampled in simulated time, for lockstep runs: `SimulatedLink`."""

from __future__ import annotations

from mavlink_bridge.fault_model import NS_PER_S, FaultDirection, LinkCounters
from mavlink_bridge.fault_settings import LinkFaults


class SimulatedLink:
    """The same link model, sampled in simulated time for lockstep runs: no sockets, no thread.

    Each call is one datagram through one direction; the answer is its delay in seconds, or
    None if the model loses it (loss, burst, blackout). Blackout and spike windows count from
    `origin_s` on the caller's (sim) clock. Same seed and same call sequence, same answers.
    """

    def __init__(self, faults: LinkFaults, origin_s: float = 0.0) -> None:
        self.faults = faults
        self.origin_s = origin_s
        self.counters = LinkCounters()
        self._up = FaultDirection(faults.uplink, faults.seed, 1, self.counters.uplink)
        self._down = FaultDirection(faults.downlink, faults.seed, 2, self.counters.downlink)

    def _in(self, t_s: float, start: float, length: float) -> bool:
        return self.origin_s + start <= t_s < self.origin_s + start + length

    def _blacked_out(self, t_s: float) -> bool:
        return any(self._in(t_s, start, length) for start, length in self.faults.blackouts_s)

    def _delay(self, direction: FaultDirection, t_s: float, extra_s: float = 0.0) -> float | None:
        t_ns = round(t_s * NS_PER_S)
        copies = direction.admit(b"", t_ns, self._blacked_out(t_s), round(extra_s * NS_PER_S))
        if not copies:
            return None
        return (copies[0][0] - t_ns) / NS_PER_S  # a duplicate changes nothing in lockstep

    def uplink_delay_s(self, t_s: float) -> float | None:
        return self._delay(self._up, t_s)

    def downlink_delay_s(self, t_s: float) -> float | None:
        extra_ms = sum(e for s, n, e in self.faults.spikes_s if self._in(t_s, s, n))
        return self._delay(self._down, t_s, extra_ms / 1000.0)

    def expected_delays_s(self) -> tuple[float, float]:
        """(uplink, downlink) mean delays, for an edge that expects them."""
        return self.faults.uplink.delay_ms / 1000.0, self.faults.downlink.delay_ms / 1000.0
