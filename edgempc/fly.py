"""`edgempc fly`: the embedded default. Both processes on loopback, real UDP, real time, a report.

The vehicle and the edge run as two child processes, exactly as `edgempc vehicle` and
`edgempc edge` would on two hosts; this module only starts them, waits, stops them and reports.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

from configs.loader import ConfigError
from edge_controller.missions import load_mission
from edgempc.runs import prepare_run_dir
from edgempc.settings_io import (
    check_geofence,
    controller_config,
    failsafe_config,
    vehicle_config,
)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_run_dir(mission: str, horizon: int, rate_hz: float) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}_{Path(mission).stem}_N{horizon}_{rate_hz:g}hz"


def _opt(flag: str, value: object) -> list[str]:
    return [] if value is None else [flag, str(value)]


def _pin_apart(*pids: int) -> None:
    """Lockstep: each process on a CPU of its own, for the whole run. The two take turns and
    spin while they wait; left to the scheduler they were moved between CPUs and preempted
    by each other's threads: 5 % of the periods took over 3 ms, and those cost 17 % of the
    run's wall time beyond the median period; pinned, 2 % and 6 %. Not done with fewer CPUs
    than processes."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(cpus) < len(pids):
        return
    for pid, cpu in zip(pids, cpus, strict=False):
        with contextlib.suppress(OSError):  # exited already: its own error is what matters
            os.sched_setaffinity(pid, {cpu})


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
    # Validate everything here first: a typo should fail before any process starts.
    from edgempc.cli import on_off

    ctrl = controller_config(
        args.controller_config, args.horizon, args.rate, args.solver, on_off(args.compensation)
    )
    vcfg = vehicle_config(args.vehicle_config, args.seed, on_off(args.sensor_noise))
    per = vcfg.params.physics_rate_hz / ctrl.rate_hz
    if args.lockstep and abs(per - round(per)) > 1e-9:
        raise ConfigError(
            f"--lockstep needs the physics rate ({vcfg.params.physics_rate_hz:g} Hz) to be a whole "
            f"multiple of the control rate ({ctrl.rate_hz:g} Hz)"
        )
    if args.lockstep:
        from vehicle_sim.lockstep import LockstepError, check_d2_s

        try:
            check_d2_s(args.lockstep_d2_ms / 1000.0, ctrl.rate_hz)
        except LockstepError as exc:
            raise ConfigError(f"--lockstep-d2-ms: {exc}") from None
    fs_cfg = failsafe_config(args.failsafe_config)
    check_geofence(load_mission(args.mission), fs_cfg, args.failsafe_config, args.duration)
    from edgempc.cli import link_faults_from_args

    link_faults_from_args(args)
    from edgempc.bus import load_bus_config

    load_bus_config(args.bus_config)
    if args.signing_key:
        from mavlink_bridge.signing import load_key

        load_key(args.signing_key)  # a bad key file fails here, before any process starts

    run_dir = (
        Path(args.out)
        if args.out
        else default_run_dir(args.mission, ctrl.mpc.horizon, ctrl.rate_hz)
    )
    prepare_run_dir(run_dir, force=args.force)  # last: it clears an old run of ours
    port = args.port or free_udp_port()
    py = [sys.executable, "-m", "edgempc.cli"]
    vehicle_cmd = py + ["vehicle", "--connect", f"udpout:127.0.0.1:{port}", "--out", str(run_dir)]
    vehicle_cmd += _opt("--vehicle-config", args.vehicle_config) + _opt(
        "--failsafe-config", args.failsafe_config
    )
    vehicle_cmd += _opt("--seed", args.seed) + _opt("--signing-key", args.signing_key)
    vehicle_cmd += _opt("--sensor-noise", args.sensor_noise)
    link_flags = _opt("--link-config", args.link_config) + _opt("--seed", args.seed)
    for side in ("uplink", "downlink"):
        for key in ("delay_ms", "jitter_ms", "loss"):
            flag = f"--{side}-{key.replace('_', '-')}"
            link_flags += _opt(flag, getattr(args, f"{side}_{key}"))
    for window in args.blackout or []:
        link_flags += ["--blackout", window]
    for spike in args.delay_spike or []:
        link_flags += ["--delay-spike", spike]
    link_flags += ["--lockstep-d2-ms", str(args.lockstep_d2_ms)]
    link_flags += ["--lockstep-physics", args.lockstep_physics]
    if args.lockstep:
        # The vehicle simulates the link in sim time; the edge only needs its expected delays.
        vehicle_cmd += ["--lockstep-rate", str(ctrl.rate_hz)] + link_flags
    edge_cmd = py + [
        "edge",
        "--connect",
        f"udpin:127.0.0.1:{port}",
        "--out",
        str(run_dir),
        "--mission",
        args.mission,
    ]
    edge_cmd += (
        _opt("--horizon", args.horizon) + _opt("--rate", args.rate) + _opt("--solver", args.solver)
    )
    edge_cmd += _opt("--duration", args.duration) + _opt(
        "--controller-config", args.controller_config
    )
    edge_cmd += _opt("--signing-key", args.signing_key) + _opt("--compensation", args.compensation)
    edge_cmd += _opt("--bus", args.bus) + _opt("--bus-config", args.bus_config)
    edge_cmd += link_flags + (["--lockstep"] if args.lockstep else [])

    print(f"edgempc fly: run folder {run_dir} (UDP port {port})", file=sys.stderr, flush=True)
    with (run_dir / "vehicle.log").open("w") as vlog:
        # The edge binds first so the vehicle's first heartbeat is not lost to a closed port.
        edge = subprocess.Popen(edge_cmd)
        time.sleep(0.3)
        vehicle = subprocess.Popen(vehicle_cmd, stderr=vlog)
        if args.lockstep:
            _pin_apart(edge.pid, vehicle.pid)
        interrupted = False
        try:
            edge_rc = edge.wait()
        except KeyboardInterrupt:
            interrupted = True
            edge_rc = _stop(edge)
        _stop(vehicle)

    from edgempc.report import write_report
    from runlog.reader import LogError

    try:
        summary = write_report(run_dir)
    except LogError as exc:
        print(f"edgempc fly: no report: {exc} (see {run_dir / 'vehicle.log'})", file=sys.stderr)
        return 130 if interrupted else 1
    t = summary.get("tracking", {})
    print(
        f"edgempc fly: {summary['mission']} completed={summary['completed']} "
        f"rms={t.get('rms_m', float('nan')):.3f} m max={t.get('max_m', float('nan')):.3f} m "
        f"solve p50={summary['solve_ms']['p50']:.2f} ms p99={summary['solve_ms']['p99']:.2f} ms",
        file=sys.stderr,
    )
    print(f"report: {run_dir / 'report.md'}")
    if interrupted:
        return 130
    return 0 if edge_rc == 0 else edge_rc
