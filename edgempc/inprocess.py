"""Lockstep in one process: the vehicle's lockstep runner and the edge take turns over an
in-memory link, every message through the real MAVLink codec both ways (signed when a key is
given). No socket, no child process, no thread doing the work, no wait slept.

The edge drives: `EdgeNode.run`, its handshake and `LockstepScheduler`, exactly as in their own
process. Where one of its waits would block, its link (`TurnLink`) gives the vehicle its turn
instead (`LockstepVehicle.turn`): the vehicle takes what the edge sent (the command), runs the
next control period and sends its state, which the wait then returns. A wait that still finds
nothing has timed out, as both sides are idle (pre-flight, between the handshake's requests):
its time is added to the shared clock (`SkipClock`) rather than slept. The logs are written on
this thread at the vehicle's turn, behind their queues as always; each side writes its own
(vehicle.mcap, edge.mcap) with the metadata its own process writes, so a run folder is the same.

Clocks: both sides' `clock()` and every receive stamp are `SkipClock`: CLOCK_MONOTONIC ns plus
the waits skipped so far; the vehicle clock is sim time, as in two processes.
"""

from __future__ import annotations

import logging
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from edge_controller.node import EdgeNode, EdgeResult
from edgempc.edge_cmd import _open_bus, edge_metadata, edge_signing, lockstep_delays_s
from edgempc.exit_codes import EXIT_FLIGHT
from edgempc.heap import freeze_heap
from edgempc.run_settings import RunSettings
from edgempc.vehicle_cmd import lockstep_vehicle, vehicle_metadata, vehicle_signing
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.link import Datagram, MemoryLink
from runlog.writer import McapLog, NullLog

CONNECT = "inprocess"  # the `connect` both logs' run metadata name


class SkipClock:
    """CLOCK_MONOTONIC ns plus the waits skipped (a wait that would block in one process has
    nothing to wait for)."""

    def __init__(self) -> None:
        self.skipped_ns = 0

    def __call__(self) -> int:
        return time.monotonic_ns() + self.skipped_ns

    def skip(self, seconds: float) -> None:
        self.skipped_ns += int(seconds * 1e9)


class TurnLink(MemoryLink):
    """The edge's end of the in-memory link: a `recv` that finds nothing gives the peer its
    turn first; if that brings nothing either, the wait has timed out (see the module doc)."""

    runs_peer = True  # MavEndpoint.poll: nothing to spin for

    def __init__(self, clock: SkipClock, peer_turn: Callable[[], None]) -> None:
        super().__init__(clock)
        self.peer_turn = peer_turn

    def recv(self, timeout_s: float) -> list[Datagram]:
        if not self._inbox:
            self.peer_turn()
            if not self._inbox and timeout_s > 0:
                self.clock.skip(timeout_s)
        return super().recv(0.0)


@dataclass
class InProcessFlight:
    result: EdgeResult
    code: int  # 0: mission complete; EXIT_FLIGHT otherwise
    log_errors: list[str] = field(default_factory=list)  # "vehicle.mcap: disk full", ...
    vehicle_log_error: str | None = None  # vehicle.log could not be written: why


class _VehicleLines(logging.FileHandler):
    """The vehicle's log lines into vehicle.log, as its own process's stderr is in two; a file
    that cannot be written (a full disk) is noted, never raised or traced."""

    def __init__(self, path: Path) -> None:
        self.error: str | None = None
        super().__init__(path, mode="w", delay=True)
        self.setFormatter(logging.Formatter("%(name)s: %(message)s"))

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: N802 (logging's name)
        self.error = self.error or "write error"


def fly_in_process(
    settings: RunSettings,
    out: Path | None,
    settings_file: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
    after_edge_s: float = 120.0,
    foxglove_port: int | None = None,
) -> InProcessFlight:
    """Fly `settings` (lockstep) in this process; logs into `out` (None: no logs). Once the
    edge is done the vehicle runs on alone, at most `after_edge_s` of sim time: an edge that
    gave up mid-air leaves it to its failsafe (hold, land, disarm)."""
    ctrl, vcfg = settings.controller, settings.vehicle
    clock = SkipClock()
    logs: list[McapLog] = []

    def vehicle_turn() -> None:
        vehicle.turn(vehicle_ep.poll(0.0))
        for log in logs:  # written here: no writer thread competes for the interpreter
            while log.write_some():
                pass

    vehicle_link = MemoryLink(clock)
    edge_link = TurnLink(clock, vehicle_turn)
    vehicle_link.peer_link, edge_link.peer_link = edge_link, vehicle_link
    vehicle_ep = MavEndpoint(
        vehicle_link, vcfg.system_id, vcfg.component_id, vehicle_signing(settings)
    )
    edge_ep = MavEndpoint(edge_link, ctrl.system_id, ctrl.component_id, edge_signing(settings))
    metadata = edge_metadata(settings, CONNECT, settings_file)
    vehicle_log = edge_log = None
    if out is not None:
        vehicle_log = McapLog(
            out / "vehicle.mcap", vehicle_metadata(settings, CONNECT, settings_file)
        )
        edge_log = McapLog(out / "edge.mcap", metadata)
        logs += [vehicle_log, edge_log]
    if foxglove_port is not None:  # one server for both logs' live topics
        from edgempc.foxglove_live import LiveLog, LiveServer

        live = LiveServer(foxglove_port)
        print(f"foxglove: serving live on ws://127.0.0.1:{live.port}", file=sys.stderr)
        vehicle_log, edge_log = LiveLog(vehicle_log, live), LiveLog(edge_log, live)
    vehicle = lockstep_vehicle(settings, vehicle_ep, vehicle_log, clock)
    bus = _open_bus(settings)
    node = EdgeNode(
        ctrl, settings.mission, edge_ep, edge_log,
        cut_s=settings.duration_cut_s, progress=progress, bus=bus, bus_metadata=metadata,
        lockstep_delays_s=lockstep_delays_s(settings), clock=clock,
    )  # fmt: skip
    for ep in (vehicle_ep, edge_ep):
        ep.on_wait = ep.on_spin = None  # nobody waits: vehicle_turn writes the logs
    lines = _VehicleLines(out / "vehicle.log") if out is not None else None
    vlogger = logging.getLogger("edgempc.vehicle")
    if lines is not None:
        vlogger.addHandler(lines)
        vlogger.propagate = False  # on fly's stderr only what its own process would show

    def on_signal(_signum: int, _frame: object) -> None:
        node.stop()
        vehicle.stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    freeze_heap()
    try:
        vehicle.start()
        result = node.run()
        vehicle.edge_gone.set()
        vehicle.turn(vehicle_ep.poll(0.0), max_sim_s=vehicle.t_sim_s + after_edge_s)
        vehicle.finish()
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        if bus is not None:
            bus.close()
        for log in (edge_log, vehicle_log):  # closing twice is safe
            (log or NullLog()).close()
        if lines is not None:
            vlogger.removeHandler(lines)
            vlogger.propagate = True
            lines.close()
        vehicle_ep.close()
        edge_ep.close()
    code = 0 if result.completed else EXIT_FLIGHT
    if vehicle.core.armed and not vehicle.stopped:
        code = EXIT_FLIGHT  # left in the air: not landed within after_edge_s
    errors = [f"{log.path.name}: {log.error}" for log in logs if log.error]
    return InProcessFlight(result, code, errors, lines.error if lines is not None else None)
