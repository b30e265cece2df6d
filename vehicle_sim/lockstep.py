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

Before arming, sim time stands still at 0 while the vehicle answers requests (arming, clock
sync, parameters) and repeats its telemetry on the wall clock, so the edge can connect.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import math
import time

import numpy as np

from failsafe.monitor import Mode, edge_steady
from geometry import rotation
from mavlink_bridge.endpoint import LOCKSTEP_SPIN_S
from mavlink_bridge.faults import LinkFaults, SimulatedLink
from mavlink_bridge.messages import Attitude, Inbound, LocalPositionNed, SetAttitudeTarget
from vehicle_sim import dynamics
from vehicle_sim.period import PeriodIntegrator
from vehicle_sim.px4 import Requested
from vehicle_sim.server import VehicleServer, unit_quaternion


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


class LockstepVehicle(VehicleServer):
    def __init__(
        self,
        *args,
        control_rate_hz: float,
        link: LinkFaults | None = None,
        d2_s: float,  # the default is the run settings' (edgempc.run_settings.LockstepSettings)
        answer_timeout_s: float = 10.0,
        compiled_physics: bool = True,
        **kwargs,
    ) -> None:
        super().__init__(*args, **kwargs)
        per = self.p.physics_rate_hz / control_rate_hz
        if abs(per - round(per)) > 1e-9:
            raise LockstepError(
                f"lockstep needs the physics rate ({self.p.physics_rate_hz:g} Hz) to be a whole "
                f"multiple of the control rate ({control_rate_hz:g} Hz)"
            )
        self.steps_per_period = round(per)
        check_d2_s(d2_s, control_rate_hz)
        self.link = SimulatedLink(link or LinkFaults())
        self.d2_s = d2_s  # the solve time the model charges (the real one costs no sim time)
        self.answer_timeout_s = answer_timeout_s
        self._history: collections.deque = collections.deque(maxlen=int(4 * self.p.physics_rate_hz))
        self._pending: list = []  # (t_effect_s, order, inbound): commands in flight
        self._order = itertools.count()
        self._rx_s = 0.0  # the simulated arrival time of what _handle is processing now
        self.unanswered = 0  # states the edge did not answer within answer_timeout_s
        self.integrator = (
            PeriodIntegrator(self.p, self.steps_per_period) if compiled_physics else None
        )
        self._winds_ahead: collections.deque = collections.deque()
        self._truth_due: list[tuple] = []  # truth snapshots of this period, logged after its state

    # The base class stamps arrivals from the wall clock; here they arrive when the model says.
    def _mono_to_sim_s(self, t_mono_ns: int) -> float:
        return self._rx_s

    def _emit_rates_hz(self) -> tuple[float, float, float]:
        """The rates of what `_emit` sends or logs: truth, heartbeat, counters."""
        return self.cfg.truth_log_rate_hz, self.cfg.heartbeat_rate_hz, 1.0

    def _emit(self, k: int) -> None:
        """Logs and heartbeats on sim time; states go out only once per control period. Truth
        is logged after the period's state has gone out, while the edge works on it."""
        truth_hz, heartbeat_hz, counters_hz = self._emit_rates_hz()
        if self._rate_due(k, truth_hz):
            self._truth_due.append(self._truth_snapshot())
        if self._rate_due(k, heartbeat_hz):
            self._send_heartbeat()
        if self._rate_due(k, counters_hz):
            self._log_counters()

    def _emits_due(self, k_first: int, n: int) -> list[bool]:
        """For ticks k_first .. k_first + n - 1: whether `_emit` has anything due on it."""
        ks = np.arange(k_first, k_first + n, dtype=float)
        due = np.zeros(n, dtype=bool)
        for rate_hz in self._emit_rates_hz():
            due |= self._rates_due(ks, rate_hz)
        return due.tolist()

    def _send_state(self, t_state_s: float, state: np.ndarray, noisy: bool = True) -> int:
        stamp_ms = int(round(t_state_s * 1000))
        p, v, q = state[dynamics.POS], state[dynamics.VEL], state[dynamics.QUAT]
        if noisy:  # pre-flight repeats on the wall clock must not consume the noise stream
            p, v, q = self.noise.apply(p, v, q)
        roll, pitch, yaw = rotation.quat_to_euler(q)
        # One datagram: the edge reads the period's state in one go.
        self.ep.send_many(
            (
                LocalPositionNed(stamp_ms, tuple(p), tuple(v)),
                Attitude(stamp_ms, roll, pitch, yaw, tuple(state[dynamics.OMEGA])),
            )
        )
        return stamp_ms

    def _log_truth_due(self) -> None:
        for snapshot in self._truth_due:
            self._log_truth_of(snapshot)
        self._truth_due.clear()

    def _state_at(self, t_s: float) -> tuple[float, np.ndarray]:
        """The newest recorded state no later than t_s (the physics grid's resolution)."""
        for t, x in reversed(self._history):
            if t <= t_s + 1e-9:
                return t, x
        return self._history[0]

    # ---- the loop ------------------------------------------------------------------------
    def run(self, max_sim_s: float | None = None) -> None:
        self._log_clock("boot")
        self._history.append((0.0, self.state.copy()))
        next_hb = time.monotonic()
        while not self.done():
            if not self.armed:
                next_hb = self._preflight(next_hb)
                continue
            self._period()
            if max_sim_s is not None and self.t_sim_s >= max_sim_s:
                break
        self._log_truth_due()
        self._log_counters()
        self.log.close()

    def _preflight(self, next_hb: float) -> float:
        """Disarmed: time stands still; answer requests, repeat telemetry on the wall clock."""
        self._rx_s = self.t_sim_s
        for inbound in self.ep.poll(0.02):
            self._handle(inbound)
        self._update_failsafe(self.t_sim_s)
        if time.monotonic() >= next_hb:
            self._send_heartbeat()
            self._send_state(self.t_sim_s, self.state, noisy=False)
            next_hb = time.monotonic() + 0.1
        return next_hb

    def _period(self) -> None:
        """Physics over one control period, then the exchange at its end. Pre-flight telemetry
        is stamped 0 (time stands still before arming); flight states never are: the first is
        at least one physics step in, so the edge can tell the two apart."""
        self._advance()
        if not self.armed:
            self._log_truth_due()
            return
        t_k = self.t_sim_s
        d1 = self.link.uplink_delay_s(t_k)
        if d1 is not None:
            t_state, state = self._state_at(max(self.dt_s, t_k - d1))
            stamp_ms = self._send_state(t_state, state)
            self._log_truth_due()
            answer = self._wait_answer(stamp_ms, t_k)
            if answer is not None:
                d_down = self.link.downlink_delay_s(t_k + self.d2_s)
                if d_down is not None:
                    t_effect = t_k + self.d2_s + d_down
                    heapq.heappush(self._pending, (t_effect, next(self._order), answer))

    def _advance(self) -> None:
        done = self._advance_compiled() if self.integrator is not None else 0
        for _ in range(done, self.steps_per_period):
            self._apply_due(self.t_sim_s)
            self._tick()
            self._history.append((self.t_sim_s, self.state.copy()))
            if not self.armed:
                return

    def _apply_due(self, t: float) -> None:
        """Commands whose simulated arrival falls on this step, handled as they arrive."""
        while _arrives_by(self._pending, t):
            t_effect, _, inbound = heapq.heappop(self._pending)
            self._rx_s = t_effect
            self._handle(inbound)
        self._rx_s = t

    def _next_wind(self) -> np.ndarray:
        return self._winds_ahead.popleft() if self._winds_ahead else self.wind.step(self.dt_s)

    def _advance_compiled(self) -> int:
        """The period's physics in one compiled call (vehicle_sim/period.py), the onboard
        decisions still taken step by step by the same code as always.

        The period is integrated ahead with the commands the edge is expected to fly: the one
        in force and those in flight, each from the step it arrives on if the vehicle will
        accept it. Then each step decides as `_tick` does, on the precomputed state; while the
        command it decides equals the planned one the precomputed step stands. At the first
        step where it does not (a failsafe switch, a refused command, a ground station) that
        step and the rest of the period go through `dynamics.step` instead. Also when a step
        would touch the ground: the compiled model has no contact rules.

        A step on which nothing can change its mind is not decided at all: no command arrives,
        the failsafe stays as it is (`failsafe.monitor.edge_steady`), the vehicle is inside the
        fence, no hand-back blend or onboard mode runs. Returns the steps done.
        """
        if not self.armed or self.landed or self.fs.mode is not Mode.EDGE:
            return 0  # onboard control depends on the state: the plan would not hold
        ig = self.integrator
        plan = self._planned_commands()
        k0 = self.step_index
        n = self.steps_per_period
        j0 = 0
        for j in range(1, n + 1):  # one row per run of steps flying the same command
            if j == n or plan[j] is not plan[j0]:
                qc, thrust = dynamics.unpack_cmd(plan[j0])
                ig.cmds[j0:j] = (*qc, thrust)
                j0 = j
        if self.wind.calm:  # nothing drawn: the mean for every step
            self._winds_ahead.extend([self.wind.wind_ned] * n)
            ig.winds[:] = self.wind.wind_ned
        else:
            for j in range(n):
                wind = self.wind.step(self.dt_s)
                self._winds_ahead.append(wind)
                ig.winds[j] = wind
        ig.x0[:] = self.state
        states = ig.run().copy()
        if not np.isfinite(states).all() or (states[:, dynamics.PZ] >= 0.0).any():
            return 0
        # Well inside the fence before each step (the state it starts from); on its edge
        # (within 1 um, where numpy's and math's hypot may round apart) the step is decided.
        before = np.vstack([self.state[None, :], states[:-1]])
        inside = self.fs_cfg.geofence.well_inside(before[:, dynamics.POS] - self.home_ned).tolist()
        # Only a decided step can change these (what arrives is handled in _apply_due).
        quiet = self._quiet()
        emits = self._emits_due(k0 + 1, n)
        j = 0
        while j < n:
            t = (k0 + j) * self.dt_s
            skip = (
                quiet
                and inside[j]
                and not _arrives_by(self._pending, t)
                and edge_steady(self.fs, t, self.invalid_streak, self.fs_cfg)
            )
            if skip:
                # Nothing changes on a skipped step, so neither do the tests above: the run of
                # skipped steps ends where one of them first fails (edge_steady only ever
                # turns False as t grows), and is taken in one go.
                end = j + 1
                while end < n and inside[end]:
                    t = (k0 + end) * self.dt_s
                    if _arrives_by(self._pending, t) or not edge_steady(
                        self.fs, t, self.invalid_streak, self.fs_cfg
                    ):
                        break
                    end += 1
                self._take_precomputed(states, emits, j, end)
                j = end
                continue
            self._apply_due(t)
            if self._decide(t) != plan[j]:
                self._integrate()
                self._end_step()
                self._history.append((self.t_sim_s, self.state.copy()))
                return j + 1
            quiet = self._quiet()
            self._take_precomputed(states, emits, j, j + 1)
            j += 1
        return n

    def _take_precomputed(self, states: np.ndarray, emits: list[bool], a: int, b: int) -> None:
        """Steps a .. b - 1 of the period stand as the compiled call integrated them: the
        state, the clock and the counters move on, and `_emit` runs on the steps it is due."""
        k0, c = self.step_index - a, self.counters
        steps0, compiled0 = c.steps - a, c.compiled_steps - a
        winds, history, dt = self._winds_ahead, self._history, self.dt_s
        for j in range(a, b):
            winds.popleft()
            k = k0 + j + 1
            if emits[j]:  # what _emit reads, as it was after this step
                self.state, self.step_index = states[j], k
                c.steps, c.compiled_steps = steps0 + j + 1, compiled0 + j + 1
                self._emit(k)
            history.append((k * dt, states[j]))
        self.state, self.step_index = states[b - 1], k0 + b
        c.steps, c.compiled_steps = steps0 + b, compiled0 + b

    def _quiet(self) -> bool:
        """No command just arrived, no hand-back blend and no onboard mode asked for: the
        step-independent part of "nothing can change the vehicle's mind"."""
        return (
            not self._cmd_arrived
            and self.handback_start_s is None
            and self.requested in (Requested.NONE, Requested.OFFBOARD)
        )

    def _planned_commands(self) -> list[tuple[tuple[float, ...], float]]:
        """The command the edge is expected to fly on each step of the coming period."""
        cmd = (self.cmd_q, self.cmd_thrust)
        due = sorted(self._pending)
        plan = []
        for j in range(self.steps_per_period):
            t = (self.step_index + j) * self.dt_s
            while _arrives_by(due, t):
                t_effect, _, inbound = due.pop(0)
                msg = inbound.msg
                reason, _, vehicle_clock = self.judge_attitude_target(msg, inbound, t_effect)
                if reason is None and self.flies_setpoints(vehicle_clock):
                    cmd = (unit_quaternion(msg.q_ned), float(msg.thrust_norm))
            plan.append(cmd)
        return plan

    def _wait_answer(self, stamp_ms: int, t_k: float) -> Inbound | None:
        """The edge's command for this state; other messages are handled as they come."""
        if self.edge_gone.is_set():
            # Nobody will answer: sim time runs on at once, so the failsafe lands in seconds.
            self.unanswered += 1
            return None
        deadline = time.monotonic() + self.answer_timeout_s
        while not self._stop.is_set() and (left := deadline - time.monotonic()) > 0:
            for inbound in self.ep.poll(min(left, 0.05), spin_s=LOCKSTEP_SPIN_S):
                msg = inbound.msg
                if isinstance(msg, SetAttitudeTarget) and msg.time_boot_ms == stamp_ms:
                    return inbound
                self._rx_s = t_k
                self._handle(inbound)  # commands, clock sync, late answers (refused as stale)
                if not self.armed:
                    return None
        self.unanswered += 1
        return None


def _arrives_by(pending: list, t: float) -> bool:
    """Whether the first of the (t_effect, ...) entries, sorted or a heap, takes effect at or
    before step time t (1e-9 s absorbs the rounding of sums of periods and delays)."""
    return bool(pending) and pending[0][0] <= t + 1e-9
