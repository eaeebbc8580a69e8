"""Fitting the blend's weights and choosing its members by cross-validation."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from dvlbridge_lab.evaluation.protocols import Repairs
from dvlbridge_lab.training.blend import choose_blend, fit_weights

Arr = np.ndarray[Any, Any]


def _repairs(velocity: Arr, truth: Arr) -> Repairs:
    n = len(truth)
    stage = np.full(n, "blend")
    return Repairs(velocity, truth, np.zeros((n, 2)), np.zeros(n), np.arange(n), stage)


def _noisy(truth: Arr, sigma: float, rng: np.random.Generator) -> Arr:
    return truth + rng.normal(scale=sigma, size=truth.shape)


def test_weights_are_the_least_squares_combination() -> None:
    rng = np.random.default_rng(5)
    truth = rng.normal(size=(2000, 3))
    base, a, b = (_noisy(truth, s, rng) for s in (0.2, 0.1, 0.2))
    # independent errors of variance 4, 1 and 4: the best blend weighs them 1 : 4 : 1
    w = fit_weights([_repairs(base, truth)], [[_repairs(a, truth)], [_repairs(b, truth)]])
    np.testing.assert_allclose(w, [4 / 6, 1 / 6], atol=0.03)

    def cost(weights: Arr) -> float:
        return float(
            np.sum((base + weights[0] * (a - base) + weights[1] * (b - base) - truth) ** 2)
        )

    for step in ([1e-3, 0], [0, 1e-3]):
        assert cost(w) <= min(cost(w + step), cost(w - step))


def test_weights_pool_every_set_of_samples() -> None:
    rng = np.random.default_rng(6)
    t1, t2 = rng.normal(size=(300, 3)), rng.normal(size=(300, 3))
    base1, base2 = _noisy(t1, 0.2, rng), _noisy(t2, 0.2, rng)
    # the member is perfect on the first set and as bad as the base on the second
    member = [_repairs(t1, t1), _repairs(_noisy(t2, 0.2, rng), t2)]
    (pooled,) = fit_weights([_repairs(base1, t1), _repairs(base2, t2)], [member])
    (first,) = fit_weights([_repairs(base1, t1)], [[member[0]]])
    assert first == pytest.approx(1.0)
    assert 0.5 < pooled < first


def test_weights_need_the_same_samples_and_estimates_that_differ() -> None:
    truth = np.ones((4, 3))
    base = _repairs(truth + 0.1, truth)
    with pytest.raises(ValueError, match="same samples"):
        fit_weights([base], [[_repairs(truth[:3], truth[:3])]])
    with pytest.raises(ValueError, match="differ"):
        fit_weights([base], [[base]])
    with pytest.raises(ValueError, match="exact"):
        fit_weights([_repairs(truth, truth)], [[base]])


def test_every_set_of_samples_weighs_the_same() -> None:
    rng = np.random.default_rng(9)
    calm, agitated = rng.normal(size=(500, 3)), rng.normal(size=(500, 3))
    # the member halves the base's error on the calm set and is no better on the agitated one,
    # whose errors are a hundred times larger: pooled, the agitated set would decide alone
    base = [_repairs(_noisy(calm, 0.01, rng), calm), _repairs(_noisy(agitated, 1.0, rng), agitated)]
    member = [
        _repairs(calm + 0.5 * (base[0].velocity - calm), calm),
        _repairs(_noisy(agitated, 1.0, rng), agitated),
    ]
    (w,) = fit_weights(base, [member])
    (calm_only,) = fit_weights(base[:1], [member[:1]])
    (agitated_only,) = fit_weights(base[1:], [member[1:]])
    assert calm_only == pytest.approx(2.0)
    assert agitated_only == pytest.approx(0.5, abs=0.1)
    # weighed the same, the relative errors (1 - w/2)^2 and (1 - w)^2 + w^2 are least at w = 2/3
    assert w == pytest.approx(2 / 3, abs=0.05)


def _recordings(rng: np.random.Generator, n: int = 4) -> list[dict[str, Repairs]]:
    out = []
    for _ in range(n):
        truth = rng.normal(size=(200, 3))
        base = _noisy(truth, 0.2, rng)
        out.append(
            {
                "base": _repairs(base, truth),
                "good": _repairs(_noisy(truth, 0.1, rng), truth),
                # the base's own error, tripled: any weight on it must be negative
                "junk": _repairs(truth + 3 * (base - truth), truth),
            }
        )
    return out


def test_choice_keeps_a_convex_blend_and_scores_each_set_on_held_out_recordings() -> None:
    recs = _recordings(np.random.default_rng(7))
    choice = choose_blend(recs, "base", ["good", "junk"])
    assert choice.members == ("good",)
    assert set(choice.scores) == {"good", "junk", "good+junk"}
    (w,) = fit_weights([r["base"] for r in recs], [[r["good"] for r in recs]])
    assert len(choice.weights) == 1
    assert choice.weights[0] == pytest.approx(w)
    # a set's score: each recording repaired with weights fitted on the others, the geometric
    # mean of their RMSEs
    rmse = []
    for i, rec in enumerate(recs):
        others = [r for j, r in enumerate(recs) if j != i]
        (wi,) = fit_weights([r["base"] for r in others], [[r["good"] for r in others]])
        v = rec["base"].velocity + wi * (rec["good"].velocity - rec["base"].velocity)
        rmse.append(np.sqrt(np.mean(np.sum((v - rec["base"].truth) ** 2, axis=1))))
    assert choice.scores["good"] == pytest.approx(float(np.exp(np.mean(np.log(rmse)))))


def test_choice_needs_a_convex_set_and_two_recordings() -> None:
    recs = _recordings(np.random.default_rng(8))
    with pytest.raises(ValueError, match="convex"):
        choose_blend(recs, "base", ["junk"])
    with pytest.raises(ValueError, match="two recordings"):
        choose_blend(recs[:1], "base", ["good"])
