"""Rollout training and scoring, the outage network, and the augmented recordings."""

from __future__ import annotations

import numpy as np
import pytest

from dvlbridge.geometry import paper_geometry
from dvlbridge.repair.base import PAIRS
from dvlbridge.repair.manifest import Normalisation
from dvlbridge.repair.stages.constrained import ConstrainedEstimator, constraint_line
from dvlbridge.snapir import BeamModel
from dvlbridge_lab.evaluation.protocols import evaluate_stage
from dvlbridge_lab.training.dataset import (
    Augmentation,
    Recording,
    recording,
    resample,
    rotation,
    sequences,
)

torch = pytest.importorskip("torch")

from dvlbridge_lab.training.networks import (  # noqa: E402 (needs torch)
    HEAVE_GAIN,
    ConstrainedNet,
    OutageNet,
)
from dvlbridge_lab.training.rollout import protocol_rmse, rollout  # noqa: E402

GEOMETRY = paper_geometry()
NORM = Normalisation(beam_mean=(0.5, -0.5, -0.5, 0.5), beam_std=0.5, step_std=0.06)


def _recording(samples: int = 90, seed: int = 3) -> Recording:
    t = np.arange(float(samples))
    velocity = np.column_stack(
        [1.8 + 0.3 * np.sin(t / 7.0), 0.4 * np.sin(t / 11.0), 0.03 * np.cos(t / 3.0)]
    )
    return recording(seed, velocity, GEOMETRY, BeamModel(), seed)


def test_batched_rollouts_score_as_the_evaluation_protocols() -> None:
    """The untrained constrained net is the constrained stage; scored the fast way, it gets
    the evaluation's numbers in both protocols."""
    rec = _recording()
    fast = protocol_rmse(ConstrainedNet(NORM, GEOMETRY.matrix), [rec], GEOMETRY)
    slow = evaluate_stage(ConstrainedEstimator(GEOMETRY, 1.0), [rec], GEOMETRY)
    assert fast["paper"] == pytest.approx(slow.mean.vector_rmse, rel=1e-3)
    for duration, metrics in slow.outage.items():
        assert metrics is not None
        assert fast[duration] == pytest.approx(metrics.vector_rmse, rel=1e-3)


def test_rollout_feeds_own_repairs_or_measured_beams() -> None:
    rec = _recording()
    data = sequences([rec], 3 + 4, 5)
    beams = torch.tensor(data.beams, dtype=torch.float32)
    pair = torch.arange(len(data)) % len(PAIRS)
    net = OutageNet(NORM, GEOMETRY.matrix).eval()
    with torch.no_grad():
        measured = rollout(net, beams, pair, torch.zeros(len(data), 4))
        own = rollout(net, beams, pair, torch.ones(len(data), 4))
        for j in range(4):  # fed the measured beams, every step is a one-step repair
            one = rollout(net, beams[:, j : j + 4], pair, torch.zeros(len(data), 1))
            assert torch.allclose(measured[:, j], one[:, 0], atol=1e-6)
    assert torch.allclose(measured[:, 0], own[:, 0])  # the first step has a measured history
    assert not torch.allclose(measured[:, 1:], own[:, 1:])


def test_untrained_outage_net_pulls_towards_the_heave_free_velocity() -> None:
    rec = _recording()
    net = OutageNet(NORM, GEOMETRY.matrix).eval()
    history = torch.tensor(rec.beams[None, :3], dtype=torch.float32)
    last = GEOMETRY.least_squares(rec.beams[2])
    for p, pair in enumerate(PAIRS):
        line = constraint_line(GEOMETRY.matrix, pair)
        measured = [i for i in range(4) if i not in pair]
        current = rec.beams[3].copy()
        current[list(pair)] = 0.0
        with torch.no_grad():
            out = net(
                history,
                torch.tensor(current[None], dtype=torch.float32),
                torch.nn.functional.one_hot(torch.tensor([p]), len(PAIRS)).float(),
            )
        v_p = line.solve @ rec.beams[3, measured]
        t0 = line.direction @ last
        if abs(line.direction[2]) > 0.05:
            t = t0 + HEAVE_GAIN * (-v_p[2] / line.direction[2] - t0)
        else:
            t = t0
        expected = GEOMETRY.matrix[list(pair)] @ (v_p + t * line.direction)
        assert out.numpy()[0] == pytest.approx(expected, abs=1e-5)


def test_resample_keeps_the_recording_span() -> None:
    velocity = np.column_stack([np.arange(11.0), 2 * np.arange(11.0), np.zeros(11)])
    half = resample(velocity, 0.5)
    assert len(half) == 21
    assert half[1] == pytest.approx([0.5, 1.0, 0.0])
    double = resample(velocity, 2.0)
    assert len(double) == 6
    assert double[:, 0] == pytest.approx([0, 2, 4, 6, 8, 10])
    with pytest.raises(ValueError):
        resample(velocity, 0.0)


def test_augmented_copies_vary_but_repeat_with_the_seed() -> None:
    rec = _recording()
    aug = Augmentation()
    first = aug.apply(rec, GEOMETRY, BeamModel(), np.random.default_rng(5))
    again = aug.apply(rec, GEOMETRY, BeamModel(), np.random.default_rng(5))
    other = aug.apply(rec, GEOMETRY, BeamModel(), np.random.default_rng(6))
    assert np.array_equal(first.beams, again.beams)
    assert first.beams.shape[1] == 4
    assert first.velocity.shape != other.velocity.shape or not np.allclose(
        first.velocity, other.velocity
    )
    level = Augmentation(
        interval_s=(1.0, 1.0), speed_scale=(1.0, 1.0), tilt_deg=0.0, noise_std=(1e-3, 1e-3)
    )
    turned = level.apply(rec, GEOMETRY, BeamModel(), np.random.default_rng(5))
    # a heading turn alone keeps the speed and the heave
    assert turned.velocity[:, 2] == pytest.approx(rec.velocity[:, 2])
    assert np.linalg.norm(turned.velocity, axis=1) == pytest.approx(
        np.linalg.norm(rec.velocity, axis=1)
    )


def test_rotation_is_orthonormal() -> None:
    r = rotation(30.0, 2.0, -3.0)
    assert r @ r.T == pytest.approx(np.eye(3))
    assert rotation(90.0, 0.0, 0.0) @ np.array([1.0, 0.0, 0.0]) == pytest.approx([0, 1, 0])
