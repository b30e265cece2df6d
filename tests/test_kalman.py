"""The estimator's compiled EKF covariance steps against filterpy's own filter."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from edge_controller import kalman


@pytest.mark.parametrize("nx", [8, 11])
def test_the_gain_and_posterior_are_filterpys(nx):
    rng = np.random.default_rng(nx)
    r = np.diag(rng.uniform(1e-4, 1e-2, 8))
    update = kalman.FullStateUpdate(nx, r)
    for _ in range(20):
        a = rng.normal(size=(nx, nx))
        p0 = a @ a.T * 1e-3 + np.eye(nx) * 1e-4
        f = np.eye(nx) + 0.02 * rng.normal(size=(nx, nx))
        q = np.diag(rng.uniform(1e-6, 1e-3, nx))
        x_prior, z = rng.normal(size=nx), rng.normal(size=8)
        h = np.hstack([np.eye(8), np.zeros((8, nx - 8))])

        ekf = ExtendedKalmanFilter(dim_x=nx, dim_z=8)
        ekf.x, ekf.P, ekf.F, ekf.Q, ekf.R = x_prior.copy(), p0.copy(), f, q, r
        ekf.predict_x = lambda u=0: None  # the prior state comes from the model, outside
        ekf.predict()
        ekf.update(z, lambda _x, h=h: h, lambda x: x[:8])

        gain, p_post = update(p0, f, q)
        # Rounding apart: filterpy inverts S, the compiled update solves with it.
        for ours, theirs in ((gain, ekf.K), (p_post, ekf.P)):
            np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-13 * np.abs(theirs).max())
        x_post = x_prior + np.dot(gain, z - x_prior[:8])
        np.testing.assert_allclose(x_post, ekf.x, rtol=0, atol=1e-12)


def test_an_update_leaves_its_inputs_and_earlier_results_alone():
    r = np.diag([1e-3] * 8)
    update = kalman.FullStateUpdate(8, r)
    p0, f, q = np.eye(8) * 1e-2, np.eye(8), np.eye(8) * 1e-4
    first = update(p0, f, q)
    kept = [a.copy() for a in first]
    update(p0 * 2, f, q)
    assert all(np.array_equal(a, b) for a, b in zip(first, kept, strict=True))
    assert np.array_equal(p0, np.eye(8) * 1e-2)
