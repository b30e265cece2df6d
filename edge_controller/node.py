"""The edge controller process: mission runner + NMPC behind a MAVLink endpoint.

Control path per period: latest state (already received and stamped by the kernel) -> model
frame -> reference over the horizon -> NMPC step -> SET_ATTITUDE_TARGET. Logging is a queue put;
nothing on this path waits on the disk or the bus.

Clocks: `*_ns` without a prefix are this process's CLOCK_MONOTONIC; `t_vehicle_s` and
`time_boot_ms` are the vehicle's clock. Mission time is `t_vehicle_s - t0_vehicle_s`, so the
report can rebuild the reference from the vehicle's own log.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from configs.loader import to_dict
from edge_controller.clock_sync import ClockSync
from edge_controller.estimator import DelayedStateEstimator
from edge_controller.missions import Mission, MissionConfig
from edge_controller.mpc import Mpc
from edge_controller.settings import ControllerConfig
from geometry import rotation
from mavlink_bridge import frames
from mavlink_bridge.endpoint import LOCKSTEP_SPIN_S, MavEndpoint
from mavlink_bridge.messages import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    PX4_MAIN_MODE_OFFBOARD,
    Attitude,
    CommandAck,
    CommandLong,
    Heartbeat,
    Inbound,
    LocalPositionNed,
    MavResult,
    SetAttitudeTarget,
    StatusText,
    Timesync,
    px4_main_mode,
)
from runlog.schemas import POSE_IN_FRAME, pose_in_frame
from runlog.writer import McapLog, NullLog

log = logging.getLogger("edgempc.edge")
# Telemetry silent this long (CLOCK_MONOTONIC, ns) is said on stderr: far beyond a lossy link's
# gaps at 50 Hz, short of any vehicle_lost_s.
_QUIET_NOTICE_NS = 1_000_000_000


class EdgeError(RuntimeError):
    """The edge cannot fly: no vehicle, no clock sync, arming refused... (message says which)."""


@dataclass
class EdgeResult:
    completed: bool  # the whole mission flown, landed and disarmed
    reason: str
    commands_sent: int = 0
    stale_skips: int = 0  # periods with no fresh state: nothing sent, the vehicle holds
    overruns: int = 0  # periods that started late by more than one period
    t0_vehicle_s: float | None = None
    mission_cut_s: float | None = None


class EdgeNode:
    def __init__(
        self,
        cfg: ControllerConfig,
        mission_cfg: MissionConfig,
        endpoint: MavEndpoint,
        run_log: McapLog | NullLog | None = None,
        cut_s: float | None = None,
        progress: Callable[[str], None] | None = None,
        lockstep_delays_s: tuple[float, float, float] | None = None,
        bus=None,
        bus_metadata: dict[str, dict[str, str]] | None = None,
    ) -> None:
        self.cfg = cfg
        self.mission_cfg = mission_cfg
        self.ep = endpoint
        self.log = run_log or NullLog()
        # The log is written while we wait (on our own thread while we spin), after any
        # preparation left for the wait (see _prepare).
        self.ep.on_wait, self.ep.on_spin = self.log.set_idle, self._on_spin
        self._idle_tasks: list[Callable[[], object]] = []
        self.cut_s = cut_s
        # Lockstep: the (d1, d2, d_down) the vehicle simulates, in seconds; None = real time.
        self.lockstep_delays_s = lockstep_delays_s
        self._phase: str | None = None
        self.bus = bus  # an edgempc.bus.EdgeBus, or None: the bus is never needed to fly
        self._next_status_ns = 0
        self._next_meta_ns = 0
        self._start_event: dict | None = None  # re-sent on the bus for late recorders
        self.bus_metadata = bus_metadata or {}
        self._last_hb_key: tuple | None = None
        self.progress = progress or (lambda text: print(text, file=sys.stderr, flush=True))
        self.period_ns = int(round(1e9 / cfg.rate_hz))
        mpc_settings = cfg.mpc
        if lockstep_delays_s is not None:
            # Sim time waits for the solver, so a slow solve is not late: and a deadline on
            # wall time would make a run depend on the machine's load, not only on its seed.
            mpc_settings = dataclasses.replace(mpc_settings, deadline_s=None)
        elif mpc_settings.deadline_s is None:
            mpc_settings = dataclasses.replace(mpc_settings, deadline_s=1.0 / cfg.rate_hz)
        self.mpc = Mpc(cfg.model, mpc_settings)
        self.sync = ClockSync()
        self.estimator = DelayedStateEstimator(cfg.model, cfg.estimator)
        self._recent_solve_s: collections.deque[float] = collections.deque(maxlen=25)
        self.pos: Inbound | None = None
        self.att: Inbound | None = None
        self.heartbeat: Heartbeat | None = None
        self.heartbeat_rx_ns = 0
        self._armed_ns: int | None = None  # when our arm command was accepted
        self._out_of_offboard_ns = 0  # since when the vehicle's heartbeat shows another mode
        self._quiet_said = False  # "no telemetry" said, and not yet "back"
        self._last_step_ns = 0  # how long the previous control step took, all of it
        self.acks: list[CommandAck] = []
        self.result = EdgeResult(False, "not started", mission_cut_s=cut_s)
        self._stop = threading.Event()
        self._u_prev = cfg.model.hover_input()
        self._n_logged = 0
        # States received and not yet logged, with their d1 (ms) as it was on arrival: logged
        # once the command they lead to is out (or by the next poll), off the control path.
        self._states_unlogged: list[tuple[Inbound, float | None]] = []
        # The whole predicted plan is large (N+1 states); logging it at about 5 Hz keeps the
        # edge log small while still showing how the plan evolves.
        self.prediction_log_every = max(1, round(cfg.rate_hz / 5))

    def stop(self) -> None:
        self._stop.set()

    # ---- inbound -------------------------------------------------------------------------
    def _pump(self, timeout_s: float, spin_s: float = 0.0) -> None:
        self._log_states()
        for inbound in self.ep.poll(max(0.0, timeout_s), spin_s):
            if inbound.sysid != self.cfg.target_system:
                continue
            msg = inbound.msg
            match msg:
                case LocalPositionNed():
                    self.pos = inbound
                    self._states_unlogged.append((inbound, self._d1_ms(inbound)))
                    self._measure()
                case Attitude():
                    self.att = inbound
                    self._measure()
                case Heartbeat():
                    self.heartbeat = msg
                    self.heartbeat_rx_ns = inbound.t_rx_ns
                case Timesync():
                    sample = self.sync.on_reply(msg, inbound.t_rx_ns)
                    if sample is not None:
                        self.log.log(
                            "/edge/timesync",
                            {"rtt_ms": sample.rtt_ns / 1e6, "offset_ms": sample.offset_ns / 1e6},
                            publish_time_ns=inbound.t_rx_ns,
                        )
                case CommandAck():
                    self.acks.append(msg)
                case StatusText():
                    self.progress(f"vehicle: {msg.text}")
                    self.log.log(
                        "/edge/statustext",
                        {"severity": msg.severity, "text": msg.text},
                        inbound.t_rx_ns,
                    )

    def _measure(self) -> None:
        """Position and attitude of one vehicle stamp make one full-state measurement."""
        if self.pos is None or self.att is None:
            return
        pos, att = self.pos.msg, self.att.msg
        if pos.time_boot_ms != att.time_boot_ms:
            return
        z = frames.ned_state_to_model(
            np.asarray(pos.pos_ned_m), np.asarray(pos.vel_ned_mps), att.roll_rad, att.pitch_rad
        )
        self.estimator.add_measurement(pos.time_boot_ms / 1000.0, z)

    def _expected_delays_s(self) -> tuple[float, float]:
        """(d2, d_down) the next command should expect: recent solve times, half the round trip."""
        d2 = float(np.median(self._recent_solve_s)) if self._recent_solve_s else 0.002
        kept = self.sync.kept()
        d_down = min(s.rtt_ns for s in kept) / 2e9 if kept else 0.0
        return d2, d_down

    def _pump_until(self, deadline_ns: int) -> None:
        while not self._stop.is_set():
            remaining = deadline_ns - time.monotonic_ns()
            if remaining <= 0:
                return
            self._pump(remaining / 1e9)

    def _d1_ms(self, inbound: Inbound) -> float | None:
        """How long the state took to arrive (ms), by the clock sync as it is now."""
        if not self.sync.synced:
            return None
        return (inbound.t_rx_ns - self.sync.to_edge_ns(inbound.msg.time_boot_ms / 1000)) / 1e6

    def _log_states(self) -> None:
        """The states received since the last call, into the log (and onto the bus)."""
        for inbound, d1_ms in self._states_unlogged:
            msg = inbound.msg
            self._record(
                "/edge/state",
                {
                    "time_boot_ms": msg.time_boot_ms,
                    "t_rx_ns": inbound.t_rx_ns,
                    "pos_ned_m": msg.pos_ned_m,
                    "vel_ned_mps": msg.vel_ned_mps,
                    "d1_ms": d1_ms,
                },
                publish_time_ns=inbound.t_rx_ns,
            )
        self._states_unlogged.clear()

    # ---- set-up steps --------------------------------------------------------------------
    def _wait_for(self, what: str, ready: Callable[[], bool], timeout_s: float) -> None:
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        while not ready():
            if self._stop.is_set():
                raise EdgeError(f"stopped while waiting for {what}")
            if time.monotonic_ns() > deadline:
                problem = self.ep.signing_problem()  # a key mismatch looks like silence
                raise EdgeError(
                    f"no {what} from system {self.cfg.target_system} within {timeout_s} s"
                    + (f": signing mismatch: {problem}" if problem else "")
                )
            self._pump(0.05)

    def _sync_clock(self) -> None:
        for _ in range(10):
            self.ep.send(self.sync.request(time.monotonic_ns()))
            self._pump_until(time.monotonic_ns() + 20_000_000)
        self._wait_for("TIMESYNC reply", lambda: self.sync.synced, 2.0)

    def _command(
        self,
        command: int,
        params: tuple[float, ...],
        what: str,
        tries: int = 5,
        armed_after: bool | None = None,
    ) -> None:
        """COMMAND_LONG until its ACK. With `armed_after`, a HEARTBEAT sent after the first try
        that shows that armed state counts as done too: on a lossy link every ACK can be lost
        while the command itself got through (30 % loss each way: 3 % of 5-try arm/disarms)."""
        msg = CommandLong(command, params, self.cfg.target_system, self.cfg.target_component)
        t_first_ns = time.monotonic_ns()
        for attempt in range(tries):
            self.acks.clear()
            self.ep.send(dataclasses.replace(msg, confirmation=attempt))
            deadline = time.monotonic_ns() + 500_000_000
            while time.monotonic_ns() < deadline and not self._stop.is_set():
                self._pump(0.05)
                if (
                    armed_after is not None
                    and self.heartbeat_rx_ns > t_first_ns
                    and self.heartbeat.armed == armed_after
                ):
                    return
                for ack in self.acks:
                    if ack.command != command:
                        continue
                    if ack.result == MavResult.ACCEPTED:
                        return
                    raise EdgeError(f"{what} refused by the vehicle: {MavResult(ack.result).name}")
        problem = self.ep.signing_problem()  # e.g. the vehicle refuses our unsigned commands
        hint = f": signing mismatch: {problem}" if problem else ""
        raise EdgeError(f"{what}: no COMMAND_ACK after {tries} tries{hint}")

    # ---- the flight ----------------------------------------------------------------------
    def _link_counters(self) -> dict:
        link = self.ep.link
        out = {
            "link_sent": getattr(link, "sent", None),
            "link_send_errors": getattr(link, "send_errors", None),
            "foreign_datagrams": self.ep.foreign_datagrams,
            "peer_switches": self.ep.peer_switches,
        }
        counters = getattr(link, "counters", None)
        if counters is not None:
            out["link_faults"] = dataclasses.asdict(counters)
            inner = getattr(link, "inner", None)
            out["link_sent"] = getattr(inner, "sent", None)
        return out

    def run(self) -> EdgeResult:
        try:
            self._fly()
        except EdgeError as exc:
            self.result.reason = str(exc)
            self.progress(f"edge: {exc}")
        finally:
            self._log_states()
            self.log.log(
                "/edge/result",
                dataclasses.asdict(self.result)
                | {"mpc_misses": self.mpc.misses, "mpc_failures": self.mpc.failures}
                | self._link_counters(),
                publish_time_ns=time.monotonic_ns(),
            )
        return self.result

    def _fly(self) -> None:
        self.progress(f"edge: warming up the {self.cfg.mpc.solver} NMPC (N={self.cfg.mpc.horizon})")
        self.mpc.warmup()
        self.progress("edge: waiting for the vehicle's HEARTBEAT")
        self._wait_for(
            "HEARTBEAT", lambda: self.heartbeat is not None, self.cfg.heartbeat_timeout_s
        )
        self._sync_clock()
        self._wait_for(
            "LOCAL_POSITION_NED and ATTITUDE",
            lambda: self.pos is not None and self.att is not None,
            3.0,
        )
        self._command(
            MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0), "arming", armed_after=True
        )
        self._armed_ns = time.monotonic_ns()
        self._request_offboard()
        self.progress("edge: armed; taking off")
        pos = self.pos.msg
        start_m = frames.ned_to_model_vec(pos.pos_ned_m)
        mission = Mission(self.mission_cfg, start_m, cut_s=self.cut_s)
        t0 = pos.time_boot_ms / 1000.0
        self.result.t0_vehicle_s = t0
        set_origin = getattr(self.ep.link, "set_origin", None)
        if set_origin is not None:  # fault injection: blackout windows count from take-off
            set_origin(time.monotonic_ns())
        self._start_event = {
            "event": "start",
            "t0_vehicle_s": t0,
            "start_m": start_m,
            "cut_s": self.cut_s,
            "t_traj_start_s": mission.t_traj_start_s,
            "t_traj_end_s": mission.t_traj_end_s,
            "t_land_end_s": mission.t_land_end_s,
        }
        self._record("/edge/mission", self._start_event, publish_time_ns=time.monotonic_ns())
        self._offsets_s = self.mpc.settings.dt_pred_s * np.arange(1, self.mpc.settings.horizon + 1)
        self._ref_memo: tuple | None = None
        loop = self._lockstep_loop if self.lockstep_delays_s is not None else self._control_loop
        self._mission, self._t0 = mission, t0
        landed = loop()
        if self._stop.is_set():
            self.result.reason = "stopped by signal"
            return
        if not landed:
            if self.result.reason == "not started":
                self.result.reason = "did not land in time"
            return
        self._settle_and_disarm()
        self.result.completed = True
        self.result.reason = "mission complete"
        self.progress("edge: landed and disarmed")

    # ---- the bus (optional): telemetry out, missions in ------------------------------------
    def _record(
        self, topic: str, payload: dict, publish_time_ns: int, schema=None, bus_topic=None
    ) -> None:
        """Into the MCAP log, and onto the bus as edgempc/<vehicle>/<last part of topic>."""
        self.log.log(topic, payload, publish_time_ns, schema=schema)
        if self.bus is not None:
            name = bus_topic or topic.rsplit("/", 1)[-1]
            # "mission" on the bus is the steering key: our mission events go beside it.
            self.bus.publish(
                "mission_event" if name == "mission" else name, payload, publish_time_ns
            )

    def _bus_tick(self) -> None:
        if self.bus is None:
            return
        new = self.bus.poll_mission()
        if new is not None:
            self._switch_mission(new)
        now = time.monotonic_ns()
        if self.bus_metadata and now >= self._next_meta_ns:
            # Settings for a recorder that joins late: `record` writes them as file metadata.
            self._next_meta_ns = now + 5_000_000_000
            self.bus.publish("run", self.bus_metadata, now)
            if self._start_event is not None:
                self.bus.publish("mission_event", self._start_event, now)
        if now >= self._next_status_ns:
            self._next_status_ns = now + 200_000_000
            self.bus.set_status(
                {
                    "phase": self._phase,
                    "mission": self._mission.config.name,
                    "commands_sent": self.result.commands_sent,
                    "armed": bool(self.heartbeat and self.heartbeat.armed),
                    "custom_mode": self.heartbeat.custom_mode if self.heartbeat else None,
                    "mpc_misses": self.mpc.misses,
                    "bus": self.bus.stats(),
                }
            )
        if self.heartbeat is not None:
            key = (self.heartbeat.armed, self.heartbeat.custom_mode, self.heartbeat.system_status)
            if key != self._last_hb_key:
                self._last_hb_key = key
                self.bus.publish(
                    "failsafe",
                    {"armed": key[0], "custom_mode": key[1], "system_status": key[2]},
                    now,
                )

    def _switch_mission(self, cfg: MissionConfig) -> None:
        """Fly a mission sent over the bus from where the vehicle is: its hover point is here,
        and after a second's hover its trajectory begins. Not during take-off or landing."""
        pos = self.pos.msg
        t_state_s = pos.time_boot_ms / 1000.0
        if self._mission.phase_at(t_state_s - self._t0) in ("takeoff", "land"):
            self.progress(f"edge: bus mission {cfg.name!r} ignored during take-off or landing")
            self.log.log(
                "/edge/mission", {"event": "switch_ignored", "name": cfg.name}, time.monotonic_ns()
            )
            return
        here = frames.ned_to_model_vec(pos.pos_ned_m)
        start_m = here - np.array([0.0, 0.0, cfg.takeoff_alt_m])
        mission = Mission(cfg, start_m)
        t0 = t_state_s - cfg.takeoff_s - max(0.0, cfg.hover_s - 1.0)
        self._mission, self._t0 = mission, t0
        self.progress(f"edge: flying mission {cfg.name!r} from the bus")
        self._record(
            "/edge/mission",
            {
                "event": "switch",
                "mission": to_dict(cfg),
                "t0_vehicle_s": t0,
                "t_switch_vehicle_s": t_state_s,
                "start_m": start_m,
                "cut_s": None,
                "t_traj_start_s": mission.t_traj_start_s,
                "t_traj_end_s": mission.t_traj_end_s,
                "t_land_end_s": mission.t_land_end_s,
            },
            publish_time_ns=time.monotonic_ns(),
        )

    def _control_loop(self) -> bool:
        """Real time: one step per control period on our clock, on the latest state."""
        next_tick = time.monotonic_ns()
        next_sync = next_tick
        while not self._stop.is_set():
            self._pump_until(next_tick)
            now = time.monotonic_ns()
            if now - next_tick > self.period_ns:  # we fell behind: skip, do not burst
                self.result.overruns += 1
                next_tick = now
            next_tick += self.period_ns
            if now >= next_sync:
                self.ep.send(self.sync.request(now))
                next_sync = now + int(1e9 / self.cfg.timesync_rate_hz)
            hb_after_arm = self._armed_ns is not None and self.heartbeat_rx_ns > self._armed_ns
            if hb_after_arm and not self.heartbeat.armed:
                # The vehicle's own failsafe landed and disarmed it (or a GCS did): not ours.
                self.result.reason = "the vehicle disarmed (its failsafe or a ground station)"
                return False
            if hb_after_arm and px4_main_mode(self.heartbeat.custom_mode) != PX4_MAIN_MODE_OFFBOARD:
                self._out_of_offboard_ns = self._out_of_offboard_ns or now
                if now - self._out_of_offboard_ns > self.cfg.offboard_wait_s * 1e9:
                    self.result.reason = (
                        f"the vehicle left OFFBOARD for {self.cfg.offboard_wait_s} s"
                    )
                    return False
            else:
                self._out_of_offboard_ns = 0
            quiet_ns = now - self.pos.t_rx_ns
            self._say_quiet(quiet_ns)
            if quiet_ns > self.cfg.vehicle_lost_s * 1e9:
                self.result.reason = f"no state from the vehicle for {self.cfg.vehicle_lost_s} s"
                return False
            if quiet_ns > self.cfg.state_timeout_s * 1e9:
                # Flying on an old state would be worse than not flying: the vehicle holds.
                self.result.stale_skips += 1
                continue
            d2_s, d_down_s = self._expected_delays_s()
            t_x0 = self.sync.to_vehicle_s(now) + d2_s + d_down_s
            done = self._step(t_x0, d_down_s, lambda t_send: self.sync.to_vehicle_s(t_send))
            if done is not None:
                return done
        return False

    def _say_quiet(self, quiet_ns: int) -> None:
        """Say when the vehicle's telemetry stops (a link outage or the vehicle gone: the same
        silence here) and when it is back, rather than wait vehicle_lost_s without a word."""
        if quiet_ns > _QUIET_NOTICE_NS and not self._quiet_said:
            self._quiet_said = True
            self.progress(
                f"edge: no telemetry from the vehicle for {quiet_ns / 1e9:.1f} s (link down or "
                f"vehicle gone); giving up after {self.cfg.vehicle_lost_s:g} s (vehicle_lost_s)"
            )
        elif quiet_ns < self.period_ns and self._quiet_said:
            self._quiet_said = False
            self.progress("edge: telemetry from the vehicle is back")

    def _lockstep_loop(self) -> bool:
        """Lockstep: one step per state the vehicle sends; the vehicle waits for our answer
        before it advances, and simulates the link's delays in its own time. The delays we
        expect are the link model's (configured), not measured ones."""
        d1_s, d2_s, d_down_s = self.lockstep_delays_s
        last_stamp = prev_stamp = None
        deadline = time.monotonic() + self.cfg.vehicle_lost_s
        while not self._stop.is_set():
            self._pump(0.05, spin_s=LOCKSTEP_SPIN_S)
            pos, att = self.pos, self.att
            stamp = pos.msg.time_boot_ms
            # Stamp 0 is the vehicle's pre-flight telemetry: lockstep states start after it.
            if stamp in (last_stamp, 0) or att.msg.time_boot_ms != stamp:
                if time.monotonic() > deadline:
                    self.result.reason = (
                        f"no state from the vehicle for {self.cfg.vehicle_lost_s} s"
                    )
                    return False
                continue
            last_stamp = stamp
            deadline = time.monotonic() + self.cfg.vehicle_lost_s
            t_state_s = stamp / 1000.0
            t_x0 = t_state_s + d1_s + d2_s + d_down_s
            t_send_v = t_state_s + d1_s + d2_s  # when the vehicle's model says we answered
            done = self._step(t_x0, d_down_s, lambda _t, t=t_send_v: t)
            if done is not None:
                return done
            if prev_stamp is not None:
                # The next state most likely comes one period on (the link model's d1 may
                # jitter: then what is prepared is not used, nothing else changes).
                self._prepare((2 * stamp - prev_stamp) / 1000.0)
            prev_stamp = stamp
        return False

    def _prepare(self, t_state_next_s: float) -> None:
        """Lockstep: the next step's work that needs no state, done while the vehicle runs its
        period: the reference and the MPC's linearisation now, the estimator's prior and gain
        while we wait, if the state is not there first (then fusing computes them). Each is
        used only if the next step asks for exactly what was prepared: results do not change."""
        d1_s, d2_s, d_down_s = self.lockstep_delays_s
        x_ref = self._reference_at(t_state_next_s + d1_s + d2_s + d_down_s - self._t0)
        self.mpc.prepare(x_ref, self._u_prev)
        if self.cfg.estimator.enabled:
            self._idle_tasks = [lambda: self.estimator.prepare(t_state_next_s)]

    def _on_spin(self) -> bool:
        """Work for a spinning wait, a piece at a time: preparation first, then the log."""
        if self._idle_tasks:
            self._idle_tasks.pop(0)()
            return True
        return self.log.write_some()

    def _reference_at(self, t_ref_s: float) -> np.ndarray:
        """The MPC's reference rows from mission time t_ref_s (the last one remembered)."""
        memo = self._ref_memo
        if memo is None or memo[0] is not self._mission or memo[1] != t_ref_s:
            rows = self._mission.state_reference(t_ref_s + self._offsets_s)
            memo = self._ref_memo = (self._mission, t_ref_s, rows)
        return memo[2]

    def _step(self, t_x0: float, d_down_s: float, send_time_vehicle) -> bool | None:
        """One control step on the latest state. `t_x0` is the vehicle time the command is
        expected to take effect; `send_time_vehicle(t_send_ns)` maps our send time onto the
        vehicle clock. Returns True when landed, False to give up, None to go on."""
        t_step_ns = time.monotonic_ns()
        self._idle_tasks.clear()  # preparation for this step that did not get done: not needed
        self._bus_tick()
        mission, t0 = self._mission, self._t0
        pos_in, att_in = self.pos, self.att
        pos, att = pos_in.msg, att_in.msg
        now = time.monotonic_ns()
        t_state_s = pos.time_boot_ms / 1000.0
        t_m = t_state_s - t0
        new_phase = mission.phase_at(t_m)
        if new_phase != self._phase:
            self._phase = new_phase
            self.progress(f"edge: t={t_m:6.1f} s  {new_phase}")
            self.log.log(
                "/edge/mission",
                {
                    "event": "phase",
                    "phase": new_phase,
                    "t_mission_s": t_m,
                    "t_vehicle_s": t_state_s,
                },
                publish_time_ns=now,
            )
        height_m = -pos.pos_ned_m[2] - mission.start_m[2]
        if (
            t_m >= mission.t_land_end_s - 1.0
            and height_m < self.cfg.landed_height_m
            and abs(pos.vel_ned_mps[2]) < 0.15
        ):
            return True
        if t_m > mission.t_land_end_s + 10.0:
            return False
        if self.cfg.estimator.enabled and self.estimator.ready:
            # The state when this command will act, and the reference for that moment.
            x0 = self.estimator.predict(t_x0)
        else:
            t_x0 = t_state_s
            x0 = frames.ned_state_to_model(
                np.asarray(pos.pos_ned_m), np.asarray(pos.vel_ned_mps), att.roll_rad, att.pitch_rad
            )
        t_ref = t_x0 - t0
        x_ref = self._reference_at(t_ref)
        u_prev = self._u_prev
        res = self.mpc.step(x0, x_ref, u_prev)
        q, thrust = frames.model_input_to_attitude_target(
            res.u, self.cfg.hover_thrust, self.cfg.yaw_ned_rad
        )
        # Stamped before the send call: once the datagram is out this thread may wait for
        # the GIL, and the vehicle's kernel stamp would then precede ours.
        t_send = time.monotonic_ns()
        self.ep.send(
            SetAttitudeTarget(
                time_boot_ms=pos.time_boot_ms,
                q_ned=tuple(q),
                thrust_norm=thrust,
                target_system=self.cfg.target_system,
                target_component=self.cfg.target_component,
            )
        )
        self.result.commands_sent += 1
        self._log_states()
        # What the vehicle will really get: thrust clipped to the wire's 0..1.
        self._u_prev = np.array(
            [frames.thrust_norm_to_accel(thrust, self.cfg.hover_thrust), res.u[1], res.u[2]]
        )
        self._recent_solve_s.append(res.solve_time_s)
        self.estimator.add_command(send_time_vehicle(t_send) + d_down_s, self._u_prev)
        self._record(
            "/edge/command",
            {
                "time_boot_ms": pos.time_boot_ms,
                "t_mission_s": t_m,
                "phase": self._phase,
                "u": res.u,
                "thrust_norm": thrust,
                "q_ned": q,
                "x0": x0,
                "t_x0_vehicle_s": t_x0,  # the vehicle time x0 stands for
                "t_ref_s": t_ref,  # mission time of the reference rows' origin
                "u_prev": u_prev,
                "x_ref0": x_ref[0],
                "source": res.source,
                "status": res.status,
                "success": res.success,
                "iterations": res.iterations,
                "solve_ms": res.solve_time_s * 1e3,
                "d2_ms": (t_send - pos_in.t_rx_ns) / 1e6,
                "t_state_rx_ns": pos_in.t_rx_ns,
                "t_send_ns": t_send,
                "seq": self.ep.codec.last_seq,
                # The whole previous control step, logging and bus publishing included.
                "prev_step_ms": self._last_step_ns / 1e6,
            },
            publish_time_ns=t_send,
        )
        self.log.log(
            "/edge/pose",
            pose_in_frame(t_state_s, "model", x0[:3], rotation.euler_to_quat(x0[6], x0[7], 0.0)),
            publish_time_ns=pos_in.t_rx_ns,
            schema=POSE_IN_FRAME,
        )
        self._n_logged += 1
        if self._n_logged % self.prediction_log_every == 0:
            self.log.log(
                "/edge/prediction",
                {
                    "time_boot_ms": pos.time_boot_ms,
                    "dt_pred_s": self.mpc.settings.dt_pred_s,
                    "x_plan": res.x_plan,
                    "u_plan": res.u_plan,
                    "x_ref": x_ref,
                },
                publish_time_ns=t_send,
            )
            if self.bus is not None:
                # On the bus only the planned path: the whole plan is some 15 kB of JSON, and
                # encoding it holds the interpreter long enough to show in the control step.
                self.bus.publish(
                    "prediction",
                    {
                        "time_boot_ms": pos.time_boot_ms,
                        "dt_pred_s": self.mpc.settings.dt_pred_s,
                        "p_plan_m": np.round(res.x_plan[:, :3], 4),
                    },
                    t_send,
                )
        self._last_step_ns = time.monotonic_ns() - t_step_ns
        return None

    def _request_offboard(self) -> None:
        """The PX4 offboard handshake: stream idle setpoints first, then ask for OFFBOARD with
        DO_SET_MODE and wait for its ACK. A vehicle that flies edge commands without it (ours
        does, for the sender it knows) accepts the request all the same."""
        if self.lockstep_delays_s is not None:
            return  # in lockstep nothing streams on the wall clock
        level_q = tuple(rotation.euler_to_quat(0.0, 0.0, self.cfg.yaw_ned_rad))
        end = time.monotonic_ns() + int(self.cfg.offboard_prestream_s * 1e9)
        while time.monotonic_ns() < end and not self._stop.is_set():
            self.ep.send(
                SetAttitudeTarget(
                    self.pos.msg.time_boot_ms,
                    level_q,
                    0.0,
                    target_system=self.cfg.target_system,
                    target_component=self.cfg.target_component,
                )
            )
            self._pump_until(time.monotonic_ns() + self.period_ns)
        params = (
            float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(PX4_MAIN_MODE_OFFBOARD),
            0,
            0,
            0,
            0,
            0,
        )
        self._command(MAV_CMD_DO_SET_MODE, params, "OFFBOARD mode")
        self.progress("edge: vehicle in OFFBOARD")

    def _settle_and_disarm(self) -> None:
        """Motors to idle on the ground for settle_s, then disarm (the vehicle refuses a disarm
        in the air). In lockstep the settling is counted in the vehicle's states, not on our
        clock, so that a run stays repeatable to the end."""
        settle_s = 0.3
        level_q = tuple(rotation.euler_to_quat(0.0, 0.0, self.cfg.yaw_ned_rad))

        def idle(stamp_ms: int) -> None:
            self.ep.send(
                SetAttitudeTarget(
                    stamp_ms,
                    level_q,
                    0.0,
                    target_system=self.cfg.target_system,
                    target_component=self.cfg.target_component,
                )
            )

        if self.lockstep_delays_s is not None:
            first = last = self.pos.msg.time_boot_ms
            idle(last)
            end = time.monotonic() + 10.0
            while (
                last < first + settle_s * 1000
                and time.monotonic() < end
                and not self._stop.is_set()
            ):
                self._pump(0.05)
                stamp = self.pos.msg.time_boot_ms
                if stamp != last and self.att.msg.time_boot_ms == stamp:
                    last = stamp
                    idle(stamp)
        else:
            end = time.monotonic_ns() + int(settle_s * 1e9)
            while time.monotonic_ns() < end and not self._stop.is_set():
                idle(self.pos.msg.time_boot_ms if self.pos else 0)
                self._pump_until(time.monotonic_ns() + self.period_ns)
        self._command(
            MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 0, 0, 0, 0, 0, 0), "disarming", armed_after=False
        )
