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


def stream(s, t_from, t_to, cfg=CFG, period=0.02, **inputs):
    """Valid commands every `period` from t_from to t_to; the state and the transitions."""
    transitions, t = [], t_from
    while t <= t_to + 1e-9:
        s, tr = run(s, cfg, t_s=t, cmd_arrived=True, **inputs)
        if tr is not None:
            transitions.append(tr)
        t += period
    return s, transitions


def test_after_an_invalid_run_recover_s_counts_from_the_hold_not_the_stream():
    """The valid stream began before the HOLD: it must not count toward the hand-back."""
    s = in_edge(t=1.0)
    s, _ = stream(s, 1.02, 3.0)  # streaming for 2 s
    s, tr = run(s, t_s=3.01, invalid_streak=CFG.max_invalid_streak)
    assert s.mode is Mode.HOLD
    s, trs = stream(s, 3.02, 3.01 + CFG.recover_s - 0.02)
    assert s.mode is Mode.HOLD and trs == []
    s, trs = stream(s, 3.01 + CFG.recover_s, 3.01 + CFG.recover_s + 0.05)
    assert s.mode is Mode.EDGE and len(trs) == 1
    assert trs[0].t_s - 3.01 >= CFG.recover_s


def test_an_invalid_command_in_hold_restarts_the_recover_count():
    s = hold_at(5.0)
    s, _ = stream(s, 5.02, 5.4)
    s, _ = run(s, t_s=5.41, invalid_streak=1)
    s, trs = stream(s, 5.42, 5.41 + CFG.recover_s - 0.01)
    assert s.mode is Mode.HOLD and trs == []
    s, trs = stream(s, 5.41 + CFG.recover_s, 5.5 + CFG.recover_s)
    assert s.mode is Mode.EDGE


def test_no_hand_back_while_the_command_would_leave_the_fence_then_land():
    """The fence-ceiling case: the edge keeps asking to climb through the ceiling."""
    s = in_edge(t=1.0)
    s, tr = run(s, t_s=1.01, cmd_arrived=True, outside_geofence=True)
    assert s.mode is Mode.HOLD
    s, trs = stream(s, 1.03, 1.01 + CFG.hold_timeout_s + 0.1, cmd_leaves_fence=True)
    assert [tr.new for tr in trs] == [Mode.LAND]
    assert trs[0].t_s == pytest.approx(1.01 + CFG.hold_timeout_s, abs=0.021)


def test_the_hold_timer_runs_on_across_flaps():
    """Blackouts of 0.8 s every 1.8 s: each HOLD hands back, but the holds add up to a landing
    after hold_timeout_s of holding in all, not never."""
    cfg = FailsafeConfig(hold_timeout_s=2.0)  # EDGE stints of ~0.75 s: within flap_window_s
    s = in_edge(t=1.0)
    t, modes = 1.0, []
    for _ in range(10):
        s, trs = stream(s, t + 0.02, t + 1.0, cfg)
        modes += [tr.new for tr in trs]
        t += 1.8  # 0.8 s without commands
        s, tr = run(s, cfg, t_s=t)
        modes += [tr.new] if tr else []
        if s.mode is Mode.LAND:
            break
    assert Mode.LAND in modes
    n_holds = modes.count(Mode.HOLD)
    assert 3 <= n_holds <= 6, modes  # each HOLD held ~0.55 s + recover_s: about 2 s in 3-4


def test_an_edge_stint_longer_than_the_flap_window_starts_a_fresh_hold_timer():
    cfg = FailsafeConfig(hold_timeout_s=2.0, flap_window_s=2.0)
    s = hold_at(5.0)
    s, trs = stream(s, 6.5, 7.05, cfg)  # held 1.5 s, then the hand-back
    assert s.mode is Mode.EDGE
    s, _ = stream(s, 7.06, 9.5, cfg)  # ~2.5 s in EDGE >= flap_window_s
    s, tr = run(s, cfg, t_s=9.5 + cfg.link_timeout_s + DT)
    assert s.mode is Mode.HOLD and s.held_s == 0.0
    s, tr = run(s, cfg, t_s=9.5 + cfg.link_timeout_s + 1.5)
    assert s.mode is Mode.HOLD  # 1.5 s of this episode, not 3 s


@st.composite
def input_sequences(draw):
    """Random failsafe inputs at physics-step-like times over 30 s: streams, gaps, invalid runs,
    fence breaches and commands that would leave it."""
    n = draw(st.integers(10, 200))
    steps = draw(
        st.lists(
            st.tuples(
                st.floats(0.001, 0.6),  # time to the next call
                st.booleans(),  # a valid command arrived
                st.integers(0, 15),  # invalid streak
                st.booleans(),  # outside the fence
                st.booleans(),  # the command would leave it
            ),
            min_size=n,
            max_size=n,
        )
    )
    return steps


@given(seq=input_sequences(), recover_s=st.sampled_from([0.0, 0.2, 0.5, 1.0]))
def test_no_hold_shorter_than_recover_s_and_one_hand_back_per_recover_s(seq, recover_s):
    """Whatever comes in: a HOLD that ends in EDGE lasted at least recover_s, so HOLD -> EDGE
    happens at most once per recover_s; and a HOLD ends only in EDGE, LAND or on the ground."""
    cfg = FailsafeConfig(recover_s=recover_s, hold_timeout_s=3.0)
    s, _ = run(FailsafeState(Mode.IDLE), cfg, t_s=0.0, cmd_arrived=True)
    t, hold_start, handbacks = 0.0, None, []
    for dt, arrived, streak, outside, leaves in seq:
        t += dt
        s, tr = run(
            s, cfg, t_s=t, cmd_arrived=arrived and streak == 0, invalid_streak=streak,
            outside_geofence=outside, cmd_leaves_fence=leaves,
        )  # fmt: skip
        if tr is None:
            continue
        if tr.new is Mode.HOLD:
            hold_start = t
        elif tr.old is Mode.HOLD:
            assert tr.new in (Mode.EDGE, Mode.LAND), tr
            if tr.new is Mode.EDGE:
                assert t - hold_start >= recover_s - 1e-9
                assert not outside and not leaves and streak == 0
                handbacks.append(t)
    for a, b in zip(handbacks, handbacks[1:], strict=False):
        assert b - a >= recover_s - 1e-9
