"""`edgempc` command line: fly, vehicle, edge, report."""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import platform
import signal
import sys
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

from configs.loader import ConfigError, check_range
from edge_controller.missions import check_cut_s
from edgempc.bus import BusError
from mavlink_bridge.signing import SigningError
from runlog.reader import LogError

EXIT_CONFIG = 2
EXIT_FLIGHT = 3  # the mission was not completed (the edge says why)
EXIT_OUTPUT = 4  # flown, but a log or a report file could not be written (e.g. disk full)
EXIT_PROCESS = 5  # `fly`: a child process (the vehicle or the edge) died; the message names it


class _Parser(argparse.ArgumentParser):
    """A usage error is one line and exit 2, like every other error the user can fix (argparse
    would print the whole usage first)."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(EXIT_CONFIG, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def flag(kind: type, check: Callable[[Any], object]) -> Callable[[str], Any]:
    """An argparse type: `kind(text)`, then `check(value)`, whose ValueError (the owner's
    message, with the range) becomes argparse's one-line usage error."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {kind.__name__}: {text!r}") from None
        try:
            check(value)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def _in(name: str, lo: float, hi: float, unit: str = "") -> Callable[[float], None]:
    return lambda value: check_range(name, value, lo, hi, unit)


def _lockstep_d2_ms(value: float) -> None:
    # Here only the sign and finiteness: the bound (the control period) is checked where the
    # rate is known, by vehicle_sim.lockstep.check_d2_s.
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"must be a finite number of ms >= 0, got {value!r}")


PORT = flag(int, _in("port", 0, 65535))  # 0 = a free port


def _add_edge_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mission", default="circle", help="mission name in configs/missions or a TOML path"
    )
    p.add_argument("--horizon", type=int, help="NMPC horizon N (20..100)")
    p.add_argument("--rate", type=float, help="control rate in Hz (20..100)")
    p.add_argument("--solver", help="rti_hpipm (default) or opti_ipopt (reference)")
    p.add_argument(
        "--duration",
        type=flag(float, check_cut_s),
        help="cut the trajectory phase to this many seconds (> 0)",
    )
    p.add_argument("--controller-config", help="controller TOML (default configs/controller.toml)")
    p.add_argument("--signing-key", help="MAVLink 2 signing key file (32 bytes, mode 600)")
    p.add_argument(
        "--compensation",
        choices=("on", "off"),
        help="delay compensation: the estimator predicts the state at the command's apply time",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="sim time waits for the controller; link delays simulated (repeatable, fast)",
    )
    _add_link_args(p)


def _add_link_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--link-config", help="link fault TOML (default configs/link.toml)")
    p.add_argument(
        "--lockstep-d2-ms",
        type=flag(float, _lockstep_d2_ms),
        default=2.0,
        help="lockstep: the solve time charged, ms (0 to below the control period)",
    )
    p.add_argument(
        "--lockstep-physics",
        choices=("compiled", "python"),
        default="compiled",
        help="lockstep: the truth model's periods compiled (CasADi) or stepped in Python (the "
        "benchmark's baseline; same dynamics)",
    )
    for side, what in (("uplink", "vehicle -> edge"), ("downlink", "edge -> vehicle")):
        p.add_argument(f"--{side}-delay-ms", type=float, help=f"added {what} delay, ms")
        p.add_argument(f"--{side}-jitter-ms", type=float, help=f"{what} jitter: uniform +-ms")
        p.add_argument(f"--{side}-loss", type=float, help=f"{what} random loss fraction 0..1")
    p.add_argument(
        "--blackout",
        action="append",
        metavar="START_S:LENGTH_S",
        help="link blackout in mission time (from take-off), both directions; repeatable",
    )
    p.add_argument(
        "--delay-spike",
        action="append",
        metavar="START_S:LENGTH_S:EXTRA_MS",
        help="extra downlink delay for commands sent in that mission-time window; repeatable",
    )


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="edgempc", description=__doc__)
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="cmd", required=True)

    fly = sub.add_parser(
        "fly", help="fly a mission: vehicle + edge over UDP on loopback, then report"
    )
    _add_edge_args(fly)
    fly.add_argument(
        "--out",
        help="run folder (default runs/<time>_<mission>_N<h>_<rate>hz). A run folder of ours "
        "(vehicle.mcap, edge.mcap or summary.json in it) is rewritten: its old logs, report, "
        "figures and tables are deleted first; any other non-empty folder is refused without "
        "--force",
    )
    fly.add_argument(
        "--force",
        action="store_true",
        help="write the run into a non-empty --out that is not a run folder (its files stay)",
    )
    fly.add_argument("--vehicle-config", help="vehicle TOML (default configs/vehicle.toml)")
    fly.add_argument("--failsafe-config", help="failsafe TOML (default configs/failsafe.toml)")
    fly.add_argument("--seed", type=int, help="seed for wind, sensor noise and link faults")
    fly.add_argument(
        "--port", type=PORT, default=0, help="UDP port of the edge, 0..65535 (0: a free one)"
    )
    fly.add_argument(
        "--sensor-noise", choices=("on", "off"), help="noise on the vehicle's telemetry"
    )
    fly.add_argument("--bus-config", help="Zenoh bus TOML (default configs/bus.toml)")
    fly.add_argument("--bus", choices=("on", "off"), help="publish on / steer from the Zenoh bus")
    from edgempc.fleet import add_fleet_arguments

    add_fleet_arguments(fly)

    veh = sub.add_parser("vehicle", help="run the simulated vehicle (a MAVLink endpoint)")
    veh.add_argument(
        "--connect", default="udpout:127.0.0.1:14540", help="pymavlink-style connection"
    )
    veh.add_argument("--vehicle-config")
    veh.add_argument("--failsafe-config")
    veh.add_argument("--seed", type=int)
    veh.add_argument(
        "--out", help="folder for vehicle.mcap (default: no log); vehicle.mcap is overwritten"
    )
    veh.add_argument(
        "--max-sim-s",
        type=flag(float, _in("max-sim-s", 0.01, 1e6, "s")),
        help="stop after this much sim time",
    )
    veh.add_argument("--signing-key", help="MAVLink 2 signing key file (32 bytes, mode 600)")
    veh.add_argument("--sensor-noise", choices=("on", "off"), help="noise on the telemetry")
    veh.add_argument(
        "--lockstep-rate",
        type=flag(float, _in("lockstep-rate", 1.0, 1000.0, "Hz")),
        help="lockstep at this control rate (Hz); the link model",
    )
    _add_link_args(veh)

    edge = sub.add_parser("edge", help="run the edge controller against a MAVLink vehicle")
    edge.add_argument("--connect", default="udpin:0.0.0.0:14540", help="pymavlink-style connection")
    edge.add_argument("--peer", help="udpin: talk only to this HOST:PORT (default: first sender)")
    _add_edge_args(edge)
    edge.add_argument(
        "--out", help="folder for edge.mcap (default: no log); edge.mcap is overwritten"
    )
    edge.add_argument("--seed", type=int, help="seed for link faults")
    edge.add_argument("--bus-config", help="Zenoh bus TOML (default configs/bus.toml)")
    edge.add_argument("--bus", choices=("on", "off"), help="publish on / steer from the Zenoh bus")
    edge.add_argument("--vehicle-id", help="name on the bus (default vehicle<target_system>)")

    from edgempc import record as record_tool
    from edgempc import watch as watch_tool
    from edgempc.sweep import add_arguments as add_sweep_arguments

    wat = sub.add_parser("watch", help="live table of every vehicle on the Zenoh bus")
    watch_tool.add_arguments(wat)
    rec = sub.add_parser("record", help="record the Zenoh bus into an MCAP file")
    record_tool.add_arguments(rec)

    swp = sub.add_parser("sweep", help="the paper's two latency experiments, with its tables")
    add_sweep_arguments(swp)

    from edgempc.replay import add_arguments as add_replay_arguments

    rpl = sub.add_parser("replay", help="re-solve or re-fly a recorded run from its MCAP")
    add_replay_arguments(rpl)

    rep = sub.add_parser("report", help="summary.json, tables and figures for a run folder")
    rep.add_argument("run", help="run folder with vehicle.mcap and edge.mcap")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # The control loops share the interpreter with their log-writer threads. Python's default
    # 5 ms GIL switch interval would let a writer hold up a control step by up to 5 ms after
    # every blocking call; 0.2 ms bounds that wait at a small switching cost.
    sys.setswitchinterval(0.0002)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        match args.cmd:
            case "fly":
                if args.vehicles > 1:
                    from edgempc.fleet import fly_fleet_from_args

                    return fly_fleet_from_args(args)
                from edgempc.fly import fly

                return fly(args)
            case "replay":
                from edgempc.replay import run as replay

                return replay(args)
            case "watch":
                from edgempc import watch as watch_tool

                return watch_tool.run(args)
            case "record":
                from edgempc import record as record_tool

                return record_tool.run(args)
            case "sweep":
                from edgempc.sweep import sweep

                return sweep(args)
            case "vehicle":
                return _vehicle(args)
            case "edge":
                return _edge(args)
            case "report":
                from edgempc.report import ReportWriteError, write_report

                try:
                    summary = write_report(Path(args.run))
                except ReportWriteError as exc:
                    print(f"edgempc report: {exc}", file=sys.stderr)
                    return EXIT_OUTPUT
                print(json.dumps(summary, indent=2))
                return 0
    except (ConfigError, ConnectionError, BusError, LogError, SigningError) as exc:
        # What the user can fix (a setting, an address, a key file, a log): a message, no trace.
        from edgempc.runs import RunDirError

        kind = {
            RunDirError: "run folder",
            ConfigError: "config",
            BusError: "bus",
            LogError: "log",
            SigningError: "signing",
        }
        name = next((v for k, v in kind.items() if isinstance(exc, k)), "connection")
        print(f"edgempc: {name} error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    return 1


def _peer_address(text: str | None) -> tuple[str, int] | None:
    """--peer HOST:PORT -> (host, port), or a one-line error."""
    if text is None:
        return None
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) <= 65535:
        raise ConfigError(f"--peer {text!r}: expected HOST:PORT, e.g. 192.168.1.20:14580")
    return host, int(port)


def on_off(value: str | None) -> bool | None:
    return None if value is None else value == "on"


def link_faults_from_args(args: argparse.Namespace):
    from edgempc.settings_io import link_faults

    def side(name: str) -> dict[str, float | None]:
        return {
            "delay_ms": getattr(args, f"{name}_delay_ms"),
            "jitter_ms": getattr(args, f"{name}_jitter_ms"),
            "loss": getattr(args, f"{name}_loss"),
        }

    return link_faults(
        args.link_config,
        side("uplink"),
        side("downlink"),
        args.blackout,
        args.seed,
        args.delay_spike,
    )


def _open_bus(args: argparse.Namespace, target_system: int):
    """The Zenoh bus if enabled (file or --bus on); a failure to open it is an error, not a hang."""
    from edgempc.bus import EdgeBus, load_bus_config

    cfg = load_bus_config(getattr(args, "bus_config", None))
    flag = on_off(getattr(args, "bus", None))
    if not (cfg.enabled if flag is None else flag):
        return None
    return EdgeBus(args.vehicle_id or f"vehicle{target_system}", cfg)


def _freeze_heap() -> None:
    """Move what start-up allocated (modules, solvers: most of the heap) out of the garbage
    collector's sight. Its full collections walk every tracked object and stopped a control
    loop for 30-40 ms a few times per run; afterwards they only see what the loop allocates."""
    gc.collect()
    gc.freeze()


def _vehicle(args: argparse.Namespace) -> int:
    from edgempc.runs import ensure_dir
    from edgempc.settings_io import as_metadata, failsafe_config, vehicle_config, versions
    from mavlink_bridge.endpoint import MavEndpoint
    from mavlink_bridge.link import open_link
    from mavlink_bridge.signing import SigningKey, load_key
    from runlog.writer import McapLog
    from vehicle_sim.realtime import VehicleServer, serve

    cfg = vehicle_config(args.vehicle_config, args.seed, on_off(args.sensor_noise))
    fs_cfg = failsafe_config(args.failsafe_config)
    if args.out:
        ensure_dir(Path(args.out))  # not cleared: under `fly` the edge writes there too
    key_file = args.signing_key or cfg.signing_key_file
    signing = None
    if key_file:
        # Unsigned is fine for what cannot move the vehicle: heartbeats and clock requests.
        signing = SigningKey(load_key(key_file), unsigned_allowed=frozenset({0, 111}))
    link = open_link(args.connect, max_batch=64)
    ep = MavEndpoint(link, cfg.system_id, cfg.component_id, signing)
    lockstep = args.lockstep_rate is not None
    print(
        f"vehicle: sysid {cfg.system_id} on {args.connect}, local UDP port "
        f"{getattr(link, 'local_port', '-')}, signing {signing.fingerprint if signing else 'off'}",
        file=sys.stderr,
        flush=True,
    )
    run_log = None
    if args.out:
        run_log = McapLog(
            Path(args.out) / "vehicle.mcap",
            metadata={
                "vehicle_config": as_metadata(cfg),
                "failsafe_config": as_metadata(fs_cfg),
                "run": {
                    "host": platform.node(),
                    "connect": args.connect,
                    "seed": str(cfg.seed),
                    "argv": " ".join(sys.argv),
                },
                "versions": versions(),
            },
        )
    if lockstep:
        from vehicle_sim.lockstep import LockstepError, LockstepVehicle

        try:
            server = LockstepVehicle(
                cfg, fs_cfg, ep, run_log,
                control_rate_hz=args.lockstep_rate,
                link=link_faults_from_args(args),
                d2_s=args.lockstep_d2_ms / 1000.0,
                compiled_physics=args.lockstep_physics == "compiled",
            )  # fmt: skip
        except LockstepError as exc:
            raise ConfigError(str(exc)) from None
    else:
        server = VehicleServer(cfg, fs_cfg, ep, run_log)
    _freeze_heap()
    serve(server, max_sim_s=args.max_sim_s)
    ep.close()
    return 0


def _edge(args: argparse.Namespace) -> int:
    from edge_controller.missions import load_mission
    from edge_controller.node import EdgeNode
    from edgempc.runs import ensure_dir
    from edgempc.settings_io import as_metadata, controller_config, versions
    from mavlink_bridge.endpoint import MavEndpoint
    from mavlink_bridge.faults import FaultyLink
    from mavlink_bridge.link import open_link
    from mavlink_bridge.signing import SigningKey, load_key
    from runlog.writer import McapLog

    cfg = controller_config(
        args.controller_config, args.horizon, args.rate, args.solver, on_off(args.compensation)
    )
    mission = load_mission(args.mission)
    faults = link_faults_from_args(args)
    if args.out:
        ensure_dir(Path(args.out))  # not cleared: under `fly` the vehicle writes there too
    link = open_link(args.connect, peer=_peer_address(args.peer))
    lockstep_delays = None
    if args.lockstep:
        # The vehicle simulates the link; we only expect its mean delays.
        lockstep_delays = (
            faults.uplink.delay_ms / 1000.0,
            args.lockstep_d2_ms / 1000.0,
            faults.downlink.delay_ms / 1000.0,
        )
    elif faults.enabled:
        link = FaultyLink(link, faults)
    signing = SigningKey(load_key(args.signing_key)) if args.signing_key else None
    ep = MavEndpoint(link, cfg.system_id, cfg.component_id, signing)
    metadata = {
        "controller_config": as_metadata(cfg),
        "link_faults": as_metadata(faults),
        "mission": as_metadata(mission),
        "run": {
            "host": platform.node(),
            "connect": args.connect,
            "duration_cut_s": str(args.duration),
            "lockstep": str(bool(args.lockstep)).lower(),
            "argv": " ".join(sys.argv),
        },
        "versions": versions(),
    }
    run_log = McapLog(Path(args.out) / "edge.mcap", metadata=metadata) if args.out else None
    bus = _open_bus(args, cfg.target_system)
    node = EdgeNode(
        cfg, mission, ep, run_log,
        cut_s=args.duration, bus=bus, bus_metadata=metadata, lockstep_delays_s=lockstep_delays,
    )  # fmt: skip

    def _on_signal(signum: int, _frame: object) -> None:
        node.stop()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    _freeze_heap()
    try:
        result = node.run()
    finally:
        if bus is not None:
            bus.close()
    if run_log is not None:
        run_log.close()
    ep.close()
    return 0 if result.completed else EXIT_FLIGHT


if __name__ == "__main__":
    sys.exit(main())
