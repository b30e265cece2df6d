"""What SYS_STATUS says of the vehicle's sensors and controllers, from the simulator's state.

A healthy vehicle reports what a healthy PX4 SITL quadrotor does: gyro, accelerometer,
magnetometer, barometer and GPS present, enabled and healthy, the AHRS (the attitude and
position estimate), the controllers, the geofence and the pre-arm check. Bits go off truthfully:
a sensor failed (by settings or MAV_CMD_INJECT_FAILURE, as in PX4 SITL) is unhealthy, and the
estimate it feeds with it; the controllers and motor outputs are enabled only while armed; the
geofence is unhealthy while the vehicle is outside it; the pre-arm check fails while a sensor
has failed or the onboard failsafe is flying (HOLD, LAND). MAVSDK reads these bits for its
health (GPS present and healthy: global and local position ok; PREARM_CHECK healthy: armable).
Pure functions; no I/O.
"""

from __future__ import annotations

from collections.abc import Iterable

from failsafe.monitor import Mode
from mavlink_bridge import messages as mm
from vehicle_sim.commands import Outcome, accepted, denied

# Sensors that can fail, by the names the settings use, with their SYS_STATUS bit.
SENSORS = {
    "gyro": mm.SENSOR_3D_GYRO,
    "accel": mm.SENSOR_3D_ACCEL,
    "mag": mm.SENSOR_3D_MAG,
    "baro": mm.SENSOR_ABSOLUTE_PRESSURE,
    "gps": mm.SENSOR_GPS,
}
# MAV_CMD_INJECT_FAILURE param1 (FAILURE_UNIT_SENSOR_*) -> our sensor name.
FAILURE_UNITS = {0: "gyro", 1: "accel", 2: "mag", 3: "baro", 4: "gps"}
FAILURE_TYPE_OK = 0
FAILURE_TYPE_OFF = 1

CONTROLLERS = (
    mm.SENSOR_ANGULAR_RATE_CONTROL
    | mm.SENSOR_ATTITUDE_STABILIZATION
    | mm.SENSOR_YAW_POSITION
    | mm.SENSOR_Z_ALTITUDE_CONTROL
    | mm.SENSOR_XY_POSITION_CONTROL
    | mm.SENSOR_MOTOR_OUTPUTS
)
ALWAYS = mm.SENSOR_AHRS | mm.SENSOR_GEOFENCE | mm.SENSOR_BATTERY | mm.SENSOR_PREARM_CHECK
PRESENT = sum(SENSORS.values()) | CONTROLLERS | ALWAYS
FAILSAFE_FLYING = (Mode.HOLD, Mode.LAND)


def check_sensor_names(names: Iterable[str], key: str) -> None:
    for name in names:
        if name not in SENSORS:
            raise ValueError(f"{key}: {name!r} is not one of {sorted(SENSORS)}")


def prearm_refusal(failed: Iterable[str], fs_mode: Mode) -> str | None:
    """Why the pre-arm check fails (None: it passes)."""
    failed = sorted(failed)
    if failed:
        return "preflight: " + ", ".join(failed) + " failed"
    if fs_mode in FAILSAFE_FLYING:
        return f"preflight: failsafe {fs_mode.value}"
    return None


def sensor_bits(
    failed: Iterable[str], fs_mode: Mode, armed: bool, outside_fence: bool
) -> tuple[int, int, int]:
    """(present, enabled, health) bit sets of SYS_STATUS."""
    failed = set(failed)
    enabled = PRESENT if armed else PRESENT & ~CONTROLLERS
    health = PRESENT
    for name in failed:
        health &= ~SENSORS[name]
    if failed & {"gyro", "accel"}:
        health &= ~mm.SENSOR_AHRS  # no attitude estimate without the IMU
    if outside_fence:
        health &= ~mm.SENSOR_GEOFENCE
    if prearm_refusal(failed, fs_mode) is not None:
        health &= ~mm.SENSOR_PREARM_CHECK
    return PRESENT, enabled, health


def inject_failure(failed: set[str], unit: float, kind: float) -> Outcome:
    """MAV_CMD_INJECT_FAILURE (PX4 SITL's) on `failed`: a sensor off (FAILURE_TYPE_OFF) or
    back (FAILURE_TYPE_OK). An accepted outcome's reason is the news, for a STATUSTEXT."""
    name = FAILURE_UNITS.get(int(unit)) if unit == unit else None
    if name is None:
        return denied(f"inject failure: unit {unit} not simulated")
    if kind == FAILURE_TYPE_OFF:
        failed.add(name)
    elif kind == FAILURE_TYPE_OK:
        failed.discard(name)
    else:
        return denied(f"inject failure: type {kind} not simulated")
    out = accepted()
    out.reason = f"{name} {'failed' if name in failed else 'restored'}"
    return out
