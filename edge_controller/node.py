"""The edge controller process: mission runner + NMPC behind a MAVLink endpoint.

`EdgeNode` composes the parts: the inbox (what the vehicle sends), the handshake (arm, offboard,
disarm), the pure control step, a scheduler that decides when to step (real time or lockstep)
and the telemetry sink (MCAP log and bus). Logging is a queue put; nothing on the control path
waits on the disk or the bus.

Clocks: `*_ns` without a prefix are this process's CLOCK_MONOTONIC; `t_vehicle_s` and
`time_boot_ms` are the vehicle's clock. Mission time is `t_vehicle_s - t0_vehicle_s`, so the
report can rebuild the reference from the vehicle's own log.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from edge_controller.clock_sync import ClockSync
from edge_controller.estimator import DelayedStateEstimator
from edge_controller.handshake import EdgeError, Handshake
from edge_controller.live_line import LiveLine
from edge_controller.measurement import VehicleInbox
from edge_controller.missions import Mission, MissionConfig
from edge_controller.mpc import Mpc
from edge_controller.mpc_problem import MpcSettings
from edge_controller.schedulers import Flight, LockstepScheduler, RealtimeScheduler, StepRunner
from edge_controller.settings import ControllerConfig
from edge_controller.standby import TakeOver
from edge_controller.state_scheduler import StateScheduler
from edge_controller.step import ControlStep
from edge_controller.telemetry import Telemetry
from mavlink_bridge.endpoint import MavEndpoint
from runlog.writer import McapLog, NullLog

__all__ = ["EdgeError", "EdgeNode", "EdgeResult"]

log = logging.getLogger("edgempc.edge")


@dataclass
class EdgeResult:
    completed: bool  # the whole mission flown, landed and disarmed
    reason: str
    commands_sent: int = 0
    stale_skips: int = 0  # periods with no fresh state: nothing sent, the vehicle holds
    overruns: int = 0  # periods that started late by more than one period
    fallback_steps: int = 0  # state schedule: steps on a fallback tick (no state in time)
    # One edge flying K vehicles: commands sent more than a period after their state arrived.
    deadline_misses: int = 0
    # ... and the share of its loop's time, from the first vehicle stepped to the last, not spent
    # waiting for input (1.0: the loop never waits, the edge is at its capacity).
    loop_busy: float | None = None
    schedule: str = "tick"  # what stepped: "state" (lockstep too: one step per state) | "tick"
    t0_vehicle_s: float | None = None
    mission_cut_s: float | None = None


def build_control(cfg: ControllerConfig, mpc_settings: MpcSettings) -> ControlStep:
    """The control step of these settings: its MPC and its estimator, with the disturbance
    states when the settings fly offset-free."""
    mpc = Mpc(cfg.model, mpc_settings, cfg.offset_free)
    disturbance = cfg.disturbance if cfg.offset_free else None
    return ControlStep(cfg, mpc, DelayedStateEstimator(cfg.model, cfg.estimator, disturbance))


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
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.cfg, self.mission_cfg, self.ep, self.cut_s = cfg, mission_cfg, endpoint, cut_s
        self.log = run_log or NullLog()
        # Lockstep: the (d1, d2, d_down) the vehicle simulates, in seconds; None = real time.
        self.lockstep_delays_s = lockstep_delays_s
        say = progress or (lambda text: print(text, file=sys.stderr, flush=True))
        self.live = LiveLine()  # the progress line during the trajectory (on a terminal)

        def show(text: str) -> None:  # a message clears the live line, which redraws below it
            self.live.clear()
            say(text)

        self.progress = show
        self.clock = clock
        self.result = EdgeResult(False, "not started", mission_cut_s=cut_s)
        self._stop = threading.Event()
        self._warm = False
        mpc_settings = cfg.mpc
        if lockstep_delays_s is not None:
            # Sim time waits for the solver, so a slow solve is not late: and a deadline on
            # wall time would make a run depend on the machine's load, not only on its seed.
            mpc_settings = dataclasses.replace(mpc_settings, deadline_s=None)
        elif mpc_settings.deadline_s is None:
            mpc_settings = dataclasses.replace(mpc_settings, deadline_s=1.0 / cfg.rate_hz)
        self.control = build_control(cfg, mpc_settings)
        self.mpc, self.estimator = self.control.mpc, self.control.estimator
        # Lockstep's clocks are simulated (no wall clock, no SYSTEM_TIME): TIMESYNC there.
        lockstep = lockstep_delays_s is not None
        self.sync = ClockSync(source="timesync" if lockstep else cfg.clock_source)
        self.telemetry = Telemetry(self.log, bus, bus_metadata)
        self.inbox = VehicleInbox(
            endpoint, cfg.target_system, self.sync, self.telemetry, self.control.observe,
            self.progress, clock,
        )  # fmt: skip
        self.handshake = Handshake(
            cfg, endpoint, self.inbox, self.sync, self._stop, lockstep_delays_s is not None,
            self.progress, clock,
        )  # fmt: skip
        self.runner = StepRunner(
            cfg, endpoint, self.inbox, self.control, self.telemetry, self.result, self.progress,
            clock, self.live,
        )  # fmt: skip
        # The log is written while we wait (on our own thread while we spin), after any
        # preparation left for the wait (see LockstepScheduler.prepare).
        self.ep.on_wait, self.ep.on_spin = self.log.set_idle, self._on_spin

    def stop(self) -> None:
        self._stop.set()

    def _on_spin(self) -> bool:
        """Work for a spinning wait, a piece at a time: preparation first, then the log."""
        tasks = self.runner.idle_tasks
        if tasks:
            tasks.pop(0)()
            return True
        return self.log.write_some()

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

    def warmup(self) -> None:
        """The solver's first solves, once (a standby does it before it may be needed)."""
        if not self._warm:
            self.progress(
                f"edge: warming up the {self.cfg.mpc.solver} NMPC (N={self.cfg.mpc.horizon})"
            )
            self.mpc.warmup()
            self._warm = True

    def run(self, takeover: TakeOver | None = None) -> EdgeResult:
        """Fly the mission from the ground, or with `takeover` the flight another edge began."""
        try:
            self.guarded(self._fly if takeover is None else lambda: self._take_over(takeover))
        finally:
            self.write_result()
        return self.result

    def guarded(self, part: Callable[[], object]) -> bool:
        """Run a part of the flight; an EdgeError ends the flight with its words as the
        reason. False if it did."""
        try:
            part()
        except EdgeError as exc:
            self.result.reason = str(exc)
            self.progress(f"edge: {exc}")
            return False
        return True

    def write_result(self) -> None:
        self.telemetry.flush_states()
        self.log.log(
            "/edge/result",
            dataclasses.asdict(self.result)
            | {"mpc_misses": self.mpc.misses, "mpc_failures": self.mpc.failures}
            | {
                "mpc_prepared_used": self.mpc.prepared_used,
                "mpc_riccati_used": self.mpc.riccati_used,
            }
            # CPU this process used so far, all its threads (a fleet's: all its vehicles').
            | {"process_cpu_s": time.process_time()}
            | self._link_counters(),
            publish_time_ns=self.clock(),
        )

    def _fly(self) -> None:
        self.warmup()
        self.take_off()
        self.conclude(self.scheduler().run())

    @property
    def state_schedule(self) -> bool:
        """Real time on the state schedule (lockstep steps on each state anyway)."""
        return self.cfg.schedule == "state" and self.lockstep_delays_s is None

    def scheduler(self):
        """The scheduler that steps this flight (after take_off)."""
        # Lockstep steps on each state the vehicle sends whatever the schedule: the vehicle sends
        # one per period and waits for its answer, so no state waits for a tick there.
        if self.lockstep_delays_s is not None:
            self.result.schedule = "state"
            return LockstepScheduler(self.runner, self.lockstep_delays_s, self._stop)
        kind = StateScheduler if self.state_schedule else RealtimeScheduler
        self.result.schedule = self.cfg.schedule
        return kind(self.runner, self.handshake, self.sync, self._stop)

    def take_off(self) -> None:
        """Connect, arm, switch to offboard, and start the mission from where the vehicle is:
        after it the runner has its flight and a scheduler may step."""
        self.progress("edge: waiting for the vehicle's HEARTBEAT")
        self.handshake.connect()
        if self.state_schedule:
            self.handshake.request_state_stream(self.cfg.rate_hz)
        # In lockstep the vehicle's time stands still until it is armed: its state then is the
        # one before arming, whether or not its first period's state came in with the ACK.
        at_rest = self.inbox.measurement if self.lockstep_delays_s is not None else None
        self.handshake.arm_and_offboard()
        self.progress("edge: armed; taking off")
        # Take-off from the latest full state: the mission's start and its t0.
        here = at_rest or self.inbox.measurement or self._first_measurement()
        start_m = here.z[:3].copy()
        mission = Mission(self.mission_cfg, start_m, cut_s=self.cut_s)
        t0 = here.t_vehicle_s
        self.result.t0_vehicle_s = t0
        set_origin = getattr(self.ep.link, "set_origin", None)
        if set_origin is not None:  # fault injection: blackout windows count from take-off
            set_origin(self.clock())
        self.telemetry.start_event = {
            "event": "start",
            "t0_vehicle_s": t0,
            "start_m": start_m,
            "cut_s": self.cut_s,
            "t_traj_start_s": mission.t_traj_start_s,
            "t_traj_end_s": mission.t_traj_end_s,
            "t_land_end_s": mission.t_land_end_s,
        }
        self.telemetry.record("/edge/mission", self.telemetry.start_event, self.clock())
        self.runner.flight = Flight(mission, t0)

    def _take_over(self, t: TakeOver) -> None:
        """The flight another edge began, from where the vehicle is now: no arming and no
        OFFBOARD request (the vehicle is flying, holding since that edge went quiet); the
        mission and its t0 are that edge's, so it resumes at the vehicle's mission time."""
        self.warmup()
        self.progress("edge: taking over the flight: waiting for the vehicle")
        inbox = self.inbox

        def heard() -> bool:
            if t.yield_to():
                raise EdgeError(f"yielded: {t.yield_to()} flies the vehicle again")
            return inbox.pos is not None  # the vehicle took us as its peer: its states come

        self.handshake.connect(heard, sync_rounds=1)
        hb = inbox.heartbeat
        if hb is not None and not hb.armed:
            raise EdgeError("the vehicle is disarmed: no flight to take over")
        self.handshake.armed_ns = self.clock()  # from here a disarmed heartbeat is news
        mission, t0 = t.mission, t.t0_vehicle_s
        self.result.t0_vehicle_s = t0
        if t.last_u is not None:  # the first command goes on from the last one flown
            self.control.u_prev = np.asarray(t.last_u, dtype=float)
        now = self.clock()
        for event in t.events:  # the dead edge's start (and switch): the report's segments
            self.telemetry.record("/edge/mission", event, now)
        self.telemetry.start_event = t.events[0]
        here = inbox.pos.msg.time_boot_ms / 1000.0
        self.telemetry.record(
            "/edge/mission",
            {"event": "takeover", "t_takeover_vehicle_s": here, "t_mission_s": here - t0,
             "t0_vehicle_s": t0, "from_edges": sorted(t.from_edges)},
            now,
        )  # fmt: skip
        self.progress(f"edge: took the flight over at mission time {here - t0:.2f} s")
        self.runner.flight = Flight(mission, t0)
        self.conclude(self.scheduler().run())

    def conclude(self, landed: bool) -> None:
        """After the scheduler: disarm once landed, and say how the flight ended."""
        if self._stop.is_set():
            self.result.reason = "stopped by signal"
            return
        if not landed:
            if self.result.reason == "not started":
                self.result.reason = "did not land in time"
            return
        self.handshake.settle_and_disarm()
        self.result.completed = True
        self.result.reason = "mission complete"
        self.progress("edge: landed and disarmed")

    def _first_measurement(self):
        """Position and attitude are there, of different stamps: wait for a matching pair."""
        self.handshake.wait_for(
            "ATTITUDE of the position's stamp", lambda: self.inbox.measurement is not None, 3.0
        )
        return self.inbox.measurement
