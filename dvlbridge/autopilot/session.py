"""Everything the bridge tells the autopilot and the pilot besides the velocity (sans-IO).

:class:`PilotSession` joins the :class:`~dvlbridge.autopilot.link.AutopilotLink`
(parameters, origin, time sync), the :class:`~dvlbridge.autopilot.health.HealthMonitor`
(NAMED_VALUE_* and STATUSTEXT) and the :class:`~dvlbridge.status.model.StatusModel`
(the status page), so that the runtime makes one call per thing that happens:

* :meth:`~PilotSession.identify` once the MAVLink parser knows the autopilot, and
  :meth:`~PilotSession.message` for each message it accepted from it;
* :meth:`~PilotSession.ensemble` with what the pipeline made of each ensemble;
* :meth:`~PilotSession.port` when the DVL's port is lost or back, and
  :meth:`~PilotSession.stages_disabled` for stages whose model did not load;
* :meth:`~PilotSession.tick` often (10 Hz): what is due, as bytes to send
  (the event methods return the STATUSTEXT due at once);
* :meth:`~PilotSession.odometry_time` for ODOMETRY's ``time_usec``;
* :meth:`~PilotSession.take_events` for the log.

Times: ``now`` monotonic seconds, ``wall_ns`` the realtime clock the
measurement times are in (nanoseconds).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from dvlbridge.autopilot.health import NAMED_VALUES, HealthMonitor, Kind
from dvlbridge.autopilot.link import AutopilotLink, Event
from dvlbridge.config import Config
from dvlbridge.frames import Ensemble
from dvlbridge.mavlink_out import MavlinkEncoder
from dvlbridge.pipeline import Outputs
from dvlbridge.status.model import StatusModel
from dvlbridge.velocity import bottom_range

NAMED_VALUE_S = 1.0


def beam_validity(ensemble: Ensemble) -> list[bool]:
    """Which beams the bridge judged valid (all False without bottom track)."""
    return list(ensemble.bt_valid)


@dataclass
class PilotSession:
    config: Config
    encoder: MavlinkEncoder
    started: float
    link: AutopilotLink = field(init=False)
    health: HealthMonitor = field(init=False)
    status: StatusModel = field(default_factory=StatusModel)
    _next_values: float = field(init=False)

    def __post_init__(self) -> None:
        self.health = HealthMonitor(self.started)
        self.link = AutopilotLink(self.config, self.encoder, self.health.limiter)
        self._next_values = self.started

    def reconfigure(self, config: Config, encoder: MavlinkEncoder) -> None:
        """A reload: the new configuration and encoder (what was learnt of the autopilot stays)."""
        self.config = self.link.config = config
        self.encoder = self.link.encoder = encoder

    def identify(self, source: tuple[int, int], heartbeat_autopilot: int) -> None:
        """The autopilot the MAVLink parser identified (see AutopilotLink.identify)."""
        self.link.identify(source, heartbeat_autopilot)

    def message(self, msg: Any, now: float, wall_ns: int) -> list[bytes]:
        return self.link.handle(msg, now, wall_ns)

    def ensemble(self, now: float, wall_ns: int, ensemble: Ensemble, out: Outputs) -> list[bytes]:
        """What the pipeline made of ``ensemble``; the STATUSTEXT due now."""
        valid = beam_validity(ensemble)
        if out.repair is not None:
            self.health.attempts((a.stage, a.outcome) for a in out.repair.attempts)
        if out.estimate is not None:
            self.health.velocity(now, out.estimate)
            self.status.velocity(wall_ns / 1e9, valid, out.estimate)
        elif out.reason is not None:
            bt = ensemble.bottom_track
            distance = None if bt is None else bottom_range(bt, ensemble.bt_valid)
            self.health.no_velocity(now, out.reason, sum(valid), distance)
            self.status.no_velocity(wall_ns / 1e9, valid, out.reason, distance)
        return self._texts(now)

    def port(self, up: bool, now: float) -> list[bytes]:
        """The DVL's port was lost (``up`` False) or is back."""
        self.health.port(up)
        return self._texts(now)

    def stages_disabled(self, names: Iterable[str], now: float) -> list[bytes]:
        """Configured repair stages that could not be loaded."""
        for name in names:
            self.health.stage_state(name, "disabled")
        return self._texts(now)

    def _texts(self, now: float) -> list[bytes]:
        if not self.config.autopilot.health:
            return []
        return [self.encoder.statustext(sev, text) for sev, text in self.health.texts(now)]

    def tick(self, now: float, wall_ns: int) -> list[bytes]:
        """Parameter, origin and TIMESYNC requests, STATUSTEXT, and NAMED_VALUE_* at 1 Hz."""
        out = self.link.poll(now, wall_ns) + self._texts(now)
        if self.config.autopilot.health and now >= self._next_values:
            self._next_values = now + NAMED_VALUE_S
            boot_ms = round((now - self.started) * 1000)
            for name, value in self.health.named_values(now).items():
                if NAMED_VALUES[name][0] is Kind.INT:
                    out.append(self.encoder.named_value_int(boot_ms, name, int(value)))
                else:
                    out.append(self.encoder.named_value_float(boot_ms, name, value))
        return out

    def odometry_time(self, usec: int) -> int | None:
        """A measurement time (µs, realtime clock) in the autopilot's clock, once synced."""
        remote = self.link.timesync.to_remote_ns(usec * 1000)
        return None if remote is None else remote // 1000

    def take_events(self) -> list[Event]:
        events, self.link.events = self.link.events, []
        return events

    def snapshot(self, wall_ns: int, stats: dict[str, Any]) -> dict[str, Any]:
        """The status page's document, with the latest ``stats`` counters."""
        self.status.stats = stats
        self.status.autopilot = self.link.summary()
        return self.status.snapshot(wall_ns / 1e9)
