"""A Snapir trajectory as the PD0 ensembles a bottom-tracking Navigator would send (pure).

Beams follow Cohen & Klein eq. 3 through :class:`dvlbridge.snapir.BeamModel`
and are written in PD0 beam coordinates. PD0 beam values and the forward
model of :mod:`dvlbridge.geometry` are the same numbers (see its docstring),
so decoding an ensemble and solving least squares with the same geometry
gives back the recorded DVL velocity, within the model's bias and noise and
PD0's 1 mm/s quantization.

Layouts:

* ``paper``: beams in the paper's order and frame (x fwd, y stbd, z down);
  a bridge configured with layout ``paper`` and identity mounting recovers the
  body velocity.
* ``janus``: beams of an RDI Janus head mounted down with beam 3 forward, in
  the RDI instrument frame; a bridge configured with layout ``janus`` and
  mounting roll 180, pitch 0, yaw 90 degrees recovers the body velocity.

Heading, pitch and roll in the variable leader are the vehicle's attitude
from the ground-truth file (body -> NED, Z-Y-X), in PD0 units.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

import numpy as np

from dvlbridge.frames import (
    BAD_VELOCITY,
    N_BEAMS,
    BottomTrack,
    CoordinateSystem,
    Ensemble,
    FixedLeader,
    VariableLeader,
    VelocityProfile,
)
from dvlbridge.geometry import (
    Array,
    BeamGeometry,
    Layout,
    janus_beam_matrix,
    paper_beam_matrix,
    rdi_earth_rotation,
    rdi_instrument_matrix,
    rotation_rpy_deg,
)
from dvlbridge.snapir import BeamModel, Trajectory
from firmware_sim.faults import Dropouts

BEAM_ANGLE_DEG = 20
#: Instrument -> body rotation (roll, pitch, yaw in degrees) of the Janus head.
JANUS_MOUNTING_DEG = (180.0, 0.0, 90.0)
#: The day the Snapir recordings were made; the RTC starts here at 00:00 UTC.
START_TIME = datetime(2022, 6, 8, tzinfo=UTC)
DEFAULT_ALTITUDE_M = 10.0
SERIAL_NUMBER = 20_608
#: Ensemble numbers carry 24 bits (low word + high byte) and roll over.
ENSEMBLE_NUMBER_MODULO = 1 << 24

#: The Navigator's fixed leader: 4-beam Janus, 20 deg, convex, 600 kHz, down-looking,
#: one 1 m cell, beam coordinates (EX00000), no tilts, no 3-beam solutions.
FIXED_LEADER = FixedLeader(
    system_config=0x4000 | 0x0100 | 0x0008 | 0x0003,
    n_beams=N_BEAMS,
    n_cells=1,
    coord_transform=0x00,
    serial_number=SERIAL_NUMBER,
    beam_angle_byte=BEAM_ANGLE_DEG,
)
_BAD_CELL = VelocityProfile.from_mm_s([[BAD_VELOCITY] * N_BEAMS])


@dataclass(frozen=True, eq=False)
class Generators:
    """Independent random streams, so that adding one kind of fault never changes another."""

    beams: np.random.Generator
    dropouts: np.random.Generator
    corruption: np.random.Generator

    @classmethod
    def from_seed(cls, seed: int) -> Generators:
        beams, dropouts, corruption = np.random.SeedSequence(seed).spawn(3)
        return cls(*(np.random.default_rng(s) for s in (beams, dropouts, corruption)))


def beam_matrix(layout: Layout) -> Array:
    """Forward model from the body-frame velocity to the beams the head reports."""
    if layout == "paper":
        return paper_beam_matrix(BEAM_ANGLE_DEG)
    if layout == "janus":
        mounting = rotation_rpy_deg(*JANUS_MOUNTING_DEG)  # instrument -> body
        # beams = J @ v_instrument = J @ mounting.T @ v_body
        out: Array = janus_beam_matrix(BEAM_ANGLE_DEG, convex=True) @ mounting.T
        return out
    raise ValueError(f"unknown beam layout {layout!r}")


@dataclass(frozen=True, eq=False)
class Sample:
    """One simulated ensemble and the beams behind it."""

    index: int  # 0-based position in the stream
    stream_time: float  # seconds since the stream started; grows across loops
    trajectory_time: float  # seconds into the recording
    beams: Array  # (4,) m/s as synthesized, before PD0 quantization; NaN where dropped
    ensemble: Ensemble


def rtc_time(stream_time: float) -> datetime:
    """The RTC for a stream time, rounded to PD0's 1/100 s."""
    return START_TIME + timedelta(microseconds=round(stream_time * 100.0) * 10_000)


def make_ensemble(
    number: int,
    stream_time: float,
    beams: Array,
    attitude_rad: tuple[float, float, float],
    altitude_m: float = DEFAULT_ALTITUDE_M,
) -> Ensemble:
    """The ensemble for one sample; NaN beams are sent as missing (-32768, 0 % good, range 0)."""
    roll, pitch, yaw = attitude_rad
    slant = altitude_m / math.cos(math.radians(BEAM_ANGLE_DEG))
    ranges = np.where(np.isfinite(beams), slant, np.nan)
    variable = VariableLeader(
        ensemble_number=number % ENSEMBLE_NUMBER_MODULO,
        time=rtc_time(stream_time),
        heading_cdeg=round(math.degrees(yaw) * 100.0) % 36_000,
        pitch_cdeg=round(math.degrees(pitch) * 100.0),
        roll_cdeg=round(math.degrees(roll) * 100.0),
    )
    bottom = BottomTrack.from_si(beams, ranges)
    return Ensemble(FIXED_LEADER, variable, bottom, _BAD_CELL)


#: Bottom-track percent good of transformed data (per field: 3-beam solutions,
#: transformations rejected, more than one beam bad, 4-beam solutions).
_PERCENT_GOOD_4 = (0, 0, 0, 100)
_PERCENT_GOOD_3 = (100, 0, 0, 0)
_PERCENT_GOOD_NONE = (0, 0, 100, 0)
_JANUS = BeamGeometry.create("janus", BEAM_ANGLE_DEG, FIXED_LEADER.convex)


def _components(beams: Array, bits: int, heading_pitch_roll: tuple[float, float, float]) -> Array:
    """X, Y, Z (or E, N, U) and error velocity of four finite beams, as the instrument computes."""
    xyze = rdi_instrument_matrix(BEAM_ANGLE_DEG, FIXED_LEADER.convex) @ beams
    system = CoordinateSystem((bits >> 3) & 0x03)
    if system in (CoordinateSystem.SHIP, CoordinateSystem.EARTH):
        heading, pitch, roll = heading_pitch_roll if bits & 0x04 else (heading_pitch_roll[0], 0, 0)
        if system is CoordinateSystem.SHIP:
            heading = FIXED_LEADER.heading_alignment_cdeg / 100.0
        xyze[:3] = rdi_earth_rotation(heading, pitch, roll) @ xyze[:3]
    return xyze


def in_coordinates(ensemble: Ensemble, bits: int) -> Ensemble:
    """The ensemble as a Janus head set to transform ``bits`` (EX, fixed-leader byte 25) sends it.

    Beam coordinates leave the bottom track as it is. Otherwise its four
    velocity fields become X/Y/Z (instrument), or the same rotated by the
    heading alignment (ship) or the heading (earth) and, with tilts, pitch and
    roll: the bottom's velocity relative to the instrument, with the error
    velocity fourth. One bad beam gives RDI's 3-beam solution (when allowed)
    with the error velocity bad; two bad beams make every component bad.
    Ranges and correlations stay per beam; percent good takes the transformed
    pattern.
    """
    fixed = dataclasses.replace(ensemble.fixed, coord_transform=bits)
    bt = ensemble.bottom_track
    if bt is None or not bits >> 3:
        return dataclasses.replace(ensemble, fixed=fixed)
    beams = bt.velocity_m_s()
    missing = int(np.count_nonzero(~np.isfinite(beams)))
    if missing == 0 or (missing == 1 and bits & 0x02):
        v = ensemble.variable
        if missing:
            beams = _JANUS.complete_three_beam(beams)
        mm = np.rint(_components(beams, bits, (v.heading_deg, v.pitch_deg, v.roll_deg)) * 1000.0)
        velocity = [int(x) for x in mm]
        if missing:
            velocity[3] = BAD_VELOCITY
        good = _PERCENT_GOOD_3 if missing else _PERCENT_GOOD_4
    else:
        velocity, good = [BAD_VELOCITY] * N_BEAMS, _PERCENT_GOOD_NONE
    bottom = dataclasses.replace(bt, velocity_mm_s=tuple(velocity), percent_good=good)
    return dataclasses.replace(ensemble, fixed=fixed, bottom_track=bottom)


def loop_period(trajectory: Trajectory) -> float:
    """Stream time between two passes of ``--loop``: the recording plus one sample interval."""
    step = float(np.median(np.diff(trajectory.time)))
    return float(trajectory.time[-1] - trajectory.time[0]) + step


def stream(
    trajectory: Trajectory,
    rng: np.random.Generator,
    *,
    layout: Layout = "paper",
    dropouts: Dropouts | None = None,
    altitude_m: float = DEFAULT_ALTITUDE_M,
    loop: bool = False,
    model: BeamModel | None = None,
) -> Iterator[Sample]:
    """Every ensemble of the trajectory (forever with ``loop``), numbered from 1.

    Each pass draws fresh noise from ``rng``; ensemble numbers and the RTC keep
    increasing across passes.
    """
    model = model or BeamModel()
    dropouts = dropouts or Dropouts()
    matrix = beam_matrix(layout)
    period = loop_period(trajectory)
    t0 = float(trajectory.time[0])
    index = 0
    rep = 0
    while True:
        beams_all = model.synthesize(matrix, trajectory.velocity, rng)
        for k, t in enumerate(trajectory.time):
            trajectory_time = float(t) - t0
            stream_time = rep * period + trajectory_time
            beams = beams_all[k].copy()
            beams[sorted(dropouts.step(trajectory_time, stream_time))] = np.nan
            attitude = (
                float(trajectory.roll[k]),
                float(trajectory.pitch[k]),
                float(trajectory.yaw[k]),
            )
            ensemble = make_ensemble(index + 1, stream_time, beams, attitude, altitude_m)
            yield Sample(index, stream_time, trajectory_time, beams, ensemble)
            index += 1
        if not loop:
            return
        rep += 1
