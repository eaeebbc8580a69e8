"""Waiting on a condition inside an event loop, not on a sleep with a margin."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable


async def until(condition: Callable[[], bool], timeout: float = 30.0) -> None:
    """Wait until ``condition()`` holds, letting the bridge's tasks run; fail after ``timeout``
    (far beyond any step here: reaching it means the condition never came true)."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"{condition} never held"
        await asyncio.sleep(0.002)
