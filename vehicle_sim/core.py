"""One simulated vehicle with no clock and no socket: truth physics, the onboard failsafe, PX4
modes, command validation, the parameter protocol and what telemetry is due.

A runner (vehicle_sim/realtime.py on the wall clock, vehicle_sim/lockstep.py in lockstep) owns
time and the link. It hands each decoded message in with its arrival time already on the
vehicle clock (`handle`), advances the physics one step at a time (`step`), and sends what
either returns. Records go to the injected log sink; the runner owns the writer.

Clocks: the vehicle clock is sim time, `t_sim_s = step_index * dt_s` (MAVLink `time_boot_ms`
is sim time). A command handled at t is used from the next physics step on.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from failsafe.hold_controller import HOVER_EST_EVERY, HoldParams, HoverEstimate
from failsafe.light_mpc import LightMpc
from failsafe.monitor import (
    FailsafeConfig,
    FailsafeState,
    Inputs,
    Mode,
    Transition,
    edge_steady,
    evaluate,
)
from failsafe.plan import Plan
from failsafe.senders import SenderPolicy
from geometry import rotation
from mavlink_bridge.messages import (
    MSG_ID_ATTITUDE,
    MSG_ID_LOCAL_POSITION_NED,
    Attitude,
    Inbound,
    LocalPositionNed,
    Message,
    StatusText,
)
from runlog.schemas import FRAME_TRANSFORM, frame_transforms
from vehicle_sim import (
    auto_mission,
    dynamics,
    geodetic,
    mission_protocol,
    modes,
    streams,
    telemetry,
)
from vehicle_sim.core_face import MAV_SEVERITY_INFO, MAV_SEVERITY_WARNING, VehicleFace
from vehicle_sim.disturbances import SensorNoise, WindModel
from vehicle_sim.inbound import InboundHandlers
from vehicle_sim.modes import Cmd, OnboardModes
from vehicle_sim.px4 import Requested
from vehicle_sim.settings import VehicleConfig

log = logging.getLogger("edgempc.vehicle")


class LogSink(Protocol):
    def log(
        self, topic: str, payload: dict[str, Any], publish_time_ns: int, schema: Any = None
    ) -> None: ...


class _NoLog:
    def log(self, topic: str, payload: dict, publish_time_ns: int, schema: Any = None) -> None:
        pass


@dataclass(frozen=True)
class Emission:
    """What goes out on the physics ticks it falls due on, besides the truth log."""

    streams: bool = True  # telemetry streams (real time; lockstep sends one state per period)
    heartbeat: bool = False  # HEARTBEAT on sim time (lockstep; real time beats on the wall)


@dataclass
class StepOutput:
    """What one step (or one handled message) produced, for the runner to send or log."""

    messages: list[Message]  # to send, in order: replies, STATUSTEXT, HEARTBEAT, telemetry
    transitions: list[Transition]  # failsafe transitions taken
    applied: Cmd | None = None  # the command flown on the step (None: no physics step)
    state_stamp_ms: int | None = None  # a LOCAL_POSITION_NED of this stamp is in `messages`
    counters_due: bool = False  # the runner logs /vehicle/counters (it has the link's numbers)


class VehicleCore(InboundHandlers, VehicleFace):
    """The vehicle's truth state, failsafe state and onboard modes, stepped by a runner."""

    def __init__(
        self,
        cfg: VehicleConfig,
        fs_cfg: FailsafeConfig,
        *,
        signing: bool = False,
        log_sink: LogSink | None = None,
        emission: Emission = Emission(),
    ) -> None:
        self.cfg = cfg
        self.fs_cfg = fs_cfg
        self.log = log_sink or _NoLog()
        self.emission = emission
        self.p = cfg.params
        self.dt_s = 1.0 / self.p.physics_rate_hz
        # One generator per random source, so switching one off cannot shift another's stream.
        wind_rng, noise_rng = np.random.default_rng(cfg.seed).spawn(2)
        self.wind = WindModel(cfg.wind, wind_rng)
        self.noise = SensorNoise(cfg.noise, noise_rng)
        self.state = dynamics.make_state()
        self.landed = True
        # The vehicle's belief of its hover thrust (what its hold flies with), learnt in flight.
        self.hover = HoverEstimate(cfg.hold.hover_thrust)
        self._hold = cfg.hold
        self.armed = False
        self.fs = FailsafeState()
        self.counters = telemetry.VehicleCounters()
        self.cmd_q: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)  # last valid edge command
        self.cmd_thrust = 0.0
        self.cmd_state_stamp_ms = 0
        self.cmd_arrived = False  # a command was taken since the last failsafe decision
        self.applied_q: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)
        self.applied_thrust = 0.0
        self.home_ned = np.zeros(3)  # where the vehicle was armed: the geofence's centre
        # The local NED origin on the globe (GLOBAL_POSITION_INT, GPS_RAW_INT, HOME_POSITION).
        self.origin: geodetic.Origin = (cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m)
        self.failed_sensors: set[str] = set(cfg.failed_sensors)  # vehicle_sim/health.py
        # The last estimate sent (noisy p, v, q): the global streams report the same estimate
        # (and draw no noise of their own, so they shift no other stream's draws).
        self.last_estimate: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.missions = mission_protocol.MissionStore()  # mission, fence and rally plans
        self.auto: auto_mission.AutoMission | None = None  # AUTO.MISSION under way
        self.senders = SenderPolicy(
            cfg.command_senders, signing, cfg.vehicle_clock_senders, cfg.command_access
        )
        self.invalid_streak = 0  # commands from the edge refused in a row
        self.modes = OnboardModes()
        # The edge's latest valid plan (failsafe/plan.py): what RIDE_THROUGH flies.
        self.plan: Plan | None = None
        self.onboard_mpc = (
            LightMpc(cfg.light_mpc) if cfg.onboard_controller == "light_mpc" else None
        )
        # The last valid setpoint from any command sender, flown or not: (q, thrust, t_rx_s).
        # DO_SET_MODE OFFBOARD needs a fresh one (PX4: setpoints must stream before offboard).
        self.pending_cmd: tuple[tuple[float, ...], float, float] | None = None
        self.stream_rate_override: dict[int, float] = {}  # SET_MESSAGE_INTERVAL, Hz (0 = off)
        self.rates = streams.StreamRates(self.p.physics_rate_hz)  # asked for every tick
        self.hb_key: tuple[int, int, int] | None = None  # what the last HEARTBEAT said
        self.step_index = 0
        # Telemetry streams fall due this many ticks later than on tick 0's grid: vehicles
        # flown by one process send on different ticks, not all at once (a real fleet's
        # clocks are not aligned either).
        self.stream_phase = 0
        # Wall time the runner spent stepping (SYS_STATUS load): the runner's measurement.
        self.busy_ns = 0
        self._out: list[Message] = []
        self._transitions: list[Transition] = []

    # ---- the runner's interface ------------------------------------------------------------
    @property
    def t_sim_s(self) -> float:
        return self.step_index * self.dt_s

    @property
    def requested(self) -> Requested:
        return self.modes.requested

    def handle(self, t_rx_s: float, inbound: Inbound) -> StepOutput:
        """One decoded message that arrived at `t_rx_s` (vehicle clock); never raises on
        what a sender can put in a valid frame."""
        self.handle_inbound(t_rx_s, inbound)
        return self.take_output()

    def step(
        self, inbound: Iterable[tuple[float, Inbound]] = (), wind: np.ndarray | None = None
    ) -> StepOutput:
        """Handle `inbound` ((t_rx_s, message) pairs, vehicle clock), then one physics step
        from t_sim_s with `wind` (NED m/s; None: the wind model's next draw), then what is
        due on the new tick."""
        for t_rx_s, msg in inbound:
            self.handle_inbound(t_rx_s, msg)
        applied, wind = self.begin_step(wind)
        return self.finish_step(applied, wind)

    def begin_step(self, wind: np.ndarray | None = None) -> tuple[Cmd, np.ndarray]:
        """The first half of `step`: the onboard decisions and the step's wind (drawn now if
        not given). A runner stepping several vehicles at once integrates in between."""
        applied = (self.applied_q, self.applied_thrust) if self.steady() else self.decide()
        return applied, self.wind.step(self.dt_s) if wind is None else wind

    def quiet(self) -> bool:
        """No command just arrived, no hand-back blend and no onboard mode asked for: the
        step-independent part of "nothing can change the vehicle's mind"."""
        return (
            not self.cmd_arrived
            and self.modes.handback_start_s is None
            and self.modes.requested in (Requested.NONE, Requested.OFFBOARD)
        )

    def steady(self) -> bool:
        """`decide` now would change nothing and fly what it flew last: quiet, flying the
        edge's commands in the air, inside the fence, and the failsafe would keep its state
        (`failsafe.monitor.edge_steady`). Such a step is not decided (lockstep's compiled
        period skips its steps by the same rule)."""
        if self.landed or not self.armed or not self.quiet():
            return False
        if not edge_steady(self.fs, self.t_sim_s, self.invalid_streak, self.fs_cfg):
            return False
        pos = self.state[dynamics.POS]
        rel = (pos[0] - self.home_ned[0], pos[1] - self.home_ned[1], pos[2] - self.home_ned[2])
        return self.fs_cfg.geofence.point_well_inside(rel)

    def finish_step(
        self, applied: Cmd, wind: np.ndarray, flown: np.ndarray | None = None
    ) -> StepOutput:
        """The second half of `step`: the physics step (see `integrate` for `flown`), the
        tick, and what is due on it."""
        self.finish_physics(wind, flown)
        out = self.emit(self.step_index)
        out.applied = applied
        return out

    def finish_physics(self, wind: np.ndarray, flown: np.ndarray | None = None) -> None:
        """The physics step and the tick, without what is due on it (`emit`, or in real time
        `state_messages` then `emit_after_state`)."""
        self.integrate(wind, flown)
        self.end_step()

    def take_output(self) -> StepOutput:
        out = StepOutput(self._out, self._transitions)
        self._out, self._transitions = [], []
        return out

    # ---- the phases of a step (lockstep takes them one by one) ------------------------------
    def decide(self) -> Cmd:
        """The onboard decisions of one physics step at t_sim_s: failsafe, onboard modes, the
        command to fly (also kept as applied_q / applied_thrust)."""
        self._update_failsafe(self.t_sim_s)
        modes.update_requested(self)
        if self.modes.requested is Requested.MISSION:
            self._out.extend(auto_mission.advance(self))
        elif self.auto is not None:  # another mode took over: the mission stops where it is
            self.auto = None
        if self._heartbeat_key() != self.hb_key:
            self._out.append(self.beat())  # a mode change shows at once, not up to 1 s later
        q_cmd, thrust = modes.command_for_mode(self)
        self.applied_q, self.applied_thrust = tuple(q_cmd), float(thrust)
        return self.applied_q, self.applied_thrust

    def integrate(self, wind: np.ndarray | None = None, flown: np.ndarray | None = None) -> None:
        """One physics step of the applied command, with the ground contact rules. `flown`:
        this step as a batched flight step computed it (vehicle_sim/batch_step.py), taken
        when the step starts and ends in the air, where the contact rules do not apply."""
        if wind is None:
            wind = self.wind.step(self.dt_s)
        if (
            flown is not None
            and self.state[dynamics.PZ] < 0.0
            and flown[dynamics.PZ] <= 0.0
            and np.isfinite(flown).all()
        ):
            self.state, self.landed = flown.copy(), False
            return
        cmd = dynamics.AttitudeCmd(self.applied_q, self.applied_thrust)
        new_state, landed = dynamics.step(self.state, cmd, self.p, self.dt_s, wind, self.t_sim_s)
        if np.all(np.isfinite(new_state)):
            self.state, self.landed = new_state, landed
        else:  # never expected (inputs are validated); a NaN must not enter the truth state
            log.error("non-finite truth state at t=%.3f s; step discarded", self.t_sim_s)

    def end_step(self) -> None:
        self.step_index += 1
        self.counters.steps += 1
        if self.step_index % HOVER_EST_EVERY == 0:
            self.sample_hover(self.step_index, self.state, self.landed)

    @property
    def hold_params(self) -> HoldParams:
        """The hold controller's parameters with the vehicle's own hover-thrust estimate."""
        if self._hold.hover_thrust != self.hover.belief:
            self._hold = dataclasses.replace(self.cfg.hold, hover_thrust=self.hover.belief)
        return self._hold

    def sample_hover(self, k: int, s: np.ndarray, landed: bool) -> None:
        """The hover-thrust estimate's sample after tick k (state s)."""
        w, x, y, z = (float(v) for v in s[dynamics.QUAT])
        tilt_cos = w * w - x * x - y * y + z * z
        thrust = float(s[dynamics.THRUST])
        self.hover.sample(
            k, float(s[dynamics.VZ]), thrust, tilt_cos, landed, self.dt_s, self.cfg.hold
        )

    def stand(self, state: np.ndarray, k: int) -> None:
        """The state after tick k as integrated elsewhere (lockstep's compiled period, which
        decided nothing on those steps): the clock and the step counters move on to it."""
        n = k - self.step_index
        self.state, self.step_index = state, k
        self.counters.steps += n
        self.counters.compiled_steps += n

    def emission_rates_hz(self) -> list[float]:
        """The rates of what `emit` sends or logs on ticks (streams, heartbeat, truth, counters)."""
        rates = [self.cfg.truth_log_rate_hz, 1.0]
        if self.emission.heartbeat:
            rates.insert(1, self.cfg.heartbeat_rate_hz)
        if self.emission.streams:
            rates += [self.stream_rate_hz(m) for m in streams.STREAMS]
        return rates

    def emits_due(self, k_first: int, n: int) -> list[bool]:
        """For ticks k_first .. k_first + n - 1: whether `emit` has anything due on it."""
        ks = np.arange(k_first, k_first + n, dtype=float)
        due = np.zeros(n, dtype=bool)
        for rate_hz in self.emission_rates_hz():
            due |= telemetry.rates_due(ks, rate_hz, self.p.physics_rate_hz)
        return due.tolist()

    def emit(self, k: int) -> StepOutput:
        """What falls due on tick k (the state is the one after step k): telemetry, truth."""
        state = self.state_messages(k)
        self._out.extend(state)
        out = self.emit_after_state(k)
        out.state_stamp_ms = state[0].time_boot_ms if state else None
        return out

    def state_due(self, k: int) -> bool:
        """Whether tick k sends the state (LOCAL_POSITION_NED): a runner wakes on time for it."""
        due = self.emission.streams and self.rate_due(
            k + self.stream_phase, self.stream_rate_hz(MSG_ID_LOCAL_POSITION_NED)
        )
        return bool(due)

    def state_messages(self, k: int) -> list[Message]:
        """The state of tick k if it is due: LOCAL_POSITION_NED, and ATTITUDE when due with it
        (one noise draw). What the edge flies on: a real-time runner sends it first, before
        the tick's other work (`emit_after_state`)."""
        if not self.state_due(k):
            return []
        s = self.state
        p, v, q = self.noise.apply(s[dynamics.POS], s[dynamics.VEL], s[dynamics.QUAT])
        self.last_estimate = (p, v, q)
        stamp = int(round(self.t_sim_s * 1000))
        out: list[Message] = [LocalPositionNed(stamp, tuple(p), tuple(v))]
        if self.rate_due(k + self.stream_phase, self.stream_rate_hz(MSG_ID_ATTITUDE)):
            roll, pitch, yaw = rotation.quat_to_euler(q)
            out.append(Attitude(stamp, roll, pitch, yaw, tuple(s[dynamics.OMEGA])))
        self.counters.telemetry_sent += 1
        return out

    def emit_after_state(self, k: int) -> StepOutput:
        """What else falls due on tick k (after `state_messages(k)`): the other streams, the
        truth record, HEARTBEAT (lockstep), with what the step's decisions had to say."""
        due = self.rate_due
        if self.emission.streams:
            self._other_streams_due(k)
        if due(k, self.cfg.truth_log_rate_hz):
            self.log_truth(self.truth_snapshot())
        if self.emission.heartbeat and due(k, self.cfg.heartbeat_rate_hz):
            self._out.append(self.beat())
        out = self.take_output()
        out.counters_due = due(k, 1.0)
        return out

    def rate_due(self, k: int, rate_hz: float) -> bool:
        return telemetry.rate_due(k, rate_hz, self.p.physics_rate_hz)

    def _other_streams_due(self, k: int) -> None:
        """The streams of tick k besides the state (`state_messages`)."""
        # ATTITUDE due with the position went with it (one noise draw); alone, it draws its own.
        attitude_due = self.rate_due(k + self.stream_phase, self.stream_rate_hz(MSG_ID_ATTITUDE))
        if attitude_due and not self.state_due(k):
            self._out.append(self.stream_message(MSG_ID_ATTITUDE))
        for msg_id in self.rates.due(k + self.stream_phase, self.cfg, self.stream_rate_override):
            if (msg := self.stream_message(msg_id)) is not None:
                self._out.append(msg)

    # ---- records ---------------------------------------------------------------------------
    def truth_snapshot(self) -> telemetry.TruthSnapshot:
        """What a truth record holds, taken now (it may be logged later)."""
        t_s = self.t_sim_s
        return (
            t_s, self.state, self.applied_thrust, self.landed, self.fs.mode.value,
            self.p.hover_thrust_at(t_s), self.hover.belief,
        )  # fmt: skip

    def log_truth(self, snapshot: telemetry.TruthSnapshot) -> None:
        for topic, payload, t_ns, schema in telemetry.truth_records(snapshot):
            self.log.log(topic, payload, publish_time_ns=t_ns, schema=schema)

    def log_counters(self, link: dict[str, Any]) -> None:
        t_ns = int(self.t_sim_s * 1e9)
        for tf in frame_transforms(self.t_sim_s):  # 1 Hz: a reader that seeks finds one
            self.log.log("/tf", tf, publish_time_ns=t_ns, schema=FRAME_TRANSFORM)
        self.log.log(
            "/vehicle/counters",
            telemetry.counters_record(self.t_sim_s, self.counters, link),
            publish_time_ns=int(self.t_sim_s * 1e9),
        )

    # ---- the failsafe ----------------------------------------------------------------------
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
            self.hover.belief,
            self.fs_cfg.fence_lookahead_s,
        )

    def _update_failsafe(self, t: float) -> None:
        holding = self.armed and self.fs.mode in (Mode.HOLD, Mode.RIDE_THROUGH)
        inputs = Inputs(
            t_s=t,
            armed=self.armed,
            landed=self.landed,
            cmd_arrived=self.cmd_arrived,
            invalid_streak=self.invalid_streak,
            outside_geofence=self.armed and self._outside_geofence(),
            cmd_leaves_fence=holding and self._cmd_leaves_fence(),
            plan_end_s=None if self.plan is None else self.plan.end_s,
        )
        self.cmd_arrived = False
        self.fs, transition = evaluate(self.fs, inputs, self.fs_cfg)
        if transition is not None:
            self._on_transition(transition)

    def update_failsafe(self) -> StepOutput:
        """A failsafe decision without a physics step (lockstep, while time stands still)."""
        self._update_failsafe(self.t_sim_s)
        return self.take_output()

    def park_failsafe(self, mode: Mode, cause: str) -> None:
        """Put the failsafe in `mode` by command (a ground station's), with a transition."""
        old, t = self.fs.mode, self.t_sim_s
        self.fs = dataclasses.replace(self.fs, mode=mode, since_s=t)
        self._on_transition(Transition(old, mode, t, cause))

    def _on_transition(self, tr: Transition) -> None:
        m = self.modes
        if tr.new is Mode.HOLD:
            m.hold_pos_ned = modes.inside_fence(self, self.state[dynamics.POS].copy())
        if tr.new in (Mode.HOLD, Mode.RIDE_THROUGH) and self.onboard_mpc is not None:
            self.onboard_mpc.reset(modes.accel_now_ned(self))
        if tr.old in (Mode.HOLD, Mode.RIDE_THROUGH) and tr.new is Mode.EDGE:
            m.handback_start_s = tr.t_s
        if tr.new is Mode.LANDED:
            self.armed = False
        if tr.old is Mode.EDGE and m.requested is Requested.OFFBOARD:
            m.requested = Requested.NONE  # like PX4: after an offboard loss, re-select it
        text = f"{tr.old.value}->{tr.new.value}: {tr.cause}"
        log.warning("t=%.3f s failsafe %s", tr.t_s, text)
        self.log.log(
            "/vehicle/failsafe",
            {"t_vehicle_s": tr.t_s, "from": tr.old.value, "to": tr.new.value, "cause": tr.cause},
            publish_time_ns=int(tr.t_s * 1e9),
        )
        warn = tr.new in (Mode.RIDE_THROUGH, Mode.HOLD, Mode.LAND)
        severity = MAV_SEVERITY_WARNING if warn else MAV_SEVERITY_INFO
        self._out.append(StatusText(severity, text[:50]))
        self._transitions.append(tr)
