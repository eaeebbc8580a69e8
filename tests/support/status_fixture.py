"""A status model with known values, and the status server on a thread for a browser to load."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from dvlbridge.runtime.status_server import StatusServer
from dvlbridge.status.model import StatusModel
from dvlbridge.velocity import NoVelocity
from support.estimates import estimate

NOW = 1_765_000_000.0


def filled_model() -> StatusModel:
    """Measured, then two beams repaired by missbeamnet; counters and a check result set."""
    model = StatusModel()
    for k in range(60):
        model.velocity(NOW - 60 + k, [True] * 4, estimate(usec=k))
    model.no_velocity(NOW - 0.5, [True, False, False, False], NoVelocity.TOO_FEW_BEAMS, 8.0)
    repaired = estimate(sigma=0.02, stage="missbeamnet", n_valid=2)
    model.velocity(NOW, [False, True, False, True], repaired)
    model.stats = {"ensembles": 1234, "velocities_sent": 1201, "stages": {"measured": 1100}}
    model.autopilot = {
        "autopilot": "ardupilot",
        "system": 1,
        "check": "1 not as needed",
        "params": [
            {"name": "EK3_SRC1_POSXY", "value": 3, "needed": "6", "status": "mismatch"},
            {"name": "VISO_TYPE", "value": 1, "needed": "1", "status": "ok"},
        ],
        "origin": "confirmed",
    }
    return model


@contextmanager
def serving(model: StatusModel, now: float = NOW) -> Iterator[StatusServer]:
    """The server on 127.0.0.1 (a free port) on its own event loop thread."""
    loop = asyncio.new_event_loop()
    server = StatusServer("127.0.0.1:0", lambda: model.snapshot(now))
    started = threading.Event()

    def run() -> None:
        asyncio.set_event_loop(loop)
        loop.run_until_complete(server.start())
        started.set()
        loop.run_forever()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert started.wait(10), "the status server did not start"
    try:
        yield server
    finally:
        asyncio.run_coroutine_threadsafe(server.close(), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)
        loop.close()
