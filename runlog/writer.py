"""MCAP run logs written behind a queue, so the control loop never waits on the disk.

Encoding and writing happen on a writer thread, which shares the interpreter with the control
loop: while it works, the loop runs at about half speed (Python hands the interpreter back and
forth every switch interval). So the writer works while its owner is idle, told by
`set_idle(True)` just before the owner blocks waiting for input and `set_idle(False)` when it
wakes (mavlink_bridge.endpoint.MavEndpoint.poll does both); an owner that stays busy for flush_s
has its queue written anyway, so the lag stays bounded. A spinning owner (lockstep) writes on
its own thread instead (`write_some`). Without the gate a lockstep flight with logging on runs
well below the speed it reaches with logging off.

Messages are encoded with orjson (numpy arrays natively, many times faster than the json module:
`python -m bench.micro`, row log json): less of the interpreter's time taken from the loop. JSON has
no NaN: orjson writes NaN and inf as null (the json module wrote tokens that strict parsers
reject). Nothing we log is meant to be non-finite.

Every message is a JSON object on a JSON-schema channel. `publish_time` is the source's stamp
(the vehicle's sim clock for vehicle data, the edge's monotonic clock for edge data), and
`log_time` is the wall clock (CLOCK_REALTIME) when the message was handed to the logger, so the
two processes' files line up on one time axis. Chunks are closed at least every `flush_s`, so a
process killed mid-flight leaves a file whose complete chunks hold all but the last moments.

An owner of several logs (the edge flying K vehicles) gives them one writer thread, a
`LogGroup`, rather than one each.

A write that fails (a full disk, an I/O error) ends the log, not the flight: the first error is
kept in `error`, one line says so on stderr, the file is closed where it stands (readable up to
its last complete chunk: `runlog.reader` reads a file without its footer) and whatever is logged
afterwards is only counted (`dropped_after_error`). `log()` stays a cheap, non-raising call.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import orjson
from mcap.opcode import Opcode
from mcap.writer import CompressionType

from runlog.mcap_lean import LeanWriter

_STOP = object()
_CHUNK_OPCODE = bytes([Opcode.CHUNK])


def _json_default(obj: Any) -> Any:
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


class _Stream:
    """The file as the mcap writer sees it, noting how many messages had been handed to the
    writer when a chunk last reached the file: the writer writes a chunk (with every message
    handed so far) in one call that starts with its opcode, so after a failure the messages
    handed since are the ones lost with the unfinished chunk. Flushed at once (a call a chunk):
    a buffered file takes the rest of a short write into its buffer, and the error would only
    come with a later write."""

    def __init__(self, fh, log: McapLog) -> None:
        self._fh, self._log = fh, log
        self.handed_on_disk = 0

    def write(self, data: bytes) -> int:
        n = self._fh.write(data)
        self._fh.flush()
        if data[:1] == _CHUNK_OPCODE:
            self.handed_on_disk = self._log._handed
        return n

    def tell(self) -> int:
        return self._fh.tell()

    def flush(self) -> None:
        self._fh.flush()


class McapLog:
    """Thread-safe, non-blocking logger to one MCAP file."""

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, dict[str, str]] | None = None,
        flush_s: float = 0.5,
        max_queue: int = 100_000,
        # Closing a chunk (index, compression) happens on whichever thread writes the message
        # that fills it: a lockstep owner's spin. A close takes longer the bigger the chunk;
        # 64 kB keeps it a small part of a period (`python -m bench.micro`, row chunk).
        chunk_size: int = 64 * 1024,
        group: LogGroup | None = None,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._queue: collections.deque = collections.deque()  # appends are thread-safe
        self._max_queue = max_queue
        # The owner is waiting for input: write now. One for a group (its owner's).
        self._idle = group.idle if group is not None else threading.Event()
        self._finished = threading.Event()  # the summary and footer are written (or failed)
        self._lock = threading.Lock()  # the writer thread or the owner (write_some) writes
        self._next_flush = time.monotonic() + flush_s
        self.dropped = 0  # messages refused because the queue was full
        self.error: str | None = None  # the first write error: nothing is written after it
        self.dropped_after_error = 0  # messages queued or logged after that error
        self.error_log_s: float | None = None  # how much log (wall-clock s) was written before
        self._t_open_ns = time.time_ns()  # wall clock, as log_time: "N s of log" counts from it
        self._last_written_log_ns = self._t_open_ns
        self._flush_s = flush_s
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._closed = False
        self._handed = 0  # messages given to the mcap writer (in a chunk, or on the disk)
        self._fh = self.path.open("wb")  # a folder we cannot create a file in: fail before flying
        self._stream = _Stream(self._fh, self)
        self._writer = LeanWriter(
            self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD
        )
        try:
            self._writer.start(profile="", library="edgempc")
            for name, data in (metadata or {}).items():
                self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})
        except OSError as exc:
            self._fail(exc)
        self._group = group
        if group is not None:
            group.add(self)
        else:
            self._thread = threading.Thread(
                target=self._run, name=f"mcap:{self.path.name}", daemon=True
            )
            self._thread.start()

    def log(
        self, topic: str, payload: dict[str, Any], publish_time_ns: int, schema: dict | None = None
    ) -> None:
        """Queue one message; never blocks or raises (a full queue or a failed writer counts)."""
        if self.error is not None:
            self.dropped_after_error += 1
            return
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

    def write_some(self, until_s: float = 0.0) -> bool:
        """Write queued messages now, on the caller's thread: for an owner with time to spare
        that should not hand the interpreter to the writer thread (a spinning wait). One, and
        more until the queue is empty or time.monotonic() reaches `until_s`. True if it wrote
        any (or flushed)."""
        if self._closed or self.error is not None:  # the thread owns the file until finished
            return False
        if not self._queue and time.monotonic() < self._next_flush:
            return False  # nothing to do: asked of K logs on every turn of a fleet's loop
        wrote = False
        with self._lock:
            while self.error is None:
                if time.monotonic() >= self._next_flush:
                    self._flush()  # here too: a spinning owner may never let the thread run
                elif not self._queue or self._queue[0] is _STOP:
                    break
                else:
                    self._write(self._queue.popleft())
                wrote = True
                if time.monotonic() >= until_s:
                    break
        return wrote

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        self._queue.append(("__metadata__", {k: str(v) for k, v in data.items()}, 0, 0, name))

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, the summary and the footer. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._queue.append(_STOP)
        self._idle.set()
        self._finished.wait(timeout_s)
        if self.error is not None:
            self._say(f"{self.dropped_after_error} messages were not logged after the error")

    # ---- writer thread ------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while self.error is None:
                # Idle owner: write now. Busy for flush_s: write anyway (bounded lag).
                idle = self._idle.wait(timeout=max(0.0, self._next_flush - time.monotonic()))
                if not idle and time.monotonic() < self._next_flush:
                    continue  # the owner flushed meanwhile (write_some): it keeps up itself
                if self._service(idle):
                    return
                if idle and not self._queue:
                    time.sleep(0.005)  # idle and nothing to write: do not spin on the event
        finally:
            self._finished.set()

    def _service(self, idle: bool) -> bool:
        """Write what is queued (while the owner stays idle, if it was), and flush when due.
        True once the log is finished: closed and drained, or failed."""
        queue = self._queue
        while queue and (not idle or self._idle.is_set()) and self.error is None:
            with self._lock:
                item = queue.popleft() if queue else None
                if item is _STOP:
                    self._drain()
                    return True
                if item is not None:
                    self._write(item)
        with self._lock:
            if time.monotonic() >= self._next_flush:
                self._flush()
        return self.error is not None

    def _drain(self) -> None:
        while self._queue and self.error is None:
            item = self._queue.popleft()
            if item is not _STOP:
                self._write(item)
        if self.error is not None:
            return
        try:
            self._writer.finish()
            self._fh.close()
        except OSError as exc:
            self._fail(exc)

    def _write(self, item: tuple) -> None:
        """One message into the file; the first failure ends the log (see the module doc)."""
        if self.error is not None:
            self.dropped_after_error += 1
            return
        try:
            self._write_one(item)
        except OSError as exc:
            self._fail(exc)  # this message is counted there, with its unfinished chunk

    def _fail(self, exc: OSError) -> None:
        """Record the first write error, close the file where it stands, count what is lost.
        Runs on whichever thread wrote (under the lock, or in the constructor)."""
        if self.error is not None:
            return
        full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
        self.error = "disk full" if full else f"write error ({exc.strerror or exc})"
        self.error_log_s = (self._last_written_log_ns - self._t_open_ns) / 1e9
        with contextlib.suppress(OSError):
            self._fh.close()  # flushes what it can; the raw file is closed even if that fails
        # Lost: the unfinished chunk's messages and what is queued; later ones count in log().
        lost = self._handed - self._stream.handed_on_disk
        lost += sum(1 for item in self._queue if item is not _STOP)
        self._queue.clear()
        self.dropped_after_error += lost
        self._say(
            f"{self.error} after {self.error_log_s:.1f} s of log, logging stopped, flight continues"
        )

    def _say(self, text: str) -> None:
        # stderr may itself be on the full disk: a line we cannot print must not stop anything.
        with contextlib.suppress(Exception):
            print(f"{self.path.name}: {text}", file=sys.stderr, flush=True)

    def _write_one(self, item: tuple) -> None:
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
        self._handed += 1
        self._writer.add_message(channel, log_ns, data, max(0, publish_ns), self._seq[topic])
        self._last_written_log_ns = log_ns

    def _flush(self) -> None:
        self._next_flush = time.monotonic() + self._flush_s
        if self.error is not None:
            return
        try:
            self._finalize()
        except OSError as exc:
            self._fail(exc)

    def _finalize(self) -> None:
        # The mcap writer closes a chunk only when it is full; closing it on a timer bounds what
        # a SIGKILL can lose. There is no public call for this, hence the private one.
        finalize = getattr(self._writer, "_Writer__finalize_chunk", None)
        if finalize is not None:
            finalize()
        self._fh.flush()


class LogGroup:
    """One writer thread for several logs of one owner (an edge process flying K vehicles):
    K threads would take turns with the owner's loop K times as often. The owner's idle flag
    is shared: `set_idle` on any member (or on the group) lets the thread write them all."""

    def __init__(self, name: str = "logs") -> None:
        self.idle = threading.Event()
        self._logs: list[McapLog] = []
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._name = name

    def add(self, log: McapLog) -> None:
        with self._lock:
            self._logs.append(log)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
                self._thread.start()

    def set_idle(self, idle: bool) -> None:
        if idle:
            self.idle.set()
        else:
            self.idle.clear()

    def _run(self) -> None:
        while True:
            with self._lock:
                logs = list(self._logs)
            if not logs:
                time.sleep(0.01)  # members come and go (all closed: the thread waits on)
                continue
            next_flush = min(log._next_flush for log in logs)
            idle = self.idle.wait(timeout=max(0.0, next_flush - time.monotonic()))
            for log in logs:
                if log.error is None and not log._service(idle):
                    continue
                log._finished.set()
                with self._lock:
                    self._logs.remove(log)
            if idle and not any(log._queue for log in logs):
                time.sleep(0.005)


class NullLog:
    """Stands in for McapLog when logging is off."""

    dropped = 0
    error = None
    dropped_after_error = 0

    def set_idle(self, idle: bool) -> None:
        pass

    def write_some(self, until_s: float = 0.0) -> bool:
        return False

    def log(self, topic: str, payload: dict[str, Any], publish_time_ns: int, schema=None) -> None:
        pass

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        pass

    def close(self, timeout_s: float = 10.0) -> None:
        pass
