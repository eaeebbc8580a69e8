"""Everything the bridge tells the autopilot and the pilot besides the velocity (sans-IO).

:class:`PilotSession` joins the :class:`~dvlbridge.autopilot.link.AutopilotLink`
(parameters, origin, time sync), the :class:`~dvlbridge.autopilot.health.HealthMonitor`
(NAMED_VALUE_* and STATUSTEXT) and the :class:`~dvlbridge.status.model.StatusModel`
(the status page), so that the runtime makes one call per thing that happens:

* :meth:`~PilotSession.message` for each accepted MAVLink message;
* :meth:`~PilotSession.velocity` / :meth:`~PilotSession.no_velocity` per ensemble;
* :meth:`~PilotSession.port` when the DVL's port is lost or back;
* :meth:`~PilotSession.tick` often (10 Hz): what is due, as bytes to send;
* :meth:`~PilotSession.odometry_time` for ODOMETRY's ``time_usec``;
* :meth:`~PilotSession.take_events` for the log.

Times: ``now`` monotonic seconds, ``wall_ns`` the realtime clock the
measurement times are in (nanoseconds).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from dvlbridge.autopilot.health import NAMED_VALUES, HealthMonitor, Kind
from dvlbridge.autopilot.link import AutopilotLink, Event
from dvlbridge.config import Config
from dvlbridge.frames import N_BEAMS, Ensemble
from dvlbridge.mavlink_out import MavlinkEncoder
from dvlbridge.status.model import StatusModel
from dvlbridge.velocity import NoVelocity, VelocityEstimate, bottom_range

NAMED_VALUE_S = 1.0


def beam_validity(ensemble: Ensemble) -> list[bool]:
    """Which beams have a bottom-track velocity (all False without bottom track)."""
    bt = ensemble.bottom_track
    return [False] * N_BEAMS if bt is None else [not missing for missing in bt.missing]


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

    def message(self, msg: Any, now: float, wall_ns: int) -> list[bytes]:
        return self.link.handle(msg, now, wall_ns)

    def velocity(
        self, now: float, wall_ns: int, ensemble: Ensemble, estimate: VelocityEstimate
    ) -> None:
        self.health.velocity(now, estimate)
        self.status.velocity(wall_ns / 1e9, beam_validity(ensemble), estimate)

    def no_velocity(self, now: float, wall_ns: int, ensemble: Ensemble, reason: NoVelocity) -> None:
        valid = beam_validity(ensemble)
        distance = None if ensemble.bottom_track is None else bottom_range(ensemble.bottom_track)
        self.health.no_velocity(now, reason, sum(valid), distance)
        self.status.no_velocity(wall_ns / 1e9, valid, reason, distance)

    def port(self, up: bool) -> None:
        self.health.port(up)

    def stage_state(self, name: str, state: str) -> None:
        self.health.stage_state(name, state)

    def tick(self, now: float, wall_ns: int) -> list[bytes]:
        """Parameter, origin and TIMESYNC requests, STATUSTEXT, and NAMED_VALUE_* at 1 Hz."""
        out = self.link.poll(now, wall_ns)
        if not self.config.autopilot.health:
            return out
        out += [self.encoder.statustext(sev, text) for sev, text in self.health.texts(now)]
        if now >= self._next_values:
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
