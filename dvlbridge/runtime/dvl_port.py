"""The DVL's port as the bridge reads it: open with backoff, set the DVL up, record, decode.

:class:`DvlPort` owns the byte source, the raw-capture recorder and the
sans-IO PD0 decoder. Its :meth:`DvlPort.run` task reads until cancelled: a
serial device in the event loop, whenever its descriptor is readable; any
other source (a pyserial URL without a descriptor) with blocking reads on a
reader thread. A vanished port is reopened with capped exponential backoff,
and with ``[dvl] configure`` the DVL is set up
(:mod:`dvlbridge.runtime.configure`) after every (re)connect. What the bridge
does with an ensemble, a reconnect or a failed set-up is the
:class:`PortEvents` it is given.
"""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Protocol

import structlog

from dvlbridge.config import Config, RecordConfig
from dvlbridge.dvl_setup import failure_text
from dvlbridge.errors import TransportError
from dvlbridge.frames import Ensemble
from dvlbridge.pd0 import DecodeError, Pd0Decoder
from dvlbridge.runtime.configure import configure
from dvlbridge.runtime.threads import DaemonExecutor
from dvlbridge.transport import ByteSource, CommandPort, DescriptorSource
from dvlbridge.transport.recorder import Recorder
from dvlbridge.transport.serial_source import READ_TIMEOUT_S, Backoff

log = structlog.get_logger("dvlbridge")


def wall_us() -> int:
    """The vehicle's system clock (CLOCK_REALTIME) in microseconds: arrival times."""
    return time.time_ns() // 1000


def make_recorder(config: RecordConfig) -> Recorder | None:
    """The raw-capture recorder a configuration asks for (None: recording off)."""
    if not config.dir:
        return None
    return Recorder(
        Path(config.dir),
        file_bytes=config.file_bytes,
        file_age_s=config.file_age_s,
        budget_bytes=config.budget_bytes,
        clock=time.monotonic,
        wall_clock=lambda: datetime.now(UTC),
    )


class PortEvents(Protocol):
    """What the bridge does with what the port brings."""

    def ensemble(self, ensemble: Ensemble, arrival_us: int) -> None: ...

    def connected(self, reconnect: bool) -> None: ...

    def lost(self) -> None: ...

    def setup_failed(self, text: str) -> None: ...


@dataclass
class PortStats:
    reconnects: int = 0
    setups: int = 0
    setup_failures: int = 0


class DvlPort:
    """The source, its reader thread, the recorder and the decoder."""

    def __init__(
        self, config: Config, make_source: Callable[[Config], ByteSource], events: PortEvents
    ) -> None:
        self.config = config
        self._make_source = make_source
        self._events = events
        self.source = make_source(config)
        self.recorder = make_recorder(config.record)
        self.decoder = Pd0Decoder()
        self.stats = PortStats()
        self._io = DaemonExecutor("dvl-read")
        self._reopen = False

    def reconfigure(self, config: Config) -> None:
        """A reload: reopen the port if it changed, restart recording if ``[record]`` did."""
        old, self.config = self.config, config
        if (config.serial.port, config.serial.baud) != (old.serial.port, old.serial.baud):
            self._reopen = True
        if config.record != old.record:
            if self.recorder is not None:
                self.recorder.close()
            self.recorder = make_recorder(config.record)

    def close(self) -> None:
        self._io.shutdown(wait=False)
        self.source.close()
        if self.recorder is not None:
            self.recorder.close()

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        backoff = Backoff()
        connected_once = failing = False
        while True:
            try:
                await loop.run_in_executor(self._io, self.source.open)
            except TransportError as err:
                backoff.cap = self.config.serial.reconnect_max_s  # a reload may change it
                delay = backoff.next_delay()
                # the first failure of a series is a warning, the retries are debug
                (log.debug if failing else log.warning)(
                    "serial.open_failed", port=self.source.name, error=str(err), retry_s=delay
                )
                failing = True
                await asyncio.sleep(delay)
                continue
            failing = False
            backoff.reset()
            if connected_once:
                self.stats.reconnects += 1
            self._events.connected(reconnect=connected_once)
            connected_once = True
            log.info("serial.connected", port=self.source.name)
            try:
                await self._set_up_dvl(loop)
                await self._read_until_lost(loop)
            except TransportError as err:
                log.warning("serial.lost", port=self.source.name, error=str(err))
                self._events.lost()
            self.source.close()
            self.decoder.close()
            if self._reopen:
                self._reopen = False
                self.source = self._make_source(self.config)

    async def _set_up_dvl(self, loop: asyncio.AbstractEventLoop) -> None:
        """Send ``[dvl] commands`` when asked to; log each result, report a failure."""
        dvl = self.config.dvl
        if not dvl.configure:
            return
        port = self.source
        if not isinstance(port, CommandPort):
            log.warning("dvl.setup_unsupported", port=port.name)
            return
        seen = bytearray()
        run = functools.partial(
            configure, port, dvl.commands, dvl.command_timeout_s, on_bytes=seen.extend
        )
        results = await loop.run_in_executor(self._io, run)
        self._record(bytes(seen))
        self.stats.setups += 1
        for r in results:
            log.info(
                "dvl.command",
                command=r.command,
                outcome=r.outcome.value,
                response=r.response,
                elapsed_ms=round(r.elapsed_s * 1e3, 1),
            )
        text = failure_text(results)
        if text is None:
            log.info("dvl.configured", commands=len(results))
            return
        self.stats.setup_failures += 1
        log.warning("dvl.setup_failed", reason=text, sent=[r.command for r in results])
        self._events.setup_failed(text)

    def _record(self, data: bytes) -> None:
        if self.recorder is not None:
            self.recorder.write(data)

    async def _read_until_lost(self, loop: asyncio.AbstractEventLoop) -> None:
        source = self.source
        if isinstance(source, DescriptorSource) and (fd := source.fileno()) is not None:
            await self._read_in_loop(loop, source, fd)
        else:
            await self._read_on_thread(loop)

    async def _read_on_thread(self, loop: asyncio.AbstractEventLoop) -> None:
        """A source without a descriptor: each blocking read on the reader thread."""
        while not self._reopen:
            self._received(await loop.run_in_executor(self._io, self.source.read))
            # let the processor take what was queued before the read is asked for again: the
            # read wakes the reader thread, which would otherwise compete with the processor
            # for the interpreter while the ensemble is on its way (its bytes wait in the port)
            await asyncio.sleep(0)

    async def _read_in_loop(
        self, loop: asyncio.AbstractEventLoop, source: DescriptorSource, fd: int
    ) -> None:
        """A serial device: read in the loop whenever its descriptor is readable. The bytes
        reach the decoder with no thread to wake and no hand-over to the loop, and the
        processor runs right after, in the same loop."""
        lost: asyncio.Future[None] = loop.create_future()

        def readable() -> None:
            try:
                if data := source.read_ready():
                    self._received(data)
            except Exception as err:  # raised in this task, as a read on the thread would be
                loop.remove_reader(fd)
                if not lost.done():
                    lost.set_exception(err)

        loop.add_reader(fd, readable)
        try:
            while not self._reopen and not lost.done():
                await asyncio.wait((lost,), timeout=READ_TIMEOUT_S)
                self._record(b"")  # as an empty read on the thread: the recorder flushes on time
        finally:
            loop.remove_reader(fd)
        if lost.done():
            lost.result()  # what ended the reading: a TransportError when the port is gone

    def _received(self, data: bytes) -> None:
        """A read's bytes: recorded, decoded, each ensemble handed on."""
        self._record(data)  # an empty read still lets the recorder flush on time
        if not data:
            return
        arrival_us = wall_us()
        self.decoder.feed(data)
        for event in self.decoder.events():
            if isinstance(event, DecodeError):
                log.debug(
                    "frame.decode_error",
                    kind=event.kind.value,
                    offset=event.offset,
                    skipped=event.skipped,
                )
                continue
            self._events.ensemble(event, arrival_us)

    def stats_fields(self) -> dict[str, object]:
        """The port's counters in the bridge's ``stats`` event."""
        d, s = self.decoder.stats, self.stats
        fields: dict[str, object] = dict(
            checksum_errors=d.checksum_errors,
            decode_errors=d.header_errors + d.length_errors + d.malformed + d.truncated,
            bytes_skipped=d.bytes_skipped,
            reconnects=s.reconnects,
            dvl_setups=s.setups,
            dvl_setup_failures=s.setup_failures,
        )
        if self.recorder is not None:
            r = self.recorder.stats
            fields |= {
                "record_bytes": r.bytes_written,
                "record_bytes_lost": r.bytes_lost,
                "record_files": r.files_opened,
                "record_errors": r.errors,
            }
        return fields
