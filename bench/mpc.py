"""Closed-loop benchmark of the NMPC: solve times and tracking error, default solver vs ipopt.

    python -m bench.mpc [--json FILE] [--horizons 20,40,60,80,100] [--seconds S] [--quick]
                        [--mission circle|spiral|fast_circle] [--plant truth|model]

Simulated time (not paced). The flight starts where the mission's trajectory phase starts
(configs/missions, edge_controller.missions), the vehicle hovering at the mission's hover point,
so every solve is timed on the trajectory. Each control period the MPC solves once (wall time
measured) on the references at t + dt_pred * (1..N), as the edge node does; then the plant is
integrated over the period with the input held. The MPC settings and model are the flight's:
configs/controller.toml with N and the rate set as on the command line.

The plant is injectable: anything with ``reset(x0)``, ``advance(u, duration_s)`` and ``state()``
in the model frame (8 states, 3 inputs). Two are provided:
  truth  vehicle_sim's truth dynamics at its physics rate (quaternion attitude behind the onboard
         attitude/rate loop, thrust lag, drag), commanded and measured through the MAVLink frame
         conversions in mavlink_bridge.frames: what ``fly`` flies, minus the link;
  model  the MPC's own numpy model integrated by RK4 at 400 Hz: no model mismatch, so it isolates
         the solver.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from edge_controller.missions import Mission, load_mission
from edge_controller.model import NX, ModelParams, rk4_step_numpy
from edge_controller.mpc import Mpc
from edge_controller.mpc_problem import MpcSettings
from edgempc.settings_io import controller_config
from geometry.rotation import euler_to_quat, quat_to_euler
from mavlink_bridge.frames import (
    model_input_to_attitude_target,
    model_to_ned_euler,
    model_to_ned_vec,
    ned_state_to_model,
)
from vehicle_sim.dynamics import POS, QUAT, VEL, AttitudeCmd, hover_state, step
from vehicle_sim.params import VehicleParams

BASELINE_SOLVER = "opti_ipopt"
TARGET_N, TARGET_P99_MS, TARGET_RATIO = 100, 5.0, 8.0  # default at N=100: p99 and ipopt speed-up


# -------------------------------------------------------------------------------------- plants
class Plant(Protocol):
    """What the closed loop needs from a plant (model frame: x (8,), u = [T, roll_d, pitch_d])."""

    def reset(self, x0: np.ndarray) -> None: ...
    def advance(self, u: np.ndarray, duration_s: float) -> None: ...
    def state(self) -> np.ndarray: ...


@dataclass
class TruthPlant:
    """vehicle_sim's truth model, driven and read through the wire conversions, yaw north."""

    params: VehicleParams = field(default_factory=VehicleParams)
    hover_thrust: float = 0.5  # the edge's belief of the hover thrust (maps T to 0..1)

    def __post_init__(self) -> None:
        self._s = hover_state(self.params)

    def reset(self, x0: np.ndarray) -> None:
        """At x0 (model frame) with the rotors delivering hover thrust and no body rates."""
        x0 = np.asarray(x0, dtype=float)
        self._s = hover_state(self.params, model_to_ned_vec(x0[0:3]))
        self._s[VEL] = model_to_ned_vec(x0[3:6])
        self._s[QUAT] = euler_to_quat(*model_to_ned_euler(x0[6], x0[7], 0.0))

    def advance(self, u: np.ndarray, duration_s: float) -> None:
        cmd = AttitudeCmd(*model_input_to_attitude_target(u, self.hover_thrust))
        steps = max(1, round(duration_s * self.params.physics_rate_hz))
        for _ in range(steps):
            self._s, _ = step(self._s, cmd, self.params, duration_s / steps)

    def state(self) -> np.ndarray:
        roll, pitch, _ = quat_to_euler(self._s[QUAT])
        return ned_state_to_model(self._s[POS], self._s[VEL], roll, pitch)


@dataclass
class Rk4Plant:
    """The MPC's numpy model integrated by RK4 at ``rate_hz``."""

    params: ModelParams = field(default_factory=ModelParams)
    rate_hz: float = 400.0  # integration rate, Hz

    def __post_init__(self) -> None:
        self._x = np.zeros(NX)

    def reset(self, x0: np.ndarray) -> None:
        self._x = np.array(x0, dtype=float)

    def advance(self, u: np.ndarray, duration_s: float) -> None:
        steps = max(1, round(duration_s * self.rate_hz))
        for _ in range(steps):
            self._x = rk4_step_numpy(
                self._x, np.asarray(u, dtype=float), self.params, duration_s / steps
            )

    def state(self) -> np.ndarray:
        return self._x.copy()


# --------------------------------------------------------------------------------- closed loop
@dataclass
class RunResult:
    """Outcome of one closed-loop run."""

    solve_times_s: np.ndarray  # per-step solver wall time, s
    errors_m: np.ndarray  # per-step position error norm, m
    misses: int  # deadline misses
    failures: int  # failed solves
    fallbacks: int  # steps whose input came from a fallback


def run_closed_loop(
    settings: MpcSettings,
    model: ModelParams,
    mission: Mission,
    seconds: float,
    plant: Plant,
    progress: Callable[[str], None] | None = None,
) -> RunResult:
    """Fly ``seconds`` of the trajectory phase, one solve per ``settings.period_s``."""
    mpc = Mpc(model, settings)
    mpc.warmup()
    period = settings.period_s
    steps = round(seconds / period)
    offsets = settings.reference_offsets_s()
    x0 = np.zeros(NX)
    x0[0:3] = mission.hover_m
    plant.reset(x0)
    u_prev = model.hover_input()
    times, errors, fallbacks = np.empty(steps), np.empty(steps), 0
    for k in range(steps):
        t = mission.t_traj_start_s + k * period
        x = plant.state()
        res = mpc.step(x, mission.state_reference(t + offsets), u_prev)
        times[k] = res.solve_time_s
        fallbacks += res.source != "solve"
        errors[k] = np.linalg.norm(x[0:3] - mission.reference(t)[0][0])
        plant.advance(res.u, period)
        u_prev = res.u
        if progress is not None and k and k % max(1, steps // 4) == 0:
            progress(f"    t={k * period:5.1f}s err={errors[k]:.3f}m solve={times[k] * 1e3:.2f}ms")
    return RunResult(times, errors, mpc.misses, mpc.failures, fallbacks)


def summarise(solver: str, horizon: int, rate_hz: float, seconds: float, r: RunResult) -> dict:
    ms = r.solve_times_s * 1e3
    return {
        "solver": solver,
        "horizon": horizon,
        "rate_hz": rate_hz,
        "seconds": seconds,
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(np.max(ms)),
        "rms_m": float(np.sqrt(np.mean(r.errors_m**2))),
        "max_err_m": float(np.max(r.errors_m)),
        "misses": r.misses,
        "failures": r.failures,
        "fallbacks": r.fallbacks,
    }


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _print_table(rows: list[dict], ratios: list[dict], default: str) -> None:
    hdr = f"{'solver':<11} {'N':>4} {'rate_hz':>7} {'secs':>5} {'p50_ms':>7} {'p99_ms':>7} "
    print(hdr + f"{'max_ms':>7} {'rms_m':>6} {'max_err_m':>9} {'fallbk':>6}")
    for r in rows:
        print(
            f"{r['solver']:<11} {r['horizon']:>4} {r['rate_hz']:>7.0f} {r['seconds']:>5.0f} "
            f"{r['p50_ms']:>7.2f} {r['p99_ms']:>7.2f} {r['max_ms']:>7.2f} {r['rms_m']:>6.3f} "
            f"{r['max_err_m']:>9.3f} {r['fallbacks']:>6d}"
        )
    if ratios:
        print(f"\n{'N':>4} {'ipopt_p50/default_p50':>22} {f'{default}_p99_ms':>17}")
        for q in ratios:
            print(
                f"{q['horizon']:>4} {q['baseline_p50_over_default_p50']:>22.1f} "
                f"{q['default_p99_ms']:>17.2f}"
            )


def _targets(rows: list[dict], ratios: list[dict], default: str) -> dict:
    """The targets at N=100 (None where not measured in this run)."""
    d = next((r for r in rows if r["solver"] == default and r["horizon"] == TARGET_N), None)
    q = next((q for q in ratios if q["horizon"] == TARGET_N), None)
    p99 = d["p99_ms"] if d else None
    ratio = q["baseline_p50_over_default_p50"] if q else None
    return {
        "default_p99_ms": p99,
        "p99_ok": None if p99 is None else bool(p99 <= TARGET_P99_MS),
        "ratio": ratio,
        "ratio_ok": None if ratio is None else bool(ratio >= TARGET_RATIO),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.mpc", description=__doc__.split("\n")[0])
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    ap.add_argument("--horizons", default="20,40,60,80,100", help="comma-separated N values")
    ap.add_argument("--seconds", type=float, help="flight time per default run, s (20; quick 5)")
    ap.add_argument(
        "--baseline-seconds",
        type=float,
        help="flight time per ipopt run, s (default: seconds/4, at least 3; quick 2)",
    )
    ap.add_argument("--rate", type=float, default=100.0, help="control rate, Hz")
    ap.add_argument("--mission", default="circle", help="configs/missions/NAME.toml")
    ap.add_argument("--plant", choices=("truth", "model"), default="truth")
    ap.add_argument("--quick", action="store_true", help="N in {20, 100}, 5 s / 2 s flights")
    ap.add_argument("--no-baseline", action="store_true", help="skip the ipopt runs")
    args = ap.parse_args(argv)

    horizons = [20, 100] if args.quick else [int(h) for h in args.horizons.split(",") if h]
    seconds = args.seconds or (5.0 if args.quick else 20.0)
    base_seconds = args.baseline_seconds or (2.0 if args.quick else max(3.0, seconds / 4.0))
    mission = Mission(load_mission(args.mission), np.zeros(3))
    default = controller_config().mpc.solver
    solvers = [(default, seconds)]
    if not args.no_baseline:
        solvers.append((BASELINE_SOLVER, base_seconds))
    runs = ", ".join(f"{solver} {secs:g}s" for solver, secs in solvers)
    _log(f"mission {args.mission} from t={mission.t_traj_start_s:g}s (trajectory phase)")
    _log(f"{args.plant} plant, {args.rate:g} Hz; flights per N: {runs}")

    rows = []
    t_start = time.perf_counter()
    for n in horizons:
        cfg = controller_config(horizon=n, rate_hz=args.rate)
        if cfg.mpc.horizon_s + max(seconds, base_seconds) > mission.traj_duration_s:
            _log(f"warning: N={n} flights look past the end of the trajectory phase")
        for solver, secs in solvers:
            _log(f"[{time.perf_counter() - t_start:6.1f}s] {solver} N={n} ({secs:g}s flight)")
            if args.plant == "truth":
                plant: Plant = TruthPlant(hover_thrust=cfg.hover_thrust)
            else:
                plant = Rk4Plant(cfg.model)
            settings = replace(cfg.mpc, solver=solver)
            r = run_closed_loop(settings, cfg.model, mission, secs, plant, progress=_log)
            rows.append(
                summarise(solver, n, args.rate, secs, r)
                | {"mission": args.mission, "plant": args.plant}
            )

    ratios = []
    for n in horizons:
        d = next((r for r in rows if r["solver"] == default and r["horizon"] == n), None)
        b = next((r for r in rows if r["solver"] == BASELINE_SOLVER and r["horizon"] == n), None)
        if d and b:
            ratios.append(
                {
                    "horizon": n,
                    "baseline_p50_over_default_p50": b["p50_ms"] / d["p50_ms"],
                    "default_p99_ms": d["p99_ms"],
                }
            )

    _print_table(rows, ratios, default)
    tg = _targets(rows, ratios, default)

    def verdict(ok: bool | None) -> str:
        return "not measured" if ok is None else ("holds" if ok else "MISSED")

    p99 = "-" if tg["default_p99_ms"] is None else f"{tg['default_p99_ms']:.2f}"
    ratio = "-" if tg["ratio"] is None else f"{tg['ratio']:.1f}"
    print(f"\ntargets at N={TARGET_N}:")
    print(f"  {default} p99 <= {TARGET_P99_MS:g} ms: {p99} ms, {verdict(tg['p99_ok'])}")
    print(f"  ipopt/{default} p50 >= {TARGET_RATIO:g}: {ratio}, {verdict(tg['ratio_ok'])}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"rows": rows, "ratios": ratios, "targets": tg}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
