"""`edgempc replay RUN --refly`: fly a recorded mission again in lockstep (in one process,
edgempc.inprocess), with the run's own seed, link conditions and settings (or another
controller config), and compare side by side.

Everything the new flight needs comes from the two logs' metadata (the settings as JSON, the
seed, the trajectory cut), so a run folder explains and reproduces itself. A lockstep run flown
again with its own settings reproduces its trajectory exactly; a real-time run cannot be (its
timing came from a busy machine), so the comparison then shows how close the lockstep model is.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from configs.toml_writer import dump_toml
from edgempc.runs import ensure_dir, fly_cell
from runlog.reader import LogError, RunLog, read_log


def _meta(log: RunLog, name: str) -> dict[str, Any]:
    entry = log.metadata.get(name)
    if entry is None or "json" not in entry:
        raise LogError(f"{log.path}: metadata {name!r} is missing: cannot fly this run again")
    return json.loads(entry["json"])


def write_configs(vehicle: RunLog, edge: RunLog, folder: Path) -> dict[str, Path]:
    """The run's settings as TOML files that `fly` takes."""
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, log, meta in (
        ("controller", edge, "controller_config"),
        ("mission", edge, "mission"),
        ("link", edge, "link_faults"),
        ("vehicle", vehicle, "vehicle_config"),
        ("failsafe", vehicle, "failsafe_config"),
    ):
        data = _meta(log, meta)
        if name == "controller":
            data["mpc"].pop("control_period_s", None)  # derived from rate_hz again
        path = folder / f"{name}.toml"
        path.write_text(dump_toml(data))
        out[name] = path
    return out


def _truth(log: RunLog) -> tuple[np.ndarray, np.ndarray]:
    truth = log.topic("/vehicle/truth")
    return (
        np.array([m["t_vehicle_s"] for m in truth]),
        np.array([m["pos_ned_m"] for m in truth]),
    )


def trajectory_difference_m(a: RunLog, b: RunLog) -> float:
    """Largest distance between the two flights' true positions at the same vehicle times."""
    ta, pa = _truth(a)
    tb, pb = _truth(b)
    common = np.intersect1d(np.round(ta, 6), np.round(tb, 6))
    if common.size == 0:
        return math.nan
    ia = np.searchsorted(np.round(ta, 6), common)
    ib = np.searchsorted(np.round(tb, 6), common)
    return float(np.linalg.norm(pa[ia] - pb[ib], axis=1).max())


def _row(s: dict) -> dict[str, Any]:
    lat = s.get("latency_ms", {})
    return {
        "completed": s.get("completed"),
        "rms_m": s.get("tracking", {}).get("rms_m"),
        "max_m": s.get("tracking", {}).get("max_m"),
        "L_total_median_ms": lat.get("L_total", {}).get("median"),
        "d1_median_ms": lat.get("d1", {}).get("median"),
        "solve_p50_ms": s.get("solve_ms", {}).get("p50"),
        "hold_s": s.get("failsafe", {}).get("hold_s"),
        "failsafe_transitions": len(s.get("failsafe", {}).get("transitions", [])),
    }


def refly(args) -> int:
    run = Path(args.log)
    run = run.parent if run.suffix == ".mcap" else run
    vehicle, edge = read_log(run / "vehicle.mcap"), read_log(run / "edge.mcap")
    for log in (vehicle, edge):
        if log.truncated:
            print(f"edgempc replay: {log.truncation_warning('comparing')}", file=sys.stderr)
    out = ensure_dir(Path(args.out) if args.out else run / "refly")
    configs = write_configs(vehicle, edge, out / "config")
    seed = vehicle.metadata.get("run", {}).get("seed", "0")
    cut = edge.metadata.get("run", {}).get("duration_cut_s", "None")
    controller = args.controller_config or str(configs["controller"])
    cell_args = [
        "--lockstep", "--lockstep-processes", "one", "--mission", str(configs["mission"]),
        "--controller-config", controller,
        "--vehicle-config", str(configs["vehicle"]), "--failsafe-config", str(configs["failsafe"]),
        "--link-config", str(configs["link"]), "--seed", seed,
    ]  # fmt: skip
    if cut not in ("None", ""):
        cell_args += ["--duration", cut]
    print(f"replay --refly: flying {run} again in lockstep into {out / 'run'}", file=sys.stderr)
    new = fly_cell(out / "run", *cell_args)
    if "tracking" not in new:
        raise LogError(f"the re-flight did not complete: {new.get('error', '')[-500:]}")
    original = (
        json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    )
    diff = trajectory_difference_m(vehicle, read_log(out / "run" / "vehicle.mcap"))
    rows = {"original": _row(original), "refly": _row(new)}
    result = {
        "original_lockstep": edge.metadata.get("run", {}).get("lockstep") == "true",
        "other_controller_config": args.controller_config,
        "trajectory_max_difference_m": diff,
        **rows,
    }
    lines = [f"# Refly of {run}", "", "| | original | refly |", "|---|---|---|"]
    for key in rows["original"]:
        lines.append(f"| {key} | {rows['original'][key]} | {rows['refly'][key]} |")
    lines += ["", f"Largest difference of the true positions at equal sim times: {diff:.3e} m", ""]
    (out / "refly.md").write_text("\n".join(lines))
    (out / "refly.json").write_text(json.dumps(result, indent=2) + "\n")
    print("\n".join(lines))
    return 0
