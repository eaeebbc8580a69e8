"""The MAVLink link as the event loop sees it: frames out, parsed input in by ``add_reader``."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from typing import Any

import structlog

from dvlbridge.mavlink_out import AutopilotAttitude, MavlinkParser, autopilot_attitude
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
        on_message: Callable[[Any], None] = lambda _: None,
        on_autopilot: Callable[[tuple[int, int], int], None] = lambda _source, _kind: None,
    ) -> None:
        """``on_autopilot`` is told the autopilot (system, component) and its HEARTBEAT type
        once the parser identified it; ``on_message`` then gets every accepted message
        (after ``on_attitude`` for its ATTITUDEs)."""
        self.endpoint = endpoint
        self.parser = parser
        self._on_attitude = on_attitude
        self._on_message = on_message
        self._on_autopilot = on_autopilot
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
            messages = self.parser.receive(data)
            found, kind = self.parser.autopilot, self.parser.autopilot_type
            if found != known and found is not None:
                log.info("mavlink.autopilot_identified", autopilot=found)
            if found is not None and kind is not None:
                self._on_autopilot(found, kind)
            for message in messages:
                if (attitude := autopilot_attitude(message)) is not None:
                    self._on_attitude(attitude)
                self._on_message(message)
        self._watch()
