"""The loop's latency, tick schedule beside state schedule, flown for real over UDP in one run.

    python -m bench.latency [--cases 50:40,100:100] [--missions circle] [--seconds 20]
                            [--uplink-delay-ms D --uplink-jitter-ms J --uplink-loss P
                             --downlink-delay-ms D] [--out DIR] [--json FILE]

Each case (RATE_HZ:HORIZON) is flown once per schedule (`--schedule tick`, then `state`) and
per mission, alternately, so both see the same machine. Prints per flight the median, p99 and
max of d1, d2, solve, d_down, L_total and L_apply (ms), the tracking error, the fallback steps
and the failsafe HOLDs; then L_total's median tick / state. Quote it with the machine's load
(`uptime`): the state schedule's figures are a solve plus a few wake-ups, which a busy host
stretches.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from bench.tracking import passes
from edgempc.latency import clock_info, latency_series
from edgempc.runs import fly_cell
from runlog.reader import read_log

SCHEDULES = ("tick", "state")
FIGURES = ("d1", "d2", "solve", "d_down", "L_total", "L_apply")


def _stats(values: np.ndarray) -> dict[str, float]:
    a = values[np.isfinite(values)]
    if a.size == 0:
        return {"median": float("nan"), "p99": float("nan"), "max": float("nan")}
    med, p99 = np.percentile(a, [50, 99])
    return {"median": float(med), "p99": float(p99), "max": float(a.max())}


def flight_figures(run: Path, summary: dict) -> dict:
    """One flight's row: latency (ms; median, p99, max) from both logs, tracking, counts."""
    row: dict = {
        "completed": summary.get("completed", False),
        "schedule": summary.get("schedule"),
        "fallback_steps": summary.get("fallback_steps"),
        "tracking": summary.get("tracking", {}),
        "holds": sum(
            1 for t in summary.get("failsafe", {}).get("transitions", []) if t["to"] == "HOLD"
        ),  # fmt: skip
        "error": summary.get("error"),
    }
    try:
        vehicle, edge = read_log(run / "vehicle.mcap"), read_log(run / "edge.mcap")
        lat = latency_series(vehicle, edge, clock_info(vehicle, edge))
    except (OSError, ValueError) as exc:
        row["error"] = row["error"] or str(exc)
        return row
    row["latency_ms"] = {f: _stats(np.asarray(getattr(lat, f), dtype=float)) for f in FIGURES}
    return row


def _cell(v: float) -> str:
    return f"{v:.2f}" if np.isfinite(v) else "nan"


def table(rows: list[dict]) -> list[str]:
    head = ["case", "mission", "schedule"] + [f"{f} med/p99/max" for f in FIGURES]
    head += ["rms/max m", "bounds", "fallback", "HOLDs"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lat = r.get("latency_ms")
        cells = [r["case"], r["mission"], r["schedule_flown"]]
        for f in FIGURES:
            s = lat[f] if lat else None
            cells.append(" / ".join(_cell(s[k]) for k in ("median", "p99", "max")) if s else "n/a")
        t = r["tracking"]
        rms, mx = t.get("rms_m"), t.get("max_m")
        cells.append(f"{rms:.3f} / {mx:.3f}" if rms is not None and mx is not None else "n/a")
        cells.append("ok" if t and passes(r["mission"], t) else "FAIL")
        cells += [str(r.get("fallback_steps")), str(r.get("holds"))]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def ratios(rows: list[dict]) -> list[str]:
    """L_total median, tick / state, per case and mission."""
    out = []
    by = {(r["case"], r["mission"], r["schedule_flown"]): r for r in rows}
    for case, mission, schedule in by:
        if schedule != "state" or (case, mission, "tick") not in by:
            continue
        tick, state = by[(case, mission, "tick")], by[(case, mission, "state")]
        if "latency_ms" not in tick or "latency_ms" not in state:
            continue
        a, b = tick["latency_ms"]["L_total"]["median"], state["latency_ms"]["L_total"]["median"]
        solve_p99 = state["latency_ms"]["solve"]["p99"]
        p99 = state["latency_ms"]["L_total"]["p99"]
        out.append(
            f"{case} {mission}: L_total median tick {a:.2f} ms, state {b:.2f} ms "
            f"(tick / state {a / b:.1f}); state p99 {p99:.2f} ms = solve p99 + "
            f"{p99 - solve_p99:.2f} ms"
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.latency", description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default="50:40,100:100", help="RATE_HZ:HORIZON,...")
    ap.add_argument("--missions", default="circle", help="comma-separated mission names")
    ap.add_argument("--seconds", type=float, default=20.0, help="trajectory seconds per flight")
    ap.add_argument("--schedules", default=",".join(SCHEDULES))
    for side in ("uplink", "downlink"):
        for k in ("delay_ms", "jitter_ms", "loss"):
            ap.add_argument(f"--{side}-{k.replace('_', '-')}", type=float)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="runs/bench_latency")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    link = []
    for side in ("uplink", "downlink"):
        for k in ("delay_ms", "jitter_ms", "loss"):
            v = getattr(args, f"{side}_{k}")
            if v is not None:
                link += [f"--{side}-{k.replace('_', '-')}", f"{v:g}"]
    rows = []
    t_start = time.monotonic()
    load = os.getloadavg()
    for case in args.cases.split(","):
        rate, horizon = case.split(":")
        for mission in args.missions.split(","):
            for schedule in args.schedules.split(","):
                label = f"{rate} Hz N={horizon}"
                print(
                    f"{label} {mission} {schedule} ({time.monotonic() - t_start:.0f} s)",
                    file=sys.stderr,
                    flush=True,
                )
                run = Path(args.out) / f"{rate}hz_N{horizon}_{mission}_{schedule}"
                s = fly_cell(
                    run,
                    "--mission", mission, "--rate", rate, "--horizon", horizon,
                    "--duration", f"{args.seconds:g}", "--schedule", schedule,
                    "--seed", str(args.seed), *link,
                )  # fmt: skip
                row = flight_figures(run, s)
                row.update(case=label, mission=mission, schedule_flown=schedule)
                rows.append(row)
    lines = [
        f"Latency, ms (median / p99 / max); load average before {load[0]:.2f}, after "
        f"{os.getloadavg()[0]:.2f}; link: {' '.join(link) or 'loopback, nothing injected'}",
        "",
        *table(rows),
        "",
        *ratios(rows),
    ]
    print("\n".join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "link": link}, indent=2))
    failed = [r for r in rows if not r["completed"]]
    return 0 if not failed else 3


if __name__ == "__main__":
    sys.exit(main())
