"""Mission references: continuity, the paper's geometry, preview past the phase boundaries."""

import numpy as np
import pytest

from edge_controller.missions import Mission, MissionConfig, geofence_violation, load_mission


def mission(name, **kw):
    return Mission(load_mission(name), np.zeros(3), **kw)


@pytest.mark.parametrize("name", ["circle", "spiral", "fast_circle"])
def test_reference_velocity_is_the_derivative_of_position(name):
    m = mission(name)
    t = np.linspace(0.0, m.t_traj_end_s - 1e-3, 40001)
    p, v = m.reference(t)
    dp = np.diff(p, axis=0) / np.diff(t)[:, None]
    # Continuous everywhere except the spiral's constant climb rate starting at the hover end.
    tol = 0.02 if name == "spiral" else 1e-3
    assert np.abs(dp - 0.5 * (v[1:] + v[:-1])).max() < tol


def test_takeoff_hover_then_circle_of_the_papers_size():
    m = mission("circle")
    assert m.phase_at(0.0) == "takeoff" and m.phase_at(m.t_traj_start_s - 0.1) == "hover"
    p, _ = m.reference(np.array([m.config.takeoff_s, m.t_traj_start_s]))
    np.testing.assert_allclose(p, [[0, 0, 1.0], [0, 0, 1.0]], atol=1e-12)
    t = np.linspace(m.t_traj_start_s + 5, m.t_traj_end_s - 1e-6, 5000)
    p, v = m.reference(t)
    centre = np.array([0.0, 1.5])
    np.testing.assert_allclose(np.linalg.norm(p[:, :2] - centre, axis=1), 1.5, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(v[:, :2], axis=1), 2 * np.pi * 1.5 / 20, rtol=1e-9)
    assert m.traj_duration_s == 100.0


def test_spiral_climbs_to_three_metres():
    m = mission("spiral")
    p, _ = m.reference(np.array([m.t_traj_end_s - 1e-9]))
    assert p[0, 2] == pytest.approx(3.0, abs=1e-6) and m.traj_duration_s == 130.0


def test_cut_shortens_without_changing_the_shape():
    full, cut = mission("spiral"), mission("spiral", cut_s=10.0)
    t = np.linspace(full.t_traj_start_s, full.t_traj_start_s + 10, 50)
    np.testing.assert_allclose(full.reference(t)[0], cut.reference(t)[0])
    assert cut.t_traj_end_s == pytest.approx(full.t_traj_start_s + 10)


def test_landing_goes_below_ground_at_bounded_speed():
    m = mission("circle", cut_s=5.0)
    t = np.linspace(m.t_traj_end_s, m.t_land_end_s + 2, 2000)
    p, v = m.reference(t)
    assert p[-1, 2] < 0.0 and v[:, 2].min() >= -m.config.land_speed_mps - 1e-12


def test_waypoints_visit_every_point():
    m = mission("waypoints")
    t = np.linspace(m.t_traj_start_s, m.t_traj_end_s, 20000)
    p, _ = m.reference(t)
    d = np.linalg.norm(p[:, None, :] - m.waypoint_points()[None], axis=2).min(axis=0)
    assert (d < 1e-2).all()


@pytest.mark.parametrize("name", ["circle", "spiral", "fast_circle"])
def test_a_horizon_gives_the_rows_the_whole_flight_gives(name):
    # The MPC asks for 20-row horizons, which take shortcuts (inside the trajectory phase, past
    # the speed ramp); the same times inside one long call, across every phase, take none.
    m = mission(name)
    t = np.arange(0.0, m.t_land_end_s, 0.05)
    whole = m.state_reference(t)
    for i in range(0, t.size - 20, 7):
        assert np.array_equal(m.state_reference(t[i : i + 20]), whole[i : i + 20]), t[i]


def test_cut_must_be_finite_and_positive():
    for bad in (-1.0, 0.0, float("nan"), float("inf"), 1e6):
        with pytest.raises(ValueError, match=r"duration must be in \(0, 3600\] s"):
            mission("circle", cut_s=bad)


def test_shipped_missions_stay_inside_the_default_geofence():
    from failsafe.monitor import FailsafeConfig

    fs = FailsafeConfig()
    for name in ("circle", "spiral", "fast_circle", "waypoints"):
        cfg = load_mission(name)
        assert geofence_violation(cfg, fs.geofence_radius_m, fs.geofence_max_alt_m) is None
        assert geofence_violation(cfg, 1.0, fs.geofence_max_alt_m) is not None  # a tight fence


def _waypoints(points, **kw):
    return MissionConfig(name="w", kind="waypoints", waypoints_m=tuple(points), **kw)


def test_geofence_names_the_first_point_that_leaves():
    # 0.5 m/s from the 1 m hover straight up to 20 m: past the 15 m ceiling 28 s into the climb.
    msg = geofence_violation(_waypoints([(0.0, 0.0, 20.0)]), 30.0, 15.0)
    t_out = 4.0 + 3.0 + (15.0 - 1.0) / 0.5
    assert msg.startswith("mission w leaves the geofence at t=")
    assert f"at t={t_out:.1f} s: (0, 0, 15" in msg and msg.endswith("m, ceiling 15 m")
    msg = geofence_violation(_waypoints([(40.0, 0.0, 1.0)]), 30.0, 15.0)
    assert msg.endswith(": (30.01, 0, 1) m, 30.01 m from the take-off point, radius 30 m")


def test_geofence_sees_a_corner_between_samples_and_the_take_off():
    # A corner just outside, visited for an instant: found although no sample lands on it.
    pts = [(0.0, 29.0, 1.0), (0.0, 30.001, 1.0), (0.0, 29.0, 1.0)]
    cfg = _waypoints(pts, speed_mps=5.0)
    assert "30.00 m from the take-off point" in geofence_violation(cfg, 30.0, 15.0)
    assert geofence_violation(cfg, 30.01, 15.0) is None
    high = MissionConfig(name="up", kind="hover", duration_s=5.0, takeoff_alt_m=20.0)
    assert "t=" in geofence_violation(high, 30.0, 15.0)
    # Cut before the trajectory leaves: the flight that is flown is inside.
    far = MissionConfig(name="c", kind="circle", radius_m=20.0, duration_s=100.0, period_s=60.0)
    assert geofence_violation(far, 30.0, 15.0) is not None
    assert geofence_violation(far, 30.0, 15.0, cut_s=5.0) is None


@pytest.mark.parametrize("name", ["circle", "spiral"])
@pytest.mark.parametrize("clockwise", [False, True])
@pytest.mark.parametrize("ramp_s", [0.0, 2.0])
def test_lap_rows_are_the_reference_bit_for_bit(name, clockwise, ramp_s):
    """The MPC's rows of a lap or the hover (written at once) are `reference`'s numbers
    exactly, in the speed ramp and after it; rows across a phase take the general path."""
    cfg = MissionConfig(**{**vars(load_mission(name)), "clockwise": clockwise, "ramp_s": ramp_s})
    m = Mission(cfg, np.array([0.3, -0.2, 0.1]))
    offsets = 0.05 * np.arange(1, 21)
    for t0 in np.linspace(0.0, m.t_traj_end_s - 0.5, 600):  # the hover's rows too
        t = t0 + offsets
        pos, vel = m.reference(t)
        assert np.array_equal(m.state_reference(t), np.hstack([pos, vel, np.zeros((20, 2))]))
