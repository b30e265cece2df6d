"""One vehicle's trouble stays its own: a fleet of 10 from one edge process and one vehicle
process, vehicle 3 blacked out for 2 s and flooded with invalid commands meanwhile.
Vehicle 3 holds and comes back; the other nine keep every deadline and their tracking bound."""

from __future__ import annotations

import dataclasses
import itertools
import random
import re
import socket
import threading
import time

import pytest

from bench.fleet import vehicle_numbers
from edgempc.fleet import fly_fleet, pair_settings
from edgempc.run_settings import resolve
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

    for s in sorted(summaries, key=lambda s: s["vehicle"] != TROUBLED):
        sysid = s["vehicle"]
        assert s["completed"] is True, (sysid, s.get("reason", s.get("error")))
        chain = [(tr["from"], tr["to"]) for tr in s["failsafe"]["transitions"]]
        took_over = [c for c in chain if c[0] == "EDGE" and c[1] in ONBOARD]
        if sysid == TROUBLED:
            # It held on its own while the link was down and came back to the edge after.
            assert took_over and any(c[0] in ONBOARD and c[1] == "EDGE" for c in chain), chain
            assert sum(s["refused"].values()) > sent[0] / 2, s["refused"]  # it reached it
            continue
        assert not took_over, (sysid, chain)
        numbers = vehicle_numbers(out / f"vehicle_{sysid}", period_ms)
        assert numbers["misses"] == 0, (sysid, numbers["step_ms"].max())
        assert s["tracking"]["max_m"] <= 0.25 and s["tracking"]["rms_m"] <= 0.10, s["tracking"]
