"""Settings of the simulated vehicle process (configs/vehicle.toml)."""

from __future__ import annotations

from dataclasses import dataclass, field

from configs.loader import check_range
from failsafe.hold_controller import HoldParams
from failsafe.senders import CommandAccess
from vehicle_sim.disturbances import SensorNoiseConfig, WindConfig
from vehicle_sim.health import check_sensor_names
from vehicle_sim.params import VehicleParams


@dataclass(frozen=True)
class VehicleConfig:
    system_id: int = 1  # our MAVLink system id
    component_id: int = 1  # our MAVLink component id (MAV_COMP_ID_AUTOPILOT1)
    telemetry_rate_hz: float = 50.0  # LOCAL_POSITION_NED, ATTITUDE, ATTITUDE_TARGET
    heartbeat_rate_hz: float = 1.0  # HEARTBEAT (MAVLink expects 1 Hz)
    sys_status_rate_hz: float = 1.0  # SYS_STATUS
    extended_sys_state_rate_hz: float = 2.0  # EXTENDED_SYS_STATE (landed state), as PX4 streams
    # Streams of the position on the globe, at PX4's defaults (NORMAL link mode).
    global_position_rate_hz: float = 5.0  # GLOBAL_POSITION_INT
    gps_raw_rate_hz: float = 1.0  # GPS_RAW_INT
    home_position_rate_hz: float = 0.5  # HOME_POSITION
    # Where the local NED origin (the vehicle's start) is on the globe: WGS-84 degrees and
    # metres AMSL. Default: PX4 SITL's default home (PX4_HOME_LAT/LON/ALT), Zurich.
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    # Sensors failed from boot (vehicle_sim/health.py: gyro, accel, mag, baro, gps); more can
    # be failed or restored in flight with MAV_CMD_INJECT_FAILURE, as in PX4 SITL.
    failed_sensors: tuple[str, ...] = ()
    truth_log_rate_hz: float = 100.0  # true state into vehicle.mcap
    seed: int = 0  # seeds wind and sensor noise (both off by default)
    # Who may command the vehicle (failsafe/senders.py: setpoints, arming, modes, take-off and
    # landing, stream rates, parameter writes): (system id, component id) pairs, component 0 =
    # any. Default: the edge's ids and the ground-station defaults of MAVSDK (245, 190),
    # QGroundControl (255, 190) and MAVProxy (255, 230).
    command_senders: tuple[tuple[int, int], ...] = ((255, 191), (245, 190), (255, 190), (255, 230))
    # Those of command_senders that speak the edge's protocol: SET_ATTITUDE_TARGET.time_boot_ms
    # is the vehicle stamp of the state the command was computed from, so it is checked against
    # max_command_age_s (stale / future_stamp), and their commands fly from IDLE without a mode
    # change. Every other sender is a PX4-style offboard client (MAVSDK, QGroundControl): its
    # time_boot_ms is its own clock and is not compared with ours, and its setpoints fly only
    # after DO_SET_MODE OFFBOARD; freshness is then guarded by the arrival-time link timeout.
    vehicle_clock_senders: tuple[tuple[int, int], ...] = ((255, 191),)
    # Who may send which group of commands (failsafe/senders.py): "listed" (command_senders),
    # "edge" (vehicle_clock_senders), "any" or "none". Default: PX4's behaviour for the ground
    # stations listed (they and the edge may arm, switch modes, fly setpoints, write).
    command_access: CommandAccess = field(default_factory=CommandAccess)
    # MAVLink 2 signing key file (32 bytes raw or 64 hex characters, mode 600); "" = off.
    signing_key_file: str = ""
    # When the process falls further behind wall-clock time than this (a stalled machine), it
    # stops catching up and lets sim time slip instead of running a burst of physics steps.
    max_catchup_s: float = 0.1
    # A listening (udpin) vehicle talks to one peer: another sender is taken only after the
    # peer was silent this long. Set it just above the failsafe's link_timeout_s where a hot
    # standby edge is to take over (deploy/README.md); the default keeps a stranger out longer.
    peer_silence_s: float = 2.0
    # Onboard take-off (NAV_TAKEOFF): height above home when the command gives none (PX4's
    # MIS_TAKEOFF_ALT), and the climb rate of the ramped height target (PX4's MPC_TKO_SPEED).
    takeoff_alt_m: float = 2.5
    takeoff_speed_mps: float = 1.0
    params: VehicleParams = field(default_factory=VehicleParams)
    hold: HoldParams = field(default_factory=HoldParams)
    wind: WindConfig = field(default_factory=WindConfig)
    noise: SensorNoiseConfig = field(default_factory=SensorNoiseConfig)

    def __post_init__(self) -> None:
        check_range("system_id", self.system_id, 1, 255)
        check_range("component_id", self.component_id, 0, 255)
        check_range("seed", self.seed, 0, 2**63 - 1)  # numpy's generators take no negative seed
        rate = self.params.physics_rate_hz
        check_range("telemetry_rate_hz", self.telemetry_rate_hz, 1.0, rate, "Hz")
        check_range("heartbeat_rate_hz", self.heartbeat_rate_hz, 0.2, 10.0, "Hz")
        check_range("sys_status_rate_hz", self.sys_status_rate_hz, 0.1, 10.0, "Hz")
        check_range("truth_log_rate_hz", self.truth_log_rate_hz, 1.0, rate, "Hz")
        check_range("extended_sys_state_rate_hz", self.extended_sys_state_rate_hz, 0.2, 10.0, "Hz")
        check_range("global_position_rate_hz", self.global_position_rate_hz, 0.1, rate, "Hz")
        check_range("gps_raw_rate_hz", self.gps_raw_rate_hz, 0.1, 50.0, "Hz")
        check_range("home_position_rate_hz", self.home_position_rate_hz, 0.1, 10.0, "Hz")
        check_range("home_lat_deg", self.home_lat_deg, -89.0, 89.0, "deg")
        check_range("home_lon_deg", self.home_lon_deg, -180.0, 180.0, "deg")
        check_range("home_alt_m", self.home_alt_m, -500.0, 9000.0, "m")
        object.__setattr__(self, "failed_sensors", tuple(self.failed_sensors))
        check_sensor_names(self.failed_sensors, "failed_sensors")
        check_range("max_catchup_s", self.max_catchup_s, 0.0, 5.0, "s")
        check_range("peer_silence_s", self.peer_silence_s, 0.05, 60.0, "s")
        check_range("takeoff_alt_m", self.takeoff_alt_m, 0.5, 100.0, "m")
        check_range(
            "takeoff_speed_mps", self.takeoff_speed_mps, 0.1, self.hold.max_speed_z_mps, "m/s"
        )
        for name in ("command_senders", "vehicle_clock_senders"):
            pairs = tuple(tuple(s) for s in getattr(self, name))
            object.__setattr__(self, name, pairs)
            for i, pair in enumerate(pairs):
                if len(pair) != 2 or not (1 <= pair[0] <= 255 and 0 <= pair[1] <= 255):
                    raise ValueError(f"{name}[{i}] must be [sysid 1..255, compid 0..255]")
        for pair in self.vehicle_clock_senders:
            if pair not in self.command_senders:
                raise ValueError(f"vehicle_clock_senders {list(pair)} is not in command_senders")
