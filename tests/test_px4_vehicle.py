"""The vehicle as a PX4-style autopilot to MAVLink tools, over real UDP on loopback with our own
(pymavlink-free) endpoint: heartbeat cadence under load, modes, commands, streams, parameters."""

import math
import struct
import threading
import time

import pytest

from failsafe.monitor import FailsafeConfig, Mode
from mavlink_bridge import messages as mm
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.messages import (
    AutopilotVersion,
    CommandAck,
    CommandInt,
    CommandLong,
    ExtendedSysState,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    MavResult,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    ParamValue,
    SetAttitudeTarget,
    StatusText,
)
from vehicle_sim import params_protocol, px4
from vehicle_sim.params_protocol import PARAMS, Settings
from vehicle_sim.realtime import VehicleServer
from vehicle_sim.settings import VehicleConfig

pytestmark = [pytest.mark.realtime, pytest.mark.timing]

NAN = float("nan")
LEVEL = (1.0, 0.0, 0.0, 0.0)


@pytest.fixture
def vehicle():
    """A vehicle server thread; yields (server, gcs endpoint as the edge's ids 255/191)."""
    gcs = MavEndpoint.connect("udpin:127.0.0.1:0", 255, 191)
    ep = MavEndpoint.connect(f"udpout:127.0.0.1:{gcs.link.local_port}", 1, 1)
    server = VehicleServer(VehicleConfig(takeoff_alt_m=1.0), FailsafeConfig(), ep)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    collect(gcs, 0.2)  # let the vehicle learn our address
    yield server, gcs
    server.stop()
    thread.join(5)
    ep.close()
    gcs.close()


def collect(gcs, seconds, until=None):
    """Everything received for `seconds`, or up to the poll batch in which `until` matched
    (the whole batch: what came right after the match is kept, not dropped)."""
    out = []
    end = time.monotonic() + seconds
    while (remaining := end - time.monotonic()) > 0:
        batch = gcs.poll(min(0.02, remaining))
        out += batch
        if until and any(until(m.msg) for m in batch):
            return out
    return out


def of(msgs, cls):
    return [m.msg for m in msgs if isinstance(m.msg, cls)]


def command(gcs, cmd, *params, seconds=1.0):
    """Send a COMMAND_LONG; (its single ACK, everything that arrived with it)."""
    p = (tuple(params) + (0.0,) * 7)[:7]
    gcs.send(CommandLong(cmd, p))
    got = collect(gcs, seconds, until=lambda m: isinstance(m, CommandAck) and m.command == cmd)
    got += collect(gcs, 0.05)
    acks = [a for a in of(got, CommandAck) if a.command == cmd]
    assert len(acks) == 1, f"command {cmd}: {len(acks)} ACKs"
    return acks[0], got


def next_heartbeat(gcs, seconds=1.5, already=()):
    """The first heartbeat in `already` (what arrived since the event) or else the next one."""
    got = list(already) or collect(gcs, seconds, until=lambda m: isinstance(m, Heartbeat))
    hb = of(got, Heartbeat) or of(
        collect(gcs, seconds, until=lambda m: isinstance(m, Heartbeat)), Heartbeat
    )
    assert hb, "no heartbeat"
    return hb[0]


def test_heartbeat_is_px4_at_1hz_while_the_vehicle_is_busy(vehicle):
    """>= 10 s with a CPU hog thread fighting the vehicle thread for the GIL and a flood of
    REQUEST_MESSAGE: the heartbeat stays at 1 Hz +- 5 % (wall clock, not physics ticks)."""
    server, gcs = vehicle
    stop = threading.Event()

    def hog():
        x = 0
        while not stop.is_set():
            x += 1

    hog_thread = threading.Thread(target=hog, daemon=True)
    hog_thread.start()
    beats, acks = [], 0
    end = time.monotonic() + 11.2
    try:
        while time.monotonic() < end:
            for _ in range(5):  # ~250 requests/s, each answered with an ACK and a message
                gcs.send(CommandLong(mm.MAV_CMD_REQUEST_MESSAGE, (148.0,) + (NAN,) * 6))
            for m in gcs.poll(0.02):
                if isinstance(m.msg, Heartbeat):
                    beats.append(m)
                elif isinstance(m.msg, CommandAck):
                    acks += 1
    finally:
        stop.set()
        hog_thread.join(2)
    assert acks > 1000, "the flood was not being answered"
    assert all(b.msg.autopilot == mm.MAV_AUTOPILOT_PX4 for b in beats)
    t = [b.t_rx_ns / 1e9 for b in beats]
    assert len(t) >= 11 and t[-1] - t[0] >= 9.9  # >= 10 intervals
    rate = (len(t) - 1) / (t[-1] - t[0])
    gaps = [b - a for a, b in zip(t, t[1:], strict=False)]
    print(
        f"heartbeat {rate:.4f} Hz over {t[-1] - t[0]:.1f} s, gaps {min(gaps):.3f}..{max(gaps):.3f}"
    )
    assert 0.95 <= rate <= 1.05
    assert all(0.9 <= g <= 1.1 for g in gaps)


def test_mode_changes_show_in_the_next_heartbeat_takeoff_loiter_land(vehicle):
    server, gcs = vehicle
    hb = next_heartbeat(gcs)
    assert hb.custom_mode == px4.POSCTL and not hb.armed
    assert hb.base_mode & mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert command(gcs, mm.MAV_CMD_NAV_TAKEOFF)[0].result == MavResult.DENIED  # disarmed
    ack, got = command(gcs, mm.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert ack.result == MavResult.ACCEPTED
    assert of(got, HomePosition), "PX4 sends the new home on arming"
    ack, got = command(gcs, mm.MAV_CMD_NAV_TAKEOFF, *(NAN,) * 7)  # NaN: MIS_TAKEOFF_ALT
    assert ack.result == MavResult.ACCEPTED
    hb = next_heartbeat(gcs, 0.2, got)  # within 0.2 s: sent on the change, not 1 s later
    assert hb.custom_mode == px4.AUTO_TAKEOFF and hb.armed
    assert hb.base_mode & mm.MAV_MODE_FLAG_AUTO_ENABLED
    got = collect(
        gcs, 6.0, until=lambda m: isinstance(m, Heartbeat) and m.custom_mode != hb.custom_mode
    )
    states = {s.landed_state for s in of(got, ExtendedSysState)}
    assert mm.MAV_LANDED_STATE_TAKEOFF in states
    assert of(got, Heartbeat)[-1].custom_mode == px4.AUTO_LOITER
    assert -server.core.state[2] == pytest.approx(1.0, abs=0.12)
    vz = [-p.vel_ned_mps[2] for p in of(got, LocalPositionNed)]
    assert max(vz) <= VehicleConfig().takeoff_speed_mps * 1.2, "climb rate bounded"
    # A GCS asks for AUTO.LAND by DO_SET_MODE: lands on board, then disarms (as PX4).
    ack, got = command(gcs, mm.MAV_CMD_DO_SET_MODE, 1.0, 4.0, 6.0)
    assert ack.result == MavResult.ACCEPTED
    assert next_heartbeat(gcs, 0.2, got).custom_mode == px4.AUTO_LAND
    got = collect(gcs, 8.0, until=lambda m: isinstance(m, Heartbeat) and not m.armed)
    assert mm.MAV_LANDED_STATE_LANDING in {s.landed_state for s in of(got, ExtendedSysState)}
    assert not server.core.armed and server.core.landed
    assert any("Landed" in t.text for t in of(got, StatusText))


def test_every_unsupported_command_is_acked_unsupported(vehicle):
    _, gcs = vehicle
    for cmd in (16, 20, 31, 178, 183, 200, 246, 519, 2500, 31000, 42000, 65535):
        assert command(gcs, cmd)[0].result == MavResult.UNSUPPORTED, cmd
    gcs.send(CommandInt(31000))
    got = collect(gcs, 1.0, until=lambda m: isinstance(m, CommandAck))
    assert of(got, CommandAck)[0].result == MavResult.UNSUPPORTED
    # Supported but refused: DENIED with the reason in a STATUSTEXT.
    ack, got = command(gcs, mm.MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0)
    assert ack.result == MavResult.DENIED and of(got, StatusText)


def test_request_message_autopilot_version_and_home(vehicle):
    _, gcs = vehicle
    for cmd, p1 in ((mm.MAV_CMD_REQUEST_MESSAGE, 148.0), (520, 1.0)):
        ack, got = command(gcs, cmd, p1, *(NAN,) * 6)
        assert ack.result == MavResult.ACCEPTED
        av = of(got + collect(gcs, 0.1), AutopilotVersion)
        assert av and av[0].capabilities & mm.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert av[0].capabilities & mm.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    ack, got = command(gcs, mm.MAV_CMD_REQUEST_MESSAGE, 242.0)
    assert ack.result == MavResult.ACCEPTED and of(got, HomePosition)
    ack, got = command(gcs, mm.MAV_CMD_REQUEST_MESSAGE, 9999.0)
    assert ack.result == MavResult.DENIED and of(got, StatusText)


def rate_of(gcs, cls, seconds=1.5):
    got = [m for m in collect(gcs, seconds) if isinstance(m.msg, cls)]
    if len(got) < 2:
        return float(len(got))
    return (len(got) - 1) / ((got[-1].t_rx_ns - got[0].t_rx_ns) / 1e9)


def test_set_message_interval_changes_the_measured_rate(vehicle):
    _, gcs = vehicle
    assert rate_of(gcs, LocalPositionNed, 0.6) == pytest.approx(50.0, rel=0.1)
    assert command(gcs, 511, 32.0, 100_000.0)[0].result == MavResult.ACCEPTED  # 10 Hz
    collect(gcs, 0.15)
    assert rate_of(gcs, LocalPositionNed, 1.0) == pytest.approx(10.0, rel=0.12)
    assert command(gcs, 511, 245.0, 200_000.0)[0].result == MavResult.ACCEPTED  # 5 Hz
    assert rate_of(gcs, ExtendedSysState, 1.3) == pytest.approx(5.0, rel=0.15)
    assert command(gcs, 511, 32.0, -1.0)[0].result == MavResult.ACCEPTED  # off
    collect(gcs, 0.1)
    assert rate_of(gcs, LocalPositionNed, 0.5) == 0.0
    assert command(gcs, 511, 32.0, 0.0)[0].result == MavResult.ACCEPTED  # default again
    collect(gcs, 0.1)
    assert rate_of(gcs, LocalPositionNed, 0.6) == pytest.approx(50.0, rel=0.1)
    for bad in ((32.0, 100.0), (0.0, 100_000.0), (77.0, 100_000.0), (32.0, -5.0)):
        assert command(gcs, 511, *bad)[0].result == MavResult.DENIED, bad  # 10 kHz, HB, ...


def test_parameters_list_read_set_and_refused_set(vehicle):
    server, gcs = vehicle
    gcs.send(ParamRequestList())
    got = []
    while len(got) < len(PARAMS) and (batch := collect(gcs, 0.3)):
        got += of(batch, ParamValue)
    assert {p.param_id for p in got} == {p.name for p in PARAMS}
    assert all(p.param_count == len(PARAMS) for p in got)
    gcs.send(ParamRequestRead("FS_LINK_TO_S"))
    pv = of(collect(gcs, 0.5, until=lambda m: isinstance(m, ParamValue)), ParamValue)[0]
    assert pv.value == pytest.approx(0.25) and pv.param_type == mm.MAV_PARAM_TYPE_REAL32
    gcs.send(ParamSet("FS_LINK_TO_S", 0.5, mm.MAV_PARAM_TYPE_REAL32))
    pv = of(collect(gcs, 0.5, until=lambda m: isinstance(m, ParamValue)), ParamValue)[0]
    assert pv.value == pytest.approx(0.5)
    assert server.core.fs_cfg.link_timeout_s == pytest.approx(0.5)
    gcs.send(ParamSet("FS_LINK_TO_S", 50.0, mm.MAV_PARAM_TYPE_REAL32))  # out of range
    got = collect(gcs, 0.5)
    assert of(got, ParamValue)[0].value == pytest.approx(0.5), "refused: old value kept"
    assert any("FS_LINK_TO_S" in t.text and "must be in" in t.text for t in of(got, StatusText))
    assert server.core.fs_cfg.link_timeout_s == pytest.approx(0.5)


def test_params_protocol_pure():
    s = Settings(VehicleConfig(), FailsafeConfig())
    i32 = params_protocol.to_wire(25, mm.MAV_PARAM_TYPE_INT32)
    new, out = params_protocol.handle(ParamSet("FS_INV_STREAK", i32, mm.MAV_PARAM_TYPE_INT32), s)
    assert new.failsafe.max_invalid_streak == 25 and out[0].value == i32  # bytewise, as PX4
    assert struct.pack("<f", out[0].value) == struct.pack("<i", 25)
    for name, value, why in (
        ("MPC_THR_HOVER", 0.6, "read-only"),
        ("MPC_LAND_SPEED", 5.0, "max_speed_z_mps"),  # HoldParams' own rule
        ("MPC_TKO_SPEED", 0.0, "must be in"),
        ("GF_MAX_HOR_DIST", math.nan, "must be in"),
    ):
        new, out = params_protocol.handle(ParamSet(name, value, mm.MAV_PARAM_TYPE_REAL32), s)
        assert new is s and out[0].value == pytest.approx(PARAMS[out[0].param_index].get(s))
        assert why in out[1].text and len(out[1].text) <= 50
    new, out = params_protocol.handle(ParamSet("FS_INV_STREAK", 3.0, mm.MAV_PARAM_TYPE_REAL32), s)
    assert new is s and "wrong type" in out[1].text
    assert params_protocol.handle(ParamRequestRead("NO_SUCH"), s)[1] == []
    assert params_protocol.handle(ParamRequestRead("", 2), s)[1][0].param_id == PARAMS[2].name
    assert all(len(p.name) <= 16 for p in PARAMS)


def test_offboard_needs_streaming_setpoints_and_the_stamp_rule(vehicle):
    """A PX4-style client (MAVSDK's ids) stamps with its own clock: not checked for staleness,
    flown only after DO_SET_MODE OFFBOARD. The edge's vehicle-clock stamps are still checked."""
    server, gcs = vehicle
    client = MavEndpoint.connect(f"udpout:127.0.0.1:{server.ep.link.local_port}", 245, 190)
    try:
        command(gcs, mm.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        ack, _ = command(gcs, mm.MAV_CMD_DO_SET_MODE, 129.0, 6.0, 0.0)
        assert ack.result == MavResult.DENIED, "no setpoints streaming yet"
        own_clock = SetAttitudeTarget(987_654_321, LEVEL, 0.55)  # far from the vehicle's clock
        for _ in range(10):
            client.send(own_clock)
            collect(gcs, 0.02)
        assert server.core.counters.refused.get("not_offboard", 0) >= 5
        assert server.core.fs.mode is Mode.IDLE and server.core.applied_thrust == 0.0
        client.send(own_clock)
        ack, got = command(gcs, mm.MAV_CMD_DO_SET_MODE, 129.0, 6.0, 0.0)
        assert ack.result == MavResult.ACCEPTED
        for _ in range(10):
            client.send(own_clock)
            got += collect(gcs, 0.02)
        assert [h.custom_mode for h in of(got, Heartbeat)] == [px4.OFFBOARD]
        assert server.core.fs.mode is Mode.EDGE
        assert server.core.applied_thrust == pytest.approx(0.55)
        assert "stale" not in server.core.counters.refused
        # The edge (vehicle-clock sender) with an old stamp is refused as stale.
        gcs.send(SetAttitudeTarget(max(0, int(server.core.t_sim_s * 1000) - 1000), LEVEL, 0.5))
        got = collect(gcs, 0.1)
        assert server.core.counters.refused.get("stale", 0) == 1
        # The client's setpoints stop: the failsafe holds (AUTO.LOITER), as PX4 on offboard loss.
        got = collect(
            gcs, 1.0, until=lambda m: isinstance(m, Heartbeat) and m.custom_mode != px4.OFFBOARD
        )
        assert of(got, Heartbeat)[-1].custom_mode == px4.AUTO_LOITER
        assert server.core.fs.mode is Mode.HOLD
    finally:
        client.close()
