"""Beam data for training and evaluating the repair stages (numpy only).

Beams are synthesised from the Snapir velocity recordings with the paper's
error model (:class:`~dvlbridge.snapir.BeamModel`) through the paper's beam
matrix. A *window* at time k is the N beam vectors before k (the history)
and the beam vector at k (the one that loses two beams).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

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
    numbers: Iterable[int], geometry: BeamGeometry, model: BeamModel, seed: int
) -> list[Recording]:
    return [recording(n, load_trajectory(n).velocity, geometry, model, seed) for n in numbers]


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
