"""Every real PD0 file the project has, decoded and compared value by value with a plain reader."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import REPO, TEST_DATA
from support import plain_pd0

from dvlbridge.commands.decode import ensemble_json
from dvlbridge.frames import Ensemble
from dvlbridge.pd0 import DecodeError, ErrorKind, decode_all

NOT_PD0 = {".csv", ".md"}
REAL_FILES = sorted(
    p
    for root in (REPO / "data", TEST_DATA)
    for p in root.rglob("*")
    if p.is_file() and p.suffix.lower() not in NOT_PD0
)


def test_the_real_files_are_all_here() -> None:
    names = {p.name for p in REAL_FILES}
    assert {"vmdas02_os.ENR", "RDI_withBT.000", "winriver01.PD0"} <= names
    assert {p.name for p in TEST_DATA.glob("*.pd0")} <= names


def plain_time(v: dict[str, Any]) -> datetime:
    """The Y2K clock when the variable leader has one, else the RTC in the 2000s."""
    clock: tuple[int, ...] = v["y2k"] if "y2k" in v else (20, *v["rtc"])
    century, yy, month, day, hour, minute, second, hundredths = clock
    year = century * 100 + yy
    return datetime(year, month, day, hour, minute, second, hundredths * 10_000, tzinfo=UTC)


def assert_same(e: Ensemble, p: plain_pd0.PlainEnsemble) -> None:
    f, fx = e.fixed, p.fixed
    assert (f.firmware_version, f.firmware_revision, f.system_config) == (
        fx["version"],
        fx["revision"],
        fx["config"],
    )
    assert (f.n_beams, f.n_cells, f.pings_per_ensemble, f.cell_length_cm) == (
        fx["beams"],
        fx["cells"],
        fx["pings"],
        fx["cell_cm"],
    )
    assert (f.coord_transform, f.heading_alignment_cdeg, f.heading_bias_cdeg) == (
        fx["ex"],
        fx["alignment"],
        fx["bias"],
    )
    assert (f.serial_number, f.beam_angle_byte) == (fx["serial"], fx["angle"])
    v, vx = e.variable, p.variable
    assert v.ensemble_number == vx["number"] and v.time == plain_time(vx)
    assert (v.speed_of_sound_m_s, v.depth_dm, v.salinity_ppt, v.temperature_cdeg_c) == (
        vx["sound"],
        vx["depth"],
        vx["salinity"],
        vx["temperature"],
    )
    assert (v.heading_cdeg, v.pitch_cdeg, v.roll_cdeg) == (vx["heading"], vx["pitch"], vx["roll"])
    assert (e.bottom_track is None) == (p.bottom is None)
    if e.bottom_track is not None and p.bottom is not None:
        bt, bx = e.bottom_track, p.bottom
        assert bt.velocity_mm_s == bx["velocity"] and bt.range_cm == bx["range"]
        assert bt.correlation == bx["correlation"] and bt.eval_amplitude == bx["amplitude"]
        assert bt.percent_good == bx["percent_good"]
        assert bt.pings_per_ensemble == bx["pings"] and bt.correlation_min == bx["bc"]
    assert (None if e.velocity is None else e.velocity.data) == p.velocity
    # every other block, unknown ids included, is kept byte for byte and in order
    kept = [(b.block_id, b.payload) for b in e.other_blocks]
    decoded_ids = {0x0000, 0x0080}
    decoded_ids |= {0x0600} if e.bottom_track is not None else set()
    decoded_ids |= {0x0100} if e.velocity is not None else set()
    expected = [(i, b[2:]) for i, b in p.blocks if i not in decoded_ids]
    assert kept == expected


@pytest.mark.parametrize("path", REAL_FILES, ids=lambda p: str(Path(p).relative_to(REPO)))
def test_every_ensemble_matches_the_plain_reader(path: Path) -> None:
    data = path.read_bytes()
    events, stats = decode_all(data)
    ensembles = [e for e in events if isinstance(e, Ensemble)]
    plain = plain_pd0.read(data)
    assert len(ensembles) == len(plain) > 0
    assert stats.malformed == 0 and stats.short_blocks == 0
    for e, p in zip(ensembles, plain, strict=True):
        assert_same(e, p)


@pytest.mark.parametrize("path", REAL_FILES, ids=lambda p: str(Path(p).relative_to(REPO)))
def test_decode_prints_bottom_track_as_recorded(path: Path) -> None:
    data = path.read_bytes()
    events, _ = decode_all(data)
    ensembles = [e for e in events if isinstance(e, Ensemble)]
    for e, p in zip(ensembles, plain_pd0.read(data), strict=True):
        out = ensemble_json(e)
        assert p.bottom is not None
        recorded = [None if v == plain_pd0.SENTINEL else v / 1000.0 for v in p.bottom["velocity"]]
        assert out["bt_velocity"] == pytest.approx(recorded)
        assert out["bt_percent_good"] == list(p.bottom["percent_good"])
        assert out["coord"] == ("beam", "instrument", "ship", "earth")[(p.fixed["ex"] >> 3) & 3]
        assert len(out["bt_valid"]) == 4


def test_earth_file_counts_and_its_cut_end() -> None:
    """RDI_withBT.000: 1721 ensembles, the file cut inside the 1722nd."""
    events, stats = decode_all((REPO / "data" / "pd0-corpus" / "RDI_withBT.000").read_bytes())
    ensembles = [e for e in events if isinstance(e, Ensemble)]
    assert len(ensembles) == 1721 and stats.checksum_errors == 0
    assert isinstance(events[-1], DecodeError) and events[-1].kind is ErrorKind.TRUNCATED
    assert {e.fixed.coordinates.name for e in ensembles} == {"EARTH"}
    valid = [e.bt_valid for e in ensembles]
    assert valid.count((True,) * 4) == 898
    assert valid.count((False,) * 4) == 820
    assert valid.count((True, True, True, False)) == 3


def test_ship_file_keeps_every_valid_component() -> None:
    """winriver01.PD0: percent good 0,0,0,100 with four valid components must not null them."""
    events, _ = decode_all((REPO / "data" / "pd0-corpus" / "winriver01.PD0").read_bytes())
    ensembles = [e for e in events if isinstance(e, Ensemble)]
    assert len(ensembles) == 262
    assert {e.fixed.coordinates.name for e in ensembles} == {"SHIP"}
    patterns = [e.bottom_track.percent_good for e in ensembles if e.bottom_track is not None]
    assert patterns.count((0, 0, 0, 100)) == 251
    for e in ensembles:
        assert e.bottom_track is not None
        recorded = np.array(e.bottom_track.velocity_mm_s) != -32768
        assert e.bt_valid == tuple(recorded)
        assert all(e.bt_valid[:3])
