"""The run's figures, built from the report's series (no I/O: the caller saves them).

Like the paper's: 3-D trajectory (reference red, actual blue), per-axis responses and errors,
latency per step, and latency frequency distributions.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from edgempc.latency import LatencySeries  # noqa: E402
from edgempc.runs import FIGURES  # noqa: E402


def trajectory_3d(t, p, r) -> Figure:
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*r.T, "r-", label="reference")
    ax.plot(*p.T, "b-", label="actual", lw=0.8)
    ax.set_xlabel("x north [m]")
    ax.set_ylabel("y west [m]")
    ax.set_zlabel("z up [m]")
    ax.legend()
    fig.tight_layout()
    return fig


def axes_and_error(t, p, r) -> Figure:
    fig, axes = plt.subplots(3, 2, figsize=(10, 7), sharex=True)
    for i, label in enumerate("xyz"):
        axes[i, 0].plot(t, r[:, i], "r-", label="reference")
        axes[i, 0].plot(t, p[:, i], "b-", lw=0.8, label="actual")
        axes[i, 0].set_ylabel(f"{label} [m]")
        axes[i, 1].plot(t, p[:, i] - r[:, i], "k-", lw=0.8)
        axes[i, 1].set_ylabel(f"error {label} [m]")
    axes[0, 0].legend(loc="upper right")
    axes[2, 0].set_xlabel("mission time [s]")
    axes[2, 1].set_xlabel("mission time [s]")
    fig.tight_layout()
    return fig


def latency_per_step(lat: LatencySeries) -> Figure:
    fig, axes = plt.subplots(2, 1, figsize=(10, 6))
    axes[0].plot(lat.t_command_vehicle_s, lat.L_total, ".", ms=2, label="L_total")
    if lat.d_down.size == lat.t_command_vehicle_s.size:  # (not measured in lockstep)
        axes[0].plot(lat.t_command_vehicle_s, lat.d_down, ".", ms=2, label="d_down")
    axes[0].set_xlabel("vehicle time [s]")
    axes[0].set_ylabel("latency per command [ms]")
    axes[0].legend(loc="upper right")
    axes[1].plot(lat.inter_command, ".", ms=2, color="k")
    axes[1].set_xlabel("command index")
    axes[1].set_ylabel("inter-command interval [ms]")
    fig.tight_layout()
    return fig


def latency_distribution(lat: LatencySeries) -> Figure:
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    axes[0].hist(lat.inter_command, bins=80, color="tab:blue")
    axes[0].set_title("inter-command interval")
    axes[1].hist(lat.L_total, bins=80, color="tab:blue")
    axes[1].set_title("L_total")
    for values, label in ((lat.d1, "d1"), (lat.d2, "d2"), (lat.d_down, "d_down")):
        if values.size:
            axes[2].hist(values, bins=60, histtype="step", label=label)
    axes[2].legend()
    axes[2].set_title("d1 / d2 / d_down")
    for ax in axes:
        ax.set_xlabel("ms")
        ax.set_ylabel("count")
    fig.tight_layout()
    return fig


def hover_thrust(h: dict) -> Figure:
    """The edge's estimate of the hover thrust against the truth (and the vehicle's own)."""
    fig, ax = plt.subplots(figsize=(10, 3.6))
    if "truth" in h:
        ax.plot(h["t_truth_s"], h["truth"], "r-", label="true")
        ax.plot(h["t_truth_s"], h["belief"], "g--", lw=0.8, label="vehicle's own estimate")
    ax.plot(h["t_est_s"], h["est"], "b-", lw=0.8, label="edge's estimate (disturbance model)")
    ax.set_xlabel("vehicle time [s]")
    ax.set_ylabel("hover thrust [0..1]")
    ax.legend(loc="lower right")
    fig.tight_layout()
    return fig


def build(series: dict) -> dict[str, Figure]:
    """Every figure the series has data for, by file name."""
    out: dict[str, Figure] = {}
    lat = series.get("latency")
    if lat is not None and lat.L_total.size:
        out["latency_per_step.png"] = latency_per_step(lat)
        out["latency_distribution.png"] = latency_distribution(lat)
    m = series.get("in_traj")
    if m is not None and m.any():
        t, p, r = series["t_mission_s"][m], series["pos_m"][m], series["ref_m"][m]
        out["trajectory_3d.png"] = trajectory_3d(t, p, r)
        out["axes_and_error.png"] = axes_and_error(t, p, r)
    if series.get("hover_thrust") is not None:
        out["hover_thrust.png"] = hover_thrust(series["hover_thrust"])
    # A rerun clears the figures edgempc.runs knows of: a new one must be listed there.
    assert set(out) <= set(FIGURES), set(out) - set(FIGURES)
    return out
