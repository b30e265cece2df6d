"""The delay-compensating estimator's settings and counters (edge_controller/estimator.py)."""

from __future__ import annotations

from dataclasses import dataclass, fields

from configs.loader import check_range


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of the delay-compensating estimator (all times in seconds, vehicle clock).

    The measurement noise defaults are the simulator's sensor noise when it is switched on
    (``vehicle_sim.disturbances``), so match them to ``configs/vehicle.toml [noise]``; they must
    stay above zero because they also set the initial covariance (the first measurement seeds
    the state). The process noise covers what the 8-state model leaves out (thrust lag, the
    attitude cascade, drag errors, wind): white acceleration on the velocities and white rate
    noise on roll and pitch.
    """

    enabled: bool = True  # False: the raw delayed measurement goes to the MPC (for comparison)
    # Which filterpy filter: only "ekf" (ExtendedKalmanFilter); see the module docstring for why
    # not the UKF.
    kind: str = "ekf"
    pos_std_m: float = 0.02  # measurement noise assumed on each position axis, m
    vel_std_mps: float = 0.05  # on each velocity axis, m/s
    att_std_rad: float = 0.01  # on roll and pitch, rad
    accel_psd: float = 0.5  # white-acceleration process noise PSD per axis, m^2/s^3
    att_psd: float = 0.01  # white attitude-rate process noise PSD (roll, pitch), rad^2/s
    history_s: float = 2.0  # late measurements accepted and commands kept this far back, s
    step_s: float = 0.005  # longest RK4 step of the prediction, s
    # predict() never integrates further than this past the newest posterior: the node refuses
    # states that stale anyway (state_timeout_s) and it bounds the cost of one call.
    max_predict_s: float = 0.5

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled must be true or false, got {self.enabled!r}")
        if self.kind != "ekf":
            raise ValueError(
                f"kind must be 'ekf' (filterpy ExtendedKalmanFilter), got {self.kind!r}"
            )
        check_range("pos_std_m", self.pos_std_m, 1e-4, 10.0, "m")
        check_range("vel_std_mps", self.vel_std_mps, 1e-4, 10.0, "m/s")
        check_range("att_std_rad", self.att_std_rad, 1e-5, 1.0, "rad")
        check_range("accel_psd", self.accel_psd, 1e-6, 1e3, "m^2/s^3")
        check_range("att_psd", self.att_psd, 1e-8, 10.0, "rad^2/s")
        check_range("history_s", self.history_s, 0.05, 30.0, "s")
        check_range("step_s", self.step_s, 1e-4, 0.05, "s")
        check_range("max_predict_s", self.max_predict_s, 0.01, 5.0, "s")


@dataclass
class EstimatorCounters:
    """What happened to the inputs, for the run log (cumulative until reset())."""

    fused: int = 0  # measurements accepted (with enabled False: stored)
    duplicates: int = 0  # refused: a measurement with that stamp was already fused
    too_old: int = 0  # refused: older than history_s before the newest measurement
    non_finite: int = 0  # refused: NaN/inf in a measurement's stamp or values, or in a command
    out_of_order: int = 0  # accepted although older than the newest (fused by rolling back)
    late_commands: int = 0  # commands applying before the newest measurement (re-fused)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}
