"""``check-autopilot``'s I/O: a blocking loop driving the sans-IO autopilot link.

It announces the bridge with a HEARTBEAT once a second (so that a ``udpout``
peer learns where to answer), waits for the autopilot's HEARTBEAT, then feeds
every decoded message to the link and sends what the link asks for, until the
parameter check is done or ``timeout_s`` has passed.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge.autopilot.link import AutopilotLink
from dvlbridge.transport import Endpoint

HEARTBEAT_S = 1.0
POLL_S = 0.05


def drive(
    link: AutopilotLink,
    endpoint: Endpoint,
    timeout_s: float,
    clock: Callable[[], float] = time.monotonic,
    wall_ns: Callable[[], int] = time.time_ns,
) -> bool:
    """Run until the check is done; False when it did not finish within ``timeout_s``."""
    parser: Any = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    deadline = clock() + timeout_s
    next_heartbeat = clock()
    while clock() < deadline:
        if link.params is not None and link.params.done:
            return True
        endpoint.maintain()
        now = clock()
        if now >= next_heartbeat:
            next_heartbeat = now + HEARTBEAT_S
            endpoint.send(link.encoder.heartbeat(active=False))
        for data in link.poll(now, wall_ns()):
            endpoint.send(data)
        fd = endpoint.fileno()
        if fd is None:
            time.sleep(POLL_S)
            continue
        ready, _, _ = select.select([fd], [], [], POLL_S)
        if not ready:
            continue
        for msg in parser.parse_buffer(endpoint.receive()) or ():
            if msg.get_type() == "BAD_DATA":
                continue
            for reply in link.handle(msg, clock(), wall_ns()):
                endpoint.send(reply)
    return link.params is not None and link.params.done
