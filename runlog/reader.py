"""Read our MCAP run logs back, also when the writer was killed and the file ends mid-chunk."""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Message, Metadata
from mcap.stream_reader import StreamReader, get_chunk_data_stream

_MAGIC = b"\x89MCAP0\r\n"


class LogError(ValueError):
    """A run log that is missing, foreign or unusable; the message names what is wrong."""


@dataclass
class RunLog:
    path: Path
    messages: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False  # the file ended before its footer (writer killed)
    # Why, when truncated: "no summary section" (it ends between records), "ends mid-record",
    # or "summary section cut short" (all data is there, the index at the end is not).
    truncation: str = ""

    def topic(self, name: str) -> list[dict[str, Any]]:
        return self.messages.get(name, [])

    @property
    def message_count(self) -> int:
        return sum(len(v) for v in self.messages.values())

    def truncation_warning(self, doing: str) -> str:
        """One line for stderr, e.g. doing="replaying"; "" when the file is whole."""
        if not self.truncated:
            return ""
        return (
            f"{self.path.name} is truncated ({self.truncation}): {doing} the "
            f"{self.message_count} messages before the cut"
        )


class _Counted:
    """The file as the MCAP reader sees it, counting how far it has read (to tell a file that
    ends too soon from one that is corrupt before its end, and a clean cut from a torn record)."""

    def __init__(self, fh) -> None:
        self._fh = fh
        self.pos = 0
        self.boundary = 0  # where the last whole record (a chunk counts as one) ended
        self.clean_end: bool | None = None  # the first short read: at a boundary, nothing read?

    def read(self, n: int = -1) -> bytes:
        data = self._fh.read(n)
        if self.clean_end is None and 0 <= len(data) < n:
            self.clean_end = not data and self.pos == self.boundary
        self.pos += len(data)
        return data


def _loads(data: bytes) -> dict:
    """One message's JSON. orjson parses it several times faster than json (most of a log's
    read time); json still reads what orjson refuses, a NaN token of an older writer."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _chunk_records(chunk: Chunk) -> list[Channel | tuple[int, int, int, bytes]]:
    """A chunk's channels (as mcap's records) and messages (as (channel id, log time, publish
    time, data)), its CRC checked. mcap's own `breakup_chunk` builds a record object through
    five stream reads per message, most of a log's read time; a message is one unpack here."""
    stream, _ = get_chunk_data_stream(chunk, validate_crc=True)
    data = stream._stream.getvalue()  # the decompressed chunk (a BytesIO)
    out: list = []
    pos, end = 0, len(data)
    while pos < end:
        opcode, length = _RECORD_HEAD.unpack_from(data, pos)
        body = pos + _RECORD_HEAD.size
        pos = body + length
        if pos > end:
            raise ValueError(f"a record of {length} bytes runs past its chunk's end")
        if opcode == Opcode.MESSAGE:
            channel_id, _, log_ns, publish_ns = _MESSAGE_HEAD.unpack_from(data, body)
            out.append((channel_id, log_ns, publish_ns, data[body + _MESSAGE_HEAD.size : pos]))
        elif opcode == Opcode.CHANNEL:
            out.append(Channel.read(ReadDataStream(io.BytesIO(data[body:pos]))))
    return out


class _IndexSkippingReader(StreamReader):
    """mcap's stream reader, skipping the message indexes after each chunk unread: they are
    for seeking readers (two numbers per message), and we read every message in order. If a
    later mcap renames the hook, the indexes are merely parsed again."""

    def _read_record(self, opcode: int, length: int):
        if opcode == Opcode.MESSAGE_INDEX:
            self._stream.read(length)  # still counted into the data section's CRC
            return None
        return super()._read_record(opcode, length)


def read_log(path: str | Path) -> RunLog:
    """All messages by topic (payload dicts plus `_publish_ns` and `_log_ns`) and metadata.

    A file that simply ends too soon (its writer was killed) gives what it holds, marked
    `truncated`; one that is damaged before its end (a chunk's CRC, its compression or a
    record is wrong) is a LogError: what it holds cannot be trusted."""
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: no such log file")
    if path.is_dir():
        raise LogError(f"{path}: is a directory, not a log file")
    size = path.stat().st_size
    if size == 0:
        raise LogError(f"{path}: empty file (its writer died before writing anything?)")
    out = RunLog(path)
    channels: dict[int, Channel] = {}
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise LogError(f"{path}: cannot read the log ({exc.strerror})") from None
    with fh:
        if fh.read(8) != _MAGIC:
            raise LogError(f"{path}: not a readable MCAP file (it does not start as one)")
        fh.seek(0)
        counted = _Counted(fh)
        summary_started = False
        try:
            reader = _IndexSkippingReader(
                counted, skip_magic=False, emit_chunks=True, validate_crcs=True
            )
            for record in reader.records:
                counted.boundary = counted.pos
                if isinstance(record, Chunk):
                    for item in _chunk_records(record):
                        if isinstance(item, Channel):
                            channels[item.id] = item
                            continue
                        ch = channels.get(item[0])
                        if ch is None or ch.message_encoding != "json":
                            continue
                        payload = _loads(item[3])
                        payload["_publish_ns"] = item[2]
                        payload["_log_ns"] = item[1]
                        out.messages.setdefault(ch.topic, []).append(payload)
                elif isinstance(record, DataEnd):
                    summary_started = True
                if isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    ch = channels.get(record.channel_id)
                    if ch is None or ch.message_encoding != "json":
                        continue
                    payload = _loads(record.data)
                    payload["_publish_ns"] = record.publish_time
                    payload["_log_ns"] = record.log_time
                    out.messages.setdefault(ch.topic, []).append(payload)
                elif isinstance(record, Metadata):
                    out.metadata[record.name] = dict(record.metadata)
        # Any decoder may fail on a damaged file (mcap, zstandard, json, struct): all of them
        # become a LogError or a truncation below, never a traceback.
        except Exception as exc:  # noqa: BLE001
            at_end = counted.pos >= size
            if not at_end:
                raise LogError(
                    f"{path}: corrupt MCAP near byte {counted.boundary} of {size} "
                    f"({type(exc).__name__}: {str(exc)[:80] or 'no detail'})"
                ) from None
            if not out.messages and not channels:
                raise LogError(
                    f"{path}: truncated MCAP: the file ends after {size} bytes, before any "
                    "channel or message (the writer was killed at once?)"
                ) from None
            out.truncated = True
            if summary_started:
                out.truncation = "summary section cut short"
            else:
                out.truncation = "no summary section" if counted.clean_end else "ends mid-record"
    return out
