"""How much faster than real time a lockstep flight runs (sim seconds per wall second).

    python -m bench.lockstep [--rates 20,50] [--horizon 20] [--seconds 60] [--json FILE]

Each row flies `edgempc fly --lockstep`; the factor is the flight's sim time (first to last
command, on the vehicle's clock) over the wall time the edge took for it (its own monotonic
clock), so process start-up and solver warm-up are not counted. Real time is factor 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from edgempc.runs import fly_cell
from runlog.reader import read_log


def factor(run: Path) -> tuple[float, float, float]:
    edge = read_log(run / "edge.mcap")
    cmds = edge.topic("/edge/command")
    sim_s = (cmds[-1]["time_boot_ms"] - cmds[0]["time_boot_ms"]) / 1000.0
    wall_s = (cmds[-1]["t_send_ns"] - cmds[0]["t_send_ns"]) / 1e9
    return sim_s, wall_s, sim_s / wall_s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.lockstep", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--mission", default="circle")
    ap.add_argument("--rates", default="20,50")
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--out", default="runs/bench_lockstep")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    rows = []
    for rate in (float(r) for r in args.rates.split(",")):
        for comp in ("on", "off"):
            print(f"lockstep at {rate:g} Hz, compensation {comp}", file=sys.stderr, flush=True)
            run = Path(args.out) / f"{rate:g}hz_{comp}"
            s = fly_cell(
                run, "--lockstep", "--mission", args.mission, "--horizon", str(args.horizon),
                "--rate", str(rate), "--duration", str(args.seconds), "--compensation", comp,
            )  # fmt: skip
            sim_s, wall_s, f = factor(run)
            rows.append(
                {"rate_hz": rate, "horizon": args.horizon, "compensation": comp, "sim_s": sim_s,
                 "wall_s": wall_s, "factor": f, "completed": s.get("completed"),
                 "rms_m": s.get("tracking", {}).get("rms_m")}
            )  # fmt: skip
    print(
        f"{'rate_hz':>8} {'N':>4} {'comp':>5} {'sim_s':>7} {'wall_s':>7} {'x real':>7} {'rms_m':>7}"
    )
    for r in rows:
        print(
            f"{r['rate_hz']:>8g} {r['horizon']:>4} {r['compensation']:>5} {r['sim_s']:>7.1f} "
            f"{r['wall_s']:>7.2f} {r['factor']:>7.1f} {r['rms_m']:>7.4f}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
