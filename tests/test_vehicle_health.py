"""What the vehicle says of its health and where it is on the globe, stepped directly (no socket):
SYS_STATUS sensor bits as MAVSDK reads them, their truthful loss (an injected sensor failure,
the failsafe flying, the geofence), the pre-arm check that refuses arming, and the global
position streams (GLOBAL_POSITION_INT, GPS_RAW_INT, HOME_POSITION) at their rates."""

from __future__ import annotations

import math

import pymap3d
import pytest

from failsafe.monitor import FailsafeConfig, Mode
from geometry import geodetic as geo
from mavlink_bridge import messages as mm
from mavlink_bridge.messages import (
    CommandAck,
    CommandLong,
    GlobalPositionInt,
    GpsRawInt,
    HomePosition,
    Inbound,
    MavResult,
    SysStatus,
)
from vehicle_sim import dynamics, health
from vehicle_sim.core import VehicleCore
from vehicle_sim.settings import VehicleConfig

GCS = (245, 190)
ARM = CommandLong(mm.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0))


def inject(unit: int, kind: int) -> CommandLong:
    return CommandLong(mm.MAV_CMD_INJECT_FAILURE, (float(unit), float(kind), 0, 0, 0, 0, 0))


def send(core: VehicleCore, msg, sender=GCS) -> list:
    return core.handle(core.t_sim_s, Inbound(msg, sender[0], sender[1], t_rx_ns=0)).messages


def ack(out: list) -> int:
    return next(m.result for m in out if isinstance(m, CommandAck))


def sys_status(core: VehicleCore) -> SysStatus:
    msg = core.stream_message(mm.MSG_ID_SYS_STATUS)
    assert isinstance(msg, SysStatus)
    return msg


def mavsdk_health(s: SysStatus) -> dict[str, bool]:
    """MAVSDK's reading of SYS_STATUS (telemetry_impl.cpp, process_sys_status)."""

    def ok(bit: int) -> bool:
        return bool(s.sensors_present & bit) and bool(s.sensors_health & bit)

    return {
        "gyro": ok(mm.SENSOR_3D_GYRO),
        "accel": ok(mm.SENSOR_3D_ACCEL),
        "mag": ok(mm.SENSOR_3D_MAG),
        "global_position": ok(mm.SENSOR_GPS),
        "armable": bool(s.sensors_health & mm.SENSOR_PREARM_CHECK),
    }


def test_a_healthy_vehicle_reports_what_mavsdk_needs_for_all_ok():
    core = VehicleCore(VehicleConfig(), FailsafeConfig())
    s = sys_status(core)
    assert all(mavsdk_health(s).values()), mavsdk_health(s)
    assert s.sensors_present & mm.SENSOR_ABSOLUTE_PRESSURE and s.sensors_present & mm.SENSOR_AHRS
    # Disarmed: the controllers and motor outputs are present but not enabled.
    assert not s.sensors_enabled & mm.SENSOR_MOTOR_OUTPUTS
    assert ack(send(core, ARM)) == MavResult.ACCEPTED
    assert sys_status(core).sensors_enabled & mm.SENSOR_MOTOR_OUTPUTS


def test_an_injected_gps_failure_clears_its_bits_stops_the_fix_and_refuses_arming():
    core = VehicleCore(VehicleConfig(), FailsafeConfig())
    assert ack(send(core, inject(4, health.FAILURE_TYPE_OFF))) == MavResult.ACCEPTED
    h = mavsdk_health(sys_status(core))
    assert not h["global_position"] and not h["armable"] and h["gyro"]
    gps = core.stream_message(mm.MSG_ID_GPS_RAW_INT)
    assert isinstance(gps, GpsRawInt) and gps.fix_type == mm.GPS_FIX_TYPE_NO_FIX
    assert core.stream_message(mm.MSG_ID_GLOBAL_POSITION_INT) is None
    assert ack(send(core, ARM)) == MavResult.DENIED and not core.armed
    # Restored: healthy again, and it arms.
    assert ack(send(core, inject(4, health.FAILURE_TYPE_OK))) == MavResult.ACCEPTED
    assert all(mavsdk_health(sys_status(core)).values())
    assert ack(send(core, ARM)) == MavResult.ACCEPTED and core.armed


def test_a_failed_imu_also_clears_the_estimate_and_a_stranger_cannot_inject():
    core = VehicleCore(VehicleConfig(failed_sensors=("gyro",)), FailsafeConfig())
    s = sys_status(core)
    assert not s.sensors_health & mm.SENSOR_3D_GYRO and not s.sensors_health & mm.SENSOR_AHRS
    assert ack(send(core, inject(1, 1), sender=(42, 1))) == MavResult.DENIED
    assert core.failed_sensors == {"gyro"}
    assert ack(send(core, inject(7, 1))) == MavResult.DENIED  # a unit not simulated


def test_the_failsafe_flying_fails_the_prearm_check_and_the_fence_bit_follows_the_fence():
    core = VehicleCore(VehicleConfig(), FailsafeConfig(geofence_radius_m=5.0))
    core.armed = True
    core.park_failsafe(Mode.HOLD, "test")
    s = sys_status(core)
    assert not s.sensors_health & mm.SENSOR_PREARM_CHECK
    assert s.sensors_health & mm.SENSOR_GEOFENCE
    core.state[dynamics.POS] = (8.0, 0.0, -2.0)  # outside the 5 m radius
    assert not sys_status(core).sensors_health & mm.SENSOR_GEOFENCE


def test_global_position_is_the_estimate_on_the_configured_home_at_pymap3ds_coordinates():
    cfg = VehicleConfig(home_lat_deg=-33.8688, home_lon_deg=151.2093, home_alt_m=20.0)
    core = VehicleCore(cfg, FailsafeConfig())
    core.state[dynamics.POS] = (10.0, -4.0, -3.0)
    core.state[dynamics.VEL] = (1.0, 0.5, -0.2)
    g = core.stream_message(mm.MSG_ID_GLOBAL_POSITION_INT)
    assert isinstance(g, GlobalPositionInt)
    lat, lon, alt = pymap3d.ned2geodetic(10.0, -4.0, -3.0, -33.8688, 151.2093, 20.0)
    assert g.lat_e7 == round(lat * 1e7) and g.lon_e7 == round(lon * 1e7)
    assert g.alt_mm == pytest.approx(23000, abs=2) and g.relative_alt_mm == 3000
    assert g.vel_ned_cmps == (100, 50, -20)
    # And back: the NED point the edge flies to from a lat/lon/alt.
    back = geo.geodetic_to_ned(g.lat_e7 / 1e7, g.lon_e7 / 1e7, g.alt_mm / 1e3, core.origin)
    assert back == pytest.approx([10.0, -4.0, -3.0], abs=0.02)
    gps = core.stream_message(mm.MSG_ID_GPS_RAW_INT)
    assert isinstance(gps, GpsRawInt) and gps.fix_type == mm.GPS_FIX_TYPE_3D_FIX
    assert gps.satellites_visible >= 8  # MAVSDK's own threshold for a usable fix


def test_home_is_px4_sitls_default_and_moves_to_where_the_vehicle_arms():
    core = VehicleCore(VehicleConfig(), FailsafeConfig())
    home = core.home_position()
    assert (home.lat_e7, home.lon_e7, home.alt_mm) == (473977420, 85455940, 488000)
    core.state[dynamics.POS] = (0.0, 100.0, 0.0)
    out = send(core, ARM)
    new_home = next(m for m in out if isinstance(m, HomePosition))
    assert new_home.pos_ned_m == pytest.approx((0.0, 100.0, 0.0))
    # 100 m east at 47.4 deg N: about 100 / (111320 * cos(47.4 deg)) deg of longitude.
    dlon = (new_home.lon_e7 - home.lon_e7) / 1e7
    assert dlon == pytest.approx(100 / (111320 * math.cos(math.radians(47.3977))), rel=0.01)


def test_global_streams_go_out_at_px4s_default_rates_and_follow_set_message_interval():
    core = VehicleCore(VehicleConfig(), FailsafeConfig())
    counts: dict[type, int] = {}
    for _ in range(int(4 * core.p.physics_rate_hz)):  # 4 s of vehicle time
        for m in core.step().messages:
            counts[type(m)] = counts.get(type(m), 0) + 1
    assert counts[GlobalPositionInt] == 20 and counts[GpsRawInt] == 4
    assert counts[HomePosition] == 2
    interval = CommandLong(
        mm.MAV_CMD_SET_MESSAGE_INTERVAL, (float(mm.MSG_ID_GLOBAL_POSITION_INT), 1e5, 0, 0, 0, 0, 0)
    )
    assert ack(send(core, interval)) == MavResult.ACCEPTED
    n = sum(
        isinstance(m, GlobalPositionInt)
        for _ in range(int(core.p.physics_rate_hz))
        for m in core.step().messages
    )
    assert n == 10


def test_unknown_failed_sensor_names_are_a_settings_error():
    with pytest.raises(ValueError, match="failed_sensors"):
        VehicleConfig(failed_sensors=("lidar",))
