"""Sans-IO codec for Teledyne RDI PD0 ensembles.

:class:`Pd0Decoder` is fed arbitrary byte chunks with :meth:`Pd0Decoder.feed`
and hands back, through :meth:`Pd0Decoder.next_event`, decoded
:class:`~dvlbridge.frames.Ensemble` values, :class:`DecodeError` values, or
:data:`NEED_DATA`. It never reads a port, never logs and never raises on bad
input: a serial line produces garbage routinely, so garbage is an event.

:func:`encode` is the inverse, used by the frame simulator.

Layout facts (little-endian; offsets 0-based inside each block):

* ensemble: ``7F 7F``, uint16 length N (without the 2 checksum bytes), spare,
  number of data types, one uint16 offset per type; 2 reserved bytes end the
  N bytes; then the checksum ``sum(bytes[0:N]) & 0xFFFF`` (mod 65536: real
  files say so, whatever some manuals write).
* blocks are found only through the offset table; each extends to the next
  offset (the last to the reserved bytes), so 81- and 85-byte bottom-track
  blocks and 59/60-byte fixed leaders decode alike.
* the number of data types is bounded only by what fits in the declared
  length (WinRiver II writes 35-68 blocks per ensemble): each needs a 2-byte
  offset and a block of at least its 2-byte id.
* a bottom-track or velocity block too short for its fields is kept as a
  :class:`~dvlbridge.frames.RawBlock` (counted in ``DecoderStats.short_blocks``)
  rather than costing the ensemble; only the two leaders are required.
"""

from __future__ import annotations

import enum
import functools
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np

from dvlbridge.errors import EncodeError
from dvlbridge.frames import (
    BottomTrack,
    Ensemble,
    FixedLeader,
    RawBlock,
    VariableLeader,
    VelocityProfile,
)

SYNC = b"\x7f\x7f"
HEADER_ID = 0x7F

ID_FIXED_LEADER = 0x0000
ID_VARIABLE_LEADER = 0x0080
ID_VELOCITY = 0x0100
ID_BOTTOM_TRACK = 0x0600

#: Upper bound on the declared ensemble length. A WorkHorse with 255 cells and
#: every profile type stays below 10 kB; a larger value is a corrupt header.
DEFAULT_MAX_LENGTH = 16_384
#: Bytes one data type takes at least: its offset in the table and its block id.
_BYTES_PER_TYPE = 4
#: Header bytes before the offset table: sync, length, spare, number of data types.
_HEADER_BYTES = 6

FIXED_LEADER_BYTES = 59
VARIABLE_LEADER_BYTES = 65
BOTTOM_TRACK_BYTES = 85  # WorkHorse/Navigator; Ocean Surveyor writes 81
RESERVED_BYTES = 2
CHECKSUM_BYTES = 2

_NUMPY_SUM_FROM = 512

# Minimum block lengths that carry the fields decoded here.
_MIN_FIXED = 50  # through the system bandwidth; serial number and beam angle are optional
_MIN_VARIABLE = 28  # through the temperature
_MIN_BOTTOM_TRACK = 44  # through the percent good; the range high bytes are optional


class ErrorKind(enum.Enum):
    """What went wrong with a stretch of the byte stream."""

    GARBAGE = "garbage"  # bytes before a sync marker
    BAD_HEADER = "bad_header"  # sync found, but the length or offset table is impossible
    BAD_LENGTH = "bad_length"  # a declared length overtaken by a later valid ensemble
    CHECKSUM = "checksum"  # the checksum does not match
    MALFORMED = "malformed"  # checksum good, but a required block is missing or short
    TRUNCATED = "truncated"  # the stream ended inside an ensemble


@dataclass(frozen=True, slots=True)
class DecodeError:
    """A decode failure, as a value. ``skipped`` bytes were discarded for it."""

    kind: ErrorKind
    offset: int  # stream offset of the first discarded byte
    skipped: int
    detail: str = ""


class _NeedData:
    __slots__ = ()

    def __repr__(self) -> str:
        return "NEED_DATA"


#: Returned by :meth:`Pd0Decoder.next_event` when more bytes are needed.
NEED_DATA = _NeedData()

Event = Ensemble | DecodeError


@dataclass(slots=True)
class DecoderStats:
    """Counters, for aggregate logging (count, don't spam)."""

    ensembles: int = 0
    bytes_in: int = 0
    bytes_skipped: int = 0
    checksum_errors: int = 0
    header_errors: int = 0
    length_errors: int = 0
    malformed: int = 0
    truncated: int = 0
    short_blocks: int = 0  # bottom-track or velocity blocks kept raw, too short to decode

    def count(self, error: DecodeError) -> None:
        self.bytes_skipped += error.skipped
        match error.kind:
            case ErrorKind.CHECKSUM:
                self.checksum_errors += 1
            case ErrorKind.BAD_HEADER:
                self.header_errors += 1
            case ErrorKind.BAD_LENGTH:
                self.length_errors += 1
            case ErrorKind.MALFORMED:
                self.malformed += 1
            case ErrorKind.TRUNCATED:
                self.truncated += 1
            case ErrorKind.GARBAGE:
                pass


class _MalformedError(Exception):
    """Internal: a checksum-valid ensemble whose content cannot be decoded."""


class _Probe(enum.Enum):
    VALID = 1
    INVALID = 2
    INCOMPLETE = 3


class Pd0Decoder:
    """Incremental PD0 decoder: feed bytes, take events.

    Resynchronises on ``7F 7F``; after a bad checksum or an impossible header
    it advances one byte and rescans, never trusting the corrupt length. While
    it waits for the bytes of a long declared length, a complete valid
    ensemble appearing later in the buffer overtakes it (the length was
    corrupt), so a damaged header costs one ensemble, not a blackout.
    """

    def __init__(self, max_length: int = DEFAULT_MAX_LENGTH) -> None:
        if max_length < 6 + 2 + RESERVED_BYTES:
            raise ValueError("max_length too small for any ensemble")
        self.max_length = max_length
        self.stats = DecoderStats()
        self._buf = bytearray()
        self._pos = 0  # index in _buf of the next unread byte
        self._base = 0  # stream offset of _buf[0]
        self._probe_from = 0  # _buf index below which later-sync probing found nothing

    def feed(self, data: bytes) -> None:
        """Append bytes received from the instrument."""
        if self._pos > 4096 and self._pos > len(self._buf) // 2:
            del self._buf[: self._pos]
            self._base += self._pos
            self._probe_from = max(0, self._probe_from - self._pos)
            self._pos = 0
        self._buf += data
        self.stats.bytes_in += len(data)

    @property
    def buffered(self) -> int:
        """Bytes received but not yet consumed."""
        return len(self._buf) - self._pos

    def events(self) -> Iterator[Event]:
        """Yield every event available from the bytes fed so far."""
        while True:
            event = self.next_event()
            if event is NEED_DATA:
                return
            assert not isinstance(event, _NeedData)
            yield event

    def close(self) -> DecodeError | None:
        """End of stream: whatever is left is a truncated ensemble."""
        left = self.buffered
        if not left:
            return None
        err = DecodeError(ErrorKind.TRUNCATED, self._base + self._pos, left, "stream ended")
        self._pos = len(self._buf)
        self.stats.count(err)
        return err

    def next_event(self) -> Event | _NeedData:
        event = self._next()
        if isinstance(event, DecodeError):
            self.stats.count(event)
        elif isinstance(event, Ensemble):
            self.stats.ensembles += 1
            self.stats.short_blocks += sum(b.block_id in _OPTIONAL for b in event.other_blocks)
        return event

    # -- internals -------------------------------------------------------

    def _skip(self, kind: ErrorKind, n: int, detail: str) -> DecodeError:
        err = DecodeError(kind, self._base + self._pos, n, detail)
        self._pos += n
        return err

    def _next(self) -> Event | _NeedData:
        buf = self._buf
        pos = self._pos
        end = len(buf)
        sync = buf.find(SYNC, pos)
        if sync < 0:
            # Keep a trailing 0x7F: it may be the first half of a marker.
            keep = 1 if end > pos and buf[end - 1] == HEADER_ID else 0
            if end - keep > pos:
                return self._skip(ErrorKind.GARBAGE, end - keep - pos, "no sync marker")
            return NEED_DATA
        if sync > pos:
            return self._skip(ErrorKind.GARBAGE, sync - pos, "bytes before sync marker")

        status, length, detail = self._check_header(pos, end)
        if status is _Probe.INVALID:
            return self._skip(ErrorKind.BAD_HEADER, 1, detail)
        if status is _Probe.INCOMPLETE:
            later = self._find_later_ensemble(pos + 1, end) if length else None
            if later is not None:
                return self._skip(
                    ErrorKind.BAD_LENGTH, later - pos, f"declared length {length} overtaken"
                )
            return NEED_DATA
        if not _checksum_ok(buf, pos, length):
            return self._skip(ErrorKind.CHECKSUM, 1, "checksum mismatch")
        try:
            ensemble = _parse(bytes(buf[pos : pos + length]))
        except (_MalformedError, ValueError, struct.error) as err:
            return self._skip(ErrorKind.MALFORMED, length + CHECKSUM_BYTES, str(err))
        self._pos = pos + length + CHECKSUM_BYTES
        self._probe_from = self._pos
        return ensemble

    def _check_header(self, pos: int, end: int) -> tuple[_Probe, int, str]:
        """Validate the header at ``pos``. Returns (status, declared length, reason)."""
        buf = self._buf
        if end - pos < 6:
            return _Probe.INCOMPLETE, 0, ""
        length, n_types = struct.unpack_from("<H", buf, pos + 2)[0], buf[pos + 5]
        header = _HEADER_BYTES + 2 * n_types
        if not _HEADER_BYTES + _BYTES_PER_TYPE + RESERVED_BYTES <= length <= self.max_length:
            return _Probe.INVALID, length, f"declared length {length}"
        if not 1 <= n_types <= (length - _HEADER_BYTES - RESERVED_BYTES) // _BYTES_PER_TYPE:
            return _Probe.INVALID, length, f"{n_types} data types in {length} bytes"
        if end - pos < header:
            return _Probe.INCOMPLETE, 0, ""
        offsets = struct.unpack_from(f"<{n_types}H", buf, pos + 6)
        if (
            len(set(offsets)) != n_types
            or min(offsets) < header
            or max(offsets) > length - RESERVED_BYTES - 2
        ):
            return _Probe.INVALID, length, "offset table outside the ensemble"
        if end - pos < length + CHECKSUM_BYTES:
            return _Probe.INCOMPLETE, length, ""
        return _Probe.VALID, length, ""

    def _find_later_ensemble(self, start: int, end: int) -> int | None:
        """Index of a later complete, checksum-valid ensemble, if the buffer holds one."""
        q = max(start, self._probe_from)
        while True:
            q = self._buf.find(SYNC, q, end)
            if q < 0:
                self._probe_from = max(self._probe_from, end - 1)
                return None
            status, length, _ = self._check_header(q, end)
            if status is _Probe.INCOMPLETE:
                return None
            if status is _Probe.VALID and _checksum_ok(self._buf, q, length):
                return q
            q += 1
            self._probe_from = q


def _byte_sum(buf: bytes | bytearray, pos: int, length: int) -> int:
    # numpy's fixed cost (~2 us) beats the builtin only on longer ensembles.
    if length < _NUMPY_SUM_FROM:
        return sum(memoryview(buf)[pos : pos + length])
    return int(np.frombuffer(buf, dtype=np.uint8, count=length, offset=pos).sum())


def _checksum_ok(buf: bytearray, pos: int, length: int) -> bool:
    total = _byte_sum(buf, pos, length)
    expected = buf[pos + length] | (buf[pos + length + 1] << 8)
    return (total & 0xFFFF) == expected


def checksum(data: bytes) -> int:
    """PD0 checksum of an ensemble's first N bytes: their sum mod 65536."""
    return _byte_sum(data, 0, len(data)) & 0xFFFF


# -- parsing --------------------------------------------------------------


def _blocks(data: bytes) -> list[tuple[int, int, int]]:
    """(id, start, end) of each data block, in offset-table order.

    Each block extends to the next offset (the last to the reserved bytes).
    """
    n_types = data[5]
    offsets = struct.unpack_from(f"<{n_types}H", data, _HEADER_BYTES)
    starts = sorted(offsets)
    block_end = dict(zip(starts, [*starts[1:], len(data) - RESERVED_BYTES], strict=True))
    out = []
    for off in offsets:
        end = block_end[off]
        if end - off < 2:
            raise _MalformedError(f"block at offset {off} too short for its id")
        out.append((data[off] | (data[off + 1] << 8), off, end))
    return out


def _parse(data: bytes) -> Ensemble:
    """Parse one checksum-valid ensemble (``data`` = its N bytes).

    Blocks are read in place (offsets into ``data``), each parser unpacking
    its fields with one precompiled struct: this runs for every ensemble.
    """
    blocks = _blocks(data)
    fixed = next((_parse_fixed(data[o:e]) for i, o, e in blocks if i == ID_FIXED_LEADER), None)
    if fixed is None:
        raise _MalformedError("fixed leader missing")
    profile_bytes = 2 * fixed.n_cells * fixed.n_beams
    variable: VariableLeader | None = None
    bottom: BottomTrack | None = None
    velocity: VelocityProfile | None = None
    others: list[RawBlock] = []
    for block_id, off, end in blocks:
        if block_id == ID_FIXED_LEADER:
            continue
        if block_id == ID_VARIABLE_LEADER:
            variable = _parse_variable(data, off, end)
        elif block_id == ID_BOTTOM_TRACK and end - off >= _MIN_BOTTOM_TRACK:
            bottom = _parse_bottom_track(data, off, end)
        elif block_id == ID_VELOCITY and end - off >= 2 + profile_bytes:
            velocity = VelocityProfile(data[off + 2 : off + 2 + profile_bytes], fixed.n_beams)
        else:
            others.append(RawBlock(block_id, data[off + 2 : end]))
    if variable is None:
        raise _MalformedError("variable leader missing")
    return Ensemble(fixed, variable, bottom, velocity, tuple(others))


#: Blocks decoded when long enough for their fields, kept raw otherwise.
_OPTIONAL = frozenset((ID_BOTTOM_TRACK, ID_VELOCITY))


def _need(size: int, n: int, what: str) -> None:
    if size < n:
        raise _MalformedError(f"{what} block of {size} bytes, need {n}")


# Fixed leader bytes 0-29: id, firmware version and revision, system configuration,
# 2 skipped, beams, cells, pings, cell length, 11 skipped, coordinate transform,
# heading alignment and bias.
_FIXED = struct.Struct("<2xBBH2xBBHH11xBhh")


@functools.lru_cache(maxsize=16)
def _parse_fixed(b: bytes) -> FixedLeader:
    """The fixed leader; an instrument repeats the same bytes, so the value is cached."""
    _need(len(b), _MIN_FIXED, "fixed leader")
    version, revision, system_config, beams, cells, pings, cell_cm, coord, align, bias = (
        _FIXED.unpack_from(b)
    )
    serial = struct.unpack_from("<I", b, 54)[0] if len(b) >= 58 else 0
    return FixedLeader(
        firmware_version=version,
        firmware_revision=revision,
        system_config=system_config,
        n_beams=beams,
        n_cells=cells,
        pings_per_ensemble=pings,
        cell_length_cm=cell_cm,
        coord_transform=coord,
        heading_alignment_cdeg=align,
        heading_bias_cdeg=bias,
        serial_number=serial,
        beam_angle_byte=b[58] if len(b) >= 59 else 0,
    )


# Variable leader bytes 0-27: id, ensemble number, RTC (yy mm dd hh mm ss hundredths),
# ensemble number MSB, 2 skipped (BIT), sound speed, depth, heading, pitch, roll,
# salinity, temperature.
_VARIABLE = struct.Struct("<2xH7BB2xHHHhhHh")
_Y2K_CLOCK = struct.Struct("<8B")  # bytes 57-64: century, year, month ... hundredths
_Y2K_AT = 57
_Y2K_END = 65


def _clock_time(clock: tuple[int, ...]) -> datetime | None:
    """(century, year, month, day, hour, minute, second, hundredths) as UTC, None if invalid."""
    century, yy, month, day, hour, minute, second, hundredths = clock
    if hundredths > 99:
        return None
    try:
        return datetime(
            century * 100 + yy, month, day, hour, minute, second, hundredths * 10_000, tzinfo=UTC
        )
    except ValueError:
        return None


def _parse_variable(data: bytes, off: int, end: int) -> VariableLeader:
    _need(end - off, _MIN_VARIABLE, "variable leader")
    fields = _VARIABLE.unpack_from(data, off)
    low, rtc, high, state = fields[0], fields[1:8], fields[8], fields[9:]
    time = None
    if end - off >= _Y2K_END:  # Y2K clock: the century is explicit
        time = _clock_time(_Y2K_CLOCK.unpack_from(data, off + _Y2K_AT))
    if time is None:  # no Y2K clock, or not a valid one: the RTC, in the 2000s
        time = _clock_time((20, *rtc))
    if time is None:
        raise _MalformedError(f"RTC {rtc} is not a time")
    sos, depth, heading, pitch, roll, salinity, temperature = state
    return VariableLeader(
        ensemble_number=low | (high << 16),
        time=time,
        speed_of_sound_m_s=sos,
        depth_dm=depth,
        heading_cdeg=heading,
        pitch_cdeg=pitch,
        roll_cdeg=roll,
        salinity_ppt=salinity,
        temperature_cdeg_c=temperature,
    )


# Bottom track bytes 0-43: id, pings, 2 skipped, correlation threshold (BC), 9 skipped,
# per beam range, velocity, correlation, amplitude, percent good; bytes 77-80 are the
# range high bytes (optional).
_BOTTOM_TRACK = struct.Struct("<2xH2xB9x4H4h4B4B4B")
_BC_AT = 6
_RANGE_HIGH_AT = 77
_RANGE_HIGH_END = 81


def _parse_bottom_track(data: bytes, off: int, end: int) -> BottomTrack:
    f = _BOTTOM_TRACK.unpack_from(data, off)
    if end - off >= _RANGE_HIGH_END:
        h = data[off + _RANGE_HIGH_AT : off + _RANGE_HIGH_END]
        ranges = (f[2] | h[0] << 16, f[3] | h[1] << 16, f[4] | h[2] << 16, f[5] | h[3] << 16)
    else:
        ranges = f[2:6]
    return BottomTrack(
        velocity_mm_s=f[6:10],
        range_cm=ranges,
        correlation=f[10:14],
        eval_amplitude=f[14:18],
        percent_good=f[18:22],
        pings_per_ensemble=f[0],
        correlation_min=f[1],
    )


# -- encoding -------------------------------------------------------------


def _fixed_bytes(f: FixedLeader) -> bytes:
    out = bytearray(FIXED_LEADER_BYTES)
    struct.pack_into(
        "<HBBH", out, 0, ID_FIXED_LEADER, f.firmware_version, f.firmware_revision, f.system_config
    )
    out[8], out[9] = f.n_beams, f.n_cells
    struct.pack_into("<HH", out, 10, f.pings_per_ensemble, f.cell_length_cm)
    out[25] = f.coord_transform
    struct.pack_into("<hh", out, 26, f.heading_alignment_cdeg, f.heading_bias_cdeg)
    struct.pack_into("<I", out, 54, f.serial_number)
    out[58] = f.beam_angle_byte
    return bytes(out)


def _variable_bytes(v: VariableLeader) -> bytes:
    out = bytearray(VARIABLE_LEADER_BYTES)
    t = v.time
    hundredths = t.microsecond // 10_000
    struct.pack_into("<HH", out, 0, ID_VARIABLE_LEADER, v.ensemble_number & 0xFFFF)
    out[4:11] = bytes((t.year % 100, t.month, t.day, t.hour, t.minute, t.second, hundredths))
    out[11] = v.ensemble_number >> 16
    struct.pack_into(
        "<HHHhhHh",
        out,
        14,
        v.speed_of_sound_m_s,
        v.depth_dm,
        v.heading_cdeg,
        v.pitch_cdeg,
        v.roll_cdeg,
        v.salinity_ppt,
        v.temperature_cdeg_c,
    )
    out[57:65] = bytes(
        (t.year // 100, t.year % 100, t.month, t.day, t.hour, t.minute, t.second, hundredths)
    )
    return bytes(out)


def _bottom_track_bytes(bt: BottomTrack) -> bytes:
    out = bytearray(BOTTOM_TRACK_BYTES)
    struct.pack_into("<HH", out, 0, ID_BOTTOM_TRACK, bt.pings_per_ensemble)
    out[_BC_AT] = bt.correlation_min
    struct.pack_into("<4H", out, 16, *(r & 0xFFFF for r in bt.range_cm))
    struct.pack_into("<4h", out, 24, *bt.velocity_mm_s)
    out[32:36] = bytes(bt.correlation)
    out[36:40] = bytes(bt.eval_amplitude)
    out[40:44] = bytes(bt.percent_good)
    out[77:81] = bytes(r >> 16 for r in bt.range_cm)
    return bytes(out)


def _velocity_bytes(p: VelocityProfile) -> bytes:
    return struct.pack("<H", ID_VELOCITY) + p.data


def encode(ensemble: Ensemble) -> bytes:
    """Encode an ensemble as PD0 bytes, checksum included.

    Block order: fixed leader, variable leader, velocity, other blocks, bottom
    track. Fields dvlbridge does not model are written as zero.
    """
    blocks = [_fixed_bytes(ensemble.fixed), _variable_bytes(ensemble.variable)]
    if ensemble.velocity is not None:
        blocks.append(_velocity_bytes(ensemble.velocity))
    blocks.extend(struct.pack("<H", b.block_id) + b.payload for b in ensemble.other_blocks)
    if ensemble.bottom_track is not None:
        blocks.append(_bottom_track_bytes(ensemble.bottom_track))
    return assemble(blocks)


def assemble(blocks: list[bytes]) -> bytes:
    """Frame data blocks (each starting with its id) as one ensemble: header, offsets, checksum.

    The blocks are written as given, so this also builds ensembles the encoder
    never would (short or unknown blocks), for tests and fuzzing.
    """
    if not 1 <= len(blocks) <= 255:
        raise EncodeError(f"an ensemble holds 1-255 data types, got {len(blocks)}")
    header_len = 6 + 2 * len(blocks)
    offsets = []
    pos = header_len
    for block in blocks:
        offsets.append(pos)
        pos += len(block)
    length = pos + RESERVED_BYTES
    if length > 0xFFFF:
        raise EncodeError(f"ensemble of {length} bytes exceeds the PD0 length field")
    body = bytearray(struct.pack("<BBHBB", HEADER_ID, HEADER_ID, length, 0, len(blocks)))
    body += struct.pack(f"<{len(offsets)}H", *offsets)
    for block in blocks:
        body += block
    body += bytes(RESERVED_BYTES)
    return bytes(body) + struct.pack("<H", checksum(bytes(body)))


def decode_all(
    data: bytes, max_length: int = DEFAULT_MAX_LENGTH
) -> tuple[list[Event], DecoderStats]:
    """Decode a whole byte string (a file): every event, and the decoder's counters."""
    decoder = Pd0Decoder(max_length)
    decoder.feed(data)
    events = list(decoder.events())
    tail = decoder.close()
    if tail is not None:
        events.append(tail)
    return events, decoder.stats


def split_ensembles(data: bytes) -> list[bytes]:
    """Cut a clean PD0 recording into the raw bytes of its ensembles by their declared lengths.

    Nothing is validated: this is for files known to be clean (use :class:`Pd0Decoder`
    for anything else). A trailing piece shorter than a header is left out.
    """
    out: list[bytes] = []
    pos = 0
    while pos + 4 <= len(data):
        (length,) = struct.unpack_from("<H", data, pos + 2)
        out.append(data[pos : pos + length + CHECKSUM_BYTES])
        pos += length + CHECKSUM_BYTES
    return out
