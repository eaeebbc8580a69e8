"""Beam data for training and evaluating the repair stages (numpy only).

Beams are synthesised from the Snapir velocity recordings with the paper's
error model (:class:`~dvlbridge.snapir.BeamModel`) through the paper's beam
matrix. A *window* at time k is the N beam vectors before k (the history)
and the beam vector at k (the one that loses two beams).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from dvlbridge.geometry import BeamGeometry
from dvlbridge.repair.base import HISTORY, Array
from dvlbridge.snapir import BeamModel, load_trajectory

#: The last fifth of every training trajectory is held out to choose settings and measure
#: beam_sigma: every recording (calm or agitated) is represented in validation.
VALIDATION_FRACTION = 0.2


@dataclass(frozen=True, eq=False)
class Recording:
    """One trajectory's true velocity (T, 3) and its synthesised beams (T, 4)."""

    number: int
    velocity: Array
    beams: Array


def recording(
    number: int, velocity: Array, geometry: BeamGeometry, model: BeamModel, seed: int
) -> Recording:
    """Synthesise the beams of one recording; the noise stream depends on (seed, number)."""
    rng = np.random.default_rng([seed, number])
    return Recording(number, velocity, model.synthesize(geometry.matrix, velocity, rng))


def snapir_recordings(
    numbers: Iterable[int],
    geometry: BeamGeometry,
    model: BeamModel,
    seed: int,
    turn: Array | None = None,
) -> list[Recording]:
    """The trajectories' recordings; with ``turn``, as a DVL mounted turned by it would have
    measured them (each velocity taken into its frame before the beams are synthesised)."""
    out = []
    for n in numbers:
        velocity = load_trajectory(n).velocity
        out.append(
            recording(n, velocity if turn is None else velocity @ turn, geometry, model, seed)
        )
    return out


def split(rec: Recording, fraction: float = VALIDATION_FRACTION) -> tuple[Recording, Recording]:
    """(first part, last ``fraction``) of a recording, for training and validation."""
    cut = round(len(rec.beams) * (1.0 - fraction))
    return (
        Recording(rec.number, rec.velocity[:cut], rec.beams[:cut]),
        Recording(rec.number, rec.velocity[cut:], rec.beams[cut:]),
    )


@dataclass(frozen=True, eq=False)
class Windows:
    """Paper-protocol windows: complete history (K, N, 4), current beams (K, 4), truth (K, 3)."""

    history: Array
    current: Array
    velocity: Array

    def __len__(self) -> int:
        return len(self.current)


def windows(recordings: Iterable[Recording], n: int = HISTORY) -> Windows:
    hist, cur, vel = [], [], []
    for rec in recordings:
        k = np.arange(n, len(rec.beams))
        hist.append(np.stack([rec.beams[k - n + j] for j in range(n)], axis=1))
        cur.append(rec.beams[k])
        vel.append(rec.velocity[k])
    return Windows(np.concatenate(hist), np.concatenate(cur), np.concatenate(vel))


def resample(velocity: Array, interval_s: float, source_interval_s: float = 1.0) -> Array:
    """The recording as sampled every ``interval_s`` seconds (linear interpolation of each
    component; the source is sampled every ``source_interval_s``)."""
    if interval_s <= 0 or source_interval_s <= 0:
        raise ValueError(f"intervals must be positive, got {interval_s}, {source_interval_s}")
    source = np.arange(len(velocity)) * source_interval_s
    times = np.arange(0.0, source[-1] + 1e-9, interval_s)
    return np.stack([np.interp(times, source, velocity[:, i]) for i in range(3)], axis=1)


#: Sampling intervals (s) of the scored variants of each held-out recording.
INTERVALS = (1.0, 0.5, 2.0)


def variants(
    rec: Recording,
    geometry: BeamGeometry,
    model: BeamModel,
    seed: int,
    intervals: Sequence[float] = INTERVALS,
) -> dict[str, Recording]:
    """The recording as recorded and resampled at each of ``intervals`` (s), keyed "1s",
    "0.5s" etc."""
    out = {}
    for interval in intervals:
        if interval == 1.0:
            out["1s"] = rec
            continue
        velocity = resample(rec.velocity, interval)
        rng = np.random.default_rng([seed, rec.number, round(interval * 10)])
        beams = model.synthesize(geometry.matrix, velocity, rng)
        out[f"{interval:g}s"] = Recording(rec.number, velocity, beams)
    return out


def rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> Array:
    """The rotation by yaw about z, then pitch about y, then roll about x (degrees)."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    rz = np.array([[np.cos(y), -np.sin(y), 0.0], [np.sin(y), np.cos(y), 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[np.cos(p), 0.0, np.sin(p)], [0.0, 1.0, 0.0], [-np.sin(p), 0.0, np.cos(p)]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(r), -np.sin(r)], [0.0, np.sin(r), np.cos(r)]])
    out: Array = rz @ ry @ rx
    return out


@dataclass(frozen=True)
class Augmentation:
    """What differs between vehicles, drawn afresh for every copy of a recording.

    Sampling interval (s, uniform), speed scale (uniform), mounting heading
    (deg, uniform within +-), mounting roll and pitch (deg, uniform within +-; none by default),
    beam noise std (m/s, log-uniform). The recordings are sampled every second.
    """

    interval_s: tuple[float, float] = (0.5, 2.0)
    speed_scale: tuple[float, float] = (0.5, 1.5)
    heading_deg: float = 180.0
    #: Off by default: on validation, tilted copies taught the outage network to distrust the
    #: heave prior (30 s outages 0.219 m/s with 3 deg against 0.197 without, 80/20 split).
    tilt_deg: float = 0.0
    noise_std: tuple[float, float] = (0.0005, 0.005)

    def apply(
        self,
        rec: Recording,
        geometry: BeamGeometry,
        model: BeamModel,
        rng: np.random.Generator,
    ) -> Recording:
        """A variant of ``rec`` (its velocity; the beams are synthesised anew)."""
        velocity = resample(rec.velocity, float(rng.uniform(*self.interval_s)))
        turn = rotation(
            float(rng.uniform(-self.heading_deg, self.heading_deg)),
            float(rng.uniform(-self.tilt_deg, self.tilt_deg)),
            float(rng.uniform(-self.tilt_deg, self.tilt_deg)),
        )
        velocity = float(rng.uniform(*self.speed_scale)) * velocity @ turn.T
        low, high = np.log(self.noise_std)
        noisy = BeamModel(model.scale, model.bias, float(np.exp(rng.uniform(low, high))))
        return Recording(rec.number, velocity, noisy.synthesize(geometry.matrix, velocity, rng))


@dataclass(frozen=True, eq=False)
class Sequences:
    """Stretches of ``n + steps`` consecutive samples: beams (K, n + steps, 4), truth (K, ., 3),
    and the RMS change of the true velocity per sample over each stretch's recording (K,),
    m/s: how agitated it is."""

    beams: Array
    velocity: Array
    agitation: Array

    def __len__(self) -> int:
        return len(self.beams)

    def rows(self, index: npt.NDArray[np.int64]) -> Sequences:
        return Sequences(self.beams[index], self.velocity[index], self.agitation[index])


def sequences(recordings: Iterable[Recording], length: int, stride: int = 1) -> Sequences:
    """Every stretch of ``length`` samples starting at multiples of ``stride``."""
    beams, vel, agitation = [], [], []
    for rec in recordings:
        starts = np.arange(0, len(rec.beams) - length + 1, stride)
        index = starts[:, None] + np.arange(length)[None, :]
        beams.append(rec.beams[index])
        vel.append(rec.velocity[index])
        steps = np.sum(np.square(np.diff(rec.velocity, axis=0)), axis=1)
        agitation.append(np.full(len(starts), np.sqrt(np.mean(steps)) if len(steps) else 0.0))
    return Sequences(np.concatenate(beams), np.concatenate(vel), np.concatenate(agitation))
