"""The paper's metrics on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dvlbridge_lab.evaluation.metrics import Metrics, mean_metrics, velocity_metrics


def test_hand_computed_norm_metrics() -> None:
    truth = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0], [2.0, 0.0, 0.0]])  # norms 5, 1, 2
    estimate = np.array([[3.0, 4.0, 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 3.0]])
    # norms sqrt(26), 1, 3 -> errors sqrt(26) - 5, 0, 1
    e = np.array([math.sqrt(26.0) - 5.0, 0.0, 1.0])
    m = velocity_metrics(estimate, truth)
    assert m.rmse == pytest.approx(math.sqrt(np.mean(e**2)))
    assert m.mae == pytest.approx(np.mean(np.abs(e)))
    speeds = np.array([5.0, 1.0, 2.0])
    ss_tot = np.sum((speeds - speeds.mean()) ** 2)  # mean 8/3
    assert m.r2 == pytest.approx(1.0 - np.sum(e**2) / ss_tot)
    assert m.vaf == pytest.approx((1.0 - np.var(e) / np.var(speeds)) * 100.0)
    # vector errors: 1, sqrt(2), sqrt(13)
    assert m.vector_rmse == pytest.approx(math.sqrt((1.0 + 2.0 + 13.0) / 3.0))


def test_lateral_error_is_invisible_to_the_norm_but_not_to_vector_rmse() -> None:
    truth = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    estimate = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # same norms, rotated 90 degrees
    m = velocity_metrics(estimate, truth)
    assert m.rmse == 0.0
    assert m.mae == 0.0
    assert m.vector_rmse == pytest.approx(math.sqrt(2.0))


def test_perfect_estimate() -> None:
    truth = np.array([[1.0, 0.0, 0.0], [2.0, 1.0, 0.0], [0.5, 0.5, 0.5]])
    m = velocity_metrics(truth.copy(), truth)
    assert (m.rmse, m.mae, m.vector_rmse) == (0.0, 0.0, 0.0)
    assert m.r2 == pytest.approx(1.0)
    assert m.vaf == pytest.approx(100.0)


def test_constant_bias_lowers_r2_but_not_vaf() -> None:
    truth = np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    estimate = truth + np.array([0.5, 0.0, 0.0])
    m = velocity_metrics(estimate, truth)
    assert m.rmse == pytest.approx(0.5)
    assert m.vaf == pytest.approx(100.0)  # the error has no variance
    assert m.r2 == pytest.approx(1.0 - 0.75 / 2.0)


def test_mean_over_pairs_is_the_plain_mean() -> None:
    a = Metrics(rmse=1.0, mae=2.0, r2=0.5, vaf=90.0, vector_rmse=3.0)
    b = Metrics(rmse=3.0, mae=4.0, r2=0.7, vaf=80.0, vector_rmse=5.0)
    assert mean_metrics([a, b]) == Metrics(rmse=2.0, mae=3.0, r2=0.6, vaf=85.0, vector_rmse=4.0)


def test_shape_mismatch_is_refused() -> None:
    with pytest.raises(ValueError, match="equal"):
        velocity_metrics(np.zeros((3, 3)), np.zeros((2, 3)))
