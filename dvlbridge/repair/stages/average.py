"""The paper's model-based baseline: each missing beam is the mean of its N past values."""

from __future__ import annotations

from dataclasses import dataclass

from dvlbridge.repair.base import HISTORY, Array, NotEnoughHistoryError, RepairRequest


@dataclass(frozen=True)
class AverageEstimator:
    """Mean of the last ``history`` values of each missing beam (needs that many rows)."""

    beam_sigma: float
    history: int = HISTORY
    name: str = "average"

    @property
    def inline(self) -> bool:
        """A mean of three rows: bounded, microseconds."""
        return True

    def estimate(self, request: RepairRequest) -> Array:
        if len(request.history) < self.history:
            raise NotEnoughHistoryError(self.name, self.history, len(request.history))
        missing = list(request.missing)
        out = request.beams.copy()
        out[missing] = request.history[-self.history :, missing].mean(axis=0)
        return out
