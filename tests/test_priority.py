"""The control loop's priority (edgempc/priority.py): real time where permitted, never in
lockstep, a one-line notice where the OS refuses."""

from __future__ import annotations

import os
import struct
import threading

import pytest

from edgempc import priority
from edgempc.child_argv import settings_child
from edgempc.cli import _parser as build_parser


def _in_a_thread(fn):
    """fn's result and the thread's scheduling policy after it: the thread is thrown away,
    so the test process keeps its own."""
    out = {}

    def run():
        out["got"] = fn()
        out["policy"] = os.sched_getscheduler(0)

    t = threading.Thread(target=run)
    t.start()
    t.join(10)
    return out["got"], out["policy"]


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no POSIX scheduling here")
def test_realtime_puts_the_calling_thread_under_fifo_where_permitted(monkeypatch):
    monkeypatch.setattr(priority, "hold_cpus_awake", lambda: False)  # not for the test run
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority.FIFO_PRIORITY))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except PermissionError:
        pytest.skip("this user may not use real-time scheduling")
    got, policy = _in_a_thread(lambda: priority.apply("realtime", "edge"))
    assert got == "realtime" and policy == os.SCHED_FIFO
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # only the calling thread
    got, policy = _in_a_thread(lambda: priority.apply("realtime", "edge", lockstep=True))
    assert got == "normal" and policy == os.SCHED_OTHER  # lockstep spins: never real time
    got, policy = _in_a_thread(lambda: priority.apply("normal", "edge"))
    assert got == "normal" and policy == os.SCHED_OTHER


def test_realtime_holds_a_zero_wake_up_latency_request_while_the_process_lives(
    monkeypatch, tmp_path
):
    request = tmp_path / "cpu_dma_latency"
    request.write_bytes(b"")
    monkeypatch.setattr(priority, "_held", [])
    assert priority.cpus_awake() is False
    assert priority.hold_cpus_awake(str(request)) is True
    assert priority.cpus_awake() is True  # the vehicle then wakes by its timer, not spinning
    assert request.read_bytes() == struct.pack("i", 0)  # 0 us, as cyclictest asks
    fd = priority._held[0]
    os.fstat(fd)  # still open: the kernel drops the request when it closes
    assert priority.hold_cpus_awake(str(request)) is True and priority._held == [fd]  # once
    os.close(fd)
    monkeypatch.setattr(priority, "_held", [])
    assert priority.hold_cpus_awake(str(tmp_path / "none")) is False  # no such file: as before
    assert priority._held == []


def test_a_refusal_is_one_line_and_the_flight_goes_on_at_normal_priority(monkeypatch, capsys):
    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    assert priority.apply("realtime", "vehicle") == "normal"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vehicle: real-time priority not permitted")
    with pytest.raises(ValueError, match="priority must be one of"):
        priority.apply("high", "vehicle")


def test_fly_passes_the_priority_to_its_children_and_they_parse_it(tmp_path):
    assert build_parser().parse_args(["fly"]).priority == "realtime"
    argv = settings_child("edge", tmp_path / "s.json", "udpin:127.0.0.1:1", tmp_path, 1, "normal")
    assert build_parser().parse_args(argv[3:]).priority == "normal"
    argv = settings_child("vehicle", tmp_path / "s.json", "udpout:127.0.0.1:1", tmp_path)
    assert "--priority" not in argv and build_parser().parse_args(argv[3:]).priority == "realtime"
