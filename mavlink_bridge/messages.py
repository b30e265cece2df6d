"""Our own typed messages: what the rest of the system uses instead of pymavlink objects.

Fields keep MAVLink's units and frames (NED, FRD, quaternion w-x-y-z, radians, normalised thrust);
conversion to the paper's model frame happens only in `mavlink_bridge.frames`. `time_boot_ms` is
always the *vehicle's* clock (milliseconds since the vehicle started). Must not import pymavlink.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum, IntFlag

# MAVLink enum values we use, named here so that callers need not import pymavlink.
MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5

MAV_CMD_COMPONENT_ARM_DISARM = 400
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
    load_permille: int = 0
    voltage_battery_mv: int = 16000
    battery_remaining_pct: int = 100
    drop_rate_comm_centipct: int = 0
    errors_comm: int = 0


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
    | StatusText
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


@dataclass
class DecodeStats:
    """Counts of what arrived and could not be used, per reason."""

    datagrams: int = 0
    datagrams_ok: int = 0  # datagrams that yielded at least one message
    datagrams_bad: int = 0  # datagrams that yielded none (each counted once, under its reason)
    messages: int = 0
    bad: dict[str, int] = field(default_factory=dict)

    def count_bad(self, reason: str) -> None:
        self.bad[reason] = self.bad.get(reason, 0) + 1
