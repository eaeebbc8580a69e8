"""Worker threads of the bridge: single-thread daemon executors, one per repair stage among them.

All of them are daemon threads: a stage that hangs in a model, or a port open
that blocks in the kernel, can be abandoned, never joined, so it never delays
the process's exit.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future
from concurrent.futures import TimeoutError as FutureTimeoutError
from typing import Any, ParamSpec, TypeVar

from dvlbridge.repair.base import (
    Array,
    Estimator,
    Preparing,
    RepairRequest,
    StageBusyError,
    StageTimeoutError,
    estimate_many,
)

P = ParamSpec("P")
T = TypeVar("T")


class DaemonExecutor(Executor):
    """An executor with one daemon worker thread.

    A call blocked in I/O (a serial open of ``socket://`` to an unreachable
    host waits 5 s in pyserial) never delays the process's exit, which a
    ThreadPoolExecutor's joined workers would.
    """

    def __init__(self, name: str) -> None:
        self._jobs: queue.SimpleQueue[Callable[[], None] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while (job := self._jobs.get()) is not None:
            job()

    def submit(self, fn: Callable[P, T], /, *args: P.args, **kwargs: P.kwargs) -> Future[T]:
        future: Future[T] = Future()

        def job() -> None:
            if not future.set_running_or_notify_cancel():
                return
            try:
                future.set_result(fn(*args, **kwargs))
            except BaseException as err:  # handed to the waiting caller
                future.set_exception(err)

        self._jobs.put(job)
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._jobs.put(None)
        if wait:
            self._thread.join()

    def join(self, timeout_s: float) -> None:
        """Wait at most ``timeout_s`` for the job in progress (after :meth:`shutdown`)."""
        self._thread.join(timeout_s)


class ThreadedStageRunner:
    """A :class:`~dvlbridge.repair.base.StageRunner` that enforces the deadline.

    Each stage runs on its own worker thread (onnxruntime releases the GIL
    while it computes), its :meth:`prepare` calls too. A stage that overruns
    is abandoned for this frame and reported busy until it finishes, so a hung
    model costs one timeout, then an immediate hand-over on every later frame.
    """

    def __init__(self) -> None:
        self._workers: dict[str, DaemonExecutor] = {}
        self._pending: dict[str, Future[Any]] = {}

    def _run(self, stage: Estimator, call: Callable[[], T], timeout_s: float) -> T:
        pending = self._pending.get(stage.name)
        if pending is not None and not pending.done():
            raise StageBusyError(stage.name)
        worker = self._workers.get(stage.name)
        if worker is None:
            worker = self._workers[stage.name] = DaemonExecutor(f"stage-{stage.name}")
        future = worker.submit(call)
        self._pending[stage.name] = future
        try:
            return future.result(timeout=max(0.0, timeout_s))
        except FutureTimeoutError as err:
            raise StageTimeoutError(stage.name) from err

    def __call__(self, stage: Estimator, request: RepairRequest, timeout_s: float) -> Array:
        return self._run(stage, lambda: stage.estimate(request), timeout_s)

    def many(self, stage: Estimator, requests: Sequence[RepairRequest], timeout_s: float) -> Array:
        return self._run(stage, lambda: estimate_many(stage, requests), timeout_s)

    def prepare(self, stage: Preparing, history: Array, timeout_s: float) -> None:
        self._run(stage, lambda: stage.prepare(history), timeout_s)

    def close(self) -> None:
        for worker in self._workers.values():
            worker.shutdown(wait=False)
        self._workers.clear()
        self._pending.clear()
