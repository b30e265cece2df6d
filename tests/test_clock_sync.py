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


def test_one_way_stamps_are_exact_where_a_two_way_estimate_splits_an_asymmetric_link():
    """Two hosts, each its own CLOCK_MONOTONIC, one disciplined wall clock; uplink (vehicle ->
    edge) 20 ms, downlink 5 ms. TIMESYNC is off by (5 - 20) / 2 = -7.5 ms; the vehicle's
    SYSTEM_TIME (as VehicleServer makes it) through the wall clock is exact to its microsecond."""
    from edge_controller.clock_sync import disciplined_offset_ns
    from vehicle_sim.realtime import system_time

    up_ns, down_ns = 20_000_000, 5_000_000
    vehicle_mono_minus_edge_ns = 987_654_321_987  # the two hosts' monotonic clocks
    boot_ns = 3_210_987_654  # the vehicle's time 0 on its own monotonic clock
    edge_wall_minus_mono_ns = 1_765_000_000_123_456_789
    vehicle_wall_minus_mono_ns = edge_wall_minus_mono_ns - vehicle_mono_minus_edge_ns
    true_offset_ns = vehicle_mono_minus_edge_ns - boot_ns  # vehicle clock - edge clock

    timesync, disciplined = ClockSync(), ClockSync(source="disciplined")
    assert not disciplined.synced
    for k in range(12):
        t_ns = 10_000_000_000 + k * 500_000_037  # edge clock; never on a millisecond
        req = timesync.request(t_ns)
        disciplined.request(t_ns)
        tc1 = t_ns + down_ns + true_offset_ns  # the vehicle clock when the request arrived
        for sync in (timesync, disciplined):
            sync.on_reply(Timesync(tc1, req.ts1_ns), t_ns + down_ns + up_ns)
        v_mono = t_ns + 123_457 + vehicle_mono_minus_edge_ns  # the vehicle's heartbeat
        msg = system_time(boot_ns, v_mono, v_mono + vehicle_wall_minus_mono_ns)
        assert msg.time_boot_ms == (v_mono - boot_ns) // 1_000_000
        # It arrives after the uplink's 20 ms; what counts is our wall-minus-monotonic.
        for sync in (timesync, disciplined):
            sync.on_system_time(msg, edge_wall_minus_mono_ns)
        assert abs(disciplined_offset_ns(msg, edge_wall_minus_mono_ns) - true_offset_ns) <= 1_000

    assert timesync.offset_ns - true_offset_ns == pytest.approx(-7_500_000, abs=1)
    assert abs(disciplined.offset_ns - true_offset_ns) <= 1_000  # time_unix_usec's resolution
    assert timesync.disciplined_ns is not None  # heard, but not used: the setting decides
    # Both still measure the round trip with TIMESYNC.
    assert [s.rtt_ns for s in disciplined.kept()] == [up_ns + down_ns] * 12
    # A state stamped on the vehicle maps onto our clock exactly (d1 = the uplink's 20 ms).
    t_state_vehicle_s = 42.0
    t_rx_ns = int(t_state_vehicle_s * 1e9) - true_offset_ns + up_ns
    d1_ms = {
        name: (t_rx_ns - sync.to_edge_ns(t_state_vehicle_s)) / 1e6
        for name, sync in (("timesync", timesync), ("disciplined", disciplined))
    }
    assert d1_ms == pytest.approx({"timesync": 12.5, "disciplined": 20.0}, abs=1e-3)


def test_disciplined_waits_for_a_set_wall_clock_and_names_a_bad_source():
    from edge_controller.settings import ControllerConfig
    from mavlink_bridge.messages import SystemTime

    sync = ClockSync(source="disciplined")
    req = sync.request(10)
    sync.on_reply(Timesync(50, req.ts1_ns), 20)
    # PX4 sends time_unix_usec 0 until it has GPS or NTP time: no offset from that.
    assert sync.on_system_time(SystemTime(0, 1234), 5) is None
    assert not sync.synced
    with pytest.raises(RuntimeError, match="SYSTEM_TIME"):
        sync.offset_ns  # noqa: B018
    assert sync.on_system_time(SystemTime(2_000, 3), 7_000) == 3_000_000 - (2_000_000 - 7_000)
    assert sync.synced and sync.offset_ns == 1_007_000
    with pytest.raises(ValueError, match="clock_source"):
        ControllerConfig(clock_source="ptp")


class _Log:
    """What the report reads of a run log: its topics and metadata."""

    def __init__(self, topics, run, ctrl=None):
        self.topics, self.metadata = topics, {"run": run}
        if ctrl is not None:
            import json

            self.metadata["controller_config"] = {"json": json.dumps(ctrl)}

    def topic(self, name):
        return self.topics.get(name, [])


@pytest.mark.parametrize("source", ["timesync", "disciplined"])
def test_between_hosts_the_report_maps_clocks_with_the_estimate_the_edge_flew_with(source):
    from edgempc import latency

    edge = _Log(
        {
            "/edge/timesync": [{"rtt_ms": 25.0, "offset_ms": 992.5, "_publish_ns": 1}],
            "/edge/system_time": [{"offset_ms": 1000.0, "_publish_ns": 2, "time_boot_ms": 3}],
        },
        {"boot_id": "edge-host"},
        {"clock_source": source},
    )
    vehicle = _Log({"/vehicle/clock": [{"t_vehicle_s": 0.0, "boot_mono_ns": 5}]}, {"boot_id": "v"})
    clock = latency.clock_info(vehicle, edge)
    assert clock.source == source
    assert clock.offset_ns == {"timesync": 992_500_000, "disciplined": 1_000_000_000}[source]
    summary = latency.clock_summary(edge, clock)
    assert summary["estimate_source"] == source and summary["disciplined_offset_ms"] == 1000.0
    assert summary["timesync_error_ms"] is None and summary["disciplined_error_ms"] is None
    # A log from before the setting: TIMESYNC.
    assert latency.estimate_source(_Log({}, {})) == "timesync"
