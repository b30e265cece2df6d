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
    for i in range(args.pairs):
        for mode in ("off", "on") if i % 2 == 0 else ("on", "off"):
            print(f"pair {i + 1}/{args.pairs}: bus {mode}", file=sys.stderr, flush=True)
            bus = out / f"bus_{i}_{mode}.toml"
            bus.write_text(f'enabled = true\nlisten = ["tcp/127.0.0.1:{_free_tcp_port()}"]\n')
            run = out / f"{i}_{mode}"
            fly_cell(run, "--duration", str(args.seconds), "--bus", mode, "--bus-config", str(bus))
            v, e = read_log(run / "vehicle.mcap"), read_log(run / "edge.mcap")
            samples[mode].append(latency_series(v, e, clock_info(v, e)).L_total)
    rows = {}
    for mode, arrays in samples.items():
        a = np.concatenate(arrays)
        rows[mode] = {
            "n": int(a.size),
            "median_ms": float(np.median(a)),
            "p99_ms": float(np.percentile(a, 99)),
        }
    d99 = rows["on"]["p99_ms"] - rows["off"]["p99_ms"]
    d50 = rows["on"]["median_ms"] - rows["off"]["median_ms"]
    print(f"{'bus':>4} {'n':>7} {'L_total median ms':>18} {'L_total p99 ms':>15}")
    for mode, r in rows.items():
        print(f"{mode:>4} {r['n']:>7} {r['median_ms']:>18.3f} {r['p99_ms']:>15.3f}")
    print(f"on - off: median {d50:+.3f} ms, p99 {d99:+.3f} ms (target: p99 grows < 0.2 ms)")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "p99_growth_ms": d99}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
