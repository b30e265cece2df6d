"""How much faster than real time a lockstep flight runs (sim seconds per wall second).

    python -m bench.lockstep [--rates 20,50] [--horizon 20] [--seconds 60] [--repeats 3]
                             [--processes one,two] [--physics compiled] [--json FILE]

Each cell flies `edgempc fly --lockstep`; the factor is the flight's sim time (first to last
command, on the vehicle's clock) over the wall time the edge took for it (its own clock), so
start-up and solver warm-up are not counted. Real time is factor 1.

The baseline, flown in the same run and interleaved with the default so that the machine's
load falls on both alike: `--lockstep-processes two`, vehicle and edge as two processes over
UDP (the default flies them in one, edgempc.inprocess). `--physics compiled,python` adds the
truth model stepped in Python. Every cell is flown `--repeats` times; the table shows the
median factor and the range, and the ratio of the medians to the two-process cell of the same
rate, compensation and physics. Last, the floor under the targets, timed in the same run: a
target of F x at R Hz leaves 1e6 / (F R) us for a whole period (edge, vehicle, codec, logs), and
two parts of it that every period pays whatever else is made faster: the RTI's QP alone (the
Riccati law's two passes at N = 20, `bench.micro`'s rows) and the MAVLink codec's share
(pymavlink: the command and the state encoded, the two datagrams decoded). Beside them, where
a period went (`period_parts`, medians over the cell's runs): the period's median and mean, the
edge's share (state in -> command out), the command's trip, the vehicle's share (command in ->
its next state at the edge), and the tail: the wall time spent beyond the median period.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from edgempc.runs import fly_cell
from runlog.reader import read_log

# In one process, >= 100x real time at 50 Hz and >= 200x at 20 Hz, N = 20.
TARGETS, TARGET_N = {50.0: 100.0, 20.0: 200.0}, 20
PARTS = ("period_p50_us", "period_mean_us", "edge_p50_us", "uplink_p50_us", "vehicle_p50_us",
         "tail")  # fmt: skip


def qp_floor_us(n: int = 1000) -> tuple[float, float]:
    """(p50, p99) us of the RTI's QP alone at N = 20 on a circle point, as the controller solves
    it with no input bound active: the Riccati law's backward pass (prepared) and its feedback
    (bench.micro's rows mpc prepare and mpc feedback; the linearisation left out)."""
    from bench.micro import feedback_rows

    (_, _, fb, _, _), (_, _, prep, _, lin) = feedback_rows(n, horizon=TARGET_N)
    law = np.median(fb) + np.median(prep) - np.median(lin)
    law_p99 = np.percentile(fb, 99) + np.percentile(prep, 99) - np.median(lin)
    return float(law), float(law_p99)


def codec_floor_us(n: int = 2000) -> tuple[float, float]:
    """(p50, p99) us of one period's codec work: the edge's command and the vehicle's state
    (LOCAL_POSITION_NED + ATTITUDE, one datagram) encoded, both datagrams decoded."""
    from mavlink_bridge.codec import MavCodec
    from mavlink_bridge.messages import Attitude, LocalPositionNed, SetAttitudeTarget

    edge, vehicle = MavCodec(255, 190), MavCodec(1, 1)
    times = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter_ns()
        stamp = 20 * i + 20
        state = vehicle.encode(LocalPositionNed(stamp, (0.1, 0.2, -1.0), (0.3, 0.0, 0.0)))
        state += vehicle.encode(Attitude(stamp, 0.01, -0.02, 0.0, (0.0, 0.0, 0.0)))
        got = edge.decode_datagram(state, t0)
        cmd = edge.encode(SetAttitudeTarget(stamp, (1.0, 0.0, 0.0, 0.0), 0.5))
        got += vehicle.decode_datagram(cmd, t0)
        times[i] = (time.perf_counter_ns() - t0) / 1e3
        assert len(got) == 3
    return float(np.median(times)), float(np.percentile(times, 99))


def factor(run: Path) -> tuple[float, float, float]:
    edge = read_log(run / "edge.mcap")
    cmds = edge.topic("/edge/command")
    sim_s = (cmds[-1]["time_boot_ms"] - cmds[0]["time_boot_ms"]) / 1000.0
    wall_s = (cmds[-1]["t_send_ns"] - cmds[0]["t_send_ns"]) / 1e9
    return sim_s, wall_s, sim_s / wall_s


def period_parts(run: Path) -> dict[str, float]:
    """Where a period went, medians in us, from both logs (one host: the edge's receive and send
    stamps and the vehicle's receive stamps are all CLOCK_MONOTONIC): the period between
    states, the edge's state-in to command-out, the command's trip, and the vehicle's command-in
    to its next state's arrival at the edge; `tail` is the share of wall time spent beyond the
    median period."""
    edge, vehicle = read_log(run / "edge.mcap"), read_log(run / "vehicle.mcap")
    states = sorted(
        (s["t_rx_ns"], s["time_boot_ms"]) for s in edge.topic("/edge/state") if s["time_boot_ms"]
    )
    sent = {c["time_boot_ms"]: c["t_send_ns"] for c in edge.topic("/edge/command")}
    rx = {c["state_stamp_ms"]: c["t_rx_mono_ns"] for c in vehicle.topic("/vehicle/command")}
    period = np.diff([t for t, _ in states]) / 1e3
    parts = np.array(
        [
            ((sent[s0] - t0) / 1e3, (rx[s0] - sent[s0]) / 1e3, (t1 - rx[s0]) / 1e3)
            for (t0, s0), (t1, _) in zip(states[:-1], states[1:], strict=True)
            if s0 in sent and s0 in rx
        ]
    )
    med = float(np.median(period))
    return {
        "period_p50_us": med,
        "period_mean_us": float(period.mean()),
        "edge_p50_us": float(np.median(parts[:, 0])),
        "uplink_p50_us": float(np.median(parts[:, 1])),
        "vehicle_p50_us": float(np.median(parts[:, 2])),
        "tail": float(np.clip(period - med, 0.0, None).sum() / period.sum()),
    }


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
    ap.add_argument("--processes", default="one,two")
    ap.add_argument("--physics", default="compiled")
    ap.add_argument("--out", default="runs/bench_lockstep")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    cells = [
        (float(rate), comp, physics, procs)
        for rate in args.rates.split(",")
        for comp in args.compensation.split(",")
        for physics in args.physics.split(",")
        for procs in args.processes.split(",")
    ]
    runs: dict[tuple, list[dict]] = {cell: [] for cell in cells}
    total = len(cells) * args.repeats
    done = 0
    for rep in range(args.repeats):
        for rate, comp, physics, procs in cells:
            done += 1
            print(
                f"[{done}/{total}] lockstep {rate:g} Hz, compensation {comp}, {physics} physics,"
                f" {procs} process(es)",
                file=sys.stderr,
                flush=True,
            )
            run = Path(args.out) / f"{rate:g}hz_{comp}_{physics}_{procs}_{rep}"
            s = fly_cell(
                run, "--lockstep", "--mission", args.mission, "--horizon", str(args.horizon),
                "--rate", str(rate), "--duration", str(args.seconds), "--compensation", comp,
                "--lockstep-physics", physics, "--lockstep-processes", procs,
            )  # fmt: skip
            if not s.get("completed"):
                print(f"  flight failed: {s.get('error', '')[-300:]}", file=sys.stderr)
                continue
            sim_s, wall_s, f = factor(run)
            runs[(rate, comp, physics, procs)].append(
                {"sim_s": sim_s, "wall_s": wall_s, "factor": f,
                 "rms_m": s.get("tracking", {}).get("rms_m"), **period_parts(run)}
            )  # fmt: skip

    rows = []
    print(
        f"{'rate_hz':>8} {'N':>4} {'comp':>5} {'physics':>9} {'procs':>5} {'sim_s':>6} "
        f"{'x real':>7} {'range':>13} {'rms_m':>7} {'vs two':>7}   period us p50/mean  edge  up"
        "  vehicle tail"
    )
    for rate, comp, physics, procs in cells:
        got = runs[(rate, comp, physics, procs)]
        if not got:
            continue
        med = statistics.median(r["factor"] for r in got)
        base = runs.get((rate, comp, physics, "two"))
        ratio = med / statistics.median(r["factor"] for r in base) if base else float("nan")
        row = {
            "rate_hz": rate, "horizon": args.horizon, "compensation": comp, "physics": physics,
            "processes": procs, "factor_median": med, "factor_min": min(r["factor"] for r in got),
            "factor_max": max(r["factor"] for r in got), "ratio_vs_two": ratio,
            "sim_s": got[0]["sim_s"], "rms_m": got[0]["rms_m"], "runs": got,
        }  # fmt: skip
        parts = {k: statistics.median(r[k] for r in got) for k in PARTS}
        row.update(parts)
        rows.append(row)
        print(
            f"{rate:>8g} {args.horizon:>4} {comp:>5} {physics:>9} {procs:>5} {row['sim_s']:>6.1f} "
            f"{med:>7.1f} {row['factor_min']:>6.1f}-{row['factor_max']:<6.1f} "
            f"{row['rms_m']:>7.4f} {ratio:>6.2f}x   {parts['period_p50_us']:>9.0f}/"
            f"{parts['period_mean_us']:<5.0f} {parts['edge_p50_us']:>7.0f} "
            f"{parts['uplink_p50_us']:>3.0f} {parts['vehicle_p50_us']:>8.0f} {parts['tail']:>4.0%}"
        )
    for r in rows:
        target = TARGETS.get(r["rate_hz"])
        if target is None or r["processes"] != "one" or r["horizon"] != TARGET_N:
            continue
        verdict = "holds" if r["factor_median"] >= target else "MISSED"
        print(
            f"target: >= {target:g}x real time in one process at N = {TARGET_N}, "
            f"{r['rate_hz']:g} Hz, compensation {r['compensation']}, {r['physics']} physics: "
            f"median {r['factor_median']:.1f}x, {verdict}"
        )
    floor = None
    if any(r["processes"] == "one" for r in rows):
        floor = {"qp": qp_floor_us(), "codec": codec_floor_us()}
        qp, codec = floor["qp"][0], floor["codec"][0]
        for rate, target in sorted(TARGETS.items()):
            budget = 1e6 / (target * rate)
            print(
                f"floor: {target:g}x at {rate:g} Hz leaves {budget:.0f} us per period; the QP "
                f"alone takes {qp:.0f} us (p50, N = {TARGET_N}) and the codec {codec:.0f} us: "
                f"{(qp + codec) / budget:.0%} of it before the model, the estimator, the vehicle "
                "and the logs"
            )
    if args.json:
        out = {"rows": rows}
        if floor is not None:
            out["floor_us"] = {k: {"p50": v[0], "p99": v[1]} for k, v in floor.items()}
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
