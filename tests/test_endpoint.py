"""MavEndpoint.poll: a spinning wait returns what arrives while it spins, does its `on_spin`
work in between, then blocks for the rest of the timeout; the owner is told when it waits.
MavEndpoint.send_many: several messages in one datagram."""

from __future__ import annotations

import threading
import time

import pytest

from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.link import MemoryLink
from mavlink_bridge.messages import Attitude, Heartbeat, LocalPositionNed


def _pair() -> tuple[MavEndpoint, MavEndpoint]:
    a, b = MemoryLink.pair()
    return MavEndpoint(a, 1, 1), MavEndpoint(b, 255, 190)


@pytest.mark.realtime
@pytest.mark.timing
def test_a_spinning_poll_gets_what_arrives_while_it_spins_and_works_in_between():
    rx, tx = _pair()
    work = []
    rx.on_spin = lambda: work.append(time.monotonic()) is None and len(work) < 50
    timer = threading.Timer(0.02, lambda: tx.send(Heartbeat()))
    timer.start()
    t0 = time.monotonic()
    got = rx.poll(1.0, spin_s=0.5)
    assert [type(m.msg) for m in got] == [Heartbeat]
    assert time.monotonic() - t0 < 0.4  # returned on arrival, not at the end of the spin
    assert len(work) >= 50  # the on_spin work was done while waiting


def test_after_the_spin_it_blocks_and_tells_the_owner():
    rx, tx = _pair()
    waits = []
    rx.on_wait = waits.append
    spins = []
    rx.on_spin = lambda: spins.append(1) is None and False
    timer = threading.Timer(0.15, lambda: tx.send(Heartbeat()))
    timer.start()
    got = rx.poll(1.0, spin_s=0.05)
    assert len(got) == 1
    assert waits == [True, False]  # blocked (idle) once the spin was over, then woke
    assert spins  # it did spin first


def test_a_plain_poll_does_not_spin():
    rx, _ = _pair()
    rx.on_spin = lambda: (_ for _ in ()).throw(AssertionError("spun"))
    waits = []
    rx.on_wait = waits.append
    assert rx.poll(0.02) == []
    assert waits == [True, False]


def test_send_many_is_one_datagram_with_each_message_in_order_on_one_stamp():
    rx, tx = _pair()
    pos = LocalPositionNed(1250, (1.0, 2.0, -3.0), (0.1, 0.2, 0.3))
    att = Attitude(1250, 0.1, -0.2, 0.3, (0.01, 0.02, 0.03))
    assert tx.send_many((pos, att))
    assert tx.link.sent == 1
    got = rx.poll(0.5)
    assert [type(m.msg) for m in got] == [LocalPositionNed, Attitude]
    assert got[0].msg.time_boot_ms == got[1].msg.time_boot_ms == 1250
    assert got[0].msg.pos_ned_m == pytest.approx(pos.pos_ned_m)
    assert got[1].msg.pitch_rad == pytest.approx(-0.2)
    assert got[0].t_rx_ns == got[1].t_rx_ns
    assert rx.stats.datagrams_ok == 1 and not sum(rx.stats.bad.values())
