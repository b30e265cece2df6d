"""Vehicles that are not the model, with the disturbance model on and off: each preset of
configs/vehicles flown in lockstep, in this process, on each mission, clean and with a delay each
way plus sensor noise.

    python -m bench.robustness [--vehicles twin,mismatched,windy,sagging,mismatched_windy]
                               [--missions circle,spiral,fast_circle] [--models on,off]
                               [--delay-ms 50] [--duration 40] [--seed 5] [--out DIR]
                               [--json FILE]

Per flight: RMS, max and RMS z tracking error, the steady-state z error (the mean height error
over the second half of the trajectory phase), and the hover thrust the edge estimated at the
end against the truth then (with the largest relative error after take-off). A line per flight
on stderr while it runs; the table on stdout at the end. Lockstep: the figures depend on the
seed only, not on the machine's load (the wall time does).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from edgempc.hover_report import hover_thrust_series, hover_thrust_summary
from edgempc.inprocess import fly_in_process
from edgempc.report import tracking
from edgempc.run_settings import resolve
from runlog.reader import read_log


def steady_z_error_m(series: dict) -> float:
    """Mean height error (actual - reference, m) over the second half of the trajectory phase."""
    m = series.get("in_traj")
    if m is None or not m.any():
        return math.nan
    ez = (series["pos_m"][:, 2] - series["ref_m"][:, 2])[m]
    return float(np.mean(ez[ez.size // 2 :]))


def fly_one(out: Path, vehicle: str, mission: str, model: str, link: str, args) -> dict:
    kw: dict = {}
    if link == "delay+noise":
        delay = {"delay_ms": args.delay_ms}
        kw = {"uplink": delay, "downlink": delay, "sensor_noise": True}
    settings = resolve(
        lockstep=True, mission=mission, vehicle_file=vehicle, seed=args.seed,
        disturbance_model=model == "on", duration_cut_s=args.duration, **kw,
    )  # fmt: skip
    flight = fly_in_process(settings, out, progress=lambda _line: None)
    vlog, elog = read_log(out / "vehicle.mcap"), read_log(out / "edge.mcap")
    track, series = tracking(vlog, elog)
    hover = hover_thrust_summary(hover_thrust_series(vlog, elog)) or {}
    truth = vlog.topic("/vehicle/truth")
    return {
        "vehicle": vehicle, "mission": mission, "model": model, "link": link,
        "completed": flight.code == 0,
        "rms_m": track.get("rms_m", math.nan), "max_m": track.get("max_m", math.nan),
        "rms_z_m": track["rms_xyz_m"][2] if track else math.nan,
        "steady_z_m": steady_z_error_m(series),
        "hover_est": hover.get("estimated_final"),
        "hover_true": truth[-1].get("hover_thrust") if truth else None,
        "hover_max_err_pct": hover.get("max_error_pct"),
    }  # fmt: skip


def _f(v, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.robustness", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--vehicles", default="twin,mismatched,windy,sagging,mismatched_windy")
    ap.add_argument("--missions", default="circle,spiral,fast_circle")
    ap.add_argument("--models", default="on,off", help="disturbance model on, off or both")
    ap.add_argument("--links", default="clean,delay+noise")
    ap.add_argument("--delay-ms", type=float, default=50.0, help="each way, with delay+noise")
    ap.add_argument("--duration", type=float, default=40.0, help="trajectory phase cut to S s")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", default="runs/bench_robustness")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    cells = [
        (v, m, d, link)
        for v in args.vehicles.split(",")
        for m in args.missions.split(",")
        for link in args.links.split(",")
        for d in args.models.split(",")
    ]
    rows, t_start = [], time.monotonic()
    for i, (vehicle, mission, model, link) in enumerate(cells, 1):
        out = Path(args.out) / f"{vehicle}_{mission}_{link.replace('+', '_')}_{model}"
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        r = fly_one(out, vehicle, mission, model, link, args)
        rows.append(r)
        print(
            f"[{i}/{len(cells)}] {vehicle} {mission} {link} model {model}: rms "
            f"{r['rms_m']:.4f} m, max {r['max_m']:.4f} m ({time.monotonic() - t0:.1f} s; "
            f"{time.monotonic() - t_start:.0f} s so far)",
            file=sys.stderr, flush=True,
        )  # fmt: skip
    print(
        f"{'vehicle':<17} {'mission':<12} {'link':<12} {'model':<5} {'rms_m':>7} {'max_m':>7} "
        f"{'rms_z_m':>7} {'ss_z_m':>8} {'h_est':>6} {'h_true':>6} {'h_err%':>6}"
    )
    for r in rows:
        print(
            f"{r['vehicle']:<17} {r['mission']:<12} {r['link']:<12} {r['model']:<5} "
            f"{_f(r['rms_m'], '7.4f')} {_f(r['max_m'], '7.4f')} {_f(r['rms_z_m'], '7.4f')} "
            f"{_f(r['steady_z_m'], '8.4f')} {_f(r['hover_est'], '6.3f')} "
            f"{_f(r['hover_true'], '6.3f')} {_f(r['hover_max_err_pct'], '6.2f')}"
            + ("" if r["completed"] else "  NOT COMPLETED")
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=2))
    return 0 if all(r["completed"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
