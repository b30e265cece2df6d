"""The state-triggered schedule: one control step per state as it arrives, not on our clock.

The vehicle streams LOCAL_POSITION_NED and ATTITUDE at the control rate (asked for with
SET_MESSAGE_INTERVAL by the handshake); the step runs as soon as both of one `time_boot_ms` are
here, so a state does not wait for a tick. The RTI's two phases are split in time: after a step,
everything the next one needs that no new state enters (the linearisation along the shifted
plan, the reference rows for the expected arrival, the estimator's prior and gain) is prepared
for the state expected next; on its arrival only the feedback phase runs (fuse, QP, send). What
was prepared is used only if the step asks for exactly that (`Mpc.prepare`,
`DelayedStateEstimator.prepare`), so results are those of an unprepared step.

A state that does not come (loss, jitter, a slow vehicle) is waited for one period after the
last one was due plus `fallback_margin_s`; then the step runs on the latest state and the
estimator's prediction to now (a fallback step, counted), and again each period until a state
comes. The state stood in for, if it comes after all, is fused but not stepped on (its period
has had its command). The vehicle's failsafe rules do not change.

Clocks: `*_ns` are CLOCK_MONOTONIC ns (`clock()`); `t_*_vehicle_s` and `*_stamp_ms` the vehicle's.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

from edge_controller.measurement import Measurement
from edge_controller.recent import Recent, quantile, sorted_quantile
from edge_controller.schedulers import RealtimeScheduler

# How many recent states the expected d1 is the median of.
D1_WINDOW = 25
# Around a state's expected arrival the wait polls the socket instead of sleeping in it: a
# process woken from a blocking wait takes a good part of a millisecond to run again (`python -m
# bench.micro`, row hand-over), as much as the step. The window spans the recent arrivals'
# spread about their expected time (SPIN_SPREAD_PCT of them), from a lead before it: the sleep
# before the window ends late by as much as the recent such sleeps did (SPIN_LATE_PCT of them;
# before any, SPIN_LATE_PRIOR_NS), plus SPIN_LEAD_NS, at most SPIN_LEAD_MAX_NS. ns. A sleep's
# lateness has a long tail (on a VM most of all): a lead from the median woke after a few in a
# hundred states had come, and those were read milliseconds late (`python -m bench.latency`).
SPIN_SPREAD_PCT = (5.0, 90.0)
SPIN_LATE_PCT = 95.0
SPIN_LATE_PRIOR_NS = 200_000
SPIN_LEAD_NS = 100_000
SPIN_LEAD_MAX_NS = 1_500_000
# After the spread: a state later still is waited for asleep (a late or lost one); woken
# by it, the edge reads it as late as a timer wake-up ends.
SPIN_TAIL_NS = 500_000
# The spread counted at most this wide: states spread more (a loaded host) come outside the
# window, and a spin would only take a core from the vehicle: it spins only while the states
# come inside their window.
SPIN_SPREAD_MAX_NS = 1_500_000
# The last stretch of sleep before the window keeps the log writer off the interpreter: woken
# while it writes, the wait ends a switch interval or more late (`idle` in MavEndpoint.poll).
SPIN_GUARD_NS = 1_000_000


def spin_window(expected_ns: int, offsets_ns, late_ns) -> tuple[int, int]:
    """When to poll for a state expected at `expected_ns`: (start, end), CLOCK_MONOTONIC ns.
    `offsets_ns`: the recent states' arrival minus their expected time; `late_ns`: how late
    the recent sleeps before a window ended."""
    if len(offsets_ns):
        ordered = sorted(offsets_ns)
        lo, hi = (sorted_quantile(ordered, pct / 100) for pct in SPIN_SPREAD_PCT)
    else:
        lo, hi = 0.0, 0.0
    late = quantile(late_ns, SPIN_LATE_PCT / 100) if len(late_ns) else SPIN_LATE_PRIOR_NS
    first = expected_ns + min(0, int(lo))  # the earliest arrival expected
    end = min(expected_ns + max(0, int(hi)), first + SPIN_SPREAD_MAX_NS) + SPIN_TAIL_NS
    return first - min(int(late) + SPIN_LEAD_NS, SPIN_LEAD_MAX_NS), end


@dataclass(frozen=True)
class Plan:
    """The step planned for the state expected next."""

    stamp_ms: int  # that state's time_boot_ms
    t_x0_vehicle_s: float  # when its command is expected to act: the stamp + d1 + d2 + d_down
    t_ref_s: float  # mission time of the reference rows it will ask for
    d_down_s: float  # the command's expected trip


def next_stamp_ms(stamp_ms: int, rate_hz: float) -> int:
    """The stamp of the state one stream period after `stamp_ms` (the vehicle rounds its
    clock to whole ms; at a rate the physics rate divides in whole ms, this is exact)."""
    return int(round(stamp_ms + 1000.0 / rate_hz))


def plan_for(
    stamp_ms: int, delays_s: tuple[float, float, float], t0_vehicle_s: float, compensation: bool
) -> Plan:
    """The step for the state of `stamp_ms`, its command expected to act d1 + d2 + d_down
    (`delays_s`) after that stamp. Without compensation the MPC starts from the state itself,
    and its reference from the state's stamp (as ControlStep.step does)."""
    t_state_s = stamp_ms / 1000.0
    t_x0 = t_state_s + sum(delays_s)
    t_ref = (t_x0 if compensation else t_state_s) - t0_vehicle_s
    return Plan(stamp_ms, t_x0, t_ref, delays_s[2])


class StateScheduler(RealtimeScheduler):
    """Real time, one step per arriving state; a fallback step when one does not come."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.recent_d1_s = Recent(D1_WINDOW)
        self.plan: Plan | None = None
        self.margin_ns = int(self.cfg.fallback_margin_s * 1e9)
        self.expected_rx_ns: int | None = None  # when the next state should arrive (ours)
        # The recent states' arrival minus their expected time, the next one's spin window, and
        # how late the recent sleeps before a window ended (ns).
        self.arrival_offsets_ns: collections.deque[int] = collections.deque(maxlen=D1_WINDOW)
        self.window_ns: tuple[int, int] | None = None
        self.wake_late_ns: collections.deque[int] = collections.deque(maxlen=D1_WINDOW)
        self._expected_by_fallback = False  # expected_rx_ns is a fallback's guess, not a d1's
        self.spin = False  # the last state came inside its spin window: poll for the next

    def expected_d1_s(self, m: Measurement) -> float:
        """d1 expected of the next state: the median of the recent ones (this one's before)."""
        return self.recent_d1_s.median() if len(self.recent_d1_s) else self._d1_s(m)

    def _d1_s(self, m: Measurement) -> float:
        return self.sync.to_vehicle_s(m.t_rx_ns) - m.t_vehicle_s

    # The decisions (`start`, `wake_ns`, `due`, `handle`, `preparation`) and the wait are
    # apart: `run` waits on its one vehicle's socket, spinning around the expected arrival;
    # edge_controller/fleet.py waits on K at once and makes the same calls.
    def start(self) -> None:
        self.next_sync = self.clock()
        self.last_stamp = -1
        self.expected_ms: int | None = None  # the stamp of the state expected next
        self.fell_back_ms = -1  # the latest stamp a fallback step stood in for
        self.fallback_ns = self.clock() + self.period_ns
        self._to_prepare: tuple[int, Measurement] | None = None
        # A state the take-off read more than half a period ago is not stepped on: its command
        # would leave late, and the next state is due within the period.
        m = self.new_state()
        if m is not None and self.clock() - m.t_rx_ns > self.period_ns // 2:
            self.last_stamp = m.time_boot_ms

    @property
    def wake_ns(self) -> int:
        """When `handle` is due without a new state: the fallback step or a clock sync."""
        return min(self.fallback_ns, self.next_sync)

    def new_state(self) -> Measurement | None:
        """The newest state (position and attitude of one stamp), if not yet stepped on."""
        m = self.runner.inbox.current()
        return m if m is not None and m.time_boot_ms > self.last_stamp else None

    def due(self, now: int) -> bool:
        return now >= self.wake_ns or self.new_state() is not None

    def run(self) -> bool:
        self.start()
        while not self.stop.is_set():
            self._wait_state(self.last_stamp, self.wake_ns)
            done = self.handle(self.clock())
            if done is not None:
                return done
            prepare = self.preparation()
            if prepare is not None:
                prepare()
        return False

    def handle(self, now: int) -> bool | None:
        """A new state, a missing one or a clock sync at `now`: step on it, step on the
        prediction, or send the sync. True when landed, False to give up, None to go on."""
        runner, inbox, result = self.runner, self.runner.inbox, self.runner.result
        period_ns, rate_hz = self.period_ns, self.cfg.rate_hz
        m = self.new_state()
        if m is None and now < self.fallback_ns:
            self.next_sync = self._sync_if_due(now, self.next_sync)
            return None  # woken for the clock sync
        gate = self.gate(now)
        if gate == "stop":
            return False
        stepped_on_state = m is not None
        if m is not None:
            self.last_stamp = m.time_boot_ms
            self.recent_d1_s.append(self._d1_s(m))
            expected, window = self.expected_rx_ns, self.window_ns
            self.spin = window is not None and window[0] <= m.t_rx_ns <= window[1]
            if expected is not None and not self._expected_by_fallback:
                self.arrival_offsets_ns.append(m.t_rx_ns - expected)
            plan = self.plan
            if plan is None or plan.stamp_ms != self.last_stamp:  # not the state planned for
                plan = self.plan_for(self.last_stamp, m)
            t_x0, d_down_s = plan.t_x0_vehicle_s, plan.d_down_s
            self.expected_ms = next_stamp_ms(self.last_stamp, rate_hz)
            if gate is not None or self.last_stamp <= self.fell_back_ms:
                # Not stepped on. A state whose period has had its (fallback) command is
                # fused and serves the next step: one step per period, also while states
                # come late, not two.
                self.fallback_ns = self._expect(self.expected_ms, m)
                return None
        else:
            # No state in time: step on the latest one, its command's state predicted.
            self.fallback_ns = max(self.fallback_ns + period_ns, now + period_ns // 2)
            self.expected_rx_ns = self.fallback_ns - self.margin_ns
            self._expected_by_fallback = True
            self.window_ns = spin_window(
                self.expected_rx_ns, self.arrival_offsets_ns, self.wake_late_ns
            )
            if gate is not None:
                return None
            if self.expected_ms is not None:
                self.fell_back_ms = self.expected_ms
                self.expected_ms = next_stamp_ms(self.expected_ms, rate_hz)
            m = inbox.measurement
            result.fallback_steps += 1
            d2_s, d_down_s = self.expected_delays_s()
            t_x0 = self.sync.to_vehicle_s(now) + d2_s + d_down_s
        self.stepped_on_state = stepped_on_state
        done = runner.run_step(m, t_x0, d_down_s, self.sync.to_vehicle_s, stepped_on_state)
        if done is not None:
            return done
        if stepped_on_state:  # the fallback deadline set after the step: off the path
            self.fallback_ns = self._expect(self.expected_ms, m)
        if self.expected_ms is not None:
            self._to_prepare = (self.expected_ms, m)
        self.next_sync = self._sync_if_due(self.clock(), self.next_sync)  # after the step
        return None

    def preparation(self):
        """The next step's preparation (`prepare`), to be done before its state is due; the
        single-vehicle loop does it at once, a fleet once no vehicle waits for its step."""
        todo, self._to_prepare = self._to_prepare, None
        if todo is None:
            return None
        return lambda: self.prepare(self.plan_for(*todo))

    def _expect(self, stamp_ms: int, m: Measurement) -> int:
        """The state of `stamp_ms` is expected at its stamp plus the usual d1; the fallback
        deadline is a margin after its stamp plus a high d1 of late (the vehicle's own
        lateness varies with its host's load: not each late state is a lost one). ns."""
        due_ns = self.sync.to_edge_ns(stamp_ms / 1000.0)
        self.expected_rx_ns = due_ns + int(self.expected_d1_s(m) * 1e9)
        self._expected_by_fallback = False
        self.window_ns = spin_window(
            self.expected_rx_ns, self.arrival_offsets_ns, self.wake_late_ns
        )
        high_d1_s = self.recent_d1_s.quantile(0.9) if len(self.recent_d1_s) else 0.0
        return max(self.expected_rx_ns, due_ns + int(high_d1_s * 1e9)) + self.margin_ns

    def _wait_state(self, last_stamp: int, wake_ns: int) -> Measurement | None:
        """A state newer than `last_stamp` (position and attitude of one stamp) as soon as it
        is here, or None at `wake_ns`. Asleep in the socket, but polling it around the
        expected arrival."""
        inbox, clock = self.runner.inbox, self.clock
        warmed = False
        while not self.stop.is_set():
            m = inbox.current()
            if m is not None and m.time_boot_ms > last_stamp:
                return m
            now = clock()
            if now >= wake_ns:
                # What is in the socket already came in time (a busy host reads it late).
                inbox.pump(0.0)
                m = inbox.current()
                return m if m is not None and m.time_boot_ms > last_stamp else None
            start, end = self.window_ns if self.spin else (wake_ns, wake_ns)
            if not self.spin or now >= end:
                inbox.pump((wake_ns - now) / 1e9)
            elif now < start - SPIN_GUARD_NS:
                inbox.pump((min(wake_ns, start - SPIN_GUARD_NS) - now) / 1e9)
            elif now < start:  # the log writer kept off: this wake-up must be on time
                if not warmed:  # once, before the window: no state is due during it
                    warmed = True
                    self._warm()
                    continue  # it took a while: look at the clock again
                until = min(wake_ns, start)
                inbox.pump((until - now) / 1e9, idle=False)
                late_ns = clock() - until
                if late_ns >= 0:  # woken by the timeout (not by a datagram): this late
                    self.wake_late_ns.append(late_ns)
            else:
                inbox.pump(0.0)  # no log work in between: nothing stands between us and it
        return None

    def _warm(self) -> None:
        """The expected state's prediction and feedback law run dry (`ControlStep.warm`): a CPU
        that waited finds its caches cold, and the step on the state would run its parts
        slower than warm (`python -m bench.latency`, d2; the README's state schedule)."""
        plan = self.plan
        if plan is not None and plan.stamp_ms == self.expected_ms:
            self.runner.control.warm(plan.t_x0_vehicle_s)

    def plan_for(self, stamp_ms: int, m: Measurement) -> Plan:
        """The step for the state of `stamp_ms` by the delays expected now."""
        d2_s, d_down_s = self.expected_delays_s()
        delays_s = (self.expected_d1_s(m), d2_s, d_down_s)
        estimator = self.runner.control.estimator
        compensation = self.cfg.estimator.enabled and estimator.ready
        return plan_for(stamp_ms, delays_s, self.runner.flight.t0_vehicle_s, compensation)

    def prepare(self, plan: Plan) -> None:
        """All of `plan`'s step that needs no state, done now: the MPC's linearisation and
        reference rows, the estimator's prior and gain for that stamp."""
        self.plan = plan
        control = self.runner.control
        control.prepare(self.runner.flight.mission, plan.t_ref_s)
        if self.cfg.estimator.enabled and control.estimator.ready:
            control.estimator.prepare(plan.stamp_ms / 1000.0)
