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

from edge_controller.clock_sync import ClockSync
from edge_controller.estimator import DelayedStateEstimator
from edge_controller.handshake import EdgeError, Handshake
from edge_controller.measurement import VehicleInbox
from edge_controller.missions import Mission, MissionConfig
from edge_controller.mpc import Mpc
from edge_controller.mpc_problem import MpcSettings
from edge_controller.schedulers import Flight, LockstepScheduler, RealtimeScheduler, StepRunner
from edge_controller.settings import ControllerConfig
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
        self.progress = progress or (lambda text: print(text, file=sys.stderr, flush=True))
        self.clock = clock
        self.result = EdgeResult(False, "not started", mission_cut_s=cut_s)
        self._stop = threading.Event()
        mpc_settings = cfg.mpc
        if lockstep_delays_s is not None:
            # Sim time waits for the solver, so a slow solve is not late: and a deadline on
            # wall time would make a run depend on the machine's load, not only on its seed.
            mpc_settings = dataclasses.replace(mpc_settings, deadline_s=None)
        elif mpc_settings.deadline_s is None:
            mpc_settings = dataclasses.replace(mpc_settings, deadline_s=1.0 / cfg.rate_hz)
        self.control = build_control(cfg, mpc_settings)
        self.mpc, self.estimator = self.control.mpc, self.control.estimator
        self.sync = ClockSync()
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
            clock,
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

    def run(self) -> EdgeResult:
        try:
            self._fly()
        except EdgeError as exc:
            self.result.reason = str(exc)
            self.progress(f"edge: {exc}")
        finally:
            self.telemetry.flush_states()
            self.log.log(
                "/edge/result",
                dataclasses.asdict(self.result)
                | {"mpc_misses": self.mpc.misses, "mpc_failures": self.mpc.failures}
                | {"mpc_prepared_used": self.mpc.prepared_used}
                | self._link_counters(),
                publish_time_ns=self.clock(),
            )
        return self.result

    def _fly(self) -> None:
        self.progress(f"edge: warming up the {self.cfg.mpc.solver} NMPC (N={self.cfg.mpc.horizon})")
        self.mpc.warmup()
        self.progress("edge: waiting for the vehicle's HEARTBEAT")
        self.handshake.connect()
        state_schedule = self.cfg.schedule == "state" and self.lockstep_delays_s is None
        if state_schedule:
            self.handshake.request_state_stream(self.cfg.rate_hz)
        self.handshake.arm_and_offboard()
        self.progress("edge: armed; taking off")
        # Take-off from the latest full state: the mission's start and its t0.
        here = self.inbox.measurement or self._first_measurement()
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
        # Lockstep steps on each state the vehicle sends whatever the schedule: the vehicle sends
        # one per period and waits for its answer, so no state waits for a tick there.
        if self.lockstep_delays_s is not None:
            self.result.schedule = "state"
            scheduler = LockstepScheduler(self.runner, self.lockstep_delays_s, self._stop)
        else:
            kind = StateScheduler if state_schedule else RealtimeScheduler
            self.result.schedule = self.cfg.schedule
            scheduler = kind(self.runner, self.handshake, self.sync, self._stop)
        landed = scheduler.run()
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
