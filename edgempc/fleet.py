"""A fleet on one edge host: K vehicles, K edge controllers, one UDP port and one sysid per pair.

Each pair is exactly what `edgempc fly` starts (an `edgempc edge` and an `edgempc vehicle` child
process over real UDP on loopback), with its own MAVLink system id: vehicle i (1-based) runs with
`system_id = i` and its edge with `target_system = i`, written as per-vehicle copies of the
configs into the vehicle's run folder. Layout of a fleet run:

    OUT/fleet.json                 the K summaries and the fleet's verdict
    OUT/vehicle_<i>/vehicle.toml   configs/vehicle.toml with system_id = i
    OUT/vehicle_<i>/controller.toml  configs/controller.toml with target_system = i
    OUT/vehicle_<i>/{vehicle,edge}.mcap, edge.log, vehicle.log, summary.json, report.md, ...

`fly_fleet` is the API; `fly_fleet_from_args` runs it from `edgempc fly`'s arguments, so the
command line only needs `--vehicles K` (see `add_fleet_arguments`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from configs.loader import CONFIG_DIR

DEFAULT_VEHICLE = CONFIG_DIR / "vehicle.toml"
DEFAULT_CONTROLLER = CONFIG_DIR / "controller.toml"
MAX_VEHICLES = 64
_KEY_LINE = re.compile(r"^(?P<key>[A-Za-z0-9_-]+)\s*=\s*(?P<rest>.*)$")


# ---- TOML: rewrite top-level keys, keep everything else (comments included) ---------------------
def toml_value(value: Any) -> str:
    """A TOML literal for the simple values in our configs (bool, int, float, str, lists)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"cannot write non-finite float {value!r} to TOML")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _comment_of(rest: str) -> str:
    """The trailing comment of a simple `key = value  # comment` line (strings without '#')."""
    in_str = False
    for i, ch in enumerate(rest):
        if ch == '"':
            in_str = not in_str
        elif ch == "#" and not in_str:
            return "  " + rest[i:].rstrip() if i else rest.rstrip()
    return ""


def _bracket_balance(text: str) -> int:
    """'[' minus ']' outside strings and comments (to skip multi-line arrays)."""
    balance, in_str = 0, False
    for ch in text:
        if ch == '"':
            in_str = not in_str
        elif not in_str:
            if ch == "#":
                break
            balance += (ch == "[") - (ch == "]")
    return balance


def set_toml_keys(text: str, changes: Mapping[str, Any]) -> str:
    """`text` with the given top-level keys set: replaced in place, or added before the first
    table. Comments, order and the tables are kept. Only top-level keys; checked by re-parsing."""
    import tomllib

    lines = text.splitlines()
    todo = dict(changes)
    first_table = len(lines)
    depth = 0  # open brackets of a multi-line array value
    for n, line in enumerate(lines):
        stripped = line.strip()
        if depth:
            depth += _bracket_balance(stripped)
            continue
        if stripped.startswith("["):
            first_table = n
            break
        m = _KEY_LINE.match(stripped)
        if m:
            depth = _bracket_balance(m["rest"])
        if m and m["key"] in todo:
            key = m["key"]
            lines[n] = f"{key} = {toml_value(todo.pop(key))}{_comment_of(m['rest'])}"
    added = [f"{key} = {toml_value(value)}" for key, value in todo.items()]
    # After the last top-level line, so the blank line before the first table stays.
    at = first_table
    while at > 0 and not lines[at - 1].strip():
        at -= 1
    lines[at:at] = added
    out = "\n".join(lines) + "\n"
    parsed = tomllib.loads(out)
    for key, value in changes.items():
        want = list(value) if isinstance(value, tuple) else value
        if parsed.get(key) != want:
            raise ValueError(f"rewriting {key!r} failed: got {parsed.get(key)!r}")
    return out


def vehicle_toml(system_id: int, base: str | Path | None = None) -> str:
    """configs/vehicle.toml (or `base`) with `system_id` set."""
    return set_toml_keys(Path(base or DEFAULT_VEHICLE).read_text(), {"system_id": system_id})


def controller_toml(target_system: int, base: str | Path | None = None) -> str:
    """configs/controller.toml (or `base`) with `target_system` set."""
    text = Path(base or DEFAULT_CONTROLLER).read_text()
    return set_toml_keys(text, {"target_system": target_system})


# ---- processes --------------------------------------------------------------------------------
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


def _opt(flag: str, value: object) -> list[str]:
    return [] if value is None else [flag, str(value)]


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
    mission: str = "circle",
    horizon: int | None = None,
    rate: float | None = None,
    duration: float | None = None,
    extra_edge_args: Sequence[str] = (),
    extra_vehicle_args: Sequence[str] = (),
    *,
    vehicle_config: str | Path | None = None,
    controller_config: str | Path | None = None,
    base_port: int = 0,
    seed: int | None = None,
    timeout_s: float | None = None,
    quiet: bool = False,
) -> list[dict[str, Any]]:
    """Fly K vehicles at once from this host; the K summaries (vehicle i at index i - 1).

    Every summary is `edgempc.report.write_report`'s for OUT/vehicle_<i>, plus `vehicle` (the
    sysid), `port`, `run_dir` and `edge_rc`; a pair that left no logs gets
    `{"completed": False, "error": ...}`. `base_port` 0 picks free ports, else vehicle i uses
    `base_port + i - 1`. `seed` (if given) is `seed + i - 1` for vehicle i, so the fleet's wind
    and noise differ between vehicles. Ctrl-C stops every child (edges first) and still reports.
    Writes OUT/fleet.json and prints the fleet table to stderr unless `quiet`.
    """
    if not 1 <= k <= MAX_VEHICLES:
        raise ValueError(f"k must be in [1, {MAX_VEHICLES}], got {k}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ports = [base_port + i for i in range(k)] if base_port else free_udp_ports(k)
    py = [sys.executable, "-m", "edgempc.cli"]
    pairs = []
    for i in range(k):
        sysid = i + 1
        run_dir = out / f"vehicle_{sysid}"
        run_dir.mkdir(parents=True, exist_ok=True)
        vcfg = run_dir / "vehicle.toml"
        ccfg = run_dir / "controller.toml"
        vcfg.write_text(vehicle_toml(sysid, vehicle_config))
        ccfg.write_text(controller_toml(sysid, controller_config))
        seed_i = None if seed is None else seed + i
        edge_cmd = py + ["edge", "--connect", f"udpin:127.0.0.1:{ports[i]}", "--out", str(run_dir)]
        edge_cmd += ["--mission", mission, "--controller-config", str(ccfg)]
        edge_cmd += _opt("--horizon", horizon) + _opt("--rate", rate)
        edge_cmd += _opt("--duration", duration) + _opt("--seed", seed_i) + list(extra_edge_args)
        veh_cmd = py + ["vehicle", "--connect", f"udpout:127.0.0.1:{ports[i]}"]
        veh_cmd += ["--out", str(run_dir), "--vehicle-config", str(vcfg)]
        veh_cmd += _opt("--seed", seed_i) + list(extra_vehicle_args)
        pairs.append((sysid, ports[i], run_dir, edge_cmd, veh_cmd))

    _progress(
        f"edgempc fleet: {k} vehicle(s) in {out}, UDP ports {', '.join(map(str, ports))}", quiet
    )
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

    summaries = []
    for (sysid, port, run_dir, _, _), e in zip(pairs, edges, strict=False):
        try:
            s = write_report(run_dir)
        except Exception as exc:  # a pair that died early has no (or a truncated) log
            tail = (run_dir / "edge.log").read_text(errors="replace")[-1500:]
            s = {"completed": False, "error": f"{type(exc).__name__}: {exc}", "edge_log": tail}
        s.update(vehicle=sysid, port=port, run_dir=str(run_dir), edge_rc=e.returncode)
        if sysid in vehicle_died:
            s["completed"] = False
            s["vehicle_exit"] = vehicle_died[sysid]
            s.setdefault("error", f"vehicle process exited ({vehicle_died[sysid]}) mid-flight")
        summaries.append(s)
    fleet = {
        "vehicles": k,
        "mission": mission,
        "wall_s": wall_s,
        "interrupted": interrupted,
        "all_completed": all_completed(summaries),
        "misses": total_misses(summaries),
        "summaries": summaries,
    }
    (out / "fleet.json").write_text(json.dumps(fleet, indent=2, default=str))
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
    """Add `--vehicles K` to the `fly` parser."""
    from edgempc.cli import flag

    p.add_argument(
        "--vehicles",
        type=flag(int, check_vehicle_count),
        default=1,
        metavar="K",
        help="fly K vehicles at once (sysids 1..K, one edge process and UDP port each); "
        "run folders OUT/vehicle_<i>",
    )


# Flags fly_fleet sets per vehicle itself; every other flag of `edgempc edge` / `edgempc vehicle`
# that `fly` was given goes to every edge / vehicle unchanged.
_EDGE_OWN = {
    "connect",
    "out",
    "mission",
    "horizon",
    "rate",
    "duration",
    "controller_config",
    "seed",
}
# The vehicle's link-model flags serve lockstep only, which a fleet does not fly: the link
# faults are applied on each edge's side of its link, as in `fly`.
_VEHICLE_LINK = {"link_config", "lockstep_rate", "lockstep_d2_ms", "lockstep_physics"}
_VEHICLE_LINK |= {"blackout", "delay_spike"}
_VEHICLE_LINK |= {
    f"{side}_{k}" for side in ("uplink", "downlink") for k in ("delay_ms", "jitter_ms", "loss")
}
_VEHICLE_OWN = {"connect", "out", "vehicle_config", "seed", "max_sim_s"} | _VEHICLE_LINK


def _passthrough(args: argparse.Namespace, command: str, own: set[str]) -> list[str]:
    """The flags of `edgempc COMMAND` that `args` (a parsed `fly`) sets, as argv, less `own`.

    Read from the CLI's parser, so a flag added to `edge` or `vehicle` (and to `fly`) reaches the
    fleet's children without a change here."""
    from edgempc.cli import _parser

    sub = next(a for a in _parser()._actions if isinstance(a, argparse._SubParsersAction))
    argv: list[str] = []
    for action in sub.choices[command]._actions:
        if not action.option_strings or action.dest in own or action.dest == "help":
            continue
        value = getattr(args, action.dest, None)
        if value is None or value is False or value == action.default:
            continue
        flag = action.option_strings[-1]
        if isinstance(action, argparse._AppendAction):
            for v in value:
                argv += [flag, str(v)]
        elif action.nargs == 0:
            argv.append(flag)
        else:
            argv += [flag, str(value)]
    return argv


def fly_fleet_from_args(args: argparse.Namespace) -> int:
    """`edgempc fly --vehicles K ...`: validate like `fly`, fly the fleet, exit code.

    0 when every vehicle completed its mission, 3 (EXIT_FLIGHT) when one did not, 130 on Ctrl-C.
    """
    from edge_controller.missions import load_mission
    from edgempc.fly import default_run_dir
    from edgempc.settings_io import (
        check_geofence,
        controller_config,
        failsafe_config,
        vehicle_config,
    )

    k = int(args.vehicles)
    if getattr(args, "lockstep", False):
        from configs.loader import ConfigError

        raise ConfigError("--vehicles with --lockstep is not supported: fly the fleet in real time")
    try:
        check_vehicle_count(k)  # the flag checked it; this is also an API
    except ValueError as exc:
        from configs.loader import ConfigError

        raise ConfigError(str(exc)) from None
    ctrl = controller_config(args.controller_config, args.horizon, args.rate, args.solver)
    vehicle_config(args.vehicle_config, args.seed)
    fs_cfg = failsafe_config(args.failsafe_config)
    check_geofence(load_mission(args.mission), fs_cfg, args.failsafe_config, args.duration)
    if args.signing_key:
        from mavlink_bridge.signing import load_key

        load_key(args.signing_key)
    if args.out:
        out = Path(args.out)
    else:
        single = default_run_dir(args.mission, ctrl.mpc.horizon, ctrl.rate_hz)
        out = single.with_name(f"{single.name}_x{k}")
    from edgempc.cli import link_faults_from_args
    from edgempc.runs import prepare_run_dir

    link_faults_from_args(args)  # a bad fault flag fails here, before any process starts
    prepare_run_dir(out, force=getattr(args, "force", False))  # last: it clears an old run
    try:
        summaries = fly_fleet(
            k,
            out,
            args.mission,
            args.horizon,
            args.rate,
            args.duration,
            _passthrough(args, "edge", _EDGE_OWN),
            _passthrough(args, "vehicle", _VEHICLE_OWN),
            vehicle_config=args.vehicle_config,
            controller_config=args.controller_config,
            base_port=getattr(args, "port", 0) or 0,
            seed=args.seed,
        )
    except KeyboardInterrupt:
        return 130
    print(f"fleet: {out / 'fleet.json'}")
    for s in summaries:
        print(f"report: {Path(s['run_dir']) / 'report.md'}")
    return 0 if all_completed(summaries) else 3
