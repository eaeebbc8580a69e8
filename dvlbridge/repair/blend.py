"""Choosing the members and weights of the ``blend`` stage (numpy; used by training).

The blend's free component is ``t_c + sum_i w_i (t_i - t_c)``: the
constrained stage's ``t_c`` (the last velocity's) moved towards the
projected networks' ``t_i``. For a given set of members the weights are the
least-squares combination of the velocities over validation samples (the
optimal combination of forecasts). Which networks to blend is chosen by
leave-one-recording-out cross-validation on the same validation data: each
recording is scored with weights fitted on the others, and the set with the
lowest pooled vector RMSE wins among those whose weights form a convex
blend. A network that would only fit noise in the weights thus loses.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from dvlbridge.repair.base import Array
from dvlbridge.repair.evaluation import Repairs


@dataclass(frozen=True)
class BlendChoice:
    members: tuple[str, ...]
    weights: tuple[float, ...]
    #: Cross-validated vector RMSE (m/s) of every candidate set, keyed "a+b".
    scores: dict[str, float]


def _design(base: Repairs, members: Sequence[Repairs]) -> tuple[Array, Array]:
    for m in members:
        if m.truth.shape != base.truth.shape or not np.array_equal(m.truth, base.truth):
            raise ValueError("the repairs to blend are not of the same samples")
    x = np.stack([(m.velocity - base.velocity).ravel() for m in members], axis=1)
    return x, (base.truth - base.velocity).ravel()


def fit_weights(base: Sequence[Repairs], members: Sequence[Sequence[Repairs]]) -> Array:
    """Weights ``w`` minimising the squared error of ``v_base + sum_i w_i (v_i - v_base)``.

    ``base[k]`` and ``members[i][k]`` are repairs of the same samples (one
    recording each, say); the fit pools them all.
    """
    parts = [_design(b, [m[k] for m in members]) for k, b in enumerate(base)]
    x = np.concatenate([p[0] for p in parts])
    y = np.concatenate([p[1] for p in parts])
    if np.linalg.matrix_rank(x) < x.shape[1]:
        raise ValueError("the estimates to blend do not differ independently: no weights to fit")
    weights: Array = np.linalg.lstsq(x, y, rcond=None)[0]
    return weights


def _squared_errors(base: Repairs, members: Sequence[Repairs], weights: Array) -> Array:
    x, y = _design(base, members)
    residual: Array = (y - x @ weights).reshape(-1, 3)
    squared: Array = np.sum(np.square(residual), axis=1)
    return squared


def choose_blend(
    recordings: Sequence[Mapping[str, Repairs]], base: str, candidates: Sequence[str]
) -> BlendChoice:
    """The candidate set (and its weights) with the lowest cross-validated vector RMSE.

    ``recordings[r][name]`` are the repairs of stage ``name`` on validation
    recording ``r`` (all pairs); ``base`` names the constrained stage.
    """
    if len(recordings) < 2:
        raise ValueError("cross-validation needs at least two recordings")
    scores: dict[str, float] = {}
    valid: list[tuple[float, tuple[str, ...], Array]] = []
    for size in range(1, len(candidates) + 1):
        for subset in itertools.combinations(candidates, size):
            held_out = []
            for r, rec in enumerate(recordings):
                others = [o for i, o in enumerate(recordings) if i != r]
                w = fit_weights([o[base] for o in others], [[o[m] for o in others] for m in subset])
                held_out.append(_squared_errors(rec[base], [rec[m] for m in subset], w))
            score = float(np.sqrt(np.mean(np.concatenate(held_out))))
            scores["+".join(subset)] = score
            w = fit_weights(
                [rec[base] for rec in recordings], [[rec[m] for rec in recordings] for m in subset]
            )
            if np.all(w >= 0.0) and w.sum() <= 1.0:
                valid.append((score, subset, w))
    if not valid:
        raise ValueError("no candidate set has weights forming a convex blend")
    _, members, weights = min(valid, key=lambda v: v[0])
    return BlendChoice(members, tuple(float(w) for w in weights), scores)
