"""The settings of one run, resolved once from the TOML files and the flags, frozen.

`edgempc fly` (and a fleet, per vehicle) resolves them in the parent, writes them into the run
folder as `settings.json` (also the run's record) and starts `edgempc edge --settings FILE` and
`edgempc vehicle --settings FILE`, which read them and resolve nothing. A child started by hand
with today's flags resolves the same object from its own flags (`settings_of`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from configs.loader import ConfigError, from_dict, to_dict
from edge_controller.missions import MissionConfig, check_cut_s, load_mission
from edge_controller.settings import ControllerConfig
from edgempc.bus_config import BusConfig, load_bus_config
from edgempc.json_out import dumps
from edgempc.settings_io import (
    check_geofence,
    controller_config,
    failsafe_config,
    link_faults,
    vehicle_config,
)
from failsafe.monitor import FailsafeConfig
from mavlink_bridge.fault_settings import LinkFaults
from vehicle_sim.settings import VehicleConfig

DEFAULT_MISSION = "circle"
SETTINGS_FILE = "settings.json"
LOCKSTEP_PHYSICS = ("compiled", "python")
LOCKSTEP_PROCESSES = ("one", "two")


@dataclass(frozen=True)
class LockstepSettings:
    """Sim time waits for the controller; the vehicle simulates the link's delays."""

    enabled: bool = False
    # The solve time a lockstep period charges (the real one costs no sim time): of the order
    # of a warm RTI solve at the default horizon (`python -m bench.mpc` measures it). The bound
    # (below the control period) is lockstep.check_d2_s's.
    d2_ms: float = 2.0
    # The truth model's periods compiled (CasADi) or stepped in Python (the benchmark's
    # baseline; same dynamics).
    physics: Literal["compiled", "python"] = "compiled"
    # `fly`: vehicle and edge take turns in one process over the in-memory link (real codec;
    # edgempc.inprocess), or run as two processes over UDP on loopback. Same flight.
    processes: Literal["one", "two"] = "one"

    def __post_init__(self) -> None:
        check_d2_ms(self.d2_ms)
        if self.physics not in LOCKSTEP_PHYSICS:
            raise ValueError(
                f"physics must be one of {list(LOCKSTEP_PHYSICS)}, got {self.physics!r}"
            )
        if self.processes not in LOCKSTEP_PROCESSES:
            raise ValueError(
                f"processes must be one of {list(LOCKSTEP_PROCESSES)}, got {self.processes!r}"
            )


def check_d2_ms(value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
        raise ValueError(f"must be a finite number of ms >= 0, got {value!r}")


@dataclass(frozen=True)
class RunSettings:
    controller: ControllerConfig
    vehicle: VehicleConfig
    failsafe: FailsafeConfig
    link: LinkFaults
    bus: BusConfig  # `enabled` already holds `--bus on/off`
    mission: MissionConfig
    lockstep: LockstepSettings = field(default_factory=LockstepSettings)
    duration_cut_s: float | None = None  # the trajectory phase cut to this (`--duration`)
    signing_key: str | None = None  # key file path; the vehicle falls back to its config's
    vehicle_id: str | None = None  # the edge's name on the bus (default vehicle<target_system>)

    def __post_init__(self) -> None:
        if self.duration_cut_s is not None:
            check_cut_s(self.duration_cut_s)


def resolve(
    *,
    mission: str | Path | None = None,
    horizon: int | None = None,
    rate_hz: float | None = None,
    solver: str | None = None,
    compensation: bool | None = None,
    schedule: str | None = None,
    disturbance_model: bool | None = None,
    controller_file: str | Path | None = None,
    vehicle_file: str | Path | None = None,
    failsafe_file: str | Path | None = None,
    link_file: str | Path | None = None,
    uplink: dict[str, float | None] | None = None,
    downlink: dict[str, float | None] | None = None,
    blackouts: list[str] | None = None,
    spikes: list[str] | None = None,
    seed: int | None = None,
    sensor_noise: bool | None = None,
    bus_file: str | Path | None = None,
    bus: bool | None = None,
    vehicle_id: str | None = None,
    signing_key: str | None = None,
    duration_cut_s: float | None = None,
    lockstep: bool = False,
    lockstep_d2_ms: float | None = None,
    lockstep_physics: str | None = None,
    lockstep_processes: str | None = None,
) -> RunSettings:
    """The files (configs/ defaults where none is given), then these overrides (None: the
    file's value). Every error is a ConfigError naming the file or the flag."""
    bus_cfg = load_bus_config(bus_file)
    if bus is not None:
        bus_cfg = dataclasses.replace(bus_cfg, enabled=bus)
    step = LockstepSettings()
    try:
        step = LockstepSettings(
            enabled=lockstep,
            d2_ms=step.d2_ms if lockstep_d2_ms is None else lockstep_d2_ms,
            physics=lockstep_physics or step.physics,  # type: ignore[arg-type]
            processes=lockstep_processes or step.processes,  # type: ignore[arg-type]
        )
        return RunSettings(
            controller=controller_config(
                controller_file, horizon, rate_hz, solver, compensation, schedule, disturbance_model
            ),
            vehicle=vehicle_config(vehicle_file, seed, sensor_noise),
            failsafe=failsafe_config(failsafe_file),
            link=link_faults(link_file, uplink, downlink, blackouts, seed, spikes),
            bus=bus_cfg,
            mission=load_mission(str(mission or DEFAULT_MISSION)),
            lockstep=step,
            duration_cut_s=duration_cut_s,
            signing_key=signing_key,
            vehicle_id=vehicle_id,
        )
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"command line: {exc}") from None


# ---- from `edgempc fly|edge|vehicle` flags --------------------------------------------------
def on_off(value: str | None) -> bool | None:
    return None if value is None else value == "on"


_LINK_KEYS = ("delay_ms", "jitter_ms", "loss")
# Every flag (argparse dest) that is a setting of the run: `--settings` holds them all.
SETTINGS_DESTS = (
    "mission", "horizon", "rate", "solver", "compensation", "schedule", "disturbance_model",
    "controller_config",
    "vehicle_config", "failsafe_config", "link_config", "blackout", "delay_spike", "seed",
    "sensor_noise", "bus_config", "bus", "vehicle_id", "signing_key", "duration", "lockstep",
    "lockstep_d2_ms", "lockstep_physics", "lockstep_processes", "lockstep_rate",
    *(f"{side}_{k}" for side in ("uplink", "downlink") for k in _LINK_KEYS),
)  # fmt: skip


def from_args(args: argparse.Namespace) -> RunSettings:
    """The settings a parsed `fly`, `edge` or `vehicle` command line asks for (a flag the
    command does not have counts as not given)."""

    def get(name: str) -> Any:
        return getattr(args, name, None)

    def side(name: str) -> dict[str, float | None]:
        return {k: get(f"{name}_{k}") for k in _LINK_KEYS}

    # A hand-started lockstep vehicle is told the control rate it steps at.
    rate = get("rate") if get("rate") is not None else get("lockstep_rate")
    return resolve(
        mission=get("mission"),
        horizon=get("horizon"),
        rate_hz=rate,
        solver=get("solver"),
        compensation=on_off(get("compensation")),
        schedule=get("schedule"),
        disturbance_model=on_off(get("disturbance_model")),
        controller_file=get("controller_config"),
        vehicle_file=get("vehicle_config"),
        failsafe_file=get("failsafe_config"),
        link_file=get("link_config"),
        uplink=side("uplink"),
        downlink=side("downlink"),
        blackouts=get("blackout"),
        spikes=get("delay_spike"),
        seed=get("seed"),
        sensor_noise=on_off(get("sensor_noise")),
        bus_file=get("bus_config"),
        bus=on_off(get("bus")),
        vehicle_id=get("vehicle_id"),
        signing_key=get("signing_key"),
        duration_cut_s=get("duration"),
        lockstep=bool(get("lockstep")) or get("lockstep_rate") is not None,
        lockstep_d2_ms=get("lockstep_d2_ms"),
        lockstep_physics=get("lockstep_physics"),
        lockstep_processes=get("lockstep_processes"),
    )


def settings_of(args: argparse.Namespace) -> RunSettings:
    """A child's settings: its `--settings` file as written, or else resolved from its flags."""
    path = getattr(args, "settings", None)
    if path is None:
        return from_args(args)
    given = [d for d in SETTINGS_DESTS if getattr(args, d, None) not in (None, False)]
    if given:
        flag = "--" + given[0].replace("_", "-")
        raise ConfigError(f"--settings {path} holds every setting of the run: drop {flag}")
    return read_settings(path)


def pair_settings(settings: RunSettings, sysid: int) -> RunSettings:
    """Vehicle `sysid`'s copy of the fleet's settings: its MAVLink ids, and its seeds moved on
    by sysid - 1 so that the fleet's wind, noise and link faults differ between vehicles."""
    step = sysid - 1
    return dataclasses.replace(
        settings,
        vehicle=dataclasses.replace(
            settings.vehicle, system_id=sysid, seed=settings.vehicle.seed + step
        ),
        controller=dataclasses.replace(settings.controller, target_system=sysid),
        link=dataclasses.replace(settings.link, seed=settings.link.seed + step),
    )


# ---- the file ------------------------------------------------------------------------------
def member_settings(
    settings: RunSettings, sysid: int, settings_file: str | Path | None = None
) -> RunSettings:
    """Vehicle `sysid`'s settings in a fleet flown by one process: the
    `vehicle_<sysid>/settings.json` beside the fleet's `settings_file` when there is one (what
    `fly --vehicles` resolved for it), else `pair_settings`."""
    if settings_file is not None:
        path = Path(settings_file).parent / f"vehicle_{sysid}" / SETTINGS_FILE
        if path.exists():
            return read_settings(path)
    return pair_settings(settings, sysid)


def settings_text(settings: RunSettings) -> str:
    return dumps(to_dict(settings), indent=True) + "\n"


def write_settings(settings: RunSettings, folder: Path) -> Path:
    path = Path(folder) / SETTINGS_FILE
    path.write_text(settings_text(settings))
    return path


def read_settings(path: str | Path) -> RunSettings:
    """The settings `write_settings` wrote; any other file is a ConfigError naming it."""
    path = Path(path)
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    except ValueError as exc:  # JSON or UTF-8
        raise ConfigError(f"{path}: not a settings.json of edgempc ({exc})") from None
    return from_dict(RunSettings, data, where=str(path))


# ---- checks before a flight ----------------------------------------------------------------
def check_plan_length(settings: RunSettings) -> None:
    """The edge's plans are read with the vehicle's plan_length_s (the message carries no
    per-point times): the two must agree when plans are sent."""
    ctrl, fs = settings.controller, settings.failsafe
    if ctrl.plan_rate_hz > 0 and abs(ctrl.plan_length_s - fs.plan_length_s) > 1e-9:
        raise ConfigError(
            f"controller plan_length_s ({ctrl.plan_length_s:g} s) must equal the failsafe's "
            f"plan_length_s ({fs.plan_length_s:g} s): the vehicle reads the edge's plans with it"
        )


def check_flyable(settings: RunSettings, failsafe_file: str | Path | None = None) -> None:
    """What `fly` refuses before any process starts: a lockstep the rates cannot step, a
    mission that leaves the geofence, a key file that cannot be used."""
    ctrl, params = settings.controller, settings.vehicle.params
    if settings.lockstep.enabled:
        from vehicle_sim.lockstep import LockstepError, check_d2_s

        if ctrl.schedule != "state":
            raise ConfigError(
                f"--lockstep steps on each state the vehicle sends: schedule {ctrl.schedule!r} "
                "is for real time (use --schedule state or leave it out)"
            )

        per = params.physics_rate_hz / ctrl.rate_hz
        if abs(per - round(per)) > 1e-9:
            raise ConfigError(
                f"--lockstep needs the physics rate ({params.physics_rate_hz:g} Hz) to be a "
                f"whole multiple of the control rate ({ctrl.rate_hz:g} Hz)"
            )
        try:
            check_d2_s(settings.lockstep.d2_ms / 1000.0, ctrl.rate_hz)
        except LockstepError as exc:
            raise ConfigError(f"--lockstep-d2-ms: {exc}") from None
    check_geofence(settings.mission, settings.failsafe, failsafe_file, settings.duration_cut_s)
    check_plan_length(settings)
    if settings.signing_key:
        from mavlink_bridge.signing import load_key

        load_key(settings.signing_key)
