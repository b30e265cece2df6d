"""Frame and thrust conversions pinned with known values (NED wire <-> the paper's z-up model)."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from geometry import rotation
from mavlink_bridge import frames

angle = st.floats(-1.2, 1.2)


def test_vectors_map_north_east_down_to_north_west_up():
    np.testing.assert_allclose(frames.ned_to_model_vec([1.0, 2.0, -3.0]), [1.0, -2.0, 3.0])
    np.testing.assert_allclose(frames.model_to_ned_vec([1.0, -2.0, 3.0]), [1.0, 2.0, -3.0])


def test_one_metre_up_is_minus_one_down():
    x = frames.ned_state_to_model(np.array([0, 0, -1.0]), np.array([0, 0, -0.5]), 0.0, 0.0)
    np.testing.assert_allclose(x, [0, 0, 1.0, 0, 0, 0.5, 0, 0])


def test_euler_known_values():
    # Nose up 0.2 rad in NED (pitch +) is pitch -0.2 in the z-up model; roll keeps its sign.
    assert frames.ned_to_model_euler(0.1, 0.2, 0.3) == (0.1, -0.2, -0.3)
    q = rotation.euler_to_quat(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(q, [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    q = rotation.euler_to_quat(0.5, 0.0, 0.0)
    np.testing.assert_allclose(q, [math.cos(0.25), math.sin(0.25), 0, 0])


def test_model_tilt_accelerates_the_same_way_as_the_wire_quaternion():
    """Pitch forward in the model must push the vehicle north on the wire, roll right east."""
    g = rotation.GRAVITY_MPS2

    def accel_ned(q):  # thrust along body -z (FRD), magnitude g
        w, x, y, z = q
        # third column of R(q) (body z in NED) times -g
        bz = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        return -g * bz

    # Model: a_x = T cos(roll) sin(pitch) > 0 for pitch_m > 0 -> north.
    q, _ = frames.model_input_to_attitude_target(np.array([g, 0.0, 0.2]), 0.5)
    assert accel_ned(q)[0] > 0.1
    # Model: a_y = -T sin(roll) < 0 for roll > 0 -> west negative -> east positive.
    q, _ = frames.model_input_to_attitude_target(np.array([g, 0.2, 0.0]), 0.5)
    assert accel_ned(q)[1] > 0.1


def test_thrust_mapping_pinned():
    assert frames.thrust_norm_to_accel(0.5, 0.5) == pytest.approx(rotation.GRAVITY_MPS2)
    assert frames.accel_to_thrust_norm(rotation.GRAVITY_MPS2, 0.4) == pytest.approx(0.4)
    assert frames.accel_to_thrust_norm(2 * rotation.GRAVITY_MPS2, 0.5) == pytest.approx(1.0)
    assert frames.accel_to_thrust_norm(100.0, 0.5) == 1.0  # clipped to the wire's range
    assert frames.accel_to_thrust_norm(-3.0, 0.5) == 0.0
    assert frames.max_accel_mps2(0.5) == pytest.approx(2 * rotation.GRAVITY_MPS2)


@given(angle, angle, st.floats(-3.0, 3.0))
def test_euler_quaternion_round_trip(roll, pitch, yaw):
    r, p, y = rotation.quat_to_euler(rotation.euler_to_quat(roll, pitch, yaw))
    assert (r, p, y) == pytest.approx((roll, pitch, yaw), abs=1e-9)


@given(st.floats(0.0, 19.0), angle, angle)
def test_input_round_trip(t, roll, pitch):
    q, thr = frames.model_input_to_attitude_target(np.array([t, roll, pitch]), 0.5)
    u = frames.attitude_target_to_model_input(q, thr, 0.5)
    np.testing.assert_allclose(u, [t, roll, pitch], atol=1e-9)


def test_quat_to_euler_never_nan_off_unit():
    q = np.array([0.8, 0.0, 0.8, 0.0])  # not unit: asin argument > 1 without the clamp
    assert all(math.isfinite(a) for a in rotation.quat_to_euler(q))
