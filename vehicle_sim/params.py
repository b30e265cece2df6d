"""Parameters of the truth (SITL-style) quadrotor model.

The truth model is deliberately richer than the controller's 8-state model: it has a full
quaternion attitude, body rates behind a cascaded attitude/rate loop, a thrust lag and ground
contact. Its defaults are chosen so that, seen through the controller's eyes, it behaves like the
paper's first-order attitude model with K = 1 and tau = 0.12 s, while the drag differs slightly
from whatever the controller assumes (a deliberate, realistic mismatch).

Attitude cascade and the first-order equivalent
------------------------------------------------
Per roll/pitch axis, for small angles, the onboard loop is

    omega_cmd = angle_err / tau_att_s,     omega_dot = (omega_cmd - omega) / tau_rate_s,

so angle/angle_cmd = 1 / (tau_att * tau_rate * s^2 + tau_att * s + 1). This is second order; its
poles are NOT 1/tau_att and 1/tau_rate, but the sum of its two time constants (the first moment of
its impulse response, i.e. the mean lag) is exactly tau_att, and its DC gain is exactly 1. A
least-squares first-order fit to a small step response (see tests/test_vehicle_dynamics.py) gives
K ~ 1 and a tau slightly above tau_att because the fit weights the S-shaped start;
``FIRST_ORDER_FIT_RATIO`` records the measured ratio, and ``VehicleParams.tau_model_s`` is the
first-order tau the controller should assume.

With the defaults (tau_att 0.114 s, tau_rate 0.023 s) the poles are at -12.2 and -31.3 rad/s
(time constants 0.082 s + 0.032 s = tau_att); the fit over 1 s of a 0.1 rad roll or pitch step
gives K = 1.012, tau = 0.1205 s. The guess tau_att + tau_rate (0.137 s) would be 14 % too slow.
The yaw axis has the same structure with tau_att_yaw_s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from configs.loader import check_finite, check_range
from geometry.rotation import GRAVITY_MPS2

# Lowest physics rate accepted: the fastest pole of the truth model (the rate loop, 1/tau_rate)
# must stay well inside RK4's stability region, and 200 Hz keeps dt/tau_rate <= 0.25 by default.
MIN_PHYSICS_RATE_HZ = 200.0
# Highest: the vehicle steps its physics in real time in Python; far above this it cannot keep
# up and falls behind for good (1e9 Hz hung it).
MAX_PHYSICS_RATE_HZ = 2000.0

# Measured ratio (least-squares first-order tau) / tau_att_s for 0.1 rad roll and pitch steps
# with tau_rate_s / tau_att_s ~ 0.2, fitted over 1.0 s at 400 Hz (tests/test_vehicle_dynamics.py):
# 1.054 at 0.110/0.022 s, 1.057 at 0.114/0.023 s (fitted K 1.011-1.012; the true DC gain is 1).
# The ratio depends on tau_rate/tau_att only, so keep that ratio when retuning.
FIRST_ORDER_FIT_RATIO = 1.057
# Where battery sag stops moving the hover thrust (above it the vehicle could not climb).
MIN_HOVER_THRUST, MAX_HOVER_THRUST = 0.05, 0.9


@dataclass(frozen=True)
class VehicleParams:
    """Everything the truth model needs. SI units unless the field name says otherwise."""

    # Integration rate (dt/tau_rate = 0.036). A command waits for the next physics step
    # (L_apply, half a step on average): at 1200 Hz that is below the loop's own latency, and
    # 1200 is a whole multiple of every control rate of the paper's tables and of 50 Hz
    # (lockstep needs one).
    physics_rate_hz: float = 1200.0
    # Normalised thrust command that hovers the vehicle (PX4's MPC_THR_HOVER default is 0.5).
    # Thrust is linear in the command: T = g * thrust_norm / hover_thrust (see frames.py).
    hover_thrust: float = 0.5
    # Roll/pitch attitude-loop time constant, s (PX4-style P gain MC_ROLL_P = 1/tau_att ~ 9).
    # 0.114 s makes the fitted first-order tau 0.1205 s (K 1.012), matching the controller's
    # model default tau = 0.12 s, K = 1 (sum-of-time-constants tau_att + tau_rate would
    # overestimate it: the mean lag of this cascade is tau_att alone).
    tau_att_s: float = 0.114
    # Yaw attitude-loop time constant, s. Yaw authority on a quadrotor comes from rotor drag
    # torque and is much weaker, hence slower (PX4 MC_YAW_P ~ 2.8 -> 0.36 s).
    tau_att_yaw_s: float = 0.35
    # Rate loop + airframe inertia as one first-order lag, s. A 20-25 ms closed-loop rate
    # bandwidth is typical of a 250-450 mm quadrotor; ~0.2 * tau_att keeps the cascade
    # well damped (real poles need tau_rate <= tau_att / 4).
    tau_rate_s: float = 0.023
    # Body-rate limits of the onboard attitude loop, rad/s (PX4 MC_ROLLRATE_MAX etc. 220 deg/s,
    # MC_YAWRATE_MAX 200 deg/s).
    max_rate_roll_pitch_rad_s: float = math.radians(220.0)
    max_rate_yaw_rad_s: float = math.radians(200.0)
    # Motor/ESC spin-up as a first-order lag on normalised thrust, s (~30 ms for small props).
    tau_thrust_s: float = 0.03
    # Linear drag A_x, A_y, A_z in 1/s (the paper's damping terms), applied to air-relative
    # velocity in NED. Vertical is higher (rotor inflow damping). The controller may assume
    # other values on purpose.
    drag_per_s: tuple[float, float, float] = (0.10, 0.10, 0.20)
    # Gravity, m/s^2; the same constant the bridge uses.
    gravity_mps2: float = GRAVITY_MPS2
    # Static gain of the roll/pitch response: the tilt the attitude loop settles to per radian
    # commanded (1 = it tracks the command; a vehicle that is not the model may not).
    attitude_gain: float = 1.0
    # Battery sag: the hover thrust drifts by this fraction of itself per second of sim time
    # (0.001 = +10 % over 100 s), as a sagging battery needs ever more command for the same
    # thrust. Capped at MAX_HOVER_THRUST.
    hover_thrust_drift_per_s: float = 0.0

    def __post_init__(self) -> None:
        """Reject configurations the integrator or the physics cannot honour."""
        check_finite(self)
        check_range(
            "physics_rate_hz", self.physics_rate_hz, MIN_PHYSICS_RATE_HZ, MAX_PHYSICS_RATE_HZ, "Hz"
        )
        if not 0.0 < self.hover_thrust < 1.0:
            raise ValueError(f"hover_thrust must be in (0, 1), got {self.hover_thrust}")
        for name in ("tau_att_s", "tau_att_yaw_s", "tau_rate_s", "tau_thrust_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not (self.max_rate_roll_pitch_rad_s > 0.0 and self.max_rate_yaw_rad_s > 0.0):
            raise ValueError("body-rate limits must be > 0")
        if len(self.drag_per_s) != 3 or any(not d >= 0.0 for d in self.drag_per_s):
            raise ValueError(f"drag_per_s must be three values >= 0, got {self.drag_per_s}")
        if not self.gravity_mps2 > 0.0:
            raise ValueError("gravity_mps2 must be > 0")
        check_range("attitude_gain", self.attitude_gain, 0.5, 1.5)
        check_range("hover_thrust_drift_per_s", self.hover_thrust_drift_per_s, -0.01, 0.01, "1/s")
        # Normalise to floats so a list passed in cannot make the frozen object mutable.
        object.__setattr__(self, "drag_per_s", tuple(float(d) for d in self.drag_per_s))

    def hover_thrust_at(self, t_s: float) -> float:
        """The normalised thrust that hovers the vehicle at sim time t_s (battery sag)."""
        if self.hover_thrust_drift_per_s == 0.0:
            return self.hover_thrust
        h = self.hover_thrust * (1.0 + self.hover_thrust_drift_per_s * max(0.0, t_s))
        return min(MAX_HOVER_THRUST, max(MIN_HOVER_THRUST, h))

    @property
    def dt_s(self) -> float:
        """Physics step, s."""
        return 1.0 / self.physics_rate_hz

    @property
    def tau_model_s(self) -> float:
        """First-order roll/pitch time constant equivalent to the cascade (K = 1), s."""
        return FIRST_ORDER_FIT_RATIO * self.tau_att_s

    @property
    def max_thrust_accel_mps2(self) -> float:
        """Mass-normalised thrust at full command, m/s^2."""
        return self.gravity_mps2 / self.hover_thrust
