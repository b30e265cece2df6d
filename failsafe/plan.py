"""The edge's plan as the vehicle keeps it: the next seconds of the MPC's prediction, which the
vehicle flies on its own when the edge's commands stop (RIDE_THROUGH, failsafe/monitor.py).

A plan is a few points evenly spaced in time on the vehicle clock, each a NED position,
velocity and the acceleration the planned input gives (thrust and gravity, no drag: what
`hold_controller.attitude_for_accel` turns back into that input). Between points the position
is the cubic Hermite curve through the positions and velocities, the acceleration is linear.

A plan is refused whole (`plan_refusal`), never half-flown: a non-finite number, a number out
of range, a plan older than the edge command it came with, or one that leaves the geofence.
Plain numbers in, a reason out; no transport types.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from failsafe.geofence import Geofence

# Limits on what a plan may ask of the vehicle: beyond them it is not a plan this vehicle flies.
MAX_PLAN_SPEED_MPS = 15.0
MAX_PLAN_ACCEL_MPS2 = 30.0
MAX_PLAN_POS_M = 10_000.0
MIN_POINTS = 2


@dataclass(frozen=True)
class Plan:
    t0_s: float  # vehicle clock: the time of the first point
    interval_s: float  # between points
    pos_ned_m: np.ndarray  # (n, 3)
    vel_ned_mps: np.ndarray  # (n, 3)
    acc_ned_mps2: np.ndarray  # (n, 3): the planned input as an acceleration (no drag)
    yaw_rad: float  # heading to fly (the edge's is constant)

    @property
    def end_s(self) -> float:
        return self.t0_s + self.interval_s * (len(self.pos_ned_m) - 1)

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) at vehicle time t_s. Outside the plan, its first
        or last point at that point's velocity: after its end (the monitor flies on for
        link_timeout_s), and before its start (a plan the edge predicted from further ahead
        than the vehicle's clock has got, its clock sync running ahead)."""
        n = len(self.pos_ned_m)
        h = self.interval_s
        k_out = -1 if t_s > self.end_s else 0 if t_s < self.t0_s else None
        if k_out is not None:
            dt = t_s - (self.end_s if k_out else self.t0_s)
            v = self.vel_ned_mps[k_out]
            return self.pos_ned_m[k_out] + v * dt, v.copy(), self.acc_ned_mps2[k_out].copy()
        s = min((t_s - self.t0_s) / h, n - 1.0)
        k = min(int(s), n - 2)
        u = s - k
        p0, p1 = self.pos_ned_m[k], self.pos_ned_m[k + 1]
        v0, v1 = self.vel_ned_mps[k] * h, self.vel_ned_mps[k + 1] * h
        u2, u3 = u * u, u * u * u
        pos = (
            (2 * u3 - 3 * u2 + 1) * p0
            + (u3 - 2 * u2 + u) * v0
            + (-2 * u3 + 3 * u2) * p1
            + (u3 - u2) * v1
        )
        vel = ((6 * u2 - 6 * u) * p0 + (3 * u2 - 4 * u + 1) * v0 + (-6 * u2 + 6 * u) * p1
               + (3 * u2 - 2 * u) * v1) / h  # fmt: skip
        acc = (1.0 - u) * self.acc_ned_mps2[k] + u * self.acc_ned_mps2[k + 1]
        return pos, vel, acc


def plan_refusal(
    plan: Plan,
    cmd_stamp_s: float | None,
    t_rx_s: float,
    max_age_s: float,
    fence: Geofence,
    home_ned: np.ndarray,
) -> str | None:
    """Why this plan must not be kept, or None. `cmd_stamp_s`: the state stamp (vehicle clock)
    of the latest edge command taken; `t_rx_s`: the plan's arrival (vehicle clock)."""
    arrays = (plan.pos_ned_m, plan.vel_ned_mps, plan.acc_ned_mps2)
    n = len(plan.pos_ned_m)
    if any(a.shape != (n, 3) for a in arrays):
        return "plan_malformed"
    if not (math.isfinite(plan.t0_s) and math.isfinite(plan.yaw_rad)):
        return "plan_non_finite"
    pva = np.stack(arrays)  # one pass over the numbers below, not one per array
    if not np.isfinite(pva).all():
        return "plan_non_finite"
    if n < MIN_POINTS or not (math.isfinite(plan.interval_s) and 0.0 < plan.interval_s <= 10.0):
        return "plan_malformed"
    squares = (pva[1:] ** 2).sum(axis=2).max(axis=1)  # the largest speed^2 and accel^2
    if (
        np.abs(pva[0]).max() > MAX_PLAN_POS_M
        or squares[0] > MAX_PLAN_SPEED_MPS**2
        or squares[1] > MAX_PLAN_ACCEL_MPS2**2
        or abs(plan.yaw_rad) > 2 * math.pi
    ):
        return "plan_out_of_range"
    # The plan starts where the command it came with acts: never before that command's state.
    if cmd_stamp_s is not None and plan.t0_s < cmd_stamp_s:
        return "plan_older_than_command"
    if t_rx_s - plan.t0_s > max_age_s:
        return "plan_stale"
    # Its start is a prediction time (the edge's clock sync may run ahead of ours): ahead of
    # us is fine, but not further than the plan lasts (then it says nothing about now).
    if plan.t0_s - t_rx_s > plan.end_s - plan.t0_s:
        return "plan_future_stamp"
    if not fence.well_inside(plan.pos_ned_m - home_ned, tol_m=0.0).all():
        return "plan_leaves_fence"
    return None
