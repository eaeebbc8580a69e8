"""The pilot session, sans-IO: one call per thing that happens, the bytes due on each tick."""

from __future__ import annotations

import dataclasses
from datetime import UTC, datetime
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from support.estimates import estimate
from support.mavlink_wire import decode, wire

from dvlbridge import config as config_module
from dvlbridge.autopilot.session import PilotSession, beam_validity
from dvlbridge.frames import BottomTrack, Ensemble, FixedLeader, VariableLeader
from dvlbridge.mavlink_out import MavlinkEncoder
from dvlbridge.pipeline import Outputs
from dvlbridge.velocity import NoVelocity

WALL = 1_765_000_000 * 10**9


def ensemble(beams: list[float]) -> Ensemble:
    bt = BottomTrack.from_si(np.array(beams), (10.0, 10.5, 11.0, 11.5))
    when = datetime(2022, 6, 8, tzinfo=UTC)
    return Ensemble(
        FixedLeader(beam_angle_byte=20), VariableLeader(ensemble_number=1, time=when), bt
    )


def session(health: bool = True) -> PilotSession:
    base = config_module.load({"port": "/dev/x"}, env={})
    cfg = dataclasses.replace(base, autopilot=dataclasses.replace(base.autopilot, health=health))
    return PilotSession(cfg, MavlinkEncoder(1, 197), started=0.0)


def messages(data: list[bytes]) -> list[Any]:
    return [m for d in data for m in decode(d)]


def test_named_values_once_a_second() -> None:
    pilot = session()
    first = messages(pilot.tick(0.0, WALL))
    assert sorted(m.name for m in first) == sorted(
        ["DVL_BEAMS", "DVL_STAGE", "DVL_SIGH", "DVL_RANGE", "DVL_OUTAGE"]
    )
    assert {m.get_type() for m in first} == {"NAMED_VALUE_INT", "NAMED_VALUE_FLOAT"}
    assert messages(pilot.tick(0.5, WALL)) == []
    assert len(messages(pilot.tick(1.0, WALL))) == 5


def test_a_lost_lock_reaches_the_ground_station_and_the_page() -> None:
    pilot = session()
    pilot.tick(0.0, WALL)
    one_beam = ensemble([0.1, np.nan, np.nan, np.nan])
    now = pilot.ensemble(0.2, WALL, one_beam, Outputs(1, (), reason=NoVelocity.TOO_FEW_BEAMS))
    texts = [m.text for m in messages(now)]
    assert texts == ["DVL: too few beams, 1 valid", "DVL: bottom lock lost (too_few_beams)"]
    assert not any(m.get_type() == "STATUSTEXT" for m in messages(pilot.tick(0.3, WALL)))
    snapshot = pilot.snapshot(WALL, {"ensembles": 1})
    assert snapshot["beams"] == ["valid", "missing", "missing", "missing"]
    assert snapshot["range_m"] == 10.0 and snapshot["stats"] == {"ensembles": 1}
    assert snapshot["autopilot"] == {"autopilot": None, "system": None}


def test_a_velocity_goes_to_the_page_with_its_beams() -> None:
    pilot = session()
    two = ensemble([0.1, np.nan, 0.2, np.nan])
    out = Outputs(1, (), estimate=estimate(stage="average", n_valid=2))
    texts = [m.text for m in messages(pilot.ensemble(0.0, WALL, two, out))]
    assert texts == ["DVL: repair starting, stage average"]
    snapshot = pilot.snapshot(WALL, {})
    assert snapshot["beams"] == ["valid", "repaired", "valid", "repaired"]
    assert snapshot["stage"] == "average"
    assert beam_validity(two) == [True, False, True, False]


def test_the_port_and_unloaded_stages_are_told() -> None:
    pilot = session()
    assert [m.text for m in messages(pilot.port(False, 0.0))] == ["DVL: port lost"]
    texts = [m.text for m in messages(pilot.stages_disabled(["missbeamnet"], 0.0))]
    assert texts == ["DVL: stage missbeamnet disabled"]


def test_health_off_sends_no_values_or_texts() -> None:
    pilot = session(health=False)
    assert pilot.port(False, 0.0) == []
    assert pilot.tick(0.0, WALL) == []


def test_odometry_time_waits_for_time_sync() -> None:
    pilot = session()
    assert pilot.odometry_time(1_000_000) is None
    pilot.identify((1, 1), mavlink2.MAV_AUTOPILOT_PX4)
    offset = -WALL + 5 * 10**9  # the autopilot counts from its boot
    wall = WALL
    for k in range(110):
        out = messages(pilot.tick(k * 0.5, wall))
        request = next(m for m in out if m.get_type() == "TIMESYNC")
        reply = mavlink2.MAVLink_timesync_message(request.ts1 + 10**5 + offset, request.ts1)
        pilot.message(wire(reply), k * 0.5, wall + 2 * 10**5)
        wall += 5 * 10**8
    usec = wall // 1000
    assert abs(pilot.odometry_time(usec) - (usec + offset // 1000)) <= 1  # type: ignore[operator]
    events = [name for name, _ in pilot.take_events()]
    assert "autopilot.heard" in events and "timesync.converged" in events
    assert pilot.take_events() == []
