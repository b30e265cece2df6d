"""The simulated vehicle process: truth physics paced to wall-clock time behind a MAVLink endpoint.

Clocks: the vehicle's clock is its sim time `t_sim_s` (MAVLink `time_boot_ms` = sim time), which
in this real-time mode advances with CLOCK_MONOTONIC from the moment the process booted. The
physics runs at `physics_rate_hz`; telemetry goes out on the physics ticks it falls on, stamped
with the sim time of the state it carries.

To MAVLink tools the vehicle is a PX4 autopilot (vehicle_sim/px4.py: modes and flags,
vehicle_sim/commands.py: COMMAND_LONG, vehicle_sim/params_protocol.py: parameters). HEARTBEAT
goes out at 1 Hz on the wall clock (not on physics ticks, so a loop that falls behind and lets
sim time slip does not slow it) and at once whenever the mode, armed state or status changes.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from failsafe.hold_controller import hold_command, land_command
from failsafe.monitor import FailsafeConfig, FailsafeState, Inputs, Mode, Transition, evaluate
from failsafe.senders import SenderPolicy, listed
from geometry import rotation
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.messages import (
    MAV_AUTOPILOT_PX4,
    MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
    MAV_PROTOCOL_CAPABILITY_MAVLINK2,
    MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
    MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
    MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
    MAV_STATE_ACTIVE,
    MAV_STATE_CRITICAL,
    MAV_STATE_STANDBY,
    MSG_ID_ATTITUDE,
    MSG_ID_ATTITUDE_TARGET,
    MSG_ID_EXTENDED_SYS_STATE,
    MSG_ID_HEARTBEAT,
    MSG_ID_LOCAL_POSITION_NED,
    MSG_ID_SYS_STATUS,
    Attitude,
    AttitudeTarget,
    AttitudeTypeMask,
    AutopilotVersion,
    CommandAck,
    CommandInt,
    CommandLong,
    ExtendedSysState,
    Heartbeat,
    HomePosition,
    Inbound,
    LocalPositionNed,
    MavResult,
    Message,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    SetAttitudeTarget,
    StatusText,
    SysStatus,
    Timesync,
)
from runlog.schemas import POSE_IN_FRAME, pose_in_frame
from runlog.writer import McapLog, NullLog
from vehicle_sim import commands, dynamics, params_protocol, px4
from vehicle_sim.commands import Outcome, accepted, denied
from vehicle_sim.disturbances import SensorNoise, WindModel
from vehicle_sim.px4 import Requested
from vehicle_sim.settings import VehicleConfig

log = logging.getLogger("edgempc.vehicle")

# HEARTBEAT custom_mode (PX4's) of each failsafe mode when no onboard mode is requested.
MODE_NUMBER = px4.FAILSAFE_MODE
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6
# Streams SET_MESSAGE_INTERVAL can change (HEARTBEAT stays at heartbeat_rate_hz: the link's
# liveness signal is not the client's to tune).
STREAMS = (
    MSG_ID_LOCAL_POSITION_NED,
    MSG_ID_ATTITUDE,
    MSG_ID_ATTITUDE_TARGET,
    MSG_ID_SYS_STATUS,
    MSG_ID_EXTENDED_SYS_STATE,
)
CAPABILITIES = (
    MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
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
    overruns: int = 0  # ticks where the loop fell behind by more than max_catchup_s
    compiled_steps: int = 0  # lockstep: physics steps integrated by the compiled period

    def refuse(self, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1


def check_attitude_command(msg: SetAttitudeTarget, cfg: VehicleConfig) -> str | None:
    """Why this command must not be applied, or None if it may. Nothing half-applied: a command
    that ignores attitude or throttle is refused whole, as is one with a non-finite number."""
    if msg.target_system not in (0, cfg.system_id) or msg.target_component not in (
        0,
        cfg.component_id,
    ):
        return "wrong_target"
    mask = AttitudeTypeMask(msg.type_mask & 0xFF)
    if mask & AttitudeTypeMask.ATTITUDE_IGNORE:
        return "attitude_ignored"
    if mask & AttitudeTypeMask.THROTTLE_IGNORE:
        return "throttle_ignored"
    if mask & AttitudeTypeMask.THRUST_BODY_SET:
        return "thrust_body_unsupported"
    if not all(math.isfinite(c) for c in (*msg.q_ned, msg.thrust_norm)):
        return "non_finite"
    norm = math.sqrt(sum(c * c for c in msg.q_ned))
    if not 0.9 <= norm <= 1.1:
        return "quaternion_not_unit"
    if not 0.0 <= msg.thrust_norm <= 1.0:
        return "thrust_out_of_range"
    return None


def unit_quaternion(q: tuple[float, ...]) -> tuple[float, ...]:
    norm = math.sqrt(sum(c * c for c in q))
    return tuple(c / norm for c in q)


class VehicleServer:
    """One simulated vehicle. `run()` blocks until `stop()` (or SIGINT/SIGTERM via `serve`)."""

    def __init__(
        self,
        cfg: VehicleConfig,
        fs_cfg: FailsafeConfig,
        endpoint: MavEndpoint,
        run_log: McapLog | NullLog | None = None,
    ) -> None:
        self.cfg = cfg
        self.fs_cfg = fs_cfg
        self.ep = endpoint
        self.log = run_log or NullLog()
        # The log is written while we wait (on our own thread while we spin).
        self.ep.on_wait, self.ep.on_spin = self.log.set_idle, self.log.write_some
        self.p = cfg.params
        self.dt_s = 1.0 / self.p.physics_rate_hz
        # One generator per random source, so switching one off cannot shift another's stream.
        wind_rng, noise_rng = np.random.default_rng(cfg.seed).spawn(2)
        self.wind = WindModel(cfg.wind, wind_rng)
        self.noise = SensorNoise(cfg.noise, noise_rng)
        self.state = dynamics.make_state()
        self.landed = True
        self.armed = False
        self.fs = FailsafeState()
        self.counters = VehicleCounters()
        self.cmd_q = (1.0, 0.0, 0.0, 0.0)  # last valid edge command
        self.cmd_thrust = 0.0
        self.cmd_state_stamp_ms = 0
        self._cmd_arrived = False
        self.applied_q: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)
        self.applied_thrust = 0.0
        self.hold_pos_ned = np.zeros(3)
        self.home_ned = np.zeros(3)  # where the vehicle was armed: the geofence's centre
        self.senders = SenderPolicy(cfg.command_senders, signing=endpoint.codec.signing is not None)
        self.invalid_streak = 0  # commands from the edge refused in a row
        self.handback_start_s: float | None = None  # HOLD -> EDGE blend under way since
        self._hold_q: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)  # last hold command (blend start)
        self._hold_thrust = 0.0
        # What a ground station asked for by command (see vehicle_sim/px4.py).
        self.requested = Requested.NONE
        self.takeoff_start_ned = np.zeros(3)  # where the onboard take-off began
        self.takeoff_goal_z_ned = 0.0
        self.takeoff_start_s = 0.0
        # The last valid setpoint from any command sender, flown or not: (q, thrust, t_rx_s).
        # DO_SET_MODE OFFBOARD needs a fresh one (PX4: setpoints must stream before offboard).
        self.pending_cmd: tuple[tuple[float, ...], float, float] | None = None
        self.stream_rate_override: dict[int, float] = {}  # SET_MESSAGE_INTERVAL, Hz (0 = off)
        self._hb_key: tuple[int, int, int] | None = None  # what the last HEARTBEAT said
        self._hb_period_ns = 1_000_000_000
        self._next_hb_ns = 0
        self.step_index = 0
        self._boot_ns = time.monotonic_ns()
        self._stop = threading.Event()
        # Told (SIGUSR1: `edgempc fly` saw the edge process end) that no edge will answer: the
        # failsafe flies on, and the loop ends once the vehicle is disarmed on the ground.
        self.edge_gone = threading.Event()
        self._busy_ns = 0
        self._loop_ns = 0

    # ---- clocks --------------------------------------------------------------------------
    @property
    def t_sim_s(self) -> float:
        return self.step_index * self.dt_s

    def _mono_to_sim_s(self, t_mono_ns: int) -> float:
        """A local monotonic stamp (e.g. a datagram's arrival) on the vehicle's clock."""
        return (t_mono_ns - self._boot_ns) / 1e9

    def stop(self) -> None:
        self._stop.set()

    def done(self) -> bool:
        """The loop should end: stopped, or disarmed with the edge gone (the failsafe too, so
        the log ends with its LANDED->DISARMED after an onboard landing)."""
        gone = self.edge_gone.is_set() and not self.armed and self.fs.mode is Mode.DISARMED
        return self._stop.is_set() or gone

    def _log_clock(self, event: str) -> None:
        """Where the vehicle clock sits on this host's CLOCK_MONOTONIC (changes only on a slip),
        so that logs from processes on the same host can be joined on one exact clock."""
        self.log.log(
            "/vehicle/clock",
            {"event": event, "t_vehicle_s": self.t_sim_s, "boot_mono_ns": self._boot_ns},
            publish_time_ns=int(self.t_sim_s * 1e9),
        )

    # ---- main loop -----------------------------------------------------------------------
    def run(self, max_sim_s: float | None = None) -> None:
        period_ns = int(round(self.dt_s * 1e9))
        max_behind_ns = int(self.cfg.max_catchup_s * 1e9)
        self._boot_ns = time.monotonic_ns()
        # Step k -> k+1 runs when the wall clock reaches (k+1) * dt, so a state is never sent
        # before its own stamp: stamps equal the wall time of sending, within the loop's latency.
        next_tick_ns = self._boot_ns + period_ns
        self._hb_period_ns = int(round(1e9 / self.cfg.heartbeat_rate_hz))
        self._next_hb_ns = self._boot_ns + self._hb_period_ns
        self._log_clock("boot")
        self._send_heartbeat()
        while not self.done():
            now = self._heartbeat_if_due()
            wait_s = (min(next_tick_ns, self._next_hb_ns) - now) / 1e9
            busy_start = time.monotonic_ns()
            for inbound in self.ep.poll(max(0.0, wait_s)):
                self._handle(inbound)
                self._heartbeat_if_due()  # a flood of requests must not delay it
            now = time.monotonic_ns()
            if now < next_tick_ns:
                continue
            if now - next_tick_ns > max_behind_ns:
                # Too far behind: let sim time slip rather than burst (the clock mapping moves).
                self.counters.overruns += 1
                slip = now - next_tick_ns
                self._boot_ns += slip
                next_tick_ns += slip
                self._log_clock("slip")
            busy_start = time.monotonic_ns()
            self._tick()
            self._busy_ns += time.monotonic_ns() - busy_start
            next_tick_ns += period_ns
            if max_sim_s is not None and self.t_sim_s >= max_sim_s:
                break
        self._log_counters()
        self.log.close()

    def _heartbeat_if_due(self) -> int:
        """HEARTBEAT on the wall clock, not on physics ticks: a fixed cadence even while the loop
        lags and sim time slips. Never a burst: a missed beat is skipped. Returns now (ns)."""
        now = time.monotonic_ns()
        if now >= self._next_hb_ns:
            self._send_heartbeat()
            self._next_hb_ns += self._hb_period_ns
            if self._next_hb_ns <= now:
                self._next_hb_ns = now + self._hb_period_ns
        return now

    def all_refusals(self) -> dict[str, int]:
        """Bad frames (codec) and refused commands (server), by reason."""
        out = dict(self.ep.stats.bad)
        for reason, n in self.counters.refused.items():
            out[reason] = out.get(reason, 0) + n
        return out

    def _log_counters(self) -> None:
        stats = self.ep.stats
        self.log.log(
            "/vehicle/counters",
            {
                "t_vehicle_s": self.t_sim_s,
                "refused": self.all_refusals(),
                "commands_applied": self.counters.commands_applied,
                "datagrams": stats.datagrams,
                "datagrams_ok": stats.datagrams_ok,
                "datagrams_bad": stats.datagrams_bad,
                "messages": stats.messages,
                "kernel_drops": getattr(self.ep.link, "kernel_drops", 0),
                "foreign_datagrams": self.ep.foreign_datagrams,  # not from our peer (udpin)
                "peer_switches": self.ep.peer_switches,
                "signed_unverified": stats.signed_unverified,
                "overruns": self.counters.overruns,
                "steps": self.counters.steps,
                "compiled_steps": self.counters.compiled_steps,
            },
            publish_time_ns=int(self.t_sim_s * 1e9),
        )

    def _tick(self) -> None:
        self._decide(self.t_sim_s)
        self._integrate()
        self._end_step()

    def _decide(self, t: float) -> tuple[tuple[float, ...], float]:
        """The onboard decisions of one physics step: failsafe, onboard modes, the command to
        fly (also kept as applied_q / applied_thrust)."""
        self._update_failsafe(t)
        self._update_requested(t)
        if self._heartbeat_key() != self._hb_key:
            self._send_heartbeat()  # a mode change shows at once, not up to 1 s later
        q_cmd, thrust = self._command_for_mode()
        self.applied_q, self.applied_thrust = tuple(q_cmd), float(thrust)
        return self.applied_q, self.applied_thrust

    def _next_wind(self) -> np.ndarray:
        return self.wind.step(self.dt_s)

    def _integrate(self) -> None:
        """One physics step of the applied command, with the ground contact rules."""
        cmd = dynamics.AttitudeCmd(self.applied_q, self.applied_thrust)
        new_state, landed = dynamics.step(self.state, cmd, self.p, self.dt_s, self._next_wind())
        if np.all(np.isfinite(new_state)):
            self.state, self.landed = new_state, landed
        else:  # never expected (inputs are validated); a NaN must not enter the truth state
            log.error("non-finite truth state at t=%.3f s; step discarded", self.t_sim_s)

    def _end_step(self) -> None:
        self.step_index += 1
        self.counters.steps += 1
        self._emit(self.step_index)

    def _rate_due(self, k: int, rate_hz: float) -> bool:
        """True on the physics ticks where a stream of `rate_hz` falls due (tick k)."""
        if rate_hz <= 0.0:  # a stream switched off by SET_MESSAGE_INTERVAL -1
            return False
        per = self.p.physics_rate_hz / rate_hz
        return int(k / per) != int((k - 1) / per)

    def _rates_due(self, ks: np.ndarray, rate_hz: float) -> np.ndarray:
        """`_rate_due` on an array of ticks (k >= 1), the same divisions element by element."""
        if rate_hz <= 0.0:
            return np.zeros(ks.shape, dtype=bool)
        per = self.p.physics_rate_hz / rate_hz
        return np.floor(ks / per) != np.floor((ks - 1) / per)

    def stream_rate_hz(self, msg_id: int) -> float:
        """The rate a stream goes out at: SET_MESSAGE_INTERVAL's, else the configured one."""
        if msg_id in self.stream_rate_override:
            return self.stream_rate_override[msg_id]
        if msg_id == MSG_ID_SYS_STATUS:
            return self.cfg.sys_status_rate_hz
        if msg_id == MSG_ID_EXTENDED_SYS_STATE:
            return self.cfg.extended_sys_state_rate_hz
        return self.cfg.telemetry_rate_hz

    def stream_message(self, msg_id: int) -> Message | None:
        """The current message of a stream (for its tick or for REQUEST_MESSAGE)."""
        t_ms = int(round(self.t_sim_s * 1000))
        if msg_id in (MSG_ID_LOCAL_POSITION_NED, MSG_ID_ATTITUDE):
            p, v, q = self.noise.apply(
                self.state[dynamics.POS], self.state[dynamics.VEL], self.state[dynamics.QUAT]
            )
            if msg_id == MSG_ID_LOCAL_POSITION_NED:
                return LocalPositionNed(t_ms, tuple(p), tuple(v))
            roll, pitch, yaw = rotation.quat_to_euler(q)
            return Attitude(t_ms, roll, pitch, yaw, tuple(self.state[dynamics.OMEGA]))
        if msg_id == MSG_ID_ATTITUDE_TARGET:
            return AttitudeTarget(t_ms, tuple(self.applied_q), self.applied_thrust)
        if msg_id == MSG_ID_SYS_STATUS:
            load = int(1000 * self._busy_ns / max(1, int(self.t_sim_s * 1e9)))
            return SysStatus(
                load_permille=min(1000, load),
                errors_comm=sum(self.counters.refused.values()) % 65536,
            )
        if msg_id == MSG_ID_EXTENDED_SYS_STATE:
            return ExtendedSysState(px4.landed_state(self.flight_mode(), self.armed, self.landed))
        return None

    def _log_truth(self) -> None:
        self._log_truth_of(self._truth_snapshot())

    def _truth_snapshot(self) -> tuple:
        """What a truth log message holds, taken now (it may be logged later)."""
        return self.t_sim_s, self.state, self.applied_thrust, self.landed, self.fs.mode.value

    def _log_truth_of(self, snapshot: tuple) -> None:
        """The true state (and its pose for Foxglove) into the vehicle log, on sim time."""
        t_s, s, thrust_cmd, landed, mode = snapshot
        roll, pitch, yaw = rotation.quat_to_euler(s[dynamics.QUAT])
        t_ns = int(round(t_s * 1e9))
        self.log.log(
            "/vehicle/truth",
            {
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
            },
            publish_time_ns=t_ns,
        )
        self.log.log(
            "/vehicle/pose",
            pose_in_frame(t_s, "ned", s[dynamics.POS], s[dynamics.QUAT]),
            publish_time_ns=t_ns,
            schema=POSE_IN_FRAME,
        )

    def _emit(self, k: int) -> None:
        if self._rate_due(k, self.stream_rate_hz(MSG_ID_LOCAL_POSITION_NED)):
            # Position and attitude of one tick share one noise draw when both are due.
            p, v, q = self.noise.apply(
                self.state[dynamics.POS], self.state[dynamics.VEL], self.state[dynamics.QUAT]
            )
            t_ms = int(round(self.t_sim_s * 1000))
            t_send_ns = time.monotonic_ns()
            self.ep.send(LocalPositionNed(t_ms, tuple(p), tuple(v)))
            self._log_state_sent(t_ms, t_send_ns)
            if self._rate_due(k, self.stream_rate_hz(MSG_ID_ATTITUDE)):
                roll, pitch, yaw = rotation.quat_to_euler(q)
                w = self.state[dynamics.OMEGA]
                self.ep.send(Attitude(t_ms, roll, pitch, yaw, tuple(w)))
            self.counters.telemetry_sent += 1
        elif self._rate_due(k, self.stream_rate_hz(MSG_ID_ATTITUDE)):
            self.ep.send(self.stream_message(MSG_ID_ATTITUDE))
        for msg_id in (MSG_ID_ATTITUDE_TARGET, MSG_ID_SYS_STATUS, MSG_ID_EXTENDED_SYS_STATE):
            if self._rate_due(k, self.stream_rate_hz(msg_id)):
                self.ep.send(self.stream_message(msg_id))
        if self._rate_due(k, self.cfg.truth_log_rate_hz):
            self._log_truth()
        if self._rate_due(k, 1.0):
            self._log_counters()

    def _log_state_sent(self, stamp_ms: int, t_send_ns: int) -> None:
        """How late a state left against its own stamp (this vehicle's clock): the part of d1
        that is the vehicle's, not the link's. A real-time loop that runs behind the wall clock
        (a loaded host) sends its states late, and the edge sees them that much older."""
        lag_ms = self._mono_to_sim_s(t_send_ns) * 1e3 - stamp_ms
        self.log.log(
            "/vehicle/state_sent",
            {"time_boot_ms": stamp_ms, "lag_ms": lag_ms},
            publish_time_ns=stamp_ms * 1_000_000,
        )

    # ---- what the vehicle says it is ---------------------------------------------------------
    def flight_mode(self) -> int:
        """PX4 custom_mode of what is flown now."""
        return px4.flight_mode(self.fs.mode, self.requested)

    def _heartbeat_key(self) -> tuple[int, int, int]:
        mode = self.flight_mode()
        status = MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY
        if self.fs.mode in (Mode.HOLD, Mode.LAND):
            status = MAV_STATE_CRITICAL
        return px4.base_mode(mode, self.armed), mode, status

    def heartbeat(self) -> Heartbeat:
        base, mode, status = self._heartbeat_key()
        return Heartbeat(
            autopilot=MAV_AUTOPILOT_PX4, base_mode=base, custom_mode=mode, system_status=status
        )

    def _send_heartbeat(self) -> None:
        self._hb_key = self._heartbeat_key()
        self.ep.send(self.heartbeat())

    def autopilot_version(self) -> AutopilotVersion:
        return AutopilotVersion(
            CAPABILITIES, FLIGHT_SW_VERSION, uid=0x4544_4745_0000_0000 | self.cfg.system_id
        )

    def home_position(self) -> HomePosition:
        return HomePosition(tuple(self.home_ned), time_usec=int(self.t_sim_s * 1e6))

    def _status(self, text: str, severity: int = MAV_SEVERITY_INFO) -> None:
        log.info("t=%.3f s %s", self.t_sim_s, text)
        self.ep.send(StatusText(severity, text[:50]))

    # ---- failsafe and the command actually flown -------------------------------------------
    def _outside_geofence(self) -> bool:
        return self.fs_cfg.geofence.outside(self.state[dynamics.POS] - self.home_ned)

    def _cmd_leaves_fence(self) -> bool:
        """In HOLD: whether the edge's latest command would take the vehicle out of the fence
        (then it is not handed control back, however well its commands stream)."""
        return self.fs_cfg.geofence.predicts_exit(
            self.state[dynamics.POS] - self.home_ned,
            self.state[dynamics.VEL],
            self.cmd_q,
            self.cmd_thrust,
            self.cfg.hold.hover_thrust,
            self.fs_cfg.fence_lookahead_s,
        )

    def _update_failsafe(self, t: float) -> None:
        holding = self.armed and self.fs.mode is Mode.HOLD
        inputs = Inputs(
            t_s=t,
            armed=self.armed,
            landed=self.landed,
            cmd_arrived=self._cmd_arrived,
            invalid_streak=self.invalid_streak,
            outside_geofence=self.armed and self._outside_geofence(),
            cmd_leaves_fence=holding and self._cmd_leaves_fence(),
        )
        self._cmd_arrived = False
        self.fs, transition = evaluate(self.fs, inputs, self.fs_cfg)
        if transition is not None:
            self._on_transition(transition)

    def _on_transition(self, tr: Transition) -> None:
        if tr.new is Mode.HOLD:
            self.hold_pos_ned = self._inside_fence(self.state[dynamics.POS].copy())
        if tr.old is Mode.HOLD and tr.new is Mode.EDGE:
            self.handback_start_s = tr.t_s
        if tr.new is Mode.LANDED:
            self.armed = False
        if tr.old is Mode.EDGE and self.requested is Requested.OFFBOARD:
            self.requested = Requested.NONE  # like PX4: after an offboard loss, re-select it
        text = f"{tr.old.value}->{tr.new.value}: {tr.cause}"
        log.warning("t=%.3f s failsafe %s", tr.t_s, text)
        self.log.log(
            "/vehicle/failsafe",
            {"t_vehicle_s": tr.t_s, "from": tr.old.value, "to": tr.new.value, "cause": tr.cause},
            publish_time_ns=int(tr.t_s * 1e9),
        )
        severity = MAV_SEVERITY_WARNING if tr.new in (Mode.HOLD, Mode.LAND) else MAV_SEVERITY_INFO
        self.ep.send(StatusText(severity, text[:50]))

    def _yaw(self) -> float:
        return rotation.quat_to_euler(self.state[dynamics.QUAT])[2]

    def _inside_fence(self, p_ned: np.ndarray) -> np.ndarray:
        """The nearest point inside the geofence (a hold outside it would be a trap)."""
        return self.home_ned + self.fs_cfg.geofence.nearest_inside(p_ned - self.home_ned)

    def _command_for_mode(self) -> tuple[tuple[float, ...], float]:
        mode = self.fs.mode
        req = self.requested
        if req is Requested.TAKEOFF:
            return self._hold(self._takeoff_target())
        if req is Requested.LAND:
            return self._land()
        if req is Requested.LOITER or (mode is Mode.IDLE and not self.landed):
            # IDLE in the air is the failsafe parked under an onboard mode: never cut thrust.
            return self._hold(self.hold_pos_ned)
        if mode is Mode.EDGE:
            return self._handback(self.t_sim_s)
        if mode is Mode.HOLD:
            q, thr = hold_command(
                self.state[dynamics.POS],
                self.state[dynamics.VEL],
                self._yaw(),
                self.hold_pos_ned,
                self.cfg.hold,
            )
            self._hold_q, self._hold_thrust = tuple(q), float(thr)
            return self._hold_q, self._hold_thrust
        if mode is Mode.LAND:
            return self._land()
        return tuple(rotation.euler_to_quat(0.0, 0.0, self._yaw())), 0.0

    def _hold(self, target_ned: np.ndarray) -> tuple[tuple[float, ...], float]:
        s = self.state
        q, thr = hold_command(
            s[dynamics.POS], s[dynamics.VEL], self._yaw(), target_ned, self.cfg.hold
        )
        return tuple(q), float(thr)

    def _land(self) -> tuple[tuple[float, ...], float]:
        s, xy = self.state, self.hold_pos_ned[:2]
        q, thr = land_command(s[dynamics.POS], s[dynamics.VEL], self._yaw(), xy, self.cfg.hold)
        return tuple(q), float(thr)

    def _takeoff_target(self) -> np.ndarray:
        """The take-off's hold target: straight up from where it began, its height ramped at
        takeoff_speed_mps so that the climb rate is bounded by the ramp, not by the P gains."""
        climbed = self.cfg.takeoff_speed_mps * (self.t_sim_s - self.takeoff_start_s)
        target = self.takeoff_start_ned.copy()
        target[2] = max(self.takeoff_goal_z_ned, target[2] - climbed)
        return target

    # ---- onboard modes a ground station asked for ---------------------------------------------
    def _update_requested(self, t: float) -> None:
        if not self.armed:
            self.requested = Requested.NONE
            return
        z, vz = self.state[dynamics.POS][2], self.state[dynamics.VEL][2]
        if self.requested is Requested.TAKEOFF:
            ramp_done = self._takeoff_target()[2] <= self.takeoff_goal_z_ned
            if ramp_done and abs(z - self.takeoff_goal_z_ned) < 0.1 and abs(vz) < 0.3:
                self.hold_pos_ned = self._takeoff_target()
                self.requested = Requested.LOITER  # PX4 too loiters when a take-off is done
                self._status("Takeoff complete, loitering")
        elif self.requested is Requested.LAND and self.landed:
            self.armed = False  # PX4 disarms after an auto landing
            self.requested = Requested.NONE
            self._status("Landed, disarmed")

    def request(self, req: Requested, cause: str) -> Outcome:
        """Fly an onboard mode (or NONE: back to the failsafe's). The failsafe, if it was watching
        the edge (EDGE, HOLD), is parked in IDLE: the ground station now flies the vehicle."""
        if self.fs.mode in (Mode.LAND, Mode.LANDED) and req is not Requested.LAND:
            return denied("failsafe landing in progress")
        if req in (Requested.TAKEOFF, Requested.LOITER, Requested.LAND):
            if req is not Requested.TAKEOFF and self.requested is not Requested.LOITER:
                here = self.state[dynamics.POS].copy()
                self.hold_pos_ned = self.hold_pos_ned if self.fs.mode is Mode.HOLD else here
                self.hold_pos_ned = self._inside_fence(self.hold_pos_ned)
            if self.fs.mode in (Mode.EDGE, Mode.HOLD):
                old, t = self.fs.mode, self.t_sim_s
                self.fs = dataclasses.replace(self.fs, mode=Mode.IDLE, since_s=t)
                self._on_transition(Transition(old, Mode.IDLE, t, cause))
        self.requested = req
        return accepted()

    def takeoff(self, height_m: float | None) -> Outcome:
        """NAV_TAKEOFF flown on board. param7 is read as height above home: the simulator has
        no global frame, so PX4's AMSL altitude has no meaning here. NaN = MIS_TAKEOFF_ALT."""
        if not self.armed:
            return denied("takeoff: disarmed")
        if not self.landed:
            return denied("takeoff: already flying")
        height = self.cfg.takeoff_alt_m if height_m is None else height_m
        ceiling = self.fs_cfg.geofence_max_alt_m - 0.5
        if not 0.5 <= height <= ceiling:
            return denied(f"takeoff: height {height:.1f} m not in [0.5, {ceiling:.1f}]")
        out = self.request(Requested.TAKEOFF, "GCS: AUTO.TAKEOFF")
        if out.result is MavResult.ACCEPTED:
            self.takeoff_start_ned = self.state[dynamics.POS].copy()
            self.takeoff_goal_z_ned = self.home_ned[2] - height
            self.takeoff_start_s = self.t_sim_s
        return out

    def land(self) -> Outcome:
        if not self.armed or self.landed:
            return denied("land: not flying")
        return self.request(Requested.LAND, "GCS: AUTO.LAND")

    def offboard(self) -> Outcome:
        """DO_SET_MODE OFFBOARD: like PX4, only while valid setpoints are streaming."""
        if not self.armed:
            return denied("offboard: disarmed")
        if self.fs.mode in (Mode.LAND, Mode.LANDED):
            return denied("failsafe landing in progress")
        pending = self.pending_cmd
        if pending is None or self.t_sim_s - pending[2] > self.fs_cfg.link_timeout_s:
            return denied("offboard: no setpoints streaming")
        self.requested = Requested.OFFBOARD
        if self.fs.mode is Mode.IDLE:
            # Fly the stream's latest setpoint now: the failsafe takes IDLE -> EDGE next tick
            # and from then on watches the stream (EDGE -> HOLD when it stops).
            self.cmd_q, self.cmd_thrust = pending[0], pending[1]
            self._cmd_arrived = True
        return accepted()

    def set_message_interval(self, msg_id: float, interval_us: float) -> Outcome:
        """SET_MESSAGE_INTERVAL: -1 disables, 0 restores the default, else the period in us
        (at most the physics rate: telemetry goes out on physics ticks)."""
        if math.isnan(msg_id) or math.isnan(interval_us):
            return denied("interval: NaN")
        mid = int(msg_id)
        if mid == MSG_ID_HEARTBEAT:
            return denied("HEARTBEAT rate is fixed")
        if mid not in STREAMS:
            return denied(f"interval: message {mid} is not a stream")
        if interval_us == 0:
            self.stream_rate_override.pop(mid, None)
        elif interval_us == -1:
            self.stream_rate_override[mid] = 0.0
        elif interval_us > 0 and 1e6 / interval_us <= self.p.physics_rate_hz:
            self.stream_rate_override[mid] = 1e6 / interval_us
        else:
            return denied(f"interval: {interval_us:.0f} us (> {self.p.physics_rate_hz:.0f} Hz)")
        return accepted()

    def _handback(self, t: float) -> tuple[tuple[float, ...], float]:
        """The edge's command, blended in from the last hold command after a HOLD -> EDGE
        hand-back, so that the switch puts no step into thrust or attitude: over handback_s
        the applied command moves at most |edge - hold| * dt / handback_s per physics step."""
        if self.handback_start_s is None:
            return self.cmd_q, self.cmd_thrust
        dur = self.fs_cfg.handback_s
        a = 1.0 if dur <= 0 else (t - self.handback_start_s) / dur
        if a >= 1.0:
            self.handback_start_s = None
            return self.cmd_q, self.cmd_thrust
        q0, q1 = np.asarray(self._hold_q), np.asarray(self.cmd_q)
        if float(q0 @ q1) < 0.0:  # same rotation, shortest way
            q1 = -q1
        q = (1.0 - a) * q0 + a * q1
        q /= np.linalg.norm(q)
        return tuple(q), (1.0 - a) * self._hold_thrust + a * self.cmd_thrust

    # ---- inbound -------------------------------------------------------------------------
    def _handle(self, inbound: Inbound) -> None:
        msg = inbound.msg
        match msg:
            case SetAttitudeTarget():
                self._on_attitude_target(msg, inbound)
            case CommandLong():
                self._on_command(msg.command, msg.params, msg, inbound)
            case CommandInt():
                params = (*msg.params, float(msg.x), float(msg.y), msg.z)
                self._on_command(msg.command, params, msg, inbound)
            case ParamRequestList() | ParamRequestRead() | ParamSet():
                self._on_param(msg, inbound)
            case Timesync() if msg.tc1_ns == 0:
                t_rx_ns = int(self._mono_to_sim_s(inbound.t_rx_ns) * 1e9)
                self.ep.send(Timesync(tc1_ns=max(1, t_rx_ns), ts1_ns=msg.ts1_ns))
            case _:
                pass

    def _sender_refusal(self, inbound: Inbound) -> str | None:
        return self.senders.refusal(inbound.sysid, inbound.compid, inbound.signed)

    def _log_refusal(self, t_s: float, reason: str, inbound: Inbound, what: str) -> None:
        """Every refusal counted and logged with the sender's ids and what it asked for."""
        self.counters.refuse(reason)
        self.log.log(
            "/vehicle/refused",
            {
                "t_vehicle_s": t_s,
                "reason": reason,
                "what": what,
                "sysid": inbound.sysid,
                "compid": inbound.compid,
                "signed": inbound.signed,
            },
            publish_time_ns=int(t_s * 1e9),
        )

    def judge_attitude_target(
        self, msg: SetAttitudeTarget, inbound: Inbound, t_rx_s: float
    ) -> tuple[str | None, bool, bool]:
        """(why the command must be refused or None, sent by the edge, stamped on our clock).
        No side effects: lockstep also asks it ahead of time (vehicle_sim/lockstep.py)."""
        reason = self._sender_refusal(inbound)
        from_edge = reason is None
        if reason is None:
            reason = check_attitude_command(msg, self.cfg)
        vehicle_clock = from_edge and listed(
            inbound.sysid, inbound.compid, self.cfg.vehicle_clock_senders
        )
        if reason is None and vehicle_clock:
            # Only senders that stamp with our clock can be checked for staleness; the rest
            # (MAVSDK: its own boot time) are guarded by the arrival-time link timeout alone.
            age_s = t_rx_s - msg.time_boot_ms / 1000.0
            if age_s > self.fs_cfg.max_command_age_s:
                reason = "stale"
            elif age_s < -0.05:  # computed from a state we have not produced yet
                reason = "future_stamp"
        if reason is None and not self.armed:
            reason = "disarmed"
        return reason, from_edge, vehicle_clock

    def flies_setpoints(self, vehicle_clock: bool) -> bool:
        """Whether a valid setpoint is flown: the edge's unless a ground station asked for an
        onboard mode; anyone else's only once it has selected OFFBOARD (as on PX4)."""
        req = self.requested
        return req is Requested.OFFBOARD or (req is Requested.NONE and vehicle_clock)

    def _on_attitude_target(self, msg: SetAttitudeTarget, inbound: Inbound) -> None:
        t_rx_s = self._mono_to_sim_s(inbound.t_rx_ns)
        reason, from_edge, vehicle_clock = self.judge_attitude_target(msg, inbound, t_rx_s)
        if reason is not None:
            if from_edge and reason != "disarmed":
                self.invalid_streak += 1
            self._log_refusal(t_rx_s, reason, inbound, "SET_ATTITUDE_TARGET")
            return
        self.invalid_streak = 0
        q = unit_quaternion(msg.q_ned)
        self.pending_cmd = (q, float(msg.thrust_norm), t_rx_s)
        if not self.flies_setpoints(vehicle_clock):  # kept (for OFFBOARD), not flown
            self.counters.refuse("not_offboard")
            return
        self.cmd_q = q
        self.cmd_thrust = float(msg.thrust_norm)
        self.cmd_state_stamp_ms = msg.time_boot_ms
        self._cmd_arrived = True
        self.counters.commands_applied += 1
        self.log.log(
            "/vehicle/command",
            {
                "t_vehicle_s": t_rx_s,  # applied on arrival (used from the next physics step on)
                "t_rx_mono_ns": inbound.t_rx_ns,
                "seq": inbound.seq,
                "state_stamp_ms": msg.time_boot_ms,
                "q_ned": self.cmd_q,
                "thrust_norm": self.cmd_thrust,
                # The whole loop on the vehicle's own clock: state stamp -> this command applied.
                "L_total_ms": t_rx_s * 1000.0 - msg.time_boot_ms if vehicle_clock else None,
            },
            publish_time_ns=int(t_rx_s * 1e9),
        )

    def _on_command(
        self,
        command: int,
        params: tuple[float, ...],
        msg: CommandLong | CommandInt,
        inbound: Inbound,
    ) -> None:
        """One COMMAND_LONG/COMMAND_INT for us: exactly one COMMAND_ACK, then any reply."""
        if msg.target_system not in (0, self.cfg.system_id) or msg.target_component not in (
            0,
            self.cfg.component_id,
        ):
            self.counters.refuse("wrong_target")  # another system's or component's
            return
        refusal = None if commands.is_read_only(command) else self._sender_refusal(inbound)
        if refusal is not None:
            # Answered (a client must not wait out retries) but not announced: a STATUSTEXT per
            # stranger's command would let anyone flood the link with our replies.
            name = commands.command_name(command)
            self._log_refusal(self.t_sim_s, refusal, inbound, name)
            self.ep.send(CommandAck(command, int(MavResult.DENIED), inbound.sysid, inbound.compid))
            log.warning(
                "t=%.3f s refused %s from %d/%d: %s",
                self.t_sim_s, name, inbound.sysid, inbound.compid, refusal,
            )  # fmt: skip
            return
        outcome = commands.handle(self, command, params, (inbound.sysid, inbound.compid))
        if outcome.result is MavResult.UNSUPPORTED:
            self.counters.refuse("unsupported_command")
        elif outcome.result is not MavResult.ACCEPTED:
            self.counters.refuse("command_denied")
        self.ep.send(CommandAck(command, int(outcome.result), inbound.sysid, inbound.compid))
        if outcome.reason:
            self._status(outcome.reason, MAV_SEVERITY_WARNING)
        for reply in outcome.then:
            self.ep.send(reply)

    def arm_disarm(self, arm: bool, force: bool, sender: tuple[int, int]) -> Outcome:
        if arm:
            if not self.armed and not self.landed and not force:
                return denied("arm: not on the ground")
            if not self.armed:
                self.home_ned = self.state[dynamics.POS].copy()
                self.armed = True
                self._log_arming("armed", sender, force)
                return accepted(self.home_position())  # PX4 sends the new home on arming
            return accepted()
        airborne = self.armed and not self.landed
        if airborne and not force:
            return denied("disarm: in the air (force needed)")  # never cut motors in flight
        if self.armed:
            self._log_arming("disarmed in flight" if airborne else "disarmed", sender, force)
        self.armed = False
        self.requested = Requested.NONE
        if self.fs.mode is not Mode.DISARMED:  # the transition names who did it
            old, t = self.fs.mode, self.t_sim_s
            self.fs = dataclasses.replace(self.fs, mode=Mode.DISARMED, since_s=t)
            how = " (forced, in flight)" if airborne else ""
            cause = f"disarmed by {sender[0]}/{sender[1]}{how}"
            self._on_transition(Transition(old, Mode.DISARMED, t, cause))
        return accepted()

    def _log_arming(self, event: str, sender: tuple[int, int], force: bool) -> None:
        log.warning("t=%.3f s %s by %d/%d%s", self.t_sim_s, event, *sender, " (force)" * force)
        self.log.log(
            "/vehicle/arming",
            {"t_vehicle_s": self.t_sim_s, "event": event, "sysid": sender[0],
             "compid": sender[1], "force": force},
            publish_time_ns=int(self.t_sim_s * 1e9),
        )  # fmt: skip

    def _on_param(
        self, msg: ParamRequestList | ParamRequestRead | ParamSet, inbound: Inbound
    ) -> None:
        if msg.target_system not in (0, self.cfg.system_id) or msg.target_component not in (
            0,
            self.cfg.component_id,
        ):
            return
        settings = params_protocol.Settings(self.cfg, self.fs_cfg)
        refusal = self._sender_refusal(inbound) if isinstance(msg, ParamSet) else None
        if refusal is not None:
            # As for a refused value: the current one goes back, so the client sees no change.
            self._log_refusal(self.t_sim_s, refusal, inbound, f"PARAM_SET {msg.param_id}")
            for reply in params_protocol.current_value(msg.param_id, settings):
                self.ep.send(reply)
            return
        new, replies = params_protocol.handle(msg, settings)
        if new is not settings:
            self.cfg, self.fs_cfg = new.vehicle, new.failsafe
            self.log.log(
                "/vehicle/param_set",
                {"t_vehicle_s": self.t_sim_s, "name": msg.param_id, "value": replies[0].value},
                publish_time_ns=int(self.t_sim_s * 1e9),
            )
        for reply in replies:
            self.ep.send(reply)


def serve(server: VehicleServer, max_sim_s: float | None = None) -> None:
    """Run until SIGINT/SIGTERM; the log is closed cleanly on either."""

    def _on_signal(signum: int, _frame: object) -> None:
        server.stop()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGUSR1, lambda _signum, _frame: server.edge_gone.set())
    server.run(max_sim_s=max_sim_s)
    if server.edge_gone.is_set() and not server.armed and not server._stop.is_set():
        # `edgempc fly` waits for this line's process to end; the line says why it did.
        print(
            f"vehicle: disarmed at t={server.t_sim_s:.3f} s (vehicle clock) with the edge gone: "
            "exiting",
            file=sys.stderr,
            flush=True,
        )
