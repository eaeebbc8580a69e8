"""MAVLink 2 message signing (pure): the shared key, timestamps, verification, replay protection.

The secret is the 32 bytes ArduPilot receives in SETUP_SIGNING (MAVProxy's
``signing setup PASSPHRASE`` sends the SHA-256 of the passphrase), kept in a
file readable by the service user only (:func:`load_key`).

:class:`Signing` is the state one link shares between what it sends and what
it receives, as the signing specification describes:

* timestamps count 10 us ticks since 2015-01-01 00:00 UTC; every outgoing
  message takes a timestamp greater than the previous one, and at least the
  injected clock's, so it starts from the clock and never goes backwards
  (:meth:`Signing.next_timestamp`);
* an incoming signed message is accepted when its 48-bit signature (the first
  six bytes of SHA-256 over the key and the frame up to the signature) is
  right *and* its timestamp is newer than the last one accepted from the same
  (system, component, link id) stream; the first message of a stream may be
  at most one minute older than the local timestamp;
* an accepted timestamp newer than the local one moves the local one forward.

pymavlink computes outgoing signatures (the encoder configures its
``MAVLink.signing``). Incoming ones are checked here rather than by
pymavlink's ``check_signature``, because that records a stream's timestamp
before it has verified the signature: one forged packet carrying a timestamp
far in the future would lock the autopilot's stream out for good.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import os
import stat
from collections.abc import Callable
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge.errors import ConfigError

#: Length of the shared secret (SETUP_SIGNING.secret_key).
KEY_BYTES = 32
#: The MAVLink signing epoch, 2015-01-01 00:00 UTC, in Unix seconds.
EPOCH_UNIX_S = 1_420_070_400
#: Signing timestamps count units of 10 microseconds.
TICKS_PER_S = 100_000
#: The first message of a new stream may be this much older than the local timestamp.
NEW_STREAM_WINDOW_TICKS = 60 * TICKS_PER_S
#: Timestamps are 48 bits wide on the wire.
MAX_TIMESTAMP = (1 << 48) - 1
#: The signature block: link id (1), timestamp (6), signature (6).
SIGNATURE_BLOCK = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
SIGNATURE_BYTES = 6
#: The link id of the bridge's one MAVLink connection.
LINK_ID = 0


class Verdict(enum.Enum):
    """What the signing check made of one incoming message."""

    ACCEPTED = "accepted"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad_signature"
    REPLAYED = "replayed"
    STALE_STREAM = "stale_stream"


def key_file_problem(path: Path) -> str | None:
    """Why ``path`` cannot serve as the signing key file, or None when it can."""
    try:
        info = path.stat()
    except OSError as err:
        return f"mavlink.signing_key_file {path}: {err.strerror or err}"
    if not stat.S_ISREG(info.st_mode):
        return f"mavlink.signing_key_file {path}: not a regular file"
    if info.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        return (
            f"mavlink.signing_key_file {path}: mode {stat.S_IMODE(info.st_mode):04o} lets "
            "group or others at the key; it must be readable by its owner only (chmod 0600 or 0400)"
        )
    if info.st_size != KEY_BYTES:
        return (
            f"mavlink.signing_key_file {path}: {info.st_size} bytes; the key is exactly "
            f"{KEY_BYTES} raw bytes (SETUP_SIGNING's secret_key)"
        )
    if not os.access(path, os.R_OK):
        return f"mavlink.signing_key_file {path}: not readable by this user"
    return None


def load_key(path: Path) -> bytes:
    """The 32-byte secret in ``path``; :class:`ConfigError` when the file is unfit."""
    problem = key_file_problem(path)
    if problem is None:
        try:
            key = path.read_bytes()
        except OSError as err:
            problem = f"mavlink.signing_key_file {path}: {err.strerror or err}"
        else:
            if len(key) == KEY_BYTES:
                return key
            problem = f"mavlink.signing_key_file {path}: changed size while being read"
    raise ConfigError([problem])


def ticks(unix_s: float) -> int:
    """Signing timestamp (10 us ticks since 2015-01-01) of a Unix time; 0 before the epoch."""
    return min(MAX_TIMESTAMP, max(0, int((unix_s - EPOCH_UNIX_S) * TICKS_PER_S)))


def signature_fields(frame: bytes) -> tuple[int, int, bytes] | None:
    """(link id, timestamp, signature) of a signed MAVLink 2 frame, None for any other."""
    if len(frame) <= SIGNATURE_BLOCK or frame[0] != mavlink2.PROTOCOL_MARKER_V2:
        return None
    if not frame[2] & mavlink2.MAVLINK_IFLAG_SIGNED:
        return None
    block = frame[-SIGNATURE_BLOCK:]
    return block[0], int.from_bytes(block[1:7], "little"), bytes(block[7:])


class Signing:
    """One link's signing state: the key, the local timestamp and the incoming streams."""

    def __init__(self, key: bytes, clock: Callable[[], float], link_id: int = LINK_ID) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
        self.key = key
        self.link_id = link_id
        self._clock = clock
        self.timestamp = ticks(clock())
        self._streams: dict[tuple[int, int, int], int] = {}

    def _now(self) -> int:
        return max(self.timestamp, ticks(self._clock()))

    def next_timestamp(self) -> int:
        """The timestamp of the next outgoing message: newer than the last, at least the clock."""
        self.timestamp = min(MAX_TIMESTAMP, max(self.timestamp + 1, ticks(self._clock())))
        return self.timestamp

    def signature(self, frame: bytes) -> bytes:
        """The signature of a frame (everything before its last six bytes)."""
        return hashlib.sha256(self.key + frame[:-SIGNATURE_BYTES]).digest()[:SIGNATURE_BYTES]

    def verify(self, frame: bytes, system: int, component: int) -> Verdict:
        """Check one received frame; an accepted one advances its stream and the local time."""
        fields = signature_fields(frame)
        if fields is None:
            return Verdict.UNSIGNED
        link_id, timestamp, signature = fields
        if not hmac.compare_digest(signature, self.signature(frame)):
            return Verdict.BAD_SIGNATURE
        stream = (system, component, link_id)
        last = self._streams.get(stream)
        if last is not None and timestamp <= last:
            return Verdict.REPLAYED
        if last is None and timestamp + NEW_STREAM_WINDOW_TICKS < self._now():
            return Verdict.STALE_STREAM
        self._streams[stream] = timestamp
        self.timestamp = max(self.timestamp, timestamp)
        return Verdict.ACCEPTED
