"""The lean message path writes the file mcap's own writer writes, byte for byte."""

import io

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer

from runlog.mcap_lean import LeanWriter
from runlog.reader import read_log


def _write(cls, messages, chunk_size: int, compression) -> bytes:
    out = io.BytesIO()
    w = cls(out, chunk_size=chunk_size, compression=compression)
    w.start(profile="", library="edgempc")
    channels = {}
    for topic, log_ns, pub_ns, seq, data in messages:
        if topic not in channels:  # registered mid-chunk, as a log's first message of a topic
            schema = w.register_schema(name=topic, encoding="jsonschema", data=b"{}")
            channels[topic] = w.register_channel(topic, "json", schema)
        w.add_message(channels[topic], log_ns, data, pub_ns, seq)
    w.add_metadata("run", {"k": "v"})
    w.finish()
    return out.getvalue()


def _messages(n: int, seed: int):
    rng = np.random.default_rng(seed)
    topics = [f"/t{i}" for i in range(5)]
    t = 1_797_000_000_000_000_000
    out = []
    for i in range(n):
        t += int(rng.integers(-3_000_000, 10_000_000))  # log times out of order now and then
        size = int(rng.integers(0, 900))
        data = b'{"x":"' + rng.bytes(size).hex().encode() + b'"}'
        out.append((topics[int(rng.integers(0, 5))], t, int(rng.integers(0, 2**40)), i, data))
    return out


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
@pytest.mark.parametrize("chunk_size", [512, 16 * 1024, 1024 * 1024])
def test_the_lean_writer_writes_the_mcap_writers_file(chunk_size, compression):
    messages = _messages(1500, seed=chunk_size)
    lean = _write(LeanWriter, messages, chunk_size, compression)
    assert lean == _write(Writer, messages, chunk_size, compression)


def test_a_lean_file_reads_back_whole(tmp_path):
    messages = _messages(400, seed=3)
    path = tmp_path / "a.mcap"
    path.write_bytes(_write(LeanWriter, messages, 4096, CompressionType.ZSTD))
    log = read_log(path)
    assert not log.truncated
    assert log.message_count == len(messages)
    for topic in {m[0] for m in messages}:
        sent = [m for m in messages if m[0] == topic]
        got = log.topic(topic)
        assert [g["x"] for g in got] == [m[4][6:-2].decode() for m in sent]
