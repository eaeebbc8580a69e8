"""The shadow scorer's priors: each stage's validation beam RMSE per outage-age bucket.

The quantity is the one the shadow cells hold (:mod:`dvlbridge.repair.shadow`),
measured the same way: a :class:`~dvlbridge.repair.shadow.ShadowScorer` without
forgetting walks each validation tail (the last 20 % of trajectories 1-11, as
recorded and resampled at 0.5 s and 2 s; :func:`validation_tails`), and each stage's
mean squared estimated-beam error is pooled over the six pairs in each age bucket.
A stage's prior in a bucket is the geometric mean over the tails of that RMSE (a tail
with no sample in the bucket is left out): every recording weighs the same, as in
the epoch-selection score, and the ratio of two stages' priors is the geometric mean
of their ratios on the recordings. The priors are taken over every tail, and over
the tails of each sampling interval (:func:`shadow_priors`). The same is measured per
unit of agitation (the root mean of each squared error over its request's ``f^2 + a``,
as the cells keep it for the sigma), with the scorer's agitation floor.

:func:`write_age_priors` stores them in the manifest (``age_beam_rmse``,
``age_scaled_rmse``, their ``_by_interval`` twins, and the floor), leaving the model
files and every other field as they are.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TextIO

import numpy as np

from dvlbridge.geometry import BeamGeometry, paper_geometry
from dvlbridge.repair.base import HISTORY, Array, Estimator
from dvlbridge.repair.chain import UnavailableStage, load_stages
from dvlbridge.repair.manifest import Manifest, StageEntry, read_manifest, write_manifest
from dvlbridge.repair.registry import REGISTRY
from dvlbridge.repair.shadow import (
    AGITATION,
    BUCKET_LABELS,
    PriorTable,
    ShadowPriors,
    ShadowScorer,
    ShadowSettings,
)
from dvlbridge.snapir import TRAIN_TRAJECTORIES, BeamModel
from dvlbridge_lab.evaluation.protocols import heave_means
from dvlbridge_lab.training.dataset import (
    INTERVALS,
    VALIDATION_FRACTION,
    Recording,
    snapir_recordings,
    split,
    variants,
)

#: The manifest's ``training.age_beam_rmse``: how the priors were measured.
DESCRIPTION = (
    "per outage-age bucket of shadow scoring: geometric mean over the validation tails (the "
    "last 20% of each trajectory, as recorded and resampled at 0.5 s and 2 s) of the "
    "estimated-beam RMSE of the stage's shadow one-step and 30 s shadow-outage repairs, "
    "the six pairs pooled; age_beam_rmse_by_interval: the same over the tails of each "
    "sampling interval"
)
#: The manifest's ``training.age_scaled_rmse``.
SCALED_DESCRIPTION = (
    "the same, of the squared estimated-beam error over its request's agitation "
    "(agitation_floor_m_s squared, plus the mean square change per sample of the velocity the "
    "two measured beams show, plus its mean square change since the last measured ensemble): "
    "the root of its mean"
)

#: One stage's RMSE per age bucket (NaN: no sample in that bucket).
BucketRmse = tuple[float, ...]


@dataclass(frozen=True)
class TailErrors:
    """One tail's shadow errors per stage and age bucket, every pair pooled: the RMSE, and
    the same per unit of agitation measured with the floor ``floor_m_s`` (none: not scaled,
    and ``scaled`` empty)."""

    rmse: dict[str, BucketRmse]
    scaled: dict[str, BucketRmse]
    floor_m_s: float | None


@dataclass(frozen=True, eq=False)
class Tail:
    """One validation recording: the whole recording (one trajectory at one sampling
    interval) and the index where its validation tail starts."""

    number: int
    variant: str  # "1s", "0.5s", "2s"
    interval_s: float
    recording: Recording
    cut: int

    @property
    def tail(self) -> Recording:
        rec = self.recording
        return Recording(rec.number, rec.velocity[self.cut :], rec.beams[self.cut :])

    @property
    def first_scored(self) -> int:
        """The recording's first sample a validation scores: the tail's first with a measured
        history of N samples of the tail before it (the chain and every single stage alike)."""
        return self.cut + HISTORY


def validation_tails(
    trajectories: Sequence[int] = TRAIN_TRAJECTORIES,
    *,
    geometry: BeamGeometry | None = None,
    model: BeamModel | None = None,
    seed: int = 0,
    fraction: float = VALIDATION_FRACTION,
    intervals: Sequence[float] = INTERVALS,
    turn: Array | None = None,
) -> list[Tail]:
    """Every trajectory as recorded and resampled (:func:`variants`, at ``intervals``), with
    its tail's start; the 1 s tails are the training's validation data (same seed, same
    beams). With ``turn``, as measured by a DVL mounted turned by it
    (:func:`~dvlbridge_lab.training.dataset.snapir_recordings`)."""
    geometry = geometry or paper_geometry()
    model = model or BeamModel()
    out = []
    for rec in snapir_recordings(trajectories, geometry, model, seed, turn):
        found = variants(rec, geometry, model, seed, intervals)
        for interval, (key, variant) in zip(intervals, found.items(), strict=True):
            head, _ = split(variant, fraction)
            out.append(Tail(rec.number, key, interval, variant, len(head.beams)))
    return out


def tail_errors(
    stages: Sequence[Estimator],
    tail: Tail,
    geometry: BeamGeometry | None = None,
    floor_m_s: float | None = ShadowSettings.agitation_floor_m_s,
) -> TailErrors:
    """Each stage's shadow errors per age bucket on one validation tail (beams of
    ``geometry``, by default the paper's), without forgetting; the mean heave over the
    whole recording before each sample, as the daemon's scorer would have it."""
    geometry = geometry or paper_geometry()
    settings = ShadowSettings(forget_s=math.inf, agitation_floor_m_s=floor_m_s)
    scorer = ShadowScorer(stages, settings)
    heave = heave_means(tail.recording, geometry, tail.interval_s)[tail.cut :]
    for k, beams in enumerate(tail.tail.beams):
        scorer.observe(k * tail.interval_s, beams, heave_m_s=heave[k]).run()
    return TailErrors(
        rmse={s.name: scorer.pooled_rmse(s.name) for s in stages},
        scaled={}
        if floor_m_s is None
        else {s.name: scorer.pooled_rmse(s.name, scaled=True) for s in stages},
        floor_m_s=floor_m_s,
    )


def age_priors(per_tail: Sequence[Mapping[str, BucketRmse]]) -> dict[str, BucketRmse]:
    """The geometric mean over tails of each stage's RMSE per bucket (stages with a bucket
    no tail has a sample in are left out)."""
    return {
        name: tuple(float(x) for x in row)
        for name, row in _geometric_means(per_tail).items()
        if np.all(np.isfinite(row))
    }


def _geometric_means(per_tail: Sequence[Mapping[str, BucketRmse]]) -> dict[str, Array]:
    """Each stage's geometric mean over tails per bucket (NaN: no tail has a sample)."""
    names = {name for rmse in per_tail for name in rmse}
    out = {}
    for name in sorted(names):
        rows = np.array([rmse[name] for rmse in per_tail if name in rmse])
        with np.errstate(divide="ignore", invalid="ignore"):
            logs = np.log(rows)
        known = np.isfinite(logs)
        with np.errstate(invalid="ignore"):
            out[name] = np.exp(np.where(known, logs, 0.0).sum(axis=0) / known.sum(axis=0))
    return out


def shadow_priors(tails: Sequence[Tail], per_tail: Sequence[TailErrors]) -> ShadowPriors:
    """The priors over every tail, and over the tails of each sampling interval, plain and
    per unit of agitation (the tails measured with one floor)."""
    floors = {e.floor_m_s for e in per_tail}
    if len(floors) > 1:
        raise ValueError(f"tails measured with different agitation floors: {floors}")
    floor = floors.pop() if floors else None
    pooled, by_interval = _tables(tails, [e.rmse for e in per_tail])
    if floor is None:
        return ShadowPriors(pooled=pooled, by_interval=by_interval)
    scaled, scaled_by_interval = _tables(tails, [e.scaled for e in per_tail])
    return ShadowPriors(pooled, by_interval, scaled, scaled_by_interval, floor, AGITATION)


def _tables(
    tails: Sequence[Tail], per_tail: Sequence[Mapping[str, BucketRmse]]
) -> tuple[dict[str, BucketRmse], dict[float, dict[str, BucketRmse]]]:
    """(over every tail, over the tails of each interval). A bucket that no tail of an
    interval reaches (at 2 s, no sample is 1 s old) takes the pooled prior: the vehicle
    does not meet that age either."""
    pooled = age_priors(per_tail)
    by_interval: dict[float, dict[str, BucketRmse]] = {}
    for interval in sorted({t.interval_s for t in tails}):
        rows = [r for t, r in zip(tails, per_tail, strict=True) if t.interval_s == interval]
        by_interval[interval] = {
            name: tuple(float(x) for x in np.where(np.isfinite(row), row, pooled[name]))
            for name, row in _geometric_means(rows).items()
            if name in pooled
        }
    return pooled, by_interval


def with_age_priors(manifest: Manifest, priors: ShadowPriors) -> Manifest:
    """``manifest`` with each stage's ``age_beam_rmse``, ``age_scaled_rmse`` and their
    ``_by_interval`` twins set from ``priors``, and the floor the scaled ones were measured
    with (a stage ``priors`` does not hold keeps its tables)."""

    def by_bucket(values: Sequence[float]) -> dict[str, float]:
        return dict(zip(BUCKET_LABELS, values, strict=True))

    def tables(
        name: str, pooled: PriorTable, by_interval: Mapping[float, PriorTable]
    ) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
        return by_bucket(pooled[name]) if name in pooled else {}, {
            f"{interval:g}": by_bucket(table[name])
            for interval, table in by_interval.items()
            if name in table
        }

    def entry_with(name: str, entry: StageEntry) -> StageEntry:
        if name not in priors.pooled:
            return entry
        rmse, rmse_by_interval = tables(name, priors.pooled, priors.by_interval)
        scaled, scaled_by_interval = tables(name, priors.scaled, priors.scaled_by_interval)
        return replace(
            entry,
            age_beam_rmse=rmse,
            age_beam_rmse_by_interval=rmse_by_interval,
            age_scaled_rmse=scaled,
            age_scaled_rmse_by_interval=scaled_by_interval,
        )

    stages = {
        name: entry_with(name, entry) if isinstance(entry, StageEntry) else entry
        for name, entry in manifest.stages.items()
    }
    training = {**manifest.training, "age_beam_rmse": DESCRIPTION}
    if priors.floor_m_s is not None:
        training["age_scaled_rmse"] = SCALED_DESCRIPTION
    return replace(
        manifest,
        stages=stages,
        training=training,
        agitation_floor_m_s=priors.floor_m_s,
        agitation=priors.agitation,
    )


def write_age_priors(
    directory: Path,
    tails: Sequence[Tail],
    progress: TextIO = sys.stderr,
) -> Manifest:
    """Measure every loadable stage of ``directory``'s manifest on ``tails`` and store the
    priors in its manifest; returns the manifest written."""
    manifest = read_manifest(directory)
    names = [name for name in manifest.stages if name in REGISTRY]
    stages = [s for s in load_stages(names, directory) if not isinstance(s, UnavailableStage)]
    per_tail = []
    for tail in tails:
        per_tail.append(tail_errors(stages, tail))
        progress.write(f"age priors: trajectory {tail.number} at {tail.variant} done\n")
        progress.flush()
    priors = shadow_priors(tails, per_tail)
    updated = with_age_priors(manifest, priors)
    write_manifest(directory, updated)
    tables = {"every interval": priors.pooled} | {
        f"{i:g} s": table for i, table in priors.by_interval.items()
    }
    tables |= {"every interval, per unit of agitation": priors.scaled} | {
        f"{i:g} s, per unit of agitation": table for i, table in priors.scaled_by_interval.items()
    }
    for label, table in tables.items():
        for name, values in table.items():
            rounded = ", ".join(f"{b} {v:.4f}" for b, v in zip(BUCKET_LABELS, values, strict=True))
            progress.write(f"{name} ({label}): {rounded}\n")
    return updated
