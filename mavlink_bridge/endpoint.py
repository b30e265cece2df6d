"""A MAVLink endpoint: our typed messages over any `Link`, decoded with per-datagram stamps."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from mavlink_bridge.codec import MavCodec
from mavlink_bridge.link import Link, open_link
from mavlink_bridge.messages import DecodeStats, Inbound, Message
from mavlink_bridge.signing import SigningKey

# How long a lockstep wait spins before it blocks: well beyond one process's share of a
# lockstep period (~1 ms) and its occasional stalls (a log chunk closed, a garbage collection:
# a few ms), after which blocking would add a wake-up; short enough that a partner that is
# stalled for long (start-up, pre-flight) costs little CPU.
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

    @classmethod
    def connect(
        cls, conn: str, system_id: int, component_id: int, signing: SigningKey | None = None
    ) -> MavEndpoint:
        return cls(open_link(conn), system_id, component_id, signing)

    @property
    def stats(self) -> DecodeStats:
        return self.codec.stats

    def send(self, msg: Message) -> bool:
        """Encode and send; False if the transport could not send (counted, never raised)."""
        return self.link.send(self.codec.encode(msg))

    def send_many(self, msgs: Sequence[Message]) -> bool:
        """Several messages in one datagram, as PX4 fills a UDP datagram per cycle: one system
        call here and one wake-up and read at the receiver instead of one per message."""
        return self.link.send(b"".join([self.codec.encode(m) for m in msgs]))

    def poll(self, timeout_s: float, spin_s: float = 0.0) -> list[Inbound]:
        """Everything that arrived, waiting up to `timeout_s` for the first datagram.

        With `spin_s`, first try without blocking for up to that long, doing `on_spin` work in
        between, then block for the rest. For lockstep, where each process waits for the other
        for about a millisecond: a process woken from a blocking wait on this VM takes
        ~100-200 us to run again, 10-20 % of a lockstep period per hand-over
        (`python -m bench.micro` measures the hand-over both ways).
        """
        if spin_s > 0.0:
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
        on_wait = self.on_wait if timeout_s > 0 else None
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
        out: list[Inbound] = []
        for dg in datagrams:
            out.extend(decode(dg.data, dg.t_rx_ns))
        return out

    def close(self) -> None:
        self.link.close()
