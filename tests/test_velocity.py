"""The pure velocity path: beams -> body velocity -> NED, covariance, history, clock mapping."""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from dvlbridge.config import DvlConfig
from dvlbridge.frames import BottomTrack, Ensemble, FixedLeader, VariableLeader
from dvlbridge.geometry import BeamGeometry, rotation_rpy, rotation_rpy_deg
from dvlbridge.velocity import (
    MEASURED,
    THREE_BEAM,
    Attitude,
    BodyVelocity,
    MeasurementClock,
    NoVelocity,
    PendingRepair,
    VelocitySolver,
    to_ned,
)

T0 = datetime(2022, 6, 8, 12, 0, tzinfo=UTC)
V = np.array([1.2, -0.3, 0.08])
PAPER = BeamGeometry.create("paper", 20.0)


def ensemble(
    n: int,
    beams: np.ndarray,
    *,
    seconds: float | None = None,
    heading_cdeg: int = 0,
    fixed: FixedLeader | None = None,
    bottom: bool = True,
) -> Ensemble:
    bt = BottomTrack.from_si(beams, (10.0, 10.5, 11.0, 11.5)) if bottom else None
    when = T0 + timedelta(seconds=n if seconds is None else seconds)
    return Ensemble(
        fixed or FixedLeader(beam_angle_byte=20),
        VariableLeader(ensemble_number=n, time=when, heading_cdeg=heading_cdeg),
        bt,
    )


def beams_of(
    v: np.ndarray, drop: tuple[int, ...] = (), geometry: BeamGeometry = PAPER
) -> np.ndarray:
    b = np.round(geometry.beams(v), 3)  # PD0 carries mm/s
    b[list(drop)] = np.nan
    return b


def solved(step: object) -> BodyVelocity:
    assert isinstance(step, BodyVelocity), step
    return step


def test_four_beams_least_squares_and_covariance() -> None:
    solver = VelocitySolver(DvlConfig(beam_sigma_m_s=0.003))
    out = solved(solver.begin(ensemble(1, beams_of(V))))
    assert out.stage == MEASURED and out.n_valid == 4
    np.testing.assert_allclose(out.velocity, V, atol=2e-3)
    expected = PAPER.covariance(np.full(4, 0.003))
    np.testing.assert_allclose(out.covariance, expected, rtol=1e-9, atol=1e-18)
    assert out.altitude_m == pytest.approx(10.75)
    assert solver.history.shape == (1, 4)


def test_three_beams_rdi_solution_fills_history() -> None:
    solver = VelocitySolver(DvlConfig())
    four = solved(solver.begin(ensemble(1, beams_of(V))))
    three = solved(solver.begin(ensemble(2, beams_of(V, drop=(2,)))))
    assert three.stage == THREE_BEAM and three.n_valid == 3
    np.testing.assert_allclose(three.velocity, V, atol=3e-3)
    assert np.all(np.isfinite(three.beams))
    assert abs(float(PAPER.error @ three.beams)) < 1e-12  # zero error velocity by construction
    # one beam fewer: a larger (and still honest) covariance
    assert np.trace(three.covariance) > np.trace(four.covariance)
    np.testing.assert_allclose(solver.history[-1], three.beams)


def pending_after_four(drop: tuple[int, int]) -> tuple[VelocitySolver, PendingRepair]:
    """A solver (measured beam sigma 2 mm/s) that saw four complete ensembles, and the
    repair the fifth, missing ``drop``, asks for."""
    solver = VelocitySolver(DvlConfig(beam_sigma_m_s=0.002))
    for n in range(1, 5):
        solver.begin(ensemble(n, beams_of(V)))
    step = solver.begin(ensemble(5, beams_of(V, drop=drop)))
    assert isinstance(step, PendingRepair)
    return solver, step


def test_two_beams_go_to_repair_with_the_history() -> None:
    solver, step = pending_after_four((0, 3))
    assert step.request.missing == (0, 3)
    assert step.request.history.shape == (3, 4)  # the last three, oldest first
    repaired = step.request.beams.copy()
    repaired[[0, 3]] = step.request.history[:, [0, 3]].mean(axis=0)
    out = solver.finish(step, repaired, "average", 0.02)
    assert out.stage == "average" and out.n_valid == 2 and out.beam_sigma == 0.02
    np.testing.assert_allclose(out.velocity, V, atol=3e-3)
    sigma = np.array([0.02, 0.002, 0.002, 0.02])
    np.testing.assert_allclose(out.covariance, PAPER.covariance(sigma), rtol=1e-9, atol=1e-18)
    measured = solved(VelocitySolver(DvlConfig()).begin(ensemble(9, beams_of(V))))
    assert np.trace(out.covariance) > 10 * np.trace(measured.covariance)
    np.testing.assert_allclose(solver.history[-1], repaired)  # the outage protocol


def test_a_repaired_beam_is_never_surer_than_a_measured_one() -> None:
    """A stage whose shadow RMSE is below the instrument's noise is given the noise."""
    solver, step = pending_after_four((1, 2))
    repaired = step.request.beams.copy()
    repaired[[1, 2]] = step.request.history[-1, [1, 2]]
    out = solver.finish(step, repaired, "libeamsnet", 0.0005)
    assert out.beam_sigma == 0.002
    expected = PAPER.covariance(np.full(4, 0.002))
    np.testing.assert_allclose(out.covariance, expected, rtol=1e-9, atol=1e-18)


def test_a_repair_request_carries_the_time_since_the_previous_ensemble() -> None:
    solver = VelocitySolver(DvlConfig())
    solver.begin(ensemble(1, beams_of(V), seconds=0.0))
    step = solver.begin(ensemble(2, beams_of(V, drop=(0, 1)), seconds=0.5))
    assert isinstance(step, PendingRepair) and step.request.interval_s == 0.5
    solver.begin(ensemble(3, beams_of(V), seconds=10.0))  # a gap: the history is forgotten
    step = solver.begin(ensemble(4, beams_of(V, drop=(0, 1)), seconds=12.0))
    assert isinstance(step, PendingRepair) and step.request.interval_s == 2.0
    first = VelocitySolver(DvlConfig()).begin(ensemble(5, beams_of(V, drop=(2, 3))))
    assert isinstance(first, PendingRepair) and first.request.interval_s is None


def test_a_repair_request_carries_the_outages_age_since_the_last_measured_ensemble() -> None:
    """Repairs keep the age running, a three-beam ensemble is measured, and a saved state
    brings back the time it ran from."""
    solver = VelocitySolver(DvlConfig())
    assert isinstance(step := solver.begin(ensemble(1, beams_of(V, drop=(0, 1)))), PendingRepair)
    assert step.request.age_s is None  # nothing measured yet
    solver.begin(ensemble(2, beams_of(V), seconds=1.0))
    ages = []
    for n, seconds in ((3, 2.0), (4, 3.5), (5, 4.0)):
        step = solver.begin(ensemble(n, beams_of(V, drop=(1, 2)), seconds=seconds))
        assert isinstance(step, PendingRepair)
        ages.append(step.request.age_s)
        solver.finish(step, step.request.history[-1], "constrained", 0.01)
    assert ages == [1.0, 2.5, 3.0]
    saved = solver.save()
    three = beams_of(V)
    three[3] = np.nan
    solver.begin(ensemble(6, three, seconds=5.0))
    step = solver.begin(ensemble(7, beams_of(V, drop=(0, 1)), seconds=6.0))
    assert isinstance(step, PendingRepair) and step.request.age_s == 1.0
    solver.restore(saved)
    step = solver.begin(ensemble(8, beams_of(V, drop=(0, 1)), seconds=6.0))
    assert isinstance(step, PendingRepair) and step.request.age_s == 5.0


def test_a_repair_request_carries_the_mean_heave_of_the_dvls_measured_velocities() -> None:
    """The heave is the DVL frame's z (the mounting taken back out); a measured ensemble's own
    heave joins the mean only when the next ensemble begins, so that until then the mean is
    the one a masked request of that ensemble carries; repairs leave it as it was."""
    janus = BeamGeometry.create("janus", 20.0, convex=True)
    config = DvlConfig(layout="janus", mounting_roll_deg=180.0, mounting_yaw_deg=90.0)
    solver = VelocitySolver(config)
    heaves = (0.05, 0.11, 0.08)
    for n, heave in enumerate(heaves, start=1):
        instrument = np.array([1.5, -0.2, heave])
        solver.begin(ensemble(n, beams_of(instrument, geometry=janus)))
        expected = None if n == 1 else np.mean(heaves[: n - 1])
        assert solver.heave_m_s == pytest.approx(expected, abs=2e-3)
    step = solver.begin(ensemble(4, beams_of(np.array([1.5, -0.2, 0.3]), (0, 1), janus)))
    assert isinstance(step, PendingRepair)
    assert step.request.heave_m_s == pytest.approx(np.mean(heaves), abs=2e-3)
    solver.finish(step, step.request.history[-1], "constrained", 0.01)
    step = solver.begin(ensemble(5, beams_of(np.array([1.5, -0.2, 0.3]), (0, 1), janus)))
    assert isinstance(step, PendingRepair)
    assert step.request.heave_m_s == pytest.approx(np.mean(heaves), abs=2e-3)
    saved = solver.save()
    solver.begin(ensemble(6, beams_of(np.array([1.5, -0.2, 0.5]), geometry=janus)))
    solver.begin(ensemble(7, beams_of(np.array([1.5, -0.2, 0.5]), geometry=janus)))
    # each sample weighs by the time since the measured one before it: 3 s for ensemble 6
    assert solver.heave_m_s == pytest.approx((sum(heaves) + 3 * 0.5) / 6, abs=2e-3)
    solver.restore(saved)
    assert solver.heave_m_s == pytest.approx(np.mean(heaves), abs=2e-3)
    solver.reset()  # a lost ensemble, a reconnect: the history goes, the vehicle's heave stays
    assert solver.history.shape == (0, 4)
    assert solver.heave_m_s == pytest.approx(np.mean(heaves), abs=2e-3)
    assert VelocitySolver(config).heave_m_s is None  # a reload builds a new solver


def test_short_history_is_passed_as_is() -> None:
    solver = VelocitySolver(DvlConfig())
    solver.begin(ensemble(1, beams_of(V)))
    step = solver.begin(ensemble(2, beams_of(V, drop=(1, 2))))
    assert isinstance(step, PendingRepair) and step.request.history.shape == (1, 4)


def test_fewer_than_two_beams_no_velocity_and_history_emptied() -> None:
    solver = VelocitySolver(DvlConfig())
    solver.begin(ensemble(1, beams_of(V)))
    assert solver.begin(ensemble(2, beams_of(V, drop=(0, 1, 2)))) is NoVelocity.TOO_FEW_BEAMS
    assert solver.history.shape == (0, 4)
    assert solver.begin(ensemble(3, np.full(4, np.nan))) is NoVelocity.TOO_FEW_BEAMS


def test_repair_failure_keeps_history() -> None:
    solver = VelocitySolver(DvlConfig())
    solver.begin(ensemble(1, beams_of(V)))
    assert solver.repair_failed() is NoVelocity.REPAIR_FAILED
    assert solver.history.shape == (1, 4)


def test_clock_gap_empties_history() -> None:
    solver = VelocitySolver(DvlConfig())
    solver.begin(ensemble(1, beams_of(V), seconds=0))
    solver.begin(ensemble(2, beams_of(V), seconds=1))
    solver.begin(ensemble(3, beams_of(V), seconds=5))  # 4 s later
    assert solver.history.shape == (1, 4)
    solver.begin(ensemble(4, beams_of(V), seconds=4))  # backwards
    assert solver.history.shape == (1, 4)


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (lambda: ensemble(1, beams_of(V), bottom=False), NoVelocity.NO_BOTTOM_TRACK),
        (
            # beam-angle bits "other" and byte 58 zero: nothing says the angle
            lambda: ensemble(1, beams_of(V), fixed=FixedLeader(system_config=0x430B)),
            NoVelocity.NO_BEAM_ANGLE,
        ),
    ],
)
def test_unusable_ensembles(make: object, reason: NoVelocity) -> None:
    assert VelocitySolver(DvlConfig()).begin(make()) is reason  # type: ignore[operator]


def test_configured_beam_angle_overrides_fixed_leader() -> None:
    g30 = BeamGeometry.create("paper", 30.0)
    out = solved(
        VelocitySolver(DvlConfig(beam_angle_deg=30.0)).begin(ensemble(1, beams_of(V, geometry=g30)))
    )
    np.testing.assert_allclose(out.velocity, V, atol=3e-3)


def test_janus_head_with_mounting_gives_body_velocity() -> None:
    """An RDI head looking down with beam 3 forward: roll 180, yaw 90 from instrument to body."""
    janus = BeamGeometry.create("janus", 20.0, convex=True)
    mounting = rotation_rpy_deg(180.0, 0.0, 90.0)
    instrument_v = mounting.T @ V
    config = DvlConfig(layout="janus", mounting_roll_deg=180.0, mounting_yaw_deg=90.0)
    out = solved(VelocitySolver(config).begin(ensemble(1, beams_of(instrument_v, geometry=janus))))
    np.testing.assert_allclose(out.velocity, V, atol=3e-3)
    # covariance is rotated with it: its trace is invariant
    cov_instrument = janus.covariance(np.full(4, config.beam_sigma_m_s))
    assert np.trace(out.covariance) == pytest.approx(np.trace(cov_instrument))
    np.testing.assert_allclose(out.covariance, mounting @ cov_instrument @ mounting.T, atol=1e-18)


def test_to_ned_with_dvl_attitude() -> None:
    out = solved(VelocitySolver(DvlConfig()).begin(ensemble(1, beams_of(V), heading_cdeg=9000)))
    assert out.dvl_attitude == Attitude(0.0, 0.0, math.pi / 2, "dvl")
    est = to_ned(out, out.dvl_attitude, usec=123)
    # heading east: forward is east, starboard is south
    np.testing.assert_allclose(
        est.velocity_ned, [-out.velocity[1], out.velocity[0], out.velocity[2]], atol=1e-12
    )
    r = rotation_rpy(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(est.covariance_ned, r @ out.covariance @ r.T)
    assert est.usec == 123
    assert est.sigma == pytest.approx(math.sqrt(np.trace(out.covariance) / 3))


def test_clock_offset_is_the_minimum_delay() -> None:
    clock = MeasurementClock()
    rtc0 = T0
    base = 1_700_000_000_000_000
    delays = [40_000, 25_000, 60_000, 30_000]
    out = []
    for i, d in enumerate(delays):
        rtc = rtc0 + timedelta(seconds=i)
        arrival = base + i * 1_000_000 + d
        usec, jump = clock.map(rtc, arrival)
        assert not jump
        assert usec <= arrival  # never in the future
        out.append(usec)
    # after the 25 ms sample, every mapping uses that offset
    assert out[2] - out[1] == 1_000_000 and out[3] - out[2] == 1_000_000
    assert out[0] == base + 40_000


def test_clock_stays_increasing_and_restarts_on_jumps() -> None:
    clock = MeasurementClock()
    base = 1_700_000_000_000_000
    u1, _ = clock.map(T0, base)
    u2, jump = clock.map(T0, base + 10)  # the same RTC twice
    assert jump and u2 > u1
    _, jump = clock.map(T0 + timedelta(hours=1), base + 20)  # RTC leaps
    assert jump
    u4, jump = clock.map(T0 + timedelta(hours=1, seconds=1), base + 1_000_020)
    assert not jump and u4 == base + 1_000_020
