"""`edgempc vehicle`: the simulated vehicle process (a MAVLink endpoint) from its settings."""

from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path

from configs.loader import ConfigError
from edgempc import cpus
from edgempc import priority as edgempc_priority
from edgempc.heap import freeze_heap
from edgempc.run_settings import RunSettings, settings_of
from edgempc.settings_io import as_metadata, boot_id, versions

# A fleet's vehicles share one loop: a socket read hands it at most this many datagrams of one
# vehicle, so a flood at one vehicle's port holds the loop for a few decodes between the
# others' ticks, and the rest waits in (or overflows) that vehicle's own socket buffer.
FLEET_READ_BATCH = 4


def main(args: argparse.Namespace) -> int:
    cpus.pin(getattr(args, "cpu", None))  # first: the threads started later inherit it
    k = getattr(args, "vehicles", None)
    priority = getattr(args, "priority", "normal")
    if k is not None:  # a fleet's process, also of one vehicle: OUT/vehicle_<i> folders
        return run_vehicles(
            settings_of(args), k, args.connect, args.out, args.max_sim_s, args.settings,
            priority,
        )  # fmt: skip
    return run_vehicle(
        settings_of(args), args.connect, args.out, args.max_sim_s, args.settings,
        foxglove_port=getattr(args, "foxglove", None), priority=priority,
    )  # fmt: skip


def run_vehicles(
    settings: RunSettings,
    k: int,
    connect: str,
    out: str | Path | None = None,
    max_sim_s: float | None = None,
    settings_file: str | Path | None = None,
    priority: str = "normal",
) -> int:
    """K vehicles in this process (vehicle_sim.realtime.VehicleFleet): vehicle i (1-based)
    flies `run_settings.member_settings` (system id i, its own seeds) on the i-th port from
    `connect`'s (PX4's convention), logging to OUT/vehicle_<i>/vehicle.mcap."""
    from edgempc.run_settings import member_settings
    from edgempc.runs import ensure_dir
    from mavlink_bridge.endpoint import MavEndpoint
    from mavlink_bridge.link import nth_connection, open_link
    from runlog.writer import LogGroup, McapLog
    from vehicle_sim.realtime import VehicleFleet, VehicleServer, serve

    if settings.lockstep.enabled:
        raise ConfigError("--vehicles with lockstep is not supported: fly the fleet in real time")
    servers = []
    group = LogGroup("vehicle logs")  # one writer thread for the K logs
    for i in range(k):
        sysid = i + 1
        mine = member_settings(settings, sysid, settings_file)
        conn = nth_connection(connect, i)
        link = open_link(conn, max_batch=FLEET_READ_BATCH)
        ep = MavEndpoint(link, sysid, mine.vehicle.component_id, vehicle_signing(mine))
        run_log = None
        if out:
            folder = Path(out) / f"vehicle_{sysid}"
            ensure_dir(folder)
            metadata = vehicle_metadata(mine, conn, settings_file)
            run_log = McapLog(folder / "vehicle.mcap", metadata=metadata, group=group)
        server = VehicleServer(mine.vehicle, mine.failsafe, ep, run_log)
        servers.append(server)
        print(
            f"vehicle: sysid {sysid} on {conn}, local UDP port {getattr(link, 'local_port', '-')}",
            file=sys.stderr,
            flush=True,
        )
    stagger_streams([s.core for s in servers])
    # Helper threads (log writers, landings) hand the interpreter back within 1 ms, not 5.
    sys.setswitchinterval(0.001)
    edgempc_priority.apply(priority, "vehicle")
    freeze_heap()
    serve(VehicleFleet(servers), max_sim_s=max_sim_s)
    for s in servers:
        s.ep.close()
    return 0


def stagger_streams(cores) -> None:
    """Spread K vehicles' telemetry over the ticks of one stream period, so that one process
    does not send (and the edge does not receive) all K states on the same tick."""
    from mavlink_bridge.messages import MSG_ID_LOCAL_POSITION_NED

    k = len(cores)
    for i, core in enumerate(cores):
        rate = core.stream_rate_hz(MSG_ID_LOCAL_POSITION_NED)
        ticks = max(1, round(core.p.physics_rate_hz / rate)) if rate > 0 else 1
        core.stream_phase = (i * ticks) // k


def run_vehicle(
    settings: RunSettings,
    connect: str,
    out: str | Path | None = None,
    max_sim_s: float | None = None,
    settings_file: str | Path | None = None,
    foxglove_port: int | None = None,
    priority: str = "normal",
) -> int:
    from edgempc.runs import ensure_dir
    from mavlink_bridge.endpoint import MavEndpoint
    from mavlink_bridge.link import open_link
    from runlog.writer import McapLog
    from vehicle_sim.realtime import VehicleServer, serve

    cfg, fs_cfg = settings.vehicle, settings.failsafe
    if out:
        ensure_dir(Path(out))  # not cleared: under `fly` the edge writes there too
    signing = vehicle_signing(settings)
    link = open_link(connect, max_batch=64, peer_silence_s=cfg.peer_silence_s)
    ep = MavEndpoint(link, cfg.system_id, cfg.component_id, signing)
    print(
        f"vehicle: sysid {cfg.system_id} on {connect}, local UDP port "
        f"{getattr(link, 'local_port', '-')}, signing {signing.fingerprint if signing else 'off'}",
        file=sys.stderr,
        flush=True,
    )
    run_log = None
    if out:
        metadata = vehicle_metadata(settings, connect, settings_file)
        run_log = McapLog(Path(out) / "vehicle.mcap", metadata=metadata)
    if foxglove_port is not None:
        from edgempc.foxglove_live import serving

        run_log = serving(run_log, foxglove_port)
    if settings.lockstep.enabled:
        server = lockstep_vehicle(settings, ep, run_log)
    else:
        server = VehicleServer(cfg, fs_cfg, ep, run_log)
    edgempc_priority.apply(priority, "vehicle", settings.lockstep.enabled)
    if isinstance(server, VehicleServer):
        server.spin_before_states = not edgempc_priority.cpus_awake()
    freeze_heap()
    serve(server, max_sim_s=max_sim_s)
    ep.close()
    return 0


def vehicle_signing(settings: RunSettings):
    """The vehicle's key (the run's, else its config's), or None: signing off."""
    from mavlink_bridge.signing import SigningKey, load_key

    key_file = settings.signing_key or settings.vehicle.signing_key_file
    if not key_file:
        return None
    # Unsigned is fine for what cannot move the vehicle: heartbeats and clock requests.
    return SigningKey(load_key(key_file), unsigned_allowed=frozenset({0, 111}))


def vehicle_metadata(
    settings: RunSettings, connect: str, settings_file: str | Path | None
) -> dict[str, dict]:
    """What vehicle.mcap says of its run."""
    return {
        "vehicle_config": as_metadata(settings.vehicle),
        "failsafe_config": as_metadata(settings.failsafe),
        "run_settings": as_metadata(settings),
        "run": {
            "host": platform.node(),
            "boot_id": boot_id(),
            "connect": connect,
            "seed": str(settings.vehicle.seed),
            "settings_file": str(settings_file or ""),
            "argv": " ".join(sys.argv),
        },
        "versions": versions(),
    }


def lockstep_vehicle(settings: RunSettings, ep, run_log, clock=None):
    """The lockstep runner of these settings; a rate it cannot step is a ConfigError."""
    import time

    from vehicle_sim.lockstep import LockstepError, LockstepVehicle

    try:
        return LockstepVehicle(
            settings.vehicle, settings.failsafe, ep, run_log,
            control_rate_hz=settings.controller.rate_hz,
            link=settings.link,
            d2_s=settings.lockstep.d2_ms / 1000.0,
            compiled_physics=settings.lockstep.physics == "compiled",
            clock=clock or time.monotonic_ns,
        )  # fmt: skip
    except LockstepError as exc:
        raise ConfigError(str(exc)) from None
