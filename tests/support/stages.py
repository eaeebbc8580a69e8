"""Repair stages that misbehave on purpose, for the chain and fault tests."""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np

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


#: Long enough for any machine, however busy: a wait this long means a test has failed.
GENEROUS_S = 30.0


class StopFlag:
    """A :class:`~dvlbridge.repair.base.Stop` whose ``terminate`` can be waited for."""

    def __init__(self) -> None:
        self.told = threading.Event()

    @property
    def terminate(self) -> bool:
        return self.told.is_set()

    @terminate.setter
    def terminate(self, value: bool) -> None:
        if value:
            self.told.set()


class StoppableStage:
    """A :class:`~dvlbridge.repair.base.Stoppable` stage, as a network in onnxruntime is:
    it records the thread each call ran on and the stop it was given. With ``hang`` a call
    waits until it is told to stop, then raises as onnxruntime does, or with ``late``
    answers anyway, as a step that cannot be stopped would. It answers like the average."""

    name = "stoppable"
    beam_sigma = 0.01
    inline = False
    prepares = True
    stops = True

    def __init__(self, *, hang: bool = False, late: bool = False) -> None:
        self.hang = hang
        self.late = late
        self.calls: list[tuple[str, StopFlag | None]] = []

    @property
    def prepare_counts(self) -> dict[str, int]:
        return {"ready": 0, "computed": 0}

    def stop_token(self) -> StopFlag:
        return StopFlag()

    def _step(self, stop: StopFlag | None) -> None:
        self.calls.append((threading.current_thread().name, stop))
        if not self.hang:
            return
        if stop is None or not stop.told.wait(GENEROUS_S):
            raise AssertionError("the stage was never told to stop")
        if not self.late:
            raise RuntimeError("Exiting due to terminate flag being set to true.")

    def estimate(self, request: RepairRequest) -> Array:
        answer: Array = self.estimate_many((request,))[0]
        return answer

    def estimate_many(
        self, requests: Sequence[RepairRequest], stop: StopFlag | None = None
    ) -> Array:
        self._step(stop)
        return np.array([AverageEstimator(self.beam_sigma).estimate(r) for r in requests])

    def prepare(self, history: Array, stop: StopFlag | None = None) -> None:
        self._step(stop)
