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
from vehicle_sim.telemetry import next_due_per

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


# The setting each stream's default rate is (the others: telemetry_rate_hz).
RATE_SETTING = {
    MSG_ID_SYS_STATUS: "sys_status_rate_hz",
    MSG_ID_EXTENDED_SYS_STATE: "extended_sys_state_rate_hz",
    MSG_ID_GLOBAL_POSITION_INT: "global_position_rate_hz",
    MSG_ID_GPS_RAW_INT: "gps_raw_rate_hz",
    MSG_ID_HOME_POSITION: "home_position_rate_hz",
}


def default_rate_hz(cfg: VehicleConfig, msg_id: int) -> float:
    """A stream's configured rate (SET_MESSAGE_INTERVAL 0 restores it)."""
    if msg_id == MSG_ID_MISSION_CURRENT:
        return MISSION_CURRENT_RATE_HZ
    return getattr(cfg, RATE_SETTING.get(msg_id, "telemetry_rate_hz"))


def stream_rate_hz(cfg: VehicleConfig, override: dict[int, float], msg_id: int) -> float:
    """The rate a stream goes out at: SET_MESSAGE_INTERVAL's, else the configured one."""
    if msg_id in override:
        return override[msg_id]
    return default_rate_hz(cfg, msg_id)


def rate_table(cfg: VehicleConfig, override: dict[int, float]) -> dict[int, float]:
    """Every stream's rate now (a runner keeps it until the settings or an interval change)."""
    return {m: stream_rate_hz(cfg, override, m) for m in STREAMS}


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


class StreamRates:
    """The rate table, kept until the settings object or an interval changes, and the tick
    each slow stream falls due on next: every physics tick asks, so a tick with nothing due
    costs one comparison."""

    def __init__(self, physics_rate_hz: float) -> None:
        self.physics_rate_hz = physics_rate_hz
        self._version = 0  # interval changes so far
        self._made_for: tuple[object, int] | None = None
        self._rates: dict[int, float] = {}
        self._periods: list[tuple[int, float]] = []  # (msg id, ticks a message; 0 = off)
        self._next: dict[int, int] | None = None  # the tick each falls due on next
        self._soonest = 0

    def changed(self) -> None:
        """An interval is being changed (SET_MESSAGE_INTERVAL)."""
        self._version += 1

    def table(self, cfg: VehicleConfig, override: dict[int, float]) -> dict[int, float]:
        made = self._made_for
        if made is None or made[0] is not cfg or made[1] != self._version:
            self._made_for = (cfg, self._version)
            self._rates = rate_table(cfg, override)
            rate = self.physics_rate_hz
            self._periods = [
                (m, rate / self._rates[m] if self._rates[m] > 0 else 0.0) for m in OTHER_STREAMS
            ]
            self._next = None
        return self._rates

    def due(self, k: int, cfg: VehicleConfig, override: dict[int, float]) -> list[int]:
        """The streams after the estimate that fall due on tick k (k counts up by one)."""
        self.table(cfg, override)
        if self._next is None:
            self._next = {m: next_due_per(k - 1, per) for m, per in self._periods if per}
            self._soonest = min(self._next.values(), default=2**62)
        if k < self._soonest:
            return []
        out = []
        for m, per in self._periods:
            if per and k >= self._next[m]:
                out.append(m)
                self._next[m] = next_due_per(k, per)
        self._soonest = min(self._next.values(), default=2**62)
        return out

    def next_due(self) -> int | None:
        """The tick the soonest of these streams falls due on after the last `due` (None: not
        known until `due` is asked again, after a change)."""
        return None if self._next is None else self._soonest
