"""`edgempc edge`: the edge controller process against a MAVLink vehicle, from its settings."""

from __future__ import annotations

import argparse
import platform
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

from configs.loader import ConfigError
from edgempc import cpus
from edgempc import priority as edgempc_priority
from edgempc.exit_codes import EXIT_FLIGHT
from edgempc.heap import freeze_heap
from edgempc.run_settings import RunSettings, settings_of
from edgempc.settings_io import as_metadata, boot_id, versions


def main(args: argparse.Namespace) -> int:
    from edge_controller.mission_download import FROM_VEHICLE

    cpus.pin(getattr(args, "cpu", None))  # first: the threads started later inherit it
    # from-vehicle[:TEMPLATE]: the vehicle's points, flown with the speed, acceptance and
    # timings of TEMPLATE (a mission name or file; default the waypoints mission).
    name, _, template = str(getattr(args, "mission", None) or "").partition(":")
    from_vehicle = name == FROM_VEHICLE
    if from_vehicle:
        args.mission = template or "waypoints"
    settings = settings_of(args)
    priority = getattr(args, "priority", "normal")
    k = getattr(args, "vehicles", None)
    if k is not None:  # a fleet's process, also of one vehicle: OUT/vehicle_<i> folders
        if args.peer is not None:
            raise ConfigError("--peer names one vehicle's address: not with --vehicles")
        if args.standby:
            raise ConfigError("--standby follows one vehicle's edge: not with --vehicles")
        return run_edges(settings, k, args.connect, args.out, args.settings, priority)
    role = Role(args.standby, args.edge_id, args.link_id)
    return run_edge(
        settings, args.connect, args.out, _peer_address(args.peer), args.settings, role,
        mission_from_vehicle=from_vehicle, foxglove_port=getattr(args, "foxglove", None),
        priority=priority,
    )  # fmt: skip


@dataclass(frozen=True)
class Role:
    """Which edge this is (edgempc/failover.py): a hot standby or not, its name on the bus
    (None: "edge", the log edge.mcap) and its signing link id (None: 0, or 1 for a standby)."""

    standby: bool = False
    edge_id: str | None = None
    link_id: int | None = None

    @property
    def name(self) -> str:
        return self.edge_id or "edge"

    @property
    def signing_link_id(self) -> int:
        return self.link_id if self.link_id is not None else int(self.standby)


def _peer_address(text: str | None) -> tuple[str, int] | None:
    """--peer HOST:PORT -> (host, port), or a one-line error."""
    if text is None:
        return None
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) <= 65535:
        raise ConfigError(f"--peer {text!r}: expected HOST:PORT, e.g. 192.168.1.20:14580")
    return host, int(port)


def _open_bus(settings: RunSettings, role: Role = Role()):
    """The Zenoh bus if enabled, holding our "active" token; None when it is off, or when
    another edge already flies the vehicle (then we stand by). A failure to open is an error."""
    if not settings.bus.enabled:
        return None
    from edgempc import failover
    from edgempc.bus import EdgeBus

    name = settings.vehicle_id or f"vehicle{settings.controller.target_system}"
    bus = EdgeBus(name, settings.bus, source=role.name)
    prefix = settings.bus.key_prefix
    others = failover.active_edges(bus.session, prefix, name) - {role.name}
    if others:
        print(f"edge {role.name}: {sorted(others)[0]} flies {name}: standing by",
              file=sys.stderr, flush=True)  # fmt: skip
        bus.close()
        return None
    bus.token = failover.declare(bus.session, prefix, name, failover.ACTIVE, role.name)
    return bus


def run_edge(
    settings: RunSettings,
    connect: str,
    out: str | Path | None = None,
    peer: tuple[str, int] | None = None,
    settings_file: str | Path | None = None,
    role: Role = Role(),
    mission_from_vehicle: bool = False,
    foxglove_port: int | None = None,
    priority: str = "normal",
) -> int:
    from edgempc import failover
    from edgempc.runs import ensure_dir

    if out:
        ensure_dir(Path(out))  # not cleared: under `fly` the vehicle writes there too
    stop = threading.Event()
    current: list = []

    def _on_signal(signum: int, _frame: object) -> None:
        stop.set()
        for node in current:
            node.stop()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)

    def build(bus=None):
        node, close = _build_node(
            settings, connect, out, peer, settings_file, role, bus, mission_from_vehicle,
            foxglove_port,
        )  # fmt: skip
        current[:] = [node]
        return node, close

    bus = None
    if role.standby:
        failover.check_standby_bus(settings.bus)
    else:
        bus = _open_bus(settings, role)
    if role.standby or (settings.bus.enabled and bus is None):
        return failover.run_standby(settings, build, role.name, stop, _progress)
    node, close = build(bus)
    edgempc_priority.apply(priority, "edge", settings.lockstep.enabled)
    freeze_heap()
    try:
        result = node.run()
    finally:
        if bus is not None:
            failover.publish_end(bus, node.result)
            bus.close()
    close()
    if out and not (Path(out) / "vehicle.mcap").exists():
        _write_summary(Path(out))  # beside a vehicle log, the report joining both writes it
    return 0 if result.completed else EXIT_FLIGHT


def _progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _build_node(
    settings,
    connect,
    out,
    peer,
    settings_file,
    role: Role,
    bus,
    mission_from_vehicle=False,
    foxglove_port=None,
):
    """The edge's node on its own link and log, and how to close both."""
    from edge_controller.node import EdgeNode
    from edgempc.failover import log_path
    from mavlink_bridge.endpoint import MavEndpoint
    from mavlink_bridge.faulty_link import FaultyLink
    from mavlink_bridge.link import open_link
    from runlog.writer import McapLog

    cfg, mission, faults = settings.controller, settings.mission, settings.link
    link = open_link(connect, peer=peer)
    lockstep_delays = lockstep_delays_s(settings)
    if lockstep_delays is None and faults.enabled:
        link = FaultyLink(link, faults)
    ep = MavEndpoint(link, cfg.system_id, cfg.component_id, edge_signing(settings, role))
    if mission_from_vehicle:
        settings = _with_vehicle_mission(settings, ep)
        mission = settings.mission
    metadata = edge_metadata(settings, connect, settings_file)
    metadata["run"] |= {"edge_id": role.name, "standby": str(role.standby).lower()}
    run_log = McapLog(log_path(out, role.edge_id), metadata=metadata) if out else None
    if foxglove_port is not None:
        from edgempc.foxglove_live import serving

        run_log = serving(run_log, foxglove_port)
    node = EdgeNode(
        cfg, mission, ep, run_log,
        cut_s=settings.duration_cut_s, bus=bus, bus_metadata=metadata,
        lockstep_delays_s=lockstep_delays,
    )  # fmt: skip

    def close() -> None:
        if run_log is not None:
            run_log.close()
        ep.close()

    return node, close


def _write_summary(out: Path) -> None:
    """summary.json of the edge's log alone; a failure to write it is said, not raised (the
    flight is over and its log is whole)."""
    from edgempc.report import write_summary
    from runlog.reader import LogError

    try:
        write_summary(out)
    except (OSError, LogError, ValueError, KeyError) as exc:
        print(f"edge: summary.json not written: {exc}", file=sys.stderr)


def _with_vehicle_mission(settings: RunSettings, ep) -> RunSettings:
    """The settings with the mission downloaded from the vehicle (checked like any mission)."""
    import dataclasses

    from edge_controller.mission_download import mission_from_vehicle
    from edgempc.settings_io import check_geofence

    cfg = settings.controller
    try:
        mission = mission_from_vehicle(
            settings.mission, ep, (cfg.target_system, cfg.target_component)
        )
        check_geofence(mission, settings.failsafe, None, settings.duration_cut_s)
    except BaseException:
        ep.close()
        raise
    print(f"edge: mission from the vehicle: {len(mission.waypoints_m)} waypoints", file=sys.stderr)
    return dataclasses.replace(settings, mission=mission)


def run_edges(
    settings: RunSettings,
    k: int,
    connect: str,
    out: str | Path | None = None,
    settings_file: str | Path | None = None,
    priority: str = "normal",
) -> int:
    """K vehicles from this process (edge_controller.fleet.FleetEdge): vehicle i (1-based)
    flies `run_settings.member_settings` (target system i, its own seeds) on the i-th port from
    `connect`'s (PX4's multi-vehicle convention), logging to OUT/vehicle_<i>/edge.mcap, all
    logs on one writer thread. Exit 0 when every vehicle completed its mission."""
    from edge_controller.fleet import FleetEdge
    from edge_controller.node import EdgeNode
    from edgempc.run_settings import member_settings
    from edgempc.runs import ensure_dir
    from mavlink_bridge.endpoint import MavEndpoint
    from mavlink_bridge.faulty_link import FaultyLink
    from mavlink_bridge.link import nth_connection, open_link
    from runlog.writer import LogGroup, McapLog

    if settings.lockstep.enabled:
        raise ConfigError("--vehicles with lockstep is not supported: fly the fleet in real time")
    group = LogGroup("edge logs")
    nodes, buses, logs, endpoints = [], [], [], []
    for i in range(k):
        sysid = i + 1
        mine = member_settings(settings, sysid, settings_file)
        conn = nth_connection(connect, i)
        link = open_link(conn)
        if mine.link.enabled:
            link = FaultyLink(link, mine.link)
        ep = MavEndpoint(link, mine.controller.system_id, mine.controller.component_id,
                         edge_signing(mine))  # fmt: skip
        endpoints.append(ep)
        metadata = edge_metadata(mine, conn, settings_file)
        run_log = None
        if out:
            folder = Path(out) / f"vehicle_{sysid}"
            ensure_dir(folder)
            run_log = McapLog(folder / "edge.mcap", metadata=metadata, group=group)
            logs.append(run_log)
        bus = _open_bus(mine)
        buses.append(bus)
        nodes.append(
            EdgeNode(
                mine.controller,
                mine.mission,
                ep,
                run_log,
                cut_s=mine.duration_cut_s,
                bus=bus,
                bus_metadata=metadata,
                progress=lambda text, i=sysid: print(f"[{i}] {text}", file=sys.stderr, flush=True),
            )  # fmt: skip
        )
    # Helper threads (log writers, landings) hand the interpreter back within 1 ms, not 5.
    sys.setswitchinterval(0.001)
    fleet = FleetEdge(nodes)

    def _on_signal(signum: int, _frame: object) -> None:
        fleet.stop()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    edgempc_priority.apply(priority, "edge")
    freeze_heap()
    try:
        results = fleet.run()
    finally:
        for bus in buses:
            if bus is not None:
                bus.close()
    for log in logs:
        log.close()
    for ep in endpoints:
        ep.close()
    return 0 if all(r.completed for r in results) else EXIT_FLIGHT


def lockstep_delays_s(settings: RunSettings) -> tuple[float, float, float] | None:
    """Lockstep: the (d1, d2, d_down) the vehicle simulates, s (we only expect the link's mean
    delays); None in real time."""
    if not settings.lockstep.enabled:
        return None
    faults = settings.link
    return (
        faults.uplink.delay_ms / 1000.0,
        settings.lockstep.d2_ms / 1000.0,
        faults.downlink.delay_ms / 1000.0,
    )


def edge_signing(settings: RunSettings, role: Role = Role()):
    """The run's key with this edge's own link id (two edges of one vehicle: two streams)."""
    from mavlink_bridge.signing import SigningKey, load_key

    if not settings.signing_key:
        return None
    return SigningKey(load_key(settings.signing_key), link_id=role.signing_link_id)


def edge_metadata(
    settings: RunSettings, connect: str, settings_file: str | Path | None
) -> dict[str, dict]:
    """What edge.mcap says of its run (replay --refly flies it again from this)."""
    return {
        "controller_config": as_metadata(settings.controller),
        "link_faults": as_metadata(settings.link),
        "mission": as_metadata(settings.mission),
        "run_settings": as_metadata(settings),
        "run": {
            "host": platform.node(),
            "boot_id": boot_id(),
            "connect": connect,
            "duration_cut_s": str(settings.duration_cut_s),
            "lockstep": str(settings.lockstep.enabled).lower(),
            "settings_file": str(settings_file or ""),
            "argv": " ".join(sys.argv),
        },
        "versions": versions(),
    }
