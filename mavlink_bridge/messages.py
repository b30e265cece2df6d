"""Our own typed messages: what the rest of the system uses instead of pymavlink objects.

Fields keep MAVLink's units and frames (NED, FRD, quaternion w-x-y-z, radians, normalised thrust);
conversion to the paper's model frame happens only in `mavlink_bridge.frames`. `time_boot_ms` is
always the *vehicle's* clock (milliseconds since the vehicle started). Must not import pymavlink.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum, IntFlag

from mavlink_bridge.messages_transfer import (  # noqa: F401 (re-exported)
    MAV_FRAME_GLOBAL,
    MAV_FRAME_GLOBAL_INT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    MAV_FRAME_LOCAL_NED,
    MAV_FRAME_MISSION,
    MAV_MISSION_ACCEPTED,
    MAV_MISSION_DENIED,
    MAV_MISSION_ERROR,
    MAV_MISSION_INVALID,
    MAV_MISSION_INVALID_SEQUENCE,
    MAV_MISSION_NO_SPACE,
    MAV_MISSION_OPERATION_CANCELLED,
    MAV_MISSION_TYPE_ALL,
    MAV_MISSION_TYPE_FENCE,
    MAV_MISSION_TYPE_MISSION,
    MAV_MISSION_TYPE_RALLY,
    MAV_MISSION_UNSUPPORTED,
    MAV_MISSION_UNSUPPORTED_FRAME,
    MissionAck,
    MissionClearAll,
    MissionCount,
    MissionCurrent,
    MissionItem,
    MissionItemReached,
    MissionRequest,
    MissionRequestList,
    MissionSetCurrent,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    ParamValue,
)

# MAVLink enum values we use, named here so that callers need not import pymavlink.
MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5

MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
# PX4's custom_mode: main mode in bits 16-23, sub mode in bits 24-31. OFFBOARD is main mode 6.
PX4_MAIN_MODE_OFFBOARD = 6


def px4_main_mode(custom_mode: int) -> int:
    return (custom_mode >> 16) & 0xFF


MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_DO_SET_MISSION_CURRENT = 224
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_INJECT_FAILURE = 420  # PX4 SITL: param1 FAILURE_UNIT, param2 FAILURE_TYPE
MAV_CMD_MISSION_START = 300
MAV_CMD_GET_HOME_POSITION = 410  # deprecated in favour of REQUEST_MESSAGE, still sent by some GCSs
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520

# Message ids (for SET_MESSAGE_INTERVAL / REQUEST_MESSAGE).
MSG_ID_HEARTBEAT = 0
MSG_ID_SYS_STATUS = 1
MSG_ID_GPS_RAW_INT = 24
MSG_ID_ATTITUDE = 30
MSG_ID_LOCAL_POSITION_NED = 32
MSG_ID_GLOBAL_POSITION_INT = 33
MSG_ID_MISSION_CURRENT = 42
MSG_ID_ATTITUDE_TARGET = 83
MSG_ID_AUTOPILOT_VERSION = 148
MSG_ID_HOME_POSITION = 242
MSG_ID_EXTENDED_SYS_STATE = 245
MSG_ID_TRAJECTORY_REPRESENTATION_WAYPOINTS = 332
# TRAJECTORY_REPRESENTATION_WAYPOINTS holds at most this many points.
TRAJECTORY_MAX_POINTS = 5

MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3
MAV_LANDED_STATE_LANDING = 4

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT = 1
MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT = 2
MAV_PROTOCOL_CAPABILITY_MISSION_INT = 4
MAV_PROTOCOL_CAPABILITY_FTP = 32  # not set: FTP requests are NAKed (vehicle_sim/ftp.py)
MAV_PROTOCOL_CAPABILITY_MISSION_FENCE = 16384
MAV_PROTOCOL_CAPABILITY_MISSION_RALLY = 32768
MAV_PROTOCOL_CAPABILITY_COMMAND_INT = 8
MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET = 64
MAV_PROTOCOL_CAPABILITY_MAVLINK2 = 8192
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE = 16  # how PX4 packs INT32 params
# SYS_STATUS onboard_control_sensors_* bits (MAV_SYS_STATUS_SENSOR).
SENSOR_3D_GYRO = 1
SENSOR_3D_ACCEL = 2
SENSOR_3D_MAG = 4
SENSOR_ABSOLUTE_PRESSURE = 8
SENSOR_GPS = 32
SENSOR_ANGULAR_RATE_CONTROL = 1024
SENSOR_ATTITUDE_STABILIZATION = 2048
SENSOR_YAW_POSITION = 4096
SENSOR_Z_ALTITUDE_CONTROL = 8192
SENSOR_XY_POSITION_CONTROL = 16384
SENSOR_MOTOR_OUTPUTS = 32768
SENSOR_GEOFENCE = 1048576
SENSOR_AHRS = 2097152
SENSOR_BATTERY = 33554432
SENSOR_PREARM_CHECK = 268435456

GPS_FIX_TYPE_NO_FIX = 1
GPS_FIX_TYPE_3D_FIX = 3

# param2 of ARM_DISARM that forces a disarm in flight (MAVLink's documented magic number).
ARM_DISARM_FORCE_MAGIC = 21196.0


class MavResult(IntEnum):
    """MAV_RESULT values for COMMAND_ACK."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class AttitudeTypeMask(IntFlag):
    """ATTITUDE_TARGET_TYPEMASK bits: a set bit means 'ignore this field'."""

    BODY_ROLL_RATE_IGNORE = 1
    BODY_PITCH_RATE_IGNORE = 2
    BODY_YAW_RATE_IGNORE = 4
    THRUST_BODY_SET = 32
    THROTTLE_IGNORE = 64
    ATTITUDE_IGNORE = 128


# What our edge sends: attitude + thrust, body rates ignored (the same mask MAVSDK and PX4 use).
ATTITUDE_THRUST_MASK = (
    AttitudeTypeMask.BODY_ROLL_RATE_IGNORE
    | AttitudeTypeMask.BODY_PITCH_RATE_IGNORE
    | AttitudeTypeMask.BODY_YAW_RATE_IGNORE
)


@dataclass(frozen=True)
class Heartbeat:
    type: int = MAV_TYPE_QUADROTOR
    autopilot: int = MAV_AUTOPILOT_GENERIC
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = MAV_STATE_STANDBY

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass(frozen=True)
class LocalPositionNed:
    time_boot_ms: int
    pos_ned_m: tuple[float, float, float]
    vel_ned_mps: tuple[float, float, float]


@dataclass(frozen=True)
class Attitude:
    """Euler angles (ZYX) of body FRD in NED, and body rates."""

    time_boot_ms: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rates_frd_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SetAttitudeTarget:
    """A command from the edge. `time_boot_ms` carries the vehicle stamp of the state it was
    computed from, so the vehicle can measure the whole loop latency on its own clock."""

    time_boot_ms: int
    q_ned: tuple[float, float, float, float]
    thrust_norm: float
    type_mask: int = int(ATTITUDE_THRUST_MASK)
    target_system: int = 1
    target_component: int = 1
    body_rates_frd_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class AttitudeTarget:
    """The vehicle's echo of the command it applies."""

    time_boot_ms: int
    q_ned: tuple[float, float, float, float]
    thrust_norm: float
    type_mask: int = int(ATTITUDE_THRUST_MASK)
    body_rates_frd_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SysStatus:
    """onboard_control_sensors_*: MAV_SYS_STATUS_SENSOR bit sets (vehicle_sim/health.py)."""

    load_permille: int = 0
    voltage_battery_mv: int = 16000
    battery_remaining_pct: int = 100
    drop_rate_comm_centipct: int = 0
    errors_comm: int = 0
    sensors_present: int = 0
    sensors_enabled: int = 0
    sensors_health: int = 0


@dataclass(frozen=True)
class SystemTime:
    """The sender's wall clock (CLOCK_REALTIME, us since the Unix epoch; 0: unknown) at the
    exact moment its own clock read time_boot_ms."""

    time_unix_usec: int
    time_boot_ms: int


@dataclass(frozen=True)
class Timesync:
    """tc1 == 0: a request stamped ts1 by the sender; tc1 != 0: the answer (tc1 = responder's
    clock, ts1 = the request's ts1 echoed). Both in nanoseconds, each on its own clock."""

    tc1_ns: int
    ts1_ns: int


@dataclass(frozen=True)
class CommandLong:
    command: int
    params: tuple[float, float, float, float, float, float, float] = (0.0,) * 7
    target_system: int = 1
    target_component: int = 1
    confirmation: int = 0


@dataclass(frozen=True)
class CommandAck:
    command: int
    result: int
    target_system: int = 0
    target_component: int = 0


@dataclass(frozen=True)
class StatusText:
    severity: int
    text: str


@dataclass(frozen=True)
class CommandInt:
    """COMMAND_INT: like COMMAND_LONG but x/y are scaled integers (lat/lon * 1e7) and z a float."""

    command: int
    params: tuple[float, float, float, float] = (0.0,) * 4
    x: int = 0
    y: int = 0
    z: float = 0.0
    frame: int = 0
    target_system: int = 1
    target_component: int = 1


@dataclass(frozen=True)
class ExtendedSysState:
    landed_state: int  # MAV_LANDED_STATE
    vtol_state: int = 0  # MAV_VTOL_STATE_UNDEFINED: not a VTOL


@dataclass(frozen=True)
class AutopilotVersion:
    capabilities: int
    flight_sw_version: int  # PX4 layout: major << 24 | minor << 16 | patch << 8 | type
    uid: int = 0
    vendor_id: int = 0
    product_id: int = 0


@dataclass(frozen=True)
class HomePosition:
    """Home in the local NED frame and on the WGS-84 ellipsoid (lat/lon 1e-7 deg, AMSL mm)."""

    pos_ned_m: tuple[float, float, float]
    q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    time_usec: int = 0
    lat_e7: int = 0
    lon_e7: int = 0
    alt_mm: int = 0


@dataclass(frozen=True)
class GlobalPositionInt:
    """The position estimate on the globe: lat/lon in 1e-7 deg, alt AMSL and relative to home
    in mm, NED velocity in cm/s, heading in cdeg (0..35999)."""

    time_boot_ms: int
    lat_e7: int
    lon_e7: int
    alt_mm: int
    relative_alt_mm: int
    vel_ned_cmps: tuple[int, int, int]
    hdg_cdeg: int


@dataclass(frozen=True)
class GpsRawInt:
    """The GNSS receiver's fix (time_usec: vehicle clock, us since boot)."""

    time_usec: int
    fix_type: int
    lat_e7: int
    lon_e7: int
    alt_mm: int
    eph_cm: int = 70  # HDOP * 100
    epv_cm: int = 100
    vel_cmps: int = 0
    cog_cdeg: int = 0
    satellites_visible: int = 10
    h_acc_mm: int = 500
    v_acc_mm: int = 800


@dataclass(frozen=True)
class FileTransfer:
    """FILE_TRANSFER_PROTOCOL: a MAVLink FTP packet (its 251-byte payload)."""

    payload: bytes
    target_system: int = 0
    target_component: int = 0
    target_network: int = 0


@dataclass(frozen=True)
class TrajectoryWaypoints:
    """TRAJECTORY_REPRESENTATION_WAYPOINTS: the edge's plan beside its commands. `time_usec` is
    the vehicle-clock time of the first point (microseconds since the vehicle started); the
    points follow evenly spaced in time (failsafe plan_length_s). Per point: NED position,
    velocity, and acceleration = the planned input's thrust plus gravity (no drag)."""

    time_usec: int
    pos_ned_m: tuple[tuple[float, float, float], ...]
    vel_ned_mps: tuple[tuple[float, float, float], ...]
    acc_ned_mps2: tuple[tuple[float, float, float], ...]
    yaw_rad: tuple[float, ...]


@dataclass(frozen=True)
class Unhandled:
    """A well-formed MAVLink message of a type we do not model."""

    name: str


Message = (
    Heartbeat
    | LocalPositionNed
    | Attitude
    | SetAttitudeTarget
    | AttitudeTarget
    | SysStatus
    | Timesync
    | CommandLong
    | CommandAck
    | CommandInt
    | StatusText
    | ExtendedSysState
    | AutopilotVersion
    | HomePosition
    | GlobalPositionInt
    | GpsRawInt
    | MissionRequestList
    | MissionCount
    | MissionRequest
    | MissionItem
    | MissionAck
    | MissionClearAll
    | MissionSetCurrent
    | MissionCurrent
    | MissionItemReached
    | FileTransfer
    | ParamRequestList
    | ParamRequestRead
    | ParamSet
    | ParamValue
    | TrajectoryWaypoints
    | Unhandled
)


@dataclass(frozen=True)
class Inbound:
    """One decoded message and where/when it came from. `t_rx_ns` is the receiver's monotonic
    clock (CLOCK_MONOTONIC), taken by the kernel when the datagram arrived where available."""

    msg: Message
    sysid: int
    compid: int
    t_rx_ns: int
    signed: bool = False
    seq: int = 0  # MAVLink header sequence number (8-bit, per sender)
    link_id: int | None = None  # a signed frame's link id (which of a system's links sent it)


@dataclass
class DecodeStats:
    """Counts of what arrived and could not be used, per reason."""

    datagrams: int = 0
    datagrams_ok: int = 0  # datagrams that yielded at least one message
    datagrams_bad: int = 0  # datagrams that yielded none (each counted once, under its reason)
    messages: int = 0
    # Signed frames taken without a check because we have no key (pymavlink accepts them).
    signed_unverified: int = 0
    bad: dict[str, int] = field(default_factory=dict)

    def count_bad(self, reason: str) -> None:
        self.bad[reason] = self.bad.get(reason, 0) + 1
