"""Resolve the settings a command runs with: config files plus command-line overrides."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import platform
from pathlib import Path
from typing import Any

from configs.loader import CONFIG_DIR, ConfigError, load, to_dict
from edge_controller.missions import MissionConfig, geofence_violation
from edge_controller.settings import ControllerConfig
from failsafe.monitor import FailsafeConfig
from mavlink_bridge.fault_settings import LinkFaults, parse_blackout, parse_spike
from vehicle_sim.disturbances import SensorNoiseConfig
from vehicle_sim.settings import VehicleConfig

DEFAULT_VEHICLE = CONFIG_DIR / "vehicle.toml"
DEFAULT_CONTROLLER = CONFIG_DIR / "controller.toml"
DEFAULT_FAILSAFE = CONFIG_DIR / "failsafe.toml"
DEFAULT_LINK = CONFIG_DIR / "link.toml"


def _replace(obj: Any, where: str, **changes: Any) -> Any:
    changes = {k: v for k, v in changes.items() if v is not None}
    if not changes:
        return obj
    try:
        return dataclasses.replace(obj, **changes)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def controller_config(
    path: str | Path | None = None,
    horizon: int | None = None,
    rate_hz: float | None = None,
    solver: str | None = None,
    compensation: bool | None = None,
    schedule: str | None = None,
    disturbance_model: bool | None = None,
) -> ControllerConfig:
    cfg = load(ControllerConfig, path or DEFAULT_CONTROLLER)
    cfg = dataclasses.replace(
        cfg,
        estimator=_replace(cfg.estimator, "--compensation", enabled=compensation),
        disturbance=_replace(cfg.disturbance, "--disturbance-model", enabled=disturbance_model),
    )
    mpc = _replace(cfg.mpc, "command line", horizon=horizon, solver=solver)
    cfg = _replace(cfg, "command line", rate_hz=rate_hz, schedule=schedule)
    # The warm start shifts and the fallback walks the plan by one control period.
    mpc = _replace(mpc, "controller", control_period_s=1.0 / cfg.rate_hz)
    return dataclasses.replace(cfg, mpc=mpc)


# `--sensor-noise on` when the file has none: plausible EKF-output noise for a small quadrotor,
# and what the edge's estimator assumes by default (EstimatorConfig).
DEFAULT_SENSOR_NOISE = SensorNoiseConfig(pos_std_m=0.02, vel_std_mps=0.05, att_std_rad=0.01)


VEHICLE_PRESETS = CONFIG_DIR / "vehicles"


def vehicle_file(name_or_path: str | Path | None) -> Path:
    """A vehicle TOML: a path, or the name of a preset in configs/vehicles (twin, mismatched,
    windy, sagging, ...); None: configs/vehicle.toml."""
    if name_or_path is None:
        return DEFAULT_VEHICLE
    text = str(name_or_path)
    preset = VEHICLE_PRESETS / f"{text}.toml"
    if "/" not in text and not text.endswith(".toml") and preset.is_file():
        return preset
    if "/" not in text and not text.endswith(".toml") and not Path(text).exists():
        names = ", ".join(sorted(p.stem for p in VEHICLE_PRESETS.glob("*.toml")))
        raise ConfigError(f"--vehicle-config {text}: no such file or preset ({names})")
    return Path(text)


def vehicle_config(
    path: str | Path | None = None, seed: int | None = None, sensor_noise: bool | None = None
) -> VehicleConfig:
    cfg = _replace(load(VehicleConfig, vehicle_file(path)), "command line", seed=seed)
    if sensor_noise is False:
        cfg = dataclasses.replace(cfg, noise=SensorNoiseConfig())
    elif sensor_noise and cfg.noise == SensorNoiseConfig():
        cfg = dataclasses.replace(cfg, noise=DEFAULT_SENSOR_NOISE)
    return cfg


def failsafe_config(path: str | Path | None = None) -> FailsafeConfig:
    return load(FailsafeConfig, path or DEFAULT_FAILSAFE)


def check_geofence(
    mission: MissionConfig,
    fs: FailsafeConfig,
    fs_path: str | Path | None = None,
    cut_s: float | None = None,
) -> None:
    """A mission whose reference leaves the vehicle's geofence (centred on the take-off point)
    is refused before take-off: flown, it would end in the fence's hold."""
    leaves = geofence_violation(mission, fs.geofence_radius_m, fs.geofence_max_alt_m, cut_s)
    if leaves:
        raise ConfigError(f"{leaves} (the fence of {fs_path or DEFAULT_FAILSAFE})")


def link_faults(
    path: str | Path | None = None,
    uplink: dict[str, float | None] | None = None,
    downlink: dict[str, float | None] | None = None,
    blackouts: list[str] | None = None,
    seed: int | None = None,
    spikes: list[str] | None = None,
) -> LinkFaults:
    """The link's faults: the file, then the flags (`--uplink-delay-ms` ... `--blackout`)."""
    faults = load(LinkFaults, path or DEFAULT_LINK)
    up = _replace(faults.uplink, "--uplink-* flags", **(uplink or {}))
    down = _replace(faults.downlink, "--downlink-* flags", **(downlink or {}))
    windows = faults.blackouts_s
    if blackouts:
        try:
            windows = tuple(parse_blackout(b) for b in blackouts)
        except ValueError as exc:
            raise ConfigError(f"--blackout: {exc}") from None
    spike_windows = faults.spikes_s
    if spikes:
        try:
            spike_windows = tuple(parse_spike(s) for s in spikes)
        except ValueError as exc:
            raise ConfigError(f"--delay-spike: {exc}") from None
    return _replace(
        faults,
        "link flags",
        uplink=up,
        downlink=down,
        blackouts_s=windows,
        spikes_s=spike_windows,
        seed=seed,
    )


def boot_id() -> str:
    """This kernel's boot id: processes that show the same one read the same CLOCK_MONOTONIC,
    whatever their host name or network namespace ("" where the kernel does not say)."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("edgempc", "casadi", "pymavlink", "numpy", "mcap", "filterpy", "eclipse-zenoh"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def as_metadata(obj: Any) -> dict[str, str]:
    """A settings tree as MCAP metadata: one JSON string under 'json', readable by tools."""
    return {"json": json.dumps(to_dict(obj))}
