"""The per-ensemble pipeline, without ports, threads or clocks: ensembles in, MAVLink frames out."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge import config as config_module
from dvlbridge.config import Config
from dvlbridge.frames import BottomTrack, Ensemble, FixedLeader, VariableLeader
from dvlbridge.geometry import BeamGeometry, body_to_ned
from dvlbridge.mavlink_out import MavlinkEncoder
from dvlbridge.pipeline import Outputs, Pipeline, RepairNeeded, configured_chain
from dvlbridge.repair.chain import InlineStageRunner, RepairFailure, RepairResult
from dvlbridge.velocity import Attitude, NoVelocity

T0 = datetime(2022, 6, 8, 12, 0, tzinfo=UTC)
V = np.array([1.5, 0.2, 0.05])
PAPER = BeamGeometry.create("paper", 20.0)
#: Arrival on the vehicle clock of ensemble n (microseconds): 40 ms after its RTC.
ARRIVAL_DELAY_US = 40_000


def ensemble(n: int, drop: tuple[int, ...] = ()) -> Ensemble:
    beams = np.round(PAPER.beams(V), 3)
    beams[list(drop)] = np.nan
    return Ensemble(
        FixedLeader(beam_angle_byte=20),
        VariableLeader(ensemble_number=n, time=T0 + timedelta(seconds=n), heading_cdeg=4500),
        BottomTrack.from_si(beams, (10.0,) * 4),
    )


def arrival_us(n: int) -> int:
    return round((T0 + timedelta(seconds=n)).timestamp() * 1e6) + ARRIVAL_DELAY_US


def make_config(tmp_path: Path, **env: str) -> Config:
    values = {
        "DVLBRIDGE_REPAIR_ORDER": "average",
        "DVLBRIDGE_REPAIR_MODELS_DIR": str(tmp_path),
        **env,
    }
    return config_module.load({"port": "loop", "attitude": "dvl"}, env=values)


def make_pipeline(config: Config) -> Pipeline:
    return Pipeline(
        config, configured_chain(config, InlineStageRunner()), MavlinkEncoder(1, 197), boot_s=0.0
    )


def decode(outputs: Outputs) -> list[Any]:
    parser = mavlink2.MAVLink(None)
    return [parser.parse_char(m) for m in outputs.messages]


def run(pipeline: Pipeline, *ensembles: Ensemble) -> list[Outputs]:
    return [
        pipeline.handle(e, arrival_us(e.variable.ensemble_number), float(i))
        for i, e in enumerate(ensembles)
    ]


def test_measured_three_beam_repaired_and_none(tmp_path: Path) -> None:
    pipeline = make_pipeline(make_config(tmp_path))
    out = run(
        pipeline,
        *(ensemble(n) for n in range(1, 4)),
        ensemble(4, drop=(0, 1)),
        ensemble(5, drop=(2,)),
        ensemble(6, drop=(0, 1, 2)),
        ensemble(7),
    )
    stages = [o.estimate.body.stage if o.estimate else None for o in out]
    assert stages == ["measured"] * 3 + ["average", "three_beam", None, "measured"]
    assert out[5].reason is NoVelocity.TOO_FEW_BEAMS
    assert isinstance(out[3].repair, RepairResult) and out[3].request is not None
    assert out[3].request.missing == (0, 1)
    expected = body_to_ned(V, 0.0, 0.0, np.radians(45.0))
    for o in out:
        if o.estimate is not None:
            np.testing.assert_allclose(o.estimate.velocity_ned, expected, atol=0.01)
    assert pipeline.stats.ensembles == 7 and pipeline.stats.velocities_sent == 6
    assert pipeline.stats.stages == {"measured": 4, "average": 1, "three_beam": 1}
    assert pipeline.stats.no_velocity == {"too_few_beams": 1}


def test_frames_state_changes_and_reset_counter(tmp_path: Path) -> None:
    pipeline = make_pipeline(make_config(tmp_path))
    out = run(pipeline, ensemble(1), ensemble(2, drop=(0, 1, 2)), ensemble(3, drop=(0, 1, 2)))
    out += run(pipeline, ensemble(4))
    frames = [[m.get_type() for m in decode(o)] for o in out]
    # nothing without a velocity; the pilot's texts on state changes are the pilot session's
    assert frames == [["VISION_SPEED_ESTIMATE"], [], [], ["VISION_SPEED_ESTIMATE"]]
    too_few = NoVelocity.TOO_FEW_BEAMS
    assert [o.reason for o in out] == [None, too_few, too_few, None]
    assert pipeline.velocity_ok is True
    counters = [m.reset_counter for o in out for m in decode(o) if hasattr(m, "reset_counter")]
    assert counters == [0, 1]  # the outage was a discontinuity
    assert pipeline.velocity_ok is True


def test_measurement_time_is_the_rtc_on_the_vehicle_clock(tmp_path: Path) -> None:
    pipeline = make_pipeline(make_config(tmp_path))
    out = run(pipeline, *(ensemble(n) for n in range(1, 5)))
    usec = [o.estimate.usec for o in out if o.estimate is not None]
    # the minimum of arrival - RTC is the constant transport delay here
    assert usec == [arrival_us(n) for n in range(1, 5)]


def test_a_two_beam_ensemble_waits_for_the_chain(tmp_path: Path) -> None:
    pipeline = make_pipeline(make_config(tmp_path))
    run(pipeline, *(ensemble(n) for n in range(1, 4)))
    step = pipeline.receive(ensemble(4, drop=(1, 3)), arrival_us(4), 4.0)
    assert isinstance(step, RepairNeeded)
    assert step.request.missing == (1, 3)
    failed = pipeline.complete(step, RepairFailure(attempts=(), latency_s=0.02), 4.0)
    assert failed.reason is NoVelocity.REPAIR_FAILED
    assert decode(failed) == []  # no frame for an ensemble without velocity
    # a late repair keeps the history: the next two-beam ensemble is repaired
    again = pipeline.handle(ensemble(5, drop=(1, 3)), arrival_us(5), 5.0)
    assert again.estimate is not None and again.estimate.body.stage == "average"


def test_autopilot_attitude_while_fresh_then_the_dvls() -> None:
    config = config_module.load(
        {"port": "loop", "attitude": "autopilot"},
        env={"DVLBRIDGE_REPAIR_ORDER": "average", "DVLBRIDGE_ATTITUDE_STALE_S": "0.5"},
    )
    pipeline = make_pipeline(config)
    yaw = np.radians(120.0)
    assert not pipeline.attitude_fresh(10.0)
    pipeline.autopilot_attitude(Attitude(0.0, 0.0, yaw, "autopilot"), 10.0)
    assert pipeline.attitude_fresh(10.4) and not pipeline.attitude_fresh(10.6)
    fresh = pipeline.handle(ensemble(1), arrival_us(1), 10.4)
    stale = pipeline.handle(ensemble(2), arrival_us(2), 10.6)
    assert fresh.estimate is not None and stale.estimate is not None
    assert fresh.estimate.attitude.source == "autopilot"
    np.testing.assert_allclose(fresh.estimate.velocity_ned, body_to_ned(V, 0, 0, yaw), atol=0.01)
    assert stale.estimate.attitude.source == "dvl"
    assert pipeline.stats.attitude_fallbacks == 1


@pytest.mark.parametrize(
    ("env", "types"),
    [
        ({}, ["VISION_SPEED_ESTIMATE"]),
        (
            {
                "DVLBRIDGE_MAVLINK_VISION_POSITION_DELTA": "true",
                "DVLBRIDGE_MAVLINK_ODOMETRY": "true",
                "DVLBRIDGE_MAVLINK_DISTANCE_SENSOR": "true",
            },
            ["VISION_SPEED_ESTIMATE", "VISION_POSITION_DELTA", "ODOMETRY", "DISTANCE_SENSOR"],
        ),
    ],
    ids=["default", "every-optional-message"],
)
def test_optional_messages(tmp_path: Path, env: dict[str, str], types: list[str]) -> None:
    pipeline = make_pipeline(make_config(tmp_path, **env))
    first, second = run(pipeline, ensemble(1), ensemble(2))
    assert "VISION_POSITION_DELTA" not in [m.get_type() for m in decode(first)]  # no predecessor
    assert [m.get_type() for m in decode(second)] == types


def test_reconfigure_is_a_discontinuity(tmp_path: Path) -> None:
    config = make_config(tmp_path)
    pipeline = make_pipeline(config)
    first = run(pipeline, ensemble(1))[0]
    pipeline.reconfigure(config, configured_chain(config, InlineStageRunner()))
    second = run(pipeline, ensemble(2))[0]
    (a,), (b,) = decode(first), decode(second)
    assert (a.reset_counter, b.reset_counter) == (0, 1)


def test_restore_forgets_a_what_if(tmp_path: Path) -> None:
    """After save, a repair and a lost velocity, restore: what follows is as if neither came."""
    config = make_config(tmp_path)
    asked, plain = make_pipeline(config), make_pipeline(config)
    history = [ensemble(n) for n in range(1, 4)]
    run(asked, *history)
    run(plain, *history)
    saved = asked.save()
    what_if = run(asked, ensemble(4, drop=(0, 1)), ensemble(5, drop=(0, 1, 2)))
    assert what_if[0].estimate is not None and what_if[1].reason is NoVelocity.TOO_FEW_BEAMS
    assert asked.velocity_ok is False and len(asked.solver.history) == 0
    asked.restore(saved)
    rest = [ensemble(4), ensemble(5, drop=(0, 1))]
    after, expected = run(asked, *rest), run(plain, *rest)
    for a, e in zip(after, expected, strict=True):
        assert a.estimate is not None and e.estimate is not None
        assert a.estimate.usec == e.estimate.usec
        assert np.array_equal(a.estimate.velocity_ned, e.estimate.velocity_ned)
        assert np.array_equal(a.estimate.body.covariance, e.estimate.body.covariance)
    assert asked.reset_counter == plain.reset_counter and asked.velocity_ok is True


def test_the_pipeline_gives_the_history_the_next_repair_starts_from(tmp_path: Path) -> None:
    pipeline = make_pipeline(make_config(tmp_path))
    sequence = [
        *(ensemble(n) for n in range(1, 5)),
        ensemble(5, drop=(0, 1)),  # repaired: the next repair starts from its repair
        ensemble(6, drop=(0, 1)),
        ensemble(7, drop=(0, 1, 2)),  # no velocity: the history is gone
    ]
    out = run(pipeline, *sequence[:1])
    first = pipeline.ahead()
    assert first is not None and len(first) == 1
    for e in sequence[1:]:
        ahead = pipeline.ahead()
        step = pipeline.receive(e, arrival_us(e.variable.ensemble_number), 0.0)
        if isinstance(step, RepairNeeded):
            assert ahead is not None
            np.testing.assert_array_equal(step.request.history, ahead)
            step = pipeline.complete(step, pipeline.chain.repair(step.request), 0.0)
        out.append(step)
    assert [o.estimate is not None for o in out] == [True] * 6 + [False]
    assert pipeline.ahead() is None


def test_debug_lines_are_written_once_the_caller_has_sent(tmp_path: Path) -> None:
    pipeline = make_pipeline(make_config(tmp_path))
    run(pipeline, *(ensemble(n) for n in range(1, 4)))

    def events(logs: list[Any]) -> list[str]:
        return [e["event"] for e in logs if e["log_level"] == "debug"]

    with structlog.testing.capture_logs() as logs:
        step = pipeline.receive(ensemble(4, drop=(0, 1)), arrival_us(4), 4.0)
        assert isinstance(step, RepairNeeded)
        out = pipeline.complete(step, pipeline.chain.repair(step.request), 4.0)
        assert out.messages and events(logs) == []  # the messages first
        pipeline.flush_log()
        assert events(logs) == ["repair.done", "velocity.sent"]
        pipeline.receive(ensemble(5), arrival_us(5), 5.0)  # a caller that did not flush
        assert events(logs) == ["repair.done", "velocity.sent"]
        pipeline.receive(ensemble(6, drop=(0, 1, 2)), arrival_us(6), 6.0)
        assert events(logs)[2:] == ["velocity.sent"]  # the next receive wrote what was left
        run(pipeline, ensemble(7))  # handle writes its own
        assert events(logs)[3:] == ["velocity.none", "velocity.sent"]
