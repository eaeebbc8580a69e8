"""The paper's accuracy metrics (Cohen & Klein eqs. 6-9) and the velocity-vector RMSE.

The four paper metrics compare the *norm* of the estimated velocity with the
norm of the true one. ``vector_rmse`` is the RMS of ``|v_hat - v|``: it also
sees errors that leave the norm unchanged (a lateral error).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from dvlbridge.repair.base import Array

NAMES = ("rmse", "mae", "r2", "vaf", "vector_rmse")


@dataclass(frozen=True)
class Metrics:
    rmse: float  # m/s, eq. 6
    mae: float  # m/s, eq. 7
    r2: float  # eq. 8
    vaf: float  # percent, eq. 9
    vector_rmse: float  # m/s

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def velocity_metrics(estimate: Array, truth: Array) -> Metrics:
    """Metrics of estimated velocities (K, 3) against the true ones (K, 3)."""
    if estimate.shape != truth.shape or estimate.ndim != 2 or len(estimate) == 0:
        raise ValueError(f"need two equal (K, 3) arrays, got {estimate.shape}, {truth.shape}")
    speed = np.linalg.norm(truth, axis=1)
    error = np.linalg.norm(estimate, axis=1) - speed
    spread = float(np.sum(np.square(speed - speed.mean())))
    variance = float(np.var(speed))
    return Metrics(
        rmse=float(np.sqrt(np.mean(np.square(error)))),
        mae=float(np.mean(np.abs(error))),
        r2=1.0 - float(np.sum(np.square(error))) / spread if spread > 0 else float("nan"),
        vaf=(1.0 - float(np.var(error)) / variance) * 100.0 if variance > 0 else float("nan"),
        vector_rmse=float(np.sqrt(np.mean(np.sum(np.square(estimate - truth), axis=1)))),
    )


def mean_metrics(per_pair: Iterable[Metrics]) -> Metrics:
    """The plain mean of each metric (the paper's mean over the six missing pairs)."""
    rows = [m.as_dict() for m in per_pair]
    if not rows:
        raise ValueError("no metrics to average")
    return Metrics(**{k: float(np.mean([r[k] for r in rows])) for k in NAMES})


def geometric_mean(values: Sequence[float]) -> float:
    """The selection score over validation recordings: each recording weighs the same.

    A pooled RMSE would be decided by the most agitated recording alone.
    """
    return float(np.exp(np.mean(np.log(values))))
