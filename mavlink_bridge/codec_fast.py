"""The loop's own frames packed and parsed with struct alone, beside pymavlink's generic codec.

Every control period the vehicle sends its state (LOCAL_POSITION_NED and ATTITUDE) and the edge
answers with SET_ATTITUDE_TARGET, which the vehicle echoes as it applies it (ATTITUDE_TARGET).
pymavlink's parser walks a datagram byte-stage by byte-stage in Python, on the edge's path
from a state's arrival to its command, and its packer on the vehicle's from a tick to its
state; here each is a few struct calls (`python -m bench.micro`, rows `codec state in` and
`codec command out`, struct against pymavlink in the same run).

Here a datagram is taken only if every frame in it is one of those four, whole, with its CRC
right and, where the codec has a key, signed with it on a timestamp pymavlink would accept;
then the signing state moves on exactly as pymavlink moves it. Anything else (another
message, a bad CRC or signature, a replay, a truncated frame, trailing bytes, a frame unsigned
or signed where it should not be) is left to pymavlink, which counts and names what is wrong:
`parse` returns None without having changed anything. Both ways give the same bytes and the
same messages (tests/test_codec_fast.py, against pymavlink, signed and unsigned, with fuzzed
datagrams).
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Callable
from dataclasses import dataclass

from fastcrc import crc16
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.messages import (
    Attitude,
    AttitudeTarget,
    LocalPositionNed,
    Message,
    SetAttitudeTarget,
)

_MAGIC = 0xFD
_FLAG_SIGNED = 0x01
_HEADER = struct.Struct("<BBBBBBBHB")  # magic len incompat compat seq sysid compid msgid(24 bit)
_HEADER_LEN = 10
_CRC = struct.Struct("<H")
_SIGNATURE_LEN = 13  # link id, 48-bit timestamp, 6 bytes of SHA-256
_STAMP = struct.Struct("<IH")  # the signing timestamp, low and high part
_STAMP_OUT = struct.Struct("<BQ")  # link id and timestamp as pymavlink packs them (first 7 bytes)
# pymavlink accepts a new stream's first timestamp up to this far (10 µs units) behind its own.
_NEW_STREAM_BEHIND = 6000 * 1000
_mcrf4xx = crc16.mcrf4xx
_UINT32_MAX = 2**32 - 1


@dataclass(frozen=True)
class _Kind:
    msg_id: int
    crc_extra: int
    payload: struct.Struct  # the fields in wire order, from pymavlink's own message class
    build: Callable[[tuple], Message]


def _local_position(f: tuple) -> LocalPositionNed:
    return LocalPositionNed(f[0], (f[1], f[2], f[3]), (f[4], f[5], f[6]))


def _attitude(f: tuple) -> Attitude:
    return Attitude(f[0], f[1], f[2], f[3], (f[4], f[5], f[6]))


def _set_attitude_target(f: tuple) -> SetAttitudeTarget:
    # wire order: time_boot_ms, q[4], body rates[3], thrust, target system, component, type_mask
    return SetAttitudeTarget(
        time_boot_ms=f[0],
        q_ned=(f[1], f[2], f[3], f[4]),
        thrust_norm=f[8],
        type_mask=f[11],
        target_system=f[9],
        target_component=f[10],
        body_rates_frd_radps=(f[5], f[6], f[7]),
    )


def _attitude_target(f: tuple) -> AttitudeTarget:
    # wire order: time_boot_ms, q[4], body rates[3], thrust, type_mask
    return AttitudeTarget(
        time_boot_ms=f[0],
        q_ned=(f[1], f[2], f[3], f[4]),
        thrust_norm=f[8],
        type_mask=f[9],
        body_rates_frd_radps=(f[5], f[6], f[7]),
    )


def _kind(cls, build) -> _Kind:
    return _Kind(cls.id, cls.crc_extra, cls.unpacker, build)


KINDS = {
    k.msg_id: k
    for k in (
        _kind(mavlink2.MAVLink_local_position_ned_message, _local_position),
        _kind(mavlink2.MAVLink_attitude_message, _attitude),
        _kind(mavlink2.MAVLink_set_attitude_target_message, _set_attitude_target),
        _kind(mavlink2.MAVLink_attitude_target_message, _attitude_target),
    )
}


def clamp_u32(x: int) -> int:
    return max(0, min(_UINT32_MAX, int(x)))


def payload_of(msg: Message) -> tuple[_Kind, bytes] | None:
    """The message's kind and full payload, if it is one of the loop's (else None: pymavlink's
    to encode), its values taken as codec.MavCodec takes them for pymavlink's encoders."""
    match msg:
        case LocalPositionNed():
            kind = KINDS[32]
            return kind, kind.payload.pack(
                clamp_u32(msg.time_boot_ms), *map(float, msg.pos_ned_m),
                *map(float, msg.vel_ned_mps),
            )  # fmt: skip
        case Attitude():
            kind = KINDS[30]
            return kind, kind.payload.pack(
                clamp_u32(msg.time_boot_ms), float(msg.roll_rad), float(msg.pitch_rad),
                float(msg.yaw_rad), *map(float, msg.rates_frd_radps),
            )  # fmt: skip
        case SetAttitudeTarget():
            kind = KINDS[82]
            return kind, kind.payload.pack(
                clamp_u32(msg.time_boot_ms), *(float(c) for c in msg.q_ned),
                *map(float, msg.body_rates_frd_radps), float(msg.thrust_norm),
                msg.target_system, msg.target_component, int(msg.type_mask),
            )  # fmt: skip
        case AttitudeTarget():
            kind = KINDS[83]
            return kind, kind.payload.pack(
                clamp_u32(msg.time_boot_ms), *(float(c) for c in msg.q_ned),
                *map(float, msg.body_rates_frd_radps), float(msg.thrust_norm),
                int(msg.type_mask),
            )  # fmt: skip
    return None


def pack(mav: mavlink2.MAVLink, kind: _Kind, payload: bytes) -> bytes:
    """One MAVLink 2 frame as pymavlink's `_pack` makes it, with `mav`'s sequence number, ids
    and signing (whose timestamp it advances; the caller advances the sequence number)."""
    size = len(payload)
    while size > 1 and payload[size - 1] == 0:  # MAVLink 2 drops trailing zeros (not the first)
        size -= 1
    signing = mav.signing
    flags = _FLAG_SIGNED if signing.sign_outgoing else 0
    msg_id = kind.msg_id
    header = _HEADER.pack(
        _MAGIC, size, flags, 0, mav.seq, mav.srcSystem, mav.srcComponent,
        msg_id & 0xFFFF, msg_id >> 16,
    )  # fmt: skip
    frame = header + payload[:size]
    crc = _mcrf4xx(bytes((kind.crc_extra,)), _mcrf4xx(frame[1:], 0xFFFF))
    frame += _CRC.pack(crc)
    if flags:
        frame += _STAMP_OUT.pack(signing.link_id, signing.timestamp)[:7]
        frame += hashlib.sha256(signing.secret_key + frame).digest()[:6]
        signing.timestamp += 1
    return frame


@dataclass(frozen=True)
class Parsed:
    """One frame taken by `parse`: what codec._parse makes an Inbound of."""

    msg: Message
    sysid: int
    compid: int
    seq: int
    signed: bool
    link_id: int | None


def parse(mav: mavlink2.MAVLink, data: bytes) -> list[Parsed] | None:
    """Every frame of one datagram, if all are the loop's own and pymavlink would take each
    as it is; then `mav`'s signing state has moved on as pymavlink's would. Else None, with
    nothing changed: the datagram is pymavlink's to parse (and to count what is wrong)."""
    signing = mav.signing
    key = signing.secret_key
    streams: dict[tuple[int, int, int], int] = {}  # stream timestamps taken so far
    newest = signing.timestamp
    out: list[Parsed] = []
    end, at = len(data), 0
    while at < end:
        if end - at < _HEADER_LEN + 2 or data[at] != _MAGIC:
            return None
        _, size, flags, _, seq, sysid, compid, low, high = _HEADER.unpack_from(data, at)
        kind = KINDS.get(low | (high << 16))
        if kind is None or size == 0 or size > kind.payload.size or flags & ~_FLAG_SIGNED:
            return None
        signed = bool(flags)
        if signed != (key is not None):  # unsigned with a key, or signed without: pymavlink's
            return None
        body_end = at + _HEADER_LEN + size
        frame_end = body_end + 2 + (_SIGNATURE_LEN if signed else 0)
        if frame_end > end:
            return None
        crc = _mcrf4xx(bytes((kind.crc_extra,)), _mcrf4xx(data[at + 1 : body_end], 0xFFFF))
        if crc != _CRC.unpack_from(data, body_end)[0]:
            return None
        link_id = None
        if signed:
            link_id = data[body_end + 2]
            low_ts, high_ts = _STAMP.unpack_from(data, body_end + 3)
            stamp = low_ts + (high_ts << 32)
            stream = (link_id, sysid, compid)
            last = streams.get(stream, signing.stream_timestamps.get(stream))
            if last is not None and stamp <= last:
                return None  # a replay
            if last is None and stamp + _NEW_STREAM_BEHIND < newest:
                return None  # a new stream too far in the past
            digest = hashlib.sha256(key + data[at : frame_end - 6]).digest()[:6]
            if digest != data[frame_end - 6 : frame_end]:
                return None
            streams[stream] = stamp
            newest = max(newest, stamp)
        payload = data[at + _HEADER_LEN : body_end]
        if size < kind.payload.size:
            payload += bytes(kind.payload.size - size)
        msg = kind.build(kind.payload.unpack(payload))
        out.append(Parsed(msg, sysid, compid, seq, signed, link_id))
        at = frame_end
    if not out:
        return None
    if streams:
        signed = sum(p.signed for p in out)
        signing.stream_timestamps.update(streams)
        signing.timestamp = newest
        signing.sig_count += signed
        signing.goodsig_count += signed
    return out
