"""Raw capture: the DVL's byte stream, unchanged, into rotating PD0 files within a disk budget.

Files are named ``dvl-YYYYmmddTHHMMSSZ-NNN.pd0`` by the vehicle clock (UTC)
when they were opened, so their names sort oldest first. A new file starts
when the current one would pass ``file_bytes`` or is ``file_age_s`` old; when
a file is opened, the oldest recordings in the directory are deleted until
the directory's recordings plus one full file fit in ``budget_bytes``.

Written bytes reach the disk (flush and fsync) at least every
:data:`FLUSH_INTERVAL_S` of the injected monotonic clock, checked at each
:meth:`Recorder.write` and :meth:`Recorder.tick` (the reader calls one of them
at least every read timeout), so a power cut loses well under a second.

A failing disk never stops the bridge: every error (disk full, directory
gone, permissions) is counted, the first of a streak is logged, the bytes
that could not be written are counted as lost, and opening a file is retried
after :data:`RETRY_S`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import BinaryIO

import structlog

log = structlog.get_logger("dvlbridge")

FLUSH_INTERVAL_S = 0.5
RETRY_S = 1.0
_NAME = re.compile(r"dvl-\d{8}T\d{6}Z-\d{3}\.pd0")


@dataclass
class RecorderStats:
    bytes_written: int = 0
    bytes_lost: int = 0  # bytes that could not be written
    files_opened: int = 0
    files_deleted: int = 0
    flushes: int = 0
    errors: int = 0


class Recorder:
    """Write every byte it is given; rotate, prune, flush; never raise."""

    def __init__(
        self,
        directory: Path,
        *,
        file_bytes: int,
        file_age_s: float,
        budget_bytes: int,
        clock: Callable[[], float],
        wall_clock: Callable[[], datetime],
    ) -> None:
        self.directory = directory
        self.file_bytes = file_bytes
        self.file_age_s = file_age_s
        self.budget_bytes = budget_bytes
        self.stats = RecorderStats()
        self.path: Path | None = None
        self._clock = clock
        self._wall = wall_clock
        self._file: BinaryIO | None = None
        self._size = 0
        self._opened_at = 0.0
        self._flushed_at = clock()
        self._dirty = False
        self._failed_at: float | None = None  # when opening may be retried from
        self._failing = False

    def write(self, data: bytes) -> None:
        """Append bytes to the current file (opening or rotating first as needed)."""
        now = self._clock()
        if data:
            if self._file is not None and self._due_rotation(len(data), now):
                self._close_file()
            if self._file is None:
                self._open(now)
            self._append(data)
        self.tick()

    def tick(self) -> None:
        """Flush written bytes to disk if the last flush is :data:`FLUSH_INTERVAL_S` old."""
        now = self._clock()
        if self._dirty and now - self._flushed_at >= FLUSH_INTERVAL_S:
            self._flush(now)

    def close(self) -> None:
        if self._file is not None:
            self._flush(self._clock())
            self._close_file()

    def recordings(self) -> list[Path]:
        """The directory's recordings, oldest first."""
        try:
            names = sorted(p for p in os.listdir(self.directory) if _NAME.fullmatch(p))
        except OSError as err:
            self._error("record.list_failed", err)
            return []
        return [self.directory / n for n in names]

    # -- internals -------------------------------------------------------

    def _due_rotation(self, incoming: int, now: float) -> bool:
        too_big = self._size > 0 and self._size + incoming > self.file_bytes
        return too_big or now - self._opened_at >= self.file_age_s

    def _open(self, now: float) -> None:
        if self._failed_at is not None and now - self._failed_at < RETRY_S:
            return
        stamp = self._wall().strftime("%Y%m%dT%H%M%SZ")
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._prune()
            for n in range(1000):
                path = self.directory / f"dvl-{stamp}-{n:03d}.pd0"
                if not path.exists():
                    break
            self._file = path.open("xb")
        except OSError as err:
            self._failed_at = now
            self._error("record.open_failed", err)
            return
        self.path, self._size, self._opened_at = path, 0, now
        self.stats.files_opened += 1
        log.info("record.file_opened", path=str(path))

    def _append(self, data: bytes) -> None:
        if self._file is None:
            self.stats.bytes_lost += len(data)
            return
        try:
            self._file.write(data)
        except OSError as err:
            self.stats.bytes_lost += len(data)
            self._fail(err, "record.write_failed")
            return
        self._size += len(data)
        self.stats.bytes_written += len(data)
        self._dirty = True
        self._failed_at = None
        if self._failing:
            self._failing = False
            log.info("record.resumed", path=str(self.path), errors=self.stats.errors)

    def _flush(self, now: float) -> None:
        self._flushed_at = now
        self._dirty = False
        if self._file is None:
            return
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as err:
            self._fail(err, "record.flush_failed")
            return
        self.stats.flushes += 1

    def _fail(self, err: OSError, event: str) -> None:
        """A write or flush failed: give the file up and retry with a new one later."""
        self._failed_at = self._clock()
        self._error(event, err)
        self._close_file()

    def _close_file(self) -> None:
        file, self._file = self._file, None
        if file is None:
            return
        try:
            file.close()
        except OSError as err:
            self._error("record.close_failed", err)

    def _prune(self) -> None:
        """Delete the oldest recordings until they and one more full file fit the budget."""
        sizes: list[tuple[Path, int]] = []
        for path in self.recordings():
            try:
                sizes.append((path, path.stat().st_size))
            except OSError:
                continue  # deleted under us
        total = sum(size for _, size in sizes)
        for path, size in sizes:
            if total + self.file_bytes <= self.budget_bytes:
                return
            try:
                path.unlink()
            except OSError as err:
                self._error("record.delete_failed", err)
                continue
            total -= size
            self.stats.files_deleted += 1
            log.info("record.file_deleted", path=str(path), bytes=size)

    def _error(self, event: str, err: OSError) -> None:
        """Count every error; log the first of a streak (it ends at the next good write)."""
        self.stats.errors += 1
        if not self._failing:
            self._failing = True
            log.warning(event, error=str(err), errors=self.stats.errors)
