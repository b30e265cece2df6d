"""pymavlink's decoded messages -> our dataclasses: the inbound half of the codec
(mavlink_bridge/codec.py), one case per message we use."""

from __future__ import annotations

from collections.abc import Iterable

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.codec_trajectory import trajectory_decode
from mavlink_bridge.messages import (
    Attitude,
    AttitudeTarget,
    AutopilotVersion,
    CommandAck,
    CommandInt,
    CommandLong,
    ExtendedSysState,
    FileTransfer,
    GlobalPositionInt,
    GpsRawInt,
    Heartbeat,
    HomePosition,
    LocalPositionNed,
    Message,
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
    SetAttitudeTarget,
    StatusText,
    SysStatus,
    SystemTime,
    Timesync,
    Unhandled,
)


def _tuple(values: Iterable[float]) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


def _text(field: str | bytes) -> str:
    text = field if isinstance(field, str) else bytes(field).decode("utf-8", "replace")
    return text.rstrip("\x00")


def from_mavlink(m: mavlink2.MAVLink_message) -> Message:
    """A decoded pymavlink message as our dataclass (Unhandled for one we do not use)."""
    match m.get_type():
        case "HEARTBEAT":
            return Heartbeat(m.type, m.autopilot, m.base_mode, m.custom_mode, m.system_status)
        case "LOCAL_POSITION_NED":
            return LocalPositionNed(m.time_boot_ms, (m.x, m.y, m.z), (m.vx, m.vy, m.vz))
        case "ATTITUDE":
            return Attitude(
                m.time_boot_ms, m.roll, m.pitch, m.yaw, (m.rollspeed, m.pitchspeed, m.yawspeed)
            )
        case "SET_ATTITUDE_TARGET":
            return SetAttitudeTarget(
                time_boot_ms=m.time_boot_ms,
                q_ned=_tuple(m.q),  # type: ignore[arg-type]
                thrust_norm=float(m.thrust),
                type_mask=m.type_mask,
                target_system=m.target_system,
                target_component=m.target_component,
                body_rates_frd_radps=(m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate),
            )
        case "ATTITUDE_TARGET":
            return AttitudeTarget(
                time_boot_ms=m.time_boot_ms,
                q_ned=_tuple(m.q),  # type: ignore[arg-type]
                thrust_norm=float(m.thrust),
                type_mask=m.type_mask,
                body_rates_frd_radps=(m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate),
            )
        case "SYS_STATUS":
            return SysStatus(
                m.load, m.voltage_battery, m.battery_remaining, m.drop_rate_comm, m.errors_comm,
                m.onboard_control_sensors_present, m.onboard_control_sensors_enabled,
                m.onboard_control_sensors_health,
            )  # fmt: skip
        case "TIMESYNC":
            return Timesync(m.tc1, m.ts1)
        case "SYSTEM_TIME":
            return SystemTime(m.time_unix_usec, m.time_boot_ms)
        case "COMMAND_LONG":
            return CommandLong(
                command=m.command,
                params=(m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7),
                target_system=m.target_system,
                target_component=m.target_component,
                confirmation=m.confirmation,
            )
        case "COMMAND_ACK":
            return CommandAck(m.command, m.result, m.target_system, m.target_component)
        case "STATUSTEXT":
            return StatusText(m.severity, _text(m.text))
        case "COMMAND_INT":
            return CommandInt(
                command=m.command,
                params=(m.param1, m.param2, m.param3, m.param4),
                x=m.x,
                y=m.y,
                z=m.z,
                frame=m.frame,
                target_system=m.target_system,
                target_component=m.target_component,
            )
        case "EXTENDED_SYS_STATE":
            return ExtendedSysState(m.landed_state, m.vtol_state)
        case "AUTOPILOT_VERSION":
            return AutopilotVersion(
                m.capabilities, m.flight_sw_version, m.uid, m.vendor_id, m.product_id
            )
        case "HOME_POSITION":
            return HomePosition(
                (m.x, m.y, m.z),
                _tuple(m.q),
                m.time_usec,
                m.latitude,
                m.longitude,
                m.altitude,  # type: ignore[arg-type]
            )
        case "GLOBAL_POSITION_INT":
            return GlobalPositionInt(
                m.time_boot_ms, m.lat, m.lon, m.alt, m.relative_alt, (m.vx, m.vy, m.vz), m.hdg
            )
        case "GPS_RAW_INT":
            return GpsRawInt(
                m.time_usec, m.fix_type, m.lat, m.lon, m.alt, m.eph, m.epv, m.vel, m.cog,
                m.satellites_visible, m.h_acc, m.v_acc,
            )  # fmt: skip
        case "MISSION_REQUEST_LIST":
            return MissionRequestList(m.mission_type, m.target_system, m.target_component)
        case "MISSION_COUNT":
            return MissionCount(m.count, m.mission_type, m.target_system, m.target_component)
        case "MISSION_REQUEST_INT" | "MISSION_REQUEST":
            as_int = m.get_type() == "MISSION_REQUEST_INT"
            return MissionRequest(
                m.seq, m.mission_type, as_int, m.target_system, m.target_component
            )
        case "MISSION_ITEM_INT" | "MISSION_ITEM":
            return MissionItem(
                seq=m.seq, frame=m.frame, command=m.command,
                params=(m.param1, m.param2, m.param3, m.param4), x=m.x, y=m.y, z=m.z,
                current=m.current, autocontinue=m.autocontinue, mission_type=m.mission_type,
                as_int=m.get_type() == "MISSION_ITEM_INT", target_system=m.target_system,
                target_component=m.target_component,
            )  # fmt: skip
        case "MISSION_ACK":
            return MissionAck(m.type, m.mission_type, m.target_system, m.target_component)
        case "MISSION_CLEAR_ALL":
            return MissionClearAll(m.mission_type, m.target_system, m.target_component)
        case "MISSION_SET_CURRENT":
            return MissionSetCurrent(m.seq, m.target_system, m.target_component)
        case "MISSION_CURRENT":
            return MissionCurrent(m.seq, m.total)
        case "MISSION_ITEM_REACHED":
            return MissionItemReached(m.seq)
        case "FILE_TRANSFER_PROTOCOL":
            return FileTransfer(
                bytes(m.payload), m.target_system, m.target_component, m.target_network
            )
        case "PARAM_REQUEST_LIST":
            return ParamRequestList(m.target_system, m.target_component)
        case "PARAM_REQUEST_READ":
            return ParamRequestRead(
                _text(m.param_id), m.param_index, m.target_system, m.target_component
            )
        case "PARAM_SET":
            return ParamSet(
                _text(m.param_id), m.param_value, m.param_type, m.target_system, m.target_component
            )
        case "PARAM_VALUE":
            return ParamValue(
                _text(m.param_id), m.param_value, m.param_type, m.param_count, m.param_index
            )
        case "TRAJECTORY_REPRESENTATION_WAYPOINTS":
            return trajectory_decode(m)
    return Unhandled(m.get_type())
