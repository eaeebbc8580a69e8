"""The autopilot's side of the bridge: the MAVLink link, the pilot's session, the status page.

:class:`AutopilotSide` owns the :class:`~dvlbridge.runtime.link.MavlinkLink`
(frames out, the loop's reader for frames in), the sans-IO
:class:`~dvlbridge.autopilot.session.PilotSession` and, when configured, the
live status page's :class:`~dvlbridge.runtime.status_server.StatusServer`.
Its two tasks:

* :meth:`AutopilotSide.heartbeat_loop` (``[mavlink] heartbeat_hz``, 1 Hz by
  default) keeps the endpoint connected, sends HEARTBEAT and, with
  ``attitude = "autopilot"``, asks the autopilot for ATTITUDE until it streams it;
* :meth:`AutopilotSide.pilot_loop` (every :data:`PILOT_TICK_S`) gives the
  session the time (parameter check, EKF origin, time sync, NAMED_VALUE_*,
  STATUSTEXT) and logs its events, the :data:`AUTOPILOT_WARNINGS` as warnings.

MAVLink input feeds the pipeline's autopilot attitude and the session. The
rest of the bridge tells it what the DVL's port and the pipeline did.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Iterable
from typing import Any

import structlog

from dvlbridge.autopilot.session import PilotSession
from dvlbridge.config import Config
from dvlbridge.frames import Ensemble
from dvlbridge.mavlink_out import (
    MSG_ID_ATTITUDE,
    SEVERITY_WARNING,
    AutopilotAttitude,
    MavlinkEncoder,
    MavlinkParser,
)
from dvlbridge.pipeline import Outputs, Pipeline
from dvlbridge.runtime.link import MavlinkLink
from dvlbridge.runtime.status_server import StatusServer
from dvlbridge.transport import Endpoint

log = structlog.get_logger("dvlbridge")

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


class AutopilotSide:
    """The link, the pilot's session and the status page around one :class:`Pipeline`."""

    def __init__(
        self,
        config: Config,
        pipeline: Pipeline,
        endpoint: Endpoint,
        parser: MavlinkParser,
        stats: Callable[[], dict[str, Any]],
    ) -> None:
        """``stats`` gives the bridge's counters for the status page."""
        self.config = config
        self.pipeline = pipeline
        self._stats = stats
        self.link = MavlinkLink(
            endpoint, parser, self._on_attitude, self._on_message, self._on_autopilot
        )
        self.pilot = PilotSession(config, pipeline.encoder, started=time.monotonic())
        pipeline.autopilot_time = self.pilot.odometry_time
        self.status_server = (
            StatusServer(config.status.listen, self._status_snapshot)
            if config.status.listen
            else None
        )

    async def start(self) -> None:
        if self.status_server is not None:
            await self.status_server.start()

    def reconfigure(
        self, config: Config, link: tuple[MavlinkEncoder, MavlinkParser] | None
    ) -> None:
        """A reload, after the pipeline's: ``link`` is a new encoder and parser (new ids, trust
        rules or key), None to keep the signing state and the autopilot's identification."""
        self.config = config
        if link is not None:
            self.pipeline.encoder, self.link.parser = link
        self.pilot.reconfigure(config, self.pipeline.encoder)
        self.stages_disabled(self.pipeline.chain.unavailable)

    async def close(self) -> None:
        self.link.close()
        if self.status_server is not None:
            await self.status_server.close()

    # -- what the rest of the bridge tells the autopilot -------------------

    def processed(self, ensemble: Ensemble, outputs: Outputs) -> None:
        """The pipeline's messages for ``ensemble``, then what the pilot makes of them."""
        self.send_all(outputs.messages)
        now, wall = time.monotonic(), time.time_ns()
        self.send_all(self.pilot.ensemble(now, wall, ensemble, outputs))

    def port(self, up: bool) -> None:
        """The DVL's port was lost (``up`` False) or is back."""
        self.send_all(self.pilot.port(up, time.monotonic()))

    def stages_disabled(self, names: Iterable[str]) -> None:
        self.send_all(self.pilot.stages_disabled(names, time.monotonic()))

    def warn(self, text: str) -> None:
        """A STATUSTEXT warning, sent now."""
        self.link.send(self.pipeline.encoder.statustext(SEVERITY_WARNING, text))

    def send_all(self, messages: Iterable[bytes]) -> None:
        for message in messages:
            self.link.send(message)

    def stats_fields(self) -> dict[str, Any]:
        """The link's counters in the bridge's ``stats`` event."""
        e, parser = self.link.endpoint.stats, self.link.parser
        return dict(
            mavlink_sent=e.sent,
            mavlink_dropped=e.dropped,
            mavlink_errors=e.errors,
            mavlink_bad_frames=parser.bad_frames,
            mavlink_accepted=parser.stats.accepted,
            mavlink_ignored=parser.stats.ignored,
            mavlink_rejected=dict(parser.stats.rejected),
            autopilot=parser.autopilot,
        )

    # -- MAVLink input -----------------------------------------------------

    def _on_attitude(self, message: AutopilotAttitude) -> None:
        self.pipeline.autopilot_attitude(message.attitude, time.monotonic())

    def _on_autopilot(self, source: tuple[int, int], heartbeat_autopilot: int) -> None:
        self.pilot.identify(source, heartbeat_autopilot)

    def _on_message(self, message: Any) -> None:
        self.send_all(self.pilot.message(message, time.monotonic(), time.time_ns()))

    def _status_snapshot(self) -> dict[str, Any]:
        return self.pilot.snapshot(time.time_ns(), self._stats())

    # -- tasks -------------------------------------------------------------

    async def heartbeat_loop(self) -> None:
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

    async def pilot_loop(self) -> None:
        while True:
            self.send_all(self.pilot.tick(time.monotonic(), time.time_ns()))
            for event, fields in self.pilot.take_events():
                (log.warning if event in AUTOPILOT_WARNINGS else log.info)(event, **fields)
            await asyncio.sleep(PILOT_TICK_S)
