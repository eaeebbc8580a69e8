"""The fallback chain: hand-over on every kind of failure, within the latency budget."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog
from support.stages import GENEROUS_S, HungStage, PreparingStage, StopFlag, StoppableStage

from dvlbridge.errors import ConfigError, ModelError
from dvlbridge.geometry import paper_geometry
from dvlbridge.repair.base import (
    PAIRS,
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
from dvlbridge.repair.manifest import Manifest, StageEntry, write_manifest
from dvlbridge.repair.registry import STAGE_NAMES
from dvlbridge.repair.shadow import AGITATION, BUCKET_LABELS, ShadowSettings
from dvlbridge.repair.stages.average import AverageEstimator
from dvlbridge.repair.stages.constrained import DampedNetworkEstimator
from dvlbridge.runtime.threads import ThreadedStageRunner, Watchdog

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


def test_a_stoppable_stage_runs_on_the_calling_thread(threaded: ThreadedStageRunner) -> None:
    stage = StoppableStage()
    expected = AverageEstimator(0.01).estimate(make_request())
    np.testing.assert_array_equal(threaded(stage, make_request(), GENEROUS_S), expected)
    np.testing.assert_array_equal(
        threaded.many(stage, [make_request()] * 2, GENEROUS_S)[1], expected
    )
    threaded.prepare(stage, make_request().history, GENEROUS_S)
    here = threading.current_thread().name
    assert [thread for thread, _ in stage.calls] == [here] * 3  # no hand-over
    # each call had a stop of its own, which nobody had to set
    stops = [stop for _, stop in stage.calls]
    assert all(isinstance(stop, StopFlag) and not stop.terminate for stop in stops)
    assert len({id(stop) for stop in stops}) == 3


@pytest.mark.parametrize("late", [False, True], ids=["stopped", "answered_late"])
def test_a_stoppable_stage_is_told_to_stop_at_its_deadline_and_timed_out(
    threaded: ThreadedStageRunner, late: bool
) -> None:
    """Whether the call stopped when told or still answered after its deadline, it is a
    timeout; the stage is not left busy, as it ran on the caller's thread."""
    hung = StoppableStage(hang=True, late=late)
    with pytest.raises(StageTimeoutError):
        threaded(hung, make_request(), 0.01)  # it returns only once told to stop
    with pytest.raises(StageTimeoutError):
        threaded.prepare(hung, make_request().history, 0.01)
    assert [stop.terminate for _, stop in hung.calls if stop is not None] == [True, True]
    hung.hang = False
    np.testing.assert_array_equal(
        threaded(hung, make_request(), GENEROUS_S), AverageEstimator(0.01).estimate(make_request())
    )


def test_a_stoppable_stage_given_no_time_is_not_called(threaded: ThreadedStageRunner) -> None:
    stage = StoppableStage()
    with pytest.raises(StageTimeoutError):
        threaded(stage, make_request(), 0.0)
    assert stage.calls == []


def test_a_stoppable_stage_stopped_hands_over_to_the_next(threaded: ThreadedStageRunner) -> None:
    hung = StoppableStage(hang=True)
    chain = RepairChain(
        [hung, AverageEstimator(beam_sigma=0.07)], GENEROUS_S + 0.05, threaded, reserve_s=GENEROUS_S
    )
    for _ in range(2):  # stopped each time: never busy
        result = chain.repair(make_request())
        assert isinstance(result, RepairResult)
        assert outcomes(result) == [("stoppable", "timeout"), ("average", "ok")]
    assert chain.counts[("stoppable", Outcome.TIMEOUT)] == 2


def test_a_stage_built_on_a_stoppable_network_is_stopped_as_it_is(
    threaded: ThreadedStageRunner,
) -> None:
    """``missbeamnet_damped``'s structure over a network that hangs: its call runs on the
    chain's thread, is told to stop at the deadline, and hands over; once the network
    answers again, so does the stage, still with no hand-over to another thread."""
    network = StoppableStage(hang=True)
    damped = DampedNetworkEstimator(paper_geometry(), 0.01, member=network)
    chain = RepairChain(
        [damped, AverageEstimator(beam_sigma=0.07)],
        GENEROUS_S + 0.05,
        threaded,
        reserve_s=GENEROUS_S,
    )
    result = chain.repair(make_request())
    assert isinstance(result, RepairResult)
    assert outcomes(result) == [("missbeamnet_damped", "timeout"), ("average", "ok")]
    network.hang = False
    result = chain.repair(make_request())
    assert isinstance(result, RepairResult)
    assert outcomes(result) == [("missbeamnet_damped", "ok")]
    here = threading.current_thread().name
    assert [thread for thread, _ in network.calls] == [here] * 2
    assert network.calls[0][1] is not None and network.calls[0][1].terminate


def test_the_watchdog_stops_only_the_calls_past_their_deadline() -> None:
    watchdog = Watchdog()
    try:
        patient, hurried = StopFlag(), StopFlag()
        long = watchdog.arm(patient, GENEROUS_S)
        short = watchdog.arm(hurried, 0.0)
        assert hurried.told.wait(GENEROUS_S)
        assert watchdog.disarm(short)  # it fired
        assert not watchdog.disarm(long) and not patient.terminate
        assert not watchdog.disarm(short)  # told once
    finally:
        watchdog.close()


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


class CallRunner(InlineStageRunner):
    """An inline runner whose stage calls go through ``call``."""

    def __init__(self, call: Callable[[Any, RepairRequest, float], Array]) -> None:
        self._call = call

    def __call__(self, stage: Any, request: RepairRequest, timeout_s: float) -> Array:
        return self._call(stage, request, timeout_s)


def test_exhausted_budget_fails_without_running_later_stages() -> None:
    clock = SteppedClock()
    calls: list[str] = []

    def runner(stage: Any, request: RepairRequest, timeout_s: float) -> Array:
        calls.append(stage.name)
        clock.now += 0.02  # longer than the whole budget
        return np.full(4, np.nan)

    chain = RepairChain(
        [FakeStage("first"), FakeStage("second")],
        BUDGET,
        CallRunner(runner),
        clock=clock,
        reserve_s=0.001,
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
        CallRunner(runner),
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
        [FakeStage("slow"), AverageEstimator(beam_sigma=0.07)],
        BUDGET,
        CallRunner(late_runner),
        clock=clock,
    )
    result = chain.repair(make_request())
    assert isinstance(result, RepairResult)
    assert outcomes(result) == [("slow", "timeout"), ("average", "ok")]
    assert calls == ["slow"]  # the average never went through the runner
    assert result.latency_s == pytest.approx(0.02)  # late, and the result says so


def test_the_manifests_age_priors_reach_the_trust_rule_and_the_sigma(tmp_path: Path) -> None:
    """By its priors, constrained drifts in long outages where the average holds: before any
    shadow sample, the chain skips it there (counted untrusted) and keeps it one step ahead.
    The sigma is the prior worth three samples (widened by sqrt(3)): the average's per unit
    of agitation, times the request's, constrained's, which has none, as it is."""
    priors = {"constrained": (0.01, 0.02, 0.04, 0.08), "average": (0.05, 0.05, 0.05, 0.05)}
    scaled = {"average": dict.fromkeys(BUCKET_LABELS, 2.0)}
    stages: dict[str, StageEntry | ModelError] = {
        name: StageEntry(
            beam_sigma=0.03,
            age_beam_rmse=dict(zip(BUCKET_LABELS, p, strict=True)),
            age_scaled_rmse=scaled.get(name, {}),
        )
        for name, p in priors.items()
    }
    floor = ShadowSettings().agitation_floor_m_s
    manifest = Manifest(3, PAIRS, None, stages, agitation_floor_m_s=floor, agitation=AGITATION)
    write_manifest(tmp_path, manifest)
    chain = build_chain(
        ["constrained", "average"], BUDGET, InlineStageRunner(), tmp_path, shadow=ShadowSettings()
    )
    assert chain.shadow is not None
    chain.shadow.observe(0.0, np.array([0.5, 0.4, -0.3, -0.2])).run()  # measured at 0 s
    one_step = chain.repair(make_request(), 1.0)
    assert isinstance(one_step, RepairResult) and one_step.stage == "constrained"
    assert one_step.beam_sigma == pytest.approx(0.01 * math.sqrt(3.0))  # its prior, 1 step
    late = chain.repair(make_request(), 20.0)
    assert isinstance(late, RepairResult)
    assert outcomes(late) == [("constrained", "untrusted"), ("average", "ok")]
    agitated = math.sqrt(chain.shadow.scale(make_request()))
    assert late.beam_sigma == pytest.approx(2.0 * agitated * math.sqrt(3.0))
    assert chain.counts[("constrained", Outcome.UNTRUSTED)] == 1
    fresh = chain.with_shadow(ShadowSettings()).repair(make_request(), 5.0)  # nothing measured
    assert isinstance(fresh, RepairResult) and fresh.stage == "average"


def test_prepare_runs_each_preparing_stage_on_its_own_thread_in_order(
    threaded: ThreadedStageRunner,
) -> None:
    first, second = PreparingStage("first"), PreparingStage("second")
    chain = RepairChain(
        [FakeStage("plain"), first, UnavailableStage("gone", "no file"), second],
        GENEROUS_S,
        threaded,
    )
    history = make_request().history
    chain.prepare(history)
    for stage in (first, second):
        ((thread, seen),) = stage.prepared
        assert thread == f"stage-{stage.name}"  # where its repairs run, under their deadline
        np.testing.assert_array_equal(seen, history)
    counts = {"ready": 0, "computed": 0, "failed": 0}
    assert chain.prepared == {"first": counts, "second": counts}


def test_a_network_shared_by_two_stages_is_prepared_once(
    threaded: ThreadedStageRunner,
) -> None:
    """A stage built on a network prepares that network: once, under its own name, whether or
    not the network is a stage of the chain too."""
    network = PreparingStage("missbeamnet")
    damped = DampedNetworkEstimator(paper_geometry(), 0.01, member=network)
    history = make_request().history
    counts = {"ready": 0, "computed": 0, "failed": 0}
    for stages in ([damped, network], [damped]):
        network.prepared.clear()
        chain = RepairChain([*stages, AverageEstimator(0.07)], GENEROUS_S, threaded)
        chain.prepare(history)
        assert len(network.prepared) == 1
        assert chain.prepared == {"missbeamnet": counts}


def test_a_hung_prepare_leaves_the_next_repair_to_the_next_stage(
    threaded: ThreadedStageRunner,
) -> None:
    hung = PreparingStage("hung", hang=True)
    chain = RepairChain([hung, AverageEstimator(beam_sigma=0.07)], 0.05, threaded)
    with structlog.testing.capture_logs() as logs:
        chain.prepare(make_request().history)  # returns once its deadline has passed
        result = chain.repair(make_request())
    assert chain.prepare_failures == {"hung": 1}
    assert chain.prepared["hung"]["failed"] == 1
    assert [e["log_level"] for e in logs if e["event"] == "repair.prepare_failed"] == ["warning"]
    assert isinstance(result, RepairResult)
    assert outcomes(result) == [("hung", "busy"), ("average", "ok")]
    hung.release.set()


def test_a_failing_prepare_is_counted_and_the_stage_still_answers() -> None:
    failing = PreparingStage("failing", fail=True)
    chain = RepairChain([failing], BUDGET, InlineStageRunner())
    with structlog.testing.capture_logs() as logs:
        for _ in range(2):
            chain.prepare(make_request().history)
    assert chain.prepare_failures == {"failing": 2}
    levels = [e["log_level"] for e in logs if e["event"] == "repair.prepare_failed"]
    assert levels == ["warning", "debug"]  # the first of a kind is a warning
    result = chain.repair(make_request())
    assert isinstance(result, RepairResult) and result.stage == "failing"
