"""In-memory transports for tests: a byte source fed by the test, a socketpair endpoint."""

from __future__ import annotations

import queue
import socket

from dvlbridge.errors import TransportError
from dvlbridge.transport import EndpointStats

_UNPLUG = b""


class LoopbackSource:
    """A :class:`~dvlbridge.transport.ByteSource` whose bytes come from :meth:`push`."""

    def __init__(self, name: str = "loop", timeout_s: float = 0.05) -> None:
        self._name = name
        self._timeout = timeout_s
        self._chunks: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self.present = True
        self.is_open = False
        self.opens = 0

    @property
    def name(self) -> str:
        return self._name

    def push(self, data: bytes) -> None:
        self._chunks.put(bytes(data))

    def unplug(self) -> None:
        """The device vanishes: the pending read fails and opening fails until :meth:`replug`."""
        self.present = False
        self._chunks.put(_UNPLUG)

    def replug(self) -> None:
        self.present = True

    def open(self) -> None:
        if not self.present:
            raise TransportError(f"{self._name}: no such device")
        self.is_open = True
        self.opens += 1

    def read(self) -> bytes:
        if not self.is_open:
            raise TransportError(f"{self._name} is not open")
        try:
            data = self._chunks.get(timeout=self._timeout)
        except queue.Empty:
            return b""
        if data == _UNPLUG:
            self.is_open = False
            raise TransportError(f"{self._name}: device disconnected")
        return data

    def close(self) -> None:
        self.is_open = False


class LoopbackEndpoint:
    """An :class:`~dvlbridge.transport.Endpoint` over a datagram socketpair.

    The test holds :attr:`peer`: what the bridge sends arrives there, one
    message per datagram, and what the test sends there reaches the bridge.
    """

    def __init__(self) -> None:
        self._sock, self.peer = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self.peer.settimeout(2.0)
        self._stats = EndpointStats()

    @property
    def name(self) -> str:
        return "loopback"

    @property
    def stats(self) -> EndpointStats:
        return self._stats

    def fileno(self) -> int | None:
        return self._sock.fileno()

    def send(self, data: bytes) -> bool:
        try:
            self._sock.send(data)
        except OSError:
            self._stats.dropped += 1
            return False
        self._stats.sent += 1
        return True

    def receive(self) -> bytes:
        try:
            data = self._sock.recv(65_536)
        except BlockingIOError:
            return b""
        self._stats.bytes_in += len(data)
        return data

    def maintain(self) -> None:
        """Nothing to reconnect."""

    def close(self) -> None:
        """Close the bridge's side; the test closes :attr:`peer`."""
        self._sock.close()
