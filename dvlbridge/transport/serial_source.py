"""The DVL's serial port (a device path or any pyserial URL), and the reconnect backoff."""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field

import serial

from dvlbridge.errors import TransportError

#: How long one read blocks at most (s): bounds shutdown and reconnect latency.
READ_TIMEOUT_S = 0.1
#: Largest single read.
READ_MAX = 4096
#: Length of a hard break (s): TRDI instruments wake on a break of at least 300 ms.
HARD_BREAK_S = 0.3


class SerialSource:
    """PD0 bytes from ``serial.serial_for_url``: ``/dev/ttyUSB0``, ``socket://host:port``, ..."""

    def __init__(self, url: str, baud: int) -> None:
        self.url = url
        self.baud = baud
        self._port: serial.SerialBase | None = None

    @property
    def name(self) -> str:
        return self.url

    def open(self) -> None:
        self.close()
        try:
            self._port = serial.serial_for_url(self.url, baudrate=self.baud, timeout=READ_TIMEOUT_S)
        except (serial.SerialException, OSError, ValueError) as err:
            raise TransportError(f"cannot open {self.url}: {err}") from err

    def read(self) -> bytes:
        """What has arrived, waiting up to :data:`READ_TIMEOUT_S` for the first byte.

        A read that had to wait takes, with the byte that woke it, the bytes that came
        with it: an ensemble written at once arrives in one read, not two."""
        port = self._port
        if port is None:
            raise TransportError(f"{self.url} is not open")
        try:
            waiting = port.in_waiting
            data: bytes = port.read(min(max(1, waiting), READ_MAX))
            if not waiting and data and (more := port.in_waiting):
                data += port.read(min(more, READ_MAX - len(data)))
        except (serial.SerialException, OSError, TypeError, AttributeError) as err:
            # TypeError/AttributeError: pyserial touching a descriptor closed under it
            raise TransportError(f"{self.url}: {err}") from err
        return data

    def fileno(self) -> int | None:
        """The descriptor of a local serial device, for the event loop to watch; None for
        other pyserial URLs (a socket, RFC 2217), which are read with :meth:`read`."""
        port = self._port
        if not isinstance(port, serial.Serial) or not port.is_open:
            return None
        fd: int = port.fileno()
        return fd

    def read_ready(self) -> bytes:
        """What has arrived, without waiting, once the descriptor is readable. A readable
        device that gives nothing is gone, as pyserial judges a disconnected port; a read
        that would block (the bytes already taken) gives b""."""
        fd = self.fileno()
        if fd is None:
            raise TransportError(f"{self.url} is not open")
        try:
            data = os.read(fd, READ_MAX)
        except BlockingIOError:
            return b""
        except OSError as err:
            raise TransportError(f"{self.url}: {err}") from err
        if not data:
            raise TransportError(f"{self.url}: the device reports data but gives none (gone?)")
        return data

    def write(self, data: bytes) -> None:
        """Send bytes to the DVL (its command interface)."""
        port = self._port
        if port is None:
            raise TransportError(f"{self.url} is not open")
        try:
            port.write(data)
            port.flush()
        except (serial.SerialException, OSError, TypeError, AttributeError) as err:
            raise TransportError(f"{self.url}: {err}") from err

    def send_break(self, duration_s: float = HARD_BREAK_S) -> bool:
        """A hard break where the port is a real serial line; False where it cannot send one.

        Only a device opened as a serial port can (a ``socket://`` or other URL
        cannot); a device that refuses is treated the same way.
        """
        port = self._port
        if not isinstance(port, serial.Serial):
            return False
        try:
            port.send_break(duration_s)
        except (serial.SerialException, OSError, ValueError):
            return False
        return True

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(serial.SerialException, OSError):  # already gone
                port.close()


@dataclass
class Backoff:
    """Capped exponential backoff: initial, doubled per failure, at most ``cap`` seconds."""

    initial: float = 0.05
    cap: float = 1.0
    _next: float = field(default=0.0, init=False)

    def next_delay(self) -> float:
        self._next = min(self.cap, max(self.initial, self._next * 2.0))
        return self._next

    def reset(self) -> None:
        self._next = 0.0
