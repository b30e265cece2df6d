"""One control step of the edge, and the decisions around it, with no clock, socket or bus.

`ControlStep.step(measurement, t_x0_vehicle_s, mission, t0_vehicle_s)` gives the command and
the records to log, in two parts a real-time scheduler takes apart: `command` (what the send
waits for), then `details` (the records and the plan). The scheduler sends the command, then
calls `committed(...)` with the stamps only it can know (send time, sequence number), which
completes the `/edge/command` record and tells the estimator when the command will apply. A
step reads no clock: the MPC times its own solve, and every other time is handed in.

Clocks: `t_*_vehicle_s` and `time_boot_ms` are the vehicle's; `*_ns` are this process's
CLOCK_MONOTONIC; mission time is vehicle time minus the mission's `t0_vehicle_s`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from configs.loader import to_dict
from edge_controller.disturbance import hover_thrust_estimate
from edge_controller.estimator import DelayedStateEstimator
from edge_controller.measurement import Measurement
from edge_controller.missions import Mission, MissionConfig
from edge_controller.mpc import Mpc, MpcResult
from edge_controller.recent import Recent
from edge_controller.settings import ControllerConfig
from geometry import rotation
from mavlink_bridge import frames
from mavlink_bridge.messages import TRAJECTORY_MAX_POINTS
from runlog.schemas import pose_in_frame

# Landed: still (vertical speed below this, m/s) and low, from a second before landing ends.
LANDED_CLIMB_MPS = 0.15
LANDED_FROM_BEFORE_END_S = 1.0
# Not landed this long after landing should have ended (s): the edge gives the flight up.
GIVE_UP_AFTER_END_S = 10.0


def phase_change(mission: Mission, t_mission_s: float, phase: str | None) -> str | None:
    """The mission's phase at `t_mission_s` if it is not `phase`, else None."""
    new = mission.phase_at(t_mission_s)
    return None if new == phase else new


def is_landed(mission: Mission, t_mission_s: float, z: np.ndarray, landed_height_m: float) -> bool:
    """On the ground at the end: near landing's end, below `landed_height_m` and still."""
    height_m = z[2] - mission.start_m[2]
    return (
        t_mission_s >= mission.t_land_end_s - LANDED_FROM_BEFORE_END_S
        and height_m < landed_height_m
        and abs(z[5]) < LANDED_CLIMB_MPS
    )


def is_overdue(mission: Mission, t_mission_s: float) -> bool:
    """Landing should long have ended: give the flight up."""
    return t_mission_s > mission.t_land_end_s + GIVE_UP_AFTER_END_S


@dataclass
class MissionSwitch:
    """What a mission from the bus leads to: a new mission and t0, or None (ignored)."""

    mission: Mission | None
    t0_vehicle_s: float | None
    event: dict  # the /edge/mission record


def plan_switch(
    cfg: MissionConfig, m: Measurement, mission: Mission, t0_vehicle_s: float
) -> MissionSwitch:
    """Fly `cfg` from where the vehicle is: its hover point is here, and after a second's hover
    its trajectory begins. Not during take-off or landing."""
    t_state_s = m.t_vehicle_s
    if mission.phase_at(t_state_s - t0_vehicle_s) in ("takeoff", "land"):
        return MissionSwitch(None, None, {"event": "switch_ignored", "name": cfg.name})
    start_m = m.z[:3] - np.array([0.0, 0.0, cfg.takeoff_alt_m])
    new = Mission(cfg, start_m)
    t0 = t_state_s - cfg.takeoff_s - max(0.0, cfg.hover_s - 1.0)
    event = {
        "event": "switch",
        "mission": to_dict(cfg),
        "t0_vehicle_s": t0,
        "t_switch_vehicle_s": t_state_s,
        "start_m": start_m,
        "cut_s": None,
        "t_traj_start_s": new.t_traj_start_s,
        "t_traj_end_s": new.t_traj_end_s,
        "t_land_end_s": new.t_land_end_s,
    }
    return MissionSwitch(new, t0, event)


@dataclass
class StepOutcome:
    """One step's answer. With decision "fly", the command and its records are set."""

    decision: str  # "fly" | "landed" | "give_up"
    time_boot_ms: int  # the stamp of the measurement the step ran on
    phase_event: dict | None = None  # the /edge/mission record of a phase change
    q_ned: np.ndarray | None = None  # SET_ATTITUDE_TARGET: body FRD -> NED
    thrust_norm: float | None = None  # SET_ATTITUDE_TARGET: 0..1
    u_sent: np.ndarray | None = None  # the model input the vehicle will really get
    solve_s: float = 0.0  # the MPC's solve time (wall, as the MPC measured it)
    command: dict | None = None  # /edge/command; the stamps are filled in by `committed`
    pose: dict | None = None  # /edge/pose
    prediction: dict | None = None  # /edge/prediction, every prediction_log_every steps
    # The plan to send beside the command (every plan_every steps): the vehicle-clock time of
    # its first point, then NED positions, velocities and input accelerations, (n, 3) each.
    plan: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None
    work: _StepWork | None = None  # what `details` makes the records and the plan of


@dataclass(frozen=True)
class _StepWork:
    """A flown step's inputs and answer, as `ControlStep.command` had them."""

    m: Measurement
    t_mission_s: float  # the state's mission time
    x0: np.ndarray  # the state the MPC started from, standing for vehicle time t_x0
    t_x0: float
    t_ref: float  # mission time of the reference rows' origin
    x_ref: np.ndarray
    u_prev: np.ndarray
    d: np.ndarray | None  # the disturbance estimate the MPC took
    res: MpcResult  # the MPC's answer
    n_flown: int  # steps flown before this one


def plan_points(
    x_plan: np.ndarray, u_plan: np.ndarray, dt_pred_s: float, interval_s: float, max_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """The MPC's plan (states at 0, dt, .., N dt; inputs over each step) at 0, interval, ..:
    as many points as the horizon holds, at most max_points. States are interpolated linearly
    between prediction steps; the input is the one in force at the point."""
    n_u = len(u_plan)
    count = min(max_points, int(n_u * dt_pred_s / interval_s + 1e-9) + 1)
    stride = interval_s / dt_pred_s
    if abs(stride - round(stride)) < 1e-9:  # on the prediction grid (the default): rows
        k = np.arange(count) * round(stride)
        return x_plan[k], u_plan[np.minimum(k, n_u - 1)]
    j = np.arange(count) * stride
    lo = np.minimum(np.floor(j + 1e-9).astype(int), n_u - 1)
    w = np.clip(j - lo, 0.0, 1.0)[:, None]
    return (1.0 - w) * x_plan[lo] + w * x_plan[lo + 1], u_plan[lo]


# The expected state-to-send time before any solve has been timed, about a warm solve at the
# default horizon (`python -m bench.mpc` times them; real time only: lockstep charges its own
# d2, edgempc/run_settings.py's LockstepSettings).
PRIOR_D2_S = 0.002


class ControlStep:
    """The control law and its memory (previous input, phase, reference memo)."""

    def __init__(self, cfg: ControllerConfig, mpc: Mpc, estimator: DelayedStateEstimator) -> None:
        self.cfg, self.mpc, self.estimator = cfg, mpc, estimator
        self.u_prev = cfg.model.hover_input()
        # The disturbance estimate the MPC takes (offset-free only): read when a command is
        # committed, so the step and its preparation use the same one.
        self.d: np.ndarray | None = estimator.disturbance() if mpc.disturbance else None
        self.phase: str | None = None
        self.recent_solve_s = Recent(25)
        self._offsets_s = mpc.settings.reference_offsets_s()
        self._ref_memo: tuple | None = None
        self._n_flown = 0
        # The whole predicted plan is large (N+1 states); logging it at about 5 Hz keeps the
        # edge log small while still showing how the plan evolves.
        self.prediction_log_every = max(1, round(cfg.rate_hz / 5))
        self.plan_every = round(cfg.rate_hz / cfg.plan_rate_hz) if cfg.plan_rate_hz > 0 else 0

    def observe(self, m: Measurement) -> None:
        """A measurement, as it arrives: fused by the estimator (stored when it is disabled)."""
        self.estimator.add_measurement(m.t_vehicle_s, m.z)

    def reference_at(self, mission: Mission, t_ref_s: float) -> np.ndarray:
        """The MPC's reference rows from mission time t_ref_s (the last one remembered)."""
        memo = self._ref_memo
        if memo is None or memo[0] is not mission or memo[1] != t_ref_s:
            memo = self._ref_memo = (
                mission,
                t_ref_s,
                mission.state_reference(t_ref_s + self._offsets_s),
            )
        return memo[2]

    def prepare(self, mission: Mission, t_ref_s: float) -> None:
        """The next step's linearisation, from the reference it will most likely ask for."""
        self.mpc.prepare(self.reference_at(mission, t_ref_s), self.u_prev, self.d)

    def warm(self, t_x0_vehicle_s: float) -> None:
        """The next step's prediction and feedback law run dry, their answers dropped: called
        while a state is about to arrive, so that its step finds their code and data in the
        CPU's caches. Changes nothing a step reads (tests/test_control_step.py)."""
        if self.cfg.estimator.enabled and self.estimator.ready:
            self.mpc.warm(self.estimator.predict(t_x0_vehicle_s), self.u_prev)

    def hover_thrust_est(self) -> float | None:
        """The hover thrust the disturbance estimate implies (None: the model is off)."""
        return None if self.d is None else hover_thrust_estimate(self.cfg.hover_thrust, self.d)

    def expected_d2_s(self) -> float:
        """How long a step takes from state to send, by the recent solve times (before the first
        solve is timed: PRIOR_D2_S)."""
        return self.recent_solve_s.median() if len(self.recent_solve_s) else PRIOR_D2_S

    def step(
        self, m: Measurement, t_x0_vehicle_s: float, mission: Mission, t0_vehicle_s: float
    ) -> StepOutcome:
        """The command for measurement `m`, to act at vehicle time `t_x0_vehicle_s`, with its
        records and plan (`command`, then `details`)."""
        out = self.command(m, t_x0_vehicle_s, mission, t0_vehicle_s)
        self.details(out)
        return out

    def command(
        self, m: Measurement, t_x0_vehicle_s: float, mission: Mission, t0_vehicle_s: float
    ) -> StepOutcome:
        """`step` up to its command: what the send waits for. `details(out)` completes it."""
        t_state_s = m.t_vehicle_s
        t_m = t_state_s - t0_vehicle_s
        out = StepOutcome("fly", m.time_boot_ms)
        new_phase = phase_change(mission, t_m, self.phase)
        if new_phase is not None:
            self.phase = new_phase
            out.phase_event = {
                "event": "phase",
                "phase": new_phase,
                "t_mission_s": t_m,
                "t_vehicle_s": t_state_s,
            }
        if is_landed(mission, t_m, m.z, self.cfg.landed_height_m):
            out.decision = "landed"
            return out
        if is_overdue(mission, t_m):
            out.decision = "give_up"
            return out
        t_x0 = t_x0_vehicle_s
        if self.cfg.estimator.enabled and self.estimator.ready:
            # The state when this command will act, and the reference for that moment.
            x0 = self.estimator.predict(t_x0)
        else:
            t_x0, x0 = t_state_s, m.z.copy()
        t_ref = t_x0 - t0_vehicle_s
        x_ref = self.reference_at(mission, t_ref)
        u_prev = self.u_prev
        res = self.mpc.step(x0, x_ref, u_prev, self.d)
        q, thrust = frames.model_input_to_attitude_target(
            res.u, self.cfg.hover_thrust, self.cfg.yaw_ned_rad
        )
        out.q_ned, out.thrust_norm, out.solve_s = q, thrust, res.solve_time_s
        # What the vehicle will really get: thrust clipped to the wire's 0..1.
        out.u_sent = np.array(
            [frames.thrust_norm_to_accel(thrust, self.cfg.hover_thrust), res.u[1], res.u[2]]
        )
        out.work = _StepWork(m, t_m, x0, t_x0, t_ref, x_ref, u_prev, self.d, res, self._n_flown)
        self._n_flown += 1
        return out

    def details(self, out: StepOutcome) -> None:
        """The records of `out`'s step (`command`, `pose`, now and then `prediction`) and now
        and then its plan: nothing its command waits for (a real-time edge makes them once
        the command is out). Before `committed`."""
        w = out.work
        if w is None:  # landed or given up: no command
            return
        cfg, res, x0, m = self.cfg, w.res, w.x0, w.m
        out.command = {
            "time_boot_ms": m.time_boot_ms,
            "t_mission_s": w.t_mission_s,
            "phase": self.phase,
            "u": res.u,
            "thrust_norm": out.thrust_norm,
            "q_ned": out.q_ned,
            "x0": x0,
            "t_x0_vehicle_s": w.t_x0,  # the vehicle time x0 stands for
            "t_ref_s": w.t_ref,  # mission time of the reference rows' origin
            "u_prev": w.u_prev,
            "x_ref0": w.x_ref[0],
            "source": res.source,
            "status": res.status,
            "success": res.success,
            "iterations": res.iterations,
            "solve_ms": res.solve_time_s * 1e3,
            # Stamped by the scheduler (committed): they need its clock and its endpoint.
            "d2_ms": None,
            "t_state_rx_ns": m.t_rx_ns,
            "t_send_ns": None,
            "seq": None,
            "prev_step_ms": None,
        }
        if w.d is not None:  # what replay needs to solve the same problem, and the estimate
            out.command["d"] = w.d
            out.command["hover_thrust_est"] = hover_thrust_estimate(cfg.hover_thrust, w.d)
        out.pose = pose_in_frame(
            m.t_vehicle_s, "model", x0[:3], rotation.euler_to_quat(x0[6], x0[7], 0.0)
        )
        if self.plan_every and w.n_flown % self.plan_every == 0 and res.source == "solve":
            x_pts, u_pts = plan_points(
                res.x_plan, res.u_plan, self.mpc.settings.dt_pred_s,
                cfg.plan_length_s / (TRAJECTORY_MAX_POINTS - 1), TRAJECTORY_MAX_POINTS,
            )  # fmt: skip
            out.plan = (w.t_x0, *frames.model_plan_to_ned(x_pts, u_pts, cfg.yaw_ned_rad))
        if (w.n_flown + 1) % self.prediction_log_every == 0:
            out.prediction = {
                "time_boot_ms": m.time_boot_ms,
                "dt_pred_s": self.mpc.settings.dt_pred_s,
                "x_plan": res.x_plan,
                "u_plan": res.u_plan,
                "x_ref": w.x_ref,
            }

    def committed(
        self,
        out: StepOutcome,
        t_send_ns: int,
        t_apply_vehicle_s: float,
        seq: int | None,
        prev_step_ms: float,
    ) -> None:
        """The command of `out` was sent at `t_send_ns` and applies at vehicle time
        `t_apply_vehicle_s`: remember it, and complete its record."""
        self.u_prev = out.u_sent
        self.recent_solve_s.append(out.solve_s)
        self.estimator.add_command(t_apply_vehicle_s, self.u_prev)
        if self.d is not None:
            self.d = self.estimator.disturbance()
        c = out.command
        c["d2_ms"] = (t_send_ns - c["t_state_rx_ns"]) / 1e6
        c["t_send_ns"] = t_send_ns
        c["seq"] = seq
        # The whole previous control step, logging and bus publishing included.
        c["prev_step_ms"] = prev_step_ms
