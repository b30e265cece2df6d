"""TIMESYNC filter: right offset under delay and queueing outliers; foreign replies ignored."""

import numpy as np
import pytest

from edge_controller.clock_sync import ClockSync
from mavlink_bridge.messages import Timesync

TRUE_OFFSET_NS = 123_456_789_000


def exchange(sync, t_ns, up_ns, down_ns):
    """One request at edge time t_ns over a link with the given one-way delays."""
    req = sync.request(t_ns)
    tc1 = req.ts1_ns + down_ns + TRUE_OFFSET_NS  # vehicle clock when the request arrived
    return sync.on_reply(Timesync(tc1, req.ts1_ns), req.ts1_ns + down_ns + up_ns)


@pytest.mark.parametrize("delay_ms", [0.1, 50.0])
def test_offset_within_a_tenth_ms_despite_queueing_outliers(delay_ms):
    rng = np.random.default_rng(3)
    sync = ClockSync()
    base = int(delay_ms * 1e6)
    for k in range(32):
        # Mostly clean samples; one in three is hit by up to 30 ms of queueing on the uplink.
        extra = int(rng.uniform(5e6, 30e6)) if k % 3 == 0 else int(rng.uniform(0, 0.05e6))
        exchange(sync, k * 500_000_000, up_ns=base + extra, down_ns=base)
    assert abs(sync.offset_ns - TRUE_OFFSET_NS) < 100_000
    # A plain mean over all samples would be off by milliseconds: the filter matters.
    plain = np.mean([s.offset_ns for s in sync.samples])
    assert abs(plain - TRUE_OFFSET_NS) > 1_000_000


def test_asymmetry_biases_by_half_of_it():
    sync = ClockSync()
    for k in range(10):
        exchange(sync, k * 1_000_000, up_ns=20_000_000, down_ns=30_000_000)
    assert sync.offset_ns - TRUE_OFFSET_NS == pytest.approx(5_000_000, abs=1)


def test_replies_we_did_not_ask_for_are_ignored():
    sync = ClockSync()
    assert sync.on_reply(Timesync(5, 999), 1000) is None
    req = sync.request(10)
    assert sync.on_reply(Timesync(50, req.ts1_ns), 20) is not None
    assert sync.on_reply(Timesync(50, req.ts1_ns), 20) is None  # a duplicate reply
    assert len(sync.samples) == 1
