"""One test per failsafe rule, driven by an injected clock (no I/O, no sleeping)."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from failsafe.monitor import (
    FailsafeConfig,
    FailsafeState,
    Inputs,
    Mode,
    edge_steady,
    evaluate,
)

CFG = FailsafeConfig()
DT = 0.0025  # one physics step at 400 Hz


def run(state, cfg=CFG, **inputs):
    return evaluate(state, Inputs(**({"armed": True, "landed": False} | inputs)), cfg)


def in_edge(t=1.0):
    """Flying on edge commands, the last one at t."""
    s, _ = run(FailsafeState(Mode.IDLE), t_s=t - 0.5, cmd_arrived=True)
    s, _ = run(s, t_s=t, cmd_arrived=True)
    assert s.mode is Mode.EDGE
    return s


def test_arm_then_first_command_hands_control_to_the_edge():
    s, tr = run(FailsafeState(), t_s=0.0)
    assert s.mode is Mode.IDLE and tr.cause == "armed"
    s, tr = run(s, t_s=0.1)
    assert s.mode is Mode.IDLE and tr is None
    s, tr = run(s, t_s=0.2, cmd_arrived=True)
    assert s.mode is Mode.EDGE and tr.cause == "edge commands arriving"


def test_link_timeout_engages_hold_within_one_step():
    s = in_edge(t=1.0)
    s, tr = run(s, t_s=1.0 + CFG.link_timeout_s)  # exactly at the limit: still EDGE
    assert s.mode is Mode.EDGE and tr is None
    s, tr = run(s, t_s=1.0 + CFG.link_timeout_s + DT)
    assert s.mode is Mode.HOLD
    assert tr.cause == f"no valid edge command for {CFG.link_timeout_s} s"


def test_link_timeout_on_the_ground_idles_instead_of_holding():
    s = in_edge(t=1.0)
    s, tr = run(s, t_s=2.0, landed=True)
    assert s.mode is Mode.IDLE and "on the ground" in tr.cause


def test_repeated_invalid_commands_engage_hold():
    s = in_edge(t=1.0)
    s, tr = run(s, t_s=1.01, invalid_streak=CFG.max_invalid_streak - 1)
    assert s.mode is Mode.EDGE
    s, tr = run(s, t_s=1.02, invalid_streak=CFG.max_invalid_streak)
    assert s.mode is Mode.HOLD and tr.cause == f"{CFG.max_invalid_streak} invalid commands in a row"


def test_leaving_the_geofence_engages_hold_even_with_good_commands():
    s = in_edge(t=1.0)
    s, tr = run(s, t_s=1.01, cmd_arrived=True, outside_geofence=True)
    assert s.mode is Mode.HOLD and "geofence" in tr.cause and str(CFG.geofence_radius_m) in tr.cause


def hold_at(t):
    s = in_edge(t=t - CFG.link_timeout_s - DT)
    s, _ = run(s, t_s=t)
    assert s.mode is Mode.HOLD
    return s


def test_hold_returns_to_edge_only_after_recover_s_of_streaming():
    s = hold_at(5.0)
    t = 6.0
    while t < 6.0 + CFG.recover_s - 0.02:
        s, tr = run(s, t_s=t, cmd_arrived=True)
        assert s.mode is Mode.HOLD, t
        t += 0.02
    s, tr = run(s, t_s=6.0 + CFG.recover_s, cmd_arrived=True)
    assert s.mode is Mode.EDGE and tr.cause == f"valid edge commands streamed for {CFG.recover_s} s"


def test_a_gap_in_the_stream_restarts_the_recover_count():
    s = hold_at(5.0)
    for t in (6.0, 6.02, 6.04, 6.3):  # 0.26 s gap > recover_gap_s
        s, _ = run(s, t_s=t, cmd_arrived=True)
    s, _ = run(s, t_s=6.0 + CFG.recover_s + 0.01, cmd_arrived=True)
    assert s.mode is Mode.HOLD  # only 0.21 s of unbroken stream so far
    s, _ = run(s, t_s=6.3 + CFG.recover_s, cmd_arrived=True)
    # one arrival at 6.81 after 6.51: gap 0.3 s > recover_gap_s again -> still HOLD
    assert s.mode is Mode.HOLD


def test_no_recovery_while_outside_the_fence_or_with_invalid_commands():
    s = hold_at(5.0)
    t = 6.0
    for _ in range(40):
        s, _ = run(s, t_s=t, cmd_arrived=True, outside_geofence=True)
        t += 0.02
    assert s.mode is Mode.HOLD
    for _ in range(40):
        s, _ = run(s, t_s=t, cmd_arrived=True, invalid_streak=1)
        t += 0.02
    assert s.mode is Mode.HOLD


def test_hold_too_long_lands_then_landed_then_disarmed():
    s = hold_at(5.0)
    s, tr = run(s, t_s=5.0 + CFG.hold_timeout_s - DT)
    assert s.mode is Mode.HOLD
    s, tr = run(s, t_s=5.0 + CFG.hold_timeout_s)
    assert s.mode is Mode.LAND and tr.cause == f"held for {CFG.hold_timeout_s} s without the edge"
    s, tr = run(s, t_s=20.0, cmd_arrived=True)  # the edge coming back does not cancel a landing
    assert s.mode is Mode.LAND
    s, tr = run(s, t_s=25.0, landed=True)
    assert s.mode is Mode.LANDED and tr.cause == "touchdown"
    s, tr = run(s, t_s=25.1, armed=False, landed=True)
    assert s.mode is Mode.DISARMED


def test_causes_follow_the_configured_limits():
    cfg = FailsafeConfig(link_timeout_s=1.5, hold_timeout_s=3.0)
    s, _ = run(FailsafeState(Mode.IDLE), cfg, t_s=0.0, cmd_arrived=True)
    s, tr = run(s, cfg, t_s=1.6)
    assert tr.cause == "no valid edge command for 1.5 s"
    s, tr = run(s, cfg, t_s=4.61)
    assert tr.cause == "held for 3.0 s without the edge"


@pytest.mark.parametrize(
    "field,value", [("link_timeout_s", 0.0), ("hold_timeout_s", -1.0), ("max_invalid_streak", 0)]
)
def test_config_rejects_nonsense(field, value):
    with pytest.raises(ValueError, match=field):
        FailsafeConfig(**{field: value})


@given(
    last_cmd_s=st.floats(0.0, 1e4),
    dt_s=st.floats(-1.0, 1.0),
    streak=st.integers(0, 20),
    timeout_s=st.floats(0.02, 10.0),
)
def test_edge_steady_means_evaluate_changes_nothing(last_cmd_s, dt_s, streak, timeout_s):
    """Where `edge_steady` says a step may be skipped, evaluating it would change nothing; where
    it says it may not, evaluating it switches to HOLD (the only other outcome in EDGE)."""
    cfg = FailsafeConfig(link_timeout_s=timeout_s)
    state = FailsafeState(Mode.EDGE, since_s=0.0, last_cmd_s=last_cmd_s, stream_start_s=0.0)
    t = last_cmd_s + dt_s * timeout_s * 2.0
    inputs = Inputs(t_s=t, armed=True, landed=False, invalid_streak=streak)
    new, transition = evaluate(state, inputs, cfg)
    if edge_steady(state, t, streak, cfg):
        assert new == state and transition is None
    else:
        assert new.mode is Mode.HOLD and transition is not None
