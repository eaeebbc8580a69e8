"""Leave-one-recording-out folds kept on disk, scored again without training.

``dvlbridge train --loro FILE --chain --loro-models DIR`` keeps each fold's
networks in ``DIR/without-N/``: their ONNX files and ``fold.json``, which
names the held-out trajectory, the trajectories and seed of the run, and each
network's validation RMSE (its ``beam_sigma``). ``dvlbridge eval --validation
--loro-models DIR`` scores each fold's default chain again on its held-out
trajectory, with the shipped shadow settings, as recorded and resampled at
any sampling intervals: the validation that decides, for code or intervals
the training run did not score; with ``--whole``, each held-out recording from its
first sample, the chain starting cold as on a new recording (the tails are scored
after the recording's first 80 %). As in the run, the chain's priors are measured
on the other trajectories' validation tails at the shipped intervals
(0.5, 1 and 2 s), and the single stages are the chain's own.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from dvlbridge.errors import ModelError
from dvlbridge.geometry import BeamGeometry, paper_geometry
from dvlbridge.repair.base import HISTORY, Array, Estimator
from dvlbridge.repair.chain import UnavailableStage, load_stages
from dvlbridge.repair.registry import DEFAULT_ORDER, REGISTRY, Kind, network_names
from dvlbridge.repair.shadow import ShadowSettings
from dvlbridge.repair.stages.onnx import OnnxEstimator, open_session
from dvlbridge.snapir import BeamModel
from dvlbridge_lab.evaluation.validation import TailScores, held_out
from dvlbridge_lab.training.dataset import INTERVALS, VALIDATION_FRACTION
from dvlbridge_lab.training.model_based import one_network_stages
from dvlbridge_lab.training.priors import validation_tails

#: A kept fold's description, beside its ONNX files.
FOLD_FILE = "fold.json"
_FOLDER = re.compile(r"without-(\d+)")


def fold_folder(root: Path, number: int) -> Path:
    return root / f"without-{number}"


@dataclass(frozen=True)
class Fold:
    """One kept fold: the held-out trajectory, the run's trajectories and seed, and each
    network's ``beam_sigma`` (its ONNX file is ``<name>.onnx`` beside :data:`FOLD_FILE`)."""

    held_out: int
    trajectories: tuple[int, ...]
    seed: int
    beam_sigma: Mapping[str, float]

    def write(self, folder: Path) -> None:
        body = {
            "held_out": self.held_out,
            "trajectories": list(self.trajectories),
            "seed": self.seed,
            "networks": {name: {"beam_sigma": s} for name, s in self.beam_sigma.items()},
        }
        (folder / FOLD_FILE).write_text(json.dumps(body, indent=2) + "\n")

    @classmethod
    def read(cls, folder: Path) -> Fold:
        path = folder / FOLD_FILE
        try:
            body = json.loads(path.read_text())
            fold = cls(
                held_out=int(body["held_out"]),
                trajectories=tuple(int(n) for n in body["trajectories"]),
                seed=int(body["seed"]),
                beam_sigma={n: float(e["beam_sigma"]) for n, e in body["networks"].items()},
            )
        except OSError as err:
            raise ModelError(f"{path}: cannot read it: {err}") from err
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            raise ModelError(f"{path}: not a fold description: {err!r}") from err
        if fold.held_out not in fold.trajectories:
            raise ModelError(f"{path}: trajectory {fold.held_out} is not among the run's")
        unknown = sorted(set(fold.beam_sigma) - set(network_names()))
        if unknown:
            raise ModelError(f"{path}: no such networks: {', '.join(unknown)}")
        if not all(math.isfinite(s) and s > 0 for s in fold.beam_sigma.values()):
            raise ModelError(f"{path}: every beam_sigma must be a positive number of m/s")
        return fold

    def networks(self, folder: Path) -> dict[str, Estimator]:
        """The fold's networks, from their ONNX files in ``folder``."""
        return {
            name: OnnxEstimator(name, sigma, HISTORY, open_session(folder / f"{name}.onnx"))
            for name, sigma in self.beam_sigma.items()
        }


def fold_stages(
    trained: Mapping[str, Estimator],
    order: Sequence[str] = DEFAULT_ORDER,
    models: Path | None = None,
    geometry: BeamGeometry | None = None,
) -> tuple[list[Estimator], list[str]]:
    """The chain's stages in ``order``, the ``trained`` networks where given and the stages of
    the ``models`` folder (by default the shipped one) otherwise (an unavailable one is left
    out), and the names of those it holds. A stage derived from one trained network
    (``missbeamnet_damped``, ``missbeamnet_projected``) is built on it, in ``geometry`` (by
    default the paper's), with its ``beam_sigma``: a fold writes none for it."""
    derived = {
        stage.name: stage
        for base, network in trained.items()
        for stage in one_network_stages(
            base, network, geometry or paper_geometry(), network.beam_sigma
        )
    }
    trained = {**derived, **trained}
    shipped = [n for n in order if n not in trained]
    loaded = {
        s.name: s for s in load_stages(shipped, models) if not isinstance(s, UnavailableStage)
    }
    stages = [trained.get(n) or loaded[n] for n in order if n in trained or n in loaded]
    return stages, [n for n in shipped if n in loaded]


def learned(names: Sequence[str]) -> list[str]:
    """The stages of ``names`` that learnt from data: the networks and the stages built on
    them (a model-based stage has seen no recording)."""
    return [n for n in names if REGISTRY[n].kind is not Kind.MODEL]


def kept_folds(root: Path) -> list[Path]:
    """The fold folders under ``root``, by held-out trajectory."""
    entries = list(root.iterdir()) if root.is_dir() else []
    found = sorted(
        (int(m.group(1)), p) for p in entries if p.is_dir() and (m := _FOLDER.fullmatch(p.name))
    )
    if not found:
        raise ModelError(f"{root}: no kept folds (without-N/ folders) in it")
    return [p for _, p in found]


def score_fold(
    fold: Fold,
    networks: Mapping[str, Estimator],
    geometry: BeamGeometry,
    *,
    settings: ShadowSettings,
    order: Sequence[str] = DEFAULT_ORDER,
    intervals: Sequence[float] = INTERVALS,
    model: BeamModel | None = None,
    models: Path | None = None,
    turn: Array | None = None,
    fraction: float = VALIDATION_FRACTION,
) -> tuple[list[Estimator], list[str], list[TailScores]]:
    """The chain of ``order`` (the fold's ``networks`` where it has them, the stages of
    ``models``, by default the shipped ones, otherwise) and each of its stages on the fold's
    held-out trajectory, as recorded and resampled at ``intervals`` (with ``turn``, as a DVL
    mounted turned by it would have measured it), the chain's priors measured on the other
    trajectories' tails at the shipped intervals, as recorded: the stages, the names of
    those not trained by the fold, the scores. What is scored is the held-out recording's
    last ``fraction``, its start the measured past; with 1, the whole recording, the chain
    starting cold at its first sample as on a recording given with ``--velocity-csv``."""
    stages, shipped = fold_stages(networks, order, models, geometry)
    others = [n for n in fold.trajectories if n != fold.held_out]
    tails = validation_tails(others, geometry=geometry, model=model, seed=fold.seed)
    tails += validation_tails(
        [fold.held_out],
        geometry=geometry,
        model=model,
        seed=fold.seed,
        intervals=intervals,
        turn=turn,
        fraction=fraction,
    )
    return stages, shipped, held_out(stages, tails, fold.held_out, geometry, settings)


def score_kept_folds(
    root: Path,
    geometry: BeamGeometry,
    *,
    intervals: Sequence[float] = INTERVALS,
    settings: ShadowSettings | None = None,
    order: Sequence[str] = DEFAULT_ORDER,
    models: Path | None = None,
    turn: Array | None = None,
    fraction: float = VALIDATION_FRACTION,
    warn: Callable[[str], object] = lambda _: None,
) -> list[TailScores]:
    """:func:`score_fold` of every kept fold. A network of ``order`` the fold did not train
    is the one in ``models`` (by default the shipped one), which may have seen every
    trajectory: ``warn`` is told."""
    scores: list[TailScores] = []
    for folder in kept_folds(root):
        fold = Fold.read(folder)
        _, shipped, fold_scores = score_fold(
            fold,
            fold.networks(folder),
            geometry,
            settings=settings or ShadowSettings(),
            order=order,
            intervals=intervals,
            models=models,
            turn=turn,
            fraction=fraction,
        )
        if seen := learned(shipped):
            where, has = ("the shipped models", "has") if models is None else (models, "may have")
            warn(
                f"{folder.name}: {', '.join(seen)} from {where}, not trained without "
                f"trajectory {fold.held_out}: it {has} seen the recording it is scored on"
            )
        scores += fold_scores
    return scores
