"""The fallback chain: try each repair stage in order within one per-ensemble budget.

A stage hands over to the next when it is unavailable (its model did not
load), lacks history, raises, times out or is still busy (reported by the
runner), returns non-finite values, or returns a beam faster than
``max_beam_speed``. Each stage is given what remains of the budget less a
small reserve for every available stage after it, so a hung first stage
still leaves the next ones time to answer. Measured beams are always taken
from the request, never from a stage.

Stages whose ``inline`` is true (the model-based ``constrained`` and
``average``: a few numpy operations on (3, 4) arrays) cannot hang, so they run
inline, bypassing the runner, even when a slower stage before them overran the
budget: the fallback must not depend on the scheduler. The runner keeps the
other stages' deadlines (the daemon's runs networks on the calling thread and
stops them at their deadline, see
:class:`~dvlbridge.runtime.threads.ThreadedStageRunner`).

With shadow scoring (:mod:`dvlbridge.repair.shadow`), a stage worse than a
later one for the request's pair and outage age (by its shadow error where
that is significant, else by its validation prior for that age) is skipped
(``untrusted``), and the answer's ``beam_sigma`` is its shadow error there,
scaled by the request's agitation: how fast its measured beams change, and how far
they have drifted since the last measured ensemble
(:meth:`~dvlbridge.repair.shadow.ShadowScorer.sigma`).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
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
    Outcome,
    Preparing,
    RepairRequest,
    StageBusyError,
    StageRunner,
    StageTimeoutError,
    estimate_many,
)
from dvlbridge.repair.manifest import MANIFEST, Manifest, read_manifest
from dvlbridge.repair.registry import REGISTRY, Kind, LoadContext, order_problems
from dvlbridge.repair.shadow import ShadowPriors, ShadowScorer, ShadowSettings
from dvlbridge.resources import models_dir as shipped_models_dir

log = structlog.get_logger(__name__)

DEFAULT_BUDGET_S = 0.010
#: Time kept back for each later available stage when a stage is given its timeout.
DEFAULT_RESERVE_S = 0.002
#: No beam of a vehicle this bridge serves moves faster than this (m/s).
DEFAULT_MAX_BEAM_SPEED = 10.0


@dataclass(frozen=True)
class Attempt:
    stage: str
    outcome: Outcome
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

    def many(self, stage: Estimator, requests: Sequence[RepairRequest], timeout_s: float) -> Array:
        return estimate_many(stage, requests)

    def prepare(self, stage: Preparing, history: Array, timeout_s: float) -> None:
        stage.prepare(history)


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
        shadow: ShadowSettings | None = None,
        priors: ShadowPriors | Mapping[str, Sequence[float]] | None = None,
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
        self._priors = priors  # as given: the scorer reads them
        #: Per stage, how many available stages come after it (each keeps a reserve of budget).
        self._available_after = tuple(
            sum(not isinstance(s, UnavailableStage) for s in self._stages[i + 1 :])
            for i in range(len(self._stages))
        )
        #: (stage, outcome) -> how often, over the chain's life.
        self.counts: Counter[tuple[str, Outcome]] = Counter()
        #: What has work to do ahead of a repair (:meth:`prepare`), in order.
        self._preparing = _preparers(self._stages)
        #: stage -> how often its :meth:`prepare` call failed or overran.
        self.prepare_failures: Counter[str] = Counter()
        #: The available stages' shadow scores (``None``: no shadow scoring; every stage is
        #: trusted and its covariance comes from the manifest).
        self.shadow = (
            None
            if shadow is None
            else ShadowScorer(
                [s for s in self._stages if not isinstance(s, UnavailableStage)],
                shadow,
                priors=self._priors,
                call=self._shadow_call,
            )
        )

    def with_shadow(self, settings: ShadowSettings) -> RepairChain:
        """The same stages, settings and priors, with shadow scoring (fresh scores)."""
        return RepairChain(
            self._stages,
            self._budget_s,
            self._runner,
            clock=self._clock,
            max_beam_speed=self._max_beam_speed,
            reserve_s=self._reserve_s,
            shadow=settings,
            priors=self._priors,
        )

    def _shadow_call(self, stage: Estimator, requests: Sequence[RepairRequest]) -> Array:
        """A stage's shadow requests, in one call given the whole budget (it is never on a
        real repair's path)."""
        if stage.inline:
            return estimate_many(stage, requests)
        return self._runner.many(stage, requests, self._budget_s)

    def prepare(self, history: Array) -> None:
        """Work out ahead what the stages can of the next repair from ``history``, the rows
        it will have: each split network's history part, in chain order. Called after an
        ensemble's messages are sent, never on a repair's path. A stage whose call fails or
        overruns the budget here is counted; one still busy is handed over by the next
        repair, as after any overrun."""
        for stage in self._preparing:
            try:
                self._runner.prepare(stage, history, self._budget_s)
            except Exception as err:  # the repair will run the part itself
                first = self.prepare_failures[stage.name] == 0
                self.prepare_failures[stage.name] += 1
                (log.warning if first else log.debug)(
                    "repair.prepare_failed", stage=stage.name, error=repr(err)
                )

    @property
    def prepared(self) -> dict[str, dict[str, int]]:
        """Per stage or network :meth:`prepare` works for: how many of its calls found their history
        prepared (``ready``), ran the history part themselves (``computed``), and how many of
        its prepare calls failed (``failed``)."""
        return {
            s.name: {**s.prepare_counts, "failed": self.prepare_failures[s.name]}
            for s in self._preparing
        }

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

    def _run(
        self, stage: Estimator, request: RepairRequest, timeout_s: float
    ) -> tuple[Outcome, Array]:
        try:
            if stage.inline:
                raw = stage.estimate(request)
            else:
                raw = self._runner(stage, request, timeout_s)
            out = np.asarray(raw, dtype=np.float64)
        except NotEnoughHistoryError:
            return Outcome.NO_HISTORY, request.beams
        except StageTimeoutError:
            return Outcome.TIMEOUT, request.beams
        except StageBusyError:
            return Outcome.BUSY, request.beams
        except Exception as err:  # a stage's own failure is an outcome, not a crash
            self._note(stage.name, Outcome.ERROR, error=repr(err))
            return Outcome.ERROR, request.beams
        if out.shape != (4,):
            self._note(stage.name, Outcome.ERROR, error=f"output shape {out.shape}")
            return Outcome.ERROR, request.beams
        a, b = request.missing
        beams = request.beams.copy()
        beams[a], beams[b] = estimated = float(out[a]), float(out[b])
        if not all(map(math.isfinite, estimated)):  # the measured beams are finite
            return Outcome.NONFINITE, beams
        if max(map(abs, estimated)) > self._max_beam_speed:
            return Outcome.IMPLAUSIBLE, beams
        return Outcome.OK, beams

    def _note(self, stage: str, outcome: Outcome, **details: Any) -> None:
        """Log the first occurrence of each (stage, outcome) as a warning, later ones at debug."""
        first = self.counts[(stage, outcome)] == 0
        (log.warning if first else log.debug)(
            "repair.stage_failed", stage=stage, outcome=outcome.value, **details
        )

    def _trust(self, request: RepairRequest, time_s: float | None) -> tuple[frozenset[str], float]:
        """(stages untrusted for this request, its outage age in s; NaN without shadow)."""
        if self.shadow is None or time_s is None:
            return frozenset(), math.nan
        age = self.shadow.age(time_s)
        return self.shadow.untrusted(request.missing, age), age

    def _sigma(self, stage: Estimator, request: RepairRequest, age_s: float) -> float:
        if self.shadow is None or math.isnan(age_s):
            return stage.beam_sigma
        return self.shadow.sigma(stage.name, request, age_s)

    def _note_untrusted(self, stage: str, request: RepairRequest, age_s: float) -> None:
        """Log the first skip of each stage at info; later ones are counted, and listed in
        the attempts of the repair's own ``repair.done`` line."""
        if self.counts[(stage, Outcome.UNTRUSTED)] == 0:
            log.info(
                "repair.stage_untrusted",
                stage=stage,
                missing=request.missing,
                age_s=round(age_s, 2),
            )

    def repair(
        self, request: RepairRequest, time_s: float | None = None
    ) -> RepairResult | RepairFailure:
        """The first acceptable answer. With shadow scoring and the ensemble's ``time_s``
        (the clock of :meth:`ShadowScorer.observe`), untrusted stages are skipped and the
        answer's ``beam_sigma`` is its shadow sigma for this pair, outage age and agitation."""
        start = self._clock()
        untrusted, age_s = self._trust(request, time_s)
        attempts: list[Attempt] = []
        for stage, later in zip(self._stages, self._available_after, strict=True):
            if isinstance(stage, UnavailableStage):
                outcome, latency = Outcome.UNAVAILABLE, 0.0
            elif stage.name in untrusted:
                outcome, latency = Outcome.UNTRUSTED, 0.0
                self._note_untrusted(stage.name, request, age_s)
            else:
                began = self._clock()
                timeout = self._budget_s - (began - start) - self._reserve_s * later
                if timeout <= 0 and not stage.inline:
                    outcome, latency = Outcome.TIMEOUT, 0.0
                else:
                    outcome, beams = self._run(stage, request, timeout)
                    latency = self._clock() - began
            if outcome not in (Outcome.OK, Outcome.UNAVAILABLE, Outcome.ERROR, Outcome.UNTRUSTED):
                self._note(stage.name, outcome)
            self.counts[(stage.name, outcome)] += 1
            attempts.append(Attempt(stage.name, outcome, latency))
            if outcome is Outcome.OK and not isinstance(stage, UnavailableStage):
                return RepairResult(
                    beams=beams,
                    stage=stage.name,
                    latency_s=self._clock() - start,
                    beam_sigma=self._sigma(stage, request, age_s),
                    attempts=tuple(attempts),
                )
        return RepairFailure(attempts=tuple(attempts), latency_s=self._clock() - start)


def _warn_geometry(ctx: LoadContext, order: Sequence[str]) -> None:
    """The networks learnt one beam layout: say so once if the DVL has another."""
    networks = [n for n in order if REGISTRY[n].kind is not Kind.MODEL]
    trained = None if ctx.manifest is None else ctx.manifest.geometry
    if not networks or trained is None:
        return
    matrix = np.asarray(trained.matrix, dtype=np.float64)
    if matrix.shape != ctx.geometry.matrix.shape or not np.allclose(
        matrix, ctx.geometry.matrix, atol=1e-6
    ):
        log.warning(
            "repair.geometry_mismatch",
            stages=networks,
            path=str(ctx.directory / MANIFEST),
            reason="the networks were trained on another beam layout; their estimates are "
            "less accurate than their validation metrics say",
        )


def _preparers(stages: Sequence[Estimator | UnavailableStage]) -> tuple[Preparing, ...]:
    """Each stage with work to do ahead of a repair, in order; for a stage built on networks
    (it has ``networks()``), each of its networks that has, once however many stages of the
    chain are built on it."""
    found: dict[int, Preparing] = {}
    for stage in stages:
        networks: Callable[[], Sequence[Estimator]] | None = getattr(stage, "networks", None)
        for target in (stage,) if networks is None else networks():
            if isinstance(target, Preparing) and target.prepares:
                found.setdefault(id(target), target)
    return tuple(found.values())


def load_stages(
    order: Sequence[str], models_dir: Path | None = None, geometry: BeamGeometry | None = None
) -> list[Estimator | UnavailableStage]:
    """The stages named in ``order``; one whose model cannot be used comes back unavailable.

    Each disabled stage is logged once (``repair.stage_disabled``). Unknown
    or repeated names raise :class:`ConfigError` listing them all.
    ``geometry`` is the DVL's (the constrained stage needs it); by default
    the shipped models' (the Snapir paper layout).
    """
    return load_chain_stages(order, models_dir, geometry)[0]


def load_chain_stages(
    order: Sequence[str], models_dir: Path | None = None, geometry: BeamGeometry | None = None
) -> tuple[list[Estimator | UnavailableStage], ShadowPriors]:
    """(:func:`load_stages`, the shadow priors of the manifest: its ``age_beam_rmse`` and
    ``age_scaled_rmse`` tables, pooled and by interval, and their agitation floor)."""
    if problems := order_problems(order):
        raise ConfigError(problems)
    directory = shipped_models_dir() if models_dir is None else models_dir
    manifest: Manifest | None
    try:
        manifest, manifest_error = read_manifest(directory), ""
    except ModelError as err:
        manifest, manifest_error = None, str(err)
    ctx = LoadContext(
        directory, manifest, manifest_error, paper_geometry() if geometry is None else geometry
    )
    _warn_geometry(ctx, order)
    stages: list[Estimator | UnavailableStage] = []
    for name in order:
        try:
            stages.append(REGISTRY[name].build(name, ctx))
        except ModelError as err:
            log.warning(
                "repair.stage_disabled",
                stage=name,
                path=str(ctx.model_path(name)),
                reason=str(err),
            )
            stages.append(UnavailableStage(name, str(err)))
    return stages, ShadowPriors() if manifest is None else manifest.shadow_priors()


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
    shadow: ShadowSettings | None = None,
) -> RepairChain:
    """The chain of the stages named in ``order`` (see :func:`load_stages`), with the
    manifest's shadow priors."""
    stages, priors = load_chain_stages(order, models_dir, geometry)
    return RepairChain(
        stages,
        budget_s,
        runner,
        clock=clock,
        max_beam_speed=max_beam_speed,
        reserve_s=reserve_s,
        shadow=shadow,
        priors=priors,
    )
