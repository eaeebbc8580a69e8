"""Where the simulated byte stream goes: a pseudo-terminal, TCP clients, a file.

A real serial wire never waits for its reader, so no output here ever blocks
the simulator: a write that does not fit is dropped (the pty's rest of an
ensemble, or a whole ensemble for a slow TCP client) and counted. What the
reader sends back goes to an ``on_input`` callback (the command interface),
or is discarded without one.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import fcntl
import os
import struct
import termios
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import structlog

log = structlog.get_logger("firmware_sim")

#: A TCP client with more than this many bytes unsent is skipped until it catches up.
TCP_BUFFER_LIMIT = 65_536
_INPUT_CHUNK = 4096

#: Where the bytes a reader sends go.
InputHandler = Callable[[bytes], None]


def _ignore(data: bytes) -> None:
    del data


@dataclass(slots=True)
class OutputStats:
    bytes_written: int = 0
    bytes_dropped: int = 0  # bytes that did not fit (reader too slow or absent)
    writes_short: int = 0  # ensembles sent only in part or not at all
    writes_unplugged: int = 0  # ensembles due while the pty was unplugged

    def prefixed(self, prefix: str) -> dict[str, int]:
        return {f"{prefix}_{k}": v for k, v in dataclasses.asdict(self).items()}

    def add(self, sent: int, total: int) -> None:
        self.bytes_written += sent
        if sent < total:
            self.bytes_dropped += total - sent
            self.writes_short += 1


class PtyOutput:
    """A pseudo-terminal the reader opens as a serial port, optionally behind a stable symlink.

    The simulator keeps the slave side open itself (so the pty lives while no
    reader is attached) and sets it raw without echo. Bytes the reader writes
    back are read as they come and handed to ``on_input``, so its writes never stall.
    """

    def __init__(
        self,
        link: Path | None,
        announce: Callable[[str], None],
        on_input: InputHandler = _ignore,
    ) -> None:
        if link is not None and link.exists() and not link.is_symlink():
            raise FileExistsError(f"--link {link} exists and is not a symlink")
        self.link = link
        self.path: str | None = None
        self.stats = OutputStats()
        self._announce = announce
        self._on_input = on_input
        self._master: int | None = None
        self._slave: int | None = None

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def open(self) -> None:
        """Open a fresh pty, point the link at it and announce its path."""
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, no signals, 8-bit clean
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.path = os.ttyname(slave)
        if self.link is not None:
            tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self.path)
            tmp.replace(self.link)  # atomic re-point: a reader never sees a dangling name
        asyncio.get_running_loop().add_reader(master, self._read_input)
        self._announce(self.path)
        log.info("pty.opened", path=self.path, link=str(self.link) if self.link else None)

    def _read_input(self) -> None:
        assert self._master is not None
        try:
            data = os.read(self._master, _INPUT_CHUNK)
        except OSError:
            return
        self._on_input(data)

    def write(self, data: bytes) -> None:
        if self._master is None:
            self.stats.writes_unplugged += 1
            return
        try:
            sent = os.write(self._master, data)
        except OSError:  # EAGAIN: the pty buffer is full because nobody reads
            sent = 0
        self.stats.add(sent, len(data))

    def unread(self) -> int:
        """Bytes written to the pty that the reader has not read yet."""
        if self._slave is None:
            return 0
        raw = fcntl.ioctl(self._slave, termios.FIONREAD, b"\0\0\0\0")
        count: int = struct.unpack("i", raw)[0]
        return count

    def close(self) -> None:
        """Hang up: remove the link, close both sides (the reader sees EOF or EIO)."""
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
        if self._master is None:
            return
        asyncio.get_running_loop().remove_reader(self._master)
        os.close(self._master)
        self._master = None
        if self._slave is not None:
            os.close(self._slave)
            self._slave = None
        log.info("pty.closed", path=self.path)


class TcpOutput:
    """A TCP server sending the stream to every client; what they send goes to ``on_input``."""

    def __init__(self, on_input: InputHandler = _ignore) -> None:
        self.stats = OutputStats()
        self._on_input = on_input
        self._server: asyncio.Server | None = None
        self._clients: dict[asyncio.StreamWriter, asyncio.Task[None]] = {}

    async def start(self, host: str, port: int) -> tuple[str, int]:
        self._server = await asyncio.start_server(self._serve, host, port)
        bound: tuple[str, int] = self._server.sockets[0].getsockname()[:2]
        log.info("tcp.listening", host=bound[0], port=bound[1])
        return bound

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._clients[writer] = task
        peer = writer.get_extra_info("peername")
        log.info("tcp.client_connected", peer=str(peer), clients=len(self._clients))
        try:
            while data := await reader.read(_INPUT_CHUNK):
                self._on_input(data)
        except OSError:
            pass
        finally:
            self._clients.pop(writer, None)
            writer.close()
            log.info("tcp.client_disconnected", peer=str(peer), clients=len(self._clients))

    @property
    def clients(self) -> int:
        return len(self._clients)

    def write(self, data: bytes) -> None:
        for writer in list(self._clients):
            if writer.is_closing() or writer.transport.get_write_buffer_size() > TCP_BUFFER_LIMIT:
                self.stats.add(0, len(data))
                continue
            writer.write(data)
            self.stats.add(len(data), len(data))

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        tasks = list(self._clients.values())
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()


class FileOutput:
    """A PD0 file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.stats = OutputStats()
        self._file: BinaryIO = path.open("wb")

    def write(self, data: bytes) -> None:
        self._file.write(data)
        self.stats.add(len(data), len(data))

    def close(self) -> None:
        self._file.close()
