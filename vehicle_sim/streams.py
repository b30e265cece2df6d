"""The vehicle's telemetry streams and the rate each goes out at: one table, used by the
telemetry (what is due on a tick) and by SET_MESSAGE_INTERVAL (what a client may change).

A stream's rate is SET_MESSAGE_INTERVAL's override when one is set, else its default from the
vehicle settings (PX4's default for the NORMAL link mode where PX4 has one). HEARTBEAT is not a
stream here: it stays at heartbeat_rate_hz, the link's liveness signal is not the client's to tune.
"""

from __future__ import annotations

import math

from mavlink_bridge.messages import (
    MSG_ID_ATTITUDE,
    MSG_ID_ATTITUDE_TARGET,
    MSG_ID_EXTENDED_SYS_STATE,
    MSG_ID_GLOBAL_POSITION_INT,
    MSG_ID_GPS_RAW_INT,
    MSG_ID_HEARTBEAT,
    MSG_ID_HOME_POSITION,
    MSG_ID_LOCAL_POSITION_NED,
    MSG_ID_MISSION_CURRENT,
    MSG_ID_SYS_STATUS,
)
from vehicle_sim.commands import Outcome, accepted, denied
from vehicle_sim.settings import VehicleConfig

# MISSION_CURRENT: PX4 sends it at 1 Hz (and at once on a change); not a setting.
MISSION_CURRENT_RATE_HZ = 1.0

# Every stream, in the order they go out on a tick they share. The first two (the estimate the
# edge flies on) share one noise draw when both are due: see VehicleCore._streams_due.
STREAMS = (
    MSG_ID_LOCAL_POSITION_NED,
    MSG_ID_ATTITUDE,
    MSG_ID_ATTITUDE_TARGET,
    MSG_ID_SYS_STATUS,
    MSG_ID_EXTENDED_SYS_STATE,
    MSG_ID_GLOBAL_POSITION_INT,
    MSG_ID_GPS_RAW_INT,
    MSG_ID_HOME_POSITION,
    MSG_ID_MISSION_CURRENT,
)
OTHER_STREAMS = STREAMS[2:]  # the ones after the estimate


def default_rate_hz(cfg: VehicleConfig, msg_id: int) -> float:
    """A stream's configured rate (SET_MESSAGE_INTERVAL 0 restores it)."""
    table = {
        MSG_ID_SYS_STATUS: cfg.sys_status_rate_hz,
        MSG_ID_EXTENDED_SYS_STATE: cfg.extended_sys_state_rate_hz,
        MSG_ID_GLOBAL_POSITION_INT: cfg.global_position_rate_hz,
        MSG_ID_GPS_RAW_INT: cfg.gps_raw_rate_hz,
        MSG_ID_HOME_POSITION: cfg.home_position_rate_hz,
        MSG_ID_MISSION_CURRENT: MISSION_CURRENT_RATE_HZ,
    }
    return table.get(msg_id, cfg.telemetry_rate_hz)


def stream_rate_hz(cfg: VehicleConfig, override: dict[int, float], msg_id: int) -> float:
    """The rate a stream goes out at: SET_MESSAGE_INTERVAL's, else the configured one."""
    if msg_id in override:
        return override[msg_id]
    return default_rate_hz(cfg, msg_id)


def set_message_interval(
    override: dict[int, float], msg_id: float, interval_us: float, physics_rate_hz: float
) -> Outcome:
    """SET_MESSAGE_INTERVAL into `override`: -1 disables, 0 restores the default, else the
    period in us (at most the physics rate: telemetry goes out on physics ticks)."""
    if math.isnan(msg_id) or math.isnan(interval_us):
        return denied("interval: NaN")
    mid = int(msg_id)
    if mid == MSG_ID_HEARTBEAT:
        return denied("HEARTBEAT rate is fixed")
    if mid not in STREAMS:
        return denied(f"interval: message {mid} is not a stream")
    if interval_us == 0:
        override.pop(mid, None)
    elif interval_us == -1:
        override[mid] = 0.0
    elif interval_us > 0 and 1e6 / interval_us <= physics_rate_hz:
        override[mid] = 1e6 / interval_us
    else:
        return denied(f"interval: {interval_us:.0f} us (> {physics_rate_hz:.0f} Hz)")
    return accepted()
