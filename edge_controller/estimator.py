"""Delay-compensating state estimator: hands the MPC the state at the moment its command acts.

The paper (Section III) notes that the edge MPC acts on x(k - d1), a state already d1 old when
it arrives, and that its command only takes effect at k + d2 + d_down. This module closes that
gap: it fuses the delayed, time-stamped full-state measurements with an extended Kalman filter
(filterpy's ``ExtendedKalmanFilter`` equations, compiled in ``edge_controller.kalman``,
equal to filterpy's within rounding) whose prediction is the paper's model integrated with RK4
through the commands the edge has already sent, and ``predict(t)`` then integrates the newest
posterior forward to the vehicle time ``t`` at which the next command is expected to apply.

Everything here is pure: no I/O and no clock reads. All times are on the VEHICLE clock, in
seconds (the caller maps edge times with ``clock_sync``). Measurements are full states in the
model frame (``edge_controller.model``: [px, py, pz, vx, vy, vz, roll, pitch], z-up).

Why an EKF and not a UKF: the measurement is the full state (H = I), so the update is linear
and exact in either filter; the only nonlinearity is in the prediction, and over one 20 ms
measurement interval the model's nonlinearity (sin/cos of tilt angles of a few tenths of a
radian, multiplied by thrust) is tiny, so linearising it loses nothing measurable. The UKF would
integrate 2n + 1 = 17 sigma points through RK4 per interval, about 17 times the cost, for no
gain in accuracy; the EKF integrates one trajectory and propagates the covariance with the
model's analytic Jacobian, which keeps add_measurement + predict a small part of a control
period (`python -m bench.micro`, row propagate, times the prediction).

Late and out-of-order measurements: every posterior is stored with its stamp. A measurement that
lands between stored ones rolls the filter back to the posterior just before it and re-fuses
the later measurements forward (with the buffered commands), so the result is exactly what
in-order fusion would have produced; nothing is counted twice. The chain of posteriors is a
pure function of the sorted set of accepted measurements and the command buffer, which is what
makes shuffled and in-order fusion agree to rounding (in fact bit for bit).

Disturbance states (edge_controller/disturbance.py): with a ``DisturbanceConfig`` the filter's
state is [x (8), d (3)], d a random walk the prediction holds constant, observed through the
8 measured states (H = [I 0]); ``disturbance()`` is the newest posterior's d. Without one, the
filter is the 8-state one above, unchanged.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from edge_controller import kalman
from edge_controller.disturbance import DisturbanceConfig
from edge_controller.estimator_settings import EstimatorConfig, EstimatorCounters
from edge_controller.model import D_NOMINAL, NU, NX, ModelParams
from edge_controller.propagation import Propagator

# Two stamps closer than this are the same measurement (MAVLink stamps are 1 ms or 1 us).
_STAMP_TOL_S = 1e-6


class DelayedStateEstimator:
    """Fuses delayed full-state measurements and predicts the state when a command will act.

    Typical use per control tick (vehicle-clock times):

        est.add_measurement(t_stamp, z)        # whenever a state arrives, in any order
        x0 = est.predict(t_apply_next)         # the state the next command will act on
        u = mpc.solve(x0, ...)
        est.add_command(t_apply_next, u)       # the command, from when it takes effect

    ``predict`` raises RuntimeError before the first measurement (see ``ready``).
    """

    def __init__(
        self,
        model: ModelParams,
        cfg: EstimatorConfig,
        disturbance: DisturbanceConfig | None = None,
    ) -> None:
        self.model = model
        self.cfg = cfg
        self._hover = model.hover_input()
        self._r = np.diag(
            [cfg.pos_std_m**2] * 3 + [cfg.vel_std_mps**2] * 3 + [cfg.att_std_rad**2] * 2
        )
        # With disturbance states: the seed's (x, P) get them appended (`_seed`).
        self._dist = disturbance if disturbance is not None and disturbance.enabled else None
        if self._dist is None:
            self._prop = Propagator(model, cfg.accel_psd, cfg.att_psd)
            self._hx = _identity
        else:
            self._prop = Propagator(model, cfg.accel_psd, cfg.att_psd, self._dist.psd)
            self._hx = _measured
        self.nx = self._prop.nx
        self._eye_nx = np.eye(self.nx)
        self._update = kalman.FullStateUpdate(self.nx, self._r)
        self.reset()

    # ---------------------------------------------------------------- public API

    def reset(self) -> None:
        """Forget every measurement, posterior, command and counter (e.g. the vehicle rebooted,
        so its clock restarted): the estimator is as new."""
        self._mt: list[float] = []  # stamps of the accepted measurements, sorted
        self._mz: list[np.ndarray] = []  # the measurements
        self._px: list[np.ndarray] = []  # posterior state at each stamp
        self._pp: list[np.ndarray] = []  # posterior covariance at each stamp
        self._ct: list[float] = []  # command apply times, sorted
        self._cu: list[np.ndarray] = []  # the commands
        self._cmd_version = 0  # changes whenever the command buffer does
        self._gain_memo: tuple | None = None  # the last prior and gain: (key, result)
        self.counters = EstimatorCounters()

    @property
    def ready(self) -> bool:
        """True once a measurement has been accepted (predict and latest need one)."""
        return bool(self._mt)

    def add_command(self, t_apply_s: float, u: np.ndarray) -> None:
        """Buffer the input that takes effect on the vehicle from ``t_apply_s`` (vehicle clock).

        Inputs are piecewise constant between apply times, hover ``u_d`` before the first. A
        command at an apply time already buffered replaces it. One applying before the newest
        measurement (it should not: it was sent after that state was taken) is still placed
        correctly: the measurements after it are re-fused (counted in ``late_commands``).
        Non-finite commands are refused (counted in ``non_finite``) and never reach the state.
        """
        u = np.asarray(u, dtype=float)
        if u.shape != (NU,):
            raise ValueError(f"u must have shape ({NU},), got {u.shape}")
        t = float(t_apply_s)
        if not (math.isfinite(t) and np.isfinite(u).all()):
            self.counters.non_finite += 1
            return
        self._cmd_version += 1
        i = bisect.bisect_left(self._ct, t - _STAMP_TOL_S)
        if i < len(self._ct) and abs(self._ct[i] - t) <= _STAMP_TOL_S:
            self._cu[i] = u.copy()
        else:
            self._ct.insert(i, t)
            self._cu.insert(i, u.copy())
        # Bound the buffer when no measurement arrives (link loss): a measurement more than
        # history_s after the previous one restarts the filter, so inputs older than this are
        # no longer needed once the link is back.
        self._prune_commands(self._ct[-1] - 2.0 * self.cfg.history_s - self.cfg.max_predict_s)
        if self.cfg.enabled and self._mt and t < self._mt[-1]:
            self.counters.late_commands += 1
            # Posterior j integrated over [t_{j-1}, t_j], so the first one the input changes is
            # the first with t_j > t (never posterior 0: it is the seed measurement itself).
            j = max(1, bisect.bisect_right(self._mt, t))
            self._refit_from(j)

    def add_measurement(self, t_s: float, z: np.ndarray) -> bool:
        """Fuse a full-state measurement (model frame, 8 values) taken at vehicle time ``t_s``.

        Returns False, and counts why, if it is non-finite, too old (more than history_s before
        the newest accepted one) or a duplicate (that stamp already fused: a resend changes
        nothing). A measurement older than the newest but within history_s is fused in its
        place: the filter rolls back to the posterior before it and re-fuses the later ones.
        """
        z = np.asarray(z, dtype=float)
        if z.shape != (NX,):
            raise ValueError(f"z must have shape ({NX},), got {z.shape}")
        t = float(t_s)
        if not (math.isfinite(t) and np.isfinite(z).all()):
            self.counters.non_finite += 1
            return False
        mt = self._mt
        if mt and t < mt[-1] - self.cfg.history_s:
            self.counters.too_old += 1
            return False
        i = bisect.bisect_left(mt, t - _STAMP_TOL_S)
        if i < len(mt) and abs(mt[i] - t) <= _STAMP_TOL_S:
            self.counters.duplicates += 1
            return False
        if i < len(mt):
            self.counters.out_of_order += 1
        mt.insert(i, t)
        self._mz.insert(i, z.copy())
        self._px.insert(i, None)  # placeholders, computed by _refit_from
        self._pp.insert(i, None)
        self._refit_from(i)
        self.counters.fused += 1
        self._prune()
        return True

    def predict(self, t_s: float) -> np.ndarray:
        """The state expected at vehicle time ``t_s`` (e.g. when the next command will apply).

        Integrates the model from the newest posterior at or before ``t_s`` through the
        buffered commands (at most ``max_predict_s`` ahead of it; before the oldest stored
        posterior, that posterior). With ``enabled`` False: the newest raw measurement, as is.
        """
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        if not self._mt:
            raise RuntimeError("no measurement yet: predict() needs one (see ready)")
        if not self.cfg.enabled:
            return self._mz[-1].copy()
        j = bisect.bisect_right(self._mt, t) - 1
        if j < 0:
            return self._px[0][:NX].copy()
        t0 = self._mt[j]
        t1 = min(t, t0 + self.cfg.max_predict_s)
        x, _, _ = self._propagate(self._px[j], t0, t1, with_cov=False)
        return np.array(x[:NX])

    def disturbance(self) -> np.ndarray:
        """The newest posterior's d = [s, f_x, f_y] (nominal without the model or a state)."""
        known = self._dist is not None and self._mt
        return self._px[-1][NX:].copy() if known else np.array(D_NOMINAL)

    def latest(self) -> tuple[float, np.ndarray, np.ndarray]:
        """(t_s, x, P) of the newest posterior (copies). Disabled: the raw measurement and R."""
        if not self._mt:
            raise RuntimeError("no measurement yet: latest() needs one (see ready)")
        return self._mt[-1], self._px[-1].copy(), self._pp[-1].copy()

    # ---------------------------------------------------------------- internals

    def _refit_from(self, i: int) -> None:
        """Recompute posteriors i.. from posterior i-1 (the roll back and re-run)."""
        for j in range(i, len(self._mt)):
            self._px[j], self._pp[j] = self._fuse_at(j)

    def _fuse_at(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        z = self._mz[j]
        # The first measurement, or one after a gap longer than history_s (link loss), seeds
        # the state: a prior integrated open loop that long is worth nothing.
        if not self.cfg.enabled or j == 0 or self._mt[j] - self._mt[j - 1] > self.cfg.history_s:
            return self._seed(z, j)
        x_prior, gain, p_post = self._gain(
            self._px[j - 1], self._pp[j - 1], self._mt[j - 1], self._mt[j]
        )
        # filterpy's update of the state (EKF.update: x + dot(K, residual(z, Hx(x)))).
        return x_prior + np.dot(gain, np.subtract(z, self._hx(x_prior))), p_post.copy()

    def _seed(self, z: np.ndarray, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(x, P) seeded by measurement j alone; the disturbance states keep what the posterior
        before (a link loss) knew of them, or start from the prior."""
        if self._dist is None:
            return z.copy(), self._r.copy()
        known = j > 0 and self._px[j - 1] is not None
        return self._dist.seed(z, self._r, (self._px[j - 1], self._pp[j - 1]) if known else None)

    def prepare(self, t_next_s: float) -> None:
        """Everything of the next fusion that its measurement does not enter, done now while
        there is time: the newest posterior integrated to the expected stamp, the prior
        covariance, the gain and the posterior covariance. If the measurement comes with that
        stamp and no command has changed meanwhile, fusing it is one line (same numbers)."""
        if self.cfg.enabled and self._mt and t_next_s > self._mt[-1]:
            self._gain(self._px[-1], self._pp[-1], self._mt[-1], float(t_next_s))

    def _gain(
        self, x0: np.ndarray, p0: np.ndarray, t0: float, t1: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(prior state, Kalman gain, posterior covariance) of a measurement at t1 after the
        posterior (x0, p0) at t0, by filterpy's EKF equations (edge_controller/kalman.py):
        none of it depends on the measurement (H = [I 0]). The last one is remembered; its key
        holds all it depends on."""
        key = (t0, t1, self._cmd_version, x0.tobytes(), p0.tobytes())
        if self._gain_memo is not None and self._gain_memo[0] == key:
            return self._gain_memo[1]
        x_prior, phi, qd = self._propagate(x0, t0, t1, with_cov=True)
        gain, p_post = self._update(p0, phi, qd)
        out = (x_prior, gain, p_post)
        self._gain_memo = (key, out)
        return out

    def _propagate(
        self, x0: np.ndarray, t0: float, t1: float, with_cov: bool
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Integrate from (t0, x0) to t1 through the buffered piecewise-constant inputs.

        Each stretch between input changes is split into equal RK4 steps no longer than step_s
        (so the same interval is always integrated the same way). With ``with_cov``, also the
        interval's transition Jacobian Phi and accumulated discrete process noise Qd, such that
        P(t1) = Phi P(t0) Phi^T + Qd (edge_controller/propagation.py has the step).
        """
        pr = self._prop
        pr.x[:] = x0
        if with_cov:
            pr.phi[:] = self._eye_nx
            pr.qd[:] = 0.0
        if t1 > t0:
            ct, cu = self._ct, self._cu
            k = bisect.bisect_right(ct, t0) - 1
            u = cu[k] if k >= 0 else self._hover
            a = t0
            while a < t1:
                nxt = ct[k + 1] if k + 1 < len(ct) else math.inf
                b = min(nxt, t1)
                if b > a:
                    n = max(1, math.ceil((b - a) / self.cfg.step_s - 1e-9))
                    pr.u[:] = u
                    pr.h[0] = (b - a) / n
                    pr.advance(n, with_cov)
                a = b
                if b == nxt:
                    k += 1
                    u = cu[k]
        x = pr.x.copy()
        if not with_cov:
            return x, None, None
        return x, np.array(pr.phi, order="C"), np.array(pr.qd, order="C")

    def _prune(self) -> None:
        """Drop what no acceptable measurement can need: keep the newest posterior at or before
        (newest - history_s) as the anchor a late measurement rolls back to, and the inputs from
        the one in effect at the anchor (or at newest - history_s) on."""
        mt = self._mt
        a = bisect.bisect_right(mt, mt[-1] - self.cfg.history_s) - 1
        if a > 0:
            del mt[:a], self._mz[:a], self._px[:a], self._pp[:a]
        # Until the window is full, a measurement older than the oldest stored may still come
        # (and seed the chain): keep the inputs it would integrate through.
        self._prune_commands(min(mt[0], mt[-1] - self.cfg.history_s))

    def _prune_commands(self, t_keep: float) -> None:
        """Drop commands superseded before t_keep (the one in effect at t_keep stays)."""
        k = bisect.bisect_right(self._ct, t_keep) - 1
        if k > 0:
            del self._ct[:k], self._cu[:k]
            self._cmd_version += 1


def _identity(x: np.ndarray) -> np.ndarray:
    return x


def _measured(x: np.ndarray) -> np.ndarray:
    """The measured part of the augmented state: [x (8), d] -> x."""
    return x[:NX]
