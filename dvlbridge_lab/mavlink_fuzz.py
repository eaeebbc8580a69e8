"""Fuzzing the MAVLink input path: no stranger's bytes may change what the bridge acts on.

A case is the autopilot's genuine traffic (a HEARTBEAT, then ATTITUDE and the
other messages the bridge acts on, and some it ignores) with strangers' bytes
between its frames: random bytes, truncated and corrupted frames, valid frames
from other systems and components, and, on signed links, frames with the
autopilot's own ids that are unsigned, signed with another key, altered after
signing (with their CRC made right again) or replayed. The whole stream is fed
to :class:`~dvlbridge.mavlink_out.MavlinkParser` cut into chunks anywhere.

:func:`check_link_case` returns the broken invariants:

* the messages accepted are a subsequence, byte for byte, of those accepted
  from the genuine frames alone: strangers may make the bridge lose a genuine
  message (garbage can swallow the frame after it), never add, alter, reorder
  or repeat one, so the attitude the bridge would use is always the
  autopilot's own;
* the autopilot identified is the genuine one (or none, when its HEARTBEAT
  was swallowed);
* alone, every genuine message the bridge acts on is accepted.

Anything raised is an *unexpected exception* (:class:`~dvlbridge_lab.commands.fuzz.Findings`).

Four trust set-ups are drawn. ``signed``: signing on, the autopilot identified
by its HEARTBEAT; strangers may use its ids and come first. ``restored``:
signing on, the autopilot's ids configured, and the signing restored from the
checkpoint a bridge that did not stop cleanly left (:data:`RESTORED`);
strangers also replay the autopilot's frames from before the restart (signed
with the key, timestamps up to the checkpoint's), first or anywhere. ``configured``:
no signing, the autopilot's ids configured; strangers come anywhere but never
use both of its ids (without signing, such a frame *is* the autopilot's, the
limit signing exists for). ``heartbeat``: no signing, the autopilot identified
by its HEARTBEAT, which comes first (an unsigned link trusts the first
autopilot HEARTBEAT of the target system); then as ``configured``.
"""

from __future__ import annotations

import itertools
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge.mavlink_out import ACTED_ON, MavlinkParser
from dvlbridge.signing import SIGNATURE_BLOCK, TICKS_PER_S, Signing, SigningState, ticks

if TYPE_CHECKING:
    from hypothesis.strategies import DrawFn, SearchStrategy

#: The genuine autopilot and the vehicle's target system.
AUTOPILOT = (1, 1)
KEY = bytes(range(1, 33))
STRANGER_KEY = bytes(32)
#: The fixed clock of every case (Unix seconds).
NOW = 1_765_000_000.0
MODES = ("signed", "restored", "configured", "heartbeat")
SIGNED_MODES = frozenset({"signed", "restored"})
#: The checkpoint of the ``restored`` set-up: a reservation a minute past the clock, and the
#: autopilot's stream as it was saved before that.
RESTORED_STREAM = ticks(NOW) - 10**6
RESTORED = SigningState(ticks(NOW) + 60 * TICKS_PER_S, {(*AUTOPILOT, 0): RESTORED_STREAM})


@dataclass(frozen=True)
class LinkCase:
    """One input: the stream, where it is cut, the trust set-up and the genuine frames in it."""

    data: bytes
    cuts: tuple[int, ...]
    source: str
    mode: str
    genuine: tuple[bytes, ...]

    def chunks(self) -> list[bytes]:
        bounds = [0, *sorted(c for c in self.cuts if 0 < c < len(self.data)), len(self.data)]
        return [self.data[a:b] for a, b in itertools.pairwise(bounds)]


def parser_for(mode: str) -> MavlinkParser:
    signing = Signing(KEY, lambda: NOW) if mode in SIGNED_MODES else None
    if signing is not None and mode == "restored":
        signing.restore(RESTORED)
    fixed = AUTOPILOT if mode in ("configured", "restored") else (0, 0)
    return MavlinkParser(
        AUTOPILOT[0], autopilot_system=fixed[0], autopilot_component=fixed[1], signing=signing
    )


def accepted(parser: MavlinkParser, chunks: Sequence[bytes]) -> list[bytes]:
    return [bytes(m.get_msgbuf()) for chunk in chunks for m in parser.receive(chunk)]


def is_subsequence(part: Sequence[bytes], whole: Sequence[bytes]) -> bool:
    rest = iter(whole)
    return all(any(x == y for y in rest) for x in part)


def check_link_case(case: LinkCase) -> tuple[dict[str, int], list[str]]:
    """Run one case: counts of what was accepted and rejected, and the invariants it breaks."""
    attacked = parser_for(case.mode)
    got = accepted(attacked, case.chunks())
    alone = parser_for(case.mode)
    expected = accepted(alone, case.genuine)
    problems = []
    if not is_subsequence(got, expected):
        extra = next((g for g in got if g not in expected), None)
        kind = "an unknown" if extra is not None else "a repeated or reordered"
        problems.append(f"strangers changed the output: {kind} message was accepted")
    if attacked.autopilot not in (alone.autopilot, None):
        problems.append(f"strangers changed the autopilot: {attacked.autopilot}")
    acted_on = [f for f in case.genuine if _kind(f) in ACTED_ON]
    if expected != acted_on:
        problems.append(f"genuine frames alone: {len(expected)} of {len(acted_on)} accepted")
    counts = {"accepted": len(got), **attacked.stats.rejected}
    return counts, problems


def _kind(frame: bytes) -> str:
    msg = mavlink2.MAVLink(None).parse_char(frame)
    return "" if msg is None else str(msg.get_type())


# -- frames -----------------------------------------------------------------------------


def sender(system: int, component: int, key: bytes | None, timestamp: int = 0) -> Any:
    mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.timestamp = timestamp or ticks(NOW)
        mav.signing.sign_outgoing = True
    return mav


def genuine_start(mode: str) -> int:
    """The autopilot's first timestamp: the clock's, or, restored, just past the checkpoint
    (it has taken one of the restarted bridge's messages)."""
    return RESTORED.timestamp + 1 if mode == "restored" else ticks(NOW)


def message(kind: int, value: float) -> Any:
    """One message of the kinds the autopilot sends (``kind`` modulo their number)."""
    makers: list[Callable[[], Any]] = [
        lambda: mavlink2.MAVLink_attitude_message(0, value, -value, 2 * value, 0, 0, 0),
        lambda: mavlink2.MAVLink_param_value_message(b"VISO_TYPE", value, 9, 900, 5),
        lambda: mavlink2.MAVLink_gps_global_origin_message(int(value * 1e7), 0, 0, 0),
        lambda: mavlink2.MAVLink_timesync_message(int(abs(value) * 1e9), 7),
        lambda: mavlink2.MAVLink_command_ack_message(511, 0, 0, 0, 197, 1),
        lambda: mavlink2.MAVLink_system_time_message(0, 0),  # one the bridge ignores
        lambda: mavlink2.MAVLink_heartbeat_message(12, 3, 0, 0, 4, 3),
    ]
    return makers[kind % len(makers)]()


def with_crc(frame: bytes) -> bytes:
    """``frame`` (a MAVLink 2 frame, signed or not) with its CRC made right for its bytes."""
    if len(frame) < 12 or frame[0] != mavlink2.PROTOCOL_MARKER_V2:
        return frame
    end = 10 + frame[1]
    msg_id = int.from_bytes(frame[7:10], "little")
    extra = mavlink2.mavlink_map[msg_id].crc_extra if msg_id in mavlink2.mavlink_map else 0
    if len(frame) < end + 2:
        return frame
    crc = mavlink2.x25crc(frame[1:end] + bytes([extra])).crc
    return frame[:end] + struct.pack("<H", crc) + frame[end + 2 :]


def mutate(frame: bytes, pos: int, value: int, op: int) -> bytes:
    """Flip a bit, overwrite a byte, truncate, or cut out the signature."""
    buf = bytearray(frame)
    pos %= len(buf)
    match op % 4:
        case 0:
            buf[pos] ^= 1 << (value % 8)
        case 1:
            buf[pos] = value % 256
        case 2:
            del buf[pos:]
        case _:
            del buf[-SIGNATURE_BLOCK:]
    return bytes(buf)


# -- hypothesis strategies ------------------------------------------------------------------


def link_cases() -> SearchStrategy[LinkCase]:
    """The hypothesis strategy of MAVLink inputs (hypothesis is a test extra)."""
    from hypothesis import strategies as st  # noqa: PLC0415 (a test extra)

    values = st.floats(-3.0, 3.0, allow_nan=False, width=32)
    byte = st.integers(0, 255)
    # spoofed: the autopilot's system or component (or, signed, both), or anyone
    ids = st.one_of(
        st.tuples(st.just(AUTOPILOT[0]), byte),
        st.tuples(byte, st.just(AUTOPILOT[1])),
        st.just(AUTOPILOT),
        st.tuples(byte, byte),
    )

    def genuine_frames(draw: DrawFn, mode: str) -> list[bytes]:
        mav = sender(*AUTOPILOT, KEY if mode in SIGNED_MODES else None, genuine_start(mode))
        kinds = draw(st.lists(st.tuples(st.integers(0, 5), values), min_size=1, max_size=8))
        frames = [bytes(message(6, 0.0).pack(mav))]
        for kind, value in kinds:
            frames.append(bytes(message(kind, value).pack(mav)))
            mav.seq = (mav.seq + 1) % 256
        return frames

    def stranger(draw: DrawFn, mode: str, earlier: Sequence[bytes]) -> bytes:
        choice = draw(st.integers(0, 5))
        if choice == 0:
            return draw(st.binary(min_size=1, max_size=300))
        if choice in (1, 2) and earlier:
            frame = draw(st.sampled_from(earlier))
            pos, value, op = draw(
                st.tuples(st.integers(0, 300), st.integers(0, 255), st.integers(0, 3))
            )
            damaged = mutate(frame, pos, value, op)
            if choice == 2 and mode in SIGNED_MODES:
                return with_crc(damaged)  # a signed frame altered, CRC right: its signature is not
            # unsigned, an unchanged copy would be a replay, which only signing can refuse
            return damaged if damaged != frame else b"\xfd"
        if choice == 3 and earlier and mode in SIGNED_MODES:
            return draw(st.sampled_from(earlier))  # a replay
        if choice == 4 and mode == "restored":
            return recorded_before(draw)
        system, component = draw(ids)
        if mode not in SIGNED_MODES and (system, component) == AUTOPILOT:
            component = (component + 1) % 256
        key = draw(st.sampled_from([None, STRANGER_KEY, None if mode in SIGNED_MODES else KEY]))
        stamp = ticks(NOW) + draw(st.integers(-(10**7), 2**40))
        mav = sender(system, component, key, max(1, stamp))
        return bytes(message(draw(st.integers(0, 6)), draw(values)).pack(mav))

    def recorded_before(draw: DrawFn) -> bytes:
        """The autopilot's frame from before the restart: newer than its saved stream, so only
        the checkpoint's floor refuses it."""
        stamp = draw(st.integers(RESTORED_STREAM + 1, RESTORED.timestamp))
        mav = sender(*AUTOPILOT, KEY, stamp)
        return bytes(message(draw(st.integers(0, 6)), draw(values)).pack(mav))

    @st.composite
    def case(draw: DrawFn) -> LinkCase:
        mode = draw(st.sampled_from(MODES))
        genuine = genuine_frames(draw, mode)
        parts: list[bytes] = []
        if mode == "restored":  # a recording replayed as soon as the bridge is back
            parts += [recorded_before(draw) for _ in range(draw(st.integers(1, 3)))]
        for n, frame in enumerate(genuine):
            if n or mode != "heartbeat":
                for _ in range(draw(st.integers(0, 2))):
                    parts.append(stranger(draw, mode, genuine[:n]))
            parts.append(frame)
        if draw(st.booleans()):
            parts.append(stranger(draw, mode, genuine))
        data = b"".join(parts)
        cuts = tuple(draw(st.lists(st.integers(0, len(data)), max_size=16)))
        return LinkCase(data, cuts, mode, mode, tuple(genuine))

    return case()
