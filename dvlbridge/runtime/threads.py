"""Worker threads of the bridge: single-thread daemon executors, the stage runner and its
watchdog.

All of them are daemon threads: a stage that hangs, or a port open that
blocks in the kernel, can be abandoned, never joined, so it never delays the
process's exit.
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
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
    Stop,
    Stoppable,
    estimate_many,
    stoppable,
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


class Watchdog:
    """One daemon thread that stops the calls it watches at their deadlines.

    :meth:`arm` starts watching a call's :class:`~dvlbridge.repair.base.Stop`;
    if the call is still watched ``timeout_s`` later, the watchdog sets its
    ``terminate``. :meth:`disarm` ends the watch and says whether it fired.
    The thread starts with the first call watched; the calling thread never
    waits for it.
    """

    def __init__(self, name: str = "stage-watchdog") -> None:
        self._name = name
        self._changed = threading.Condition()
        self._watched: dict[int, tuple[float, Stop]] = {}  # token -> (deadline, stop)
        self._fired: set[int] = set()
        self._tokens = itertools.count()
        self._thread: threading.Thread | None = None
        self._closed = False

    def arm(self, stop: Stop, timeout_s: float) -> int:
        """Watch ``stop`` for ``timeout_s`` from now; the token is :meth:`disarm`'s."""
        with self._changed:
            if self._thread is None:
                self._thread = threading.Thread(target=self._loop, name=self._name, daemon=True)
                self._thread.start()
            token = next(self._tokens)
            self._watched[token] = (time.monotonic() + timeout_s, stop)
            self._changed.notify()
        return token

    def disarm(self, token: int) -> bool:
        """Stop watching; whether the deadline passed first (the call was told to stop)."""
        with self._changed:
            self._watched.pop(token, None)
            fired = token in self._fired
            self._fired.discard(token)
        return fired

    def close(self) -> None:
        with self._changed:
            self._closed = True
            self._changed.notify()

    def _loop(self) -> None:
        with self._changed:
            while not self._closed:
                if not self._watched:
                    self._changed.wait()
                    continue
                token, (deadline, stop) = min(self._watched.items(), key=lambda kv: kv[1][0])
                left = deadline - time.monotonic()
                if left > 0:
                    self._changed.wait(left)
                    continue
                stop.terminate = True
                del self._watched[token]
                self._fired.add(token)


class ThreadedStageRunner:
    """A :class:`~dvlbridge.repair.base.StageRunner` that enforces the deadline.

    A :class:`~dvlbridge.repair.base.Stoppable` stage (a network in
    onnxruntime) runs on the calling thread, with no hand-over, while a
    :class:`Watchdog` tells it to stop at the deadline; it then stops before
    the graph's next node. A call that had to be told, whether it stopped or
    still answered late, is a timeout. Any other stage runs on its own worker
    thread (onnxruntime releases the GIL while it computes), its
    :meth:`prepare` calls too. One that overruns is abandoned for this frame
    and reported busy until it finishes, so a hung stage costs one timeout,
    then an immediate hand-over on every later frame.
    """

    def __init__(self) -> None:
        self._workers: dict[str, DaemonExecutor] = {}
        self._pending: dict[str, Future[Any]] = {}
        self._watchdog = Watchdog()

    def _watched(self, stage: Stoppable, call: Callable[[Stop], T], timeout_s: float) -> T:
        if timeout_s <= 0:
            raise StageTimeoutError(stage.name)
        stop = stage.stop_token()
        token = self._watchdog.arm(stop, timeout_s)
        try:
            answer = call(stop)
        except Exception as err:
            if self._watchdog.disarm(token):
                raise StageTimeoutError(stage.name) from err
            raise
        if self._watchdog.disarm(token):
            raise StageTimeoutError(stage.name)
        return answer

    def _threaded(self, stage: Estimator, call: Callable[[], T], timeout_s: float) -> T:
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
        if (net := stoppable(stage)) is not None:
            answer: Array = self.many(net, (request,), timeout_s)[0]
            return answer
        return self._threaded(stage, lambda: stage.estimate(request), timeout_s)

    def many(self, stage: Estimator, requests: Sequence[RepairRequest], timeout_s: float) -> Array:
        if (net := stoppable(stage)) is not None:
            return self._watched(net, lambda stop: net.estimate_many(requests, stop), timeout_s)
        return self._threaded(stage, lambda: estimate_many(stage, requests), timeout_s)

    def prepare(self, stage: Preparing, history: Array, timeout_s: float) -> None:
        if (net := stoppable(stage)) is not None:
            self._watched(net, lambda stop: net.prepare(history, stop), timeout_s)
        else:
            self._threaded(stage, lambda: stage.prepare(history), timeout_s)

    def close(self) -> None:
        for worker in self._workers.values():
            worker.shutdown(wait=False)
        self._workers.clear()
        self._pending.clear()
        self._watchdog.close()
