"""The slow mean of the measured heave that ``level`` pulls towards."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dvlbridge.repair.base import HEAVE_TIME_CONSTANT_S, HeaveMean, RepairRequest


def test_the_mean_is_plain_until_it_has_covered_its_time_constant_then_exponential() -> None:
    mean = HeaveMean(time_constant_s=10.0)
    assert mean.value is None
    for k, z in enumerate([0.1, 0.3, 0.2]):
        mean.update(z, float(k))
    assert mean.value == pytest.approx(0.2)
    for k in range(3, 10):
        mean.update(0.2, float(k))
    assert mean.covered_s == pytest.approx(10.0)
    before = mean.value
    assert before is not None
    mean.update(1.2, 10.0)  # past the time constant: one second's exponential weight
    assert mean.value == pytest.approx(before + (1 - math.exp(-0.1)) * (1.2 - before))


def test_a_long_gap_lets_what_is_measured_now_take_over() -> None:
    mean = HeaveMean()
    for k in range(300):
        mean.update(0.0, float(k))
    mean.update(0.4, 299.0 + 10 * HEAVE_TIME_CONSTANT_S)
    assert mean.value == pytest.approx(0.4, abs=1e-4)


def test_a_clock_that_does_not_move_forward_counts_one_second() -> None:
    stalled, stepped = HeaveMean(time_constant_s=5.0), HeaveMean(time_constant_s=5.0)
    for k, z in enumerate([0.1, -0.2, 0.3, 0.05]):
        stalled.update(z, 0.0)
        stepped.update(z, float(k))
    assert stalled.value == pytest.approx(stepped.value)


def test_a_time_constant_must_be_positive_and_a_request_refuses_a_heave_that_is_no_number() -> None:
    for tau in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="time_constant_s"):
            HeaveMean(time_constant_s=tau)
    for heave in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="heave_m_s"):
            RepairRequest.masking(np.zeros((1, 4)), np.zeros(4), (0, 1), heave_m_s=heave)
