"""The MPC problem on the paper's 8-state quadrotor model: its settings, weights and the answer
every solver gives.

Cost (paper), inputs u_0..u_{N-1}, predicted states x_1..x_N, u_{-1} = the input applied last:

    J = sum_{j=1..N} |x_d,j - x_j|^2_Qx + |u_d - u_{j-1}|^2_Qu + |u_{j-1} - u_{j-2}|^2_Qdu
        + |x_d,N - x_N|^2_Qf                      (Qf optional, default none)

with u_d = [g, 0, 0] and forward-Euler prediction of step ``dt_pred_s``. The solvers are
`edge_controller.rti_hpipm` (the default) and `edge_controller.opti_ipopt` (the reference).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from configs.loader import check_finite, check_range
from edge_controller.model import NU, NX

SOLVERS = ("rti_hpipm", "opti_ipopt")
HORIZON_RANGE = (20, 100)


@dataclass(frozen=True)
class MpcSettings:
    """Tuning and solver settings. Weights are diagonals (order as the state/input vectors)."""

    horizon: int = 40  # N, number of prediction steps, in HORIZON_RANGE
    dt_pred_s: float = 0.05  # prediction (Euler) step, s; N=40 looks 2.0 s ahead
    # Stage state weights on [px, py, pz, vx, vy, vz, roll, pitch]: 1/m^2, s^2/m^2, 1/rad^2.
    q_x: tuple[float, ...] = (60.0, 60.0, 80.0, 8.0, 8.0, 10.0, 1.0, 1.0)
    # Weights on u - u_d, [T, roll_d, pitch_d]: s^4/m^2, 1/rad^2. Small: u_d is not a target.
    q_u: tuple[float, ...] = (0.05, 1.0, 1.0)
    # Weights on the input change per prediction step, same units as q_u.
    q_du: tuple[float, ...] = (0.2, 6.0, 6.0)
    # Optional terminal state weight: None, 8 diagonal weights, or an 8x8 (numpy) matrix.
    q_f: tuple[float, ...] | np.ndarray | None = None
    thrust_min_mps2: float = 2.0  # lower bound on mass-normalised thrust, m/s^2
    thrust_max_mps2: float = 18.0  # upper bound on mass-normalised thrust, m/s^2
    max_tilt_rad: float = 0.5  # bound on |roll_d| and |pitch_d|, rad
    solver: str = "rti_hpipm"  # one of SOLVERS
    deadline_s: float | None = None  # solve wall-time budget, s; None = no deadline
    # Control period, s: how far to shift the warm start and to walk the plan per step.
    # None means "equal to dt_pred_s" (shift one whole prediction stage).
    control_period_s: float | None = None
    sqp_iterations: int = 1  # Gauss-Newton iterations per step for rti_hpipm (1 = RTI)
    qp_max_iter: int = 50  # HPIPM interior-point iteration limit per QP

    def __post_init__(self) -> None:
        check_finite(self)  # the `not x > 0` checks below let inf through
        lo, hi = HORIZON_RANGE
        if not isinstance(self.horizon, int) or not lo <= self.horizon <= hi:
            raise ValueError(f"horizon must be an int in [{lo}, {hi}], got {self.horizon!r}")
        if not self.dt_pred_s > 0.0:
            raise ValueError(f"dt_pred_s must be > 0, got {self.dt_pred_s!r}")
        for name, n in (("q_x", NX), ("q_u", NU), ("q_du", NU)):
            _check_weights(name, getattr(self, name), n)
        if self.q_f is not None:
            qf = np.asarray(self.q_f, dtype=float)
            if qf.shape == (NX,):
                _check_weights("q_f", qf, NX)
            elif qf.shape != (NX, NX) or not np.all(np.isfinite(qf)):
                raise ValueError(f"q_f must be None, {NX} weights or a finite {NX}x{NX} matrix")
        check_range("thrust_min_mps2", self.thrust_min_mps2, 0.0, 100.0, "m/s^2")
        check_range("thrust_max_mps2", self.thrust_max_mps2, 0.0, 100.0, "m/s^2")
        if not self.thrust_min_mps2 < self.thrust_max_mps2:
            raise ValueError("thrust_min_mps2 must be < thrust_max_mps2")
        if not 0.0 < self.max_tilt_rad < math.pi / 2:
            raise ValueError(f"max_tilt_rad must be in (0, pi/2), got {self.max_tilt_rad!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.deadline_s is not None and not self.deadline_s > 0.0:
            raise ValueError(f"deadline_s must be None or > 0, got {self.deadline_s!r}")
        if self.control_period_s is not None and not self.control_period_s > 0.0:
            raise ValueError(f"control_period_s must be None or > 0, got {self.control_period_s!r}")
        if not isinstance(self.sqp_iterations, int) or self.sqp_iterations < 1:
            raise ValueError(f"sqp_iterations must be an int >= 1, got {self.sqp_iterations!r}")
        if not isinstance(self.qp_max_iter, int) or self.qp_max_iter < 1:
            raise ValueError(f"qp_max_iter must be an int >= 1, got {self.qp_max_iter!r}")

    @property
    def horizon_s(self) -> float:
        """How far the prediction looks ahead, s."""
        return self.horizon * self.dt_pred_s

    @property
    def period_s(self) -> float:
        """The control period used for shifting, s."""
        return self.dt_pred_s if self.control_period_s is None else self.control_period_s

    def reference_offsets_s(self) -> np.ndarray:
        """Times of the reference rows x_1..x_N after the state x0 stands for, s (one per stage)."""
        return self.dt_pred_s * np.arange(1, self.horizon + 1)


def _check_weights(name: str, values, n: int) -> None:
    arr = np.asarray(values, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
        raise ValueError(f"{name} must be {n} finite non-negative weights, got {values!r}")


@dataclass
class SolveOut:
    """A solver's raw answer on one problem."""

    x_plan: np.ndarray  # (N+1, 8)
    u_plan: np.ndarray  # (N, 3)
    status: str
    success: bool
    iterations: int


def weight_matrices(
    settings: MpcSettings,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(Qx 8x8, Qu 3x3, Qdu 3x3, Qf 8x8 or None) from the settings' weights."""
    qf = None
    if settings.q_f is not None:
        qf_arr = np.asarray(settings.q_f, dtype=float)
        qf = np.diag(qf_arr) if qf_arr.ndim == 1 else 0.5 * (qf_arr + qf_arr.T)
    return (
        np.diag(np.asarray(settings.q_x, dtype=float)),
        np.diag(np.asarray(settings.q_u, dtype=float)),
        np.diag(np.asarray(settings.q_du, dtype=float)),
        qf,
    )
