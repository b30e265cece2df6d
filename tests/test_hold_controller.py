"""Failsafe hold/land controller, flown against the truth model at its 400 Hz physics rate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from failsafe.hold_controller import (
    HoldParams,
    attitude_for_accel,
    hold_command,
    land_command,
    thrust_norm_for_accel,
)
from geometry.rotation import GRAVITY_MPS2, quat_to_euler
from vehicle_sim.dynamics import POS, PZ, QUAT, VEL, VZ, hover_state, step_detailed
from vehicle_sim.params import VehicleParams

VP = VehicleParams()
HP = HoldParams(hover_thrust=VP.hover_thrust)
TARGET = np.array([0.0, 0.0, -5.0])


def _fly(s, seconds, controller):
    """Closed loop at the physics rate; the controller sees the true state (no link, no noise)."""
    states, landed, touchdown = [s], [False], []
    for _ in range(int(round(seconds * VP.physics_rate_hz))):
        _, _, yaw = quat_to_euler(s[QUAT])
        cmd = controller(s, yaw)
        s, is_landed, v_td = step_detailed(s, cmd, VP, VP.dt_s)
        states.append(s)
        landed.append(is_landed)
        if v_td > 0:
            touchdown.append(v_td)
    return np.array(states), np.array(landed), touchdown


def _hold(target, yaw_hold=None):
    def ctrl(s, yaw):
        return hold_command(s[POS], s[VEL], yaw if yaw_hold is None else yaw_hold, target, HP)

    return ctrl


# --- pure mapping ---------------------------------------------------------------------------------


def test_params_validate():
    with pytest.raises(ValueError):
        HoldParams(max_tilt_rad=math.pi / 2)
    with pytest.raises(ValueError):
        HoldParams(min_thrust_norm=0.6)  # above hover
    with pytest.raises(ValueError):
        HoldParams(land_slow_speed_mps=1.0)  # faster than the main descent
    with pytest.raises(ValueError):
        HoldParams(kp_pos_xy_per_s=0.0)


def test_at_target_and_at_rest_commands_level_hover():
    q, thrust = hold_command(TARGET, np.zeros(3), 0.8, TARGET, HP)
    roll, pitch, yaw = quat_to_euler(q)
    assert roll == pytest.approx(0.0, abs=1e-15) and pitch == pytest.approx(0.0, abs=1e-15)
    assert yaw == pytest.approx(0.8, abs=1e-12)
    assert thrust == pytest.approx(HP.hover_thrust, abs=1e-15)


def test_thrust_mapping_uses_hover_thrust():
    hp = HoldParams(hover_thrust=0.4)
    assert thrust_norm_for_accel((0.0, 0.0, 0.0), hp) == pytest.approx(0.4)
    # Climbing at g/4 needs 1.25 x hover thrust; sinking at g/4 needs 0.75 x.
    assert thrust_norm_for_accel((0.0, 0.0, -GRAVITY_MPS2 / 4), hp) == pytest.approx(0.5)
    assert thrust_norm_for_accel((0.0, 0.0, GRAVITY_MPS2 / 4), hp) == pytest.approx(0.3)
    assert thrust_norm_for_accel((0.0, 0.0, 50.0), hp) == hp.min_thrust_norm
    assert thrust_norm_for_accel((0.0, 0.0, -50.0), hp) == hp.max_thrust_norm


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_attitude_for_accel_directions(yaw):
    # Accelerating along the heading needs nose down (negative pitch, FRD), no roll.
    a = 2.0 * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    roll, pitch, got_yaw = quat_to_euler(attitude_for_accel(a, yaw, HP)[0])
    assert pitch == pytest.approx(-math.atan2(2.0, GRAVITY_MPS2), abs=1e-9)
    assert roll == pytest.approx(0.0, abs=1e-9) and got_yaw == pytest.approx(yaw, abs=1e-9)
    # Accelerating to the right of the heading needs positive roll.
    a = 2.0 * np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    roll, pitch, _ = quat_to_euler(attitude_for_accel(a, yaw, HP)[0])
    assert roll == pytest.approx(math.atan2(2.0, GRAVITY_MPS2), abs=1e-9)
    assert pitch == pytest.approx(0.0, abs=1e-9)


def test_tilt_is_limited():
    for a in ([100.0, 0.0, 0.0], [30.0, -40.0, 5.0], [0.0, 20.0, 30.0]):
        q, _ = attitude_for_accel(a, 0.3, HP)
        roll, pitch, _ = quat_to_euler(q)
        tilt = math.acos(math.cos(roll) * math.cos(pitch))
        assert tilt <= HP.max_tilt_rad + 1e-9


# --- closed loop against the truth model ------------------------------------------------------


OFFSETS_M = [(1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (0.6, 0.6, 0.5)]
VELOCITIES_MPS = [(1.0, 0.0, 0.0), (0.7, -0.7, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0)]


@pytest.mark.parametrize("offset", OFFSETS_M)
def test_hold_converges_from_1m_offset(offset):
    offset = np.array(offset)
    s0 = hover_state(VP, TARGET + offset, yaw_rad=0.6)
    states, landed, _ = _fly(s0, 5.0, _hold(TARGET, yaw_hold=0.6))
    err = states[:, POS] - TARGET
    assert np.linalg.norm(err[-1]) < 0.05
    # Overshoot: how far past the target along the initial offset direction.
    overshoot = max(0.0, float(np.max(-err @ (offset / np.linalg.norm(offset)))))
    assert overshoot <= 0.3
    assert not landed.any()
    assert quat_to_euler(states[-1, QUAT])[2] == pytest.approx(0.6, abs=1e-3)  # yaw held


@pytest.mark.parametrize("v0", VELOCITIES_MPS)
def test_hold_recovers_from_1mps_velocity(v0):
    s0 = hover_state(VP, TARGET)
    s0[VEL] = v0
    states, _, _ = _fly(s0, 5.0, _hold(TARGET))
    assert np.max(np.abs(states[:, PZ] - TARGET[2])) <= 0.3
    assert np.linalg.norm(states[-1, POS] - TARGET) < 0.05


def test_hold_respects_speed_limit():
    states, _, _ = _fly(hover_state(VP, TARGET + [10.0, 0.0, 0.0]), 6.0, _hold(TARGET))
    assert np.max(np.linalg.norm(states[:, VEL][:, :2], axis=1)) <= HP.max_speed_xy_mps * 1.05


def test_land_descends_at_bounded_rate_and_ends_landed():
    land_xy = np.array([0.0, 0.0])
    s0 = hover_state(VP, (0.4, -0.3, -3.0), yaw_rad=-1.0)

    def ctrl(s, yaw):
        return land_command(s[POS], s[VEL], yaw, land_xy, HP)

    states, landed, touchdown = _fly(s0, 10.0, ctrl)
    assert np.max(states[:, VZ]) <= HP.land_speed_mps
    low = -states[:, PZ] < 0.5 * HP.land_slow_height_m  # well into the slow final approach
    assert np.max(states[low, VZ]) <= HP.land_slow_speed_mps * 1.1
    assert landed[-1] and landed[-400:].all()  # down, and stayed down for the last second
    assert np.all(states[:, PZ] <= 0.0)
    assert len(touchdown) == 1 and touchdown[0] <= HP.land_slow_speed_mps * 1.1
    np.testing.assert_allclose(states[-1, :2], land_xy, atol=0.05)
    # Once landed the failsafe cuts thrust to idle.
    _, _, yaw = quat_to_euler(states[-1, QUAT])
    assert land_command(states[-1, POS], states[-1, VEL], yaw, land_xy, HP)[1] == 0.0
