"""The simulated vehicle process: truth physics paced to wall-clock time behind a MAVLink endpoint.

Clocks: the vehicle's clock is its sim time `t_sim_s` (MAVLink `time_boot_ms` = sim time), which
in this real-time mode advances with CLOCK_MONOTONIC from the moment the process booted. The
physics runs at `physics_rate_hz`; telemetry goes out on the physics ticks it falls on, stamped
with the sim time of the state it carries.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from failsafe.hold_controller import hold_command, land_command
from failsafe.monitor import FailsafeConfig, FailsafeState, Inputs, Mode, Transition, evaluate
from mavlink_bridge import frames
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.messages import (
    ARM_DISARM_FORCE_MAGIC,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_STATE_ACTIVE,
    MAV_STATE_CRITICAL,
    MAV_STATE_STANDBY,
    Attitude,
    AttitudeTarget,
    AttitudeTypeMask,
    CommandAck,
    CommandLong,
    Heartbeat,
    Inbound,
    LocalPositionNed,
    MavResult,
    SetAttitudeTarget,
    StatusText,
    SysStatus,
    Timesync,
)
from runlog.schemas import POSE_IN_FRAME, pose_in_frame
from runlog.writer import McapLog, NullLog
from vehicle_sim import dynamics
from vehicle_sim.disturbances import SensorNoise, WindModel
from vehicle_sim.settings import VehicleConfig

log = logging.getLogger("edgempc.vehicle")

MODE_NUMBER = {m: i for i, m in enumerate(Mode)}  # HEARTBEAT custom_mode (ours, not PX4's yet)
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6


@dataclass
class VehicleCounters:
    commands_applied: int = 0
    refused: dict[str, int] = field(default_factory=dict)
    telemetry_sent: int = 0
    steps: int = 0
    overruns: int = 0  # ticks where the loop fell behind by more than max_catchup_s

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
        self.p = cfg.params
        self.dt_s = 1.0 / self.p.physics_rate_hz
        rng = np.random.default_rng(cfg.seed)
        self.wind = WindModel(cfg.wind, rng)
        self.noise = SensorNoise(cfg.noise, rng)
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
        self.invalid_streak = 0  # commands from the edge refused in a row
        self.handback_start_s: float | None = None  # HOLD -> EDGE blend under way since
        self._hold_q: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)  # last hold command (blend start)
        self._hold_thrust = 0.0
        self.step_index = 0
        self._boot_ns = time.monotonic_ns()
        self._stop = threading.Event()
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
        self._log_clock("boot")
        self._send_heartbeat()
        while not self._stop.is_set():
            now = time.monotonic_ns()
            wait_s = (next_tick_ns - now) / 1e9
            busy_start = time.monotonic_ns()
            for inbound in self.ep.poll(max(0.0, wait_s)):
                self._handle(inbound)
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
                "overruns": self.counters.overruns,
            },
            publish_time_ns=int(self.t_sim_s * 1e9),
        )

    def _tick(self) -> None:
        t = self.t_sim_s
        self._update_failsafe(t)
        q_cmd, thrust = self._command_for_mode()
        self.applied_q, self.applied_thrust = tuple(q_cmd), float(thrust)
        wind = self.wind.step(self.dt_s)
        cmd = dynamics.AttitudeCmd(self.applied_q, self.applied_thrust)
        new_state, landed = dynamics.step(self.state, cmd, self.p, self.dt_s, wind)
        if np.all(np.isfinite(new_state)):
            self.state, self.landed = new_state, landed
        else:  # never expected (inputs are validated); a NaN must not enter the truth state
            log.error("non-finite truth state at t=%.3f s; step discarded", t)
        self.step_index += 1
        self.counters.steps += 1
        self._emit(self.step_index)

    def _rate_due(self, k: int, rate_hz: float) -> bool:
        """True on the physics ticks where a stream of `rate_hz` falls due (tick k)."""
        per = self.p.physics_rate_hz / rate_hz
        return int(k / per) != int((k - 1) / per)

    def _emit(self, k: int) -> None:
        t_ms = int(round(self.t_sim_s * 1000))
        if self._rate_due(k, self.cfg.telemetry_rate_hz):
            p, v, q = self.noise.apply(
                self.state[dynamics.POS], self.state[dynamics.VEL], self.state[dynamics.QUAT]
            )
            roll, pitch, yaw = frames.quat_to_euler(q)
            w = self.state[dynamics.OMEGA]
            self.ep.send(LocalPositionNed(t_ms, tuple(p), tuple(v)))
            self.ep.send(Attitude(t_ms, roll, pitch, yaw, tuple(w)))
            self.ep.send(AttitudeTarget(t_ms, tuple(self.applied_q), self.applied_thrust))
            self.counters.telemetry_sent += 1
        if self._rate_due(k, self.cfg.truth_log_rate_hz):
            s = self.state
            roll, pitch, yaw = frames.quat_to_euler(s[dynamics.QUAT])
            self.log.log(
                "/vehicle/truth",
                {
                    "t_vehicle_s": self.t_sim_s,
                    "pos_ned_m": s[dynamics.POS],
                    "vel_ned_mps": s[dynamics.VEL],
                    "q_ned": s[dynamics.QUAT],
                    "rpy_ned_rad": [roll, pitch, yaw],
                    "omega_frd_radps": s[dynamics.OMEGA],
                    "thrust_norm": float(s[dynamics.THRUST]),
                    "thrust_cmd_norm": self.applied_thrust,
                    "landed": self.landed,
                    "mode": self.fs.mode.value,
                },
                publish_time_ns=int(self.t_sim_s * 1e9),
            )
            self.log.log(
                "/vehicle/pose",
                pose_in_frame(self.t_sim_s, "ned", s[dynamics.POS], s[dynamics.QUAT]),
                publish_time_ns=int(self.t_sim_s * 1e9),
                schema=POSE_IN_FRAME,
            )
        if self._rate_due(k, self.cfg.heartbeat_rate_hz):
            self._send_heartbeat()
        if self._rate_due(k, 1.0):
            self._log_counters()
        if self._rate_due(k, self.cfg.sys_status_rate_hz):
            load = int(1000 * self._busy_ns / max(1, int(self.t_sim_s * 1e9)))
            self.ep.send(
                SysStatus(
                    load_permille=min(1000, load),
                    errors_comm=sum(self.counters.refused.values()) % 65536,
                )
            )

    def _send_heartbeat(self) -> None:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        status = MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY
        if self.fs.mode in (Mode.HOLD, Mode.LAND):
            status = MAV_STATE_CRITICAL
        self.ep.send(
            Heartbeat(base_mode=base, custom_mode=MODE_NUMBER[self.fs.mode], system_status=status)
        )

    # ---- failsafe and the command actually flown -------------------------------------------
    def _outside_geofence(self) -> bool:
        rel = self.state[dynamics.POS] - self.home_ned
        return bool(
            math.hypot(rel[0], rel[1]) > self.fs_cfg.geofence_radius_m
            or -rel[2] > self.fs_cfg.geofence_max_alt_m
        )

    def _update_failsafe(self, t: float) -> None:
        inputs = Inputs(
            t_s=t,
            armed=self.armed,
            landed=self.landed,
            cmd_arrived=self._cmd_arrived,
            invalid_streak=self.invalid_streak,
            outside_geofence=self.armed and self._outside_geofence(),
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
        return frames.quat_to_euler(self.state[dynamics.QUAT])[2]

    def _inside_fence(self, p_ned: np.ndarray) -> np.ndarray:
        """The nearest point inside the geofence (a hold outside it would be a trap)."""
        margin = 0.5
        rel = p_ned - self.home_ned
        r = math.hypot(rel[0], rel[1])
        limit = self.fs_cfg.geofence_radius_m - margin
        if r > limit:
            rel[:2] *= limit / r
        rel[2] = max(rel[2], -(self.fs_cfg.geofence_max_alt_m - margin))
        return self.home_ned + rel

    def _command_for_mode(self) -> tuple[tuple[float, ...], float]:
        mode = self.fs.mode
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
            q, thr = land_command(
                self.state[dynamics.POS],
                self.state[dynamics.VEL],
                self._yaw(),
                self.hold_pos_ned[:2],
                self.cfg.hold,
            )
            return tuple(q), thr
        return tuple(frames.euler_to_quat(0.0, 0.0, self._yaw())), 0.0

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
                self._on_command_long(msg, inbound)
            case Timesync() if msg.tc1_ns == 0:
                t_rx_ns = int(self._mono_to_sim_s(inbound.t_rx_ns) * 1e9)
                self.ep.send(Timesync(tc1_ns=max(1, t_rx_ns), ts1_ns=msg.ts1_ns))
            case _:
                pass

    def _from_edge(self, inbound: Inbound) -> bool:
        return any(
            inbound.sysid == sysid and compid in (0, inbound.compid)
            for sysid, compid in self.cfg.command_senders
        )

    def _on_attitude_target(self, msg: SetAttitudeTarget, inbound: Inbound) -> None:
        t_rx_s = self._mono_to_sim_s(inbound.t_rx_ns)
        from_edge = self._from_edge(inbound)
        reason = None if from_edge else "unknown_sender"
        if reason is None:
            reason = check_attitude_command(msg, self.cfg)
        if reason is None:
            age_s = t_rx_s - msg.time_boot_ms / 1000.0
            if age_s > self.fs_cfg.max_command_age_s:
                reason = "stale"
            elif age_s < -0.05:  # computed from a state we have not produced yet
                reason = "future_stamp"
        if reason is None and not self.armed:
            reason = "disarmed"
        if reason is not None:
            if from_edge and reason != "disarmed":
                self.invalid_streak += 1
            self.counters.refuse(reason)
            self.log.log(
                "/vehicle/refused",
                {"t_vehicle_s": t_rx_s, "reason": reason, "sysid": inbound.sysid},
                publish_time_ns=int(t_rx_s * 1e9),
            )
            return
        self.invalid_streak = 0
        norm = math.sqrt(sum(c * c for c in msg.q_ned))
        self.cmd_q = tuple(c / norm for c in msg.q_ned)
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
                "L_total_ms": t_rx_s * 1000.0 - msg.time_boot_ms,
            },
            publish_time_ns=int(t_rx_s * 1e9),
        )

    def _on_command_long(self, msg: CommandLong, inbound: Inbound) -> None:
        if msg.target_system not in (0, self.cfg.system_id):
            self.counters.refuse("wrong_target")
            return
        if not all(math.isfinite(p) for p in msg.params):
            self.counters.refuse("non_finite")
            self.ep.send(
                CommandAck(msg.command, int(MavResult.DENIED), inbound.sysid, inbound.compid)
            )
            return
        result = MavResult.UNSUPPORTED
        if msg.command == MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(msg.params[0] >= 0.5, msg.params[1] == ARM_DISARM_FORCE_MAGIC)
        self.ep.send(CommandAck(msg.command, int(result), inbound.sysid, inbound.compid))

    def _arm_disarm(self, arm: bool, force: bool) -> MavResult:
        if arm:
            if not self.armed and not self.landed and not force:
                return MavResult.DENIED
            if not self.armed:
                self.home_ned = self.state[dynamics.POS].copy()
            self.armed = True
            return MavResult.ACCEPTED
        if self.armed and not self.landed and not force:
            return MavResult.DENIED  # never cut the motors in the air unless forced
        self.armed = False
        return MavResult.ACCEPTED


def serve(server: VehicleServer, max_sim_s: float | None = None) -> None:
    """Run until SIGINT/SIGTERM; the log is closed cleanly on either."""

    def _on_signal(signum: int, _frame: object) -> None:
        server.stop()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    server.run(max_sim_s=max_sim_s)
