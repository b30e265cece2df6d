"""`edgempc vehicle`: the simulated vehicle process (a MAVLink endpoint) from its settings."""

from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path

from configs.loader import ConfigError
from edgempc.heap import freeze_heap
from edgempc.run_settings import RunSettings, settings_of
from edgempc.settings_io import as_metadata, versions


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
    from mavlink_bridge.signing import SigningKey, load_key
    from runlog.writer import McapLog
    from vehicle_sim.realtime import VehicleServer, serve

    cfg, fs_cfg = settings.vehicle, settings.failsafe
    if out:
        ensure_dir(Path(out))  # not cleared: under `fly` the edge writes there too
    key_file = settings.signing_key or cfg.signing_key_file
    signing = None
    if key_file:
        # Unsigned is fine for what cannot move the vehicle: heartbeats and clock requests.
        signing = SigningKey(load_key(key_file), unsigned_allowed=frozenset({0, 111}))
    link = open_link(connect, max_batch=64)
    ep = MavEndpoint(link, cfg.system_id, cfg.component_id, signing)
    print(
        f"vehicle: sysid {cfg.system_id} on {connect}, local UDP port "
        f"{getattr(link, 'local_port', '-')}, signing {signing.fingerprint if signing else 'off'}",
        file=sys.stderr,
        flush=True,
    )
    run_log = None
    if out:
        run_log = McapLog(
            Path(out) / "vehicle.mcap",
            metadata={
                "vehicle_config": as_metadata(cfg),
                "failsafe_config": as_metadata(fs_cfg),
                "run_settings": as_metadata(settings),
                "run": {
                    "host": platform.node(),
                    "connect": connect,
                    "seed": str(cfg.seed),
                    "settings_file": str(settings_file or ""),
                    "argv": " ".join(sys.argv),
                },
                "versions": versions(),
            },
        )
    if settings.lockstep.enabled:
        from vehicle_sim.lockstep import LockstepError, LockstepVehicle

        try:
            server = LockstepVehicle(
                cfg, fs_cfg, ep, run_log,
                control_rate_hz=settings.controller.rate_hz,
                link=settings.link,
                d2_s=settings.lockstep.d2_ms / 1000.0,
                compiled_physics=settings.lockstep.physics == "compiled",
            )  # fmt: skip
        except LockstepError as exc:
            raise ConfigError(str(exc)) from None
    else:
        server = VehicleServer(cfg, fs_cfg, ep, run_log)
    freeze_heap()
    serve(server, max_sim_s=max_sim_s)
    ep.close()
    return 0
