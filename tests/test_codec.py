"""The pure codec: round trips, MAVLink 2 on the wire, and what bad bytes do (no sockets)."""

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavlink_bridge import messages as mm
from mavlink_bridge.codec import MavCodec
from mavlink_bridge.messages import (
    Attitude,
    AttitudeTarget,
    CommandAck,
    CommandLong,
    Heartbeat,
    LocalPositionNed,
    SetAttitudeTarget,
    StatusText,
    SysStatus,
    Timesync,
    Unhandled,
)

f32 = st.floats(-1e3, 1e3, width=32)


def roundtrip(msg, sender=(255, 191), receiver=(1, 1)):
    tx, rx = MavCodec(*sender), MavCodec(*receiver)
    data = tx.encode(msg)
    assert data[0] == 0xFD, "must be a MAVLink 2 frame"
    out = rx.decode_datagram(data, t_rx_ns=123)
    assert len(out) == 1
    assert out[0].sysid == sender[0] and out[0].compid == sender[1] and out[0].t_rx_ns == 123
    return out[0].msg


@pytest.mark.parametrize(
    "msg",
    [
        Heartbeat(base_mode=129, custom_mode=2, system_status=4),
        LocalPositionNed(1234, (1.0, -2.0, -1.0), (0.5, 0.25, -0.125)),
        Attitude(99, 0.125, -0.25, 1.5, (0.5, 0.0, -0.5)),
        SetAttitudeTarget(4321, (1.0, 0.0, 0.0, 0.0), 0.5),
        AttitudeTarget(7, (0.5, 0.5, 0.5, 0.5), 0.25),
        SysStatus(load_permille=250, errors_comm=3),
        SysStatus(sensors_present=0x1020FC2F, sensors_enabled=0x1020002F, sensors_health=7),
        mm.GlobalPositionInt(10, 473977420, 85455940, 490000, 2000, (10, -20, 5), 35999),
        mm.GpsRawInt(1_000_000, 3, 473977420, 85455940, 488000, 70, 100, 120, 9000, 10),
        mm.HomePosition((0.0, 1.5, -0.5), time_usec=9, lat_e7=1, lon_e7=-2, alt_mm=488000),
        mm.MissionRequestList(mission_type=1),
        mm.MissionCount(4, 0, 245, 190),
        mm.MissionRequest(2, 0, as_int=True, target_system=245, target_component=190),
        mm.MissionRequest(0, 2, as_int=False, target_system=255, target_component=230),
        mm.MissionItem(1, 6, 16, (0.0, 0.5, 0.0, 0.0), 473977420, 85455940, 2.5, as_int=True),
        mm.MissionItem(0, 3, 16, (0.0,) * 4, 47.25, 8.5, 2.0, current=1, as_int=False),
        mm.MissionAck(0, 0, 245, 190),
        mm.MissionClearAll(255),
        mm.MissionSetCurrent(3),
        mm.MissionCurrent(2, 4),
        mm.MissionItemReached(1),
        mm.FileTransfer(bytes([1, 0, 0, 0]) + bytes(247), 1, 1),
        Timesync(0, 123456789012345),
        CommandLong(400, (1.0, 0, 0, 0, 0, 0, 0)),
        CommandAck(400, 0, 255, 191),
        StatusText(4, "EDGE->HOLD: no command"),
    ],
)
def test_round_trip_exact(msg):
    assert roundtrip(msg) == msg


@given(st.integers(0, 2**32 - 1), f32, f32, f32, f32, f32, f32)
def test_local_position_round_trip_property(t, x, y, z, vx, vy, vz):
    got = roundtrip(LocalPositionNed(t, (x, y, z), (vx, vy, vz)))
    assert got.time_boot_ms == t
    assert got.pos_ned_m == pytest.approx((x, y, z)) and got.vel_ned_mps == pytest.approx(
        (vx, vy, vz)
    )


def test_nan_travels_so_the_receiver_can_refuse_it():
    got = roundtrip(SetAttitudeTarget(1, (1.0, 0.0, 0.0, 0.0), math.nan))
    assert math.isnan(got.thrust_norm)


def test_sequence_number_advances():
    c = MavCodec(1, 1)
    a, b = c.encode(Heartbeat()), c.encode(Heartbeat())
    assert (b[4] - a[4]) % 256 == 1


def test_truncated_datagram_is_counted_and_does_not_poison_the_next():
    tx, rx = MavCodec(255, 191), MavCodec(1, 1)
    frame = tx.encode(SetAttitudeTarget(5, (1.0, 0, 0, 0), 0.5))
    assert rx.decode_datagram(frame[:12], 1) == []
    assert rx.stats.bad == {"truncated": 1}
    good = rx.decode_datagram(frame, 2)
    assert len(good) == 1 and good[0].msg.time_boot_ms == 5


def test_bit_flip_is_a_crc_error():
    tx, rx = MavCodec(255, 191), MavCodec(1, 1)
    frame = bytearray(tx.encode(SetAttitudeTarget(5, (1.0, 0, 0, 0), 0.5)))
    frame[15] ^= 0x40
    assert rx.decode_datagram(bytes(frame), 1) == []
    assert rx.stats.bad.get("bad_crc") == 1


def test_unknown_message_type_is_unhandled_not_an_error():
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None, 7, 1)
    frame = mav.scaled_pressure_encode(1, 1013.0, 0.1, 2000).pack(mav)
    out = MavCodec(1, 1).decode_datagram(bytes(frame), 0)
    assert out[0].msg == Unhandled("SCALED_PRESSURE")


def test_system_time_round_trips_with_its_microsecond_wall_clock():
    from mavlink_bridge.messages import SystemTime

    msg = SystemTime(time_unix_usec=1_797_000_000_123_456, time_boot_ms=4_000_000_123)
    out = MavCodec(1, 1).decode_datagram(MavCodec(2, 1).encode(msg), 0)
    assert out[0].msg == msg


@settings(max_examples=300)
@given(st.binary(max_size=300))
def test_random_bytes_never_raise(data):
    rx = MavCodec(1, 1)
    rx.decode_datagram(data, 0)
    rx.decode_datagram(b"\xfd" + data, 0)


def test_every_mangled_datagram_is_either_decoded_or_counted_bad():
    rng = random.Random(1)
    tx, rx = MavCodec(255, 191), MavCodec(1, 1)
    frame = tx.encode(SetAttitudeTarget(5, (1.0, 0, 0, 0), 0.5))
    unaccounted = 0
    for _ in range(2000):
        b = bytearray(frame)
        for _ in range(rng.randint(1, 3)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        bad_before = sum(rx.stats.bad.values())
        got = rx.decode_datagram(bytes(b[: rng.randint(1, len(b))]), 0)
        if not got and sum(rx.stats.bad.values()) == bad_before:
            unaccounted += 1
    assert rx.stats.datagrams == 2000
    assert unaccounted == 0


def test_the_crc_is_computed_natively():
    """pymavlink falls back to a Python CRC loop (~10 us a frame, twice per message on the
    lockstep's critical path) unless fastcrc is installed: a dependency, so it must be in use."""
    from pymavlink.generator import mavcrc

    assert mavcrc.mcrf4xx is not None
    frame = bytes(range(60))
    assert mavcrc.x25crc(frame).crc == mavcrc.x25crc_slow(frame).crc
