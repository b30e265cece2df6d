"""Delay compensation on vs off, flown for real: the fast circle with sensor noise on and the
same injected delay each way, for several delays, in one run.

    python -m bench.compensation [--delays-ms 0,25,50,100] [--seconds 16] [--json FILE]

Prints RMS / max tracking error with compensation on and off, the reduction of the RMS, and the
estimator's own position error against the true state (from the vehicle log).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from edgempc.runs import fly_cell


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.compensation", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--mission", default="fast_circle")
    ap.add_argument("--delays-ms", default="0,25,50,100")
    ap.add_argument("--seconds", type=float, default=16.0, help="trajectory seconds per flight")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="runs/bench_compensation")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument(
        "--failsafe-config",
        help="failsafe TOML: with 100 ms each way commands arrive > 0.2 s old, which the default"
        " max_command_age_s refuses as stale",
    )
    args = ap.parse_args(argv)
    rows = []
    t_start = time.monotonic()
    for delay in (float(d) for d in args.delays_ms.split(",")):
        row = {"delay_ms_each_way": delay}
        for comp in ("on", "off"):
            print(
                f"delay {delay:g} ms, compensation {comp} ({time.monotonic() - t_start:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
            s = fly_cell(
                Path(args.out) / f"d{delay:g}_{comp}",
                "--mission", args.mission, "--duration", str(args.seconds),
                "--uplink-delay-ms", str(delay), "--downlink-delay-ms", str(delay),
                "--sensor-noise", "on", "--compensation", comp, "--seed", str(args.seed),
                *(["--failsafe-config", args.failsafe_config] if args.failsafe_config else []),
            )  # fmt: skip
            t = s.get("tracking", {})
            row[comp] = {
                "completed": s.get("completed", False),
                "rms_m": t.get("rms_m"),
                "max_m": t.get("max_m"),
                "estimator_pos_rms_m": s.get("estimator", {}).get("pos_rms_m"),
                "L_total_median_ms": s.get("latency_ms", {}).get("L_total", {}).get("median"),
            }
        on, off = row["on"], row["off"]
        row["rms_reduction"] = (
            1 - on["rms_m"] / off["rms_m"] if on["rms_m"] and off["rms_m"] else None
        )
        rows.append(row)
    cols = (
        "delay ms",
        "L_total ms",
        "rms on",
        "max on",
        "rms off",
        "max off",
        "reduction",
        "est rms",
    )
    print(" ".join(f"{c:>10}" for c in cols))
    for r in rows:
        on, off = r["on"], r["off"]
        print(
            f"{r['delay_ms_each_way']:>10g} {on['L_total_median_ms'] or float('nan'):>10.1f} "
            f"{on['rms_m']:>10.3f} {on['max_m']:>10.3f} "
            f"{off['rms_m']:>10.3f} {off['max_m']:>10.3f} "
            f"{(r['rms_reduction'] or float('nan')) * 100:>9.0f}% "
            f"{on['estimator_pos_rms_m']:>10.3f}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
