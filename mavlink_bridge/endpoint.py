"""A MAVLink endpoint: our typed messages over any `Link`, decoded with per-datagram stamps."""

from __future__ import annotations

from collections.abc import Callable

from mavlink_bridge.codec import MavCodec
from mavlink_bridge.link import Link, open_link
from mavlink_bridge.messages import DecodeStats, Inbound, Message
from mavlink_bridge.signing import SigningKey


class MavEndpoint:
    def __init__(
        self, link: Link, system_id: int, component_id: int, signing: SigningKey | None = None
    ) -> None:
        self.link = link
        self.codec = MavCodec(system_id, component_id, signing)
        # Told True before poll blocks and False when it returns: the owner's log writer
        # works while the owner waits (runlog.writer.McapLog.set_idle).
        self.on_wait: Callable[[bool], None] | None = None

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

    def poll(self, timeout_s: float) -> list[Inbound]:
        """Everything that arrived, waiting up to `timeout_s` for the first datagram."""
        decode = self.codec.decode_stream if self.link.is_stream else self.codec.decode_datagram
        out: list[Inbound] = []
        on_wait = self.on_wait if timeout_s > 0 else None
        if on_wait is not None:
            on_wait(True)
        try:
            datagrams = self.link.recv(timeout_s)
        finally:
            if on_wait is not None:
                on_wait(False)
        for dg in datagrams:
            out.extend(decode(dg.data, dg.t_rx_ns))
        return out

    def close(self) -> None:
        self.link.close()
