"""Bottom track in instrument, ship and earth coordinates: the DVL's own solution, stage ``dvl``."""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from conftest import REPO

from dvlbridge.config import DvlConfig
from dvlbridge.frames import (
    BAD_VELOCITY,
    BottomTrack,
    CoordinateSystem,
    Ensemble,
    FixedLeader,
    VariableLeader,
)
from dvlbridge.geometry import (
    ENU_TO_NED,
    Array,
    janus_beam_matrix,
    rdi_earth_rotation,
    rotation_rpy,
    rotation_rpy_deg,
)
from dvlbridge.pd0 import decode_all
from dvlbridge.velocity import (
    DVL,
    Attitude,
    BodyVelocity,
    NoVelocity,
    PendingRepair,
    VelocitySolver,
    to_ned,
)
from firmware_sim.synth import JANUS_MOUNTING_DEG

T0 = datetime(2024, 5, 1, 9, 0, tzinfo=UTC)
JANUS = DvlConfig(
    layout="janus",
    mounting_roll_deg=JANUS_MOUNTING_DEG[0],
    mounting_pitch_deg=JANUS_MOUNTING_DEG[1],
    mounting_yaw_deg=JANUS_MOUNTING_DEG[2],
)
MOUNTING = rotation_rpy_deg(*JANUS_MOUNTING_DEG)
TILTS, THREE_BEAM_BITS = 0x04, 0x02
CORPUS = REPO / "data" / "pd0-corpus"


def transformed(
    coords: CoordinateSystem,
    components_m_s: Array | tuple[float, ...],
    *,
    heading: float = 0.0,
    pitch: float = 0.0,
    roll: float = 0.0,
    alignment: float = 0.0,
    tilts: bool = True,
    up_looking: bool = False,
    ranges_cm: tuple[int, ...] = (1500, 1500, 1500, 1500),
    n: int = 1,
) -> Ensemble:
    """An ensemble whose bottom track holds X, Y, Z, error (m/s, NaN = bad) in ``coords``."""
    mm = tuple(BAD_VELOCITY if math.isnan(c) else round(c * 1000.0) for c in components_m_s)
    config = 0x4000 | 0x0100 | 0x0008 | 0x0003 | (0x0080 if up_looking else 0)
    fixed = FixedLeader(
        system_config=config,
        coord_transform=(coords.value << 3) | (TILTS if tilts else 0) | THREE_BEAM_BITS,
        heading_alignment_cdeg=round(alignment * 100),
        beam_angle_byte=20,
    )
    variable = VariableLeader(
        ensemble_number=n,
        time=T0 + timedelta(seconds=n),
        heading_cdeg=round(heading * 100) % 36000,
        pitch_cdeg=round(pitch * 100),
        roll_cdeg=round(roll * 100),
    )
    detected = tuple(r > 0 for r in ranges_cm)
    bt = BottomTrack(
        mm,
        ranges_cm,
        correlation=tuple(250 if d else 0 for d in detected),
        percent_good=(0, 0, 0, 100),
        correlation_min=220,
    )
    return Ensemble(fixed, variable, bt)


def solved(step: object) -> BodyVelocity:
    assert isinstance(step, BodyVelocity), step
    return step


def with_error(bottom: Array, error: float = 0.0) -> Array:
    return np.array([*bottom, error])


# -- the TRDI rotation ---------------------------------------------------------


def test_rdi_rotation_is_a_rotation_with_trdi_senses() -> None:
    m = rdi_earth_rotation(37.0, 8.0, -12.0)
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(m) == pytest.approx(1.0)
    # heading 90: beam 3 (+Y) points east, beam 2 (+X) south
    east = rdi_earth_rotation(90.0, 0.0, 0.0)
    np.testing.assert_allclose(east @ [0, 1, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(east @ [1, 0, 0], [0, -1, 0], atol=1e-12)
    # positive pitch raises beam 3, positive roll lowers beam 2
    assert (rdi_earth_rotation(0.0, 10.0, 0.0) @ [0, 1, 0])[2] > 0
    assert (rdi_earth_rotation(0.0, 0.0, 10.0) @ [1, 0, 0])[2] < 0


@pytest.mark.parametrize(("pitch", "roll"), [(9.0, 0.0), (0.0, -14.0)])
def test_rdi_rotation_is_the_aerospace_one_when_one_tilt_is_zero(pitch: float, roll: float) -> None:
    """With either tilt zero, TRDI's pitch correction vanishes and M is Z-Y-X Euler."""
    heading = 123.0
    m = rdi_earth_rotation(heading, pitch, roll)
    aero = rotation_rpy(math.radians(roll), math.radians(pitch), math.radians(heading))
    np.testing.assert_allclose(ENU_TO_NED @ m @ ENU_TO_NED.T, aero, atol=1e-12)


def test_rdi_pitch_is_corrected_to_the_gimbal_pitch() -> None:
    m = rdi_earth_rotation(0.0, 20.0, 30.0)
    gimbal = math.atan(math.tan(math.radians(20.0)) * math.cos(math.radians(30.0)))
    assert (m @ [0, 1, 0])[2] == pytest.approx(math.sin(gimbal))


# -- each coordinate system ----------------------------------------------------


def test_instrument_coordinates_go_through_the_mounting() -> None:
    """Head down, beam 3 forward: instrument (starboard, forward, up) -> body (fwd, stbd, down)."""
    vehicle_instrument = np.array([0.2, 1.5, -0.1])  # starboard, forward, up
    e = transformed(CoordinateSystem.INSTRUMENT, with_error(-vehicle_instrument))
    out = solved(VelocitySolver(JANUS).begin(e))
    assert out.stage == DVL and out.dvl_ned is None
    np.testing.assert_allclose(out.velocity, [1.5, 0.2, 0.1], atol=1e-12)
    yaw = Attitude(0.0, 0.0, math.radians(90.0), "autopilot")
    estimate = to_ned(out, yaw, 1)
    np.testing.assert_allclose(estimate.velocity_ned, [-0.2, 1.5, 0.1], atol=1e-12)


def test_ship_coordinates_undo_the_heading_alignment() -> None:
    """EA 90: beam 3 points to starboard of the bow, so instrument +Y is ship +X."""
    vehicle_instrument = np.array([0.0, 1.0, 0.0])
    ship = rdi_earth_rotation(90.0, 0.0, 0.0) @ -vehicle_instrument
    np.testing.assert_allclose(ship, [-1.0, 0.0, 0.0], atol=1e-12)
    e = transformed(CoordinateSystem.SHIP, with_error(ship), alignment=90.0, tilts=False)
    out = solved(VelocitySolver(JANUS).begin(e))
    np.testing.assert_allclose(MOUNTING.T @ out.velocity, vehicle_instrument, atol=1e-12)


@pytest.mark.parametrize("up_looking", [False, True])
def test_levelled_ship_coordinates_come_back_through_the_dvl_tilts(up_looking: bool) -> None:
    pitch, roll = 6.0, -9.0
    vehicle_instrument = np.array([0.3, 1.1, -0.05])
    turn = rdi_earth_rotation(0.0, pitch, roll + (180.0 if up_looking else 0.0))
    e = transformed(
        CoordinateSystem.SHIP,
        with_error(turn @ -vehicle_instrument),
        pitch=pitch,
        roll=roll,
        up_looking=up_looking,
    )
    out = solved(VelocitySolver(JANUS).begin(e))
    np.testing.assert_allclose(MOUNTING.T @ out.velocity, vehicle_instrument, atol=2e-3)


def test_earth_coordinates_are_ned_as_the_dvl_gave_them() -> None:
    heading, pitch, roll = 30.0, 4.0, -7.0
    vehicle_instrument = np.array([0.1, 1.4, 0.02])
    enu = rdi_earth_rotation(heading, pitch, roll) @ vehicle_instrument
    recorded = np.round(-enu, 3)
    e = transformed(
        CoordinateSystem.EARTH, with_error(recorded), heading=heading, pitch=pitch, roll=roll
    )
    out = solved(VelocitySolver(JANUS).begin(e))
    other = Attitude(0.3, -0.2, 2.0, "autopilot")  # not used: the DVL already resolved it
    estimate = to_ned(out, other, 7)
    np.testing.assert_allclose(estimate.velocity_ned, ENU_TO_NED @ -recorded, atol=1e-12)
    assert estimate.attitude.source == "dvl"
    # the body velocity, for ODOMETRY and position deltas, comes back through the DVL's attitude
    np.testing.assert_allclose(MOUNTING.T @ out.velocity, vehicle_instrument, atol=2e-3)
    # and the covariance goes the same way
    r = ENU_TO_NED @ rdi_earth_rotation(heading, pitch, roll) @ MOUNTING.T
    np.testing.assert_allclose(estimate.covariance_ned, r @ out.covariance @ r.T, atol=1e-15)


def test_a_three_beam_solution_is_the_dvls() -> None:
    e = transformed(CoordinateSystem.EARTH, (0.5, -0.2, 0.01, math.nan), ranges_cm=(0, 1, 1, 1))
    out = solved(VelocitySolver(JANUS).begin(e))
    assert out.stage == DVL and out.n_valid == 3
    assert out.dvl_ned is not None
    np.testing.assert_allclose(out.dvl_ned[0], [0.2, -0.5, 0.01], atol=1e-12)
    # the covariance is the 3-beam solution's over the beams that saw the bottom
    three = janus_beam_matrix(20.0, convex=True)[1:]
    expected = np.linalg.inv(three) @ np.linalg.inv(three).T * JANUS.beam_sigma_m_s**2
    np.testing.assert_allclose(out.covariance, MOUNTING @ expected @ MOUNTING.T, atol=1e-15)
    four = solved(VelocitySolver(JANUS).begin(transformed(CoordinateSystem.EARTH, (0.5, 0, 0, 0))))
    assert np.trace(out.covariance) > np.trace(four.covariance)


# -- covariance -----------------------------------------------------------------


def instrument_covariance(sigma: float) -> Array:
    pinv = np.linalg.pinv(janus_beam_matrix(20.0, convex=True))
    out: Array = pinv @ (sigma**2 * np.eye(4)) @ pinv.T
    return out


@pytest.mark.parametrize(
    ("error", "expected_sigma"),
    [
        (0.05, 0.05 * math.sqrt(2.0) * math.sin(math.radians(20.0))),  # from the error velocity
        (0.0, JANUS.beam_sigma_m_s),  # never below the configured sigma
        (math.nan, JANUS.beam_sigma_m_s),  # bad error velocity (3-beam solution)
    ],
)
def test_covariance_from_the_error_velocity(error: float, expected_sigma: float) -> None:
    e = transformed(CoordinateSystem.INSTRUMENT, (0.3, -1.0, 0.0, error))
    out = solved(VelocitySolver(JANUS).begin(e))
    assert out.beam_sigma == pytest.approx(expected_sigma)
    expected = MOUNTING @ instrument_covariance(expected_sigma) @ MOUNTING.T
    np.testing.assert_allclose(out.covariance, expected, rtol=1e-9)
    if error == 0.05:
        # TRDI scales the error velocity to a horizontal component's spread
        assert math.sqrt(out.covariance[0, 0]) == pytest.approx(0.05)


# -- what cannot be solved ------------------------------------------------------


@pytest.mark.parametrize(
    ("ranges", "reason"),
    [
        ((1500, 0, 1500, 0), NoVelocity.TWO_BEAMS_TRANSFORMED),
        ((0, 0, 1500, 0), NoVelocity.TOO_FEW_BEAMS),
        ((0, 0, 0, 0), NoVelocity.TOO_FEW_BEAMS),
        ((1500, 1500, 1500, 1500), NoVelocity.DVL_SOLUTION_BAD),
    ],
)
def test_bad_transformed_data_says_why(ranges: tuple[int, ...], reason: NoVelocity) -> None:
    bad = (math.nan,) * 4
    e = transformed(CoordinateSystem.EARTH, bad, ranges_cm=ranges)
    assert VelocitySolver(JANUS).begin(e) is reason


def test_the_two_beam_message_says_how_to_get_beam_coordinates() -> None:
    text = NoVelocity.TWO_BEAMS_TRANSFORMED.message
    assert "repair needs beam coordinates" in text
    assert "EX00" in text and "[dvl] configure = true" in text
    assert all(reason.message for reason in NoVelocity)


def test_transformed_data_empties_the_beam_history() -> None:
    solver = VelocitySolver(JANUS)
    beam = FixedLeader(beam_angle_byte=20)
    beams = janus_beam_matrix(20.0) @ np.array([0.1, 1.0, 0.0])
    for n in (1, 2):
        bt = BottomTrack.from_si(beams, (10.0,) * 4)
        solver.begin(Ensemble(beam, VariableLeader(n, T0 + timedelta(seconds=n)), bt))
    assert solver.history.shape == (2, 4)
    solver.begin(transformed(CoordinateSystem.INSTRUMENT, (0.1, 1.0, 0.0, 0.0), n=3))
    assert solver.history.shape == (0, 4)
    dropout = BottomTrack.from_si(np.array([beams[0], beams[1], np.nan, np.nan]), (10.0,) * 4)
    step = solver.begin(Ensemble(beam, VariableLeader(4, T0 + timedelta(seconds=4)), dropout))
    assert isinstance(step, PendingRepair) and step.request.history.shape == (0, 4)


# -- the real files -------------------------------------------------------------


def solve_file(name: str) -> list[tuple[Ensemble, BodyVelocity | NoVelocity]]:
    events, _ = decode_all((CORPUS / name).read_bytes())
    solver = VelocitySolver(JANUS)
    out: list[tuple[Ensemble, BodyVelocity | NoVelocity]] = []
    for e in events:
        if isinstance(e, Ensemble):
            step = solver.begin(e)
            assert not isinstance(step, PendingRepair)
            out.append((e, step))
    return out


def test_real_earth_file_gives_the_dvls_ned_velocity() -> None:
    """RDI_withBT.000: WorkHorse, earth coordinates, 898 4-beam and 3 3-beam solutions."""
    results = solve_file("RDI_withBT.000")
    assert len(results) == 1721
    velocities = [(e, r) for e, r in results if isinstance(r, BodyVelocity)]
    reasons = [r for _, r in results if isinstance(r, NoVelocity)]
    assert len(velocities) == 901 and reasons == [NoVelocity.TOO_FEW_BEAMS] * 820
    assert sum(r.n_valid == 3 for _, r in velocities) == 3
    for e, body in velocities:
        assert e.bottom_track is not None and body.stage == DVL
        estimate = to_ned(body, body.dvl_attitude, 1)
        recorded = np.array(e.bottom_track.velocity_mm_s[:3]) / 1000.0
        np.testing.assert_array_equal(estimate.velocity_ned, ENU_TO_NED @ -recorded)
        # the body velocity undoes the DVL's rotation: back to earth, it is the same vector
        assert np.linalg.norm(body.velocity) == pytest.approx(np.linalg.norm(recorded))


def test_real_ship_file_gives_velocities_through_the_solver() -> None:
    """winriver01.PD0: WinRiver II, ship coordinates with tilts (levelled), 262 solutions."""
    results = solve_file("winriver01.PD0")
    assert len(results) == 262
    assert all(isinstance(r, BodyVelocity) and r.stage == DVL for _, r in results)
    for e, body in results:
        assert isinstance(body, BodyVelocity) and e.bottom_track is not None
        estimate = to_ned(body, body.dvl_attitude, 1)
        ship = -np.array(e.bottom_track.velocity_mm_s[:3]) / 1000.0
        # levelled ship axes only need the heading to reach the earth
        expected = ENU_TO_NED @ rdi_earth_rotation(e.variable.heading_deg, 0.0, 0.0) @ ship
        assert np.linalg.norm(estimate.velocity_ned) == pytest.approx(np.linalg.norm(ship))
        # The one difference: the DVL levelled with TRDI's gimbal pitch, the attitude takes the
        # recorded pitch as an Euler angle. It bounds the error; a wrong tilt sense would not.
        p, r = math.radians(e.variable.pitch_deg), math.radians(e.variable.roll_deg)
        gap = abs(p - math.atan(math.tan(p) * math.cos(r)))
        error = float(np.linalg.norm(estimate.velocity_ned - expected))
        bound = np.linalg.norm(ship) * gap * 1.01 + 1e-9
        assert error <= bound, (e.variable.ensemble_number, error)
