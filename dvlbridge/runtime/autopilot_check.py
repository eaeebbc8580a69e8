"""``check-autopilot``'s I/O: a blocking loop driving the sans-IO autopilot link.

It announces the bridge with a HEARTBEAT once a second (so that a ``udpout``
peer learns where to answer); the bridge's own parser (the same trust rules and
signing) identifies the autopilot, and every message it accepts goes to the
link; what the link asks for is sent, until the parameter check is done or
``timeout_s`` has passed.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable

from dvlbridge.autopilot.link import AutopilotLink
from dvlbridge.mavlink_out import MavlinkParser
from dvlbridge.transport import Endpoint

HEARTBEAT_S = 1.0
POLL_S = 0.05


def drive(
    link: AutopilotLink,
    parser: MavlinkParser,
    endpoint: Endpoint,
    timeout_s: float,
    *,
    clock: Callable[[], float] = time.monotonic,
    wall_ns: Callable[[], int] = time.time_ns,
) -> bool:
    """Run until the check is done; False when it did not finish within ``timeout_s``."""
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
        messages = parser.receive(endpoint.receive())
        if parser.autopilot is not None and parser.autopilot_type is not None:
            link.identify(parser.autopilot, parser.autopilot_type)
        for msg in messages:
            for reply in link.handle(msg, clock(), wall_ns()):
                endpoint.send(reply)
    return link.params is not None and link.params.done
