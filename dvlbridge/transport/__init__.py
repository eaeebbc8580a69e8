"""I/O behind small interfaces: the DVL byte source and the MAVLink endpoint.

Nothing here owns a thread, a task or a clock: the daemon runs
:meth:`ByteSource.read` (blocking, with a short timeout) in an executor and
drives the non-blocking :class:`Endpoint` from the event loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable


@dataclass
class EndpointStats:
    """Counters of one endpoint, for the periodic statistics."""

    sent: int = 0
    dropped: int = 0
    errors: int = 0
    bytes_in: int = 0
    connects: int = 0


class ByteSource(Protocol):
    """Where PD0 bytes come from (a serial port, a pyserial URL, a test loopback)."""

    @property
    def name(self) -> str: ...

    def open(self) -> None:
        """Open the source; raises :class:`~dvlbridge.errors.TransportError`."""

    def read(self) -> bytes:
        """Block for at most a short timeout; b"" on timeout; TransportError when gone."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class DescriptorSource(ByteSource, Protocol):
    """A byte source the event loop can watch: the daemon reads it when its descriptor is
    readable, with no thread in between."""

    def fileno(self) -> int | None:
        """The descriptor to watch while open; None where there is none (then :meth:`read`
        on a thread)."""
        ...

    def read_ready(self) -> bytes:
        """Once the descriptor is readable: what has arrived, without waiting;
        TransportError when the source is gone."""
        ...


@runtime_checkable
class CommandPort(ByteSource, Protocol):
    """A byte source that can also talk to the DVL's command interface."""

    def write(self, data: bytes) -> None:
        """Send bytes; raises :class:`~dvlbridge.errors.TransportError`."""

    def send_break(self) -> bool:
        """A hard break where the line can carry one; False where it cannot."""
        ...


class Endpoint(Protocol):
    """A MAVLink peer connection. Never blocks and never raises: failures are counted."""

    @property
    def name(self) -> str: ...

    @property
    def stats(self) -> EndpointStats: ...

    def fileno(self) -> int | None:
        """The descriptor to watch for incoming bytes; None while not connected."""
        ...

    def send(self, data: bytes) -> bool:
        """Send one message; False when it was dropped (no peer, buffer full, error)."""
        ...

    def receive(self) -> bytes:
        """Bytes available now (b"" if none)."""
        ...

    def maintain(self) -> None:
        """(Re)connect if needed, without blocking; called periodically."""

    def close(self) -> None: ...
