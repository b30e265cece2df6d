"""Offset-free tracking: the disturbance the estimator carries and what the MPC makes of it.

A real vehicle is never the model: its hover thrust is an estimate (and drifts as the battery
sags), drag and wind differ. Without integral action every constant mismatch is a constant
tracking error. As in offset-free MPC (Pannocchia & Rawlings 2003; Maeder & Morari 2009) the
estimator is augmented with disturbance states that the measurements make observable,

    d = [s, f_x, f_y]:   v_dot = s T direction - [0, 0, g] - A v + [f_x, f_y, 0]

(a thrust scale, 1 when the edge's hover thrust is right, and a horizontal force per mass, the
part of drag and wind the model lacks), modelled as random walks. The MPC predicts with the
current estimate (edge_controller/model.py, ``disturbance=True``), and its steady-state target
accounts for it: the input that holds the vehicle still against ``d`` replaces the hover input
u_d = [g, 0, 0] and the reference attitude is the tilt that input needs (``targets``), so at a
constant disturbance the optimum is the reference itself, with no offset.

Off (``enabled = false``), nothing here is used: the paper's formulation, exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from configs.loader import check_finite, check_range
from edge_controller.model import D_NOMINAL, ND, ModelParams

# Where the estimate is clipped before the MPC takes it (a filter upset must not hand the MPC a
# model that cannot fly): thrust scale, and horizontal force per mass, m/s^2.
SCALE_RANGE = (0.5, 1.6)
FORCE_MAX_MPS2 = 4.0


@dataclass(frozen=True)
class DisturbanceConfig:
    """The disturbance model of the estimator and the MPC (configs/controller.toml
    [disturbance]). Random walks: the PSDs set how fast the estimate may move."""

    enabled: bool = True  # false: the paper's formulation (no disturbance states)
    scale_psd: float = 2e-3  # thrust-scale random walk, 1/s
    force_psd: float = 0.05  # horizontal force random walk per axis, m^2/s^5
    scale_std0: float = 0.15  # prior std of the thrust scale at the first measurement
    force_std0_mps2: float = 0.5  # prior std of each horizontal force, m/s^2

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled must be true or false, got {self.enabled!r}")
        check_finite(self)
        check_range("scale_psd", self.scale_psd, 1e-9, 1.0, "1/s")
        check_range("force_psd", self.force_psd, 1e-9, 100.0, "m^2/s^5")
        check_range("scale_std0", self.scale_std0, 1e-4, 1.0)
        check_range("force_std0_mps2", self.force_std0_mps2, 1e-4, 10.0, "m/s^2")

    def initial(self) -> tuple[np.ndarray, np.ndarray]:
        """(d, its covariance) before any measurement: nominal, with the prior stds."""
        std = np.array([self.scale_std0, self.force_std0_mps2, self.force_std0_mps2])
        return np.array(D_NOMINAL), np.diag(std**2)


def clipped(d: np.ndarray) -> np.ndarray:
    """The estimate within the ranges the MPC accepts (non-finite: nominal)."""
    d = np.asarray(d, dtype=float)
    if d.shape != (ND,) or not np.isfinite(d).all():
        return np.array(D_NOMINAL)
    return np.array(
        [
            min(SCALE_RANGE[1], max(SCALE_RANGE[0], d[0])),
            min(FORCE_MAX_MPS2, max(-FORCE_MAX_MPS2, d[1])),
            min(FORCE_MAX_MPS2, max(-FORCE_MAX_MPS2, d[2])),
        ]
    )


def targets(model: ModelParams, d: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(u_s, roll_s, pitch_s): the input that holds the vehicle at rest against ``d`` and the
    attitude it settles to (the model's attitude gain K between them).

    At rest: s T [cos r sin p, -sin r, cos r cos p] = [-f_x, -f_y, g]. Nominal d gives exactly
    u_s = [g, 0, 0] and level attitude.
    """
    s, fx, fy = (float(v) for v in d)
    need = math.sqrt(fx * fx + fy * fy + model.g * model.g)
    roll = math.asin(fy / need)
    pitch = math.atan2(-fx, model.g)
    u_s = np.array([need / s, roll / model.k_roll, pitch / model.k_pitch])
    return u_s, roll, pitch


def hover_thrust_estimate(hover_thrust_assumed: float, d: np.ndarray) -> float:
    """The normalised hover thrust the estimate implies: the edge sends T h / g, the vehicle
    delivers g (T h / g) / h_true = s T, so h_true = h / s."""
    return hover_thrust_assumed / float(d[0])
