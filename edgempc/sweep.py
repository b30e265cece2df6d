"""`edgempc sweep`: the paper's two latency experiments, flown in real time.

Experiment I: horizons 20..100 at 40 Hz (the paper's Table I). Experiment II: rates 20..100 Hz at
N = 20 (Table II). The paper's tables are the interval between consecutive commands at the
vehicle; ours are printed beside them, with the true split (d1, d2, d_down, L_total) next to it.
Each cell is a whole `fly`; the cell shared by both experiments (N = 20 at 40 Hz) flies once.
Cells fly the tick schedule unless `--schedule state` (the paper's edge stepped on its clock).
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

from edge_controller.settings import SCHEDULES
from edgempc.latency import PAPER_TABLE_I, PAPER_TABLE_II
from edgempc.runs import fly_cell

PAPER_ROWS = ("min", "lower_adjacent", "p25", "median", "p75", "upper_adjacent", "max")


def _bar(done: int, total: int, started: float, label: str) -> None:
    width = 30
    filled = int(width * done / total)
    elapsed = time.monotonic() - started
    eta = elapsed / done * (total - done) if done else float("nan")
    sys.stderr.write(
        f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} cells, "
        f"{elapsed:.0f} s, eta {eta:.0f} s  {label:<28}"
    )
    sys.stderr.flush()


def _num(value: object) -> float:
    """A number of a summary.json for the table: null (a NaN when written) and missing -> nan."""
    return float("nan") if value is None else float(value)


def table(title: str, column: str, cells: dict[int, dict], paper: dict[int, tuple]) -> list[str]:
    """Markdown: per column value, our inter-command rows beside the paper's."""
    keys = sorted(cells)
    lines = [f"### {title}", ""]
    lines.append("| ms | " + " | ".join(f"{column} {k}: ours / paper" for k in keys) + " |")
    lines.append("|---|" + "---|" * len(keys))
    for row in PAPER_ROWS:
        out = []
        for k in keys:
            ours = _num(cells[k].get("latency_ms", {}).get("inter_command", {}).get(row))
            theirs = paper[k][PAPER_ROWS.index(row)] if k in paper else float("nan")
            out.append(f"{ours:.3f} / {theirs:.3f}")
        lines.append(f"| {row.replace('_', ' ')} | " + " | ".join(out) + " |")
    for metric in ("d1", "d2", "solve", "d_down", "L_total"):
        vals = [_num(cells[k].get("latency_ms", {}).get(metric, {}).get("median")) for k in keys]
        lines.append(f"| {metric} median (ours) | " + " | ".join(f"{v:.3f}" for v in vals) + " |")
    vals = [_num(cells[k].get("tracking", {}).get("rms_m")) for k in keys]
    lines.append("| tracking RMS m (ours) | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
    return lines + [""]


def _distribution_plot(path: Path, title: str, column: str, runs: dict[int, Path]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from edgempc.latency import clock_info, latency_series
    from runlog.reader import read_log

    fig, ax = plt.subplots(figsize=(8, 4))
    for k, run in sorted(runs.items()):
        try:
            vehicle, edge = read_log(run / "vehicle.mcap"), read_log(run / "edge.mcap")
            lat = latency_series(vehicle, edge, clock_info(vehicle, edge))
        except (OSError, ValueError):
            continue
        if lat.inter_command.size:
            hi = np.percentile(lat.inter_command, 99.5)
            ax.hist(
                lat.inter_command[lat.inter_command <= hi],
                bins=100,
                histtype="step",
                label=f"{column} {k}",
            )
    ax.set_title(title)
    ax.set_xlabel("interval between consecutive commands [ms]")
    ax.set_ylabel("count")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sweep(args: argparse.Namespace) -> int:
    horizons = [int(v) for v in args.horizons.split(",")]
    rates = [float(v) for v in args.rates.split(",")]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cells: list[tuple[int, float]] = [(n, args.fixed_rate) for n in horizons]
    cells += [(args.fixed_horizon, r) for r in rates if (args.fixed_horizon, r) not in cells]
    results: dict[tuple[int, float], dict] = {}
    run_dirs: dict[tuple[int, float], Path] = {}
    started = time.monotonic()
    for i, (n, r) in enumerate(cells):
        _bar(i, len(cells), started, f"N={n} at {r:g} Hz")
        run = out / f"N{n}_{r:g}hz"
        cell_args = ["--mission", args.mission, "--horizon", str(n), "--rate", str(r)]
        cell_args += ["--duration", str(args.seconds), "--schedule", args.schedule]
        results[(n, r)] = fly_cell(run, *cell_args)
        run_dirs[(n, r)] = run
    _bar(len(cells), len(cells), started, "done")
    sys.stderr.write("\n")

    exp1 = {n: results[(n, args.fixed_rate)] for n in horizons}
    exp2 = {int(r): results[(args.fixed_horizon, r)] for r in rates}
    lines = [f"# Latency sweep ({args.mission}, {args.seconds:g} s of trajectory per cell)", ""]
    lines += table(f"Table I: horizons at {args.fixed_rate:g} Hz", "N", exp1, PAPER_TABLE_I)
    lines += table(f"Table II: rates at N = {args.fixed_horizon}", "Hz", exp2, PAPER_TABLE_II)
    failed = [
        f"N={n} {r:g} Hz: {s.get('error', s.get('reason', ''))[-300:]}"
        for (n, r), s in results.items()
        if not s.get("completed")
    ]
    if failed:
        lines += ["Cells that did not complete:", ""] + [f"- {f}" for f in failed] + [""]
    _distribution_plot(
        out / "horizons_distribution.png",
        f"Frequency distribution, horizons at {args.fixed_rate:g} Hz",
        "N",
        {n: run_dirs[(n, args.fixed_rate)] for n in horizons},
    )
    _distribution_plot(
        out / "rates_distribution.png",
        f"Frequency distribution, rates at N = {args.fixed_horizon}",
        "Hz",
        {int(r): run_dirs[(args.fixed_horizon, r)] for r in rates},
    )
    lines += ["![horizons](horizons_distribution.png)", "![rates](rates_distribution.png)", ""]
    text = "\n".join(lines)
    (out / "sweep.md").write_text(text + "\n")
    with (out / "sweep.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["horizon", "rate_hz", "completed", "metric", *PAPER_ROWS, "mean", "n"])
        for (n, r), s in results.items():
            for metric, rows in s.get("latency_ms", {}).items():
                w.writerow(
                    [
                        n,
                        r,
                        s.get("completed"),
                        metric,
                        *(rows[k] for k in PAPER_ROWS),
                        rows["mean"],
                        rows["n"],
                    ]
                )
    print(text)
    print(f"sweep: {out / 'sweep.md'}")
    return 0 if not failed else 3


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mission", default="circle")
    p.add_argument("--seconds", type=float, default=100.0, help="trajectory seconds per cell")
    p.add_argument("--horizons", default="20,40,60,80,100", help="experiment I horizons")
    p.add_argument("--fixed-rate", type=float, default=40.0, help="experiment I rate, Hz")
    p.add_argument("--rates", default="20,40,60,80,100", help="experiment II rates, Hz")
    p.add_argument("--fixed-horizon", type=int, default=20, help="experiment II horizon")
    p.add_argument("--out", default="runs/sweep", help="folder for the cells and the tables")
    p.add_argument(
        "--schedule",
        choices=SCHEDULES,
        default="tick",
        help="when the edge steps in each cell (default tick: the paper's loop, whose interval "
        "between commands its tables are; state: one step per arriving state)",
    )
