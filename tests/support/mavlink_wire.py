"""Messages through the wire and back: what a decoded, accepted message looks like to the bridge."""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge.mavlink_out import InputStats


def wire(msg: Any, system: int = 1, component: int = 1) -> Any:
    """``msg`` packed as (system, component) and parsed back by pymavlink."""
    sender = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    parsed = mavlink2.MAVLink(None).parse_buffer(msg.pack(sender))
    assert parsed is not None and len(parsed) == 1
    return parsed[0]


def decode(data: bytes) -> list[Any]:
    """Every message in ``data`` (bytes the bridge's encoder made)."""
    return list(mavlink2.MAVLink(None).parse_buffer(data) or [])


def param_value(name: str, value: float, kind: int = mavlink2.MAV_PARAM_TYPE_REAL32) -> Any:
    return wire(mavlink2.MAVLink_param_value_message(name.encode(), value, kind, 10, 0))


def judged(stats: InputStats) -> int:
    """How many frames a :class:`~dvlbridge.mavlink_out.MavlinkParser` has come to a verdict on."""
    return stats.accepted + stats.ignored + sum(stats.rejected.values())
