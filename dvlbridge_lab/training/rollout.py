"""Training and scoring the repair networks on rollouts: their own repairs feed the history.

One-step training (the paper's) shows a network only measured histories;
in a sustained outage the history fills with its own repairs and its
errors compound. Here a network repairs ``steps`` consecutive samples of a
stretch, its repairs pushed into the history it reads next (scheduled
sampling: with a probability that grows over the epochs, else the measured
beams). The loss is the mean, over the outage lengths the evaluation uses
(1, 5, 10 and 30 samples; the first step has a measured history, as in the
paper's protocol), of the mean squared velocity error over that many first
steps: the training objective is the evaluation's.

The same batched rollout scores a network in both evaluation protocols
(:mod:`dvlbridge_lab.evaluation.protocols`) with torch, much faster than
one request at a time; :func:`protocol_rmse` gives the same numbers as
``evaluate_stage`` on the exported model.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TextIO

import numpy as np
import torch
from torch import Tensor

from dvlbridge.geometry import BeamGeometry
from dvlbridge.repair.base import HISTORY, PAIRS
from dvlbridge.snapir import BeamModel
from dvlbridge_lab.evaluation.metrics import geometric_mean
from dvlbridge_lab.evaluation.protocols import OUTAGE_DURATIONS, PROTOCOLS
from dvlbridge_lab.training.dataset import Augmentation, Recording, Sequences, sequences
from dvlbridge_lab.training.networks import RepairNet


@dataclass(frozen=True)
class RolloutConfig:
    """How the rollout-trained networks learn (see :mod:`dvlbridge_lab.training.rollout`)."""

    epochs: int = 6
    lr: float = 3e-4
    #: The learning rate of rollouts that continue a network's one-step training.
    finetune_lr: float = 1e-4
    batch: int = 32
    steps: int = max(OUTAGE_DURATIONS)
    #: Fresh augmented copies of every training recording, each epoch.
    copies: int = 2
    #: Samples between the starts of two training stretches.
    stride: int = 4
    #: The probability of feeding a repair (not the measured beams) to the history grows
    #: linearly from 0 to 1 over this fraction of the epochs.
    ramp: float = 0.3
    augmentation: Augmentation | None = field(default_factory=Augmentation)


def _missing_mask(pair: Tensor) -> Tensor:
    """(B, 4): 1 at the two missing beams of each row's pair index."""
    table = torch.zeros(len(PAIRS), 4)
    for p, (a, b) in enumerate(PAIRS):
        table[p, a] = table[p, b] = 1.0
    return table[pair]


def rollout(net: RepairNet, beams: Tensor, pair: Tensor, feed: Tensor, n: int = HISTORY) -> Tensor:
    """Repair samples n.. of each stretch with its pair missing: (B, steps, 4) beams.

    ``beams`` (B, n + steps, 4) as measured; ``pair`` (B,) pair indices;
    ``feed`` (B, steps): where 1, the repaired vector enters the history,
    where 0 the measured one does.
    """
    missing = _missing_mask(pair)
    one_hot = torch.nn.functional.one_hot(pair, len(PAIRS)).float()
    index = torch.tensor([list(p) for p in PAIRS])[pair]  # (B, 2)
    history = beams[:, :n]
    out = []
    for j in range(beams.shape[1] - n):
        measured = beams[:, n + j]
        current = measured * (1.0 - missing)
        estimate = net(history, current, one_hot)
        repaired = current + torch.zeros_like(current).scatter(1, index, estimate)
        out.append(repaired)
        row = feed[:, j : j + 1] * repaired + (1.0 - feed[:, j : j + 1]) * measured
        history = torch.cat([history[:, 1:], row[:, None]], dim=1)
    return torch.stack(out, dim=1)


def squared_errors(
    net: RepairNet, data: Sequences, pair: Tensor, feed: Tensor, *, pinv: Tensor, n: int = HISTORY
) -> Tensor:
    """(B, steps): squared velocity error of every repaired sample of a rollout."""
    beams = torch.tensor(data.beams, dtype=torch.float32)
    truth = torch.tensor(data.velocity[:, n:], dtype=torch.float32)
    velocity = rollout(net, beams, pair, feed, n) @ pinv.T
    return torch.sum(torch.square(velocity - truth), dim=2)


@dataclass
class BestWeights:
    """The weights of the epoch with the lowest validation score so far."""

    epoch: int
    score: float
    state: dict[str, Any]

    @classmethod
    def initial(cls, net: torch.nn.Module, score: float) -> BestWeights:
        return cls(0, score, copy.deepcopy(net.state_dict()))

    def offer(self, epoch: int, score: float, net: torch.nn.Module) -> float:
        """Keep ``net``'s weights if ``score`` is the lowest yet; returns ``score``."""
        if score < self.score:
            self.epoch, self.score, self.state = epoch, score, copy.deepcopy(net.state_dict())
        return score

    def restore(self, net: torch.nn.Module) -> None:
        net.load_state_dict(self.state)
        net.eval()


def descend(optimiser: torch.optim.Optimizer, loss: Tensor, clip: float | None = None) -> float:
    """One gradient step on ``loss`` (its gradient norm clipped at ``clip``); the loss."""
    optimiser.zero_grad()
    loss.backward()  # type: ignore[no-untyped-call]
    if clip is not None:
        for group in optimiser.param_groups:
            torch.nn.utils.clip_grad_norm_(group["params"], clip)
    optimiser.step()
    return float(loss.item())


def balance(part: Sequences, typical: float) -> Tensor:
    """(B, 1) weights that make every recording count alike, however agitated: each
    stretch's squared errors relative to its recording's squared agitation, times a
    ``typical`` one."""
    agitation = np.maximum(np.square(part.agitation), 1e-12)
    return torch.tensor(typical / agitation, dtype=torch.float32)[:, None]


def outage_loss(errors: Tensor, reference: dict[str, float]) -> Tensor:
    """Mean over the evaluated outage lengths of the mean squared error of their steps,
    each relative to ``reference[str(length)]`` squared (a baseline's RMSE there), so that
    every length counts alike."""
    lengths = [d for d in OUTAGE_DURATIONS if d <= errors.shape[1]]
    return torch.stack([errors[:, :d].mean() / reference[str(d)] ** 2 for d in lengths]).mean()


def protocol_rmse(
    net: RepairNet, recordings: Sequence[Recording], geometry: BeamGeometry, n: int = HISTORY
) -> dict[str, float]:
    """Vector RMSE (mean over the six pairs) of each protocol, the recordings pooled."""
    pinv = torch.tensor(np.linalg.pinv(geometry.matrix), dtype=torch.float32)
    out: dict[str, float] = {}
    net.eval()
    with torch.no_grad():
        for name in PROTOCOLS:
            duration = 1 if name == "paper" else int(name)
            stride = 1 if name == "paper" else duration + n
            data = sequences(recordings, n + duration, stride)
            rmse = []
            for p in range(len(PAIRS)):
                pair = torch.full((len(data),), p, dtype=torch.long)
                feed = torch.ones(len(data), duration)
                errors = squared_errors(net, data, pair, feed, pinv=pinv, n=n)
                rmse.append(float(torch.sqrt(errors.mean())))
            out[name] = float(np.mean(rmse))
    return out


def selection_score(scores: Sequence[dict[str, float]]) -> float:
    """Geometric mean over recordings of the mean vector RMSE over the protocols."""
    return geometric_mean([float(np.mean([s[k] for k in PROTOCOLS])) for s in scores])


def training_stretches(
    recordings: Sequence[Recording],
    config: RolloutConfig,
    *,
    geometry: BeamGeometry,
    model: BeamModel,
    rng: np.random.Generator,
    n: int = HISTORY,
) -> Sequences:
    """One epoch's stretches: the recordings as they are, and augmented copies."""
    copies = list(recordings)
    if config.augmentation is not None:
        copies += [
            config.augmentation.apply(rec, geometry, model, rng)
            for rec in recordings
            for _ in range(config.copies)
        ]
    offset = int(rng.integers(config.stride))
    return sequences(
        [Recording(r.number, r.velocity[offset:], r.beams[offset:]) for r in copies],
        n + config.steps,
        config.stride,
    )


@dataclass
class RolloutFit:
    net: RepairNet
    best_epoch: int
    best_score: float
    steps: int
    time_s: float


def fit_rollout(
    name: str,
    net: RepairNet,
    *,
    train: Sequence[Recording],
    val: Sequence[Recording],
    config: RolloutConfig,
    geometry: BeamGeometry,
    model: BeamModel,
    rng: np.random.Generator,
    progress: TextIO,
    baseline: RepairNet,
    max_steps: int | None = None,
) -> RolloutFit:
    """Adam with cosine decay; keeps the weights of the epoch with the best
    :func:`selection_score` on the validation recordings. The loss of each
    outage length is relative to ``baseline``'s error there on the training
    recordings. ``max_steps`` stops training after that many batches."""
    started = time.perf_counter()
    reference = protocol_rmse(baseline, train, geometry)
    pinv = torch.tensor(np.linalg.pinv(geometry.matrix), dtype=torch.float32)
    optimiser = torch.optim.Adam(net.parameters(), lr=config.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=config.epochs)

    def score() -> float:
        scores = [protocol_rmse(net, [rec], geometry) for rec in val]
        net.train()
        means = " ".join(f"{k} {np.mean([s[k] for s in scores]):.4f}" for k in PROTOCOLS)
        progress.write(f"{name}: validation vector RMSE, mean over recordings: {means}\n")
        return selection_score(scores)

    best = BestWeights.initial(net, score())
    progress.write(f"{name}: rollouts of {config.steps} steps, validation score {best.score:.5f}\n")
    steps = 0
    for epoch in range(1, config.epochs + 1):
        began = time.perf_counter()
        data = training_stretches(train, config, geometry=geometry, model=model, rng=rng)
        typical = float(np.mean(np.square(data.agitation)))
        own = min(1.0, epoch / max(config.ramp * config.epochs, 1.0))
        order = rng.permutation(len(data))
        total, count = 0.0, 0
        for start in range(0, len(order), config.batch):
            if max_steps is not None and steps >= max_steps:
                break
            rows = order[start : start + config.batch]
            part = data.rows(rows)
            pair = torch.from_numpy(rng.integers(len(PAIRS), size=len(rows)))
            feed = torch.from_numpy(
                (rng.random((len(rows), config.steps)) < own).astype(np.float32)
            )
            errors = squared_errors(net, part, pair, feed, pinv=pinv) * balance(part, typical)
            total += descend(optimiser, outage_loss(errors, reference), clip=1.0) * len(rows)
            steps += 1
            count += len(rows)
        schedule.step()
        value = best.offer(epoch, score(), net)
        progress.write(
            f"{name}: epoch {epoch}/{config.epochs} steps {steps} own {own:.2f} "
            f"train loss {total / max(count, 1):.4f} val score {value:.5f} "
            f"(best {best.score:.5f} @ {best.epoch}) {time.perf_counter() - began:.1f} s\n"
        )
        progress.flush()
        if max_steps is not None and steps >= max_steps:
            break
    best.restore(net)
    return RolloutFit(net, best.epoch, best.score, steps, time.perf_counter() - started)
