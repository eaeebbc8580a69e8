"""The running bridge: the tasks that feed the pipeline and carry its output.

:class:`Bridge` builds one :class:`~dvlbridge.pipeline.Pipeline` and the three
sides around it, and runs their tasks in one :class:`asyncio.TaskGroup`:

* ``read``, :class:`~dvlbridge.runtime.dvl_port.DvlPort`: the DVL port read
  on its own thread, recorded, set up and reopened as needed, and decoded;
  its events come to the bridge, which queues the ensembles for the processor;
* ``process``, :class:`~dvlbridge.runtime.processor.Processor`: the bounded
  queue that drops the oldest (a stale velocity is worse than none), each
  ensemble through the pipeline, a two-beam ensemble's repair in the loop
  (its networks stopped at the chain's budget), the prepare and the shadow
  rounds on the inference thread, so that they never hold up MAVLink;
* ``heartbeat`` (1 Hz by default) and ``pilot`` (10 Hz),
  :class:`~dvlbridge.runtime.autopilot_side.AutopilotSide`: the MAVLink link
  (kept connected, ATTITUDE asked for until it streams), the pilot's session
  (the parameter check, the EKF origin, time sync, NAMED_VALUE_* and
  STATUSTEXT) and, when configured, the live status page's server;
* ``stats``, the periodic statistics, and ``watchdog``, systemd's pings.

SIGTERM/SIGINT stop the bridge (within a second), SIGHUP reloads the
configuration. Everything here is I/O, threads and clocks; what an ensemble
becomes is the pipeline's business.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import structlog

from dvlbridge import logs
from dvlbridge.config import Config
from dvlbridge.errors import ConfigError
from dvlbridge.frames import Ensemble
from dvlbridge.mavlink_out import build_link
from dvlbridge.pipeline import Pipeline, configured_chain
from dvlbridge.runtime.autopilot_side import AutopilotSide
from dvlbridge.runtime.dvl_port import DvlPort
from dvlbridge.runtime.processor import Processor
from dvlbridge.runtime.signing_state import SigningStateFile, state_path
from dvlbridge.runtime.systemd import sd_notify, watchdog_interval
from dvlbridge.runtime.threads import ThreadedStageRunner
from dvlbridge.transport import ByteSource, Endpoint
from dvlbridge.transport.mavlink_endpoints import open_endpoint
from dvlbridge.transport.serial_source import SerialSource

log = structlog.get_logger("dvlbridge")


@dataclass(frozen=True)
class Sources:
    """Builds the I/O a configuration names (tests substitute loopbacks)."""

    source: Callable[[Config], ByteSource] = lambda c: SerialSource(c.serial.port, c.serial.baud)
    endpoint: Callable[[Config], Endpoint] = lambda c: open_endpoint(c.mavlink.url)


class Bridge:
    """Tasks and signals around one :class:`Pipeline`, its port, processor and autopilot side."""

    def __init__(
        self,
        config: Config,
        *,
        sources: Sources | None = None,
        reload: Callable[[], Config] | None = None,
    ) -> None:
        self.sources = sources or Sources()
        self._reload = reload
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self.config = config
        self.port = DvlPort(config, self.sources.source, self)
        runner = ThreadedStageRunner()
        encoder, parser = build_link(config.mavlink, time.time)
        self.signing_state = SigningStateFile(state_path(config.mavlink), parser.signing)
        self.signing_state.start()  # before the first message is signed
        self.pipeline = Pipeline(
            config, configured_chain(config, runner), encoder, boot_s=time.monotonic()
        )
        self.autopilot = AutopilotSide(
            config, self.pipeline, self.sources.endpoint(config), parser, self._stats_fields
        )
        self.processor = Processor(self.pipeline, runner, self.autopilot)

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
            mavlink=self.autopilot.link.endpoint.name,
            stages=list(chain.names),
            unavailable=list(chain.unavailable),
            attitude=self.config.attitude.source,
            layout=self.config.dvl.layout,
        )
        try:
            await self.autopilot.start()
            self.autopilot.stages_disabled(chain.unavailable)
            async with asyncio.TaskGroup() as group:
                self._tasks = [
                    group.create_task(self.port.run(), name="read"),
                    group.create_task(self.processor.run(), name="process"),
                    group.create_task(self.autopilot.heartbeat_loop(), name="heartbeat"),
                    group.create_task(self.autopilot.pilot_loop(), name="pilot"),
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
            self.processor.close()  # drains the inference thread, then closes the stage runner
            self.port.close()
            await self.autopilot.close()
            self.signing_state.close()  # nothing is sent or accepted after this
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
        try:
            config = self._reload()
            chain = await self.processor.load_chain(config)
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
        self.pipeline.reconfigure(config, chain)
        self.autopilot.reconfigure(config, link)
        if link is not None:
            self.signing_state.replace(link[1].signing)
        self.port.reconfigure(config)
        if mav.url != old.mavlink.url:
            self.autopilot.link.replace(self.sources.endpoint(config))
        log.info(
            "config.reloaded",
            stages=list(chain.names),
            unavailable=list(chain.unavailable),
            port=config.serial.port,
            mavlink=mav.url,
        )

    # -- the DVL port's events ---------------------------------------------

    def ensemble(self, ensemble: Ensemble, arrival_us: int) -> None:
        self.processor.put(ensemble, arrival_us)

    def connected(self, reconnect: bool) -> None:
        if reconnect:
            self.pipeline.mark_discontinuity()
            self.autopilot.port(True)

    def lost(self) -> None:
        self.autopilot.port(False)

    def setup_failed(self, text: str) -> None:
        self.autopilot.warn(text)

    # -- housekeeping ------------------------------------------------------

    async def _stats_loop(self) -> None:
        while True:
            await asyncio.sleep(self.config.log.stats_interval_s)
            self._log_stats("stats")

    def _log_stats(self, event: str) -> None:
        log.info(event, **self._stats_fields())

    def _stats_fields(self) -> dict[str, Any]:
        """The counters of the ``stats`` event (also on the status page)."""
        s, p = self.processor.stats, self.pipeline.stats
        return dict(
            ensembles=p.ensembles,
            velocities_sent=p.velocities_sent,
            stages=dict(p.stages),
            no_velocity=dict(p.no_velocity),
            budget_misses=p.budget_misses,
            repair_outcomes={f"{s}:{o}": n for (s, o), n in self.pipeline.chain.counts.items()},
            repair_prepared=self.pipeline.chain.prepared,
            queue_dropped=s.queue_dropped,
            attitude_fallbacks=p.attitude_fallbacks,
            internal_errors=s.internal_errors,
            **self.autopilot.stats_fields(),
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
