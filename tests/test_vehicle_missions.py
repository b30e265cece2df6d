"""The mission protocol as PX4 speaks it and AUTO.MISSION flown on board, with the vehicle core
stepped directly (no socket): upload and download of MISSION_ITEM_INT, the float fallback, fence
and rally plans answered, clear, strangers refused, FTP refused at once, and a 4-waypoint mission
flown by the hold controller with every item reached within its acceptance radius."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from failsafe.monitor import FailsafeConfig
from geometry import geodetic
from mavlink_bridge import messages as mm
from mavlink_bridge.messages import (
    CommandAck,
    CommandLong,
    FileTransfer,
    Inbound,
    MavResult,
    MissionAck,
    MissionClearAll,
    MissionCount,
    MissionCurrent,
    MissionItem,
    MissionItemReached,
    MissionRequest,
    MissionRequestList,
)
from vehicle_sim import dynamics, ftp, px4
from vehicle_sim.core import VehicleCore
from vehicle_sim.settings import VehicleConfig

GCS, STRANGER = (245, 190), (42, 1)
ARM = CommandLong(mm.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0))
# 4 waypoints (north, east, height above home in m): a 3 m square at 2 m, then back at 2.5 m.
SQUARE = [(3.0, 0.0, 2.0), (3.0, 3.0, 2.0), (0.0, 3.0, 2.0), (0.0, 0.0, 2.5)]


def send(core: VehicleCore, msg, sender=GCS) -> list:
    return core.handle(core.t_sim_s, Inbound(msg, sender[0], sender[1], t_rx_ns=0)).messages


def waypoint_items(core: VehicleCore, points=SQUARE) -> list[MissionItem]:
    items = []
    for i, (n, e, h) in enumerate(points):
        lat, lon, _ = geodetic.ned_to_geodetic((n, e, 0.0), core.origin)
        items.append(
            MissionItem(
                i, mm.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mm.MAV_CMD_NAV_WAYPOINT,
                (0.0, 0.0, 0.0, float("nan")), geodetic.e7(lat), geodetic.e7(lon), h,
                current=int(i == 0),
            )
        )  # fmt: skip
    return items


def upload(core: VehicleCore, items: list[MissionItem], sender=GCS, mission_type=0) -> list:
    """As a ground station uploads: MISSION_COUNT, then each item the vehicle asks for."""
    out = send(core, MissionCount(len(items), mission_type, 1, 1), sender)
    replies = list(out)
    while out and isinstance(out[-1], MissionRequest):
        item = items[out[-1].seq]
        out = send(core, MissionItem(**{**item.__dict__, "mission_type": mission_type}), sender)
        replies += out
    return replies


def download(core: VehicleCore, mission_type=0, as_int=True, sender=GCS) -> list:
    (count,) = send(core, MissionRequestList(mission_type), sender)
    assert isinstance(count, MissionCount) and count.mission_type == mission_type
    got = []
    for seq in range(count.count):
        (item,) = send(core, MissionRequest(seq, mission_type, as_int, 1, 1), sender)
        got.append(item)
    send(core, MissionAck(0, mission_type, 1, 1), sender)
    return got


def test_empty_plans_of_every_type_are_answered_with_a_count_of_zero():
    core = VehicleCore(VehicleConfig(), FailsafeConfig())
    for t in (mm.MAV_MISSION_TYPE_MISSION, mm.MAV_MISSION_TYPE_FENCE, mm.MAV_MISSION_TYPE_RALLY):
        assert send(core, MissionRequestList(t)) == [MissionCount(0, t, *GCS)]


def test_a_mission_uploaded_comes_back_the_same_in_int_and_float_form_and_clears():
    core = VehicleCore(VehicleConfig(), FailsafeConfig())
    items = waypoint_items(core)
    replies = upload(core, items)
    asks = [m.seq for m in replies if isinstance(m, MissionRequest)]
    assert asks == [0, 1, 2, 3] and all(m.as_int for m in replies if isinstance(m, MissionRequest))
    assert isinstance(replies[-1], MissionAck) and replies[-1].type == mm.MAV_MISSION_ACCEPTED
    got = download(core)
    assert [(m.x, m.y, m.z, m.command, m.frame) for m in got] == [
        (m.x, m.y, m.z, m.command, m.frame) for m in items
    ]
    floats = download(core, as_int=False)
    assert all(not m.as_int and m.frame == mm.MAV_FRAME_GLOBAL_RELATIVE_ALT for m in floats)
    assert floats[1].x == pytest.approx(items[1].x / 1e7, abs=1e-9)
    assert core.stream_message(mm.MSG_ID_MISSION_CURRENT) == MissionCurrent(0, 4)
    # Fence and rally plans are kept apart from the mission.
    upload(core, items[:2], mission_type=mm.MAV_MISSION_TYPE_RALLY)
    assert send(core, MissionRequestList(2)) == [MissionCount(2, 2, *GCS)]
    assert send(core, MissionRequestList(0)) == [MissionCount(4, 0, *GCS)]
    ack = send(core, MissionClearAll(mm.MAV_MISSION_TYPE_ALL))
    assert ack == [MissionAck(mm.MAV_MISSION_ACCEPTED, 255, *GCS)]
    assert send(core, MissionRequestList(0)) == [MissionCount(0, 0, *GCS)]
    assert send(core, MissionRequestList(2)) == [MissionCount(0, 2, *GCS)]


def test_a_bad_item_ends_the_upload_and_keeps_the_old_mission():
    core = VehicleCore(VehicleConfig(), FailsafeConfig())
    items = waypoint_items(core)
    upload(core, items)
    bad = list(items)
    bad[2] = MissionItem(**{**items[2].__dict__, "frame": mm.MAV_FRAME_LOCAL_NED})
    replies = upload(core, bad[:3])
    assert replies[-1] == MissionAck(mm.MAV_MISSION_UNSUPPORTED_FRAME, 0, *GCS)
    assert len(download(core)) == 4
    # An item out of turn is asked for again.
    send(core, MissionCount(2, 0, 1, 1))
    assert send(core, items[1]) == [MissionRequest(0, 0, True, *GCS)]


def test_a_stranger_may_read_the_mission_but_not_write_it():
    core = VehicleCore(VehicleConfig(), FailsafeConfig())
    upload(core, waypoint_items(core))
    assert len(download(core, sender=STRANGER)) == 4
    assert upload(core, waypoint_items(core)[:1], sender=STRANGER) == [
        MissionAck(mm.MAV_MISSION_DENIED, 0, *STRANGER)
    ]
    assert send(core, MissionClearAll(0), STRANGER)[0].type == mm.MAV_MISSION_DENIED
    assert len(download(core)) == 4


def test_ftp_is_refused_at_once_with_a_nak_and_not_claimed_in_the_capabilities():
    core = VehicleCore(VehicleConfig(), FailsafeConfig())
    open_ro = struct.pack("<HBBBBBBI", 7, 0, 4, 0, 0, 0, 0, 0) + b"@PARAM/param.pck"
    (reply,) = send(core, FileTransfer(open_ro, 1, 1))
    seq, _session, opcode, size, req_opcode = struct.unpack_from("<HBBBB", reply.payload)
    assert (seq, opcode, size, req_opcode) == (8, ftp.OP_NAK, 1, 4)
    assert reply.payload[12] == ftp.ERR_UNKNOWN_COMMAND and reply.target_system == GCS[0]
    caps = core.autopilot_version().capabilities
    assert not caps & mm.MAV_PROTOCOL_CAPABILITY_FTP
    assert caps & mm.MAV_PROTOCOL_CAPABILITY_MISSION_INT


def fly_mission(core: VehicleCore, seconds: float) -> tuple[list, list[np.ndarray]]:
    """(MISSION_ITEM_REACHED sent, the position each was decided at: the step's start)."""
    out, track = [], []
    for _ in range(int(seconds * core.p.physics_rate_hz)):
        before = core.state[dynamics.POS].copy()
        reached = [m for m in core.step().messages if isinstance(m, MissionItemReached)]
        out += reached
        track += [before] * len(reached)
        if core.modes.requested is px4.Requested.LOITER:
            break
    return out, track


def test_auto_mission_takes_off_and_reaches_every_waypoint_then_loiters():
    core = VehicleCore(VehicleConfig(), FailsafeConfig())
    items = waypoint_items(core)
    upload(core, items)
    send(core, ARM)
    set_mode = CommandLong(mm.MAV_CMD_DO_SET_MODE, (1.0, 4.0, 4.0, 0, 0, 0, 0))
    out = send(core, set_mode)
    assert next(m for m in out if isinstance(m, CommandAck)).result == MavResult.ACCEPTED
    assert core.flight_mode() == px4.AUTO_MISSION
    reached, at = fly_mission(core, 40.0)
    assert [m.seq for m in reached] == [0, 1, 2, 3]
    for pos, (n, e, h) in zip(at, SQUARE, strict=True):
        # 0.4 m acceptance, plus the items' 1e-7 deg quantisation (about 1.1 cm).
        assert np.linalg.norm(pos - np.array([n, e, -h])) < 0.4 + 0.015
    assert core.flight_mode() == px4.AUTO_LOITER and not core.landed


def test_auto_mission_needs_a_mission_and_an_armed_vehicle():
    core = VehicleCore(VehicleConfig(), FailsafeConfig())
    start = CommandLong(mm.MAV_CMD_MISSION_START)
    send(core, ARM)
    assert next(m for m in send(core, start) if isinstance(m, CommandAck)).result == 2
    core2 = VehicleCore(VehicleConfig(), FailsafeConfig())
    upload(core2, waypoint_items(core2))
    assert next(m for m in send(core2, start) if isinstance(m, CommandAck)).result == 2
