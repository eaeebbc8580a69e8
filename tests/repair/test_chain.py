"""The fallback chain: hand-over on every kind of failure, within the latency budget."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from support.stages import HungStage

from dvlbridge.errors import ConfigError
from dvlbridge.repair.base import (
    Array,
    Outcome,
    RepairRequest,
    StageBusyError,
    StageTimeoutError,
)
from dvlbridge.repair.chain import (
    InlineStageRunner,
    RepairChain,
    RepairFailure,
    RepairResult,
    UnavailableStage,
    build_chain,
)
from dvlbridge.repair.registry import STAGE_NAMES
from dvlbridge.repair.stages.average import AverageEstimator
from dvlbridge.runtime.threads import ThreadedStageRunner

BUDGET = 0.010


@dataclass(frozen=True)
class FakeStage:
    name: str
    beam_sigma: float = 0.05
    delay_s: float = 0.0
    value: float = 0.5
    fail: bool = False
    inline: bool = False

    def estimate(self, request: RepairRequest) -> Array:
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.fail:
            raise RuntimeError("model exploded")
        return np.full(4, self.value)


def make_request(history_rows: int = 3) -> RepairRequest:
    history = (
        np.tile([0.5, 0.4, -0.3, -0.2], (history_rows, 1)) + 0.01 * np.arange(history_rows)[:, None]
    )
    return RepairRequest(
        history=history, beams=np.array([np.nan, 0.41, np.nan, -0.19]), missing=(0, 2)
    )


@pytest.fixture
def threaded() -> Iterator[ThreadedStageRunner]:
    runner = ThreadedStageRunner()
    yield runner
    runner.close()


def outcomes(result: RepairResult | RepairFailure) -> list[tuple[str, str]]:
    return [(a.stage, a.outcome) for a in result.attempts]


#: A deadline no healthy stage gets near, however busy the machine: these tests check which
#: outcome the threaded runner reports, never how fast (``dvlbridge bench`` measures that).
GENEROUS_S = 30.0


def test_threaded_runner_reports_a_hung_stage_timed_out_then_busy(
    threaded: ThreadedStageRunner,
) -> None:
    hung = HungStage()
    with pytest.raises(StageTimeoutError):
        threaded(hung, make_request(), 0.01)  # it cannot answer: it waits for release
    assert hung.entered.is_set()
    with pytest.raises(StageBusyError):  # still working on the first request
        threaded(hung, make_request(), GENEROUS_S)
    hung.release.set()
    deadline = time.monotonic() + GENEROUS_S
    while True:  # the worker finishes the abandoned request, then takes new ones again
        try:
            out = threaded(hung, make_request(), GENEROUS_S)
            break
        except StageBusyError:
            assert time.monotonic() < deadline
            hung.release.wait(0.001)
    np.testing.assert_array_equal(out, AverageEstimator(0.01).estimate(make_request()))


def test_hung_stage_hands_over_to_the_next_through_threads(threaded: ThreadedStageRunner) -> None:
    hung = HungStage()
    # two later stages, each with a GENEROUS_S reserve: the hung stage is given 50 ms, the
    # NaN stage GENEROUS_S
    chain = RepairChain(
        [hung, FakeStage("nan", value=float("nan")), AverageEstimator(beam_sigma=0.07)],
        2 * GENEROUS_S + 0.05,
        threaded,
        reserve_s=GENEROUS_S,
    )
    result = chain.repair(make_request())
    assert isinstance(result, RepairResult)
    assert outcomes(result) == [("hung", "timeout"), ("nan", "nonfinite"), ("average", "ok")]
    assert result.stage == "average" and result.beam_sigma == 0.07
    again = chain.repair(make_request())  # the hung stage is still busy: hand over at once
    assert outcomes(again)[0] == ("hung", "busy")
    hung.release.set()


def test_nan_stage_hands_over_to_the_next(threaded: ThreadedStageRunner) -> None:
    chain = RepairChain(
        [FakeStage("nan", value=float("nan")), AverageEstimator(beam_sigma=0.07)],
        GENEROUS_S,
        threaded,
    )
    result = chain.repair(make_request())
    assert isinstance(result, RepairResult)
    assert outcomes(result) == [("nan", "nonfinite"), ("average", "ok")]


def test_measured_beams_are_kept_and_missing_ones_taken_from_the_stage() -> None:
    chain = RepairChain([FakeStage("const", value=9.0)], BUDGET, InlineStageRunner())
    request = make_request()
    result = chain.repair(request)
    assert isinstance(result, RepairResult)
    np.testing.assert_array_equal(result.beams, [9.0, 0.41, 9.0, -0.19])
    assert result.stage == "const"
    assert result.latency_s >= result.attempts[0].latency_s > 0.0


@pytest.mark.parametrize(
    ("stage", "outcome"),
    [
        (FakeStage("boom", fail=True), Outcome.ERROR),
        (FakeStage("fast", value=42.0), Outcome.IMPLAUSIBLE),
        (FakeStage("inf", value=float("inf")), Outcome.NONFINITE),
    ],
)
def test_bad_answers_hand_over(stage: FakeStage, outcome: Outcome) -> None:
    chain = RepairChain([stage, AverageEstimator(beam_sigma=0.07)], BUDGET, InlineStageRunner())
    result = chain.repair(make_request())
    assert isinstance(result, RepairResult)
    assert outcomes(result) == [(stage.name, outcome), ("average", "ok")]
    assert chain.counts[(stage.name, outcome)] == 1


def test_max_beam_speed_is_configurable() -> None:
    stage = FakeStage("fast", value=4.0)
    strict = RepairChain([stage], BUDGET, InlineStageRunner(), max_beam_speed=3.0)
    assert isinstance(strict.repair(make_request()), RepairFailure)
    lenient = RepairChain([stage], BUDGET, InlineStageRunner(), max_beam_speed=5.0)
    assert isinstance(lenient.repair(make_request()), RepairResult)


def test_short_history_hands_over_to_a_stage_that_needs_less() -> None:
    chain = build_chain(["average", "constrained"], BUDGET, InlineStageRunner())
    result = chain.repair(make_request(history_rows=1))
    assert isinstance(result, RepairResult)
    assert outcomes(result) == [("average", "no_history"), ("constrained", "ok")]
    empty = chain.repair(make_request(history_rows=0))
    assert isinstance(empty, RepairFailure)
    assert outcomes(empty) == [("average", "no_history"), ("constrained", "no_history")]


def test_unavailable_stage_is_skipped() -> None:
    chain = RepairChain(
        [UnavailableStage("missbeamnet", "no file"), AverageEstimator(beam_sigma=0.07)],
        BUDGET,
        InlineStageRunner(),
    )
    result = chain.repair(make_request())
    assert isinstance(result, RepairResult)
    assert outcomes(result) == [("missbeamnet", "unavailable"), ("average", "ok")]
    assert chain.names == ("missbeamnet", "average")
    assert chain.unavailable == ("missbeamnet",)


class SteppedClock:
    """A clock each stage call moves forward, to exhaust the budget deterministically."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_exhausted_budget_fails_without_running_later_stages() -> None:
    clock = SteppedClock()
    calls: list[str] = []

    def runner(stage: Any, request: RepairRequest, timeout_s: float) -> Array:
        calls.append(stage.name)
        clock.now += 0.02  # longer than the whole budget
        return np.full(4, np.nan)

    chain = RepairChain(
        [FakeStage("first"), FakeStage("second")], BUDGET, runner, clock=clock, reserve_s=0.001
    )
    result = chain.repair(make_request())
    assert isinstance(result, RepairFailure)
    assert outcomes(result) == [("first", "nonfinite"), ("second", "timeout")]
    assert calls == ["first"]
    assert result.latency_s == pytest.approx(0.02)


def test_each_stage_gets_the_remaining_budget_less_a_reserve() -> None:
    given: list[float] = []

    def runner(stage: Any, request: RepairRequest, timeout_s: float) -> Array:
        given.append(timeout_s)
        return np.full(4, np.nan)

    clock = SteppedClock()
    chain = RepairChain(
        [FakeStage("a"), FakeStage("b"), FakeStage("c")],
        BUDGET,
        runner,
        clock=clock,
        reserve_s=0.001,
    )
    chain.repair(make_request())
    assert given == pytest.approx([0.008, 0.009, 0.010])


def test_unknown_and_repeated_stage_names_are_config_errors() -> None:
    with pytest.raises(ConfigError) as err:
        build_chain(["average", "magic", "average", "wizard"], BUDGET, InlineStageRunner())
    text = "\n".join(err.value.problems)
    assert "'magic'" in text and "'wizard'" in text and "listed twice" in text
    assert set(STAGE_NAMES) >= {"missbeamnet", "libeamsnet", "average", "constrained"}


def test_model_based_fallback_answers_inline_after_an_overrun() -> None:
    """A runner that overruns its timeout (a late thread wake-up) still leaves the average."""
    clock = SteppedClock()
    calls: list[str] = []

    def late_runner(stage: Any, request: RepairRequest, timeout_s: float) -> Array:
        calls.append(stage.name)
        clock.now += 0.02  # returns long after the whole budget
        raise StageTimeoutError(stage.name)

    chain = RepairChain(
        [FakeStage("slow"), AverageEstimator(beam_sigma=0.07)], BUDGET, late_runner, clock=clock
    )
    result = chain.repair(make_request())
    assert isinstance(result, RepairResult)
    assert outcomes(result) == [("slow", "timeout"), ("average", "ok")]
    assert calls == ["slow"]  # the average never went through the runner
    assert result.latency_s == pytest.approx(0.02)  # late, and the result says so
