"""The fallback chain: hand-over on every kind of failure, within the latency budget."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from dvlbridge.errors import ConfigError
from dvlbridge.repair.base import Array, Estimator, Outcome, RepairRequest, StageTimeoutError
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
MARGIN = 0.002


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


def test_slow_and_nan_stages_hand_over_within_budget(threaded: ThreadedStageRunner) -> None:
    stages: list[Estimator] = [
        FakeStage("slow", delay_s=0.2),
        FakeStage("nan", value=float("nan")),
        AverageEstimator(beam_sigma=0.07),
    ]
    # steady state: the worker threads of the fast stages already run
    RepairChain(stages[1:], BUDGET, threaded).repair(make_request())
    # a 4 ms reserve per later stage leaves the NaN stage's thread room for scheduling
    # jitter on a busy machine (with the default 2 ms it sometimes timed out instead)
    chain = RepairChain(stages, BUDGET, threaded, reserve_s=0.004)
    started = time.perf_counter()
    result = chain.repair(make_request())
    elapsed = time.perf_counter() - started
    assert isinstance(result, RepairResult)
    assert outcomes(result) == [("slow", "timeout"), ("nan", "nonfinite"), ("average", "ok")]
    assert result.stage == "average"
    assert result.beam_sigma == 0.07
    assert result.latency_s <= BUDGET + MARGIN
    assert elapsed <= BUDGET + MARGIN
    # the next frame finds the slow stage still busy and hands over at once
    again = chain.repair(make_request())
    assert outcomes(again)[0] == ("slow", "busy")
    assert isinstance(again, RepairResult) and again.stage == "average"
    assert again.latency_s <= BUDGET + MARGIN


def test_nan_stage_hands_over_to_the_next(threaded: ThreadedStageRunner) -> None:
    chain = RepairChain(
        [FakeStage("nan", value=float("nan")), AverageEstimator(beam_sigma=0.07)], BUDGET, threaded
    )
    result = chain.repair(make_request())
    assert isinstance(result, RepairResult)
    assert outcomes(result) == [("nan", "nonfinite"), ("average", "ok")]
    assert result.latency_s <= BUDGET + MARGIN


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
