"""The MCAP writer: nothing lost or reordered however its owner behaves (never idle, idle, or
writing in its own spin), the lag bounded when the owner never waits, a full queue counted."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from runlog.log_turns import LogTurns
from runlog.reader import read_log
from runlog.writer import LogGroup, McapLog
from tests.full_disk import small_tmpfs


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


@pytest.mark.realtime
@pytest.mark.timing
def test_the_lag_is_bounded_when_the_owner_never_waits(tmp_path):
    """The owner never calls set_idle(True): the thread still writes and closes a chunk every
    flush_s, so a reader of the unfinished file (as after a SIGKILL) sees the messages."""
    log = McapLog(tmp_path / "lag.mcap", flush_s=0.1)
    _log_many(log, 300)
    time.sleep(0.5)
    seen = _indices(tmp_path / "lag.mcap")  # no footer yet: read as a truncated file
    log.close()
    assert seen == list(range(300))


@pytest.mark.realtime
@pytest.mark.timing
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


def test_write_some_until_a_time_writes_on_until_then_or_the_queue_is_empty(tmp_path):
    log = McapLog(tmp_path / "turn.mcap", flush_s=10.0)
    _log_many(log, 5)
    assert log.write_some(until_s=0.0) and len(log._queue) == 4  # a time past: one message
    assert log.write_some(until_s=time.monotonic() + 60.0) and not log._queue
    assert not log.write_some(until_s=time.monotonic() + 60.0)
    log.close()
    assert _indices(tmp_path / "turn.mcap") == list(range(5))


def test_log_turns_take_the_logs_in_turn_and_each_once(tmp_path):
    a, b = McapLog(tmp_path / "a.mcap", flush_s=10.0), McapLog(tmp_path / "b.mcap", flush_s=10.0)
    _log_many(a, 3)
    _log_many(b, 3)
    turns = LogTurns([a, b, a])  # a log twice is taken once
    assert turns.write(until_s=0.0) and (len(a._queue), len(b._queue)) == (2, 3)
    assert turns.write(until_s=0.0) and (len(a._queue), len(b._queue)) == (2, 2)
    assert turns.write(until_s=time.monotonic() + 60.0) and not a._queue and not b._queue
    assert not turns.write(until_s=time.monotonic() + 60.0)
    a.close()
    b.close()


def test_a_full_queue_drops_and_counts(tmp_path):
    log = McapLog(tmp_path / "full.mcap", flush_s=10.0, max_queue=100)
    _log_many(log, 150)  # the thread does not write: the owner is neither idle nor spinning
    assert log.dropped == 50
    log.close()
    assert _indices(tmp_path / "full.mcap") == list(range(100))


@pytest.mark.realtime
@pytest.mark.timing
@pytest.mark.parametrize("owner", ["thread", "write_some"])
def test_a_full_disk_ends_the_log_not_its_owner(tmp_path, capsys, monkeypatch, owner):
    """On a 256 kB tmpfs: the first write error is kept and said once, the writer's thread does
    not die of it, the file reads back up to the cut (a prefix of what was logged), and log()
    neither raises nor blocks afterwards. "write_some": the owner writes on its own thread, as
    the lockstep vehicle does (where the error used to crash the flight)."""
    crashed: list[BaseException] = []
    monkeypatch.setattr(threading, "excepthook", lambda args: crashed.append(args.exc_value))
    rng = np.random.default_rng(0)
    with small_tmpfs(tmp_path / "full", "256k") as full:
        log = McapLog(full / "x.mcap", flush_s=0.05, chunk_size=16 * 1024)
        slowest_s, i = 0.0, 0
        deadline = time.monotonic() + 20.0
        while log.error is None and time.monotonic() < deadline:
            # Random bytes do not compress: the disk fills after some 300 messages.
            payload = {"i": i, "noise": rng.bytes(1024).hex()}
            t = time.perf_counter()
            log.log("/t", payload, publish_time_ns=i)
            slowest_s = max(slowest_s, time.perf_counter() - t)
            if owner == "write_some":
                while log.write_some():
                    pass
            else:
                time.sleep(0.001)  # the owner's work; the writer thread writes meanwhile
            i += 1
        assert log.error == "disk full"
        logged_before = i
        for j in range(100):
            t = time.perf_counter()
            log.log("/t", {"i": logged_before + j}, publish_time_ns=0)
            slowest_s = max(slowest_s, time.perf_counter() - t)
        assert not log.write_some()
        assert log.dropped_after_error >= 100
        t = time.perf_counter()
        log.close()
        assert time.perf_counter() - t < 1.0
        # No queue of its own to wait on: a call costs microseconds; 20 ms allows a loaded CI.
        assert slowest_s < 0.02, slowest_s
        assert not crashed, crashed
        err = capsys.readouterr().err
        assert "x.mcap: disk full after" in err
        assert err.count("logging stopped, flight continues") == 1
        got = read_log(full / "x.mcap")
        seen = [m["i"] for m in got.topic("/t")]
        assert got.truncated
        assert seen and seen == list(range(len(seen)))
        # Every message is either in the file or counted as lost.
        assert len(seen) + log.dropped_after_error == logged_before + 100


def test_a_group_writes_its_logs_on_one_thread(tmp_path):
    """K logs of one owner, one writer thread: every message of each in its own file."""
    before = threading.active_count()
    group = LogGroup()
    logs = [McapLog(tmp_path / f"v{i}.mcap", flush_s=0.05, group=group) for i in range(5)]
    assert threading.active_count() == before + 1
    for k in range(300):
        for i, log in enumerate(logs):
            log.log("/x", {"i": i, "k": k}, publish_time_ns=k)
        if k % 50 == 0:
            group.set_idle(True)
            time.sleep(0.01)
            group.set_idle(False)
    for log in logs:
        log.close()
    for i in range(5):
        got = read_log(tmp_path / f"v{i}.mcap").topic("/x")
        assert [m["k"] for m in got] == list(range(300))
        assert {m["i"] for m in got} == {i}
