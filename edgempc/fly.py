"""`edgempc fly`: the embedded default. Both processes on loopback, real UDP, real time, a report.

The vehicle and the edge run as two child processes, exactly as `edgempc vehicle` and
`edgempc edge` would on two hosts; this module only starts them, waits, stops them and reports.
In lockstep they take turns in this process instead (edgempc.inprocess) unless
`--lockstep-processes two` asks for the two children.

Exit codes (edgempc.exit_codes): 0 the mission flown and everything written; 3 the mission not
completed (the edge said why); 4 flown, but a log or a report file could not be written (the
disk full: a line says what was and was not written); 5 a child process died: the vehicle (the
edge is stopped at once) or the edge (the vehicle's failsafe lands it first); 130 Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from edgempc import cpus
from edgempc.child_argv import settings_child
from edgempc.exit_codes import EXIT_CONFIG, EXIT_FLIGHT, EXIT_OUTPUT, EXIT_PROCESS
from edgempc.run_settings import DEFAULT_MISSION, check_flyable, from_args, write_settings
from edgempc.runs import prepare_run_dir


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_run_dir(mission: str, horizon: int, rate_hz: float) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}_{Path(mission).stem}_N{horizon}_{rate_hz:g}hz"


def _stop(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def fly(args: argparse.Namespace) -> int:
    # Resolve and check everything here, once: a typo fails before any process starts, and
    # the children fly exactly this (by file), resolving nothing themselves.
    settings = from_args(args)
    check_flyable(settings, args.failsafe_config)
    ctrl = settings.controller
    run_dir = (
        Path(args.out)
        if args.out
        else default_run_dir(args.mission or DEFAULT_MISSION, ctrl.mpc.horizon, ctrl.rate_hz)
    )
    prepare_run_dir(run_dir, force=args.force)  # last: it clears an old run of ours
    settings_file = write_settings(settings, run_dir)
    if settings.lockstep.enabled and settings.lockstep.processes == "one":
        flight = _fly_in_process(settings, run_dir, settings_file, args.foxglove)
        return _report(run_dir, flight)
    port = args.port or free_udp_port()
    edge_cpu, vehicle_cpu = cpus.pair(args.cpus)
    priority = getattr(args, "priority", None)
    edge_cmd = settings_child(
        "edge", settings_file, f"udpin:127.0.0.1:{port}", run_dir, edge_cpu, priority
    )
    vehicle_cmd = settings_child(
        "vehicle", settings_file, f"udpout:127.0.0.1:{port}", run_dir, vehicle_cpu, priority
    )
    if args.foxglove is not None:  # one server each; the vehicle's next to the edge's
        edge_cmd += ["--foxglove", str(args.foxglove)]
        vehicle_cmd += ["--foxglove", str(args.foxglove + 1 if args.foxglove else 0)]

    print(f"edgempc fly: run folder {run_dir} (UDP port {port})", file=sys.stderr, flush=True)
    landing_bound_s = _failsafe_landing_bound_s(
        settings.failsafe, settings.vehicle, settings.mission
    )
    flight = _fly_children(edge_cmd, vehicle_cmd, port, run_dir, landing_bound_s)
    return _report(run_dir, flight)


# ---- the two children ---------------------------------------------------------------------
# Times in fly's messages ("at t=12.3 s") are fly's CLOCK_MONOTONIC since it started the edge.


@dataclass
class _Flight:
    code: int  # the flight's exit code, before the logs and the report are looked at
    vehicle_tee: _VehicleStderr | _Noted
    edge_rc: int | None = None


@dataclass
class _Noted:
    """What the report needs of the vehicle's stderr, from a flight in this process."""

    file_error: str | None  # vehicle.log could not be written: why
    log_lines: list[str]  # what the logs' writers said ("vehicle.mcap: disk full")


def _fly_in_process(
    settings, run_dir: Path, settings_file: Path, foxglove_port: int | None = None
) -> _Flight:
    """Lockstep in this process (edgempc.inprocess): no child, no socket."""
    from edgempc.inprocess import fly_in_process

    print(f"edgempc fly: run folder {run_dir} (lockstep in one process)", file=sys.stderr)
    bound_s = _failsafe_landing_bound_s(settings.failsafe, settings.vehicle, settings.mission)
    try:
        flight = fly_in_process(
            settings, run_dir, settings_file, after_edge_s=bound_s, foxglove_port=foxglove_port
        )
    except KeyboardInterrupt:
        return _Flight(130, _Noted(None, []))
    code = 0 if flight.result.completed else EXIT_FLIGHT
    return _Flight(flight.code, _Noted(flight.vehicle_log_error, flight.log_errors), code)


def _failsafe_landing_bound_s(fs_cfg, vcfg, mission_cfg) -> float:
    """How long the vehicle's failsafe may take, once the edge has gone, to hold, land and
    disarm: the take-over after link_timeout_s, the edge's last plan ridden through (at most
    ride_through_max_s), LAND after hold_timeout_s, then a descent from the mission's highest
    point at the hold controller's speeds, and a margin (a loaded CI)."""
    from edge_controller.missions import Mission

    m = Mission(mission_cfg, np.zeros(3))
    z = m.reference(np.linspace(0.0, m.t_land_end_s, 2000))[0][:, 2]
    height_m = float(np.max(z)) + 0.5
    hold = vcfg.hold
    descent_s = height_m / hold.land_speed_mps + hold.land_slow_height_m / hold.land_slow_speed_mps
    ride_s = min(fs_cfg.ride_through_max_s, fs_cfg.plan_length_s + fs_cfg.link_timeout_s)
    return fs_cfg.link_timeout_s + ride_s + fs_cfg.hold_timeout_s + descent_s + 5.0


class _VehicleStderr(threading.Thread):
    """The vehicle's stderr, line by line, into vehicle.log. Lines about its log (disk full)
    are shown on our stderr too; failsafe transitions are kept for fly's own messages. A
    vehicle.log that cannot be written (the same full disk) is noted, and reading goes on, so
    the vehicle never blocks on a full pipe."""

    def __init__(self, pipe, path: Path) -> None:
        super().__init__(name="vehicle-stderr", daemon=True)
        self.pipe, self.path = pipe, path
        self.file_error: str | None = None
        self.failsafe: list[str] = []  # "EDGE->HOLD", ...
        self.log_lines: list[str] = []  # what the vehicle's log writer said

    def run(self) -> None:
        fh = None
        try:
            fh = self.path.open("w")
        except OSError as exc:
            self.file_error = exc.strerror or str(exc)
        for raw in iter(self.pipe.readline, b""):
            line = raw.decode(errors="replace")
            if fh is not None:
                try:
                    fh.write(line)
                    fh.flush()
                except OSError as exc:
                    self.file_error = exc.strerror or str(exc)
                    with contextlib.suppress(OSError):
                        fh.close()
                    fh = None
            if line.startswith("vehicle.mcap:"):
                self.log_lines.append(line.strip())
                with contextlib.suppress(OSError, ValueError):
                    print(line, end="", file=sys.stderr, flush=True)
            m = re.search(r" failsafe (\w+->\w+):", line)
            if m:
                self.failsafe.append(m.group(1))
        if fh is not None:
            with contextlib.suppress(OSError):
                fh.close()


def _udp_port_bound(port: int) -> bool | None:
    """Whether some socket on this host is bound to UDP `port` (Linux /proc); None: unknown."""
    try:
        table = Path("/proc/net/udp").read_text()
    except OSError:
        return None
    suffix = f":{port:04X}"
    return any(line.split()[1].endswith(suffix) for line in table.splitlines()[1:] if line.strip())


def _wait_for_bind(port: int, edge: subprocess.Popen, timeout_s: float = 60.0) -> None:
    """Until the edge has bound its port, so that the vehicle's first heartbeat is not lost to
    a closed one (it would only cost a heartbeat period). Without /proc: a short pause."""
    end = time.monotonic() + timeout_s
    while edge.poll() is None and time.monotonic() < end:
        bound = _udp_port_bound(port)
        if bound is None:
            time.sleep(0.3)
            return
        if bound:
            return
        time.sleep(0.01)


def _wait_any(procs: dict[str, subprocess.Popen], timeout_s: float | None) -> str | None:
    """The name of the first of `procs` to exit (at once if one has), None after timeout_s.
    Sleeps on the processes' pidfds; where there are none, polls every 20 ms."""
    end = None if timeout_s is None else time.monotonic() + timeout_s
    fds: list[int] = []
    try:
        for proc in procs.values():
            with contextlib.suppress(AttributeError, OSError):
                fds.append(os.pidfd_open(proc.pid))
        while True:
            for name, proc in procs.items():
                if proc.poll() is not None:
                    return name
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                return None
            if len(fds) < len(procs):
                left = 0.02 if left is None else min(left, 0.02)
            select.select(fds, [], [], left)
    finally:
        for fd in fds:
            os.close(fd)


def _rc_text(rc: int) -> str:
    if rc < 0:
        with contextlib.suppress(ValueError):
            return f"code {rc} ({signal.Signals(-rc).name})"
    return f"code {rc}"


def _fly_children(
    edge_cmd: list[str],
    vehicle_cmd: list[str],
    port: int,
    run_dir: Path,
    landing_bound_s: float,
) -> _Flight:
    """Start the edge, then the vehicle; watch both until the flight is over.

    The edge ends first (normally): the vehicle is told the edge is gone (SIGUSR1) and exits
    by itself once disarmed; after a mission the edge disarmed it already, after an edge that
    died its failsafe holds, lands and disarms it first. The vehicle ends first: it died; the
    edge is stopped at once. Nothing here waits on a fixed time: on the processes' exits."""

    def say(text: str) -> None:
        print(f"edgempc fly: {text}", file=sys.stderr, flush=True)

    t_start = time.monotonic()
    edge = subprocess.Popen(edge_cmd)
    vehicle = None
    tee = _VehicleStderr(None, run_dir / "vehicle.log")  # replaced once the vehicle runs
    try:
        _wait_for_bind(port, edge)
        vehicle = subprocess.Popen(vehicle_cmd, stderr=subprocess.PIPE)
        tee = _VehicleStderr(vehicle.stderr, run_dir / "vehicle.log")
        tee.start()
        say(f"vehicle pid {vehicle.pid}, edge pid {edge.pid}")
        first = _wait_any({"edge": edge, "vehicle": vehicle}, None)
        t_s = time.monotonic() - t_start
        if first == "vehicle":
            say(
                f"the vehicle process exited with {_rc_text(vehicle.returncode)} at t={t_s:.1f} s;"
                " stopping the edge"
            )
            edge_rc = _stop(edge)
            say(f"the edge stopped with {_rc_text(edge_rc)}")
            code = EXIT_PROCESS
        else:
            code = _after_the_edge(edge.returncode, t_start, vehicle, tee, landing_bound_s, say)
    except KeyboardInterrupt:
        _stop(edge)
        if vehicle is not None:
            _stop(vehicle)
        code = 130
    if tee.is_alive():
        tee.join(5.0)  # the pipe closes with the process: then all it said is in
    return _Flight(code, tee, edge.returncode)


def _after_the_edge(
    edge_rc: int,
    t_start: float,
    vehicle: subprocess.Popen,
    tee: _VehicleStderr,
    landing_bound_s: float,
    say,
) -> int:
    """The edge has exited: the vehicle lands by itself (when it has to), then exits."""
    died = edge_rc not in (0, EXIT_CONFIG, EXIT_FLIGHT)  # its own errors, or a signal
    t_s = time.monotonic() - t_start
    if died:
        say(
            f"the edge process exited with {_rc_text(edge_rc)} at t={t_s:.1f} s; the vehicle is "
            f"left to its failsafe (hold, land, disarm: waiting up to {landing_bound_s:.0f} s)"
        )
    seen = len(tee.failsafe)  # the transitions from here on are the failsafe's answer
    # Worth waiting for: an edge that died, or a failsafe that holds or lands the vehicle. An
    # edge that ended on purpose left it disarmed (it exits at once) or to a ground station.
    last = tee.failsafe[-1].split("->")[-1] if tee.failsafe else ""
    landing = died or last in ("RIDE_THROUGH", "HOLD", "LAND", "LANDED")
    with contextlib.suppress(ProcessLookupError):
        vehicle.send_signal(signal.SIGUSR1)
    if _wait_any({"vehicle": vehicle}, landing_bound_s if landing else 2.0) is None and not landing:
        _stop(vehicle)  # flying under a ground station's command: the simulation ends here
        return edge_rc
    if vehicle.returncode is None:
        say(
            f"the vehicle did not land and disarm within {landing_bound_s:.0f} s of the edge's "
            "end: stopping it"
        )
        _stop(vehicle)
        return EXIT_PROCESS if died else EXIT_FLIGHT
    t_v = time.monotonic() - t_start
    if vehicle.returncode != 0:
        say(f"the vehicle process exited with {_rc_text(vehicle.returncode)} after the edge")
        return EXIT_PROCESS
    if died:
        chain = ", ".join(tee.failsafe[seen:]) or "no failsafe transition seen"
        say(f"the vehicle's failsafe landed and disarmed it ({chain}); it exited at t={t_v:.1f} s")
        return EXIT_PROCESS
    return edge_rc


# ---- the report ---------------------------------------------------------------------------
def _report(run_dir: Path, flight: _Flight) -> int:
    """The report from what the logs hold, and one line on whatever could not be written."""
    from edgempc.report import ReportWriteError, write_report
    from runlog.reader import LogError

    tee = flight.vehicle_tee
    not_written: dict[str, str] = {}
    if tee.file_error is not None:
        not_written["vehicle.log"] = tee.file_error
    summary = None
    written: list[str] = []
    try:
        summary = write_report(run_dir)
        written = ["summary.json", "report.md"]
    except ReportWriteError as exc:
        summary, written = exc.summary, exc.written
        not_written |= exc.failed
    except LogError as exc:
        print(f"edgempc fly: no report: {exc} (see {run_dir / 'vehicle.log'})", file=sys.stderr)
        not_written["report"] = "the logs could not be read"
    cut: list[str] = []
    if summary is not None:
        t = summary.get("tracking", {})
        completed = str(summary["completed"])
        if not summary["completed"] and flight.edge_rc == 0 and summary["logs_truncated"]["edge"]:
            completed = "True (the edge's exit code; its log was cut before its result)"
        print(
            f"edgempc fly: {summary['mission']} completed={completed} "
            f"rms={t.get('rms_m', float('nan')):.3f} m max={t.get('max_m', float('nan')):.3f} m "
            f"solve p50={summary['solve_ms']['p50']:.2f} ms "
            f"p99={summary['solve_ms']['p99']:.2f} ms",
            file=sys.stderr,
        )
        cut = [f"{k}.mcap" for k, v in summary.get("logs_truncated", {}).items() if v]
    disk_full = any("disk full" in line for line in tee.log_lines) or any(
        "No space left" in why for why in not_written.values()
    )
    if disk_full or not_written or (cut and flight.code == 0):
        what = "the disk is full" if disk_full else "some output is incomplete"
        parts = [f"logs cut short: {', '.join(cut)}"] if cut else []
        if written:
            parts.append(f"written: {', '.join(written)}")
        if not_written:
            why = "; ".join(sorted(set(not_written.values())))
            parts.append(f"not written: {', '.join(not_written)} ({why})")
        print(f"edgempc fly: {run_dir}: {what}; " + "; ".join(parts), file=sys.stderr)
        if flight.code == 0:
            return EXIT_OUTPUT
    if summary is not None and "report.md" in written:
        print(f"report: {run_dir / 'report.md'}")
    return flight.code
