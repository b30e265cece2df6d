"""The hover-thrust estimate of an offset-free run against the truth the vehicle log holds.

Edge: each /edge/command of an offset-free run carries `hover_thrust_est` (from the disturbance
estimate it was solved with), stamped with the vehicle time of its state (`time_boot_ms`).
Vehicle: /vehicle/truth carries the true `hover_thrust` (battery sag moves it) and the vehicle's
own estimate `hover_thrust_belief`, on the vehicle clock (`t_vehicle_s`). Older logs or runs
with the disturbance model off have neither: then there is nothing to report.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from runlog.reader import RunLog

# The estimate is compared from this long after the first command on (the take-off's first
# second, where it is still converging from the edge's assumed hover thrust).
SETTLE_S = 3.0


def hover_thrust_series(vehicle: RunLog, edge: RunLog) -> dict[str, np.ndarray] | None:
    """Vehicle-clock series of the estimates and the truth, or None if the logs lack them."""
    cmds = [c for c in edge.topic("/edge/command") if "hover_thrust_est" in c]
    if not cmds:
        return None
    truth = [m for m in vehicle.topic("/vehicle/truth") if "hover_thrust" in m]
    out = {
        "t_est_s": np.array([c["time_boot_ms"] / 1000.0 for c in cmds]),
        "est": np.array([c["hover_thrust_est"] for c in cmds]),
    }
    if truth:
        out["t_truth_s"] = np.array([m["t_vehicle_s"] for m in truth])
        out["truth"] = np.array([m["hover_thrust"] for m in truth])
        out["belief"] = np.array([m["hover_thrust_belief"] for m in truth])
    return out


def hover_thrust_summary(series: dict[str, np.ndarray] | None) -> dict[str, Any] | None:
    """The final estimate, the truth then, and the largest and RMS relative error (%) after
    SETTLE_S; None without an estimate (the errors are None without the truth)."""
    if series is None:
        return None
    t, est = series["t_est_s"], series["est"]
    out: dict[str, Any] = {"estimated_final": float(est[-1]), "true_final": None,
                           "max_error_pct": None, "rms_error_pct": None}  # fmt: skip
    if "truth" in series:
        truth = np.interp(t, series["t_truth_s"], series["truth"])
        late = t >= t[0] + SETTLE_S
        rel = 100.0 * (est[late] / truth[late] - 1.0) if late.any() else np.array([np.nan])
        out["true_final"] = float(series["truth"][-1])
        out["max_error_pct"] = float(np.abs(rel).max())
        out["rms_error_pct"] = float(np.sqrt(np.mean(rel**2)))
    return out


def hover_thrust_lines(h: dict[str, Any] | None) -> list[str]:
    """The report's lines on the estimate (none without the disturbance model)."""
    if h is None:
        return []
    text = f"Hover thrust estimated (disturbance model): {h['estimated_final']:.4f} at the end"
    if h["true_final"] is not None:
        text += (
            f", true {h['true_final']:.4f}; error {SETTLE_S:g} s after the first command on:"
            f" max {h['max_error_pct']:.2f} %, RMS {h['rms_error_pct']:.2f} %"
        )
    return [text + ".", ""]
