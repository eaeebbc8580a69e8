"""The signing state file: MAVLink 2 signing's timestamps kept across restarts.

:class:`SigningStateFile` restores a link's :class:`~dvlbridge.signing.Signing`
from the file at start (before the first message), writes a checkpoint at once
and every :data:`SAVE_INTERVAL_S`, whenever the signing asks for one (its
timestamp reached the last reservation), and the exact state at a clean stop.
The rules are :mod:`dvlbridge.signing`'s; this module only reads and writes.

Writes are atomic: a temporary file in the same directory, fsynced, renamed
over the old one, and the directory fsynced. Nothing here raises: a missing
file (the first start), an unreadable, truncated or corrupt one, and a write
that fails are each counted (``stats``: ``signing_state``) and logged, and the
signing falls back to the clock (docs/mavlink-security.md says what that leaves
open).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import tempfile
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import structlog

from dvlbridge.config import AUTO, MavlinkConfig
from dvlbridge.signing import Signing, SigningState

log = structlog.get_logger("dvlbridge")

#: The file's name in the service's state directory (``"auto"``).
STATE_FILE_NAME = "signing-state.json"
#: How often a checkpoint is written while running (the specification asks for once a minute
#: at least; a checkpoint reserves :data:`~dvlbridge.signing.RESERVE_TICKS` ahead).
SAVE_INTERVAL_S = 10.0
#: A state file larger than this is not a signing state (a stream is about 30 bytes).
MAX_STATE_BYTES = 1 << 20


def state_path(config: MavlinkConfig, env: Mapping[str, str] | None = None) -> Path | None:
    """Where the signing state is kept; None when it is not (no signing, ``""``, or ``"auto"``
    without the ``STATE_DIRECTORY`` systemd gives a unit with ``StateDirectory=``).
    ``env`` defaults to :data:`os.environ`."""
    env = os.environ if env is None else env
    value = config.signing_state_file
    if not config.signing_key_file or not value:
        return None
    if value != AUTO:
        return Path(value)
    directory = env.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(directory) / STATE_FILE_NAME if directory else None


def write_atomically(path: Path, text: str) -> None:
    """Replace ``path`` by ``text`` so that a crash leaves the old or the new file, whole."""
    fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temporary)
        raise
    directory = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)


def read_state(path: Path) -> tuple[SigningState | None, str, str]:
    """(the state or None, the outcome counted, why) of reading ``path``."""
    try:
        with path.open("rb") as f:
            data = f.read(MAX_STATE_BYTES + 1)
    except FileNotFoundError:
        return None, "missing", "no state file yet"
    except OSError as err:
        return None, "unreadable", err.strerror or str(err)
    if len(data) > MAX_STATE_BYTES:
        return None, "corrupt", f"larger than {MAX_STATE_BYTES} bytes"
    try:
        return SigningState.loads(data.decode("utf-8")), "restored", ""
    except (UnicodeDecodeError, ValueError) as err:
        return None, "corrupt", str(err)


class SigningStateFile:
    """Keeps one link's signing state in ``path`` (nothing when either is None)."""

    def __init__(self, path: Path | None, signing: Signing | None) -> None:
        self.path = path
        self.signing = signing
        #: Outcomes: restored, missing, unreadable, corrupt, saved, save_failed.
        self.counts: Counter[str] = Counter()
        self._failing = False

    def start(self) -> None:
        """Restore the signing from the file, then write a checkpoint (so that the file is
        never a clean state while messages are being accepted)."""
        if self.signing is None:
            return
        if self.path is None:
            log.info(
                "signing.state_not_kept",
                reason="signing_state_file is off or names no state directory",
            )
            return
        state, outcome, why = read_state(self.path)
        self.counts[outcome] += 1
        if state is None:
            event = log.info if outcome == "missing" else log.warning
            event(f"signing.state_{outcome}", path=str(self.path), reason=why)
        else:
            self.signing.restore(state)
            log.info(
                "signing.state_restored",
                path=str(self.path),
                clean=state.clean,
                streams=len(state.streams),
            )
        self.signing.persist = self._write
        self.save()

    def replace(self, signing: Signing | None) -> None:
        """A reload built a new signing state for the link: it continues from the current one."""
        old, self.signing = self.signing, signing
        if signing is None:
            return
        if old is not None:
            signing.restore(old.final_state())
        if self.path is not None:
            signing.persist = self._write
            self.save()

    def save(self) -> None:
        """Write a checkpoint now."""
        if self.signing is not None and self.path is not None:
            self._write(self.signing.checkpoint())

    async def run(self) -> None:
        """Write a checkpoint every :data:`SAVE_INTERVAL_S` (the bridge's task)."""
        while True:
            await asyncio.sleep(SAVE_INTERVAL_S)
            self.save()

    def close(self) -> None:
        """The clean stop: write the exact state (nothing is sent or accepted after it)."""
        if self.signing is not None and self.path is not None:
            self._write(self.signing.final_state())

    def _write(self, state: SigningState) -> None:
        assert self.path is not None
        try:
            write_atomically(self.path, state.dumps())
        except OSError as err:
            self.counts["save_failed"] += 1
            if not self._failing:  # logged once per run of failures, counted every time
                self._failing = True
                log.warning(
                    "signing.state_save_failed", path=str(self.path), error=err.strerror or str(err)
                )
            return
        self.counts["saved"] += 1
        if self._failing:
            self._failing = False
            log.info("signing.state_saved_again", path=str(self.path))

    def stats_fields(self) -> dict[str, Any]:
        """The ``signing_state`` counters of the ``stats`` event."""
        return {"signing_state": dict(self.counts)}
