"""The paper's 8-state quadrotor model (Seisa et al.), in CasADi and, independently, in numpy.

Frame: the model's world frame is NWU (x north, y west, z up), see ``mavlink_bridge.frames``.

    state  x = [px, py, pz, vx, vy, vz, roll, pitch]   (m, m/s, rad)
    input  u = [T, roll_d, pitch_d]                     (m/s^2 mass-normalised thrust, rad, rad)

    p_dot     = v
    v_dot     = T [cos(roll) sin(pitch), -sin(roll), cos(roll) cos(pitch)] - [0, 0, g] - A v
    roll_dot  = (K_roll  roll_d  - roll)  / tau_roll
    pitch_dot = (K_pitch pitch_d - pitch) / tau_pitch

Two implementations exist on purpose: the numpy one is written separately from the CasADi one so
that a test comparing them catches a typo in either, and the numpy one is what the benchmark
integrates as the plant (so the plant never shares code with the controller's prediction).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi
import numpy as np

from configs.loader import check_finite, check_range
from geometry.rotation import GRAVITY_MPS2

NX = 8  # number of states
NU = 3  # number of inputs
# Disturbance states of the offset-free formulation (edge_controller/disturbance.py):
# d = [thrust scale s, horizontal force f_x, f_y] (1, m/s^2, m/s^2), nominal [1, 0, 0]:
#     v_dot = s T direction - [0, 0, g] - A v + [f_x, f_y, 0]
ND = 3
D_NOMINAL = (1.0, 0.0, 0.0)


@dataclass(frozen=True)
class ModelParams:
    """Physical parameters of the paper's model; defaults are the nominal identified values."""

    g: float = GRAVITY_MPS2  # gravitational acceleration, m/s^2
    drag_x: float = 0.10  # linear drag coefficient along world x, 1/s
    drag_y: float = 0.10  # linear drag coefficient along world y, 1/s
    drag_z: float = 0.20  # linear drag coefficient along world z, 1/s
    k_roll: float = 1.0  # static gain of the roll attitude loop, rad/rad
    k_pitch: float = 1.0  # static gain of the pitch attitude loop, rad/rad
    tau_roll_s: float = 0.12  # time constant of the roll attitude loop, s
    tau_pitch_s: float = 0.12  # time constant of the pitch attitude loop, s

    def __post_init__(self) -> None:
        # A gain <= 0 inverts or kills the attitude response (the MPC then steers the wrong way
        # and still "completes"); tau 0 divides by zero; NaN reaches CasADi as a traceback.
        check_finite(self)
        check_range("g", self.g, 1.0, 20.0, "m/s^2")
        for axis in "xyz":
            check_range(f"drag_{axis}", getattr(self, f"drag_{axis}"), 0.0, 5.0, "1/s")
        for axis in ("roll", "pitch"):
            check_range(f"k_{axis}", getattr(self, f"k_{axis}"), 0.1, 10.0, "rad/rad")
            check_range(f"tau_{axis}_s", getattr(self, f"tau_{axis}_s"), 0.01, 5.0, "s")

    def hover_input(self) -> np.ndarray:
        """The input that holds the vehicle level at rest, u_d = [g, 0, 0]."""
        return np.array([self.g, 0.0, 0.0])


def f_numpy(
    x: np.ndarray, u: np.ndarray, p: ModelParams, d: np.ndarray | None = None
) -> np.ndarray:
    """Continuous-time state derivative xdot = f(x, u[, d]), numpy, for one state (shape (8,))."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    scale, fx, fy = D_NOMINAL if d is None else (float(v) for v in d)
    vx, vy, vz, roll, pitch = x[3], x[4], x[5], x[6], x[7]
    thrust, roll_d, pitch_d = u[0] * scale, u[1], u[2]
    cr = np.cos(roll)
    xdot = np.empty(NX)
    xdot[0:3] = x[3:6]
    xdot[3] = thrust * cr * np.sin(pitch) - p.drag_x * vx + fx
    xdot[4] = -thrust * np.sin(roll) - p.drag_y * vy + fy
    xdot[5] = thrust * cr * np.cos(pitch) - p.g - p.drag_z * vz
    xdot[6] = (p.k_roll * roll_d - roll) / p.tau_roll_s
    xdot[7] = (p.k_pitch * pitch_d - pitch) / p.tau_pitch_s
    return xdot


def euler_step_numpy(x: np.ndarray, u: np.ndarray, p: ModelParams, dt: float) -> np.ndarray:
    """One forward-Euler step of length dt (s): the controller's prediction, in numpy."""
    x = np.asarray(x, dtype=float)
    return x + dt * f_numpy(x, u, p)


def rk4_step_numpy(x: np.ndarray, u: np.ndarray, p: ModelParams, dt: float) -> np.ndarray:
    """One classical Runge-Kutta step of length dt (s) with u held: an accurate plant integrator."""
    x = np.asarray(x, dtype=float)
    k1 = f_numpy(x, u, p)
    k2 = f_numpy(x + 0.5 * dt * k1, u, p)
    k3 = f_numpy(x + 0.5 * dt * k2, u, p)
    k4 = f_numpy(x + dt * k3, u, p)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def f_casadi(p: ModelParams, disturbance: bool = False) -> casadi.Function:
    """Continuous-time dynamics as a CasADi Function "f": (x[8], u[3]) -> xdot[8] (SX inside).

    With ``disturbance``: "f_d": (x[8], u[3], d[3]) -> xdot[8], the thrust scaled by d[0] and
    the horizontal force d[1:3] added (module docstring's ND). Without, the paper's model as is.
    """
    x = casadi.SX.sym("x", NX)
    u = casadi.SX.sym("u", NU)
    d = casadi.SX.sym("d", ND)
    roll, pitch = x[6], x[7]
    thrust = u[0] * d[0] if disturbance else u[0]
    direction = casadi.vertcat(
        casadi.cos(roll) * casadi.sin(pitch),
        -casadi.sin(roll),
        casadi.cos(roll) * casadi.cos(pitch),
    )
    drag = casadi.DM([p.drag_x, p.drag_y, p.drag_z])
    v_dot = thrust * direction - casadi.DM([0.0, 0.0, p.g]) - drag * x[3:6]
    if disturbance:
        v_dot = v_dot + casadi.vertcat(d[1], d[2], 0.0)
    roll_dot = (p.k_roll * u[1] - roll) / p.tau_roll_s
    pitch_dot = (p.k_pitch * u[2] - pitch) / p.tau_pitch_s
    xdot = casadi.vertcat(x[3:6], v_dot, roll_dot, pitch_dot)
    if disturbance:
        return casadi.Function("f_d", [x, u, d], [xdot], ["x", "u", "d"], ["xdot"])
    return casadi.Function("f", [x, u], [xdot], ["x", "u"], ["xdot"])


def euler_step_casadi(p: ModelParams, dt: float, disturbance: bool = False) -> casadi.Function:
    """Forward-Euler discretisation "F": (x[8], u[3]) -> x+[8], the MPC's prediction model
    (with ``disturbance``: (x[8], u[3], d[3]) -> x+[8], see ``f_casadi``)."""
    f = f_casadi(p, disturbance)
    x = casadi.SX.sym("x", NX)
    u = casadi.SX.sym("u", NU)
    if disturbance:
        d = casadi.SX.sym("d", ND)
        return casadi.Function("F_d", [x, u, d], [x + dt * f(x, u, d)], ["x", "u", "d"], ["x_next"])
    return casadi.Function("F", [x, u], [x + dt * f(x, u)], ["x", "u"], ["x_next"])


def linearise_hover(p: ModelParams) -> tuple[np.ndarray, np.ndarray]:
    """Continuous Jacobians (A 8x8, B 8x3) of f at hover (x = 0, u = [g, 0, 0]).

    Computed by CasADi's algorithmic differentiation of ``f_casadi``; the tests check them against
    finite differences of the numpy model.
    """
    f = f_casadi(p)
    x = casadi.SX.sym("x", NX)
    u = casadi.SX.sym("u", NU)
    jac = casadi.Function(
        "hover_jacobians", [x, u], [casadi.jacobian(f(x, u), x), casadi.jacobian(f(x, u), u)]
    )
    a, b = jac(np.zeros(NX), p.hover_input())
    return np.array(a), np.array(b)
