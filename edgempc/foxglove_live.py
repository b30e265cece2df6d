"""`--foxglove PORT`: the run's poses served live to Foxglove over its WebSocket protocol
(foxglove-sdk), on the same channels, schemas and frames as the MCAP logs: the edge's estimate
(/edge/pose) and reference (/edge/reference) in "model", the true pose (/vehicle/pose) in "ned",
and the frame tree (/tf) that puts them in one "world". Open Foxglove, connect to
ws://HOST:PORT, and its 3-D panel shows the flight as it happens.

A log sink in front of the run's own (McapLog or none): every record goes to it unchanged, and
those of the live topics also to the server, whose clients each have a bounded queue (the SDK
drops for a slow client rather than block the caller), so the control path never waits on one.
"""

from __future__ import annotations

from typing import Any

LIVE_TOPICS = ("/edge/pose", "/edge/reference", "/vehicle/pose", "/tf")
DEFAULT_PORT = 8765


class LiveServer:
    """One foxglove-sdk WebSocket server on loopback (or `host`), and its channels."""

    def __init__(self, port: int, host: str = "127.0.0.1", name: str = "edgempc") -> None:
        import foxglove

        self._foxglove = foxglove
        self.server = foxglove.start_server(name=name, host=host, port=port)
        self.port = self.server.port
        self._channels: dict[str, Any] = {}

    def publish(self, topic: str, payload: dict, schema: dict | None, t_ns: int) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._foxglove.Channel(topic, schema=schema)
        ch.log(payload, log_time=max(0, int(t_ns)))

    def stop(self) -> None:
        self.server.stop()


class LiveLog:
    """A log sink that also serves the live topics (the rest of the sink's API passes through)."""

    def __init__(self, sink: Any, server: LiveServer) -> None:
        from runlog.writer import NullLog

        self._sink = sink if sink is not None else NullLog()
        self.live = server

    def log(
        self, topic: str, payload: dict[str, Any], publish_time_ns: int, schema: Any = None
    ) -> None:
        self._sink.log(topic, payload, publish_time_ns, schema)
        if topic in LIVE_TOPICS:
            self.live.publish(topic, payload, schema, publish_time_ns)

    def close(self) -> None:
        self._sink.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sink, name)


def serving(sink: Any, port: int | None) -> Any:
    """`sink` behind a live server on `port` (None: no server, the sink itself)."""
    if port is None:
        return sink
    server = LiveServer(port)
    import sys

    print(f"foxglove: serving live on ws://127.0.0.1:{server.port}", file=sys.stderr, flush=True)
    return LiveLog(sink, server)
