"""Every frame and unit conversion between the MAVLink wire and the paper's model.

Wire (MAVLink): world NED (x north, y east, z down), body FRD, quaternion (w, x, y, z) rotating
body FRD into NED, thrust normalised to 0..1.

Model (the paper's): world "NWU" (x north, y west, z up), body FLU, state
x = [px, py, pz, vx, vy, vz, roll, pitch], input u = [T, roll_d, pitch_d] with T the
mass-normalised thrust in m/s^2 and hover input u_d = [g, 0, 0].

The model frame is the NED frame turned by pi about the north axis, C = diag(1, -1, -1) = Rx(pi).
Body-to-world rotations then map as R_model = C R_ned C, which for ZYX Euler angles gives
roll_model = roll_ned, pitch_model = -pitch_ned, yaw_model = -yaw_ned. North-aligned yaw 0 stays 0,
so the paper's yaw-free model needs no yaw offset.

Thrust: the vehicle's thrust is taken as linear in the normalised command (as PX4 assumes for its
hover-thrust estimate), so T = g * thrust_norm / hover_thrust, where hover_thrust is the normalised
command that holds the vehicle level at rest.

Pure numpy; must not import pymavlink or any transport. Generic rotation maths (quaternions,
Euler angles, gravity) lives in geometry/rotation.py.
"""

from __future__ import annotations

import numpy as np

from geometry.rotation import GRAVITY_MPS2, euler_to_quat, quat_to_euler

# NED <-> NWU: the same matrix both ways (it is its own inverse).
_C = np.array([1.0, -1.0, -1.0])


def ned_to_model_vec(v_ned: np.ndarray) -> np.ndarray:
    """A position, velocity or acceleration from NED to the model's NWU (z up) frame."""
    return np.asarray(v_ned, dtype=float) * _C


def model_to_ned_vec(v_model: np.ndarray) -> np.ndarray:
    """A position, velocity or acceleration from the model's NWU (z up) frame to NED."""
    return np.asarray(v_model, dtype=float) * _C


def ned_to_model_euler(
    roll_ned: float, pitch_ned: float, yaw_ned: float
) -> tuple[float, float, float]:
    """ZYX Euler angles of body FRD in NED -> ZYX Euler angles of body FLU in NWU (radians)."""
    return roll_ned, -pitch_ned, -yaw_ned


def model_to_ned_euler(roll_m: float, pitch_m: float, yaw_m: float) -> tuple[float, float, float]:
    """Inverse of ned_to_model_euler (the map is an involution)."""
    return roll_m, -pitch_m, -yaw_m


def thrust_norm_to_accel(thrust_norm: float, hover_thrust: float, g: float = GRAVITY_MPS2) -> float:
    """Normalised thrust command (0..1) -> mass-normalised thrust T in m/s^2."""
    return g * thrust_norm / hover_thrust


def accel_to_thrust_norm(t_mps2: float, hover_thrust: float, g: float = GRAVITY_MPS2) -> float:
    """Mass-normalised thrust T in m/s^2 -> normalised thrust, clipped to the wire's 0..1."""
    return min(1.0, max(0.0, t_mps2 * hover_thrust / g))


def max_accel_mps2(hover_thrust: float, g: float = GRAVITY_MPS2) -> float:
    """The largest T the vehicle can produce (normalised thrust 1)."""
    return g / hover_thrust


def ned_state_to_model(
    pos_ned: np.ndarray, vel_ned: np.ndarray, roll_ned: float, pitch_ned: float
) -> np.ndarray:
    """Telemetry in NED -> the paper's 8-state vector [p, v, roll, pitch] in the model frame."""
    roll_m, pitch_m, _ = ned_to_model_euler(roll_ned, pitch_ned, 0.0)
    return np.concatenate([ned_to_model_vec(pos_ned), ned_to_model_vec(vel_ned), [roll_m, pitch_m]])


def model_input_to_attitude_target(
    u_model: np.ndarray, hover_thrust: float, yaw_ned: float = 0.0, g: float = GRAVITY_MPS2
) -> tuple[np.ndarray, float]:
    """The paper's input [T, roll_d, pitch_d] -> (quaternion body FRD->NED, normalised thrust).

    The model has no yaw; the commanded heading is passed in NED (default: north).
    """
    t_mps2, roll_m, pitch_m = (float(c) for c in u_model)
    roll_ned, pitch_ned, _ = model_to_ned_euler(roll_m, pitch_m, 0.0)
    return euler_to_quat(roll_ned, pitch_ned, yaw_ned), accel_to_thrust_norm(
        t_mps2, hover_thrust, g
    )


def attitude_target_to_model_input(
    q_ned: np.ndarray, thrust_norm: float, hover_thrust: float, g: float = GRAVITY_MPS2
) -> np.ndarray:
    """Inverse of model_input_to_attitude_target (yaw dropped)."""
    roll_ned, pitch_ned, _ = quat_to_euler(q_ned)
    roll_m, pitch_m, _ = ned_to_model_euler(roll_ned, pitch_ned, 0.0)
    return np.array([thrust_norm_to_accel(thrust_norm, hover_thrust, g), roll_m, pitch_m])


def model_input_to_accel_ned(
    u_model: np.ndarray, yaw_ned: float = 0.0, g: float = GRAVITY_MPS2
) -> np.ndarray:
    """The acceleration inputs [T, roll_d, pitch_d] (one, or rows of them) give once the
    attitude has settled, drag left out: thrust along body up plus gravity, NED (m/s^2). The
    onboard controller turns it back into the same attitude and thrust
    (failsafe.hold_controller.attitude_for_accel)."""
    u = np.asarray(u_model, dtype=float)
    t, roll, pitch = u[..., 0], u[..., 1], -u[..., 2]  # model -> NED Euler (model_to_ned_euler)
    cy, sy = np.cos(yaw_ned), np.sin(yaw_ned)
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    # Body z (FRD down) in NED for ZYX Euler: the third column of Rz(yaw) Ry(pitch) Rx(roll).
    bx, by, bz = cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr
    return np.stack([-t * bx, -t * by, g - t * bz], axis=-1)


def model_plan_to_ned(
    x_rows: np.ndarray, u_rows: np.ndarray, yaw_ned: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plan points in the model frame (states (n, 8), inputs (n, 3)) -> NED positions,
    velocities and input accelerations, each (n, 3)."""
    x_rows = np.asarray(x_rows, dtype=float)
    return x_rows[:, 0:3] * _C, x_rows[:, 3:6] * _C, model_input_to_accel_ned(u_rows, yaw_ned)
