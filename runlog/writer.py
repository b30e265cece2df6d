"""MCAP run logs written behind a queue, so the control loop never waits on the disk.

Every message is a JSON object on a JSON-schema channel. `publish_time` is the source's stamp
(the vehicle's sim clock for vehicle data, the edge's monotonic clock for edge data), and
`log_time` is the wall clock (CLOCK_REALTIME) when the message was handed to the logger, so the
two processes' files line up on one time axis. Chunks are closed at least every `flush_s`, so a
process killed mid-flight leaves a file whose complete chunks hold all but the last moments.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

_STOP = object()


def _json_default(obj: Any) -> Any:
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


class McapLog:
    """Thread-safe, non-blocking logger to one MCAP file."""

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, dict[str, str]] | None = None,
        flush_s: float = 0.5,
        max_queue: int = 100_000,
        chunk_size: int = 256 * 1024,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self.dropped = 0
        self._flush_s = flush_s
        self._fh = self.path.open("wb")
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="edgempc")
        for name, data in (metadata or {}).items():
            self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._closed = False
        self._thread = threading.Thread(
            target=self._run, name=f"mcap:{self.path.name}", daemon=True
        )
        self._thread.start()

    def log(
        self, topic: str, payload: dict[str, Any], publish_time_ns: int, schema: dict | None = None
    ) -> None:
        """Queue one message; never blocks (a full queue drops and counts)."""
        if self._closed:
            return
        try:
            self._queue.put_nowait((topic, payload, int(publish_time_ns), time.time_ns(), schema))
        except queue.Full:
            self.dropped += 1

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        self._queue.put(("__metadata__", {k: str(v) for k, v in data.items()}, 0, 0, name))

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, the summary and the footer. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join(timeout_s)

    # ---- writer thread ------------------------------------------------------------------
    def _run(self) -> None:
        next_flush = time.monotonic() + self._flush_s
        while True:
            timeout = max(0.0, next_flush - time.monotonic())
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is _STOP:
                break
            if item is not None:
                self._write(item)
            if time.monotonic() >= next_flush:
                self._flush()
                next_flush = time.monotonic() + self._flush_s
        while True:  # drain
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP:
                self._write(item)
        self._writer.finish()
        self._fh.close()

    def _write(self, item: tuple) -> None:
        topic, payload, publish_ns, log_ns, schema = item
        if topic == "__metadata__":
            self._writer.add_metadata(schema, payload)
            return
        channel = self._channels.get(topic)
        if channel is None:
            schema_doc = schema or {"type": "object"}
            schema_id = self._writer.register_schema(
                name=schema_doc.get("title") or topic.strip("/").replace("/", "."),
                encoding="jsonschema",
                data=json.dumps(schema_doc).encode(),
            )
            channel = self._writer.register_channel(topic, "json", schema_id)
            self._channels[topic] = channel
            self._seq[topic] = 0
        self._seq[topic] += 1
        data = json.dumps(payload, default=_json_default, allow_nan=True).encode()
        self._writer.add_message(channel, log_ns, data, max(0, publish_ns), self._seq[topic])

    def _flush(self) -> None:
        # The mcap writer closes a chunk only when it is full; closing it on a timer bounds what
        # a SIGKILL can lose. There is no public call for this, hence the private one.
        finalize = getattr(self._writer, "_Writer__finalize_chunk", None)
        if finalize is not None:
            finalize()
        self._fh.flush()


class NullLog:
    """Stands in for McapLog when logging is off."""

    dropped = 0

    def log(self, topic: str, payload: dict[str, Any], publish_time_ns: int, schema=None) -> None:
        pass

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        pass

    def close(self, timeout_s: float = 10.0) -> None:
        pass
