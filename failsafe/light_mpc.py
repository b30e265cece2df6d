"""An onboard light MPC: the alternative to the cascade for RIDE_THROUGH and HOLD, sized for what
a flight controller can afford (a solve at `rate_hz`, a short horizon, a tiny QP).

Model, per NED axis and decoupled: position, velocity and the acceleration the vehicle is
producing, which follows the commanded acceleration with the attitude loop's lag `tau_s`
(x = [p, v, a], a' = (u - a) / tau, exact discretisation at 1 / rate_hz). The QP, condensed
over the inputs of the horizon:

    min  sum_k q_pos |p_k - p_ref,k|^2 + q_vel |v_k - v_ref,k|^2
             + r_acc |u_k - a_ff,k|^2 + r_dacc |u_k - u_k-1|^2
    s.t. horizontal |u| per axis within the tilt limit, vertical within the thrust limits

solved by CasADi's own active-set QP solver (qrqp: no library banner, nothing to install). Its
Hessian is constant (an LTI model): built once. The first input is held until the next solve and
turned into attitude and thrust by the cascade's own `attitude_for_accel`, which also applies
the exact tilt and thrust limits. The reference comes from the caller: the edge's plan
(RIDE_THROUGH) or the hold point at rest (HOLD). Needs nothing of the edge: it runs in the
vehicle process, on the vehicle's own state.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import casadi
import numpy as np

from configs.loader import check_finite, check_range
from failsafe.hold_controller import HoldParams, attitude_for_accel

# A reference at time t: (position, velocity, acceleration fed forward), NED, each (3,).
Reference = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class LightMpcParams:
    rate_hz: float = 20.0  # solves per second; the prediction step is 1 / rate_hz
    horizon: int = 12  # prediction steps (0.6 s at 20 Hz)
    tau_s: float = 0.12  # lag of the produced acceleration behind the command (attitude loop)
    q_pos: float = 40.0  # 1/m^2
    q_vel: float = 6.0  # s^2/m^2
    r_acc: float = 0.5  # s^4/m^2, on the input's departure from the feed-forward
    r_dacc: float = 2.0  # s^4/m^2, on the input's change per step

    def __post_init__(self) -> None:
        check_finite(self)
        check_range("rate_hz", self.rate_hz, 5.0, 100.0, "Hz")
        check_range("horizon", self.horizon, 2, 50)
        check_range("tau_s", self.tau_s, 0.01, 1.0, "s")
        for name in ("q_pos", "q_vel", "r_acc", "r_dacc"):
            check_range(name, getattr(self, name), 0.0, 1e4)
        if not self.r_acc + self.r_dacc > 0.0:
            raise ValueError("r_acc + r_dacc must be > 0 (the QP needs a weight on the input)")


def _axis_model(dt: float, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of [p, v, a], a' = (u - a) / tau, over dt."""
    a_c = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / tau]])
    b_c = np.array([[0.0], [0.0], [1.0 / tau]])
    m = np.zeros((4, 4))
    m[:3, :3], m[:3, 3:] = a_c * dt, b_c * dt
    # exp(m): its series on m scaled below norm 1/2, then squared back (scaling and squaring).
    squarings = max(0, math.ceil(math.log2(np.abs(m).sum(axis=1).max() + 1e-12)) + 1)
    ms = m / 2.0**squarings
    e, term = np.eye(4), np.eye(4)
    for k in range(1, 20):
        term = term @ ms / k
        e = e + term
    for _ in range(squarings):
        e = e @ e
    return e[:3, :3], e[:3, 3]


def _bounds(hold: HoldParams, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Box limits on the inputs over the horizon: horizontal within the tilt limit (per axis,
    so that both at once fit), vertical within the thrust limits at the hover thrust."""
    g = hold.gravity_mps2
    xy = g * math.tan(hold.max_tilt_rad) / math.sqrt(2.0)
    t_max = hold.max_thrust_norm / hold.hover_thrust * g
    t_min = hold.min_thrust_norm / hold.hover_thrust * g
    lo, hi = np.array([-xy, -xy, g - t_max]), np.array([xy, xy, g - t_min])
    return np.repeat(lo, n), np.repeat(hi, n)


class LightMpc:
    """The onboard light MPC with its memory (the input held, when the next solve is due)."""

    def __init__(self, params: LightMpcParams) -> None:
        self.params = params
        n, dt = params.horizon, 1.0 / params.rate_hz
        self.dt_s = dt
        a, b = _axis_model(dt, params.tau_s)
        # Condensed prediction, one axis: [p_k, v_k] for k = 1..n from x0 and u_0..u_n-1.
        self._sx = np.zeros((2 * n, 3))
        self._su = np.zeros((2 * n, n))
        ak = np.eye(3)
        powers = [np.eye(3)]
        for _ in range(n):
            ak = a @ ak
            powers.append(ak)
        for k in range(1, n + 1):
            self._sx[2 * (k - 1) : 2 * k] = powers[k][:2]
            for j in range(k):
                self._su[2 * (k - 1) : 2 * k, j] = (powers[k - 1 - j] @ b)[:2]
        self._q = np.tile([params.q_pos, params.q_vel], n)
        d = np.eye(n) - np.eye(n, k=-1)  # u_k - u_k-1
        h_axis = (
            self._su.T @ (self._q[:, None] * self._su)
            + params.r_acc * np.eye(n)
            + params.r_dacc * d.T @ d
        )
        self._h_axis = h_axis
        h = np.kron(np.eye(3), h_axis)
        self._h_dm = casadi.DM(h)
        self._solver = casadi.conic(
            "light_mpc",
            "qrqp",
            {"h": casadi.DM(h).sparsity(), "a": casadi.Sparsity(0, 3 * n)},
            {
                "print_iter": False,
                "print_header": False,
                "print_info": False,
                "error_on_fail": False,
            },
        )
        self.u_held = np.zeros(3)  # the acceleration command in force (NED, m/s^2)
        self._next_s: float | None = None  # vehicle time the next solve is due
        self.solves = 0
        self.failures = 0

    def reset(self, accel_now_ned: np.ndarray) -> None:
        """A fresh start (entering a mode it flies): solve now, from what the vehicle does."""
        self.u_held = np.asarray(accel_now_ned, dtype=float).copy()
        self._next_s = None

    def command(
        self,
        t_s: float,
        p_ned: np.ndarray,
        v_ned: np.ndarray,
        accel_now_ned: np.ndarray,
        yaw_rad: float,
        reference: Reference,
        hold: HoldParams,
    ) -> tuple[np.ndarray, float]:
        """(q_cmd, thrust_norm) at vehicle time t_s: a solve when one is due, else the held
        input. `accel_now_ned`: the acceleration the vehicle produces now, gravity left out;
        `hold`: the cascade's limits and the hover thrust the vehicle believes in now."""
        if self._next_s is None or t_s >= self._next_s - 1e-9:
            self._next_s = t_s + self.dt_s
            self.u_held = self._solve(t_s, p_ned, v_ned, accel_now_ned, reference, hold)
        return attitude_for_accel(self.u_held, yaw_rad, hold)

    def _solve(
        self,
        t_s: float,
        p_ned: np.ndarray,
        v_ned: np.ndarray,
        accel_now_ned: np.ndarray,
        reference: Reference,
        hold: HoldParams,
    ) -> np.ndarray:
        pr = self.params
        n = pr.horizon
        lbx, ubx = _bounds(hold, n)
        refs = [reference(t_s + k * self.dt_s) for k in range(n + 1)]
        g = np.zeros(3 * n)
        for ax in range(3):
            x0 = np.array([p_ned[ax], v_ned[ax], accel_now_ned[ax]])
            target = np.ravel([[r[0][ax], r[1][ax]] for r in refs[1:]])
            ff = np.array([r[2][ax] for r in refs[:n]])
            dev = self._sx @ x0 - target
            gx = self._su.T @ (self._q * dev) - pr.r_acc * ff
            gx[0] -= pr.r_dacc * self.u_held[ax]  # the change from the input in force
            g[ax * n : (ax + 1) * n] = gx
        self.solves += 1
        try:
            sol = self._solver(h=self._h_dm, g=g, lbx=lbx, ubx=ubx)
            u = np.asarray(sol["x"]).ravel()
        except RuntimeError:
            u = np.full(3 * n, np.nan)
        if not np.all(np.isfinite(u)):
            # Never expected for this convex QP; the unconstrained optimum, clipped, instead.
            self.failures += 1
            u = np.clip(
                np.concatenate(
                    [np.linalg.solve(self._h_axis, -g[ax * n : (ax + 1) * n]) for ax in range(3)]
                ),
                lbx,
                ubx,
            )
        return np.array([u[0], u[n], u[2 * n]])
