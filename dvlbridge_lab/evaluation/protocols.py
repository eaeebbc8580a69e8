"""Evaluation protocols for the repair stages (numpy; used by ``dvlbridge eval`` and training).

* **paper**: at every time k >= N the N past beam vectors are complete
  (as measured) and the current one misses a pair.
* **outage**: the pair stays missing for ``duration`` consecutive samples;
  the history then holds the stage's own repaired values, as in the daemon.
  Outages are separated by N complete samples, which refill the history.

The repaired beams are turned into a velocity by least squares (paper
eq. 5) and compared with the recording's true velocity.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dvlbridge.geometry import BeamGeometry
from dvlbridge.repair.base import HISTORY, PAIRS, Array, Estimator, RepairRequest, pair_label
from dvlbridge_lab.evaluation.metrics import Metrics, mean_metrics, velocity_metrics
from dvlbridge_lab.training.dataset import Recording

OUTAGE_DURATIONS = (1, 5, 10, 30)


@dataclass(frozen=True, eq=False)
class Repairs:
    """Repaired and true velocities (K, 3) and the errors of the estimated beams (K, 2)."""

    velocity: Array
    truth: Array
    beam_error: Array

    def metrics(self) -> Metrics:
        return velocity_metrics(self.velocity, self.truth)

    @classmethod
    def concatenate(cls, parts: Sequence[Repairs]) -> Repairs:
        return cls(
            np.concatenate([p.velocity for p in parts]),
            np.concatenate([p.truth for p in parts]),
            np.concatenate([p.beam_error for p in parts]),
        )


def _repair(
    stage: Estimator, geometry: BeamGeometry, history: Array, beams: Array, pair: tuple[int, int]
) -> Array:
    partial = beams.copy()
    partial[list(pair)] = np.nan
    out = stage.estimate(RepairRequest(history=history, beams=partial, missing=pair))
    out[[i for i in range(4) if i not in pair]] = beams[[i for i in range(4) if i not in pair]]
    return out


def _collect(rows: list[tuple[Array, Array, Array]]) -> Repairs:
    v, t, e = zip(*rows, strict=True)
    return Repairs(np.array(v), np.array(t), np.array(e))


def paper_protocol(
    stage: Estimator,
    recordings: Sequence[Recording],
    geometry: BeamGeometry,
    pair: tuple[int, int],
    n: int = HISTORY,
) -> Repairs:
    rows = []
    for rec in recordings:
        clean = rec.velocity @ geometry.matrix.T
        for k in range(n, len(rec.beams)):
            out = _repair(stage, geometry, rec.beams[k - n : k], rec.beams[k], pair)
            rows.append(
                (
                    geometry.least_squares(out),
                    rec.velocity[k],
                    out[list(pair)] - clean[k, list(pair)],
                )
            )
    return _collect(rows)


def outage_protocol(
    stage: Estimator,
    recordings: Sequence[Recording],
    geometry: BeamGeometry,
    pair: tuple[int, int],
    duration: int,
    *,
    n: int = HISTORY,
) -> Repairs:
    rows = []
    for rec in recordings:
        clean = rec.velocity @ geometry.matrix.T
        start = n
        while start + duration <= len(rec.beams):
            history = rec.beams[start - n : start].copy()
            for k in range(start, start + duration):
                out = _repair(stage, geometry, history, rec.beams[k], pair)
                history = np.vstack([history[1:], out])
                rows.append(
                    (
                        geometry.least_squares(out),
                        rec.velocity[k],
                        out[list(pair)] - clean[k, list(pair)],
                    )
                )
            start += duration + n
    return _collect(rows)


@dataclass(frozen=True)
class StageReport:
    """One stage's metrics: mean and per pair (paper protocol), mean per outage duration."""

    mean: Metrics
    pairs: dict[str, Metrics]
    beam_rmse: float  # RMS error of an estimated beam, m/s (paper protocol, all pairs)
    outage: dict[str, Metrics]

    def as_json(self) -> dict[str, object]:
        return {
            "mean": self.mean.as_dict(),
            "pairs": {k: m.as_dict() for k, m in self.pairs.items()},
            "outage": {
                k: {"rmse": m.rmse, "vector_rmse": m.vector_rmse} for k, m in self.outage.items()
            },
        }


def evaluate_stage(
    stage: Estimator,
    recordings: Sequence[Recording],
    geometry: BeamGeometry,
    durations: Sequence[int] = OUTAGE_DURATIONS,
) -> StageReport:
    paper = {pair: paper_protocol(stage, recordings, geometry, pair) for pair in PAIRS}
    pairs = {pair_label(p): r.metrics() for p, r in paper.items()}
    errors = np.concatenate([r.beam_error.ravel() for r in paper.values()])
    outage = {
        str(d): mean_metrics(
            outage_protocol(stage, recordings, geometry, p, d).metrics() for p in PAIRS
        )
        for d in durations
    }
    return StageReport(
        mean=mean_metrics(pairs.values()),
        pairs=pairs,
        beam_rmse=float(np.sqrt(np.mean(np.square(errors)))),
        outage=outage,
    )
