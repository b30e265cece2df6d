"""Truth dynamics of the simulated quadrotor: pure functions, NED world, body FRD.

State (a plain float vector of ``STATE_DIM`` = 14, see the index constants below):
    p_ned (3) m, v_ned (3) m/s, q (4) body FRD -> NED as (w, x, y, z), omega_body (3) rad/s FRD,
    thrust_norm_actual (1) the normalised thrust the rotors currently deliver (0..1).
Command (what SET_ATTITUDE_TARGET carries): ``AttitudeCmd(q_cmd, thrust_norm)``.

Onboard loops modelled inside the derivative (they run faster than any link, so they are part of
the plant, not of the controller):
  * attitude: q_err = q^-1 (x) q_cmd, sign-fixed to w >= 0 (shortest way), rate command
    omega_cmd = 2 vec(q_err) / tau_att per body axis (yaw has its own slower tau), clipped to the
    body-rate limits;
  * rate loop + inertia: omega_dot = (omega_cmd - omega) / tau_rate. Gyroscopic coupling is left
    out: with a first-order closed rate loop it would be rejected by that loop anyway and it costs
    a cross product per evaluation;
  * thrust: thrust_dot = (clip(thrust_cmd, 0, 1) - thrust) / tau_thrust.
Translational: a = R(q) [0, 0, -T] + [0, 0, g] - diag(drag) (v - v_wind), T = g thrust / hover.
A vehicle that is not the model (VehicleParams): hover thrust drifting with sim time (battery
sag: ``consts(params, t_s)``, constant over a step), and an attitude gain that scales the
commanded tilt (``unpack_cmd``).

The derivative is written with plain Python floats: numpy's per-call overhead on 3- and 4-element
arrays would dominate a 400 Hz loop that shares the interpreter with networking (an RK4 step
takes four derivatives). `python -m bench.micro`, row period, times twenty Python steps.

Ground: the ground is the plane z_ned = 0 (positive z is below ground). ``step`` never returns a
state below it; see ``step_detailed`` for the contact rules.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from vehicle_sim.params import VehicleParams

# --- State layout -------------------------------------------------------------------------------
PX, PY, PZ = 0, 1, 2
VX, VY, VZ = 3, 4, 5
QW, QX, QY, QZ = 6, 7, 8, 9
WX, WY, WZ = 10, 11, 12
THRUST = 13
STATE_DIM = 14

POS = slice(PX, PZ + 1)
VEL = slice(VX, VZ + 1)
QUAT = slice(QW, QZ + 1)
OMEGA = slice(WX, WZ + 1)

_NO_WIND = (0.0, 0.0, 0.0)


class AttitudeCmd(NamedTuple):
    """An attitude target: quaternion body FRD -> NED (w, x, y, z) and normalised thrust 0..1."""

    q_cmd: Sequence[float]
    thrust_norm: float


class StepResult(NamedTuple):
    """One physics step with its contact information."""

    state: np.ndarray
    # On the ground with thrust not exceeding weight (the vehicle rests on its legs).
    landed: bool
    # Downward speed (m/s) at which the vehicle hit the ground during this step, else 0.0.
    touchdown_speed_mps: float


def make_state(
    p_ned: Sequence[float] = (0.0, 0.0, 0.0),
    v_ned: Sequence[float] = (0.0, 0.0, 0.0),
    q: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    omega_body: Sequence[float] = (0.0, 0.0, 0.0),
    thrust_norm: float = 0.0,
) -> np.ndarray:
    """Assemble a state vector (q is normalised) so callers never index by hand."""
    qa = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(qa))
    if not n > 0.0:
        raise ValueError("quaternion must be non-zero")
    return np.concatenate(
        [
            np.asarray(p_ned, dtype=float),
            np.asarray(v_ned, dtype=float),
            qa / n,
            np.asarray(omega_body, dtype=float),
            [float(thrust_norm)],
        ]
    )


def hover_state(
    params: VehicleParams, p_ned: Sequence[float] = (0.0, 0.0, -1.0), yaw_rad: float = 0.0
) -> np.ndarray:
    """At rest, level, heading ``yaw_rad``, rotors already delivering hover thrust."""
    return make_state(
        p_ned=p_ned,
        q=(math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)),
        thrust_norm=params.hover_thrust,
    )


def consts(params: VehicleParams, t_s: float = 0.0) -> tuple[float, ...]:
    """Per-step constants, so the four derivative evaluations skip attribute look-ups (the
    thrust per command is the one of the step starting at sim time t_s)."""
    ax, ay, az = params.drag_per_s
    return (
        2.0 / params.tau_att_s,
        2.0 / params.tau_att_yaw_s,
        1.0 / params.tau_rate_s,
        params.max_rate_roll_pitch_rad_s,
        params.max_rate_yaw_rad_s,
        1.0 / params.tau_thrust_s,
        params.gravity_mps2 / params.hover_thrust_at(t_s),
        params.gravity_mps2,
        ax,
        ay,
        az,
    )


class Ops(NamedTuple):
    """The few operations the model needs beyond arithmetic, so that one definition of it serves
    plain floats (the real-time loop) and CasADi symbols (the compiled lockstep integrator,
    vehicle_sim/period.py) and the two cannot drift apart."""

    fmin: Callable
    fmax: Callable
    flip: Callable  # -1 where the argument is negative, else 1
    sqrt: Callable


FLOAT_OPS = Ops(min, max, lambda v: -1.0 if v < 0.0 else 1.0, math.sqrt)


def _deriv(
    s: Sequence[float],
    qc: Sequence[float],
    thr_cmd: float,
    c: Sequence[float],
    wind: Sequence[float],
    ops: Ops = FLOAT_OPS,
) -> list[float]:
    """State derivative (qc unit, thr_cmd already clipped to 0..1)."""
    _px, _py, _pz, vx, vy, vz, w, x, y, z, p, q, r, thr = s
    k_rp, k_yaw, inv_tau_rate, max_rp, max_yaw, inv_tau_thr, t_per_thr, g, ax, ay, az = c
    cw, cx, cy, cz = qc
    fmin, fmax = ops.fmin, ops.fmax

    # Attitude error in the body frame, q_err = conj(q) (x) q_cmd, taken the short way round
    # (multiplying by +-1 is exact, so floats get the same bits as a branch would give).
    ew = w * cw + x * cx + y * cy + z * cz
    sign = ops.flip(ew)
    ex = sign * (w * cx - x * cw - y * cz + z * cy)
    ey = sign * (w * cy + x * cz - y * cw - z * cx)
    ez = sign * (w * cz - x * cy + y * cx - z * cw)
    p_cmd = fmin(max_rp, fmax(-max_rp, k_rp * ex))
    q_cmd = fmin(max_rp, fmax(-max_rp, k_rp * ey))
    r_cmd = fmin(max_yaw, fmax(-max_yaw, k_yaw * ez))

    # Body z axis in NED (third column of R(q)), robust to the slightly non-unit q of RK4 stages.
    inv_n2 = 1.0 / (w * w + x * x + y * y + z * z)
    t = thr * t_per_thr
    tn = t * inv_n2
    ax_ned = -2.0 * (x * z + w * y) * tn - ax * (vx - wind[0])
    ay_ned = -2.0 * (y * z - w * x) * tn - ay * (vy - wind[1])
    az_ned = -(w * w - x * x - y * y + z * z) * tn + g - az * (vz - wind[2])

    return [
        vx,
        vy,
        vz,
        ax_ned,
        ay_ned,
        az_ned,
        0.5 * (-x * p - y * q - z * r),
        0.5 * (w * p + y * r - z * q),
        0.5 * (w * q - x * r + z * p),
        0.5 * (w * r + x * q - y * p),
        (p_cmd - p) * inv_tau_rate,
        (q_cmd - q) * inv_tau_rate,
        (r_cmd - r) * inv_tau_rate,
        (thr_cmd - thr) * inv_tau_thr,
    ]


def unpack_cmd(
    cmd: AttitudeCmd | tuple, attitude_gain: float = 1.0
) -> tuple[tuple[float, float, float, float], float]:
    """Normalise the commanded quaternion and clip thrust to what the rotors can do; with an
    attitude gain other than 1, the tilt the attitude loop goes for is the commanded one times
    the gain (``scale_tilt``)."""
    q_cmd, thrust = cmd
    cw, cx, cy, cz = (float(v) for v in q_cmd)
    n = math.sqrt(cw * cw + cx * cx + cy * cy + cz * cz)
    if not n > 0.0:
        raise ValueError("q_cmd must be a non-zero quaternion")
    thrust = float(thrust)
    if not math.isfinite(thrust):
        raise ValueError("thrust_norm must be finite")
    q = (cw / n, cx / n, cy / n, cz / n)
    if attitude_gain != 1.0:
        q = scale_tilt(q, attitude_gain)
    return q, min(1.0, max(0.0, thrust))


def scale_tilt(q: Sequence[float], gain: float) -> tuple[float, float, float, float]:
    """The unit quaternion q with its tilt (the swing of body z away from vertical) scaled by
    ``gain`` and its heading (the twist about z) kept: q = swing (x) twist."""
    w, x, y, z = q
    tn = math.hypot(w, z)
    if tn < 1e-9:  # upside down: no heading to keep; leave it
        return (w, x, y, z)
    tw, tz = w / tn, z / tn  # twist (tw, 0, 0, tz); swing = q (x) conj(twist)
    sw = w * tw + z * tz
    sx = x * tw - y * tz
    sy = x * tz + y * tw
    half = math.atan2(math.hypot(sx, sy), sw)  # swing angle / 2 (its z part is zero)
    s_norm = math.hypot(sx, sy)
    if s_norm < 1e-15:
        return (w, x, y, z)
    k = math.sin(gain * half) / s_norm
    sw, sx, sy = math.cos(gain * half), sx * k, sy * k
    # swing (x) twist, both z-free / xy-free as above
    return (sw * tw, sx * tw + sy * tz, sy * tw - sx * tz, sw * tz)


def derivatives(
    state: np.ndarray,
    cmd: AttitudeCmd | tuple,
    params: VehicleParams,
    wind_ned: Sequence[float] = _NO_WIND,
) -> np.ndarray:
    """d(state)/dt in flight (no ground contact), for analysis, tests and external integrators."""
    s = np.asarray(state, dtype=float)
    if s.shape != (STATE_DIM,):
        raise ValueError(f"state must have shape ({STATE_DIM},), got {s.shape}")
    qc, thr = unpack_cmd(cmd, params.attitude_gain)
    wind = [float(v) for v in wind_ned]
    return np.array(_deriv(s.tolist(), qc, thr, consts(params), wind))


def _yaw_only(w: float, x: float, y: float, z: float) -> list[float]:
    """The level quaternion with the same heading (a landed vehicle sits level on its legs)."""
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]


def _rests_on_ground(thrust: float, c: tuple[float, ...], wind_z: float) -> bool:
    """Level and at rest on the ground: does the net vertical force push down (or balance)?"""
    t_per_thr, g, az = c[6], c[7], c[10]
    return g - thrust * t_per_thr + az * wind_z >= 0.0


def flight_step(
    s: Sequence[float],
    qc: Sequence[float],
    thr_cmd: float,
    c: Sequence[float],
    wind: Sequence[float],
    dt: float,
    ops: Ops = FLOAT_OPS,
) -> list:
    """One RK4 step of ``dt`` in the air (no ground contact), quaternion renormalised."""
    h = 0.5 * dt
    k1 = _deriv(s, qc, thr_cmd, c, wind, ops)
    k2 = _deriv([a + h * b for a, b in zip(s, k1, strict=True)], qc, thr_cmd, c, wind, ops)
    k3 = _deriv([a + h * b for a, b in zip(s, k2, strict=True)], qc, thr_cmd, c, wind, ops)
    k4 = _deriv([a + dt * b for a, b in zip(s, k3, strict=True)], qc, thr_cmd, c, wind, ops)
    d6 = dt / 6.0
    n = [
        a + d6 * (b1 + 2.0 * (b2 + b3) + b4)
        for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4, strict=True)
    ]
    qn = ops.sqrt(n[QW] * n[QW] + n[QX] * n[QX] + n[QY] * n[QY] + n[QZ] * n[QZ])
    n[QW], n[QX], n[QY], n[QZ] = n[QW] / qn, n[QX] / qn, n[QY] / qn, n[QZ] / qn
    return n


def step_detailed(
    state: np.ndarray,
    cmd: AttitudeCmd | tuple,
    params: VehicleParams,
    dt: float,
    wind_ned: Sequence[float] = _NO_WIND,
    t_s: float = 0.0,
) -> StepResult:
    """One RK4 step of ``dt`` seconds with ground contact, starting at sim time ``t_s``.

    Contact rules (the ground is z_ned = 0):
      * on the ground (z >= 0, not moving up) with thrust <= weight: the vehicle rests - z = 0,
        zero velocity and body rates, level attitude keeping its heading; only the thrust lag
        evolves (exactly, it is linear). ``landed=True``.
      * on the ground with thrust > weight: it lifts off (a normal flight step).
      * a flight step ending below ground: touchdown. The state is clamped as above and the
        downward speed just before the clamp is reported; ``landed`` then says whether the
        thrust still exceeds weight (if it does, the next step lifts off again).
    """
    s = np.asarray(state, dtype=float).tolist()
    if len(s) != STATE_DIM:
        raise ValueError(f"state must have {STATE_DIM} elements, got {len(s)}")
    if not dt > 0.0:
        raise ValueError(f"dt must be > 0, got {dt}")
    qc, thr_cmd = unpack_cmd(cmd, params.attitude_gain)
    c = consts(params, t_s)
    wind = wind_ned if wind_ned is _NO_WIND else [float(v) for v in wind_ned]

    if s[PZ] >= 0.0 and s[VZ] >= 0.0 and _rests_on_ground(s[THRUST], c, wind[2]):
        thr = thr_cmd + (s[THRUST] - thr_cmd) * math.exp(-dt * c[5])
        landed_state = [s[PX], s[PY], 0.0, 0.0, 0.0, 0.0]
        landed_state += _yaw_only(s[QW], s[QX], s[QY], s[QZ]) + [0.0, 0.0, 0.0, thr]
        return StepResult(np.array(landed_state), True, 0.0)

    n = flight_step(s, qc, thr_cmd, c, wind, dt)
    if n[PZ] > 0.0:
        touchdown_speed = max(0.0, n[VZ])
        n[PZ] = n[VX] = n[VY] = n[VZ] = 0.0
        n[QW : QZ + 1] = _yaw_only(n[QW], n[QX], n[QY], n[QZ])
        n[WX] = n[WY] = n[WZ] = 0.0
        return StepResult(np.array(n), _rests_on_ground(n[THRUST], c, wind[2]), touchdown_speed)
    return StepResult(np.array(n), False, 0.0)


def step(
    state: np.ndarray,
    cmd: AttitudeCmd | tuple,
    params: VehicleParams,
    dt: float,
    wind_ned: Sequence[float] = _NO_WIND,
    t_s: float = 0.0,
) -> tuple[np.ndarray, bool]:
    """One physics step from sim time t_s: (new_state, landed). Pure; the input state is not
    modified."""
    new_state, landed, _ = step_detailed(state, cmd, params, dt, wind_ned, t_s)
    return new_state, landed


def rollout(
    state: np.ndarray,
    cmd: AttitudeCmd | tuple,
    params: VehicleParams,
    duration_s: float,
    wind_ned: Sequence[float] = _NO_WIND,
) -> tuple[np.ndarray, np.ndarray]:
    """Hold one command for ``duration_s`` at the physics rate.

    Returns (states of shape (N + 1, STATE_DIM) including the initial state, landed flags (N + 1,))
    with N = round(duration_s * physics_rate_hz); the initial landed flag is False.
    """
    n_steps = int(round(duration_s * params.physics_rate_hz))
    dt = params.dt_s
    states = np.empty((n_steps + 1, STATE_DIM))
    landed = np.zeros(n_steps + 1, dtype=bool)
    states[0] = state
    s = np.asarray(state, dtype=float)
    for i in range(1, n_steps + 1):
        s, landed[i] = step(s, cmd, params, dt, wind_ned)
        states[i] = s
    return states, landed
