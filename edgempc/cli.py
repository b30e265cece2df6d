"""`edgempc` command line: fly, vehicle, edge, report."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import typing
from pathlib import Path

from configs.loader import ConfigError
from edge_controller.missions import check_cut_s
from edge_controller.mpc_problem import HORIZON_RANGE
from edge_controller.settings import RATE_RANGE_HZ, SCHEDULES
from edgempc.bus_session import BusError
from edgempc.exit_codes import EXIT_CONFIG, EXIT_FLIGHT, EXIT_OUTPUT, EXIT_PROCESS
from edgempc.flag_types import PORT, flag, in_range
from edgempc.run_settings import (
    DEFAULT_MISSION,
    LOCKSTEP_PHYSICS,
    LOCKSTEP_PROCESSES,
    LockstepSettings,
    check_d2_ms,
)
from mavlink_bridge.signing import SigningError
from runlog.reader import LogError

__all__ = ["EXIT_CONFIG", "EXIT_FLIGHT", "EXIT_OUTPUT", "EXIT_PROCESS", "main"]

_LOCKSTEP = LockstepSettings()  # the defaults the help texts name


def _span(lo: float, hi: float) -> str:
    return f"{lo:g}..{hi:g}"


class _Parser(argparse.ArgumentParser):
    """A usage error is one line and exit 2, like every other error the user can fix (argparse
    would print the whole usage first)."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(EXIT_CONFIG, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _add_settings_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--settings",
        metavar="FILE",
        help="fly the settings a parent resolved (a run folder's settings.json): every setting "
        "is in it, so no settings flag goes with it",
    )


def _add_edge_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mission",
        help=f"mission name in configs/missions or a TOML path (default {DEFAULT_MISSION}); "
        "edge: from-vehicle[:TEMPLATE] flies the waypoints of the mission uploaded to the "
        "vehicle, with TEMPLATE's speed, acceptance and timings (default waypoints)",
    )
    p.add_argument("--horizon", type=int, help=f"NMPC horizon N ({_span(*HORIZON_RANGE)})")
    p.add_argument("--rate", type=float, help=f"control rate in Hz ({_span(*RATE_RANGE_HZ)})")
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
        "--schedule",
        choices=SCHEDULES,
        help="when the edge steps: on each arriving state, the vehicle asked to stream at the "
        "control rate (state, the default), or on its own clock's tick on the latest state "
        "(tick, the paper's loop); lockstep steps on each state either way",
    )
    p.add_argument(
        "--disturbance-model",
        choices=("on", "off"),
        help="offset-free tracking: the estimator carries a thrust scale and a horizontal force "
        "that the MPC predicts with (default on; off: the paper's formulation)",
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
        type=flag(float, check_d2_ms),
        help=f"lockstep: the solve time charged, ms (0 to below the control period; default "
        f"{_LOCKSTEP.d2_ms:g})",
    )
    p.add_argument(
        "--lockstep-physics",
        choices=LOCKSTEP_PHYSICS,
        help="lockstep: the truth model's periods compiled (CasADi) or stepped in Python (the "
        f"benchmark's baseline; same dynamics; default {_LOCKSTEP.physics})",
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
    fly.add_argument(
        "--lockstep-processes",
        choices=LOCKSTEP_PROCESSES,
        help="lockstep: vehicle and edge in one process over an in-memory link (the real "
        "MAVLink codec), or as two over UDP on loopback; the same flight (default "
        f"{_LOCKSTEP.processes})",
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
    fly.add_argument(
        "--foxglove", type=PORT, nargs="?", const=8765, metavar="PORT",
        help="serve the poses live to Foxglove (WebSocket, ws://127.0.0.1:PORT, default 8765); "
        "the vehicle's on PORT+1 when it is its own process",
    )  # fmt: skip
    from edgempc.cpus import add_cpu_argument, add_cpus_argument
    from edgempc.fleet import add_fleet_arguments, check_vehicle_count
    from edgempc.priority import add_priority_argument

    add_fleet_arguments(fly)
    add_cpus_argument(fly)
    add_priority_argument(fly)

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
        type=flag(float, in_range("max-sim-s", 0.01, 1e6, "s")),
        help="stop after this much sim time",
    )
    veh.add_argument(
        "--vehicles",
        type=flag(int, check_vehicle_count),
        metavar="K",
        help="fly K vehicles in this process: sysids 1..K on --connect's port and the K - 1 "
        "after it; logs in OUT/vehicle_<i>",
    )
    veh.add_argument("--signing-key", help="MAVLink 2 signing key file (32 bytes, mode 600)")
    veh.add_argument("--sensor-noise", choices=("on", "off"), help="noise on the telemetry")
    veh.add_argument(
        "--lockstep-rate",
        type=flag(float, in_range("lockstep-rate", *RATE_RANGE_HZ, "Hz")),
        help="lockstep at this control rate (Hz); the link model",
    )
    _add_link_args(veh)
    veh.add_argument(
        "--foxglove", type=PORT, nargs="?", const=8765, metavar="PORT",
        help="serve the poses live to Foxglove (WebSocket, ws://127.0.0.1:PORT, default 8765)",
    )  # fmt: skip
    add_cpu_argument(veh)
    add_priority_argument(veh)
    _add_settings_arg(veh)

    edge = sub.add_parser("edge", help="run the edge controller against a MAVLink vehicle")
    edge.add_argument("--connect", default="udpin:0.0.0.0:14540", help="pymavlink-style connection")
    edge.add_argument("--peer", help="udpin: talk only to this HOST:PORT (default: first sender)")
    edge.add_argument(
        "--vehicles",
        type=flag(int, check_vehicle_count),
        metavar="K",
        help="fly K vehicles from this process: target systems 1..K on --connect's port and the "
        "K - 1 after it; logs in OUT/vehicle_<i>",
    )
    _add_edge_args(edge)
    edge.add_argument(
        "--out", help="folder for edge.mcap (default: no log); edge.mcap is overwritten"
    )
    edge.add_argument("--seed", type=int, help="seed for link faults")
    edge.add_argument("--bus-config", help="Zenoh bus TOML (default configs/bus.toml)")
    edge.add_argument("--bus", choices=("on", "off"), help="publish on / steer from the Zenoh bus")
    edge.add_argument("--vehicle-id", help="name on the bus (default vehicle<target_system>)")
    edge.add_argument(
        "--foxglove", type=PORT, nargs="?", const=8765, metavar="PORT",
        help="serve the poses live to Foxglove (WebSocket, ws://127.0.0.1:PORT, default 8765)",
    )  # fmt: skip
    from edgempc.failover import add_edge_arguments as add_failover_arguments

    add_failover_arguments(edge)
    add_cpu_argument(edge)
    add_priority_argument(edge)
    _add_settings_arg(edge)

    from edgempc import record as record_tool
    from edgempc import watch as watch_tool
    from edgempc.sweep import add_arguments as add_sweep_arguments

    wat = sub.add_parser("watch", help="live table of every vehicle on the Zenoh bus")
    watch_tool.add_arguments(wat)
    rec = sub.add_parser("record", help="record the Zenoh bus into an MCAP file")
    record_tool.add_arguments(rec)

    from edgempc import mission_cmd, router

    rtr = sub.add_parser("router", help="a Zenoh router for the bus across hosts")
    router.add_arguments(rtr)
    mis = sub.add_parser("mission", help="offer a vehicle's edge a new mission over the bus")
    mission_cmd.add_arguments(mis)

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
                from edgempc.vehicle_cmd import main as vehicle

                return vehicle(args)
            case "edge":
                from edgempc.edge_cmd import main as edge

                return edge(args)
            case "router":
                from edgempc import router

                return router.main(args)
            case "mission":
                from edgempc import mission_cmd

                return mission_cmd.main(args)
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


if __name__ == "__main__":
    sys.exit(main())
