"""How many vehicles one edge host serves: fleets of growing K flown for real, to the first miss.

    python -m bench.fleet [--ks 1,5,10,15,20,25,30,40] [--configs 50:20,100:40]
                          [--seconds 20] [--processes shared|pairs] [--out DIR] [--json FILE]

Each K is one `edgempc.fleet.fly_fleet` in real time (take-off, hover, S seconds of the
trajectory, land): by default one `edgempc edge --vehicles K` process and one `edgempc vehicle
--vehicles K` process (`--processes pairs`: an edge and a vehicle process per vehicle, the
baseline). Each configuration RATE:N is swept on its own, stopping at its first K that misses.

A K *holds* when every vehicle completed its mission within the core tracking bounds (max
0.25 m, RMS 0.10 m) and no command missed its deadline: sent more than one control period after
its state arrived (`/edge/command` t_send - t_state_rx), or fallen back because its solve ran
past the period (`solve_ms.misses`). A fallback step, which stands in for a state that did not
come in time, has no state to be late against: it is counted apart (`fallbacks`, the vehicle's
or the link's lateness). Per K the table shows those misses, the step latency
(state in -> command out at the edge) pooled over the fleet and the spread of the vehicles' own
medians (worst over best: no vehicle is always served last), L_total's p99 pooled, the worst
vehicle's tracking, and the CPU seconds the fleet's processes used per vehicle-second of wall
time (all of it, and the edge's and the vehicle process's own, both over the whole run with
its start and landing), and `edge busy`: the share of the flight the shared edge's loop did not
wait for input (at 100 % it is at its capacity: one interpreter, one core).
Each row is one real-time flight, as noisy as the host: `load` is the 1-minute load average
when the K started; anything else running moves the result.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from edgempc.fleet import all_completed, fly_fleet, markdown_table
from edgempc.report import summarise
from edgempc.run_settings import resolve
from runlog.reader import read_log

MAX_M, RMS_M = 0.25, 0.10  # the core tracking bounds
HEADER = ("rate", "N", "K", "completed", "misses", "fallbacks", "step p50 ms", "p99", "max",
          "spread", "L_total p99", "worst rms m", "worst max m", "cpu s/veh-s", "edge", "vehicle",
          "edge busy", "holds", "load")  # fmt: skip


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def vehicle_numbers(run_dir: Path, period_ms: float) -> dict[str, Any]:
    """One vehicle's step latencies (ms), deadline misses and L_total (ms) from its logs."""
    out: dict[str, Any] = {"step_ms": np.array([]), "misses": 1, "L_total_ms": np.array([])}
    try:
        edge = read_log(run_dir / "edge.mcap")
        _, series = summarise(run_dir)
    except Exception:  # a vehicle that left no logs: its summary says why
        return out
    # A fallback step (no state in time) stands in for a state that did not come: its lateness
    # is the vehicle's or the link's, counted as a fallback, not as a step of ours.
    step = np.array(
        [(c["t_send_ns"] - c["t_state_rx_ns"]) / 1e6 for c in edge.topic("/edge/command")
         if c.get("t_state_rx_ns") and c.get("t_send_ns") and not c.get("fallback")]
    )  # fmt: skip
    out["fallback_steps"] = sum(1 for c in edge.topic("/edge/command") if c.get("fallback"))
    result = (edge.topic("/edge/result") or [{}])[-1]
    out["edge_cpu_s"] = result.get("process_cpu_s")
    out["edge_busy"] = result.get("loop_busy")
    try:
        proc = read_log(run_dir / "vehicle.mcap").topic("/vehicle/process")
        out["vehicle_cpu_s"] = proc[-1]["cpu_s"] if proc else None
    except Exception:
        out["vehicle_cpu_s"] = None
    out["step_ms"] = step
    out["misses"] = int((step > period_ms).sum()) + int(result.get("mpc_misses", 0) or 0)
    lat = series.get("latency")
    out["L_total_ms"] = np.asarray(lat.L_total) if lat is not None else np.array([])
    return out


def fleet_row(
    rate_hz: float, horizon: int, k: int, summaries: list[dict], cpu_s: float, wall_s: float,
    load: float,
) -> dict[str, Any]:  # fmt: skip
    period_ms = 1000.0 / rate_hz
    per = [vehicle_numbers(Path(s["run_dir"]), period_ms) for s in summaries]
    steps = np.concatenate([p["step_ms"] for p in per]) if per else np.array([])
    lt = np.concatenate([p["L_total_ms"] for p in per]) if per else np.array([])
    medians = [float(np.median(p["step_ms"])) for p in per if p["step_ms"].size]
    track = [s.get("tracking", {}) for s in summaries]
    worst_rms = max((t.get("rms_m", np.inf) for t in track), default=np.inf)
    worst_max = max((t.get("max_m", np.inf) for t in track), default=np.inf)
    misses = sum(p["misses"] for p in per)
    completed = all_completed(summaries)
    # The processes' own CPU (the last vehicle to finish saw the most of it), per vehicle-second.
    sides = {}
    for side in ("edge", "vehicle"):
        cpus = [p[f"{side}_cpu_s"] for p in per if p.get(f"{side}_cpu_s") is not None]
        sides[side] = max(cpus) / (k * wall_s) if cpus and wall_s > 0 else float("nan")
    busy = [p["edge_busy"] for p in per if p.get("edge_busy") is not None]

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if a.size else float("nan")

    return {
        "rate_hz": rate_hz, "horizon": horizon, "k": k, "completed_all": completed,
        "misses": misses, "fallback_steps": sum(p.get("fallback_steps", 0) for p in per),
        "step_p50_ms": pct(steps, 50), "step_p99_ms": pct(steps, 99),
        "step_max_ms": float(steps.max()) if steps.size else float("nan"),
        "spread": max(medians) / min(medians) if medians and min(medians) > 0 else float("nan"),
        "vehicle_step_medians_ms": medians, "L_total_p99_ms": pct(lt, 99),
        "worst_rms_m": worst_rms, "worst_max_m": worst_max,
        "cpu_s_per_vehicle_s": cpu_s / (k * wall_s) if wall_s > 0 else float("nan"),
        "edge_cpu_s_per_vehicle_s": sides["edge"], "vehicle_cpu_s_per_vehicle_s": sides["vehicle"],
        "edge_loop_busy": max(busy) if busy else float("nan"),
        "held": completed and misses == 0 and worst_max <= MAX_M and worst_rms <= RMS_M,
        "loadavg_before": load, "wall_s": wall_s,
        "per_vehicle": [
            {"vehicle": s.get("vehicle"), "completed": s.get("completed"),
             "reason": s.get("reason", s.get("error")), "tracking": s.get("tracking")}
            for s in summaries
        ],
    }  # fmt: skip


def _cells(r: dict) -> list[str]:
    def f(v: Any, fmt: str) -> str:
        return "-" if v is None or v != v or v == np.inf else format(v, fmt)

    return [
        f"{r['rate_hz']:g}", str(r["horizon"]), str(r["k"]), "yes" if r["completed_all"] else "NO",
        str(r["misses"]), str(r.get("fallback_steps", "-")), f(r["step_p50_ms"], ".2f"),
        f(r["step_p99_ms"], ".2f"), f(r["step_max_ms"], ".2f"), f(r["spread"], ".2f"),
        f(r["L_total_p99_ms"], ".2f"),
        f(r["worst_rms_m"], ".3f"), f(r["worst_max_m"], ".3f"),
        f(r["cpu_s_per_vehicle_s"], ".3f"), f(r["edge_cpu_s_per_vehicle_s"], ".3f"),
        f(r["vehicle_cpu_s_per_vehicle_s"], ".3f"), f(r.get("edge_loop_busy"), ".0%"),
        "yes" if r["held"] else "NO",
        f(r["loadavg_before"], ".2f"),
    ]  # fmt: skip


def table(rows: list[dict]) -> str:
    return markdown_table(HEADER, [_cells(r) for r in rows])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.fleet", description=__doc__.split("\n")[0])
    ap.add_argument("--ks", default="1,5,10,15,20,25,30,40")
    ap.add_argument("--configs", default="50:20,100:40", help="RATE_HZ:HORIZON, comma separated")
    ap.add_argument("--seconds", type=float, default=20.0, help="trajectory phase per flight")
    ap.add_argument("--processes", choices=("shared", "pairs"), default="shared")
    ap.add_argument("--mission", default="circle")
    ap.add_argument("--out", default="runs/bench_fleet")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--keep-going", action="store_true", help="fly every K, even after a miss")
    args = ap.parse_args(argv)
    ks = [int(k) for k in args.ks.split(",")]
    configs = [(float(c.split(":")[0]), int(c.split(":")[1])) for c in args.configs.split(",")]
    rows: list[dict] = []
    largest: dict[str, int | None] = {}
    t_start = time.monotonic()
    for rate, horizon in configs:
        best = None
        for k in ks:
            load = os.getloadavg()[0]
            print(
                f"[{rate:g} Hz N={horizon} K={k}] {args.mission} {args.seconds:g} s, "
                f"{args.processes} processes (load {load:.2f}, {time.monotonic() - t_start:.0f} s"
                " so far)",
                file=sys.stderr,
                flush=True,
            )
            settings = resolve(mission=args.mission, horizon=horizon, rate_hz=rate,
                               duration_cut_s=args.seconds)  # fmt: skip
            cpu0, t0 = _children_cpu_s(), time.monotonic()
            summaries = fly_fleet(
                k, Path(args.out) / f"{rate:g}hz_N{horizon}_K{k}", settings,
                timeout_s=args.seconds + 120.0, quiet=True, processes=args.processes,
            )  # fmt: skip
            cpu_s, wall_s = _children_cpu_s() - cpu0, time.monotonic() - t0
            row = fleet_row(rate, horizon, k, summaries, cpu_s, wall_s, load)
            rows.append(row)
            print(table([row]).splitlines()[-1], file=sys.stderr, flush=True)
            for v in row["per_vehicle"]:
                if not v["completed"]:
                    print(f"  vehicle {v['vehicle']}: {v['reason']}", file=sys.stderr, flush=True)
            if row["held"]:
                best = k
            elif not args.keep_going:
                break
        largest[f"{rate:g}Hz_N{horizon}"] = best
    print(table(rows))
    for name, best in largest.items():
        print(f"{name}: largest K that held every deadline: {best if best else 'none'}")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "rows": rows,
                    "largest_k": largest,
                    "seconds": args.seconds,
                    "processes": args.processes,
                    "mission": args.mission,
                    "cpus": os.cpu_count(),
                },
                indent=2,
                default=float,
            )  # fmt: skip
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
