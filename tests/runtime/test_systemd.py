"""systemd's notify protocol, without systemd: no socket, the watchdog interval."""

from __future__ import annotations

from dvlbridge.runtime.systemd import sd_notify, watchdog_interval


def test_sd_notify_helpers() -> None:
    assert sd_notify("READY=1", {}) is False
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "3000000"}) == 1.5
    assert watchdog_interval({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"}) is None
