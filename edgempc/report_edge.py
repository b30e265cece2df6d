"""What a report can say from the edge's log alone (`edgempc edge` against a vehicle that logs
nothing of ours, e.g. PX4): the estimated trajectory against the reference, d1 (on the TIMESYNC
clock offset), d2, solve time and the interval between commands as the edge sent them; and which
figures need the vehicle's log. No I/O beyond what is handed in.
"""

from __future__ import annotations

import math

import numpy as np

from edgempc import latency
from runlog.reader import RunLog

# What only the vehicle's log (vehicle.mcap) can tell, as the report names it.
NEEDS_VEHICLE_LOG = (
    "tracking against the true position (tracking is the edge's estimate here)",
    "L_total and d_down (the command's arrival at the vehicle)",
    "the inter-command interval at the vehicle (here: at the edge, as sent)",
    "failsafe transitions and time in HOLD",
    "the estimator's error against the truth",
    "what the vehicle refused",
)


def estimated_positions(edge: RunLog) -> tuple[np.ndarray, np.ndarray]:
    """(vehicle time each estimate stands for, the estimated position, model frame) of every
    command the edge computed."""
    cmds = [c for c in edge.topic("/edge/command") if "t_x0_vehicle_s" in c]
    t = np.array([c["t_x0_vehicle_s"] for c in cmds], dtype=float)
    p = np.array([c["x0"][:3] for c in cmds], dtype=float).reshape(-1, 3)
    return t, p


def edge_latency(edge: RunLog, lockstep: bool) -> latency.LatencySeries:
    """The latency series the edge's log holds; what needs the vehicle's is empty. In lockstep
    sim time and wall time are unrelated: d1 was simulated and the send interval is the
    machine's speed, so both are left empty (as the two-log report leaves d1)."""
    off_ns, _source = latency.edge_estimate_ns(edge)
    states = edge.topic("/edge/state")
    if off_ns is None or not states or lockstep:
        d1 = np.array([])
    else:
        d1 = np.array(
            [(s["t_rx_ns"] - (s["time_boot_ms"] * 1_000_000 - off_ns)) / 1e6 for s in states]
        )
    commands = edge.topic("/edge/command")
    sends = np.sort(np.array([c["t_send_ns"] for c in commands if c.get("t_send_ns")], float))
    empty = np.array([])
    return latency.LatencySeries(
        d1=d1,
        d2=np.array([c["d2_ms"] for c in commands if c.get("d2_ms") is not None], float),
        solve=np.array([c["solve_ms"] for c in commands], float),
        d_down=empty,
        L_total=empty,
        L_apply=empty,
        inter_command=empty if lockstep else np.diff(sends) / 1e6,
        identity_error=empty,
        t_command_vehicle_s=empty,
    )


def clock_summary(edge: RunLog) -> dict:
    ts_offset, rtt = latency.timesync_offset_ns(edge)
    ts = None if ts_offset is None else ts_offset / 1e6
    off_ns, source = latency.edge_estimate_ns(edge)
    one_way = [s["offset_ms"] for s in edge.topic("/edge/system_time")]
    return {
        "offset_ms": math.nan if off_ns is None else off_ns / 1e6,
        "rtt_ms_median": rtt,
        "source": f"{source} (edge log only)",
        "estimate_source": latency.estimate_source(edge),
        "timesync_offset_ms": ts,
        "timesync_error_ms": None,
        "disciplined_offset_ms": float(np.median(one_way)) if one_way else None,
        "disciplined_error_ms": None,
    }
