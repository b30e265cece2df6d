"""The vehicle in lockstep: sim time advances one control period at a time, and only once the
edge has answered the state it was sent, as PX4 and Gazebo lockstep do.

Same process, same MAVLink, same failsafe; what changes is time. Nothing is paced to the wall
clock, and the link's delays (d1, d2, d_down) and losses are simulated in sim time from the
configured link model (`mavlink_bridge.faults.SimulatedLink`), so a run is repeatable for a
given seed and runs as fast as the two processes can compute:

    at t_k:  d1 <- link model;  send the state of t_k - d1 (stamped with that time)
             wait for the edge's command computed from that stamp (wall time, bounded)
             d_down <- link model;  the command takes effect at t_k + d2 + d_down
    then:    physics from t_k to t_k+1, applying commands at their effect times

A runner of the vehicle core (vehicle_sim/core.py), as vehicle_sim/realtime.py is in real
time. Before arming, sim time stands still at 0 while the vehicle answers requests (arming, clock
sync, parameters) and repeats its telemetry on the wall clock, so the edge can connect.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import math
import threading
import time
from typing import Any

import numpy as np

from failsafe.commands import unit_quaternion
from failsafe.monitor import FailsafeConfig, Mode, edge_steady
from geometry import rotation
from mavlink_bridge.endpoint import LOCKSTEP_SPIN_S, MavEndpoint
from mavlink_bridge.faults import LinkFaults, SimulatedLink
from mavlink_bridge.messages import Attitude, Inbound, LocalPositionNed, SetAttitudeTarget
from runlog.writer import McapLog, NullLog
from vehicle_sim import dynamics
from vehicle_sim.core import Emission, StepOutput, VehicleCore
from vehicle_sim.period import PeriodIntegrator
from vehicle_sim.px4 import Requested
from vehicle_sim.realtime import link_counts
from vehicle_sim.settings import VehicleConfig

TRUTH_TOPICS = ("/vehicle/truth", "/vehicle/pose")


class LockstepError(ValueError):
    pass


def check_d2_s(d2_s: float, control_rate_hz: float) -> None:
    """The solve time charged (d2) is >= 0 and ends within the control period: the edge answers
    each state before the next one is due, and a negative d2 would apply a command before it
    was computed."""
    period_s = 1.0 / control_rate_hz
    if not (math.isfinite(d2_s) and 0.0 <= d2_s < period_s):
        raise LockstepError(
            f"lockstep d2 must be in [0, {period_s * 1000:g}) ms (the control period at "
            f"{control_rate_hz:g} Hz), got {d2_s * 1000:g} ms"
        )


class TruthAfterState:
    """A log sink that holds the truth records of a period until its state has gone out, so
    that they are written while the edge works on it; everything else passes straight on."""

    def __init__(self, log: McapLog | NullLog) -> None:
        self._log = log
        self._held: list[tuple[str, dict, int, Any]] = []

    def log(self, topic: str, payload: dict, publish_time_ns: int, schema: Any = None) -> None:
        if topic in TRUTH_TOPICS:
            self._held.append((topic, payload, publish_time_ns, schema))
        else:
            self._log.log(topic, payload, publish_time_ns=publish_time_ns, schema=schema)

    def flush(self) -> None:
        for topic, payload, t_ns, schema in self._held:
            self._log.log(topic, payload, publish_time_ns=t_ns, schema=schema)
        self._held.clear()


class LockstepVehicle:
    """One simulated vehicle in lockstep. `run()` blocks until `stop()`; the vehicle itself
    is `core`."""

    def __init__(
        self,
        cfg: VehicleConfig,
        fs_cfg: FailsafeConfig,
        endpoint: MavEndpoint,
        run_log: McapLog | NullLog | None = None,
        *,
        control_rate_hz: float,
        link: LinkFaults | None = None,
        d2_s: float,  # the default is the run settings' (edgempc.run_settings.LockstepSettings)
        answer_timeout_s: float = 10.0,
        compiled_physics: bool = True,
    ) -> None:
        self.ep = endpoint
        self.log = run_log or NullLog()
        # The log is written while we wait (on our own thread while we spin).
        self.ep.on_wait, self.ep.on_spin = self.log.set_idle, self.log.write_some
        self.truth = TruthAfterState(self.log)
        # Heartbeats on sim time; states go out once per period, from here (_send_state).
        self.core = core = VehicleCore(
            cfg, fs_cfg, signing=endpoint.codec.signing is not None, log_sink=self.truth,
            emission=Emission(streams=False, heartbeat=True),
        )  # fmt: skip
        self.boot_ns = time.monotonic_ns()  # CLOCK_MONOTONIC when the process booted
        self._stop = threading.Event()
        # Told (SIGUSR1) that no edge will answer: see _wait_answer and done().
        self.edge_gone = threading.Event()
        p = core.p
        per = p.physics_rate_hz / control_rate_hz
        if abs(per - round(per)) > 1e-9:
            raise LockstepError(
                f"lockstep needs the physics rate ({p.physics_rate_hz:g} Hz) to be a whole "
                f"multiple of the control rate ({control_rate_hz:g} Hz)"
            )
        self.steps_per_period = round(per)
        check_d2_s(d2_s, control_rate_hz)
        self.link = SimulatedLink(link or LinkFaults())
        self.d2_s = d2_s  # the solve time the model charges (the real one costs no sim time)
        self.answer_timeout_s = answer_timeout_s
        self._history: collections.deque = collections.deque(maxlen=int(4 * p.physics_rate_hz))
        self._pending: list = []  # (t_effect_s, order, inbound): commands in flight
        self._order = itertools.count()
        self.unanswered = 0  # states the edge did not answer within answer_timeout_s
        self.integrator = PeriodIntegrator(p, self.steps_per_period) if compiled_physics else None
        self._winds_ahead: collections.deque = collections.deque()

    @property
    def t_sim_s(self) -> float:
        return self.core.t_sim_s

    def stop(self) -> None:
        self._stop.set()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def done(self) -> bool:
        """Stopped, or disarmed with the edge gone (after the failsafe's LANDED->DISARMED)."""
        c = self.core
        gone = self.edge_gone.is_set() and not c.armed and c.fs.mode is Mode.DISARMED
        return self._stop.is_set() or gone

    def _log_clock(self, event: str) -> None:
        t_s = self.core.t_sim_s
        self.log.log(
            "/vehicle/clock",
            {"event": event, "t_vehicle_s": t_s, "boot_mono_ns": self.boot_ns},
            publish_time_ns=int(t_s * 1e9),
        )

    def _send(self, out: StepOutput) -> None:
        for msg in out.messages:
            self.ep.send(msg)
        if out.counters_due:
            self.core.log_counters(link_counts(self.ep))

    def _send_state(self, t_state_s: float, state: np.ndarray, noisy: bool = True) -> int:
        stamp_ms = int(round(t_state_s * 1000))
        p, v, q = state[dynamics.POS], state[dynamics.VEL], state[dynamics.QUAT]
        if noisy:  # pre-flight repeats on the wall clock must not consume the noise stream
            p, v, q = self.core.noise.apply(p, v, q)
        roll, pitch, yaw = rotation.quat_to_euler(q)
        # One datagram: the edge reads the period's state in one go.
        self.ep.send_many(
            (
                LocalPositionNed(stamp_ms, tuple(p), tuple(v)),
                Attitude(stamp_ms, roll, pitch, yaw, tuple(state[dynamics.OMEGA])),
            )
        )
        return stamp_ms

    def _state_at(self, t_s: float) -> tuple[float, np.ndarray]:
        """The newest recorded state no later than t_s (the physics grid's resolution)."""
        for t, x in reversed(self._history):
            if t <= t_s + 1e-9:
                return t, x
        return self._history[0]

    # ---- the loop ------------------------------------------------------------------------
    def run(self, max_sim_s: float | None = None) -> None:
        core = self.core
        self._log_clock("boot")
        self._history.append((0.0, core.state.copy()))
        next_hb = time.monotonic()
        while not self.done():
            if not core.armed:
                next_hb = self._preflight(next_hb)
                continue
            self._period()
            if max_sim_s is not None and core.t_sim_s >= max_sim_s:
                break
        self.truth.flush()
        core.log_counters(link_counts(self.ep))
        self.log.close()

    def _preflight(self, next_hb: float) -> float:
        """Disarmed: time stands still; answer requests, repeat telemetry on the wall clock."""
        core = self.core
        for inbound in self.ep.poll(0.02):
            self._send(core.handle(core.t_sim_s, inbound))
        self._send(core.update_failsafe())
        if time.monotonic() >= next_hb:
            self.ep.send(core.beat())
            self._send_state(core.t_sim_s, core.state, noisy=False)
            next_hb = time.monotonic() + 0.1
        return next_hb

    def _period(self) -> None:
        """Physics over one control period, then the exchange at its end. Pre-flight telemetry
        is stamped 0 (time stands still before arming); flight states never are: the first is
        at least one physics step in, so the edge can tell the two apart."""
        core = self.core
        self._advance()
        if not core.armed:
            self.truth.flush()
            return
        t_k = core.t_sim_s
        d1 = self.link.uplink_delay_s(t_k)
        if d1 is not None:
            t_state, state = self._state_at(max(core.dt_s, t_k - d1))
            stamp_ms = self._send_state(t_state, state)
            self.truth.flush()
            answer = self._wait_answer(stamp_ms, t_k)
            if answer is not None:
                d_down = self.link.downlink_delay_s(t_k + self.d2_s)
                if d_down is not None:
                    t_effect = t_k + self.d2_s + d_down
                    heapq.heappush(self._pending, (t_effect, next(self._order), answer))

    def _advance(self) -> None:
        core = self.core
        done = self._advance_compiled() if self.integrator is not None else 0
        for _ in range(done, self.steps_per_period):
            self._apply_due(core.t_sim_s)
            self._send(core.step(wind=self._next_wind()))
            self._history.append((core.t_sim_s, core.state.copy()))
            if not core.armed:
                return

    def _apply_due(self, t: float) -> None:
        """Commands whose simulated arrival falls on this step, handled as they arrive."""
        while _arrives_by(self._pending, t):
            t_effect, _, inbound = heapq.heappop(self._pending)
            self._send(self.core.handle(t_effect, inbound))

    def _next_wind(self) -> np.ndarray | None:
        """The wind drawn ahead for this step by the compiled period, else None (the core's
        wind model draws it)."""
        return self._winds_ahead.popleft() if self._winds_ahead else None

    def _advance_compiled(self) -> int:
        """The period's physics in one compiled call (vehicle_sim/period.py), the onboard
        decisions still taken step by step by the same code as always.

        The period is integrated ahead with the commands the edge is expected to fly: the one
        in force and those in flight, each from the step it arrives on if the vehicle will
        accept it. Then each step decides as the core's `step` does, on the precomputed state;
        while the command it decides equals the planned one the precomputed step stands. At
        the first step where it does not (a failsafe switch, a refused command, a ground
        station) that step and the rest of the period go through `dynamics.step` instead. Also
        when a step would touch the ground: the compiled model has no contact rules.

        A step on which nothing can change its mind is not decided at all: no command arrives,
        the failsafe stays as it is (`failsafe.monitor.edge_steady`), the vehicle is inside the
        fence, no hand-back blend or onboard mode runs. Returns the steps done.
        """
        core = self.core
        if not core.armed or core.landed or core.fs.mode is not Mode.EDGE:
            return 0  # onboard control depends on the state: the plan would not hold
        ig = self.integrator
        plan = self._planned_commands()
        k0 = core.step_index
        n = self.steps_per_period
        dt = core.dt_s
        j0 = 0
        for j in range(1, n + 1):  # one row per run of steps flying the same command
            if j == n or plan[j] is not plan[j0]:
                qc, thrust = dynamics.unpack_cmd(plan[j0])
                ig.cmds[j0:j] = (*qc, thrust)
                j0 = j
        wind_model = core.wind
        if wind_model.calm:  # nothing drawn: the mean for every step
            self._winds_ahead.extend([wind_model.wind_ned] * n)
            ig.winds[:] = wind_model.wind_ned
        else:
            for j in range(n):
                wind = wind_model.step(dt)
                self._winds_ahead.append(wind)
                ig.winds[j] = wind
        ig.x0[:] = core.state
        states = ig.run().copy()
        if not np.isfinite(states).all() or (states[:, dynamics.PZ] >= 0.0).any():
            return 0
        # Well inside the fence before each step (the state it starts from); on its edge
        # (within 1 um, where numpy's and math's hypot may round apart) the step is decided.
        before = np.vstack([core.state[None, :], states[:-1]])
        inside = core.fs_cfg.geofence.well_inside(before[:, dynamics.POS] - core.home_ned).tolist()
        # Only a decided step can change these (what arrives is handled in _apply_due).
        quiet = self._quiet()
        emits = core.emits_due(k0 + 1, n)
        j = 0
        while j < n:
            t = (k0 + j) * dt
            skip = (
                quiet
                and inside[j]
                and not _arrives_by(self._pending, t)
                and edge_steady(core.fs, t, core.invalid_streak, core.fs_cfg)
            )
            if skip:
                # Nothing changes on a skipped step, so neither do the tests above: the run of
                # skipped steps ends where one of them first fails (edge_steady only ever
                # turns False as t grows), and is taken in one go.
                end = j + 1
                while end < n and inside[end]:
                    t = (k0 + end) * dt
                    if _arrives_by(self._pending, t) or not edge_steady(
                        core.fs, t, core.invalid_streak, core.fs_cfg
                    ):
                        break
                    end += 1
                self._take_precomputed(states, emits, j, end)
                j = end
                continue
            self._apply_due(t)
            applied = core.decide()
            self._send(core.take_output())
            if applied != plan[j]:
                core.integrate(self._next_wind())
                core.end_step()
                self._send(core.emit(core.step_index))
                self._history.append((core.t_sim_s, core.state.copy()))
                return j + 1
            quiet = self._quiet()
            self._take_precomputed(states, emits, j, j + 1)
            j += 1
        return n

    def _take_precomputed(self, states: np.ndarray, emits: list[bool], a: int, b: int) -> None:
        """Steps a .. b - 1 of the period stand as the compiled call integrated them: the
        state, the clock and the counters move on, and the core emits on the steps it is due."""
        core = self.core
        k0 = core.step_index - a
        winds, history, dt = self._winds_ahead, self._history, core.dt_s
        for j in range(a, b):
            winds.popleft()
            k = k0 + j + 1
            if emits[j]:  # what emit reads, as it was after this step
                core.stand(states[j], k)
                self._send(core.emit(k))
            history.append((k * dt, states[j]))
        core.stand(states[b - 1], k0 + b)

    def _quiet(self) -> bool:
        """No command just arrived, no hand-back blend and no onboard mode asked for: the
        step-independent part of "nothing can change the vehicle's mind"."""
        core = self.core
        return (
            not core.cmd_arrived
            and core.modes.handback_start_s is None
            and core.modes.requested in (Requested.NONE, Requested.OFFBOARD)
        )

    def _planned_commands(self) -> list[tuple[tuple[float, ...], float]]:
        """The command the edge is expected to fly on each step of the coming period."""
        core = self.core
        cmd = (core.cmd_q, core.cmd_thrust)
        due = sorted(self._pending)
        plan = []
        for j in range(self.steps_per_period):
            t = (core.step_index + j) * core.dt_s
            while _arrives_by(due, t):
                t_effect, _, inbound = due.pop(0)
                msg = inbound.msg
                reason, _, vehicle_clock = core.judge_attitude_target(msg, inbound, t_effect)
                if reason is None and core.flies_setpoints(vehicle_clock):
                    cmd = (unit_quaternion(msg.q_ned), float(msg.thrust_norm))
            plan.append(cmd)
        return plan

    def _wait_answer(self, stamp_ms: int, t_k: float) -> Inbound | None:
        """The edge's command for this state; other messages are handled as they come."""
        if self.edge_gone.is_set():
            # Nobody will answer: sim time runs on at once, so the failsafe lands in seconds.
            self.unanswered += 1
            return None
        core = self.core
        deadline = time.monotonic() + self.answer_timeout_s
        while not self._stop.is_set() and (left := deadline - time.monotonic()) > 0:
            for inbound in self.ep.poll(min(left, 0.05), spin_s=LOCKSTEP_SPIN_S):
                msg = inbound.msg
                if isinstance(msg, SetAttitudeTarget) and msg.time_boot_ms == stamp_ms:
                    return inbound
                # Commands, clock sync, late answers (refused as stale), at the period's end.
                self._send(core.handle(t_k, inbound))
                if not core.armed:
                    return None
        self.unanswered += 1
        return None


def _arrives_by(pending: list, t: float) -> bool:
    """Whether the first of the (t_effect, ...) entries, sorted or a heap, takes effect at or
    before step time t (1e-9 s absorbs the rounding of sums of periods and delays)."""
    return bool(pending) and pending[0][0] <= t + 1e-9
