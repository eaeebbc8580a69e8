"""The EKF origin exchange, sans-IO: backoff, confirmation, a bounded number of tries."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from support.mavlink_wire import wire

from dvlbridge.autopilot.origin import Origin, OriginOutcome, OriginSetter, origin_problem

ORIGIN = Origin(32.8201, 34.9551, -12.5)


def reply(origin: Origin) -> object:
    lat, lon, alt = origin.wire
    return wire(mavlink2.MAVLink_gps_global_origin_message(lat, lon, alt, 0))


def send_times(setter: OriginSetter, until: float) -> list[float]:
    times, t = [], 0.0
    while t < until:
        if setter.poll(t):
            times.append(t)
        t = round(t + 0.25, 2)
    return times


def test_resends_with_doubling_backoff_then_gives_up() -> None:
    setter = OriginSetter(ORIGIN, tries=6)
    assert send_times(setter, 100.0) == [0.0, 1.0, 3.0, 7.0, 15.0, 31.0]
    assert setter.outcome is OriginOutcome.FAILED
    assert setter.text() == "DVL: EKF origin unconfirmed, 6 tries"


def test_a_matching_reply_confirms_and_stops_the_sends() -> None:
    setter = OriginSetter(ORIGIN)
    assert setter.poll(0.0)
    assert setter.handle(reply(ORIGIN))
    assert setter.outcome is OriginOutcome.CONFIRMED
    assert not setter.poll(100.0)
    assert setter.text() == "DVL: EKF origin set"


def test_another_origin_is_not_a_confirmation_and_is_reported() -> None:
    setter = OriginSetter(ORIGIN, tries=2)
    other = Origin(10.0, 20.0, 0.0)
    send_times(setter, 1.0)
    assert not setter.handle(reply(other))
    send_times(setter, 100.0)
    assert setter.outcome is OriginOutcome.FAILED and setter.reported == other
    assert setter.text() == "DVL: EKF origin is 10.00000,20.00000"


def test_origin_values_are_checked() -> None:
    assert origin_problem((32.0, 34.0, 0.0)) is None
    assert origin_problem((95.0, 34.0, 0.0))
    assert origin_problem((32.0, 34.0))
    assert origin_problem((32.0, float("nan"), 0.0))
