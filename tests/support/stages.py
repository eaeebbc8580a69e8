"""Repair stages that misbehave on purpose, for the chain and fault tests."""

from __future__ import annotations

import threading

from dvlbridge.repair.base import Array, RepairRequest
from dvlbridge.repair.stages.average import AverageEstimator


class HungStage:
    """A stage that blocks until released, as a model stuck in a kernel would; then it
    answers like the average."""

    name = "hung"
    beam_sigma = 0.01
    inline = False

    def __init__(self) -> None:
        self.release = threading.Event()
        self.entered = threading.Event()

    def estimate(self, request: RepairRequest) -> Array:
        self.entered.set()
        self.release.wait()
        return AverageEstimator(self.beam_sigma).estimate(request)
