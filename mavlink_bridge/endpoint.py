"""A MAVLink endpoint: our typed messages over any `Link`, decoded with per-datagram stamps.

On a link that locks on to a peer (udpin), the endpoint is where a candidate sender is judged:
only a datagram that decodes into a valid MAVLink message (a signed one, when we sign) makes
its sender the peer. It also names a signing mismatch, which otherwise looks like silence.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

from mavlink_bridge.codec import MavCodec
from mavlink_bridge.link import Link, open_link
from mavlink_bridge.messages import DecodeStats, Inbound, Message
from mavlink_bridge.peer import PeerLock, Verdict
from mavlink_bridge.signing import SigningKey

log = logging.getLogger("edgempc.link")

# How long a lockstep wait spins before it blocks: well beyond one process's share of a
# lockstep period and its occasional stalls (a log chunk closed, a garbage collection), after
# which blocking would add a wake-up; short enough that a partner that is stalled for long
# (start-up, pre-flight) costs little CPU.
LOCKSTEP_SPIN_S = 0.02


class MavEndpoint:
    def __init__(
        self, link: Link, system_id: int, component_id: int, signing: SigningKey | None = None
    ) -> None:
        self.link = link
        self.codec = MavCodec(system_id, component_id, signing)
        # Told True before poll blocks and False when it returns: the owner's log writer
        # works while the owner waits (runlog.writer.McapLog.set_idle).
        self.on_wait: Callable[[bool], None] | None = None
        # Called between tries while poll spins; True if it did a piece of work (a log
        # message, some preparation), False if it has none.
        self.on_spin: Callable[[], bool] | None = None
        self._signing_warned: set[str] = set()
        if self.peer_lock is not None:
            self.peer_lock.proof_required = True  # _decode judges the candidates

    @classmethod
    def connect(
        cls, conn: str, system_id: int, component_id: int, signing: SigningKey | None = None
    ) -> MavEndpoint:
        return cls(open_link(conn), system_id, component_id, signing)

    @property
    def stats(self) -> DecodeStats:
        return self.codec.stats

    @property
    def peer_lock(self) -> PeerLock | None:
        return getattr(self.link, "peer_lock", None)

    @property
    def foreign_datagrams(self) -> int:
        """Datagrams dropped for not coming from our peer (udpin); 0 on other links."""
        lock = self.peer_lock
        return lock.foreign if lock is not None else 0

    @property
    def peer_switches(self) -> int:
        lock = self.peer_lock
        return lock.switches if lock is not None else 0

    def signing_problem(self) -> str | None:
        """The signing mismatch that the frames received so far show, in words, or None."""
        bad, ours = self.stats.bad, self.codec.signing is not None
        if bad.get("wrong_key"):
            return f"frames arrive signed with another key ({bad['wrong_key']})"
        if ours and bad.get("unsigned"):
            return f"the peer sends unsigned frames and we require signing ({bad['unsigned']})"
        if not ours and self.stats.signed_unverified:
            return (
                f"the peer signs its frames and we have no signing key"
                f" ({self.stats.signed_unverified})"
            )
        return None

    def send(self, msg: Message) -> bool:
        """Encode and send; False if the transport could not send (counted, never raised)."""
        return self.link.send(self.codec.encode(msg))

    def send_many(self, msgs: Sequence[Message]) -> bool:
        """Several messages in one datagram, as PX4 fills a UDP datagram per cycle: one system
        call here and one wake-up and read at the receiver instead of one per message."""
        return self.link.send(b"".join([self.codec.encode(m) for m in msgs]))

    def poll(self, timeout_s: float, spin_s: float = 0.0, idle: bool = True) -> list[Inbound]:
        """Everything that arrived, waiting up to `timeout_s` for the first datagram.

        With `idle` False the owner is not told it waits (`on_wait`): a wait whose end must be
        punctual, as a log writer given the interpreter meanwhile would hold it up by a switch
        interval or more once the wait is over.

        With `spin_s`, first try without blocking for up to that long, doing `on_spin` work in
        between, then block for the rest. For lockstep, where each process waits for the other
        every period: a process woken from a blocking wait needs a wake-up to run again, a
        sizeable part of a lockstep period per hand-over (`python -m bench.micro`, row
        hand-over, measures both ways).
        """
        # A link whose recv runs the peer instead of waiting (edgempc.inprocess) has nothing
        # to spin for.
        if spin_s > 0.0 and not getattr(self.link, "runs_peer", False):
            end = time.monotonic() + min(spin_s, timeout_s)
            on_spin = self.on_spin
            while True:
                datagrams = self.link.recv(0.0)
                if datagrams:
                    return self._decode(datagrams)
                if on_spin is not None and on_spin():
                    continue
                now = time.monotonic()
                if now >= end:
                    break
            timeout_s = max(0.0, timeout_s - spin_s)
        on_wait = self.on_wait if timeout_s > 0 and idle else None
        if on_wait is not None:
            on_wait(True)
        try:
            datagrams = self.link.recv(timeout_s)
        finally:
            if on_wait is not None:
                on_wait(False)
        return self._decode(datagrams)

    def _decode(self, datagrams: list) -> list[Inbound]:
        decode = self.codec.decode_stream if self.link.is_stream else self.codec.decode_datagram
        lock = self.peer_lock
        out: list[Inbound] = []
        for dg in datagrams:
            source = getattr(dg, "source", None)
            if lock is None or source is None or source == lock.peer:
                out.extend(decode(dg.data, dg.t_rx_ns))
                continue
            # The peer may have been adopted earlier in this batch: ask again.
            verdict = lock.classify(source, dg.t_rx_ns)
            if verdict is Verdict.FOREIGN:
                continue
            got = decode(dg.data, dg.t_rx_ns)
            if verdict is Verdict.CANDIDATE:
                if not self._qualifies(got):
                    lock.refuse()
                    continue
                lock.adopt(source, dg.t_rx_ns)
            out.extend(got)
        if self.stats.bad or self.stats.signed_unverified:
            self._warn_signing()
        return out

    def _qualifies(self, got: list[Inbound]) -> bool:
        """May this datagram's sender become our peer? A valid message, signed if we sign."""
        if self.codec.signing is None:
            return bool(got)
        return any(m.signed for m in got)

    def _warn_signing(self) -> None:
        """Once per reason: a signing mismatch would otherwise only show as a silent peer."""
        bad, ours = self.stats.bad, self.codec.signing is not None
        for reason in ("wrong_key", "unsigned"):
            if bad.get(reason) and reason not in self._signing_warned:
                self._signing_warned.add(reason)
                log.warning(
                    "refusing frames: %s; counted in refused[%r]",
                    self.signing_problem() or reason, reason,
                )  # fmt: skip
        if not ours and self.stats.signed_unverified and "signed" not in self._signing_warned:
            self._signing_warned.add("signed")
            log.warning("%s: signatures are not checked", self.signing_problem())

    def close(self) -> None:
        self.link.close()
