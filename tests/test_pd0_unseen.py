"""PD0 as other instruments, firmware and acquisition software write it.

Each ensemble here is built byte by byte with ``struct`` (not with the project's
encoder) in layouts the real files in ``data/`` do not show, and the decoder's
reading is checked against the plain reader of ``plain_pd0``.
"""

from __future__ import annotations

import random
import struct
from pathlib import Path

import pytest
from conftest import REPO
from support import plain_pd0
from test_pd0_real_files import assert_same

from dvlbridge.commands.decode import ensemble_json
from dvlbridge.config import DvlConfig
from dvlbridge.frames import Ensemble
from dvlbridge.pd0 import DecodeError, ErrorKind, Pd0Decoder, decode_all
from dvlbridge.velocity import NoVelocity, VelocitySolver


def fixed_block(size: int = 59, cells: int = 2, beams: int = 4, ex: int = 0x00) -> bytes:
    b = bytearray(size)
    struct.pack_into("<HBBH", b, 0, 0x0000, 50, 40, 0x414A)
    b[8], b[9] = beams, cells
    struct.pack_into("<HH", b, 10, 5, 50)
    b[25] = ex
    if size >= 58:
        struct.pack_into("<I", b, 54, 9876)
    if size >= 59:
        b[58] = 20
    return bytes(b)


def variable_block(number: int, size: int = 65, heading: int = 12345) -> bytes:
    b = bytearray(size)
    struct.pack_into("<HH", b, 0, 0x0080, number & 0xFFFF)
    b[4:11] = bytes((24, 3, 15, 10, 20, 30, 45))
    b[11] = number >> 16
    struct.pack_into("<HHHhhHh", b, 14, 1500, 120, heading, -250, 310, 35, 1234)
    if size >= 65:
        b[57:65] = bytes((20, 24, 3, 15, 10, 20, 30, 45))
    return bytes(b)


def bottom_block(size: int = 85, velocity: tuple[int, ...] = (100, -200, 300, -400)) -> bytes:
    b = bytearray(size)
    struct.pack_into("<HH", b, 0, 0x0600, 7)
    b[6] = 220
    struct.pack_into("<4H4h", b, 16, 1000, 1100, 1200, 1300, *velocity)
    b[32:44] = bytes((250, 240, 230, 225, 80, 81, 82, 83, 100, 100, 100, 100))
    if size >= 81:
        b[77:81] = bytes((0, 1, 0, 2))
    return bytes(b)


def velocity_block(cells: int = 2, beams: int = 4) -> bytes:
    values = [(-1) ** i * (i * 37) for i in range(cells * beams)]
    return struct.pack(f"<H{cells * beams}h", 0x0100, *values)


def frame(blocks: list[bytes], order: list[int] | None = None) -> bytes:
    """Header, offset table (in ``order`` of the blocks), blocks, 2 reserved bytes, checksum."""
    n = len(blocks)
    offsets, pos = [], 6 + 2 * n
    for b in blocks:
        offsets.append(pos)
        pos += len(b)
    length = pos + 2
    table = [offsets[i] for i in (order or range(n))]
    body = struct.pack(f"<BBHBB{n}H", 0x7F, 0x7F, length, 0, n, *table)
    body += b"".join(blocks) + b"\x00\x00"
    return body + struct.pack("<H", sum(body) % 65536)


def winriver_like(number: int, extra: int) -> bytes:
    """Fixed, variable, velocity, bottom track, then ``extra`` acquisition-software blocks."""
    rng = random.Random(number)
    blocks = [fixed_block(), variable_block(number), velocity_block(), bottom_block()]
    for i in range(extra):
        payload = bytes(rng.randrange(256) for _ in range(rng.choice((0, 1, 9, 40))))
        blocks.append(struct.pack("<H", 0x2000 + i) + payload)
    return frame(blocks)


def only_ensembles(data: bytes) -> list[Ensemble]:
    events, _ = decode_all(data)
    return [e for e in events if isinstance(e, Ensemble)]


def check_against_plain(data: bytes) -> list[Ensemble]:
    ensembles = only_ensembles(data)
    plain = plain_pd0.read(data)
    assert len(ensembles) == len(plain)
    for e, p in zip(ensembles, plain, strict=True):
        assert_same(e, p)
    return ensembles


@pytest.mark.parametrize("extra", [31, 35, 64, 251])
def test_many_data_types_are_all_kept(extra: int) -> None:
    """WinRiver II writes 35-68 blocks per ensemble; 255 is the most a header can declare."""
    data = winriver_like(1, 0) + winriver_like(2, extra) + winriver_like(3, 2)
    events, stats = decode_all(data)
    assert stats.header_errors == 0 and stats.bytes_skipped == 0
    ensembles = check_against_plain(data)
    assert [e.variable.ensemble_number for e in ensembles] == [1, 2, 3]
    assert len(ensembles[1].other_blocks) == extra
    assert ensembles[1].bottom_track is not None and all(ensembles[1].bt_valid)
    assert all(isinstance(e, Ensemble) for e in events)


def test_a_count_of_data_types_that_cannot_fit_is_a_bad_header() -> None:
    good = winriver_like(2, 0)
    bad = bytearray(winriver_like(1, 0))
    bad[5] = (len(bad) - 2 - 6 - 2) // 4 + 1  # one more than the declared length holds
    events, stats = decode_all(bytes(bad) + good)
    assert stats.header_errors >= 1
    assert [e.variable.ensemble_number for e in events if isinstance(e, Ensemble)] == [2]


@pytest.mark.parametrize(
    ("fixed", "variable", "bottom"),
    [(59, 65, 85), (60, 60, 81), (59, 77, 85), (58, 65, 44), (50, 28, 81)],
)
def test_block_sizes_of_other_families(fixed: int, variable: int, bottom: int) -> None:
    """Fixed leaders of 50-60 bytes, variable leaders of 28-77, bottom track of 44-85."""
    blocks = [fixed_block(fixed), variable_block(7, variable), velocity_block()]
    blocks.append(bottom_block(bottom))
    (e,) = check_against_plain(frame(blocks))
    assert e.bottom_track is not None
    assert e.bottom_track.range_cm[1] == (1100 + 65536 if bottom >= 81 else 1100)


def test_an_offset_table_in_any_order() -> None:
    blocks = [fixed_block(), variable_block(3), velocity_block(), bottom_block()]
    (e,) = check_against_plain(frame(blocks, order=[3, 1, 0, 2]))
    assert e.bottom_track is not None and e.velocity is not None


@pytest.mark.parametrize(
    "damage",
    ["offset_into_header", "offset_past_end", "duplicate_offset"],
)
def test_an_impossible_offset_table_costs_one_ensemble(damage: str) -> None:
    raw = bytearray(winriver_like(1, 0))
    if damage == "offset_into_header":
        struct.pack_into("<H", raw, 8, 4)
    elif damage == "offset_past_end":
        struct.pack_into("<H", raw, 8, len(raw))
    else:
        raw[8:10] = raw[6:8]
    raw[-2:] = struct.pack("<H", sum(raw[:-2]) % 65536)  # a checksum that holds
    events, stats = decode_all(bytes(raw) + winriver_like(2, 0))
    assert [e.variable.ensemble_number for e in events if isinstance(e, Ensemble)] == [2]
    assert stats.header_errors >= 1 and stats.malformed == 0


def test_unknown_block_ids_are_kept_byte_for_byte() -> None:
    odd = [struct.pack("<H", 0x3000) + b"vmdas", struct.pack("<H", 0x7F7F), b"\x01\x0a" + b"x" * 20]
    blocks = [fixed_block(), variable_block(4), *odd, bottom_block()]
    (e,) = check_against_plain(frame(blocks))
    assert [(b.block_id, b.payload) for b in e.other_blocks] == [
        (0x3000, b"vmdas"),
        (0x7F7F, b""),
        (0x0A01, b"x" * 20),
    ]


def test_a_short_bottom_track_is_kept_raw_not_the_ensemble_lost() -> None:
    blocks = [fixed_block(), variable_block(5), velocity_block(), bottom_block()[:30]]
    decoder = Pd0Decoder()
    decoder.feed(frame(blocks))
    (e,) = list(decoder.events())
    assert isinstance(e, Ensemble) and e.bottom_track is None
    assert [b.block_id for b in e.other_blocks] == [0x0600]
    assert decoder.stats.short_blocks == 1 and decoder.stats.malformed == 0
    assert ensemble_json(e)["bt_velocity"] == [None] * 4
    assert VelocitySolver(DvlConfig()).begin(e) is NoVelocity.NO_BOTTOM_TRACK


def test_a_velocity_block_shorter_than_the_fixed_leader_says_is_kept_raw() -> None:
    """E.g. a fifth beam counted in the fixed leader but carried in a block of its own."""
    blocks = [fixed_block(beams=5), variable_block(6), velocity_block(beams=4), bottom_block()]
    (e,) = check_against_plain(frame(blocks))
    assert e.velocity is None and [b.block_id for b in e.other_blocks] == [0x0100]
    assert e.bottom_track is not None and all(e.bt_valid)


def test_recorded_values_outside_the_usual_ranges_are_reported_as_recorded() -> None:
    """Percent good 255 and a heading of 360.00 degrees or more are data, not corruption."""
    bt = bytearray(bottom_block())
    bt[40:44] = bytes((255, 100, 100, 100))
    blocks = [fixed_block(), variable_block(8, heading=36050), bytes(bt)]
    (e,) = check_against_plain(frame(blocks))
    assert e.bottom_track is not None and e.bottom_track.percent_good[0] == 255
    assert e.variable.heading_cdeg == 36050


def test_an_unset_y2k_clock_falls_back_to_the_rtc() -> None:
    variable = bytearray(variable_block(10))
    variable[57:65] = bytes(8)  # written as zeros: not a date
    (e,) = only_ensembles(frame([fixed_block(), bytes(variable), bottom_block()]))
    assert e.variable.time.isoformat() == "2024-03-15T10:20:30.450000+00:00"


def test_an_rtc_that_is_no_time_at_all_is_malformed() -> None:
    variable = bytearray(variable_block(11))
    variable[57:65] = bytes(8)
    variable[5] = 13  # month 13
    events, stats = decode_all(frame([fixed_block(), bytes(variable)]) + winriver_like(12, 0))
    assert stats.malformed == 1
    assert [e.variable.ensemble_number for e in events if isinstance(e, Ensemble)] == [12]


def test_transformed_ensemble_from_unseen_firmware() -> None:
    """Earth coordinates, 3-beam solution: the error velocity is bad, the rest is valid."""
    blocks = [
        fixed_block(ex=0x1F),
        variable_block(9),
        bottom_block(velocity=(100, -200, 300, -32768)),
    ]
    (e,) = check_against_plain(frame(blocks))
    assert e.fixed.coordinates.name == "EARTH"
    assert e.bt_valid == (True, True, True, False)
    assert ensemble_json(e)["bt_velocity"] == [0.1, -0.2, 0.3, None]


REAL = sorted((REPO / "data").rglob("*.ENR")) + sorted((REPO / "data").rglob("*.PD0"))


@pytest.mark.parametrize("path", REAL, ids=lambda p: p.name)
def test_a_file_cut_mid_ensemble(path: Path) -> None:
    """Cut anywhere: every ensemble before the cut, then the rest as one truncated tail."""
    data = path.read_bytes()
    plain = plain_pd0.read(data)
    rng = random.Random(13)
    for cut in sorted(rng.sample(range(1, len(data)), 6)):
        events, stats = decode_all(data[:cut])
        complete = [p for p in plain if p.offset + _size(data, p.offset) <= cut]
        ensembles = [e for e in events if isinstance(e, Ensemble)]
        assert len(ensembles) == len(complete), cut
        tail = cut - (complete[-1].offset + _size(data, complete[-1].offset) if complete else 0)
        if tail:
            assert isinstance(events[-1], DecodeError) and events[-1].kind is ErrorKind.TRUNCATED
            assert stats.truncated == 1 and events[-1].skipped == tail


def _size(data: bytes, offset: int) -> int:
    """An ensemble's bytes, checksum included."""
    return int(struct.unpack_from("<H", data, offset + 2)[0]) + 2


def test_the_last_ensemble_of_a_stream_comes_out_at_once() -> None:
    """No peeking at a next header: a live serial stream ends with a complete ensemble."""
    decoder = Pd0Decoder()
    decoder.feed(winriver_like(1, 40))
    assert [e.variable.ensemble_number for e in decoder.events() if isinstance(e, Ensemble)] == [1]
