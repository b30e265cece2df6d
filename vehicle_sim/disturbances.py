"""Seeded wind gusts and sensor noise for the truth simulation (both off by default).

Randomness always comes from a ``numpy.random.Generator`` the caller creates from a seed, so a run
is reproducible from its seed alone. Each call draws the same number of standard normals whatever
the configuration (3 per wind step, 9 per noise sample): with sigma zero the draws are multiplied
by zero and the outputs are exactly the mean wind / exactly the clean measurement. Switching one
source on or off therefore never shifts the random stream seen by another source sharing the same
generator (use ``Generator.spawn`` to give each source its own stream if preferred).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from configs.loader import check_finite, check_range

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class WindConfig:
    """Mean wind plus first-order Gauss-Markov (Ornstein-Uhlenbeck) gusts per NED axis.

    An OU process is the first-order shaping filter of the Dryden spectrum: it gives gusts with a
    set variance and correlation time without a full turbulence model.
    """

    # Mean wind velocity in NED, m/s (the air's velocity, not where it comes from).
    mean_ned: Vec3 = (0.0, 0.0, 0.0)
    # Stationary standard deviation of the gust about the mean, m/s per axis. 0 = no gusts.
    sigma_mps: Vec3 = (0.0, 0.0, 0.0)
    # Gust correlation time, s (Dryden L/V for low-altitude, low-speed flight is ~1-5 s).
    time_constant_s: float = 2.0

    def __post_init__(self) -> None:
        """Gusts need a positive correlation time and non-negative sigmas; a NaN wind froze
        the physics on the ground (every step discarded)."""
        check_finite(self)
        check_range("time_constant_s", self.time_constant_s, 0.01, 3600.0, "s")
        if len(self.mean_ned) != 3 or len(self.sigma_mps) != 3:
            raise ValueError("mean_ned and sigma_mps need three components")
        for i in range(3):
            check_range(f"mean_ned[{i}]", self.mean_ned[i], -50.0, 50.0, "m/s")
            check_range(f"sigma_mps[{i}]", self.sigma_mps[i], 0.0, 20.0, "m/s")
        object.__setattr__(self, "mean_ned", tuple(float(v) for v in self.mean_ned))
        object.__setattr__(self, "sigma_mps", tuple(float(v) for v in self.sigma_mps))


def wind_gust_step(
    gust_ned: np.ndarray, config: WindConfig, dt: float, rng: np.random.Generator
) -> np.ndarray:
    """Advance the gust (deviation from the mean) by ``dt`` with the exact OU discretisation.

    g' = g exp(-dt/T) + sigma sqrt(1 - exp(-2 dt/T)) n, n ~ N(0, I): exact for any dt, so the
    gust statistics do not depend on the physics rate. Consumes 3 normals. Pure given ``rng``.
    """
    if not dt > 0.0:
        raise ValueError("dt must be > 0")
    phi = math.exp(-dt / config.time_constant_s)
    scale = np.asarray(config.sigma_mps) * math.sqrt(1.0 - phi * phi)
    # + 0.0 turns a -0.0 (a negative draw times zero sigma) into +0.0.
    return np.asarray(gust_ned, dtype=float) * phi + scale * rng.standard_normal(3) + 0.0


class WindModel:
    """Stateful convenience wrapper: mean wind + OU gust, advanced once per physics step.

    The gust starts at zero (calm start) rather than drawn from the stationary distribution, so a
    run begins from the mean wind deterministically.
    """

    def __init__(self, config: WindConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._rng = rng
        self._gust = np.zeros(3)
        self._mean = np.asarray(config.mean_ned, dtype=float)
        self._calm = not any(config.sigma_mps)

    @property
    def wind_ned(self) -> np.ndarray:
        """Current wind velocity in NED, m/s."""
        return self._mean + self._gust

    @property
    def calm(self) -> bool:
        """No gusts: the wind is the mean, always (and `step` draws nothing)."""
        return self._calm

    def step(self, dt: float) -> np.ndarray:
        """Advance by ``dt`` and return the new wind velocity in NED, m/s.

        With no gusts configured nothing is drawn: give each random source its own generator
        (``Generator.spawn``), so that switching one off cannot shift another's stream.
        """
        if self._calm:
            return self._mean
        self._gust = wind_gust_step(self._gust, self.config, dt, self._rng)
        return self.wind_ned


@dataclass(frozen=True)
class SensorNoiseConfig:
    """White measurement noise added to the vehicle's reported state (what telemetry carries).

    Defaults are zero (off). Plausible EKF-output values for a GPS quadrotor: 0.05-0.3 m,
    0.02-0.1 m/s, 0.002-0.01 rad.
    """

    # Position noise standard deviation per NED axis, m.
    pos_std_m: float = 0.0
    # Velocity noise standard deviation per NED axis, m/s.
    vel_std_mps: float = 0.0
    # Attitude noise standard deviation per body axis (small rotation vector), rad.
    att_std_rad: float = 0.0

    def __post_init__(self) -> None:
        """Standard deviations cannot be negative (nor NaN: it would poison every state)."""
        check_range("pos_std_m", self.pos_std_m, 0.0, 10.0, "m")
        check_range("vel_std_mps", self.vel_std_mps, 0.0, 10.0, "m/s")
        check_range("att_std_rad", self.att_std_rad, 0.0, 1.0, "rad")


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a (x) b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


class SensorNoise:
    """Corrupts (p_ned, v_ned, q) with white noise from a seeded generator. Consumes 9 normals."""

    def __init__(self, config: SensorNoiseConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._rng = rng

    def sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dp m, dv m/s, dtheta rad) noise draws; exact zeros when the config is off."""
        n = self._rng.standard_normal(9)
        c = self.config
        return (
            n[0:3] * c.pos_std_m + 0.0,
            n[3:6] * c.vel_std_mps + 0.0,
            n[6:9] * c.att_std_rad + 0.0,
        )

    def apply(
        self, p_ned: np.ndarray, v_ned: np.ndarray, q: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Noisy copies of the inputs; the attitude noise is a small body-frame rotation.

        With the config off the outputs equal the inputs exactly (the rotation is skipped rather
        than multiplying by an identity quaternion, which could round).
        """
        dp, dv, dth = self.sample()
        p_out = np.asarray(p_ned, dtype=float) + dp
        v_out = np.asarray(v_ned, dtype=float) + dv
        q_in = np.asarray(q, dtype=float)
        if self.config.att_std_rad == 0.0:
            return p_out, v_out, q_in.copy()
        angle = float(np.linalg.norm(dth))
        if angle > 0.0:
            dq = np.concatenate([[math.cos(angle / 2)], dth / angle * math.sin(angle / 2)])
        else:
            dq = np.array([1.0, 0.0, 0.0, 0.0])
        q_out = _quat_mul(q_in, dq)
        return p_out, v_out, q_out / np.linalg.norm(q_out)
