"""Link blackouts flown with and without the vehicle riding through on the edge's plan.

    python -m bench.blackout [--lengths 0.3,1,2,5] [--missions circle,fast_circle]
                             [--variants off,cascaded,light_mpc] [--start 12] [--json FILE]

Each cell is one lockstep flight in one process (edgempc.inprocess; same seed, so the flights
differ only by what the vehicle does while the link is down), a blackout of both directions
from `--start` s on the vehicle clock (mid-trajectory: the trajectories begin at 7 s):
- `off`: ride-through off (failsafe ride_through_max_s = 0): HOLD where the link died;
- `cascaded`: RIDE_THROUGH on the edge's plan by the cascade (the default);
- `light_mpc`: RIDE_THROUGH and HOLD by the onboard light MPC (vehicle onboard_controller).
Columns: the tracking error (truth against the mission's reference), max and RMS, during the
blackout (its start to the link's return) and after it (the link's return + `--after` s); the
time spent in RIDE_THROUGH and in HOLD; the hand-back (the link's return to EDGE) and the
recovery (from the link's return to the last time, in the window after it, that the error is
above the largest of the 5 s before the blackout plus 2 cm; 0: never). `vs off`: the max error
during and after over the `off` cell's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from edgempc.inprocess import fly_in_process
from edgempc.report import failsafe_summary, tracking
from edgempc.run_settings import RunSettings, resolve
from runlog.reader import read_log

VARIANTS = ("off", "cascaded", "light_mpc")
SETTLE_MARGIN_M = 0.02


def settings_for(
    mission: str, start_s: float, length_s: float, variant: str, duration_s: float, seed: int = 3
) -> RunSettings:
    """A lockstep flight of `mission` with one blackout, ride-through as `variant` says."""
    s = resolve(
        lockstep=True,
        mission=mission,
        blackouts=[f"{start_s:g}:{length_s:g}"],
        seed=seed,
        duration_cut_s=duration_s,
    )
    if variant == "off":
        s = dataclasses.replace(s, failsafe=dataclasses.replace(s.failsafe, ride_through_max_s=0))
    elif variant == "light_mpc":
        vehicle = dataclasses.replace(s.vehicle, onboard_controller="light_mpc")
        s = dataclasses.replace(s, vehicle=vehicle)
    elif variant != "cascaded":
        raise ValueError(f"variant must be one of {list(VARIANTS)}, got {variant!r}")
    return s


def blackout_metrics(run: Path, start_s: float, length_s: float, after_s: float) -> dict[str, Any]:
    """What a blackout of [start_s, start_s + length_s) (vehicle clock) cost, from the logs."""
    vehicle, edge = read_log(run / "vehicle.mcap"), read_log(run / "edge.mcap")
    _, series = tracking(vehicle, edge)
    t0 = next(m for m in edge.topic("/edge/mission") if m.get("event") == "start")["t0_vehicle_s"]
    t_v = series["t_mission_s"] + t0
    err = np.linalg.norm(series["pos_m"] - series["ref_m"], axis=1)
    traj = series["in_traj"]
    applied = np.array([c["t_vehicle_s"] for c in vehicle.topic("/vehicle/command")])
    end_s = start_s + length_s
    back = applied[applied >= end_s]
    t_back = float(back[0]) if back.size else float("nan")  # the link's return: a command
    before = traj & (t_v < start_s) & (t_v >= start_s - 5.0)
    during = traj & (t_v >= start_s) & (t_v < t_back)
    after = traj & (t_v >= t_back) & (t_v < t_back + after_s)
    fs = failsafe_summary(vehicle)
    transitions = fs["transitions"]
    to_edge = [tr["t_s"] for tr in transitions if tr["to"] == "EDGE" and tr["t_s"] >= start_s]
    level = (float(err[before].max()) if before.any() else 0.0) + SETTLE_MARGIN_M
    late = after & (err > level)
    settle = float(t_v[late].max() - t_back) if late.any() else 0.0

    def stat(mask: np.ndarray) -> tuple[float, float]:
        if not mask.any():
            return float("nan"), float("nan")
        return float(err[mask].max()), float(np.sqrt(np.mean(err[mask] ** 2)))

    (max_during, rms_during), (max_after, rms_after) = stat(during), stat(after)
    return {
        "max_during_m": max_during,
        "rms_during_m": rms_during,
        "max_after_m": max_after,
        "rms_after_m": rms_after,
        "max_m": float(np.nanmax([max_during, max_after])),
        "ride_through_s": fs["ride_through_s"],
        "hold_s": fs["hold_s"],
        "handback_s": (to_edge[0] - t_back) if to_edge else float("nan"),
        "recover_s": settle,
        "modes": [tr["to"] for tr in transitions if tr["t_s"] >= start_s],
    }


def fly_blackout(
    out: Path, mission: str, start_s: float, length_s: float, variant: str, after_s: float = 5.0
) -> dict[str, Any]:
    # The trajectory (from 7 s) runs on 3 s past the window after the blackout.
    duration_s = max(10.0, start_s + length_s + after_s + 3.0 - 7.0)
    settings = settings_for(mission, start_s, length_s, variant, duration_s)
    flight = fly_in_process(settings, out, progress=lambda _line: None)
    if flight.code != 0:
        return {"completed": False, "reason": flight.result.reason}
    m = blackout_metrics(out, start_s, length_s, after_s)
    return {"completed": bool(flight.result.completed), **m}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.blackout", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--lengths", default="0.3,1,2,5")
    ap.add_argument("--missions", default="circle,fast_circle")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--start", type=float, default=12.0, help="blackout start, vehicle clock s")
    ap.add_argument("--after", type=float, default=5.0, help="the window after the link's return")
    ap.add_argument("--out", default=None, help="keep the runs here (default: a temporary folder)")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    lengths = [float(x) for x in args.lengths.split(",")]
    variants = args.variants.split(",")
    cells = [(m, ln, v) for m in args.missions.split(",") for ln in lengths for v in variants]
    tmp = tempfile.TemporaryDirectory(prefix="bench_blackout_")
    root = Path(args.out or tmp.name)
    results: dict[tuple, dict] = {}
    for i, (mission, length, variant) in enumerate(cells, 1):
        print(f"[{i}/{len(cells)}] {mission}, {length:g} s blackout, {variant}", file=sys.stderr)
        run = root / f"{mission}_{length:g}s_{variant}"
        results[(mission, length, variant)] = fly_blackout(
            run, mission, args.start, length, variant, args.after
        )
    head = (
        f"{'mission':>11} {'blackout_s':>10} {'variant':>9} {'max_during':>10} {'rms_during':>10} "
        f"{'max_after':>9} {'rms_after':>9} {'ride_s':>6} {'hold_s':>6} {'handback_s':>10} "
        f"{'recover_s':>9} {'vs off':>7}"
    )
    print(head)
    rows = []
    for (mission, length, variant), r in results.items():
        if not r.get("completed"):
            print(f"{mission:>11} {length:>10g} {variant:>9}  flight failed: {r.get('reason')}")
            continue
        base = results.get((mission, length, "off"), {})
        ratio = r["max_m"] / base["max_m"] if base.get("max_m") else float("nan")
        print(
            f"{mission:>11} {length:>10g} {variant:>9} {r['max_during_m']:>10.3f} "
            f"{r['rms_during_m']:>10.3f} {r['max_after_m']:>9.3f} {r['rms_after_m']:>9.3f} "
            f"{r['ride_through_s']:>6.2f} {r['hold_s']:>6.2f} {r['handback_s']:>10.2f} "
            f"{r['recover_s']:>9.2f} {ratio:>7.2f}"
        )
        rows.append({"mission": mission, "blackout_s": length, "variant": variant, **r})
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
