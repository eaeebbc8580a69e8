"""The calibration of the covariance the bridge would send: 1 when it tells the truth."""

from __future__ import annotations

import numpy as np
import pytest

from dvlbridge.geometry import paper_geometry
from dvlbridge_lab.evaluation.protocols import MEASURED_SIGMA, collect, repair_row


@pytest.mark.parametrize(
    ("true_sigma", "claimed", "expected"), [(0.02, 0.02, 1.0), (0.02, 0.04, 0.5)]
)
def test_calibration_of_independent_beam_errors(
    true_sigma: float, claimed: float, expected: float
) -> None:
    geometry = paper_geometry()
    rng = np.random.default_rng(5)
    truth = np.array([1.5, 0.2, 0.05])
    pair = (1, 3)
    sigma = np.full(4, MEASURED_SIGMA)
    sigma[list(pair)] = true_sigma
    rows = [
        repair_row(geometry, geometry.matrix @ truth + rng.normal(0.0, sigma), truth, pair, claimed)
        for _ in range(4000)
    ]
    repairs = collect(rows, answered_by="stage")
    # E[e^T C^-1 e] = tr(C^-1 C_true), C the claimed velocity covariance
    claimed_sigma = sigma.copy()
    claimed_sigma[list(pair)] = claimed
    ratio = np.linalg.solve(geometry.covariance(claimed_sigma), geometry.covariance(sigma))
    expected = float(np.sqrt(np.trace(ratio) / 3.0))
    assert (abs(expected - 1.0) < 1e-9) is (claimed == true_sigma)
    assert repairs.calibration() == pytest.approx(expected, rel=0.05)
    assert np.sqrt(np.mean(np.square(repairs.beam_error))) == pytest.approx(true_sigma, rel=0.05)
