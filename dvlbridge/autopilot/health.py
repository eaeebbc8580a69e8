"""Health for the ground station (sans-IO): NAMED_VALUE_* values and rate-limited STATUSTEXT.

:class:`HealthMonitor` is told what happens (a velocity sent, none, the port
lost or back, a repair stage disabled or untrusted) with the time, and keeps:

* the values the runtime sends at 1 Hz as NAMED_VALUE_FLOAT/INT
  (:data:`NAMED_VALUES`: the names, 10 characters at most, and their meaning);
* a STATUSTEXT for each change of state, through a :class:`StatusLimiter`:
  per kind of change at most ``slot_burst`` texts at once, then one every
  ``min_interval_s``, and overall at most ``burst`` texts at once, then one
  per ``1 / rate_hz`` seconds. Changes that arrive faster are counted, and the
  next text sent for that kind carries the latest state with the count
  (``DVL: bottom lock lost (x4)``): never a flood, and nothing silently lost.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable
from dataclasses import dataclass, field

from dvlbridge.mavlink_out import SEVERITY_INFO, SEVERITY_WARNING, STATUSTEXT_LEN
from dvlbridge.repair.base import Outcome
from dvlbridge.velocity import MEASURED, THREE_BEAM, NoVelocity, VelocityEstimate

MIN_INTERVAL_S = 5.0
SLOT_BURST = 2
RATE_HZ = 0.5
BURST = 5
#: Repair outcomes that make a stage's answers untrustworthy, or show it disabled.
UNTRUSTED = frozenset({Outcome.ERROR, Outcome.NONFINITE, Outcome.IMPLAUSIBLE, Outcome.UNTRUSTED})
DISABLED = frozenset({Outcome.UNAVAILABLE})

#: The answering stage as NAMED_VALUE_INT DVL_STAGE. 0: no velocity.
NO_STAGE = 0
UNKNOWN_STAGE = 99
STAGE_CODES: dict[str, int] = {
    MEASURED: 1,
    THREE_BEAM: 2,
    "missbeamnet": 10,
    "libeamsnet": 11,
    "constrainednet": 12,
    "missbeamnet_seeds": 13,
    "libeamsnet_seeds": 14,
    "constrainednet_seeds": 15,
    "missbeamnet_projected": 16,
    "blend": 17,
    "outagenet": 18,
    "outagenet_seeds": 19,
    "constrained": 20,
    "average": 21,
    "level": 22,
    "level_damped": 23,
    "missbeamnet_damped": 24,
}


class Kind(enum.Enum):
    """NAMED_VALUE_INT or NAMED_VALUE_FLOAT."""

    INT = "int"
    FLOAT = "float"


#: name -> (message kind, meaning). Floats are NaN when there is nothing to report.
NAMED_VALUES: dict[str, tuple[Kind, str]] = {
    "DVL_BEAMS": (Kind.INT, "valid bottom-track beams of the last ensemble (0-4)"),
    "DVL_STAGE": (Kind.INT, "answering stage code (STAGE_CODES; 0 no velocity, 99 other)"),
    "DVL_SIGH": (Kind.FLOAT, "horizontal 1-sigma of the last velocity, m/s (RMS of N, E)"),
    "DVL_RANGE": (Kind.FLOAT, "bottom range, m (mean of the valid beams)"),
    "DVL_OUTAGE": (Kind.FLOAT, "seconds since the last velocity sent (0 while locked)"),
}


def stage_code(stage: str) -> int:
    return STAGE_CODES.get(stage, UNKNOWN_STAGE)


def horizontal_sigma(estimate: VelocityEstimate) -> float:
    """RMS 1-sigma of the north and east components (m/s)."""
    c = estimate.covariance_ned
    return math.sqrt(max(0.0, float(c[0, 0] + c[1, 1])) / 2.0)


@dataclass
class _Slot:
    tokens: float
    refilled: float | None = None
    pending: tuple[int, str] | None = None
    count: int = 0  # changes the pending text stands for


def _refill(tokens: float, since: float | None, now: float, rate: float, cap: float) -> float:
    return tokens if since is None else min(cap, tokens + (now - since) * rate)


@dataclass
class StatusLimiter:
    """Rate limits STATUSTEXT per kind of change and overall; repeats are counted."""

    min_interval_s: float = MIN_INTERVAL_S
    slot_burst: int = SLOT_BURST
    rate_hz: float = RATE_HZ
    burst: int = BURST
    suppressed: int = 0  # changes folded into a later text
    _slots: dict[str, _Slot] = field(default_factory=dict)
    _tokens: float = field(init=False)
    _refilled: float | None = None

    def __post_init__(self) -> None:
        self._tokens = float(self.burst)

    def submit(self, key: str, severity: int, text: str) -> None:
        slot = self._slots.setdefault(key, _Slot(float(self.slot_burst)))
        if slot.pending is not None:
            self.suppressed += 1
        slot.pending = (severity, text)
        slot.count += 1

    def poll(self, now: float) -> list[tuple[int, str]]:
        """The texts to send now (oldest kind first)."""
        self._tokens = _refill(self._tokens, self._refilled, now, self.rate_hz, self.burst)
        self._refilled = now
        slot_rate = 1.0 / self.min_interval_s if self.min_interval_s > 0 else math.inf
        out = []
        for slot in self._slots.values():
            slot.tokens = _refill(slot.tokens, slot.refilled, now, slot_rate, self.slot_burst)
            slot.refilled = now
            if slot.pending is None or slot.tokens < 1.0:
                continue
            if self._tokens < 1.0:
                break
            self._tokens -= 1.0
            slot.tokens -= 1.0
            severity, text = slot.pending
            out.append((severity, _with_count(text, slot.count)))
            slot.pending, slot.count = None, 0
        return out


def _with_count(text: str, count: int) -> str:
    if count <= 1:
        return text[:STATUSTEXT_LEN]
    suffix = f" (x{count})"
    return text[: STATUSTEXT_LEN - len(suffix)] + suffix


@dataclass
class HealthMonitor:
    """The bridge's health as the pilot sees it."""

    started: float
    limiter: StatusLimiter = field(default_factory=StatusLimiter)
    beams: int = 0
    stage: str | None = None  # None: no velocity
    sigma_h: float = math.nan
    range_m: float = math.nan
    locked: bool | None = None
    last_velocity: float | None = None
    _reason: str | None = None
    _repairing: str | None = None
    _stage_states: dict[str, str] = field(default_factory=dict)

    def velocity(self, now: float, estimate: VelocityEstimate) -> None:
        body = estimate.body
        self.beams, self.stage = body.n_valid, body.stage
        self.sigma_h = horizontal_sigma(estimate)
        self.range_m = math.nan if body.altitude_m is None else body.altitude_m
        self.last_velocity = now
        if self.locked is False:
            self.limiter.submit("lock", SEVERITY_INFO, "DVL: bottom lock regained")
        self.locked, self._reason = True, None
        repair = body.stage if body.stage not in (MEASURED, THREE_BEAM) else None
        if repair is not None and repair != self._repairing:
            self.limiter.submit("repair", SEVERITY_INFO, f"DVL: repair starting, stage {repair}")
        self._repairing = repair

    def no_velocity(
        self, now: float, reason: NoVelocity, n_valid: int, range_m: float | None
    ) -> None:
        self.beams, self.stage, self.sigma_h = n_valid, None, math.nan
        self.range_m = math.nan if range_m is None else range_m
        if reason.value == self._reason:
            return
        self._reason = reason.value
        self._repairing = None
        if reason is NoVelocity.TOO_FEW_BEAMS:
            self.limiter.submit("beams", SEVERITY_WARNING, f"DVL: too few beams, {n_valid} valid")
        if self.locked is not False:
            self.limiter.submit("lock", SEVERITY_WARNING, f"DVL: bottom lock lost ({reason.value})")
        self.locked = False

    def port(self, up: bool) -> None:
        if up:
            self.limiter.submit("port", SEVERITY_INFO, "DVL: port back")
        else:
            self.limiter.submit("port", SEVERITY_WARNING, "DVL: port lost")

    def stage_state(self, name: str, state: str | None) -> None:
        """A repair stage is ``disabled`` or ``untrusted`` (None: it answered well)."""
        if self._stage_states.get(name) == state:
            return
        self._stage_states[name] = state if state is not None else ""
        if state:
            self.limiter.submit(f"stage:{name}", SEVERITY_WARNING, f"DVL: stage {name} {state}")

    def attempts(self, attempts: Iterable[tuple[str, Outcome]]) -> None:
        """A repair's attempts: each stage's outcome says whether it can be trusted."""
        for stage, outcome in attempts:
            if outcome in DISABLED:
                self.stage_state(stage, "disabled")
            elif outcome in UNTRUSTED:
                self.stage_state(stage, "untrusted")
            elif outcome is Outcome.OK:
                self.stage_state(stage, None)

    def outage_s(self, now: float) -> float:
        if self.locked:
            return 0.0
        return now - (self.started if self.last_velocity is None else self.last_velocity)

    def named_values(self, now: float) -> dict[str, float]:
        """The NAMED_VALUES names and their current values."""
        return {
            "DVL_BEAMS": float(self.beams),
            "DVL_STAGE": float(NO_STAGE if self.stage is None else stage_code(self.stage)),
            "DVL_SIGH": self.sigma_h,
            "DVL_RANGE": self.range_m,
            "DVL_OUTAGE": self.outage_s(now),
        }

    def texts(self, now: float) -> list[tuple[int, str]]:
        return self.limiter.poll(now)
