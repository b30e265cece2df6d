"""MCAP run logs written behind a queue, so the control loop never waits on the disk.

Encoding and writing happen on a writer thread, which shares the interpreter with the control
loop: while it works, the loop runs at about half speed (Python hands the interpreter back and
forth every switch interval). So the writer works while its owner is idle, told by
`set_idle(True)` just before the owner blocks waiting for input and `set_idle(False)` when it
wakes (mavlink_bridge.endpoint.MavEndpoint.poll does both); an owner that stays busy for flush_s
has its queue written anyway, so the lag stays bounded. A spinning owner (lockstep) writes on
its own thread instead (`write_some`). Before the gate a lockstep flight ran at ~60 % of the
speed it reached with logging switched off.

Messages are encoded with orjson (numpy arrays natively, ~10x faster than the json module;
`python -m bench.micro`): less of the interpreter's time taken from the control loop. JSON has
no NaN: orjson writes NaN and inf as null (the json module wrote tokens that strict parsers
reject). Nothing we log is meant to be non-finite.

Every message is a JSON object on a JSON-schema channel. `publish_time` is the source's stamp
(the vehicle's sim clock for vehicle data, the edge's monotonic clock for edge data), and
`log_time` is the wall clock (CLOCK_REALTIME) when the message was handed to the logger, so the
two processes' files line up on one time axis. Chunks are closed at least every `flush_s`, so a
process killed mid-flight leaves a file whose complete chunks hold all but the last moments.
"""

from __future__ import annotations

import collections
import json
import threading
import time
from pathlib import Path
from typing import Any

import orjson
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
        # Closing a chunk (index, compression) happens on whichever thread writes the message
        # that fills it: a lockstep owner's spin. 64 kB: 0.13 ms a close, 256 kB: 0.42 ms
        # (bench.micro; ~1.5 ms seen in lockstep flights).
        chunk_size: int = 64 * 1024,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._queue: collections.deque = collections.deque()  # appends are thread-safe
        self._max_queue = max_queue
        self._idle = threading.Event()  # the owner is waiting for input: write now
        self._lock = threading.Lock()  # the writer thread or the owner (write_some) writes
        self._next_flush = time.monotonic() + flush_s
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
        if len(self._queue) >= self._max_queue:
            self.dropped += 1
            return
        self._queue.append((topic, payload, int(publish_time_ns), time.time_ns(), schema))

    def set_idle(self, idle: bool) -> None:
        """The owner is about to wait for input (True) or has work again (False)."""
        if idle:
            self._idle.set()
        else:
            self._idle.clear()

    def write_some(self) -> bool:
        """Write one queued message now, on the caller's thread: for an owner with time to
        spare that should not hand the interpreter to the writer thread (a spinning wait).
        True if it wrote one."""
        if self._closed:  # the writer thread owns the file until it is finished
            return False
        with self._lock:
            if time.monotonic() >= self._next_flush:
                self._flush()  # here too: a spinning owner may never let the thread run
                return True
            if not self._queue or self._queue[0] is _STOP:
                return False
            self._write(self._queue.popleft())
        return True

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        self._queue.append(("__metadata__", {k: str(v) for k, v in data.items()}, 0, 0, name))

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, the summary and the footer. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._queue.append(_STOP)
        self._idle.set()
        self._thread.join(timeout_s)

    # ---- writer thread ------------------------------------------------------------------
    def _run(self) -> None:
        queue = self._queue
        while True:
            # Idle owner: write now. Busy for flush_s: write anyway, so the lag stays bounded.
            idle = self._idle.wait(timeout=max(0.0, self._next_flush - time.monotonic()))
            if not idle and time.monotonic() < self._next_flush:
                continue  # the owner flushed meanwhile (write_some): it keeps up by itself
            while queue and (not idle or self._idle.is_set()):
                with self._lock:
                    item = queue.popleft() if queue else None
                    if item is _STOP:
                        self._drain()
                        return
                    if item is not None:
                        self._write(item)
            with self._lock:
                if time.monotonic() >= self._next_flush:
                    self._flush()
            if idle and not queue:
                time.sleep(0.005)  # idle and nothing to write: do not spin on the event

    def _drain(self) -> None:
        while self._queue:
            item = self._queue.popleft()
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
        data = orjson.dumps(payload, default=_json_default, option=orjson.OPT_SERIALIZE_NUMPY)
        self._writer.add_message(channel, log_ns, data, max(0, publish_ns), self._seq[topic])

    def _flush(self) -> None:
        self._next_flush = time.monotonic() + self._flush_s
        # The mcap writer closes a chunk only when it is full; closing it on a timer bounds what
        # a SIGKILL can lose. There is no public call for this, hence the private one.
        finalize = getattr(self._writer, "_Writer__finalize_chunk", None)
        if finalize is not None:
            finalize()
        self._fh.flush()


class NullLog:
    """Stands in for McapLog when logging is off."""

    dropped = 0

    def set_idle(self, idle: bool) -> None:
        pass

    def write_some(self) -> bool:
        return False

    def log(self, topic: str, payload: dict[str, Any], publish_time_ns: int, schema=None) -> None:
        pass

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        pass

    def close(self, timeout_s: float = 10.0) -> None:
        pass
