"""The running bridge: the tasks that feed the pipeline and carry its output.

:class:`Bridge` wires, in one :class:`asyncio.TaskGroup`:

* the reader, :class:`~dvlbridge.runtime.dvl_port.DvlPort`: the DVL port read
  on its own thread, recorded, set up and reopened as needed, and decoded;
  ensembles go into a bounded queue that drops the oldest (a stale velocity is
  worse than none);
* the processor: each ensemble through :class:`~dvlbridge.pipeline.Pipeline`;
  a two-beam ensemble's repair runs on the inference thread (its network
  stages on :class:`~dvlbridge.runtime.threads.ThreadedStageRunner` threads),
  so inference never blocks MAVLink;
* the heartbeat (1 Hz by default), which also keeps the endpoint connected
  and asks the autopilot for ATTITUDE until it streams it;
* the pilot's side (:class:`~dvlbridge.autopilot.session.PilotSession`, at
  10 Hz): the parameter check, the EKF origin, time sync, NAMED_VALUE_* and
  STATUSTEXT, and, when configured, the live status page's server;
* periodic statistics, and systemd's watchdog pings.

MAVLink input arrives through :class:`~dvlbridge.runtime.link.MavlinkLink`'s
reader. SIGTERM/SIGINT stop the bridge (within a second), SIGHUP reloads the
configuration. Everything here is I/O, threads and clocks; what an ensemble
becomes is the pipeline's business.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import structlog

from dvlbridge import logs
from dvlbridge.autopilot.session import PilotSession
from dvlbridge.config import Config
from dvlbridge.errors import ConfigError
from dvlbridge.frames import Ensemble
from dvlbridge.mavlink_out import (
    MSG_ID_ATTITUDE,
    SEVERITY_WARNING,
    AutopilotAttitude,
    build_link,
)
from dvlbridge.pipeline import Outputs, Pipeline, RepairNeeded, configured_chain
from dvlbridge.repair.shadow import ShadowRound
from dvlbridge.runtime.dvl_port import DvlPort, wall_us
from dvlbridge.runtime.link import MavlinkLink
from dvlbridge.runtime.signing_state import SigningStateFile, state_path
from dvlbridge.runtime.status_server import StatusServer
from dvlbridge.runtime.systemd import sd_notify, watchdog_interval
from dvlbridge.runtime.threads import DaemonExecutor, ThreadedStageRunner
from dvlbridge.transport import ByteSource, Endpoint
from dvlbridge.transport.mavlink_endpoints import open_endpoint
from dvlbridge.transport.serial_source import SerialSource

log = structlog.get_logger("dvlbridge")

#: Ensembles waiting for the processor; a newer one pushes the oldest out.
QUEUE_SIZE = 8
#: An ensemble older than this when its turn comes is dropped, not processed: ArduPilot
#: refuses samples older than 500 ms, and navigation is better without a stale one.
MAX_AGE_US = 300_000
#: How often the pilot's side is given the time (retries, TIMESYNC, NAMED_VALUE_*).
PILOT_TICK_S = 0.1
#: Autopilot log events worth a warning (the rest are info).
AUTOPILOT_WARNINGS = frozenset(
    {
        "autopilot.param_mismatch",
        "autopilot.param_no_answer",
        "autopilot.param_fix_failed",
        "autopilot.origin_failed",
    }
)


@dataclass
class BridgeStats:
    """What the runtime counts (the pipeline counts the rest)."""

    queue_dropped: int = 0
    internal_errors: int = 0


@dataclass(frozen=True)
class Sources:
    """Builds the I/O a configuration names (tests substitute loopbacks)."""

    source: Callable[[Config], ByteSource] = lambda c: SerialSource(c.serial.port, c.serial.baud)
    endpoint: Callable[[Config], Endpoint] = lambda c: open_endpoint(c.mavlink.url)


#: How long a stopping bridge waits for the stage call in progress on its inference thread.
INFERENCE_DRAIN_S = 0.5


class Bridge:
    """Tasks, queues, threads and signals around one :class:`Pipeline`."""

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
        self._inference = DaemonExecutor("repair")
        self._queue: asyncio.Queue[tuple[Ensemble, int]] = asyncio.Queue(QUEUE_SIZE)
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self.config = config
        self.port = DvlPort(config, self.sources.source, self)
        encoder, parser = build_link(config.mavlink, time.time)
        self.signing_state = SigningStateFile(state_path(config.mavlink), parser.signing)
        self.signing_state.start()  # before the first message is signed
        self.pipeline = Pipeline(
            config, configured_chain(config, self._runner), encoder, boot_s=time.monotonic()
        )
        self.link = MavlinkLink(
            self.sources.endpoint(config),
            parser,
            self._on_attitude,
            self._on_message,
            self._on_autopilot,
        )
        self.pilot = PilotSession(config, self.pipeline.encoder, started=time.monotonic())
        self.pipeline.autopilot_time = self.pilot.odometry_time
        self.status_server = (
            StatusServer(config.status.listen, self._status_snapshot)
            if config.status.listen
            else None
        )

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
        chain = self.pipeline.chain
        log.info(
            "bridge.starting",
            port=self.port.source.name,
            mavlink=self.link.endpoint.name,
            stages=list(chain.names),
            unavailable=list(chain.unavailable),
            attitude=self.config.attitude.source,
            layout=self.config.dvl.layout,
        )
        try:
            if self.status_server is not None:
                await self.status_server.start()
            self._send_all(self.pilot.stages_disabled(chain.unavailable, time.monotonic()))
            async with asyncio.TaskGroup() as group:
                self._tasks = [
                    group.create_task(self.port.run(), name="read"),
                    group.create_task(self._process_loop(), name="process"),
                    group.create_task(self._heartbeat_loop(), name="heartbeat"),
                    group.create_task(self._pilot_loop(), name="pilot"),
                    group.create_task(self._stats_loop(), name="stats"),
                    group.create_task(self._watchdog_loop(), name="watchdog"),
                    group.create_task(self.signing_state.run(), name="signing_state"),
                ]
                sd_notify("READY=1")
                await self._stop.wait()
                sd_notify("STOPPING=1")
                for task in self._tasks:
                    task.cancel()
        finally:
            for sig in handled:
                loop.remove_signal_handler(sig)
            self._inference.shutdown(wait=False)
            # a shadow stage call may be in progress: a process exiting under a running
            # onnxruntime session aborts
            self._inference.join(INFERENCE_DRAIN_S)
            self._runner.close()
            self.port.close()
            self.link.close()
            self.signing_state.close()
            if self.status_server is not None:
                await self.status_server.close()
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
            chain = await loop.run_in_executor(
                self._inference, configured_chain, config, self._runner
            )
            # new ids, trust rules or key: a new signing state and a new identification
            link = (
                build_link(config.mavlink, time.time)
                if config.mavlink != self.config.mavlink
                else None
            )
        except ConfigError as err:
            log.error("config.reload_failed", problems=err.problems)
            return
        old, self.config = self.config, config
        logs.configure(config.log.format, config.log.level)
        mav = config.mavlink
        if link is not None:
            self.pipeline.encoder, self.link.parser = link
            self.signing_state.replace(link[1].signing)
        self.pipeline.reconfigure(config, chain)
        self.pilot.reconfigure(config, self.pipeline.encoder)
        self._send_all(self.pilot.stages_disabled(chain.unavailable, time.monotonic()))
        self.port.reconfigure(config)
        if mav.url != old.mavlink.url:
            self.link.replace(self.sources.endpoint(config))
        log.info(
            "config.reloaded",
            stages=list(chain.names),
            unavailable=list(chain.unavailable),
            port=config.serial.port,
            mavlink=mav.url,
        )

    # -- DVL input (the port's events) -------------------------------------

    def ensemble(self, ensemble: Ensemble, arrival_us: int) -> None:
        if self._queue.full():
            oldest, _ = self._queue.get_nowait()
            self._drop_stale(oldest, "queue_full")
        self._queue.put_nowait((ensemble, arrival_us))

    def connected(self, reconnect: bool) -> None:
        if reconnect:
            self.pipeline.mark_discontinuity()
            self._send_all(self.pilot.port(True, time.monotonic()))

    def lost(self) -> None:
        self._send_all(self.pilot.port(False, time.monotonic()))

    def setup_failed(self, text: str) -> None:
        self.link.send(self.pipeline.encoder.statustext(SEVERITY_WARNING, text))

    # -- processing --------------------------------------------------------

    async def _process_loop(self) -> None:
        while True:
            ensemble, arrival_us = await self._queue.get()
            if wall_us() - arrival_us > MAX_AGE_US:
                self._drop_stale(ensemble, "too_old")
                continue
            try:
                outputs = await self._process(ensemble, arrival_us)
            except asyncio.CancelledError:
                raise
            except Exception:  # one bad ensemble must not stop the bridge
                self.stats.internal_errors += 1
                log.exception("ensemble.failed", ensemble=ensemble.variable.ensemble_number)
                continue
            self._send_all(outputs.messages)
            now, wall = time.monotonic(), time.time_ns()
            self._send_all(self.pilot.ensemble(now, wall, ensemble, outputs))
            if outputs.shadow is not None:
                await self._shadow(outputs.shadow)

    async def _process(self, ensemble: Ensemble, arrival_us: int) -> Outputs:
        step = self.pipeline.receive(ensemble, arrival_us, time.monotonic())
        if isinstance(step, RepairNeeded):
            chain = self.pipeline.chain
            result = await asyncio.get_running_loop().run_in_executor(
                self._inference, chain.repair, step.request, step.time_s
            )
            return self.pipeline.complete(step, result, time.monotonic())
        return step

    async def _shadow(self, work: ShadowRound) -> None:
        """Shadow scoring after the messages are sent: one stage call at a time on the
        inference thread, given up as soon as an ensemble is waiting."""
        loop = asyncio.get_running_loop()
        while work.pending:
            if not self._queue.empty():
                work.abandon()
                return
            await loop.run_in_executor(self._inference, work.step)

    def _drop_stale(self, ensemble: Ensemble, why: str) -> None:
        self.stats.queue_dropped += 1
        log.debug("ensemble.dropped_stale", ensemble=ensemble.variable.ensemble_number, why=why)

    # -- MAVLink -----------------------------------------------------------

    def _send_all(self, messages: Iterable[bytes]) -> None:
        for message in messages:
            self.link.send(message)

    def _on_attitude(self, message: AutopilotAttitude) -> None:
        self.pipeline.autopilot_attitude(message.attitude, time.monotonic())

    def _on_autopilot(self, source: tuple[int, int], heartbeat_autopilot: int) -> None:
        self.pilot.identify(source, heartbeat_autopilot)

    def _on_message(self, message: Any) -> None:
        self._send_all(self.pilot.message(message, time.monotonic(), time.time_ns()))

    async def _pilot_loop(self) -> None:
        while True:
            self._send_all(self.pilot.tick(time.monotonic(), time.time_ns()))
            for event, fields in self.pilot.take_events():
                (log.warning if event in AUTOPILOT_WARNINGS else log.info)(event, **fields)
            await asyncio.sleep(PILOT_TICK_S)

    def _status_snapshot(self) -> dict[str, Any]:
        return self.pilot.snapshot(time.time_ns(), self._stats_fields())

    async def _heartbeat_loop(self) -> None:
        while True:
            self.link.maintain()
            encoder, mav = self.pipeline.encoder, self.config.mavlink
            self.link.send(encoder.heartbeat(active=bool(self.pipeline.velocity_ok)))
            attitude = self.config.attitude
            stale = not self.pipeline.attitude_fresh(time.monotonic())
            if attitude.source == "autopilot" and stale:
                rate = attitude.request_hz
                target = (mav.target_system, mav.target_component)
                self.link.send(encoder.request_interval(*target, MSG_ID_ATTITUDE, rate))
            await asyncio.sleep(1.0 / mav.heartbeat_hz)

    # -- housekeeping ------------------------------------------------------

    async def _stats_loop(self) -> None:
        while True:
            await asyncio.sleep(self.config.log.stats_interval_s)
            self._log_stats("stats")

    def _log_stats(self, event: str) -> None:
        log.info(event, **self._stats_fields())

    def _stats_fields(self) -> dict[str, Any]:
        """The counters of the ``stats`` event (also on the status page)."""
        e, s, p = self.link.endpoint.stats, self.stats, self.pipeline.stats
        return dict(
            ensembles=p.ensembles,
            velocities_sent=p.velocities_sent,
            stages=dict(p.stages),
            no_velocity=dict(p.no_velocity),
            budget_misses=p.budget_misses,
            repair_outcomes={f"{s}:{o}": n for (s, o), n in self.pipeline.chain.counts.items()},
            queue_dropped=s.queue_dropped,
            attitude_fallbacks=p.attitude_fallbacks,
            internal_errors=s.internal_errors,
            mavlink_sent=e.sent,
            mavlink_dropped=e.dropped,
            mavlink_errors=e.errors,
            mavlink_bad_frames=self.link.parser.bad_frames,
            mavlink_accepted=self.link.parser.stats.accepted,
            mavlink_ignored=self.link.parser.stats.ignored,
            mavlink_rejected=dict(self.link.parser.stats.rejected),
            autopilot=self.link.parser.autopilot,
            **self.signing_state.stats_fields(),
            **self.port.stats_fields(),
        )

    async def _watchdog_loop(self) -> None:
        interval = watchdog_interval()
        if interval is None:
            return
        while True:
            sd_notify("WATCHDOG=1")
            await asyncio.sleep(interval)
