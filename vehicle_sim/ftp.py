"""MAVLink FTP (FILE_TRANSFER_PROTOCOL): not supported, and said so at once.

The vehicle has no file system to serve, and its AUTOPILOT_VERSION does not claim
MAV_PROTOCOL_CAPABILITY_FTP. A client that tries anyway (MAVProxy's `param fetch` asks for
@PARAM/param.pck first) gets a NAK with ERR_UnknownCommand for every request, so it falls back to
the parameter protocol at once instead of waiting out its FTP time-outs. Pure; no I/O.
"""

from __future__ import annotations

import struct

from mavlink_bridge.messages import FileTransfer

OP_NAK = 129
ERR_UNKNOWN_COMMAND = 7  # "unknown or unsupported command"
# The payload's header: seq (u16), session, opcode, size, req_opcode, burst_complete, padding
# (u8 each), offset (u32); then up to 239 bytes of data.
_HEADER = struct.Struct("<HBBBBBBI")


def nak(request: FileTransfer, sender: tuple[int, int]) -> FileTransfer | None:
    """The NAK answering one FTP request (None: too short to be one, or itself a reply)."""
    if len(request.payload) < _HEADER.size:
        return None
    seq, session, opcode, *_ = _HEADER.unpack_from(request.payload)
    if opcode >= 128:  # an ACK/NAK: replies are never answered
        return None
    header = _HEADER.pack((seq + 1) % 65536, session, OP_NAK, 1, opcode, 0, 0, 0)
    return FileTransfer(header + bytes([ERR_UNKNOWN_COMMAND]), sender[0], sender[1])
