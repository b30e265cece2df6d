"""The MCAP writer: nothing lost or reordered however its owner behaves (never idle, idle, or
writing in its own spin), the lag bounded when the owner never waits, a full queue counted."""

from __future__ import annotations

import time

import numpy as np

from runlog.reader import read_log
from runlog.writer import McapLog


def _log_many(log: McapLog, n: int) -> None:
    for i in range(n):
        log.log("/t", {"i": i, "x": np.arange(3) * i}, publish_time_ns=i)


def _indices(path) -> list[int]:
    return [m["i"] for m in read_log(path).topic("/t")]


def test_an_owner_that_never_waits_loses_nothing(tmp_path):
    log = McapLog(tmp_path / "busy.mcap", flush_s=0.1)
    _log_many(log, 2000)
    log.close()
    assert _indices(tmp_path / "busy.mcap") == list(range(2000))


def test_the_lag_is_bounded_when_the_owner_never_waits(tmp_path):
    """The owner never calls set_idle(True): the thread still writes and closes a chunk every
    flush_s, so a reader of the unfinished file (as after a SIGKILL) sees the messages."""
    log = McapLog(tmp_path / "lag.mcap", flush_s=0.1)
    _log_many(log, 300)
    time.sleep(0.5)
    seen = _indices(tmp_path / "lag.mcap")  # no footer yet: read as a truncated file
    log.close()
    assert seen == list(range(300))


def test_an_idle_owner_has_its_queue_written_while_it_waits(tmp_path):
    log = McapLog(tmp_path / "idle.mcap", flush_s=10.0)
    _log_many(log, 500)
    log.set_idle(True)
    deadline = time.monotonic() + 5.0
    while log._queue and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not log._queue  # written long before flush_s
    log.set_idle(False)
    log.close()
    assert _indices(tmp_path / "idle.mcap") == list(range(500))


def test_write_some_writes_one_message_on_the_callers_thread(tmp_path):
    log = McapLog(tmp_path / "spin.mcap", flush_s=10.0)
    _log_many(log, 3)
    assert log.write_some() and len(log._queue) == 2
    assert log.write_some() and log.write_some()
    assert not log.write_some()  # nothing left
    _log_many(log, 2)
    log.close()
    assert not log.write_some()  # closed: the thread owns the file
    assert _indices(tmp_path / "spin.mcap") == [0, 1, 2, 0, 1]


def test_a_full_queue_drops_and_counts(tmp_path):
    log = McapLog(tmp_path / "full.mcap", flush_s=10.0, max_queue=100)
    _log_many(log, 150)  # the thread does not write: the owner is neither idle nor spinning
    assert log.dropped == 50
    log.close()
    assert _indices(tmp_path / "full.mcap") == list(range(100))
