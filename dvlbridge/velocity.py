"""From a bottom-track ensemble to a NED velocity estimate with its covariance (pure).

Per ensemble, by the number of valid beams:

* 4 or 3: least squares over the valid beams (with 3, RDI's 3-beam
  solution; the completed fourth beam keeps the history whole);
* 2: a :class:`~dvlbridge.repair.base.RepairRequest` for the repair chain,
  whose answer :meth:`VelocitySolver.finish` turns into a velocity;
* fewer: no velocity at all. Nothing is ever held or zeroed.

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
from dataclasses import dataclass
from datetime import datetime

import numpy as np

from dvlbridge.config import DvlConfig
from dvlbridge.frames import BottomTrack, CoordinateSystem, Ensemble
from dvlbridge.geometry import Array, BeamGeometry, rotation_rpy, rotation_rpy_deg
from dvlbridge.repair.base import HISTORY, RepairRequest

#: RTC steps (s) that count as a clock discontinuity rather than a late ensemble.
MAX_RTC_STEP_S = 10.0
#: Arrival-minus-RTC samples whose minimum gives the clock offset.
CLOCK_WINDOW = 32

MEASURED = "measured"
THREE_BEAM = "three_beam"


class NoVelocity(enum.Enum):
    """Why an ensemble produced no velocity (each is counted by the daemon)."""

    NO_BOTTOM_TRACK = "no_bottom_track"
    TOO_FEW_BEAMS = "too_few_beams"
    NO_BEAM_ANGLE = "no_beam_angle"
    NOT_BEAM_COORDINATES = "not_beam_coordinates"
    REPAIR_FAILED = "repair_failed"


@dataclass(frozen=True)
class Attitude:
    """Vehicle attitude (radians, body -> NED, Z-Y-X) and where it came from."""

    roll: float
    pitch: float
    yaw: float
    source: str

    def matrix(self) -> Array:
        return rotation_rpy(self.roll, self.pitch, self.yaw)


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
    beams: Array  # (4,) complete beam vector that produced it
    stage: str  # MEASURED, THREE_BEAM or the repair stage's name
    n_valid: int
    beam_sigma: float  # 1-sigma of the estimated beams (the measured one when none)
    altitude_m: float | None  # mean valid bottom-track range
    dvl_attitude: Attitude


@dataclass(frozen=True, eq=False)
class PendingRepair:
    """Two beams are missing: ``request`` goes to the repair chain."""

    request: RepairRequest
    ensemble: Ensemble
    geometry: BeamGeometry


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


def ls_covariance(matrix: Array, valid: Array, beam_sigma: Array) -> Array:
    """Covariance of the least-squares velocity over the ``valid`` beams (independent errors)."""
    pinv = np.linalg.pinv(matrix[valid])
    out: Array = pinv @ np.diag(np.square(beam_sigma[valid])) @ pinv.T
    return out


def rotate_covariance(rotation: Array, covariance: Array) -> Array:
    out: Array = rotation @ covariance @ rotation.T
    return out


class VelocitySolver:
    """Stateful (the beam history) but pure: ensembles in, velocities or reasons out."""

    def __init__(self, config: DvlConfig) -> None:
        self.config = config
        self.mounting = rotation_rpy_deg(
            config.mounting_roll_deg, config.mounting_pitch_deg, config.mounting_yaw_deg
        )
        self._geometries: dict[tuple[float, bool], BeamGeometry] = {}
        self._history: deque[Array] = deque(maxlen=HISTORY)
        self._last_time: datetime | None = None

    @property
    def history(self) -> Array:
        return np.array(self._history, dtype=np.float64).reshape(-1, 4)

    def reset(self) -> None:
        """Forget the history (an outage, a reconnect, a reload)."""
        self._history.clear()
        self._last_time = None

    def geometry(self, ensemble: Ensemble) -> BeamGeometry | None:
        angle = self.config.beam_angle_deg or ensemble.fixed.beam_angle_deg
        if angle is None:
            return None
        convex = ensemble.fixed.convex if self.config.convex is None else self.config.convex
        key = (angle, convex)
        if key not in self._geometries:
            self._geometries[key] = BeamGeometry.create(self.config.layout, angle, convex)
        return self._geometries[key]

    def begin(self, ensemble: Ensemble) -> BodyVelocity | PendingRepair | NoVelocity:
        """Solve what can be solved now; hand two-beam ensembles over for repair."""
        bt = ensemble.bottom_track
        if bt is None:
            return self._fail(NoVelocity.NO_BOTTOM_TRACK)
        if ensemble.fixed.coordinates is not CoordinateSystem.BEAM:
            return self._fail(NoVelocity.NOT_BEAM_COORDINATES)
        geometry = self.geometry(ensemble)
        if geometry is None:
            return self._fail(NoVelocity.NO_BEAM_ANGLE)
        now = ensemble.variable.time
        if self._last_time is not None:
            gap = (now - self._last_time).total_seconds()
            if not 0.0 < gap <= self.config.max_history_gap_s:
                self._history.clear()
        self._last_time = now

        beams = bt.velocity_m_s()
        valid = np.isfinite(beams)
        n_valid = int(valid.sum())
        if n_valid < 2:
            return self._fail(NoVelocity.TOO_FEW_BEAMS)
        if n_valid == 2:
            a, b = (int(i) for i in np.flatnonzero(~valid))
            request = RepairRequest(self.history, beams, (a, b), geometry)
            return PendingRepair(request, ensemble, geometry)
        complete = beams if n_valid == 4 else geometry.complete_three_beam(beams)
        return self._solved(
            ensemble,
            geometry,
            beams,
            np.full(4, self.config.beam_sigma_m_s),
            complete=complete,
            stage=MEASURED if n_valid == 4 else THREE_BEAM,
            beam_sigma=self.config.beam_sigma_m_s,
        )

    def finish(
        self, pending: PendingRepair, beams: Array, stage: str, beam_sigma: float
    ) -> BodyVelocity:
        """Velocity from a repaired beam vector (estimated beams with ``beam_sigma``)."""
        sigma = np.full(4, self.config.beam_sigma_m_s)
        sigma[list(pending.request.missing)] = beam_sigma
        return self._solved(
            pending.ensemble,
            pending.geometry,
            beams,
            sigma,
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
        sigma: Array,
        *,
        complete: Array,
        stage: str,
        beam_sigma: float,
    ) -> BodyVelocity:
        """Least squares over the finite ``beams`` (each with error ``sigma``); keep history."""
        valid = np.isfinite(beams)
        velocity = geometry.least_squares(beams)
        covariance = ls_covariance(geometry.matrix, valid, sigma)
        self._history.append(complete.copy())
        bt = ensemble.bottom_track
        assert bt is not None
        return BodyVelocity(
            ensemble_number=ensemble.variable.ensemble_number,
            time=ensemble.variable.time,
            velocity=self.mounting @ velocity,
            covariance=rotate_covariance(self.mounting, covariance),
            beams=complete,
            stage=stage,
            n_valid=bt.n_valid,
            beam_sigma=beam_sigma,
            altitude_m=bottom_range(bt),
            dvl_attitude=dvl_attitude(ensemble),
        )


def bottom_range(bt: BottomTrack) -> float | None:
    """Mean range (m) of the beams with both a range and a velocity; None without one."""
    ranges = bt.range_m()
    ranges = ranges[np.isfinite(ranges) & np.isfinite(bt.velocity_m_s())]
    return float(ranges.mean()) if ranges.size else None


def to_ned(body: BodyVelocity, attitude: Attitude, usec: int) -> VelocityEstimate:
    """Rotate a body velocity and its covariance to NED with the vehicle attitude."""
    rotation = attitude.matrix()
    return VelocityEstimate(
        usec=usec,
        body=body,
        velocity_ned=rotation @ body.velocity,
        covariance_ned=rotate_covariance(rotation, body.covariance),
        attitude=attitude,
    )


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
