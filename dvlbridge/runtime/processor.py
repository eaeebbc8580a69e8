"""The processing side of the bridge: a bounded queue of ensembles and the pipeline behind it.

:class:`Processor` takes ensembles from the DVL port into a queue of
:data:`QUEUE_SIZE` that drops the oldest (a stale velocity is worse than
none), and its :meth:`Processor.run` task puts each one through the
:class:`~dvlbridge.pipeline.Pipeline`, dropping one older than
:data:`MAX_AGE_US` when its turn comes. A two-beam ensemble's repair runs in the
loop itself, with no hand-over to another thread: the
:class:`~dvlbridge.runtime.threads.ThreadedStageRunner` stops a network at its
deadline, so a repair holds the loop for at most the chain's budget. What
becomes of the outputs is the :class:`Outlet`'s business. Only then does the
shadow scorer observe the ensemble; after that, on the
inference thread, so that MAVLink is served meanwhile, the chain prepares the
next repair (:meth:`~dvlbridge.repair.chain.RepairChain.prepare`) and the
ensemble's shadow round runs, one stage's call at a time, the rest abandoned as
soon as another ensemble waits. The processor's task awaits each of those
calls before it takes the next ensemble, so the chain is never used by two
threads at once.

Each ensemble's way through is timed on CLOCK_MONOTONIC (:class:`Timing`) and,
once its messages are sent, logged at debug as ``ensemble.timing``: the time
each hand-over and step took, which ``dvlbridge bench`` reports.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Protocol

import structlog

from dvlbridge.config import Config
from dvlbridge.frames import Ensemble
from dvlbridge.pipeline import Outputs, Pipeline, RepairNeeded, configured_chain
from dvlbridge.repair.chain import RepairChain
from dvlbridge.runtime.dvl_port import wall_us
from dvlbridge.runtime.threads import DaemonExecutor, ThreadedStageRunner

log = structlog.get_logger("dvlbridge")

#: Ensembles waiting for the processor; a newer one pushes the oldest out.
QUEUE_SIZE = 8
#: An ensemble older than this when its turn comes is dropped, not processed: ArduPilot
#: refuses samples older than 500 ms, and navigation is better without a stale one.
MAX_AGE_US = 300_000
#: How long a stopping bridge waits for the stage call in progress on its inference thread.
INFERENCE_DRAIN_S = 0.5


@dataclass
class Timing:
    """CLOCK_MONOTONIC (ns) at each step of one ensemble through the processor."""

    queued: int
    dequeued: int = 0
    received: int = 0  # the pipeline solved it, or asked for a repair
    repaired: int | None = None  # the chain's answer is back in the loop
    completed: int | None = None  # the pipeline made the repaired ensemble's messages
    sent: int = 0  # the outlet has sent them

    def fields(self) -> dict[str, float | None]:
        """The steps in µs: waiting in the queue, the pipeline, the repair, the repaired
        ensemble's messages, the send (``None``: no repair)."""

        def us(a: int | None, b: int | None) -> float | None:
            return None if a is None or b is None else round((b - a) / 1e3, 1)

        solved = self.received if self.completed is None else self.completed
        return {
            "queue_us": us(self.queued, self.dequeued),
            "pipeline_us": us(self.dequeued, self.received),
            "repair_us": us(self.received, self.repaired),
            "finish_us": us(self.repaired, self.completed),
            "send_us": us(solved, self.sent),
        }


@dataclass
class ProcessorStats:
    """What the runtime counts (the pipeline counts the rest)."""

    queue_dropped: int = 0
    internal_errors: int = 0


class Outlet(Protocol):
    """Where what the pipeline made of an ensemble goes."""

    def processed(self, ensemble: Ensemble, outputs: Outputs) -> None: ...


class Processor:
    """The queue, the inference thread and the stage runner around one :class:`Pipeline`."""

    def __init__(self, pipeline: Pipeline, runner: ThreadedStageRunner, outlet: Outlet) -> None:
        """``runner`` is the one ``pipeline``'s chain was built with; the processor closes it."""
        self.pipeline = pipeline
        self.stats = ProcessorStats()
        self._runner = runner
        self._outlet = outlet
        self._inference = DaemonExecutor("repair")
        self._queue: asyncio.Queue[tuple[Ensemble, int, Timing]] = asyncio.Queue(QUEUE_SIZE)

    @property
    def waiting(self) -> bool:
        """Whether an ensemble is queued for its turn."""
        return not self._queue.empty()

    def put(self, ensemble: Ensemble, arrival_us: int) -> None:
        """Queue an ensemble that arrived at ``arrival_us``; a full queue drops its oldest."""
        if self._queue.full():
            oldest, _, _ = self._queue.get_nowait()
            self._drop_stale(oldest, "queue_full")
        self._queue.put_nowait((ensemble, arrival_us, Timing(time.monotonic_ns())))

    async def load_chain(self, config: Config) -> RepairChain:
        """The chain ``config`` names, built on the inference thread (its models load there)."""
        return await asyncio.get_running_loop().run_in_executor(
            self._inference, configured_chain, config, self._runner
        )

    def close(self) -> None:
        """Stop the inference thread, wait a little for its call in progress, stop the stages."""
        self._inference.shutdown(wait=False)
        # a shadow stage call may be in progress: a process exiting under a running
        # onnxruntime session aborts
        self._inference.join(INFERENCE_DRAIN_S)
        self._runner.close()

    async def run(self) -> None:
        while True:
            ensemble, arrival_us, timing = await self._queue.get()
            timing.dequeued = time.monotonic_ns()
            if wall_us() - arrival_us > MAX_AGE_US:
                self._drop_stale(ensemble, "too_old")
                continue
            try:
                outputs = await self._process(ensemble, arrival_us, timing)
            except asyncio.CancelledError:
                raise
            except Exception:  # one bad ensemble must not stop the bridge
                self.stats.internal_errors += 1
                log.exception("ensemble.failed", ensemble=ensemble.variable.ensemble_number)
                continue
            self._outlet.processed(ensemble, outputs)
            timing.sent = time.monotonic_ns()
            self.pipeline.flush_log()
            stage = None if outputs.estimate is None else outputs.estimate.body.stage
            number = outputs.ensemble_number
            log.debug("ensemble.timing", ensemble=number, stage=stage, **timing.fields())
            await self._after()

    async def _process(self, ensemble: Ensemble, arrival_us: int, timing: Timing) -> Outputs:
        step = self.pipeline.receive(ensemble, arrival_us, time.monotonic())
        timing.received = time.monotonic_ns()
        if isinstance(step, RepairNeeded):
            # on the loop, with no hand-over: the runner stops a network at its deadline, so
            # the loop waits at most the chain's budget
            result = self.pipeline.chain.repair(step.request, step.time_s)
            timing.repaired = time.monotonic_ns()
            outputs = self.pipeline.complete(step, result, time.monotonic())
            timing.completed = time.monotonic_ns()
            return outputs
        return step

    async def _after(self) -> None:
        """After the messages are sent: the shadow scorer observes the ensemble (bookkeeping,
        on the loop); then on the inference thread, each step given up as soon as an
        ensemble is waiting, the chain prepares the next repair and the shadow round runs,
        one stage's call (all its masked requests) at a time."""
        loop = asyncio.get_running_loop()
        work = self.pipeline.shadow_round()
        ahead = self.pipeline.ahead()
        if ahead is not None and not self.waiting:
            await loop.run_in_executor(self._inference, self.pipeline.chain.prepare, ahead)
        if work is None:
            return
        while work.pending:
            if self.waiting:
                work.abandon()
                return
            await loop.run_in_executor(self._inference, work.step)

    def _drop_stale(self, ensemble: Ensemble, why: str) -> None:
        self.stats.queue_dropped += 1
        log.debug("ensemble.dropped_stale", ensemble=ensemble.variable.ensemble_number, why=why)
