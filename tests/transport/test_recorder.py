"""Raw capture (the recorder: rotation, budget, flush timing, errors) and replay pacing."""

from __future__ import annotations

import os
import subprocess
import sys
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

from dvlbridge.frames import Ensemble
from dvlbridge.pd0 import decode_all, encode, split_ensembles
from dvlbridge.transport.recorder import FLUSH_INTERVAL_S, RETRY_S, Recorder
from firmware_sim.replay import MAX_GAP_S, Piece, loop_period, pieces, timeline
from firmware_sim.synth import make_ensemble

REPO = Path(__file__).resolve().parents[2]
REAL_FILES = sorted(
    [REPO / "data" / "pd0" / "vmdas02_os.ENR", *(REPO / "data" / "pd0-corpus").glob("*")]
)
DAMAGED = sorted((REPO / "tests" / "data").glob("*.pd0"))


class Clocks:
    def __init__(self) -> None:
        self.now = 100.0
        self.wall = datetime(2026, 12, 16, 14, 0, 0, tzinfo=UTC)

    def mono(self) -> float:
        return self.now

    def utc(self) -> datetime:
        return self.wall + timedelta(seconds=self.now - 100.0)


def make_recorder(path: Path, clocks: Clocks, **kw: int | float) -> Recorder:
    args: dict[str, int | float] = {"file_bytes": 1000, "file_age_s": 60.0, "budget_bytes": 3500}
    args.update(kw)
    return Recorder(path, clock=clocks.mono, wall_clock=clocks.utc, **args)  # type: ignore[arg-type]


def on_disk(path: Path) -> int:
    """Bytes the kernel has for the file (what survives a crash of the process)."""
    return os.stat(path).st_size


# -- the recorder ----------------------------------------------------------------------------


def test_bytes_are_kept_unchanged_and_rotated_by_size(tmp_path: Path) -> None:
    clocks = Clocks()
    rec = make_recorder(tmp_path, clocks, budget_bytes=100_000)
    chunks = [bytes([i]) * 300 for i in range(10)]
    for chunk in chunks:
        rec.write(chunk)
        clocks.now += 0.1
    rec.close()
    files = rec.recordings()
    assert [f.name for f in files][:2] == [
        "dvl-20261216T140000Z-000.pd0",
        "dvl-20261216T140000Z-001.pd0",
    ]
    assert b"".join(f.read_bytes() for f in files) == b"".join(chunks)
    assert all(on_disk(f) <= 1000 for f in files) and len(files) == 4  # 3 chunks a file
    assert rec.stats.files_opened == 4 and rec.stats.bytes_written == 3000


def test_rotation_by_age(tmp_path: Path) -> None:
    clocks = Clocks()
    rec = make_recorder(tmp_path, clocks, file_age_s=5.0, file_bytes=10_000, budget_bytes=100_000)
    for _ in range(12):
        rec.write(b"x" * 10)
        clocks.now += 1.0
    rec.close()
    assert [on_disk(f) for f in rec.recordings()] == [50, 50, 20]


def test_budget_deletes_the_oldest_first(tmp_path: Path) -> None:
    clocks = Clocks()
    (tmp_path / "notes.txt").write_text("not a recording")
    rec = make_recorder(tmp_path, clocks)  # 1000-byte files, 3500-byte budget
    for i in range(20):
        rec.write(bytes([i]) * 500)
        clocks.now += 1.0
    rec.close()
    files = rec.recordings()
    total = sum(on_disk(f) for f in files)
    assert total <= 3500 and len(files) == 3
    assert files[-1].read_bytes()[-500:] == bytes([19]) * 500  # the newest is kept
    assert files[0].read_bytes()[:500] == bytes([14]) * 500  # the oldest kept: 14 and 15
    assert rec.stats.files_deleted == 7
    assert (tmp_path / "notes.txt").exists()


def test_flushed_to_disk_within_the_interval(tmp_path: Path) -> None:
    clocks = Clocks()
    rec = make_recorder(tmp_path, clocks, file_bytes=100_000, budget_bytes=1_000_000)
    rec.write(b"a" * 100)
    rec.write(b"b" * 100)
    assert rec.path is not None
    assert on_disk(rec.path) == 0  # buffered in the process: a crash now loses 200 bytes
    clocks.now += FLUSH_INTERVAL_S - 0.01
    rec.tick()
    assert on_disk(rec.path) == 0
    clocks.now += 0.01
    rec.tick()  # the reader's timeout tick, no new bytes
    assert on_disk(rec.path) == 200 and rec.stats.flushes == 1
    rec.write(b"c" * 100)
    clocks.now += FLUSH_INTERVAL_S
    rec.write(b"d" * 100)  # a write past the interval flushes itself and what came before
    assert on_disk(rec.path) == 400 and rec.stats.flushes == 2


def test_write_errors_are_counted_and_recovered(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    clocks = Clocks()
    directory = tmp_path / "rec"
    rec = make_recorder(directory, clocks, file_bytes=100_000, budget_bytes=1_000_000)
    rec.write(b"a" * 10)
    assert rec.path is not None

    def disk_full(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    clocks.now += 1.0
    rec.write(b"b" * 10)  # flush fails: counted, file given up
    assert rec.stats.errors == 1
    rec.write(b"c" * 10)  # within RETRY_S: lost, counted, no new file yet
    assert rec.stats.bytes_lost == 10 and rec.stats.files_opened == 1
    monkeypatch.undo()
    for entry in directory.iterdir():
        entry.unlink()
    directory.rmdir()  # the directory vanishes: it is made again
    clocks.now += RETRY_S
    rec.write(b"d" * 10)
    rec.close()
    assert rec.stats.files_opened == 2
    assert [f.read_bytes() for f in rec.recordings()] == [b"d" * 10]


def test_an_unwritable_directory_never_raises(tmp_path: Path) -> None:
    clocks = Clocks()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rec = make_recorder(blocker / "sub", clocks)
    for _ in range(5):
        rec.write(b"z" * 10)
        clocks.now += 0.3
    rec.close()
    assert rec.stats.bytes_written == 0 and rec.stats.bytes_lost == 50
    assert rec.stats.errors >= 2  # retried once a second, each failure counted


# -- replay ----------------------------------------------------------------------------------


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
