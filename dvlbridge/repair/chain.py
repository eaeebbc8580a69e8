"""The fallback chain: try each repair stage in order within one per-ensemble budget.

A stage hands over to the next when it is unavailable (its model did not
load), lacks history, raises, times out or is still busy (reported by the
runner), returns non-finite values, or returns a beam faster than
``max_beam_speed``. Each stage is given what remains of the budget less a
small reserve for every available stage after it, so a hung first stage
still leaves the next ones time to answer. Measured beams are always taken
from the request, never from a stage.

The model-based stages (``constrained``, ``average``) are a few numpy
operations on (3, 4) arrays: they cannot hang, so they run inline, bypassing
the runner, even when a slower stage before them overran the budget. A
thread hand-off on a loaded machine can take longer than the reserve; the
fallback must not depend on the scheduler.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvlbridge.errors import ConfigError, ModelError
from dvlbridge.geometry import BeamGeometry, paper_geometry
from dvlbridge.repair.base import (
    Array,
    Estimator,
    NotEnoughHistoryError,
    RepairRequest,
    StageBusyError,
    StageRunner,
    StageTimeoutError,
)
from dvlbridge.repair.manifest import (
    MANIFEST,
    beam_sigma,
    blend_members,
    read_manifest,
    stage_entry,
)
from dvlbridge.repair.stages.average import AverageEstimator
from dvlbridge.repair.stages.constrained import ConstrainedEstimator, ProjectedEstimator
from dvlbridge.repair.stages.onnx import OnnxEstimator
from dvlbridge.resources import models_dir as shipped_models_dir

log = structlog.get_logger(__name__)

#: The networks training makes, each one model file.
NETWORKS = ("missbeamnet", "libeamsnet", "constrainednet", "outagenet")
#: Each network averaged over several training seeds, one model file too.
SEED_AVERAGED_STAGES = {f"{name}_seeds": name for name in NETWORKS}
#: Stages that need an ONNX model, and the model-based ones.
NETWORK_STAGES = (*NETWORKS, *SEED_AVERAGED_STAGES)
#: Stages that project a network's estimate onto the measured beams' constraint line.
PROJECTED_STAGES = {"missbeamnet_projected": "missbeamnet"}
#: Projected networks (the seed-averaged ones, when trained) blended with the constrained
#: stage; training chooses which, and the weights (the manifest's ``members`` and ``weights``).
BLEND_STAGE = "blend"
MODEL_BASED_STAGES = ("constrained", "average")
#: Estimators that run inline (bounded, microseconds): see the module docstring.
_INLINE_TYPES = (AverageEstimator, ConstrainedEstimator)
STAGE_NAMES = (*NETWORK_STAGES, *PROJECTED_STAGES, BLEND_STAGE, *MODEL_BASED_STAGES)
DEFAULT_ORDER = ("missbeamnet", "libeamsnet", "average")
DEFAULT_BUDGET_S = 0.010
#: Time kept back for each later available stage when a stage is given its timeout.
DEFAULT_RESERVE_S = 0.002
#: No beam of a vehicle this bridge serves moves faster than this (m/s).
DEFAULT_MAX_BEAM_SPEED = 10.0
#: beam_sigma of a model-based stage whose validation metrics are missing (m/s): deliberately
#: larger than any stage's measured validation error.
FALLBACK_BEAM_SIGMA = 0.2

OUTCOMES = (
    "ok",
    "timeout",
    "busy",
    "error",
    "nonfinite",
    "implausible",
    "no_history",
    "unavailable",
)


@dataclass(frozen=True)
class Attempt:
    stage: str
    outcome: str  # one of OUTCOMES
    latency_s: float


@dataclass(frozen=True, eq=False)
class RepairResult:
    beams: Array  # (4,) measured beams as measured, the missing ones estimated
    stage: str
    latency_s: float
    beam_sigma: float  # 1-sigma error of an estimated beam for that stage, m/s
    attempts: tuple[Attempt, ...]


@dataclass(frozen=True)
class RepairFailure:
    attempts: tuple[Attempt, ...]
    latency_s: float


@dataclass(frozen=True)
class UnavailableStage:
    """A configured stage whose model could not be loaded; the chain skips it."""

    name: str
    reason: str


class InlineStageRunner:
    """Calls the stage directly, without enforcing the deadline (evaluation and tests)."""

    def __call__(self, stage: Estimator, request: RepairRequest, timeout_s: float) -> Array:
        return stage.estimate(request)


class RepairChain:
    """Stages in fallback order; :meth:`repair` returns the first acceptable answer."""

    def __init__(
        self,
        stages: Sequence[Estimator | UnavailableStage],
        budget_s: float,
        runner: StageRunner,
        *,
        clock: Callable[[], float] = time.perf_counter,
        max_beam_speed: float = DEFAULT_MAX_BEAM_SPEED,
        reserve_s: float = DEFAULT_RESERVE_S,
    ) -> None:
        if not stages:
            raise ConfigError(["the repair chain needs at least one stage"])
        if budget_s <= 0 or max_beam_speed <= 0 or reserve_s < 0:
            raise ConfigError(
                [
                    f"invalid chain settings: budget {budget_s}, max beam speed {max_beam_speed}, "
                    f"reserve {reserve_s}"
                ]
            )
        self._stages = tuple(stages)
        self._budget_s = budget_s
        self._runner = runner
        self._clock = clock
        self._max_beam_speed = max_beam_speed
        self._reserve_s = reserve_s
        #: (stage, outcome) -> how often, over the chain's life.
        self.counts: Counter[tuple[str, str]] = Counter()

    @property
    def names(self) -> tuple[str, ...]:
        """Every configured stage, in order (unavailable ones included)."""
        return tuple(s.name for s in self._stages)

    @property
    def unavailable(self) -> tuple[str, ...]:
        return tuple(s.name for s in self._stages if isinstance(s, UnavailableStage))

    @property
    def budget_s(self) -> float:
        return self._budget_s

    def _run(self, stage: Estimator, request: RepairRequest, timeout_s: float) -> tuple[str, Array]:
        try:
            if isinstance(stage, _INLINE_TYPES):
                raw = stage.estimate(request)
            else:
                raw = self._runner(stage, request, timeout_s)
            out = np.asarray(raw, dtype=np.float64)
        except NotEnoughHistoryError:
            return "no_history", request.beams
        except StageTimeoutError:
            return "timeout", request.beams
        except StageBusyError:
            return "busy", request.beams
        except Exception as err:  # a stage's own failure is an outcome, not a crash
            self._note(stage.name, "error", error=repr(err))
            return "error", request.beams
        if out.shape != (4,):
            self._note(stage.name, "error", error=f"output shape {out.shape}")
            return "error", request.beams
        beams = request.beams.copy()
        missing = list(request.missing)
        beams[missing] = out[missing]
        if not np.all(np.isfinite(beams)):
            return "nonfinite", beams
        if np.max(np.abs(beams[missing])) > self._max_beam_speed:
            return "implausible", beams
        return "ok", beams

    def _note(self, stage: str, outcome: str, **details: Any) -> None:
        """Log the first occurrence of each (stage, outcome) as a warning, later ones at debug."""
        first = self.counts[(stage, outcome)] == 0
        (log.warning if first else log.debug)(
            "repair.stage_failed", stage=stage, outcome=outcome, **details
        )

    def repair(self, request: RepairRequest) -> RepairResult | RepairFailure:
        start = self._clock()
        attempts: list[Attempt] = []
        available_after = [
            sum(not isinstance(s, UnavailableStage) for s in self._stages[i + 1 :])
            for i in range(len(self._stages))
        ]
        for stage, later in zip(self._stages, available_after, strict=True):
            if isinstance(stage, UnavailableStage):
                outcome, latency = "unavailable", 0.0
            else:
                began = self._clock()
                timeout = self._budget_s - (began - start) - self._reserve_s * later
                if timeout <= 0 and not isinstance(stage, _INLINE_TYPES):
                    outcome, latency = "timeout", 0.0
                else:
                    outcome, beams = self._run(stage, request, timeout)
                    latency = self._clock() - began
            if outcome not in ("ok", "unavailable", "error"):
                self._note(stage.name, outcome)
            self.counts[(stage.name, outcome)] += 1
            attempts.append(Attempt(stage.name, outcome, latency))
            if outcome == "ok" and not isinstance(stage, UnavailableStage):
                return RepairResult(
                    beams=beams,
                    stage=stage.name,
                    latency_s=self._clock() - start,
                    beam_sigma=stage.beam_sigma,
                    attempts=tuple(attempts),
                )
        return RepairFailure(attempts=tuple(attempts), latency_s=self._clock() - start)


def _model_based_sigma(name: str, manifest: dict[str, Any] | None, path: Path) -> float:
    try:
        if manifest is None:
            raise ModelError("no readable manifest")
        return beam_sigma(stage_entry(manifest, name))
    except ModelError as err:
        log.warning(
            "repair.sigma_default",
            stage=name,
            path=str(path),
            reason=str(err),
            beam_sigma=FALLBACK_BEAM_SIGMA,
        )
        return FALLBACK_BEAM_SIGMA


def _load_stage(
    name: str,
    directory: Path,
    manifest: dict[str, Any] | None,
    manifest_error: str,
    geometry: BeamGeometry,
) -> Estimator:
    path = directory / MANIFEST
    if name == "average":
        return AverageEstimator(beam_sigma=_model_based_sigma(name, manifest, path))
    if name == "constrained":
        return ConstrainedEstimator(geometry, beam_sigma=_model_based_sigma(name, manifest, path))
    if manifest is None:
        raise ModelError(manifest_error)
    if name in PROJECTED_STAGES or name == BLEND_STAGE:
        entry = stage_entry(manifest, name)
        members, weights = (
            blend_members(entry, NETWORK_STAGES)
            if name == BLEND_STAGE
            else ((PROJECTED_STAGES[name],), (1.0,))
        )
        networks = tuple(OnnxEstimator.load(m, directory, manifest) for m in members)
        return ProjectedEstimator(networks, weights, geometry, beam_sigma(entry), name)
    return OnnxEstimator.load(name, directory, manifest)


def _model_path(name: str, directory: Path, manifest: dict[str, Any] | None) -> Path:
    entry = (manifest or {}).get("stages", {}).get(PROJECTED_STAGES.get(name, name))
    file = entry.get("file") if isinstance(entry, dict) else None
    return directory / (file if isinstance(file, str) else MANIFEST)


def _warn_geometry(
    geometry: BeamGeometry, manifest: dict[str, Any] | None, networks: list[str], path: Path
) -> None:
    """The networks learnt one beam layout: say so once if the DVL has another."""
    trained = (manifest or {}).get("geometry", {}).get("matrix")
    if not networks or trained is None:
        return
    if np.shape(trained) != geometry.matrix.shape or not np.allclose(
        trained, geometry.matrix, atol=1e-6
    ):
        log.warning(
            "repair.geometry_mismatch",
            stages=networks,
            path=str(path / MANIFEST),
            reason="the networks were trained on another beam layout; their estimates are "
            "less accurate than their validation metrics say",
        )


def load_stages(
    order: Sequence[str], models_dir: Path | None = None, geometry: BeamGeometry | None = None
) -> list[Estimator | UnavailableStage]:
    """The stages named in ``order``; one whose model cannot be used comes back unavailable.

    Each disabled stage is logged once (``repair.stage_disabled``). Unknown
    or repeated names raise :class:`ConfigError` listing them all.
    ``geometry`` is the DVL's (the constrained stage needs it); by default
    the shipped models' (the Snapir paper layout).
    """
    problems = [
        f"unknown repair stage {name!r} (valid: {', '.join(STAGE_NAMES)})"
        for name in order
        if name not in STAGE_NAMES
    ]
    problems += [
        f"repair stage {name!r} listed twice"
        for name in sorted(set(order))
        if list(order).count(name) > 1
    ]
    if not order:
        problems.append("the repair order names no stage")
    if problems:
        raise ConfigError(problems)
    directory = shipped_models_dir() if models_dir is None else models_dir
    manifest: dict[str, Any] | None
    try:
        manifest, manifest_error = read_manifest(directory), ""
    except ModelError as err:
        manifest, manifest_error = None, str(err)
    dvl = paper_geometry() if geometry is None else geometry
    networks = [n for n in order if n not in MODEL_BASED_STAGES]
    _warn_geometry(dvl, manifest, networks, directory)
    stages: list[Estimator | UnavailableStage] = []
    for name in order:
        try:
            stages.append(_load_stage(name, directory, manifest, manifest_error, dvl))
        except ModelError as err:
            log.warning(
                "repair.stage_disabled",
                stage=name,
                path=str(_model_path(name, directory, manifest)),
                reason=str(err),
            )
            stages.append(UnavailableStage(name, str(err)))
    return stages


def build_chain(
    order: Sequence[str],
    budget_s: float,
    runner: StageRunner,
    models_dir: Path | None = None,
    *,
    geometry: BeamGeometry | None = None,
    clock: Callable[[], float] = time.perf_counter,
    max_beam_speed: float = DEFAULT_MAX_BEAM_SPEED,
    reserve_s: float = DEFAULT_RESERVE_S,
) -> RepairChain:
    """The chain of the stages named in ``order`` (see :func:`load_stages`)."""
    return RepairChain(
        load_stages(order, models_dir, geometry),
        budget_s,
        runner,
        clock=clock,
        max_beam_speed=max_beam_speed,
        reserve_s=reserve_s,
    )
