"""Tracking over a grid of missions, horizons and rates, flown for real: `edgempc fly` per
cell, UDP on loopback.

    python -m bench.tracking [--missions circle,spiral] [--horizons 20,40,100]
                             [--rates 20,50,100] [--duration S] [--out DIR] [--json FILE]

Each cell is a whole `fly` (take-off, hover, trajectory, land) in real time, so the full grid of
circle and spiral takes about 40 minutes; `--duration` cuts each trajectory phase short.
Prints a table of RMS / max tracking error, horizon time and solve times, and the pass/fail of
the bounds (max <= 0.25 m and RMS <= 0.10 m; fast_circle max <= 0.4 m).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from edgempc.runs import fly_cell

BOUNDS = {"fast_circle": (0.4, None)}  # mission -> (max_m, rms_m); default below
DEFAULT_BOUNDS = (0.25, 0.10)


def _num(value: float | None) -> float:
    return float("nan") if value is None else value  # summary.json writes a NaN as null


def passes(mission: str, tracking: dict) -> bool:
    max_m, rms_m = BOUNDS.get(mission, DEFAULT_BOUNDS)
    return _num(tracking["max_m"]) <= max_m and (rms_m is None or _num(tracking["rms_m"]) <= rms_m)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.tracking", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--missions", default="circle,spiral")
    ap.add_argument("--horizons", default="20,40,100")
    ap.add_argument("--rates", default="20,50,100")
    ap.add_argument("--duration", type=float, help="cut each trajectory phase to S seconds")
    ap.add_argument("--out", default="runs/bench_tracking")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    cells = [
        (m, int(n), float(r))
        for m in args.missions.split(",")
        for n in args.horizons.split(",")
        for r in args.rates.split(",")
    ]
    rows = []
    t_start = time.monotonic()
    for i, (mission, horizon, rate) in enumerate(cells, 1):
        run = Path(args.out) / f"{mission}_N{horizon}_{rate:g}hz"
        cell_args = ["--mission", mission, "--horizon", str(horizon), "--rate", str(rate)]
        if args.duration:
            cell_args += ["--duration", str(args.duration)]
        elapsed = time.monotonic() - t_start
        print(
            f"[{i}/{len(cells)}] {mission} N={horizon} {rate:g} Hz  ({elapsed:.0f} s so far)",
            file=sys.stderr,
            flush=True,
        )
        s = fly_cell(run, *cell_args)
        if "tracking" not in s:
            print(s.get("error", ""), file=sys.stderr)
            rows.append(
                {"mission": mission, "horizon": horizon, "rate_hz": rate, "completed": False}
            )
            continue
        rows.append(
            {
                "mission": mission,
                "horizon": horizon,
                "rate_hz": rate,
                "horizon_time_s": _num(s["horizon_time_s"]),
                "completed": s["completed"],
                "flown_s": _num(s["duration_s"]),
                "rms_m": _num(s["tracking"]["rms_m"]),
                "max_m": _num(s["tracking"]["max_m"]),
                "p50_ms": _num(s["solve_ms"]["p50"]),
                "p99_ms": _num(s["solve_ms"]["p99"]),
                "misses": s["solve_ms"]["misses"],
                "pass": bool(s["completed"]) and passes(mission, s["tracking"]),
            }
        )
    header = (
        f"{'mission':<12} {'N':>4} {'Hz':>5} {'ahead_s':>7} {'flown_s':>7} {'rms_m':>7} "
        f"{'max_m':>7} {'p50_ms':>7} {'p99_ms':>7} {'miss':>5} pass"
    )
    print(header)
    for r in rows:
        if "rms_m" not in r:
            print(f"{r['mission']:<12} {r['horizon']:>4} {r['rate_hz']:>5g}  FAILED TO RUN")
            continue
        print(
            f"{r['mission']:<12} {r['horizon']:>4} {r['rate_hz']:>5g} {r['horizon_time_s']:>7.2f} "
            f"{r['flown_s']:>7.1f} {r['rms_m']:>7.4f} {r['max_m']:>7.4f} {r['p50_ms']:>7.2f} "
            f"{r['p99_ms']:>7.2f} {r['misses']:>5} {'yes' if r['pass'] else 'NO'}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows}, indent=2))
    return 0 if all(r.get("pass") for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
