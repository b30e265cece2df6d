"""The PX4-style onboard modes a ground station can ask for (take-off, loiter, land, offboard
selection) and the HOLD -> EDGE hand-back blend: what each flies and when it ends.

The functions act on the vehicle through `ModeHost` (vehicle_sim/core.py is one), so this module
needs nothing of the core's and the core nothing of the command dispatch's. Time is the
vehicle clock (`t_sim_s`, seconds); positions are NED metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from failsafe.hold_controller import hold_command, land_command, track_command
from failsafe.light_mpc import LightMpc
from failsafe.monitor import FailsafeConfig, FailsafeState, Mode
from failsafe.plan import Plan
from geometry import rotation
from mavlink_bridge.messages import MavResult
from vehicle_sim import auto_mission, dynamics
from vehicle_sim.commands import Outcome, accepted, denied
from vehicle_sim.px4 import Requested
from vehicle_sim.settings import VehicleConfig

Cmd = tuple[tuple[float, ...], float]  # (unit q_ned, thrust_norm)


@dataclass
class OnboardModes:
    """What a ground station asked for (see vehicle_sim/px4.py) and the targets it flies."""

    requested: Requested = Requested.NONE
    hold_pos_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    takeoff_start_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    takeoff_goal_z_ned: float = 0.0
    takeoff_start_s: float = 0.0  # vehicle clock
    handback_start_s: float | None = None  # HOLD -> EDGE blend under way since (vehicle clock)
    hold_q: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)  # last hold command (the blend's start)
    hold_thrust: float = 0.0


class ModeHost(Protocol):
    """What the onboard modes read and change on the vehicle."""

    cfg: VehicleConfig
    fs_cfg: FailsafeConfig
    state: np.ndarray
    armed: bool
    landed: bool
    fs: FailsafeState
    home_ned: np.ndarray
    modes: OnboardModes
    cmd_q: tuple[float, ...]
    cmd_thrust: float
    cmd_arrived: bool
    pending_cmd: tuple[tuple[float, ...], float, float] | None
    plan: Plan | None
    onboard_mpc: LightMpc | None

    @property
    def t_sim_s(self) -> float: ...

    def status(self, text: str) -> None: ...

    def park_failsafe(self, mode: Mode, cause: str) -> None: ...


def inside_fence(v: ModeHost, p_ned: np.ndarray) -> np.ndarray:
    """The nearest point inside the geofence (a hold outside it would be a trap)."""
    return v.home_ned + v.fs_cfg.geofence.nearest_inside(p_ned - v.home_ned)


def _yaw(v: ModeHost) -> float:
    return rotation.quat_to_euler(v.state[dynamics.QUAT])[2]


def _hold(v: ModeHost, target_ned: np.ndarray) -> Cmd:
    s = v.state
    q, thr = hold_command(s[dynamics.POS], s[dynamics.VEL], _yaw(v), target_ned, v.hold_params)
    return tuple(q), float(thr)


def _land(v: ModeHost) -> Cmd:
    s, xy = v.state, v.modes.hold_pos_ned[:2]
    q, thr = land_command(s[dynamics.POS], s[dynamics.VEL], _yaw(v), xy, v.hold_params)
    return tuple(q), float(thr)


def takeoff_target(v: ModeHost) -> np.ndarray:
    """The take-off's hold target: straight up from where it began, its height ramped at
    takeoff_speed_mps so that the climb rate is bounded by the ramp, not by the P gains."""
    m = v.modes
    climbed = v.cfg.takeoff_speed_mps * (v.t_sim_s - m.takeoff_start_s)
    target = m.takeoff_start_ned.copy()
    target[2] = max(m.takeoff_goal_z_ned, target[2] - climbed)
    return target


def handback(v: ModeHost, t: float) -> Cmd:
    """The edge's command, blended in from the last hold command after a HOLD -> EDGE
    hand-back, so that the switch puts no step into thrust or attitude: over handback_s
    the applied command moves at most |edge - hold| * dt / handback_s per physics step."""
    m = v.modes
    if m.handback_start_s is None:
        return v.cmd_q, v.cmd_thrust
    dur = v.fs_cfg.handback_s
    a = 1.0 if dur <= 0 else (t - m.handback_start_s) / dur
    if a >= 1.0:
        m.handback_start_s = None
        return v.cmd_q, v.cmd_thrust
    q0, q1 = np.asarray(m.hold_q), np.asarray(v.cmd_q)
    if float(q0 @ q1) < 0.0:  # same rotation, shortest way
        q1 = -q1
    q = (1.0 - a) * q0 + a * q1
    q /= np.linalg.norm(q)
    return tuple(q), (1.0 - a) * m.hold_thrust + a * v.cmd_thrust


def command_for_mode(v: ModeHost) -> Cmd:
    """The command flown on this step: a requested onboard mode's, else the failsafe mode's."""
    mode, m = v.fs.mode, v.modes
    req = m.requested
    if req is Requested.TAKEOFF:
        return _hold(v, takeoff_target(v))
    if req is Requested.LAND:
        return _land(v)
    if req is Requested.MISSION:
        return _hold(v, auto_mission.target(v))  # type: ignore[arg-type]
    if req is Requested.LOITER or (mode is Mode.IDLE and not v.landed):
        # IDLE in the air is the failsafe parked under an onboard mode: never cut thrust.
        return _hold(v, m.hold_pos_ned)
    if mode is Mode.EDGE:
        return handback(v, v.t_sim_s)
    if mode is Mode.HOLD:
        m.hold_q, m.hold_thrust = _failsafe_hold(v, m.hold_pos_ned)  # the hand-back's start
        return m.hold_q, m.hold_thrust
    if mode is Mode.RIDE_THROUGH:
        # The hand-back blends from it. Without a plan (the edge's next one refused), hold
        # here for the step until the failsafe decides HOLD.
        plan = v.plan
        cmd = ride_through(v, plan) if plan is not None else _hold(v, v.state[dynamics.POS])

        m.hold_q, m.hold_thrust = cmd
        return cmd
    if mode is Mode.LAND:
        return _land(v)
    return tuple(rotation.euler_to_quat(0.0, 0.0, _yaw(v))), 0.0


def accel_now_ned(v: ModeHost) -> np.ndarray:
    """The acceleration the rotors give now (thrust along body up, plus gravity), NED."""
    s, h = v.state, v.hold_params
    bx, by, bz = rotation.body_z_axis(s[dynamics.QUAT])
    t = float(s[dynamics.THRUST]) / h.hover_thrust * h.gravity_mps2
    return np.array([-t * bx, -t * by, h.gravity_mps2 - t * bz])


def _onboard_mpc(v: ModeHost, yaw: float, reference) -> Cmd:
    s = v.state
    q, thr = v.onboard_mpc.command(
        v.t_sim_s, s[dynamics.POS], s[dynamics.VEL], accel_now_ned(v), yaw, reference,
        v.hold_params,
    )  # fmt: skip
    return tuple(q), float(thr)


def _failsafe_hold(v: ModeHost, target_ned: np.ndarray) -> Cmd:
    """HOLD by the onboard controller selected (the cascade, or the light MPC)."""
    if v.onboard_mpc is None:
        return _hold(v, target_ned)
    rest = np.zeros(3)
    return _onboard_mpc(v, _yaw(v), lambda _t: (target_ned, rest, rest))


def ride_through(v: ModeHost, plan: Plan) -> Cmd:
    """The edge's plan flown on board, at the plan's heading: by the cascade, its acceleration
    fed forward and the hold loops correcting towards its states, or by the light MPC."""
    if v.onboard_mpc is not None:
        return _onboard_mpc(v, plan.yaw_rad, plan.sample)
    s = v.state
    p_ref, v_ref, a_ff = plan.sample(v.t_sim_s)
    q, thr = track_command(
        s[dynamics.POS], s[dynamics.VEL], plan.yaw_rad, p_ref, v_ref, a_ff, v.hold_params
    )
    return tuple(q), float(thr)


def update_requested(v: ModeHost) -> None:
    """End a requested mode that is done: a take-off reached its height, a landing touched."""
    m = v.modes
    if not v.armed:
        m.requested = Requested.NONE
        return
    z, vz = v.state[dynamics.POS][2], v.state[dynamics.VEL][2]
    if m.requested is Requested.TAKEOFF:
        ramp_done = takeoff_target(v)[2] <= m.takeoff_goal_z_ned
        if ramp_done and abs(z - m.takeoff_goal_z_ned) < 0.1 and abs(vz) < 0.3:
            m.hold_pos_ned = takeoff_target(v)
            m.requested = Requested.LOITER  # PX4 too loiters when a take-off is done
            v.status("Takeoff complete, loitering")
    elif m.requested is Requested.LAND and v.landed:
        v.armed = False  # PX4 disarms after an auto landing
        m.requested = Requested.NONE
        v.status("Landed, disarmed")


def request(v: ModeHost, req: Requested, cause: str) -> Outcome:
    """Fly an onboard mode (or NONE: back to the failsafe's). The failsafe, if it was watching
    the edge (EDGE, HOLD), is parked in IDLE: the ground station now flies the vehicle."""
    m = v.modes
    if v.fs.mode in (Mode.LAND, Mode.LANDED) and req is not Requested.LAND:
        return denied("failsafe landing in progress")
    if req in (Requested.TAKEOFF, Requested.LOITER, Requested.LAND, Requested.MISSION):
        if req is not Requested.TAKEOFF and m.requested is not Requested.LOITER:
            here = v.state[dynamics.POS].copy()
            m.hold_pos_ned = m.hold_pos_ned if v.fs.mode is Mode.HOLD else here
            m.hold_pos_ned = inside_fence(v, m.hold_pos_ned)
        if v.fs.mode in (Mode.EDGE, Mode.HOLD):
            v.park_failsafe(Mode.IDLE, cause)
    m.requested = req
    return accepted()


def takeoff(v: ModeHost, height_m: float | None) -> Outcome:
    """NAV_TAKEOFF flown on board. param7 is read as height above home: the simulator has
    no global frame, so PX4's AMSL altitude has no meaning here. NaN = MIS_TAKEOFF_ALT."""
    if not v.armed:
        return denied("takeoff: disarmed")
    if not v.landed:
        return denied("takeoff: already flying")
    height = v.cfg.takeoff_alt_m if height_m is None else height_m
    ceiling = v.fs_cfg.geofence_max_alt_m - 0.5
    if not 0.5 <= height <= ceiling:
        return denied(f"takeoff: height {height:.1f} m not in [0.5, {ceiling:.1f}]")
    out = request(v, Requested.TAKEOFF, "GCS: AUTO.TAKEOFF")
    if out.result is MavResult.ACCEPTED:
        m = v.modes
        m.takeoff_start_ned = v.state[dynamics.POS].copy()
        m.takeoff_goal_z_ned = v.home_ned[2] - height
        m.takeoff_start_s = v.t_sim_s
    return out


def land(v: ModeHost) -> Outcome:
    if not v.armed or v.landed:
        return denied("land: not flying")
    return request(v, Requested.LAND, "GCS: AUTO.LAND")


def offboard(v: ModeHost) -> Outcome:
    """DO_SET_MODE OFFBOARD: like PX4, only while valid setpoints are streaming."""
    if not v.armed:
        return denied("offboard: disarmed")
    if v.fs.mode in (Mode.LAND, Mode.LANDED):
        return denied("failsafe landing in progress")
    pending = v.pending_cmd
    if pending is None or v.t_sim_s - pending[2] > v.fs_cfg.link_timeout_s:
        return denied("offboard: no setpoints streaming")
    v.modes.requested = Requested.OFFBOARD
    if v.fs.mode is Mode.IDLE:
        # Fly the stream's latest setpoint now: the failsafe takes IDLE -> EDGE next tick
        # and from then on watches the stream (EDGE -> HOLD when it stops).
        v.cmd_q, v.cmd_thrust = pending[0], pending[1]
        v.cmd_arrived = True
    return accepted()


def flies_setpoints(requested: Requested, vehicle_clock: bool) -> bool:
    """Whether a valid setpoint is flown: the edge's unless a ground station asked for an
    onboard mode; anyone else's only once it has selected OFFBOARD (as on PX4)."""
    return requested is Requested.OFFBOARD or (requested is Requested.NONE and vehicle_clock)
