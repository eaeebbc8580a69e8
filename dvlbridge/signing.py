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

The specification also asks that the timestamp be kept in persistent storage
(at least once a minute) and that the one used at start-up be the later of
the clock's and the stored one. :class:`SigningState` is what is kept, and
the rules around it are here, without I/O (the runtime writes the file):

* a saved *checkpoint* reserves :data:`RESERVE_TICKS` ahead of the local
  timestamp, and the local timestamp never passes the reservation without a
  new checkpoint being handed to :attr:`Signing.persist` first, so every
  timestamp sent or accepted so far is at most the last checkpoint's, even
  after a crash;
* a *clean* state, written at a normal stop, holds the exact local timestamp
  and every stream's last accepted timestamp: restored, the next outgoing
  timestamp is greater than any sent before, and a replay of any message
  accepted before the stop is refused (:attr:`Verdict.REPLAYED`);
* restored from a checkpoint (the bridge did not stop cleanly, so messages
  may have been accepted after it), the reservation also becomes a *floor*:
  no incoming timestamp at or below it is accepted on any stream. The
  autopilot's new messages pass it once it has taken one of the bridge's
  (whose timestamps start above it), as the specification has every signer
  move its timestamp forward to a newer accepted one.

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
import json
import os
import stat
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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
#: How far ahead of the local timestamp a checkpoint reserves (30 s of ticks): the runtime
#: saves one at least every 10 s, so the reservation is renewed long before it is reached.
RESERVE_TICKS = 30 * TICKS_PER_S
#: The format of a saved :class:`SigningState`.
STATE_VERSION = 1

#: (system id, component id, link id) of an incoming stream.
Stream = tuple[int, int, int]


class Verdict(enum.Enum):
    """What the signing check made of one incoming message."""

    ACCEPTED = "accepted"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad_signature"
    REPLAYED = "replayed"
    STALE_STREAM = "stale_stream"


@dataclass(frozen=True)
class SigningState:
    """What a link's signing keeps across restarts.

    ``timestamp``: no timestamp sent or accepted so far is greater (exact when
    ``clean``, a reservation otherwise); ``streams``: the last timestamp
    accepted per incoming stream; ``floor``: incoming timestamps at or below
    it are refused on every stream.
    """

    timestamp: int
    streams: Mapping[Stream, int] = field(default_factory=dict)
    floor: int = 0
    clean: bool = False

    def dumps(self) -> str:
        """The state as one line of JSON (what the runtime writes)."""
        streams = [[*stream, ts] for stream, ts in sorted(self.streams.items())]
        body = {
            "version": STATE_VERSION,
            "timestamp": self.timestamp,
            "floor": self.floor,
            "clean": self.clean,
            "streams": streams,
        }
        return json.dumps(body, separators=(",", ":")) + "\n"

    @classmethod
    def loads(cls, text: str) -> SigningState:
        """Parse :meth:`dumps`' output; :class:`ValueError` says what is wrong with it."""
        try:
            body = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"not JSON ({err})") from None
        if not isinstance(body, dict) or body.get("version") != STATE_VERSION:
            raise ValueError(f"not a version {STATE_VERSION} signing state")
        clean = body.get("clean")
        if not isinstance(clean, bool):
            raise ValueError("clean must be true or false")
        return cls(
            _timestamp(body.get("timestamp"), "timestamp"),
            _streams(body.get("streams")),
            _timestamp(body.get("floor"), "floor"),
            clean,
        )


def _timestamp(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_TIMESTAMP:
        raise ValueError(f"{what} must be an integer from 0 to {MAX_TIMESTAMP}, got {value!r}")
    return value


def _streams(value: Any) -> dict[Stream, int]:
    if not isinstance(value, list):
        raise ValueError("streams must be a list")
    out: dict[Stream, int] = {}
    for item in value:
        if not isinstance(item, list) or len(item) != 4:
            raise ValueError(f"a stream is [system, component, link, timestamp], got {item!r}")
        ids = item[:3]
        if any(isinstance(i, bool) or not isinstance(i, int) or not 0 <= i <= 255 for i in ids):
            raise ValueError(f"stream ids must be integers from 0 to 255, got {ids!r}")
        out[(ids[0], ids[1], ids[2])] = _timestamp(item[3], "a stream's timestamp")
    return out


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
    """One link's signing state: the key, the local timestamp and the incoming streams.

    ``persist``, when set, is handed a checkpoint (:meth:`checkpoint`) before the
    local timestamp passes the last one's reservation; it must keep it (the
    runtime writes it to the state file) before returning.
    """

    def __init__(self, key: bytes, clock: Callable[[], float], link_id: int = LINK_ID) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
        self.key = key
        self.link_id = link_id
        self._clock = clock
        self.timestamp = ticks(clock())
        self._streams: dict[Stream, int] = {}
        self._floor = 0
        #: The timestamp the last checkpoint reserved (0: none yet).
        self.reserved = 0
        self.persist: Callable[[SigningState], object] | None = None

    def _now(self) -> int:
        return max(self.timestamp, ticks(self._clock()))

    def _advance(self, timestamp: int) -> None:
        """Move the local timestamp to ``timestamp``, checkpointing first when it passes the
        reservation (before the message that carries it is sent or acted on)."""
        self.timestamp = timestamp
        if self.persist is not None and timestamp > self.reserved:
            self.persist(self.checkpoint())

    def next_timestamp(self) -> int:
        """The timestamp of the next outgoing message: newer than the last, at least the clock."""
        self._advance(min(MAX_TIMESTAMP, max(self.timestamp + 1, ticks(self._clock()))))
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
        if timestamp <= self._floor or (last is not None and timestamp <= last):
            return Verdict.REPLAYED
        if last is None and timestamp + NEW_STREAM_WINDOW_TICKS < self._now():
            return Verdict.STALE_STREAM
        self._streams[stream] = timestamp
        if timestamp > self.timestamp:
            self._advance(timestamp)
        return Verdict.ACCEPTED

    # -- keeping the state across restarts ------------------------------------------------------

    def checkpoint(self) -> SigningState:
        """The state to save while running: a reservation :data:`RESERVE_TICKS` ahead."""
        self.reserved = max(self.reserved, min(MAX_TIMESTAMP, self.timestamp + RESERVE_TICKS))
        return SigningState(self.reserved, dict(self._streams), self._floor, clean=False)

    def final_state(self) -> SigningState:
        """The state to save at a clean stop (nothing is sent or accepted after it)."""
        return SigningState(self.timestamp, dict(self._streams), self._floor, clean=True)

    def restore(self, state: SigningState) -> None:
        """Continue from a saved state (before the first message): the local timestamp starts
        at the later of the clock and the state, the streams carry on, and a checkpoint's
        reservation becomes the floor."""
        self.timestamp = max(self.timestamp, ticks(self._clock()), state.timestamp)
        for stream, timestamp in state.streams.items():
            self._streams[stream] = max(self._streams.get(stream, 0), timestamp)
        self._floor = max(self._floor, state.floor, 0 if state.clean else state.timestamp)
