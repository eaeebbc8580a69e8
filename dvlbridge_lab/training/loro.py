"""Leave-one-recording-out validation of the repair stages (``dvlbridge train --loro``).

For each training recording in turn, the networks are trained as for
shipping on the other recordings (their first 80 %, the epoch chosen on
their last 20 %) and scored on the whole held-out recording: as recorded
(1 s) and resampled every 0.5 s and 2 s, with beams synthesised anew. The
model-based stages are scored on the same recordings. Scores are the
vector RMSE (mean over the six pairs) in the paper protocol and in each
outage length; means are over the held-out recordings, each weighing the
same.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any, TextIO

import numpy as np
import torch

from dvlbridge.geometry import BeamGeometry, paper_geometry
from dvlbridge.repair.base import Estimator
from dvlbridge.repair.manifest import Normalisation
from dvlbridge.repair.stages.average import AverageEstimator
from dvlbridge.repair.stages.constrained import ConstrainedEstimator
from dvlbridge_lab.evaluation.protocols import PROTOCOLS, evaluate_stage
from dvlbridge_lab.training.dataset import Recording, snapir_recordings, split, variants, windows
from dvlbridge_lab.training.rollout import protocol_rmse
from dvlbridge_lab.training.trainer import TrainConfig, fit_network_on

Scores = dict[str, float]


def stage_scores(stage: Estimator, rec: Recording, geometry: BeamGeometry) -> Scores:
    """A stage's vector RMSE in each protocol, by the evaluation's own code (an outage
    longer than the recording allows is left out)."""
    report = evaluate_stage(stage, [rec], geometry)
    outage = {k: m.vector_rmse for k, m in report.outage.items() if m is not None}
    return {"paper": report.mean.vector_rmse} | outage


def _fold(
    held: Recording,
    others: Sequence[Recording],
    config: TrainConfig,
    geometry: BeamGeometry,
    progress: TextIO,
) -> dict[str, dict[str, Scores]]:
    parts = [split(rec, config.validation_fraction) for rec in others]
    data = ([head for head, _ in parts], [tail for _, tail in parts])
    train_windows = windows(data[0], config.history)
    norm = Normalisation.fit(train_windows.history, train_windows.current)
    scored = variants(held, geometry, config.beam_model, config.seed)
    model_based: dict[str, Estimator] = {
        "constrained": ConstrainedEstimator(geometry, 1.0),
        "average": AverageEstimator(1.0, config.history),
    }
    out = {
        name: {v: stage_scores(stage, rec, geometry) for v, rec in scored.items()}
        for name, stage in model_based.items()
    }
    rng = np.random.default_rng([config.seed, held.number])
    for name in config.networks:
        label = f"{name} without {held.number}"
        result = fit_network_on(
            name,
            label,
            norm=norm,
            geometry=geometry,
            data=data,
            config=config,
            rng=rng,
            progress=progress,
        )
        out[name] = {v: protocol_rmse(result.net, [rec], geometry) for v, rec in scored.items()}
        progress.write(f"{label}: {out[name]['1s']}\n")
        progress.flush()
    return out


def leave_one_out(config: TrainConfig, progress: TextIO = sys.stderr) -> dict[str, Any]:
    """Every fold's scores, their means over the folds, and the means relative to the
    constrained stage's (below 1: better than constrained)."""
    torch.set_num_threads(1)
    torch.manual_seed(config.seed)
    geometry = paper_geometry()
    recs = snapir_recordings(config.trajectories, geometry, config.beam_model, config.seed)
    folds = {
        str(held.number): _fold(
            held, [r for r in recs if r is not held], config, geometry, progress
        )
        for held in recs
    }
    stages = list(next(iter(folds.values())))
    mean = {
        stage: {
            v: {p: float(np.mean([f[stage][v][p] for f in folds.values()])) for p in PROTOCOLS}
            for v in next(iter(folds.values()))[stage]
        }
        for stage in stages
    }
    relative = {
        stage: {
            v: {
                p: float(np.mean([f[stage][v][p] / f["constrained"][v][p] for f in folds.values()]))
                for p in PROTOCOLS
            }
            for v in by_variant
        }
        for stage, by_variant in mean.items()
    }
    return {"folds": folds, "mean": mean, "relative_to_constrained": relative}
