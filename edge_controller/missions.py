"""Mission references: take-off, hover, a trajectory, then land, as pure functions of mission time.

All positions are in the paper's model frame (x north, y west, z up, metres) and mission time
`t_mission_s` counts from the start of the take-off on the *vehicle's* clock, so that the edge
(while flying) and the report (afterwards, from the vehicle's log) evaluate the same reference.

Trajectories start at the hover point and ramp their speed in smoothly (`ramp_s`), so the
reference velocity is continuous: a step in the reference velocity would be tracking error
that the mission itself put there, not the controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from configs.loader import MISSION_DIR, ConfigError, check_range, load

MissionKind = Literal["circle", "spiral", "waypoints", "hover"]

PHASES = ("takeoff", "hover", "trajectory", "land")
MAX_DURATION_S = 3600.0  # longest trajectory phase, s (and longest --duration cut)
# The geofence check samples the reference this often: at the fastest mission speed (5 m/s)
# samples are 0.1 m apart; a waypoint path's corners (where it is farthest out) are exact.
GEOFENCE_SAMPLE_S = 0.02


def check_cut_s(cut_s: float) -> float:
    """A trajectory cut (`--duration`): finite and > 0. NaN once made the edge and the report
    cut at different times, and a negative cut meant NaN in summary.json."""
    if not (isinstance(cut_s, int | float) and math.isfinite(cut_s)) or not (
        0.0 < cut_s <= MAX_DURATION_S
    ):
        raise ValueError(f"duration must be in (0, {MAX_DURATION_S:g}] s, got {cut_s!r}")
    return float(cut_s)


@dataclass(frozen=True)
class MissionConfig:
    name: str
    kind: MissionKind
    duration_s: float = 100.0  # trajectory phase length (waypoints: computed from the path)
    takeoff_alt_m: float = 1.0  # hover height above the take-off point (paper: 1 m)
    takeoff_s: float = 4.0  # time to climb to the hover point
    hover_s: float = 3.0  # hover before the trajectory (paper step 7)
    radius_m: float = 1.5  # circle / spiral radius
    period_s: float = 20.0  # time of one lap once up to speed
    ramp_s: float = 2.0  # the lap speed ramps in over this time
    z_end_m: float = 3.0  # spiral: height at the end of the climb
    waypoints_m: tuple[tuple[float, float, float], ...] = ()  # waypoints: model frame, metres
    speed_mps: float = 0.5  # waypoints: cruise speed between points
    acceptance_m: float = 0.4  # waypoints: a point is reached within this distance (paper)
    brake_s: float = 2.0  # hold at the trajectory's last point before descending
    land_speed_mps: float = 0.4  # descent speed of the landing reference
    clockwise: bool = False  # lap direction seen from above

    def __post_init__(self) -> None:
        if self.kind not in ("circle", "spiral", "waypoints", "hover"):
            raise ValueError(f"kind must be circle, spiral, waypoints or hover, got {self.kind!r}")
        check_range("duration_s", self.duration_s, 0.0, MAX_DURATION_S, "s")
        check_range("takeoff_alt_m", self.takeoff_alt_m, 0.3, 50.0, "m")
        check_range("takeoff_s", self.takeoff_s, 1.0, 60.0, "s")
        check_range("hover_s", self.hover_s, 0.0, 600.0, "s")
        check_range("radius_m", self.radius_m, 0.1, 50.0, "m")
        check_range("period_s", self.period_s, 2.0, 3600.0, "s")
        check_range("ramp_s", self.ramp_s, 0.0, 60.0, "s")
        check_range("z_end_m", self.z_end_m, 0.3, 50.0, "m")
        check_range("speed_mps", self.speed_mps, 0.05, 5.0, "m/s")
        check_range("acceptance_m", self.acceptance_m, 0.01, 5.0, "m")
        check_range("brake_s", self.brake_s, 0.0, 30.0, "s")
        check_range("land_speed_mps", self.land_speed_mps, 0.1, 2.0, "m/s")
        if self.kind == "waypoints" and not self.waypoints_m:
            raise ValueError(
                "waypoints_m must list at least one [x, y, z] point for kind 'waypoints'"
            )
        for i, wp in enumerate(self.waypoints_m):
            if not all(math.isfinite(c) for c in wp) or wp[2] < 0.3:
                raise ValueError(f"waypoints_m[{i}] must be finite with z >= 0.3 m, got {list(wp)}")


def load_mission(name_or_path: str) -> MissionConfig:
    """A mission by name (configs/missions/NAME.toml) or by path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = MISSION_DIR / f"{name_or_path}.toml"
        if not path.exists():
            known = sorted(p.stem for p in MISSION_DIR.glob("*.toml"))
            raise ConfigError(f"unknown mission {name_or_path!r}; known: {', '.join(known)}")
    return load(MissionConfig, path)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """C2 blend 0 -> 1 on x in [0, 1] (quintic), and its derivative."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x**2)


def _smoothstep_rate(x: np.ndarray) -> np.ndarray:
    inside = (x > 0) & (x < 1)
    return np.where(inside, 30 * x**2 * (1 - x) ** 2, 0.0)


class Mission:
    """The reference of one flight. `start_m` is where the vehicle stands at take-off;
    `cut_s` ends the trajectory phase early (for quick runs) without changing its shape."""

    def __init__(
        self, config: MissionConfig, start_m: np.ndarray, cut_s: float | None = None
    ) -> None:
        self.config = config
        self.start_m = np.asarray(start_m, dtype=float).copy()
        self.hover_m = np.array(
            [self.start_m[0], self.start_m[1], self.start_m[2] + config.takeoff_alt_m]
        )
        self.t_traj_start_s = config.takeoff_s + config.hover_s
        self._segments = self._waypoint_segments() if config.kind == "waypoints" else []
        if config.kind == "waypoints":
            self.traj_duration_s = float(sum(d for _, _, d in self._segments))
        else:
            self.traj_duration_s = config.duration_s
        if cut_s is not None:
            self.traj_duration_s = min(self.traj_duration_s, check_cut_s(cut_s))
        self.t_traj_end_s = self.t_traj_start_s + self.traj_duration_s
        self.end_m = self._trajectory(np.array([self.traj_duration_s]))[0][0]
        self.t_descent_start_s = self.t_traj_end_s + config.brake_s
        # Land to a point a little below the ground so that touchdown is firm, not asymptotic.
        self._land_target_z = self.start_m[2] - 0.2
        self.t_land_end_s = (
            self.t_descent_start_s + (self.end_m[2] - self._land_target_z) / config.land_speed_mps
        )

    # ---- public --------------------------------------------------------------------------
    def phase_at(self, t_mission_s: float) -> str:
        if t_mission_s < self.config.takeoff_s:
            return "takeoff"
        if t_mission_s < self.t_traj_start_s:
            return "hover"
        if t_mission_s < self.t_traj_end_s:
            return "trajectory"
        return "land"

    def reference(self, t_mission_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Position (n, 3) and velocity (n, 3) of the reference at each mission time."""
        t = np.atleast_1d(np.asarray(t_mission_s, dtype=float))
        if t.size and t.min() >= self.t_traj_start_s and t.max() < self.t_traj_end_s:
            return self._trajectory(t - self.t_traj_start_s)  # most calls: no phase masks
        pos = np.empty((t.size, 3))
        vel = np.zeros((t.size, 3))
        c = self.config

        m = t < c.takeoff_s
        if m.any():
            x = t[m] / c.takeoff_s
            s, ds = _smoothstep(x), _smoothstep_rate(x) / c.takeoff_s
            pos[m] = self.start_m + s[:, None] * (self.hover_m - self.start_m)
            vel[m] = ds[:, None] * (self.hover_m - self.start_m)

        m = (t >= c.takeoff_s) & (t < self.t_traj_start_s)
        pos[m] = self.hover_m

        m = (t >= self.t_traj_start_s) & (t < self.t_traj_end_s)
        if m.any():
            pos[m], vel[m] = self._trajectory(t[m] - self.t_traj_start_s)

        m = t >= self.t_traj_end_s
        if m.any():
            tau = t[m] - self.t_descent_start_s
            z = np.maximum(
                self.end_m[2] - c.land_speed_mps * np.maximum(tau, 0.0), self._land_target_z
            )
            pos[m] = self.end_m
            pos[m, 2] = z
            descending = (tau > 0) & (z > self._land_target_z)
            vel[m, 2] = np.where(descending, -c.land_speed_mps, 0.0)
        return pos, vel

    def state_reference(self, t_mission_s: np.ndarray) -> np.ndarray:
        """Rows of the MPC's 8-state reference [p, v, roll 0, pitch 0] at each time."""
        t = np.asarray(t_mission_s, dtype=float)
        if t.ndim == 1 and t.size:  # a step's rows in one phase: written at once, same numbers
            lo, hi = t.min(), t.max()
            lap = self.config.kind in ("circle", "spiral")
            if lap and lo >= self.t_traj_start_s and hi < self.t_traj_end_s:
                return self._lap_rows(t - self.t_traj_start_s)
            if lo >= self.config.takeoff_s and hi < self.t_traj_start_s:  # the hover
                rows = np.zeros((t.size, 8))
                rows[:, :3] = self.hover_m
                return rows
        pos, vel = self.reference(t_mission_s)
        return np.hstack([pos, vel, np.zeros((pos.shape[0], 2))])

    # ---- trajectories --------------------------------------------------------------------
    def _ramped_time(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Time as the lap sees it: speed ramps 0 -> 1 over ramp_s. Returns (s(tau), ds/dtau)."""
        r = self.config.ramp_s
        if r <= 0:
            return tau, np.ones_like(tau)
        if tau.min() >= r:  # past the ramp (most calls): the expressions below, at x = 1
            return r * 0.5 + (tau - r), np.ones_like(tau)
        x = np.clip(tau / r, 0.0, 1.0)
        # s = integral of the quintic smoothstep: r * (x^4 * (2.5 - 3x + x^2)) for x <= 1.
        inside = r * x**4 * (2.5 - 3 * x + x**2)
        s = np.where(tau < r, inside, r * 0.5 + (tau - r))
        return s, _smoothstep(x)

    def _lap(self) -> tuple[float, float, np.ndarray]:
        """(omega, theta0, centre) of a circle or spiral."""
        c = self.config
        omega = 2 * math.pi / c.period_s * (-1.0 if c.clockwise else 1.0)
        # The lap passes through the hover point heading north: centre r to the west (+y).
        theta0 = -math.pi / 2 if not c.clockwise else math.pi / 2
        centre = self.hover_m + np.array([0.0, c.radius_m if not c.clockwise else -c.radius_m, 0.0])
        return omega, theta0, centre

    def _lap_rows(self, tau: np.ndarray) -> np.ndarray:
        """`_trajectory`'s circle or spiral as state rows, operation for operation (a product
        by ds = 1 past the ramp is left out: it is exact), in a dozen array operations."""
        c = self.config
        omega, theta0, centre = self._lap()
        r = c.ramp_s
        ramped = r > 0 and tau.min() < r
        s, ds = self._ramped_time(tau) if ramped or r <= 0 else (r * 0.5 + (tau - r), None)
        theta = theta0 + omega * s
        cos, sin = np.cos(theta), np.sin(theta)
        out = np.zeros((tau.size, 8))
        out[:, 0] = centre[0] + c.radius_m * cos
        out[:, 1] = centre[1] + c.radius_m * sin
        kx, ky = -c.radius_m * omega, c.radius_m * omega
        out[:, 3] = (kx if ds is None else kx * ds) * sin
        out[:, 4] = (ky if ds is None else ky * ds) * cos
        if c.kind == "spiral":
            climb = (c.z_end_m - self.hover_m[2]) / c.duration_s if c.duration_s > 0 else 0.0
            out[:, 2] = self.hover_m[2] + climb * tau
            out[:, 5] = climb
        else:
            out[:, 2] = self.hover_m[2]
        return out

    def _trajectory(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        n = tau.size
        if c.kind == "hover":
            return np.tile(self.hover_m, (n, 1)), np.zeros((n, 3))
        if c.kind == "waypoints":
            return self._waypoints(tau)
        s, ds = self._ramped_time(tau)
        omega, theta0, centre = self._lap()
        theta = theta0 + omega * s
        pos = np.empty((n, 3))
        vel = np.zeros((n, 3))
        pos[:, 0] = centre[0] + c.radius_m * np.cos(theta)
        pos[:, 1] = centre[1] + c.radius_m * np.sin(theta)
        pos[:, 2] = self.hover_m[2]
        vel[:, 0] = -c.radius_m * omega * ds * np.sin(theta)
        vel[:, 1] = c.radius_m * omega * ds * np.cos(theta)
        if c.kind == "spiral":
            climb = (c.z_end_m - self.hover_m[2]) / c.duration_s if c.duration_s > 0 else 0.0
            pos[:, 2] = self.hover_m[2] + climb * tau
            vel[:, 2] = climb
        return pos, vel

    def _waypoint_segments(self) -> list[tuple[np.ndarray, np.ndarray, float]]:
        points = [self.hover_m] + [np.array(wp, dtype=float) for wp in self.config.waypoints_m]
        segs = []
        for a, b in zip(points[:-1], points[1:], strict=False):
            length = float(np.linalg.norm(b - a))
            if length > 1e-9:
                segs.append((a, b, length / self.config.speed_mps))
        return segs

    def _waypoints(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.tile(self.hover_m, (tau.size, 1))
        vel = np.zeros((tau.size, 3))
        t0 = 0.0
        for a, b, dur in self._segments:
            m = (tau >= t0) & (tau < t0 + dur)
            frac = (tau[m] - t0) / dur
            pos[m] = a + frac[:, None] * (b - a)
            vel[m] = (b - a) / dur
            t0 += dur
        if self._segments:
            pos[tau >= t0] = self._segments[-1][1]
        return pos, vel

    def waypoint_points(self) -> np.ndarray:
        return np.array([np.array(wp, dtype=float) for wp in self.config.waypoints_m]).reshape(
            -1, 3
        )


def geofence_violation(
    config: MissionConfig,
    radius_m: float,
    max_alt_m: float,
    cut_s: float | None = None,
    start_m: np.ndarray | None = None,
) -> str | None:
    """Where the mission's whole reference (take-off, trajectory, landing) first leaves a
    geofence centred on the take-off point, as one line; None if it stays inside.

    The vehicle's fence (failsafe.monitor) holds the vehicle as soon as it is outside, so a
    mission that leaves it can only end in a hold: better refused before take-off. Height is
    above the take-off point, distance horizontal from it, as the vehicle measures them."""
    m = Mission(config, np.zeros(3) if start_m is None else start_m, cut_s=cut_s)
    t = np.arange(0.0, m.t_land_end_s, GEOFENCE_SAMPLE_S)
    corners = m.t_traj_start_s + np.cumsum([d for _, _, d in m._segments])
    t = np.union1d(t, np.append(corners[corners < m.t_traj_end_s], m.t_traj_end_s))
    pos, _ = m.reference(t)
    rel = pos - m.start_m
    dist = np.hypot(rel[:, 0], rel[:, 1])
    outside = (dist > radius_m) | (rel[:, 2] > max_alt_m)
    if not outside.any():
        return None
    i = int(np.argmax(outside))
    point = ", ".join(f"{round(float(v), 2) + 0.0:g}" for v in pos[i])
    fence = (
        f"ceiling {max_alt_m:g} m"
        if rel[i, 2] > max_alt_m
        else f"{dist[i]:.2f} m from the take-off point, radius {radius_m:g} m"
    )
    return f"mission {config.name} leaves the geofence at t={t[i]:.1f} s: ({point}) m, {fence}"
