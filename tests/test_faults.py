"""FaultyLink: each fault's statistics, real-time delivery, blackouts, seeding, validation."""

from __future__ import annotations

import statistics
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavlink_bridge.fault_settings import (
    DirectionFaults,
    GilbertElliott,
    LinkFaults,
    parse_blackout,
)
from mavlink_bridge.faulty_link import FaultyLink
from mavlink_bridge.link import Datagram, Endpoint, MemoryLink, UdpLink

MS = 1_000_000
S = 1_000_000_000


class ScriptedLink:
    """An inner link whose arrivals (and their stamps) the test chooses."""

    is_stream = False

    def __init__(self) -> None:
        self.inbox: list[Datagram] = []
        self.sent: list[bytes] = []
        self.closed = False

    def send(self, data: bytes) -> bool:
        self.sent.append(data)
        return True

    def recv(self, timeout_s: float) -> list[Datagram]:
        out, self.inbox = self.inbox, []
        return out

    def close(self) -> None:
        self.closed = True


class FakeClock:
    def __init__(self, t_ns: int = 0) -> None:
        self.t_ns = t_ns

    def __call__(self) -> int:
        return self.t_ns


def payload(i: int) -> bytes:
    return i.to_bytes(4, "big") + b"\xfd" * 12


def index(data: bytes) -> int:
    return int.from_bytes(data[:4], "big")


def uplink_model(up: DirectionFaults, n: int, seed: int = 0, spacing_ns: int = MS):
    """Push n datagrams stamped long ago through the uplink model; ([(index, added ns)], counters).

    With corruption the indices cannot be trusted, so the datagrams are returned as they are.
    """
    inner = ScriptedLink()
    link = FaultyLink(inner, LinkFaults(uplink=up, seed=seed))
    base = time.monotonic_ns() - 60 * S
    stamps = [base + i * spacing_ns for i in range(n)]
    inner.inbox = [Datagram(payload(i), t) for i, t in enumerate(stamps)]
    out = link.recv(0.0)
    link.close()
    if up.corrupt > 0:  # the index itself may be corrupted
        return out, link.counters.uplink
    return [
        (index(dg.data), dg.t_rx_ns - stamps[index(dg.data)]) for dg in out
    ], link.counters.uplink


def downlink_direct(down: DirectionFaults, n: int, seed: int = 0):
    """Send n datagrams through an untimed downlink; (received datagrams, counters)."""
    edge, vehicle = MemoryLink.pair()
    link = FaultyLink(edge, LinkFaults(downlink=down, seed=seed))
    assert link._thread is None  # untimed faults never hop threads
    for i in range(n):
        assert link.send(payload(i))
    got = vehicle.recv(0.0)
    link.close()
    return got, link.counters.downlink


def downlink_timed(down: DirectionFaults, n: int, gap_s: float, settle_s: float):
    """Send n datagrams `gap_s` apart in real time; [(index, delay ns)] in arrival order."""
    edge, vehicle = MemoryLink.pair()
    link = FaultyLink(edge, LinkFaults(downlink=down))
    t_tx = []
    for i in range(n):
        t_tx.append(time.monotonic_ns())
        link.send(payload(i))
        time.sleep(gap_s)
    time.sleep(settle_s)
    got = vehicle.recv(0.0)
    link.close()
    return [(index(d.data), d.t_rx_ns - t_tx[index(d.data)]) for d in got], link.counters.downlink


# -- delay and jitter -----------------------------------------------------------------------


@pytest.mark.realtime
@pytest.mark.timing
def test_downlink_delay_median_is_30ms():
    got, c = downlink_timed(DirectionFaults(delay_ms=30.0), n=60, gap_s=0.002, settle_s=0.06)
    delays_ms = [d / MS for _, d in got]
    assert len(got) == 60 and c.delivered == 60
    assert min(delays_ms) >= 30.0  # never early
    assert statistics.median(delays_ms) == pytest.approx(30.0, abs=1.0)
    assert [i for i, _ in got] == list(range(60))


@pytest.mark.realtime
@pytest.mark.timing
def test_uplink_delay_is_added_to_the_stamp_and_not_returned_early():
    edge, vehicle = MemoryLink.pair()
    link = FaultyLink(edge, LinkFaults(uplink=DirectionFaults(delay_ms=30.0)))
    out: list[tuple[int, Datagram]] = []
    for i in range(20):
        vehicle.send(payload(i))
        deadline = time.monotonic() + 0.2
        while time.monotonic() < deadline and len(out) <= i:
            out.extend((time.monotonic_ns(), dg) for dg in link.recv(0.1))
    assert len(out) == 20
    for t_returned, dg in out:
        assert t_returned >= dg.t_rx_ns  # never handed over before the network delivered it
    lateness_ms = [(t - dg.t_rx_ns) / MS for t, dg in out]
    assert statistics.median(lateness_ms) < 1.0
    link.close()


@pytest.mark.realtime
@pytest.mark.timing
def test_udp_end_to_end_delay():
    vehicle = UdpLink(Endpoint("udpin", "127.0.0.1", 0))
    edge_inner = UdpLink(Endpoint("udpout", "127.0.0.1", vehicle.local_port))
    faults = LinkFaults(downlink=DirectionFaults(delay_ms=30.0), uplink=DirectionFaults(20.0))
    edge = FaultyLink(edge_inner, faults)
    down_ms, up_ms = [], []
    try:
        for i in range(15):
            t_tx = time.monotonic_ns()
            edge.send(payload(i))
            got = vehicle.recv(0.5)
            assert [index(d.data) for d in got] == [i]
            down_ms.append((got[0].t_rx_ns - t_tx) / MS)
            t_tx = time.monotonic_ns()
            vehicle.send(payload(i))
            back = edge.recv(0.5)
            assert [index(d.data) for d in back] == [i]
            up_ms.append((back[0].t_rx_ns - t_tx) / MS)
    finally:
        edge.close()
        vehicle.close()
    assert statistics.median(down_ms) == pytest.approx(30.0, abs=1.0)
    assert statistics.median(up_ms) == pytest.approx(20.0, abs=1.0)


def test_uniform_jitter_bounds_and_spread():
    up = DirectionFaults(delay_ms=20.0, jitter_ms=5.0, preserve_order=False)
    got, _ = uplink_model(up, 5000)
    d = np.array([ns for _, ns in got]) / MS
    assert len(d) == 5000
    assert d.min() >= 15.0 and d.max() <= 25.0
    assert d.std() == pytest.approx(5.0 / np.sqrt(3.0), rel=0.2)
    assert d.mean() == pytest.approx(20.0, abs=0.2)


@pytest.mark.realtime
@pytest.mark.timing
def test_uniform_jitter_in_real_time():
    down = DirectionFaults(delay_ms=20.0, jitter_ms=5.0, preserve_order=False)
    got, _ = downlink_timed(down, n=150, gap_s=0.001, settle_s=0.05)
    d = np.array([ns for _, ns in got]) / MS
    assert len(d) == 150
    assert d.min() >= 15.0  # never early; robust statistics for the rest (scheduler stalls)
    assert np.percentile(d, 95) <= 25.0 + 1.0
    q25, q75 = np.percentile(d, [25, 75])
    assert q75 - q25 == pytest.approx(5.0, abs=1.5)  # U(15, 25) has IQR 5


def test_normal_jitter_is_truncated_not_clipped():
    got, _ = uplink_model(
        DirectionFaults(delay_ms=5.0, jitter_ms=5.0, jitter_dist="normal", preserve_order=False),
        5000,
    )
    d = np.array([ns for _, ns in got]) / MS
    assert d.min() >= 0.0
    assert np.mean(d < 0.05) < 0.01  # no pile-up at zero, as clipping would give
    # Mean of N(5, 5) truncated below at 0: 5 + 5 * phi(-1) / (1 - Phi(-1)).
    assert d.mean() == pytest.approx(5.0 + 5.0 * 0.24197 / 0.84134, abs=0.2)


def test_preserve_order_keeps_fifo_under_jitter():
    up = DirectionFaults(delay_ms=10.0, jitter_ms=5.0)
    fifo, _ = uplink_model(up, 2000, spacing_ns=MS // 2)
    assert [i for i, _ in fifo] == list(range(2000))
    free, _ = uplink_model(
        DirectionFaults(delay_ms=10.0, jitter_ms=5.0, preserve_order=False),
        2000,
        spacing_ns=MS // 2,
    )
    assert [i for i, _ in free] != list(range(2000))
    assert sorted(i for i, _ in free) == list(range(2000))


# -- loss -----------------------------------------------------------------------------------


def test_independent_loss_rate():
    got, c = downlink_direct(DirectionFaults(loss=0.3), 5000)
    rate = 1.0 - len(got) / 5000
    assert rate == pytest.approx(0.3, abs=0.03)
    assert c.dropped_loss == 5000 - len(got) and c.delivered == len(got) and c.sent == 5000
    assert [index(d.data) for d in got] == sorted(index(d.data) for d in got)


def loss_runs(received: set[int], n: int) -> list[int]:
    runs, run = [], 0
    for i in range(n):
        if i in received:
            if run:
                runs.append(run)
            run = 0
        else:
            run += 1
    return runs + ([run] if run else [])


def test_gilbert_elliott_burst_length_and_stationary_loss():
    ge = GilbertElliott(p_good_to_bad=0.05, p_bad_to_good=0.25)
    n = 20000
    got, c = downlink_direct(DirectionFaults(burst=ge), n)
    runs = loss_runs({index(d.data) for d in got}, n)
    assert np.mean(runs) == pytest.approx(1.0 / 0.25, rel=0.15)
    assert ge.stationary_loss == pytest.approx(0.05 / 0.30)
    assert c.dropped_burst / n == pytest.approx(ge.stationary_loss, rel=0.15)
    assert c.dropped_loss == 0


def test_gilbert_elliott_partial_losses_stationary_rate():
    ge = GilbertElliott(p_good_to_bad=0.1, p_bad_to_good=0.3, loss_good=0.02, loss_bad=0.6)
    n = 20000
    got, c = downlink_direct(DirectionFaults(burst=ge), n)
    expected = 0.25 * 0.6 + 0.75 * 0.02
    assert ge.stationary_loss == pytest.approx(expected)
    assert 1.0 - len(got) / n == pytest.approx(expected, rel=0.15)


# -- duplication, reordering, corruption ----------------------------------------------------


def test_duplicates_arrive_back_to_back():
    got, c = downlink_direct(DirectionFaults(duplicate=0.2), 5000)
    idx = [index(d.data) for d in got]
    assert c.duplicated / 5000 == pytest.approx(0.2, abs=0.03)
    assert len(idx) == 5000 + c.duplicated == c.delivered
    assert sorted(set(idx)) == list(range(5000))
    counts = np.bincount(idx)
    doubled = np.flatnonzero(counts == 2)
    assert len(doubled) == c.duplicated and counts.max() == 2
    assert idx == sorted(idx)  # the copy comes right after the original


@pytest.mark.realtime
@pytest.mark.timing
def test_reorder_overtakes_in_real_time():
    down = DirectionFaults(delay_ms=5.0, reorder=0.2, reorder_ms=10.0)
    got, c = downlink_timed(down, n=200, gap_s=0.001, settle_s=0.04)
    idx = [i for i, _ in got]
    assert sorted(idx) == list(range(200))
    assert c.reordered / 200 == pytest.approx(0.2, abs=0.08)
    late = {i for i, d in got if d >= 10 * MS}  # held back: 5 ms + 10 ms
    assert c.reordered <= len(late) <= c.reordered + 10  # (a scheduling stall may add some)
    overtaken = sum(1 for a, b in zip(idx, idx[1:], strict=False) if a > b)
    assert overtaken >= c.reordered // 2
    on_time = [i for i in idx if i not in late]
    assert on_time == sorted(on_time)  # the others keep their order


def test_reorder_model_counts_and_order():
    got, c = uplink_model(DirectionFaults(reorder=0.1, reorder_ms=10.0), 5000)
    idx = [i for i, _ in got]
    assert c.reordered / 5000 == pytest.approx(0.1, abs=0.02)
    held = {i for i, d in got if d == 10 * MS}
    assert len(held) == c.reordered
    assert idx != sorted(idx)
    pos = {i: p for p, i in enumerate(idx)}
    for i in held:  # overtaken by the on-time ones sent in the next 10 ms, not by later ones
        for j in range(i + 1, min(i + 20, 5000)):
            if j not in held:
                assert (pos[j] < pos[i]) == (j < i + 10)


def test_corrupt_flips_exactly_one_byte():
    got, c = downlink_direct(DirectionFaults(corrupt=1.0), 2000)
    assert c.corrupted == 2000 == len(got)
    positions = []
    for n, d in enumerate(got):
        diffs = [k for k in range(16) if d.data[k] != payload(n)[k]]
        assert len(diffs) == 1
        positions.append(diffs[0])
    assert set(positions) == set(range(16))  # any byte can be hit


def test_corrupt_rate():
    got, c = downlink_direct(DirectionFaults(corrupt=0.3), 5000)
    changed = sum(d.data != payload(n) for n, d in enumerate(got))
    assert changed == c.corrupted
    assert changed / 5000 == pytest.approx(0.3, abs=0.03)


# -- blackout -------------------------------------------------------------------------------


def test_blackout_drops_exactly_the_window_both_directions():
    clock = FakeClock(5 * S)
    inner = ScriptedLink()
    link = FaultyLink(inner, LinkFaults(blackouts_s=((1.0, 0.5),)), clock_ns=clock)
    for k in range(300):  # before set_origin: no blackout at all
        clock.t_ns = 5 * S + k * 10 * MS
        assert link.send(payload(k))
    assert len(inner.sent) == 300
    inner.sent.clear()

    origin = 100 * S
    link.set_origin(origin)
    for k in range(300):
        clock.t_ns = origin + k * 10 * MS
        link.send(payload(k))
    assert [index(d) for d in inner.sent] == [k for k in range(300) if not 100 <= k < 150]
    assert link.counters.downlink.dropped_blackout == 50

    clock.t_ns = origin + 10 * S
    inner.inbox = [Datagram(payload(k), origin + k * 10 * MS) for k in range(300)]
    got = link.recv(0.0)
    assert [index(d.data) for d in got] == [k for k in range(300) if not 100 <= k < 150]
    assert link.counters.uplink.dropped_blackout == 50
    link.close()


@pytest.mark.realtime
@pytest.mark.timing
def test_blackout_with_other_faults_and_real_clock():
    edge, vehicle = MemoryLink.pair()
    link = FaultyLink(
        edge, LinkFaults(downlink=DirectionFaults(delay_ms=1.0), blackouts_s=((0.05, 0.05),))
    )
    link.set_origin(time.monotonic_ns())
    t_tx = []
    for i in range(150):
        t_tx.append(time.monotonic_ns() - link._windows_ns[0][0])
        link.send(payload(i))
        time.sleep(0.001)
    time.sleep(0.02)
    got = {index(d.data) for d in vehicle.recv(0.0)}
    link.close()
    assert 0 < len(got) < 150
    for i, t in enumerate(t_tx):
        if abs(t) > MS // 2 and abs(t - 50 * MS) > MS // 2:  # t is read just before send's own
            assert (i in got) == (not 0 <= t < 50 * MS)


@pytest.mark.parametrize(
    ("text", "expected"),
    [("12.5:3", (12.5, 3.0)), ("0:0.25", (0.0, 0.25)), (" 1 : 2 ", (1.0, 2.0))],
)
def test_parse_blackout(text, expected):
    assert parse_blackout(text) == expected


@pytest.mark.parametrize(
    "text", ["", "12", "a:b", "1:2:3", "1:0", "1:-2", "-1:2", "nan:1", "1:inf"]
)
def test_parse_blackout_rejects(text):
    with pytest.raises(ValueError, match="blackout"):
        parse_blackout(text)


# -- seeding --------------------------------------------------------------------------------

MIXED = DirectionFaults(
    delay_ms=5.0,
    jitter_ms=3.0,
    loss=0.1,
    burst=GilbertElliott(0.02, 0.3),
    duplicate=0.05,
    reorder=0.05,
    corrupt=0.05,
)


# Arrival stamps a minute in the past, the same for every call: the link delivers what is due
# by now, so a fixed stamp (once 1,000 s) would be in the future on a machine up for less.
PAST_NS = time.monotonic_ns() - 60 * S


def uplink_outcome(seed: int, up: DirectionFaults = MIXED):
    inner = ScriptedLink()
    link = FaultyLink(inner, LinkFaults(uplink=up, seed=seed))
    inner.inbox = [Datagram(payload(i), PAST_NS + i * MS) for i in range(2000)]
    out = link.recv(0.0)
    link.close()
    return [(d.data, d.t_rx_ns) for d in out]


def test_same_seed_same_decisions_different_seed_different():
    assert uplink_outcome(7) == uplink_outcome(7)
    assert uplink_outcome(7) != uplink_outcome(8)


def test_directions_draw_independent_streams():
    edge, vehicle = MemoryLink.pair()
    link = FaultyLink(
        edge, LinkFaults(uplink=DirectionFaults(loss=0.5), downlink=DirectionFaults(loss=0.5))
    )
    for i in range(400):
        link.send(payload(i))
        vehicle.send(payload(i))
    down = [index(d.data) for d in vehicle.recv(0.0)]
    up = [index(d.data) for d in link.recv(0.0)]
    assert down != up
    # ...and the downlink's decisions do not depend on how much uplink traffic there was.
    edge2, vehicle2 = MemoryLink.pair()
    link2 = FaultyLink(edge2, link.faults)
    for i in range(400):
        link2.send(payload(i))
    assert [index(d.data) for d in vehicle2.recv(0.0)] == down


# -- pass-through, recv timing, close -------------------------------------------------------


@pytest.mark.realtime
@pytest.mark.timing
def test_zero_faults_pass_through():
    faults = LinkFaults()
    assert not faults.enabled
    edge, vehicle = MemoryLink.pair()
    link = FaultyLink(edge, faults)
    assert link._thread is None and link.is_stream is False
    added = []
    for i in range(2000):
        t = time.monotonic_ns()
        link.send(payload(i))
        added.append(vehicle.recv(0.0)[0].t_rx_ns - t)
    assert statistics.median(added) < 1 * MS
    for i in range(2000):
        vehicle.send(payload(i))
    got = link.recv(0.0)
    assert [index(d.data) for d in got] == list(range(2000))
    assert link.counters.uplink.delivered == link.counters.downlink.delivered == 2000
    link.close()
    assert edge.peer_link is None


def test_zero_faults_returns_inner_datagrams_untouched():
    inner = ScriptedLink()
    link = FaultyLink(inner, LinkFaults())
    sent = [Datagram(payload(i), 123 + i) for i in range(5)]
    inner.inbox = list(sent)
    assert link.recv(0.0) == sent


@pytest.mark.realtime
@pytest.mark.timing
def test_recv_waits_for_the_due_time_but_never_past_the_timeout():
    edge, vehicle = MemoryLink.pair()
    link = FaultyLink(edge, LinkFaults(uplink=DirectionFaults(delay_ms=50.0)))
    t0 = time.monotonic_ns()
    vehicle.send(payload(1))
    assert link.recv(0.02) == []  # held: not due within this timeout
    t1 = time.monotonic_ns()
    assert 20 * MS <= t1 - t0 < 40 * MS
    got = link.recv(1.0)  # returns when it falls due, not at the timeout
    t2 = time.monotonic_ns()
    assert [index(d.data) for d in got] == [1]
    assert t2 >= got[0].t_rx_ns >= t0 + 50 * MS
    assert t2 - got[0].t_rx_ns < 10 * MS
    t3 = time.monotonic_ns()
    assert link.recv(0.03) == []
    assert 30 * MS <= time.monotonic_ns() - t3 < 50 * MS
    link.close()


@pytest.mark.realtime
@pytest.mark.timing
def test_recv_returns_on_an_undelayed_arrival_and_waits_through_drops():
    edge, vehicle = MemoryLink.pair()
    link = FaultyLink(edge, LinkFaults(uplink=DirectionFaults(loss=0.5), seed=3))
    timer = threading.Timer(0.05, lambda: [vehicle.send(payload(i)) for i in range(20)])
    t0 = time.monotonic_ns()
    timer.start()
    got = link.recv(2.0)
    elapsed = time.monotonic_ns() - t0
    timer.join()
    assert got and 45 * MS <= elapsed < 500 * MS
    # Everything dropped: keep waiting for the rest of the timeout rather than return early.
    drop_all = FaultyLink(MemoryLink.pair()[0], LinkFaults(uplink=DirectionFaults(loss=1.0)))
    peer = drop_all.inner.peer_link
    timer = threading.Timer(0.01, lambda: peer.send(b"x"))
    t0 = time.monotonic_ns()
    timer.start()
    assert drop_all.recv(0.06) == []
    assert 60 * MS <= time.monotonic_ns() - t0 < 90 * MS
    timer.join()
    assert drop_all.counters.uplink.dropped_loss == 1


@pytest.mark.realtime
@pytest.mark.timing
def test_close_stops_the_thread_and_flushes_nothing():
    edge, vehicle = MemoryLink.pair()
    link = FaultyLink(edge, LinkFaults(downlink=DirectionFaults(delay_ms=100.0)))
    assert link.send(payload(0))
    link.close()
    assert not link._thread.is_alive()
    assert edge.peer_link is None  # inner closed
    time.sleep(0.12)
    assert vehicle.recv(0.0) == []
    assert link.send(payload(1)) is False


# -- validation, enabled, counter bookkeeping -----------------------------------------------


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: DirectionFaults(loss=1.5), "loss"),
        (lambda: DirectionFaults(loss=-0.1), "loss"),
        (lambda: DirectionFaults(duplicate=float("nan")), "duplicate"),
        (lambda: DirectionFaults(reorder=2.0), "reorder"),
        (lambda: DirectionFaults(corrupt=-1.0), "corrupt"),
        (lambda: DirectionFaults(delay_ms=-1.0), "delay_ms"),
        (lambda: DirectionFaults(delay_ms=10_001.0), "delay_ms"),
        (lambda: DirectionFaults(jitter_ms=20_000.0), "jitter_ms"),
        (lambda: DirectionFaults(reorder_ms=-5.0), "reorder_ms"),
        (lambda: DirectionFaults(jitter_dist="gauss"), "jitter_dist"),
        (lambda: GilbertElliott(p_good_to_bad=1.2), "p_good_to_bad"),
        (lambda: GilbertElliott(loss_bad=-0.5), "loss_bad"),
        (lambda: GilbertElliott(p_good_to_bad=0.1, p_bad_to_good=0.0), "p_bad_to_good"),
        (lambda: LinkFaults(blackouts_s=((1.0, 0.0),)), "length"),
        (lambda: LinkFaults(blackouts_s=((-1.0, 2.0),)), "start"),
        (lambda: LinkFaults(blackouts_s=((1.0,),)), "blackouts_s"),
        (lambda: LinkFaults(seed=-1), "seed"),
    ],
)
def test_validation_names_the_field(build, field):
    with pytest.raises(ValueError, match=field):
        build()


def test_validation_message_gives_the_range():
    with pytest.raises(ValueError, match=r"\[0\.0, 10000\.0\] ms"):
        DirectionFaults(delay_ms=20_000.0)


def test_enabled():
    assert not LinkFaults().enabled
    assert not DirectionFaults(burst=GilbertElliott()).enabled  # never leaves the good state
    assert LinkFaults(uplink=DirectionFaults(delay_ms=1.0)).enabled
    assert LinkFaults(downlink=DirectionFaults(burst=GilbertElliott(0.1, 0.5))).enabled
    assert LinkFaults(blackouts_s=((0.0, 1.0),)).enabled


@settings(max_examples=40, deadline=None)
@given(
    loss=st.floats(0, 1),
    dup=st.floats(0, 1),
    corrupt=st.floats(0, 1),
    p_gb=st.floats(0, 1),
    p_bg=st.floats(0.01, 1),
    seed=st.integers(0, 2**32),
)
def test_counters_balance(loss, dup, corrupt, p_gb, p_bg, seed):
    up = DirectionFaults(
        loss=loss, duplicate=dup, corrupt=corrupt, burst=GilbertElliott(p_gb, p_bg), reorder=0.3
    )
    got, c = uplink_model(up, 300, seed=seed)
    assert c.sent == 300
    assert c.delivered == len(got) == c.sent - c.dropped + c.duplicated
