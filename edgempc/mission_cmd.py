"""`edgempc mission NAME|PATH --vehicle ID`: offer a vehicle's edge a new mission over the bus
and print its verdict (one JSON line). From any host that reaches the bus (`--connect` the
router); the edge flies it from where the vehicle is (edgempc/bus.py, mission steering).

Exit codes: 0 accepted; 2 the mission file is wrong (nothing sent); 3 the edge refused it; a bus
with no edge answering is a one-line error (BusError)."""

from __future__ import annotations

import argparse
import sys

from configs.loader import to_dict
from edge_controller.missions import load_mission
from edgempc.bus_config import add_tool_arguments, tool_config
from edgempc.bus_query import send_mission
from edgempc.bus_session import open_session
from edgempc.exit_codes import EXIT_CONFIG, EXIT_FLIGHT
from edgempc.json_out import dumps


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("mission", help="mission name in configs/missions or a TOML path")
    add_tool_arguments(p)
    p.add_argument("--timeout", type=float, default=2.0, help="wait this long for the verdict, s")


def main(args: argparse.Namespace) -> int:
    mission = to_dict(load_mission(args.mission))  # a wrong file is refused here, not sent
    if args.vehicle == "*":
        print("mission: name one vehicle with --vehicle ID", file=sys.stderr)
        return EXIT_CONFIG
    cfg = tool_config(args)
    session = open_session(cfg)
    try:
        verdict = send_mission(session, args.vehicle, mission, cfg.key_prefix, args.timeout)
    finally:
        session.close()
    print(dumps(verdict))
    return 0 if verdict.get("accepted") else EXIT_FLIGHT
