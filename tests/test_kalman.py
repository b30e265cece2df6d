"""The estimator's written-out EKF covariance steps against filterpy's own filter."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from edge_controller import kalman


@pytest.mark.parametrize("nx", [8, 11])
def test_the_gain_and_posterior_are_filterpys_bit_for_bit(nx):
    rng = np.random.default_rng(nx)
    for _ in range(20):
        a = rng.normal(size=(nx, nx))
        p0 = a @ a.T * 1e-3 + np.eye(nx) * 1e-4
        f = np.eye(nx) + 0.02 * rng.normal(size=(nx, nx))
        q = np.diag(rng.uniform(1e-6, 1e-3, nx))
        r = np.diag(rng.uniform(1e-4, 1e-2, 8))
        x_prior, z = rng.normal(size=nx), rng.normal(size=8)
        h = np.hstack([np.eye(8), np.zeros((8, nx - 8))])

        ekf = ExtendedKalmanFilter(dim_x=nx, dim_z=8)
        ekf.x, ekf.P, ekf.F, ekf.Q, ekf.R = x_prior.copy(), p0.copy(), f, q, r
        ekf.predict_x = lambda u=0: None  # the prior state comes from the model, outside
        ekf.predict()
        ekf.update(z, lambda _x, h=h: h, lambda x: x[:8])

        p_prior = kalman.predict_cov(p0, f, q)
        gain, p_post = kalman.full_state_gain(p_prior, r)
        assert np.array_equal(p_prior, ekf.P_prior)
        assert np.array_equal(gain, ekf.K)
        assert np.array_equal(p_post, ekf.P)
        assert np.array_equal(x_prior + np.dot(gain, z - x_prior[:8]), ekf.x)
