"""MAVLink endpoints with peers that are absent, refuse, or come late; connection strings."""

from __future__ import annotations

import socket
import time

import pytest
from support.sockets import free_port

from dvlbridge.transport.mavlink_endpoints import (
    TcpClient,
    UdpIn,
    UdpOut,
    open_endpoint,
    parse_url,
)


def test_connection_strings() -> None:
    assert parse_url("udpout:127.0.0.1:14550") == ("udpout", "127.0.0.1", 14_550)
    assert parse_url("udp::14550") == ("udpin", "0.0.0.0", 14_550)
    assert parse_url("tcp:autopilot.local:5760") == ("tcp", "autopilot.local", 5760)
    assert parse_url("/dev/ttyAMA0,921600") == ("serial", "/dev/ttyAMA0", 921_600)
    assert parse_url("/dev/ttyACM0") == ("serial", "/dev/ttyACM0", 57_600)
    for bad in ("udpout:host", "tcp:host:99999", "COM3", "/dev/ttyS0,fast"):
        with pytest.raises(ValueError, match=r"expected|baud"):
            parse_url(bad)


def test_udpout_to_nobody_never_raises() -> None:
    ep = open_endpoint(f"udpout:127.0.0.1:{free_port()}")
    assert isinstance(ep, UdpOut)
    ep.maintain()
    results = [ep.send(b"x" * 60) for _ in range(200)]
    assert ep.receive() == b""
    assert ep.stats.sent + ep.stats.dropped == 200
    assert ep.stats.dropped >= 1 and not all(results)  # ICMP refusals show up as drops
    ep.close()


def test_udpout_receives_replies_udpin_answers_last_sender() -> None:
    port = free_port()
    server = open_endpoint(f"udpin:127.0.0.1:{port}")
    assert isinstance(server, UdpIn)
    server.maintain()
    assert server.send(b"nobody yet") is False  # no peer has spoken
    client = open_endpoint(f"udpout:127.0.0.1:{port}")
    assert client.send(b"hello")
    time.sleep(0.05)
    assert server.receive() == b"hello"
    assert server.send(b"reply")
    time.sleep(0.05)
    assert client.receive() == b"reply"
    server.close()
    client.close()


def test_tcp_client_absent_server_then_appears_then_goes() -> None:
    port = free_port(socket.SOCK_STREAM)
    ep = open_endpoint(f"tcp:127.0.0.1:{port}")
    assert isinstance(ep, TcpClient)
    for _ in range(5):
        ep.maintain()
        assert ep.send(b"lost") is False
        time.sleep(0.02)
    assert ep.stats.dropped == 5
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", port))
    server.listen()
    deadline = time.monotonic() + 2
    while ep.fileno() is None and time.monotonic() < deadline:
        ep.maintain()
        time.sleep(0.02)
    conn, _ = server.accept()
    assert ep.send(b"data")
    assert conn.recv(10) == b"data"
    conn.sendall(b"back")
    time.sleep(0.05)
    assert ep.receive() == b"back"
    conn.close()
    server.close()
    time.sleep(0.05)
    assert ep.receive() == b""
    assert ep.fileno() is None  # noticed the server went away
    ep.close()


def test_tcp_buffer_is_bounded() -> None:
    """A server that accepts but never reads: the buffer stops growing, messages drop."""
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    server.bind(("127.0.0.1", 0))
    server.listen()
    ep = TcpClient("127.0.0.1", server.getsockname()[1])
    deadline = time.monotonic() + 2
    while ep.fileno() is None and time.monotonic() < deadline:
        ep.maintain()
        time.sleep(0.01)
    conn, _ = server.accept()
    for _ in range(200_000):
        ep.send(b"y" * 100)
        if ep.stats.dropped:
            break
    assert ep.stats.dropped > 0
    assert len(ep._out) <= 65_536
    conn.close()
    server.close()
    ep.close()
