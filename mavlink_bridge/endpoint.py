"""A MAVLink endpoint: our typed messages over any `Link`, decoded with per-datagram stamps."""

from __future__ import annotations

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
        for dg in self.link.recv(timeout_s):
            out.extend(decode(dg.data, dg.t_rx_ns))
        return out

    def close(self) -> None:
        self.link.close()
