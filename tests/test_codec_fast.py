"""The loop's frames by struct (mavlink_bridge/codec_fast.py) against pymavlink's codec: the same
bytes out, and for any datagram in, the same messages, counts and signing state."""

from __future__ import annotations

import math
import random

import pytest

from mavlink_bridge.codec import MavCodec
from mavlink_bridge.messages import (
    Attitude,
    AttitudeTarget,
    Heartbeat,
    LocalPositionNed,
    SetAttitudeTarget,
)
from mavlink_bridge.signing import SigningKey

KEY = SigningKey(bytes(range(1, 33)), link_id=3, unsigned_allowed=frozenset({0}))
OTHER_KEY = SigningKey(bytes(range(2, 34)), link_id=3)
SPECIAL = [0.0, -0.0, 1.0, -1e-30, 3.4e38, math.nan, math.inf, -math.inf]


def _value(rng: random.Random) -> float:
    return rng.choice(SPECIAL) if rng.random() < 0.3 else rng.uniform(-100.0, 100.0)


def _message(rng: random.Random):
    """One of the loop's messages with awkward values: zeros at the end (MAVLink 2 trims them),
    NaN, inf, huge stamps (clamped)."""
    stamp = rng.choice([0, 1, 2**32 + 5, -3, rng.randrange(2**32)])
    v = [_value(rng) for _ in range(8)]
    if rng.random() < 0.3:
        v[-4:] = [0.0] * 4
    match rng.randrange(5):
        case 0:
            return LocalPositionNed(stamp, tuple(v[:3]), tuple(v[3:6]))
        case 1:
            return Attitude(stamp, v[0], v[1], v[2], tuple(v[3:6]))
        case 2:
            return SetAttitudeTarget(
                stamp, tuple(v[:4]), v[4], type_mask=rng.choice([0, 7, 128, 255]),
                target_system=rng.randrange(256), target_component=rng.choice([0, 1, 255]),
                body_rates_frd_radps=tuple(v[5:8]),
            )  # fmt: skip
        case 3:
            return AttitudeTarget(
                stamp, tuple(v[:4]), v[4], type_mask=rng.choice([0, 7, 128, 255]),
                body_rates_frd_radps=tuple(v[5:8]),
            )  # fmt: skip
        case _:
            return Heartbeat(2, 12, 0, 0, 4)  # not one of the loop's: pymavlink's either way


def _pair(sysid: int, signing: SigningKey | None) -> tuple[MavCodec, MavCodec]:
    fast, slow = MavCodec(sysid, 1, signing), MavCodec(sysid, 1, signing, fast=False)
    slow._mav.signing.timestamp = fast._mav.signing.timestamp
    return fast, slow


@pytest.mark.parametrize("signing", [None, KEY], ids=["unsigned", "signed"])
def test_the_fast_frames_are_pymavlinks_byte_for_byte(signing):
    rng = random.Random(1)
    fast, slow = _pair(7, signing)
    for _ in range(2000):
        msg = _message(rng)
        assert fast.encode(msg) == slow.encode(msg)
        assert fast.last_seq == slow.last_seq
        assert fast._mav.signing.timestamp == slow._mav.signing.timestamp


def _mutate(rng: random.Random, data: bytes) -> bytes:
    match rng.randrange(6):
        case 0:  # a flipped bit anywhere, the signature and CRC included
            at = rng.randrange(len(data))
            return data[:at] + bytes((data[at] ^ (1 << rng.randrange(8)),)) + data[at + 1 :]
        case 1:  # cut short
            return data[: rng.randrange(len(data))]
        case 2:  # trailing bytes
            return data + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 5)))
        case 3:  # a length byte that disagrees with the frame
            return data[:1] + bytes((rng.randrange(256),)) + data[2:]
        case 4:  # an incompat flag we do not know
            return data[:2] + bytes((data[2] | 0x02,)) + data[3:]
        case _:
            return data


def _datagrams(rng: random.Random, signing: SigningKey | None, n: int):
    """What may arrive: the peer's own datagrams (one or several frames), replays of them,
    frames signed with another key or not signed, others' system ids (one of them signing
    from a minute and more in the past), and mutations of all."""
    senders = [
        _pair(1, signing)[0],
        _pair(9, signing)[0],  # another system with the key: its own stream
        _pair(1, OTHER_KEY)[0],
        _pair(1, None)[0],
        _pair(5, signing)[0],  # with the key, but its clock 100 s behind: a stale new stream
    ]
    senders[-1]._mav.signing.timestamp -= 10_000_000
    sent: list[bytes] = []
    for _ in range(n):
        pick = rng.random()
        if sent and pick < 0.1:
            yield rng.choice(sent)  # a replay (signed: refused; unsigned: taken again)
            continue
        sender = senders[0] if pick < 0.6 else rng.choice(senders)
        data = b"".join(sender.encode(_message(rng)) for _ in range(rng.choice([1, 2, 2, 3])))
        sent.append(data)
        yield _mutate(rng, data) if rng.random() < 0.3 else data


def _signing_state(codec: MavCodec) -> tuple:
    s = codec._mav.signing
    return (
        dict(s.stream_timestamps), s.timestamp, s.sig_count, s.goodsig_count, s.badsig_count,
        s.reject_count, s.unsigned_count,
    )  # fmt: skip


@pytest.mark.parametrize("signing", [None, KEY], ids=["unsigned", "signed"])
def test_any_datagram_decodes_as_pymavlink_decodes_it(signing):
    """Fuzzed datagrams to a fast and a pymavlink-only receiver: the same messages (NaN
    included), the same counts of what was bad and why, the same signing state after each."""
    rng = random.Random(2)
    fast, slow = _pair(255, signing)
    for i, data in enumerate(_datagrams(rng, signing, 3000)):
        got, want = fast.decode_datagram(data, i), slow.decode_datagram(data, i)
        assert repr(got) == repr(want), data.hex()
        assert fast.stats == slow.stats
        assert _signing_state(fast) == _signing_state(slow)
    # Most datagrams were the peer's own and whole: those went the fast way.
    assert fast.fast_datagrams > 600 and slow.fast_datagrams == 0
    assert sum(fast.stats.bad.values()) > 300  # and the bad ones were pymavlink's to count


def test_a_forged_frame_after_a_good_one_leaves_the_datagram_to_pymavlink():
    """One datagram: a good state frame and a frame signed with another key. Nothing of it
    is taken the fast way, the good frame's timestamp is not kept from it (pymavlink, with the
    codec's repair, decides), and the next good datagram is still taken."""
    peer, stranger = _pair(1, KEY)[0], _pair(1, OTHER_KEY)[0]
    fast, slow = _pair(255, KEY)
    state = LocalPositionNed(10, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0))
    mixed = peer.encode(state) + stranger.encode(state)
    assert repr(fast.decode_datagram(mixed, 0)) == repr(slow.decode_datagram(mixed, 0))
    assert fast.fast_datagrams == 0 and fast.stats.bad == slow.stats.bad
    good = peer.encode(state)
    assert [i.msg for i in fast.decode_datagram(good, 1)] == [state]
    assert fast.fast_datagrams == 1
