"""The simulator's log lines (key=value, as ``firmware_sim`` writes them)."""

from __future__ import annotations

import re


def log_events(stderr: str, event: str) -> list[dict[str, str]]:
    """The key=value fields of every log line with this event name."""
    out = []
    for line in stderr.splitlines():
        if f"event='{event}'" in line:
            out.append({k: v.strip("'") for k, v in re.findall(r"(\w+)=('[^']*'|\S+)", line)})
    return out
