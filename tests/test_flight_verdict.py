"""`completed` in summary.json: the edge's word, unless the vehicle's log shows the flight left
its bounds (a geofence breach, an onboard landing)."""

from edgempc.report import flight_verdict

DONE = {"completed": True, "reason": "mission complete"}


def fs(*transitions):
    return {
        "transitions": [
            dict(zip(("t_s", "from", "to", "cause"), t, strict=True)) for t in transitions
        ]
    }


def test_a_clean_flight_and_one_that_recovered_from_a_blackout_are_completed():
    assert flight_verdict(DONE, fs()) == (True, "mission complete")
    recovered = fs((5.0, "EDGE", "HOLD", "no valid edge command for 0.25 s"),
                   (6.0, "HOLD", "EDGE", "valid edge commands streamed for 0.5 s"))  # fmt: skip
    assert flight_verdict(DONE, recovered) == (True, "mission complete")


def test_an_onboard_landing_is_not_completed_and_says_why():
    landed = fs((5.0, "EDGE", "HOLD", "left the geofence (30.0 m radius, 3.0 m high)"),
                (15.0, "HOLD", "LAND", "held for 10.0 s without the edge"))  # fmt: skip
    completed, reason = flight_verdict(DONE, landed)
    assert not completed
    assert reason.startswith("the vehicle's failsafe landed it at t=15.0 s after left the geofence")


def test_a_geofence_breach_is_not_completed_even_if_the_edge_finished():
    breach = fs((5.0, "EDGE", "HOLD", "left the geofence (30.0 m radius, 3.0 m high)"),
                (6.0, "HOLD", "EDGE", "valid edge commands streamed for 0.5 s"))  # fmt: skip
    completed, reason = flight_verdict(DONE, breach)
    assert not completed and "left the geofence" in reason and "t=5.0 s" in reason


def test_an_edge_that_did_not_finish_keeps_its_reason():
    assert flight_verdict({"completed": False, "reason": "x"}, fs()) == (False, "x")
    assert flight_verdict({}, fs())[0] is False
