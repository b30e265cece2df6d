"""What one vehicle's control step costs the edge: a closed loop of the pure step alone.

    python -m bench.step_cost [--horizon 20] [--rate 50] [--steps 700]

Each step is what a state-scheduled edge does between two states, minus the wire: fuse the
state (`observe`), predict and solve (`command`), the records (`details`), the commit, and the
next step's preparation (the MPC's linearisation and law, the estimator's prior and gain).
The plant is the estimator's own model under the command sent (no wire, no noise beyond a
seeded measurement noise), from the take-off through hover into the circle. Times are
per step, microseconds (time.perf_counter), the first 50 steps left out.

Only interfaces older than this file are used, so it also times another checkout:
`PYTHONPATH=OTHER python bench/step_cost.py`.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import numpy as np

from edge_controller.measurement import Measurement
from edge_controller.missions import Mission
from edge_controller.node import build_control
from edge_controller.propagation import Propagator
from edge_controller.state_scheduler import next_stamp_ms, plan_for
from edgempc.run_settings import resolve

DELAYS_S = (0.005, 0.002, 0.001)  # d1, d2, d_down the plan expects (loopback-like)
NOISE = np.r_[[0.005] * 3, [0.01] * 3, [0.002] * 2]
PARTS = ("observe", "command", "details", "committed", "prepare", "step")


class StepLoop:
    """One vehicle's edge step in a closed loop; `step()` runs one and returns its parts' times
    (s). `x` is the plant's state, `last` the last command's outcome."""

    def __init__(self, horizon: int, rate_hz: float, seed: int = 1) -> None:
        settings = resolve(horizon=horizon, rate_hz=rate_hz)
        ctrl = settings.controller
        self.rate_hz = rate_hz
        self.control = build_control(ctrl, dataclasses.replace(ctrl.mpc, deadline_s=None))
        self.control.mpc.warmup()
        self.mission = Mission(settings.mission, np.zeros(3))
        self.plant = Propagator(ctrl.model, 0.0, 0.0)
        self.x = np.zeros(8)
        self.rng = np.random.default_rng(seed)
        self.stamp_ms = 0
        self.last = None

    def step(self) -> tuple[float, ...]:
        c, pc = self.control, time.perf_counter
        m = Measurement(self.stamp_ms, self.x + self.rng.normal(0.0, 1.0, 8) * NOISE, 0)
        plan = plan_for(self.stamp_ms, DELAYS_S, 0.0, True)
        t0 = pc()
        c.observe(m)
        t1 = pc()
        out = c.command(m, plan.t_x0_vehicle_s, self.mission, 0.0)
        t2 = pc()
        c.details(out)
        t3 = pc()
        c.committed(out, 0, plan.t_x0_vehicle_s, self.stamp_ms, 0.0)
        t4 = pc()
        nxt = plan_for(next_stamp_ms(self.stamp_ms, self.rate_hz), DELAYS_S, 0.0, True)
        c.prepare(self.mission, nxt.t_ref_s)
        c.estimator.prepare(nxt.stamp_ms / 1000.0)
        t5 = pc()
        self.last = out
        p = self.plant  # the period under the command sent, 4 ms RK4 steps
        p.x[:], p.u[:], p.h[0] = self.x, out.u_sent, 1.0 / self.rate_hz / 4
        p.advance(4, False)
        self.x = p.x.copy()
        self.stamp_ms = nxt.stamp_ms
        return t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t5 - t0


def run(horizon: int, rate_hz: float, steps: int) -> np.ndarray:
    """(steps - 50, len(PARTS)) times in microseconds."""
    loop = StepLoop(horizon, rate_hz)
    times = np.array([loop.step() for _ in range(steps)])
    return times[50:] * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.step_cost", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--steps", type=int, default=700)
    a = ap.parse_args(argv)
    t = run(a.horizon, a.rate, a.steps)
    print(f"N = {a.horizon}, {a.rate:g} Hz, {len(t)} steps: us per step")
    print(f"{'part':<10} {'p50':>8} {'p99':>8} {'mean':>8}")
    for i, name in enumerate(PARTS):
        col = t[:, i]
        p50, p99 = np.median(col), np.percentile(col, 99)
        print(f"{name:<10} {p50:>8.1f} {p99:>8.1f} {col.mean():>8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
