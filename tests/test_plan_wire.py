"""The edge's plan on the wire: TRAJECTORY_REPRESENTATION_WAYPOINTS through the real codec, the
model-to-NED conversion of its points, and the points taken from the MPC's plan."""

import math

import numpy as np
import pytest

from edge_controller.step import plan_points
from failsafe.hold_controller import HoldParams, attitude_for_accel
from mavlink_bridge import frames
from mavlink_bridge.codec import MavCodec
from mavlink_bridge.messages import TRAJECTORY_MAX_POINTS, TrajectoryWaypoints
from mavlink_bridge.signing import SigningKey

KEY = SigningKey(bytes(range(32)))


def waypoints(n=5, t_us=12_345_678):
    rows = tuple((0.1 * i, -0.2 * i, -1.0 - 0.01 * i) for i in range(n))
    return TrajectoryWaypoints(t_us, rows, rows, rows, (0.25,) * n)


@pytest.mark.parametrize("n", [2, 3, 5])
def test_a_plan_goes_through_the_codec_unchanged_to_float32(n):
    edge, vehicle = MavCodec(255, 191), MavCodec(1, 1)
    sent = waypoints(n)
    (got,) = vehicle.decode_datagram(edge.encode(sent), 0)
    msg = got.msg
    assert isinstance(msg, TrajectoryWaypoints) and (got.sysid, got.compid) == (255, 191)
    assert msg.time_usec == sent.time_usec and len(msg.pos_ned_m) == n
    for field in ("pos_ned_m", "vel_ned_mps", "acc_ned_mps2"):
        np.testing.assert_allclose(getattr(msg, field), getattr(sent, field), atol=1e-6)
    assert msg.yaw_rad == pytest.approx(sent.yaw_rad)


def test_points_beyond_the_messages_five_are_dropped():
    edge, vehicle = MavCodec(255, 191), MavCodec(1, 1)
    (got,) = vehicle.decode_datagram(edge.encode(waypoints(7)), 0)
    assert len(got.msg.pos_ned_m) == TRAJECTORY_MAX_POINTS


def test_a_signed_plan_is_verified_and_an_unsigned_one_refused_by_a_signing_vehicle():
    edge, vehicle = MavCodec(255, 191, KEY), MavCodec(1, 1, KEY)
    (got,) = vehicle.decode_datagram(edge.encode(waypoints()), 0)
    assert got.signed
    assert vehicle.decode_datagram(MavCodec(255, 191).encode(waypoints()), 0) == []
    assert vehicle.stats.bad.get("unsigned") == 1


@pytest.mark.parametrize("u", [[9.81, 0.0, 0.0], [11.0, 0.2, -0.1], [8.0, -0.3, 0.25]])
@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_a_planned_input_as_an_acceleration_flies_the_same_attitude_and_thrust(u, yaw):
    """The vehicle turns the plan's acceleration back into what the edge would have sent."""
    hover = 0.5
    q_edge, thrust_edge = frames.model_input_to_attitude_target(np.array(u), hover, yaw)
    acc = frames.model_input_to_accel_ned(np.array(u), yaw)
    q_v, thrust_v = attitude_for_accel(acc, yaw, HoldParams(max_tilt_rad=math.radians(45)))
    assert thrust_v == pytest.approx(thrust_edge, abs=1e-12)
    assert abs(float(np.dot(q_v, q_edge))) == pytest.approx(1.0, abs=1e-12)


def test_plan_points_sample_the_mpc_plan_at_the_plan_interval():
    n, dt = 40, 0.05
    t = np.arange(n + 1) * dt
    x_plan = np.zeros((n + 1, 8))
    x_plan[:, 0] = t  # px = t: a linear ramp, so interpolation is exact
    u_plan = np.tile([9.81, 0.0, 0.0], (n, 1))
    u_plan[:, 1] = np.arange(n)
    x, u = plan_points(x_plan, u_plan, dt, 0.5, 5)
    np.testing.assert_allclose(x[:, 0], [0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_allclose(u[:, 1], [0, 10, 20, 30, 39])  # the last: the final input
    # A shorter horizon gives fewer points, never one beyond it; an interval off the grid
    # is interpolated.
    x, _ = plan_points(x_plan[:21], u_plan[:20], dt, 0.5, 5)
    np.testing.assert_allclose(x[:, 0], [0.0, 0.5, 1.0])
    x, _ = plan_points(x_plan, u_plan, dt, 0.33, 5)
    np.testing.assert_allclose(x[:, 0], [0.0, 0.33, 0.66, 0.99, 1.32])


def test_fly_refuses_plan_lengths_the_two_sides_read_differently(tmp_path):
    from configs.loader import ConfigError
    from edgempc.run_settings import check_flyable, resolve

    ctrl = tmp_path / "c.toml"
    ctrl.write_text("plan_length_s = 1.0\n")
    with pytest.raises(ConfigError, match="plan_length_s"):
        check_flyable(resolve(controller_file=ctrl))
    check_flyable(resolve())  # the defaults agree
