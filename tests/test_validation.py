"""Property tests of the vehicle's command validator: it never raises, and what it lets through
is always finite and in range."""

import math

from hypothesis import given
from hypothesis import strategies as st

from failsafe.commands import attitude_refusal
from mavlink_bridge.messages import ATTITUDE_THRUST_MASK, SetAttitudeTarget
from vehicle_sim.inbound import attitude_command
from vehicle_sim.settings import VehicleConfig

CFG = VehicleConfig()


def check_attitude_command(msg, cfg):
    return attitude_refusal(attitude_command(msg), cfg.system_id, cfg.component_id)


anyfloat = st.floats(allow_nan=True, allow_infinity=True, width=32)


@given(
    q=st.tuples(anyfloat, anyfloat, anyfloat, anyfloat),
    thrust=anyfloat,
    mask=st.integers(0, 255),
    target=st.integers(0, 255),
    comp=st.integers(0, 255),
)
def test_validator_is_total_and_sound(q, thrust, mask, target, comp):
    msg = SetAttitudeTarget(
        0, q, thrust, type_mask=mask, target_system=target, target_component=comp
    )
    reason = check_attitude_command(msg, CFG)
    if reason is None:
        assert all(math.isfinite(c) for c in (*q, thrust))
        assert 0.0 <= thrust <= 1.0
        assert 0.9 <= math.sqrt(sum(c * c for c in q)) <= 1.1
        assert mask & (64 | 128 | 32) == 0
        assert target in (0, CFG.system_id) and comp in (0, CFG.component_id)


@given(st.floats(0.0, 1.0), st.floats(-1.0, 1.0))
def test_good_commands_pass(thrust, s):
    c = math.sqrt(1 - s * s)
    msg = SetAttitudeTarget(0, (c, s, 0.0, 0.0), thrust, type_mask=int(ATTITUDE_THRUST_MASK))
    assert check_attitude_command(msg, CFG) is None
