"""The repair networks as PyTorch modules, with their normalisation inside the graph.

Every network has the same exported interface, so one runtime class serves
them all:

* ``history`` (batch, N, 4): the N past beam vectors, m/s, oldest first;
* ``current`` (batch, 4): the current beams, m/s, 0 at the missing two;
* ``pair`` (batch, 6): one-hot of the missing pair, in the order of
  :data:`dvlbridge_lab.training.dataset.PAIRS`;
* output ``missing`` (batch, 2): the two missing beams, m/s, in index order.

One model is told which pair is missing instead of one model per pair: the
six pairs share the dynamics to learn, every window trains every model, and
two files replace twelve. Each network predicts a change from the last
value (beam nets) or from the constrained estimate (constrained net), scaled
by the training data's one-step beam change, so it starts near a sound
baseline.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from dvlbridge.repair.base import PAIRS, Array
from dvlbridge.repair.manifest import Normalisation
from dvlbridge.repair.stages.constrained import (
    LEVEL_GAIN_PER_S,
    MIN_HEAVE_DIRECTION,
    constraint_line,
)

INPUT_NAMES = ("history", "current", "pair")
OUTPUT_NAME = "missing"


def _selection() -> Tensor:
    """(6, 4, 2): column j of pair p picks that pair's j-th missing beam."""
    sel = torch.zeros(len(PAIRS), 4, 2)
    for p, (a, b) in enumerate(PAIRS):
        sel[p, a, 0] = 1.0
        sel[p, b, 1] = 1.0
    return sel


class RepairNet(nn.Module):
    """Shared front end: normalises inputs and selects the missing beams of the pair."""

    mean: Tensor
    sel: Tensor

    def __init__(self, norm: Normalisation) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(norm.beam_mean, dtype=torch.float32))
        self.beam_std = norm.beam_std
        self.step_std = norm.step_std
        self.register_buffer("sel", _selection())

    def forward(self, history: Tensor, current: Tensor, pair: Tensor) -> Tensor:
        sel = torch.einsum("bp,pij->bij", pair, self.sel)
        measured = 1.0 - sel.sum(dim=2)
        last = history[:, -1, :]
        steps = torch.cat(
            [(history - self.mean) / self.beam_std, (history - last[:, None, :]) / self.step_std],
            dim=2,
        )
        change = (current - last) * measured / self.step_std
        return self.head(history, current * measured, pair, sel, steps=steps, change=change)

    def head(
        self,
        history: Tensor,
        current: Tensor,
        pair: Tensor,
        sel: Tensor,
        *,
        steps: Tensor,
        change: Tensor,
    ) -> Tensor:
        raise NotImplementedError


class BeamNet(RepairNet):
    """Beam-space networks: missing = last value + step_std * features -> FC."""

    def __init__(self, norm: Normalisation, features: nn.Module, width: int, hidden: int) -> None:
        super().__init__(norm)
        self.features = features
        self.fc = nn.Sequential(
            nn.Linear(width + 4 + len(PAIRS), hidden), nn.ReLU(), nn.Linear(hidden, 2)
        )

    def head(
        self,
        history: Tensor,
        current: Tensor,
        pair: Tensor,
        sel: Tensor,
        *,
        steps: Tensor,
        change: Tensor,
    ) -> Tensor:
        base = torch.einsum("bi,bij->bj", history[:, -1, :], sel)
        delta: Tensor = self.fc(torch.cat([self.features(steps), change, pair], dim=1))
        return base + delta * self.step_std


class _LstmFeatures(nn.Module):
    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.lstm = nn.LSTM(input_size=8, hidden_size=hidden, batch_first=True)

    def forward(self, steps: Tensor) -> Tensor:
        out, _ = self.lstm(steps)
        last: Tensor = out[:, -1, :]
        return last


class _ConvFeatures(nn.Module):
    def __init__(self, history: int, width: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv1d(8, 6, kernel_size=2),
            nn.ReLU(),
            nn.Flatten(),
            nn.Dropout(0.2),
            nn.Linear(6 * (history - 1), width),
            nn.ReLU(),
            nn.Linear(width, width),
            nn.ReLU(),
        )

    def forward(self, steps: Tensor) -> Tensor:
        out: Tensor = self.net(steps.transpose(1, 2))
        return out


def missbeamnet(norm: Normalisation, history: int) -> BeamNet:
    """MissBeamNet: LSTM (hidden 500) over the past beams, + current beams -> FC."""
    del history  # the LSTM takes any length
    return BeamNet(norm, _LstmFeatures(500), width=500, hidden=128)


def libeamsnet(norm: Normalisation, history: int) -> BeamNet:
    """LiBeamsNet: Conv1d (6 filters, size 2), flatten, dropout 0.2, FC; current beams last."""
    return BeamNet(norm, _ConvFeatures(history, 64), width=64, hidden=32)


def pair_frame(n: Array) -> Array:
    """Rows u1, u2, n: u1 the forward axis projected on the plane normal to n, u2 = n x u1."""
    axis = np.array([1.0, 0.0, 0.0])
    u1 = axis - (axis @ n) * n
    if np.linalg.norm(u1) < 1e-6:
        u1 = np.array([0.0, 0.0, 1.0]) - n[2] * n
    u1 = u1 / np.linalg.norm(u1)
    return np.stack([u1, np.cross(n, u1), n])


class ConstrainedNet(RepairNet):
    """The constrained estimator plus a learned correction of the free component t.

    The graph computes the constraint line ``v_p + t n`` of the pair, the
    constant-velocity ``t0 = n . v_{k-1}``, and adds ``dt`` from an MLP over
    the two recent velocity changes and the measured change of the in-plane
    components, all expressed in the pair's own frame (u1, u2 spanning the
    measured plane, n): the same physics then reads the same for every
    pair. The last layer starts at zero, so an untrained net is the
    constrained estimator.
    """

    solve: Tensor
    direction: Tensor
    frame: Tensor
    matrix: Tensor
    pinv: Tensor
    #: Features besides the pair's one-hot, and outputs of the MLP.
    FEATURES = 8
    OUTPUTS = 1

    def __init__(self, norm: Normalisation, matrix: Array, hidden: int = 64) -> None:
        super().__init__(norm)
        lines = [constraint_line(matrix, pair) for pair in PAIRS]
        solve = np.zeros((len(PAIRS), 3, 4))
        for p, (pair, line) in enumerate(zip(PAIRS, lines, strict=True)):
            measured = [i for i in range(4) if i not in pair]
            solve[p][:, measured] = line.solve
        as_tensor = torch.tensor
        self.register_buffer("solve", as_tensor(solve, dtype=torch.float32))
        self.register_buffer(
            "direction", as_tensor(np.stack([ln.direction for ln in lines]), dtype=torch.float32)
        )
        self.register_buffer(
            "frame",
            as_tensor(np.stack([pair_frame(ln.direction) for ln in lines]), dtype=torch.float32),
        )
        self.register_buffer("matrix", as_tensor(matrix, dtype=torch.float32))
        self.register_buffer("pinv", as_tensor(np.linalg.pinv(matrix), dtype=torch.float32))
        # A beam change of step_std is a velocity change of about this much.
        self.velocity_step = norm.step_std * float(np.linalg.norm(np.linalg.pinv(matrix), 2))
        self.mlp = nn.Sequential(
            nn.Linear(self.FEATURES + len(PAIRS), hidden),
            nn.Tanh(),
            nn.Linear(hidden, hidden),
            nn.Tanh(),
            nn.Linear(hidden, self.OUTPUTS),
        )
        last = self.mlp[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def head(
        self,
        history: Tensor,
        current: Tensor,
        pair: Tensor,
        sel: Tensor,
        *,
        steps: Tensor,
        change: Tensor,
    ) -> Tensor:
        velocity = history @ self.pinv.T  # (batch, N, 3)
        n = pair @ self.direction  # (batch, 3)
        v_p = torch.einsum("bp,pij,bj->bi", pair, self.solve, current)
        last = velocity[:, -1, :]
        t0 = (n * last).sum(dim=1, keepdim=True)
        frame = torch.einsum("bp,pij->bij", pair, self.frame)

        features = torch.cat([self.features(frame, velocity, v_p + t0 * n), pair], dim=1)
        t = self.free_component(pair, v_p, t0, features)
        beams = (v_p + t * n) @ self.matrix.T
        return torch.einsum("bi,bij->bj", beams, sel)

    def free_component(self, pair: Tensor, v_p: Tensor, t0: Tensor, features: Tensor) -> Tensor:
        """``t0`` plus the MLP's correction, in units of ``velocity_step``."""
        out: Tensor = t0 + self.mlp(features) * self.velocity_step
        return out

    def features(self, frame: Tensor, velocity: Tensor, held: Tensor) -> Tensor:
        """The measured change of the in-plane components and the two recent velocity
        changes, in the pair's frame, in units of ``velocity_step``; ``held`` is the
        constrained estimate."""

        def local(x: Tensor) -> Tensor:
            return torch.einsum("bij,bj->bi", frame, x) / self.velocity_step

        last = velocity[:, -1, :]
        return torch.cat(
            [
                local(held - last)[:, :2],
                local(last - velocity[:, -2, :]),
                local(velocity[:, -2, :] - velocity[:, -3, :]),
            ],
            dim=1,
        )


#: The gain of the heave prior before training, per sample: ``level``'s gain per second, so that
#: an untrained OutageNet answers as ``level`` does at 1 s (on the 1 s recordings 1-11 a fixed
#: gain of 0.1 per sample is about the best single value for outages of 5-30 samples).
HEAVE_GAIN = LEVEL_GAIN_PER_S


class OutageNet(ConstrainedNet):
    """The constrained net with a heave prior, trained for sustained outages.

    A vehicle that flies level hardly moves along the DVL's vertical axis.
    When the pair's constraint line is not horizontal, the line holds one
    velocity without heave, at ``t_z = -v_p,z / n_z``. The answer's free
    component is ``t0 + g (t_z - t0) + dt``: the constrained estimate pulled
    towards the heave-free one by a learned gain ``g`` in (0, 1), plus a
    learned correction ``dt``. Within an outage the pull repeats every
    sample, so the estimate settles on the heave-free velocity instead of
    drifting with the last measured one. Both ``g`` and ``dt`` come from one
    MLP over the constrained net's features, the constrained estimate and
    the heave of the last velocity, in the pair's frame; its last layer starts
    at zero (``g`` then is :data:`HEAVE_GAIN`). It is trained on rollouts in
    which its own repairs fill the history
    (:mod:`dvlbridge_lab.training.rollout`), and its answer honours the
    measured beams by construction.
    """

    inverse_heave: Tensor
    OUTPUTS = 2
    FEATURES = ConstrainedNet.FEATURES + 5

    def __init__(self, norm: Normalisation, matrix: Array, hidden: int = 64) -> None:
        super().__init__(norm, matrix, hidden)
        self.level_scale = norm.beam_std * float(np.linalg.norm(np.linalg.pinv(matrix), 2))
        heave = self.direction[:, 2]
        # 0 where the line is (nearly) horizontal: no heave-free velocity to pull towards.
        self.register_buffer(
            "inverse_heave",
            torch.where(heave.abs() > MIN_HEAVE_DIRECTION, 1.0 / heave, torch.zeros_like(heave)),
        )
        self.gain_logit = float(np.log(HEAVE_GAIN / (1.0 - HEAVE_GAIN)))

    def free_component(self, pair: Tensor, v_p: Tensor, t0: Tensor, features: Tensor) -> Tensor:
        inverse = (pair @ self.inverse_heave)[:, None]
        pull = -v_p[:, 2:3] * inverse - t0 * (inverse != 0)
        out: Tensor = self.mlp(torch.cat([features, pull / self.velocity_step], dim=1))
        gain = torch.sigmoid(self.gain_logit + out[:, 1:2])
        return t0 + gain * pull + out[:, :1] * self.velocity_step

    def features(self, frame: Tensor, velocity: Tensor, held: Tensor) -> Tensor:
        level = torch.einsum("bij,bj->bi", frame, held) / self.level_scale
        heave = velocity[:, -1, 2:3] / self.velocity_step
        return torch.cat([super().features(frame, velocity, held), level, heave], dim=1)


class SeedAverage(nn.Module):
    """The mean estimate of networks trained alike from different seeds, as one graph.

    Each member's error is partly its own (its initial weights and batch
    order); the mean keeps what they share, so it varies less than any one.
    The interface is that of its members.
    """

    def __init__(self, members: Sequence[RepairNet]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, history: Tensor, current: Tensor, pair: Tensor) -> Tensor:
        return torch.stack([m(history, current, pair) for m in self.members]).mean(dim=0)
