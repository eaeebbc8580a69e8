"""The time-sync estimate with injected clocks: offset within 1 ms under 20 ms of jitter."""

from __future__ import annotations

import random
from dataclasses import dataclass

import pytest

from dvlbridge.autopilot.timesync import MAX_RTT_NS, TimesyncEstimator, answer

MS = 1_000_000


@dataclass
class Answer:
    """A TIMESYNC as the estimator reads it."""

    tc1: int
    ts1: int


def run(
    offset_ns: int, drift: float, jitter_ms: float, seed: int, *, n: int = 120, late: float = 0.0
) -> tuple[TimesyncEstimator, int]:
    """n exchanges every 0.5 s; each way delayed 0..jitter_ms; a share ``late`` of answers
    delayed 0.4-2 s (outliers). The remote clock is offset + (1 + drift) * local."""
    rng = random.Random(seed)
    est = TimesyncEstimator()
    local = 1_765_000_000 * 10**9
    for _ in range(n):
        local += 500 * MS
        _, ts1 = est.request(local)
        up = rng.uniform(0, jitter_ms) * MS
        down = rng.uniform(0, jitter_ms) * MS
        if rng.random() < late:
            down += rng.uniform(400, 2000) * MS
        remote = round(offset_ns + (1 + drift) * (local + up))
        est.handle(Answer(remote, ts1), round(local + up + down))
    return est, local


@pytest.mark.parametrize("seed", range(5))
def test_offset_recovered_within_1ms_under_20ms_jitter(seed: int) -> None:
    true_offset = 123_456_789 * MS
    est, local = run(true_offset, 0.0, 20.0, seed)
    assert est.converged
    assert est.offset_ns is not None
    assert abs(est.to_remote_ns(local) - (local + true_offset)) < 1 * MS  # type: ignore[operator]


@pytest.mark.parametrize("seed", range(3))
def test_drift_estimated_and_outliers_rejected(seed: int) -> None:
    drift = 50e-6
    est, local = run(-5_000 * MS, drift, 20.0, seed, n=240, late=0.1)
    expected = round(-5_000 * MS + (1 + drift) * local)
    assert abs(est.to_remote_ns(local) - expected) < 1 * MS  # type: ignore[operator]
    assert est.drift == pytest.approx(drift, abs=20e-6)
    assert est.rejected > 0  # the answers later than MAX_RTT_NS


def test_not_converged_before_enough_samples() -> None:
    est, _ = run(0, 0.0, 20.0, 0, n=5)
    assert not est.converged and est.to_remote_ns(0) is None


def test_answers_to_no_request_of_ours_are_ignored() -> None:
    est = TimesyncEstimator()
    assert est.handle(Answer(5, 999), 1000) is None
    _, ts1 = est.request(1000)
    assert est.handle(Answer(5, ts1), 1000 + MAX_RTT_NS + 1) is None
    assert est.rejected == 1


def test_requests_are_answered_with_our_time() -> None:
    assert answer(Answer(0, 42), 1000) == (1000, 42)
    assert answer(Answer(7, 42), 1000) is None  # an answer, not a request
