"""Onboard failsafe: position hold and land, from the vehicle's own NED state. Pure functions.

When the edge link drops, the vehicle must keep itself safe without the NMPC. This is a light
PX4-style cascade that needs no model beyond hover thrust (the vehicle's own estimate of it):

    position error --P--> velocity setpoint (clipped) --P + gravity--> acceleration setpoint
    (tilt limited) --> (q_cmd, thrust_norm) at a held yaw.

Everything is NED (z down) and the output is exactly what SET_ATTITUDE_TARGET carries, so the
same truth model flies it. The loops are proportional only: the vehicle knows its hover thrust,
so at rest without wind there is no steady-state error; a steady wind leaves a small offset
(wind * drag / (kp_pos * kp_vel)), acceptable for a failsafe and free of integrator wind-up.
Stateless, so landing detection is by height above the known ground (z = ground_z_ned).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from configs.loader import check_finite
from geometry.rotation import GRAVITY_MPS2, euler_to_quat


@dataclass(frozen=True)
class HoldParams:
    """Gains and limits of the failsafe cascade (SI units unless the name says otherwise).

    Default closed loops (ignoring the ~0.12 s attitude and 0.03 s thrust lags):
    horizontal s^2 + 3 s + 3 (wn 1.7 rad/s, zeta 0.87), vertical s^2 + 4 s + 6 (wn 2.4 rad/s,
    zeta 0.82): well damped and slow enough that the lags do not matter.
    """

    # Position P gain, horizontal, 1/s (velocity setpoint per metre of error).
    kp_pos_xy_per_s: float = 1.0
    # Position P gain, vertical, 1/s. Stiffer than horizontal: altitude is the safety-critical axis.
    kp_pos_z_per_s: float = 1.5
    # Velocity P gain, horizontal, 1/s (acceleration per m/s of velocity error).
    kp_vel_xy_per_s: float = 3.0
    # Velocity P gain, vertical, 1/s.
    kp_vel_z_per_s: float = 4.0
    # Horizontal speed limit of the velocity setpoint, m/s (gentle: this is a failsafe).
    max_speed_xy_mps: float = 2.0
    # Vertical speed limit of the velocity setpoint (up and down), m/s.
    max_speed_z_mps: float = 1.0
    # Largest tilt of the thrust vector from vertical, rad (PX4 MPC_TILTMAX_AIR is 45 deg; a
    # failsafe stays well below it so that altitude keeps priority).
    max_tilt_rad: float = math.radians(25.0)
    # Normalised thrust that hovers this vehicle, as the vehicle believes it (PX4's
    # MPC_THR_HOVER): the onboard estimate starts here and learns the truth in flight
    # (``hover_estimate_step``); the hold flies with the estimate.
    hover_thrust: float = 0.5
    # Thrust limits in flight, normalised. The floor keeps the motors spinning for attitude
    # authority; the ceiling leaves headroom for the attitude loop.
    min_thrust_norm: float = 0.1
    max_thrust_norm: float = 0.9
    # Thrust once landed (motors to idle / off), normalised.
    landed_thrust_norm: float = 0.0
    # Land mode: descent speed, m/s, and the slower final approach below land_slow_height_m.
    # Between the two the speed ramps down at land_ramp_per_s (m/s per m of height), so the
    # velocity loop can follow it and the vehicle really is at the slow speed below that height.
    land_speed_mps: float = 0.5
    land_slow_speed_mps: float = 0.2
    land_slow_height_m: float = 0.3
    land_ramp_per_s: float = 1.0
    # Landed = within this height of the ground (the truth model clamps to the ground exactly,
    # so a small value suffices), m, AND vertical speed below land_detect_speed_mps (so the
    # thrust is not cut while still descending: touchdown happens at the slow descent speed).
    land_detect_height_m: float = 0.02
    land_detect_speed_mps: float = 0.1
    # Gravity, m/s^2.
    gravity_mps2: float = GRAVITY_MPS2

    def __post_init__(self) -> None:
        """Reject gains and limits that would make the cascade meaningless."""
        check_finite(self)  # `not x > 0` below lets inf through
        positive = (
            "kp_pos_xy_per_s",
            "kp_pos_z_per_s",
            "kp_vel_xy_per_s",
            "kp_vel_z_per_s",
            "max_speed_xy_mps",
            "max_speed_z_mps",
            "land_speed_mps",
            "land_slow_speed_mps",
            "land_ramp_per_s",
            "land_detect_speed_mps",
            "land_slow_height_m",
            "land_detect_height_m",
            "gravity_mps2",
        )
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0")
        if not 0.0 < self.max_tilt_rad < math.pi / 2:
            raise ValueError("max_tilt_rad must be in (0, pi/2)")
        if not 0.0 < self.hover_thrust < 1.0:
            raise ValueError("hover_thrust must be in (0, 1)")
        if not 0.0 <= self.min_thrust_norm < self.hover_thrust < self.max_thrust_norm <= 1.0:
            raise ValueError("need 0 <= min_thrust_norm < hover_thrust < max_thrust_norm <= 1")
        if not 0.0 <= self.landed_thrust_norm <= self.min_thrust_norm:
            raise ValueError("landed_thrust_norm must be in [0, min_thrust_norm]")
        if self.land_slow_speed_mps > self.land_speed_mps:
            raise ValueError("land_slow_speed_mps must not exceed land_speed_mps")
        if self.land_speed_mps > self.max_speed_z_mps:
            raise ValueError("land_speed_mps must not exceed max_speed_z_mps")


def _thrust_vector(accel_sp_ned: Sequence[float], params: HoldParams) -> tuple[float, float, float]:
    """Specific force the rotors must produce (NED, m/s^2) for an acceleration setpoint.

    f = a_sp - [0, 0, g], then limited to what a quadrotor can do: never less upward thrust than
    the minimum thrust gives (it cannot push itself down), and tilted at most ``max_tilt_rad``
    from vertical by scaling the horizontal part (altitude has priority).
    """
    g = params.gravity_mps2
    fx, fy, fz = (float(v) for v in accel_sp_ned)
    fz = min(fz - g, -params.min_thrust_norm * g / params.hover_thrust)
    f_h = math.hypot(fx, fy)
    f_h_max = -fz * math.tan(params.max_tilt_rad)
    if f_h > f_h_max:
        fx, fy = fx * f_h_max / f_h, fy * f_h_max / f_h
    return fx, fy, fz


def thrust_norm_for_accel(accel_sp_ned: Sequence[float], params: HoldParams) -> float:
    """Normalised thrust for a desired NED acceleration (gravity is added here).

    Thrust is linear in the command (frames.py), so thrust_norm = |f| * hover_thrust / g with f
    the limited specific force (see ``_thrust_vector``), clipped to the in-flight limits.
    """
    fx, fy, fz = _thrust_vector(accel_sp_ned, params)
    t = math.sqrt(fx * fx + fy * fy + fz * fz) * params.hover_thrust / params.gravity_mps2
    return min(params.max_thrust_norm, max(params.min_thrust_norm, t))


def attitude_for_accel(
    accel_sp_ned: Sequence[float], yaw_rad: float, params: HoldParams
) -> tuple[np.ndarray, float]:
    """(q_cmd body FRD -> NED, thrust_norm) that produce ``accel_sp_ned`` at heading ``yaw_rad``.

    The body z (down) axis is aligned with -f (the limited specific force); roll and pitch then
    follow from f expressed in the heading frame (ZYX Euler), so yaw is exactly ``yaw_rad``.
    """
    fx, fy, fz = _thrust_vector(accel_sp_ned, params)
    # b3 = -f / |f| rotated into the heading frame, b3' = Rz(-yaw) b3, which for ZYX Euler is
    # Ry(pitch) Rx(roll) e3 = [sin(p) cos(r), -sin(r), cos(p) cos(r)] (up to the norm).
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    bx, by, bz = -(cy * fx + sy * fy), -(-sy * fx + cy * fy), -fz
    roll = math.atan2(-by, math.hypot(bx, bz))
    pitch = math.atan2(bx, bz)
    thrust = thrust_norm_for_accel((fx, fy, fz + params.gravity_mps2), params)
    return euler_to_quat(roll, pitch, yaw_rad), thrust


def _clip_norm(x: float, y: float, limit: float) -> tuple[float, float]:
    """Scale a 2-vector down to at most ``limit`` keeping its direction."""
    n = math.hypot(x, y)
    if n > limit:
        return x * limit / n, y * limit / n
    return x, y


def _velocity_to_command(
    v_sp: tuple[float, float, float], state_v_ned: Sequence[float], yaw: float, params: HoldParams
) -> tuple[np.ndarray, float]:
    """Velocity setpoint -> acceleration setpoint (P) -> attitude target."""
    vx, vy, vz = (float(v) for v in state_v_ned)
    ax = params.kp_vel_xy_per_s * (v_sp[0] - vx)
    ay = params.kp_vel_xy_per_s * (v_sp[1] - vy)
    az = params.kp_vel_z_per_s * (v_sp[2] - vz)
    return attitude_for_accel((ax, ay, az), yaw, params)


def hold_command(
    state_p_ned: Sequence[float],
    state_v_ned: Sequence[float],
    yaw: float,
    hold_pos_ned: Sequence[float],
    params: HoldParams,
) -> tuple[np.ndarray, float]:
    """Position hold at ``hold_pos_ned`` keeping heading ``yaw`` (rad): (q_cmd, thrust_norm)."""
    v_sp = _position_correction(state_p_ned, hold_pos_ned, params)
    return _velocity_to_command(v_sp, state_v_ned, yaw, params)


def _position_correction(
    state_p_ned: Sequence[float], target_p_ned: Sequence[float], params: HoldParams
) -> tuple[float, float, float]:
    """The position loop: a velocity towards the target, within the speed limits."""
    px, py, pz = (float(v) for v in state_p_ned)
    tx, ty, tz = (float(v) for v in target_p_ned)
    cx, cy = _clip_norm(
        params.kp_pos_xy_per_s * (tx - px),
        params.kp_pos_xy_per_s * (ty - py),
        params.max_speed_xy_mps,
    )
    lim_z = params.max_speed_z_mps
    cz = min(lim_z, max(-lim_z, params.kp_pos_z_per_s * (tz - pz)))
    return cx, cy, cz


def track_command(
    state_p_ned: Sequence[float],
    state_v_ned: Sequence[float],
    yaw: float,
    ref_p_ned: Sequence[float],
    ref_v_ned: Sequence[float],
    ff_accel_ned: Sequence[float],
    params: HoldParams,
) -> tuple[np.ndarray, float]:
    """Fly along a moving reference (the edge's plan): its acceleration fed forward, the same
    position and velocity loops correcting towards its position and velocity. The correction
    (not the reference's own speed) is what the speed limits clip."""
    cx, cy, cz = _position_correction(state_p_ned, ref_p_ned, params)
    rvx, rvy, rvz = (float(v) for v in ref_v_ned)
    vx, vy, vz = (float(v) for v in state_v_ned)
    fx, fy, fz = (float(v) for v in ff_accel_ned)
    ax = fx + params.kp_vel_xy_per_s * (rvx + cx - vx)
    ay = fy + params.kp_vel_xy_per_s * (rvy + cy - vy)
    az = fz + params.kp_vel_z_per_s * (rvz + cz - vz)
    return attitude_for_accel((ax, ay, az), yaw, params)


def land_descent_speed_mps(height_m: float, params: HoldParams) -> float:
    """Commanded descent speed at a height above ground: fast, a linear ramp, then slow.

    Slow below ``land_slow_height_m``; above it the speed grows by ``land_ramp_per_s`` per metre
    up to ``land_speed_mps`` (reached (fast - slow) / ramp metres higher, 0.6 m by default).
    """
    above = max(0.0, height_m - params.land_slow_height_m)
    ramp = params.land_slow_speed_mps + params.land_ramp_per_s * above
    return min(params.land_speed_mps, ramp)


def is_landed(height_m: float, v_down_mps: float, params: HoldParams) -> bool:
    """Stateless land detector: at the ground and not moving vertically."""
    return (
        height_m <= params.land_detect_height_m and abs(v_down_mps) <= params.land_detect_speed_mps
    )


def land_command(
    state_p_ned: Sequence[float],
    state_v_ned: Sequence[float],
    yaw: float,
    land_xy_ned: Sequence[float],
    params: HoldParams,
    ground_z_ned: float = 0.0,
) -> tuple[np.ndarray, float]:
    """Land at ``land_xy_ned`` (north, east): hold x, y and descend at a bounded rate.

    The descent is a velocity setpoint (never a position target below ground), so the vertical
    speed stays within ``land_speed_mps`` (``land_slow_speed_mps`` in the final approach). It
    keeps descending until the ground stops it; once within ``land_detect_height_m`` of the
    ground and (nearly) still vertically, the thrust goes to ``landed_thrust_norm`` and the
    attitude to level, so the vehicle settles on its legs.
    """
    px, py, pz = (float(v) for v in state_p_ned)
    height = ground_z_ned - pz
    if is_landed(height, float(state_v_ned[2]), params):
        return euler_to_quat(0.0, 0.0, yaw), params.landed_thrust_norm
    hx, hy = (float(v) for v in land_xy_ned[:2])
    vx_sp, vy_sp = _clip_norm(
        params.kp_pos_xy_per_s * (hx - px),
        params.kp_pos_xy_per_s * (hy - py),
        params.max_speed_xy_mps,
    )
    vz_sp = land_descent_speed_mps(height, params)
    return _velocity_to_command((vx_sp, vy_sp, vz_sp), state_v_ned, yaw, params)


# The vehicle's own hover-thrust estimate (PX4's mc_hover_thrust_estimator in spirit): sampled
# every HOVER_EST_EVERY physics steps from the vertical acceleration over the last window and
# the thrust the rotors delivered, low-passed with HOVER_EST_TAU_S. Its value is what the hold
# controller flies with (``HoldParams.hover_thrust`` is where it starts: MPC_THR_HOVER).
HOVER_EST_EVERY = 8
HOVER_EST_TAU_S = 1.5


def hover_estimate_step(
    belief: float,
    thrust_norm: float,
    tilt_cos: float,
    accel_up_mps2: float,
    dt_s: float,
    params: HoldParams,
) -> float:
    """The next hover-thrust estimate after a window of dt_s with mean delivered thrust
    ``thrust_norm``, the body z axis at ``tilt_cos`` from vertical and mean vertical (up)
    acceleration ``accel_up_mps2``. Unchanged where the sample says little (near free fall,
    steep tilt, idle rotors); kept strictly between the hold's thrust limits."""
    g = params.gravity_mps2
    lift = accel_up_mps2 + g
    if not (tilt_cos > 0.8 and thrust_norm > params.min_thrust_norm and lift > 0.3 * g):
        return belief
    observed = thrust_norm * tilt_cos * g / lift
    if not math.isfinite(observed):
        return belief
    new = belief + min(1.0, dt_s / HOVER_EST_TAU_S) * (observed - belief)
    lo, hi = params.min_thrust_norm + 0.01, params.max_thrust_norm - 0.01
    return min(hi, max(lo, new))


@dataclass
class HoverEstimate:
    """The vehicle's belief of its hover thrust and the last sample taken (tick k, v_down m/s,
    delivered thrust): `sample` every HOVER_EST_EVERY physics ticks, whoever integrated them."""

    belief: float
    last: tuple[int, float, float] | None = None

    def sample(
        self, k: int, v_down_mps: float, thrust_norm: float, tilt_cos: float, landed: bool,
        dt_step_s: float, params: HoldParams,
    ) -> None:  # fmt: skip
        prev, self.last = self.last, (k, v_down_mps, thrust_norm)
        if landed or prev is None or prev[0] != k - HOVER_EST_EVERY:
            return
        dt = HOVER_EST_EVERY * dt_step_s
        accel_up = -(v_down_mps - prev[1]) / dt
        mean_thrust = 0.5 * (thrust_norm + prev[2])
        self.belief = hover_estimate_step(self.belief, mean_thrust, tilt_cos, accel_up, dt, params)
