"""The mcap writer with a lean path for messages: the same file, byte for byte, without the
per-message record objects.

`mcap.writer.Writer.add_message` builds a Message record, and the chunk builder writes it
field by field and patches its length afterwards; at the chunk's end each message's index
entry is written the same way. That is a dozen Python calls a message, a large part of what
logging costs a process that logs K vehicles (`python -m bench.micro`, row log message).
Here a message is one struct and one buffer write, and a chunk's index one struct per
channel. A chunk is compressed by one zstd context kept for the file, where mcap's calls
`zstandard.compress`, which sets one up per chunk (bench.micro row chunk close). The records,
the summary and the compressed bytes stay the mcap writer's.

Tied to mcap 1.6's private fields (pyproject pins it); `tests/test_mcap_lean.py` checks the
file is the one mcap's own writer makes.
"""

from __future__ import annotations

import struct
import zlib

import zstandard
from mcap._chunk_builder import ChunkBuilder
from mcap.opcode import Opcode
from mcap.records import Chunk, ChunkIndex, MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log, publish
_MESSAGE_FIELDS = 2 + 4 + 8 + 8  # the record's length before its data
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, entries' bytes


class _LeanIndex(MessageIndex):
    """A chunk's index of one channel's messages, written as one record at once."""

    def write(self, stream) -> None:
        n = len(self.records)
        flat = [v for entry in self.records for v in entry]
        stream.write(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 16 * n, self.channel_id, 16 * n))
        stream.write(struct.pack(f"<{2 * n}Q", *flat))


class _LeanChunk(ChunkBuilder):
    def add(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> int:
        """ChunkBuilder.add_message without the record: returns the chunk's size after it."""
        buf = self.record_writer._buffer  # replaced at each chunk's end: looked up each time
        offset = buf.tell()
        if self.num_messages == 0 or log_time < self.message_start_time:
            self.message_start_time = log_time
        if log_time > self.message_end_time:
            self.message_end_time = log_time
        index = self.message_indices.get(channel_id)
        if index is None:
            index = self.message_indices[channel_id] = _LeanIndex(channel_id, [])
        index.records.append((log_time, offset))
        self.num_messages += 1
        size = _MESSAGE_FIELDS + len(data)
        buf.write(_MESSAGE.pack(Opcode.MESSAGE, size, channel_id, sequence, log_time, publish_time))
        buf.write(data)
        return offset + 9 + size


class LeanWriter(Writer):
    """mcap's Writer, chunked, whose `add_message` takes the lean path."""

    def __init__(self, output, chunk_size: int, compression: CompressionType) -> None:
        super().__init__(output, chunk_size=chunk_size, compression=compression)
        self._chunk = _LeanChunk()
        self._Writer__chunk_builder = self._chunk  # what the writer finalises and indexes
        self._stats = self._Writer__statistics
        self._max_chunk = self._Writer__chunk_size
        self._zstd: zstandard.ZstdCompressor | None = None

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        st = self._stats
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        if self._chunk.add(channel_id, log_time, data, publish_time, sequence) > self._max_chunk:
            self._Writer__finalize_chunk()

    def _finalize_chunk(self) -> None:
        """mcap 1.6's `Writer.__finalize_chunk`, its zstd context kept (the same bytes)."""
        builder = self._chunk
        if builder.num_messages == 0:
            return
        self._stats.chunk_count += 1
        chunk_data = builder.end()
        compression, compressed = "", chunk_data
        if self._Writer__compression == CompressionType.ZSTD:
            if self._zstd is None:
                self._zstd = zstandard.ZstdCompressor()  # level 3, as zstandard.compress
            compression, compressed = "zstd", self._zstd.compress(chunk_data)
        elif self._Writer__compression != CompressionType.NONE:
            return super()._Writer__finalize_chunk()  # (lz4: mcap's own)
        chunk = Chunk(
            compression=compression,
            data=compressed,
            message_start_time=builder.message_start_time,
            message_end_time=builder.message_end_time,
            uncompressed_crc=zlib.crc32(chunk_data) if self._Writer__enable_crcs else 0,
            uncompressed_size=len(chunk_data),
        )
        records, flush = self._Writer__record_builder, self._Writer__flush
        flush()
        start = self._Writer__stream.tell()
        chunk.write(records)
        index = ChunkIndex(
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
            chunk_start_offset=start,
            chunk_length=records.count,
            message_index_offsets={},
            message_index_length=0,
            compression=chunk.compression,
            compressed_size=len(compressed),
            uncompressed_size=chunk.uncompressed_size,
        )
        flush()
        index_start = self._Writer__stream.tell()
        if self._Writer__index_types & IndexType.MESSAGE:
            for channel_id, entries in builder.message_indices.items():
                index.message_index_offsets[channel_id] = index_start + records.count
                entries.write(records)
        index.message_index_length = records.count
        flush()
        self._Writer__chunk_indices.append(index)
        builder.reset()

    _Writer__finalize_chunk = _finalize_chunk  # what the writer's own calls reach
