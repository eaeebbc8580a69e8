"""The bridge's concurrency: tasks, queues, threads, signals and clocks live here alone.

:class:`Bridge` runs, in one :class:`asyncio.TaskGroup`:

* the reader: the DVL port is read in a dedicated thread (a blocking read
  with a short timeout, through ``run_in_executor``), bytes go through the
  sans-IO PD0 decoder, ensembles into a bounded queue that drops the oldest
  (a stale velocity is worse than none); a vanished port is reopened with
  capped exponential backoff;
* the processor: ensembles -> :class:`~dvlbridge.velocity.VelocitySolver`;
  two-beam ensembles go to the repair chain in another thread (its stages on
  :class:`ThreadedStageRunner` threads), so inference never blocks MAVLink;
* the heartbeat (1 Hz by default), which also keeps the endpoint connected
  and asks the autopilot for ATTITUDE until it streams it;
* periodic statistics, and systemd's watchdog pings.

MAVLink input is read with ``loop.add_reader``. SIGTERM/SIGINT stop it
(within a second), SIGHUP reloads the configuration.

Measurement times: ``usec`` is the ensemble's RTC mapped to the vehicle's
system clock (CLOCK_REALTIME, microseconds since the Unix epoch) by
:class:`~dvlbridge.velocity.MeasurementClock`.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import queue
import signal
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import Executor, Future
from concurrent.futures import TimeoutError as FutureTimeoutError
from dataclasses import dataclass, field
from typing import ParamSpec, TypeVar

import structlog

from dvlbridge import logs
from dvlbridge.config import Config
from dvlbridge.errors import ConfigError, TransportError
from dvlbridge.frames import Ensemble
from dvlbridge.geometry import PAPER_BEAM_ANGLE_DEG, BeamGeometry
from dvlbridge.mavlink_out import (
    MSG_ID_ATTITUDE,
    SEVERITY_INFO,
    SEVERITY_WARNING,
    MavlinkEncoder,
    MavlinkParser,
)
from dvlbridge.pd0 import DecodeError, Pd0Decoder
from dvlbridge.repair.base import (
    Array,
    Estimator,
    RepairRequest,
    StageBusyError,
    StageRunner,
    StageTimeoutError,
)
from dvlbridge.repair.chain import RepairChain, RepairFailure, RepairResult, build_chain
from dvlbridge.transport import ByteSource, Endpoint
from dvlbridge.transport.mavlink_endpoints import open_endpoint
from dvlbridge.transport.serial_source import Backoff, SerialSource
from dvlbridge.velocity import (
    Attitude,
    BodyVelocity,
    MeasurementClock,
    NoVelocity,
    PendingRepair,
    VelocityEstimate,
    VelocitySolver,
    to_ned,
)

log = structlog.get_logger("dvlbridge")
P = ParamSpec("P")
T = TypeVar("T")

#: Ensembles waiting for the processor; a newer one pushes the oldest out.
QUEUE_SIZE = 8
#: An ensemble older than this when its turn comes is dropped, not processed: ArduPilot
#: refuses samples older than 500 ms, and navigation is better without a stale one.
MAX_AGE_US = 300_000
#: Outcomes of a chain attempt that mean the stage ran out of time.
BUDGET_OUTCOMES = frozenset({"timeout", "busy"})
#: Beam angle of the chain's default geometry when the configuration leaves it to the
#: instrument (requests carry the real one).


class _StageWorker:
    """One daemon thread per stage: a hung stage can be abandoned, never joined."""

    def __init__(self, name: str) -> None:
        self._jobs: queue.SimpleQueue[tuple[Estimator, RepairRequest, Future[Array]] | None] = (
            queue.SimpleQueue()
        )
        self._thread = threading.Thread(target=self._loop, name=f"stage-{name}", daemon=True)
        self._thread.start()
        self.pending: Future[Array] | None = None

    def _loop(self) -> None:
        while (job := self._jobs.get()) is not None:
            stage, request, future = job
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(stage.estimate(request))
            except BaseException as err:  # handed to the waiting caller
                future.set_exception(err)

    def submit(self, stage: Estimator, request: RepairRequest) -> Future[Array]:
        future: Future[Array] = Future()
        self._jobs.put((stage, request, future))
        self.pending = future
        return future

    def stop(self) -> None:
        self._jobs.put(None)


class ThreadedStageRunner:
    """A :class:`~dvlbridge.repair.base.StageRunner` that enforces the deadline.

    Each stage runs on its own worker thread (onnxruntime releases the GIL
    while it computes). A stage that overruns is abandoned for this frame
    and reported busy until it finishes, so a hung model costs one timeout,
    then an immediate hand-over on every later frame.
    """

    def __init__(self) -> None:
        self._workers: dict[str, _StageWorker] = {}

    def __call__(self, stage: Estimator, request: RepairRequest, timeout_s: float) -> Array:
        worker = self._workers.get(stage.name)
        if worker is None:
            worker = self._workers[stage.name] = _StageWorker(stage.name)
        elif worker.pending is not None and not worker.pending.done():
            raise StageBusyError(stage.name)
        future = worker.submit(stage, request)
        try:
            return future.result(timeout=max(0.0, timeout_s))
        except FutureTimeoutError as err:
            raise StageTimeoutError(stage.name) from err

    def close(self) -> None:
        for worker in self._workers.values():
            worker.stop()
        self._workers.clear()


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


# -- systemd notification ---------------------------------------------------


def sd_notify(message: str, environ: dict[str, str] | None = None) -> bool:
    """Send one sd_notify datagram (``READY=1``, ``WATCHDOG=1``); False without a socket."""
    address = (os.environ if environ is None else environ).get("NOTIFY_SOCKET", "")
    if not address:
        return False
    if address.startswith("@"):
        address = "\0" + address[1:]  # abstract namespace
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            sock.sendto(message.encode(), address)
    except OSError:
        return False
    return True


def watchdog_interval(environ: dict[str, str] | None = None) -> float | None:
    """Half of $WATCHDOG_USEC in seconds (ping twice per period), None when unset."""
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC", "")
    pid = env.get("WATCHDOG_PID", "")
    if not usec.isdigit() or int(usec) == 0 or (pid and pid != str(os.getpid())):
        return None
    return int(usec) / 2e6


# -- the bridge ------------------------------------------------------------


@dataclass
class BridgeStats:
    """Counters logged periodically as one ``stats`` event."""

    ensembles: int = 0
    velocities_sent: int = 0
    stages: Counter[str] = field(default_factory=Counter)
    no_velocity: Counter[str] = field(default_factory=Counter)
    budget_misses: int = 0
    queue_dropped: int = 0
    reconnects: int = 0
    attitude_fallbacks: int = 0
    internal_errors: int = 0


@dataclass(frozen=True)
class Sources:
    """Builds the I/O a configuration names (tests substitute loopbacks)."""

    source: Callable[[Config], ByteSource] = lambda c: SerialSource(c.serial.port, c.serial.baud)
    endpoint: Callable[[Config], Endpoint] = lambda c: open_endpoint(c.mavlink.url)


def make_chain(config: Config, runner: StageRunner) -> RepairChain:
    """The configured repair chain.

    The geometry given here is only the model-based stages' default: every
    request carries the geometry of its own ensemble (with ``beam_angle_deg =
    "auto"``, from the fixed leader), and those stages solve with that. It also
    decides whether ``repair.geometry_mismatch`` is logged for the networks.
    """
    dvl = config.dvl
    geometry = BeamGeometry.create(
        dvl.layout, dvl.beam_angle_deg or PAPER_BEAM_ANGLE_DEG, dvl.convex is not False
    )
    return build_chain(
        config.repair.order, config.budget_s, runner, config.models_path, geometry=geometry
    )


class Bridge:
    """The running bridge; everything concurrent in the product happens here."""

    def __init__(
        self,
        config: Config,
        *,
        sources: Sources | None = None,
        reload: Callable[[], Config] | None = None,
    ) -> None:
        self.sources = sources or Sources()
        self._reload = reload
        self.stats = BridgeStats()
        self._runner = ThreadedStageRunner()
        self._io = DaemonExecutor("dvl-read")
        self._inference = DaemonExecutor("repair")
        self._queue: asyncio.Queue[tuple[Ensemble, int]] = asyncio.Queue(QUEUE_SIZE)
        self._decoder = Pd0Decoder()
        self._clock = MeasurementClock()
        self._stop = asyncio.Event()
        self._reopen_source = False
        self._tasks: list[asyncio.Task[None]] = []
        self._watched_fd: int | None = None
        self._attitude: tuple[Attitude, float] | None = None  # (attitude, monotonic time)
        self._attitude_source: str | None = None
        self._velocity_ok: bool | None = None
        self._discontinuity = False
        self.reset_counter = 0
        self._started = time.monotonic()
        self.source = self.sources.source(config)
        self.endpoint = self.sources.endpoint(config)
        self.encoder = MavlinkEncoder(config.mavlink.system_id, config.mavlink.component_id)
        self._apply(config, make_chain(config, self._runner))

    def _apply(self, config: Config, chain: RepairChain) -> None:
        self.config = config
        self.chain = chain
        self.solver = VelocitySolver(config.dvl)
        mav = config.mavlink
        if (mav.system_id, mav.component_id) != (self.encoder.system_id, self.encoder.component_id):
            self.encoder = MavlinkEncoder(mav.system_id, mav.component_id)
        self.parser = MavlinkParser(mav.target_system)

    def stop(self) -> None:
        self._stop.set()

    # -- lifecycle ---------------------------------------------------------

    async def run(self) -> None:
        """Run until :meth:`stop` (or SIGTERM/SIGINT); then release every resource."""
        loop = asyncio.get_running_loop()
        handled = []
        for sig, handler in (
            (signal.SIGTERM, self.stop),
            (signal.SIGINT, self.stop),
            (signal.SIGHUP, self._on_sighup),
        ):
            with contextlib.suppress(ValueError, RuntimeError):  # not the main thread
                loop.add_signal_handler(sig, handler)
                handled.append(sig)
        log.info(
            "bridge.starting",
            port=self.source.name,
            mavlink=self.endpoint.name,
            stages=list(self.chain.names),
            unavailable=list(self.chain.unavailable),
            attitude=self.config.attitude.source,
            layout=self.config.dvl.layout,
        )
        try:
            async with asyncio.TaskGroup() as group:
                self._tasks = [
                    group.create_task(self._read_loop(), name="read"),
                    group.create_task(self._process_loop(), name="process"),
                    group.create_task(self._heartbeat_loop(), name="heartbeat"),
                    group.create_task(self._stats_loop(), name="stats"),
                    group.create_task(self._watchdog_loop(), name="watchdog"),
                ]
                sd_notify("READY=1")
                await self._stop.wait()
                sd_notify("STOPPING=1")
                for task in self._tasks:
                    task.cancel()
        finally:
            for sig in handled:
                loop.remove_signal_handler(sig)
            self._unwatch()
            self._io.shutdown(wait=False)
            self._inference.shutdown(wait=False)
            self._runner.close()
            self.source.close()
            self.endpoint.close()
            self._log_stats("stats.final")
            log.info("bridge.stopped")

    def _on_sighup(self) -> None:
        task = asyncio.get_running_loop().create_task(self._reload_config(), name="reload")
        self._tasks.append(task)
        task.add_done_callback(self._tasks.remove)

    async def _reload_config(self) -> None:
        if self._reload is None:
            log.warning("config.reload_unsupported")
            return
        loop = asyncio.get_running_loop()
        try:
            config = self._reload()
            chain = await loop.run_in_executor(self._inference, make_chain, config, self._runner)
        except ConfigError as err:
            log.error("config.reload_failed", problems=err.problems)
            return
        old = self.config
        logs.configure(config.log.format, config.log.level)
        self._apply(config, chain)
        if (config.serial.port, config.serial.baud) != (old.serial.port, old.serial.baud):
            self._reopen_source = True
        if config.mavlink.url != old.mavlink.url:
            self._unwatch()
            self.endpoint.close()
            self.endpoint = self.sources.endpoint(config)
        self._mark_discontinuity()
        log.info(
            "config.reloaded",
            stages=list(chain.names),
            unavailable=list(chain.unavailable),
            port=config.serial.port,
            mavlink=config.mavlink.url,
        )

    # -- DVL input ---------------------------------------------------------

    async def _read_loop(self) -> None:
        loop = asyncio.get_running_loop()
        backoff = Backoff()
        connected_once = failing = False
        while True:
            try:
                await loop.run_in_executor(self._io, self.source.open)
            except TransportError as err:
                backoff.cap = self.config.serial.reconnect_max_s  # a reload may change it
                delay = backoff.next_delay()
                # the first failure of a series is a warning, the retries are debug
                (log.debug if failing else log.warning)(
                    "serial.open_failed", port=self.source.name, error=str(err), retry_s=delay
                )
                failing = True
                await asyncio.sleep(delay)
                continue
            failing = False
            backoff.reset()
            if connected_once:
                self.stats.reconnects += 1
                self._mark_discontinuity()
            connected_once = True
            log.info("serial.connected", port=self.source.name)
            try:
                await self._read_until_lost(loop)
            except TransportError as err:
                log.warning("serial.lost", port=self.source.name, error=str(err))
            self.source.close()
            self._decoder.close()
            if self._reopen_source:
                self._reopen_source = False
                self.source = self.sources.source(self.config)

    async def _read_until_lost(self, loop: asyncio.AbstractEventLoop) -> None:
        while not self._reopen_source:
            data = await loop.run_in_executor(self._io, self.source.read)
            if not data:
                continue
            arrival_us = time.time_ns() // 1000
            self._decoder.feed(data)
            for event in self._decoder.events():
                if isinstance(event, DecodeError):
                    log.debug(
                        "frame.decode_error",
                        kind=event.kind.value,
                        offset=event.offset,
                        skipped=event.skipped,
                    )
                    continue
                if self._queue.full():
                    oldest, _ = self._queue.get_nowait()
                    self._drop_stale(oldest, "queue_full")
                self._queue.put_nowait((event, arrival_us))

    # -- processing --------------------------------------------------------

    async def _process_loop(self) -> None:
        while True:
            ensemble, arrival_us = await self._queue.get()
            if time.time_ns() // 1000 - arrival_us > MAX_AGE_US:
                self._drop_stale(ensemble, "too_old")
                continue
            self.stats.ensembles += 1
            try:
                await self._process(ensemble, arrival_us)
            except asyncio.CancelledError:
                raise
            except Exception:  # one bad ensemble must not stop the bridge
                self.stats.internal_errors += 1
                log.exception("ensemble.failed", ensemble=ensemble.variable.ensemble_number)

    def _drop_stale(self, ensemble: Ensemble, why: str) -> None:
        self.stats.queue_dropped += 1
        log.debug("ensemble.dropped_stale", ensemble=ensemble.variable.ensemble_number, why=why)

    async def _process(self, ensemble: Ensemble, arrival_us: int) -> None:
        step = self.solver.begin(ensemble)
        if isinstance(step, PendingRepair):
            step = await self._repair(step)
        if isinstance(step, NoVelocity):
            self._no_velocity(ensemble, step)
            return
        usec, jump = self._clock.map(ensemble.variable.time, arrival_us)
        if jump:
            log.info("clock.rtc_discontinuity", ensemble=ensemble.variable.ensemble_number)
            self._mark_discontinuity()
        estimate = to_ned(step, self._choose_attitude(step), usec)
        self._send_estimate(estimate)

    async def _repair(self, pending: PendingRepair) -> BodyVelocity | NoVelocity:
        loop = asyncio.get_running_loop()
        result: RepairResult | RepairFailure = await loop.run_in_executor(
            self._inference, self.chain.repair, pending.request
        )
        misses = sum(a.outcome in BUDGET_OUTCOMES for a in result.attempts)
        self.stats.budget_misses += misses
        attempts = [(a.stage, a.outcome, round(a.latency_s * 1e3, 3)) for a in result.attempts]
        if isinstance(result, RepairFailure):
            log.info(
                "repair.failed",
                ensemble=pending.ensemble.variable.ensemble_number,
                missing=pending.request.missing,
                attempts=attempts,
            )
            return self.solver.repair_failed()
        log.debug(
            "repair.done",
            ensemble=pending.ensemble.variable.ensemble_number,
            stage=result.stage,
            missing=pending.request.missing,
            latency_ms=round(result.latency_s * 1e3, 3),
            attempts=attempts,
        )
        return self.solver.finish(pending, result.beams, result.stage, result.beam_sigma)

    def _no_velocity(self, ensemble: Ensemble, reason: NoVelocity) -> None:
        self.stats.no_velocity[reason.value] += 1
        log.debug("velocity.none", ensemble=ensemble.variable.ensemble_number, reason=reason.value)
        if self._velocity_ok is not False:
            self._velocity_ok = False
            log.warning(
                "velocity.lost", reason=reason.value, ensemble=ensemble.variable.ensemble_number
            )
            self._send(
                self.encoder.statustext(SEVERITY_WARNING, f"DVL: no velocity ({reason.value})")
            )
        self._mark_discontinuity()

    def _mark_discontinuity(self) -> None:
        self._discontinuity = True
        self.solver.reset()
        self._clock.reset()

    def _choose_attitude(self, body: BodyVelocity) -> Attitude:
        if self.config.attitude.source == "dvl":
            return body.dvl_attitude
        fresh = self._attitude_fresh()
        source = "autopilot" if fresh else "dvl"
        if source != self._attitude_source:
            self._attitude_source = source
            if fresh:
                log.info("attitude.autopilot")
            else:
                self.stats.attitude_fallbacks += 1
                log.warning(
                    "attitude.fallback_dvl",
                    stale_s=self.config.attitude.stale_s,
                    received=self._attitude is not None,
                )
        if fresh and self._attitude is not None:
            return self._attitude[0]
        return body.dvl_attitude

    def _send_estimate(self, estimate: VelocityEstimate) -> None:
        if self._discontinuity:
            self._discontinuity = False
            self.reset_counter = (self.reset_counter + 1) % 256
            self.encoder.forget()
        if self._velocity_ok is False:
            self._send(self.encoder.statustext(SEVERITY_INFO, "DVL: velocity restored"))
            log.info("velocity.restored", ensemble=estimate.body.ensemble_number)
        self._velocity_ok = True
        mav = self.config.mavlink
        self._send(self.encoder.vision_speed_estimate(estimate, self.reset_counter))
        self.stats.velocities_sent += 1
        self.stats.stages[estimate.body.stage] += 1
        if mav.vision_position_delta and (delta := self.encoder.vision_position_delta(estimate)):
            self._send(delta)
        if mav.odometry:
            self._send(self.encoder.odometry(estimate, self.reset_counter))
        if mav.distance_sensor:
            boot_ms = int((time.monotonic() - self._started) * 1000)
            if (distance := self.encoder.distance_sensor(estimate, boot_ms)) is not None:
                self._send(distance)
        v = estimate.velocity_ned
        log.debug(
            "velocity.sent",
            ensemble=estimate.body.ensemble_number,
            stage=estimate.body.stage,
            n_valid=estimate.body.n_valid,
            usec=estimate.usec,
            ned=[round(float(x), 4) for x in v],
            sigma=round(estimate.sigma, 5),
            attitude=estimate.attitude.source,
            reset_counter=self.reset_counter,
        )

    # -- MAVLink -----------------------------------------------------------

    def _send(self, data: bytes) -> None:
        self.endpoint.send(data)
        self._watch()

    def _watch(self) -> None:
        """Keep ``add_reader`` on the endpoint's current descriptor."""
        fd = self.endpoint.fileno()
        if fd == self._watched_fd:
            return
        self._unwatch()
        if fd is not None:
            asyncio.get_running_loop().add_reader(fd, self._on_readable)
            self._watched_fd = fd

    def _unwatch(self) -> None:
        if self._watched_fd is not None:
            with contextlib.suppress(RuntimeError):  # the loop is already closed
                asyncio.get_running_loop().remove_reader(self._watched_fd)
            self._watched_fd = None

    def _on_readable(self) -> None:
        data = self.endpoint.receive()
        if data:
            now = time.monotonic()
            for message in self.parser.feed(data):
                self._attitude = (message.attitude, now)
        self._watch()

    async def _heartbeat_loop(self) -> None:
        while True:
            self.endpoint.maintain()
            self._watch()
            self._send(self.encoder.heartbeat(active=bool(self._velocity_ok)))
            if self.config.attitude.source == "autopilot" and not self._attitude_fresh():
                mav = self.config.mavlink
                self._send(
                    self.encoder.request_interval(
                        mav.target_system,
                        mav.target_component,
                        MSG_ID_ATTITUDE,
                        self.config.attitude.request_hz,
                    )
                )
            await asyncio.sleep(1.0 / self.config.mavlink.heartbeat_hz)

    def _attitude_fresh(self) -> bool:
        return self._attitude is not None and (
            time.monotonic() - self._attitude[1] <= self.config.attitude.stale_s
        )

    # -- housekeeping ------------------------------------------------------

    async def _stats_loop(self) -> None:
        while True:
            await asyncio.sleep(self.config.log.stats_interval_s)
            self._log_stats("stats")

    def _log_stats(self, event: str) -> None:
        d = self._decoder.stats
        e = self.endpoint.stats
        s = self.stats
        log.info(
            event,
            ensembles=s.ensembles,
            velocities_sent=s.velocities_sent,
            stages=dict(s.stages),
            no_velocity=dict(s.no_velocity),
            budget_misses=s.budget_misses,
            queue_dropped=s.queue_dropped,
            checksum_errors=d.checksum_errors,
            decode_errors=d.header_errors + d.length_errors + d.malformed + d.truncated,
            bytes_skipped=d.bytes_skipped,
            reconnects=s.reconnects,
            attitude_fallbacks=s.attitude_fallbacks,
            internal_errors=s.internal_errors,
            mavlink_sent=e.sent,
            mavlink_dropped=e.dropped,
            mavlink_errors=e.errors,
            mavlink_bad_frames=self.parser.bad_frames,
        )

    async def _watchdog_loop(self) -> None:
        interval = watchdog_interval()
        if interval is None:
            return
        while True:
            sd_notify("WATCHDOG=1")
            await asyncio.sleep(interval)
