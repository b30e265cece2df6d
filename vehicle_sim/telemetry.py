"""What the vehicle says about itself: its telemetry streams, their messages and rates,
HEARTBEAT, the autopilot's identity, home, and the truth records of the vehicle log. Functions
of what they are given (a measured stream message draws the vehicle's sensor noise); no I/O.
Tick numbers count physics steps; times are the vehicle clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from failsafe.monitor import Mode
from geometry import rotation
from mavlink_bridge.messages import (
    MAV_AUTOPILOT_PX4,
    MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
    MAV_PROTOCOL_CAPABILITY_MAVLINK2,
    MAV_PROTOCOL_CAPABILITY_MISSION_FENCE,
    MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT,
    MAV_PROTOCOL_CAPABILITY_MISSION_INT,
    MAV_PROTOCOL_CAPABILITY_MISSION_RALLY,
    MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
    MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
    MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
    MAV_STATE_ACTIVE,
    MAV_STATE_CRITICAL,
    MAV_STATE_STANDBY,
    MSG_ID_ATTITUDE,
    MSG_ID_ATTITUDE_TARGET,
    MSG_ID_EXTENDED_SYS_STATE,
    MSG_ID_GLOBAL_POSITION_INT,
    MSG_ID_GPS_RAW_INT,
    MSG_ID_HOME_POSITION,
    MSG_ID_LOCAL_POSITION_NED,
    MSG_ID_MISSION_CURRENT,
    MSG_ID_SYS_STATUS,
    Attitude,
    AttitudeTarget,
    AutopilotVersion,
    ExtendedSysState,
    Heartbeat,
    LocalPositionNed,
    Message,
    MissionCurrent,
    SysStatus,
)
from runlog.schemas import POSE_IN_FRAME, pose_in_frame
from vehicle_sim import dynamics, geodetic, health, px4
from vehicle_sim.disturbances import SensorNoise
from vehicle_sim.px4 import Requested

# HEARTBEAT custom_mode (PX4's) of each failsafe mode when no onboard mode is requested.
MODE_NUMBER = px4.FAILSAFE_MODE
# What the vehicle speaks (FTP is not among them: vehicle_sim/ftp.py NAKs it).
CAPABILITIES = (
    MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    | MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255  # edgempc 0.1.0, release (PX4 layout)


@dataclass
class VehicleCounters:
    commands_applied: int = 0
    refused: dict[str, int] = field(default_factory=dict)
    telemetry_sent: int = 0
    steps: int = 0
    overruns: int = 0  # real time: ticks where the loop fell behind by more than max_catchup_s
    compiled_steps: int = 0  # lockstep: physics steps integrated by the compiled period
    plans_kept: int = 0  # the edge's plans taken (failsafe/plan.py), for RIDE_THROUGH

    def refuse(self, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1


def counters_record(t_s: float, c: VehicleCounters, link: dict[str, Any]) -> dict[str, Any]:
    """/vehicle/counters at vehicle time t_s: ours and the link's (`link`: its bad frames by
    reason under "bad", its other counts by name, from the runner, which owns the endpoint)."""
    refused = dict(link.get("bad", {}))
    for reason, n in c.refused.items():
        refused[reason] = refused.get(reason, 0) + n
    return {
        "t_vehicle_s": t_s,
        "refused": refused,
        "commands_applied": c.commands_applied,
        **{k: v for k, v in link.items() if k != "bad"},
        "overruns": c.overruns,
        "steps": c.steps,
        "compiled_steps": c.compiled_steps,
        "plans_kept": c.plans_kept,
    }


# What a truth record holds, taken when it falls due (it may be logged later):
# (t_vehicle_s, state, thrust command, landed, failsafe mode name).
# (t_s, state, thrust_cmd, landed, mode, true hover thrust, the vehicle's own estimate of it)
TruthSnapshot = tuple[float, np.ndarray, float, bool, str, float, float]


def rate_due(k: int, rate_hz: float, physics_rate_hz: float) -> bool:
    """True on the physics ticks where a stream of `rate_hz` falls due (tick k)."""
    if rate_hz <= 0.0:  # a stream switched off by SET_MESSAGE_INTERVAL -1
        return False
    per = physics_rate_hz / rate_hz
    return int(k / per) != int((k - 1) / per)


NEVER = 2**62  # a tick no run reaches: "not due, as things stand"


def due_per(k: int, per: float) -> bool:
    """`rate_due`'s test for a stream of `per` physics ticks a message."""
    return int(k / per) != int((k - 1) / per)


def next_due_per(k: int, per: float) -> int:
    """The first tick after k on which a stream of `per` ticks a message falls due."""
    n = int(k / per) + 1
    cand = max(k + 1, math.ceil(n * per) - 1)
    while not due_per(cand, per):  # a step or two: float rounding at the multiples
        cand += 1
    return cand


def next_due_tick(k: int, rate_hz: float, physics_rate_hz: float) -> int | None:
    """The first tick after k on which `rate_due` is True (None: the stream is off)."""
    if rate_hz <= 0.0:
        return None
    return next_due_per(k, physics_rate_hz / rate_hz)


def rates_due(ks: np.ndarray, rate_hz: float, physics_rate_hz: float) -> np.ndarray:
    """`rate_due` on an array of ticks (k >= 1), the same divisions element by element."""
    if rate_hz <= 0.0:
        return np.zeros(ks.shape, dtype=bool)
    per = physics_rate_hz / rate_hz
    return np.floor(ks / per) != np.floor((ks - 1) / per)


class StreamSource(Protocol):
    """What a stream message is read from (the vehicle core)."""

    state: np.ndarray
    noise: SensorNoise
    applied_q: tuple[float, ...]
    applied_thrust: float
    busy_ns: int
    counters: VehicleCounters
    armed: bool
    landed: bool
    failed_sensors: set[str]
    fs: Any  # FailsafeState
    home_ned: np.ndarray
    origin: tuple[float, float, float]
    last_estimate: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    missions: Any  # vehicle_sim/mission_protocol.py's MissionStore

    @property
    def t_sim_s(self) -> float: ...

    def flight_mode(self) -> int: ...

    def outside_geofence(self) -> bool: ...

    def home_position(self) -> Message: ...


def stream_message(core: StreamSource, msg_id: int) -> Message | None:
    """The current message of a stream (for its tick or for REQUEST_MESSAGE)."""
    t_ms = int(round(core.t_sim_s * 1000))
    s = core.state
    if msg_id == MSG_ID_HOME_POSITION:
        return core.home_position()
    if msg_id in (MSG_ID_GLOBAL_POSITION_INT, MSG_ID_GPS_RAW_INT):
        est = core.last_estimate or (s[dynamics.POS], s[dynamics.VEL], s[dynamics.QUAT])
        gps_ok = "gps" not in core.failed_sensors
        return geodetic.global_message(
            msg_id, core.t_sim_s, s, est, core.home_ned, core.origin, gps_ok
        )
    if msg_id == MSG_ID_MISSION_CURRENT:
        return MissionCurrent(core.missions.current, len(core.missions.mission))
    if msg_id in (MSG_ID_LOCAL_POSITION_NED, MSG_ID_ATTITUDE):
        p, v, q = core.noise.apply(s[dynamics.POS], s[dynamics.VEL], s[dynamics.QUAT])
        if msg_id == MSG_ID_LOCAL_POSITION_NED:
            return LocalPositionNed(t_ms, tuple(p), tuple(v))
        roll, pitch, yaw = rotation.quat_to_euler(q)
        return Attitude(t_ms, roll, pitch, yaw, tuple(s[dynamics.OMEGA]))
    if msg_id == MSG_ID_ATTITUDE_TARGET:
        return AttitudeTarget(t_ms, tuple(core.applied_q), core.applied_thrust)
    if msg_id == MSG_ID_SYS_STATUS:
        load = int(1000 * core.busy_ns / max(1, int(core.t_sim_s * 1e9)))
        present, enabled, healthy = health.sensor_bits(
            core.failed_sensors, core.fs.mode, core.armed, core.armed and core.outside_geofence()
        )
        return SysStatus(
            load_permille=min(1000, load),
            errors_comm=sum(core.counters.refused.values()) % 65536,
            sensors_present=present,
            sensors_enabled=enabled,
            sensors_health=healthy,
        )
    if msg_id == MSG_ID_EXTENDED_SYS_STATE:
        return ExtendedSysState(px4.landed_state(core.flight_mode(), core.armed, core.landed))
    return None


def heartbeat_key(fs_mode: Mode, requested: Requested, armed: bool) -> tuple[int, int, int]:
    """(base_mode, custom_mode, system_status): what a HEARTBEAT says."""
    mode = px4.flight_mode(fs_mode, requested)
    status = MAV_STATE_ACTIVE if armed else MAV_STATE_STANDBY
    if fs_mode in (Mode.RIDE_THROUGH, Mode.HOLD, Mode.LAND):
        status = MAV_STATE_CRITICAL
    return px4.base_mode(mode, armed), mode, status


def heartbeat(key: tuple[int, int, int]) -> Heartbeat:
    base, mode, status = key
    return Heartbeat(
        autopilot=MAV_AUTOPILOT_PX4, base_mode=base, custom_mode=mode, system_status=status
    )


def autopilot_version(system_id: int) -> AutopilotVersion:
    return AutopilotVersion(CAPABILITIES, FLIGHT_SW_VERSION, uid=0x4544_4745_0000_0000 | system_id)


def truth_records(snapshot: TruthSnapshot) -> list[tuple[str, dict, int, object]]:
    """The true state (and its pose for Foxglove) as (topic, payload, publish ns, schema)."""
    t_s, s, thrust_cmd, landed, mode, hover_true, hover_belief = snapshot
    roll, pitch, yaw = rotation.quat_to_euler(s[dynamics.QUAT])
    t_ns = int(round(t_s * 1e9))
    truth = {
        "t_vehicle_s": t_s,
        "pos_ned_m": s[dynamics.POS],
        "vel_ned_mps": s[dynamics.VEL],
        "q_ned": s[dynamics.QUAT],
        "rpy_ned_rad": [roll, pitch, yaw],
        "omega_frd_radps": s[dynamics.OMEGA],
        "thrust_norm": float(s[dynamics.THRUST]),
        "thrust_cmd_norm": thrust_cmd,
        "landed": landed,
        "mode": mode,
        "hover_thrust": hover_true,  # the truth (it drifts with battery sag)
        "hover_thrust_belief": hover_belief,  # what the vehicle's own hold flies with
    }
    pose = pose_in_frame(t_s, "ned", s[dynamics.POS], s[dynamics.QUAT])
    return [("/vehicle/truth", truth, t_ns, None), ("/vehicle/pose", pose, t_ns, POSE_IN_FRAME)]
