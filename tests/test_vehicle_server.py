"""The vehicle's MAVLink endpoint over real UDP on loopback: streams, commands, type_mask, hold."""

import dataclasses
import threading
import time

import numpy as np
import pytest

from failsafe.monitor import FailsafeConfig, Mode
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.messages import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    AttitudeTarget,
    AttitudeTypeMask,
    CommandAck,
    CommandLong,
    Heartbeat,
    LocalPositionNed,
    MavResult,
    SetAttitudeTarget,
    StatusText,
    Timesync,
)
from vehicle_sim.realtime import VehicleServer
from vehicle_sim.settings import VehicleConfig
from vehicle_sim.telemetry import MODE_NUMBER, rate_due, rates_due

pytestmark = [pytest.mark.realtime, pytest.mark.timing]

LEVEL = (1.0, 0.0, 0.0, 0.0)


@pytest.fixture
def start_vehicle():
    """Starts a vehicle server thread on loopback; returns (server, our endpoint)."""
    started = []

    def start(fs_cfg: FailsafeConfig | None = None):
        fs_cfg = fs_cfg or FailsafeConfig()
        gcs = MavEndpoint.connect("udpin:127.0.0.1:0", 255, 191)
        ep = MavEndpoint.connect(f"udpout:127.0.0.1:{gcs.link.local_port}", 1, 1)
        server = VehicleServer(VehicleConfig(), fs_cfg, ep)
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        started.append((server, thread, ep, gcs))
        return server, gcs

    yield start
    for server, thread, ep, gcs in started:
        server.stop()
        thread.join(5)
        ep.close()
        gcs.close()


@pytest.fixture
def vehicle(start_vehicle):
    # A long link timeout so that the timing of the test's own command stream cannot trip it.
    return start_vehicle(FailsafeConfig(link_timeout_s=2.0))


def collect(gcs, seconds, until=None):
    out = []
    end = time.monotonic() + seconds
    while (remaining := end - time.monotonic()) > 0:
        for m in gcs.poll(min(0.02, remaining)):
            out.append(m)
            if until and until(m.msg):
                return out
    return out


def command(gcs, cmd, params):
    gcs.send(CommandLong(cmd, params))
    got = collect(gcs, 2.0, until=lambda m: isinstance(m, CommandAck))
    acks = [m.msg for m in got if isinstance(m.msg, CommandAck)]
    assert acks, "no COMMAND_ACK"
    return acks[-1]


def test_streams_and_rates(vehicle):
    _, gcs = vehicle
    msgs = collect(gcs, 2.5)
    pos = [m for m in msgs if isinstance(m.msg, LocalPositionNed)]
    hb = [m for m in msgs if isinstance(m.msg, Heartbeat)]
    assert 2.5 * 50 * 0.85 <= len(pos) <= 2.5 * 50 * 1.1
    assert 2 <= len(hb) <= 4
    assert all(m.sysid == 1 and m.compid == 1 for m in msgs)
    stamps = [m.msg.time_boot_ms for m in pos]
    assert stamps == sorted(stamps) and all(
        b - a == 20 for a, b in zip(stamps, stamps[1:], strict=False)
    )


def test_timesync_answered_on_vehicle_clock(vehicle):
    _, gcs = vehicle
    collect(gcs, 0.3)
    gcs.send(Timesync(0, 42))
    got = collect(gcs, 1.0, until=lambda m: isinstance(m, Timesync))
    reply = [m.msg for m in got if isinstance(m.msg, Timesync)][-1]
    assert reply.ts1_ns == 42 and 0 < reply.tc1_ns < 10e9


def test_arm_unsupported_and_disarm_rules(vehicle):
    server, gcs = vehicle
    collect(gcs, 0.3)
    assert (
        command(gcs, MAV_CMD_COMPONENT_ARM_DISARM, (1.0,) + (0.0,) * 6).result == MavResult.ACCEPTED
    )
    assert server.core.armed
    assert command(gcs, 31000, (0.0,) * 7).result == MavResult.UNSUPPORTED
    assert command(gcs, MAV_CMD_COMPONENT_ARM_DISARM, (0.0,) * 7).result == MavResult.ACCEPTED
    assert not server.core.armed


def fresh(server, cmd):
    """The command stamped with the vehicle's clock now, as the edge does."""
    return dataclasses.replace(cmd, time_boot_ms=int(server.core.t_sim_s * 1000))


def echo_after(gcs, cmd, seconds=0.3, server=None):
    """The applied command (ATTITUDE_TARGET echo) after streaming `cmd` for `seconds`."""
    got = []
    for _ in range(int(seconds / 0.02)):
        gcs.send(fresh(server, cmd) if server else cmd)
        got += collect(gcs, 0.02)
    got += collect(gcs, 0.03)
    return [m.msg for m in got if isinstance(m.msg, AttitudeTarget)][-1]


def test_type_mask_and_bad_numbers_are_refused_whole(vehicle):
    server, gcs = vehicle
    collect(gcs, 0.3)
    command(gcs, MAV_CMD_COMPONENT_ARM_DISARM, (1.0,) + (0.0,) * 6)
    good = SetAttitudeTarget(0, LEVEL, 0.3)
    assert echo_after(gcs, good, server=server).thrust_norm == pytest.approx(0.3)
    bad = [
        (
            SetAttitudeTarget(
                0, (0.0, 1.0, 0.0, 0.0), 0.45, type_mask=7 | AttitudeTypeMask.ATTITUDE_IGNORE
            ),
            "attitude_ignored",
        ),
        (
            SetAttitudeTarget(
                0, (0.0, 1.0, 0.0, 0.0), 0.45, type_mask=7 | AttitudeTypeMask.THROTTLE_IGNORE
            ),
            "throttle_ignored",
        ),
        (SetAttitudeTarget(0, LEVEL, float("nan")), "non_finite"),
        (SetAttitudeTarget(0, (float("inf"), 0, 0, 0), 0.45), "non_finite"),
        (SetAttitudeTarget(0, LEVEL, 1.5), "thrust_out_of_range"),
        (SetAttitudeTarget(0, (2.0, 0, 0, 0), 0.45), "quaternion_not_unit"),
        (SetAttitudeTarget(0, LEVEL, 0.45, target_system=9), "wrong_target"),
    ]
    for msg, reason in bad:
        echo_after(gcs, good, 0.1, server)
        before = server.core.counters.refused.get(reason, 0)
        echo = echo_after(gcs, msg, 0.1, server)
        # Nothing of a refused command is applied: neither its thrust nor its attitude.
        assert echo.thrust_norm == pytest.approx(0.3) and echo.q_ned == pytest.approx(LEVEL)
        assert server.core.counters.refused.get(reason, 0) > before, reason


def test_link_loss_makes_the_vehicle_hold_its_altitude(start_vehicle):
    server, gcs = start_vehicle(FailsafeConfig())
    collect(gcs, 0.3)
    command(gcs, MAV_CMD_COMPONENT_ARM_DISARM, (1.0,) + (0.0,) * 6)
    end = time.monotonic() + 1.5  # climb gently: 6 % above hover thrust
    while time.monotonic() < end:
        gcs.send(fresh(server, SetAttitudeTarget(0, LEVEL, 0.53)))
        collect(gcs, 0.02)
    t_last_cmd = server.core.t_sim_s
    z0 = server.core.state[2]
    assert z0 < -0.3, "should be airborne"
    msgs = collect(gcs, 2.5)
    texts = [m.msg.text for m in msgs if isinstance(m.msg, StatusText)]
    assert any("EDGE->HOLD" in t for t in texts)
    hb = [m.msg for m in msgs if isinstance(m.msg, Heartbeat)]
    assert hb[-1].custom_mode == MODE_NUMBER[Mode.HOLD]
    heights = [-m.msg.pos_ned_m[2] for m in msgs if isinstance(m.msg, LocalPositionNed)]
    # Held, not fallen: the climb's momentum is braked within 0.5 m and it never drops.
    assert min(heights) > -z0 - 0.3 and max(heights) < -z0 + 0.5
    assert server.core.fs.since_s - t_last_cmd <= FailsafeConfig().link_timeout_s + 0.05


@pytest.mark.parametrize("rate_hz", [0.0, -1.0, 1.0, 3.0, 7.0, 50.0, 100.0, 133.0, 400.0])
def test_rates_due_on_an_array_is_rate_due_on_each_tick(rate_hz):
    """Lockstep asks which ticks of a period the core emits on in one go (`rates_due`); it
    must be `rate_due` tick by tick, rates that do not divide the physics rate included."""
    physics_hz = VehicleConfig().params.physics_rate_hz
    ks = np.arange(1, 20_001)
    want = [rate_due(int(k), rate_hz, physics_hz) for k in ks]
    assert rates_due(ks.astype(float), rate_hz, physics_hz).tolist() == want
    assert any(want) == (rate_hz > 0)
