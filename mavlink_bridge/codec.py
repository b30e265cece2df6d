"""Pure MAVLink 2 codec: our dataclasses <-> bytes on the wire, with no socket.

MAVLink 2 is chosen by importing the v2.0 `common` dialect module directly: no `mavutil`, no
MAVLINK20 environment variable, no module globals. Decoding is datagram-at-a-time: a UDP datagram
is a whole unit, so whatever a datagram leaves half-parsed is counted as truncated and dropped
instead of being glued onto the next datagram.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import codec_fast
from mavlink_bridge.codec_fast import clamp_u32 as _clamp_u32
from mavlink_bridge.codec_inbound import from_mavlink
from mavlink_bridge.codec_trajectory import trajectory_encode
from mavlink_bridge.messages import (
    Attitude,
    AttitudeTarget,
    AutopilotVersion,
    CommandAck,
    CommandInt,
    CommandLong,
    DecodeStats,
    ExtendedSysState,
    FileTransfer,
    GlobalPositionInt,
    GpsRawInt,
    Heartbeat,
    HomePosition,
    Inbound,
    LocalPositionNed,
    Message,
    MissionAck,
    MissionClearAll,
    MissionCount,
    MissionCurrent,
    MissionItem,
    MissionItemReached,
    MissionRequest,
    MissionRequestList,
    MissionSetCurrent,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    ParamValue,
    SetAttitudeTarget,
    StatusText,
    SysStatus,
    SystemTime,
    Timesync,
    TrajectoryWaypoints,
)
from mavlink_bridge.signing import SigningKey, initial_timestamp, signature_valid


class MavCodec:
    """Encodes and decodes our messages for one MAVLink system/component id.

    Not thread-safe: one codec per sending thread (the sequence number lives here). The loop's
    own frames (state and command) go by mavlink_bridge/codec_fast.py unless `fast` is False.
    """

    def __init__(
        self,
        system_id: int,
        component_id: int,
        signing: SigningKey | None = None,
        fast: bool = True,
    ) -> None:
        if not (1 <= system_id <= 255 and 0 <= component_id <= 255):
            raise ValueError(f"MAVLink ids out of range: sysid {system_id}, compid {component_id}")
        self._mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        # Malformed bytes become MAVLink_bad_data objects instead of exceptions.
        self._mav.robust_parsing = True
        self.signing = signing
        if signing is not None:
            s = self._mav.signing
            s.secret_key = signing.key
            s.link_id = signing.link_id
            s.sign_outgoing = True
            s.timestamp = initial_timestamp()
            allowed = signing.unsigned_allowed
            s.allow_unsigned_callback = lambda _mav, msg_id: msg_id in allowed
        self.system_id = system_id
        self.component_id = component_id
        self.stats = DecodeStats()
        self.last_seq = -1  # sequence number of the last frame encoded
        self.fast = fast
        self.fast_datagrams = 0  # datagrams parsed by codec_fast (the rest by pymavlink)

    # ---- encoding -------------------------------------------------------------------------
    def encode(self, msg: Message) -> bytes:
        """Our dataclass -> one MAVLink 2 frame (advances the sequence number)."""
        fast = codec_fast.payload_of(msg) if self.fast else None
        if fast is not None:
            buf = codec_fast.pack(self._mav, *fast)
        else:
            buf = self._to_mavlink(msg).pack(self._mav)
        self.last_seq = self._mav.seq
        self._mav.seq = (self._mav.seq + 1) % 256
        return bytes(buf)

    def _to_mavlink(self, msg: Message) -> mavlink2.MAVLink_message:
        m = self._mav
        match msg:
            case Heartbeat():
                return m.heartbeat_encode(
                    msg.type, msg.autopilot, msg.base_mode, msg.custom_mode, msg.system_status
                )
            case LocalPositionNed():
                return m.local_position_ned_encode(
                    _clamp_u32(msg.time_boot_ms),
                    *map(float, msg.pos_ned_m),
                    *map(float, msg.vel_ned_mps),
                )
            case Attitude():
                return m.attitude_encode(
                    _clamp_u32(msg.time_boot_ms),
                    float(msg.roll_rad),
                    float(msg.pitch_rad),
                    float(msg.yaw_rad),
                    *map(float, msg.rates_frd_radps),
                )
            case SetAttitudeTarget():
                # NaN and inf are packed as they are: the receiver's validation, not the
                # encoder, decides what a bad command is (and counts it).
                return m.set_attitude_target_encode(
                    _clamp_u32(msg.time_boot_ms),
                    msg.target_system,
                    msg.target_component,
                    int(msg.type_mask),
                    [float(c) for c in msg.q_ned],
                    *map(float, msg.body_rates_frd_radps),
                    float(msg.thrust_norm),
                )
            case AttitudeTarget():
                return m.attitude_target_encode(
                    _clamp_u32(msg.time_boot_ms),
                    int(msg.type_mask),
                    [float(c) for c in msg.q_ned],
                    *map(float, msg.body_rates_frd_radps),
                    float(msg.thrust_norm),
                )
            case SysStatus():
                return m.sys_status_encode(
                    msg.sensors_present, msg.sensors_enabled, msg.sensors_health,
                    msg.load_permille, msg.voltage_battery_mv, -1,
                    msg.battery_remaining_pct, msg.drop_rate_comm_centipct, msg.errors_comm,
                    0, 0, 0, 0,
                )  # fmt: skip
            case Timesync():
                return m.timesync_encode(int(msg.tc1_ns), int(msg.ts1_ns))
            case SystemTime():
                return m.system_time_encode(int(msg.time_unix_usec), _clamp_u32(msg.time_boot_ms))
            case CommandLong():
                return m.command_long_encode(
                    msg.target_system,
                    msg.target_component,
                    msg.command,
                    msg.confirmation,
                    *map(float, msg.params),
                )
            case CommandAck():
                return m.command_ack_encode(
                    msg.command, int(msg.result), 0, 0, msg.target_system, msg.target_component
                )
            case StatusText():
                return m.statustext_encode(msg.severity, msg.text.encode()[:50])
            case CommandInt():
                return m.command_int_encode(
                    msg.target_system, msg.target_component, msg.frame, msg.command, 0, 0,
                    *map(float, msg.params), int(msg.x), int(msg.y), float(msg.z),
                )  # fmt: skip
            case ExtendedSysState():
                return m.extended_sys_state_encode(msg.vtol_state, msg.landed_state)
            case AutopilotVersion():
                return m.autopilot_version_encode(
                    msg.capabilities, msg.flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                    msg.vendor_id, msg.product_id, msg.uid,
                )  # fmt: skip
            case HomePosition():
                x, y, z = map(float, msg.pos_ned_m)
                return m.home_position_encode(
                    msg.lat_e7, msg.lon_e7, msg.alt_mm, x, y, z, [float(c) for c in msg.q],
                    0.0, 0.0, 0.0, msg.time_usec,
                )  # fmt: skip
            case GlobalPositionInt():
                return m.global_position_int_encode(
                    _clamp_u32(msg.time_boot_ms), msg.lat_e7, msg.lon_e7, msg.alt_mm,
                    msg.relative_alt_mm, *msg.vel_ned_cmps, msg.hdg_cdeg,
                )  # fmt: skip
            case GpsRawInt():
                return m.gps_raw_int_encode(
                    msg.time_usec, msg.fix_type, msg.lat_e7, msg.lon_e7, msg.alt_mm, msg.eph_cm,
                    msg.epv_cm, msg.vel_cmps, msg.cog_cdeg, msg.satellites_visible, 0,
                    msg.h_acc_mm, msg.v_acc_mm,
                )  # fmt: skip
            case MissionRequestList():
                return m.mission_request_list_encode(
                    msg.target_system, msg.target_component, msg.mission_type
                )
            case MissionCount():
                return m.mission_count_encode(
                    msg.target_system, msg.target_component, msg.count, msg.mission_type
                )
            case MissionRequest():
                enc = m.mission_request_int_encode if msg.as_int else m.mission_request_encode
                return enc(msg.target_system, msg.target_component, msg.seq, msg.mission_type)
            case MissionItem():
                if msg.as_int:
                    enc, x, y = m.mission_item_int_encode, int(msg.x), int(msg.y)
                else:
                    enc, x, y = m.mission_item_encode, float(msg.x), float(msg.y)
                return enc(
                    msg.target_system, msg.target_component, msg.seq, msg.frame, msg.command,
                    msg.current, msg.autocontinue, *map(float, msg.params), x, y, float(msg.z),
                    msg.mission_type,
                )  # fmt: skip
            case MissionAck():
                return m.mission_ack_encode(
                    msg.target_system, msg.target_component, msg.type, msg.mission_type
                )
            case MissionClearAll():
                return m.mission_clear_all_encode(
                    msg.target_system, msg.target_component, msg.mission_type
                )
            case MissionSetCurrent():
                return m.mission_set_current_encode(
                    msg.target_system, msg.target_component, msg.seq
                )
            case MissionCurrent():
                return m.mission_current_encode(msg.seq, msg.total)
            case MissionItemReached():
                return m.mission_item_reached_encode(msg.seq)
            case FileTransfer():
                payload = list(msg.payload[:251]) + [0] * (251 - len(msg.payload[:251]))
                return m.file_transfer_protocol_encode(
                    msg.target_network, msg.target_system, msg.target_component, payload
                )
            case ParamRequestList():
                return m.param_request_list_encode(msg.target_system, msg.target_component)
            case ParamRequestRead():
                return m.param_request_read_encode(
                    msg.target_system, msg.target_component, _param_id(msg.param_id),
                    msg.param_index,
                )  # fmt: skip
            case ParamSet():
                return m.param_set_encode(
                    msg.target_system, msg.target_component, _param_id(msg.param_id),
                    float(msg.value), msg.param_type,
                )  # fmt: skip
            case ParamValue():
                return m.param_value_encode(
                    _param_id(msg.param_id), float(msg.value), msg.param_type, msg.param_count,
                    msg.param_index,
                )  # fmt: skip
            case TrajectoryWaypoints():
                return trajectory_encode(m, msg)
        raise TypeError(f"cannot encode {type(msg).__name__}")

    # ---- decoding -------------------------------------------------------------------------
    def decode_datagram(self, data: bytes, t_rx_ns: int) -> list[Inbound]:
        """All messages in one datagram (or one chunk of a stream, see `decode_stream`).

        Never raises on bad bytes: everything unusable is counted in `self.stats.bad`.
        """
        if self.fast and not self._mav.buf_len():
            parsed = codec_fast.parse(self._mav, data)
            if parsed is not None:
                self.fast_datagrams += 1
                stats = self.stats
                stats.datagrams += 1
                stats.datagrams_ok += 1
                stats.messages += len(parsed)
                return [
                    Inbound(p.msg, p.sysid, p.compid, t_rx_ns, p.signed, p.seq, p.link_id)
                    for p in parsed
                ]
        bad_before = sum(self.stats.bad.values())
        out = self._parse(data, t_rx_ns)
        if self._mav.buf_len() > 0:
            # A frame cut short inside this datagram: it cannot be completed by the next one.
            self.stats.count_bad("truncated")
            self._reset_parser()
        # One outcome per datagram, so that what was sent can be accounted for exactly.
        if out:
            self.stats.datagrams_ok += 1
        elif sum(self.stats.bad.values()) > bad_before:
            self.stats.datagrams_bad += 1
        else:
            self.stats.count_bad("empty")
            self.stats.datagrams_bad += 1
        return out

    def decode_stream(self, data: bytes, t_rx_ns: int) -> list[Inbound]:
        """Like decode_datagram, but a frame may continue in the next chunk (TCP)."""
        return self._parse(data, t_rx_ns)

    def _parse(self, data: bytes, t_rx_ns: int) -> list[Inbound]:
        self.stats.datagrams += 1
        sig = self._mav.signing
        streams_before = dict(sig.stream_timestamps) if self.signing else None
        badsig_before, reject_before = sig.badsig_count, sig.reject_count
        signed_before = sig.sig_count
        try:
            parsed = self._mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink may still raise on pathological input
            self.stats.count_bad(f"parser:{type(exc).__name__}")
            self._reset_parser()
            return []
        if self.signing is not None and sig.badsig_count > badsig_before:
            # pymavlink stored the forged frame's timestamp before rejecting it: undo that.
            sig.stream_timestamps = streams_before
        elif self.signing is None:
            self.stats.signed_unverified += sig.sig_count - signed_before
        out: list[Inbound] = []
        for mav_msg in parsed:
            if mav_msg.get_type() == "BAD_DATA":
                reason = _bad_reason(mav_msg)
                if reason == "bad_signature":
                    reason = self._signature_reason(
                        bytes(mav_msg.data), sig, badsig_before, reject_before
                    )
                self.stats.count_bad(reason)
                continue
            try:
                msg = from_mavlink(mav_msg)
            except (ValueError, TypeError, UnicodeDecodeError) as exc:
                self.stats.count_bad(f"decode:{type(exc).__name__}")
                continue
            self.stats.messages += 1
            out.append(
                Inbound(
                    msg=msg,
                    sysid=mav_msg.get_srcSystem(),
                    compid=mav_msg.get_srcComponent(),
                    t_rx_ns=t_rx_ns,
                    signed=bool(getattr(mav_msg, "_signed", False)),
                    seq=mav_msg.get_seq(),
                    link_id=mav_msg.get_link_id(),
                )
            )
        return out

    def _signature_reason(self, frame: bytes, sig, badsig_before: int, reject_before: int) -> str:
        """unsigned, wrong_key or replayed: why a frame failed the signature check."""
        if sig.badsig_count == badsig_before and sig.reject_count > reject_before:
            return "unsigned"
        assert self.signing is not None
        return "replayed" if signature_valid(self.signing.key, frame) else "wrong_key"

    def _reset_parser(self) -> None:
        # pymavlink has no public reset; these are the fields its constructor sets.
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self._mav.have_prefix_error = False


def _param_id(name: str) -> bytes:
    """A parameter name on the wire: at most 16 bytes, NUL-padded (no terminator at 16)."""
    return name.encode("ascii")[:16]


def _bad_reason(bad: mavlink2.MAVLink_bad_data) -> str:
    reason = str(getattr(bad, "reason", "bad data")).lower()
    if "crc" in reason:
        return "bad_crc"
    if "signature" in reason:
        return "bad_signature"
    if "prefix" in reason:
        return "bad_prefix"
    return "bad_data"
