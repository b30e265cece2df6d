"""When the edge steps: thin loops around `ControlStep` on an injected clock.

`StepRunner.run_step` is one step's whole round (the bus's mission, the command and its send,
then what the command does not wait for: its records, its plan, the bus status, the commit), the
same for every scheduler; a scheduler only decides when to call it and with which times:
- `RealtimeScheduler`: one step per control period on our clock, on the latest measurement;
- `LockstepScheduler`: one step per state the vehicle sends, the vehicle waiting for our answer,
  and the next step's work that needs no state prepared while the vehicle computes;
- `StateScheduler` (edge_controller/state_scheduler.py): the realtime one's checks with the
  lockstep one's trigger and preparation, and a fallback tick when a state does not come.
Clocks: `clock()` and `*_ns` are CLOCK_MONOTONIC ns; `t_*_vehicle_s` the vehicle's clock.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from edge_controller.clock_sync import ClockSync
from edge_controller.handshake import Handshake
from edge_controller.live_line import LiveLine, px4_mode_name
from edge_controller.measurement import Measurement, VehicleInbox
from edge_controller.missions import Mission, MissionConfig
from edge_controller.settings import ControllerConfig
from edge_controller.step import ControlStep, plan_switch
from edge_controller.telemetry import Telemetry
from mavlink_bridge.endpoint import LOCKSTEP_SPIN_S, MavEndpoint
from mavlink_bridge.messages import (
    PX4_MAIN_MODE_OFFBOARD,
    SetAttitudeTarget,
    TrajectoryWaypoints,
    px4_main_mode,
)

# Telemetry silent this long (CLOCK_MONOTONIC, ns) is said on stderr: far beyond a lossy link's
# gaps at 50 Hz, short of any vehicle_lost_s.
QUIET_NOTICE_NS = 1_000_000_000


@dataclass
class Flight:
    """The mission being flown and its origin on the vehicle clock (a bus switch moves both)."""

    mission: Mission
    t0_vehicle_s: float


def plan_message(
    plan: tuple[float, np.ndarray, np.ndarray, np.ndarray], yaw_ned_rad: float
) -> TrajectoryWaypoints:
    """A step's plan (StepOutcome.plan) as the message that carries it."""
    t0_vehicle_s, pos, vel, acc = plan

    def rows(a: np.ndarray) -> tuple[tuple[float, float, float], ...]:
        return tuple(map(tuple, a.tolist()))

    return TrajectoryWaypoints(
        time_usec=max(0, int(round(t0_vehicle_s * 1e6))),
        pos_ned_m=rows(pos),
        vel_ned_mps=rows(vel),
        acc_ned_mps2=rows(acc),
        yaw_rad=(float(yaw_ned_rad),) * len(pos),
    )


class StepRunner:
    """One control step's round trip, shared by the schedulers."""

    def __init__(
        self,
        cfg: ControllerConfig,
        ep: MavEndpoint,
        inbox: VehicleInbox,
        control: ControlStep,
        telemetry: Telemetry,
        result,
        progress: Callable[[str], None],
        clock: Callable[[], int],
        live: LiveLine | None = None,
    ) -> None:
        self.cfg, self.ep, self.inbox, self.control = cfg, ep, inbox, control
        self.telemetry, self.result, self.progress, self.clock = telemetry, result, progress, clock
        self.flight: Flight | None = None  # set at take-off
        self.idle_tasks: list[Callable[[], object]] = []  # done by the endpoint while it spins
        self._last_step_ns = 0  # how long the previous control step took, all of it
        # The plan in its command's datagram (lockstep: the vehicle takes it with its answer),
        # else in its own right after it, made once the command is out.
        self.plan_with_command = False
        # The progress line while the trajectory is flown (on a terminal only).
        self.live = live if live is not None else LiveLine()

    def run_step(
        self,
        m: Measurement,
        t_x0_vehicle_s: float,
        d_down_s: float,
        send_time_vehicle: Callable[[int], float],
        on_state: bool = True,
    ) -> bool | None:
        """Step on `m` for a command acting at `t_x0_vehicle_s`; `send_time_vehicle(t_send_ns)`
        maps our send time onto the vehicle clock. `on_state` False: a fallback step, standing
        in for a state that did not come (`m` is the latest one), and so recorded. True when
        landed, False to give up."""
        t_step_ns = self.clock()
        self.idle_tasks.clear()  # preparation for this step that did not get done: not needed
        self._bus_mission(m)  # a mission from the bus is flown from this step on
        flight, control = self.flight, self.control
        now = self.clock()
        out = control.command(m, t_x0_vehicle_s, flight.mission, flight.t0_vehicle_s)
        seq = t_send = None
        if out.decision == "fly":
            t_send, seq = self._send_command(out)
        # The rest of the step after the command: nothing here is what it waits for.
        if out.phase_event is not None:
            ev = out.phase_event
            self.progress(f"edge: t={ev['t_mission_s']:6.1f} s  {ev['phase']}")
            self.telemetry.log("/edge/mission", ev, now)
        if out.command is not None and out.command["phase"] == "trajectory":
            self._live_update(now, out, flight)
        self._bus_status()
        if out.decision == "landed":
            return True
        if out.decision == "give_up":
            return False
        self.telemetry.flush_states()
        t_apply = send_time_vehicle(t_send) + d_down_s
        control.committed(out, t_send, t_apply, seq, self._last_step_ns / 1e6)
        if not on_state:
            out.command["fallback"] = True  # (absent otherwise: the records of a state's step)
        self.telemetry.step_records(out.command, out.pose, out.prediction, t_send, m.t_rx_ns)
        self._last_step_ns = self.clock() - t_step_ns
        return None

    def _send_command(self, out) -> tuple[int, int]:
        """Send the command of `out`, completed (`ControlStep.details`) after it unless its plan
        must share its datagram (`plan_with_command`); (its send stamp, its sequence number)."""
        cfg, control = self.cfg, self.control
        msg = SetAttitudeTarget(
            time_boot_ms=out.time_boot_ms,
            q_ned=tuple(out.q_ned),
            thrust_norm=out.thrust_norm,
            target_system=cfg.target_system,
            target_component=cfg.target_component,
        )
        if not self.plan_with_command:
            # Stamped before the send call: once the datagram is out this thread may wait for
            # the GIL, and the vehicle's kernel stamp would then precede ours.
            t_send = self.clock()
            self.ep.send(msg)
            seq = self.ep.codec.last_seq
            control.details(out)
            if out.plan is not None:  # its own datagram, right after the command's
                self.ep.send(plan_message(out.plan, cfg.yaw_ned_rad))
        else:
            control.details(out)
            t_send = self.clock()
            if out.plan is None:
                self.ep.send(msg)
                seq = self.ep.codec.last_seq
            else:  # one datagram: the plan is lost or arrives with its command
                self.ep.send_many((msg, plan_message(out.plan, cfg.yaw_ned_rad)))
                seq = (self.ep.codec.last_seq - 1) % 256  # the command's: it went first
        self.result.commands_sent += 1
        return t_send, seq

    def _live_update(self, now_ns: int, out, flight: Flight) -> None:
        c, hb = out.command, self.inbox.heartbeat
        err = float(np.linalg.norm(np.asarray(c["x0"][:3]) - np.asarray(c["x_ref0"][:3])))
        mode = px4_mode_name(hb.custom_mode if hb else None)
        total = flight.mission.t_traj_end_s
        self.live.update(now_ns, c["t_mission_s"], total, c["phase"], err, c["solve_ms"], mode)

    def _bus_mission(self, m: Measurement) -> None:
        """A mission sent over the bus, if any, switched to from state `m`."""
        if self.telemetry.bus is None:
            return
        new = self.telemetry.poll_mission()
        if new is not None:
            self._switch_mission(new, m)

    def _bus_status(self) -> None:
        """Our status and the vehicle's mode onto the bus, when due (after the command)."""
        telemetry = self.telemetry
        if telemetry.bus is None:
            return
        hb = self.inbox.heartbeat

        def status() -> dict:  # built only when it is due (every 200 ms), not every step
            return {
                "phase": self.control.phase,
                "mission": self.flight.mission.config.name,
                "commands_sent": self.result.commands_sent,
                "armed": bool(hb and hb.armed),
                "custom_mode": hb.custom_mode if hb else None,
                "mpc_misses": self.control.mpc.misses,
                "hover_thrust_est": self.control.hover_thrust_est(),
            }

        telemetry.bus_tick(self.clock(), status, hb)

    def _switch_mission(self, cfg: MissionConfig, m: Measurement) -> None:
        flight = self.flight
        switch = plan_switch(cfg, m, flight.mission, flight.t0_vehicle_s)
        if switch.mission is None:
            self.progress(f"edge: bus mission {cfg.name!r} ignored during take-off or landing")
            self.telemetry.log("/edge/mission", switch.event, self.clock())
            return
        flight.mission, flight.t0_vehicle_s = switch.mission, switch.t0_vehicle_s
        self.progress(f"edge: flying mission {cfg.name!r} from the bus")
        self.telemetry.record("/edge/mission", switch.event, self.clock())


class RealtimeScheduler:
    """Real time: one step per control period on our clock, on the latest measurement."""

    def __init__(
        self,
        runner: StepRunner,
        handshake: Handshake,
        sync: ClockSync,
        stop: threading.Event,
    ) -> None:
        self.runner, self.handshake, self.sync, self.stop = runner, handshake, sync, stop
        self.cfg, self.clock = runner.cfg, runner.clock
        self.period_ns = int(round(1e9 / self.cfg.rate_hz))
        self._out_of_offboard_ns = 0  # since when the vehicle's heartbeat shows another mode
        self._quiet_said = False  # "no telemetry" said, and not yet "back"
        # The last step was on a state, not a fallback standing in for one (a tick steps on
        # the latest state; the state schedule sets it per step).
        self.stepped_on_state = True

    def expected_delays_s(self) -> tuple[float, float]:
        """(d2, d_down) the next command should expect: recent solve times, half the round trip."""
        min_rtt_ns = self.sync.min_rtt_ns()
        d_down = min_rtt_ns / 2e9 if min_rtt_ns is not None else 0.0
        return self.runner.control.expected_d2_s(), d_down

    # A real-time scheduler is its decisions (`start`, `wake_ns`, `due`, `handle`) and a wait:
    # `run` waits on its one vehicle's socket; edge_controller/fleet.py waits on K at once and
    # hands each vehicle's scheduler the same calls.
    def start(self) -> None:
        self.next_tick = self.next_sync = self.clock()

    @property
    def wake_ns(self) -> int:
        """When `handle` is due without a new state (the next tick)."""
        return self.next_tick

    def due(self, now: int) -> bool:
        return now >= self.next_tick

    def run(self) -> bool:
        self.start()
        while not self.stop.is_set():
            self.runner.inbox.pump_until(self.next_tick, self.stop.is_set)
            done = self.handle(self.clock())
            if done is not None:
                return done
        return False

    def handle(self, now: int) -> bool | None:
        """The tick at `now`: step on the latest measurement unless the gate says otherwise.
        True when landed, False to give up, None to go on."""
        runner, inbox, result = self.runner, self.runner.inbox, self.runner.result
        if now - self.next_tick > self.period_ns:  # we fell behind: skip, do not burst
            result.overruns += 1
            self.next_tick = now
        self.next_tick += self.period_ns
        self.next_sync = self._sync_if_due(now, self.next_sync)
        gate = self.gate(now)
        if gate is not None:
            return False if gate == "stop" else None
        d2_s, d_down_s = self.expected_delays_s()
        t_x0 = self.sync.to_vehicle_s(now) + d2_s + d_down_s
        return runner.run_step(inbox.measurement, t_x0, d_down_s, self.sync.to_vehicle_s)

    def preparation(self):
        """Work for the next step that can wait until no vehicle waits for its step (the tick
        schedule prepares nothing)."""
        return None

    def _sync_if_due(self, now: int, next_sync: int) -> int:
        """A TIMESYNC request when one is due; when the next one is."""
        if now < next_sync:
            return next_sync
        self.runner.ep.send(self.sync.request(now))
        return now + int(1e9 / self.cfg.timesync_rate_hz)

    def gate(self, now: int) -> str | None:
        """Whether to step now: None (step), "skip" (not this time: no fresh state, or no
        attitude of its stamp yet) or "stop" (give the flight up; the result says why)."""
        cfg, inbox, result = self.cfg, self.runner.inbox, self.runner.result
        armed_ns, hb = self.handshake.armed_ns, inbox.heartbeat
        hb_after_arm = armed_ns is not None and inbox.heartbeat_rx_ns > armed_ns
        if hb_after_arm and not hb.armed:
            # The vehicle's own failsafe landed and disarmed it (or a GCS did): not ours.
            result.reason = "the vehicle disarmed (its failsafe or a ground station)"
            return "stop"
        if hb_after_arm and px4_main_mode(hb.custom_mode) != PX4_MAIN_MODE_OFFBOARD:
            self._out_of_offboard_ns = self._out_of_offboard_ns or now
            if now - self._out_of_offboard_ns > cfg.offboard_wait_s * 1e9:
                result.reason = f"the vehicle left OFFBOARD for {cfg.offboard_wait_s} s"
                return "stop"
        else:
            self._out_of_offboard_ns = 0
        quiet_ns = now - inbox.pos.t_rx_ns
        self._say_quiet(quiet_ns)
        if quiet_ns > cfg.vehicle_lost_s * 1e9:
            result.reason = f"no state from the vehicle for {cfg.vehicle_lost_s} s"
            return "stop"
        if quiet_ns > cfg.state_timeout_s * 1e9:
            # Flying on an old state would be worse than not flying: the vehicle holds.
            result.stale_skips += 1
            return "skip"
        if inbox.measurement is None:  # positions, but no attitude of the same stamp yet
            return "skip"
        return None

    def _say_quiet(self, quiet_ns: int) -> None:
        """Say when the vehicle's telemetry stops (a link outage or the vehicle gone: the same
        silence here) and when it is back, rather than wait vehicle_lost_s without a word."""
        if quiet_ns > QUIET_NOTICE_NS and not self._quiet_said:
            self._quiet_said = True
            self.runner.progress(
                f"edge: no telemetry from the vehicle for {quiet_ns / 1e9:.1f} s (link down or "
                f"vehicle gone); giving up after {self.cfg.vehicle_lost_s:g} s (vehicle_lost_s)"
            )
        elif quiet_ns < self.period_ns and self._quiet_said:
            self._quiet_said = False
            self.runner.progress("edge: telemetry from the vehicle is back")


class LockstepScheduler:
    """Lockstep: one step per state the vehicle sends; the vehicle waits for our answer before
    it advances, and simulates the link's delays in its own time. The delays we expect are the
    link model's (configured), not measured ones."""

    def __init__(
        self, runner: StepRunner, delays_s: tuple[float, float, float], stop: threading.Event
    ) -> None:
        self.runner, self.delays_s, self.stop = runner, delays_s, stop
        # The vehicle takes a plan with the answer it waits for, only in the same datagram
        # (vehicle_sim/lockstep.py): another datagram may not have arrived yet.
        runner.plan_with_command = True

    def run(self) -> bool:
        runner, inbox, cfg = self.runner, self.runner.inbox, self.runner.cfg
        d1_s, d2_s, d_down_s = self.delays_s
        last_stamp = prev_stamp = None
        lost_ns = int(cfg.vehicle_lost_s * 1e9)
        deadline = runner.clock() + lost_ns
        while not self.stop.is_set():
            inbox.pump(0.05, spin_s=LOCKSTEP_SPIN_S)
            m = inbox.current()
            # Stamp 0 is the vehicle's pre-flight telemetry: lockstep states start after it.
            if m is None or m.time_boot_ms in (last_stamp, 0):
                if runner.clock() > deadline:
                    runner.result.reason = f"no state from the vehicle for {cfg.vehicle_lost_s} s"
                    return False
                continue
            stamp = last_stamp = m.time_boot_ms
            deadline = runner.clock() + lost_ns
            t_state_s = m.t_vehicle_s
            t_x0 = t_state_s + d1_s + d2_s + d_down_s
            t_send_v = t_state_s + d1_s + d2_s  # when the vehicle's model says we answered
            done = runner.run_step(m, t_x0, d_down_s, lambda _t, t=t_send_v: t)
            if done is not None:
                return done
            if prev_stamp is not None:
                # The next state most likely comes one period on (the link model's d1 may
                # jitter: then what is prepared is not used, nothing else changes).
                self.prepare((2 * stamp - prev_stamp) / 1000.0)
            prev_stamp = stamp
        return False

    def prepare(self, t_state_next_s: float) -> None:
        """The next step's work that needs no state, done while the vehicle runs its period:
        the reference and the MPC's linearisation now, the estimator's prior and gain while we
        wait, if the state is not there first (then fusing computes them). Each is used only if
        the next step asks for exactly what was prepared: results do not change."""
        d1_s, d2_s, d_down_s = self.delays_s
        runner = self.runner
        flight = runner.flight
        t_ref = t_state_next_s + d1_s + d2_s + d_down_s - flight.t0_vehicle_s
        runner.control.prepare(flight.mission, t_ref)
        if runner.cfg.estimator.enabled:
            estimator = runner.control.estimator
            runner.idle_tasks[:] = [lambda: estimator.prepare(t_state_next_s)]
