"""`edgempc vehicle`: the simulated vehicle process (a MAVLink endpoint) from its settings."""

from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path

from configs.loader import ConfigError
from edgempc.heap import freeze_heap
from edgempc.run_settings import RunSettings, settings_of
from edgempc.settings_io import as_metadata, boot_id, versions


def main(args: argparse.Namespace) -> int:
    return run_vehicle(settings_of(args), args.connect, args.out, args.max_sim_s, args.settings)


def run_vehicle(
    settings: RunSettings,
    connect: str,
    out: str | Path | None = None,
    max_sim_s: float | None = None,
    settings_file: str | Path | None = None,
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
    if settings.lockstep.enabled:
        server = lockstep_vehicle(settings, ep, run_log)
    else:
        server = VehicleServer(cfg, fs_cfg, ep, run_log)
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
