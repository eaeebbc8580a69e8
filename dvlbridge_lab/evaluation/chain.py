"""The repair chain as deployed, shadow scoring included, under both protocols.

The chain runs inside the daemon's own :class:`~dvlbridge.pipeline.Pipeline`:
each sample becomes the ensemble firmware-sim would send
(:func:`firmware_sim.synth.make_ensemble`, so the beams carry PD0's 1 mm/s
quantisation), and what is scored is the velocity and covariance the bridge
would send with it. Each recording gets a fresh pipeline and chain (a
vehicle's own shadow state). The recording is walked once; at sample k the
pipeline has handled exactly the measured samples before k, their shadow
rounds run to the end, and then:

* **paper**: it repairs sample k for each of the six pairs, the history the
  N measured samples before it;
* **outage**: when an outage of a duration starts at k (the same schedule as
  :func:`~dvlbridge_lab.evaluation.protocols.outage_protocol`), it handles the
  outage for each pair, its history holding its own repairs, its shadow state
  frozen (no measured sample arrives during a dropout).

After each what-if the pipeline goes back to its saved state
(:meth:`~dvlbridge.pipeline.Pipeline.save`), and sample k is handled as
measured only after every repair of it, so the shadow state never holds the
ground truth of what is evaluated. The chain's stages run inline on a clock
that never advances: the budget is the daemon's business, not the
evaluation's. Samples before ``first`` are handled only (warm-up), not
evaluated.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from dvlbridge.config import AttitudeConfig, Config, DvlConfig
from dvlbridge.geometry import BeamGeometry
from dvlbridge.mavlink_out import MavlinkEncoder
from dvlbridge.pipeline import Outputs, Pipeline
from dvlbridge.repair.base import HISTORY, PAIRS, Array, Estimator, masked_beams
from dvlbridge.repair.chain import (
    DEFAULT_BUDGET_S,
    InlineStageRunner,
    RepairChain,
    RepairResult,
    UnavailableStage,
)
from dvlbridge.repair.shadow import ShadowPriors, ShadowSettings
from dvlbridge_lab.evaluation.protocols import (
    OUTAGE_DURATIONS,
    Repairs,
    Row,
    StageReport,
    collect,
    outage_samples,
    outage_starts,
    stage_report,
)
from dvlbridge_lab.training.dataset import Recording
from firmware_sim.synth import make_ensemble

#: The evaluated stage's name in reports.
CHAIN = "chain"
#: The beam history survives gaps of this many sample intervals (the configured default
#: at least): a recording's own interval never breaks it.
HISTORY_GAP_INTERVALS = 2.5
#: Arrival of an ensemble's bytes after its RTC time (any constant: the clock mapping only).
ARRIVAL_DELAY_US = 20_000


class ChainFailedError(Exception):
    """No velocity came out of the pipeline for a repair (every stage unavailable or failing)."""


def chain_factory(
    stages: Sequence[Estimator | UnavailableStage],
    priors: ShadowPriors,
    settings: ShadowSettings | None = None,
) -> Callable[[], RepairChain]:
    """Fresh chains of ``stages`` with shadow scoring and ``priors``, each with its own shadow
    state, run inline on a clock that never advances (the module docstring says why)."""
    shadow = settings or ShadowSettings()
    return lambda: RepairChain(
        stages,
        DEFAULT_BUDGET_S,
        InlineStageRunner(),
        clock=lambda: 0.0,
        shadow=shadow,
        priors=priors,
    )


def _pipeline(chain: RepairChain, geometry: BeamGeometry, interval_s: float) -> Pipeline:
    """The daemon's pipeline for a DVL of ``geometry``, rotated by the DVL's own attitude."""
    gap = max(DvlConfig().max_history_gap_s, HISTORY_GAP_INTERVALS * interval_s)
    dvl = DvlConfig(
        layout=geometry.layout, beam_angle_deg=geometry.beam_angle_deg, max_history_gap_s=gap
    )
    config = Config(dvl=dvl, attitude=AttitudeConfig(source="dvl"))
    mav = config.mavlink
    return Pipeline(config, chain, MavlinkEncoder(mav.system_id, mav.component_id))


class _Walk:
    """One recording through one pipeline: samples as ensembles, repairs scored."""

    def __init__(
        self, pipeline: Pipeline, geometry: BeamGeometry, rec: Recording, interval_s: float
    ) -> None:
        self.pipeline = pipeline
        self.geometry = geometry
        self.rec = rec
        self.times: Array = np.arange(len(rec.beams), dtype=np.float64) * interval_s

    def _handle(self, k: int, beams: Array) -> Outputs:
        ensemble = make_ensemble(k, float(self.times[k]), beams, (0.0, 0.0, 0.0))
        arrival_us = round(ensemble.variable.time.timestamp() * 1e6) + ARRIVAL_DELAY_US
        return self.pipeline.handle(ensemble, arrival_us, float(self.times[k]))

    def measured(self, k: int) -> None:
        """Sample k as measured; its shadow round runs to the end."""
        self._handle(k, self.rec.beams[k])
        if (work := self.pipeline.shadow_round()) is not None:
            work.run()

    def repaired(self, k: int, pair: tuple[int, int]) -> tuple[Row, str]:
        """Sample k with ``pair`` missing, scored against the truth, and the stage that
        answered."""
        outputs = self._handle(k, masked_beams(self.rec.beams[k], pair))
        estimate, result = outputs.estimate, outputs.repair
        if estimate is None or not isinstance(result, RepairResult):
            attempts = None if result is None else result.attempts
            raise ChainFailedError(
                f"sample {k}: no repaired velocity ({outputs.reason}; {attempts})"
            )
        truth = self.rec.velocity[k]
        error = estimate.body.velocity - truth
        missing = list(pair)
        beam_error = result.beams[missing] - self.geometry.matrix[missing] @ truth
        nees = float(error @ np.linalg.solve(estimate.body.covariance, error))
        return (estimate.body.velocity, truth, beam_error, nees), result.stage


def chain_recording(
    chain: RepairChain,
    geometry: BeamGeometry,
    rec: Recording,
    interval_s: float,
    durations: Sequence[int] = OUTAGE_DURATIONS,
    *,
    first: int = 0,
) -> tuple[dict[tuple[int, int], Repairs], dict[str, dict[tuple[int, int], Repairs]]]:
    """(paper repairs per pair, outage repairs per duration and pair) of one recording."""
    if chain.shadow is None:
        raise ValueError("the chain is evaluated with its shadow scoring")
    pipeline = _pipeline(chain, geometry, interval_s)
    walk = _Walk(pipeline, geometry, rec, interval_s)
    samples = {str(d): outage_samples(d, interval_s) for d in durations}
    starts = {d: set(outage_starts(len(rec.beams), m, first=first)) for d, m in samples.items()}
    paper: dict[tuple[int, int], list[tuple[Row, str]]] = {p: [] for p in PAIRS}
    outage: dict[str, dict[tuple[int, int], list[tuple[Row, str]]]] = {
        d: {p: [] for p in PAIRS} for d in samples
    }
    paper_at: list[int] = []
    outage_at: dict[str, list[int]] = {d: [] for d in samples}
    for k in range(len(rec.beams)):
        saved = pipeline.save()
        if k >= max(HISTORY, first):
            paper_at.append(k)
            for p in PAIRS:
                paper[p].append(walk.repaired(k, p))
                pipeline.restore(saved)
        for d, m in samples.items():
            if k in starts[d]:
                outage_at[d] += [k] * m
                for p in PAIRS:
                    outage[d][p] += [walk.repaired(j, p) for j in range(k, k + m)]
                    pipeline.restore(saved)
        walk.measured(k)
    return (
        {p: _collect(r, paper_at) for p, r in paper.items()},
        {
            d: {p: _collect(r, outage_at[d]) for p, r in by_pair.items()}
            for d, by_pair in outage.items()
        },
    )


def _collect(answered: Sequence[tuple[Row, str]], blocks: Sequence[int]) -> Repairs:
    rows = [row for row, _ in answered]
    return collect(rows, blocks, answered_by=[stage for _, stage in answered])


def evaluate_chain(
    make_chain: Callable[[], RepairChain],
    recordings: Sequence[Recording],
    geometry: BeamGeometry,
    durations: Sequence[int] = OUTAGE_DURATIONS,
    *,
    intervals: Sequence[float] | None = None,
    first: int = 0,
) -> StageReport:
    """The chain's report over ``recordings``, each with a fresh chain from ``make_chain``."""
    steps = intervals or [1.0] * len(recordings)
    parts = [
        chain_recording(make_chain(), geometry, rec, dt, durations, first=first)
        for rec, dt in zip(recordings, steps, strict=True)
    ]
    paper = {p: Repairs.across([pp[p] for pp, _ in parts]) for p in PAIRS}
    outage = {
        str(d): {p: Repairs.across([oo[str(d)][p] for _, oo in parts]) for p in PAIRS}
        for d in durations
    }
    return stage_report(paper, outage)
