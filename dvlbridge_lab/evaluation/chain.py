"""The repair chain as deployed, shadow scoring included, under both protocols.

Each recording gets a fresh chain (a vehicle's own shadow state). The
recording is walked once, sample by sample; at sample k the chain has
observed, through :meth:`~dvlbridge.repair.shadow.ShadowScorer.observe`,
exactly the measured samples before k, and then:

* **paper**: it repairs sample k for each of the six pairs, the history the
  N measured samples before it;
* **outage**: when an outage of a duration starts at k (the same schedule as
  :func:`~dvlbridge_lab.evaluation.protocols.outage_protocol`), it repairs the
  outage for each pair, its history holding its own repairs, its shadow state
  frozen (no measured sample arrives during a dropout).

The chain runs its stages inline on a clock that never advances: its
budget is the daemon's business, not the evaluation's. Sample k is
observed only after every repair of it, so the shadow state never holds
the ground truth of what is evaluated. Samples before ``first`` are
observed only (warm-up), not evaluated.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from dvlbridge.geometry import BeamGeometry
from dvlbridge.repair.base import HISTORY, PAIRS, Array, RepairRequest
from dvlbridge.repair.chain import RepairChain, RepairResult
from dvlbridge_lab.evaluation.protocols import (
    OUTAGE_DURATIONS,
    Repairs,
    Row,
    StageReport,
    collect,
    masked,
    outage_samples,
    outage_starts,
    repair_row,
    stage_report,
)
from dvlbridge_lab.training.dataset import Recording

#: The evaluated stage's name in reports.
CHAIN = "chain"


class ChainFailedError(Exception):
    """No stage of the chain answered (every one unavailable or failing)."""


def _repair(
    chain: RepairChain, history: Array, beams: Array, pair: tuple[int, int], time_s: float
) -> tuple[Array, float]:
    request = RepairRequest(history=history, beams=masked(beams, pair), missing=pair)
    result = chain.repair(request, time_s)
    if not isinstance(result, RepairResult):
        raise ChainFailedError(f"the chain failed: {result.attempts}")
    return result.beams, result.beam_sigma


def _outage(
    chain: RepairChain,
    geometry: BeamGeometry,
    rec: Recording,
    times: Array,
    pair: tuple[int, int],
    *,
    span: range,
) -> list[Row]:
    history = rec.beams[span.start - HISTORY : span.start].copy()
    rows = []
    for k in span:
        out, sigma = _repair(chain, history, rec.beams[k], pair, float(times[k]))
        history = np.vstack([history[1:], out])
        rows.append(repair_row(geometry, out, rec.velocity[k], pair, sigma))
    return rows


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
    times: Array = np.arange(len(rec.beams), dtype=np.float64) * interval_s
    samples = {str(d): outage_samples(d, interval_s) for d in durations}
    starts = {d: set(outage_starts(len(rec.beams), m, first=first)) for d, m in samples.items()}
    paper: dict[tuple[int, int], list[Row]] = {p: [] for p in PAIRS}
    outage: dict[str, dict[tuple[int, int], list[Row]]] = {
        d: {p: [] for p in PAIRS} for d in samples
    }
    for k in range(len(rec.beams)):
        if k >= max(HISTORY, first):
            for p in PAIRS:
                out, sigma = _repair(
                    chain, rec.beams[k - HISTORY : k], rec.beams[k], p, float(times[k])
                )
                paper[p].append(repair_row(geometry, out, rec.velocity[k], p, sigma))
        for d, m in samples.items():
            if k in starts[d]:
                for p in PAIRS:
                    outage[d][p] += _outage(chain, geometry, rec, times, p, span=range(k, k + m))
        chain.shadow.observe(float(times[k]), rec.beams[k]).run()
    return (
        {p: collect(r) for p, r in paper.items()},
        {d: {p: collect(r) for p, r in by_pair.items()} for d, by_pair in outage.items()},
    )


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
    paper = {p: Repairs.concatenate([pp[p] for pp, _ in parts]) for p in PAIRS}
    outage = {
        str(d): {p: Repairs.concatenate([oo[str(d)][p] for _, oo in parts]) for p in PAIRS}
        for d in durations
    }
    return stage_report(paper, outage)
