"""How much faster than real time a lockstep flight runs (sim seconds per wall second).

    python -m bench.lockstep [--rates 20,50] [--horizon 20] [--seconds 60] [--repeats 3]
                             [--json FILE]

Each cell flies `edgempc fly --lockstep`; the factor is the flight's sim time (first to last
command, on the vehicle's clock) over the wall time the edge took for it (its own monotonic
clock), so process start-up and solver warm-up are not counted. Real time is factor 1.

The baseline, flown in the same run and interleaved with the default so that the machine's
load falls on both alike: `--lockstep-physics python`, the truth model stepped in Python (how
lockstep ran before its periods were compiled). Every cell is flown `--repeats` times; the
table shows the median factor and the range, and the ratio of the medians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from edgempc.runs import fly_cell
from runlog.reader import read_log

TARGET_FACTOR, TARGET_RATE_HZ, TARGET_N = 50.0, 20.0, 20  # issue 5: >= 50x at N = 20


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
    ap.add_argument("--horizon", type=int, default=TARGET_N)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compensation", default="on,off")
    ap.add_argument("--out", default="runs/bench_lockstep")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    cells = [
        (float(rate), comp, physics)
        for rate in args.rates.split(",")
        for comp in args.compensation.split(",")
        for physics in ("compiled", "python")
    ]
    runs: dict[tuple, list[dict]] = {cell: [] for cell in cells}
    total = len(cells) * args.repeats
    done = 0
    for rep in range(args.repeats):
        for rate, comp, physics in cells:
            done += 1
            print(
                f"[{done}/{total}] lockstep {rate:g} Hz, compensation {comp}, {physics} physics",
                file=sys.stderr,
                flush=True,
            )
            run = Path(args.out) / f"{rate:g}hz_{comp}_{physics}_{rep}"
            s = fly_cell(
                run, "--lockstep", "--mission", args.mission, "--horizon", str(args.horizon),
                "--rate", str(rate), "--duration", str(args.seconds), "--compensation", comp,
                "--lockstep-physics", physics,
            )  # fmt: skip
            if not s.get("completed"):
                print(f"  flight failed: {s.get('error', '')[-300:]}", file=sys.stderr)
                continue
            sim_s, wall_s, f = factor(run)
            runs[(rate, comp, physics)].append(
                {"sim_s": sim_s, "wall_s": wall_s, "factor": f,
                 "rms_m": s.get("tracking", {}).get("rms_m")}
            )  # fmt: skip

    rows = []
    print(
        f"{'rate_hz':>8} {'N':>4} {'comp':>5} {'physics':>9} {'sim_s':>6} {'x real':>7} "
        f"{'range':>13} {'rms_m':>7} {'vs python':>9}"
    )
    for rate, comp, physics in cells:
        got = runs[(rate, comp, physics)]
        if not got:
            continue
        med = statistics.median(r["factor"] for r in got)
        base = runs[(rate, comp, "python")]
        ratio = med / statistics.median(r["factor"] for r in base) if base else float("nan")
        row = {
            "rate_hz": rate, "horizon": args.horizon, "compensation": comp, "physics": physics,
            "factor_median": med, "factor_min": min(r["factor"] for r in got),
            "factor_max": max(r["factor"] for r in got), "ratio_vs_python": ratio,
            "sim_s": got[0]["sim_s"], "rms_m": got[0]["rms_m"], "runs": got,
        }  # fmt: skip
        rows.append(row)
        print(
            f"{rate:>8g} {args.horizon:>4} {comp:>5} {physics:>9} {row['sim_s']:>6.1f} "
            f"{med:>7.1f} {row['factor_min']:>6.1f}-{row['factor_max']:<6.1f} "
            f"{row['rms_m']:>7.4f} {ratio:>8.2f}x"
        )
    target = [
        r
        for r in rows
        if r["rate_hz"] == TARGET_RATE_HZ
        and r["physics"] == "compiled"
        and r["horizon"] == TARGET_N
    ]
    for r in target:
        verdict = "holds" if r["factor_median"] >= TARGET_FACTOR else "MISSED"
        print(
            f"target: >= {TARGET_FACTOR:g}x real time at N = {TARGET_N}, {TARGET_RATE_HZ:g} Hz, "
            f"compensation {r['compensation']}: median {r['factor_median']:.1f}x, {verdict}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
