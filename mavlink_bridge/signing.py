"""MAVLink 2 message signing: the key file, who may send unsigned, and why a frame was refused.

The key is 32 bytes, read from a file that holds either the raw bytes or 64 hex characters. A
key file that others can read is refused (the key is a flight-control credential), and the key
is never logged or put in metadata (only a SHA-256 fingerprint of it is).

pymavlink checks the signatures; this module adds two things it lacks. First, the reason for a
refusal: unsigned, wrong key, or replayed (a valid signature whose timestamp is not newer than
the stream's last one). Second, a fix for a known quirk: pymavlink stores a stream's timestamp
*before* it checks the signature, so one forged frame with a far-future timestamp would lock out
every genuine frame after it. The codec snapshots the stream timestamps around each datagram and
restores them when the datagram carried a bad signature.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import stat
import time
from dataclasses import dataclass
from pathlib import Path

KEY_LEN = 32
# MAVLink's signing epoch: 1 January 2015, in units of 10 microseconds.
_EPOCH_2015_S = 1420070400


class SigningError(ValueError):
    """A signing key that must not be used (missing, wrong size, readable by others)."""


@dataclass(frozen=True)
class SigningKey:
    key: bytes
    link_id: int = 0
    # Message ids accepted without a signature (e.g. HEARTBEAT, TIMESYNC): nothing that moves
    # the vehicle belongs here.
    unsigned_allowed: frozenset[int] = frozenset()

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise SigningError(f"signing key must be {KEY_LEN} bytes, got {len(self.key)}")
        if len(set(self.key)) == 1:
            # All zeros (or one byte repeated) is a placeholder, not a secret: anyone can sign.
            raise SigningError(
                f"signing key is {KEY_LEN} times the byte 0x{self.key[0]:02x}, not a secret: make "
                "a random one (mavlink_bridge.signing.write_key)"
            )
        if not 0 <= self.link_id <= 255:
            raise SigningError(f"link_id must be in [0, 255], got {self.link_id}")

    def __repr__(self) -> str:  # never show the key
        return f"SigningKey(fingerprint={self.fingerprint}, link_id={self.link_id})"

    @property
    def fingerprint(self) -> str:
        return hashlib.sha256(self.key).hexdigest()[:16]


def load_key(path: str | Path) -> bytes:
    """Read a 32-byte key (raw or hex); refuse a file that group or others can read."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise SigningError(f"{path}: signing key file not found") from None
    except OSError as exc:
        raise SigningError(f"{path}: cannot read the signing key ({exc.strerror})") from None
    if stat.S_ISDIR(mode):
        raise SigningError(f"{path}: is a directory, not a signing key file")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningError(
            f"{path}: signing key file is accessible by group/others (mode {stat.S_IMODE(mode):o});"
            " run: chmod 600 " + str(path)
        )
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SigningError(f"{path}: cannot read the signing key ({exc.strerror})") from None
    text = data.strip()
    key = None
    if len(text) == 2 * KEY_LEN:
        with contextlib.suppress(UnicodeDecodeError, ValueError):  # then: 32 raw bytes?
            key = bytes.fromhex(text.decode())
    if key is None and len(data) == KEY_LEN:
        key = data
    if key is None:
        raise SigningError(f"{path}: expected {KEY_LEN} raw bytes or {2 * KEY_LEN} hex characters")
    try:
        SigningKey(key)  # the key's own rules (not degenerate), with the file's name
    except SigningError as exc:
        raise SigningError(f"{path}: {exc}") from None
    return key


def write_key(path: str | Path, key: bytes | None = None) -> bytes:
    """Create a key file readable by its owner only (for set-up and tests)."""
    key = key if key is not None else os.urandom(KEY_LEN)
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(key.hex() + "\n")
    os.chmod(path, 0o600)
    return key


def initial_timestamp() -> int:
    """Signing timestamp for now: 10 us units since 2015 (a restart must not go backwards)."""
    return int((time.time() - _EPOCH_2015_S) * 100_000)


def signature_valid(key: bytes, frame: bytes) -> bool:
    """Is the 6-byte signature at the end of this signed MAVLink 2 frame right for `key`?"""
    if len(frame) < 13:
        return False
    digest = hashlib.sha256(key + frame[:-6]).digest()[:6]
    return digest == frame[-6:]
