"""MAVLink 2 signing: the key file, and unsigned / wrong-key / replayed commands refused 100 %."""

import dataclasses
import os
import threading
import time

import pytest

from failsafe.monitor import FailsafeConfig
from mavlink_bridge.codec import MavCodec
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.messages import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    AttitudeTarget,
    CommandAck,
    CommandLong,
    LocalPositionNed,
    SetAttitudeTarget,
)
from mavlink_bridge.signing import SigningError, SigningKey, load_key, write_key
from vehicle_sim.realtime import VehicleServer
from vehicle_sim.settings import VehicleConfig

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))
VEHICLE_KEY = SigningKey(KEY, unsigned_allowed=frozenset({0, 111}))
CMD = SetAttitudeTarget(1000, (1.0, 0.0, 0.0, 0.0), 0.3)


def test_key_file_rules(tmp_path):
    p = tmp_path / "key"
    assert write_key(p, KEY) == KEY and load_key(p) == KEY
    os.chmod(p, 0o644)
    with pytest.raises(SigningError, match="accessible by group/others.*chmod 600"):
        load_key(p)
    p.write_bytes(b"short")
    os.chmod(p, 0o600)
    with pytest.raises(SigningError, match="32 raw bytes or 64 hex"):
        load_key(p)
    raw = tmp_path / "raw"
    raw.write_bytes(KEY)
    os.chmod(raw, 0o600)
    assert load_key(raw) == KEY
    assert KEY.hex() not in repr(SigningKey(KEY)) and "fingerprint" in repr(SigningKey(KEY))


def test_refusals_by_reason_and_signed_accepted():
    vehicle = MavCodec(1, 1, VEHICLE_KEY)
    edge = MavCodec(255, 191, SigningKey(KEY))
    for i in range(50):
        assert (
            len(vehicle.decode_datagram(edge.encode(dataclasses.replace(CMD, time_boot_ms=i)), 0))
            == 1
        )
    captured = edge.encode(CMD)
    assert len(vehicle.decode_datagram(captured, 0)) == 1
    unsigned, wrong = MavCodec(255, 191), MavCodec(255, 191, SigningKey(OTHER))
    for _ in range(100):
        assert vehicle.decode_datagram(unsigned.encode(CMD), 0) == []
        assert vehicle.decode_datagram(wrong.encode(CMD), 0) == []
        assert vehicle.decode_datagram(captured, 0) == []  # the same signed packet again
    assert vehicle.stats.bad == {"unsigned": 100, "wrong_key": 100, "replayed": 100}


def test_a_forged_future_timestamp_does_not_lock_out_the_real_edge():
    vehicle = MavCodec(1, 1, VEHICLE_KEY)
    edge = MavCodec(255, 191, SigningKey(KEY))
    assert vehicle.decode_datagram(edge.encode(CMD), 0)
    forger = MavCodec(255, 191, SigningKey(OTHER))
    forger._mav.signing.timestamp = 2**47  # far in the future
    assert vehicle.decode_datagram(forger.encode(CMD), 0) == []
    # pymavlink alone would now reject every genuine frame as "old timestamp".
    assert len(vehicle.decode_datagram(edge.encode(CMD), 0)) == 1


def test_signed_telemetry_stays_readable_by_an_unsigned_observer():
    vehicle = MavCodec(1, 1, VEHICLE_KEY)
    frame = vehicle.encode(LocalPositionNed(5, (1.0, 2.0, -3.0), (0.0, 0.0, 0.0)))
    got = MavCodec(200, 1).decode_datagram(frame, 0)
    assert got[0].msg.pos_ned_m == (1.0, 2.0, -3.0)


@pytest.fixture
def signed_vehicle():
    gcs = MavEndpoint.connect("udpin:127.0.0.1:0", 255, 191, SigningKey(KEY))
    ep = MavEndpoint.connect(f"udpout:127.0.0.1:{gcs.link.local_port}", 1, 1, VEHICLE_KEY)
    server = VehicleServer(VehicleConfig(), FailsafeConfig(link_timeout_s=2.0), ep)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    yield server, gcs
    server.stop()
    thread.join(5)
    ep.close()
    gcs.close()


def drain(ep, seconds):
    out, end = [], time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        out += ep.poll(min(left, 0.02))
    return out


@pytest.mark.realtime
def test_over_udp_only_signed_commands_are_flown(signed_vehicle):
    server, gcs = signed_vehicle
    drain(gcs, 0.3)  # the vehicle's telemetry (signed) reaches us; it now knows our address
    arm = CommandLong(MAV_CMD_COMPONENT_ARM_DISARM, (1.0,) + (0.0,) * 6)
    # An unsigned arm from the same ids: refused before it reaches the command handler.
    raw = MavEndpoint(gcs.link, 255, 191)
    raw.send(arm)
    assert not any(isinstance(m.msg, CommandAck) for m in drain(gcs, 0.3)) and not server.core.armed
    gcs.send(arm)
    assert any(isinstance(m.msg, CommandAck) for m in drain(gcs, 0.5)) and server.core.armed

    def stamped(thrust):
        return SetAttitudeTarget(int(server.core.t_sim_s * 1000), (1.0, 0.0, 0.0, 0.0), thrust)

    wrong = MavEndpoint(gcs.link, 255, 191, SigningKey(OTHER))
    captured = []
    for _ in range(20):
        frame = gcs.codec.encode(stamped(0.3))
        captured.append(frame)
        gcs.link.send(frame)
        drain(gcs, 0.01)
    applied = server.core.counters.commands_applied
    for frame in captured:  # replay the captured signed packets ...
        gcs.link.send(frame)
    for _ in range(20):  # ... and try unsigned and wrong-key ones with another thrust
        raw.send(stamped(0.45))
        wrong.send(stamped(0.45))
    got = drain(gcs, 0.3)
    assert server.core.counters.commands_applied == applied
    bad = server.ep.stats.bad
    assert bad.get("replayed") == 20 and bad.get("unsigned") == 21 and bad.get("wrong_key") == 20
    echoes = [m.msg for m in got if isinstance(m.msg, AttitudeTarget)]
    assert echoes and all(abs(e.thrust_norm - 0.3) < 1e-6 for e in echoes)


def test_degenerate_and_unusable_key_files_are_refused(tmp_path):
    for byte in (0x00, 0xFF):
        p = tmp_path / f"key{byte}"
        write_key(p, bytes([byte]) * 32)
        with pytest.raises(SigningError, match=rf"{p}: signing key is 32 times the byte 0x"):
            load_key(p)
    with pytest.raises(SigningError, match="not a secret"):
        SigningKey(bytes(32))
    d = tmp_path / "dir"
    d.mkdir(mode=0o700)
    with pytest.raises(SigningError, match=r"dir: is a directory, not a signing key file"):
        load_key(d)
