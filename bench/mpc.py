"""Closed-loop benchmark of the NMPC: solve times and tracking error, default solver vs ipopt.

    python -m bench.mpc [--json FILE] [--horizons 20,40,60,80,100] [--seconds S] [--quick]

Simulated time (not paced): each control period the MPC solves once (wall time measured), then the
plant is integrated over the period with the input held. The plant is injectable (anything with
``reset(x0)``, ``advance(u, duration_s)`` and ``state()``); the default is the numpy model
integrated by RK4 at 400 Hz, optionally with a first-order thrust lag and different drag.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from edge_controller.model import NX, ModelParams, rk4_step_numpy
from edge_controller.mpc import Mpc, MpcSettings

DEFAULT_SOLVER = MpcSettings().solver
BASELINE_SOLVER = "opti_ipopt"


# ----------------------------------------------------------------------------------- missions
@dataclass(frozen=True)
class Circle:
    """Horizontal circle about (0, 0, altitude), counter-clockwise seen from above (z up)."""

    radius_m: float = 1.5  # circle radius, m
    altitude_m: float = 1.0  # height above the origin, m
    period_s: float = 20.0  # time per revolution, s
    climb_mps: float = 0.0  # vertical speed (a spiral when non-zero), m/s

    def pva(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration (each (len(t), 3)) at times t (s)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        w = 2.0 * math.pi / self.period_s
        r = self.radius_m
        c, s = np.cos(w * t), np.sin(w * t)
        z = np.zeros_like(t)
        p = np.stack([r * c, r * s, self.altitude_m + self.climb_mps * t], axis=1)
        v = np.stack([-r * w * s, r * w * c, z + self.climb_mps], axis=1)
        a = np.stack([-r * w * w * c, -r * w * w * s, z], axis=1)
        return p, v, a


CIRCLE = Circle()
FAST_CIRCLE = Circle(radius_m=2.0, period_s=8.0)
SPIRAL = Circle(radius_m=1.5, period_s=20.0, climb_mps=2.0 / 130.0)


def reference_states(
    mission: Circle, t: np.ndarray, model: ModelParams, feedforward: bool = True
) -> np.ndarray:
    """Reference rows (len(t), 8): position, velocity and (feed-forward) attitude.

    The feed-forward attitude is the one whose thrust direction produces the reference
    acceleration against gravity and drag (zero when ``feedforward`` is False). It is exact
    for the model's steady state and keeps the attitude weight from pulling against tracking.
    """
    p, v, a = mission.pva(t)
    ref = np.zeros((p.shape[0], NX))
    ref[:, 0:3] = p
    ref[:, 3:6] = v
    if feedforward:
        drag = np.array([model.drag_x, model.drag_y, model.drag_z])
        need = a + drag * v + np.array([0.0, 0.0, model.g])  # = T * direction
        thrust = np.linalg.norm(need, axis=1)
        roll = np.arcsin(np.clip(-need[:, 1] / thrust, -1.0, 1.0))
        pitch = np.arctan2(need[:, 0], need[:, 2])
        ref[:, 6] = roll
        ref[:, 7] = pitch
    return ref


# -------------------------------------------------------------------------------------- plant
class Plant(Protocol):
    """What the closed loop needs from a plant."""

    def reset(self, x0: np.ndarray) -> None: ...
    def advance(self, u: np.ndarray, duration_s: float) -> None: ...
    def state(self) -> np.ndarray: ...


@dataclass
class Rk4Plant:
    """The numpy model integrated by RK4 at ``rate_hz``, with an optional thrust lag (s)."""

    params: ModelParams = ModelParams()  # the plant's true parameters
    rate_hz: float = 400.0  # integration rate, Hz
    thrust_lag_s: float = 0.0  # first-order lag from commanded to actual thrust, s; 0 = none

    def __post_init__(self) -> None:
        self._x = np.zeros(NX)
        self._thrust = self.params.g

    def reset(self, x0: np.ndarray) -> None:
        self._x = np.array(x0, dtype=float)
        self._thrust = self.params.g

    def advance(self, u: np.ndarray, duration_s: float) -> None:
        steps = max(1, round(duration_s * self.rate_hz))
        h = duration_s / steps
        u = np.array(u, dtype=float)
        for _ in range(steps):
            if self.thrust_lag_s > 0.0:
                # exact discretisation of the first-order lag over one substep
                self._thrust += (u[0] - self._thrust) * (1.0 - math.exp(-h / self.thrust_lag_s))
                applied = np.array([self._thrust, u[1], u[2]])
            else:
                applied = u
            self._x = rk4_step_numpy(self._x, applied, self.params, h)

    def state(self) -> np.ndarray:
        return self._x.copy()


def robust_plant() -> Rk4Plant:
    """A plant the controller was not tuned on: 0.03 s thrust lag, drag 30 % higher/lower."""
    return Rk4Plant(
        params=ModelParams(drag_x=0.13, drag_y=0.07, drag_z=0.26, tau_roll_s=0.13),
        thrust_lag_s=0.03,
    )


# -------------------------------------------------------------------------------- closed loop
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
    mission: Circle,
    seconds: float,
    rate_hz: float,
    model: ModelParams | None = None,
    plant: Plant | None = None,
    progress: Callable[[str], None] | None = None,
) -> RunResult:
    """Fly ``mission`` for ``seconds`` at ``rate_hz`` with the MPC; start on the reference."""
    model = model or ModelParams()
    plant = plant or Rk4Plant()
    settings = replace(settings, control_period_s=1.0 / rate_hz)
    mpc = Mpc(model, settings)
    mpc.warmup()
    n, dt_pred, period = settings.horizon, settings.dt_pred_s, 1.0 / rate_hz
    steps = round(seconds * rate_hz)
    x_start = reference_states(mission, np.array([0.0]), model)[0]
    plant.reset(x_start)
    u_prev = model.hover_input()
    times, errors, fallbacks = np.empty(steps), np.empty(steps), 0
    offsets = dt_pred * np.arange(1, n + 1)
    for k in range(steps):
        t = k * period
        x = plant.state()
        x_ref = reference_states(mission, t + offsets, model)
        res = mpc.step(x, x_ref, u_prev)
        times[k] = res.solve_time_s
        fallbacks += res.source != "solve"
        errors[k] = np.linalg.norm(x[0:3] - mission.pva(t)[0][0])
        plant.advance(res.u, period)
        u_prev = res.u
        if progress is not None and k % max(1, steps // 4) == 0 and k:
            progress(f"    t={t:5.1f}s err={errors[k]:.3f}m solve={times[k] * 1e3:.2f}ms")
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.mpc", description=__doc__.split("\n")[0])
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    ap.add_argument("--horizons", default="20,40,60,80,100", help="comma-separated N values")
    ap.add_argument("--seconds", type=float, default=20.0, help="flight time per default run, s")
    ap.add_argument(
        "--baseline-seconds",
        type=float,
        default=None,
        help="flight time per ipopt run, s (default: seconds/4, at least 3)",
    )
    ap.add_argument("--rate", type=float, default=100.0, help="control rate, Hz")
    ap.add_argument("--quick", action="store_true", help="N in {20, 100}, 5 s / 2 s flights")
    ap.add_argument("--no-baseline", action="store_true", help="skip the ipopt runs")
    args = ap.parse_args(argv)

    horizons = [int(h) for h in args.horizons.split(",") if h.strip()]
    seconds = args.seconds
    if args.quick:
        horizons, seconds = [20, 100], 5.0
    base_seconds = args.baseline_seconds or max(3.0, seconds / 4.0)
    if args.quick:
        base_seconds = 2.0
    rate = args.rate
    base = MpcSettings()
    _log(f"dt_pred={base.dt_pred_s}s, circle r=1.5m T=20s, {rate:g} Hz; default runs {seconds:g}s,")
    _log(f"{BASELINE_SOLVER} runs {base_seconds:g}s (fewer seconds: ipopt is slow to simulate)")

    rows = []
    t_start = time.perf_counter()
    for n in horizons:
        for solver, secs in ((DEFAULT_SOLVER, seconds), (BASELINE_SOLVER, base_seconds)):
            if solver == BASELINE_SOLVER and args.no_baseline:
                continue
            _log(f"[{time.perf_counter() - t_start:6.1f}s] {solver} N={n} ({secs:g}s flight)")
            settings = replace(base, horizon=n, solver=solver)
            r = run_closed_loop(settings, CIRCLE, secs, rate, progress=_log)
            rows.append(summarise(solver, n, rate, secs, r))

    ratios = []
    for n in horizons:
        d = next((r for r in rows if r["solver"] == DEFAULT_SOLVER and r["horizon"] == n), None)
        b = next((r for r in rows if r["solver"] == BASELINE_SOLVER and r["horizon"] == n), None)
        if d and b:
            ratios.append(
                {
                    "horizon": n,
                    "baseline_p50_over_default_p50": b["p50_ms"] / d["p50_ms"],
                    "default_p99_ms": d["p99_ms"],
                }
            )

    hdr = f"{'solver':<11} {'N':>4} {'rate_hz':>7} {'secs':>5} {'p50_ms':>7} {'p99_ms':>7} "
    hdr += f"{'max_ms':>7} {'rms_m':>6} {'max_err_m':>9} {'fallbk':>6}"
    print(hdr)
    for r in rows:
        print(
            f"{r['solver']:<11} {r['horizon']:>4} {r['rate_hz']:>7.0f} {r['seconds']:>5.0f} "
            f"{r['p50_ms']:>7.2f} {r['p99_ms']:>7.2f} {r['max_ms']:>7.2f} {r['rms_m']:>6.3f} "
            f"{r['max_err_m']:>9.3f} {r['fallbacks']:>6d}"
        )
    if ratios:
        print(f"\n{'N':>4} {'ipopt_p50/default_p50':>22} {'default_p99_ms':>15}")
        for q in ratios:
            print(
                f"{q['horizon']:>4} {q['baseline_p50_over_default_p50']:>22.1f} "
                f"{q['default_p99_ms']:>15.2f}"
            )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"rows": rows, "ratios": ratios}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
