"""`edgempc report RUN`: summary.json, report.md and figures from a run's two MCAP logs.

Tracking error is measured on the vehicle's clock: the true position from vehicle.mcap against
the mission reference rebuilt from edge.mcap (mission settings and its start time t0_vehicle_s),
during the trajectory phase only.

Every output is written to a temporary file and renamed into place, so a full disk leaves no
half-written figure behind; what could not be written is removed (a stale one from an earlier
report of the same folder would be mistaken for this one's) and named in a ReportWriteError,
raised after everything else has been written.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from configs.loader import from_dict
from edge_controller.missions import Mission, MissionConfig
from edgempc import latency, report_md, report_parts
from edgempc.hover_report import hover_thrust_series, hover_thrust_summary
from edgempc.json_out import dumps
from failsafe.monitor import GEOFENCE_CAUSE
from mavlink_bridge import frames
from runlog.reader import LogError, RunLog, read_log

_log = logging.getLogger("edgempc report")


class ReportWriteError(OSError):
    """Some of the report's files could not be written; the message, one line, names them."""

    def __init__(
        self, summary: dict[str, Any], run_dir: Path, written: list[str], failed: dict[str, str]
    ) -> None:
        self.summary, self.run_dir, self.written, self.failed = summary, run_dir, written, failed
        reasons = "; ".join(sorted(set(failed.values())))
        super().__init__(f"could not write {', '.join(failed)} in {run_dir}: {reasons}")


def _write_atomic(path: Path, write: Callable[[Path], object]) -> None:
    """write(tmp) then rename onto path: readers see the whole file or none."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            path.unlink(missing_ok=True)
        raise


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    a = np.asarray(values, dtype=float)
    return {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _meta_json(log: RunLog, name: str) -> dict[str, Any]:
    entry = log.metadata.get(name)
    if entry is None or "json" not in entry:
        raise LogError(f"{log.path}: metadata {name!r} is missing: not an edgempc edge log?")
    return json.loads(entry["json"])


def mission_segments(edge: RunLog) -> list[tuple[float, Mission, float]]:
    """(vehicle time it began, mission, its t0) for the flight's mission and each one
    switched to over the bus, in order."""
    base = from_dict(MissionConfig, _meta_json(edge, "mission"), where=f"{edge.path} metadata")
    events = edge.topic("/edge/mission")
    start = next((m for m in events if m.get("event") == "start"), None)
    if start is None:
        return []
    first = Mission(base, np.asarray(start["start_m"]), cut_s=start.get("cut_s"))
    out = [(-math.inf, first, start["t0_vehicle_s"])]
    seen = set()
    for m in events:  # a bus recording may hold an event twice, and out of order
        if m.get("event") == "switch" and m["t_switch_vehicle_s"] not in seen:
            seen.add(m["t_switch_vehicle_s"])
            cfg = from_dict(MissionConfig, m["mission"], where=f"{edge.path} /edge/mission")
            mission = Mission(cfg, np.asarray(m["start_m"]))
            out.append((m["t_switch_vehicle_s"], mission, m["t0_vehicle_s"]))
    return sorted(out, key=lambda seg: seg[0])


def true_positions(vehicle: RunLog) -> tuple[np.ndarray, np.ndarray]:
    """(vehicle time, true position in the model frame) of every truth record."""
    truth = vehicle.topic("/vehicle/truth")
    t_v = np.array([m["t_vehicle_s"] for m in truth], dtype=float)
    p = np.array([frames.ned_to_model_vec(m["pos_ned_m"]) for m in truth]).reshape(-1, 3)
    return t_v, p


def tracking(vehicle: RunLog, edge: RunLog) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Tracking of the true position (vehicle.mcap) against the edge's reference."""
    return tracking_of(true_positions(vehicle), edge)


def tracking_of(
    positions: tuple[np.ndarray, np.ndarray], edge: RunLog
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Tracking figures and the aligned series (for plots) of `positions` (vehicle time,
    model-frame position: the truth's, or the edge's estimate without a vehicle log). With
    missions switched over the bus, each stretch is measured against the mission flown then."""
    segments = mission_segments(edge)
    t_v, p_model = positions
    if not segments or not t_v.size:
        return {}, {}
    t_m = t_v - segments[0][2]  # one time axis: mission time of the first mission
    ref = np.empty_like(p_model)
    in_traj = np.zeros(t_v.size, dtype=bool)
    flown_s = 0.0
    for k, (t_begin, mission, t0) in enumerate(segments):
        t_end = segments[k + 1][0] if k + 1 < len(segments) else math.inf
        seg = (t_v >= t_begin) & (t_v < t_end)
        tm = t_v[seg] - t0
        ref[seg], _ = mission.reference(tm)
        traj = (tm >= mission.t_traj_start_s) & (tm < mission.t_traj_end_s)
        in_traj[seg] = traj
        if traj.any():
            flown_s += float(tm[traj][-1] - tm[traj][0])
    mission_cfg, mission = segments[0][1].config, segments[0][1]
    series = {"t_mission_s": t_m, "pos_m": p_model, "ref_m": ref, "in_traj": in_traj}
    if not in_traj.any():
        return {}, series
    err = p_model[in_traj] - ref[in_traj]
    dist = np.linalg.norm(err, axis=1)
    out = {
        "rms_m": float(np.sqrt(np.mean(dist**2))),
        "max_m": float(dist.max()),
        "rms_xyz_m": [float(v) for v in np.sqrt(np.mean(err**2, axis=0))],
        "max_xyz_m": [float(v) for v in np.abs(err).max(axis=0)],
        "samples": int(in_traj.sum()),
        "flown_s": flown_s,
        "planned_s": mission.traj_duration_s,
        "missions": [seg[1].config.name for seg in segments],
    }
    if mission_cfg.kind == "waypoints":
        pts = mission.waypoint_points()
        d = np.linalg.norm(p_model[:, None, :] - pts[None, :, :], axis=2).min(axis=0)
        out["waypoints_reached"] = int((d <= mission_cfg.acceptance_m).sum())
        out["waypoints_total"] = len(pts)
    return out, series


def estimator_summary(vehicle: RunLog, edge: RunLog, ctrl: dict, series: dict) -> dict[str, Any]:
    """How far the state handed to the MPC was from the truth at the time it stands for
    (the predicted apply time with compensation on; the measurement's stamp with it off),
    over the trajectory phase."""
    enabled = bool(ctrl.get("estimator", {}).get("enabled", False))
    cmds = [
        c
        for c in edge.topic("/edge/command")
        if "t_x0_vehicle_s" in c and c.get("phase") == "trajectory"
    ]
    truth = vehicle.topic("/vehicle/truth")
    if not cmds or not truth:
        return {"enabled": enabled, "pos_rms_m": math.nan}
    t_truth = np.array([m["t_vehicle_s"] for m in truth])
    p_truth = np.array([frames.ned_to_model_vec(m["pos_ned_m"]) for m in truth])
    t_x0 = np.array([c["t_x0_vehicle_s"] for c in cmds])
    inside = (t_x0 >= t_truth[0]) & (t_x0 <= t_truth[-1])
    p_true = np.column_stack([np.interp(t_x0[inside], t_truth, p_truth[:, i]) for i in range(3)])
    p_est = np.array([c["x0"][:3] for c in cmds])[inside]
    err = np.linalg.norm(p_est - p_true, axis=1)
    return {
        "enabled": enabled,
        "pos_rms_m": float(np.sqrt(np.mean(err**2))),
        "pos_max_m": float(err.max()),
    }


def failsafe_summary(vehicle: RunLog) -> dict[str, Any]:
    """Every transition with its cause, and the time spent in RIDE_THROUGH and in HOLD
    (vehicle clock)."""
    events = vehicle.topic("/vehicle/failsafe")
    transitions = [
        {"t_s": m["t_vehicle_s"], "from": m["from"], "to": m["to"], "cause": m.get("cause", "")}
        for m in events
    ]
    truth = vehicle.topic("/vehicle/truth")
    t_end = truth[-1]["t_vehicle_s"] if truth else 0.0
    time_in = {"HOLD": 0.0, "RIDE_THROUGH": 0.0}
    for i, tr in enumerate(transitions):
        if tr["to"] in time_in:
            t_out = transitions[i + 1]["t_s"] if i + 1 < len(transitions) else t_end
            time_in[tr["to"]] += max(0.0, t_out - tr["t_s"])
    return {
        "transitions": transitions,
        "hold_s": time_in["HOLD"],
        "ride_through_s": time_in["RIDE_THROUGH"],
    }


def flight_verdict(result: dict[str, Any], failsafe: dict[str, Any]) -> tuple[bool, str]:
    """(completed, reason): the edge's word that it flew the whole mission, unless the vehicle's
    log shows the flight left the bounds it was flown for: a geofence breach, or an onboard
    landing (the failsafe ended the mission, whatever the edge saw)."""
    completed = bool(result.get("completed", False))
    reason = result.get("reason", "edge log has no result (killed?)")
    transitions = failsafe["transitions"]
    breach = next((tr for tr in transitions if tr["cause"].startswith(GEOFENCE_CAUSE)), None)
    landing = next((tr for tr in transitions if tr["to"] == "LAND"), None)
    if landing is not None:
        held = [tr for tr in transitions if tr["to"] == "HOLD" and tr["t_s"] <= landing["t_s"]]
        why = f" after {held[-1]['cause']}" if held else ""
        return False, f"the vehicle's failsafe landed it at t={landing['t_s']:.1f} s{why}; {reason}"
    if breach is not None:
        return False, f"the vehicle {breach['cause']} at t={breach['t_s']:.1f} s; {reason}"
    return completed, reason


def refusals(vehicle: RunLog) -> dict[str, int]:
    """What the vehicle refused, by reason: bad frames and refused commands (last count)."""
    counters = vehicle.topic("/vehicle/counters")
    return dict(counters[-1]["refused"]) if counters else {}


def summarise(run_dir: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The summary and the series for the figures. Without vehicle.mcap (the edge flew
    against another vehicle): all that the edge's log allows, and what needs the vehicle's."""
    edges = report_parts.edge_logs(run_dir)  # more than one: a standby took the flight over
    edge = edges[0]
    if not (run_dir / "vehicle.mcap").exists():
        return summarise_edge_only(edge)
    vehicle = read_log(run_dir / "vehicle.mcap")
    for log in (vehicle, *edges):
        if log.truncated:  # the figures hold only what is there: say so, not only in the JSON
            _log.warning(log.truncation_warning("reporting on"))
    ctrl = _meta_json(edge, "controller_config")
    result = report_parts.final_result(edges)
    commands = report_parts.commands(edges)
    track, series = tracking(vehicle, edge)
    failsafe = failsafe_summary(vehicle)
    completed, reason = flight_verdict(result, failsafe)
    summary = _base_summary(edge, track) | {"completed": completed, "reason": reason}
    summary |= {
        "failsafe": failsafe,
        "estimator": estimator_summary(vehicle, edge, ctrl, series),
        "lockstep": edge.metadata.get("run", {}).get("lockstep", "false") == "true",
        "refused": refusals(vehicle),
        "logs_truncated": {"vehicle": vehicle.truncated, "edge": edge.truncated},
    }
    if len(edges) > 1:
        summary["solve_ms"] |= _percentiles([c["solve_ms"] for c in commands])
        summary["edges"] = report_parts.parts(vehicle, edges)
        summary["senders"] = report_parts.applied_by_sender(vehicle)
    _waypoints_into(summary["tracking"], track)
    lat = None
    if commands:
        clock = latency.clock_info(vehicle, edge)
        lat = report_parts.latency_series(vehicle, edges)
        if summary["lockstep"]:
            # Sim time and wall time are unrelated here: d1 and d_down were simulated (the
            # link model), not measured; L_total and the interval are on the vehicle's clock.
            lat.d1 = lat.d_down = lat.identity_error = np.array([])
            lat.d1_vehicle = lat.d1_transit = np.array([])
            clock = dataclasses.replace(clock, source="lockstep: delays simulated, not measured")
        summary["latency_ms"] = latency.latency_table(lat)
        summary["d1_parts_ms"] = latency.d1_parts(lat)
        summary["clock"] = latency.clock_summary(edge, clock)
        ident = lat.identity_error
        summary["latency_identity_max_error_ms"] = float(ident.max()) if ident.size else math.nan
        summary["commands_lost"] = len(commands) - int(lat.L_total.size)
    series["latency"] = lat
    series["hover_thrust"] = hover = hover_thrust_series(vehicle, edge)
    summary["hover_thrust"] = hover_thrust_summary(hover)  # None: no disturbance model
    return summary, series


def _waypoints_into(out: dict[str, Any], track: dict[str, Any]) -> None:
    for key in ("waypoints_reached", "waypoints_total"):
        if key in track:
            out[key] = track[key]


def _base_summary(edge: RunLog, track: dict[str, Any]) -> dict[str, Any]:
    """The part of the summary the edge's log gives (the contract keys first)."""
    ctrl = _meta_json(edge, "controller_config")
    mission = _meta_json(edge, "mission")
    results = edge.topic("/edge/result")
    result = results[-1] if results else {}
    commands = edge.topic("/edge/command")
    return {
        "mission": mission["name"],
        "completed": bool(result.get("completed", False)),
        "horizon": int(ctrl["mpc"]["horizon"]),
        "rate_hz": float(ctrl["rate_hz"]),
        "duration_s": float(track.get("flown_s", 0.0)),
        "tracking": {
            k: track.get(k, math.nan) for k in ("rms_m", "max_m", "rms_xyz_m", "max_xyz_m")
        },
        "solve_ms": _percentiles([c["solve_ms"] for c in commands])
        | {
            "misses": int(result.get("mpc_misses", 0)),
            "failures": int(result.get("mpc_failures", 0)),
        },
        "solver": ctrl["mpc"]["solver"],
        "dt_pred_s": float(ctrl["mpc"]["dt_pred_s"]),
        "horizon_time_s": float(ctrl["mpc"]["horizon"] * ctrl["mpc"]["dt_pred_s"]),
        "reason": result.get("reason", "edge log has no result (killed?)"),
        "commands": len(commands),
        "stale_skips": int(result.get("stale_skips", 0)),
        # When the edge stepped (a log from before schedules were chosen: on its tick).
        "schedule": result.get("schedule", "tick"),
        "fallback_steps": int(result.get("fallback_steps", 0)),
    }


def summarise_edge_only(edge: RunLog) -> tuple[dict[str, Any], dict[str, Any]]:
    """From edge.mcap alone: tracking of the edge's own estimate (the true error needs the
    vehicle's log, so `tracking` is NaN and `tracking_estimated` holds it), d1 / d2 / solve
    and the send interval, and the list of what needs vehicle.mcap."""
    from edgempc import report_edge

    if edge.truncated:
        _log.warning(edge.truncation_warning("reporting on"))
    est, series = tracking_of(report_edge.estimated_positions(edge), edge)
    summary = _base_summary(edge, est)
    summary["tracking"] = {k: math.nan for k in summary["tracking"]}
    summary["tracking_estimated"] = {
        k: est.get(k, math.nan) for k in ("rms_m", "max_m", "rms_xyz_m", "max_xyz_m")
    }
    _waypoints_into(summary["tracking_estimated"], est)
    summary["duration_s"] = float(est.get("flown_s", 0.0))
    lockstep = edge.metadata.get("run", {}).get("lockstep", "false") == "true"
    lat = report_edge.edge_latency(edge, lockstep)
    summary |= {
        "vehicle_log": False,
        "needs_vehicle_log": list(report_edge.NEEDS_VEHICLE_LOG),
        "lockstep": lockstep,
        "logs_truncated": {"vehicle": None, "edge": edge.truncated},
        "latency_ms": latency.latency_table(lat),
        "clock": report_edge.clock_summary(edge),
        "hover_thrust": None,  # its truth is the vehicle's
    }
    series["latency"] = lat
    series["estimated"] = True
    return summary, series


def _plots(run_dir: Path, series: dict, write: Callable[..., bool]) -> list[str]:
    import matplotlib.pyplot as plt

    from edgempc import figures  # matplotlib: only when drawing (processes import this module)

    names = []
    for name, fig in figures.build(series).items():
        if write(name, lambda tmp, fig=fig: fig.savefig(tmp, dpi=110, format="png")):
            names.append(name)
        plt.close(fig)
    return names


def write_summary(run_dir: Path) -> dict[str, Any]:
    """summary.json alone (no figures): what `edgempc edge` leaves in its folder."""
    summary, _series = summarise(run_dir)
    text = dumps(summary, indent=True) + "\n"  # NaN -> null
    _write_atomic(run_dir / "summary.json", lambda tmp: tmp.write_text(text))
    return summary


def write_report(run_dir: Path) -> dict[str, Any]:
    """summary.json, latency.csv, the figures and report.md; the summary. Raises
    ReportWriteError (after writing what it can) when some of them could not be written."""
    summary, series = summarise(run_dir)
    # An earlier report of this folder may have drawn figures (or a latency table) this one
    # has no data for: they would describe another flight.
    from edgempc.runs import FIGURES

    for name in (*FIGURES, "latency.csv"):
        (run_dir / name).unlink(missing_ok=True)
    written: list[str] = []
    failed: dict[str, str] = {}

    def write(name: str, fn: Callable[[Path], object]) -> bool:
        try:
            _write_atomic(run_dir / name, fn)
        except OSError as exc:
            failed[name] = exc.strerror or str(exc)
            return False
        written.append(name)
        return True

    text = dumps(summary, indent=True) + "\n"  # NaN -> null
    write("summary.json", lambda tmp: tmp.write_text(text))
    if "latency_ms" in summary:
        csv = latency.csv_table(summary["latency_ms"])
        write("latency.csv", lambda tmp: tmp.write_text(csv))
    figures = _plots(run_dir, series, write)
    lines = report_md.lines(run_dir.name, summary, figures, failed)
    report = "\n".join(lines) + "\n"
    write("report.md", lambda tmp: tmp.write_text(report))
    if failed:
        raise ReportWriteError(summary, run_dir, written, failed)
    return summary
