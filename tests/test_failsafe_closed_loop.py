"""The onboard failsafe over real UDP: blackouts, random and burst loss, and a delay spike.

Blackout and spike windows are in mission time (from take-off), on the edge's side of the link.
The vehicle takes over (RIDE_THROUGH on the edge's plan while it lasts, else HOLD) on time,
keeps its height and hands back once the link is back.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from edgempc.report import summarise
from failsafe.monitor import FailsafeConfig
from runlog.reader import read_log
from tests.closed_loop_util import write_mission

pytestmark = [pytest.mark.realtime, pytest.mark.timing]
FS = FailsafeConfig()
DT = 1 / 400
HOLD_S = 3.0  # the long blackout's hold_timeout_s
LOOP_LAG_S = 4 * DT  # how far behind the wall clock the vehicle's loop is allowed here
ONBOARD = ("RIDE_THROUGH", "HOLD")  # what the vehicle flies without the edge


def fly(tmp_path, mission, *args, expect_rc=0):
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "edgempc.cli",
        "fly",
        "--out",
        str(out),
        "--mission",
        mission,
        *args,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert proc.returncode == expect_rc, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    _, series = summarise(out)
    return out, s, series, read_log(out / "vehicle.mcap"), read_log(out / "edge.mcap")


def truth(v):
    t = np.array([m["t_vehicle_s"] for m in v.topic("/vehicle/truth")])
    z = np.array([-m["pos_ned_m"][2] for m in v.topic("/vehicle/truth")])
    return t, z


def t0_of(e):
    return next(m for m in e.topic("/edge/mission") if m.get("event") == "start")["t0_vehicle_s"]


def check_hold_engagement(s, v, t_from, t_to):
    """The take-over from the edge in [t_from, t_to]: on time after the last applied command."""
    holds = [
        tr
        for tr in s["failsafe"]["transitions"]
        if tr["from"] == "EDGE" and tr["to"] in ONBOARD and t_from <= tr["t_s"] <= t_to
    ]
    assert len(holds) == 1, s["failsafe"]["transitions"]
    t_hold = holds[0]["t_s"]
    applied = [c["t_vehicle_s"] for c in v.topic("/vehicle/command") if c["t_vehicle_s"] <= t_hold]
    assert t_hold - applied[-1] <= FS.link_timeout_s + DT + 1e-6
    return t_hold


def altitude_excursion(v, t_a, t_b):
    t, z = truth(v)
    m = (t >= t_a) & (t <= t_b)
    return np.abs(z[m] - z[m][0]).max()


def test_short_blackouts_in_hover_and_mid_trajectory_hold_then_recover(tmp_path):
    mission = write_mission(
        tmp_path / "m.toml", name="blackouts", kind="circle", takeoff_s=2.0, hover_s=8.0,
        duration_s=16.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip
    windows = [(3.0, 0.3), (5.5, 2.0), (13.0, 0.3), (18.0, 2.0)]  # hover, hover, traj, traj
    flags = [a for w in windows for a in ("--blackout", f"{w[0]}:{w[1]}")]
    out, s, series, v, e = fly(tmp_path, mission, *flags)
    assert s["completed"], s["reason"]
    t0 = t0_of(e)
    back = [
        tr for tr in s["failsafe"]["transitions"] if tr["from"] in ONBOARD and tr["to"] == "EDGE"
    ]
    assert len(back) == len(windows)
    err = np.linalg.norm(series["pos_m"] - series["ref_m"], axis=1)
    tm = series["t_mission_s"]
    for (start, length), tr_back in zip(windows, back, strict=True):
        t_hold = check_hold_engagement(s, v, t0 + start, t0 + start + length + 0.3)
        assert tr_back["t_s"] > t0 + start + length  # only once the link is back
        assert altitude_excursion(v, t_hold, tr_back["t_s"]) <= 0.3
        # Tracking error back under 0.25 m within 3 s of the hand-back (and staying there).
        m_back = tr_back["t_s"] - t0
        settle = (tm >= m_back + 3.0) & (tm <= m_back + 4.0)
        assert settle.any() and err[settle].max() < 0.25, (start, err[settle].max())
    # Never below 0.2 m between the end of take-off and the start of the landing.
    t, z = truth(v)
    airborne = (t >= t0 + 2.5) & (t <= t0 + 26.0)
    assert z[airborne].min() > 0.2


def test_a_blackout_longer_than_the_hold_mid_trajectory_lands_and_disarms(tmp_path):
    # hold_timeout_s cut to 3 s (the rule is the same for any value; it is what the test waits).
    fs = tmp_path / "fs.toml"
    fs.write_text(f"hold_timeout_s = {HOLD_S}\n")
    mission = write_mission(
        tmp_path / "m.toml", name="long_blackout", kind="circle", takeoff_s=2.0, hover_s=1.0,
        duration_s=15.0,
    )  # fmt: skip
    out, s, series, v, e = fly(
        tmp_path, mission, "--blackout", "6:10", "--failsafe-config", str(fs), expect_rc=3
    )
    chain = [(tr["from"], tr["to"]) for tr in s["failsafe"]["transitions"]]
    assert chain[-5:] == [
        ("EDGE", "RIDE_THROUGH"),
        ("RIDE_THROUGH", "HOLD"),
        ("HOLD", "LAND"),
        ("LAND", "LANDED"),
        ("LANDED", "DISARMED"),
    ]
    t0 = t0_of(e)
    t_take = check_hold_engagement(s, v, t0 + 6.0, t0 + 6.5)
    t_hold = next(tr["t_s"] for tr in s["failsafe"]["transitions"] if tr["to"] == "HOLD")
    # The edge's last plan flown to its end, that end for link_timeout_s (within a physics
    # step), then HOLD for hold_timeout_s.
    last_plan = [p for p in v.topic("/vehicle/plan") if p["t_vehicle_s"] < t_take][-1]
    assert last_plan["end_s"] - last_plan["t0_s"] == pytest.approx(FS.plan_length_s)
    assert 0.0 <= t_hold - (last_plan["end_s"] + FS.link_timeout_s) <= DT + 1e-6
    t_land = next(tr["t_s"] for tr in s["failsafe"]["transitions"] if tr["to"] == "LAND")
    assert t_land - t_hold == pytest.approx(HOLD_S, abs=0.01)
    assert altitude_excursion(v, t_take, t_land) <= 0.3
    assert v.topic("/vehicle/truth")[-1]["landed"] is True
    assert "failsafe landed it" in s["reason"] and "disarmed" in s["reason"]
    assert s["completed"] is False
    t, z = truth(v)
    assert z[(t >= t0 + 2.5) & (t <= t_land)].min() > 0.2


def test_thirty_percent_loss_each_way_flies_the_circle_without_a_take_over(tmp_path):
    circle = write_mission(tmp_path / "c.toml", name="circle12", kind="circle", duration_s=12.0)
    out, s, *_ = fly(
        tmp_path, circle, "--uplink-loss", "0.3", "--downlink-loss", "0.3", "--seed", "3"
    )
    assert s["completed"], s["reason"]
    assert not [tr for tr in s["failsafe"]["transitions"] if tr["to"] in ONBOARD]
    assert s["tracking"]["max_m"] <= 0.25
    assert 0.25 < s["commands_lost"] / s["commands"] < 0.35


def test_burst_loss_holds_only_in_bursts_longer_than_the_timeout(tmp_path):
    circle = write_mission(tmp_path / "c.toml", name="circle15", kind="circle", duration_s=15.0)
    link = tmp_path / "link.toml"
    link.write_text(
        "seed = 5\n[downlink.burst]\np_good_to_bad = 0.02\np_bad_to_good = 0.08\n"
        "loss_good = 0.0\nloss_bad = 1.0\n"
    )
    out, s, series, v, e = fly(tmp_path, circle, "--link-config", str(link))
    assert s["completed"], s["reason"]
    applied = np.array([c["t_vehicle_s"] for c in v.topic("/vehicle/command")])
    gaps = [
        (a, b)
        for a, b in zip(applied[:-1], applied[1:], strict=True)
        if b - a > FS.link_timeout_s + DT
    ]
    transitions = s["failsafe"]["transitions"]
    holds = [tr["t_s"] for tr in transitions if tr["from"] == "EDGE" and tr["to"] in ONBOARD]
    assert gaps, "the seed should give at least one burst longer than the timeout"

    def mode_at(t):
        return [tr["to"] for tr in transitions if tr["t_s"] <= t][-1]

    # Every burst longer than the timeout ends with the vehicle on its own (it took over in
    # that gap, on time, or was still on its own from the previous one) ...
    for a, b in gaps:
        assert mode_at(b - 1e-6) in ONBOARD, (a, b)
        entered = [h for h in holds if a < h < b]
        if entered:
            # A command counts from the physics step that handles it: one step after its
            # arrival stamp, or a few earlier when the loop runs behind the wall clock (it may,
            # by up to max_catchup_s, before sim time slips; 4.1 ms seen on a loaded CI run).
            # Never late: the timeout fires within a step of its due time.
            assert a + FS.link_timeout_s - LOOP_LAG_S < entered[0]
            assert entered[0] <= a + FS.link_timeout_s + DT + 1e-6
    # ... and every take-over began inside such a burst: none without one.
    for h in holds:
        assert any(a < h < b for a, b in gaps), h


def test_a_500ms_delay_spike_is_refused_as_stale_not_flown_late(tmp_path):
    mission = write_mission(
        tmp_path / "m.toml", name="spike", kind="circle", takeoff_s=2.0, hover_s=1.0,
        duration_s=10.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip
    out, s, series, v, e = fly(tmp_path, mission, "--delay-spike", "6:1:500")
    assert s["completed"], s["reason"]
    assert s["refused"].get("stale", 0) >= 40  # ~1 s of 50 Hz commands arrive 0.5 s late
    ages = [c["L_total_ms"] for c in v.topic("/vehicle/command")]
    assert max(ages) <= FS.max_command_age_s * 1000  # nothing was applied late
    t0 = t0_of(e)
    check_hold_engagement(s, v, t0 + 6.0, t0 + 7.0)
