"""Choosing the members and weights of the ``blend`` stage (numpy; used by training).

The blend's free component is ``t_c + sum_i w_i (t_i - t_c)``: the
constrained stage's ``t_c`` (the last velocity's) moved towards the
projected networks' ``t_i``. Every validation recording weighs the same, as
in the score that selects the networks' training epoch
(:func:`~dvlbridge_lab.evaluation.metrics.geometric_mean`): the pooled errors would be
decided by the most agitated recording alone.

* For a set of members, the weights are the least-squares combination of
  the velocities (the optimal combination of forecasts), each recording's
  squared errors divided by the constrained stage's mean squared error there.
* The set is chosen by leave-one-recording-out cross-validation: each
  recording is repaired with weights fitted on the others, and the set with
  the lowest geometric mean over recordings of that held-out vector RMSE
  wins, among those whose weights form a convex blend (each >= 0, at most 1
  in total).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from dvlbridge.repair.base import Array
from dvlbridge.repair.stages.constrained import convex_weights
from dvlbridge_lab.evaluation.metrics import geometric_mean
from dvlbridge_lab.evaluation.protocols import Repairs


@dataclass(frozen=True)
class BlendChoice:
    members: tuple[str, ...]
    weights: tuple[float, ...]
    #: Cross-validated score (m/s) of every candidate set, keyed "a+b".
    scores: dict[str, float]


def _design(base: Repairs, members: Sequence[Repairs]) -> tuple[Array, Array]:
    for m in members:
        if m.truth.shape != base.truth.shape or not np.array_equal(m.truth, base.truth):
            raise ValueError("the repairs to blend are not of the same samples")
    x = np.stack([(m.velocity - base.velocity).ravel() for m in members], axis=1)
    return x, (base.truth - base.velocity).ravel()


def fit_weights(base: Sequence[Repairs], members: Sequence[Sequence[Repairs]]) -> Array:
    """Weights ``w`` of ``v_base + sum_i w_i (v_i - v_base)`` with the least squared error,
    every set of samples weighing the same.

    ``base[k]`` and ``members[i][k]`` are repairs of the same samples (one
    recording each); set k's squared errors are divided by ``base[k]``'s mean
    squared error.
    """
    xs, ys = [], []
    for k, b in enumerate(base):
        x, y = _design(b, [m[k] for m in members])
        scale = np.sqrt(len(y) * float(np.mean(np.square(y))))
        if scale == 0.0:
            raise ValueError("the base estimate is exact on a set of samples: nothing to blend")
        xs.append(x / scale)
        ys.append(y / scale)
    design: Array = np.concatenate(xs)
    if np.linalg.matrix_rank(design) < design.shape[1]:
        raise ValueError("the estimates to blend do not differ independently: no weights to fit")
    weights: Array = np.linalg.lstsq(design, np.concatenate(ys), rcond=None)[0]
    return weights


def _rmse(base: Repairs, members: Sequence[Repairs], weights: Array) -> float:
    x, y = _design(base, members)
    residual = (y - x @ weights).reshape(-1, 3)
    return float(np.sqrt(np.mean(np.sum(np.square(residual), axis=1))))


def choose_blend(
    recordings: Sequence[Mapping[str, Repairs]], base: str, candidates: Sequence[str]
) -> BlendChoice:
    """The candidate set (and its weights) with the best cross-validated score.

    ``recordings[r][name]`` are the repairs of stage ``name`` on validation
    recording ``r`` (all pairs); ``base`` names the constrained stage.
    """
    if len(recordings) < 2:
        raise ValueError("cross-validation needs at least two recordings")

    def fit(recs: Sequence[Mapping[str, Repairs]], subset: Sequence[str]) -> Array:
        return fit_weights([r[base] for r in recs], [[r[m] for r in recs] for m in subset])

    scores: dict[str, float] = {}
    valid: list[tuple[float, tuple[str, ...], Array]] = []
    for size in range(1, len(candidates) + 1):
        for subset in itertools.combinations(candidates, size):
            held_out = [
                _rmse(
                    rec[base],
                    [rec[m] for m in subset],
                    fit([o for j, o in enumerate(recordings) if j != r], subset),
                )
                for r, rec in enumerate(recordings)
            ]
            score = geometric_mean(held_out)
            scores["+".join(subset)] = score
            w = fit(recordings, subset)
            if convex_weights(w, slack=0.0):  # as fitted, never rounded: no slack
                valid.append((score, subset, w))
    if not valid:
        raise ValueError("no candidate set has weights forming a convex blend")
    _, members, weights = min(valid, key=lambda v: v[0])
    return BlendChoice(members, tuple(float(w) for w in weights), scores)
