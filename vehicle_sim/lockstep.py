"""The vehicle in lockstep: sim time advances one control period at a time, and only once the
edge has answered the state it was sent, as PX4 and Gazebo lockstep do.

Same process, same MAVLink, same failsafe; what changes is time. Nothing is paced to the wall
clock, and the link's delays (d1, d2, d_down) and losses are simulated in sim time from the
configured link model (`mavlink_bridge.simulated_link.SimulatedLink`), so a run is repeatable for a
given seed and runs as fast as the two processes can compute:

    at t_k:  d1 <- link model;  send the state of t_k - d1 (stamped with that time)
             the edge's command computed from that stamp (awaited on the wall clock, bounded)
             d_down <- link model;  the command takes effect at t_k + d2 + d_down
    then:    physics from t_k to t_k+1, applying commands at their effect times

A runner of the vehicle core (vehicle_sim/core.py), as vehicle_sim/realtime.py is in real
time, a turn at a time (`turn`): `run` blocks on the endpoint between turns (two processes),
edgempc.inprocess runs the edge's step in between (one process). Before arming, sim time
stands still at 0 while the vehicle answers requests (arming, clock sync, parameters) and
repeats its telemetry on the wall clock (`clock`), so the edge can connect.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import math
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from failsafe.monitor import FailsafeConfig
from geometry import rotation
from mavlink_bridge.endpoint import LOCKSTEP_SPIN_S, MavEndpoint
from mavlink_bridge.fault_settings import LinkFaults
from mavlink_bridge.messages import (
    Attitude,
    Inbound,
    LocalPositionNed,
    SetAttitudeTarget,
    TrajectoryWaypoints,
)
from mavlink_bridge.simulated_link import SimulatedLink
from runlog.writer import McapLog, NullLog
from vehicle_sim import dynamics
from vehicle_sim.core import Emission, StepOutput, VehicleCore
from vehicle_sim.lockstep_compiled import CompiledPeriods, arrives_by
from vehicle_sim.period import PeriodIntegrator
from vehicle_sim.realtime import link_counts
from vehicle_sim.runner import Runner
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


class LockstepVehicle(CompiledPeriods, Runner):
    """One simulated vehicle in lockstep. `run()` blocks until `stop()`; `start`, `turn` and
    `finish` are its steps for a driver that runs the edge in the same process. The vehicle
    itself is `core`."""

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
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self._attach(endpoint, run_log)
        self.truth = TruthAfterState(self.log)
        # Heartbeats on sim time; states go out once per period, from here (_send_state).
        self.core = core = VehicleCore(
            cfg, fs_cfg, signing=endpoint.codec.signing is not None, log_sink=self.truth,
            emission=Emission(streams=False, heartbeat=True),
        )  # fmt: skip
        # CLOCK_MONOTONIC ns (in one process: plus the waits skipped, edgempc.inprocess)
        self.clock = clock
        self.boot_ns = clock()  # when the vehicle booted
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
        self._arrived: collections.deque[Inbound] = collections.deque()  # not yet taken
        self._awaiting: tuple[int, float, int] | None = None  # (stamp_ms, t_k, deadline_ns)
        self._next_hb_ns = 0  # pre-flight telemetry is repeated from then on (clock())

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

    # ---- the loop, a turn at a time --------------------------------------------------------
    # A turn takes what has arrived and runs on until the vehicle would have to wait (for the
    # edge's answer, or pre-flight for a request). `run` then blocks on the endpoint (two
    # processes); edgempc.inprocess gives the edge its turn instead. Same code, same flight.
    def run(self, max_sim_s: float | None = None) -> None:
        """Two processes: turns until done, blocking on the endpoint in between."""
        self.start()
        while self.turn(max_sim_s=max_sim_s):
            spin_s = LOCKSTEP_SPIN_S if self._awaiting is not None else 0.0
            self._arrived.extend(self.ep.poll(self._wait_s(), spin_s=spin_s))
        self.finish()

    def start(self) -> None:
        self._log_clock("boot")
        self._history.append((0.0, self.core.state.copy()))
        self._next_hb_ns = self.clock()

    def finish(self) -> None:
        self.truth.flush()
        self.core.log_counters(link_counts(self.ep))
        self.log.close()

    def turn(self, arrived: Iterable[Inbound] = (), max_sim_s: float | None = None) -> bool:
        """Take `arrived` and run on, without waiting, until the vehicle waits for the edge's
        answer or for a request. False once the run is over (done, or max_sim_s reached)."""
        self._arrived.extend(arrived)
        core = self.core
        while not self.done():
            if self._awaiting is not None:
                if not self._take_answer():
                    return True
            elif not core.armed:
                # Armed here or not, the turn ends: in one process the edge reads its ACK
                # before the first period's state. Either way it takes off from the state
                # before arming (EdgeNode.take_off): in two, both may come in one read.
                self._preflight()
                return True
            elif max_sim_s is not None and core.t_sim_s >= max_sim_s:
                return False
            else:
                self._period()
        return False

    def _wait_s(self) -> float:
        """How long `run` may block: until the answer's deadline, or the next heartbeat."""
        if self._awaiting is None:
            return 0.0 if self.core.armed else 0.02
        left_s = (self._awaiting[2] - self.clock()) / 1e9
        return max(0.0, min(left_s, 0.05))

    def _preflight(self) -> None:
        """Disarmed: time stands still; answer requests, repeat telemetry on the wall clock."""
        core = self.core
        while self._arrived:
            self._send(core.handle(core.t_sim_s, self._arrived.popleft()))
        self._send(core.update_failsafe())
        now = self.clock()
        if now >= self._next_hb_ns:
            self.ep.send(core.beat())
            self._send_state(core.t_sim_s, core.state, noisy=False)
            self._next_hb_ns = now + 100_000_000

    def _period(self) -> None:
        """Physics over one control period, then its state out (the answer awaited). Pre-flight
        telemetry is stamped 0 (time stands still before arming); flight states never are: the
        first is at least one physics step in, so the edge can tell the two apart."""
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
            deadline_ns = self.clock() + int(self.answer_timeout_s * 1e9)
            self._awaiting = (stamp_ms, t_k, deadline_ns)

    def _take_answer(self) -> bool:
        """The edge's command for the awaited state, from what has arrived; other messages are
        handled as they come (commands, clock sync, late answers refused as stale), at the
        period's end. True once the period is settled: answered, or given up on (the edge
        gone, the answer's deadline passed, stopped, disarmed); False: still waiting."""
        stamp_ms, t_k, deadline_ns = self._awaiting
        core = self.core
        answer = None
        settled = False
        while self._arrived and not settled:
            inbound = self._arrived.popleft()
            msg = inbound.msg
            if isinstance(msg, SetAttitudeTarget) and msg.time_boot_ms == stamp_ms:
                answer, settled = inbound, True
                continue
            self._send(core.handle(t_k, inbound))
            settled = not core.armed
        if not settled:
            # Nobody will answer (the edge gone): sim time runs on at once, so the failsafe
            # lands in seconds.
            gone = self.edge_gone.is_set() or self._stop.is_set()
            if not (gone or self.clock() >= deadline_ns):
                return False
            self.unanswered += 1
        self._awaiting = None
        if answer is not None:
            # The plan sent with the answer (one datagram) travels and is lost with it.
            riders = [answer]
            while self._arrived and isinstance(self._arrived[0].msg, TrajectoryWaypoints):
                riders.append(self._arrived.popleft())
            d_down = self.link.downlink_delay_s(t_k + self.d2_s)
            if d_down is not None:
                t_effect = t_k + self.d2_s + d_down
                for inbound in riders:
                    heapq.heappush(self._pending, (t_effect, next(self._order), inbound))
        return True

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
        while arrives_by(self._pending, t):
            t_effect, _, inbound = heapq.heappop(self._pending)
            self._send(self.core.handle(t_effect, inbound))

    def _next_wind(self) -> np.ndarray | None:
        """The wind drawn ahead for this step by the compiled period, else None (the core's
        wind model draws it)."""
        return self._winds_ahead.popleft() if self._winds_ahead else None
