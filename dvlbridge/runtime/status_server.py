"""The live status page over HTTP, served by the event loop (stdlib asyncio, GET only).

``/`` is the page, ``/status.js`` its script (both shipped in
:mod:`dvlbridge.status`), ``/status.json`` the :class:`~dvlbridge.status.model.StatusModel`
snapshot. Each connection answers one request and closes; a client that is
slow to send its request is dropped after :data:`REQUEST_TIMEOUT_S`, and a
request head larger than :data:`HEAD_MAX` is refused, so no client can hold
the loop or its memory.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import Callable
from typing import Any

import structlog

from dvlbridge.config import parse_listen
from dvlbridge.status.model import ASSETS, asset

log = structlog.get_logger("dvlbridge.status")

REQUEST_TIMEOUT_S = 5.0
HEAD_MAX = 8192


def _response(status: str, kind: str, body: bytes) -> bytes:
    head = (
        f"HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {len(body)}\r\n"
        "Cache-Control: no-store\r\nConnection: close\r\n\r\n"
    )
    return head.encode("ascii") + body


class StatusServer:
    """Serves the page; ``snapshot()`` gives the JSON document (called on the loop)."""

    def __init__(self, listen: str, snapshot: Callable[[], dict[str, Any]]) -> None:
        self.host, self.port = parse_listen(listen)
        self._snapshot = snapshot
        self._server: asyncio.Server | None = None
        self._clients: set[asyncio.Task[None]] = set()
        self.requests = 0
        self.errors = 0

    async def start(self) -> None:
        self._server = await asyncio.start_server(
            self._handle, self.host, self.port, limit=HEAD_MAX
        )
        sockets = self._server.sockets
        if sockets:
            self.port = int(sockets[0].getsockname()[1])
        log.info("status.listening", url=f"http://{self.host}:{self.port}/")

    async def close(self) -> None:
        """Stop listening and end the connections still open."""
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        for task in self._clients:
            task.cancel()
        await asyncio.gather(*self._clients, return_exceptions=True)

    def respond(self, path: str) -> bytes:
        path = path.split("?", 1)[0]
        if path == "/status.json":
            body = json.dumps(self._snapshot(), allow_nan=False).encode()
            return _response("200 OK", "application/json", body)
        if path in ASSETS:
            name, kind = ASSETS[path]
            return _response("200 OK", f"{kind}; charset=utf-8", asset(name))
        return _response("404 Not Found", "text/plain", b"not found\n")

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._clients.add(task)
            task.add_done_callback(self._clients.discard)
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), REQUEST_TIMEOUT_S)
            method, path, _ = head.split(b"\r\n", 1)[0].decode("latin-1").split(" ", 2)
            self.requests += 1
            if method != "GET":
                writer.write(_response("405 Method Not Allowed", "text/plain", b"GET only\n"))
            else:
                writer.write(self.respond(path))
            await writer.drain()
        except (TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError):
            self.errors += 1  # slow, cut short, too long or not HTTP
        except OSError:
            self.errors += 1  # the client went away before the answer
        finally:
            writer.close()
            with contextlib.suppress(OSError):
                await writer.wait_closed()
