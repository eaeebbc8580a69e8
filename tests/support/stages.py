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


class PreparingStage:
    """A stage with work to do ahead (:class:`~dvlbridge.repair.base.Preparing`): it records
    each ``prepare`` call and the thread it ran on; with ``hang`` it blocks there until
    released, with ``fail`` it raises. It answers like the average."""

    beam_sigma = 0.01
    inline = False
    prepares = True

    def __init__(self, name: str, *, hang: bool = False, fail: bool = False) -> None:
        self.name = name
        self.hang = hang
        self.fail = fail
        self.release = threading.Event()
        self.prepared: list[tuple[str, Array]] = []

    @property
    def prepare_counts(self) -> dict[str, int]:
        return {"ready": 0, "computed": 0}

    def prepare(self, history: Array) -> None:
        self.prepared.append((threading.current_thread().name, history.copy()))
        if self.fail:
            raise RuntimeError("prepare exploded")
        if self.hang:
            self.release.wait()

    def estimate(self, request: RepairRequest) -> Array:
        return AverageEstimator(self.beam_sigma).estimate(request)
