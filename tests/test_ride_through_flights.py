"""Blackouts flown in lockstep in one process (fast tier: no socket, no child, no wall clock):
the vehicle rides through on the edge's last plan, then holds, then lands, as the failsafe's
rules say, and tracks the mission through a blackout as long as the plan. bench.blackout
flies the same cells for the table."""

from __future__ import annotations

import dataclasses

import pytest

from bench.blackout import fly_blackout, settings_for
from edgempc.inprocess import fly_in_process
from edgempc.report import summarise
from failsafe.monitor import FailsafeConfig
from runlog.reader import read_log

FS = FailsafeConfig()
START_S = 12.0  # mid-circle: the trajectories begin at 7 s


def test_a_two_second_blackout_mid_circle_is_ridden_through(tmp_path):
    off = fly_blackout(tmp_path / "off", "circle", START_S, 2.0, "off")
    rode = fly_blackout(tmp_path / "on", "circle", START_S, 2.0, "cascaded")
    assert off["completed"] and rode["completed"]
    assert off["max_m"] > 0.5  # held where the link died, the circle moving on
    assert rode["max_m"] <= 0.15, rode
    assert rode["hold_s"] == 0.0 and rode["modes"] == ["RIDE_THROUGH", "EDGE", "DISARMED"]


def test_a_short_blackout_costs_no_hold(tmp_path):
    r = fly_blackout(tmp_path / "r", "circle", START_S, 0.3, "cascaded")
    assert r["completed"] and r["max_m"] <= 0.05, r
    assert "HOLD" not in r["modes"] and r["ride_through_s"] > 0.0
    # The commands that carried a plan are joined to their arrival like the others (by their
    # own MAVLink seq): none counts as lost but the one answer the blackout swallowed.
    summary, _ = summarise(tmp_path / "r")
    assert summary["commands_lost"] <= 1, summary["commands_lost"]


def test_a_fast_circle_one_second_blackout(tmp_path):
    r = fly_blackout(tmp_path / "r", "fast_circle", START_S, 1.0, "cascaded")
    assert r["completed"] and r["max_m"] <= 0.3, r


def test_the_light_mpc_rides_a_two_second_blackout_through_too(tmp_path):
    r = fly_blackout(tmp_path / "r", "circle", START_S, 2.0, "light_mpc")
    assert r["completed"] and r["max_m"] <= 0.15, r
    assert r["hold_s"] == 0.0


def test_a_blackout_longer_than_the_plan_rides_its_length_then_holds(tmp_path):
    off = fly_blackout(tmp_path / "off", "circle", START_S, 5.0, "off")
    rode = fly_blackout(tmp_path / "on", "circle", START_S, 5.0, "cascaded")
    assert rode["modes"][:3] == ["RIDE_THROUGH", "HOLD", "EDGE"], rode
    vehicle = read_log(tmp_path / "on" / "vehicle.mcap")
    tr = vehicle.topic("/vehicle/failsafe")
    t_rt = next(m["t_vehicle_s"] for m in tr if m["to"] == "RIDE_THROUGH")
    t_hold = next(m["t_vehicle_s"] for m in tr if m["to"] == "HOLD")
    last_plan = [p for p in vehicle.topic("/vehicle/plan") if p["t_vehicle_s"] < t_rt][-1]
    # The last plan flown to its end, that end for link_timeout_s, then HOLD (within a step).
    assert last_plan["end_s"] - last_plan["t0_s"] == pytest.approx(FS.plan_length_s)
    assert t_hold == pytest.approx(last_plan["end_s"] + FS.link_timeout_s, abs=0.003)
    # The HOLD that follows is bounded as the HOLD without ride-through is: no worse.
    assert rode["max_m"] <= off["max_m"] and rode["rms_during_m"] <= off["rms_during_m"]


def test_a_thirty_second_blackout_still_lands_and_disarms_after_hold_timeout_s(tmp_path):
    settings = settings_for("circle", START_S, 30.0, "cascaded", duration_s=30.0)
    flight = fly_in_process(settings, tmp_path, progress=lambda _line: None)
    vehicle = read_log(tmp_path / "vehicle.mcap")
    chain = [(m["from"], m["to"], m["t_vehicle_s"]) for m in vehicle.topic("/vehicle/failsafe")]
    assert [c[:2] for c in chain[-5:]] == [
        ("EDGE", "RIDE_THROUGH"),
        ("RIDE_THROUGH", "HOLD"),
        ("HOLD", "LAND"),
        ("LAND", "LANDED"),
        ("LANDED", "DISARMED"),
    ], chain
    assert chain[-3][2] - chain[-4][2] == pytest.approx(FS.hold_timeout_s, abs=0.003)
    assert -vehicle.topic("/vehicle/truth")[-1]["pos_ned_m"][2] < 0.05  # on the ground
    assert not flight.result.completed


def test_compiled_and_python_physics_fly_the_same_ride_through(tmp_path):
    """The compiled period runs in EDGE only: RIDE_THROUGH and HOLD go step by step, and the
    flight is the one the Python truth model flies, to rounding."""
    base = settings_for("circle", 9.0, 2.5, "cascaded", duration_s=6.0)
    truths, counters = {}, {}
    for physics in ("compiled", "python"):
        s = dataclasses.replace(base, lockstep=dataclasses.replace(base.lockstep, physics=physics))
        fly_in_process(s, tmp_path / physics, progress=lambda _line: None)
        log = read_log(tmp_path / physics / "vehicle.mcap")
        truths[physics] = log.topic("/vehicle/truth")
        counters[physics] = log.topic("/vehicle/counters")
    a, b = truths["compiled"], truths["python"]
    assert len(a) == len(b) > 1000
    assert {m["mode"] for m in a} >= {"EDGE", "RIDE_THROUGH", "HOLD"}
    worst = max(
        max(abs(x - y) for x, y in zip(ma["pos_ned_m"], mb["pos_ned_m"], strict=True))
        for ma, mb in zip(a, b, strict=True)
    )
    assert worst <= 1e-9
    assert [m["mode"] for m in a] == [m["mode"] for m in b]
    # The compiled path did the EDGE stretches and none of the ride-through: over the seconds
    # spent wholly in RIDE_THROUGH or HOLD the compiled step count stands still.
    onboard = [m["t_vehicle_s"] for m in a if m["mode"] in ("RIDE_THROUGH", "HOLD")]
    c = [m for m in counters["compiled"] if onboard[0] + 0.1 < m["t_vehicle_s"] < onboard[-1]]
    assert len(c) >= 2 and c[0]["compiled_steps"] == c[-1]["compiled_steps"]
    assert c[-1]["steps"] > c[0]["steps"]
    assert counters["compiled"][-1]["compiled_steps"] > 0.5 * counters["compiled"][-1]["steps"]
    assert counters["python"][-1]["compiled_steps"] == 0
