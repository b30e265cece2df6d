"""Delay compensation on vs off, flown for real: the fast circle with sensor noise on and the
same injected delay each way, for several delays, in one run.

    python -m bench.compensation [--delays-ms 0,25,50,100] [--seconds 16] [--json FILE]

Prints RMS / max tracking error with compensation on and off, the reduction of the RMS, and the
estimator's own position error against the true state (from the vehicle log).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from configs.loader import to_dict
from configs.toml_writer import dump_toml
from edgempc.runs import fly_cell
from edgempc.settings_io import failsafe_config
from failsafe.monitor import FailsafeConfig


def _failsafe_for(delay_ms: float, run: Path, default: FailsafeConfig) -> Path | None:
    """None (the default failsafe settings), unless commands would arrive older than they
    allow (the vehicle refuses those as stale and never hands the edge control): then a file
    in the run with max_command_age_s above the round trip plus a period's margin."""
    needed_s = 2 * delay_ms / 1000.0 + 0.1
    if needed_s <= default.max_command_age_s:
        return None
    run.mkdir(parents=True, exist_ok=True)
    path = run / "failsafe.toml"
    relaxed = dataclasses.replace(default, max_command_age_s=round(needed_s + 0.2, 3))
    path.write_text(dump_toml(to_dict(relaxed)))
    return path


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
        help="failsafe TOML for every row (default: configs/failsafe.toml, with max_command_age_s"
        " raised for the rows whose commands would arrive older than it allows)",
    )
    args = ap.parse_args(argv)
    rows = []
    default_fs = failsafe_config(None)
    t_start = time.monotonic()
    for delay in (float(d) for d in args.delays_ms.split(",")):
        row = {"delay_ms_each_way": delay}
        for comp in ("on", "off"):
            print(
                f"delay {delay:g} ms, compensation {comp} ({time.monotonic() - t_start:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
            run = Path(args.out) / f"d{delay:g}_{comp}"
            fs_file = args.failsafe_config or _failsafe_for(delay, run, default_fs)
            s = fly_cell(
                run,
                "--mission", args.mission, "--duration", str(args.seconds),
                "--uplink-delay-ms", str(delay), "--downlink-delay-ms", str(delay),
                "--sensor-noise", "on", "--compensation", comp, "--seed", str(args.seed),
                *(["--failsafe-config", str(fs_file)] if fs_file else []),
            )  # fmt: skip
            row["max_command_age_s"] = (
                failsafe_config(fs_file) if fs_file else default_fs
            ).max_command_age_s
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
        "cmd age s",
    )
    print(" ".join(f"{c:>10}" for c in cols))
    for r in rows:
        on, off = r["on"], r["off"]
        print(
            f"{r['delay_ms_each_way']:>10g} {on['L_total_median_ms'] or float('nan'):>10.1f} "
            f"{on['rms_m'] or float('nan'):>10.3f} {on['max_m'] or float('nan'):>10.3f} "
            f"{off['rms_m'] or float('nan'):>10.3f} {off['max_m'] or float('nan'):>10.3f} "
            f"{(r['rms_reduction'] or float('nan')) * 100:>9.0f}% "
            f"{on['estimator_pos_rms_m'] or float('nan'):>10.3f} "
            f"{r['max_command_age_s']:>10g}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
