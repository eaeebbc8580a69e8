"""Raw capture, the recorder: rotation, budget, flush timing, errors."""

from __future__ import annotations

import os
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

from dvlbridge.transport.recorder import FLUSH_INTERVAL_S, RETRY_S, Recorder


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
