"""The seeded fault model: what happens to each datagram, decided from its direction's random
stream, and the counters. Pure: no clock, no thread, no socket; `faulty_link` (real time) and
`simulated_link` (lockstep, sim time) drive it.

Model, per direction, applied to each datagram in this order:

1. blackout: dropped if its send time (downlink) or arrival stamp (uplink) lies in a window
   ``[origin + start, origin + start + length)``; no windows apply until `set_origin` is called.
2. burst loss (Gilbert-Elliott): a good/bad Markov chain stepped once per datagram offered; the
   datagram is lost with the current state's loss probability, then the chain moves. Mean bad
   run = 1 / p_bad_to_good datagrams; stationary loss = pi_bad*loss_bad + pi_good*loss_good
   with pi_bad = p_good_to_bad / (p_good_to_bad + p_bad_to_good).
3. independent loss with probability `loss`.
4. corruption: one byte, chosen uniformly, XORed with a non-zero value (so it always changes).
5. delay: ``delay_ms + jitter``. Jitter is ``uniform`` U(-j, +j) (the default, and what
   command-line flags should map onto; the total is clipped at 0) or ``normal`` N(0, j)
   truncated (by inverse CDF, not clipping) so the total is >= 0. With ``preserve_order`` (the
   default) a datagram is never due before the one offered just before it, as in a single FIFO
   queue, so jitter alone does not reorder; the delays are then no longer exactly the jitter
   distribution when datagrams are closer together than the jitter spread.
6. reorder: with probability `reorder` the datagram is held an extra `reorder_ms` after its FIFO
   slot, so later ones overtake it (it does not hold back those behind it).
7. duplication: with probability `duplicate` a second, identical copy is due right after it.

Every datagram offered draws the same number of random values from its direction's generator
(seeded from ``(seed, direction)``), so the same seed and the same datagram sequence give the
same decisions, and the uplink and downlink streams are independent.

Counters (`.counters.uplink` / `.downlink` of either link): ``sent`` = datagrams offered;
``delivered`` = copies handed on (to the inner link's send, or returned by `recv`), duplicates
included, so once nothing is held ``delivered = sent - dropped_* + duplicated``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np

from mavlink_bridge.fault_settings import DirectionFaults

NS_PER_MS = 1_000_000
NS_PER_S = 1_000_000_000
# Uniform draws per datagram: burst loss, burst step, loss, jitter, reorder, duplicate,
# corrupt?, corrupt position, corrupt XOR value.
_DRAWS = 9
_STD_NORMAL = NormalDist()


@dataclass
class FaultCounters:
    sent: int = 0
    delivered: int = 0
    dropped_loss: int = 0
    dropped_burst: int = 0
    dropped_blackout: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0

    @property
    def dropped(self) -> int:
        return self.dropped_loss + self.dropped_burst + self.dropped_blackout


@dataclass
class LinkCounters:
    uplink: FaultCounters = field(default_factory=FaultCounters)
    downlink: FaultCounters = field(default_factory=FaultCounters)


class FaultDirection:
    """One direction's random stream, burst-chain state, FIFO horizon and counters."""

    def __init__(self, faults: DirectionFaults, seed: int, index: int, counters: FaultCounters):
        self.faults = faults
        self.rng = np.random.default_rng([seed, index])
        self.counters = counters
        self.bad = False  # Gilbert-Elliott state; starts good
        self.last_due_ns = -(1 << 62)

    def admit(
        self, data: bytes, t_ns: int, blacked_out: bool, extra_ns: int = 0
    ) -> list[tuple[int, bytes]]:
        """(due_ns, bytes) for each copy to deliver; [] if dropped."""
        f, c = self.faults, self.counters
        c.sent += 1
        if not f.enabled:
            if blacked_out:
                c.dropped_blackout += 1
                return []
            return [(t_ns + extra_ns, data)]
        u = self.rng.random(_DRAWS)
        burst_lost = False
        if f.burst is not None:
            g = f.burst
            burst_lost = bool(u[0] < (g.loss_bad if self.bad else g.loss_good))
            self.bad = bool(u[1] >= g.p_bad_to_good) if self.bad else bool(u[1] < g.p_good_to_bad)
        if blacked_out:
            c.dropped_blackout += 1
            return []
        if burst_lost:
            c.dropped_burst += 1
            return []
        if u[2] < f.loss:
            c.dropped_loss += 1
            return []
        if u[6] < f.corrupt and data:
            buf = bytearray(data)
            buf[int(u[7] * len(buf))] ^= 1 + int(u[8] * 255)
            data = bytes(buf)
            c.corrupted += 1
        due = t_ns + extra_ns + round(self._delay_ms(u[3]) * NS_PER_MS)
        if f.preserve_order:
            due = max(due, self.last_due_ns)
            self.last_due_ns = due
        if u[4] < f.reorder:
            due += round(f.reorder_ms * NS_PER_MS)
            c.reordered += 1
        if u[5] < f.duplicate:
            c.duplicated += 1
            return [(due, data), (due, data)]
        return [(due, data)]

    def _delay_ms(self, u: float) -> float:
        f = self.faults
        if f.jitter_ms <= 0:
            return f.delay_ms
        if f.jitter_dist == "uniform":
            return max(0.0, f.delay_ms + f.jitter_ms * (2.0 * u - 1.0))
        lo = _STD_NORMAL.cdf(-f.delay_ms / f.jitter_ms)  # truncate so the total is >= 0
        p = min(max(lo + u * (1.0 - lo), 1e-12), 1.0 - 1e-12)
        return max(0.0, f.delay_ms + f.jitter_ms * _STD_NORMAL.inv_cdf(p))
