"""From a bottom-track ensemble to a NED velocity estimate with its covariance (pure).

In beam coordinates, per ensemble, by the number of valid beams:

* 4 or 3: least squares over the valid beams (with 3, RDI's 3-beam
  solution; the completed fourth beam keeps the history whole);
* 2: a :class:`~dvlbridge.repair.base.RepairRequest` for the repair chain,
  whose answer :meth:`VelocitySolver.finish` turns into a velocity;
* fewer: no velocity at all. Nothing is ever held or zeroed.

In instrument, ship or earth coordinates the DVL has solved the velocity
itself (stage :data:`DVL`, its 3-beam solutions included): instrument data
goes instrument -> mounting -> body; ship data is first taken back to the
instrument frame through TRDI's own ship rotation (heading alignment, and the
DVL's pitch and roll when it used tilts); earth data (ENU) is the NED
velocity as it stands, and its body velocity comes back through the DVL's own
heading, pitch and roll. The covariance follows from the beam noise the error
velocity shows, never below the configured one. Beams lost there cannot be
repaired: the DVL sends no beams.

The history the repair stages see holds the last :data:`HISTORY` complete
beam vectors (measured, 3-beam completed or repaired). An ensemble that
cannot give a velocity (fewer than 2 beams, no bottom track), or a gap in
the DVL's clock longer than the configured ``max_history_gap_s``, empties
it; a repair that came too late does not (see :meth:`VelocitySolver.repair_failed`).

Frames: the beam matrix resolves velocity in the DVL frame of the
configured layout; the mounting rotation takes it to the body frame
(x forward, y starboard, z down); the attitude takes it to NED. The
covariance follows the same path: ``P diag(sigma^2) P^T`` through the
least-squares pseudo-inverse ``P``, then ``R C R^T`` through each rotation.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from datetime import datetime
from operator import mul

import numpy as np

from dvlbridge.config import DvlConfig
from dvlbridge.frames import BottomTrack, CoordinateSystem, Ensemble
from dvlbridge.geometry import (
    ENU_TO_NED,
    Array,
    BeamGeometry,
    Layout,
    Rows,
    congruence,
    mat_vec,
    rdi_earth_rotation,
    rotation_rpy,
    rotation_rpy_deg,
    rotation_rpy_rows,
    rows,
    scaled_gram,
)
from dvlbridge.repair.base import HISTORY, HeaveMean, RepairRequest

#: Beam angle for the covariance of transformed data when neither the configuration nor the
#: fixed leader gives one: the WorkHorse Navigator's (TRDI DVLs are 20 or 30 degrees).
DEFAULT_TRANSFORMED_BEAM_ANGLE_DEG = 20.0
#: RTC steps (s) that count as a clock discontinuity rather than a late ensemble.
MAX_RTC_STEP_S = 10.0
#: Arrival-minus-RTC samples whose minimum gives the clock offset.
CLOCK_WINDOW = 32

MEASURED = "measured"
THREE_BEAM = "three_beam"
#: The DVL's own solution, from instrument, ship or earth coordinates.
DVL = "dvl"


class NoVelocity(enum.Enum):
    """Why an ensemble produced no velocity (each is counted by the daemon)."""

    NO_BOTTOM_TRACK = "no_bottom_track"
    TOO_FEW_BEAMS = "too_few_beams"
    NO_BEAM_ANGLE = "no_beam_angle"
    TWO_BEAMS_TRANSFORMED = "two_beams_transformed"
    DVL_SOLUTION_BAD = "dvl_solution_bad"
    REPAIR_FAILED = "repair_failed"

    @property
    def message(self) -> str:
        """What the reason means for the user, and what to do about it."""
        return _MESSAGES[self]


_MESSAGES = {
    NoVelocity.NO_BOTTOM_TRACK: "the ensemble has no bottom-track data",
    NoVelocity.TOO_FEW_BEAMS: "fewer than two bottom-track beams are valid",
    NoVelocity.NO_BEAM_ANGLE: (
        "the beam angle is unknown: set [dvl] beam_angle_deg (the fixed leader does not say)"
    ),
    NoVelocity.TWO_BEAMS_TRANSFORMED: (
        "two bottom-track beams are lost and the DVL sends instrument, ship or earth "
        "coordinates, so it gives no velocity and there are no beams to repair: repair "
        "needs beam coordinates. Set them on the DVL with EX00000 (then CK to keep the "
        "setting and CS to start pinging), or let the bridge do it with "
        "[dvl] configure = true (see docs/coordinates.md)"
    ),
    NoVelocity.DVL_SOLUTION_BAD: (
        "the DVL marked its own bottom-track velocity bad although three or more beams "
        "detected the bottom (e.g. its error-velocity limit)"
    ),
    NoVelocity.REPAIR_FAILED: "no repair stage answered within the budget",
}


@dataclass(frozen=True)
class Attitude:
    """Vehicle attitude (radians, body -> NED, Z-Y-X) and where it came from."""

    roll: float
    pitch: float
    yaw: float
    source: str

    def matrix(self) -> Array:
        return rotation_rpy(self.roll, self.pitch, self.yaw)

    def rows(self) -> Rows:
        return rotation_rpy_rows(self.roll, self.pitch, self.yaw)


def dvl_attitude(ensemble: Ensemble) -> Attitude:
    """The DVL's own heading, pitch and roll, taken as the vehicle's (aligned sensor)."""
    v = ensemble.variable
    return Attitude(
        math.radians(v.roll_deg), math.radians(v.pitch_deg), math.radians(v.heading_deg), "dvl"
    )


@dataclass(frozen=True, eq=False)
class BodyVelocity:
    """A velocity in the body frame, before the attitude is applied."""

    ensemble_number: int
    time: datetime
    velocity: Array  # (3,) body frame, m/s
    covariance: Array  # (3, 3) body frame
    beams: Array  # (4,) complete beam vector that produced it (NaN for the DVL's solution)
    stage: str  # MEASURED, THREE_BEAM, DVL or the repair stage's name
    n_valid: int
    beam_sigma: float  # 1-sigma of the estimated beams (the measured one when none)
    altitude_m: float | None  # mean valid bottom-track range
    dvl_attitude: Attitude
    #: NED velocity and covariance the DVL resolved itself (earth coordinates), else None.
    dvl_ned: tuple[Array, Array] | None = None


@dataclass(frozen=True, eq=False)
class PendingRepair:
    """Two beams are missing: ``request`` goes to the repair chain."""

    request: RepairRequest
    ensemble: Ensemble
    geometry: BeamGeometry
    judged: tuple[bool, ...]  # the bridge's judgement of the four measured beams


@dataclass(frozen=True, eq=False)
class VelocityEstimate:
    """What goes out: NED velocity and covariance, with everything that produced them."""

    usec: int
    body: BodyVelocity
    velocity_ned: Array
    covariance_ned: Array
    attitude: Attitude

    @property
    def sigma(self) -> float:
        """RMS 1-sigma of the three velocity components (m/s)."""
        return math.sqrt(max(0.0, float(np.trace(self.covariance_ned))) / 3.0)


def rotate_covariance(rotation: Array, covariance: Array) -> Array:
    out: Array = rotation @ covariance @ rotation.T
    return out


@dataclass(frozen=True, eq=False)
class SolverState:
    """What :meth:`VelocitySolver.save` keeps: the beam history, the last ensemble's time, the
    last measured ensemble's and the mean heave."""

    history: tuple[Array, ...]
    last_time: datetime | None
    last_measured: datetime | None
    heave: HeaveMean
    unfolded: tuple[float, float] | None


class VelocitySolver:
    """Stateful (the beam history) but pure: ensembles in, velocities or reasons out."""

    def __init__(self, config: DvlConfig) -> None:
        self.config = config
        self.mounting = rotation_rpy_deg(
            config.mounting_roll_deg, config.mounting_pitch_deg, config.mounting_yaw_deg
        )
        self._geometries: dict[tuple[Layout, float, bool], BeamGeometry] = {}
        #: Per geometry and set of valid beams: mounting @ pseudo-inverse, beams -> body.
        self._to_body: dict[tuple[BeamGeometry, tuple[bool, ...]], Rows] = {}
        #: The DVL frame's z axis in the body frame: a body velocity's heave is its dot product.
        self._dvl_z = tuple(self.mounting[:, 2].tolist())
        self._history: deque[Array] = deque(maxlen=HISTORY)
        self._last_time: datetime | None = None
        #: The last four- or three-beam ensemble's time: a repair's outage age runs from it.
        self._last_measured: datetime | None = None
        self._heave = HeaveMean()
        #: The last measured ensemble's heave and time (s), until the next ensemble begins.
        self._unfolded: tuple[float, float] | None = None

    @property
    def history(self) -> Array:
        return np.array(self._history, dtype=np.float64).reshape(-1, 4)

    @property
    def heave_m_s(self) -> float | None:
        """The slow mean of the measured heave before the last ensemble (a measured
        ensemble's own heave joins it when the next one begins): what a repair request
        carries, and what the shadow scorer's masked requests of the last ensemble carry."""
        return self._heave.value

    def reset(self) -> None:
        """Forget the history (an outage, a reconnect, a reload). The mean heave is kept: it is
        the vehicle's over the last minute, which a lost ensemble does not change, and after a
        long gap what is measured next takes over by its weight in time."""
        self._history.clear()
        self._last_time = None

    def save(self) -> SolverState:
        return SolverState(
            tuple(h.copy() for h in self._history),
            self._last_time,
            self._last_measured,
            replace(self._heave),
            self._unfolded,
        )

    def restore(self, state: SolverState) -> None:
        """Go back to a :meth:`save`: later ensembles are forgotten."""
        self._history = deque((h.copy() for h in state.history), maxlen=HISTORY)
        self._last_time = state.last_time
        self._last_measured = state.last_measured
        self._heave = replace(state.heave)
        self._unfolded = state.unfolded

    def geometry(self, ensemble: Ensemble) -> BeamGeometry | None:
        angle = self.config.beam_angle_deg or ensemble.fixed.beam_angle_deg
        if angle is None:
            return None
        convex = ensemble.fixed.convex if self.config.convex is None else self.config.convex
        return self._geometry(self.config.layout, angle, convex)

    def _geometry(self, layout: Layout, angle: float, convex: bool) -> BeamGeometry:
        """One geometry per (layout, angle, convexity): each keeps its pseudo-inverses."""
        key = (layout, angle, convex)
        if key not in self._geometries:
            self._geometries[key] = BeamGeometry.create(layout, angle, convex)
        return self._geometries[key]

    def begin(self, ensemble: Ensemble) -> BodyVelocity | PendingRepair | NoVelocity:
        """Solve what can be solved now; hand two-beam ensembles over for repair."""
        bt = ensemble.bottom_track
        if bt is None:
            return self._fail(NoVelocity.NO_BOTTOM_TRACK)
        if ensemble.fixed.coordinates is not CoordinateSystem.BEAM:
            return self._dvl_solution(ensemble, bt)
        geometry = self.geometry(ensemble)
        if geometry is None:
            return self._fail(NoVelocity.NO_BEAM_ANGLE)
        now = ensemble.variable.time
        interval_s: float | None = None  # since the previous ensemble, where the history holds
        if self._last_time is not None:
            gap = (now - self._last_time).total_seconds()
            if 0.0 < gap <= self.config.max_history_gap_s:
                interval_s = gap
            else:
                self._history.clear()
        self._last_time = now
        if self._unfolded is not None:
            self._heave.update(*self._unfolded)
            self._unfolded = None

        judged = bt.valid(CoordinateSystem.BEAM)
        beams = bt.values_m_s(judged)
        n_valid = sum(judged)
        if n_valid < 2:
            return self._fail(NoVelocity.TOO_FEW_BEAMS)
        if n_valid == 2:
            a, b = (i for i, ok in enumerate(judged) if not ok)
            last = self._last_measured  # the outage's age runs from it; none if not later
            age_s = None if last is None or now <= last else (now - last).total_seconds()
            request = RepairRequest(
                self.history, beams, (a, b), geometry, interval_s, self._heave.value, age_s
            )
            return PendingRepair(request, ensemble, geometry, judged)
        complete = beams if n_valid == 4 else geometry.complete_three_beam(beams)
        body = self._solved(
            ensemble,
            geometry,
            beams,
            (self.config.beam_sigma_m_s,) * 4,
            judged,
            complete=complete,
            stage=MEASURED if n_valid == 4 else THREE_BEAM,
            beam_sigma=self.config.beam_sigma_m_s,
        )
        self._unfolded = (sum(map(mul, self._dvl_z, body.velocity.tolist())), now.timestamp())
        self._last_measured = now
        return body

    def finish(
        self, pending: PendingRepair, beams: Array, stage: str, beam_sigma: float
    ) -> BodyVelocity:
        """Velocity from a repaired beam vector (estimated beams with ``beam_sigma``, never
        less than a measured beam's: an estimate is not surer than the measurement it
        stands in for)."""
        beam_sigma = max(beam_sigma, self.config.beam_sigma_m_s)
        missing = pending.request.missing
        sigma = [beam_sigma if i in missing else self.config.beam_sigma_m_s for i in range(4)]
        return self._solved(
            pending.ensemble,
            pending.geometry,
            beams,
            sigma,
            pending.judged,
            complete=beams,
            stage=stage,
            beam_sigma=beam_sigma,
        )

    def repair_failed(self) -> NoVelocity:
        """No stage answered in time. The history is kept: it is still the last
        complete beams, and the clock-gap check forgets it once it is too old, so
        one late frame does not cost the rest of the dropout."""
        return NoVelocity.REPAIR_FAILED

    def _fail(self, reason: NoVelocity) -> NoVelocity:
        self._history.clear()
        return reason

    def _solved(
        self,
        ensemble: Ensemble,
        geometry: BeamGeometry,
        beams: Array,
        sigma: Sequence[float],
        judged: tuple[bool, ...],
        *,
        complete: Array,
        stage: str,
        beam_sigma: float,
    ) -> BodyVelocity:
        """Least squares over the finite ``beams`` (each with error ``sigma``), in the body
        frame; keep history. ``judged``: the measured beams the bridge accepted."""
        values = beams.tolist()
        valid = tuple(map(math.isfinite, values))
        to_body = self._to_body.get((geometry, valid))
        if to_body is None:
            to_body = rows(self.mounting @ geometry.pseudo_inverse(valid))
            self._to_body[geometry, valid] = to_body
        used = [v for v, ok in zip(values, valid, strict=True) if ok]
        variance = [s * s for s, ok in zip(sigma, valid, strict=True) if ok]
        self._history.append(complete.copy())
        bt = ensemble.bottom_track
        assert bt is not None
        return BodyVelocity(
            ensemble_number=ensemble.variable.ensemble_number,
            time=ensemble.variable.time,
            velocity=np.array(mat_vec(to_body, used)),
            covariance=np.array(scaled_gram(to_body, variance)),
            beams=complete,
            stage=stage,
            n_valid=sum(judged),
            beam_sigma=beam_sigma,
            altitude_m=bottom_range(bt, judged),
            dvl_attitude=dvl_attitude(ensemble),
        )

    def _dvl_solution(self, ensemble: Ensemble, bt: BottomTrack) -> BodyVelocity | NoVelocity:
        """The DVL's own velocity from instrument, ship or earth coordinates."""
        self._history.clear()  # no beams: a later repair must not see stale ones
        self._last_time = None
        values = bt.recorded_m_s()
        # beams that saw the bottom: range, correlation and percent good are per beam
        seen = tuple(d and r > 0 for d, r in zip(bt.beams_detected(), bt.range_cm, strict=True))
        if not np.isfinite(values[:3]).all():
            n = sum(seen)
            if n == 2:
                return NoVelocity.TWO_BEAMS_TRANSFORMED
            return NoVelocity.TOO_FEW_BEAMS if n < 2 else NoVelocity.DVL_SOLUTION_BAD
        v = -values[:3]  # the bottom's velocity relative to the DVL -> the vehicle's
        beam_sigma, cov = self._dvl_covariance(ensemble, float(values[3]), seen)
        to_instrument = self._to_instrument(ensemble)
        velocity = self.mounting @ to_instrument.T @ v
        covariance = rotate_covariance(self.mounting, cov)
        dvl_ned = None
        if ensemble.fixed.coordinates is CoordinateSystem.EARTH:
            dvl_ned = (ENU_TO_NED @ v, rotate_covariance(ENU_TO_NED @ to_instrument, cov))
        return BodyVelocity(
            ensemble_number=ensemble.variable.ensemble_number,
            time=ensemble.variable.time,
            velocity=velocity,
            covariance=covariance,
            beams=np.full(4, np.nan),
            stage=DVL,
            n_valid=sum(seen),
            beam_sigma=beam_sigma,
            altitude_m=bottom_range(bt, seen),
            dvl_attitude=dvl_attitude(ensemble),
            dvl_ned=dvl_ned,
        )

    def _to_instrument(self, ensemble: Ensemble) -> Array:
        """TRDI's rotation from the instrument frame to the ensemble's coordinates.

        Ship: the heading alignment (EA), and the DVL's pitch and roll when it used
        tilts. Earth: the recorded heading plus EA, with the same tilts. An
        up-looking head has its roll turned by 180 degrees, as TRDI does.
        """
        fixed, var = ensemble.fixed, ensemble.variable
        coords = fixed.coordinates
        if coords is CoordinateSystem.INSTRUMENT:
            return np.eye(3)
        pitch = roll = 0.0
        if fixed.tilts_used:
            pitch, roll = var.pitch_deg, var.roll_deg + (180.0 if fixed.up_looking else 0.0)
        heading = fixed.heading_alignment_cdeg / 100.0
        if coords is CoordinateSystem.EARTH:
            heading += var.heading_deg
        return rdi_earth_rotation(heading, pitch, roll)

    def _dvl_covariance(
        self, ensemble: Ensemble, error_m_s: float, seen: tuple[bool, ...]
    ) -> tuple[float, Array]:
        """(beam sigma, instrument-frame covariance) of the DVL's solution.

        TRDI scales the error velocity to the variance of a horizontal component,
        sigma_beam^2 / (2 sin^2 theta), so one ensemble's error velocity gives the
        beam noise |e| sqrt(2) sin theta; it is never taken below the configured
        sigma (one sample near zero proves nothing), and the configured sigma stands
        alone when the error velocity is bad (a 3-beam solution). With exactly three
        beams ``seen``, the covariance is that of the 3-beam solution over them.
        """
        sigma = self.config.beam_sigma_m_s
        angle = self.config.beam_angle_deg or ensemble.fixed.beam_angle_deg
        if angle is None:
            angle = DEFAULT_TRANSFORMED_BEAM_ANGLE_DEG
        if math.isfinite(error_m_s):
            sigma = max(sigma, abs(error_m_s) * math.sqrt(2.0) * math.sin(math.radians(angle)))
        convex = ensemble.fixed.convex if self.config.convex is None else self.config.convex
        geometry = self._geometry("janus", angle, convex)
        used = np.array(seen) if sum(seen) == 3 else None
        return sigma, geometry.covariance(np.full(4, sigma), used)


def bottom_range(bt: BottomTrack, use: tuple[bool, ...]) -> float | None:
    """Mean bottom-track range over the ``use`` beams that detected the bottom."""
    ranges = [r for r, ok in zip(bt.range_cm, use, strict=True) if ok and r]
    return sum(ranges) / len(ranges) / 100.0 if ranges else None


def to_ned(body: BodyVelocity, attitude: Attitude, usec: int) -> VelocityEstimate:
    """Rotate a body velocity and its covariance to NED with the vehicle attitude.

    A velocity the DVL resolved in earth coordinates is already NED: it goes out
    as the DVL gave it, with the DVL's own attitude recorded as the one used.
    """
    if body.dvl_ned is not None:
        velocity, covariance = body.dvl_ned
        return VelocityEstimate(usec, body, velocity, covariance, body.dvl_attitude)
    rotation = attitude.rows()
    return VelocityEstimate(
        usec=usec,
        body=body,
        velocity_ned=np.array(mat_vec(rotation, body.velocity.tolist())),
        covariance_ned=np.array(congruence(rotation, body.covariance.tolist())),
        attitude=attitude,
    )


@dataclass(frozen=True)
class ClockState:
    """What :meth:`MeasurementClock.save` keeps."""

    deltas: tuple[int, ...]
    last_rtc_us: int | None
    last_usec: int


class MeasurementClock:
    """Maps the DVL's RTC to the vehicle clock (microseconds).

    The offset is the minimum of ``arrival - rtc`` over the last
    :data:`CLOCK_WINDOW` ensembles: transmission and decoding only ever add
    delay, so the minimum is the best estimate of the clock offset, and a
    mapped time is never later than the ensemble's arrival. The window lets
    the offset follow drift between the two clocks. An RTC that steps back,
    or forward by more than :data:`MAX_RTC_STEP_S`, is a discontinuity: the
    window restarts. Mapped times are kept strictly increasing.
    """

    def __init__(self) -> None:
        self._deltas: deque[int] = deque(maxlen=CLOCK_WINDOW)
        self._last_rtc_us: int | None = None
        self._last_usec = 0

    def reset(self) -> None:
        self._deltas.clear()
        self._last_rtc_us = None

    def save(self) -> ClockState:
        return ClockState(tuple(self._deltas), self._last_rtc_us, self._last_usec)

    def restore(self, state: ClockState) -> None:
        """Go back to a :meth:`save`: later ensembles are forgotten."""
        self._deltas = deque(state.deltas, maxlen=CLOCK_WINDOW)
        self._last_rtc_us, self._last_usec = state.last_rtc_us, state.last_usec

    def map(self, rtc: datetime, arrival_us: int) -> tuple[int, bool]:
        """(vehicle-clock time of the measurement, whether the RTC was discontinuous)."""
        rtc_us = round(rtc.timestamp() * 1e6)
        jump = self._last_rtc_us is not None and not (
            0 < rtc_us - self._last_rtc_us <= MAX_RTC_STEP_S * 1e6
        )
        if jump:
            self._deltas.clear()
        self._last_rtc_us = rtc_us
        self._deltas.append(arrival_us - rtc_us)
        usec = max(rtc_us + min(self._deltas), self._last_usec + 1)
        self._last_usec = usec
        return usec, jump
