"""The CasADi model against the independently written numpy model."""

from __future__ import annotations

import numpy as np
import pytest

from edge_controller.model import (
    NU,
    NX,
    ModelParams,
    euler_step_casadi,
    euler_step_numpy,
    f_casadi,
    f_numpy,
    linearise_hover,
)

# Deliberately non-default parameters, so a swapped or ignored field shows up.
PARAMS = ModelParams(
    drag_x=0.11,
    drag_y=0.13,
    drag_z=0.27,
    k_roll=0.93,
    k_pitch=1.07,
    tau_roll_s=0.1,
    tau_pitch_s=0.15,
)


def _random_points(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xs = rng.uniform(-3.0, 3.0, size=(n, NX))
    xs[:, 6:8] = rng.uniform(-0.8, 0.8, size=(n, 2))
    us = np.column_stack([rng.uniform(0.0, 20.0, n), rng.uniform(-0.6, 0.6, size=(n, 2))])
    return xs, us


def test_casadi_matches_numpy_at_random_points() -> None:
    f = f_casadi(PARAMS)
    xs, us = _random_points(200)
    for x, u in zip(xs, us, strict=True):
        np.testing.assert_allclose(np.array(f(x, u)).ravel(), f_numpy(x, u, PARAMS), atol=1e-12)


def test_euler_step_casadi_matches_numpy() -> None:
    dt = 0.05
    step = euler_step_casadi(PARAMS, dt)
    xs, us = _random_points(100, seed=1)
    for x, u in zip(xs, us, strict=True):
        got = np.array(step(x, u)).ravel()
        np.testing.assert_allclose(got, euler_step_numpy(x, u, PARAMS, dt), atol=1e-12)


def test_known_values() -> None:
    """Hand-computed xdot for a pitched, rolled, moving vehicle (catches sign conventions)."""
    p = ModelParams()
    x = np.array([0, 0, 0, 1.0, -2.0, 0.5, 0.1, 0.2])
    u = np.array([10.0, 0.3, -0.1])
    cr, sr, cp, sp = np.cos(0.1), np.sin(0.1), np.cos(0.2), np.sin(0.2)
    expected = [
        1.0,
        -2.0,
        0.5,
        10 * cr * sp - 0.1 * 1.0,
        -10 * sr - 0.1 * -2.0,
        10 * cr * cp - p.g - 0.2 * 0.5,
        (0.3 - 0.1) / 0.12,
        (-0.1 - 0.2) / 0.12,
    ]
    np.testing.assert_allclose(f_numpy(x, u, p), expected, atol=1e-12)
    # positive pitch accelerates north (+x), positive roll accelerates east (-y in NWU)
    assert f_numpy([0, 0, 0, 0, 0, 0, 0, 0.1], [p.g, 0, 0], p)[3] > 0
    assert f_numpy([0, 0, 0, 0, 0, 0, 0.1, 0], [p.g, 0, 0], p)[4] < 0


def test_hover_is_equilibrium() -> None:
    assert np.all(f_numpy(np.zeros(NX), PARAMS.hover_input(), PARAMS) == 0.0)


def test_linearise_hover_matches_finite_differences() -> None:
    a, b = linearise_hover(PARAMS)
    assert a.shape == (NX, NX) and b.shape == (NX, NU)
    x0, u0, h = np.zeros(NX), PARAMS.hover_input(), 1e-6
    a_fd = np.column_stack(
        [
            (f_numpy(x0 + h * e, u0, PARAMS) - f_numpy(x0 - h * e, u0, PARAMS)) / (2 * h)
            for e in np.eye(NX)
        ]
    )
    b_fd = np.column_stack(
        [
            (f_numpy(x0, u0 + h * e, PARAMS) - f_numpy(x0, u0 - h * e, PARAMS)) / (2 * h)
            for e in np.eye(NU)
        ]
    )
    np.testing.assert_allclose(a, a_fd, atol=1e-7)
    np.testing.assert_allclose(b, b_fd, atol=1e-7)
    assert a[3, 7] == pytest.approx(PARAMS.g) and a[4, 6] == pytest.approx(-PARAMS.g)
