"""The MAVLink link as the event loop sees it: frames out, parsed input in by ``add_reader``."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable

import structlog

from dvlbridge.mavlink_out import AutopilotAttitude, MavlinkParser
from dvlbridge.transport import Endpoint

log = structlog.get_logger("dvlbridge")


class MavlinkLink:
    """An endpoint, its parser, and the loop's reader on the endpoint's current descriptor.

    The descriptor can change (a TCP reconnect, a reload to another URL), so the
    reader is moved after every send and every :meth:`maintain`.
    """

    def __init__(
        self,
        endpoint: Endpoint,
        parser: MavlinkParser,
        on_attitude: Callable[[AutopilotAttitude], None],
    ) -> None:
        self.endpoint = endpoint
        self.parser = parser
        self._on_attitude = on_attitude
        self._watched_fd: int | None = None

    def send(self, data: bytes) -> None:
        self.endpoint.send(data)
        self._watch()

    def maintain(self) -> None:
        """Keep the endpoint connected (a TCP client reconnects here)."""
        self.endpoint.maintain()
        self._watch()

    def replace(self, endpoint: Endpoint) -> None:
        """Close the current endpoint and use ``endpoint`` from now on."""
        self.close()
        self.endpoint = endpoint

    def close(self) -> None:
        self._unwatch()
        self.endpoint.close()

    def _watch(self) -> None:
        fd = self.endpoint.fileno()
        if fd == self._watched_fd:
            return
        self._unwatch()
        if fd is not None:
            asyncio.get_running_loop().add_reader(fd, self._on_readable)
            self._watched_fd = fd

    def _unwatch(self) -> None:
        if self._watched_fd is not None:
            with contextlib.suppress(RuntimeError):  # the loop is already closed
                asyncio.get_running_loop().remove_reader(self._watched_fd)
            self._watched_fd = None

    def _on_readable(self) -> None:
        data = self.endpoint.receive()
        if data:
            known = self.parser.autopilot
            for message in self.parser.feed(data):
                self._on_attitude(message)
            if self.parser.autopilot != known:
                log.info("mavlink.autopilot_identified", autopilot=self.parser.autopilot)
        self._watch()
