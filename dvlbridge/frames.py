"""Frozen dataclasses for decoded PD0 ensembles.

Fields hold the values as PD0 carries them (integers in the instrument's
units) so that ``decode(encode(e)) == e`` holds exactly; properties convert to
SI units. Constructors validate ranges, so an :class:`Ensemble` that exists can
always be encoded.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

# PD0 marks a bad velocity with the most negative int16.
BAD_VELOCITY = -32768
N_BEAMS = 4

#: Frequency codes of the system-configuration LSB, bits 0-2 (kHz).
FREQUENCY_KHZ = {0: 75, 1: 150, 2: 300, 3: 600, 4: 1200, 5: 2400}
#: Beam-angle codes of the system-configuration MSB, bits 0-1 (degrees); 3 = "other".
BEAM_ANGLE_CODE_DEG = {0: 15.0, 1: 20.0, 2: 30.0}


class CoordinateSystem(enum.Enum):
    """The coordinate transform of the EX command (fixed leader byte 25, bits 3-4)."""

    BEAM = 0
    INSTRUMENT = 1
    SHIP = 2
    EARTH = 3


def _check_range(name: str, value: int, lo: int, hi: int) -> None:
    if not lo <= value <= hi:
        raise ValueError(f"{name}={value} outside [{lo}, {hi}]")


def _check_beams(name: str, values: tuple[int, ...], lo: int, hi: int) -> None:
    if len(values) != N_BEAMS:
        raise ValueError(f"{name} needs {N_BEAMS} values, got {len(values)}")
    if min(values) < lo or max(values) > hi:
        raise ValueError(f"{name}={values} outside [{lo}, {hi}]")


@dataclass(frozen=True, slots=True)
class FixedLeader:
    """Fixed leader (id 0x0000): the instrument's configuration."""

    firmware_version: int = 51
    firmware_revision: int = 0
    system_config: int = 0x4000 | 0x0100 | 0x0008 | 0x0003  # 4-beam Janus, 20 deg, convex, 600 kHz
    n_beams: int = N_BEAMS
    n_cells: int = 1
    pings_per_ensemble: int = 1
    cell_length_cm: int = 100
    coord_transform: int = 0x00  # beam coordinates, no tilts, no 3-beam solutions
    heading_alignment_cdeg: int = 0
    heading_bias_cdeg: int = 0
    serial_number: int = 0
    beam_angle_byte: int = 0

    def __post_init__(self) -> None:
        _check_range("firmware_version", self.firmware_version, 0, 255)
        _check_range("firmware_revision", self.firmware_revision, 0, 255)
        _check_range("system_config", self.system_config, 0, 0xFFFF)
        _check_range("n_beams", self.n_beams, 1, 255)
        _check_range("n_cells", self.n_cells, 0, 255)
        _check_range("pings_per_ensemble", self.pings_per_ensemble, 0, 0xFFFF)
        _check_range("cell_length_cm", self.cell_length_cm, 0, 0xFFFF)
        _check_range("coord_transform", self.coord_transform, 0, 255)
        _check_range("heading_alignment_cdeg", self.heading_alignment_cdeg, -32768, 32767)
        _check_range("heading_bias_cdeg", self.heading_bias_cdeg, -32768, 32767)
        _check_range("serial_number", self.serial_number, 0, 0xFFFFFFFF)
        _check_range("beam_angle_byte", self.beam_angle_byte, 0, 255)

    @property
    def frequency_khz(self) -> int | None:
        return FREQUENCY_KHZ.get(self.system_config & 0x07)

    @property
    def convex(self) -> bool:
        return bool(self.system_config & 0x08)

    @property
    def up_looking(self) -> bool:
        return bool(self.system_config & 0x80)

    @property
    def beam_angle_deg(self) -> float | None:
        """Beam angle from byte 58, or from the system-configuration bits when it is 0.

        Some firmware (Ocean Surveyor through VmDas) writes 0 in byte 58.
        ``None`` when neither says (bits = "other" and byte 58 = 0).
        """
        if self.beam_angle_byte:
            return float(self.beam_angle_byte)
        return BEAM_ANGLE_CODE_DEG.get((self.system_config >> 8) & 0x03)

    @property
    def coordinates(self) -> CoordinateSystem:
        return CoordinateSystem((self.coord_transform >> 3) & 0x03)

    @property
    def tilts_used(self) -> bool:
        return bool(self.coord_transform & 0x04)

    @property
    def three_beam_allowed(self) -> bool:
        return bool(self.coord_transform & 0x02)


@dataclass(frozen=True, slots=True)
class VariableLeader:
    """Variable leader (id 0x0080): per-ensemble time and attitude."""

    ensemble_number: int
    time: datetime
    speed_of_sound_m_s: int = 1500
    depth_dm: int = 0
    heading_cdeg: int = 0
    pitch_cdeg: int = 0
    roll_cdeg: int = 0
    salinity_ppt: int = 35
    temperature_cdeg_c: int = 0

    def __post_init__(self) -> None:
        # ensemble number: 16 low bits + 1 high byte
        _check_range("ensemble_number", self.ensemble_number, 0, 0xFFFFFF)
        if self.time.tzinfo is None or self.time.utcoffset() != UTC.utcoffset(None):
            raise ValueError("time must be timezone-aware UTC")
        if self.time.microsecond % 10_000:
            raise ValueError("PD0 time resolution is 1/100 s")
        _check_range("speed_of_sound_m_s", self.speed_of_sound_m_s, 0, 0xFFFF)
        _check_range("depth_dm", self.depth_dm, 0, 0xFFFF)
        _check_range("heading_cdeg", self.heading_cdeg, 0, 0xFFFF)
        _check_range("pitch_cdeg", self.pitch_cdeg, -32768, 32767)
        _check_range("roll_cdeg", self.roll_cdeg, -32768, 32767)
        _check_range("salinity_ppt", self.salinity_ppt, 0, 0xFFFF)
        _check_range("temperature_cdeg_c", self.temperature_cdeg_c, -32768, 32767)

    @property
    def heading_deg(self) -> float:
        return self.heading_cdeg / 100.0

    @property
    def pitch_deg(self) -> float:
        return self.pitch_cdeg / 100.0

    @property
    def roll_deg(self) -> float:
        return self.roll_cdeg / 100.0

    @property
    def depth_m(self) -> float:
        return self.depth_dm / 10.0

    @property
    def temperature_c(self) -> float:
        return self.temperature_cdeg_c / 100.0


#: Transformed-data percent good partitions one set of pings (3-beam solutions, rejected, more
#: than one beam bad, 4-beam solutions), so its four fields sum to at most this; per-beam
#: percent good of an ensemble with two or more good beams sums to more.
TRANSFORMED_PERCENT_GOOD_SUM = 100


@dataclass(frozen=True, slots=True)
class BottomTrack:
    """Bottom track (id 0x0600), in PD0 units, as recorded.

    In beam coordinates ``velocity_mm_s`` holds the four beams, positive when the
    bottom moves toward the transducer (i.e. when the vehicle moves along the beam's
    outward direction). In instrument, ship or earth coordinates it holds the DVL's
    own solution as components X, Y, Z and error velocity, of the bottom relative to
    the instrument. Range, correlation, amplitude and percent good are per beam in
    every coordinate system, except that transformed data's percent good follows
    the transformed-data pattern. :data:`BAD_VELOCITY` marks a bad value.
    ``correlation_min`` is the instrument's correlation threshold (BC, byte 6).
    """

    velocity_mm_s: tuple[int, ...]
    range_cm: tuple[int, ...]
    correlation: tuple[int, ...] = (255,) * N_BEAMS
    eval_amplitude: tuple[int, ...] = (200,) * N_BEAMS
    percent_good: tuple[int, ...] = (100,) * N_BEAMS
    pings_per_ensemble: int = 1
    correlation_min: int = 0

    def __post_init__(self) -> None:
        _check_beams("velocity_mm_s", self.velocity_mm_s, -32768, 32767)
        _check_beams("range_cm", self.range_cm, 0, 0xFFFFFF)
        _check_beams("correlation", self.correlation, 0, 255)
        _check_beams("eval_amplitude", self.eval_amplitude, 0, 255)
        _check_beams("percent_good", self.percent_good, 0, 255)
        _check_range("pings_per_ensemble", self.pings_per_ensemble, 0, 0xFFFF)
        _check_range("correlation_min", self.correlation_min, 0, 255)

    @classmethod
    def from_si(
        cls,
        velocity_m_s: np.ndarray | tuple[float, ...],
        range_m: np.ndarray | tuple[float, ...],
        **kwargs: object,
    ) -> BottomTrack:
        """Build from m/s and m; a NaN velocity becomes a missing beam (bad, 0 % good).

        A NaN range becomes 0 cm, PD0's "no detection" (the inverse of :meth:`range_m`).
        """
        vel: list[int] = []
        good: list[int] = []
        for v in velocity_m_s:
            if math.isfinite(v):
                mm = round(float(v) * 1000.0)
                if not -32767 <= mm <= 32767:
                    raise ValueError(f"beam velocity {v} m/s does not fit PD0's int16 mm/s")
                vel.append(mm)
                good.append(100)
            else:
                vel.append(BAD_VELOCITY)
                good.append(0)
        ranges = tuple(max(0, round(float(r) * 100.0)) if math.isfinite(r) else 0 for r in range_m)
        kwargs.setdefault("percent_good", tuple(good))
        return cls(velocity_mm_s=tuple(vel), range_cm=ranges, **kwargs)  # type: ignore[arg-type]

    def recorded_m_s(self) -> np.ndarray:
        """The four values in m/s as recorded, NaN only for :data:`BAD_VELOCITY`."""
        return self.values_m_s(tuple(v != BAD_VELOCITY for v in self.velocity_mm_s))

    def valid(self, coordinates: CoordinateSystem) -> tuple[bool, ...]:
        """The bridge's judgement of each of the four values (see docs/coordinates.md).

        Every coordinate system: the sentinel marks a bad value. Transformed data
        (components X, Y, Z, error) has nothing else to judge by: range, correlation
        and percent good belong to beams, not to components. Beam coordinates also
        judge each beam by its correlation against the instrument's threshold (when
        the block carries one, i.e. BC > 0), and by its percent good
        when that is per beam (sum above :data:`TRANSFORMED_PERCENT_GOOD_SUM`).
        """
        recorded = tuple(v != BAD_VELOCITY for v in self.velocity_mm_s)
        if coordinates is not CoordinateSystem.BEAM:
            return recorded
        return tuple(ok and beam for ok, beam in zip(recorded, self.beams_detected(), strict=True))

    def beams_detected(self) -> tuple[bool, ...]:
        """Per beam: correlation and percent good do not rule the beam out.

        Meaningful in every coordinate system (these fields are per beam); in
        transformed data it says how many beams the DVL's solution could have used.
        """
        judge_corr = self.correlation_min > 0
        judge_pg = sum(self.percent_good) > TRANSFORMED_PERCENT_GOOD_SUM
        return tuple(
            not (judge_corr and c < self.correlation_min) and not (judge_pg and pg == 0)
            for c, pg in zip(self.correlation, self.percent_good, strict=True)
        )

    def velocity_m_s(self, coordinates: CoordinateSystem = CoordinateSystem.BEAM) -> np.ndarray:
        """The four values in m/s, NaN where :meth:`valid` rejects them."""
        return self.values_m_s(self.valid(coordinates))

    def values_m_s(self, use: tuple[bool, ...]) -> np.ndarray:
        """The four values in m/s, NaN where ``use`` is False."""
        # four values: plain Python, then one array, costs a fraction of numpy's masking
        pairs = zip(self.velocity_mm_s, use, strict=True)
        values = [v / 1000.0 if ok else math.nan for v, ok in pairs]
        return np.array(values, dtype=np.float64)

    def range_m(self) -> np.ndarray:
        """Beam ranges in m, NaN where there is no detection."""
        return np.array([r / 100.0 if r else math.nan for r in self.range_cm], dtype=np.float64)


@dataclass(frozen=True, slots=True)
class VelocityProfile:
    """Water-profile velocity (id 0x0100), kept as PD0 carries it.

    ``data`` holds int16 little-endian mm/s, cell-major (cell 1 beams 1-4,
    cell 2 ...). The bridge navigates on bottom track, so the profile stays
    undecoded until someone asks (:meth:`mm_s`): decoding 80 cells of 4 beams
    into Python ints would triple the decoder's cost per ensemble.
    """

    data: bytes
    n_beams: int = N_BEAMS

    def __post_init__(self) -> None:
        if self.n_beams < 1 or len(self.data) % (2 * self.n_beams):
            raise ValueError(f"{len(self.data)} bytes do not fill cells of {self.n_beams} beams")

    @classmethod
    def from_mm_s(cls, values: np.ndarray | list[list[int]]) -> VelocityProfile:
        """Build from a (cells, beams) array of int mm/s (:data:`BAD_VELOCITY` = bad)."""
        array = np.asarray(values)
        if array.ndim != 2:
            raise ValueError("velocity profile needs a (cells, beams) array")
        if array.size and (array.min() < -32768 or array.max() > 32767):
            raise ValueError("velocity outside int16")
        return cls(array.astype("<i2").tobytes(), array.shape[1])

    @property
    def n_cells(self) -> int:
        return len(self.data) // (2 * self.n_beams)

    def mm_s(self) -> np.ndarray:
        """The profile as a (cells, beams) int16 array."""
        return np.frombuffer(self.data, dtype="<i2").reshape(self.n_cells, self.n_beams)


@dataclass(frozen=True, slots=True)
class RawBlock:
    """A data block kept as bytes: a type dvlbridge does not decode, kept for re-encoding."""

    block_id: int
    payload: bytes  # without the 2-byte id

    def __post_init__(self) -> None:
        _check_range("block_id", self.block_id, 0, 0xFFFF)


@dataclass(frozen=True, slots=True)
class Ensemble:
    """One decoded PD0 ensemble."""

    fixed: FixedLeader
    variable: VariableLeader
    bottom_track: BottomTrack | None = None
    velocity: VelocityProfile | None = None
    other_blocks: tuple[RawBlock, ...] = field(default=())

    def __post_init__(self) -> None:
        v = self.velocity
        if v is not None and (v.n_beams, v.n_cells) != (self.fixed.n_beams, self.fixed.n_cells):
            raise ValueError("velocity profile shape differs from the fixed leader")

    @property
    def bt_valid(self) -> tuple[bool, ...]:
        """The bridge's judgement of the four bottom-track values (all False without one)."""
        if self.bottom_track is None:
            return (False,) * N_BEAMS
        return self.bottom_track.valid(self.fixed.coordinates)
