"""Evaluation protocols for the repair stages (numpy; used by ``dvlbridge eval`` and training).

* **paper**: at every time k >= N the N past beam vectors are complete
  (as measured) and the current one misses a pair.
* **outage**: the pair stays missing for ``duration`` consecutive samples;
  the history then holds the stage's own repaired values, as in the daemon.
  Outages are separated by N complete samples, which refill the history.

Each request carries the slow mean of the measured heave before it
(:func:`heave_means`), as the daemon's do: over every sample before it, and in
an outage as it was when the outage began; and its outage age, the time since the
last measured sample. Each outage is its own what-if, as
the chain's evaluation walks the recording
(:mod:`dvlbridge_lab.evaluation.chain`).

The repaired beams are turned into a velocity by least squares (paper
eq. 5) and compared with the recording's true velocity.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from dvlbridge.config import DvlConfig
from dvlbridge.geometry import BeamGeometry
from dvlbridge.repair.base import (
    HISTORY,
    PAIRS,
    Array,
    Estimator,
    HeaveMean,
    RepairRequest,
    pair_label,
)
from dvlbridge_lab.evaluation.metrics import Metrics, mean_metrics, velocity_metrics
from dvlbridge_lab.evaluation.uncertainty import Blocks, Indices, Interval, calibration_interval
from dvlbridge_lab.training.dataset import Recording

#: Outage lengths, in seconds (the recording's sampling interval turns them into samples).
OUTAGE_DURATIONS = (1, 5, 10, 30)
#: The protocols, keyed as in the evaluation's JSON: the paper's one step, and the outages.
PROTOCOLS = ("paper", *(str(d) for d in OUTAGE_DURATIONS))
#: 1-sigma noise of a measured beam in the covariance (the daemon's default).
MEASURED_SIGMA = DvlConfig().beam_sigma_m_s
#: Stage names, one per repair.
Names = npt.NDArray[np.str_]


@dataclass(frozen=True, eq=False)
class Repairs:
    """Repaired and true velocities (K, 3), the errors of the estimated beams (K, 2), the
    squared normalised velocity errors ``e^T Sigma^-1 e`` (K,), Sigma the velocity
    covariance the bridge would send with the repair, the what-if each repair belongs
    to (K,): the sample a paper repair is made at, the first sample of an outage, and the
    stage that answered it (K,: the chain's answering stage, a single stage's own name). The
    repairs of one what-if share their error's cause, so they are resampled together
    (:mod:`dvlbridge_lab.evaluation.uncertainty`)."""

    velocity: Array
    truth: Array
    beam_error: Array
    nees: Array
    block: Indices
    stage: Names

    def metrics(self) -> Metrics:
        return velocity_metrics(self.velocity, self.truth)

    def calibration(self) -> float:
        """sqrt(mean(e^T Sigma^-1 e) / 3): 1 when the covariance tells the truth."""
        return float(np.sqrt(np.mean(self.nees) / 3.0))

    @classmethod
    def concatenate(cls, parts: Sequence[Repairs]) -> Repairs:
        """Repairs of the same what-ifs (the other missing pairs): their blocks are kept."""
        return cls(
            np.concatenate([p.velocity for p in parts]),
            np.concatenate([p.truth for p in parts]),
            np.concatenate([p.beam_error for p in parts]),
            np.concatenate([p.nees for p in parts]),
            np.concatenate([p.block for p in parts]),
            np.concatenate([p.stage for p in parts]),
        )

    def answered_by(self) -> dict[str, float]:
        """Each stage that answered: its share of the repairs, the largest first."""
        counts = Counter(self.stage.tolist())
        return {name: n / len(self.stage) for name, n in counts.most_common()}

    @classmethod
    def across(cls, parts: Sequence[Repairs]) -> Repairs:
        """Repairs of other recordings, each part's what-ifs numbered apart from the others'
        (0, 1, ... in order). The parts of one pair and of another, of the same recordings,
        get the same numbers."""
        numbered = []
        offset = 0
        for part in parts:
            ids, dense = np.unique(part.block, return_inverse=True)
            numbered.append(replace(part, block=dense + offset))
            offset += len(ids)
        return cls.concatenate(numbered)


#: One evaluated repair: velocity, truth, estimated-beam errors, e^T Sigma^-1 e.
Row = tuple[Array, Array, Array, float]


def repair_row(
    geometry: BeamGeometry,
    out: Array,
    truth: Array,
    pair: tuple[int, int],
    beam_sigma: float,
    *,
    measured_sigma: float = MEASURED_SIGMA,
) -> Row:
    """Score one repaired beam vector ``out`` (measured beams as measured) against the true
    velocity, with the covariance of its estimated beams' ``beam_sigma``."""
    missing = list(pair)
    velocity = geometry.least_squares(out)
    sigma = np.full(4, measured_sigma)
    sigma[missing] = beam_sigma
    covariance = geometry.covariance(sigma)
    error = velocity - truth
    clean = geometry.matrix[missing] @ truth
    return velocity, truth, out[missing] - clean, float(error @ np.linalg.solve(covariance, error))


def collect(
    rows: Sequence[Row],
    blocks: Sequence[int] | None = None,
    *,
    answered_by: str | Sequence[str],
) -> Repairs:
    """The repairs of ``rows``, the what-if of each in ``blocks`` (default: each its own), the
    stage that answered each in ``answered_by`` (one name: every repair)."""
    block = np.asarray(range(len(rows)) if blocks is None else blocks, dtype=np.int64)
    names = [answered_by] * len(rows) if isinstance(answered_by, str) else list(answered_by)
    if len(block) != len(rows) or len(names) != len(rows):
        raise ValueError(f"{len(rows)} repairs, but {len(block)} what-ifs and {len(names)} stages")
    stage = np.array(names, dtype=np.str_)
    if not rows:
        empty = np.zeros
        return Repairs(empty((0, 3)), empty((0, 3)), empty((0, 2)), empty(0), block, stage)
    v, t, e, q = zip(*rows, strict=True)
    return Repairs(np.array(v), np.array(t), np.array(e), np.array(q), block, stage)


def heave_means(rec: Recording, geometry: BeamGeometry, interval_s: float) -> list[float | None]:
    """The mean measured heave (:class:`~dvlbridge.repair.base.HeaveMean`) before each sample
    of ``rec``, sampled every ``interval_s``, every sample before it measured (its four beams:
    the heave is their least-squares velocity's z, solved for the whole recording at once)."""
    heave = rec.beams @ geometry.pseudo_inverse((True,) * 4)[2]
    mean = HeaveMean()
    out: list[float | None] = []
    for k, z in enumerate(heave.tolist()):
        out.append(mean.value)
        mean.update(z, k * interval_s)
    return out


def _repair(
    stage: Estimator,
    history: Array,
    beams: Array,
    pair: tuple[int, int],
    *,
    interval_s: float,
    heave_m_s: float | None,
    age_s: float,
) -> Array:
    request = RepairRequest.masking(
        history, beams, pair, interval_s=interval_s, heave_m_s=heave_m_s, age_s=age_s
    )
    out = stage.estimate(request)
    measured = [i for i in range(4) if i not in pair]
    out[measured] = beams[measured]
    return out


def paper_protocol(
    stage: Estimator,
    recordings: Sequence[Recording],
    geometry: BeamGeometry,
    pair: tuple[int, int],
    n: int = HISTORY,
    *,
    interval_s: float = 1.0,
    first: int = 0,
) -> Repairs:
    """One step ahead, the history measured, at every sample of ``recordings`` (sampled every
    ``interval_s``) from ``first`` on; the samples before it are measured history only."""
    parts = []
    for rec in recordings:
        heave = heave_means(rec, geometry, interval_s)
        samples = range(max(n, first), len(rec.beams))
        rows = [
            repair_row(
                geometry,
                _repair(
                    stage,
                    rec.beams[k - n : k],
                    rec.beams[k],
                    pair,
                    interval_s=interval_s,
                    heave_m_s=heave[k],
                    age_s=interval_s,
                ),
                rec.velocity[k],
                pair,
                stage.beam_sigma,
            )
            for k in samples
        ]
        parts.append(collect(rows, samples, answered_by=stage.name))
    return Repairs.across(parts)


def outage_samples(duration_s: float, interval_s: float) -> int:
    """Samples in an outage of ``duration_s`` at ``interval_s`` sampling (at least one)."""
    return max(1, round(duration_s / interval_s))


def outage_starts(length: int, duration: int, n: int = HISTORY, first: int = 0) -> range:
    """First samples of the outages of ``duration`` samples, N complete samples apart."""
    return range(max(n, first), length - duration + 1, duration + n)


def outage_protocol(
    stage: Estimator,
    recordings: Sequence[Recording],
    geometry: BeamGeometry,
    pair: tuple[int, int],
    duration: int,
    *,
    n: int = HISTORY,
    interval_s: float = 1.0,
    first: int = 0,
) -> Repairs:
    """Outages of ``duration`` samples (sampled every ``interval_s``), the first starting at
    ``first`` at the earliest."""
    parts = []
    for rec in recordings:
        heave = heave_means(rec, geometry, interval_s)
        rows, blocks = [], []
        for start in outage_starts(len(rec.beams), duration, n, first):
            history = rec.beams[start - n : start].copy()
            for k in range(start, start + duration):
                out = _repair(
                    stage,
                    history,
                    rec.beams[k],
                    pair,
                    interval_s=interval_s,
                    heave_m_s=heave[start],
                    age_s=(k - start + 1) * interval_s,
                )
                history = np.vstack([history[1:], out])
                rows.append(repair_row(geometry, out, rec.velocity[k], pair, stage.beam_sigma))
                blocks.append(start)
        parts.append(collect(rows, blocks, answered_by=stage.name))
    return Repairs.across(parts)


@dataclass(frozen=True)
class StageReport:
    """One stage's metrics: mean and per pair (paper protocol), mean per outage duration
    (``None``: no outage that long fits in the recordings), and calibration; and per
    protocol that was scored, its repairs summed per what-if, for intervals
    (:mod:`~dvlbridge_lab.evaluation.uncertainty`), and the stages that answered them."""

    mean: Metrics
    pairs: dict[str, Metrics]
    beam_rmse: float  # RMS error of an estimated beam, m/s (paper protocol, all pairs)
    outage: dict[str, Metrics | None]
    calibration: float  # paper protocol, all pairs
    outage_calibration: dict[str, float | None]
    blocks: dict[str, Blocks]
    #: Per protocol scored, each answering stage's share of the repairs.
    answered_by: dict[str, dict[str, float]]

    def calibration_interval(self) -> dict[str, Interval | None]:
        """Per protocol, the interval of the calibration over the what-ifs."""
        return {
            p: None if (b := self.blocks.get(p)) is None else calibration_interval(b)
            for p in PROTOCOLS
        }

    def interval_json(self) -> dict[str, object]:
        """:meth:`calibration_interval` in the shape of ``as_json()["calibration"]``."""
        return self._shaped(self.calibration_interval())

    def answers_json(self) -> dict[str, object]:
        """:attr:`answered_by` in the shape of ``as_json()["calibration"]``."""
        return self._shaped(self.answered_by)

    def _shaped(self, value: Mapping[str, object]) -> dict[str, object]:
        """A value per protocol in the shape of ``as_json()["calibration"]`` (``None`` for
        an outage length that was not scored)."""
        return {"paper": value["paper"], "outage": {d: value.get(d) for d in self.outage}}

    def as_json(self) -> dict[str, object]:
        return {
            "mean": self.mean.as_dict(),
            "pairs": {k: m.as_dict() for k, m in self.pairs.items()},
            "outage": {
                k: None if m is None else {"rmse": m.rmse, "vector_rmse": m.vector_rmse}
                for k, m in self.outage.items()
            },
            "calibration": {"paper": self.calibration, "outage": self.outage_calibration},
        }


def stage_report(
    paper: dict[tuple[int, int], Repairs], outage: dict[str, dict[tuple[int, int], Repairs]]
) -> StageReport:
    """The report of per-pair paper repairs and per-duration, per-pair outage repairs."""
    pairs = {pair_label(p): r.metrics() for p, r in paper.items()}
    errors = np.concatenate([r.beam_error.ravel() for r in paper.values()])
    fitted = {
        d: by_pair for d, by_pair in outage.items() if all(len(r.nees) for r in by_pair.values())
    }
    scored = {"paper": paper} | fitted
    joined = {p: Repairs.concatenate(list(by_pair.values())) for p, by_pair in scored.items()}
    return StageReport(
        mean=mean_metrics(pairs.values()),
        pairs=pairs,
        beam_rmse=float(np.sqrt(np.mean(np.square(errors)))),
        outage={
            d: mean_metrics(r.metrics() for r in by_pair.values()) if d in fitted else None
            for d, by_pair in outage.items()
        },
        calibration=joined["paper"].calibration(),
        outage_calibration={d: joined[d].calibration() if d in fitted else None for d in outage},
        blocks={p: Blocks.of(list(by_pair.values())) for p, by_pair in scored.items()},
        answered_by={p: r.answered_by() for p, r in joined.items()},
    )


def evaluate_stage(
    stage: Estimator,
    recordings: Sequence[Recording],
    geometry: BeamGeometry,
    durations: Sequence[int] = OUTAGE_DURATIONS,
    *,
    intervals: Sequence[float] | None = None,
    in_samples: bool = False,
    first: int = 0,
) -> StageReport:
    """Both protocols; ``intervals`` are the recordings' sampling intervals (default 1 s),
    which the requests carry; the outage ``durations`` are in seconds, or with
    ``in_samples`` in samples. Only samples from ``first`` on are evaluated (paper repairs,
    outage starts): those before it are the measured past, which the requests' mean heave
    is taken over too."""
    steps = list(zip(recordings, intervals or [1.0] * len(recordings), strict=True))
    paper = {
        pair: Repairs.across(
            [
                paper_protocol(stage, [rec], geometry, pair, interval_s=dt, first=first)
                for rec, dt in steps
            ]
        )
        for pair in PAIRS
    }
    outage = {
        str(d): {
            p: Repairs.across(
                [
                    outage_protocol(
                        stage,
                        [rec],
                        geometry,
                        p,
                        d if in_samples else outage_samples(d, dt),
                        interval_s=dt,
                        first=first,
                    )
                    for rec, dt in steps
                ]
            )
            for p in PAIRS
        }
        for d in durations
    }
    return stage_report(paper, outage)
