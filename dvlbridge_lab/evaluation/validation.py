"""The deployed chain against the single stages on validation (``dvlbridge eval --validation``).

Every validation tail (:func:`~dvlbridge_lab.training.priors.validation_tails`:
the last 20 % of trajectories 1-11, as recorded and resampled at 0.5 s and 2 s)
is scored on its own:

* each single stage on the tail, by :func:`~dvlbridge_lab.evaluation.protocols.evaluate_stage`,
  the recording's first 80 % its measured past (the history before the tail's first
  evaluated sample, and the mean heave its requests carry), as a bridge running since the
  recording began would have it;
* the chain with its shadow scoring, fresh for each tail, warmed on the recording's
  first 80 % (observed only) and evaluated on the same samples of the tail
  (:func:`~dvlbridge_lab.evaluation.chain.chain_recording`);
* with ``priors="loro"``, the chain's shadow priors for trajectory k are measured
  on the other trajectories' tails only (every sampling interval), so no prior has
  seen the recording it is used on; with ``"none"``, it has none (every stage's
  prior is its age-blind ``beam_sigma``, used for sigma only).

Reported per tail: each estimator's vector RMSE (mean of the six pairs) and
calibration per protocol, and the chain's ratio to the best single stage; for the
calibrations and the ratio, also their interval over the tail's what-ifs drawn again
(:mod:`~dvlbridge_lab.evaluation.uncertainty`), and the summary counts the cells
whose interval lies wholly outside the target: those that miss it whatever
what-ifs of the recording had been drawn.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from dvlbridge.geometry import BeamGeometry
from dvlbridge.repair.base import Estimator
from dvlbridge.repair.shadow import ShadowPriors, ShadowSettings
from dvlbridge_lab.evaluation.chain import CHAIN, chain_factory, evaluate_chain
from dvlbridge_lab.evaluation.protocols import PROTOCOLS, StageReport, evaluate_stage
from dvlbridge_lab.evaluation.uncertainty import LEVEL, Interval, outside, ratio_interval
from dvlbridge_lab.training.priors import Tail, shadow_priors, tail_errors

Priors = Literal["loro", "none"]
#: The chain's target: at most this times the best single stage, per recording.
RATIO_TARGET = 1.05
#: The calibration target range.
CALIBRATION_RANGE = (0.7, 1.4)


def vector_rmse(report: StageReport) -> dict[str, float | None]:
    """Vector RMSE per protocol (``None``: no outage that long fits)."""
    outage = {k: None if m is None else m.vector_rmse for k, m in report.outage.items()}
    return {"paper": report.mean.vector_rmse} | outage


def calibration(report: StageReport) -> dict[str, float | None]:
    return {"paper": report.calibration} | dict(report.outage_calibration)


def loro_priors(
    stages: Sequence[Estimator],
    tails: Sequence[Tail],
    geometry: BeamGeometry,
    settings: ShadowSettings,
) -> list[ShadowPriors]:
    """For each tail, the priors measured on the tails of the other trajectories (with the
    agitation floor of ``settings``)."""
    floor = settings.agitation_floor_m_s
    per_tail = [tail_errors(stages, tail, geometry, floor) for tail in tails]
    out = []
    for t in tails:
        others = [(o, r) for o, r in zip(tails, per_tail, strict=True) if o.number != t.number]
        out.append(shadow_priors([o for o, _ in others], [r for _, r in others]))
    return out


def held_out(
    stages: Sequence[Estimator],
    tails: Sequence[Tail],
    number: int,
    geometry: BeamGeometry,
    settings: ShadowSettings,
) -> list[TailScores]:
    """The chain of ``stages`` and each of them on trajectory ``number``'s tails, the
    chain's priors measured on the other trajectories' tails (leave-one-recording-out
    with networks that never saw ``number``)."""
    held = [t for t in tails if t.number == number]
    others = [t for t in tails if t.number != number]
    floor = settings.agitation_floor_m_s
    priors = shadow_priors(others, [tail_errors(stages, t, geometry, floor) for t in others])
    return _scored(stages, stages, held, geometry, settings=settings, priors=[priors] * len(held))


def chain_reports(
    stages: Sequence[Estimator],
    tails: Sequence[Tail],
    geometry: BeamGeometry,
    settings: ShadowSettings,
    priors: Sequence[ShadowPriors],
) -> list[StageReport]:
    """The chain of ``stages`` on each tail, with that tail's priors."""

    return [
        evaluate_chain(
            chain_factory(stages, p, settings),
            [t.recording],
            geometry,
            intervals=[t.interval_s],
            first=t.first_scored,
        )
        for t, p in zip(tails, priors, strict=True)
    ]


def stage_reports(
    stages: Sequence[Estimator], tails: Sequence[Tail], geometry: BeamGeometry
) -> list[dict[str, StageReport]]:
    """Each single stage on each tail: the same samples as the chain's, the recording's first
    80 % their measured past (the beam history and the mean heave)."""
    return [
        {
            s.name: evaluate_stage(
                s, [t.recording], geometry, intervals=[t.interval_s], first=t.first_scored
            )
            for s in stages
        }
        for t in tails
    ]


@dataclass(frozen=True)
class TailScores:
    """One tail's chain and single-stage scores, and the chain's ratio to the best stage."""

    number: int
    variant: str
    rmse: dict[str, dict[str, float | None]]  # estimator -> protocol -> vector RMSE
    calibration: dict[str, dict[str, float | None]]
    best: dict[str, str]  # protocol -> the best single stage
    ratio: dict[str, float | None]  # protocol -> chain / best single stage
    calibration_interval: dict[str, dict[str, Interval | None]]
    ratio_interval: dict[str, Interval | None]  # the best stage found again in each draw
    #: protocol -> each stage that answered the chain's repairs: its share of them
    answered_by: dict[str, dict[str, float]]

    def as_json(self) -> dict[str, Any]:
        return {
            "trajectory": self.number,
            "variant": self.variant,
            "vector_rmse": self.rmse,
            "calibration": self.calibration,
            "best": self.best,
            "ratio": self.ratio,
            "calibration_interval": self.calibration_interval,
            "ratio_interval": self.ratio_interval,
            "chain_answered_by": self.answered_by,
        }


def tail_scores(tail: Tail, chain: StageReport, stages: Mapping[str, StageReport]) -> TailScores:
    rmse = {CHAIN: vector_rmse(chain)} | {n: vector_rmse(r) for n, r in stages.items()}
    best: dict[str, str] = {}
    ratio: dict[str, float | None] = {}
    spread: dict[str, Interval | None] = {}
    for p in PROTOCOLS:
        fitted: dict[str, float] = {
            n: v for n, by in rmse.items() if n != CHAIN and (v := by[p]) is not None
        }
        chain_value = rmse[CHAIN][p]
        if not fitted or chain_value is None:
            ratio[p] = spread[p] = None
            continue
        best[p] = min(fitted, key=fitted.__getitem__)
        ratio[p] = chain_value / fitted[best[p]]
        spread[p] = ratio_interval(chain.blocks[p], {n: stages[n].blocks[p] for n in fitted})
    reports = {CHAIN: chain} | dict(stages)
    cal = {n: calibration(r) for n, r in reports.items()}
    cal_spread = {n: r.calibration_interval() for n, r in reports.items()}
    return TailScores(
        tail.number, tail.variant, rmse, cal, best, ratio, cal_spread, spread, chain.answered_by
    )


def summary(scores: Sequence[TailScores]) -> dict[str, Any]:
    """Per variant: recordings within the ratio target and the worst ratio per protocol;
    every estimator's mean vector RMSE and calibration over the recordings, and how many
    (recording, protocol) calibrations fall in :data:`CALIBRATION_RANGE`."""
    out: dict[str, Any] = {}
    for variant in dict.fromkeys(s.variant for s in scores):
        rows = [s for s in scores if s.variant == variant]
        ratios = {p: [r for s in rows if (r := s.ratio[p]) is not None] for p in PROTOCOLS}
        estimators = list(rows[0].rmse)
        out[variant] = {
            "within": {p: sum(r <= RATIO_TARGET for r in v) for p, v in ratios.items()},
            "recordings": {p: len(v) for p, v in ratios.items()},
            "worst": {p: max(v, default=None) for p, v in ratios.items()},
            "clearly_above": {
                p: sum(
                    i is not None and i[0] > RATIO_TARGET
                    for i in (s.ratio_interval[p] for s in rows)
                )
                for p in PROTOCOLS
            },
            "mean_vector_rmse": {e: _means(rows, e, "rmse") for e in estimators},
            "mean_calibration": {e: _means(rows, e, "calibration") for e in estimators},
            "calibration_in_range": {e: _in_range(rows, e) for e in estimators},
            "calibration_clearly_out": {e: _clearly_out(rows, e) for e in estimators},
            "chain_answered_by": {p: _mean_shares(rows, p) for p in PROTOCOLS},
        }
    return out


def _mean_shares(rows: Sequence[TailScores], protocol: str) -> dict[str, float]:
    """Each stage's share of the chain's repairs in ``protocol``, the mean over the rows that
    scored it (a stage that did not answer in a row counts 0 there), the largest first."""
    scored = [s.answered_by[protocol] for s in rows if protocol in s.answered_by]
    names = {name for shares in scored for name in shares}
    means = {n: sum(shares.get(n, 0.0) for shares in scored) / len(scored) for n in names}
    return dict(sorted(means.items(), key=lambda item: -item[1]))


def _means(rows: Sequence[TailScores], estimator: str, field: str) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for p in PROTOCOLS:
        values = [v for s in rows if (v := getattr(s, field)[estimator][p]) is not None]
        out[p] = float(np.mean(values)) if values else None
    return out


def _in_range(rows: Sequence[TailScores], estimator: str) -> list[int]:
    """[calibrations in range, calibrations] over the rows' protocols."""
    low, high = CALIBRATION_RANGE
    values = [v for s in rows for v in s.calibration[estimator].values() if v is not None]
    return [sum(low <= v <= high for v in values), len(values)]


def _clearly_out(rows: Sequence[TailScores], estimator: str) -> int:
    """Calibrations whose interval lies wholly outside the range, over the rows' protocols."""
    return sum(
        outside(i, *CALIBRATION_RANGE)
        for s in rows
        for i in s.calibration_interval[estimator].values()
        if i is not None
    )


def validate(
    chain_stages: Sequence[Estimator],
    stages: Sequence[Estimator],
    tails: Sequence[Tail],
    geometry: BeamGeometry,
    *,
    settings: ShadowSettings,
    priors: Priors,
) -> list[TailScores]:
    """Every tail's scores: the chain of ``chain_stages`` against each of ``stages``."""
    tail_priors = (
        loro_priors(chain_stages, tails, geometry, settings)
        if priors == "loro"
        else [ShadowPriors() for _ in tails]
    )
    return _scored(chain_stages, stages, tails, geometry, settings=settings, priors=tail_priors)


def _scored(
    chain_stages: Sequence[Estimator],
    stages: Sequence[Estimator],
    tails: Sequence[Tail],
    geometry: BeamGeometry,
    *,
    settings: ShadowSettings,
    priors: Sequence[ShadowPriors],
) -> list[TailScores]:
    """Each tail's chain (with that tail's priors) against each single stage."""
    chains = chain_reports(chain_stages, tails, geometry, settings, priors)
    singles = stage_reports(stages, tails, geometry)
    return [tail_scores(*row) for row in zip(tails, chains, singles, strict=True)]


def _most(shares: Mapping[str, float] | None) -> str:
    """The stage with the largest share, and the share (``-``: the protocol was not scored)."""
    if not shares:
        return "-"
    name = max(shares, key=shares.__getitem__)
    return f"{name} {shares[name]:.0%}"


def _number(value: float | None, digits: int = 4) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown(scores: Sequence[TailScores]) -> str:
    """The per-recording ratio table and the mean table of every variant."""
    totals = summary(scores)
    lines: list[str] = []
    for variant, total in totals.items():
        rows = [s for s in scores if s.variant == variant]
        lines += [
            f"**Validation, {variant}: vector RMSE (m/s), mean of the six pairs; chain "
            "(ratio to the best single stage)**",
            "",
            "| recording | "
            + " | ".join(PROTOCOLS)
            + " | best stage (paper / 30) | chain answered most by (paper / 30) |",
            "|---" * (len(PROTOCOLS) + 3) + "|",
        ]
        for s in rows:
            cells = [f"{_number(s.rmse[CHAIN][p])} ({_number(s.ratio[p], 2)})" for p in PROTOCOLS]
            best = f"{s.best.get('paper', '-')} / {s.best.get(PROTOCOLS[-1], '-')}"
            most = " / ".join(_most(s.answered_by.get(p)) for p in ("paper", PROTOCOLS[-1]))
            lines.append(f"| {s.number} | " + " | ".join(cells) + f" | {best} | {most} |")
        within = [
            f"{total['within'][p]} of {total['recordings'][p]}, worst "
            f"{_number(total['worst'][p], 2)}"
            for p in PROTOCOLS
        ]
        above = [f"{total['clearly_above'][p]}" for p in PROTOCOLS]
        lines += [
            f"| within {RATIO_TARGET} | " + " | ".join(within) + " | | |",
            f"| above {RATIO_TARGET}, {LEVEL:.0%} interval wholly | "
            + " | ".join(above)
            + " | | |",
            "",
        ]
        lines += [
            f"**Validation, {variant}: mean over recordings, vector RMSE and calibration**",
            "",
            "| estimator | "
            + " | ".join(PROTOCOLS)
            + " | calibration "
            + " / ".join(PROTOCOLS)
            + f" | calibration in {CALIBRATION_RANGE[0]}-{CALIBRATION_RANGE[1]}"
            + f" | out, {LEVEL:.0%} interval wholly |",
            "|---" * (len(PROTOCOLS) + 4) + "|",
        ]
        for name, means in total["mean_vector_rmse"].items():
            cal = total["mean_calibration"][name]
            inside, count = total["calibration_in_range"][name]
            lines.append(
                f"| {name} | "
                + " | ".join(_number(means[p]) for p in PROTOCOLS)
                + " | "
                + " / ".join(_number(cal[p], 2) for p in PROTOCOLS)
                + f" | {inside} of {count} | {total['calibration_clearly_out'][name]} |"
            )
        lines.append("")
    return "\n".join(lines)
