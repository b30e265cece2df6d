"""Which address a listening (udpin) link talks to: the rule, with no socket and no clock.

A udpin link replies to its peer. Following the source of every datagram (pymavlink's way) lets
any sender on the network redirect the commands, so the peer is locked: the first sender whose
datagram decodes into a valid (signed, when signing is on) MAVLink message, or a configured
address. Datagrams from anyone else are dropped before decoding and counted. A new peer is taken
only after the old one was silent for `silence_s`, and again only on a valid datagram; a
configured peer is never replaced.

Every time here is a datagram's receive stamp on CLOCK_MONOTONIC, in nanoseconds, passed in by
the caller: the rule itself reads no clock.
"""

from __future__ import annotations

import enum
import logging

log = logging.getLogger("edgempc.link")

Address = tuple[str, int]

# A vehicle streams telemetry at tens of Hz and the edge commands at its control rate: two
# seconds without a datagram means the peer is gone (restarted, moved), not a late packet.
PEER_SILENCE_S = 2.0


class Verdict(enum.Enum):
    PEER = "peer"  # from the locked peer: decode it
    CANDIDATE = "candidate"  # no peer yet, or the peer went silent: decode, then adopt or refuse
    FOREIGN = "foreign"  # from someone else while the peer is live: drop, undecoded


class PeerLock:
    def __init__(self, configured: Address | None = None, silence_s: float = PEER_SILENCE_S):
        self.peer: Address | None = configured
        self.fixed = configured is not None  # a configured peer is never replaced
        self.silence_ns = round(silence_s * 1e9)
        # Set by whoever can judge a datagram (mavlink_bridge.endpoint, which decodes): then a
        # candidate must prove itself. A bare link, which cannot, takes the first sender.
        self.proof_required = False
        self._last_heard_ns: int | None = None  # the peer's last datagram (CLOCK_MONOTONIC)
        self.foreign = 0  # datagrams dropped for coming from another address
        self.switches = 0  # times the peer changed after the first lock

    def classify(self, source: Address, t_rx_ns: int) -> Verdict:
        """What to do with a datagram from `source` received at `t_rx_ns`; counts the foreign."""
        if source == self.peer:
            self._last_heard_ns = t_rx_ns
            return Verdict.PEER
        if self._open_to_others(t_rx_ns):
            return Verdict.CANDIDATE
        self.foreign += 1
        return Verdict.FOREIGN

    def _open_to_others(self, t_rx_ns: int) -> bool:
        if self.peer is None:
            return True
        if self.fixed:
            return False
        last = self._last_heard_ns  # set with every adopted peer
        return last is None or t_rx_ns - last >= self.silence_ns

    def adopt(self, source: Address, t_rx_ns: int) -> None:
        """A candidate's datagram (classify said CANDIDATE) proved valid: lock on to its sender."""
        if self.fixed:  # never replaced, whatever the caller thinks
            self.foreign += 1
            return
        old, self.peer, self._last_heard_ns = self.peer, source, t_rx_ns
        if old is not None:
            self.switches += 1
            log.warning(
                "udpin peer changed from %s:%d to %s:%d (the old peer was silent for %.1f s or"
                " more; switch %d)",
                *old, *source, self.silence_ns / 1e9, self.switches,
            )  # fmt: skip

    def refuse(self) -> None:
        """A candidate's datagram held no valid (signed) message: dropped, counted foreign."""
        self.foreign += 1
