"""The autopilot link, sans-IO: decoded messages and times in, bytes and events out."""

from __future__ import annotations

import dataclasses

from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from support.mavlink_wire import decode, param_value, wire

from dvlbridge import config as config_module
from dvlbridge.autopilot.link import AutopilotLink
from dvlbridge.autopilot.origin import OriginOutcome
from dvlbridge.autopilot.params import Autopilot
from dvlbridge.config import Config
from dvlbridge.mavlink_out import MavlinkEncoder

ORIGIN = (32.8201, 34.9551, -12.5)


def cfg(origin: tuple[float, ...] = (), timesync: bool = True) -> Config:
    base = config_module.load({"port": "/dev/x"}, env={})
    ap = dataclasses.replace(base.autopilot, origin=origin, timesync=timesync)
    return dataclasses.replace(base, autopilot=ap)


def sent(link: AutopilotLink, now: float, now_ns: int = 0) -> list[str]:
    return [m.get_type() for data in link.poll(now, now_ns) for m in decode(data)]


def test_nothing_happens_before_an_autopilot_is_heard() -> None:
    link = AutopilotLink(cfg(ORIGIN), MavlinkEncoder(1, 197))
    link.identify((1, 190), mavlink2.MAV_AUTOPILOT_INVALID)  # not a flight stack we know
    assert link.kind is None and sent(link, 0.0) == []


def test_heard_autopilot_gets_the_parameter_reads_and_the_origin() -> None:
    link = AutopilotLink(cfg(ORIGIN), MavlinkEncoder(1, 197))
    link.identify((7, 1), mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    types = sent(link, 0.0, 5_000)
    assert types.count("PARAM_REQUEST_READ") == 8
    assert types.count("SET_GPS_GLOBAL_ORIGIN") == 1 and "COMMAND_LONG" in types
    assert "TIMESYNC" in types
    origin = next(
        m for d in link.poll(1.0, 0) for m in decode(d) if m.get_type() == "SET_GPS_GLOBAL_ORIGIN"
    )
    assert origin.target_system == 7
    lat, lon, alt = (round(ORIGIN[0] * 1e7), round(ORIGIN[1] * 1e7), round(ORIGIN[2] * 1e3))
    assert (origin.latitude, origin.longitude, origin.altitude) == (lat, lon, alt)
    reply = wire(mavlink2.MAVLink_gps_global_origin_message(lat, lon, alt, 0), 7, 1)
    link.handle(reply, 1.5, 0)
    assert link.origin is not None and link.origin.outcome is OriginOutcome.CONFIRMED
    assert ("autopilot.origin_confirmed", {"tries": 2, "reported": [lat, lon, alt]}) in link.events
    assert (mavlink2.MAV_SEVERITY_INFO, "DVL: EKF origin set") in link.limiter.poll(2.0)


def test_no_origin_when_none_is_configured() -> None:
    link = AutopilotLink(cfg(), MavlinkEncoder(1, 197))
    link.identify((1, 1), mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    for t in range(60):
        assert "SET_GPS_GLOBAL_ORIGIN" not in sent(link, float(t))


def test_a_mismatch_is_logged_and_warned() -> None:
    link = AutopilotLink(cfg(), MavlinkEncoder(1, 197))
    link.identify((1, 1), mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    link.poll(0.0, 0)
    link.handle(param_value("VISO_QUAL_MIN", 10, mavlink2.MAV_PARAM_TYPE_INT8), 0.1, 0)
    assert (
        "autopilot.param_mismatch",
        {"name": "VISO_QUAL_MIN", "value": 10.0, "needed": "0", "readback": None},
    ) in link.events
    assert (mavlink2.MAV_SEVERITY_WARNING, "DVL: VISO_QUAL_MIN=10, needs 0") in link.limiter.poll(
        0.2
    )


def test_messages_from_another_system_are_ignored() -> None:
    link = AutopilotLink(cfg(), MavlinkEncoder(1, 197))
    link.identify((1, 1), mavlink2.MAV_AUTOPILOT_PX4)
    link.poll(0.0, 0)
    link.handle(
        wire(mavlink2.MAVLink_param_value_message(b"EKF2_EV_DELAY", 0.0, 9, 3, 0), 2, 1), 0, 0
    )
    assert link.params is not None and all(r.value is None for r in link.params.results)


def test_timesync_requests_are_answered_and_ours_estimated() -> None:
    link = AutopilotLink(cfg(), MavlinkEncoder(1, 197))
    link.identify((1, 1), mavlink2.MAV_AUTOPILOT_PX4)
    [answer] = link.handle(wire(mavlink2.MAVLink_timesync_message(0, 555)), 0.0, 1_000)
    assert [(m.tc1, m.ts1) for m in decode(answer)] == [(1_000, 555)]
    offset = 10**12
    now_ns = 10**18
    for k in range(110):
        out = [m for d in link.poll(k * 0.5, now_ns) for m in decode(d)]
        request = next(m for m in out if m.get_type() == "TIMESYNC")
        stamp = request.ts1 + 100_000 + offset  # 0.1 ms each way
        reply = wire(mavlink2.MAVLink_timesync_message(stamp, request.ts1))
        link.handle(reply, k * 0.5, now_ns + 200_000)
        now_ns += 500_000_000
    assert link.timesync.converged
    assert abs(link.timesync.offset_ns - offset) < 1_000_000  # type: ignore[operator]
    assert any(event == "timesync.converged" for event, _ in link.events)


def test_timesync_off_answers_nothing() -> None:
    link = AutopilotLink(cfg(timesync=False), MavlinkEncoder(1, 197))
    link.identify((1, 1), mavlink2.MAV_AUTOPILOT_PX4)
    assert link.handle(wire(mavlink2.MAVLink_timesync_message(0, 555)), 0.0, 1_000) == []
    assert "TIMESYNC" not in sent(link, 0.0)


def test_identified_only_once() -> None:
    link = AutopilotLink(cfg(), MavlinkEncoder(1, 197))
    link.identify((1, 1), mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    link.identify((2, 1), mavlink2.MAV_AUTOPILOT_PX4)  # the parser's autopilot stays the first
    assert (link.system, link.kind) == (1, Autopilot.ARDUPILOT)
    assert [e for e, _ in link.events].count("autopilot.heard") == 1
