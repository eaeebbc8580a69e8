"""Shadow scoring: per-stage errors by pair and outage age, the trust rule, the sigma."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from structlog.testing import capture_logs

from dvlbridge import config as config_module
from dvlbridge.frames import BottomTrack, Ensemble, FixedLeader, VariableLeader
from dvlbridge.geometry import BeamGeometry, Layout
from dvlbridge.mavlink_out import MavlinkEncoder
from dvlbridge.pipeline import Pipeline, ensemble_time_s
from dvlbridge.repair.base import (
    HISTORY,
    PAIRS,
    Array,
    Estimator,
    Outcome,
    RepairRequest,
    estimate_many,
)
from dvlbridge.repair.chain import InlineStageRunner, RepairChain, RepairResult
from dvlbridge.repair.shadow import (
    AGITATION,
    BUCKET_LABELS,
    ShadowPriors,
    ShadowScorer,
    ShadowSettings,
    age_bucket,
    agitation,
    drift,
)


@dataclass(frozen=True)
class Offset:
    """The last history value of each missing beam, plus a fixed error."""

    name: str
    offset: float
    beam_sigma: float = 0.05
    inline: bool = True

    def estimate(self, request: RepairRequest) -> Array:
        out = request.beams.copy()
        missing = list(request.missing)
        out[missing] = request.history[-1, missing] + self.offset
        return out


@dataclass(frozen=True)
class Failing:
    name: str = "failing"
    beam_sigma: float = 0.05
    inline: bool = True

    def estimate(self, request: RepairRequest) -> Array:
        raise RuntimeError("broken model")


BEAMS = np.array([1.0, 0.5, -0.5, -1.0])
PAPER = BeamGeometry.create("paper", 20.0)
COS_BEAM = math.cos(math.radians(20.0))
T0 = datetime(2022, 6, 8, 12, 0, tzinfo=UTC)


def feed(scorer: ShadowScorer, n: int, start: float = 0.0) -> None:
    for k in range(n):
        scorer.observe(start + k, BEAMS.copy()).run()


def test_age_buckets() -> None:
    assert [age_bucket(a) for a in (0.5, 1.0, 1.5, 2.0, 5.0, 6.0, 10.0, 11.0, 30.0, 300.0)] == [
        0,
        0,
        0,
        1,
        1,
        2,
        2,
        3,
        3,
        3,
    ]
    assert len(BUCKET_LABELS) == 4


def test_prior_until_enough_samples_then_the_measured_error() -> None:
    scorer = ShadowScorer([Offset("a", 0.03, beam_sigma=0.2)])
    assert scorer.rmse("a", PAIRS[0], 1.0) == pytest.approx(0.2)  # no sample yet: the prior
    feed(scorer, 200)
    for pair in PAIRS:
        assert scorer.rmse("a", pair, 1.0) == pytest.approx(0.03)
        for age in (1.0, 3.0, 8.0, 20.0):
            assert scorer.samples("a", pair, age) >= ShadowSettings().prior_samples


def test_a_worse_stage_is_untrusted_only_once_shown() -> None:
    bad, good = Offset("bad", 0.05), Offset("good", 0.01)
    scorer = ShadowScorer([bad, good])
    feed(scorer, 4)
    assert scorer.untrusted(PAIRS[0], 1.0) == frozenset()  # start-up: no evidence yet
    feed(scorer, 200, start=4.0)
    assert all(scorer.untrusted(p, a) == {"bad"} for p in PAIRS for a in (1.0, 8.0, 20.0))
    # the order decides who may be skipped: a better first stage never is, nor the last one
    reverse = ShadowScorer([good, bad])
    feed(reverse, 200)
    assert reverse.untrusted(PAIRS[0], 1.0) == frozenset()


def test_close_errors_stay_trusted() -> None:
    scorer = ShadowScorer([Offset("a", 0.0102), Offset("b", 0.01)])
    feed(scorer, 300)
    assert scorer.untrusted(PAIRS[0], 1.0) == frozenset()  # within the margin


def test_the_shadow_margin_decides_on_shown_evidence_and_the_margin_on_priors() -> None:
    stages = [Offset("a", 0.0115), Offset("b", 0.01)]  # a's shadow RMSE: 1.15 times b's
    tight = ShadowScorer(stages, settings=ShadowSettings(shadow_margin=1.1))
    feed(tight, 300)
    assert tight.untrusted(PAIRS[0], 1.0) == {"a"}
    loose = ShadowScorer(stages, settings=ShadowSettings(margin=1.1, shadow_margin=1.2))
    feed(loose, 300)
    assert loose.untrusted(PAIRS[0], 1.0) == frozenset()


def test_compared_with_any_later_trusted_stage() -> None:
    first, middle, last = Offset("first", 0.03), Offset("middle", 0.06), Offset("last", 0.01)
    scorer = ShadowScorer([first, middle, last])
    feed(scorer, 200)
    assert scorer.untrusted(PAIRS[2], 1.0) == {"first", "middle"}


#: Validation priors per age bucket (1, 2-5, 6-10, 11-30 s): "net" is the better stage one
#: step ahead and drifts in long outages; "model" holds.
PRIORS = {"net": (0.01, 0.02, 0.05, 0.2), "model": (0.015, 0.02, 0.03, 0.05)}


def test_age_priors_give_sigma_and_trust_before_any_sample() -> None:
    scorer = ShadowScorer([Offset("net", 0.01), Offset("model", -0.01)], priors=PRIORS)
    assert scorer.rmse("net", PAIRS[0], 1.0) == pytest.approx(0.01)
    assert scorer.rmse("net", PAIRS[0], 20.0) == pytest.approx(0.2)
    assert scorer.rmse("model", PAIRS[0], 20.0) == pytest.approx(0.05)
    assert scorer.untrusted(PAIRS[0], 1.0) == frozenset()  # net is the better one here
    assert scorer.untrusted(PAIRS[0], 3.0) == frozenset()  # equal priors: within the margin
    assert scorer.untrusted(PAIRS[0], 8.0) == {"net"}
    assert scorer.untrusted(PAIRS[0], 20.0) == {"net"}
    assert scorer.untrusted(PAIRS[0], math.inf) == {"net"}  # no measured ensemble yet


def test_the_priors_of_the_nearest_sampling_interval_once_it_is_known() -> None:
    # at 2 s the network drifts from the first sample on; at 0.5 s it holds to 10 s
    slow = {"net": (0.1, 0.2, 0.2, 0.3), "model": (0.05,) * 4}
    fast = {"net": (0.01, 0.02, 0.03, 0.2), "model": (0.05,) * 4}
    priors = ShadowPriors(PRIORS, {0.5: fast, 2.0: slow})
    scorer = ShadowScorer([Offset("net", 0.01), Offset("model", -0.01)], priors=priors)
    assert scorer.prior_interval_s is None  # no interval yet: every interval pooled
    assert scorer.untrusted(PAIRS[0], 8.0) == {"net"}
    assert scorer.rmse("net", PAIRS[0], 8.0) == pytest.approx(0.05)
    for k in range(4):  # samples 0.6 s apart: nearer 0.5 s than 2 s
        scorer.observe(0.6 * k, BEAMS.copy())
    assert scorer.prior_interval_s == 0.5
    assert scorer.untrusted(PAIRS[0], 8.0) == frozenset()  # a verdict of the new priors
    assert scorer.rmse("net", PAIRS[0], 8.0) == pytest.approx(0.03)
    for k in range(1, 10):  # the vehicle now samples every 1.5 s
        scorer.observe(1.8 + 1.5 * k, BEAMS.copy())
    assert scorer.prior_interval_s == 2.0
    assert scorer.untrusted(PAIRS[0], 1.0) == {"net"}
    scorer.observe(13.5 + 4.0, BEAMS.copy())  # one late ensemble does not move the median
    assert scorer.prior_interval_s == 2.0
    assert ShadowPriors(PRIORS).nearest(1.0) is None  # no interval measured: the pooled ones


def test_the_prior_decides_while_the_shadow_cannot_tell_the_stages_apart() -> None:
    # errors of equal size and opposite sign (exact in binary): the paired difference is
    # zero, never significant
    scorer = ShadowScorer([Offset("net", 2**-8), Offset("model", -(2**-8))], priors=PRIORS)
    feed(scorer, 300)
    assert scorer.rmse("net", PAIRS[0], 20.0) == pytest.approx(scorer.rmse("model", PAIRS[0], 20.0))
    assert scorer.rmse("net", PAIRS[0], 20.0) < 0.2  # sigma: the shadow's, not the prior
    assert scorer.untrusted(PAIRS[0], 20.0) == {"net"}
    assert scorer.untrusted(PAIRS[0], 1.0) == frozenset()


def test_significant_shadow_evidence_overrules_the_prior() -> None:
    # the vehicle's data says otherwise: net is ten times better at every age
    scorer = ShadowScorer([Offset("net", 0.001), Offset("model", 0.01)], priors=PRIORS)
    assert scorer.untrusted(PAIRS[0], 20.0) == {"net"}
    feed(scorer, 300)
    assert scorer.untrusted(PAIRS[0], 20.0) == frozenset()
    # and the other way round: worse by the shadow where the prior says better
    worse = ShadowScorer([Offset("net", 0.05), Offset("model", 0.01)], priors=PRIORS)
    feed(worse, 300)
    assert worse.untrusted(PAIRS[0], 1.0) == {"net"}


def test_a_stage_without_a_prior_is_not_untrusted_by_one() -> None:
    scorer = ShadowScorer(
        [Offset("net", 0.01, beam_sigma=0.3), Offset("model", 0.01)],
        priors={"model": PRIORS["model"]},
    )
    assert scorer.untrusted(PAIRS[0], 20.0) == frozenset()
    assert scorer.rmse("net", PAIRS[0], 20.0) == pytest.approx(0.3)  # its beam_sigma


@pytest.mark.parametrize(
    "prior", [(0.1, 0.2, 0.3), (0.1, 0.2, 0.3, -1.0), (0.1, 0.2, 0.3, math.nan)]
)
def test_a_malformed_prior_is_refused(prior: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="one positive RMSE per age bucket"):
        ShadowScorer([Offset("a", 0.01)], priors={"a": prior})


@dataclass
class Switching:
    """An error of ``before`` until ``switch_s``, then ``after`` (a vehicle that changed)."""

    name: str
    before: float
    after: float
    switch_s: float
    now: list[float]
    beam_sigma: float = 0.05
    inline: bool = True

    def estimate(self, request: RepairRequest) -> Array:
        offset = self.before if self.now[0] < self.switch_s else self.after
        return Offset(self.name, offset).estimate(request)


def test_forgetting_follows_a_change() -> None:
    now = [0.0]
    changing = Switching("changing", 0.05, 0.001, 300.0, now)
    scorer = ShadowScorer([changing, Offset("steady", 0.01)], ShadowSettings(forget_s=60.0))
    for k in range(900):
        now[0] = float(k)
        scorer.observe(float(k), BEAMS.copy()).run()
        if k == 299:
            assert scorer.untrusted(PAIRS[0], 1.0) == {"changing"}
    assert scorer.untrusted(PAIRS[0], 1.0) == frozenset()
    assert scorer.rmse("changing", PAIRS[0], 1.0) == pytest.approx(0.001, rel=0.1)


def test_shadow_outages_feed_the_stage_its_own_repairs() -> None:
    # the offset accumulates in the shadow history: the error grows with the outage age
    scorer = ShadowScorer([Offset("drift", 0.01)])
    feed(scorer, 400)
    by_age = [scorer.rmse("drift", PAIRS[0], a) for a in (1.0, 3.0, 8.0, 20.0)]
    assert by_age == sorted(by_age)
    assert by_age[0] == pytest.approx(0.01)
    assert by_age[3] > 0.1  # 11-30 steps of 0.01


def test_round_steps_one_call_each_and_can_be_abandoned() -> None:
    calls: list[tuple[str, int]] = []

    def call(stage: Estimator, requests: Sequence[RepairRequest]) -> Array:
        calls.append((stage.name, len(requests)))
        return estimate_many(Offset("x", 0.01), requests)

    scorer = ShadowScorer([Offset("a", 0.01), Offset("b", 0.02)], call=call)
    for k in range(4):
        # one call per stage (its 7 targets: a one-step and six outages), then the six
        # pairs' verdicts
        assert scorer.observe(float(k), BEAMS.copy()).pending == (0 if k < 3 else 8)
    round_ = scorer.observe(4.0, BEAMS.copy())  # the unfinished round before it is abandoned
    assert scorer.abandoned == 1 and calls == []
    assert round_.step() and calls == [("a", 7)]
    round_.abandon()
    assert scorer.abandoned == 2 and scorer.rounds == 0
    scorer.observe(5.0, BEAMS.copy()).run()
    assert scorer.rounds == 1


def test_a_round_prepares_the_verdicts_of_the_next_dropout() -> None:
    priors = {"a": (0.03,) * 4, "b": (0.01,) * 4}
    scorer = ShadowScorer([Offset("a", 0.03), Offset("b", 0.01)], priors=priors)
    worked_out: list[tuple[tuple[int, int], int]] = []
    untrusted = scorer._untrusted

    def counting(pair: tuple[int, int], bucket: int) -> frozenset[str]:
        worked_out.append((pair, bucket))
        return untrusted(pair, bucket)

    scorer._untrusted = counting  # type: ignore[method-assign]
    feed(scorer, 3)
    round_ = scorer.observe(3.0, BEAMS.copy())
    while round_.pending > len(PAIRS):
        round_.step()
    assert worked_out == []  # the stage calls first
    round_.run()
    assert round_.pending == 0
    assert worked_out == [(pair, 0) for pair in PAIRS]  # the age of the next ensemble: 1 s
    assert {scorer.untrusted(pair, 1.0) for pair in PAIRS} == {frozenset({"a"})}
    assert scorer.untrusted(PAIRS[0], 20.0) == frozenset({"a"})
    assert scorer.untrusted(PAIRS[0], 21.0) == frozenset({"a"})  # the same bucket: kept
    assert len(worked_out) == 7
    scorer.observe(4.0, BEAMS.copy()).run()  # new evidence: worked out again
    assert len(worked_out) == 13
    # a dropout: each repair works out the verdict of the next, one interval older
    for k in (5.0, 6.0, 7.0):  # next ages 2, 3 and 4 s: one bucket
        scorer.after_repair(PAIRS[2], k).run()
        assert worked_out[-1] == (PAIRS[2], 1)
    assert len(worked_out) == 14
    assert scorer.untrusted(PAIRS[2], 3.0) == frozenset({"a"})
    assert len(worked_out) == 14


def test_failing_stage_is_counted_not_fatal_and_gaps_restart() -> None:
    scorer = ShadowScorer([Failing(), Offset("ok", 0.01)])
    feed(scorer, 10)
    assert scorer.failures["failing"] > 0
    assert scorer.rmse("failing", PAIRS[0], 1.0) == pytest.approx(0.05)  # still its prior
    assert scorer.observe(100.0, BEAMS.copy()).pending == 0  # a gap: the history restarts
    assert scorer.age(103.5) == pytest.approx(3.5)
    with pytest.raises(ValueError, match="four measured beams"):
        scorer.observe(101.0, np.array([1.0, np.nan, 0.0, 0.0]))


def test_a_batch_fails_row_by_row_and_whole_when_it_raises_or_misshapes() -> None:
    @dataclass(frozen=True)
    class Batched(Offset):
        """Answers a batch at once; NaN for every pair but the first, or ``shape`` rows."""

        shape: int | None = None
        raises: bool = False

        def estimate_many(self, requests: Sequence[RepairRequest]) -> Array:
            if self.raises:
                raise RuntimeError("no session")
            out = np.array([self.estimate(r) for r in requests])
            for row, request in zip(out, requests, strict=True):
                if request.missing != PAIRS[0]:
                    row[list(request.missing)] = np.nan
            return out[: self.shape]

    stages = [
        Batched("nan", 0.01),
        Batched("short", 0.01, shape=3),
        Batched("raises", 0.01, raises=True),
    ]
    scorer = ShadowScorer([*stages, Offset("ok", 0.01)])
    feed(scorer, 4)  # one round of 7 requests: the one-step of pair 0 and six outages
    assert scorer.rounds == 1
    # the one-step and the outage of pair 0 were answered: five rows failed
    assert scorer.failures == {"nan": 5, "short": 7, "raises": 7, "ok": 0}
    assert scorer.samples("nan", PAIRS[0], 1.0) > 0
    assert scorer.samples("nan", PAIRS[1], 1.0) == 0


def bad_then_good() -> RepairChain:
    """A chain with shadow scoring whose first stage is five times worse than its second."""
    return RepairChain(
        [Offset("bad", 0.05), Offset("good", 0.01)],
        0.01,
        InlineStageRunner(),
        clock=lambda: 0.0,
        shadow=ShadowSettings(),
    )


def test_chain_skips_an_untrusted_stage_and_takes_its_sigma_from_the_shadow() -> None:
    chain = bad_then_good()
    assert chain.shadow is not None
    request = RepairRequest(np.tile(BEAMS, (3, 1)), np.array([np.nan, np.nan, -0.5, -1.0]), (0, 1))
    first = chain.repair(request, 1.0)
    assert isinstance(first, RepairResult) and first.stage == "bad"
    assert first.beam_sigma == pytest.approx(0.05 * math.sqrt(3.0))  # the prior, widened
    feed(chain.shadow, 200)
    result = chain.repair(request, 200.0)
    assert isinstance(result, RepairResult)
    assert [(a.stage, a.outcome) for a in result.attempts] == [
        ("bad", Outcome.UNTRUSTED),
        ("good", Outcome.OK),
    ]
    assert result.beam_sigma == pytest.approx(_student(chain.shadow, "good", 0.05, 0.01))
    assert 0.01 < result.beam_sigma < 0.02  # the shadow's error, widened a little
    assert chain.counts[("bad", Outcome.UNTRUSTED)] == 1
    # without a time the chain does not consult the shadow: every stage trusted
    plain = chain.repair(request)
    assert isinstance(plain, RepairResult) and plain.stage == "bad"


def _student(
    shadow: ShadowScorer, stage: str, prior: float, error: float, pair: tuple[int, int] = PAIRS[0]
) -> float:
    """The sigma of a stage whose shadow error is ``error`` on steady beams, its prior (no
    scaled one) ``prior``: a Student predictive with the prior worth three samples."""
    nu = shadow.sigma_samples(stage, pair, 1.0)
    return math.sqrt((3.0 * prior**2 + nu * error**2) / (nu + 1.0))


def _ensemble(n: int, drop: tuple[int, ...] = ()) -> Ensemble:
    beams = PAPER.beams(np.array([1.5, 0.2, 0.05]))
    beams[list(drop)] = np.nan
    return Ensemble(
        FixedLeader(beam_angle_byte=20),
        VariableLeader(ensemble_number=n, time=T0 + timedelta(seconds=n)),
        BottomTrack.from_si(beams, (10.0,) * 4),
    )


def test_pipeline_hands_out_shadow_rounds_and_repairs_with_their_trust() -> None:
    config = config_module.load({"port": "loop", "attitude": "dvl"}, env={})
    chain = bad_then_good()
    pipeline = Pipeline(config, chain, MavlinkEncoder(1, 197))
    for n in range(1, 201):
        outputs = pipeline.handle(_ensemble(n), n * 1_000_000, float(n))
        assert outputs.estimate is not None
        work = pipeline.shadow_round()
        assert work is not None
        work.run()
        assert pipeline.shadow_round() is None  # taken once
    assert chain.shadow is not None and chain.shadow.rounds == 200 - HISTORY
    repaired = pipeline.handle(_ensemble(201, drop=(0, 3)), 201_000_000, 201.0)
    assert isinstance(repaired.repair, RepairResult)
    assert [a.outcome for a in repaired.repair.attempts] == [Outcome.UNTRUSTED, Outcome.OK]
    assert repaired.estimate is not None
    # good's shadow RMSE, with the prior worth three of its samples
    shadow = chain.shadow
    sigma = _student(shadow, "good", 0.05, 0.01, (0, 3))
    assert repaired.estimate.body.beam_sigma == pytest.approx(sigma, rel=1e-4)
    verdict = pipeline.shadow_round()
    assert verdict is not None and verdict.pending == 1  # the next repair's verdict
    pipeline.mark_discontinuity()  # the shadows restart with the history
    pipeline.handle(_ensemble(202), 202_000_000, 202.0)
    after = pipeline.shadow_round()
    assert after is not None and after.pending == 0


def test_the_shadow_sees_an_ensemble_only_once_its_messages_are_made() -> None:
    config = config_module.load({"port": "loop", "attitude": "dvl"}, env={})
    chain = bad_then_good()
    shadow = chain.shadow
    assert shadow is not None
    pipeline = Pipeline(config, chain, MavlinkEncoder(1, 197))
    first = pipeline.handle(_ensemble(1), 1_000_000, 1.0)
    assert first.messages and shadow.last_measured_s is None
    work = pipeline.shadow_round()
    assert work is not None and shadow.last_measured_s == ensemble_time_s(_ensemble(1))
    # a caller that does not take the round: the next ensemble's receive observes it first
    pipeline.handle(_ensemble(2), 2_000_000, 2.0)
    pipeline.handle(_ensemble(3, drop=(0, 3)), 3_000_000, 3.0)
    assert shadow.last_measured_s == ensemble_time_s(_ensemble(2))
    # a discontinuity comes after the ensemble before it, which is observed first
    pipeline.handle(_ensemble(4), 4_000_000, 4.0)
    pipeline.mark_discontinuity()
    assert shadow.last_measured_s == ensemble_time_s(_ensemble(4))
    assert pipeline.shadow_round() is None


def test_the_pipeline_says_which_interval_s_priors_it_uses() -> None:
    config = config_module.load({"port": "loop", "attitude": "dvl"}, env={})
    table = {"bad": (0.05,) * 4, "good": (0.01,) * 4}
    chain = RepairChain(
        [Offset("bad", 0.05), Offset("good", 0.01)],
        0.01,
        InlineStageRunner(),
        clock=lambda: 0.0,
        shadow=ShadowSettings(),
        priors=ShadowPriors(table, {0.5: table, 1.0: table}),
    )
    pipeline = Pipeline(config, chain, MavlinkEncoder(1, 197))
    with capture_logs() as logs:
        for n in range(1, 6):  # ensembles 1 s apart
            pipeline.handle(_ensemble(n), n * 1_000_000, float(n))
    said = [e for e in logs if e["event"] == "repair.priors_interval"]
    assert len(said) == 1  # once, when the interval became known
    assert said[0]["sampling_s"] == 1.0 and said[0]["priors_s"] == 1.0


def test_agitation_is_the_mean_square_change_of_the_velocity_the_measured_beams_show() -> None:
    rows = PAPER.matrix[[1, 2]]  # beams 1 and 2 measured: their plane is spanned by these
    steps = [rows.T @ c for c in ([0.1, 0.0], [0.0, -0.2], [0.3, 0.1])]  # velocity changes
    velocities = np.cumsum([np.array([1.5, 0.2, 0.05]), *steps], axis=0)
    beams = [PAPER.beams(v) for v in velocities]
    request = RepairRequest.masking(np.array(beams[:-1]), beams[-1], (0, 3), PAPER)
    # in the measured beams' plane the smallest velocity change is the change itself
    expected = np.mean([float(step @ step) for step in steps]) / 2
    assert agitation(request) == pytest.approx(expected)
    assert agitation(RepairRequest.masking(np.zeros((0, 4)), beams[-1], (0, 3), PAPER)) == 0.0


def test_the_drift_is_the_mean_square_velocity_change_the_measured_beams_show_since() -> None:
    rows = PAPER.matrix[[1, 2]]  # beams 1 and 2 measured: their plane is spanned by these
    steps = [rows.T @ c for c in ([0.1, 0.0], [0.0, -0.2], [0.3, 0.1])]  # velocity changes
    velocities = np.cumsum([np.array([1.5, 0.2, 0.05]), *steps], axis=0)
    beams = [PAPER.beams(v) for v in velocities]
    request = RepairRequest.masking(np.array(beams[1:-1]), beams[-1], (0, 3), PAPER)
    # in the measured beams' plane the smallest velocity change is the change itself, from
    # the reference on, however the steps went between
    change = velocities[-1] - velocities[0]
    assert drift(request, tuple(beams[0])) == pytest.approx(float(change @ change) / 2)
    since_first_row = velocities[-1] - velocities[1]  # no reference: the oldest history row
    assert drift(request, None) == pytest.approx(float(since_first_row @ since_first_row) / 2)
    alone = RepairRequest.masking(np.zeros((0, 4)), beams[-1], (0, 3), PAPER)
    assert drift(alone, None) == 0.0
    # a reference with the same measured beams: no drift, whatever its masked ones were
    assert drift(request, tuple(np.where([1, 0, 0, 1], 9.0, beams[-1]))) == 0.0


def test_the_agitation_is_the_change_per_sample_plus_the_drift_since_the_last_measurement() -> None:
    floor = 0.006
    scorer = ShadowScorer([Offset("a", 0.0)], ShadowSettings(agitation_floor_m_s=floor))
    reference = PAPER.beams(np.array([1.5, 0.2, 0.05]))
    scorer.observe(0.0, reference, PAPER).run()
    turning = [PAPER.beams(np.array([1.5, 0.2 + 0.1 * k, 0.05])) for k in (1, 2, 1)]
    # the measured beams have come back to where they were: no drift, the turn still shows
    back = RepairRequest.masking(np.array(turning), reference, (0, 1), PAPER)
    assert drift(back, scorer.last_measured) == 0.0
    assert agitation(back) > 0.0
    assert scorer.scale(back) == pytest.approx(floor**2 + agitation(back))
    # a steady drift away: each part counts
    away = RepairRequest.masking(np.array(turning), turning[-1], (0, 1), PAPER)
    both = agitation(away) + drift(away, scorer.last_measured)
    assert scorer.scale(away) == pytest.approx(floor**2 + both)
    assert drift(away, scorer.last_measured) > 0.0


@pytest.mark.parametrize(
    ("layout", "angle", "missing"),
    # the two measured beams are opposite: their plane holds the vertical
    [("paper", 20.0, (1, 3)), ("janus", 30.0, (2, 3))],
)
def test_a_heave_and_a_horizontal_change_of_one_size_are_one_agitation(
    layout: Layout, angle: float, missing: tuple[int, int]
) -> None:
    geometry = BeamGeometry.create(layout, angle)
    measured = [i for i in range(4) if i not in missing]
    normal = np.cross(geometry.matrix[measured[0]], geometry.matrix[measured[1]])
    horizontal = np.cross(normal, [0.0, 0.0, 1.0])
    horizontal /= np.linalg.norm(horizontal)
    measures, beam_changes = [], []
    for direction in (np.array([0.0, 0.0, 1.0]), horizontal):
        velocities = [np.array([1.5, 0.2, 0.05]) + 0.01 * k * direction for k in range(4)]
        beams = [geometry.beams(v) for v in velocities]
        request = RepairRequest.masking(np.array(beams[:-1]), beams[-1], missing, geometry)
        measures.append((agitation(request), drift(request, tuple(beams[0]))))
        beam_changes.append(float(np.sum(np.square(beams[1] - beams[0])[measured])))
    assert measures[0] == pytest.approx(measures[1])
    assert measures[0] == pytest.approx((0.01**2 / 2, 0.03**2 / 2))  # three steps of 1 cm/s
    # the beams themselves see the heave cos² / sin² of the beam angle as strongly (7.5 at 20°)
    assert beam_changes[0] / beam_changes[1] == pytest.approx(1 / np.tan(np.radians(angle)) ** 2)


def _heaving(rng: np.random.Generator, n: int) -> list[Array]:
    """The beams of a vehicle heaving by 1 mm/s per sample, up or down, for 20 samples, then
    by 20 mm/s for 20, and so on: each beam changes by the step times the beam angle's cosine."""
    velocity, out = np.array([1.5, 0.2, 0.05]), []
    for k in range(n):
        step = 0.001 if (k // 20) % 2 == 0 else 0.02
        velocity = velocity + np.array([0.0, 0.0, step * rng.choice([-1.0, 1.0])])
        out.append(PAPER.beams(velocity))
    return out


@pytest.mark.parametrize("floor", [None, 0.0003])
def test_the_sigma_follows_the_requests_agitation_with_a_floor(floor: float | None) -> None:
    # the hold's error per unit of agitation, about what its shadow finds (its prior)
    priors = ShadowPriors(scaled={"hold": (1.25,) * 4}, floor_m_s=0.0003, agitation=AGITATION)
    settings = ShadowSettings(agitation_floor_m_s=floor)
    beams = _heaving(np.random.default_rng(5), 400)
    pair, sigmas, drifts, requests = PAIRS[0], [], [], []
    for end in (379, 399):  # a dropout at the last step of a calm, then an agitated, stretch
        scorer = ShadowScorer([Offset("hold", 0.0)], settings, priors=priors)
        for k, b in enumerate(beams[:end]):
            scorer.observe(float(k), b, PAPER).run()
        request = RepairRequest.masking(np.array(beams[end - 3 : end]), beams[end], pair, PAPER)
        requests.append(request)
        sigmas.append(scorer.sigma("hold", request, 1.0))
        drifts.append(drift(request, tuple(beams[end - 1])))
    assert drifts[1] / drifts[0] == pytest.approx(400.0)
    low, high = sigmas
    if floor is None:  # the cell's RMSE and the unscaled prior, whatever the request
        calm, agitated = (scorer.sigma("hold", r, 1.0) for r in requests)
        assert calm == agitated > scorer.rmse("hold", pair, 1.0)
    else:  # the hold's error is the beams' step (both steps well above the floor)
        assert low == pytest.approx(0.001 * COS_BEAM, rel=0.2)
        assert high == pytest.approx(0.02 * COS_BEAM, rel=0.2)


@dataclass(frozen=True)
class Geometries:
    """Holds the last value of each missing beam, and keeps the beam angle and the interval of
    every request."""

    angles: list[float | None]
    intervals: list[float | None]
    name: str = "geometries"
    beam_sigma: float = 0.05
    inline: bool = True

    def estimate(self, request: RepairRequest) -> Array:
        self.angles.append(None if request.geometry is None else request.geometry.beam_angle_deg)
        self.intervals.append(request.interval_s)
        return Offset(self.name, 0.0).estimate(request)


def test_the_shadows_requests_carry_the_ensembles_geometry_and_interval_as_a_repairs_do() -> None:
    config = config_module.load({"port": "loop", "attitude": "dvl"}, env={})
    assert config.dvl.beam_angle_deg is None  # from each ensemble's fixed leader
    angles: list[float | None] = []
    intervals: list[float | None] = []
    stage = Geometries(angles, intervals)
    chain = RepairChain(
        [stage], 0.01, InlineStageRunner(), clock=lambda: 0.0, shadow=ShadowSettings()
    )
    pipeline = Pipeline(config, chain, MavlinkEncoder(1, 197))
    geometry = BeamGeometry.create("paper", 30.0)

    def ensemble(n: int, drop: tuple[int, ...] = ()) -> Ensemble:
        beams = geometry.beams(np.array([1.5, 0.2, 0.05]))
        beams[list(drop)] = np.nan
        return Ensemble(
            FixedLeader(beam_angle_byte=30),
            VariableLeader(ensemble_number=n, time=T0 + timedelta(seconds=n / 2)),
            BottomTrack.from_si(beams, (10.0,) * 4),
        )

    for n in range(1, 11):
        pipeline.handle(ensemble(n), n * 500_000, n / 2)
        if (work := pipeline.shadow_round()) is not None:
            work.run()
    shadow_angles = list(angles)
    assert shadow_angles and set(shadow_angles) == {30.0} and set(intervals) == {0.5}
    pipeline.handle(ensemble(11, drop=(0, 1)), 5_500_000, 5.5)
    assert angles[len(shadow_angles) :] == [30.0]  # the real repair's
    assert intervals[len(shadow_angles) :] == [0.5]


@dataclass(frozen=True)
class Heaves:
    """Holds the last value of each missing beam, and keeps the mean heave and the outage age
    of every request."""

    heaves: list[float | None]
    ages: list[float | None] = field(default_factory=list)
    name: str = "heaves"
    beam_sigma: float = 0.05
    inline: bool = True

    def estimate(self, request: RepairRequest) -> Array:
        self.heaves.append(request.heave_m_s)
        self.ages.append(request.age_s)
        return Offset(self.name, 0.0).estimate(request)


def test_a_shadow_request_carries_its_outage_age_as_a_real_one_does() -> None:
    """The one-step request is a first repair, one interval old; a shadow outage's requests
    are as old as the outage, counted from the last ensemble it saw measured."""
    stage = Heaves([])
    scorer = ShadowScorer([stage])
    for k in range(HISTORY + 3):
        stage.ages.clear()
        scorer.observe(0.5 * k, BEAMS.copy()).run()
    one_step, *outages = stage.ages
    assert one_step == 0.5
    assert outages == pytest.approx([0.5 * 3] * len(PAIRS))  # begun three rounds ago


def test_a_shadow_outage_keeps_the_mean_heave_it_began_with_as_a_real_one_does() -> None:
    """No measured ensemble reaches the mean heave during a real dropout: a shadow outage's
    requests carry the mean at its start, the one-step request the ensemble's own."""
    heaves: list[float | None] = []
    scorer = ShadowScorer([Heaves(heaves)])
    rounds = []
    for k in range(8):
        scorer.observe(float(k), BEAMS.copy(), heave_m_s=0.01 * k).run()
        rounds.append(list(heaves))
        heaves.clear()
    asked = [r for r in rounds if r]
    assert len(asked) == 8 - HISTORY  # a round once the history is full
    first = HISTORY  # the first round, when the six shadow outages begin
    for k, requests in enumerate(asked, start=first):
        one_step, *outages = requests
        assert one_step == pytest.approx(0.01 * k)
        assert len(outages) == len(PAIRS)
        assert outages == pytest.approx([0.01 * first] * len(PAIRS))


def test_a_cold_start_widens_the_prior_and_the_shadow_takes_over_as_its_samples_grow() -> None:
    floor = 0.006
    priors = ShadowPriors(scaled={"a": (2.0,) * 4}, floor_m_s=floor, agitation=AGITATION)
    scorer = ShadowScorer(
        [Offset("a", 0.003)], ShadowSettings(agitation_floor_m_s=floor), priors=priors
    )
    request = RepairRequest(np.tile(BEAMS, (3, 1)), np.array([np.nan, np.nan, -0.5, -1.0]), (0, 1))
    assert scorer.scale(request) == pytest.approx(floor**2)  # steady beams: the floor alone
    # no sample: the scaled prior at the request's agitation, worth three samples: sqrt(3 / 1)
    assert scorer.sigma("a", request, 1.0) == pytest.approx(2.0 * floor * math.sqrt(3.0))
    sigmas = []
    for block in range(10):
        feed(scorer, 100, start=100.0 * block)
        sigmas.append(scorer.sigma("a", request, 1.0))
    assert sigmas == sorted(sigmas, reverse=True)
    nu = scorer.sigma_samples("a", PAIRS[0], 1.0)
    assert nu > 50
    prior = (2.0 * floor) ** 2
    assert sigmas[-1] == pytest.approx(math.sqrt((3.0 * prior + nu * 0.003**2) / (nu + 1.0)))
    assert 0.003 < sigmas[-1] < 0.0035  # the shadow's error, the prior still weighing a little
    # a scorer with another floor, or priors per unit of another agitation, cannot scale
    # these priors: the stage's beam_sigma instead
    for settings, table in (
        (ShadowSettings(agitation_floor_m_s=0.003), priors),
        (ShadowSettings(agitation_floor_m_s=floor), replace(priors, agitation="steps")),
        (ShadowSettings(agitation_floor_m_s=floor), replace(priors, agitation=None)),
    ):
        other = ShadowScorer([Offset("a", 0.003)], settings, priors=table)
        assert other.sigma("a", request, 1.0) == pytest.approx(0.05 * math.sqrt(3.0))


def test_correlated_shadow_errors_count_as_fewer_samples() -> None:
    """The same errors, in runs of twenty or alternating: in runs, each tells little that the
    one before did not, and the sigma has fewer independent samples behind it."""
    small, large = np.array([0.001, 0.001, -0.001, -0.001]), np.array([0.02, 0.02, -0.02, -0.02])
    counts = []
    for run in (20, 1):
        scorer = ShadowScorer([Offset("hold", 0.0)], ShadowSettings(agitation_floor_m_s=None))
        beams = BEAMS.copy()
        for k in range(600):
            beams = beams + (small if (k // run) % 2 == 0 else large) * (-1) ** k
            scorer.observe(float(k), beams.copy()).run()
        counts.append(scorer.sigma_samples("hold", PAIRS[0], 1.0))
    in_runs, alternating = counts
    assert alternating > 2 * in_runs > 0


def test_a_prior_worth_two_samples_or_fewer_is_refused() -> None:
    with pytest.raises(ValueError, match="prior_dof"):
        ShadowSettings(prior_dof=2.0)
