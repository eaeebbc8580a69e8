"""How far a score would move with other what-ifs of the same kind: a block bootstrap.

A cell of the evaluation (one recording, one protocol) is scored on a handful of
what-ifs: a validation tail of 77 scored samples at 1 s holds two 30 s outages. The
repairs of one what-if share their error's cause (the same drift, the same
motion, for all six missing pairs), so the unit that is resampled is the
what-if, with all its repairs and pairs (:attr:`~dvlbridge_lab.evaluation.protocols.Repairs.block`):
``RESAMPLES`` draws of as many what-ifs, with replacement, the same draws for
every estimator of the cell, and the ``LEVEL`` percentile interval of the score
over the draws. Paper repairs are a what-if each, so there the interval is, if
anything, too narrow (neighbouring samples' errors are alike).

An interval that lies wholly outside a target says the cell misses it whatever
other what-ifs of the recording had been drawn; one that straddles the target's
edge says the cell's what-ifs cannot tell.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from dvlbridge.repair.base import Array

if TYPE_CHECKING:
    from dvlbridge_lab.evaluation.protocols import Repairs

#: The interval's coverage, resamples, and the seed of the draws (fixed: a report is
#: reproducible).
LEVEL = 0.9
RESAMPLES = 2000
SEED = 0

Interval = tuple[float, float]
#: What-if numbers, and draws of what-if indices.
Indices = npt.NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class Blocks:
    """One protocol's repairs of one estimator, summed per what-if: per pair (P, B) the sum of
    the squared velocity-vector errors and the count of repairs, and over the pairs (B,) the
    sum of ``e^T Sigma^-1 e``. ``ids`` (B,) are the what-ifs."""

    ids: Indices
    squared: Array
    count: Array
    nees: Array

    @classmethod
    def of(cls, by_pair: Sequence[Repairs]) -> Blocks:
        """The blocks of the repairs of each missing pair, all of the same what-ifs."""
        ids = np.unique(np.concatenate([r.block for r in by_pair]))
        squared = np.zeros((len(by_pair), len(ids)))
        count = np.zeros((len(by_pair), len(ids)))
        nees = np.zeros(len(ids))
        for i, r in enumerate(by_pair):
            where = np.searchsorted(ids, r.block)
            error = np.sum(np.square(r.velocity - r.truth), axis=1)
            np.add.at(squared[i], where, error)
            np.add.at(count[i], where, 1.0)
            np.add.at(nees, where, r.nees)
        return cls(ids, squared, count, nees)

    def vector_rmse(self, draws: Indices) -> Array:
        """Per draw (R, B) of what-if indices: the mean over the pairs of the vector RMSE."""
        squared = self.squared[:, draws].sum(axis=2)
        count = self.count[:, draws].sum(axis=2)
        return np.asarray(np.mean(np.sqrt(squared / count), axis=0))

    def calibration(self, draws: Indices) -> Array:
        """Per draw: sqrt(mean(e^T Sigma^-1 e) / 3) over the drawn what-ifs' repairs."""
        nees = self.nees[draws].sum(axis=1)
        count = self.count.sum(axis=0)[draws].sum(axis=1)
        return np.asarray(np.sqrt(nees / count / 3.0))


def draws(blocks: int, *, resamples: int = RESAMPLES, seed: int = SEED) -> Indices:
    """``resamples`` draws of ``blocks`` what-if indices, with replacement."""
    return np.random.default_rng(seed).integers(0, blocks, size=(resamples, blocks))


def interval(values: Array, level: float = LEVEL) -> Interval:
    """The central ``level`` percentile interval of ``values``."""
    low, high = np.quantile(values, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(low), float(high)


def calibration_interval(blocks: Blocks) -> Interval:
    """The interval of one estimator's calibration over its what-ifs."""
    return interval(blocks.calibration(draws(len(blocks.ids))))


def ratio_interval(chain: Blocks, stages: Mapping[str, Blocks]) -> Interval:
    """The interval of the chain's vector RMSE over the best single stage's, the best found
    again in each draw (the same what-ifs drawn for every estimator)."""
    for name, s in stages.items():
        if not np.array_equal(s.ids, chain.ids) or not np.array_equal(s.count, chain.count):
            raise ValueError(f"{name} was scored on other what-ifs than the chain")
    d = draws(len(chain.ids))
    best = np.min([s.vector_rmse(d) for s in stages.values()], axis=0)
    return interval(chain.vector_rmse(d) / best)


def outside(value: Interval, low: float, high: float) -> bool:
    """Whether the interval lies wholly outside [low, high]."""
    return value[0] > high or value[1] < low
