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
    edge_steady_until,
    evaluate,
)
from failsafe.plan import Plan
from failsafe.senders import SenderPolicy
from mavlink_bridge.messages import (
    Inbound,
    Message,
    StatusText,
)
from vehicle_sim import (
    auto_mission,
    dynamics,
    geodetic,
    mission_protocol,
    modes,
    streams,
    telemetry,
)
from vehicle_sim.core_emit import Emitter, StepOutput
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


class VehicleCore(InboundHandlers, VehicleFace, Emitter):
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
        self._due_at: dict[str, tuple] = {}  # core_emit's next due ticks, remembered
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

    def steady_until(self) -> int:
        """The first tick from step_index on whose step is not `steady` by the clock (the
        failsafe's link timeout), if nothing arrives and the fence and the air allow (those
        move with the state); step_index: not steady now."""
        k = self.step_index
        if self.landed or not self.armed or not self.quiet():
            return k
        return edge_steady_until(self.fs, k, self.dt_s, self.invalid_streak, self.fs_cfg)

    def resting(self) -> bool:
        """On the ground, disarmed or armed and waiting (IDLE), nothing asked, calm air, no
        battery sag: nothing `decide` reads then moves on its own (not even the clock), so a
        step that left the vehicle as it was leaves it so until something arrives."""
        fs_ok = self.fs.mode is (Mode.IDLE if self.armed else Mode.DISARMED)
        return (
            self.landed
            and fs_ok
            and self.quiet()
            and self.modes.requested is Requested.NONE
            and self.auto is None
            and self.wind.calm
            and self.p.hover_thrust_drift_per_s == 0.0
        )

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
