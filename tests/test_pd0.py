"""The PD0 codec: round trip, robustness, the real recording and its damaged copies."""

from __future__ import annotations

import itertools
import random
import struct
from datetime import UTC, datetime

import numpy as np
import pytest
from conftest import TEST_DATA
from hypothesis import given
from hypothesis import strategies as st
from support.strategies import KNOWN_IDS, ensembles, u8, u16

from dvlbridge.frames import (
    BAD_VELOCITY,
    BottomTrack,
    CoordinateSystem,
    Ensemble,
    FixedLeader,
    RawBlock,
    VariableLeader,
)
from dvlbridge.pd0 import (
    ID_BOTTOM_TRACK,
    ID_FIXED_LEADER,
    NEED_DATA,
    DecodeError,
    ErrorKind,
    Event,
    Pd0Decoder,
    assemble,
    checksum,
    decode_all,
    encode,
)


def feed_chunks(data: bytes, cuts: list[int]) -> list[Event]:
    """Decode ``data`` cut at ``cuts``, draining after every chunk, then close."""
    decoder = Pd0Decoder()
    bounds = [0, *sorted({c for c in cuts if 0 < c < len(data)}), len(data)]
    events: list[Event] = []
    for a, b in itertools.pairwise(bounds):
        decoder.feed(data[a:b])
        events.extend(decoder.events())
    tail = decoder.close()
    if tail is not None:
        events.append(tail)
    return events


def only_ensembles(events: list[Event]) -> list[Ensemble]:
    return [e for e in events if isinstance(e, Ensemble)]


def numbers(events: list[Event]) -> list[int]:
    return [e.variable.ensemble_number for e in only_ensembles(events)]


# -- round trip and robustness ------------------------------------------------


@given(ensembles())
def test_decode_encode_round_trip(ensemble: Ensemble) -> None:
    events, stats = decode_all(encode(ensemble))
    assert events == [ensemble]
    assert stats.bytes_skipped == 0


@given(st.lists(ensembles(), min_size=1, max_size=4), st.lists(st.integers(0, 4000)))
def test_a_run_of_ensembles_decodes_in_any_chunking(run: list[Ensemble], cuts: list[int]) -> None:
    events = feed_chunks(b"".join(encode(e) for e in run), cuts)
    assert events == run


segments = st.one_of(
    st.binary(max_size=64),
    ensembles().map(encode),
    # a valid ensemble with one byte changed, or cut short
    st.tuples(ensembles().map(encode), st.integers(0), u8).map(
        lambda t: t[0][: t[1] % len(t[0])] + bytes([t[2]]) + t[0][t[1] % len(t[0]) + 1 :]
    ),
    st.tuples(ensembles().map(encode), st.integers(1)).map(lambda t: t[0][: t[1] % len(t[0])]),
    # checksum-valid ensembles of arbitrary blocks (short, unknown, duplicated ids)
    st.lists(
        st.tuples(st.sampled_from(KNOWN_IDS) | u16, st.binary(max_size=90)).map(
            lambda t: struct.pack("<H", t[0]) + t[1]
        )
        | st.binary(min_size=1, max_size=3),
        min_size=1,
        max_size=6,
    ).map(assemble),
)


@given(st.lists(segments, max_size=6).map(b"".join), st.lists(st.integers(0, 3000)))
def test_any_bytes_in_any_chunking_give_only_ensembles_or_errors(
    data: bytes, cuts: list[int]
) -> None:
    decoder = Pd0Decoder()
    bounds = [0, *sorted({c for c in cuts if 0 < c < len(data)}), len(data)]
    for a, b in itertools.pairwise(bounds):
        decoder.feed(data[a:b])
        for event in decoder.events():
            assert isinstance(event, Ensemble | DecodeError)
        assert decoder.buffered <= decoder.max_length + 2 + (b - a)
    tail = decoder.close()
    assert tail is None or tail.kind is ErrorKind.TRUNCATED
    assert decoder.buffered == 0
    assert decoder.stats.bytes_in == len(data)
    assert decoder.stats.bytes_skipped <= len(data)


@given(
    st.lists(ensembles(), min_size=3, max_size=5),
    st.data(),
    st.sampled_from(["checksum", "length", "truncate"]),
)
def test_a_damaged_ensemble_costs_only_itself(
    run: list[Ensemble], data: st.DataObject, damage: str
) -> None:
    frames = [encode(e) for e in run]
    k = data.draw(st.integers(0, len(frames) - 1), label="damaged")
    hit = bytearray(frames[k])
    if damage == "checksum":
        hit[-1 - data.draw(st.integers(0, 1))] ^= data.draw(st.integers(1, 255))
    elif damage == "length":
        true_length = len(hit) - 2
        new = data.draw(st.integers(0, 0xFFFF).filter(lambda n: n != true_length))
        struct.pack_into("<H", hit, 2, new)
    else:
        hit = hit[: data.draw(st.integers(1, len(hit) - 1))]
    frames[k] = bytes(hit)
    stream = b"".join(frames)
    cuts = data.draw(st.lists(st.integers(0, len(stream))), label="cuts")
    assert only_ensembles(feed_chunks(stream, cuts)) == run[:k] + run[k + 1 :]


# -- stream framing ------------------------------------------------------------


def test_the_last_ensemble_is_emitted_without_waiting_for_the_next_header(
    real_ensembles: list[bytes],
) -> None:
    decoder = Pd0Decoder()
    decoder.feed(real_ensembles[0])
    event = decoder.next_event()
    assert isinstance(event, Ensemble) and event.variable.ensemble_number == 1
    assert decoder.next_event() is NEED_DATA
    assert decoder.buffered == 0


def test_an_ensemble_waits_for_its_last_byte(real_ensembles: list[bytes]) -> None:
    decoder = Pd0Decoder()
    decoder.feed(real_ensembles[0][:-1])
    assert decoder.next_event() is NEED_DATA
    decoder.feed(real_ensembles[0][-1:])
    assert isinstance(decoder.next_event(), Ensemble)


def test_a_declared_length_over_the_bound_is_rejected_at_once() -> None:
    decoder = Pd0Decoder(max_length=2000)
    decoder.feed(bytes.fromhex("7f7f d107 00 01"))  # 2001 bytes declared
    event = decoder.next_event()
    assert isinstance(event, DecodeError) and event.kind is ErrorKind.BAD_HEADER
    assert decoder.stats.header_errors == 1


def test_a_long_declared_length_never_holds_more_than_the_bound() -> None:
    # A plausible header declaring the maximum length, then noise without any sync:
    # the decoder waits for the declared bytes, then gives them up, and never buffers more.
    decoder = Pd0Decoder(max_length=4000)
    header = bytes.fromhex("7f7f a00f 00 01 0800")  # 4000 bytes, one type at offset 8
    decoder.feed(header)
    assert decoder.next_event() is NEED_DATA
    rng = random.Random(1)
    worst = 0
    for _ in range(200):
        decoder.feed(bytes(rng.randrange(0x7F) for _ in range(100)))  # no 0x7F: no sync
        errors = list(decoder.events())
        assert all(isinstance(e, DecodeError) for e in errors)
        worst = max(worst, decoder.buffered)
    assert worst <= 4000 + 2
    assert decoder.stats.checksum_errors == 1


def test_checksum_is_the_byte_sum_mod_65536(real_ensembles: list[bytes]) -> None:
    raw = real_ensembles[0]
    total = sum(raw[:-2])
    assert total > 0xFFFF  # the modulus matters for this ensemble
    assert checksum(raw[:-2]) == total % 65536 == struct.unpack("<H", raw[-2:])[0]


# -- the real recording ----------------------------------------------------------


def test_real_file_decodes_whole(real_pd0: bytes) -> None:
    events, stats = decode_all(real_pd0)
    assert numbers(events) == list(range(1, 691))
    assert stats.ensembles == 690 and stats.checksum_errors == 0 and stats.bytes_skipped == 0


def test_real_file_decodes_the_same_one_byte_at_a_time(real_pd0: bytes) -> None:
    whole, _ = decode_all(real_pd0)
    decoder = Pd0Decoder()
    events: list[Event] = []
    for i in range(len(real_pd0)):
        decoder.feed(real_pd0[i : i + 1])
        events.extend(decoder.events())
    assert decoder.close() is None
    assert events == whole


def test_real_file_decodes_the_same_with_junk_between_ensembles(
    real_pd0: bytes, real_ensembles: list[bytes]
) -> None:
    whole, _ = decode_all(real_pd0)
    rng = random.Random(7)
    parts = []
    for raw in real_ensembles:
        junk = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40)))
        # a sync marker and the start of a plausible header now and then
        parts.append((b"\x7f\x7f" + junk) if rng.random() < 0.3 else junk)
        parts.append(raw)
    events = feed_chunks(b"".join(parts), list(range(0, 2_000_000, 517)))
    assert only_ensembles(events) == only_ensembles(whole)


def test_real_ensemble_206_is_a_two_beam_dropout(real_ensembles: list[bytes]) -> None:
    (e,), _ = decode_all(real_ensembles[205])
    assert isinstance(e, Ensemble) and e.bottom_track is not None
    bt = e.bottom_track
    assert bt.velocity_mm_s == (-78, 71, BAD_VELOCITY, BAD_VELOCITY)
    assert bt.percent_good[2:] == (0, 0)
    assert e.bt_valid == (True, True, False, False)
    np.testing.assert_array_equal(bt.velocity_m_s(), [-0.078, 0.071, np.nan, np.nan])


def test_only_ensemble_206_has_a_bad_bottom_track_beam(real_pd0: bytes) -> None:
    events, _ = decode_all(real_pd0)
    bad = [e.variable.ensemble_number for e in only_ensembles(events) if not all(e.bt_valid)]
    assert bad == [206]


def test_real_bottom_track_block_is_81_bytes(real_ensembles: list[bytes]) -> None:
    raw = real_ensembles[0]
    n_types = raw[5]
    offsets = sorted(struct.unpack_from(f"<{n_types}H", raw, 6))
    ids = {o: struct.unpack_from("<H", raw, o)[0] for o in offsets}
    bounds = [*offsets, len(raw) - 4]  # the last block ends at the reserved bytes
    extent = {o: bounds[i + 1] - o for i, o in enumerate(offsets)}
    bt_offset = next(o for o in offsets if ids[o] == ID_BOTTOM_TRACK)
    assert extent[bt_offset] == 81
    (e,), _ = decode_all(raw)
    assert isinstance(e, Ensemble) and e.bottom_track is not None
    low = struct.unpack_from("<4H", raw, bt_offset + 16)
    assert e.bottom_track.range_cm == low  # no high bytes in an 81-byte block


def test_real_fixed_leader_and_unknown_blocks(real_ensembles: list[bytes]) -> None:
    (e,), _ = decode_all(real_ensembles[0])
    assert isinstance(e, Ensemble)
    f = e.fixed
    assert f.beam_angle_byte == 0  # VmDas writes 0 here ...
    assert f.beam_angle_deg == 30.0  # ... so the system-configuration bits decide
    assert f.n_beams == 4 and f.n_cells == 80 and f.frequency_khz == 75
    assert f.coordinates is CoordinateSystem.BEAM
    assert e.velocity is not None and e.velocity.mm_s().shape == (80, 4)
    assert {b.block_id for b in e.other_blocks} >= {0x0200, 0x0300, 0x0400, 0x3000, 0x30D8}


# -- damaged copies of real ensembles (tests/data/README.md) ------------------------


@pytest.mark.parametrize(
    ("name", "kind"),
    [
        ("vmdas02_bad_checksum.pd0", ErrorKind.CHECKSUM),
        ("vmdas02_long_length.pd0", ErrorKind.BAD_LENGTH),
        ("vmdas02_short_length.pd0", ErrorKind.BAD_HEADER),
        ("vmdas02_truncated.pd0", ErrorKind.CHECKSUM),
    ],
)
@pytest.mark.parametrize("chunk", [1 << 20, 64, 1])
def test_damage_costs_only_the_ensemble_it_hits(name: str, kind: ErrorKind, chunk: int) -> None:
    data = (TEST_DATA / name).read_bytes()
    events = feed_chunks(data, list(range(chunk, len(data), chunk)))
    assert numbers(events) == [205, 207]
    errors = [e for e in events if isinstance(e, DecodeError)]
    assert errors[0].kind is kind
    assert sum(e.skipped for e in errors) == len(data) - 2 * 1921


def test_junk_between_real_ensembles_costs_nothing() -> None:
    data = (TEST_DATA / "vmdas02_junk_between.pd0").read_bytes()
    for chunk in (1 << 20, 64, 1):
        events = feed_chunks(data, list(range(chunk, len(data), chunk)))
        assert numbers(events) == [205, 206, 207]
        tail = events[-1]
        assert isinstance(tail, DecodeError) and tail.kind is ErrorKind.TRUNCATED
        assert tail.skipped == 3


# -- fields ------------------------------------------------------------------------


def _fixed_bytes(length: int, beam_angle_byte: int, system_config: int) -> bytes:
    block = bytearray(length)
    struct.pack_into("<HBBH", block, 0, ID_FIXED_LEADER, 16, 5, system_config)
    block[8], block[9] = 4, 0
    if length > 58:
        block[58] = beam_angle_byte
    return bytes(block)


def _variable_bytes(number: int) -> bytes:
    return encode(
        Ensemble(FixedLeader(), VariableLeader(number, datetime(2022, 6, 8, 1, 2, 3, tzinfo=UTC)))
    )[6 + 4 + 59 : 6 + 4 + 59 + 65]


def test_blocks_are_found_through_the_offset_table() -> None:
    # Unusual order, a 60-byte fixed leader, an unknown block in the middle, an 81-byte
    # bottom track: sizes and positions come from the offset table only.
    bt = bytearray(81)
    struct.pack_into("<H", bt, 0, ID_BOTTOM_TRACK)
    struct.pack_into("<4H4h", bt, 16, 1000, 1001, 1002, 1003, 10, -20, 30, -40)
    bt[40:44] = bytes((100, 100, 100, 100))
    data = assemble(
        [
            bytes(bt),
            struct.pack("<H", 0x7777) + b"unknown",
            _fixed_bytes(60, 20, 0x4000 | 0x0200 | 0x0008 | 0x0002),
            _variable_bytes(0x12345),
        ]
    )
    (e,), _ = decode_all(data)
    assert isinstance(e, Ensemble) and e.bottom_track is not None
    assert e.variable.ensemble_number == 0x12345
    assert e.variable.time == datetime(2022, 6, 8, 1, 2, 3, tzinfo=UTC)
    assert e.bottom_track.velocity_mm_s == (10, -20, 30, -40)
    assert e.bottom_track.range_cm == (1000, 1001, 1002, 1003)
    assert e.other_blocks == (RawBlock(0x7777, b"unknown"),)
    assert e.fixed.beam_angle_deg == 20.0 and e.fixed.convex and e.fixed.frequency_khz == 300


def test_range_high_byte_of_an_85_byte_block() -> None:
    bt = BottomTrack((1, 2, 3, 4), (0x10000 * 3 + 7, 5, 6, 0xFFFFFF))
    e = Ensemble(FixedLeader(), VariableLeader(1, datetime(2022, 6, 8, tzinfo=UTC)), bt)
    (decoded,), _ = decode_all(encode(e))
    assert isinstance(decoded, Ensemble) and decoded.bottom_track is not None
    assert decoded.bottom_track.range_cm == (196615, 5, 6, 0xFFFFFF)
    assert decoded.bottom_track.range_m()[0] == pytest.approx(1966.15)


@pytest.mark.parametrize(
    ("byte58", "config_msb_bits", "expected"),
    [(20, 0b10, 20.0), (0, 0b00, 15.0), (0, 0b01, 20.0), (0, 0b10, 30.0), (0, 0b11, None)],
)
def test_beam_angle_falls_back_to_the_system_configuration(
    byte58: int, config_msb_bits: int, expected: float | None
) -> None:
    config = 0x4000 | (config_msb_bits << 8) | 0x0008
    (e,), _ = decode_all(assemble([_fixed_bytes(59, byte58, config), _variable_bytes(1)]))
    assert isinstance(e, Ensemble)
    assert e.fixed.beam_angle_deg == expected


def test_a_short_fixed_leader_has_no_beam_angle_byte() -> None:
    (e,), _ = decode_all(assemble([_fixed_bytes(58, 25, 0x4000 | 0x0100), _variable_bytes(1)]))
    assert isinstance(e, Ensemble) and e.fixed.beam_angle_byte == 0
    assert e.fixed.beam_angle_deg == 20.0


@pytest.mark.parametrize(
    ("velocity", "correlation", "percent_good"),
    [(BAD_VELOCITY, 250, 100), (123, 219, 100), (123, 250, 0)],
)
def test_a_beam_is_rejected_by_sentinel_correlation_or_per_beam_percent_good(
    velocity: int, correlation: int, percent_good: int
) -> None:
    bt = BottomTrack(
        (velocity, 5, 6, 7),
        (1000, 1000, 1000, 1000),
        correlation=(correlation, 250, 250, 250),
        percent_good=(percent_good, 100, 100, 100),
        correlation_min=220,
    )
    assert bt.valid(CoordinateSystem.BEAM) == (False, True, True, True)
    assert np.isnan(bt.velocity_m_s()[0]) and not np.isnan(bt.velocity_m_s()[1:]).any()
    # what was recorded stays recorded: only the sentinel reads as NaN
    assert np.isnan(bt.recorded_m_s()[0]) == (velocity == BAD_VELOCITY)


def test_range_zero_alone_does_not_reject_a_beam() -> None:
    """Range is reported per beam but is no validity flag: see docs/coordinates.md."""
    bt = BottomTrack((123, 5, 6, 7), (0, 1000, 1000, 1000), correlation_min=220)
    assert bt.valid(CoordinateSystem.BEAM) == (True,) * 4


def test_beam_current_meter_percent_good_0_0_0_1_keeps_four_beams() -> None:
    """A current instrument in beam coordinates: high correlation, non-sentinel velocities."""
    bt = BottomTrack(
        (-412, 388, -95, 120),
        (112, 125, 118, 130),
        correlation=(243, 253, 248, 250),
        percent_good=(0, 0, 0, 1),
        correlation_min=220,
    )
    assert bt.valid(CoordinateSystem.BEAM) == (True,) * 4


@pytest.mark.parametrize(
    "coords", [CoordinateSystem.INSTRUMENT, CoordinateSystem.SHIP, CoordinateSystem.EARTH]
)
def test_transformed_components_are_judged_by_the_sentinel_only(
    coords: CoordinateSystem,
) -> None:
    """X, Y, Z and error: range, correlation and percent good belong to beams, not to these."""
    bt = BottomTrack(
        (-412, 388, -95, BAD_VELOCITY),
        (0, 1000, 0, 1000),
        correlation=(0, 250, 0, 250),
        percent_good=(100, 0, 0, 0),
        correlation_min=220,
    )
    assert bt.valid(coords) == (True, True, True, False)
    assert bt.beams_detected() == (False, True, False, True)


def test_missing_leader_is_malformed_not_a_crash() -> None:
    events, stats = decode_all(assemble([_fixed_bytes(59, 20, 0x4000)]))
    assert [e.kind for e in events if isinstance(e, DecodeError)] == [ErrorKind.MALFORMED]
    assert stats.malformed == 1
