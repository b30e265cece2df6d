"""The EKF's covariance steps for a full-state measurement, written out: filterpy's
`ExtendedKalmanFilter.predict` / `update` equations, operation for operation, without its
generic machinery (argument handling, the measurement's deepcopy, the posterior copies) that
cost more than the arithmetic at the estimator's sizes. tests/test_kalman.py holds them
equal to filterpy's bit for bit.

The measurement is the first nz states (H = [I 0]): the products with H are slices, which is
exact (each entry of P H' sums one product by 1 and zeros).
"""

from __future__ import annotations

import numpy as np
from scipy import linalg


def predict_cov(p: np.ndarray, f: np.ndarray, q: np.ndarray) -> np.ndarray:
    """P = F P F' + Q (filterpy's predict with alpha 1)."""
    return np.dot(f, p).dot(f.T) + q


def full_state_gain(p_prior: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, P posterior) of a measurement of the first nz = len(r) states with noise R; the
    Joseph form of filterpy's update. The state update is x + K (z - x[:nz])."""
    nx, nz = p_prior.shape[0], r.shape[0]
    pht = np.ascontiguousarray(p_prior[:, :nz])  # P H'
    s = pht[:nz] + r  # H P H' + R
    k = pht.dot(linalg.inv(s, check_finite=False))
    i_kh = np.eye(nx)
    i_kh[:, :nz] -= k  # I - K H
    return k, np.dot(i_kh, p_prior).dot(i_kh.T) + np.dot(k, r).dot(k.T)
