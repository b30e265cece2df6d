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
"""

from __future__ import annotations

import signal
import sys
import time
from typing import Any

from failsafe.monitor import FailsafeConfig
from mavlink_bridge.endpoint import MavEndpoint
from runlog.writer import McapLog, NullLog
from vehicle_sim.core import StepOutput, VehicleCore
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
        core = self.core
        period_ns = int(round(core.dt_s * 1e9))
        max_behind_ns = int(core.cfg.max_catchup_s * 1e9)
        self.boot_ns = time.monotonic_ns()
        next_tick_ns = self.boot_ns + period_ns
        self._hb_period_ns = int(round(1e9 / core.cfg.heartbeat_rate_hz))
        self._next_hb_ns = self.boot_ns + self._hb_period_ns
        self._log_clock("boot")
        self.ep.send(core.beat())
        while not self.done():
            now = self._heartbeat_if_due()
            wait_s = (min(next_tick_ns, self._next_hb_ns) - now) / 1e9
            for inbound in self.ep.poll(max(0.0, wait_s)):
                self._send(core.handle(self.to_vehicle_s(inbound.t_rx_ns), inbound))
                self._heartbeat_if_due()  # a flood of requests must not delay it
            now = time.monotonic_ns()
            if now < next_tick_ns:
                continue
            if now - next_tick_ns > max_behind_ns:
                # Too far behind: let sim time slip rather than burst (the clock mapping moves).
                core.counters.overruns += 1
                slip = now - next_tick_ns
                self.boot_ns += slip
                next_tick_ns += slip
                self._log_clock("slip")
            busy_start = time.monotonic_ns()
            out = core.step()
            self._send(out)
            if out.counters_due:
                core.log_counters(link_counts(self.ep))
            core.busy_ns += time.monotonic_ns() - busy_start
            next_tick_ns += period_ns
            if max_sim_s is not None and core.t_sim_s >= max_sim_s:
                break
        if core.step_index and not core.rate_due(core.step_index, core.cfg.truth_log_rate_hz):
            # The state the run ended in (on the ground after an onboard landing, say), not
            # the last one the truth rate happened to fall on.
            core.log_truth(core.truth_snapshot())
        core.log_counters(link_counts(self.ep))
        self.log.close()

    def _send(self, out: StepOutput) -> None:
        t_send_ns = time.monotonic_ns()
        if out.state_stamp_ms is not None:
            # A tick's telemetry in one datagram, as PX4 fills one per cycle: the edge wakes
            # once for the state's position and attitude, not once for each.
            self.ep.send_many(out.messages)
            self._log_state_sent(out.state_stamp_ms, t_send_ns)
            return
        for msg in out.messages:
            self.ep.send(msg)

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
            self.ep.send(self.core.beat())
            self._next_hb_ns += self._hb_period_ns
            if self._next_hb_ns <= now:
                self._next_hb_ns = now + self._hb_period_ns
        return now


def serve(server: Any, max_sim_s: float | None = None) -> None:
    """Run a runner (VehicleServer or LockstepVehicle) until SIGINT/SIGTERM; the log is closed
    cleanly on either. SIGUSR1: the edge is gone."""

    def _on_signal(signum: int, _frame: object) -> None:
        server.stop()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGUSR1, lambda _signum, _frame: server.edge_gone.set())
    server.run(max_sim_s=max_sim_s)
    if server.edge_gone.is_set() and not server.core.armed and not server.stopped:
        # `edgempc fly` waits for this line's process to end; the line says why it did.
        print(
            f"vehicle: disarmed at t={server.core.t_sim_s:.3f} s (vehicle clock) with the edge "
            "gone: exiting",
            file=sys.stderr,
            flush=True,
        )
