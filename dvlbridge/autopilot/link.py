"""The bridge's exchanges with its autopilot, as one sans-IO object.

:class:`AutopilotLink` is told which autopilot the MAVLink parser identified
(:meth:`~AutopilotLink.identify`), fed the messages the parser accepted from it
(:meth:`~AutopilotLink.handle`, decoded pymavlink messages) and the time
(:meth:`~AutopilotLink.poll`), and returns the bytes to send. For an ArduPilot
or PX4 autopilot it starts the parameter check and, when an origin is
configured, the origin exchange with that system; it answers TIMESYNC requests and runs the
time-sync estimate. What happened is queued in :attr:`~AutopilotLink.events`
as (event, fields) for the runtime to log, and the pilot's warnings go to the
:class:`~dvlbridge.autopilot.health.StatusLimiter` it was given.

Times: ``now`` is a monotonic clock in seconds (retries, backoff);
``now_ns`` is the clock the bridge stamps its measurements with (the system's
realtime clock, nanoseconds), whose offset to the autopilot's time sync estimates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from dvlbridge.autopilot.health import StatusLimiter
from dvlbridge.autopilot.origin import Origin, OriginOutcome, OriginSetter
from dvlbridge.autopilot.params import Autopilot, ParamCheck, ParamRead, Status, needs
from dvlbridge.autopilot.timesync import INTERVAL_S, TimesyncEstimator, answer
from dvlbridge.config import Config
from dvlbridge.mavlink_out import (
    MSG_ID_GPS_GLOBAL_ORIGIN,
    SEVERITY_INFO,
    SEVERITY_WARNING,
    MavlinkEncoder,
)

Event = tuple[str, dict[str, Any]]


@dataclass
class AutopilotLink:
    config: Config
    encoder: MavlinkEncoder
    limiter: StatusLimiter = field(default_factory=StatusLimiter)
    fix: bool = False
    check_parameters: bool | None = None  # None: as configured
    kind: Autopilot | None = None
    system: int | None = None
    component: int | None = None
    params: ParamCheck | None = None
    origin: OriginSetter | None = None
    timesync: TimesyncEstimator = field(default_factory=TimesyncEstimator)
    events: list[Event] = field(default_factory=list)
    _next_timesync: float = 0.0
    _params_reported: bool = False

    def handle(self, msg: Any, now: float, now_ns: int) -> list[bytes]:
        """One accepted message; the immediate replies (a TIMESYNC answer)."""
        kind = msg.get_type()
        if self.kind is None or (msg.get_srcSystem(), msg.get_srcComponent()) != (
            self.system,
            self.component,
        ):
            return []
        if kind == "TIMESYNC":
            return self._timesync(msg, now_ns)
        if kind == "PARAM_VALUE" and self.params is not None:
            self.params.handle(msg)
            self._param_results()
        elif kind == "GPS_GLOBAL_ORIGIN" and self.origin is not None and self.origin.handle(msg):
            self._report_origin()
        return []

    def identify(self, source: tuple[int, int], heartbeat_autopilot: int) -> None:
        """The autopilot the parser identified, and its HEARTBEAT ``autopilot`` type: an
        ArduPilot or PX4 one starts the exchanges (once); any other flight stack none."""
        kind = Autopilot.of(heartbeat_autopilot)
        if self.kind is not None or kind is None:
            return
        self.kind, (self.system, self.component) = kind, source
        self.events.append(("autopilot.heard", {"autopilot": kind.value, "system": self.system}))
        ap = self.config.autopilot
        check = ap.check_parameters if self.check_parameters is None else self.check_parameters
        if check:
            self.params = ParamCheck(
                needs(self.config, kind), kind, self.fix, ap.param_retry_s, ap.param_tries
            )
        if ap.origin:
            self.origin = OriginSetter(Origin(*ap.origin), tries=ap.origin_tries)

    def _timesync(self, msg: Any, now_ns: int) -> list[bytes]:
        reply = answer(msg, now_ns)
        if reply is not None:
            return [self.encoder.timesync(*reply)] if self.config.autopilot.timesync else []
        was = self.timesync.converged
        self.timesync.handle(msg, now_ns)
        if self.timesync.converged and not was:
            self.events.append(
                (
                    "timesync.converged",
                    {
                        "offset_ns": self.timesync.offset_ns,
                        "drift_ppm": self._drift_ppm(),
                        "half_width_ns": self.timesync.half_width_ns,
                        "answers": len(self.timesync.samples),
                    },
                )
            )
        return []

    def _drift_ppm(self) -> float | None:
        drift = self.timesync.drift
        return None if drift is None else round(drift * 1e6, 3)

    def _param_results(self) -> None:
        check = self.params
        assert check is not None
        for result in check.take_finished():
            status = result.status or Status.NO_ANSWER
            fields = {
                "name": result.need.name,
                "value": result.value,
                "needed": result.need.describe(),
                "readback": result.readback,
            }
            self.events.append((f"autopilot.param_{status.value}", fields))
            if status not in (Status.OK, Status.NO_ANSWER):  # unanswered: one text for all
                severity = SEVERITY_INFO if status is Status.FIXED else SEVERITY_WARNING
                self.limiter.submit(f"param:{result.need.name}", severity, result.text())
        if check.done and not self._params_reported:
            self._params_reported = True
            bad = [r.need.name for r in check.mismatches]
            silent = [r for r in check.results if r.status is Status.NO_ANSWER]
            if silent:
                text = silent[0].text() if len(silent) == 1 else None
                text = text or f"DVL: {len(silent)} parameters unanswered"
                self.limiter.submit("param:unanswered", SEVERITY_WARNING, text)
            self.events.append(("autopilot.params_checked", {"mismatches": bad}))

    def poll(self, now: float, now_ns: int) -> list[bytes]:
        """What is due now: parameter requests, the origin, a TIMESYNC request."""
        if self.kind is None or self.system is None or self.component is None:
            return []
        out = self._poll_params(now)
        if self.origin is not None:
            out += self._poll_origin(now, now_ns)
        if self.config.autopilot.timesync and now >= self._next_timesync:
            self._next_timesync = now + INTERVAL_S
            out.append(self.encoder.timesync(*self.timesync.request(now_ns)))
        return out

    def _poll_params(self, now: float) -> list[bytes]:
        check = self.params
        if check is None or check.done:
            return []
        target = (self.system or 0, self.component or 0)
        out = [
            self.encoder.param_request_read(*target, item.name)
            if isinstance(item, ParamRead)
            else self.encoder.param_set(*target, item.name, item.wire, item.kind)
            for item in check.poll(now)
        ]
        self._param_results()
        return out

    def _poll_origin(self, now: float, now_ns: int) -> list[bytes]:
        setter = self.origin
        assert setter is not None
        was = setter.outcome
        if not setter.poll(now):
            if setter.outcome is OriginOutcome.FAILED and was is OriginOutcome.PENDING:
                self._report_origin()
            return []
        lat, lon, alt = setter.origin.wire
        system = self.system or 0
        self.events.append(("autopilot.origin_sent", {"try": setter.sent}))
        return [
            self.encoder.set_gps_global_origin(system, lat, lon, alt, now_ns // 1000),
            self.encoder.request_message(system, self.component or 0, MSG_ID_GPS_GLOBAL_ORIGIN),
        ]

    def _report_origin(self) -> None:
        setter = self.origin
        assert setter is not None
        reported = setter.reported
        self.events.append(
            (
                f"autopilot.origin_{setter.outcome.value}",
                {
                    "tries": setter.sent,
                    "reported": None if reported is None else list(reported.wire),
                },
            )
        )
        ok = setter.outcome is OriginOutcome.CONFIRMED
        self.limiter.submit("origin", SEVERITY_INFO if ok else SEVERITY_WARNING, setter.text())

    def summary(self) -> dict[str, Any]:
        """The autopilot's part of the status page."""
        out: dict[str, Any] = {
            "autopilot": None if self.kind is None else self.kind.value,
            "system": self.system,
        }
        if self.params is not None:
            bad = len(self.params.mismatches)
            verdict = f"{bad} not as needed" if bad else "ok"
            out["check"] = verdict if self.params.done else "running"
            out["params"] = self.params.summary()
        if self.origin is not None:
            out["origin"] = self.origin.outcome.value
        if (offset := self.timesync.offset_ns) is not None:
            out["timesync"] = f"offset {offset / 1e6:.3f} ms, drift {self._drift_ppm()} ppm"
        return out
