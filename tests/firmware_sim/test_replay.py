"""Replay pacing: the simulator's schedule of a PD0 file, and ``--replay`` to a file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dvlbridge.frames import Ensemble
from dvlbridge.pd0 import decode_all, encode, split_ensembles
from firmware_sim.replay import MAX_GAP_S, Piece, loop_period, pieces, timeline
from firmware_sim.synth import make_ensemble

REPO = Path(__file__).resolve().parents[2]
REAL_FILES = sorted(
    [REPO / "data" / "pd0" / "vmdas02_os.ENR", *(REPO / "data" / "pd0-corpus").glob("*")]
)
DAMAGED = sorted((REPO / "tests" / "data").glob("*.pd0"))


@pytest.mark.parametrize("path", REAL_FILES + DAMAGED, ids=lambda p: p.name)
def test_pieces_are_the_file_unchanged_with_one_good_ensemble_each(path: Path) -> None:
    data = path.read_bytes()
    schedule = pieces(data)
    assert b"".join(p.data for p in schedule) == data
    events, _ = decode_all(data)
    ensembles = [e for e in events if isinstance(e, Ensemble)]
    assert sum(p.ensembles for p in schedule) == len(ensembles)
    times = [p.time for p in schedule]
    assert times == sorted(times) and times[0] == 0.0
    good = [p for p in schedule if p.ensembles]
    first = ensembles[0].variable.time
    for piece, ensemble in list(zip(good, ensembles, strict=True))[:50]:
        assert piece.time == pytest.approx((ensemble.variable.time - first).total_seconds())


def test_clock_steps_back_and_long_gaps_are_bounded() -> None:
    times = [0.0, 1.0, 0.5, 100.0, 101.0]
    data = b"".join(
        encode(make_ensemble(i + 1, t, np.full(4, 0.1), (0.0, 0.0, 0.0)))
        for i, t in enumerate(times)
    )
    schedule = pieces(b"junk" + data + b"\x7f\x7f\x10")
    assert [p.time for p in schedule] == [0.0, 1.0, 1.0, 1.0 + MAX_GAP_S, 2.0 + MAX_GAP_S, 12.0]
    assert [p.ensembles for p in schedule] == [1, 1, 1, 1, 1, 0]
    assert schedule[0].data.startswith(b"junk")


def test_loop_repeats_the_file_one_step_after_its_end() -> None:
    schedule = [Piece(0.0, b"a", 1), Piece(1.0, b"b", 1), Piece(2.0, b"c", 1)]
    assert loop_period(schedule) == 3.0
    out = []
    for piece in timeline(schedule, loop=True):
        out.append((piece.time, piece.data))
        if len(out) == 7:
            break
    assert out == [(0, b"a"), (1, b"b"), (2, b"c"), (3, b"a"), (4, b"b"), (5, b"c"), (6, b"a")]
    assert [p.time for p in timeline(schedule)] == [0.0, 1.0, 2.0]


def test_replay_to_a_file_is_byte_identical(tmp_path: Path) -> None:
    source = REPO / "tests" / "data" / "vmdas02_junk_between.pd0"
    out = tmp_path / "out.pd0"
    run = subprocess.run(
        [sys.executable, "-m", "firmware_sim", "--replay", str(source), "--output", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    assert out.read_bytes() == source.read_bytes()
    assert "junk_pieces=0" in run.stderr or "junk_pieces=1" in run.stderr


def test_replay_count_stops_after_n_ensembles(tmp_path: Path) -> None:
    source = REPO / "data" / "pd0" / "vmdas02_os.ENR"
    out = tmp_path / "out.pd0"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "firmware_sim",
            "--replay",
            str(source),
            "--output",
            str(out),
            "--count",
            "5",
            "--loop",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    assert out.read_bytes() == b"".join(split_ensembles(source.read_bytes())[:5])
