"""What the simulated vehicle says it is (heartbeat, mode, streams, status) and what a ground
station may ask of it (modes, stream rates, a mission, a failure): the part of
vehicle_sim/core.py's VehicleCore that faces the MAVLink side, mixed into it."""

from __future__ import annotations

import logging

from mavlink_bridge.messages import (
    AutopilotVersion,
    Heartbeat,
    HomePosition,
    MavResult,
    Message,
    StatusText,
)
from vehicle_sim import auto_mission, geodetic, health, modes, px4, streams, telemetry
from vehicle_sim.commands import Outcome
from vehicle_sim.px4 import Requested

log = logging.getLogger("edgempc.vehicle")

MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6


class VehicleFace:
    """Mixed into VehicleCore: uses its state, failsafe, modes, rates and output queue."""

    # ---- what the vehicle says it is -------------------------------------------------------
    def stream_rate_hz(self, msg_id: int) -> float:
        return self.rates.table(self.cfg, self.stream_rate_override)[msg_id]

    def stream_message(self, msg_id: int) -> Message | None:
        """The current message of a stream (for its tick or for REQUEST_MESSAGE)."""
        return telemetry.stream_message(self, msg_id)

    def outside_geofence(self) -> bool:
        return self._outside_geofence()

    def start_mission(self) -> Outcome:
        return auto_mission.start(self)

    def inject_failure(self, unit: float, kind: float) -> Outcome:
        out = health.inject_failure(self.failed_sensors, unit, kind)
        if out.result is MavResult.ACCEPTED:
            self.status(out.reason)
            out.reason = ""
        return out

    def flight_mode(self) -> int:
        """PX4 custom_mode of what is flown now."""
        return px4.flight_mode(self.fs.mode, self.modes.requested)

    def _heartbeat_key(self) -> tuple[int, int, int]:
        return telemetry.heartbeat_key(self.fs.mode, self.modes.requested, self.armed)

    def heartbeat(self) -> Heartbeat:
        return telemetry.heartbeat(self._heartbeat_key())

    def beat(self) -> Heartbeat:
        """The HEARTBEAT to send now, remembered so that a change shows at once."""
        self.hb_key = self._heartbeat_key()
        return self.heartbeat()

    def autopilot_version(self) -> AutopilotVersion:
        return telemetry.autopilot_version(self.cfg.system_id)

    def home_position(self) -> HomePosition:
        return geodetic.home_position(self.home_ned, self.origin, int(round(self.t_sim_s * 1e6)))

    def status(self, text: str, severity: int = MAV_SEVERITY_INFO) -> None:
        log.info("t=%.3f s %s", self.t_sim_s, text)
        self._out.append(StatusText(severity, text[:50]))

    # ---- onboard modes and stream rates (vehicle_sim/commands.py's CommandTarget) ----------
    def request(self, req: Requested, cause: str) -> Outcome:
        return modes.request(self, req, cause)

    def takeoff(self, height_m: float | None) -> Outcome:
        return modes.takeoff(self, height_m)

    def land(self) -> Outcome:
        return modes.land(self)

    def offboard(self) -> Outcome:
        return modes.offboard(self)

    def set_message_interval(self, msg_id: float, interval_us: float) -> Outcome:
        self.rates.changed()
        return streams.set_message_interval(
            self.stream_rate_override, msg_id, interval_us, self.p.physics_rate_hz
        )
