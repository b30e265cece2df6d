"""Which systems may send which commands: one setting (vehicle_sim/settings.py command_access,
failsafe/senders.py), PX4's behaviour by default, signing on top. The vehicle core stepped
directly: every refusal answered (never silence) and nothing changed by it."""

from __future__ import annotations

import dataclasses

import pytest

from failsafe.monitor import FailsafeConfig
from failsafe.senders import CommandAccess
from mavlink_bridge import messages as mm
from mavlink_bridge.messages import CommandAck, CommandLong, Inbound, MavResult, ParamSet
from vehicle_sim.core import VehicleCore
from vehicle_sim.settings import VehicleConfig

EDGE, GCS, STRANGER = (255, 191), (245, 190), (42, 1)
ARM = CommandLong(mm.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0))
TAKEOFF = CommandLong(mm.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 2.0))


def core_with(signing: bool = False, **access) -> VehicleCore:
    cfg = VehicleConfig(command_access=CommandAccess(**access))
    return VehicleCore(cfg, FailsafeConfig(), signing=signing)


def result(core: VehicleCore, msg, sender, signed: bool = False) -> int:
    out = core.handle(core.t_sim_s, Inbound(msg, *sender, t_rx_ns=0, signed=signed)).messages
    return next(m.result for m in out if isinstance(m, CommandAck))


def test_by_default_listed_ground_stations_arm_and_take_off_and_strangers_do_not():
    core = core_with()
    assert result(core, ARM, STRANGER) == MavResult.DENIED and not core.armed
    assert core.counters.refused["unknown_sender"] == 1
    assert result(core, ARM, GCS) == MavResult.ACCEPTED and core.armed
    assert result(core, TAKEOFF, STRANGER) == MavResult.DENIED
    assert result(core, TAKEOFF, GCS) == MavResult.ACCEPTED
    # Reads pass no policy: a stranger may ask for the capabilities.
    ask = CommandLong(mm.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1.0, 0, 0, 0, 0, 0, 0))
    assert result(core, ask, STRANGER) == MavResult.ACCEPTED


def test_arming_for_the_edge_alone_refuses_a_listed_ground_station():
    core = core_with(arming="edge")
    assert result(core, ARM, GCS) == MavResult.DENIED and not core.armed
    assert core.counters.refused["not_allowed"] == 1
    assert result(core, ARM, EDGE) == MavResult.ACCEPTED and core.armed
    assert result(core, TAKEOFF, GCS) == MavResult.ACCEPTED  # modes are still "listed"


def test_any_lets_a_stranger_arm_but_signing_still_needs_a_signature():
    assert result(core_with(arming="any"), ARM, STRANGER) == MavResult.ACCEPTED
    signed = core_with(signing=True, arming="any")
    assert result(signed, ARM, STRANGER) == MavResult.DENIED and not signed.armed
    assert result(signed, ARM, STRANGER, signed=True) == MavResult.ACCEPTED


def test_parameters_none_keeps_every_value_and_answers_with_it():
    core = core_with(parameters="none")
    before = core.fs_cfg.hold_timeout_s
    msg = ParamSet("FS_HOLD_TO_S", 20.0, mm.MAV_PARAM_TYPE_REAL32)
    out = core.handle(0.0, Inbound(msg, *GCS, t_rx_ns=0)).messages
    assert core.fs_cfg.hold_timeout_s == before
    assert out and out[0].value == pytest.approx(before)


def test_an_unknown_access_word_is_a_settings_error():
    with pytest.raises(ValueError, match="command_access.modes"):
        CommandAccess(modes="everyone")  # type: ignore[arg-type]
    assert dataclasses.asdict(CommandAccess())["setpoints"] == "listed"
