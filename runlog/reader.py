"""Read our MCAP run logs back, also when the writer was killed and the file ends mid-chunk."""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader


class LogError(ValueError):
    """A run log that is missing, foreign or unusable; the message names what is wrong."""


@dataclass
class RunLog:
    path: Path
    messages: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False  # the file ended before its footer (writer killed)

    def topic(self, name: str) -> list[dict[str, Any]]:
        return self.messages.get(name, [])


def read_log(path: str | Path) -> RunLog:
    """All messages by topic (payload dicts plus `_publish_ns` and `_log_ns`) and metadata."""
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: no such log file")
    if path.stat().st_size == 0:
        raise LogError(f"{path}: empty file (its writer died before writing anything?)")
    out = RunLog(path)
    channels: dict[int, Channel] = {}
    with path.open("rb") as fh:
        try:
            for record in StreamReader(fh, skip_magic=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    ch = channels.get(record.channel_id)
                    if ch is None or ch.message_encoding != "json":
                        continue
                    payload = json.loads(record.data)
                    payload["_publish_ns"] = record.publish_time
                    payload["_log_ns"] = record.log_time
                    out.messages.setdefault(ch.topic, []).append(payload)
                elif isinstance(record, Metadata):
                    out.metadata[record.name] = dict(record.metadata)
        except (McapError, EOFError, ValueError, struct.error) as exc:
            if not out.messages and not channels:
                with path.open("rb") as fh:
                    magic_ok = fh.read(8) == b"\x89MCAP0\r\n"
                if magic_ok:
                    size = path.stat().st_size
                    raise LogError(
                        f"{path}: truncated MCAP: the file ends after {size} bytes, before any "
                        "channel or message (the writer was killed at once?)"
                    ) from None
                raise LogError(f"{path}: not a readable MCAP file ({exc})") from None
            out.truncated = True
    return out
