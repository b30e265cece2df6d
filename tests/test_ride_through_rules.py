"""RIDE_THROUGH, one rule at a time: when the failsafe flies the edge's plan instead of holding,
for how long, and how it leaves (injected clock, no I/O); and which plans the vehicle keeps."""

import math

import numpy as np
import pytest

from failsafe.geofence import Geofence
from failsafe.monitor import FailsafeConfig, FailsafeState, Inputs, Mode, evaluate
from failsafe.plan import Plan, plan_refusal

CFG = FailsafeConfig()
DT = 0.0025


def run(state, cfg=CFG, **inputs):
    return evaluate(state, Inputs(**({"armed": True, "landed": False} | inputs)), cfg)


def in_edge(t=1.0, cfg=CFG):
    s, _ = run(FailsafeState(Mode.IDLE), cfg, t_s=t - 0.5, cmd_arrived=True)
    s, _ = run(s, cfg, t_s=t, cmd_arrived=True)
    assert s.mode is Mode.EDGE
    return s


def quiet_after(t_last, cfg=CFG):
    return t_last + cfg.link_timeout_s + DT


def test_a_quiet_link_with_a_plan_rides_through_instead_of_holding():
    s = in_edge(1.0)
    s, tr = run(s, t_s=quiet_after(1.0), plan_end_s=3.0)
    assert s.mode is Mode.RIDE_THROUGH
    assert tr.cause == f"no valid edge command for {CFG.link_timeout_s} s"


@pytest.mark.parametrize(
    "why, inputs",
    [
        ("no plan", {"plan_end_s": None}),
        ("the plan is over", {"plan_end_s": 1.0 - CFG.link_timeout_s}),
        ("an invalid streak", {"plan_end_s": 3.0, "invalid_streak": CFG.max_invalid_streak}),
        ("out of the fence", {"plan_end_s": 3.0, "outside_geofence": True}),
    ],
)
def test_hold_at_once_without_a_plan_or_when_the_edge_misbehaved(why, inputs):
    s = in_edge(1.0)
    s, tr = run(s, t_s=quiet_after(1.0), **inputs)
    assert s.mode is Mode.HOLD, why


def test_ride_through_off_holds_as_before():
    cfg = FailsafeConfig(ride_through_max_s=0.0)
    s = in_edge(1.0, cfg)
    s, _ = run(s, cfg, t_s=quiet_after(1.0, cfg), plan_end_s=3.0)
    assert s.mode is Mode.HOLD


def test_the_plan_is_flown_to_its_end_then_its_end_for_link_timeout_s_then_hold():
    s = in_edge(1.0)
    t = quiet_after(1.0)
    s, _ = run(s, t_s=t, plan_end_s=3.0)
    while t < 3.0 + CFG.link_timeout_s - DT / 2:
        s, tr = run(s, t_s=t, plan_end_s=3.0)
        assert s.mode is Mode.RIDE_THROUGH and tr is None, t
        t += DT
    s, tr = run(s, t_s=3.0 + CFG.link_timeout_s, plan_end_s=3.0)
    assert s.mode is Mode.HOLD and tr.cause == "plan ended without the edge"


def test_ride_through_is_capped_by_ride_through_max_s():
    cfg = FailsafeConfig(ride_through_max_s=1.0)
    s = in_edge(1.0, cfg)
    t_rt = quiet_after(1.0, cfg)
    s, _ = run(s, cfg, t_s=t_rt, plan_end_s=9.0)
    s, tr = run(s, cfg, t_s=t_rt + 0.99, plan_end_s=9.0)
    assert s.mode is Mode.RIDE_THROUGH
    s, tr = run(s, cfg, t_s=t_rt + 1.0, plan_end_s=9.0)
    assert s.mode is Mode.HOLD and tr.cause == "rode through for 1.0 s without the edge"


def test_ride_through_hands_back_after_recover_s_of_streaming_as_from_hold():
    s = in_edge(1.0)
    t = quiet_after(1.0)
    s, _ = run(s, t_s=t, plan_end_s=3.0)
    t_back = 2.0
    t = t_back
    while t < t_back + CFG.recover_s - 0.02:
        s, tr = run(s, t_s=t, cmd_arrived=True, plan_end_s=t + 2.0)
        assert s.mode is Mode.RIDE_THROUGH, t
        t += 0.02
    s, tr = run(s, t_s=t_back + CFG.recover_s, cmd_arrived=True, plan_end_s=5.0)
    assert s.mode is Mode.EDGE and tr.old is Mode.RIDE_THROUGH


def test_new_plans_while_riding_through_extend_it():
    s = in_edge(1.0)
    t = quiet_after(1.0)
    s, _ = run(s, t_s=t, plan_end_s=2.0)
    s, _ = run(s, t_s=2.0, plan_end_s=4.0)  # a newer plan came (commands still refused)
    s, _ = run(s, t_s=2.0 + CFG.link_timeout_s + DT, plan_end_s=4.0)
    assert s.mode is Mode.RIDE_THROUGH


@pytest.mark.parametrize("fault", ["invalid", "fence"])
def test_riding_through_a_fault_of_the_edge_or_the_fence_holds(fault):
    s = in_edge(1.0)
    s, _ = run(s, t_s=quiet_after(1.0), plan_end_s=3.0)
    bad = (
        {"invalid_streak": CFG.max_invalid_streak}
        if fault == "invalid"
        else {"outside_geofence": True}
    )
    s, tr = run(s, t_s=1.5, plan_end_s=3.0, **bad)
    assert s.mode is Mode.HOLD


def test_the_hold_after_a_ride_through_lands_after_hold_timeout_s_of_holding():
    s = in_edge(1.0)
    s, _ = run(s, t_s=quiet_after(1.0), plan_end_s=3.0)
    t_hold = 3.0 + CFG.link_timeout_s
    s, _ = run(s, t_s=t_hold, plan_end_s=3.0)
    assert s.mode is Mode.HOLD
    s, _ = run(s, t_s=t_hold + CFG.hold_timeout_s - DT)
    assert s.mode is Mode.HOLD
    s, tr = run(s, t_s=t_hold + CFG.hold_timeout_s)
    assert s.mode is Mode.LAND


# ---- which plans are kept (failsafe/plan.py) ---------------------------------------------------
FENCE = Geofence(30.0, 15.0)
HOME = np.zeros(3)


def plan(**kw):
    n = 5
    t = np.arange(n) * 0.5
    base = {
        "t0_s": 10.0,
        "interval_s": 0.5,
        "pos_ned_m": np.stack([np.cos(t), np.sin(t), -np.ones(n)], axis=1),
        "vel_ned_mps": np.stack([-np.sin(t), np.cos(t), np.zeros(n)], axis=1),
        "acc_ned_mps2": np.stack([-np.cos(t), -np.sin(t), np.zeros(n)], axis=1),
        "yaw_rad": 0.0,
    }
    return Plan(**(base | kw))


def refusal(p, cmd_stamp_s=9.98, t_rx_s=10.0):
    return plan_refusal(p, cmd_stamp_s, t_rx_s, CFG.max_command_age_s, FENCE, HOME)


def test_a_good_plan_is_kept():
    assert refusal(plan()) is None


@pytest.mark.parametrize(
    "reason, change",
    [
        ("plan_non_finite", {"t0_s": math.nan}),
        ("plan_non_finite", {"yaw_rad": math.inf}),
        ("plan_malformed", {"pos_ned_m": np.zeros((1, 3)), "vel_ned_mps": np.zeros((1, 3)),
                            "acc_ned_mps2": np.zeros((1, 3))}),
        ("plan_malformed", {"vel_ned_mps": np.zeros((4, 3))}),
        ("plan_out_of_range", {"vel_ned_mps": np.full((5, 3), 20.0)}),
        ("plan_out_of_range", {"acc_ned_mps2": np.full((5, 3), 40.0)}),
        ("plan_older_than_command", {"t0_s": 9.9}),
        ("plan_leaves_fence", {"pos_ned_m": np.tile([0.0, 0.0, -16.0], (5, 1))}),
    ],
)  # fmt: skip
def test_a_plan_is_refused_whole(reason, change):
    assert refusal(plan(**change)) == reason


def test_one_nan_anywhere_refuses_the_plan():
    for field in ("pos_ned_m", "vel_ned_mps", "acc_ned_mps2"):
        for i in range(5):
            a = plan().__dict__[field].copy()
            a[i, i % 3] = math.nan
            assert refusal(plan(**{field: a})) == "plan_non_finite", (field, i)


def test_a_late_plan_is_stale():
    assert refusal(plan(), t_rx_s=10.0 + CFG.max_command_age_s + 0.01) == "plan_stale"
    # Ahead of the vehicle's clock is a prediction from further on: kept, unless it begins
    # further ahead than it lasts.
    assert refusal(plan(), t_rx_s=10.0 - 1.9) is None
    assert refusal(plan(), t_rx_s=10.0 - 2.1) == "plan_future_stamp"


def test_the_plan_between_its_points_is_the_hermite_curve_and_flown_on_after_its_end():
    # A cubic through the points is reproduced exactly (Hermite interpolation is exact for it).
    t = np.arange(5) * 0.5
    cub = np.stack([t**3, 2 * t**2, t], axis=1)
    dcub = np.stack([3 * t**2, 4 * t, np.ones(5)], axis=1)
    p = plan(pos_ned_m=cub, vel_ned_mps=dcub, t0_s=0.0)
    for tau in (0.1, 0.7, 1.3, 1.99):
        pos, vel, _ = p.sample(tau)
        np.testing.assert_allclose(pos, [tau**3, 2 * tau**2, tau], atol=1e-12)
        np.testing.assert_allclose(vel, [3 * tau**2, 4 * tau, 1.0], atol=1e-12)
    pos, vel, _ = p.sample(2.1)  # past the end: on at the last velocity
    np.testing.assert_allclose(pos, cub[-1] + 0.1 * dcub[-1], atol=1e-12)
    np.testing.assert_allclose(vel, dcub[-1])
    pos, vel, _ = p.sample(-0.2)  # before the start: towards it at the first velocity
    np.testing.assert_allclose(pos, cub[0] - 0.2 * dcub[0], atol=1e-12)
    np.testing.assert_allclose(vel, dcub[0])
