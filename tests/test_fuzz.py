"""10^5 hostile datagrams at flood rate into a hovering vehicle over real UDP: nothing breaks,
nothing non-finite is ever applied, it keeps hovering, and every datagram is accounted for."""

import math
import random
import socket
import time

import numpy as np
import pytest

from mavlink_bridge.codec import MavCodec
from mavlink_bridge.messages import SetAttitudeTarget
from runlog.reader import read_log
from tests.closed_loop_util import Pair, wait_for_line, write_mission

pytestmark = pytest.mark.realtime
N_DATAGRAMS = 100_000


def hostile_datagrams(rng: random.Random):
    """(category, bytes) in a seeded mix of every kind of bad input."""
    edge_like = MavCodec(255, 191)  # spoofs the edge's ids
    foreign = MavCodec(42, 1)
    good = edge_like.encode(SetAttitudeTarget(0, (1.0, 0.0, 0.0, 0.0), 0.5))
    bad_values = [math.nan, math.inf, -math.inf, 1e30, -0.5, -1e30]
    for i in range(N_DATAGRAMS):
        kind = i % 7
        if kind == 0:
            yield "random", bytes(rng.randrange(256) for _ in range(rng.randrange(0, 120)))
        elif kind == 1:
            yield "truncated", good[: rng.randrange(1, len(good) - 1)]
        elif kind == 2:
            b = bytearray(good)
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            yield "bitflip", bytes(b)
        elif kind == 3:
            t = rng.choice(bad_values)
            yield "bad_thrust", edge_like.encode(SetAttitudeTarget(0, (1.0, 0.0, 0.0, 0.0), t))
        elif kind == 4:
            q = (rng.choice(bad_values), 0.0, 0.0, 0.0)
            yield "bad_quaternion", edge_like.encode(SetAttitudeTarget(0, q, 0.5))
        elif kind == 5:
            msg = SetAttitudeTarget(0, (1.0, 0.0, 0.0, 0.0), 0.9, target_system=77)
            yield "wrong_target", edge_like.encode(msg)
        else:
            yield "foreign_sysid", foreign.encode(SetAttitudeTarget(0, (1.0, 0.0, 0.0, 0.0), 0.9))


def test_flood_of_hostile_datagrams_while_hovering(tmp_path):
    mission = write_mission(
        tmp_path / "hover.toml",
        name="hover",
        kind="hover",
        duration_s=14.0,
        takeoff_s=2.0,
        hover_s=1.0,
    )
    pair = Pair(tmp_path / "run", mission)
    port = pair.vehicle_port()
    wait_for_line(tmp_path / "run" / "edge.log", r"edge: t=.* hover")  # at 1 m, hovering
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.monotonic()
    sent = 0
    for _, data in hostile_datagrams(random.Random(7)):
        sock.sendto(data, ("127.0.0.1", port))
        sent += 1
    t_fuzz_s = time.monotonic() - t0
    sock.close()
    assert pair.wait_edge() == 0, (tmp_path / "run" / "edge.log").read_text()[-2000:]
    assert pair.stop_vehicle() == 0
    assert "Traceback" not in pair.vehicle_log.read_text()

    v, e = read_log(tmp_path / "run" / "vehicle.mcap"), read_log(tmp_path / "run" / "edge.mcap")
    c = v.topic("/vehicle/counters")[-1]
    edge_sent = e.topic("/edge/result")[-1]["link_sent"]
    # Every datagram is accounted for: read (and then decoded or refused) or dropped by the
    # kernel for a full socket buffer, which the vehicle counts too.
    assert c["datagrams"] + c["kernel_drops"] == sent + edge_sent
    assert c["datagrams"] == c["datagrams_ok"] + c["datagrams_bad"]
    assert sent == N_DATAGRAMS and t_fuzz_s < 30.0
    refused = c["refused"]
    for reason in ("non_finite", "thrust_out_of_range", "wrong_target", "unknown_sender"):
        assert refused.get(reason, 0) > 0, refused
    # Nothing non-finite was ever applied, and the truth never went non-finite.
    for cmd in v.topic("/vehicle/command"):
        assert all(math.isfinite(x) for x in (*cmd["q_ned"], cmd["thrust_norm"]))
        assert 0.0 <= cmd["thrust_norm"] <= 1.0
    truth = v.topic("/vehicle/truth")
    pos = np.array([m["pos_ned_m"] for m in truth])
    assert np.isfinite(pos).all()
    # Still hovering within 0.3 m of the hover point throughout the flood (+1 s either side).
    t = np.array([m["t_vehicle_s"] for m in truth])
    boot = v.topic("/vehicle/clock")[0]["boot_mono_ns"]
    t_start = (t0 * 1e9 - boot) / 1e9  # monotonic is shared on one host
    window = (t >= t_start) & (t <= t_start + t_fuzz_s + 1.0)
    assert window.sum() > 50
    hover_ned = np.array([0.0, 0.0, -1.0])
    assert np.linalg.norm(pos[window] - hover_ned, axis=1).max() <= 0.3
    # And the mission was still flown to the end: landed and disarmed.
    assert e.topic("/edge/result")[-1]["completed"] is True
