"""One vehicle's trouble stays its own: a fleet of 10 from one edge process and one vehicle
process, vehicle 3 blacked out for 2 s and flooded with invalid commands meanwhile.
Vehicle 3 holds and comes back; meanwhile the other nine keep every deadline, and all the
flight their tracking bound. (Whether K vehicles keep every deadline at all is the capacity
`python -m bench.fleet` measures; this test is about one vehicle's trouble.)"""

from __future__ import annotations

import dataclasses
import itertools
import random
import re
import socket
import threading
import time

import pytest

from edgempc.fleet import fly_fleet, pair_settings
from edgempc.run_settings import resolve
from runlog.reader import read_log
from tests.closed_loop_util import write_mission
from tests.test_fuzz import hostile_datagrams

pytestmark = [pytest.mark.realtime, pytest.mark.timing]  # 22 processes' worth on two cores
K = 10
TROUBLED = 3
BLACKOUT_S = (3.0, 2.0)  # mission time from take-off, length
ONBOARD = ("RIDE_THROUGH", "HOLD")
FLOOD_PER_S = 2000
BURST = 200
FLOOD_S = 1.5


def _flood(out, stop: threading.Event, sent: list[int]) -> None:
    """Hostile datagrams at the troubled vehicle's own UDP port while its link is blacked out:
    from when its edge says the vehicle went quiet, for FLOOD_S."""
    vehicle_log, edge_log = out / "vehicle.log", out / "edge.log"
    quiet = rf"\[{TROUBLED}\] edge: no telemetry"  # a second into the blackout

    def logged(pattern: str) -> bool:
        return edge_log.exists() and re.search(pattern, edge_log.read_text()) is not None

    port = None
    while not stop.wait(0.02) and not (port and logged(quiet)):
        text = vehicle_log.read_text() if vehicle_log.exists() else ""
        found = re.search(rf"sysid {TROUBLED} on \S+, local UDP port (\d+)", text)
        port = port or (int(found.group(1)) if found else None)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    datagrams = itertools.cycle(list(hostile_datagrams(random.Random(5))))
    end_s = time.monotonic() + FLOOD_S
    while port and not stop.wait(BURST / FLOOD_PER_S) and time.monotonic() < end_s:
        for _ in range(BURST):
            sock.sendto(next(datagrams)[1], ("127.0.0.1", port))
            sent[0] += 1
    sock.close()


def test_one_vehicles_blackout_and_flood_move_no_other_vehicles_deadline(tmp_path):
    mission = write_mission(
        tmp_path / "m.toml", name="isolation", kind="circle", takeoff_s=2.0, hover_s=1.0,
        duration_s=8.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip
    settings = resolve(mission=mission, horizon=20, rate_hz=50.0)

    def tweak(sysid, pair):
        if sysid != TROUBLED:
            return pair
        link = dataclasses.replace(pair.link, blackouts_s=(BLACKOUT_S,))
        return dataclasses.replace(pair, link=link)

    out, stop, sent = tmp_path / "fleet", threading.Event(), [0]
    flood = threading.Thread(target=_flood, args=(out, stop, sent), daemon=True)
    flood.start()
    try:
        summaries = fly_fleet(K, out, settings, timeout_s=240, quiet=True, tweak=tweak)
    finally:
        stop.set()
        flood.join(10)
    assert sent[0] >= 5 * BURST  # the flood ran while the link was down
    assert pair_settings(settings, TROUBLED).link.blackouts_s == ()  # only the tweak had one
    period_ms = 1000.0 / 50.0
    by_id = {s["vehicle"]: s for s in summaries}
    troubled = by_id[TROUBLED]
    assert troubled["completed"] is True, troubled.get("reason", troubled.get("error"))
    chain = troubled["failsafe"]["transitions"]
    # It held on its own while the link was down and came back to the edge after.
    took = next(tr for tr in chain if tr["from"] == "EDGE" and tr["to"] in ONBOARD)
    back = next(tr for tr in chain if tr["from"] in ONBOARD and tr["to"] == "EDGE")
    assert back["t_s"] > took["t_s"], chain
    assert sum(troubled["refused"].values()) > sent[0] / 2, troubled["refused"]  # it got there
    # Meanwhile (vehicle time: one clock for the vehicles of one process), and a second after,
    # every other vehicle's command left within a period of its state (a fallback step stands
    # in for a state that came late: that lateness is the vehicle's, not the edge's).
    window_ms = (took["t_s"] * 1e3, (back["t_s"] + 1.0) * 1e3)
    for sysid, s in by_id.items():
        if sysid == TROUBLED:
            continue
        assert s["completed"] is True, (sysid, s.get("reason", s.get("error")))
        assert not [tr for tr in s["failsafe"]["transitions"] if tr["to"] in ONBOARD], sysid
        assert s["tracking"]["max_m"] <= 0.25 and s["tracking"]["rms_m"] <= 0.10, s["tracking"]
        commands = read_log(out / f"vehicle_{sysid}" / "edge.mcap").topic("/edge/command")
        steps_ms = [
            (c["t_send_ns"] - c["t_state_rx_ns"]) / 1e6
            for c in commands
            if window_ms[0] <= c["time_boot_ms"] <= window_ms[1] and not c.get("fallback")
        ]
        assert len(steps_ms) > 0.9 * 50 * (window_ms[1] - window_ms[0]) / 1e3, sysid
        assert max(steps_ms) <= period_ms, (sysid, sorted(steps_ms)[-5:])
