"""Leave-one-recording-out validation of the repair stages (``dvlbridge train --loro``).

For each training recording in turn, the networks are trained as for
shipping on the other recordings (their first 80 %, the epoch chosen on
their last 20 %) and scored on the whole held-out recording: as recorded
(1 s) and resampled every 0.5 s and 2 s, with beams synthesised anew. The
model-based stages are scored on the same recordings, and so is each stage
derived from a trained network's step (``missbeamnet_damped``), with that
fold's network. Scores are the
vector RMSE (mean over the six pairs) in the paper protocol and in each
outage length; means are over the held-out recordings, each weighing the
same.
"""

from __future__ import annotations

import multiprocessing
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dvlbridge import logs
from dvlbridge.geometry import BeamGeometry, paper_geometry
from dvlbridge.repair.base import Estimator
from dvlbridge.repair.manifest import Normalisation
from dvlbridge.repair.registry import DAMPED
from dvlbridge.repair.shadow import ShadowSettings
from dvlbridge.repair.stages.onnx import OnnxEstimator, open_session
from dvlbridge_lab.evaluation.folds import Fold, fold_folder, score_fold
from dvlbridge_lab.evaluation.protocols import PROTOCOLS, evaluate_stage
from dvlbridge_lab.evaluation.validation import TailScores, summary
from dvlbridge_lab.training.dataset import (
    INTERVALS,
    Recording,
    snapir_recordings,
    split,
    variants,
    windows,
)
from dvlbridge_lab.training.model_based import model_based_stages, one_network_stages
from dvlbridge_lab.training.rollout import protocol_rmse
from dvlbridge_lab.training.trainer import TrainConfig, export, fit_network_on

Scores = dict[str, float]


def stage_scores(
    stage: Estimator, rec: Recording, geometry: BeamGeometry, interval_s: float = 1.0
) -> Scores:
    """A stage's vector RMSE in each protocol, outages in samples as the networks' are
    scored, by the evaluation's own code (an outage longer than the recording allows is left
    out); the requests carry the recording's sampling interval."""
    report = evaluate_stage(stage, [rec], geometry, intervals=[interval_s], in_samples=True)
    outage = {k: m.vector_rmse for k, m in report.outage.items() if m is not None}
    return {"paper": report.mean.vector_rmse} | outage


def _fold(
    number: int, config: TrainConfig, chain: bool, keep: Path | None
) -> tuple[dict[str, Any], list[TailScores]]:
    """One fold: trajectory ``number`` held out; its scores, and with ``chain`` the chain's
    on each of its tails. Seeded by (seed, number) alone, so a fold's scores do not depend
    on the folds run before it or beside it. With ``chain``, its networks are exported to
    ONNX for the chain, into ``keep``/without-NUMBER if given."""
    torch.set_num_threads(1)
    torch.manual_seed(int(np.random.SeedSequence([config.seed, number]).generate_state(1)[0]))
    progress = sys.stderr
    geometry = paper_geometry()
    recs = snapir_recordings(config.trajectories, geometry, config.beam_model, config.seed)
    held = next(r for r in recs if r.number == number)
    parts = [split(rec, config.validation_fraction) for rec in recs if rec is not held]
    data = ([head for head, _ in parts], [tail for _, tail in parts])
    train_windows = windows(data[0], config.history)
    norm = Normalisation.fit(train_windows.history, train_windows.current)
    scored = variants(held, geometry, config.beam_model, config.seed, INTERVALS)
    model_based = {s.name: s for s in model_based_stages(geometry, config.history)}
    out: dict[str, Any] = {
        name: {
            v: stage_scores(stage, rec, geometry, interval)
            for interval, (v, rec) in zip(INTERVALS, scored.items(), strict=True)
        }
        for name, stage in model_based.items()
    }
    rng = np.random.default_rng([config.seed, held.number])
    scores: list[TailScores] = []
    with tempfile.TemporaryDirectory() as temporary:
        exported = Path(temporary) if keep is None else fold_folder(keep, number)
        sigma: dict[str, float] = {}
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
            if not chain and name not in DAMPED.values():
                continue  # neither the chain nor a damped stage needs its ONNX file
            exported.mkdir(parents=True, exist_ok=True)
            export(result.net, exported / f"{name}.onnx", config.history)
            sigma[name] = result.best_val_rmse
            network = OnnxEstimator(
                name, sigma[name], config.history, open_session(exported / f"{name}.onnx")
            )
            for stage in one_network_stages(name, network, geometry):
                if stage.name in DAMPED:
                    out[stage.name] = {
                        v: stage_scores(stage, rec, geometry, interval)
                        for interval, (v, rec) in zip(INTERVALS, scored.items(), strict=True)
                    }
                    progress.write(f"{stage.name} without {held.number}: {out[stage.name]['1s']}\n")
        if chain:
            fold = Fold(number, tuple(config.trajectories), config.seed, sigma)
            fold.write(exported)
            out["chain"], scores = _chain_fold(fold, fold.networks(exported), config, geometry)
            progress.write(f"chain without {held.number}: {out['chain']['ratio']}\n")
    return out, scores


def _chain_fold(
    fold: Fold, trained: dict[str, Estimator], config: TrainConfig, geometry: BeamGeometry
) -> tuple[dict[str, Any], list[TailScores]]:
    """The default chain, its networks this fold's (the stages it did not train are the
    shipped ones), on the held-out trajectory's validation tails (:func:`score_fold`): what
    the fold reports of it, and its scores."""
    stages, shipped, scores = score_fold(
        fold, trained, geometry, settings=ShadowSettings(), model=config.beam_model
    )
    report = {
        "order": [s.name for s in stages],
        "shipped": shipped,
        "tails": [t.as_json() for t in scores],
        "ratio": {t.variant: t.ratio for t in scores},
    }
    return report, scores


def leave_one_out(
    config: TrainConfig, *, chain: bool = False, jobs: int = 1, keep: Path | None = None
) -> dict[str, Any]:
    """Every fold's scores, their means over the folds, and the means relative to the
    constrained stage's (below 1: better than constrained). With ``chain``, also the
    default chain on each held-out trajectory's validation tails, and their summary.
    ``jobs`` folds run at once, each in its own process; ``keep``: where each fold's
    networks are kept (ONNX, one folder per fold)."""
    numbers = list(config.trajectories)
    fold = partial(_fold, config=config, chain=chain, keep=keep)
    if jobs == 1:
        results = [fold(n) for n in numbers]
    else:
        spawn = multiprocessing.get_context("spawn")
        quiet = ("auto", "warning")  # a worker's log as the command's own: warnings, on stderr
        with ProcessPoolExecutor(jobs, spawn, logs.configure, quiet) as pool:
            results = list(pool.map(fold, numbers))
    folds = {str(n): out for n, (out, _) in zip(numbers, results, strict=True)}
    scores = [s for _, fold_scores in results for s in fold_scores]
    stages = [name for name in results[0][0] if name != "chain"]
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
    out = {"folds": folds, "mean": mean, "relative_to_constrained": relative}
    return out | ({"chain_summary": summary(scores)} if chain else {})
