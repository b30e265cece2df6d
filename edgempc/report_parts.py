"""A run flown by more than one edge (a hot standby took the flight over, edgempc/failover.py):
the run folder holds `edge.mcap` and an `edge-<id>.mcap` per other edge, each on its own host's
clock. The report joins every edge's commands with the vehicle's log, each edge's with its own
clock offset, and shows each edge's part: who commanded when, and how each one ended."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from edgempc import latency
from runlog.reader import RunLog, read_log


def edge_logs(run_dir: Path) -> list[RunLog]:
    """edge.mcap first (it began the flight), then the other edges' logs by name."""
    others = sorted(p for p in run_dir.glob("edge-*.mcap") if p.is_file())
    return [read_log(run_dir / "edge.mcap")] + [read_log(p) for p in others]


def final_result(edges: list[RunLog]) -> dict[str, Any]:
    """The result of the edge that ended the flight: the one that completed it, else the last
    that has a result (a killed edge has none)."""
    results = [e.topic("/edge/result")[-1] for e in edges if e.topic("/edge/result")]
    flown = [r for r in results if r.get("commands_sent")]
    done = [r for r in flown if r.get("completed")]
    return (done or flown or results or [{}])[-1]


def commands(edges: list[RunLog]) -> list[dict]:
    return [c for e in edges for c in e.topic("/edge/command")]


def latency_series(vehicle: RunLog, edges: list[RunLog]) -> latency.LatencySeries:
    """Every edge's figures, each on its own clock offset, end to end in flight order. The
    vehicle's inter-command interval is the vehicle's own, counted once."""
    flown = [e for e in edges if e.topic("/edge/command")]
    parts = [latency.latency_series(vehicle, e, latency.clock_info(vehicle, e)) for e in flown]
    if len(parts) == 1:
        return parts[0]
    joined = {
        f.name: np.concatenate([getattr(p, f.name) for p in parts])
        for f in dataclasses.fields(latency.LatencySeries)
        if f.name != "inter_command"
    }
    return latency.LatencySeries(inter_command=parts[0].inter_command, **joined)


def parts(vehicle: RunLog, edges: list[RunLog]) -> list[dict[str, Any]]:
    """Each edge's part of the flight: its commands on the vehicle clock (by their state
    stamps), a take-over, how it ended, and its clock (TIMESYNC beside the exact offset)."""
    out = []
    for e in edges:
        run = e.metadata.get("run", {})
        cmds = e.topic("/edge/command")
        stamps = [c["time_boot_ms"] / 1000.0 for c in cmds]
        takeover = next((m for m in e.topic("/edge/mission") if m.get("event") == "takeover"), None)
        results = e.topic("/edge/result")
        part: dict[str, Any] = {
            "log": Path(e.path).name,
            "edge_id": run.get("edge_id", "edge"),
            "standby": run.get("standby", "false") == "true",
            "commands": len(cmds),
            "first_command_state_s": min(stamps) if stamps else None,
            "last_command_state_s": max(stamps) if stamps else None,
            "took_over_at_vehicle_s": takeover["t_takeover_vehicle_s"] if takeover else None,
            "completed": bool(results and results[-1].get("completed")),
            "reason": results[-1].get("reason") if results else "no result (killed?)",
        }
        if cmds:
            clock = latency.clock_info(vehicle, e)
            ts = clock.timesync_offset_ms
            part["clock"] = {
                "offset_ms": clock.offset_ns / 1e6,
                "source": clock.source,
                "timesync_offset_ms": ts,
                "timesync_error_ms": latency.timesync_error_ms(e, clock),
                "disciplined_error_ms": latency.disciplined_error_ms(e, clock),
            }
        out.append(part)
    return out


def applied_by_sender(vehicle: RunLog) -> list[dict[str, Any]]:
    """The vehicle's applied commands in runs of one sender (signing link id): who commanded
    the vehicle from when to when. Two senders at once would show as runs that interleave."""
    runs: list[dict[str, Any]] = []
    for c in vehicle.topic("/vehicle/command"):
        link = c.get("link_id")
        if runs and runs[-1]["link_id"] == link:
            runs[-1]["last_s"], runs[-1]["n"] = c["t_vehicle_s"], runs[-1]["n"] + 1
        else:
            runs.append({"link_id": link, "first_s": c["t_vehicle_s"],
                         "last_s": c["t_vehicle_s"], "n": 1})  # fmt: skip
    return runs


def markdown(summary: dict[str, Any]) -> list[str]:
    """The edges' parts as a table (nothing for a run flown by one edge)."""
    if "edges" not in summary:
        return []
    lines = [
        "Edges (commands by the vehicle stamps of the states they were computed from):",
        "",
        "| log | edge | standby | commands | first s | last s | took over at s | TIMESYNC error ms "
        "| ended |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def num(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}"

    for p in summary["edges"]:
        err = p.get("clock", {}).get("timesync_error_ms")
        lines.append(
            f"| {p['log']} | {p['edge_id']} | {'yes' if p['standby'] else 'no'} | {p['commands']} "
            f"| {num(p['first_command_state_s'])} | {num(p['last_command_state_s'])} "
            f"| {num(p['took_over_at_vehicle_s'])} | {num(err)} | {p['reason']} |"
        )
    runs = ", ".join(
        f"link {r['link_id']}: {r['n']} from {r['first_s']:.3f} to {r['last_s']:.3f} s"
        for r in summary.get("senders", [])
    )
    return lines + ["", f"Commands applied by the vehicle, by sender: {runs}.", ""]
