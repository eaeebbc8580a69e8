"""Intervals over the what-ifs: the resampled statistics are the reported ones, what-ifs are
drawn whole, and the interval says how much a handful of outages can tell."""

from __future__ import annotations

import numpy as np
import pytest

from dvlbridge.geometry import paper_geometry
from dvlbridge.repair.base import PAIRS
from dvlbridge_lab.evaluation.protocols import MEASURED_SIGMA, Repairs, collect, repair_row
from dvlbridge_lab.evaluation.uncertainty import (
    Blocks,
    calibration_interval,
    draws,
    outside,
    ratio_interval,
)

GEOMETRY = paper_geometry()
TRUTH = np.array([1.2, -0.3, 0.05])
SIGMA = 0.03  # the estimated beams' true and claimed 1-sigma


def _outages(count: int, length: int, seed: int, scale: float = 1.0) -> list[Repairs]:
    """Per pair, ``count`` outages of ``length`` repairs, each outage's estimated beams off by
    one error drawn once (a drift shared by the whole outage), claimed with ``SIGMA``."""
    rng = np.random.default_rng(seed)
    by_pair = []
    for pair in PAIRS:
        sigma = np.full(4, MEASURED_SIGMA)
        sigma[list(pair)] = SIGMA * scale
        rows, blocks = [], []
        for start in range(count):
            beams = GEOMETRY.matrix @ TRUTH + rng.normal(0.0, sigma)
            rows += [repair_row(GEOMETRY, beams, TRUTH, pair, SIGMA)] * length
            blocks += [start * 100] * length
        by_pair.append(collect(rows, blocks, answered_by="stage"))
    return by_pair


def test_the_whole_draw_gives_the_reported_calibration_and_vector_rmse() -> None:
    by_pair = _outages(5, 7, seed=1)
    blocks = Blocks.of(by_pair)
    everything = np.arange(len(blocks.ids))[None, :]
    assert blocks.calibration(everything)[0] == pytest.approx(
        Repairs.concatenate(by_pair).calibration()
    )
    per_pair = np.mean([r.metrics().vector_rmse for r in by_pair])
    assert blocks.vector_rmse(everything)[0] == pytest.approx(per_pair)


def test_a_what_if_is_drawn_whole_with_every_pair() -> None:
    """Outages that repeat one error are as uncertain as that many errors, not as that many
    repairs: a thousand repairs of two outages tell no more than two repairs."""
    long = calibration_interval(Blocks.of(_outages(2, 500, seed=3)))
    short = calibration_interval(Blocks.of(_outages(2, 1, seed=3)))
    assert long == pytest.approx(short)


def test_the_interval_narrows_with_more_outages_around_an_honest_covariance() -> None:
    few = calibration_interval(Blocks.of(_outages(2, 30, seed=4)))
    many = calibration_interval(Blocks.of(_outages(300, 30, seed=4)))
    assert 0.85 < many[0] < many[1] < 1.15
    assert few[1] - few[0] > 2 * (many[1] - many[0])


def test_a_covariance_twice_too_small_is_clearly_out_of_range_with_enough_outages() -> None:
    value = calibration_interval(Blocks.of(_outages(300, 30, seed=5, scale=2.0)))
    assert outside(value, 0.7, 1.4) and value[0] > 1.4
    assert not outside(calibration_interval(Blocks.of(_outages(300, 30, seed=5))), 0.7, 1.4)


def test_recordings_are_numbered_apart_and_pairs_of_one_recording_alike() -> None:
    first, second = _outages(3, 2, seed=6), _outages(2, 2, seed=7)
    joined = [Repairs.across([a, b]) for a, b in zip(first, second, strict=True)]
    assert [list(np.unique(r.block)) for r in joined] == [list(range(5))] * len(PAIRS)
    assert len(Blocks.of(joined).ids) == 5


def test_the_ratio_finds_the_best_stage_again_in_every_draw() -> None:
    chain = Blocks.of(_outages(20, 5, seed=8))
    assert ratio_interval(chain, {"same": chain}) == (1.0, 1.0)
    worse = Blocks.of(_outages(20, 5, seed=8, scale=3.0))
    low, high = ratio_interval(chain, {"same": chain, "worse": worse})
    assert low == high == 1.0  # the min over the stages in each draw: never above the chain
    assert ratio_interval(worse, {"chain": chain})[0] > 1.05


def test_stages_scored_on_other_what_ifs_are_refused() -> None:
    chain = Blocks.of(_outages(4, 5, seed=9))
    other = Blocks.of(_outages(5, 5, seed=9))
    with pytest.raises(ValueError, match="other what-ifs"):
        ratio_interval(chain, {"other": other})


def test_draws_are_reproducible() -> None:
    assert np.array_equal(draws(7), draws(7))
    assert draws(7).shape == (2000, 7) and draws(7).max() < 7
