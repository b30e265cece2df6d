"""Does publishing on the Zenoh bus cost the control path anything? L_total with the bus on vs
off, alternating flights in one run (so machine load hits both alike).

    python -m bench.bus [--pairs 3] [--seconds 20] [--json FILE]

L_total is measured on the vehicle's clock per command (state stamp -> command applied), so it
includes everything the edge does between receiving a state and sending its command.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
from pathlib import Path

import numpy as np

from edgempc.latency import clock_info, latency_series
from edgempc.runs import fly_cell
from runlog.reader import read_log


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bus", description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--out", default="runs/bench_bus")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    samples: dict[str, list[np.ndarray]] = {"off": [], "on": []}
    steps: dict[str, list[np.ndarray]] = {"off": [], "on": []}
    for i in range(args.pairs):
        for mode in ("off", "on") if i % 2 == 0 else ("on", "off"):
            print(f"pair {i + 1}/{args.pairs}: bus {mode}", file=sys.stderr, flush=True)
            bus = out / f"bus_{i}_{mode}.toml"
            bus.write_text(f'enabled = true\nlisten = ["tcp/127.0.0.1:{_free_tcp_port()}"]\n')
            run = out / f"{i}_{mode}"
            fly_cell(run, "--duration", str(args.seconds), "--bus", mode, "--bus-config", str(bus))
            v, e = read_log(run / "vehicle.mcap"), read_log(run / "edge.mcap")
            samples[mode].append(latency_series(v, e, clock_info(v, e)).L_total)
            steps[mode].append(np.array([c["prev_step_ms"] for c in e.topic("/edge/command")][2:]))
    rows = {}
    for mode in ("off", "on"):
        a, b = np.concatenate(samples[mode]), np.concatenate(steps[mode])
        rows[mode] = {
            "n": int(a.size),
            "L_total_median_ms": float(np.median(a)),
            "L_total_p99_ms": float(np.percentile(a, 99)),
            "step_median_ms": float(np.median(b)),
            "step_p99_ms": float(np.percentile(b, 99)),
        }
    keys = ("L_total_median_ms", "L_total_p99_ms", "step_median_ms", "step_p99_ms")
    print(f"{'bus':>4} {'n':>7} " + " ".join(f"{k:>18}" for k in keys))
    for mode, r in rows.items():
        print(f"{mode:>4} {r['n']:>7} " + " ".join(f"{r[k]:>18.3f}" for k in keys))
    growth = {k: rows["on"][k] - rows["off"][k] for k in keys}
    print("on - off: " + ", ".join(f"{k} {v:+.3f}" for k, v in growth.items()))
    print(
        "L_total includes the wait for the control tick, whose phase against the telemetry is"
        " random per flight; the control step itself (receive..publish) is the cost the bus adds."
    )
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "growth_ms": growth}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
