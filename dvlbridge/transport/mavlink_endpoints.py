"""MAVLink endpoints named by pymavlink-style connection strings, all non-blocking.

* ``udpout:HOST:PORT`` -- send to HOST:PORT; replies (the autopilot's
  ATTITUDE) come back to the same socket.
* ``udpin:HOST:PORT`` (or ``udp:``) -- listen on HOST:PORT; send to whoever
  sent last (nothing is sent before a peer has spoken: counted as dropped).
* ``tcp:HOST:PORT`` -- a TCP client that reconnects on every
  :meth:`maintain` while the server is absent; output is buffered up to
  :data:`TCP_BUFFER_MAX` bytes, beyond which messages are dropped.
* ``/dev/ttyX[,BAUD]`` -- a serial link (telemetry radio, autopilot UART).

A peer that is absent, refuses or is unreachable costs counted drops, never
an exception and never unbounded memory.
"""

from __future__ import annotations

import contextlib
import select
import socket
from collections.abc import Callable

import serial

from dvlbridge.errors import ConfigError
from dvlbridge.transport import Endpoint, EndpointStats

TCP_BUFFER_MAX = 65_536
RECV_MAX = 65_536
DEFAULT_SERIAL_BAUD = 57_600


def parse_url(url: str) -> tuple[str, str, int]:
    """(kind, host or device, port or baud) of a connection string; ValueError says why not.

    kind is "udpout", "udpin", "tcp" or "serial".
    """
    scheme, _, rest = url.partition(":")
    if scheme in ("udpout", "udpin", "udp", "tcp"):
        host, sep, port = rest.rpartition(":")
        if not sep or not port.isdigit() or not 0 < int(port) < 65_536:
            raise ValueError(f"{url!r}: expected {scheme}:HOST:PORT")
        return ("udpin" if scheme == "udp" else scheme), host or "0.0.0.0", int(port)
    device, _, baud = url.partition(",")
    if not device.startswith("/"):
        raise ValueError(
            f"{url!r}: expected udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT "
            "or a serial device path[,baud]"
        )
    if baud and not baud.isdigit():
        raise ValueError(f"{url!r}: baud rate {baud!r} is not a number")
    return "serial", device, int(baud) if baud else DEFAULT_SERIAL_BAUD


def open_endpoint(url: str) -> Endpoint:
    """The endpoint for ``url``; ConfigError when it cannot be one."""
    try:
        kind, where, number = parse_url(url)
    except ValueError as err:
        raise ConfigError([f"mavlink.url {err}"]) from err
    if kind == "udpout":
        return UdpOut(where, number)
    if kind == "udpin":
        return UdpIn(where, number)
    if kind == "tcp":
        return TcpClient(where, number)
    return SerialEndpoint(where, number)


class _CountingEndpoint:
    """The counters every endpoint keeps, and the one way to drop a message."""

    def __init__(self) -> None:
        self._stats = EndpointStats()

    @property
    def stats(self) -> EndpointStats:
        return self._stats

    def _drop(self, error: bool = False) -> bool:
        self._stats.dropped += 1
        self._stats.errors += int(error)
        return False


class _SocketEndpoint(_CountingEndpoint):
    """Shared state of the socket endpoints."""

    def __init__(self, host: str, port: int) -> None:
        super().__init__()
        self.host, self.port = host, port
        self._sock: socket.socket | None = None

    @property
    def name(self) -> str:
        return f"{type(self).__name__.lower()}:{self.host}:{self.port}"

    def fileno(self) -> int | None:
        return None if self._sock is None else self._sock.fileno()

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()


class _UdpEndpoint(_SocketEndpoint):
    """What both UDP ends share: a non-blocking socket opened on demand, and an absent
    peer (no buffer space, or an ICMP port-unreachable from an earlier datagram, reported
    as refused) counted as a drop."""

    def _open(self) -> socket.socket:
        raise NotImplementedError

    def _recv(self, sock: socket.socket) -> bytes:
        raise NotImplementedError

    def maintain(self) -> None:
        if self._sock is not None:
            return
        try:
            sock = self._open()
        except OSError:
            self._stats.errors += 1
            return
        self._sock = sock
        self._stats.connects += 1

    def _send_datagram(self, send: Callable[[], object]) -> bool:
        try:
            send()
        except (BlockingIOError, ConnectionRefusedError):
            return self._drop()
        except OSError:
            return self._drop(error=True)
        self._stats.sent += 1
        return True

    def receive(self) -> bytes:
        if self._sock is None:
            return b""
        try:
            data = self._recv(self._sock)
        except (BlockingIOError, ConnectionRefusedError):
            return b""
        except OSError:
            self._stats.errors += 1
            return b""
        self._stats.bytes_in += len(data)
        return data


class UdpOut(_UdpEndpoint):
    def _open(self) -> socket.socket:
        infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)
        family, kind, proto, _, address = infos[0]
        sock = socket.socket(family, kind, proto)
        sock.setblocking(False)
        sock.connect(address)
        return sock

    def _recv(self, sock: socket.socket) -> bytes:
        return sock.recv(RECV_MAX)

    def send(self, data: bytes) -> bool:
        if self._sock is None:
            self.maintain()
        sock = self._sock
        if sock is None:
            return self._drop()
        return self._send_datagram(lambda: sock.send(data))


class UdpIn(_UdpEndpoint):
    def __init__(self, host: str, port: int) -> None:
        super().__init__(host, port)
        self._peer: tuple[str, int] | None = None

    def _open(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setblocking(False)
        sock.bind((self.host, self.port))
        return sock

    def _recv(self, sock: socket.socket) -> bytes:
        data, self._peer = sock.recvfrom(RECV_MAX)
        return data

    def send(self, data: bytes) -> bool:
        sock, peer = self._sock, self._peer
        if sock is None or peer is None:
            return self._drop()
        return self._send_datagram(lambda: sock.sendto(data, peer))


class TcpClient(_SocketEndpoint):
    def __init__(self, host: str, port: int) -> None:
        super().__init__(host, port)
        self._connected = False
        self._out = bytearray()

    def fileno(self) -> int | None:
        return super().fileno() if self._connected else None

    def _fail(self) -> None:
        self.close()
        self._connected = False
        self._out.clear()

    def maintain(self) -> None:
        if self._sock is None:
            try:
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                sock.setblocking(False)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.connect_ex((self.host, self.port))
            except OSError:
                self._stats.errors += 1
                return
            self._sock = sock
        if not self._connected:
            # a zero-timeout poll: has the pending connect finished?
            _, writable, _ = select.select([], [self._sock], [], 0)
            if not writable:
                return
            if self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR):
                self._fail()
                return
            self._connected = True
            self._stats.connects += 1
        self._flush()

    def _flush(self) -> None:
        if self._sock is None or not self._out:
            return
        try:
            n = self._sock.send(self._out)
        except BlockingIOError:
            return
        except OSError:
            self._stats.errors += 1
            self._fail()
            return
        del self._out[:n]

    def send(self, data: bytes) -> bool:
        if not self._connected:
            self.maintain()
        if not self._connected or len(self._out) + len(data) > TCP_BUFFER_MAX:
            return self._drop()
        self._out += data
        self._flush()
        self._stats.sent += 1
        return True

    def receive(self) -> bytes:
        if self._sock is None or not self._connected:
            return b""
        try:
            data = self._sock.recv(RECV_MAX)
        except BlockingIOError:
            return b""
        except OSError:
            data = b""
        if not data:  # the server went away
            self._fail()
            return b""
        self._stats.bytes_in += len(data)
        return data


class SerialEndpoint(_CountingEndpoint):
    """MAVLink over a serial device; writes never wait (what does not fit is dropped)."""

    def __init__(self, device: str, baud: int) -> None:
        super().__init__()
        self.device, self.baud = device, baud
        self._port: serial.Serial | None = None

    @property
    def name(self) -> str:
        return f"serial:{self.device}"

    def fileno(self) -> int | None:
        return None if self._port is None else int(self._port.fileno())

    def maintain(self) -> None:
        if self._port is not None:
            return
        try:
            self._port = serial.Serial(self.device, self.baud, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError):
            self._stats.errors += 1
            return
        self._stats.connects += 1

    def _fail(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                port.close()

    def send(self, data: bytes) -> bool:
        if self._port is None:
            return self._drop()
        try:
            self._port.write(data)
        except serial.SerialTimeoutException:
            return self._drop()
        except (serial.SerialException, OSError):
            self._fail()
            return self._drop(error=True)
        self._stats.sent += 1
        return True

    def receive(self) -> bytes:
        if self._port is None:
            return b""
        try:
            data: bytes = self._port.read(self._port.in_waiting or 1)
        except (serial.SerialException, OSError):
            self._stats.errors += 1
            self._fail()
            return b""
        self._stats.bytes_in += len(data)
        return data

    def close(self) -> None:
        self._fail()
