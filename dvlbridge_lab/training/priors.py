"""The shadow scorer's priors: each stage's validation beam RMSE per outage-age bucket.

The quantity is the one the shadow cells hold (:mod:`dvlbridge.repair.shadow`),
measured the same way: a :class:`~dvlbridge.repair.shadow.ShadowScorer` without
forgetting walks each validation tail (the last 20 % of trajectories 1-11, as
recorded and resampled at 0.5 s and 2 s; :func:`validation_tails`), and each stage's
mean squared estimated-beam error is pooled over the six pairs in each age bucket.
A stage's prior in a bucket is the geometric mean over the tails of that RMSE (a tail
with no sample in the bucket is left out): every recording weighs the same, as in
the epoch-selection score, and the ratio of two stages' priors is the geometric mean
of their ratios on the recordings.

:func:`write_age_priors` stores them in the manifest (``age_beam_rmse``), leaving
the model files and every other field as they are.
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
from dvlbridge.repair.base import Estimator
from dvlbridge.repair.chain import UnavailableStage, load_stages
from dvlbridge.repair.manifest import Manifest, StageEntry, read_manifest, write_manifest
from dvlbridge.repair.registry import REGISTRY
from dvlbridge.repair.shadow import BUCKET_LABELS, ShadowScorer, ShadowSettings
from dvlbridge.snapir import TRAIN_TRAJECTORIES, BeamModel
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
    "the six pairs pooled"
)

#: One stage's RMSE per age bucket (NaN: no sample in that bucket).
BucketRmse = tuple[float, ...]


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


def validation_tails(
    trajectories: Sequence[int] = TRAIN_TRAJECTORIES,
    *,
    geometry: BeamGeometry | None = None,
    model: BeamModel | None = None,
    seed: int = 0,
    fraction: float = VALIDATION_FRACTION,
) -> list[Tail]:
    """Every trajectory as recorded and resampled (:func:`variants`), with its tail's start;
    the 1 s tails are the training's validation data (same seed, same beams)."""
    geometry = geometry or paper_geometry()
    model = model or BeamModel()
    out = []
    for rec in snapir_recordings(trajectories, geometry, model, seed):
        found = variants(rec, geometry, model, seed)
        for interval, (key, variant) in zip(INTERVALS, found.items(), strict=True):
            head, _ = split(variant, fraction)
            out.append(Tail(rec.number, key, interval, variant, len(head.beams)))
    return out


def tail_rmse(stages: Sequence[Estimator], tail: Tail) -> dict[str, BucketRmse]:
    """Each stage's shadow RMSE per age bucket on one validation tail, without forgetting."""
    scorer = ShadowScorer(stages, ShadowSettings(forget_s=math.inf))
    for k, beams in enumerate(tail.tail.beams):
        scorer.observe(k * tail.interval_s, beams).run()
    return {s.name: scorer.pooled_rmse(s.name) for s in stages}


def age_priors(per_tail: Sequence[Mapping[str, BucketRmse]]) -> dict[str, BucketRmse]:
    """The geometric mean over tails of each stage's RMSE per bucket (stages with a bucket
    no tail has a sample in are left out)."""
    names = {name for rmse in per_tail for name in rmse}
    out = {}
    for name in sorted(names):
        rows = np.array([rmse[name] for rmse in per_tail if name in rmse])
        with np.errstate(divide="ignore", invalid="ignore"):
            logs = np.log(rows)
        known = np.isfinite(logs)
        if np.all(known.any(axis=0)):
            total = np.where(known, logs, 0.0).sum(axis=0)
            out[name] = tuple(float(x) for x in np.exp(total / known.sum(axis=0)))
    return out


def with_age_priors(manifest: Manifest, priors: Mapping[str, BucketRmse]) -> Manifest:
    """``manifest`` with each stage's ``age_beam_rmse`` set from ``priors``."""
    stages = {
        name: replace(entry, age_beam_rmse=dict(zip(BUCKET_LABELS, priors[name], strict=True)))
        if isinstance(entry, StageEntry) and name in priors
        else entry
        for name, entry in manifest.stages.items()
    }
    return replace(
        manifest, stages=stages, training={**manifest.training, "age_beam_rmse": DESCRIPTION}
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
        per_tail.append(tail_rmse(stages, tail))
        progress.write(f"age priors: trajectory {tail.number} at {tail.variant} done\n")
        progress.flush()
    priors = age_priors(per_tail)
    updated = with_age_priors(manifest, priors)
    write_manifest(directory, updated)
    for name, values in priors.items():
        rounded = ", ".join(f"{b} {v:.4f}" for b, v in zip(BUCKET_LABELS, values, strict=True))
        progress.write(f"{name}: {rounded}\n")
    return updated
