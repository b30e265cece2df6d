"""The geofence: a cylinder around home (the point the vehicle was armed at), one rule for every
place that asks. Positions are NED metres relative to home.

`predicts_exit` is the hand-back rule's look ahead: the edge's latest attitude command flown
from the current state, held constant (no drag, no attitude lag), as a constant acceleration.
That is crude but errs on the side of staying in HOLD: a command that climbs through the
ceiling or drives through the wall within the look-ahead is not handed control again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from geometry.rotation import GRAVITY_MPS2, body_z_axis

# A hold point this far inside the fence: holding on its edge would trap the vehicle there.
HOLD_MARGIN_M = 0.5


@dataclass(frozen=True)
class Geofence:
    radius_m: float  # horizontal distance from home
    max_alt_m: float  # height above home

    def outside(self, rel_ned: np.ndarray | tuple[float, float, float]) -> bool:
        return bool(
            math.hypot(rel_ned[0], rel_ned[1]) > self.radius_m or -rel_ned[2] > self.max_alt_m
        )

    def well_inside(self, rel_ned: np.ndarray, tol_m: float = 1e-6) -> np.ndarray:
        """Rows of `rel_ned` (n x 3) strictly inside by more than `tol_m` (vectorised)."""
        return (np.hypot(rel_ned[:, 0], rel_ned[:, 1]) < self.radius_m - tol_m) & (
            -rel_ned[:, 2] < self.max_alt_m - tol_m
        )

    def point_well_inside(self, rel_ned, tol_m: float = 1e-6) -> bool:
        """`well_inside` of one point (math, not numpy: for a check on every physics step)."""
        return (
            math.hypot(rel_ned[0], rel_ned[1]) < self.radius_m - tol_m
            and -rel_ned[2] < self.max_alt_m - tol_m
        )

    def nearest_inside(self, rel_ned: np.ndarray, margin_m: float = HOLD_MARGIN_M) -> np.ndarray:
        """The nearest point at least `margin_m` inside the fence."""
        rel = np.array(rel_ned, dtype=float)
        r = math.hypot(rel[0], rel[1])
        limit = self.radius_m - margin_m
        if r > limit:
            rel[:2] *= limit / r
        rel[2] = max(rel[2], -(self.max_alt_m - margin_m))
        return rel

    def predicts_exit(
        self,
        rel_ned: np.ndarray,
        vel_ned_mps: np.ndarray,
        q_ned: tuple[float, ...],
        thrust_norm: float,
        hover_thrust: float,
        lookahead_s: float,
        samples: int = 4,
    ) -> bool:
        """Whether flying this attitude command from here leaves the fence within lookahead_s."""
        if lookahead_s <= 0.0:
            return False
        # Thrust pushes along body -z (FRD: up); gravity along NED +z.
        bx, by, bz = body_z_axis(q_ned)
        acc_mps2 = thrust_norm / hover_thrust * GRAVITY_MPS2
        ax, ay, az = -acc_mps2 * bx, -acc_mps2 * by, GRAVITY_MPS2 - acc_mps2 * bz
        for k in range(1, samples + 1):
            t = lookahead_s * k / samples
            h = 0.5 * t * t
            p = (
                rel_ned[0] + vel_ned_mps[0] * t + ax * h,
                rel_ned[1] + vel_ned_mps[1] * t + ay * h,
                rel_ned[2] + vel_ned_mps[2] * t + az * h,
            )
            if self.outside(p):
                return True
        return False
