"""Settings of the edge controller process (configs/controller.toml)."""

from __future__ import annotations

from dataclasses import dataclass, field

from configs.loader import check_range
from edge_controller.clock_sync import CLOCK_SOURCES
from edge_controller.disturbance import DisturbanceConfig
from edge_controller.estimator import EstimatorConfig
from edge_controller.model import ModelParams
from edge_controller.mpc_problem import MpcSettings

RATE_RANGE_HZ = (20.0, 100.0)  # the control rates the solver is tuned and tested for
# When the edge steps (edge_controller/schedulers.py): on each arriving state, or on its own tick.
SCHEDULES = ("state", "tick")


@dataclass(frozen=True)
class ControllerConfig:
    rate_hz: float = 50.0  # control rate: one solve and one SET_ATTITUDE_TARGET per period
    # The normalised thrust the edge believes hovers the vehicle (maps T in m/s^2 to 0..1).
    hover_thrust: float = 0.5
    yaw_ned_rad: float = 0.0  # heading commanded with every attitude target (model has no yaw)
    system_id: int = 255  # our MAVLink system id (a ground/edge station)
    component_id: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int = 1  # the vehicle we fly
    target_component: int = 1
    heartbeat_timeout_s: float = 20.0  # give up if the vehicle is not heard within this
    state_timeout_s: float = 0.3  # a state older than this is not flown on (the vehicle holds)
    timesync_rate_hz: float = 2.0  # TIMESYNC requests during flight
    # The vehicle clock's offset from TIMESYNC (two-way: half a link's asymmetry is its error),
    # or "disciplined": from the vehicle's SYSTEM_TIME through the wall clock both hosts keep
    # disciplined (PTP/NTP), with no assumption on the link (edge_controller/clock_sync.py).
    clock_source: str = "timesync"
    # No state for this long, once flying: the edge gives the flight up. Long: a link blackout
    # looks the same as a dead vehicle from here, and the vehicle's failsafe hands back after
    # one (or lands, and the edge sees it disarmed when the link returns). `edgempc fly` does
    # not wait for it: it sees a dead vehicle process at once. Silence is said after 1 s.
    vehicle_lost_s: float = 60.0
    # PX4 offboard: setpoints stream this long before OFFBOARD is requested (PX4 wants them
    # first), and out of OFFBOARD this long (a pilot took over, or an autopilot failsafe that
    # does not hand back) the edge stops. Longer than our vehicle's own hold, which hands back.
    offboard_prestream_s: float = 0.5
    offboard_wait_s: float = 12.0
    landed_height_m: float = 0.06  # at the end: below this height and still, the edge disarms
    # "state": one step per arriving state (the vehicle asked to stream it at rate_hz), the
    # RTI prepared before it is due; "tick": one step per period of our clock on the latest
    # state (the paper's loop, which `sweep` flies). Lockstep steps per state either way.
    schedule: str = "state"
    # State schedule: a state this late after it was due (one period after the last one, plus
    # the usual d1) is given up for this step: the step runs on the estimator's prediction.
    fallback_margin_s: float = 0.005
    # The MPC's plan sent beside the commands (TRAJECTORY_REPRESENTATION_WAYPOINTS, five points
    # over plan_length_s), which the vehicle flies through a blackout; 0 Hz = none. The length
    # must be the vehicle's failsafe plan_length_s (the message carries no per-point times).
    plan_rate_hz: float = 10.0
    plan_length_s: float = 2.0
    model: ModelParams = field(default_factory=ModelParams)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    mpc: MpcSettings = field(default_factory=MpcSettings)
    # Offset-free tracking (edge_controller/disturbance.py); it needs the estimator.
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)

    @property
    def offset_free(self) -> bool:
        """The disturbance model is in use: on, and the estimator that carries it too."""
        return self.disturbance.enabled and self.estimator.enabled

    def __post_init__(self) -> None:
        check_range("rate_hz", self.rate_hz, *RATE_RANGE_HZ, "Hz")
        check_range("hover_thrust", self.hover_thrust, 0.1, 0.9)
        check_range("system_id", self.system_id, 1, 255)
        check_range("component_id", self.component_id, 0, 255)
        check_range("target_system", self.target_system, 1, 255)
        check_range("target_component", self.target_component, 0, 255)
        check_range("heartbeat_timeout_s", self.heartbeat_timeout_s, 0.5, 600.0, "s")
        check_range("state_timeout_s", self.state_timeout_s, 0.02, 5.0, "s")
        check_range("timesync_rate_hz", self.timesync_rate_hz, 0.1, 50.0, "Hz")
        check_range("vehicle_lost_s", self.vehicle_lost_s, 1.0, 3600.0, "s")
        check_range("offboard_prestream_s", self.offboard_prestream_s, 0.0, 10.0, "s")
        check_range("offboard_wait_s", self.offboard_wait_s, 0.5, 3600.0, "s")
        check_range("landed_height_m", self.landed_height_m, 0.01, 0.5, "m")
        if self.clock_source not in CLOCK_SOURCES:
            raise ValueError(
                f"clock_source must be one of {list(CLOCK_SOURCES)}, got {self.clock_source!r}"
            )
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {list(SCHEDULES)}, got {self.schedule!r}")
        check_range("fallback_margin_s", self.fallback_margin_s, 0.0005, 1.0, "s")
        check_range("plan_rate_hz", self.plan_rate_hz, 0.0, self.rate_hz, "Hz")
        check_range("plan_length_s", self.plan_length_s, 0.1, 10.0, "s")
