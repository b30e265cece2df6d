"""Latency figures of a run, joined from the two logs: d1, d2, solve, d_down, L_total, and the
paper's metric, the interval between consecutive commands at the vehicle.

Clocks: the vehicle's clock is its sim time; the edge's is its CLOCK_MONOTONIC. To put both on one
axis we need offset = vehicle clock - edge clock. When both processes ran on one host, the vehicle
logged where its clock sits on that host's CLOCK_MONOTONIC (`/vehicle/clock`), which gives the
offset exactly; otherwise the TIMESYNC estimate is used (which, like any two-way time transfer,
cannot see an asymmetric delay: it splits the round trip evenly). Which one was used is reported.

L_total needs no offset at all: each command carries the vehicle stamp of the state it was
computed from, so L_total = (vehicle time the command arrived) - (that stamp). With one offset
for everything, d1 + d2 + d_down = L_total per command by construction; the report checks it.
Beside it, L_apply: how long the command then waits on the vehicle for the physics step that
first flies it (the vehicle's clock; under one physics step).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from runlog.reader import RunLog

ROWS = ("min", "lower_adjacent", "p25", "median", "p75", "upper_adjacent", "max", "mean", "n")
METRICS = ("inter_command", "d1", "d2", "solve", "d_down", "L_total", "L_apply")

# The paper's Tables I (horizons at 40 Hz) and II (rates at N = 20), milliseconds, for the rows
# min, lower adjacent, p25, median, p75, upper adjacent, max. They measure the inter-command
# interval.
PAPER_TABLE_I = {
    20: (21.518, 49.348, 49.843, 50.002, 50.175, 50.658, 86.705),
    40: (14.583, 49.158, 49.785, 49.998, 50.208, 50.840, 83.665),
    60: (10.647, 48.582, 49.642, 50.008, 50.349, 51.397, 82.910),
    80: (12.691, 48.054, 49.511, 50.010, 50.492, 51.946, 86.629),
    100: (12.362, 47.217, 49.363, 50.033, 50.796, 52.927, 82.007),
}
PAPER_TABLE_II = {
    20: (14.583, 49.158, 49.785, 49.998, 50.208, 50.840, 83.665),
    40: (4.878, 24.071, 24.768, 25.006, 25.240, 25.939, 42.261),
    60: (4.931, 15.847, 16.465, 16.682, 16.868, 17.464, 25.299),
    80: (3.003, 11.933, 12.359, 12.503, 12.650, 13.080, 30.854),
    100: (3.062, 9.463, 9.869, 10.000, 10.141, 10.545, 19.809),
}


def paper_rows(values: np.ndarray | list[float]) -> dict[str, float]:
    """The paper's box-plot rows; adjacent = the most extreme sample within 1.5 IQR."""
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {k: float("nan") for k in ROWS[:-1]} | {"n": 0}
    q1, med, q3 = np.percentile(a, [25, 50, 75])
    iqr = q3 - q1
    lower = a[a >= q1 - 1.5 * iqr].min()
    upper = a[a <= q3 + 1.5 * iqr].max()
    return {
        "min": float(a.min()),
        "lower_adjacent": float(lower),
        "p25": float(q1),
        "median": float(med),
        "p75": float(q3),
        "upper_adjacent": float(upper),
        "max": float(a.max()),
        "mean": float(a.mean()),
        "n": int(a.size),
    }


@dataclass
class ClockInfo:
    offset_ns: int  # vehicle clock - edge clock
    source: str  # "shared_monotonic" | "timesync" | "disciplined"
    rtt_ms_median: float
    timesync_offset_ms: float | None  # TIMESYNC's estimate, beside the exact one
    # (vehicle time from which it holds, offset): the vehicle lets its clock slip when the host
    # stalls it, so on a shared clock the offset is piecewise constant.
    steps: tuple[tuple[float, int], ...] = ()
    # The one-way estimate from the vehicle's SYSTEM_TIME (wall clocks), None without samples.
    disciplined_offset_ms: float | None = None

    def offset_at(self, t_vehicle_s: float) -> int:
        off = self.offset_ns
        for t_from, step_off in self.steps:
            if t_vehicle_s >= t_from:
                off = step_off
        return off


@dataclass
class LatencySeries:
    """Per-message figures in milliseconds, in arrival order."""

    d1: np.ndarray
    d2: np.ndarray
    solve: np.ndarray
    d_down: np.ndarray
    L_total: np.ndarray
    inter_command: np.ndarray
    identity_error: np.ndarray  # |d1 + d2 + d_down - L_total| per joined command
    L_apply: np.ndarray  # per joined command: arrival to its first physics step (vehicle)
    t_command_vehicle_s: np.ndarray  # arrival time of each joined command (vehicle clock)
    # d1 in two, per state (NaN where the vehicle logged no send time): how late the vehicle
    # sent it against its own stamp, and the rest, the trip (with any injected delay).
    d1_vehicle: np.ndarray = field(default_factory=lambda: np.array([]))
    d1_transit: np.ndarray = field(default_factory=lambda: np.array([]))


def timesync_offset_ns(edge: RunLog) -> tuple[int | None, float]:
    """Median offset of the TIMESYNC samples whose round trip is near the smallest seen."""
    samples = edge.topic("/edge/timesync")
    if not samples:
        return None, float("nan")
    rtt = np.array([s["rtt_ms"] for s in samples])
    off = np.array([s["offset_ms"] for s in samples])
    keep = rtt <= rtt.min() + max(1.0, 0.1 * rtt.min())
    return int(np.median(off[keep]) * 1e6), float(np.median(rtt))


def timesync_error_ms(edge: RunLog, clock: ClockInfo) -> float | None:
    """How far TIMESYNC's estimate is from the exact offset (ms, median over the samples the
    estimate keeps), each sample against the exact offset of its own moment: the vehicle lets
    its clock slip when its host stalls it, and the samples follow. None without a shared
    clock (then the estimate is all there is) or without samples."""
    samples = edge.topic("/edge/timesync")
    if not samples:
        return None
    rtt = np.array([s["rtt_ms"] for s in samples])
    keep = rtt <= rtt.min() + max(1.0, 0.1 * rtt.min())
    return _error_ms([s for s, kept in zip(samples, keep, strict=True) if kept], clock)


def disciplined_error_ms(edge: RunLog, clock: ClockInfo) -> float | None:
    """The same for the one-way estimate from SYSTEM_TIME (every sample)."""
    return _error_ms(edge.topic("/edge/system_time"), clock)


def _error_ms(samples: list[dict], clock: ClockInfo) -> float | None:
    if clock.source != "shared_monotonic" or not samples:
        return None
    errors = []
    for s in samples:
        t_vehicle_s = (s["_publish_ns"] + clock.offset_ns) / 1e9  # near enough for a step
        errors.append(s["offset_ms"] - clock.offset_at(t_vehicle_s) / 1e6)
    return float(np.median(errors))


def estimate_source(edge: RunLog) -> str:
    """The clock source the edge flew with (controller setting; older logs: TIMESYNC)."""
    entry = edge.metadata.get("controller_config", {})
    return (
        json.loads(entry["json"]).get("clock_source", "timesync") if "json" in entry else "timesync"
    )


def edge_estimate_ns(edge: RunLog) -> tuple[int | None, str]:
    """The offset the edge's log alone gives, and its source: the one-way estimate where the
    edge flew with it, else TIMESYNC's."""
    one_way = [s["offset_ms"] for s in edge.topic("/edge/system_time")]
    if one_way and estimate_source(edge) == "disciplined":
        return int(float(np.median(one_way)) * 1e6), "disciplined"
    return timesync_offset_ns(edge)[0], "timesync"


def clock_summary(edge: RunLog, clock: ClockInfo) -> dict[str, Any]:
    """summary.json's `clock`: the offset the report used and where from (`source`), the
    estimate the edge flew with (`estimate_source`), and each estimate beside the exact
    offset where the clock is shared (errors None otherwise: nothing to hold them to)."""
    return {
        "offset_ms": clock.offset_ns / 1e6,
        "rtt_ms_median": clock.rtt_ms_median,
        "source": clock.source,
        "estimate_source": estimate_source(edge),
        "timesync_offset_ms": clock.timesync_offset_ms,
        "timesync_error_ms": timesync_error_ms(edge, clock),
        "disciplined_offset_ms": clock.disciplined_offset_ms,
        "disciplined_error_ms": disciplined_error_ms(edge, clock),
    }


def one_clock(vehicle: RunLog, edge: RunLog) -> bool:
    """Both processes read one CLOCK_MONOTONIC: one kernel (its boot id, when both logs have
    it: hosts as network namespaces or containers share it), else one host name."""
    v, e = vehicle.metadata.get("run", {}), edge.metadata.get("run", {})
    if v.get("boot_id") and e.get("boot_id"):
        return v["boot_id"] == e["boot_id"]
    return v.get("host") == e.get("host")


def clock_info(vehicle: RunLog, edge: RunLog) -> ClockInfo:
    ts_offset, rtt_med = timesync_offset_ns(edge)
    ts_ms = None if ts_offset is None else ts_offset / 1e6
    one_way = [s["offset_ms"] for s in edge.topic("/edge/system_time")]
    disc_ms = float(np.median(one_way)) if one_way else None
    clocks = vehicle.topic("/vehicle/clock")
    if one_clock(vehicle, edge) and clocks:
        steps = tuple(sorted((c["t_vehicle_s"], -int(c["boot_mono_ns"])) for c in clocks))
        return ClockInfo(steps[0][1], "shared_monotonic", rtt_med, ts_ms, steps, disc_ms)
    if disc_ms is not None and estimate_source(edge) == "disciplined":
        return ClockInfo(int(disc_ms * 1e6), "disciplined", rtt_med, ts_ms, (), disc_ms)
    if ts_offset is None:
        raise ValueError(
            "no TIMESYNC samples in the edge log and no shared clock: cannot map clocks"
        )
    return ClockInfo(ts_offset, "timesync", rtt_med, ts_ms, (), disc_ms)


def latency_series(vehicle: RunLog, edge: RunLog, clock: ClockInfo) -> LatencySeries:
    off = clock.offset_at
    states = edge.topic("/edge/state")
    d1 = np.array(
        [
            (s["t_rx_ns"] - (s["time_boot_ms"] * 1_000_000 - off(s["time_boot_ms"] / 1e3))) / 1e6
            for s in states
        ]
    )
    lag_ms = {s["time_boot_ms"]: s["lag_ms"] for s in vehicle.topic("/vehicle/state_sent")}
    d1_vehicle = np.array([lag_ms.get(s["time_boot_ms"], np.nan) for s in states], dtype=float)
    commands = edge.topic("/edge/command")
    # Commands are joined on (state stamp, MAVLink seq): unique, since 256 commands never share a
    # state stamp, and robust to loss and reordering (a duplicate's second copy is ignored).
    arrivals: dict[tuple[int, int], dict] = {}
    for v in vehicle.topic("/vehicle/command"):
        arrivals.setdefault((v["state_stamp_ms"], v.get("seq", -1)), v)
    d2, solve, d_down, l_total, ident, t_cmd, d1_cmd, l_apply = [], [], [], [], [], [], [], []
    for c in commands:
        solve.append(c["solve_ms"])
        d2.append(c["d2_ms"])
        v = arrivals.get((c["time_boot_ms"], c.get("seq", -1)))
        if v is None:
            continue  # lost on the way (or refused before logging)
        t_state_s = c["time_boot_ms"] / 1e3
        dd = (v["t_vehicle_s"] * 1e9 - (c["t_send_ns"] + off(v["t_vehicle_s"]))) / 1e6
        d1c = (c["t_state_rx_ns"] - (c["time_boot_ms"] * 1_000_000 - off(t_state_s))) / 1e6
        d_down.append(dd)
        # A command in flight while the vehicle's clock slipped: its own L_total misses the
        # stall, which the shared clock shows.
        lt = v["L_total_ms"] + (off(t_state_s) - off(v["t_vehicle_s"])) / 1e6
        l_total.append(lt)
        ident.append(abs(d1c + c["d2_ms"] + dd - lt))
        t_cmd.append(v["t_vehicle_s"])
        d1_cmd.append(d1c)
        l_apply.append(v.get("L_apply_ms", np.nan))  # logs from before it have none
    rx = np.sort(np.array([v["t_vehicle_s"] for v in vehicle.topic("/vehicle/command")]))
    inter = np.diff(rx) * 1e3
    return LatencySeries(
        d1=d1,
        d2=np.array(d2),
        solve=np.array(solve),
        d_down=np.array(d_down),
        L_total=np.array(l_total),
        inter_command=inter,
        identity_error=np.array(ident),
        L_apply=np.array(l_apply, dtype=float),
        t_command_vehicle_s=np.array(t_cmd),
        d1_vehicle=d1_vehicle,
        d1_transit=d1 - d1_vehicle if d1.size else np.array([]),
    )


def latency_table(series: LatencySeries) -> dict[str, dict[str, float]]:
    return {m: paper_rows(getattr(series, m)) for m in METRICS}


def d1_parts(series: LatencySeries) -> dict[str, dict[str, float]]:
    """d1's two parts in the paper's rows: the vehicle's lateness and the trip."""
    return {"vehicle": paper_rows(series.d1_vehicle), "transit": paper_rows(series.d1_transit)}


def markdown_table(table: dict[str, dict[str, float]]) -> list[str]:
    lines = ["| ms | " + " | ".join(METRICS) + " |", "|---|" + "---|" * len(METRICS)]
    for row in ROWS:
        cells = []
        for m in METRICS:
            v = table[m][row]
            cells.append(str(v) if row == "n" else f"{v:.3f}")
        lines.append(f"| {row.replace('_', ' ')} | " + " | ".join(cells) + " |")
    return lines


def csv_table(table: dict[str, dict[str, float]]) -> str:
    out = ["row," + ",".join(METRICS)]
    for row in ROWS:
        out.append(row + "," + ",".join(f"{table[m][row]:.6g}" for m in METRICS))
    return "\n".join(out) + "\n"
