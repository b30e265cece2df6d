"""The vehicle core (vehicle_sim/core.py) paced to wall-clock time behind a MAVLink endpoint.

Clocks: the vehicle clock (sim time) advances with CLOCK_MONOTONIC from the moment the loop
started (`boot_ns`); a datagram's arrival (`Inbound.t_rx_ns`, monotonic) is put on the vehicle
clock before the core sees it. Step k -> k+1 runs when the wall clock reaches (k+1) * dt, so a
state is never sent before its own stamp. A loop that falls further behind than max_catchup_s
lets sim time slip (logged on /vehicle/clock) rather than run a burst of physics steps.

HEARTBEAT goes out at 1 Hz on the wall clock (not on physics ticks, so a loop that lags does
not slow it) and at once whenever the mode, armed state or status changes (the core's part).
SIGUSR1 (`edgempc fly` saw the edge process end) tells the loop no edge will answer: the
failsafe flies on, and the loop ends once the vehicle is disarmed on the ground.

One process may fly several vehicles (`VehicleFleet`, `edgempc vehicle --vehicles K`): one
loop paces them all on one physics tick, waits on all their sockets at once, and integrates
their physics in one compiled call (vehicle_sim/batch_step.py); each keeps its own endpoint,
system id, failsafe, seeded wind and noise, and log. A single vehicle is the fleet of one.
"""

from __future__ import annotations

import selectors
import signal
import sys
import time
from collections.abc import Sequence
from typing import Any

from failsafe.monitor import FailsafeConfig
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.messages import Message, SystemTime
from runlog.log_turns import LOG_TURN_S, LogTurns
from runlog.writer import McapLog, NullLog
from vehicle_sim.core import StepOutput, VehicleCore
from vehicle_sim.fleet_tick import FleetTick
from vehicle_sim.runner import Runner
from vehicle_sim.settings import VehicleConfig


def link_counts(ep: MavEndpoint) -> dict[str, Any]:
    """The endpoint's counters for /vehicle/counters (see telemetry.counters_record)."""
    stats = ep.stats
    return {
        "bad": dict(stats.bad),
        "datagrams": stats.datagrams,
        "datagrams_ok": stats.datagrams_ok,
        "datagrams_bad": stats.datagrams_bad,
        "messages": stats.messages,
        "kernel_drops": getattr(ep.link, "kernel_drops", 0),
        "foreign_datagrams": ep.foreign_datagrams,  # not from our peer (udpin)
        "peer_switches": ep.peer_switches,
        "signed_unverified": stats.signed_unverified,
    }


# A blocking wait ends a good part of a millisecond late, more while a log writer holds the
# interpreter (`python -m bench.micro`, row hand-over): before a tick that sends a state, the
# wait polls for its last STATE_SPIN_NS and keeps the writer off for STATE_GUARD_NS before
# that (CLOCK_MONOTONIC ns). Spinning costs STATE_SPIN_NS of a core per state. A millisecond:
# a timer wake-up's lateness has a long tail, and a shorter spin left it in d1's p99.
STATE_SPIN_NS = 1_000_000
STATE_GUARD_NS = 1_000_000
# Not where the CPUs are held out of their sleep states (`VehicleServer.spin_before_states`
# False, edgempc/priority.py): a timer wake-up then comes on time, and the spin only slowed the
# edge's work on the state, on the other CPU (`python -m bench.latency`, d2).
# A fleet's process has a state tick every period / K: a millisecond's spin and guard before
# each would, from K = 24 at 50 Hz, spin the whole time and never let the logs be written. It
# does not spin at all: even a short spin before each of 20 vehicles' ticks left its states
# tens of milliseconds late and the edge's loop busier (`python -m bench.fleet`), where a timer
# wake-up, its CPU held awake (edgempc/priority.py), comes on time.
FLEET_STATE_SPIN_NS = 0
FLEET_STATE_GUARD_NS = 200_000


class VehicleServer(Runner):
    """One simulated vehicle in real time. `run()` blocks until `stop()` (or SIGINT/SIGTERM via
    `serve`). The vehicle itself is `core`."""

    def __init__(
        self,
        cfg: VehicleConfig,
        fs_cfg: FailsafeConfig,
        endpoint: MavEndpoint,
        run_log: McapLog | NullLog | None = None,
    ) -> None:
        self._attach(endpoint, run_log)
        signing = endpoint.codec.signing is not None
        self.core = VehicleCore(cfg, fs_cfg, signing=signing, log_sink=self.log)
        self.boot_ns = time.monotonic_ns()  # CLOCK_MONOTONIC at vehicle time 0
        self.spin_before_states = True  # poll the last STATE_SPIN_NS before a state tick
        self._hb_period_ns = 1_000_000_000
        self._next_hb_ns = 0

    def to_vehicle_s(self, t_mono_ns: int) -> float:
        """A local monotonic stamp (e.g. a datagram's arrival) on the vehicle's clock."""
        return (t_mono_ns - self.boot_ns) / 1e9

    def _log_clock(self, event: str) -> None:
        """Where the vehicle clock sits on this host's CLOCK_MONOTONIC (changes only on a slip),
        so that logs from processes on the same host can be joined on one exact clock."""
        t_s = self.core.t_sim_s
        self.log.log(
            "/vehicle/clock",
            {"event": event, "t_vehicle_s": t_s, "boot_mono_ns": self.boot_ns},
            publish_time_ns=int(t_s * 1e9),
        )

    def run(self, max_sim_s: float | None = None) -> None:
        run_paced([self], max_sim_s)

    def _send(self, out: StepOutput) -> None:
        for msg in out.messages:
            self.ep.send(msg)

    def _send_state(self, msgs: list[Message]) -> None:
        """A tick's state (position and attitude) in one datagram, as PX4 fills one per cycle:
        the edge wakes once for both. Sent before anything else of the tick is done."""
        if not msgs:
            return
        t_send_ns = time.monotonic_ns()
        self.ep.send_many(msgs)
        self._log_state_sent(msgs[0].time_boot_ms, t_send_ns)

    def _after_tick(self, out: StepOutput) -> None:
        """The rest of a tick (other streams, what its decisions said) in one datagram, and
        the counters when due (the link's numbers are ours)."""
        if out.messages:
            self.ep.send_many(out.messages)
        if out.counters_due:
            self.core.log_counters(link_counts(self.ep))

    def _log_state_sent(self, stamp_ms: int, t_send_ns: int) -> None:
        """How late a state left against its own stamp (this vehicle's clock): the part of d1
        that is the vehicle's, not the link's. A real-time loop that runs behind the wall clock
        (a loaded host) sends its states late, and the edge sees them that much older."""
        lag_ms = self.to_vehicle_s(t_send_ns) * 1e3 - stamp_ms
        self.log.log(
            "/vehicle/state_sent",
            {"time_boot_ms": stamp_ms, "lag_ms": lag_ms},
            publish_time_ns=stamp_ms * 1_000_000,
        )

    def _heartbeat_if_due(self) -> int:
        """HEARTBEAT on the wall clock, not on physics ticks: a fixed cadence even while the loop
        lags and sim time slips. Never a burst: a missed beat is skipped. Returns now (ns)."""
        now = time.monotonic_ns()
        if now >= self._next_hb_ns:
            wall = time.clock_gettime_ns(time.CLOCK_REALTIME)
            self.ep.send(system_time(self.boot_ns, time.monotonic_ns(), wall))
            self.ep.send(self.core.beat())
            self._next_hb_ns += self._hb_period_ns
            if self._next_hb_ns <= now:
                self._next_hb_ns = now + self._hb_period_ns
        return now


def system_time(boot_mono_ns: int, mono_ns: int, wall_ns: int) -> SystemTime:
    """SYSTEM_TIME for the whole vehicle millisecond before `mono_ns`: the wall clock
    (`wall_ns`, read next to `mono_ns`) carried back to that exact moment, so an edge whose
    wall clock is disciplined to ours can map our time onto its own from this one message."""
    t_ms = (mono_ns - boot_mono_ns) // 1_000_000
    at_ns = wall_ns - (mono_ns - (boot_mono_ns + t_ms * 1_000_000))
    return SystemTime(time_unix_usec=at_ns // 1_000, time_boot_ms=t_ms)


class VehicleFleet:
    """Several vehicles flown by one process in real time (see the module doc). `run()` blocks
    until every vehicle is done or `stop()`; SIGUSR1 (`serve`) tells them all the edge is gone."""

    def __init__(self, servers: Sequence[VehicleServer]) -> None:
        if not servers:
            raise ValueError("a fleet needs at least one vehicle")
        self.servers = list(servers)
        self.edge_gone = _Broadcast([s.edge_gone for s in self.servers])

    def run(self, max_sim_s: float | None = None) -> None:
        run_paced(self.servers, max_sim_s)

    def stop(self) -> None:
        for s in self.servers:
            s.stop()

    @property
    def stopped(self) -> bool:
        return all(s.stopped for s in self.servers)

    @property
    def armed(self) -> bool:
        return any(s.core.armed for s in self.servers)


class _Broadcast:
    """One `threading.Event`-like flag over several: set sets them all."""

    def __init__(self, events) -> None:
        self._events = list(events)

    def set(self) -> None:
        for e in self._events:
            e.set()

    def is_set(self) -> bool:
        return all(e.is_set() for e in self._events)


class _Waiter:
    """Waits for the first datagram on any of the vehicles' links. One link: its endpoint's
    own poll (any transport). Several: one select over their sockets (UDP links)."""

    def __init__(self, servers: Sequence[VehicleServer]) -> None:
        self.servers = servers
        self._selector: selectors.BaseSelector | None = None
        if len(servers) > 1:
            self._selector = selectors.DefaultSelector()
            for s in servers:
                sock = getattr(s.ep.link, "sock", None)
                if sock is None:
                    raise ValueError("a fleet of vehicles in one process needs UDP links")
                self._selector.register(sock, selectors.EVENT_READ, s)
        self._logs = LogTurns(s.log for s in servers)

    def drop(self, server: VehicleServer) -> None:
        if self._selector is not None:
            self._selector.unregister(server.ep.link.sock)

    def poll(self, timeout_s: float, idle: bool = True) -> list[tuple[VehicleServer, Any]]:
        """What arrived within `timeout_s`; with `idle` False the log is not written meanwhile
        (a wait that must end on time: MavEndpoint.poll)."""
        if self._selector is None:
            s = self.servers[0]
            return [(s, inbound) for inbound in s.ep.poll(timeout_s, idle=idle)]
        if not idle:
            ready = self._selector.select(timeout_s)
            return [(key.data, inbound) for key, _ in ready for inbound in key.data.ep.poll(0.0)]
        # Time to spare writes the logs on this thread, LOG_TURN_S at a time between looks at
        # the sockets (a writer thread holding the interpreter when a tick is due would keep
        # it for up to a switch interval, several ticks).
        end = time.monotonic() + timeout_s - 0.0003
        while (now := time.monotonic()) < end and self._logs.write(min(end, now + LOG_TURN_S)):
            if self._selector.select(0):
                timeout_s = 0.0  # something came: read it now
                break
        else:
            timeout_s = max(0.0, end + 0.0003 - time.monotonic())
        ready = self._selector.select(timeout_s)
        return [(key.data, inbound) for key, _ in ready for inbound in key.data.ep.poll(0.0)]


def wait_for_tick(
    now_ns: int,
    wake_ns: int,
    state_tick_ns: int | None,
    spin_ns: int = STATE_SPIN_NS,
    guard_ns: int = STATE_GUARD_NS,
) -> tuple[float, bool]:
    """How long to wait for input before `wake_ns` (s), and whether the log may be written
    meanwhile. Before a tick that sends a state (`state_tick_ns`), the last `guard_ns` are
    waited without the writer and the last `spin_ns` by polling: the state goes out on time,
    not a wake-up late."""
    wait_ns, idle = wake_ns - now_ns, True
    if state_tick_ns is not None:
        spin_from = state_tick_ns - spin_ns
        if now_ns >= spin_from:
            wait_ns, idle = 0, False
        elif now_ns >= spin_from - guard_ns:
            wait_ns, idle = min(wake_ns, spin_from) - now_ns, False
        else:
            wait_ns = min(wake_ns, spin_from - guard_ns) - now_ns
    return max(0, wait_ns) / 1e9, idle


def run_paced(
    servers: Sequence[VehicleServer], max_sim_s: float | None = None, lazy: bool = True
) -> None:
    """Fly `servers` on the wall clock until each is done (or `max_sim_s` of sim time).
    `lazy` False: every vehicle's own step on every tick (vehicle_sim/fleet_tick.py)."""
    active = list(servers)
    first = active[0].core
    period_ns = int(round(first.dt_s * 1e9))
    if any(int(round(s.core.dt_s * 1e9)) != period_ns for s in active):
        raise ValueError("vehicles flown by one process need one physics rate")
    max_behind_ns = int(first.cfg.max_catchup_s * 1e9)
    fleet = FleetTick(active, lazy)
    waiter = _Waiter(active)
    boot_ns = time.monotonic_ns()
    next_tick_ns = boot_ns + period_ns
    for s in active:
        s.boot_ns = boot_ns
        s._hb_period_ns = int(round(1e9 / s.core.cfg.heartbeat_rate_hz))
        s._next_hb_ns = boot_ns + s._hb_period_ns
        s._log_clock("boot")
        s.ep.send(s.core.beat())
    next_hb_ns = min(s._next_hb_ns for s in active)
    stops = [s._stop for s in active]
    state_next = fleet.state_next()
    alone = len(active) == 1
    spin_ns = STATE_SPIN_NS if alone else FLEET_STATE_SPIN_NS
    if not all(s.spin_before_states for s in active):
        spin_ns = 0
    guard_ns = STATE_GUARD_NS if alone else FLEET_STATE_GUARD_NS
    while active:
        now = time.monotonic_ns()
        if now >= next_hb_ns:  # one look for the fleet, not one per vehicle
            now = min(s._heartbeat_if_due() for s in active)
            next_hb_ns = min(s._next_hb_ns for s in active)
        wake_ns = min(next_tick_ns, next_hb_ns)
        state_tick_ns = next_tick_ns if state_next else None
        wait_s, idle = wait_for_tick(now, wake_ns, state_tick_ns, spin_ns, guard_ns)
        for s, inbound in waiter.poll(wait_s, idle):
            i = fleet.index[id(s)]
            core = fleet.sync(i)
            s._send(core.handle(s.to_vehicle_s(inbound.t_rx_ns), inbound))
            fleet.handled(i)
            s._heartbeat_if_due()  # a flood of requests must not delay it
            next_hb_ns = min(next_hb_ns, s._next_hb_ns)
        now = time.monotonic_ns()
        if now < next_tick_ns:
            continue
        if now - next_tick_ns > max_behind_ns:
            # Too far behind: let sim time slip rather than burst (the clock mapping moves).
            slip = now - next_tick_ns
            next_tick_ns += slip
            fleet.sync_all()
            for s in active:
                s.core.counters.overruns += 1
                s.boot_ns += slip
                s._log_clock("slip")
        busy_start = time.monotonic_ns()
        fleet.tick()
        state_next = fleet.state_next()
        fleet.add_busy((time.monotonic_ns() - busy_start) // len(active))
        next_tick_ns += period_ns
        ended = max_sim_s is not None and fleet.k * first.dt_s >= max_sim_s
        # Only a vehicle looked at can have landed and disarmed; any may have been stopped.
        maybe = range(len(active)) if any(e.is_set() for e in stops) else fleet.looked_at
        gone = list(active) if ended else [active[i] for i in maybe if active[i].done()]
        if gone:
            fleet.sync_all()
            for s in gone:
                _finish(s, len(servers))
                active.remove(s)
                waiter.drop(s)
            if active:  # a smaller fleet for the rest (a vehicle done early is rare)
                fleet = FleetTick(active, lazy)
                stops = [s._stop for s in active]
        if ended:
            return


def _finish(s: VehicleServer, n_vehicles: int) -> None:
    core = s.core
    # CPU this process used so far (a fleet's: all its vehicles'), for the cost per vehicle.
    s.log.log(
        "/vehicle/process",
        {"t_vehicle_s": core.t_sim_s, "cpu_s": time.process_time(), "vehicles": n_vehicles},
        publish_time_ns=int(core.t_sim_s * 1e9),
    )
    if core.step_index and not core.rate_due(core.step_index, core.cfg.truth_log_rate_hz):
        # The state the run ended in (on the ground after an onboard landing, say), not
        # the last one the truth rate happened to fall on.
        core.log_truth(core.truth_snapshot())
    core.log_counters(link_counts(s.ep))
    s.log.close()


def serve(server: Any, max_sim_s: float | None = None) -> None:
    """Run a runner (VehicleServer or LockstepVehicle) until SIGINT/SIGTERM; the log is closed
    cleanly on either. SIGUSR1: the edge is gone."""

    def _on_signal(signum: int, _frame: object) -> None:
        server.stop()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGUSR1, lambda _signum, _frame: server.edge_gone.set())
    server.run(max_sim_s=max_sim_s)
    armed = server.armed if isinstance(server, VehicleFleet) else server.core.armed
    if server.edge_gone.is_set() and not armed and not server.stopped:
        # `edgempc fly` waits for this line's process to end; the line says why it did.
        print(
            f"vehicle: disarmed at t={server.core.t_sim_s:.3f} s (vehicle clock) with the edge "
            "gone: exiting",
            file=sys.stderr,
            flush=True,
        )
