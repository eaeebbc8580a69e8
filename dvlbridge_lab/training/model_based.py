"""The model-based stages' manifest entries: validated like a network, trained never.

``average``, ``constrained``, ``level`` and ``level_damped`` need no model file, only their
validated error (``beam_sigma`` and the ``validation`` metrics), measured on
the training's validation recordings (the last 20 % of each training
trajectory at 1 s) exactly as a network's is. The stages derived from one
network (``missbeamnet_projected``, ``missbeamnet_damped``) need nothing but
that network's file. ``dvlbridge train`` writes both kinds with the networks;
``dvlbridge train --priors-only`` writes them again, with no PyTorch, for a
stage added since the models were trained.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from dvlbridge.errors import ModelError
from dvlbridge.geometry import BeamGeometry
from dvlbridge.repair.base import HISTORY, PAIRS, Estimator
from dvlbridge.repair.manifest import Manifest, StageEntry, read_manifest, write_manifest
from dvlbridge.repair.registry import DAMPED, ONE_NETWORK, PROJECTED
from dvlbridge.repair.stages.average import AverageEstimator
from dvlbridge.repair.stages.constrained import (
    ConstrainedEstimator,
    DampedLevelEstimator,
    DampedNetworkEstimator,
    LevelEstimator,
    ProjectedEstimator,
)
from dvlbridge.repair.stages.onnx import OnnxEstimator
from dvlbridge_lab.evaluation.metrics import geometric_mean
from dvlbridge_lab.evaluation.protocols import StageReport, evaluate_stage, paper_protocol
from dvlbridge_lab.training.dataset import Recording


def model_based_stages(geometry: BeamGeometry, history: int = HISTORY) -> list[Estimator]:
    """Every model-based stage, with a unit ``beam_sigma`` (validation measures the real one)."""
    return [
        AverageEstimator(beam_sigma=1.0, history=history),
        ConstrainedEstimator(geometry, beam_sigma=1.0),
        LevelEstimator(geometry, beam_sigma=1.0),
        DampedLevelEstimator(geometry, beam_sigma=1.0),
    ]


def one_network_stages(
    name: str, network: Estimator, geometry: BeamGeometry, beam_sigma: float = 1.0
) -> list[Estimator]:
    """The stages derived from network ``name`` alone (``network``): its projection and its
    damped step, with ``beam_sigma`` (by default a unit one: validation measures the real
    one)."""
    return [
        *(
            ProjectedEstimator((network,), (1.0,), geometry, beam_sigma, derived)
            for derived, base in PROJECTED.items()
            if base == name
        ),
        *(
            DampedNetworkEstimator(geometry, beam_sigma, name=derived, member=network)
            for derived, base in DAMPED.items()
            if base == name
        ),
    ]


def _report_json(report: StageReport) -> dict[str, Any]:
    return {"beam_rmse": report.beam_rmse, **report.as_json()}


def beam_rms(stage: Estimator, rec: Recording, geometry: BeamGeometry) -> float:
    """RMS of the estimated beams' errors on one recording, every pair (paper protocol)."""
    errors = [paper_protocol(stage, [rec], geometry, p).beam_error for p in PAIRS]
    return float(np.sqrt(np.mean(np.square(np.concatenate(errors)))))


def validate(
    stage: Estimator, val_recs: Sequence[Recording], geometry: BeamGeometry, progress: TextIO
) -> tuple[float, dict[str, Any]]:
    """(estimated-beam RMSE, validation metrics with the epoch-selection score) of ``stage``."""
    report = evaluate_stage(stage, val_recs, geometry)
    score = geometric_mean([beam_rms(stage, rec, geometry) for rec in val_recs])
    progress.write(
        f"{stage.name}: validation RMSE {report.mean.rmse:.5f} m/s, "
        f"vector RMSE {report.mean.vector_rmse:.5f} m/s, beam RMSE {report.beam_rmse:.5f}, "
        f"score {score:.5f}\n"
    )
    return report.beam_rmse, {**_report_json(report), "score": score}


def model_based_entries(
    val_recs: Sequence[Recording], geometry: BeamGeometry, progress: TextIO = sys.stderr
) -> dict[str, StageEntry]:
    """Each model-based stage's entry, validated on ``val_recs``."""
    return {
        stage.name: StageEntry(*validate(stage, val_recs, geometry, progress))
        for stage in model_based_stages(geometry)
    }


def write_model_based(
    directory: Path,
    val_recs: Sequence[Recording],
    geometry: BeamGeometry,
    progress: TextIO = sys.stderr,
) -> Manifest:
    """Validate every model-based stage, and every stage derived from one network of the
    manifest that loads, on ``val_recs`` and store its entry in ``directory``'s manifest (an
    entry's shadow priors are kept); returns the manifest."""
    manifest = read_manifest(directory)
    stages = dict(manifest.stages)
    entries = model_based_entries(val_recs, geometry, progress)
    for name in dict.fromkeys(ONE_NETWORK.values()):
        try:
            network = OnnxEstimator.load(name, directory, manifest)
        except ModelError as err:
            progress.write(f"stages derived from {name} not validated: {err}\n")
            continue
        for stage in one_network_stages(name, network, geometry):
            sigma, metrics = validate(stage, val_recs, geometry, progress)
            entries[stage.name] = StageEntry(base=name, beam_sigma=sigma, validation=metrics)
    for name, entry in entries.items():
        old = stages.get(name)
        stages[name] = (
            replace(
                entry,
                **{
                    key: getattr(old, key)
                    for name in StageEntry.AGE_TABLES
                    for key in (name, f"{name}_by_interval")
                },
            )
            if isinstance(old, StageEntry)
            else entry
        )
    updated = replace(manifest, stages=stages)
    write_manifest(directory, updated)
    return updated
