"""The DVL's serial source on a pty and a socket URL, and its reconnect backoff."""

from __future__ import annotations

import os
import pty
import select
import socket
import time
import tty

import pytest

from dvlbridge.errors import TransportError
from dvlbridge.transport.serial_source import Backoff, SerialSource


def test_a_serial_device_is_read_in_the_loop_when_its_descriptor_is_readable() -> None:
    master, slave = pty.openpty()
    tty.setraw(slave)
    source = SerialSource(os.ttyname(slave), 115_200)
    assert source.fileno() is None  # not open
    source.open()
    fd = source.fileno()
    assert fd is not None
    os.write(master, b"\x7f\x7fabc")
    select.select([fd], [], [], 5.0)
    assert source.read_ready() == b"\x7f\x7fabc"
    os.close(master)  # the device goes away
    with pytest.raises(TransportError):
        source.read_ready()
    source.close()
    os.close(slave)
    assert source.fileno() is None
    with pytest.raises(TransportError):
        source.read_ready()


def test_a_url_without_a_descriptor_is_read_on_a_thread() -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        url = SerialSource(f"socket://127.0.0.1:{server.getsockname()[1]}", 115_200)
        url.open()
        assert url.fileno() is None
        url.close()


def test_serial_source_on_a_pty_and_its_hangup() -> None:
    master, slave = pty.openpty()
    tty.setraw(slave)
    source = SerialSource(os.ttyname(slave), 115_200)
    source.open()
    os.write(master, b"\x7f\x7fabc")
    got = b""
    deadline = time.monotonic() + 2
    while len(got) < 5 and time.monotonic() < deadline:
        got += source.read()
    assert got == b"\x7f\x7fabc"
    assert source.read() == b""  # a timeout is not an error
    os.close(slave)
    os.close(master)  # the device goes away
    with pytest.raises(TransportError):
        for _ in range(20):
            source.read()
    source.close()
    with pytest.raises(TransportError):
        SerialSource("/dev/does-not-exist", 115_200).open()


class ArrivingPort:
    """pyserial's side of a port on which ``burst`` arrives while a read waits."""

    def __init__(self, burst: bytes) -> None:
        self.burst = b""
        self._arriving = burst
        self.reads: list[int] = []

    @property
    def in_waiting(self) -> int:
        return len(self.burst)

    def read(self, size: int) -> bytes:
        self.reads.append(size)
        if not self.burst:  # the read waits: the burst arrives
            self.burst, self._arriving = self._arriving, b""
        out, self.burst = self.burst[:size], self.burst[size:]
        return out


def test_a_read_that_waited_takes_what_came_with_its_first_byte() -> None:
    source = SerialSource("/dev/ttyUSB0", 115_200)
    port = ArrivingPort(bytes(range(237)))
    source._port = port
    assert source.read() == bytes(range(237))
    assert port.reads == [1, 236]
    assert source.read() == b""  # nothing more came: the timeout


def test_serial_source_writes_and_breaks_only_where_a_line_can() -> None:
    master, slave = pty.openpty()
    tty.setraw(slave)
    source = SerialSource(os.ttyname(slave), 115_200)
    with pytest.raises(TransportError):
        source.write(b"EX00000\r")  # not open
    assert not source.send_break()
    source.open()
    source.write(b"EX00000\r")
    assert os.read(master, 64) == b"EX00000\r"
    assert source.send_break(0.01)  # a device opened as a serial port
    source.close()
    os.close(slave)
    os.close(master)
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        url = SerialSource(f"socket://127.0.0.1:{server.getsockname()[1]}", 115_200)
        url.open()
        assert not url.send_break()  # a socket carries no break
        url.close()


def test_backoff_is_capped() -> None:
    backoff = Backoff(initial=0.05, cap=1.0)
    delays = [backoff.next_delay() for _ in range(8)]
    assert delays == [0.05, 0.1, 0.2, 0.4, 0.8, 1.0, 1.0, 1.0]
    backoff.reset()
    assert backoff.next_delay() == 0.05
