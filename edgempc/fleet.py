"""A fleet on one edge host: K vehicles, one UDP port and one sysid per vehicle.

Vehicle i (1-based) runs with `system_id = i` and its edge with `target_system = i`, on the i-th
of K consecutive UDP ports on loopback (PX4's multi-vehicle convention). The settings are
resolved once; each vehicle flies its own copy of them (`run_settings.pair_settings`), written
into its run folder. Two ways to run it (`--fleet-processes`):
- `shared` (the default): one `edgempc edge --vehicles K` process serving all K and one
  `edgempc vehicle --vehicles K` process simulating them (edge_controller/fleet.py,
  vehicle_sim/realtime.py VehicleFleet);
- `pairs`: K pairs, each exactly what `edgempc fly` starts (an `edgempc edge` and an
  `edgempc vehicle` child process).
Layout of a fleet run:

    OUT/fleet.json                 the K summaries and the fleet's verdict
    OUT/settings.json, edge.log, vehicle.log   (shared) the fleet's two processes
    OUT/vehicle_<i>/settings.json  the run's settings with system_id = target_system = i
    OUT/vehicle_<i>/{vehicle,edge}.mcap, edge.log, vehicle.log, summary.json, report.md, ...

`fly_fleet` is the API; `fly_fleet_from_args` runs it from `edgempc fly`'s arguments, so the
command line only needs `--vehicles K` (see `add_fleet_arguments`).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from configs.loader import ConfigError
from edgempc import cpus
from edgempc.child_argv import settings_child
from edgempc.flag_types import flag
from edgempc.json_out import dumps
from edgempc.run_settings import (
    DEFAULT_MISSION,
    RunSettings,
    check_flyable,
    from_args,
    pair_settings,
    write_settings,
)

MAX_VEHICLES = 64
FLEET_PROCESSES = ("shared", "pairs")


# ---- processes --------------------------------------------------------------------------------
def free_consecutive_udp_ports(k: int, tries: int = 50) -> list[int]:
    """K consecutive free UDP ports on loopback (all held open together while choosing)."""
    import random

    for _ in range(tries):
        base = random.randrange(20000, 60000 - k)
        socks = []
        try:
            for port in range(base, base + k):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", port))
            return list(range(base, base + k))
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no {k} consecutive free UDP ports found on loopback")


def free_udp_ports(k: int) -> list[int]:
    """K distinct free UDP ports on loopback (all held open together while choosing)."""
    socks = []
    try:
        for _ in range(k):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _stop_all(procs: Iterable[subprocess.Popen], timeout_s: float = 10.0) -> None:
    """SIGINT every live process, then wait for all (SIGKILL what outlives `timeout_s`)."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGINT)
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _progress(msg: str, quiet: bool) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def fly_fleet(
    k: int,
    out: Path,
    settings: RunSettings,
    *,
    base_port: int = 0,
    timeout_s: float | None = None,
    quiet: bool = False,
    processes: str = "shared",
    tweak: Callable[[int, RunSettings], RunSettings] | None = None,
    cpu_mode: str = "pinned",
    priority: str | None = None,
) -> list[dict[str, Any]]:
    """Fly K vehicles at once from this host; the K summaries (vehicle i at index i - 1).

    Every summary is `edgempc.report.write_report`'s for OUT/vehicle_<i>, plus `vehicle` (the
    sysid), `port`, `run_dir` and `edge_rc`; a pair that left no logs gets
    `{"completed": False, "error": ...}`. `base_port` 0 picks free ports, else vehicle i uses
    `base_port + i - 1`. Vehicle i flies `pair_settings(settings, i)`, changed by `tweak(i, it)`
    if given (a test's fault on one vehicle), written to its run folder. `cpu_mode`: the edge
    processes on one CPU and the vehicle processes on another (`edgempc.cpus`), or shared;
    `priority`: the children's `--priority` (None: their default, edgempc/priority.py).
    Ctrl-C stops every
    child (edges first) and still reports. Writes OUT/fleet.json and prints the fleet table to
    stderr unless `quiet`.
    """
    if not 1 <= k <= MAX_VEHICLES:
        raise ValueError(f"k must be in [1, {MAX_VEHICLES}], got {k}")
    if processes not in FLEET_PROCESSES:
        raise ValueError(f"processes must be one of {FLEET_PROCESSES}, got {processes!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if base_port:
        ports = [base_port + i for i in range(k)]
    elif processes == "shared":
        ports = free_consecutive_udp_ports(k)
    else:
        ports = free_udp_ports(k)
    edge_cpu, vehicle_cpu = cpus.pair(cpu_mode)
    pairs = []
    for i in range(k):
        sysid = i + 1
        run_dir = out / f"vehicle_{sysid}"
        run_dir.mkdir(parents=True, exist_ok=True)
        mine = pair_settings(settings, sysid)
        path = write_settings(tweak(sysid, mine) if tweak else mine, run_dir)
        edge_cmd = settings_child(
            "edge", path, f"udpin:127.0.0.1:{ports[i]}", run_dir, edge_cpu, priority
        )
        veh_cmd = settings_child(
            "vehicle", path, f"udpout:127.0.0.1:{ports[i]}", run_dir, vehicle_cpu, priority
        )
        pairs.append((sysid, ports[i], run_dir, edge_cmd, veh_cmd))

    _progress(
        f"edgempc fleet: {k} vehicle(s) in {out}, UDP ports {', '.join(map(str, ports))}, "
        f"{'one edge and one vehicle process' if processes == 'shared' else 'a pair each'}",
        quiet,
    )
    if processes == "shared":
        path = write_settings(settings, out)
        edge_cmd = settings_child(
            "edge", path, f"udpin:127.0.0.1:{ports[0]}", out, edge_cpu, priority
        )
        veh_cmd = settings_child(
            "vehicle", path, f"udpout:127.0.0.1:{ports[0]}", out, vehicle_cpu, priority
        )
        edge_cmd += ["--vehicles", str(k)]
        veh_cmd += ["--vehicles", str(k)]
        pairs = [(0, ports[0], out, edge_cmd, veh_cmd)]  # one "pair": the two processes
    edges: list[subprocess.Popen] = []
    vehicles: list[subprocess.Popen] = []
    logs = []
    interrupted = False
    vehicle_died: dict[int, int] = {}
    t0 = time.monotonic()
    try:
        # The edges bind first so no vehicle's first heartbeat is lost to a closed port.
        for _sysid, _port, run_dir, edge_cmd, _ in pairs:
            fh = (run_dir / "edge.log").open("w")
            logs.append(fh)
            edges.append(subprocess.Popen(edge_cmd, stdout=fh, stderr=subprocess.STDOUT))
        time.sleep(0.3 + 0.1 * k)  # K CasADi imports compete for the CPU before binding
        for _sysid, _port, run_dir, _, veh_cmd in pairs:
            fh = (run_dir / "vehicle.log").open("w")
            logs.append(fh)
            vehicles.append(subprocess.Popen(veh_cmd, stdout=fh, stderr=subprocess.STDOUT))
        # Wait for every edge. A vehicle that dies while its edge flies (a crash, a bad
        # config) stops that edge at once rather than after its heartbeat timeout.
        while any(e.poll() is None for e in edges):
            if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                _progress("edgempc fleet: timeout, stopping the fleet", quiet)
                break
            for (sysid, *_), e, v in zip(pairs, edges, vehicles, strict=True):
                if e.poll() is None and v.poll() is not None and sysid not in vehicle_died:
                    vehicle_died[sysid] = v.returncode
                    _progress(f"edgempc fleet: vehicle {sysid} exited ({v.returncode})", quiet)
                    _stop_all([e])
            time.sleep(0.2)
    except KeyboardInterrupt:
        interrupted = True
        _progress("edgempc fleet: interrupted, stopping the fleet", quiet)
    finally:
        # Ctrl-C in a terminal reaches the children too; a second SIGINT is harmless.
        with contextlib.suppress(KeyboardInterrupt):
            _stop_all(edges)
            _stop_all(vehicles)
        for fh in logs:
            fh.close()
    wall_s = time.monotonic() - t0

    from edgempc.report import write_report

    if processes == "shared":  # the K run folders of the two processes
        edge_rc = edges[0].returncode if edges else None
        pairs = [(i + 1, ports[i], out / f"vehicle_{i + 1}", None, None) for i in range(k)]
        edges = [edges[0]] * k if edges else []
        if 0 in vehicle_died:
            vehicle_died = {i + 1: vehicle_died[0] for i in range(k)}
        del edge_rc
    summaries = []
    for (sysid, port, run_dir, _, _), e in zip(pairs, edges, strict=False):
        try:
            s = write_report(run_dir)
        except Exception as exc:  # a pair that died early has no (or a truncated) log
            log_file = run_dir / "edge.log" if processes == "pairs" else out / "edge.log"
            tail = log_file.read_text(errors="replace")[-1500:] if log_file.exists() else ""
            s = {"completed": False, "error": f"{type(exc).__name__}: {exc}", "edge_log": tail}
        s.update(vehicle=sysid, port=port, run_dir=str(run_dir), edge_rc=e.returncode)
        if sysid in vehicle_died:
            s["completed"] = False
            s["vehicle_exit"] = vehicle_died[sysid]
            s.setdefault("error", f"vehicle process exited ({vehicle_died[sysid]}) mid-flight")
        summaries.append(s)
    fleet = {
        "vehicles": k,
        "processes": processes,
        "mission": settings.mission.name,
        "wall_s": wall_s,
        "interrupted": interrupted,
        "all_completed": all_completed(summaries),
        "misses": total_misses(summaries),
        "summaries": summaries,
    }
    (out / "fleet.json").write_text(dumps(fleet, indent=True, default=str))
    if not quiet:
        print(fleet_table(summaries), file=sys.stderr, flush=True)
    if interrupted:
        raise KeyboardInterrupt
    return summaries


# ---- the fleet's summary ----------------------------------------------------------------------
def all_completed(summaries: Sequence[Mapping[str, Any]]) -> bool:
    return bool(summaries) and all(s.get("completed") is True for s in summaries)


def total_misses(summaries: Sequence[Mapping[str, Any]]) -> int:
    """Deadline misses of the whole fleet; a vehicle without a summary counts as one."""
    return sum(int(s.get("solve_ms", {}).get("misses", 1)) for s in summaries)


def _f(value: Any, fmt: str = ".3f") -> str:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return "-"
    return "-" if math.isnan(v) else format(v, fmt)


def fleet_rows(summaries: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    rows = []
    for s in summaries:
        t = s.get("tracking", {})
        sm = s.get("solve_ms", {})
        rows.append(
            [
                str(s.get("vehicle", "?")),
                "yes" if s.get("completed") else "NO",
                _f(t.get("rms_m")),
                _f(t.get("max_m")),
                _f(sm.get("p50"), ".2f"),
                _f(sm.get("p99"), ".2f"),
                _f(sm.get("max"), ".2f"),
                str(sm.get("misses", "-")),
            ]
        )
    return rows


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    out = [line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    out += [line(r) for r in rows]
    return "\n".join(out)


FLEET_HEADER = (
    "vehicle",
    "completed",
    "rms m",
    "max m",
    "solve p50 ms",
    "p99 ms",
    "max ms",
    "misses",
)


def fleet_table(summaries: Sequence[Mapping[str, Any]]) -> str:
    """The fleet summary table (markdown), one row per vehicle."""
    return markdown_table(FLEET_HEADER, fleet_rows(summaries))


# ---- `edgempc fly --vehicles K` ---------------------------------------------------------------
def check_vehicle_count(k: int) -> None:
    if not (isinstance(k, int) and 1 <= k <= MAX_VEHICLES):
        raise ValueError(f"--vehicles must be in [1, {MAX_VEHICLES}], got {k!r}")


def add_fleet_arguments(p: argparse.ArgumentParser) -> None:
    """Add `--vehicles K` and `--fleet-processes` to the `fly` parser."""
    p.add_argument(
        "--vehicles",
        type=flag(int, check_vehicle_count),
        default=1,
        metavar="K",
        help="fly K vehicles at once (sysids 1..K, one UDP port each); run folders OUT/vehicle_<i>",
    )
    p.add_argument(
        "--fleet-processes",
        choices=FLEET_PROCESSES,
        default="shared",
        help="with --vehicles: one edge and one vehicle process for all K (shared), or an edge "
        "and a vehicle process per vehicle (pairs)",
    )


def fly_fleet_from_args(args: argparse.Namespace) -> int:
    """`edgempc fly --vehicles K ...`: resolve and check like `fly`, fly the fleet, exit code.

    0 when every vehicle completed its mission, 3 (EXIT_FLIGHT) when one did not, 130 on Ctrl-C.
    """
    from edgempc.fly import default_run_dir
    from edgempc.runs import prepare_run_dir

    k = int(args.vehicles)
    if getattr(args, "lockstep", False):
        raise ConfigError("--vehicles with --lockstep is not supported: fly the fleet in real time")
    try:
        check_vehicle_count(k)  # the flag checked it; this is also an API
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    settings = from_args(args)
    check_flyable(settings, args.failsafe_config)
    if args.out:
        out = Path(args.out)
    else:
        ctrl = settings.controller
        single = default_run_dir(args.mission or DEFAULT_MISSION, ctrl.mpc.horizon, ctrl.rate_hz)
        out = single.with_name(f"{single.name}_x{k}")
    prepare_run_dir(out, force=getattr(args, "force", False))  # last: it clears an old run
    try:
        summaries = fly_fleet(
            k, out, settings, base_port=getattr(args, "port", 0) or 0,
            processes=getattr(args, "fleet_processes", "shared"),
            cpu_mode=getattr(args, "cpus", "pinned"), priority=getattr(args, "priority", None),
        )  # fmt: skip
    except KeyboardInterrupt:
        return 130
    print(f"fleet: {out / 'fleet.json'}")
    for s in summaries:
        print(f"report: {Path(s['run_dir']) / 'report.md'}")
    return 0 if all_completed(summaries) else 3
