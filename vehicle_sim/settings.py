"""Settings of the simulated vehicle process (configs/vehicle.toml)."""

from __future__ import annotations

from dataclasses import dataclass, field

from configs.loader import check_range
from failsafe.hold_controller import HoldParams
from vehicle_sim.disturbances import SensorNoiseConfig, WindConfig
from vehicle_sim.params import VehicleParams


@dataclass(frozen=True)
class VehicleConfig:
    system_id: int = 1  # our MAVLink system id
    component_id: int = 1  # our MAVLink component id (MAV_COMP_ID_AUTOPILOT1)
    telemetry_rate_hz: float = 50.0  # LOCAL_POSITION_NED, ATTITUDE, ATTITUDE_TARGET
    heartbeat_rate_hz: float = 1.0  # HEARTBEAT (MAVLink expects 1 Hz)
    sys_status_rate_hz: float = 1.0  # SYS_STATUS
    truth_log_rate_hz: float = 100.0  # true state into vehicle.mcap
    seed: int = 0  # seeds wind and sensor noise (both off by default)
    # Who may fly the vehicle: (system id, component id) pairs, component 0 = any. Attitude
    # targets from anyone else are refused as unknown_sender. Default: the edge's ids.
    command_senders: tuple[tuple[int, int], ...] = ((255, 191),)
    # MAVLink 2 signing key file (32 bytes raw or 64 hex characters, mode 600); "" = off.
    signing_key_file: str = ""
    # When the process falls further behind wall-clock time than this (a stalled machine), it
    # stops catching up and lets sim time slip instead of running a burst of physics steps.
    max_catchup_s: float = 0.1
    params: VehicleParams = field(default_factory=VehicleParams)
    hold: HoldParams = field(default_factory=HoldParams)
    wind: WindConfig = field(default_factory=WindConfig)
    noise: SensorNoiseConfig = field(default_factory=SensorNoiseConfig)

    def __post_init__(self) -> None:
        check_range("system_id", self.system_id, 1, 255)
        check_range("component_id", self.component_id, 0, 255)
        rate = self.params.physics_rate_hz
        check_range("telemetry_rate_hz", self.telemetry_rate_hz, 1.0, rate, "Hz")
        check_range("heartbeat_rate_hz", self.heartbeat_rate_hz, 0.2, 10.0, "Hz")
        check_range("sys_status_rate_hz", self.sys_status_rate_hz, 0.1, 10.0, "Hz")
        check_range("truth_log_rate_hz", self.truth_log_rate_hz, 1.0, rate, "Hz")
        check_range("max_catchup_s", self.max_catchup_s, 0.0, 5.0, "s")
        object.__setattr__(self, "command_senders", tuple(tuple(s) for s in self.command_senders))
        for i, pair in enumerate(self.command_senders):
            if len(pair) != 2 or not (1 <= pair[0] <= 255 and 0 <= pair[1] <= 255):
                raise ValueError(f"command_senders[{i}] must be [sysid 1..255, compid 0..255]")
        if abs(self.hold.hover_thrust - self.params.hover_thrust) > 1e-9:
            raise ValueError(
                f"hold.hover_thrust ({self.hold.hover_thrust}) must equal params.hover_thrust "
                f"({self.params.hover_thrust}): the vehicle knows its own hover thrust"
            )
