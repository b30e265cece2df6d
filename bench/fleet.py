"""How many vehicles one edge host serves: fleets of K = 1, 2, 3... flown for real, to a miss.

    python -m bench.fleet [--max-k 6] [--seconds S] [--rate 50] [--horizon 20]
                          [--mission circle] [--out DIR] [--json FILE]

Each K is one `edgempc.fleet.fly_fleet`: K vehicle processes and K edge processes on this host,
each pair over its own UDP port on loopback, all in real time (take-off, hover, S seconds of the
trajectory, land). A K *holds its deadlines* when every vehicle completed its mission and no solve
passed its deadline (the control period: `solve_ms.misses` of every summary is 0). The sweep
stops at the first K that does not hold and prints the largest K that did.

Solve percentiles are over all the fleet's solves pooled (every vehicle's `/edge/command`);
`p99/period` is that p99 over the control period. Progress goes to stderr, the table to stdout.
Each row is one real-time flight, so it is as noisy as the host: `load before` is the 1-minute
load average when the K started; anything else running on the machine moves the result.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from edgempc.fleet import all_completed, fly_fleet, markdown_table, total_misses
from edgempc.run_settings import resolve
from runlog.reader import read_log

HEADER = (
    "K",
    "completed all",
    "solve p50 ms",
    "p99 ms",
    "max ms",
    "misses",
    "holds",
    "max track m",
    "p99/period",
    "load before",
)


def pooled_solve_ms(summaries: list[dict[str, Any]]) -> np.ndarray:
    """Every solve time of the fleet (ms), from each vehicle's edge log."""
    parts = []
    for s in summaries:
        path = Path(s["run_dir"]) / "edge.mcap"
        if path.exists():
            try:
                parts.append([c["solve_ms"] for c in read_log(path).topic("/edge/command")])
            except Exception:  # a truncated log of a killed edge: its summary says so
                continue
    return np.asarray([v for p in parts for v in p], dtype=float)


def fleet_row(k: int, summaries: list[dict[str, Any]], rate_hz: float, load: float) -> dict:
    solves = pooled_solve_ms(summaries)
    period_ms = 1000.0 / rate_hz
    if solves.size:
        p50, p99, mx = (float(np.median(solves)), float(np.percentile(solves, 99)), solves.max())
    else:
        p50 = p99 = mx = float("nan")
    holds = sum(
        sum(1 for t in s.get("failsafe", {}).get("transitions", []) if t.get("to") == "HOLD")
        for s in summaries
    )
    track = [s.get("tracking", {}).get("max_m", float("nan")) for s in summaries]
    misses = total_misses(summaries)
    completed = all_completed(summaries)
    return {
        "k": k,
        "completed_all": completed,
        "solves": int(solves.size),
        "p50_ms": p50,
        "p99_ms": p99,
        "max_ms": float(mx),
        "misses": misses,
        "holds": holds,
        "max_track_m": float(np.nanmax(track)) if track and not np.all(np.isnan(track)) else None,
        "p99_over_period": p99 / period_ms,
        "period_ms": period_ms,
        "loadavg_before": load,
        "held": completed and misses == 0,
        "per_vehicle": [
            {
                "vehicle": s.get("vehicle"),
                "completed": s.get("completed"),
                "reason": s.get("reason", s.get("error")),
                "tracking": s.get("tracking"),
                "solve_ms": s.get("solve_ms"),
            }
            for s in summaries
        ],
    }


def _cells(r: dict) -> list[str]:
    def f(v: Any, fmt: str) -> str:
        return "-" if v is None or v != v else format(v, fmt)

    return [
        str(r["k"]),
        "yes" if r["completed_all"] else "NO",
        f(r["p50_ms"], ".2f"),
        f(r["p99_ms"], ".2f"),
        f(r["max_ms"], ".2f"),
        str(r["misses"]),
        str(r["holds"]),
        f(r["max_track_m"], ".3f"),
        f(r["p99_over_period"], ".3f"),
        f(r["loadavg_before"], ".2f"),
    ]


def table(rows: list[dict]) -> str:
    return markdown_table(HEADER, [_cells(r) for r in rows])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.fleet", description=__doc__.split("\n")[0])
    ap.add_argument("--max-k", type=int, default=6)
    ap.add_argument("--min-k", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=20.0, help="trajectory phase per flight")
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--mission", default="circle")
    ap.add_argument("--out", default="runs/bench_fleet")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument(
        "--keep-going", action="store_true", help="fly every K up to --max-k, even after a miss"
    )
    args = ap.parse_args(argv)
    rows: list[dict] = []
    largest = args.min_k - 1  # K held from min_k up to here
    t_start = time.monotonic()
    for k in range(args.min_k, args.max_k + 1):
        load = os.getloadavg()[0]
        print(
            f"[K={k}] {args.mission} {args.seconds:g} s, N={args.horizon}, {args.rate:g} Hz "
            f"(load {load:.2f}, {time.monotonic() - t_start:.0f} s so far)",
            file=sys.stderr,
            flush=True,
        )
        summaries = fly_fleet(
            k,
            Path(args.out) / f"K{k}",
            resolve(
                mission=args.mission,
                horizon=args.horizon,
                rate_hz=args.rate,
                duration_cut_s=args.seconds,
            ),
            timeout_s=args.seconds + 120.0,  # a hung fleet is stopped, and counts as failed
            quiet=True,
        )
        row = fleet_row(k, summaries, args.rate, load)
        rows.append(row)
        print(table([row]).splitlines()[-1], file=sys.stderr, flush=True)
        for v in row["per_vehicle"]:
            if not v["completed"]:
                print(f"  vehicle {v['vehicle']}: {v['reason']}", file=sys.stderr, flush=True)
        if row["held"]:
            largest = k if largest == k - 1 else largest
        elif not args.keep_going:
            break
    print(table(rows))
    if largest < args.min_k:
        print(f"largest K that held its deadlines: none (K = {args.min_k} did not)")
    else:
        note = " (the limit is higher: raise --max-k)" if largest == args.max_k else ""
        print(f"largest K that held its deadlines: {largest}{note}")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "rows": rows,
                    "largest_k": largest if largest >= args.min_k else None,
                    "rate_hz": args.rate,
                    "horizon": args.horizon,
                    "seconds": args.seconds,
                    "mission": args.mission,
                    "cpus": os.cpu_count(),
                },
                indent=2,
                default=float,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
