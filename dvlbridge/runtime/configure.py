"""Drive a :class:`~dvlbridge.dvl_setup.DvlSetup` over an open DVL port (blocking).

This runs where the port is read (the daemon's reader thread), right after
each (re)connect and before the bytes go to the decoder. Every byte read
meanwhile is also handed to ``on_bytes`` (the daemon records them; it does not
decode them: ensembles in flight while the DVL is being set up are stale and
in its old configuration). A lost port raises
:class:`~dvlbridge.errors.TransportError` like any read.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from datetime import UTC, datetime

from dvlbridge.dvl_setup import CommandResult, DvlSetup
from dvlbridge.transport import CommandPort


def _ignore(data: bytes) -> None:
    del data


def configure(
    port: CommandPort,
    commands: tuple[str, ...] | list[str],
    timeout_s: float,
    *,
    on_bytes: Callable[[bytes], None] = _ignore,
    clock: Callable[[], float] = time.monotonic,
    vehicle_clock: Callable[[], datetime] = lambda: datetime.now(UTC),
) -> list[CommandResult]:
    """Send the commands, each acknowledged or failed; return one result per command sent."""
    setup = DvlSetup(commands, vehicle_clock(), clock(), timeout_s)
    while not setup.done:
        for send in setup.outgoing():
            if send.hard_break:
                port.send_break()
            port.write(send.data)
        data = port.read()
        on_bytes(data)
        now = clock()
        setup.receive(data, now)
        setup.poll(now)
    return setup.results
